"""Pictures made of labelled panels: images side by side, each with a caption (the demo's
picture, the videos' frames, the real-footage benchmark's figures)."""

from __future__ import annotations

import numpy as np
from torch import Tensor

__all__ = ["label_panels"]


def label_panels(images: list[Tensor], labels: list[str]) -> np.ndarray:
    """``(H, W, 3)`` images in [0, 1] side by side, each with its label in the top left:
    ``(H, sum W, 3)`` uint8. The label grows with the height (one step per 360 rows) so it
    stays readable at 1080p."""
    from PIL import Image, ImageDraw

    from gush3r.io.image import to_uint8

    if len(images) != len(labels):
        raise ValueError(f"label_panels: {len(images)} images, {len(labels)} labels")
    row = np.concatenate([to_uint8(im) for im in images], axis=1)
    pil = Image.fromarray(row)
    draw = ImageDraw.Draw(pil)
    font = _label_font(row.shape[0] // 360)
    x = 0
    for im, text in zip(images, labels, strict=True):
        if font is None:
            draw.rectangle([x + 2, 2, x + 8 + 6 * len(text), 14], fill=(0, 0, 0))
            draw.text((x + 5, 3), text, fill=(255, 255, 255))
        else:
            m = max(2, font.size // 4)
            left, top, right, bottom = draw.textbbox((x + 2 * m, m), text, font=font)
            draw.rectangle([x + m, m, right + m, bottom + m // 2], fill=(0, 0, 0))
            draw.text((x + 2 * m, m), text, fill=(255, 255, 255), font=font)
        x += int(im.shape[1])
    return np.asarray(pil)


def _label_font(scale: int):
    """PIL's default font at ``11 scale`` points, or None for the plain bitmap font (scale
    below 2, or a Pillow without FreeType or before 10.1)."""
    if scale < 2:
        return None
    from PIL import ImageFont

    try:
        return ImageFont.load_default(size=11 * scale)
    except (TypeError, AttributeError, OSError, ImportError):
        return None

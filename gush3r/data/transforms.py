"""Resizing and cropping images together with their intrinsics.

Pixel centres are at ``+0.5`` (``DESIGN.md``): the image spans ``[0, W] x [0, H]`` in
continuous pixel coordinates. Resizing to ``(W', H')`` maps ``u -> u W'/W`` and
``v -> v H'/H``, so ``K``'s first row is multiplied by ``W'/W`` and its second row by
``H'/H`` (``fx``, skew, ``cx`` and ``fy``, ``cy``), with no half-pixel offset. Cropping at
column ``x0``, row ``y0`` maps ``u -> u - x0``, ``v -> v - y0``: ``cx -= x0``, ``cy -= y0``.

Images are resampled with the same convention: colour bilinearly with antialiasing
(``align_corners=False``), depth and masks by the nearest pixel centre (``nearest-exact``),
so that no new depth values or instance ids are invented.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = [
    "SizeSpec",
    "crop_intrinsics",
    "resize_image",
    "resize_nearest",
    "resolve_size",
    "scale_intrinsics",
]

SizeSpec = int | tuple[int, int] | None
"""``None`` (keep), an ``int`` (the long side, aspect kept) or ``(width, height)``."""


def resolve_size(width: int, height: int, size: SizeSpec) -> tuple[int, int]:
    """The ``(width, height)`` an image of ``width x height`` gets for ``size``.

    For an ``int`` long side ``L`` both sides are scaled by ``L / max(width, height)`` and
    rounded half up (at least 1), so the long side is exactly ``L``.
    """
    if size is None:
        return width, height
    if isinstance(size, bool):
        raise ValueError(f"size must be None, an int or (width, height), got {size!r}")
    if isinstance(size, int):
        if size < 1:
            raise ValueError(f"size (the long side) must be >= 1, got {size}")
        factor = size / max(width, height)
        new_w = max(1, math.floor(width * factor + 0.5))
        new_h = max(1, math.floor(height * factor + 0.5))
        if width >= height:
            new_w = size
        else:
            new_h = size
        return new_w, new_h
    try:
        new_w, new_h = (int(s) for s in size)
    except (TypeError, ValueError):
        raise ValueError(f"size must be None, an int or (width, height), got {size!r}") from None
    if new_w < 1 or new_h < 1:
        raise ValueError(f"size must be positive, got {size!r}")
    return new_w, new_h


def scale_intrinsics(K: Tensor, sx: float, sy: float) -> Tensor:
    """``K (..., 3, 3)`` for an image resized by ``sx`` horizontally and ``sy`` vertically."""
    scale = torch.tensor([sx, sy, 1.0], dtype=K.dtype, device=K.device)
    return K * scale[:, None]


def crop_intrinsics(K: Tensor, x0: int, y0: int) -> Tensor:
    """``K (..., 3, 3)`` for the crop whose top-left pixel is column ``x0``, row ``y0``."""
    K = K.clone()
    K[..., 0, 2] -= x0
    K[..., 1, 2] -= y0
    return K


def resize_image(image: Tensor, width: int, height: int) -> Tensor:
    """Bilinear, antialiased resize of ``(..., C, H, W)`` float images to ``(..., C, h, w)``."""
    if image.shape[-1] == width and image.shape[-2] == height:
        return image
    lead = image.shape[:-3]
    flat = image.reshape(-1, *image.shape[-3:])
    out = F.interpolate(flat, size=(height, width), mode="bilinear", align_corners=False,
                        antialias=True)
    return out.reshape(*lead, *out.shape[-3:])


def resize_nearest(values: Tensor, width: int, height: int) -> Tensor:
    """Nearest-pixel-centre resize of ``(..., H, W)`` values (any dtype) to ``(..., h, w)``.

    Output pixel ``j`` takes input pixel ``floor((j + 0.5) W / w)``: the one whose area holds
    the output pixel's centre.
    """
    h, w = values.shape[-2:]
    if w == width and h == height:
        return values
    rows = ((torch.arange(height, dtype=torch.float64) + 0.5) * (h / height)).floor().long()
    cols = ((torch.arange(width, dtype=torch.float64) + 0.5) * (w / width)).floor().long()
    rows = rows.clamp_(0, h - 1).to(values.device)
    cols = cols.clamp_(0, w - 1).to(values.device)
    return values[..., rows[:, None], cols[None, :]]

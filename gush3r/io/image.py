"""Image files: PNG/JPEG writing (atomic) and reading, float images in [0, 1]."""

from __future__ import annotations

import io
import os
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from gush3r.io.atomic import atomic_write_bytes


def to_uint8(image: Tensor | np.ndarray) -> np.ndarray:
    """(H,W,3) or (H,W) float in [0, 1] (clipped) -> uint8 array, rounded to nearest."""
    arr = image.detach().cpu().numpy() if isinstance(image, Tensor) else np.asarray(image)
    if arr.ndim not in (2, 3) or (arr.ndim == 3 and arr.shape[2] not in (1, 3, 4)):
        raise ValueError(f"to_uint8: expected an (H,W), (H,W,3) or (H,W,4) image, got {arr.shape}")
    if arr.dtype == np.uint8:
        return arr
    return (np.clip(arr.astype(np.float64), 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


def save_image(path: str | os.PathLike[str], image: Tensor | np.ndarray) -> Path:
    """Writes an (H,W,3) / (H,W) image in [0, 1] as PNG or JPEG (by the file's suffix),
    atomically: a reader never sees a half-written file."""
    from PIL import Image

    path = Path(path)
    fmt = {".png": "PNG", ".jpg": "JPEG", ".jpeg": "JPEG"}.get(path.suffix.lower())
    if fmt is None:
        raise ValueError(f"save_image: {path}: the suffix must be .png, .jpg or .jpeg")
    arr = to_uint8(image)
    if arr.ndim == 3 and arr.shape[2] == 1:
        arr = arr[..., 0]
    buf = io.BytesIO()
    Image.fromarray(arr).save(buf, format=fmt)
    return atomic_write_bytes(path, [buf.getvalue()])


def load_image(path: str | os.PathLike[str]) -> Tensor:
    """Reads an image file as float32 (H,W,3) in [0, 1]."""
    from PIL import Image

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"load_image: {path} does not exist")
    with Image.open(path) as im:
        arr = np.asarray(im.convert("RGB"), dtype=np.float32) / 255.0
    return torch.from_numpy(arr.copy())


def depth_to_image(depth: Tensor, alpha: Tensor | None = None) -> Tensor:
    """(H,W) depth -> (H,W,3) grey image, near bright, far dark; empty pixels black.
    Normalised by the 2nd and 98th percentiles of the covered pixels."""
    covered = depth > 0 if alpha is None else alpha > 0.5
    out = torch.zeros(*depth.shape, 3, device=depth.device)
    if covered.any():
        d = depth[covered].float()
        lo, hi = torch.quantile(d, 0.02), torch.quantile(d, 0.98)
        v = 1.0 - ((depth.float() - lo) / (hi - lo).clamp_min(1e-8)).clamp(0, 1)
        out[covered] = (0.15 + 0.85 * v[covered])[:, None].expand(-1, 3)
    return out

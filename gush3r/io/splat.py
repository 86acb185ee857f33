"""antimatter15's ``.splat`` format: 32 bytes per Gaussian, no header (lossy: DC colour,
opacity and rotation in 8 bits). See ``docs/formats.md`` for the byte layout."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch

from gush3r.gaussians import Gaussians
from gush3r.io.atomic import atomic_write_bytes
from gush3r.io.gaussian_arrays import gaussian_arrays
from gush3r.sh import SH_C0

__all__ = ["load_splat", "save_splat"]

_SPLAT_DTYPE = np.dtype(
    [("position", "<f4", (3,)), ("scale", "<f4", (3,)), ("rgba", "u1", (4,)), ("rot", "u1", (4,))]
)
assert _SPLAT_DTYPE.itemsize == 32


def save_splat(path: str | os.PathLike[str], gaussians: Gaussians) -> Path:
    """Write antimatter15's ``.splat`` format (32 bytes per Gaussian, no header), atomically.

    Per Gaussian: position 3 x float32, scale 3 x float32 (linear), colour RGBA 4 x uint8 with
    ``rgb = trunc(clip(0.5 + C0 * sh_dc, 0, 1) * 255)`` and ``a = trunc(opacity * 255)``,
    rotation 4 x uint8 ``trunc(clip(q * 128 + 128, 0, 255))`` of the normalised wxyz
    quaternion. Gaussians are sorted by descending ``scale_0 * scale_1 * scale_2 * opacity``
    (stable sort), as antimatter15's converter does. Only the DC colour is kept (higher SH
    bands are dropped); truncation (not rounding) matches the reference converter byte for byte.

    Args:
        path: destination; its folder must exist.
        gaussians: the Gaussians.

    Returns:
        ``path`` as a :class:`~pathlib.Path`.
    """
    path = Path(path)
    a = gaussian_arrays(gaussians, "save_splat")
    n = a["means"].shape[0]
    importance = a["scales"].prod(axis=1) * a["opacities"]
    order = np.argsort(-importance, kind="stable")
    rgb = np.clip(0.5 + SH_C0 * a["sh"][:, 0, :], 0.0, 1.0) * 255.0
    alpha = np.clip(a["opacities"], 0.0, 1.0) * 255.0
    q = a["quats"] / np.maximum(np.linalg.norm(a["quats"], axis=1, keepdims=True), 1e-30)
    out = np.empty(n, dtype=_SPLAT_DTYPE)
    out["position"] = a["means"][order]
    out["scale"] = a["scales"][order]
    out["rgba"] = np.concatenate([rgb, alpha[:, None]], axis=1)[order].astype(np.uint8)
    out["rot"] = np.clip(q * 128.0 + 128.0, 0.0, 255.0)[order].astype(np.uint8)
    return atomic_write_bytes(path, [out.tobytes()])


def load_splat(
    path: str | os.PathLike[str],
    *,
    device: torch.device | str | None = None,
    dtype: torch.dtype = torch.float32,
) -> Gaussians:
    """Read antimatter15's ``.splat`` format (lossy: colours, opacities, rotations are 8-bit).

    Decoding: ``sh_dc = (rgb / 255 - 0.5) / C0`` (SH degree 0), ``opacity = a / 255``,
    ``q = normalize((rot - 128) / 128)`` (a zero quaternion becomes the identity).

    Args:
        path: the ``.splat`` file (size a multiple of 32 bytes).
        device: device of the result.
        dtype: floating dtype of the result.

    Returns:
        :class:`Gaussians` of SH degree 0, in the file's (sorted) order.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f".splat file not found: {path}")
    size = path.stat().st_size
    if size % _SPLAT_DTYPE.itemsize:
        raise ValueError(
            f"{path}: size {size} bytes is not a multiple of 32 (one Gaussian = 32 bytes); "
            "truncated or not a .splat file"
        )
    data = np.fromfile(path, dtype=_SPLAT_DTYPE)
    rgba = data["rgba"].astype(np.float64) / 255.0
    q = (data["rot"].astype(np.float64) - 128.0) / 128.0
    norm = np.linalg.norm(q, axis=1, keepdims=True)
    q = np.where(norm > 0, q / np.where(norm > 0, norm, 1.0), np.array([1.0, 0.0, 0.0, 0.0]))

    def tensor(x: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(np.ascontiguousarray(x, dtype=np.float32)).to(
            device=device, dtype=dtype
        )

    return Gaussians(
        means=tensor(data["position"]),
        quats=tensor(q),
        scales=tensor(data["scale"]),
        opacities=tensor(rgba[:, 3]),
        sh=tensor(((rgba[:, :3] - 0.5) / SH_C0)[:, None, :]),
    )

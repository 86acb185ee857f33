"""Depth maps and label maps as lossless PNGs: metric depth <-> 16-bit integer units, and
arrays written to PNG as they are (uint8 grey or RGB, uint16 grey).

A depth PNG holds ``round(depth / unit_m)`` as uint16, 0 meaning "no depth": with
``unit_m = 0.001`` (millimetres) it stores 0.001..65.535 m. The Sequence format
(:mod:`gush3r.data.sequence`) writes its ``depth/`` and ``masks/`` frames this way.
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np
from torch import Tensor

__all__ = ["DEPTH_PNG_MODES", "depth_to_units", "units_to_depth", "write_png"]

#: The PIL modes a 16-bit grey PNG opens as (by platform byte order and Pillow version).
DEPTH_PNG_MODES = ("I;16", "I;16L", "I;16B", "I")


def depth_to_units(depth: Any, unit_m: float, shape: tuple[int, int] | None = None) -> np.ndarray:
    """``(H, W)`` float depth in metres -> uint16 units of ``unit_m``, rounded to nearest.

    Zero, negative, NaN and infinite depths, depths that round to 0 and depths above
    ``65535 * unit_m`` are stored as 0 (invalid). ``shape``, when given, is the ``(H, W)`` the
    depth must have.
    """
    d = depth.detach().cpu().numpy() if isinstance(depth, Tensor) else np.asarray(depth)
    if shape is not None and d.shape != shape:
        raise ValueError(f"depth must be (H={shape[0]}, W={shape[1]}), got {d.shape}")
    if d.ndim != 2:
        raise ValueError(f"depth must be (H, W), got {d.shape}")
    if not (np.issubdtype(d.dtype, np.floating) or np.issubdtype(d.dtype, np.integer)):
        raise ValueError(f"depth must be a float array in metres, got dtype {d.dtype}")
    d = d.astype(np.float64)
    with np.errstate(invalid="ignore"):
        q = np.floor(d / unit_m + 0.5)
        q[~(np.isfinite(q) & (q > 0) & (q <= 65535))] = 0
    return q.astype(np.uint16)


def units_to_depth(units: np.ndarray, unit_m: float) -> np.ndarray:
    """``(H, W)`` integer depth units -> float32 metres (``units * unit_m`` in float32); unit
    0 gives 0 m, which reads as invalid."""
    return units.astype(np.float32) * np.float32(unit_m)


def write_png(path: str | os.PathLike[str], array: np.ndarray, compress_level: int = 3) -> None:
    """Writes ``array`` as a PNG with its values unchanged: ``(H, W)`` uint8 or uint16 (grey),
    ``(H, W, 3)`` uint8 (RGB). Not atomic (the Sequence writer writes into a ``.partial``
    folder). ``compress_level`` is zlib's 0..9: decoding speed does not depend on it,
    writing does."""
    from PIL import Image

    Image.fromarray(array).save(path, format="PNG", compress_level=compress_level)

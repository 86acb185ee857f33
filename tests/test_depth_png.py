"""Depth and label PNGs (gush3r.io.depth_png): metres <-> uint16 units, and PNGs that keep
their values."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from PIL import Image

from gush3r.io.depth_png import DEPTH_PNG_MODES, depth_to_units, units_to_depth, write_png


def test_depth_to_units_rounds_to_nearest_and_marks_invalid():
    rng = np.random.default_rng(0)
    d = rng.uniform(0.0005, 70.0, size=(9, 11))
    d[0, :6] = [0.0, -1.0, np.nan, np.inf, 0.0004, 65.5355]  # all invalid
    d[1, :3] = [0.0005, 65.535, 65.5354]  # 1 unit (ties round up), the largest storable
    units = depth_to_units(d, 0.001)
    assert units.dtype == np.uint16 and units.shape == d.shape
    ref = np.floor(d / 0.001 + 0.5)  # float64 reference
    ok = np.isfinite(ref) & (ref > 0) & (ref <= 65535)
    np.testing.assert_array_equal(units[ok], ref[ok].astype(np.uint16))
    assert (units[~ok] == 0).all()
    assert units[0, :6].tolist() == [0] * 6
    assert units[1, :3].tolist() == [1, 65535, 65535]
    # a tensor gives the same; another unit scales
    np.testing.assert_array_equal(depth_to_units(torch.from_numpy(d), 0.001), units)
    np.testing.assert_array_equal(depth_to_units(d * 2, 0.002), units)


def test_depth_to_units_checks_shape_and_dtype():
    with pytest.raises(ValueError, match=r"depth must be \(H=3, W=4\)"):
        depth_to_units(np.ones((4, 3)), 0.001, (3, 4))
    with pytest.raises(ValueError, match=r"depth must be \(H, W\)"):
        depth_to_units(np.ones((2, 3, 1)), 0.001)
    with pytest.raises(ValueError, match="dtype bool"):
        depth_to_units(np.ones((2, 3), bool), 0.001)


def test_units_to_depth_inverts_within_half_a_unit():
    rng = np.random.default_rng(1)
    d = rng.uniform(0.01, 60.0, size=(7, 5))
    back = units_to_depth(depth_to_units(d, 0.001), 0.001)
    assert back.dtype == np.float32
    assert np.abs(back.astype(np.float64) - d).max() <= 0.0005 + 1e-5  # float32 rounding
    assert units_to_depth(np.zeros((2, 2), np.uint16), 0.001).tolist() == [[0, 0], [0, 0]]


def test_write_png_keeps_values(tmp_path):
    rng = np.random.default_rng(2)
    depth = rng.integers(0, 65536, size=(6, 8)).astype(np.uint16)
    labels = rng.integers(0, 256, size=(6, 8)).astype(np.uint8)
    rgb = rng.integers(0, 256, size=(6, 8, 3)).astype(np.uint8)
    for name, arr, level in (("d", depth, 3), ("m", labels, 0), ("c", rgb, 9)):
        write_png(tmp_path / f"{name}.png", arr, level)
        with Image.open(tmp_path / f"{name}.png") as im:
            assert im.format == "PNG"
            if name == "d":
                assert im.mode in DEPTH_PNG_MODES
            np.testing.assert_array_equal(np.asarray(im).astype(arr.dtype), arr)

"""Image writing and reading."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from gush3r.io.image import depth_to_image, load_image, save_image, to_uint8


def test_png_round_trip_is_exact_for_8bit_values(tmp_path):
    gen = torch.Generator().manual_seed(0)
    img = torch.randint(0, 256, (7, 9, 3), generator=gen).float() / 255.0
    path = save_image(tmp_path / "a.png", img)
    assert torch.equal(load_image(path), img)


def test_to_uint8_rounds_and_clips():
    arr = to_uint8(np.array([[-0.2, 0.0, 0.5 / 255, 0.4 / 255, 1.0, 1.7]]))
    assert arr.tolist() == [[0, 0, 1, 0, 255, 255]]
    with pytest.raises(ValueError, match="expected an"):
        to_uint8(np.zeros((2, 2, 5)))


def test_jpeg_and_bad_suffix(tmp_path):
    img = torch.rand(16, 16, 3, generator=torch.Generator().manual_seed(1))
    save_image(tmp_path / "a.jpg", img)
    assert load_image(tmp_path / "a.jpg").shape == (16, 16, 3)
    with pytest.raises(ValueError, match="suffix"):
        save_image(tmp_path / "a.tiff", img)
    assert not (tmp_path / "a.tiff").exists()
    with pytest.raises(FileNotFoundError, match="does not exist"):
        load_image(tmp_path / "none.png")


def test_depth_to_image_orders_near_bright():
    depth = torch.tensor([[1.0, 2.0, 3.0, 0.0]])
    alpha = torch.tensor([[1.0, 1.0, 1.0, 0.0]])
    img = depth_to_image(depth, alpha)
    assert img.shape == (1, 4, 3)
    v = img[0, :, 0]
    assert v[0] > v[1] > v[2] > 0 and v[3] == 0

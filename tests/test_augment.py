"""Photometric augmentation (gush3r.data.augment) and its use in the prior's training clips."""

from __future__ import annotations

import math

import numpy as np
import pytest

from gush3r.data.augment import (
    Look,
    PhotoAugment,
    apply_look,
    draw_look,
    linear_to_srgb,
    srgb_to_linear,
)


def _image(seed: int = 0, h: int = 48, w: int = 64) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.uniform(0.05, 0.7, size=(h, w, 3)).astype(np.float32)


def test_srgb_round_trip_and_reference_values():
    x = np.random.default_rng(1).uniform(0, 1, 1000)
    np.testing.assert_allclose(linear_to_srgb(srgb_to_linear(x)), x, atol=1e-12)
    # the standard's values: 0.5 encoded is 0.21404 linear; its knee is continuous
    assert srgb_to_linear(np.array(0.5)) == pytest.approx(0.214041, abs=1e-6)
    assert srgb_to_linear(np.array(0.04045)) == pytest.approx(0.04045 / 12.92, rel=1e-4)


def test_identity_look_changes_nothing():
    x = _image()
    np.testing.assert_array_equal(apply_look(x, Look()), x)
    np.testing.assert_array_equal(apply_look(x, Look(noise_seed=5)), x)


def test_exposure_and_white_balance_against_float64():
    x = _image(2) * 0.4  # dark enough that nothing clips after +1 stop
    look = Look(exposure_stops=1.0, gains=(0.9, 1.0, 1.1))
    got = apply_look(x, look)
    lin = srgb_to_linear(x.astype(np.float64)) * 2.0 * np.array([0.9, 1.0, 1.1])
    want = linear_to_srgb(lin)
    np.testing.assert_allclose(got, want, atol=2e-6)
    # +1 stop doubles the linear intensity
    ratio = srgb_to_linear(got[..., 1].astype(np.float64)) / srgb_to_linear(
        x[..., 1].astype(np.float64))
    np.testing.assert_allclose(ratio, 2.0, rtol=1e-4)


def test_vignette_darkens_corners_not_centre():
    x = np.full((33, 41, 3), 0.5, np.float32)
    got = apply_look(x, Look(vignette=0.5))
    assert got[16, 20] == pytest.approx(x[16, 20], abs=1e-6)
    corner = float(srgb_to_linear(np.array(got[0, 0, 0], np.float64)))
    assert corner == pytest.approx(0.5 * float(srgb_to_linear(np.array(0.5))), rel=1e-4)


def test_gamma_is_a_power_of_the_encoded_values():
    x = _image(3)
    np.testing.assert_allclose(apply_look(x, Look(gamma=0.8)), x.astype(np.float64) ** 0.8,
                               atol=2e-6)


def test_noise_has_the_drawn_variance_and_is_per_frame():
    x = np.full((200, 200, 3), 0.5, np.float32)
    look = Look(read_noise=0.01, shot_noise=0.002, noise_seed=3)
    a, b = apply_look(x, look, 0), apply_look(x, look, 1)
    assert not np.array_equal(a, b)
    np.testing.assert_array_equal(a, apply_look(x, look, 0))  # deterministic
    lin = srgb_to_linear(a.astype(np.float64))
    mu = float(srgb_to_linear(np.array(0.5)))
    want = math.sqrt(0.01 ** 2 + 0.002 * mu)
    assert lin.std() == pytest.approx(want, rel=0.03)
    assert lin.mean() == pytest.approx(mu, abs=1e-3)


def test_blurs_remove_high_frequencies_and_keep_the_mean():
    x = _image(4, 64, 64)
    for look in (Look(blur_sigma=1.0), Look(motion_px=5.0, motion_angle=0.3)):
        y = apply_look(x, look)
        def hf(im):
            return float(np.abs(np.diff(im, axis=1)).mean() + np.abs(np.diff(im, axis=0)).mean())
        assert hf(y) < 0.6 * hf(x)
        lin = srgb_to_linear(x.astype(np.float64)).mean()
        assert srgb_to_linear(y.astype(np.float64)).mean() == pytest.approx(lin, rel=0.02)


def test_motion_blur_is_directional():
    x = np.zeros((41, 41, 3), np.float32)
    x[20, 20] = 1.0
    y = apply_look(x, Look(motion_px=9.0, motion_angle=0.0))
    assert (y[20, :, 0] > 0).sum() >= 7  # spread along the row
    assert (y[:, 20, 0] > 0).sum() == 1  # not along the column


def test_jpeg_degrades_with_quality():
    x = _image(5, 64, 64)
    err = [float(np.abs(apply_look(x, Look(jpeg_quality=q)) - x).mean()) for q in (90, 30)]
    assert 0 < err[0] < err[1]


def test_draw_look_respects_ranges_and_probability():
    aug = PhotoAugment()
    rng = np.random.default_rng(0)
    looks = [draw_look(rng, aug) for _ in range(400)]
    assert all(abs(lk.exposure_stops) <= aug.exposure_stops for lk in looks)
    assert all(aug.jpeg_quality <= (lk.jpeg_quality or 95) <= 95 for lk in looks)
    share = np.mean([lk.jpeg_quality is not None for lk in looks])
    assert 0.4 < share < 0.6
    never = [draw_look(rng, PhotoAugment(p=0.0)) for _ in range(20)]
    assert all(lk == Look(noise_seed=lk.noise_seed) for lk in never)


def test_scaled_and_bad_settings():
    s = PhotoAugment().scaled(0.5)
    assert s.exposure_stops == 0.5 and s.jpeg_quality == round(95 - 0.5 * 65)
    z = PhotoAugment().scaled(0.0)
    assert z.blur_sigma == 0 and z.jpeg_quality == 95
    with pytest.raises(ValueError, match="strength"):
        PhotoAugment().scaled(1.5)
    with pytest.raises(ValueError, match="blur_sigma"):
        PhotoAugment(blur_sigma=-1)
    with pytest.raises(ValueError, match="jpeg_quality"):
        PhotoAugment(jpeg_quality=0)
    with pytest.raises(ValueError, match=r"\(H, W, 3\)"):
        apply_look(np.zeros((4, 4)), Look(gamma=0.9))

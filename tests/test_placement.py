"""A body's error by its parts (gush3r.eval.placement) and the depth corrections of
gush3r.stream.people, on bodies moved by known amounts."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from gush3r.eval.placement import (
    placement_errors,
    pointmap_depth_scale,
    silhouette_depth_scale,
    summarise_placement,
)


def _rot(axis: np.ndarray, angle: float) -> np.ndarray:
    a = axis / np.linalg.norm(axis)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(angle) * k + (1 - math.cos(angle)) * k @ k


def test_placement_parts_of_a_known_similarity():
    rng = np.random.default_rng(4)
    N, J = 5, 17
    gt = rng.normal(0, 0.3, (N, J, 3)) + np.array([0.2, 0.1, 4.0])
    pred = np.empty_like(gt)
    angles = rng.uniform(0.1, 2.5, N)
    scales = rng.uniform(0.8, 1.2, N)
    along = rng.uniform(-0.5, 0.5, N)
    lat = rng.uniform(0, 0.3, N)
    for n in range(N):
        R = _rot(rng.normal(size=3), angles[n])
        r = gt[n, 0]
        ray = r / np.linalg.norm(r)
        perp = np.cross(ray, [0, 1.0, 0])
        perp /= np.linalg.norm(perp)
        root = r + along[n] * ray + lat[n] * perp
        pred[n] = root + scales[n] * (gt[n] - r) @ R.T
    K = np.array([[200.0, 0, 128], [0, 200.0, 96], [0, 0, 1]])
    got = {k: v.numpy() for k, v in placement_errors(pred, gt, K).items()}
    np.testing.assert_allclose(got["depth"], along * 1000, atol=1e-8)
    np.testing.assert_allclose(got["lateral"], lat * 1000, atol=1e-8)
    np.testing.assert_allclose(got["root"], np.hypot(along, lat) * 1000, atol=1e-8)
    np.testing.assert_allclose(got["depth_rel"], along / np.linalg.norm(gt[:, 0], axis=1))
    np.testing.assert_allclose(got["orientation_deg"], np.degrees(angles), atol=1e-6)
    np.testing.assert_allclose(got["pa_mpjpe"], 0, atol=1e-8)
    want_world = np.linalg.norm(pred - gt, axis=-1).mean(-1) * 1000
    np.testing.assert_allclose(got["world"], want_world, atol=1e-8)
    pc, gc = pred - pred[:, :1], gt - gt[:, :1]
    np.testing.assert_allclose(got["mpjpe"], np.linalg.norm(pc - gc, axis=-1).mean(-1) * 1000)
    # rotated back, only the size is left
    size_only = np.abs(scales - 1)[:, None] * np.linalg.norm(gc, axis=-1)
    np.testing.assert_allclose(got["mpjpe_rot"], size_only.mean(-1) * 1000, atol=1e-6)

    def uv(x):
        return x[:, :2] / x[:, 2:] * 200 + np.array([128, 96])

    np.testing.assert_allclose(got["image_px"],
                               np.linalg.norm(uv(pred[:, 0]) - uv(gt[:, 0]), axis=-1))
    s = summarise_placement(placement_errors(pred, gt))
    assert s["count"] == N and "image_px" not in s
    assert s["depth"] == pytest.approx(np.abs(along).mean() * 1000)
    assert s["depth_signed"] == pytest.approx(along.mean() * 1000)
    with pytest.raises(ValueError, match="same"):
        placement_errors(pred[:, :3], gt)
    with pytest.raises(ValueError, match="root"):
        placement_errors(pred, gt, root=J)


def _person(rng, centre, n=3000):
    """A box-shaped 'body' of vertices ``(n, 3)`` around ``centre`` (camera frame)."""
    return torch.from_numpy(centre + rng.uniform(-1, 1, (n, 3)) * np.array([0.25, 0.8, 0.15]))


K = torch.tensor([[180.0, 0, 64], [0, 180.0, 48], [0, 0, 1]], dtype=torch.float64)
H, W = 96, 128


def _depth_of(verts: torch.Tensor) -> torch.Tensor:
    """The z-buffered depth image of vertex sets (the 'pointmap' a perfect prior gives)."""
    z = torch.full((H * W,), float("inf"), dtype=torch.float64)
    for v in verts:
        col = (K[0, 0] * v[:, 0] / v[:, 2] + K[0, 2]).floor().long()
        row = (K[1, 1] * v[:, 1] / v[:, 2] + K[1, 2]).floor().long()
        ok = (col >= 0) & (col < W) & (row >= 0) & (row < H)
        z = z.scatter_reduce(0, (row * W + col)[ok], v[ok, 2], reduce="amin")
    z = torch.where(torch.isfinite(z), z, torch.zeros_like(z)).view(H, W)
    pts = torch.zeros(H, W, 3, dtype=torch.float64)
    pts[..., 2] = z
    return pts


def test_pointmap_depth_scale_recovers_a_body_moved_along_its_ray():
    rng = np.random.default_rng(2)
    true = [_person(rng, np.array([-0.6, 0.0, 4.0])), _person(rng, np.array([0.7, 0.1, 5.0]))]
    pts = _depth_of(true)
    mask = (pts[..., 2] > 0).double()
    wrong = torch.stack([v * f for v, f in zip(true, (0.8, 1.25), strict=True)])
    scale, pixels = pointmap_depth_scale(wrong, pts, mask, K)
    np.testing.assert_allclose(scale.numpy(), [1 / 0.8, 1 / 1.25], rtol=0.03)
    assert (pixels > 100).all()
    # nothing under a body: it stays; a change beyond max_change is clamped
    scale, pixels = pointmap_depth_scale(wrong, pts, torch.zeros(H, W), K)
    assert torch.equal(scale, torch.ones(2)) and torch.equal(pixels, torch.zeros(2).long())
    far = torch.stack([true[0] * 0.3])
    s, _ = pointmap_depth_scale(far, pts, mask, K, max_change=0.5)
    assert float(s[0]) == pytest.approx(1.5)
    with pytest.raises(ValueError, match="mask"):
        pointmap_depth_scale(wrong, pts, torch.zeros(10, 10), K)


def test_an_occluded_body_is_measured_on_the_pixels_it_shows():
    rng = np.random.default_rng(3)
    front = _person(rng, np.array([0.0, 0.0, 3.0]))
    back = _person(rng, np.array([0.2, 0.0, 6.0]))
    pts = _depth_of([front, back])
    mask = (pts[..., 2] > 0).double()
    scale, pixels = pointmap_depth_scale(torch.stack([front, back]), pts, mask, K)
    np.testing.assert_allclose(scale.numpy(), [1.0, 1.0], atol=0.02)
    assert pixels[1] < pixels[0]


def test_silhouette_depth_scale_finds_where_the_mask_fits():
    rng = np.random.default_rng(5)
    true = _person(rng, np.array([0.1, 0.0, 4.0]))
    mask = (_depth_of([true])[..., 2] > 0).double()
    root = torch.tensor([[0.1, 0.0, 4.0]], dtype=torch.float64)
    for f in (0.8, 1.2):
        wrong = true + (f - 1) * root  # moved along the ray, its size kept
        scale, f1 = silhouette_depth_scale(wrong[None], mask, K, root * f)
        assert float(scale[0]) * f == pytest.approx(1.0, rel=0.05)
        assert float(f1[0]) > 0.8
    scale, f1 = silhouette_depth_scale(true[None], torch.zeros(H, W), K, root)
    assert float(scale[0]) == 1.0 and float(f1[0]) == 0.0

"""Procedural scenes and the cameras that frame them."""

from __future__ import annotations

import math

import pytest
import torch

from gush3r.procedural import frame_scene, orbit_camera, torus_scene
from gush3r.render import rasterize


def test_torus_scene_is_valid_and_reproducible():
    a = torus_scene(5000, seed=3)
    b = torus_scene(5000, seed=3)
    c = torus_scene(5000, seed=4)
    a.validate()
    assert a.num == 5000 and a.sh_degree == 1
    assert torch.equal(a.means, b.means) and not torch.equal(a.means, c.means)
    # torus points lie on the surface: distance to the ring circle equals the minor radius
    n_t = int(5000 * 0.7)
    p = a.means[:n_t].double()
    ring = torch.sqrt(p[:, 0] ** 2 + p[:, 2] ** 2)
    torch.testing.assert_close(torch.sqrt((ring - 1.0) ** 2 + p[:, 1] ** 2),
                               torch.full((n_t,), 0.35, dtype=torch.float64), rtol=0, atol=1e-5)
    # flat Gaussians: their thin axis is the surface normal
    from gush3r.rotation import quat_to_rotmat

    normal_axis = quat_to_rotmat(a.quats[:n_t])[:, :, 2].double()
    radial = torch.stack([p[:, 0] - p[:, 0] / ring, p[:, 1], p[:, 2] - p[:, 2] / ring], -1)
    cos = (normal_axis * radial).sum(-1) / radial.norm(dim=-1)
    assert cos.abs().min() > 0.999
    with pytest.raises(ValueError, match="num must be"):
        torus_scene(1)


def test_orbit_camera_looks_at_target():
    cam = orbit_camera(40.0, 20.0, 3.0, width=64, height=48, target=(0.1, 0.2, 0.3))
    uv, depth = cam.project(torch.tensor([[0.1, 0.2, 0.3]]))
    torch.testing.assert_close(uv, torch.tensor([[32.0, 24.0]]), rtol=0, atol=1e-4)
    torch.testing.assert_close(depth, torch.tensor([3.0]), rtol=0, atol=1e-5)
    # elevation 20 degrees above the horizon: the camera is above (-y) the target
    assert cam.center[1] < 0.2 - 3.0 * math.sin(math.radians(19))


def test_frame_scene_fits_the_scene_in_view():
    scene = torus_scene(4000)
    cam = frame_scene(scene, width=64, height=48)
    uv, depth = cam.project(scene.means)
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < 64) & (uv[:, 1] >= 0) & (uv[:, 1] < 48) & (depth > 0)
    assert inside.float().mean() > 0.97
    out = rasterize(scene, cam)
    assert out.alpha.mean() > 0.2

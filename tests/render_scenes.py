"""Seeded random scenes and cameras for the rasterizer tests."""

from __future__ import annotations

import torch

from gush3r import Camera, Gaussians
from gush3r.rotation import quat_to_rotmat


def rotated_camera(width: int, height: int, seed: int, dtype=torch.float32) -> Camera:
    """A camera near the origin looking roughly along +z, with a random small rotation,
    off-centre principal point and fx != fy."""
    g = torch.Generator().manual_seed(1000 + seed)
    axis_angle = (torch.rand(3, generator=g) - 0.5) * 0.3
    angle = axis_angle.norm()
    axis = axis_angle / angle
    q = torch.cat([torch.cos(angle / 2).reshape(1), torch.sin(angle / 2) * axis])
    c2w = torch.eye(4, dtype=torch.float64)
    c2w[:3, :3] = quat_to_rotmat(q.double())
    c2w[:3, 3] = (torch.rand(3, generator=g, dtype=torch.float64) - 0.5) * 0.2
    f = 0.9 * max(width, height)
    K = torch.tensor([[f, 0.0, width / 2 + 1.3], [0.0, 1.1 * f, height / 2 - 0.7], [0.0, 0.0, 1.0]],
                     dtype=torch.float64)
    return Camera(K.to(dtype), c2w.to(dtype), width, height)


def random_scene(n: int, seed: int, sh_degree: int = 3, world_c2w: torch.Tensor | None = None
                 ) -> Gaussians:
    """n Gaussians: most in front of the camera at 1-5 m, overlapping and anisotropic, plus
    near-plane, behind-camera, off-screen, nearly transparent and nearly opaque ones.

    Positions are drawn in the frame of a camera at the origin looking along +z and moved to
    the world by ``world_c2w`` (4,4) if given."""
    g = torch.Generator().manual_seed(seed)
    kinds = torch.randint(0, 20, (n,), generator=g)
    z = torch.rand(n, generator=g) * 4 + 1
    x = (torch.rand(n, generator=g) * 2 - 1) * 0.55 * z
    y = (torch.rand(n, generator=g) * 2 - 1) * 0.5 * z
    near = kinds == 0  # straddling the near plane (0.01 m)
    z = torch.where(near, torch.rand(n, generator=g) * 0.06 + 0.002, z)
    x = torch.where(near, (torch.rand(n, generator=g) - 0.5) * 0.02, x)
    y = torch.where(near, (torch.rand(n, generator=g) - 0.5) * 0.02, y)
    behind = kinds == 1
    z = torch.where(behind, -torch.rand(n, generator=g) * 3 - 0.01, z)
    off = kinds == 2  # beyond the frustum's sides (Jacobian clamping), some reaching in
    x = torch.where(off, torch.sign(x) * (0.6 + torch.rand(n, generator=g) * 1.2) * z, x)
    means = torch.stack([x, y, z], -1)
    quats = torch.randn(n, 4, generator=g)
    quats = quats / quats.norm(dim=-1, keepdim=True)
    scales = torch.exp(torch.randn(n, 3, generator=g) * 0.7 - 2.6)
    aniso = kinds == 3
    scales = torch.where(aniso[:, None], scales * torch.tensor([8.0, 1.0, 0.2]), scales)
    scales = torch.where(near[:, None], scales * 0.01, scales)
    opac = torch.rand(n, generator=g) * 0.9 + 0.05
    opac = torch.where(kinds == 4, torch.rand(n, generator=g) * 0.006, opac)  # some < 1/255
    opac = torch.where(kinds == 5, 0.985 + torch.rand(n, generator=g) * 0.015, opac)  # clamped
    k = (sh_degree + 1) ** 2
    sh = torch.randn(n, k, 3, generator=g) * 0.25
    sh[:, 0] = torch.randn(n, 3, generator=g) * 0.8
    if world_c2w is not None:
        R, t = world_c2w[:3, :3].float(), world_c2w[:3, 3].float()
        means = means @ R.T + t
    return Gaussians(means, quats, scales, opac, sh)


def orbit_cameras(num: int, width: int, height: int, radius: float = 3.0) -> Camera:
    """num cameras on a circle around (0, 0, 3), looking at it."""
    angles = torch.linspace(-0.5, 0.5, num)
    eye = torch.stack([radius * torch.sin(angles), torch.zeros(num) - 0.2,
                       3.0 - radius * torch.cos(angles)], -1)
    target = torch.tensor([0.0, 0.0, 3.0]).expand(num, 3)
    up = torch.tensor([0.0, -1.0, 0.0]).expand(num, 3)
    return Camera.look_at(eye, target, up, fx=0.8 * width, width=width, height=height)

"""Procedural Gaussian scenes: built from formulas, no data files (demos, tests, benchmarks)."""

from __future__ import annotations

import math

import torch
from torch import Tensor

from gush3r.camera import Camera
from gush3r.gaussians import Gaussians
from gush3r.rotation import rotmat_to_quat
from gush3r.sh import SH_C0


def _hue_to_rgb(h: Tensor) -> Tensor:
    """h (N,) in [0, 1) -> (N, 3) saturated colours."""
    k = torch.stack([h * 6.0 + o for o in (5.0, 3.0, 1.0)], -1) % 6.0
    return 1.0 - torch.clamp(torch.minimum(k, 4.0 - k), 0.0, 1.0)


def torus_scene(num: int = 40_000, *, seed: int = 0, major: float = 1.0, minor: float = 0.35,
                ground: bool = True) -> Gaussians:
    """A torus lying on a checkered ground disc, as flat Gaussians tangent to the surfaces.

    The world is y-down like OpenCV cameras, so "up" is -y. The torus is centred at the
    origin with its axis along y, striped in hue, with a view-dependent sheen (SH degree 1);
    the ground disc at y = minor (just under the torus) is a grey checkerboard. Samples are
    drawn with a seeded generator, so the result is reproducible.

    Args:
        num: number of Gaussians (about 70% on the torus).
        seed: random seed of the jitter.
        major, minor: torus radii in metres.
        ground: include the ground disc.

    Returns:
        :class:`Gaussians` of SH degree 1, float32.
    """
    if num < 2:
        raise ValueError(f"torus_scene: num must be >= 2, got {num}")
    g = torch.Generator().manual_seed(seed)
    n_torus = num if not ground else int(num * 0.7)
    n_ground = num - n_torus
    # torus surface: u around the ring, v around the tube
    u = torch.rand(n_torus, generator=g) * 2 * math.pi
    v = torch.rand(n_torus, generator=g) * 2 * math.pi
    ring = torch.stack([torch.cos(u), torch.zeros_like(u), torch.sin(u)], -1)
    normal = torch.cos(v)[:, None] * ring + torch.sin(v)[:, None] * torch.tensor([0.0, -1.0, 0.0])
    means_t = major * ring + minor * normal
    tangent_u = torch.stack([-torch.sin(u), torch.zeros_like(u), torch.cos(u)], -1)
    tangent_v = torch.linalg.cross(normal, tangent_u)
    rot_t = torch.stack([tangent_u, tangent_v, normal], -1)  # columns: local x, y, z
    density = math.sqrt(4 * math.pi**2 * major * minor / n_torus)
    scales_t = torch.stack([torch.full_like(u, 0.9 * density), torch.full_like(u, 0.9 * density),
                            torch.full_like(u, 0.1 * density)], -1)
    stripes = (u / (2 * math.pi) * 3 + 0.15 * torch.sin(v * 3)) % 1.0
    colors_t = 0.15 + 0.8 * _hue_to_rgb(stripes)
    parts_means, parts_rot, parts_scales, parts_colors = [means_t], [rot_t], [scales_t], [colors_t]
    if n_ground:
        r = (major + 2.2 * minor) * 1.6 * torch.sqrt(torch.rand(n_ground, generator=g))
        a = torch.rand(n_ground, generator=g) * 2 * math.pi
        means_g = torch.stack([r * torch.cos(a), torch.full_like(r, minor), r * torch.sin(a)], -1)
        rot_g = torch.tensor([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]]).expand(n_ground, 3, 3)
        area = math.pi * float(r.max()) ** 2
        s = math.sqrt(area / n_ground)
        scales_g = torch.tensor([0.9 * s, 0.9 * s, 0.05 * s]).expand(n_ground, 3)
        check = ((torch.floor(means_g[:, 0] / 0.4) + torch.floor(means_g[:, 2] / 0.4)) % 2)
        grey = 0.35 + 0.4 * check
        colors_g = grey[:, None].expand(n_ground, 3) * torch.tensor([1.0, 0.97, 0.9])
        parts_means += [means_g]
        parts_rot += [rot_g]
        parts_scales += [scales_g]
        parts_colors += [colors_g]
    means = torch.cat(parts_means)
    quats = rotmat_to_quat(torch.cat(parts_rot))
    scales = torch.cat(parts_scales).contiguous()
    colors = torch.cat(parts_colors)
    n = means.shape[0]
    sh = torch.zeros(n, 4, 3)
    sh[:, 0] = (colors - 0.5) / SH_C0
    sheen = torch.randn(n, 3, 3, generator=g) * 0.04
    sheen[:n_torus, 1] += 0.12  # brighter seen from above (-y)
    sh[:, 1:] = sheen
    opacities = torch.full((n,), 0.95)
    return Gaussians(means, quats, scales, opacities, sh)


def orbit_camera(azimuth_deg: float, elevation_deg: float, distance: float, *, width: int,
                 height: int, fov_x_deg: float = 50.0,
                 target: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> Camera:
    """Camera on a sphere around ``target`` in the y-down world, looking at it.

    Elevation is measured above the horizontal plane (towards -y)."""
    az, el = math.radians(azimuth_deg), math.radians(elevation_deg)
    t = torch.tensor(target)
    eye = t + distance * torch.tensor([math.cos(el) * math.sin(az), -math.sin(el),
                                       -math.cos(el) * math.cos(az)])
    fx = 0.5 * width / math.tan(math.radians(fov_x_deg) / 2)
    return Camera.look_at(eye, t, torch.tensor([0.0, -1.0, 0.0]), fx=fx, width=width,
                          height=height)


def frame_scene(gaussians: Gaussians, azimuth_deg: float = 30.0, elevation_deg: float = 25.0,
                *, width: int = 512, height: int = 384, fov_x_deg: float = 50.0) -> Camera:
    """A camera that sees the whole scene: aimed at the median of the means, far enough that
    the radius holding 98% of them fits the horizontal and vertical field of view."""
    if gaussians.num == 0:
        raise ValueError("frame_scene: the scene has no Gaussians")
    means = gaussians.means.detach().float()
    centre = means.median(dim=0).values
    radius = torch.quantile((means - centre).norm(dim=-1)[:200_000], 0.98).item()
    fov_y = 2 * math.atan(math.tan(math.radians(fov_x_deg) / 2) * height / width)
    half = min(math.radians(fov_x_deg), fov_y) / 2
    distance = max(radius, 1e-3) / math.sin(half) * 1.05
    return orbit_camera(azimuth_deg, elevation_deg, distance, width=width, height=height,
                        fov_x_deg=fov_x_deg, target=tuple(centre.tolist()))

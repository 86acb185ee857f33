"""Which body vertices the camera sees, and what the image holds where they project.

Pure geometry and sampling (no parameters), shared by the Human Gaussian Decoder's pixel
branch and the scene filter's depth-tested margin (:mod:`gush3r.stream.decode`):

- :func:`point_zbuffer`: the nearest depth per pixel of a point set (a z-buffer of points,
  min-pooled over a small window so a mesh's vertices close the gaps between them);
- :func:`vertex_normals`: area-weighted vertex normals of triangle meshes;
- :func:`vertex_visibility`: a vertex is seen when it lies in the image in front of the
  camera, faces it, is no farther than ``tolerance`` metres behind the nearest vertex (of
  anyone) in its own pixel, and no farther than ``hole_tolerance`` behind the nearest in the
  pixels around it (the gaps between a mesh's vertices let far surfaces through one pixel,
  not a window; a window alone would hide the flanks of curved limbs);
- :func:`sample_at`: bilinear samples of a feature map at pixel positions;
- :func:`body_margin`: the pixels near projected body vertices whose depth is the body's
  (the scene filter drops them: body pixels a human mask missed).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor

from gush3r.camera import Camera
from gush3r.typing import Bool, Float, Int

__all__ = ["body_margin", "point_zbuffer", "sample_at", "vertex_normals", "vertex_visibility"]


def _inside(uv: Tensor, z: Tensor, size: tuple[int, int]) -> Tensor:
    H, W = size
    return ((z > 1e-6) & (uv[..., 0] >= 0) & (uv[..., 0] < W) & (uv[..., 1] >= 0)
            & (uv[..., 1] < H) & torch.isfinite(uv).all(-1))


def point_zbuffer(uv: Float[Tensor, "N 2"], z: Float[Tensor, " N"], size: tuple[int, int],
                  window: int = 3) -> Float[Tensor, "H W"]:
    """``(H, W)`` the smallest depth of the points ``(uv, z)`` falling in each pixel, then the
    smallest over a ``window x window`` neighbourhood (odd; 1: none); ``inf`` where none.
    Points behind the camera or outside the image are ignored."""
    H, W = size
    ok = _inside(uv, z, size)
    pix = (uv[ok, 1].floor().long() * W + uv[ok, 0].floor().long())
    zb = torch.full((H * W,), torch.inf, dtype=z.dtype, device=z.device)
    zb = zb.scatter_reduce(0, pix, z[ok], reduce="amin")
    return _min_pool(zb.view(H, W), window)


def _min_pool(zb: Tensor, window: int) -> Tensor:
    """``(H, W)`` the smallest value over each ``window x window`` neighbourhood."""
    if window < 1 or window % 2 == 0:
        raise ValueError(f"point_zbuffer: window must be odd and >= 1, got {window}")
    if window == 1:
        return zb
    return -F.max_pool2d(-zb[None, None], window, stride=1, padding=window // 2)[0, 0]


def vertex_normals(vertices: Float[Tensor, "B V 3"], faces: Int[Tensor, "F 3"]
                   ) -> Float[Tensor, "B V 3"]:
    """Unit vertex normals of ``B`` meshes sharing ``faces`` (area-weighted face normals;
    a vertex in no face gets zero)."""
    f = faces.to(vertices.device).long()
    a, b, c = vertices[:, f[:, 0]], vertices[:, f[:, 1]], vertices[:, f[:, 2]]
    fn = torch.cross(b - a, c - a, dim=-1)  # length = twice the area
    n = torch.zeros_like(vertices)
    for i in range(3):
        n = n.index_add(1, f[:, i], fn)
    return F.normalize(n, dim=-1, eps=1e-12)


def vertex_visibility(points: Float[Tensor, "K V 3"], camera: Camera, *,
                      normals: Float[Tensor, "K V 3"] | None = None, tolerance: float = 0.08,
                      window: int = 3, hole_tolerance: float = 0.15
                      ) -> tuple[Float[Tensor, "K V 2"], Bool[Tensor, "K V"]]:
    """The pixels of K people's vertices and whether ``camera`` sees each.

    Args:
        points: ``(K, V, 3)`` posed vertices in the world frame (metres).
        camera: the frame's camera (:meth:`~gush3r.camera.Camera.project`; its size is the
            image's).
        normals: ``(K, V, 3)`` their unit normals (world frame): a vertex whose normal
            points away from the camera is not seen (None: no facing test).
        tolerance: metres a vertex may lie behind the nearest vertex (of anyone) in its
            pixel and still count as seen.
        window, hole_tolerance: metres it may lie behind the nearest in the ``window x
            window`` pixels around it (:func:`point_zbuffer`).

    Returns:
        ``uv (K, V, 2)`` pixel positions (the camera's dtype) and ``visible (K, V)`` bool.
    """
    if points.ndim != 3 or points.shape[-1] != 3:
        raise ValueError(f"vertex_visibility: points must be (K, V, 3), got "
                         f"{tuple(points.shape)}")
    K, V = points.shape[:2]
    size = (camera.height, camera.width)
    flat_uv, flat_z = camera.project(points.reshape(-1, 3).to(camera.K))
    uv, z = flat_uv.reshape(K, V, 2), flat_z.reshape(K, V)
    inside = _inside(uv, z, size)
    if K == 0:
        return uv, inside
    H, W = size
    u = uv[..., 0].floor().long().clamp(0, W - 1)
    v = uv[..., 1].floor().long().clamp(0, H - 1)
    own = point_zbuffer(flat_uv, flat_z, size, 1)
    around = _min_pool(own, window)
    visible = inside & (z <= own[v, u] + tolerance) & (z <= around[v, u] + hole_tolerance)
    if normals is not None:  # the normal points back at the camera
        to_vertex = points.to(camera.K) - camera.c2w[:3, 3]
        visible &= (normals.to(camera.K) * to_vertex).sum(-1) < 0
    return uv, visible


def sample_at(features: Float[Tensor, "1 C H W"], uv: Float[Tensor, "*B 2"]
              ) -> Float[Tensor, "*B C"]:
    """Bilinear samples of ``features (1, C, H, W)`` at pixel positions ``uv (..., 2)``
    (centres at ``+0.5``; positions outside take the border's values). Differentiable in
    both."""
    if features.ndim != 4 or features.shape[0] != 1:
        raise ValueError(f"sample_at: features must be (1, C, H, W), got "
                         f"{tuple(features.shape)}")
    H, W = features.shape[-2:]
    lead = uv.shape[:-1]
    g = uv.reshape(1, 1, -1, 2).to(features)
    g = torch.stack((2 * g[..., 0] / W - 1, 2 * g[..., 1] / H - 1), -1)
    out = F.grid_sample(features, g, mode="bilinear", padding_mode="border",
                        align_corners=False)  # (1, C, 1, N)
    return out[0, :, 0].transpose(0, 1).reshape(*lead, features.shape[1])


def body_margin(uv: Float[Tensor, "N 2"], z: Float[Tensor, " N"],
                depth: Float[Tensor, "H W"], margin: int, tolerance: float = math.inf
                ) -> Bool[Tensor, "H W"]:
    """``(H, W)`` bool: the pixels within ``margin`` pixels of a projected body vertex
    ``(uv, z)`` whose ``depth`` is within ``tolerance`` (relative) of the nearest such vertex's
    depth: body pixels. A pixel nearer than that (an occluder) or farther (the background
    around a person) is not one. ``tolerance = inf``: every pixel of the margin (``depth``
    then only gives the size)."""
    if margin < 0:
        raise ValueError(f"body_margin: margin must be >= 0, got {margin}")
    size = tuple(depth.shape)
    near = point_zbuffer(uv, z, size, 2 * margin + 1)
    out = torch.isfinite(near)
    if math.isfinite(tolerance):
        d = depth.to(near)
        out &= (d - near).abs() <= tolerance * near
    return out

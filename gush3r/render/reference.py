"""The ``reference`` backend: a dense float64 pure-torch renderer, the oracle of the tests.

Every Gaussian is evaluated at every pixel (memory O(H W N): for small scenes only), sorted
by depth, with exactly the rules of the tiled backends: the same projection, culling,
opacity-aware screen boxes and 16x16 tile reach, alpha clamp and skip, and early stop.
Gradients come from torch autograd. It shares only the SH basis (:mod:`gush3r.sh`) and the
quaternion formula (:mod:`gush3r.rotation`) with the rest of the package, both tested on
their own; the C++ backend has its own copies of both.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from gush3r.render.settings import TILE_SIZE, RasterSettings
from gush3r.rotation import quat_to_rotmat
from gush3r.sh import sh_basis


def project_reference(means, quats, scales, opacities, viewmat, K, width, height,
                      settings: RasterSettings):
    """Projection in the dtype of the inputs. Returns mean2d (N,2), conic (N,2,2), depth (N,),
    radii (N,2) long and valid (N,) bool."""
    W, w = viewmat[:3, :3], viewmat[:3, 3]
    t = means @ W.T + w
    tz = t[:, 2]
    q = quats / quats.norm(dim=-1, keepdim=True)
    M = quat_to_rotmat(q) * scales[:, None, :]
    cov_c = W @ (M @ M.transpose(1, 2)) @ W.T
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    tan_x, tan_y = 0.5 * width / fx, 0.5 * height / fy
    ux = (t[:, 0] / tz).clamp(-(cx / fx + 0.3 * tan_x), (width - cx) / fx + 0.3 * tan_x)
    uy = (t[:, 1] / tz).clamp(-(cy / fy + 0.3 * tan_y), (height - cy) / fy + 0.3 * tan_y)
    zero = torch.zeros_like(tz)
    J = torch.stack([fx / tz, zero, -fx * ux / tz, zero, fy / tz, -fy * uy / tz], -1)
    J = J.reshape(-1, 2, 3)
    cov2 = J @ cov_c @ J.transpose(1, 2)
    cov2 = cov2 + settings.eps2d * torch.eye(2, dtype=cov2.dtype, device=cov2.device)
    det = cov2[:, 0, 0] * cov2[:, 1, 1] - cov2[:, 0, 1] * cov2[:, 1, 0]
    valid = (tz >= settings.near_plane) & (tz <= settings.far_plane) & (det > 0)
    valid = valid & (opacities >= settings.alpha_min)
    safe_det = torch.where(valid, det, torch.ones_like(det))
    conic = torch.stack([cov2[:, 1, 1], -cov2[:, 0, 1], -cov2[:, 1, 0], cov2[:, 0, 0]], -1)
    conic = (conic / safe_det[:, None]).reshape(-1, 2, 2)
    mean2d = torch.stack([fx * t[:, 0] / tz + cx, fy * t[:, 1] / tz + cy], -1)
    with torch.no_grad():
        op = opacities.clamp_min(settings.alpha_min)
        extend = torch.sqrt(2 * torch.log(op / settings.alpha_min)).clamp(max=3.33)
        radii = torch.stack([torch.ceil(extend * cov2[:, 0, 0].clamp_min(0).sqrt()),
                             torch.ceil(extend * cov2[:, 1, 1].clamp_min(0).sqrt())], -1)
        valid = valid & (radii > 0).any(-1)
        m = mean2d.detach()
        valid = valid & (m[:, 0] + radii[:, 0] > 0) & (m[:, 0] - radii[:, 0] < width)
        valid = valid & (m[:, 1] + radii[:, 1] > 0) & (m[:, 1] - radii[:, 1] < height)
    return mean2d, conic, tz, radii.long(), valid


def render_reference(means: Tensor, quats: Tensor, scales: Tensor, opacities: Tensor,
                     sh: Tensor, viewmat: Tensor, K: Tensor, width: int, height: int,
                     sh_degree: int, settings: RasterSettings, want_rgb: bool = True,
                     want_depth: bool = True):
    """One camera, float64. Returns accumulated colour (H,W,3) or None, accumulated depth
    (H,W) or None (not divided by alpha) and alpha (H,W)."""
    f64 = torch.float64
    means, quats, scales = means.to(f64), quats.to(f64), scales.to(f64)
    opacities, sh = opacities.to(f64), sh.to(f64)
    viewmat, K = viewmat.detach().to(f64), K.detach().to(f64)
    mean2d, conic, depth, radii, valid = project_reference(
        means, quats, scales, opacities, viewmat, K, width, height, settings)

    campos = -viewmat[:3, :3].T @ viewmat[:3, 3]
    v = means - campos
    dirs = v / v.norm(dim=-1, keepdim=True).clamp_min(1e-30)
    nb = (sh_degree + 1) ** 2
    colors = (sh_basis(sh_degree, dirs)[:, :, None] * sh[:, :nb, :]).sum(1) + 0.5
    colors = colors.clamp_min(0.0)

    order = torch.argsort(depth.detach(), stable=True)
    order = order[valid[order]]
    mean2d, conic, depth, radii = mean2d[order], conic[order], depth[order], radii[order]
    colors, op = colors[order], opacities[order]
    alpha, _reach, ok = _pixel_alphas(mean2d, conic, radii, op, width, height, settings)
    a = torch.where(ok, alpha, torch.zeros_like(alpha))
    with torch.no_grad():
        t_next = torch.cumprod(1 - a, dim=1)
        fin = ok & (t_next <= settings.transmittance_min)
        stopped = torch.cumsum(fin.to(torch.int64), dim=1) > 0
        keep = ok & ~stopped
    a = torch.where(keep, a, torch.zeros_like(a))
    one_minus = 1 - a
    trans = torch.cumprod(torch.cat([torch.ones_like(a[:, :1]), one_minus[:, :-1]], 1), 1)
    wgt = a * trans  # (P,N)
    alpha_img = wgt.sum(1).reshape(height, width)
    rgb = (wgt @ colors).reshape(height, width, 3) if want_rgb else None
    dep = (wgt @ depth).reshape(height, width) if want_depth else None
    return rgb, dep, alpha_img


def _pixel_alphas(mean2d: Tensor, conic: Tensor, radii: Tensor, op: Tensor, width: int,
                  height: int, settings: RasterSettings) -> tuple[Tensor, Tensor, Tensor]:
    """Every pixel against every (depth-sorted, valid) Gaussian: alpha (P,N) = min(alpha_max,
    op exp(-sigma)), reach (P,N), True where the Gaussian's tiles reach the pixel and
    sigma >= 0, and ok (P,N) = reach and alpha >= alpha_min (not skipped). P = H W in
    row-major order."""
    dev, f64 = mean2d.device, mean2d.dtype
    ys, xs = torch.meshgrid(torch.arange(height, device=dev), torch.arange(width, device=dev),
                            indexing="ij")
    pix = torch.stack([xs, ys], -1).reshape(-1, 2).to(f64) + 0.5  # (P,2)
    d = mean2d[None, :, :] - pix[:, None, :]  # (P,N,2)
    sigma = 0.5 * (conic[None, :, 0, 0] * d[..., 0] ** 2 + conic[None, :, 1, 1] * d[..., 1] ** 2) \
        + conic[None, :, 0, 1] * d[..., 0] * d[..., 1]
    raw = op[None, :] * torch.exp(-sigma)
    alpha = raw.clamp(max=settings.alpha_max)

    with torch.no_grad():  # tile reach: the tiles the box mean +- radius touches
        ts = TILE_SIZE
        tiles_x, tiles_y = math.ceil(width / ts), math.ceil(height / ts)
        m = mean2d.detach()
        x0 = torch.floor((m[:, 0] - radii[:, 0]) / ts).clamp(0, tiles_x)
        x1 = torch.ceil((m[:, 0] + radii[:, 0]) / ts).clamp(0, tiles_x)
        y0 = torch.floor((m[:, 1] - radii[:, 1]) / ts).clamp(0, tiles_y)
        y1 = torch.ceil((m[:, 1] + radii[:, 1]) / ts).clamp(0, tiles_y)
        ptx = torch.div(pix[:, 0] - 0.5, ts, rounding_mode="floor")[:, None]
        pty = torch.div(pix[:, 1] - 0.5, ts, rounding_mode="floor")[:, None]
        reach = (ptx >= x0) & (ptx < x1) & (pty >= y0) & (pty < y1)
        reach = reach & (sigma >= 0)
        ok = reach & (alpha >= settings.alpha_min)
    return alpha, reach, ok


def knife_edge_pixels(means: Tensor, quats: Tensor, scales: Tensor, opacities: Tensor,
                      viewmat: Tensor, K: Tensor, width: int, height: int,
                      settings: RasterSettings, rel: float = 1e-5) -> Tensor:
    """Pixels (H,W) bool whose compositing takes a decision within ``rel`` (relative) of a
    threshold, in float64: a reached Gaussian whose alpha lies within rel * alpha_min of
    alpha_min (skipped or not), or a transmittance step within rel * T_min of T_min (early
    stop or not). There a float32 renderer may decide the other way and differ by up to about
    one alpha_min-weighted contribution; everywhere else it must match the oracle closely."""
    f64 = torch.float64
    with torch.no_grad():
        means, quats, scales = means.to(f64), quats.to(f64), scales.to(f64)
        opacities, viewmat, K = opacities.to(f64), viewmat.to(f64), K.to(f64)
        mean2d, conic, depth, radii, valid = project_reference(
            means, quats, scales, opacities, viewmat, K, width, height, settings)
        order = torch.argsort(depth, stable=True)
        order = order[valid[order]]
        alpha, reach, ok = _pixel_alphas(mean2d[order], conic[order], radii[order],
                                         opacities[order], width, height, settings)
        near_amin = reach & ((alpha - settings.alpha_min).abs() <= rel * settings.alpha_min)
        a = torch.where(ok, alpha, torch.zeros_like(alpha))
        t_next = torch.cumprod(1 - a, dim=1)
        tmin = settings.transmittance_min
        near_tmin = ok & ((t_next - tmin).abs() <= rel * tmin)
        return (near_amin | near_tmin).any(1).reshape(height, width)

"""The ``reference`` backend: a dense float64 pure-torch renderer, the oracle of the tests.

Every Gaussian is evaluated at every pixel (memory O(H W N): for small scenes only), sorted
by depth, with exactly the rules of the tiled backends: the same projection, culling,
opacity-aware screen boxes and 16x16 tile reach, alpha clamp and skip, and early stop.
Gradients come from torch autograd. It shares only the SH basis (:mod:`gush3r.sh`) and the
quaternion formula (:mod:`gush3r.rotation`) with the rest of the package, both tested on
their own; the C++ backend has its own copies of both.

It is built from one function per stage of the tiled pipeline, so that the tests can check
each C++ kernel on its own against the same rules (tests/test_render_kernels.py):
projection (:func:`project_reference`, :func:`screen_radii`, :func:`sh_colors`), tile boxes
and depth order (:func:`tile_rects`, :func:`depth_order`), and compositing
(:func:`splat_alphas`, :func:`composite`).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from gush3r.render.settings import TILE_SIZE, RasterConfig
from gush3r.rotation import quat_to_rotmat
from gush3r.sh import sh_basis


def project_reference(means, quats, scales, opacities, viewmat, K, width, height,
                      settings: RasterConfig):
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
        radii = screen_radii(cov2, opacities, settings)
        valid = valid & (radii > 0).any(-1)
        m = mean2d.detach()
        valid = valid & (m[:, 0] + radii[:, 0] > 0) & (m[:, 0] - radii[:, 0] < width)
        valid = valid & (m[:, 1] + radii[:, 1] > 0) & (m[:, 1] - radii[:, 1] < height)
    return mean2d, conic, tz, radii.long(), valid


@torch.no_grad()
def screen_radii(cov2: Tensor, opacities: Tensor, settings: RasterConfig) -> Tensor:
    """The opacity-aware half-sides (N,2) of each splat's screen box, in whole pixels (float,
    not yet culled): ceil(e sqrt(cov_xx)), ceil(e sqrt(cov_yy)), with e where
    opacity exp(-e^2/2) = alpha_min, at most 3.33. cov2 (N,2,2) includes eps2d."""
    op = opacities.clamp_min(settings.alpha_min)
    extend = torch.sqrt(2 * torch.log(op / settings.alpha_min)).clamp(max=3.33)
    return torch.stack([torch.ceil(extend * cov2[:, 0, 0].clamp_min(0).sqrt()),
                        torch.ceil(extend * cov2[:, 1, 1].clamp_min(0).sqrt())], -1)


def sh_colors(means: Tensor, sh: Tensor, viewmat: Tensor, sh_degree: int) -> Tensor:
    """View-dependent colours (N,3) = max(0, 0.5 + SH(dir)), dir the unit vector from the
    camera centre to each mean (N,3); sh (N,K,3), bands above sh_degree unused."""
    campos = -viewmat[:3, :3].T @ viewmat[:3, 3]
    v = means - campos
    dirs = v / v.norm(dim=-1, keepdim=True).clamp_min(1e-30)
    nb = (sh_degree + 1) ** 2
    colors = (sh_basis(sh_degree, dirs)[:, :, None] * sh[:, :nb, :]).sum(1) + 0.5
    return colors.clamp_min(0.0)


@torch.no_grad()
def depth_order(depth: Tensor, valid: Tensor) -> Tensor:
    """Indices (M,) of the valid Gaussians by increasing depth, ties in index order."""
    order = torch.argsort(depth.detach(), stable=True)
    return order[valid[order]]


@torch.no_grad()
def tile_rects(mean2d: Tensor, radii: Tensor, width: int, height: int
               ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """The 16x16 tiles each screen box mean +- radius touches: tiles [x0, x1) x [y0, y1),
    four (N,) tensors in the dtype of mean2d (N,2) (computed in it: float32 means2d give the
    C++ kernel's exact boxes), clamped to the tile grid. radii (N,2)."""
    ts = TILE_SIZE
    tiles_x, tiles_y = math.ceil(width / ts), math.ceil(height / ts)
    m = mean2d.detach()
    x0 = torch.floor((m[:, 0] - radii[:, 0]) / ts).clamp(0, tiles_x)
    x1 = torch.ceil((m[:, 0] + radii[:, 0]) / ts).clamp(0, tiles_x)
    y0 = torch.floor((m[:, 1] - radii[:, 1]) / ts).clamp(0, tiles_y)
    y1 = torch.ceil((m[:, 1] + radii[:, 1]) / ts).clamp(0, tiles_y)
    return x0, x1, y0, y1


def pixel_centres(width: int, height: int, dtype: torch.dtype, device=None) -> Tensor:
    """Pixel centres (P,2) as (x + 0.5, y + 0.5), P = H W in row-major order."""
    ys, xs = torch.meshgrid(torch.arange(height, device=device),
                            torch.arange(width, device=device), indexing="ij")
    return torch.stack([xs, ys], -1).reshape(-1, 2).to(dtype) + 0.5


def splat_alphas(mean2d: Tensor, conic: Tensor, op: Tensor, pix: Tensor,
                 settings: RasterConfig) -> tuple[Tensor, Tensor]:
    """Every pixel (P,2) against every splat (mean2d (N,2), conic (N,2,2), opacity (N,)):
    sigma (P,N) = 0.5 d^T conic d (d = mean - pixel; the off-diagonal is read from
    conic[:, 0, 1]) and alpha (P,N) = min(alpha_max, op exp(-sigma))."""
    d = mean2d[None, :, :] - pix[:, None, :]  # (P,N,2)
    sigma = 0.5 * (conic[None, :, 0, 0] * d[..., 0] ** 2 + conic[None, :, 1, 1] * d[..., 1] ** 2) \
        + conic[None, :, 0, 1] * d[..., 0] * d[..., 1]
    raw = op[None, :] * torch.exp(-sigma)
    return sigma, raw.clamp(max=settings.alpha_max)


def composite(alpha: Tensor, ok: Tensor, settings: RasterConfig) -> tuple[Tensor, Tensor]:
    """Front-to-back compositing of depth-sorted splats at P pixels: alpha (P,N), ok (P,N)
    where a splat reaches the pixel and is not skipped (alpha >= alpha_min). A pixel stops
    before the splat that would bring its transmittance to transmittance_min or below.
    Returns the alphas taken (P,N) (0 where skipped or stopped) and the weights (P,N)
    a_i prod_{j<i} (1 - a_j); the final transmittance is prod (1 - taken)."""
    a = torch.where(ok, alpha, torch.zeros_like(alpha))
    with torch.no_grad():
        t_next = torch.cumprod(1 - a, dim=1)
        fin = ok & (t_next <= settings.transmittance_min)
        stopped = torch.cumsum(fin.to(torch.int64), dim=1) > 0
        keep = ok & ~stopped
    a = torch.where(keep, a, torch.zeros_like(a))
    one_minus = 1 - a
    trans = torch.cumprod(torch.cat([torch.ones_like(a[:, :1]), one_minus[:, :-1]], 1), 1)
    return a, a * trans


def threshold_pixels(alpha: Tensor, reach: Tensor, ok: Tensor, settings: RasterConfig,
                     rel: float = 1e-5) -> Tensor:
    """Pixels (P,) bool whose compositing takes a decision within ``rel`` (relative) of a
    threshold: a reached splat whose alpha lies within rel * alpha_min of alpha_min, or a
    transmittance step within rel * T_min of T_min. alpha, reach, ok (P,N) as
    :func:`splat_alphas` and :func:`composite` take them, depth-sorted."""
    near_amin = reach & ((alpha - settings.alpha_min).abs() <= rel * settings.alpha_min)
    a = torch.where(ok, alpha, torch.zeros_like(alpha))
    t_next = torch.cumprod(1 - a, dim=1)
    tmin = settings.transmittance_min
    near_tmin = ok & ((t_next - tmin).abs() <= rel * tmin)
    return (near_amin | near_tmin).any(1)


def render_reference(means: Tensor, quats: Tensor, scales: Tensor, opacities: Tensor,
                     sh: Tensor, viewmat: Tensor, K: Tensor, width: int, height: int,
                     sh_degree: int, settings: RasterConfig, want_rgb: bool = True,
                     want_depth: bool = True):
    """One camera, float64. Returns accumulated colour (H,W,3) or None, accumulated depth
    (H,W) or None (not divided by alpha) and alpha (H,W)."""
    f64 = torch.float64
    means, quats, scales = means.to(f64), quats.to(f64), scales.to(f64)
    opacities, sh = opacities.to(f64), sh.to(f64)
    viewmat, K = viewmat.detach().to(f64), K.detach().to(f64)
    mean2d, conic, depth, radii, valid = project_reference(
        means, quats, scales, opacities, viewmat, K, width, height, settings)
    colors = sh_colors(means, sh, viewmat, sh_degree)

    order = depth_order(depth, valid)
    mean2d, conic, depth, radii = mean2d[order], conic[order], depth[order], radii[order]
    colors, op = colors[order], opacities[order]
    alpha, _reach, ok = _pixel_alphas(mean2d, conic, radii, op, width, height, settings)
    _taken, wgt = composite(alpha, ok, settings)  # (P,N)
    alpha_img = wgt.sum(1).reshape(height, width)
    rgb = (wgt @ colors).reshape(height, width, 3) if want_rgb else None
    dep = (wgt @ depth).reshape(height, width) if want_depth else None
    return rgb, dep, alpha_img


def _pixel_alphas(mean2d: Tensor, conic: Tensor, radii: Tensor, op: Tensor, width: int,
                  height: int, settings: RasterConfig) -> tuple[Tensor, Tensor, Tensor]:
    """Every pixel against every (depth-sorted, valid) Gaussian: alpha (P,N) = min(alpha_max,
    op exp(-sigma)), reach (P,N), True where the Gaussian's tiles reach the pixel and
    sigma >= 0, and ok (P,N) = reach and alpha >= alpha_min (not skipped). P = H W in
    row-major order."""
    pix = pixel_centres(width, height, mean2d.dtype, mean2d.device)  # (P,2)
    sigma, alpha = splat_alphas(mean2d, conic, op, pix, settings)
    with torch.no_grad():  # tile reach: the tiles the box mean +- radius touches
        x0, x1, y0, y1 = tile_rects(mean2d, radii, width, height)
        ptx = torch.div(pix[:, 0] - 0.5, TILE_SIZE, rounding_mode="floor")[:, None]
        pty = torch.div(pix[:, 1] - 0.5, TILE_SIZE, rounding_mode="floor")[:, None]
        reach = (ptx >= x0) & (ptx < x1) & (pty >= y0) & (pty < y1)
        reach = reach & (sigma >= 0)
        ok = reach & (alpha >= settings.alpha_min)
    return alpha, reach, ok


def knife_edge_pixels(means: Tensor, quats: Tensor, scales: Tensor, opacities: Tensor,
                      viewmat: Tensor, K: Tensor, width: int, height: int,
                      settings: RasterConfig, rel: float = 1e-5) -> Tensor:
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
        order = depth_order(depth, valid)
        alpha, reach, ok = _pixel_alphas(mean2d[order], conic[order], radii[order],
                                         opacities[order], width, height, settings)
        return threshold_pixels(alpha, reach, ok, settings, rel).reshape(height, width)

"""The ``cpu`` backend: autograd functions over the C++ extension.

Two differentiable stages, each with a C++ forward and backward:

- :class:`ProjectGaussians`: 3D Gaussians -> screen-space means, conics, depths and
  view-dependent colours (SH), plus integer radii (culled Gaussians have radii 0).
- :class:`RasterizeSplats`: screen-space splats with per-Gaussian features (N, F), F <= 4,
  -> composited features (H, W, F) and alpha (H, W).
"""

from __future__ import annotations

import torch
from torch import Tensor
from torch.autograd.function import once_differentiable

from gush3r.render._extension import load_extension
from gush3r.render.settings import RasterConfig


class ProjectGaussians(torch.autograd.Function):
    """means (N,3), quats (N,4), scales (N,3), opacities (N,), sh (N,K,3), viewmat (4,4),
    K (3,3) -> means2d (N,2), conics (N,3), depths (N,), radii (N,2) int32, colors (N,3).

    Differentiable w.r.t. means, quats, scales and sh (opacities only cull here; their
    gradient comes from the rasterization stage). The camera is not differentiated."""

    @staticmethod
    def forward(ctx, means, quats, scales, opacities, sh, viewmat, K, width, height, sh_degree,
                settings: RasterConfig):
        ext = load_extension()
        means2d, conics, depths, radii, colors = ext.project_forward(
            means, quats, scales, opacities, sh, viewmat, K, width, height, sh_degree,
            settings.eps2d, settings.near_plane, settings.far_plane, settings.alpha_min,
        )
        ctx.save_for_backward(means, quats, scales, sh, viewmat, K, radii)
        ctx.cfg = (width, height, sh_degree, settings)
        ctx.mark_non_differentiable(radii)
        return means2d, conics, depths, radii, colors

    @staticmethod
    @once_differentiable
    def backward(ctx, v_means2d, v_conics, v_depths, _v_radii, v_colors):
        means, quats, scales, sh, viewmat, K, radii = ctx.saved_tensors
        width, height, sh_degree, settings = ctx.cfg
        n = means.shape[0]
        zeros = means.new_zeros
        v_means2d = zeros(n, 2) if v_means2d is None else v_means2d
        v_conics = zeros(n, 3) if v_conics is None else v_conics
        v_depths = zeros(n) if v_depths is None else v_depths
        v_colors = zeros(n, 3) if v_colors is None else v_colors
        v_means, v_quats, v_scales, v_sh = load_extension().project_backward(
            means, quats, scales, sh, viewmat, K, width, height, sh_degree, settings.eps2d,
            settings.near_plane, settings.far_plane, radii, v_means2d, v_conics, v_depths,
            v_colors,
        )
        return (v_means, v_quats, v_scales, None, v_sh) + (None,) * 6


class RasterizeSplats(torch.autograd.Function):
    """means2d (N,2), conics (N,3), opacities (N,), feats (N,F), depths (N,) (sort keys only),
    radii (N,2) int32 -> out (H,W,F) = sum_i w_i feats_i and alpha (H,W) = sum_i w_i."""

    @staticmethod
    def forward(ctx, means2d, conics, opacities, feats, depths, radii, width, height,
                settings: RasterConfig):
        ext = load_extension()
        toff, tlist, psrc, goff = ext.bin_gaussians(means2d, depths, radii, width, height)
        out, t_final, last = ext.rasterize_forward(
            means2d, conics, opacities, feats, radii, toff, tlist, width, height,
            settings.alpha_min, settings.alpha_max, settings.transmittance_min,
        )
        ctx.save_for_backward(means2d, conics, opacities, feats, radii, toff, tlist, psrc, goff,
                              t_final, last)
        ctx.cfg = (width, height, settings)
        return out, 1.0 - t_final

    @staticmethod
    @once_differentiable
    def backward(ctx, g_out, g_alpha):
        means2d, conics, opacities, feats, radii, toff, tlist, psrc, goff, t_final, last = (
            ctx.saved_tensors
        )
        width, height, settings = ctx.cfg
        g_out = torch.zeros_like(t_final).unsqueeze(-1).expand(-1, -1, feats.shape[1]) \
            if g_out is None else g_out
        g_alpha = torch.zeros_like(t_final) if g_alpha is None else g_alpha
        v_m2, v_con, v_op, v_feat = load_extension().rasterize_backward(
            means2d, conics, opacities, feats, radii, toff, tlist, psrc, goff, t_final, last,
            g_out.float(), g_alpha.float(), width, height, settings.alpha_min, settings.alpha_max,
        )
        return v_m2, v_con, v_op, v_feat, None, None, None, None, None


def render_cpu(
    means: Tensor, quats: Tensor, scales: Tensor, opacities: Tensor, sh: Tensor,
    viewmat: Tensor, K: Tensor, width: int, height: int, sh_degree: int,
    settings: RasterConfig, want_rgb: bool, want_depth: bool,
) -> tuple[Tensor | None, Tensor | None, Tensor]:
    """One camera. Returns accumulated colour (H,W,3) or None, accumulated depth (H,W) or None
    (not yet divided by alpha) and alpha (H,W), all float32."""
    f32 = torch.float32
    means, quats, scales = means.to(f32), quats.to(f32), scales.to(f32)
    opacities, sh = opacities.to(f32), sh.to(f32)
    viewmat, K = viewmat.detach().to(f32), K.detach().to(f32)
    means2d, conics, depths, radii, colors = ProjectGaussians.apply(
        means, quats, scales, opacities, sh, viewmat, K, width, height, sh_degree, settings
    )
    parts = []
    if want_rgb:
        parts.append(colors)
    if want_depth:
        parts.append(depths.unsqueeze(-1))
    if not parts:  # alpha only
        parts.append(depths.unsqueeze(-1))
    feats = parts[0] if len(parts) == 1 else torch.cat(parts, dim=-1)
    out, alpha = RasterizeSplats.apply(
        means2d, conics, opacities, feats, depths.detach(), radii, width, height, settings
    )
    rgb = out[..., :3] if want_rgb else None
    depth = out[..., -1] if want_depth else None
    return rgb, depth, alpha

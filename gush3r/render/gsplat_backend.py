"""The ``gsplat`` backend: a thin wrapper over ``gsplat.rasterization`` (CUDA tensors only)."""

from __future__ import annotations

import torch
from torch import Tensor

from gush3r.render.settings import DEFAULT_SETTINGS, TILE_SIZE, RasterConfig

# gsplat's compositing constants are compiled in; only these settings can be passed through
_FIXED = ("alpha_min", "transmittance_min")


def gsplat_available() -> bool:
    try:
        import gsplat  # noqa: F401
    except Exception:
        return False
    return True


def render_gsplat(means: Tensor, quats: Tensor, scales: Tensor, opacities: Tensor, sh: Tensor,
                  viewmats: Tensor, Ks: Tensor, width: int, height: int, sh_degree: int,
                  settings: RasterConfig, want_rgb: bool, want_depth: bool):
    """All cameras at once. viewmats (C,4,4), Ks (C,3,3). Returns accumulated colour
    (C,H,W,3) or None, accumulated depth (C,H,W) or None (not divided by alpha), alpha
    (C,H,W). gsplat clamps alpha at 0.999 whatever ``settings.alpha_max`` says, and its
    alpha_min (1/255) and transmittance_min (1e-4) cannot be changed: other values raise."""
    for name in _FIXED:
        if getattr(settings, name) != getattr(DEFAULT_SETTINGS, name):
            raise ValueError(
                f"backend='gsplat' cannot use RasterConfig.{name}={getattr(settings, name)} "
                f"(gsplat compiles in {getattr(DEFAULT_SETTINGS, name)}); use backend='cpu'"
            )
    try:
        from gsplat import rasterization
    except Exception as exc:  # pragma: no cover - depends on the machine
        raise RuntimeError(
            "backend='gsplat' needs the gsplat package and a CUDA GPU: pip install 'gush3r[gpu]'"
        ) from exc
    mode = {(True, True): "RGB+D", (True, False): "RGB", (False, True): "D",
            (False, False): "D"}[(want_rgb, want_depth)]
    f32 = torch.float32  # gsplat's kernels are float32; the camera is not differentiated
    out, alpha, _meta = rasterization(
        means.to(f32), quats.to(f32), scales.to(f32), opacities.to(f32), sh.to(f32),
        viewmats.detach().to(f32), Ks.detach().to(f32), width, height,
        near_plane=settings.near_plane, far_plane=settings.far_plane, eps2d=settings.eps2d,
        sh_degree=sh_degree, packed=False, tile_size=TILE_SIZE, render_mode=mode,
        rasterize_mode="classic",
    )
    alpha = alpha[..., 0]
    rgb = out[..., :3] if want_rgb else None
    depth = out[..., -1] if want_depth else None
    return rgb, depth, alpha

"""The ``gsplat`` backend: a thin wrapper over ``gsplat.rasterization`` (CUDA tensors only)."""

from __future__ import annotations

from torch import Tensor

from gush3r.render.settings import TILE_SIZE, RasterSettings


def gsplat_available() -> bool:
    try:
        import gsplat  # noqa: F401
    except Exception:
        return False
    return True


def render_gsplat(means: Tensor, quats: Tensor, scales: Tensor, opacities: Tensor, sh: Tensor,
                  viewmats: Tensor, Ks: Tensor, width: int, height: int, sh_degree: int,
                  settings: RasterSettings, want_rgb: bool, want_depth: bool):
    """All cameras at once. viewmats (C,4,4), Ks (C,3,3). Returns accumulated colour
    (C,H,W,3) or None, accumulated depth (C,H,W) or None (not divided by alpha), alpha
    (C,H,W). gsplat clamps alpha at 0.999 whatever ``settings.alpha_max`` says."""
    try:
        from gsplat import rasterization
    except Exception as exc:  # pragma: no cover - depends on the machine
        raise RuntimeError(
            "backend='gsplat' needs the gsplat package and a CUDA GPU: pip install 'gush3r[gpu]'"
        ) from exc
    mode = {(True, True): "RGB+D", (True, False): "RGB", (False, True): "D",
            (False, False): "D"}[(want_rgb, want_depth)]
    out, alpha, _meta = rasterization(
        means, quats, scales, opacities, sh, viewmats, Ks, width, height,
        near_plane=settings.near_plane, far_plane=settings.far_plane, eps2d=settings.eps2d,
        sh_degree=sh_degree, packed=False, tile_size=TILE_SIZE, render_mode=mode,
        rasterize_mode="classic",
    )
    alpha = alpha[..., 0]
    rgb = out[..., :3] if want_rgb else None
    depth = out[..., -1] if want_depth else None
    return rgb, depth, alpha

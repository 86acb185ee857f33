"""Differentiable rendering of 3D Gaussians.

``rasterize(gaussians, camera)`` renders colour, expected depth and alpha with one of three
backends that follow the same rules (see :class:`RasterConfig` and docs/rendering.md):

- ``"cpu"``: the C++ extension (compiled on first use), tiled, multi-threaded, forward and
  backward in C++;
- ``"gsplat"``: ``gsplat.rasterization`` on CUDA tensors;
- ``"reference"``: dense float64 torch, every Gaussian against every pixel (tests, tiny scenes).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from gush3r.camera import Camera
from gush3r.gaussians import Gaussians
from gush3r.render.settings import DEFAULT_SETTINGS, TILE_SIZE, RasterConfig, RasterSettings
from gush3r.typing import Float

__all__ = ["BACKENDS", "RasterConfig", "RasterSettings", "RenderOutput", "TILE_SIZE", "rasterize"]

BACKENDS = ("auto", "cpu", "gsplat", "reference")
_MODES = {"rgb": (True, False), "depth": (False, True), "rgb+depth": (True, True),
          "alpha": (False, False)}


@dataclass
class RenderOutput:
    """What :func:`rasterize` returns. For an unbatched camera: rgb (H,W,3), depth (H,W),
    alpha (H,W); for a batch of C cameras a leading C axis. ``rgb`` or ``depth`` is None when
    the mode did not ask for it. depth is the expected depth sum_i w_i z_i / alpha (z the
    camera-space depth of each Gaussian's mean), 0 where alpha is 0."""

    rgb: Float[Tensor, "*C H W 3"] | None
    depth: Float[Tensor, "*C H W"] | None
    alpha: Float[Tensor, "*C H W"]


def _resolve_backend(backend: str, device: torch.device) -> str:
    if backend not in BACKENDS:
        raise ValueError(f"rasterize: backend must be one of {BACKENDS}, got {backend!r}")
    if backend == "auto":
        if device.type == "cuda":
            from gush3r.render.gsplat_backend import gsplat_available

            if not gsplat_available():
                raise RuntimeError(
                    "rasterize: the Gaussians are on CUDA but gsplat is not installed "
                    "(pip install 'gush3r[gpu]'), or move them to the CPU"
                )
            return "gsplat"
        if device.type == "cpu":
            return "cpu"
        raise ValueError(
            f"rasterize: no tiled backend for device {device}: move the Gaussians to the CPU or a "
            "CUDA GPU, or use backend='reference' for small scenes"
        )
    if backend == "gsplat" and device.type != "cuda":
        raise ValueError("rasterize: backend='gsplat' needs CUDA tensors; use backend='cpu'")
    if backend == "cpu" and device.type != "cpu":
        raise ValueError(f"rasterize: backend='cpu' needs CPU tensors, got device {device}")
    return backend


def _background(background, num_cams: int, dtype, device) -> Tensor:
    if background is None:
        return torch.zeros(num_cams, 3, dtype=dtype, device=device)
    bg = torch.as_tensor(background, dtype=dtype, device=device)
    if bg.shape == (3,):
        return bg.expand(num_cams, 3)
    if bg.shape == (num_cams, 3):
        return bg
    raise ValueError(
        f"rasterize: background must have shape (3,) or ({num_cams}, 3), got {tuple(bg.shape)}"
    )


def _check_values(g: Gaussians, backend: str) -> None:
    # quaternions are normalised inside every backend, so any non-zero norm is accepted
    # (validate rejects zero quaternions whatever the tolerance)
    fields = [getattr(g, f) for f in Gaussians.FIELDS]
    if backend == "cpu" and all(t.dtype == torch.float32 for t in fields):
        # one parallel C++ pass (about 15 ms for 1M Gaussians of degree 3, against 230 for
        # the torch checks); the torch checks run only to name what it found wrong
        from gush3r.render._extension import load_extension

        if load_extension().all_valid(*(t.detach() for t in fields)):
            return
    try:
        g.validate(check_values=True, quat_atol=float("inf"))
    except ValueError as exc:
        raise ValueError(f"rasterize: {exc}") from None


def rasterize(
    gaussians: Gaussians,
    camera: Camera,
    *,
    background: Float[Tensor, "*C 3"] | tuple[float, float, float] | None = None,
    sh_degree: int | None = None,
    backend: str = "auto",
    mode: str = "rgb+depth",
    settings: RasterConfig = DEFAULT_SETTINGS,
    check_inputs: bool = True,
) -> RenderOutput:
    """Renders Gaussians from one camera or a batch of cameras.

    Args:
        gaussians: N Gaussians (means (N,3), quats (N,4) wxyz, scales (N,3), opacities (N,),
            sh (N,K,3)).
        camera: K (3,3) or (C,3,3), c2w (4,4) or (C,4,4), width, height (OpenCV, pixel
            centres at +0.5).
        background: colour (3,) or (C,3) behind the Gaussians; black if None. Differentiable.
        sh_degree: SH degree to evaluate, at most the Gaussians' own; theirs if None.
        backend: "auto" (gsplat for CUDA tensors, else cpu), "cpu", "gsplat" or "reference".
        mode: "rgb+depth", "rgb", "depth" or "alpha".
        settings: projection and compositing constants (defaults: gsplat classic mode).
        check_inputs: raise a ValueError naming the field when an attribute holds NaN/inf,
            a non-positive scale or an opacity outside [0, 1] (one cheap pass over the data;
            turn off in tight loops whose inputs are known good).

    Returns:
        :class:`RenderOutput` with rgb (H,W,3) = sum_i w_i c_i + (1 - alpha) background,
        depth (H,W) and alpha (H,W) (leading C axis for batched cameras); differentiable
        w.r.t. every Gaussian attribute and the background.
    """
    if not isinstance(gaussians, Gaussians):
        raise TypeError(f"rasterize: gaussians must be a Gaussians, got {type(gaussians).__name__}")
    if not isinstance(camera, Camera):
        raise TypeError(f"rasterize: camera must be a Camera, got {type(camera).__name__}")
    if mode not in _MODES:
        raise ValueError(f"rasterize: mode must be one of {tuple(_MODES)}, got {mode!r}")
    want_rgb, want_depth = _MODES[mode]
    own = gaussians.sh_degree
    deg = own if sh_degree is None else int(sh_degree)
    if not 0 <= deg <= own:
        raise ValueError(
            f"rasterize: sh_degree must be in [0, {own}] (the Gaussians' SH degree), got {deg}"
        )
    device = gaussians.means.device
    if camera.K.device != device:
        camera = camera.to(device)
    backend = _resolve_backend(backend, device)
    if check_inputs:
        _check_values(gaussians, backend)
    width, height = int(camera.width), int(camera.height)
    batched = camera.is_batched
    viewmats = camera.viewmat.reshape(-1, 4, 4)
    Ks = camera.K.reshape(-1, 3, 3)
    C = viewmats.shape[0]
    out_dtype = torch.float64 if backend == "reference" else torch.float32
    g = gaussians
    if backend == "gsplat":
        from gush3r.render.gsplat_backend import render_gsplat

        rgb, dep, alpha = render_gsplat(g.means, g.quats, g.scales, g.opacities, g.sh,
                                        viewmats.float(), Ks.float(), width, height, deg,
                                        settings, want_rgb, want_depth)
    else:
        if backend == "cpu":
            from gush3r.render.cpu import render_cpu as render_one
        else:
            from gush3r.render.reference import render_reference as render_one
        outs = [render_one(g.means, g.quats, g.scales, g.opacities, g.sh, viewmats[c], Ks[c],
                           width, height, deg, settings, want_rgb, want_depth) for c in range(C)]
        rgb = torch.stack([o[0] for o in outs]) if want_rgb else None
        dep = torch.stack([o[1] for o in outs]) if want_depth else None
        alpha = torch.stack([o[2] for o in outs])
    if want_rgb:
        bg = _background(background, C, out_dtype, device)
        rgb = rgb + (1.0 - alpha)[..., None] * bg[:, None, None, :]
    if want_depth:
        positive = alpha > 0
        dep = torch.where(positive, dep / torch.where(positive, alpha, torch.ones_like(alpha)),
                          torch.zeros_like(dep))
    if not batched:
        rgb = rgb[0] if rgb is not None else None
        dep = dep[0] if dep is not None else None
        alpha = alpha[0]
    return RenderOutput(rgb=rgb, depth=dep, alpha=alpha)

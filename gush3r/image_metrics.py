"""PSNR and SSIM of images, a mask's bounding box and its dilation (pure torch; the image
metrics below the evaluation, which the stream's refinement uses as losses and crops;
:mod:`gush3r.eval.metrics` re-exports them with LPIPS).

Images are ``(H, W, 3)`` or ``(B, H, W, 3)`` float in ``[0, 1]`` (the layout
:func:`~gush3r.render.rasterize` returns); masks are boolean ``(H, W)`` or ``(B, H, W)``.
Every function returns one number per image: ``(B,)``, or a 0-dim tensor for unbatched
input. Both are differentiable; an empty mask gives NaN (a metric over no pixels), never a
silent 0.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = ["SSIM_C1", "SSIM_C2", "dilate_mask", "gaussian_window", "mask_box", "psnr", "ssim"]

#: SSIM constants of Wang et al. 2004 for a data range of 1 (as 3DGS uses them)
SSIM_C1 = 0.01**2
SSIM_C2 = 0.03**2


def _images(pred: Tensor, target: Tensor, fn: str) -> tuple[Tensor, Tensor, bool]:
    """Check and batch two images: ``(B, H, W, 3)`` each, and whether input was batched."""
    for name, x in (("pred", pred), ("target", target)):
        if not isinstance(x, Tensor) or x.ndim not in (3, 4) or x.shape[-1] != 3:
            shape = tuple(x.shape) if isinstance(x, Tensor) else type(x).__name__
            raise ValueError(f"{fn}: {name} must be (H, W, 3) or (B, H, W, 3), got {shape}")
        if not x.is_floating_point():
            raise ValueError(f"{fn}: {name} must be float in [0, 1], got {x.dtype}")
    if pred.shape != target.shape:
        raise ValueError(f"{fn}: pred {tuple(pred.shape)} and target {tuple(target.shape)} "
                         f"differ in shape")
    batched = pred.ndim == 4
    if not batched:
        pred, target = pred[None], target[None]
    return pred, target.to(pred), batched


def _mask(mask: Tensor | None, shape: torch.Size, fn: str) -> Tensor | None:
    """``(H, W)`` / ``(B, H, W)`` boolean mask -> ``(B, H, W)`` bool, or None."""
    if mask is None:
        return None
    B, H, W = shape[:3]
    if not isinstance(mask, Tensor) or mask.shape not in ((H, W), (B, H, W)):
        got = tuple(mask.shape) if isinstance(mask, Tensor) else type(mask).__name__
        raise ValueError(f"{fn}: mask must be ({H}, {W}) or ({B}, {H}, {W}), got {got}")
    if mask.dtype != torch.bool:
        raise ValueError(f"{fn}: mask must be boolean, got {mask.dtype}")
    return mask.expand(B, H, W)


def _unbatch(x: Tensor, batched: bool) -> Tensor:
    return x if batched else x[0]


def psnr(pred: Tensor, target: Tensor, mask: Tensor | None = None) -> Tensor:
    """Peak signal-to-noise ratio in dB for a data range of 1: ``-10 log10(MSE)``.

    The MSE is taken over every pixel and channel of each image, or over the channels of the
    masked pixels only. Identical images give ``inf``; an empty mask gives NaN.

    Args:
        pred, target: ``(H, W, 3)`` or ``(B, H, W, 3)``.
        mask: optional ``(H, W)`` or ``(B, H, W)`` bool.

    Returns:
        ``(B,)`` (0-dim for unbatched input), in the dtype of ``pred``.
    """
    a, b, batched = _images(pred, target, "psnr")
    m = _mask(mask, a.shape, "psnr")
    se = (a - b).pow(2).sum(-1)  # (B, H, W)
    if m is None:
        mse = se.flatten(1).mean(1) / 3.0
    else:
        w = m.to(se.dtype)
        n = w.flatten(1).sum(1)
        mse = (se * w).flatten(1).sum(1) / (3.0 * n)  # 0/0 = NaN for an empty mask
    return _unbatch(-10.0 * torch.log10(mse), batched)


def gaussian_window(size: int = 11, sigma: float = 1.5, dtype=torch.float64) -> Tensor:
    """``(size, size)`` normalised 2D Gaussian window (the outer product of 1D ones)."""
    x = torch.arange(size, dtype=torch.float64) - (size - 1) / 2
    g = torch.exp(-(x**2) / (2 * sigma**2))
    g = g / g.sum()
    return (g[:, None] * g[None, :]).to(dtype)


def ssim(pred: Tensor, target: Tensor, mask: Tensor | None = None, *, padding: str = "same",
         window_size: int = 11, sigma: float = 1.5) -> Tensor:
    """Structural similarity (Wang et al. 2004) as 3DGS computes it for NVS papers.

    Local means, variances and covariance come from an ``11 x 11`` Gaussian window (sigma
    1.5) per channel; the SSIM map ``(2 mu_x mu_y + C1)(2 s_xy + C2) / ((mu_x^2 + mu_y^2 +
    C1)(s_x^2 + s_y^2 + C2))`` with ``C1 = 0.01^2``, ``C2 = 0.03^2`` is averaged over the
    three channels and then over the pixels.

    Args:
        pred, target: ``(H, W, 3)`` or ``(B, H, W, 3)``.
        mask: optional ``(H, W)`` / ``(B, H, W)`` bool: the **SSIM map averaged over the
            masked pixels** (the windows still see the unmasked neighbours); NaN if empty.
        padding: ``"same"`` (default): the filters zero-pad the image by ``window_size // 2``
            and the map has the image's size, exactly 3DGS's ``ssim`` (``utils/loss_utils``)
            that GUSH3R-style NVS tables report; ``"valid"``: no padding, the map covers the
            pixels whose window lies inside the image (scikit-image's
            ``structural_similarity(gaussian_weights=True, sigma=1.5,
            use_sample_covariance=False)`` and ``pytorch_msssim.ssim``); the mask is cropped
            the same way.

    Returns:
        ``(B,)`` (0-dim for unbatched input).
    """
    if padding not in ("same", "valid"):
        raise ValueError(f"ssim: padding must be 'same' or 'valid', got {padding!r}")
    a, b, batched = _images(pred, target, "ssim")
    m = _mask(mask, a.shape, "ssim")
    x, y = a.permute(0, 3, 1, 2), b.permute(0, 3, 1, 2)  # (B, 3, H, W)
    if padding == "valid" and min(x.shape[-2:]) < window_size:
        raise ValueError(f"ssim: images of {x.shape[-1]}x{x.shape[-2]} are smaller than the "
                         f"{window_size}x{window_size} window (use padding='same')")
    win = gaussian_window(window_size, sigma, x.dtype).to(x.device).expand(3, 1, -1, -1)
    pad = window_size // 2 if padding == "same" else 0

    def filt(z: Tensor) -> Tensor:
        return F.conv2d(z, win, padding=pad, groups=3)

    mu_x, mu_y = filt(x), filt(y)
    s_xx = filt(x * x) - mu_x * mu_x
    s_yy = filt(y * y) - mu_y * mu_y
    s_xy = filt(x * y) - mu_x * mu_y
    num = (2 * mu_x * mu_y + SSIM_C1) * (2 * s_xy + SSIM_C2)
    den = (mu_x * mu_x + mu_y * mu_y + SSIM_C1) * (s_xx + s_yy + SSIM_C2)
    smap = (num / den).mean(1)  # (B, H', W')
    if m is None:
        return _unbatch(smap.flatten(1).mean(1), batched)
    if pad == 0:
        r = window_size // 2
        m = m[:, r:m.shape[1] - r, r:m.shape[2] - r]
    w = m.to(smap.dtype)
    return _unbatch((smap * w).flatten(1).sum(1) / w.flatten(1).sum(1), batched)


def dilate_mask(mask: Tensor, r: int) -> Tensor:
    """A ``(H, W)`` bool mask grown by ``r`` pixels (a square window: every pixel within ``r``
    of a True one, in each axis, becomes True); ``r <= 0`` returns the mask as it is."""
    if r <= 0:
        return mask
    m = mask.float()[None, None]
    return F.max_pool2d(m, 2 * r + 1, stride=1, padding=r)[0, 0] > 0.5


def mask_box(mask: Tensor) -> tuple[int, int, int, int] | None:
    """Bounding box ``(x0, y0, x1, y1)`` (half-open, pixels) of a ``(H, W)`` bool mask, or
    None when it is empty."""
    ys = torch.nonzero(mask.any(1)).flatten()
    xs = torch.nonzero(mask.any(0)).flatten()
    if len(ys) == 0:
        return None
    return int(xs[0]), int(ys[0]), int(xs[-1]) + 1, int(ys[-1]) + 1

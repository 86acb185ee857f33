"""The decoders' loss terms (GUSH3R eq. 8-11), each a pure function of renders and targets.

Images are ``(H, W, 3)`` in [0, 1] (what :func:`~gush3r.render.rasterize` returns), masks and
weights ``(H, W)``. A weight map says which pixels a term sees: the scene terms see the
ground-truth background only (eq. 8), a person's terms everything but the other people's
pixels (whom this person's render does not hold).
"""

from __future__ import annotations

import torch
from torch import Tensor

from gush3r.eval.lpips import LPIPS
from gush3r.eval.metrics import partial_lpips

__all__ = ["composite", "depth_l1", "masked_lpips_loss", "masked_mse", "part_lpips_loss",
           "scale_ratio_reg", "silhouette_bce"]


def scale_ratio_reg(scales: Tensor, tau: float) -> Tensor:
    """Eq. 9: ``mean_i max(max(s_i) / min(s_i) - tau, 0)`` over ``scales (N, 3)``; 0 for
    ``N = 0``."""
    if scales.ndim != 2 or scales.shape[-1] != 3:
        raise ValueError(f"scale_ratio_reg: scales must be (N, 3), got {tuple(scales.shape)}")
    if scales.shape[0] == 0:
        return scales.sum()
    ratio = scales.amax(-1) / scales.amin(-1)
    return torch.relu(ratio - tau).mean()


def masked_mse(pred: Tensor, target: Tensor, weight: Tensor) -> Tensor:
    """``sum w (pred - target)^2 / (3 sum w)``: the mean squared error over the weighted
    pixels (0 when no pixel has weight)."""
    w = weight.to(pred.dtype)
    return (w[..., None] * (pred - target) ** 2).sum() / (3 * w.sum()).clamp(min=1e-8)


def composite(pred: Tensor, target: Tensor, mask: Tensor) -> Tensor:
    """``pred`` where ``mask`` is True, ``target`` elsewhere (so an image metric sees only the
    masked pixels differ); differentiable in ``pred``."""
    return torch.where(mask[..., None], pred, target)


def masked_lpips_loss(lpips: LPIPS, pred: Tensor, target: Tensor, mask: Tensor) -> Tensor:
    """LPIPS of the masked pixels: ``LPIPS(composite(pred, target, mask), target)``."""
    return lpips(composite(pred, target, mask), target)


def part_lpips_loss(lpips: LPIPS, pred: Tensor, target: Tensor, mask: Tensor,
                    boxes: dict[str, Tensor] | None) -> Tensor:
    """Eq. 11 over the pixels of ``mask``: the full image plus the upper-body and face crops
    (``boxes`` from :func:`~gush3r.eval.metrics.body_region_boxes`, ``(4,)`` each)."""
    return partial_lpips(lpips, composite(pred, target, mask), target, boxes)


def silhouette_bce(alpha: Tensor, mask: Tensor, weight: Tensor, eps: float = 1e-4) -> Tensor:
    """Binary cross-entropy of a rendered alpha ``(H, W)`` against a 0/1 silhouette, mean over
    the weighted pixels."""
    a = alpha.clamp(eps, 1 - eps)
    m = mask.to(a.dtype)
    bce = -(m * a.log() + (1 - m) * (1 - a).log())
    w = weight.to(a.dtype)
    return (w * bce).sum() / w.sum().clamp(min=1e-8)


def depth_l1(depth: Tensor, gt: Tensor, mask: Tensor, scale: float | Tensor = 1.0) -> Tensor:
    """``mean |scale * depth - gt|`` (metres) over ``mask``; 0 when it is empty. ``scale``
    brings a prior's depth units to the ground truth's (1 for a metric prior)."""
    m = mask & torch.isfinite(gt)
    if not bool(m.any()):
        return depth.sum() * 0.0
    return (scale * depth[m] - gt[m]).abs().mean()

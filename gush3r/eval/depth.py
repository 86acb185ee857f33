"""Depth-map metrics and the video-depth protocol of CUT3R / Human3R.

Per-pixel metrics over the *valid* pixels (ground truth ``0 < gt < max_depth``, both depths
finite, and an optional caller mask), as in ``CUT3R/CUT3R`` ``eval/video_depth/tools.py``
(``depth_evaluation``; ``AdrienBousquieEPFL/Human3R`` carries the same file unchanged):

- ``abs_rel = mean(|p - g| / g)``;
- ``sq_rel = mean((p - g)^2 / g)`` (divided by ``g``, not ``g^2``, as there);
- ``rmse = sqrt(mean((p - g)^2))``;
- ``log_rmse = sqrt(mean((log p - log g)^2))`` with ``p`` clamped to ``>= 1e-5`` first;
- ``delta(thr)`` = fraction of pixels with ``max(p / g, g / p) < thr`` (strict), with ``p``
  clamped to ``>= 1e-5`` first (which also keeps a negative prediction from counting as
  accurate); reported for ``1.25``, ``1.25^2``, ``1.25^3``.

The **video** protocol (:func:`video_depth_metrics`) fits ONE alignment per sequence, over the
valid pixels of all its frames together, and applies it to every frame (GUSH3R's appendix:
"a single global scale per sequence"). The alignments, as ``depth_evaluation`` does them:

- ``"metric"``: none (``s = 1, t = 0``);
- ``"median"``: ``s = median(g) / median(p)``, ``torch.median`` (the *lower* middle value for
  an even count), the function's default branch;
- ``"scale"``: the per-sequence scale that CUT3R and Human3R report (their
  ``eval/video_depth/run.sh`` runs ``eval_depth.py --align scale``, i.e.
  ``align_with_scale=True``): an L1 scale by iteratively reweighted least squares, started at
  ``s = mean(g) / mean(p)``, then 10 times ``w = 1 / (|s p - g| + 1e-8)``,
  ``s = sum(w p g) / sum(w p^2)``, finally ``s = max(s, 1e-3)``;
- ``"scale_shift"``: closed-form least squares ``min_{s,t} sum (s p + t - g)^2`` (the
  ``align_with_lstsq`` branch). Note: ``eval_depth.py --align "scale&shift"`` does NOT use it;
  it calls ``align_with_lad2``, an L1 fit by 1000 Adam steps (lr 1e-4) from the median scale,
  which we do not reproduce (it is an iterative optimiser whose result depends on its steps).

After alignment the prediction may be clamped to ``post_clip_max`` (``eval_depth.py`` passes
``post_clip_max=70`` on Sintel only; Bonn uses ``max_depth=70`` and no clip, KITTI
``max_depth=None``). Ground truth is never clamped.

Dataset aggregate (:func:`aggregate`): the per-sequence metrics averaged with each sequence
weighted by its number of valid pixels, ``np.average(values, weights=valid_pixels)`` in
``eval_depth.py`` (``get_video_results``).

Differences from the official code, on purpose: a non-finite prediction or ground truth makes
its pixel invalid (the official code would propagate NaN), the optional ``valid`` mask restricts
both the fit and the metrics (``depth_evaluation``'s ``custom_mask`` restricts only the metrics,
and ``eval_depth.py`` never passes one), and a sequence with no valid pixel raises instead of
reporting zeros. Predictions must already be at the ground truth's resolution (the official
script resizes them with ``cv2.resize(..., INTER_CUBIC)`` before evaluating).

Everything is computed in float64; inputs may be torch tensors or numpy arrays.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal

import numpy as np
import torch
from torch import Tensor

# moved to gush3r.eval.confidence; kept for one release
from gush3r.eval.confidence import confidence_auroc, confidence_sweep
from gush3r.eval.inputs import as_float64, as_tensor

__all__ = [
    "DEFAULT_MAX_DEPTH",
    "DELTA_THRESHOLDS",
    "DepthAlign",
    "abs_rel",
    "aggregate",
    "confidence_auroc",
    "confidence_sweep",
    "delta",
    "depth_alignment",
    "log_rmse",
    "rmse",
    "sq_rel",
    "valid_depth_mask",
    "video_depth_metrics",
]

DepthAlign = Literal["metric", "median", "scale", "scale_shift"]

DEFAULT_MAX_DEPTH = 70.0
"""Metres; ``eval_depth.py`` uses 70 for Sintel and Bonn (``None`` for KITTI)."""

DELTA_THRESHOLDS = (1.25, 1.25**2, 1.25**3)
"""Thresholds reported by :func:`video_depth_metrics` as ``delta_1.25``, ``delta_1.25^2``,
``delta_1.25^3``."""

_PRED_FLOOR = 1e-5  # clamp of the prediction before log and ratio (depth_evaluation)
_IRLS_ITERS = 10
_IRLS_EPS = 1e-8
_MIN_SCALE = 1e-3
_METRIC_KEYS = (
    "abs_rel",
    "sq_rel",
    "rmse",
    "log_rmse",
    "delta_1.25",
    "delta_1.25^2",
    "delta_1.25^3",
)
_ALIGNS = ("metric", "median", "scale", "scale_shift")


# ---------------------------------------------------------------------- inputs


def _as_mask(x: Tensor | np.ndarray, name: str, shape: torch.Size) -> Tensor:
    x = as_tensor(x, name)
    if x.shape != shape:
        raise ValueError(f"{name} has shape {tuple(x.shape)}, expected {tuple(shape)}")
    return x.detach().to(torch.bool)


def _check_max_depth(max_depth: float | None) -> None:
    if max_depth is not None and not float(max_depth) > 0:
        raise ValueError(f"max_depth must be > 0 or None, got {max_depth}")


def valid_depth_mask(
    pred: Tensor | np.ndarray,
    gt: Tensor | np.ndarray,
    valid: Tensor | np.ndarray | None = None,
    *,
    max_depth: float | None = DEFAULT_MAX_DEPTH,
) -> Tensor:
    """The pixels that count: ``0 < gt < max_depth``, ``gt`` and ``pred`` finite, ``valid``.

    Args:
        pred: ``(...)`` predicted depth, metres.
        gt: ``(...)`` ground-truth depth, same shape; ``<= 0`` marks a missing value.
        valid: optional ``(...)`` boolean mask (nonzero = usable).
        max_depth: exclusive upper bound on ``gt``; ``None`` for no bound.

    Returns:
        ``(...)`` boolean mask.
    """
    p = as_float64(pred, "pred")
    g = as_float64(gt, "gt")
    if p.shape != g.shape:
        raise ValueError(f"pred {tuple(p.shape)} and gt {tuple(g.shape)} differ in shape")
    _check_max_depth(max_depth)
    mask = torch.isfinite(p) & torch.isfinite(g) & (g > 0)
    if max_depth is not None:
        mask &= g < float(max_depth)
    if valid is not None:
        mask &= _as_mask(valid, "valid", g.shape)
    return mask


def _valid_pairs(
    pred: Tensor | np.ndarray,
    gt: Tensor | np.ndarray,
    valid: Tensor | np.ndarray | None,
    max_depth: float | None,
) -> tuple[Tensor, Tensor]:
    mask = valid_depth_mask(pred, gt, valid, max_depth=max_depth)
    if not bool(mask.any()):
        raise ValueError(
            "gt has no valid pixel (need 0 < gt < max_depth, finite pred and gt, valid)"
        )
    return as_float64(pred, "pred")[mask], as_float64(gt, "gt")[mask]


# ---------------------------------------------------------------------- per-pixel metrics


def _abs_rel(p: Tensor, g: Tensor) -> float:
    return float(((p - g).abs() / g).mean())


def _sq_rel(p: Tensor, g: Tensor) -> float:
    return float(((p - g) ** 2 / g).mean())


def _rmse(p: Tensor, g: Tensor) -> float:
    return float(((p - g) ** 2).mean().sqrt())


def _log_rmse(p: Tensor, g: Tensor) -> float:
    return float(((p.clamp_min(_PRED_FLOOR).log() - g.log()) ** 2).mean().sqrt())


def _delta(p: Tensor, g: Tensor, threshold: float) -> float:
    pc = p.clamp_min(_PRED_FLOOR)
    ratio = torch.maximum(pc / g, g / pc)
    return float((ratio < threshold).to(torch.float64).mean())


def abs_rel(
    pred: Tensor | np.ndarray,
    gt: Tensor | np.ndarray,
    valid: Tensor | np.ndarray | None = None,
    *,
    max_depth: float | None = DEFAULT_MAX_DEPTH,
) -> float:
    """``mean(|pred - gt| / gt)`` over the valid pixels (no alignment).

    Args:
        pred, gt: ``(...)`` depths, same shape, metres.
        valid: optional ``(...)`` mask; see :func:`valid_depth_mask`.
        max_depth: exclusive bound on ``gt``, or ``None``.
    """
    return _abs_rel(*_valid_pairs(pred, gt, valid, max_depth))


def sq_rel(
    pred: Tensor | np.ndarray,
    gt: Tensor | np.ndarray,
    valid: Tensor | np.ndarray | None = None,
    *,
    max_depth: float | None = DEFAULT_MAX_DEPTH,
) -> float:
    """``mean((pred - gt)^2 / gt)`` over the valid pixels (metres; CUT3R's form)."""
    return _sq_rel(*_valid_pairs(pred, gt, valid, max_depth))


def rmse(
    pred: Tensor | np.ndarray,
    gt: Tensor | np.ndarray,
    valid: Tensor | np.ndarray | None = None,
    *,
    max_depth: float | None = DEFAULT_MAX_DEPTH,
) -> float:
    """``sqrt(mean((pred - gt)^2))`` over the valid pixels, metres."""
    return _rmse(*_valid_pairs(pred, gt, valid, max_depth))


def log_rmse(
    pred: Tensor | np.ndarray,
    gt: Tensor | np.ndarray,
    valid: Tensor | np.ndarray | None = None,
    *,
    max_depth: float | None = DEFAULT_MAX_DEPTH,
) -> float:
    """``sqrt(mean((log max(pred, 1e-5) - log gt)^2))`` over the valid pixels."""
    return _log_rmse(*_valid_pairs(pred, gt, valid, max_depth))


def delta(
    pred: Tensor | np.ndarray,
    gt: Tensor | np.ndarray,
    valid: Tensor | np.ndarray | None = None,
    *,
    threshold: float = 1.25,
    max_depth: float | None = DEFAULT_MAX_DEPTH,
) -> float:
    """Fraction of valid pixels with ``max(p / gt, gt / p) < threshold``, ``p = max(pred, 1e-5)``.

    Args:
        pred, gt: ``(...)`` depths, same shape.
        valid: optional ``(...)`` mask.
        threshold: ``> 1``; the literature's delta_1 is 1.25.
        max_depth: exclusive bound on ``gt``, or ``None``.
    """
    if not float(threshold) > 1.0:
        raise ValueError(f"threshold must be > 1, got {threshold}")
    return _delta(*_valid_pairs(pred, gt, valid, max_depth), float(threshold))


# ---------------------------------------------------------------------- alignment


def _fit(p: Tensor, g: Tensor, align: str) -> tuple[float, float]:
    if align == "metric":
        return 1.0, 0.0
    if align == "median":
        mp = torch.median(p)
        if not float(mp) > 0:
            raise ValueError(f"pred: median over the valid pixels is {float(mp)}, need > 0")
        return float(torch.median(g) / mp), 0.0
    if align == "scale":
        mean_p = p.mean()
        if not float(mean_p) > 0:
            raise ValueError(f"pred: mean over the valid pixels is {float(mean_p)}, need > 0")
        s = g.mean() / mean_p
        for _ in range(_IRLS_ITERS):
            w = 1.0 / ((s * p - g).abs() + _IRLS_EPS)
            s = (w * p * g).sum() / (w * p * p).sum()
        return max(float(s), _MIN_SCALE), 0.0
    if align == "scale_shift":
        if p.numel() < 2:
            raise ValueError("scale_shift alignment needs at least 2 valid pixels")
        pc = p - p.mean()
        var = (pc * pc).sum()
        if not float(var) > 0:
            raise ValueError("pred is constant over the valid pixels; scale_shift is undefined")
        s = (pc * (g - g.mean())).sum() / var
        t = g.mean() - s * p.mean()
        return float(s), float(t)
    raise ValueError(f"align must be one of {_ALIGNS}, got {align!r}")


def depth_alignment(
    pred: Tensor | np.ndarray,
    gt: Tensor | np.ndarray,
    valid: Tensor | np.ndarray | None = None,
    *,
    align: DepthAlign = "median",
    max_depth: float | None = DEFAULT_MAX_DEPTH,
) -> tuple[float, float]:
    """One ``(scale, shift)`` for all valid pixels together: ``aligned = scale * pred + shift``.

    Args:
        pred, gt: ``(...)`` depths, same shape (for a video, all frames at once).
        valid: optional ``(...)`` mask.
        align: ``"metric"``, ``"median"``, ``"scale"`` or ``"scale_shift"`` (module docstring).
        max_depth: exclusive bound on ``gt``, or ``None``.
    """
    return _fit(*_valid_pairs(pred, gt, valid, max_depth), align)


# ---------------------------------------------------------------------- video protocol


def video_depth_metrics(
    pred: Tensor | np.ndarray,
    gt: Tensor | np.ndarray,
    valid: Tensor | np.ndarray | None = None,
    *,
    align: DepthAlign = "median",
    max_depth: float | None = DEFAULT_MAX_DEPTH,
    post_clip_max: float | None = None,
) -> dict[str, float | int]:
    """Depth metrics of one video under one alignment fitted to the whole sequence.

    Args:
        pred: ``(F, H, W)`` predicted depth, metres, at the ground truth's resolution.
        gt: ``(F, H, W)`` ground-truth depth; ``<= 0`` (or non-finite) = missing.
        valid: optional ``(F, H, W)`` mask, applied to the fit and the metrics.
        align: see the module docstring; CUT3R / Human3R report ``"scale"`` and ``"metric"``.
        max_depth: exclusive bound on ``gt`` (70 m on Sintel and Bonn), ``None`` for none.
        post_clip_max: clamp the aligned prediction to at most this (70 on Sintel), or None.

    Returns:
        ``abs_rel, sq_rel, rmse, log_rmse, delta_1.25, delta_1.25^2, delta_1.25^3`` (floats),
        ``scale, shift`` (the fitted alignment) and ``num_valid`` (int, the aggregation weight).
    """
    p_all = as_float64(pred, "pred")
    g_all = as_float64(gt, "gt")
    if p_all.ndim != 3:
        raise ValueError(f"pred must have shape (F, H, W), got {tuple(p_all.shape)}")
    if g_all.shape != p_all.shape:
        raise ValueError(f"gt has shape {tuple(g_all.shape)}, expected {tuple(p_all.shape)}")
    if post_clip_max is not None and not float(post_clip_max) > 0:
        raise ValueError(f"post_clip_max must be > 0 or None, got {post_clip_max}")
    p, g = _valid_pairs(p_all, g_all, valid, max_depth)
    scale, shift = _fit(p, g, align)
    q = scale * p + shift
    if post_clip_max is not None:
        q = q.clamp_max(float(post_clip_max))
    out: dict[str, float | int] = {
        "abs_rel": _abs_rel(q, g),
        "sq_rel": _sq_rel(q, g),
        "rmse": _rmse(q, g),
        "log_rmse": _log_rmse(q, g),
    }
    for key, thr in zip(_METRIC_KEYS[4:], DELTA_THRESHOLDS, strict=True):
        out[key] = _delta(q, g, thr)
    out["scale"] = scale
    out["shift"] = shift
    out["num_valid"] = int(g.numel())
    return out


def aggregate(results: Sequence[dict[str, float | int]]) -> dict[str, float | int]:
    """Dataset value of per-sequence :func:`video_depth_metrics`, weighted by valid pixels.

    Each metric is ``sum_k n_k m_k / sum_k n_k`` with ``n_k = results[k]["num_valid"]``, as
    ``eval_depth.py`` does with ``np.average(..., weights=valid_pixels)``. ``scale`` and
    ``shift`` are per-sequence and are not aggregated.

    Returns:
        the metric keys, plus ``num_valid`` (total) and ``num_sequences``.
    """
    if isinstance(results, dict) or not isinstance(results, Sequence) or len(results) == 0:
        raise ValueError("results must be a non-empty list of video_depth_metrics dicts")
    weights = []
    for k, r in enumerate(results):
        missing = [key for key in (*_METRIC_KEYS, "num_valid") if key not in r]
        if missing:
            raise ValueError(f"results[{k}] lacks {missing}")
        n = r["num_valid"]
        if not n >= 0:
            raise ValueError(f"results[{k}]['num_valid'] must be >= 0, got {n}")
        weights.append(float(n))
    total = sum(weights)
    if not total > 0:
        raise ValueError("results have no valid pixel in total (all num_valid are 0)")
    out: dict[str, float | int] = {
        key: sum(w * float(r[key]) for w, r in zip(weights, results, strict=True)) / total
        for key in _METRIC_KEYS
    }
    out["num_valid"] = int(total)
    out["num_sequences"] = len(results)
    return out

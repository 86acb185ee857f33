"""How well a per-pixel confidence tells good pixels from bad ones: the AUROC of the confidence
as a detector of the pixels with at most the median error (:func:`confidence_auroc`), and what
a confidence threshold keeps and drops (:func:`confidence_sweep`). Used on depth errors
(:mod:`gush3r.eval.video_depth`), but nothing here is about depth. Computed in float64."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor

from gush3r.eval.inputs import as_float64

__all__ = ["confidence_auroc", "confidence_sweep"]


def confidence_auroc(conf: Tensor | np.ndarray, error: Tensor | np.ndarray) -> float:
    """How well a per-pixel confidence ranks the pixels by their error: the AUROC of the
    confidence as a detector of the *good* pixels, those whose error is at most the median
    error (ties of the confidence count one half).

    1 means every good pixel is more confident than every bad one, 0.5 a confidence that says
    nothing (a constant), below 0.5 one that is backwards. Computed from ranks (Mann-Whitney
    U) in float64.

    Args:
        conf: ``(N,)`` confidences of the valid pixels (any shape, flattened).
        error: ``(N,)`` their errors (e.g. relative depth error after alignment).

    Returns:
        the AUROC, NaN when all errors are equal (no bad pixel).
    """
    c = as_float64(conf, "conf").flatten()
    e = as_float64(error, "error").flatten()
    if c.shape != e.shape:
        raise ValueError(f"conf has {c.numel()} values, error {e.numel()}")
    if c.numel() < 2:
        raise ValueError("confidence_auroc needs at least 2 pixels")
    if not (bool(torch.isfinite(c).all()) and bool(torch.isfinite(e).all())):
        raise ValueError("conf and error must be finite")
    good = e <= e.median()
    n_good, n_bad = int(good.sum()), int((~good).sum())
    if n_bad == 0:
        return math.nan
    # average ranks (1-based) with ties: each group of equal values takes its mean rank
    sorted_c, order = torch.sort(c)
    _, inverse, counts = torch.unique_consecutive(sorted_c, return_inverse=True,
                                                  return_counts=True)
    ends = torch.cumsum(counts, 0).to(torch.float64)
    mean_rank = ends - (counts.to(torch.float64) - 1) / 2
    ranks = torch.empty_like(c)
    ranks[order] = mean_rank[inverse]
    u = float(ranks[good].sum()) - n_good * (n_good + 1) / 2
    return u / (n_good * n_bad)


def confidence_sweep(conf: Tensor | np.ndarray, rel_error: Tensor | np.ndarray,
                     keep_fractions: Sequence[float] = (1.0, 0.95, 0.9, 0.8, 0.7, 0.5)
                     ) -> list[dict[str, float]]:
    """What a confidence threshold keeps: for each fraction ``f``, the threshold that keeps
    the ``f`` most confident pixels, and the mean relative error of the pixels it keeps and
    of those it drops.

    Args:
        conf: ``(N,)`` confidences; rel_error: ``(N,)`` relative errors of the same pixels.
        keep_fractions: fractions in ``(0, 1]``.

    Returns:
        one dict per fraction: ``keep`` (the fraction), ``threshold``, ``abs_rel_kept``,
        ``abs_rel_dropped`` (NaN when nothing is dropped).
    """
    c = as_float64(conf, "conf").flatten()
    e = as_float64(rel_error, "rel_error").flatten()
    if c.shape != e.shape or c.numel() == 0:
        raise ValueError(f"conf ({c.numel()}) and rel_error ({e.numel()}) must be non-empty "
                         "and of one length")
    order = torch.argsort(c, descending=True)
    rows = []
    for f in keep_fractions:
        if not 0 < float(f) <= 1:
            raise ValueError(f"keep fractions must lie in (0, 1], got {f}")
        k = max(1, round(float(f) * c.numel()))
        kept, dropped = order[:k], order[k:]
        rows.append({"keep": float(f), "threshold": float(c[order[k - 1]]),
                     "abs_rel_kept": float(e[kept].mean()),
                     "abs_rel_dropped": float(e[dropped].mean()) if dropped.numel()
                     else math.nan})
    return rows

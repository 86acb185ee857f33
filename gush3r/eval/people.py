"""People metrics: detection (matching predicted to ground-truth people) and 3D body errors.

**Matching.** Our default matches people by their projected *heads* (2D pixel positions,
e.g. ``Camera.project`` of a head joint): :func:`match_people` pairs greedily by increasing
pixel distance, each ground truth and each prediction used at most once, a pair accepted only
within ``radius`` pixels (``<=``). The radius is ours, not an official value: a fixed pixel
value, or :func:`head_radius` = ``0.05 x`` the image diagonal by default (29 px at 512 x 288),
about a head's size for a person filling a third of the frame's height.

The official protocol of Human3R and Multi-HMR is different, and
:func:`match_people_keypoints` reproduces it: ``AdrienBousquieEPFL/Human3R``
``eval/global_human/utils.py`` ``match_2d_greedy`` (the same function as ``naver/multi-hmr``
``utils/training.py``, both from ROMP's 3DPW evaluation) matches on the *projected body
joints* ``(J, 2)``: candidate pairs in increasing order of the error
``np.linalg.norm(pred_j - gt_j, 2)``, which for a ``(J, 2)`` matrix is its *spectral* norm
(largest singular value), not a sum over joints; a pair is accepted when both are unmatched
and the IoU of the two keypoint bounding boxes (pixel-inclusive, ``x2 - x1 + 1``) is
``>= 0.05``; a pair with IoU ``< 0.05`` counts against the loop, which stops once
``matches + such pairs >= num_pred`` or every ground truth is matched (so it can stop before
a later acceptable pair is seen: kept on purpose, to reproduce their numbers).

**Counts.** Over a set of frames, ``tp`` = matches, ``fp`` = unmatched predictions, ``fn`` =
unmatched ground truths, summed over all frames; ``precision = tp / (tp + fp)``,
``recall = tp / (tp + fn)``, ``f1 = tp / (tp + (fp + fn) / 2)`` (``compute_prf1`` there, which
reports percentages rounded to whole per cent and 0 when ``tp = 0``; we return exact fractions
and NaN for 0 / 0).

**3D errors** (``eval_camcoord`` in Human3R's ``utils.py``; ``naver/multi-hmr`` ``train.py``):
per person, the mean over joints (vertices) of the Euclidean distance, reported in millimetres
(metres x 1000), after subtracting each body's own root from itself:

- MPJPE: root = the pelvis. Human3R uses the *mean of the two hip joints* (SMPL 24-joint
  indices ``[1, 2]``; ``[2, 3]`` for 3DPW's 14 LSP-order joints, ``src/dust3r/smpl_model.py``);
  Multi-HMR uses the H36M pelvis (joint 0). Our ``root`` accepts an index or a list of
  indices (averaged), default 0;
- PVE: vertices minus the *same* root (Human3R: the joint pelvis of that body), so
  :func:`pve` takes the two roots explicitly;
- PA-MPJPE / PA-PVE: after the per-person least-squares similarity (Umeyama with scale,
  Human3R's ``batch_compute_similarity_transform_torch``) of the prediction onto the ground
  truth, joints and vertices aligned separately;
- dataset value: the mean over all matched people of all frames (``avg_per_human``).

Inputs may be torch tensors or numpy arrays; everything is computed in float64.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Literal

import numpy as np
import torch
from torch import Tensor

from gush3r.eval.inputs import as_float64
from gush3r.sim3 import apply_sim3, umeyama_sim3

__all__ = [
    "HEAD_RADIUS_FRACTION",
    "KEYPOINT_IOU_THRESHOLD",
    "detection_metrics",
    "head_radius",
    "keypoint_box_iou",
    "match_people",
    "match_people_keypoints",
    "mpjpe",
    "pa_mpjpe",
    "pa_pve",
    "precision_recall_f1",
    "pve",
]

HEAD_RADIUS_FRACTION = 0.05
"""Default head-matching radius as a fraction of the image diagonal (our choice)."""

KEYPOINT_IOU_THRESHOLD = 0.05
"""Keypoint-box IoU needed by the official matcher (``match_2d_greedy``'s ``iou_thresh``)."""

M_TO_MM = 1000.0

Reduction = Literal["mean", "none"]


def _points(x: Tensor | np.ndarray, name: str, dim: int) -> Tensor:
    """``(N, dim)`` points; an empty list of points may come as shape ``(0,)``."""
    t = as_float64(x, name, finite=True)
    if t.ndim == 1 and t.numel() == 0:
        t = t.reshape(0, dim)
    if t.ndim != 2 or t.shape[1] != dim:
        raise ValueError(f"{name} must have shape (N, {dim}), got {tuple(t.shape)}")
    return t


def _positive(value: float, name: str) -> float:
    if isinstance(value, str):
        raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a finite number > 0, got {value!r}") from None
    if isinstance(value, bool) or not (math.isfinite(v) and v > 0):
        raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
    return v


# ---------------------------------------------------------------------- matching


def head_radius(width: int, height: int, fraction: float = HEAD_RADIUS_FRACTION) -> float:
    """``fraction * sqrt(width^2 + height^2)`` pixels: our default head-matching radius."""
    if not (width > 0 and height > 0):
        raise ValueError(f"width and height must be > 0, got {width} x {height}")
    if not float(fraction) > 0:
        raise ValueError(f"fraction must be > 0, got {fraction}")
    return float(fraction) * math.hypot(float(width), float(height))


def _greedy(order: Tensor, num_pred: int, num_gt: int, accept: Tensor) -> list[tuple[int, int]]:
    """Walk flat pair indices (pred-major) in ``order``; take a pair if both ends are free."""
    used_p, used_g = set(), set()
    matches = []
    for k in order.tolist():
        if len(matches) == min(num_pred, num_gt):
            break
        i, j = divmod(k, num_gt)
        if accept[k] and i not in used_p and j not in used_g:
            used_p.add(i)
            used_g.add(j)
            matches.append((i, j))
    return sorted(matches, key=lambda m: m[1])


def match_people(
    pred_uv: Tensor | np.ndarray, gt_uv: Tensor | np.ndarray, radius: float
) -> list[tuple[int, int]]:
    """Greedy one-to-one matching of predicted to ground-truth heads within ``radius``.

    Pairs are taken in increasing pixel distance (ties: lower prediction index, then lower
    ground-truth index); a pair is accepted if neither end is matched yet and its distance is
    ``<= radius``.

    Args:
        pred_uv: ``(P, 2)`` predicted head pixels (``P`` may be 0).
        gt_uv: ``(G, 2)`` ground-truth head pixels (``G`` may be 0).
        radius: pixels, ``> 0``; see :func:`head_radius`.

    Returns:
        ``[(i, j), ...]`` prediction index ``i`` matched to ground truth ``j``, sorted by ``j``.
    """
    p = _points(pred_uv, "pred_uv", 2)
    g = _points(gt_uv, "gt_uv", 2)
    r = _positive(radius, "radius")
    if p.shape[0] == 0 or g.shape[0] == 0:
        return []
    dist = (p[:, None] - g[None]).norm(dim=-1).reshape(-1)  # exact, unlike cdist's mm path
    order = torch.argsort(dist, stable=True)
    return _greedy(order, p.shape[0], g.shape[0], dist <= r)


def keypoint_box_iou(pred_kp: Tensor | np.ndarray, gt_kp: Tensor | np.ndarray) -> Tensor:
    """IoU of the bounding boxes of 2D keypoint sets, pixel-inclusive (ROMP / Multi-HMR).

    A box spans ``[min, max]`` of the keypoints; its area is ``(x2 - x1 + 1)(y2 - y1 + 1)`` and
    the intersection ``max(0, min(x2) - max(x1) + 1) * max(0, min(y2) - max(y1) + 1)``.

    Args:
        pred_kp: ``(P, J, 2)``.
        gt_kp: ``(G, J, 2)``.

    Returns:
        ``(P, G)`` IoU.
    """
    p = as_float64(pred_kp, "pred_kp", finite=True)
    g = as_float64(gt_kp, "gt_kp", finite=True)
    for name, x in (("pred_kp", p), ("gt_kp", g)):
        if x.ndim != 3 or x.shape[-1] != 2 or x.shape[1] == 0:
            raise ValueError(f"{name} must have shape (N, J, 2), J >= 1, got {tuple(x.shape)}")
    lo_p, hi_p = p.amin(dim=1)[:, None], p.amax(dim=1)[:, None]  # (P, 1, 2)
    lo_g, hi_g = g.amin(dim=1)[None], g.amax(dim=1)[None]  # (1, G, 2)
    inter = (torch.minimum(hi_p, hi_g) - torch.maximum(lo_p, lo_g) + 1).clamp_min(0).prod(-1)
    area_p = (hi_p - lo_p + 1).prod(-1)
    area_g = (hi_g - lo_g + 1).prod(-1)
    return inter / (area_p + area_g - inter)


def match_people_keypoints(
    pred_kp: Tensor | np.ndarray,
    gt_kp: Tensor | np.ndarray,
    *,
    iou_threshold: float = KEYPOINT_IOU_THRESHOLD,
) -> list[tuple[int, int]]:
    """The official Human3R / Multi-HMR matcher on projected body joints (module docstring).

    Args:
        pred_kp: ``(P, J_p, 2)`` predicted 2D joints, ``J_p >= J``; only the first ``J`` are
            used (``pr_j2d[:, :gt_j2d.shape[1]]`` there).
        gt_kp: ``(G, J, 2)`` ground-truth 2D joints.
        iou_threshold: keypoint-box IoU needed to accept a pair.

    Returns:
        ``[(i, j), ...]`` sorted by ``j``.
    """
    g = as_float64(gt_kp, "gt_kp", finite=True)
    if g.ndim != 3 or g.shape[-1] != 2 or g.shape[1] == 0:
        raise ValueError(f"gt_kp must have shape (G, J, 2), J >= 1, got {tuple(g.shape)}")
    p = as_float64(pred_kp, "pred_kp", finite=True)
    if p.numel() == 0 and p.ndim < 3:
        p = p.reshape(0, g.shape[1], 2)
    if p.ndim != 3 or p.shape[-1] != 2 or p.shape[1] < g.shape[1]:
        raise ValueError(
            f"pred_kp must have shape (P, J_p, 2) with J_p >= {g.shape[1]}, got {tuple(p.shape)}"
        )
    if not 0.0 <= float(iou_threshold) <= 1.0:
        raise ValueError(f"iou_threshold must be in [0, 1], got {iou_threshold}")
    p = p[:, : g.shape[1]]
    num_p, num_g = p.shape[0], g.shape[0]
    if num_p == 0 or num_g == 0:
        return []
    # np.linalg.norm(x, 2) of a (J, 2) matrix, as match_2d_greedy computes it: spectral norm
    err = torch.linalg.matrix_norm(p[:, None] - g[None], ord=2).reshape(-1)  # (P * G,)
    ok = (keypoint_box_iou(p, g) >= float(iou_threshold)).reshape(-1)
    used_p, used_g = set(), set()
    matches: list[tuple[int, int]] = []
    rejected = 0
    for k in torch.argsort(err, stable=True).tolist():
        if len(used_g) == num_g or len(used_p) + rejected >= num_p:
            break
        i, j = divmod(k, num_g)
        if not ok[k]:
            rejected += 1
        elif i not in used_p and j not in used_g:
            used_p.add(i)
            used_g.add(j)
            matches.append((i, j))
    return sorted(matches, key=lambda m: m[1])


def precision_recall_f1(tp: int, fp: int, fn: int) -> dict[str, float]:
    """``precision = tp / (tp + fp)``, ``recall = tp / (tp + fn)``, ``f1 = tp / (tp + (fp+fn)/2)``.

    Fractions in ``[0, 1]``; NaN where the denominator is 0.
    """
    for name, v in (("tp", tp), ("fp", fp), ("fn", fn)):
        if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < 0:
            raise ValueError(f"{name} must be an int >= 0, got {v!r}")

    def ratio(a: float, b: float) -> float:
        return a / b if b > 0 else math.nan

    return {
        "precision": ratio(tp, tp + fp),
        "recall": ratio(tp, tp + fn),
        "f1": ratio(tp, tp + 0.5 * (fp + fn)),
    }


def detection_metrics(
    pred_uv: Sequence[Tensor | np.ndarray],
    gt_uv: Sequence[Tensor | np.ndarray],
    radius: float | Sequence[float],
) -> dict[str, float | int]:
    """Detection precision / recall over frames, heads matched by :func:`match_people`.

    Args:
        pred_uv: per frame, ``(P_f, 2)`` predicted head pixels.
        gt_uv: per frame, ``(G_f, 2)`` ground-truth head pixels; same number of frames.
        radius: pixels, one for all frames or one per frame.

    Returns:
        ``recall, precision, f1`` (fractions, NaN for 0 / 0) and ``tp, fp, fn`` summed over
        all frames.
    """
    if not isinstance(pred_uv, Sequence) or not isinstance(gt_uv, Sequence):
        raise ValueError("pred_uv and gt_uv must be sequences (one (N, 2) array per frame)")
    if len(pred_uv) != len(gt_uv):
        raise ValueError(f"pred_uv has {len(pred_uv)} frames but gt_uv has {len(gt_uv)}")
    if isinstance(radius, Sequence):
        if len(radius) != len(gt_uv):
            raise ValueError(f"radius has {len(radius)} values for {len(gt_uv)} frames")
        radii = list(radius)
    else:
        radii = [radius] * len(gt_uv)
    tp = fp = fn = 0
    for f, (p, g, r) in enumerate(zip(pred_uv, gt_uv, radii, strict=True)):
        pf = _points(p, f"pred_uv[{f}]", 2)
        gf = _points(g, f"gt_uv[{f}]", 2)
        n = len(match_people(pf, gf, r))
        tp += n
        fp += pf.shape[0] - n
        fn += gf.shape[0] - n
    return {**precision_recall_f1(tp, fp, fn), "tp": tp, "fp": fp, "fn": fn}


# ---------------------------------------------------------------------- 3D errors


def _bodies(pred: Tensor | np.ndarray, gt: Tensor | np.ndarray, names: tuple[str, str]):
    p = as_float64(pred, names[0], finite=True)
    g = as_float64(gt, names[1], finite=True)
    if p.ndim != 3 or p.shape[-1] != 3 or p.shape[0] == 0 or p.shape[1] == 0:
        raise ValueError(f"{names[0]} must have shape (N, J, 3), N, J >= 1, got {tuple(p.shape)}")
    if g.shape != p.shape:
        raise ValueError(f"{names[1]} has shape {tuple(g.shape)}, expected {tuple(p.shape)}")
    return p, g


def _root_of(joints: Tensor, root: int | Sequence[int], name: str) -> Tensor:
    idx = [root] if isinstance(root, int | np.integer) else list(root)
    num = joints.shape[1]
    if not idx or any(isinstance(i, bool) or not -num <= int(i) < num for i in idx):
        raise ValueError(f"root must be a joint index (or indices) of {name}, got {root!r}")
    return joints[:, [int(i) for i in idx]].mean(dim=1)  # (N, 3)


def _reduce(err: Tensor, reduction: str, unit_scale: float) -> Tensor:
    if reduction not in ("mean", "none"):
        raise ValueError(f"reduction must be 'mean' or 'none', got {reduction!r}")
    per_person = err.mean(dim=1) * float(unit_scale)
    return per_person.mean() if reduction == "mean" else per_person


def mpjpe(
    pred_joints: Tensor | np.ndarray,
    gt_joints: Tensor | np.ndarray,
    root: int | Sequence[int] = 0,
    *,
    reduction: Reduction = "mean",
    unit_scale: float = M_TO_MM,
) -> Tensor:
    """Mean per-joint position error after root alignment (each body minus its own root).

    Args:
        pred_joints: ``(N, J, 3)`` matched predicted joints, metres.
        gt_joints: ``(N, J, 3)`` ground-truth joints, metres.
        root: root joint index, or indices whose mean is the root (Human3R: the hips).
        reduction: ``"mean"`` over people (``()``) or ``"none"`` (``(N,)``).
        unit_scale: factor applied to the metre errors; 1000 gives millimetres (default).
    """
    p, g = _bodies(pred_joints, gt_joints, ("pred_joints", "gt_joints"))
    rp = _root_of(p, root, "pred_joints")
    rg = _root_of(g, root, "gt_joints")
    err = ((p - rp[:, None]) - (g - rg[:, None])).norm(dim=-1)
    return _reduce(err, reduction, unit_scale)


def pve(
    pred_verts: Tensor | np.ndarray,
    gt_verts: Tensor | np.ndarray,
    root_pred: Tensor | np.ndarray,
    root_gt: Tensor | np.ndarray,
    *,
    reduction: Reduction = "mean",
    unit_scale: float = M_TO_MM,
) -> Tensor:
    """Per-vertex error after aligning each mesh by its body's root (e.g. the joint pelvis).

    Args:
        pred_verts: ``(N, V, 3)`` matched predicted vertices, metres.
        gt_verts: ``(N, V, 3)`` ground-truth vertices (same topology).
        root_pred: ``(N, 3)`` root of each predicted body (Human3R: mean of its hip joints).
        root_gt: ``(N, 3)`` root of each ground-truth body.
        reduction: ``"mean"`` over people or ``"none"`` (``(N,)``).
        unit_scale: 1000 gives millimetres (default).
    """
    p, g = _bodies(pred_verts, gt_verts, ("pred_verts", "gt_verts"))
    rp = _points(root_pred, "root_pred", 3)
    rg = _points(root_gt, "root_gt", 3)
    for name, r in (("root_pred", rp), ("root_gt", rg)):
        if r.shape[0] != p.shape[0]:
            raise ValueError(f"{name} has {r.shape[0]} roots for {p.shape[0]} people")
    err = ((p - rp[:, None]) - (g - rg[:, None])).norm(dim=-1)
    return _reduce(err, reduction, unit_scale)


def _procrustes_error(p: Tensor, g: Tensor, reduction: str, unit_scale: float) -> Tensor:
    if p.shape[1] < 3:
        raise ValueError(f"Procrustes alignment needs >= 3 points per body, got {p.shape[1]}")
    s, R, t = umeyama_sim3(p, g, with_scale=True)
    aligned = apply_sim3(p, s, R, t)
    return _reduce((aligned - g).norm(dim=-1), reduction, unit_scale)


def pa_mpjpe(
    pred_joints: Tensor | np.ndarray,
    gt_joints: Tensor | np.ndarray,
    *,
    reduction: Reduction = "mean",
    unit_scale: float = M_TO_MM,
) -> Tensor:
    """MPJPE after a per-person least-squares similarity (scale, rotation, translation).

    Args:
        pred_joints: ``(N, J, 3)``, ``J >= 3``, metres.
        gt_joints: ``(N, J, 3)``.
        reduction: ``"mean"`` or ``"none"``.
        unit_scale: 1000 gives millimetres (default).
    """
    p, g = _bodies(pred_joints, gt_joints, ("pred_joints", "gt_joints"))
    return _procrustes_error(p, g, reduction, unit_scale)


def pa_pve(
    pred_verts: Tensor | np.ndarray,
    gt_verts: Tensor | np.ndarray,
    *,
    reduction: Reduction = "mean",
    unit_scale: float = M_TO_MM,
) -> Tensor:
    """PVE after a per-person similarity fitted on the vertices themselves (``(N, V, 3)``)."""
    p, g = _bodies(pred_verts, gt_verts, ("pred_verts", "gt_verts"))
    return _procrustes_error(p, g, reduction, unit_scale)

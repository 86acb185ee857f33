"""The prior's training losses, in the forms CUT3R and Human3R train theirs.

Facts from the official code (CUT3R ``src/dust3r/losses.py``: ``ConfLoss``, ``Regr3DPose``,
``RGBLoss``; ``utils/geometry.py``: ``normalize_pointcloud_group``; Human3R's
``SMPLLoss`` and ``_neg_loss``), written again here:

- **Confidence-weighted regression** (:func:`conf_regression`): per pixel
  ``c * |x_hat - x|_2 - alpha * log c`` (``alpha = 0.2``), averaged over the valid pixels.
- **Normalisation** (:func:`pointmap_scale`): the confidence-weighted mean distance to the
  origin over the valid pixels of every given pointmap of a sample (CUT3R's ``avg_dis`` over
  the self and world maps of all views together), weights ``log(conf).clip(1e-3)`` of the
  *prediction* (detached) for both the prediction and the ground truth. A metric sample
  divides the prediction by the ground truth's factor (CUT3R's ``?avg_dis``); gush3r adds the
  un-normalised metric term too (:func:`pointmap_losses`), since our synthetic data is metric.
- **Camera pose** (:func:`pose_loss`): camera-to-world poses relative to the first frame,
  ``|t_hat / s_pr - t / s_gt|_2 + |q_hat - q|_2`` with unit quaternions of non-negative ``w``.
- **Pairwise motion** (:func:`pair_pose_loss`, gush3r's, off unless weighted): the geodesic
  angle and the scaled translation distance of every frame pair's relative motion.
- **RGB** (:func:`rgb_loss`): mean squared error of the colour head.
- **Depth edges** (:func:`depth_gradient_loss`, gush3r's, off unless weighted): L1 on the
  horizontal and vertical differences of log depth between neighbouring valid pixels, at
  full resolution and 2x and 4x coarser (MiDaS's multi-scale gradient matching, on log depth
  so that it does not depend on the scale).
- **Detection** (:func:`focal_score_loss`): CenterNet's modified focal loss on the head-patch
  score map (positives ``-(1 - p)^2 log p``, negatives ``-p^2 log(1 - p)``, divided by the
  number of positives).
- **Bodies** (:func:`body_losses`): geodesic joint-rotation error (the issue's choice; Human3R
  uses L1 on rotation matrices), L1 on shape and root translation, L1 on pelvis-relative and
  camera-frame joints and vertices, L1 in pixels on the 2D reprojection of the joints seen in
  the image; **mask**: binary cross-entropy (:func:`mask_loss`).

Every function takes batched tensors and returns scalars that autograd differentiates.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor

from gush3r.body.base import BodyModel, BodyParams
from gush3r.rotation import rotmat_to_quat

__all__ = [
    "body_losses",
    "conf_regression",
    "depth_gradient_loss",
    "focal_score_loss",
    "mask_loss",
    "pointmap_losses",
    "pointmap_scale",
    "pair_pose_loss",
    "pose_loss",
    "relative_poses",
    "rgb_loss",
]


def _check(x: Tensor, shape_tail: tuple[int, ...], name: str) -> None:
    if x.ndim < len(shape_tail) or tuple(x.shape[x.ndim - len(shape_tail):]) != shape_tail:
        raise ValueError(f"{name} must end in {shape_tail}, got {tuple(x.shape)}")


def conf_regression(pred: Tensor, gt: Tensor, conf: Tensor, valid: Tensor,
                    alpha: float = 0.2) -> Tensor:
    """CUT3R's confidence-weighted regression: ``mean_valid(c |x_hat - x| - alpha log c)``.

    Args:
        pred, gt: ``(..., 3)`` points (already normalised as wanted).
        conf: ``(...)`` confidences ``>= 1`` (CUT3R: ``1 + exp(x)``).
        valid: ``(...)`` bool.
    """
    _check(pred, (3,), "pred")
    if pred.shape != gt.shape or conf.shape != pred.shape[:-1] or valid.shape != conf.shape:
        raise ValueError(f"conf_regression: pred {tuple(pred.shape)}, gt {tuple(gt.shape)}, "
                         f"conf {tuple(conf.shape)}, valid {tuple(valid.shape)} do not match")
    if not valid.any():
        return pred.sum() * 0.0
    err = (pred - gt).norm(dim=-1)[valid]
    c = conf[valid]
    return (c * err - alpha * torch.log(c)).mean()


def pointmap_scale(maps: list[Tensor], valids: list[Tensor], confs: list[Tensor]) -> Tensor:
    """Per sample: ``sum w |x| / (sum w + 1e-8)`` over the valid pixels of all ``maps``, with
    ``w = log(conf).clip(min=1e-3)`` (detached), clipped to ``>= 1e-3``.

    Args:
        maps: each ``(B, ..., 3)``; valids, confs: each ``(B, ...)``.

    Returns:
        ``(B,)``.
    """
    num, den = 0.0, 0.0
    for x, v, c in zip(maps, valids, confs, strict=True):
        w = torch.log(c.detach()).clamp(min=1e-3) * v
        num = num + (w * x.norm(dim=-1)).flatten(1).sum(1)
        den = den + w.flatten(1).sum(1)
    return (num / (den + 1e-8)).clamp(min=1e-3)


def pointmap_losses(pred_self: Tensor, pred_world: Tensor, conf_self: Tensor,
                    conf_world: Tensor, gt_self: Tensor, gt_world: Tensor, valid: Tensor, *,
                    metric: bool = True, alpha: float = 0.2) -> dict[str, Tensor]:
    """The self-view and world-view pointmap losses of a clip.

    Args:
        pred_self, pred_world, gt_self, gt_world: ``(B, T, H, W, 3)`` (world: the first
            frame's camera).
        conf_self, conf_world: ``(B, T, H, W)``; valid: ``(B, T, H, W)`` bool.
        metric: the ground truth is metric: add the un-normalised term and normalise the
            prediction by the ground truth's scale (else by its own).

    Returns:
        ``self``, ``world`` (scale-normalised), ``self_metric``, ``world_metric`` (metric only)
        and the scales ``scale_pred``, ``scale_gt`` ``(B,)``.
    """
    for name, x in (("pred_self", pred_self), ("pred_world", pred_world),
                    ("gt_self", gt_self), ("gt_world", gt_world)):
        if x.shape != pred_self.shape or x.ndim != 5:
            raise ValueError(f"{name} must be (B, T, H, W, 3) like pred_self, got "
                             f"{tuple(x.shape)}")
    s_gt = pointmap_scale([gt_self, gt_world], [valid, valid], [conf_self, conf_world])
    s_pr = s_gt if metric else pointmap_scale([pred_self, pred_world], [valid, valid],
                                              [conf_self, conf_world])
    k_gt, k_pr = s_gt.view(-1, 1, 1, 1, 1), s_pr.view(-1, 1, 1, 1, 1)
    out = {"self": conf_regression(pred_self / k_pr, gt_self / k_gt, conf_self, valid, alpha),
           "world": conf_regression(pred_world / k_pr, gt_world / k_gt, conf_world, valid,
                                    alpha),
           "scale_pred": s_pr.detach(), "scale_gt": s_gt.detach()}
    if metric:
        out["self_metric"] = conf_regression(pred_self, gt_self, conf_self, valid, alpha)
        out["world_metric"] = conf_regression(pred_world, gt_world, conf_world, valid, alpha)
    return out


def relative_poses(c2w: Tensor) -> tuple[Tensor, Tensor]:
    """``(B, T, 4, 4)`` camera-to-world -> translation ``(B, T, 3)`` and unit quaternion
    ``(B, T, 4)`` (wxyz, ``w >= 0``) of each pose relative to the first frame."""
    _check(c2w, (4, 4), "c2w")
    rel = torch.linalg.inv(c2w[:, :1]) @ c2w
    q = rotmat_to_quat(rel[..., :3, :3])
    q = torch.where(q[..., :1] < 0, -q, q)
    return rel[..., :3, 3], q


def _pose_tq(c2w: Tensor) -> tuple[Tensor, Tensor]:
    _check(c2w, (4, 4), "c2w")
    q = rotmat_to_quat(c2w[..., :3, :3])
    return c2w[..., :3, 3], torch.where(q[..., :1] < 0, -q, q)


def pose_loss(pred_c2w: Tensor, gt_c2w: Tensor, scale_pred: Tensor | None = None,
              scale_gt: Tensor | None = None, *, relative: bool = True) -> Tensor:
    """``mean |t_hat / s_pr - t / s_gt|_2 + mean |q_hat - q|_2`` over the clip's poses
    relative to its first frame (``(B, T, 4, 4)``; scales ``(B,)``, default 1).

    ``relative=False`` compares the poses as given: both already in the first camera's frame
    (the streaming model's world), so the first predicted pose is held to the identity too."""
    tp, qp = relative_poses(pred_c2w) if relative else _pose_tq(pred_c2w)
    tg, qg = relative_poses(gt_c2w) if relative else _pose_tq(gt_c2w)
    if scale_pred is not None:
        tp = tp / scale_pred.view(-1, 1, 1)
    if scale_gt is not None:
        tg = tg / scale_gt.view(-1, 1, 1)
    return (tp - tg).norm(dim=-1).mean() + (qp - qg).norm(dim=-1).mean()


def pair_pose_loss(pred_c2w: Tensor, gt_c2w: Tensor, scale_pred: Tensor | None = None,
                   scale_gt: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """The relative motion of every pair of a clip's frames (gush3r's, for [cameras]).

    For each pair ``i < j`` the motion ``P_ij = c2w_i^-1 c2w_j`` of the prediction against the
    truth's: the geodesic angle between their rotations (radians; an L1 on the angle, so a
    small turn missed still has a gradient of one, where the quaternion distance of
    :func:`pose_loss` measures ``~theta / 2`` from the first frame only) and the distance of
    their translations, each divided by its sample's scale (default 1).

    Args:
        pred_c2w, gt_c2w: ``(B, T, 4, 4)``, ``T >= 2``.
        scale_pred, scale_gt: ``(B,)``.

    Returns:
        ``(rotation, translation)``: means over the ``B T (T - 1) / 2`` pairs.
    """
    _check(pred_c2w, (4, 4), "pred_c2w")
    if pred_c2w.shape != gt_c2w.shape or pred_c2w.ndim != 4 or pred_c2w.shape[1] < 2:
        raise ValueError(f"pair_pose_loss: pred_c2w {tuple(pred_c2w.shape)} and gt_c2w "
                         f"{tuple(gt_c2w.shape)} must both be (B, T >= 2, 4, 4)")
    T = pred_c2w.shape[1]
    i, j = torch.triu_indices(T, T, 1, device=pred_c2w.device)

    def pairs(c2w: Tensor, scale: Tensor | None) -> tuple[Tensor, Tensor]:
        R, t = c2w[..., :3, :3], c2w[..., :3, 3]
        if scale is not None:
            t = t / scale.view(-1, 1, 1)
        Ri = R[:, i]
        rel_R = Ri.transpose(-1, -2) @ R[:, j]
        rel_t = (Ri.transpose(-1, -2) @ (t[:, j] - t[:, i]).unsqueeze(-1)).squeeze(-1)
        return rel_R, rel_t

    Rp, tp = pairs(pred_c2w, scale_pred)
    Rg, tg = pairs(gt_c2w.to(pred_c2w.dtype), scale_gt)
    return _geodesic(Rp, Rg).mean(), (tp - tg).norm(dim=-1).mean()


def depth_gradient_loss(pred: Tensor, gt: Tensor, valid: Tensor, scales: int = 3,
                        min_depth: float = 1e-3) -> Tensor:
    """Mean L1 difference of the neighbouring-pixel differences of log depth, over the pixel
    pairs valid in both, at ``scales`` resolutions (each 2x coarser, by 2x2 averaging of the
    valid depths), averaged over the scales that have pairs.

    Args:
        pred, gt: ``(..., H, W)`` z-depth (metres); pred clamped to ``>= min_depth``.
        valid: ``(..., H, W)`` bool.
    """
    if pred.shape != gt.shape or valid.shape != pred.shape or pred.ndim < 2:
        raise ValueError(f"depth_gradient_loss: pred {tuple(pred.shape)}, gt "
                         f"{tuple(gt.shape)}, valid {tuple(valid.shape)} must be one (..., H, "
                         "W) shape")
    p = pred.reshape(-1, 1, *pred.shape[-2:])
    g = gt.reshape(-1, 1, *gt.shape[-2:]).to(p)
    v = valid.reshape(-1, 1, *valid.shape[-2:]).to(p)
    terms = []
    for k in range(scales):
        if k:
            w = F.avg_pool2d(v, 2)
            p = F.avg_pool2d(p * v, 2) / w.clamp(min=1e-6)
            g = F.avg_pool2d(g * v, 2) / w.clamp(min=1e-6)
            v = (w > 0.999).to(p)
        if p.shape[-1] < 2 or p.shape[-2] < 2:
            break
        lp, lg = torch.log(p.clamp(min=min_depth)), torch.log(g.clamp(min=min_depth))
        d = lp - lg
        total, count = p.new_zeros(()), p.new_zeros(())
        for dim in (-1, -2):
            n = d.shape[dim]
            a, b = d.narrow(dim, 1, n - 1), d.narrow(dim, 0, n - 1)
            m = v.narrow(dim, 1, n - 1) * v.narrow(dim, 0, n - 1)
            total = total + ((a - b).abs() * m).sum()
            count = count + m.sum()
        if count > 0:
            terms.append(total / count)
    if not terms:
        return pred.sum() * 0.0
    return torch.stack(terms).mean()


def rgb_loss(pred: Tensor, gt: Tensor) -> Tensor:
    """Mean squared error of the colour head against the image (same layout and range)."""
    if pred.shape != gt.shape:
        raise ValueError(f"rgb_loss: pred {tuple(pred.shape)} and gt {tuple(gt.shape)} differ")
    return F.mse_loss(pred, gt)


def focal_score_loss(prob: Tensor, gt: Tensor, eps: float = 1e-7) -> Tensor:
    """CenterNet's modified focal loss on a score map (Human3R's ``_neg_loss`` with a binary
    target): ``-(sum_pos (1 - p)^2 log p + sum_neg p^2 log(1 - p)) / max(num_pos, 1)``.

    Args:
        prob: ``(...)`` probabilities; gt: ``(...)`` 0/1 (1 at each person's head patch).
    """
    if prob.shape != gt.shape:
        raise ValueError(f"focal_score_loss: prob {tuple(prob.shape)} and gt "
                         f"{tuple(gt.shape)} differ")
    p = prob.clamp(eps, 1 - eps)
    pos = gt > 0.5
    pos_term = ((1 - p) ** 2 * torch.log(p))[pos].sum()
    neg_term = (p ** 2 * torch.log(1 - p))[~pos].sum()
    return -(pos_term + neg_term) / pos.sum().clamp(min=1)


def mask_loss(prob: Tensor, gt: Tensor) -> Tensor:
    """Binary cross-entropy of the human-mask head (probabilities) against a 0/1 mask."""
    if prob.shape != gt.shape:
        raise ValueError(f"mask_loss: prob {tuple(prob.shape)} and gt {tuple(gt.shape)} differ")
    return F.binary_cross_entropy(prob.clamp(1e-6, 1 - 1e-6), gt.to(prob.dtype))


def _geodesic(a: Tensor, b: Tensor) -> Tensor:
    """Angle (radians) between rotation matrices: ``atan2(sin, cos)`` from the skew and the
    trace of ``a^T b`` (exact near 0 and pi, unlike ``acos``), with a finite gradient at 0."""
    r = a.transpose(-1, -2) @ b
    cos = (r.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2
    skew = torch.stack([r[..., 2, 1] - r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0],
                        r[..., 1, 0] - r[..., 0, 1]], -1)
    sin = (skew.square().sum(-1) + 1e-20).sqrt() / 2
    return torch.atan2(sin, cos)


def body_losses(body_model: BodyModel, pred: BodyParams, gt: BodyParams, K: Tensor,
                image_size: tuple[int, int], *, min_depth: float = 1e-3,
                max_error_px: float = math.inf) -> dict[str, Tensor]:
    """Losses of N matched people's camera-frame body parameters (batch N each).

    Args:
        body_model: the model both belong to (``AnnyBody`` for the ``tiny`` prior).
        K: ``(N, 3, 3)`` or ``(3, 3)`` intrinsics of each person's image (pixels).
        image_size: ``(H, W)``; 2D terms count the ground-truth joints inside it.
        min_depth: predicted joints are projected from at least this depth (metres).
        max_error_px: each joint's 2D error is capped here (a joint that far off gives no
            gradient: an untrained body behind the camera would otherwise dominate).

    Returns:
        ``rotation`` (mean geodesic angle, radians), ``shape``, ``translation`` (L1),
        ``joints``, ``vertices`` (L1, pelvis-relative, metres), ``joints_cam``,
        ``vertices_cam`` (L1, camera frame), ``joints_2d`` (L1, pixels).
    """
    if pred.batch_size != gt.batch_size:
        raise ValueError(f"body_losses: {pred.batch_size} predicted and {gt.batch_size} "
                         "ground-truth people")
    op, og = body_model(pred), body_model(gt)
    jp, jg = op.joints, og.joints.to(op.joints)
    vp, vg = op.vertices, og.vertices.to(op.vertices)
    out = {
        "rotation": _geodesic(pred.rotations, gt.rotations.to(pred.rotations)).mean(),
        "shape": (pred.shape - gt.shape.to(pred.shape)).abs().mean(),
        "translation": (jp[:, 0] - jg[:, 0]).abs().mean(),
        "joints": ((jp - jp[:, :1]) - (jg - jg[:, :1])).abs().mean(),
        "vertices": ((vp - jp[:, :1]) - (vg - jg[:, :1])).abs().mean(),
        "joints_cam": (jp - jg).abs().mean(),
        "vertices_cam": (vp - vg).abs().mean(),
    }
    K = K.to(jp).expand(jp.shape[0], 3, 3) if K.ndim == 2 else K.to(jp)

    def project(x: Tensor) -> tuple[Tensor, Tensor]:
        z = x[..., 2:3].clamp(min=min_depth)
        uv = (x[..., :2] / z) * torch.stack([K[:, 0, 0], K[:, 1, 1]], -1)[:, None] \
            + torch.stack([K[:, 0, 2], K[:, 1, 2]], -1)[:, None]
        return uv, x[..., 2] > 1e-3

    up, _ = project(jp)
    ug, front = project(jg)
    H, W = image_size
    seen = front & (ug[..., 0] > 0) & (ug[..., 0] < W) & (ug[..., 1] > 0) & (ug[..., 1] < H)
    err = ((up - ug).abs().sum(-1) / 2).clamp(max=max_error_px)
    out["joints_2d"] = err[seen].mean() if seen.any() else jp.sum() * 0.0
    return out

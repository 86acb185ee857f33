"""Camera-trajectory metrics: ATE and RPE after a sim(3) Umeyama alignment.

The protocol of CUT3R and Human3R (``CUT3R/CUT3R`` ``eval/relpose/evo_utils.py``,
``eval_metrics``; ``AdrienBousquieEPFL/Human3R`` carries the same file), which calls the
``evo`` package (``MichaelGrupp/evo``):

- **alignment**: the predicted camera centres are aligned to the ground-truth centres by
  Umeyama's least-squares similarity (``evo.main_ape.ape(..., align=True,
  correct_scale=True)`` -> ``PosePath3D.align`` -> ``evo/core/geometry.py``
  ``umeyama_alignment``), and the *poses* are mapped by it: every predicted centre ``c``
  becomes ``s R c + t`` and every rotation ``R_i`` becomes ``R R_i`` (``align`` scales the
  translations, then left-multiplies by ``[R, t]``); see :func:`transform_poses`;
- **ATE**: ``evo`` APE w.r.t. the translation part, RMSE over frames of
  ``|c_pred_aligned - c_gt|`` (metres), ``stats["rmse"]``;
- **RPE**: ``evo`` RPE on the *aligned* poses (``main_rpe.rpe(..., align=True,
  correct_scale=True, delta=1, delta_unit=frames, all_pairs=True)``), pairs ``(i, i + delta)``
  for every ``i``; the error pose is ``E_i = (Q_i^-1 Q_{i+d})^-1 (P_i^-1 P_{i+d})`` with ``Q``
  ground truth and ``P`` prediction, both c2w (``evo/core/metrics.py`` ``RPE.rpe_base``);
  translation error ``|trans(E_i)|`` (metres, so it depends on the alignment's scale),
  rotation error the angle of ``rot(E_i)`` in degrees; each reported as the RMSE over pairs;
- **datasets**: CUT3R's ``calculate_averages`` takes the plain (unweighted) mean of the
  per-sequence ATE, RPE-trans and RPE-rot.

Poses are camera-to-world ``(F, 4, 4)`` (OpenCV axes, see ``DESIGN.md``); the alignment is
computed in float64 with :func:`gush3r.sim3.umeyama_sim3`. Inputs may be torch tensors or
numpy arrays.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
import torch
from torch import Tensor

from gush3r.camera import ORTHONORMAL_ATOL
from gush3r.eval.inputs import as_tensor
from gush3r.sim3 import apply_sim3, umeyama_sim3

__all__ = [
    "TrajectoryAlign",
    "align_trajectory",
    "ate",
    "rotation_angle_deg",
    "rpe",
    "trajectory_metrics",
    "transform_poses",
]

TrajectoryAlign = Literal["sim3", "se3", "none"]
_ALIGNS = ("sim3", "se3", "none")


def _as_poses(x: Tensor | np.ndarray, name: str) -> Tensor:
    x = as_tensor(x, name)
    if x.ndim != 3 or x.shape[-2:] != (4, 4):
        raise ValueError(f"{name} must have shape (F, 4, 4), got {tuple(x.shape)}")
    if not (x.is_floating_point() or x.dtype in (torch.int32, torch.int64)):
        raise ValueError(f"{name} must be real-valued, got {x.dtype}")
    x = x.detach().to(torch.float64)
    if not bool(torch.isfinite(x).all()):
        raise ValueError(f"{name} has non-finite values")
    bottom = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=torch.float64)
    if bool(((x[:, 3] - bottom).abs() > ORTHONORMAL_ATOL).any()):
        raise ValueError(f"{name}: the last row of every pose must be [0, 0, 0, 1]")
    R = x[:, :3, :3]
    err = (R.transpose(-1, -2) @ R - torch.eye(3, dtype=torch.float64)).abs().amax()
    if x.shape[0] and float(err) > ORTHONORMAL_ATOL:
        raise ValueError(f"{name}: rotations are not orthonormal (max |R^T R - I| = {err:.2e})")
    return x


def _pair(
    pred_c2w: Tensor | np.ndarray, gt_c2w: Tensor | np.ndarray, min_frames: int
) -> tuple[Tensor, Tensor]:
    P = _as_poses(pred_c2w, "pred_c2w")
    Q = _as_poses(gt_c2w, "gt_c2w")
    if P.shape[0] != Q.shape[0]:
        raise ValueError(f"pred_c2w has {P.shape[0]} poses but gt_c2w has {Q.shape[0]}")
    if P.shape[0] < min_frames:
        raise ValueError(f"pred_c2w needs at least {min_frames} poses, got {P.shape[0]}")
    return P, Q


def transform_poses(
    c2w: Tensor | np.ndarray, s: Tensor | float, R: Tensor | np.ndarray, t: Tensor | np.ndarray
) -> Tensor:
    """Map camera poses by the similarity ``x -> s R x + t`` of their world.

    The camera centre ``c`` goes to ``s R c + t`` and the rotation ``R_c`` to ``R R_c`` (a camera
    stays a rigid pose: the scale acts on positions only), as ``evo``'s
    ``PosePath3D.scale`` + ``transform`` do. With ``(s, R, t)`` from :func:`align_trajectory`
    this brings predicted cameras into the ground-truth world.

    Args:
        c2w: ``(4, 4)`` or ``(F, 4, 4)`` camera-to-world poses.
        s: ``()`` scale, ``> 0``.
        R: ``(3, 3)`` rotation.
        t: ``(3,)`` translation.

    Returns:
        poses of ``c2w``'s shape; dtype of ``c2w`` if floating (tensor input), else float64.
    """
    src = torch.from_numpy(c2w) if isinstance(c2w, np.ndarray) else c2w
    if not isinstance(src, Tensor) or src.shape[-2:] != (4, 4) or src.ndim not in (2, 3):
        shape = tuple(src.shape) if isinstance(src, Tensor) else type(src).__name__
        raise ValueError(f"c2w must have shape (4, 4) or (F, 4, 4), got {shape}")
    out_dtype = src.dtype if src.is_floating_point() else torch.float64
    P = src.to(torch.float64)
    Rm = torch.as_tensor(R, dtype=torch.float64, device=P.device)
    tv = torch.as_tensor(t, dtype=torch.float64, device=P.device)
    sv = torch.as_tensor(s, dtype=torch.float64, device=P.device)
    if Rm.shape != (3, 3):
        raise ValueError(f"R must have shape (3, 3), got {tuple(Rm.shape)}")
    if tv.shape != (3,):
        raise ValueError(f"t must have shape (3,), got {tuple(tv.shape)}")
    if sv.ndim != 0 or not float(sv) > 0:
        raise ValueError(f"s must be a positive scalar, got {sv.tolist()}")
    out = P.clone()
    out[..., :3, :3] = Rm @ P[..., :3, :3]
    out[..., :3, 3] = apply_sim3(P[..., :3, 3].reshape(-1, 3), sv, Rm, tv).reshape(
        P.shape[:-2] + (3,)
    )
    return out.to(out_dtype)


def align_trajectory(
    pred_c2w: Tensor | np.ndarray, gt_c2w: Tensor | np.ndarray, with_scale: bool = True
) -> tuple[Tensor, Tensor, Tensor]:
    """Umeyama similarity taking the predicted camera centres onto the ground-truth ones.

    Minimises ``mean_i |c_gt_i - (s R c_pred_i + t)|^2`` (``s = 1`` if not ``with_scale``).

    Args:
        pred_c2w: ``(F, 4, 4)`` predicted poses, ``F >= 3``.
        gt_c2w: ``(F, 4, 4)`` ground-truth poses.
        with_scale: fit the scale (sim(3)); else a rigid fit (se(3)).

    Returns:
        ``s`` ``()``, ``R`` ``(3, 3)``, ``t`` ``(3,)``, float64.
    """
    P, Q = _pair(pred_c2w, gt_c2w, 3)
    s, R, t = umeyama_sim3(P[:, :3, 3], Q[:, :3, 3], with_scale=with_scale)
    return s, R, t


def _aligned(
    pred_c2w: Tensor | np.ndarray,
    gt_c2w: Tensor | np.ndarray,
    align: str,
    min_frames: int,
) -> tuple[Tensor, Tensor, float]:
    """Validated float64 poses, the prediction mapped by the fitted alignment, its scale."""
    if align not in _ALIGNS:
        raise ValueError(f"align must be one of {_ALIGNS}, got {align!r}")
    P, Q = _pair(pred_c2w, gt_c2w, max(min_frames, 3 if align != "none" else 1))
    scale = 1.0
    if align != "none":
        s, R, t = align_trajectory(P, Q, with_scale=align == "sim3")
        if align == "sim3" and not float(s) > 1e-9:
            # a camera that does not move (in the ground truth or the prediction) has no
            # scale to fit: the rigid fit instead
            s, R, t = align_trajectory(P, Q, with_scale=False)
        P = transform_poses(P, s, R, t)
        scale = float(s)
    return P, Q, scale


def rotation_angle_deg(R: Tensor | np.ndarray) -> Tensor:
    """Angle of rotation matrices in degrees, in ``[0, 180]``.

    ``atan2(|vee(R - R^T)| / 2, (trace R - 1) / 2)``, accurate near 0 and 180 degrees.

    Args:
        R: ``(..., 3, 3)`` rotations.

    Returns:
        ``(...)`` float64.
    """
    Rm = torch.as_tensor(R).to(torch.float64)
    if Rm.ndim < 2 or Rm.shape[-2:] != (3, 3):
        raise ValueError(f"R must have shape (..., 3, 3), got {tuple(Rm.shape)}")
    skew = torch.stack(
        [
            Rm[..., 2, 1] - Rm[..., 1, 2],
            Rm[..., 0, 2] - Rm[..., 2, 0],
            Rm[..., 1, 0] - Rm[..., 0, 1],
        ],
        dim=-1,
    )
    sin = skew.norm(dim=-1) / 2
    cos = (Rm.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2
    return torch.rad2deg(torch.atan2(sin, cos))


def ate(
    pred_c2w: Tensor | np.ndarray,
    gt_c2w: Tensor | np.ndarray,
    align: TrajectoryAlign = "sim3",
) -> float:
    """Absolute trajectory error: RMSE of camera-centre distances after alignment, metres.

    Args:
        pred_c2w: ``(F, 4, 4)`` predicted poses (``F >= 3`` unless ``align="none"``).
        gt_c2w: ``(F, 4, 4)`` ground-truth poses.
        align: ``"sim3"`` (CUT3R / Human3R), ``"se3"`` (no scale) or ``"none"``.
    """
    P, Q, _ = _aligned(pred_c2w, gt_c2w, align, 1)
    return _ate(P, Q)


def _ate(P: Tensor, Q: Tensor) -> float:
    d = (P[:, :3, 3] - Q[:, :3, 3]).norm(dim=-1)
    return float((d * d).mean().sqrt())


def rpe(
    pred_c2w: Tensor | np.ndarray,
    gt_c2w: Tensor | np.ndarray,
    delta: int = 1,
    align: TrajectoryAlign = "sim3",
) -> dict[str, float]:
    """Relative pose error over frame pairs ``(i, i + delta)``, on the aligned poses.

    Args:
        pred_c2w: ``(F, 4, 4)`` predicted poses, ``F > delta`` (and ``F >= 3`` if aligned).
        gt_c2w: ``(F, 4, 4)`` ground-truth poses.
        delta: frame offset, ``>= 1`` (CUT3R uses 1).
        align: ``"sim3"`` (CUT3R / Human3R), ``"se3"`` or ``"none"``.

    Returns:
        ``trans``: RMSE of ``|trans(E_i)|`` (metres); ``rot_deg``: RMSE of the angle of
        ``rot(E_i)`` (degrees); ``num_pairs``.
    """
    delta = _check_delta(delta)
    P, Q, _ = _aligned(pred_c2w, gt_c2w, align, delta + 1)
    return _rpe(P, Q, delta)


def _check_delta(delta: int) -> int:
    if isinstance(delta, bool) or not isinstance(delta, int | np.integer) or delta < 1:
        raise ValueError(f"delta must be an int >= 1, got {delta!r}")
    return int(delta)


def _rpe(P: Tensor, Q: Tensor, delta: int) -> dict[str, float]:
    rel_p = torch.linalg.inv(P[:-delta]) @ P[delta:]
    rel_q = torch.linalg.inv(Q[:-delta]) @ Q[delta:]
    E = torch.linalg.inv(rel_q) @ rel_p
    trans = E[:, :3, 3].norm(dim=-1)
    rot = rotation_angle_deg(E[:, :3, :3])
    return {
        "trans": float((trans * trans).mean().sqrt()),
        "rot_deg": float((rot * rot).mean().sqrt()),
        "num_pairs": int(E.shape[0]),
    }


def trajectory_metrics(
    pred_c2w: Tensor | np.ndarray,
    gt_c2w: Tensor | np.ndarray,
    *,
    align: TrajectoryAlign = "sim3",
    delta: int = 1,
) -> dict[str, float]:
    """ATE, RPE-trans and RPE-rot of one sequence, as CUT3R's ``eval_metrics`` reports them.

    Returns:
        ``ate`` (m), ``rpe_trans`` (m), ``rpe_rot_deg`` (degrees), ``scale`` (the alignment's
        scale; 1 for ``"se3"`` and ``"none"``).
    """
    delta = _check_delta(delta)
    P, Q, scale = _aligned(pred_c2w, gt_c2w, align, delta + 1)
    r = _rpe(P, Q, delta)
    return {
        "ate": _ate(P, Q),
        "rpe_trans": r["trans"],
        "rpe_rot_deg": r["rot_deg"],
        "scale": scale,
    }

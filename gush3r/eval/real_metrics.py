"""The metrics of the real-footage benchmark (:mod:`gush3r.eval.real`), pure functions of
arrays: cameras against a reference up to a similarity (COLMAP's), depth at the reference's
triangulated points, and people counted against a clip's manifest.

Poses are camera-to-world ``(F, 4, 4)`` (OpenCV axes). COLMAP's world has an arbitrary scale,
rotation and origin, so:

- rotations are compared *relative to the first frame* (``R_0^T R_i``: invariant to any
  rotation of either world): per frame the angle of ``(R_0^T R_i)_ref^T (R_0^T R_i)_pred``;
- the camera-centre ATE is taken after a sim(3) Umeyama fit (the rigid fit when one path
  does not move) and divided by the reference path's extent (the largest distance between two
  of its centres), a number without units;
- depth is compared after one scale per clip (the median of ``z_ref / z_pred`` over every point
  of every frame: the "usual per-sequence median scaling"), and, as a check that the depth and
  the cameras share one scale, after the scale of the camera fit instead. The metric scale
  itself cannot be checked: COLMAP does not know it.
"""

from __future__ import annotations

import math
import statistics

import numpy as np
import torch

from gush3r.eval.depth import abs_rel, delta
from gush3r.eval.trajectory import _aligned, rotation_angle_deg, transform_poses
from gush3r.sim3 import umeyama_sim3

__all__ = ["camera_metrics", "camera_motion", "depth_metrics", "fit_reference_sim3",
           "path_extent", "people_metrics", "relative_rotations"]


def _poses(x, name: str) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    if a.ndim != 3 or a.shape[1:] != (4, 4):
        raise ValueError(f"{name} must be (F, 4, 4), got {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"{name} has non-finite poses (give the registered frames only)")
    return a


def relative_rotations(c2w) -> np.ndarray:
    """``(F, 3, 3)``: each frame's rotation relative to the first, ``R_0^T R_i``."""
    P = _poses(c2w, "c2w")
    R = P[:, :3, :3]
    return np.einsum("ji,fjk->fik", R[0], R)


def path_extent(c2w) -> float:
    """The largest distance between two camera centres of ``(F, 4, 4)`` poses."""
    c = _poses(c2w, "c2w")[:, :3, 3]
    if len(c) < 2:
        return 0.0
    d = np.linalg.norm(c[:, None] - c[None], axis=-1)
    return float(d.max())


def camera_motion(c2w) -> dict:
    """How far one camera path turns and moves, without a reference: what a clip whose
    reference fails still tells (a camera on a tripod should show about 0).

    Args:
        c2w: ``(F, 4, 4)`` poses, ``F >= 2``.

    Returns:
        ``total_rot_deg`` (first to last frame), ``max_rot_deg`` (the farthest any frame
        turns from the first), ``step_rot_median_deg`` (the median turn between consecutive
        frames), ``path_extent`` (the path's units) and ``frames``.
    """
    P = _poses(c2w, "c2w")
    if len(P) < 2:
        raise ValueError(f"camera_motion needs at least 2 frames, got {len(P)}")
    ang = rotation_angle_deg(torch.from_numpy(relative_rotations(P))).numpy()
    R = P[:, :3, :3]
    steps = rotation_angle_deg(torch.from_numpy(
        np.einsum("fji,fjk->fik", R[:-1], R[1:]))).numpy()
    return {"frames": len(P), "total_rot_deg": float(ang[-1]), "max_rot_deg": float(ang.max()),
            "step_rot_median_deg": float(np.median(steps)), "path_extent": path_extent(P)}


def camera_metrics(pred_c2w, ref_c2w) -> dict:
    """Our cameras against a reference known up to a similarity (frames in step).

    Args:
        pred_c2w, ref_c2w: ``(F, 4, 4)``, ``F >= 3``, the same frames (registered ones only).

    Returns:
        ``rot_err_median_deg``, ``rot_err_max_deg`` (each frame's rotation relative to the
        first, against the reference's), ``total_rot_deg`` and ``ref_total_rot_deg`` (first
        to last frame), ``max_rot_deg`` and ``ref_max_rot_deg`` (the farthest any frame turns
        from the first), ``ate`` (reference units, after the sim(3) fit), ``path_extent``
        (reference units), ``ate_fraction`` (``ate / path_extent``; NaN when the reference
        barely moves: less than 1e-6 of its scene), ``scale`` (the fit's), ``frames``.
    """
    P, Q = _poses(pred_c2w, "pred_c2w"), _poses(ref_c2w, "ref_c2w")
    if P.shape != Q.shape:
        raise ValueError(f"pred_c2w {P.shape} and ref_c2w {Q.shape} differ")
    if len(P) < 3:
        raise ValueError(f"camera_metrics needs at least 3 frames, got {len(P)}")
    rp, rq = relative_rotations(P), relative_rotations(Q)
    err = rotation_angle_deg(torch.from_numpy(np.einsum("fji,fjk->fik", rq, rp))).numpy()
    ang_p = rotation_angle_deg(torch.from_numpy(rp)).numpy()
    ang_q = rotation_angle_deg(torch.from_numpy(rq)).numpy()
    Pa, Qt, scale = _aligned(torch.from_numpy(P), torch.from_numpy(Q), "sim3", 3)
    d = (Pa[:, :3, 3] - Qt[:, :3, 3]).norm(dim=-1)
    ate = float((d * d).mean().sqrt())
    extent = path_extent(Q)
    return {"frames": len(P), "rot_err_median_deg": float(np.median(err[1:])),
            "rot_err_max_deg": float(err.max()), "total_rot_deg": float(ang_p[-1]),
            "ref_total_rot_deg": float(ang_q[-1]), "max_rot_deg": float(ang_p.max()),
            "ref_max_rot_deg": float(ang_q.max()), "ate": ate, "path_extent": extent,
            "ate_fraction": ate / extent if extent > 1e-9 else math.nan, "scale": scale}


def fit_reference_sim3(pred_c2w, ref_c2w, scale: float | None = None
                       ) -> tuple[float, np.ndarray, np.ndarray]:
    """The similarity ``x -> s R x + t`` taking our world to the reference's, from the frames
    of both.

    ``R`` is the rotation nearest to ``sum_i R_ref,i R_pred,i^T`` (defined even when the
    cameras only turn); ``s`` is ``scale`` when given (e.g. the depth's median scale: the one
    that holds when our cameras barely move), else the least-squares scale of the centres
    given ``R`` (1 when our centres do not spread); ``t`` then fits the centres.

    Returns:
        ``s``, ``R (3, 3)``, ``t (3,)``.
    """
    P, Q = _poses(pred_c2w, "pred_c2w"), _poses(ref_c2w, "ref_c2w")
    if P.shape != Q.shape or len(P) < 1:
        raise ValueError(f"fit_reference_sim3: pred {P.shape} and ref {Q.shape}")
    tips_p = np.concatenate([P[:, :3, :3].transpose(0, 2, 1).reshape(-1, 3),
                             -P[:, :3, :3].transpose(0, 2, 1).reshape(-1, 3)])
    tips_q = np.concatenate([Q[:, :3, :3].transpose(0, 2, 1).reshape(-1, 3),
                             -Q[:, :3, :3].transpose(0, 2, 1).reshape(-1, 3)])
    _, R, _ = umeyama_sim3(torch.from_numpy(tips_p), torch.from_numpy(tips_q), with_scale=False)
    R = R.numpy()
    cp, cq = P[:, :3, 3] @ R.T, Q[:, :3, 3]
    cp0, cq0 = cp - cp.mean(0), cq - cq.mean(0)
    if scale is None:
        spread = float((cp0 ** 2).sum())
        s = float((cp0 * cq0).sum()) / spread if spread > 1e-12 else 1.0
        s = s if s > 0 else 1.0
    else:
        if not scale > 0:
            raise ValueError(f"fit_reference_sim3: scale must be > 0, got {scale}")
        s = float(scale)
    t = cq.mean(0) - s * cp.mean(0)
    return s, R, t


def depth_metrics(pred: np.ndarray, ref: np.ndarray, frame: np.ndarray,
                  camera_scale: float | None = None) -> dict:
    """Depth at reference points: AbsRel and delta < 1.25 after one median scale per clip
    (and after ``camera_scale``, the camera fit's, when given).

    Args:
        pred: ``(n,)`` our depth at the points (our units, metres).
        ref: ``(n,)`` the reference's depth of the same points (its units), > 0.
        frame: ``(n,)`` which frame each pair is from (for the per-frame scale spread).
        camera_scale: the scale that takes our world to the reference's (from the cameras).

    Returns:
        ``points``, ``frames``, ``median_scale`` (``median(ref / pred)``), ``abs_rel``,
        ``delta_1.25``, ``frame_scale_spread`` (the standard deviation over frames of the log
        of each frame's own median scale: 0 when every frame has the same scale), and with
        ``camera_scale``: ``camera_scale``, ``scale_ratio`` (``camera_scale /
        median_scale``: 1 when depth and cameras agree), ``abs_rel_camera_scale``,
        ``delta_1.25_camera_scale``.
    """
    p, g, fr = (np.asarray(a, dtype=np.float64).reshape(-1) for a in (pred, ref, frame))
    if not len(p) == len(g) == len(fr):
        raise ValueError(f"depth_metrics: {len(p)} predictions, {len(g)} references, "
                         f"{len(fr)} frame indices")
    ok = np.isfinite(p) & np.isfinite(g) & (p > 0) & (g > 0)
    p, g, fr = p[ok], g[ok], fr[ok]
    if not len(p):
        return {"points": 0, "frames": 0, "median_scale": math.nan, "abs_rel": math.nan,
                "delta_1.25": math.nan, "frame_scale_spread": math.nan}
    s = float(np.median(g / p))
    pt, gt = torch.from_numpy(s * p), torch.from_numpy(g)
    per_frame = [float(np.median(g[fr == f] / p[fr == f])) for f in np.unique(fr)]
    out = {"points": int(len(p)), "frames": int(len(per_frame)), "median_scale": s,
           "abs_rel": abs_rel(pt, gt, max_depth=None),
           "delta_1.25": delta(pt, gt, max_depth=None),
           "frame_scale_spread": (statistics.pstdev(np.log(per_frame).tolist())
                                  if len(per_frame) > 1 else 0.0)}
    if camera_scale is not None and camera_scale > 0:
        pc = torch.from_numpy(camera_scale * p)
        out |= {"camera_scale": float(camera_scale), "scale_ratio": camera_scale / s,
                "abs_rel_camera_scale": abs_rel(pc, gt, max_depth=None),
                "delta_1.25_camera_scale": delta(pc, gt, max_depth=None)}
    return out


def people_metrics(track_frames: dict[int, list[int]], detections: list[int], people: int,
                   min_frames: int = 1, background: int = 0) -> dict:
    """Tracks and per-frame detections against the number of people visible in a clip.

    Without per-person ground truth a track cannot be told real or phantom one by one; the
    counts bound them: at most ``people`` tracks can be real, so ``phantom_tracks =
    max(0, tracks - people)``, and a person no frame's detections reach is missed:
    ``missed_people = max(0, people - max_f detections_f)``. People in the background (too
    small or far to require, the manifest's ``background_people``) may be tracked or not:
    they are neither missed nor phantom, so ``phantom_tracks = max(0, tracks - people -
    background)`` and a frame counts right with ``people`` to ``people + background``
    detections.

    Args:
        track_frames: track id -> the frames (clip positions) it was seen in.
        detections: people tracked in each frame of the clip.
        people: the people visible in the clip (the manifest's count).
        min_frames: tracks seen in fewer frames are counted apart (``short_tracks``) too.
        background: people in the background that may or may not be tracked.

    Returns:
        ``people``, ``background``, ``tracks``, ``phantom_tracks``, ``missed_people``,
        ``tracks_per_person`` (NaN without people), ``mean_detections`` (per frame),
        ``frames_count_right`` (the fraction of frames with ``people`` to ``people +
        background`` detections), ``frames_over`` / ``frames_under`` (fractions with more /
        fewer), ``lifetime_median`` (frames from a track's first to its last sighting,
        inclusive), ``short_tracks``, ``lifetimes``
        (``{track: [first, last, frames seen]}``).
    """
    if people < 0:
        raise ValueError(f"people must be >= 0, got {people}")
    if background < 0:
        raise ValueError(f"background people must be >= 0, got {background}")
    det = np.asarray(detections, dtype=np.int64)
    n = len(det)
    life = {int(k): [int(min(v)), int(max(v)), len(set(v))] for k, v in track_frames.items()
            if len(v)}
    tracks = len(life)
    spans = [b - a + 1 for a, b, _ in life.values()]
    top = people + background
    return {"people": people, "background": background, "tracks": tracks,
            "phantom_tracks": max(0, tracks - top),
            "missed_people": max(0, people - (int(det.max()) if n else 0)),
            "tracks_per_person": tracks / people if people else math.nan,
            "mean_detections": float(det.mean()) if n else math.nan,
            "frames_count_right": (float(((det >= people) & (det <= top)).mean()) if n
                                   else math.nan),
            "frames_over": float((det > top).mean()) if n else math.nan,
            "frames_under": float((det < people).mean()) if n else math.nan,
            "lifetime_median": float(np.median(spans)) if spans else math.nan,
            "short_tracks": sum(1 for _, _, k in life.values() if k < min_frames),
            "lifetimes": {str(k): v for k, v in sorted(life.items())}}


def transform_reference(c2w: np.ndarray, s: float, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Our ``(F, 4, 4)`` poses mapped into the reference's world by ``x -> s R x + t``."""
    return transform_poses(torch.from_numpy(np.asarray(c2w, np.float64)), s,
                           torch.from_numpy(R), torch.from_numpy(t)).numpy()

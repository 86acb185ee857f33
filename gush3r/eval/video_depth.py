"""The video-depth protocol (GUSH3R Table 5), with the prior's cameras and people from the
same pass, a function returning a plain dict of numbers.

Every frame streams through the reconstructor (or the prior alone, ``render=False``); the
prior's depth (``pts_self`` z) and the depth of the reconstruction rendered from the frame's
predicted camera (alpha > 0.5, else invalid: 0) are compared with the ground truth mapped into
the network's pixels (:class:`~gush3r.foundation.preprocess.NetworkCrop`, nearest), with one
alignment per sequence (:func:`~gush3r.eval.depth.video_depth_metrics`), sequences weighted by
valid pixels.
"""

from __future__ import annotations

import math
import statistics
from collections.abc import Callable, Iterable

import torch
from torch import Tensor

from gush3r.body.base import BodyModel
from gush3r.eval.confidence import confidence_auroc, confidence_sweep
from gush3r.eval.depth import aggregate, valid_depth_mask, video_depth_metrics
from gush3r.eval.people import detection_metrics, head_radius, match_people, mpjpe, pa_mpjpe, pve
from gush3r.eval.trajectory import trajectory_metrics
from gush3r.foundation.preprocess import NetworkCrop
from gush3r.foundation.prior import PriorFrame
from gush3r.stream.model import Gush3rModel
from gush3r.stream.reconstructor import StreamingReconstructor

__all__ = ["prior_stream_scores", "video_depth"]


def _gt_people_in_camera(frame, body_model: BodyModel, crop: NetworkCrop) -> dict | None:
    """The visible ground-truth people of ``frame`` whose head is in front of the camera and
    inside the network image (what the network could see): joints ``(G, J, 3)``, vertices
    ``(G, V, 3)`` in its camera and head pixels ``(G, 2)`` in the network's pixels."""
    bodies = [b for b in frame.bodies if b.visible]
    if not bodies:
        return {"joints": None, "verts": None, "uv": torch.zeros(0, 2)}
    w2c = torch.linalg.inv(frame.c2w.double())
    head = body_model.joint_names.index("head")
    joints, verts, heads = [], [], []
    for b in bodies:
        out = body_model(b.params)
        m2w = b.model_to_world.double()
        A = (w2c @ m2w).to(out.joints)
        joints.append(out.joints[0] @ A[:3, :3].T + A[:3, 3])
        verts.append(out.vertices[0] @ A[:3, :3].T + A[:3, 3])
        heads.append(out.joints[0, head].double() @ m2w[:3, :3].T + m2w[:3, 3])
    uv, z = frame.camera.project(torch.stack(heads))
    uv = crop.map_pixels(uv)
    H, W = crop.size
    seen = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
    idx = torch.nonzero(seen).flatten()
    if len(idx) == 0:
        return {"joints": None, "verts": None, "uv": torch.zeros(0, 2)}
    return {"joints": torch.stack(joints)[idx], "verts": torch.stack(verts)[idx], "uv": uv[idx]}


def _confidence_scores(pred: Tensor, gt: Tensor, conf_self: Tensor, conf_world: Tensor,
                       metrics: dict, max_depth: float, pool: dict[str, list[Tensor]],
                       sample: int = 4) -> dict[str, float]:
    """The AUROC of the prior's confidences (self and world) against the per-pixel relative
    depth error of the aligned prediction ``scale * pred + shift`` (``(F, H, W)`` each), and
    every ``sample``-th valid pixel's world confidence and error added to ``pool``."""
    valid = valid_depth_mask(pred, gt, max_depth=max_depth)
    if int(valid.sum()) < 2:
        return {}
    p, g = pred.double()[valid], gt.double()[valid]
    err = ((metrics["scale"] * p + metrics["shift"]) - g).abs() / g
    pool["world"].append(conf_world[valid][::sample].double())
    pool["error"].append(err[::sample])
    return {"conf_auroc": confidence_auroc(conf_self[valid], err),
            "conf_world_auroc": confidence_auroc(conf_world[valid], err)}


def video_depth(model: Gush3rModel, sequences: Iterable, *, align: str = "scale",
                max_depth: float = 70.0, max_frames: int | None = None,
                progress: Callable[[str], None] | None = None, render: bool = True) -> dict:
    """The video-depth protocol (see the module docstring) for the prior's depth
    (``"prior"``) and the rendered reconstruction's (``"render"``), with, from the same pass,
    the prior's camera trajectory (``"camera"``: ATE / RPE after sim(3) alignment, plain mean
    over sequences as CUT3R averages them) and people (``"people"``: detection recall /
    precision by head matching within :func:`~gush3r.eval.people.head_radius` of the network
    image, MPJPE / PVE / PA-MPJPE in mm of the matched people when the sequence's body model
    is the prior's; not for the oracle, whose people are the ground truth), and the meaning
    of the prior's confidences (``"confidence"``: the mean per-sequence AUROC of the self and
    world confidence against the per-pixel depth error after the sequence's alignment,
    :func:`~gush3r.eval.confidence.confidence_auroc`, and what world-confidence thresholds keep,
    :func:`~gush3r.eval.confidence.confidence_sweep`, the ``scene`` reconstructor's filter).

    Args:
        align: ``"scale"`` (default: the per-sequence L1 scale CUT3R and Human3R report),
            ``"median"``, ``"scale_shift"`` or ``"metric"``
            (:func:`~gush3r.eval.depth.video_depth_metrics`).
        max_frames: the first frames of each sequence only.
        render: also reconstruct and score the rendered depth (False: the prior alone, which
            is all a foundation model's evaluation needs, and much faster).

    A sequence whose prediction cannot be aligned (e.g. no positive depth for a median or
    scale fit: an untrained model) is reported with its ``error`` and left out of the
    aggregate, which counts it in ``failed_sequences``.
    """
    per: dict[str, list[dict]] = {"prior": [], "render": []}
    cams: list[dict] = []
    conf_pool: dict[str, list[Tensor]] = {"world": [], "error": []}
    det = {"pred": [], "gt": [], "radius": []}
    errs: dict[str, list[Tensor]] = {"mpjpe": [], "pve": [], "pa_mpjpe": []}
    bm = model.body_model
    for seq in sequences:
        n = len(seq) if max_frames is None else min(len(seq), max_frames)
        prior = model.prior_for(seq)
        rec = StreamingReconstructor.from_model(model, prior) if render else None
        pstate = None if render else prior.init_state()
        same_body = seq.has_bodies and seq.meta.body_model == getattr(bm, "name", None)
        pd, rd, gd, pc, gc, cs, cw = [], [], [], [], [], [], []
        for i in range(n):
            fr = seq.frame(i)
            inp, crop = model.prior_input(prior, seq, i, fr.rgb)
            if rec is not None:
                r = rec.step(inp)
                pf, c2w = r.prior, r.camera.c2w
                with torch.no_grad():
                    out = rec.render(r.camera, i)
                rd.append(torch.where(out.alpha > 0.5, out.depth, torch.zeros_like(out.depth))
                          .float().cpu())
            else:
                with torch.no_grad():
                    pf, pstate = prior.step(inp, pstate)
                c2w = pf.c2w[0]
            pd.append(pf.pts_self[0, ..., 2].float().cpu())
            cs.append(pf.conf_self[0].float().cpu())
            cw.append(pf.conf_world[0].float().cpu())
            gd.append(crop.apply(torch.where(fr.depth_valid, fr.depth, torch.zeros_like(fr.depth))))
            pc.append(c2w.double().cpu())
            gc.append(fr.c2w.double())
            if not model.oracle and same_body:
                with torch.no_grad():
                    _people_errors(pf, _gt_people_in_camera(fr, bm, crop), bm, crop, det,
                                   errs)
        gt = torch.stack(gd)
        if n >= 3:
            cams.append(_camera_row(torch.stack(pc), torch.stack(gc)))
        if not (gt > 0).any():
            if progress:
                progress(f"skip {seq.path}: no ground-truth depth")
            continue
        preds = [("prior", torch.stack(pd))] + ([("render", torch.stack(rd))] if rd else [])
        for name, pred in preds:
            try:
                m = video_depth_metrics(pred, gt, align=align, max_depth=max_depth)
            except ValueError as exc:  # e.g. a median alignment of a non-positive prediction
                m = {"error": str(exc)}
            m["sequence"] = str(seq.path)
            if name == "prior" and "error" not in m:
                m.update(_confidence_scores(pred, gt, torch.stack(cs), torch.stack(cw), m,
                                            max_depth, conf_pool))
            per[name].append(m)
        if progress:
            progress(f"{seq.path}: prior AbsRel {per['prior'][-1].get('abs_rel', math.nan):.3f}")
    if not per["prior"]:
        raise ValueError("video_depth: no sequence has ground-truth depth")
    out = {"protocol": "depth", "model": model.name,
           "settings": {"align": align, "max_depth": max_depth, "max_frames": max_frames},
           "sequences": per}
    if not render:
        del per["render"]
    for name, rows in per.items():
        ok = [r for r in rows if "error" not in r]
        out[name] = aggregate(ok) if ok else {"error": "no sequence could be scored"}
        out[name]["failed_sequences"] = len(rows) - len(ok)
    scored = [r for r in per["prior"] if math.isfinite(r.get("conf_auroc", math.nan))]
    if scored:
        out["confidence"] = {
            "auroc": statistics.fmean(r["conf_auroc"] for r in scored),
            "auroc_world": statistics.fmean(r["conf_world_auroc"] for r in scored),
            "sequences": len(scored),
            "sweep_world": confidence_sweep(torch.cat(conf_pool["world"]),
                                            torch.cat(conf_pool["error"]))}
    out["camera"] = ({k: statistics.fmean(c[k] for c in cams) for k in cams[0]} | {
        "sequences": len(cams)} if cams else {})
    if det["gt"]:
        out["people"] = detection_metrics(det["pred"], det["gt"], det["radius"])
        for k, v in errs.items():
            out["people"][k] = float(torch.cat(v).mean()) if v else math.nan
        out["people"]["matched"] = sum(len(v) for v in errs["mpjpe"])
    return out


def _camera_row(pred: Tensor, gt: Tensor) -> dict:
    """One sequence's camera scores: ATE / RPE after sim(3) (:func:`trajectory_metrics`)
    and, as the real-footage protocol reports them, each frame's rotation relative to the
    first against the truth's (median, degrees) and the total rotation, ours and the truth's
    (:func:`~gush3r.eval.real_metrics.camera_metrics`)."""
    from gush3r.eval.real_metrics import camera_metrics

    row = trajectory_metrics(pred, gt)
    gt_rel = torch.linalg.inv(gt[0])[None] @ gt  # the truth's world may not be its first camera
    m = camera_metrics(pred.numpy(), gt_rel.numpy())
    row.update({"rot_err_median_deg": m["rot_err_median_deg"],
                "total_rot_deg": m["total_rot_deg"], "gt_total_rot_deg": m["ref_total_rot_deg"]})
    return row


def _people_errors(pf: PriorFrame, gt: dict, bm: BodyModel, crop: NetworkCrop, det: dict,
                   errs: dict) -> None:
    """Collect one frame's detections and, for matched people, their 3D errors (mm)."""
    h = pf.humans
    pred_uv = h.head_uv.double().cpu() if len(h) else torch.zeros(0, 2, dtype=torch.float64)
    H, W = crop.size
    radius = head_radius(W, H)
    det["pred"].append(pred_uv)
    det["gt"].append(gt["uv"].double())
    det["radius"].append(radius)
    pairs = match_people(pred_uv, gt["uv"], radius) if len(h) and gt["joints"] is not None \
        else []
    if not pairs or h.body is None:
        return
    out = bm(h.body)
    ip = [i for i, _ in pairs]
    ig = [j for _, j in pairs]
    pj, gj = out.joints[ip].double().cpu(), gt["joints"][ig].double().cpu()
    pv, gv = out.vertices[ip].double().cpu(), gt["verts"][ig].double().cpu()
    errs["mpjpe"].append(mpjpe(pj, gj, reduction="none").reshape(-1))
    errs["pve"].append(pve(pv, gv, pj[:, 0], gj[:, 0], reduction="none").reshape(-1))
    errs["pa_mpjpe"].append(pa_mpjpe(pj, gj, reduction="none").reshape(-1))


def prior_stream_scores(prior, body_model: BodyModel, sequences: list, frames: int
                        ) -> dict[str, float]:
    """The test protocol on validation sequences: the first ``frames`` frames of each
    streamed through ``prior.step`` as inference does (its own detections, threshold and
    NMS), scored by :func:`gush3r.eval.video_depth.video_depth` with the prior alone: depth
    AbsRel and δ<1.25 (one median scale per sequence, and metric), camera ATE, person
    recall / precision / MPJPE, and the confidence's AUROC against the depth error."""
    m = Gush3rModel(prior, None, None, body_model, name="validation")
    out: dict[str, float] = {}
    for align in ("median", "metric"):
        r = video_depth(m, sequences, align=align, max_frames=frames, render=False)
        d = r["prior"]
        out[f"abs_rel_{align}"] = d.get("abs_rel", math.nan)
        out[f"delta_{align}"] = d.get("delta_1.25", math.nan)
        if align == "median":
            out["ate"] = r["camera"].get("ate", math.nan)
            people = r.get("people") or {}
            for k in ("recall", "precision", "mpjpe"):
                v = people.get(k, math.nan)
                out[k] = math.nan if v is None else float(v)
            out["conf_auroc"] = (r.get("confidence") or {}).get("auroc", math.nan)
    return out

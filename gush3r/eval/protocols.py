"""The paper's evaluation protocols, each a function returning a plain dict of numbers.

**Novel view synthesis** (:func:`nvs`; GUSH3R sec. 4.2-4.3, Tables 2, 3, 6). A sequence is cut
into windows of ``span`` consecutive frames (window ``w`` starts at ``w * span``; at most
``max_windows`` per sequence; a shorter sequence is one window of all its frames). In a window
of ``L`` frames starting at ``s``, the ``N`` input frames are evenly spaced and include both
ends: ``s + floor(k (L - 1) / (N - 1) + 0.5)`` (rounded half up) for ``k = 0 .. N - 1``
(:func:`input_frames`); every other frame of the window is a target. The input frames stream,
in order, through a fresh reconstructor. Then:

1. *Cameras*: the predicted input cameras are aligned to the ground truth by one similarity
   (:func:`align_cameras`: the rotation from the chordal mean of ``R_gt R_pred^T``, scale and
   translation by least squares on the camera centres given that rotation; scale 1 when the
   camera does not move), and the reconstruction is moved into the ground-truth world with it.
   Every frame is rendered with its ground-truth camera (intrinsics and pose) at the dataset's
   resolution, on a black background.
2. *People*: each reconstructed track is identified with a ground-truth person by voting:
   its posed Gaussians at the input frames are projected into the ground-truth instance masks
   (Hungarian on the vote counts). At a frame the person is posed with (``body=``):
   ``"gt"``: the ground-truth body parameters of that frame (the sequence's body model must be
   the reconstruction's); ``"prior"`` (the paper's setting for its own rows): the prior's body
   parameters at that frame, from a second pass of the prior over every frame of the window
   (its detections identified with people by the same mask vote, its world aligned to the
   ground truth by :func:`align_cameras` over all the window's frames).
3. *Scores*: PSNR, SSIM (3DGS's), LPIPS (AlexNet, v0.1) on the full image, on the scene only
   (ground-truth background pixels: masked PSNR/SSIM, :func:`~gush3r.eval.metrics.masked_lpips`)
   and on people only (person pixels), for the target frames and, separately, the input frames.
   Means are over frames (NaN-free: a frame without person pixels does not enter the human
   means), pooled over all windows of all sequences.

**Video depth** (:func:`video_depth`; Table 5, and the prior's cameras and people from the
same pass): every frame streams through the reconstructor;
the prior's depth (``pts_self`` z) and the depth of the reconstruction rendered from the
frame's predicted camera (alpha > 0.5, else invalid: 0) are compared with the ground truth
mapped into the network's pixels (:class:`~gush3r.eval.model.NetworkCrop`, nearest), with one
alignment per sequence (:func:`~gush3r.eval.depth.video_depth_metrics`), sequences weighted by
valid pixels.

**Speed** (:func:`speed`): per-stage wall time of the streaming reconstructor (median over
frames after the first), frames/s, peak resident memory (and peak CUDA memory per stage on a
GPU).
"""

from __future__ import annotations

import math
import resource
import statistics
import time
from collections import Counter
from collections.abc import Callable, Iterable
from contextlib import contextmanager
from dataclasses import asdict, dataclass

import numpy as np
import torch
from torch import Tensor

from gush3r.camera import Camera, sim3_to_matrix
from gush3r.eval.depth import (
    aggregate,
    confidence_auroc,
    confidence_sweep,
    valid_depth_mask,
    video_depth_metrics,
)
from gush3r.eval.metrics import LPIPS, masked_lpips, psnr, ssim
from gush3r.eval.model import EvalModel
from gush3r.eval.people import detection_metrics, head_radius, match_people, mpjpe, pa_mpjpe, pve
from gush3r.eval.trajectory import trajectory_metrics
from gush3r.gaussians import Gaussians
from gush3r.render import rasterize
from gush3r.stream.reconstruction import pose_track
from gush3r.stream.tracking import hungarian

__all__ = [
    "NVSConfig",
    "StageTimer",
    "align_cameras",
    "input_frames",
    "nvs",
    "speed",
    "video_depth",
    "windows",
]

REGIONS = ("full", "scene", "human")
METRICS = ("psnr", "ssim", "lpips")


@dataclass(frozen=True)
class NVSConfig:
    """Settings of the novel-view protocol (see the module docstring).

    Attributes:
        views: input frames per window (the paper: 4, 8 or 16).
        span: frames per window.
        max_windows: windows per sequence (None: all).
        body: ``"prior"`` or ``"gt"``: whose body parameters pose the people.
        lpips_net: ``"alex"`` or ``"vgg"``.
    """

    views: int = 4
    span: int = 32
    max_windows: int | None = 1
    body: str = "prior"
    lpips_net: str = "alex"

    def __post_init__(self) -> None:
        if self.views < 2:
            raise ValueError(f"views must be >= 2, got {self.views}")
        if self.span < self.views + 1:
            raise ValueError(f"span ({self.span}) must exceed views ({self.views}): a window "
                             f"needs a target frame")
        if self.max_windows is not None and self.max_windows < 1:
            raise ValueError(f"max_windows must be >= 1 or None, got {self.max_windows}")
        if self.body not in ("prior", "gt"):
            raise ValueError(f"body must be 'prior' or 'gt', got {self.body!r}")


def windows(num_frames: int, span: int, max_windows: int | None = None
            ) -> list[tuple[int, int]]:
    """``(start, length)`` of the evaluation windows of a ``num_frames`` sequence."""
    if num_frames <= span:
        return [(0, num_frames)]
    out = [(s, span) for s in range(0, num_frames - span + 1, span)]
    return out if max_windows is None else out[:max_windows]


def input_frames(start: int, length: int, views: int) -> list[int]:
    """The ``views`` evenly spaced input frames of a window, both ends included."""
    if not 2 <= views <= length:
        raise ValueError(f"a window of {length} frames cannot hold {views} input views")
    idx = [start + math.floor(k * (length - 1) / (views - 1) + 0.5) for k in range(views)]
    if len(set(idx)) != views:
        raise ValueError(f"input frames {idx} repeat")
    return idx


def align_cameras(pred_c2w: Tensor, gt_c2w: Tensor, min_spread: float = 0.05
                  ) -> tuple[float, Tensor, Tensor]:
    """The similarity ``x -> s R x + t`` that best maps predicted cameras onto ground truth.

    ``R`` is the rotation nearest to ``sum_i R_gt,i R_pred,i^T`` (so orientations agree, even
    for a camera moving on a line); given ``R``, ``s`` and ``t`` minimise
    ``sum_i |s R c_pred,i + t - c_gt,i|^2`` over the camera centres. When the ground-truth
    centres spread less than ``min_spread`` metres (RMS about their mean: a tripod, a camera
    that barely moves) their jitter cannot fix a scale and ``s = 1`` (the priors are metric).

    Args:
        pred_c2w, gt_c2w: ``(N, 4, 4)``.

    Returns:
        ``s`` (float), ``R (3, 3)`` and ``t (3,)`` float64.
    """
    if pred_c2w.shape != gt_c2w.shape or pred_c2w.ndim != 3 or pred_c2w.shape[1:] != (4, 4):
        raise ValueError(f"align_cameras: pred {tuple(pred_c2w.shape)} and gt "
                         f"{tuple(gt_c2w.shape)} must both be (N, 4, 4)")
    P, G = pred_c2w.double().cpu(), gt_c2w.double().cpu()
    M = (G[:, :3, :3] @ P[:, :3, :3].transpose(1, 2)).sum(0)
    U, _, Vh = torch.linalg.svd(M)
    d = torch.sign(torch.linalg.det(U @ Vh))
    R = U @ torch.diag(torch.tensor([1.0, 1.0, float(d)], dtype=torch.float64)) @ Vh
    cp, cg = P[:, :3, 3] @ R.T, G[:, :3, 3]
    cp0, cg0 = cp - cp.mean(0), cg - cg.mean(0)
    spread = float((cp0**2).sum())
    gt_rms = float((cg0**2).sum(-1).mean().sqrt())
    s = float((cp0 * cg0).sum()) / spread if gt_rms >= min_spread and spread > 0 else 1.0
    if not s > 0:
        s = 1.0
    t = cg.mean(0) - s * cp.mean(0)
    return s, R, t


# ------------------------------------------------------------------------------- NVS


def _identify(posed: dict[int, Gaussians], camera: Camera, mask: Tensor) -> dict[int, Counter]:
    """Per key: votes ``{person slot: count}`` of its Gaussians' means projected into
    ``mask`` (0 = background, ``k`` = the person in slot ``k - 1``)."""
    H, W = mask.shape
    out: dict[int, Counter] = {}
    for key, g in posed.items():
        uv, z = camera.project(g.means.double().to(camera.device))
        ok = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
        u = uv[ok].floor().long().cpu()
        vals = mask[u[:, 1], u[:, 0]]
        vals = vals[vals > 0]
        out[key] = Counter(vals.tolist())
    return out


def _assign(votes: dict[int, Counter]) -> dict[int, int]:
    """Keys -> person slots (1-based), maximising the total vote (Hungarian)."""
    keys = sorted(votes)
    slots = sorted({s for c in votes.values() for s in c})
    if not keys or not slots:
        return {}
    cost = np.array([[-float(votes[k].get(s, 0)) for s in slots] for k in keys])
    return {keys[r]: slots[c] for r, c in hungarian(cost) if cost[r, c] < 0}


def _scores(lp: LPIPS, pred: Tensor, target: Tensor, instance: Tensor) -> dict[str, dict]:
    """Full / scene / human PSNR, SSIM, LPIPS of one rendered frame (NaN where a region is
    empty)."""
    out = {"full": {"psnr": psnr(pred, target).item(), "ssim": ssim(pred, target).item(),
                    "lpips": lp(pred, target).item()}}
    for region, m in (("scene", instance == 0), ("human", instance > 0)):
        if not m.any():
            out[region] = {k: math.nan for k in METRICS}
            continue
        out[region] = {"psnr": psnr(pred, target, m).item(), "ssim": ssim(pred, target, m).item(),
                       "lpips": masked_lpips(lp, pred, target, m).item()}
    return out


def _mean_scores(rows: list[dict]) -> dict:
    """Means over frames per region and metric, ignoring NaN; ``frames`` counts per region."""
    out: dict = {}
    for region in REGIONS:
        vals = {k: [r[region][k] for r in rows if not math.isnan(r[region][k])] for k in METRICS}
        out[region] = {k: (statistics.fmean(v) if v else math.nan) for k, v in vals.items()}
        out[region]["frames"] = len(vals["psnr"])
    return out


def _prior_pass(model: EvalModel, seq, frames: list[int], body_model) -> dict:
    """The prior alone over ``frames`` in order: its cameras and, per frame, each detection's
    camera-frame body parameters and world vertices."""
    prior = model.prior(seq)
    state = prior.init_state()
    c2w, people = [], []
    for i in frames:
        inp, _ = model.prior_input(prior, seq, i)
        with torch.no_grad():
            pf, state = prior.step(inp, state)
        c2w.append(pf.c2w[0].double().cpu())
        h = pf.humans
        body = h.body
        if len(h) and body is None:
            body = prior.body_params(h.rotations, h.shape, h.expression, h.transl,
                                     body_model=body_model)
        if len(h) and h.vertices is None:
            raise ValueError("nvs with body='prior' needs the prior's posed vertices: give the "
                             "foundation model a body model")
        people.append([(k, body.select(k), h.vertices[k]) for k in range(len(h))]
                      if len(h) else [])
    return {"c2w": torch.stack(c2w), "people": people}


def _gt_people(seq, frame, rec_body_model) -> dict[int, tuple]:
    """Slot (1-based) -> (params, model_to_world) of the ground-truth people in ``frame``."""
    if seq.meta.body_model != getattr(rec_body_model, "name", None):
        raise ValueError(f"{seq.path}: ground-truth bodies are {seq.meta.body_model!r}, the "
                         f"reconstruction's body model is "
                         f"{getattr(rec_body_model, 'name', None)!r}: use body='prior'")
    ids = list(seq.meta.person_ids)
    return {ids.index(b.person_id) + 1: (b.params, b.model_to_world) for b in frame.bodies}


def nvs_window(model: EvalModel, seq, start: int, length: int, cfg: NVSConfig, lp: LPIPS
               ) -> dict:
    """The NVS protocol on one window; returns its settings, per-frame scores and means."""
    inputs = input_frames(start, length, cfg.views)
    targets = [f for f in range(start, start + length) if f not in inputs]
    prior = model.prior(seq)
    rec = model.reconstructor(prior)
    bm = model.body_model
    frames = {i: seq.frame(i) for i in inputs}
    pred_c2w, posed_inputs = [], {}
    t0 = time.perf_counter()
    for i in inputs:
        inp, _ = model.prior_input(prior, seq, i, frames[i].rgb)
        r = rec.step(inp)
        pred_c2w.append(r.camera.c2w.double().cpu())
        posed_inputs[i] = r.humans
    stream_s = time.perf_counter() - t0
    gt_in = torch.stack([frames[i].c2w.double() for i in inputs])
    s, R, t = align_cameras(torch.stack(pred_c2w), gt_in)
    T = sim3_to_matrix(torch.tensor(s, dtype=torch.float64), R, t)
    scene = rec.scene_gaussians().transform(T)
    canon = rec.reconstruction.canonical
    # tracks -> ground-truth people, by mask votes over the input frames
    votes: dict[int, Counter] = {}
    for i in inputs:
        moved = {k: g.transform(T) for k, g in posed_inputs[i].items()}
        for k, c in _identify(moved, frames[i].camera, frames[i].instance_mask).items():
            votes.setdefault(k, Counter()).update(c)
    track_of_slot = {slot: k for k, slot in _assign(votes).items()}
    if cfg.body == "prior" and track_of_slot:
        full = _prior_pass(model, seq, list(range(start, start + length)), bm)
        gt_all = seq.poses()[start:start + length].double()
        sf, Rf, tf = align_cameras(full["c2w"], gt_all)
        Tf = sim3_to_matrix(torch.tensor(sf, dtype=torch.float64), Rf, tf)
    rows = {"input": [], "target": []}
    for f in inputs + targets:
        fr = frames.get(f) or seq.frame(f)
        cam = Camera(fr.K.float(), fr.c2w.float(), seq.meta.width, seq.meta.height)
        people: list[Gaussians] = []
        if track_of_slot and cfg.body == "gt":
            for slot, (params, m2w) in _gt_people(seq, fr, bm).items():
                if slot in track_of_slot:
                    people.append(pose_track(bm, canon(track_of_slot[slot]), params,
                                             m2w.double()))
        elif track_of_slot:
            dets = full["people"][f - start]
            c2w_f = full["c2w"][f - start]
            verts = {k: Gaussians.from_points(v.detach().float().cpu(),
                                              torch.zeros_like(v.detach().float().cpu()),
                                              scale=0.01).transform(Tf)
                     for k, _, v in dets}
            slot_of_det = _assign(_identify(verts, fr.camera, fr.instance_mask))
            for k, body, _ in dets:
                slot = slot_of_det.get(k)
                if slot in track_of_slot:
                    g = pose_track(bm, canon(track_of_slot[slot]), body, c2w_f)
                    people.append(g.transform(Tf))
        g_all = Gaussians.cat([scene] + [p.to(scene.means.device, scene.dtype) for p in people])
        with torch.no_grad():
            out = rasterize(g_all.to(cam.device), cam, background=torch.zeros(3),
                            sh_degree=rec.sh_degree)
        row = _scores(lp, out.rgb.clamp(0, 1).float().cpu(), fr.rgb.float(), fr.instance_mask)
        row["frame"] = f
        rows["input" if f in inputs else "target"].append(row)
    return {"sequence": str(seq.path), "window": [start, length], "inputs": inputs,
            "scale": s, "tracks": len(rec.reconstruction.tracks),
            "matched_people": len(track_of_slot),
            "stream_fps": len(inputs) / stream_s if stream_s > 0 else math.inf,
            "input": _mean_scores(rows["input"]), "target": _mean_scores(rows["target"]),
            "frames": rows}


def nvs(model: EvalModel, sequences: Iterable, cfg: NVSConfig | None = None,
        lpips: LPIPS | None = None, progress: Callable[[str], None] | None = None) -> dict:
    """The novel-view protocol over sequences (see the module docstring).

    Returns:
        ``{"protocol", "model", "settings", "input": {region: {psnr, ssim, lpips, frames}},
        "target": {...}, "stream_fps", "windows": [per-window dicts]}``.
    """
    cfg = cfg or NVSConfig()
    lp = lpips or LPIPS(cfg.lpips_net)
    wins, rows = [], {"input": [], "target": []}
    for seq in sequences:
        for start, length in windows(len(seq), cfg.span, cfg.max_windows):
            if length < cfg.views + 1:
                if progress:
                    progress(f"skip {seq.path}: {length} frames < views + 1")
                continue
            w = nvs_window(model, seq, start, length, cfg, lp)
            for kind in rows:
                rows[kind] += w["frames"][kind]
            wins.append(w)
            if progress:
                progress(f"{seq.path} [{start}, {start + length}): target PSNR "
                         f"{w['target']['full']['psnr']:.2f}")
    if not wins:
        raise ValueError("nvs: no sequence had a window long enough to evaluate")
    fps = [w["stream_fps"] for w in wins]
    return {"protocol": "nvs", "model": model.name, "settings": asdict(cfg),
            "input": _mean_scores(rows["input"]), "target": _mean_scores(rows["target"]),
            "stream_fps": statistics.fmean(fps), "windows": wins}


# ------------------------------------------------------------------------------ depth


def _gt_people_in_camera(frame, body_model, crop) -> dict | None:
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


def video_depth(model: EvalModel, sequences: Iterable, *, align: str = "scale",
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
    :func:`~gush3r.eval.depth.confidence_auroc`, and what world-confidence thresholds keep,
    :func:`~gush3r.eval.depth.confidence_sweep`, the ``scene`` reconstructor's filter).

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
        prior = model.prior(seq)
        rec = model.reconstructor(prior) if render else None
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
            cams.append(trajectory_metrics(torch.stack(pc), torch.stack(gc)))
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


def _people_errors(pf, gt: dict, bm, crop, det: dict, errs: dict) -> None:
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


# ------------------------------------------------------------------------------ speed


class StageTimer:
    """Wall time per named stage, by wrapping methods of live objects (restored on exit)."""

    def __init__(self, cuda: bool = False) -> None:
        self.times: dict[str, float] = {}
        self.cuda_peak: dict[str, int] = {}
        self.cuda = cuda
        self._undo: list[tuple[object, str, object]] = []

    def wrap(self, obj, attr: str, stage: str) -> None:
        fn = getattr(obj, attr)

        def timed(*a, **k):
            if self.cuda:
                torch.cuda.synchronize()
                torch.cuda.reset_peak_memory_stats()
            t0 = time.perf_counter()
            out = fn(*a, **k)
            if self.cuda:
                torch.cuda.synchronize()
                peak = torch.cuda.max_memory_allocated()
                self.cuda_peak[stage] = max(self.cuda_peak.get(stage, 0), peak)
            self.times[stage] = self.times.get(stage, 0.0) + time.perf_counter() - t0
            return out

        self._undo.append((obj, attr, obj.__dict__.get(attr, None)))
        setattr(obj, attr, timed)

    def wrap_stream(self, rec) -> None:
        """Time a :class:`~gush3r.stream.StreamingReconstructor`'s stages: ``prior``,
        ``scene decoder``, ``filter+merge``, ``humans`` (tracking, the HGT, posing)."""
        self.wrap(rec.prior, "step", "prior")
        self.wrap(rec.scene_decoder, "forward", "scene decoder")
        self.wrap(rec, "_scene_keep", "filter+merge")
        self.wrap(rec.reconstruction.scene_map, "merge", "filter+merge")
        self.wrap(rec, "track", "humans")
        self.wrap(rec.human_decoder, "forward", "humans")
        self.wrap(rec, "pose", "humans")

    def restore(self) -> None:
        for obj, attr, old in reversed(self._undo):
            if old is None:
                delattr(obj, attr)
            else:
                setattr(obj, attr, old)
        self._undo.clear()

    @contextmanager
    def frame(self):
        """Time one frame: clears the per-stage times first; adds ``total``."""
        self.times.clear()
        t0 = time.perf_counter()
        yield self.times
        self.times["total"] = time.perf_counter() - t0


SPEED_STAGES = ("prior", "scene decoder", "filter+merge", "humans", "render", "total")


def speed(model: EvalModel, seq, frames: int | None = None) -> dict:
    """Per-stage seconds per frame (median over frames after the first), frames/s and peak
    memory of the streaming reconstructor on ``seq``."""
    n = len(seq) if frames is None else min(frames, len(seq))
    if n < 2:
        raise ValueError(f"speed: need at least 2 frames, got {n}")
    prior = model.prior(seq)
    rec = model.reconstructor(prior)
    cuda = next(model.scene_decoder.parameters()).is_cuda
    st = StageTimer(cuda)
    st.wrap_stream(rec)
    per_frame = []
    inputs = [model.prior_input(prior, seq, i) for i in range(n)]
    try:
        for i in range(n):
            with st.frame() as times:
                r = rec.step(inputs[i][0])
                t0 = time.perf_counter()
                with torch.no_grad():
                    rec.render(r.camera, i)
                times["render"] = time.perf_counter() - t0
            per_frame.append(dict(st.times))
    finally:
        st.restore()
    med = {k: statistics.median(f.get(k, 0.0) for f in per_frame[1:]) for k in SPEED_STAGES}
    return {"protocol": "speed", "model": model.name, "frames": n,
            "size": [seq.meta.width, seq.meta.height], "seconds_per_frame": med,
            "fps": 1.0 / med["total"] if med["total"] > 0 else math.inf,
            "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
            "cuda_peak_mb": {k: v / 2**20 for k, v in st.cuda_peak.items()},
            "threads": torch.get_num_threads()}

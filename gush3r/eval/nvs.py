"""The novel-view-synthesis protocol (GUSH3R sec. 4.2-4.3, Tables 2, 3, 6), a function
returning a plain dict of numbers.

A sequence is cut into windows of ``span`` consecutive frames (:func:`windows`: window ``w``
starts at ``w * span``; at most ``max_windows`` per sequence; a shorter sequence is one window
of all its frames). In a window of ``L`` frames starting at ``s``, the ``N`` input frames are
evenly spaced and include both ends: ``s + floor(k (L - 1) / (N - 1) + 0.5)`` (rounded half
up) for ``k = 0 .. N - 1`` (:func:`input_frames`); every other frame of the window is a
target. The input frames stream, in order, through a fresh reconstructor. Then
(:func:`nvs_window`):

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
   means), pooled over all windows of all sequences (:func:`nvs`).
"""

from __future__ import annotations

import math
import statistics
import time
from collections import Counter
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass

import numpy as np
import torch
from torch import Tensor

from gush3r.body.base import BodyModel
from gush3r.body.skinning import pose_gaussians
from gush3r.camera import Camera
from gush3r.eval.metrics import LPIPS, masked_lpips, psnr, ssim
from gush3r.gaussians import Gaussians
from gush3r.render import rasterize
from gush3r.sim3 import sim3_to_matrix, umeyama_sim3
from gush3r.stream.model import Gush3rModel
from gush3r.stream.reconstructor import StreamingReconstructor
from gush3r.stream.tracking import hungarian

__all__ = [
    "NVSConfig",
    "align_cameras",
    "input_frames",
    "nvs",
    "nvs_window",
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
        body_source: ``"prior"`` or ``"gt"``: whose body parameters pose the people (the
            command line's ``--body``).
        lpips_net: ``"alex"`` or ``"vgg"``.
        refine: time budgets (seconds) of a test-time refinement
            (:mod:`gush3r.stream.refine`) on the input frames only, after the stream and
            before the cameras are aligned; each budget is scored too (one run of the
            longest budget, its states at the shorter ones: the schedule does not depend on
            the budget). Empty: none.
        refine_cameras: the refinement also corrects the input cameras and people's
            translations (the aligned cameras are then the refined ones).
        refine_options: other :class:`~gush3r.stream.refine.RefineConfig` fields.
    """

    views: int = 4
    span: int = 32
    max_windows: int | None = 1
    body_source: str = "prior"
    lpips_net: str = "alex"
    refine: tuple[float, ...] = ()
    refine_cameras: bool = False
    refine_options: dict | None = None

    def __post_init__(self) -> None:
        if self.views < 2:
            raise ValueError(f"views must be >= 2, got {self.views}")
        if self.span < self.views + 1:
            raise ValueError(f"span ({self.span}) must exceed views ({self.views}): a window "
                             f"needs a target frame")
        if self.max_windows is not None and self.max_windows < 1:
            raise ValueError(f"max_windows must be >= 1 or None, got {self.max_windows}")
        if self.body_source not in ("prior", "gt"):
            raise ValueError(f"body_source must be 'prior' or 'gt', got {self.body_source!r}")
        if any(not b > 0 for b in self.refine):
            raise ValueError(f"refine budgets must be > 0 seconds, got {self.refine}")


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
    # R: the rigid Umeyama fit of the cameras' axes (the tips +-x, +-y, +-z about every centre,
    # so their mean is 0): their cross-covariance is proportional to sum_i R_gt,i R_pred,i^T
    _, R, _ = umeyama_sim3(_axis_tips(P), _axis_tips(G), with_scale=False)
    cp, cg = P[:, :3, 3] @ R.T, G[:, :3, 3]
    cp0, cg0 = cp - cp.mean(0), cg - cg.mean(0)
    spread = float((cp0**2).sum())
    gt_rms = float((cg0**2).sum(-1).mean().sqrt())
    s = float((cp0 * cg0).sum()) / spread if gt_rms >= min_spread and spread > 0 else 1.0
    if not s > 0:
        s = 1.0
    t = cg.mean(0) - s * cp.mean(0)
    return s, R, t


def _axis_tips(c2w: Tensor) -> Tensor:
    """``(6 N, 3)``: the camera axes ``+R e_k`` then ``-R e_k`` (``k = x, y, z``) of ``(N, 4, 4)``
    poses, about the origin."""
    axes = c2w[:, :3, :3].transpose(1, 2).reshape(-1, 3)  # rows: the columns of each R
    return torch.cat([axes, -axes])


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


def _prior_pass(model: Gush3rModel, seq, frames: list[int], body_model: BodyModel) -> dict:
    """The prior alone over ``frames`` in order: its cameras and, per frame, each detection's
    camera-frame body parameters and world vertices."""
    prior = model.prior_for(seq)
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


def _gt_people(seq, frame, rec_body_model: BodyModel) -> dict[int, tuple]:
    """Slot (1-based) -> (params, model_to_world) of the ground-truth people in ``frame``."""
    if seq.meta.body_model != getattr(rec_body_model, "name", None):
        raise ValueError(f"{seq.path}: ground-truth bodies are {seq.meta.body_model!r}, the "
                         f"reconstruction's body model is "
                         f"{getattr(rec_body_model, 'name', None)!r}: use body='prior'")
    ids = list(seq.meta.person_ids)
    return {ids.index(b.person_id) + 1: (b.params, b.model_to_world) for b in frame.bodies}


def _network_rgb(inp, crop, rgb: Tensor) -> Tensor:
    """The ``(H, W, 3)`` image the network saw (the prepared frame's, or the oracle's crop
    of the dataset frame)."""
    if hasattr(inp, "rgb01"):
        return inp.rgb01()[0].permute(1, 2, 0).float().cpu()
    return torch.stack([crop.apply(rgb[..., c].float()) for c in range(3)], -1)


def nvs_window(model: Gush3rModel, seq, start: int, length: int, cfg: NVSConfig, lp: LPIPS
               ) -> dict:
    """The NVS protocol on one window; returns its settings, per-frame scores and means
    (and, with ``cfg.refine``, a ``refined`` list: per budget, the same scores after the
    refinement and what it did)."""
    inputs = input_frames(start, length, cfg.views)
    targets = [f for f in range(start, start + length) if f not in inputs]
    prior = model.prior_for(seq)
    rec = StreamingReconstructor.from_model(model, prior)
    bm = model.body_model
    frames = {i: seq.frame(i) for i in inputs}
    pred_c2w, posed_inputs, images = [], {}, {}
    t0 = time.perf_counter()
    for i in inputs:
        inp, crop = model.prior_input(prior, seq, i, frames[i].rgb)
        r = rec.step(inp)
        pred_c2w.append(r.camera.c2w.double().cpu())
        posed_inputs[i] = r.humans
        if cfg.refine:
            images[r.index] = _network_rgb(inp, crop, frames[i].rgb)
    stream_s = time.perf_counter() - t0
    recon = rec.reconstruction
    gt_in = torch.stack([frames[i].c2w.double() for i in inputs])
    s, R, t = align_cameras(torch.stack(pred_c2w), gt_in)
    T = sim3_to_matrix(torch.tensor(s, dtype=torch.float64), R, t)
    # tracks -> ground-truth people, by mask votes over the input frames
    votes: dict[int, Counter] = {}
    for i in inputs:
        moved = {k: g.transform(T) for k, g in posed_inputs[i].items()}
        for k, c in _identify(moved, frames[i].camera, frames[i].instance_mask).items():
            votes.setdefault(k, Counter()).update(c)
    track_of_slot = {slot: k for k, slot in _assign(votes).items()}
    full = None
    if cfg.body_source == "prior" and track_of_slot:
        full = _prior_pass(model, seq, list(range(start, start + length)), bm)
        gt_all = seq.poses()[start:start + length].double()
        sf, Rf, tf = align_cameras(full["c2w"], gt_all)
        full["T"] = sim3_to_matrix(torch.tensor(sf, dtype=torch.float64), Rf, tf)
    ctx = {"seq": seq, "start": start, "inputs": inputs, "targets": targets, "frames": frames,
           "bm": bm, "track_of_slot": track_of_slot, "full": full, "lp": lp,
           "sh_degree": rec.sh_degree, "cfg": cfg}
    scored = _score_window(ctx, T, recon.scene_gaussians(), recon.canonical, recon.offsets)
    out = {"sequence": str(seq.path), "window": [start, length], "inputs": inputs,
           "scale": s, "tracks": len(recon.tracks),
           "scene_gaussians": scored["scene_gaussians"],
           "matched_people": len(track_of_slot),
           "stream_fps": len(inputs) / stream_s if stream_s > 0 else math.inf,
           "input": scored["input"], "target": scored["target"], "frames": scored["frames"]}
    if cfg.refine:
        out["refined"] = _refined_rows(ctx, recon, images, gt_in)
    return out


def _refined_rows(ctx: dict, recon, images: dict[int, Tensor], gt_in: Tensor) -> list[dict]:
    """Refine the window's reconstruction on its input frames (the longest budget, its
    states at the shorter ones) and score each budget's state as the unrefined one is."""
    from gush3r.stream.refine import RefineConfig, TensorFrames, run_refinement

    cfg = ctx["cfg"]
    budgets = sorted(set(float(b) for b in cfg.refine))
    states: dict[float, object] = {}
    rcfg = RefineConfig(**{"seconds": budgets[-1], "cameras": cfg.refine_cameras,
                           **(cfg.refine_options or {})})
    report, final = run_refinement(recon, TensorFrames(images), rcfg, progress=False,
                                   checkpoints=budgets[:-1],
                                   on_checkpoint=lambda sec, st: states.__setitem__(sec, st))
    states[budgets[-1]] = final
    summary = report.to_json(curve_rows=0)
    rows = []
    for b in budgets:
        st = states.get(b, final)  # a run that stopped early (plateau) ends all budgets
        c2w = torch.stack([(st.frames[k].camera if k in st.frames else recon.camera(k))
                           .c2w.double() for k in range(len(recon))])
        s, R, t = align_cameras(c2w, gt_in)
        T = sim3_to_matrix(torch.tensor(s, dtype=torch.float64), R, t)

        def canon(k, st=st):
            return st.tracks[k][0] if k in st.tracks else recon.canonical(k)

        def offsets(k, st=st):
            return st.tracks[k][1] if k in st.tracks else recon.offsets(k)

        scored = _score_window(ctx, T, st.scene, canon, offsets)
        rows.append({"seconds": b, "scale": s, "scene_gaussians": scored["scene_gaussians"],
                     "steps": sum(1 for c in report.curve if c[1] <= b),
                     "input": scored["input"], "target": scored["target"],
                     "frames": scored["frames"],
                     "refine": summary | {"budget_reached": b <= report.seconds + 1e-6}})
    return rows


def _score_window(ctx: dict, T: Tensor, scene: Gaussians, canon, offsets) -> dict:
    """Render every frame of the window with its ground-truth camera (the reconstruction
    moved by the similarity ``T``) and score it."""
    seq, start, bm, full = ctx["seq"], ctx["start"], ctx["bm"], ctx["full"]
    inputs, targets, frames = ctx["inputs"], ctx["targets"], ctx["frames"]
    track_of_slot = ctx["track_of_slot"]
    scene = scene.transform(T)
    rows = {"input": [], "target": []}
    for f in inputs + targets:
        fr = frames.get(f) or seq.frame(f)
        cam = Camera(fr.K.float(), fr.c2w.float(), seq.meta.width, seq.meta.height)
        people: list[Gaussians] = []
        if track_of_slot and ctx["cfg"].body_source == "gt":
            for slot, (params, m2w) in _gt_people(seq, fr, bm).items():
                if slot in track_of_slot:
                    k = track_of_slot[slot]
                    people.append(pose_gaussians(bm, canon(k), params, m2w.double(),
                                                 offsets=offsets(k)))
        elif track_of_slot:
            dets = full["people"][f - start]
            c2w_f = full["c2w"][f - start]
            verts = {k: Gaussians.from_points(v.detach().float().cpu(),
                                              torch.zeros_like(v.detach().float().cpu()),
                                              scale=0.01).transform(full["T"])
                     for k, _, v in dets}
            slot_of_det = _assign(_identify(verts, fr.camera, fr.instance_mask))
            for k, body, _ in dets:
                slot = slot_of_det.get(k)
                if slot in track_of_slot:
                    tk = track_of_slot[slot]
                    g = pose_gaussians(bm, canon(tk), body, c2w_f, offsets=offsets(tk))
                    people.append(g.transform(full["T"]))
        g_all = Gaussians.cat([scene] + [p.to(scene.means.device, scene.dtype) for p in people])
        with torch.no_grad():
            out = rasterize(g_all.to(cam.device), cam, background=torch.zeros(3),
                            sh_degree=ctx["sh_degree"])
        row = _scores(ctx["lp"], out.rgb.clamp(0, 1).float().cpu(), fr.rgb.float(),
                      fr.instance_mask)
        row["frame"] = f
        rows["input" if f in inputs else "target"].append(row)
    return {"scene_gaussians": scene.num, "input": _mean_scores(rows["input"]),
            "target": _mean_scores(rows["target"]), "frames": rows}


def nvs(model: Gush3rModel, sequences: Iterable, cfg: NVSConfig | None = None,
        lpips: LPIPS | None = None, progress: Callable[[str], None] | None = None) -> dict:
    """The novel-view protocol over sequences (see the module docstring).

    Returns:
        ``{"protocol", "model", "settings", "input": {region: {psnr, ssim, lpips, frames}},
        "target": {...}, "stream_fps", "windows": [per-window dicts]}``.
    """
    cfg = cfg or NVSConfig()
    lp = lpips or LPIPS(cfg.lpips_net)
    wins, rows = [], {"input": [], "target": []}
    refined_rows: dict[float, dict] = {}
    for seq in sequences:
        for start, length in windows(len(seq), cfg.span, cfg.max_windows):
            if length < cfg.views + 1:
                if progress:
                    progress(f"skip {seq.path}: {length} frames < views + 1")
                continue
            w = nvs_window(model, seq, start, length, cfg, lp)
            for kind in rows:
                rows[kind] += w["frames"][kind]
            for rw in w.get("refined", []):
                acc = refined_rows.setdefault(rw["seconds"], {"input": [], "target": [],
                                                              "steps": []})
                for kind in ("input", "target"):
                    acc[kind] += rw["frames"][kind]
                acc["steps"].append(rw["steps"])
            wins.append(w)
            if progress:
                progress(f"{seq.path} [{start}, {start + length}): target PSNR "
                         f"{w['target']['full']['psnr']:.2f}")
    if not wins:
        raise ValueError("nvs: no sequence had a window long enough to evaluate")
    fps = [w["stream_fps"] for w in wins]
    out = {"protocol": "nvs", "model": model.name, "settings": asdict(cfg),
           "input": _mean_scores(rows["input"]), "target": _mean_scores(rows["target"]),
           "stream_fps": statistics.fmean(fps), "windows": wins}
    if refined_rows:
        out["refined"] = [{"seconds": sec, "input": _mean_scores(acc["input"]),
                           "target": _mean_scores(acc["target"]),
                           "mean_steps": statistics.fmean(acc["steps"])}
                          for sec, acc in sorted(refined_rows.items())]
    return out

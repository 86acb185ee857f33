"""The real-footage protocol (``gush3r eval real``): the paper's NeuMan evaluation (held-out
frames of a monocular video, reference cameras from COLMAP) on clips anyone can get
(:mod:`gush3r.eval.clips`), a function returning a plain dict of numbers per clip.

For each clip (its manifest frames, at most :attr:`RealConfig.max_frames`):

1. **The stream** runs over every frame (the model's default size) and gives our cameras,
   the prior's depth and human mask per frame, the people's tracks and the time of each stage
   (:func:`gush3r.eval.speed.wrap_stream_stages`; medians over frames after the first).
2. **The reference** (:mod:`gush3r.eval.colmap`, cached) registers the frames. A clip whose
   reference registers fewer than :attr:`RealConfig.min_registered` of its frames, or whose
   focal length gives a field of view outside :attr:`RealConfig.fov_range`, is reported
   as such and left out of the camera, depth and novel-view rows (a reference that fails
   is not a reference: its few frames, often from a relaxed start, would be scored against
   cameras nobody can vouch for); its people, speed and own-motion rows stand.
3. **Cameras** (:func:`gush3r.eval.real_metrics.camera_metrics`): rotation relative to the
   first frame, total rotation, ATE after sim(3) as a fraction of the path.
4. **Depth** (:func:`~gush3r.eval.real_metrics.depth_metrics`): the prior's depth at the
   reference's points seen in each frame, off the people (the prior's human mask, dilated by
   :attr:`RealConfig.static_dilate`), after one median scale per clip and after the camera
   fit's scale.
5. **Novel views**, for each ``k`` in :attr:`RealConfig.every`: a fresh stream over every
   ``k``-th frame; our world is mapped to the reference's by
   :func:`~gush3r.eval.real_metrics.fit_reference_sim3` on the input frames (the rotation of
   their cameras, the scale of the prior's depth at the reference points of those frames, the
   translation of their centres: our cameras' own translation is too small to fix a scale
   when they barely move), and every other registered frame is rendered with the reference's
   camera, at the network's size and crop, on black. The people at a held-out frame are those
   of the latest input frame before it (the reconstruction has no body for a frame it never
   saw); the *static* region leaves out the union of the prior's human mask at that frame
   (from step 1) and the rendered people's silhouette, dilated. PSNR, SSIM, LPIPS on the full
   frame and the static region, for the held-out and the input frames. With
   :attr:`RealConfig.refine` the ``k``-stream's reconstruction is then refined on its input
   frames for that many seconds and scored again (a further row).
6. **People** (:func:`~gush3r.eval.real_metrics.people_metrics`): the tracks against the
   manifest's count, and each track's lifetime.
"""

from __future__ import annotations

import math
import statistics
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from gush3r.camera import Camera
from gush3r.eval.clips import Clip
from gush3r.eval.colmap import ColmapConfig, ColmapReference, cached_reference
from gush3r.eval.metrics import LPIPS, masked_lpips, psnr, ssim
from gush3r.eval.real_figure import figure_frame
from gush3r.eval.real_metrics import (
    camera_metrics,
    camera_motion,
    depth_metrics,
    fit_reference_sim3,
    people_metrics,
)
from gush3r.eval.speed import SPEED_STAGES, wrap_stream_stages
from gush3r.gaussians import Gaussians
from gush3r.image_metrics import dilate_mask
from gush3r.profiling import StageTimer
from gush3r.render import rasterize
from gush3r.sim3 import sim3_to_matrix
from gush3r.stream.model import Gush3rModel
from gush3r.stream.reconstructor import StreamingReconstructor

__all__ = ["ClipFrames", "RealConfig", "evaluate_clip", "load_clip_frames", "real"]

REGIONS = ("full", "static")
DEPTH_FLOOR = 0.01
"""A reference point nearer its camera than this fraction of the frame's median point depth
is a failed triangulation, not a depth (COLMAP leaves a few at 1e-10 of the median, each of
which alone would put AbsRel in the thousands): the depth rows leave it out."""
METRICS = ("psnr", "ssim", "lpips")


@dataclass(frozen=True)
class RealConfig:
    """Settings of the real-footage protocol (see the module docstring).

    Attributes:
        every: the novel-view rows: reconstruct from every ``k``-th frame (empty: none).
        max_frames: at most this many of a clip's manifest frames (None: all of them).
        colmap: the reference's settings.
        cache: where references are cached (None: not cached).
        min_registered: the fraction of frames the reference must register for the clip's
            camera, depth and novel-view rows.
        fov_range: the reference's field of view (degrees, across the long side) must lie in
            this range for those rows too: outside it COLMAP's focal length has drifted (a
            camera with too little parallax), and its cameras cannot be trusted either.
        static_dilate: pixels (network image) the people's masks grow by for the static
            region and the depth points.
        refine: seconds of test-time refinement of each novel-view reconstruction (0: none).
        lpips_net: ``"alex"`` or ``"vgg"``.
        figures: write one picture per clip into this folder (None: none).
    """

    every: tuple[int, ...] = (2, 4)
    max_frames: int | None = None
    colmap: ColmapConfig = field(default_factory=ColmapConfig)
    cache: str | None = None
    min_registered: float = 0.9
    fov_range: tuple[float, float] = (20.0, 140.0)
    static_dilate: int = 4
    refine: float = 0.0
    lpips_net: str = "alex"
    figures: str | None = None

    def __post_init__(self) -> None:
        if any(not isinstance(k, int) or k < 2 for k in self.every):
            raise ValueError(f"every must hold ints >= 2, got {self.every}")
        if self.max_frames is not None and self.max_frames < 3:
            raise ValueError(f"max_frames must be >= 3, got {self.max_frames}")
        if not 0 < self.min_registered <= 1:
            raise ValueError(f"min_registered must be in (0, 1], got {self.min_registered}")
        lo, hi = self.fov_range
        if not 0 <= lo < hi <= 180:
            raise ValueError(f"fov_range must be 0 <= low < high <= 180 degrees, got "
                             f"{self.fov_range}")
        if self.refine < 0:
            raise ValueError(f"refine must be >= 0 seconds, got {self.refine}")


@dataclass
class ClipFrames:
    """A clip's frames, decoded once.

    Attributes:
        indices: the source frame of each clip frame.
        prepared: what the prior takes, per frame.
        images: ``(H, W, 3)`` the network images in [0, 1] (the targets).
        reference: ``(h, w, 3)`` uint8 frames for COLMAP (the source resized, long side
            ``ColmapConfig.size``).
        source_size: ``(height, width)`` of the source.
        fps: the source's frame rate.
    """

    indices: list[int]
    prepared: list
    images: list[Tensor]
    reference: list[np.ndarray]
    source_size: tuple[int, int]
    fps: float

    def __len__(self) -> int:
        return len(self.indices)

    @property
    def crop(self):
        return self.prepared[0].crop


def load_clip_frames(clip: Clip, prior, colmap_size: int, max_frames: int | None = None
                     ) -> ClipFrames:
    """Decode a clip's manifest frames once: the prior's inputs and COLMAP's images."""
    from PIL import Image

    from gush3r.data.video import open_frames

    if clip.path is None:
        raise ValueError(f"clip {clip.name}: no file (find_clips sets its path)")
    src = open_frames(clip.path)
    n = src.num_frames or 10**9
    wanted = clip.frame_indices(n)
    if max_frames is not None:
        wanted = wanted[:max_frames]
    want = set(wanted)
    out = ClipFrames([], [], [], [], (0, 0), float(src.fps or 30.0))
    for fr in src:
        if fr.index > wanted[-1]:
            break
        if fr.index not in want:
            continue
        rgb = fr.rgb
        H0, W0 = rgb.shape[:2]
        prep = prior.prepare(rgb)
        out.indices.append(fr.index)
        out.prepared.append(prep)
        out.images.append(prep.rgb01()[0].permute(1, 2, 0).float().cpu())
        s = colmap_size / max(H0, W0)
        im = Image.fromarray((rgb.clamp(0, 1).numpy() * 255 + 0.5).astype(np.uint8))
        out.reference.append(np.asarray(im.resize((round(W0 * s), round(H0 * s)),
                                                  Image.BILINEAR)))
        out.source_size = (H0, W0)
    if len(out) < 3:
        raise ValueError(f"clip {clip.name} ({clip.path}): {len(out)} frames in "
                         f"{list(clip.frames)}; need at least 3")
    return out


def _stream(model: Gush3rModel, frames: ClipFrames, positions: list[int], timer=None) -> dict:
    """A fresh stream over ``positions`` of the clip: the reconstructor and, per streamed
    frame, our camera, the prior's depth and human mask, the track ids."""
    rec = StreamingReconstructor.from_model(model, model.prior_for(None))
    if timer is not None:
        wrap_stream_stages(timer, rec)
    c2w, depth, masks, ids, per_frame = [], [], [], [], []
    try:
        for p in positions:
            if timer is not None:
                with timer.frame():
                    r = rec.step(frames.prepared[p])
                per_frame.append(dict(timer.times))
            else:
                r = rec.step(frames.prepared[p])
            c2w.append(r.camera.c2w.double().cpu())
            depth.append(r.prior.pts_self[0, ..., 2].float().cpu())
            masks.append(r.prior.human_mask[0].float().cpu() > 0.5)
            ids.append(list(r.track_ids))
    finally:
        if timer is not None:
            timer.restore()
    return {"rec": rec, "positions": positions, "c2w": torch.stack(c2w), "depth": depth,
            "masks": masks, "ids": ids, "times": per_frame, "K": rec.reconstruction.camera(0).K}


def _reference_masks(masks: list[Tensor], crop, size: tuple[int, int]) -> list[np.ndarray]:
    """The network-image human masks at the reference images' ``(w, h)``: each reference
    pixel takes the network pixel it falls in (outside the network's crop: not a person)."""
    w, h = size
    H0, W0 = crop.source_size
    ys, xs = torch.meshgrid(torch.arange(h) + 0.5, torch.arange(w) + 0.5, indexing="ij")
    uv = torch.stack([xs * (W0 / w), ys * (H0 / h)], -1).reshape(-1, 2).double()
    uvn = crop.map_pixels(uv).floor().long()
    Hn, Wn = crop.size
    ok = (uvn[:, 0] >= 0) & (uvn[:, 0] < Wn) & (uvn[:, 1] >= 0) & (uvn[:, 1] < Hn)
    out = []
    for m in masks:
        v = torch.zeros(h * w, dtype=torch.bool)
        v[ok] = m[uvn[ok, 1], uvn[ok, 0]]
        out.append(v.reshape(h, w).numpy())
    return out


def _depth_pairs(ref: ColmapReference, frames: ClipFrames, positions: list[int],
                 depth: list[Tensor], masks: list[Tensor], dilate: int
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(ours, reference, frame)`` depth at the reference points each registered frame of
    ``positions`` sees, inside the network crop, off the (dilated) human mask and farther
    than :data:`DEPTH_FLOOR` of the frame's median point depth."""
    crop = frames.crop
    H0, W0 = frames.source_size
    Hn, Wn = crop.size
    ours, theirs, which = [], [], []
    for j, p in enumerate(positions):
        if not ref.registered[p]:
            continue
        z, uv = ref.frame_depths(p)
        if not len(z):
            continue
        uv_src = torch.from_numpy(uv * [W0 / ref.width, H0 / ref.height])
        uvn = crop.map_pixels(uv_src).floor().long()
        ok = ((uvn[:, 0] >= 0) & (uvn[:, 0] < Wn) & (uvn[:, 1] >= 0) & (uvn[:, 1] < Hn)).numpy()
        ok &= z > 0
        if not ok.any():
            continue
        ok &= z > DEPTH_FLOOR * np.median(z[ok])  # triangulation failures
        u, v = uvn[ok, 0], uvn[ok, 1]
        off = ~dilate_mask(masks[j], dilate)[v, u].numpy()
        d = depth[j][v, u].numpy().astype(np.float64)
        ours.append(d[off])
        theirs.append(z[ok][off])
        which.append(np.full(int(off.sum()), p))
    if not ours:
        return np.zeros(0), np.zeros(0), np.zeros(0, np.int64)
    return np.concatenate(ours), np.concatenate(theirs), np.concatenate(which)


def _reference_camera(ref: ColmapReference, frames: ClipFrames, p: int) -> Camera:
    """The reference camera of clip frame ``p`` in the network image's pixels."""
    H0, W0 = frames.source_size
    crop = frames.crop
    K = crop.intrinsics(torch.from_numpy(ref.intrinsics_at(W0, H0)))
    Hn, Wn = crop.size
    return Camera(K.float(), torch.from_numpy(ref.c2w[p]).float(), Wn, Hn)


def _scores(lp: LPIPS, pred: Tensor, target: Tensor, static: Tensor) -> dict:
    out = {"full": {"psnr": psnr(pred, target).item(), "ssim": ssim(pred, target).item(),
                    "lpips": lp(pred, target).item()}}
    if static.any():
        out["static"] = {"psnr": psnr(pred, target, static).item(),
                         "ssim": ssim(pred, target, static).item(),
                         "lpips": masked_lpips(lp, pred, target, static).item()}
    else:
        out["static"] = {k: math.nan for k in METRICS}
    return out


def _mean(rows: list[dict]) -> dict:
    out = {}
    for region in REGIONS:
        vals = {k: [r[region][k] for r in rows if not math.isnan(r[region][k])] for k in METRICS}
        out[region] = {k: (statistics.fmean(v) if v else math.nan) for k, v in vals.items()}
        out[region]["frames"] = len(vals["psnr"])
    return out


def _render_views(recon, T: Tensor, ref: ColmapReference, frames: ClipFrames,
                  inputs: list[int], targets: list[int], masks_all: list[Tensor],
                  dilate: int, lp: LPIPS, keep: set[int] = frozenset()) -> dict:
    """Render ``targets`` and the registered ``inputs`` with the reference's cameras (our
    world mapped by ``T``) and score them; ``keep``: frames whose renders are returned too."""
    scene = recon.scene_gaussians().transform(T)
    rows = {"input": [], "target": []}
    kept = {}
    for p in sorted([q for q in inputs if ref.registered[q]] + targets):
        t = max(j for j, q in enumerate(inputs) if q <= p)  # the latest input frame
        people = [g.transform(T) for g in recon.humans_at(t).values()]
        cam = _reference_camera(ref, frames, p)
        with torch.no_grad():
            out = rasterize(Gaussians.cat([scene] + people), cam,
                            background=torch.zeros(3), sh_degree=recon.sh_degree)
            sil = torch.zeros(cam.height, cam.width, dtype=torch.bool)
            if people:
                a = rasterize(Gaussians.cat(people), cam, background=torch.zeros(3),
                              sh_degree=recon.sh_degree).alpha
                sil = a.cpu() > 0.5
        pred = out.rgb.clamp(0, 1).float().cpu()
        static = ~dilate_mask(masks_all[p] | sil, dilate)
        row = _scores(lp, pred, frames.images[p], static)
        row["frame"] = p
        rows["input" if p in inputs else "target"].append(row)
        if p in keep:
            kept[p] = pred
    return {"input": _mean(rows["input"]), "target": _mean(rows["target"]),
            "frames": rows, "renders": kept}


def _nvs_row(model: Gush3rModel, frames: ClipFrames, ref: ColmapReference, k: int,
             masks_all: list[Tensor], cfg: RealConfig, lp: LPIPS, keep: set[int]) -> dict:
    inputs = list(range(0, len(frames), k))
    targets = [p for p in range(len(frames)) if p not in inputs and ref.registered[p]]
    reg_in = [j for j, p in enumerate(inputs) if ref.registered[p]]
    if len(reg_in) < 2 or not targets:
        return {"every": k, "error": f"{len(reg_in)} registered input frames, "
                                     f"{len(targets)} registered held-out frames"}
    t0 = time.perf_counter()
    run = _stream(model, frames, inputs)
    stream_s = time.perf_counter() - t0
    pd, rd, fr = _depth_pairs(ref, frames, inputs, run["depth"], run["masks"],
                              cfg.static_dilate)
    dm = depth_metrics(pd, rd, fr)
    scale = dm["median_scale"] if dm["points"] else None
    P = run["c2w"].numpy()[reg_in]
    Q = ref.c2w[[inputs[j] for j in reg_in]]
    s, R, t = fit_reference_sim3(P, Q, scale=scale)
    T = sim3_to_matrix(torch.tensor(s, dtype=torch.float64), torch.from_numpy(R),
                       torch.from_numpy(t)).float()
    recon = run["rec"].reconstruction
    scored = _render_views(recon, T, ref, frames, inputs, targets, masks_all,
                           cfg.static_dilate, lp, keep)
    own = []
    for j, p in enumerate(inputs):
        with torch.no_grad():
            o = recon.render(recon.camera(j), j, background=torch.zeros(3)).rgb.clamp(0, 1)
        own.append(psnr(o.float().cpu(), frames.images[p]).item())
    row = {"every": k, "inputs": len(inputs), "targets": len(targets), "scale": s,
           "input_own_camera_psnr": statistics.fmean(own),
           "scale_from": "depth" if scale is not None else "cameras",
           "stream_fps": len(inputs) / stream_s, "scene_gaussians": recon.num_scene_gaussians,
           "input": scored["input"], "target": scored["target"],
           "frames": scored["frames"], "_renders": scored["renders"], "_T": T,
           "_rec": recon}
    if cfg.refine > 0:
        from gush3r.stream.refine import RefineConfig, TensorFrames, refine

        images = {j: frames.images[p] for j, p in enumerate(inputs)}
        report = refine(recon, TensorFrames(images), RefineConfig(seconds=cfg.refine),
                        progress=False)
        rs = _render_views(recon, T, ref, frames, inputs, targets, masks_all,
                           cfg.static_dilate, lp)
        row["refined"] = {"seconds": cfg.refine, "steps": report.steps,
                          "psnr_before": report.psnr_before, "psnr_after": report.psnr_after,
                          "input": rs["input"], "target": rs["target"]}
    return row


def evaluate_clip(model: Gush3rModel, clip: Clip, cfg: RealConfig | None = None,
                  lpips: LPIPS | None = None, log: Callable[[str], None] | None = None
                  ) -> dict:
    """The protocol on one clip (see the module docstring); returns its row."""
    cfg = cfg or RealConfig()
    lp = lpips or LPIPS(cfg.lpips_net)
    say = log or (lambda s: None)
    t_clip = time.perf_counter()
    frames = load_clip_frames(clip, model.prior, cfg.colmap.size, cfg.max_frames)
    n = len(frames)
    row: dict = {"clip": clip.name, "manifest": clip.to_json(), "frames": n,
                 "source_frames": [frames.indices[0], frames.indices[-1]],
                 "source_size": [frames.source_size[1], frames.source_size[0]],
                 "network_size": [frames.crop.size[1], frames.crop.size[0]]}
    # 1. the stream over every frame, timed per stage
    timer = StageTimer(False)
    full = _stream(model, frames, list(range(n)), timer)
    times = full["times"][1:] or full["times"]
    med = {s: statistics.median(f.get(s, 0.0) for f in times) for s in SPEED_STAGES
           if s != "render"}
    row["speed"] = {"seconds_per_frame": med,
                    "fps": 1.0 / med["total"] if med["total"] > 0 else math.inf,
                    "threads": torch.get_num_threads()}
    say(f"{clip.name}: {n} frames streamed at {row['speed']['fps']:.2f} frames/s")
    row["own_motion"] = camera_motion(full["c2w"].numpy())
    # 6. people
    track_frames: dict[int, list[int]] = {}
    for p, ids in enumerate(full["ids"]):
        for k in ids:
            track_frames.setdefault(k, []).append(p)
    row["people"] = people_metrics(track_frames, [len(i) for i in full["ids"]], clip.people,
                                   min_frames=max(2, n // 10),
                                   background=clip.background_people)
    # 2. the reference
    size = (frames.reference[0].shape[1], frames.reference[0].shape[0])
    masks = (_reference_masks(full["masks"], frames.crop, size)
             if cfg.colmap.mask == "prior" else None)
    if cfg.cache:
        ref, hit = cached_reference(Path(cfg.cache), clip.name, frames.reference, cfg.colmap,
                                    masks, log=say)
    else:
        from gush3r.eval.colmap import colmap_reference

        ref, hit = colmap_reference(frames.reference, cfg.colmap, masks, log=say), False
    reg = ref.registered
    fov = ref.fov_deg
    lo, hi = cfg.fov_range
    plausible = bool(lo <= fov <= hi)
    few = ref.registered_fraction < cfg.min_registered
    row["reference"] = {**ref.info, "cached": hit, "registered": int(reg.sum()),
                        "registered_fraction": ref.registered_fraction, "fov_deg": fov,
                        "plausible": plausible, "enough": not few and plausible,
                        "left_out": ("too few" if few else None if plausible else
                                     "field of view")}
    say(f"{clip.name}: COLMAP registered {int(reg.sum())}/{n} frames"
        + (" (cached)" if hit else ""))
    idx = np.flatnonzero(reg)
    if len(idx) < 3 or not row["reference"]["enough"]:
        why = (f"registered {len(idx)} of {n} frames (fewer than {cfg.min_registered:.0%})"
               if few else
               f"registered {len(idx)} of {n} frames, but its focal length gives a "
               f"{fov:.1f}° field of view (outside {lo:g}-{hi:g}°: a degenerate camera)")
        row["note"] = f"the reference {why}: no camera, depth or novel-view rows"
        row["seconds"] = time.perf_counter() - t_clip
        return row
    # 3. cameras
    ours = full["c2w"].numpy()
    cam = camera_metrics(ours[idx], ref.c2w[idx])
    K_ref = _reference_camera(ref, frames, int(idx[0])).K
    row["cameras"] = cam | {"scored": True,
                            "focal": float(full["K"][0, 0]), "ref_focal": float(K_ref[0, 0]),
                            "focal_ratio": float(full["K"][0, 0] / K_ref[0, 0])}
    # 4. depth
    pd, rd, fr = _depth_pairs(ref, frames, list(range(n)), full["depth"], full["masks"],
                              cfg.static_dilate)
    row["depth"] = depth_metrics(pd, rd, fr, camera_scale=cam["scale"])
    # 5. novel views
    mid = figure_frame(n, cfg.every)
    keep = {mid, mid + 1, mid - 1}
    row["nvs"] = []
    for k in cfg.every:
        r = _nvs_row(model, frames, ref, k, full["masks"], cfg, lp, keep)
        row["nvs"].append(r)
        if "error" not in r:
            say(f"{clip.name}: every {k}: held-out PSNR {r['target']['full']['psnr']:.2f} "
                f"(static {r['target']['static']['psnr']:.2f})")
    if cfg.figures:
        from gush3r.eval.real_figure import clip_figure

        path = Path(cfg.figures) / f"{clip.name}.png"
        clip_figure(path, clip, frames, full, ref, row)
        row["figure"] = str(path)
    for r in row["nvs"]:
        for key in ("_renders", "_T", "_rec"):
            r.pop(key, None)
    row["seconds"] = time.perf_counter() - t_clip
    return row


def _summary(rows: list[dict]) -> dict:
    """Medians over clips of the headline numbers (each over the clips that have it)."""
    def med(vals):
        vals = [v for v in vals if v is not None and not (isinstance(v, float) and math.isnan(v))]
        return statistics.median(vals) if vals else math.nan

    cams = [r["cameras"] for r in rows if r.get("cameras", {}).get("scored")]
    out = {"clips": len(rows), "camera_clips": len(cams),
           "rot_err_median_deg": med([c["rot_err_median_deg"] for c in cams]),
           "total_rot_ratio": med([c["total_rot_deg"] / c["ref_total_rot_deg"]
                                   for c in cams if c["ref_total_rot_deg"] > 1e-6]),
           "ate_fraction": med([c["ate_fraction"] for c in cams]),
           "depth_abs_rel": med([r["depth"]["abs_rel"] for r in rows if "depth" in r]),
           "depth_delta": med([r["depth"]["delta_1.25"] for r in rows if "depth" in r]),
           "phantom_tracks": sum(r["people"]["phantom_tracks"] for r in rows),
           "missed_people": sum(r["people"]["missed_people"] for r in rows),
           "people": sum(r["people"]["people"] for r in rows),
           "tracks": sum(r["people"]["tracks"] for r in rows),
           "fps": med([r["speed"]["fps"] for r in rows])}
    for k in sorted({n["every"] for r in rows for n in r.get("nvs", []) if "error" not in n}):
        ns = [n for r in rows for n in r.get("nvs", []) if n["every"] == k and "error" not in n]
        out[f"every_{k}"] = {region: med([n["target"][region]["psnr"] for n in ns])
                             for region in REGIONS}
        rf = [n["refined"] for n in ns if "refined" in n]
        if rf:
            out[f"every_{k}_refined"] = {region: med([n["target"][region]["psnr"] for n in rf])
                                         for region in REGIONS}
    return out


def real(model: Gush3rModel, clips: list[Clip], cfg: RealConfig | None = None,
         missing: list[tuple[Clip, str]] = (), lpips: LPIPS | None = None,
         progress: Callable[[str], None] | None = None) -> dict:
    """The protocol over ``clips`` (found by :func:`gush3r.eval.clips.find_clips`).

    Returns:
        ``{"protocol": "real", "model", "settings", "clips": [per-clip rows], "missing":
        [{clip, reason}], "summary": {medians over clips}}``.
    """
    cfg = cfg or RealConfig()
    lp = lpips or LPIPS(cfg.lpips_net)
    rows = []
    for clip in clips:
        try:
            rows.append(evaluate_clip(model, clip, cfg, lp, progress))
        except ValueError as e:
            if progress:
                progress(f"{clip.name}: {e}")
            rows.append({"clip": clip.name, "manifest": clip.to_json(), "error": str(e)})
    good = [r for r in rows if "error" not in r]
    return {"protocol": "real", "model": model.name, "settings": asdict(cfg),
            "clips": rows, "missing": [{"clip": c.name, "reason": why} for c, why in missing],
            "summary": _summary(good)}

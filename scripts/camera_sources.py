"""Camera sources side by side: the prior's pose head and the tracker's variants, on the
synthetic test split (against the true cameras) and on the real clips (against COLMAP).

The prior runs once per sequence or clip; each tracker variant then runs on its stored
outputs (network image, camera-frame depth and confidence, human mask, focal, the prior's
own camera), so the variants differ only in the tracker. What docs/results-real.md's
"Camera sources" table reports, and what chose ``DEFAULT_CAMERAS``.

    python scripts/camera_sources.py --synth ~/data/test \\
        --clips /work/shared/data --clips ~/gush3r-clips --out cams.json

Each row: rotation error relative to the first frame (median over frames, then the median
over sequences or clips), total rotation ours / reference, ATE (synthetic: metres; real:
/ path extent), the tracker's ms per frame, fallback frames.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import numpy as np
import torch

from gush3r.data.open import open_dataset
from gush3r.eval.clips import find_clips
from gush3r.eval.colmap import ColmapConfig, cached_reference
from gush3r.eval.real import load_clip_frames
from gush3r.eval.real_metrics import camera_metrics
from gush3r.stream.camera_tracker import CameraTracker, CameraTrackerConfig
from gush3r.stream.cameras import network_gray
from gush3r.stream.model import ModelSpec, load_model

VARIANTS = {
    "track": CameraTrackerConfig(),
    "track, no two-view": CameraTrackerConfig(two_view=False),
    "track, no window BA": CameraTrackerConfig(window=1),
    "track, the first frame's focal": CameraTrackerConfig(fixed_intrinsics=True),
}


def prior_outputs(prior, inputs) -> list[dict]:
    """The prior's outputs the tracker reads, per frame."""
    state = prior.init_state()
    out = []
    with torch.no_grad():
        for inp in inputs:
            pf, state = prior.step(inp, state)
            out.append({"gray": network_gray(pf.image),
                        "depth": pf.pts_self[0, ..., 2].double().numpy(),
                        "human": pf.human_mask[0].float().numpy(),
                        "conf": pf.conf_self[0].float().numpy(),
                        "K": pf.K[0].double().numpy(), "c2w": pf.c2w[0].double().numpy()})
    return out


def track(frames: list[dict], cfg: CameraTrackerConfig) -> tuple[np.ndarray, float, int]:
    tr = CameraTracker(cfg)
    st = tr.init_state()
    poses, fallbacks = [], 0
    t0 = time.perf_counter()
    for f in frames:
        est, st = tr.step(st, f["gray"], f["depth"], f["K"], f["c2w"], human=f["human"],
                          conf=f["conf"])
        poses.append(est.c2w)
        fallbacks += est.source != "track"
    ms = 1000 * (time.perf_counter() - t0) / len(frames)
    return np.stack(poses), ms, fallbacks


def score(poses: np.ndarray, ref: np.ndarray) -> dict:
    m = camera_metrics(poses, ref)
    ratio = m["total_rot_deg"] / m["ref_total_rot_deg"] if m["ref_total_rot_deg"] > 1 else \
        float("nan")
    return {"rot_err": m["rot_err_median_deg"], "total_ratio": ratio, "ate": m["ate"],
            "ate_fraction": m["ate_fraction"], "total_deg": m["total_rot_deg"],
            "ref_total_deg": m["ref_total_rot_deg"]}


def run_sources(frames: list[dict], ref: np.ndarray, idx: np.ndarray | None = None) -> dict:
    """Each source's scores (on the frames ``idx`` only: a reference's registered ones)."""
    idx = np.arange(len(frames)) if idx is None else idx
    prior = np.stack([f["c2w"] for f in frames])
    rows = {"prior": score(prior[idx], ref[idx]) | {"ms": 0.0, "fallbacks": 0}}
    for name, cfg in VARIANTS.items():
        poses, ms, fb = track(frames, cfg)
        rows[name] = score(poses[idx], ref[idx]) | {"ms": ms, "fallbacks": fb}
    return rows


def median(rows: list[dict], key: str) -> float:
    v = [r[key] for r in rows if np.isfinite(r[key])]
    return statistics.median(v) if v else float("nan")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--synth", help="a folder of synthetic test sequences")
    ap.add_argument("--clips", action="append", default=[], help="real clip folders")
    ap.add_argument("--only", help="real clips: these only (comma-separated)")
    ap.add_argument("--cache", default=str(Path.home() / ".cache/gush3r/colmap"))
    ap.add_argument("--out", required=True)
    a = ap.parse_args()
    torch.set_num_threads(1)
    model = load_model(ModelSpec(cameras="prior"))
    prior = model.prior
    result: dict = {"synthetic": {}, "real": {}}
    if a.synth:
        for seq in open_dataset(a.synth, "synth"):
            frames = prior_outputs(prior, [prior.prepare(seq.frame(i).rgb)
                                           for i in range(len(seq))])
            gt = np.stack([seq.frame(i).c2w.double().numpy() for i in range(len(seq))])
            gt = np.linalg.inv(gt[0])[None] @ gt
            result["synthetic"][seq.path.name] = run_sources(frames, gt)
            print(seq.path.name, {k: round(v["rot_err"], 2) for k, v in
                                  result["synthetic"][seq.path.name].items()}, flush=True)
    if a.clips:
        clips, _ = find_clips(a.clips, only=a.only.split(",") if a.only else None)
        for clip in clips:
            cf = load_clip_frames(clip, prior, 640)
            ref, _ = cached_reference(Path(a.cache), clip.name, cf.reference, ColmapConfig())
            reg = ref.registered
            fov = ref.fov_deg
            if reg.mean() < 0.9 or not 20 <= fov <= 140:
                print(clip.name, "no reference", flush=True)
                continue
            frames = prior_outputs(prior, cf.prepared)
            rows = run_sources(frames, ref.c2w, np.flatnonzero(reg))
            # an oracle: COLMAP's focal at the network's size (the tracker lifts the prior's
            # depth through it, so the points move with it): is the focal what limits it?
            (Hr, Wr) = cf.prepared[0].crop.resized_size
            f_net = float(ref.K[0, 0]) * Wr / ref.width
            oracle = [f | {"K": np.array([[f_net, 0, f["K"][0, 2]], [0, f_net, f["K"][1, 2]],
                                          [0, 0, 1.0]])} for f in frames]
            poses, ms, fb = track(oracle, CameraTrackerConfig())
            idx = np.flatnonzero(reg)
            rows["track, COLMAP's focal (oracle)"] = score(poses[idx], ref.c2w[idx]) | {
                "ms": ms, "fallbacks": fb, "focal_ratio": float(frames[0]["K"][0, 0]) / f_net}
            result["real"][clip.name] = rows
            print(clip.name, {k: (round(v["rot_err"], 2), round(v["total_ratio"], 3),
                                  round(v["ate_fraction"], 3)) for k, v in rows.items()},
                  flush=True)
    summary = {}
    for part, per in result.items():
        if not per:
            continue
        names = next(iter(per.values())).keys()
        summary[part] = {n: {k: median([per[s][n] for s in per], k)
                             for k in ("rot_err", "total_ratio", "ate", "ate_fraction", "ms",
                                       "fallbacks")} | {"count": len(per)} for n in names}
    result["summary"] = summary
    Path(a.out).write_text(json.dumps(result, indent=1))
    for part, rows in summary.items():
        print(f"\n{part} (medians over {next(iter(rows.values()))['count']}):")
        print("| source | rot. err. (°) | total rot. ours / ref. | ATE | ATE / path | "
              "tracker ms/frame | fallback frames |")
        print("|---|---|---|---|---|---|---|")
        for n, r in rows.items():
            print(f"| {n} | {r['rot_err']:.2f} | {r['total_ratio']:.3f} | {r['ate']:.3f} | "
                  f"{r['ate_fraction']:.3f} | {r['ms']:.1f} | {r['fallbacks']:.0f} |")


if __name__ == "__main__":
    main()

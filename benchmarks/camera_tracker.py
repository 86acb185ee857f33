"""The camera tracker's cost per frame and per stage, against the prior's in the same run.

Generates one synthetic sequence per size (``gush3r.data.synth``, a moving camera, two
people), runs the shipped ``tiny`` prior over it at that network size (the baseline: what a
frame costs without the tracker), then the tracker (:mod:`gush3r.stream.camera_tracker`) on
the prior's outputs, and prints, per size, the median milliseconds per frame of the prior and
of the tracker, and the tracker's time per stage (``flow``: Lucas-Kanade and its check;
``pose``: PnP + RANSAC and its refinement; ``two_view``: homography, essential matrix and the
rotation; ``keyframe``: new corners and the window bundle adjustment, on keyframes only,
averaged over all frames), with the keyframes and fallbacks.

    python benchmarks/camera_tracker.py --threads 2              # 256x192 and 512x384
    python benchmarks/camera_tracker.py --threads 1 --frames 60 --sizes 256x192
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time

import numpy as np
import torch

from gush3r.data.sequence import Sequence
from gush3r.data.synth.generator import generate_sequences
from gush3r.foundation import Human3R, StreamConfig
from gush3r.stream.camera_tracker import CameraTracker
from gush3r.stream.cameras import network_gray


def _size(s: str) -> tuple[int, int]:
    w, h = s.lower().split("x")
    return int(w), int(h)


def run(size: tuple[int, int], frames: int, seed: int, folder: str) -> dict:
    W, H = size
    (path,) = generate_sequences(folder, 1, frames, W, H, seed=seed, people=(2, 2),
                                 split="test", progress=False, camera_kind="orbit")
    seq = Sequence(path)
    prior = Human3R.from_pretrained("tiny", StreamConfig(image_size=max(W, H))).eval()
    state = prior.init_state()
    prior_ms, outs = [], []
    with torch.no_grad():
        for i in range(len(seq)):
            prep = prior.prepare(seq.frame(i).rgb)
            t0 = time.perf_counter()
            pf, state = prior.step(prep, state)
            prior_ms.append(1000 * (time.perf_counter() - t0))
            outs.append((network_gray(pf.image), pf.pts_self[0, ..., 2].double().numpy(),
                         pf.K[0].double().numpy(), pf.c2w[0].double().numpy(),
                         pf.human_mask[0].float().numpy(), pf.conf_self[0].float().numpy()))
    tr = CameraTracker()
    st = tr.init_state()
    ms, keyframes, fallbacks = [], 0, 0
    for g, d, K, c2w, hm, conf in outs:
        t0 = time.perf_counter()
        est, st = tr.step(st, g, d, K, c2w, human=hm, conf=conf)
        ms.append(1000 * (time.perf_counter() - t0))
        keyframes += est.keyframe
        fallbacks += est.source != "track"
    n = len(outs)
    return {"size": f"{outs[0][0].shape[1]}x{outs[0][0].shape[0]}",
            "prior_ms": statistics.median(prior_ms[1:]),
            "tracker_ms": statistics.median(ms[1:]), "tracker_mean_ms": float(np.mean(ms[1:])),
            "tracker_max_ms": max(ms[1:]),
            "stages": {k: 1000 * v / n for k, v in tr.times.items()},
            "keyframes": keyframes, "fallbacks": fallbacks, "frames": n}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", default="256x192,512x384")
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--seed", type=int, default=3)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    import cv2

    cv2.setNumThreads(a.threads)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for s in a.sizes.split(","):
            rows.append(run(_size(s), a.frames, a.seed, f"{tmp}/{s}"))
    print(f"\n{a.frames} frames, {a.threads} threads, torch {torch.__version__}, "
          f"OpenCV {cv2.__version__}")
    print("| network size | prior ms/frame (baseline) | tracker ms/frame (median) | mean | "
          "max | flow | pose | two-view | keyframe + BA | keyframes | fallbacks |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        st = r["stages"]
        print(f"| {r['size']} | {r['prior_ms']:.1f} | {r['tracker_ms']:.1f} | "
              f"{r['tracker_mean_ms']:.1f} | {r['tracker_max_ms']:.1f} | "
              f"{st.get('flow', 0):.1f} | {st.get('pose', 0):.1f} | {st.get('two_view', 0):.1f} | "
              f"{st.get('keyframe', 0):.1f} | {r['keyframes']} | {r['fallbacks']} |")


if __name__ == "__main__":
    main()

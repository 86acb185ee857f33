"""The tiny prior's inference budget against the layout changes [prior-learns] weighs.

Times ``Human3R.step`` at 256x192 (the median over ``--frames`` frames after two warm-up
frames, random weights, seed 0) for ``tiny`` as shipped (human branch at 224 px), the
baseline measured in the same run, and for:

- ``mhmr112``: the human branch at 112 px (8 x 8 DINOv2 cells of 32 network pixels), as
  ``tiny`` was before [prior-learns] moved it to 224 px (16 x 16 cells of 16);
- ``wide-dpt``: DPT heads twice as wide (feature 64, last 32);
- ``patch8``: a finer token grid (8-pixel CUT3R patches: 4x the image tokens).

The issue's budget: the prior at >= 10 frames/s at 256x192 on 2 cores.

    python benchmarks/prior_variants.py --threads 2
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from dataclasses import replace
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402


def variants():
    from gush3r.foundation.presets import TINY

    return {"tiny": TINY,
            "mhmr112": replace(TINY, mhmr_img_res=112),
            "wide-dpt": replace(TINY, dpt_feature_dim=64, dpt_last_dim=32),
            "patch8": replace(TINY, patch_size=8)}


def time_step(cfg, frames: int) -> float:
    from gush3r.foundation import Human3R, StreamConfig

    torch.manual_seed(0)
    model = Human3R(cfg, StreamConfig(image_size=256)).eval()
    g = torch.Generator().manual_seed(1)
    images = torch.rand(frames + 2, 192, 256, 3, generator=g)
    state = model.init_state()
    times = []
    with torch.no_grad():
        for i in range(frames + 2):
            t0 = time.perf_counter()
            _, state = model.step(images[i], state)
            if i >= 2:
                times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--frames", type=int, default=15)
    ap.add_argument("--rounds", type=int, default=2,
                    help="alternate the layouts this many times (the baseline in each)")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    layouts = variants()
    res: dict[str, list[float]] = {k: [] for k in layouts}
    for _ in range(args.rounds):
        for name, cfg in layouts.items():
            res[name].append(time_step(cfg, args.frames))
    base = min(res["tiny"])
    print(f"threads {torch.get_num_threads()}, 256x192, median of {args.frames} frames, "
          f"best of {args.rounds} rounds\n")
    print("| layout | ms/frame | frames/s | x tiny | >= 10 frames/s |\n|---|---|---|---|---|")
    for name, ts in res.items():
        t = min(ts)
        print(f"| {name} | {t * 1e3:.1f} | {1 / t:.1f} | {t / base:.2f} | "
              f"{'yes' if 1 / t >= 10 else 'no'} |")


if __name__ == "__main__":
    main()

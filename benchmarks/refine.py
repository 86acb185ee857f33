"""Wall time of a test-time refinement step (``gush3r.stream.refine``) against the number of
scene Gaussians, the image size and the number of frames, with the rasterizer alone as the
baseline measured in the same run.

For every row (N Gaussians, image size, F frames):

- a reconstruction whose scene is ``benchmarks/rasterize.py``'s ``random_scene`` (SH degree
  3), F cameras on a short arc around it (no people), the frames' images in a
  :class:`~gush3r.stream.refine.DiskFrames` (one render, stored F times);
- ``refine`` for ``--steps`` steps (adaptive density control every 100 steps as by default,
  the cap at N * 1.2): the median step time (s), the resident memory after it (MB) and the
  Gaussians at the end;
- the baseline: one forward+backward of ``rasterize`` on the same Gaussians and the first
  camera (L1 loss), the median of 3, in the same process;
- ``step / raster``: what the step adds to the rasterizer (a scene render and its backward is
  the floor: D-SSIM, the optimiser, the statistics of density control are the rest).

Run from the repository root (about 4 minutes on 2 cores)::

    python benchmarks/refine.py
    python benchmarks/refine.py --counts 100000 --sizes 256 --frames 4 300 --steps 10

Results go to ``--json`` (default ``benchmarks/results/refine.json``), written atomically.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import platform
import statistics
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
for _p in (ROOT, ROOT / "benchmarks"):
    if str(_p) not in sys.path:
        sys.path.insert(0, str(_p))

from rasterize import random_scene  # noqa: E402

from gush3r.camera import Camera  # noqa: E402
from gush3r.io.atomic import atomic_write_bytes  # noqa: E402
from gush3r.profiling import current_rss_mb  # noqa: E402
from gush3r.render import rasterize  # noqa: E402
from gush3r.stream.reconstruction import Reconstruction  # noqa: E402
from gush3r.stream.refine import DiskFrames, RefineConfig, run_refinement  # noqa: E402


def cameras(base: Camera, n: int, width: int, height: int) -> list[Camera]:
    """``n`` cameras turning up to 5 degrees about y around the scene's centre (z = 4 m)."""
    out = []
    K = base.K.clone()
    K[0, 2], K[1, 2] = width / 2, height / 2
    for i in range(n):
        a = math.radians(5.0) * (i / max(n - 1, 1) - 0.5)
        c, s = math.cos(a), math.sin(a)
        R = torch.tensor([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
        c2w = torch.eye(4)
        c2w[:3, :3] = R
        c2w[:3, 3] = torch.tensor([0.0, 0.0, 4.0]) - R @ torch.tensor([0.0, 0.0, 4.0])
        out.append(Camera(K, c2w, width, height))
    return out


def raster_seconds(g, cam: Camera, target: torch.Tensor, repeats: int = 3) -> float:
    times = []
    for _ in range(repeats + 1):
        x = g.detach().requires_grad_(True)
        t0 = time.perf_counter()
        out = rasterize(x, cam, mode="rgb", background=torch.zeros(3), check_inputs=False)
        (out.rgb - target).abs().mean().backward()
        times.append(time.perf_counter() - t0)
    return statistics.median(times[1:])


def row(n: int, size: int, frames: int, steps: int) -> dict:
    width, height = size, size * 3 // 4
    g, base = random_scene(n, size)
    cams = cameras(base, frames, width, height)
    with torch.no_grad():
        target = rasterize(g, cams[0], mode="rgb", background=torch.zeros(3)).rgb.clamp(0, 1)
    rec = Reconstruction(3, voxel_size=1e-4)
    rec.set_refined(g, {}, {}, {"benchmark": True})
    for c in cams:
        rec.add_frame(c, [])
    with DiskFrames.from_images((t, target) for t in range(frames)) as disk:
        cfg = RefineConfig(seconds=1e9, max_steps=steps, max_gaussians=int(n * 1.2))
        rep, st = run_refinement(rec, disk, cfg, progress=False)
        rss = current_rss_mb()
    t = [b[1] - a[1] for a, b in zip(rep.curve, rep.curve[1:], strict=False)]
    step_s = statistics.median(t) if t else rep.seconds
    base_s = raster_seconds(g, cams[0], target)
    return {"gaussians": n, "width": width, "height": height, "frames": frames,
            "steps": rep.steps, "step_s": step_s, "raster_s": base_s,
            "ratio": step_s / base_s, "rss_mb": rss, "gaussians_after": st.scene.num}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--counts", type=int, nargs="+", default=[100_000, 300_000, 1_000_000])
    ap.add_argument("--sizes", type=int, nargs="+", default=[256, 512])
    ap.add_argument("--frames", type=int, nargs="+", default=[4, 300])
    ap.add_argument("--steps", type=int, default=12)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--json", default=str(ROOT / "benchmarks" / "results" / "refine.json"))
    a = ap.parse_args(argv)
    if a.threads:
        torch.set_num_threads(a.threads)
    rows = []
    print(f"{'Gaussians':>10} {'image':>9} {'frames':>6} {'step s':>8} {'raster s':>9} "
          f"{'step/raster':>11} {'RSS MB':>8} {'after':>9}")
    for n, size, f in itertools.product(a.counts, a.sizes, a.frames):
        r = row(n, size, f, a.steps)
        rows.append(r)
        print(f"{n:>10} {r['width']:>4}x{r['height']:<4} {f:>6} {r['step_s']:>8.3f} "
              f"{r['raster_s']:>9.3f} {r['ratio']:>11.2f} {r['rss_mb']:>8.0f} "
              f"{r['gaussians_after']:>9}", flush=True)
    from gush3r.precision import _cpu_name

    info = {"cpu": _cpu_name(), "machine": platform.machine(), "threads":
            torch.get_num_threads(), "torch": torch.__version__, "rows": rows}
    out = Path(a.json)
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(out, [json.dumps(info, indent=1).encode()])
    print(f"-> {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

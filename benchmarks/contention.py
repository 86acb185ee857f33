"""The CPU rasterizer on a busy machine: its render time alone and beside a CPU-bound neighbour
process, for several thread counts and OpenMP wait policies (issue [perf-cpu]).

Each configuration runs in a fresh Python process (OpenMP reads its wait policy when torch
loads), renders a procedural scene ``--repeats`` times alone, then again while a neighbour
process runs; the neighbour is a 2-thread torch loop of small matrix products (its OpenMP
threads spin between parallel regions, as any torch process's do) or a plain Python busy loop
(``--neighbour python``). Both medians are printed, and their ratio. The runs of a shared
machine vary a lot: repeat the whole script (``--rounds``) and read the spread.

    python benchmarks/contention.py                       # 10k and 100k Gaussians at 256x256
    python benchmarks/contention.py --rounds 3 --sizes 10000:256 1000000:512
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time

NEIGHBOURS = {
    "torch": "import torch\ntorch.set_num_threads(2)\na = torch.randn(256, 256)\n"
             "while True:\n    torch.relu(a @ a)\n",
    "torch4": "import torch\ntorch.set_num_threads(4)\na = torch.randn(256, 256)\n"
              "while True:\n    torch.relu(a @ a)\n",
    "python": "while True:\n    pass\n",
}

CHILD = r"""
import json, statistics, subprocess, sys, time, torch
threads, n, size, repeats, neighbour = (int(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3]),
                                        int(sys.argv[4]), sys.argv[5])
torch.set_num_threads(threads)
from gush3r.procedural import frame_scene, torus_scene
from gush3r.render import rasterize
g = torus_scene(n, seed=0)
cam = frame_scene(g, width=size, height=size)
bg = torch.ones(3)
for _ in range(3):
    rasterize(g, cam, background=bg)
def median_ms():
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        rasterize(g, cam, background=bg)
        ts.append(time.perf_counter() - t)
    return 1e3 * statistics.median(ts)
from gush3r.render._extension import load_extension
ext = load_extension()
alone = median_ms()
late_alone = ext.parallel_state()[0]
nb = subprocess.Popen([sys.executable, "-c", neighbour])
time.sleep(0.5)
try:
    busy = median_ms()
finally:
    nb.kill()
late_busy = ext.parallel_state()[0] - late_alone
print(json.dumps({"alone_ms": alone, "busy_ms": busy, "late_alone": late_alone,
                  "late_busy": late_busy}))
"""


def run(threads: int, n: int, size: int, repeats: int, neighbour: str, env: dict) -> dict:
    out = subprocess.run([sys.executable, "-c", CHILD, str(threads), str(n), str(size),
                          str(repeats), NEIGHBOURS[neighbour]],
                         capture_output=True, text=True, env={**os.environ, **env}, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", nargs="+", default=["10000:256", "100000:256"],
                    help="GAUSSIANS:SIDE pairs")
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--neighbour", choices=sorted(NEIGHBOURS), default="torch")
    ap.add_argument("--json", default=None, help="also write the rows here")
    ap.add_argument("--spincounts", nargs="*", type=int, default=[],
                    help="also run 2 threads with each GOMP_SPINCOUNT given")
    args = ap.parse_args(argv)
    configs = [("2 threads, default wait", 2, {}),
               ("2 threads, OMP_WAIT_POLICY=PASSIVE", 2, {"OMP_WAIT_POLICY": "PASSIVE"}),
               *[(f"2 threads, GOMP_SPINCOUNT={k}", 2, {"GOMP_SPINCOUNT": str(k)})
                 for k in args.spincounts],
               ("1 thread", 1, {})]
    rows = []
    print(f"neighbour: {args.neighbour}; {args.repeats} renders per median; "
          f"{args.rounds} rounds; {time.strftime('%Y-%m-%d %H:%M')}\n")
    print("| Gaussians | size | configuration | alone ms | beside the neighbour ms | slow-down "
          "| late regions alone / beside |")
    print("|---|---|---|---|---|---|---|")
    for spec in args.sizes:
        n, side = (int(x) for x in spec.split(":"))
        for name, threads, env in configs:
            for _ in range(args.rounds):
                r = run(threads, n, side, args.repeats, args.neighbour, env)
                ratio = r["busy_ms"] / r["alone_ms"]
                rows.append({"gaussians": n, "size": side, "config": name, **r,
                             "slowdown": ratio})
                print(f"| {n} | {side}x{side} | {name} | {r['alone_ms']:.1f} | "
                      f"{r['busy_ms']:.1f} | {ratio:.1f}x | {r['late_alone']} / "
                      f"{r['late_busy']} |", flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)
    summary = {}
    for r in rows:
        summary.setdefault(r["config"], []).append(r["slowdown"])
    print("\nworst slow-down per configuration: " + ", ".join(
        f"{k} {max(v):.1f}x (median {statistics.median(v):.1f}x)" for k, v in summary.items()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

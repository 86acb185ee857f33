"""Same-run A/B of two checkouts of gush3r: the evaluation protocols' numbers and timings.

A refactor that moves code must not change what the package computes. This script runs the
same jobs with two checkouts of the package (``--base``: e.g. ``git worktree add ../base
COMMIT``; ``--head``: this one), alternately, in fresh processes on this machine, on the same
synthetic sequence, and prints one table per job: every number of the result JSON that
differs, the largest differences first, and the wall time of each side. Timings are only
comparable within one run (the machine is noisy); numbers should agree to round-off.

Jobs (each a ``gush3r`` command, ``--prior both`` where it applies):

- ``nvs``: the novel-view protocol, 1 window of ``--span`` frames, ``--views`` inputs;
- ``depth``: the video-depth protocol with renders, the first ``--frames`` frames;
- ``speed``: the speed protocol, the first ``--frames`` frames;
- ``reconstruct``: ``gush3r reconstruct`` of the sequence's RGB frames (its summary.json).

Usage::

    git worktree add /tmp/base c49d57c
    python benchmarks/ab_checkouts.py --base /tmp/base
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

#: JSON keys whose values are timings, sizes of this process or versions, not results
NOT_RESULTS = ("seconds", "fps", "peak", "rss", "threads", "versions", "time", "_s",
               "path", "input", "settings", "notes", "files", "outputs", "cuda")


def _leaves(x, prefix: str = "") -> dict[str, float]:
    """Numeric leaves of a JSON value by dotted path."""
    out: dict[str, float] = {}
    if isinstance(x, dict):
        for k, v in x.items():
            out.update(_leaves(v, f"{prefix}.{k}" if prefix else str(k)))
    elif isinstance(x, list):
        for i, v in enumerate(x):
            out.update(_leaves(v, f"{prefix}[{i}]"))
    elif isinstance(x, bool):
        out[prefix] = float(x)
    elif isinstance(x, (int, float)):
        out[prefix] = float(x)
    return out


def _is_result(key: str) -> bool:
    return not any(n in key for n in NOT_RESULTS)


def compare(base: dict, head: dict) -> list[tuple[str, float, float, float]]:
    """``(key, base, head, |diff|)`` of every result number that differs or exists on one
    side only (NaN for the missing side), the largest differences first."""
    a, b = _leaves(base), _leaves(head)
    rows = []
    for k in sorted(set(a) | set(b)):
        if not _is_result(k):
            continue
        va, vb = a.get(k, math.nan), b.get(k, math.nan)
        if va == vb or (math.isnan(va) and math.isnan(vb) and k in a and k in b):
            continue
        d = abs(va - vb) if math.isfinite(va) and math.isfinite(vb) else math.inf
        rows.append((k, va, vb, d))
    return sorted(rows, key=lambda r: -r[3])


def _run(checkout: Path, args: list[str], out: Path) -> tuple[dict, float]:
    """Run ``python -m gush3r ARGS`` with ``checkout`` first on the path; the JSON at
    ``out`` and the wall time."""
    env = dict(os.environ, PYTHONPATH=str(checkout), OMP_NUM_THREADS=os.environ.get(
        "OMP_NUM_THREADS", "2"))
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "gush3r", *args], env=env, cwd=checkout,
                          capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"{checkout}: gush3r {' '.join(args)} failed:\n{proc.stderr[-2000:]}")
    return json.loads(out.read_text()), wall


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--base", type=Path, required=True, help="the other checkout")
    ap.add_argument("--head", type=Path, default=Path(__file__).resolve().parent.parent,
                    help="this checkout (default)")
    ap.add_argument("--frames", type=int, default=8, help="depth and speed: frames")
    ap.add_argument("--span", type=int, default=8, help="nvs: window length")
    ap.add_argument("--views", type=int, default=2, help="nvs: input frames")
    ap.add_argument("--size", default="128x96", help="the sequence's WxH")
    ap.add_argument("--jobs", default="nvs,depth,speed,reconstruct")
    ap.add_argument("--show", type=int, default=8, help="differing numbers shown per job")
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="gush3r_ab_"))
    seq_root = tmp / "data"
    subprocess.run([sys.executable, "-m", "gush3r", "synth", "--out", str(seq_root),
                    "--frames", str(max(args.frames, args.span)), "--size", args.size,
                    "--people", "1", "--seed", "3", "--split", "test", "--no-progress"],
                   env=dict(os.environ, PYTHONPATH=str(args.head)), check=True,
                   capture_output=True)
    seq = next(p for p in seq_root.iterdir() if p.is_dir())
    jobs = {
        "nvs": ["eval", "nvs", "--data", str(seq_root), "--prior", "both", "--views",
                str(args.views), "--span", str(args.span), "--windows", "1"],
        "depth": ["eval", "depth", "--data", str(seq_root), "--prior", "both",
                  "--max-frames", str(args.frames)],
        "speed": ["eval", "speed", "--data", str(seq_root), "--prior", "model",
                  "--max-frames", str(args.frames)],
        "reconstruct": ["reconstruct", str(seq / "rgb"), "--max-frames", str(args.frames),
                        "--no-videos", "--no-images", "--no-progress"],
    }
    print(f"base {args.base}\nhead {args.head}\nsequence {seq} ({args.size})\n")
    for name in [j.strip() for j in args.jobs.split(",") if j.strip()]:
        results, walls = {}, {}
        for side, checkout in (("base", args.base), ("head", args.head)):
            out_dir = tmp / f"{name}_{side}"
            if name == "reconstruct":
                cmd = [*jobs[name], "--out", str(out_dir)]
                out = out_dir / "summary.json"
            else:
                out_dir.mkdir()
                out = out_dir / "results.json"
                cmd = [*jobs[name], "--out", str(out)]
            results[side], walls[side] = _run(checkout.resolve(), cmd, out)
        rows = compare(results["base"], results["head"])
        n = len([k for k in _leaves(results["base"]) if _is_result(k)])
        print(f"## {name}: {n} result numbers, {len(rows)} differ; wall base "
              f"{walls['base']:.1f} s, head {walls['head']:.1f} s "
              f"(ratio {walls['head'] / walls['base']:.2f})")
        if rows:
            print("| number | base | head | abs diff |\n|---|---|---|---|")
            for k, va, vb, d in rows[:args.show]:
                print(f"| {k} | {va:.6g} | {vb:.6g} | {d:.3g} |")
        print()


if __name__ == "__main__":
    main()

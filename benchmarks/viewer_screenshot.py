"""How long ``gush3r view --screenshot`` takes for N scene Gaussians: headless Chromium draws
WebGL on the CPU (SwiftShader), so the time to get viser's page drawn grows with N.

For each N a reconstruction of one frame is saved whose scene is :func:`gush3r.procedural.
torus_scene` (N Gaussians; a fine voxel grid keeps them all), or with ``--result DIR`` that
reconstruction is thinned to N (its N most opaque, as the viewer thins); the viewer serves it
with no further thinning, and :meth:`gush3r.viewer.ReconstructionViewer.screenshot_in_browser`
takes the screenshot as the command does. Printed per N:

- ``serve s``: loading the result, posing its people and preparing the splats in Python
  (before the browser starts);
- ``page s``: Chromium started and the page up (canvas and control panel), from the browser's
  start (as the command's ``--timeout`` counts);
- ``drawn s``: the software GPU drew a frame with the Gaussians
  (:func:`gush3r.viewer.browser.webgl_probe`);
- ``total s``: to the written PNG;
- ``Chromium CPU s``: CPU seconds of Chromium's processes (sampled from /proc), which other
  jobs on the machine change less than the wall-clock times: the rate the screenshot's
  default ``SCREENSHOT_MAX_GAUSSIANS`` comes from.

The machine's load average is printed before and after: with other jobs on the same cores the
times grow (2-4x measured on 2 cores). A count whose screenshot times out (``--timeout``)
ends the run: larger ones would too.

Run from the repository root (needs Chromium; 2-3 minutes for the default counts on 2 busy
cores)::

    python benchmarks/viewer_screenshot.py
    python benchmarks/viewer_screenshot.py --counts 25000 100000 400000 --timeout 300
    python benchmarks/viewer_screenshot.py --result recon_out --counts 100000 250000 0
"""

from __future__ import annotations

import argparse
import os
import platform
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def cpu_name() -> str:
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, check=True).stdout
        for line in out.splitlines():
            if line.startswith("Model name"):
                return line.split(":", 1)[1].strip()
    except (OSError, subprocess.CalledProcessError):
        pass
    return platform.processor() or "unknown CPU"


def torus_result(folder: Path, n: int) -> Path:
    """A one-frame reconstruction whose scene is a torus of ``n`` Gaussians, seen from 3.5 m."""
    import torch

    from gush3r.camera import Camera
    from gush3r.procedural import torus_scene
    from gush3r.stream import Reconstruction

    g = torus_scene(n, seed=0)
    rec = Reconstruction(sh_degree=g.sh_degree, voxel_size=1e-4)
    rec.scene_map.merge(g, torch.ones(g.num))
    rec.add_frame(Camera.look_at((0.0, -1.5, -3.2), (0.0, 0.0, 0.0), (0.0, -1.0, 0.0),
                                 fx=300.0, width=320, height=240), [])
    return rec.save(folder)


class DescendantCPU:
    """CPU seconds used by this process's descendants (Chromium's processes) while it runs:
    /proc is sampled every 0.2 s, keeping each process's last reading (a process's CPU time
    after its last sample is missed)."""

    def __init__(self) -> None:
        self.seen: dict[int, float] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def __enter__(self) -> DescendantCPU:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()

    @property
    def seconds(self) -> float:
        return sum(self.seen.values())

    def _run(self) -> None:
        tick = os.sysconf("SC_CLK_TCK")
        me = os.getpid()
        while not self._stop.is_set():
            stats = {}
            for entry in os.listdir("/proc"):
                if entry.isdigit():
                    try:
                        with open(f"/proc/{entry}/stat") as f:
                            fields = f.read().rsplit(")", 1)[1].split()
                    except OSError:
                        continue
                    stats[int(entry)] = (int(fields[1]), (int(fields[11]) + int(fields[12])) / tick)
            for pid, (ppid, cpu) in stats.items():
                p, depth = ppid, 0
                while p not in (0, 1, me) and p in stats and depth < 20:
                    p, depth = stats[p][0], depth + 1
                if p == me and pid != me:
                    self.seen[pid] = cpu
            self._stop.wait(0.2)


def measure(folder: Path, n: int, png: Path, *, width: int, height: int, settle_s: float,
            timeout_s: float) -> dict:
    """One screenshot of ``folder`` with its scene thinned to ``n`` (0: all)."""
    from gush3r.viewer import ReconstructionViewer, ViewerConfig

    t0 = time.monotonic()
    viewer = ReconstructionViewer(folder, ViewerConfig(port=0, max_scene_gaussians=n,
                                                         screenshot_max_gaussians=0))
    viewer.start(screenshot=True)
    row = {"n": viewer.scene_count, "serve": time.monotonic() - t0}
    report: dict = {}
    try:
        with DescendantCPU() as cpu:
            viewer.screenshot_in_browser(png, width=width, height=height, settle_s=settle_s,
                                         timeout_s=timeout_s, report=report)
        row["ok"] = True
    except TimeoutError as exc:
        row["ok"] = False
        row["error"] = str(exc)
    finally:
        viewer.stop()
    row["cpu"] = cpu.seconds
    steps = report.get("steps", {})
    row["page"] = steps.get("waiting for the scene to be drawn")
    row["drawn"] = steps.get("settling")
    row["total"] = report.get("done")
    return row


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--counts", type=int, nargs="+",
                    default=[25_000, 50_000, 100_000, 200_000, 400_000])
    ap.add_argument("--result", metavar="DIR",
                    help="thin this reconstruction folder to each count instead of torus scenes")
    ap.add_argument("--size", default="1024x768", help="page size WxH (the command's)")
    ap.add_argument("--settle", type=float, default=0.5, help="settling seconds (the command's)")
    ap.add_argument("--timeout", type=float, default=300.0, help="seconds per count")
    ap.add_argument("--keep", metavar="DIR", help="keep the screenshots in this folder")
    args = ap.parse_args(argv)
    from gush3r.viewer.browser import find_chromium

    if find_chromium() is None:
        print("no Chromium here: nothing to measure", file=sys.stderr)
        return 1
    width, height = (int(x) for x in args.size.lower().split("x"))
    scene = args.result or "torus_scene(N)"
    print(f"# {cpu_name()}, {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f}; "
          f"{scene}; page {width}x{height}, settle {args.settle:g} s")
    print(f"{'N':>9} {'serve s':>8} {'page s':>7} {'drawn s':>8} {'total s':>8} "
          f"{'Chromium CPU s':>15}")

    def fmt(x, w):
        return f"{x:{w}.1f}" if x is not None else f"{'-':>{w}}"

    with tempfile.TemporaryDirectory(prefix="gush3r-viewer-bench-") as tmp:
        shots = Path(args.keep) if args.keep else Path(tmp)
        shots.mkdir(parents=True, exist_ok=True)
        for n in args.counts:
            if args.result:
                folder, limit = Path(args.result), n
            else:
                folder, limit = torus_result(Path(tmp) / f"torus_{n}", n), 0
            r = measure(folder, limit, shots / f"screenshot_{n}.png", width=width,
                        height=height, settle_s=args.settle, timeout_s=args.timeout)
            print(f"{r['n']:>9} {fmt(r['serve'], 8)} {fmt(r['page'], 7)} "
                  f"{fmt(r['drawn'], 8)} {fmt(r['total'], 8)} {fmt(r['cpu'], 15)}", flush=True)
            if not r["ok"]:
                print(f"# {r['error']}")
                break
    print(f"# load average at the end {os.getloadavg()[0]:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

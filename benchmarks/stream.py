"""Speed and memory of the streaming reconstructor, stage by stage, with a baseline.

Builds a synthetic sequence (``gush3r.data.synth``, Anny people in a room), then streams it
through :class:`~gush3r.stream.StreamingReconstructor` with the ``tiny`` models: by default
the shipped trained prior and decoders (``--weights trained``, what
``StreamingReconstructor.from_pretrained("tiny")`` builds, with its confidence threshold), or
freshly initialised ones (``--weights random``):

- ``--prior oracle`` (default): :class:`~gush3r.stream.OraclePrior`, ground-truth geometry and
  people, tokens from the foundation model (its step is part of the ``prior`` stage);
  ``--prior model``: the foundation model alone (random weights detect arbitrary people);
- per-stage wall time per frame (median over the frames): ``prior``, ``scene decoder``,
  ``filter+merge`` (confidence/human filtering and the voxel merge), ``humans`` (tracking, the
  Human Gaussian Decoder and LBS), ``render`` (the frame's G_t from its own camera);
- the baseline, measured on the same frames' Gaussians: a per-Gaussian Python merge into a
  dict of voxels (what a straightforward implementation of eq. 5 does), against our vectorised
  :meth:`SceneMap.merge`;
- scene Gaussian count, the voxel map's bytes and the process's resident memory at a few frame
  indices;
- the Human Gaussian Decoder's time for 2 people against the number of vertex queries (the
  first V vertices of the canonical body), with the LBS of those Gaussians.

With ``--loop L`` it measures a long stream instead (``--timeline``): an L-frame sequence
streamed back and forth (a room revisited) for ``--frames`` frames, every stage's time, the
map's size and the resident memory at every frame; it prints the per-frame cost at frames
100-200 and over the last 100, its slope (least squares, ms per 1000 frames) and plots
``benchmarks/results/stream_timeline.png``. ``--against REV`` runs the same stream with the
package as it was at git revision REV first (a worktree beside, in a fresh process), then
this one's, and prints both.

Run from the repository root::

    python benchmarks/stream.py --threads 2                  # 40 frames at 128x96, 2 people
    python benchmarks/stream.py --threads 2 --size 256x192 --prior model   # docs/performance.md
    python benchmarks/stream.py --frames 200 --size 256x192
    python benchmarks/stream.py --threads 2 --loop 48 --frames 2000 --no-render --against c504d7a
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import torch

# GUSH3R_BENCH_ROOT: another checkout's package (what --against runs this script with);
# nothing may import gush3r before (benchmarks/foundation.py would put this checkout first)
_ROOT = os.environ.get("GUSH3R_BENCH_ROOT") or str(Path(__file__).resolve().parents[1])
sys.path.insert(0, _ROOT)

from gush3r.allocator import keep_freed_memory  # noqa: E402
from gush3r.eval.speed import SPEED_STAGES, wrap_stream_stages  # noqa: E402
from gush3r.gaussians import Gaussians  # noqa: E402
from gush3r.profiling import StageTimer  # noqa: E402
from gush3r.stream.scene_map import SceneMap, SceneMapConfig, voxel_keys  # noqa: E402

try:
    from gush3r.profiling import current_rss_mb
except ImportError:  # a checkout from before it (--against)
    def current_rss_mb() -> float:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20

if not Path(sys.modules["gush3r"].__file__).resolve().is_relative_to(Path(_ROOT).resolve()):
    raise SystemExit(f"benchmarks/stream.py: gush3r was imported from "
                     f"{sys.modules['gush3r'].__file__}, not from {_ROOT}")


def naive_merge(voxels: dict, g: Gaussians, conf: torch.Tensor, voxel_size: float) -> None:
    """The baseline: one Python iteration per Gaussian, a dict of running sums per voxel."""
    keys = voxel_keys(g.means.double(), voxel_size).tolist()
    means, quats = g.means.tolist(), g.quats.tolist()
    logs = g.scales.log().tolist()
    ops, sh = g.opacities.tolist(), g.sh.reshape(g.num, -1).tolist()
    for i, k in enumerate(keys):
        w = float(conf[i])
        v = voxels.get(k)
        if v is None:
            v = voxels[k] = {"best": -1.0, "center": None, "q_ref": None, "w": 0.0,
                             "q": [0.0] * 4, "ls": [0.0] * 3, "op": 0.0,
                             "sh": [0.0] * len(sh[i])}
        if w > v["best"]:
            v["best"], v["center"], v["q_ref"] = w, means[i], quats[i]
        q = quats[i]
        s = -1.0 if sum(a * b for a, b in zip(q, v["q_ref"], strict=True)) < 0 else 1.0
        v["w"] += w
        v["q"] = [a + s * w * b for a, b in zip(v["q"], q, strict=True)]
        v["ls"] = [a + w * b for a, b in zip(v["ls"], logs[i], strict=True)]
        v["op"] += w * ops[i]
        v["sh"] = [a + w * b for a, b in zip(v["sh"], sh[i], strict=True)]


def plot_memory(memory: list[tuple[int, float, float]], path: Path) -> None:
    """A PNG line plot of process RSS (blue) and the reconstruction's bytes (orange) in MB
    against the frame index, each on its own scale from 0 (PIL only)."""
    from PIL import Image, ImageDraw

    W, H, pad = 720, 360, 40
    img = Image.new("RGB", (W, H), "white")
    d = ImageDraw.Draw(img)
    d.rectangle([pad, pad, W - pad, H - pad], outline="black")
    n = max(f for f, _, _ in memory)
    for col, k, name in (((31, 119, 180), 1, "RSS"), ((255, 127, 14), 2, "reconstruction")):
        top = max(m[k] for m in memory) * 1.1 or 1.0
        pts = [(pad + (W - 2 * pad) * m[0] / n, H - pad - (H - 2 * pad) * m[k] / top)
               for m in memory]
        d.line(pts, fill=col, width=2)
        d.text((pad + 5, pad + 5 + 14 * (k - 1)), f"{name}: max {top / 1.1:.1f} MB", fill=col)
    d.text((W // 2 - 40, H - pad + 10), f"frame (1..{n})", fill="black")
    path.parent.mkdir(parents=True, exist_ok=True)
    img.save(path)


def render_culling(rec, repeats: int = 5) -> None:
    """The last frame rendered from its own camera and from it turned by 90 and 180 degrees
    (most of the map behind it): the whole map exported and rasterised, against the map
    culled to what can reach the image (``Reconstruction.render(cull=True)``), alternating;
    and whether the images are the same."""
    if not hasattr(rec.reconstruction.scene_map, "gaussians_in_view"):
        return
    from gush3r import Camera

    t = len(rec.reconstruction) - 1
    cam = rec.reconstruction.camera(t)
    print(f"\nthe frame's render, the whole map ({len(rec.reconstruction.scene_map)} "
          f"Gaussians) against the culled map (median of {repeats}, s):")
    print("| camera | whole map | culled | speed-up | Gaussians drawn | same image |")
    print("|---|---|---|---|---|---|")
    for yaw in (0, 90, 180):
        import math

        a = math.radians(yaw)
        R = torch.tensor([[math.cos(a), 0, math.sin(a)], [0, 1, 0],
                          [-math.sin(a), 0, math.cos(a)]], dtype=torch.float64)
        turn = torch.eye(4, dtype=torch.float64)
        turn[:3, :3] = R
        c = Camera(cam.K, cam.c2w @ turn, cam.width, cam.height)
        times = {True: [], False: []}
        out = {}
        with torch.no_grad():
            for _ in range(repeats):
                for cull in (False, True):
                    t0 = time.perf_counter()
                    out[cull] = rec.render(c, t, cull=cull)
                    times[cull].append(time.perf_counter() - t0)
            drawn = rec.reconstruction.scene_map.gaussians_in_view(c).num
        same = torch.equal(out[True].rgb, out[False].rgb)
        w, k = statistics.median(times[False]), statistics.median(times[True])
        print(f"| turned {yaw} deg | {w:.4f} | {k:.4f} | {w / k:.2f}x | {drawn} | {same} |")


def human_sweep(hd, body, token_dim: int, people: int = 2, repeats: int = 5,
                compile_: bool = False) -> None:
    """The Human Gaussian Decoder (and LBS of its Gaussians) for ``people`` people against the
    number of vertex queries V (the first V canonical vertices; the full body is the last).
    With the pixel branch the decoder's time includes :meth:`observe` (a 256x192 image, every
    vertex seen). ``compile_``: also the full body under ``torch.compile``, against eager."""
    from gush3r.body.skinning import skin_gaussians

    canon = body.canonical(body.rest_params(1).shape).vertices[0]
    n_all = canon.shape[0]
    rest = body(body.rest_params(1)).vertex_transforms[0]
    img = torch.randn(1, 192, token_dim)
    tok = torch.randn(people, token_dim)
    frame = torch.rand(1, 3, 192, 256)
    print(f"\nHuman Gaussian Decoder, {people} people, against the vertex count (median of "
          f"{repeats}):")
    print("| vertices | decoder (s) | LBS (s) | per 1k vertices (ms) |")
    print("|---|---|---|---|")
    for v in sorted({1000, 2500, 5000, n_all // 2, n_all}):
        verts = canon[:v].expand(people, -1, -1).contiguous()
        mem = hd.initial_memory(people)
        dec, lbs = [], []
        for _ in range(repeats):
            with torch.no_grad():
                t = time.perf_counter()
                app = None
                if hd.cfg.pixels:
                    uv = torch.rand(people, v, 2) * torch.tensor([256.0, 192.0])
                    app = hd.observe(frame, uv, torch.ones(people, v), None)
                out = hd(img, tok, verts, mem, app)
                dec.append(time.perf_counter() - t)
                t = time.perf_counter()
                for g in out.gaussians:
                    skin_gaussians(g, rest[:v])
                lbs.append(time.perf_counter() - t)
        d, s = statistics.median(dec), statistics.median(lbs)
        print(f"| {v} | {d:.4f} | {s:.4f} | {1000 * (d + s) / v:.3f} |")
    if compile_:
        # the same decoder under torch.compile (inductor, CPU), the full body, against eager
        verts = canon.expand(people, -1, -1).contiguous()
        mem = hd.initial_memory(people)
        with torch.no_grad():
            app = None
            if hd.cfg.pixels:
                uv = torch.rand(people, n_all, 2) * torch.tensor([256.0, 192.0])
                app = hd.observe(frame, uv, torch.ones(people, n_all), None)
            t = time.perf_counter()
            hc = torch.compile(hd)
            want = hd(img, tok, verts, mem, app).gaussians[0].sh
            got = hc(img, tok, verts, mem, app).gaussians[0].sh
            first = time.perf_counter() - t
            times = {"eager": [], "compiled": []}
            for _ in range(repeats):
                for name, fn in (("eager", hd), ("compiled", hc)):
                    t = time.perf_counter()
                    fn(img, tok, verts, mem, app)
                    times[name].append(time.perf_counter() - t)
        e, c = statistics.median(times["eager"]), statistics.median(times["compiled"])
        print(f"\ntorch.compile of the decoder ({n_all} vertices, {people} people, alternating): "
              f"eager {e:.4f} s, compiled {c:.4f} s ({e / c:.2f}x), first call with the "
              f"compile {first:.1f} s, largest colour difference {(want - got).abs().max():.1e}")


def pingpong(i: int, n: int) -> int:
    """Frame ``i`` of a stream that walks an ``n``-frame sequence forth and back."""
    if n < 2:
        return 0
    k = i % (2 * n - 2)
    return k if k < n else 2 * n - 2 - k


class LoopedOracle:
    """The oracle prior over a sequence walked forth and back: frame ``i`` of the stream is
    frame :func:`pingpong` ``(i, len)`` of the sequence (the oracle itself streams in
    increasing order only)."""

    def __init__(self, oracle) -> None:
        self.oracle = oracle

    def __getattr__(self, name):  # init_state, body_model, body_params, ...: the oracle's
        return getattr(self.oracle, name)

    def step(self, index, state):
        j = pingpong(int(index), len(self.oracle.sequence))
        prior, new = self.oracle.step(j, dataclasses.replace(state, frame=j))
        return prior, new


GARDEN = Path(__file__).resolve().parents[2] / "shared" / "data" / "gsplat-garden" / \
    "test_garden.npz"


def garden_clip(n: int, width: int, height: int) -> list:
    """``n`` frames (uint8 ``(H, W, 3)``) of a real captured scene: the 138,766 coloured points
    of Mip-NeRF 360's "garden" (``../shared/data``, gsplat's test asset) rendered as small
    Gaussians from its first camera swung by up to 15 degrees about the scene's centre: a
    clip out of the synthetic training domain, where the tiny prior is inconsistent from
    frame to frame as on a real video."""
    import math

    import numpy as np

    from gush3r import Camera, Gaussians
    from gush3r.render import rasterize
    from gush3r.sh import rgb_to_sh

    if not GARDEN.is_file():
        raise SystemExit(f"--clip garden needs {GARDEN} (the repository's ../shared/data)")
    z = np.load(GARDEN)
    means = torch.from_numpy(z["means3d"]).float()
    rgb = torch.from_numpy(z["colors"]).float() / 255
    N = means.shape[0]
    g = Gaussians(means=means, quats=torch.tensor([[1.0, 0, 0, 0]]).expand(N, 4).contiguous(),
                  scales=torch.full((N, 3), 0.02), opacities=torch.full((N,), 0.95),
                  sh=rgb_to_sh(rgb)[:, None, :])
    view = torch.from_numpy(z["viewmats"][0]).double()
    K = torch.from_numpy(z["Ks"][0]).double()
    s = width / float(z["width"])
    K = K * torch.tensor([[s], [height / float(z["height"])], [1.0]], dtype=torch.float64)
    c2w = torch.linalg.inv(view)
    centre = means.double().median(0).values
    frames = []
    for i in range(n):
        a = math.radians(15.0 * math.sin(2 * math.pi * i / max(n, 1)))
        R = torch.tensor([[math.cos(a), 0, math.sin(a)], [0, 1, 0],
                          [-math.sin(a), 0, math.cos(a)]], dtype=torch.float64)
        turn = torch.eye(4, dtype=torch.float64)
        turn[:3, :3] = R
        turn[:3, 3] = centre - R @ centre
        cam = Camera(K, turn @ c2w, width, height)
        with torch.no_grad():
            out = rasterize(g, cam, sh_degree=0, background=(0.5, 0.5, 0.5), mode="rgb")
        frames.append((out.rgb.clamp(0, 1) * 255).round().byte().numpy())
    return frames


def timeline(args) -> dict:
    """The long stream of ``--loop``: per frame, each stage's seconds, the map's size and
    the process's resident memory (whichever gush3r is on the path)."""
    import gush3r
    from gush3r.body import AnnyBody
    from gush3r.data.sequence import Sequence
    from gush3r.data.synth import generate_sequence
    from gush3r.decoders.weights import shipped_decoders_path
    from gush3r.stream import StreamingReconstructor
    from gush3r.stream.model import ModelSpec, load_model

    if args.threads:
        torch.set_num_threads(args.threads)
    if args.keep_freed_memory:  # off by default here: the resident memory a user's run has
        keep_freed_memory()
    W, H = (int(x) for x in args.size.lower().split("x"))
    body = AnnyBody()
    tmp = tempfile.TemporaryDirectory(prefix="gush3r_bench_timeline_")
    cache = Path(args.cache) if args.cache else Path(tmp.name)
    clip = garden_clip(args.loop, W, H) if args.clip == "garden" else None
    if clip is not None and args.prior != "model":
        raise SystemExit("--clip garden streams RGB frames: it needs --prior model")
    seq = Sequence(generate_sequence(cache / f"loop_{args.loop}_{W}x{H}_{args.seed}",
                                     args.loop, W, H, args.seed,
                                     people=(args.people, args.people), body=body,
                                     scene_kind="room"))
    spec = ModelSpec(prior="tiny", oracle=args.prior == "oracle", image_size=max(W, H),
                     decoders=str(shipped_decoders_path("tiny")))
    model = load_model(spec, body_model=body)
    prior = model.prior_for(seq)
    if args.prior == "oracle":
        prior = LoopedOracle(prior)
    config = model.config
    overrides = {"voxel_size": args.voxel} if args.voxel else {}
    for name, value in (("scene_unconfirmed_after", args.drop_unconfirmed),
                        ("scene_max_gaussians", args.max_scene_gaussians)):
        if value is not None:
            if not hasattr(config, name):
                raise SystemExit(f"this revision's reconstructor has no {name}")
            overrides[name] = value
    out_dir = Path(tmp.name) / "result" if args.save_every else None
    rec = StreamingReconstructor.from_model(model, prior, config=replace(config, **overrides),
                                            out=out_dir, save_every=args.save_every)
    st = StageTimer()
    wrap_stream_stages(st, rec)
    rows = []
    t_all = time.perf_counter()
    for i in range(args.frames):
        frame = i if args.prior == "oracle" else \
            clip[pingpong(i, args.loop)] if clip is not None else \
            seq.read_rgb(pingpong(i, args.loop))
        with st.frame() as times:
            r = rec.step(frame)
            if args.render:
                t2 = time.perf_counter()
                with torch.no_grad():
                    rec.render(r.camera, i)
                times["render"] = time.perf_counter() - t2
        rows.append(dict(st.times) | {"scene": len(rec.reconstruction.scene_map),
                                       "rss_mb": current_rss_mb()})
        if (i + 1) % 100 == 0:
            print(f"  frame {i + 1}: {rows[-1]['total']:.3f} s, {rows[-1]['scene']} scene "
                  f"Gaussians, {rows[-1]['rss_mb']:.0f} MB", flush=True)
    tmp.cleanup()
    return {"package": str(Path(gush3r.__file__).parent), "frames": rows,
            "wall_s": time.perf_counter() - t_all, "threads": torch.get_num_threads()}


def slope_ms_per_1000(y: list[float], start: int = 100) -> float:
    """Least-squares slope of ``y`` (seconds) against the frame index from ``start`` on, in
    milliseconds per 1000 frames."""
    pts = list(enumerate(y))[start:]
    if len(pts) < 2:
        return float("nan")
    mx = statistics.fmean(i for i, _ in pts)
    my = statistics.fmean(v for _, v in pts)
    num = sum((i - mx) * (v - my) for i, v in pts)
    den = sum((i - mx) ** 2 for i, _ in pts)
    return 1e6 * num / den


def summarise(name: str, res: dict) -> list[str]:
    """Table rows of a timeline: stage means at frames 100-200 and over the last 100."""
    rows = res["frames"]
    n = len(rows)
    a0, a1 = (100, 200) if n >= 300 else (n // 4, n // 2)
    stages = [s for s in SPEED_STAGES if any(s in r for r in rows)]
    out = []
    for s in stages:
        y = [r.get(s, 0.0) for r in rows]
        early = statistics.fmean(y[a0:a1])
        late = statistics.fmean(y[-100:] if n >= 300 else y[-(n // 4):])
        w0, w1 = y[a0:a1], (y[-100:] if n >= 300 else y[-(n // 4):])
        med = f"{1000 * statistics.median(w0):.1f} / {1000 * statistics.median(w1):.1f}"
        out.append(f"| {name} | {s} | {1000 * early:.1f} | {1000 * late:.1f} | "
                   f"{100 * (late / early - 1) if early else 0:+.1f} % | "
                   f"{slope_ms_per_1000(y, a0):+.2f} | {med} |")
    sc = [r["scene"] for r in rows]
    rss = [r["rss_mb"] for r in rows]
    out.append(f"| {name} | scene Gaussians | {sc[a0]} | {sc[-1]} | "
               f"{100 * (sc[-1] / max(sc[a0], 1) - 1):+.1f} % | | |")
    out.append(f"| {name} | RSS MB | {rss[a0]:.0f} | {rss[-1]:.0f} | "
               f"{100 * (rss[-1] / rss[a0] - 1):+.1f} % | | max {max(rss[a0:]):.0f} |")
    return out


def plot_timeline(runs: list[tuple[str, dict]], path: Path, window: int = 25) -> None:
    """Seconds per frame (running median over ``window`` frames) of each stage against the
    frame index, and the resident memory (grey, its own scale), one panel per run (PIL)."""
    from PIL import Image, ImageDraw

    colours = {"total": (0, 0, 0), "prior": (31, 119, 180), "scene decoder": (255, 127, 14),
               "filter+merge": (44, 160, 44), "humans": (214, 39, 40), "render": (148, 103, 189)}
    W, H, pad = 900, 300, 45

    def smooth(y: list[float]) -> list[float]:
        return [statistics.median(y[max(0, i - window + 1):i + 1]) for i in range(len(y))]

    img = Image.new("RGB", (W, H * len(runs)), "white")
    d = ImageDraw.Draw(img)
    top = max(max(smooth([f.get("total", 0.0) for f in r["frames"]])) for _, r in runs) * 1.15
    mem_top = max(max(f["rss_mb"] for f in r["frames"]) for _, r in runs) * 1.05
    for k, (name, res) in enumerate(runs):
        rows = res["frames"]
        n = len(rows)
        y0 = k * H

        def xy(i: int, v: float, scale: float) -> tuple[float, float]:
            return (pad + (W - 2 * pad) * i / max(n - 1, 1),  # noqa: B023
                    y0 + H - pad - (H - 2 * pad) * min(v / scale, 1.0))  # noqa: B023

        d.rectangle([pad, y0 + pad, W - pad, y0 + H - pad], outline="black")
        d.text((pad + 5, y0 + 8), f"{name}: s/frame against the frame index (1..{n}), running "
                                  f"median of {window}; top {top:.2f} s; RSS (grey) top "
                                  f"{mem_top:.0f} MB", fill="black")
        d.line([xy(i, f["rss_mb"], mem_top) for i, f in enumerate(rows)], fill=(160, 160, 160),
               width=1)
        for j, (stage, col) in enumerate(colours.items()):
            if not any(stage in r for r in rows):
                continue
            sm = smooth([r.get(stage, 0.0) for r in rows])
            d.line([xy(i, v, top) for i, v in enumerate(sm)], fill=col,
                   width=2 if stage == "total" else 1)
            d.text((W - pad - 110, y0 + pad + 5 + 13 * j), stage, fill=col)
    path.parent.mkdir(parents=True, exist_ok=True)
    img.save(path)


def run_timeline(args) -> int:
    """``--loop``: this checkout's long stream (and, with ``--against``, REV's before it)."""
    if args.json:  # a child process: one run, its result to the file
        Path(args.json).write_text(json.dumps(timeline(args)))
        return 0
    here = Path(__file__).resolve()
    root = here.parents[1]
    child = list(sys.argv[1:])
    if "--against" in child:
        i = child.index("--against")
        del child[i:i + 2]
    runs = []
    tmp = tempfile.TemporaryDirectory(prefix="gush3r_bench_against_")
    cache = args.cache or str(Path(tmp.name) / "data")
    targets: list[tuple[str, str | None]] = [("now", None)]
    if args.against:
        tree = Path(tmp.name) / "tree"
        subprocess.run(["git", "-C", str(root), "worktree", "add", "--detach", str(tree),
                        args.against], check=True, capture_output=True)
        targets.insert(0, (args.against, str(tree)))
    try:
        for name, pkg in targets:
            out = Path(tmp.name) / f"{len(runs)}.json"
            env = dict(os.environ)
            if pkg is not None:
                env["GUSH3R_BENCH_ROOT"] = pkg
            print(f"{name}: {args.frames} frames ...", flush=True)
            subprocess.run([sys.executable, str(here), *child, "--json", str(out),
                            "--cache", cache], check=True, env=env)
            runs.append((name, json.loads(out.read_text())))
    finally:
        if args.against:
            subprocess.run(["git", "-C", str(root), "worktree", "remove", "--force",
                            str(Path(tmp.name) / "tree")], capture_output=True)
        tmp.cleanup()
    n = args.frames
    what = "room" if args.clip == "synthetic" else "garden clip"
    print(f"\n{n} frames of a {args.loop}-frame {what} walked forth and back, {args.size}, "
          f"prior {args.prior}, render {'on' if args.render else 'off'}, "
          f"{runs[-1][1]['threads']} threads (ms per frame, means):")
    early = "frames 100-200" if n >= 300 else f"frames {n // 4}-{n // 2}"
    late = "last 100" if n >= 300 else f"last {n // 4}"
    print(f"| revision | stage | {early} (mean) | {late} (mean) | change | slope (ms / 1000 "
          f"frames) | medians |")
    print("|---|---|---|---|---|---|---|")
    for name, res in runs:
        for line in summarise(name, res):
            print(line)
    plot = here.parent / "results" / "stream_timeline.png"
    plot_timeline(runs, plot)
    plot.with_suffix(".json").write_text(json.dumps({"argv": sys.argv[1:], "runs": runs}))
    print(f"\nper-stage time against the frame index: {plot}")
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--size", default="128x96")
    ap.add_argument("--people", type=int, default=2)
    ap.add_argument("--prior", choices=("oracle", "model"), default="oracle")
    ap.add_argument("--weights", choices=("trained", "random"), default="trained",
                    help="the shipped tiny prior and decoders, or random ones")
    ap.add_argument("--prior-weights", type=Path, default=None,
                    help="with --weights trained: this prior file instead of the shipped one "
                         "(e.g. an earlier prior-tiny.safetensors, for a before/after in one "
                         "run)")
    ap.add_argument("--voxel", type=float, default=None,
                    help="voxel size in metres (default: the reconstructor's, 0.01)")
    ap.add_argument("--baseline-frames", type=int, default=5)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--seed", type=int, default=5)
    ap.add_argument("--save-every", type=int, default=None,
                    help="save the result every N frames into a temporary folder (0: never; "
                         "frames then stay in memory; default 20, with --loop 0)")
    ap.add_argument("--loop", type=int, default=0,
                    help="the long-stream mode: an L-frame sequence walked forth and back for "
                         "--frames frames (see the module docstring)")
    ap.add_argument("--clip", choices=("synthetic", "garden"), default="synthetic",
                    help="--loop mode: the generated room, or a clip rendered from the real "
                         "garden points of ../shared/data (with --prior model)")
    ap.add_argument("--render", action=argparse.BooleanOptionalAction, default=True,
                    help="render each frame from its own camera (--loop mode)")
    ap.add_argument("--against", default=None, metavar="REV",
                    help="--loop mode: first run the same stream with the package at git "
                         "revision REV (a worktree beside)")
    ap.add_argument("--drop-unconfirmed", type=int, default=None,
                    help="--loop mode: the reconstructor's scene_unconfirmed_after")
    ap.add_argument("--max-scene-gaussians", type=int, default=None,
                    help="--loop mode: the reconstructor's scene_max_gaussians")
    ap.add_argument("--compile", action="store_true",
                    help="also time the Human Gaussian Decoder under torch.compile")
    ap.add_argument("--keep-freed-memory", action="store_true",
                    help="--loop mode: tune glibc malloc to keep freed blocks (as the short "
                         "mode always does; the resident memory then holds up to 1 GB freed)")
    ap.add_argument("--json", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--cache", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.loop:
        if args.save_every is None:
            args.save_every = 0
        return run_timeline(args)
    if args.save_every is None:
        args.save_every = 20
    if args.voxel is None:
        from gush3r.stream.config import ReconstructorConfig

        args.voxel = ReconstructorConfig().voxel_size
    if args.threads:
        torch.set_num_threads(args.threads)
    keep_freed_memory()
    W, H = (int(x) for x in args.size.lower().split("x"))

    from gush3r.body import AnnyBody
    from gush3r.data.sequence import Sequence
    from gush3r.data.synth import generate_sequence
    from gush3r.stream import StreamingReconstructor
    from gush3r.stream.model import DECODERS_FRESH, ModelSpec, load_model

    body = AnnyBody()
    tmp = tempfile.TemporaryDirectory(prefix="gush3r_bench_stream_")
    t0 = time.perf_counter()
    seq = Sequence(generate_sequence(Path(tmp.name) / "seq", args.frames, W, H, args.seed,
                                     people=(args.people, args.people), body=body,
                                     scene_kind="room"))
    print(f"sequence: {args.frames} frames {W}x{H}, {args.people} people "
          f"({time.perf_counter() - t0:.1f} s to generate); {torch.get_num_threads()} threads")
    from gush3r.decoders.weights import shipped_decoders_path

    trained = args.weights == "trained" and shipped_decoders_path("tiny").is_file()
    if args.weights == "trained" and not trained:
        print("no shipped decoders in this checkout: random weights")
    # trained: the shipped prior (or the given one) and tiny's decoders; random: the tiny
    # preset's seeded weights and fresh decoders (seed 0)
    spec = ModelSpec(prior=(args.prior_weights or "tiny") if trained else "tiny",
                     oracle=args.prior == "oracle",
                     image_size=max(W, H), pretrained=trained, seed=0,
                     decoders=str(shipped_decoders_path("tiny")) if trained else DECODERS_FRESH)
    model = load_model(spec, body_model=body)
    sd = model.scene_decoder
    print(f"weights: {'trained (shipped)' if trained else 'random'}"
          f"{'' if args.prior_weights is None else f', prior {args.prior_weights}'}; "
          f"prior: {args.prior}")
    prior = model.prior_for(seq)
    out_dir = Path(tmp.name) / "result" if args.save_every else None
    rec = StreamingReconstructor.from_model(
        model, prior, config=replace(model.config, voxel_size=args.voxel), out=out_dir,
        save_every=args.save_every)
    st = StageTimer()
    wrap_stream_stages(st, rec)
    per_frame: list[dict[str, float]] = []
    marks = sorted({1, 5, args.frames // 4, args.frames // 2, args.frames})
    rows, merged, memory = [], [], []
    for i in range(args.frames):
        frame = i if args.prior == "oracle" else seq.read_rgb(i)
        with st.frame() as times:
            r = rec.step(frame)
            t2 = time.perf_counter()
            with torch.no_grad():
                r_out = rec.render(r.camera, i)  # noqa: F841
            times["render"] = time.perf_counter() - t2
        per_frame.append(dict(st.times))
        memory.append((i + 1, current_rss_mb(), rec.reconstruction.nbytes() / 2**20))
        if i < args.baseline_frames:
            keep = rec.decoder.scene_keep(r.prior, r.camera)
            pix = sd(r.prior)
            merged.append((pix.select(keep).detach(), r.prior.conf_world[0][keep]))
        if i + 1 in marks:
            rows.append((i + 1, r.scene.num, rec.reconstruction.scene_map.nbytes() / 2**20,
                         rec.reconstruction.nbytes() / 2**20, current_rss_mb(), len(r.humans)))
    # rescan the merge's share of "filter+merge" on the saved frames, ours vs the baseline
    ours_t, base_t = [], []
    m = SceneMap(SceneMapConfig(args.voxel), sd.cfg.sh_degree)
    voxels: dict = {}
    for g, c in merged:
        t = time.perf_counter()
        m.merge(g, c)
        ours_t.append(time.perf_counter() - t)
        t = time.perf_counter()
        naive_merge(voxels, g, c, args.voxel)
        base_t.append(time.perf_counter() - t)
    assert len(voxels) == len(m)
    names = list(SPEED_STAGES)
    med = {n: statistics.median(f.get(n, 0.0) for f in per_frame[1:] or per_frame) for n in names}
    print("\nper frame (median, s):")
    print("| " + " | ".join(names) + " | fps |")
    print("|" + "---|" * (len(names) + 1))
    print("| " + " | ".join(f"{med[n]:.4f}" for n in names) + f" | {1 / med['total']:.2f} |")
    print(f"\nvoxel merge of {len(merged)} frames' Gaussians "
          f"({sum(g.num for g, _ in merged)} in all):")
    print("| ours (s/frame) | per-Gaussian Python baseline (s/frame) | speed-up |")
    print("|---|---|---|")
    o, b = statistics.median(ours_t), statistics.median(base_t)
    print(f"| {o:.5f} | {b:.4f} | {b / o:.0f}x |")
    print("\nscene size and memory against the frame index:")
    print("| frame | scene Gaussians | map MB | reconstruction MB | process RSS MB | people |")
    print("|---|---|---|---|---|---|")
    for f, n, mb, rb, rss, k in rows:
        print(f"| {f} | {n} | {mb:.2f} | {rb:.2f} | {rss:.0f} | {k} |")
    render_culling(rec)
    human_sweep(model.human_decoder, body, model.prior.cfg.dec_dim, compile_=args.compile)
    plot = Path(__file__).resolve().parent / "results" / "stream_memory.png"
    plot_memory(memory, plot)
    print(f"\nmemory against the frame index: {plot}"
          + (f" (saving every {args.save_every} frames)" if args.save_every else
             " (no --save-every: frames stay in memory)"))
    tmp.cleanup()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

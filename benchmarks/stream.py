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

Run from the repository root::

    python benchmarks/stream.py --threads 2                  # 40 frames at 128x96, 2 people
    python benchmarks/stream.py --threads 2 --size 256x192 --prior model   # docs/performance.md
    python benchmarks/stream.py --frames 200 --size 256x192
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from foundation import current_rss_mb  # noqa: E402  (benchmarks/foundation.py)

from gush3r.allocator import keep_freed_memory  # noqa: E402
from gush3r.eval.speed import SPEED_STAGES, wrap_stream_stages  # noqa: E402
from gush3r.gaussians import Gaussians  # noqa: E402
from gush3r.profiling import StageTimer  # noqa: E402
from gush3r.stream.scene_map import SceneMap, SceneMapConfig, voxel_keys  # noqa: E402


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


def human_sweep(hd, body, token_dim: int, people: int = 2, repeats: int = 5) -> None:
    """The Human Gaussian Decoder (and LBS of its Gaussians) for ``people`` people against the
    number of vertex queries V (the first V canonical vertices; the full body is the last).
    With the pixel branch the decoder's time includes :meth:`observe` (a 256x192 image, every
    vertex seen)."""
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
    ap.add_argument("--save-every", type=int, default=20,
                    help="save the result every N frames into a temporary folder (0: never; "
                         "frames then stay in memory)")
    args = ap.parse_args(argv)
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
    human_sweep(model.human_decoder, body, model.prior.cfg.dec_dim)
    plot = Path(__file__).resolve().parent / "results" / "stream_memory.png"
    plot_memory(memory, plot)
    print(f"\nmemory against the frame index: {plot}"
          + (f" (saving every {args.save_every} frames)" if args.save_every else
             " (no --save-every: frames stay in memory)"))
    tmp.cleanup()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Speed and memory of the foundation model's streaming step, with a baseline from the same run.

For each preset (random weights, seed 0) on the chosen device:

- ``s/frame``: median wall time of ``Human3R.step`` over ``--frames`` frames after one warm-up
  frame, TTT3R on, of a synthetic moving image at the preset's size (``tiny`` 256x192,
  released presets 512x288);
- per-stage times of one frame: CUT3R encoder, DINOv2 branch, decoders, pose memory, dense
  heads (pointmaps, colour, pose), the rest (detection, fusion, body head, tracking, focal);
- the baseline: ``floor``, the time the same number of floating-point operations (counted by
  ``torch.utils.flop_counter`` over one step: matmuls, convolutions, attention) takes as one big
  float32 matrix product measured in the same run (``--gemm`` size). ``s/frame / floor`` says how
  close to the machine's matmul speed the step runs; it is the ratio to compare across
  machines, since wall times on shared machines drift;
- ``upstream-style``: the same model and weights run the way the official code computes them
  (the TTT3R state blocks with an explicit softmax attention to get the logits, RoPE tables
  recomputed in every attention call, DPT fusion blocks upsampling before their 1x1 conv,
  contiguous convolution layout), timed in the same run; ``speed-up`` is its time over ours.
  It isolates what our choices buy; it is not the official code (which also loops over a
  video held in memory);
- ``peak MB``: peak resident memory of the process (CPU) or peak allocated (CUDA) while
  streaming;
- glibc malloc keeps freed blocks (:func:`gush3r.allocator.keep_freed_memory`) unless
  ``--no-malloc-tuning``;
- humans: random weights detect an arbitrary number of people, so ``--humans K`` (default 2)
  replaces the detection scores by K fixed peaks (the rest of the human branch runs normally).

``--stream N`` (default 200, ``tiny`` only unless ``--stream-all``) also streams N frames and
prints the resident memory and the state's size at a few frame indices: flat means memory per
step does not grow with the frames seen.

Run from the repository root::

    python benchmarks/foundation.py --threads 2                    # tiny and 672S on CPU
    python benchmarks/foundation.py --presets tiny --stream 200
    python benchmarks/foundation.py --device cuda --presets 672S 896L
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import gush3r.foundation.network as network_module  # noqa: E402
from gush3r.allocator import keep_freed_memory  # noqa: E402
from gush3r.foundation import Human3R, StreamConfig  # noqa: E402
from gush3r.foundation.presets import PRESET_IMAGE_SIZE  # noqa: E402
from gush3r.profiling import StageTimer, current_rss_mb  # noqa: E402

SIZES = {"tiny": (192, 256)}
DEFAULT_SIZE = (288, 512)


def rss_mb() -> float:
    """Peak resident set size of this process so far (MB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def frames(n: int, hw: tuple[int, int], seed: int = 0) -> list[np.ndarray]:
    """A textured image panning right by 4 px per frame."""
    rng = np.random.default_rng(seed)
    H, W = hw
    base = rng.integers(0, 256, (H, W + 4 * n, 3), dtype=np.uint8)
    return [np.ascontiguousarray(base[:, 4 * i:4 * i + W]) for i in range(n)]


def inject_humans(model: Human3R, k: int) -> None:
    """Replace the detection scores by k separated peaks (random weights detect at random)."""
    n = model.cfg.dino_grid
    cells = [(r, c) for r in range(1, n - 1, 3) for c in range(1, n - 1, 3)][:k]
    detect = model.downstream_head.detect

    def fixed(tokens):
        s = detect(tokens) * 0 + 0.01
        for r, c in cells:
            s[:, r * n + c] = 0.9
        return s

    model.downstream_head.detect = fixed


def gemm_rate(device: torch.device, size: int) -> float:
    """FLOP/s of one float32 ``size^3`` matrix product (median of 5)."""
    a = torch.randn(size, size, device=device)
    b = torch.randn(size, size, device=device)
    ts = []
    for _ in range(6):
        sync(device)
        t = time.perf_counter()
        a @ b
        sync(device)
        ts.append(time.perf_counter() - t)
    return 2 * size ** 3 / statistics.median(ts[1:])


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def count_flops(model: Human3R, frame, state) -> float:
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as fc:
        model.step(frame, state)
    return float(fc.get_total_flops())


def time_model_stages(model: Human3R, device: torch.device) -> StageTimer:
    """A :class:`~gush3r.profiling.StageTimer` on the model's stages (its bound methods and
    ``run_decoders`` of :mod:`gush3r.foundation.network`), synchronising a CUDA device around
    each call and leaving the CUDA peak counter to the caller (``peak MB`` is over the
    whole stream)."""
    timer = StageTimer(cuda=device.type == "cuda", peak_memory=False)
    timer.wrap(model, "encode", "encoder")
    timer.wrap(model, "encode_human", "DINOv2 branch")
    timer.wrap(model.downstream_head, "dense", "dense heads")
    timer.wrap(model.pose_retriever, "write", "pose memory")
    timer.wrap(model.pose_retriever, "read", "pose memory")
    timer.wrap(network_module, "run_decoders", "decoders")
    return timer


class UpstreamStyle:
    """Patch a model (and the classes it uses) to compute as the official code does."""

    def __init__(self, model: Human3R) -> None:
        from gush3r.foundation import rope as rope_module
        from gush3r.foundation.heads import dpt as dpt_module

        self.model = model
        self.patched = []

        def no_cache(rope_self, positions, head_dim, dtype):
            return rope_module.rope_tables(positions, head_dim, rope_self.base, rope_self.f0,
                                           dtype)

        def upsample_then_conv(block, x, skip=None):
            out = x if skip is None else x + block.resConfUnit1(skip)
            out = block.resConfUnit2(out)
            out = torch.nn.functional.interpolate(out, scale_factor=2, mode="bilinear",
                                                  align_corners=True)
            return block.out_conv(out)

        forward_frame = model.forward_frame

        def explicit_logits(*a, **k):
            k["full_logits"] = bool(k.get("use_ttt3r", True))
            return forward_frame(*a, **k)

        self._swap(rope_module.RoPE2D, "_tables", no_cache)
        self._swap(dpt_module.FeatureFusionBlock, "forward", upsample_then_conv)
        model.forward_frame = explicit_logits
        for head in (model.downstream_head.dpt_self, model.downstream_head.dpt_cross,
                     model.downstream_head.dpt_rgb):
            head.to(memory_format=torch.contiguous_format)
        self._dpt_forward = dpt_module.DPTHead.forward

        def contiguous_dpt(head, layers, image_size, return_features=False):
            H, W = image_size
            h, w = H // head.patch_size, W // head.patch_size
            maps = [head.act_postprocess[i](t.transpose(1, 2).reshape(t.shape[0], -1, h, w))
                    for i, t in enumerate(layers)]
            maps = [head.scratch.layer_rn[i](m) for i, m in enumerate(maps)]
            sc = head.scratch
            p4 = sc.refinenet4(maps[3])[:, :, : maps[2].shape[2], : maps[2].shape[3]]
            p1 = sc.refinenet1(sc.refinenet2(sc.refinenet3(p4, maps[2]), maps[1]), maps[0])
            out = head.head(p1)
            return (out, p1) if return_features else out

        self._swap(dpt_module.DPTHead, "forward", contiguous_dpt)

    def _swap(self, cls, name, fn) -> None:
        self.patched.append((cls, name, getattr(cls, name)))
        setattr(cls, name, fn)

    def restore(self) -> None:
        for cls, name, fn in reversed(self.patched):
            setattr(cls, name, fn)
        del self.model.forward_frame
        for head in (self.model.downstream_head.dpt_self, self.model.downstream_head.dpt_cross,
                     self.model.downstream_head.dpt_rgb):
            head.to(memory_format=torch.channels_last)


def time_steps(model: Human3R, prepared, state, device) -> tuple[list[float], object, object]:
    times, prior = [], None
    for p in prepared:
        sync(device)
        t = time.perf_counter()
        prior, state = model.step(p, state)
        sync(device)
        times.append(time.perf_counter() - t)
    return times, prior, state


def bench_preset(name: str, args, device: torch.device, rate: float) -> dict:
    hw = SIZES.get(name, DEFAULT_SIZE)
    stream = StreamConfig(image_size=PRESET_IMAGE_SIZE.get(name, max(hw)))
    t0 = time.perf_counter()
    model = Human3R.from_preset(name, stream).to(device)
    build_s = time.perf_counter() - t0
    if args.humans >= 0:
        inject_humans(model, args.humans)
    fr = frames(args.frames + 2, hw)
    prepared = [model.prepare(f) for f in fr]
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats()
    state = model.init_state()
    prior, state = model.step(prepared[0], state)  # warm-up
    flops = count_flops(model, prepared[1], state)
    start = state
    # ours and the upstream-style variant alternate frame by frame, so drifts of a shared
    # machine hit both alike
    times, base_times = [], []
    for p in prepared[1:args.frames + 1]:
        t1, prior, state = time_steps(model, [p], state, device)
        if args.baseline:
            up = UpstreamStyle(model)
            try:
                t2, _, _ = time_steps(model, [p], start, device)
            finally:
                up.restore()
            base_times += t2
        times += t1
    timer = time_model_stages(model, device)
    sync(device)
    t = time.perf_counter()
    model.step(prepared[-1], state)
    sync(device)
    total_one = time.perf_counter() - t
    timer.restore()
    stages = dict(timer.times)
    stages["rest"] = max(0.0, total_one - sum(stages.values()))
    peak = (torch.cuda.max_memory_allocated() / 2**20 if device.type == "cuda" else rss_mb())
    spf = statistics.median(times)
    floor = flops / rate
    base = statistics.median(base_times) if base_times else float("nan")
    return {"preset": name, "upstream_style_s": base, "speedup": base / spf,
            "size": f"{hw[1]}x{hw[0]}", "humans": len(prior.humans),
            "params_M": sum(p.numel() for p in model.parameters()) / 1e6,
            "build_s": build_s, "s_per_frame": spf, "fps": 1 / spf, "gflop": flops / 1e9,
            "floor_s": floor, "ratio_to_floor": spf / floor, "peak_mb": peak,
            "stages_s": stages}


def stream_memory(name: str, n: int, device: torch.device, humans: int) -> list[dict]:
    hw = SIZES.get(name, DEFAULT_SIZE)
    model = Human3R.from_preset(name, StreamConfig(image_size=PRESET_IMAGE_SIZE.get(name, 512))
                                ).to(device)
    if humans >= 0:
        inject_humans(model, humans)
    marks = sorted({1, 10, n // 4, n // 2, (3 * n) // 4, n})
    rows, state = [], None
    fr = frames(n, hw, seed=1)
    for i, f in enumerate(fr, 1):
        _, state = model.step(f, state)
        if i in marks:
            mem = (torch.cuda.memory_allocated() / 2**20 if device.type == "cuda"
                   else current_rss_mb())
            rows.append({"frame": i, "memory_mb": mem, "state_kb": state.nbytes() / 1024})
    return rows


def bench_precision(name: str, args, device: torch.device) -> dict:
    """float32 against bfloat16 autocast on one model: the two alternate frame by frame from
    the same state (a shared machine's drifts hit both alike); also how far bf16's depth and
    camera move from float32's, and whether the people found agree."""
    from dataclasses import replace

    hw = SIZES.get(name, DEFAULT_SIZE)
    model = Human3R.from_preset(name, StreamConfig(image_size=PRESET_IMAGE_SIZE.get(name,
                                                                                   max(hw))))
    model = model.to(device)
    if args.humans >= 0:
        inject_humans(model, args.humans)
    prepared = [model.prepare(f) for f in frames(args.frames + 1, hw)]
    streams = {p: replace(model.stream, precision=p) for p in ("fp32", "bf16")}
    states = {p: model.init_state() for p in streams}
    times: dict[str, list[float]] = {p: [] for p in streams}
    depth_diff, cam_diff, same_people = [], [], 0
    for i, frame in enumerate(prepared):
        out = {}
        for p, sc in streams.items():
            model.stream = sc
            (step_s, prior, states[p]) = time_steps(model, [frame], states[p], device)
            out[p] = prior
            if i:  # the first frame warms up
                times[p] += step_s
        a, b = out["fp32"], out["bf16"]
        za, zb = a.pts_self[..., 2], b.pts_self[..., 2]
        depth_diff.append(float(((za - zb).abs() / za.abs().clamp_min(1e-3)).median()))
        cam_diff.append(float((a.c2w - b.c2w)[0, :3, 3].norm()))
        same_people += int(len(a.humans) == len(b.humans))
    model.stream = streams["fp32"]
    fp32, bf16 = statistics.median(times["fp32"]), statistics.median(times["bf16"])
    return {"preset": name, "size": f"{hw[1]}x{hw[0]}", "fp32_s": fp32, "bf16_s": bf16,
            "speedup": fp32 / bf16, "depth_rel_diff": statistics.median(depth_diff),
            "camera_diff_m": max(cam_diff), "same_people_frames": same_people,
            "frames": len(prepared)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--presets", nargs="+", default=["tiny", "672S"])
    ap.add_argument("--frames", type=int, default=5)
    ap.add_argument("--humans", type=int, default=2,
                    help="inject K detections (-1: keep the random classifier's)")
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--gemm", type=int, default=2048)
    ap.add_argument("--stream", type=int, default=200)
    ap.add_argument("--stream-all", action="store_true",
                    help="also stream the released presets (slow on CPU)")
    ap.add_argument("--json", type=Path, default=None, help="also write the results here")
    ap.add_argument("--no-baseline", dest="baseline", action="store_false",
                    help="skip the upstream-style timing")
    ap.add_argument("--precision", action="store_true",
                    help="only compare float32 with bfloat16 autocast (gush3r.precision)")
    ap.add_argument("--no-malloc-tuning", dest="malloc", action="store_false",
                    help="leave glibc malloc's defaults (see gush3r.allocator)")
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    tuned = keep_freed_memory() if args.malloc else False
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        print("no CUDA device; use --device cpu")
        return 2
    rate = gemm_rate(device, args.gemm)
    print(f"device {device}, {torch.get_num_threads()} threads, float32 matmul "
          f"{rate / 1e9:.0f} GFLOP/s ({args.gemm}^3, measured now), glibc malloc tuning "
          f"{'on' if tuned else 'off'}\n")
    if args.precision:
        from gush3r.precision import fast_bf16

        print(f"fast bf16 on {device}: {fast_bf16(device)}\n")
        with torch.no_grad():
            rows = [bench_precision(name, args, device) for name in args.presets]
        print("| preset | input | fp32 s/frame | bf16 s/frame | speed-up | median relative "
              "depth change | largest camera change (m) | frames with the same people |")
        print("|---|---|---|---|---|---|---|---|")
        for r in rows:
            print(f"| {r['preset']} | {r['size']} | {r['fp32_s']:.3f} | {r['bf16_s']:.3f} | "
                  f"{r['speedup']:.2f} | {r['depth_rel_diff']:.4f} | {r['camera_diff_m']:.4f} | "
                  f"{r['same_people_frames']}/{r['frames']} |")
        if args.json:
            args.json.write_text(json.dumps({"precision": rows}, indent=1))
        return 0
    results = []
    with torch.no_grad():
        for name in args.presets:
            results.append(bench_preset(name, args, device, rate))
    print("| preset | input | humans | params (M) | s/frame | fps | upstream-style s/frame "
          "| speed-up | GFLOP | floor (s) | s/frame / floor | peak MB |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in results:
        print(f"| {r['preset']} | {r['size']} | {r['humans']} | {r['params_M']:.1f} | "
              f"{r['s_per_frame']:.3f} | {r['fps']:.2f} | {r['upstream_style_s']:.3f} | "
              f"{r['speedup']:.2f} | {r['gflop']:.0f} | {r['floor_s']:.3f} | "
              f"{r['ratio_to_floor']:.2f} | {r['peak_mb']:.0f} |")
    print("\nstages of one frame (s):")
    names = sorted({k for r in results for k in r["stages_s"]})
    print("| preset | " + " | ".join(names) + " |")
    print("|---|" + "---|" * len(names))
    for r in results:
        print(f"| {r['preset']} | " + " | ".join(f"{r['stages_s'].get(k, 0):.3f}" for k in names)
              + " |")
    streams = {}
    if args.stream:
        for name in args.presets:
            if name != "tiny" and not args.stream_all:
                continue
            rows = stream_memory(name, args.stream, device, args.humans)
            streams[name] = rows
            print(f"\nmemory over a {args.stream}-frame stream ({name}):")
            print("| frame | memory MB | state KB |")
            print("|---|---|---|")
            for row in rows:
                print(f"| {row['frame']} | {row['memory_mb']:.0f} | {row['state_kb']:.0f} |")
    if args.json:
        args.json.write_text(json.dumps({"gemm_gflops": rate / 1e9, "results": results,
                                         "streams": streams}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

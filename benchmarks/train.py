"""Speed and memory of the prior's training step against clip length and resolution, with the
forward-only step as the baseline in the same run, and the data costs beside them.

Each row runs in its own process (so that ``peak MB``, the process's peak resident memory on
CPU or the peak allocated on CUDA, belongs to that row alone) on one batch of ``--batch``
clips of a sequence generated at the row's size:

- ``fwd s``: median seconds of the task's forward pass under ``torch.no_grad`` (the baseline:
  what streaming the same frames costs);
- ``step s``: median seconds of a full optimiser step (forward with autograd, backward through
  the clip's recurrent state, AdamW), ``x fwd`` its ratio to the baseline, ``frames/s`` the
  frames trained per second;
- ``clip s``: seconds to build one clip's targets from the sequence on disk
  (:func:`~gush3r.train.prior_data.clip_targets`: PNG reads, resizing, back-projection, the
  body model for the people); ``synth s/frame``: seconds to generate one frame with
  ``gush3r synth`` (one process), measured for each resolution.

Run from the repository root::

    python benchmarks/train.py --threads 2
    python benchmarks/train.py --lengths 2 4 6 8 --sizes 128x96 256x192 --device cuda
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def _row(args: argparse.Namespace) -> dict:
    """One (length, size) row, in this process."""
    from gush3r.body import AnnyBody
    from gush3r.data.sequence import Sequence
    from gush3r.data.synth import generate_sequence
    from gush3r.foundation import Human3R
    from gush3r.train.prior_data import ClipSpec, clip_targets
    from gush3r.train.prior_task import PriorTask, PriorTaskConfig

    torch.set_num_threads(args.threads)
    w, h = (int(x) for x in args.size.split("x"))
    T = args.length
    body = AnnyBody()
    folder = Path(args.data) / f"seq_{w}x{h}_{T}"  # generated afresh for each row
    t0 = time.perf_counter()
    frames = max(T, 8)
    timing: dict[str, float] = {}
    generate_sequence(folder, frames, w, h, seed=7, people=(2, 2), body=body,
                      scene_kind="room", timing=timing)
    synth_per_frame = (time.perf_counter() - t0) / frames
    seq = Sequence(folder)
    spec = ClipSpec(length=T, image_size=max(w, h))
    t0 = time.perf_counter()
    clips = [clip_targets(seq, list(range(T)), spec, body) for _ in range(args.batch)]
    clip_s = (time.perf_counter() - t0) / args.batch
    dev = torch.device(args.device)

    def move(x):
        if isinstance(x, torch.Tensor):
            return x.to(dev)
        if isinstance(x, dict):
            return {k: move(v) for k, v in x.items()}
        if isinstance(x, list):
            return [move(v) for v in x]
        return x

    clips = move(clips)
    net = Human3R.from_preset("tiny", body_model=body).to(dev).train()
    task = PriorTask(net, body, PriorTaskConfig(clip_min=T, clip_max=T))
    task.clip_length = T
    opt = torch.optim.AdamW([p for p in net.parameters() if p.requires_grad], lr=1e-5)

    def sync():
        if dev.type == "cuda":
            torch.cuda.synchronize()

    def fwd():
        with torch.no_grad():
            task(clips)

    def step():
        loss, _ = task(clips)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    out = {}
    for name, fn in (("fwd", fwd), ("step", step)):
        fn()  # warm-up
        times = []
        for _ in range(args.repeats):
            sync()
            t0 = time.perf_counter()
            fn()
            sync()
            times.append(time.perf_counter() - t0)
        out[name] = statistics.median(times)
    peak = (torch.cuda.max_memory_allocated() / 2**20 if dev.type == "cuda"
            else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)
    return {"length": T, "size": args.size, "batch": args.batch, "fwd_s": out["fwd"],
            "step_s": out["step"], "frames_per_s": args.batch * T / out["step"],
            "clip_s": clip_s, "synth_s_per_frame": synth_per_frame, "peak_mb": peak}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--lengths", type=int, nargs="+", default=[2, 4, 6, 8])
    ap.add_argument("--sizes", nargs="+", default=["128x96", "256x192"])
    ap.add_argument("--batch", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--json", help="also write the rows here")
    ap.add_argument("--_row", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--length", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--size", help=argparse.SUPPRESS)
    ap.add_argument("--data", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args._row:
        print(json.dumps(_row(args)))
        return
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for size in args.sizes:
            for T in args.lengths:
                cmd = [sys.executable, __file__, "--_row", "--length", str(T), "--size", size,
                       "--data", tmp, "--batch", str(args.batch), "--repeats",
                       str(args.repeats), "--threads", str(args.threads), "--device",
                       args.device]
                res = subprocess.run(cmd, capture_output=True, text=True, check=False)
                if res.returncode:
                    sys.exit(f"row {size} x {T} failed:\n{res.stderr}")
                rows.append(json.loads(res.stdout.strip().splitlines()[-1]))
                print(f"  {size} T={T}: step {rows[-1]['step_s']:.2f} s", file=sys.stderr)
    print(f"\nprior training step, tiny, batch {args.batch}, {args.device}, "
          f"{args.threads} threads, torch {torch.__version__}\n")
    print("| size | clip | fwd s (baseline) | step s | x fwd | frames/s | peak MB | clip s "
          "| synth s/frame |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['size']} | {r['length']} | {r['fwd_s']:.3f} | {r['step_s']:.3f} | "
              f"{r['step_s'] / r['fwd_s']:.2f} | {r['frames_per_s']:.2f} | {r['peak_mb']:.0f} "
              f"| {r['clip_s']:.3f} | {r['synth_s_per_frame']:.3f} |")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()

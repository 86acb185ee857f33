"""What the people tracker costs a frame: the shipped tracker against every detection a person.

Streams the first ``--frames`` frames of a real clip (default: ``../shared/data``'s tennis,
a player and distant spectators, where the detector fires most) through the shipped model
(the camera stage included) twice per round, once with the tracker of [people] (tentative
tracks, heads outside the image ignored, duplicates suppressed) and once with the baseline
that makes every detection a person at once (``confirm_hits=1``, nothing dropped: the tracker
before), alternating over ``--rounds`` rounds in one process so both see the same machine.
Prints the per-stage median seconds a frame (``gush3r.eval.speed``'s stages), the frames per
second and the confirmed tracks of each.

    python benchmarks/people_tracker.py --threads 2 --frames 30 --rounds 2
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from dataclasses import replace
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from gush3r.eval.speed import SPEED_STAGES, wrap_stream_stages  # noqa: E402
from gush3r.profiling import StageTimer  # noqa: E402
from gush3r.stream import StreamingReconstructor  # noqa: E402
from gush3r.stream.model import ModelSpec, load_model  # noqa: E402
from gush3r.stream.tracking import TrackerConfig  # noqa: E402

BASELINE = TrackerConfig(confirm_hits=1, confirm_window=1, drop_outside=False,
                         duplicate_overlap=1.0)


def stream(model, frames: list, tracker: TrackerConfig) -> tuple[dict[str, float], int]:
    """Median seconds per stage over the frames (the first left out) and the tracks made."""
    rec = StreamingReconstructor.from_model(model, config=replace(model.config,
                                                                  tracker=tracker))
    st = StageTimer()
    wrap_stream_stages(st, rec)
    rows = []
    for i, frame in enumerate(frames):
        with st.frame() as times:
            r = rec.step(frame)
            t = time.perf_counter()
            with torch.no_grad():
                rec.render(r.camera, i)
            times["render"] = time.perf_counter() - t
        rows.append(dict(st.times))
    med = {n: statistics.median(f.get(n, 0.0) for f in rows[1:]) for n in SPEED_STAGES}
    return med, rec.tracker.next_id


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    here = Path(__file__).resolve().parents[1]
    ap.add_argument("--clip", type=Path,
                    default=here.parent / "shared" / "data" / "gvhmr-tennis" / "tennis.mp4")
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--size", type=int, default=512, help="the frames' long side")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--threads", type=int, default=None)
    args = ap.parse_args()
    if not args.clip.is_file():
        print(f"skipped: {args.clip} is not here (../shared/data holds it in CI; "
              "--clip VIDEO for another)")
        return 0
    if args.threads:
        torch.set_num_threads(args.threads)
    from gush3r.data.video import open_frames

    frames = [f.rgb for f in open_frames(args.clip, max_frames=args.frames, size=args.size)]
    model = load_model(ModelSpec())
    runs: dict[str, list[tuple[dict[str, float], int]]] = {"every detection (before)": [],
                                                           "tracks that earn their place": []}
    for _ in range(args.rounds):
        runs["every detection (before)"].append(stream(model, frames, BASELINE))
        runs["tracks that earn their place"].append(stream(model, frames, TrackerConfig()))
    print(f"{args.clip.name}: {len(frames)} frames at {args.size} px, {args.rounds} rounds, "
          f"{torch.get_num_threads()} threads; median s/frame, the better round")
    print("| tracker | " + " | ".join(SPEED_STAGES) + " | fps | tracks |")
    print("|---|" + "---|" * (len(SPEED_STAGES) + 2))
    for name, res in runs.items():
        best = min(res, key=lambda r: r[0]["total"])
        med, tracks = best
        print(f"| {name} | " + " | ".join(f"{med[n]:.4f}" for n in SPEED_STAGES)
              + f" | {1 / med['total']:.2f} | {tracks} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

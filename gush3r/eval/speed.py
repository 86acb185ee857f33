"""The speed protocol: per-stage wall time of the streaming reconstructor (median over
frames after the first), frames/s, peak resident memory (and peak CUDA memory per stage on a
GPU), a function returning a plain dict of numbers.
"""

from __future__ import annotations

import math
import resource
import statistics
import time

import torch

from gush3r.profiling import StageTimer
from gush3r.stream.model import Gush3rModel
from gush3r.stream.reconstructor import StreamingReconstructor

__all__ = ["SPEED_STAGES", "speed", "wrap_stream_stages"]

SPEED_STAGES = ("prior", "scene decoder", "filter+merge", "humans", "render", "total")
"""The stages :func:`speed` reports: the four :func:`wrap_stream_stages` times, the render of
the frame from its own camera, and the whole frame."""


def wrap_stream_stages(timer: StageTimer, rec) -> None:
    """Time a :class:`~gush3r.stream.StreamingReconstructor`'s stages with ``timer``:
    ``prior``, ``scene decoder``, ``filter+merge``, ``humans`` (the people's body parameters,
    tracking, the HGT, posing)."""
    timer.wrap(rec.prior, "step", "prior")
    timer.wrap(rec.scene_decoder, "forward", "scene decoder")
    timer.wrap(rec.decoder, "scene_keep", "filter+merge")
    timer.wrap(rec.reconstruction.scene_map, "merge", "filter+merge")
    timer.wrap(rec.decoder, "body", "humans")  # once per frame, for the tracker and the HGT
    timer.wrap(rec, "track", "humans")
    timer.wrap(rec.human_decoder, "forward", "humans")
    timer.wrap(rec, "pose", "humans")


def speed(model: Gush3rModel, seq, frames: int | None = None) -> dict:
    """Per-stage seconds per frame (median over frames after the first), frames/s and peak
    memory of the streaming reconstructor on ``seq``."""
    n = len(seq) if frames is None else min(frames, len(seq))
    if n < 2:
        raise ValueError(f"speed: need at least 2 frames, got {n}")
    prior = model.prior_for(seq)
    rec = StreamingReconstructor.from_model(model, prior)
    cuda = next(model.scene_decoder.parameters()).is_cuda
    st = StageTimer(cuda)
    wrap_stream_stages(st, rec)
    per_frame = []
    inputs = [model.prior_input(prior, seq, i) for i in range(n)]
    try:
        for i in range(n):
            with st.frame() as times:
                r = rec.step(inputs[i][0])
                t0 = time.perf_counter()
                with torch.no_grad():
                    rec.render(r.camera, i)
                times["render"] = time.perf_counter() - t0
            per_frame.append(dict(st.times))
    finally:
        st.restore()
    med = {k: statistics.median(f.get(k, 0.0) for f in per_frame[1:]) for k in SPEED_STAGES}
    return {"protocol": "speed", "model": model.name, "frames": n,
            "size": [seq.meta.width, seq.meta.height], "seconds_per_frame": med,
            "fps": 1.0 / med["total"] if med["total"] > 0 else math.inf,
            "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
            "cuda_peak_mb": {k: v / 2**20 for k, v in st.cuda_peak.items()},
            "threads": torch.get_num_threads()}

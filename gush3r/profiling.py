"""A stage profiler: the wall time (and peak CUDA memory) spent in named stages of live
objects, measured by wrapping their methods and restored afterwards.

:class:`StageTimer` knows nothing of what it times: the speed protocol
(:func:`gush3r.eval.speed.wrap_stream_stages`), ``gush3r reconstruct`` (the prior's step) and
the benchmarks choose the methods and name the stages.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import contextmanager

import torch

__all__ = ["StageTimer", "current_rss_mb"]


class StageTimer:
    """Wall time per named stage, by wrapping methods of live objects (restored on exit).

    Every call of a wrapped method adds its wall time to its stage's entry of :attr:`times`
    (several methods may share a stage). With ``cuda``, the device is synchronised before and
    after each call (so the time is the GPU's too) and, with ``peak_memory`` as well, the CUDA
    peak-memory counter is reset at each call's start and the peak during the call kept per
    stage in :attr:`cuda_peak` (bytes, the maximum over calls). ``peak_memory=False`` leaves
    the counter alone, for a caller that measures its own peak over a longer run.

    Attributes:
        times: stage -> seconds since the last :meth:`frame` (or since construction).
        cuda_peak: stage -> peak CUDA bytes allocated during any of its calls.
    """

    def __init__(self, cuda: bool = False, *, peak_memory: bool = True) -> None:
        self.times: dict[str, float] = {}
        self.cuda_peak: dict[str, int] = {}
        self.cuda = cuda
        self.peak_memory = peak_memory
        self._undo: list[tuple[object, str, object]] = []

    def wrap(self, obj, attr: str, stage: str) -> None:
        """Replace ``obj.attr`` (a method, or a function of a module) by a timed call of it
        that counts towards ``stage``; :meth:`restore` puts it back."""
        fn = getattr(obj, attr)

        def timed(*a, **k):
            peak = self.cuda and self.peak_memory
            if self.cuda:
                torch.cuda.synchronize()
                if peak:
                    torch.cuda.reset_peak_memory_stats()
            t0 = time.perf_counter()
            out = fn(*a, **k)
            if self.cuda:
                torch.cuda.synchronize()
                if peak:
                    used = torch.cuda.max_memory_allocated()
                    self.cuda_peak[stage] = max(self.cuda_peak.get(stage, 0), used)
            self.times[stage] = self.times.get(stage, 0.0) + time.perf_counter() - t0
            return out

        self._undo.append((obj, attr, obj.__dict__.get(attr, None)))
        setattr(obj, attr, timed)

    def restore(self) -> None:
        """Undo every :meth:`wrap`, last first (an attribute the object did not hold itself,
        e.g. a method of its class, is deleted again)."""
        for obj, attr, old in reversed(self._undo):
            if old is None:
                delattr(obj, attr)
            else:
                setattr(obj, attr, old)
        self._undo.clear()

    @contextmanager
    def frame(self) -> Iterator[dict[str, float]]:
        """Time one frame: clears the per-stage times first; adds ``total``."""
        self.times.clear()
        t0 = time.perf_counter()
        yield self.times
        self.times["total"] = time.perf_counter() - t0


def current_rss_mb() -> float:
    """This process's resident memory now, in MB (``/proc/self/statm``; NaN where there is
    none, off Linux)."""
    import resource

    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * resource.getpagesize() / 2**20
    except OSError:
        return float("nan")

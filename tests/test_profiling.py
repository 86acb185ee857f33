"""The stage profiler: wrapped methods are timed per stage and put back afterwards."""

from __future__ import annotations

import time
import types

import pytest
import torch

from gush3r.profiling import StageTimer


class Thing:
    def go(self, x):
        return x + 1

    def wait(self, seconds):
        time.sleep(seconds)
        return seconds


def test_stage_timer_restores_wrapped_methods():
    th = Thing()
    st = StageTimer()
    st.wrap(th, "go", "go")
    with st.frame() as times:
        assert th.go(1) == 2
    assert set(times) == {"go", "total"} and times["total"] >= times["go"] >= 0
    st.restore()
    assert "go" not in th.__dict__ and th.go(2) == 3


def test_stage_timer_sums_the_calls_of_a_stage_and_each_frame_starts_afresh():
    th = Thing()
    st = StageTimer()
    st.wrap(th, "wait", "sleep")
    st.wrap(th, "go", "sleep")  # two methods, one stage
    with st.frame() as times:
        th.wait(0.02)
        th.wait(0.03)
        th.go(0)
    assert 0.05 <= times["sleep"] <= times["total"]
    with st.frame() as times:
        th.go(0)
    assert times["sleep"] < 0.05  # cleared at the frame's start
    st.restore()
    assert vars(th) == {}
    assert st.cuda_peak == {}  # no CUDA timing asked for


def test_stage_timer_puts_back_an_object_s_own_attribute_and_a_module_function():
    mod = types.ModuleType("fake_module")
    mod.twice = lambda x: 2 * x
    original = mod.twice
    th = Thing()
    own = th.go = lambda x: x - 1  # an instance attribute, not the class's method
    st = StageTimer()
    st.wrap(mod, "twice", "module")
    st.wrap(th, "go", "own")
    assert mod.twice is not original and mod.twice(3) == 6 and th.go(3) == 2
    assert set(st.times) == {"module", "own"}
    st.restore()
    assert mod.twice is original and th.go is own


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
@pytest.mark.parametrize("peak_memory", [True, False])
def test_stage_timer_cuda_peak(peak_memory):
    th = types.SimpleNamespace(alloc=lambda n: torch.empty(n, device="cuda").sum())
    torch.cuda.reset_peak_memory_stats()
    big = torch.empty(2**24, device="cuda")  # 64 MiB held before the stage
    del big
    st = StageTimer(cuda=True, peak_memory=peak_memory)
    st.wrap(th, "alloc", "alloc")
    th.alloc(2**20)
    st.restore()
    if peak_memory:
        assert 2**22 <= st.cuda_peak["alloc"] < 2**26  # reset at the stage's start
    else:
        assert st.cuda_peak == {} and torch.cuda.max_memory_allocated() >= 2**26



def test_current_rss_mb_is_this_process():
    """The same resident size the kernel reports in /proc/self/status (VmRSS)."""
    import sys

    from gush3r.profiling import current_rss_mb

    if not sys.platform.startswith("linux"):
        assert current_rss_mb() != current_rss_mb()  # NaN off Linux
        return
    with open("/proc/self/status") as f:
        kb = next(int(line.split()[1]) for line in f if line.startswith("VmRSS:"))
    got = current_rss_mb()
    assert 30 < got < 1e6 and abs(got - kb / 1024) < 8  # the two reads are moments apart

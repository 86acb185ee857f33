"""CPU allocator tuning for large models (opt-in, process-wide).

glibc's ``malloc`` serves blocks above its mmap threshold with fresh ``mmap`` pages and gives
them back to the OS when freed, so a network whose layers allocate tens of megabytes each pays
page faults on every layer of every frame. :func:`keep_freed_memory` raises the threshold and
the trim threshold so freed blocks are reused. On the ``672S`` Human3R preset at 512x288 on two
cores this saves about 3 % per frame (``benchmarks/foundation.py``). It changes the whole
process's allocator, so neither the library nor the command line calls it; the benchmarks
do (``benchmarks/stream.py --loop`` only with ``--keep-freed-memory``). Preloading jemalloc
or tcmalloc (``LD_PRELOAD``) has the same effect.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import sys

_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
_MMAP_THRESHOLD_MAX = 32 * 1024 * 1024  # glibc's ceiling on 64-bit


def keep_freed_memory(mmap_threshold_mb: int = 32, trim_threshold_mb: int = 1024) -> bool:
    """Ask glibc malloc to keep and reuse freed large blocks.

    Args:
        mmap_threshold_mb: blocks up to this size come from the heap (glibc caps it at 32).
        trim_threshold_mb: free memory kept at the top of the heap before returning it.

    Returns:
        True if glibc accepted both settings; False elsewhere (macOS, Windows, musl), where
        nothing is changed.
    """
    if not sys.platform.startswith("linux"):
        return False
    if mmap_threshold_mb < 0 or trim_threshold_mb < 0:
        raise ValueError("thresholds must be >= 0")
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mallopt.restype = ctypes.c_int
    mmap = min(mmap_threshold_mb * 1024 * 1024, _MMAP_THRESHOLD_MAX)
    trim = min(trim_threshold_mb * 1024 * 1024, 2**31 - 1)
    return bool(mallopt(_M_MMAP_THRESHOLD, mmap)) and bool(mallopt(_M_TRIM_THRESHOLD, trim))

"""Compute precision: float32, or bfloat16 matrix products where the hardware has fast ones.

``"bf16"`` runs the networks (the prior's transformers and heads, the two decoders) under
``torch.autocast`` with bfloat16: matrix products and convolutions in bf16 (AMX tiles on
recent Xeons, tensor cores on GPUs), everything else as autocast decides. What leaves a
network is float32 again (:func:`to_float32`): cameras, pointmaps, recurrent state, body
parameters and Gaussian attributes are never stored in bf16.
"""

from __future__ import annotations

import dataclasses
import functools
from contextlib import AbstractContextManager

import torch

__all__ = ["PRECISIONS", "SlowPrecisionWarning", "autocast", "bf16_warning", "check_precision",
           "fast_bf16", "to_float32"]

PRECISIONS = ("fp32", "bf16")


def check_precision(precision: str) -> str:
    """``precision`` if it is one of :data:`PRECISIONS`, else a ValueError naming both."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {', '.join(PRECISIONS)}, got {precision!r}")
    return precision


def autocast(precision: str, device: torch.device | str) -> AbstractContextManager:
    """The autocast region of ``precision`` on ``device`` (a no-op for ``"fp32"``)."""
    check_precision(precision)
    kind = torch.device(device).type
    return torch.autocast(kind if kind in ("cpu", "cuda") else "cpu", dtype=torch.bfloat16,
                          enabled=precision == "bf16")


@functools.cache
def _cpu_flags() -> frozenset[str]:
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as fh:
            for line in fh:
                if line.startswith("flags"):
                    return frozenset(line.split(":", 1)[1].split())
    except OSError:
        pass
    return frozenset()


def fast_bf16(device: torch.device | str = "cpu") -> bool:
    """Whether ``device`` multiplies bf16 matrices natively: a CUDA GPU with bf16 support, or
    a CPU with AMX-BF16 or AVX512-BF16 (read from ``/proc/cpuinfo``; False elsewhere)."""
    d = torch.device(device)
    if d.type == "cuda":
        return torch.cuda.is_available() and torch.cuda.is_bf16_supported()
    flags = _cpu_flags()
    return "amx_bf16" in flags or "avx512_bf16" in flags


class SlowPrecisionWarning(UserWarning):
    """bf16 asked for where it runs slower than float32."""


def _cpu_name() -> str:
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as fh:
            for line in fh:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    import platform

    return platform.processor() or "this CPU"


def bf16_warning(device: torch.device | str = "cpu") -> str | None:
    """Why ``precision="bf16"`` would be slow on ``device`` (None where it multiplies bf16
    natively: see :func:`fast_bf16`). A CPU without AMX-BF16 or AVX512-BF16 emulates bf16
    products: ``benchmarks/foundation.py --precision`` measured 0.16x the float32 speed for
    672S on an AVX2-only AMD EPYC (docs/performance.md)."""
    d = torch.device(device)
    if fast_bf16(d):
        return None
    if d.type == "cuda":
        return ("precision bf16: this GPU has no fast bfloat16 (torch.cuda.is_bf16_supported() "
                "is False); fp32 is faster here")
    return (f"precision bf16: {_cpu_name()} has neither AMX-BF16 nor AVX512-BF16 (no amx_bf16 "
            f"or avx512_bf16 in /proc/cpuinfo), so bfloat16 products are emulated and slower "
            f"than fp32 (0.16x measured for 672S on an AVX2-only CPU; docs/performance.md): "
            f"use fp32 here")


def to_float32(obj):
    """``obj`` with every floating tensor that is not float32 or float64 cast to float32,
    through dataclasses, lists, tuples and dicts (other values are kept as they are)."""
    if isinstance(obj, torch.Tensor):
        if obj.is_floating_point() and obj.dtype not in (torch.float32, torch.float64):
            return obj.float()
        return obj
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        changes = {f.name: to_float32(getattr(obj, f.name)) for f in dataclasses.fields(obj)
                   if f.init}
        return dataclasses.replace(obj, **changes)
    if isinstance(obj, list):
        return [to_float32(x) for x in obj]
    if isinstance(obj, tuple) and not hasattr(obj, "_fields"):
        return tuple(to_float32(x) for x in obj)
    if isinstance(obj, dict):
        return {k: to_float32(v) for k, v in obj.items()}
    return obj

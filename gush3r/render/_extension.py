"""Builds (once, cached) and loads the C++ CPU rasterizer with torch.utils.cpp_extension."""

from __future__ import annotations

import hashlib
import os
import platform
import sys
from pathlib import Path
from types import ModuleType

import torch

from gush3r.cache import cache_root

_SRC_DIR = Path(__file__).resolve().parent / "csrc"
_SOURCES = ("bindings.cpp", "projection.cpp", "rasterize.cpp", "validate.cpp")
_HEADERS = ("common.h", "ops.h", "parallel.h", "simd.h")
_module: ModuleType | None = None


def cache_dir() -> Path:
    """Folder of compiled extensions: ``$GUSH3R_CACHE_DIR/torch_extensions`` if set, else
    ``~/.cache/gush3r/torch_extensions``."""
    return cache_root() / "torch_extensions"


def _cpu_signature() -> str:
    """Identifies the processor, so a -march=native build is never reused on another CPU."""
    text = platform.machine() + platform.processor()
    keys = ("model name", "flags", "Features", "CPU implementer", "CPU part")
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as fh:
            seen = set()
            for line in fh:
                key = line.split(":", 1)[0].strip()
                if key in keys and key not in seen:  # the first core's lines
                    seen.add(key)
                    text += line
    except OSError:
        pass
    return text


def _toolchain_signature() -> str:
    """Python ABI and compiler identity: a build is never shared across either."""
    import subprocess
    import sysconfig

    text = str(sysconfig.get_config_var("EXT_SUFFIX")) + sys.version
    cxx = os.environ.get("CXX", "c++")
    try:
        text += subprocess.run([cxx, "--version"], capture_output=True, text=True,
                               timeout=30).stdout
    except (OSError, subprocess.SubprocessError):
        text += "no-compiler"
    return text


def _arch_flags() -> list[str]:
    """``-march=native`` unless GUSH3R_CPU_ARCH names another target ("" for none)."""
    arch = os.environ.get("GUSH3R_CPU_ARCH")
    if arch is None:
        arch = "native" if sys.platform.startswith("linux") else ""
    return [f"-march={arch}"] if arch else []


def _openmp_flags() -> list[str]:
    """OpenMP drives at::parallel_for inside the extension (as in torch's own Linux builds)."""
    return ["-fopenmp"] if sys.platform.startswith("linux") else ["-fopenmp-simd"]


def build_flags() -> list[str]:
    return ["-O3", "-DNDEBUG", *_openmp_flags(), *_arch_flags()]


def _build_name(flags: list[str]) -> str:
    h = hashlib.sha256()
    # the sources' folder too: torch's build files name their paths, so two checkouts with
    # the same sources sharing one build folder would rebuild it each time the other loads
    h.update(str(_SRC_DIR.resolve()).encode())
    for name in (*_SOURCES, *_HEADERS):
        h.update((_SRC_DIR / name).read_bytes())
    h.update(" ".join(flags).encode())
    h.update(torch.__version__.encode())
    h.update(_cpu_signature().encode())
    h.update(_toolchain_signature().encode())
    return "gush3r_cpu_" + h.hexdigest()[:16]


def load_extension(verbose: bool = False) -> ModuleType:
    """Returns the compiled extension, compiling it on first use (about 30 s on 2 cores)."""
    global _module
    if _module is not None:
        return _module
    from torch.utils import cpp_extension

    flags = build_flags()
    name = _build_name(flags)
    build_dir = cache_dir() / name
    build_dir.mkdir(parents=True, exist_ok=True)
    fresh = not any(build_dir.glob(f"{name}*.so")) and not any(build_dir.glob(f"{name}*.pyd"))
    if fresh:
        print(
            f"gush3r: compiling the CPU rasterizer into {build_dir} (first use, about 30 s; once)",
            file=sys.stderr,
            flush=True,
        )
    try:
        _module = cpp_extension.load(
            name=name,
            sources=[str(_SRC_DIR / s) for s in _SOURCES],
            extra_cflags=flags,
            extra_ldflags=[f for f in _openmp_flags() if f == "-fopenmp"],
            build_directory=str(build_dir),
            verbose=verbose,
        )
    except Exception as exc:  # compiler missing, bad flags, ...
        raise RuntimeError(
            "gush3r could not build its CPU rasterizer (a C++17 compiler such as g++ and the "
            "`ninja` package are needed; set GUSH3R_CPU_ARCH='' if your compiler rejects "
            f"-march=native). Cause: {exc}. The pure-torch backend='reference' works without it "
            "for small scenes."
        ) from exc
    return _module

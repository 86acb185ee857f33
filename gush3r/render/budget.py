"""What a render will take in memory, and whether this machine has it: so that a command asked
for a huge image refuses at once, saying why, instead of being killed by the kernel."""

from __future__ import annotations

import os

__all__ = ["BYTES_PER_GAUSSIAN", "BYTES_PER_PIXEL", "available_memory_bytes",
           "check_render_fits", "render_bytes"]

#: the CPU backend's peak per pixel of a forward render: colour, depth, alpha, the tile lists'
#: share and the uint8 picture written afterwards (measured: 59-64 bytes at 1000-3000 px
#: squared with 100k Gaussians; rounded up)
BYTES_PER_PIXEL = 80
#: per Gaussian: the projected 2D Gaussians, colours, sort keys and the tile intersections
BYTES_PER_GAUSSIAN = 400


def render_bytes(width: int, height: int, num_gaussians: int) -> int:
    """A likely peak of the memory one forward render of ``num_gaussians`` Gaussians at
    ``width x height`` takes (bytes)."""
    return int(width) * int(height) * BYTES_PER_PIXEL + int(num_gaussians) * BYTES_PER_GAUSSIAN


def available_memory_bytes() -> int | None:
    """Memory available to a new allocation on this machine (Linux's ``MemAvailable``; else
    free physical pages), or None when the system does not say."""
    try:
        with open("/proc/meminfo", encoding="ascii") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None


def check_render_fits(width: int, height: int, num_gaussians: int, *,
                      option: str = "--size") -> None:
    """A :class:`ValueError` naming ``option`` when a render of ``width x height`` would need
    more memory than the machine has available (:func:`render_bytes`)."""
    need = render_bytes(width, height, num_gaussians)
    have = available_memory_bytes()
    if have is not None and need > have:
        raise ValueError(f"{option} {width}x{height}: rendering {num_gaussians} Gaussians at "
                         f"that size needs about {need / 1e9:.1f} GB of memory and "
                         f"{have / 1e9:.1f} GB are available: choose a smaller {option}")

"""Test videos: a short mp4 from frames (the project's own writer) or of noise."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from gush3r.io.video import VideoWriter


def write_video(path: Path, frames, fps: float = 10.0) -> Path:
    """``frames``: ``(H, W, 3)`` images in [0, 1] (or uint8), written as an H.264 mp4."""
    with VideoWriter(path, fps, quality=12) as video:
        for f in frames:
            video.write(f)
    return path


def noise_video(path: Path, n: int, size: tuple[int, int] = (64, 48), seed: int = 1) -> Path:
    """``n`` frames of uniform noise, ``size = (W, H)``."""
    rng = np.random.default_rng(seed)
    return write_video(path, (rng.random((size[1], size[0], 3)) for _ in range(n)))

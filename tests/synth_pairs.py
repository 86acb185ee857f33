"""Small synthetic sequences shared by the training tests."""

from __future__ import annotations

from pathlib import Path


def two_sequences(root: Path, body, a: tuple, b: tuple) -> Path:
    """Two 8-frame synthetic sequences ``root/a`` and ``root/b``, each given as
    ``(width, height, seed, people, scene_kind)``; returns ``root``."""
    from gush3r.data.synth import generate_sequence

    for name, (w, h, seed, people, kind) in (("a", a), ("b", b)):
        generate_sequence(root / name, num_frames=8, width=w, height=h, seed=seed,
                          people=(people, people), body=body, scene_kind=kind)
    return root

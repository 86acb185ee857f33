"""Shared fixtures: the Anny body model, and one short run of `gush3r demo` (a generated
sequence with two people, reconstructed with the shipped model) that the application, viewer,
precision and bad-input tests read.

``benchmarks/`` is put on ``sys.path`` (last, so nothing there shadows an installed module): the
tests share its helper ``synthetic_smpl`` (stand-in SMPL / SMPL-X model files) with the
benchmarks.
"""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

_BENCHMARKS = str(Path(__file__).resolve().parents[1] / "benchmarks")
if _BENCHMARKS not in sys.path:
    sys.path.append(_BENCHMARKS)


@pytest.fixture(scope="module")
def body():
    """An :class:`~gush3r.body.AnnyBody` (the training tests' people)."""
    from gush3r.body import AnnyBody

    return AnnyBody()


@pytest.fixture(scope="session")
def demo_dir(tmp_path_factory):
    """The folder `gush3r demo --frames 6` wrote (input/, reconstruction/, demo.png)."""
    from gush3r.cli import main

    out = tmp_path_factory.mktemp("demo") / "demo_out"
    assert main(["demo", "--out", str(out), "--frames", "6", "--no-progress"]) == 0
    return out


@pytest.fixture(scope="session")
def demo_frames(demo_dir):
    """The demo sequence's frame folder (six 256x192 PNGs with two people)."""
    (seq,) = sorted((demo_dir / "input").iterdir())
    return seq / "rgb"

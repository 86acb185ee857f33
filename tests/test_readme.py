"""Every Python block of the README runs as written (each on its own, in a folder holding the
files the README names: a short video.mp4 and a scene.ply), so the README cannot drift from
the code."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

README = Path(__file__).resolve().parents[1] / "README.md"


def python_blocks() -> list[str]:
    return re.findall(r"```python\n(.*?)```", README.read_text(encoding="utf-8"), flags=re.S)


def _write_video(path: Path, frames: int = 3, size: tuple[int, int] = (96, 64)) -> None:
    import av

    rng = np.random.default_rng(0)
    with av.open(str(path), "w") as out:
        stream = out.add_stream("mpeg4", rate=10)
        stream.width, stream.height = size
        stream.pix_fmt = "yuv420p"
        for _ in range(frames):
            img = rng.integers(0, 256, (size[1], size[0], 3), dtype=np.uint8)
            for packet in stream.encode(av.VideoFrame.from_ndarray(img, format="rgb24")):
                out.mux(packet)
        for packet in stream.encode():
            out.mux(packet)


@pytest.fixture(scope="module")
def readme_folder(tmp_path_factory):
    from gush3r.io.ply import save_ply
    from gush3r.procedural import torus_scene

    root = tmp_path_factory.mktemp("readme")
    _write_video(root / "video.mp4")
    save_ply(root / "scene.ply", torus_scene(2000, seed=0))
    return root


def test_the_readme_has_python_blocks():
    assert len(python_blocks()) >= 4


@pytest.mark.parametrize("index", range(len(python_blocks())))
def test_readme_python_block_runs(index, readme_folder, monkeypatch):
    code = python_blocks()[index]
    if "AnnyBody" in code:
        pytest.importorskip("anny")
    monkeypatch.chdir(readme_folder)
    exec(compile(code, f"README.md python block {index + 1}", "exec"), {"__name__": "readme"})

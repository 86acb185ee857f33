"""Every Python block of the README runs as written (each on its own, in a folder holding the
files the README names: a short video.mp4 and a scene.ply), so the README cannot drift from
the code."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
from videos import noise_video

README = Path(__file__).resolve().parents[1] / "README.md"


def python_blocks() -> list[str]:
    return re.findall(r"```python\n(.*?)```", README.read_text(encoding="utf-8"), flags=re.S)


@pytest.fixture(scope="module")
def readme_folder(tmp_path_factory):
    from gush3r.io.ply import save_ply
    from gush3r.procedural import torus_scene

    root = tmp_path_factory.mktemp("readme")
    noise_video(root / "video.mp4", 3, (96, 64), seed=0)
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

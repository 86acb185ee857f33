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


def bash_commands() -> list[str]:
    """Every command line of the README's bash blocks (continuations joined, comments cut)."""
    lines = []
    for block in re.findall(r"```bash\n(.*?)```", README.read_text(encoding="utf-8"),
                            flags=re.S):
        for line in block.replace("\\\n", " ").splitlines():
            line = line.split("  #")[0].strip()
            if line:
                lines.append(line)
    return lines


def test_the_readme_commands_on_a_result_run_on_the_demos_own(demo_dir, tmp_path,
                                                              monkeypatch):
    """The README's commands that read a result (`gush3r convert recon_out ...`, `gush3r
    refine recon_out ...`) work on the result of `gush3r demo` (24 frames by default, 6
    here), as written."""
    import shlex
    import shutil

    from gush3r.cli import main

    on_result = [c for c in bash_commands()
                 if c.startswith(("gush3r convert recon_out", "gush3r refine recon_out"))]
    assert on_result, "the README shows no command on a result"
    shutil.copytree(demo_dir / "reconstruction", tmp_path / "recon_out")
    monkeypatch.chdir(tmp_path)
    for command in on_result:
        assert main(shlex.split(command)[1:]) == 0, command

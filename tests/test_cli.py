"""The command line: demo, render, info, and clear errors."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from gush3r.cli import main
from gush3r.io.image import load_image
from gush3r.io.ply import load_ply

DONUT = Path(__file__).resolve().parents[2] / "shared" / "data" / "donut-3dgs" / "fused.ply"


def test_demo_writes_views_and_scene(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--num", "3000", "--views", "2",
                 "--size", "64x48"]) == 0
    for name in ("view_00.png", "view_01.png", "view_00_depth.png", "scene.ply", "scene.splat"):
        assert (out / name).is_file(), name
    img = load_image(out / "view_00.png")
    assert img.shape == (48, 64, 3)
    assert img.std() > 0.05  # the torus is visible, not a blank background
    assert load_ply(out / "scene.ply").num == 3000
    assert "3000 Gaussians" in capsys.readouterr().out


def test_render_a_ply_file(tmp_path):
    ply = tmp_path / "s.ply"
    assert main(["demo", "--out", str(tmp_path), "--num", "2000", "--views", "1",
                 "--size", "32x24"]) == 0
    (tmp_path / "scene.ply").rename(ply)
    png, depth = tmp_path / "r.png", tmp_path / "d.png"
    assert main(["render", str(ply), "-o", str(png), "--depth", str(depth),
                 "--size", "40x30"]) == 0
    img = load_image(png)
    assert img.shape == (30, 40, 3)
    assert (img < 0.99).any()  # something drawn over the white background
    assert depth.is_file()


def test_render_the_donut(tmp_path):
    if not DONUT.is_file():
        pytest.skip(f"test data {DONUT} is absent (only CI and developers have ../shared)")
    png = tmp_path / "donut.png"
    assert main(["render", str(DONUT), "-o", str(png), "--size", "64x48",
                 "--elevation", "-60"]) == 0
    img = np.asarray(load_image(png))
    covered = (img < 0.98).any(-1)
    assert 0.1 < covered.mean() < 0.9  # the donut fills part of the frame


def test_info(capsys):
    if not DONUT.is_file():
        pytest.skip(f"test data {DONUT} is absent (only CI and developers have ../shared)")
    assert main(["info", str(DONUT)]) == 0
    assert "45624 Gaussians, SH degree 0" in capsys.readouterr().out


def test_errors_are_reported_not_raised(tmp_path, capsys):
    assert main(["render", str(tmp_path / "missing.ply")]) == 2
    err = capsys.readouterr().err
    assert "gush3r render: error:" in err and "missing.ply" in err
    with pytest.raises(SystemExit):
        main(["demo", "--size", "abc"])


def test_threads_option(tmp_path):
    before = torch.get_num_threads()
    try:
        assert main(["--threads", "1", "demo", "--out", str(tmp_path), "--num", "500",
                     "--views", "1", "--size", "16x16"]) == 0
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(before)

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


def _torus_ply(path: Path, num: int = 2000) -> Path:
    from gush3r.io.ply import save_ply
    from gush3r.procedural import torus_scene

    return save_ply(path, torus_scene(num, seed=0))


def test_render_a_ply_file(tmp_path):
    ply = _torus_ply(tmp_path / "s.ply")
    png, depth = tmp_path / "r.png", tmp_path / "d.png"
    assert main(["render", str(ply), "-o", str(png), "--depth", str(depth),
                 "--size", "40x30"]) == 0
    img = load_image(png)
    assert img.shape == (30, 40, 3)
    assert (img < 0.99).any()  # something drawn over the white background
    assert img.std() > 0.05
    assert depth.is_file()
    assert load_ply(ply).num == 2000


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
        main(["render", "x.ply", "--size", "abc"])


def test_threads_option(tmp_path):
    before = torch.get_num_threads()
    ply = _torus_ply(tmp_path / "t.ply", 500)
    try:
        assert main(["--threads", "1", "render", str(ply), "--size", "16x16"]) == 0
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(before)


def test_info_on_a_sequence(tmp_path, capsys):
    from gush3r.data import SequenceMeta, SequenceWriter

    meta = SequenceMeta(3, 8, 6, fps=24, person_ids=[0, 4], seed=11, split="train")
    K = torch.tensor([[10.0, 0.0, 4.0], [0.0, 10.0, 3.0], [0.0, 0.0, 1.0]])
    with SequenceWriter(tmp_path / "seq", meta) as w:
        for _ in range(3):
            w.add_frame(torch.zeros(6, 8, 3), torch.ones(6, 8), torch.zeros(6, 8, dtype=int), K,
                        torch.eye(4))
    assert main(["info", str(tmp_path / "seq")]) == 0
    out = capsys.readouterr().out
    assert "3 frames of 8x6 at 24 fps, 2 people (ids [0, 4])" in out
    assert "split train, seed 11" in out
    (tmp_path / "plain").mkdir()
    assert main(["info", str(tmp_path / "plain")]) == 2
    assert "gush3r info: error:" in capsys.readouterr().err


def test_synth_calls_the_generator(tmp_path, monkeypatch, capsys):
    import sys
    import types

    calls = []

    def generate_sequences(out_dir, num_sequences, num_frames, width, height, seed, people,
                           split, progress=True, workers=1, overwrite=False,
                           textures="procedural"):
        calls.append(dict(out_dir=out_dir, num_sequences=num_sequences, num_frames=num_frames,
                          width=width, height=height, seed=seed, people=people, split=split,
                          progress=progress, workers=workers, overwrite=overwrite,
                          textures=textures))
        return [out_dir / f"seq_{i:04d}" for i in range(num_sequences)]

    fake = types.ModuleType("gush3r.data.synth")
    fake.generate_sequences = generate_sequences
    monkeypatch.setitem(sys.modules, "gush3r.data.synth", fake)
    assert main(["synth", "--out", str(tmp_path), "--sequences", "2", "--frames", "5",
                 "--size", "40x30", "--seed", "7", "--people", "1-3", "--split", "val",
                 "--no-progress", "--workers", "3"]) == 0
    assert calls[-1] == dict(out_dir=tmp_path, num_sequences=2, num_frames=5, width=40,
                             height=30, seed=7, people=(1, 3), split="val", progress=False,
                             workers=3, overwrite=False, textures="procedural")
    assert "seq_0001" in capsys.readouterr().out
    assert main(["synth", "--out", str(tmp_path), "--people", "2"]) == 0
    assert calls[-1]["people"] == (2, 2) and calls[-1]["split"] is None
    assert main(["synth", "--out", str(tmp_path), "--textures", "natural"]) == 0
    assert calls[-1]["textures"] == "natural"
    with pytest.raises(SystemExit):
        main(["synth", "--people", "4-1"])
    with pytest.raises(SystemExit):
        main(["synth", "--split", "training"])

    monkeypatch.setitem(sys.modules, "gush3r.data.synth", None)  # the generator is missing
    assert main(["synth", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "gush3r synth: error:" in err and "not available" in err


def test_convert_an_official_checkpoint(tmp_path, capsys):
    from gush3r.foundation import Human3R, load_official

    model = Human3R.from_preset("tiny")
    src = tmp_path / "human3r_tiny.pth"
    torch.save({"model": model.state_dict(), "args": {"note": "no model string"}}, src)
    assert main(["convert", str(src), "--preset", "tiny"]) == 0
    dst = tmp_path / "human3r_tiny.safetensors"
    assert dst.is_file() and "safetensors" in capsys.readouterr().out
    back = load_official(dst)
    assert torch.equal(back.pose_token, model.pose_token)
    assert main(["convert", str(tmp_path / "missing.pth")]) == 2
    assert "missing.pth does not exist" in capsys.readouterr().err
    assert main(["convert", str(src), "--out", str(tmp_path / "x.bin")]) == 2
    assert "must end in .safetensors" in capsys.readouterr().err


COMMANDS = ["demo", "reconstruct", "view", "render", "info", "convert", "synth", "eval",
            "fetch", "train prior", "train scene", "train human", "train export"]


@pytest.mark.parametrize("command", COMMANDS)
def test_help_reads_well(command, capsys):
    with pytest.raises(SystemExit) as e:
        main([*command.split(), "--help"])
    assert e.value.code == 0
    text = capsys.readouterr().out
    assert "Usage: gush3r" in text
    for typer_type in ("<bool>", "<str>", "<int", "<float", "<list", "<path"):
        assert typer_type not in text, f"{command} --help shows {typer_type}"
    options = [line for line in text.splitlines() if line.strip().startswith("-")]
    assert options, text


def test_help_lists_every_accepted_value(capsys):
    with pytest.raises(SystemExit):
        main(["reconstruct", "--help"])
    text = capsys.readouterr().out
    assert "[anny|smplx]" in text and "[cpu|cuda]" in text
    assert "--posed-ply / --no-posed-ply" in text

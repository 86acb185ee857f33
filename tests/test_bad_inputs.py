"""Bad input, each case answered with one clear line naming the problem (file, frame, field),
exit code 2, and nothing half-written; odd but valid input (grey, RGBA, 16-bit, tiny or huge
frames, one frame, nobody, many people) is read correctly, with a note where it matters."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image
from videos import noise_video

from gush3r.cli import main

FAST = ["--no-videos", "--no-images", "--no-progress"]


def _error(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    errors = [line for line in err if ": error: " in line]
    assert len(errors) == 1, err  # one line
    return errors[0]


def _reconstruct(capsys, *args) -> tuple[int, str]:
    code = main(["reconstruct", *map(str, args), *FAST])
    return code, (_error(capsys) if code == 2 else capsys.readouterr().out)


def _frames(folder: Path, n: int = 3, size=(64, 48), seed: int = 0) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    for i in range(n):
        img = rng.integers(0, 256, (size[1], size[0], 3), dtype=np.uint8)
        Image.fromarray(img).save(folder / f"{i:03d}.png")
    return folder


# -- inputs that do not exist or are not frames -----------------------------------------------
def test_a_missing_input(tmp_path, capsys):
    code, err = _reconstruct(capsys, tmp_path / "nope.mp4", "--out", tmp_path / "o")
    assert code == 2 and "nope.mp4 does not exist" in err
    code, err = _reconstruct(capsys, str(tmp_path / "*.png"), "--out", tmp_path / "o")
    assert code == 2 and "matches no files" in err
    assert not (tmp_path / "o").exists()


def test_a_folder_without_images(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    (tmp_path / "empty" / "notes.txt").write_text("hi")
    code, err = _reconstruct(capsys, tmp_path / "empty", "--out", tmp_path / "o")
    assert code == 2 and "holds no images" in err and "empty" in err
    assert not (tmp_path / "o").exists()


def test_empty_truncated_and_non_video_files(tmp_path, capsys):
    (tmp_path / "zero.mp4").write_bytes(b"")
    code, err = _reconstruct(capsys, tmp_path / "zero.mp4", "--out", tmp_path / "o")
    assert code == 2 and "zero.mp4: empty file" in err
    (tmp_path / "text.mp4").write_text("this is not a video\n" * 50)
    code, err = _reconstruct(capsys, tmp_path / "text.mp4", "--out", tmp_path / "o")
    assert code == 2 and "cannot open as a video" in err
    data = noise_video(tmp_path / "good.mp4", 8).read_bytes()
    (tmp_path / "half.mp4").write_bytes(data[: len(data) // 2])  # no frame can be read
    code, err = _reconstruct(capsys, tmp_path / "half.mp4", "--out", tmp_path / "o")
    assert code == 2 and "half.mp4: the video is truncated" in err
    assert not (tmp_path / "o").exists()
    (tmp_path / "end.mp4").write_bytes(data[:-60])  # the index cut short: frames still decode
    code, out = _reconstruct(capsys, tmp_path / "end.mp4", "--out", tmp_path / "o")
    if code == 2:
        assert "end.mp4: the video is truncated" in out
    else:
        assert code == 0 and "end.mp4: the video is truncated" in out
        notes = json.loads((tmp_path / "o" / "summary.json").read_text())["notes"]
        assert any("truncated" in n for n in notes)


def test_a_one_frame_video_and_a_32pxnoise_video(tmp_path, capsys):
    code, out = _reconstruct(capsys, noise_video(tmp_path / "one.mp4", 1), "--out", tmp_path / "a")
    assert code == 0 and "one frame only" in out
    assert json.loads((tmp_path / "a" / "summary.json").read_text())["frames"] == 1
    code, out = _reconstruct(capsys, noise_video(tmp_path / "tiny.mp4", 2, (32, 32)), "--out",
                             tmp_path / "b")
    assert code == 0 and "32x32: upscaled" in out
    notes = json.loads((tmp_path / "b" / "summary.json").read_text())["notes"]
    assert any("upscaled" in n for n in notes)


def test_a_4000x3000_image_is_resized_with_a_note(tmp_path, capsys):
    y, x = np.mgrid[0:3000, 0:4000]
    img = np.stack([x % 256, y % 256, (x + y) % 256], -1).astype(np.uint8)
    Image.fromarray(img).save(tmp_path / "big.jpg", quality=80)
    code, out = _reconstruct(capsys, tmp_path / "big.jpg", "--out", tmp_path / "o")
    assert code == 0 and "4000x3000" in out and "resized to 256 px" in out
    cams = json.loads((tmp_path / "o" / "cameras.json").read_text())["frames"]
    assert (cams[0]["width"], cams[0]["height"]) == (256, 192)


# -- images of every kind ---------------------------------------------------------------------
def test_grey_rgba_16bit_and_palette_images_are_read_right(tmp_path):
    from gush3r.data.video import open_frames

    rng = np.random.default_rng(2)
    grey16 = rng.integers(0, 65536, (12, 16), dtype=np.uint16)
    Image.fromarray(grey16).save(tmp_path / "a16.png")
    rgb = rng.integers(0, 256, (12, 16, 3), dtype=np.uint8)
    rgba = np.concatenate([rgb, rng.integers(0, 256, (12, 16, 1), dtype=np.uint8)], -1)
    Image.fromarray(rgba, "RGBA").save(tmp_path / "b_rgba.png")
    grey8 = rng.integers(0, 256, (12, 16), dtype=np.uint8)
    Image.fromarray(grey8, "L").save(tmp_path / "c_grey.png")
    Image.fromarray(rgb).convert("P").save(tmp_path / "d_palette.png")
    frames = [f.rgb for f in open_frames(tmp_path)]
    assert torch.allclose(frames[0], torch.from_numpy(grey16 / 65535.0).float()[..., None]
                          .expand(-1, -1, 3), atol=1e-6)  # 16-bit grey: not 98 % white
    assert torch.allclose(frames[1], torch.from_numpy(rgb / 255.0).float(), atol=1e-6)
    assert torch.allclose(frames[2], torch.from_numpy(grey8 / 255.0).float()[..., None]
                          .expand(-1, -1, 3), atol=1e-6)
    palette = np.asarray(Image.open(tmp_path / "d_palette.png").convert("RGB"))
    assert torch.allclose(frames[3], torch.from_numpy(palette / 255.0).float(), atol=1e-6)


def test_frames_of_mixed_sizes_and_a_corrupt_frame_keep_the_frames_before(tmp_path, capsys):
    from gush3r.stream import Reconstruction

    mixed = _frames(tmp_path / "mixed", 3)
    Image.fromarray(np.zeros((40, 40, 3), np.uint8)).save(mixed / "003.png")
    code, err = _reconstruct(capsys, mixed, "--out", tmp_path / "m", "--save-every", "1")
    assert code == 2 and "frame 3" in err and "003.png" in err and "mixed sizes" in err
    assert "the 3 frames before it are saved" in err
    rec = Reconstruction.load(tmp_path / "m")
    assert len(rec) == 3 and not rec.complete
    corrupt = _frames(tmp_path / "corrupt", 5)
    (corrupt / "002.png").write_bytes(b"\x89PNG\r\n\x1a\n" + b"\0" * 40)
    code, err = _reconstruct(capsys, corrupt, "--out", tmp_path / "c")
    assert code == 2 and "frame 2" in err and "002.png: cannot read the image" in err
    assert len(Reconstruction.load(tmp_path / "c")) == 2
    summary = json.loads((tmp_path / "c" / "summary.json").read_text())
    assert summary["complete"] is False and "002.png" in summary["error"]


# -- Gaussian files and checkpoints -----------------------------------------------------------
def test_corrupt_and_non_finite_ply_files(tmp_path, capsys):
    from plyfile import PlyData, PlyElement

    from gush3r.io.ply import save_ply
    from gush3r.procedural import torus_scene

    save_ply(tmp_path / "ok.ply", torus_scene(200, seed=0))
    v = PlyData.read(str(tmp_path / "ok.ply"))["vertex"].data.copy()
    v["y"][5], v["opacity"][9] = np.nan, np.inf
    PlyData([PlyElement.describe(v, "vertex")]).write(str(tmp_path / "nan.ply"))
    for cmd in (["info"], ["render"]):
        assert main([*cmd, str(tmp_path / "nan.ply")]) == 2
        err = _error(capsys)
        assert "2 of 200 Gaussians have NaN or inf values (in y, opacity; first at vertex 5)" \
            in err
    data = (tmp_path / "ok.ply").read_bytes()
    (tmp_path / "cut.ply").write_bytes(data[: len(data) // 2])
    assert main(["info", str(tmp_path / "cut.ply")]) == 2
    assert "cut.ply" in _error(capsys)
    (tmp_path / "junk.ply").write_bytes(b"not a ply at all")
    assert main(["render", str(tmp_path / "junk.ply")]) == 2
    assert "junk.ply" in _error(capsys)
    assert not (tmp_path / "junk.png").exists()


def test_foreign_and_truncated_checkpoints(tmp_path, capsys):
    (tmp_path / "weights.safetensors").write_bytes(b"\x08\x00\x00\x00\x00\x00\x00\x00{}      ")
    assert main(["convert", str(tmp_path / "weights.safetensors"),
                 str(tmp_path / "o.safetensors")]) == 2
    err = capsys.readouterr().err
    assert "pickle" not in err and "weights.safetensors" in err  # not a pickle: no warning
    torch.save({"model": {"foo.weight": torch.zeros(3)}}, tmp_path / "foreign.pth")
    assert main(["convert", str(tmp_path / "foreign.pth")]) == 2
    err = capsys.readouterr().err
    assert "runs Python pickle" in err and "--preset" in err and "preset=" not in err
    data = (tmp_path / "foreign.pth").read_bytes()
    (tmp_path / "cut.pth").write_bytes(data[: len(data) // 2])
    code, err = _reconstruct(capsys, _frames(tmp_path / "f", 1), "--out", tmp_path / "o",
                             "--model", tmp_path / "cut.pth")
    assert code == 2 and "cut.pth" in err
    assert not (tmp_path / "o").exists()


# -- people -----------------------------------------------------------------------------------
def _synth(tmp_path: Path, people: int, seed: int, frames: int = 3) -> Path:
    from gush3r.data.synth import generate_sequence

    return generate_sequence(tmp_path / f"seq{seed}", frames, 256, 192, seed=seed,
                             people=(people, people), scene_kind="room")


def test_no_people_and_ten_people(tmp_path, capsys):
    empty = _synth(tmp_path, 0, 3)
    code, out = _reconstruct(capsys, empty / "rgb", "--out", tmp_path / "none")
    assert code == 0
    s = json.loads((tmp_path / "none" / "summary.json").read_text())
    nobody = s["people"]["tracks"] == 0
    assert nobody == ("no people were detected" in out)
    assert nobody == any("no people" in n for n in s["notes"])
    # ten people: two five-person sequences side by side (the generator makes at most 8)
    a, b = _synth(tmp_path, 5, 11), _synth(tmp_path, 5, 12)
    crowd = tmp_path / "crowd"
    crowd.mkdir()
    for i in range(3):
        left = np.asarray(Image.open(a / "rgb" / f"{i:06d}.png"))
        right = np.asarray(Image.open(b / "rgb" / f"{i:06d}.png"))
        Image.fromarray(np.concatenate([left, right], 1)).save(crowd / f"{i}.png")
    code, out = _reconstruct(capsys, crowd, "--out", tmp_path / "ten")
    assert code == 0
    s = json.loads((tmp_path / "ten" / "summary.json").read_text())
    assert s["frames"] == 3
    # every track the crowd gave has its canonical Gaussians and its body file
    bodies = sorted((tmp_path / "ten" / "humans").glob("track_*_bodies.npz"))
    assert len(bodies) == s["people"]["tracks"]
    assert len(sorted((tmp_path / "ten" / "humans").glob("track_*.ply"))) == len(bodies)
    seen = sum(len(np.load(b)["frame"]) for b in bodies)
    assert seen == round(s["people"]["mean_per_frame"] * 3)


# -- outputs ----------------------------------------------------------------------------------
def test_out_is_a_file_or_a_foreign_folder(tmp_path, capsys):
    frames = _frames(tmp_path / "f", 2)
    (tmp_path / "file").write_text("mine")
    code, err = _reconstruct(capsys, frames, "--out", tmp_path / "file")
    assert code == 2 and "is an existing file" in err
    assert (tmp_path / "file").read_text() == "mine"
    (tmp_path / "folder").mkdir()
    (tmp_path / "folder" / "thesis.tex").write_text("x")
    code, err = _reconstruct(capsys, frames, "--out", tmp_path / "folder")
    assert code == 2 and "not a gush3r reconstruction" in err and "thesis.tex" in err
    assert [p.name for p in (tmp_path / "folder").iterdir()] == ["thesis.tex"]
    code, err = _reconstruct(capsys, frames, "--out", tmp_path / "missing" / "deep")
    assert code == 2 and "does not exist" in err
    code, err = _reconstruct(capsys, "--resume", "--out", tmp_path / "folder")
    assert code == 2 and "not a gush3r reconstruction" in err


def test_bad_settings_name_the_option(tmp_path, capsys):
    frames = _frames(tmp_path / "f", 1)
    code, err = _reconstruct(capsys, frames, "--out", tmp_path / "o", "--body", "smplx")
    assert code == 2 and "--body smplx needs --smplx" in err
    with pytest.raises(SystemExit) as e:
        main(["reconstruct", str(frames), "--every", "0"])
    assert e.value.code == 2
    code, err = _reconstruct(capsys, "--out", tmp_path / "o")
    assert code == 2 and "INPUT" in err


# -- synth ------------------------------------------------------------------------------------
def test_synth_reruns_negative_seeds_and_people_limits(tmp_path, capsys):
    args = ["synth", "--out", str(tmp_path), "--frames", "2", "--size", "32x24", "--people",
            "1", "--no-progress"]
    assert main(args) == 0
    (seq,) = [p for p in tmp_path.iterdir() if p.is_dir()]
    stamp = (seq / "meta.json").stat().st_mtime_ns
    assert main(args) == 0  # the same settings: kept (resuming)
    assert (seq / "meta.json").stat().st_mtime_ns == stamp
    assert main([*args[:4], "3", *args[5:]]) == 2  # other settings over finished data
    err = _error(capsys)
    assert "other settings" in err and "frames 2 (asked 3)" in err and "--overwrite" in err
    assert (seq / "meta.json").stat().st_mtime_ns == stamp
    assert main([*args[:4], "3", *args[5:], "--overwrite"]) == 0
    assert json.loads((seq / "meta.json").read_text())["num_frames"] == 3
    with pytest.raises(SystemExit) as e:
        main(["synth", "--seed", "-3"])
    assert e.value.code == 2
    assert main(["synth", "--out", str(tmp_path / "x"), "--people", "9", "--no-progress"]) == 2
    assert "between 0 and 8 people" in _error(capsys)


def test_ctrl_c_keeps_the_frames_done(demo_frames, tmp_path):
    """A real SIGINT to a running `gush3r reconstruct`: exit code 130, the frames done so far
    saved (incomplete), and `--resume` finishes the job."""
    import os
    import shutil
    import signal
    import subprocess
    import sys
    import time

    frames = tmp_path / "frames"
    frames.mkdir()
    for k in range(5):  # 30 frames: long enough to be interrupted
        for i, f in enumerate(sorted(demo_frames.glob("*.png"))):
            shutil.copy(f, frames / f"{6 * k + i:03d}.png")
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "gush3r", "--threads", "1", "reconstruct", str(frames),
           "--out", str(out), "--save-every", "1", *FAST]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        end = time.monotonic() + 240
        while not (out / "manifest.json").is_file():
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < end, "no save within 240 s"
            time.sleep(0.1)
        proc.send_signal(signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, stderr
    assert "gush3r reconstruct: interrupted" in stderr and "--resume" in stdout
    m = json.loads((out / "manifest.json").read_text())
    assert m["complete"] is False and 1 <= m["frames"] < 30
    assert main(["reconstruct", "--resume", "--out", str(out), "--no-progress"]) == 0
    assert json.loads((out / "manifest.json").read_text())["frames"] == 30

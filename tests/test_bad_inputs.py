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
    # --confirm 1/1: every detection a person at once, so at least as many people-frames
    code, out = _reconstruct(capsys, crowd, "--out", tmp_path / "ten-all", "--confirm", "1/1")
    assert code == 0
    every = json.loads((tmp_path / "ten-all" / "summary.json").read_text())["people"]
    assert every["mean_per_frame"] > s["people"]["mean_per_frame"]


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
    for bad in ("3/2", "0/4", "2"):
        code, err = _reconstruct(capsys, frames, "--out", tmp_path / "o", "--confirm", bad)
        assert code == 2 and "--confirm must be N/M" in err, bad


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


# -- what a user owns is never lost ([safe-outputs]) ------------------------------------------
def _tree(folder: Path) -> dict[str, bytes]:
    return {p.relative_to(folder).as_posix(): p.read_bytes()
            for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture
def result(tmp_path, capsys):
    """A finished reconstruction of 2 frames in tmp_path/R, and its frames."""
    frames = _frames(tmp_path / "f", 2)
    code, out = _reconstruct(capsys, frames, "--out", tmp_path / "R")
    assert code == 0, out
    return tmp_path / "R", frames


def test_a_previous_result_is_replaced_only_with_overwrite(result, tmp_path, capsys):
    R, frames = result
    before = _tree(R)
    other = _frames(tmp_path / "g", 3, seed=1)
    code, err = _reconstruct(capsys, other, "--out", R)
    assert code == 2 and "--overwrite" in err and "--resume" in err and "2 frames" in err
    assert _tree(R) == before  # untouched
    code, _ = _reconstruct(capsys, other, "--out", R, "--overwrite")
    assert code == 0
    m = json.loads((R / "manifest.json").read_text())
    assert m["frames"] == 3 and m["meta"]["input"] == str(other.resolve())
    summary = json.loads((R / "summary.json").read_text())
    assert set(summary["files"]) >= {"summary.json", "cameras.json", "transforms.json"}
    # every file of the folder is listed by a ledger: a later --overwrite may remove it
    from gush3r.io.outputs import foreign_entries, owned_files
    from gush3r.stream.result_files import result_files

    assert foreign_entries(R, owned_files(R, result_files(R))) == []
    code, err = _reconstruct(capsys, other, "--out", R, "--overwrite", "--resume")
    assert code == 2 and "not both" in err


def test_overwrite_never_deletes_what_gush3r_did_not_write(result, tmp_path, capsys):
    R, frames = result
    mine = _frames(R / "myframes", 2, seed=3)
    (R / "NOTES.txt").write_text("x")
    before = _tree(R)
    code, err = _reconstruct(capsys, mine, "--out", R, "--overwrite")
    assert code == 2 and "inside --out" in err
    code, err = _reconstruct(capsys, frames, "--out", R, "--overwrite")
    assert code == 2 and "NOTES.txt" in err and "myframes/000.png" in err
    assert "nothing was written" in err
    assert _tree(R) == before
    # resuming would swap the folder too: it refuses the same way
    code, err = _reconstruct(capsys, "--resume", "--out", R)
    assert code == 2 and "NOTES.txt" in err
    assert _tree(R) == before


def test_a_failed_replacement_keeps_the_previous_result_whole(result, tmp_path, capsys,
                                                              monkeypatch):
    """The disk fills during the first save of the replacing run (a fault-injecting writer):
    the previous result is whole, nothing of the new input is beside it, and `info` and
    `--resume` agree on what the folder is."""
    import errno

    import gush3r.stream.result_files as recon

    R, frames = result
    before = _tree(R)
    real = recon.atomic_write_bytes

    def full(path, chunks):
        if Path(path).name == "scene_map.safetensors":
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(path, chunks)

    monkeypatch.setattr(recon, "atomic_write_bytes", full)
    other = _frames(tmp_path / "g", 3, seed=1)
    code, err = _reconstruct(capsys, other, "--out", R, "--overwrite")
    assert code == 2
    assert "No space left on device" in err and "still holds the previous result" in err
    assert _tree(R) == before
    assert not list(tmp_path.glob(".R.*"))  # no partial save or lock left beside it
    monkeypatch.setattr(recon, "atomic_write_bytes", real)
    assert main(["info", str(R)]) == 0
    out = capsys.readouterr().out
    assert "2 frames, complete" in out and "incomplete" not in out
    assert main(["reconstruct", "--resume", "--out", str(R), "--no-progress"]) == 0
    assert "is complete (2 frames): nothing to resume" in capsys.readouterr().out


def test_a_disk_that_fills_mid_run_on_a_real_small_file_system(tmp_path, capsys):
    """A 3 MB tmpfs: the run fails at a save with the OS's words, and what is left is either
    nothing or a marked partial result of this run (never a mix)."""
    import subprocess

    mnt = tmp_path / "small"
    mnt.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=3m", "tmpfs", str(mnt)],
                      capture_output=True).returncode != 0:
        pytest.skip("cannot mount a tmpfs here (needs root and CAP_SYS_ADMIN)")
    try:
        frames = _frames(tmp_path / "f", 3, size=(96, 64))
        code, err = _reconstruct(capsys, frames, "--out", mnt / "R", "--save-every", "1")
        assert code == 2 and "No space left on device" in err, err
        if (mnt / "R" / "manifest.json").is_file():
            m = json.loads((mnt / "R" / "manifest.json").read_text())
            assert m["complete"] is False
            assert m["meta"]["input"] == str(frames.resolve())
        assert not [p for p in mnt.iterdir() if p.name.startswith(".R.")]
    finally:
        subprocess.run(["umount", str(mnt)], check=False)


def test_read_only_and_full_file_systems_are_named_before_the_work(tmp_path, capsys,
                                                                   monkeypatch):
    import errno
    import importlib
    import shutil
    from collections import namedtuple

    import gush3r.io.outputs as outputs

    app = importlib.import_module("gush3r.app.reconstruct")  # the package's name is the function

    def never(*a, **k):
        raise AssertionError("the model was loaded before the output was checked")

    monkeypatch.setattr(app, "_load_model", never)
    frames = _frames(tmp_path / "f", 2)

    def read_only(*a, **k):
        raise OSError(errno.EROFS, "Read-only file system")

    with monkeypatch.context() as m:
        m.setattr(outputs.tempfile, "mkstemp", read_only)
        code, err = _reconstruct(capsys, frames, "--out", tmp_path / "R")
    assert code == 2 and "Read-only file system" in err and str(tmp_path) in err
    Usage = namedtuple("Usage", "total used free")
    with monkeypatch.context() as m:
        m.setattr(outputs.shutil, "disk_usage", lambda p: Usage(10**9, 10**9 - 1000, 1000))
        code, err = _reconstruct(capsys, frames, "--out", tmp_path / "R")
    assert code == 2 and "No space left on device" in err and "only 0 MB are free" in err
    assert not (tmp_path / "R").exists()
    assert shutil.disk_usage(tmp_path).free > 1000  # the real one, restored


def test_a_read_only_folder_is_named(tmp_path, capsys):
    import os

    if os.geteuid() == 0:
        pytest.skip("root writes into read-only folders (the injected case above covers it)")
    frames = _frames(tmp_path / "f", 2)
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        code, err = _reconstruct(capsys, frames, "--out", ro / "R")
    finally:
        ro.chmod(0o755)
    assert code == 2 and "Permission denied" in err


_HOLD = """
import sys, time
from gush3r.io.outputs import output_lock
with output_lock(sys.argv[1], "a test holder"):
    print("held", flush=True)
    time.sleep(120)
"""


def test_one_writer_per_folder(tmp_path, capsys):
    """A second writer (another process) exits 2 naming the holder; the library refuses too;
    the lock of a killed process is taken over."""
    import subprocess
    import sys

    from gush3r.io.outputs import OutputLocked, lock_path
    from gush3r.stream import Reconstruction

    R = tmp_path / "R"
    frames = _frames(tmp_path / "f", 2)
    holder = subprocess.Popen([sys.executable, "-c", _HOLD, str(R)], stdout=subprocess.PIPE,
                              text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        code, err = _reconstruct(capsys, frames, "--out", R)
        assert code == 2 and f"pid {holder.pid}" in err and "a test holder" in err
        with pytest.raises(OutputLocked, match=f"pid {holder.pid}"):
            Reconstruction(0).save(R)
        assert not R.exists()
        holder.kill()  # SIGKILL: its lock file stays, its lock goes with it
        holder.wait(10)
        assert lock_path(R).exists()
        code, out = _reconstruct(capsys, frames, "--out", R)
        assert code == 0, out
        assert not lock_path(R).exists()  # released at the end
    finally:
        if holder.poll() is None:
            holder.kill()


def test_two_reconstruct_runs_into_one_folder(tmp_path):
    """Two real `gush3r reconstruct` processes two seconds apart: one writes, the other exits
    2 at once naming it, and the folder holds one run's result."""
    import subprocess
    import sys
    import time

    frames = _frames(tmp_path / "f", 6, size=(96, 64))
    R = tmp_path / "R"
    cmd = [sys.executable, "-m", "gush3r", "--threads", "1", "reconstruct", str(frames),
           "--out", str(R), *FAST]
    first = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        from gush3r.io.outputs import lock_path

        end = time.monotonic() + 120
        while not lock_path(R).exists():
            assert first.poll() is None, first.communicate()
            assert time.monotonic() < end
            time.sleep(0.05)
        second = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
        assert second.returncode == 2, second.stderr
        lines = second.stderr.strip().splitlines()
        assert len(lines) == 1 and f"pid {first.pid}" in lines[0], lines
        assert first.wait(300) == 0, first.communicate()
    finally:
        if first.poll() is None:
            first.kill()
    m = json.loads((R / "manifest.json").read_text())
    assert m["complete"] and m["frames"] == 6


def test_resume_refuses_what_it_cannot_continue(tmp_path, capsys):
    frames = _frames(tmp_path / "f", 3)
    R = tmp_path / "R"
    assert main(["reconstruct", str(frames), "--out", str(R), "--max-frames", "2",
                 *FAST]) == 0
    m = json.loads((R / "manifest.json").read_text())
    m["complete"] = False  # as if interrupted after frame 2 of 3
    (R / "manifest.json").write_text(json.dumps(m))
    _frames(frames, 4)  # the folder now has a fourth frame
    code, err = _reconstruct(capsys, "--resume", "--out", R)
    assert code == 2 and "has changed since" in err and "--overwrite" in err
    import shutil

    shutil.rmtree(frames)
    code, err = _reconstruct(capsys, "--resume", "--out", R)
    assert code == 2 and "is gone" in err


def test_resume_writes_missing_outputs_and_says_no_speed(result, capsys):
    """A stream that finished but whose outputs did not: `info` says so, and `--resume` writes
    them without inventing a speed."""
    R, _ = result
    s = json.loads((R / "summary.json").read_text())
    s["complete"] = False
    (R / "summary.json").write_text(json.dumps(s))
    assert main(["info", str(R)]) == 0
    assert "its outputs are not" in capsys.readouterr().out
    assert main(["reconstruct", "--resume", "--out", str(R), "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "no new frames this run" in out and "frames/s" not in out
    s = json.loads((R / "summary.json").read_text())
    assert s["complete"] and s["fps"] is None
    assert main(["info", str(R)]) == 0
    assert "2 frames, complete" in capsys.readouterr().out


def test_convert_frames_twice_and_the_readme_slice(demo_dir, tmp_path, capsys):
    rec = demo_dir / "reconstruction"
    dst = tmp_path / "frames_ply"
    assert main(["convert", str(rec), str(dst), "--frames", "0:100:2"]) == 0  # cut at 6
    assert sorted(p.name for p in dst.glob("*.ply")) == [
        "frame_000000.ply", "frame_000002.ply", "frame_000004.ply"]
    assert main(["convert", str(rec), str(dst), "--frames", "1:3"]) == 2
    assert "--overwrite" in _error(capsys)
    assert main(["convert", str(rec), str(dst), "--frames", "1:3", "--overwrite"]) == 0
    assert sorted(p.name for p in dst.glob("*.ply")) == ["frame_000001.ply",
                                                         "frame_000002.ply"]
    (dst / "mine.txt").write_text("x")
    assert main(["convert", str(rec), str(dst), "--overwrite"]) == 2
    assert "mine.txt" in _error(capsys)
    assert (dst / "mine.txt").read_text() == "x"
    assert main(["convert", str(rec), str(dst), "--frames", "9:12"]) == 2
    assert "inside 0..5" in _error(capsys)


def test_single_file_outputs_need_overwrite(tmp_path, capsys):
    from gush3r.io.ply import save_ply
    from gush3r.procedural import torus_scene

    ply = save_ply(tmp_path / "s.ply", torus_scene(300, seed=1))
    png = tmp_path / "s.png"
    png.write_bytes(b"mine")
    assert main(["render", str(ply), "--size", "32x24"]) == 2
    assert "--overwrite" in _error(capsys) and png.read_bytes() == b"mine"
    assert main(["render", str(ply), "--size", "32x24", "--overwrite"]) == 0
    assert png.read_bytes()[:4] == b"\x89PNG"
    capsys.readouterr()
    splat = tmp_path / "s.splat"
    splat.write_bytes(b"mine")
    assert main(["convert", str(ply), str(splat)]) == 2
    assert "--overwrite" in _error(capsys) and splat.read_bytes() == b"mine"
    (tmp_path / "r.json").write_text("{}")
    assert main(["eval", "speed", "--data", str(tmp_path), "--out",
                 str(tmp_path / "r.json")]) == 2
    assert "--overwrite" in _error(capsys)
    assert (tmp_path / "r.json").read_text() == "{}"


def test_a_render_too_big_for_memory_is_refused_at_once(tmp_path, capsys, monkeypatch):
    import gush3r.render.budget as budget
    from gush3r.io.ply import save_ply
    from gush3r.procedural import torus_scene

    ply = save_ply(tmp_path / "s.ply", torus_scene(300, seed=1))
    monkeypatch.setattr(budget, "available_memory_bytes", lambda: 2 * 10**9)
    assert main(["render", str(ply), "--size", "8000x8000"]) == 2
    err = _error(capsys)
    assert "--size 8000x8000" in err and "GB of memory" in err and "2.0 GB" in err
    assert not (tmp_path / "s.png").exists()
    assert budget.render_bytes(100, 50, 10) == 100 * 50 * budget.BYTES_PER_PIXEL \
        + 10 * budget.BYTES_PER_GAUSSIAN
    monkeypatch.setattr(budget, "available_memory_bytes", lambda: None)
    budget.check_render_fits(10**6, 10**6, 1)  # unknown memory: no refusal


def test_an_unexpected_error_is_one_line_and_a_log(tmp_path, capsys, monkeypatch):
    import gush3r.io.ply as ply_io

    def broken(path):
        raise TypeError("a bug deep inside")

    monkeypatch.setenv("GUSH3R_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setattr(ply_io, "load_ply", broken)
    assert main(["info", str(tmp_path / "x.ply")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "gush3r info: unexpected error: TypeError: a bug deep inside" \
        in err[0] and "--debug" in err[0]
    (log,) = (tmp_path / "cache" / "logs").glob("info-*.log")
    assert "Traceback" in log.read_text() and "a bug deep inside" in log.read_text()
    with pytest.raises(TypeError, match="deep inside"):
        main(["--debug", "info", str(tmp_path / "x.ply")])


def test_train_and_demo_folders_need_resume_or_overwrite(demo_dir, tmp_path, capsys):
    from gush3r.app.demo import _check_demo_folder, demo_files
    from gush3r.io.outputs import foreign_entries
    from gush3r.train.trainer import check_run_folder, run_files

    run = tmp_path / "run"
    (run / "images" / "val").mkdir(parents=True)
    for name in ("checkpoint.pt", "config.json", "log.jsonl", "images/val/step_0000010.png",
                 "notes.md"):
        (run / name).write_text("x")
    assert main(["train", "prior", "--out", str(run), "--steps", "1", "--no-progress"]) == 2
    assert "--resume" in _error(capsys) and (run / "checkpoint.pt").exists()
    check_run_folder(run, resume=True, overwrite=False)  # continuing is allowed
    assert run_files(run) == {"checkpoint.pt", "config.json", "log.jsonl",
                              "images/val/step_0000010.png"}
    check_run_folder(run, resume=False, overwrite=True)
    assert sorted(p.relative_to(run).as_posix() for p in run.rglob("*")) == ["notes.md"]
    # the demo: every file of a demo folder is the demo's; a second run needs --overwrite
    assert foreign_entries(demo_dir, demo_files(demo_dir)) == []
    with pytest.raises(FileExistsError, match="--overwrite"):
        _check_demo_folder(demo_dir, overwrite=False)
    import shutil

    copy = tmp_path / "demo"
    shutil.copytree(demo_dir, copy)
    (copy / "input" / "mine.txt").write_text("x")
    with pytest.raises(FileExistsError, match="input/mine.txt"):
        _check_demo_folder(copy, overwrite=True)
    (copy / "input" / "mine.txt").unlink()
    _check_demo_folder(copy, overwrite=True)
    assert not any(p.is_file() for p in copy.rglob("*"))

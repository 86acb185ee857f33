"""The application: `gush3r demo` and `gush3r reconstruct` write every output, readable by
other tools (plyfile's INRIA layout, decodable videos with the right frame counts, OpenCV and
nerfstudio cameras), resume after an interruption, and `gush3r convert` moves Gaussians between
formats."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from videos import write_video

from gush3r.cli import main
from gush3r.io.jsonfile import read_json, write_json
from gush3r.io.video import VideoWriter, count_video_frames

INRIA = ["x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity", "scale_0", "scale_1",
         "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]


def _inria_count(path: Path) -> int:
    from plyfile import PlyData

    ply = PlyData.read(str(path))
    names = [p.name for p in ply["vertex"].properties]
    assert names[:3] == ["x", "y", "z"] and set(INRIA) <= set(names), names
    v = ply["vertex"].data
    assert np.isfinite(np.stack([v[n] for n in INRIA])).all()
    return len(v)


def test_demo_writes_every_output(demo_dir):
    from gush3r.io.image import load_image
    from gush3r.stream import Reconstruction

    rec_dir = demo_dir / "reconstruction"
    summary = read_json(rec_dir / "summary.json")
    assert summary["complete"] and summary["frames"] == 6 and summary["error"] is None
    assert summary["versions"]["gush3r"] and summary["fps"]["total"] > 0
    assert _inria_count(rec_dir / "scene.ply") == summary["scene_gaussians"] > 10_000
    rec = Reconstruction.load(rec_dir)
    assert len(rec) == 6 and rec.complete
    # people: one canonical PLY (one Gaussian per Anny vertex) and one body file per track
    assert summary["people"]["tracks"] == len(rec.tracks) >= 1
    for tid in rec.tracks:
        assert _inria_count(rec_dir / "humans" / f"track_{tid}.ply") == \
            rec.canonical(tid).num
        z = np.load(rec_dir / "humans" / f"track_{tid}_bodies.npz")
        seen = [t for t in range(6) if any(h.track_id == tid for h in rec.frame(t).humans)]
        assert z["frame"].tolist() == seen
        assert z["rotations"].shape[1:] == rec.frame(seen[0]).humans[0].body.rotations.shape[1:]
        assert z["c2w"].shape == (len(seen), 4, 4) and str(z["body_model"]) == "anny"
    # cameras: OpenCV c2w per frame, the first at the origin; nerfstudio's in OpenGL axes
    cams = read_json(rec_dir / "cameras.json")["frames"]
    assert [c["frame"] for c in cams] == list(range(6))
    for c in cams:
        R = np.array(c["c2w"])[:3, :3]
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-5)  # rigid
    assert np.allclose(cams[0]["c2w"], np.eye(4), atol=0.05)  # the world is near camera 0
    tr = read_json(rec_dir / "transforms.json")
    assert tr["camera_model"] == "OPENCV" and len(tr["frames"]) == 6
    for c, f in zip(cams, tr["frames"], strict=True):
        assert np.allclose(np.array(f["transform_matrix"]),
                           np.array(c["c2w"]) @ np.diag([1.0, -1.0, -1.0, 1.0]))
        image = load_image(rec_dir / f["file_path"])
        assert image.shape == (f["h"], f["w"], 3) == (c["height"], c["width"], 3)
        assert torch.allclose(torch.tensor(c["K"], dtype=torch.float64),
                              rec.camera(c["frame"]).K.double())
    # videos: input | render per input frame; the orbit at least 24 frames
    assert count_video_frames(rec_dir / "render_input.mp4") == 6
    assert count_video_frames(rec_dir / "orbit.mp4") == 24
    # the picture: input | reconstruction | novel view | depth, each 256x192
    picture = load_image(demo_dir / "demo.png")
    assert picture.shape == (192, 4 * 256, 3)
    panels = picture.reshape(192, 4, 256, 3)
    assert all(float(panels[:, i].std()) > 0.03 for i in range(4))  # none is blank
    # the reconstruction from the input camera looks like the input (it is trained)
    err = (panels[20:, 0] - panels[20:, 1]).abs().mean()
    assert float(err) < 0.15
    assert read_json(demo_dir / "demo.json")["reconstruction"]["frames"] == 6


def test_demo_refuses_a_foreign_folder(tmp_path, capsys):
    (tmp_path / "mine.txt").write_text("x")
    assert main(["demo", "--out", str(tmp_path), "--no-progress"]) == 2
    assert "not a gush3r demo" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mine.txt"]


def _video_of(frames: Path, path: Path) -> Path:
    from gush3r.data.video import open_frames

    return write_video(path, (f.rgb for f in open_frames(frames)))


def test_reconstruct_a_video_with_posed_people(demo_frames, tmp_path, capsys):
    from gush3r.stream import Reconstruction

    video = _video_of(demo_frames, tmp_path / "clip.mp4")
    out = tmp_path / "rec"
    assert main(["reconstruct", str(video), "--out", str(out), "--every", "2", "--posed-ply",
                 "--no-videos", "--no-progress", "--drop-unconfirmed", "1",
                 "--max-scene-gaussians", "20000"]) == 0
    text = capsys.readouterr().out
    assert "3 frames" in text and "scene.ply" in text
    rec = Reconstruction.load(out)
    assert len(rec) == 3
    cams = read_json(out / "cameras.json")["frames"]
    assert [c["source_index"] for c in cams] == [0, 2, 4]
    assert [c["timestamp_s"] for c in cams] == pytest.approx([0.0, 0.2, 0.4])
    posed = sorted((out / "humans" / "posed").glob("*.ply"))
    assert len(posed) == sum(len(rec.frame(t).humans) for t in range(3))
    assert not (out / "render_input.mp4").exists() and not (out / "orbit.mp4").exists()
    summary = read_json(out / "summary.json")
    assert summary["input"]["kind"] == "video" and summary["settings"]["every"] == 2
    assert "orbit.mp4" not in summary["outputs"] and "cameras.json" in summary["outputs"]
    # the memory bound: what it was and what it dropped
    m = summary["scene_map"]
    assert m["drop_unconfirmed_after"] == 1 and m["max_gaussians"] == 20000
    assert m["voxels"] == summary["scene_gaussians"] == len(rec.scene_map) <= 20000
    assert m["dropped_unconfirmed"] > 0 and m["dropped_by_cap"] >= 0
    assert _inria_count(out / "scene.ply") == m["voxels"]


def test_reconstruct_a_glob_then_replace_it(demo_frames, tmp_path):
    out = tmp_path / "rec"
    args = ["reconstruct", str(demo_frames / "*.png"), "--out", str(out), "--max-frames", "2",
            "--no-videos", "--no-images", "--no-progress"]
    assert main(args) == 0
    tr = read_json(out / "transforms.json")
    assert len(tr["frames"]) == 2 and "file_path" not in tr["frames"][0]
    assert not (out / "images").exists()
    assert main(args[:5] + ["1"] + args[6:]) == 2  # a previous result: not silently
    assert read_json(out / "summary.json")["frames"] == 2
    assert main(args[:5] + ["1"] + args[6:] + ["--overwrite"]) == 0  # replaced when asked
    assert read_json(out / "summary.json")["frames"] == 1


def test_an_interrupted_run_keeps_its_frames_and_resumes(demo_frames, tmp_path, monkeypatch,
                                                         capsys):
    from gush3r.stream import Reconstruction, StreamingReconstructor

    common = ["--no-videos", "--no-images", "--no-progress", "--save-every", "2"]
    full = tmp_path / "full"
    assert main(["reconstruct", str(demo_frames), "--out", str(full), *common]) == 0
    step = StreamingReconstructor.step
    calls = []

    def interrupted(self, frame):
        calls.append(1)
        if len(calls) == 4:
            raise KeyboardInterrupt
        return step(self, frame)

    out = tmp_path / "cut"
    with monkeypatch.context() as m:
        m.setattr(StreamingReconstructor, "step", interrupted)
        assert main(["reconstruct", str(demo_frames), "--out", str(out), *common]) == 130
    captured = capsys.readouterr()
    assert "interrupted" in captured.err and "--resume" in captured.out
    cut = Reconstruction.load(out)
    assert len(cut) == 3 and not cut.complete
    assert read_json(out / "summary.json")["complete"] is False
    assert main(["reconstruct", "--resume", "--out", str(out), "--no-progress"]) == 0
    done, ref = Reconstruction.load(out), Reconstruction.load(full)
    assert len(done) == 6 and done.complete
    for t in range(6):
        assert torch.allclose(done.camera(t).c2w, ref.camera(t).c2w, atol=1e-4)
    assert done.scene_gaussians().num == ref.scene_gaussians().num
    assert main(["reconstruct", "--resume", "--out", str(out), "--no-progress"]) == 0
    assert "nothing to resume" in capsys.readouterr().out


def test_convert_between_ply_splat_and_frames(demo_dir, tmp_path, capsys):
    from gush3r.io.ply import load_ply
    from gush3r.io.splat import load_splat
    from gush3r.stream import Reconstruction

    rec_dir = demo_dir / "reconstruction"
    splat = tmp_path / "scene.splat"
    assert main(["convert", str(rec_dir / "scene.ply"), str(splat)]) == 0
    n = load_ply(rec_dir / "scene.ply").num
    assert load_splat(splat).num == n
    back = tmp_path / "back.ply"
    assert main(["convert", str(splat), str(back)]) == 0
    assert _inria_count(back) == n
    assert "pickle" not in capsys.readouterr().err
    frames = tmp_path / "frames"
    assert main(["convert", str(rec_dir), str(frames), "--frames", "1:6:2"]) == 0
    names = sorted(p.name for p in frames.iterdir())
    assert names == ["frame_000001.ply", "frame_000003.ply", "frame_000005.ply", "frames.json"]
    ledger = read_json(frames / "frames.json")
    assert ledger["complete"] and ledger["frames"] == [1, 3, 5]
    assert sorted(ledger["files"]) == names
    rec = Reconstruction.load(rec_dir)
    for t in (1, 3, 5):
        people = sum(g.num for g in rec.humans_at(t).values())
        assert _inria_count(frames / f"frame_{t:06d}.ply") == n + people
    people_only = tmp_path / "people"
    assert main(["convert", str(rec_dir), str(people_only), "--frames", "2", "--no-scene"]) == 0
    assert _inria_count(people_only / "frame_000002.ply") == \
        sum(g.num for g in rec.humans_at(2).values())
    assert main(["convert", str(rec_dir), str(frames), "--frames", "7:9"]) == 2
    assert "A inside 0..5" in capsys.readouterr().err
    from gush3r.app.convert import parse_frame_range

    assert parse_frame_range("5:9", 6) == range(5, 6)  # a stop past the end: as a slice
    assert parse_frame_range("0:100:10", 24) == range(0, 24, 10)


def test_video_writer_is_atomic_and_pads_odd_sizes(tmp_path):
    path = tmp_path / "v.mp4"
    with VideoWriter(path, 12.0) as video:
        for _ in range(5):
            video.write(torch.rand(31, 47, 3))
    assert count_video_frames(path) == 5
    import av

    with av.open(str(path)) as c:
        s = c.streams.video[0]
        assert (s.width, s.height) == (48, 32)
    bad = tmp_path / "bad.mp4"
    with pytest.raises(ValueError, match="frame 1 is 8x8"):
        with VideoWriter(bad, 10.0) as video:
            video.write(np.zeros((16, 16, 3), np.uint8))
            video.write(np.zeros((8, 8, 3), np.uint8))
    assert not bad.exists() and not list(tmp_path.glob(".bad*"))


def test_frame_ranges_and_cameras_conventions():
    from gush3r.app.convert import parse_frame_range
    from gush3r.app.exports import OPENCV_TO_OPENGL

    assert parse_frame_range(None, 5) == range(5)
    assert parse_frame_range("1:4", 5) == range(1, 4)
    assert parse_frame_range(":", 5) == range(5)
    assert parse_frame_range("0:5:2", 5) == range(0, 5, 2)
    assert parse_frame_range("3", 5) == range(3, 4)
    for bad in ("5", "3:2", "a:b", "1:2:0", "1:2:3:4"):
        with pytest.raises(ValueError, match="--frames"):
            parse_frame_range(bad, 5)
    # a camera looking down +z (OpenCV) looks down -z in OpenGL axes
    assert (OPENCV_TO_OPENGL @ np.array([0, 0, 1.0, 0]))[2] == -1.0


def test_info_describes_a_reconstruct_result(demo_dir, capsys):
    assert main(["info", str(demo_dir / "reconstruction")]) == 0
    out = capsys.readouterr().out
    assert "gush3r reconstruction, 6 frames, complete" in out
    assert "gush3r reconstruct: 6 frames at" in out and "people" in out


def test_nerfstudio_cameras_see_what_opencv_cameras_see(demo_dir):
    """Independently of the conversion formula: a point 2 m in front of an input camera and
    to its right and below it (OpenCV) is in front (-z), right (+x) and below (-y) in the
    nerfstudio camera, and K_source maps it to the same place in the source frame."""
    rec_dir = demo_dir / "reconstruction"
    cams = read_json(rec_dir / "cameras.json")
    tr = read_json(rec_dir / "transforms.json")
    crop = cams["network_crop"]
    assert crop["source_size"] == [256, 192] and crop["resized_size"] == [256, 192]
    for c, f in zip(cams["frames"], tr["frames"], strict=True):
        p_cam = np.array([0.3, 0.2, 2.0, 1.0])
        world = np.array(c["c2w"]) @ p_cam
        gl = np.linalg.inv(np.array(f["transform_matrix"])) @ world
        assert gl[2] == pytest.approx(-2.0) and gl[0] > 0 and gl[1] < 0
        uv = np.array(c["K"]) @ p_cam[:3]
        uv_src = np.array(c["K_source"]) @ p_cam[:3]
        x0, y0 = crop["crop_box"]
        assert uv_src[:2] / uv_src[2] == pytest.approx(uv[:2] / uv[2] + [x0, y0])


def test_the_orbit_camera_keeps_looking_at_its_pivot():
    from gush3r.app.videos import orbit_camera_at
    from gush3r.camera import Camera

    torch.manual_seed(0)
    q, _ = torch.linalg.qr(torch.randn(3, 3, dtype=torch.float64))
    c2w = torch.eye(4, dtype=torch.float64)
    c2w[:3, :3] = q * torch.sign(torch.det(q))
    c2w[:3, 3] = torch.randn(3, dtype=torch.float64)
    cam = Camera(torch.tensor([[100.0, 0, 64], [0, 100.0, 48], [0, 0, 1]],
                              dtype=torch.float64), c2w, 128, 96)
    d = 3.0
    pivot = (c2w @ torch.tensor([0, 0, d, 1.0], dtype=torch.float64))[:3]
    for angle in (-25.0, 0.0, 10.0, 25.0):
        new = orbit_camera_at(cam, angle, d, pull_back=0.25)
        uv, z = new.project(pivot[None])
        assert torch.allclose(uv[0], torch.tensor([64.0, 48.0], dtype=torch.float64))
        assert float(z[0]) == pytest.approx(1.25 * d)  # pulled back by a quarter
        cos = float(new.c2w[:3, 2] @ c2w[:3, 2])
        assert np.degrees(np.arccos(min(cos, 1.0))) == pytest.approx(abs(angle), abs=1e-6)
        R = new.c2w[:3, :3]
        assert torch.allclose(R.T @ R, torch.eye(3, dtype=torch.float64), atol=1e-12)


def test_an_interruption_while_writing_outputs_resumes_them(demo_frames, tmp_path,
                                                            monkeypatch, capsys):
    import gush3r.app.videos as videos

    out = tmp_path / "rec"

    def broken(*args, **kwargs):
        raise KeyboardInterrupt

    with monkeypatch.context() as m:
        m.setattr(videos, "write_orbit_video", broken)
        assert main(["reconstruct", str(demo_frames), "--out", str(out), "--max-frames", "3",
                     "--no-progress", "--orbit-frames", "4"]) == 130
    summary = read_json(out / "summary.json")
    assert summary["complete"] is False and "being written" in summary["error"]
    assert not (out / "orbit.mp4").exists()
    assert main(["reconstruct", "--resume", "--out", str(out), "--max-frames", "3"]) == 2
    assert "not --max-frames" in capsys.readouterr().err
    assert main(["reconstruct", "--resume", "--out", str(out), "--no-progress",
                 "--orbit-frames", "5"]) == 0
    assert "writing its outputs" in capsys.readouterr().out
    assert read_json(out / "summary.json")["complete"] is True
    assert count_video_frames(out / "orbit.mp4") == 5
    assert count_video_frames(out / "render_input.mp4") == 3


def test_write_json_is_atomic_and_writes_numbers(tmp_path):
    path = write_json(tmp_path / "x.json", {"a": np.float32(1.5), "b": torch.arange(3),
                                            "c": torch.tensor(2.0), "d": [np.int64(4)]})
    assert read_json(path) == {"a": 1.5, "b": [0, 1, 2], "c": 2.0, "d": [4]}
    with pytest.raises(TypeError, match="not JSON: object"):
        write_json(tmp_path / "x.json", {"e": object()})
    assert read_json(path)["a"] == 1.5  # the old file is untouched
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x.json"]

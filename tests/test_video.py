"""Video files and image folders as lazy frame sources."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch
from PIL import Image

from gush3r.data import TruncatedVideoWarning, open_frames

av = pytest.importorskip("av")

N, W, H, FPS = 20, 64, 48, 10


def _pattern(i: int) -> np.ndarray:
    """Frame i: red on odd frames, green ramping with i, a white bar moving right."""
    a = np.zeros((H, W, 3), np.uint8)
    a[..., 0] = 230 * (i % 2)
    a[..., 1] = 10 * i
    a[:, (3 * i) % W: (3 * i) % W + 2] = 255
    return a


def _write_video(path, codec="mpeg4"):
    # faststart puts the index (moov) first, so that a file cut short keeps its readable frames
    with av.open(str(path), "w", options={"movflags": "faststart"}) as c:
        s = c.add_stream(codec, rate=FPS)
        s.width, s.height, s.pix_fmt = W, H, "yuv420p"
        for i in range(N):
            for p in s.encode(av.VideoFrame.from_ndarray(_pattern(i), format="rgb24")):
                c.mux(p)
        for p in s.encode():
            c.mux(p)
    return path


@pytest.fixture(scope="module")
def video(tmp_path_factory):
    return _write_video(tmp_path_factory.mktemp("video") / "clip.mp4")


def _background_colour(rgb: torch.Tensor) -> np.ndarray:
    # the median pixel: the frame's colour, not the thin moving bar's
    return rgb.reshape(-1, 3).median(0).values.numpy()


def test_read_back(video):
    src = open_frames(video)
    assert len(src) == N and src.num_frames == N and (src.width, src.height) == (W, H)
    assert src.fps == pytest.approx(FPS)
    frames = list(src)
    assert [f.index for f in frames] == list(range(N))
    assert [f.timestamp_s for f in frames] == pytest.approx([i / FPS for i in range(N)])
    for f in frames:
        assert f.rgb.shape == (H, W, 3) and f.rgb.dtype == torch.float32
        assert 0.0 <= float(f.rgb.min()) and float(f.rgb.max()) <= 1.0
        want = np.array([230 * (f.index % 2), 10 * f.index, 0]) / 255.0
        assert np.abs(_background_colour(f.rgb) - want).max() < 0.06, f.index
    # iterating again starts over; next() walks one pass
    assert next(iter(src)).index == 0
    assert next(src).index == 0 and next(src).index == 1


def test_stride_max_frames_size(video):
    src = open_frames(video, stride=3, max_frames=4, size=32)
    assert len(src) == 4 and (src.width, src.height) == (32, 24)
    frames = list(src)
    assert [f.index for f in frames] == [0, 3, 6, 9]
    assert all(f.rgb.shape == (24, 32, 3) for f in frames)
    assert len(open_frames(video, stride=3)) == 7
    assert open_frames(video, size=(20, 10)).__iter__().__next__().rgb.shape == (10, 20, 3)


def test_truncated_video_gives_frames_then_warns(video, tmp_path):
    data = video.read_bytes()
    cut = tmp_path / "cut.mp4"
    cut.write_bytes(data[: len(data) // 2])
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        frames = list(open_frames(cut))
    assert 0 < len(frames) < N
    assert [f.index for f in frames] == list(range(len(frames)))
    w = [c for c in caught if issubclass(c.category, TruncatedVideoWarning)]
    assert len(w) == 1
    message = str(w[0].message)
    assert "cut.mp4" in message and f"last good frame {len(frames) - 1}" in message


def test_bad_files_are_clear_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="missing.mp4"):
        open_frames(tmp_path / "missing.mp4")
    empty = tmp_path / "empty.mp4"
    empty.write_bytes(b"")
    with pytest.raises(ValueError, match="empty.mp4: empty file"):
        open_frames(empty)
    text = tmp_path / "notes.mp4"
    text.write_text("this is not a video\n" * 20)
    with pytest.raises(ValueError, match="notes.mp4: cannot open as a video"):
        open_frames(text)
    with pytest.raises(ValueError, match="stride"):
        open_frames(text, stride=0)


def test_image_folder(tmp_path):
    folder = tmp_path / "frames"
    folder.mkdir()
    for i in (10, 2, 1):  # natural order: 1, 2, 10
        Image.fromarray(_pattern(i)).save(folder / f"f{i}.png")
    Image.fromarray(_pattern(5)).save(folder / "f3.JPG", quality=95)
    (folder / "notes.txt").write_text("ignored")
    src = open_frames(folder, fps=5)
    assert len(src) == 4 and src.kind == "images"
    frames = list(src)
    assert [f.index for f in frames] == [0, 1, 2, 3]
    assert [f.timestamp_s for f in frames] == pytest.approx([0.0, 0.2, 0.4, 0.6])
    assert torch.equal(frames[0].rgb, torch.from_numpy(_pattern(1)).float() / 255)
    assert torch.equal(frames[3].rgb, torch.from_numpy(_pattern(10)).float() / 255)
    assert [f.index for f in open_frames(folder, stride=2)] == [0, 2]
    assert open_frames(folder, size=16).width == 16

    Image.fromarray(_pattern(0)[:10]).save(folder / "f20.png")
    with pytest.raises(ValueError, match="f20.png: image is 64x10"):
        list(open_frames(folder))
    (folder / "f20.png").unlink()
    (folder / "f30.png").write_bytes(b"not a png")
    with pytest.raises(ValueError, match="f30.png: cannot read"):
        list(open_frames(folder, max_frames=10))
    empty = tmp_path / "none"
    empty.mkdir()
    with pytest.raises(ValueError, match="holds no images"):
        open_frames(empty)

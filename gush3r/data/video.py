"""Frames from a video file or a folder of images, lazily, one at a time.

:func:`open_frames` reads video files (``.mp4``, ``.mov``, ``.avi``, ``.webm``, ``.mkv`` and
whatever else FFmpeg opens) with PyAV, and folders of images (``.png``, ``.jpg``, ``.jpeg``,
``.bmp``, ``.webp``, sorted naturally by name: ``2.png`` before ``10.png``). Frames are decoded
as they are iterated; the whole video is never held in memory.

Errors name the file: a missing source raises :class:`FileNotFoundError`; an empty file, a
file FFmpeg cannot open or decode (for example a text file named ``.mp4``), a folder without
images or an unreadable image raise :class:`ValueError`. A video that stops early (a truncated
download, a cut file) delivers the frames it has and then warns with
:class:`TruncatedVideoWarning`, naming the file and the last good frame.
"""

from __future__ import annotations

import math
import os
import re
import warnings
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from gush3r.data.transforms import SizeSpec, resize_image, resolve_size

__all__ = [
    "IMAGE_EXTENSIONS",
    "VIDEO_EXTENSIONS",
    "FrameSource",
    "TruncatedVideoWarning",
    "VideoFrame",
    "open_frames",
]

VIDEO_EXTENSIONS = (".mp4", ".mov", ".avi", ".webm", ".mkv", ".m4v")
IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".webp")
DEFAULT_FPS = 30.0


class TruncatedVideoWarning(UserWarning):
    """A video ended before its declared length or at a read error."""


@dataclass
class VideoFrame:
    """One decoded frame.

    Attributes:
        index: position of the frame in the source (0-based, counting every frame, so with
            ``stride=2`` the indices are 0, 2, 4, ...).
        timestamp_s: seconds since the first frame (a video's own timing; ``index / fps``
            for image folders).
        rgb: ``(H, W, 3)`` float32 in ``[0, 1]``.
    """

    index: int
    timestamp_s: float
    rgb: Tensor


def _natural_key(name: str) -> tuple:
    return tuple(int(p) if p.isdigit() else p for p in re.split(r"(\d+)", name.lower()))


def _to_frame_tensor(arr: np.ndarray, size: tuple[int, int]) -> Tensor:
    """uint8 (H, W, 3), or float32 in [0, 1] -> float32 (h, w, 3) in [0, 1], resized to
    ``size = (w, h)``."""
    rgb = torch.from_numpy(np.require(arr, requirements=["C", "W"])).float()
    if arr.dtype == np.uint8:
        rgb.div_(255.0)
    if (rgb.shape[1], rgb.shape[0]) != size:
        rgb = resize_image(rgb.permute(2, 0, 1), *size).clamp_(0.0, 1.0).permute(1, 2, 0)
        rgb = rgb.contiguous()
    return rgb


def _rotate(arr: np.ndarray, degrees_ccw: float) -> np.ndarray:
    k = int(round(degrees_ccw / 90.0)) % 4
    return np.rot90(arr, k) if k else arr


class FrameSource:
    """The frames of a video file or image folder; see :func:`open_frames`.

    Iterating starts at the first frame each time (the file is reopened); ``next()`` walks
    one shared pass. Attributes: ``path``, ``kind`` (``"video"`` or ``"images"``), ``fps``,
    ``width`` and ``height`` of the delivered frames, ``source_num_frames`` (the source's
    frame count, None when a video does not declare it), ``stride``, ``max_frames``.
    """

    def __init__(self, path: Path, kind: str, *, stride: int, max_frames: int | None,
                 size: SizeSpec, fps: float, source_size: tuple[int, int],
                 source_num_frames: int | None, files: list[Path] | None = None,
                 rotation: float = 0.0, truncated: str | None = None) -> None:
        self.path, self.kind = path, kind
        self.stride, self.max_frames = stride, max_frames
        self.fps = fps
        self.source_width, self.source_height = source_size
        self.width, self.height = resolve_size(*source_size, size)
        self.source_num_frames = source_num_frames
        self._files = files
        self._rotation = rotation
        self._pass: Iterator[VideoFrame] | None = None
        #: why the file looks truncated (a video whose index or data is cut short), or None
        self.truncated = truncated

    @property
    def num_frames(self) -> int | None:
        """How many frames iteration delivers, when known (for a video: from its header)."""
        n = self.source_num_frames
        if n is None:
            return None
        n = math.ceil(n / self.stride)
        return n if self.max_frames is None else min(n, self.max_frames)

    def __len__(self) -> int:
        n = self.num_frames
        if n is None:
            raise TypeError(f"{self.path}: the video does not declare its number of frames")
        return n

    def __repr__(self) -> str:
        n = self.num_frames
        return (f"FrameSource({str(self.path)!r}, {self.kind}, "
                f"{'?' if n is None else n} frames of {self.width}x{self.height}, "
                f"{self.fps:g} fps)")

    def __iter__(self) -> Iterator[VideoFrame]:
        return self._iter_video() if self.kind == "video" else self._iter_images()

    def __next__(self) -> VideoFrame:
        if self._pass is None:
            self._pass = iter(self)
        return next(self._pass)

    # ------------------------------------------------------------------ images

    def _iter_images(self) -> Iterator[VideoFrame]:
        files = self._files[::self.stride]
        if self.max_frames is not None:
            files = files[:self.max_frames]
        size = (self.width, self.height)
        for n, path in enumerate(files):
            index = n * self.stride
            try:
                arr = _read_image(path)
            except ValueError as exc:
                raise ValueError(f"frame {index}: {exc}") from None
            if (arr.shape[1], arr.shape[0]) != (self.source_width, self.source_height):
                raise ValueError(
                    f"frame {index}: {path}: image is {arr.shape[1]}x{arr.shape[0]}, the first "
                    f"image is {self.source_width}x{self.source_height} (frames of mixed sizes: "
                    "resize them to one size first)"
                )
            yield VideoFrame(index, index / self.fps, _to_frame_tensor(arr, size))

    # ------------------------------------------------------------------ video

    def _iter_video(self) -> Iterator[VideoFrame]:
        import av

        container = _open_container(self.path)
        try:
            stream = container.streams.video[0]
            stream.thread_type = "AUTO"
            size = (self.width, self.height)
            decoded = delivered = 0
            t0: float | None = None
            try:
                for frame in container.decode(stream):
                    index = decoded
                    decoded += 1
                    t = frame.time
                    if t is not None and t0 is None:
                        t0 = t
                    if index % self.stride:
                        continue
                    ts = t - t0 if t is not None and t0 is not None else index / self.fps
                    arr = _rotate(frame.to_ndarray(format="rgb24"), self._rotation)
                    yield VideoFrame(index, float(ts), _to_frame_tensor(arr, size))
                    delivered += 1
                    if self.max_frames is not None and delivered >= self.max_frames:
                        return
            except (av.FFmpegError, EOFError) as exc:
                if decoded == 0:
                    raise ValueError(f"{self.path}: cannot decode the video ({exc})") from None
                warnings.warn(
                    f"{self.path}: read error after frame {decoded - 1} (the last good frame); "
                    f"the file may be truncated or damaged ({exc})",
                    TruncatedVideoWarning, stacklevel=2,
                )
                return
            if decoded == 0:
                raise ValueError(f"{self.path}: the video has no decodable frames")
            declared = self.source_num_frames
            if declared is not None and decoded < declared:
                warnings.warn(
                    f"{self.path}: the video declares {declared} frames but ends after "
                    f"{decoded} (last good frame {decoded - 1}); the file may be truncated",
                    TruncatedVideoWarning, stacklevel=2,
                )
            elif self.truncated is not None:
                warnings.warn(
                    f"{self.path}: the video is truncated ({self.truncated}); {decoded} frames "
                    f"could be read (last good frame {decoded - 1})",
                    TruncatedVideoWarning, stacklevel=2,
                )
        finally:
            container.close()


#: PIL modes of one channel with more than 8 bits, and the value of white in each
_DEEP_GREY = {"I;16": 65535.0, "I;16B": 65535.0, "I;16L": 65535.0, "I;16N": 65535.0,
              "I": 65535.0, "F": 1.0}


def _image_array(im) -> np.ndarray:
    """A PIL image -> ``(H, W, 3)``: uint8 for 8-bit images (grey, palette, RGB; RGBA and LA
    drop their alpha), float32 in [0, 1] for 16-bit and float grey (PIL's ``convert("RGB")``
    would clip those to 255: a 16-bit PNG would read almost white)."""
    if im.mode in _DEEP_GREY:
        a = np.asarray(im, dtype=np.float32)
        grey = np.clip(a / _DEEP_GREY[im.mode], 0.0, 1.0)  # one scale per mode: no flicker
        return np.repeat(grey[..., None], 3, axis=2)
    return np.asarray(im.convert("RGB"))


def _read_image(path: Path) -> np.ndarray:
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as im:
            return _image_array(im)
    except FileNotFoundError:
        raise FileNotFoundError(f"{path} does not exist") from None
    except Image.DecompressionBombError as exc:
        raise ValueError(f"{path}: the image is too large to read safely ({exc})") from None
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as exc:
        raise ValueError(f"{path}: cannot read the image ({exc})") from None


def _image_size(path: Path) -> tuple[int, int]:
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as im:
            return im.size
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as exc:
        raise ValueError(f"{path}: cannot read the image ({exc})") from None


def mp4_truncation(path: Path) -> str | None:
    """Why an MP4/MOV file (ISO boxes) looks truncated, or None: a top-level box that runs
    past the end of the file, or media data without the ``moov`` index that is written last
    (an unfinished download or recording)."""
    try:
        size = path.stat().st_size
        with open(path, "rb") as f:
            head = f.read(12)
            if len(head) < 8 or head[4:8] != b"ftyp":
                return None
            pos, names = 0, []
            while pos + 8 <= size:
                f.seek(pos)
                box = f.read(16)
                n, name = int.from_bytes(box[:4], "big"), box[4:8]
                if n == 1 and len(box) >= 16:
                    n = int.from_bytes(box[8:16], "big")
                elif n == 0:
                    n = size - pos
                if n < 8:
                    return f"a damaged box at byte {pos}"
                names.append(name)
                if pos + n > size:
                    return (f"its {name.decode('latin-1')!r} box needs {pos + n} bytes and the "
                            f"file has {size}")
                pos += n
    except OSError:
        return None
    if b"mdat" in names and b"moov" not in names:
        return "it has media data but no 'moov' index (written last)"
    return None


def _truncated(path: Path, why: str) -> str:
    return (f"{path}: the video is truncated ({why}): an unfinished download or recording? "
            "No frame can be read from it")


def _open_container(path: Path):
    import av

    try:
        return av.open(str(path), mode="r")
    except FileNotFoundError:
        raise FileNotFoundError(f"{path} does not exist") from None
    except (av.FFmpegError, UnicodeDecodeError, EOFError) as exc:
        why = mp4_truncation(path)
        if why is not None:
            raise ValueError(_truncated(path, why)) from None
        raise ValueError(
            f"{path}: cannot open as a video ({exc}); supported: "
            f"{', '.join(VIDEO_EXTENSIONS)} via FFmpeg, or a folder of images"
        ) from None


def _probe_video(path: Path
                 ) -> tuple[tuple[int, int], float | None, int | None, float, str | None]:
    """Open the video, decode its first frame: ``(display size, fps, frames, rotation, why it
    looks truncated or None)``."""
    import av

    if path.stat().st_size == 0:
        raise ValueError(f"{path}: empty file, not a video")
    container = _open_container(path)
    try:
        if not container.streams.video:
            raise ValueError(f"{path}: has no video stream")
        stream = container.streams.video[0]
        rate = stream.average_rate or stream.guessed_rate
        fps = float(rate) if rate else None
        declared = int(stream.frames) if stream.frames and stream.frames > 0 else None
        why = mp4_truncation(path)
        try:
            first = next(iter(container.decode(stream)), None)
        except (av.FFmpegError, EOFError) as exc:
            if why is not None:
                raise ValueError(_truncated(path, why)) from None
            raise ValueError(f"{path}: cannot decode the video ({exc})") from None
        if first is None:
            if why is not None:
                raise ValueError(_truncated(path, why))
            raise ValueError(f"{path}: the video has no decodable frames")
        rotation = float(getattr(first, "rotation", 0) or 0)
        w, h = first.width, first.height
        if int(round(rotation / 90.0)) % 2:
            w, h = h, w
        return (w, h), fps, declared, rotation, why
    finally:
        container.close()


def open_frames(source: str | os.PathLike[str] | list, *, stride: int = 1,
                max_frames: int | None = None, size: SizeSpec = None,
                fps: float | None = None) -> FrameSource:
    """The frames of a video file or a folder of images, decoded lazily.

    Args:
        source: a video file, a folder of images, one image, or a list of image files
            (what a glob matched; sorted naturally by name here).
        stride: deliver every ``stride``-th frame (indices 0, stride, 2 stride, ...).
        max_frames: stop after delivering this many frames.
        size: ``None`` (keep), the long side (aspect kept) or ``(width, height)``; colour is
            resized bilinearly with antialiasing.
        fps: frame rate of an image folder (default 30), for its timestamps; a video's own
            rate and timestamps are used, and this argument only stands in when the video
            has none.

    Returns:
        A :class:`FrameSource`: iterate it for :class:`VideoFrame` objects; ``len()`` and
        ``num_frames`` give the number it delivers when known (from the header for a video).

    The source is opened (and a video's first frame decoded) here, so a missing, empty or
    unreadable source fails at once.
    """
    if isinstance(stride, bool) or not isinstance(stride, int) or stride < 1:
        raise ValueError(f"open_frames: stride must be an int >= 1, got {stride!r}")
    if max_frames is not None and (isinstance(max_frames, bool) or not isinstance(max_frames, int)
                                   or max_frames < 1):
        raise ValueError(f"open_frames: max_frames must be None or an int >= 1, got {max_frames!r}")
    if fps is not None and not (math.isfinite(float(fps)) and float(fps) > 0):
        raise ValueError(f"open_frames: fps must be positive, got {fps!r}")
    common = {"stride": stride, "max_frames": max_frames, "size": size}
    if isinstance(source, (list, tuple)):
        files = sorted((Path(p) for p in source), key=lambda p: _natural_key(str(p)))
        missing = [p for p in files if not p.is_file()]
        if missing:
            raise FileNotFoundError(f"{missing[0]} does not exist or is not a file")
        others = [p for p in files if p.suffix.lower() not in IMAGE_EXTENSIONS]
        if not files or others:
            raise ValueError(f"{others[0] if others else 'the list'}: give image files "
                             f"({', '.join(IMAGE_EXTENSIONS)}); a video is read on its own")
        return FrameSource(files[0].parent, "images", fps=float(fps or DEFAULT_FPS),
                           source_size=_image_size(files[0]), source_num_frames=len(files),
                           files=files, **common)
    path = Path(source)
    if not path.exists():
        raise FileNotFoundError(f"{path} does not exist")
    if path.is_dir():
        files = sorted((p for p in path.iterdir()
                        if p.is_file() and not p.name.startswith(".")
                        and p.suffix.lower() in IMAGE_EXTENSIONS),
                       key=lambda p: _natural_key(p.name))
        if not files:
            raise ValueError(
                f"{path}: the folder holds no images ({', '.join(IMAGE_EXTENSIONS)})"
            )
        return FrameSource(path, "images", fps=float(fps or DEFAULT_FPS),
                           source_size=_image_size(files[0]), source_num_frames=len(files),
                           files=files, **common)
    if path.suffix.lower() in IMAGE_EXTENSIONS:
        return FrameSource(path, "images", fps=float(fps or DEFAULT_FPS),
                           source_size=_image_size(path), source_num_frames=1, files=[path],
                           **common)
    size_wh, video_fps, declared, rotation, why = _probe_video(path)
    return FrameSource(path, "video", fps=video_fps or float(fps or DEFAULT_FPS),
                       source_size=size_wh, source_num_frames=declared, rotation=rotation,
                       truncated=why, **common)

"""Writing videos (H.264 ``.mp4`` through PyAV), atomically, one frame at a time.

:class:`VideoWriter` encodes frames as they come (a long render never sits in memory) into
``.NAME.partial`` beside the target and renames it into place when closed without error: a
reader never sees a half-written video, and a failed or interrupted render leaves no file.
"""

from __future__ import annotations

import os
from pathlib import Path
from types import TracebackType

import numpy as np
from torch import Tensor

from gush3r.io.image import to_uint8

__all__ = ["VideoWriter", "count_video_frames"]

#: codecs tried in order: H.264 (plays everywhere), then MPEG-4 part 2 (always in FFmpeg)
_CODECS = ("libx264", "h264", "mpeg4")


def _codec() -> str:
    import av

    available = av.codecs_available
    for name in _CODECS:
        if name in available:
            try:
                av.codec.Codec(name, "w")
                return name
            except Exception:  # noqa: BLE001 - a decoder-only build
                continue
    raise RuntimeError("this PyAV build has no H.264 or MPEG-4 encoder")


class VideoWriter:
    """An ``.mp4`` written frame by frame; the file appears complete or not at all.

    Args:
        path: the ``.mp4`` to write.
        fps: frames per second.
        quality: H.264 constant rate factor (lower is better; 18 is near lossless to the eye).

    Use as a context manager; :meth:`write` takes ``(H, W, 3)`` float images in [0, 1] or
    uint8, all of one size (odd sizes are padded by one black row or column: H.264 in 4:2:0
    needs even sizes).
    """

    def __init__(self, path: str | os.PathLike[str], fps: float = 30.0, *, quality: int = 20
                 ) -> None:
        self.path = Path(path)
        if self.path.suffix.lower() != ".mp4":
            raise ValueError(f"VideoWriter: {self.path}: the file must end in .mp4")
        if not fps > 0:
            raise ValueError(f"VideoWriter: fps must be positive, got {fps}")
        if not self.path.parent.is_dir():
            raise FileNotFoundError(f"cannot write {self.path}: folder {self.path.parent} "
                                    "does not exist")
        self.fps, self.quality = float(fps), int(quality)
        self.frames = 0
        self._tmp = self.path.with_name(f".{self.path.name}.partial")
        self._container = None
        self._stream = None
        self._size: tuple[int, int] | None = None

    def __enter__(self) -> VideoWriter:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()

    def _open(self, width: int, height: int) -> None:
        from fractions import Fraction

        import av

        codec = _codec()
        self._container = av.open(str(self._tmp), mode="w", format="mp4")
        rate = Fraction(self.fps).limit_denominator(1001)
        stream = self._container.add_stream(codec, rate=rate)
        stream.width, stream.height = width, height
        stream.pix_fmt = "yuv420p"
        if codec == "libx264":
            stream.options = {"crf": str(self.quality), "preset": "veryfast"}
        else:
            stream.bit_rate = 4_000_000
        self._stream = stream

    def write(self, image: Tensor | np.ndarray) -> None:
        """Append one ``(H, W, 3)`` frame (float in [0, 1] or uint8)."""
        import av

        arr = to_uint8(image)
        if arr.ndim != 3 or arr.shape[2] != 3:
            raise ValueError(f"VideoWriter: {self.path}: frame {self.frames} has shape "
                             f"{arr.shape}, expected (H, W, 3)")
        h, w = arr.shape[:2]
        if self._size is None:
            self._size = (w, h)
            self._open(w + w % 2, h + h % 2)
        elif self._size != (w, h):
            raise ValueError(f"VideoWriter: {self.path}: frame {self.frames} is {w}x{h}, the "
                             f"first was {self._size[0]}x{self._size[1]}")
        if w % 2 or h % 2:
            arr = np.pad(arr, ((0, h % 2), (0, w % 2), (0, 0)))
        frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(arr), format="rgb24")
        for packet in self._stream.encode(frame):
            self._container.mux(packet)
        self.frames += 1

    def close(self) -> Path:
        """Finish the file and move it into place; returns its path."""
        if self._container is None:
            raise ValueError(f"VideoWriter: {self.path}: no frames were written")
        try:
            for packet in self._stream.encode():
                self._container.mux(packet)
            self._container.close()
        except BaseException:
            self.abort()
            raise
        self._container = None
        os.replace(self._tmp, self.path)
        return self.path

    def abort(self) -> None:
        """Drop what was written (no file is left)."""
        if self._container is not None:
            try:
                self._container.close()
            except Exception:  # noqa: BLE001 - closing a broken container
                pass
            self._container = None
        self._tmp.unlink(missing_ok=True)


def count_video_frames(path: str | os.PathLike[str]) -> int:
    """The number of frames of a video, by decoding every one (headers can lie)."""
    import av

    with av.open(str(path)) as container:
        return sum(1 for _ in container.decode(container.streams.video[0]))

"""OpenEXR images: one channel of a single-part scanline ``.exr`` file as float32.

The decoder reads the OpenEXR 2 file layout (the magic number and version, header attributes
up to an empty name, the chunk offset table, then chunks of scanlines, each line holding the
channels in ``chlist`` order) with NONE, RLE, ZIPS and ZIP compression, the ones BEDLAM's
depth maps use (:mod:`gush3r.data.bedlam`); other compressions use the optional ``OpenEXR``
package when it is installed. Pixel types UINT, HALF and FLOAT, without subsampling.
"""

from __future__ import annotations

import math
import os
import struct
import zlib
from pathlib import Path

import numpy as np

__all__ = ["read_exr_channel"]

_EXR_MAGIC = b"\x76\x2f\x31\x01"
_EXR_LINES = {0: 1, 1: 1, 2: 1, 3: 16}  # NONE, RLE, ZIPS, ZIP: scanlines per chunk
_EXR_TYPES = {0: np.dtype("<u4"), 1: np.dtype("<f2"), 2: np.dtype("<f4")}


def _exr_header(buf: bytes, where: Path) -> tuple[dict[str, tuple[str, bytes]], int]:
    if buf[:4] != _EXR_MAGIC:
        raise ValueError(f"{where}: not an OpenEXR file")
    version = struct.unpack_from("<i", buf, 4)[0]
    if version & 0xFF != 2 or version & 0x1A00:  # tiled (0x200), deep (0x800), multipart
        raise ValueError(f"{where}: only single-part scanline OpenEXR files are read here")
    attrs, pos = {}, 8
    while buf[pos] != 0:
        end = buf.index(b"\0", pos)
        name = buf[pos:end].decode()
        tend = buf.index(b"\0", end + 1)
        kind = buf[end + 1:tend].decode()
        size = struct.unpack_from("<i", buf, tend + 1)[0]
        attrs[name] = (kind, buf[tend + 5:tend + 5 + size])
        pos = tend + 5 + size
    return attrs, pos + 1


def _exr_channels(value: bytes, where: Path) -> list[tuple[str, np.dtype]]:
    out, pos = [], 0
    while value[pos] != 0:
        end = value.index(b"\0", pos)
        name = value[pos:end].decode()
        ptype, _linear, xs, ys = struct.unpack_from("<iB3xii", value, end + 1)
        if ptype not in _EXR_TYPES or (xs, ys) != (1, 1):
            raise ValueError(f"{where}: channel {name!r} of pixel type {ptype}, sampling "
                             f"{xs}x{ys} is not supported")
        out.append((name, _EXR_TYPES[ptype]))
        pos = end + 1 + 16
    return out


def _exr_unpack(data: bytes, compression: int, expected: int) -> bytes:
    """One chunk's pixel bytes, decompressed (OpenEXR's ZIP/RLE: zlib or run-length, then a
    byte predictor and the interleaving of the two halves undone)."""
    if compression == 0 or len(data) == expected:  # stored raw when compression did not help
        return data
    if compression in (2, 3):
        raw = np.frombuffer(zlib.decompress(data), np.uint8)
    else:  # RLE: a signed count, then -count literal bytes or one byte repeated count + 1
        parts, pos = [], 0
        while pos < len(data):
            n = struct.unpack_from("b", data, pos)[0]
            if n < 0:
                parts.append(data[pos + 1:pos + 1 - n])
                pos += 1 - n
            else:
                parts.append(data[pos + 1:pos + 2] * (n + 1))
                pos += 2
        raw = np.frombuffer(b"".join(parts), np.uint8)
    d = raw.astype(np.int64)
    d[1:] -= 128
    t = (np.cumsum(d) & 0xFF).astype(np.uint8)
    half = (t.size + 1) // 2
    out = np.empty_like(t)
    out[0::2], out[1::2] = t[:half], t[half:]
    return out.tobytes()


def _read_exr_openexr(path: Path, channel: str) -> np.ndarray:
    try:
        import OpenEXR
    except ImportError:
        raise ValueError(f"{path}: its compression needs the OpenEXR package "
                         "(pip install OpenEXR)") from None
    with OpenEXR.File(str(path)) as f:
        channels = f.parts[0].channels
        if channel not in channels:
            raise ValueError(f"{path}: no channel {channel!r} (has {sorted(channels)})")
        return np.asarray(channels[channel].pixels, dtype=np.float32)


def read_exr_channel(path: str | os.PathLike[str], channel: str = "Depth") -> np.ndarray:
    """One channel of a single-part scanline OpenEXR file as ``(H, W)`` float32 (the
    OpenEXR 2 file layout: header attributes, chunk offset table, chunks of scanlines with
    the channels in ``chlist`` order). NONE, RLE, ZIPS and ZIP compression are decoded here;
    other compressions use the ``OpenEXR`` package when it is installed.

    Raises:
        FileNotFoundError: no file.
        ValueError: not an EXR, truncated, no such channel, or unsupported (naming the file).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path} does not exist (OpenEXR image)")
    buf = path.read_bytes()
    try:
        attrs, pos = _exr_header(buf, path)
        for key in ("channels", "compression", "dataWindow"):
            if key not in attrs:
                raise ValueError(f"{path}: EXR header without {key!r}")
        compression = attrs["compression"][1][0]
        if compression not in _EXR_LINES:
            return _read_exr_openexr(path, channel)
        channels = _exr_channels(attrs["channels"][1], path)
        names = [c[0] for c in channels]
        if channel not in names:
            raise ValueError(f"{path}: no channel {channel!r} (has {names})")
        x0, y0, x1, y1 = struct.unpack("<4i", attrs["dataWindow"][1])
        W, H = x1 - x0 + 1, y1 - y0 + 1
        lines = _EXR_LINES[compression]
        n_chunks = math.ceil(H / lines)
        offsets = struct.unpack_from(f"<{n_chunks}Q", buf, pos)
        row_bytes = [W * dt.itemsize for _, dt in channels]
        c = names.index(channel)
        skip, dtype = sum(row_bytes[:c]), channels[c][1]
        out = np.zeros((H, W), np.float32)
        for off in offsets:
            y, size = struct.unpack_from("<ii", buf, off)
            n = min(lines, y1 + 1 - y)
            data = buf[off + 8:off + 8 + size]
            if len(data) != size or not y0 <= y <= y1:
                raise ValueError(f"{path}: truncated or corrupt chunk at offset {off}")
            block = _exr_unpack(data, compression, n * sum(row_bytes))
            for r in range(n):
                start = r * sum(row_bytes) + skip
                out[y - y0 + r] = np.frombuffer(block, dtype, W, start).astype(np.float32)
    except (struct.error, IndexError, zlib.error, UnicodeDecodeError) as exc:
        raise ValueError(f"{path}: truncated or corrupt OpenEXR file ({exc})") from None
    return out

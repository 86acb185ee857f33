"""OpenEXR decoding (gush3r.io.exr) on files written here in the OpenEXR 2 layout, with every
compression the decoder handles itself (NONE, RLE, ZIPS, ZIP) and every pixel type (UINT,
HALF, FLOAT); against the OpenEXR package's own files when it is installed."""

from __future__ import annotations

import struct
import zlib

import numpy as np
import pytest

from gush3r.io.exr import read_exr_channel

#: numpy dtype -> OpenEXR pixel type (anything else is written as FLOAT).
_PIXEL_TYPES = {np.dtype(np.uint32): (0, "<u4"), np.dtype(np.float16): (1, "<f2")}


def _rle(data: bytes) -> bytes:
    """OpenEXR's run-length code: a run of 3 to 127 equal bytes as ``(count - 1, byte)``, other
    bytes as ``(-n, n literal bytes)`` with n at most 127."""
    out, i, n = bytearray(), 0, len(data)
    while i < n:
        j = i
        while j < n and j - i < 127 and data[j] == data[i]:
            j += 1
        if j - i >= 3:
            out += struct.pack("b", j - i - 1) + data[i:i + 1]
        else:
            j = i
            while j < n and j - i < 127 and data[j:j + 3] != bytes([data[j]]) * 3:
                j += 1
            out += struct.pack("b", -(j - i)) + data[i:j]
        i = j
    return bytes(out)


def write_exr(path, channels, compression=3):
    """A single-part scanline OpenEXR file (the OpenEXR 2 layout). Channels are FLOAT, or HALF
    for float16 arrays and UINT for uint32 ones. Compression NONE (0), RLE (1), ZIPS (2) or ZIP
    (3) (16 scanlines per chunk for ZIP, 1 otherwise): the bytes' two halves interleaved and a
    delta predictor, then run-length coding (RLE) or zlib (ZIPS, ZIP); a chunk is stored raw
    when that is not smaller."""
    names = sorted(channels)
    H, W = channels[names[0]].shape
    types = {n: _PIXEL_TYPES.get(channels[n].dtype, (2, "<f4")) for n in names}

    def attr(name, kind, value):
        return (name.encode() + b"\0" + kind.encode() + b"\0" + struct.pack("<i", len(value))
                + value)

    chlist = b"".join(n.encode() + b"\0" + struct.pack("<iB3xii", types[n][0], 0, 1, 1)
                      for n in names) + b"\0"
    box = struct.pack("<4i", 0, 0, W - 1, H - 1)
    header = (b"\x76\x2f\x31\x01" + struct.pack("<i", 2) + attr("channels", "chlist", chlist)
              + attr("compression", "compression", bytes([compression]))
              + attr("dataWindow", "box2i", box) + attr("displayWindow", "box2i", box)
              + attr("lineOrder", "lineOrder", b"\0")
              + attr("pixelAspectRatio", "float", struct.pack("<f", 1.0))
              + attr("screenWindowCenter", "v2f", struct.pack("<2f", 0, 0))
              + attr("screenWindowWidth", "float", struct.pack("<f", 1.0)) + b"\0")
    lines = 16 if compression == 3 else 1
    chunks = []
    for y in range(0, H, lines):
        raw = b"".join(channels[n][r].astype(types[n][1]).tobytes()
                       for r in range(y, min(y + lines, H)) for n in names)
        data = raw
        if compression in (1, 2, 3):
            b = np.frombuffer(raw, np.uint8)
            inter = np.concatenate([b[0::2], b[1::2]]).astype(np.int16)
            inter[1:] = (inter[1:] - inter[:-1].copy() + 128) & 0xFF
            pre = inter.astype(np.uint8).tobytes()
            packed = _rle(pre) if compression == 1 else zlib.compress(pre)
            data = packed if len(packed) < len(raw) else raw
        chunks.append(struct.pack("<ii", y, len(data)) + data)
    pos = len(header) + 8 * len(chunks)
    offsets = np.cumsum([pos] + [len(c) for c in chunks[:-1]]).tolist()
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(header + struct.pack(f"<{len(chunks)}Q", *offsets) + b"".join(chunks))


def test_rle_helper_round_trips():
    """The test's RLE coder against a plain decoder of the same code (runs and literals)."""
    rng = np.random.default_rng(5)
    data = bytes(np.concatenate([rng.integers(0, 256, 300), np.full(400, 7), [1, 1, 2, 2, 2]])
                 .astype(np.uint8))
    code, out, pos = _rle(data), bytearray(), 0
    while pos < len(code):
        n = struct.unpack_from("b", code, pos)[0]
        out += code[pos + 1:pos + 1 - n] if n < 0 else code[pos + 1:pos + 2] * (n + 1)
        pos += 1 - n if n < 0 else 2
    assert bytes(out) == data and len(code) < len(data)


@pytest.mark.parametrize("compression", [0, 1, 2, 3])
def test_exr_reader(tmp_path, compression):
    rng = np.random.default_rng(3)
    d = rng.uniform(0, 5000, size=(37, 21)).astype(np.float32)
    d[10:30] = 123.0  # compressible rows
    a = rng.normal(size=d.shape).astype(np.float32)
    h = rng.normal(size=d.shape).astype(np.float16)
    u = rng.integers(0, 2**24, size=d.shape).astype(np.uint32)  # exact in float32
    write_exr(tmp_path / "d.exr", {"Depth": d, "A": a, "H": h, "U": u}, compression)
    np.testing.assert_array_equal(read_exr_channel(tmp_path / "d.exr"), d)
    np.testing.assert_array_equal(read_exr_channel(tmp_path / "d.exr", "A"), a)
    np.testing.assert_array_equal(read_exr_channel(tmp_path / "d.exr", "H"), h.astype(np.float32))
    np.testing.assert_array_equal(read_exr_channel(tmp_path / "d.exr", "U"), u.astype(np.float32))
    assert read_exr_channel(tmp_path / "d.exr").dtype == np.float32


def test_exr_reader_errors(tmp_path):
    d = np.random.default_rng(3).uniform(0, 5000, size=(37, 21)).astype(np.float32)
    write_exr(tmp_path / "d.exr", {"Depth": d})
    with pytest.raises(ValueError, match="no channel 'Z'"):
        read_exr_channel(tmp_path / "d.exr", "Z")
    (tmp_path / "bad.exr").write_bytes((tmp_path / "d.exr").read_bytes()[:400])
    with pytest.raises(ValueError, match="bad.exr: truncated or corrupt"):
        read_exr_channel(tmp_path / "bad.exr")
    (tmp_path / "png.exr").write_bytes(b"\x89PNG....")
    with pytest.raises(ValueError, match="not an OpenEXR file"):
        read_exr_channel(tmp_path / "png.exr")
    with pytest.raises(FileNotFoundError, match=r"none.exr does not exist \(OpenEXR image\)"):
        read_exr_channel(tmp_path / "none.exr")


def test_exr_reader_against_openexr(tmp_path):
    OpenEXR = pytest.importorskip("OpenEXR")
    d = np.random.default_rng(4).uniform(0, 9, size=(20, 33)).astype(np.float32)
    for comp in ("ZIP_COMPRESSION", "ZIPS_COMPRESSION", "RLE_COMPRESSION", "NO_COMPRESSION"):
        header = {"compression": getattr(OpenEXR, comp), "type": OpenEXR.scanlineimage}
        with OpenEXR.File(header, {"Depth": d}) as f:
            f.write(str(tmp_path / "o.exr"))
        np.testing.assert_array_equal(read_exr_channel(tmp_path / "o.exr"), d)

"""The INRIA 3DGS PLY layout of Gaussian splat files (antimatter15's ``.splat`` is
:mod:`gush3r.io.splat`).

See ``docs/formats.md`` for the byte layout. In short, :func:`save_ply` writes exactly what
the INRIA code writes (``binary_little_endian 1.0``, one ``vertex`` element, float32
properties ``x y z nx ny nz f_dc_0..2 f_rest_0.. opacity scale_0..2 rot_0..3``, zero
normals, channel-major ``f_rest``, logit opacity, log scales, ``rot`` = wxyz), and
:func:`load_ply` reads that layout and its common variations (any property order, extra
properties, no normals, no ``f_rest``, ASCII or big-endian, any scalar property type).

Activations are computed in float64 and rounded once to float32, which makes the round trips
stable: ``load(save(load(f)))`` equals ``load(f)`` bit for bit, and ``save(load(save(g)))``
writes the same bytes as ``save(g)``.

Opacities are clamped to ``[OPACITY_MIN, OPACITY_MAX] = [2**-126, 1 - 2**-24]`` (the smallest
normal float32 and the largest float32 below 1) before the logit on save and after the
sigmoid on load. Every float32 strictly inside ``(0, 1)`` passes the clamp unchanged; 0 and 1
become finite logits (about -87.3 and +16.6) instead of infinities. (``load(save(g))`` returns
opacities within float32 rounding of the stored logit, about 1e-6 relative at worst, so only
the stored representation, not every float32 opacity, round-trips bit-exactly.)
"""

from __future__ import annotations

import os
import re
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from gush3r.gaussians import Gaussians
from gush3r.io.atomic import atomic_write_bytes
from gush3r.io.gaussian_arrays import gaussian_arrays
from gush3r.io.splat import load_splat, save_splat  # moved to io.splat; kept one release
from gush3r.sh import sh_degree_from_bases

__all__ = [
    "OPACITY_MAX",
    "OPACITY_MIN",
    "QUAT_RENORM_TOL",
    "load_ply",
    "load_splat",
    "read_ply_vertices",
    "save_ply",
    "save_splat",
]

OPACITY_MIN = 2.0**-126
OPACITY_MAX = 1.0 - 2.0**-24
QUAT_RENORM_TOL = 1e-6
"""``rot`` read from a file is renormalised when ``| |q| - 1 | > QUAT_RENORM_TOL``; quaternions
already unit within this tolerance are kept bit-exactly (so loading is idempotent)."""

_REQUIRED = (
    ["x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity"]
    + [f"scale_{i}" for i in range(3)]
    + [f"rot_{i}" for i in range(4)]
)
_F_REST_COUNTS = {0: 0, 9: 1, 24: 2, 45: 3}  # number of f_rest -> SH degree
_F_REST_RE = re.compile(r"f_rest_(\d+)")

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}  # fmt: skip
_FORMATS = {"ascii": "", "binary_little_endian": "<", "binary_big_endian": ">"}
_MAX_HEADER_BYTES = 1 << 20


# ---------------------------------------------------------------------- header


@dataclass
class _Element:
    name: str
    count: int
    properties: list[tuple[str, str]] = field(default_factory=list)  # (name, numpy code)
    list_properties: list[str] = field(default_factory=list)


@dataclass
class _Header:
    format: str
    elements: list[_Element]
    data_offset: int


def _read_header(path: Path, f) -> _Header:
    first = f.readline(64)
    if first.rstrip(b"\r\n") != b"ply":
        shown = first[:20]
        raise ValueError(f"{path}: not a PLY file (first line is {shown!r}, expected b'ply')")
    fmt: str | None = None
    elements: list[_Element] = []
    while True:
        line_bytes = f.readline(_MAX_HEADER_BYTES)
        if not line_bytes:
            raise ValueError(f"{path}: PLY header has no 'end_header' line (file ends first)")
        if f.tell() > _MAX_HEADER_BYTES:
            raise ValueError(f"{path}: PLY header longer than {_MAX_HEADER_BYTES} bytes")
        try:
            line = line_bytes.decode("ascii").strip()
        except UnicodeDecodeError:
            raise ValueError(f"{path}: PLY header contains non-ASCII bytes") from None
        if not line:
            continue
        words = line.split()
        key = words[0]
        if key == "end_header":
            break
        if key in ("comment", "obj_info"):
            continue
        if key == "format":
            if len(words) != 3 or words[1] not in _FORMATS:
                raise ValueError(
                    f"{path}: unsupported PLY format line {line!r}; expected 'format "
                    "ascii|binary_little_endian|binary_big_endian 1.0'"
                )
            if words[2] != "1.0":
                raise ValueError(f"{path}: unsupported PLY version {words[2]!r} (need 1.0)")
            fmt = words[1]
        elif key == "element":
            if len(words) != 3 or not words[2].isdigit():
                raise ValueError(f"{path}: malformed PLY element line {line!r}")
            elements.append(_Element(words[1], int(words[2])))
        elif key == "property":
            if not elements:
                raise ValueError(f"{path}: PLY property {line!r} before any element")
            el = elements[-1]
            if len(words) == 5 and words[1] == "list":
                el.list_properties.append(words[4])
                for t in words[2:4]:
                    if t not in _PLY_TYPES:
                        raise ValueError(f"{path}: unknown PLY type {t!r} in {line!r}")
                continue
            if len(words) != 3:
                raise ValueError(f"{path}: malformed PLY property line {line!r}")
            ptype, pname = words[1], words[2]
            if ptype not in _PLY_TYPES:
                raise ValueError(
                    f"{path}: unknown PLY property type {ptype!r} for {pname!r}; known: "
                    + ", ".join(sorted(_PLY_TYPES))
                )
            if any(pname == n for n, _ in el.properties):
                raise ValueError(f"{path}: property {pname!r} appears twice in {el.name!r}")
            el.properties.append((pname, _PLY_TYPES[ptype]))
        else:
            raise ValueError(f"{path}: unknown PLY header keyword {key!r} in line {line!r}")
    if fmt is None:
        raise ValueError(f"{path}: PLY header has no 'format' line")
    return _Header(fmt, elements, f.tell())


def read_ply_vertices(path: str | os.PathLike[str]) -> dict[str, np.ndarray]:
    """Read every scalar property of the ``vertex`` element of a PLY file.

    Args:
        path: a PLY file (ASCII, binary little- or big-endian).

    Returns:
        ``{property name: (N,) array}`` in the file's property order; binary files keep their
        property types (in native byte order), ASCII files give float64.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"PLY file not found: {path}")
    size = path.stat().st_size
    with open(path, "rb") as f:
        header = _read_header(path, f)
        vertex = None
        skip_bytes = 0
        skip_lines = 0
        for el in header.elements:
            if el.name == "vertex":
                vertex = el
                break
            if header.format != "ascii":
                if el.list_properties and el.count:
                    raise ValueError(
                        f"{path}: element {el.name!r} with list properties comes before "
                        "'vertex'; such files are not supported"
                    )
                skip_bytes += el.count * np.dtype([(n, c) for n, c in el.properties]).itemsize
            skip_lines += el.count
        if vertex is None:
            raise ValueError(f"{path}: PLY file has no 'vertex' element")
        if vertex.list_properties:
            raise ValueError(
                f"{path}: 'vertex' has list properties {vertex.list_properties}; "
                "Gaussian PLY files have scalar properties only"
            )
        if not vertex.properties:
            raise ValueError(f"{path}: 'vertex' element has no properties")
        n = vertex.count
        if header.format == "ascii":
            return _read_ascii(path, f, vertex, skip_lines)
        endian = _FORMATS[header.format]
        dtype = np.dtype([(name, endian + code) for name, code in vertex.properties])
        start = header.data_offset + skip_bytes
        expected = n * dtype.itemsize
        found = max(0, size - start)
        if found < expected:
            raise ValueError(
                f"{path}: truncated PLY data: {n} vertices x {dtype.itemsize} bytes = "
                f"{expected} bytes expected after byte {start}, found {found}"
            )
        f.seek(start)
        data = np.fromfile(f, dtype=dtype, count=n)
    if data.shape[0] != n:  # pragma: no cover - guarded by the size check
        raise ValueError(f"{path}: truncated PLY data: expected {n} vertices, read {data.shape[0]}")
    native = dtype.newbyteorder("=")
    data = data.astype(native, copy=False)
    return {name: data[name] for name, _ in vertex.properties}


def _read_ascii(path: Path, f, vertex: _Element, skip_lines: int) -> dict[str, np.ndarray]:
    text = f.read().decode("ascii", errors="replace")
    lines = [ln for ln in text.splitlines() if ln.strip()]
    n, p = vertex.count, len(vertex.properties)
    rows = lines[skip_lines : skip_lines + n]
    if len(rows) < n:
        raise ValueError(
            f"{path}: truncated ASCII PLY data: expected {n} vertex lines, found {len(rows)}"
        )
    tokens = " ".join(rows).split()
    if len(tokens) != n * p:
        raise ValueError(
            f"{path}: malformed ASCII PLY data: expected {n} x {p} = {n * p} vertex values, "
            f"found {len(tokens)}"
        )
    try:
        values = np.array(tokens, dtype=np.float64).reshape(n, p)
    except ValueError as err:
        raise ValueError(f"{path}: malformed ASCII PLY data: {err}") from None
    return {name: values[:, i] for i, (name, _) in enumerate(vertex.properties)}


# ---------------------------------------------------------------------- load / save PLY


def _sigmoid(v: np.ndarray) -> np.ndarray:
    e = np.exp(-np.abs(v))
    return np.where(v >= 0, 1.0 / (1.0 + e), e / (1.0 + e))


def _logit(a: np.ndarray) -> np.ndarray:
    return np.log(a) - np.log1p(-a)


def _check_finite(path: Path, props: dict[str, np.ndarray], n: int) -> None:
    """A clear error when Gaussian properties hold NaN or inf: which, how many, where."""
    bad_rows = np.zeros(n, dtype=bool)
    fields = []
    for name, values in props.items():
        if name in _REQUIRED or _F_REST_RE.fullmatch(name):
            v = np.asarray(values)
            if v.dtype.kind == "f":
                bad = ~np.isfinite(v)
                if bad.any():
                    fields.append(name)
                    bad_rows |= bad
    if fields:
        shown = ", ".join(fields[:6]) + (", ..." if len(fields) > 6 else "")
        raise ValueError(f"{path}: {int(bad_rows.sum())} of {n} Gaussians have NaN or inf "
                         f"values (in {shown}; first at vertex {int(np.argmax(bad_rows))}); "
                         "the file is damaged")


def load_ply(
    path: str | os.PathLike[str],
    *,
    device: torch.device | str | None = None,
    dtype: torch.dtype = torch.float32,
) -> Gaussians:
    """Read Gaussians from a 3DGS PLY file (INRIA layout and common variations).

    Properties are looked up by name, so their order does not matter and extra ones (normals,
    colours, ...) are ignored. Required: ``x y z f_dc_0 f_dc_1 f_dc_2 opacity scale_0..2
    rot_0..3``; ``f_rest_*`` is optional, and its count (0, 9, 24, 45) gives the SH degree
    (0..3). Activations (computed in float64): opacity = sigmoid, clamped to
    ``[OPACITY_MIN, OPACITY_MAX]``; scales = exp; ``rot`` (wxyz) renormalised when its norm is
    off by more than :data:`QUAT_RENORM_TOL` (zero quaternions become the identity, with a
    warning). ``f_rest`` is channel-major: ``sh[:, k, c] = f_rest[c * (K - 1) + k - 1]``.

    Args:
        path: the PLY file.
        device: device of the result.
        dtype: floating dtype of the result (default float32).

    Returns:
        :class:`Gaussians` with ``N`` = the vertex count.
    """
    path = Path(path)
    if not dtype.is_floating_point:
        raise ValueError(f"load_ply: dtype must be floating, got {dtype}")
    props = read_ply_vertices(path)
    missing = [name for name in _REQUIRED if name not in props]
    if missing:
        raise ValueError(
            f"{path}: missing required vertex propert{'y' if len(missing) == 1 else 'ies'} "
            f"{', '.join(missing)} (found: {', '.join(props)})"
        )
    rest_idx = sorted(int(m.group(1)) for name in props if (m := _F_REST_RE.fullmatch(name)))
    if len(rest_idx) not in _F_REST_COUNTS:
        raise ValueError(
            f"{path}: found {len(rest_idx)} f_rest_* properties; expected 0, 9, 24 or 45 "
            "(SH degree 0, 1, 2 or 3)"
        )
    if rest_idx != list(range(len(rest_idx))):
        absent = sorted(set(range(len(rest_idx))) - set(rest_idx))
        raise ValueError(
            f"{path}: f_rest_* properties must be numbered 0..{len(rest_idx) - 1}; "
            f"missing f_rest_{absent[0] if absent else '?'}"
        )
    n = next(iter(props.values())).shape[0]
    k = (_F_REST_COUNTS[len(rest_idx)] + 1) ** 2
    _check_finite(path, props, n)

    def col(name: str) -> np.ndarray:
        return np.asarray(props[name], dtype=np.float64)

    means = np.stack([col("x"), col("y"), col("z")], axis=1)
    sh = np.empty((n, k, 3), dtype=np.float64)
    sh[:, 0, :] = np.stack([col(f"f_dc_{c}") for c in range(3)], axis=1)
    if k > 1:
        rest = np.stack([col(f"f_rest_{i}") for i in range(3 * (k - 1))], axis=1)
        sh[:, 1:, :] = rest.reshape(n, 3, k - 1).transpose(0, 2, 1)
    opacities = np.clip(_sigmoid(col("opacity")), OPACITY_MIN, OPACITY_MAX)
    with np.errstate(over="ignore"):
        scales = np.exp(np.stack([col(f"scale_{i}") for i in range(3)], axis=1))
    big = ~np.isfinite(scales).all(axis=1)
    if big.any():
        raise ValueError(f"{path}: {int(big.sum())} of {n} Gaussians have a log-scale too "
                         f"large to represent (scale_0..2, first at vertex "
                         f"{int(np.argmax(big))}); the file is damaged")
    quats = np.stack([col(f"rot_{i}") for i in range(4)], axis=1)
    norm = np.linalg.norm(quats, axis=1)
    zero = ~(norm > 0)
    if zero.any():
        warnings.warn(
            f"{path}: {int(zero.sum())} Gaussians have a zero (or NaN) rotation quaternion; "
            "they get the identity rotation",
            stacklevel=2,
        )
        quats[zero] = (1.0, 0.0, 0.0, 0.0)
        norm[zero] = 1.0
    off = np.abs(norm - 1.0) > QUAT_RENORM_TOL
    quats[off] /= norm[off, None]

    def tensor(a: np.ndarray) -> torch.Tensor:
        # float64 -> dtype: a single rounding
        return torch.from_numpy(np.ascontiguousarray(a, dtype=np.float64)).to(
            device=device, dtype=dtype
        )

    return Gaussians(
        means=tensor(means),
        quats=tensor(quats),
        scales=tensor(scales),
        opacities=tensor(opacities),
        sh=tensor(sh),
    )


def _ply_property_names(sh_degree: int) -> list[str]:
    k = (sh_degree + 1) ** 2
    return (
        ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
        + [f"f_rest_{i}" for i in range(3 * (k - 1))]
        + ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
    )


def save_ply(path: str | os.PathLike[str], gaussians: Gaussians) -> Path:
    """Write Gaussians as an INRIA 3DGS PLY file, atomically.

    Layout: ``binary_little_endian 1.0``, ``element vertex N``, float32 properties
    ``x y z nx ny nz f_dc_0 f_dc_1 f_dc_2 f_rest_0 .. f_rest_{3(K-1)-1} opacity scale_0
    scale_1 scale_2 rot_0 rot_1 rot_2 rot_3``; normals are zero; ``f_rest`` is channel-major
    (``f_rest[c * (K - 1) + k - 1] = sh[:, k, c]``); opacity is stored as
    ``logit(clamp(opacity, OPACITY_MIN, OPACITY_MAX))``, scales as ``log``, ``rot`` as the
    wxyz quaternion as it is. Values are converted in float64 and rounded once to float32.
    The file is written to a temporary file in the same folder and renamed, so on error no
    partial file remains (an existing file is left as it was).

    Args:
        path: destination; its folder must exist.
        gaussians: the Gaussians (any device and floating dtype; scales must be > 0).

    Returns:
        ``path`` as a :class:`~pathlib.Path`.
    """
    path = Path(path)
    a = gaussian_arrays(gaussians, "save_ply")
    scales = a["scales"]
    if scales.size and not (scales > 0).all():
        bad = int(np.argwhere(~(scales > 0))[0, 0])
        raise ValueError(
            f"save_ply({path}): Gaussians.scales must be > 0 to be stored as log; "
            f"Gaussian {bad} has {scales[bad].tolist()}"
        )
    n, k = a["sh"].shape[0], a["sh"].shape[1]
    sh_degree = sh_degree_from_bases(k)
    names = _ply_property_names(sh_degree)
    columns = [
        a["means"],
        np.zeros((n, 3)),
        a["sh"][:, 0, :],
        a["sh"][:, 1:, :].transpose(0, 2, 1).reshape(n, 3 * (k - 1)),
        _logit(np.clip(a["opacities"], OPACITY_MIN, OPACITY_MAX))[:, None],
        np.log(scales),
        a["quats"],
    ]
    table = np.concatenate(columns, axis=1).astype("<f4")
    assert table.shape == (n, len(names))
    header = (
        "ply\nformat binary_little_endian 1.0\n"
        f"element vertex {n}\n"
        + "".join(f"property float {name}\n" for name in names)
        + "end_header\n"
    ).encode("ascii")
    return atomic_write_bytes(path, [header, table.tobytes()])

"""Reading pickles without running their code.

Pickles can run arbitrary code when loaded, yet the official SMPL model files (``.pkl``) and
several datasets (EMDB's ``*_data.pkl``, NeuMan's ``alignments.npy`` and joblib files) are
pickles. :func:`load_pickle` reads them with a restricted unpickler: it rebuilds plain Python
containers, numbers, strings and numpy arrays, and replaces the few foreign classes those files
hold by numpy arrays, without importing the foreign packages:

- ``scipy.sparse`` CSC/CSR/COO matrices (SMPL's ``J_regressor``) become dense arrays;
- ``chumpy.ch.Ch`` arrays (older SMPL files) become their value ``x``;
- joblib's ``NumpyArrayWrapper`` (``joblib.dump`` files, e.g. NeuMan's
  ``smpl_output_*.pkl``) become the array whose raw bytes follow the wrapper in the file
  (joblib's own layout: ``joblib/numpy_pickle.py``, ``NumpyArrayWrapper.read_array``).

Any other class or function is refused with a :class:`ValueError` naming the file and the
class. Python 2 pickles (the SMPL ``.pkl`` files) are read with ``encoding="latin1"``, as numpy
arrays need. Users: the SMPL reader (:mod:`gush3r.body`), the dataset readers
(:mod:`gush3r.data`) and the LPIPS weight converter (:mod:`gush3r.eval.lpips`).
"""

from __future__ import annotations

import copyreg
import io
import os
import pickle
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["load_npy_object", "load_pickle", "loads_pickle"]

try:  # numpy >= 2 moved numpy.core to numpy._core
    from numpy._core import multiarray as _multiarray
    from numpy._core import numeric as _numeric
except ImportError:  # pragma: no cover - numpy 1.x
    from numpy.core import multiarray as _multiarray
    from numpy.core import numeric as _numeric

_NUMPY_CORE = ("numpy.core", "numpy._core")


def _encode_latin1(text: str, encoding: str = "utf-8") -> bytes:
    """``_codecs.encode`` as Python 3 pickles bytes with protocols 0-2 (latin-1 only)."""
    if encoding.replace("-", "").replace("_", "").lower() != "latin1":
        raise pickle.UnpicklingError(f"refusing _codecs.encode with encoding {encoding!r}")
    return text.encode("latin-1")


_ALLOWED: dict[tuple[str, str], Any] = {
    ("_codecs", "encode"): _encode_latin1,
    ("numpy", "ndarray"): np.ndarray,
    ("numpy", "dtype"): np.dtype,
    ("copy_reg", "_reconstructor"): copyreg._reconstructor,
    ("copyreg", "_reconstructor"): copyreg._reconstructor,
    ("__builtin__", "object"): object,
    ("builtins", "object"): object,
    ("__builtin__", "set"): set,
    ("builtins", "set"): set,
    ("__builtin__", "frozenset"): frozenset,
    ("builtins", "frozenset"): frozenset,
    ("builtins", "bytearray"): bytearray,
    ("collections", "OrderedDict"): dict,
}
for _core in _NUMPY_CORE:
    _ALLOWED[(f"{_core}.multiarray", "_reconstruct")] = _multiarray._reconstruct
    _ALLOWED[(f"{_core}.multiarray", "scalar")] = _multiarray.scalar
    _ALLOWED[(f"{_core}.numeric", "_frombuffer")] = _numeric._frombuffer

_SPARSE = {"csc_matrix": "csc", "csr_matrix": "csr", "coo_matrix": "coo",
           "csc_array": "csc", "csr_array": "csr", "coo_array": "coo"}
_JOBLIB_MODULES = ("joblib.numpy_pickle", "sklearn.externals.joblib.numpy_pickle")
# Magic bytes of the compressed files joblib can write (old zlib, zlib, gzip, bz2, xz, lzma,
# lz4); no pickle starts with them.
_COMPRESSED = (b"ZF", b"x\x01", b"x^", b"x\x9c", b"x\xda", b"\x1f\x8b", b"BZh", b"\xfd7zXZ",
               b"]\x00\x00", b"\x04\x22\x4d\x18")


class _StandIn:
    """An object of a foreign class, kept as its pickled state (``__dict__``)."""

    kind = ""

    def __setstate__(self, state: Any) -> None:
        if isinstance(state, tuple) and len(state) == 2:  # (dict state, slot state)
            state = {**(state[0] or {}), **(state[1] or {})}
        if not isinstance(state, dict):
            state = {"state": state}
        self.__dict__.update(state)


class _Sparse(_StandIn):
    kind = "sparse"


class _Chumpy(_StandIn):
    kind = "chumpy"


class _JoblibArray(_StandIn):
    kind = "joblib"


def _dense(obj: _Sparse, fmt: str, where: str) -> np.ndarray:
    """A scipy sparse matrix's pickled state -> dense ``(rows, cols)`` float64 array."""
    d = obj.__dict__
    shape = d.get("_shape", d.get("shape"))
    try:
        rows, cols = (int(s) for s in shape)
        out = np.zeros((rows, cols), dtype=np.float64)
        data = np.asarray(d["data"], dtype=np.float64)
        if fmt == "coo":
            coords = d.get("coords") or (d["row"], d["col"])
            np.add.at(out, (np.asarray(coords[0]), np.asarray(coords[1])), data)
            return out
        index = np.asarray(d["indices"], dtype=np.int64)
        ptr = np.asarray(d["indptr"], dtype=np.int64)
        major = np.repeat(np.arange(ptr.size - 1), np.diff(ptr))
        if fmt == "csc":  # indices are rows, indptr runs over columns
            np.add.at(out, (index, major), data)
        else:
            np.add.at(out, (major, index), data)
    except (KeyError, TypeError, ValueError, IndexError) as exc:
        raise ValueError(f"{where}: a scipy sparse matrix whose state cannot be read ({exc})"
                         ) from None
    return out


def _resolve(obj: Any, where: str) -> Any:
    """Replace stand-ins (recursively, in containers) by numpy arrays."""
    if isinstance(obj, _Sparse):
        return _dense(obj, obj.fmt, where)
    if isinstance(obj, _Chumpy):
        if "x" not in obj.__dict__:
            raise ValueError(
                f"{where}: holds a chumpy expression that is not a plain array; remove the "
                "chumpy objects first (smplx's tools/clean_ch.py) or save the arrays as .npz"
            )
        return np.asarray(_resolve(obj.__dict__["x"], where))
    if isinstance(obj, _StandIn):
        raise ValueError(f"{where}: unsupported pickled object {type(obj).__name__}")
    if isinstance(obj, np.ndarray) and obj.dtype == object:
        out = np.empty(obj.shape, dtype=object)
        for i, v in np.ndenumerate(obj):
            out[i] = _resolve(v, where)
        return out
    if isinstance(obj, dict):
        return {k: _resolve(v, where) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_resolve(v, where) for v in obj]
    if isinstance(obj, tuple):
        return tuple(_resolve(v, where) for v in obj)
    return obj


def _read_joblib_array(wrapper: _JoblibArray, file: io.BufferedIOBase, where: str) -> np.ndarray:
    """The array whose raw bytes follow a joblib ``NumpyArrayWrapper`` in the file."""
    d = wrapper.__dict__
    try:
        dtype = np.dtype(d["dtype"])
        shape = tuple(int(s) for s in d["shape"])
        order = d.get("order", "C")
    except (KeyError, TypeError) as exc:
        raise ValueError(f"{where}: a joblib array wrapper without dtype/shape ({exc})") from None
    if dtype.hasobject:
        raise ValueError(f"{where}: joblib object arrays are not supported")
    if d.get("numpy_array_alignment_bytes") is not None:  # joblib >= 1.2: padding first
        pad = file.read(1)
        if len(pad) != 1:
            raise ValueError(f"{where}: truncated joblib file (array padding)")
        file.read(pad[0])
    count = int(np.prod(shape, dtype=np.int64))
    raw = file.read(count * dtype.itemsize)
    if len(raw) != count * dtype.itemsize:
        raise ValueError(f"{where}: truncated joblib file (array of shape {shape} {dtype})")
    flat = np.frombuffer(raw, dtype=dtype, count=count)
    if order == "F":
        return flat.reshape(shape[::-1]).transpose().copy()
    return flat.reshape(shape).copy()


class _RestrictedUnpickler(pickle._Unpickler):
    """The pure-Python unpickler (its BUILD step can be hooked, as joblib's own is), limited
    to :data:`_ALLOWED` and the stand-ins."""

    dispatch = pickle._Unpickler.dispatch.copy()

    def __init__(self, file: io.BufferedIOBase, where: str) -> None:
        super().__init__(file, encoding="latin1")
        self._raw = file
        self._where = where

    def find_class(self, module: str, name: str) -> Any:
        found = _ALLOWED.get((module, name))
        if found is not None:
            return found
        if module.startswith("scipy.sparse") and name in _SPARSE:
            return type(f"_Sparse_{_SPARSE[name]}", (_Sparse,), {"fmt": _SPARSE[name]})
        if module.startswith("chumpy") and name == "Ch":
            return _Chumpy
        if module in _JOBLIB_MODULES and name == "NumpyArrayWrapper":
            return _JoblibArray
        raise ValueError(
            f"{self._where}: refusing to load pickled {module}.{name} (gush3r only rebuilds "
            "numpy arrays and plain containers from pickles, which can otherwise run code)"
        )

    def _load_build(self) -> None:
        pickle._Unpickler.load_build(self)
        if isinstance(self.stack[-1], _JoblibArray):
            self.stack[-1] = _read_joblib_array(self.stack[-1], self._raw, self._where)

    dispatch[pickle.BUILD[0]] = _load_build


def _unpickle(file: io.BufferedIOBase, where: str) -> Any:
    try:
        obj = _RestrictedUnpickler(file, where).load()
    except ValueError:
        raise
    except (pickle.UnpicklingError, EOFError, TypeError, AttributeError, IndexError,
            KeyError, UnicodeDecodeError, MemoryError) as exc:
        raise ValueError(f"{where}: not a readable pickle ({type(exc).__name__}: {exc})"
                         ) from None
    return _resolve(obj, where)


def load_pickle(path: str | os.PathLike[str]) -> Any:
    """The object pickled in ``path`` (a plain pickle or an uncompressed ``joblib.dump``
    file), with foreign arrays rebuilt as numpy arrays (see the module docstring).

    Raises:
        FileNotFoundError: ``path`` does not exist.
        ValueError: not a pickle, a compressed joblib file, or a pickle holding anything but
            plain containers, numbers, strings and (sparse, chumpy, joblib) arrays; the
            message names the file.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path} does not exist")
    with open(path, "rb") as f:
        head = f.read(6)
        if any(head.startswith(m) for m in _COMPRESSED):
            raise ValueError(f"{path}: a compressed joblib file; gush3r reads uncompressed "
                             "ones (re-save it with joblib.dump(obj, path, compress=0))")
        f.seek(0)
        return _unpickle(f, str(path))


def loads_pickle(data: bytes, where: str = "pickle") -> Any:
    """:func:`load_pickle` of bytes in memory; ``where`` names them in errors."""
    return _unpickle(io.BytesIO(data), where)


def load_npy_object(path: str | os.PathLike[str]) -> Any:
    """The object held by an ``.npy`` file of dtype object (``np.save`` of a dict or list,
    which ``np.load(allow_pickle=True)`` would unpickle), read with the restricted unpickler.
    A 0-d object array gives its element; a plain numeric ``.npy`` gives the array.

    Raises:
        FileNotFoundError: ``path`` does not exist.
        ValueError: not an ``.npy`` file, or its pickle holds something refused.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path} does not exist")
    with open(path, "rb") as f:
        try:
            version = np.lib.format.read_magic(f)
            read_header = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                           else np.lib.format.read_array_header_2_0)
            shape, _fortran, dtype = read_header(f)
        except ValueError as exc:
            raise ValueError(f"{path}: not an .npy file ({exc})") from None
        if not dtype.hasobject:
            f.seek(0)
            return np.load(f, allow_pickle=False)
        obj = _unpickle(f, str(path))
    if isinstance(obj, np.ndarray) and obj.dtype == object and obj.shape == () and shape == ():
        return obj[()]
    return obj

"""gush3r.io.safe_pickle: the restricted unpickler behind SMPL .pkl files and the EMDB and
NeuMan annotations (plain pickles, joblib files, object .npy files)."""

from __future__ import annotations

import os
import pickle
import sys
import types
import zlib

import numpy as np
import pytest

from gush3r.io.safe_pickle import load_npy_object, load_pickle


class _JoblibWrapperModule:
    """Registers, while in use, a stand-in ``joblib.numpy_pickle.NumpyArrayWrapper`` so that
    pickle can write files in joblib's layout without joblib."""

    def __enter__(self):
        module = types.ModuleType("joblib.numpy_pickle")

        class NumpyArrayWrapper:
            def __init__(self, array, alignment):
                self.subclass, self.shape, self.dtype = np.ndarray, array.shape, array.dtype
                f_only = array.flags.f_contiguous and not array.flags.c_contiguous
                self.order = "F" if f_only else "C"
                self.allow_mmap = True
                if alignment:
                    self.numpy_array_alignment_bytes = 16

        NumpyArrayWrapper.__module__ = module.__name__
        NumpyArrayWrapper.__qualname__ = "NumpyArrayWrapper"
        module.NumpyArrayWrapper = NumpyArrayWrapper
        self.saved = {k: sys.modules.get(k) for k in ("joblib", "joblib.numpy_pickle")}
        sys.modules["joblib"] = types.ModuleType("joblib")
        sys.modules["joblib.numpy_pickle"] = module
        return NumpyArrayWrapper

    def __exit__(self, *exc):
        for k, v in self.saved.items():
            if v is None:
                sys.modules.pop(k, None)
            else:
                sys.modules[k] = v


def write_joblib(path, obj, protocol=3, alignment=False):
    """Writes ``obj`` in joblib's layout (``joblib/numpy_pickle.py``): each numpy array is
    pickled as a ``joblib.numpy_pickle.NumpyArrayWrapper`` whose raw bytes follow it in the
    file (after a padding-length byte and padding when ``alignment``, as joblib >= 1.2)."""
    with _JoblibWrapperModule() as Wrapper:

        class Writer(pickle._Pickler):
            def save(self, obj, save_persistent_id=True):
                if type(obj) is not np.ndarray:
                    return super().save(obj, save_persistent_id)
                wrapper = Wrapper(obj, alignment)
                super().save(wrapper)
                if self.proto >= 4:
                    self.framer.commit_frame(force=True)
                if alignment:
                    pad = 16 - (f.tell() + 1) % 16
                    f.write(bytes([pad]) + b"\xff" * pad)
                f.write(obj.tobytes(order=wrapper.order))

        with open(path, "wb") as f:
            Writer(f, protocol=protocol).dump(obj)
    return path


def fits(rng):
    return {1: {"pose": [rng.normal(size=72).astype(np.float32) for _ in range(4)],
                "betas": np.asfortranarray(rng.normal(size=(4, 10))),
                "joints2d": rng.normal(size=(4, 24, 2)).astype(np.float32), "n": 4}}


@pytest.mark.parametrize("protocol,alignment", [(2, False), (3, False), (4, False), (4, True),
                                                (5, True)])
def test_joblib_layout(tmp_path, protocol, alignment):
    ref = fits(np.random.default_rng(protocol))
    got = load_pickle(write_joblib(tmp_path / "smpl_output_romp.pkl", ref, protocol,
                                   alignment))
    assert got[1]["n"] == 4 and len(got[1]["pose"]) == 4
    for a, b in zip(got[1]["pose"], ref[1]["pose"], strict=True):
        assert a.dtype == np.float32 and np.array_equal(a, b)
    assert np.array_equal(got[1]["betas"], ref[1]["betas"])
    assert np.array_equal(got[1]["joints2d"], ref[1]["joints2d"])


def test_real_joblib_files(tmp_path):
    joblib = pytest.importorskip("joblib")
    ref = fits(np.random.default_rng(9))
    joblib.dump(ref, tmp_path / "a.pkl")
    got = load_pickle(tmp_path / "a.pkl")
    assert np.array_equal(got[1]["betas"], ref[1]["betas"])
    joblib.dump(ref, tmp_path / "z.pkl", compress=3)
    with pytest.raises(ValueError, match="compressed joblib"):
        load_pickle(tmp_path / "z.pkl")


def test_plain_pickles_every_protocol(tmp_path):
    rng = np.random.default_rng(1)
    ref = {"gender": "female", "n_frames": 3, "good_frames_mask": np.array([True, False, True]),
           "camera": {"intrinsics": rng.normal(size=(3, 3)), "width": np.int64(1440)},
           "ids": (1, 2.5, None), "bytes": b"\x00\xff", "set": {1, 2}}
    for protocol in range(pickle.HIGHEST_PROTOCOL + 1):
        path = tmp_path / f"p{protocol}.pkl"
        path.write_bytes(pickle.dumps(ref, protocol=protocol))
        got = load_pickle(path)
        assert got["gender"] == "female" and got["ids"] == (1, 2.5, None)
        assert got["bytes"] == b"\x00\xff" and got["set"] == {1, 2}
        assert np.array_equal(got["good_frames_mask"], ref["good_frames_mask"])
        assert np.array_equal(got["camera"]["intrinsics"], ref["camera"]["intrinsics"])
        assert int(got["camera"]["width"]) == 1440


def test_sparse_matrices_become_dense(tmp_path):
    sparse = pytest.importorskip("scipy.sparse")
    M = sparse.random(24, 40, density=0.2, format="csc", random_state=3)
    for fmt in ("csc", "csr", "coo"):
        (tmp_path / "m.pkl").write_bytes(pickle.dumps({"J": M.asformat(fmt)}, protocol=2))
        np.testing.assert_array_equal(load_pickle(tmp_path / "m.pkl")["J"], M.toarray())


def test_object_npy_files(tmp_path):
    rng = np.random.default_rng(2)
    table = {f"{i:05d}.png": rng.normal(size=(4, 3)) for i in range(3)}
    np.save(tmp_path / "alignments.npy", table, allow_pickle=True)
    got = load_npy_object(tmp_path / "alignments.npy")
    assert sorted(got) == sorted(table)
    assert all(np.array_equal(got[k], table[k]) for k in table)
    np.save(tmp_path / "plain.npy", rng.normal(size=(2, 5)))
    assert load_npy_object(tmp_path / "plain.npy").shape == (2, 5)
    (tmp_path / "junk.npy").write_bytes(b"junk")
    with pytest.raises(ValueError, match="junk.npy"):
        load_npy_object(tmp_path / "junk.npy")


class _RunsCode:
    def __reduce__(self):
        return (os.system, ("echo unsafe",))


def test_code_is_never_run(tmp_path):
    (tmp_path / "evil.pkl").write_bytes(pickle.dumps({"x": _RunsCode()}))
    with pytest.raises(ValueError, match=r"evil.pkl: refusing to load pickled (posix|os)\.system"):
        load_pickle(tmp_path / "evil.pkl")
    np.save(tmp_path / "evil.npy", np.array([_RunsCode()], dtype=object), allow_pickle=True)
    with pytest.raises(ValueError, match="refusing"):
        load_npy_object(tmp_path / "evil.npy")


def test_missing_and_broken_files(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.pkl"):
        load_pickle(tmp_path / "nope.pkl")
    (tmp_path / "text.pkl").write_text("hello")
    with pytest.raises(ValueError, match="text.pkl: not a readable pickle"):
        load_pickle(tmp_path / "text.pkl")
    (tmp_path / "cut.pkl").write_bytes(pickle.dumps({"a": np.ones(100)})[:60])
    with pytest.raises(ValueError, match="cut.pkl"):
        load_pickle(tmp_path / "cut.pkl")
    (tmp_path / "z.pkl").write_bytes(zlib.compress(pickle.dumps(1)))
    with pytest.raises(ValueError, match="compressed"):
        load_pickle(tmp_path / "z.pkl")

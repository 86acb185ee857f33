"""Synthetic stand-ins for the licensed SMPL and SMPL-X model files: random ``.npz`` files with
the real key names, shapes and kinematic trees, for benchmarks (``benchmarks/body.py``) and
tests (``tests/conftest.py`` puts this folder on ``sys.path``) where the real files are not
available. They are not bodies: a random blob of vertices, joints regressed from 8 random
vertices each.

    from synthetic_smpl import write_synthetic_smplx
    SMPLXBody(write_synthetic_smplx(tmp / "SMPLX_NEUTRAL.npz", seed=0))
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from gush3r.body.smpl import SMPL
from gush3r.body.smpl_files import ModelKind
from gush3r.body.smplx import SMPLX

__all__ = ["write_synthetic_model", "write_synthetic_smpl", "write_synthetic_smplx"]


def write_synthetic_model(kind: ModelKind, path: str | os.PathLike, *, num_vertices: int,
                          num_faces: int | None = None, num_shape_dirs: int,
                          seed: int = 0, float_dtype=np.float32,
                          root_parent: int = 4294967295) -> Path:
    """Writes a random ``.npz`` stand-in with the real key names and shapes of ``kind``, for
    tests and benchmarks where the licensed file is not available. It is not a body: a blob
    of vertices, joints regressed from 8 random vertices each, 1 to 3 skinning joints per
    vertex (some one-hot), small random shape/pose directions, the real kinematic tree
    (:attr:`~gush3r.body.smpl_files.ModelKind.parents`).

    Args:
        kind: the model.
        path: where to write the ``.npz``.
        num_vertices: V.
        num_faces: F (default ``max(2 V - 42, 1)``).
        num_shape_dirs: ``shapedirs`` columns (shape plus expression directions).
        seed: numpy seed.
        float_dtype: dtype of the float arrays.
        root_parent: the root's entry in ``kintree_table`` row 0 (real files: 4294967295).

    Returns:
        the path written.
    """
    rng = np.random.default_rng(seed)
    V, J = num_vertices, kind.num_joints
    F = max(2 * V - 42, 1) if num_faces is None else num_faces
    v_template = rng.normal(size=(V, 3)) * np.array([0.25, 0.5, 0.12]) + np.array([0, 0.3, 0])
    J_regressor = np.zeros((J, V))
    for j in range(J):
        idx = rng.choice(V, size=min(8, V), replace=False)
        w = rng.uniform(0.2, 1.0, size=idx.size)
        J_regressor[j, idx] = w / w.sum()
    # 1, 2 or 3 distinct joints per vertex (vertex v gets 1 + v % 3), positive, normalised.
    picks = rng.random((V, J)).argsort(axis=1)[:, :3]
    w = rng.uniform(0.2, 1.0, size=(V, 3)) * (np.arange(3) < (1 + np.arange(V) % 3)[:, None])
    weights = np.zeros((V, J))
    np.put_along_axis(weights, picks, w / w.sum(axis=1, keepdims=True), axis=1)
    parents = np.array(kind.parents, dtype=np.int64)
    parents[0] = root_parent
    kintree = np.stack([parents, np.arange(J, dtype=np.int64)])
    arrays = {
        "v_template": v_template,
        "shapedirs": rng.normal(scale=0.01, size=(V, 3, num_shape_dirs)),
        "posedirs": rng.normal(scale=0.005, size=(V, 3, kind.num_pose_features)),
        "J_regressor": J_regressor,
        "weights": weights,
        "kintree_table": kintree,
        "f": rng.integers(0, V, size=(F, 3)).astype(np.int32),
    }
    arrays = {k: (a.astype(float_dtype) if a.dtype == np.float64 else a)
              for k, a in arrays.items()}
    path = Path(path)
    np.savez(path, **arrays)
    return path


def write_synthetic_smplx(path: str | os.PathLike, *, num_vertices: int = 10475,
                          num_faces: int | None = None, layout: str = "v1.0",
                          seed: int = 0, float_dtype=np.float32,
                          root_parent: int = 4294967295) -> Path:
    """Writes a random stand-in with the real SMPL-X key names and shapes, for tests and
    benchmarks where the licensed file is not available (see
    :func:`write_synthetic_model`; not a body), with the real
    kinematic tree (:data:`gush3r.body.smplx.SMPLX_PARENTS`).

    Args:
        path: where to write the ``.npz``.
        num_vertices: V (10475 in real files).
        num_faces: F (default ``max(2 V - 42, 1)``, 20908 for V = 10475).
        layout: ``"v1.0"`` (``shapedirs`` with 10 + 10 directions) or ``"v1.1"`` (300 + 100).
        seed: numpy seed.
        float_dtype: dtype of the float arrays.
        root_parent: the root's entry in ``kintree_table`` row 0 (real files: 4294967295).

    Returns:
        the path written.
    """
    return write_synthetic_model(SMPLX, path, num_vertices=num_vertices, num_faces=num_faces,
                                 num_shape_dirs={"v1.0": 20, "v1.1": 400}[layout], seed=seed,
                                 float_dtype=float_dtype, root_parent=root_parent)


def write_synthetic_smpl(path: str | os.PathLike, *, num_vertices: int = 6890,
                         num_faces: int | None = 13776, num_betas: int = 10, seed: int = 0,
                         float_dtype=np.float32, root_parent: int = 4294967295) -> Path:
    """Writes a random ``.npz`` stand-in with the real SMPL key names and shapes (see
    :func:`write_synthetic_model`; not a body), for tests and
    benchmarks where the licensed file is not available.

    Args:
        path: where to write the ``.npz``.
        num_vertices: V (6890 in real files).
        num_faces: F (13776 in real files; ``None``: ``max(2 V - 42, 1)``).
        num_betas: ``shapedirs`` columns (10 in v1.0.0 files, 300 in v1.1.0).
        seed: numpy seed.
        float_dtype: dtype of the float arrays.
        root_parent: the root's entry in ``kintree_table`` row 0 (real files: 4294967295).

    Returns:
        the path written.
    """
    return write_synthetic_model(SMPL, path, num_vertices=num_vertices, num_faces=num_faces,
                                 num_shape_dirs=num_betas, seed=seed, float_dtype=float_dtype,
                                 root_parent=root_parent)

"""The SMPL family's model files: what distinguishes a member (:class:`ModelKind`), where its
licensed file is looked for (:func:`find_model_file`), and reading and checking its arrays
(:func:`load_model_arrays`). The model built from them is
:class:`~gush3r.body.smpl_family.SMPLFamilyBody`.

File layout (the key names of the official files, as the ``smplx`` package reads them:
``vchoutas/smplx``, ``smplx/body_models.py``): ``v_template (V, 3)``, ``shapedirs (V, 3, K)``,
``posedirs (V, 3, 9 (J - 1))`` or ``(9 (J - 1), 3V)``, ``J_regressor (J, V)``,
``weights (V, J)``, ``kintree_table (2, J)`` (parents in row 0, root -1 or 4294967295),
``f (F, 3)``. ``.npz`` files are read with ``allow_pickle=False``; official ``.pkl`` files
(SMPL) with :func:`gush3r.io.safe_pickle.load_pickle`, which rebuilds their scipy sparse
``J_regressor`` and chumpy arrays without running pickled code.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from gush3r.body.skinning import topological_order
from gush3r.io.safe_pickle import load_pickle

__all__ = ["ModelKind", "default_model_paths", "find_model_file", "load_model_arrays"]


@dataclass(frozen=True)
class ModelKind:
    """What distinguishes one member of the SMPL family.

    Attributes:
        name: :attr:`BodyParams.model` and :attr:`~gush3r.body.smpl_family.SMPLFamilyBody.name`
            ("smpl", "smplx").
        label: the model's name in messages ("SMPL", "SMPL-X").
        joint_names: the ``J`` joints in the model's order.
        parents: the real files' kinematic tree (the model uses the file's
            ``kintree_table``; ``benchmarks/synthetic_smpl.py``'s stand-in files hold it).
        shape_splits: number of ``shapedirs`` columns -> how many of them are shape
            directions (the rest are expression); ``None``: any number, all shape.
        a_pose_degrees: canonical A-pose, joint name -> rotation about +Z in degrees.
        stem: file name without extension of the default (neutral) model.
        extensions: accepted file extensions, in the order a folder is searched.
        env_var: environment variable naming the folder of the model files.
        cache_dir: folder name under ``~/.cache/gush3r/body_models/``.
        licence_help: how to get the licensed file; ``{places}`` is replaced by where the
            default files are looked for.
    """

    name: str
    label: str
    joint_names: tuple[str, ...]
    parents: tuple[int, ...]
    shape_splits: dict[int, int] | None
    a_pose_degrees: dict[str, float]
    stem: str
    extensions: tuple[str, ...]
    env_var: str
    cache_dir: str
    licence_help: str = field(repr=False)

    @property
    def num_joints(self) -> int:
        return len(self.joint_names)

    @property
    def num_pose_features(self) -> int:
        return 9 * (self.num_joints - 1)


# ---------------------------------------------------------------------- finding the file


def default_model_paths(kind: ModelKind, stem: str | None = None) -> list[Path]:
    """Where a model file ``stem`` (default ``kind.stem``) is looked for, in order:
    ``$<env_var>/<stem>.<ext>`` (when the variable is set), then
    ``~/.cache/gush3r/body_models/<cache_dir>/<stem>.<ext>``, each extension in turn."""
    stem = stem or kind.stem
    folders = []
    env = os.environ.get(kind.env_var)
    if env:
        folders.append(Path(env).expanduser())
    folders.append(Path.home() / ".cache" / "gush3r" / "body_models" / kind.cache_dir)
    return [folder / f"{stem}{ext}" for folder in folders for ext in kind.extensions]


def find_model_file(kind: ModelKind, path: str | os.PathLike | None = None,
                    stem: str | None = None) -> Path:
    """The model file to load: ``path`` (a file, or a folder holding ``<stem>.<ext>``), else
    the first of :func:`default_model_paths` that exists.

    Raises:
        FileNotFoundError: with where it looked and how to get the licensed file.
    """
    stem = stem or kind.stem
    if path is not None:
        p = Path(path).expanduser()
        candidates = [p / f"{stem}{ext}" for ext in kind.extensions] if p.is_dir() else [p]
    else:
        candidates = default_model_paths(kind, stem)
    for p in candidates:
        if p.is_file():
            return p
    places = ", ".join(str(p) for p in candidates)
    default_places = ", ".join([f"${kind.env_var}/{stem}{kind.extensions[0]}",
                                str(default_model_paths(kind, stem)[-len(kind.extensions)])])
    raise FileNotFoundError(f"{kind.label} model file not found (looked for {places}). "
                            + kind.licence_help.format(places=default_places))


# ---------------------------------------------------------------------- reading the file


class _Arrays:
    """The arrays of a model file, by key: an ``.npz`` (opened without pickles) or the dict
    of a safely unpickled ``.pkl``."""

    def __init__(self, kind: ModelKind, path: Path) -> None:
        self.kind, self.path = kind, path
        if path.suffix.lower() == ".pkl" and ".pkl" in kind.extensions:
            data = load_pickle(path)
            if not isinstance(data, dict):
                raise ValueError(f"{path}: expected a pickled dict of {kind.label} arrays, got "
                                 f"{type(data).__name__}")
            self._dict: dict[str, Any] | None = data
            self._npz = None
            return
        try:
            npz = np.load(path, allow_pickle=False)
        except Exception as exc:  # not a zip / not numpy
            raise ValueError(f"{path}: not a readable .npz file ({exc})") from exc
        if not hasattr(npz, "files"):
            raise ValueError(f"{path}: expected an .npz archive of {kind.label} arrays, got a "
                             "single array")
        self._dict, self._npz = None, npz

    def close(self) -> None:
        if self._npz is not None:
            self._npz.close()

    def keys(self) -> list[str]:
        return sorted(self._dict if self._dict is not None else self._npz.files)

    def raw(self, key: str) -> np.ndarray:
        label = self.kind.label
        if key not in self.keys():
            raise ValueError(f"{self.path}: {label} key {key!r} is missing (keys: {self.keys()})")
        if self._dict is not None:
            arr = np.asarray(self._dict[key])
        else:
            try:
                arr = self._npz[key]
            except ValueError as exc:  # object (pickled) arrays, e.g. a scipy sparse matrix
                raise ValueError(
                    f"{self.path}: {label} key {key!r} is a pickled object, which gush3r does "
                    f"not load from an .npz (pickles can run code); save it as a dense array, "
                    f"e.g. np.savez(..., {key}=np.asarray(value.toarray()))"
                ) from exc
        if arr.dtype == object:
            raise ValueError(f"{self.path}: {label} key {key!r} is an object array; save it "
                             "dense")
        return arr

    def check_shape(self, arr: np.ndarray, key: str, shape: tuple, what: str) -> None:
        ok = arr.ndim == len(shape) and all(
            s is None or a == s for a, s in zip(arr.shape, shape, strict=False))
        if not ok:
            want = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"
            raise ValueError(f"{self.path}: {self.kind.label} key {key!r} must be {want} "
                             f"({what}), got {tuple(arr.shape)}")

    def floats(self, key: str, shape: tuple | None = None, what: str = "") -> np.ndarray:
        arr = self.raw(key)
        if not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)):
            raise ValueError(f"{self.path}: {self.kind.label} key {key!r} must be numeric, "
                             f"got {arr.dtype}")
        out = np.asarray(arr, dtype=np.float64)
        if not np.isfinite(out).all():
            raise ValueError(f"{self.path}: {self.kind.label} key {key!r} has non-finite values")
        if shape is not None:
            self.check_shape(out, key, shape, what)
        return out

    def integers(self, key: str, shape: tuple, what: str) -> np.ndarray:
        arr = self.raw(key)
        self.check_shape(arr, key, shape, what)
        if not np.issubdtype(arr.dtype, np.integer):
            raise ValueError(f"{self.path}: {self.kind.label} key {key!r} must be integer, "
                             f"got {arr.dtype}")
        return arr.astype(np.int64)  # uint32 roots (4294967295) stay positive here


def _parents(src: _Arrays, J: int) -> np.ndarray:
    raw = src.integers("kintree_table", (2, J), "parents in row 0")[0]
    parents = np.where((raw < 0) | (raw >= J), -1, raw)
    if parents[0] != -1 or (parents[1:] < 0).any() or (parents == np.arange(J)).any():
        raise ValueError(
            f"{src.path}: {src.kind.label} key 'kintree_table' must have the root (-1 or "
            f"4294967295) first and valid parents for joints 1..{J - 1}, got {raw.tolist()}"
        )
    try:
        topological_order(torch.from_numpy(parents))
    except ValueError as exc:
        raise ValueError(f"{src.path}: {src.kind.label} key 'kintree_table': {exc}") from exc
    return parents


def _shape_directions(src: _Arrays, V: int, num_betas: int, num_expression: int) -> np.ndarray:
    """``(V, 3, num_betas + num_expression)``: the first shape then expression directions."""
    kind, path = src.kind, src.path
    shapedirs = src.floats("shapedirs", (V, 3, None), "shape then expression directions")
    K = shapedirs.shape[2]
    if kind.shape_splits is None:
        n_shape = K
    elif K in kind.shape_splits:
        n_shape = kind.shape_splits[K]
    else:
        want = " or ".join(f"{k} ({s} shape + {k - s} expression)"
                           for k, s in kind.shape_splits.items())
        raise ValueError(f"{path}: {kind.label} key 'shapedirs' has {K} directions; expected "
                         f"{want}")
    n_expr = K - n_shape
    if not 0 <= num_betas <= n_shape:
        raise ValueError(f"{path}: num_betas={num_betas}, but the file has {n_shape} shape "
                         "directions")
    if not 0 <= num_expression <= n_expr:
        raise ValueError(f"{path}: num_expression={num_expression}, but the file has {n_expr} "
                         "expression directions")
    return np.concatenate([shapedirs[:, :, :num_betas],
                           shapedirs[:, :, n_shape:n_shape + num_expression]], axis=2)


def load_model_arrays(kind: ModelKind, path: Path, num_betas: int, num_expression: int
                      ) -> dict[str, np.ndarray]:
    """The arrays of the model file ``path``, checked and in our layouts (float64, int64):
    ``v_template (V, 3)``, ``shape_basis (S + E, 3V)`` (the first ``num_betas`` shape then the
    first ``num_expression`` expression directions), ``pose_basis (9 (J - 1), 3V)``,
    ``J_regressor (J, V)``, ``weights (V, J)``, ``parents (J,)`` (-1 for the root),
    ``faces (F, 3)``.

    Raises:
        ValueError: a key missing or of the wrong shape, type or values (names the file and
            key), or more coefficients asked for than the file has.
    """
    J, P = kind.num_joints, kind.num_pose_features
    src = _Arrays(kind, path)
    try:
        v_template = src.floats("v_template", (None, 3), "V template vertices")
        V = v_template.shape[0]
        if V == 0:
            raise ValueError(f"{path}: {kind.label} key 'v_template' has no vertices")
        parents = _parents(src, J)
        dirs = _shape_directions(src, V, num_betas, num_expression)

        posedirs = src.floats("posedirs")
        if posedirs.shape == (V, 3, P):
            pose_basis = posedirs.reshape(V * 3, P).T
        elif posedirs.shape == (P, V * 3):
            pose_basis = posedirs
        else:
            raise ValueError(f"{path}: {kind.label} key 'posedirs' must be ({V}, 3, {P}) or "
                             f"({P}, {V * 3}), got {tuple(posedirs.shape)}")

        J_regressor = src.floats("J_regressor", (J, V), "dense joint regressor")
        weights = src.floats("weights", (V, J), "skinning weights")
        row_sums = weights.sum(axis=1)
        if (weights < -1e-6).any() or np.abs(row_sums - 1).max() > 1e-3:
            worst = row_sums[np.abs(row_sums - 1).argmax()]
            raise ValueError(f"{path}: {kind.label} key 'weights' must have non-negative rows "
                             f"summing to 1 (worst row sum {worst})")

        faces = src.integers("f", (None, 3), "triangles")
        if faces.size and (faces.min() < 0 or faces.max() >= V):
            raise ValueError(f"{path}: {kind.label} key 'f' has vertex indices outside "
                             f"[0, {V})")
    finally:
        src.close()
    return {
        "v_template": v_template,
        "shape_basis": dirs.reshape(V * 3, -1).T.copy(),  # (S+E, 3V)
        "pose_basis": np.ascontiguousarray(pose_basis),  # (9 (J-1), 3V)
        "J_regressor": J_regressor,
        "weights": weights,
        "parents": parents,
        "faces": faces,
    }

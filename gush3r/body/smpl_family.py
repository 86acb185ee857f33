"""The SMPL family (SMPL, SMPL-X) from a user-supplied model file, with our own linear blend
skinning: one implementation, parametrised by a :class:`ModelKind`.

The model files are licensed (SMPL: https://smpl.is.tue.mpg.de, SMPL-X:
https://smpl-x.is.tue.mpg.de): gush3r never ships or downloads them. Their arrays are kept as
non-persistent buffers, so they never end up in a state dict or a checkpoint that might be
shared.

The model (Loper et al. 2015; Pavlakos et al. 2019), for B bodies with J joints, written from
its equations:

- ``v_shaped = v_template + sum_k betas_k S_k + sum_k expression_k E_k`` (SMPL has no
  expression directions);
- rest joints ``c = J_regressor @ v_shaped``;
- pose feature ``p = [(R_j - I).ravel() for j = 1..J-1]`` (``9 (J - 1)`` numbers; the root
  does not deform the surface), pose offsets ``b(theta) = P p``,
  ``v_posed = v_shaped + b(theta)``;
- forward kinematics :func:`~gush3r.body.skinning.forward_kinematics` (root about its own rest
  position, plus ``translation``), relative transforms ``A_j = G_j T(-c_j)``, per-vertex blend
  ``T_v = sum_j w_vj A_j``, and ``vertices = T_v [v_posed, 1]``.

The canonical pose is an A-pose (:attr:`ModelKind.a_pose_degrees`: both shoulders turned by 45
degrees about the body's forward axis +Z, lowering the arms from the template's T-pose). The
canonical vertices include the A-pose's own pose offsets ``b(A)``, and
:meth:`SMPLFamilyBody.forward` returns per-vertex transforms from those canonical vertices to
the posed ones that are exact: ``T_v = T_v(theta) @ T(b_v(theta) - b_v(A)) @ T_v(A)^-1``.

File layout (the key names of the official files, as the ``smplx`` package reads them:
``vchoutas/smplx``, ``smplx/body_models.py``): ``v_template (V, 3)``, ``shapedirs (V, 3, K)``,
``posedirs (V, 3, 9 (J - 1))`` or ``(9 (J - 1), 3V)``, ``J_regressor (J, V)``,
``weights (V, J)``, ``kintree_table (2, J)`` (parents in row 0, root -1 or 4294967295),
``f (F, 3)``. ``.npz`` files are read with ``allow_pickle=False``; official ``.pkl`` files
(SMPL) with :func:`gush3r.io.safe_pickle.load_pickle`, which rebuilds their scipy sparse
``J_regressor`` and chumpy arrays without running pickled code.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from gush3r.body.base import BodyOutput, BodyParams, CanonicalBody, check_params
from gush3r.body.skinning import (
    blend_transforms,
    forward_kinematics,
    relative_transforms,
    rigid,
    topological_order,
)
from gush3r.io.safe_pickle import load_pickle

__all__ = ["ModelKind", "SMPLFamilyBody", "find_model_file"]


@dataclass(frozen=True)
class ModelKind:
    """What distinguishes one member of the SMPL family.

    Attributes:
        name: :attr:`BodyParams.model` and :attr:`SMPLFamilyBody.name` ("smpl", "smplx").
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


def _load_arrays(kind: ModelKind, path: Path, num_betas: int, num_expression: int
                 ) -> dict[str, np.ndarray]:
    """Reads and checks the arrays; returns float64/int64 numpy arrays in our layouts."""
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


def _rot_z(degrees: float) -> np.ndarray:
    a = math.radians(degrees)
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


# ---------------------------------------------------------------------- the model


class SMPLFamilyBody(torch.nn.Module):
    """A member of the SMPL family (:class:`~gush3r.body.base.BodyModel`) read from a model
    file; subclasses set :attr:`kind` (and so :attr:`name`).

    Args:
        path: the model file, or a folder holding the default one; ``None`` looks in
            :func:`default_model_paths`.
        num_betas: shape coefficients used (the first ``num_betas`` shape directions).
        num_expression: expression coefficients used (the first expression directions).
        dtype, device: of the model's buffers and outputs; inputs are cast to them.
        stem: the file name to look for (without extension) when ``path`` is a folder or
            ``None`` (default :attr:`ModelKind.stem`).

    Raises:
        FileNotFoundError: no file (the message says how to get the licensed model).
        ValueError: a key missing or of the wrong shape or type (names the file and key).
    """

    kind: ModelKind
    name: str

    def __init__(self, path: str | os.PathLike | None = None, *, num_betas: int = 10,
                 num_expression: int = 0, dtype: torch.dtype = torch.float32,
                 device: torch.device | str | None = None, stem: str | None = None) -> None:
        super().__init__()
        kind = self.kind
        J = kind.num_joints
        self.path = find_model_file(kind, path, stem)
        arrays = _load_arrays(kind, self.path, num_betas, num_expression)
        self.num_betas = num_betas
        self.num_expression = num_expression

        v_template = arrays["v_template"]
        J_reg = arrays["J_regressor"]
        V = v_template.shape[0]
        S = num_betas + num_expression
        parents = arrays["parents"]
        # Joints are linear in the coefficients: regress the template and the directions once.
        joint_template = J_reg @ v_template  # (J, 3)
        joint_basis = (arrays["shape_basis"].reshape(S, V, 3).transpose(1, 0, 2)
                       .reshape(V, S * 3))
        joint_basis = (J_reg @ joint_basis).reshape(J, S, 3).transpose(1, 0, 2)

        # The A-pose: its rotations, its pose offsets and the inverse of its blended 3x3
        # parts (both independent of the shape: the A-pose rotations are fixed).
        a_rot = np.tile(np.eye(3), (J, 1, 1))
        for joint, deg in kind.a_pose_degrees.items():
            a_rot[kind.joint_names.index(joint)] = _rot_z(deg)
        a_feat = (a_rot[1:] - np.eye(3)).reshape(-1)
        a_offsets = (a_feat @ arrays["pose_basis"]).reshape(V, 3)
        world = [None] * J
        for j in topological_order(torch.from_numpy(parents)):
            p = parents[j]
            world[j] = a_rot[j] if p < 0 else world[p] @ a_rot[j]
        a_blend = np.einsum("vj,jab->vab", arrays["weights"], np.stack(world))
        if np.abs(np.linalg.det(a_blend)).min() < 1e-6:
            raise ValueError(f"{self.path}: the skinning weights make the A-pose degenerate")
        a_blend_inv = np.linalg.inv(a_blend)

        def buf(name: str, value: np.ndarray, floating: bool = True) -> None:
            t = torch.from_numpy(np.ascontiguousarray(value))
            t = t.to(dtype=dtype if floating else torch.long, device=device)
            self.register_buffer(name, t, persistent=False)

        buf("v_template", v_template)
        buf("shape_basis", arrays["shape_basis"])  # (S+E, 3V)
        buf("pose_basis", arrays["pose_basis"])  # (9 (J-1), 3V)
        buf("joint_template", joint_template)  # (J, 3)
        buf("joint_basis", joint_basis.reshape(S, J * 3))  # (S+E, 3J)
        buf("J_regressor", J_reg)  # (J, V)
        buf("_weights", arrays["weights"])  # (V, J)
        buf("_faces", arrays["faces"], floating=False)
        buf("_parents", parents, floating=False)
        buf("a_pose_rotations", a_rot)  # (J, 3, 3)
        buf("a_pose_offsets", a_offsets)  # (V, 3)
        buf("a_pose_blend_inv", a_blend_inv)  # (V, 3, 3)

    # ------------------------------------------------------------------ protocol properties

    @property
    def num_vertices(self) -> int:
        return self.v_template.shape[0]

    @property
    def num_joints(self) -> int:
        return self.kind.num_joints

    @property
    def faces(self) -> Tensor:
        """``(F, 3)`` long triangle indices."""
        return self._faces

    @property
    def joint_names(self) -> list[str]:
        return list(self.kind.joint_names)

    @property
    def parents(self) -> Tensor:
        """``(J,)`` long parent of each joint (from the file's ``kintree_table``), -1 root."""
        return self._parents

    @property
    def skinning_weights(self) -> Tensor:
        """``(V, J)`` linear-blend-skinning weights, rows summing to 1."""
        return self._weights

    @property
    def dtype(self) -> torch.dtype:
        return self.v_template.dtype

    @property
    def device(self) -> torch.device:
        return self.v_template.device

    def extra_repr(self) -> str:
        return (f"path={str(self.path)!r}, num_vertices={self.num_vertices}, "
                f"num_betas={self.num_betas}, num_expression={self.num_expression}")

    # ------------------------------------------------------------------ pieces

    def _cast(self, x: Tensor) -> Tensor:
        return x.to(device=self.device, dtype=self.dtype)

    def _coefficients(self, shape: Tensor, expression: Tensor | None) -> Tensor:
        """``(B, S + E)`` betas then expression (``None`` or ``(B, 0)`` expression = zeros)."""
        if shape.ndim != 2 or shape.shape[1] != self.num_betas:
            raise ValueError(f"{self.name}: shape must be (B, {self.num_betas}), got "
                             f"{tuple(shape.shape)}")
        B = shape.shape[0]
        shape = self._cast(shape)
        if expression is None or (expression.ndim == 2 and expression.shape == (B, 0)):
            expression = shape.new_zeros(B, self.num_expression)
        elif expression.shape != (B, self.num_expression):
            raise ValueError(f"{self.name}: expression must be (B={B}, {self.num_expression}) "
                             f"or (B, 0), got {tuple(expression.shape)}")
        return torch.cat([shape, self._cast(expression)], dim=1)

    def shaped(self, shape: Tensor, expression: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """Unposed (identity rotations) vertices ``(B, V, 3)`` and rest joints ``(B, J, 3)``
        of ``shape (B, num_betas)`` and ``expression (B, num_expression)``, before any pose
        offsets."""
        coeffs = self._coefficients(shape, expression)
        B = coeffs.shape[0]
        v_shaped = self.v_template + (coeffs @ self.shape_basis).view(B, -1, 3)
        joints = self.joint_template + (coeffs @ self.joint_basis).view(B, self.num_joints, 3)
        return v_shaped, joints

    def pose_offsets(self, rotations: Tensor) -> Tensor:
        """Pose blend shapes ``(B, V, 3)`` of ``rotations (B, J, 3, 3)``: zero when every
        joint but the root is the identity."""
        B = rotations.shape[0]
        eye = torch.eye(3, dtype=rotations.dtype, device=rotations.device)
        feat = (rotations[:, 1:] - eye).reshape(B, self.kind.num_pose_features)
        return (feat @ self.pose_basis).view(B, -1, 3)

    def _check_rotations(self, rotations: Tensor) -> Tensor:
        J = self.num_joints
        if rotations.ndim != 4 or rotations.shape[1:] != (J, 3, 3):
            raise ValueError(f"{self.name}: rotations must be (B, {J}, 3, 3), got "
                             f"{tuple(rotations.shape)}")
        return self._cast(rotations)

    def _a_pose(self, B: int) -> Tensor:
        return self.a_pose_rotations.expand(B, self.num_joints, 3, 3)

    # ------------------------------------------------------------------ protocol methods

    def canonical(self, shape: Tensor, expression: Tensor | None = None) -> CanonicalBody:
        """The A-pose body (pose offsets included) of ``shape (B, num_betas)`` and
        ``expression (B, num_expression)`` (default zeros), at the origin: vertices
        ``(B, V, 3)``, joints ``(B, J, 3)``, joint transforms ``(B, J, 4, 4)``."""
        v_shaped, joints = self.shaped(shape, expression)
        B = v_shaped.shape[0]
        G = forward_kinematics(self._a_pose(B), joints, self._parents)
        T = blend_transforms(self._weights, relative_transforms(G, joints))
        v = v_shaped + self.a_pose_offsets
        vertices = (T[..., :3, :3] @ v[..., None])[..., 0] + T[..., :3, 3]
        return CanonicalBody(vertices=vertices, joints=G[..., :3, 3], joint_transforms=G)

    def rest_params(self, batch_size: int = 1) -> BodyParams:
        """The A-pose with zero betas, zero expression, zero translation."""
        z = torch.zeros(batch_size, 0, dtype=self.dtype, device=self.device)
        return BodyParams(
            rotations=self._a_pose(batch_size).clone(),
            shape=z.new_zeros(batch_size, self.num_betas),
            expression=z.new_zeros(batch_size, self.num_expression),
            translation=z.new_zeros(batch_size, 3),
            model=self.name,
        )

    def forward(self, params: BodyParams) -> BodyOutput:
        """Posed vertices ``(B, V, 3)``, joints ``(B, J, 3)``, canonical-to-posed vertex
        transforms ``(B, V, 4, 4)`` and joint transforms ``(B, J, 4, 4)``.

        ``vertex_transforms`` maps :meth:`canonical` vertices (same shape and expression)
        exactly onto ``vertices``:
        ``T_v = T_v(theta) @ T(b_v(theta) - b_v(A)) @ T_v(A)^-1``, with ``T_v(.)`` the blended
        LBS transforms and ``b_v(.)`` the pose offsets of the pose and of the A-pose.
        """
        check_params(self, params)
        rot = self._check_rotations(params.rotations)
        B = rot.shape[0]
        v_shaped, joints = self.shaped(params.shape, params.expression)
        offsets = self.pose_offsets(rot)
        G = forward_kinematics(rot, joints, self._parents, self._cast(params.translation))
        T = blend_transforms(self._weights, relative_transforms(G, joints))
        M, t = T[..., :3, :3], T[..., :3, 3]
        v_posed = v_shaped + offsets
        vertices = (M @ v_posed[..., None])[..., 0] + t

        # Canonical -> posed. The A-pose blend has 3x3 part a_pose_blend_inv^-1 (fixed) and a
        # shape-dependent translation tA; its inverse is [Minv, -Minv tA].
        GA = forward_kinematics(self._a_pose(B), joints, self._parents)
        tA = self._weights @ relative_transforms(GA, joints)[..., :3, 3]  # (B, V, 3)
        Minv = self.a_pose_blend_inv
        u = (offsets - self.a_pose_offsets) - torch.einsum("vij,bvj->bvi", Minv, tA)
        vertex_transforms = rigid(torch.einsum("bvij,vjk->bvik", M, Minv),
                                  (M @ u[..., None])[..., 0] + t)
        return BodyOutput(vertices=vertices, joints=G[..., :3, 3],
                          vertex_transforms=vertex_transforms, joint_transforms=G)

    def posed_joints(self, params: BodyParams) -> Tensor:
        """``(B, J, 3)`` posed joint positions only (forward kinematics, no vertices)."""
        check_params(self, params)
        rot = self._check_rotations(params.rotations)
        _, joints = self.shaped(params.shape, params.expression)
        G = forward_kinematics(rot, joints, self._parents, self._cast(params.translation))
        return G[..., :3, 3]

    def template_params(self, batch_size: int = 1) -> BodyParams:
        """Identity rotations (the template's T-pose), zero coefficients, at the origin."""
        p = self.rest_params(batch_size)
        p.rotations = torch.eye(3, dtype=self.dtype, device=self.device).expand_as(
            p.rotations).clone()
        return p

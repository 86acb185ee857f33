"""SMPL-X from a user-supplied ``.npz`` model file, with our own linear blend skinning.

The SMPL-X model files are licensed (https://smpl-x.is.tue.mpg.de): gush3r never ships or
downloads them. The user registers, downloads SMPL-X (v1.1, npz) and puts ``SMPLX_NEUTRAL.npz``
in ``$GUSH3R_SMPLX_DIR`` or ``~/.cache/gush3r/body_models/smplx/`` (or passes its path).
The model arrays are kept as non-persistent buffers, so they never end up in a state dict or a
checkpoint that might be shared.

The model (Pavlakos et al. 2019), for B bodies, written from its equations:

- ``v_shaped = v_template + sum_k betas_k S_k + sum_k expression_k E_k``;
- rest joints ``c = J_regressor @ v_shaped`` (55 joints);
- pose feature ``p = [(R_j - I).ravel() for j = 1..54]`` (486 numbers; the root does not
  deform the surface), pose offsets ``b(theta) = P p``, ``v_posed = v_shaped + b(theta)``;
- forward kinematics :func:`~gush3r.body.skinning.forward_kinematics` (root about its own rest
  position, plus ``translation``), relative transforms ``A_j = G_j T(-c_j)``, per-vertex blend
  ``T_v = sum_j w_vj A_j``, and ``vertices = T_v [v_posed, 1]``.

Joints (SMPL-X order, :data:`SMPLX_JOINT_NAMES`): pelvis, 21 body joints, jaw, left eye,
right eye, 15 left-hand joints, 15 right-hand joints. Hand poses are full rotations per joint
("flat hand mean": no mean hand pose is added, no PCA), as Human3R uses them.

The canonical pose is an A-pose (:data:`A_POSE_DEGREES`): ``left_shoulder`` (joint 16)
rotated by -45 degrees and ``right_shoulder`` (joint 17) by +45 degrees about the body's
forward axis +Z, every other joint the identity. Starting from the template's T-pose (arms
along +-X, Y up, facing +Z) this lowers both arms by 45 degrees. The canonical vertices include
the A-pose's own pose offsets ``b(A)``, and :meth:`SMPLXBody.forward` returns per-vertex
transforms from those canonical vertices to the posed ones that are exact:
``T_v = T_v(theta) @ T(b_v(theta) - b_v(A)) @ T_v(A)^-1``.

Human3R layout (``AdrienBousquieEPFL/Human3R``, ``src/dust3r/utils/smpl_layer.py``,
``SMPL_Layer.forward``): 53 rotations = root, 21 body, 15 left hand, 15 right hand, jaw; eyes at
the identity; 10 betas, 10 expression coefficients; neutral model; flat hand mean; and its
translation is the camera-space position of the ``head`` joint (see :meth:`SMPLXBody.from_human3r`).
"""

from __future__ import annotations

import math
import os
from pathlib import Path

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

__all__ = [
    "A_POSE_DEGREES",
    "HUMAN3R_NUM_ROTATIONS",
    "SMPLX_JOINT_NAMES",
    "SMPLX_PARENTS",
    "SMPLXBody",
    "default_smplx_paths",
    "find_smplx_file",
    "human3r_to_smplx_rotations",
    "smplx_to_human3r_rotations",
    "write_synthetic_smplx",
]

_HAND = [f"{finger}{i}" for finger in ("index", "middle", "pinky", "ring", "thumb")
         for i in (1, 2, 3)]

#: The 55 SMPL-X joints, in the model's order.
SMPLX_JOINT_NAMES: list[str] = [
    "pelvis", "left_hip", "right_hip", "spine1", "left_knee", "right_knee", "spine2",
    "left_ankle", "right_ankle", "spine3", "left_foot", "right_foot", "neck", "left_collar",
    "right_collar", "head", "left_shoulder", "right_shoulder", "left_elbow", "right_elbow",
    "left_wrist", "right_wrist", "jaw", "left_eye", "right_eye",
    *(f"left_{n}" for n in _HAND), *(f"right_{n}" for n in _HAND),
]  # fmt: skip

#: The SMPL-X kinematic tree (parent of each joint, -1 for the pelvis). The model uses the
#: file's ``kintree_table``; this list is what real files hold (used by
#: :func:`write_synthetic_smplx`).
SMPLX_PARENTS: list[int] = [
    -1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19, 15, 15, 15,
    20, 25, 26, 20, 28, 29, 20, 31, 32, 20, 34, 35, 20, 37, 38,
    21, 40, 41, 21, 43, 44, 21, 46, 47, 21, 49, 50, 21, 52, 53,
]  # fmt: skip

NUM_JOINTS = 55
NUM_POSE_FEATURES = (NUM_JOINTS - 1) * 9  # 486

#: Canonical A-pose: joint name -> rotation about +Z (the body's forward axis), degrees.
A_POSE_DEGREES: dict[str, float] = {"left_shoulder": -45.0, "right_shoulder": 45.0}

#: Shape/expression split of ``shapedirs`` by its number of columns: SMPL-X v1.1 files have
#: 300 shape + 100 expression directions, v1.0 files 10 + 10.
SHAPEDIRS_SPLITS: dict[int, int] = {400: 300, 20: 10}

#: Human3R predicts 53 rotations: root, 21 body, 15 left hand, 15 right hand, jaw.
HUMAN3R_NUM_ROTATIONS = 53
HUMAN3R_NUM_BETAS = 10
HUMAN3R_NUM_EXPRESSION = 10
HEAD_JOINT = SMPLX_JOINT_NAMES.index("head")  # 15

# SMPL-X joint index of each of Human3R's 53 rotations.
_HUMAN3R_TO_SMPLX = [0, *range(1, 22), *range(25, 40), *range(40, 55), 22]
_EYES = [23, 24]

_LICENCE_HELP = (
    "The SMPL-X model is licensed, so gush3r does not ship or download it: register and "
    "download SMPL-X (v1.1, npz) from https://smpl-x.is.tue.mpg.de, and put SMPLX_NEUTRAL.npz "
    "in one of: {places}; or pass its path, SMPLXBody(path)."
)


# ---------------------------------------------------------------------- finding the file


def default_smplx_paths() -> list[Path]:
    """Where :class:`SMPLXBody` looks for ``SMPLX_NEUTRAL.npz`` when given no path, in order:
    ``$GUSH3R_SMPLX_DIR/SMPLX_NEUTRAL.npz`` (when the variable is set), then
    ``~/.cache/gush3r/body_models/smplx/SMPLX_NEUTRAL.npz``."""
    paths = []
    env = os.environ.get("GUSH3R_SMPLX_DIR")
    if env:
        paths.append(Path(env).expanduser() / "SMPLX_NEUTRAL.npz")
    paths.append(Path.home() / ".cache" / "gush3r" / "body_models" / "smplx" / "SMPLX_NEUTRAL.npz")
    return paths


def find_smplx_file(path: str | os.PathLike | None = None) -> Path:
    """The SMPL-X ``.npz`` to load: ``path`` (a file, or a folder holding
    ``SMPLX_NEUTRAL.npz``), else the first of :func:`default_smplx_paths` that exists.

    Raises:
        FileNotFoundError: with where it looked and how to get the licensed file.
    """
    if path is not None:
        p = Path(path).expanduser()
        if p.is_dir():
            p = p / "SMPLX_NEUTRAL.npz"
        if p.is_file():
            return p
        candidates = [p]
    else:
        candidates = default_smplx_paths()
        for p in candidates:
            if p.is_file():
                return p
    places = ", ".join(str(p) for p in candidates)
    default_places = ("$GUSH3R_SMPLX_DIR/SMPLX_NEUTRAL.npz, "
                      + str(default_smplx_paths()[-1]))
    raise FileNotFoundError(
        f"SMPL-X model file not found (looked for {places}). "
        + _LICENCE_HELP.format(places=default_places)
    )


# ---------------------------------------------------------------------- reading the file


def _read(data, path: Path, key: str) -> np.ndarray:
    if key not in data.files:
        raise ValueError(f"{path}: SMPL-X key {key!r} is missing (keys: {sorted(data.files)})")
    try:
        arr = data[key]
    except ValueError as exc:  # object (pickled) arrays, e.g. a scipy sparse matrix
        raise ValueError(
            f"{path}: SMPL-X key {key!r} is a pickled object, which gush3r does not load "
            f"(pickles can run code); save it as a dense array, e.g. "
            f"np.savez(..., {key}=np.asarray(value.toarray()))"
        ) from exc
    if arr.dtype == object:
        raise ValueError(f"{path}: SMPL-X key {key!r} is an object array; save it dense")
    return arr


def _check_shape(arr: np.ndarray, path: Path, key: str, shape: tuple, what: str) -> None:
    ok = arr.ndim == len(shape) and all(
        s is None or a == s for a, s in zip(arr.shape, shape, strict=False))
    if not ok:
        want = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"
        raise ValueError(f"{path}: SMPL-X key {key!r} must be {want} ({what}), "
                         f"got {tuple(arr.shape)}")


def _floats(arr: np.ndarray, path: Path, key: str) -> np.ndarray:
    if not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)):
        raise ValueError(f"{path}: SMPL-X key {key!r} must be numeric, got {arr.dtype}")
    out = np.asarray(arr, dtype=np.float64)
    if not np.isfinite(out).all():
        raise ValueError(f"{path}: SMPL-X key {key!r} has non-finite values")
    return out


def _load_arrays(path: Path, num_betas: int, num_expression: int) -> dict[str, np.ndarray]:
    """Reads and checks the arrays; returns float64/int64 numpy arrays in our layouts."""
    try:
        data = np.load(path, allow_pickle=False)
    except Exception as exc:  # not a zip / not numpy
        raise ValueError(f"{path}: not a readable .npz file ({exc})") from exc
    if not hasattr(data, "files"):
        raise ValueError(f"{path}: expected an .npz archive of SMPL-X arrays, got a single array")
    with data:
        v_template = _floats(_read(data, path, "v_template"), path, "v_template")
        _check_shape(v_template, path, "v_template", (None, 3), "V template vertices")
        V = v_template.shape[0]
        if V == 0:
            raise ValueError(f"{path}: SMPL-X key 'v_template' has no vertices")

        kintree = _read(data, path, "kintree_table")
        _check_shape(kintree, path, "kintree_table", (2, NUM_JOINTS), "parents in row 0")
        if not np.issubdtype(kintree.dtype, np.integer):
            raise ValueError(f"{path}: SMPL-X key 'kintree_table' must be integer, "
                             f"got {kintree.dtype}")
        raw = kintree[0].astype(np.int64)  # uint32 roots (4294967295) stay positive here
        parents = np.where((raw < 0) | (raw >= NUM_JOINTS), -1, raw)
        if parents[0] != -1 or (parents[1:] < 0).any() or (parents == np.arange(NUM_JOINTS)).any():
            raise ValueError(
                f"{path}: SMPL-X key 'kintree_table' must have the root (-1 or 4294967295) "
                f"first and valid parents for joints 1..54, got {raw.tolist()}"
            )
        try:
            topological_order(torch.from_numpy(parents))
        except ValueError as exc:
            raise ValueError(f"{path}: SMPL-X key 'kintree_table': {exc}") from exc

        shapedirs = _floats(_read(data, path, "shapedirs"), path, "shapedirs")
        _check_shape(shapedirs, path, "shapedirs", (V, 3, None),
                     "shape then expression directions")
        K = shapedirs.shape[2]
        if K not in SHAPEDIRS_SPLITS:
            raise ValueError(
                f"{path}: SMPL-X key 'shapedirs' has {K} directions; expected 400 "
                "(v1.1: 300 shape + 100 expression) or 20 (v1.0: 10 + 10)"
            )
        n_shape = SHAPEDIRS_SPLITS[K]
        n_expr = K - n_shape
        if not 0 <= num_betas <= n_shape:
            raise ValueError(f"{path}: num_betas={num_betas}, but the file has {n_shape} "
                             "shape directions")
        if not 0 <= num_expression <= n_expr:
            raise ValueError(f"{path}: num_expression={num_expression}, but the file has "
                             f"{n_expr} expression directions")
        dirs = np.concatenate([shapedirs[:, :, :num_betas],
                               shapedirs[:, :, n_shape:n_shape + num_expression]], axis=2)

        posedirs = _floats(_read(data, path, "posedirs"), path, "posedirs")
        if posedirs.shape == (V, 3, NUM_POSE_FEATURES):
            pose_basis = posedirs.reshape(V * 3, NUM_POSE_FEATURES).T
        elif posedirs.shape == (NUM_POSE_FEATURES, V * 3):
            pose_basis = posedirs
        else:
            raise ValueError(
                f"{path}: SMPL-X key 'posedirs' must be ({V}, 3, {NUM_POSE_FEATURES}) or "
                f"({NUM_POSE_FEATURES}, {V * 3}), got {tuple(posedirs.shape)}"
            )

        J_regressor = _floats(_read(data, path, "J_regressor"), path, "J_regressor")
        _check_shape(J_regressor, path, "J_regressor", (NUM_JOINTS, V), "dense joint regressor")

        weights = _floats(_read(data, path, "weights"), path, "weights")
        _check_shape(weights, path, "weights", (V, NUM_JOINTS), "skinning weights")
        row_sums = weights.sum(axis=1)
        if (weights < -1e-6).any() or np.abs(row_sums - 1).max() > 1e-3:
            worst = row_sums[np.abs(row_sums - 1).argmax()]
            raise ValueError(f"{path}: SMPL-X key 'weights' must have non-negative rows "
                             f"summing to 1 (worst row sum {worst})")

        faces = _read(data, path, "f")
        _check_shape(faces, path, "f", (None, 3), "triangles")
        if not np.issubdtype(faces.dtype, np.integer):
            raise ValueError(f"{path}: SMPL-X key 'f' must be integer, got {faces.dtype}")
        faces = faces.astype(np.int64)
        if faces.size and (faces.min() < 0 or faces.max() >= V):
            raise ValueError(f"{path}: SMPL-X key 'f' has vertex indices outside [0, {V})")

    return {
        "v_template": v_template,
        "shape_basis": dirs.reshape(V * 3, -1).T.copy(),  # (S+E, 3V)
        "pose_basis": np.ascontiguousarray(pose_basis),  # (486, 3V)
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


class SMPLXBody(torch.nn.Module):
    """SMPL-X (:class:`~gush3r.body.base.BodyModel`, name ``"smplx"``) from an ``.npz`` file.

    Args:
        path: the model file (or a folder holding ``SMPLX_NEUTRAL.npz``); ``None`` looks in
            :func:`default_smplx_paths`.
        num_betas: shape coefficients used (the first ``num_betas`` shape directions).
        num_expression: expression coefficients used (the first expression directions).
        dtype, device: of the model's buffers and outputs; inputs are cast to them.

    File layout: ``v_template (V, 3)``; ``shapedirs (V, 3, 400)`` (v1.1: shape ``[:300]``,
    expression ``[300:]``) or ``(V, 3, 20)`` (v1.0: ``[:10]``, ``[10:]``); ``posedirs
    (V, 3, 486)`` or ``(486, 3V)``; dense ``J_regressor (55, V)``; ``weights (V, 55)``;
    ``kintree_table (2, 55)`` (parents in row 0, root -1 or 4294967295); ``f (F, 3)``. Real
    files have ``V = 10475``, ``F = 20908``; any ``V`` is accepted when the shapes agree. Other
    keys (hand PCA, ...) are ignored.

    Raises:
        FileNotFoundError: no file (the message says how to get the licensed model).
        ValueError: a key missing or of the wrong shape or type (names the file and key).
    """

    name = "smplx"

    def __init__(self, path: str | os.PathLike | None = None, *, num_betas: int = 10,
                 num_expression: int = 10, dtype: torch.dtype = torch.float32,
                 device: torch.device | str | None = None) -> None:
        super().__init__()
        self.path = find_smplx_file(path)
        arrays = _load_arrays(self.path, num_betas, num_expression)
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
        joint_basis = (J_reg @ joint_basis).reshape(NUM_JOINTS, S, 3).transpose(1, 0, 2)

        # The A-pose: its rotations, its pose offsets and the inverse of its blended 3x3
        # parts (both independent of the shape: the A-pose rotations are fixed).
        a_rot = np.tile(np.eye(3), (NUM_JOINTS, 1, 1))
        for joint, deg in A_POSE_DEGREES.items():
            a_rot[SMPLX_JOINT_NAMES.index(joint)] = _rot_z(deg)
        a_feat = (a_rot[1:] - np.eye(3)).reshape(-1)
        a_offsets = (a_feat @ arrays["pose_basis"]).reshape(V, 3)
        world = [None] * NUM_JOINTS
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
        buf("pose_basis", arrays["pose_basis"])  # (486, 3V)
        buf("joint_template", joint_template)  # (J, 3)
        buf("joint_basis", joint_basis.reshape(S, NUM_JOINTS * 3))  # (S+E, 3J)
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
        return NUM_JOINTS

    @property
    def faces(self) -> Tensor:
        """``(F, 3)`` long triangle indices."""
        return self._faces

    @property
    def joint_names(self) -> list[str]:
        return list(SMPLX_JOINT_NAMES)

    @property
    def parents(self) -> Tensor:
        """``(55,)`` long parent of each joint (from the file's ``kintree_table``), -1 root."""
        return self._parents

    @property
    def skinning_weights(self) -> Tensor:
        """``(V, 55)`` linear-blend-skinning weights, rows summing to 1."""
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
            raise ValueError(f"smplx: shape must be (B, {self.num_betas}), got "
                             f"{tuple(shape.shape)}")
        B = shape.shape[0]
        shape = self._cast(shape)
        if expression is None or (expression.ndim == 2 and expression.shape == (B, 0)):
            expression = shape.new_zeros(B, self.num_expression)
        elif expression.shape != (B, self.num_expression):
            raise ValueError(f"smplx: expression must be (B={B}, {self.num_expression}) or "
                             f"(B, 0), got {tuple(expression.shape)}")
        return torch.cat([shape, self._cast(expression)], dim=1)

    def shaped(self, shape: Tensor, expression: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """Unposed (identity rotations) vertices ``(B, V, 3)`` and rest joints ``(B, 55, 3)``
        of ``shape (B, num_betas)`` and ``expression (B, num_expression)``, before any pose
        offsets."""
        coeffs = self._coefficients(shape, expression)
        B = coeffs.shape[0]
        v_shaped = self.v_template + (coeffs @ self.shape_basis).view(B, -1, 3)
        joints = self.joint_template + (coeffs @ self.joint_basis).view(B, NUM_JOINTS, 3)
        return v_shaped, joints

    def pose_offsets(self, rotations: Tensor) -> Tensor:
        """Pose blend shapes ``(B, V, 3)`` of ``rotations (B, 55, 3, 3)``: zero when every
        joint but the root is the identity."""
        B = rotations.shape[0]
        eye = torch.eye(3, dtype=rotations.dtype, device=rotations.device)
        feat = (rotations[:, 1:] - eye).reshape(B, NUM_POSE_FEATURES)
        return (feat @ self.pose_basis).view(B, -1, 3)

    def _check_rotations(self, rotations: Tensor) -> Tensor:
        if rotations.ndim != 4 or rotations.shape[1:] != (NUM_JOINTS, 3, 3):
            raise ValueError(f"smplx: rotations must be (B, {NUM_JOINTS}, 3, 3), got "
                             f"{tuple(rotations.shape)}")
        return self._cast(rotations)

    def _a_pose(self, B: int) -> Tensor:
        return self.a_pose_rotations.expand(B, NUM_JOINTS, 3, 3)

    # ------------------------------------------------------------------ protocol methods

    def canonical(self, shape: Tensor, expression: Tensor | None = None) -> CanonicalBody:
        """The A-pose body (:data:`A_POSE_DEGREES`, pose offsets included) of
        ``shape (B, num_betas)`` and ``expression (B, num_expression)`` (default zeros), at the
        origin: vertices ``(B, V, 3)``, joints ``(B, 55, 3)``, joint transforms
        ``(B, 55, 4, 4)``."""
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
        """Posed vertices ``(B, V, 3)``, joints ``(B, 55, 3)``, canonical-to-posed vertex
        transforms ``(B, V, 4, 4)`` and joint transforms ``(B, 55, 4, 4)``.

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
        """``(B, 55, 3)`` posed joint positions only (forward kinematics, no vertices)."""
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

    # ------------------------------------------------------------------ Human3R

    def _check_human3r(self) -> None:
        if (self.num_betas, self.num_expression) != (HUMAN3R_NUM_BETAS, HUMAN3R_NUM_EXPRESSION):
            raise ValueError(
                f"smplx: Human3R uses {HUMAN3R_NUM_BETAS} betas and {HUMAN3R_NUM_EXPRESSION} "
                f"expression coefficients; this model has num_betas={self.num_betas}, "
                f"num_expression={self.num_expression}"
            )

    def from_human3r(self, rotations: Tensor, betas: Tensor, expression: Tensor,
                     head_translation: Tensor) -> BodyParams:
        """BodyParams of Human3R's SMPL-X outputs.

        Human3R (``src/dust3r/utils/smpl_layer.py``, ``SMPL_Layer.forward`` with
        ``person_center='head'``, as built in ``demo.py:prepare_output``) poses the body with
        root orientation zero, then rotates it by the root rotation ``R`` about the pelvis and
        moves the ``head`` joint to ``smpl_transl``: ``v_cam = R (v - head) + smpl_transl``
        (``v``, ``head`` of the unrotated body). Our root rotates about the rest pelvis and
        ``translation`` is added to everything, so
        ``translation = head_translation - head_joint(rotations, betas, expression)``, the
        head joint computed without translation; our posed head joint is then
        ``head_translation``.

        Args:
            rotations: ``(B, 53, 3, 3)`` Human3R ``smpl_rotmat`` (root, 21 body, 15 left hand,
                15 right hand, jaw).
            betas: ``(B, 10)`` ``smpl_shape``.
            expression: ``(B, 10)`` ``smpl_expression``.
            head_translation: ``(B, 3)`` ``smpl_transl``, the head joint in camera space.

        Returns:
            :class:`BodyParams` of this model (eyes at the identity), in camera space.
        """
        self._check_human3r()
        rot = human3r_to_smplx_rotations(self._cast(rotations))
        B = rot.shape[0]
        for name, x, n in (("betas", betas, HUMAN3R_NUM_BETAS),
                           ("expression", expression, HUMAN3R_NUM_EXPRESSION),
                           ("head_translation", head_translation, 3)):
            if x.shape != (B, n):
                raise ValueError(f"from_human3r: {name} must be (B={B}, {n}), got "
                                 f"{tuple(x.shape)}")
        betas, expression = self._cast(betas), self._cast(expression)
        zero = rot.new_zeros(B, 3)
        params = BodyParams(rot, betas, expression, zero, self.name)
        head = self.posed_joints(params)[:, HEAD_JOINT]
        params.translation = self._cast(head_translation) - head
        return params

    def to_human3r(self, params: BodyParams) -> dict[str, Tensor]:
        """Human3R's layout of ``params``: ``{"rotations" (B, 53, 3, 3), "betas" (B, 10),
        "expression" (B, 10), "head_translation" (B, 3)}`` (Human3R's ``smpl_rotmat``,
        ``smpl_shape``, ``smpl_expression``, ``smpl_transl``), so that
        ``from_human3r(**to_human3r(p))`` gives ``p`` back. The eye rotations are dropped
        (Human3R keeps them at the identity)."""
        self._check_human3r()
        check_params(self, params)
        head = self.posed_joints(params)[:, HEAD_JOINT]
        expression = params.expression
        if expression.shape[1] == 0:
            expression = expression.new_zeros(params.batch_size, self.num_expression)
        return {
            "rotations": smplx_to_human3r_rotations(params.rotations),
            "betas": params.shape,
            "expression": expression,
            "head_translation": head,
        }


# ---------------------------------------------------------------------- layout helpers


def human3r_to_smplx_rotations(rotations: Tensor) -> Tensor:
    """Human3R's 53 rotations ``(B, 53, 3, 3)`` (root, 21 body, 15 left hand, 15 right hand,
    jaw) -> SMPL-X's 55 ``(B, 55, 3, 3)`` (root, 21 body, jaw, left eye, right eye, 15 left
    hand, 15 right hand), eyes at the identity."""
    if rotations.ndim != 4 or rotations.shape[1:] != (HUMAN3R_NUM_ROTATIONS, 3, 3):
        raise ValueError(f"human3r_to_smplx_rotations: rotations must be "
                         f"(B, {HUMAN3R_NUM_ROTATIONS}, 3, 3), got {tuple(rotations.shape)}")
    B = rotations.shape[0]
    out = torch.eye(3, dtype=rotations.dtype, device=rotations.device).repeat(B, NUM_JOINTS, 1, 1)
    index = torch.tensor(_HUMAN3R_TO_SMPLX, device=rotations.device)
    return out.index_copy(1, index, rotations)


def smplx_to_human3r_rotations(rotations: Tensor) -> Tensor:
    """SMPL-X's 55 rotations ``(B, 55, 3, 3)`` -> Human3R's 53 ``(B, 53, 3, 3)`` (the eye
    rotations are dropped)."""
    if rotations.ndim != 4 or rotations.shape[1:] != (NUM_JOINTS, 3, 3):
        raise ValueError(f"smplx_to_human3r_rotations: rotations must be "
                         f"(B, {NUM_JOINTS}, 3, 3), got {tuple(rotations.shape)}")
    return rotations[:, _HUMAN3R_TO_SMPLX]


# ---------------------------------------------------------------------- synthetic stand-in


def write_synthetic_smplx(path: str | os.PathLike, *, num_vertices: int = 10475,
                          num_faces: int | None = None, layout: str = "v1.0",
                          seed: int = 0, float_dtype=np.float32,
                          root_parent: int = 4294967295) -> Path:
    """Writes a random stand-in with the real SMPL-X key names and shapes, for tests and
    benchmarks where the licensed file is not available. It is not a body: a blob of
    vertices, joints regressed from 8 random vertices each, 1 to 3 skinning joints per vertex
    (some one-hot), small random shape/expression/pose directions, the real kinematic tree
    (:data:`SMPLX_PARENTS`).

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
    rng = np.random.default_rng(seed)
    V, J = num_vertices, NUM_JOINTS
    F = max(2 * V - 42, 1) if num_faces is None else num_faces
    K = {"v1.0": 20, "v1.1": 400}[layout]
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
    parents = np.array(SMPLX_PARENTS, dtype=np.int64)
    parents[0] = root_parent
    kintree = np.stack([parents, np.arange(J, dtype=np.int64)])
    arrays = {
        "v_template": v_template,
        "shapedirs": rng.normal(scale=0.01, size=(V, 3, K)),
        "posedirs": rng.normal(scale=0.005, size=(V, 3, NUM_POSE_FEATURES)),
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

"""SMPL-X from a user-supplied ``.npz`` model file, with our own linear blend skinning.

The SMPL-X model files are licensed (https://smpl-x.is.tue.mpg.de): gush3r never ships or
downloads them. The user registers, downloads SMPL-X (v1.1, npz) and puts ``SMPLX_NEUTRAL.npz``
in ``$GUSH3R_SMPLX_DIR`` or ``~/.cache/gush3r/body_models/smplx/`` (or passes its path).
The model arrays are kept as non-persistent buffers, so they never end up in a state dict or a
checkpoint that might be shared.

The model (Pavlakos et al. 2019) is the SMPL family's linear blend skinning,
:class:`~gush3r.body.smpl_family.SMPLFamilyBody` (its docstring has the equations), with 55
joints, 486 pose features and expression directions.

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

import os
from pathlib import Path

import torch
from torch import Tensor

from gush3r.body.base import BodyParams, check_params
from gush3r.body.smpl_family import SMPLFamilyBody
from gush3r.body.smpl_files import ModelKind, default_model_paths, find_model_file

__all__ = [
    "A_POSE_DEGREES",
    "HUMAN3R_NUM_ROTATIONS",
    "SMPLX",
    "SMPLX_JOINT_NAMES",
    "SMPLX_PARENTS",
    "SMPLXBody",
    "default_smplx_paths",
    "find_smplx_file",
    "human3r_to_smplx_rotations",
    "smplx_to_human3r_rotations",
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
#: file's ``kintree_table``; this list is what real files hold (and what the stand-in files of
#: ``benchmarks/synthetic_smpl.py`` hold).
SMPLX_PARENTS: list[int] = [
    -1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19, 15, 15, 15,
    20, 25, 26, 20, 28, 29, 20, 31, 32, 20, 34, 35, 20, 37, 38,
    21, 40, 41, 21, 43, 44, 21, 46, 47, 21, 49, 50, 21, 52, 53,
]  # fmt: skip

NUM_JOINTS = 55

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

#: SMPL-X as a member of the SMPL family.
SMPLX = ModelKind(
    name="smplx", label="SMPL-X", joint_names=tuple(SMPLX_JOINT_NAMES),
    parents=tuple(SMPLX_PARENTS), shape_splits=SHAPEDIRS_SPLITS, a_pose_degrees=A_POSE_DEGREES,
    stem="SMPLX_NEUTRAL", extensions=(".npz",), env_var="GUSH3R_SMPLX_DIR", cache_dir="smplx",
    licence_help=_LICENCE_HELP,
)


# ---------------------------------------------------------------------- finding the file


def default_smplx_paths() -> list[Path]:
    """Where :class:`SMPLXBody` looks for ``SMPLX_NEUTRAL.npz`` when given no path, in order:
    ``$GUSH3R_SMPLX_DIR/SMPLX_NEUTRAL.npz`` (when the variable is set), then
    ``~/.cache/gush3r/body_models/smplx/SMPLX_NEUTRAL.npz``."""
    return default_model_paths(SMPLX)


def find_smplx_file(path: str | os.PathLike | None = None) -> Path:
    """The SMPL-X ``.npz`` to load: ``path`` (a file, or a folder holding
    ``SMPLX_NEUTRAL.npz``), else the first of :func:`default_smplx_paths` that exists.

    Raises:
        FileNotFoundError: with where it looked and how to get the licensed file.
    """
    return find_model_file(SMPLX, path)


# ---------------------------------------------------------------------- the model


class SMPLXBody(SMPLFamilyBody):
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

    kind = SMPLX
    name = "smplx"

    def __init__(self, path: str | os.PathLike | None = None, *, num_betas: int = 10,
                 num_expression: int = 10, dtype: torch.dtype = torch.float32,
                 device: torch.device | str | None = None) -> None:
        super().__init__(path, num_betas=num_betas, num_expression=num_expression,
                         dtype=dtype, device=device)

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

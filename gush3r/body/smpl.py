"""SMPL from a user-supplied model file (``.npz`` or the official ``.pkl``), with our own
linear blend skinning.

SMPL (Loper et al. 2015) is the body model of EMDB and NeuMan: 24 joints, 6890 vertices,
13776 triangles, 10 shape coefficients (300 in the v1.1.0 files), no expression. It is the
SMPL family's linear blend skinning, :class:`~gush3r.body.smpl_family.SMPLFamilyBody` (its
docstring has the equations), with 207 pose features; ``translation`` moves the root, which
rotates about its own rest position, as in the ``smplx`` package (``vchoutas/smplx``,
``smplx/lbs.py``).

The model files are licensed, so gush3r never ships or downloads them: register at
https://smpl.is.tue.mpg.de (female and male models) and https://smplify.is.tue.mpg.de (the
gender-neutral ``basicModel_neutral_lbs_10_207_0_v1.0.0.pkl``, renamed ``SMPL_NEUTRAL.pkl``
as ``smplx`` and ``apple/ml-neuman`` expect), and put ``SMPL_{NEUTRAL,MALE,FEMALE}.{npz,pkl}``
in ``$GUSH3R_SMPL_DIR`` or ``~/.cache/gush3r/body_models/smpl/`` (or pass the path).

File layout (``smplx/body_models.py``, ``SMPL.__init__``, reads the same keys):
``v_template (6890, 3)``, ``shapedirs (6890, 3, 10)`` (v1.0.0) or ``(6890, 3, 300)``
(v1.1.0), ``posedirs (6890, 3, 207)``, ``J_regressor (24, 6890)`` (a scipy sparse matrix in
the ``.pkl``), ``weights (6890, 24)``, ``kintree_table (2, 24)``, ``f (13776, 3)``. The
``.pkl`` files are Python 2 pickles that may hold chumpy arrays; they are read by
:func:`gush3r.io.safe_pickle.load_pickle`, which needs neither scipy nor chumpy and runs no
pickled code.

Joints (:data:`SMPL_JOINT_NAMES`, ``smplx/joint_names.py``): SMPL-X's first 22 (pelvis, 21
body joints) then ``left_hand``, ``right_hand``. The canonical pose is the same A-pose as
SMPL-X's: ``left_shoulder`` (16) -45 degrees, ``right_shoulder`` (17) +45 degrees about +Z.
"""

from __future__ import annotations

import os
from pathlib import Path

import torch

from gush3r.body.smpl_family import SMPLFamilyBody
from gush3r.body.smpl_files import ModelKind, default_model_paths, find_model_file
from gush3r.body.smplx import A_POSE_DEGREES, SMPLX_JOINT_NAMES, SMPLX_PARENTS

__all__ = [
    "SMPL",
    "SMPL_GENDERS",
    "SMPL_JOINT_NAMES",
    "SMPL_PARENTS",
    "SMPLBody",
    "default_smpl_paths",
    "find_smpl_file",
]

#: The 24 SMPL joints, in the model's order.
SMPL_JOINT_NAMES: list[str] = [*SMPLX_JOINT_NAMES[:22], "left_hand", "right_hand"]

#: The SMPL kinematic tree (-1 for the pelvis): SMPL-X's for the first 22 joints, the hands
#: hang from the wrists (20, 21).
SMPL_PARENTS: list[int] = [*SMPLX_PARENTS[:22], 20, 21]

#: The genders of the official files (``SMPL_{GENDER}.pkl``).
SMPL_GENDERS = ("neutral", "male", "female")

_LICENCE_HELP = (
    "The SMPL model is licensed, so gush3r does not ship or download it: register at "
    "https://smpl.is.tue.mpg.de (male, female) or https://smplify.is.tue.mpg.de (neutral: "
    "basicModel_neutral_lbs_10_207_0_v1.0.0.pkl, renamed SMPL_NEUTRAL.pkl), and put the file "
    "in one of: {places}; or pass its path, SMPLBody(path)."
)

#: SMPL as a member of the SMPL family (any number of shape directions, no expression).
SMPL = ModelKind(
    name="smpl", label="SMPL", joint_names=tuple(SMPL_JOINT_NAMES), parents=tuple(SMPL_PARENTS),
    shape_splits=None, a_pose_degrees=A_POSE_DEGREES, stem="SMPL_NEUTRAL",
    extensions=(".npz", ".pkl"), env_var="GUSH3R_SMPL_DIR", cache_dir="smpl",
    licence_help=_LICENCE_HELP,
)


def _stem(gender: str) -> str:
    if gender not in SMPL_GENDERS:
        raise ValueError(f"SMPL gender must be one of {SMPL_GENDERS}, got {gender!r}")
    return f"SMPL_{gender.upper()}"


def default_smpl_paths(gender: str = "neutral") -> list[Path]:
    """Where :class:`SMPLBody` looks for ``SMPL_{GENDER}.npz`` then ``.pkl`` when given no
    path: ``$GUSH3R_SMPL_DIR`` (when set), then ``~/.cache/gush3r/body_models/smpl/``."""
    return default_model_paths(SMPL, _stem(gender))


def find_smpl_file(path: str | os.PathLike | None = None, gender: str = "neutral") -> Path:
    """The SMPL file to load: ``path`` (a file, or a folder holding ``SMPL_{GENDER}.npz`` or
    ``.pkl``), else the first of :func:`default_smpl_paths` that exists.

    Raises:
        FileNotFoundError: with where it looked and how to get the licensed file.
    """
    return find_model_file(SMPL, path, _stem(gender))


class SMPLBody(SMPLFamilyBody):
    """SMPL (:class:`~gush3r.body.base.BodyModel`, name ``"smpl"``) from a model file.

    Args:
        path: the model file (``.npz``, or the official ``.pkl``), or a folder holding
            ``SMPL_{GENDER}.npz`` / ``.pkl``; ``None`` looks in :func:`default_smpl_paths`.
        gender: which file a folder (or the default places) is searched for: ``"neutral"``,
            ``"male"`` or ``"female"`` (EMDB's fits name their gender; NeuMan's are neutral).
        num_betas: shape coefficients used (the first ``num_betas`` of the file's 10 or 300).
        dtype, device: of the model's buffers and outputs; inputs are cast to them.

    :class:`~gush3r.body.base.BodyParams` of SMPL: ``rotations (B, 24, 3, 3)`` (root first),
    ``shape (B, num_betas)``, ``expression (B, 0)``, ``translation (B, 3)``, model
    ``"smpl"``. A file with any number of vertices is accepted when the shapes agree.

    Raises:
        FileNotFoundError: no file (the message says how to get the licensed model).
        ValueError: a key missing or of the wrong shape or type, or a pickle holding
            something other than arrays (names the file and key).
    """

    kind = SMPL
    name = "smpl"

    def __init__(self, path: str | os.PathLike | None = None, *, gender: str = "neutral",
                 num_betas: int = 10, dtype: torch.dtype = torch.float32,
                 device: torch.device | str | None = None) -> None:
        super().__init__(path, num_betas=num_betas, num_expression=0, dtype=dtype,
                         device=device, stem=_stem(gender))
        self.gender = gender

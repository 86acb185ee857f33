"""EMDB (Kaufmann et al., ICCV 2023) sequences, read in place.

Release read: the per-participant folders of the EMDB download, laid out as ``eth-ait/emdb``,
``dataset.md`` describes::

    EMDB_ROOT/
      P0/ ... P9/
        <sequence>/                     e.g. 09_outdoor_walk
          images/00000.jpg ...          the frames, "{%5d}.jpg" from 0
          P0_<sequence>_data.pkl        annotations (below)
          P0_<sequence>_video.mp4       side-by-side overlay video (not read)

``{subject}_{sequence}_data.pkl`` (``dataset.md``; read as ``evaluation_engine.py`` and
``visualize.py`` read it, with :func:`gush3r.io.safe_pickle.load_pickle`, which runs no
pickled code): ``gender`` (``"female"``, ``"male"`` or ``"neutral"``), ``name``, ``emdb1``,
``emdb2`` (bool), ``n_frames``, ``good_frames_mask (n_frames,)``, ``camera`` with
``intrinsics (3, 3)``, ``extrinsics (n_frames, 4, 4)``, ``width``, ``height``, and ``smpl``
with ``poses_root (n_frames, 3)``, ``poses_body (n_frames, 69)``, ``trans (n_frames, 3)``,
``betas (10,)``; also ``kp2d`` and ``bboxes`` (not read).

Conventions:

- ``camera.extrinsics`` are **world-to-camera** (``evaluation_engine.py`` names them
  ``world2cam``; ``visualize.py`` hands them to aitviewer's ``OpenCVCamera``), OpenCV axes,
  metres: ``c2w = inverse(extrinsics)``. The world is EMDB's (electromagnetic-tracking) frame.
- ``K`` is ``camera.intrinsics`` as stored. EMDB does not document its pixel-centre
  convention; if it is OpenCV's (integer centres), our ``cx``, ``cy`` (centres at ``+0.5``)
  are half a pixel off.
- SMPL (24 joints, 10 betas, of the sequence's ``gender``: ``meta.extra["smpl_gender"]``;
  load the matching ``SMPLBody(path, gender=...)``): ``rotations`` are the axis-angle
  ``[poses_root, poses_body]`` (``evaluation_engine.py``, ``load_emdb_gt``), ``translation``
  ``trans``, ``shape`` ``betas``, all in the world frame (``model_to_world`` = identity): the
  root rotates about its rest position, then ``trans`` is added, as in the ``smplx`` package's
  SMPL, which aitviewer's ``SMPLSequence`` (``visualize.py``) runs.
- ``good_frames_mask`` ("frames where the person is out of view or occluded entirely are
  invalid", ``dataset.md``) is each frame's ``visible`` flag; parameters are present in every
  frame.
- Frame rate 30 fps (``evaluation_metrics.py``, ``compute_jitter(fps=30)``; ``visualize.py``
  plays at 30).
- Split: ``"test"`` for the sequences of EMDB 1 (``emdb1``: the set the paper and
  ``README.md`` evaluate RGB methods on, "the EMDB test set"), else ``None``; ``emdb1`` and
  ``emdb2`` are in ``meta.extra``.

Not in the release: **depth** (all 0, ``depth_valid`` all False, :attr:`has_depth` False) and
**person masks** (all 0, :attr:`has_masks` False). If a ``masks/`` folder with
``{%5d}.png`` files is placed next to ``images/`` (e.g. masks you computed; non-zero = the
person), it is read.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from gush3r.data.external import (
    ExternalSequence,
    axis_angle_to_rotmat,
    dataset_meta,
    empty_body_arrays,
    read_image,
)
from gush3r.io.safe_pickle import load_pickle

__all__ = ["EMDB_FPS", "EmdbSequence", "find_emdb_pickle", "is_emdb_sequence"]

EMDB_FPS = 30.0
_GENDERS = ("female", "male", "neutral")


def find_emdb_pickle(path: str | os.PathLike[str]) -> Path:
    """The annotation pickle of the sequence folder ``path``: ``{subject}_{sequence}_data.pkl``
    (subject = the parent folder's name), else the one ``*_data.pkl`` there.

    Raises:
        FileNotFoundError: none (or the folder does not exist).
        ValueError: several ``*_data.pkl`` and none with the expected name.
    """
    p = Path(path)
    if not p.is_dir():
        raise FileNotFoundError(f"EMDB sequence folder {p} does not exist")
    expected = p / f"{p.parent.name}_{p.name}_data.pkl"
    if expected.is_file():
        return expected
    found = sorted(p.glob("*_data.pkl"))
    if not found:
        raise FileNotFoundError(f"{expected} does not exist (EMDB's annotations of {p})")
    if len(found) > 1:
        raise ValueError(f"{p}: several *_data.pkl and no {expected.name}: "
                         f"{[f.name for f in found]}")
    return found[0]


def is_emdb_sequence(path: str | os.PathLike[str]) -> bool:
    """Whether ``path`` holds an ``images/`` folder and a ``*_data.pkl``."""
    p = Path(path)
    return (p / "images").is_dir() and any(p.glob("*_data.pkl"))


def _array(where: Path, data: dict[str, Any], key: str, shape: tuple[int | None, ...],
           prefix: str = "") -> np.ndarray:
    name = f"{prefix}{key}"
    if key not in data:
        raise ValueError(f"{where}: missing key {name!r} (has {sorted(map(str, data))})")
    try:
        a = np.asarray(data[key], dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{where}: {name!r} is not numeric") from None
    if a.ndim != len(shape) or any(
            s is not None and s != t for s, t in zip(shape, a.shape, strict=True)):
        want = "(" + ", ".join("?" if s is None else str(s) for s in shape) + ")"
        raise ValueError(f"{where}: {name!r} must have shape {want}, got {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"{where}: {name!r} has non-finite values")
    return a


def _section(where: Path, data: dict[str, Any], key: str) -> dict[str, Any]:
    value = data.get(key)
    if not isinstance(value, dict):
        raise ValueError(f"{where}: missing or malformed {key!r} (expected a dict)")
    return value


class EmdbSequence(ExternalSequence):
    """An EMDB sequence (see the module docstring for the layout and conventions).

    Args:
        path: the sequence folder (``EMDB_ROOT/P0/09_outdoor_walk``).

    Attributes:
        good_frames: ``(F,)`` bool, EMDB's ``good_frames_mask``.
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        root = Path(path)
        pkl = find_emdb_pickle(root)
        data = load_pickle(pkl)
        if not isinstance(data, dict):
            raise ValueError(f"{pkl}: expected a dict, got {type(data).__name__}")
        try:
            F = int(data["n_frames"])
        except KeyError:
            raise ValueError(f"{pkl}: missing key 'n_frames'") from None
        except (TypeError, ValueError):
            raise ValueError(f"{pkl}: 'n_frames' must be an int") from None
        cam = _section(pkl, data, "camera")
        smpl = _section(pkl, data, "smpl")
        intr = _array(pkl, cam, "intrinsics", (3, 3), "camera.")
        extr = _array(pkl, cam, "extrinsics", (F, 4, 4), "camera.")
        try:
            width, height = int(cam["width"]), int(cam["height"])
        except (KeyError, TypeError, ValueError):
            raise ValueError(f"{pkl}: 'camera.width' and 'camera.height' must be ints") from None
        good = np.asarray(data.get("good_frames_mask", np.ones(F, bool)))
        if good.shape != (F,):
            raise ValueError(f"{pkl}: 'good_frames_mask' must have shape ({F},), got "
                             f"{good.shape}")
        gender = str(data.get("gender", "neutral"))
        if gender not in _GENDERS:
            raise ValueError(f"{pkl}: 'gender' must be one of {_GENDERS}, got {gender!r}")
        root_pose = _array(pkl, smpl, "poses_root", (F, 3), "smpl.")
        body_pose = _array(pkl, smpl, "poses_body", (F, 69), "smpl.")
        trans = _array(pkl, smpl, "trans", (F, 3), "smpl.")
        betas = _array(pkl, smpl, "betas", (None,), "smpl.")

        bodies = empty_body_arrays(1, F, (24, betas.size, 0))
        aa = np.concatenate([root_pose, body_pose], axis=1).reshape(F, 24, 3)
        bodies["rotations"][0] = axis_angle_to_rotmat(aa)
        bodies["shape"][0] = betas
        bodies["translation"][0] = trans
        bodies["present"][:] = True
        bodies["visible"][0] = good.astype(bool)
        self.good_frames = good.astype(bool)

        emdb1, emdb2 = bool(data.get("emdb1", False)), bool(data.get("emdb2", False))
        meta = dataset_meta(
            num_frames=F, width=width, height=height, fps=EMDB_FPS, body_model="smpl",
            person_ids=[0], source="EMDB (eth-ait/emdb)", split="test" if emdb1 else None,
            extra={"dataset": "emdb", "name": str(data.get("name", root.name)),
                   "subject": root.parent.name, "sequence": root.name, "emdb1": emdb1,
                   "emdb2": emdb2, "smpl_gender": gender},
        )
        self._images = root / "images"
        if not self._images.is_dir():
            raise FileNotFoundError(f"{self._images} does not exist (EMDB's frames)")
        self._masks = root / "masks"
        self.has_masks = self._masks.is_dir()
        c2w = np.linalg.inv(extr)
        super().__init__(root, meta, np.broadcast_to(intr, (F, 3, 3)), c2w, bodies, pkl)

    def rgb_path(self, i: int) -> Path:
        return self._images / f"{i:05d}.jpg"

    def instance_ids(self, i: int) -> np.ndarray | None:
        if not self.has_masks:
            return None
        return (read_image(self._masks / f"{i:05d}.png", self.size, "L") > 0).astype(np.uint8)

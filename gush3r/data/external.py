"""The shared base of the readers of public datasets' native layouts (NeuMan, EMDB, BEDLAM).

Each reader is an :class:`ExternalSequence`: a :class:`~gush3r.data.sequence.Sequence` whose
metadata, cameras and body parameters are parsed from the dataset's own files at construction
and whose images, depth and masks are read per frame, lazily (a 1000-frame sequence opens in
the time it takes to parse its annotation files). Everything comes out in our conventions
(``docs/data-format.md``): RGB float32 in ``[0, 1]``, z-depth in metres with 0 = invalid,
instance masks with 0 = background and ``k`` = person ``k - 1``, ``K`` in pixels with pixel
centres at ``+0.5``, OpenCV camera-to-world poses in metres, and body parameters in the
``bodies.npz`` layout (so :meth:`frame_bodies`, :meth:`body_track`, :meth:`body_params`,
:meth:`cameras` and the datasets of :mod:`gush3r.data.datasets` work unchanged).

Datasets without depth or masks give all-zero depth with an all-False ``depth_valid`` and an
all-zero instance mask; :attr:`ExternalSequence.has_depth` and
:attr:`ExternalSequence.has_masks` say which. A subclass provides the file of frame ``i``'s
colour image and, where the dataset has them, its depth in metres and its instance ids.

Errors name the file: a missing file raises :class:`FileNotFoundError`, a malformed one (a key
missing, a wrong shape, an image of the wrong size) :class:`ValueError`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from gush3r.body.base import BodyParams
from gush3r.camera import Camera
from gush3r.data.sequence import BodyTrack, Frame, FrameBody, Sequence, SequenceMeta
from gush3r.io.depth_png import depth_to_units
from gush3r.rotation import quat_to_rotmat

__all__ = [
    "ExternalSequence",
    "PerFrameShapeMixin",
    "axis_angle_to_rotmat",
    "dataset_meta",
    "empty_body_arrays",
    "read_image",
    "require_file",
]

BODY_MODELS = ("smpl", "smplx")


def require_file(path: Path, what: str) -> Path:
    """``path`` if it is a file, else :class:`FileNotFoundError` saying what it should hold."""
    if not path.is_file():
        raise FileNotFoundError(f"{path} does not exist ({what})")
    return path


def read_image(path: Path, size: tuple[int, int], mode: str) -> np.ndarray:
    """An image file as uint8: ``mode="RGB"`` gives ``(H, W, 3)``, ``"L"`` gives ``(H, W)``
    (the first channel of a colour image). ``size = (W, H)`` it must have.

    Raises:
        FileNotFoundError: no file.
        ValueError: unreadable, or not ``W x H`` (naming the file).
    """
    from PIL import Image, UnidentifiedImageError

    if not path.is_file():
        raise FileNotFoundError(f"{path} does not exist")
    try:
        with Image.open(path) as im:
            if mode == "RGB":
                arr = np.asarray(im.convert("RGB"))
            elif im.mode in ("L", "P", "1"):
                arr = np.asarray(im.convert("L"))
            elif im.mode in ("I;16", "I;16L", "I;16B", "I"):
                raise ValueError(f"{path}: a 16-bit image ({im.mode}) where an 8-bit mask was "
                                 "expected")
            else:
                arr = np.asarray(im.convert("RGB"))[..., 0]
    except (UnidentifiedImageError, OSError, SyntaxError) as exc:
        raise ValueError(f"{path}: cannot read image ({exc})") from None
    if (arr.shape[1], arr.shape[0]) != tuple(size):
        raise ValueError(f"{path}: image is {arr.shape[1]}x{arr.shape[0]}, expected "
                         f"{size[0]}x{size[1]}")
    return np.ascontiguousarray(arr)


def axis_angle_to_rotmat(axis_angle: np.ndarray) -> np.ndarray:
    """``(..., 3)`` axis-angle vectors (angle = norm, radians) -> ``(..., 3, 3)`` float64
    rotation matrices (via the unit quaternion ``(cos a/2, sin(a/2) axis)``)."""
    aa = torch.as_tensor(np.asarray(axis_angle, dtype=np.float64))
    angle = aa.norm(dim=-1, keepdim=True)
    half = angle / 2
    # sin(a/2)/a, with its limit 1/2 at a = 0
    scale = torch.where(angle > 1e-8, torch.sin(half) / angle.clamp_min(1e-12),
                        0.5 - angle**2 / 48)
    q = torch.cat([torch.cos(half), aa * scale], dim=-1)
    return quat_to_rotmat(q).numpy()


def dataset_meta(*, num_frames: int, width: int, height: int, fps: float,
                 body_model: str | None, person_ids: list[int], source: str,
                 split: str | None, extra: dict[str, Any]) -> SequenceMeta:
    """The :class:`SequenceMeta` of a dataset sequence (``body_model`` one of
    :data:`BODY_MODELS` or None)."""
    if body_model is not None and body_model not in BODY_MODELS:
        raise ValueError(f"body_model must be one of {BODY_MODELS} or None, got {body_model!r}")
    return SequenceMeta(num_frames=num_frames, width=width, height=height, fps=fps,
                        body_model=body_model, person_ids=list(person_ids), source=source,
                        split=split, extra=extra)


def empty_body_arrays(num_people: int, num_frames: int, dims: tuple[int, int, int]
                      ) -> dict[str, np.ndarray]:
    """The ``bodies.npz`` arrays for ``P`` people, ``F`` frames and ``dims = (J, S, E)``, all
    filler (identity rotations and transforms, zeros, nothing present or visible), for a
    reader to fill: ``rotations (P, F, J, 3, 3)`` f32, ``shape (P, S)`` f32, ``expression
    (P, F, E)`` f32, ``translation (P, F, 3)`` f32, ``model_to_world (P, F, 4, 4)`` f64,
    ``visible``, ``present (P, F)`` bool."""
    P, F = num_people, num_frames
    J, S, E = dims
    return {
        "rotations": np.broadcast_to(np.eye(3, dtype=np.float32), (P, F, J, 3, 3)).copy(),
        "shape": np.zeros((P, S), np.float32),
        "expression": np.zeros((P, F, E), np.float32),
        "translation": np.zeros((P, F, 3), np.float32),
        "model_to_world": np.broadcast_to(np.eye(4), (P, F, 4, 4)).copy(),
        "visible": np.zeros((P, F), bool),
        "present": np.zeros((P, F), bool),
    }


class ExternalSequence(Sequence):
    """A dataset sequence read in place, with the :class:`~gush3r.data.sequence.Sequence`
    interface (its metadata, cameras and body methods are inherited; frames are read per call).

    Args:
        path: the sequence's folder (``.path``).
        meta: its metadata (:func:`dataset_meta`).
        K: ``(F, 3, 3)`` intrinsics in pixels, pixel centres at ``+0.5``.
        c2w: ``(F, 4, 4)`` OpenCV camera-to-world poses in metres.
        bodies: the ``bodies.npz`` arrays (:func:`empty_body_arrays`), or ``None``.
        where: the file the cameras came from, for error messages.

    Subclasses implement :meth:`rgb_path` and, when the dataset has them,
    :meth:`depth_metres` and :meth:`instance_ids` (and set :attr:`has_depth`,
    :attr:`has_masks`).
    """

    has_depth: bool = False
    """Whether the dataset gives depth (else depth is all 0 and ``depth_valid`` all False)."""
    has_masks: bool = False
    """Whether the dataset gives person masks (else the instance mask is all 0)."""

    def __init__(self, path: Path, meta: SequenceMeta, K: np.ndarray, c2w: np.ndarray,
                 bodies: dict[str, np.ndarray] | None, where: Path) -> None:
        # Sequence.__init__ parses meta.json; a dataset sequence has its own files instead.
        self.path = Path(path)
        self.meta = meta
        F = meta.num_frames
        self._K = np.ascontiguousarray(K, dtype=np.float64).reshape(F, 3, 3)
        self._c2w = np.ascontiguousarray(c2w, dtype=np.float64).reshape(F, 4, 4)
        if F:
            try:
                Camera(torch.from_numpy(self._K), torch.from_numpy(self._c2w), meta.width,
                       meta.height)
            except ValueError as exc:
                raise ValueError(f"{where}: invalid camera ({exc})") from None
        if bodies is not None:
            P = meta.num_people
            b = bodies
            ok = (b["rotations"].shape[:2] == (P, F) and b["shape"].shape[0] == P
                  and b["model_to_world"].shape == (P, F, 4, 4)
                  and b["present"].shape == b["visible"].shape == (P, F))
            if not ok:
                raise ValueError(f"{where}: body arrays do not match {P} people, {F} frames")
            bodies = {**b, "person_ids": np.asarray(meta.person_ids, np.int64).reshape(P)}
        self._bodies = bodies
        self._slot = {pid: k for k, pid in enumerate(meta.person_ids)}

    def __repr__(self) -> str:
        m = self.meta
        return (f"{type(self).__name__}({str(self.path)!r}, {m.num_frames} frames, "
                f"{m.width}x{m.height}, {m.num_people} people)")

    # ------------------------------------------------------------------ for subclasses

    def rgb_path(self, i: int) -> Path:
        """The colour image file of frame ``i`` (already range-checked)."""
        raise NotImplementedError

    def depth_metres(self, i: int) -> np.ndarray | None:
        """``(H, W)`` z-depth of frame ``i`` in metres (non-positive or non-finite = invalid),
        or ``None`` for no depth."""
        return None

    def instance_ids(self, i: int) -> np.ndarray | None:
        """``(H, W)`` integer instance ids of frame ``i`` (0 background, ``k`` person
        ``k - 1``), or ``None`` for no mask."""
        return None

    # ------------------------------------------------------------------ frames

    @property
    def size(self) -> tuple[int, int]:
        """``(W, H)``."""
        return self.meta.width, self.meta.height

    def read_rgb(self, i: int) -> np.ndarray:
        """``(H, W, 3)`` uint8."""
        return read_image(self.rgb_path(self._check_index(i)), self.size, "RGB")

    def read_depth(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """``(H, W)`` float32 z-depth in metres (0 where invalid) and ``(H, W)`` bool
        validity; all zeros / False where the dataset has no depth."""
        i = self._check_index(i)
        shape = (self.meta.height, self.meta.width)
        d = self.depth_metres(i)
        if d is None:
            return np.zeros(shape, np.float32), np.zeros(shape, bool)
        d = np.asarray(d, dtype=np.float32)
        if d.shape != shape:
            raise ValueError(f"{self.path}: frame {i}'s depth is {d.shape[1]}x{d.shape[0]}, "
                             f"expected {shape[1]}x{shape[0]}")
        with np.errstate(invalid="ignore"):
            valid = np.isfinite(d) & (d > 0)
        return np.where(valid, d, np.float32(0)), valid

    def read_depth_units(self, i: int) -> np.ndarray:
        """``(H, W)`` uint16 depth in units of ``meta.depth_unit_m`` (1 mm), 0 = invalid, as
        the Sequence format would store it (depths over 65.535 m become invalid)."""
        depth, _ = self.read_depth(i)
        return depth_to_units(depth, self.meta.depth_unit_m)

    def read_mask(self, i: int) -> np.ndarray:
        """``(H, W)`` uint8 instance ids (all 0 where the dataset has no masks)."""
        i = self._check_index(i)
        ids = self.instance_ids(i)
        if ids is None:
            return np.zeros((self.meta.height, self.meta.width), np.uint8)
        return np.asarray(ids).astype(np.uint8)

    def frame(self, i: int) -> Frame:
        """Frame ``i`` (0-based), read now; see :class:`~gush3r.data.sequence.Frame`."""
        i = self._check_index(i)
        depth, valid = self.read_depth(i)
        rgb = self.read_rgb(i).astype(np.float32) / np.float32(255.0)
        return Frame(index=i, rgb=torch.from_numpy(rgb), depth=torch.from_numpy(depth),
                     depth_valid=torch.from_numpy(valid),
                     instance_mask=torch.from_numpy(self.read_mask(i).astype(np.int64)),
                     K=torch.from_numpy(self._K[i].copy()),
                     c2w=torch.from_numpy(self._c2w[i].copy()), bodies=self.frame_bodies(i))


class PerFrameShapeMixin:
    """For datasets whose fits carry a shape per frame (NeuMan): :meth:`frame_bodies` and
    :meth:`body_track` give those, while ``body_arrays()["shape"]`` holds the per-person mean
    (the ``bodies.npz`` layout has one shape per person). Set ``_frame_shape (P, F, S)``."""

    _frame_shape: np.ndarray

    def frame_bodies(self, i: int) -> list[FrameBody]:
        bodies = super().frame_bodies(i)
        for b in bodies:
            s = self._frame_shape[self._slot[b.person_id], i]
            b.params = BodyParams(b.params.rotations, torch.from_numpy(s[None].copy()),
                                  b.params.expression, b.params.translation, b.params.model)
        return bodies

    def body_track(self, person_id: int) -> BodyTrack:
        track = super().body_track(person_id)
        s = self._frame_shape[self._slot_of(person_id)]
        p = track.params
        track.params = BodyParams(p.rotations, torch.from_numpy(s.copy()), p.expression,
                                  p.translation, p.model)
        return track

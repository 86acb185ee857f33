"""The Sequence format's schema: what ``meta.json`` holds (:class:`SequenceMeta`, validated)
and the records frames and bodies are written and read as (:class:`FrameBody`,
:class:`Frame`, :class:`BodyTrack`). The folder layout is in :mod:`gush3r.data.sequence` and
``docs/data-format.md``; the writer is :mod:`gush3r.data.sequence_writer`, the reader
:class:`gush3r.data.sequence.Sequence`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from torch import Tensor

from gush3r.body.base import BodyParams
from gush3r.camera import Camera
from gush3r.configs import config_from_dict, config_to_dict

__all__ = [
    "BODY_MODELS",
    "DEPTH_UNIT_M",
    "FORMAT",
    "MAX_PEOPLE",
    "SPLITS",
    "VERSION",
    "BodyTrack",
    "Frame",
    "FrameBody",
    "SequenceMeta",
    "frame_name",
]

FORMAT = "gush3r-sequence"
VERSION = 1
DEPTH_UNIT_M = 0.001
"""Depth PNGs hold z-depth in millimetres: 1..65535 -> 0.001..65.535 m, 0 = invalid."""

BODY_MODELS = ("anny", "smplx", "smpl")
SPLITS = ("train", "val", "test")
MAX_PEOPLE = 255


def frame_name(i: int) -> str:
    """The file name of frame ``i`` in ``rgb/``, ``depth/`` and ``masks/``: ``000000.png``."""
    return f"{i:06d}.png"


# ---------------------------------------------------------------------------- metadata


@dataclass
class SequenceMeta:
    """What ``meta.json`` holds (besides ``format`` and ``version``).

    Attributes:
        num_frames: number of frames ``F``. :class:`SequenceWriter` records the number of
            frames actually added, whatever was passed.
        width: image width in pixels.
        height: image height in pixels.
        fps: frame rate of the sequence.
        body_model: ``"anny"``, ``"smplx"``, ``"smpl"`` or ``None`` (no body parameters).
        num_people: number of people ``P`` (<= 255); 0 when there are none. Left 0 with
            ``person_ids`` given, it is set to ``len(person_ids)``.
        person_ids: ``P`` distinct non-negative ids, in the order of ``bodies.npz``'s first
            axis and of the mask values (mask value ``k`` = ``person_ids[k - 1]``). Left empty
            with ``num_people`` given, it is ``[0, 1, ..., P - 1]``.
        depth_unit_m: metres per depth-PNG unit (``0.001``).
        source: free text: where the frames come from (generator name and version, dataset).
        seed: the random seed the sequence was generated with, if any.
        split: ``"train"``, ``"val"``, ``"test"`` or ``None``.
        extra: anything else, JSON-serialisable.
    """

    num_frames: int
    width: int
    height: int
    fps: float = 30.0
    body_model: str | None = None
    num_people: int = 0
    person_ids: list[int] = field(default_factory=list)
    depth_unit_m: float = DEPTH_UNIT_M
    source: str = ""
    seed: int | None = None
    split: str | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for name in ("num_frames", "width", "height", "num_people"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
                raise ValueError(f"SequenceMeta.{name} must be an int, got {value!r}")
            setattr(self, name, int(value))
        if self.num_frames < 0:
            raise ValueError(f"SequenceMeta.num_frames must be >= 0, got {self.num_frames}")
        if self.width < 1 or self.height < 1:
            raise ValueError(
                f"SequenceMeta: width and height must be >= 1, got {self.width}x{self.height}"
            )
        try:
            self.fps = float(self.fps)
        except (TypeError, ValueError):
            raise ValueError(f"SequenceMeta.fps must be a number, got {self.fps!r}") from None
        if not (math.isfinite(self.fps) and self.fps > 0):
            raise ValueError(f"SequenceMeta.fps must be positive and finite, got {self.fps}")
        if self.body_model is not None and self.body_model not in BODY_MODELS:
            raise ValueError(
                f"SequenceMeta.body_model must be one of {BODY_MODELS} or None, "
                f"got {self.body_model!r}"
            )
        ids = list(self.person_ids)
        if any(isinstance(p, bool) or not isinstance(p, (int, np.integer)) for p in ids):
            raise ValueError(f"SequenceMeta.person_ids must be ints, got {ids!r}")
        ids = [int(p) for p in ids]
        if not ids and self.num_people > 0:
            ids = list(range(self.num_people))
        if ids and self.num_people == 0:
            self.num_people = len(ids)
        if len(ids) != self.num_people:
            raise ValueError(
                f"SequenceMeta: num_people is {self.num_people} but person_ids has "
                f"{len(ids)} entries"
            )
        if len(set(ids)) != len(ids) or any(p < 0 for p in ids):
            raise ValueError(f"SequenceMeta.person_ids must be distinct and >= 0, got {ids}")
        if self.num_people > MAX_PEOPLE:
            raise ValueError(
                f"SequenceMeta: at most {MAX_PEOPLE} people (uint8 masks), got {self.num_people}"
            )
        self.person_ids = ids
        try:
            self.depth_unit_m = float(self.depth_unit_m)
        except (TypeError, ValueError):
            raise ValueError(
                f"SequenceMeta.depth_unit_m must be a number, got {self.depth_unit_m!r}"
            ) from None
        if not (math.isfinite(self.depth_unit_m) and self.depth_unit_m > 0):
            raise ValueError(f"SequenceMeta.depth_unit_m must be > 0, got {self.depth_unit_m}")
        if not isinstance(self.source, str):
            raise ValueError(f"SequenceMeta.source must be a string, got {self.source!r}")
        if self.seed is not None:
            if isinstance(self.seed, bool) or not isinstance(self.seed, (int, np.integer)):
                raise ValueError(f"SequenceMeta.seed must be an int or None, got {self.seed!r}")
            self.seed = int(self.seed)
        if self.split is not None and self.split not in SPLITS:
            raise ValueError(
                f"SequenceMeta.split must be one of {SPLITS} or None, got {self.split!r}"
            )
        if not isinstance(self.extra, dict):
            raise ValueError(f"SequenceMeta.extra must be a dict, got {type(self.extra).__name__}")

    @property
    def max_depth_m(self) -> float:
        """The largest storable depth, ``65535 * depth_unit_m``; larger depths are invalid."""
        return 65535 * self.depth_unit_m

    def to_dict(self) -> dict[str, Any]:
        """The ``meta.json`` object (``format`` and ``version`` first)."""
        return {"format": FORMAT, "version": VERSION, **config_to_dict(self)}

    @classmethod
    def from_dict(cls, data: dict[str, Any], where: str = "meta.json") -> SequenceMeta:
        """Parse a ``meta.json`` object; errors name ``where``. Unknown keys are ignored."""
        if not isinstance(data, dict):
            raise ValueError(f"{where}: expected a JSON object, got {type(data).__name__}")
        if data.get("format") != FORMAT:
            raise ValueError(
                f"{where}: not a gush3r sequence (format is {data.get('format')!r}, "
                f"expected {FORMAT!r})"
            )
        version = data.get("version")
        if version != VERSION:
            newer = isinstance(version, int) and version > VERSION
            hint = " (written by a newer gush3r)" if newer else ""
            raise ValueError(
                f"{where}: unsupported sequence version {version!r}{hint}; this gush3r reads "
                f"version {VERSION}"
            )
        missing = [k for k in ("num_frames", "width", "height") if k not in data]
        if missing:
            raise ValueError(f"{where}: missing keys {missing}")
        try:
            return config_from_dict(cls, data, where=where, strict=False)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{where}: {exc}") from None


# ---------------------------------------------------------------------------- frames


@dataclass
class FrameBody:
    """One person's body in one frame.

    Attributes:
        person_id: one of :attr:`SequenceMeta.person_ids`.
        params: :class:`~gush3r.body.BodyParams` with batch 1, in the body model's frame.
        model_to_world: ``(4, 4)`` transform from the body model's frame to the world:
            posed vertices in the world are ``model_to_world @ [model.forward(params)
            .vertices, 1]``.
        visible: whether the person can be seen in this frame (any pixel of the mask).
    """

    person_id: int
    params: BodyParams
    model_to_world: Tensor
    visible: bool = True


@dataclass
class Frame:
    """One frame read back from a sequence.

    Attributes:
        index: frame index in the sequence.
        rgb: ``(H, W, 3)`` float32 in ``[0, 1]``.
        depth: ``(H, W)`` float32 z-depth in metres, 0 where invalid.
        depth_valid: ``(H, W)`` bool.
        instance_mask: ``(H, W)`` int64: 0 background, ``k`` the person at position
            ``k - 1`` of :attr:`SequenceMeta.person_ids`.
        K: ``(3, 3)`` float64 intrinsics in pixels, pixel centres at ``+0.5``.
        c2w: ``(4, 4)`` float64 OpenCV camera-to-world pose.
        bodies: the people whose parameters were written for this frame, in
            ``person_ids`` order (visible or not).
    """

    index: int
    rgb: Tensor
    depth: Tensor
    depth_valid: Tensor
    instance_mask: Tensor
    K: Tensor
    c2w: Tensor
    bodies: list[FrameBody]

    @property
    def camera(self) -> Camera:
        """This frame's :class:`~gush3r.Camera` (float64)."""
        return Camera(self.K, self.c2w, self.rgb.shape[1], self.rgb.shape[0])


@dataclass
class BodyTrack:
    """One person over the whole sequence (``F`` frames).

    Attributes:
        person_id: the person's id.
        params: :class:`~gush3r.body.BodyParams` with batch ``F``.
        model_to_world: ``(F, 4, 4)`` float64.
        visible: ``(F,)`` bool.
        present: ``(F,)`` bool, whether parameters were written for the frame; where False
            the parameters are filler (identity rotations, zeros, identity transform).
    """

    person_id: int
    params: BodyParams
    model_to_world: Tensor
    visible: Tensor
    present: Tensor

"""The on-disk Sequence format: a folder of frames, cameras and body parameters.

A sequence is what the synthetic generator writes and what training and evaluation read:
per frame an RGB image, a metric z-depth map, an instance mask and a camera; per person the
body-model parameters of every frame. The exact layout is in ``docs/data-format.md``::

    NAME/
      meta.json              SequenceMeta (format "gush3r-sequence", version 1)
      rgb/000000.png         uint8 RGB
      depth/000000.png       uint16 z-depth in units of meta.depth_unit_m (1 mm), 0 = invalid
      masks/000000.png       uint8 instance ids: 0 = background, k = the person at
                             position k - 1 of meta.person_ids
      cameras.npz            K (F,3,3), c2w (F,4,4) float64
      bodies.npz             per person: rotations, shape, expression, translation,
                             model_to_world, visible, present (when there are bodies)

:class:`SequenceWriter` writes into ``NAME.partial`` and renames it to ``NAME`` in
:meth:`SequenceWriter.close`, after ``meta.json``: an interrupted write never looks like a
finished sequence. :class:`Sequence` reads one, lazily (images are decoded per frame).
"""

from __future__ import annotations

import io
import json
import math
import os
import shutil
import uuid
import zipfile
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from gush3r.body.base import BodyParams
from gush3r.camera import Camera
from gush3r.io.atomic import atomic_write_bytes
from gush3r.io.jsonfile import read_json

__all__ = [
    "DEPTH_UNIT_M",
    "FORMAT",
    "VERSION",
    "BodyTrack",
    "Frame",
    "FrameBody",
    "Sequence",
    "SequenceMeta",
    "SequenceWriter",
    "is_sequence",
]

FORMAT = "gush3r-sequence"
VERSION = 1
DEPTH_UNIT_M = 0.001
"""Depth PNGs hold z-depth in millimetres: 1..65535 -> 0.001..65.535 m, 0 = invalid."""

BODY_MODELS = ("anny", "smplx", "smpl")
SPLITS = ("train", "val", "test")
MAX_PEOPLE = 255
_PNG_LEVEL = 3  # zlib level: PNG decoding speed does not depend on it, writing does


def _frame_name(i: int) -> str:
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
        return {"format": FORMAT, "version": VERSION, **asdict(self)}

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
        names = set(cls.__dataclass_fields__)
        try:
            return cls(**{k: v for k, v in data.items() if k in names})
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


# ---------------------------------------------------------------------------- conversions


def _array(value: Any) -> np.ndarray:
    if isinstance(value, Tensor):
        return value.detach().cpu().numpy()
    return np.asarray(value)


def _rgb_to_uint8(rgb: Any, shape: tuple[int, int]) -> np.ndarray:
    a = _array(rgb)
    if a.shape != (*shape, 3):
        raise ValueError(f"rgb must be (H={shape[0]}, W={shape[1]}, 3), got {a.shape}")
    if a.dtype == np.uint8:
        return np.ascontiguousarray(a)
    if not np.issubdtype(a.dtype, np.floating):
        raise ValueError(f"rgb must be uint8 or float in [0, 1], got dtype {a.dtype}")
    a = np.nan_to_num(a.astype(np.float64), nan=0.0)
    return (np.clip(a, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


def depth_to_units(depth: Any, unit_m: float, shape: tuple[int, int] | None = None) -> np.ndarray:
    """``(H, W)`` float depth in metres -> uint16 units of ``unit_m``, rounded to nearest.

    Zero, negative, NaN and infinite depths, depths that round to 0 and depths above
    ``65535 * unit_m`` are stored as 0 (invalid).
    """
    d = _array(depth)
    if shape is not None and d.shape != shape:
        raise ValueError(f"depth must be (H={shape[0]}, W={shape[1]}), got {d.shape}")
    if d.ndim != 2:
        raise ValueError(f"depth must be (H, W), got {d.shape}")
    if not (np.issubdtype(d.dtype, np.floating) or np.issubdtype(d.dtype, np.integer)):
        raise ValueError(f"depth must be a float array in metres, got dtype {d.dtype}")
    d = d.astype(np.float64)
    with np.errstate(invalid="ignore"):
        q = np.floor(d / unit_m + 0.5)
        q[~(np.isfinite(q) & (q > 0) & (q <= 65535))] = 0
    return q.astype(np.uint16)


def _mask_to_uint8(mask: Any, shape: tuple[int, int], num_people: int) -> np.ndarray:
    m = _array(mask)
    if m.shape != shape:
        raise ValueError(f"instance_mask must be (H={shape[0]}, W={shape[1]}), got {m.shape}")
    if m.dtype == np.bool_:
        m = m.astype(np.uint8)
    if not np.issubdtype(m.dtype, np.integer):
        raise ValueError(f"instance_mask must be an integer array, got dtype {m.dtype}")
    if m.size:
        lo, hi = int(m.min()), int(m.max())
        if lo < 0 or hi > num_people:
            raise ValueError(
                f"instance_mask values must be in [0, num_people={num_people}] (0 = background, "
                f"k = person k-1), got [{lo}, {hi}]"
            )
    return m.astype(np.uint8)


def _matrix(value: Any, n: int, name: str) -> np.ndarray:
    a = _array(value)
    if a.shape != (n, n):
        raise ValueError(f"{name} must be ({n}, {n}), got {a.shape}")
    a = a.astype(np.float64)
    if not np.isfinite(a).all():
        raise ValueError(f"{name} has non-finite values")
    return a


def _write_png(path: Path, array: np.ndarray) -> None:
    from PIL import Image

    Image.fromarray(array).save(path, format="PNG", compress_level=_PNG_LEVEL)


def _npz_bytes(**arrays: np.ndarray) -> bytes:
    """An uncompressed ``.npz`` (what ``np.load`` reads) with a fixed zip timestamp, so the same
    arrays always give the same bytes (``np.savez`` stamps the current time)."""
    import zipfile

    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_STORED) as zf:
        for name, value in arrays.items():
            entry = io.BytesIO()
            np.lib.format.write_array(entry, np.asanyarray(value), allow_pickle=False)
            info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            zf.writestr(info, entry.getvalue())
    return buf.getvalue()


# ---------------------------------------------------------------------------- writer


class SequenceWriter:
    """Writes a sequence frame by frame.

    Frames go to ``path + ".partial"``; :meth:`close` writes ``cameras.npz``, ``bodies.npz``
    and, last, ``meta.json`` there (each atomically) and renames the folder to ``path``. Used
    as a context manager, it closes on success and removes the partial folder when the block
    raises. A crashed process leaves at most a ``.partial`` folder, which is never read as a
    sequence and is removed by the next writer to the same path.

    Args:
        path: the sequence folder to create; its parent folders are created.
        meta: the sequence's metadata; ``num_frames`` is replaced by the number of frames
            added. Frames must be ``meta.width x meta.height``.
        overwrite: replace an existing ``path`` at :meth:`close` (otherwise
            :class:`FileExistsError` here).
    """

    def __init__(self, path: str | os.PathLike[str], meta: SequenceMeta, *,
                 overwrite: bool = False) -> None:
        if not isinstance(meta, SequenceMeta):
            raise TypeError(f"SequenceWriter: meta must be a SequenceMeta, got {type(meta)}")
        self.path = Path(path)
        self.partial_path = self.path.with_name(self.path.name + ".partial")
        self.overwrite = overwrite
        if self.path.exists() and not overwrite:
            raise FileExistsError(
                f"SequenceWriter: {self.path} exists (pass overwrite=True to replace it)"
            )
        try:
            json.dumps(meta.to_dict())
        except (TypeError, ValueError) as exc:
            raise ValueError(f"SequenceWriter: meta is not JSON-serialisable: {exc}") from None
        self.meta = replace(meta, person_ids=list(meta.person_ids), extra=dict(meta.extra))
        self._shape = (meta.height, meta.width)
        self._slot = {pid: k for k, pid in enumerate(self.meta.person_ids)}
        self._K: list[np.ndarray] = []
        self._c2w: list[np.ndarray] = []
        # per frame: {slot: (rotations, expression, translation, model_to_world, visible)}
        self._bodies: list[dict[int, tuple]] = []
        self._shape_of: dict[int, np.ndarray] = {}
        self._dims: tuple[int, int, int] | None = None  # J, S, E
        self._closed = False
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if self.partial_path.exists():
            shutil.rmtree(self.partial_path)
        for sub in ("rgb", "depth", "masks"):
            (self.partial_path / sub).mkdir(parents=True)

    @property
    def num_frames(self) -> int:
        """Frames added so far."""
        return len(self._K)

    def __enter__(self) -> SequenceWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            try:
                self.close()
            except BaseException:
                self.abort()  # no half-finished .partial folder is left behind
                raise
        else:
            self.abort()

    def add_frame(
        self,
        rgb: Tensor | np.ndarray,
        depth: Tensor | np.ndarray,
        instance_mask: Tensor | np.ndarray,
        K: Tensor | np.ndarray,
        c2w: Tensor | np.ndarray,
        bodies: list[FrameBody] | None = None,
    ) -> int:
        """Write the next frame and return its index.

        Args:
            rgb: ``(H, W, 3)`` float in ``[0, 1]`` (clipped, rounded to uint8) or uint8.
            depth: ``(H, W)`` z-depth in metres; 0, negative, NaN, inf and depths beyond
                :attr:`SequenceMeta.max_depth_m` are stored as invalid.
            instance_mask: ``(H, W)`` integers in ``[0, num_people]``: 0 background, ``k`` the
                person at position ``k - 1`` of ``meta.person_ids``.
            K: ``(3, 3)`` intrinsics in pixels, pixel centres at ``+0.5``.
            c2w: ``(4, 4)`` OpenCV camera-to-world pose.
            bodies: the people whose parameters are known in this frame (each person at most
                once); people left out are recorded as not present.
        """
        if self._closed:
            raise RuntimeError(f"SequenceWriter({self.path}): add_frame after close")
        i = self.num_frames
        where = f"SequenceWriter({self.path}) frame {i}"
        try:
            rgb8 = _rgb_to_uint8(rgb, self._shape)
            depth16 = depth_to_units(depth, self.meta.depth_unit_m, self._shape)
            mask8 = _mask_to_uint8(instance_mask, self._shape, self.meta.num_people)
            K64 = _matrix(K, 3, "K")
            c2w64 = _matrix(c2w, 4, "c2w")
            Camera(torch.from_numpy(K64), torch.from_numpy(c2w64), self.meta.width,
                   self.meta.height)
            frame_bodies = self._check_bodies(bodies or [])
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{where}: {exc}") from None
        name = _frame_name(i)
        _write_png(self.partial_path / "rgb" / name, rgb8)
        _write_png(self.partial_path / "depth" / name, depth16)
        _write_png(self.partial_path / "masks" / name, mask8)
        self._K.append(K64)
        self._c2w.append(c2w64)
        self._bodies.append(frame_bodies)
        return i

    def _check_bodies(self, bodies: list[FrameBody]) -> dict[int, tuple]:
        out: dict[int, tuple] = {}
        if bodies and self.meta.body_model is None:
            raise ValueError("bodies given but meta.body_model is None")
        for b in bodies:
            if not isinstance(b, FrameBody):
                raise ValueError(f"bodies must be FrameBody objects, got {type(b).__name__}")
            slot = self._slot.get(int(b.person_id))
            if slot is None:
                raise ValueError(
                    f"person_id {b.person_id} is not in meta.person_ids {self.meta.person_ids}"
                )
            if slot in out:
                raise ValueError(f"person_id {b.person_id} given twice")
            p = b.params
            if not isinstance(p, BodyParams):
                raise ValueError(f"person {b.person_id}: params must be BodyParams")
            if p.model != self.meta.body_model:
                raise ValueError(
                    f"person {b.person_id}: params belong to {p.model!r}, the sequence's body "
                    f"model is {self.meta.body_model!r}"
                )
            if p.batch_size != 1:
                raise ValueError(f"person {b.person_id}: params must have batch 1, "
                                 f"got {p.batch_size}")
            dims = (p.num_joints, p.shape.shape[1], p.expression.shape[1])
            if self._dims is None:
                self._dims = dims
            elif dims != self._dims:
                raise ValueError(
                    f"person {b.person_id}: params have (joints, shape, expression) sizes {dims}, "
                    f"earlier bodies had {self._dims}"
                )
            rot = p.rotations[0].detach().cpu().to(torch.float32).numpy()
            shape = p.shape[0].detach().cpu().to(torch.float32).numpy()
            expr = p.expression[0].detach().cpu().to(torch.float32).numpy()
            trans = p.translation[0].detach().cpu().to(torch.float32).numpy()
            for name, value in (("rotations", rot), ("shape", shape), ("expression", expr),
                                ("translation", trans)):
                if not np.isfinite(value).all():
                    raise ValueError(f"person {b.person_id}: params.{name} is not finite")
            first = self._shape_of.setdefault(slot, shape)
            if not np.allclose(first, shape, rtol=0.0, atol=1e-6):
                raise ValueError(
                    f"person {b.person_id}: shape changed between frames (it is constant per "
                    f"person in a sequence)"
                )
            m2w = _matrix(b.model_to_world, 4, f"person {b.person_id}: model_to_world")
            if not np.allclose(m2w[3], [0.0, 0.0, 0.0, 1.0], atol=1e-6):
                raise ValueError(
                    f"person {b.person_id}: model_to_world's last row must be [0, 0, 0, 1]"
                )
            out[slot] = (rot, expr, trans, m2w, bool(b.visible))
        return out

    def _bodies_arrays(self) -> dict[str, np.ndarray]:
        P, F = self.meta.num_people, self.num_frames
        J, S, E = self._dims or (0, 0, 0)
        rotations = np.broadcast_to(np.eye(3, dtype=np.float32), (P, F, J, 3, 3)).copy()
        shape = np.zeros((P, S), np.float32)
        expression = np.zeros((P, F, E), np.float32)
        translation = np.zeros((P, F, 3), np.float32)
        model_to_world = np.broadcast_to(np.eye(4), (P, F, 4, 4)).copy()
        visible = np.zeros((P, F), bool)
        present = np.zeros((P, F), bool)
        for slot, s in self._shape_of.items():
            shape[slot] = s
        for f, frame in enumerate(self._bodies):
            for slot, (rot, expr, trans, m2w, vis) in frame.items():
                rotations[slot, f] = rot
                expression[slot, f] = expr
                translation[slot, f] = trans
                model_to_world[slot, f] = m2w
                visible[slot, f] = vis
                present[slot, f] = True
        return {"rotations": rotations, "shape": shape, "expression": expression,
                "translation": translation, "model_to_world": model_to_world,
                "visible": visible, "present": present,
                "person_ids": np.asarray(self.meta.person_ids, np.int64).reshape(P)}

    def close(self) -> Path:
        """Write ``cameras.npz``, ``bodies.npz``, ``meta.json`` and rename the folder.

        Returns the finished sequence's path. Closing twice does nothing.
        """
        if self._closed:
            return self.path
        F = self.num_frames
        part = self.partial_path
        K = np.stack(self._K) if F else np.zeros((0, 3, 3))
        c2w = np.stack(self._c2w) if F else np.zeros((0, 4, 4))
        atomic_write_bytes(part / "cameras.npz", [_npz_bytes(K=K, c2w=c2w)])
        if self.meta.num_people > 0 and self.meta.body_model is not None:
            atomic_write_bytes(part / "bodies.npz", [_npz_bytes(**self._bodies_arrays())])
        self.meta.num_frames = F
        text = json.dumps(self.meta.to_dict(), indent=2) + "\n"
        atomic_write_bytes(part / "meta.json", [text.encode()])
        if self.path.exists():
            if not self.overwrite:
                raise FileExistsError(f"SequenceWriter: {self.path} appeared while writing")
            old = self.path.with_name(f".{self.path.name}.old-{uuid.uuid4().hex[:8]}")
            os.replace(self.path, old)
            os.replace(part, self.path)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(part, self.path)
        self._closed = True
        return self.path

    def abort(self) -> None:
        """Stop writing and remove the partial folder (a finished sequence is untouched)."""
        if not self._closed:
            self._closed = True
            shutil.rmtree(self.partial_path, ignore_errors=True)


# ---------------------------------------------------------------------------- reader


def is_sequence(path: str | os.PathLike[str]) -> bool:
    """Whether ``path`` is a folder holding a ``meta.json`` (a sequence, maybe a broken one)."""
    p = Path(path)
    return p.is_dir() and (p / "meta.json").is_file()


def _load_npz(path: Path, expected: dict[str, tuple[tuple[int | None, ...], Any]]
              ) -> dict[str, np.ndarray]:
    if not path.is_file():
        raise FileNotFoundError(f"{path} does not exist")
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
        raise ValueError(f"{path}: cannot read ({exc})") from None
    for key, (shape, dtype) in expected.items():
        if key not in arrays:
            raise ValueError(f"{path}: missing array {key!r} (has {sorted(arrays)})")
        a = arrays[key]
        if a.ndim != len(shape) or any(s is not None and s != t
                                       for s, t in zip(shape, a.shape, strict=True)):
            want = "(" + ", ".join("?" if s is None else str(s) for s in shape) + ")"
            raise ValueError(f"{path}: {key} must have shape {want}, got {a.shape}")
        if dtype is not None and a.dtype != dtype:
            raise ValueError(f"{path}: {key} must be {np.dtype(dtype)}, got {a.dtype}")
    return arrays


class Sequence:
    """A sequence folder, read lazily: metadata, cameras and bodies at once, images per frame.

    Raises :class:`FileNotFoundError` for a missing folder or file, :class:`ValueError` for a
    wrong format or version, or arrays and images of the wrong size (naming the file), and
    :class:`IndexError` for a frame index out of range.
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        p = self.path
        if p.name.endswith(".partial"):
            raise ValueError(f"{p}: an unfinished sequence write (.partial), not a sequence")
        if not p.exists():
            partial = p.with_name(p.name + ".partial")
            hint = f" ({partial} is an unfinished write)" if partial.exists() else ""
            raise FileNotFoundError(f"sequence folder {p} does not exist{hint}")
        if not p.is_dir():
            raise NotADirectoryError(f"{p} is not a folder (a sequence is a folder)")
        meta_path = p / "meta.json"
        if not meta_path.is_file():
            raise FileNotFoundError(f"{meta_path} does not exist: {p} is not a gush3r sequence")
        data = read_json(meta_path)
        self.meta = SequenceMeta.from_dict(data, where=str(meta_path))
        F = self.meta.num_frames
        cams = _load_npz(p / "cameras.npz", {"K": ((F, 3, 3), None), "c2w": ((F, 4, 4), None)})
        self._K = cams["K"].astype(np.float64)
        self._c2w = cams["c2w"].astype(np.float64)
        self._bodies: dict[str, np.ndarray] | None = None
        if self.meta.num_people > 0 and self.meta.body_model is not None:
            P = self.meta.num_people
            self._bodies = _load_npz(p / "bodies.npz", {
                "rotations": ((P, F, None, 3, 3), np.float32),
                "shape": ((P, None), np.float32),
                "expression": ((P, F, None), np.float32),
                "translation": ((P, F, 3), np.float32),
                "model_to_world": ((P, F, 4, 4), np.float64),
                "visible": ((P, F), np.bool_),
            })
            b = self._bodies
            if "present" not in b:
                b["present"] = np.ones((P, F), bool)
            elif b["present"].shape != (P, F):
                raise ValueError(f"{p / 'bodies.npz'}: present must have shape ({P}, {F}), "
                                 f"got {b['present'].shape}")
            if "person_ids" in b and b["person_ids"].tolist() != self.meta.person_ids:
                raise ValueError(
                    f"{p / 'bodies.npz'}: person_ids {b['person_ids'].tolist()} differ from "
                    f"meta.json's {self.meta.person_ids}"
                )
        self._slot = {pid: k for k, pid in enumerate(self.meta.person_ids)}

    def __len__(self) -> int:
        return self.meta.num_frames

    def __repr__(self) -> str:
        m = self.meta
        return (f"Sequence({str(self.path)!r}, {m.num_frames} frames, {m.width}x{m.height}, "
                f"{m.num_people} people)")

    def __iter__(self):
        for i in range(len(self)):
            yield self.frame(i)

    @property
    def has_bodies(self) -> bool:
        return self._bodies is not None

    @property
    def body_dims(self) -> tuple[int, int, int] | None:
        """``(J, S, E)``: joints, shape and expression sizes, or None without bodies."""
        if self._bodies is None:
            return None
        return (self._bodies["rotations"].shape[2], self._bodies["shape"].shape[1],
                self._bodies["expression"].shape[2])

    def _check_index(self, i: int) -> int:
        if isinstance(i, bool) or not isinstance(i, (int, np.integer)):
            raise TypeError(f"{self.path}: frame index must be an int, got {i!r}")
        if not 0 <= int(i) < len(self):
            raise IndexError(f"{self.path}: frame {i} out of range (0..{len(self) - 1})")
        return int(i)

    def _read_png(self, sub: str, i: int, modes: tuple[str, ...]) -> np.ndarray:
        from PIL import Image, UnidentifiedImageError

        path = self.path / sub / _frame_name(i)
        if not path.is_file():
            raise FileNotFoundError(f"{path} does not exist")
        try:
            with Image.open(path) as im:
                if im.mode not in modes:
                    if sub != "rgb":
                        raise ValueError(f"{path}: image mode {im.mode}, expected {modes[0]}")
                    im = im.convert("RGB")
                arr = np.asarray(im)
        except (UnidentifiedImageError, OSError, SyntaxError) as exc:
            raise ValueError(f"{path}: cannot read image ({exc})") from None
        if arr.shape[:2] != (self.meta.height, self.meta.width):
            raise ValueError(
                f"{path}: image is {arr.shape[1]}x{arr.shape[0]}, meta.json says "
                f"{self.meta.width}x{self.meta.height}"
            )
        return arr

    def read_rgb(self, i: int) -> np.ndarray:
        """``(H, W, 3)`` uint8 as stored."""
        return self._read_png("rgb", self._check_index(i), ("RGB",))

    def read_depth_units(self, i: int) -> np.ndarray:
        """``(H, W)`` uint16 depth in units of ``meta.depth_unit_m``, 0 = invalid."""
        return self._read_png("depth", self._check_index(i),
                              ("I;16", "I;16L", "I;16B", "I")).astype(np.uint16)

    def read_mask(self, i: int) -> np.ndarray:
        """``(H, W)`` uint8 instance ids as stored."""
        return self._read_png("masks", self._check_index(i), ("L", "P"))

    def frame(self, i: int) -> Frame:
        """Frame ``i`` (0-based); see :class:`Frame`."""
        i = self._check_index(i)
        units = self.read_depth_units(i)
        depth = torch.from_numpy(units.astype(np.float32) * np.float32(self.meta.depth_unit_m))
        return Frame(
            index=i,
            rgb=torch.from_numpy(self.read_rgb(i).astype(np.float32) / 255.0),
            depth=depth,
            depth_valid=torch.from_numpy(units > 0),
            instance_mask=torch.from_numpy(self.read_mask(i).astype(np.int64)),
            K=torch.from_numpy(self._K[i].copy()),
            c2w=torch.from_numpy(self._c2w[i].copy()),
            bodies=self.frame_bodies(i),
        )

    def frame_bodies(self, i: int) -> list[FrameBody]:
        """The bodies written for frame ``i``, in ``person_ids`` order."""
        i = self._check_index(i)
        b = self._bodies
        if b is None:
            return []
        out = []
        for slot, pid in enumerate(self.meta.person_ids):
            if not b["present"][slot, i]:
                continue
            params = BodyParams(
                rotations=torch.from_numpy(b["rotations"][slot, i][None].copy()),
                shape=torch.from_numpy(b["shape"][slot][None].copy()),
                expression=torch.from_numpy(b["expression"][slot, i][None].copy()),
                translation=torch.from_numpy(b["translation"][slot, i][None].copy()),
                model=self.meta.body_model,
            )
            out.append(FrameBody(pid, params, torch.from_numpy(b["model_to_world"][slot, i].copy()),
                                 bool(b["visible"][slot, i])))
        return out

    def cameras(self) -> Camera:
        """All frames' cameras as one batched float64 :class:`~gush3r.Camera`."""
        return Camera(torch.from_numpy(self._K.copy()), torch.from_numpy(self._c2w.copy()),
                      self.meta.width, self.meta.height)

    def intrinsics(self) -> Tensor:
        """``(F, 3, 3)`` float64."""
        return torch.from_numpy(self._K.copy())

    def poses(self) -> Tensor:
        """``(F, 4, 4)`` float64 camera-to-world."""
        return torch.from_numpy(self._c2w.copy())

    def _slot_of(self, person_id: int) -> int:
        if self._bodies is None:
            raise ValueError(f"{self.path}: the sequence has no body parameters")
        slot = self._slot.get(int(person_id))
        if slot is None:
            raise ValueError(
                f"{self.path}: no person {person_id} (person_ids {self.meta.person_ids})"
            )
        return slot

    def body_params(self, person_id: int) -> BodyParams:
        """Person ``person_id``'s parameters in every frame (batch ``F``); see
        :meth:`body_track` for which frames are present and visible."""
        return self.body_track(person_id).params

    def body_track(self, person_id: int) -> BodyTrack:
        """Person ``person_id`` over the sequence: parameters, transforms, flags."""
        slot = self._slot_of(person_id)
        b = self._bodies
        F = len(self)
        params = BodyParams(
            rotations=torch.from_numpy(b["rotations"][slot].copy()),
            shape=torch.from_numpy(b["shape"][slot].copy())[None].repeat(F, 1),
            expression=torch.from_numpy(b["expression"][slot].copy()),
            translation=torch.from_numpy(b["translation"][slot].copy()),
            model=self.meta.body_model,
        )
        return BodyTrack(int(person_id), params,
                         torch.from_numpy(b["model_to_world"][slot].copy()),
                         torch.from_numpy(b["visible"][slot].copy()),
                         torch.from_numpy(b["present"][slot].copy()))

    def body_arrays(self) -> dict[str, np.ndarray] | None:
        """The raw ``bodies.npz`` arrays (shared, do not modify), or None without bodies."""
        return self._bodies

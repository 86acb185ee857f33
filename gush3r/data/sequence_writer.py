"""Writing a Sequence folder frame by frame: :class:`SequenceWriter`.

Frames go to ``NAME.partial``; :meth:`SequenceWriter.close` writes ``cameras.npz``,
``bodies.npz`` and, last, ``meta.json`` there and renames the folder to ``NAME``: an
interrupted write never looks like a finished sequence. The layout is in
:mod:`gush3r.data.sequence` and ``docs/data-format.md``.
"""

from __future__ import annotations

import io
import json
import os
import shutil
import uuid
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from gush3r.body.base import BodyParams
from gush3r.camera import Camera
from gush3r.data.sequence_schema import FrameBody, SequenceMeta, frame_name
from gush3r.io.atomic import atomic_write_bytes
from gush3r.io.depth_png import depth_to_units, write_png
from gush3r.io.image import to_uint8

__all__ = ["SequenceWriter"]

_PNG_LEVEL = 3  # zlib level: PNG decoding speed does not depend on it, writing does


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
    return to_uint8(np.nan_to_num(a.astype(np.float64), nan=0.0))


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
        name = frame_name(i)
        write_png(self.partial_path / "rgb" / name, rgb8, _PNG_LEVEL)
        write_png(self.partial_path / "depth" / name, depth16, _PNG_LEVEL)
        write_png(self.partial_path / "masks" / name, mask8, _PNG_LEVEL)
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

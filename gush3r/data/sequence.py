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

import os
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from gush3r.body.base import BodyParams
from gush3r.camera import Camera
from gush3r.data.sequence_schema import (
    BODY_MODELS,
    DEPTH_UNIT_M,
    FORMAT,
    MAX_PEOPLE,
    SPLITS,
    VERSION,
    BodyTrack,
    Frame,
    FrameBody,
    SequenceMeta,
    frame_name,
)

# The writer, the schema and depth_to_units live in gush3r.data.sequence_writer,
# gush3r.data.sequence_schema and gush3r.io.depth_png; this module stays the format's import
# path (``from gush3r.data.sequence import Sequence, SequenceWriter, SequenceMeta, ...``).
from gush3r.data.sequence_writer import SequenceWriter
from gush3r.io.depth_png import DEPTH_PNG_MODES, depth_to_units, units_to_depth
from gush3r.io.jsonfile import read_json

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
    "Sequence",
    "SequenceMeta",
    "SequenceWriter",
    "depth_to_units",
    "is_sequence",
]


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

        path = self.path / sub / frame_name(i)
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
        return self._read_png("depth", self._check_index(i), DEPTH_PNG_MODES).astype(np.uint16)

    def read_mask(self, i: int) -> np.ndarray:
        """``(H, W)`` uint8 instance ids as stored."""
        return self._read_png("masks", self._check_index(i), ("L", "P"))

    def frame(self, i: int) -> Frame:
        """Frame ``i`` (0-based); see :class:`Frame`."""
        i = self._check_index(i)
        units = self.read_depth_units(i)
        depth = torch.from_numpy(units_to_depth(units, self.meta.depth_unit_m))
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

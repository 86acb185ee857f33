"""PyTorch datasets over sequence folders: single frames and clips of consecutive frames.

Samples are dicts of tensors in the network layout (``DESIGN.md``: ``(B, 3, H, W)`` inside
networks), so the default ``DataLoader`` collation stacks them. A :class:`ClipDataset`
sample (``T`` = ``clip_length``, ``H x W`` after resize and crop):

=================== ======================== ==================================================
key                 shape, dtype             meaning
=================== ======================== ==================================================
``rgb``             ``(T, 3, H, W)`` float32 colour in ``[0, 1]``
``depth``           ``(T, H, W)`` float32    z-depth in metres, 0 where invalid
``depth_valid``     ``(T, H, W)`` bool
``instance_mask``   ``(T, H, W)`` int64      0 background, ``k`` the person in slot ``k - 1``
``K``               ``(T, 3, 3)`` float32    intrinsics of the resized and cropped image
``c2w``             ``(T, 4, 4)`` float32    camera-to-world
``sequence``        int                      index of the sequence in :attr:`sequences`
``frames``          ``(T,)`` int64           frame indices in that sequence
=================== ======================== ==================================================

With ``max_people=M`` the bodies come too, padded to ``M`` slots (slot ``k`` = the person at
position ``k`` of ``meta.person_ids``, = mask value ``k + 1``): ``person_ids (M,)`` int64 (-1 for
padding), ``body_rotations (T, M, J, 3, 3)``, ``body_shape (M, S)``, ``body_expression
(T, M, E)``, ``body_translation (T, M, 3)``, ``model_to_world (T, M, 4, 4)`` float32, and
``body_present``, ``body_visible (T, M)`` bool. Padding and absent frames hold identity
rotations and transforms and zeros. All sequences must then share one body model.

A :class:`FrameDataset` sample is the same without the ``T`` axis, with ``frame`` (int)
instead of ``frames``.

Resizing (``size``) happens first, then cropping (``crop``); ``K`` follows both
(:mod:`gush3r.data.transforms`). A random crop is drawn once per sample, the same for all
frames of a clip.
"""

from __future__ import annotations

import bisect
import os
from collections.abc import Iterable
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset

from gush3r.data.sequence import Sequence
from gush3r.data.transforms import (
    SizeSpec,
    crop_intrinsics,
    resize_image,
    resize_nearest,
    resolve_size,
    scale_intrinsics,
)

__all__ = ["ClipDataset", "FrameDataset"]

DEFAULT_LONG_SIDE = 512
"""The paper trains and evaluates at a long side of 512 pixels."""

SequencesArg = str | os.PathLike[str] | Sequence | Iterable[str | os.PathLike[str] | Sequence]


def _as_sequences(sequences: SequencesArg) -> list[Sequence]:
    if isinstance(sequences, (str, os.PathLike, Sequence)):
        sequences = [sequences]
    out = [s if isinstance(s, Sequence) else Sequence(s) for s in sequences]
    if not out:
        raise ValueError("no sequences given")
    return out


class _SequenceSamples(Dataset):
    """Shared loading, resizing, cropping and body padding."""

    def __init__(self, sequences: SequencesArg, size: SizeSpec, crop: tuple[int, int] | None,
                 crop_mode: str, max_people: int | None,
                 generator: torch.Generator | None) -> None:
        self.sequences = _as_sequences(sequences)
        if crop_mode not in ("random", "center"):
            raise ValueError(f"crop_mode must be 'random' or 'center', got {crop_mode!r}")
        self.size = size
        self.crop = None if crop is None else resolve_size(1, 1, tuple(crop))
        self.crop_mode = crop_mode
        self.generator = generator
        self._sizes = []
        for seq in self.sequences:
            w, h = resolve_size(seq.meta.width, seq.meta.height, size)
            if self.crop is not None and (self.crop[0] > w or self.crop[1] > h):
                raise ValueError(
                    f"{seq.path}: crop {self.crop[0]}x{self.crop[1]} is larger than the "
                    f"resized image {w}x{h}"
                )
            self._sizes.append((w, h))
        self.max_people = max_people
        self._body_model: str | None = None
        self._dims = (0, 0, 0)
        if max_people is not None:
            self._check_bodies(max_people)

    def _check_bodies(self, max_people: int) -> None:
        if max_people < 0:
            raise ValueError(f"max_people must be >= 0, got {max_people}")
        dims = None
        for seq in self.sequences:
            if seq.meta.num_people > max_people:
                raise ValueError(
                    f"{seq.path}: {seq.meta.num_people} people, more than max_people={max_people}"
                )
            if not seq.has_bodies:
                continue
            if dims is None:
                dims, self._body_model = seq.body_dims, seq.meta.body_model
            elif (seq.body_dims, seq.meta.body_model) != (dims, self._body_model):
                raise ValueError(
                    f"{seq.path}: body model {seq.meta.body_model} with (J, S, E) = "
                    f"{seq.body_dims} differs from the other sequences' {self._body_model} "
                    f"{dims}; samples with bodies need one body model"
                )
        self._dims = dims or (0, 0, 0)

    def _crop_generator(self) -> torch.Generator | None:
        """The crop generator; in a DataLoader worker, one of its own derived from the given
        generator's seed and the worker id (each worker holds a copy of the same state, which
        would otherwise draw the same crops in every worker)."""
        info = torch.utils.data.get_worker_info()
        if self.generator is None or info is None:
            return self.generator
        cached = getattr(self, "_worker_generator", None)
        if cached is None or cached[0] != info.id:
            seed = (self.generator.initial_seed() + 1_000_003 * (info.id + 1)) % 2**63
            cached = (info.id, torch.Generator().manual_seed(seed))
            self._worker_generator = cached
        return cached[1]

    def _crop_offset(self, width: int, height: int) -> tuple[int, int]:
        cw, ch = self.crop
        if self.crop_mode == "center":
            return (width - cw) // 2, (height - ch) // 2
        gen = self._crop_generator()
        x0 = int(torch.randint(0, width - cw + 1, (1,), generator=gen))
        y0 = int(torch.randint(0, height - ch + 1, (1,), generator=gen))
        return x0, y0

    def _load(self, seq_index: int, frames: list[int]) -> dict[str, Any]:
        seq = self.sequences[seq_index]
        W, H = seq.meta.width, seq.meta.height
        w, h = self._sizes[seq_index]
        rgb = torch.from_numpy(np.stack([seq.read_rgb(f) for f in frames]))
        rgb = rgb.permute(0, 3, 1, 2).float().div_(255.0)
        units = torch.from_numpy(np.stack([seq.read_depth_units(f) for f in frames])
                                 .astype(np.int32))
        mask = torch.from_numpy(np.stack([seq.read_mask(f) for f in frames]).astype(np.int64))
        K = seq.intrinsics()[frames]
        if (w, h) != (W, H):
            rgb = resize_image(rgb, w, h).clamp_(0.0, 1.0)
            units = resize_nearest(units, w, h)
            mask = resize_nearest(mask, w, h)
            K = scale_intrinsics(K, w / W, h / H)
        if self.crop is not None:
            x0, y0 = self._crop_offset(w, h)
            cw, ch = self.crop
            rgb = rgb[..., y0:y0 + ch, x0:x0 + cw]
            units = units[..., y0:y0 + ch, x0:x0 + cw]
            mask = mask[..., y0:y0 + ch, x0:x0 + cw]
            K = crop_intrinsics(K, x0, y0)
        sample = {
            "rgb": rgb.contiguous(),
            "depth": units.float().mul_(seq.meta.depth_unit_m).contiguous(),
            "depth_valid": (units > 0).contiguous(),
            "instance_mask": mask.contiguous(),
            "K": K.float(),
            "c2w": seq.poses()[frames].float(),
            "sequence": seq_index,
            "frames": torch.tensor(frames, dtype=torch.int64),
        }
        if self.max_people is not None:
            sample.update(self._bodies(seq, frames))
        return sample

    def _bodies(self, seq: Sequence, frames: list[int]) -> dict[str, torch.Tensor]:
        T, M = len(frames), self.max_people
        J, S, E = self._dims
        rot = np.broadcast_to(np.eye(3, dtype=np.float32), (T, M, J, 3, 3)).copy()
        shape = np.zeros((M, S), np.float32)
        expr = np.zeros((T, M, E), np.float32)
        trans = np.zeros((T, M, 3), np.float32)
        m2w = np.broadcast_to(np.eye(4, dtype=np.float32), (T, M, 4, 4)).copy()
        present = np.zeros((T, M), bool)
        visible = np.zeros((T, M), bool)
        ids = np.full((M,), -1, np.int64)
        ids[:seq.meta.num_people] = seq.meta.person_ids
        b = seq.body_arrays()
        if b is not None:
            P = seq.meta.num_people
            rot[:, :P] = b["rotations"][:, frames].swapaxes(0, 1)
            shape[:P] = b["shape"]
            expr[:, :P] = b["expression"][:, frames].swapaxes(0, 1)
            trans[:, :P] = b["translation"][:, frames].swapaxes(0, 1)
            m2w[:, :P] = b["model_to_world"][:, frames].swapaxes(0, 1)
            present[:, :P] = b["present"][:, frames].T
            visible[:, :P] = b["visible"][:, frames].T
        return {
            "person_ids": torch.from_numpy(ids),
            "body_rotations": torch.from_numpy(rot),
            "body_shape": torch.from_numpy(shape),
            "body_expression": torch.from_numpy(expr),
            "body_translation": torch.from_numpy(trans),
            "model_to_world": torch.from_numpy(m2w),
            "body_present": torch.from_numpy(present),
            "body_visible": torch.from_numpy(visible),
        }


class ClipDataset(_SequenceSamples):
    """Fixed-length clips of consecutive frames from one or more sequences.

    Args:
        sequences: sequence folders or :class:`~gush3r.data.Sequence` objects (or one).
        clip_length: frames per clip ``T`` (>= 1).
        stride: frames between the starts of successive clips of a sequence (1: every start;
            ``clip_length``: clips that do not overlap).
        frame_step: frames between the frames of a clip (1: consecutive).
        size: ``None`` (keep), the long side (default 512, aspect kept) or ``(width, height)``.
        crop: ``(width, height)`` cropped after resizing, or None.
        crop_mode: ``"center"`` (default) or ``"random"`` (drawn with ``generator``).
        max_people: pad the bodies to this many people and include them; None leaves them out.
        generator: random generator for random crops (default: torch's global one).

    A sequence with fewer frames than a clip spans gives no clip; clip ``n`` of a sequence
    starts at frame ``n * stride``.
    """

    def __init__(self, sequences: SequencesArg, clip_length: int, stride: int = 1, *,
                 frame_step: int = 1, size: SizeSpec = DEFAULT_LONG_SIDE,
                 crop: tuple[int, int] | None = None, crop_mode: str = "center",
                 max_people: int | None = None,
                 generator: torch.Generator | None = None) -> None:
        for name, value in (("clip_length", clip_length), ("stride", stride),
                            ("frame_step", frame_step)):
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"ClipDataset: {name} must be an int >= 1, got {value!r}")
        super().__init__(sequences, size, crop, crop_mode, max_people, generator)
        self.clip_length, self.stride, self.frame_step = clip_length, stride, frame_step
        span = (clip_length - 1) * frame_step + 1
        counts = [max(0, (len(s) - span) // stride + 1) if len(s) >= span else 0
                  for s in self.sequences]
        if sum(counts) == 0:
            raise ValueError(
                f"ClipDataset: no sequence has the {span} frames a clip of {clip_length} "
                f"(frame_step {frame_step}) spans; the longest has "
                f"{max(len(s) for s in self.sequences)}"
            )
        self._ends = np.cumsum(counts).tolist()

    def __len__(self) -> int:
        return self._ends[-1]

    def clip_frames(self, index: int) -> tuple[int, list[int]]:
        """``(sequence index, frame indices)`` of clip ``index``."""
        if not 0 <= index < len(self):
            raise IndexError(f"ClipDataset: clip {index} out of range (0..{len(self) - 1})")
        s = bisect.bisect_right(self._ends, index)
        n = index - (self._ends[s - 1] if s else 0)
        start = n * self.stride
        return s, [start + t * self.frame_step for t in range(self.clip_length)]

    def __getitem__(self, index: int) -> dict[str, Any]:
        s, frames = self.clip_frames(index)
        return self._load(s, frames)


class FrameDataset(_SequenceSamples):
    """Every frame of one or more sequences, one sample each.

    Args: as :class:`ClipDataset` (``sequences``, ``size``, ``crop``, ``crop_mode``,
    ``max_people``, ``generator``).
    """

    def __init__(self, sequences: SequencesArg, size: SizeSpec = DEFAULT_LONG_SIDE,
                 crop: tuple[int, int] | None = None, *, crop_mode: str = "center",
                 max_people: int | None = None,
                 generator: torch.Generator | None = None) -> None:
        super().__init__(sequences, size, crop, crop_mode, max_people, generator)
        self._ends = np.cumsum([len(s) for s in self.sequences]).tolist()

    def __len__(self) -> int:
        return self._ends[-1]

    def locate(self, index: int) -> tuple[int, int]:
        """``(sequence index, frame index)`` of sample ``index``."""
        if not 0 <= index < len(self):
            raise IndexError(f"FrameDataset: frame {index} out of range (0..{len(self) - 1})")
        s = bisect.bisect_right(self._ends, index)
        return s, index - (self._ends[s - 1] if s else 0)

    def __getitem__(self, index: int) -> dict[str, Any]:
        s, f = self.locate(index)
        sample = self._load(s, [f])
        out: dict[str, Any] = {}
        for key, value in sample.items():
            if key == "frames":
                out["frame"] = f
            elif key in ("sequence", "person_ids", "body_shape"):
                out[key] = value
            else:
                out[key] = value[0]
        return out

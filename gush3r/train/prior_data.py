"""Training clips for the prior: consecutive frames of synthetic sequences and their targets.

A clip is ``T`` frames of one :class:`~gush3r.data.sequence.Sequence` (frames ``s, s + k, ...,
s + (T - 1) k`` with a stride ``k``), prepared exactly as the streaming model prepares frames
(:func:`~gush3r.foundation.preprocess.prepare_frame`), with every target the prior's losses
need in the network's pixels:

- ``pts_self`` / ``pts_world``: the metric depth back-projected through the intrinsics of the
  network image, in the frame's own camera and in the clip's first camera (the streaming
  model's world); ``valid`` where the depth is;
- ``c2w``: the cameras relative to the first frame; ``K``: the network image's intrinsics;
- ``mask``: the human mask in the human branch's padded square (``R x R``);
- people (per frame, the visible ones whose head is in front of the camera and inside the
  image, at most one per DINOv2 cell, the nearest kept): their head cell and sub-cell offset
  (the detection targets), and camera-frame Anny parameters (rotations, phenotypes, root
  translation) with their head position.

:class:`PriorClips` indexes the clips of a folder of sequences (``gush3r synth`` output), or,
without a folder, generates its sequences on the fly the first time a clip of theirs is asked
for (into a cache folder, so later epochs read them back).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch
from torch import Tensor
from torch.utils.data import Dataset

from gush3r.camera import world_to_camera
from gush3r.data.augment import Look, PhotoAugment, apply_look, draw_look
from gush3r.data.lens import (
    Lens,
    LensAugment,
    LensWarp,
    corner_radius,
    distort,
    draw_lens,
    fit_lens,
    lens_warp,
    pixel_rays,
)
from gush3r.data.open import open_dataset
from gush3r.data.sequence import Sequence
from gush3r.data.transforms import resize_nearest
from gush3r.foundation.preprocess import prepare_frame

if TYPE_CHECKING:
    from gush3r.body.base import BodyModel

__all__ = ["ClipSpec", "PriorClips", "clip_length_at", "clip_targets", "collate_clips"]


@dataclass(frozen=True)
class ClipSpec:
    """What a clip holds and how it is drawn.

    Attributes:
        length: frames per clip (the most the curriculum asks for).
        max_stride: strides ``1..max_stride`` between the clip's frames, drawn per clip.
        start_every: a clip starts every this many frames of a sequence.
        image_size: the network image's long edge (the preset's).
        mhmr_res: the human branch's square input side (the model's ``mhmr_img_res``).
        dino_patch: the human branch's patch size (cells of the detection map).
        min_person_pixels: a person counts when at least this many of their pixels are in
            the network image.
        augment: the photometric augmentation's ranges (:mod:`gush3r.data.augment`; one look
            drawn per clip), None for the frames as rendered.
        lens: the lens distortion's ranges (:mod:`gush3r.data.lens`; one lens drawn per
            clip, the targets moved with the pixels), None for pinhole frames.
    """

    length: int = 8
    max_stride: int = 2
    start_every: int = 2
    image_size: int = 256
    mhmr_res: int = 224
    dino_patch: int = 14
    min_person_pixels: int = 40
    augment: PhotoAugment | None = None
    lens: LensAugment | None = None

    def __post_init__(self) -> None:
        for name in ("length", "max_stride", "start_every", "image_size", "mhmr_res",
                     "dino_patch"):
            if getattr(self, name) < 1:
                raise ValueError(f"ClipSpec.{name} = {getattr(self, name)}: must be >= 1")
        if self.mhmr_res % self.dino_patch:
            raise ValueError(f"ClipSpec.mhmr_res {self.mhmr_res} is not a multiple of "
                             f"dino_patch {self.dino_patch}")


def _backproject(depth: Tensor, K: Tensor) -> Tensor:
    """``(H, W)`` z-depth, ``(3, 3)`` K (pixel centres at +0.5) -> ``(H, W, 3)`` points."""
    H, W = depth.shape
    v, u = torch.meshgrid(torch.arange(H, dtype=K.dtype) + 0.5,
                          torch.arange(W, dtype=K.dtype) + 0.5, indexing="ij")
    x = (u - K[0, 2]) / K[0, 0]
    y = (v - K[1, 2]) / K[1, 1]
    z = depth.to(K.dtype)
    return torch.stack((x * z, y * z, z), -1)


def _mask_to_square(mask: Tensor, box: tuple[int, int, int, int], res: int) -> Tensor:
    """``(H, W)`` 0/1 mask of the network image -> ``(res, res)`` in the padded square."""
    left, top, w, h = box
    out = torch.zeros(res, res)
    out[top:top + h, left:left + w] = resize_nearest(mask.float(), w, h)
    return out


def _people(bodies, person_ids: list[int], body_model: BodyModel, K: Tensor, w2c: Tensor,
            instance: Tensor, size, spec: ClipSpec, lens: Lens | None = None
            ) -> dict[str, Tensor]:
    """One frame's visible people (see the module docstring): ``bodies`` its
    :class:`~gush3r.data.sequence.FrameBody` list, ``person_ids`` the sequence's; ``lens``
    moves their heads' pixels as it moved the image's."""
    from gush3r.stream.oracle import rigid_body_params

    H, W = size
    R, p = spec.mhmr_res, spec.dino_patch
    n = R // p
    m = max(H, W)
    pad = torch.tensor([(m - W) // 2, (m - H) // 2], dtype=torch.float64)
    head_j = body_model.joint_names.index("head")
    ids = list(person_ids)
    rows: list[tuple] = []
    for b in bodies:
        if not b.visible:
            continue
        slot = ids.index(b.person_id) + 1
        if int((instance == slot).sum()) < spec.min_person_pixels:
            continue
        with torch.no_grad():
            cam = rigid_body_params(body_model, b.params, w2c @ b.model_to_world.double())
            head = body_model.posed_joints(cam)[0, head_j].double()
        if head[2] < 0.1:
            continue
        xy = head[:2] / head[2]
        if lens is not None:
            xy = torch.from_numpy(distort(xy.numpy(), lens))
        uv = xy * torch.stack([K[0, 0], K[1, 1]]) + K[:2, 2]
        if not (0 <= uv[0] < W and 0 <= uv[1] < H):
            continue
        uv_m = (uv + pad) * (R / m)
        cell = torch.div(uv_m, p, rounding_mode="floor").clamp(0, n - 1)
        offset = uv_m / p - cell - 0.5
        rows.append((float(head[2]), int(cell[1]), int(cell[0]), offset, cam, head,
                     int(b.person_id)))
    rows.sort(key=lambda r: r[0])
    seen, kept = set(), []
    for r in rows:
        if (r[1], r[2]) not in seen:
            seen.add((r[1], r[2]))
            kept.append(r)
    kept.sort(key=lambda r: (r[1], r[2]))  # row-major, as detections come
    J = body_model.num_joints
    if not kept:
        z = torch.zeros
        return {"cell": z(0, 2, dtype=torch.int64), "offset": z(0, 2), "rotations": z(0, J, 3, 3),
                "shape": z(0, 6), "translation": z(0, 3), "head": z(0, 3),
                "person": z(0, dtype=torch.int64)}
    return {
        "cell": torch.tensor([[r[1], r[2]] for r in kept], dtype=torch.int64),
        "offset": torch.stack([r[3] for r in kept]).float(),
        "rotations": torch.cat([r[4].rotations for r in kept]).float(),
        "shape": torch.cat([r[4].shape for r in kept]).float(),
        "translation": torch.cat([r[4].translation for r in kept]).float(),
        "head": torch.stack([r[5] for r in kept]).float(),
        "person": torch.tensor([r[6] for r in kept], dtype=torch.int64),
    }


def clip_targets(seq: Sequence, frames: list[int], spec: ClipSpec, body_model: BodyModel,
                 look: Look | None = None, lens: Lens | None = None) -> dict:
    """The network inputs and targets of ``frames`` of ``seq`` (see the module docstring);
    ``look``: the clip's photometric look (:func:`~gush3r.data.augment.apply_look`, the
    images only: every target stays the truth); ``lens``: the clip's lens distortion
    (:func:`~gush3r.data.lens.lens_warp`: the image, depth and masks resampled, the points
    on the undistorted rays, the heads distorted; ``K`` is the pinhole part).

    Returns a dict: ``img (T, 3, H, W)`` and ``img_mhmr (T, 3, R, R)`` in [-1, 1];
    ``pts_self``, ``pts_world (T, H, W, 3)``; ``valid (T, H, W)`` bool; ``c2w (T, 4, 4)``;
    ``K (T, 3, 3)``; ``mask (T, R, R)``; ``people``: a list of ``T`` dicts with ``cell (k, 2)``
    (row, col), ``offset (k, 2)`` (x, y, in cells), ``rotations (k, J, 3, 3)``,
    ``shape (k, 6)``, ``translation (k, 3)``, ``head (k, 3)``, ``person (k,)`` (the sequence's
    person ids); ``source`` (path, frames).
    """
    out: dict[str, list] = {k: [] for k in ("img", "img_mhmr", "pts_self", "pts_world",
                                            "valid", "c2w", "K", "mask", "people")}
    w_first = None
    if lens is not None and lens.identity:
        lens = None
    # a clip's frames share their camera: the warp and the rays are made once per intrinsics
    warps: dict[tuple, LensWarp] = {}
    rays_of: dict[tuple, Tensor] = {}
    for t, i in enumerate(frames):
        fr = seq.frame(i)
        rgb, K0 = fr.rgb, fr.K.double()
        depth0 = torch.where(fr.depth_valid, fr.depth, torch.zeros_like(fr.depth))
        instance0 = fr.instance_mask
        if lens is not None:  # the optics come before the sensor's look
            H0, W0 = depth0.shape
            key = (tuple(K0.flatten().tolist()), H0, W0)
            if key not in warps:
                fitted = fit_lens(lens, corner_radius(K0.numpy(), W0, H0))
                warps[key] = lens_warp(K0.numpy(), W0, H0, fitted)
            warp = warps[key]
            rgb = torch.from_numpy(warp.image(rgb.numpy()))
            depth0 = torch.from_numpy(warp.nearest(depth0.numpy()))
            instance0 = torch.from_numpy(warp.nearest(instance0.numpy()))
            K0 = torch.from_numpy(warp.K_out)
        if look is not None:
            rgb = apply_look(rgb.numpy(), look, t)
        prep = prepare_frame(rgb, spec.image_size, spec.mhmr_res)
        H, W = prep.size
        crop = prep.crop
        K = crop.intrinsics(K0)
        depth = crop.apply(depth0)
        instance = crop.apply(instance0)
        c2w = fr.c2w.double()
        if w_first is None:
            w_first = world_to_camera(c2w)
        rel = w_first @ c2w
        if lens is None:
            pts = _backproject(depth, K)
        else:
            key = (tuple(K.flatten().tolist()), H, W)
            if key not in rays_of:
                xy = torch.from_numpy(pixel_rays(K.numpy(), W, H, warp.lens))
                rays_of[key] = torch.cat((xy, torch.ones_like(xy[..., :1])), -1)
            pts = rays_of[key] * depth[..., None].double()
        out["img"].append(prep.img[0])
        out["img_mhmr"].append(prep.img_mhmr[0])
        out["pts_self"].append(pts.float())
        out["pts_world"].append((pts @ rel[:3, :3].T + rel[:3, 3]).float())
        out["valid"].append(depth > 0)
        out["c2w"].append(rel.float())
        out["K"].append(K.float())
        out["mask"].append(_mask_to_square(instance > 0, prep.mhmr_box, spec.mhmr_res))
        out["people"].append(_people(fr.bodies, seq.meta.person_ids, body_model, K,
                                     world_to_camera(c2w), instance, (H, W), spec,
                                     None if lens is None else warp.lens))
    clip = {k: (torch.stack(v) if k != "people" else v) for k, v in out.items()}
    clip["source"] = (str(seq.path), list(frames))
    return clip


def collate_clips(samples: list[dict]) -> list[dict]:
    """Clips keep their own people, so a batch is the list of its clips."""
    return list(samples)


class PriorClips(Dataset):
    """The clips of a set of sequences (see the module docstring).

    Args:
        root: a folder of sequences (or one sequence), found by
            :func:`~gush3r.data.open.open_dataset`; None generates them (``generate``).
        spec: clip settings.
        generate: without ``root``: how many sequences to generate on the fly (train-split
            seeds ``0..generate-1``), each the first time one of its clips is read, into
            ``cache`` (kept: a later run or epoch reads them back).
        cache: where generated sequences go.
        frames, size, people: the generated sequences' length, ``(width, height)`` and
            people range.
        seed: seeds each clip's stride draw and, with ``spec.augment``, its look.
        body_model: the sequences' body model (default: :class:`~gush3r.body.AnnyBody`,
            built in each process on first use).
    """

    def __init__(self, root: str | Path | None, spec: ClipSpec | None = None, *,
                 generate: int = 0, cache: str | Path | None = None, frames: int = 32,
                 size: tuple[int, int] = (256, 192), people: tuple[int, int] = (1, 3),
                 seed: int = 0, body_model: BodyModel | None = None) -> None:
        self.spec = spec or ClipSpec()
        self.seed = seed
        self._body = body_model
        self._gen = None
        opened: list[Sequence] = []
        if root is not None:
            opened = open_dataset(root, "synth")
            for s in opened:
                if s.has_bodies and s.meta.body_model != "anny":
                    raise ValueError(f"{s.path}: bodies of {s.meta.body_model!r}; the prior "
                                     "trains on Anny bodies (gush3r synth sequences)")
            paths = [Path(s.path) for s in opened]
            lengths = [len(s) for s in opened]
        else:
            if generate < 1 or cache is None:
                raise ValueError("PriorClips: give a data folder, or generate >= 1 and a "
                                 "cache folder for sequences generated on the fly")
            from gush3r.data.synth import sequence_name, split_seed

            seeds = [split_seed("train", i) for i in range(generate)]
            paths = [Path(cache) / sequence_name(s) for s in seeds]
            lengths = [frames] * generate
            self._gen = {"seeds": seeds, "frames": frames, "size": size, "people": people}
        self.paths = paths
        L = self.spec.length
        self.index = [(k, s) for k, n in enumerate(lengths)
                      for s in range(0, max(n - L + 1, 0), self.spec.start_every)]
        if not self.index:
            raise ValueError(f"no sequence has {L} frames for a clip (lengths "
                             f"{sorted(set(lengths))})")
        self._open: dict[int, Sequence] = dict(enumerate(opened))

    def __len__(self) -> int:
        return len(self.index)

    def body_model(self) -> BodyModel:
        if self._body is None:
            from gush3r.body import AnnyBody

            self._body = AnnyBody()
        return self._body

    def _sequence(self, k: int) -> Sequence:
        seq = self._open.get(k)
        if seq is None:
            if self._gen is not None:
                from gush3r.data.synth import generate_sequence

                g = self._gen
                generate_sequence(self.paths[k], g["frames"], g["size"][0], g["size"][1],
                                  g["seeds"][k], people=g["people"], split="train",
                                  body=self.body_model())
            seq = Sequence(self.paths[k])
            if len(self._open) > 64:
                self._open.clear()
            self._open[k] = seq
        return seq

    def frames_of(self, i: int, num_frames: int) -> list[int]:
        """The frame indices of clip ``i`` (its stride drawn from ``seed`` and ``i``)."""
        _, start = self.index[i]
        L = self.spec.length
        room = (num_frames - 1 - start) // max(L - 1, 1)
        top = max(1, min(self.spec.max_stride, room))
        stride = 1 + int(np.random.default_rng([self.seed, i]).integers(top))
        return [start + t * stride for t in range(L)]

    def __getitem__(self, i: int) -> dict:
        if not 0 <= i < len(self.index):
            raise IndexError(f"clip {i} of {len(self.index)}")
        k, _ = self.index[i]
        seq = self._sequence(k)
        return clip_targets(seq, self.frames_of(i, len(seq)), self.spec, self.body_model(),
                            self.look_of(i), self.lens_of(i))

    def look_of(self, i: int) -> Look | None:
        """Clip ``i``'s photometric look (drawn from ``seed`` and ``i``; None without
        ``spec.augment``)."""
        if self.spec.augment is None:
            return None
        return draw_look(np.random.default_rng([self.seed, i, 0xA46]), self.spec.augment)

    def lens_of(self, i: int) -> Lens | None:
        """Clip ``i``'s lens (drawn from ``seed`` and ``i``; None without ``spec.lens``)."""
        if self.spec.lens is None:
            return None
        return draw_lens(np.random.default_rng([self.seed, i, 0x1E5]), self.spec.lens)


def clip_length_at(step: int, lo: int, hi: int, ramp: int) -> int:
    """The curriculum: ``lo`` frames at step 0, rising linearly to ``hi`` at ``ramp``."""
    if ramp <= 0 or step >= ramp:
        return hi
    return lo + int(math.floor((hi - lo + 1) * step / ramp))

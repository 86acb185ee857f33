"""Test-time refinement of a reconstruction on its own input frames (issue [refine]).

The feed-forward result is only as good as the prior and the decoders. :func:`refine`
optimises it photometrically on the frames it was made from, for a time budget, with the
differentiable rasterizer (3DGS's recipe, from the feed-forward initialisation instead of
SfM points):

- **the scene** Gaussians (means, log-scales, quaternions, opacity logits, SH), trained on
  every pixel but the people's: the prior's human mask of the frame (kept by the stream in
  each :class:`~gush3r.stream.reconstruction.FrameRecord`) united with the rendered silhouette
  of the reconstruction's own people, dilated by ``mask_dilate`` pixels;
- **each track's canonical Gaussians** (SH, opacity, scales, rotations and small offsets from
  their vertices, at most ``max_offset`` metres), skinned per frame as the stream poses them,
  trained on a crop around the people rendered over the (fixed) scene, so the scene in front
  of a person occludes it, with a silhouette term against the mask;
- optionally (``cameras=True``) a per-frame SE(3) correction of each camera (the first frame
  used is the anchor) and of each person's camera-frame translation.

The loss is 3DGS's ``(1 - lambda) L1 + lambda D-SSIM`` (``lambda = 0.2``). Adam with
per-attribute learning rates (3DGS's, the means' scaled by the scene's extent); adaptive
density control in 3DGS's form (every ``densify_every`` steps: clone small and split large
Gaussians whose mean view-space gradient exceeds ``densify_grad``, prune nearly transparent
ones and ones grown larger than ``prune_screen`` of the image), never past ``max_gaussians``.

One frame per step, in a fresh random order every pass over the frames. It stops at the time
budget, after ``max_steps``, or when a pass's mean loss has not improved for ``patience``
passes. Ctrl-C stops it too: the state kept is the latest one, or the end of the best pass
when the pass in progress is doing more than 1 % worse than the best pass on the same frames
(the same rule as any stop), and nothing is written until the caller saves.

Frames come from a :class:`RefineFrames` (``image(t)``, read when a step needs it):
:class:`TensorFrames` (in memory: a few frames, tests, the evaluation) or :class:`DiskFrames`
(the network images kept in a temporary folder as raw arrays: random access, memory flat in
the number of frames; ``gush3r refine`` and ``reconstruct --refine`` build one from the
recorded source).
"""

from __future__ import annotations

import json
import math
import random
import shutil
import tempfile
import time
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Protocol

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from gush3r.body.skinning import closest_rotation, pose_gaussians
from gush3r.camera import Camera, world_to_camera
from gush3r.data.transforms import crop_intrinsics, resize_image
from gush3r.gaussians import Gaussians
from gush3r.image_metrics import dilate_mask, mask_box, ssim
from gush3r.image_metrics import psnr as psnr_of
from gush3r.render import rasterize
from gush3r.rotation import normalize_quat, quat_multiply, quat_to_rotmat, rotmat_to_quat
from gush3r.stream.reconstruction import (
    FrameHuman,
    FrameRecord,
    Reconstruction,
    pack_mask,
    unpack_mask,
)

__all__ = ["DiskFrames", "RefineConfig", "RefineFrames", "RefineReport", "RefinedState",
           "TensorFrames", "next_step_fits", "photometric_loss", "refine", "refined_label",
           "run_refinement", "scene_extent", "se3_exp", "working_camera"]


@dataclass(frozen=True)
class RefineConfig:
    """Settings of :func:`refine`.

    Attributes:
        seconds: the time budget: the wall clock of the optimisation with its set-up (the
            before/after probe renders are outside it). A step is started only when the
            steps so far (the first: three probe renders) say it ends inside the budget.
        max_steps: stop after this many steps too (None: no limit).
        patience: stop when this many passes over the frames in a row did not lower the
            best pass's mean loss by 0.1 % (at least ``min_steps`` steps are run).
        min_steps: steps before the plateau rule may stop.
        frames: use at most this many frames, evenly spaced (None: all).
        working_size: the long side (pixels) of the images the refinement renders and
            compares: frames larger than that are shrunk (antialiased; their masks by area,
            their cameras' intrinsics by the same factor) and the result is the same 3D
            Gaussians, rendered at any size after. None: the frames' own size. A step costs
            about the pixels it renders, so a 1080p frame refines 4-8x slower than at 512.
        cameras: also refine a per-frame SE(3) correction of the cameras and each
            person's translation (``--refine-cameras``).
        people: refine the people's canonical Gaussians.
        scene: refine the scene Gaussians.
        lambda_dssim: weight of D-SSIM against L1 (3DGS's 0.2).
        w_silhouette: weight of the people's silhouette term (binary cross-entropy).
        mask_dilate: pixels the human mask grows by before the scene's loss leaves it out.
        crop_pad: pixels around the people's box in their crop render.
        lr_means: the means' learning rate per unit of scene extent (3DGS's 1.6e-4); its
            decay to ``lr_means_final`` follows 3DGS's exponential schedule over
            ``lr_means_steps`` steps.
        lr_sh_dc, lr_sh_rest, lr_opacity, lr_scales, lr_quats: 3DGS's (2.5e-3, 2.5e-3 / 20,
            0.05, 5e-3, 1e-3), also for the people's Gaussians.
        sh_rest_from: the view-dependent SH bands are trained from this step on (3DGS starts
            at degree 0 and adds a band every 1,000 steps; the bands the decoders gave are
            kept and rendered until then). Few views of one place from nearly one direction
            fit their differences with these bands, which held-out views then show wrong.
        lr_offsets: the people's offsets (metres per step); max_offset bounds them (tanh).
        lr_camera_rotation (radians) / lr_camera_translation (per unit of extent) /
            lr_person_translation (metres): the corrections' (with ``cameras``).
        densify_every, densify_from: adaptive density control every so many steps, from
            that step on (0: never).
        densify_grad: the mean view-space (NDC) gradient of a Gaussian's mean above which
            it is cloned or split (3DGS's 2e-4).
        percent_dense: a Gaussian larger than this fraction of the extent is split, a
            smaller one cloned (3DGS's 0.01).
        densify_max_growth: at most this fraction of the Gaussians added at one densify.
        prune_opacity: opacity below which a Gaussian is pruned (3DGS's 0.005).
        prune_screen: a Gaussian whose 3-sigma screen radius exceeded this fraction of the
            image's long side is pruned (3DGS's 20 px of about 1,000).
        max_gaussians: the scene's Gaussians never exceed this (memory stays flat).
        background: the colour behind the Gaussians (the stream's renders use black).
        seed: the frames' order and the split samples.
    """

    seconds: float = 60.0
    max_steps: int | None = None
    patience: int = 20
    min_steps: int = 50
    frames: int | None = None
    working_size: int | None = 512
    cameras: bool = False
    people: bool = True
    scene: bool = True
    lambda_dssim: float = 0.2
    w_silhouette: float = 0.1
    mask_dilate: int = 4
    crop_pad: int = 8
    lr_means: float = 1.6e-4
    lr_means_final: float = 1.6e-6
    lr_means_steps: int = 30_000
    lr_sh_dc: float = 2.5e-3
    lr_sh_rest: float = 2.5e-3 / 20
    lr_opacity: float = 0.05
    lr_scales: float = 5e-3
    lr_quats: float = 1e-3
    sh_rest_from: int = 1000
    lr_offsets: float = 1e-4
    max_offset: float = 0.03
    lr_camera_rotation: float = 2e-4
    lr_camera_translation: float = 2e-4
    lr_person_translation: float = 2e-3
    densify_every: int = 100
    densify_from: int = 100
    densify_grad: float = 2e-4
    percent_dense: float = 0.01
    densify_max_growth: float = 0.2
    prune_opacity: float = 0.005
    prune_screen: float = 0.1
    max_gaussians: int = 3_000_000
    background: tuple[float, float, float] = (0.0, 0.0, 0.0)
    seed: int = 0

    def __post_init__(self) -> None:
        if not self.seconds > 0:
            raise ValueError(f"refine: seconds must be > 0, got {self.seconds}")
        if self.max_steps is not None and self.max_steps < 1:
            raise ValueError(f"refine: max_steps must be >= 1, got {self.max_steps}")
        if self.frames is not None and self.frames < 1:
            raise ValueError(f"refine: frames must be >= 1, got {self.frames}")
        if self.working_size is not None and self.working_size < 16:
            raise ValueError(f"refine: working_size must be >= 16 pixels (the long side), got "
                             f"{self.working_size}")
        if self.max_gaussians < 1:
            raise ValueError(f"refine: max_gaussians must be >= 1, got {self.max_gaussians}")
        if not (self.scene or self.people or self.cameras):
            raise ValueError("refine: nothing to refine (scene, people and cameras all off)")
        if not 0 <= self.lambda_dssim <= 1:
            raise ValueError(f"refine: lambda_dssim must be in [0, 1], got {self.lambda_dssim}")


# -- frames -------------------------------------------------------------------------------------
class RefineFrames(Protocol):
    """The frames a refinement reads: ``image(t)`` is frame ``t``'s network image ``(H, W,
    3)`` float32 in [0, 1] at its camera's size; ``frames()`` the indices it has."""

    def frames(self) -> list[int]: ...

    def image(self, t: int) -> Tensor: ...


class TensorFrames:
    """Frames held in memory: ``{frame index: (H, W, 3) image in [0, 1]}``."""

    def __init__(self, images: dict[int, Tensor]) -> None:
        self._images = {int(t): im.detach().float().cpu() for t, im in images.items()}

    def frames(self) -> list[int]:
        return sorted(self._images)

    def image(self, t: int) -> Tensor:
        try:
            return self._images[t]
        except KeyError:
            raise KeyError(f"refine: no image for frame {t} (have "
                           f"{len(self._images)} frames)") from None


class DiskFrames:
    """Frames kept as uint8 arrays in a temporary folder (removed by :meth:`close`, or at
    the end of a ``with`` block): random access without holding the frames in memory."""

    def __init__(self, folder: str | Path | None = None) -> None:
        self._own = folder is None
        self.folder = Path(tempfile.mkdtemp(prefix="gush3r-refine-")) if folder is None \
            else Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self._have: set[int] = set()

    @classmethod
    def from_images(cls, images: Iterable[tuple[int, Tensor]],
                    folder: str | Path | None = None) -> DiskFrames:
        """Store ``(t, (H, W, 3) image in [0, 1])`` pairs (read once, one at a time)."""
        out = cls(folder)
        try:
            for t, im in images:
                out.add(t, im)
        except BaseException:
            out.close()
            raise
        return out

    def add(self, t: int, image: Tensor) -> None:
        arr = (image.detach().float().clamp(0, 1) * 255 + 0.5).to(torch.uint8).cpu().numpy()
        np.save(self.folder / f"{int(t):06d}.npy", arr)
        self._have.add(int(t))

    def frames(self) -> list[int]:
        return sorted(self._have)

    def image(self, t: int) -> Tensor:
        if t not in self._have:
            raise KeyError(f"refine: no image for frame {t} in {self.folder}")
        arr = np.load(self.folder / f"{t:06d}.npy")
        return torch.from_numpy(arr).float() / 255.0

    def close(self) -> None:
        if self._own:
            shutil.rmtree(self.folder, ignore_errors=True)
        self._have.clear()

    def __enter__(self) -> DiskFrames:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# -- results ------------------------------------------------------------------------------------
@dataclass
class RefinedState:
    """A refinement's state in the reconstruction's terms: the scene, per track the canonical
    Gaussians and their ``(V, 3)`` offsets, and the frame records whose cameras or people
    moved (only with ``cameras``)."""

    scene: Gaussians
    tracks: dict[int, tuple[Gaussians, Tensor]]
    frames: dict[int, FrameRecord]


@dataclass
class RefineReport:
    """What :func:`refine` did (``summary.json``'s ``refine`` block, the manifest's
    ``refined``). ``size``: the working size ``[W, H]`` it rendered at. ``psnr_before`` /
    ``psnr_after``: the mean PSNR (dB) of the full frame (scene and people, one render, at
    the working size) over the ``probe`` frames, before and after; ``curve``:
    ``[step, seconds, loss, psnr of that step's frame, scene Gaussians]`` rows."""

    steps: int = 0
    seconds: float = 0.0
    stopped: str = ""
    frames: int = 0
    size: list[int] = field(default_factory=list)
    probe: list[int] = field(default_factory=list)
    psnr_before: float = math.nan
    psnr_after: float = math.nan
    gaussians_before: int = 0
    gaussians_after: int = 0
    densified: dict = field(default_factory=lambda: {"cloned": 0, "split": 0, "pruned": 0})
    kept: str = "latest"
    cameras: bool = False
    settings: dict = field(default_factory=dict)
    wall_seconds: float = 0.0
    curve: list[list[float]] = field(default_factory=list)

    def to_json(self, curve_rows: int | None = None) -> dict:
        """The report as JSON types. ``curve_rows``: keep every k-th curve row, k =
        ``len(curve) // curve_rows`` (at least 1; summary.json's ``refine`` block keeps about
        200); 0 leaves the curve out (the manifest, the evaluation); None keeps it all."""
        d = asdict(self)
        if curve_rows == 0:
            del d["curve"]
        elif curve_rows is not None:
            d["curve"] = self.curve[::max(len(self.curve) // curve_rows, 1)]
        for k in ("psnr_before", "psnr_after"):
            d[k] = None if math.isnan(d[k]) else d[k]
        return d


# -- numerics -----------------------------------------------------------------------------------
def photometric_loss(pred: Tensor, target: Tensor, mask: Tensor | None = None,
                     lambda_dssim: float = 0.2) -> Tensor:
    """3DGS's ``(1 - lambda) L1 + lambda (1 - SSIM)`` of ``(H, W, 3)`` images, both terms
    averaged over ``mask``'s pixels (``(H, W)`` bool; None: all); 0 for an empty mask."""
    if mask is not None and not bool(mask.any()):
        return pred.sum() * 0.0
    diff = (pred - target).abs().mean(-1)
    l1 = diff.mean() if mask is None else diff[mask].mean()
    if lambda_dssim == 0:
        return l1
    s = ssim(pred, target, mask)
    return (1 - lambda_dssim) * l1 + lambda_dssim * (1 - s)


def se3_exp(xi: Tensor) -> Tensor:
    """The ``(4, 4)`` rigid transform ``exp([omega]x, v)`` of a twist ``(6,)`` = ``(omega,
    v)`` (the matrix exponential of the se(3) generator: exact, differentiable)."""
    w, v = xi[:3], xi[3:]
    z = xi.new_zeros(())
    gen = torch.stack([
        torch.stack([z, -w[2], w[1], v[0]]),
        torch.stack([w[2], z, -w[0], v[1]]),
        torch.stack([-w[1], w[0], z, v[2]]),
        torch.stack([z, z, z, z]),
    ])
    return torch.linalg.matrix_exp(gen)


def _move(g: Gaussians, A: Tensor) -> Gaussians:
    """Gaussians moved by the rigid ``A`` (4, 4) (means and rotations; SH bands not rotated:
    the corrections are small), differentiable w.r.t. both: ``Gaussians.transform(A,
    rotate_sh=False)`` without its copies of the opacities and every SH coefficient (this
    runs every step on the whole scene)."""
    A = A.to(g.means)
    R, t = A[:3, :3], A[:3, 3]
    return g.replace(means=g.means @ R.T + t,
                     quats=normalize_quat(quat_multiply(rotmat_to_quat(R)[None], g.quats)))


def working_camera(camera: Camera, working_size: int | None) -> Camera:
    """``camera`` (float32) for its frame shrunk to a long side of ``working_size`` pixels
    (:meth:`Camera.scaled`: sizes rounded half up, ``K`` by the exact ratios); as it is when
    ``working_size`` is None or the frame is no larger. What the refinement renders through
    (:attr:`RefineConfig.working_size`)."""
    c = Camera(camera.K.float(), camera.c2w.float(), camera.width, camera.height)
    long = max(c.width, c.height)
    if working_size is None or long <= working_size:
        return c
    return c.scaled(working_size / long)


def _crop_camera(cam: Camera, box: tuple[int, int, int, int]) -> Camera:
    x0, y0, x1, y1 = box
    return Camera(crop_intrinsics(cam.K, x0, y0), cam.c2w, x1 - x0, y1 - y0)


def _box(mask: Tensor, uv: Tensor | None, width: int, height: int, pad: int
         ) -> tuple[int, int, int, int] | None:
    """The pixel box (half-open) around ``mask``'s pixels and the points ``uv`` (N, 2) that
    fall in the image, grown by ``pad``, clipped to it; None when both are empty."""
    xs, ys = [], []
    mb = mask_box(mask)
    if mb is not None:
        xs += [mb[0], mb[2]]
        ys += [mb[1], mb[3]]
    if uv is not None and uv.numel():
        inside = (uv[:, 0] >= 0) & (uv[:, 0] < width) & (uv[:, 1] >= 0) & (uv[:, 1] < height)
        if bool(inside.any()):
            p = uv[inside]
            xs += [int(p[:, 0].min()), int(p[:, 0].max()) + 1]
            ys += [int(p[:, 1].min()), int(p[:, 1].max()) + 1]
    if not xs:
        return None
    x0, x1 = max(min(xs) - pad, 0), min(max(xs) + pad, width)
    y0, y1 = max(min(ys) - pad, 0), min(max(ys) + pad, height)
    if x1 - x0 < 2 or y1 - y0 < 2:
        return None
    return x0, y0, x1, y1


# -- the scene's parameters ---------------------------------------------------------------------
class _Adam:
    """Adam over a dict of leaf tensors whose rows can be gathered and appended (adaptive
    density control changes the Gaussians' count; the moments follow their rows; new rows
    start at zero moments, as in 3DGS)."""

    def __init__(self, params: dict[str, Tensor], lrs: dict[str, float],
                 betas: tuple[float, float] = (0.9, 0.999), eps: float = 1e-15) -> None:
        self.params, self.lrs, self.betas, self.eps = params, dict(lrs), betas, eps
        self.m = {k: torch.zeros_like(p) for k, p in params.items()}
        self.v = {k: torch.zeros_like(p) for k, p in params.items()}
        self.t = 0

    @torch.no_grad()
    def step(self) -> None:
        self.t += 1
        b1, b2 = self.betas
        c1, c2 = 1 - b1 ** self.t, 1 - b2 ** self.t
        for k, p in self.params.items():
            g = p.grad
            lr = self.lrs.get(k, 0.0)
            if g is None or lr == 0:
                continue
            m, v = self.m[k], self.v[k]
            m.mul_(b1).add_(g, alpha=1 - b1)
            v.mul_(b2).addcmul_(g, g, value=1 - b2)
            p.addcdiv_(m, (v / c2).sqrt_().add_(self.eps), value=-lr / c1)

    def zero_grad(self) -> None:
        for p in self.params.values():
            p.grad = None

    @torch.no_grad()
    def rebuild(self, index: Tensor, new: dict[str, Tensor] | None = None) -> None:
        """Keep rows ``index`` (long) of every parameter and its moments, then append
        ``new`` rows (zero moments)."""
        for k in list(self.params):
            p = self.params[k][index]
            m, v = self.m[k][index], self.v[k][index]
            if new is not None:
                p = torch.cat([p, new[k].to(p)])
                m = torch.cat([m, torch.zeros_like(new[k])])
                v = torch.cat([v, torch.zeros_like(new[k])])
            self.params[k] = p.contiguous().requires_grad_(True)
            self.m[k], self.v[k] = m.contiguous(), v.contiguous()


def _raw(g: Gaussians) -> dict[str, Tensor]:
    """The unconstrained parameters of Gaussians (what Adam moves)."""
    g = g.detach().to(dtype=torch.float32)
    return {"means": g.means.clone(), "log_scales": g.scales.clamp(min=1e-8).log(),
            "quats": normalize_quat(g.quats).clone(),
            "opacity_logits": torch.logit(g.opacities.clamp(1e-4, 1 - 1e-4)),
            "sh_dc": g.sh[:, :1].clone(), "sh_rest": g.sh[:, 1:].clone()}


def _activated(p: dict[str, Tensor]) -> Gaussians:
    return Gaussians(means=p["means"], quats=p["quats"], scales=p["log_scales"].exp(),
                     opacities=torch.sigmoid(p["opacity_logits"]),
                     sh=torch.cat([p["sh_dc"], p["sh_rest"]], 1))


def _lrs(cfg: RefineConfig, extent: float) -> dict[str, float]:
    return {"means": cfg.lr_means * extent, "log_scales": cfg.lr_scales,
            "quats": cfg.lr_quats, "opacity_logits": cfg.lr_opacity,
            "sh_dc": cfg.lr_sh_dc, "sh_rest": cfg.lr_sh_rest}


def scene_extent(cameras: list[Camera], means: Tensor) -> float:
    """3DGS's extent: 1.1 x the largest distance of a camera centre from their mean, at
    least a tenth of the scene's median depth from the first camera (a video's camera may
    barely move)."""
    c = torch.stack([cam.c2w[:3, 3].double() for cam in cameras])
    radius = float((c - c.mean(0)).norm(dim=-1).max()) * 1.1
    if means.numel():
        _, z = cameras[0].to(dtype=torch.float64).project(means.detach().double())
        z = z[z > 0]
        if z.numel():
            radius = max(radius, 0.1 * float(z.median()))
    return max(radius, 1e-3)


# -- the refinement -----------------------------------------------------------------------------
class _Refiner:
    """One refinement's state (see :func:`refine`)."""

    def __init__(self, rec: Reconstruction, frames: RefineFrames, cfg: RefineConfig) -> None:
        self.rec, self.source, self.cfg = rec, frames, cfg
        have = set(frames.frames())
        used = [t for t in range(len(rec)) if t in have]
        if not used:
            raise ValueError(f"refine: none of the reconstruction's {len(rec)} frames has an "
                             "image")
        if cfg.frames is not None and len(used) > cfg.frames:
            n = cfg.frames
            used = [used[round(k * (len(used) - 1) / max(n - 1, 1))] for k in range(n)]
            used = sorted(set(used))
        self.used = used
        self.records = {t: rec.frame(t) for t in used}
        self._check_image(used[0], frames.image(used[0]))
        self.bg = torch.tensor(cfg.background, dtype=torch.float32)
        scene0 = rec.scene_gaussians().detach().to("cpu", torch.float32)
        self.sh_degree = rec.sh_degree
        cams = [self.records[t].camera for t in used]
        self.extent = scene_extent(cams, scene0.means)
        self.scene = _Adam(_raw(scene0), _lrs(cfg, self.extent) if cfg.scene else {})
        for p in self.scene.params.values():
            p.requires_grad_(cfg.scene)
        # people: per track raw canonical parameters + offsets
        self.track_ids = sorted({h.track_id for t in used for h in self.records[t].humans})
        self.people_params: dict[int, dict[str, Tensor]] = {}
        groups = []
        for tid in self.track_ids:
            raw = _raw(rec.canonical(tid).detach().to("cpu"))
            raw.pop("means")
            off0 = rec.offsets(tid)
            n = raw["quats"].shape[0]
            off = torch.zeros(n, 3) if off0 is None else \
                torch.atanh((off0.float() / cfg.max_offset).clamp(-0.999, 0.999))
            raw["offsets"] = off
            for p in raw.values():
                p.requires_grad_(cfg.people)
            self.people_params[tid] = raw
            if cfg.people:
                lr = _lrs(cfg, self.extent)
                lr["offsets"] = cfg.lr_offsets / cfg.max_offset
                groups += [{"params": [raw[k]], "lr": lr[k], "name": k} for k in raw]
        # cameras and people's translations
        self.xi = torch.zeros(len(used), 6, requires_grad=cfg.cameras)
        self.dt = {(t, h.track_id): torch.zeros(3, requires_grad=cfg.cameras)
                   for t in used for h in self.records[t].humans}
        if cfg.cameras:
            scale = torch.tensor([cfg.lr_camera_rotation] * 3
                                 + [cfg.lr_camera_translation * self.extent] * 3)
            self._xi_scale = scale
            groups.append({"params": [self.xi], "lr": 1.0})
            if self.dt:
                groups.append({"params": list(self.dt.values()),
                               "lr": cfg.lr_person_translation})
        self.others = torch.optim.Adam(groups, eps=1e-15) if groups else None
        self._index = {t: i for i, t in enumerate(used)}
        self._masks: dict[int, tuple[np.ndarray, np.ndarray]] = {}  # packed (mask, dilated)
        self._init_people = {tid: {k: v.detach().clone() for k, v in p.items()}
                             for tid, p in self.people_params.items()}
        self._transforms: dict[tuple[int, int], tuple[Tensor, Tensor]] = {}
        n0 = self.scene.params["means"].shape[0]
        self.grad_acc = torch.zeros(n0)
        self.grad_cnt = torch.zeros(n0)
        self.max_radius = torch.zeros(n0)
        self.densified = {"cloned": 0, "split": 0, "pruned": 0}
        self.gen = torch.Generator().manual_seed(cfg.seed)

    # -- pieces of a step ---------------------------------------------------------------------
    def set_sh_rest(self, on: bool) -> None:
        """Train the view-dependent SH bands (scene and people) or hold them."""
        lr = self.cfg.lr_sh_rest if on else 0.0
        if self.cfg.scene:
            self.scene.lrs["sh_rest"] = lr
        if self.others is not None:
            for g in self.others.param_groups:
                if g.get("name") == "sh_rest":
                    g["lr"] = lr

    def _check_image(self, t: int, im: Tensor) -> Tensor:
        c = self.records[t].camera
        if tuple(im.shape) != (c.height, c.width, 3):
            raise ValueError(f"refine: frame {t}'s image is {tuple(im.shape)}, its camera "
                             f"{c.height}x{c.width}x3")
        return im

    def camera(self, t: int) -> Camera:
        """Frame ``t``'s recorded camera at the working size."""
        return working_camera(self.records[t].camera, self.cfg.working_size)

    def image(self, t: int) -> Tensor:
        """Frame ``t``'s image ``(h, w, 3)`` at the working size (antialiased)."""
        im = self._check_image(t, self.source.image(t))
        c = self.camera(t)
        if tuple(im.shape[:2]) == (c.height, c.width):
            return im
        small = resize_image(im.permute(2, 0, 1), c.width, c.height)
        return small.permute(1, 2, 0).clamp(0, 1).contiguous()

    def correction(self, t: int) -> Tensor | None:
        """``E_t`` (the camera moves to ``c2w E_t``), None for the anchor or without
        ``cameras``."""
        i = self._index[t]
        if not self.cfg.cameras or i == 0:
            return None
        return se3_exp(self.xi[i] * self._xi_scale)

    def _people_transforms(self, t: int, h: FrameHuman) -> tuple[Tensor, Tensor, Tensor]:
        """The canonical vertices of the person's shape ``(V, 3)``, the per-vertex transforms
        to the world of the frame's recorded camera ``(V, 4, 4)`` and their closest rotations
        as quaternions ``(V, 4)`` (:func:`~gush3r.body.skinning.skin_gaussians`'s; fixed, so
        computed once per frame and person, the last 64 kept)."""
        key = (t, h.track_id)
        got = self._transforms.get(key)
        if got is None:
            bm = self.rec.body_model
            with torch.no_grad():
                canon = bm.canonical(h.body.shape, h.body.expression).vertices[0].float()
                T = bm(h.body).vertex_transforms[0].float()
                W = self.records[t].camera.c2w.float() @ T
                q = rotmat_to_quat(closest_rotation(W[:, :3, :3]))
            got = (canon, W, q)
            if len(self._transforms) >= 64:
                self._transforms.pop(next(iter(self._transforms)))
            self._transforms[key] = got
        return got

    def person(self, t: int, h: FrameHuman, params: dict[str, Tensor] | None = None
               ) -> Gaussians:
        """Track ``h``'s Gaussians posed at frame ``t`` in the world of the frame's recorded
        camera (with its translation correction): the stream's posing
        (:func:`~gush3r.body.skinning.pose_gaussians`) with the offsets."""
        p = self.people_params[h.track_id] if params is None else params
        canon, W, q = self._people_transforms(t, h)
        x = canon + self.cfg.max_offset * torch.tanh(p["offsets"])
        means = (W[:, :3, :3] @ x[..., None])[..., 0] + W[:, :3, 3]
        if self.cfg.cameras:
            R = self.records[t].camera.c2w[:3, :3].float()
            means = means + R @ self.dt[(t, h.track_id)]
        return Gaussians(means=means, quats=normalize_quat(quat_multiply(q, p["quats"])),
                         scales=p["log_scales"].exp(),
                         opacities=torch.sigmoid(p["opacity_logits"]),
                         sh=torch.cat([p["sh_dc"], p["sh_rest"]], 1))

    def masks(self, t: int) -> tuple[Tensor, Tensor]:
        """Frame ``t``'s human mask (the prior's, united with the rendered silhouette of the
        reconstruction's people before refinement) and its dilation, ``(H, W)`` bool each."""
        got = self._masks.get(t)
        r = self.records[t]
        cam = self.camera(t)
        W, H = cam.width, cam.height
        if got is None:
            m = r.mask()
            if m is None:
                m = torch.zeros(H, W, dtype=torch.bool)
            elif tuple(m.shape) != (H, W):  # at the working size: a pixel half covered
                m = F.interpolate(m.float()[None, None], size=(H, W), mode="area")[0, 0] >= 0.5
            else:
                m = m.clone()
            if r.humans:
                with torch.no_grad():
                    people = Gaussians.cat([self.person(t, h, self._init_people[h.track_id])
                                            for h in r.humans])
                    a = rasterize(people, cam, mode="alpha", sh_degree=0,
                                  check_inputs=False).alpha
                m |= a > 0.5
            md = dilate_mask(m, self.cfg.mask_dilate)
            got = (pack_mask(m), pack_mask(md))
            self._masks[t] = got
        return unpack_mask(got[0], W, H), unpack_mask(got[1], W, H)

    def scene_gaussians(self, t: int | None = None) -> Gaussians:
        """The scene as frame ``t``'s recorded camera sees it through its correction."""
        g = _activated(self.scene.params)
        E = None if t is None else self.correction(t)
        if E is not None:
            c2w = self.records[t].camera.c2w.float()
            g = _move(g, c2w @ torch.linalg.inv(E) @ world_to_camera(c2w))
        return g

    # -- one step -----------------------------------------------------------------------------
    def step(self, t: int) -> tuple[float, float]:
        """One optimisation step on frame ``t``; returns its loss and PSNR."""
        cfg = self.cfg
        cam = self.camera(t)
        target = self.image(t)
        M, Md = self.masks(t)
        G = self.scene_gaussians(t)
        S = rasterize(G, cam, background=self.bg, mode="rgb", sh_degree=self.sh_degree,
                      check_inputs=False)
        loss = photometric_loss(S.rgb, target, ~Md, cfg.lambda_dssim) \
            if cfg.scene or cfg.cameras else S.rgb.sum() * 0.0
        shown = S.rgb.detach().clone()
        Gd = G.detach()
        humans = self.records[t].humans
        z = uvs = None  # the scene's depths and pixels in this view, once (crop, statistics)
        if cfg.scene or humans:
            with torch.no_grad():
                uvs, z = cam.project(Gd.means)
        if humans:
            people = [self.person(t, h) for h in humans]
            P = Gaussians.cat(people)
            with torch.no_grad():
                uv, zp = cam.project(P.means.detach())
            box = _box(M, uv[zp > 0], cam.width, cam.height, cfg.crop_pad)
            if box is not None:
                x0, y0, x1, y1 = box
                cc = _crop_camera(cam, box)
                with torch.no_grad():
                    rad = 3 * Gd.scales.max(-1).values * float(cam.K[0, 0]) / z.clamp(min=1e-6)
                    near = (z > 0.01) & (uvs[:, 0] + rad >= x0) & (uvs[:, 0] - rad < x1) \
                        & (uvs[:, 1] + rad >= y0) & (uvs[:, 1] - rad < y1)
                both = Gaussians.cat([Gd[near], P])
                out = rasterize(both, cc, background=self.bg, mode="rgb",
                                sh_degree=self.sh_degree, check_inputs=False)
                crop = target[y0:y1, x0:x1]
                loss = loss + photometric_loss(out.rgb, crop, None, cfg.lambda_dssim)
                if cfg.w_silhouette > 0 and cfg.people:
                    a = rasterize(P, cc, mode="alpha", sh_degree=0, check_inputs=False).alpha
                    m = M[y0:y1, x0:x1].float()
                    ac = a.clamp(1e-4, 1 - 1e-4)
                    bce = -(m * ac.log() + (1 - m) * (1 - ac).log()).mean()
                    loss = loss + cfg.w_silhouette * bce
                shown[y0:y1, x0:x1] = out.rgb.detach()
        if loss.requires_grad:  # (nothing to learn from a frame without people, people only)
            loss.backward()
        if cfg.scene:
            self._densify_stats(cam, Gd, z)
        self.scene.step()
        self.scene.zero_grad()
        if self.others is not None:
            self.others.step()
            self.others.zero_grad()
        with torch.no_grad():
            self.scene.params["quats"].copy_(normalize_quat(self.scene.params["quats"]))
        return float(loss.detach()), float(psnr_of(shown.clamp(0, 1), target))

    @torch.no_grad()
    def _densify_stats(self, cam: Camera, G: Gaussians, z: Tensor) -> None:
        """Accumulate each Gaussian's view-space gradient and screen radius (``z``: the
        depths of ``G``, the scene as this step rendered it)."""
        g = self.scene.params["means"].grad
        if g is None:
            return
        f = float(cam.K[0, 0])
        norm = g.norm(dim=-1) * z.clamp(min=1e-6) / f * (cam.width / 2)
        seen = norm > 0
        self.grad_acc += torch.where(seen, norm, torch.zeros_like(norm))
        self.grad_cnt += seen.float()
        r = 3 * G.scales.detach().max(-1).values * f / z.clamp(min=1e-6)
        self.max_radius = torch.maximum(self.max_radius,
                                        torch.where(seen, r, torch.zeros_like(r)))

    @torch.no_grad()
    def densify(self, long_side: int) -> None:
        """3DGS's adaptive density control, bounded by ``max_gaussians``."""
        cfg, p = self.cfg, self.scene.params
        n = p["means"].shape[0]
        avg = self.grad_acc / self.grad_cnt.clamp(min=1)
        big = p["log_scales"].exp().max(-1).values > cfg.percent_dense * self.extent
        cand = avg >= cfg.densify_grad
        room = max(min(cfg.max_gaussians - n, int(cfg.densify_max_growth * n)), 0)
        # a split adds one (two replace one), a clone one
        idx = torch.nonzero(cand, as_tuple=True)[0]
        if idx.numel() > room:
            idx = idx[torch.topk(avg[idx], room).indices] if room else idx[:0]
        split_idx, clone_idx = idx[big[idx]], idx[~big[idx]]
        new = {k: [v[clone_idx]] for k, v in p.items()}
        if split_idx.numel():
            s = p["log_scales"][split_idx].exp()
            R = quat_to_rotmat(normalize_quat(p["quats"][split_idx]))
            for _ in range(2):
                eps = torch.randn(split_idx.numel(), 3, generator=self.gen) * s
                new["means"].append(p["means"][split_idx] + (R @ eps[..., None])[..., 0])
                new["log_scales"].append((s / 1.6).log())
                for k in ("quats", "opacity_logits", "sh_dc", "sh_rest"):
                    new[k].append(p[k][split_idx])
        new = {k: torch.cat(v) for k, v in new.items()}
        opac = torch.sigmoid(p["opacity_logits"])
        prune = (opac < cfg.prune_opacity) | (self.max_radius > cfg.prune_screen * long_side)
        drop = prune.clone()
        drop[split_idx] = True
        keep = torch.nonzero(~drop, as_tuple=True)[0]
        self.scene.rebuild(keep, new)
        self.densified["cloned"] += int(clone_idx.numel())
        self.densified["split"] += int(split_idx.numel())
        self.densified["pruned"] += int((prune & ~torch.isin(torch.arange(n), split_idx)).sum())
        m = self.scene.params["means"].shape[0]
        self.grad_acc, self.grad_cnt = torch.zeros(m), torch.zeros(m)
        self.max_radius = torch.zeros(m)

    # -- states -------------------------------------------------------------------------------
    @torch.no_grad()
    def snapshot(self) -> dict:
        return {"scene": {k: v.detach().clone() for k, v in self.scene.params.items()},
                "people": {tid: {k: v.detach().clone() for k, v in p.items()}
                           for tid, p in self.people_params.items()},
                "xi": self.xi.detach().clone(),
                "dt": {k: v.detach().clone() for k, v in self.dt.items()}}

    @torch.no_grad()
    def state(self, snap: dict | None = None) -> RefinedState:
        """The current (or a snapshot's) state in the reconstruction's terms."""
        s = snap or self.snapshot()
        scene = _activated(s["scene"]).replace(quats=normalize_quat(s["scene"]["quats"]))
        tracks = {}
        for tid, p in s["people"].items():
            off = self.cfg.max_offset * torch.tanh(p["offsets"])
            canon = self.rec.canonical(tid).detach().to("cpu", torch.float32)
            g = canon.replace(quats=normalize_quat(p["quats"]), scales=p["log_scales"].exp(),
                              opacities=torch.sigmoid(p["opacity_logits"]),
                              sh=torch.cat([p["sh_dc"], p["sh_rest"]], 1))
            tracks[tid] = (g, off)
        frames = {}
        if self.cfg.cameras:
            for t in self.used:
                r = self.records[t]
                i = self._index[t]
                c2w = r.camera.c2w
                if i:
                    c2w = c2w @ se3_exp(s["xi"][i] * self._xi_scale).double()
                cam = Camera(r.camera.K, c2w, r.camera.width, r.camera.height)
                humans = [FrameHuman(h.track_id, replace(
                    h.body, translation=h.body.translation + s["dt"][(t, h.track_id)]
                    .to(h.body.translation)[None])) for h in r.humans]
                frames[t] = FrameRecord(cam, humans, r.human_mask, r.camera_source,
                                        r.depth_scale)
        return RefinedState(scene, tracks, frames)

    @torch.no_grad()
    def probe_psnr(self, frames: list[int], snap: dict | None = None) -> float:
        """Mean PSNR of the full frame (scene and people, one render) over ``frames``."""
        st = self.state(snap)
        vals = []
        for t in frames:
            r = st.frames.get(t, self.records[t])
            people = []
            for h in r.humans:
                canon, off = st.tracks.get(h.track_id, (self.rec.canonical(h.track_id), None))
                people.append(pose_gaussians(self.rec.body_model, canon, h.body,
                                             r.camera.c2w, offsets=off).to("cpu", torch.float32))
            cam = working_camera(r.camera, self.cfg.working_size)
            out = rasterize(Gaussians.cat([st.scene, *people]), cam, background=self.bg,
                            mode="rgb", sh_degree=self.sh_degree, check_inputs=False)
            vals.append(float(psnr_of(out.rgb.clamp(0, 1), self.image(t))))
        return sum(vals) / max(len(vals), 1)


def _probe_frames(used: list[int], n: int = 8) -> list[int]:
    if len(used) <= n:
        return list(used)
    return sorted({used[round(k * (len(used) - 1) / (n - 1))] for k in range(n)})


def refine(rec: Reconstruction, frames: RefineFrames, cfg: RefineConfig | None = None, *,
           progress: bool = True,
           on_checkpoint: Callable[[float, RefinedState], None] | None = None,
           checkpoints: Iterable[float] = ()) -> RefineReport:
    """Refine ``rec`` on its frames (see the module docstring) and install the result in
    it (:meth:`~gush3r.stream.reconstruction.Reconstruction.set_refined`;
    :func:`run_refinement` leaves ``rec`` as it was and returns the state).

    Args:
        rec: a reconstruction (in memory or loaded); its scene map is kept, the refined
            scene replaces it in every query.
        frames: the images of ``rec``'s frames (those it has are used).
        cfg: the settings (default :class:`RefineConfig`).
        progress: a tqdm bar (step, loss, PSNR of the step's frame, Gaussians).
        checkpoints / on_checkpoint: at each of these elapsed seconds (of the budget),
            ``on_checkpoint(seconds, state)`` with the current :class:`RefinedState` (an
            evaluation of shorter budgets inside one run; the callback's time is not
            counted).

    Returns:
        :class:`RefineReport`. A KeyboardInterrupt stops the optimisation; the state kept is
        installed and the report says ``stopped: "interrupted"``: the caller decides whether
        to save (``gush3r refine`` saves it).
    """
    report, state = run_refinement(rec, frames, cfg, progress=progress,
                                   on_checkpoint=on_checkpoint, checkpoints=checkpoints)
    rec.set_refined(state.scene, state.tracks, state.frames, report.to_json(curve_rows=0))
    return report


def next_step_fits(elapsed: float, budget: float, step_seconds: list[float],
                   first_guess: float) -> bool:
    """Whether a step started ``elapsed`` seconds into a ``budget`` ends inside it: its
    length predicted as the median of the last 5 ``step_seconds`` (the steps so far), or
    ``first_guess`` before the first."""
    recent = sorted(step_seconds[-5:])
    predicted = recent[len(recent) // 2] if recent else first_guess
    return elapsed + predicted <= budget


def run_refinement(rec: Reconstruction, frames: RefineFrames, cfg: RefineConfig | None = None,
                   *, progress: bool = True,
                   on_checkpoint: Callable[[float, RefinedState], None] | None = None,
                   checkpoints: Iterable[float] = (),
                   clock: Callable[[], float] = time.perf_counter
                   ) -> tuple[RefineReport, RefinedState]:
    """:func:`refine` without installing: ``rec`` is left as it was; returns the report and
    the state kept. ``clock``: the seconds the budget is counted in (a test's own)."""
    cfg = cfg or RefineConfig()
    t_wall = clock()
    r = _Refiner(rec, frames, cfg)
    setup = clock() - t_wall
    probe = _probe_frames(r.used)
    report = RefineReport(frames=len(r.used), probe=probe, cameras=cfg.cameras,
                          settings=json.loads(json.dumps(asdict(cfg))),  # JSON's types
                          gaussians_before=r.scene.params["means"].shape[0])
    tp = clock()
    report.psnr_before = r.probe_psnr(probe)
    first_guess = 3 * (clock() - tp) / max(len(probe), 1)
    rng = random.Random(cfg.seed)
    marks = sorted(float(c) for c in checkpoints if 0 < float(c) <= cfg.seconds)
    work = r.camera(r.used[0])
    report.size = [work.width, work.height]
    long_side = max(work.width, work.height)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=None if cfg.max_steps is None else cfg.max_steps, desc="refine",
                   unit="step", dynamic_ncols=True)
    best_loss, best_snap, since_best = math.inf, None, 0
    best_frames: dict[int, float] = {}  # the best pass's loss per frame
    pass_losses: dict[int, float] = {}
    order: list[int] = []
    paused = -setup  # the set-up counts against the budget
    step_seconds: list[float] = []
    t0 = clock()
    stopped = "time"
    try:
        while True:
            elapsed = clock() - t0 - paused
            while marks and elapsed >= marks[0]:
                tc = clock()
                if on_checkpoint is not None:
                    on_checkpoint(marks[0], r.state())
                marks.pop(0)
                paused += clock() - tc
            if not next_step_fits(elapsed, cfg.seconds, step_seconds, first_guess):
                break
            if cfg.max_steps is not None and report.steps >= cfg.max_steps:
                stopped = "steps"
                break
            if not order:
                if pass_losses:
                    mean = sum(pass_losses.values()) / len(pass_losses)
                    if mean < best_loss * (1 - 1e-3):
                        best_loss, best_snap, since_best = mean, r.snapshot(), 0
                        best_frames = dict(pass_losses)
                    else:
                        since_best += 1
                    pass_losses = {}
                    if since_best >= cfg.patience and report.steps >= cfg.min_steps:
                        stopped = "plateau"
                        break
                order = list(r.used)
                rng.shuffle(order)
            t = order.pop()
            step = report.steps
            if cfg.scene:
                r.scene.lrs["means"] = _lr_means(cfg, step) * r.extent
            r.set_sh_rest(step >= cfg.sh_rest_from)
            ts = clock()
            loss, p = r.step(t)
            pass_losses[t] = loss
            report.steps += 1
            if (cfg.scene and cfg.densify_every and report.steps >= cfg.densify_from
                    and report.steps % cfg.densify_every == 0):
                r.densify(long_side)
            step_seconds.append(clock() - ts)
            n = r.scene.params["means"].shape[0]
            report.curve.append([report.steps, clock() - t0 - paused, loss, p, n])
            if bar is not None:
                bar.update(1)
                bar.set_postfix(loss=f"{loss:.4f}", psnr=f"{p:.2f}", gaussians=n,
                                refresh=False)
    except KeyboardInterrupt:
        stopped = "interrupted"
    finally:
        if bar is not None:
            bar.close()
    report.seconds = clock() - t0 - paused
    report.stopped = stopped
    snap = None
    if best_snap is not None and pass_losses:
        # the pass in progress against the best pass on the same frames
        now = sum(pass_losses.values())
        then = sum(best_frames.get(t, math.inf) for t in pass_losses)
        if now > then * 1.01:
            snap, report.kept = best_snap, "best pass"
    state = r.state(snap)
    report.gaussians_after = state.scene.num
    report.densified = dict(r.densified)
    try:
        report.psnr_after = r.probe_psnr(probe, snap)
    except KeyboardInterrupt:  # the state is kept all the same; only its score is missing
        report.stopped = "interrupted"
    report.wall_seconds = clock() - t_wall
    return report, state


def _lr_means(cfg: RefineConfig, step: int) -> float:
    """3DGS's log-linear decay of the means' learning rate from ``lr_means`` to
    ``lr_means_final`` over ``lr_means_steps`` steps."""
    s = min(step / max(cfg.lr_means_steps, 1), 1.0)
    return math.exp(math.log(cfg.lr_means) * (1 - s) + math.log(cfg.lr_means_final) * s)


def refined_label(info: dict | None) -> str:
    """One line saying whether and how a result was refined (``gush3r info``, the viewer)."""
    if not info:
        return "no (the feed-forward result)"
    before, after = info.get("psnr_before"), info.get("psnr_after")
    gain = (f", PSNR on its frames {before:.2f} -> {after:.2f} dB"
            if before is not None and after is not None else "")
    cams = ", cameras too" if info.get("cameras") else ""
    return (f"yes: {info.get('steps')} steps in {info.get('seconds', 0):.0f} s on "
            f"{info.get('frames')} frames{cams}{gain} (stopped: {info.get('stopped')})")

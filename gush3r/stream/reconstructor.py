"""The streaming reconstructor: a video in, a dynamic 3DGS scene out, one frame at a time.

Per frame: the prior (the foundation model, or an :class:`~gush3r.stream.oracle.OraclePrior`)
gives a :class:`~gush3r.foundation.PriorFrame`; the Scene Gaussian Decoder predicts one
Gaussian per pixel; pixels with low confidence or on people are dropped and the rest merged
into the metric voxel map; each detected person is tracked, decoded into canonical Gaussians
with their memory token, and skinned to the frame's pose. Memory: the voxel map (bounded by the
occupied voxels), one canonical Gaussian set and memory token per track, and per frame only
cameras and body parameters.
"""

from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from gush3r.body.base import BodyParams
from gush3r.body.skinning import skin_gaussians
from gush3r.camera import Camera
from gush3r.decoders.human import HumanGaussianDecoder
from gush3r.decoders.scene import SceneGaussianDecoder
from gush3r.foundation.prior import PriorFrame
from gush3r.gaussians import Gaussians
from gush3r.stream.scene_map import SceneMap, SceneMapConfig
from gush3r.stream.tracking import Observation, Tracker, TrackerConfig

MANIFEST_FORMAT = "gush3r-reconstruction-v1"


@dataclass(frozen=True)
class ReconstructorConfig:
    """Attributes:
        conf_threshold: drop scene pixels whose prior world confidence is below this (>= 1
            for Human3R).
        human_mask_threshold: drop scene pixels whose human-mask probability is above this.
        human_vertex_margin: also drop pixels within this many pixels of a projected body
            vertex (0: off).
        voxel_size: metres.
        tracker: identity matching settings.
    """

    conf_threshold: float = 1.5
    human_mask_threshold: float = 0.5
    human_vertex_margin: int = 2
    voxel_size: float = 0.02
    tracker: TrackerConfig = field(default_factory=TrackerConfig)


@dataclass
class FrameHuman:
    """One person at one frame: track id, camera-frame body parameters, camera-to-world."""

    track_id: int
    body: BodyParams
    c2w: Tensor


@dataclass
class FrameResult:
    """What :meth:`StreamingReconstructor.step` returns.

    Attributes:
        index: frame index.
        prior: the prior frame.
        camera: this frame's camera (intrinsics from the prior).
        scene: the accumulated scene Gaussians after this frame (G^s_t).
        humans: posed human Gaussians at this frame, by track id (G^h_{t,k}).
        track_ids: this frame's track ids in the prior's detection order.
        new_scene_gaussians: how many per-pixel Gaussians were merged this frame.
    """

    index: int
    prior: PriorFrame
    camera: Camera
    scene: Gaussians
    humans: dict[int, Gaussians]
    track_ids: list[int]
    new_scene_gaussians: int

    def gaussians(self) -> Gaussians:
        """G_t: the scene and every person at this frame."""
        return Gaussians.cat([self.scene, *self.humans.values()])


class StreamingReconstructor:
    """GUSH3R's online reconstruction.

    Args:
        foundation: the prior: anything with ``init_state()`` and ``step(frame, state) ->
            (PriorFrame, state)`` (:class:`~gush3r.foundation.Human3R`, ``OraclePrior``).
        scene_decoder, human_decoder: the two decoders (same SH degree).
        config: thresholds, voxel size, tracking.
        body_model: the body model of the prior's body head (default: the prior's
            ``body_model``); needed for human Gaussians.
    """

    def __init__(self, foundation, scene_decoder: SceneGaussianDecoder,
                 human_decoder: HumanGaussianDecoder, config: ReconstructorConfig | None = None,
                 body_model=None) -> None:
        if scene_decoder.cfg.sh_degree != human_decoder.cfg.sh_degree:
            raise ValueError(f"scene and human decoders must share an SH degree, got "
                             f"{scene_decoder.cfg.sh_degree} and {human_decoder.cfg.sh_degree}")
        self.foundation = foundation
        self.scene_decoder = scene_decoder
        self.human_decoder = human_decoder
        self.config = config or ReconstructorConfig()
        self.body_model = body_model if body_model is not None else getattr(
            foundation, "body_model", None)
        self.sh_degree = scene_decoder.cfg.sh_degree
        self.reset()

    def reset(self) -> None:
        """Forget everything (a new video)."""
        self.scene_map = SceneMap(SceneMapConfig(self.config.voxel_size), self.sh_degree,
                                  device=_device_of(self.scene_decoder))
        self.tracker = Tracker(self.config.tracker)
        self.canonical: dict[int, Gaussians] = {}
        self.frames: list[dict] = []  # per frame: camera, humans (FrameHuman list)
        self._prior_state = None

    # -- streaming ----------------------------------------------------------------------------
    @torch.no_grad()
    def step(self, frame) -> FrameResult:
        """Process the next frame (whatever the prior's ``step`` takes)."""
        if self._prior_state is None:
            self._prior_state = self.foundation.init_state()
        prior, self._prior_state = self.foundation.step(frame, self._prior_state)
        t = len(self.frames)
        H, W = prior.size
        camera = Camera(prior.K[0].double(), prior.c2w[0].double(), W, H)
        pix = self.scene_decoder(prior)
        keep = self._scene_keep(prior, camera)
        new = pix.select(keep)
        conf = prior.conf_world[0][keep]
        self.scene_map.merge(new, conf)
        ids, humans = self._humans(prior, t)
        self.frames.append({"camera": camera, "humans": humans})
        posed = {h.track_id: self._pose(h.track_id, h.body, h.c2w) for h in humans}
        return FrameResult(index=t, prior=prior, camera=camera, scene=self.scene_gaussians(),
                           humans=posed, track_ids=ids, new_scene_gaussians=int(keep.sum()))

    def _scene_keep(self, prior: PriorFrame, camera: Camera) -> Tensor:
        c = self.config
        keep = prior.conf_world[0] >= c.conf_threshold
        keep &= prior.human_mask[0] <= c.human_mask_threshold
        pts = prior.pts_world[0]
        # finite and within what the voxel keys can address (far "sky" points are dropped)
        keep &= torch.isfinite(pts).all(-1) & (pts.abs().amax(-1) < MAX_COORD_VOXELS
                                               * self.config.voxel_size)
        verts = prior.humans.vertices
        if c.human_vertex_margin > 0 and verts is not None and len(prior.humans):
            H, W = prior.size
            cam = Camera(camera.K.to(verts.device), camera.c2w.to(verts.device), W, H)
            uv, z = cam.project(verts.reshape(-1, 3).double())
            ok = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
            occ = torch.zeros(1, 1, H, W, device=keep.device)
            u = uv[ok].floor().long()
            occ[0, 0, u[:, 1], u[:, 0]] = 1.0
            r = c.human_vertex_margin
            occ = torch.nn.functional.max_pool2d(occ, 2 * r + 1, stride=1, padding=r)
            keep &= occ[0, 0].to(keep.device) == 0
        return keep

    def _humans(self, prior: PriorFrame, t: int) -> tuple[list[int], list[FrameHuman]]:
        h = prior.humans
        K = len(h)
        if K == 0:
            self.tracker.assign(t, [], self.human_decoder.initial_memory)
            return [], []
        if self.body_model is None:
            raise RuntimeError("human Gaussians need a body model: give the foundation model "
                               "body_model= (AnnyBody for tiny, SMPLXBody for released presets) "
                               "or pass body_model= to StreamingReconstructor")
        body = h.body
        if body is None:
            if not hasattr(self.foundation, "body_params"):
                raise RuntimeError("the prior gives no body parameters for its people")
            body = self.foundation.body_params(h.rotations, h.shape, h.expression, h.transl,
                                               body_model=self.body_model)
        c2w = prior.c2w[0]
        R, tr = c2w[:3, :3], c2w[:3, 3]
        obs = []
        for k in range(K):
            root = body.rotations[k, 0].to(R)
            obs.append(Observation(position=R @ h.transl[k].to(R) + tr, rotation=R @ root,
                                   shape=body.shape[k].float(),
                                   prior_id=int(h.track_ids[k]) if h.track_ids.numel() else None))
        ids = self.tracker.assign(t, obs, self.human_decoder.initial_memory)
        canon = self.body_model.canonical(body.shape, body.expression).vertices
        memory = self.tracker.memory(ids)
        out = self.human_decoder(prior.image_tokens, h.tokens, canon.to(memory), memory)
        self.tracker.update_memory(ids, out.memory)
        humans = []
        for k, tid in enumerate(ids):
            self.canonical[tid] = out.gaussians[k]
            humans.append(FrameHuman(tid, _select_body(body, k), c2w.clone()))
        return ids, humans

    def _pose(self, track_id: int, body: BodyParams, c2w: Tensor) -> Gaussians:
        return pose_track(self.body_model, self.canonical[track_id], body, c2w)

    # -- queries ------------------------------------------------------------------------------
    def scene_gaussians(self) -> Gaussians:
        """The accumulated scene Gaussians so far."""
        return self.scene_map.gaussians()

    def humans_at(self, t: int, body_params: dict[int, BodyParams] | None = None
                  ) -> dict[int, Gaussians]:
        """Posed human Gaussians of the people seen at frame ``t``, by track id.

        Args:
            t: frame index.
            body_params: per track id, other camera-frame body parameters (batch 1) to pose
                that person's canonical Gaussians with (novel poses for novel views).
        """
        if not 0 <= t < len(self.frames):
            raise IndexError(f"frame {t} not reconstructed (have {len(self.frames)})")
        if self.body_model is None:
            raise RuntimeError("re-posing people needs the body model")
        out = {}
        for h in self.frames[t]["humans"]:
            body = (body_params or {}).get(h.track_id, h.body)
            out[h.track_id] = self._pose(h.track_id, body, h.c2w)
        return out

    def render(self, camera: Camera, t: int | None = None, **kw):
        """Render the scene and the people at frame ``t`` (default: the last frame)."""
        from gush3r.render import rasterize

        t = len(self.frames) - 1 if t is None else t
        parts = [self.scene_gaussians()]
        if self.frames and self.frames[t]["humans"]:
            parts += list(self.humans_at(t).values())
        return rasterize(Gaussians.cat(parts), camera, sh_degree=self.sh_degree, **kw)

    # -- files --------------------------------------------------------------------------------
    def save(self, folder: str | os.PathLike) -> Path:
        """Write ``scene.ply``, ``humans/frame_XXXXXX_track_K.ply`` (posed people per frame),
        ``humans/track_K_canonical.ply``, ``cameras.npz``, ``bodies.npz``,
        ``scene_map.pt`` and ``manifest.json``; finished atomically (a ``.partial`` folder
        renamed at the end)."""
        from gush3r.io.ply import save_ply

        out = Path(folder)
        tmp = out.with_name(out.name + ".partial")
        if tmp.exists():
            import shutil

            shutil.rmtree(tmp)
        (tmp / "humans").mkdir(parents=True)
        save_ply(tmp / "scene.ply", self.scene_gaussians())
        for tid, g in self.canonical.items():
            save_ply(tmp / "humans" / f"track_{tid}_canonical.ply", g)
        bodies: dict[str, list] = {"frame": [], "track": [], "rotations": [], "shape": [],
                                   "expression": [], "translation": [], "c2w": []}
        for t, fr in enumerate(self.frames):
            if fr["humans"] and self.body_model is not None:
                for tid, g in self.humans_at(t).items():
                    save_ply(tmp / "humans" / f"frame_{t:06d}_track_{tid}.ply", g)
            for h in fr["humans"]:
                bodies["frame"].append(t)
                bodies["track"].append(h.track_id)
                bodies["rotations"].append(h.body.rotations[0].cpu().numpy())
                bodies["shape"].append(h.body.shape[0].cpu().numpy())
                bodies["expression"].append(h.body.expression[0].cpu().numpy())
                bodies["translation"].append(h.body.translation[0].cpu().numpy())
                bodies["c2w"].append(h.c2w.cpu().numpy())
        np.savez(tmp / "bodies.npz", **{k: np.asarray(v) for k, v in bodies.items()})
        cams = [fr["camera"] for fr in self.frames]
        np.savez(tmp / "cameras.npz",
                 K=np.stack([c.K.cpu().numpy() for c in cams]) if cams else np.zeros((0, 3, 3)),
                 c2w=(np.stack([c.c2w.cpu().numpy() for c in cams]) if cams
                      else np.zeros((0, 4, 4))),
                 size=np.asarray([[c.width, c.height] for c in cams], dtype=np.int64))
        torch.save({k: v.cpu() for k, v in self.scene_map.state_dict().items()},
                   tmp / "scene_map.pt")
        model = type(self.body_model).__name__ if self.body_model is not None else None
        manifest = {"format": MANIFEST_FORMAT, "frames": len(self.frames),
                    "scene_gaussians": len(self.scene_map), "tracks": sorted(self.canonical),
                    "sh_degree": self.sh_degree, "body_model": model,
                    "config": _jsonable(asdict(self.config))}
        (tmp / "manifest.json").write_text(json.dumps(manifest, indent=1))
        import shutil

        old = out.with_name(out.name + ".old")
        if old.exists():
            shutil.rmtree(old)
        if out.exists():
            os.replace(out, old)  # the previous result survives until the new one is in place
        os.replace(tmp, out)
        if old.exists():
            shutil.rmtree(old)
        return out

    @classmethod
    def load(cls, folder: str | os.PathLike, body_model=None) -> "LoadedReconstruction":
        """Read a folder written by :meth:`save` (see :class:`LoadedReconstruction`)."""
        return LoadedReconstruction(folder, body_model)


#: voxel coordinates the keys can address (2^20), less a margin
MAX_COORD_VOXELS = float(2 ** 20 - 2)


def _device_of(module) -> torch.device:
    p = next(module.parameters(), None)
    return p.device if p is not None else torch.device("cpu")


def pose_track(body_model, canonical: Gaussians, body: BodyParams, c2w: Tensor) -> Gaussians:
    """A track's canonical Gaussians (one per vertex) posed with camera-frame ``body`` and the
    camera's ``c2w``: the Gaussians are first moved onto the canonical vertices of ``body``'s
    own shape (the transforms of a body model depend on its shape), then skinned."""
    canon = body_model.canonical(body.shape, body.expression).vertices[0]
    g = Gaussians(means=canon.to(canonical.means), quats=canonical.quats, scales=canonical.scales,
                  opacities=canonical.opacities, sh=canonical.sh)
    T = body_model(body).vertex_transforms[0]
    world = c2w.to(T) @ T
    return skin_gaussians(g, world.to(g.means))


def _select_body(b: BodyParams, k: int) -> BodyParams:
    return BodyParams(b.rotations[k:k + 1], b.shape[k:k + 1], b.expression[k:k + 1],
                      b.translation[k:k + 1], b.model)


def _jsonable(x):
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    return x


class LoadedReconstruction:
    """A saved reconstruction: scene, per-track canonical people, cameras and bodies.

    ``scene_gaussians()``, ``humans_at(t, body_params=None)`` (needs ``body_model`` to re-pose;
    without it the saved posed PLY of frame ``t``), ``render(camera, t)``, ``cameras``.
    """

    def __init__(self, folder: str | os.PathLike, body_model=None) -> None:
        from gush3r.io.ply import load_ply

        self.folder = Path(folder)
        mf = self.folder / "manifest.json"
        if not mf.is_file():
            raise FileNotFoundError(f"{self.folder}: no manifest.json, not a saved reconstruction")
        self.manifest = json.loads(mf.read_text())
        if self.manifest.get("format") != MANIFEST_FORMAT:
            raise ValueError(f"{mf}: unknown format {self.manifest.get('format')!r}")
        self.body_model = body_model
        self.sh_degree = int(self.manifest["sh_degree"])
        self.scene_map = SceneMap.from_state_dict(torch.load(
            self.folder / "scene_map.pt", weights_only=True, map_location="cpu"))
        self.canonical = {int(t): load_ply(self.folder / "humans" / f"track_{t}_canonical.ply")
                          for t in self.manifest["tracks"]}
        cams = np.load(self.folder / "cameras.npz")
        self.cameras = [Camera(torch.from_numpy(K), torch.from_numpy(c), int(s[0]), int(s[1]))
                        for K, c, s in zip(cams["K"], cams["c2w"], cams["size"], strict=True)]
        self.bodies = dict(np.load(self.folder / "bodies.npz"))

    def scene_gaussians(self) -> Gaussians:
        return self.scene_map.gaussians()

    def humans_at(self, t: int, body_params: dict[int, BodyParams] | None = None
                  ) -> dict[int, Gaussians]:
        from gush3r.io.ply import load_ply

        if not 0 <= t < len(self.cameras):
            raise IndexError(f"frame {t} not in {self.folder} ({len(self.cameras)} frames)")
        rows = np.nonzero(self.bodies["frame"] == t)[0] if len(self.bodies["frame"]) else []
        if self.body_model is None:  # the saved posed Gaussians of that frame
            out = {}
            for r in rows:
                tid = int(self.bodies["track"][r])
                path = self.folder / "humans" / f"frame_{t:06d}_track_{tid}.ply"
                if path.is_file():
                    out[tid] = load_ply(path)
            if body_params:
                raise RuntimeError("re-posing people needs the body model")
            return out
        out = {}
        b = self.bodies
        for r in rows:
            tid = int(b["track"][r])
            body = (body_params or {}).get(tid) or BodyParams(
                torch.from_numpy(b["rotations"][r])[None], torch.from_numpy(b["shape"][r])[None],
                torch.from_numpy(b["expression"][r])[None],
                torch.from_numpy(b["translation"][r])[None],
                "smplx" if "smplx" in type(self.body_model).__name__.lower() else "anny")
            out[tid] = pose_track(self.body_model, self.canonical[tid], body,
                                  torch.from_numpy(b["c2w"][r]))
        return out

    def render(self, camera: Camera, t: int, **kw):
        from gush3r.render import rasterize

        parts = [self.scene_gaussians(), *self.humans_at(t).values()]
        return rasterize(Gaussians.cat(parts), camera, sh_degree=self.sh_degree, **kw)

"""The result of a stream: a :class:`Reconstruction` and its queries.

A reconstruction holds the scene (the metric voxel map), each track's canonical Gaussians (one
per body-model vertex, in the body model's canonical frame), and per frame the camera and the
camera-frame body parameters of the people seen. People are posed on demand
(:meth:`Reconstruction.humans_at`), with the frame's own body parameters or with others (novel
poses). The same class serves a live stream (:class:`~gush3r.stream.StreamingReconstructor`
fills it) and a saved one (:meth:`Reconstruction.load`).

Its files (a folder, written by :meth:`Reconstruction.save`, read by :meth:`Reconstruction.load`)
are :mod:`gush3r.stream.result_files`'s.

Memory: frames already saved are dropped from memory and read back from their chunk when asked
for; a track unseen for a while can be *retired*: its canonical Gaussians, saved, are dropped
from memory and read back from the folder when needed.
"""

from __future__ import annotations

import os
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from gush3r.body.anny import AnnyBody
from gush3r.body.base import BodyModel, BodyParams
from gush3r.body.skinning import pose_gaussians
from gush3r.camera import Camera
from gush3r.gaussians import Gaussians
from gush3r.io.outputs import output_lock
from gush3r.render import rasterize
from gush3r.stream.result_files import (  # noqa: F401
    # moved there, kept here for one release: MANIFEST_FORMAT, PARTIAL_MARK, check_writable,
    # describe_result, read_manifest, reconstruction_info, recover, result_files
    MANIFEST_FORMAT,
    PARTIAL_MARK,
    Chunk,
    check_writable,
    describe_result,
    load_tensors,
    read_chunk,
    read_manifest,
    read_result,
    reconstruction_info,
    recover,
    resolved,
    result_files,
    write_result,
)
from gush3r.stream.scene_map import SceneMap, SceneMapConfig

__all__ = ["FrameHuman", "FrameRecord", "MANIFEST_FORMAT", "Reconstruction", "pose_track",
           "reconstruction_info"]

#: retired tracks kept in memory once read back (least recently used go first)
READ_BACK_TRACKS = 4


@dataclass
class FrameHuman:
    """One person at one frame: track id and camera-frame body parameters (batch 1)."""

    track_id: int
    body: BodyParams


@dataclass
class FrameRecord:
    """One frame: its camera (float64, CPU), the people seen in it and, when the stream
    recorded it, the prior's human mask (``human_mask``: the ``(H * W,)`` bools of
    :func:`pack_mask`, bit-packed row-major at the camera's size; None for a result saved
    before masks were kept). :mod:`gush3r.stream.refine` keeps the scene off those pixels.
    ``camera_source``: where the camera came from (``"prior"`` or ``"track"``, the camera
    stage's; ``"prior"`` for results of earlier versions), ``depth_scale`` the factor the
    stage multiplied the prior's depth by."""

    camera: Camera
    humans: list[FrameHuman]
    human_mask: np.ndarray | None = None
    camera_source: str = "prior"
    depth_scale: float = 1.0

    def mask(self) -> Tensor | None:
        """The human mask ``(H, W)`` bool, or None."""
        if self.human_mask is None:
            return None
        return unpack_mask(self.human_mask, self.camera.width, self.camera.height)

    def nbytes(self) -> int:
        n = self.camera.K.numel() * 8 + self.camera.c2w.numel() * 8
        n += 0 if self.human_mask is None else self.human_mask.nbytes
        for h in self.humans:
            b = h.body
            n += sum(t.numel() * t.element_size()
                     for t in (b.rotations, b.shape, b.expression, b.translation))
        return n


def pack_mask(mask: Tensor) -> np.ndarray:
    """A ``(H, W)`` mask (bool, or a probability thresholded at 0.5) as packed bits
    ``(ceil(H * W / 8),)`` uint8."""
    m = mask.detach().cpu()
    m = m if m.dtype == torch.bool else m > 0.5
    return np.packbits(m.numpy().reshape(-1))


def unpack_mask(bits: np.ndarray, width: int, height: int) -> Tensor:
    """The ``(H, W)`` bool mask :func:`pack_mask` packed."""
    n = width * height
    if bits.size * 8 < n:
        raise ValueError(f"a packed mask of {bits.size} bytes cannot hold {width}x{height}")
    return torch.from_numpy(np.unpackbits(bits)[:n].reshape(height, width).astype(bool))


#: moved to :func:`gush3r.body.skinning.pose_gaussians`; kept for one release
pose_track = pose_gaussians


class Reconstruction:
    """Scene, people and cameras of a stream (see the module docstring).

    Args:
        sh_degree: SH degree of every Gaussian.
        voxel_size: the scene map's voxel size (metres).
        body_model: the body model the people's parameters belong to (needed to pose them).
        device: where the scene map lives.
        config: settings recorded in the manifest (JSON).
        map_config: the scene map's settings (its memory bound; default: none, at
            ``voxel_size``).

    ``meta`` (a JSON dict, empty by default) is kept in the manifest too, for whoever made the
    result (``gush3r reconstruct`` records its input and settings there, to resume).
    """

    def __init__(self, sh_degree: int, voxel_size: float = 0.02,
                 body_model: BodyModel | None = None, *,
                 device: torch.device | str = "cpu", config: dict | None = None,
                 map_config: SceneMapConfig | None = None) -> None:
        self.sh_degree = int(sh_degree)
        if map_config is not None and map_config.voxel_size != voxel_size:
            raise ValueError(f"map_config's voxel size {map_config.voxel_size} is not "
                             f"voxel_size {voxel_size}")
        self.scene_map = SceneMap(map_config or SceneMapConfig(voxel_size), self.sh_degree,
                                  device=device)
        self._body_model = body_model
        self.body_model_name: str | None = getattr(body_model, "name", None)
        self.config = dict(config or {})
        self.meta: dict = {}
        self.folder: Path | None = None       # where saved chunks and retired tracks live
        self.complete = True
        self._frames: list[FrameRecord] = []  # frames [self._first, len(self)) in memory
        self._first = 0
        self._chunks: list[Chunk] = []
        self._chunk_cache: tuple[int, dict] | None = None
        self._canonical: dict[int, Gaussians] = {}
        self._memory: dict[int, Tensor] = {}
        self._last_seen: dict[int, int] = {}
        self._saved_tracks: set[int] = set()  # canonical on disk in self.folder, unchanged since
        self._read_back: OrderedDict[int, Gaussians] = OrderedDict()  # retired, read back
        self._offsets: dict[int, Tensor] = {}  # refined tracks' canonical offsets (V, 3)
        #: what :func:`gush3r.stream.refine.refine` did (None: the feed-forward result)
        self.refined: dict | None = None
        self._refined_scene: Gaussians | None = None

    # -- structure ------------------------------------------------------------------------------
    def __len__(self) -> int:
        return self._first + len(self._frames)

    def __repr__(self) -> str:
        return (f"Reconstruction({len(self)} frames, {self.num_scene_gaussians} scene "
                f"Gaussians{', refined' if self.refined else ''}, {len(self.tracks)} tracks, "
                f"body model {self.body_model_name})")

    @property
    def body_model(self):
        """The body model (an ``AnnyBody`` is built on first use for an Anny result loaded
        without one; SMPL-X / SMPL files must be given: ``Reconstruction.load(dir, body_model=
        SMPLXBody(path))``)."""
        if self._body_model is None and self.body_model_name == "anny":
            self._body_model = AnnyBody()
        if self._body_model is None:
            raise RuntimeError(f"posing people needs the {self.body_model_name!r} body model: "
                               f"pass body_model= (it cannot be built without its file)")
        return self._body_model

    @property
    def tracks(self) -> list[int]:
        """Every track id, in memory or retired."""
        return sorted(self._last_seen)

    @property
    def num_frames(self) -> int:
        return len(self)

    @property
    def num_scene_gaussians(self) -> int:
        """Scene Gaussians: the refined scene's, or the map's voxels."""
        if self._refined_scene is not None:
            return self._refined_scene.num
        return len(self.scene_map)

    def nbytes(self) -> int:
        """Bytes this object holds in memory: scene map, canonical Gaussians in memory (and the
        few retired ones read back), memory tokens and the frames not yet saved."""
        n = self.scene_map.nbytes()
        if self._refined_scene is not None:
            g = self._refined_scene
            n += sum(t.numel() * t.element_size()
                     for t in (g.means, g.quats, g.scales, g.opacities, g.sh))
        for g in [*self._canonical.values(), *self._read_back.values()]:
            n += sum(t.numel() * t.element_size()
                     for t in (g.means, g.quats, g.scales, g.opacities, g.sh))
        n += sum(m.numel() * m.element_size() for m in self._memory.values())
        return n + sum(f.nbytes() for f in self._frames)

    # -- building -------------------------------------------------------------------------------
    def add_frame(self, camera: Camera, humans: list[FrameHuman],
                  human_mask: Tensor | None = None, camera_info: dict | None = None) -> int:
        """Append a frame; returns its index. ``human_mask``: the prior's ``(H, W)`` mask
        at the camera's size (bool or a probability; kept bit-packed), or None;
        ``camera_info``: the camera stage's record of the frame
        (:attr:`PriorFrame.camera_info <gush3r.foundation.prior.PriorFrame.camera_info>`;
        None: the prior's camera)."""
        cam = Camera(camera.K.detach().double().cpu(), camera.c2w.detach().double().cpu(),
                     camera.width, camera.height)
        hs = [FrameHuman(h.track_id, h.body.to(device="cpu")) for h in humans]
        bits = None
        if human_mask is not None:
            if tuple(human_mask.shape) != (cam.height, cam.width):
                raise ValueError(f"add_frame: the human mask is {tuple(human_mask.shape)}, "
                                 f"the camera {cam.height}x{cam.width}")
            bits = pack_mask(human_mask)
        info = camera_info or {}
        self._frames.append(FrameRecord(cam, hs, bits, str(info.get("source", "prior")),
                                        float(info.get("depth_scale", 1.0))))
        return len(self) - 1

    def set_track(self, track_id: int, canonical: Gaussians, memory: Tensor | None,
                  frame: int) -> None:
        """The latest canonical Gaussians (and memory token) of a track seen at ``frame``."""
        self._canonical[track_id] = canonical.detach()
        self._read_back.pop(track_id, None)
        if memory is not None:
            self._memory[track_id] = memory.detach().cpu().clone()
        self._last_seen[track_id] = int(frame)
        self._saved_tracks.discard(track_id)
        self._offsets.pop(track_id, None)

    def set_refined(self, scene: Gaussians, tracks: dict[int, tuple[Gaussians, Tensor]],
                    frames: dict[int, FrameRecord], info: dict) -> None:
        """Install what :func:`gush3r.stream.refine.refine` found: the scene (which replaces
        the map's Gaussians in every query; the map's running sums are kept), per track the
        canonical Gaussians and their offsets ``(V, 3)`` from the vertices (canonical frame,
        metres), the frames whose cameras or people moved, and ``info`` (:attr:`refined`)."""
        self._refined_scene = scene.detach()
        for tid, (canon, offsets) in tracks.items():
            if tid not in self._last_seen:
                raise KeyError(f"set_refined: no track {tid}")
            self._canonical[tid] = canon.detach()
            self._read_back.pop(tid, None)
            self._offsets[tid] = offsets.detach().cpu().float()
            self._saved_tracks.discard(tid)
        if frames:
            self.load_frames()
            for t, rec in frames.items():
                self._frames[t] = rec
        self.refined = dict(info)

    def load_frames(self) -> None:
        """Hold every frame in memory (read back from its chunk; a few kilobytes each), so
        that they can be changed; the next save writes them as one chunk."""
        if self._first == 0:
            return
        self._frames = [self.frame(t) for t in range(len(self))]
        self._first, self._chunks, self._chunk_cache = 0, [], None

    def snapshot(self) -> tuple:
        """What :meth:`restore` needs to undo a frame (references and a journal of what the
        scene map's merges overwrite: cheap). Only the latest snapshot can be restored."""
        return (self.scene_map.snapshot(), len(self._frames), dict(self._canonical),
                dict(self._memory), dict(self._last_seen), set(self._saved_tracks))

    def restore(self, snap: tuple) -> None:
        """Undo everything since :meth:`snapshot` (a frame that failed half-way)."""
        scene, n, canon, memory, seen, saved = snap
        self.scene_map.restore(scene)
        del self._frames[n:]
        self._canonical, self._memory, self._last_seen = canon, memory, seen
        self._saved_tracks = saved

    def retire(self, unseen_for: int) -> list[int]:
        """Drop from memory the canonical Gaussians of tracks unseen for at least
        ``unseen_for`` frames whose current state is saved in :attr:`folder`; returns them."""
        now = len(self)
        out = [t for t in list(self._canonical)
               if now - 1 - self._last_seen[t] >= unseen_for and t in self._saved_tracks]
        for t in out:
            del self._canonical[t]
        return out

    # -- queries --------------------------------------------------------------------------------
    def canonical(self, track_id: int) -> Gaussians:
        """Track ``track_id``'s canonical Gaussians (read back from the folder if retired)."""
        g = self._canonical.get(track_id)
        if g is not None:
            return g
        if track_id not in self._last_seen:
            raise KeyError(f"no track {track_id} (tracks {self.tracks})")
        g = self._read_back.get(track_id)
        if g is None:
            g = self._read_track(track_id)[0]
            self._read_back[track_id] = g
            while len(self._read_back) > READ_BACK_TRACKS:
                self._read_back.popitem(last=False)
        self._read_back.move_to_end(track_id)
        return g

    def memory(self, track_id: int) -> Tensor | None:
        return self._memory.get(track_id)

    def offsets(self, track_id: int) -> Tensor | None:
        """A refined track's ``(V, 3)`` offsets of its Gaussians from their vertices
        (canonical frame, metres); None for a feed-forward track (no offsets)."""
        return self._offsets.get(track_id)

    def _read_track(self, track_id: int) -> tuple[Gaussians, Tensor | None]:
        t = load_tensors(self.folder / "humans" / f"track_{track_id}.safetensors")
        g = Gaussians(**{k: t[k] for k in ("means", "quats", "scales", "opacities", "sh")})
        return g.to(self.scene_map.device), t.get("memory")

    def frame(self, t: int) -> FrameRecord:
        """Frame ``t``'s camera and people (from memory, or its saved chunk)."""
        if not 0 <= t < len(self):
            raise IndexError(f"frame {t} not reconstructed (have {len(self)})")
        if t >= self._first:
            return self._frames[t - self._first]
        for i, c in enumerate(self._chunks):
            if c.start <= t < c.end:
                if self._chunk_cache is None or self._chunk_cache[0] != i:
                    self._chunk_cache = (i, read_chunk(self.folder / c.file))
                return _frame_record(self._chunk_cache[1], t - c.start, t, self.body_model_name)
        raise IndexError(f"frame {t}: no saved chunk holds it")

    def camera(self, t: int) -> Camera:
        return self.frame(t).camera

    def scene_gaussians(self) -> Gaussians:
        """G^s: the accumulated scene (the refined one, once refined)."""
        if self._refined_scene is not None:
            return self._refined_scene
        return self.scene_map.gaussians()

    def humans_at(self, t: int, body_params: dict[int, BodyParams] | None = None
                  ) -> dict[int, Gaussians]:
        """Posed Gaussians of the people seen at frame ``t``, by track id.

        Args:
            body_params: per track id, other camera-frame body parameters (batch 1) to pose
                that person with (novel poses).
        """
        rec = self.frame(t)
        if not rec.humans:
            return {}
        bm = self.body_model
        return {h.track_id: pose_gaussians(bm, self.canonical(h.track_id),
                                           (body_params or {}).get(h.track_id, h.body),
                                           rec.camera.c2w, offsets=self.offsets(h.track_id))
                for h in rec.humans}

    def _people_at(self, t: int) -> list[Gaussians]:
        return [g.to(self.scene_map.device) for g in self.humans_at(t).values()]

    def gaussians_at(self, t: int) -> Gaussians:
        """G_t: the scene and every person seen at frame ``t``."""
        return Gaussians.cat([self.scene_gaussians(), *self._people_at(t)])

    def render(self, camera: Camera, t: int | None = None, *, cull: bool = True, **kw):
        """Render the scene and the people of frame ``t`` (default: the last frame; None on
        an empty reconstruction renders the scene alone) with ``camera``; keyword arguments
        go to :func:`~gush3r.render.rasterize`.

        ``cull``: export only the scene Gaussians the camera can see
        (:meth:`SceneMap.gaussians_in_view <gush3r.stream.scene_map.SceneMap.
        gaussians_in_view>`; the same image, tested) instead of the whole map (a batch of
        cameras, and a refined scene, always take the whole scene)."""
        t = len(self) - 1 if t is None else t
        if cull and camera.K.ndim == 2 and self._refined_scene is None:
            scene = self.scene_map.gaussians_in_view(camera, kw.get("settings"))
        else:
            scene = self.scene_gaussians()
        people = self._people_at(t) if len(self) else []
        kw.setdefault("sh_degree", self.sh_degree)
        return rasterize(Gaussians.cat([scene, *people]), camera, **kw)

    # -- files ----------------------------------------------------------------------------------
    def save(self, folder: str | os.PathLike, *, posed_ply: bool = False,
             complete: bool = True, state: dict[str, Any] | None = None,
             bind: bool | None = None, overwrite: bool = False) -> Path:
        """Write the reconstruction to ``folder`` (:mod:`gush3r.stream.result_files`), holding
        its one-writer lock (:func:`gush3r.io.outputs.output_lock`) while it does.

        Args:
            posed_ply: also write every frame's posed people as PLY files.
            complete: recorded in the manifest (False: a stream still running or interrupted).
            state: extra named states for resuming (written with :func:`gush3r.io.state.
                save_state` under ``state/``); None keeps those of a previous save into the
                same folder.
            bind: after saving, serve saved frames and retired tracks from ``folder`` and
                drop them from memory (default: when this result is not bound yet, or is
                bound to ``folder``).
            overwrite: replace another result saved in ``folder`` (without it, that is an
                error; the folder this result is bound to is always replaced).

        Raises:
            FileExistsError: ``folder`` holds another result (without ``overwrite``), or
                files gush3r did not write, or is not a result; nothing is touched.
            OutputLocked: another process is writing ``folder``.
            OSError: the disk refused (full, read-only, ...): the message names the cause;
                ``folder`` is as it was before the call.
        """
        out = resolved(folder)
        with output_lock(out, "Reconstruction.save"):
            same = self.folder is not None and self.folder == out
            binds = (self.folder is None or same) if bind is None else bind
            chunks = write_result(self, out, posed_ply=posed_ply, complete=complete,
                                  state=state, overwrite=overwrite, own=same)
            self.complete = bool(complete)
            if binds:
                self.folder = out
                self._chunks = chunks
                self._chunk_cache = None
                self._first = len(self)
                self._frames = []
                self._saved_tracks = set(self._last_seen)
            return out

    @classmethod
    def load(cls, folder: str | os.PathLike, body_model: BodyModel | None = None, *,
             device: torch.device | str = "cpu") -> Reconstruction:
        """Read a folder written by :meth:`save` (a save cut between its two renames is
        finished or undone first). ``body_model`` must be the result's (its ``name``); an
        Anny result builds its own when needed. ``device``: where the scene map goes."""
        return read_result(cls, folder, body_model, device=device)


def _frame_record(z: dict, i: int, t: int, model: str | None) -> FrameRecord:
    cam = Camera(torch.from_numpy(z["K"][i]), torch.from_numpy(z["c2w"][i]),
                 int(z["size"][i, 0]), int(z["size"][i, 1]))
    bits = None
    if "human_mask" in z and bool(z["has_mask"][i]):
        bits = z["human_mask"][i].copy()
    humans = []
    for r in np.nonzero(z["frame"] == t)[0]:
        body = BodyParams(*(torch.from_numpy(z[k][r].copy())[None]
                            for k in ("rotations", "shape", "expression", "translation")),
                          model=model or "")
        humans.append(FrameHuman(int(z["track"][r]), body))
    source = str(z["camera_source"][i]) if "camera_source" in z else "prior"
    scale = float(z["depth_scale"][i]) if "depth_scale" in z else 1.0
    return FrameRecord(cam, humans, bits, source, scale)

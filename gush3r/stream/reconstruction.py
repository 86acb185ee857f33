"""The result of a stream: a :class:`Reconstruction`, its queries and its files.

A reconstruction holds the scene (the metric voxel map), each track's canonical Gaussians (one
per body-model vertex, in the body model's canonical frame), and per frame the camera and the
camera-frame body parameters of the people seen. People are posed on demand
(:meth:`Reconstruction.humans_at`), with the frame's own body parameters or with others (novel
poses). The same class serves a live stream (:class:`~gush3r.stream.StreamingReconstructor`
fills it) and a saved one (:meth:`Reconstruction.load`).

Files (a folder; ``docs/formats.md``)::

    manifest.json            format, version, frames, complete, tracks, settings, file list
    scene.ply                the scene, INRIA 3DGS layout
    scene_map.safetensors    the voxel map's running sums (exact; what a resumed stream uses)
    frames/000000-000049.npz cameras and body parameters of frames [0, 50), appended per save
    humans/track_3.ply       canonical Gaussians of track 3, Y-down (OpenCV-like) frame
    humans/track_3.safetensors   the same, exact, in the body model's frame, + memory token
    humans/posed/frame_000012_track_3.ply   posed people per frame (only with posed_ply)
    state/                   what resuming the stream needs (prior and tracker state)

Saving writes into a folder it owns only: a new folder, or one holding a previous gush3r
reconstruction (its ``manifest.json`` says so), which is replaced atomically (the new result is
built in ``.NAME.partial`` beside it and swapped in with two renames; files that did not change,
such as earlier frame chunks, are hard-linked, not copied). An existing file, or a folder with
anything else in it, is refused naming it, and nothing is touched.

Memory: frames already saved are dropped from memory and read back from their chunk when asked
for; a track unseen for a while can be *retired*: its canonical Gaussians, saved, are dropped
from memory and read back from the folder when needed.
"""

from __future__ import annotations

import io
import json
import os
import re
import shutil
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import load_file, save
from torch import Tensor

from gush3r import __version__
from gush3r.body.anny import AnnyBody
from gush3r.body.base import BodyParams
from gush3r.body.skinning import skin_gaussians
from gush3r.camera import Camera
from gush3r.gaussians import Gaussians
from gush3r.io.atomic import atomic_write_bytes
from gush3r.io.jsonfile import read_json
from gush3r.io.outputs import (
    describe_entries,
    foreign_entries,
    os_cause,
    output_lock,
    owned_files,
    read_ledger,
)
from gush3r.io.ply import save_ply
from gush3r.io.state import save_state, state_files
from gush3r.render import rasterize
from gush3r.stream.scene_map import SceneMap, SceneMapConfig

__all__ = ["FrameHuman", "FrameRecord", "MANIFEST_FORMAT", "Reconstruction", "pose_track",
           "reconstruction_info"]

MANIFEST_FORMAT = "gush3r-reconstruction"
#: retired tracks kept in memory once read back (least recently used go first)
READ_BACK_TRACKS = 4
MANIFEST_VERSION = 2

#: canonical (body model, Y-up, facing +Z) -> the Y-down frame of the canonical PLYs
Y_DOWN = torch.diag(torch.tensor([1.0, -1.0, -1.0, 1.0], dtype=torch.float64))


@dataclass
class FrameHuman:
    """One person at one frame: track id and camera-frame body parameters (batch 1)."""

    track_id: int
    body: BodyParams


@dataclass
class FrameRecord:
    """One frame: its camera (float64, CPU) and the people seen in it."""

    camera: Camera
    humans: list[FrameHuman]

    def nbytes(self) -> int:
        n = self.camera.K.numel() * 8 + self.camera.c2w.numel() * 8
        for h in self.humans:
            b = h.body
            n += sum(t.numel() * t.element_size()
                     for t in (b.rotations, b.shape, b.expression, b.translation))
        return n


def pose_track(body_model, canonical: Gaussians, body: BodyParams, c2w: Tensor) -> Gaussians:
    """A track's canonical Gaussians (one per vertex) posed with camera-frame ``body`` and the
    camera's ``c2w``: the Gaussians are first moved onto the canonical vertices of ``body``'s
    own shape (a body model's transforms depend on its shape), then skinned. Differentiable."""
    canon = body_model.canonical(body.shape, body.expression).vertices[0]
    g = Gaussians(means=canon.to(canonical.means), quats=canonical.quats, scales=canonical.scales,
                  opacities=canonical.opacities, sh=canonical.sh)
    T = body_model(body).vertex_transforms[0]
    world = c2w.to(T) @ T
    return skin_gaussians(g, world.to(g.means))


def _gaussian_tensors(g: Gaussians, prefix: str = "") -> dict[str, Tensor]:
    return {prefix + k: getattr(g, k).detach().cpu().contiguous()
            for k in ("means", "quats", "scales", "opacities", "sh")}


def _npz(**arrays: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def _resolved(folder: str | os.PathLike) -> Path:
    """The folder with symbolic links resolved (a link to scratch space is written through)."""
    return Path(folder).expanduser().resolve()


def _partial(folder: Path) -> Path:
    return folder.with_name(f".{folder.name}.partial")


def _old(folder: Path) -> Path:
    return folder.with_name(f".{folder.name}.old")


def _is_result(folder: Path) -> bool:
    mf = folder / "manifest.json"
    if not mf.is_file():
        return False
    try:
        m = read_json(mf)
    except ValueError:
        return False
    return isinstance(m, dict) and m.get("format") == MANIFEST_FORMAT


#: written first into every ``.NAME.partial`` folder: only a folder with it is ever promoted
#: to a result or removed as a leftover
PARTIAL_MARK = ".gush3r-partial"


def _is_our_partial(folder: Path) -> bool:
    return folder.is_dir() and (folder / PARTIAL_MARK).is_file()


def recover(folder: str | os.PathLike) -> None:
    """Finish or undo a save that was interrupted between its two renames (see the module
    docstring), and remove our stale ``.NAME.old``; folders that are not gush3r's are never
    touched."""
    out = Path(folder)
    partial, old = _partial(out), _old(out)
    if not out.exists():
        if _is_our_partial(partial) and _is_result(partial):
            os.replace(partial, out)
            (out / PARTIAL_MARK).unlink(missing_ok=True)
        elif old.is_dir() and _is_result(old):
            os.replace(old, out)
    if out.exists() and old.is_dir() and _is_result(old):
        shutil.rmtree(old)


def result_files(folder: str | os.PathLike, manifest: dict | None = None) -> set[str]:
    """The files of the reconstruction saved in ``folder`` (relative paths): those its
    manifest lists, or, for a manifest written before it listed them, those its chunks,
    tracks, posed PLYs and states name. Nothing else in the folder is the reconstruction's."""
    out = Path(folder)
    m = manifest if manifest is not None else read_ledger(out / "manifest.json")
    if not isinstance(m, dict) or m.get("format") != MANIFEST_FORMAT:
        return set()
    if isinstance(m.get("files"), list):
        return {str(f) for f in m["files"]} | {"manifest.json"}
    files = {"manifest.json", "scene.ply", "scene_map.safetensors"}
    files |= {str(c[2]) for c in m.get("chunks") or [] if isinstance(c, list) and len(c) == 3}
    for v in (m.get("tracks") or {}).values():
        if isinstance(v, dict):
            files |= {str(v.get("ply")), str(v.get("exact"))}
    if m.get("posed_ply") and (out / "humans" / "posed").is_dir():
        files |= {f"humans/posed/{p.name}" for p in (out / "humans" / "posed").iterdir()
                  if _POSED_NAME.fullmatch(p.name)}
    for name in m.get("state") or []:
        files |= {f"state/{p.name}" for p in state_files(Path("state") / str(name))}
    return files - {"None"}


_POSED_NAME = re.compile(r"frame_\d{6}_track_\d+\.ply")


def describe_result(manifest: dict) -> str:
    """``"a gush3r reconstruction (24 frames, complete, of INPUT)"``, from its manifest."""
    m = manifest
    src = (m.get("meta") or {}).get("input")
    state = "complete" if m.get("complete", True) else "incomplete"
    return (f"a gush3r reconstruction ({m.get('frames')} frames, {state}"
            + (f", of {src}" if src else "") + ")")


def check_writable(folder: str | os.PathLike, *, overwrite: bool = False,
                   own: bool = False) -> Path:
    """``folder`` (resolved) if a reconstruction may be saved there, else an error naming what
    is in the way; nothing is touched.

    A new folder or an empty one may always be written; a previous result only with
    ``overwrite`` (or ``own``: it is this writer's own, e.g. the folder a stream saves into
    every few frames), and only if everything in it is gush3r's (:func:`gush3r.io.outputs.
    owned_files`: the reconstruction's files and those the ledgers beside it list, such as
    ``summary.json``'s); anything else, or a folder that is not a result, is refused.
    """
    out = _resolved(folder)
    if out.exists() and not out.is_dir():
        raise FileExistsError(f"{out} is an existing file, not a reconstruction folder: "
                              "choose another output")
    if not out.parent.is_dir():
        raise FileNotFoundError(f"cannot write {out}: folder {out.parent} does not exist")
    if not out.is_dir() or not any(out.iterdir()):
        return out
    m = read_ledger(out / "manifest.json")
    if m is None or m.get("format") != MANIFEST_FORMAT:
        names = sorted(p.name for p in out.iterdir())
        raise FileExistsError(f"{out} holds files that are not a gush3r reconstruction "
                              f"({describe_entries(names)}); nothing was written: choose an "
                              "empty or new folder")
    if not (overwrite or own):
        raise FileExistsError(f"{out} holds {describe_result(m)}: give --overwrite "
                              "(overwrite=True) to replace it, or --resume to continue it; "
                              "nothing was written")
    foreign = foreign_entries(out, owned_files(out, result_files(out, m) | {PARTIAL_MARK}))
    if foreign:
        raise FileExistsError(f"{out} holds {describe_result(m)} and also files gush3r did "
                              f"not write ({describe_entries(foreign)}): replacing the result "
                              "would delete them; move them out or choose another folder; "
                              "nothing was written")
    return out


def _load_tensors(path: Path) -> dict[str, Tensor]:
    """A safetensors file of a result, errors naming it."""
    if not path.is_file():
        raise FileNotFoundError(f"{path} is missing from the reconstruction")
    try:
        return load_file(str(path))
    except (SafetensorError, OSError) as exc:
        raise ValueError(f"{path}: not a readable safetensors file ({exc})") from None


def _link_or_copy(src: Path, dst: Path) -> None:
    try:
        os.link(src, dst)
    except OSError:
        shutil.copy2(src, dst)


@dataclass
class _Chunk:
    start: int
    end: int
    file: str  # relative to the folder


class Reconstruction:
    """Scene, people and cameras of a stream (see the module docstring).

    Args:
        sh_degree: SH degree of every Gaussian.
        voxel_size: the scene map's voxel size (metres).
        body_model: the body model the people's parameters belong to (needed to pose them).
        device: where the scene map lives.
        config: settings recorded in the manifest (JSON).

    ``meta`` (a JSON dict, empty by default) is kept in the manifest too, for whoever made the
    result (``gush3r reconstruct`` records its input and settings there, to resume).
    """

    def __init__(self, sh_degree: int, voxel_size: float = 0.02, body_model=None, *,
                 device: torch.device | str = "cpu", config: dict | None = None) -> None:
        self.sh_degree = int(sh_degree)
        self.scene_map = SceneMap(SceneMapConfig(voxel_size), self.sh_degree, device=device)
        self._body_model = body_model
        self.body_model_name: str | None = getattr(body_model, "name", None)
        self.config = dict(config or {})
        self.meta: dict = {}
        self.folder: Path | None = None       # where saved chunks and retired tracks live
        self.complete = True
        self._frames: list[FrameRecord] = []  # frames [self._first, len(self)) in memory
        self._first = 0
        self._chunks: list[_Chunk] = []
        self._chunk_cache: tuple[int, dict] | None = None
        self._canonical: dict[int, Gaussians] = {}
        self._memory: dict[int, Tensor] = {}
        self._last_seen: dict[int, int] = {}
        self._saved_tracks: set[int] = set()  # canonical on disk in self.folder, unchanged since
        self._read_back: OrderedDict[int, Gaussians] = OrderedDict()  # retired, read back

    # -- structure ------------------------------------------------------------------------------
    def __len__(self) -> int:
        return self._first + len(self._frames)

    def __repr__(self) -> str:
        return (f"Reconstruction({len(self)} frames, {len(self.scene_map)} scene Gaussians, "
                f"{len(self.tracks)} tracks, body model {self.body_model_name})")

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

    def nbytes(self) -> int:
        """Bytes this object holds in memory: scene map, canonical Gaussians in memory (and the
        few retired ones read back), memory tokens and the frames not yet saved."""
        n = self.scene_map.nbytes()
        for g in [*self._canonical.values(), *self._read_back.values()]:
            n += sum(t.numel() * t.element_size()
                     for t in (g.means, g.quats, g.scales, g.opacities, g.sh))
        n += sum(m.numel() * m.element_size() for m in self._memory.values())
        return n + sum(f.nbytes() for f in self._frames)

    # -- building -------------------------------------------------------------------------------
    def add_frame(self, camera: Camera, humans: list[FrameHuman]) -> int:
        """Append a frame; returns its index."""
        cam = Camera(camera.K.detach().double().cpu(), camera.c2w.detach().double().cpu(),
                     camera.width, camera.height)
        hs = [FrameHuman(h.track_id, h.body.to(device="cpu")) for h in humans]
        self._frames.append(FrameRecord(cam, hs))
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

    def snapshot(self) -> tuple:
        """What :meth:`restore` needs to undo a frame (references: cheap)."""
        return (self.scene_map.state_dict(), len(self._frames), dict(self._canonical),
                dict(self._memory), dict(self._last_seen), set(self._saved_tracks))

    def restore(self, snap: tuple) -> None:
        """Undo everything since :meth:`snapshot` (a frame that failed half-way)."""
        scene, n, canon, memory, seen, saved = snap
        self.scene_map.load_state_dict(scene)  # merges replace the arrays: these are intact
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

    def _read_track(self, track_id: int) -> tuple[Gaussians, Tensor | None]:
        t = _load_tensors(self.folder / "humans" / f"track_{track_id}.safetensors")
        g = Gaussians(**{k: t[k] for k in ("means", "quats", "scales", "opacities", "sh")})
        return g.to(self.scene_map.center.device), t.get("memory")

    def frame(self, t: int) -> FrameRecord:
        """Frame ``t``'s camera and people (from memory, or its saved chunk)."""
        if not 0 <= t < len(self):
            raise IndexError(f"frame {t} not reconstructed (have {len(self)})")
        if t >= self._first:
            return self._frames[t - self._first]
        for i, c in enumerate(self._chunks):
            if c.start <= t < c.end:
                if self._chunk_cache is None or self._chunk_cache[0] != i:
                    self._chunk_cache = (i, _read_chunk(self.folder / c.file))
                return _record(self._chunk_cache[1], t - c.start, t, self.body_model_name)
        raise IndexError(f"frame {t}: no saved chunk holds it")

    def camera(self, t: int) -> Camera:
        return self.frame(t).camera

    def scene_gaussians(self) -> Gaussians:
        """G^s: the accumulated scene."""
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
        return {h.track_id: pose_track(bm, self.canonical(h.track_id),
                                       (body_params or {}).get(h.track_id, h.body),
                                       rec.camera.c2w)
                for h in rec.humans}

    def gaussians_at(self, t: int) -> Gaussians:
        """G_t: the scene and every person seen at frame ``t``."""
        people = [g.to(self.scene_map.center.device) for g in self.humans_at(t).values()]
        return Gaussians.cat([self.scene_gaussians(), *people])

    def render(self, camera: Camera, t: int | None = None, **kw):
        """Render the scene and the people of frame ``t`` (default: the last frame; None on
        an empty reconstruction renders the scene alone) with ``camera``; keyword arguments
        go to :func:`~gush3r.render.rasterize`."""
        t = len(self) - 1 if t is None else t
        g = self.gaussians_at(t) if len(self) else self.scene_gaussians()
        kw.setdefault("sh_degree", self.sh_degree)
        return rasterize(g, camera, **kw)

    # -- files ----------------------------------------------------------------------------------
    def save(self, folder: str | os.PathLike, *, posed_ply: bool = False,
             complete: bool = True, state: dict[str, Any] | None = None,
             bind: bool | None = None, overwrite: bool = False) -> Path:
        """Write the reconstruction to ``folder`` (see the module docstring), holding its
        one-writer lock (:func:`gush3r.io.outputs.output_lock`) while it does.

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
        out = _resolved(folder)
        with output_lock(out, "Reconstruction.save"):
            return self._save(out, posed_ply, complete, state, bind, overwrite)

    def _save(self, out: Path, posed_ply: bool, complete: bool, state: dict[str, Any] | None,
              bind: bool | None, overwrite: bool) -> Path:
        recover(out)
        same = self.folder is not None and self.folder == out
        check_writable(out, overwrite=overwrite, own=same)
        binds = (self.folder is None or same) if bind is None else bind
        tmp, old = _partial(out), _old(out)
        if old.exists() and not _is_result(old):
            raise FileExistsError(f"{old} is in the way and is not a gush3r result: move it "
                                  "away")
        if tmp.exists():
            if not _is_our_partial(tmp):
                raise FileExistsError(f"{tmp} is in the way and is not a gush3r partial save: "
                                      "move it away")
            shutil.rmtree(tmp)
        try:
            tmp.mkdir()
            (tmp / PARTIAL_MARK).write_text("an unfinished gush3r save\n")
            for sub in ("frames", "humans", "state"):
                (tmp / sub).mkdir()
            if state is None and same:
                for f in sorted((out / "state").glob("*")):
                    _link_or_copy(f, tmp / "state" / f.name)
            kept_state = sorted({f.name.split(".")[0] for f in (tmp / "state").iterdir()}) \
                if state is None and same else []
            chunks = self._write_frames(tmp)
            self._write_scene(tmp)
            tracks = self._write_tracks(tmp)
            if posed_ply:
                self._write_posed(tmp)
            for name, obj in (state or {}).items():
                save_state(tmp / "state" / name, obj)
            files = sorted([p.relative_to(tmp).as_posix() for p in tmp.rglob("*")
                            if p.is_file() and p.name != PARTIAL_MARK] + ["manifest.json"])
            manifest = {
                "format": MANIFEST_FORMAT, "version": MANIFEST_VERSION, "frames": len(self),
                "complete": bool(complete), "sh_degree": self.sh_degree,
                "voxel_size": self.scene_map.voxel_size, "body_model": self.body_model_name,
                "scene_gaussians": len(self.scene_map),
                "tracks": {str(t): v for t, v in tracks.items()},
                "chunks": [[c.start, c.end, c.file] for c in chunks],
                "posed_ply": bool(posed_ply), "state": sorted(state or {}) or kept_state,
                "canonical_ply_frame": "Y-down: the body model's canonical frame turned 180 "
                                       "degrees about x, (x, y, z) -> (x, -y, -z)",
                "config": self.config,
                "meta": self.meta,
                "files": files,
            }
            manifest["gush3r"] = __version__
            atomic_write_bytes(tmp / "manifest.json", [json.dumps(manifest, indent=1).encode()])
        except BaseException as exc:
            shutil.rmtree(tmp, ignore_errors=True)
            if isinstance(exc, OSError) and not isinstance(exc, FileExistsError):
                kept = "it is as it was" if out.exists() else "nothing was written"
                raise OSError(exc.errno, f"cannot save the reconstruction in {out}: "
                                         f"{os_cause(exc)} ({kept})") from None
            raise
        if old.exists():  # ours (checked above): a stale copy
            shutil.rmtree(old)
        moved = out.exists()
        if moved:
            os.replace(out, old)
        os.replace(tmp, out)
        (out / PARTIAL_MARK).unlink()
        if moved:
            shutil.rmtree(old)
        self.complete = bool(complete)
        if binds:
            self.folder = out
            self._chunks = chunks
            self._chunk_cache = None
            self._first = len(self)
            self._frames = []
            self._saved_tracks = set(self._last_seen)
        return out

    def _write_frames(self, tmp: Path) -> list[_Chunk]:
        chunks = []
        for c in self._chunks:
            _link_or_copy(self.folder / c.file, tmp / c.file)
            chunks.append(c)
        if self._frames:
            start, end = self._first, len(self)
            name = f"frames/{start:06d}-{end:06d}.npz"
            atomic_write_bytes(tmp / name, [_npz(**_chunk_arrays(self._frames, start))])
            chunks.append(_Chunk(start, end, name))
        return chunks

    def _write_scene(self, tmp: Path) -> None:
        save_ply(tmp / "scene.ply", self.scene_gaussians())
        sd = {k: v.detach().cpu().contiguous() for k, v in self.scene_map.state_dict().items()}
        atomic_write_bytes(tmp / "scene_map.safetensors", [save(sd)])

    def _write_tracks(self, tmp: Path) -> dict[int, dict]:
        info = {}
        for tid in self.tracks:
            exact = f"humans/track_{tid}.safetensors"
            ply = f"humans/track_{tid}.ply"
            if tid in self._saved_tracks and self.folder is not None:
                for f in (exact, ply):
                    _link_or_copy(self.folder / f, tmp / f)
            else:
                g = self.canonical(tid)
                tensors = _gaussian_tensors(g)
                if tid in self._memory:
                    tensors["memory"] = self._memory[tid].contiguous()
                atomic_write_bytes(tmp / exact, [save(tensors)])
                save_ply(tmp / ply, g.detach().to("cpu").transform(Y_DOWN))
            info[tid] = {"last_seen": self._last_seen[tid], "ply": ply, "exact": exact}
        return info

    def _write_posed(self, tmp: Path) -> None:
        (tmp / "humans" / "posed").mkdir()
        for t in range(len(self)):
            for tid, g in self.humans_at(t).items():
                save_ply(tmp / "humans" / "posed" / f"frame_{t:06d}_track_{tid}.ply",
                         g.detach().to("cpu"))

    @classmethod
    def load(cls, folder: str | os.PathLike, body_model=None, *,
             device: torch.device | str = "cpu") -> Reconstruction:
        """Read a folder written by :meth:`save` (a save cut between its two renames is
        finished or undone first). ``body_model`` must be the result's (its ``name``); an
        Anny result builds its own when needed. ``device``: where the scene map goes."""
        out = _resolved(folder)
        if not out.exists():
            recover(out)
        if not out.is_dir():
            raise FileNotFoundError(f"{out} does not exist (no reconstruction there)")
        manifest = read_manifest(out)
        name = manifest.get("body_model")
        if body_model is not None and getattr(body_model, "name", None) != name:
            raise ValueError(f"{out} was reconstructed with the {name!r} body model, not "
                             f"{getattr(body_model, 'name', None)!r}")
        rec = cls(int(manifest["sh_degree"]), float(manifest["voxel_size"]), body_model,
                  device=device, config=manifest.get("config"))
        rec.body_model_name = name
        rec.complete = bool(manifest.get("complete", True))
        rec.meta = dict(manifest.get("meta") or {})
        sd = _load_tensors(out / "scene_map.safetensors")
        rec.scene_map = SceneMap.from_state_dict({k: v.to(device) for k, v in sd.items()})
        rec.folder = out
        rec._first = int(manifest["frames"])
        rec._chunks = _checked_chunks(manifest["chunks"], rec._first, out / "manifest.json")
        for tid, v in manifest["tracks"].items():
            seen = int(v["last_seen"])
            if not 0 <= seen < max(rec._first, 1):
                raise ValueError(f"{out / 'manifest.json'}: track {tid} last seen at frame "
                                 f"{seen} of {rec._first}")
            rec._last_seen[int(tid)] = seen
        rec._saved_tracks = set(rec._last_seen)
        for tid in rec._last_seen:
            path = out / "humans" / f"track_{tid}.safetensors"
            if path.is_file():
                try:
                    with safe_open(str(path), framework="pt") as f:
                        if "memory" in f.keys():
                            rec._memory[tid] = f.get_tensor("memory")
                except (SafetensorError, OSError) as exc:
                    raise ValueError(f"{path}: not a readable safetensors file ({exc})") \
                        from None
        return rec


_CHUNK_NAME = re.compile(r"frames/(\d{6})-(\d{6})\.npz")


def _checked_chunks(rows: list, frames: int, where: Path) -> list[_Chunk]:
    """The manifest's chunk list: names ``frames/SSSSSS-EEEEEE.npz`` (never outside the
    folder), contiguous from frame 0 to ``frames``."""
    chunks, start = [], 0
    for row in rows:
        try:
            a, b, f = int(row[0]), int(row[1]), str(row[2])
        except (TypeError, ValueError, IndexError):
            raise ValueError(f"{where}: malformed chunk entry {row!r}") from None
        m = _CHUNK_NAME.fullmatch(f)
        if m is None or (int(m[1]), int(m[2])) != (a, b) or a != start or b <= a:
            raise ValueError(f"{where}: chunk {row!r} is not frames/{start:06d}-EEEEEE.npz")
        chunks.append(_Chunk(a, b, f))
        start = b
    if start != frames:
        raise ValueError(f"{where}: chunks end at frame {start}, but it says {frames} frames")
    return chunks


def read_manifest(folder: Path) -> dict:
    """The manifest of a saved reconstruction, checked; errors name the file."""
    mf = folder / "manifest.json"
    if not mf.is_file():
        raise FileNotFoundError(f"{folder}: no manifest.json, not a gush3r reconstruction")
    m = read_json(mf)
    if not isinstance(m, dict) or m.get("format") != MANIFEST_FORMAT:
        raise ValueError(f"{mf}: not a gush3r reconstruction manifest")
    if int(m.get("version", 0)) > MANIFEST_VERSION:
        raise ValueError(f"{mf}: version {m.get('version')}, written by a newer gush3r")
    if int(m.get("version", 0)) < MANIFEST_VERSION:
        raise ValueError(f"{mf}: version {m.get('version')} of an older gush3r; reconstruct "
                         "again")
    for key in ("frames", "sh_degree", "voxel_size", "chunks", "tracks"):
        if key not in m:
            raise ValueError(f"{mf}: missing {key!r}")
    return m


def _read_chunk(path: Path) -> dict[str, np.ndarray]:
    if not path.is_file():
        raise FileNotFoundError(f"{path} is missing from the reconstruction")
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError) as exc:
        raise ValueError(f"{path}: not a readable frame chunk ({exc})") from None


def _chunk_arrays(frames: list[FrameRecord], start: int) -> dict[str, np.ndarray]:
    """The npz arrays of consecutive frames: cameras, and one row per person and frame."""
    K = np.stack([f.camera.K.numpy() for f in frames])
    c2w = np.stack([f.camera.c2w.numpy() for f in frames])
    size = np.array([[f.camera.width, f.camera.height] for f in frames], dtype=np.int64)
    rows = [(start + i, h) for i, f in enumerate(frames) for h in f.humans]
    out = {"K": K, "c2w": c2w, "size": size,
           "frame": np.array([t for t, _ in rows], dtype=np.int64),
           "track": np.array([h.track_id for _, h in rows], dtype=np.int64)}
    if rows:
        for k in ("rotations", "shape", "expression", "translation"):
            out[k] = np.stack([getattr(h.body, k)[0].numpy() for _, h in rows])
    return out


def _record(z: dict, i: int, t: int, model: str | None) -> FrameRecord:
    cam = Camera(torch.from_numpy(z["K"][i]), torch.from_numpy(z["c2w"][i]),
                 int(z["size"][i, 0]), int(z["size"][i, 1]))
    humans = []
    for r in np.nonzero(z["frame"] == t)[0]:
        body = BodyParams(*(torch.from_numpy(z[k][r].copy())[None]
                            for k in ("rotations", "shape", "expression", "translation")),
                          model=model or "")
        humans.append(FrameHuman(int(z["track"][r]), body))
    return FrameRecord(cam, humans)


def reconstruction_info(folder: str | os.PathLike) -> dict:
    """What ``gush3r info DIR`` prints of a saved reconstruction: frames, tracks, Gaussians,
    size on disk, completeness."""
    out = Path(folder)
    m = read_manifest(out)
    size = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
    return {"folder": str(out), "frames": m["frames"], "complete": m.get("complete", True),
            "tracks": len(m["tracks"]), "scene_gaussians": m.get("scene_gaussians"),
            "body_model": m.get("body_model"), "sh_degree": m["sh_degree"],
            "bytes": size, "posed_ply": m.get("posed_ply", False), "gush3r": m.get("gush3r")}

"""The files of a saved :class:`~gush3r.stream.reconstruction.Reconstruction`: the folder's
format, which of its files are the result's, and the save and load behind
:meth:`Reconstruction.save` / :meth:`Reconstruction.load`.

Files (a folder; ``docs/formats.md``)::

    manifest.json            format, version, frames, complete, tracks, settings, file list
    scene.ply                the scene, INRIA 3DGS layout (the refined one, once refined)
    scene_map.safetensors    the voxel map's running sums (exact; what a resumed stream uses)
    scene_refined.safetensors   the refined scene, exact (only in a refined result)
    frames/000000-000049.npz cameras and body parameters of frames [0, 50), appended per save
    humans/track_3.ply       canonical Gaussians of track 3, Y-down (OpenCV-like) frame
    humans/track_3.safetensors   the same, exact, in the body model's frame, + memory token
                             (+ ``offsets`` from the vertices, once refined)
    humans/posed/frame_000012_track_3.ply   posed people per frame (only with posed_ply)
    state/                   what resuming the stream needs (prior and tracker state)

Saving writes into a folder it owns only: a new folder, or one holding a previous gush3r
reconstruction (its ``manifest.json`` says so), which is replaced as a whole
(:func:`gush3r.io.transaction.replace_folder`: built in ``.NAME.partial`` beside it and swapped
in with two renames; files that did not change, such as earlier frame chunks, are hard-linked,
not copied). An existing file, or a folder with anything else in it, is refused naming it, and
nothing is touched.
"""

from __future__ import annotations

import io
import json
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import load_file, save
from torch import Tensor

from gush3r import __version__
from gush3r.body.base import BodyModel
from gush3r.gaussians import Gaussians
from gush3r.io import transaction
from gush3r.io.atomic import atomic_write_bytes
from gush3r.io.jsonfile import read_json
from gush3r.io.outputs import describe_entries, os_cause, owned_files, read_ledger
from gush3r.io.ply import save_ply
from gush3r.io.state import save_state, state_files
from gush3r.io.transaction import PARTIAL_MARK, link_or_copy
from gush3r.stream.scene_map import SceneMap

__all__ = ["Chunk", "MANIFEST_FORMAT", "MANIFEST_VERSION", "PARTIAL_MARK", "Y_DOWN",
           "check_writable", "describe_result", "is_result", "load_tensors", "read_chunk",
           "read_manifest", "read_result", "reconstruction_info", "recover", "result_files",
           "write_result"]

MANIFEST_FORMAT = "gush3r-reconstruction"
MANIFEST_VERSION = 2

#: canonical (body model, Y-up, facing +Z) -> the Y-down frame of the canonical PLYs
Y_DOWN = torch.diag(torch.tensor([1.0, -1.0, -1.0, 1.0], dtype=torch.float64))


@dataclass
class Chunk:
    """One saved frame chunk: frames ``[start, end)`` in ``file`` (relative to the folder)."""

    start: int
    end: int
    file: str


def resolved(folder: str | os.PathLike) -> Path:
    """The folder with symbolic links resolved (a link to scratch space is written through)."""
    return Path(folder).expanduser().resolve()


# -- what a result folder is --------------------------------------------------------------------
def is_result(folder: Path) -> bool:
    """Whether ``folder`` holds a gush3r reconstruction's manifest."""
    mf = folder / "manifest.json"
    if not mf.is_file():
        return False
    try:
        m = read_json(mf)
    except ValueError:
        return False
    return isinstance(m, dict) and m.get("format") == MANIFEST_FORMAT


_POSED_NAME = re.compile(r"frame_\d{6}_track_\d+\.ply")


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


def _owned(folder: Path) -> set[str]:
    """Every file of ``folder`` gush3r wrote: the reconstruction's and the ledgers' beside it."""
    return owned_files(folder, result_files(folder) | {PARTIAL_MARK})


def recover(folder: str | os.PathLike) -> None:
    """Finish or undo a save that was interrupted between its two renames, and remove our
    stale ``.NAME.old`` (:func:`gush3r.io.transaction.recover`); folders that are not gush3r
    reconstructions are never touched."""
    transaction.recover(folder, is_ours=is_result, owned=_owned)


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
    out = resolved(folder)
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
    # the folder transaction's rule (empty folders hold no data: a result without people has
    # an empty humans/)
    foreign = transaction.foreign_files(out, lambda f: owned_files(f, result_files(f, m)))
    if foreign:
        raise FileExistsError(f"{out} holds {describe_result(m)} and also files gush3r did "
                              f"not write ({describe_entries(foreign)}): replacing the result "
                              "would delete them; move them out or choose another folder; "
                              "nothing was written")
    return out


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


def reconstruction_info(folder: str | os.PathLike) -> dict:
    """What ``gush3r info DIR`` prints of a saved reconstruction: frames, tracks, Gaussians,
    size on disk, completeness."""
    out = Path(folder)
    m = read_manifest(out)
    size = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
    return {"folder": str(out), "frames": m["frames"], "complete": m.get("complete", True),
            "tracks": len(m["tracks"]), "scene_gaussians": m.get("scene_gaussians"),
            "body_model": m.get("body_model"), "sh_degree": m["sh_degree"],
            "bytes": size, "posed_ply": m.get("posed_ply", False), "gush3r": m.get("gush3r"),
            "refined": m.get("refined")}


# -- reading pieces -----------------------------------------------------------------------------
def load_tensors(path: Path) -> dict[str, Tensor]:
    """A safetensors file of a result, errors naming it."""
    if not path.is_file():
        raise FileNotFoundError(f"{path} is missing from the reconstruction")
    try:
        return load_file(str(path))
    except (SafetensorError, OSError) as exc:
        raise ValueError(f"{path}: not a readable safetensors file ({exc})") from None


def read_chunk(path: Path) -> dict[str, np.ndarray]:
    """The arrays of a frame chunk (see :func:`chunk_arrays`), errors naming it."""
    if not path.is_file():
        raise FileNotFoundError(f"{path} is missing from the reconstruction")
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError) as exc:
        raise ValueError(f"{path}: not a readable frame chunk ({exc})") from None


def chunk_arrays(frames: list, start: int) -> dict[str, np.ndarray]:
    """The npz arrays of consecutive frames (``FrameRecord`` s, the first is frame ``start``):
    cameras ``K (F, 3, 3)``, ``c2w (F, 4, 4)``, ``size (F, 2)`` as ``[W, H]``, one row per
    person and frame: ``frame (N,)``, ``track (N,)`` and the body parameters, and, when a
    frame has one, the prior's human masks: ``has_mask (F,)`` bool and ``human_mask (F, B)``
    uint8 (bit-packed, row-major; zero rows for frames without); where each camera came
    from, ``camera_source (F,)`` (strings) and ``depth_scale (F,)``."""
    K = np.stack([f.camera.K.numpy() for f in frames])
    c2w = np.stack([f.camera.c2w.numpy() for f in frames])
    size = np.array([[f.camera.width, f.camera.height] for f in frames], dtype=np.int64)
    rows = [(start + i, h) for i, f in enumerate(frames) for h in f.humans]
    out = {"K": K, "c2w": c2w, "size": size,
           "camera_source": np.array([f.camera_source for f in frames], dtype="<U8"),
           "depth_scale": np.array([f.depth_scale for f in frames], dtype=np.float64),
           "frame": np.array([t for t, _ in rows], dtype=np.int64),
           "track": np.array([h.track_id for _, h in rows], dtype=np.int64)}
    if rows:
        for k in ("rotations", "shape", "expression", "translation"):
            out[k] = np.stack([getattr(h.body, k)[0].numpy() for _, h in rows])
    bits = [f.human_mask for f in frames]
    if any(b is not None for b in bits):
        width = max(b.size for b in bits if b is not None)
        packed = np.zeros((len(frames), width), dtype=np.uint8)
        for i, b in enumerate(bits):
            if b is not None:
                packed[i, :b.size] = b
        out["has_mask"] = np.array([b is not None for b in bits])
        out["human_mask"] = packed
    return out


_CHUNK_NAME = re.compile(r"frames/(\d{6})-(\d{6})\.npz")


def _checked_chunks(rows: list, frames: int, where: Path) -> list[Chunk]:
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
        chunks.append(Chunk(a, b, f))
        start = b
    if start != frames:
        raise ValueError(f"{where}: chunks end at frame {start}, but it says {frames} frames")
    return chunks


# -- save ---------------------------------------------------------------------------------------
def _gaussian_tensors(g: Gaussians, prefix: str = "") -> dict[str, Tensor]:
    return {prefix + k: getattr(g, k).detach().cpu().contiguous()
            for k in ("means", "quats", "scales", "opacities", "sh")}


def _npz(**arrays: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def write_result(rec: Any, out: Path, *, posed_ply: bool, complete: bool,
                 state: dict[str, Any] | None, overwrite: bool, own: bool) -> list[Chunk]:
    """Write the reconstruction ``rec`` into the folder ``out`` (resolved; its lock held by
    the caller), as :meth:`Reconstruction.save` documents; ``own``: ``out`` is the folder
    ``rec`` is bound to (always replaced, its states kept when ``state`` is None). Returns
    the chunks of the written folder (the frames ``rec`` holds in memory are the last one)."""
    recover(out)
    check_writable(out, overwrite=overwrite, own=own)
    try:
        with transaction.replace_folder(out, is_ours=is_result, owned=_owned,
                                        command="Reconstruction.save", what="result") as tmp:
            for sub in ("frames", "humans", "state"):
                (tmp / sub).mkdir()
            if state is None and own:
                for f in sorted((out / "state").glob("*")):
                    link_or_copy(f, tmp / "state" / f.name)
            kept_state = sorted({f.name.split(".")[0] for f in (tmp / "state").iterdir()}) \
                if state is None and own else []
            chunks = _write_frames(rec, tmp)
            _write_scene(rec, tmp)
            tracks = _write_tracks(rec, tmp)
            if posed_ply:
                _write_posed(rec, tmp)
            for name, obj in (state or {}).items():
                save_state(tmp / "state" / name, obj)
            files = sorted([p.relative_to(tmp).as_posix() for p in tmp.rglob("*")
                            if p.is_file() and p.name != PARTIAL_MARK] + ["manifest.json"])
            manifest = {
                "format": MANIFEST_FORMAT, "version": MANIFEST_VERSION, "frames": len(rec),
                "complete": bool(complete), "sh_degree": rec.sh_degree,
                "voxel_size": rec.scene_map.voxel_size, "body_model": rec.body_model_name,
                "scene_gaussians": rec.num_scene_gaussians,
                "tracks": {str(t): v for t, v in tracks.items()},
                "chunks": [[c.start, c.end, c.file] for c in chunks],
                "posed_ply": bool(posed_ply), "state": sorted(state or {}) or kept_state,
                "canonical_ply_frame": "Y-down: the body model's canonical frame turned 180 "
                                       "degrees about x, (x, y, z) -> (x, -y, -z)",
                "config": rec.config,
                "meta": rec.meta,
                "refined": rec.refined,
                "files": files,
            }
            manifest["gush3r"] = __version__
            atomic_write_bytes(tmp / "manifest.json", [json.dumps(manifest, indent=1).encode()])
    except OSError as exc:
        if isinstance(exc, FileExistsError):
            raise
        kept = "it is as it was" if out.exists() else "nothing was written"
        raise OSError(exc.errno, f"cannot save the reconstruction in {out}: "
                                 f"{os_cause(exc)} ({kept})") from None
    return chunks


def _write_frames(rec: Any, tmp: Path) -> list[Chunk]:
    chunks = []
    for c in rec._chunks:
        link_or_copy(rec.folder / c.file, tmp / c.file)
        chunks.append(c)
    if rec._frames:
        start, end = rec._first, len(rec)
        name = f"frames/{start:06d}-{end:06d}.npz"
        atomic_write_bytes(tmp / name, [_npz(**chunk_arrays(rec._frames, start))])
        chunks.append(Chunk(start, end, name))
    return chunks


def _write_scene(rec: Any, tmp: Path) -> None:
    save_ply(tmp / "scene.ply", rec.scene_gaussians())
    sd = {k: v.detach().cpu().contiguous() for k, v in rec.scene_map.state_dict().items()}
    atomic_write_bytes(tmp / "scene_map.safetensors", [save(sd)])
    if rec._refined_scene is not None:
        atomic_write_bytes(tmp / "scene_refined.safetensors",
                           [save(_gaussian_tensors(rec._refined_scene))])


def _write_tracks(rec: Any, tmp: Path) -> dict[int, dict]:
    info = {}
    for tid in rec.tracks:
        exact = f"humans/track_{tid}.safetensors"
        ply = f"humans/track_{tid}.ply"
        if tid in rec._saved_tracks and rec.folder is not None:
            for f in (exact, ply):
                link_or_copy(rec.folder / f, tmp / f)
        else:
            g = rec.canonical(tid)
            tensors = _gaussian_tensors(g)
            memory = rec.memory(tid)
            if memory is not None:
                tensors["memory"] = memory.contiguous()
            offsets = rec.offsets(tid)
            if offsets is not None:
                tensors["offsets"] = offsets.detach().cpu().float().contiguous()
            atomic_write_bytes(tmp / exact, [save(tensors)])
            save_ply(tmp / ply, g.detach().to("cpu").transform(Y_DOWN))
        info[tid] = {"last_seen": rec._last_seen[tid], "ply": ply, "exact": exact}
    return info


def _write_posed(rec: Any, tmp: Path) -> None:
    (tmp / "humans" / "posed").mkdir()
    for t in range(len(rec)):
        for tid, g in rec.humans_at(t).items():
            save_ply(tmp / "humans" / "posed" / f"frame_{t:06d}_track_{tid}.ply",
                     g.detach().to("cpu"))


# -- load ---------------------------------------------------------------------------------------
def read_result(cls: type, folder: str | os.PathLike, body_model: BodyModel | None = None, *,
                device: torch.device | str = "cpu") -> Any:
    """The reconstruction (a ``cls``, :class:`Reconstruction`) saved in ``folder``, bound to
    it, as :meth:`Reconstruction.load` documents."""
    out = resolved(folder)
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
    sd = load_tensors(out / "scene_map.safetensors")
    rec.scene_map = SceneMap.from_state_dict({k: v.to(device) for k, v in sd.items()})
    if manifest.get("refined"):
        t = load_tensors(out / "scene_refined.safetensors")
        rec._refined_scene = Gaussians(
            **{k: t[k].to(device) for k in ("means", "quats", "scales", "opacities", "sh")})
        rec.refined = dict(manifest["refined"])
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
                    if "offsets" in f.keys():
                        rec._offsets[tid] = f.get_tensor("offsets")
            except (SafetensorError, OSError) as exc:
                raise ValueError(f"{path}: not a readable safetensors file ({exc})") \
                    from None
    return rec

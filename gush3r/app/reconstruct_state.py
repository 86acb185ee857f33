"""What a ``gush3r reconstruct`` folder is: the input it records (to tell the same input from a
changed one), whether ``--resume`` can continue it, and its ``summary.json`` (the summary that
belongs to the result, the folder's state in words for ``gush3r info``)."""

from __future__ import annotations

import os
from pathlib import Path

from gush3r.app.reconstruct_settings import ReconstructConfig, input_paths
from gush3r.data.video import FrameSource
from gush3r.io.outputs import is_inside

__all__ = ["SUMMARY_FORMAT", "check_input_outside", "check_resumable", "check_same_input",
           "input_changes", "input_fingerprint", "own_summary", "read_summary",
           "result_state", "summary_line"]

SUMMARY_FORMAT = "gush3r-reconstruct-summary"


def check_input_outside(source: str, out: Path) -> None:
    """An input inside the output would be deleted by a replacement: refused."""
    for p in input_paths(source):
        if p.exists() and is_inside(p, out):
            raise ValueError(f"the input {p} is inside --out {out}: writing the result there "
                             "could delete it; choose another --out")


def input_fingerprint(source: str, frames: FrameSource) -> dict:
    """What identifies the input of a run (its frames and, for a file, its size), so that
    ``--resume`` can tell the same input from a changed one."""
    paths = input_paths(source)
    fp: dict = {"kind": frames.kind, "source_frames": frames.source_num_frames,
                "width": frames.source_width, "height": frames.source_height}
    if len(paths) == 1 and paths[0].is_file():
        fp["bytes"] = paths[0].stat().st_size
    return fp


def check_resumable(out: Path, source: str | None) -> tuple[str, ReconstructConfig, dict]:
    """The recorded input, settings and meta of the run in ``out``, if ``--resume`` can
    continue it; otherwise an error naming why (nothing is touched)."""
    from gush3r.stream.result_files import check_writable, read_manifest

    if not out.exists():
        raise FileNotFoundError(f"--resume: {out} does not exist (nothing to resume)")
    if not out.is_dir():
        raise ValueError(f"--resume: {out} is a file, not a reconstruction folder")
    m = read_manifest(out)
    meta = m.get("meta") or {}
    if "settings" not in meta or "input" not in meta:
        raise ValueError(f"--resume: {out} was not made by gush3r reconstruct (its manifest "
                         "records no input and settings)")
    if source is not None and os.path.abspath(str(source)) != meta["input"]:
        raise ValueError(f"--resume: {out} reconstructs {meta['input']}, not {source}")
    check_writable(out, own=True)  # nothing of the user's inside, or the next save loses it
    settings = ReconstructConfig.from_dict(meta["settings"])
    for key in ("model", "decoders", "smplx"):
        v = getattr(settings, key)
        if v is not None and os.path.isabs(v) and not Path(v).is_file():
            raise FileNotFoundError(f"--resume: the --{key} file {v} that {out} was made with "
                                    "is missing: the run cannot go on without it")
    if not any(p.exists() for p in input_paths(meta["input"])):
        raise FileNotFoundError(f"--resume: the input {meta['input']} of {out} is gone: the "
                                "run cannot go on without it")
    return meta["input"], settings, meta


def input_changes(source: str, frames: FrameSource, meta: dict) -> str | None:
    """What changed in the input since the run that recorded ``meta`` fingerprinted it
    (``"bytes 100 -> 120, ..."``), or None (the same, or no fingerprint recorded)."""
    before = meta.get("input_fingerprint")
    if not before:
        return None
    now = input_fingerprint(source, frames)
    changed = [k for k in ("source_frames", "width", "height", "bytes")
               if k in before and before.get(k) != now.get(k)]
    return ", ".join(f"{k} {before.get(k)} -> {now.get(k)}" for k in changed) or None


def check_same_input(out: Path, source: str, frames: FrameSource, meta: dict) -> None:
    what = input_changes(source, frames, meta)
    if what:
        raise ValueError(f"--resume: the input {source} has changed since {out} was started "
                         f"({what}): the run cannot continue it; reconstruct it again with "
                         "--overwrite")


def own_summary(out: Path, manifest: dict) -> dict | None:
    """``out``'s summary.json if it belongs to the reconstruction whose ``manifest`` is given
    (the same input and number of frames), else None (absent, unreadable, or another run's:
    our writers never leave one, a copy may)."""
    summary = read_summary(out) or None
    meta = manifest.get("meta") or {}
    if summary is not None and (summary.get("frames") != manifest.get("frames") or
                                (summary.get("input") or {}).get("path") != meta.get("input")):
        return None
    return summary


def read_summary(out: Path) -> dict:
    from gush3r.io.jsonfile import read_json

    p = out / "summary.json"
    try:
        return read_json(p) if p.is_file() else {}
    except ValueError:
        return {}


def result_state(out: Path) -> tuple[str, dict | None]:
    """What the folder ``out`` is, in words, as ``--resume`` sees it, and its summary when
    that belongs to the reconstruction (same input and frames; else None):
    ``"complete"``, ``"incomplete (...)"`` with what ``--resume`` would do."""
    from gush3r.stream.result_files import read_manifest

    m = read_manifest(out)
    meta = m.get("meta") or {}
    summary = own_summary(out, m)
    resume = f"`gush3r reconstruct --resume --out {out}`"
    if not m.get("complete", True):
        return (f"incomplete (an interrupted or running stream; {resume} continues it)",
                summary)
    if "settings" in meta and (summary is None or not summary.get("complete")):
        return f"incomplete (the stream is complete, its outputs are not; {resume} writes " \
               "them)", summary
    return "complete", summary


def summary_line(summary: dict) -> str:
    """One line about a summary (for ``gush3r info``)."""
    f = summary.get("fps") or {}
    speed = f"at {f['total']:.2f} frames/s" if "total" in f else "(no speed: no new frames)"
    return (f"{summary.get('frames')} frames {speed}, "
            f"{summary.get('people', {}).get('tracks')} people, "
            f"{summary.get('scene_gaussians')} scene Gaussians"
            + ("" if summary.get("complete") else " (incomplete)"))

"""The real-footage clips of ``gush3r eval real``: a manifest (what each clip is, where it came
from, its licence, the frames used and the people in them) and the folder that holds them.

The clips are third-party videos and are never part of the package or fetched by it. The
manifest (:data:`MANIFEST`, ``gush3r/eval/real_clips.json``) names each clip's file relative to
a clips folder, the layout of the project's ``shared/data`` folder
(``gvhmr-tennis/tennis.mp4`` ...): put the files there by hand (the manifest says where each
one is published) and point ``gush3r eval real --clips DIR`` at the folder. A folder may
carry its own ``clips.json`` (the same layout) that adds clips or replaces entries by name.

A manifest entry::

    {"name": "runner", "file": "phalp-runner/runner.mp4",
     "source": "brjathu/PHALP assets/videos/vid.mp4", "licence": "MIT",
     "frames": [0, 180, 2], "people": 1, "camera": "pan", "setting": "indoor",
     "description": "one woman running across a sports hall, the camera panning after her"}

``frames`` is ``[start, stop, step]`` of the source's frames (``stop`` exclusive; null: to the
end); ``people`` the number of people visible in those frames (the count the people rows are
scored against; 0 for a clip with none); ``background_people`` optional, people too small or
far to count (they are neither required nor phantom: see :mod:`gush3r.eval.real`);
``download`` the clip's files, each ``{"file", "url", "sha256", "bytes"}`` (a URL at a pinned
commit of the repository that publishes it), what :func:`fetch_clips` (``gush3r fetch clips``,
the one place that reaches the network for clips, and only when asked) downloads and checks.
"""

from __future__ import annotations

import hashlib
import json
import urllib.request
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath

from gush3r.io.atomic import atomic_write_bytes

__all__ = ["CAMERA_MOTIONS", "MANIFEST", "Clip", "ClipFile", "fetch_clips", "file_problems",
           "find_clips", "load_manifest", "select_clips"]

MANIFEST = Path(__file__).with_name("real_clips.json")
"""The shipped manifest of the real-footage benchmark's clips."""

CAMERA_MOTIONS = ("still", "handheld", "pan", "orbit", "forward", "tracking")
_SETTINGS = ("indoor", "outdoor")


@dataclass(frozen=True)
class ClipFile:
    """One file of a clip: where it goes under the clips folder, where it is published, and
    its SHA-256 and size (a file that differs is another clip)."""

    file: str
    url: str
    sha256: str
    bytes: int

    def __post_init__(self) -> None:
        rel = PurePosixPath(self.file)
        if not self.file or rel.is_absolute() or ".." in rel.parts:
            raise ValueError(f"download file {self.file!r} must be a relative path inside the "
                             f"clips folder")
        if len(self.sha256) != 64 or any(c not in "0123456789abcdef" for c in self.sha256):
            raise ValueError(f"download {self.file}: sha256 must be 64 lowercase hex digits, "
                             f"got {self.sha256!r}")
        if not isinstance(self.bytes, int) or self.bytes <= 0:
            raise ValueError(f"download {self.file}: bytes must be a positive int, got "
                             f"{self.bytes!r}")
        if not self.url.startswith(("https://", "http://", "file://")):
            raise ValueError(f"download {self.file}: url must be https://, http:// or "
                             f"file://, got {self.url!r}")


@dataclass(frozen=True)
class Clip:
    """One clip of the benchmark (see the module docstring for the fields)."""

    name: str
    file: str
    source: str
    licence: str
    frames: tuple[int, int | None, int] = (0, None, 1)
    people: int = 0
    camera: str = "handheld"
    setting: str = "outdoor"
    description: str = ""
    background_people: int = 0
    notes: str = ""
    download: tuple[ClipFile, ...] = ()
    path: Path | None = field(default=None, compare=False)

    def __post_init__(self) -> None:
        where = f"clip {self.name!r}"
        if not self.name or "/" in self.name:
            raise ValueError(f"{where}: a name must be non-empty, without '/'")
        start, stop, step = self.frames
        if not (isinstance(start, int) and start >= 0 and isinstance(step, int) and step >= 1
                and (stop is None or (isinstance(stop, int) and stop > start))):
            raise ValueError(f"{where}: frames must be [start >= 0, stop > start or null, "
                             f"step >= 1], got {list(self.frames)}")
        if not isinstance(self.people, int) or self.people < 0:
            raise ValueError(f"{where}: people must be an int >= 0, got {self.people!r}")
        if self.camera not in CAMERA_MOTIONS:
            raise ValueError(f"{where}: camera must be one of {CAMERA_MOTIONS}, got "
                             f"{self.camera!r}")
        if self.setting not in _SETTINGS:
            raise ValueError(f"{where}: setting must be one of {_SETTINGS}, got "
                             f"{self.setting!r}")

    def frame_indices(self, num_frames: int) -> list[int]:
        """The source frames this clip uses, of a source with ``num_frames`` frames."""
        start, stop, step = self.frames
        stop = num_frames if stop is None else min(stop, num_frames)
        return list(range(start, stop, step))

    def to_json(self) -> dict:
        """The manifest entry (without the resolved ``path``)."""
        out = {"name": self.name, "file": self.file, "source": self.source,
               "licence": self.licence, "frames": list(self.frames), "people": self.people,
               "background_people": self.background_people, "camera": self.camera,
               "setting": self.setting, "description": self.description}
        if self.notes:
            out["notes"] = self.notes
        if self.download:
            out["download"] = [dict(f.__dict__) for f in self.download]
        return out


def _clip(entry: dict, where: str) -> Clip:
    if not isinstance(entry, dict):
        raise ValueError(f"{where}: each clip must be an object, got {type(entry).__name__}")
    known = {f for f in Clip.__dataclass_fields__ if f != "path"}
    bad = sorted(set(entry) - known)
    if bad:
        raise ValueError(f"{where}: clip {entry.get('name')!r}: unknown field(s) {bad}")
    missing = [k for k in ("name", "file", "source", "licence") if k not in entry]
    if missing:
        raise ValueError(f"{where}: clip {entry.get('name')!r} has no {', '.join(missing)}")
    d = dict(entry)
    if "frames" in d:
        fr = d["frames"]
        if not isinstance(fr, list) or len(fr) != 3:
            raise ValueError(f"{where}: clip {d['name']!r}: frames must be [start, stop, step]")
        d["frames"] = tuple(fr)
    if "download" in d:
        dl = d["download"]
        if not isinstance(dl, list) or not all(isinstance(f, dict) for f in dl):
            raise ValueError(f"{where}: clip {d['name']!r}: download must be a list of "
                             f"{{file, url, sha256, bytes}}")
        try:
            d["download"] = tuple(ClipFile(**f) for f in dl)
        except TypeError as e:
            raise ValueError(f"{where}: clip {d['name']!r}: download: {e}") from None
        except ValueError as e:
            raise ValueError(f"{where}: clip {d['name']!r}: {e}") from None
    return Clip(**d)


def load_manifest(path: str | Path = MANIFEST) -> list[Clip]:
    """The clips of a manifest file (a JSON list of entries, or ``{"clips": [...]}``)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"clip manifest {path} does not exist")
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"clip manifest {path}: not JSON ({e})") from None
    entries = data.get("clips") if isinstance(data, dict) else data
    if not isinstance(entries, list):
        raise ValueError(f"clip manifest {path}: expected a list of clips")
    clips = [_clip(e, str(path)) for e in entries]
    names = [c.name for c in clips]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ValueError(f"clip manifest {path}: names repeat: {dup}")
    return clips


def select_clips(clips: list[Clip], only: list[str] | None) -> list[Clip]:
    """The clips named in ``only``, in its order and each once (None or empty: all of them);
    an unknown name is an error naming the known ones."""
    if not only:
        return list(clips)
    by_name = {c.name: c for c in clips}
    unknown = [n for n in only if n not in by_name]
    if unknown:
        raise ValueError(f"unknown clip(s) {unknown}; the manifest has {sorted(by_name)}")
    return [by_name[n] for n in dict.fromkeys(only)]


def find_clips(clips_dir: str | Path | list[str | Path], manifest: str | Path | None = None,
               only: list[str] | None = None) -> tuple[list[Clip], list[tuple[Clip, str]]]:
    """The manifest's clips found in ``clips_dir``.

    Args:
        clips_dir: the folder (or folders, searched in order) holding the clip files at the
            manifest's relative paths.
        manifest: a manifest file (default: the shipped one, then each folder's
            ``clips.json`` if present, whose entries add to or replace the shipped ones by
            name).
        only: clip names to keep (an unknown name is an error naming the known ones).

    Returns:
        ``(found, missing)``: the clips whose file exists (``path`` set), and
        ``(clip, reason)`` for the others.
    """
    roots = [Path(d) for d in (clips_dir if isinstance(clips_dir, (list, tuple))
                               else [clips_dir])]
    for root in roots:
        if not root.is_dir():
            raise FileNotFoundError(f"--clips {root}: no such folder")
    clips = {c.name: c for c in load_manifest(manifest or MANIFEST)}
    for root in roots:
        local = root / "clips.json"
        if manifest is None and local.is_file():
            clips.update({c.name: c for c in load_manifest(local)})
    found, missing = [], []
    for c in select_clips(list(clips.values()), only):
        p = next((r / c.file for r in roots if (r / c.file).exists()), None)
        if p is not None:
            found.append(Clip(**{**c.__dict__, "path": p}))
        else:
            where = " or ".join(str(r / c.file) for r in roots)
            missing.append((c, f"{where} not found (published at {c.source})"))
    return found, missing


def _sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def file_problems(clip: Clip, root: str | Path | None = None) -> list[str]:
    """What differs between the clip's files under ``root`` (default: the folder
    :func:`find_clips` found it in) and its manifest ``download`` entries (missing files,
    other sizes or SHA-256): empty when they are the manifest's, or it gives no download."""
    if root is None:
        if clip.path is None:
            raise ValueError(f"clip {clip.name}: give root (find_clips sets its path)")
        root = Path(clip.path).parents[len(PurePosixPath(clip.file).parts) - 1]
    out = []
    for f in clip.download:
        p = Path(root) / f.file
        if not p.is_file():
            out.append(f"{p}: missing")
        elif p.stat().st_size != f.bytes:
            out.append(f"{p}: {p.stat().st_size} bytes, the manifest's has {f.bytes}")
        elif _sha256_file(p) != f.sha256:
            out.append(f"{p}: SHA-256 differs from the manifest's ({f.sha256[:12]}...)")
    return out


def _checked_download(open_url: Callable, f: ClipFile) -> Iterator[bytes]:
    """The bytes at ``f.url`` in chunks; after the last one, a ValueError unless their size
    and SHA-256 are the manifest's (so :func:`~gush3r.io.atomic.atomic_write_bytes` drops
    the file instead of renaming it into place)."""
    h = hashlib.sha256()
    n = 0
    with open_url(f.url) as r:
        for chunk in iter(lambda: r.read(1 << 20), b""):
            h.update(chunk)
            n += len(chunk)
            yield chunk
    if n != f.bytes or h.hexdigest() != f.sha256:
        raise ValueError(f"got {n} bytes with SHA-256 {h.hexdigest()[:12]}..., expected "
                         f"{f.bytes} bytes, {f.sha256[:12]}...")


def fetch_clips(clips: list[Clip], root: str | Path, *,
                progress: Callable[[str], None] | None = None,
                open_url: Callable | None = None) -> dict[str, list[str]]:
    """Download the clips' files into ``root`` at their manifest paths, each checked against
    its SHA-256 and size before it is renamed into place (a partial or wrong download never
    stands as a clip).

    A file already there with the manifest's SHA-256 is kept; one that differs is the user's
    and is neither replaced nor deleted: it is reported in ``refused``. Each clip's folder gets
    a ``SOURCE.txt`` (source, licence, URLs) when it has none.

    Returns:
        ``{"fetched": [...], "present": [...], "refused": [...], "failed": [...]}``, file
        paths (``refused`` and ``failed`` with the reason).
    """
    say = progress or (lambda s: None)
    open_url = open_url or (lambda url: urllib.request.urlopen(url, timeout=60))
    root = Path(root)
    out: dict[str, list[str]] = {"fetched": [], "present": [], "refused": [], "failed": []}
    for clip in clips:
        if not clip.download:
            out["failed"].append(f"{clip.name}: the manifest gives no download for it "
                                 f"(published at {clip.source})")
            continue
        for f in clip.download:
            dest = root / f.file
            if dest.exists():
                if dest.is_file() and _sha256_file(dest) == f.sha256:
                    out["present"].append(str(dest))
                else:
                    out["refused"].append(f"{dest}: already there and not the manifest's file "
                                          f"(SHA-256 {f.sha256[:12]}...); left as it is")
                continue
            dest.parent.mkdir(parents=True, exist_ok=True)
            say(f"{clip.name}: {f.url} ({f.bytes / 1e6:.1f} MB)")
            try:
                atomic_write_bytes(dest, _checked_download(open_url, f))
                out["fetched"].append(str(dest))
            except (OSError, ValueError) as e:
                out["failed"].append(f"{dest}: {f.url}: {e}")
        src = (root / clip.file).parent / "SOURCE.txt"
        if not src.exists() and all((root / f.file).is_file() for f in clip.download):
            lines = [f"clip: {clip.name}", f"source: {clip.source}",
                     f"licence: {clip.licence}", f"description: {clip.description}"]
            lines += [f"url: {f.url} sha256: {f.sha256}" for f in clip.download]
            atomic_write_bytes(src, [("\n".join(lines) + "\n").encode()])
    return out

"""What gush3r writes, and what it never touches: one writer per output, replacement only of
what gush3r wrote and only when asked, and the disk checked before the work.

Three rules every command and library writer follows (``docs/formats.md``, "Outputs"):

1. **Ledgers.** Every folder gush3r writes holds a *ledger*: a JSON file whose ``format``
   starts with ``gush3r-`` and whose ``files`` lists, relative to the folder, every file it
   wrote (``manifest.json`` for a reconstruction, ``summary.json`` for what ``gush3r
   reconstruct`` adds beside it, ``demo.json``, ``frames.json`` for ``gush3r convert``).
   :func:`owned_files` is their union; :func:`foreign_entries` is everything else in the folder
   (a user's notes, a folder of frames), which makes a replacement refuse before any work,
   naming it; :func:`remove_owned` deletes only what the ledgers list.
2. **One writer.** :func:`output_lock` takes an advisory lock (``fcntl.flock``) on
   ``.NAME.gush3r-lock`` beside the output for as long as the writer runs; a second writer,
   in another process, fails at once naming the holder (pid, command, start time). The kernel
   drops the lock of a process that dies, so a stale lock file is simply taken over. Within one
   process the lock is re-entrant (a command and the library objects it drives share it).
3. **Checks first.** :func:`check_can_write` creates and removes a probe file where the output
   goes and compares the free space with an estimate, so that a read-only, full or forbidden
   file system is reported before the first frame, naming the OS cause (:func:`os_cause`).
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import re
import shutil
import socket
import sys
import tempfile
import threading
import time
from collections.abc import Iterable, Iterator
from pathlib import Path

__all__ = ["HeldLock", "LEDGER_PREFIX", "OutputLocked", "check_can_write", "check_new_file",
           "describe_entries", "foreign_entries", "is_inside", "lock_path", "os_cause",
           "output_lock", "owned_files", "read_ledger", "remove_owned", "replace_owned",
           "transient_name"]

#: the ``format`` of every ledger starts with this
LEDGER_PREFIX = "gush3r-"

_LOCK_SUFFIX = ".gush3r-lock"
#: names gush3r uses beside an output while writing it (never foreign, never removed here)
_TRANSIENT = re.compile(r"^\..+\.(gush3r-lock|partial|old)$|^\..+\.probe\..*$")


class OutputLocked(OSError):
    """Another process is writing the same output."""


def os_cause(exc: OSError) -> str:
    """The OS's own words for ``exc`` (``"Read-only file system"``, ``"No space left on
    device"``, ``"Permission denied"``), from its errno; else its message."""
    if exc.errno:
        return os.strerror(exc.errno)
    return str(exc) or type(exc).__name__


def _megabytes(n: float) -> str:
    return f"{n / 1e9:.1f} GB" if n >= 1e9 else f"{n / 1e6:.0f} MB"


def _existing_ancestor(path: Path) -> Path:
    p = path
    while not p.exists() and p != p.parent:
        p = p.parent
    return p


def check_can_write(path: str | os.PathLike, need_bytes: int = 0, *, what: str = "the output"
                    ) -> None:
    """Fail now, naming the cause, if ``path`` (a folder to create or fill, or a file to
    write) cannot be written: its folder is missing, the file system is read-only or full,
    permission is denied, or fewer than ``need_bytes`` are free there.

    A probe file is created, written, synced and removed in the folder that will hold the
    output (``path`` itself if it is an existing folder, else its parent), so nothing is left
    behind.

    Raises:
        FileNotFoundError: the parent folder does not exist.
        OSError: with the OS cause (errno kept), naming the folder and ``what``.
    """
    path = Path(path)
    folder = path if path.is_dir() else path.parent
    if not folder.is_dir():
        raise FileNotFoundError(f"cannot write {path}: folder {folder} does not exist")
    try:
        fd, probe = tempfile.mkstemp(dir=folder, prefix=f".{path.name}.probe.")
    except OSError as exc:
        raise OSError(exc.errno, f"cannot write {what} in {folder}: {os_cause(exc)}") from None
    try:
        os.write(fd, b"gush3r probe\n")
        os.fsync(fd)
    except OSError as exc:
        raise OSError(exc.errno, f"cannot write {what} in {folder}: {os_cause(exc)}") from None
    finally:
        os.close(fd)
        with contextlib.suppress(OSError):
            os.unlink(probe)
    if need_bytes > 0:
        free = shutil.disk_usage(folder).free
        if free < need_bytes:
            raise OSError(errno.ENOSPC, f"cannot write {what} in {folder}: it needs about "
                                        f"{_megabytes(need_bytes)} and only {_megabytes(free)} "
                                        "are free there (No space left on device)")


def check_new_file(path: str | os.PathLike, *, overwrite: bool, option: str = "--overwrite"
                   ) -> Path:
    """``path`` if a command may write the file there: new, or existing and ``overwrite``;
    a folder in the way, or an existing file without ``overwrite``, is an error naming it and
    the option. The folder must exist and be writable (:func:`check_can_write`)."""
    path = Path(path)
    if path.is_dir():
        raise IsADirectoryError(f"{path} is a folder: give a file name")
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path} exists: give {option} to replace it, or another name")
    check_can_write(path, what=str(path.name))
    return path


def is_inside(path: str | os.PathLike, folder: str | os.PathLike) -> bool:
    """Whether ``path`` is ``folder`` or lies inside it (symbolic links resolved)."""
    p, f = Path(path).expanduser().resolve(), Path(folder).expanduser().resolve()
    return p == f or f in p.parents


def transient_name(name: str) -> bool:
    """Whether ``name`` is one gush3r uses beside an output while writing it (a lock, a
    partial or old copy of a result, a probe)."""
    return bool(_TRANSIENT.match(name))


# -- ledgers ------------------------------------------------------------------------------------
def read_ledger(path: Path) -> dict | None:
    """The ledger in ``path`` (a JSON object whose ``format`` starts with ``gush3r-``), or None
    when the file is missing, unreadable or not one."""
    try:
        d = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return None
    if not isinstance(d, dict) or not str(d.get("format", "")).startswith(LEDGER_PREFIX):
        return None
    return d


def _safe_relative(name: object) -> str | None:
    """``name`` as a clean relative path inside a folder, or None (absolute, ``..``)."""
    if not isinstance(name, str) or not name:
        return None
    p = Path(name)
    if p.is_absolute() or ".." in p.parts:
        return None
    return p.as_posix()


def owned_files(folder: str | os.PathLike, extra: Iterable[str] = ()) -> set[str]:
    """Every file of ``folder`` gush3r wrote, relative paths (POSIX): the ledgers at its top
    level, what each lists in ``files``, and ``extra`` (what a caller knows it owns, e.g. an
    older ledger's files). Names that would leave the folder are ignored."""
    folder = Path(folder)
    owned = {n for n in (_safe_relative(e) for e in extra) if n}
    if not folder.is_dir():
        return owned
    for p in folder.glob("*.json"):
        d = read_ledger(p)
        if d is None:
            continue
        owned.add(p.name)
        files = d.get("files")
        if isinstance(files, list):
            owned.update(n for n in (_safe_relative(f) for f in files) if n)
    return owned


def _walk(folder: Path) -> Iterator[tuple[str, Path, bool]]:
    """``(relative path, path, is an empty folder)`` of every file, link and empty folder."""
    for root, dirs, files in os.walk(folder, followlinks=False):
        r = Path(root)
        for d in list(dirs):
            p = r / d
            if p.is_symlink():  # a link to a folder is an entry, never followed
                dirs.remove(d)
                yield p.relative_to(folder).as_posix(), p, False
            elif not any(p.iterdir()):
                yield p.relative_to(folder).as_posix(), p, True
        for f in files:
            p = r / f
            yield p.relative_to(folder).as_posix(), p, False


def foreign_entries(folder: str | os.PathLike, owned: set[str]) -> list[str]:
    """What is in ``folder`` that gush3r did not write: files (and links, and empty folders
    that hold no owned file's path) not in ``owned``; gush3r's transient names at the top
    level are not counted. Sorted relative paths."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    owned_dirs = {p.as_posix() for n in owned for p in Path(n).parents}
    out = []
    for rel, _, empty_dir in _walk(folder):
        if "/" not in rel and transient_name(rel):
            continue
        if (rel in owned_dirs) if empty_dir else (rel in owned):
            continue
        out.append(rel)
    return sorted(out)


def describe_entries(names: list[str], limit: int = 4) -> str:
    """``"a, b, c, d and 3 more"``."""
    shown = ", ".join(names[:limit])
    return shown + (f" and {len(names) - limit} more" if len(names) > limit else "")


def replace_owned(folder: str | os.PathLike, owned: set[str], *, what: str) -> int:
    """Make way for a new output in ``folder``, which holds ``what`` (e.g. "a previous gush3r
    demo"): refuse, naming them, if anything in it is not in ``owned``; else remove the
    owned files (:func:`remove_owned`) and return how many went."""
    foreign = foreign_entries(folder, owned)
    if foreign:
        raise FileExistsError(f"{folder} holds {what} and also files gush3r did not write "
                              f"({describe_entries(foreign)}): replacing it would delete them; "
                              "move them out or choose another folder; nothing was written")
    return remove_owned(folder, owned)


def remove_owned(folder: str | os.PathLike, owned: set[str]) -> int:
    """Delete the files of ``folder`` listed in ``owned`` (relative paths), then the folders
    they leave empty (never ``folder`` itself); returns how many files went. Nothing else is
    touched."""
    folder = Path(folder)
    n = 0
    dirs: set[Path] = set()
    for rel in sorted(owned):
        p = folder / rel
        if p.is_file() or p.is_symlink():
            p.unlink()
            n += 1
        dirs.update(q for q in (folder / rel).parents if q != folder and folder in q.parents)
    for d in sorted(dirs, key=lambda q: len(q.parts), reverse=True):
        with contextlib.suppress(OSError):  # not empty: something else is in it
            d.rmdir()
    return n


# -- one writer ---------------------------------------------------------------------------------
def lock_path(output: str | os.PathLike) -> Path:
    """The lock file of ``output``: ``.NAME.gush3r-lock`` beside it (a result folder itself is
    replaced by renames, so its lock cannot live inside)."""
    out = Path(output).expanduser().resolve()
    return out.with_name(f".{out.name}{_LOCK_SUFFIX}")


_held: dict[Path, list] = {}  # lock path -> [fd, count]
_held_guard = threading.Lock()


def _holder_text(path: Path) -> str:
    try:
        d = json.loads(path.read_text(encoding="utf-8"))
        started = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(float(d["started"])))
        pid = int(d["pid"])
        alive = _pid_alive(pid) if d.get("host") == socket.gethostname() else True
        state = "" if alive else "; it is no longer running, but a process it started still " \
                                 "holds the lock"
        return f"pid {pid} on {d.get('host')}, {d.get('command')}, started {started}{state}"
    except (OSError, ValueError, KeyError, TypeError, json.JSONDecodeError):
        return "another process"


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _command_line() -> str:
    name = Path(sys.argv[0]).name if sys.argv and sys.argv[0] else "python"
    return " ".join([name, *sys.argv[1:3]])[:120]


def _acquire(path: Path, output: Path, command: str | None) -> int:
    import fcntl

    if not path.parent.is_dir():
        raise FileNotFoundError(f"cannot write {output}: folder {path.parent} does not exist")
    while True:
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            raise OSError(exc.errno, f"cannot lock {output} (for one writer at a time): "
                                     f"cannot create {path}: {os_cause(exc)}") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise OutputLocked(errno.EAGAIN, f"{output} is being written by {_holder_text(path)}"
                                             ": wait for it to finish, or write elsewhere") \
                from None
        except OSError as exc:  # a file system without flock: go on without the guard
            if exc.errno not in (errno.ENOLCK, errno.EOPNOTSUPP, errno.ENOSYS):
                os.close(fd)
                raise
        try:  # the holder before us may have removed the file while we waited to open it
            same = os.fstat(fd).st_ino == os.stat(path).st_ino
        except FileNotFoundError:
            same = False
        if not same:
            os.close(fd)
            continue
        info = {"pid": os.getpid(), "host": socket.gethostname(), "started": time.time(),
                "command": command or _command_line(), "output": str(output)}
        os.ftruncate(fd, 0)
        os.write(fd, json.dumps(info).encode())
        return fd


@contextlib.contextmanager
def output_lock(output: str | os.PathLike, command: str | None = None) -> Iterator[Path]:
    """Hold the one-writer lock of ``output`` (a folder or file, existing or not) while the
    block runs; yields the lock file's path. Re-entrant within a process.

    Raises:
        OutputLocked: another process holds it (the message names it: pid, command, start).
    """
    out = Path(output).expanduser().resolve()
    path = lock_path(out)
    with _held_guard:
        entry = _held.get(path)
        if entry is not None:
            entry[1] += 1
        else:
            _held[path] = [_acquire(path, out, command), 1]
    try:
        yield path
    finally:
        with _held_guard:
            entry = _held[path]
            entry[1] -= 1
            if entry[1] == 0:
                del _held[path]
                with contextlib.suppress(OSError):
                    os.unlink(path)  # while still held: a waiter re-checks the inode
                os.close(entry[0])


class HeldLock:
    """:func:`output_lock` held until :meth:`release` (or garbage collection): for objects
    that write an output over many calls (``StreamingReconstructor(out=)``)."""

    def __init__(self, output: str | os.PathLike, command: str | None = None) -> None:
        self._cm = output_lock(output, command)
        self.path = self._cm.__enter__()
        import weakref

        self._finalizer = weakref.finalize(self, self._cm.__exit__, None, None, None)

    def release(self) -> None:
        self._finalizer()

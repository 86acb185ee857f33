"""A folder replaced as a whole: the new one is written aside and swapped in by two renames.

::

    with replace_folder(target) as tmp:
        ...write the new folder's files into tmp...

Beside ``target`` (same parent, so the renames are atomic) it uses two names:

* ``.NAME.partial``: the new folder while it is written; the mark file ``.gush3r-partial`` is
  written into it first, and only a folder holding that mark is ever promoted or removed as a
  leftover.
* ``.NAME.old``: the previous folder, between the two renames (``NAME -> .NAME.old``,
  ``.NAME.partial -> NAME``); it is removed once the new folder is in place.

On success the reader sees either the old folder or the new one; on failure (an exception in
the block, a full disk) the partial folder is removed and ``target`` is left untouched. A
process killed between the two renames leaves no ``NAME``, but a finished ``.NAME.partial`` or
the ``.NAME.old``: :func:`recover` finishes or undoes that swap (:func:`replace_folder` and the
readers call it first).

A user's data is never deleted: the previous folder is replaced only if every file in it is
gush3r's (its ledgers list it, :func:`gush3r.io.outputs.owned_files`), checked before the work
and again just before the swap; its removal deletes only the listed files and the folders left
empty, and a file that is not listed stays where it is.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import warnings
from collections.abc import Callable, Iterator
from pathlib import Path

from gush3r.io.outputs import (
    describe_entries,
    foreign_entries,
    output_lock,
    owned_files,
    read_ledger,
    remove_owned,
)

__all__ = ["PARTIAL_MARK", "foreign_files", "has_ledger", "link_or_copy", "old_path",
           "partial_path", "recover", "replace_folder"]

#: written first into every ``.NAME.partial`` folder: only a folder with it is ever promoted
#: to ``NAME`` or removed as a leftover
PARTIAL_MARK = ".gush3r-partial"

#: ``folder -> whether it is a folder of the kind being written`` (e.g. a reconstruction)
IsOurs = Callable[[Path], bool]
#: ``folder -> the relative paths of its files gush3r wrote``
Owned = Callable[[Path], set[str]]


def partial_path(target: str | os.PathLike) -> Path:
    """``.NAME.partial`` beside ``target``: where its new content is written."""
    t = Path(target)
    return t.with_name(f".{t.name}.partial")


def old_path(target: str | os.PathLike) -> Path:
    """``.NAME.old`` beside ``target``: the previous folder between the two renames."""
    t = Path(target)
    return t.with_name(f".{t.name}.old")


def has_ledger(folder: Path) -> bool:
    """Whether ``folder`` holds a gush3r ledger at its top level (the default test that a
    folder is gush3r's, :func:`gush3r.io.outputs.read_ledger`)."""
    return folder.is_dir() and any(read_ledger(p) is not None for p in folder.glob("*.json"))


def link_or_copy(src: str | os.PathLike, dst: str | os.PathLike) -> None:
    """``dst`` as a hard link to ``src`` (a file that did not change between two versions of a
    folder costs no space), or a copy where the file system cannot link."""
    try:
        os.link(src, dst)
    except OSError:
        shutil.copy2(src, dst)


def _is_our_partial(folder: Path) -> bool:
    return folder.is_dir() and not folder.is_symlink() and (folder / PARTIAL_MARK).is_file()


def foreign_files(folder: Path, owned: Owned) -> list[str]:
    """What in ``folder`` is not gush3r's: files and links its ledgers do not list (empty
    folders hold no data and are not counted)."""
    names = owned(folder) | {PARTIAL_MARK}
    out = []
    for rel in foreign_entries(folder, names):
        p = folder / rel
        if not (p.is_dir() and not p.is_symlink()):
            out.append(rel)
    return out


def _remove_aside(old: Path, owned: Owned) -> bool:
    """Delete the folder moved aside: the files its ledgers list, then the folders left empty,
    then itself. A file that is not listed stays (with a warning naming it); returns whether
    the folder went."""
    remove_owned(old, owned(old) | {PARTIAL_MARK})
    for root, dirs, _ in os.walk(old, topdown=False, followlinks=False):
        for d in dirs:
            p = Path(root) / d
            if not p.is_symlink():
                with contextlib.suppress(OSError):  # not empty: a file nobody listed
                    p.rmdir()
    try:
        old.rmdir()
    except OSError:
        left = sorted(p.relative_to(old).as_posix() for p in old.rglob("*"))
        warnings.warn(f"{old} was kept: it holds files gush3r did not write "
                      f"({describe_entries(left)}); move them out and delete it",
                      stacklevel=3)
        return False
    return True


def recover(target: str | os.PathLike, *, is_ours: IsOurs = has_ledger,
            owned: Owned = owned_files) -> None:
    """Finish or undo a swap of ``target`` cut between its two renames, and remove a stale
    ``.NAME.old``.

    With ``target`` missing, a finished ``.NAME.partial`` (it holds the mark and ``is_ours``)
    becomes ``target``, else a ``.NAME.old`` that ``is_ours`` goes back; with ``target``
    present, a ``.NAME.old`` that ``is_ours`` is removed (only its listed files, ``owned``).
    Folders that are not gush3r's are never touched.
    """
    out = Path(target)
    partial, old = partial_path(out), old_path(out)
    if not out.exists():
        if _is_our_partial(partial) and is_ours(partial):
            os.replace(partial, out)
            (out / PARTIAL_MARK).unlink(missing_ok=True)
        elif old.is_dir() and not old.is_symlink() and is_ours(old):
            os.replace(old, out)
    elif out.is_dir() and (out / PARTIAL_MARK).is_file():  # cut after the second rename
        (out / PARTIAL_MARK).unlink()
    if out.exists() and old.is_dir() and not old.is_symlink() and is_ours(old):
        _remove_aside(old, owned)


def _check_replaceable(out: Path, owned: Owned) -> None:
    if out.exists() and not out.is_dir():
        raise FileExistsError(f"{out} is an existing file, not a folder: choose another "
                              "output")
    if out.is_dir():
        foreign = foreign_files(out, owned)
        if foreign:
            raise FileExistsError(f"{out} holds files gush3r did not write "
                                  f"({describe_entries(foreign)}): replacing it would delete "
                                  "them; move them out or choose another folder; nothing was "
                                  "written")


@contextlib.contextmanager
def replace_folder(target: str | os.PathLike, *, is_ours: IsOurs = has_ledger,
                   owned: Owned = owned_files, command: str | None = None,
                   what: str = "folder") -> Iterator[Path]:
    """Replace the folder ``target`` (or create it) with what the block writes into the
    folder it is given (see the module docstring), holding ``target``'s one-writer lock
    (:func:`gush3r.io.outputs.output_lock`, re-entrant) throughout.

    Args:
        target: the folder (symbolic links are resolved: a link to scratch space is written
            through); its parent must exist.
        is_ours: whether a folder is one of this kind (what :func:`recover` may promote or
            remove); default: it holds a gush3r ledger.
        owned: the files of a folder gush3r wrote (relative paths); the previous ``target``
            is replaced only if it holds nothing else, and only those are deleted.
        command: named in the lock file (who is writing).
        what: what ``target`` is, for the errors (``"is not a gush3r result"``).

    Yields:
        The empty ``.NAME.partial`` folder (with only the mark file) to write into.

    Raises:
        FileExistsError: ``target`` is a file, or holds files gush3r did not write (before
            the block, or by the time of the swap: then the new folder is dropped), or a
            ``.NAME.partial`` / ``.NAME.old`` that is not gush3r's is in the way; ``target``
            is untouched.
        FileNotFoundError: ``target``'s parent folder does not exist.
    """
    out = Path(target).expanduser().resolve()
    if not out.parent.is_dir():
        raise FileNotFoundError(f"cannot write {out}: folder {out.parent} does not exist")
    with output_lock(out, command):
        recover(out, is_ours=is_ours, owned=owned)
        _check_replaceable(out, owned)
        tmp, old = partial_path(out), old_path(out)
        if old.exists() or old.is_symlink():
            raise FileExistsError(f"{old} is in the way and is not a gush3r {what}: move it "
                                  "away")
        if tmp.exists() or tmp.is_symlink():
            if not _is_our_partial(tmp):
                raise FileExistsError(f"{tmp} is in the way and is not a gush3r partial save: "
                                      "move it away")
            shutil.rmtree(tmp)  # an unfinished write of ours: everything in it is ours
        try:
            tmp.mkdir()
            (tmp / PARTIAL_MARK).write_text("an unfinished gush3r write\n")
            yield tmp
            _check_replaceable(out, owned)  # a file dropped in meanwhile is not lost
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        moved = out.exists()
        if moved:
            os.replace(out, old)
        try:
            os.replace(tmp, out)
        except BaseException:
            if moved:
                os.replace(old, out)
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        (out / PARTIAL_MARK).unlink()
        if moved:
            _remove_aside(old, owned)

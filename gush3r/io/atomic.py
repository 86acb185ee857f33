"""Atomic file writes: write a temporary file in the target folder, then ``os.replace``."""

from __future__ import annotations

import contextlib
import os
import stat
import tempfile
from collections.abc import Iterable
from pathlib import Path

__all__ = ["atomic_write_bytes"]


def atomic_write_bytes(path: str | os.PathLike[str], chunks: Iterable[bytes | memoryview]) -> Path:
    """Write ``chunks`` to ``path`` so that readers see either the old file or the new one.

    The bytes go to a temporary file next to ``path`` (same folder, so the final
    ``os.replace`` is an atomic rename on POSIX and Windows), which is flushed and fsynced
    before the rename. If anything fails (including an exception raised while producing
    ``chunks``) the temporary file is removed, an existing ``path`` is left untouched and the
    exception propagates. An existing file's permission bits are kept; a new file gets 0o644.

    Args:
        path: destination file; its folder must exist.
        chunks: the content, in order.

    Returns:
        ``path`` as a :class:`~pathlib.Path`.
    """
    path = Path(path)
    folder = path.parent
    if not folder.is_dir():
        raise FileNotFoundError(f"cannot write {path}: folder {folder} does not exist")
    if path.is_dir():
        raise IsADirectoryError(f"cannot write {path}: it is a folder")
    try:
        mode = stat.S_IMODE(path.stat().st_mode)
    except FileNotFoundError:
        mode = 0o644
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            for chunk in chunks:
                f.write(chunk)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, mode)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    return path

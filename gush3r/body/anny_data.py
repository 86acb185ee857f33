"""The data of the Anny body model: ``anny``'s own build of it (first use, about a minute) and
the cache folder that keeps it, read by :class:`~gush3r.body.anny.AnnyBody`.

``anny`` (NAVER LABS, Apache-2.0 code, CC0 data) is an optional package: it is imported here
only when a model is loaded (:func:`import_anny` says how to install it). The first load builds
the model data into :func:`anny_cache_dir` under a file lock (processes sharing the cache wait
for one build), then removes the build's intermediate files; later loads read the 51 MB that
remain.
"""

from __future__ import annotations

import contextlib
import os
from pathlib import Path

from gush3r.cache import cache_root

__all__ = ["anny_cache_dir", "import_anny", "load_anny_model"]

#: the ``anny.Anny`` configuration :class:`~gush3r.body.anny.AnnyBody` is built on
_ANNY_CONFIG = dict(rig="anny", topology="anny", phenotypes="default", local_changes="none",
                    facial_actions="none", pose_parameterization="local-ref",
                    skinning_method="lbs")


def anny_cache_dir(cache_dir: str | os.PathLike | None = None) -> Path:
    """Folder where ``anny`` keeps its built model data: ``cache_dir`` if given, else
    ``$GUSH3R_CACHE_DIR/anny``, else ``~/.cache/gush3r/anny``. (``anny``'s own default,
    ``$ANNY_CACHE_DIR`` or ``~/.cache/anny``, is not used; pass it as ``cache_dir`` to reuse
    an existing ``anny`` cache.)"""
    if cache_dir is not None:
        return Path(cache_dir).expanduser()
    return cache_root() / "anny"


def import_anny():
    """The ``anny`` package (with ``anny.models.phenotype`` and ``anny.paths`` loaded).

    Raises:
        ImportError: ``anny`` is not installed; the message says how to install it.
    """
    try:
        import anny
        import anny.models.phenotype
        import anny.paths
    except ImportError as err:
        raise ImportError(
            "AnnyBody needs the optional package 'anny' (Apache-2.0 code, CC0 data): "
            "pip install anny   (or: pip install 'gush3r[body]')"
        ) from err
    return anny


@contextlib.contextmanager
def _build_lock(folder: Path):
    """Serialises the first build between processes (e.g. torchrun ranks) that share a cache:
    ``anny`` writes its cache files in place, so a second process could read half a file."""
    folder.mkdir(parents=True, exist_ok=True)
    try:
        import fcntl
    except ImportError:  # not POSIX: no lock
        yield
        return
    with open(folder / ".gush3r-build.lock", "a+") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


#: what anny's cache keeps after a build that our configuration reads again; the other files
#: (``build_model_data_*``, ``load_data_*``: about 0.78 GB) are intermediates of that build
_COMPACT = "build_compact_model_data_*.safetensors"
_INTERMEDIATE = ("build_model_data_*.safetensors", "load_data_*.safetensors")


def _drop_intermediates(cache_dir: Path) -> int:
    """Remove the build's intermediate files (once the compact model data they make is there;
    ``$GUSH3R_ANNY_KEEP_BUILD=1`` keeps them); returns the bytes freed."""
    if os.environ.get("GUSH3R_ANNY_KEEP_BUILD") == "1":
        return 0
    freed = 0
    for folder in (p for p in cache_dir.iterdir() if p.is_dir()):
        if not any(folder.glob(_COMPACT)):
            continue
        for pattern in _INTERMEDIATE:
            for f in folder.glob(pattern):
                freed += f.stat().st_size
                f.unlink()
    return freed


def load_anny_model(cache_dir: Path):
    """``anny.Anny`` with our configuration (float64, CPU), built or loaded from ``cache_dir``.
    ``anny``'s cache path is a process-wide setting: it is set for the build and restored.
    The first build says so, and leaves only the 51 MB of model data that later loads read."""
    import sys
    import time

    anny = import_anny()
    previous = anny.paths.get_anny_cache_path()
    with _build_lock(cache_dir):
        fresh = not any(cache_dir.glob(f"*/{_COMPACT}"))
        if fresh:
            print(f"gush3r: building the Anny body model's data into {cache_dir} (first use, "
                  "about a minute; once)", file=sys.stderr, flush=True)
        t0 = time.perf_counter()
        anny.paths.set_anny_cache_path(cache_dir)
        try:
            model = anny.Anny(**_ANNY_CONFIG)
        finally:
            anny.paths.set_anny_cache_path(previous)
        if fresh:
            freed = _drop_intermediates(cache_dir)
            print(f"gush3r: Anny's data built in {time.perf_counter() - t0:.0f} s "
                  f"({freed / 1e6:.0f} MB of intermediate files removed)", file=sys.stderr,
                  flush=True)
        return model

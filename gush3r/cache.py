"""The one folder where gush3r keeps what it builds on first use (compiled extensions, body
model data): ``$GUSH3R_CACHE_DIR`` if set, else ``~/.cache/gush3r``."""

from __future__ import annotations

import os
from pathlib import Path


def cache_root() -> Path:
    """``$GUSH3R_CACHE_DIR`` (``~`` expanded) if set, else ``~/.cache/gush3r``."""
    root = os.environ.get("GUSH3R_CACHE_DIR")
    return Path(root).expanduser() if root else Path.home() / ".cache" / "gush3r"

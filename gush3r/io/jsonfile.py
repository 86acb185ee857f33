"""Reading JSON files with errors that name the file."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

__all__ = ["read_json"]


def read_json(path: str | os.PathLike) -> Any:
    """The JSON document in ``path``: :class:`ValueError` naming the file when it is not valid
    UTF-8 JSON (the caller checks it exists)."""
    path = Path(path)
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path}: not valid JSON ({exc})") from None

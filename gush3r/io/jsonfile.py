"""JSON files: reading with errors that name the file, writing atomically."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

__all__ = ["read_json", "write_json"]


def read_json(path: str | os.PathLike) -> Any:
    """The JSON document in ``path``: :class:`ValueError` naming the file when it is not valid
    UTF-8 JSON (the caller checks it exists)."""
    path = Path(path)
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path}: not valid JSON ({exc})") from None


def write_json(path: str | os.PathLike, obj: Any) -> Path:
    """``obj`` as indented JSON in ``path``, atomically; numpy scalars and torch tensors
    become numbers and lists (anything else JSON cannot hold is a TypeError naming its
    type)."""
    import numpy as np
    import torch

    from gush3r.io.atomic import atomic_write_bytes

    def default(x):
        if isinstance(x, (np.generic, torch.Tensor)):
            return x.item() if getattr(x, "ndim", 0) == 0 else x.tolist()
        raise TypeError(f"not JSON: {type(x).__name__}")

    return atomic_write_bytes(path, [json.dumps(obj, indent=1, default=default).encode()])

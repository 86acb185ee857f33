"""Saving nested state (dataclasses of tensors, numbers, strings, lists, dicts) without pickle.

:func:`save_state` writes two files: ``NAME.safetensors`` with every tensor and ``NAME.json``
with the structure, in which a dataclass is ``{"__dataclass__": "module.QualName", "fields":
{...}}`` and a tensor ``{"__tensor__": key}`` (a tensor reached twice is stored once).
:func:`load_state` rebuilds it, constructing only dataclasses defined in ``gush3r`` modules
(``cls(**fields)``): nothing else is imported or called, so a state file cannot run code.
Both files are written atomically, the JSON last, and carry the same random tag, so a pair
cut by a crash is refused.
"""

from __future__ import annotations

import dataclasses
import importlib
import json
import os
import secrets
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import save
from torch import Tensor

from gush3r.io.atomic import atomic_write_bytes
from gush3r.io.jsonfile import read_json

__all__ = ["load_state", "save_state", "state_files"]


def state_files(path: str | os.PathLike) -> tuple[Path, Path]:
    """``(NAME.json, NAME.safetensors)`` of a state saved at ``path`` (suffix ignored)."""
    p = Path(path)
    stem = p.with_suffix("") if p.suffix in (".json", ".safetensors") else p
    return stem.with_name(stem.name + ".json"), stem.with_name(stem.name + ".safetensors")


def _encode(obj: Any, tensors: dict[str, Tensor], where: str) -> Any:
    if isinstance(obj, Tensor):
        key = f"t{id(obj)}"  # a tensor reached twice is stored once
        if key not in tensors:
            tensors[key] = obj.detach().cpu().contiguous().clone()
        return {"__tensor__": key}
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        cls = type(obj)
        return {"__dataclass__": f"{cls.__module__}.{cls.__qualname__}",
                "fields": {f.name: _encode(getattr(obj, f.name), tensors, f"{where}.{f.name}")
                           for f in dataclasses.fields(obj)}}
    if isinstance(obj, dict):
        if not all(isinstance(k, str) for k in obj):
            return {"__intdict__": [[_key(k, where), _encode(v, tensors, where)]
                                    for k, v in obj.items()]}
        return {k: _encode(v, tensors, f"{where}.{k}") for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        items = [_encode(v, tensors, f"{where}[{i}]") for i, v in enumerate(obj)]
        return {"__tuple__": items} if isinstance(obj, tuple) else items
    if obj is None or isinstance(obj, (bool, int, float, str)):
        return obj
    raise TypeError(f"save_state: {where} is a {type(obj).__name__}, which a state file cannot "
                    "hold (tensors, numbers, strings, lists, dicts and dataclasses only)")


def _key(k: Any, where: str) -> int:
    if isinstance(k, bool) or not isinstance(k, int):
        raise TypeError(f"save_state: {where} has a key {k!r}; only str or int keys")
    return k


def save_state(path: str | os.PathLike, state: Any) -> tuple[Path, Path]:
    """Write ``state`` to ``NAME.safetensors`` + ``NAME.json`` (see the module docstring)."""
    js, st = state_files(path)
    tensors: dict[str, Tensor] = {}
    tree = _encode(state, tensors, "state")
    pair = secrets.token_hex(8)  # both files carry it: a crash between them is detected
    atomic_write_bytes(st, [save(tensors or {"_": torch.zeros(0)}, metadata={"pair": pair})])
    atomic_write_bytes(js, [json.dumps({"format": "gush3r-state", "version": 1, "pair": pair,
                                        "tree": tree}).encode()])
    return js, st


def _class(name: str, where: str) -> type:
    module, _, qual = name.rpartition(".")
    if not (module == "gush3r" or module.startswith("gush3r.")):
        raise ValueError(f"{where}: refusing to build {name!r}: not a gush3r class")
    try:
        obj: Any = importlib.import_module(module)
        for part in qual.split("."):
            obj = getattr(obj, part)
    except (ImportError, AttributeError):
        raise ValueError(f"{where}: {name!r} does not exist in this gush3r (a state written "
                         "by another version?)") from None
    if not (isinstance(obj, type) and dataclasses.is_dataclass(obj)):
        raise ValueError(f"{where}: refusing to build {name!r}: not a dataclass")
    return obj


def _decode(node: Any, tensors: dict[str, Tensor], where: str) -> Any:
    if isinstance(node, dict):
        if "__tensor__" in node:
            key = node["__tensor__"]
            if key not in tensors:
                raise ValueError(f"{where}: tensor {key!r} missing from the .safetensors file")
            return tensors[key]
        if "__dataclass__" in node:
            cls = _class(node["__dataclass__"], where)
            fields = {k: _decode(v, tensors, where) for k, v in node["fields"].items()}
            try:
                return cls(**fields)
            except TypeError as exc:
                raise ValueError(f"{where}: cannot rebuild {node['__dataclass__']} ({exc})"
                                 ) from None
        if "__tuple__" in node:
            return tuple(_decode(v, tensors, where) for v in node["__tuple__"])
        if "__intdict__" in node:
            return {int(k): _decode(v, tensors, where) for k, v in node["__intdict__"]}
        return {k: _decode(v, tensors, where) for k, v in node.items()}
    if isinstance(node, list):
        return [_decode(v, tensors, where) for v in node]
    return node


def load_state(path: str | os.PathLike, map_location: str | torch.device = "cpu") -> Any:
    """Read a state written by :func:`save_state`. Errors name the file."""
    js, st = state_files(path)
    for f in (js, st):
        if not f.is_file():
            raise FileNotFoundError(f"state file {f} does not exist")
    doc = read_json(js)
    if not isinstance(doc, dict) or doc.get("format") != "gush3r-state":
        raise ValueError(f"{js}: not a gush3r state file")
    try:
        with safe_open(str(st), framework="pt", device=str(map_location)) as f:
            pair = (f.metadata() or {}).get("pair")
            tensors = {k: f.get_tensor(k) for k in f.keys()}
    except (SafetensorError, OSError) as exc:
        raise ValueError(f"{st}: not a readable safetensors file ({exc})") from None
    if pair != doc.get("pair"):
        raise ValueError(f"{js} and {st} were not written together (an interrupted save?)")
    return _decode(doc["tree"], tensors, str(js))

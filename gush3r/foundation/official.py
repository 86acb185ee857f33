"""Loading official Human3R checkpoints, and converting them to safetensors (our form of a
network's weights, which :func:`save_safetensors` also writes for a trained prior).

An official ``.pth`` is a pickled dict with ``model`` (the state dict) and ``args`` (the
training config; ``args.model`` is the constructor string
``ARCroco3DStereo(ARCroco3DStereoConfig(...))``). Reading it runs Python's pickle
(``weights_only=False``), which can execute code from the file: only load files you trust, and
convert them once with ``gush3r convert`` to a ``.safetensors`` file (tensors plus our config as
JSON metadata), which loads without pickle.

We never ``eval`` the constructor string: its keyword arguments are read with :mod:`ast`
(literals, tuples and ``inf`` only). Names are mapped (a ``module.`` prefix from DDP is
dropped), floating tensors are cast to float32, and the state dict is loaded **strictly**: every
missing, unexpected or mis-shaped entry is reported in one message (the official loader uses
``strict=False`` and silently keeps random weights for missing keys).

:func:`read_checkpoint` gives a file's layout and state dict and :func:`materialize` loads them
into a network the caller builds; ``Human3R.from_official`` (:mod:`gush3r.foundation.human3r`)
builds itself from them, so this module never imports the streaming model.
"""

from __future__ import annotations

import ast
import io
import json
import math
import os
import pickle
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

import torch
from torch import Tensor

from gush3r.foundation.config import Human3RConfig
from gush3r.foundation.network import Human3RNet
from gush3r.foundation.presets import PRESETS
from gush3r.foundation.presets import preset as get_preset

Net = TypeVar("Net", bound=Human3RNet)

SAFETENSORS_FORMAT = "gush3r-human3r-v1"


class CheckpointError(ValueError):
    """A checkpoint that cannot be loaded (message says which file and why)."""


# -- reading the pickle -----------------------------------------------------------------------
class _Stub:
    """Stand-in for classes of the training environment (omegaconf, argparse ...)."""

    def __init__(self, *args, **kwargs) -> None:
        self._args = args
        self._kwargs = kwargs

    def __setstate__(self, state) -> None:
        self._state = state

    # containers of the training environment (dict / list subclasses) are filled by pickle
    # with item assignment and appends
    def __setitem__(self, key, value) -> None:
        self.__dict__.setdefault("_items", {})[key] = value

    def append(self, value) -> None:
        self.__dict__.setdefault("_list", []).append(value)

    def extend(self, values) -> None:
        self.__dict__.setdefault("_list", []).extend(values)

    def __call__(self, *args, **kwargs):  # reducers that are functions
        return _Stub(*args, **kwargs)


class _PermissiveUnpickler(pickle.Unpickler):
    def find_class(self, module: str, name: str):
        if module.startswith("torch") or module in ("collections", "numpy", "numpy.core.multiarray",
                                                    "numpy._core.multiarray", "builtins",
                                                    "_codecs", "argparse"):
            try:
                return super().find_class(module, name)
            except (ImportError, AttributeError):
                pass
        try:
            return super().find_class(module, name)
        except (ImportError, AttributeError):
            return type(name, (_Stub,), {"__module__": "gush3r_stub." + module})


class _PermissivePickle:
    Unpickler = _PermissiveUnpickler
    load = staticmethod(pickle.load)
    loads = staticmethod(pickle.loads)
    dump = staticmethod(pickle.dump)
    dumps = staticmethod(pickle.dumps)
    __name__ = "gush3r_permissive_pickle"


def _find_model_string(obj: Any, depth: int = 0) -> str | None:
    if depth > 12:
        return None
    if isinstance(obj, str):
        return obj if "ARCroco3DStereoConfig(" in obj else None
    if isinstance(obj, dict):
        items = list(obj.items())
        for k, v in items:  # prefer an entry called "model"
            if k == "model" and isinstance(v, str):
                found = _find_model_string(v, depth + 1)
                if found:
                    return found
        values = [v for _, v in items]
    elif isinstance(obj, (list, tuple)):
        values = list(obj)
    elif hasattr(obj, "__dict__"):
        values = list(vars(obj).values())
    else:
        return None
    for v in values:
        if isinstance(v, Tensor):
            continue
        found = _find_model_string(v, depth + 1)
        if found:
            return found
    return None


def read_official(path: str | os.PathLike, *, warn: bool = True
                  ) -> tuple[dict[str, Tensor], str | None]:
    """The state dict and the constructor string of an official ``.pth``.

    Raises:
        CheckpointError: missing, truncated or foreign files.
    """
    p = Path(path)
    if not p.is_file():
        raise CheckpointError(f"{p}: no such checkpoint file")
    if warn:
        warnings.warn(f"{p}: reading an official .pth runs Python pickle, which can execute code "
                      "from the file; load only files you trust. `gush3r convert` makes a "
                      "safetensors copy that loads safely.", stacklevel=3)
    try:
        ckpt = torch.load(p, map_location="cpu", weights_only=False,
                          pickle_module=_PermissivePickle)
    except (EOFError, RuntimeError, pickle.UnpicklingError, OSError, ValueError,
            AttributeError, IndexError, TypeError, KeyError) as e:
        raise CheckpointError(f"{p}: cannot read it as a torch checkpoint "
                              f"(truncated or not a .pth?): {type(e).__name__}: {e}") from None
    if not isinstance(ckpt, dict):
        raise CheckpointError(f"{p}: expected a dict with 'model' and 'args', got "
                              f"{type(ckpt).__name__}")
    sd = ckpt.get("model", ckpt.get("state_dict"))
    if sd is None and all(isinstance(v, Tensor) for v in ckpt.values()) and ckpt:
        sd = ckpt
    if not isinstance(sd, dict) or not sd or not all(isinstance(v, Tensor) for v in sd.values()):
        raise CheckpointError(f"{p}: no state dict under 'model' (keys: "
                              f"{sorted(map(str, ckpt))[:10]})")
    return dict(sd), _find_model_string(ckpt.get("args"))


# -- the constructor string --------------------------------------------------------------------
def _literal(node: ast.AST) -> Any:
    if isinstance(node, ast.Constant):
        return node.value
    if isinstance(node, (ast.Tuple, ast.List)):
        vals = [_literal(e) for e in node.elts]
        return tuple(vals) if isinstance(node, ast.Tuple) else vals
    if isinstance(node, ast.UnaryOp) and isinstance(node.op, (ast.USub, ast.UAdd)):
        v = _literal(node.operand)
        return -v if isinstance(node.op, ast.USub) else v
    if isinstance(node, ast.Name) and node.id in ("inf", "Infinity"):
        return math.inf
    if isinstance(node, ast.Attribute) and node.attr == "inf":
        return math.inf
    if (isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id == "float"
            and len(node.args) == 1):
        return float(_literal(node.args[0]))
    raise ValueError(f"not a literal: {ast.dump(node)[:80]}")


def parse_model_string(text: str) -> dict[str, Any]:
    """Keyword arguments of ``ARCroco3DStereoConfig(...)`` inside an official ``args.model``."""
    try:
        tree = ast.parse(text.strip(), mode="eval")
    except SyntaxError as e:
        raise CheckpointError(f"cannot parse the model string {text[:80]!r}: {e}") from None
    for node in ast.walk(tree):
        if (isinstance(node, ast.Call) and isinstance(node.func, ast.Name)
                and node.func.id == "ARCroco3DStereoConfig"):
            out = {}
            for kw in node.keywords:
                try:
                    out[kw.arg] = _literal(kw.value)
                except ValueError as e:
                    raise CheckpointError(f"model string: argument {kw.arg!r}: {e}") from None
            return out
    raise CheckpointError(f"no ARCroco3DStereoConfig(...) in the model string {text[:80]!r}")


# -- matching a state dict to a model ---------------------------------------------------------
def map_names(sd: dict[str, Tensor]) -> dict[str, Tensor]:
    """Official names -> ours (the same, without a DDP ``module.`` prefix)."""
    if sd and all(k.startswith("module.") for k in sd):
        sd = {k[len("module."):]: v for k, v in sd.items()}
    return sd


def check_state_dict(model: torch.nn.Module, sd: dict[str, Tensor], source: str) -> None:
    """Raise one :class:`CheckpointError` listing every missing, unexpected and mis-shaped key."""
    own = model.state_dict()
    missing = sorted(set(own) - set(sd))
    unexpected = sorted(set(sd) - set(own))
    shapes = sorted(f"{k}: checkpoint {tuple(sd[k].shape)} vs model {tuple(own[k].shape)}"
                    for k in set(own) & set(sd) if tuple(sd[k].shape) != tuple(own[k].shape))
    if missing or unexpected or shapes:
        def block(title, items):
            if not items:
                return ""
            more = f"\n    ... and {len(items) - 20} more" if len(items) > 20 else ""
            return f"\n  {title} ({len(items)}):\n    " + "\n    ".join(items[:20]) + more
        raise CheckpointError(
            f"{source}: the checkpoint does not match the model layout"
            + block("missing", missing) + block("unexpected", unexpected)
            + block("mis-shaped", shapes))


def load_state_dict_strict(model: torch.nn.Module, sd: dict[str, Tensor], source: str) -> None:
    sd = map_names(sd)
    sd = _with_aliases(model, sd)
    check_state_dict(model, sd, source)
    ref = next(model.parameters())
    sd = {k: (v.to(ref.dtype) if v.is_floating_point() else v) for k, v in sd.items()}
    torch.nn.Module.load_state_dict(model, sd, strict=True)


def _alias_map(model: torch.nn.Module) -> dict[str, str]:
    """state-dict name -> the first name holding the same tensor (aliases only)."""
    seen: dict[int, str] = {}
    out: dict[str, str] = {}
    for k, v in model.state_dict(keep_vars=True).items():
        key = id(v)
        if key in seen:
            out[k] = seen[key]
        else:
            seen[key] = k
    return out


def _with_aliases(model: torch.nn.Module, sd: dict[str, Tensor]) -> dict[str, Tensor]:
    sd = dict(sd)
    for alias, source in _alias_map(model).items():
        if alias not in sd and source in sd:
            sd[alias] = sd[source]
    return sd


# -- public entry points ----------------------------------------------------------------------
def config_for(sd: dict[str, Tensor], model_string: str | None, preset: str | None,
               source: str) -> Human3RConfig:
    """The layout of an official checkpoint: ``preset`` if given, else the constructor string's,
    else the one preset whose shapes match the state dict."""
    if preset is not None:
        return get_preset(preset)
    if model_string is not None:
        try:
            return Human3RConfig.from_official(parse_model_string(model_string))
        except ValueError as e:
            raise CheckpointError(f"{source}: {e}") from None
    # no config stored: the preset whose layout matches the shapes, if exactly one does
    matches = []
    for name, cfg in PRESETS.items():
        with torch.device("meta"):
            net = Human3RNet(cfg)
        try:
            check_state_dict(net, _with_aliases(net, map_names(sd)), source)
        except CheckpointError:
            continue
        matches.append(name)
    if len(matches) == 1:
        return PRESETS[matches[0]]
    if matches:
        raise CheckpointError(f"{source}: stores no model config and its shapes fit the presets "
                              f"{matches}; say which with preset=")
    raise CheckpointError(f"{source}: stores no model config and matches no preset; "
                          "say which with preset=")


def read_checkpoint(path: str | os.PathLike, *, preset: str | None = None
                    ) -> tuple[Human3RConfig, dict[str, Tensor]]:
    """The layout and the state dict of an official ``.pth`` or a converted ``.safetensors``.

    Args:
        path: the checkpoint.
        preset: the layout to use when the file has no config (or to override it).

    Raises:
        CheckpointError: missing, unreadable or foreign files, or no layout found.
    """
    p = Path(path)
    if p.suffix == ".safetensors":
        sd, cfg = read_safetensors(p)
        if preset is not None:
            cfg = get_preset(preset)
        return cfg, sd
    sd, model_string = read_official(p)
    return config_for(sd, model_string, preset, str(p)), sd


def materialize(make: Callable[[], Net], sd: dict[str, Tensor], source: str,
                map_location: str | torch.device = "cpu") -> Net:
    """Build a network with ``make()`` on the meta device (no random initialisation), allocate
    it on ``map_location`` and load ``sd`` into it strictly.

    Raises:
        CheckpointError: listing every missing, unexpected and mis-shaped key.
    """
    with torch.device("meta"):
        model = make()
    model = model.to_empty(device=map_location)
    load_state_dict_strict(model, sd, source)
    model.reset_constant_buffers()  # non-persistent: not in the file
    return model


def save_safetensors(model, path: str | os.PathLike) -> Path:
    """Write a model's weights (aliases once) and config to ``path`` atomically."""
    from safetensors.torch import save

    aliases = _alias_map(model)
    sd = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()
          if k not in aliases}
    meta = {"format": SAFETENSORS_FORMAT, "config": json.dumps(model.cfg.to_dict())}
    data = save(sd, metadata=meta)
    from gush3r.io.atomic import atomic_write_bytes

    return atomic_write_bytes(Path(path), [data])


def read_safetensors(path: str | os.PathLike) -> tuple[dict[str, Tensor], Human3RConfig]:
    """Tensors and config of a file written by :func:`save_safetensors`."""
    from safetensors import SafetensorError
    from safetensors.torch import load

    p = Path(path)
    if not p.is_file():
        raise CheckpointError(f"{p}: no such checkpoint file")
    raw = p.read_bytes()
    try:
        sd = load(raw)
        meta = _safetensors_metadata(raw)
    except (SafetensorError, ValueError, json.JSONDecodeError) as e:
        raise CheckpointError(f"{p}: not a readable safetensors file: {e}") from None
    if meta.get("format") != SAFETENSORS_FORMAT or "config" not in meta:
        raise CheckpointError(f"{p}: a safetensors file, but not a gush3r Human3R checkpoint "
                              f"(metadata format {meta.get('format')!r})")
    try:
        cfg = Human3RConfig.from_dict(json.loads(meta["config"]))
    except (ValueError, TypeError) as e:
        raise CheckpointError(f"{p}: bad config in the metadata: {e}") from None
    return sd, cfg


def _safetensors_metadata(raw: bytes) -> dict[str, str]:
    if len(raw) < 8:
        raise ValueError("file shorter than the safetensors header")
    n = int.from_bytes(raw[:8], "little")
    if n <= 0 or 8 + n > len(raw):
        raise ValueError("bad header length")
    header = json.loads(io.BytesIO(raw[8:8 + n]).read().decode("utf-8"))
    return header.get("__metadata__", {}) or {}


def convert_official(src: str | os.PathLike, dst: str | os.PathLike, *,
                     preset: str | None = None) -> Path:
    """Official ``.pth`` -> safetensors (loads strictly first, so a bad file fails here)."""
    cfg, sd = read_checkpoint(src, preset=preset)
    model = materialize(lambda: Human3RNet(cfg), sd, str(src))
    return save_safetensors(model, dst)

"""The one dict <-> dataclass converter of the package's settings.

A config (any dataclass of settings: :class:`~gush3r.foundation.Human3RConfig`, the decoders',
the reconstructor's, ``meta.json``'s ...) is saved as JSON in checkpoints, manifests, weight
files and summaries. :func:`config_to_dict` gives its JSON-ready form (nested dataclasses as
dicts, tuples as lists); :func:`config_from_dict` rebuilds it, reading the field types from the
class's annotations (``typing.get_type_hints``; the package's ``from __future__ import
annotations`` strings resolve in the class's module, tensor annotations through
:mod:`gush3r.typing`): a dict under a dataclass-typed field becomes that dataclass, a list
under a tuple-typed field a tuple. Unknown keys are refused naming them (or ignored with
``strict=False``); missing keys take the field's default. Values are not converted otherwise:
checking them is each class's ``__post_init__``.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from typing import Any, TypeVar

__all__ = ["config_from_dict", "config_to_dict"]

C = TypeVar("C")


def config_to_dict(cfg: Any) -> dict[str, Any]:
    """The fields of the dataclass instance ``cfg`` as plain values: nested dataclasses become
    dicts, tuples (and lists) lists, dicts are copied, their keys kept; everything else is the
    value itself (JSON-ready when the fields hold numbers, strings, bools and None)."""
    if not dataclasses.is_dataclass(cfg) or isinstance(cfg, type):
        raise TypeError(f"config_to_dict: {type(cfg).__name__} is not a dataclass instance")
    return {f.name: _plain(getattr(cfg, f.name)) for f in dataclasses.fields(cfg)}


def _plain(value: Any) -> Any:
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return config_to_dict(value)
    if isinstance(value, (tuple, list)):
        return [_plain(v) for v in value]
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    return value


def config_from_dict(cls: type[C], data: dict[str, Any], *, where: str = "",
                     strict: bool = True) -> C:
    """The dataclass ``cls`` built from ``data`` (the inverse of :func:`config_to_dict`).

    Args:
        cls: the dataclass.
        data: field name -> value; nested dataclass fields as dicts, tuples as lists.
        where: what ``data`` was read from (a file), named in the errors.
        strict: refuse keys that are no field of ``cls`` (False: ignore them).

    Raises:
        ValueError: unknown keys (with ``strict``) or missing required fields, naming them,
            ``where`` and the class; whatever ``cls`` raises for bad values passes through.
    """
    if not isinstance(data, dict):
        raise ValueError(f"{_at(where)}{cls.__name__} needs a JSON object, got "
                         f"{type(data).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(data) - set(fields))
    if unknown and strict:
        raise ValueError(f"{_at(where)}unknown {cls.__name__} fields: {unknown}")
    missing = [n for n, f in fields.items() if n not in data and f.default is dataclasses.MISSING
               and f.default_factory is dataclasses.MISSING]
    if missing:
        raise ValueError(f"{_at(where)}missing {cls.__name__} fields: {missing}")
    hints = typing.get_type_hints(cls)
    kw = {name: _rebuild(hints[name], data[name], f"{where}: {name}" if where else name, strict)
          for name in fields if name in data}
    return cls(**kw)


def _at(where: str) -> str:
    return f"{where}: " if where else ""


def _rebuild(typ: Any, value: Any, where: str, strict: bool) -> Any:
    """``value`` (read from JSON) as the annotation ``typ`` asks: dicts into dataclasses, lists
    into tuples, recursively; anything else unchanged."""
    if value is None or typ is Any:
        return value
    origin = typing.get_origin(typ)
    if origin is typing.Annotated:
        return _rebuild(typing.get_args(typ)[0], value, where, strict)
    if origin in (typing.Union, types.UnionType):
        options = [a for a in typing.get_args(typ) if a is not type(None)]
        for option in options:  # the first option the value's JSON shape fits
            if _fits(option, value):
                return _rebuild(option, value, where, strict)
        return value
    if isinstance(typ, type) and dataclasses.is_dataclass(typ):
        return config_from_dict(typ, value, where=where, strict=strict) if isinstance(
            value, dict) else value
    if typ is tuple and isinstance(value, list):
        return tuple(value)
    if origin is tuple and isinstance(value, (list, tuple)):
        args = typing.get_args(typ)
        if len(args) == 2 and args[1] is Ellipsis:
            args = (args[0],) * len(value)
        if len(args) != len(value):  # the class's own check names the field
            return tuple(value)
        return tuple(_rebuild(a, v, where, strict) for a, v in zip(args, value, strict=True))
    if origin is list and isinstance(value, (list, tuple)):
        (arg,) = typing.get_args(typ) or (Any,)
        return [_rebuild(arg, v, where, strict) for v in value]
    if origin is dict and isinstance(value, dict):
        args = typing.get_args(typ)
        arg = args[1] if len(args) == 2 else Any
        return {k: _rebuild(arg, v, where, strict) for k, v in value.items()}
    return value


def _fits(typ: Any, value: Any) -> bool:
    """Whether ``value``'s JSON shape (object, array, scalar) is the one ``typ`` is saved as."""
    origin = typing.get_origin(typ) or typ
    if origin is typing.Annotated:
        return _fits(typing.get_args(typ)[0], value)
    if isinstance(typ, type) and dataclasses.is_dataclass(typ):
        return isinstance(value, dict)
    if origin in (tuple, list):
        return isinstance(value, (list, tuple))
    if origin is dict:
        return isinstance(value, dict)
    return not isinstance(value, (dict, list, tuple))

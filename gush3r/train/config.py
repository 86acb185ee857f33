"""The settings of a training run: one frozen, validated dataclass, overridable by name.

``TrainConfig`` holds what every model we train shares (optimiser, schedule, steps, logging,
checkpoints); a task adds its own frozen dataclass as ``task``. :func:`apply_overrides` takes
``key=value`` strings as a command line gives them (``lr=3e-4``, ``task.clip_length=6``), each
value parsed as the field's type, an unknown key or a bad value refused naming it. The config
is saved with every checkpoint (:func:`train_config_to_dict`).
"""

from __future__ import annotations

import dataclasses
import json
import math
import types
import typing
from dataclasses import dataclass
from typing import Any

from gush3r import configs

__all__ = ["TrainConfig", "apply_overrides", "check_loss_weights", "config_from_dict",
           "config_to_dict", "train_config_from_dict", "train_config_to_dict"]


@dataclass(frozen=True)
class TrainConfig:
    """Attributes:
        steps: optimiser steps in all.
        batch_size: samples per step and process (the global batch is this times the
            number of processes).
        lr, weight_decay, betas: AdamW.
        decay_exclusions: no weight decay on norms, biases and learned tokens
            (:func:`gush3r.train.trainer.decays`; False: on every parameter, as runs before
            this option did).
        warmup_steps: linear warm-up from 0; then cosine decay to ``lr * min_lr_ratio``.
        grad_clip: max global gradient norm (0: off).
        seed: seeds data order, initialisation and every random draw.
        precision: ``"fp32"`` or ``"bf16"`` (autocast on CUDA only; CPU runs stay fp32).
        log_every, val_every, checkpoint_every: in steps (0: never; a checkpoint is always
            written at the end).
        num_workers: DataLoader worker processes.
        task: the task's own settings (a frozen dataclass) or None.
    """

    steps: int = 1000
    batch_size: int = 2
    lr: float = 1e-4
    weight_decay: float = 1e-4
    betas: tuple[float, float] = (0.9, 0.999)
    decay_exclusions: bool = True
    warmup_steps: int = 100
    min_lr_ratio: float = 0.1
    grad_clip: float = 1.0
    seed: int = 0
    precision: str = "fp32"
    log_every: int = 10
    val_every: int = 0
    checkpoint_every: int = 500
    num_workers: int = 0
    task: Any = None

    def __post_init__(self) -> None:
        def bad(name: str, why: str) -> None:
            raise ValueError(f"TrainConfig.{name} = {getattr(self, name)!r}: {why}")

        for name in ("steps", "batch_size"):
            if getattr(self, name) < 1:
                bad(name, "must be >= 1")
        for name in ("warmup_steps", "log_every", "val_every", "checkpoint_every",
                     "num_workers"):
            if getattr(self, name) < 0:
                bad(name, "must be >= 0")
        if not (math.isfinite(self.lr) and self.lr > 0):
            bad("lr", "must be a finite number > 0")
        if not (math.isfinite(self.weight_decay) and self.weight_decay >= 0):
            bad("weight_decay", "must be >= 0")
        if not 0 <= self.min_lr_ratio <= 1:
            bad("min_lr_ratio", "must lie in [0, 1]")
        if not (math.isfinite(self.grad_clip) and self.grad_clip >= 0):
            bad("grad_clip", "must be >= 0 (0: off)")
        if len(self.betas) != 2 or not all(0 <= b < 1 for b in self.betas):
            bad("betas", "must be two numbers in [0, 1)")
        if self.precision not in ("fp32", "bf16"):
            bad("precision", "must be 'fp32' or 'bf16'")
        if self.task is not None and not dataclasses.is_dataclass(self.task):
            bad("task", "must be a dataclass of the task's settings or None")


def check_loss_weights(cfg: Any) -> None:
    """Refuse a task config whose loss weights (its ``w_*`` fields) are not all >= 0, naming
    the field."""
    for k, v in vars(cfg).items():
        if k.startswith("w_") and not v >= 0:
            raise ValueError(f"{type(cfg).__name__}.{k} = {v}: loss weights must be >= 0")


def _parse(text: str, typ: Any, where: str) -> Any:
    """``text`` as a value of the annotation ``typ``."""
    origin = typing.get_origin(typ)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(typ) if a is not type(None)]
        if text.lower() in ("none", "null") and len(args) < len(typing.get_args(typ)):
            return None
        for a in args:
            try:
                return _parse(text, a, where)
            except ValueError:
                continue
        raise ValueError(f"{where}: cannot read {text!r} as {typ}")
    if origin is tuple:
        parts = [p for p in text.strip("()[] ").split(",") if p.strip()]
        args = typing.get_args(typ)
        if len(args) == 2 and args[1] is Ellipsis:
            args = (args[0],) * len(parts)
        if len(parts) != len(args):
            raise ValueError(f"{where}: expected {len(args)} comma-separated values, got "
                             f"{text!r}")
        return tuple(_parse(p.strip(), a, where) for p, a in zip(parts, args, strict=True))
    try:
        if typ is bool:
            if text.lower() in ("1", "true", "yes", "on"):
                return True
            if text.lower() in ("0", "false", "no", "off"):
                return False
            raise ValueError
        if typ is int:
            return int(text)
        if typ is float:
            return float(text)
        if typ is str or typ is Any:
            return text
    except ValueError:
        raise ValueError(f"{where}: {text!r} is not a {typ.__name__}") from None
    raise ValueError(f"{where}: fields of type {typ} cannot be set from the command line")


def apply_overrides(cfg: Any, overrides: list[str]) -> Any:
    """A copy of the (nested) frozen dataclass ``cfg`` with ``key=value`` overrides applied;
    a dotted key reaches into nested dataclasses (``task.clip_length=6``). The result is
    validated again (its ``__post_init__``)."""
    for item in overrides:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ValueError(f"override {item!r} must look like name=value")
        cfg = _set(cfg, key.strip().split("."), value.strip(), key.strip())
    return cfg


def _set(obj: Any, path: list[str], value: str, full: str) -> Any:
    if not dataclasses.is_dataclass(obj):
        raise ValueError(f"override {full}: {type(obj).__name__} has no settings to override")
    fields = {f.name: f for f in dataclasses.fields(obj)}
    name = path[0]
    if name not in fields:
        raise ValueError(f"override {full}: no setting {name!r} in {type(obj).__name__} "
                         f"(settings: {', '.join(sorted(fields))})")
    if len(path) > 1:
        return dataclasses.replace(obj, **{name: _set(getattr(obj, name), path[1:], value,
                                                       full)})
    hints = typing.get_type_hints(type(obj))
    return dataclasses.replace(obj, **{name: _parse(value, hints[name], f"override {full}")})


def train_config_to_dict(cfg: Any) -> dict:
    """A JSON-ready dict of a config (:func:`gush3r.configs.config_to_dict`), the class of each
    nested dataclass (the task's) recorded by name under ``"__class__"``."""
    out = configs.config_to_dict(cfg)
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        if dataclasses.is_dataclass(v):
            out[f.name] = {"__class__": f"{type(v).__module__}.{type(v).__qualname__}",
                           **train_config_to_dict(v)}
    json.dumps(out)  # refuse what JSON cannot hold, here rather than at save time
    return out


def train_config_from_dict(data: dict, task_type: type | None = None) -> TrainConfig:
    """The inverse of :func:`train_config_to_dict` (the task's settings rebuilt as
    ``task_type``)."""
    data = dict(data)
    task = data.pop("task", None)
    if isinstance(task, dict):
        task = {k: v for k, v in task.items() if k != "__class__"}
        if task_type is None:
            raise ValueError("train_config_from_dict: the config has task settings; give task_type")
        task = configs.config_from_dict(task_type, task, where="config_from_dict: task")
    try:
        return configs.config_from_dict(TrainConfig, {**data, "task": task},
                                        where="train_config_from_dict")
    except TypeError as exc:
        raise ValueError(f"train_config_from_dict: {exc}") from None


#: the old names of :func:`train_config_to_dict` and :func:`train_config_from_dict`
#: (deprecated; kept for one release: :mod:`gush3r.configs` has the generic pair)
config_to_dict = train_config_to_dict
config_from_dict = train_config_from_dict

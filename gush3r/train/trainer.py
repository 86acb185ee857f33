"""One training loop for every model gush3r trains.

:class:`Trainer` runs AdamW with a linear warm-up and a cosine decay (:func:`warmup_cosine`),
gradient clipping, optional bf16 autocast on CUDA, data-parallel processes under ``torchrun``
(:mod:`gush3r.train.distributed`), logging (a tqdm bar with the loss and steps/s; JSON lines
always, TensorBoard scalars and images when ``tensorboard`` is installed), periodic
validation and checkpoints (:mod:`gush3r.train.checkpoint`). ``resume=True`` continues from
``OUT/checkpoint.pt`` exactly where the run stopped: with ``num_workers=0`` a run of 2 x 5
steps with a resume between equals a run of 10 (tested); with workers the data order is still
exact, but the workers' own random draws restart from a seed of the resume position.

Data order: epoch ``e`` visits the dataset in ``randperm(N)`` of a generator seeded with
``seed + e``; each step takes the next ``batch_size x world_size`` indices (a last incomplete
batch is dropped) and process ``r`` the ``r``-th slice of them, so one process with a doubled
batch sees the same samples as two processes (tested).
"""

from __future__ import annotations

import json
import math
import re
import time
from collections.abc import Callable, Iterator
from contextlib import nullcontext
from pathlib import Path
from typing import Any

import torch
import torch.distributed as dist
from torch import Tensor, nn
from torch.utils.data import DataLoader, Dataset, default_collate

from gush3r.io.atomic import atomic_write_bytes
from gush3r.train.checkpoint import load_checkpoint, rng_state, save_checkpoint, set_rng_state
from gush3r.train.config import TrainConfig, train_config_to_dict
from gush3r.train.distributed import DistInfo, init_distributed

__all__ = ["LossFn", "Trainer", "decays", "param_groups", "warmup_cosine"]

#: ``loss_fn(model, batch) -> (loss, logs)``: a scalar loss and named floats to log
LossFn = Callable[[nn.Module, Any], tuple[Tensor, dict[str, float]]]


#: name parts of learned tokens and embeddings that weight decay leaves alone (CUT3R and
#: DINOv2 exclude theirs: state and register tokens, class and mask tokens, position
#: embeddings, the pose memory's initial slots)
NO_DECAY_PARTS = ("token", "tokens", "pos_embed", "mem")


def decays(name: str, param: Tensor) -> bool:
    """Whether weight decay applies to a parameter: not to norms' scales and biases (one
    dimension or none) nor to learned tokens and embeddings (:data:`NO_DECAY_PARTS` in a
    part of the name, e.g. ``register_tokens.weight``, ``pose_token``, ``pose_retriever.mem``);
    to every other weight."""
    if param.ndim <= 1:
        return False
    parts = name.split(".")
    return not any(part == key or part.endswith("_" + key) for part in parts
                   for key in NO_DECAY_PARTS)


def param_groups(model: nn.Module, weight_decay: float, exclude: bool = True
                 ) -> list[dict[str, Any]]:
    """AdamW parameter groups of ``model``'s trainable parameters: ``[decayed, not decayed]``
    by :func:`decays` (``exclude=False``: one group, everything decayed)."""
    named = [(n, p) for n, p in model.named_parameters() if p.requires_grad]
    if not exclude:
        return [{"params": [p for _, p in named], "weight_decay": weight_decay}]
    return [{"params": [p for n, p in named if decays(n, p)], "weight_decay": weight_decay},
            {"params": [p for n, p in named if not decays(n, p)], "weight_decay": 0.0}]


def warmup_cosine(step: int, cfg: TrainConfig) -> float:
    """The learning-rate factor at ``step``: linear from 0 over ``warmup_steps``, then a
    cosine from 1 to ``min_lr_ratio`` at ``steps``."""
    if cfg.warmup_steps and step < cfg.warmup_steps:
        return (step + 1) / cfg.warmup_steps
    span = max(cfg.steps - cfg.warmup_steps, 1)
    t = min(max(step - cfg.warmup_steps, 0) / span, 1.0)
    return cfg.min_lr_ratio + (1 - cfg.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * t))


#: settings added since the first runs, with the values those runs had (a run made before
#: one existed resumes only with that value)
_LEGACY = {"decay_exclusions": False}


class _Batches(torch.utils.data.Sampler):
    """This process's index batches of one epoch, from batch ``start`` on."""

    def __init__(self, n: int, cfg: TrainConfig, info: DistInfo, epoch: int, start: int):
        g = torch.Generator().manual_seed(cfg.seed + epoch)
        self.order = torch.randperm(n, generator=g).tolist()
        self.per, self.world, self.rank = cfg.batch_size, info.world_size, info.rank
        self.count = n // (self.per * self.world)
        self.start = start

    def __len__(self) -> int:
        return max(self.count - self.start, 0)

    def __iter__(self) -> Iterator[list[int]]:
        G = self.per * self.world
        for b in range(self.start, self.count):
            chunk = self.order[b * G:(b + 1) * G]
            yield chunk[self.rank * self.per:(self.rank + 1) * self.per]


_RUN_FILE = re.compile(r"checkpoint\.pt|config\.json|log\.jsonl|images/[^/]+/step_\d{7}\.png|"
                       r"tensorboard/events\.out\.tfevents\.[^/]+")


def run_files(out: Path) -> set[str]:
    """The files of a training run in ``out`` that the trainer wrote (relative paths): its
    checkpoint, config, log, validation images and TensorBoard events; the generated data
    cache ``synth/`` is not among them (a new run with the same settings reuses it)."""
    if not out.is_dir():
        return set()
    return {p.relative_to(out).as_posix() for p in out.rglob("*")
            if p.is_file() and _RUN_FILE.fullmatch(p.relative_to(out).as_posix())}


def check_run_folder(out: str | Path, *, resume: bool, overwrite: bool) -> None:
    """Whether a run may start in ``out``: a new or empty folder (or one holding only the
    generated data cache ``synth/``); a previous run only with ``resume`` (continue it) or
    ``overwrite`` (its run files are removed now: nothing else); anything else is refused,
    naming it."""
    from gush3r.io.outputs import describe_entries, remove_owned

    out = Path(out)
    if resume and overwrite:
        raise ValueError("give --resume (continue the run in --out) or --overwrite (start it "
                         "anew), not both")
    if out.exists() and not out.is_dir():
        raise FileExistsError(f"--out {out} is a file: give a folder for the run")
    if not out.is_dir():
        return
    names = sorted(p.name for p in out.iterdir())
    is_run = (out / "config.json").is_file() or (out / "checkpoint.pt").is_file()
    if not is_run:
        other = [n for n in names if n != "synth"]
        if other:
            raise FileExistsError(f"--out {out} holds files that are not a training run "
                                  f"({describe_entries(other)}): give a new or empty folder")
        return
    if resume:
        return
    if not overwrite:
        raise FileExistsError(f"--out {out} holds a training run: give --resume to continue "
                              "it, or --overwrite to start it anew (its checkpoint, config, "
                              "log and images are removed), or another --out")
    remove_owned(out, run_files(out))


def in_run_folder(train: Callable) -> Callable:
    """``train(out, ..., resume=...)`` run holding ``out``'s one-writer lock, after
    :func:`check_run_folder` (so a refused folder is refused before any data is generated);
    the wrapper takes ``overwrite`` too. The trainer's own lock is the same one
    (re-entrant). Under ``torchrun`` only rank 0 (``$RANK``) checks and locks: the other
    processes write nothing there."""
    import functools
    import os

    @functools.wraps(train)
    def run(out, *args, resume: bool = False, overwrite: bool = False, **kwargs):
        from gush3r.io.outputs import output_lock

        if int(os.environ.get("RANK", "0") or 0) != 0:
            return train(out, *args, resume=resume, **kwargs)
        with output_lock(out, "gush3r train"):
            check_run_folder(out, resume=resume, overwrite=overwrite)
            return train(out, *args, resume=resume, **kwargs)

    return run


class _Log:
    """JSON lines (always) and TensorBoard (when installed), on the main process only."""

    def __init__(self, out: Path, enabled: bool) -> None:
        self.enabled = enabled
        self.path = out / "log.jsonl"
        self.tb = None
        if enabled:
            try:
                from torch.utils.tensorboard import SummaryWriter

                self.tb = SummaryWriter(str(out / "tensorboard"))
            except ImportError:  # tensorboard is an optional extra
                self.tb = None

    def scalars(self, step: int, values: dict[str, float], prefix: str = "train") -> None:
        if not self.enabled:
            return
        with open(self.path, "a", encoding="utf-8") as f:
            f.write(json.dumps({"step": step, "split": prefix, **values}) + "\n")
        if self.tb is not None:
            for k, v in values.items():
                self.tb.add_scalar(f"{prefix}/{k}", v, step)

    def images(self, step: int, images: dict[str, Tensor]) -> None:
        """``name -> (H, W, 3)`` float images in [0, 1] (renders beside targets): to
        TensorBoard when installed, and always as ``images/NAME/step_STEP.png``."""
        if not self.enabled:
            return
        from gush3r.io.image import save_image

        for k, img in images.items():
            img = img.detach().clamp(0, 1).cpu()
            if self.tb is not None:
                self.tb.add_image(k, img, step, dataformats="HWC")
            folder = self.path.parent / "images" / k.replace("/", "_")
            folder.mkdir(parents=True, exist_ok=True)
            save_image(folder / f"step_{step:07d}.png", img)

    def close(self) -> None:
        if self.tb is not None:
            self.tb.close()


def _differences(saved: dict, now: dict, keys: list[str]) -> list[str]:
    """``"name saved (asked now)"`` for each differing setting, a nested one (``task``) by
    its own differing fields (``task.curriculum_steps 300 (asked 450)``)."""
    out = []
    for k in keys:
        a, b = saved.get(k), now.get(k)
        if isinstance(a, dict) and isinstance(b, dict):
            out += [f"{k}.{f} {a.get(f)} (asked {b.get(f)})" for f in sorted(set(a) | set(b))
                    if a.get(f) != b.get(f)]
        else:
            out.append(f"{k} {a} (asked {b})")
    return out


class Trainer:
    """Train ``model`` on ``dataset`` with ``loss_fn`` (see the module docstring).

    Args:
        model: the module to train (only parameters with ``requires_grad`` are optimised:
            freeze a prior before).
        loss_fn: ``(model, batch) -> (loss, logs)``.
        dataset: a map-style dataset; batches are collated by ``collate``.
        cfg: the run's settings.
        out: the run folder (config.json, log.jsonl, checkpoint.pt, tensorboard/).
        device: ``"cpu"`` or ``"cuda"``.
        val_fn: ``(model, step) -> (scalars, images)`` run every ``cfg.val_every`` steps on the
            main process.
        resume: continue from ``out/checkpoint.pt`` when it exists.
        overwrite: start anew in a folder holding a previous run (without it or ``resume``,
            that is an error: :func:`check_run_folder`).
        progress: show a tqdm bar (main process).
        find_unused_parameters: let DDP handle parameters a step does not use (a task whose
            graph changes from batch to batch, e.g. no person in a clip).

    A ``loss_fn`` with a ``set_step(step)`` method is told the step before each one (a
    curriculum: the clip length as a function of the step), so a resumed run continues the
    curriculum where it stopped.
    """

    def __init__(self, model: nn.Module, loss_fn: LossFn, dataset: Dataset, cfg: TrainConfig,
                 out: str | Path, *, device: str = "cpu", collate: Callable | None = None,
                 val_fn: Callable[[nn.Module, int], tuple[dict, dict]] | None = None,
                 resume: bool = False, progress: bool = True,
                 find_unused_parameters: bool = False, overwrite: bool = False) -> None:
        self.cfg = cfg
        self.out = Path(out)
        self.info = init_distributed(device)
        self._lock = None
        if self.info.is_main:
            from gush3r.io.outputs import HeldLock

            self._lock = HeldLock(self.out, "gush3r train")
            check_run_folder(self.out, resume=resume, overwrite=overwrite)
        self.loss_fn = loss_fn
        self.dataset = dataset
        self.collate = collate or default_collate
        self.val_fn = val_fn
        self.progress = progress
        if len(dataset) < cfg.batch_size * self.info.world_size:
            raise ValueError(f"the dataset has {len(dataset)} samples, fewer than one global "
                             f"batch ({cfg.batch_size} x {self.info.world_size} processes)")
        torch.manual_seed(cfg.seed)
        self.model = model.to(self.info.device)
        params = [p for p in self.model.parameters() if p.requires_grad]
        if not params:
            raise ValueError("the model has no trainable parameters")
        self.net = (nn.parallel.DistributedDataParallel(
            self.model, find_unused_parameters=find_unused_parameters)
            if self.info.distributed else self.model)
        self.optimizer = torch.optim.AdamW(
            param_groups(self.model, cfg.weight_decay, cfg.decay_exclusions), lr=cfg.lr,
            betas=cfg.betas)
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(
            self.optimizer, lambda s: warmup_cosine(s, cfg))
        self.step, self.epoch, self.batch = 0, 0, 0
        if self.info.is_main:
            self.out.mkdir(parents=True, exist_ok=True)
        self._barrier()
        ckpt = self.out / "checkpoint.pt"
        if resume and ckpt.is_file():
            self._load(ckpt)
        elif self.info.is_main:
            atomic_write_bytes(self.out / "config.json",
                               [json.dumps(train_config_to_dict(cfg), indent=1).encode()])
        self.log = _Log(self.out, self.info.is_main)

    def _barrier(self) -> None:
        if self.info.distributed:
            dist.barrier()

    # -- checkpoints -----------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        return {"format": "gush3r-train-checkpoint", "version": 1,
                "config": json.dumps(train_config_to_dict(self.cfg)), "step": self.step,
                "epoch": self.epoch, "batch": self.batch, "model": self.model.state_dict(),
                "optimizer": self.optimizer.state_dict(),
                "scheduler": self.scheduler.state_dict(), "rng": rng_state()}

    def save(self) -> Path | None:
        """Write ``out/checkpoint.pt`` (main process; atomically)."""
        self._barrier()
        path = None
        if self.info.is_main:
            path = save_checkpoint(self.out / "checkpoint.pt", self.state_dict())
        self._barrier()
        return path

    def _load(self, path: Path) -> None:
        s = load_checkpoint(path, map_location=self.info.device)
        saved = {**_LEGACY, **json.loads(s["config"])}
        now = train_config_to_dict(self.cfg)
        if isinstance(saved.get("task"), dict) and isinstance(now.get("task"), dict):
            # task settings added since the run was made take the values asked for now
            saved["task"] = {**now["task"], **saved["task"]}
        diff = sorted(k for k in set(saved) | set(now)
                      if k not in ("steps", "log_every", "val_every", "checkpoint_every")
                      and saved.get(k) != now.get(k))
        if diff:
            raise ValueError(f"{path}: the run was made with other settings "
                             f"({'; '.join(_differences(saved, now, diff))}); only steps and "
                             "the logging intervals may change on resume (give the run's "
                             "settings again)")
        self.model.load_state_dict(s["model"])
        self.optimizer.load_state_dict(s["optimizer"])
        self.scheduler.load_state_dict(s["scheduler"])
        self.step, self.epoch, self.batch = int(s["step"]), int(s["epoch"]), int(s["batch"])
        set_rng_state(s["rng"])

    # -- the loop -----------------------------------------------------------------------------
    def _loader(self) -> DataLoader:
        sampler = _Batches(len(self.dataset), self.cfg, self.info, self.epoch, self.batch)
        g = torch.Generator().manual_seed(
            self.cfg.seed * 7919 + self.epoch * 104729 + self.batch)
        return DataLoader(self.dataset, batch_sampler=sampler, collate_fn=self.collate,
                          num_workers=self.cfg.num_workers, generator=g)

    def _to_device(self, batch: Any) -> Any:
        if isinstance(batch, Tensor):
            return batch.to(self.info.device, non_blocking=True)
        if isinstance(batch, dict):
            return {k: self._to_device(v) for k, v in batch.items()}
        if isinstance(batch, (list, tuple)):
            return type(batch)(self._to_device(v) for v in batch)
        return batch

    def _mean(self, values: dict[str, float]) -> dict[str, float]:
        if not self.info.distributed or not values:
            return values
        keys = sorted(values)
        t = torch.tensor([float(values[k]) for k in keys], dtype=torch.float64,
                         device=self.info.device)
        dist.all_reduce(t)
        return {k: float(v) / self.info.world_size for k, v in zip(keys, t.tolist(),
                                                                   strict=True)}

    def train_step(self, batch: Any) -> dict[str, float]:
        """One optimiser step on one batch; returns the logged values (averaged over
        processes)."""
        self.net.train()
        cuda = self.info.device.type == "cuda"
        ctx = (torch.autocast("cuda", dtype=torch.bfloat16)
               if cuda and self.cfg.precision == "bf16" else nullcontext())
        set_step = getattr(self.loss_fn, "set_step", None)
        if set_step is not None:
            set_step(self.step)
        with ctx:
            loss, logs = self.loss_fn(self.net, self._to_device(batch))
        if loss.ndim != 0:
            raise ValueError(f"loss_fn must return a scalar loss, got shape {tuple(loss.shape)}")
        if not torch.isfinite(loss):
            terms = ", ".join(f"{k}={float(v):.4g}" for k, v in logs.items())
            raise FloatingPointError(
                f"step {self.step}: the loss is {loss.item()} ({terms}); stopping (lower the "
                "learning rate, or check the data and the loss terms)")
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        gnorm = (float(nn.utils.clip_grad_norm_(self.model.parameters(), self.cfg.grad_clip))
                 if self.cfg.grad_clip > 0 else math.nan)
        self.optimizer.step()
        self.scheduler.step()
        self.step += 1
        out = {"loss": float(loss.detach()), **{k: float(v) for k, v in logs.items()}}
        out = self._mean(out)
        out["lr"] = self.optimizer.param_groups[0]["lr"]
        if not math.isnan(gnorm):
            out["grad_norm"] = gnorm
        return out

    def fit(self, stop_at: int | None = None, time_limit_s: float | None = None
            ) -> list[dict[str, float]]:
        """Train until ``cfg.steps`` (or, for a session with a budget, until step
        ``stop_at`` or after the step that passes ``time_limit_s`` seconds of this call;
        ``resume=True`` continues from there); a checkpoint is written at the end. Returns the
        logged values of every step of this call."""
        end = self.cfg.steps if stop_at is None else min(int(stop_at), self.cfg.steps)
        from tqdm import tqdm

        history: list[dict[str, float]] = []
        bar = tqdm(total=self.cfg.steps, initial=self.step, unit="step", dynamic_ncols=True,
                   disable=not (self.progress and self.info.is_main))
        t0, s0 = time.perf_counter(), self.step
        try:
            while self.step < end:
                for batch in self._loader():
                    values = self.train_step(batch)
                    self.batch += 1
                    history.append(values)
                    rate = (self.step - s0) / max(time.perf_counter() - t0, 1e-9)
                    bar.set_postfix(loss=f"{values['loss']:.4g}", steps_s=f"{rate:.2f}")
                    bar.update(1)
                    c = self.cfg
                    if c.log_every and self.step % c.log_every == 0:
                        self.log.scalars(self.step, values)
                    if c.val_every and self.step % c.val_every == 0:
                        self.validate()
                    if c.checkpoint_every and self.step % c.checkpoint_every == 0:
                        self.save()
                    if time_limit_s is not None:
                        over = float(time.perf_counter() - t0 >= time_limit_s)
                        if self.info.distributed:  # every process stops at the same step
                            flag = torch.tensor([over], device=self.info.device)
                            dist.all_reduce(flag, op=dist.ReduceOp.MAX)
                            over = float(flag)
                        if over:
                            end = self.step
                    if self.step >= end:
                        break
                else:
                    self.epoch, self.batch = self.epoch + 1, 0
            self.save()
        finally:
            bar.close()
            self.log.close()
        return history

    def validate(self) -> None:
        """Run ``val_fn`` on the main process and log its scalars and images."""
        if self.val_fn is None or not self.info.is_main:
            self._barrier()
            return
        self.model.eval()
        with torch.no_grad():
            scalars, images = self.val_fn(self.model, self.step)
        self.log.scalars(self.step, scalars, prefix="val")
        self.log.images(self.step, images)
        self._barrier()

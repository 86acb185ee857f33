"""One training run of a decoder (what ``gush3r train scene | human`` runs), and the export of
the shipped decoders file.

:func:`train_decoder` builds the frozen prior, the decoders, the clips and the task and runs
the :class:`~gush3r.train.Trainer` (resumable; under ``torchrun`` data-parallel; validation
scalars and renders beside their targets in TensorBoard); :func:`export_decoders` writes the
scene decoder of one run and the human decoder of another into the file
:meth:`~gush3r.stream.StreamingReconstructor.from_pretrained` reads.
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING

import torch

from gush3r.train.config import TrainConfig
from gush3r.train.decoder_data import DecoderClips, DecoderClipSpec
from gush3r.train.decoder_task import DecoderTask, DecoderTaskConfig, task_model
from gush3r.train.prior_data import collate_clips
from gush3r.train.trainer import Trainer, in_run_folder

if TYPE_CHECKING:
    from gush3r.body.base import BodyModel

__all__ = ["default_config", "export_decoders", "train_decoder", "validation_fn"]


def default_config(decoder: str, steps: int = 2000, prior: str = "tiny") -> TrainConfig:
    """The paper's settings (appendix A.1): AdamW, learning rate 1e-4, weight decay 1e-4,
    batch 2 for the scene decoder and 1 for the human decoder."""
    return TrainConfig(steps=steps, batch_size=2 if decoder == "scene" else 1, lr=1e-4,
                       weight_decay=1e-4, warmup_steps=min(100, steps // 10), min_lr_ratio=0.1,
                       grad_clip=1.0, log_every=10, val_every=250, checkpoint_every=50,
                       task=DecoderTaskConfig(decoder=decoder, prior=prior))


def clip_spec(task: DecoderTaskConfig) -> DecoderClipSpec:
    """The clips a task's settings ask for."""
    return DecoderClipSpec(inputs=task.inputs, heldout=task.heldout, min_gap=task.min_gap,
                           max_gap=task.max_gap)


def validation_fn(task: DecoderTask, samples: list[dict]):
    """Validation: the task's logged terms (PSNR of input and held-out views among them) over
    fixed clips, and the first clip's renders beside the frames as images."""

    def run(module, step: int) -> tuple[dict, dict]:
        sums: dict[str, float] = {}
        images = {}
        fn = task.scene_clip if task.cfg.decoder == "scene" else task.human_clip
        for j, s in enumerate(samples):
            frames = task.stream_clip(s)
            _, logs, renders = fn(s, frames)
            for k, v in logs.items():
                sums[k] = sums.get(k, 0.0) + v / len(samples)
            if j == 0:
                for key, out in renders.items():
                    parts = key if isinstance(key, tuple) else (key,)
                    v = parts[0]
                    name = f"val/{task.cfg.decoder}_{'_'.join(map(str, parts))}"
                    images[name] = torch.cat([out.rgb.detach().clamp(0, 1),
                                              frames[v].image], 1)
        return sums, images

    return run


@in_run_folder
def train_decoder(out: str | Path, data: str | Path | None, cfg: TrainConfig, *,
                  val: str | Path | None = None, generate: int = 64, resume: bool = False,
                  device: str = "cpu", time_limit_s: float | None = None,
                  stop_at: int | None = None, progress: bool = True,
                  body_model: BodyModel | None = None,
                  init: str | Path | None = None) -> Trainer:
    """Train (or continue training) the decoder ``cfg.task.decoder`` with the frozen prior
    ``cfg.task.prior``; returns the :class:`Trainer` after ``fit``.

    Args:
        out: the run folder (config, checkpoint, logs).
        data: a folder of ``gush3r synth`` sequences; None generates ``generate`` sequences on
            the fly into ``out/synth``.
        cfg: the run's settings, with a :class:`DecoderTaskConfig` as ``task``.
        val: a folder of validation sequences (one clip of each, at most 4).
        resume: continue from ``out/checkpoint.pt``.
        overwrite: start anew in a folder holding a previous run (its run files are removed;
            without this or ``resume`` that is an error, before any data is generated).
        time_limit_s, stop_at: stop early (a checkpoint is written; resume continues).
        init: start from the decoders of a decoders file (fine-tuning).
    """
    task_cfg = cfg.task
    if not isinstance(task_cfg, DecoderTaskConfig):
        raise ValueError("TrainConfig.task must be a DecoderTaskConfig for the decoders")
    if data is not None and not Path(data).is_dir():
        raise FileNotFoundError(f"--data {data}: no such folder")
    if val is not None and not Path(val).is_dir():
        raise FileNotFoundError(f"--val {val}: no such folder")
    em = task_model(task_cfg, body_model, device="cpu", seed=cfg.seed,
                    init=None if init is None else str(init))
    out = Path(out)
    spec = clip_spec(task_cfg)
    need = 40 if task_cfg.decoder == "human" else 0
    clips = DecoderClips(data, spec, generate=generate, cache=out / "synth", seed=cfg.seed,
                         body_model=em.body_model, need_people=need)
    task = DecoderTask(em, task_cfg)
    val_fn = None
    if val is not None:
        vclips = DecoderClips(val, spec, seed=cfg.seed + 1, body_model=em.body_model,
                              need_people=need)
        firsts: dict[int, int] = {}
        for i, j in enumerate(vclips.clips):
            firsts.setdefault(vclips.index[j][0], i)
        val_fn = validation_fn(task, [vclips[i] for i in list(firsts.values())[:4]])
    trainer = Trainer(task, _loss, clips, cfg, out, device=device, collate=collate_clips,
                      val_fn=val_fn, resume=resume, progress=progress,
                      find_unused_parameters=True)
    trainer.fit(stop_at=stop_at, time_limit_s=time_limit_s)
    return trainer


def _loss(net, batch):
    return net(batch)


def _run_decoders(path: Path) -> tuple[str, dict, dict]:
    """``(decoder, task settings, state dict)`` of a decoder run's checkpoint."""
    from gush3r.train.checkpoint import load_checkpoint

    if path.is_dir():
        path = path / "checkpoint.pt"
    state = load_checkpoint(path)
    task = json.loads(state["config"]).get("task") or {}
    if not isinstance(task, dict) or task.get("decoder") not in ("scene", "human"):
        raise ValueError(f"{path}: not a `gush3r train scene | human` run")
    return task["decoder"], task, state["model"]


def _fresh(task: dict):
    """A run's model with fresh decoders of the layout its prior and settings give."""
    return task_model(DecoderTaskConfig(**{k: v for k, v in task.items() if k != "__class__"}))


def export_decoders(runs: list[str | Path], dst: str | Path, *, half: bool = True,
                    base: str | Path | None = None) -> Path:
    """Write the decoders trained by ``runs`` (a scene run, a human run, or both) to ``dst``;
    a decoder no run trained comes from ``base`` (a decoders file; default the shipped
    ``tiny`` file). Each run's task settings (prior, losses) go into the file's ``info``."""
    from gush3r.decoders import (
        HumanDecoderConfig,
        HumanGaussianDecoder,
        SceneDecoderConfig,
        SceneGaussianDecoder,
    )
    from gush3r.decoders.weights import load_decoders, save_decoders, shipped_decoders_path

    trained: dict[str, tuple[dict, dict]] = {}
    for r in runs:
        which, task, sd = _run_decoders(Path(r))
        if which in trained:
            raise ValueError(f"two {which} runs given ({r}); give one scene and one human run")
        trained[which] = (task, sd)
    base = Path(base) if base is not None else shipped_decoders_path("tiny")
    if len(trained) < 2 and not base.is_file():
        raise FileNotFoundError(f"only the {' and '.join(trained)} decoder was trained, and "
                                f"{base} (for the other) does not exist")
    if base.is_file():
        scene, human, meta = load_decoders(base)
    else:
        cfg = DecoderTaskConfig(**{k: v for k, v in trained["scene"][0].items()
                                   if k != "__class__"})
        em = task_model(cfg)
        scene, human, meta = em.scene_decoder, em.human_decoder, {"info": {}}
    # the base's record of the decoder taken from it (and nothing else of its info)
    info = {k: v for k, v in meta.get("info", {}).items() if k in ("scene", "human")}
    for which, (task, sd) in trained.items():
        own = {k.split(".", 1)[1]: v for k, v in sd.items()
               if k.startswith("scene_decoder." if which == "scene" else "human_decoder.")}
        geometry = task.get("variant", "tokens") == "geometry"
        if which == "scene":
            if geometry:
                scene = SceneGaussianDecoder(SceneDecoderConfig.agnostic())
            elif not scene.cfg.needs_tokens:  # a prior-agnostic base: the run's own layout
                scene = _fresh(task).scene_decoder
            mod = scene
        else:
            flags = {"memory": bool(task.get("memory", True))}
            if geometry:
                hc = HumanDecoderConfig.agnostic(**flags)
            else:
                hc = human.cfg if human.cfg.tokens else _fresh(task).human_decoder.cfg
                hc = replace(hc, **flags, cross_attention=bool(task.get("cross_attention", True)),
                             # a run of earlier versions trained no pixel branch
                             pixels=bool(task.get("pixels", False)))
            human = mod = HumanGaussianDecoder(hc)
        mod.load_state_dict(own)
        info[which] = {k: v for k, v in task.items() if k != "__class__"}
    prior_conf = {t.get("conf_threshold", 1.0) for t, _ in trained.values()}
    rc = {"conf_threshold": float(min(prior_conf))}
    return save_decoders(scene, human, dst, half=half, reconstructor=rc, info=info)

"""One training run of the prior (what ``gush3r train prior`` runs), and its export.

:func:`train_prior` builds the model, the clips and the task, and runs the
:class:`~gush3r.train.Trainer` (resumable; under ``torchrun`` data-parallel);
:func:`export_prior` writes a run's weights as the safetensors file
:meth:`~gush3r.foundation.Human3R.from_pretrained` loads.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch

from gush3r.train.config import TrainConfig
from gush3r.train.prior_data import ClipSpec, PriorClips, clip_targets, collate_clips
from gush3r.train.prior_task import PriorLoss, PriorTask, PriorTaskConfig, depth_abs_rel
from gush3r.train.trainer import Trainer, in_run_folder

if TYPE_CHECKING:
    from gush3r.body.base import BodyModel

__all__ = ["StreamScores", "default_config", "export_prior", "train_prior", "warm_start"]


def default_config(steps: int = 1800) -> TrainConfig:
    """The settings the shipped ``tiny`` prior was trained with (docs/models.md; its
    warm-started run also set ``task.clip_min=6``: no curriculum from trained weights)."""
    return TrainConfig(steps=steps, batch_size=2, lr=3e-4, weight_decay=0.05,
                       warmup_steps=100, min_lr_ratio=0.05, grad_clip=1.0, log_every=10,
                       val_every=200, checkpoint_every=100, task=PriorTaskConfig(
                           clip_min=4, clip_max=6, curriculum_steps=steps // 2))


def _spec(model, task: PriorTaskConfig) -> ClipSpec:
    from gush3r.data.augment import PhotoAugment
    from gush3r.data.lens import LensAugment
    from gush3r.foundation.presets import PRESET_IMAGE_SIZE

    c = model.cfg
    augment = PhotoAugment().scaled(task.augment) if task.augment > 0 else None
    lens = LensAugment().scaled(task.lens) if task.lens > 0 else None
    return ClipSpec(length=task.clip_max, max_stride=task.max_stride,
                    image_size=PRESET_IMAGE_SIZE.get(task.preset, 512),
                    mhmr_res=c.mhmr_img_res, dino_patch=c.dino_patch, augment=augment,
                    lens=lens)


#: scores a prior on sequences with the test protocol: ``(prior, body_model, sequences,
#: frames) -> {name: value}`` (``gush3r train prior`` passes
#: :func:`gush3r.eval.video_depth.prior_stream_scores`; train imports no protocol of eval's)
StreamScores = Callable[[Any, Any, list, int], dict[str, float]]


def _val_fn(task: PriorTask, clips: list[dict], sequences: list, frames: int,
            stream_scores: StreamScores | None):
    """Validation: the loss terms and the median-aligned depth AbsRel on fixed clips, the test
    protocol on the first ``frames`` frames of the validation sequences (``stream_scores``,
    logged as ``stream_*``), and the first clip's depth and colour beside the ground truth as
    images."""

    def run(module, step: int) -> tuple[dict, dict]:
        sums: dict[str, float] = {}
        rel = []
        outs = []
        for clip in clips:  # one streamed pass per clip serves the losses, depth and images
            n = clip["img"].shape[0]
            out = task.run_clip(clip, n)
            outs.append(out)
            _, logs = task.losses([clip], [out], min(task.clip_length, n))
            for k, v in logs.items():
                sums[k] = sums.get(k, 0.0) + v / len(clips)
            for t in range(n):
                rel.append(depth_abs_rel(out["pts_self"][t, ..., 2], clip["pts_self"][t, ..., 2],
                                         clip["valid"][t]))
        sums["depth_abs_rel"] = float(sum(r for r in rel if math.isfinite(r)) / max(len(rel), 1))
        if frames > 0 and stream_scores is not None:
            sums.update({f"stream_{k}": v for k, v in
                         stream_scores(task.model, task.body_model, sequences, frames).items()})
        clip, out = clips[0], outs[0]
        z, zg = out["pts_self"][0, ..., 2], clip["pts_self"][0, ..., 2]
        top = float(zg[clip["valid"][0]].max()) if clip["valid"][0].any() else 1.0

        def gray(d):
            return (d / top).clamp(0, 1)[..., None].expand(*d.shape, 3)

        images = {"val/depth_pred_gt": torch.cat([gray(z), gray(zg)], 1),
                  "val/rgb_pred_gt": torch.cat([out["rgb"][0], clip["img"][0].permute(1, 2, 0)],
                                               1) * 0.5 + 0.5}
        return sums, images

    return run


def warm_start(model, init: str) -> None:
    """Load the weights of ``init`` (``"tiny"``: the shipped prior; or a prior file) into
    ``model`` in place, every tensor strictly (every tensor must fit; settings that change no
    weight, such as the human branch's input size or the file's NMS, are the model's own)."""
    from gush3r.foundation import Human3R
    from gush3r.foundation.human3r import shipped_pretrained

    if init in shipped_pretrained():
        src = Human3R.from_pretrained(init)
    elif Path(init).is_file():
        src = Human3R.from_official(init)
    else:
        raise FileNotFoundError(f"--init {init}: neither a shipped prior "
                                f"({', '.join(shipped_pretrained()) or 'none'}) nor a file")
    sd = {k: v.float() if v.is_floating_point() else v for k, v in src.state_dict().items()}
    own = model.state_dict()
    bad = sorted(set(sd) ^ set(own)) + sorted(k for k in set(sd) & set(own)
                                              if sd[k].shape != own[k].shape)
    if bad:
        diff = sorted(k for k, v in src.cfg.layout().to_dict().items()
                      if model.cfg.layout().to_dict()[k] != v)
        raise ValueError(f"--init {init}: its weights do not fit the run's layout (it differs "
                         f"in {', '.join(diff)}; {len(bad)} tensors, e.g. {bad[0]})")
    model.load_state_dict(sd, strict=True)


@in_run_folder
def train_prior(out: str | Path, data: str | Path | None, cfg: TrainConfig, *,
                val: str | Path | None = None, generate: int = 64, resume: bool = False,
                device: str = "cpu", time_limit_s: float | None = None,
                stop_at: int | None = None, progress: bool = True,
                body_model: BodyModel | None = None,
                init: str | Path | None = None,
                stream_scores: StreamScores | None = None) -> Trainer:
    """Train (or continue training) the prior; returns the :class:`Trainer` after ``fit``.

    Args:
        out: the run folder (config, checkpoint, logs).
        data: a folder of ``gush3r synth`` sequences; None generates ``generate`` sequences on
            the fly into ``out/synth``.
        cfg: the run's settings, with a :class:`PriorTaskConfig` as ``task``.
        val: a folder of validation sequences (the first clip of each, at most 4).
        resume: continue from ``out/checkpoint.pt``.
        overwrite: start anew in a folder holding a previous run (its run files are removed;
            without this or ``resume`` that is an error, before any data is generated).
        time_limit_s, stop_at: stop early (a checkpoint is written; resume continues).
        init: warm start: the weights of ``"tiny"`` (the shipped prior) or of a prior file
            (``gush3r train export`` or a converted Human3R of the same layout) replace the
            fresh ones before the first step; the optimiser, the warm-up and the schedule
            start anew. Recorded in the run's config, so a resume loads the checkpoint instead.
        stream_scores: with ``val``, also score the prior with the test protocol on the first
            ``task.val_frames`` frames of the validation sequences (``gush3r train prior``
            passes :func:`gush3r.eval.video_depth.prior_stream_scores`).
    """
    from gush3r.body import AnnyBody
    from gush3r.foundation import Human3R

    task_cfg = cfg.task
    if not isinstance(task_cfg, PriorTaskConfig):
        raise ValueError("TrainConfig.task must be a PriorTaskConfig for the prior")
    if data is not None and not Path(data).is_dir():
        raise FileNotFoundError(f"--data {data}: no such folder")
    bm = body_model if body_model is not None else AnnyBody()
    model = Human3R.from_preset(task_cfg.preset, body_model=bm, seed=cfg.seed).train()
    ckpt = Path(out) / "checkpoint.pt"
    if resume and ckpt.is_file():
        # the checkpoint holds the weights: the warm start it was made with is only recorded
        import dataclasses

        from gush3r.train.checkpoint import load_checkpoint

        saved = json.loads(load_checkpoint(ckpt)["config"]).get("task") or {}
        if init is None and saved.get("init"):
            init = saved["init"]
        cfg = dataclasses.replace(cfg, task=dataclasses.replace(task_cfg, init=init))
        task_cfg, init = cfg.task, None
    if init is not None:
        warm_start(model, str(init))
        if task_cfg.init != str(init):
            import dataclasses

            cfg = dataclasses.replace(cfg, task=dataclasses.replace(task_cfg, init=str(init)))
            task_cfg = cfg.task
    # the ray-map branch and the training-time mask tokens take no part in a forward pass
    for name, p in model.named_parameters():
        if name.startswith(("patch_embed_ray_map", "enc_blocks_ray_map", "enc_norm_ray_map",
                            "masked_", "mhmr_masked_")):
            p.requires_grad_(False)
    spec = _spec(model, task_cfg)
    out = Path(out)
    clips = PriorClips(data, spec, generate=generate, cache=out / "synth", seed=cfg.seed,
                       body_model=bm)
    task = PriorTask(model, bm, task_cfg)
    val_fn = None
    if val is not None:
        from gush3r.data.open import open_dataset

        vclips = []
        vseqs = open_dataset(val, "synth")[:4]
        for s in vseqs:
            n = min(len(s), task_cfg.clip_max)
            vclips.append(clip_targets(s, list(range(n)), spec, bm))  # never augmented
        val_fn = _val_fn(task, vclips, vseqs, task_cfg.val_frames, stream_scores)
    trainer = Trainer(task, PriorLoss(task), clips, cfg, out, device=device,
                      collate=collate_clips, val_fn=val_fn, resume=resume, progress=progress,
                      find_unused_parameters=True)
    trainer.fit(stop_at=stop_at, time_limit_s=time_limit_s)
    return trainer


def export_prior(run: str | Path, dst: str | Path, *, half: bool = True) -> Path:
    """Write the Human3R weights of a run's checkpoint (``run/checkpoint.pt`` or a
    checkpoint file) to ``dst`` (safetensors with the layout's config; float16 with
    ``half``), readable by :meth:`Human3R.from_official` and ``from_pretrained``."""
    from gush3r.foundation import Human3R
    from gush3r.foundation.official import save_safetensors
    from gush3r.foundation.presets import preset
    from gush3r.train.checkpoint import load_checkpoint

    path = Path(run)
    if path.is_dir():
        path = path / "checkpoint.pt"
    state = load_checkpoint(path)
    saved = json.loads(state["config"])
    task = saved.get("task") or {}
    name = task.get("preset", "tiny") if isinstance(task, dict) else "tiny"
    sd = {k[len("model."):]: v for k, v in state["model"].items() if k.startswith("model.")}
    if not sd:
        raise ValueError(f"{path}: no prior weights in it (not a `gush3r train prior` run)")
    model = Human3R(preset(name))
    model.load_state_dict(sd)
    if half:
        model = model.half()
    return save_safetensors(model, dst)

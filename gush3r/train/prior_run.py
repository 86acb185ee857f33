"""One training run of the prior (what ``gush3r train prior`` runs), and its export.

:func:`train_prior` builds the model, the clips and the task, and runs the
:class:`~gush3r.train.Trainer` (resumable; under ``torchrun`` data-parallel);
:func:`export_prior` writes a run's weights as the safetensors file
:meth:`~gush3r.foundation.Human3R.from_pretrained` loads.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import torch

from gush3r.train.config import TrainConfig
from gush3r.train.prior_data import ClipSpec, PriorClips, clip_targets, collate_clips
from gush3r.train.prior_task import PriorLoss, PriorTask, PriorTaskConfig, depth_abs_rel
from gush3r.train.trainer import Trainer

__all__ = ["default_config", "export_prior", "train_prior"]


def default_config(steps: int = 1800) -> TrainConfig:
    """The settings the shipped ``tiny`` prior was trained with (docs/models.md)."""
    return TrainConfig(steps=steps, batch_size=2, lr=3e-4, weight_decay=0.05,
                       warmup_steps=100, min_lr_ratio=0.05, grad_clip=1.0, log_every=10,
                       val_every=300, checkpoint_every=100, task=PriorTaskConfig(
                           clip_min=4, clip_max=6, curriculum_steps=steps // 2))


def _spec(model, task: PriorTaskConfig) -> ClipSpec:
    from gush3r.foundation.presets import PRESET_IMAGE_SIZE

    c = model.cfg
    return ClipSpec(length=task.clip_max, max_stride=task.max_stride,
                    image_size=PRESET_IMAGE_SIZE.get(task.preset, 512),
                    mhmr_res=c.mhmr_img_res, dino_patch=c.dino_patch)


def _val_fn(task: PriorTask, clips: list[dict]):
    """Validation: the loss terms and the median-aligned depth AbsRel on fixed clips, and the
    first clip's depth and colour beside the ground truth as images."""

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


def train_prior(out: str | Path, data: str | Path | None, cfg: TrainConfig, *,
                val: str | Path | None = None, generate: int = 64, resume: bool = False,
                device: str = "cpu", time_limit_s: float | None = None,
                stop_at: int | None = None, progress: bool = True, body_model=None) -> Trainer:
    """Train (or continue training) the prior; returns the :class:`Trainer` after ``fit``.

    Args:
        out: the run folder (config, checkpoint, logs).
        data: a folder of ``gush3r synth`` sequences; None generates ``generate`` sequences on
            the fly into ``out/synth``.
        cfg: the run's settings, with a :class:`PriorTaskConfig` as ``task``.
        val: a folder of validation sequences (the first clip of each, at most 4).
        resume: continue from ``out/checkpoint.pt``.
        time_limit_s, stop_at: stop early (a checkpoint is written; resume continues).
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
        for s in open_dataset(val, "synth")[:4]:
            n = min(len(s), task_cfg.clip_max)
            vclips.append(clip_targets(s, list(range(n)), spec, bm))
        val_fn = _val_fn(task, vclips)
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
    from gush3r.foundation.checkpoint import save_safetensors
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

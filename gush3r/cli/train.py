"""`gush3r train prior | scene | human | export` (over `gush3r.train`)."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Annotated

import typer

from gush3r.cli._base import (
    Device,
    app,
    cli_command,
)

train_app = typer.Typer(help="train gush3r's models (resumable; data-parallel under torchrun)",
                        no_args_is_help=True)
app.add_typer(train_app, name="train")


def _report_run(name: str, trainer, out: str, t0: float) -> None:
    """What ``gush3r train NAME`` prints when it ends (on the main process)."""
    if trainer.info.is_main:
        steps = trainer.cfg.steps
        print(f"gush3r train {name}: step {trainer.step} of {steps} in "
              f"{time.perf_counter() - t0:.0f} s -> {Path(out) / 'checkpoint.pt'}")
        if trainer.step < steps:
            print("  (stopped early: add --resume to continue)")


def _run_settings(out: str, resume: bool, task_type: type, steps: int | None):
    """On ``--resume`` of a run that has its ``OUT/config.json``: the run's own settings
    (``steps`` replacing its step count when given), so a resume needs no ``--set`` again
    and a default derived from ``--steps`` (the curriculum's length) stays the run's.
    Otherwise None (a new run starts from the defaults)."""
    from dataclasses import replace

    from gush3r.train.config import train_config_from_dict

    path = Path(out) / "config.json"
    if not (resume and path.is_file() and (Path(out) / "checkpoint.pt").is_file()):
        return None
    try:
        cfg = train_config_from_dict(json.loads(path.read_text()), task_type)
    except (ValueError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path}: cannot read the run's settings to resume it ({exc})"
                         ) from None
    return cfg if steps is None else replace(cfg, steps=steps)


#: options every `gush3r train` command takes
_TrainVal = Annotated[str | None, typer.Option(help="a folder of validation sequences")]
_TrainGenerate = Annotated[int, typer.Option(
    min=1, help="without --data: sequences to generate on the fly")]
_TrainResume = Annotated[bool, typer.Option(
    help="continue OUT/checkpoint.pt with the run's own settings (OUT/config.json; --steps "
         "may extend it, a --set that differs is refused)")]
_TrainOverwrite = Annotated[bool, typer.Option(
    help="start anew in an OUT that holds a run (its checkpoint, config, log and images are "
         "removed; OUT/synth is kept)")]
_TrainHours = Annotated[float | None, typer.Option(
    min=0.0, help="stop after this many hours at a checkpoint (resume to go on)")]
_TrainStopAt = Annotated[int | None, typer.Option(
    min=1, help="stop at this step (resume to go on)")]
_TrainProgress = Annotated[bool, typer.Option(help="show a progress bar")]


@cli_command("prior", help="train the foundation prior (tiny) on synthetic sequences",
          parent=train_app, group="train")
def train_prior_cmd(
    out: Annotated[str, typer.Option(help="the run folder (checkpoint, logs, config)")],
    data: Annotated[str | None, typer.Option(
        help="a folder of `gush3r synth` sequences (default: generate them on the fly into "
             "OUT/synth)")] = None,
    preset: Annotated[str | None, typer.Option(
        help="the layout to train (default: tiny, or the run's own on --resume)")] = None,
    steps: Annotated[int | None, typer.Option(
        min=1, help="optimiser steps in all (default: 1800 for a new run, the run's own on "
                    "--resume)")] = None,
    val: _TrainVal = None,
    generate: _TrainGenerate = 64,
    resume: _TrainResume = False,
    overwrite: _TrainOverwrite = False,
    hours: _TrainHours = None,
    stop_at: _TrainStopAt = None,
    set_: Annotated[list[str] | None, typer.Option(
        "--set", help="override a setting: NAME=VALUE (lr=3e-4, batch_size=4, "
                      "task.clip_max=8, ...); repeatable")] = None,
    init: Annotated[str | None, typer.Option(
        help="warm start from these weights: tiny (the shipped prior) or a prior "
             ".safetensors of the same layout; a fresh warm-up and schedule")] = None,
    device: Annotated[Device, typer.Option(help="cpu or cuda")] = Device.cpu,
    progress: _TrainProgress = True,
) -> int:
    from dataclasses import replace

    from gush3r.eval.video_depth import prior_stream_scores
    from gush3r.train.config import apply_overrides
    from gush3r.train.prior_run import default_config, train_prior
    from gush3r.train.prior_task import PriorTaskConfig

    cfg = _run_settings(out, resume, PriorTaskConfig, steps)
    if cfg is None:
        cfg = default_config(1800 if steps is None else steps)
        cfg = replace(cfg, task=replace(cfg.task, preset=preset or "tiny"))
    elif preset is not None:
        cfg = replace(cfg, task=replace(cfg.task, preset=preset))
    cfg = apply_overrides(cfg, list(set_ or []))
    t0 = time.perf_counter()
    trainer = train_prior(out, data, cfg, val=val, generate=generate, resume=resume,
                          overwrite=overwrite, device=Device(device).value,
                          time_limit_s=None if hours is None else hours * 3600.0,
                          stop_at=stop_at, progress=progress, init=init,
                          stream_scores=prior_stream_scores)
    _report_run("prior", trainer, out, t0)
    return 0


def _train_decoder_cmd(decoder: str, out: str, data: str | None, prior: str | None,
                       steps: int | None,
                       val: str | None, generate: int, resume: bool, hours: float | None,
                       stop_at: int | None, set_: list[str] | None, device: str,
                       progress: bool, init: str | None, overwrite: bool = False) -> int:
    from dataclasses import replace

    from gush3r.train.config import apply_overrides
    from gush3r.train.decoder_run import default_config, train_decoder
    from gush3r.train.decoder_task import DecoderTaskConfig

    cfg = _run_settings(out, resume, DecoderTaskConfig, steps)
    if cfg is None:
        cfg = default_config(decoder, 2000 if steps is None else steps, prior or "tiny")
    elif prior is not None:
        cfg = replace(cfg, task=replace(cfg.task, prior=prior))
    cfg = apply_overrides(cfg, list(set_ or []))
    if cfg.task.decoder != decoder:
        cfg = replace(cfg, task=replace(cfg.task, decoder=decoder))
    t0 = time.perf_counter()
    trainer = train_decoder(out, data, cfg, val=val, generate=generate, resume=resume,
                            overwrite=overwrite, device=device, stop_at=stop_at,
                            progress=progress, init=init,
                            time_limit_s=None if hours is None else hours * 3600.0)
    _report_run(decoder, trainer, out, t0)
    return 0


def _decoder_command(decoder: str, what: str):
    def cmd(
        out: Annotated[str, typer.Option(help="the run folder (checkpoint, logs, config)")],
        data: Annotated[str | None, typer.Option(
            help="a folder of `gush3r synth` sequences (default: generate them on the fly "
                 "into OUT/synth)")] = None,
        prior: Annotated[str | None, typer.Option(
            help="the frozen prior: tiny (the shipped model), oracle (ground truth, tiny's "
                 "tokens) or a Human3R checkpoint file (default: tiny, or the run's own on "
                 "--resume)")] = None,
        steps: Annotated[int | None, typer.Option(
            min=1, help="optimiser steps in all (default: 2000 for a new run, the run's own "
                        "on --resume)")] = None,
        val: _TrainVal = None,
        generate: _TrainGenerate = 64,
        resume: _TrainResume = False,
        overwrite: _TrainOverwrite = False,
        hours: _TrainHours = None,
        stop_at: _TrainStopAt = None,
        set_: Annotated[list[str] | None, typer.Option(
            "--set", help="override a setting: NAME=VALUE (lr=1e-3, batch_size=1, "
                          "task.w_depth=0, task.memory=false, ...); repeatable")] = None,
        init: Annotated[str | None, typer.Option(
            help="start from the decoders of this decoders .safetensors file")] = None,
        device: Annotated[Device, typer.Option(help="cpu or cuda")] = Device.cpu,
        progress: _TrainProgress = True,
    ) -> int:
        return _train_decoder_cmd(decoder, out, data, prior, steps, val, generate, resume,
                                  hours, stop_at, set_, Device(device).value, progress, init,
                                  overwrite)

    cmd.__doc__ = what
    return cmd


cli_command("scene", help="train the Scene Gaussian Decoder (eq. 8-9) on synthetic sequences, "
                       "the prior frozen", parent=train_app, group="train")(
    _decoder_command("scene", "train the Scene Gaussian Decoder"))
cli_command("human", help="train the Human Gaussian Decoder (eq. 10-11) on synthetic sequences, "
                       "the prior frozen", parent=train_app, group="train")(
    _decoder_command("human", "train the Human Gaussian Decoder"))


@cli_command("export", help="write trained weights as safetensors (float16 by default): a "
                         "prior run (RUN OUT), loadable with Human3R.from_official / --model; "
                         "or decoder runs (SCENE_RUN HUMAN_RUN OUT, either alone with the other "
                         "decoder from --base), loadable with --decoders / from_pretrained",
          parent=train_app, group="train")
def train_export_cmd(
    paths: Annotated[list[str], typer.Argument(
        help="the run folder(s) (or their checkpoint.pt), then the .safetensors file")],
    half: Annotated[bool, typer.Option(help="store float16 weights")] = True,
    base: Annotated[str | None, typer.Option(
        help="decoders: the file the untrained decoder comes from (default: the shipped "
             "tiny decoders)")] = None,
    overwrite: Annotated[bool, typer.Option(help="replace an existing OUT file")] = False,
) -> int:
    from gush3r.io.outputs import check_new_file
    from gush3r.train.checkpoint import load_checkpoint

    if len(paths) < 2:
        raise ValueError("give the run folder(s) and then the output .safetensors file")
    *runs, out = paths
    if not out.endswith(".safetensors"):
        raise ValueError(f"{out}: the output must end in .safetensors")
    check_new_file(out, overwrite=overwrite)
    kinds = []
    for r in runs:
        ck = Path(r) / "checkpoint.pt" if Path(r).is_dir() else Path(r)
        task = json.loads(load_checkpoint(ck)["config"]).get("task") or {}
        kinds.append(task.get("decoder", "prior") if isinstance(task, dict) else "prior")
    if "prior" in kinds:
        if len(runs) != 1:
            raise ValueError("a prior run exports alone: gush3r train export RUN OUT")
        from gush3r.train.prior_run import export_prior

        path = export_prior(runs[0], out, half=half)
    else:
        from gush3r.train.decoder_run import export_decoders

        path = export_decoders(runs, out, half=half, base=base)
    print(f"gush3r train export: {path} ({path.stat().st_size / 1e6:.1f} MB)")
    return 0



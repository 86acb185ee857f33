"""`gush3r eval`: the paper's protocols (over `gush3r.eval.nvs`, `gush3r.eval.video_depth` and
`gush3r.eval.speed`)."""

from __future__ import annotations

import time
from enum import Enum
from pathlib import Path
from typing import Annotated

import torch
import typer

from gush3r.cli._base import (
    CAMERAS_HELP,
    BodyModelName,
    CameraSource,
    Device,
    Precision,
    cli_command,
)


class Protocol(str, Enum):
    nvs = "nvs"
    depth = "depth"
    speed = "speed"
    real = "real"


class ColmapMask(str, Enum):
    none = "none"
    prior = "prior"


class DataFormat(str, Enum):
    synth = "synth"
    neuman = "neuman"
    emdb = "emdb"
    bedlam = "bedlam"


class PriorRows(str, Enum):
    model = "model"
    oracle = "oracle"
    both = "both"


class BodySource(str, Enum):
    prior = "prior"
    gt = "gt"


class DepthAlign(str, Enum):
    scale = "scale"
    median = "median"
    scale_shift = "scale_shift"
    metric = "metric"


@cli_command("eval", help="evaluate with the paper's protocols (novel views, video depth, speed) "
                       "or on real clips against COLMAP (real), and write JSON plus a "
                       "markdown table")
def evaluate(
    protocol: Annotated[Protocol, typer.Argument(help="nvs, depth, speed or real")],
    data: Annotated[str | None, typer.Option(
        help="nvs, depth, speed: a dataset folder (or one sequence)")] = None,
    clips: Annotated[list[str] | None, typer.Option(
        help="real: a folder of clips at the manifest's paths (repeat for several; "
             "docs/results-real.md)")] = None,
    manifest: Annotated[str | None, typer.Option(
        help="real: a clip manifest JSON instead of the shipped one")] = None,
    only: Annotated[str | None, typer.Option(
        help="real: these clips only (comma-separated names)")] = None,
    every: Annotated[str, typer.Option(
        help="real: novel-view rows, reconstructing from every k-th frame (comma-separated; "
             "'' for none)")] = "2,4",
    colmap_size: Annotated[int, typer.Option(
        min=32, help="real: the long side of the images COLMAP sees")] = 640,
    colmap_mask: Annotated[ColmapMask, typer.Option(
        help="real: COLMAP's features everywhere (none) or off the prior's human mask "
             "(prior)")] = ColmapMask.none,
    cache: Annotated[str | None, typer.Option(
        help="real: where COLMAP references are cached (default: "
             "~/.cache/gush3r/colmap; '' for none)")] = None,
    figures: Annotated[str | None, typer.Option(
        help="real: write one picture per clip (and all of them in one) into this "
             "folder")] = None,
    fmt: Annotated[DataFormat, typer.Option(
        "--format", help="layout of --data: synth (gush3r sequences), neuman, emdb, bedlam")]
        = DataFormat.synth,
    model: Annotated[str, typer.Option(
        help="tiny, another preset (random weights), or a Human3R checkpoint (.pth / "
             ".safetensors)")] = "tiny",
    prior: Annotated[PriorRows, typer.Option(
        help="rows: the model's own prior, the oracle (ground truth, the paper's +GT), or "
             "both")] = PriorRows.both,
    views: Annotated[int, typer.Option(min=2, help="nvs: input frames per window")] = 4,
    span: Annotated[int, typer.Option(min=3, help="nvs: frames per window")] = 32,
    windows: Annotated[int, typer.Option(
        min=0, help="nvs: windows per sequence (0: all)")] = 1,
    body: Annotated[BodySource, typer.Option(
        help="nvs: pose people with the prior's or the ground-truth body parameters")]
        = BodySource.prior,
    refine: Annotated[str | None, typer.Option(
        metavar="SECONDS", help="nvs: also refine each window on its input frames for these "
                                "budgets (comma-separated, e.g. 10,30,60: one run, scored at "
                                "each) and score the refined results; real: one budget, a "
                                "further row per novel-view row")] = None,
    refine_cameras: Annotated[bool, typer.Option(
        help="nvs --refine: also refine the input cameras")] = False,
    align: Annotated[DepthAlign, typer.Option(help="depth: per-sequence alignment")]
        = DepthAlign.scale,
    max_frames: Annotated[int | None, typer.Option(
        min=1, help="depth and speed: the first N frames of each sequence")] = None,
    render: Annotated[bool, typer.Option(
        help="depth: also reconstruct and score the rendered Gaussians' depth "
             "(--no-render: the prior alone, much faster)")] = True,
    random_weights: Annotated[bool, typer.Option(
        help="use random weights even where a preset ships trained ones")] = False,
    decoders: Annotated[str | None, typer.Option(
        help="a decoders .safetensors file (gush3r train export) instead of the shipped "
             "one")] = None,
    limit: Annotated[int | None, typer.Option(
        min=1, help="evaluate the first N sequences only (a quick run)")] = None,
    out: Annotated[str, typer.Option(
        help="results JSON (a markdown table is written beside it, .md)")] = "results.json",
    body_model: Annotated[BodyModelName, typer.Option(
        help="the model's body model: anny (tiny) or smplx (released Human3R)")]
        = BodyModelName.anny,
    smplx: Annotated[str | None, typer.Option(help="SMPLX_NEUTRAL.npz for --body-model smplx")]
        = None,
    image_size: Annotated[int | None, typer.Option(
        min=32, help="network image long side (default: the preset's)")] = None,
    device: Annotated[Device, typer.Option(help="cpu or cuda")] = Device.cpu,
    seed: Annotated[int, typer.Option(help="seed of any random initialisation")] = 0,
    precision: Annotated[Precision, typer.Option(
        help="fp32, or bf16 (bfloat16 autocast in the prior and decoders)")] = Precision.fp32,
    cameras: Annotated[CameraSource, typer.Option(help=CAMERAS_HELP)] = CameraSource.track,
    overwrite: Annotated[bool, typer.Option(
        help="replace an existing --out JSON (and its .md)")] = False,
) -> int:
    from tqdm import tqdm

    from gush3r import __version__
    from gush3r.data.open import open_dataset
    from gush3r.eval.nvs import NVSConfig, nvs
    from gush3r.eval.report import table
    from gush3r.eval.speed import speed
    from gush3r.eval.video_depth import video_depth
    from gush3r.io.outputs import check_new_file, output_lock
    from gush3r.stream.model import ModelSpec, load_model

    out_path = Path(out)
    if out_path.is_dir():
        raise ValueError(f"--out {out_path} is a folder; give a .json file name")
    if not out_path.parent.is_dir():
        raise FileNotFoundError(f"--out {out_path}: folder {out_path.parent} does not exist")
    for p in (out_path, out_path.with_suffix(".md")):
        check_new_file(p, overwrite=overwrite)
    with output_lock(out_path, "gush3r eval"):
        proto = Protocol(protocol).value
        if proto == "real":
            return _real(out_path, clips=clips, manifest=manifest, only=only, every=every,
                         colmap_size=colmap_size, colmap_mask=ColmapMask(colmap_mask).value,
                         cache=cache, figures=figures, refine=refine, max_frames=max_frames,
                         spec=ModelSpec(prior=model, body_model_name=BodyModelName(
                             body_model).value, smplx=smplx, device=Device(device).value,
                             seed=seed, image_size=image_size, pretrained=not random_weights,
                             precision=Precision(precision).value, decoders=decoders,
                             cameras=CameraSource(cameras).value))
        if data is None:
            raise ValueError(f"eval {proto}: give --data (a dataset folder)")
        seqs = open_dataset(data, DataFormat(fmt).value)
        if limit:
            seqs = seqs[:limit]
        if not seqs:
            raise ValueError(f"--data {data}: no {DataFormat(fmt).value} sequences found")
        which = PriorRows(prior).value
        oracles = {"model": [False], "oracle": [True], "both": [False, True]}[which]
        budgets = _budgets(refine)
        if budgets and proto != "nvs":
            raise ValueError("--refine is an nvs option")
        cfg = NVSConfig(views=views, span=span, max_windows=windows or None,
                        body_source=BodySource(body).value, refine=budgets,
                        refine_cameras=refine_cameras) if proto == "nvs" else None
        rows = []
        t0 = time.perf_counter()
        for oracle in oracles:
            m = load_model(ModelSpec(prior=model, oracle=oracle,
                                     body_model_name=BodyModelName(body_model).value,
                                     smplx=smplx, device=Device(device).value, seed=seed,
                                     image_size=image_size, pretrained=not random_weights,
                                     precision=Precision(precision).value, decoders=decoders,
                                     cameras=CameraSource(cameras).value))
            bar = tqdm(seqs, desc=f"{proto}: {m.name}", unit="seq")
            if proto == "nvs":
                rows.append(nvs(m, bar, cfg, progress=bar.write))
            elif proto == "depth":
                rows.append(video_depth(m, bar, align=DepthAlign(align).value,
                                        max_frames=max_frames, progress=bar.write, render=render))
            else:
                rows.append(speed(m, seqs[0], frames=max_frames))
            bar.close()
        report = table(proto, rows)
        result = {"protocol": proto, "data": str(data), "format": DataFormat(fmt).value,
                  "sequences": [str(s.path) for s in seqs], "versions": {
                      "gush3r": __version__, "torch": torch.__version__},
                  "threads": torch.get_num_threads(), "seconds": time.perf_counter() - t0,
                  "rows": rows}
        md = _write_result(out_path, result, report)
        print(f"gush3r eval: {len(seqs)} sequences, {len(rows)} rows in "
              f"{result['seconds']:.1f} s -> {out_path}, {md}")
        return 0




def _real(out_path: Path, *, clips, manifest, only, every, colmap_size, colmap_mask, cache,
          figures, refine, max_frames, spec) -> int:
    """``gush3r eval real``: the real-footage protocol over the clips found."""
    from gush3r import __version__
    from gush3r.cache import cache_root
    from gush3r.eval.clips import file_problems, find_clips
    from gush3r.eval.colmap import ColmapConfig, colmap_version
    from gush3r.eval.real import RealConfig, real
    from gush3r.eval.real_figure import sheet
    from gush3r.eval.report import real_table
    from gush3r.stream.model import load_model

    if not clips:
        raise ValueError("eval real: give --clips DIR (a folder holding the clips at the "
                         "manifest's paths; docs/results-real.md)")
    colmap = colmap_version()  # pycolmap installed? (an error naming the extra otherwise)
    names = [n.strip() for n in only.split(",") if n.strip()] if only else None
    found, missing = find_clips(clips, manifest, names)
    for c, why in missing:
        print(f"gush3r eval real: skipping {c.name}: {why}")
    if not found:
        raise ValueError(f"eval real: none of the manifest's clips is in {', '.join(clips)}")
    differs = {c.name: p for c in found if (p := file_problems(c))}
    for name, p in differs.items():
        print(f"gush3r eval real: {name} is not the manifest's file, its numbers are not "
              f"comparable with docs/results-real.md: {'; '.join(p)}")
    budgets = _budgets(refine)
    if len(budgets) > 1:
        raise ValueError(f"eval real: --refine takes one budget, got {refine}")
    ks = tuple(int(k) for k in every.split(",") if k.strip()) if every else ()
    cache_dir = (str(cache_root() / "colmap") if cache is None else cache) or None
    cfg = RealConfig(every=ks, max_frames=max_frames,
                     colmap=ColmapConfig(size=colmap_size, mask=colmap_mask),
                     cache=cache_dir, refine=budgets[0] if budgets else 0.0,
                     figures=figures)
    m = load_model(spec)
    t0 = time.perf_counter()
    result = real(m, found, cfg, missing, progress=print)
    result |= {"clips_dirs": [str(c) for c in clips], "files_differ": differs, "versions": {
        "gush3r": __version__, "torch": torch.__version__, "colmap": colmap},
        "threads": torch.get_num_threads(), "seconds": time.perf_counter() - t0}
    if figures:
        pics = [Path(r["figure"]) for r in result["clips"] if r.get("figure")]
        if pics:
            result["sheet"] = str(sheet(pics, Path(figures) / "real_clips.png"))
    report = real_table(result)
    md = _write_result(out_path, result, report)
    print(f"gush3r eval real: {len(found)} clips in {result['seconds']:.1f} s -> {out_path}, "
          f"{md}")
    return 0


def _write_result(out_path: Path, result: dict, report: str) -> Path:
    """The JSON at ``out_path`` and the markdown beside it (each written aside, then renamed);
    the report printed. Returns the markdown's path."""
    import json

    from gush3r.io.atomic import atomic_write_bytes

    atomic_write_bytes(out_path, [json.dumps(result, indent=1, default=float).encode()])
    md = atomic_write_bytes(out_path.with_suffix(".md"), [report.encode()])
    print(report)
    return md


def _budgets(text: str | None) -> tuple[float, ...]:
    """``--refine 10,30,60`` -> ``(10.0, 30.0, 60.0)``, errors naming the bad value."""
    if not text:
        return ()
    out = []
    for part in text.split(","):
        try:
            v = float(part)
        except ValueError:
            raise ValueError(f"--refine {text}: {part!r} is not a number of seconds") from None
        if not v > 0:
            raise ValueError(f"--refine {text}: budgets must be > 0 seconds")
        out.append(v)
    return tuple(sorted(set(out)))

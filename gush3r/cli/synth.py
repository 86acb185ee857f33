"""`gush3r synth`: synthetic sequences (over `gush3r.data.synth.generate_sequences`)."""

from __future__ import annotations

import time
from enum import Enum
from pathlib import Path
from typing import Annotated

import typer

from gush3r.cli._base import (
    SizeOption,
    Split,
    cli_command,
    parse_people,
    parse_size,
)


class Textures(str, Enum):
    procedural = "procedural"
    natural = "natural"


@cli_command("synth", help="generate synthetic sequences (people in a scene) for training")
def synth(
    out: Annotated[str, typer.Option(help="output folder, one sub-folder per sequence")]
        = "synth_out",
    sequences: Annotated[int, typer.Option(min=1, help="number of sequences")] = 1,
    frames: Annotated[int, typer.Option(min=1, help="frames per sequence")] = 32,
    size: SizeOption = "512x384",
    seed: Annotated[int, typer.Option(min=0, help="random seed of the first sequence (>= 0)")]
        = 0,
    people: Annotated[str, typer.Option(
        parser=parse_people, metavar="N|LO-HI",
        help="people per sequence: a count (2) or a range (1-4), at most 8")] = "1-4",
    split: Annotated[Split | None, typer.Option(
        help="train, val or test: seeds come from that split's disjoint range (a seed outside "
             "it counts from the range's start) and the split is recorded in meta.json")] = None,
    progress: Annotated[bool, typer.Option(help="show a progress bar")] = True,
    workers: Annotated[int, typer.Option(
        min=1, help="sequences generated at a time, in worker processes")] = 1,
    overwrite: Annotated[bool, typer.Option(
        help="replace finished sequences made with other settings (default: refuse; the "
             "same settings resume, skipping finished ones)")] = False,
    textures: Annotated[Textures, typer.Option(
        help="procedural, or natural: about half the materials and clothes become dead "
             "leaves (natural images' edges and spectrum)")] = Textures.procedural,
) -> int:
    try:
        from gush3r.data.synth import generate_sequences
    except ImportError as exc:
        raise RuntimeError(
            f"the synthetic data generator (gush3r.data.synth) is not available: {exc}"
        ) from None
    w, h = parse_size(size)
    lo, hi = parse_people(people)
    t0 = time.perf_counter()
    paths = generate_sequences(
        out_dir=Path(out), num_sequences=sequences, num_frames=frames, width=w, height=h,
        seed=seed, people=(lo, hi), split=None if split is None else Split(split).value,
        progress=progress, workers=workers, overwrite=overwrite,
        textures=Textures(textures).value,
    )
    dt = time.perf_counter() - t0
    print(f"gush3r synth: {len(paths)} sequences of {frames} frames ({w}x{h}) in {dt:.1f} s "
          f"-> {out}")
    for p in paths:
        print(f"  {p}")
    return 0



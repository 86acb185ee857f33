"""`gush3r info`: what a PLY file, a sequence folder or a reconstruction holds."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from gush3r.cli._base import (
    cli_command,
)


def _sequence_info(path: Path) -> None:
    from gush3r.data.sequence import Sequence

    seq = Sequence(path)
    m = seq.meta
    people = f"{m.num_people} people" if m.num_people != 1 else "1 person"
    ids = f" (ids {m.person_ids})" if m.num_people else ""
    print(f"{path}: gush3r sequence, {m.num_frames} frames of {m.width}x{m.height} at "
          f"{m.fps:g} fps, {people}{ids}")
    print(f"  body model {m.body_model or 'none'}, split {m.split or 'none'}, "
          f"seed {'none' if m.seed is None else m.seed}")
    if m.source:
        print(f"  source: {m.source}")


def _reconstruction_info(path: Path) -> None:
    from gush3r.app.reconstruct import result_state, summary_line
    from gush3r.stream.result_files import reconstruction_info

    r = reconstruction_info(path)
    state, summary = result_state(path)
    print(f"{path}: gush3r reconstruction, {r['frames']} frames, {state}")
    print(f"  {r['scene_gaussians']} scene Gaussians, {r['tracks']} tracks (body model "
          f"{r['body_model'] or 'none'}), SH degree {r['sh_degree']}, "
          f"{r['bytes'] / 1e6:.1f} MB on disk" + (", posed PLYs" if r["posed_ply"] else ""))
    from gush3r.stream.refine import refined_label

    print(f"  refined: {refined_label(r.get('refined'))}")
    if summary is not None:
        print(f"  gush3r reconstruct: {summary_line(summary)}")
        for w in summary.get("warnings") or []:
            print(f"  warning: {w}")


@cli_command("info", help="describe a 3DGS PLY file, a sequence folder or a reconstruction")
def info(
    path: Annotated[str, typer.Argument(
        help="a .ply file, a sequence folder (meta.json) or a reconstruction (manifest.json)")],
) -> int:
    p = Path(path)
    if p.is_dir():
        if (p / "manifest.json").is_file():
            _reconstruction_info(p)
            return 0
        if not (p / "meta.json").is_file():
            raise FileNotFoundError(f"{p} is a folder without meta.json or manifest.json: "
                                    "neither a gush3r sequence nor a reconstruction")
        _sequence_info(p)
        return 0
    from gush3r.io.ply import load_ply

    g = load_ply(path)
    m = g.means
    print(f"{path}: {g.num} Gaussians, SH degree {g.sh_degree}")
    if g.num:
        print(f"  bounds min {m.min(0).values.tolist()} max {m.max(0).values.tolist()}")
        print(f"  opacity mean {g.opacities.mean():.3f}, scale median "
              f"{g.scales.median():.4g} m")
    return 0



"""`gush3r convert`: checkpoints and Gaussian files from one format to another (over
`gush3r.foundation.official.convert_official` and `gush3r.app.convert`)."""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Annotated

import typer

from gush3r.cli._base import cli_command


def _checkpoint(src: Path, dst: Path, preset: str | None, overwrite: bool) -> None:
    import warnings

    from gush3r.app.convert import is_pickle_file
    from gush3r.foundation.official import CheckpointError, convert_official
    from gush3r.io.outputs import check_new_file

    if dst.suffix != ".safetensors":
        raise ValueError(f"output {dst} must end in .safetensors")
    check_new_file(dst, overwrite=overwrite)
    if is_pickle_file(src):
        print(f"gush3r convert: {src} runs Python pickle to read; convert only files you "
              "trust", file=sys.stderr)
    t0 = time.perf_counter()
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            path = convert_official(src, dst, preset=preset)
    except CheckpointError as exc:
        raise ValueError(str(exc).replace("with preset=", "with --preset")) from None
    print(f"gush3r convert: {src} -> {path} ({path.stat().st_size / 1e6:.1f} MB, "
          f"{time.perf_counter() - t0:.1f} s); load it with Human3R.from_official({str(path)!r})")


@cli_command("convert", help="convert: an official Human3R .pth checkpoint to .safetensors "
                             "(loads without pickle); a 3DGS .ply to .splat or back; a "
                             "reconstruction folder to one .ply per frame (scene and people) "
                             "in the folder DST")
def convert(
    src: Annotated[str, typer.Argument(
        metavar="SRC", help="a checkpoint (.pth), a .ply / .splat file or a reconstruction "
                            "folder")],
    dst: Annotated[str | None, typer.Argument(
        metavar="DST", help="the output: .safetensors (default: next to SRC), .splat / .ply, "
                            "or a folder for a reconstruction's frames")] = None,
    out: Annotated[str | None, typer.Option(
        metavar="PATH", help="the output, as DST (kept for older scripts)")] = None,
    preset: Annotated[str | None, typer.Option(
        help="checkpoints: the layout (672S, 672B, 672L, 896L) when the file stores none")]
        = None,
    frames: Annotated[str | None, typer.Option(
        metavar="A:B[:K]", help="reconstructions: the frames to write (B excluded; default "
                                "all)")] = None,
    scene: Annotated[bool, typer.Option(
        help="reconstructions: include the scene in every frame's PLY (--no-scene: people "
             "only)")] = True,
    overwrite: Annotated[bool, typer.Option(
        help="replace an existing output file, or an earlier export of frames in DST (only "
             "its own files)")] = False,
) -> int:
    s = Path(src)
    if dst is not None and out is not None:
        raise ValueError("give the output once: DST or --out")
    target = dst if dst is not None else out
    if not s.exists():
        raise FileNotFoundError(f"{s} does not exist")
    if s.is_dir():
        from gush3r.app.convert import export_frames, parse_frame_range
        from gush3r.stream.result_files import read_manifest

        if target is None:
            raise ValueError("give the folder to write the frames into: gush3r convert "
                             f"{s} DST")
        n = int(read_manifest(s.resolve())["frames"])
        written = export_frames(s, target, parse_frame_range(frames, n), scene=scene,
                                overwrite=overwrite, progress=True)
        print(f"gush3r convert: {s} -> {len(written)} PLY files in {target}")
        return 0
    suffix = s.suffix.lower()
    if suffix in (".ply", ".splat"):
        from gush3r.app.convert import convert_gaussians

        if target is None:
            target = str(s.with_suffix(".splat" if suffix == ".ply" else ".ply"))
        path, n = convert_gaussians(s, target, overwrite=overwrite)
        print(f"gush3r convert: {s} -> {path} ({n} Gaussians)")
        return 0
    _checkpoint(s, Path(target) if target else s.with_suffix(".safetensors"), preset,
                overwrite)
    return 0

"""`gush3r render`: a 3DGS PLY file to PNG (a thin layer over `gush3r.render.rasterize`)."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Annotated

import torch
import typer

from gush3r.cli._base import (
    Backend,
    SizeOption,
    cli_command,
    parse_size,
)


@cli_command("render", help="render a 3DGS PLY file to PNG")
def render(
    ply: Annotated[str, typer.Argument(help="INRIA-layout 3DGS .ply file")],
    out: Annotated[str | None, typer.Option(
        "-o", "--out", help="output PNG (default: next to the PLY)")] = None,
    depth: Annotated[str | None, typer.Option(
        help="also write a depth visualisation to this PNG")] = None,
    size: SizeOption = "800x600",
    azimuth: Annotated[float, typer.Option(help="degrees around the scene")] = 30.0,
    elevation: Annotated[float, typer.Option(help="degrees above the horizon")] = 25.0,
    fov: Annotated[float, typer.Option(help="horizontal field of view, degrees")] = 50.0,
    background: Annotated[tuple[float, float, float], typer.Option(
        help="background colour R G B in [0, 1]")] = (1.0, 1.0, 1.0),
    backend: Annotated[Backend, typer.Option()] = Backend.auto,
    overwrite: Annotated[bool, typer.Option(
        help="replace existing output PNGs")] = False,
) -> int:
    from gush3r.io.image import depth_to_image, save_image
    from gush3r.io.outputs import check_new_file
    from gush3r.io.ply import load_ply
    from gush3r.procedural import frame_scene
    from gush3r.render import rasterize
    from gush3r.render.budget import check_render_fits

    w, h = parse_size(size)
    out_path = Path(out) if out else Path(ply).with_suffix(".png")
    for p in [out_path] + ([Path(depth)] if depth else []):
        if p.resolve() == Path(ply).resolve():
            raise ValueError(f"{p}: the output would replace the input PLY")
        check_new_file(p, overwrite=overwrite)
    scene = load_ply(ply)
    check_render_fits(w, h, scene.num)
    cam = frame_scene(scene, azimuth, elevation, width=w, height=h, fov_x_deg=fov)
    t0 = time.perf_counter()
    with torch.no_grad():
        result = rasterize(scene, cam, backend=Backend(backend).value,
                           background=torch.tensor(background))
    dt = time.perf_counter() - t0
    save_image(out_path, result.rgb)
    print(f"gush3r render: {scene.num} Gaussians -> {out_path} ({w}x{h}, {1e3 * dt:.0f} ms)")
    if depth:
        save_image(depth, depth_to_image(result.depth, result.alpha))
        print(f"  depth -> {depth}")
    return 0


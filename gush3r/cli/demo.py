"""`gush3r demo`: the method end to end on the shipped model (over `gush3r.app.run_demo`)."""

from __future__ import annotations

from typing import Annotated

import typer

from gush3r.cli._base import CAMERAS_HELP, CameraSource, SizeOption, cli_command, parse_size


@cli_command("demo", help="the method end to end on the shipped model: generate a short "
                          "synthetic sequence with two people, reconstruct it, write the "
                          "reconstruction (scene.ply, people, cameras, videos) and demo.png "
                          "(input | reconstruction | novel view | depth)")
def demo(
    out: Annotated[str, typer.Option(help="output folder")] = "demo_out",
    frames: Annotated[int, typer.Option(min=2, metavar="N", help="frames to generate")] = 24,
    size: SizeOption = "256x192",
    people: Annotated[int, typer.Option(min=1, max=8, metavar="N",
                                        help="people in the sequence (1..8)")] = 2,
    seed: Annotated[int, typer.Option(min=0, metavar="N",
                                      help="which test-split sequence (>= 0)")] = 0,
    overwrite: Annotated[bool, typer.Option(
        help="replace a previous demo in --out (only the demo's own files)")] = False,
    cameras: Annotated[CameraSource, typer.Option(help=CAMERAS_HELP)] = CameraSource.track,
    progress: Annotated[bool, typer.Option(help="show progress bars")] = True,
) -> int:
    from gush3r.app import DemoConfig, ReconstructConfig, run_demo

    w, h = parse_size(size)
    run_demo(out, DemoConfig(frames=frames, width=w, height=h, people=people, seed=seed),
             model=ReconstructConfig(cameras=CameraSource(cameras).value),
             overwrite=overwrite, progress=progress)
    return 0

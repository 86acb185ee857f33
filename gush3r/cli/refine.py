"""`gush3r refine RESULT_DIR`: test-time refinement of a finished result (over
`gush3r.app.refine_result`)."""

from __future__ import annotations

from typing import Annotated

import typer

from gush3r.cli._base import cli_command


@cli_command("refine", help="refine a gush3r reconstruct result on its own frames for a "
                            "time budget (scene, people, optionally cameras), in place or "
                            "into --out")
def refine(
    result: Annotated[str, typer.Argument(metavar="RESULT_DIR",
                                          help="a folder written by gush3r reconstruct")],
    seconds: Annotated[float, typer.Option(
        min=0.1, metavar="S", help="the optimisation's time budget, its set-up included "
                                   "(the videos after it are extra: their cost is said "
                                   "before it starts)")] = 60.0,
    out: Annotated[str | None, typer.Option(
        help="write the refined result here (new or empty folder) instead of in place")]
        = None,
    refine_cameras: Annotated[bool, typer.Option(
        help="also correct each frame's camera and people's translations")] = False,
    frames: Annotated[int | None, typer.Option(
        min=1, metavar="N", help="refine on at most N frames, evenly spaced (default: all)")]
        = None,
    max_gaussians: Annotated[int | None, typer.Option(
        min=1, metavar="N", help="the scene's cap (default: the result's "
                                 "--max-scene-gaussians)")] = None,
    working_size: Annotated[int | None, typer.Option(
        min=0, metavar="PX", help="work on frames with this long side at most (default: "
                                  "the result's --refine-size, 512; 0: the network image's "
                                  "size); the videos keep their own size")] = None,
    videos: Annotated[bool | None, typer.Option(
        "--videos/--no-videos", help="write render_input.mp4 and orbit.mp4 again (default: "
                                     "as the result was made; the cost is said first)")]
        = None,
    video_size: Annotated[int | None, typer.Option(
        min=16, max=4320, metavar="PX", help="the videos' short side at most (default: the "
                                             "result's)")] = None,
    overwrite: Annotated[bool, typer.Option(
        help="replace a previous result in --out")] = False,
    progress: Annotated[bool, typer.Option(help="show progress bars")] = True,
) -> int:
    from gush3r.app.refine import refine_result

    refine_result(result, seconds=seconds, out=out, cameras=refine_cameras,
                  max_frames=frames, max_gaussians=max_gaussians, working_size=working_size,
                  videos=videos, video_size=video_size, overwrite=overwrite,
                  progress=progress)
    return 0

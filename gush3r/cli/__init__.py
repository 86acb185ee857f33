"""The ``gush3r`` command line: one module per command, each a thin layer over a library
function a user can also call from Python.

- ``gush3r demo``: the method end to end on the shipped model (:func:`gush3r.app.run_demo`).
- ``gush3r reconstruct INPUT --out DIR``: a video to Gaussians (:func:`gush3r.app.reconstruct`).
- ``gush3r refine DIR --seconds S``: test-time refinement of a result
  (:func:`gush3r.app.refine.refine_result`).
- ``gush3r view DIR``: the 4D viewer in the browser (:class:`gush3r.viewer.ReconstructionViewer`).
- ``gush3r render SCENE.ply``: a 3DGS PLY file to PNG (:func:`gush3r.render.rasterize`).
- ``gush3r info PATH``: what a PLY file, a sequence or a reconstruction holds.
- ``gush3r convert SRC DST``: checkpoints to safetensors, PLY <-> .splat, a reconstruction's
  frames to one PLY each.
- ``gush3r synth``: synthetic sequences (:func:`gush3r.data.synth.generate_sequences`).
- ``gush3r eval nvs|depth|speed``: the paper's protocols (:mod:`gush3r.eval.nvs`,
  :mod:`gush3r.eval.video_depth`, :mod:`gush3r.eval.speed`); ``gush3r eval real``: real
  clips against COLMAP (:mod:`gush3r.eval.real`).
- ``gush3r train prior|scene|human|export``: training (:mod:`gush3r.train`).
- ``gush3r fetch lpips-vgg|clips``: data gush3r does not ship (LPIPS weights, the real
  benchmark's clips).

:func:`main` runs the command line on a list of arguments and returns the exit code: 0 on
success, 2 (after printing ``gush3r CMD: error: ...``, one line naming the problem) when a
command fails on bad input or files, 130 when interrupted. Usage errors (an unknown option, a
malformed value) exit through :class:`SystemExit` with code 2, as ``--help`` and ``--version``
exit with 0.
"""

from __future__ import annotations

import typer

from gush3r.cli import (  # noqa: F401 - each module registers its command
    convert,
    demo,
    eval,
    fetch,
    info,
    reconstruct,
    refine,
    render,
    synth,
    train,
    view,
)
from gush3r.cli._base import LastRun, app, tidy_metavars

__all__ = ["app", "main"]


def main(argv: list[str] | None = None) -> int:
    """Run the command line on ``argv`` (default ``sys.argv[1:]``); return the exit code."""
    command = typer.main.get_command(app)
    tidy_metavars(command)
    LastRun.code = None
    LastRun.debug = False
    try:
        command.main(args=argv, prog_name="gush3r", standalone_mode=True)
    except SystemExit:
        if LastRun.code is not None:
            return LastRun.code
        raise
    return 0 if LastRun.code is None else LastRun.code

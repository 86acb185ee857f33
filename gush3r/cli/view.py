"""`gush3r view`: the 4D viewer in the browser (over `gush3r.viewer.ReconstructionViewer`)."""

from __future__ import annotations

from typing import Annotated

import typer

from gush3r.cli._base import cli_command


@cli_command("view", help="look at a reconstruction in the browser: scene and people as "
                          "Gaussians, a time slider and play button, the input cameras, "
                          "show/hide, follow the input camera, screenshots (viser; works "
                          "offline)")
def view(
    folder: Annotated[str, typer.Argument(
        metavar="DIR", help="a reconstruction folder (gush3r reconstruct / demo)")],
    port: Annotated[int, typer.Option(min=0, max=65535, metavar="PORT",
                                      help="port to listen on (0: any free one)")] = 8080,
    host: Annotated[str, typer.Option(
        help="address to listen on (0.0.0.0: reachable from other machines)")] = "127.0.0.1",
    max_gaussians: Annotated[int, typer.Option(
        min=0, metavar="N", help="thin the scene to the N most opaque Gaussians (0: all)")]
        = 1_000_000,
    screenshots: Annotated[str | None, typer.Option(
        metavar="DIR", help="also keep the screenshot button's PNGs in this folder")] = None,
    screenshot: Annotated[str | None, typer.Option(
        metavar="PNG", help="no server left running: open the viewer in a headless Chromium, "
                            "write a screenshot to PNG and exit")] = None,
) -> int:
    from gush3r.viewer import ReconstructionViewer, ViewerSettings

    viewer = ReconstructionViewer(folder, ViewerSettings(
        host=host, port=port, max_scene_gaussians=max_gaussians, screenshots=screenshots))
    viewer.start()
    if screenshot is not None:
        from gush3r.viewer.browser import screenshot_page

        try:
            path = screenshot_page(viewer.url, screenshot)
        finally:
            viewer.stop()
        print(f"gush3r view: {folder} -> {path}")
        return 0
    print(f"gush3r view: {folder} ({viewer.num_frames} frames) at {viewer.url} "
          "(Ctrl-C to stop)")
    viewer.serve_forever()
    return 0

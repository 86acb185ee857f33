"""`gush3r view`: the 4D viewer in the browser (over `gush3r.viewer.ReconstructionViewer`)."""

from __future__ import annotations

import time
from typing import Annotated

import typer

from gush3r.cli._base import cli_command

# gush3r.viewer.server.SCREENSHOT_MAX_GAUSSIANS (not imported: it would load the viewer, and the
# stream below it, for every command; a test holds the two equal)
SCREENSHOT_MAX_GAUSSIANS = 250_000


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
    screenshot_max_gaussians: Annotated[int, typer.Option(
        min=0, metavar="N", help="with --screenshot: thin the scene to its N most opaque "
                                 "Gaussians too (headless Chromium draws them on the CPU: "
                                 "about 40 CPU-seconds per million; 0: no further limit)")]
        = SCREENSHOT_MAX_GAUSSIANS,
    timeout: Annotated[float, typer.Option(
        min=1.0, metavar="S", help="with --screenshot: give up after S seconds")] = 180.0,
) -> int:
    from gush3r.viewer import ReconstructionViewer, ViewerConfig

    viewer = ReconstructionViewer(folder, ViewerConfig(
        host=host, port=port, max_scene_gaussians=max_gaussians,
        screenshot_max_gaussians=screenshot_max_gaussians, screenshots=screenshots))
    if screenshot is None:
        viewer.start()
        print(f"gush3r view: {folder} ({viewer.num_frames} frames) at {viewer.url} "
              "(Ctrl-C to stop)")
        viewer.serve_forever()
        return 0

    total, shown = viewer.scene_total, viewer.scene_shown(screenshot=True)
    # the options whose limit the screenshot is at
    limits = {"--max-gaussians": max_gaussians,
              "--screenshot-max-gaussians": screenshot_max_gaussians}
    options = " and ".join(name for name, n in limits.items() if n and n == shown)
    if shown < total:
        print(f"gush3r view: the screenshot shows the {shown} most opaque of {total} scene "
              f"Gaussians (headless Chromium draws them on the CPU; {options} N changes it, "
              "0: no limit)")
    fewer = (f"fewer Gaussians ({options or '--screenshot-max-gaussians'} N; {shown} of "
             f"{total} now) or " if shown else "")
    hint = f"give it {fewer}more time (--timeout S)"
    t0 = time.monotonic()

    def step(name: str) -> None:
        if name == "waiting for the scene to be drawn":
            name += f" ({shown} Gaussians, on the CPU)"
        print(f"gush3r view: [{time.monotonic() - t0:5.1f} s] {name}", flush=True)

    viewer.start(screenshot=True)
    try:
        path = viewer.screenshot_in_browser(screenshot, timeout_s=timeout, progress=step,
                                            hint=hint)
    finally:
        viewer.stop()
    print(f"gush3r view: {folder} -> {path} ({time.monotonic() - t0:.0f} s)")
    return 0

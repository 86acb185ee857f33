"""`gush3r view`: the viewer's pieces, and the page in a real browser (headless Chromium loads
it, waits until the software GPU drew the scene, and the screenshot shows the scene, not a
blank canvas, without viser's software-WebGL notice); how many Gaussians a screenshot gets, and
what a screenshot that runs out of time says."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from gush3r.viewer import ReconstructionViewer, ViewerConfig, splat_arrays
from gush3r.viewer.browser import STEPS, find_chromium, screenshot_page
from gush3r.viewer.server import SCREENSHOT_MAX_GAUSSIANS, scene_limit

NO_CHROMIUM = ("no Chromium here (CI installs Debian's chromium package; set GUSH3R_CHROMIUM "
               "to use another)")
needs_chromium = pytest.mark.skipif(find_chromium() is None, reason=NO_CHROMIUM)


def test_splat_arrays_are_the_gaussians():
    from gush3r.procedural import torus_scene
    from gush3r.sh import SH_C0

    g = torus_scene(500, seed=3)
    a = splat_arrays(g)
    assert np.allclose(a["centers"], g.means.numpy())
    assert np.allclose(a["covariances"], g.covariances().numpy(), atol=1e-7)
    assert np.allclose(a["rgbs"], (SH_C0 * g.sh[:, 0] + 0.5).clamp(0, 1).numpy())
    assert a["opacities"].shape == (500, 1)
    top = splat_arrays(g, limit=50)
    assert len(top["centers"]) == 50
    assert top["opacities"].min() >= torch.topk(g.opacities, 50).values.min().item() - 1e-7


def test_the_viewer_poses_people_at_the_chosen_frame(demo_dir):
    viewer = ReconstructionViewer(demo_dir / "reconstruction", ViewerConfig(port=0))
    viewer.start()
    try:
        rec = viewer.rec
        for t in (0, 3, 5):
            viewer.set_time(t)
            seen = {h.track_id for h in rec.frame(t).humans}
            assert set(viewer._humans) == seen
            assert int(viewer.slider.value) == t
        assert len(viewer.frusta) == 6
        assert "refined: no" in viewer.status.content  # the demo's result is feed-forward
        assert viewer.url.startswith("http://127.0.0.1:")
        viewer.follow.value = True  # no browser connected: following is a no-op, no error
        viewer.set_time(2)
        viewer.play.value = True  # the player thread walks the frames ...
        import time

        end = time.monotonic() + 20
        while viewer.t == 2 and time.monotonic() < end:
            time.sleep(0.05)
        assert viewer.t != 2
    finally:
        viewer.stop()  # ... and stopping while it plays is clean
        viewer.stop()
    assert viewer.server is None and not viewer._player.is_alive()
    with pytest.raises(ValueError, match="--port"):
        ViewerConfig(port=70000)


def test_how_many_gaussians_the_browser_gets():
    # a live viewer: --max-gaussians only (0: all)
    assert scene_limit(1_600_000, 1_000_000) == 1_000_000
    assert scene_limit(1_600_000, 0) == 1_600_000
    assert scene_limit(50_000, 1_000_000) == 50_000
    # a headless screenshot: the screenshot's limit too, the lower one wins
    assert scene_limit(1_600_000, 1_000_000, 250_000) == 250_000
    assert scene_limit(1_600_000, 100_000, 250_000) == 100_000  # an explicit lower one kept
    assert scene_limit(1_600_000, 0, 250_000) == 250_000
    assert scene_limit(1_600_000, 1_000_000, 0) == 1_000_000  # 0: no further limit
    assert scene_limit(1_600_000, 0, 0) == 1_600_000
    assert scene_limit(40_000, 1_000_000, 250_000) == 40_000  # a small result: all of it
    assert scene_limit(0, 1_000_000, 250_000) == 0
    with pytest.raises(ValueError, match="--screenshot-max-gaussians"):
        scene_limit(10, 0, -1)
    with pytest.raises(ValueError, match="--screenshot-max-gaussians"):
        ViewerConfig(screenshot_max_gaussians=-1)
    # the command's default is the library's (written out there to keep the CLI light)
    import inspect

    from gush3r.cli import view as view_cli

    default = inspect.signature(view_cli.view).parameters["screenshot_max_gaussians"].default
    assert default == SCREENSHOT_MAX_GAUSSIANS == ViewerConfig().screenshot_max_gaussians


@needs_chromium
def test_a_screenshot_that_runs_out_of_time_names_its_step(tmp_path):
    page = "data:text/html,<title>never ready</title><p>nothing here</p>"
    seen = []
    with pytest.raises(TimeoutError) as err:
        screenshot_page(page, tmp_path / "a.png", ready="false", timeout_s=3.0, settle_s=0,
                        progress=seen.append, hint="allow more time (--timeout S)")
    msg = str(err.value)
    assert "timed out after 3 s while loading the page" in msg, msg
    assert msg.endswith("; allow more time (--timeout S)") and "\n" not in msg
    assert seen == ["starting Chromium", "opening DevTools", "loading the page"]
    assert not (tmp_path / "a.png").exists()
    # a page that loads but never draws its scene
    report: dict = {}
    with pytest.raises(TimeoutError, match="while waiting for the scene to be drawn"):
        screenshot_page(page, tmp_path / "b.png", ready="true", drawn="false", timeout_s=4.0,
                        report=report)
    assert list(report["steps"]) == [s for s in STEPS[:4]]
    # so little time that Chromium cannot even start
    with pytest.raises(TimeoutError, match=r"after 0.01 s while starting Chromium"):
        screenshot_page(page, tmp_path / "c.png", timeout_s=0.01)


@needs_chromium
def test_the_command_says_what_it_thinned_and_what_ran_out_of_time(demo_dir, tmp_path,
                                                                   capsys):
    from gush3r.cli import main

    rec = demo_dir / "reconstruction"
    total = ReconstructionViewer(rec).scene_total
    assert main(["view", str(rec), "--port", "0", "--screenshot", str(tmp_path / "v.png"),
                 "--screenshot-max-gaussians", "50000", "--timeout", "2"]) == 2
    out, err = capsys.readouterr()
    assert f"the screenshot shows the 50000 most opaque of {total} scene Gaussians" in out
    assert "--screenshot-max-gaussians N changes it" in out
    assert "] starting Chromium" in out  # each step as it begins
    (line,) = err.strip().splitlines()
    assert line.startswith("gush3r view: error: headless Chromium timed out after 2 s while ")
    assert f"(--screenshot-max-gaussians N; 50000 of {total} now)" in line
    assert "--timeout S" in line
    assert not (tmp_path / "v.png").exists()


@needs_chromium
def test_the_page_shows_the_scene_in_a_browser(demo_dir, tmp_path):
    viewer = ReconstructionViewer(demo_dir / "reconstruction",
                                  ViewerConfig(port=0, screenshot_max_gaussians=60_000))
    assert viewer.scene_total > 60_000
    viewer.start(screenshot=True)
    report: dict = {}
    try:
        assert viewer.scene_count == 60_000  # thinned for the software renderer
        shot = viewer.screenshot_in_browser(tmp_path / "page.png", width=1024, height=768,
                                            report=report)
    finally:
        viewer.stop()
    assert list(report["steps"]) == list(STEPS)
    # the software-WebGL notice: none left visible in the page ...
    assert report["before_capture"]["visible"] == 0, report
    from PIL import Image

    img = np.asarray(Image.open(shot).convert("RGB")).astype(np.int32)
    assert img.shape == (768, 1024, 3)  # the page's size, exactly
    # ... nor in the picture: its orange bar (Mantine's orange, #fd7e14) took 1.6 % of the top
    # left corner
    corner = img[10:160, 10:320]
    orange = (np.abs(corner - np.array([253, 126, 20])).max(-1) < 40).mean()
    assert orange < 0.002, f"{orange:.2%} of the top left corner is the notice's orange"
    # the canvas left of the control panel: the room seen from behind the first input camera
    # covers a good part of it (an empty canvas is white but for the grid lines and frusta:
    # 0.8 % measured with the scene hidden), in its colours
    canvas = img[60:-60, 40:600]
    drawn = (np.abs(canvas - 255).max(-1) > 40).mean()
    assert drawn > 0.05, f"only {drawn:.1%} of the canvas is drawn"
    assert canvas.reshape(-1, 3).std(0).mean() > 10  # not one flat colour

"""`gush3r view`: the viewer's pieces, and the page in a real browser (headless Chromium loads
it, waits for the canvas, and the screenshot shows the scene, not a blank canvas)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from gush3r.viewer import ReconstructionViewer, ViewerSettings, splat_arrays
from gush3r.viewer.browser import find_chromium, screenshot_page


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
    viewer = ReconstructionViewer(demo_dir / "reconstruction", ViewerSettings(port=0))
    viewer.start()
    try:
        rec = viewer.rec
        for t in (0, 3, 5):
            viewer.set_time(t)
            seen = {h.track_id for h in rec.frame(t).humans}
            assert set(viewer._humans) == seen
            assert int(viewer.slider.value) == t
        assert len(viewer.frusta) == 6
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
        ViewerSettings(port=70000)


def test_the_page_shows_the_scene_in_a_browser(demo_dir, tmp_path):
    if find_chromium() is None:
        pytest.skip("no Chromium here (CI installs Debian's chromium package; set "
                    "GUSH3R_CHROMIUM to use another)")
    viewer = ReconstructionViewer(demo_dir / "reconstruction",
                                  ViewerSettings(port=0, max_scene_gaussians=60_000))
    viewer.start()
    try:
        ready = ("document.querySelectorAll('canvas').length > 0 && "
                 "document.body.innerText.includes('follow the input camera')")
        shot = screenshot_page(viewer.url, tmp_path / "page.png", width=1024, height=768,
                               ready=ready, settle_s=8.0)
    finally:
        viewer.stop()
    from PIL import Image

    img = np.asarray(Image.open(shot).convert("RGB")).astype(np.int32)
    assert img.shape[1] == 1024
    # the canvas below the browser's notice and left of the control panel: the room seen from
    # behind the first input camera covers a good part of it (an empty canvas is white but
    # for the grid lines and frusta: 0.8 % measured with the scene hidden), in its colours
    canvas = img[160:-60, 40:600]
    drawn = (np.abs(canvas - 255).max(-1) > 40).mean()
    assert drawn > 0.05, f"only {drawn:.1%} of the canvas is drawn"
    assert canvas.reshape(-1, 3).std(0).mean() > 10  # not one flat colour

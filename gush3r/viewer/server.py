"""A 4D viewer of a reconstruction in the browser, with viser (its web client ships inside the
``viser`` package: no network access is needed).

What it shows: the scene and each tracked person as Gaussians (viser's splat renderer), the
input cameras as frusta; a time slider with a play button poses the people at the chosen
frame; check boxes show or hide the scene, the cameras and each person; "follow the input
camera" puts the browser's camera on the chosen frame's input camera; "screenshot" renders the
browser's view and downloads it as PNG (and keeps it under ``screenshots`` when given).
"""

from __future__ import annotations

import io
import math
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from gush3r.gaussians import Gaussians
from gush3r.sh import SH_C0
from gush3r.stream import Reconstruction

__all__ = ["SCREENSHOT_MAX_GAUSSIANS", "ReconstructionViewer", "ViewerConfig", "ViewerSettings",
           "scene_limit", "splat_arrays"]

#: scene Gaussians a headless screenshot (``gush3r view --screenshot``) gives the browser by
#: default. Headless Chromium draws WebGL on the CPU (SwiftShader): on 2 quiet AMD EPYC cores a
#: real result's screenshot took 14 s (17 Chromium CPU-seconds) at 250k Gaussians and 29 s (41)
#: at all 791k (benchmarks/viewer_screenshot.py); while another job held those cores, 40 s and
#: 112-160 s: the default keeps a busy machine within a quarter of the timeout (180 s).
SCREENSHOT_MAX_GAUSSIANS = 250_000

#: hides viser's "Software WebGL rendering detected" notice (a Mantine notification with that
#: id, shown whenever the browser renders in software, as headless Chromium does) for a
#: screenshot, now and if it comes later; evaluates to ``{hidden, visible}``: the notices it
#: hid, and those still visible (0)
HIDE_SOFTWARE_WEBGL_NOTICE = """(() => {
  const text = 'Software WebGL rendering detected';
  if (!document.getElementById('gush3r-hide-notices')) {
    const style = document.createElement('style');
    style.id = 'gush3r-hide-notices';
    style.textContent = '#webgl-software-rendering { display: none !important; }';
    document.head.appendChild(style);
  }
  let hidden = 0;
  for (const el of document.querySelectorAll('.mantine-Notification-root')) {
    if (el.id === 'webgl-software-rendering' || (el.textContent || '').includes(text)) {
      el.style.setProperty('display', 'none', 'important');
      hidden += 1;
    }
  }
  const visible = [...document.querySelectorAll('body *')].filter(
    (el) => el.children.length === 0 && (el.textContent || '').includes(text) &&
            el.getClientRects().length > 0).length;
  return {hidden, visible};
})()"""

#: true once the viewer's page is up: its canvas and its control panel
VIEWER_PAGE_READY = ("document.querySelectorAll('canvas').length > 0 && "
                     "document.body.innerText.includes('follow the input camera')")


@dataclass
class ViewerConfig:
    """Attributes:
        host, port: where the viewer listens (``127.0.0.1``: this machine only; ``0.0.0.0``
            to reach it from elsewhere).
        max_scene_gaussians: the scene is thinned to this many (the most opaque) for the
            browser; 0 keeps all.
        screenshot_max_gaussians: for a headless screenshot
            (:meth:`ReconstructionViewer.screenshot_in_browser`), the scene is thinned to this
            many too (0: no further limit); see :func:`scene_limit`.
        max_cameras: frusta drawn at most (evenly spaced over the frames).
        fps: the play button's frame rate.
        screenshots: a folder the screenshot button also writes into (None: download only).
    """

    host: str = "127.0.0.1"
    port: int = 8080
    max_scene_gaussians: int = 1_000_000
    screenshot_max_gaussians: int = SCREENSHOT_MAX_GAUSSIANS
    max_cameras: int = 100
    fps: float = 10.0
    screenshots: str | None = None

    def __post_init__(self) -> None:
        if not 0 <= self.port <= 65535:
            raise ValueError(f"--port must be in 0..65535, got {self.port}")
        if self.max_scene_gaussians < 0:
            raise ValueError(f"--max-gaussians must be >= 0, got {self.max_scene_gaussians}")
        if self.screenshot_max_gaussians < 0:
            raise ValueError("--screenshot-max-gaussians must be >= 0, got "
                             f"{self.screenshot_max_gaussians}")
        if not self.fps > 0:
            raise ValueError(f"--fps must be positive, got {self.fps}")


def splat_arrays(g: Gaussians, limit: int = 0) -> dict[str, np.ndarray]:
    """What viser's ``add_gaussian_splats`` takes: ``centers (N, 3)``, ``covariances
    (N, 3, 3)``, ``rgbs (N, 3)`` (the view-independent colour, SH degree 0) and ``opacities
    (N, 1)``; with ``limit`` the ``limit`` most opaque Gaussians only."""
    g = g.detach().to("cpu", torch.float32)
    if limit and g.num > limit:
        g = g.select(torch.topk(g.opacities, limit).indices)
    rgb = (SH_C0 * g.sh[:, 0] + 0.5).clamp(0.0, 1.0)
    return {"centers": g.means.numpy(), "covariances": g.covariances().numpy(),
            "rgbs": rgb.numpy(), "opacities": g.opacities[:, None].numpy()}


def scene_limit(total: int, max_gaussians: int, screenshot_max_gaussians: int | None = None
                ) -> int:
    """How many of ``total`` scene Gaussians the browser is given: at most ``max_gaussians``
    (0: no limit) and, for a headless screenshot (``screenshot_max_gaussians`` not None), at
    most ``screenshot_max_gaussians`` too (0: no limit). The lower limit wins, so an explicit
    ``--max-gaussians`` below the screenshot's limit is kept."""
    for name, value in (("the number of Gaussians", total), ("--max-gaussians", max_gaussians),
                        ("--screenshot-max-gaussians", screenshot_max_gaussians or 0)):
        if value < 0:
            raise ValueError(f"{name} must be >= 0, got {value}")
    n = total
    for cap in (max_gaussians, screenshot_max_gaussians):
        if cap:
            n = min(n, cap)
    return n


def _wxyz(R: np.ndarray) -> np.ndarray:
    """A rotation matrix -> its unit quaternion (w, x, y, z)."""
    from gush3r.rotation import rotmat_to_quat

    return rotmat_to_quat(torch.from_numpy(np.asarray(R, dtype=np.float64))).numpy()


class ReconstructionViewer:
    """Serve a reconstruction folder (``gush3r reconstruct``'s, or any saved
    :class:`~gush3r.stream.Reconstruction`) to browsers; see the module docstring.

    ``start()`` returns once the server listens (``url`` says where); ``set_time(t)`` is what
    the slider calls; ``stop()`` ends it.
    """

    def __init__(self, folder: str | Path, settings: ViewerConfig | None = None) -> None:
        self.settings = settings or ViewerConfig()
        self.folder = Path(folder)
        self.rec = Reconstruction.load(self.folder)
        if len(self.rec) == 0:
            raise ValueError(f"{self.folder}: the reconstruction has no frames")
        self.num_frames = len(self.rec)
        self.server = None
        self.t = 0
        self._lock = threading.RLock()
        self._humans: dict[int, object] = {}
        self._track_boxes: dict[int, object] = {}
        self._playing = False
        self._stop = threading.Event()
        self._player: threading.Thread | None = None
        self._scene_all: Gaussians | None = None  # the whole scene, until start() thins it
        self._scene_total: int | None = None
        self.screenshot_mode = False

    # -- set-up -----------------------------------------------------------------------------------
    @property
    def scene_total(self) -> int:
        """The number of scene Gaussians in the reconstruction (before any thinning)."""
        if self._scene_total is None:
            self._scene_all = self.rec.scene_gaussians()
            self._scene_total = self._scene_all.num
        return self._scene_total

    def scene_shown(self, screenshot: bool = False) -> int:
        """How many scene Gaussians the browser is given (:func:`scene_limit` of the settings;
        ``screenshot``: for a headless screenshot)."""
        s = self.settings
        return scene_limit(self.scene_total, s.max_scene_gaussians,
                           s.screenshot_max_gaussians if screenshot else None)

    def start(self, screenshot: bool = False):
        """Start serving (returns at once); returns the viser server. ``screenshot``: for a
        headless screenshot (:meth:`screenshot_in_browser`), the scene thinned to
        ``settings.screenshot_max_gaussians`` too."""
        import viser

        self.screenshot_mode = bool(screenshot)
        s = self.settings
        self.server = viser.ViserServer(host=s.host, port=s.port, verbose=False)
        self.server.gui.configure_theme(dark_mode=False, control_width="medium")
        self.server.scene.set_up_direction("-y")  # the world is the first camera's (OpenCV)
        self._add_scene()
        self._add_cameras()
        self._add_gui()
        cam0 = self.rec.camera(0)
        c2w = cam0.c2w.double().numpy()
        # behind and above the first input camera, looking where it looks: its frustum and the
        # scene in front of it are in view
        from gush3r.app.videos import scene_depth

        d = scene_depth(self.rec)
        eye = c2w[:3, 3] - c2w[:3, 2] * 0.2 * d - c2w[:3, 1] * 0.05 * d
        self.server.initial_camera.position = tuple(eye)
        self.server.initial_camera.look_at = tuple(c2w[:3, 3] + c2w[:3, 2] * d)
        self.server.initial_camera.up = tuple(-c2w[:3, 1])
        self.server.initial_camera.fov = self._fov(cam0)
        self.set_time(0)
        self._player = threading.Thread(target=self._play_loop, daemon=True)
        self._player.start()
        return self.server

    @property
    def url(self) -> str:
        if self.server is None:
            raise RuntimeError("the viewer is not started")
        return f"http://{self.server.get_host()}:{self.server.get_port()}"

    def _fov(self, cam) -> float:
        return float(2 * math.atan(cam.height / (2 * float(cam.K[1, 1]))))

    def _add_scene(self) -> None:
        self.scene_count = self.scene_shown(self.screenshot_mode)
        g = self._scene_all if self._scene_all is not None else self.rec.scene_gaussians()
        self._scene_all, self._scene_total = None, g.num  # the whole scene: held until now
        self.scene_handle = self.server.scene.add_gaussian_splats(
            "/scene", **splat_arrays(g, self.scene_count))

    def _add_cameras(self) -> None:
        T = self.num_frames
        step = max(1, math.ceil(T / max(self.settings.max_cameras, 1)))
        self.frusta = []
        for t in range(0, T, step):
            cam = self.rec.camera(t)
            c2w = cam.c2w.double().numpy()
            h = self.server.scene.add_camera_frustum(
                f"/cameras/frame_{t:06d}", fov=self._fov(cam), aspect=cam.width / cam.height,
                scale=0.1, thickness=1.5, thickness_units="screen", color=(40, 90, 220),
                wxyz=_wxyz(c2w[:3, :3]),
                position=tuple(c2w[:3, 3]))
            self.frusta.append(h)

    def _add_gui(self) -> None:
        gui = self.server.gui
        T = self.num_frames
        with gui.add_folder("time"):
            self.slider = gui.add_slider("frame", min=0, max=max(T - 1, 1), step=1,
                                         initial_value=0, disabled=T == 1)
            self.play = gui.add_checkbox("play", initial_value=False, disabled=T == 1)
            self.fps = gui.add_slider("frames/s", min=1, max=30, step=1,
                                      initial_value=int(round(self.settings.fps)))
        with gui.add_folder("show"):
            self.show_scene = gui.add_checkbox(f"scene ({self.scene_count} Gaussians)",
                                               initial_value=True)
            self.show_cameras = gui.add_checkbox("input cameras", initial_value=True)
            for tid in self.rec.tracks:
                self._track_boxes[tid] = gui.add_checkbox(f"person {tid}", initial_value=True)
        with gui.add_folder("camera"):
            self.follow = gui.add_checkbox("follow the input camera", initial_value=False)
            self.shot = gui.add_button("screenshot")
        self.status = gui.add_markdown(self._status_text())

        @self.slider.on_update
        def _(_event) -> None:
            if int(self.slider.value) != self.t:  # not the echo of set_time's own update
                self.set_time(int(self.slider.value))

        @self.play.on_update
        def _(_event) -> None:
            self._playing = bool(self.play.value)

        @self.show_scene.on_update
        def _(_event) -> None:
            self.scene_handle.visible = bool(self.show_scene.value)

        @self.show_cameras.on_update
        def _(_event) -> None:
            for h in self.frusta:
                h.visible = bool(self.show_cameras.value)

        for tid, box in self._track_boxes.items():
            box.on_update(lambda _event, tid=tid: self._refresh_track(tid))

        @self.follow.on_update
        def _(_event) -> None:
            if self.follow.value:
                self._follow_all()

        @self.shot.on_click
        def _(event) -> None:
            if event.client is not None:
                self.screenshot(event.client)

    def _status_text(self) -> str:
        n = len(self.rec.frame(self.t).humans)
        tracked = len(self.rec.tracks)
        return (f"**{self.folder.name}**: frame {self.t} of {self.num_frames}, "
                f"{n} {'person' if n == 1 else 'people'} in view, {tracked} tracked; "
                f"{self.refined_text()}")

    def refined_text(self) -> str:
        """Whether the result was refined (``gush3r refine``), and how."""
        from gush3r.stream.refine import refined_label

        return f"refined: {refined_label(self.rec.refined)}"

    # -- time -------------------------------------------------------------------------------------
    def set_time(self, t: int) -> None:
        """Show frame ``t``: its people posed, and (when following) its input camera."""
        t = int(min(max(t, 0), self.num_frames - 1))
        # one lock for every reader of the reconstruction (the player thread, GUI callbacks):
        # re-entrant, since setting the slider calls its callback in this thread
        with self._lock:
            if self.server is None or self._stop.is_set():
                return
            self.t = t
            posed = self.rec.humans_at(t)
            for tid in self.rec.tracks:
                handle = self._humans.pop(tid, None)
                if tid in posed:
                    self._humans[tid] = self.server.scene.add_gaussian_splats(
                        f"/people/person_{tid}", **splat_arrays(posed[tid]),
                        visible=bool(self._track_boxes[tid].value)
                        if tid in self._track_boxes else True)
                elif handle is not None:
                    handle.remove()
            self.status.content = self._status_text()
            if int(self.slider.value) != t:
                self.slider.value = t
            if self.follow.value:
                self._follow_all()

    def _refresh_track(self, tid: int) -> None:
        h = self._humans.get(tid)
        if h is not None:
            h.visible = bool(self._track_boxes[tid].value)

    def _follow_all(self) -> None:
        with self._lock:
            if self.server is None:
                return
            cam = self.rec.camera(self.t)
            c2w = cam.c2w.double().numpy()
            for client in self.server.get_clients().values():
                with client.atomic():
                    client.camera.wxyz = _wxyz(c2w[:3, :3])
                    client.camera.position = tuple(c2w[:3, 3])
                    client.camera.fov = self._fov(cam)

    def _play_loop(self) -> None:
        while not self._stop.is_set():
            if self._playing and self.num_frames > 1:
                self.set_time((self.t + 1) % self.num_frames)
                time.sleep(1.0 / max(float(self.fps.value), 1.0))
            else:
                time.sleep(0.05)

    # -- screenshots ------------------------------------------------------------------------------
    def screenshot(self, client, height: int = 720, width: int = 1280) -> bytes:
        """Render the client's view and send it to the browser as a PNG download (and into
        ``settings.screenshots``); returns the PNG bytes."""
        from PIL import Image

        image = client.get_render(height=height, width=width, timeout=30.0)
        buf = io.BytesIO()
        Image.fromarray(np.asarray(image)).save(buf, format="PNG")
        data = buf.getvalue()
        name = f"{self.folder.name}_frame_{self.t:06d}.png"
        client.send_file_download(name, data)
        if self.settings.screenshots:
            from gush3r.io.atomic import atomic_write_bytes

            folder = Path(self.settings.screenshots)
            folder.mkdir(parents=True, exist_ok=True)
            atomic_write_bytes(folder / name, [data])
        return data

    def screenshot_in_browser(self, path: str | Path, *, width: int = 1024, height: int = 768,
                              timeout_s: float = 180.0, settle_s: float = 0.5,
                              chromium: str | None = None, progress=None, hint: str = "",
                              report: dict | None = None) -> Path:
        """Open the viewer's page in a headless Chromium, wait until it drew the scene, hide
        viser's software-WebGL notice and write a ``width`` x ``height`` PNG of the page to
        ``path``; returns the path.

        "Drawn" means the software GPU drew a frame with the page's Gaussians, sorted and
        faded in; the page then draws no more, so the capture waits on no new frame (see
        :func:`~gush3r.viewer.browser.webgl_probe`). See
        :func:`gush3r.viewer.browser.screenshot_page` for ``timeout_s``, ``progress``,
        ``hint`` and ``report`` (its ``"before_capture"``: what
        :data:`HIDE_SOFTWARE_WEBGL_NOTICE` found).
        Start the viewer with ``start(screenshot=True)`` to thin the scene for the software
        renderer first.
        """
        from gush3r.viewer.browser import WEBGL_DRAWN, screenshot_page, webgl_probe

        url = self.url  # (the viewer is started)
        # the people's Gaussians are drawn with the scene's, in one draw of them all
        splats = self.scene_count > 0
        return screenshot_page(url, path, width=width, height=height,
                               ready=VIEWER_PAGE_READY, drawn=WEBGL_DRAWN if splats else None,
                               settle_s=settle_s, timeout_s=timeout_s,
                               init_script=webgl_probe(self.scene_count) if splats else None,
                               before_capture=HIDE_SOFTWARE_WEBGL_NOTICE, chromium=chromium,
                               progress=progress, hint=hint, report=report)

    # -- the end ----------------------------------------------------------------------------------
    def serve_forever(self) -> None:
        """Block until interrupted (Ctrl-C), then stop."""
        try:
            while not self._stop.is_set():
                time.sleep(0.2)
        finally:
            self.stop()

    def stop(self) -> None:
        """Stop the player, then the server (safe to call twice)."""
        self._stop.set()
        if self._player is not None and self._player is not threading.current_thread():
            self._player.join(timeout=10)
        with self._lock:
            if self.server is not None:
                self.server.stop()
                self.server = None


#: the old name of :class:`ViewerConfig` (deprecated; kept for one release)
ViewerSettings = ViewerConfig

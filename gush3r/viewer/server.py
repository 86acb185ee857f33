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

__all__ = ["ReconstructionViewer", "ViewerSettings", "splat_arrays"]


@dataclass
class ViewerSettings:
    """Attributes:
        host, port: where the viewer listens (``127.0.0.1``: this machine only; ``0.0.0.0``
            to reach it from elsewhere).
        max_scene_gaussians: the scene is thinned to this many (the most opaque) for the
            browser; 0 keeps all.
        max_cameras: frusta drawn at most (evenly spaced over the frames).
        fps: the play button's frame rate.
        screenshots: a folder the screenshot button also writes into (None: download only).
    """

    host: str = "127.0.0.1"
    port: int = 8080
    max_scene_gaussians: int = 1_000_000
    max_cameras: int = 100
    fps: float = 10.0
    screenshots: str | None = None

    def __post_init__(self) -> None:
        if not 0 <= self.port <= 65535:
            raise ValueError(f"--port must be in 0..65535, got {self.port}")
        if self.max_scene_gaussians < 0:
            raise ValueError(f"--max-gaussians must be >= 0, got {self.max_scene_gaussians}")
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

    def __init__(self, folder: str | Path, settings: ViewerSettings | None = None) -> None:
        self.settings = settings or ViewerSettings()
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

    # -- set-up -----------------------------------------------------------------------------------
    def start(self):
        """Start serving (returns at once); returns the viser server."""
        import viser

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
        g = self.rec.scene_gaussians()
        self.scene_handle = self.server.scene.add_gaussian_splats(
            "/scene", **splat_arrays(g, self.settings.max_scene_gaussians))
        self.scene_count = min(g.num, self.settings.max_scene_gaussians or g.num)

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
                f"{n} {'person' if n == 1 else 'people'} in view, {tracked} tracked")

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

"""Pictures of a reconstruction: renders from the input cameras beside the input, a novel
camera orbit through the sequence (people moving), and labelled side-by-side panels.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from gush3r.camera import Camera
from gush3r.io.image import depth_to_image
from gush3r.io.video import VideoWriter
from gush3r.stream import Reconstruction

__all__ = ["label_panels", "orbit_camera_at", "orbit_cameras", "render_frame", "scene_depth",
           "write_orbit_video", "write_render_input_video"]


def render_frame(rec: Reconstruction, camera: Camera, t: int,
                 background: tuple[float, float, float] = (0.0, 0.0, 0.0)
                 ) -> tuple[Tensor, Tensor]:
    """The reconstruction at frame ``t`` (scene and the people seen then) seen by ``camera``:
    ``(rgb (H, W, 3), depth image (H, W, 3))`` in [0, 1], on the CPU."""
    with torch.no_grad():
        out = rec.render(camera, t, background=torch.tensor(background))
    rgb, depth, alpha = out.rgb.cpu(), out.depth.cpu(), out.alpha.cpu()
    return rgb.clamp(0, 1), depth_to_image(depth, alpha)


def label_panels(images: list[Tensor], labels: list[str]) -> np.ndarray:
    """``(H, W, 3)`` images in [0, 1] side by side, each with its label in the top left:
    ``(H, sum W, 3)`` uint8."""
    from PIL import Image, ImageDraw

    from gush3r.io.image import to_uint8

    if len(images) != len(labels):
        raise ValueError(f"label_panels: {len(images)} images, {len(labels)} labels")
    row = np.concatenate([to_uint8(im) for im in images], axis=1)
    pil = Image.fromarray(row)
    draw = ImageDraw.Draw(pil)
    x = 0
    for im, text in zip(images, labels, strict=True):
        draw.rectangle([x + 2, 2, x + 8 + 6 * len(text), 14], fill=(0, 0, 0))
        draw.text((x + 5, 3), text, fill=(255, 255, 255))
        x += int(im.shape[1])
    return np.asarray(pil)


def scene_depth(rec: Reconstruction) -> float:
    """The median depth of the scene in the first camera (metres): what the orbit turns
    around."""
    g = rec.scene_gaussians()
    if len(rec) == 0 or g.num == 0:
        return 2.0
    cam = rec.camera(0)
    w2c = torch.linalg.inv(cam.c2w.double())
    means = g.means.detach().double().cpu()[:200_000]
    z = (means @ w2c[:3, :3].T + w2c[:3, 3])[:, 2]
    z = z[z > 0.05]
    return float(z.median()) if z.numel() else 2.0


def orbit_camera_at(camera: Camera, angle_deg: float, pivot_depth: float,
                    pull_back: float = 0.25) -> Camera:
    """``camera`` turned by ``angle_deg`` about the vertical axis through the point
    ``pivot_depth`` metres in front of it, and moved back by ``pull_back * pivot_depth``; it
    keeps looking at that point."""
    a = math.radians(angle_deg)
    d = float(pivot_depth)
    rot = torch.eye(4, dtype=torch.float64)
    rot[0, 0], rot[0, 2], rot[2, 0], rot[2, 2] = math.cos(a), math.sin(a), -math.sin(a), \
        math.cos(a)
    to_pivot = torch.eye(4, dtype=torch.float64)
    to_pivot[2, 3] = d
    back = torch.eye(4, dtype=torch.float64)
    back[2, 3] = -pull_back * d
    M = to_pivot @ rot @ torch.linalg.inv(to_pivot) @ back
    return Camera(camera.K.double(), camera.c2w.double() @ M, camera.width, camera.height)


def orbit_cameras(rec: Reconstruction, num: int, amplitude_deg: float = 25.0
                  ) -> list[tuple[int, Camera]]:
    """``num`` novel views walking through the sequence: view ``i`` shows frame
    ``t = i (T - 1) / (num - 1)`` from its input camera swung by
    ``amplitude_deg sin(2 pi i / num)`` about the scene's median depth. ``(t, camera)``."""
    T = len(rec)
    if T == 0:
        raise ValueError("orbit_cameras: the reconstruction has no frames")
    d = scene_depth(rec)
    out = []
    for i in range(num):
        t = round(i * (T - 1) / max(num - 1, 1))
        angle = amplitude_deg * math.sin(2 * math.pi * i / max(num, 1))
        out.append((t, orbit_camera_at(rec.camera(t), angle, d)))
    return out


def write_render_input_video(rec: Reconstruction, inputs: Iterable[Tensor], path: Path,
                             fps: float, progress: Callable[[int], None] | None = None) -> int:
    """``path``: per frame the input (``(H, W, 3)`` in [0, 1], the network's crop) beside the
    reconstruction rendered from that frame's camera. Returns the number of frames."""
    with VideoWriter(path, fps) as video:
        for t, image in enumerate(inputs):
            if t >= len(rec):
                break
            rgb, _ = render_frame(rec, rec.camera(t), t)
            video.write(label_panels([image, rgb], ["input", "reconstruction"]))
            if progress is not None:
                progress(t)
        n = video.frames
    return n


def write_orbit_video(rec: Reconstruction, path: Path, fps: float, num: int,
                      progress: Callable[[int], None] | None = None) -> int:
    """``path``: the orbit of :func:`orbit_cameras` (colour beside depth). Returns the number
    of frames."""
    with VideoWriter(path, fps) as video:
        for i, (t, cam) in enumerate(orbit_cameras(rec, num)):
            rgb, depth = render_frame(rec, cam, t)
            video.write(label_panels([rgb, depth], [f"novel view, frame {t}", "depth"]))
            if progress is not None:
                progress(i)
        n = video.frames
    return n

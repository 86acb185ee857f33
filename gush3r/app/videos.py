"""Pictures of a reconstruction: renders from the input cameras beside the input, a novel
camera orbit through the sequence (people moving), and labelled side-by-side panels.

The videos are written either at the network image's size (the input panel is then the
network's crop) or, given how the network image was cut from a source frame (``crop``) and a
video size (:func:`video_size`), at that size over the whole source frame: the Gaussians are
rendered at that size with the network camera re-expressed for the source frame
(:func:`source_camera`), never upscaled from a small render.
"""

from __future__ import annotations

import math
import operator
from collections.abc import Callable, Iterable
from pathlib import Path

import torch
from torch import Tensor

from gush3r.camera import Camera, world_to_camera
from gush3r.data.transforms import resize_image
from gush3r.io.image import depth_to_image
from gush3r.io.panels import label_panels
from gush3r.io.video import VideoWriter
from gush3r.stream import Reconstruction

__all__ = ["DEFAULT_VIDEO_SIZE", "MAX_VIDEO_SIZE", "MIN_VIDEO_SIZE", "check_video_size",
           "label_panels", "orbit_camera_at", "orbit_cameras", "render_frame", "scene_depth",
           "source_camera", "video_seconds", "video_size", "write_orbit_video",
           "write_render_input_video"]

#: the default ``--video-size``: 1080p (a 1920x1080 box for a landscape source)
DEFAULT_VIDEO_SIZE = 1080
#: the largest ``--video-size`` accepted (8K)
MAX_VIDEO_SIZE = 4320
#: the smallest ``--video-size`` accepted
MIN_VIDEO_SIZE = 16
#: the box's long side over its short side (16:9, so that 1080 means 1920x1080)
_BOX_ASPECT = 16 / 9


def video_size(width: int, height: int, limit: int = DEFAULT_VIDEO_SIZE) -> tuple[int, int]:
    """The size ``(W, H)`` of the videos of a ``width x height`` source at ``--video-size
    limit``: the source's aspect ratio, scaled down (never up) to fit a ``16/9 limit x limit``
    box (landscape and square sources: 1080 gives at most 1920x1080) or ``limit x 16/9 limit``
    (portrait: at most 1080x1920), each side then rounded down to an even number (H.264 in
    4:2:0 needs even sizes), at least 2.

    So the short side is at most ``limit`` and the long side at most ``16/9 limit`` (a
    2.39:1 film at 1080 becomes 1920x802, not 2580x1080). A 3840x2160 source gives
    1920x1080, 2160x3840 gives 1080x1920, 640x480 stays 640x480 and 641x481 becomes 640x480.

    Raises:
        ValueError: ``limit`` is not an integer from 16 to 4320 (named ``--video-size``), or
            the source size is not positive.
    """
    limit = check_video_size(limit)
    w, h = (_positive(v, name) for v, name in ((width, "width"), (height, "height")))
    short, long = min(w, h), max(w, h)
    s = min(1.0, limit / short, limit * _BOX_ASPECT / long)
    return _even(w * s), _even(h * s)


def check_video_size(limit: int) -> int:
    """``limit`` as an int if it is a valid ``--video-size`` (an integer from 16 to 4320);
    otherwise a ValueError that names the option."""
    try:
        if isinstance(limit, bool):
            raise TypeError
        limit = operator.index(limit)
    except TypeError:
        raise ValueError(f"--video-size must be an integer (the short side of the videos, "
                         f"e.g. 1080), got {limit!r}") from None
    if not MIN_VIDEO_SIZE <= limit <= MAX_VIDEO_SIZE:
        raise ValueError(f"--video-size must be from {MIN_VIDEO_SIZE} to {MAX_VIDEO_SIZE} (the "
                         f"short side of the videos, e.g. 1080), got {limit}")
    return limit


def _positive(value: int, name: str) -> int:
    try:
        v = operator.index(value)
    except TypeError:
        raise ValueError(f"video_size: the source {name} must be an integer, got "
                         f"{value!r}") from None
    if v < 1:
        raise ValueError(f"video_size: the source {name} must be positive, got {v}")
    return v


def _even(x: float) -> int:
    """``x`` rounded down to an even integer (a hair of float error forgiven), at least 2."""
    return max(2, 2 * math.floor(x / 2 + 1e-9))


def _crop_fields(crop: dict) -> tuple[tuple[int, int], tuple[int, int], tuple[float, float]]:
    try:
        (W0, H0), (Wr, Hr), (x0, y0) = (crop[k] for k in ("source_size", "resized_size",
                                                           "crop_box"))
    except (KeyError, TypeError, ValueError):
        raise ValueError("crop must be {'source_size': [W, H], 'resized_size': [W, H], "
                         f"'crop_box': [left, top]}}, got {crop!r}") from None
    if min(W0, H0, Wr, Hr) <= 0:
        raise ValueError(f"crop: sizes must be positive, got {crop!r}")
    return (int(W0), int(H0)), (int(Wr), int(Hr)), (float(x0), float(y0))


def source_camera(camera: Camera, crop: dict, size: tuple[int, int]) -> Camera:
    """The network image's ``camera`` re-expressed for the whole source frame resized to
    ``size = (W, H)``: same ``c2w``, ``K`` mapped through the crop and the resize.

    Args:
        camera: the network image's camera, ``K (3, 3)`` or ``(C, 3, 3)``, ``c2w (4, 4)`` or
            ``(C, 4, 4)`` (what ``Reconstruction.camera(t)`` gives).
        crop: how the network image was made from a source frame: ``source_size [W0, H0]``
            resized to ``resized_size [Wr, Hr]``, then cropped with its top-left corner at
            ``crop_box [left, top]`` (as in ``cameras.json``'s ``network_crop``).
        size: ``(W, H)`` of the output image (the whole source frame, resized;
            :func:`video_size`).

    Returns:
        A :class:`Camera` of ``size`` with the dtype and device of ``camera``. With pixel
        centres at +0.5 a network pixel coordinate ``u`` (continuous) is ``u + left`` in the
        resized frame, ``(u + left) W0 / Wr`` in the source (``K_source`` of
        :func:`gush3r.app.exports.source_intrinsics`) and ``(u + left) W / Wr`` in the
        output; likewise ``v`` with ``top`` and the heights.
    """
    (W0, H0), (Wr, Hr), (x0, y0) = _crop_fields(crop)
    W, H = (int(v) for v in size)
    if W < 1 or H < 1:
        raise ValueError(f"source_camera: size must be positive, got {size!r}")
    f64 = torch.float64
    uncrop = torch.tensor([[1.0, 0.0, x0], [0.0, 1.0, y0], [0.0, 0.0, 1.0]], dtype=f64)
    to_source = torch.diag(torch.tensor([W0 / Wr, H0 / Hr, 1.0], dtype=f64))
    to_size = torch.diag(torch.tensor([W / W0, H / H0, 1.0], dtype=f64))
    A = (to_size @ to_source @ uncrop).to(camera.K.device)
    K = (A @ camera.K.to(f64)).to(camera.K.dtype)
    return Camera(K, camera.c2w, W, H)


def render_frame(rec: Reconstruction, camera: Camera, t: int,
                 background: tuple[float, float, float] = (0.0, 0.0, 0.0)
                 ) -> tuple[Tensor, Tensor]:
    """The reconstruction at frame ``t`` (scene and the people seen then) seen by ``camera``:
    ``(rgb (H, W, 3), depth image (H, W, 3))`` in [0, 1], on the CPU."""
    with torch.no_grad():
        out = rec.render(camera, t, background=torch.tensor(background))
    rgb, depth, alpha = out.rgb.cpu(), out.depth.cpu(), out.alpha.cpu()
    return rgb.clamp(0, 1), depth_to_image(depth, alpha)


def scene_depth(rec: Reconstruction) -> float:
    """The median depth of the scene in the first camera (metres): what the orbit turns
    around."""
    g = rec.scene_gaussians()
    if len(rec) == 0 or g.num == 0:
        return 2.0
    cam = rec.camera(0)
    w2c = world_to_camera(cam.c2w.double())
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


def _check_video_args(crop: dict | None, size: tuple[int, int] | None, who: str) -> None:
    if (crop is None) != (size is None):
        raise ValueError(f"{who}: give both crop and size (source-size video) or neither "
                         "(network-size video)")
    if crop is not None:
        _crop_fields(crop)


def _source_image(image, t: int, crop: dict, size: tuple[int, int]) -> Tensor:
    """Source frame ``t`` (``(H0, W0, 3)`` float in [0, 1] or uint8, or a ``VideoFrame``)
    resized (bilinear, antialiased) to ``size``: ``(H, W, 3)`` float32."""
    rgb = getattr(image, "rgb", image)
    rgb = torch.as_tensor(rgb).detach().cpu()
    if rgb.dtype == torch.uint8:
        rgb = rgb.float().div_(255.0)
    (W0, H0), _, _ = _crop_fields(crop)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or (rgb.shape[1], rgb.shape[0]) != (W0, H0):
        raise ValueError(f"render_input video: source frame {t} has shape {tuple(rgb.shape)}, "
                         f"the crop says the source is {W0}x{H0}: expected ({H0}, {W0}, 3)")
    W, H = size
    out = resize_image(rgb.float().permute(2, 0, 1), int(W), int(H))
    return out.clamp_(0.0, 1.0).permute(1, 2, 0)


def video_seconds(rec: Reconstruction, frames: int, orbit_frames: int,
                  crop: dict | None = None, size: tuple[int, int] | None = None,
                  clock: Callable[[], float] | None = None) -> float:
    """What :func:`write_render_input_video` (``frames``) and :func:`write_orbit_video`
    (``orbit_frames``) will cost, in seconds, predicted from renders of the middle frame at
    their size (the network image's without ``crop``; ``size`` with it; the faster of two,
    the first paying for warm-up): each video frame is one render of about that cost (the
    source frame's decoding and the encoding come on top, a few per cent at 1080p). 0 for a
    reconstruction without frames."""
    import time

    _check_video_args(crop, size, "video_seconds")
    if len(rec) == 0 or frames + orbit_frames <= 0:
        return 0.0
    clock = clock or time.perf_counter
    t = len(rec) // 2
    cam = rec.camera(t)
    if crop is not None:
        cam = source_camera(cam, crop, size)
    best = math.inf
    for _ in range(2):
        t0 = clock()
        render_frame(rec, cam, t)
        best = min(best, clock() - t0)
    return best * (frames + orbit_frames)


def write_render_input_video(rec: Reconstruction, inputs: Iterable, path: Path,
                             fps: float, progress: Callable[[int], None] | None = None, *,
                             crop: dict | None = None, size: tuple[int, int] | None = None
                             ) -> int:
    """``path``: per frame the input beside the reconstruction rendered from that frame's
    camera; ``(H, 2 W, 3)`` frames. Returns the number of frames (at most ``len(rec)``).

    Args:
        inputs: per frame ``t`` an image ``(h, w, 3)`` float in [0, 1]: without ``crop``
            the network's crop (``h, w`` the network image's size, which the video has);
            with ``crop`` and ``size`` the source frame ``(H0, W0, 3)`` (float in [0, 1],
            uint8, or a ``gush3r.data.video.VideoFrame``), resized to ``size``.
        progress: called with ``t`` after each frame.
        crop: how the network image was cut from a source frame (see
            :func:`source_camera`); give it with ``size``.
        size: ``(W, H)`` of each panel (:func:`video_size`); the render is made at that
            size with :func:`source_camera`, so the video is ``2 W x H`` (3840x1080 at
            1080p landscape, 2160x1920 portrait).
    """
    _check_video_args(crop, size, "write_render_input_video")
    with VideoWriter(path, fps) as video:
        for t, image in enumerate(inputs):
            if t >= len(rec):
                break
            cam = rec.camera(t)
            if crop is not None:
                image = _source_image(image, t, crop, size)
                cam = source_camera(cam, crop, size)
            rgb, _ = render_frame(rec, cam, t)
            video.write(label_panels([image, rgb], ["input", "reconstruction"]))
            if progress is not None:
                progress(t)
        n = video.frames
    return n


def write_orbit_video(rec: Reconstruction, path: Path, fps: float, num: int,
                      progress: Callable[[int], None] | None = None, *,
                      crop: dict | None = None, size: tuple[int, int] | None = None) -> int:
    """``path``: the orbit of :func:`orbit_cameras`, colour beside depth: ``(H, 2 W, 3)``
    frames at the network image's size, or with ``crop`` and ``size`` rendered at ``size =
    (W, H)`` with the source frame's camera model (:func:`source_camera`; the whole source
    field of view). Calls ``progress(i)`` after view ``i``; returns the number of frames."""
    _check_video_args(crop, size, "write_orbit_video")
    with VideoWriter(path, fps) as video:
        for i, (t, cam) in enumerate(orbit_cameras(rec, num)):
            if crop is not None:
                cam = source_camera(cam, crop, size)
            rgb, depth = render_frame(rec, cam, t)
            video.write(label_panels([rgb, depth], [f"novel view, frame {t}", "depth"]))
            if progress is not None:
                progress(i)
        n = video.frames
    return n

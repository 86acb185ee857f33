"""How ``gush3r reconstruct`` runs: its settings, its input, the model it loads and the disk
space its result needs (:mod:`gush3r.app.reconstruct` runs it)."""

from __future__ import annotations

import glob
import warnings
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import torch

from gush3r.configs import config_from_dict
from gush3r.data.video import FrameSource, open_frames
from gush3r.precision import PRECISIONS

if TYPE_CHECKING:
    from gush3r.stream.model import Gush3rModel

__all__ = ["RESUME_OVERRIDES", "ReconstructConfig", "ReconstructSettings", "absolute_settings",
           "estimate_bytes", "input_notes", "input_paths", "open_source"]


def parse_confirm(text: str) -> tuple[int, int]:
    """``"2/4"`` -> ``(2, 4)``: matched in N of the first M frames (``1 <= N <= M``)."""
    parts = str(text).replace(" ", "").split("/")
    try:
        n, m = (int(parts[0]), int(parts[1])) if len(parts) == 2 else (0, 0)
    except ValueError:
        n = m = 0
    if not 1 <= n <= m:
        raise ValueError(f"--confirm must be N/M with 1 <= N <= M (a person is a track once "
                         f"seen in N of their first M frames; 1/1: at once), got {text!r}")
    return n, m


@dataclass
class ReconstructConfig:
    """How :func:`reconstruct` runs.

    Attributes:
        model: ``"tiny"`` (shipped, trained on synthetic data), another preset (random
            weights) or a Human3R checkpoint (``.pth`` / ``.safetensors``).
        decoders: a decoders file (``gush3r train export``); default: the model's shipped
            ones (tiny), else random decoders (colours from the pixels, untrained shapes).
        body: ``"anny"`` or ``"smplx"`` (the released Human3R's; give ``smplx``, the path
            of ``SMPLX_NEUTRAL.npz``).
        device: ``"cpu"`` or ``"cuda"``.
        size: the network image's long side (pixels).
        every: reconstruct every ``every``-th frame of the source.
        max_frames: stop after this many reconstructed frames.
        posed_ply: also write every frame's posed people as PLY files.
        save_every: frames between the stream's saves (what an interrupted run keeps).
        images: save the frames as the network saw them (``images/``, for nerfstudio).
        videos: write ``render_input.mp4`` and ``orbit.mp4``.
        orbit_frames: frames of ``orbit.mp4`` (0: as many as reconstructed, at least 24).
        precision: ``"fp32"`` or ``"bf16"`` (bfloat16 autocast in the prior and decoders:
            2.6x faster for 672S on AMX CPUs, no faster for tiny; docs/performance.md).
        video_size: the videos' short side at most (pixels; the long side at most 16/9 of
            it): the source's size up to 1080p by default, never upscaled; the Gaussians are
            rendered at that size (:func:`gush3r.app.videos.video_size`).
        drop_unconfirmed: drop a scene voxel no frame confirmed within this many frames
            after the one that created it (0: keep all, the paper's eq. 5). A video's
            consecutive frames see a surface many times; what the prior got wrong in one
            frame lands elsewhere, and this keeps the map (and memory) from growing with the
            video when the prior is inconsistent (docs/performance.md).
        max_scene_gaussians: the most Gaussians the scene map holds (the lowest-weight
            tenth goes beyond it; 0: no cap).
        refine: seconds of test-time refinement on the frames once the stream is done
            (:mod:`gush3r.stream.refine`; 0: none, the feed-forward result).
        refine_cameras: the refinement also corrects the cameras and people's translations.
        refine_size: the long side (pixels) of the frames the refinement renders and
            compares (larger network images are shrunk to it; 0: their own size); the
            outputs are still rendered at ``video_size``.
        cameras: where the stream's cameras come from: ``"track"`` (the camera tracker on
            the prior's depth, :mod:`gush3r.stream.camera_tracker`) or ``"prior"`` (the
            prior's pose head); the default is the one that measures better
            (docs/results-real.md).
        confirm: ``"N/M"``: a detected person becomes a track (drawn, saved, counted) once
            matched in N of their first M frames (:class:`~gush3r.stream.tracking.
            TrackerConfig`'s ``confirm_hits`` / ``confirm_window``; ``"1/1"``: every
            detection at once). None: the tracker's default (chosen on validation).
    """

    model: str = "tiny"
    decoders: str | None = None
    body: str = "anny"
    smplx: str | None = None
    device: str = "cpu"
    size: int = 256
    every: int = 1
    max_frames: int | None = None
    posed_ply: bool = False
    save_every: int = 25
    images: bool = True
    videos: bool = True
    orbit_frames: int = 0
    precision: str = "fp32"
    video_size: int = 1080
    drop_unconfirmed: int = 10
    max_scene_gaussians: int = 3_000_000
    refine: float = 0.0
    refine_cameras: bool = False
    refine_size: int = 512
    cameras: str = "track"
    confirm: str | None = None

    def __post_init__(self) -> None:
        if self.confirm is not None:
            parse_confirm(self.confirm)
        for name in ("every", "save_every"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"--{name.replace('_', '-')} must be an integer >= 1, got {v!r}")
        if self.max_frames is not None and self.max_frames < 1:
            raise ValueError(f"--max-frames must be >= 1, got {self.max_frames}")
        if not isinstance(self.size, int) or not 32 <= self.size <= 4096:
            raise ValueError(f"--size must be an integer in 32..4096, got {self.size!r}")
        if self.body not in ("anny", "smplx"):
            raise ValueError(f"--body must be anny or smplx, got {self.body!r}")
        if self.body == "smplx" and not self.smplx:
            raise ValueError("--body smplx needs --smplx PATH (SMPLX_NEUTRAL.npz, from "
                             "https://smpl-x.is.tue.mpg.de)")
        if self.device not in ("cpu", "cuda"):
            raise ValueError(f"--device must be cpu or cuda, got {self.device!r}")
        if self.device == "cuda" and not torch.cuda.is_available():
            raise ValueError("--device cuda: no CUDA device is available to this torch "
                             f"({torch.__version__})")
        if self.precision not in PRECISIONS:
            raise ValueError(f"--precision must be one of {', '.join(PRECISIONS)}, got "
                             f"{self.precision!r}")
        for name in ("drop_unconfirmed", "max_scene_gaussians"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise ValueError(f"--{name.replace('_', '-')} must be an integer >= 0 "
                                 f"(0: off), got {v!r}")
        if isinstance(self.refine, bool) or not isinstance(self.refine, (int, float)) \
                or not self.refine >= 0:
            raise ValueError(f"--refine must be a number of seconds >= 0, got {self.refine!r}")
        if isinstance(self.refine_size, bool) or not isinstance(self.refine_size, int) \
                or not (self.refine_size == 0 or self.refine_size >= 16):
            raise ValueError(f"--refine-size must be 0 (the frames' own size) or an integer "
                             f">= 16 (the long side in pixels), got {self.refine_size!r}")
        from gush3r.stream.cameras import CAMERA_SOURCES

        if self.cameras not in CAMERA_SOURCES:
            raise ValueError(f"--cameras must be one of {', '.join(CAMERA_SOURCES)}, got "
                             f"{self.cameras!r}")
        if self.orbit_frames < 0:
            raise ValueError(f"--orbit-frames must be >= 0, got {self.orbit_frames}")
        from gush3r.app.videos import check_video_size

        check_video_size(self.video_size)

    @classmethod
    def from_dict(cls, d: dict) -> ReconstructConfig:
        """The settings a manifest or summary saved (unknown keys ignored: an older or newer
        gush3r's; missing ones take their defaults)."""
        return config_from_dict(cls, d, strict=False)


#: the old name of :class:`ReconstructConfig` (deprecated; kept for one release)
ReconstructSettings = ReconstructConfig


def absolute_settings(settings: ReconstructConfig) -> ReconstructConfig:
    """The settings with their file paths made absolute (a resume from another folder reads
    the same files)."""
    d = asdict(settings)
    for key in ("model", "decoders", "smplx"):
        v = d[key]
        if v is not None and Path(v).is_file():
            d[key] = str(Path(v).resolve())
    return ReconstructConfig(**d)


#: settings a resumed run may change: where and how fast it computes (bf16 rounds a little
#: differently, docs/performance.md) and which outputs it writes, not the model or the frames
RESUME_OVERRIDES = ("device", "precision", "videos", "images", "posed_ply", "orbit_frames",
                    "video_size")


def open_source(source: str | Path, settings: ReconstructConfig) -> FrameSource:
    """The frames of ``source`` (a video file, an image folder, one image, or a glob such as
    ``"frames/*.png"``), every ``settings.every``-th, at most ``settings.max_frames``."""
    text = str(source)
    path = Path(text)
    if not path.exists() and glob.has_magic(text):
        files = [Path(p) for p in glob.glob(text)]
        if not files:
            raise FileNotFoundError(f"{text}: the pattern matches no files")
        return open_frames(files, stride=settings.every, max_frames=settings.max_frames)
    return open_frames(path, stride=settings.every, max_frames=settings.max_frames)


def input_paths(source: str) -> list[Path]:
    """The paths ``source`` names: itself, or the files its glob matches."""
    path = Path(source)
    if not path.exists() and glob.has_magic(source):
        return [Path(p) for p in glob.glob(source)]
    return [path]


def input_notes(frames: FrameSource, size: int) -> list[str]:
    notes = []
    w, h = frames.source_width, frames.source_height
    long_side = max(w, h)
    if long_side < size / 2:
        notes.append(f"the frames are {w}x{h}: upscaled {size / long_side:.1f}x to the "
                     f"network's {size} px; expect a blurry, coarse result")
    elif long_side > 2 * size:
        notes.append(f"the frames are {w}x{h}: the network sees them resized to {size} px "
                     "on the long side")
    n = frames.num_frames
    if n == 1:
        notes.append("one frame only: the scene is seen from a single view, and nobody "
                     "moves")
    return notes


def _load_model(settings: ReconstructConfig) -> Gush3rModel:
    """The model the settings name (:func:`gush3r.stream.model.load_model`)."""
    from gush3r.stream.model import ModelSpec, load_model

    if settings.model != "tiny" and settings.decoders is None:
        warnings.warn(f"--model {settings.model}: gush3r ships decoders for tiny only; this "
                      "run uses random decoders (scene colours come from the pixels, shapes "
                      "and people's colours are untrained): train them with `gush3r train "
                      "scene|human --prior MODEL` and pass --decoders", stacklevel=3)
    return load_model(ModelSpec(prior=settings.model, body_model_name=settings.body,
                                smplx=settings.smplx, device=settings.device,
                                image_size=settings.size, decoders=settings.decoders,
                                precision=settings.precision,
                                scene_unconfirmed_after=settings.drop_unconfirmed,
                                scene_max_gaussians=settings.max_scene_gaussians,
                                cameras=settings.cameras,
                                confirm=None if settings.confirm is None
                                else parse_confirm(settings.confirm)))


def _gaussian_bytes(sh_degree: int) -> int:
    """Bytes of one scene Gaussian in scene.ply and in the map's running sums (measured on the
    demo: 104 and 120 bytes at SH degree 1)."""
    ply = (14 + 3 * (sh_degree + 1) ** 2) * 4
    return int(ply * 2.2)


def estimate_bytes(frames: FrameSource, settings: ReconstructConfig) -> int:
    """A likely size of the result on disk, while it is written (an old and a new scene side
    by side during a save), from the frames and settings: what :func:`reconstruct` checks
    the free space against before the first frame."""
    w, h = frames.source_width, frames.source_height
    scale = settings.size / max(w, h, 1)
    pixels = max(int(w * scale) * int(h * scale), 1)
    n = frames.num_frames or 1000
    sh = 1 if settings.model == "tiny" else 3
    scene = min(n, 12) * pixels * 0.5 * _gaussian_bytes(sh) * 2  # saturates in ~10 views;
    # a save holds the old and the new scene side by side
    per_frame = 4_096 + (0.2 * pixels if settings.images else 0)
    if settings.videos:
        from gush3r.app.videos import video_size

        vw, vh = video_size(w, h, settings.video_size)
        per_frame += 0.05 * vw * vh  # two H.264 panels
    return int(scene + n * per_frame + 1e6)

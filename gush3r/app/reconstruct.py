"""``gush3r reconstruct``: a video (or image folder, or glob) to a reconstruction folder that other
tools open.

:func:`reconstruct` streams the frames through GUSH3R (:class:`~gush3r.stream.
StreamingReconstructor`, saving every ``save_every`` frames), then writes what users and other
tools read (``docs/formats.md``)::

    OUT/scene.ply, humans/, frames/, manifest.json ...   the reconstruction (stream/)
    OUT/humans/track_K_bodies.npz    per-frame body parameters of each person
    OUT/cameras.json                 OpenCV camera-to-world and intrinsics per frame
    OUT/transforms.json              the same for nerfstudio (OpenGL axes, file paths)
    OUT/images/frame_NNNNNN.jpg      the frames as the network saw them
    OUT/render_input.mp4             the reconstruction from the input cameras, beside the input
    OUT/orbit.mp4                    a novel camera orbit through the sequence, people moving
    OUT/summary.json                 frames, speed per stage, Gaussians, people, settings

A run that fails on a bad frame or is interrupted keeps the frames done so far (the manifest
and ``summary.json`` say ``complete: false``) and :func:`reconstruct` with ``resume=True``
continues from the last saved frame.
"""

from __future__ import annotations

import glob
import math
import platform
import time
import warnings
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import torch

from gush3r import __version__
from gush3r.data.video import FrameSource, open_frames

__all__ = ["ReconstructSettings", "open_source", "reconstruct"]

SUMMARY_FORMAT = "gush3r-reconstruct-summary"


@dataclass
class ReconstructSettings:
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

    def __post_init__(self) -> None:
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
        if self.orbit_frames < 0:
            raise ValueError(f"--orbit-frames must be >= 0, got {self.orbit_frames}")

    @classmethod
    def from_dict(cls, d: dict) -> ReconstructSettings:
        names = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in names})


def open_source(source: str | Path, settings: ReconstructSettings) -> FrameSource:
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


class _TimedPrior:
    """The prior, with the seconds spent in its ``step`` counted."""

    def __init__(self, prior) -> None:
        self._prior = prior
        self.seconds = 0.0

    def step(self, *args, **kwargs):
        t0 = time.perf_counter()
        try:
            return self._prior.step(*args, **kwargs)
        finally:
            self.seconds += time.perf_counter() - t0

    def __getattr__(self, name):
        return getattr(self._prior, name)


def _input_notes(frames: FrameSource, size: int) -> list[str]:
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


def _load_model(settings: ReconstructSettings):
    from gush3r.eval.model import load_eval_model

    if settings.model != "tiny" and settings.decoders is None:
        warnings.warn(f"--model {settings.model}: gush3r ships decoders for tiny only; this "
                      "run uses random decoders (scene colours come from the pixels, shapes "
                      "and people's colours are untrained): train them with `gush3r train "
                      "scene|human --prior MODEL` and pass --decoders", stacklevel=3)
    return load_eval_model(settings.model, body=settings.body, smplx=settings.smplx,
                           device=settings.device, image_size=settings.size,
                           decoders=settings.decoders)


def _check_resumable(out: Path, source: str | None) -> tuple[str, ReconstructSettings]:
    from gush3r.stream.reconstruction import read_manifest

    if not out.is_dir():
        raise FileNotFoundError(f"--resume: {out} does not exist (nothing to resume)")
    m = read_manifest(out)
    meta = m.get("meta") or {}
    if "settings" not in meta or "input" not in meta:
        raise ValueError(f"--resume: {out} was not made by gush3r reconstruct (its manifest "
                         "records no input and settings)")
    if source is not None and Path(str(source)).resolve() != Path(meta["input"]).resolve():
        raise ValueError(f"--resume: {out} reconstructs {meta['input']}, not {source}")
    return meta["input"], ReconstructSettings.from_dict(meta["settings"])


def reconstruct(source: str | Path | None, out: str | Path,
                settings: ReconstructSettings | None = None, *, resume: bool = False,
                progress: bool = True, log=print) -> dict:
    """Reconstruct ``source`` into the folder ``out`` (see the module docstring).

    Args:
        source: a video file (any FFmpeg format), an image folder, one image or a glob;
            with ``resume`` it may be None (the one recorded in ``out``).
        out: the result folder: new, empty, or a previous gush3r reconstruction (replaced).
        settings: how to run (default :class:`ReconstructSettings`); with ``resume`` the
            recorded ones are used.
        resume: continue the interrupted run in ``out`` from its last saved frame.
        progress: show a progress bar (frames/s, people, Gaussians).
        log: where notes and the outputs' list go (one line each).

    Returns:
        The summary (what ``summary.json`` holds).

    Raises:
        FileNotFoundError, ValueError: a bad source, settings or output folder (nothing is
            written), or a frame that cannot be read (the frames before it are saved,
            incomplete; the message says so).
        KeyboardInterrupt: after saving the frames done so far.
    """
    from gush3r.data.video import TruncatedVideoWarning
    from gush3r.stream import StreamingReconstructor
    from gush3r.stream.reconstruction import check_writable

    out = Path(out)
    t_start = time.perf_counter()
    if resume:
        source, settings = _check_resumable(out, None if source is None else str(source))
    elif source is None:
        raise ValueError("reconstruct: give the input video, image folder or glob")
    settings = settings or ReconstructSettings()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", TruncatedVideoWarning)
        frames = open_source(source, settings)
    if not resume:
        check_writable(out)
    notes = [str(w.message) for w in caught if issubclass(w.category, TruncatedVideoWarning)]
    notes += _input_notes(frames, settings.size)
    for n in notes:
        log(f"note: {n}")
    t0 = time.perf_counter()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        model = _load_model(settings)
    for w in caught:
        notes.append(str(w.message))
        log(f"note: {w.message}")
    load_s = time.perf_counter() - t0
    prior = _TimedPrior(model.foundation)
    if resume:
        stream = StreamingReconstructor.resume(out, prior, model.scene_decoder,
                                               model.human_decoder, model.config,
                                               model.body_model, save_every=settings.save_every,
                                               posed_ply=settings.posed_ply)
        if stream.reconstruction.complete:
            log(f"{out} is complete ({len(stream.reconstruction)} frames): nothing to resume")
            return _read_summary(out)
    else:
        stream = StreamingReconstructor(prior, model.scene_decoder, model.human_decoder,
                                        model.config, model.body_model, out=out,
                                        save_every=settings.save_every,
                                        posed_ply=settings.posed_ply)
    rec = stream.reconstruction
    rec.meta = {"input": str(Path(str(source)).resolve()) if Path(str(source)).exists()
                else str(source), "settings": asdict(settings), "fps": frames.fps}
    done_before = len(rec)
    total = frames.num_frames
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=total, initial=done_before, desc="reconstruct", unit="frame",
                   dynamic_ncols=True)
    people: list[int] = []
    t_stream = time.perf_counter()

    def step_done(result) -> None:
        people.append(len(result.track_ids))
        if bar is not None:
            bar.update(1)
            bar.set_postfix(people=len(result.track_ids), tracks=len(rec.tracks),
                            gaussians=result.scene.num, refresh=False)

    error: BaseException | None = None
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", TruncatedVideoWarning)
        try:
            stream.run(frames, progress=step_done)
        except BaseException as exc:  # noqa: BLE001 - saved by run(); reported below
            error = exc
        finally:
            if bar is not None:
                bar.close()
    for w in caught:
        if issubclass(w.category, TruncatedVideoWarning):
            notes.append(str(w.message))
            log(f"note: {w.message}")
        else:
            warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    stream_s = time.perf_counter() - t_stream
    new_frames = len(rec) - done_before
    timing = {"load_s": load_s, "stream_s": stream_s, "prior_s": prior.seconds,
              "frames_this_run": new_frames}
    if len(rec) == 0:
        if error is not None:
            raise error
        raise ValueError(f"{source}: no frame could be reconstructed")
    if not people or max(people) == 0:
        if done_before == 0:
            notes.append("no people were detected: the result holds the scene only")
            log(f"note: {notes[-1]}")
    complete = error is None
    if not complete:
        # what was saved by run(): the frames done so far, marked incomplete
        _write_outputs(stream, out, frames, settings, notes, timing, people, complete=False,
                       t_start=t_start, error=error, log=None)
        kept = f"the {len(rec)} frames before it are saved in {out} (incomplete); " \
               f"`gush3r reconstruct --resume --out {out}` continues"
        if isinstance(error, KeyboardInterrupt):
            log(f"interrupted: {kept}")
            raise error
        if isinstance(error, (ValueError, FileNotFoundError, OSError)):
            raise type(error)(f"{error}; {kept}") from None
        raise error
    return _write_outputs(stream, out, frames, settings, notes, timing, people, complete=True,
                          t_start=t_start, error=None, log=log, progress=progress)


def _read_summary(out: Path) -> dict:
    from gush3r.io.jsonfile import read_json

    p = out / "summary.json"
    return read_json(p) if p.is_file() else {}


def _network_images(stream, frames: FrameSource, n: int):
    """The first ``n`` frames of ``frames`` as the network saw them: ``(H, W, 3)``."""
    prior = stream.prior
    for t, frame in enumerate(frames):
        if t >= n:
            return
        yield prior.prepare(frame).rgb01()[0].permute(1, 2, 0).cpu()


def _write_outputs(stream, out: Path, frames: FrameSource, settings: ReconstructSettings,
                   notes: list[str], timing: dict, people: list[int], *, complete: bool,
                   t_start: float, error: BaseException | None, log, progress: bool = False
                   ) -> dict:
    from gush3r.app.exports import cameras_json, transforms_json, write_body_tracks, write_json
    from gush3r.app.videos import write_orbit_video, write_render_input_video
    from gush3r.io.image import save_image

    rec = stream.reconstruction
    T = len(rec)
    written: list[Path] = []
    t0 = time.perf_counter()
    image_paths = None
    fps = frames.fps / settings.every
    if complete and (settings.images or settings.videos):
        images_dir = out / "images"
        images_dir.mkdir(exist_ok=True)
        image_paths = [] if settings.images else None
        bar = None
        if progress:
            from tqdm import tqdm
            bar = tqdm(total=T, desc="render_input.mp4" if settings.videos else "images",
                       unit="frame", leave=False)

        def inputs():
            for t, image in enumerate(_network_images(stream, frames, T)):
                if settings.images:
                    name = f"images/frame_{t:06d}.jpg"
                    save_image(out / name, image)
                    image_paths.append(name)
                if bar is not None and not settings.videos:
                    bar.update(1)
                yield image

        if settings.videos:
            write_render_input_video(rec, inputs(), out / "render_input.mp4", fps,
                                     progress=None if bar is None else lambda _: bar.update(1))
            written.append(out / "render_input.mp4")
        else:
            for _ in inputs():
                pass
        if bar is not None:
            bar.close()
        if not settings.images:
            images_dir.rmdir()
        elif len(image_paths) != T:
            image_paths = None
        else:
            written.append(images_dir)
    if complete and settings.videos:
        n = settings.orbit_frames or max(T, 24)
        bar = None
        if progress:
            from tqdm import tqdm
            bar = tqdm(total=n, desc="orbit.mp4", unit="frame", leave=False)
        write_orbit_video(rec, out / "orbit.mp4", max(fps, 1.0), n,
                          progress=None if bar is None else lambda _: bar.update(1))
        if bar is not None:
            bar.close()
        written.append(out / "orbit.mp4")
    outputs_s = time.perf_counter() - t0
    written.append(write_json(out / "cameras.json",
                              cameras_json(rec, every=settings.every, fps=frames.fps)))
    written.append(write_json(out / "transforms.json", transforms_json(rec, image_paths)))
    written += write_body_tracks(rec, out)
    n_new = max(timing["frames_this_run"], 1)
    stream_s = max(timing["stream_s"], 1e-9)
    prior_s = timing["prior_s"]
    summary = {
        "format": SUMMARY_FORMAT, "complete": complete,
        "error": None if error is None else (str(error) or type(error).__name__),
        "input": {"path": rec.meta.get("input"), "kind": frames.kind, "fps": frames.fps,
                  "width": frames.source_width, "height": frames.source_height,
                  "source_frames": frames.source_num_frames},
        "frames": T, "network_size": [rec.camera(0).width, rec.camera(0).height] if T else None,
        "fps": {"total": timing["frames_this_run"] / stream_s,
                "prior": n_new / max(prior_s, 1e-9),
                "decoders_and_map": n_new / max(stream_s - prior_s, 1e-9)},
        "seconds": {"model_load": timing["load_s"], "stream": stream_s, "prior": prior_s,
                    "outputs": outputs_s, "total": time.perf_counter() - t_start},
        "scene_gaussians": rec.scene_gaussians().num,
        "people": {"tracks": len(rec.tracks), "max_per_frame": max(people, default=0),
                   "mean_per_frame": sum(people) / max(len(people), 1)},
        "settings": asdict(settings), "notes": notes,
        "versions": {"gush3r": __version__, "torch": torch.__version__,
                     "python": platform.python_version()},
        "threads": torch.get_num_threads(),
        "outputs": sorted(str(p.relative_to(out)) for p in written) + ["manifest.json",
                                                                       "scene.ply"],
    }
    write_json(out / "summary.json", summary)
    if log is not None:
        f = summary["fps"]
        log(f"gush3r reconstruct: {T} frames, {summary['scene_gaussians']} scene Gaussians, "
            f"{len(rec.tracks)} people tracked; {f['total']:.2f} frames/s (prior "
            f"{f['prior']:.2f}, decoders and map {f['decoders_and_map']:.2f}) -> {out}")
        for name in ("scene.ply", "humans", "cameras.json", "transforms.json",
                     "render_input.mp4", "orbit.mp4", "summary.json"):
            if (out / name).exists():
                log(f"  {out / name}")
    return summary


def summary_line(summary: dict) -> str:
    """One line about a summary (for ``gush3r info``)."""
    f = summary.get("fps", {})
    return (f"{summary.get('frames')} frames at {f.get('total', math.nan):.2f} frames/s, "
            f"{summary.get('people', {}).get('tracks')} people, "
            f"{summary.get('scene_gaussians')} scene Gaussians"
            + ("" if summary.get("complete") else " (incomplete)"))


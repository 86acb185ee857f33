"""``gush3r refine RESULT_DIR`` and ``gush3r reconstruct --refine``: the test-time refinement
(:mod:`gush3r.stream.refine`) of a finished result, on the frames it was made from.

The frames are the network's images of the recorded input (read again from the source and
prepared as the stream prepared them) or, when the source is gone, the result's own
``images/`` (the JPEGs the stream saw). They go to a temporary folder as raw arrays
(:class:`~gush3r.stream.refine.DiskFrames`: random access, memory flat in the frame count),
removed at the end.

The refined result is written in the same format: in place (the folder is replaced as a
whole, atomically, as :meth:`Reconstruction.save <gush3r.stream.reconstruction.
Reconstruction.save>` does; then its outputs are written again: videos, cameras,
``summary.json`` with a ``refine`` block) or into a new folder (``out``). Ctrl-C during the
optimisation keeps the state so far and writes it; Ctrl-C while writing leaves the folder as
its save's atomic rules leave it.
"""

from __future__ import annotations

import dataclasses
import shutil
import tempfile
import time
import warnings
from pathlib import Path
from types import SimpleNamespace

__all__ = ["outputs_plan", "refine_config", "refine_on_source", "refine_result"]


def refine_config(settings, seconds: float, *, cameras: bool, max_frames: int | None = None,
                  max_gaussians: int | None = None, working_size: int | None = None):
    """The refinement's settings for a ``gush3r reconstruct`` run's ``settings``: the cap is
    ``max_gaussians``, else the run's ``--max-scene-gaussians`` (0, no cap there: the
    refinement's default); the working size ``working_size``, else the run's
    ``--refine-size`` (0: the frames' own size)."""
    from gush3r.stream.refine import RefineConfig

    size = settings.refine_size if working_size is None else working_size
    return RefineConfig(seconds=float(seconds), cameras=cameras, frames=max_frames,
                        max_gaussians=max_gaussians or settings.max_scene_gaussians
                        or RefineConfig.max_gaussians, working_size=size or None)


def outputs_plan(stream, frames, settings, cfg) -> tuple[float, str]:
    """What the refinement of ``stream.reconstruction`` and the outputs after it will cost:
    the predicted seconds of the videos (:func:`~gush3r.app.videos.video_seconds`, two renders
    timed now) and a line saying it, before anything starts, with the options that cut it."""
    from gush3r.app.reconstruct_outputs import _network_crop
    from gush3r.app.videos import video_seconds, video_size
    from gush3r.stream.refine import working_camera

    rec = stream.reconstruction
    T = len(rec)
    cam = rec.camera(0)
    work = working_camera(cam, cfg.working_size)
    head = (f"refine: {cfg.seconds:g} s of optimisation on {cfg.frames or T} frames at "
            f"{work.width}x{work.height}")
    if not settings.videos:
        return 0.0, f"{head}; then the outputs (no videos: a few seconds)"
    crop = _network_crop(stream, frames)
    size = None if crop is None else video_size(*crop["source_size"], settings.video_size)
    n = settings.orbit_frames or max(T, 24)
    est = video_seconds(rec, T, n, crop, size)
    W, H = size if size is not None else (cam.width, cam.height)
    line = (f"{head}; then the videos: about {est:.0f} s (render_input.mp4 and orbit.mp4, "
            f"{T} + {n} frames rendered at {W}x{H})")
    if min(W, H) > 540:
        line += (f"; --video-size 540 makes them about {est * 540 ** 2 / min(W, H) ** 2:.0f} s"
                 ", --no-videos skips them")
    else:
        line += "; --no-videos skips them"
    return est, line


def refine_on_source(stream, frames, cfg, *, progress: bool):
    """Refine ``stream.reconstruction`` on the network images of ``frames`` (a
    ``FrameSource``, read once and prepared by ``stream.prior`` as the stream prepared them,
    kept in a temporary :class:`~gush3r.stream.refine.DiskFrames` removed after); returns the
    :class:`~gush3r.stream.refine.RefineReport`."""
    from gush3r.app.reconstruct_outputs import _network_image, _source_frames
    from gush3r.stream.refine import DiskFrames, refine

    rec = stream.reconstruction
    images = ((t, _network_image(stream, frame))
              for t, frame in enumerate(_source_frames(frames, len(rec))))
    with DiskFrames.from_images(images) as disk:
        return refine(rec, disk, cfg, progress=progress)


def refine_result(folder: str | Path, *, seconds: float = 60.0, out: str | Path | None = None,
                  cameras: bool = False, max_frames: int | None = None,
                  max_gaussians: int | None = None, working_size: int | None = None,
                  videos: bool | None = None, video_size: int | None = None,
                  overwrite: bool = False, progress: bool = True, log=print) -> dict:
    """Refine the result in ``folder`` for ``seconds`` and write it in place (``out`` None)
    or into ``out`` (new or empty; a previous result with ``overwrite``). Before it starts,
    ``log`` says what the optimisation and the outputs after it will cost.

    Args:
        cameras: also correct each frame's camera and each person's translation.
        max_frames: refine on at most this many frames, evenly spaced (None: all).
        max_gaussians: the scene's cap (default: the result's own ``--max-scene-gaussians``).
        working_size: the long side of the frames it works on (default: the result's
            ``--refine-size``, 512; 0: the network image's size).
        videos, video_size: write the videos again, at most this short side (default: as
            the result was made); the refined result's summary records what was written.

    Returns:
        The new ``summary.json``.

    Raises:
        FileNotFoundError, ValueError: not a complete gush3r reconstruct result, or its input
            and its ``images/`` are both gone (nothing is written).
        FileExistsError: ``out`` holds something else (nothing is written).
    """
    from gush3r.app.reconstruct_settings import ReconstructConfig
    from gush3r.app.reconstruct_state import own_summary
    from gush3r.io.outputs import output_lock
    from gush3r.stream.result_files import check_writable, read_manifest, resolved

    src = resolved(folder)
    manifest = read_manifest(src)
    meta = manifest.get("meta") or {}
    if "settings" not in meta or "input" not in meta:
        raise ValueError(f"{src} was not made by gush3r reconstruct (its manifest records no "
                         "input and settings): refine it from Python with "
                         "gush3r.stream.refine.refine")
    if not manifest.get("complete", True):
        raise ValueError(f"{src} is incomplete: finish it first (gush3r reconstruct --resume "
                         f"--out {src})")
    dst = src if out is None else resolved(out)
    if dst != src:
        check_writable(dst, overwrite=overwrite)
    settings = ReconstructConfig.from_dict(meta["settings"])
    changes = {k: v for k, v in (("videos", videos), ("video_size", video_size))
               if v is not None}
    if changes:
        settings = dataclasses.replace(settings, **changes)  # checks --video-size
    cfg = refine_config(settings, seconds, cameras=cameras, max_frames=max_frames,
                        max_gaussians=max_gaussians, working_size=working_size)
    with output_lock(src, "gush3r refine"), output_lock(dst, "gush3r refine"):
        summary0 = own_summary(src, manifest) or {}
        return _refine(src, dst, settings, summary0, cfg, overwrite=overwrite,
                       progress=progress, log=log)


def _image_folder_source(src: Path, frames: int, scratch: Path):
    """A copy of ``src/images`` (the network images) as a frame source, or None when it is
    incomplete."""
    from gush3r.data.video import open_frames

    names = [src / "images" / f"frame_{t:06d}.jpg" for t in range(frames)]
    if not all(p.is_file() for p in names):
        return None
    (scratch / "images").mkdir()
    for p in names:
        shutil.copy2(p, scratch / "images" / p.name)
    return open_frames(scratch / "images")


def _refine(src: Path, dst: Path, settings, summary0: dict, cfg, *, overwrite: bool,
            progress: bool, log) -> dict:
    from gush3r.app.reconstruct_outputs import write_outputs
    from gush3r.app.reconstruct_settings import _load_model, input_paths, open_source
    from gush3r.stream.reconstruction import Reconstruction

    t_start = time.perf_counter()
    rec = Reconstruction.load(src)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        model = _load_model(settings)
    stream = SimpleNamespace(reconstruction=rec, prior=model.prior)
    scratch = Path(tempfile.mkdtemp(prefix="gush3r-refine-"))
    try:
        source = rec.meta["input"]
        if any(p.exists() for p in input_paths(source)):
            frames = open_source(source, settings)
            _check_unchanged(src, source, frames, rec.meta)
        else:
            frames = _image_folder_source(src, len(rec), scratch)
            if frames is None:
                raise FileNotFoundError(f"{src}: its input {source} is gone and its images/ "
                                        "are incomplete: nothing to refine on")
            log(f"note: the input {source} is gone: refining on {src / 'images'} (JPEG)")
        estimate, plan = outputs_plan(stream, frames, settings, cfg)
        log(plan)
        report = refine_on_source(stream, frames, cfg, progress=progress)
        if report.stopped == "interrupted":
            log(f"interrupted after {report.steps} steps: writing the state so far")
        rec.save(dst, overwrite=overwrite)  # in place: its own folder, replaced whole
        timing = _timing(summary0)
        notes = list(summary0.get("notes") or rec.meta.get("notes") or [])
        block = report.to_json(curve_rows=200) | {"videos_estimate_s": estimate}
        result = write_outputs(stream, dst, frames, settings, notes, timing, complete=True,
                               t_start=t_start, error=None, log=None, progress=progress,
                               extra={"refine": block})
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    log(f"gush3r refine: {report.steps} steps in {report.seconds:.1f} s on {report.frames} "
        f"frames ({report.stopped}); PSNR on its frames {report.psnr_before:.2f} -> "
        f"{report.psnr_after:.2f} dB; {report.gaussians_after} scene Gaussians -> {dst}")
    return result


def _check_unchanged(src: Path, source: str, frames, meta: dict) -> None:
    """The recorded input is still the one ``src`` was made from (its fingerprint), else an
    error naming what changed: refining on other frames would fit the wrong images."""
    from gush3r.app.reconstruct_state import input_changes

    what = input_changes(source, frames, meta)
    if what:
        raise ValueError(f"refine: the input {source} has changed since {src} was made "
                         f"({what}): nothing was written; reconstruct it again")


def _timing(summary: dict) -> dict:
    """The stream's timing as the original ``summary.json`` recorded it."""
    sec = summary.get("seconds") or {}
    return {"load_s": sec.get("model_load", 0.0), "stream_s": sec.get("stream", 0.0),
            "prior_s": sec.get("prior", 0.0),
            "frames_this_run": summary.get("frames_this_run", 0)}

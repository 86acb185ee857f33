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

import os
import time
import warnings
from dataclasses import asdict
from pathlib import Path

# the settings, the folder's state and the outputs live in reconstruct_settings, _state and
# _outputs; the names users import (ReconstructConfig, estimate_bytes, result_state, ...)
# stay importable from here, the face of `gush3r reconstruct`
from gush3r.app.reconstruct_outputs import progress_bar, write_outputs
from gush3r.app.reconstruct_settings import (  # noqa: F401
    RESUME_OVERRIDES,
    ReconstructConfig,
    ReconstructSettings,  # the old name of ReconstructConfig (deprecated; kept for one release)
    _load_model,
    absolute_settings,
    estimate_bytes,
    input_notes,
    open_source,
)
from gush3r.app.reconstruct_state import (  # noqa: F401
    SUMMARY_FORMAT,
    check_input_outside,
    check_resumable,
    check_same_input,
    input_fingerprint,
    own_summary,
    result_state,
    summary_line,
)
from gush3r.data.video import FrameSource
from gush3r.profiling import StageTimer

__all__ = ["ReconstructConfig", "ReconstructSettings", "estimate_bytes", "input_fingerprint",
           "open_source", "reconstruct", "result_state", "summary_line"]


def reconstruct(source: str | Path | None, out: str | Path,
                settings: ReconstructConfig | None = None, *, resume: bool = False,
                overwrite: bool = False, overrides: dict | None = None, progress: bool = True,
                log=print) -> dict:
    """Reconstruct ``source`` into the folder ``out`` (see the module docstring).

    Args:
        source: a video file (any FFmpeg format), an image folder, one image or a glob;
            with ``resume`` it may be None (the one recorded in ``out``).
        out: the result folder: new or empty (or, with ``overwrite``, a previous result).
        settings: how to run (default :class:`ReconstructConfig`); with ``resume`` the
            recorded ones are used, changed by ``overrides`` (only :data:`RESUME_OVERRIDES`).
        resume: continue the interrupted run in ``out`` from its last saved frame (or write
            the outputs of a stream that finished but whose outputs did not).
        overwrite: replace the previous result in ``out`` (only its own files: anything else
            inside makes the call refuse); it stays whole until this run's first save.
        progress: show a progress bar (frames/s, people, Gaussians).
        log: where notes and the outputs' list go (one line each).

    ``out``'s one-writer lock is held for the whole call (a second writer fails at once,
    naming this one), and everything that can be checked is checked before the first frame:
    the input, the settings, the output folder (its files, the file system, the free space).

    Returns:
        The summary (what ``summary.json`` holds).

    Raises:
        FileNotFoundError, ValueError, FileExistsError, OSError: a bad source, settings or
            output folder (nothing is written), or a frame or the disk failing during the run
            (the frames saved so far are kept, incomplete; or, if none were, the folder is as
            it was; the message says which).
        KeyboardInterrupt: after saving the frames done so far.
    """
    from gush3r.io.outputs import output_lock

    if resume and overwrite:
        raise ValueError("give --resume (continue the run in --out) or --overwrite (replace "
                         "it), not both")
    out = Path(out)
    with output_lock(out, "gush3r reconstruct"):
        return _reconstruct(source, out, settings, resume=resume, overwrite=overwrite,
                            overrides=overrides, progress=progress, log=log)


def _reconstruct(source, out: Path, settings: ReconstructConfig | None, *, resume: bool,
                 overwrite: bool, overrides: dict | None, progress: bool, log) -> dict:
    from gush3r.io.outputs import check_can_write
    from gush3r.stream import StreamingReconstructor
    from gush3r.stream.result_files import check_writable

    t_start = time.perf_counter()
    earlier_notes: list[str] = []
    meta: dict = {}
    if resume:
        source, settings, meta = check_resumable(out, None if source is None else str(source))
        bad = sorted(set(overrides or {}) - set(RESUME_OVERRIDES))
        if bad:
            def options(names) -> str:
                return ", ".join("--" + k.replace("_", "-") for k in names)

            raise ValueError(f"--resume keeps the recorded settings; it can change only "
                             f"{options(RESUME_OVERRIDES)}, not {options(bad)}")
        settings = ReconstructConfig.from_dict({**asdict(settings), **(overrides or {})})
        earlier_notes = list(meta.get("notes") or [])
    elif source is None:
        raise ValueError("reconstruct: give the input video, image folder or glob")
    settings = absolute_settings(settings or ReconstructConfig())
    frames = open_source(source, settings)
    if resume:
        check_same_input(out, str(source), frames, meta)
        check_can_write(out, what="the reconstruction")
    else:
        check_input_outside(str(source), out)
        check_writable(out, overwrite=overwrite)
        check_can_write(out, estimate_bytes(frames, settings), what="the reconstruction")
    replacing = not resume and out.is_dir() and (out / "manifest.json").is_file()
    if earlier_notes:  # said by the run that made them
        notes = earlier_notes
    else:
        notes = input_notes(frames, settings.size)
        for n in notes:
            log(f"note: {n}")
    t0 = time.perf_counter()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        model = _load_model(settings)
    for w in caught:
        if str(w.message) not in notes:
            notes.append(str(w.message))
            log(f"note: {w.message}")
    load_s = time.perf_counter() - t0
    timer = StageTimer()  # the seconds in the prior's step (summary.json's fps per stage)
    timer.wrap(model.prior, "step", "prior")
    if resume:
        stream = StreamingReconstructor.resume(out, model.prior_for(None), model.scene_decoder,
                                               model.human_decoder, model.config,
                                               model.body_model, save_every=settings.save_every,
                                               posed_ply=settings.posed_ply)
    else:
        stream = StreamingReconstructor.from_model(model, out=out,
                                                   save_every=settings.save_every,
                                                   posed_ply=settings.posed_ply,
                                                   overwrite=overwrite)
    try:
        return _stream(stream, source, out, frames, settings, notes, meta, load_s, timer,
                       t_start, resume=resume, replacing=replacing, progress=progress, log=log)
    finally:
        timer.restore()
        stream.close()


def _stream(stream, source, out: Path, frames: FrameSource, settings: ReconstructConfig,
            notes: list[str], meta: dict, load_s: float, timer, t_start: float, *,
            resume: bool, replacing: bool, progress: bool, log) -> dict:
    from gush3r.data.video import TruncatedVideoWarning
    from gush3r.stream.result_files import read_manifest

    rec = stream.reconstruction
    if resume and rec.complete:
        summary = own_summary(out, read_manifest(out))
        if summary is not None and summary.get("complete"):
            log(f"{out} is complete ({len(rec)} frames): nothing to resume")
            return summary
        log(f"{out}: the stream is complete ({len(rec)} frames); writing its outputs")
        timing = {"load_s": load_s, "stream_s": 0.0, "prior_s": 0.0, "frames_this_run": 0}
        return write_outputs(stream, out, frames, settings, notes, timing, complete=True,
                              t_start=t_start, error=None, log=log, progress=progress)
    rec.meta = {"input": os.path.abspath(str(source)), "settings": asdict(settings),
                "fps": frames.fps, "notes": notes,
                "input_fingerprint": meta.get("input_fingerprint")
                or input_fingerprint(str(source), frames)}
    done_before = len(rec)
    bar = progress_bar(progress, frames.num_frames, "reconstruct", done_before)
    t_stream = time.perf_counter()

    seen: dict = {}  # the network crop of the first frame streamed (cameras.json's)

    def step_done(result) -> None:
        seen.setdefault("crop", result.prior_frame.crop)
        if bar is not None:
            bar.update(1)
            bar.set_postfix(people=len(result.track_ids), tracks=len(rec.tracks),
                            gaussians=result.scene_gaussians, refresh=False)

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
    timing = {"load_s": load_s, "stream_s": time.perf_counter() - t_stream,
              "prior_s": timer.times.get("prior", 0.0), "frames_this_run": len(rec) - done_before}
    saved = rec.folder is not None and rec.folder == out.expanduser().resolve()
    if error is not None and not saved:
        # nothing of this run reached the folder: it is as it was (a previous result whole)
        was = (f"{out} still holds the previous result, untouched" if replacing
               else f"nothing was written to {out}")
        if isinstance(error, KeyboardInterrupt):
            log(f"interrupted before the first save: {was}")
            raise error
        if isinstance(error, OSError):
            raise OSError(error.errno, f"{error}; {was}") from None
        if isinstance(error, ValueError):
            raise ValueError(f"{error}; {was}") from None
        raise error
    if len(rec) == 0:
        if error is not None:
            raise error
        raise ValueError(f"{source}: no frame could be reconstructed")
    if not rec.tracks:
        notes.append("no people were detected: the result holds the scene only")
        log(f"note: {notes[-1]}")
    if error is not None:
        # run() saved the frames done so far, marked incomplete: describe them
        write_outputs(stream, out, frames, settings, notes, timing, complete=False,
                      t_start=t_start, error=error, log=None, crop=seen.get("crop"))
        kept = (f"the {len(rec)} frames before it are saved in {out} (incomplete); "
                f"`gush3r reconstruct --resume --out {out}` continues from frame {len(rec)}")
        if isinstance(error, KeyboardInterrupt):
            log(f"interrupted: {kept}")
            raise error
        if isinstance(error, (ValueError, OSError)):
            raise ValueError(f"{error}; {kept} once that is fixed") from None
        raise error
    extra = None
    if settings.refine > 0:
        extra = {"refine": _refine_stream(stream, out, frames, settings, progress, log)}
    return write_outputs(stream, out, frames, settings, notes, timing, complete=True,
                         t_start=t_start, error=None, log=log, progress=progress,
                         crop=seen.get("crop"), extra=extra)


def _refine_stream(stream, out: Path, frames: FrameSource, settings: ReconstructConfig,
                   progress: bool, log) -> dict:
    """``--refine``: refine the finished stream's reconstruction on its frames (read again
    from the source) and save it in place; returns summary.json's ``refine`` block."""
    from gush3r.app.refine import outputs_plan, refine_config, refine_on_source

    rec = stream.reconstruction
    cfg = refine_config(settings, settings.refine, cameras=settings.refine_cameras)
    estimate, plan = outputs_plan(stream, frames, settings, cfg)
    log(plan)
    report = refine_on_source(stream, frames, cfg, progress=progress)
    if report.stopped == "interrupted":
        log(f"refine interrupted after {report.steps} steps: keeping the state so far")
    rec.save(out)
    log(f"refined: {report.steps} steps in {report.seconds:.1f} s, PSNR on the frames "
        f"{report.psnr_before:.2f} -> {report.psnr_after:.2f} dB")
    return report.to_json(curve_rows=200) | {"videos_estimate_s": estimate}

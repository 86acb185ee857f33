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
import os
import platform
import time
import warnings
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import torch

from gush3r import __version__
from gush3r.data.video import FrameSource, open_frames
from gush3r.io.outputs import is_inside
from gush3r.precision import PRECISIONS
from gush3r.profiling import StageTimer

__all__ = ["ReconstructSettings", "estimate_bytes", "input_fingerprint", "open_source",
           "reconstruct"]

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
        precision: ``"fp32"`` or ``"bf16"`` (bfloat16 autocast in the prior and decoders:
            2.6x faster for 672S on AMX CPUs, no faster for tiny; docs/performance.md).
        video_size: the videos' short side at most (pixels; the long side at most 16/9 of
            it): the source's size up to 1080p by default, never upscaled; the Gaussians are
            rendered at that size (:func:`gush3r.app.videos.video_size`).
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
        if self.precision not in PRECISIONS:
            raise ValueError(f"--precision must be one of {', '.join(PRECISIONS)}, got "
                             f"{self.precision!r}")
        if self.orbit_frames < 0:
            raise ValueError(f"--orbit-frames must be >= 0, got {self.orbit_frames}")
        from gush3r.app.videos import check_video_size

        check_video_size(self.video_size)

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
                           decoders=settings.decoders, precision=settings.precision)


def _absolute(settings: ReconstructSettings) -> ReconstructSettings:
    """The settings with their file paths made absolute (a resume from another folder reads
    the same files)."""
    d = asdict(settings)
    for key in ("model", "decoders", "smplx"):
        v = d[key]
        if v is not None and Path(v).is_file():
            d[key] = str(Path(v).resolve())
    return ReconstructSettings(**d)


#: settings a resumed run may change: where and how fast it computes (bf16 rounds a little
#: differently, docs/performance.md) and which outputs it writes, not the model or the frames
RESUME_OVERRIDES = ("device", "precision", "videos", "images", "posed_ply", "orbit_frames",
                    "video_size")


def _input_paths(source: str) -> list[Path]:
    """The paths ``source`` names: itself, or the files its glob matches."""
    path = Path(source)
    if not path.exists() and glob.has_magic(source):
        return [Path(p) for p in glob.glob(source)]
    return [path]


def _check_input_outside(source: str, out: Path) -> None:
    """An input inside the output would be deleted by a replacement: refused."""
    for p in _input_paths(source):
        if p.exists() and is_inside(p, out):
            raise ValueError(f"the input {p} is inside --out {out}: writing the result there "
                             "could delete it; choose another --out")


def input_fingerprint(source: str, frames: FrameSource) -> dict:
    """What identifies the input of a run (its frames and, for a file, its size), so that
    ``--resume`` can tell the same input from a changed one."""
    paths = _input_paths(source)
    fp: dict = {"kind": frames.kind, "source_frames": frames.source_num_frames,
                "width": frames.source_width, "height": frames.source_height}
    if len(paths) == 1 and paths[0].is_file():
        fp["bytes"] = paths[0].stat().st_size
    return fp


def _check_resumable(out: Path, source: str | None) -> tuple[str, ReconstructSettings, dict]:
    """The recorded input, settings and meta of the run in ``out``, if ``--resume`` can
    continue it; otherwise an error naming why (nothing is touched)."""
    from gush3r.stream.reconstruction import check_writable, read_manifest

    if not out.exists():
        raise FileNotFoundError(f"--resume: {out} does not exist (nothing to resume)")
    if not out.is_dir():
        raise ValueError(f"--resume: {out} is a file, not a reconstruction folder")
    m = read_manifest(out)
    meta = m.get("meta") or {}
    if "settings" not in meta or "input" not in meta:
        raise ValueError(f"--resume: {out} was not made by gush3r reconstruct (its manifest "
                         "records no input and settings)")
    if source is not None and os.path.abspath(str(source)) != meta["input"]:
        raise ValueError(f"--resume: {out} reconstructs {meta['input']}, not {source}")
    check_writable(out, own=True)  # nothing of the user's inside, or the next save loses it
    settings = ReconstructSettings.from_dict(meta["settings"])
    for key in ("model", "decoders", "smplx"):
        v = getattr(settings, key)
        if v is not None and os.path.isabs(v) and not Path(v).is_file():
            raise FileNotFoundError(f"--resume: the --{key} file {v} that {out} was made with "
                                    "is missing: the run cannot go on without it")
    if not any(p.exists() for p in _input_paths(meta["input"])):
        raise FileNotFoundError(f"--resume: the input {meta['input']} of {out} is gone: the "
                                "run cannot go on without it")
    return meta["input"], settings, meta


def _check_same_input(out: Path, source: str, frames: FrameSource, meta: dict) -> None:
    before = meta.get("input_fingerprint")
    if not before:
        return
    now = input_fingerprint(source, frames)
    changed = [k for k in ("source_frames", "width", "height", "bytes")
               if k in before and before.get(k) != now.get(k)]
    if changed:
        what = ", ".join(f"{k} {before.get(k)} -> {now.get(k)}" for k in changed)
        raise ValueError(f"--resume: the input {source} has changed since {out} was started "
                         f"({what}): the run cannot continue it; reconstruct it again with "
                         "--overwrite")


def _gaussian_bytes(sh_degree: int) -> int:
    """Bytes of one scene Gaussian in scene.ply and in the map's running sums (measured on the
    demo: 104 and 120 bytes at SH degree 1)."""
    ply = (14 + 3 * (sh_degree + 1) ** 2) * 4
    return int(ply * 2.2)


def estimate_bytes(frames: FrameSource, settings: ReconstructSettings) -> int:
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


def _bar(progress: bool, total: int | None, desc: str, initial: int = 0):
    if not progress:
        return None
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, desc=desc, unit="frame", dynamic_ncols=True,
                leave=desc == "reconstruct")


def reconstruct(source: str | Path | None, out: str | Path,
                settings: ReconstructSettings | None = None, *, resume: bool = False,
                overwrite: bool = False, overrides: dict | None = None, progress: bool = True,
                log=print) -> dict:
    """Reconstruct ``source`` into the folder ``out`` (see the module docstring).

    Args:
        source: a video file (any FFmpeg format), an image folder, one image or a glob;
            with ``resume`` it may be None (the one recorded in ``out``).
        out: the result folder: new or empty (or, with ``overwrite``, a previous result).
        settings: how to run (default :class:`ReconstructSettings`); with ``resume`` the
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


def _reconstruct(source, out: Path, settings: ReconstructSettings | None, *, resume: bool,
                 overwrite: bool, overrides: dict | None, progress: bool, log) -> dict:
    from gush3r.io.outputs import check_can_write
    from gush3r.stream import StreamingReconstructor
    from gush3r.stream.reconstruction import check_writable

    t_start = time.perf_counter()
    earlier_notes: list[str] = []
    meta: dict = {}
    if resume:
        source, settings, meta = _check_resumable(out, None if source is None else str(source))
        bad = sorted(set(overrides or {}) - set(RESUME_OVERRIDES))
        if bad:
            def options(names) -> str:
                return ", ".join("--" + k.replace("_", "-") for k in names)

            raise ValueError(f"--resume keeps the recorded settings; it can change only "
                             f"{options(RESUME_OVERRIDES)}, not {options(bad)}")
        settings = ReconstructSettings.from_dict({**asdict(settings), **(overrides or {})})
        earlier_notes = list(meta.get("notes") or [])
    elif source is None:
        raise ValueError("reconstruct: give the input video, image folder or glob")
    settings = _absolute(settings or ReconstructSettings())
    frames = open_source(source, settings)
    if resume:
        _check_same_input(out, str(source), frames, meta)
        check_can_write(out, what="the reconstruction")
    else:
        _check_input_outside(str(source), out)
        check_writable(out, overwrite=overwrite)
        check_can_write(out, estimate_bytes(frames, settings), what="the reconstruction")
    replacing = not resume and out.is_dir() and (out / "manifest.json").is_file()
    if earlier_notes:  # said by the run that made them
        notes = earlier_notes
    else:
        notes = _input_notes(frames, settings.size)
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
    timer.wrap(model.foundation, "step", "prior")
    prior = model.foundation
    if resume:
        stream = StreamingReconstructor.resume(out, prior, model.scene_decoder,
                                               model.human_decoder, model.config,
                                               model.body_model, save_every=settings.save_every,
                                               posed_ply=settings.posed_ply)
    else:
        stream = StreamingReconstructor(prior, model.scene_decoder, model.human_decoder,
                                        model.config, model.body_model, out=out,
                                        save_every=settings.save_every,
                                        posed_ply=settings.posed_ply, overwrite=overwrite)
    try:
        return _stream(stream, source, out, frames, settings, notes, meta, load_s, timer,
                       t_start, resume=resume, replacing=replacing, progress=progress, log=log)
    finally:
        timer.restore()
        stream.close()


def _stream(stream, source, out: Path, frames: FrameSource, settings: ReconstructSettings,
            notes: list[str], meta: dict, load_s: float, timer, t_start: float, *,
            resume: bool, replacing: bool, progress: bool, log) -> dict:
    from gush3r.data.video import TruncatedVideoWarning
    from gush3r.stream.reconstruction import read_manifest

    rec = stream.reconstruction
    if resume and rec.complete:
        summary = _own_summary(out, read_manifest(out))
        if summary is not None and summary.get("complete"):
            log(f"{out} is complete ({len(rec)} frames): nothing to resume")
            return summary
        log(f"{out}: the stream is complete ({len(rec)} frames); writing its outputs")
        timing = {"load_s": load_s, "stream_s": 0.0, "prior_s": 0.0, "frames_this_run": 0}
        return _write_outputs(stream, out, frames, settings, notes, timing, complete=True,
                              t_start=t_start, error=None, log=log, progress=progress)
    rec.meta = {"input": os.path.abspath(str(source)), "settings": asdict(settings),
                "fps": frames.fps, "notes": notes,
                "input_fingerprint": meta.get("input_fingerprint")
                or input_fingerprint(str(source), frames)}
    done_before = len(rec)
    bar = _bar(progress, frames.num_frames, "reconstruct", done_before)
    t_stream = time.perf_counter()

    def step_done(result) -> None:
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
        _write_outputs(stream, out, frames, settings, notes, timing, complete=False,
                       t_start=t_start, error=error, log=None)
        kept = (f"the {len(rec)} frames before it are saved in {out} (incomplete); "
                f"`gush3r reconstruct --resume --out {out}` continues from frame {len(rec)}")
        if isinstance(error, KeyboardInterrupt):
            log(f"interrupted: {kept}")
            raise error
        if isinstance(error, (ValueError, OSError)):
            raise ValueError(f"{error}; {kept} once that is fixed") from None
        raise error
    return _write_outputs(stream, out, frames, settings, notes, timing, complete=True,
                          t_start=t_start, error=None, log=log, progress=progress)


def _own_summary(out: Path, manifest: dict) -> dict | None:
    """``out``'s summary.json if it belongs to the reconstruction whose ``manifest`` is given
    (the same input and number of frames), else None (absent, unreadable, or another run's:
    our writers never leave one, a copy may)."""
    summary = _read_summary(out) or None
    meta = manifest.get("meta") or {}
    if summary is not None and (summary.get("frames") != manifest.get("frames") or
                                (summary.get("input") or {}).get("path") != meta.get("input")):
        return None
    return summary


def _read_summary(out: Path) -> dict:
    from gush3r.io.jsonfile import read_json

    p = out / "summary.json"
    try:
        return read_json(p) if p.is_file() else {}
    except ValueError:
        return {}


def _source_frames(frames: FrameSource, n: int):
    """The first ``n`` frames of ``frames`` (read again; a truncation was said by the first
    pass)."""
    from gush3r.data.video import TruncatedVideoWarning

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", TruncatedVideoWarning)
        for t, frame in enumerate(frames):
            if t >= n:
                return
            yield frame


def _network_image(stream, frame):
    """``frame`` as the network saw it: ``(H, W, 3)`` in [0, 1], CPU."""
    return stream.prior.prepare(frame).rgb01()[0].permute(1, 2, 0).cpu()


def _network_crop(stream, frames: FrameSource) -> dict | None:
    """How the network image is made from a source frame (from the first frame)."""
    from gush3r.data.video import TruncatedVideoWarning

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", TruncatedVideoWarning)
            first = next(iter(frames))
        prep = stream.prior.prepare(first)
    except (ValueError, OSError, StopIteration):
        return None
    (H0, W0), (Hr, Wr) = prep.source_size, prep.resized_size
    return {"source_size": [W0, H0], "resized_size": [Wr, Hr],
            "crop_box": list(prep.crop_box)}


def _people_stats(rec) -> dict:
    counts = [len(rec.frame(t).humans) for t in range(len(rec))]
    return {"tracks": len(rec.tracks), "max_per_frame": max(counts, default=0),
            "mean_per_frame": sum(counts) / max(len(counts), 1)}


def _write_outputs(stream, out: Path, frames: FrameSource, settings: ReconstructSettings,
                   notes: list[str], timing: dict, *, complete: bool, t_start: float,
                   error: BaseException | None, log, progress: bool = False) -> dict:
    """Everything beside the reconstruction: first a summary that lists every file about to
    be written (so they are gush3r's, :mod:`gush3r.io.outputs`) and says the outputs are
    being written, then the cameras and bodies, the frames and videos, the plausibility
    check, and the final summary; an interruption in between leaves ``complete: false``
    (``--resume`` writes them again)."""
    from gush3r.app.exports import cameras_json, transforms_json, write_body_tracks
    from gush3r.app.plausibility import check_plausibility, thumbnail
    from gush3r.app.videos import video_size, write_orbit_video, write_render_input_video
    from gush3r.io.image import save_image
    from gush3r.io.jsonfile import write_json

    rec = stream.reconstruction
    T = len(rec)
    fps = frames.fps / settings.every
    t0 = time.perf_counter()
    crop = _network_crop(stream, frames)
    size = None if crop is None else video_size(*crop["source_size"], settings.video_size)
    files = ["summary.json", "cameras.json", "transforms.json",
             *(f"humans/track_{tid}_bodies.npz" for tid in rec.tracks)]
    if complete:
        if settings.images:
            files += [f"images/frame_{t:06d}.jpg" for t in range(T)]
        if settings.videos:
            files += ["render_input.mp4", "orbit.mp4"]
    written: list[str] = []
    checks: dict = {}

    def summary(done: bool, err: str | None, outputs_s: float) -> dict:
        n_new = max(timing["frames_this_run"], 1)
        stream_s, prior_s = max(timing["stream_s"], 1e-9), timing["prior_s"]
        fps_block = ({"total": timing["frames_this_run"] / stream_s,
                      "prior": n_new / max(prior_s, 1e-9),
                      "decoders_and_map": n_new / max(stream_s - prior_s, 1e-9)}
                     if timing["frames_this_run"] else None)
        return {
            "format": SUMMARY_FORMAT, "complete": done, "error": err,
            "input": {"path": rec.meta.get("input"), "kind": frames.kind, "fps": frames.fps,
                      "width": frames.source_width, "height": frames.source_height,
                      "source_frames": frames.source_num_frames},
            "frames": T, "network_size": [rec.camera(0).width, rec.camera(0).height],
            "video_size": None if size is None else list(size),
            "fps": fps_block,
            "frames_this_run": timing["frames_this_run"],
            "seconds": {"model_load": timing["load_s"], "stream": timing["stream_s"],
                        "prior": prior_s, "outputs": outputs_s,
                        "total": time.perf_counter() - t_start},
            "scene_gaussians": rec.scene_gaussians().num, "people": _people_stats(rec),
            "settings": asdict(settings), "notes": notes,
            "warnings": checks.get("warnings", []),
            "plausibility": {k: v for k, v in checks.items() if k != "warnings"} or None,
            "versions": {"gush3r": __version__, "torch": torch.__version__,
                         "python": platform.python_version()},
            "threads": torch.get_num_threads(),
            "outputs": sorted({f.split("/")[0] for f in written} | {"manifest.json",
                                                                     "scene.ply"}),
            "files": files,
        }

    failed = None if complete else str(error) or type(error).__name__
    write_json(out / "summary.json", summary(False, failed or "the outputs are being written",
                                             0.0))
    write_json(out / "cameras.json", cameras_json(rec, every=settings.every, fps=frames.fps,
                                                  crop=crop))
    write_json(out / "transforms.json", transforms_json(rec))
    written += ["summary.json", "cameras.json", "transforms.json"]
    written += [str(p.relative_to(out)) for p in write_body_tracks(rec, out)]
    if not complete:
        result = summary(False, failed, 0.0)
        write_json(out / "summary.json", result)
        return result
    small: list = []  # the network images' thumbnails, for the plausibility check
    image_paths: list[str] = []
    bar = _bar(progress, T, "render_input.mp4" if settings.videos else "images")
    if settings.images:
        (out / "images").mkdir(exist_ok=True)

    def inputs():
        for t, frame in enumerate(_source_frames(frames, T)):
            net = _network_image(stream, frame)
            small.append(thumbnail(net))
            if settings.images:
                name = f"images/frame_{t:06d}.jpg"
                save_image(out / name, net)
                image_paths.append(name)
            if bar is not None and not settings.videos:
                bar.update(1)
            yield net if size is None else frame

    if settings.videos:
        write_render_input_video(rec, inputs(), out / "render_input.mp4", fps,
                                 progress=None if bar is None else lambda _: bar.update(1),
                                 crop=crop if size else None, size=size)
        written.append("render_input.mp4")
    else:
        for _ in inputs():
            pass
    if bar is not None:
        bar.close()
    if settings.images and len(image_paths) == T:
        written += image_paths
        write_json(out / "transforms.json", transforms_json(rec, image_paths))
    if settings.videos:
        n = settings.orbit_frames or max(T, 24)
        bar = _bar(progress, n, "orbit.mp4")
        write_orbit_video(rec, out / "orbit.mp4", max(fps, 1.0), n,
                          progress=None if bar is None else lambda _: bar.update(1),
                          crop=crop if size else None, size=size)
        if bar is not None:
            bar.close()
        written.append("orbit.mp4")
    checks.update(check_plausibility(rec, small, model_name=settings.model))
    result = summary(True, None, time.perf_counter() - t0)
    write_json(out / "summary.json", result)
    if log is not None:
        f = result["fps"]
        speed = ("no new frames this run" if f is None else
                 f"{f['total']:.2f} frames/s (prior {f['prior']:.2f}, decoders and map "
                 f"{f['decoders_and_map']:.2f})")
        log(f"gush3r reconstruct: {T} frames, {result['scene_gaussians']} scene Gaussians, "
            f"{len(rec.tracks)} people tracked; {speed} -> {out}")
        for w in result["warnings"]:
            log(f"warning: {w}")
        for name in ("scene.ply", "humans", "cameras.json", "transforms.json",
                     "render_input.mp4", "orbit.mp4", "summary.json"):
            if (out / name).exists():
                log(f"  {out / name}")
    return result


def result_state(out: Path) -> tuple[str, dict | None]:
    """What the folder ``out`` is, in words, as ``--resume`` sees it, and its summary when
    that belongs to the reconstruction (same input and frames; else None):
    ``"complete"``, ``"incomplete (...)"`` with what ``--resume`` would do."""
    from gush3r.stream.reconstruction import read_manifest

    m = read_manifest(out)
    meta = m.get("meta") or {}
    summary = _own_summary(out, m)
    resume = f"`gush3r reconstruct --resume --out {out}`"
    if not m.get("complete", True):
        return (f"incomplete (an interrupted or running stream; {resume} continues it)",
                summary)
    if "settings" in meta and (summary is None or not summary.get("complete")):
        return f"incomplete (the stream is complete, its outputs are not; {resume} writes " \
               "them)", summary
    return "complete", summary


def summary_line(summary: dict) -> str:
    """One line about a summary (for ``gush3r info``)."""
    f = summary.get("fps") or {}
    speed = f"at {f['total']:.2f} frames/s" if "total" in f else "(no speed: no new frames)"
    return (f"{summary.get('frames')} frames {speed}, "
            f"{summary.get('people', {}).get('tracks')} people, "
            f"{summary.get('scene_gaussians')} scene Gaussians"
            + ("" if summary.get("complete") else " (incomplete)"))


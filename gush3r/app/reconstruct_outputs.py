"""What ``gush3r reconstruct`` writes beside the reconstruction once the stream is done (or
stopped): ``summary.json`` (listing every file first, so they are gush3r's), the cameras and
bodies, the network's images, the videos and the plausibility check."""

from __future__ import annotations

import platform
import time
import warnings
from dataclasses import asdict
from pathlib import Path

import torch

from gush3r import __version__
from gush3r.app.reconstruct_settings import ReconstructConfig
from gush3r.app.reconstruct_state import SUMMARY_FORMAT
from gush3r.data.video import FrameSource
from gush3r.foundation.preprocess import NetworkCrop

__all__ = ["progress_bar", "write_outputs"]


def progress_bar(progress: bool, total: int | None, desc: str, initial: int = 0):
    if not progress:
        return None
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, desc=desc, unit="frame", dynamic_ncols=True,
                leave=desc == "reconstruct")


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


def _network_crop(stream, frames: FrameSource, seen: NetworkCrop | None = None
                  ) -> dict | None:
    """How the network image is made from a source frame (``cameras.json``'s
    ``network_crop``): the one the stream saw (``seen``, from a prior frame), else the first
    frame's, prepared for it (a resumed run that streamed no new frame)."""
    from gush3r.data.video import TruncatedVideoWarning

    if seen is not None:
        return seen.to_json()
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", TruncatedVideoWarning)
            first = next(iter(frames))
        return stream.prior.prepare(first).crop.to_json()
    except (ValueError, OSError, StopIteration):
        return None


def _map_stats(scene_map) -> dict:
    """The scene map's memory bound and what it dropped (summary.json's ``scene_map``)."""
    c = scene_map.config
    return {"voxel_size": c.voxel_size, "voxels": len(scene_map), "bytes": scene_map.nbytes(),
            "drop_unconfirmed_after": c.unconfirmed_after, "max_gaussians": c.max_voxels,
            "dropped_unconfirmed": scene_map.evicted["unconfirmed"],
            "dropped_by_cap": scene_map.evicted["cap"]}


def _people_stats(rec) -> dict:
    counts = [len(rec.frame(t).humans) for t in range(len(rec))]
    return {"tracks": len(rec.tracks), "max_per_frame": max(counts, default=0),
            "mean_per_frame": sum(counts) / max(len(counts), 1)}


def _camera_stats(stream, rec, settings: ReconstructConfig) -> dict:
    """summary.json's ``cameras``: the source asked for, frames per source (from the
    frames' records), and with the tracker its fallbacks (frame, reason), keyframes and cost
    (the stream's camera stage; after a resume, of every run so far)."""
    from gush3r.stream.cameras import CameraStageState

    by: dict[str, int] = {}
    for t in range(len(rec)):
        src = rec.frame(t).camera_source
        by[src] = by.get(src, 0) + 1
    state = getattr(stream, "prior_state", None)
    block = {"source": settings.cameras, "frames_by_source": by}
    if isinstance(state, CameraStageState):
        s = state.summary(settings.cameras)
        block.update({k: s[k] for k in ("fallbacks", "fallback_count", "keyframes",
                                        "tracker_ms_per_frame")})
    return block


def write_outputs(stream, out: Path, frames: FrameSource, settings: ReconstructConfig,
                   notes: list[str], timing: dict, *, complete: bool, t_start: float,
                   error: BaseException | None, log, progress: bool = False,
                   crop: NetworkCrop | None = None, extra: dict | None = None) -> dict:
    """Everything beside the reconstruction: first a summary that lists every file about to
    be written (so they are gush3r's, :mod:`gush3r.io.outputs`) and says the outputs are
    being written, then the cameras and bodies, the frames and videos, the plausibility
    check, and the final summary; an interruption in between leaves ``complete: false``
    (``--resume`` writes them again). ``crop``: how the stream's network images were made
    (a prior frame's; None: from the first frame). ``extra``: more summary blocks (the
    refinement's ``refine``)."""
    from gush3r.app.exports import cameras_json, transforms_json, write_body_tracks
    from gush3r.app.plausibility import check_plausibility, thumbnail
    from gush3r.app.videos import video_size, write_orbit_video, write_render_input_video
    from gush3r.io.image import save_image
    from gush3r.io.jsonfile import write_json

    rec = stream.reconstruction
    T = len(rec)
    fps = frames.fps / settings.every
    t0 = time.perf_counter()
    crop = _network_crop(stream, frames, crop)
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
            "scene_gaussians": rec.num_scene_gaussians, "scene_map": _map_stats(rec.scene_map),
            "refine": (extra or {}).get("refine"),
            "cameras": _camera_stats(stream, rec, settings),
            "people": _people_stats(rec),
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
    bar = progress_bar(progress, T, "render_input.mp4" if settings.videos else "images")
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
        bar = progress_bar(progress, n, "orbit.mp4")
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

"""Is a finished reconstruction plausible? Cheap checks run at the end of a stream.

A model run outside what it was trained on (the shipped ``tiny`` model on real footage) can
return a result that looks complete but is not: cameras that hardly move while the real camera
pans and dollies, people tracked in an empty room. These checks compare the reconstruction
with the frames' own pixels and with itself, and return one-line warnings (and the numbers
they rest on) for ``summary.json`` and the terminal. They never change the result.

* **Cameras vs image motion.** For frame pairs ``(t, t + stride)`` (stride: a quarter of the
  stream, :func:`default_stride`) the motion of the image content is measured from the frames
  alone (:func:`image_motion`): grayscale thumbnails, long side :data:`IMAGE_SIZE` px,
  band-passed (exposure and shading drop out); per cell of an 8 px grid, the shift that best
  matches the cell in the other frame (block matching up to :data:`SEARCH_PX`, sub-pixel);
  the pair's motion is a low quantile (:data:`CELL_QUANTILE`) over the textured cells, so it
  is high only where most of the image moves (the camera moved), not where people walk in
  front of a still camera. The cameras of the pair move the image by at most about ``f (angle
  + distance / depth)`` px at the same size (:func:`camera_flow`). A pair whose image moved
  (>= :data:`IMAGE_MOVED_PX`) while its cameras account for less than
  :data:`EXPLAINED_RATIO` of it is *unexplained*; when at least :data:`UNEXPLAINED_FRACTION`
  of the pairs are, the camera poses are said to be likely wrong.
* **Short tracks.** People tracks seen in only a few frames (:func:`track_lifetimes`,
  :func:`short_track_limit`) are usually false detections or broken identities.

The thresholds were chosen on the generated test sequences (static, pan, orbit and handheld
cameras with people walking; ``tests/test_plausibility.py`` holds synthetic cases): with their
true cameras the cameras account for at least 0.8 of every moved pair's motion (3x the
threshold), static cameras measure 0 px (also with noise, flicker and JPEG), and with still
cameras every pan and orbit is flagged; so are the shipped ``tiny`` model's own cameras on
them (they turn 0.1 to 0.2 deg where the true ones turn 9 to 42), and on its static ones not.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from functools import lru_cache
from typing import Any

import numpy as np

__all__ = ["CELL_QUANTILE", "EXPLAINED_RATIO", "IMAGE_MOVED_PX", "IMAGE_SIZE",
           "REAL_VIDEO_HINT", "UNEXPLAINED_FRACTION", "camera_extent", "camera_flow",
           "camera_motion", "cell_motion", "check_plausibility", "default_stride",
           "image_motion", "plausibility_warnings", "scene_depth", "short_track_limit",
           "thumbnail", "track_lifetimes"]

#: long side, in pixels, of the images the image motion is measured on
IMAGE_SIZE = 64
#: side of a grid cell, pixels at IMAGE_SIZE
CELL_PX = 8
#: the images are band-passed: blurred by BLUR_SIGMA minus blurred by LOW_SIGMA (pixels at
#: IMAGE_SIZE)
BLUR_SIGMA, LOW_SIGMA = 0.7, 6.0
#: an image whose band-passed RMS is below this (grey levels in [0, 1]) is flat: not measured
FLAT_RMS = 0.002
#: block matching: shifts up to this (pixels at IMAGE_SIZE)
SEARCH_PX = 6
#: a cell is textured when its band-passed energy is at least this fraction of the image's
TEXTURE_MIN = 0.1
#: a cell moved when its best shift leaves less than this fraction of its change at zero shift
MATCH_GAIN = 0.5
#: ... or when its change at zero shift is at least this fraction of unrelated content's and
#: no shift explains it (it moved beyond SEARCH_PX)
CHANGED = 0.5
MIN_TEXTURED_CELLS = 4
#: the pair's image motion: this quantile over the textured cells (0.25: three quarters of the
#: image must move, so a person walking in front of a still camera does not count)
CELL_QUANTILE = 0.25
#: a pair's image moved when its motion is at least this (pixels at IMAGE_SIZE: 1 px is about
#: 1 deg of pan for a 60 deg field of view)
IMAGE_MOVED_PX = 1.0
#: a moved pair is explained when the cameras predict at least this fraction of its motion
EXPLAINED_RATIO = 0.25
#: the camera warning is given when at least this fraction of the pairs is unexplained
UNEXPLAINED_FRACTION = 0.25
#: ... and at least this many pairs are
MIN_UNEXPLAINED_PAIRS = 3
#: image pairs measured at most (evenly spread over the stream)
MAX_PAIRS = 48
#: scene depth (metres) used when the reconstruction has no scene; measured depths are
#: clamped to [DEPTH_MIN, DEPTH_MAX] (a wrong, too-near scene must not excuse a still camera)
DEFAULT_DEPTH = 3.0
DEPTH_MIN, DEPTH_MAX = 0.5, 50.0

REAL_VIDEO_HINT = (
    "the shipped 'tiny' model is trained on synthetic sequences only: for real footage use "
    "the released Human3R weights (human3r_672S.pth, 672B, 672L or 896L from "
    "huggingface.co/faneggg/human3r, `gush3r convert` them) with --body smplx --smplx "
    "SMPLX_NEUTRAL.npz and decoders trained on that prior (--decoders); README, 'Real videos'")


# -------------------------------------------------------------------------------- cameras
def _poses(rec) -> np.ndarray:
    """``(T, 4, 4)`` float64 c2w of every frame."""
    return np.stack([rec.camera(t).c2w.detach().cpu().double().numpy().reshape(4, 4)
                     for t in range(len(rec))]) if len(rec) else np.zeros((0, 4, 4))


def _rotation_deg(Ra: np.ndarray, Rb: np.ndarray) -> np.ndarray:
    """Angles (deg) of the relative rotations ``Ra^T Rb``, ``(N, 3, 3)`` each -> ``(N,)``."""
    tr = np.einsum("nji,nji->n", Ra, Rb)  # trace(Ra^T Rb)
    return np.degrees(np.arccos(np.clip((tr - 1.0) / 2.0, -1.0, 1.0)))


def camera_motion(rec, stride: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """How the cameras move between frames ``t`` and ``t + stride``.

    Args:
        rec: a :class:`~gush3r.stream.Reconstruction` (``len(rec)`` = T frames, ``rec.camera
            (t).c2w`` (4, 4)).
        stride: frames between the two cameras of a pair (>= 1).

    Returns:
        ``rotation_deg (T - stride,)``, the angle of the relative rotation, and ``translation
        (T - stride,)``, the distance between the camera centres (the reconstruction's units,
        metres); empty when ``T <= stride``.
    """
    if stride < 1:
        raise ValueError(f"camera_motion: stride must be >= 1, got {stride}")
    P = _poses(rec)
    if len(P) <= stride:
        return np.zeros(0), np.zeros(0)
    a, b = P[:-stride], P[stride:]
    return (_rotation_deg(a[:, :3, :3], b[:, :3, :3]),
            np.linalg.norm(b[:, :3, 3] - a[:, :3, 3], axis=-1))


def camera_extent(rec) -> tuple[float, float]:
    """The largest rotation (deg) and distance (metres) of any camera from the first one."""
    P = _poses(rec)
    if len(P) < 2:
        return 0.0, 0.0
    first = np.broadcast_to(P[0], P.shape)
    return (float(_rotation_deg(first[:, :3, :3], P[:, :3, :3]).max()),
            float(np.linalg.norm(P[:, :3, 3] - P[0, :3, 3], axis=-1).max()))


def scene_depth(rec) -> float | None:
    """Median depth (metres) of the scene's Gaussians in the first camera, None without a
    scene in front of it."""
    if not len(rec):
        return None
    means = rec.scene_gaussians().means.detach()
    if means.shape[0] == 0:
        return None
    if means.shape[0] > 200_000:
        means = means[:: means.shape[0] // 200_000 + 1]
    P = rec.camera(0).c2w.detach().cpu().double().numpy()
    x = means.cpu().double().numpy()
    z = (x - P[:3, 3]) @ P[:3, 2]  # world -> camera 0's z
    z = z[z > 0.01]
    return float(np.median(z)) if z.size else None


def camera_flow(rec, stride: int = 1, *, depth: float = DEFAULT_DEPTH,
                width_px: float = IMAGE_SIZE) -> np.ndarray:
    """About the most the cameras of pairs ``(t, t + stride)`` move the image, in pixels of an
    image ``width_px`` wide, for a scene ``depth`` metres away: ``fx / width * width_px *
    (angle + distance / depth)`` (a turn about the view axis, a move along it or an orbit
    about the scene move it less). ``(T - stride,)``."""
    rot, trans = camera_motion(rec, stride)
    if rot.size == 0:
        return rot
    f = np.array([float(c.K[0, 0]) / c.width * width_px
                  for c in (rec.camera(t) for t in range(len(rot)))])
    return f * (np.radians(rot) + trans / max(depth, 1e-6))


# --------------------------------------------------------------------------------- images
@lru_cache(maxsize=32)
def _area_matrix(n_in: int, n_out: int) -> np.ndarray:
    """``(n_out, n_in)``: area averaging from ``n_in`` samples to ``n_out`` (exact overlaps)."""
    edges = np.arange(n_out + 1) * (n_in / n_out)
    lo, hi = edges[:-1, None], edges[1:, None]
    i = np.arange(n_in)[None]
    overlap = np.clip(np.minimum(hi, i + 1) - np.maximum(lo, i), 0, None)
    return (overlap / overlap.sum(1, keepdims=True)).astype(np.float32)


@lru_cache(maxsize=32)
def _blur_matrix(n: int, sigma: float) -> np.ndarray:
    """``(n, n)``: a Gaussian blur of ``n`` samples, borders reflected (weights renormalised
    where the kernel is wider than the signal)."""
    r = max(1, math.ceil(3 * sigma))
    k = np.exp(-0.5 * (np.arange(-r, r + 1) / sigma) ** 2)
    m = np.zeros((n, n))
    for i in range(n):
        j = i + np.arange(-r, r + 1)
        j = np.abs(j)                                  # reflect at 0 ...
        j = np.where(j > n - 1, 2 * (n - 1) - j, j)    # ... and at n - 1
        j = np.clip(j, 0, n - 1)
        np.add.at(m[i], j, k)
    return (m / m.sum(1, keepdims=True)).astype(np.float32)


def thumbnail(image, size: int = IMAGE_SIZE) -> np.ndarray:
    """``(H, W, 3)`` in [0, 1] (numpy or torch) -> ``(h, w)`` float32 grayscale with long side
    ``size`` (area averaging; never enlarged): what :func:`image_motion` measures, 12 KB a
    frame at 64 px; collect these while the frames stream by instead of keeping the frames."""
    x = image.detach().cpu().float().numpy() if hasattr(image, "detach") else \
        np.asarray(image, dtype=np.float32)
    if x.ndim == 2:
        g = x
    elif x.ndim == 3 and x.shape[-1] == 3:
        g = x @ np.array([0.299, 0.587, 0.114], dtype=np.float32)
    else:
        raise ValueError(f"a frame must be (H, W, 3) RGB or (H, W) grey, got {x.shape}")
    H, W = g.shape
    s = size / max(H, W)
    if s < 1:
        h, w = max(1, round(H * s)), max(1, round(W * s))
        g = _area_matrix(H, h) @ (g @ _area_matrix(W, w).T)
    return np.ascontiguousarray(g, dtype=np.float32)


def _band(image, size: int) -> tuple[np.ndarray, float]:
    """A frame (see :func:`thumbnail`) -> its thumbnail band-passed (blur BLUR_SIGMA minus
    blur LOW_SIGMA: exposure and shading drop out) and scaled to unit RMS ``(h, w)``; and the
    RMS before scaling."""
    g = thumbnail(image, size)
    h, w = g.shape
    band = (_blur_matrix(h, BLUR_SIGMA) @ (g @ _blur_matrix(w, BLUR_SIGMA).T)
            - _blur_matrix(h, LOW_SIGMA) @ (g @ _blur_matrix(w, LOW_SIGMA).T))
    rms = float(np.sqrt(np.mean(band ** 2)))
    return band / max(rms, 1e-12), rms


def _cell_view(a: np.ndarray, ny: int, nx: int) -> np.ndarray:
    """``(..., h, w)`` -> ``(..., ny * nx, CELL_PX ** 2)``: the centred grid of cells."""
    h, w = a.shape[-2:]
    y0, x0 = (h - ny * CELL_PX) // 2, (w - nx * CELL_PX) // 2
    a = a[..., y0:y0 + ny * CELL_PX, x0:x0 + nx * CELL_PX]
    a = a.reshape(*a.shape[:-2], ny, CELL_PX, nx, CELL_PX)
    return np.swapaxes(a, -3, -2).reshape(*a.shape[:-4], ny * nx, CELL_PX * CELL_PX)


def _shifts() -> np.ndarray:
    r = np.arange(-SEARCH_PX, SEARCH_PX + 1)
    return np.stack(np.meshgrid(r, r, indexing="ij"), -1).reshape(-1, 2)  # (S, 2) dy, dx


def cell_motion(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per cell of the grid, how far the content of band-passed ``a (h, w)`` moved in ``b``
    (block matching over shifts up to SEARCH_PX, sub-pixel refined; SEARCH_PX where the cell
    changed and no shift explains it) and whether the cell has texture to tell: ``(n,)``
    float64 pixels, ``(n,)`` bool."""
    h, w = a.shape
    ny, nx = h // CELL_PX, w // CELL_PX
    if ny == 0 or nx == 0:
        return np.zeros(0), np.zeros(0, dtype=bool)
    R = SEARCH_PX
    bp = np.pad(b, R, constant_values=np.nan)
    sh = _shifts()
    moved = np.stack([bp[R + dy:R + dy + h, R + dx:R + dx + w] for dy, dx in sh])
    err = (moved - a) ** 2                                        # (S, h, w), NaN outside
    valid = _cell_view(np.isfinite(err), ny, nx).mean(-1)         # (S, n)
    e = _cell_view(np.nan_to_num(err, nan=0.0), ny, nx).sum(-1) / np.maximum(
        valid * CELL_PX * CELL_PX, 1.0)
    e = np.where(valid >= 0.5, e, np.inf)                         # (S, n)
    zero = int(np.flatnonzero((sh == 0).all(-1))[0])
    e0 = e[zero]
    dist2 = (sh ** 2).sum(-1).astype(np.float64)
    cost = e + 1e-3 * e0[None] * dist2[:, None]                   # ties go to the smaller shift
    best = cost.argmin(0)
    n = np.arange(e.shape[1])
    eb = e[best, n]
    # sub-pixel: a parabola through the neighbours along each axis
    side = 2 * R + 1
    iy, ix = best // side, best % side
    frac = []
    for i, step in ((iy, side), (ix, 1)):
        lo = np.where(i > 0, e[np.clip(best - step, 0, None), n], np.inf)
        hi = np.where(i < 2 * R, e[np.clip(best + step, None, len(sh) - 1), n], np.inf)
        den = lo - 2 * eb + hi
        ok = np.isfinite(den) & (den > 0)
        frac.append(np.clip(np.where(ok, 0.5 * (lo - hi) / np.where(ok, den, 1.0), 0.0),
                            -0.5, 0.5))
    vec = sh[best].astype(np.float64) + np.stack(frac, -1)
    mag = np.hypot(vec[:, 0], vec[:, 1])
    ca, cb = _cell_view(a, ny, nx), _cell_view(b, ny, nx)
    energy = 0.5 * ((ca ** 2).mean(-1) + (cb ** 2).mean(-1))     # e0 of unrelated content: 2x
    textured = energy >= TEXTURE_MIN
    matched = (best != zero) & (eb < MATCH_GAIN * e0)
    unmatched = (eb >= MATCH_GAIN * e0) & (e0 >= CHANGED * 2 * energy)
    out = np.where(matched, mag, 0.0)
    out = np.where(unmatched, float(R), out)
    return out, textured


def _pair_motion(a: np.ndarray, b: np.ndarray) -> float:
    m, textured = cell_motion(a, b)
    if textured.sum() < MIN_TEXTURED_CELLS:
        return math.nan
    return float(np.quantile(m[textured], CELL_QUANTILE))


def image_motion(images: Iterable, stride: int = 1, *, size: int = IMAGE_SIZE,
                 max_pairs: int | None = None) -> np.ndarray:
    """The apparent motion of the image content between frames ``t`` and ``t + stride``,
    measured from the frames alone (see the module docstring).

    Args:
        images: T frames ``(H, W, 3)`` float in [0, 1] (numpy arrays or torch tensors, any
            size; all of one size), or their :func:`thumbnail` ``(h, w)``.
        stride: frames between the two images of a pair (>= 1).
        size: long side (pixels) the frames are reduced to.
        max_pairs: measure at most this many pairs, evenly spread (the others NaN).

    Returns:
        ``(T - stride,)`` float64, pixels at ``size``: 0 when most of the image is still,
        the shift of the content otherwise (at most SEARCH_PX); NaN for a pair not measured
        or without texture enough to measure.
    """
    if stride < 1:
        raise ValueError(f"image_motion: stride must be >= 1, got {stride}")
    frames = [thumbnail(im, size) for im in images]
    if len({f.shape for f in frames}) > 1:
        raise ValueError("image_motion: the images differ in size")
    n = max(len(frames) - stride, 0)
    out = np.full(n, np.nan)
    pick = range(n) if max_pairs is None or n <= max_pairs else \
        np.unique(np.linspace(0, n - 1, max_pairs).round().astype(int))
    band: dict[int, tuple[np.ndarray, float]] = {}
    for t in pick:
        for i in (t, t + stride):
            if i not in band:
                band[i] = _band(frames[i], size)
        (a, ra), (b, rb) = band[t], band[t + stride]
        if min(ra, rb) >= FLAT_RMS:
            out[t] = _pair_motion(a, b)
    return out


def default_stride(num_frames: int) -> int:
    """Frames between the two images of a pair: a quarter of the stream (at least 1), long
    enough for a moving camera to move the image by pixels while a still one stays put."""
    return max(1, num_frames // 4)


# --------------------------------------------------------------------------------- people
def track_lifetimes(rec) -> dict[int, int]:
    """Per track id, the number of frames it is seen in (``rec.frame(t).humans``)."""
    seen: dict[int, int] = {}
    for t in range(len(rec)):
        for h in rec.frame(t).humans:
            seen[int(h.track_id)] = seen.get(int(h.track_id), 0) + 1
    return dict(sorted(seen.items()))


def short_track_limit(num_frames: int) -> int:
    """A track seen in fewer frames than this is short: 5% of the stream, 3 to 10 frames."""
    return int(min(10, max(3, math.ceil(0.05 * num_frames))))


# ---------------------------------------------------------------------------------- check
def _stats(x: np.ndarray) -> dict[str, float | None]:
    x = x[np.isfinite(x)]
    if not x.size:
        return {"median": None, "max": None}
    return {"median": round(float(np.median(x)), 3), "max": round(float(x.max()), 3)}


def check_plausibility(rec, images: Iterable, *, model_name: str = "tiny",
                       stride: int | None = None, depth: float | None = None) -> dict[str, Any]:
    """Check a finished reconstruction against its frames and itself (module docstring).

    Args:
        rec: the :class:`~gush3r.stream.Reconstruction` (T frames; cameras ``rec.camera(t)``
            with ``K (3, 3)``, ``c2w (4, 4)``; people ``rec.frame(t).humans``).
        images: the T frames as the network saw them, ``(H, W, 3)`` float in [0, 1] (numpy or
            torch), or their :func:`thumbnail` ``(h, w)`` (what to keep while streaming: the
            same field of view as the cameras, any size).
        model_name: the model (``--model``); ``"tiny"`` adds :data:`REAL_VIDEO_HINT` after any
            warning.
        stride: frames between the two frames of a pair (default :func:`default_stride`).
        depth: the scene's depth in metres, which turns the cameras' translation into image
            motion (default: :func:`scene_depth`, clamped to [DEPTH_MIN, DEPTH_MAX];
            :data:`DEFAULT_DEPTH` without a scene).

    Returns:
        A JSON-ready dict: ``warnings``, one-line strings (empty when nothing looks wrong);
        ``cameras``, the camera check's numbers (``max_rotation_deg`` and
        ``max_translation_m`` from the first camera; per pair ``image_motion_px`` and
        ``camera_motion_px``, median and max, pixels at the thumbnail's size; how many pairs
        were measured, moved, unexplained); ``tracks``, the track check's (frames each track
        is seen in, the short limit, the short tracks).
    """
    T = len(rec)
    stride = default_stride(T) if stride is None else int(stride)
    thumbs = [thumbnail(im) for im in images]
    if len(thumbs) != T:
        raise ValueError(f"check_plausibility: {len(thumbs)} images for {T} frames")
    warnings: list[str] = []

    # -- cameras vs image motion
    if depth is None:
        d = scene_depth(rec)
        depth = DEFAULT_DEPTH if d is None else min(max(d, DEPTH_MIN), DEPTH_MAX)
    img = image_motion(thumbs, stride, max_pairs=MAX_PAIRS)
    width_px = thumbs[0].shape[1] if thumbs else IMAGE_SIZE
    cam = camera_flow(rec, stride, depth=depth, width_px=width_px)
    measured = np.isfinite(img)
    moved = measured & (img >= IMAGE_MOVED_PX)
    unexplained = moved & (cam < EXPLAINED_RATIO * np.where(measured, img, 0.0))
    rot_max, trans_max = camera_extent(rec)
    n_pairs, n_un = int(measured.sum()), int(unexplained.sum())
    cameras = {
        "max_rotation_deg": round(rot_max, 3), "max_translation_m": round(trans_max, 4),
        "stride": stride, "image_width_px": int(width_px), "scene_depth_m": round(depth, 3),
        "image_motion_px": _stats(img), "camera_motion_px": _stats(cam[measured]),
        "pairs": n_pairs, "pairs_moved": int(moved.sum()), "pairs_unexplained": n_un,
    }
    if n_un >= MIN_UNEXPLAINED_PAIRS and n_un >= UNEXPLAINED_FRACTION * n_pairs:
        im, cm = float(np.median(img[unexplained])), float(np.median(cam[unexplained]))
        warnings.append(
            f"the cameras turn at most {rot_max:.1f} deg and move at most "
            f"{100 * trans_max:.0f} cm from the first over {T} frames, while the image "
            f"content moves by about {im:.1f} px (of {width_px}) between frames {stride} "
            f"apart in {n_un} of {n_pairs} frame pairs, of which the cameras account for "
            f"{cm:.2f} px: the camera poses are likely wrong (the real camera moves, unless "
            f"most of the scene itself does)")

    # -- tracks
    life = track_lifetimes(rec)
    limit = short_track_limit(T)
    short = [t for t, n in life.items() if n < limit]
    tracks = {"frames_seen": {str(k): v for k, v in life.items()}, "short_limit": limit,
              "short": short}
    if T >= 2 * limit and short and (len(short) >= 2 or 4 * len(short) >= len(life)):
        shown = ", ".join(f"{t} ({life[t]})" for t in short[:6]) + \
            (", ..." if len(short) > 6 else "")
        warnings.append(
            f"{len(short)} of {len(life)} people tracks are seen in fewer than {limit} of "
            f"{T} frames (track (frames): {shown}): likely false detections or broken "
            f"identities")

    if warnings and model_name == "tiny":
        warnings.append(REAL_VIDEO_HINT)
    return {"warnings": warnings, "cameras": cameras, "tracks": tracks}


def plausibility_warnings(rec, images: Iterable, *, model_name: str = "tiny") -> list[str]:
    """The warnings of :func:`check_plausibility` alone."""
    return check_plausibility(rec, images, model_name=model_name)["warnings"]

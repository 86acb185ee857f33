"""Lens distortion augmentation: synthetic pinhole frames seen through a real lens.

Renders are perfect pinholes; phones and action cameras are not. A :class:`Lens` is the
radial part of the Brown-Conrady model on normalised image coordinates ``x = (X/Z, Y/Z)``:

    ``x_d = x (1 + k1 r^2 + k2 r^4)``, ``r = |x|``,

with ``k1 < 0`` the barrel distortion of wide lenses and ``k1 > 0`` a pincushion.
:func:`lens_warp` builds the distorted image of a pinhole frame ``(K, H, W)``: a frame of the
same size whose pinhole part ``K_out`` has its focal length scaled so that every pixel of the
distorted frame sees a point the render covers (no black border, as a real camera has none),
and the source pixel each distorted pixel samples. The image is resampled bilinearly, the
depth and instance masks at the nearest source pixel (no depth or id is invented).

Unlike :mod:`gush3r.data.augment`, this moves pixels, so the targets move with them: a
pixel's 3D point is its depth times its *undistorted* ray (:func:`pixel_rays`), and a
person's head lands at ``K_out`` applied to its distorted position (:func:`project`).
Camera poses and camera-frame bodies do not change.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

__all__ = ["Lens", "LensAugment", "LensWarp", "corner_radius", "distort", "draw_lens",
           "fit_lens", "lens_warp", "pixel_rays", "project", "undistort"]


@dataclass(frozen=True)
class Lens:
    """Radial distortion coefficients (``Lens()`` is the pinhole)."""

    k1: float = 0.0
    k2: float = 0.0

    @property
    def identity(self) -> bool:
        return self.k1 == 0.0 and self.k2 == 0.0

    def monotonic_to(self, r_max: float) -> bool:
        """Whether ``r (1 + k1 r^2 + k2 r^4)`` rises on ``[0, r_max]`` (so each distorted
        radius has one undistorted radius)."""
        r2 = np.linspace(0.0, float(r_max) ** 2, 257)
        return bool(np.all(1.0 + 3.0 * self.k1 * r2 + 5.0 * self.k2 * r2 ** 2 > 0.05))


@dataclass(frozen=True)
class LensAugment:
    """The ranges a :class:`Lens` is drawn from.

    Attributes:
        p: probability that a clip's lens is distorted at all.
        k1: ``(low, high)`` range of ``k1`` (barrel below 0).
        k2: ``(low, high)`` range of ``k2``.
    """

    p: float = 0.5
    k1: tuple[float, float] = (-0.3, 0.1)
    k2: tuple[float, float] = (-0.02, 0.08)

    def __post_init__(self) -> None:
        if not 0.0 <= self.p <= 1.0:
            raise ValueError(f"LensAugment.p = {self.p}: must be in [0, 1]")
        for name in ("k1", "k2"):
            lo, hi = getattr(self, name)
            if lo > hi:
                raise ValueError(f"LensAugment.{name} = {getattr(self, name)}: low > high")

    def scaled(self, strength: float) -> LensAugment:
        """The ranges times ``strength`` in [0, 1] (0: the pinhole only)."""
        s = float(strength)
        if not 0.0 <= s <= 1.0:
            raise ValueError(f"lens strength {strength}: must be in [0, 1]")
        return LensAugment(p=self.p, k1=(self.k1[0] * s, self.k1[1] * s),
                           k2=(self.k2[0] * s, self.k2[1] * s))


def draw_lens(rng: np.random.Generator, aug: LensAugment) -> Lens:
    """A lens drawn from ``aug`` (the pinhole with probability ``1 - aug.p``)."""
    if rng.uniform() >= aug.p:
        return Lens()
    return Lens(float(rng.uniform(*aug.k1)), float(rng.uniform(*aug.k2)))


def corner_radius(K: np.ndarray, width: int, height: int) -> float:
    """The largest normalised radius of a ``width x height`` frame's corners under ``K``."""
    K = np.asarray(K, np.float64)
    corners = np.array([[0.0, 0.0], [width, 0.0], [0.0, height], [width, height]])
    return float(np.linalg.norm((corners - K[:2, 2]) / np.diag(K)[:2], axis=-1).max())


def fit_lens(lens: Lens, r_max: float) -> Lens:
    """``lens`` halved until it is monotonic out to ``r_max`` (the pinhole if 8 halvings do
    not make it so)."""
    for _ in range(8):
        if lens.monotonic_to(r_max):
            return lens
        lens = Lens(lens.k1 / 2, lens.k2 / 2)
    return lens if lens.monotonic_to(r_max) else Lens()


def distort(xy: np.ndarray, lens: Lens) -> np.ndarray:
    """``(..., 2)`` undistorted normalised coordinates -> distorted ones."""
    xy = np.asarray(xy, np.float64)
    r2 = (xy ** 2).sum(-1, keepdims=True)
    return xy * (1.0 + lens.k1 * r2 + lens.k2 * r2 ** 2)


def undistort(xy_d: np.ndarray, lens: Lens, iterations: int = 30) -> np.ndarray:
    """``(..., 2)`` distorted normalised coordinates -> undistorted ones (Newton's method on
    the radius; exact to float64 rounding where the lens is monotonic). A distorted radius the
    lens never reaches (beyond its fold) gives NaN."""
    xy_d = np.asarray(xy_d, np.float64)
    if lens.identity:
        return xy_d.copy()
    rd = np.sqrt((xy_d ** 2).sum(-1, keepdims=True))
    r = rd.copy()
    with np.errstate(over="ignore", invalid="ignore"):
        for _ in range(iterations):
            r2 = r * r
            f = r * (1.0 + lens.k1 * r2 + lens.k2 * r2 * r2) - rd
            df = 1.0 + 3.0 * lens.k1 * r2 + 5.0 * lens.k2 * r2 * r2
            r = np.maximum(r - f / np.maximum(df, 1e-6), 0.0)
        r2 = r * r
        miss = np.abs(r * (1.0 + lens.k1 * r2 + lens.k2 * r2 * r2) - rd) > 1e-9 * (1 + rd)
        r = np.where(miss | (df <= 0) | ~np.isfinite(r), np.nan, r)
        scale = np.where(rd > 1e-12, r / np.maximum(rd, 1e-300), 1.0)
    return xy_d * scale


def project(points: np.ndarray, K: np.ndarray, lens: Lens) -> np.ndarray:
    """``(N, 3)`` camera-frame points -> ``(N, 2)`` pixels of the distorted image with
    pinhole part ``K (3, 3)`` (pixel centres at +0.5, as :func:`pixel_rays`)."""
    p = np.asarray(points, np.float64)
    return _pixels(distort(p[:, :2] / p[:, 2:3], lens), np.asarray(K, np.float64))


def _normalised(uv: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pixels ``uv (..., 2)`` -> normalised coordinates under the pinhole ``K``."""
    return np.stack(((uv[..., 0] - K[0, 2]) / K[0, 0], (uv[..., 1] - K[1, 2]) / K[1, 1]), -1)


def _pixels(xy: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Normalised coordinates ``xy (..., 2)`` -> pixels under the pinhole ``K``."""
    return np.stack((K[0, 0] * xy[..., 0] + K[0, 2], K[1, 1] * xy[..., 1] + K[1, 2]), -1)


def pixel_rays(K: np.ndarray, width: int, height: int, lens: Lens) -> np.ndarray:
    """``(H, W, 2)`` undistorted normalised coordinates of each pixel centre of a distorted
    image with pinhole part ``K``: a pixel's 3D point is ``depth * (x, y, 1)``."""
    K = np.asarray(K, np.float64)
    v, u = np.meshgrid(np.arange(height) + 0.5, np.arange(width) + 0.5, indexing="ij")
    return undistort(_normalised(np.stack((u, v), -1), K), lens)


@dataclass(frozen=True)
class LensWarp:
    """How a pinhole frame becomes its distorted view (:func:`lens_warp`).

    Attributes:
        lens: the distortion.
        K_out: ``(3, 3)`` the distorted frame's pinhole part.
        map_x, map_y: ``(H, W)`` float32 source coordinates (OpenCV's ``remap`` convention:
            integer = pixel centre) of each distorted pixel.
    """

    lens: Lens
    K_out: np.ndarray
    map_x: np.ndarray
    map_y: np.ndarray

    def image(self, rgb: np.ndarray) -> np.ndarray:
        """``(H, W, C)`` float image -> its distorted view (bilinear)."""
        return cv2.remap(np.ascontiguousarray(rgb, np.float32), self.map_x, self.map_y,
                         cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)

    def nearest(self, values: np.ndarray) -> np.ndarray:
        """``(H, W)`` map (depth, ids, validity) -> its distorted view at the nearest source
        pixel."""
        a = np.asarray(values)
        src = a.astype(np.float32) if a.dtype != np.float32 else a
        if a.dtype.kind in "iub" and np.abs(a).max(initial=0) >= 2 ** 24:
            raise ValueError("LensWarp.nearest: integer values beyond float32's exact range")
        out = cv2.remap(np.ascontiguousarray(src), self.map_x, self.map_y, cv2.INTER_NEAREST,
                        borderMode=cv2.BORDER_REPLICATE)
        return out.astype(a.dtype) if a.dtype != np.float32 else out


def _source_pixels(K: np.ndarray, K_out: np.ndarray, uv: np.ndarray, lens: Lens) -> np.ndarray:
    """Distorted pixels ``uv (..., 2)`` (centres at +0.5) -> the source pinhole pixels they
    see (same convention)."""
    return _pixels(undistort(_normalised(uv, K_out), lens), K)


def lens_warp(K: np.ndarray, width: int, height: int, lens: Lens) -> LensWarp:
    """The distorted view of a ``width x height`` pinhole frame with intrinsics ``K``: its
    focal length scaled (by bisection on the frame's border pixels) so that every distorted
    pixel centre samples inside the source's outermost pixel centres (the pinhole: ``K``
    and the identity maps)."""
    K = np.asarray(K, np.float64)
    if lens.identity:
        v, u = np.meshgrid(np.arange(height, dtype=np.float32),
                           np.arange(width, dtype=np.float32), indexing="ij")
        return LensWarp(lens, K.copy(), u, v)
    r_max = corner_radius(K, width, height)
    if not lens.monotonic_to(r_max):
        raise ValueError(f"lens {lens}: not monotonic across the frame (normalised radius "
                         f"{r_max:.2f}); weaken it with fit_lens")
    t = np.linspace(0.0, 1.0, 65)
    xs, ys = 0.5 + t * (width - 1), 0.5 + t * (height - 1)  # the border's pixel centres
    border = np.concatenate([np.stack((xs, np.full_like(t, 0.5)), -1),
                             np.stack((xs, np.full_like(t, height - 0.5)), -1),
                             np.stack((np.full_like(t, 0.5), ys), -1),
                             np.stack((np.full_like(t, width - 0.5), ys), -1)])

    def K_at(s: float) -> np.ndarray:
        k = K.copy()
        k[0, 0] *= s
        k[1, 1] *= s
        return k

    def fits(s: float) -> bool:
        src = _source_pixels(K, K_at(s), border, lens)
        return bool((src[:, 0] >= 0.5 - 1e-9).all() and (src[:, 0] <= width - 0.5 + 1e-9).all()
                    and (src[:, 1] >= 0.5 - 1e-9).all()
                    and (src[:, 1] <= height - 0.5 + 1e-9).all())

    lo, hi = 0.25, 4.0
    if not fits(hi):
        raise ValueError(f"lens {lens}: no zoom makes the distorted frame fit the render")
    for _ in range(50):
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if fits(mid) else (mid, hi)
    K_out = K_at(hi)
    src = _pixels(pixel_rays(K_out, width, height, lens), K)
    return LensWarp(lens, K_out, (src[..., 0] - 0.5).astype(np.float32),
                    (src[..., 1] - 0.5).astype(np.float32))

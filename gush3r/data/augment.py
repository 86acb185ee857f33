"""Photometric augmentation: synthetic frames made to look more like a camera's.

Procedural renders are noise-free, sharp, perfectly exposed and white-balanced; real footage is
none of these. :class:`PhotoAugment` holds the ranges of a camera's departures from the ideal,
:func:`draw_look` draws one :class:`Look` from them (a clip keeps one look: a camera does not
change its white balance every frame), and :func:`apply_look` applies it to a frame, in the
order a camera pipeline would:

1. exposure (``2 ** stops``) and white balance (per-channel gains, green fixed), in linear
   light (sRGB decoded and encoded again);
2. vignetting: ``1 - v r^2`` with ``r`` the distance to the centre over the half-diagonal;
3. optical blur (Gaussian, ``blur_sigma`` pixels) and motion blur (a line of ``motion_px``
   pixels at ``motion_angle``);
4. sensor noise: Gaussian with variance ``read^2 + shot * x`` (x the linear intensity), drawn
   per frame;
5. a tone change (``x ** gamma`` on the encoded values), clipping to [0, 1];
6. JPEG compression at ``jpeg_quality`` (OpenCV's encoder).

Only the image changes: every target (depth, masks, bodies) stays the truth, since none of
this moves a pixel.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

import cv2
import numpy as np

__all__ = ["Look", "PhotoAugment", "apply_look", "draw_look", "srgb_to_linear", "linear_to_srgb"]


@dataclass(frozen=True)
class PhotoAugment:
    """The ranges a :class:`Look` is drawn from (each effect on with probability ``p``).

    Attributes:
        p: probability of each effect (drawn independently per clip).
        exposure_stops: exposure change drawn in ``[-x, x]`` stops.
        white_balance: red and blue gains drawn in ``[1 - x, 1 + x]`` (green 1).
        vignette: strength drawn in ``[0, x]``.
        blur_sigma: optical blur drawn in ``[0, x]`` pixels.
        motion_px: motion-blur length drawn in ``[0, x]`` pixels.
        read_noise: noise standard deviation drawn in ``[0, x]`` (linear intensity).
        shot_noise: signal-dependent noise variance per unit intensity, in ``[0, x]``.
        gamma: tone exponent drawn in ``[1 - x, 1 + x]``.
        jpeg_quality: the lowest JPEG quality drawn (up to 95).
    """

    p: float = 0.5
    exposure_stops: float = 1.0
    white_balance: float = 0.15
    vignette: float = 0.4
    blur_sigma: float = 1.2
    motion_px: float = 6.0
    read_noise: float = 0.012
    shot_noise: float = 0.004
    gamma: float = 0.25
    jpeg_quality: int = 30

    def __post_init__(self) -> None:
        if not 0.0 <= self.p <= 1.0:
            raise ValueError(f"PhotoAugment.p = {self.p}: must be in [0, 1]")
        for f in fields(self):
            if f.name != "p" and getattr(self, f.name) < 0:
                raise ValueError(f"PhotoAugment.{f.name} = {getattr(self, f.name)}: must be "
                                 ">= 0")
        if self.white_balance >= 1 or self.gamma >= 1:
            raise ValueError("PhotoAugment.white_balance and gamma must be < 1 (gains and "
                             "exponents stay positive)")
        if not 1 <= self.jpeg_quality <= 95:
            raise ValueError(f"PhotoAugment.jpeg_quality = {self.jpeg_quality}: must be in "
                             "[1, 95]")

    def scaled(self, strength: float) -> PhotoAugment:
        """The ranges times ``strength`` in [0, 1] (JPEG quality moved toward 95)."""
        s = float(strength)
        if not 0.0 <= s <= 1.0:
            raise ValueError(f"augmentation strength {strength}: must be in [0, 1]")
        q = round(95 - s * (95 - self.jpeg_quality))
        return replace(self, exposure_stops=self.exposure_stops * s,
                       white_balance=self.white_balance * s, vignette=self.vignette * s,
                       blur_sigma=self.blur_sigma * s, motion_px=self.motion_px * s,
                       read_noise=self.read_noise * s, shot_noise=self.shot_noise * s,
                       gamma=self.gamma * s, jpeg_quality=q)


@dataclass(frozen=True)
class Look:
    """One camera's departures (see the module docstring); the identity look changes nothing:
    ``Look()``. ``noise_seed`` seeds the per-frame noise with the frame's index."""

    exposure_stops: float = 0.0
    gains: tuple[float, float, float] = (1.0, 1.0, 1.0)
    vignette: float = 0.0
    blur_sigma: float = 0.0
    motion_px: float = 0.0
    motion_angle: float = 0.0
    read_noise: float = 0.0
    shot_noise: float = 0.0
    gamma: float = 1.0
    jpeg_quality: int | None = None
    noise_seed: int = 0


def draw_look(rng: np.random.Generator, aug: PhotoAugment) -> Look:
    """A look drawn from ``aug``'s ranges, each effect on with probability ``aug.p``."""
    def on() -> bool:
        return bool(rng.uniform() < aug.p)

    stops = float(rng.uniform(-1, 1)) * aug.exposure_stops if on() else 0.0
    gains = (1.0, 1.0, 1.0)
    if on():
        r, b = rng.uniform(1 - aug.white_balance, 1 + aug.white_balance, size=2)
        gains = (float(r), 1.0, float(b))
    vig = float(rng.uniform(0, aug.vignette)) if on() else 0.0
    blur = float(rng.uniform(0, aug.blur_sigma)) if on() else 0.0
    motion = float(rng.uniform(0, aug.motion_px)) if on() else 0.0
    angle = float(rng.uniform(0, math.pi)) if motion > 0 else 0.0
    read, shot = (float(rng.uniform(0, aug.read_noise)), float(rng.uniform(0, aug.shot_noise))
                  ) if on() else (0.0, 0.0)
    gamma = float(rng.uniform(1 - aug.gamma, 1 + aug.gamma)) if on() else 1.0
    jpeg = int(rng.integers(aug.jpeg_quality, 96)) if on() else None
    return Look(stops, gains, vig, blur, motion, angle, read, shot, gamma, jpeg,
                int(rng.integers(2**31)))


def srgb_to_linear(x: np.ndarray) -> np.ndarray:
    """The sRGB transfer function's inverse (values in [0, 1])."""
    x = np.asarray(x)
    return np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4)


def linear_to_srgb(x: np.ndarray) -> np.ndarray:
    """The sRGB transfer function (values in [0, 1])."""
    x = np.clip(np.asarray(x), 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * x ** (1 / 2.4) - 0.055)


def _motion_kernel(length: float, angle: float) -> np.ndarray:
    n = max(int(math.ceil(length)) | 1, 3)
    k = np.zeros((n, n), np.float32)
    c = n // 2
    steps = max(4 * n, 8)
    for s in np.linspace(-length / 2, length / 2, steps):
        x, y = c + s * math.cos(angle), c + s * math.sin(angle)
        k[int(round(y)), int(round(x))] += 1.0
    return k / k.sum()


def apply_look(rgb: np.ndarray, look: Look, frame: int = 0) -> np.ndarray:
    """``rgb`` ``(H, W, 3)`` float in [0, 1] seen through ``look`` (frame ``frame`` of the
    clip draws its own noise); returns ``(H, W, 3)`` float32 in [0, 1]."""
    x = np.asarray(rgb, dtype=np.float32)
    if x.ndim != 3 or x.shape[2] != 3:
        raise ValueError(f"apply_look: expected an (H, W, 3) image, got shape {x.shape}")
    if look == Look(noise_seed=look.noise_seed):
        return x.copy()
    H, W = x.shape[:2]
    lin = srgb_to_linear(x.astype(np.float64))
    lin = lin * (2.0 ** look.exposure_stops) * np.asarray(look.gains)
    if look.vignette > 0:
        yy, xx = np.mgrid[0:H, 0:W]
        r2 = (((xx - (W - 1) / 2) ** 2 + (yy - (H - 1) / 2) ** 2)
              / (((W - 1) / 2) ** 2 + ((H - 1) / 2) ** 2))
        lin = lin * (1.0 - look.vignette * r2)[..., None]
    lin = lin.astype(np.float32)
    if look.blur_sigma > 0.05:
        lin = cv2.GaussianBlur(lin, (0, 0), look.blur_sigma, borderType=cv2.BORDER_REFLECT)
    if look.motion_px >= 1.0:
        lin = cv2.filter2D(lin, -1, _motion_kernel(look.motion_px, look.motion_angle),
                           borderType=cv2.BORDER_REFLECT)
    if look.read_noise > 0 or look.shot_noise > 0:
        rng = np.random.default_rng([look.noise_seed, int(frame)])
        var = look.read_noise ** 2 + look.shot_noise * np.clip(lin, 0, None)
        lin = lin + rng.standard_normal(lin.shape).astype(np.float32) * np.sqrt(var)
    out = linear_to_srgb(lin.astype(np.float64)) ** look.gamma
    out = np.clip(out, 0.0, 1.0).astype(np.float32)
    if look.jpeg_quality is not None:
        u8 = np.round(out * 255).astype(np.uint8)
        ok, buf = cv2.imencode(".jpg", u8[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY,
                                                        int(look.jpeg_quality)])
        if not ok:  # pragma: no cover - OpenCV's encoder does not fail on a valid image
            raise RuntimeError("apply_look: the JPEG encoder failed")
        out = cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1].astype(np.float32) / 255.0
    return np.ascontiguousarray(out)

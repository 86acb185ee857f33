"""Procedural solid textures, evaluated at 3D texture coordinates (no UVs).

A :class:`Texture` maps points ``(N, 3)`` (a surface's texture coordinates: world positions
for the static scene, canonical body positions for people, so patterns stick to the cloth)
to linear RGB albedo ``(N, 3)`` in ``[0, 1]``. Kinds:

- ``solid``: one colour;
- ``checker``: 3D checkerboard of cell size ``scale``;
- ``stripes``: bands across ``axis`` of period ``scale`` and duty cycle ``duty``;
- ``noise``: fractal value noise (``octaves`` of trilinear lattice noise, hashed per texture)
  at feature size ``scale``, mixing two colours;
- ``wood``: rings around ``axis`` through ``origin`` with ring spacing ``scale``, perturbed
  by value noise;
- ``gradient``: linear blend along ``axis`` over ``[offset, offset + scale]``;
- ``leaves``: a solid "dead leaves" texture, the classic model of natural images' statistics
  (sharp occlusion edges, a power spectrum near ``1/f^2``, scale invariance): a Voronoi
  mosaic at ``scale`` with balls of random radius at ``octaves`` scales from ``scale`` down
  by halves lying on it, finer on coarser, each cell or ball a random mix of the two colours
  and a brightness of its own (:func:`dead_leaves`).

Every texture also multiplies a little fine noise (``grain``, per 2.5 cm cell) into its
colour. All sampling
is drawn from a caller-provided ``numpy.random.Generator`` (:func:`random_texture`).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

__all__ = ["KINDS", "PROCEDURAL_KINDS", "Texture", "dead_leaves", "naturalised",
           "random_texture", "value_noise"]

KINDS = ("solid", "checker", "stripes", "noise", "wood", "gradient", "leaves")
#: the kinds :func:`random_texture` draws from by default (leaves come in by
#: :func:`naturalised`, so the procedural sequences' draws stay as they were)
PROCEDURAL_KINDS = KINDS[:6]


def _hash3(ix: np.ndarray, iy: np.ndarray, iz: np.ndarray, salt: int) -> np.ndarray:
    """Integer lattice points -> pseudo-random floats in ``[0, 1)`` (a 32-bit integer hash)."""
    h = (ix.astype(np.uint32) * np.uint32(73856093)) ^ (iy.astype(np.uint32) * np.uint32(
        19349663)) ^ (iz.astype(np.uint32) * np.uint32(83492791)) ^ np.uint32(salt)
    h ^= h >> np.uint32(16)
    h *= np.uint32(0x7FEB352D)
    h ^= h >> np.uint32(15)
    h *= np.uint32(0x846CA68B)
    h ^= h >> np.uint32(16)
    return (h >> np.uint32(8)).astype(np.float32) * np.float32(1.0 / (1 << 24))


def value_noise(p: np.ndarray, salt: int, octaves: int = 1) -> np.ndarray:
    """Fractal value noise in ``[0, 1]`` at points ``p (N, 3)`` (lattice spacing 1, each
    octave half the size and amplitude of the previous one)."""
    p = np.asarray(p, np.float32)
    total = np.zeros(p.shape[0], np.float32)
    norm = 0.0
    amp, freq = 1.0, 1.0
    with np.errstate(over="ignore"):
        for o in range(octaves):
            q = p * np.float32(freq)
            i = np.floor(q)
            f = q - i
            f = f * f * (3.0 - 2.0 * f)
            i = i.astype(np.int64)
            x0, y0, z0 = i[:, 0], i[:, 1], i[:, 2]
            s = salt + 1013 * o
            acc = np.zeros(p.shape[0], np.float32)
            for dx in (0, 1):
                wx = f[:, 0] if dx else 1.0 - f[:, 0]
                for dy in (0, 1):
                    wy = f[:, 1] if dy else 1.0 - f[:, 1]
                    for dz in (0, 1):
                        wz = f[:, 2] if dz else 1.0 - f[:, 2]
                        acc += wx * wy * wz * _hash3(x0 + dx, y0 + dy, z0 + dz, s)
            total += np.float32(amp) * acc
            norm += amp
            amp *= 0.5
            freq *= 2.0
    return total / np.float32(norm)


def dead_leaves(p: np.ndarray, salt: int, levels: int = 3, cover: float = 0.45
                ) -> tuple[np.ndarray, np.ndarray]:
    """The dead-leaves model at points ``p (N, 3)`` (coarsest cell side 1): at each of
    ``levels`` scales (cells halving), a cell holds a ball with probability ``cover``
    (centre uniform in the cell, radius 0.25-0.5 of its side); a point takes the finest
    ball over it, else the value of its cell of a Voronoi mosaic of side 1. Returns
    ``(N,)`` mix weights and ``(N,)`` brightness factors, both per ball (or mosaic cell),
    in ``[0, 1]``."""
    p = np.asarray(p, np.float32)
    with np.errstate(over="ignore"):
        # the ground: cells of the nearest of the 8 closest random sites (a Voronoi mosaic)
        base = np.floor(p - 0.5).astype(np.int64)
        near = np.full(p.shape[0], np.inf, np.float32)
        w, b = np.zeros(p.shape[0], np.float32), np.zeros(p.shape[0], np.float32)
        for d in np.ndindex(2, 2, 2):
            j = base + np.array(d)
            site = j + np.stack([_hash3(j[:, 0], j[:, 1], j[:, 2], salt + t)
                                 for t in range(3)], -1)
            dist = np.linalg.norm(p - site, axis=1)
            closer = dist < near
            near = np.where(closer, dist, near)
            w = np.where(closer, _hash3(j[:, 0], j[:, 1], j[:, 2], salt + 11), w)
            b = np.where(closer, _hash3(j[:, 0], j[:, 1], j[:, 2], salt + 12), b)
        for k in range(levels):
            q = p * np.float32(2.0 ** k)
            s = salt + 7919 * (k + 1)
            base = np.floor(q - 0.5).astype(np.int64)  # a ball that reaches q has its
            best = np.full(p.shape[0], -1.0, np.float32)  # centre in one of these 8 cells
            wk, bk = np.zeros_like(w), np.zeros_like(b)
            for d in np.ndindex(2, 2, 2):
                j = base + np.array(d)
                h = [_hash3(j[:, 0], j[:, 1], j[:, 2], s + t) for t in range(7)]
                centre = j + np.stack(h[:3], -1)
                hit = ((np.linalg.norm(q - centre, axis=1) < 0.25 + 0.25 * h[3])
                       & (h[4] < cover) & (h[5] > best))
                best = np.where(hit, h[5], best)
                wk, bk = np.where(hit, h[6], wk), np.where(hit, h[0], bk)
            on = best >= 0
            w, b = np.where(on, wk, w), np.where(on, bk, b)
    return w, b


@dataclass(frozen=True)
class Texture:
    """One procedural texture; see the module docstring for the kinds and parameters."""

    kind: str
    color_a: tuple[float, float, float]
    color_b: tuple[float, float, float] = (0.0, 0.0, 0.0)
    scale: float = 1.0
    axis: tuple[float, float, float] = (1.0, 0.0, 0.0)
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0)
    duty: float = 0.5
    octaves: int = 2
    offset: float = 0.0
    grain: float = 0.06
    salt: int = 0

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"Texture.kind must be one of {KINDS}, got {self.kind!r}")

    def __call__(self, p: np.ndarray) -> np.ndarray:
        """``(N, 3)`` albedo at texture coordinates ``p (N, 3)``."""
        p = np.asarray(p, np.float32)
        a = np.asarray(self.color_a, np.float32)
        b = np.asarray(self.color_b, np.float32)
        axis = np.asarray(self.axis, np.float32)
        s = np.float32(self.scale)
        if self.kind == "solid":
            w = np.zeros(p.shape[0], np.float32)
        elif self.kind == "checker":
            # A tiny offset keeps axis-aligned faces off the cell boundaries.
            c = np.floor(p / s + np.float32(1e-3)).astype(np.int64).sum(axis=1)
            w = (c & 1).astype(np.float32)
        elif self.kind == "stripes":
            t = (p @ axis) / s
            w = ((t - np.floor(t)) < self.duty).astype(np.float32)
        elif self.kind == "noise":
            w = value_noise(p / s, self.salt, self.octaves)
            w = np.clip((w - 0.5) * 1.8 + 0.5, 0.0, 1.0)
        elif self.kind == "wood":
            q = p - np.asarray(self.origin, np.float32)
            radial = q - np.outer(q @ axis, axis)
            r = np.linalg.norm(radial, axis=1)
            turb = value_noise(p * np.float32(3.0 / s), self.salt, 2)
            t = r / s + 0.8 * turb
            w = 0.5 + 0.5 * np.sin(np.float32(2 * np.pi) * t)
            w = w**3
        elif self.kind == "leaves":
            w, bright = dead_leaves(p / s, self.salt, self.octaves)
        else:  # gradient
            w = np.clip(((p @ axis) - np.float32(self.offset)) / s, 0.0, 1.0)
        rgb = a + w[:, None] * (b - a)
        if self.kind == "leaves":  # each leaf its own brightness, 0.55-1.45 of the mix
            rgb = rgb * (0.55 + 0.9 * bright[:, None])
        if self.grain > 0:  # fine grain: one hash per 2.5 cm cell
            cell = np.floor(p * np.float32(40.0)).astype(np.int64)
            g = _hash3(cell[:, 0], cell[:, 1], cell[:, 2], self.salt + 7)
            rgb = rgb * (1.0 + np.float32(self.grain) * (g[:, None] - 0.5) * 2.0)
        return np.clip(rgb, 0.0, 1.0).astype(np.float32)


def _colour(rng: np.random.Generator, sat=(0.1, 0.7), val=(0.25, 0.9)) -> tuple:
    """A random colour from hue, saturation and value ranges (HSV -> RGB)."""
    h = rng.uniform(0.0, 1.0)
    s = sat[0] + (sat[1] - sat[0]) * rng.uniform() ** 1.7  # mostly muted colours
    v = rng.uniform(*val)
    k = (np.array([5.0, 3.0, 1.0]) + h * 6.0) % 6.0
    rgb = v - v * s * np.clip(np.minimum(k, 4.0 - k), 0.0, 1.0)
    return tuple(float(x) for x in rgb)


def _near(rng: np.random.Generator, c: tuple, spread: float) -> tuple:
    return tuple(float(np.clip(x + rng.uniform(-spread, spread), 0.02, 0.98)) for x in c)


def random_texture(rng: np.random.Generator, *, kinds: tuple[str, ...] = PROCEDURAL_KINDS,
                   size: float = 1.0, colour: tuple | None = None,
                   contrast: float = 0.35) -> Texture:
    """A random texture of one of ``kinds`` with features about ``size`` metres."""
    kind = str(rng.choice(list(kinds)))
    a = colour if colour is not None else _colour(rng)
    b = _near(rng, a, contrast) if rng.uniform() < 0.6 else _colour(rng)
    axis = rng.normal(size=3)
    if rng.uniform() < 0.7:  # mostly axis-aligned patterns
        axis = np.eye(3)[rng.integers(3)]
    axis = axis / np.linalg.norm(axis)
    salt = int(rng.integers(0, 2**31 - 1))
    scale = float(size * rng.uniform(0.5, 1.5))
    return Texture(kind=kind, color_a=a, color_b=b, scale=scale,
                   axis=tuple(float(x) for x in axis),
                   origin=tuple(float(x) for x in rng.uniform(-2.0, 2.0, size=3)),
                   duty=float(rng.uniform(0.2, 0.6)), octaves=int(rng.integers(1, 4)),
                   offset=float(rng.uniform(-1.0, 1.0)), grain=float(rng.uniform(0.0, 0.12)),
                   salt=salt)


def naturalised(rng: np.random.Generator, texture: Texture, p: float = 0.5) -> Texture:
    """``texture`` turned, with probability ``p``, into dead leaves of its own colours at
    its own scale (a second colour drawn if it had one colour), else itself."""
    if rng.uniform() >= p:
        return texture
    b = texture.color_b if texture.kind != "solid" else _near(rng, texture.color_a, 0.4)
    return replace(texture, kind="leaves", color_b=b, octaves=int(rng.integers(2, 4)),
                   salt=int(rng.integers(0, 2**31 - 1)))

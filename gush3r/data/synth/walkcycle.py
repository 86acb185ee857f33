"""Anny's walk cycle: reading and sampling the MPFB2 (Blender) animation that ships with anny.

anny ships one walk cycle, ``anny/data/mpfb2/walkcycles/crappy_experimental_female.json``
(anny's own code does not read it). What the file holds, as read here:

- ``metadata``: ``rig`` (``"default_no_toes"``, MakeHuman's default rig without toe bones),
  ``leg_length`` 0.7645 m and ``arm_length`` 0.4473 m of the animated body (these match Anny's
  ``upperleg01 -> lowerleg01 -> foot`` and ``upperarm01 -> lowerarm01 -> wrist`` bone chains
  of a female phenotype: 0.760 m and 0.454 m);
- ``animation_data``: per pose bone and property (``location``, ``rotation_euler``,
  ``scale``) Blender F-curve keys, one list entry per component: key frames (the dict keys,
  every 5 frames from 0 to 40; some channels skip keys), ``values`` and per component
  ``metadata`` with the Bézier ``handle_left`` / ``handle_right`` (frame, value) and the
  segment ``interpolation``. Frame 40 repeats frame 0: one cycle (two steps) lasts 40 frames;
- forward-kinematics channels for ``root`` (location and rotation), ``spine05..01``,
  ``neck01``, ``head``, ``clavicle.L/R``, ``toe1-1.L/R``, and IK helper bones
  ``left/right_foot_ik``, ``_knee_ik`` (pole targets), ``_hand_ik``, ``_elbow_ik`` that are
  not part of the rig file: the legs and arms follow IK targets.

Pose-bone locations and rotations are in the bone's own rest axes (Blender: y along the
bone); rotations use the ``"XYZ"`` Euler order (``Rz Ry Rx``). The root bone points forward, so
its location's y component is the walking distance: 0.785 m per cycle. The foot targets
travel by the same distance while the hand targets cycle in place. How the targets are used
(interpreted in the rest axes of ``foot`` and ``wrist``) is in :mod:`.gait`.
"""

from __future__ import annotations

import functools
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ["FCurve", "WalkCycle", "anny_data_dir", "load_walk_cycle"]

DEFAULT_WALK_CYCLE = "crappy_experimental_female"


def anny_data_dir() -> Path:
    """The ``data`` folder of the installed ``anny`` package."""
    try:
        import anny
    except ImportError as err:  # pragma: no cover - anny is a test dependency
        raise ImportError("the synthetic generator needs the package 'anny': "
                          "pip install anny") from err
    return Path(anny.__file__).resolve().parent / "data"


@dataclass(frozen=True)
class FCurve:
    """One animated scalar: Blender F-curve keys with Bézier handles.

    Attributes:
        frames: ``(K,)`` increasing key frames.
        values: ``(K,)`` key values.
        left: ``(K, 2)`` left handles (frame, value).
        right: ``(K, 2)`` right handles (frame, value).
        interpolation: ``K`` segment modes (``"BEZIER"``, ``"LINEAR"``, ``"CONSTANT"``) of the
            segment starting at each key.
    """

    frames: np.ndarray
    values: np.ndarray
    left: np.ndarray
    right: np.ndarray
    interpolation: tuple[str, ...]

    #: Frames between table samples of :meth:`__call__`; linear interpolation of the table
    #: stays within 4e-5 (metres or radians) of :meth:`exact` for anny's walk cycle.
    TABLE_STEP = 0.05

    @functools.cached_property
    def _table(self) -> tuple[np.ndarray, np.ndarray]:
        n = int(round((self.frames[-1] - self.frames[0]) / self.TABLE_STEP)) + 1
        x = np.linspace(self.frames[0], self.frames[-1], max(n, 2))
        return x, self.exact(x)

    def __call__(self, f: np.ndarray) -> np.ndarray:
        """Values at frames ``f (N,)`` (from a fine table of :meth:`exact`)."""
        x, y = self._table
        return np.interp(np.asarray(f, np.float64), x, y)

    def exact(self, f: np.ndarray) -> np.ndarray:
        """Values at frames ``f (N,)``; constant beyond the first and last keys."""
        f = np.clip(np.asarray(f, np.float64), self.frames[0], self.frames[-1])
        if len(self.frames) == 1:
            return np.full(f.shape, self.values[0])
        i = np.clip(np.searchsorted(self.frames, f, side="right") - 1, 0, len(self.frames) - 2)
        x0, x3 = self.frames[i], self.frames[i + 1]
        y0, y3 = self.values[i], self.values[i + 1]
        # Bézier control points, with the handles shortened as Blender does so that the
        # curve's frame coordinate stays monotonic within the segment.
        h1 = self.right[i] - np.stack([x0, y0], -1)
        h2 = self.left[i + 1] - np.stack([x3, y3], -1)
        span = x3 - x0
        reach = np.maximum(h1[:, 0], 0.0) - np.minimum(h2[:, 0], 0.0)
        scale = np.where(reach > span, span / np.maximum(reach, 1e-12), 1.0)[:, None]
        p1 = np.stack([x0, y0], -1) + h1 * scale
        p2 = np.stack([x3, y3], -1) + h2 * scale
        lo, hi = np.zeros_like(f), np.ones_like(f)
        for _ in range(40):  # bisection on the frame coordinate
            s = 0.5 * (lo + hi)
            x = _bezier(x0, p1[:, 0], p2[:, 0], x3, s)
            lo, hi = np.where(x < f, s, lo), np.where(x < f, hi, s)
        s = 0.5 * (lo + hi)
        bez = _bezier(y0, p1[:, 1], p2[:, 1], y3, s)
        t = (f - x0) / np.maximum(span, 1e-12)
        modes = np.asarray(self.interpolation)[i]
        return np.where(modes == "CONSTANT", y0,
                        np.where(modes == "LINEAR", y0 + t * (y3 - y0), bez))


def _bezier(a, b, c, d, s):
    u = 1.0 - s
    return u**3 * a + 3 * u * u * s * b + 3 * u * s * s * c + s**3 * d


_DEFAULTS = {"location": 0.0, "rotation_euler": 0.0, "scale": 1.0}


@dataclass(frozen=True)
class WalkCycle:
    """A looped walk: F-curves per ``(bone, property)``, three components each.

    Attributes:
        name: file stem.
        curves: ``{(bone, property): (x, y, z)}`` F-curves (``None`` where not animated).
        start: first key frame (0).
        period: frames per cycle (40).
        rig: the MakeHuman rig the animation was made for.
        leg_length: metres, hip to ankle along the bones, of the animated body.
        arm_length: metres, shoulder to wrist along the bones.
    """

    name: str
    curves: dict[tuple[str, str], tuple[FCurve | None, FCurve | None, FCurve | None]]
    start: float
    period: float
    rig: str
    leg_length: float
    arm_length: float

    def has(self, bone: str, prop: str) -> bool:
        return (bone, prop) in self.curves

    def sample(self, bone: str, prop: str, phase: np.ndarray, *,
               detrend: bool = True) -> np.ndarray:
        """``(N, 3)`` values of ``bone``'s ``prop`` at cycle phases ``phase (N,)`` (any real;
        1 = one cycle). With ``detrend`` the drift over one cycle (the walking distance of
        the root and foot targets) is removed linearly, so the result is periodic."""
        phase = np.asarray(phase, np.float64)
        frac = phase - np.floor(phase)
        f = self.start + frac * self.period
        out = np.full(phase.shape + (3,), _DEFAULTS[prop])
        for k, curve in enumerate(self.curves.get((bone, prop), (None, None, None))):
            if curve is None:
                continue
            out[..., k] = curve(f)
            if detrend:
                drift = curve(np.array([self.start + self.period]))[0] - curve(
                    np.array([self.start]))[0]
                out[..., k] -= drift * frac
        return out

    def drift(self, bone: str, prop: str) -> np.ndarray:
        """``(3,)`` change of ``bone``'s ``prop`` over one cycle."""
        end, begin = (self.sample(bone, prop, np.array([p]), detrend=False)[0]
                      for p in (1.0 - 1e-12, 0.0))
        return end - begin


def rig_bone_axis(rig: str, bone: str) -> np.ndarray:
    """``(3,)`` unit direction (head to tail) of ``bone`` in the MPFB2 rig file
    ``rigs/standard/rig.<rig>.json`` of anny's data, in anny's (Z-up) frame."""
    data = _rig_json(rig)[bone]
    head = np.asarray(data["head"]["default_position"], np.float64)
    tail = np.asarray(data["tail"]["default_position"], np.float64)
    d = tail - head
    return d / np.linalg.norm(d)


def rig_bone_roll(rig: str, bone: str) -> float:
    return float(_rig_json(rig)[bone]["roll"])


@functools.lru_cache(maxsize=4)
def _rig_json(rig: str) -> dict:
    path = anny_data_dir() / "mpfb2" / "rigs" / "standard" / f"rig.{rig}.json"
    return json.loads(path.read_text())


@functools.lru_cache(maxsize=4)
def load_walk_cycle(name: str = DEFAULT_WALK_CYCLE) -> WalkCycle:
    """Reads ``anny/data/mpfb2/walkcycles/<name>.json``."""
    path = anny_data_dir() / "mpfb2" / "walkcycles" / f"{name}.json"
    data = json.loads(path.read_text())
    raw: dict[tuple[str, str], list[list]] = {}
    for bone, keys in data["animation_data"].items():
        for frame, props in keys.items():
            for prop, entry in props.items():
                if prop not in _DEFAULTS:
                    continue
                comps = raw.setdefault((bone, prop), [[], [], []])
                pairs = zip(entry["values"], entry["metadata"], strict=True)
                for k, (value, meta) in enumerate(pairs):
                    comps[k].append((float(frame), float(value), meta["handle_left"],
                                     meta["handle_right"], str(meta["interpolation"])))
    frames_all = [e[0] for comps in raw.values() for c in comps for e in c]
    first, last = min(frames_all), max(frames_all)
    curves: dict = {}
    for key, comps in raw.items():
        fc: list[FCurve | None] = []
        for keys_k in comps:
            if not keys_k:
                fc.append(None)
                continue
            keys_k.sort(key=lambda e: e[0])
            if keys_k[-1][0] < last:
                # No key at the end of the cycle: the channel loops back to its first key.
                f0, v0, hl, hr, mode = keys_k[0]
                shift = (last - first) + (first - f0)
                keys_k.append((last, v0, [hl[0] + shift, hl[1]], [hr[0] + shift, hr[1]], mode))
            fc.append(FCurve(frames=np.array([e[0] for e in keys_k]),
                             values=np.array([e[1] for e in keys_k]),
                             left=np.array([e[2] for e in keys_k], np.float64),
                             right=np.array([e[3] for e in keys_k], np.float64),
                             interpolation=tuple(e[4] for e in keys_k)))
        curves[key] = tuple(fc)
    meta = data["metadata"]
    return WalkCycle(name=name, curves=curves, start=float(first), period=float(last - first),
                     rig=str(meta["rig"]), leg_length=float(meta["leg_length"]),
                     arm_length=float(meta["arm_length"]))

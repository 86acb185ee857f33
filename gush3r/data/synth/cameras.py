"""Camera paths: static, panning, orbiting, hand-held drift and walking forward.

Cameras are pinhole, OpenCV axes (x right, y down, z forward), square pixels, the principal
point at the image centre, pixel centres at ``+0.5``; the horizontal field of view is drawn in
50-75 degrees (a 24-36 mm lens on a full-frame sensor). Paths are in the scene frame (Y-up) as
camera-to-world ``c2w (T, 4, 4)``; the generator re-expresses them relative to frame 0.

Placement: in a room, 0.4-1.2 m from a random wall, 1.2-1.9 m high, looking across the room
(yaw within 25 degrees of the wall's normal) and 5-20 degrees down; in an open set, near the
edge of the walking area looking across it. Paths:

- ``static``: fixed;
- ``pan``: the yaw swings by up to 8-25 degrees (a sinusoid of period 4-10 s);
- ``orbit``: the camera circles a point 2.5-4.5 m ahead by 15-50 degrees over the sequence,
  looking at it;
- ``handheld``: fixed, plus smooth drift of 2-5 cm and 0.5-2 degrees (also added, weaker, to
  half of the panning, orbiting and walking paths);
- ``walk``: moving forward at 0.4-1.0 m/s with a 1 cm bob at step rate, stopping short of
  walls and obstacles.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from gush3r.data.synth.motion import Stage, smooth_signal
from gush3r.data.synth.scene import StaticScene

__all__ = ["CAMERA_KINDS", "CameraTrack", "intrinsics", "look_c2w", "random_camera"]

CAMERA_KINDS = ("static", "pan", "orbit", "handheld", "walk")
FOV_RANGE_DEG = (50.0, 75.0)


@dataclass
class CameraTrack:
    """Attributes: ``kind``; ``K (3, 3)``; ``c2w (T, 4, 4)`` (scene frame); ``fov_x_deg``;
    ``stage``, the floor region seen at the start."""

    kind: str
    K: np.ndarray
    c2w: np.ndarray
    fov_x_deg: float
    stage: Stage


def intrinsics(fov_x_deg: float, width: int, height: int) -> np.ndarray:
    """``(3, 3)``: ``fx = fy = (W / 2) / tan(fov_x / 2)``, ``(cx, cy) = (W / 2, H / 2)``."""
    f = 0.5 * width / math.tan(math.radians(fov_x_deg) / 2.0)
    return np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]])


def _direction(yaw: np.ndarray, pitch: np.ndarray) -> np.ndarray:
    """Unit view directions (Y-up): yaw about +Y from +Z, pitch up from horizontal."""
    return np.stack([np.cos(pitch) * np.sin(yaw), np.sin(pitch), np.cos(pitch) * np.cos(yaw)],
                    -1)


def look_c2w(eye: np.ndarray, forward: np.ndarray, roll: np.ndarray | None = None
             ) -> np.ndarray:
    """OpenCV ``c2w (T, 4, 4)`` of cameras at ``eye (T, 3)`` looking along ``forward (T, 3)``
    with the scene's +Y up in the image, rolled by ``roll (T,)`` radians about the view axis."""
    f = forward / np.linalg.norm(forward, axis=-1, keepdims=True)
    right = np.cross(f, np.array([0.0, 1.0, 0.0]))
    right /= np.linalg.norm(right, axis=-1, keepdims=True)
    down = np.cross(f, right)
    if roll is not None:
        c, s = np.cos(roll)[:, None], np.sin(roll)[:, None]
        right, down = c * right + s * down, -s * right + c * down
    T = len(eye)
    c2w = np.zeros((T, 4, 4))
    c2w[:, :3, 0], c2w[:, :3, 1], c2w[:, :3, 2] = right, down, f
    c2w[:, :3, 3] = eye
    c2w[:, 3, 3] = 1.0
    return c2w


def _base_pose(rng: np.random.Generator, scene: StaticScene) -> tuple[np.ndarray, float]:
    """A camera position ``(x, z)`` and yaw looking across the scene's area."""
    x0, x1, z0, z1 = scene.area
    for _ in range(100):
        side = int(rng.integers(4))
        inset = rng.uniform(0.4, 1.2) if scene.kind == "room" else rng.uniform(0.3, 1.5)
        if side == 0:    # at z0 looking +z
            p, yaw = np.array([rng.uniform(x0 + 0.6, x1 - 0.6), z0 + inset]), 0.0
        elif side == 1:  # at x1 looking -x
            p, yaw = np.array([x1 - inset, rng.uniform(z0 + 0.6, z1 - 0.6)]), -np.pi / 2
        elif side == 2:  # at z1 looking -z
            p, yaw = np.array([rng.uniform(x0 + 0.6, x1 - 0.6), z1 - inset]), np.pi
        else:            # at x0 looking +x
            p, yaw = np.array([x0 + inset, rng.uniform(z0 + 0.6, z1 - 0.6)]), np.pi / 2
        if scene.free(p, margin=0.25)[0]:
            return p, yaw + float(rng.uniform(-1.0, 1.0) * np.radians(25.0))
    return np.array([(x0 + x1) / 2, (z0 + z1) / 2]), float(rng.uniform(0, 2 * np.pi))


def _free_length(scene: StaticScene, p: np.ndarray, d: np.ndarray, limit: float) -> float:
    """How far one can go from ``p`` along ``d`` (floor plane) staying free, up to ``limit``."""
    steps = np.arange(0.0, limit + 1e-9, 0.1)
    ok = scene.free(p[None] + steps[:, None] * d[None], margin=0.3)
    bad = np.nonzero(~ok)[0]
    return float(steps[bad[0] - 1]) if len(bad) and bad[0] > 0 else (
        0.0 if len(bad) else float(limit))


def random_camera(rng: np.random.Generator, scene: StaticScene, num_frames: int, fps: float,
                  width: int, height: int, kind: str | None = None) -> CameraTrack:
    """A random camera path (see the module docstring)."""
    if kind is None:
        kind = str(rng.choice(list(CAMERA_KINDS), p=[0.25, 0.2, 0.2, 0.2, 0.15]))
    if kind not in CAMERA_KINDS:
        raise ValueError(f"camera kind must be one of {CAMERA_KINDS}, got {kind!r}")
    fov = float(rng.uniform(*FOV_RANGE_DEG))
    K = intrinsics(fov, width, height)
    T = num_frames
    t = np.arange(T) / fps
    duration = max(T / fps, 1e-6)
    p0, yaw0 = _base_pose(rng, scene)
    h = float(rng.uniform(1.2, 1.9))
    pitch0 = -np.radians(rng.uniform(5.0, 20.0))
    fwd2 = np.array([np.sin(yaw0), np.cos(yaw0)])
    depth = _free_length(scene, p0, fwd2, 12.0)
    half = math.atan(math.tan(math.radians(fov) / 2) * 0.85)
    stage = Stage(eye=(float(p0[0]), float(p0[1])), forward=(float(fwd2[0]), float(fwd2[1])),
                  half_angle=half, near=1.5, far=float(np.clip(depth - 0.3, 2.5, 7.0)))

    eye = np.tile(np.array([p0[0], h, p0[1]]), (T, 1))
    yaw = np.full(T, yaw0)
    pitch = np.full(T, pitch0)
    roll = np.zeros(T)
    jitter = 1.0 if kind == "handheld" else (0.5 if rng.uniform() < 0.5 else 0.0)
    if kind == "pan":
        amp = np.radians(rng.uniform(8.0, 25.0))
        period = rng.uniform(4.0, 10.0)
        yaw = yaw0 + amp * np.sin(2 * np.pi * t / period + rng.uniform(0, 2 * np.pi))
    elif kind == "orbit":
        radius = float(np.clip(rng.uniform(2.5, 4.5), 1.5, max(depth - 0.5, 1.5)))
        centre = p0 + radius * fwd2
        sweep = np.radians(rng.uniform(15.0, 50.0)) * rng.choice([-1.0, 1.0])
        for _ in range(6):
            ang = sweep * (t / duration - 0.5)
            rel = p0 - centre
            c, s = np.cos(ang), np.sin(ang)
            # Turn the eye about the centre (yaw about +Y: x' = c x + s z, z' = -s x + c z).
            path = centre + np.stack([c * rel[0] + s * rel[1], -s * rel[0] + c * rel[1]], -1)
            if scene.free(path, margin=0.25).all():
                break
            sweep *= 0.5
        else:
            path = np.tile(p0, (T, 1))
        eye[:, 0], eye[:, 2] = path[:, 0], path[:, 1]
        look = centre[None] - path
        yaw = np.arctan2(look[:, 0], look[:, 1])
    elif kind == "walk":
        speed = rng.uniform(0.4, 1.0)
        reach = max(_free_length(scene, p0, fwd2, speed * duration + 1.0) - 1.5, 0.0)
        dist = np.minimum(speed * t, reach)
        eye[:, 0] += dist * fwd2[0]
        eye[:, 2] += dist * fwd2[1]
        eye[:, 1] += 0.01 * np.sin(2 * np.pi * rng.uniform(1.6, 2.0) * t)
        yaw = yaw + np.radians(1.5) * smooth_signal(rng, t, (0.2, 0.6))
    if jitter > 0:
        amp_p = jitter * rng.uniform(0.02, 0.05)
        amp_r = jitter * np.radians(rng.uniform(0.5, 2.0))
        for k in range(3):
            eye[:, k] += amp_p * smooth_signal(rng, t, (0.2, 1.2))
        yaw = yaw + amp_r * smooth_signal(rng, t, (0.2, 1.2))
        pitch = pitch + amp_r * smooth_signal(rng, t, (0.2, 1.2))
        roll = roll + 0.5 * amp_r * smooth_signal(rng, t, (0.2, 1.2))
    c2w = look_c2w(eye, _direction(yaw, pitch), roll)
    return CameraTrack(kind=kind, K=K, c2w=c2w, fov_x_deg=fov, stage=stage)

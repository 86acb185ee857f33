"""People's motion over a sequence: where they go and how they move.

Each person follows a random schedule of behaviours, each lasting a few seconds:

- ``walk``: towards waypoints (free floor points, most of them in front of the camera,
  some outside the view so that people leave and come back), steering with a bounded turn
  rate, slowing down and picking another waypoint when the way ahead is blocked by a wall or
  an obstacle; the legs follow the walk cycle (:class:`~.gait.Gait`) at a phase that advances
  with the distance walked, so the feet do not slide on straight paths;
- ``stand``: standing (walk amplitude 0), looking around;
- ``turn``: turning on the spot.

Speed changes are limited (1.5 m/s^2) and blend the walk into standing. A few people start
outside the view and walk in; others walk across the line of sight to someone else, nearer
to the camera, occluding them. On top, bounded smooth random motion: head and neck turns (up to
about 25 degrees), spine sway (4 degrees), hands moving a few centimetres (more when
standing). The result is, per frame, the body parameters (rotations, root translation) and
the person's floor position and heading; ``model_to_world`` is ``[R_y(heading) | (x, h, z)]``
with ``h`` set when rendering so that the lowest vertex touches the floor.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gush3r.data.synth.gait import Gait
from gush3r.data.synth.scene import StaticScene
from gush3r.data.synth.so3 import axis_angle

__all__ = ["PersonMotion", "Stage", "random_motion", "smooth_signal"]


@dataclass(frozen=True)
class Stage:
    """The floor region the camera sees at the start: a sector from ``eye (2,)`` along
    ``forward (2,)`` (unit, floor plane) of half angle ``half_angle`` between ``near`` and
    ``far`` metres."""

    eye: tuple[float, float]
    forward: tuple[float, float]
    half_angle: float
    near: float = 1.5
    far: float = 7.0

    def contains(self, xz: np.ndarray) -> np.ndarray:
        d = np.atleast_2d(xz) - np.asarray(self.eye)
        dist = np.linalg.norm(d, axis=1)
        f = np.asarray(self.forward)
        cos = (d @ f) / np.maximum(dist, 1e-9)
        return (dist >= self.near) & (dist <= self.far) & (cos >= np.cos(self.half_angle))


@dataclass
class PersonMotion:
    """One person's motion over ``T`` frames.

    Attributes:
        rotations: ``(T, J, 3, 3)`` local rotations.
        translation: ``(T, 3)`` root translation (model frame).
        position: ``(T, 2)`` floor position ``(x, z)`` of the body frame's origin.
        heading: ``(T,)`` radians about +Y; the body faces ``(sin, 0, cos)``.
        behaviour: ``(T,)`` behaviour names.
    """

    rotations: np.ndarray
    translation: np.ndarray
    position: np.ndarray
    heading: np.ndarray
    behaviour: np.ndarray

    def model_to_world(self, frames: np.ndarray, heights: np.ndarray) -> np.ndarray:
        """``(n, 4, 4)`` scene-frame ``model_to_world`` of frames ``frames (n,)`` with the
        vertical offsets ``heights (n,)``: ``[R_y(heading) | (x, height, z)]``."""
        h = self.heading[frames]
        pos = self.position[frames]
        c, s = np.cos(h), np.sin(h)
        M = np.zeros((len(h), 4, 4))
        M[:, 0, 0], M[:, 0, 2], M[:, 2, 0], M[:, 2, 2] = c, s, -s, c
        M[:, 1, 1] = 1.0
        M[:, 0, 3], M[:, 1, 3], M[:, 2, 3] = pos[:, 0], heights, pos[:, 1]
        M[:, 3, 3] = 1.0
        return M


def smooth_signal(rng: np.random.Generator, t: np.ndarray, freq: tuple[float, float],
                  n: int = 3) -> np.ndarray:
    """A smooth random signal in ``[-1, 1]`` at times ``t (T,)``: ``n`` sinusoids with
    frequencies (Hz) in ``freq``, random phases and weights, divided by the weight sum."""
    f = rng.uniform(*freq, size=n)
    w = rng.uniform(0.3, 1.0, size=n)
    phi = rng.uniform(0, 2 * np.pi, size=n)
    return (w[None] * np.sin(2 * np.pi * f[None] * t[:, None] + phi[None])).sum(1) / w.sum()


def _heading_to(d: np.ndarray) -> float:
    return float(np.arctan2(d[0], d[1]))


def _wrap(a: float) -> float:
    return float((a + np.pi) % (2 * np.pi) - np.pi)


def _schedule(rng: np.random.Generator, duration: float) -> list[tuple[str, float]]:
    out, t = [], 0.0
    while t < duration:
        kind = str(rng.choice(["walk", "stand", "turn"], p=[0.6, 0.25, 0.15]))
        length = {"walk": rng.uniform(2.0, 6.0), "stand": rng.uniform(1.0, 4.0),
                  "turn": rng.uniform(0.8, 2.0)}[kind]
        out.append((kind, float(length)))
        t += length
    return out


def _waypoint(rng: np.random.Generator, scene: StaticScene, stage: Stage, here: np.ndarray,
              p_stage: float = 0.75) -> np.ndarray | None:
    for _ in range(40):
        p = scene.sample_free(rng, margin=0.45)
        if rng.uniform() < p_stage and not stage.contains(p)[0]:
            continue
        if np.linalg.norm(p - here) > 1.5 and scene.segment_free(here, p, margin=0.3):
            return p
    return None


def _crossing(rng: np.random.Generator, scene: StaticScene, stage: Stage,
              behind: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """A start and a first waypoint on either side of the line of sight from the camera to
    ``behind (2,)``, nearer to the camera: walking between them passes in front of it."""
    eye = np.asarray(stage.eye)
    sight = behind - eye
    dist = np.linalg.norm(sight)
    if dist < 2.5:
        return None
    across = np.array([-sight[1], sight[0]]) / dist
    for _ in range(20):
        centre = eye + sight * rng.uniform(0.4, 0.75)
        side = rng.choice([-1.0, 1.0])
        start = centre + side * rng.uniform(1.2, 2.2) * across
        goal = centre - side * rng.uniform(1.2, 2.2) * across
        if scene.free(np.stack([start, goal]), margin=0.45).all() and scene.segment_free(
                start, goal, margin=0.3):
            return start, goal
    return None


def random_motion(rng: np.random.Generator, scene: StaticScene, gait: Gait, stage: Stage,
                  num_frames: int, fps: float, *, enter: bool = False,
                  cross: np.ndarray | None = None) -> PersonMotion:
    """A random motion of one person (see the module docstring); ``enter``: start outside
    the view, walking in; ``cross``: a floor point (where another person starts) to walk
    past in front of, as seen from the camera (this person then occludes the other)."""
    dt = 1.0 / fps
    T = num_frames
    t = np.arange(T) * dt
    schedule = _schedule(rng, T * dt)
    if enter or cross is not None:
        schedule.insert(0, ("walk", float(rng.uniform(3.0, 6.0))))
    cycle_time = rng.uniform(1.0, 1.35)          # seconds per walk cycle (two steps)
    v_walk = gait.stride / cycle_time
    # Start: in view (or just outside it when entering), on free floor.
    pos = None
    for _ in range(200):
        p = scene.sample_free(rng, margin=0.45)
        inside = stage.contains(p)[0]
        if inside == enter:  # entering people start outside the view, others inside
            continue
        if enter and np.linalg.norm(p - np.asarray(stage.eye)) > stage.far + 2.0:
            continue
        pos = p
        break
    if pos is None:
        pos = scene.sample_free(rng, margin=0.45)
    target = _waypoint(rng, scene, stage, pos, p_stage=1.0 if enter else 0.75)
    path = _crossing(rng, scene, stage, np.asarray(cross)) if cross is not None else None
    if path is not None:
        pos, target = path
    heading = (_heading_to(target - pos) if target is not None
               else _heading_to(np.asarray(stage.eye) - pos) + rng.uniform(-1.5, 1.5))
    speed, phase = 0.0, float(rng.uniform())
    turn_rate_max = np.radians(rng.uniform(100.0, 160.0))
    spin = float(rng.choice([-1.0, 1.0]) * np.radians(rng.uniform(45.0, 120.0)))
    positions, headings, speeds, phases, modes = [], [], [], [], []
    seg, seg_end = 0, schedule[0][1]
    for i in range(T):
        if t[i] >= seg_end and seg + 1 < len(schedule):
            seg += 1
            seg_end += schedule[seg][1]
            spin = float(rng.choice([-1.0, 1.0]) * np.radians(rng.uniform(45.0, 120.0)))
        mode = schedule[seg][0]
        v_target = 0.0
        if mode == "walk":
            if target is None or np.linalg.norm(target - pos) < 0.4:
                target = _waypoint(rng, scene, stage, pos)
            if target is not None:
                want = _heading_to(target - pos)
                dh = np.clip(_wrap(want - heading), -turn_rate_max * dt, turn_rate_max * dt)
                heading = _wrap(heading + dh)
                # Slow down for sharp turns; stop before walls and obstacles.
                v_target = v_walk * max(0.3, np.cos(min(abs(_wrap(want - heading)), np.pi / 2)))
                ahead = pos + 0.6 * np.array([np.sin(heading), np.cos(heading)])
                if not scene.free(ahead, margin=0.25)[0]:
                    v_target = 0.0
                    target = _waypoint(rng, scene, stage, pos)
        elif mode == "turn":
            heading = _wrap(heading + spin * dt)
        dv = np.clip(v_target - speed, -1.5 * dt, 1.5 * dt)
        speed = max(0.0, speed + dv)
        step = pos + speed * dt * np.array([np.sin(heading), np.cos(heading)])
        if scene.free(step, margin=0.2)[0]:
            pos = step
        else:
            speed = 0.0
        phase += speed * dt / gait.stride
        positions.append(pos.copy())
        headings.append(heading)
        speeds.append(speed)
        phases.append(phase)
        modes.append(mode)
    speeds = np.asarray(speeds)
    amplitude = np.clip(speeds / max(v_walk, 1e-6), 0.0, 1.0)
    calm = 1.0 - 0.7 * amplitude
    # Bounded random motion: looking around, spine sway, hands.
    yaw = np.radians(25.0) * smooth_signal(rng, t, (0.05, 0.4)) * calm
    pitch = np.radians(12.0) * smooth_signal(rng, t, (0.05, 0.4)) * calm
    up, side = np.array([0.0, 1.0, 0.0]), np.array([1.0, 0.0, 0.0])
    extra = {
        "neck02": axis_angle(up, 0.5 * yaw) @ axis_angle(side, 0.5 * pitch),
        "head": axis_angle(up, 0.5 * yaw) @ axis_angle(side, 0.5 * pitch),
        "spine02": axis_angle(np.array([0.0, 0.0, 1.0]),
                              np.radians(4.0) * smooth_signal(rng, t, (0.05, 0.3)) * calm),
    }
    hands = {s: np.stack([0.05 * smooth_signal(rng, t, (0.1, 0.6)) * calm,
                          0.06 * smooth_signal(rng, t, (0.1, 0.6)) * calm,
                          0.06 * smooth_signal(rng, t, (0.1, 0.6)) * calm], -1)
             for s in ("L", "R")}
    hands["L"][:, 0] = np.abs(hands["L"][:, 0])   # away from the body only
    hands["R"][:, 0] = -np.abs(hands["R"][:, 0])
    rotations, translation = gait.poses(np.asarray(phases), amplitude, extra=extra,
                                        hand_offset=hands)
    return PersonMotion(rotations=rotations, translation=translation,
                        position=np.asarray(positions), heading=np.asarray(headings),
                        behaviour=np.asarray(modes))

"""Poses of a walking or standing person: anny's walk cycle retargeted onto a phenotype.

The walk cycle (:mod:`.walkcycle`) animates the torso by forward kinematics and the limbs by
IK targets. Here, per phenotype (:class:`~.rig.BodyRig`):

- forward-kinematics channels: a pose-bone rotation ``Q`` (in the bone's rest axes ``F``) is
  the local rotation ``F Q F^T``. The root's axes are the walk cycle rig's root bone (it
  points forward, roll 0), which anny's rig replaces by the identity; ``toe1-1`` (the toes
  bone of the toe-less rig) drives the first bone of each of Anny's five toes;
- the root location (in the root's axes), minus its forward drift of 0.785 m per cycle, is
  the root translation; the person's travel is left to ``model_to_world``;
- ``left/right_foot_ik`` give the ankle target (the ``foot`` bone's head) in the ``foot``
  bone's rest axes relative to its rest position, minus the same drift; their rotation is
  the foot's world rotation (in those axes). ``left/right_hand_ik`` give the wrist target in
  the ``wrist`` bone's axes, relative to its rest position and carried by the root, and the
  hand's rotation. These axes are an assumption (the IK bones are built by MPFB2 in Blender
  and are not in the rig files); they are the ones for which the targets make sense: the
  ankles keep still during stance, the wrists stay one arm length from the shoulders;
- lengths scale with the phenotype's leg (arm) length over the file's ``leg_length``
  (``arm_length``); the knee and elbow targets (pole bones) are replaced by a pole straight
  ahead of the knee and behind the elbow; two-bone IK (:func:`two_bone_ik`) then turns
  ``upperleg01``/``lowerleg01`` and ``upperarm01``/``lowerarm01``.

An amplitude ``a`` in ``[0, 1]`` blends each channel between its cycle mean (feet flat, side by
side, arms hanging: standing) and the walk, so a person can slow down to a stop smoothly.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gush3r.data.synth.rig import BodyRig, forward_kinematics_np
from gush3r.data.synth.so3 import euler_xyz, rotation_between
from gush3r.data.synth.walkcycle import WalkCycle, load_walk_cycle, rig_bone_axis

__all__ = ["Gait", "two_bone_ik"]

#: Anny's (Z-up) axes to ours (Y-up): ``p_ours = ANNY_TO_MODEL @ p_anny``.
_ANNY_TO_MODEL = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])

_FK_BONES = ("spine05", "spine04", "spine03", "spine02", "spine01", "neck01", "neck02",
             "neck03", "head", "clavicle.L", "clavicle.R")
_SIDES = (("L", "left"), ("R", "right"))


def two_bone_ik(rig: BodyRig, rotations: np.ndarray, W: np.ndarray, p: np.ndarray,
                upper: str, lower: str, end: str, target: np.ndarray, pole: np.ndarray,
                rest_pole: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Turns bones ``upper`` and ``lower`` so that the head of ``end`` reaches ``target``.

    The chain is ``upper`` (head = hip/shoulder) -> identity bones -> ``lower`` (knee/elbow)
    -> identity bones -> ``end`` (ankle/wrist); ``W``, ``p`` are world rotations and heads
    from :func:`~.rig.forward_kinematics_np` (only ``upper``'s parent is used). The bend
    points towards ``pole (T, 3)``; ``rest_pole (3,)`` is where it points in the rest pose.
    Targets beyond reach are pulled in. Writes the two local rotations into ``rotations``
    ``(T, J, 3, 3)`` in place; returns the world rotation of ``lower`` and the position of
    the ``end`` head, ``(T, 3, 3)``, ``(T, 3)``.
    """
    iu, il, ie = rig.index(upper), rig.index(lower), rig.index(end)
    c = rig.rest_joints
    W_par = W[:, rig.parents[iu]]
    hip = p[:, iu]
    thigh, shin = c[il] - c[iu], c[ie] - c[il]
    l1, l2 = np.linalg.norm(thigh), np.linalg.norm(shin)
    to = target - hip
    d = np.linalg.norm(to, axis=-1, keepdims=True)
    u = to / np.maximum(d, 1e-9)
    d = np.clip(d, abs(l1 - l2) + 1e-3, (l1 + l2) * 0.9995)
    b = pole - np.sum(pole * u, -1, keepdims=True) * u
    b = b / np.maximum(np.linalg.norm(b, axis=-1, keepdims=True), 1e-9)
    cos_a = np.clip((l1 * l1 + d * d - l2 * l2) / (2.0 * l1 * d), -1.0, 1.0)
    knee_dir = cos_a * u + np.sqrt(1.0 - cos_a**2) * b
    # World rotation of `upper`: the rest (thigh, pole) frame onto the desired one.
    W_u = _frame(knee_dir, pole) @ _frame(thigh, rest_pole).T
    knee = hip + l1 * knee_dir
    end_pos = hip + d * u
    W_l = rotation_between(W_u @ shin, end_pos - knee) @ W_u
    rotations[:, iu] = np.swapaxes(W_par, -1, -2) @ W_u
    # The identity bones between `upper` and `lower` carry W_u unchanged.
    rotations[:, il] = np.swapaxes(W_u, -1, -2) @ W_l
    return W_l, end_pos


def _frame(a: np.ndarray, toward: np.ndarray) -> np.ndarray:
    """Orthonormal columns ``(a, b, a x b)``: ``a`` normalised, ``b`` the part of ``toward``
    perpendicular to it. Broadcasts ``(..., 3)``."""
    a = a / np.linalg.norm(a, axis=-1, keepdims=True)
    a, toward = np.broadcast_arrays(a, toward)
    b = toward - np.sum(toward * a, -1, keepdims=True) * a
    b = b / np.maximum(np.linalg.norm(b, axis=-1, keepdims=True), 1e-12)
    return np.stack([a, b, np.cross(a, b)], axis=-1)


@dataclass
class _Channels:
    """Sampled walk-cycle channels over a batch of phases, in our (body) frame."""

    root_rot: np.ndarray          # (T, 3) Euler values
    root_loc: np.ndarray          # (T, 3) translation, body axes, scaled
    fk: dict[str, np.ndarray]     # bone -> (T, 3) Euler values
    toe: dict[str, np.ndarray]    # side -> (T, 3) Euler values
    foot_pos: dict[str, np.ndarray]   # side -> (T, 3) ankle target, body frame
    foot_rot: dict[str, np.ndarray]   # side -> (T, 3) Euler values
    hand_off: dict[str, np.ndarray]   # side -> (T, 3) wrist offset from rest, root axes
    hand_rot: dict[str, np.ndarray]   # side -> (T, 3) Euler values


class Gait:
    """Walking and standing poses of one phenotype.

    Args:
        rig: the person's skeleton.
        cycle: the walk cycle (anny's by default).
    """

    def __init__(self, rig: BodyRig, cycle: WalkCycle | None = None) -> None:
        self.rig = rig
        self.cycle = cycle if cycle is not None else load_walk_cycle()
        self.leg_scale = rig.length("upperleg01.L", "lowerleg01.L", "foot.L") / (
            self.cycle.leg_length)
        self.arm_scale = rig.length("upperarm01.L", "lowerarm01.L", "wrist.L") / (
            self.cycle.arm_length)
        root_axis = rig_bone_axis(self.cycle.rig, "root")
        self._root_frame = _ANNY_TO_MODEL @ rotation_between(np.array([0.0, 1.0, 0.0]),
                                                             root_axis)
        drift = self._root_frame @ self.cycle.drift("root", "location")
        #: metres walked per cycle (two steps), along the body's +Z.
        self.stride = float(self.leg_scale * abs(drift[2]))
        grid = np.linspace(0.0, 1.0, 80, endpoint=False)
        self._mean = self._sample(grid)
        self._mean = _Channels(**{
            k: ({s: _stand_value(k, s, v) for s, v in val.items()} if isinstance(val, dict)
                else val.mean(0)) for k, val in vars(self._mean).items()})

    # ---------------------------------------------------------------------------- public

    def poses(self, phase: np.ndarray, amplitude: np.ndarray, *,
              extra: dict[str, np.ndarray] | None = None,
              hand_offset: dict[str, np.ndarray] | None = None
              ) -> tuple[np.ndarray, np.ndarray]:
        """Local rotations ``(T, J, 3, 3)`` and root translation ``(T, 3)`` at cycle phases
        ``phase (T,)`` (1 = one cycle), walk amplitudes ``amplitude (T,)`` in ``[0, 1]``
        (0: standing).

        Args:
            extra: ``{bone: (T, 3, 3)}`` rotations applied before a torso bone's own (in its
                parent's rest axes), before the limbs are solved: e.g. looking around.
            hand_offset: ``{"L"|"R": (T, 3)}`` moves of the wrist targets, body axes.
        """
        phase = np.asarray(phase, np.float64)
        a = np.clip(np.asarray(amplitude, np.float64), 0.0, 1.0)[:, None]
        ch = self._sample(phase)
        m = self._mean

        def mix(x, mean):
            return mean + a * (x - mean)

        rig = self.rig
        T, J = len(phase), rig.num_joints
        R = np.broadcast_to(np.eye(3), (T, J, 3, 3)).copy()
        F = rig.frames
        Fr = self._root_frame
        R[:, 0] = Fr @ euler_xyz(mix(ch.root_rot, m.root_rot)) @ Fr.T
        trans = mix(ch.root_loc, m.root_loc)
        for bone, e in ch.fk.items():
            j = rig.index(bone)
            R[:, j] = F[j] @ euler_xyz(mix(e, m.fk[bone])) @ F[j].T
        for bone, rot in (extra or {}).items():
            j = rig.index(bone)
            R[:, j] = rot @ R[:, j]
        for side, _ in _SIDES:
            toe = euler_xyz(mix(ch.toe[side], m.toe[side]))
            for k in range(1, 6):
                j = rig.index(f"toe{k}-1.{side}")
                R[:, j] = F[j] @ toe @ F[j].T
        W, p = forward_kinematics_np(rig, R, trans)
        for side, _ in _SIDES:
            out = 1.0 if side == "L" else -1.0
            # Legs: knees point ahead (slightly out), as in the rest pose.
            foot = mix(ch.foot_pos[side], m.foot_pos[side])
            pole = np.array([0.1 * out, 0.0, 1.0])
            W_shin, _ = two_bone_ik(rig, R, W, p, f"upperleg01.{side}", f"lowerleg01.{side}",
                                    f"foot.{side}", foot, np.broadcast_to(pole, foot.shape),
                                    np.array([0.0, 0.0, 1.0]))
            j = rig.index(f"foot.{side}")
            W_foot = F[j] @ euler_xyz(mix(ch.foot_rot[side], m.foot_rot[side])) @ F[j].T
            R[:, j] = np.swapaxes(W_shin, -1, -2) @ W_foot
            # Arms: the wrist target rides on the root; elbows point back.
            j = rig.index(f"wrist.{side}")
            off = mix(ch.hand_off[side], m.hand_off[side])
            if hand_offset is not None and side in hand_offset:
                off = off + hand_offset[side]
            c = rig.rest_joints
            hand = p[:, 0] + np.einsum("tij,tj->ti", W[:, 0], c[j] - c[0] + off)
            pole = np.einsum("tij,j->ti", W[:, 0], np.array([0.35 * out, 0.0, -1.0]))
            W_fore, _ = two_bone_ik(rig, R, W, p, f"upperarm01.{side}", f"lowerarm01.{side}",
                                    f"wrist.{side}", hand, pole, np.array([0.0, 0.0, -1.0]))
            W_hand = W[:, 0] @ F[j] @ euler_xyz(mix(ch.hand_rot[side], m.hand_rot[side])) @ F[j].T
            R[:, j] = np.swapaxes(W_fore, -1, -2) @ W_hand
        return R, trans

    # ---------------------------------------------------------------------------- internals

    def _sample(self, phase: np.ndarray) -> _Channels:
        cyc, rig, F = self.cycle, self.rig, self.rig.frames
        fk = {b: cyc.sample(b, "rotation_euler", phase) for b in _FK_BONES
              if cyc.has(b, "rotation_euler")}
        root_loc = self.leg_scale * cyc.sample("root", "location", phase) @ self._root_frame.T
        out = _Channels(root_rot=cyc.sample("root", "rotation_euler", phase), root_loc=root_loc,
                        fk=fk, toe={}, foot_pos={}, foot_rot={}, hand_off={}, hand_rot={})
        for side, word in _SIDES:
            out.toe[side] = cyc.sample(f"toe1-1.{side}", "rotation_euler", phase)
            j = rig.index(f"foot.{side}")
            loc = cyc.sample(f"{word}_foot_ik", "location", phase)
            out.foot_pos[side] = rig.rest_joints[j] + self.leg_scale * loc @ F[j].T
            out.foot_rot[side] = cyc.sample(f"{word}_foot_ik", "rotation_euler", phase)
            j = rig.index(f"wrist.{side}")
            loc = cyc.sample(f"{word}_hand_ik", "location", phase)
            out.hand_off[side] = self.arm_scale * loc @ F[j].T
            out.hand_rot[side] = cyc.sample(f"{word}_hand_ik", "rotation_euler", phase)
        return out


def _stand_value(kind: str, side: str, values: np.ndarray) -> np.ndarray:
    """The standing value of a per-side channel from its samples over a cycle: the mean,
    except flat feet (no rotation) resting at their lowest point of the cycle."""
    if kind == "foot_rot":
        return np.zeros(3)
    mean = values.mean(0)
    if kind == "foot_pos":
        mean[1] = values[:, 1].min()
    return mean

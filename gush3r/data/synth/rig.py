"""One person's skeleton as numpy arrays (float64), and forward kinematics on it.

Frames as in :mod:`gush3r.body`: Y-up, facing +Z, the person's left towards +X, metres.
Rotations follow :class:`~gush3r.body.BodyParams`: ``R_j`` is bone ``j``'s local rotation in the
rest pose's model axes, so its world rotation is ``W_j = W_parent R_j`` and its head moves to
``p_j = p_parent + W_parent (c_j - c_parent)`` (``c`` = rest joint positions).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from gush3r.body import AnnyBody

__all__ = ["BodyRig", "forward_kinematics_np"]


@dataclass(frozen=True)
class BodyRig:
    """Rest skeleton of one phenotype.

    Attributes:
        names: bone names, root first.
        parents: ``(J,)`` parent index, -1 for the root.
        rest_joints: ``(J, 3)`` rest (identity-rotation) bone heads.
        frames: ``(J, 3, 3)`` rest bone axes (columns; y along the bone, Blender-style).
        canonical_min_y: lowest canonical (A-pose) vertex height (the soles).
    """

    names: tuple[str, ...]
    parents: np.ndarray
    rest_joints: np.ndarray
    frames: np.ndarray
    canonical_min_y: float

    @classmethod
    def from_body(cls, body: AnnyBody, shape: np.ndarray) -> BodyRig:
        s = torch.as_tensor(np.asarray(shape, np.float64)[None], dtype=body.dtype)
        with torch.no_grad():
            _, joints = body.shaped(s)
            canon = body.canonical(s).vertices
            frames = body.rest_bone_frames(s)
        return cls(names=tuple(body.joint_names), parents=body.parents.cpu().numpy().copy(),
                   rest_joints=joints[0].double().cpu().numpy(),
                   frames=frames[0].double().cpu().numpy(),
                   canonical_min_y=float(canon[0, :, 1].min()))

    def index(self, name: str) -> int:
        return self.names.index(name)

    def length(self, *bones: str) -> float:
        """Length of the polyline through the heads of ``bones``."""
        c = self.rest_joints[[self.index(b) for b in bones]]
        return float(np.linalg.norm(np.diff(c, axis=0), axis=1).sum())

    @property
    def num_joints(self) -> int:
        return len(self.names)

    def children(self, j: int) -> list[int]:
        return [int(k) for k in np.nonzero(self.parents == j)[0]]


def forward_kinematics_np(rig: BodyRig, rotations: np.ndarray, translation: np.ndarray
                          ) -> tuple[np.ndarray, np.ndarray]:
    """World rotations ``(T, J, 3, 3)`` and head positions ``(T, J, 3)`` of local
    ``rotations (T, J, 3, 3)`` and root ``translation (T, 3)``."""
    T, J = rotations.shape[:2]
    W = np.empty_like(rotations)
    p = np.empty((T, J, 3))
    c = rig.rest_joints
    for j in range(J):  # anny's bones are stored parents first
        q = int(rig.parents[j])
        if q < 0:
            W[:, j] = rotations[:, j]
            p[:, j] = c[j] + translation
        else:
            W[:, j] = W[:, q] @ rotations[:, j]
            p[:, j] = p[:, q] + W[:, q] @ (c[j] - c[q])
    return W, p

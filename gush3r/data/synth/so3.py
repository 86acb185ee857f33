"""Small vectorised rotation helpers in numpy (float64) for the synthetic generator."""

from __future__ import annotations

import numpy as np

__all__ = ["axis_angle", "euler_xyz", "exp_so3", "log_so3", "rot_x", "rot_y", "rot_z",
           "rotation_between"]


def exp_so3(w: np.ndarray) -> np.ndarray:
    """Rotation vectors ``(..., 3)`` -> rotation matrices ``(..., 3, 3)`` (Rodrigues)."""
    w = np.asarray(w, np.float64)
    theta = np.linalg.norm(w, axis=-1)[..., None, None]
    K = np.zeros(w.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2] = -w[..., 2], w[..., 1]
    K[..., 1, 0], K[..., 1, 2] = w[..., 2], -w[..., 0]
    K[..., 2, 0], K[..., 2, 1] = -w[..., 1], w[..., 0]
    small = theta < 1e-8
    safe = np.where(small, 1.0, theta)
    a = np.where(small, 1.0 - theta**2 / 6.0, np.sin(safe) / safe)
    b = np.where(small, 0.5 - theta**2 / 24.0, (1.0 - np.cos(safe)) / safe**2)
    return np.eye(3) + a * K + b * (K @ K)


def log_so3(R: np.ndarray) -> np.ndarray:
    """Rotation matrices ``(..., 3, 3)`` -> rotation vectors ``(..., 3)`` (angle < pi)."""
    R = np.asarray(R, np.float64)
    cos = np.clip((np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0)
    theta = np.arccos(cos)
    v = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0],
                  R[..., 1, 0] - R[..., 0, 1]], axis=-1)
    s = np.sin(theta)
    scale = np.where(s < 1e-8, 0.5, theta / (2.0 * np.where(s < 1e-8, 1.0, s)))
    return v * scale[..., None]


def axis_angle(axis, angle) -> np.ndarray:
    """Rotation about ``axis (..., 3)`` (normalised here) by ``angle (...)`` radians."""
    axis = np.asarray(axis, np.float64)
    axis = axis / np.linalg.norm(axis, axis=-1, keepdims=True)
    return exp_so3(axis * np.asarray(angle, np.float64)[..., None])


def rot_x(a) -> np.ndarray:
    return axis_angle(np.array([1.0, 0.0, 0.0]), a)


def rot_y(a) -> np.ndarray:
    return axis_angle(np.array([0.0, 1.0, 0.0]), a)


def rot_z(a) -> np.ndarray:
    return axis_angle(np.array([0.0, 0.0, 1.0]), a)


def euler_xyz(e: np.ndarray) -> np.ndarray:
    """Blender's ``"XYZ"`` Euler angles ``(..., 3)`` -> ``Rz @ Ry @ Rx`` ``(..., 3, 3)``."""
    e = np.asarray(e, np.float64)
    return rot_z(e[..., 2]) @ rot_y(e[..., 1]) @ rot_x(e[..., 0])


def rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotations taking directions ``a (..., 3)`` to ``b (..., 3)`` (normalised
    here); for opposite directions a half turn about an axis perpendicular to ``a``."""
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    a = a / np.linalg.norm(a, axis=-1, keepdims=True)
    b = b / np.linalg.norm(b, axis=-1, keepdims=True)
    v = np.cross(a, b)
    s = np.linalg.norm(v, axis=-1)
    c = np.sum(a * b, axis=-1)
    angle = np.arctan2(s, c)
    # Opposite or equal directions: any axis perpendicular to a.
    fallback = np.cross(a, np.where(np.abs(a[..., :1]) < 0.9, [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]))
    axis = np.where((s < 1e-12)[..., None], fallback, v)
    return axis_angle(axis, angle)

"""Quaternion and rotation-matrix helpers (pure, batched, differentiable).

Conventions (see ``DESIGN.md``):

- quaternions are ``wxyz`` (scalar first) and represent the rotation of a column vector,
  ``v' = R(q) v``;
- the product ``quat_multiply(a, b)`` is the Hamilton product, so that
  ``R(a * b) = R(a) @ R(b)`` (first apply ``b``, then ``a``);
- every function accepts arbitrary leading batch dimensions ``...``.
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = [
    "normalize_quat",
    "quat_conjugate",
    "quat_multiply",
    "quat_to_rotmat",
    "rotmat_to_quat",
]


def _check_last_dim(x: Tensor, size: int, name: str) -> None:
    if not isinstance(x, Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
    if x.ndim < 1 or x.shape[-1] != size:
        raise ValueError(f"{name} must have shape (..., {size}), got {tuple(x.shape)}")
    if not x.is_floating_point():
        raise ValueError(f"{name} must have a floating dtype, got {x.dtype}")


def normalize_quat(q: Tensor, eps: float = 1e-12) -> Tensor:
    """Scale quaternions to unit norm.

    Args:
        q: ``(..., 4)`` quaternions (any order; only the norm matters).
        eps: lower bound on the norm used as divisor, so an all-zero quaternion stays zero
            instead of becoming NaN.

    Returns:
        ``(..., 4)`` unit quaternions (same dtype and device).
    """
    _check_last_dim(q, 4, "q")
    return q / q.norm(dim=-1, keepdim=True).clamp_min(eps)


def quat_conjugate(q: Tensor) -> Tensor:
    """Conjugate ``(w, -x, -y, -z)``; the inverse rotation for unit quaternions.

    Args:
        q: ``(..., 4)`` wxyz quaternions.

    Returns:
        ``(..., 4)`` conjugated quaternions.
    """
    _check_last_dim(q, 4, "q")
    return torch.cat([q[..., :1], -q[..., 1:]], dim=-1)


def quat_multiply(a: Tensor, b: Tensor) -> Tensor:
    """Hamilton product ``a * b`` of wxyz quaternions (broadcasting).

    ``quat_to_rotmat(quat_multiply(a, b)) == quat_to_rotmat(a) @ quat_to_rotmat(b)``.

    Args:
        a: ``(..., 4)`` wxyz quaternions.
        b: ``(..., 4)`` wxyz quaternions, broadcastable with ``a``.

    Returns:
        ``(..., 4)`` product (not renormalised).
    """
    _check_last_dim(a, 4, "a")
    _check_last_dim(b, 4, "b")
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        dim=-1,
    )


def quat_to_rotmat(q: Tensor) -> Tensor:
    """Rotation matrices of wxyz quaternions.

    The quaternions are normalised first, so any non-zero quaternion is accepted (as gsplat
    and the INRIA rasterizer do).

    Args:
        q: ``(..., 4)`` wxyz quaternions.

    Returns:
        ``(..., 3, 3)`` rotation matrices ``R`` with ``v' = R @ v``.
    """
    _check_last_dim(q, 4, "q")
    w, x, y, z = normalize_quat(q).unbind(-1)
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz = x * y, x * z, y * z
    wx, wy, wz = w * x, w * y, w * z
    rows = [
        1 - 2 * (yy + zz), 2 * (xy - wz), 2 * (xz + wy),
        2 * (xy + wz), 1 - 2 * (xx + zz), 2 * (yz - wx),
        2 * (xz - wy), 2 * (yz + wx), 1 - 2 * (xx + yy),
    ]  # fmt: skip
    return torch.stack(rows, dim=-1).reshape(q.shape[:-1] + (3, 3))


def rotmat_to_quat(R: Tensor) -> Tensor:
    """Unit wxyz quaternions of rotation matrices (Shepperd's method, branch-free).

    For each matrix the largest of ``|w|, |x|, |y|, |z|`` is computed from the diagonal and the
    other three from off-diagonal sums/differences, which keeps the result accurate for every
    rotation angle (including 180 degrees). The sign is chosen so that ``w >= 0``.

    Args:
        R: ``(..., 3, 3)`` rotation matrices (orthonormal, det +1; not checked here).

    Returns:
        ``(..., 4)`` unit wxyz quaternions with ``w >= 0``.
    """
    if not isinstance(R, Tensor):
        raise TypeError(f"R must be a torch.Tensor, got {type(R).__name__}")
    if R.ndim < 2 or R.shape[-2:] != (3, 3):
        raise ValueError(f"R must have shape (..., 3, 3), got {tuple(R.shape)}")
    if not R.is_floating_point():
        raise ValueError(f"R must have a floating dtype, got {R.dtype}")
    m00, m01, m02 = R[..., 0, 0], R[..., 0, 1], R[..., 0, 2]
    m10, m11, m12 = R[..., 1, 0], R[..., 1, 1], R[..., 1, 2]
    m20, m21, m22 = R[..., 2, 0], R[..., 2, 1], R[..., 2, 2]
    # 4 * (w^2, x^2, y^2, z^2)
    sq = torch.stack(
        [
            1 + m00 + m11 + m22,
            1 + m00 - m11 - m22,
            1 - m00 + m11 - m22,
            1 - m00 - m11 + m22,
        ],
        dim=-1,
    )
    # 2 * |component| of each candidate's pivot; clamped so unused branches stay finite.
    root = torch.sqrt(sq.clamp_min(torch.finfo(R.dtype).tiny))
    d21, d02, d10 = m21 - m12, m02 - m20, m10 - m01
    s01, s02, s12 = m01 + m10, m02 + m20, m12 + m21
    # candidate q = (4 * q * pivot) / (4 * pivot); row i uses pivot component i.
    numer = torch.stack(
        [
            torch.stack([sq[..., 0], d21, d02, d10], dim=-1),
            torch.stack([d21, sq[..., 1], s01, s02], dim=-1),
            torch.stack([d02, s01, sq[..., 2], s12], dim=-1),
            torch.stack([d10, s02, s12, sq[..., 3]], dim=-1),
        ],
        dim=-2,
    )  # (..., 4 candidates, 4)
    cand = numer / (2 * root[..., None])
    best = sq.argmax(dim=-1)  # (...)
    idx = best[..., None, None].expand(best.shape + (1, 4))
    q = torch.gather(cand, -2, idx).squeeze(-2)
    q = normalize_quat(q)
    sign = torch.where(q[..., :1] < 0, -1.0, 1.0).to(q.dtype)
    return q * sign

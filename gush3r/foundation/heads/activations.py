"""Output activations of the heads (the official ``postprocess*`` functions, as pure functions)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor


def exp_radial(x: Tensor) -> Tensor:
    """``x / |x| * expm1(|x|)`` along the last axis (points, translations)."""
    d = x.norm(dim=-1, keepdim=True)
    return x / d.clip(min=1e-8) * torch.expm1(d)


def conf_exp(x: Tensor, vmin: float = 1.0) -> Tensor:
    """Confidence ``vmin + exp(x)``."""
    return vmin + x.exp()


def rgb_sigmoid(x: Tensor, eps: float = 1e-6) -> Tensor:
    """Colour in [-1, 1]: ``2 (sigmoid(x) (1 - 2 eps) + eps - 0.5)``."""
    return (torch.sigmoid(x) * (1 - 2 * eps) + eps - 0.5) * 2


def score_sigmoid(x: Tensor, eps: float = 1e-6) -> Tensor:
    """Probability ``sigmoid(x) (1 - 2 eps) + eps`` (detection scores, masks)."""
    return torch.sigmoid(x) * (1 - 2 * eps) + eps


def pose_activation(x: Tensor) -> Tensor:
    """``(..., 7)`` raw pose -> ``[t (3), q (4, wxyz, w >= 0, unit)]``, ``t`` by :func:`exp_radial`
    (written ``t * expm1(|t|) / |t|`` as the official code does)."""
    t, q = x[..., :3], x[..., 3:7]
    d = t.norm(dim=-1, keepdim=True)
    t = t * (torch.expm1(d) / d.clip(min=1e-8))
    q = F.normalize(q, p=2, dim=-1)
    q = torch.where(q[..., :1] < 0, -q, q)
    return torch.cat((t, q), dim=-1)


def rot6d_to_matrix(x: Tensor, eps: float = 1e-6) -> Tensor:
    """6D rotations to matrices (Human3R's layout).

    Args:
        x: ``(..., 6)``, read row-major as a 3x2 matrix whose two columns are orthonormalised.

    Returns:
        ``(..., 3, 3)`` rotations with columns ``[a, b, a x b]``.
    """
    m = x.reshape(*x.shape[:-1], 3, 2)
    a1, a2 = m[..., 0], m[..., 1]
    b1 = a1 / a1.norm(dim=-1, keepdim=True).clamp(min=eps)
    b2 = a2 - (b1 * a2).sum(dim=-1, keepdim=True) * b1
    b2 = b2 / b2.norm(dim=-1, keepdim=True).clamp(min=eps)
    b3 = torch.cross(b1, b2, dim=-1)
    return torch.stack((b1, b2, b3), dim=-1)


def pose_to_c2w(pose: Tensor) -> Tensor:
    """``(..., 7)`` activated pose ``[t, q_wxyz]`` -> ``(..., 4, 4)`` camera-to-world."""
    t, q = pose[..., :3], F.normalize(pose[..., 3:7], dim=-1)
    w, x, y, z = q.unbind(-1)
    R = torch.stack((
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ), dim=-1).reshape(*q.shape[:-1], 3, 3)
    out = torch.zeros(*q.shape[:-1], 4, 4, dtype=pose.dtype, device=pose.device)
    out[..., :3, :3] = R
    out[..., :3, 3] = t
    out[..., 3, 3] = 1
    return out

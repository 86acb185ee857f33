"""Similarity transforms sim(3), ``x -> s R x + t``: the least-squares fit of one point set to
another (Umeyama), applying one to points, and its 4x4 matrix. Used to align predicted
trajectories, people and scenes to the ground truth before scoring."""

from __future__ import annotations

import torch
from torch import Tensor

from gush3r.typing import Float

__all__ = ["apply_sim3", "sim3_to_matrix", "umeyama_sim3"]


def umeyama_sim3(
    src: Float[Tensor, "*B N 3"], dst: Float[Tensor, "*B N 3"], *, with_scale: bool = True
) -> tuple[Float[Tensor, "*B"], Float[Tensor, "*B 3 3"], Float[Tensor, "*B 3"]]:
    """Least-squares similarity ``dst ~ s R src + t`` (Umeyama, 1991).

    Minimises ``mean_i |dst_i - (s R src_i + t)|^2`` over rotations ``R`` (det +1), scales
    ``s > 0`` and translations ``t``. Computed in float64 and returned in ``src``'s dtype;
    differentiable (through an SVD) while the point sets are non-degenerate.

    Args:
        src: ``(..., N, 3)`` source points, ``N >= 3``, not all equal.
        dst: ``(..., N, 3)`` target points.
        with_scale: estimate ``s``; if False, ``s = 1`` (rigid alignment).

    Returns:
        ``s`` ``(...)``, ``R`` ``(..., 3, 3)``, ``t`` ``(..., 3)``.
    """
    for name, x in (("src", src), ("dst", dst)):
        if not isinstance(x, Tensor) or x.ndim < 2 or x.shape[-1] != 3:
            shape = tuple(x.shape) if isinstance(x, Tensor) else type(x).__name__
            raise ValueError(f"umeyama_sim3: {name} must have shape (..., N, 3), got {shape}")
        if not x.is_floating_point():
            raise ValueError(f"umeyama_sim3: {name} must be floating, got {x.dtype}")
    if src.shape != dst.shape:
        raise ValueError(
            f"umeyama_sim3: src {tuple(src.shape)} and dst {tuple(dst.shape)} differ in shape"
        )
    n = src.shape[-2]
    if n < 3:
        raise ValueError(f"umeyama_sim3 needs at least 3 point pairs, got {n}")
    out_dtype = src.dtype
    x = src.to(torch.float64)
    y = dst.to(torch.float64)
    mx = x.mean(dim=-2, keepdim=True)
    my = y.mean(dim=-2, keepdim=True)
    xc, yc = x - mx, y - my
    var_x = (xc * xc).sum(dim=(-1, -2)) / n  # (...)
    if not (var_x.detach() > 1e-300).all():
        raise ValueError("umeyama_sim3: src points are all equal (zero variance)")
    cov = yc.transpose(-1, -2) @ xc / n  # (..., 3, 3)  = E[y x^T]
    U, S, Vh = torch.linalg.svd(cov)
    d = torch.sign(torch.linalg.det(U) * torch.linalg.det(Vh))
    d = torch.where(d == 0, torch.ones_like(d), d)
    diag = torch.stack([torch.ones_like(d), torch.ones_like(d), d], dim=-1)  # (..., 3)
    R = (U * diag[..., None, :]) @ Vh
    if with_scale:
        s = (S * diag).sum(dim=-1) / var_x
    else:
        s = torch.ones_like(var_x)
    t = my.squeeze(-2) - s[..., None] * (R @ mx.squeeze(-2)[..., None]).squeeze(-1)
    return s.to(out_dtype), R.to(out_dtype), t.to(out_dtype)


def apply_sim3(points: Float[Tensor, "*B N 3"], s: Float[Tensor, "*B"] | float,
               R: Float[Tensor, "*B 3 3"], t: Float[Tensor, "*B 3"]
               ) -> Float[Tensor, "*B N 3"]:
    """``s R p + t`` for every point.

    Args:
        points: ``(..., N, 3)``.
        s: ``()`` or ``(...)`` scale (a float is accepted).
        R: ``(3, 3)`` or ``(..., 3, 3)`` rotation.
        t: ``(3,)`` or ``(..., 3)`` translation.

    Returns:
        ``(..., N, 3)`` transformed points.
    """
    s = torch.as_tensor(s, dtype=points.dtype, device=points.device)
    return s[..., None, None] * (points @ R.transpose(-1, -2)) + t[..., None, :]


def sim3_to_matrix(s: Float[Tensor, "*B"] | float, R: Float[Tensor, "*B 3 3"],
                   t: Float[Tensor, "*B 3"]) -> Float[Tensor, "*B 4 4"]:
    """``(..., 4, 4)`` matrix ``[[s R, t], [0, 0, 0, 1]]`` (e.g. for :meth:`Gaussians.transform`).

    Args:
        s: ``()`` or ``(...)``.
        R: ``(..., 3, 3)``.
        t: ``(..., 3)``.
    """
    s = torch.as_tensor(s, dtype=R.dtype, device=R.device)
    batch = torch.broadcast_shapes(s.shape, R.shape[:-2], t.shape[:-1])
    top = torch.cat(
        [
            (s[..., None, None] * R).expand(batch + (3, 3)),
            t[..., :, None].expand(batch + (3, 1)),
        ],
        dim=-1,
    )
    bottom = torch.zeros(batch + (1, 4), dtype=R.dtype, device=R.device)
    bottom[..., 0, 3] = 1.0
    return torch.cat([top, bottom], dim=-2)

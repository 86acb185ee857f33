"""What any Human3R-style prior gives a decoder besides its tokens, as per-pixel features.

Every prior of the family outputs, per frame, a camera-frame pointmap ``X (H, W, 3)``, its
confidence (``>= 1``), a human-mask probability and the network image; the prior-agnostic
decoders (issue [any-prior]) read only these. :func:`geometry_features` turns them into
channels that do not depend on the prior's scale (priors differ in it, and the novel-view
protocol aligns it away):

- ``log_depth``: ``log z`` minus its median over the frame;
- ``normal``: the unit normal of the pointmap surface, the cross product of its central
  differences along the rows and the columns (one-sided at the border), turned to face
  the camera; 0 where a neighbour is missing;
- ``edge``: how sharply the depth changes, ``|grad log z|`` (central differences, in log
  units per pixel), clipped to ``[0, edge_clip]``: large at occlusion boundaries;
- ``log_conf``: ``log conf`` minus its median (a prior's confidence is relative);
- ``mask``: the human-mask probability.

Pixels without depth (``z <= 0`` or not finite) get zeros in every geometric channel and a
``valid`` channel of 0 (1 elsewhere). The channels stack as :data:`CHANNELS`.
"""

from __future__ import annotations

import torch
from torch import Tensor

from gush3r.typing import Float

__all__ = ["CHANNELS", "depth_edges", "geometry_features"]

#: the channels of :func:`geometry_features`, in order
CHANNELS = ("log_depth", "normal_x", "normal_y", "normal_z", "edge", "log_conf", "mask",
            "valid")


def _diff(x: Tensor, ok: Tensor, dim: int) -> tuple[Tensor, Tensor]:
    """Central differences of ``x (H, W[, C])`` along ``dim`` (0: rows, 1: columns;
    one-sided at the ends, as ``numpy.gradient``), and where both samples used are valid
    (``ok (H, W)``)."""
    n = x.shape[dim]
    idx = torch.arange(n, device=x.device)
    hi = (idx + 1).clamp(max=n - 1)
    lo = (idx - 1).clamp(min=0)
    d = x.index_select(dim, hi) - x.index_select(dim, lo)
    steps = (hi - lo).to(x.dtype)
    shape = [1] * x.ndim
    shape[dim] = n
    d = d / steps.view(shape)
    return d, ok.index_select(dim, hi) & ok.index_select(dim, lo)


def depth_edges(log_depth: Float[Tensor, "H W"], valid: Tensor, clip: float = 1.0
                ) -> Float[Tensor, "H W"]:
    """The ``edge`` channel: ``|grad log z|`` by central differences, clipped to
    ``[0, clip]``, 0 where the pixel or a neighbour it uses has no depth."""
    gu, oku = _diff(log_depth, valid, 1)
    gv, okv = _diff(log_depth, valid, 0)
    edge = torch.where(valid & oku & okv, (gu ** 2 + gv ** 2).sqrt(), torch.zeros_like(gu))
    return edge.clamp(max=clip)


def geometry_features(pts_self: Float[Tensor, "H W 3"], conf: Float[Tensor, "H W"],
                      mask: Float[Tensor, "H W"], *, edge_clip: float = 1.0
                      ) -> Float[Tensor, "C H W"]:
    """The :data:`CHANNELS` of one frame (see the module docstring), ``(8, H, W)`` in the
    pointmap's dtype.

    Args:
        pts_self: ``(H, W, 3)`` the pointmap in the frame's own camera.
        conf: ``(H, W)`` its confidence (``>= 1``; other values are clamped to 1).
        mask: ``(H, W)`` the human-mask probability.
        edge_clip: the largest ``edge`` value.
    """
    if pts_self.ndim != 3 or pts_self.shape[-1] != 3:
        raise ValueError(f"geometry_features: pts_self must be (H, W, 3), got "
                         f"{tuple(pts_self.shape)}")
    H, W = pts_self.shape[:2]
    for name, t in (("conf", conf), ("mask", mask)):
        if tuple(t.shape) != (H, W):
            raise ValueError(f"geometry_features: {name} must be ({H}, {W}), got "
                             f"{tuple(t.shape)}")
    X = pts_self
    z = X[..., 2]
    valid = torch.isfinite(X).all(-1) & (z > 0)
    zs = torch.where(valid, z, torch.ones_like(z))
    logz = zs.log()
    med = logz[valid].median() if bool(valid.any()) else logz.new_zeros(())
    log_depth = torch.where(valid, logz - med, torch.zeros_like(logz))
    Xs = torch.where(valid[..., None], X, torch.zeros_like(X))
    du, oku = _diff(Xs, valid, 1)
    dv, okv = _diff(Xs, valid, 0)
    n = torch.linalg.cross(du, dv, dim=-1)
    norm = n.norm(dim=-1, keepdim=True)
    has = valid & oku & okv & (norm[..., 0] > 0)
    n = torch.where(has[..., None], n / norm.clamp(min=torch.finfo(X.dtype).tiny),
                    torch.zeros_like(n))
    facing = (n * Xs).sum(-1, keepdim=True)
    n = torch.where(facing > 0, -n, n)  # toward the camera (at the origin)
    edge = depth_edges(log_depth, valid, edge_clip)
    lc = conf.to(X.dtype).clamp(min=1.0).log()
    lc = lc - (lc[valid].median() if bool(valid.any()) else 0.0)
    lc = torch.where(valid, lc, torch.zeros_like(lc))
    return torch.stack((log_depth, n[..., 0], n[..., 1], n[..., 2], edge, lc,
                        mask.to(X.dtype), valid.to(X.dtype)))

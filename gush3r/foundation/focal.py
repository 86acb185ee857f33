"""Focal length from a camera-frame pointmap (DUSt3R's Weiszfeld estimator)."""

from __future__ import annotations

import torch
from torch import Tensor


def estimate_focal(pts_self: Tensor, iters: int = 10, min_fov_deg: float | None = None
                   ) -> Tensor:
    """Focal (pixels) that best reprojects each point onto its pixel, principal point at the
    image centre.

    Minimises ``sum_i |p_i - f (x_i / z_i, y_i / z_i)|`` (an L1 of reprojection distances) by
    Weiszfeld iterations from the least-squares start. Pixel ``(row i, col j)`` is at
    ``(j + 0.5, i + 0.5)`` and the principal point at ``(W / 2, H / 2)`` (our convention;
    DUSt3R uses integer pixel coordinates with the principal point at ``(W/2, H/2)``, half a
    pixel away).

    Args:
        pts_self: ``(B, H, W, 3)`` points in the camera frame.
        iters: Weiszfeld iterations (DUSt3R: 10).
        min_fov_deg: if given, clamp the focal so the field of view is at most this wide.

    Returns:
        ``(B,)`` focal lengths.
    """
    if pts_self.ndim != 4 or pts_self.shape[-1] != 3:
        raise ValueError(f"pts_self must be (B, H, W, 3), got {tuple(pts_self.shape)}")
    B, H, W, _ = pts_self.shape
    dt = torch.float64 if pts_self.dtype == torch.float64 else torch.float32
    ys = torch.arange(H, device=pts_self.device, dtype=dt) + 0.5 - H / 2
    xs = torch.arange(W, device=pts_self.device, dtype=dt) + 0.5 - W / 2
    pix = torch.stack(torch.meshgrid(xs, ys, indexing="xy"), dim=-1).reshape(1, -1, 2)
    pts = pts_self.reshape(B, -1, 3).to(dt)
    xy = (pts[..., :2] / pts[..., 2:3]).nan_to_num(nan=0.0, posinf=0.0, neginf=0.0)
    dot_xp = (xy * pix).sum(-1)
    dot_xx = xy.square().sum(-1)
    focal = dot_xp.mean(1) / dot_xx.mean(1).clamp(min=1e-12)
    for _ in range(iters):
        d = pix - focal.view(-1, 1, 1) * xy
        w = torch.rsqrt((d[..., 0].square() + d[..., 1].square()).clamp(min=1e-16))
        focal = (w * dot_xp).mean(1) / (w * dot_xx).mean(1).clamp(min=1e-12)
    if min_fov_deg is not None:
        fmin = max(H, W) / (2 * torch.tan(torch.deg2rad(torch.tensor(min_fov_deg / 2.0))))
        focal = focal.clamp(min=float(fmin))
    return focal.to(pts_self.dtype)


def intrinsics(focal: Tensor, height: int, width: int) -> Tensor:
    """``(B,)`` focal -> ``(B, 3, 3)`` K with the principal point at the image centre."""
    K = torch.zeros(focal.shape[0], 3, 3, dtype=focal.dtype, device=focal.device)
    K[:, 0, 0] = focal
    K[:, 1, 1] = focal
    K[:, 0, 2] = width / 2
    K[:, 1, 2] = height / 2
    K[:, 2, 2] = 1
    return K

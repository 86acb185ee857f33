"""Where a body is wrong: a predicted body's error split into its parts.

Root-aligned MPJPE (:func:`gush3r.eval.people.mpjpe`) measures the pose only: each body minus
its own root. What puts a person's Gaussians on the wrong pixels is the rest. For matched
bodies in the camera frame, :func:`placement_errors` reports, in millimetres per body:

- ``world``: the joints' mean error with no alignment (everything together);
- ``root``: the root's distance, split along the true root's viewing ray into ``depth``
  (signed: positive when the prediction is farther) and ``lateral`` (perpendicular to the
  ray: what shows as an image-plane offset), with ``depth_rel`` the depth error over the
  true root's distance and ``image_px`` the root's offset in pixels when ``K`` is given;
- ``orientation_deg``: the rotation that best aligns the root-relative joints (Kabsch), the
  body's global orientation error;
- ``mpjpe``: root aligned; ``mpjpe_rot``: root aligned then rotated by that rotation;
  ``pa_mpjpe``: with the best scale too (Procrustes). ``mpjpe - mpjpe_rot`` is what the global
  orientation costs, ``mpjpe_rot - pa_mpjpe`` the size, ``pa_mpjpe`` the articulation and shape.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor

__all__ = ["placement_errors", "pointmap_depth_scale", "silhouette_depth_scale",
           "summarise_placement"]


def _kabsch(p: Tensor, g: Tensor, scale: bool) -> tuple[Tensor, Tensor]:
    """Best rotation (and scale) taking centred ``p (N, J, 3)`` onto centred ``g``."""
    H = p.transpose(1, 2) @ g
    U, S, Vt = torch.linalg.svd(H)
    d = torch.sign(torch.linalg.det(Vt.transpose(1, 2) @ U.transpose(1, 2)))
    D = torch.diag_embed(torch.stack([torch.ones_like(d), torch.ones_like(d), d], -1))
    R = Vt.transpose(1, 2) @ D @ U.transpose(1, 2)
    if scale:
        s = (S * D.diagonal(dim1=1, dim2=2)).sum(-1) / (p ** 2).sum((1, 2)).clamp(min=1e-12)
    else:
        s = torch.ones(p.shape[0], dtype=p.dtype)
    return R, s


def placement_errors(pred_joints: Tensor | np.ndarray, gt_joints: Tensor | np.ndarray,
                     K: Tensor | np.ndarray | None = None, root: int = 0
                     ) -> dict[str, Tensor]:
    """The error parts of matched bodies (see the module docstring).

    Args:
        pred_joints, gt_joints: ``(N, J, 3)`` camera-frame joints, metres.
        K: ``(3, 3)`` intrinsics for ``image_px`` (None: not reported).
        root: the root joint's index.

    Returns:
        ``{name: (N,) float64}``, millimetres except ``depth_rel`` (a ratio), ``image_px``
        (pixels) and ``orientation_deg`` (degrees).
    """
    p = torch.as_tensor(pred_joints, dtype=torch.float64)
    g = torch.as_tensor(gt_joints, dtype=torch.float64)
    if p.ndim != 3 or p.shape[-1] != 3 or p.shape != g.shape:
        raise ValueError(f"placement_errors: pred_joints {tuple(p.shape)} and gt_joints "
                         f"{tuple(g.shape)} must be the same (N, J, 3)")
    if not 0 <= root < p.shape[1]:
        raise ValueError(f"placement_errors: root {root} is not a joint of {p.shape[1]}")
    mm = 1000.0
    pr, gr = p[:, root], g[:, root]
    ray = gr / gr.norm(dim=-1, keepdim=True).clamp(min=1e-12)
    delta = pr - gr
    along = (delta * ray).sum(-1)
    lateral = (delta - along[:, None] * ray).norm(dim=-1)
    pc, gc = p - pr[:, None], g - gr[:, None]
    R, _ = _kabsch(pc, gc, scale=False)
    Rs, s = _kabsch(pc, gc, scale=True)
    rot = pc @ R.transpose(1, 2)
    sim = s[:, None, None] * (pc @ Rs.transpose(1, 2))
    cos = ((R.diagonal(dim1=1, dim2=2).sum(-1) - 1) / 2).clamp(-1, 1)
    out = {
        "world": (p - g).norm(dim=-1).mean(-1) * mm,
        "root": delta.norm(dim=-1) * mm,
        "depth": along * mm,
        "depth_rel": along / gr.norm(dim=-1).clamp(min=1e-12),
        "lateral": lateral * mm,
        "orientation_deg": torch.rad2deg(torch.arccos(cos)),
        "mpjpe": (pc - gc).norm(dim=-1).mean(-1) * mm,
        "mpjpe_rot": (rot - gc).norm(dim=-1).mean(-1) * mm,
        "pa_mpjpe": (sim - gc).norm(dim=-1).mean(-1) * mm,
    }
    if K is not None:
        Kd = torch.as_tensor(K, dtype=torch.float64)

        def uv(x: Tensor) -> Tensor:
            return (x[:, :2] / x[:, 2:3]) * Kd.diagonal()[:2] + Kd[:2, 2]

        out["image_px"] = (uv(pr) - uv(gr)).norm(dim=-1)
    return out


def summarise_placement(parts: dict[str, Tensor]) -> dict[str, float]:
    """Means of :func:`placement_errors`' parts (``depth``: its mean absolute value, and the
    signed mean as ``depth_signed``; ``depth_rel`` likewise), with ``count``."""
    if not parts:
        return {"count": 0}
    n = int(next(iter(parts.values())).numel())
    out: dict[str, float] = {"count": n}
    for k, v in parts.items():
        v = v.double()
        if k in ("depth", "depth_rel"):
            out[k] = float(v.abs().mean()) if n else math.nan
            out[k + "_signed"] = float(v.mean()) if n else math.nan
        else:
            out[k] = float(v.mean()) if n else math.nan
    return out


def pointmap_depth_scale(vertices: Tensor, pts_self: Tensor, mask: Tensor, K: Tensor, *,
                         threshold: float = 0.5, min_pixels: int = 20,
                         max_change: float = 0.5) -> tuple[Tensor, Tensor]:
    """How far each body is from where the pointmap sees it (see the module docstring).

    Args:
        vertices: ``(P, V, 3)`` the bodies' vertices in the camera frame.
        pts_self: ``(H, W, 3)`` the pointmap in the same camera (depth ``z``; <= 0: none).
        mask: ``(H, W)`` human-mask probability (or bool).
        K: ``(3, 3)`` intrinsics of the pointmap's pixels.
        threshold: a mask pixel counts above it.
        min_pixels: a body with fewer usable pixels keeps its distance (scale 1).
        max_change: the scale is kept within ``[1 - x, 1 + x]`` (a wild pointmap moves a
            body at most that much).

    Returns:
        ``scale (P,)`` float64 (multiply the body's camera-frame position by it) and
        ``pixels (P,)`` int64, the pixels it was measured on.
    """
    if vertices.ndim != 3 or vertices.shape[-1] != 3:
        raise ValueError(f"pointmap_depth_scale: vertices must be (P, V, 3), got "
                         f"{tuple(vertices.shape)}")
    H, W = pts_self.shape[:2]
    if tuple(mask.shape[-2:]) != (H, W):
        raise ValueError(f"pointmap_depth_scale: mask {tuple(mask.shape)} is not the "
                         f"pointmap's {H}x{W}")
    P, V, _ = vertices.shape
    v = vertices.detach().double()
    Kd = K.detach().double().to(v.device)
    z = v[..., 2]
    zs = z.clamp(min=1e-6)
    col = (Kd[0, 0] * v[..., 0] / zs + Kd[0, 2]).floor().long()
    row = (Kd[1, 1] * v[..., 1] / zs + Kd[1, 2]).floor().long()
    ok = (z > 1e-6) & (col >= 0) & (col < W) & (row >= 0) & (row < H)
    scale = torch.ones(P, dtype=torch.float64)
    count = torch.zeros(P, dtype=torch.int64)
    if P == 0 or not bool(ok.any()):
        return scale, count
    person = torch.arange(P, device=v.device)[:, None].expand(P, V)[ok]
    pix = (row * W + col)[ok]
    zv = z[ok]
    zbuf = torch.full((H * W,), float("inf"), dtype=torch.float64, device=v.device)
    zbuf = zbuf.scatter_reduce(0, pix, zv, reduce="amin")
    win = zv <= zbuf[pix]
    owner = torch.full((H * W,), -1, dtype=torch.int64, device=v.device)
    owner[pix[win]] = person[win]
    zpm = pts_self[..., 2].detach().double().reshape(-1).to(v.device)
    usable = (mask.detach().double().reshape(-1).to(v.device) > threshold) & (zpm > 0) \
        & torch.isfinite(zpm)
    for k in range(P):
        sel = usable & (owner == k)
        n = int(sel.sum())
        count[k] = n
        if n >= min_pixels:
            ratio = zpm[sel] / zbuf[sel]
            scale[k] = float(ratio.median().clamp(1 - max_change, 1 + max_change))
    return scale, count


def _splat(uv: Tensor, H: int, W: int, radius: int) -> Tensor:
    """``(H, W)`` bool: the pixels within ``radius`` of the points ``uv (N, 2)``."""
    img = torch.zeros(H * W, dtype=torch.bool, device=uv.device)
    col, row = uv[:, 0].floor().long(), uv[:, 1].floor().long()
    ok = (col >= 0) & (col < W) & (row >= 0) & (row < H)
    img[(row * W + col)[ok]] = True
    img = img.view(1, 1, H, W).float()
    if radius > 0:
        img = torch.nn.functional.max_pool2d(img, 2 * radius + 1, 1, radius)
    return img[0, 0] > 0


def silhouette_depth_scale(vertices: Tensor, mask: Tensor, K: Tensor, root: Tensor, *,
                           scales: Tensor | None = None, threshold: float = 0.5,
                           radius: int = 0, min_pixels: int = 20) -> tuple[Tensor, Tensor]:
    """The distance at which each body's silhouette best fits the human mask.

    Each body is moved along its root's viewing ray (root ``r`` to ``s r``, its size kept: the
    root's pixel stays, the silhouette shrinks as ``s`` grows) for every candidate ``s``, its
    vertices splatted (``radius`` pixels) into a silhouette, and scored by the F1 of
    silhouette against the mask pixels inside the union of the candidate silhouettes' boxes
    (pixels another body covers nearer the camera are left out of both). The best ``s`` wins.

    Args:
        vertices: ``(P, V, 3)`` camera-frame vertices; root: ``(P, 3)`` their roots.
        mask: ``(H, W)`` human-mask probability; K: ``(3, 3)``.
        scales: the candidates (default: 25 from 0.6 to 1.67, log-spaced).
        min_pixels: a body whose best silhouette holds fewer mask pixels keeps scale 1.

    Returns:
        ``scale (P,)`` float64 and ``f1 (P,)`` the best fit's score (0 when not measured).
    """
    P = vertices.shape[0]
    H, W = mask.shape[-2:]
    if scales is None:
        scales = torch.logspace(-0.2218, 0.2218, 25, base=10.0, dtype=torch.float64)
    v = vertices.detach().double()
    r = root.detach().double().to(v.device)
    Kd = K.detach().double().to(v.device)
    m = mask.detach().double().to(v.device) > threshold
    best = torch.ones(P, dtype=torch.float64)
    score = torch.zeros(P, dtype=torch.float64)

    def project(x: Tensor) -> Tensor:
        z = x[..., 2:3].clamp(min=1e-6)
        return x[..., :2] / z * Kd.diagonal()[:2] + Kd[:2, 2]

    for k in range(P):
        sils = []
        for s in scales:
            x = v[k] + (float(s) - 1.0) * r[k]
            if bool((x[:, 2] <= 1e-6).any()):
                sils.append(None)
                continue
            sils.append(_splat(project(x), H, W, radius))
        shown = [t for t in sils if t is not None]
        if not shown:
            continue
        box = torch.zeros(H, W, dtype=torch.bool)
        union = torch.stack(shown).any(0)
        rows, cols = torch.nonzero(union, as_tuple=True)
        if rows.numel() == 0:
            continue
        box[rows.min():rows.max() + 1, cols.min():cols.max() + 1] = True
        target = m & box
        for s, sil in zip(scales, sils, strict=True):
            if sil is None:
                continue
            tp = int((sil & target).sum())
            if tp < min_pixels:
                continue
            f1 = 2 * tp / (int(sil.sum()) + int(target.sum()))
            if f1 > score[k]:
                score[k], best[k] = f1, float(s)
    return best, score

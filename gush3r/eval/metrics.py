"""Image metrics: PSNR, SSIM, LPIPS, and LPIPS on regions (masked, partial LPIPS of eq. 11).

Images are ``(H, W, 3)`` or ``(B, H, W, 3)`` float in ``[0, 1]`` (the layout
:func:`~gush3r.render.rasterize` returns); masks are boolean ``(H, W)`` or ``(B, H, W)``.
Every function returns one number per image: ``(B,)``, or a 0-dim tensor for unbatched
input. All are differentiable (they double as losses); an empty mask gives NaN (a metric
over no pixels), never a silent 0.
"""

from __future__ import annotations

import torch
from torch import Tensor

from gush3r.eval.lpips import LPIPS
from gush3r.image_metrics import (  # noqa: F401 - the image metrics live a floor below
    SSIM_C1,
    SSIM_C2,
    _images,
    _mask,
    _unbatch,
    gaussian_window,
    mask_box,
    psnr,
    ssim,
)

__all__ = [
    "LPIPS",
    "body_region_boxes",
    "crop_box",
    "mask_box",
    "masked_lpips",
    "partial_lpips",
    "psnr",
    "ssim",
]

# ------------------------------------------------------------------------------ regions


def _grow(lo: int, hi: int, size: int, limit: int) -> tuple[int, int]:
    """Grow ``[lo, hi)`` about its centre to at least ``size`` pixels inside ``[0, limit)``."""
    if hi - lo >= size:
        return lo, hi
    lo = max(0, min((lo + hi) // 2 - size // 2, limit - size))
    return lo, min(limit, lo + size)


def crop_box(box: tuple[int, int, int, int], width: int, height: int, min_size: int = 32
             ) -> tuple[int, int, int, int]:
    """Clip a box ``(x0, y0, x1, y1)`` to the image and grow it about its centre to at least
    ``min_size`` pixels per side (LPIPS needs 32: AlexNet's strides leave nothing of less)."""
    if width < min_size or height < min_size:
        raise ValueError(f"region LPIPS needs images of at least {min_size}x{min_size} "
                         f"pixels, got {width}x{height}")
    x0, y0, x1, y1 = (int(v) for v in box)
    x0, x1 = max(0, x0), min(width, x1)
    y0, y1 = max(0, y0), min(height, y1)
    if x1 <= x0 or y1 <= y0:
        raise ValueError(f"crop_box: box {box} does not overlap the {width}x{height} image")
    x0, x1 = _grow(x0, x1, min_size, width)
    y0, y1 = _grow(y0, y1, min_size, height)
    return x0, y0, x1, y1


def masked_lpips(lpips: LPIPS, pred: Tensor, target: Tensor, mask: Tensor,
                 min_size: int = 32) -> Tensor:
    """LPIPS of a region: each image is cropped to the bounding box of its mask (grown to at
    least ``min_size`` pixels per side, inside the image), and inside that box the pixels
    outside the mask are taken from the target, so only the region differs.

    Args:
        lpips: an :class:`LPIPS` network.
        pred, target: ``(H, W, 3)`` or ``(B, H, W, 3)``.
        mask: ``(H, W)`` or ``(B, H, W)`` bool, the region.

    Returns:
        ``(B,)`` (0-dim for unbatched input); NaN for an empty mask.
    """
    a, b, batched = _images(pred, target, "masked_lpips")
    m = _mask(mask, a.shape, "masked_lpips")
    H, W = a.shape[1:3]
    out = []
    for i in range(a.shape[0]):
        box = mask_box(m[i])
        if box is None:
            out.append(a.new_tensor(float("nan")))
            continue
        x0, y0, x1, y1 = crop_box(box, W, H, min_size)
        comp = torch.where(m[i, y0:y1, x0:x1, None], a[i, y0:y1, x0:x1], b[i, y0:y1, x0:x1])
        out.append(lpips(comp, b[i, y0:y1, x0:x1]).to(a.dtype))
    return _unbatch(torch.stack(out), batched)


def partial_lpips(lpips: LPIPS, pred: Tensor, target: Tensor,
                  boxes: dict[str, Tensor | None] | None = None, min_size: int = 32) -> Tensor:
    """The partial LPIPS of GUSH3R's eq. 11: ``LPIPS(I_hat, I) + sum_r LPIPS(crop_r(I_hat),
    crop_r(I))`` over the regions ``r`` (upper body and face, :func:`body_region_boxes`).

    Args:
        lpips: an :class:`LPIPS` network.
        pred, target: ``(H, W, 3)`` or ``(B, H, W, 3)``.
        boxes: region name -> ``(B, 4)`` integer boxes ``(x0, y0, x1, y1)`` (or ``(4,)`` for
            unbatched input); a box with ``x1 <= x0`` or ``y1 <= y0`` (a region not in view)
            adds nothing. Crops are clipped and grown to ``min_size`` (:func:`crop_box`).

    Returns:
        ``(B,)`` (0-dim for unbatched input).
    """
    a, b, batched = _images(pred, target, "partial_lpips")
    H, W = a.shape[1:3]
    total = lpips(a, b).to(a.dtype)
    for name, bx in (boxes or {}).items():
        if bx is None:
            continue
        bx = torch.as_tensor(bx).reshape(-1, 4)
        if bx.shape[0] != a.shape[0]:
            raise ValueError(f"partial_lpips: boxes[{name!r}] has {bx.shape[0]} rows for "
                             f"{a.shape[0]} images")
        terms = []
        for i, (x0, y0, x1, y1) in enumerate(bx.tolist()):
            if min(x1, W) <= max(x0, 0) or min(y1, H) <= max(y0, 0):
                terms.append(a.new_zeros(()))
                continue
            c = crop_box((x0, y0, x1, y1), W, H, min_size)
            sl = (slice(c[1], c[3]), slice(c[0], c[2]))
            terms.append(lpips(a[i][sl], b[i][sl]).to(a.dtype))
        total = total + torch.stack(terms)
    return _unbatch(total, batched)


#: joint-name fragments of the regions (SMPL, SMPL-X and Anny names all match)
UPPER_BODY_KEYS = ("pelvis", "root", "spine", "neck", "head", "collar", "clavicle", "shoulder",
                   "elbow", "upperarm", "lowerarm", "wrist", "jaw", "eye")
FACE_KEYS = ("head", "eye", "jaw")


def _joints_with(names: list[str], keys: tuple[str, ...]) -> list[int]:
    return [i for i, n in enumerate(names) if any(k in n.lower() for k in keys)]


def body_region_boxes(joints_uv: Tensor, joint_names: list[str], *, margin: float = 0.15,
                      face_scale: float = 2.5) -> dict[str, Tensor]:
    """Upper-body and face boxes from projected body joints (the crops of eq. 11).

    Rules (the paper does not give them; ours): the **face** box is a square centred on the
    mean of the head, eye and jaw joints, of side ``face_scale`` times the head-to-neck
    distance in the image (the mean of the neck joints); the **upper-body** box is the
    bounding box of the pelvis, spine, neck, head, collar/clavicle, shoulder, arm and wrist
    joints, grown by ``margin`` of its size on every side, joined with the face box. Works
    with SMPL, SMPL-X and Anny joint names. Boxes are not clipped (see :func:`crop_box`).

    Args:
        joints_uv: ``(B, J, 2)`` pixel positions of the joints.
        joint_names: the body model's ``J`` joint names.

    Returns:
        ``{"upper": (B, 4), "face": (B, 4)}`` int64 boxes ``(x0, y0, x1, y1)``.
    """
    if joints_uv.ndim != 3 or joints_uv.shape[-1] != 2 or joints_uv.shape[1] != len(joint_names):
        raise ValueError(f"body_region_boxes: joints_uv must be (B, {len(joint_names)}, 2), got "
                         f"{tuple(joints_uv.shape)}")
    upper = _joints_with(joint_names, UPPER_BODY_KEYS)
    face = _joints_with(joint_names, FACE_KEYS)
    neck = _joints_with(joint_names, ("neck",))
    head = [i for i, n in enumerate(joint_names) if n.lower() == "head"] or face[:1]
    if not face or not neck or not head:
        raise ValueError("body_region_boxes: the joint names have no head/neck joints "
                         f"(got {joint_names[:6]}...)")
    uv = joints_uv.detach().double()
    centre = uv[:, face].mean(1)
    half = face_scale / 2 * (uv[:, head[0]] - uv[:, neck].mean(1)).norm(dim=-1)
    face_box = torch.cat([centre - half[:, None], centre + half[:, None]], -1)
    lo, hi = uv[:, upper].amin(1), uv[:, upper].amax(1)
    grow = margin * (hi - lo)
    up = torch.cat([torch.minimum(lo - grow, face_box[:, :2]),
                    torch.maximum(hi + grow, face_box[:, 2:])], -1)

    def as_int(box: Tensor) -> Tensor:
        return torch.cat([box[:, :2].floor(), box[:, 2:].ceil()], -1).long()

    return {"upper": as_int(up), "face": as_int(face_box)}

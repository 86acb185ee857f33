"""Image metrics: PSNR, SSIM, LPIPS, and LPIPS on regions (masked, partial LPIPS of eq. 11).

Images are ``(H, W, 3)`` or ``(B, H, W, 3)`` float in ``[0, 1]`` (the layout
:func:`~gush3r.render.rasterize` returns); masks are boolean ``(H, W)`` or ``(B, H, W)``.
Every function returns one number per image: ``(B,)``, or a 0-dim tensor for unbatched
input. All are differentiable (they double as losses); an empty mask gives NaN (a metric
over no pixels), never a silent 0.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from gush3r.eval.lpips import LPIPS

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

#: SSIM constants of Wang et al. 2004 for a data range of 1 (as 3DGS uses them)
SSIM_C1 = 0.01**2
SSIM_C2 = 0.03**2


def _images(pred: Tensor, target: Tensor, fn: str) -> tuple[Tensor, Tensor, bool]:
    """Check and batch two images: ``(B, H, W, 3)`` each, and whether input was batched."""
    for name, x in (("pred", pred), ("target", target)):
        if not isinstance(x, Tensor) or x.ndim not in (3, 4) or x.shape[-1] != 3:
            shape = tuple(x.shape) if isinstance(x, Tensor) else type(x).__name__
            raise ValueError(f"{fn}: {name} must be (H, W, 3) or (B, H, W, 3), got {shape}")
        if not x.is_floating_point():
            raise ValueError(f"{fn}: {name} must be float in [0, 1], got {x.dtype}")
    if pred.shape != target.shape:
        raise ValueError(f"{fn}: pred {tuple(pred.shape)} and target {tuple(target.shape)} "
                         f"differ in shape")
    batched = pred.ndim == 4
    if not batched:
        pred, target = pred[None], target[None]
    return pred, target.to(pred), batched


def _mask(mask: Tensor | None, shape: torch.Size, fn: str) -> Tensor | None:
    """``(H, W)`` / ``(B, H, W)`` boolean mask -> ``(B, H, W)`` bool, or None."""
    if mask is None:
        return None
    B, H, W = shape[:3]
    if not isinstance(mask, Tensor) or mask.shape not in ((H, W), (B, H, W)):
        got = tuple(mask.shape) if isinstance(mask, Tensor) else type(mask).__name__
        raise ValueError(f"{fn}: mask must be ({H}, {W}) or ({B}, {H}, {W}), got {got}")
    if mask.dtype != torch.bool:
        raise ValueError(f"{fn}: mask must be boolean, got {mask.dtype}")
    return mask.expand(B, H, W)


def _unbatch(x: Tensor, batched: bool) -> Tensor:
    return x if batched else x[0]


def psnr(pred: Tensor, target: Tensor, mask: Tensor | None = None) -> Tensor:
    """Peak signal-to-noise ratio in dB for a data range of 1: ``-10 log10(MSE)``.

    The MSE is taken over every pixel and channel of each image, or over the channels of the
    masked pixels only. Identical images give ``inf``; an empty mask gives NaN.

    Args:
        pred, target: ``(H, W, 3)`` or ``(B, H, W, 3)``.
        mask: optional ``(H, W)`` or ``(B, H, W)`` bool.

    Returns:
        ``(B,)`` (0-dim for unbatched input), in the dtype of ``pred``.
    """
    a, b, batched = _images(pred, target, "psnr")
    m = _mask(mask, a.shape, "psnr")
    se = (a - b).pow(2).sum(-1)  # (B, H, W)
    if m is None:
        mse = se.flatten(1).mean(1) / 3.0
    else:
        w = m.to(se.dtype)
        n = w.flatten(1).sum(1)
        mse = (se * w).flatten(1).sum(1) / (3.0 * n)  # 0/0 = NaN for an empty mask
    return _unbatch(-10.0 * torch.log10(mse), batched)


def gaussian_window(size: int = 11, sigma: float = 1.5, dtype=torch.float64) -> Tensor:
    """``(size, size)`` normalised 2D Gaussian window (the outer product of 1D ones)."""
    x = torch.arange(size, dtype=torch.float64) - (size - 1) / 2
    g = torch.exp(-(x**2) / (2 * sigma**2))
    g = g / g.sum()
    return (g[:, None] * g[None, :]).to(dtype)


def ssim(pred: Tensor, target: Tensor, mask: Tensor | None = None, *, padding: str = "same",
         window_size: int = 11, sigma: float = 1.5) -> Tensor:
    """Structural similarity (Wang et al. 2004) as 3DGS computes it for NVS papers.

    Local means, variances and covariance come from an ``11 x 11`` Gaussian window (sigma
    1.5) per channel; the SSIM map ``(2 mu_x mu_y + C1)(2 s_xy + C2) / ((mu_x^2 + mu_y^2 +
    C1)(s_x^2 + s_y^2 + C2))`` with ``C1 = 0.01^2``, ``C2 = 0.03^2`` is averaged over the
    three channels and then over the pixels.

    Args:
        pred, target: ``(H, W, 3)`` or ``(B, H, W, 3)``.
        mask: optional ``(H, W)`` / ``(B, H, W)`` bool: the **SSIM map averaged over the
            masked pixels** (the windows still see the unmasked neighbours); NaN if empty.
        padding: ``"same"`` (default): the filters zero-pad the image by ``window_size // 2``
            and the map has the image's size, exactly 3DGS's ``ssim`` (``utils/loss_utils``)
            that GUSH3R-style NVS tables report; ``"valid"``: no padding, the map covers the
            pixels whose window lies inside the image (scikit-image's
            ``structural_similarity(gaussian_weights=True, sigma=1.5,
            use_sample_covariance=False)`` and ``pytorch_msssim.ssim``); the mask is cropped
            the same way.

    Returns:
        ``(B,)`` (0-dim for unbatched input).
    """
    if padding not in ("same", "valid"):
        raise ValueError(f"ssim: padding must be 'same' or 'valid', got {padding!r}")
    a, b, batched = _images(pred, target, "ssim")
    m = _mask(mask, a.shape, "ssim")
    x, y = a.permute(0, 3, 1, 2), b.permute(0, 3, 1, 2)  # (B, 3, H, W)
    if padding == "valid" and min(x.shape[-2:]) < window_size:
        raise ValueError(f"ssim: images of {x.shape[-1]}x{x.shape[-2]} are smaller than the "
                         f"{window_size}x{window_size} window (use padding='same')")
    win = gaussian_window(window_size, sigma, x.dtype).to(x.device).expand(3, 1, -1, -1)
    pad = window_size // 2 if padding == "same" else 0

    def filt(z: Tensor) -> Tensor:
        return F.conv2d(z, win, padding=pad, groups=3)

    mu_x, mu_y = filt(x), filt(y)
    s_xx = filt(x * x) - mu_x * mu_x
    s_yy = filt(y * y) - mu_y * mu_y
    s_xy = filt(x * y) - mu_x * mu_y
    num = (2 * mu_x * mu_y + SSIM_C1) * (2 * s_xy + SSIM_C2)
    den = (mu_x * mu_x + mu_y * mu_y + SSIM_C1) * (s_xx + s_yy + SSIM_C2)
    smap = (num / den).mean(1)  # (B, H', W')
    if m is None:
        return _unbatch(smap.flatten(1).mean(1), batched)
    if pad == 0:
        r = window_size // 2
        m = m[:, r:m.shape[1] - r, r:m.shape[2] - r]
    w = m.to(smap.dtype)
    return _unbatch((smap * w).flatten(1).sum(1) / w.flatten(1).sum(1), batched)


# ------------------------------------------------------------------------------ regions


def mask_box(mask: Tensor) -> tuple[int, int, int, int] | None:
    """Bounding box ``(x0, y0, x1, y1)`` (half-open, pixels) of a ``(H, W)`` bool mask, or
    None when it is empty."""
    ys = torch.nonzero(mask.any(1)).flatten()
    xs = torch.nonzero(mask.any(0)).flatten()
    if len(ys) == 0:
        return None
    return int(xs[0]), int(ys[0]), int(xs[-1]) + 1, int(ys[-1]) + 1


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

"""Frame preprocessing exactly as Human3R's demo does it.

CUT3R input: the long edge resized to ``size`` (LANCZOS when shrinking, BICUBIC otherwise; new
size ``round(dim * size / long)``), then a centre crop to multiples of 16 (half-width
``((2 cx) // 16) * 8`` with ``cx = W // 2``; a square image becomes 4:3), normalised to [-1, 1].
``size == 224`` instead resizes the short edge to 224 and crops a square.

MHMR input: the [-1, 1] image fitted into a ``res x res`` square (bilinear, no antialias, new
size ``int(dim * min(res/H, res/W))``) and padded with -1, centred.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image
from torch import Tensor

from gush3r.data.transforms import crop_intrinsics, resize_nearest, scale_intrinsics

__all__ = ["NetworkCrop", "PreparedFrame", "mhmr_mask_to_image", "pad_to_square", "prepare_frame"]


@dataclass(frozen=True)
class NetworkCrop:
    """How a ``source_size`` frame became the network image: resized to ``resized_size``
    then cropped at ``crop_box`` to ``size`` (sizes ``(height, width)``, ``crop_box``
    ``(left, top)`` in the resized image). The one description of that mapping: the prepared
    frame's (:attr:`PreparedFrame.crop`), the oracle prior's, ``cameras.json``'s
    ``network_crop`` (:meth:`to_json`)."""

    source_size: tuple[int, int]
    resized_size: tuple[int, int]
    crop_box: tuple[int, int]
    size: tuple[int, int]

    @classmethod
    def centred(cls, source_size: tuple[int, int], size: tuple[int, int]) -> NetworkCrop:
        """The centred crop of a ``source_size`` frame to ``size``, without resizing."""
        (H0, W0), (H, W) = source_size, size
        return cls((H0, W0), (H0, W0), ((W0 - W) // 2, (H0 - H) // 2), (H, W))

    def apply(self, values: Tensor) -> Tensor:
        """``(H0, W0)`` map (depth, mask) -> ``(H, W)`` in the network's pixels, nearest
        pixel centre (no depth value or instance id is invented)."""
        if values.ndim != 2 or tuple(values.shape) != tuple(self.source_size):
            raise ValueError(f"NetworkCrop.apply: map of {tuple(values.shape)}, expected "
                             f"{tuple(self.source_size)}")
        Hr, Wr = self.resized_size
        v = resize_nearest(values, Wr, Hr)
        x0, y0 = self.crop_box
        H, W = self.size
        return v[y0:y0 + H, x0:x0 + W]

    def map_pixels(self, uv: Tensor) -> Tensor:
        """``(N, 2)`` pixel positions ``(x, y)`` in the source frame -> the network image's
        (pixel centres at +0.5 in both)."""
        H0, W0 = self.source_size
        Hr, Wr = self.resized_size
        scale = uv.new_tensor([Wr / W0, Hr / H0])
        return uv * scale - uv.new_tensor(self.crop_box, dtype=uv.dtype)

    def intrinsics(self, K: Tensor) -> Tensor:
        """``(..., 3, 3)`` intrinsics of the source frame -> the network image's."""
        (H0, W0), (Hr, Wr), (x0, y0) = self.source_size, self.resized_size, self.crop_box
        return crop_intrinsics(scale_intrinsics(K, Wr / W0, Hr / H0), x0, y0)

    def to_json(self) -> dict:
        """``{"source_size": [W0, H0], "resized_size": [Wr, Hr], "crop_box": [left, top]}``
        (widths first, as ``cameras.json`` and :mod:`gush3r.app.videos` read it)."""
        (H0, W0), (Hr, Wr) = self.source_size, self.resized_size
        return {"source_size": [W0, H0], "resized_size": [Wr, Hr],
                "crop_box": list(self.crop_box)}


@dataclass
class PreparedFrame:
    """One frame ready for the network.

    Attributes:
        img: ``(1, 3, H, W)`` in [-1, 1], H and W multiples of 16.
        img_mhmr: ``(1, 3, R, R)`` in [-1, 1], padded with -1.
        source_size: ``(height, width)`` of the frame as given.
        resized_size: ``(height, width)`` after resizing, before the crop.
        crop_box: ``(left, top)`` of the crop in the resized image.
        mhmr_box: ``(left, top, width, height)`` of the image inside the MHMR square.
    """

    img: Tensor
    img_mhmr: Tensor
    source_size: tuple[int, int]
    resized_size: tuple[int, int]
    crop_box: tuple[int, int]
    mhmr_box: tuple[int, int, int, int]

    @property
    def size(self) -> tuple[int, int]:
        """``(H, W)`` of the network image."""
        return int(self.img.shape[-2]), int(self.img.shape[-1])

    def rgb01(self) -> Tensor:
        """``(1, 3, H, W)`` in [0, 1]."""
        return self.img * 0.5 + 0.5

    @property
    def crop(self) -> NetworkCrop:
        """How the frame became the network image."""
        return NetworkCrop(self.source_size, self.resized_size, self.crop_box, self.size)


def _to_pil(frame) -> Image.Image:
    if hasattr(frame, "rgb") and not isinstance(frame, np.ndarray):  # a data.video.VideoFrame
        frame = frame.rgb
    if isinstance(frame, Image.Image):
        return frame.convert("RGB")
    arr = frame.detach().cpu().numpy() if isinstance(frame, Tensor) else np.asarray(frame)
    if arr.ndim != 3 or arr.shape[-1] != 3:
        raise ValueError(f"a frame must be (H, W, 3) RGB, got shape {arr.shape}")
    if arr.dtype == np.uint8:
        return Image.fromarray(arr)
    if np.issubdtype(arr.dtype, np.floating):
        if not np.isfinite(arr).all():
            raise ValueError("frame has non-finite values")
        if arr.min() < 0 or arr.max() > 1:
            raise ValueError(f"float frames must be in [0, 1], got "
                             f"[{arr.min():.3g}, {arr.max():.3g}]")
        return Image.fromarray(np.round(arr * 255).astype(np.uint8))
    raise ValueError(f"unsupported frame dtype {arr.dtype}; give uint8 or float in [0, 1]")


def _resize_long(img: Image.Image, long_edge: int) -> Image.Image:
    S = max(img.size)
    interp = Image.LANCZOS if S > long_edge else Image.BICUBIC
    new = tuple(int(round(x * long_edge / S)) for x in img.size)
    return img.resize(new, interp)


def pad_to_square(img: Tensor, res: int) -> tuple[Tensor, tuple[int, int, int, int]]:
    """Fit ``(B, 3, H, W)`` into ``res x res`` (bilinear) and pad with -1, centred.

    Returns the padded image and ``(left, top, width, height)`` of the image inside it."""
    _, _, H, W = img.shape
    s = min(res / H, res / W)
    nh, nw = int(H * s), int(W * s)
    out = F.interpolate(img, size=(nh, nw), mode="bilinear", align_corners=False)
    top, left = (res - nh) // 2, (res - nw) // 2
    out = F.pad(out, (left, res - nw - left, top, res - nh - top), value=-1.0)
    return out, (left, top, nw, nh)


def prepare_frame(frame, size: int = 512, mhmr_res: int = 896, square_ok: bool = False
                  ) -> PreparedFrame:
    """Preprocess one RGB frame.

    Args:
        frame: ``(H, W, 3)`` uint8 or float in [0, 1] (numpy, torch), a PIL image, or a
            :class:`gush3r.data.video.VideoFrame` (what ``open_frames`` yields).
        size: long edge of the network image (the demo's ``--size``, 512).
        mhmr_res: side of the human branch's square input (the model's ``mhmr_img_res``).
        square_ok: keep square images square (the demo turns them 4:3).
    """
    img = _to_pil(frame)
    W1, H1 = img.size
    if min(W1, H1) < 16:
        raise ValueError(f"frame of {W1}x{H1} pixels is too small (min 16)")
    if size == 224:
        img = _resize_long(img, round(size * max(W1 / H1, H1 / W1)))
    else:
        img = _resize_long(img, size)
    W, H = img.size
    cx, cy = W // 2, H // 2
    if size == 224:
        half = min(cx, cy)
        box = (cx - half, cy - half, cx + half, cy + half)
    else:
        halfw, halfh = ((2 * cx) // 16) * 8, ((2 * cy) // 16) * 8
        if not square_ok and W == H:
            halfh = 3 * halfw / 4
        box = (cx - halfw, cy - halfh, cx + halfw, cy + halfh)
    if box[2] - box[0] < 16 or box[3] - box[1] < 16:
        raise ValueError(f"frame of {W1}x{H1} pixels: its aspect ratio leaves a crop of "
                         f"{int(box[2] - box[0])}x{int(box[3] - box[1])} at size {size} "
                         "(needs at least 16x16)")
    cropped = img.crop(box)
    arr = torch.from_numpy(np.asarray(cropped, dtype=np.uint8).copy())
    x = arr.permute(2, 0, 1).float().div(255.0)
    x = ((x - 0.5) / 0.5)[None]
    mhmr, mbox = pad_to_square(x, mhmr_res)
    return PreparedFrame(img=x, img_mhmr=mhmr, source_size=(H1, W1), resized_size=(H, W),
                         crop_box=(int(box[0]), int(box[1])), mhmr_box=mbox)


def mhmr_mask_to_image(mask: Tensor, box: tuple[int, int, int, int], size: tuple[int, int]
                       ) -> Tensor:
    """A ``(B, R, R)`` map over the MHMR square -> ``(B, H, W)`` over the network image."""
    left, top, w, h = box
    crop = mask[:, top:top + h, left:left + w][:, None]
    return F.interpolate(crop, size=size, mode="bilinear", align_corners=False)[:, 0]

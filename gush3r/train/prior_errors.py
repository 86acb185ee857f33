"""A prior's errors, simulated on the ground truth (issue [any-prior], first part).

Decoders that must work on any prior train on the oracle's true geometry made as wrong as a
prior would make it. :class:`PriorErrors` holds the magnitudes; :func:`simulate_errors`
applies one draw of them to a :class:`~gush3r.foundation.prior.PriorFrame`, in this order:

1. **depth**: every camera-frame point moves along its ray, its depth times ``s * exp(w)``:
   ``log s ~ N(0, depth_scale)`` once per frame, and ``w`` a smooth warp, a
   ``warp_cells x warp_cells`` grid of ``N(0, depth_warp)`` values upsampled bicubically
   (a prior's low-frequency depth errors);
2. **edges**: the log depth blurred by a Gaussian of ``edge_blur`` pixels over the valid
   pixels (what a prior does across occlusions: points strung between the fore- and the
   background);
3. **camera**: the camera moved in its own frame by a rotation of ``N(0, camera_rotation)``
   degrees per axis and a translation of ``N(0, camera_translation)`` times the median depth
   per axis; the world pointmap is the camera-frame one moved by the new camera;
4. **confidence**: ``conf' = 1 + (conf - 1) exp(n)``, ``n ~ N(0, conf_noise)`` per pixel;
5. **human mask**: ``mask_miss`` of the person pixels lost and ``mask_phantom`` of the image's
   other pixels added, each as blobs (a smooth random field thresholded at that quantile).

People (their bodies and detections) are left as they are here. Every draw comes from the
``torch.Generator`` given, so a seed gives the same errors.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, fields

import torch
import torch.nn.functional as F
from torch import Tensor

from gush3r.data.external import axis_angle_to_rotmat
from gush3r.foundation.prior import PriorFrame
from gush3r.typing import Float

__all__ = ["PriorErrors", "gaussian_blur_valid", "simulate_errors", "smooth_field"]


@dataclass(frozen=True)
class PriorErrors:
    """The magnitudes of a prior's errors (see the module docstring); all 0: the truth.

    Attributes:
        depth_scale: standard deviation of the log of the frame's depth scale.
        depth_warp: standard deviation (log units) of the smooth depth warp's grid values.
        warp_cells: the warp grid's side.
        edge_blur: the depth blur's standard deviation, pixels.
        camera_rotation: per-axis standard deviation of the camera's rotation error, degrees.
        camera_translation: per-axis standard deviation of its translation error, as a
            fraction of the frame's median depth.
        conf_noise: standard deviation of the log-confidence noise.
        mask_miss: the fraction of the person pixels the mask loses.
        mask_phantom: the fraction of the other pixels the mask adds.
    """

    depth_scale: float = 0.0
    depth_warp: float = 0.0
    warp_cells: int = 4
    edge_blur: float = 0.0
    camera_rotation: float = 0.0
    camera_translation: float = 0.0
    conf_noise: float = 0.0
    mask_miss: float = 0.0
    mask_phantom: float = 0.0

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"PriorErrors.{f.name} = {v!r}: must be a finite number >= 0")
        if self.warp_cells < 2:
            raise ValueError(f"PriorErrors.warp_cells = {self.warp_cells}: must be >= 2")
        for name in ("mask_miss", "mask_phantom"):
            if getattr(self, name) > 1:
                raise ValueError(f"PriorErrors.{name} = {getattr(self, name)}: a fraction, "
                                 "at most 1")

    def scaled(self, level: float) -> PriorErrors:
        """Every magnitude times ``level`` (0: the truth, 2: twice these errors); the
        fractions stay at most 1."""
        if not level >= 0:
            raise ValueError(f"error level {level}: must be >= 0")
        out = {f.name: getattr(self, f.name) * level for f in fields(self)
               if f.name != "warp_cells"}
        for name in ("mask_miss", "mask_phantom"):
            out[name] = min(out[name], 1.0)
        return dataclasses.replace(self, **out)


def smooth_field(H: int, W: int, cells: int, generator: torch.Generator,
                 dtype: torch.dtype = torch.float64) -> Float[Tensor, "H W"]:
    """A smooth random field: a ``cells x cells`` grid of standard normal values upsampled
    bicubically to ``H x W`` (its values at the grid's nodes are the draws)."""
    g = torch.randn(1, 1, cells, cells, generator=generator, dtype=torch.float64)
    f = F.interpolate(g, size=(H, W), mode="bicubic", align_corners=True)
    return f[0, 0].to(dtype)


def gaussian_blur_valid(x: Float[Tensor, "H W"], valid: Tensor, sigma: float
                        ) -> Float[Tensor, "H W"]:
    """``x`` blurred by a Gaussian of ``sigma`` pixels over the ``valid`` pixels only
    (normalised convolution: invalid pixels neither give nor take); ``x`` where
    ``sigma`` is 0 or nothing valid is near."""
    if sigma <= 0:
        return x.clone()
    r = max(1, int(math.ceil(3 * sigma)))
    t = torch.arange(-r, r + 1, dtype=x.dtype, device=x.device)
    k = torch.exp(-0.5 * (t / sigma) ** 2)
    k = k / k.sum()
    w = valid.to(x.dtype)

    def conv(img: Tensor) -> Tensor:
        img = img[None, None]
        img = F.conv2d(F.pad(img, (r, r, 0, 0)), k.view(1, 1, 1, -1))
        img = F.conv2d(F.pad(img, (0, 0, r, r)), k.view(1, 1, -1, 1))
        return img[0, 0]

    num, den = conv(x * w), conv(w)
    return torch.where(valid & (den > 1e-6), num / den.clamp(min=1e-12), x)


def _blobs(region: Tensor, share: float, generator: torch.Generator, *, top: bool = False
           ) -> Tensor:
    """``(H, W)`` bool: the ``share`` of ``region``'s pixels where a smooth random field is
    lowest (``top``: highest), blobs rather than scattered pixels."""
    H, W = region.shape
    f = smooth_field(H, W, 8, generator)
    if top:
        return region & (f > torch.quantile(f[region], 1 - share))
    return region & (f < torch.quantile(f[region], share))


def simulate_errors(frame: PriorFrame, errors: PriorErrors, generator: torch.Generator
                    ) -> PriorFrame:
    """``frame`` (batch 1) with one draw of ``errors`` (see the module docstring)."""
    X = frame.pts_self[0].double()
    H, W = X.shape[:2]
    z = X[..., 2]
    valid = torch.isfinite(X).all(-1) & (z > 0)
    logz = torch.where(valid, z, torch.ones_like(z)).log()
    new = logz.clone()
    if errors.depth_scale > 0:
        new = new + float(torch.randn(1, generator=generator, dtype=torch.float64)
                          * errors.depth_scale)
    if errors.depth_warp > 0:
        new = new + errors.depth_warp * smooth_field(H, W, errors.warp_cells, generator)
    new = gaussian_blur_valid(new, valid, errors.edge_blur)
    factor = torch.where(valid, (new - logz).exp(), torch.ones_like(z))
    Xs = X * factor[..., None]
    c2w = frame.c2w[0].double()
    if errors.camera_rotation > 0 or errors.camera_translation > 0:
        med = float(z[valid].median()) if bool(valid.any()) else 1.0
        E = torch.eye(4, dtype=torch.float64)
        w = torch.randn(3, generator=generator, dtype=torch.float64)
        E[:3, :3] = torch.from_numpy(axis_angle_to_rotmat(
            (w * math.radians(errors.camera_rotation)).numpy()))
        E[:3, 3] = (torch.randn(3, generator=generator, dtype=torch.float64)
                    * errors.camera_translation * med)
        c2w = c2w @ E
    Xw = Xs @ c2w[:3, :3].T + c2w[:3, 3]
    conf = frame.conf_self[0].double()
    if errors.conf_noise > 0:
        n = torch.randn(H, W, generator=generator, dtype=torch.float64) * errors.conf_noise
        conf = 1 + (conf - 1).clamp(min=0) * n.exp()
    mask = frame.human_mask[0].double()
    person = mask > 0.5
    if errors.mask_miss > 0 and bool(person.any()):
        mask = torch.where(_blobs(person, errors.mask_miss, generator), 0.0, mask)
    if errors.mask_phantom > 0 and bool((~person).any()):
        mask = torch.where(_blobs(~person, errors.mask_phantom, generator, top=True), 1.0,
                           mask)
    dt = frame.pts_self.dtype
    keep_world = torch.where(valid[..., None], Xw, frame.pts_world[0].double())
    return dataclasses.replace(
        frame, pts_self=torch.where(valid[..., None], Xs, X)[None].to(dt),
        pts_world=keep_world[None].to(frame.pts_world.dtype),
        c2w=c2w[None].to(frame.c2w.dtype), conf_self=conf[None].to(frame.conf_self.dtype),
        conf_world=conf[None].to(frame.conf_world.dtype),
        human_mask=mask[None].to(frame.human_mask.dtype))

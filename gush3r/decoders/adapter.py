"""Raw network outputs -> activated Gaussian attributes (the one place activations live).

Channel layout of a raw vector: ``[opacity (1), rotation (4), scale (3), SH (3 K)]`` with
``K = (sh_degree + 1)^2``, SH stored coefficient-major (``K`` blocks of RGB).

- opacity: ``sigmoid(x + opacity_bias)`` in (0, 1);
- rotation: ``normalize(x + [1, 0, 0, 0])`` (wxyz; starts near the identity, never zero);
- scale: ``unit * exp(log_min + (log_max - log_min) * sigmoid(x + logit(scale_init)))``, so within
  ``[scale_min, scale_max] * unit``; ``unit`` is the pixel footprint ``depth / focal`` for
  scene Gaussians (right at any metric depth) and a length in metres for human Gaussians;
- SH: linear (colour = 0.5 + C0 * DC + ...), higher bands scaled by ``sh_rest_scale``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

from gush3r.typing import Float


@dataclass(frozen=True)
class GaussianRanges:
    """Attributes:
        scale_min, scale_max: scale range in units of the adapter's ``unit``.
        opacity_bias: added before the sigmoid (initial opacity ``sigmoid(bias)``).
        sh_rest_scale: factor on the non-DC SH bands.
        scale_init: where a raw 0 lies in the log scale range (0.5: its geometric middle).
    """

    scale_min: float = 0.25
    scale_max: float = 4.0
    opacity_bias: float = 0.0
    sh_rest_scale: float = 0.1
    scale_init: float = 0.5

    def __post_init__(self) -> None:
        if not 0 < self.scale_min < self.scale_max:
            raise ValueError(f"need 0 < scale_min < scale_max, got {self.scale_min}, "
                             f"{self.scale_max}")
        if not 0 < self.scale_init < 1:
            raise ValueError(f"need 0 < scale_init < 1, got {self.scale_init}")


def raw_channels(sh_degree: int) -> int:
    """Raw channels per Gaussian for an SH degree."""
    if sh_degree not in (0, 1, 2, 3):
        raise ValueError(f"sh_degree must be 0..3, got {sh_degree}")
    return 1 + 4 + 3 + 3 * (sh_degree + 1) ** 2


class GaussianAdapter(torch.nn.Module):
    """Activations of :func:`raw_channels` raw values (last axis) per Gaussian."""

    def __init__(self, sh_degree: int, ranges: GaussianRanges | None = None) -> None:
        super().__init__()
        self.sh_degree = sh_degree
        self.ranges = ranges or GaussianRanges()
        self.channels = raw_channels(sh_degree)
        self.register_buffer("_quat_bias", torch.tensor([1.0, 0.0, 0.0, 0.0]), persistent=False)

    def forward(self, raw: Float[Tensor, "*B C"], unit: Float[Tensor, "*B"] | float
                ) -> tuple[Float[Tensor, "*B"], Float[Tensor, "*B 4"], Float[Tensor, "*B 3"],
                           Float[Tensor, "*B K 3"]]:
        """raw ``(..., C)``; unit broadcastable to ``(...)``.

        Returns opacities ``(...)``, quats ``(..., 4)``, scales ``(..., 3)``, sh ``(..., K, 3)``.
        """
        if raw.shape[-1] != self.channels:
            raise ValueError(f"expected {self.channels} raw channels, got {raw.shape[-1]}")
        with torch.autocast(raw.device.type if raw.device.type in ("cpu", "cuda") else "cpu",
                            enabled=False):
            return self._activate(raw.float() if raw.dtype == torch.bfloat16 else raw, unit)

    def _activate(self, raw: Tensor, unit: Tensor | float
                  ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        # the Gaussians' attributes are never bf16: a network run under bf16 autocast hands
        # its raw outputs over here and they are activated in float32
        r = self.ranges
        op = torch.sigmoid(raw[..., 0] + r.opacity_bias)
        quat = F.normalize(raw[..., 1:5] + self._quat_bias.to(raw), dim=-1)
        lo, hi = math.log(r.scale_min), math.log(r.scale_max)
        shift = math.log(r.scale_init / (1 - r.scale_init))
        s = torch.exp(lo + (hi - lo) * torch.sigmoid(raw[..., 5:8] + shift))
        unit = torch.as_tensor(unit, dtype=raw.dtype, device=raw.device)
        scales = s * unit[..., None]
        K = (self.sh_degree + 1) ** 2
        sh = raw[..., 8:].reshape(*raw.shape[:-1], K, 3)
        if K > 1:
            sh = torch.cat((sh[..., :1, :], sh[..., 1:, :] * r.sh_rest_scale), dim=-2)
        return op, quat, scales, sh

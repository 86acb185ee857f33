"""A DPT feature decoder over a foundation model's hook layers (reuses its DPT block)."""

from __future__ import annotations

from torch import Tensor, nn

from gush3r.foundation.heads.dpt import DPTHead
from gush3r.typing import Float


class DPTFeatureDecoder(nn.Module):
    """Per-pixel features ``C^D`` from the four hook layers of a :class:`PriorFrame`.

    Args:
        token_dims: widths of the four hook layers (encoder, 3 decoder layers).
        out_dim: feature channels per pixel.
        feature_dim, layer_dims: DPT widths.
        patch_size: the foundation model's patch.
    """

    def __init__(self, token_dims: tuple[int, int, int, int], out_dim: int = 32,
                 feature_dim: int = 64, layer_dims: tuple[int, int, int, int] = (32, 64, 96, 128),
                 patch_size: int = 16) -> None:
        super().__init__()
        self.dpt = DPTHead(out_dim, token_dims, feature_dim=feature_dim, last_dim=out_dim,
                           layer_dims=layer_dims, patch_size=patch_size)
        # the coarsest fusion block has no skip input, so its skip unit never runs (the
        # foundation's heads keep it for the official state dict; a decoder has no use for it)
        self.dpt.scratch.refinenet4.resConfUnit1 = None

    def forward(self, layers: list[Float[Tensor, "B P _C"]], image_size: tuple[int, int]
                ) -> Float[Tensor, "B D H W"]:
        """layers: four ``(B, h*w, C_i)``. Returns ``(B, out_dim, H, W)``."""
        return self.dpt(layers, image_size)

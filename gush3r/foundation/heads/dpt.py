"""DPT dense head (CroCo / DUSt3R's ``DPTOutputAdapter_fix``), parameter names kept.

Four token layers (encoder output and three decoder layers) are reshaped to the patch grid,
brought to four resolutions (x4, x2, x1, x1/2 of the grid), projected to ``feature_dim``,
fused coarse to fine by RefineNet blocks (each a residual unit on the skip, a residual unit, a
1x1 conv and a x2 bilinear upsampling with aligned corners; the official code upsamples first,
the same in exact arithmetic), and a small conv head upsamples x2
once more to full resolution.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn


class ResidualConvUnit(nn.Module):
    def __init__(self, features: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(features, features, 3, padding=1)
        self.conv2 = nn.Conv2d(features, features, 3, padding=1)

    def forward(self, x: Tensor) -> Tensor:
        out = self.conv1(F.relu(x))
        out = self.conv2(F.relu(out, inplace=not torch.is_grad_enabled()))
        return out.add_(x) if not torch.is_grad_enabled() else out + x


class FeatureFusionBlock(nn.Module):
    def __init__(self, features: int) -> None:
        super().__init__()
        self.out_conv = nn.Conv2d(features, features, 1)
        self.resConfUnit1 = ResidualConvUnit(features)
        self.resConfUnit2 = ResidualConvUnit(features)

    def forward(self, x: Tensor, skip: Tensor | None = None) -> Tensor:
        out = x
        if skip is not None:
            out = out + self.resConfUnit1(skip)
        out = self.resConfUnit2(out)
        # the official order is upsample then 1x1 conv; they commute (bilinear weights sum to
        # one), and the conv is 4x cheaper before
        out = self.out_conv(out)
        return F.interpolate(out, scale_factor=2, mode="bilinear", align_corners=True)


class _Upsample2(nn.Module):
    def forward(self, x: Tensor) -> Tensor:
        return F.interpolate(x, scale_factor=2, mode="bilinear", align_corners=True)


class _Scratch(nn.Module):
    def __init__(self, layer_dims: tuple[int, ...], features: int) -> None:
        super().__init__()
        self.layer1_rn = nn.Conv2d(layer_dims[0], features, 3, padding=1, bias=False)
        self.layer2_rn = nn.Conv2d(layer_dims[1], features, 3, padding=1, bias=False)
        self.layer3_rn = nn.Conv2d(layer_dims[2], features, 3, padding=1, bias=False)
        self.layer4_rn = nn.Conv2d(layer_dims[3], features, 3, padding=1, bias=False)
        # the same four modules again under a list name: the official state dict holds both
        # names (aliases of the same tensors)
        self.layer_rn = nn.ModuleList([self.layer1_rn, self.layer2_rn, self.layer3_rn,
                                       self.layer4_rn])
        self.refinenet1 = FeatureFusionBlock(features)
        self.refinenet2 = FeatureFusionBlock(features)
        self.refinenet3 = FeatureFusionBlock(features)
        self.refinenet4 = FeatureFusionBlock(features)


class DPTHead(nn.Module):
    """Dense regression head.

    Args:
        num_channels: output channels (4 = xyz + confidence, 3 = rgb).
        dim_tokens: widths of the four input token layers.
        feature_dim: RefineNet width (256 released).
        last_dim: width before the output conv (128 released).
        layer_dims: widths of the four resolutions (96, 192, 384, 768 released).
        patch_size: the encoder patch (16).
    """

    def __init__(self, num_channels: int, dim_tokens: tuple[int, int, int, int],
                 feature_dim: int = 256, last_dim: int = 128,
                 layer_dims: tuple[int, int, int, int] = (96, 192, 384, 768),
                 patch_size: int = 16) -> None:
        super().__init__()
        self.patch_size = patch_size
        ld = layer_dims
        self.scratch = _Scratch(ld, feature_dim)
        self.head = nn.Sequential(
            nn.Conv2d(feature_dim, feature_dim // 2, 3, padding=1),
            _Upsample2(),
            nn.Conv2d(feature_dim // 2, last_dim, 3, padding=1),
            nn.ReLU(inplace=True),
            nn.Conv2d(last_dim, num_channels, 1),
        )
        self.act_postprocess = nn.ModuleList([
            nn.Sequential(nn.Conv2d(dim_tokens[0], ld[0], 1),
                          nn.ConvTranspose2d(ld[0], ld[0], kernel_size=4, stride=4)),
            nn.Sequential(nn.Conv2d(dim_tokens[1], ld[1], 1),
                          nn.ConvTranspose2d(ld[1], ld[1], kernel_size=2, stride=2)),
            nn.Sequential(nn.Conv2d(dim_tokens[2], ld[2], 1)),
            nn.Sequential(nn.Conv2d(dim_tokens[3], ld[3], 1),
                          nn.Conv2d(ld[3], ld[3], 3, stride=2, padding=1)),
        ])
        # channels-last conv weights and activations: oneDNN's faster layout on CPU
        self.to(memory_format=torch.channels_last)

    def forward(self, layers: list[Tensor], image_size: tuple[int, int],
                return_features: bool = False) -> Tensor | tuple[Tensor, Tensor]:
        """layers: four ``(B, h*w, C_i)`` token tensors, image tokens only.

        Returns ``(B, num_channels, H, W)``; with ``return_features`` also the finest fused
        feature map ``(B, feature_dim, H/2, W/2)``.
        """
        H, W = image_size
        h, w = H // self.patch_size, W // self.patch_size
        maps = []
        for i, tok in enumerate(layers):
            B, N, C = tok.shape
            if N != h * w:
                raise ValueError(f"DPT input layer {i} has {N} tokens, expected {h}x{w}")
            grid = tok.transpose(1, 2).reshape(B, C, h, w)
            # channels-last: oneDNN's faster convolution layout on CPU (same values)
            maps.append(self.act_postprocess[i](grid.contiguous(memory_format=torch.channels_last)))
        maps = [self.scratch.layer_rn[i](m) for i, m in enumerate(maps)]
        s = self.scratch
        p4 = s.refinenet4(maps[3])[:, :, : maps[2].shape[2], : maps[2].shape[3]]
        p3 = s.refinenet3(p4, maps[2])
        p2 = s.refinenet2(p3, maps[1])
        p1 = s.refinenet1(p2, maps[0])
        out = self.head(p1).contiguous()
        if return_features:
            return out, p1
        return out

"""The Scene Gaussian Decoder (GUSH3R sec. 3.3, eq. 3-4).

``C^D = DPT(hook layers of F'_t)``, ``C^I = CNN(I_t)``, ``(alpha, q, s, c) = F_G([C^D, C^I])``
per pixel (1x1 convolutions), centres ``mu = X_t`` (the prior's world pointmap). Scales are in
units of the pixel footprint ``depth / focal`` so they are right at any metric depth. With
``color_residual`` (the default) F_G's colour is a residual on the pixel's own colour: the DC
coefficient is ``rgb_to_sh(I_t) + c`` (see docs/architecture.md).

Two variants (``SceneDecoderConfig.inputs``):

- ``"tokens"``, the paper's: ``C^D`` from the prior's hook layers, so the decoder fits one
  prior's token widths and is trained on its tokens;
- ``"geometry"``, prior-agnostic (issue [any-prior]): ``C^D`` from a small encoder-decoder
  CNN over the image and what every Human3R-style prior outputs in the same form (the
  camera-frame pointmap's scale-free depth, normals and depth edges, the confidence, the
  human mask: :func:`~gush3r.decoders.geometry.geometry_features`), at full, half and
  quarter resolution, summed back up. Same head, same Gaussians, any prior.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from gush3r.decoders.adapter import GaussianAdapter, GaussianRanges, raw_channels
from gush3r.decoders.dpt import DPTFeatureDecoder
from gush3r.decoders.geometry import CHANNELS as GEOMETRY_CHANNELS
from gush3r.decoders.geometry import geometry_features
from gush3r.foundation.prior import PriorFrame
from gush3r.gaussians import Gaussians
from gush3r.sh import rgb_to_sh
from gush3r.typing import Bool, Float

#: the Scene Gaussian Decoder's variants (what it reads of the prior)
SCENE_INPUTS = ("tokens", "geometry")


@dataclass(frozen=True)
class SceneDecoderConfig:
    """Attributes:
        token_dims: widths of the prior's four hook layers (encoder, decoder x3); None for
            the ``"geometry"`` variant, which reads no tokens.
        patch_size: the prior's patch size.
        dpt_out, dpt_feature_dim, dpt_layer_dims: the DPT feature decoder.
        cnn_dims: channels of the image encoder's conv layers (full resolution).
        mlp_hidden: width of F_G.
        sh_degree: SH degree of the Gaussians.
        ranges: activation ranges (scale in pixel footprints).
        color_residual: the colour is the pixel's colour plus F_G's output (False: F_G's
            output alone, as eq. 4 reads).
        inputs: ``"tokens"`` (the paper's, the prior's hook layers) or ``"geometry"`` (the
            prior-agnostic variant: see the module docstring).
        geometry_dims: the ``"geometry"`` variant's encoder widths at full, half and
            quarter resolution.
    """

    token_dims: tuple[int, int, int, int] | None = None
    patch_size: int = 16
    dpt_out: int = 32
    dpt_feature_dim: int = 64
    dpt_layer_dims: tuple[int, int, int, int] = (32, 64, 96, 128)
    cnn_dims: tuple[int, ...] = (16, 32)
    mlp_hidden: int = 64
    sh_degree: int = 1
    ranges: GaussianRanges = field(
        default_factory=lambda: GaussianRanges(0.15, 3.0, opacity_bias=3.0, scale_init=0.28))
    color_residual: bool = True
    inputs: str = "tokens"
    geometry_dims: tuple[int, int, int] = (32, 48, 64)

    def __post_init__(self) -> None:
        if self.inputs not in SCENE_INPUTS:
            raise ValueError(f"SceneDecoderConfig.inputs must be one of {SCENE_INPUTS}, got "
                             f"{self.inputs!r}")
        if self.inputs == "tokens" and self.token_dims is None:
            raise ValueError("SceneDecoderConfig: the tokens variant needs token_dims (the "
                             "prior's hook-layer widths)")
        if self.token_dims is not None:
            object.__setattr__(self, "token_dims", tuple(int(d) for d in self.token_dims))

    @property
    def needs_tokens(self) -> bool:
        """Whether the decoder reads the prior's tokens (and so fits only its widths)."""
        return self.inputs == "tokens"

    @classmethod
    def for_foundation(cls, fcfg, **kw) -> "SceneDecoderConfig":
        """Layout matching a :class:`~gush3r.foundation.Human3RConfig`."""
        d = fcfg.dec_dim
        return cls(token_dims=(fcfg.enc_dim, d, d, d), patch_size=fcfg.patch_size, **kw)

    @classmethod
    def agnostic(cls, **kw) -> "SceneDecoderConfig":
        """The prior-agnostic variant (``inputs="geometry"``), for any prior."""
        return cls(token_dims=None, inputs="geometry", **kw)


@dataclass
class PixelGaussians:
    """One Gaussian per pixel of a ``H x W`` frame (batch 1), world frame.

    Attributes: means ``(H, W, 3)``, quats ``(H, W, 4)``, scales ``(H, W, 3)``,
    opacities ``(H, W)``, sh ``(H, W, K, 3)``.
    """

    means: Float[Tensor, "H W 3"]
    quats: Float[Tensor, "H W 4"]
    scales: Float[Tensor, "H W 3"]
    opacities: Float[Tensor, "H W"]
    sh: Float[Tensor, "H W K 3"]

    def select(self, keep: Bool[Tensor, "H W"]) -> Gaussians:
        """Gaussians of the pixels where ``keep (H, W)`` is True (row-major)."""
        return Gaussians(means=self.means[keep], quats=self.quats[keep],
                         scales=self.scales[keep], opacities=self.opacities[keep],
                         sh=self.sh[keep])


#: pixels the head's per-pixel MLP processes at once
PIXEL_BLOCK = 4096


def pixel_mlp(head: nn.Sequential, x: Float[Tensor, "N C"]) -> Float[Tensor, "N R"]:
    """A head of 1x1 convolutions (and activations) applied to ``(N, C)`` pixels as the
    per-pixel MLP it is, over blocks of :data:`PIXEL_BLOCK` pixels: the hidden activations of a
    block stay in cache (1.7x faster than the convolutions over a full-resolution frame on 2
    cores; the same numbers to float32 rounding)."""
    out = []
    for s in range(0, x.shape[0], PIXEL_BLOCK):
        y = x[s:s + PIXEL_BLOCK]
        for m in head:
            if isinstance(m, nn.Conv2d):
                if m.kernel_size != (1, 1):
                    raise ValueError(f"pixel_mlp: a {m.kernel_size} convolution is not per-pixel")
                y = F.linear(y, m.weight.flatten(1), m.bias)
            else:
                y = m(y)
        out.append(y)
    return out[0] if len(out) == 1 else torch.cat(out)


def image_encoder(dims: tuple[int, ...]) -> nn.Sequential:
    """The full-resolution image encoder ``C^I`` of both decoders: 3x3 convolutions of
    ``dims`` channels, each followed by a GELU, ``(1, 3, H, W) -> (1, dims[-1], H, W)``."""
    layers: list[nn.Module] = []
    c = 3
    for d in dims:
        layers += [nn.Conv2d(c, d, 3, padding=1), nn.GELU()]
        c = d
    return nn.Sequential(*layers)


class GeometryEncoder(nn.Module):
    """The ``"geometry"`` variant's ``C^D``: ``(1, 3 + 8, H, W)`` image and
    :func:`~gush3r.decoders.geometry.geometry_features` -> ``(1, out, H, W)``. Three levels
    (full, half, quarter resolution; 3x3 convolutions, stride 2 down), each upsampled
    bilinearly and added to the one above, then a 1x1 projection."""

    def __init__(self, dims: tuple[int, int, int], out: int) -> None:
        super().__init__()
        c_in = 3 + len(GEOMETRY_CHANNELS)
        a, b, c = dims
        self.level0 = nn.Sequential(nn.Conv2d(c_in, a, 3, padding=1), nn.GELU(),
                                    nn.Conv2d(a, a, 3, padding=1), nn.GELU())
        self.level1 = nn.Sequential(nn.Conv2d(a, b, 3, stride=2, padding=1), nn.GELU(),
                                    nn.Conv2d(b, b, 3, padding=1), nn.GELU())
        self.level2 = nn.Sequential(nn.Conv2d(b, c, 3, stride=2, padding=1), nn.GELU(),
                                    nn.Conv2d(c, c, 3, padding=1), nn.GELU())
        self.up2 = nn.Conv2d(c, b, 1)
        self.up1 = nn.Conv2d(b, a, 1)
        self.out = nn.Conv2d(a, out, 1)

    def forward(self, x: Float[Tensor, "1 C H W"]) -> Float[Tensor, "1 D H W"]:
        f0 = self.level0(x)
        f1 = self.level1(f0)
        f2 = self.level2(f1)
        f1 = f1 + F.interpolate(self.up2(f2), size=f1.shape[-2:], mode="bilinear",
                                align_corners=False)
        f0 = f0 + F.interpolate(self.up1(f1), size=f0.shape[-2:], mode="bilinear",
                                align_corners=False)
        return self.out(F.gelu(f0))


def geometry_input(prior: PriorFrame) -> Float[Tensor, "1 C H W"]:
    """The ``"geometry"`` variant's input: the image and the frame's geometry features,
    ``(1, 3 + 8, H, W)``."""
    g = geometry_features(prior.pts_self[0], prior.conf_self[0], prior.human_mask[0])
    return torch.cat((prior.image, g[None].to(prior.image)), dim=1)


class SceneGaussianDecoder(nn.Module):
    def __init__(self, cfg: SceneDecoderConfig) -> None:
        super().__init__()
        self.cfg = cfg
        if cfg.needs_tokens:
            self.dpt = DPTFeatureDecoder(cfg.token_dims, cfg.dpt_out, cfg.dpt_feature_dim,
                                         cfg.dpt_layer_dims, cfg.patch_size)
        else:
            self.geometry = GeometryEncoder(cfg.geometry_dims, cfg.dpt_out)
        self.image_encoder = image_encoder(cfg.cnn_dims)
        c = cfg.cnn_dims[-1] if cfg.cnn_dims else 3
        self.adapter = GaussianAdapter(cfg.sh_degree, cfg.ranges)
        self.head = nn.Sequential(
            nn.Conv2d(cfg.dpt_out + c, cfg.mlp_hidden, 1), nn.GELU(),
            nn.Conv2d(cfg.mlp_hidden, cfg.mlp_hidden, 1), nn.GELU(),
            nn.Conv2d(cfg.mlp_hidden, raw_channels(cfg.sh_degree), 1))

    def forward(self, prior: PriorFrame) -> PixelGaussians:
        """Per-pixel Gaussians of one prior frame."""
        H, W = prior.size
        if self.cfg.needs_tokens:
            feats = self.dpt(prior.hook_layers, (H, W))
        else:
            p = next(self.geometry.parameters())
            feats = self.geometry(geometry_input(prior).to(p))
        img = self.image_encoder(prior.image.to(feats))
        x = torch.cat((feats, img), dim=1)[0].permute(1, 2, 0).reshape(H * W, -1)
        raw = pixel_mlp(self.head, x).reshape(H, W, -1)
        depth = prior.pts_self[0, ..., 2].clamp(min=1e-4)
        unit = depth / prior.K[0, 0, 0]
        op, q, s, sh = self.adapter(raw, unit)
        if self.cfg.color_residual:
            dc = sh[..., 0, :] + rgb_to_sh(prior.image[0].permute(1, 2, 0).to(sh))
            sh = torch.cat((dc[..., None, :], sh[..., 1:, :]), dim=-2)
        return PixelGaussians(means=prior.pts_world[0], quats=q, scales=s, opacities=op, sh=sh)

"""DINOv2-style ViT backbone of the human branch (state-dict names of facebookresearch/dinov2).

Built from its numbers only (no torch.hub): patch-14 embedding, a class token, a learned
position grid (37x37 for the released backbones) interpolated bicubically to the input's grid
with DINOv2's scale factor ``(n + offset) / 37``, pre-norm blocks with LayerScale, a final
LayerNorm. :meth:`DinoV2.forward` returns the normalised patch tokens (class token dropped),
what ``get_intermediate_layers(x)[0]`` gives.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from gush3r.foundation.blocks import LayerNorm6, Linear, Mlp


class LayerScale(nn.Module):
    def __init__(self, dim: int, init: float = 1.0) -> None:
        super().__init__()
        self.gamma = nn.Parameter(torch.full((dim,), float(init)))

    def forward(self, x: Tensor) -> Tensor:
        return x * self.gamma


class DinoAttention(nn.Module):
    def __init__(self, dim: int, num_heads: int) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.qkv = Linear(dim, dim * 3)
        self.proj = Linear(dim, dim)

    def forward(self, x: Tensor) -> Tensor:
        B, N, C = x.shape
        qkv = self.qkv(x).reshape(B, N, 3, self.num_heads, C // self.num_heads)
        q, k, v = (t.transpose(1, 2) for t in qkv.unbind(2))
        out = F.scaled_dot_product_attention(q, k, v)
        return self.proj(out.transpose(1, 2).reshape(B, N, C))


class DinoBlock(nn.Module):
    def __init__(self, dim: int, num_heads: int, mlp_ratio: float = 4.0) -> None:
        super().__init__()
        self.norm1 = LayerNorm6(dim)
        self.attn = DinoAttention(dim, num_heads)
        self.ls1 = LayerScale(dim)
        self.norm2 = LayerNorm6(dim)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))
        self.ls2 = LayerScale(dim)

    def forward(self, x: Tensor) -> Tensor:
        x = x + self.ls1(self.attn(self.norm1(x)))
        return x + self.ls2(self.mlp(self.norm2(x)))


class _DinoPatchEmbed(nn.Module):
    def __init__(self, patch: int, dim: int) -> None:
        super().__init__()
        self.proj = nn.Conv2d(3, dim, kernel_size=patch, stride=patch)

    def forward(self, x: Tensor) -> Tensor:
        return self.proj(x).flatten(2).transpose(1, 2)


class DinoV2(nn.Module):
    """The ViT itself (``backbone.encoder.*`` in Human3R's state dict).

    Args:
        dim, depth, num_heads: width, blocks, heads.
        patch: patch size (14).
        pos_grid: side of the stored position grid (37 for img_size 518).
        interpolate_offset: DINOv2's 0.1 added to the target grid before dividing.
    """

    def __init__(self, dim: int, depth: int, num_heads: int, patch: int = 14,
                 pos_grid: int = 37, interpolate_offset: float = 0.1,
                 mlp_ratio: float = 4.0) -> None:
        super().__init__()
        self.patch_size = patch
        self.embed_dim = dim
        self.pos_grid = pos_grid
        self.interpolate_offset = interpolate_offset
        self.patch_embed = _DinoPatchEmbed(patch, dim)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, dim))
        self.pos_embed = nn.Parameter(torch.zeros(1, pos_grid * pos_grid + 1, dim))
        self.mask_token = nn.Parameter(torch.zeros(1, dim))  # training-time masking only
        self.blocks = nn.ModuleList(DinoBlock(dim, num_heads, mlp_ratio) for _ in range(depth))
        self.norm = LayerNorm6(dim)
        nn.init.trunc_normal_(self.pos_embed, std=0.02)
        nn.init.normal_(self.cls_token, std=1e-6)

    def interpolated_pos_embed(self, gh: int, gw: int) -> Tensor:
        """``(1, 1 + gh*gw, dim)`` position embedding for a ``gh x gw`` token grid."""
        M = self.pos_grid
        if gh == M and gw == M:
            return self.pos_embed
        pe = self.pos_embed.float()
        cls_pe, patch_pe = pe[:, :1], pe[:, 1:]
        if self.interpolate_offset:
            kw = {"scale_factor": ((gh + self.interpolate_offset) / M,
                                   (gw + self.interpolate_offset) / M)}
        else:
            kw = {"size": (gh, gw)}
        grid = F.interpolate(patch_pe.reshape(1, M, M, -1).permute(0, 3, 1, 2), mode="bicubic",
                             antialias=False, **kw)
        if grid.shape[-2:] != (gh, gw):
            raise RuntimeError(f"DINOv2 position grid interpolated to {tuple(grid.shape[-2:])}, "
                               f"expected {(gh, gw)}")
        grid = grid.permute(0, 2, 3, 1).reshape(1, gh * gw, -1)
        return torch.cat((cls_pe, grid), dim=1).to(self.pos_embed.dtype)

    def forward(self, x: Tensor) -> Tensor:
        """x ``(B, 3, H, W)`` ImageNet-normalised. Returns ``(B, (H/14)*(W/14), dim)``."""
        B, _, H, W = x.shape
        p = self.patch_size
        if H % p or W % p:
            raise ValueError(f"DINOv2 input {H}x{W} is not a multiple of the patch size {p}")
        tok = self.patch_embed(x)
        tok = torch.cat((self.cls_token.expand(B, -1, -1), tok), dim=1)
        tok = tok + self.interpolated_pos_embed(H // p, W // p)
        for blk in self.blocks:
            tok = blk(tok)
        return self.norm(tok)[:, 1:]


class DinoV2Backbone(nn.Module):
    """Holds the ViT as ``encoder`` (the official wrapper's layout)."""

    def __init__(self, **kw) -> None:
        super().__init__()
        self.encoder = DinoV2(**kw)

    @property
    def patch_size(self) -> int:
        return self.encoder.patch_size

    @property
    def embed_dim(self) -> int:
        return self.encoder.embed_dim

    def forward(self, x: Tensor) -> Tensor:
        return self.encoder(x)

"""Transformer building blocks shared by the encoder, the decoders, the pose memory and heads.

Parameter names follow the official code (``qkv``, ``proj``, ``projq``, ``norm_y`` ...) so the
released checkpoints load by name. Attention uses torch's ``scaled_dot_product_attention``
except where the pre-softmax logits are wanted (the TTT3R state gate), which computes them
explicitly.
"""

from __future__ import annotations

from functools import partial

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from gush3r.foundation.rope import RoPE2D

LayerNorm6 = partial(nn.LayerNorm, eps=1e-6)


class Linear(nn.Linear):
    """``nn.Linear`` computed as a matrix product followed by an in-place bias add.

    ``addmm`` first copies the broadcast bias into its output, a slow strided write for the
    large activations here; ``x @ W^T`` then ``+= b`` gives the same values (to float32
    round-off) 5-15 % faster on CPU. Parameter names and shapes are ``nn.Linear``'s.
    """

    def forward(self, x: Tensor) -> Tensor:
        out = torch.matmul(x, self.weight.t())
        return out.add_(self.bias) if self.bias is not None else out


class Mlp(nn.Module):
    """``fc1 -> GELU -> fc2``."""

    def __init__(self, in_features: int, hidden_features: int, out_features: int | None = None
                 ) -> None:
        super().__init__()
        self.fc1 = Linear(in_features, hidden_features)
        self.act = nn.GELU()
        self.fc2 = Linear(hidden_features, out_features or in_features)

    def forward(self, x: Tensor) -> Tensor:
        return self.fc2(self.act(self.fc1(x)))


class _Layers(nn.Module):
    """``layers = [Linear, GELU, Linear, ...]`` (the official ``Mlp_flex``)."""

    def __init__(self, dims: list[int]) -> None:
        super().__init__()
        mods: list[nn.Module] = []
        for i in range(len(dims) - 1):
            mods.append(Linear(dims[i], dims[i + 1]))
            if i < len(dims) - 2:
                mods.append(nn.GELU())
        self.layers = nn.ModuleList(mods)

    def forward(self, x: Tensor) -> Tensor:
        for layer in self.layers:
            x = layer(x)
        return x


class RegressionMlp(nn.Module):
    """Two-layer regressor ``mlp.layers = [Linear(in, in*ratio), GELU, Linear(., out)]``
    (the official ``SMPLDecoder``)."""

    def __init__(self, in_features: int, out_features: int, ratio: float = 4.0) -> None:
        super().__init__()
        self.mlp = _Layers([in_features, int(in_features * ratio), out_features])

    def forward(self, x: Tensor) -> Tensor:
        return self.mlp(x)


def relu_mlp(dims: list[int]) -> nn.Sequential:
    """``Sequential(Linear, ReLU, ..., Linear)`` (the official ``regression_mlp``)."""
    mods: list[nn.Module] = []
    for i in range(len(dims) - 1):
        mods.append(Linear(dims[i], dims[i + 1]))
        if i < len(dims) - 2:
            mods.append(nn.ReLU())
    return nn.Sequential(*mods)


class Attention(nn.Module):
    """Multi-head self-attention with optional 2D RoPE on q and k."""

    def __init__(self, dim: int, num_heads: int, rope: RoPE2D | None = None) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.scale = (dim // num_heads) ** -0.5
        self.qkv = Linear(dim, dim * 3)
        self.proj = Linear(dim, dim)
        self.rope = rope

    def forward(self, x: Tensor, pos: Tensor | None) -> Tensor:
        """x: ``(B, N, C)``; pos: ``(B, N, 2)`` or None. Returns ``(B, N, C)``."""
        B, N, C = x.shape
        qkv = self.qkv(x).reshape(B, N, 3, self.num_heads, C // self.num_heads)
        qkv = qkv.permute(2, 0, 3, 1, 4)
        q, k, v = qkv[0], qkv[1], qkv[2]
        if self.rope is not None and pos is not None:
            q = self.rope(q, pos)
            k = self.rope(k, pos)
        out = F.scaled_dot_product_attention(q, k, v, scale=self.scale)
        return self.proj(out.transpose(1, 2).reshape(B, N, C))


class CrossAttention(nn.Module):
    """Multi-head cross-attention (queries from x, keys/values from y), optional RoPE."""

    def __init__(self, dim: int, num_heads: int, rope: RoPE2D | None = None) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.scale = (dim // num_heads) ** -0.5
        self.projq = Linear(dim, dim)
        self.projk = Linear(dim, dim)
        self.projv = Linear(dim, dim)
        self.proj = Linear(dim, dim)
        self.rope = rope

    def forward(self, query: Tensor, kv: Tensor, qpos: Tensor | None, kpos: Tensor | None,
                logits: str = "none") -> tuple[Tensor, Tensor | None]:
        """query ``(B, Nq, C)``, kv ``(B, Nk, C)``. Returns ``(B, Nq, C)`` and, by ``logits``:
        ``"none"``: None; ``"full"``: the pre-softmax logits ``(B, heads, Nq, Nk)``;
        ``"mean"``: their mean over the keys ``(B, heads, Nq)``, computed as
        ``scale * q . mean(k)`` without forming the logits."""
        B, Nq, C = query.shape
        Nk = kv.shape[1]
        h, d = self.num_heads, C // self.num_heads
        q = self.projq(query).reshape(B, Nq, h, d).permute(0, 2, 1, 3)
        k = self.projk(kv).reshape(B, Nk, h, d).permute(0, 2, 1, 3)
        v = self.projv(kv).reshape(B, Nk, h, d).permute(0, 2, 1, 3)
        if self.rope is not None:
            if qpos is not None:
                q = self.rope(q, qpos)
            if kpos is not None:
                k = self.rope(k, kpos)
        extra = None
        if logits == "full":
            extra = (q @ k.transpose(-2, -1)) * self.scale
            out = extra.softmax(dim=-1) @ v
        else:
            if logits == "mean":
                extra = (q @ k.mean(dim=2).unsqueeze(-1))[..., 0] * self.scale
            elif logits != "none":
                raise ValueError(f"logits must be 'none', 'mean' or 'full', got {logits!r}")
            out = F.scaled_dot_product_attention(q, k, v, scale=self.scale)
        return self.proj(out.transpose(1, 2).reshape(B, Nq, C)), extra


class EncoderBlock(nn.Module):
    """Pre-norm ViT block: ``x + attn(norm1 x)``, ``x + mlp(norm2 x)``."""

    def __init__(self, dim: int, num_heads: int, mlp_ratio: float = 4.0,
                 rope: RoPE2D | None = None) -> None:
        super().__init__()
        self.norm1 = LayerNorm6(dim)
        self.attn = Attention(dim, num_heads, rope)
        self.norm2 = LayerNorm6(dim)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))

    def forward(self, x: Tensor, pos: Tensor | None) -> Tensor:
        x = x + self.attn(self.norm1(x), pos)
        return x + self.mlp(self.norm2(x))


class DecoderBlock(nn.Module):
    """Self-attention, cross-attention to a normalised memory ``norm_y(y)``, MLP."""

    def __init__(self, dim: int, num_heads: int, mlp_ratio: float = 4.0,
                 rope: RoPE2D | None = None) -> None:
        super().__init__()
        self.norm1 = LayerNorm6(dim)
        self.attn = Attention(dim, num_heads, rope)
        self.cross_attn = CrossAttention(dim, num_heads, rope)
        self.norm2 = LayerNorm6(dim)
        self.norm3 = LayerNorm6(dim)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))
        self.norm_y = LayerNorm6(dim)

    def forward(self, x: Tensor, y: Tensor, xpos: Tensor | None, ypos: Tensor | None,
                logits: str = "none") -> tuple[Tensor, Tensor | None]:
        """x ``(B, Nx, C)`` queries, y ``(B, Ny, C)`` memory. Returns new x and the
        cross-attention logits as :meth:`CrossAttention.forward` gives them."""
        x = x + self.attn(self.norm1(x), xpos)
        y_ = self.norm_y(y)
        out, logits = self.cross_attn(self.norm2(x), y_, xpos, ypos, logits)
        x = x + out
        return x + self.mlp(self.norm3(x)), logits


class ModLN(nn.Module):
    """adaLN: ``norm(x) * (1 + scale) + shift`` with ``(shift, scale) = Linear(SiLU(mod))``."""

    def __init__(self, dim: int, mod_dim: int) -> None:
        super().__init__()
        self.norm = LayerNorm6(dim)
        self.mlp = nn.Sequential(nn.SiLU(), Linear(mod_dim, dim * 2))

    def forward(self, x: Tensor, mod: Tensor) -> Tensor:
        """x ``(B, N, C)``, mod ``(B, C_mod)``."""
        shift, scale = self.mlp(mod).chunk(2, dim=-1)
        return self.norm(x) * (1 + scale.unsqueeze(1)) + shift.unsqueeze(1)


class ConditionModulationBlock(nn.Module):
    """ViT block whose two norms are modulated by a conditioning vector (the pose token)."""

    def __init__(self, dim: int, num_heads: int, mlp_ratio: float = 4.0,
                 rope: RoPE2D | None = None) -> None:
        super().__init__()
        self.norm1 = ModLN(dim, dim)
        self.attn = Attention(dim, num_heads, rope)
        self.norm2 = ModLN(dim, dim)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))

    def forward(self, x: Tensor, mod: Tensor, pos: Tensor | None) -> Tensor:
        x = x + self.attn(self.norm1(x, mod), pos)
        return x + self.mlp(self.norm2(x, mod))


class PatchEmbed(nn.Module):
    """Non-overlapping patch projection; returns tokens and their (row, col) positions."""

    def __init__(self, patch_size: int, in_chans: int, dim: int) -> None:
        super().__init__()
        self.patch_size = patch_size
        self.proj = nn.Conv2d(in_chans, dim, kernel_size=patch_size, stride=patch_size)

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """x ``(B, C, H, W)`` with H, W multiples of the patch. Returns ``(B, h*w, dim)`` and
        ``(B, h*w, 2)`` int64 positions, row-major."""
        B, _, H, W = x.shape
        p = self.patch_size
        if H % p or W % p:
            raise ValueError(f"image size {H}x{W} is not a multiple of the patch size {p}")
        x = self.proj(x)
        h, w = x.shape[-2:]
        pos = grid_positions(h, w, B, x.device)
        return x.flatten(2).transpose(1, 2), pos


def grid_positions(h: int, w: int, batch: int, device: torch.device | str = "cpu") -> Tensor:
    """``(batch, h*w, 2)`` int64 (row, col) of a row-major token grid."""
    ys = torch.arange(h, device=device)
    xs = torch.arange(w, device=device)
    pos = torch.cartesian_prod(ys, xs)
    return pos[None].expand(batch, -1, -1).contiguous()

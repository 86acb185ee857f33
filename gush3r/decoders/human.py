"""The Human Gaussian Decoder (GUSH3R sec. 3.4, eq. 6-7).

Per person k at frame t: queries ``[h_{t,k}, vertex tokens V_{t,k}, m_k]`` (the human token,
one token per canonical A-pose vertex from its Fourier-encoded position, the person's memory
token), keys and values the image tokens ``F'_t``; a few cross-attention layers (the Human
Gaussian Transformer, HGT); then ``F_H`` gives opacity, rotation, scale and colour per vertex in
canonical space. The Gaussians sit on the canonical vertices (no offsets), so LBS with the
body's per-vertex transforms puts them exactly on the posed vertices.

Departure (see docs/architecture.md): the vertex queries do not self-attend (10-14 thousand
tokens per person); instead the human and memory tokens are appended to the keys and values
of every layer, so each vertex reads the person-level context and the appearance memory
through the same cross-attention. The output at the memory query is the updated memory token.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from gush3r.decoders.adapter import GaussianAdapter, GaussianRanges, raw_channels
from gush3r.gaussians import Gaussians
from gush3r.typing import Float


def fourier_encode(x: Float[Tensor, "*B 3"], bands: int) -> Float[Tensor, "*B _F"]:
    """``(..., 3)`` -> ``(..., 3 + 6 bands)``: ``[x, sin(2^k pi x), cos(2^k pi x)]``."""
    freqs = (2.0 ** torch.arange(bands, device=x.device, dtype=x.dtype)) * math.pi
    ang = x[..., None] * freqs  # (..., 3, bands)
    return torch.cat((x, ang.sin().flatten(-2), ang.cos().flatten(-2)), dim=-1)


@dataclass(frozen=True)
class HumanDecoderConfig:
    """Attributes:
        token_dim: width of F'_t; human_dim: width of H'_t.
        dim, depth, heads: the HGT.
        fourier_bands: of the vertex positional encoding.
        mlp_hidden: width of F_H.
        sh_degree: SH degree of the Gaussians.
        base_scale: scale unit in metres (scales lie in ``ranges`` times this).
        cross_attention: the vertex queries read the image tokens (False: the ablation of the
            paper's Table 4, keys and values are the human and memory tokens only).
        memory: use the appearance memory token (False: the ablation; no memory query, and
            the memory passed in is handed back unchanged).
    """

    token_dim: int
    human_dim: int
    dim: int = 64
    depth: int = 2
    heads: int = 4
    fourier_bands: int = 6
    mlp_hidden: int = 64
    sh_degree: int = 1
    base_scale: float = 0.01
    ranges: GaussianRanges = field(default_factory=lambda: GaussianRanges(0.3, 3.0))
    cross_attention: bool = True
    memory: bool = True

    @classmethod
    def for_foundation(cls, fcfg, **kw) -> "HumanDecoderConfig":
        return cls(token_dim=fcfg.dec_dim, human_dim=fcfg.dec_dim, **kw)


class _HGTLayer(nn.Module):
    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        self.heads = heads
        self.norm_q = nn.LayerNorm(dim)
        self.norm_kv = nn.LayerNorm(dim)
        self.q = nn.Linear(dim, dim)
        self.kv = nn.Linear(dim, 2 * dim)
        self.proj = nn.Linear(dim, dim)
        self.norm_mlp = nn.LayerNorm(dim)
        self.mlp = nn.Sequential(nn.Linear(dim, 4 * dim), nn.GELU(), nn.Linear(4 * dim, dim))

    def forward(self, x: Tensor, ctx: Tensor) -> Tensor:
        """x ``(K, Nq, D)`` queries, ctx ``(K, Nk, D)`` keys/values."""
        K, Nq, D = x.shape
        h = self.heads
        q = self.q(self.norm_q(x)).reshape(K, Nq, h, D // h).transpose(1, 2)
        k, v = self.kv(self.norm_kv(ctx)).reshape(K, -1, 2, h, D // h).permute(2, 0, 3, 1, 4)
        out = F.scaled_dot_product_attention(q, k, v).transpose(1, 2).reshape(K, Nq, D)
        x = x + self.proj(out)
        return x + self.mlp(self.norm_mlp(x))


@dataclass
class HumanDecoderOutput:
    """Attributes:
        gaussians: one :class:`Gaussians` per person, canonical space, one per vertex.
        memory: ``(K, dim)`` updated memory tokens.
    """

    gaussians: list[Gaussians]
    memory: Float[Tensor, "K D"]


class HumanGaussianDecoder(nn.Module):
    def __init__(self, cfg: HumanDecoderConfig) -> None:
        super().__init__()
        if cfg.dim % cfg.heads:
            raise ValueError(f"HGT width {cfg.dim} is not divisible by {cfg.heads} heads")
        self.cfg = cfg
        d = cfg.dim
        self.image_proj = nn.Linear(cfg.token_dim, d)
        self.human_proj = nn.Linear(cfg.human_dim, d)
        self.vertex_embed = nn.Linear(3 + 6 * cfg.fourier_bands, d)
        self.memory_init = nn.Parameter(torch.randn(d) * 0.02)
        self.layers = nn.ModuleList(_HGTLayer(d, cfg.heads) for _ in range(cfg.depth))
        self.norm = nn.LayerNorm(d)
        self.head = nn.Sequential(nn.Linear(d, cfg.mlp_hidden), nn.GELU(),
                                  nn.Linear(cfg.mlp_hidden, raw_channels(cfg.sh_degree)))
        self.adapter = GaussianAdapter(cfg.sh_degree, cfg.ranges)

    def initial_memory(self, k: int) -> Float[Tensor, "k D"]:
        """``(k, dim)`` memory tokens of new tracks (the learned initial token)."""
        return self.memory_init[None].expand(k, -1)

    def forward(self, image_tokens: Float[Tensor, "1 P C"], human_tokens: Float[Tensor, "K C_h"],
                canonical_vertices: Float[Tensor, "K V 3"],
                memory: Float[Tensor, "K D"]) -> HumanDecoderOutput:
        """Decode K people of one frame.

        Args:
            image_tokens: ``(1, P, token_dim)`` F'_t.
            human_tokens: ``(K, human_dim)`` H'_t of each person.
            canonical_vertices: ``(K, V, 3)`` A-pose vertices of each person's shape (metres).
            memory: ``(K, dim)`` each person's memory token.
        """
        K = human_tokens.shape[0]
        if canonical_vertices.ndim != 3 or canonical_vertices.shape[0] != K:
            raise ValueError(f"canonical_vertices must be ({K}, V, 3), got "
                             f"{tuple(canonical_vertices.shape)}")
        if memory.shape != (K, self.cfg.dim):
            raise ValueError(f"memory must be ({K}, {self.cfg.dim}), got {tuple(memory.shape)}")
        if K == 0:
            return HumanDecoderOutput([], memory)
        V = canonical_vertices.shape[1]
        img = self.image_proj(image_tokens).expand(K, -1, -1)
        h = self.human_proj(human_tokens)[:, None]
        verts = self.vertex_embed(fourier_encode(canonical_vertices, self.cfg.fourier_bands))
        c = self.cfg
        parts = [h, verts] + ([memory[:, None]] if c.memory else [])
        x = torch.cat(parts, dim=1)
        for layer in self.layers:
            ctx = [x[:, :1]] + ([x[:, -1:]] if c.memory else [])
            if c.cross_attention:
                ctx.insert(0, img)
            x = layer(x, torch.cat(ctx, dim=1))
        x = self.norm(x)
        raw = self.head(x[:, 1:1 + V])
        op, q, s, sh = self.adapter(raw, c.base_scale)
        out = [Gaussians(means=canonical_vertices[k], quats=q[k], scales=s[k], opacities=op[k],
                         sh=sh[k]) for k in range(K)]
        return HumanDecoderOutput(out, x[:, -1] if c.memory else memory)

"""The Human Gaussian Decoder (GUSH3R sec. 3.4, eq. 6-7).

Per person k at frame t: queries ``[h_{t,k}, vertex tokens V_{t,k}, m_k]`` (the human token,
one token per canonical A-pose vertex from its Fourier-encoded position, the person's memory
token), keys and values the image tokens ``F'_t``; a few cross-attention layers (the Human
Gaussian Transformer, HGT); then ``F_H`` gives opacity, rotation, scale and colour per vertex in
canonical space. The Gaussians sit on the canonical vertices (no offsets), so LBS with the
body's per-vertex transforms puts them exactly on the posed vertices.

Departures (see docs/architecture.md):

- the vertex queries do not self-attend (10-14 thousand tokens per person); instead the human
  and memory tokens are appended to the keys and values of every layer, so each vertex reads
  the person-level context and the appearance memory through the same cross-attention. The
  output at the memory query is the updated memory token.
- **the pixel branch** (``pixels``): the decoder also reads the image where each vertex
  projects. :meth:`HumanGaussianDecoder.observe` samples the image and a small CNN's feature
  map bilinearly at the vertices the camera sees (:mod:`gush3r.decoders.visibility`) and folds
  them into the person's appearance memory (:mod:`gush3r.decoders.appearance`: a running
  mean per vertex, so a vertex hidden now keeps the colour it had when last seen); the
  forward pass adds each vertex's remembered colour, features and how well they are known to
  its query, and predicts its colour as a residual on the remembered colour (as the Scene
  Gaussian Decoder does per pixel). Through 16-pixel tokens alone the colours stay near a
  mean (person PSNR 15.3 dB, below a flat colour's 17.6).

The prior-agnostic variant (``tokens=False``, issue [any-prior]) reads no token of the prior:
no image tokens (no cross-attention to them) and, for the human token, a learned person
token plus the mean over the person's seen vertices of what the pixel branch remembers of
them. What a vertex gets of its own is then its Fourier-encoded canonical position (a code
learned over the body's surface, for what was never seen) and its remembered colour and
features, so it decodes any prior's people and any body model's vertices.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from gush3r.decoders.adapter import GaussianAdapter, GaussianRanges, raw_channels
from gush3r.decoders.appearance import appearance_base, empty_appearance, update_appearance
from gush3r.decoders.scene import image_encoder
from gush3r.decoders.visibility import sample_at
from gush3r.gaussians import Gaussians
from gush3r.sh import rgb_to_sh
from gush3r.typing import Float


def fourier_encode(x: Float[Tensor, "*B 3"], bands: int) -> Float[Tensor, "*B _F"]:
    """``(..., 3)`` -> ``(..., 3 + 6 bands)``: ``[x, sin(2^k pi x), cos(2^k pi x)]``."""
    freqs = (2.0 ** torch.arange(bands, device=x.device, dtype=x.dtype)) * math.pi
    ang = x[..., None] * freqs  # (..., 3, bands)
    return torch.cat((x, ang.sin().flatten(-2), ang.cos().flatten(-2)), dim=-1)


@dataclass(frozen=True)
class HumanDecoderConfig:
    """Attributes:
        token_dim: width of F'_t; human_dim: width of H'_t (both None without ``tokens``).
        dim, depth, heads: the HGT.
        fourier_bands: of the vertex positional encoding.
        mlp_hidden: width of F_H.
        sh_degree: SH degree of the Gaussians.
        base_scale: scale unit in metres (scales lie in ``ranges`` times this).
        cross_attention: the vertex queries read the image tokens (False: the ablation of the
            paper's Table 4, keys and values are the human and memory tokens only).
        memory: use the appearance memory token (False: the ablation; no memory query, and
            the memory passed in is handed back unchanged).
        pixels: the pixel branch (see the module docstring; False: the ablation, the paper's
            decoder, which sees the image through ``F'_t`` only).
        cnn_dims: channels of the pixel branch's image encoder (3x3 convolutions, full
            resolution); its last width is the features sampled per vertex.
        appearance_cap: the most weight a vertex's appearance memory accumulates
            (:func:`~gush3r.decoders.appearance.update_appearance`).
        visibility_tolerance: metres a vertex may lie behind the nearest body vertex in its
            pixel and still count as seen; visibility_window: the pixels around it where
            the nearest may be at most 0.15 m nearer
            (:func:`~gush3r.decoders.visibility.vertex_visibility`).
        visibility_mask: a seen vertex counts in proportion to the prior's human-mask
            probability at its pixel (a body the prior misplaces samples less background).
        residual_damping: the colour residual is scaled by ``1 - residual_damping *
            min(w, 1)`` (``w`` the vertex's appearance weight; a full sighting is 1): 0
            leaves it free everywhere; 1 keeps a seen vertex's colour what the camera saw
            and lets the decoder colour only the vertices not seen.
        tokens: read the prior's tokens (False: the prior-agnostic variant, see the module
            docstring; it needs the pixel branch and no cross-attention).
    """

    token_dim: int | None = None
    human_dim: int | None = None
    dim: int = 64
    depth: int = 2
    heads: int = 4
    fourier_bands: int = 6
    mlp_hidden: int = 64
    sh_degree: int = 1
    base_scale: float = 0.01
    ranges: GaussianRanges = field(
        default_factory=lambda: GaussianRanges(0.3, 3.0, opacity_bias=3.0))
    cross_attention: bool = True
    memory: bool = True
    pixels: bool = True
    cnn_dims: tuple[int, ...] = (16, 16)
    appearance_cap: float = 8.0
    visibility_tolerance: float = 0.08
    visibility_window: int = 3
    visibility_mask: bool = True
    residual_damping: float = 1.0
    tokens: bool = True

    def __post_init__(self) -> None:
        if self.tokens and (self.token_dim is None or self.human_dim is None):
            raise ValueError("HumanDecoderConfig: the tokens variant needs token_dim and "
                             "human_dim (the prior's token widths)")
        if not self.tokens and (self.cross_attention or not self.pixels):
            raise ValueError("HumanDecoderConfig: without tokens there is nothing to "
                             "cross-attend to (cross_attention=False) and the pixel branch "
                             "is what the decoder sees (pixels=True)")

    @property
    def appearance_channels(self) -> int:
        """Channels of an appearance tensor: weight, colour (3) and the features."""
        return 4 + (self.cnn_dims[-1] if self.pixels else 0)

    @classmethod
    def for_foundation(cls, fcfg, **kw) -> "HumanDecoderConfig":
        return cls(token_dim=fcfg.dec_dim, human_dim=fcfg.dec_dim, **kw)

    @classmethod
    def agnostic(cls, **kw) -> "HumanDecoderConfig":
        """The prior-agnostic variant (``tokens=False``), for any prior."""
        return cls(token_dim=None, human_dim=None, tokens=False, cross_attention=False,
                   pixels=True, **kw)


#: queries an HGT layer processes at once (per person)
QUERY_BLOCK = 2048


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
        """x ``(K, Nq, D)`` queries, ctx ``(K, Nk, D)`` keys/values.

        The queries do not attend to each other, so the layer runs over blocks of
        :data:`QUERY_BLOCK` queries (the same numbers, to the bit): the 4D-wide MLP
        activations of a block stay in cache instead of a (K, Nq, 4D) tensor of tens of
        megabytes per layer (2x faster for 2-3 people of 13,718 vertices on 2 cores)."""
        K, Nq, D = x.shape
        h = self.heads
        k, v = self.kv(self.norm_kv(ctx)).reshape(K, -1, 2, h, D // h).permute(2, 0, 3, 1, 4)
        out = []
        for s in range(0, Nq, QUERY_BLOCK):
            xs = x[:, s:s + QUERY_BLOCK]
            q = self.q(self.norm_q(xs)).reshape(K, -1, h, D // h).transpose(1, 2)
            a = F.scaled_dot_product_attention(q, k, v).transpose(1, 2).reshape(K, -1, D)
            xs = xs + self.proj(a)
            out.append(xs + self.mlp(self.norm_mlp(xs)))
        return out[0] if len(out) == 1 else torch.cat(out, dim=1)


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
        if cfg.tokens:
            self.image_proj = nn.Linear(cfg.token_dim, d)
            self.human_proj = nn.Linear(cfg.human_dim, d)
        else:
            self.person_token = nn.Parameter(torch.randn(d) * 0.02)
        self.vertex_embed = nn.Linear(3 + 6 * cfg.fourier_bands, d)
        self.memory_init = nn.Parameter(torch.randn(d) * 0.02)
        self.layers = nn.ModuleList(_HGTLayer(d, cfg.heads) for _ in range(cfg.depth))
        self.norm = nn.LayerNorm(d)
        self.head = nn.Sequential(nn.Linear(d, cfg.mlp_hidden), nn.GELU(),
                                  nn.Linear(cfg.mlp_hidden, raw_channels(cfg.sh_degree)))
        self.adapter = GaussianAdapter(cfg.sh_degree, cfg.ranges)
        if cfg.pixels:
            self.image_encoder = image_encoder(cfg.cnn_dims)
            # the A - 1 remembered values (colour, features) and how well they are known
            self.pixel_embed = nn.Linear(cfg.appearance_channels, d)

    def initial_appearance(self, k: int, vertices: int, device=None
                           ) -> Float[Tensor, "k V A"]:
        """``(k, V, A)`` appearance memories of new tracks (nothing seen yet)."""
        return empty_appearance(k, vertices, self.cfg.appearance_channels - 4, device=device)

    def observe(self, image: Float[Tensor, "1 3 H W"], uv: Float[Tensor, "K V 2"],
                visible: Float[Tensor, "K V"], previous: Float[Tensor, "K V A"] | None
                ) -> Float[Tensor, "K V A"]:
        """Fold what this frame shows of K people into their appearance memories.

        Args:
            image: ``(1, 3, H, W)`` the frame in [0, 1].
            uv: ``(K, V, 2)`` where their vertices project (pixel centres at ``+0.5``).
            visible: ``(K, V)`` in [0, 1], 1 where the camera sees the vertex.
            previous: ``(K, V, A)`` their memories so far (None: new tracks).

        Returns:
            ``(K, V, A)`` the updated memories (differentiable in the image encoder).
        """
        if not self.cfg.pixels:
            raise RuntimeError("this Human Gaussian Decoder has no pixel branch (pixels=False)")
        K, V = uv.shape[:2]
        if previous is None:
            previous = self.initial_appearance(K, V, device=uv.device)
        img = image.to(self.pixel_embed.weight)
        feats = torch.cat((img, self.image_encoder(img)), dim=1)
        samples = sample_at(feats, uv)
        return update_appearance(previous.to(samples), samples, visible.to(samples),
                                 self.cfg.appearance_cap)

    def initial_memory(self, k: int) -> Float[Tensor, "k D"]:
        """``(k, dim)`` memory tokens of new tracks (the learned initial token)."""
        return self.memory_init[None].expand(k, -1)

    def forward(self, image_tokens: Float[Tensor, "1 P C"], human_tokens: Float[Tensor, "K C_h"],
                canonical_vertices: Float[Tensor, "K V 3"],
                memory: Float[Tensor, "K D"],
                appearance: Float[Tensor, "K V A"] | None = None) -> HumanDecoderOutput:
        """Decode K people of one frame.

        Args:
            image_tokens: ``(1, P, token_dim)`` F'_t (ignored without ``tokens``: any width,
                or None).
            human_tokens: ``(K, human_dim)`` H'_t of each person (without ``tokens``: only
                its length counts, any width; None takes K from the vertices).
            canonical_vertices: ``(K, V, 3)`` A-pose vertices of each person's shape (metres).
            memory: ``(K, dim)`` each person's memory token.
            appearance: ``(K, V, A)`` their appearance memories with this frame folded in
                (:meth:`observe`); needed with the pixel branch, ignored without it.
        """
        c = self.cfg
        K = canonical_vertices.shape[0] if human_tokens is None else human_tokens.shape[0]
        if canonical_vertices.ndim != 3 or canonical_vertices.shape[0] != K:
            raise ValueError(f"canonical_vertices must be ({K}, V, 3), got "
                             f"{tuple(canonical_vertices.shape)}")
        if memory.shape != (K, self.cfg.dim):
            raise ValueError(f"memory must be ({K}, {self.cfg.dim}), got {tuple(memory.shape)}")
        if K == 0:
            return HumanDecoderOutput([], memory)
        V = canonical_vertices.shape[1]
        img = self.image_proj(image_tokens).expand(K, -1, -1) if c.tokens else None
        verts = self.vertex_embed(fourier_encode(canonical_vertices, self.cfg.fourier_bands))
        base = None
        if c.pixels:
            A = c.appearance_channels
            if appearance is None or appearance.shape != (K, V, A):
                got = None if appearance is None else tuple(appearance.shape)
                raise ValueError(f"the pixel branch needs appearance ({K}, {V}, {A}) "
                                 f"(HumanGaussianDecoder.observe), got {got}")
            base, known = appearance_base(appearance.to(verts))
            seen_embed = self.pixel_embed(torch.cat((base, known[..., None]), dim=-1))
            verts = verts + seen_embed
        if c.tokens:
            h = self.human_proj(human_tokens)[:, None]
        else:  # the person as the pixel branch saw them: the mean over seen vertices
            w = appearance[..., 0].clamp(0, 1).to(verts)[..., None]
            seen = (w * seen_embed).sum(1) / w.sum(1).clamp(min=1e-6)
            h = (self.person_token + seen)[:, None]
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
        if base is not None:
            # the colour is a residual on the remembered one, damped where the camera saw
            # the vertex (weight w, one full sighting is 1): the decoder fills what was not
            # seen and keeps what was
            seen = appearance[..., 0].clamp(0, 1).to(sh)
            gate = 1 - seen * c.residual_damping
            dc = gate[..., None] * sh[..., 0, :] + rgb_to_sh(base[..., :3].to(sh))
            sh = torch.cat((dc[..., None, :], sh[..., 1:, :]), dim=-2)
        out = [Gaussians(means=canonical_vertices[k], quats=q[k], scales=s[k], opacities=op[k],
                         sh=sh[k]) for k in range(K)]
        return HumanDecoderOutput(out, x[:, -1] if c.memory else memory)

"""2D rotary position embedding (RoPE2D) in pure torch.

For a head of width ``D`` the first ``D/2`` channels are rotated by the token's row (y) and the
last ``D/2`` by its column (x). Inside each half of width ``d = D/2``, with ``Q = d/2``, channel
``j`` and channel ``j + Q`` (``j < Q``) form a pair rotated by ``angle = F0 * pos * base^(-j/Q)``
("rotate half" pairing): ``u' = u cos - v sin``, ``v' = v cos + u sin``.

This is the closed form CUT3R's CUDA kernel computes, valid for any integer position, negative
ones included (the pose token sits at (-1, -1); the official pure-torch fallback looks the angle
up in a table and fails there).
"""

from __future__ import annotations

import torch
from torch import Tensor


def rope_angles(positions: Tensor, quarter: int, base: float = 100.0, f0: float = 1.0,
                dtype: torch.dtype = torch.float32) -> Tensor:
    """Rotation angles of one axis.

    Args:
        positions: ``(B, N)`` integer positions along one axis.
        quarter: ``Q``, the number of rotated pairs per axis (head width / 4).

        dtype: float32 (as the official table and kernel) or float64.

    Returns:
        ``(B, 1, N, Q)`` angles in ``dtype``.
    """
    inv_freq = 1.0 / (base ** (torch.arange(0, 2 * quarter, 2, device=positions.device,
                                            dtype=dtype) / (2 * quarter)))
    ang = positions.to(dtype)[..., None] * (f0 * inv_freq)
    return ang[:, None]


def _rotate(u: Tensor, ang: Tensor, dtype: torch.dtype) -> Tensor:
    q = u.shape[-1] // 2
    c, s = ang.cos().to(dtype), ang.sin().to(dtype)
    cos = torch.cat((c, c), dim=-1)
    sin = torch.cat((s, s), dim=-1)
    rot = torch.cat((-u[..., q:], u[..., :q]), dim=-1)
    return u * cos + rot * sin


def rope_2d(tokens: Tensor, positions: Tensor, base: float = 100.0, f0: float = 1.0,
            compute_dtype: torch.dtype | None = None) -> Tensor:
    """Apply 2D RoPE.

    Args:
        tokens: ``(B, heads, N, D)``, ``D`` a multiple of 4.
        positions: ``(B, N, 2)`` integer (row, col) per token; any sign.

        compute_dtype: dtype of the rotation arithmetic (default: the tokens' dtype). The
            angles and their sines and cosines are computed in float32 (float64 for float64
            tokens), then cast.

    Returns:
        ``(B, heads, N, D)`` rotated tokens in ``compute_dtype``.
    """
    B, _, N, D = tokens.shape
    if D % 4:
        raise ValueError(f"RoPE2D needs a head width divisible by 4, got {D}")
    if positions.shape != (B, N, 2):
        raise ValueError(f"positions must be {(B, N, 2)}, got {tuple(positions.shape)}")
    dtype = compute_dtype or tokens.dtype
    tokens = tokens.to(dtype)
    quarter = D // 4
    half = D // 2
    adt = torch.float64 if dtype == torch.float64 else torch.float32
    ang_y = rope_angles(positions[..., 0], quarter, base, f0, adt)
    ang_x = rope_angles(positions[..., 1], quarter, base, f0, adt)
    return torch.cat((_rotate(tokens[..., :half], ang_y, dtype),
                      _rotate(tokens[..., half:], ang_x, dtype)), dim=-1)


def rope_tables(positions: Tensor, head_dim: int, base: float = 100.0, f0: float = 1.0,
                dtype: torch.dtype = torch.float32) -> tuple[Tensor, Tensor]:
    """``cos`` and ``sin`` tables ``(B, 1, N, D)`` of :func:`rope_2d` for a head width ``D``
    (float32 trigonometry, or float64 for float64, cast to ``dtype``)."""
    quarter = head_dim // 4
    adt = torch.float64 if dtype == torch.float64 else torch.float32
    ay = rope_angles(positions[..., 0], quarter, base, f0, adt)
    ax = rope_angles(positions[..., 1], quarter, base, f0, adt)
    cy, sy, cx, sx = (t.to(dtype) for t in (ay.cos(), ay.sin(), ax.cos(), ax.sin()))
    return torch.cat((cy, cy, cx, cx), dim=-1), torch.cat((sy, sy, sx, sx), dim=-1)


def apply_rope_tables(tokens: Tensor, cos: Tensor, sin: Tensor) -> Tensor:
    """``tokens * cos + rotate_half_pairs(tokens) * sin`` (the same arithmetic as
    :func:`rope_2d`, with precomputed tables)."""
    *lead, D = tokens.shape
    q = D // 4
    u = tokens.reshape(*lead, 2, 2, q)
    rot = torch.stack((-u[..., 1, :], u[..., 0, :]), dim=-2).reshape(*lead, D)
    return tokens * cos + rot * sin


class RoPE2D(torch.nn.Module):
    """Module wrapper of :func:`rope_2d` (no parameters) that caches the cos/sin tables of the
    last few position tensors (a frame reuses the same positions in every layer).

    Args:
        base: frequency base (100 for ``RoPE100``).
        fp16: round the tokens to float16 and do the rotation arithmetic in float16 (the
            float32 sines and cosines rounded to float16), as the official encoder does
            (``q.to(torch.float16)`` before its RoPE), then return float32. Off by default.
    """

    def __init__(self, base: float = 100.0, f0: float = 1.0, fp16: bool = False) -> None:
        super().__init__()
        self.base = float(base)
        self.f0 = float(f0)
        self.fp16 = fp16
        self._cache: list[tuple[Tensor, int, torch.dtype, Tensor, Tensor]] = []

    def _tables(self, positions: Tensor, head_dim: int, dtype: torch.dtype
                ) -> tuple[Tensor, Tensor]:
        for pos, d, dt, c, s in self._cache:
            if (d == head_dim and dt == dtype and pos.device == positions.device
                    and pos.shape == positions.shape and torch.equal(pos, positions)):
                return c, s
        c, s = rope_tables(positions, head_dim, self.base, self.f0, dtype)
        self._cache = [(positions.detach().clone(), head_dim, dtype, c, s)] + self._cache[:7]
        return c, s

    def forward(self, tokens: Tensor, positions: Tensor) -> Tensor:
        B, _, N, D = tokens.shape
        if D % 4:
            raise ValueError(f"RoPE2D needs a head width divisible by 4, got {D}")
        if positions.shape != (B, N, 2):
            raise ValueError(f"positions must be {(B, N, 2)}, got {tuple(positions.shape)}")
        if self.fp16 and tokens.dtype == torch.float32:
            c, s = self._tables(positions, D, torch.float16)
            return apply_rope_tables(tokens.to(torch.float16), c, s).to(tokens.dtype)
        c, s = self._tables(positions, D, tokens.dtype)
        return apply_rope_tables(tokens, c, s)

    def extra_repr(self) -> str:
        return f"base={self.base}, f0={self.f0}, fp16={self.fp16}"

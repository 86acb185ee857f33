"""The recurrent part: state tokens, the interleaved decoders, and the pose memory.

At each of the ``D`` layers the state block (queries = state tokens) and the image block
(queries = [pose token, image tokens, human tokens]) both read the previous layer's pair, so
they update in parallel. The pose memory (``pose_retriever``) is CUT3R's ``LocalMemory``: a
bank of ``local_mem_size`` slots written with [mean encoder token, output pose token] and read
with the mean encoder token to give the next frame's pose token.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from gush3r.foundation.blocks import DecoderBlock, Linear


class PoseMemory(nn.Module):
    """CUT3R's ``LocalMemory`` (``pose_retriever.*``).

    Args:
        size: memory slots M.
        k_dim: key width (encoder width).
        v_dim: value width (decoder width); slots are ``2 v_dim`` wide.
        num_heads: heads of its decoder blocks.
    """

    def __init__(self, size: int, k_dim: int, v_dim: int, num_heads: int, depth: int = 2,
                 mlp_ratio: float = 4.0) -> None:
        super().__init__()
        self.v_dim = v_dim
        self.proj_q = Linear(k_dim, v_dim)
        self.masked_token = nn.Parameter(torch.randn(1, 1, v_dim) * 0.2)
        self.mem = nn.Parameter(torch.randn(1, size, 2 * v_dim) * 0.2)
        self.write_blocks = nn.ModuleList(
            DecoderBlock(2 * v_dim, num_heads, mlp_ratio) for _ in range(depth))
        self.read_blocks = nn.ModuleList(
            DecoderBlock(2 * v_dim, num_heads, mlp_ratio) for _ in range(depth))

    def write(self, mem: Tensor, key: Tensor, value: Tensor) -> Tensor:
        """mem ``(B, M, 2C)``, key ``(B, 1, k_dim)``, value ``(B, 1, C)`` -> new mem."""
        feat = torch.cat((self.proj_q(key), value), dim=-1)
        for blk in self.write_blocks:
            mem, _ = blk(mem, feat, None, None)
        return mem

    def read(self, query: Tensor, mem: Tensor) -> Tensor:
        """query ``(B, 1, k_dim)`` -> ``(B, 1, C)`` retrieved pose token."""
        x = self.proj_q(query)
        x = torch.cat((x, self.masked_token.expand(x.shape[0], -1, -1)), dim=-1)
        for blk in self.read_blocks:
            x, _ = blk(x, mem, None, None)
        return x[..., -self.v_dim:]


def state_positions(state_size: int, batch: int, device: torch.device | str = "cpu") -> Tensor:
    """``(batch, S, 2)`` int64 RoPE positions of the state tokens: token i at
    ``(i // w, i % w)`` with ``w = floor(sqrt(S))`` made even."""
    w = int(state_size ** 0.5)
    w = w + 1 if w % 2 == 1 else w
    i = torch.arange(state_size, device=device)
    pos = torch.stack((i // w, i % w), dim=-1)
    return pos[None].expand(batch, -1, -1).contiguous()


@dataclass
class DecoderOutput:
    """Result of one pass of the two decoders.

    Attributes:
        state: ``(B, S, C)`` new state tokens (``dec_norm_state`` applied).
        layers: ``D + 1`` image-stream tensors: the encoder output ``(B, N, enc_dim)``, then
            each block's output ``(B, 1 + N + K, C)``; the last has ``dec_norm`` applied.
        logits: per layer, the state->image cross-attention logits: ``(B, heads, S, 1 + N + K)``
            (``logits="full"``), their mean over the image stream ``(B, heads, S)``
            (``"mean"``), or nothing.
    """

    state: Tensor
    layers: list[Tensor]
    logits: list[Tensor]


def run_decoders(state_blocks: nn.ModuleList, image_blocks: nn.ModuleList, state_norm: nn.Module,
                 image_norm: nn.Module, state: Tensor, state_pos: Tensor, enc_out: Tensor,
                 image_tokens: Tensor, image_pos: Tensor, logits: str = "none") -> DecoderOutput:
    """Run the interleaved decoders.

    Args:
        state: ``(B, S, C)`` state tokens going in.
        enc_out: ``(B, N, enc_dim)`` encoder output (kept as the first hook layer).
        image_tokens: ``(B, 1 + N + K, C)`` [pose, embedded image tokens, human tokens].
        image_pos: ``(B, 1 + N + K, 2)`` their positions.
        logits: what to keep of the state blocks' cross-attention logits (``"none"``,
            ``"mean"`` for the TTT3R gate, ``"full"`` for inspection).
    """
    layers: list[Tensor] = [enc_out]
    kept: list[Tensor] = []
    f_state, f_img = state, image_tokens
    for blk_state, blk_img in zip(state_blocks, image_blocks, strict=True):
        new_state, lg = blk_state(f_state, f_img, state_pos, image_pos, logits=logits)
        new_img, _ = blk_img(f_img, f_state, image_pos, state_pos)
        f_state, f_img = new_state, new_img
        layers.append(f_img)
        if lg is not None:
            kept.append(lg)
    layers[-1] = image_norm(layers[-1])
    return DecoderOutput(state=state_norm(f_state), layers=layers, logits=kept)


def ttt3r_gate(logits: list[Tensor]) -> Tensor:
    """TTT3R's per-state-token update gate.

    Args:
        logits: per layer, the pre-softmax state->image logits ``(B, heads, S, N_img)`` or
            their mean over the image tokens ``(B, heads, S)``.

    Returns:
        ``(B, S)`` gate ``sigmoid(mean over layers, heads and image tokens)``.
    """
    stacked = torch.stack(logits, dim=1)  # (B, L, h, S[, N])
    if stacked.ndim == 5:
        stacked = stacked.mean(dim=4)
    return torch.sigmoid(stacked.mean(dim=(1, 2)))

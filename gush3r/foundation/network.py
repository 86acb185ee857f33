"""The Human3R network: CUT3R encoder/decoders/heads plus the human branch, one frame per call.

:class:`Human3RNet` holds every parameter under the official state-dict names and computes one
frame from explicit recurrent inputs (:meth:`Human3RNet.forward_frame`). The streaming API on
top (preprocessing, tracking, resets, pose chaining, focal estimation) is
:class:`gush3r.foundation.human3r.Human3R`.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from gush3r.foundation.blocks import DecoderBlock, EncoderBlock, LayerNorm6, Linear, PatchEmbed
from gush3r.foundation.config import Human3RConfig
from gush3r.foundation.detection import (
    Detections,
    detect,
    head_location,
    head_patch,
    mhmr_to_image,
    nms,
)
from gush3r.foundation.dinov2 import DinoV2Backbone
from gush3r.foundation.heads.downstream import BodyOutputs, DenseOutputs, DownstreamHead
from gush3r.foundation.recurrent import (
    DecoderOutput,
    PoseMemory,
    run_decoders,
    state_positions,
    ttt3r_gate,
)
from gush3r.foundation.rope import RoPE2D

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


@dataclass
class NetOutputs:
    """Everything one frame computes (batch B = 1 when humans are involved).

    Shapes: ``N = h*w`` CUT3R tokens, ``n*n`` DINOv2 cells, ``K`` humans, ``S`` state tokens,
    ``M`` memory slots, ``C`` decoder width.

    Attributes:
        enc_feat: ``(B, N, enc_dim)`` encoder output; enc_pos ``(B, N, 2)``.
        dino_feat: ``(B, n*n, dino_dim)`` DINOv2 patch tokens.
        det_scores_raw: ``(B, n*n, 1)`` detection probabilities before NMS.
        det_scores: ``(B, n, n, 1)`` after NMS.
        mask: ``(B, R, R, 1)`` human mask in padded-MHMR pixels.
        detections: kept cells.
        head_loc: ``(K, 2)`` head (x, y) in padded-MHMR pixels.
        head_rc: ``(K, 2)`` (row, col) CUT3R patch of each head.
        dino_tokens: ``(1, K, dino_dim)``; cut3r_tokens ``(1, K, enc_dim)``;
        human_in: ``(1, K, C)`` fused human tokens H_t fed to the decoder; human_pos ``(1, K, 2)``.
        pose_in: ``(B, 1, C)`` pose token fed; pose_retrieved: memory read (None if fresh).
        state_in, mem_in: recurrent inputs.
        decoder: the decoders' output (hook layers, logits).
        dense: pointmaps, colour, pose. body: body-head outputs (None without humans).
        gate: ``(B, S)`` TTT3R gate (None when not applied).
        state_out, mem_out: recurrent outputs after the update rule.
        mem_new: memory after writing, before the update mask.
    """

    enc_feat: Tensor
    enc_pos: Tensor
    dino_feat: Tensor
    det_scores_raw: Tensor
    det_scores: Tensor
    mask: Tensor
    detections: Detections
    head_loc: Tensor
    head_rc: Tensor
    dino_tokens: Tensor
    cut3r_tokens: Tensor
    human_in: Tensor
    human_pos: Tensor
    pose_in: Tensor
    pose_retrieved: Tensor | None
    state_in: Tensor
    mem_in: Tensor
    decoder: DecoderOutput
    dense: DenseOutputs
    body: BodyOutputs | None
    gate: Tensor | None
    state_out: Tensor
    mem_out: Tensor
    mem_new: Tensor

    @property
    def n_humans(self) -> int:
        return len(self.detections)

    @property
    def pose_token_out(self) -> Tensor:
        """``(B, 1, C)`` normalised output pose token."""
        return self.decoder.layers[-1][:, :1]

    @property
    def image_tokens_out(self) -> Tensor:
        """F'_t ``(B, N, C)``: normalised last-layer image tokens."""
        N = self.enc_feat.shape[1]
        return self.decoder.layers[-1][:, 1:1 + N]

    @property
    def human_tokens_out(self) -> Tensor:
        """H'_t ``(B, K, C)``: normalised last-layer human tokens."""
        N = self.enc_feat.shape[1]
        return self.decoder.layers[-1][:, 1 + N:]

    @property
    def image_hook_layers(self) -> list[Tensor]:
        """The four layers a DPT head reads, image tokens only: the encoder output, decoder
        layers ``D/2`` and ``3D/4``, and F'_t."""
        layers = self.decoder.layers
        D = len(layers) - 1
        end = 1 + self.enc_feat.shape[1]
        return [layers[0], layers[D * 2 // 4][:, 1:end], layers[D * 3 // 4][:, 1:end],
                layers[D][:, 1:end]]

    @property
    def state_new(self) -> Tensor:
        return self.decoder.state


class Human3RNet(nn.Module):
    """All parameters of a Human3R layout (official names) and the per-frame computation."""

    def __init__(self, cfg: Human3RConfig) -> None:
        super().__init__()
        self.cfg = cfg
        ed, dd = cfg.enc_dim, cfg.dec_dim
        rope = RoPE2D(cfg.rope_base)
        enc_rope = RoPE2D(cfg.rope_base, fp16=cfg.enc_rope_fp16)
        self.pose_token = nn.Parameter(torch.randn(1, 1, dd) * 0.02)
        # training-time / ray-map-branch parameters, kept so official checkpoints load strictly
        self.masked_img_token = nn.Parameter(torch.randn(1, ed) * 0.02)
        self.masked_ray_map_token = nn.Parameter(torch.randn(1, ed) * 0.02)
        self.masked_smpl_token = nn.Parameter(torch.randn(1, ed) * 0.02)
        self.mhmr_masked_smpl_token = nn.Parameter(torch.randn(1, cfg.dino_dim) * 0.02)
        self.mhmr_masked_img_token = nn.Parameter(torch.randn(1, cfg.dino_dim) * 0.02)
        self.patch_embed = PatchEmbed(cfg.patch_size, 3, ed)
        self.patch_embed_ray_map = PatchEmbed(cfg.patch_size, 6, ed)
        self.enc_blocks = nn.ModuleList(
            EncoderBlock(ed, cfg.enc_heads, cfg.mlp_ratio, enc_rope) for _ in range(cfg.enc_depth))
        self.enc_norm = LayerNorm6(ed)
        self.decoder_embed = Linear(ed, dd)
        self.dec_blocks = nn.ModuleList(
            DecoderBlock(dd, cfg.dec_heads, cfg.mlp_ratio, rope) for _ in range(cfg.dec_depth))
        self.dec_norm = LayerNorm6(dd)
        self.enc_blocks_ray_map = nn.ModuleList(
            EncoderBlock(ed, cfg.ray_enc_heads, cfg.mlp_ratio, rope)
            for _ in range(cfg.ray_enc_depth))
        self.enc_norm_ray_map = LayerNorm6(ed)
        self.pose_retriever = PoseMemory(cfg.local_mem_size, ed, dd, cfg.dec_heads,
                                         cfg.mem_depth, cfg.mlp_ratio)
        self.register_tokens = nn.Embedding(cfg.state_size, ed)
        self.backbone = DinoV2Backbone(dim=cfg.dino_dim, depth=cfg.dino_depth,
                                       num_heads=cfg.dino_heads, patch=cfg.dino_patch,
                                       pos_grid=cfg.dino_pos_grid,
                                       interpolate_offset=cfg.dino_interpolate_offset)
        self.decoder_embed_state = Linear(ed, dd)
        self.dec_blocks_state = nn.ModuleList(
            DecoderBlock(dd, cfg.state_dec_heads, cfg.mlp_ratio, rope)
            for _ in range(cfg.dec_depth))
        self.dec_norm_state = LayerNorm6(dd)
        self.downstream_head = DownstreamHead(cfg, rope)
        self.register_buffer("_imagenet_mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1),
                             persistent=False)
        self.register_buffer("_imagenet_std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1),
                             persistent=False)

    def reset_constant_buffers(self) -> None:
        """Refill the non-persistent buffers (the ImageNet normalisation). No state dict holds
        them, so a model built on the meta device and allocated with ``to_empty`` needs this."""
        with torch.no_grad():
            self._imagenet_mean.copy_(torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1))
            self._imagenet_std.copy_(torch.tensor(IMAGENET_STD).view(1, 3, 1, 1))

    # -- pieces -------------------------------------------------------------------------------
    def encode(self, img: Tensor) -> tuple[Tensor, Tensor]:
        """img ``(B, 3, H, W)`` in [-1, 1] -> tokens ``(B, N, enc_dim)``, positions
        ``(B, N, 2)``."""
        x, pos = self.patch_embed(img)
        for blk in self.enc_blocks:
            x = blk(x, pos)
        return self.enc_norm(x), pos

    def encode_human(self, img_mhmr: Tensor) -> Tensor:
        """img_mhmr ``(B, 3, R, R)`` in [-1, 1] (padded with -1) -> ``(B, n*n, dino_dim)``."""
        x = (img_mhmr * 0.5 + 0.5 - self._imagenet_mean) / self._imagenet_std
        return self.backbone(x)

    def initial_state(self, batch: int = 1) -> tuple[Tensor, Tensor]:
        """State tokens ``(B, S, C)`` and pose memory ``(B, M, 2C)`` before the first frame."""
        state = self.decoder_embed_state(self.register_tokens.weight)[None].expand(batch, -1, -1)
        mem = self.pose_retriever.mem.expand(batch, -1, -1)
        return state, mem

    # -- one frame ----------------------------------------------------------------------------
    def forward_frame(self, img: Tensor, img_mhmr: Tensor, state: Tensor, mem: Tensor, *,
                      fresh: bool, use_ttt3r: bool = True, update: bool = True,
                      with_features: bool = False, full_logits: bool = False,
                      detections: Detections | None = None) -> NetOutputs:
        """Run one frame.

        Args:
            img: ``(1, 3, H, W)`` in [-1, 1], H and W multiples of the patch size.
            img_mhmr: ``(1, 3, R, R)`` the same image fitted and padded to ``mhmr_img_res``.
            state, mem: recurrent state ``(1, S, C)`` and pose memory ``(1, M, 2C)``.
            fresh: True for the first frame of a (re)started stream: the pose token is the
                learned one (no memory read) and the TTT3R gate is not applied.
            use_ttt3r: gate the state update (TTT3R); else the new state replaces the old.
            update: False runs the frame without changing state or memory.
            with_features: also return the self DPT head's finest features.
            full_logits: keep the state blocks' full cross-attention logits (inspection; the
                gate only needs their mean, computed without forming them).
            detections: the DINOv2 cells of the people to run the body branch on, instead of
                the thresholded scores (training: the ground-truth heads' cells, so that every
                person gets a body and the outputs line up with the targets); their ``score``
                is replaced by the predicted score at each cell.
        """
        cfg = self.cfg
        B, _, H, W = img.shape
        if B != 1:
            raise ValueError(f"forward_frame runs one image at a time (batch 1), got batch {B}")
        R = cfg.mhmr_img_res
        if img_mhmr.shape[-2:] != (R, R):
            raise ValueError(f"img_mhmr must be {R}x{R} for this model, got "
                             f"{tuple(img_mhmr.shape[-2:])}")
        p, n = cfg.patch_size, cfg.dino_grid
        h, w = H // p, W // p
        enc_feat, enc_pos = self.encode(img)

        dino = self.encode_human(img_mhmr)
        head = self.downstream_head
        raw_scores = head.detect(dino)
        scores = nms(raw_scores.transpose(1, 2).reshape(B, 1, n, n), cfg.nms_kernel)
        scores = scores.permute(0, 2, 3, 1)
        mask = head.segment(dino).transpose(1, 2).reshape(B, cfg.dino_patch ** 2, n, n)
        mask = torch.nn.functional.pixel_shuffle(mask, cfg.dino_patch).permute(0, 2, 3, 1)
        if detections is None:
            dets = detect(scores, cfg.det_threshold)
        else:
            dets = Detections(detections.image, detections.row, detections.col,
                              raw_scores.reshape(B, n, n)[detections.image, detections.row,
                                                          detections.col])
        dino_grid = dino.reshape(B, n, n, -1)
        dino_tok = dino_grid[dets.image, dets.row, dets.col]
        offset = head.mlp_offset(dino_tok)
        loc = head_location(dets.row, dets.col, offset, cfg.dino_patch)
        uv = mhmr_to_image(loc, R, H, W)
        prow, pcol = head_patch(uv, p)
        enc_grid = enc_feat.reshape(B, h, w, -1)
        pos_grid = enc_pos.reshape(B, h, w, 2)
        cut3r_tok = enc_grid[dets.image, prow, pcol]
        human_pos = pos_grid[dets.image, prow, pcol][None]
        human_in = head.mlp_fuse(torch.cat((dino_tok, cut3r_tok), dim=-1))[None]
        K = human_in.shape[1]

        global_feat = enc_feat.mean(dim=1, keepdim=True)
        if fresh:
            pose_in, retrieved = self.pose_token.expand(B, -1, -1), None
        else:
            retrieved = self.pose_retriever.read(global_feat, mem)
            pose_in = retrieved
        pose_pos = -torch.ones(B, 1, 2, dtype=enc_pos.dtype, device=enc_pos.device)
        s_pos = state_positions(cfg.state_size, B, img.device)
        tokens = torch.cat((pose_in, self.decoder_embed(enc_feat), human_in), dim=1)
        tok_pos = torch.cat((pose_pos, enc_pos, human_pos), dim=1)
        # TTT3R gates the update from the second frame of a stream on; the official code also
        # computes the logits on the first frame (there with an explicit attention)
        want_gate = use_ttt3r and not fresh
        mode = "full" if full_logits else ("mean" if want_gate else "none")
        dec = run_decoders(self.dec_blocks_state, self.dec_blocks, self.dec_norm_state,
                           self.dec_norm, state, s_pos, enc_feat, tokens, tok_pos, mode)
        last = dec.layers[-1]
        mem_new = self.pose_retriever.write(mem, global_feat, last[:, :1])
        end = 1 + h * w
        D = cfg.dec_depth
        # the heads read the last layer with the pose token first (human tokens removed)
        hooks = [dec.layers[0], dec.layers[D * 2 // 4][:, 1:end],
                 dec.layers[D * 3 // 4][:, 1:end], last[:, :end]]
        dense = head.dense(hooks, (H, W), enc_pos, with_features=with_features)
        body = head.body(last[:, end:], dino_tok[None]) if K else None

        u = 1.0 if update else 0.0
        gate = None
        if want_gate:
            gate = ttt3r_gate(dec.logits)
            g = u * gate[..., None]
        else:
            g = u
        state_out = dec.state * g + state * (1 - g)
        mem_out = mem_new * u + mem * (1 - u)
        return NetOutputs(
            enc_feat=enc_feat, enc_pos=enc_pos, dino_feat=dino, det_scores_raw=raw_scores,
            det_scores=scores, mask=mask, detections=dets, head_loc=loc,
            head_rc=torch.stack((prow, pcol), dim=-1), dino_tokens=dino_tok[None],
            cut3r_tokens=cut3r_tok[None], human_in=human_in, human_pos=human_pos, pose_in=pose_in,
            pose_retrieved=retrieved, state_in=state, mem_in=mem, decoder=dec, dense=dense,
            body=body, gate=gate, state_out=state_out, mem_out=mem_out, mem_new=mem_new)

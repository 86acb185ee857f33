"""All of Human3R's heads under one module (``downstream_head.*`` in the state dict).

- ``dpt_self``: self-view pointmap + confidence; ``dpt_rgb``: colour; ``dpt_cross``: world
  pointmap + confidence after two ``final_transform`` blocks conditioned on the pose token.
- ``pose_head``: camera pose from the normalised output pose token.
- detection on DINOv2 tokens (``mlp_classif`` score, ``mlp_offset`` sub-patch offset) and the
  per-cell mask (``mlp_msk``, ``p*p`` values per DINOv2 cell).
- ``mlp_fuse``: the human token ``H_t`` from [DINOv2 token, CUT3R encoder token].
- the body head: ``decpose`` (6D rotations), ``decshape``, ``decexpression`` read
  [H'_t, DINOv2 token], ``deccam`` (head-joint translation) reads H'_t only; rotations and shape
  are residuals on the ``init_*`` buffers.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from gush3r.foundation.blocks import ConditionModulationBlock, Mlp, RegressionMlp, relu_mlp
from gush3r.foundation.config import Human3RConfig
from gush3r.foundation.heads.activations import (
    conf_exp,
    exp_radial,
    pose_activation,
    rgb_sigmoid,
    rot6d_to_matrix,
    score_sigmoid,
)
from gush3r.foundation.heads.dpt import DPTHead
from gush3r.foundation.rope import RoPE2D


@dataclass
class DenseOutputs:
    """Per-pixel and camera outputs of one frame (B images of H x W).

    Attributes:
        pts3d_self: ``(B, H, W, 3)`` points in the frame's own camera.
        conf_self: ``(B, H, W)`` confidence (>= 1).
        pts3d_world: ``(B, H, W, 3)`` points in the world (first camera) frame.
        conf_world: ``(B, H, W)``.
        rgb: ``(B, H, W, 3)`` in [-1, 1].
        pose: ``(B, 7)`` activated ``[t, q_wxyz]`` camera-to-world.
        features: ``(B, feature_dim, H/2, W/2)`` finest DPT features of the self head.
    """

    pts3d_self: Tensor
    conf_self: Tensor
    pts3d_world: Tensor
    conf_world: Tensor
    rgb: Tensor
    pose: Tensor
    features: Tensor | None = None


@dataclass
class BodyOutputs:
    """Raw body-head outputs for K humans of one image.

    Attributes:
        pose6d: ``(1, K, 6 J)``; rotmat: ``(1, K, J, 3, 3)``; shape: ``(1, K, n_shape)``;
        expression: ``(1, K, n_expression)``; transl: ``(1, K, 3)`` head-joint position in the
        camera frame.
    """

    pose6d: Tensor
    rotmat: Tensor
    shape: Tensor
    expression: Tensor
    transl: Tensor


#: people per image the fresh detection classifier's bias assumes (the synthetic data: 1.9)
HEADS_PER_IMAGE = 2.0


def detection_prior_logit(grid: int, heads: float = HEADS_PER_IMAGE) -> float:
    """``log(pi / (1 - pi))`` for ``pi = heads / grid**2``, the prior probability that one
    of the ``grid x grid`` DINOv2 cells holds a head (CenterNet's ``-log((1 - pi) / pi)``)."""
    pi = min(max(heads / float(grid * grid), 1e-6), 0.5)
    return math.log(pi / (1.0 - pi))


class DownstreamHead(nn.Module):
    def __init__(self, cfg: Human3RConfig, rope: RoPE2D) -> None:
        super().__init__()
        ed, dd, bd = cfg.enc_dim, cfg.dec_dim, cfg.dino_dim
        dims = (ed, dd, dd, dd)
        dpt = dict(feature_dim=cfg.dpt_feature_dim, last_dim=cfg.dpt_last_dim,
                   layer_dims=cfg.dpt_layer_dims, patch_size=cfg.patch_size)
        self.dpt_self = DPTHead(4, dims, **dpt)
        self.final_transform = nn.ModuleList(
            ConditionModulationBlock(dd, cfg.dec_heads, cfg.mlp_ratio, rope) for _ in range(2))
        self.dpt_cross = DPTHead(4, dims, **dpt)
        self.dpt_rgb = DPTHead(3, dims, **dpt)
        self.pose_head = _PoseHead(dd)
        p = cfg.dino_patch
        self.mlp_classif = relu_mlp([bd, bd, 1])
        # CenterNet's prior-probability bias: a fresh classifier starts at the chance that a
        # cell holds a head (HEADS_PER_IMAGE over the n x n grid) instead of p = 0.5, so the
        # focal loss is not swamped by the negatives at the start (loaded weights replace it)
        with torch.no_grad():
            self.mlp_classif[-1].bias.fill_(detection_prior_logit(cfg.dino_grid))
        self.mlp_offset = relu_mlp([bd, bd, 2])
        self.mlp_msk = RegressionMlp(bd, p * p, ratio=1)
        self.mlp_fuse = RegressionMlp(ed + bd, dd, ratio=4)
        body = cfg.body
        self.n_joints, self.n_shape = body.n_joints, body.n_shape
        self.n_expression = body.n_expression
        self.deccam = RegressionMlp(dd, 3)
        self.decpose = RegressionMlp(dd + bd, 6 * body.n_joints)
        self.decshape = RegressionMlp(dd + bd, body.n_shape)
        self.decexpression = (RegressionMlp(dd + bd, body.n_expression)
                              if body.n_expression else None)
        # Initial values the body head's outputs are residuals on. The released checkpoints
        # store them (SMPL mean pose for the first 24 joints); built from scratch they are the
        # identity rotation and the mean shape (zero betas; Anny's phenotypes at 0.5, the
        # middle of their [0, 1] range, where the clamp of body_params lets gradients through).
        eye6 = torch.eye(3)[:, :2].reshape(1, 6).repeat(1, body.n_joints)
        self.register_buffer("init_body_pose", eye6)
        mean_shape = 0.5 if body.model == "anny" else 0.0
        self.register_buffer("init_betas", torch.full((1, body.n_shape), mean_shape))
        self.register_buffer("init_betas_kid", torch.zeros(1, body.n_shape + 1))
        self.register_buffer("init_cam", torch.zeros(1, 3))
        self.register_buffer("init_expression", torch.zeros(1, body.n_expression))

    # -- human branch -------------------------------------------------------------------------
    def detect(self, dino_tokens: Tensor) -> Tensor:
        """``(B, N, C_dino)`` -> ``(B, N, 1)`` detection probability per DINOv2 cell."""
        return score_sigmoid(self.mlp_classif(dino_tokens))

    def segment(self, dino_tokens: Tensor) -> Tensor:
        """``(B, N, C_dino)`` -> ``(B, N, p*p)`` mask probabilities per cell."""
        return score_sigmoid(self.mlp_msk(dino_tokens))

    def body(self, human_out: Tensor, dino_token: Tensor) -> BodyOutputs:
        """Body parameters from the decoder's human tokens.

        Args:
            human_out: ``(1, K, dec_dim)`` H'_t (decoder output, normalised).
            dino_token: ``(1, K, dino_dim)`` the DINOv2 token at each detection.
        """
        x = torch.cat((human_out, dino_token), dim=-1)
        pose6d = self.decpose(x) + self.init_body_pose
        shape = self.decshape(x) + self.init_betas
        cam = self.deccam(human_out)
        if self.decexpression is not None:
            expr = self.decexpression(x) + self.init_expression
        else:
            expr = x.new_zeros(*x.shape[:2], 0)
        B, K = pose6d.shape[:2]
        rotmat = rot6d_to_matrix(pose6d.reshape(B, K, self.n_joints, 6))
        return BodyOutputs(pose6d=pose6d, rotmat=rotmat, shape=shape, expression=expr,
                           transl=exp_radial(cam))

    # -- dense + pose -------------------------------------------------------------------------
    def dense(self, layers: list[Tensor], image_size: tuple[int, int], img_pos: Tensor,
              with_features: bool = False) -> DenseOutputs:
        """Pointmaps, colour and camera.

        Args:
            layers: the four hook layers: encoder output ``(B, N, enc_dim)``, two decoder
                layers with image tokens only ``(B, N, dec_dim)``, and the normalised last
                layer with the pose token first ``(B, 1 + N, dec_dim)`` (human tokens removed).
            image_size: ``(H, W)``.
            img_pos: ``(B, N, 2)`` image-token positions.
        """
        last = layers[3]
        pose_token = last[:, 0]
        tokens = last[:, 1:]
        pose = pose_activation(self.pose_head(pose_token))
        cross = tokens
        for blk in self.final_transform:
            cross = blk(cross, pose_token, img_pos)
        x_self = [layers[0], layers[1], layers[2], tokens]
        x_cross = [layers[0], layers[1], layers[2], cross]
        if with_features:
            out_self, feats = self.dpt_self(x_self, image_size, return_features=True)
        else:
            out_self, feats = self.dpt_self(x_self, image_size), None
        out_rgb = self.dpt_rgb(x_self, image_size)
        out_cross = self.dpt_cross(x_cross, image_size)
        fs = out_self.permute(0, 2, 3, 1).contiguous()
        fc = out_cross.permute(0, 2, 3, 1).contiguous()
        return DenseOutputs(
            pts3d_self=exp_radial(fs[..., :3]), conf_self=conf_exp(fs[..., 3]),
            pts3d_world=exp_radial(fc[..., :3]), conf_world=conf_exp(fc[..., 3]),
            rgb=rgb_sigmoid(out_rgb.permute(0, 2, 3, 1)), pose=pose, features=feats)


class _PoseHead(nn.Module):
    """``mlp``: dec_dim -> 4 dec_dim -> 7 (the official ``PoseDecoder``)."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.mlp = Mlp(dim, dim * 4, 7)

    def forward(self, x: Tensor) -> Tensor:
        return self.mlp(x)

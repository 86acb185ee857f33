"""What the foundation model hands on for one frame (DESIGN.md's ``PriorFrame``)."""

from __future__ import annotations

from dataclasses import dataclass

from torch import Tensor

from gush3r.body.base import BodyParams


@dataclass
class HumanPriors:
    """The K humans of one frame (K may be 0), in detection order (row-major DINOv2 cells).

    Attributes:
        track_ids: ``(K,)`` int64 identities, stable across frames (Human3R's tracker).
        scores: ``(K,)`` detection scores after NMS.
        head_uv: ``(K, 2)`` head position (x, y) in network-image pixels.
        head_patch: ``(K, 2)`` (row, col) of the CUT3R patch of each head.
        tokens: ``(K, C)`` H'_t, the decoder's output human tokens.
        fused_tokens: ``(K, C)`` H_t, the human tokens fed to the decoder.
        dino_tokens: ``(K, C_dino)`` the DINOv2 token of each detection.
        rotations: ``(K, J, 3, 3)`` body-head joint rotations (root first).
        pose6d: ``(K, 6 J)`` the same as raw 6D values.
        shape: ``(K, n_shape)`` betas (SMPL-X) or phenotypes (Anny).
        expression: ``(K, n_expression)``.
        transl: ``(K, 3)`` camera-frame position of the head joint (SMPL-X layout) or of the
            root (Anny layout), metres.
        body: the same as :class:`BodyParams` of the model's body model, camera frame (None
            without a body model).
        vertices: ``(K, V, 3)`` posed vertices in the world frame (None without a body model).
    """

    track_ids: Tensor
    scores: Tensor
    head_uv: Tensor
    head_patch: Tensor
    tokens: Tensor
    fused_tokens: Tensor
    dino_tokens: Tensor
    rotations: Tensor
    pose6d: Tensor
    shape: Tensor
    expression: Tensor
    transl: Tensor
    body: BodyParams | None = None
    vertices: Tensor | None = None

    def __len__(self) -> int:
        return int(self.track_ids.numel())


@dataclass
class PriorFrame:
    """The foundation model's output for frame ``index`` (batch B = 1).

    Attributes:
        index: frame index in the stream (0-based).
        image: ``(1, 3, H, W)`` the network image in [0, 1].
        image_tokens: ``(1, P, C)`` F'_t, the decoder's normalised output image tokens
            (``P = h * w``).
        grid: ``(h, w)`` token grid.
        hook_layers: the four layers a DPT head reads, image tokens only: encoder output
            ``(1, P, enc_dim)``, decoder layers ``D/2`` and ``3D/4`` ``(1, P, C)``, and F'_t.
        pose_token: ``(1, C)`` normalised output pose token.
        human_tokens: ``(1, K, C)`` H'_t.
        pts_world: ``(1, H, W, 3)`` pointmap in the world frame (the first camera, chained
            across resets); conf_world ``(1, H, W)`` (>= 1).
        pts_self: ``(1, H, W, 3)`` pointmap in this camera; conf_self ``(1, H, W)``.
        rgb: ``(1, H, W, 3)`` the model's colour head in [0, 1].
        c2w: ``(1, 4, 4)`` camera-to-world (OpenCV axes).
        K: ``(1, 3, 3)`` intrinsics estimated from ``pts_self``.
        humans: the detected people.
        human_mask: ``(1, H, W)`` probability that a pixel shows a person.
        detection_scores: ``(1, n, n)`` DINOv2-cell scores after NMS.
        reset_after: True when the model's state was reset after this frame.
    """

    index: int
    image: Tensor
    image_tokens: Tensor
    grid: tuple[int, int]
    hook_layers: list[Tensor]
    pose_token: Tensor
    human_tokens: Tensor
    pts_world: Tensor
    conf_world: Tensor
    pts_self: Tensor
    conf_self: Tensor
    rgb: Tensor
    c2w: Tensor
    K: Tensor
    humans: HumanPriors
    human_mask: Tensor
    detection_scores: Tensor
    reset_after: bool = False

    @property
    def size(self) -> tuple[int, int]:
        """``(H, W)``."""
        return int(self.image.shape[-2]), int(self.image.shape[-1])

"""What the foundation model hands on for one frame (DESIGN.md's ``PriorFrame``)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import torch
from torch import Tensor

from gush3r.body.base import BodyModel, BodyParams
from gush3r.foundation.preprocess import NetworkCrop
from gush3r.typing import Float, Int, Shaped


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
        transl: ``(K, 3)`` camera-frame position of the head joint, metres (both layouts, as
            Human3R's ``deccam``: the head is where the person was detected).
        body: the same as :class:`BodyParams` of the model's body model, camera frame (None
            without a body model).
        vertices: ``(K, V, 3)`` posed vertices in the world frame (None without a body model).
    """

    track_ids: Int[Tensor, " K"]
    scores: Float[Tensor, " K"]
    head_uv: Float[Tensor, "K 2"]
    head_patch: Int[Tensor, "K 2"]
    tokens: Float[Tensor, "K C"]
    fused_tokens: Float[Tensor, "K C"]
    dino_tokens: Float[Tensor, "K C_dino"]
    rotations: Float[Tensor, "K J 3 3"]
    pose6d: Float[Tensor, "K 6*J"]
    shape: Float[Tensor, "K S"]
    expression: Float[Tensor, "K E"]
    transl: Float[Tensor, "K 3"]
    body: BodyParams | None = None
    vertices: Float[Tensor, "K V 3"] | None = None

    def __len__(self) -> int:
        return int(self.track_ids.numel())

    def select(self, index: list[int] | Int[Tensor, " k"]) -> HumanPriors:
        """The humans at ``index`` (detection positions, in that order)."""
        idx = torch.as_tensor(index, dtype=torch.int64, device=self.track_ids.device)
        fields = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        out = {}
        for name, v in fields.items():
            if v is None:
                out[name] = None
            elif name == "body":
                out[name] = v.select(idx.to(v.shape.device))
            else:
                out[name] = v[idx.to(v.device)]
        return HumanPriors(**out)

    @classmethod
    def empty(cls, *, token_dim: int, dino_dim: int, num_joints: int, num_shape: int,
              num_expression: int, like: Shaped[Tensor, "..."],
              num_vertices: int | None = None
              ) -> HumanPriors:
        """No humans (K = 0): every field with its size 0 batch, on ``like``'s device and
        dtype (``vertices`` ``(0, V, 3)`` when ``num_vertices`` is given, else None)."""
        z = like.new_zeros
        return cls(
            track_ids=torch.zeros(0, dtype=torch.int64, device=like.device), scores=z(0),
            head_uv=z(0, 2), head_patch=torch.zeros(0, 2, dtype=torch.int64, device=like.device),
            tokens=z(0, token_dim), fused_tokens=z(0, token_dim), dino_tokens=z(0, dino_dim),
            rotations=z(0, num_joints, 3, 3), pose6d=z(0, 6 * num_joints),
            shape=z(0, num_shape), expression=z(0, num_expression), transl=z(0, 3),
            body=None, vertices=None if num_vertices is None else z(0, num_vertices, 3))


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
        crop: how the frame given to the prior became the network image (None: not known).
        camera_info: where the camera came from, set by the camera stage
            (:class:`~gush3r.stream.cameras.CameraStage`): ``{"source": "prior" | "track",
            "model": ..., ...}``; None: the prior's own, no stage.
    """

    index: int
    image: Float[Tensor, "1 3 H W"]
    image_tokens: Float[Tensor, "1 P C"]
    grid: tuple[int, int]
    hook_layers: list[Float[Tensor, "1 P _C"]]
    pose_token: Float[Tensor, "1 C"]
    human_tokens: Float[Tensor, "1 K C"]
    pts_world: Float[Tensor, "1 H W 3"]
    conf_world: Float[Tensor, "1 H W"]
    pts_self: Float[Tensor, "1 H W 3"]
    conf_self: Float[Tensor, "1 H W"]
    rgb: Float[Tensor, "1 H W 3"]
    c2w: Float[Tensor, "1 4 4"]
    K: Float[Tensor, "1 3 3"]
    humans: HumanPriors
    human_mask: Float[Tensor, "1 H W"]
    detection_scores: Float[Tensor, "1 n n"]
    reset_after: bool = False
    crop: NetworkCrop | None = None
    camera_info: dict | None = None

    @property
    def size(self) -> tuple[int, int]:
        """``(H, W)``."""
        return int(self.image.shape[-2]), int(self.image.shape[-1])

    def with_people(self, index: list[int] | Int[Tensor, " k"]) -> PriorFrame:
        """The frame with only the people at ``index`` (``humans`` and ``human_tokens``;
        the mask, the score map and everything else unchanged)."""
        idx = torch.as_tensor(index, dtype=torch.int64)
        return dataclasses.replace(self, humans=self.humans.select(idx),
                                   human_tokens=self.human_tokens[:, idx.to(
                                       self.human_tokens.device)])


@runtime_checkable
class Prior(Protocol):
    """What the streaming reconstructor needs of a prior: :class:`~gush3r.foundation.Human3R`
    and :class:`~gush3r.stream.OraclePrior` both are one.

    - ``init_state()``: the state of a new stream;
    - ``step(frame, state) -> (PriorFrame, state)``: one frame (whatever input the prior takes:
      an image, a :class:`~gush3r.foundation.preprocess.PreparedFrame`, a frame index);
    - ``body_model``: the body model of its people's parameters (None without one);
    - ``body_params(rotations, shape, expression, transl, body_model=None)``: body-head outputs
      of K people -> camera-frame :class:`~gush3r.body.BodyParams`.
    """

    body_model: BodyModel | None

    def init_state(self) -> Any: ...

    def step(self, frame: Any, state: Any) -> tuple[PriorFrame, Any]: ...

    def body_params(self, rotations: Float[Tensor, "K J 3 3"], shape: Float[Tensor, "K S"],
                    expression: Float[Tensor, "K E"], transl: Float[Tensor, "K 3"],
                    body_model: BodyModel | None = None) -> BodyParams: ...


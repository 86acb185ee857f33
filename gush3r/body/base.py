"""The body-model interface shared by Anny, SMPL and SMPL-X: parameters, outputs, protocol.

Frames and units: a body model works in its own canonical frame, Y-up, metres, the person
facing +Z (the SMPL-X convention); :class:`BodyParams.translation` moves it in that frame.
Per-joint rotations are local (relative to the parent joint), root first.

The canonical pose is the model's A-pose (arms about 45 degrees down, legs straight):
human Gaussians are predicted on canonical vertices, and :meth:`BodyModel.forward` returns
for every vertex the 4x4 transform that takes its canonical (A-pose) position to its posed
one, so Gaussians placed on canonical vertices can be skinned (:func:`skin_gaussians`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import torch
from torch import Tensor

from gush3r.typing import Float, Int


@dataclass
class BodyParams:
    """A batch of B bodies of one model.

    Attributes:
        rotations: ``(B, J, 3, 3)`` local joint rotations, root first (the model's joint
            order, :attr:`BodyModel.joint_names`).
        shape: ``(B, S)`` shape coefficients: SMPL / SMPL-X betas, or Anny's phenotype
            values in ``[0, 1]``.
        expression: ``(B, E)`` expression coefficients; ``E`` may be 0.
        translation: ``(B, 3)`` translation of the root in the model frame, metres.
        model: name of the body model the parameters belong to ("anny", "smpl", "smplx").
    """

    rotations: Float[Tensor, "B J 3 3"]
    shape: Float[Tensor, "B S"]
    expression: Float[Tensor, "B E"]
    translation: Float[Tensor, "B 3"]
    model: str

    def __post_init__(self) -> None:
        r = self.rotations
        if r.ndim != 4 or r.shape[-2:] != (3, 3):
            raise ValueError(f"BodyParams.rotations must be (B, J, 3, 3), got {tuple(r.shape)}")
        b = r.shape[0]
        for name, ndim in (("shape", 2), ("expression", 2), ("translation", 2)):
            value = getattr(self, name)
            if value.ndim != ndim or value.shape[0] != b:
                raise ValueError(
                    f"BodyParams.{name} must have shape (B={b}, ...) with {ndim} dimensions, "
                    f"got {tuple(value.shape)}"
                )
        if self.translation.shape[1] != 3:
            raise ValueError(
                f"BodyParams.translation must be (B, 3), got {tuple(self.translation.shape)}"
            )

    @property
    def batch_size(self) -> int:
        return self.rotations.shape[0]

    @property
    def num_joints(self) -> int:
        return self.rotations.shape[1]

    def select(self, index: int | slice) -> BodyParams:
        """The bodies at ``index`` of the batch (an int keeps a batch of 1)."""
        sl = slice(index, index + 1) if isinstance(index, int) else index
        return BodyParams(self.rotations[sl], self.shape[sl], self.expression[sl],
                          self.translation[sl], self.model)

    def detach(self) -> BodyParams:
        return BodyParams(self.rotations.detach(), self.shape.detach(),
                          self.expression.detach(), self.translation.detach(), self.model)

    def to(self, device=None, dtype=None) -> BodyParams:
        return BodyParams(*(getattr(self, f).to(device=device, dtype=dtype)
                            for f in ("rotations", "shape", "expression", "translation")),
                          model=self.model)


@dataclass
class BodyOutput:
    """What :meth:`BodyModel.forward` returns for B bodies.

    Attributes:
        vertices: ``(B, V, 3)`` posed vertices.
        joints: ``(B, J, 3)`` posed joint positions.
        vertex_transforms: ``(B, V, 4, 4)`` per-vertex affine transforms taking each canonical
            (A-pose, same shape and expression) vertex to its posed position:
            ``vertices = (T @ [canonical, 1])[..., :3]``.
        joint_transforms: ``(B, J, 4, 4)`` world transform of every joint's frame.
    """

    vertices: Float[Tensor, "B V 3"]
    joints: Float[Tensor, "B J 3"]
    vertex_transforms: Float[Tensor, "B V 4 4"]
    joint_transforms: Float[Tensor, "B J 4 4"]


@dataclass
class CanonicalBody:
    """The canonical (A-pose) body of B shapes.

    Attributes:
        vertices: ``(B, V, 3)`` A-pose vertices.
        joints: ``(B, J, 3)`` A-pose joint positions.
        joint_transforms: ``(B, J, 4, 4)`` world transforms of the joints' frames in the A-pose.
    """

    vertices: Float[Tensor, "B V 3"]
    joints: Float[Tensor, "B J 3"]
    joint_transforms: Float[Tensor, "B J 4 4"]


@runtime_checkable
class BodyModel(Protocol):
    """A parametric body model (Anny, SMPL, SMPL-X). All tensors batched, differentiable."""

    name: str

    @property
    def num_vertices(self) -> int: ...

    @property
    def num_joints(self) -> int: ...

    @property
    def faces(self) -> Int[Tensor, "F 3"]:
        """``(F, 3)`` long triangle indices."""
        ...

    @property
    def joint_names(self) -> list[str]: ...

    @property
    def parents(self) -> Int[Tensor, " J"]:
        """``(J,)`` long parent index of each joint, -1 for the root."""
        ...

    @property
    def skinning_weights(self) -> Float[Tensor, "V J"]:
        """``(V, J)`` linear-blend-skinning weights, rows summing to 1."""
        ...

    def canonical(self, shape: Float[Tensor, "B S"], expression: Float[Tensor, "B E"] | None = None
                  ) -> CanonicalBody:
        """A-pose body of ``shape (B, S)`` (and ``expression (B, E)``)."""
        ...

    def rest_params(self, batch_size: int = 1) -> BodyParams:
        """Parameters of the canonical A-pose with the mean shape, at the origin."""
        ...

    def forward(self, params: BodyParams) -> BodyOutput:
        """Posed vertices, joints and canonical-to-posed vertex transforms."""
        ...


def check_params(model: BodyModel, params: BodyParams) -> None:
    """Raise a ValueError naming the problem when params do not belong to model."""
    if params.model != model.name:
        raise ValueError(f"{model.name}: these BodyParams belong to the {params.model!r} model")
    if params.num_joints != model.num_joints:
        raise ValueError(
            f"{model.name}: BodyParams.rotations has {params.num_joints} joints, the model "
            f"has {model.num_joints}"
        )
    if not torch.isfinite(params.rotations).all():
        raise ValueError(f"{model.name}: BodyParams.rotations is not finite")

"""The SMPL family (SMPL, SMPL-X) from a user-supplied model file, with our own linear blend
skinning: one implementation, parametrised by a :class:`ModelKind`.

The model files are licensed (SMPL: https://smpl.is.tue.mpg.de, SMPL-X:
https://smpl-x.is.tue.mpg.de): gush3r never ships or downloads them. Their arrays are kept as
non-persistent buffers, so they never end up in a state dict or a checkpoint that might be
shared.

The model (Loper et al. 2015; Pavlakos et al. 2019), for B bodies with J joints, written from
its equations:

- ``v_shaped = v_template + sum_k betas_k S_k + sum_k expression_k E_k`` (SMPL has no
  expression directions);
- rest joints ``c = J_regressor @ v_shaped``;
- pose feature ``p = [(R_j - I).ravel() for j = 1..J-1]`` (``9 (J - 1)`` numbers; the root
  does not deform the surface), pose offsets ``b(theta) = P p``,
  ``v_posed = v_shaped + b(theta)``;
- forward kinematics :func:`~gush3r.body.skinning.forward_kinematics` (root about its own rest
  position, plus ``translation``), relative transforms ``A_j = G_j T(-c_j)``, per-vertex blend
  ``T_v = sum_j w_vj A_j``, and ``vertices = T_v [v_posed, 1]``.

The canonical pose is an A-pose (:attr:`ModelKind.a_pose_degrees`: both shoulders turned by 45
degrees about the body's forward axis +Z, lowering the arms from the template's T-pose). The
canonical vertices include the A-pose's own pose offsets ``b(A)``, and
:meth:`SMPLFamilyBody.forward` returns per-vertex transforms from those canonical vertices to
the posed ones that are exact: ``T_v = T_v(theta) @ T(b_v(theta) - b_v(A)) @ T_v(A)^-1``.

Finding and reading the model files (:class:`ModelKind`, :func:`find_model_file`, the
``.npz`` and ``.pkl`` layouts) is :mod:`gush3r.body.smpl_files`.
"""

from __future__ import annotations

import math
import os

import numpy as np
import torch
from torch import Tensor

from gush3r.body.base import BodyOutput, BodyParams, CanonicalBody, check_params
from gush3r.body.skinning import (
    blend_transforms,
    forward_kinematics,
    relative_transforms,
    rigid,
    topological_order,
)
from gush3r.body.smpl_files import ModelKind, find_model_file, load_model_arrays

__all__ = ["SMPLFamilyBody"]


def _rot_z(degrees: float) -> np.ndarray:
    a = math.radians(degrees)
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


# ---------------------------------------------------------------------- the model


class SMPLFamilyBody(torch.nn.Module):
    """A member of the SMPL family (:class:`~gush3r.body.base.BodyModel`) read from a model
    file; subclasses set :attr:`kind` (and so :attr:`name`).

    Args:
        path: the model file, or a folder holding the default one; ``None`` looks in
            :func:`~gush3r.body.smpl_files.default_model_paths`.
        num_betas: shape coefficients used (the first ``num_betas`` shape directions).
        num_expression: expression coefficients used (the first expression directions).
        dtype, device: of the model's buffers and outputs; inputs are cast to them.
        stem: the file name to look for (without extension) when ``path`` is a folder or
            ``None`` (default :attr:`ModelKind.stem`).

    Raises:
        FileNotFoundError: no file (the message says how to get the licensed model).
        ValueError: a key missing or of the wrong shape or type (names the file and key).
    """

    kind: ModelKind
    name: str

    def __init__(self, path: str | os.PathLike | None = None, *, num_betas: int = 10,
                 num_expression: int = 0, dtype: torch.dtype = torch.float32,
                 device: torch.device | str | None = None, stem: str | None = None) -> None:
        super().__init__()
        kind = self.kind
        J = kind.num_joints
        self.path = find_model_file(kind, path, stem)
        arrays = load_model_arrays(kind, self.path, num_betas, num_expression)
        self.num_betas = num_betas
        self.num_expression = num_expression

        v_template = arrays["v_template"]
        J_reg = arrays["J_regressor"]
        V = v_template.shape[0]
        S = num_betas + num_expression
        parents = arrays["parents"]
        # Joints are linear in the coefficients: regress the template and the directions once.
        joint_template = J_reg @ v_template  # (J, 3)
        joint_basis = (arrays["shape_basis"].reshape(S, V, 3).transpose(1, 0, 2)
                       .reshape(V, S * 3))
        joint_basis = (J_reg @ joint_basis).reshape(J, S, 3).transpose(1, 0, 2)

        # The A-pose: its rotations, its pose offsets and the inverse of its blended 3x3
        # parts (both independent of the shape: the A-pose rotations are fixed).
        a_rot = np.tile(np.eye(3), (J, 1, 1))
        for joint, deg in kind.a_pose_degrees.items():
            a_rot[kind.joint_names.index(joint)] = _rot_z(deg)
        a_feat = (a_rot[1:] - np.eye(3)).reshape(-1)
        a_offsets = (a_feat @ arrays["pose_basis"]).reshape(V, 3)
        world = [None] * J
        for j in topological_order(torch.from_numpy(parents)):
            p = parents[j]
            world[j] = a_rot[j] if p < 0 else world[p] @ a_rot[j]
        a_blend = np.einsum("vj,jab->vab", arrays["weights"], np.stack(world))
        if np.abs(np.linalg.det(a_blend)).min() < 1e-6:
            raise ValueError(f"{self.path}: the skinning weights make the A-pose degenerate")
        a_blend_inv = np.linalg.inv(a_blend)

        def buf(name: str, value: np.ndarray, floating: bool = True) -> None:
            t = torch.from_numpy(np.ascontiguousarray(value))
            t = t.to(dtype=dtype if floating else torch.long, device=device)
            self.register_buffer(name, t, persistent=False)

        buf("v_template", v_template)
        buf("shape_basis", arrays["shape_basis"])  # (S+E, 3V)
        buf("pose_basis", arrays["pose_basis"])  # (9 (J-1), 3V)
        buf("joint_template", joint_template)  # (J, 3)
        buf("joint_basis", joint_basis.reshape(S, J * 3))  # (S+E, 3J)
        buf("J_regressor", J_reg)  # (J, V)
        buf("_weights", arrays["weights"])  # (V, J)
        buf("_faces", arrays["faces"], floating=False)
        buf("_parents", parents, floating=False)
        buf("a_pose_rotations", a_rot)  # (J, 3, 3)
        buf("a_pose_offsets", a_offsets)  # (V, 3)
        buf("a_pose_blend_inv", a_blend_inv)  # (V, 3, 3)

    # ------------------------------------------------------------------ protocol properties

    @property
    def num_vertices(self) -> int:
        return self.v_template.shape[0]

    @property
    def num_joints(self) -> int:
        return self.kind.num_joints

    @property
    def faces(self) -> Tensor:
        """``(F, 3)`` long triangle indices."""
        return self._faces

    @property
    def joint_names(self) -> list[str]:
        return list(self.kind.joint_names)

    @property
    def parents(self) -> Tensor:
        """``(J,)`` long parent of each joint (from the file's ``kintree_table``), -1 root."""
        return self._parents

    @property
    def skinning_weights(self) -> Tensor:
        """``(V, J)`` linear-blend-skinning weights, rows summing to 1."""
        return self._weights

    @property
    def dtype(self) -> torch.dtype:
        return self.v_template.dtype

    @property
    def device(self) -> torch.device:
        return self.v_template.device

    def extra_repr(self) -> str:
        return (f"path={str(self.path)!r}, num_vertices={self.num_vertices}, "
                f"num_betas={self.num_betas}, num_expression={self.num_expression}")

    # ------------------------------------------------------------------ pieces

    def _cast(self, x: Tensor) -> Tensor:
        return x.to(device=self.device, dtype=self.dtype)

    def _coefficients(self, shape: Tensor, expression: Tensor | None) -> Tensor:
        """``(B, S + E)`` betas then expression (``None`` or ``(B, 0)`` expression = zeros)."""
        if shape.ndim != 2 or shape.shape[1] != self.num_betas:
            raise ValueError(f"{self.name}: shape must be (B, {self.num_betas}), got "
                             f"{tuple(shape.shape)}")
        B = shape.shape[0]
        shape = self._cast(shape)
        if expression is None or (expression.ndim == 2 and expression.shape == (B, 0)):
            expression = shape.new_zeros(B, self.num_expression)
        elif expression.shape != (B, self.num_expression):
            raise ValueError(f"{self.name}: expression must be (B={B}, {self.num_expression}) "
                             f"or (B, 0), got {tuple(expression.shape)}")
        return torch.cat([shape, self._cast(expression)], dim=1)

    def shaped(self, shape: Tensor, expression: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """Unposed (identity rotations) vertices ``(B, V, 3)`` and rest joints ``(B, J, 3)``
        of ``shape (B, num_betas)`` and ``expression (B, num_expression)``, before any pose
        offsets."""
        coeffs = self._coefficients(shape, expression)
        B = coeffs.shape[0]
        v_shaped = self.v_template + (coeffs @ self.shape_basis).view(B, -1, 3)
        joints = self.joint_template + (coeffs @ self.joint_basis).view(B, self.num_joints, 3)
        return v_shaped, joints

    def pose_offsets(self, rotations: Tensor) -> Tensor:
        """Pose blend shapes ``(B, V, 3)`` of ``rotations (B, J, 3, 3)``: zero when every
        joint but the root is the identity."""
        B = rotations.shape[0]
        eye = torch.eye(3, dtype=rotations.dtype, device=rotations.device)
        feat = (rotations[:, 1:] - eye).reshape(B, self.kind.num_pose_features)
        return (feat @ self.pose_basis).view(B, -1, 3)

    def _check_rotations(self, rotations: Tensor) -> Tensor:
        J = self.num_joints
        if rotations.ndim != 4 or rotations.shape[1:] != (J, 3, 3):
            raise ValueError(f"{self.name}: rotations must be (B, {J}, 3, 3), got "
                             f"{tuple(rotations.shape)}")
        return self._cast(rotations)

    def _a_pose(self, B: int) -> Tensor:
        return self.a_pose_rotations.expand(B, self.num_joints, 3, 3)

    # ------------------------------------------------------------------ protocol methods

    def canonical(self, shape: Tensor, expression: Tensor | None = None) -> CanonicalBody:
        """The A-pose body (pose offsets included) of ``shape (B, num_betas)`` and
        ``expression (B, num_expression)`` (default zeros), at the origin: vertices
        ``(B, V, 3)``, joints ``(B, J, 3)``, joint transforms ``(B, J, 4, 4)``."""
        v_shaped, joints = self.shaped(shape, expression)
        B = v_shaped.shape[0]
        G = forward_kinematics(self._a_pose(B), joints, self._parents)
        T = blend_transforms(self._weights, relative_transforms(G, joints))
        v = v_shaped + self.a_pose_offsets
        vertices = (T[..., :3, :3] @ v[..., None])[..., 0] + T[..., :3, 3]
        return CanonicalBody(vertices=vertices, joints=G[..., :3, 3], joint_transforms=G)

    def rest_params(self, batch_size: int = 1) -> BodyParams:
        """The A-pose with zero betas, zero expression, zero translation."""
        z = torch.zeros(batch_size, 0, dtype=self.dtype, device=self.device)
        return BodyParams(
            rotations=self._a_pose(batch_size).clone(),
            shape=z.new_zeros(batch_size, self.num_betas),
            expression=z.new_zeros(batch_size, self.num_expression),
            translation=z.new_zeros(batch_size, 3),
            model=self.name,
        )

    def forward(self, params: BodyParams) -> BodyOutput:
        """Posed vertices ``(B, V, 3)``, joints ``(B, J, 3)``, canonical-to-posed vertex
        transforms ``(B, V, 4, 4)`` and joint transforms ``(B, J, 4, 4)``.

        ``vertex_transforms`` maps :meth:`canonical` vertices (same shape and expression)
        exactly onto ``vertices``:
        ``T_v = T_v(theta) @ T(b_v(theta) - b_v(A)) @ T_v(A)^-1``, with ``T_v(.)`` the blended
        LBS transforms and ``b_v(.)`` the pose offsets of the pose and of the A-pose.
        """
        check_params(self, params)
        rot = self._check_rotations(params.rotations)
        B = rot.shape[0]
        v_shaped, joints = self.shaped(params.shape, params.expression)
        offsets = self.pose_offsets(rot)
        G = forward_kinematics(rot, joints, self._parents, self._cast(params.translation))
        T = blend_transforms(self._weights, relative_transforms(G, joints))
        M, t = T[..., :3, :3], T[..., :3, 3]
        v_posed = v_shaped + offsets
        vertices = (M @ v_posed[..., None])[..., 0] + t

        # Canonical -> posed. The A-pose blend has 3x3 part a_pose_blend_inv^-1 (fixed) and a
        # shape-dependent translation tA; its inverse is [Minv, -Minv tA].
        GA = forward_kinematics(self._a_pose(B), joints, self._parents)
        tA = self._weights @ relative_transforms(GA, joints)[..., :3, 3]  # (B, V, 3)
        Minv = self.a_pose_blend_inv
        u = (offsets - self.a_pose_offsets) - torch.einsum("vij,bvj->bvi", Minv, tA)
        vertex_transforms = rigid(torch.einsum("bvij,vjk->bvik", M, Minv),
                                  (M @ u[..., None])[..., 0] + t)
        return BodyOutput(vertices=vertices, joints=G[..., :3, 3],
                          vertex_transforms=vertex_transforms, joint_transforms=G)

    def posed_joints(self, params: BodyParams) -> Tensor:
        """``(B, J, 3)`` posed joint positions only (forward kinematics, no vertices)."""
        check_params(self, params)
        rot = self._check_rotations(params.rotations)
        _, joints = self.shaped(params.shape, params.expression)
        G = forward_kinematics(rot, joints, self._parents, self._cast(params.translation))
        return G[..., :3, 3]

    def template_params(self, batch_size: int = 1) -> BodyParams:
        """Identity rotations (the template's T-pose), zero coefficients, at the origin."""
        p = self.rest_params(batch_size)
        p.rotations = torch.eye(3, dtype=self.dtype, device=self.device).expand_as(
            p.rotations).clone()
        return p

"""Linear blend skinning in pure torch: forward kinematics, blended vertex transforms, and
skinning of Gaussians placed on a body's canonical vertices."""

from __future__ import annotations

import functools
from typing import TYPE_CHECKING

import torch
from torch import Tensor
from torch.autograd.function import once_differentiable

from gush3r.gaussians import Gaussians
from gush3r.rotation import normalize_quat, quat_multiply, rotmat_to_quat
from gush3r.typing import Float, Int

if TYPE_CHECKING:
    from gush3r.body.base import BodyModel, BodyParams


def rigid(R: Float[Tensor, "*B 3 3"], t: Float[Tensor, "*B 3"]) -> Float[Tensor, "*B 4 4"]:
    """``R (..., 3, 3)``, ``t (..., 3)`` -> ``(..., 4, 4)`` ``[[R, t], [0, 1]]``."""
    top = torch.cat([R, t[..., :, None]], dim=-1)
    bottom = torch.zeros_like(top[..., :1, :])
    bottom[..., 0, 3] = 1.0
    return torch.cat([top, bottom], dim=-2)


def topological_order(parents: Int[Tensor, " J"]) -> list[int]:
    """Joint indices ordered so that every parent comes before its children."""
    return list(_topological_order(tuple(int(p) for p in parents.tolist())))


@functools.lru_cache(maxsize=64)
def _topological_order(par: tuple[int, ...]) -> tuple[int, ...]:
    order, placed = [], set()
    while len(order) < len(par):
        progressed = False
        for j, p in enumerate(par):
            if j not in placed and (p < 0 or p in placed):
                order.append(j)
                placed.add(j)
                progressed = True
        if not progressed:
            raise ValueError("topological_order: the parents form a cycle")
    return tuple(order)


def forward_kinematics(rotations: Float[Tensor, "B J 3 3"], rest_joints: Float[Tensor, "*B J 3"],
                       parents: Int[Tensor, " J"],
                       root_translation: Float[Tensor, "B 3"] | None = None
                       ) -> Float[Tensor, "B J 4 4"]:
    """World transforms of the joint frames.

    Joint ``j`` sits at ``rest_joints[j]`` in the rest pose and rotates its subtree by the
    local rotation ``rotations[j]`` about itself: ``G_j = G_parent @ [[R_j, c_j - c_parent],
    [0, 1]]`` (``c`` = rest joint positions), ``G_root = [[R_root, c_root + translation]]``.

    Args:
        rotations: ``(B, J, 3, 3)`` local rotations.
        rest_joints: ``(B, J, 3)`` or ``(J, 3)`` rest-pose joint positions.
        parents: ``(J,)`` parent indices, -1 for roots.
        root_translation: ``(B, 3)`` added to every root joint's position.

    Returns:
        ``(B, J, 4, 4)`` transforms ``G``; a rest-pose point ``x`` attached rigidly to joint
        ``j`` moves to ``G_j @ [x - c_j, 1]``.
    """
    B, J = rotations.shape[:2]
    if rest_joints.ndim == 2:
        rest_joints = rest_joints.expand(B, J, 3)
    par = [int(p) for p in parents.tolist()]
    offsets = rest_joints.clone()
    for j, p in enumerate(par):
        if p >= 0:
            offsets[:, j] = rest_joints[:, j] - rest_joints[:, p]
    if root_translation is not None:
        for j, p in enumerate(par):
            if p < 0:
                offsets[:, j] = offsets[:, j] + root_translation
    local = rigid(rotations, offsets)
    G: list[Tensor | None] = [None] * J
    for j in topological_order(parents):
        p = par[j]
        G[j] = local[:, j] if p < 0 else G[p] @ local[:, j]
    return torch.stack(G, dim=1)


def relative_transforms(G: Float[Tensor, "B J 4 4"], rest_joints: Float[Tensor, "*B J 3"]
                        ) -> Float[Tensor, "B J 4 4"]:
    """``A_j = G_j @ T(-c_j)``: the transform that takes a rest-pose point rigidly attached to
    joint ``j`` to its posed position. G ``(B, J, 4, 4)``, rest_joints ``(B|1, J, 3)``."""
    R, t = G[..., :3, :3], G[..., :3, 3]
    if rest_joints.ndim == 2:
        rest_joints = rest_joints[None]
    t_rel = t - (R @ rest_joints[..., None])[..., 0]
    return rigid(R, t_rel)


def blend_transforms(weights: Float[Tensor, "V J"], A: Float[Tensor, "B J 4 4"]
                     ) -> Float[Tensor, "B V 4 4"]:
    """Per-vertex LBS transforms ``sum_j w_vj A_j``. weights ``(V, J)``, A ``(B, J, 4, 4)``
    -> ``(B, V, 4, 4)``."""
    B, J = A.shape[:2]
    return (weights @ A.reshape(B, J, 16)).reshape(B, -1, 4, 4)


def apply_transforms(T: Float[Tensor, "*B 4 4"], points: Float[Tensor, "*B 3"]
                     ) -> Float[Tensor, "*B 3"]:
    """``T (..., 4, 4)`` applied to ``points (..., 3)``."""
    return (T[..., :3, :3] @ points[..., None])[..., 0] + T[..., :3, 3]


class _ClosestRotation(torch.autograd.Function):
    """SVD polar factor with a closed-form backward.

    Autograd through ``torch.linalg.svd`` gives NaN when singular values repeat, which they do
    for every exact rotation (all three are 1), i.e. for every vertex skinned by one joint. The
    polar factor itself is smooth there: with ``M = U' S' V^T`` (``U' = U D``, ``S' = D S``,
    ``D = diag(1, 1, det(U V^T))``) and ``R = U' V^T``, differentiating ``M = R P`` gives
    ``dR = U' (F o (A - A^T)) V^T`` with ``A = U'^T dM V`` and ``F_ij = 1 / (s'_i + s'_j)``,
    whose denominators vanish only where the nearest rotation is not unique. The adjoint is
    ``dL/dM = U' (F o (H - H^T)) V^T`` with ``H = U'^T (dL/dR) V``.
    """

    @staticmethod
    def forward(ctx, M: Tensor) -> Tensor:
        U, S, Vh = torch.linalg.svd(M)
        flip = torch.det(U @ Vh) < 0
        d = torch.ones_like(S)
        d[..., 2] = torch.where(flip, -1.0, 1.0).to(S.dtype)
        U = U * d[..., None, :]
        ctx.save_for_backward(U, S * d, Vh)
        return U @ Vh

    @staticmethod
    @once_differentiable
    def backward(ctx, grad: Tensor) -> Tensor:
        U, S, Vh = ctx.saved_tensors
        H = U.transpose(-1, -2) @ grad @ Vh.transpose(-1, -2)
        denom = S[..., :, None] + S[..., None, :]
        tiny = torch.finfo(S.dtype).eps
        denom = torch.where(denom.abs() < tiny, torch.full_like(denom, tiny), denom)
        K = (H - H.transpose(-1, -2)) / denom
        return U @ K @ Vh


def closest_rotation(M: Float[Tensor, "*B 3 3"]) -> Float[Tensor, "*B 3 3"]:
    """The rotation nearest to each ``M (..., 3, 3)`` in Frobenius norm (det +1), by SVD:
    ``U diag(1, 1, det(U V^T)) V^T``; for ``det M > 0`` the orthonormal factor of its polar
    decomposition. Differentiable, with finite gradients also at exact rotations (repeated
    singular values), see :class:`_ClosestRotation`."""
    if M.ndim < 2 or M.shape[-2:] != (3, 3):
        raise ValueError(f"closest_rotation: M must be (..., 3, 3), got {tuple(M.shape)}")
    if M.numel() == 0:
        return M.clone()
    return _ClosestRotation.apply(M)


def skin_gaussians(gaussians: Gaussians, transforms: Float[Tensor, "V 4 4"],
                   vertex_index: Int[Tensor, " N"] | None = None) -> Gaussians:
    """Moves canonical Gaussians with per-vertex LBS transforms.

    - means: by the blended transform of their vertex;
    - rotations: the closest rotation to the transform's 3x3 part (LBS blends are not exact
      rotations) composed with each Gaussian's own rotation;
    - scales: unchanged. The blended 3x3 part is a rotation times a near-identity stretch
      (weights of nearby joints blend nearly equal rotations); folding that stretch into the
      scales would need its eigen-axes to match the Gaussian's, which they do not in general,
      so it is dropped, as in the human-Gaussian methods GUSH3R builds on;
    - opacities and SH: unchanged (SH bands are not rotated: view dependence stays in the
      canonical frame).

    Args:
        gaussians: N canonical Gaussians.
        transforms: ``(V, 4, 4)`` per-vertex transforms (e.g. ``BodyOutput.vertex_transforms[b]``).
        vertex_index: ``(N,)`` long, the vertex each Gaussian is bound to; ``None`` means one
            Gaussian per vertex (N == V).

    Returns:
        posed :class:`Gaussians`; differentiable w.r.t. the Gaussians and the transforms.
    """
    if transforms.ndim != 3 or transforms.shape[-2:] != (4, 4):
        raise ValueError(
            f"skin_gaussians: transforms must be (V, 4, 4), got {tuple(transforms.shape)}"
        )
    if vertex_index is None:
        if transforms.shape[0] != gaussians.num:
            raise ValueError(
                f"skin_gaussians: {gaussians.num} Gaussians but {transforms.shape[0]} transforms; "
                "pass vertex_index to bind Gaussians to vertices"
            )
        T = transforms
    else:
        if vertex_index.dtype not in (torch.int64, torch.int32, torch.int16, torch.int8):
            raise ValueError(
                f"skin_gaussians: vertex_index must be an integer tensor, got {vertex_index.dtype}"
            )
        if vertex_index.shape != (gaussians.num,):
            raise ValueError(
                f"skin_gaussians: vertex_index must be ({gaussians.num},), got "
                f"{tuple(vertex_index.shape)}"
            )
        if gaussians.num and (vertex_index.min() < 0 or vertex_index.max() >= transforms.shape[0]):
            raise ValueError(
                f"skin_gaussians: vertex_index must be in [0, {transforms.shape[0]})"
            )
        T = transforms[vertex_index.long()]
    T = T.to(gaussians.dtype)
    means = apply_transforms(T, gaussians.means)
    R = closest_rotation(T[:, :3, :3])
    quats = normalize_quat(quat_multiply(rotmat_to_quat(R), gaussians.quats))
    return gaussians.replace(means=means, quats=quats)


def pose_gaussians(body_model: BodyModel, canonical: Gaussians, body: BodyParams,
                   c2w: Float[Tensor, "4 4"],
                   offsets: Float[Tensor, "V 3"] | None = None) -> Gaussians:
    """A person's canonical Gaussians (one per body-model vertex) posed in the world with
    camera-frame ``body`` (batch 1) and the camera's ``c2w``: the Gaussians are first moved
    onto the canonical vertices of ``body``'s own shape (a body model's transforms depend on
    its shape) plus ``offsets`` (canonical frame, metres: a refined track's, None: on the
    vertices), then skinned (:func:`skin_gaussians`). Differentiable."""
    canon = body_model.canonical(body.shape, body.expression).vertices[0].to(canonical.means)
    if offsets is not None:
        canon = canon + offsets.to(canon)
    g = Gaussians(means=canon, quats=canonical.quats, scales=canonical.scales,
                  opacities=canonical.opacities, sh=canonical.sh)
    T = body_model(body).vertex_transforms[0]
    world = c2w.to(T) @ T
    return skin_gaussians(g, world.to(g.means))

"""gush3r.body.skinning: forward kinematics, blended transforms, closest rotation and the
skinning of Gaussians, against hand-computed values and float64 references."""

from __future__ import annotations

import math

import pytest
import torch

from gush3r.body.skinning import (
    apply_transforms,
    blend_transforms,
    closest_rotation,
    forward_kinematics,
    relative_transforms,
    rigid,
    skin_gaussians,
    topological_order,
)
from gush3r.gaussians import Gaussians
from gush3r.rotation import normalize_quat, quat_to_rotmat

f64 = torch.float64


def rot_z(deg: float) -> torch.Tensor:
    a = math.radians(deg)
    return torch.tensor([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0],
                         [0, 0, 1]], dtype=f64)


def random_rotations(n: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return quat_to_rotmat(normalize_quat(torch.randn(n, 4, generator=g, dtype=f64)))


def random_gaussians(n: int, seed: int) -> Gaussians:
    g = torch.Generator().manual_seed(seed)
    return Gaussians(
        means=torch.randn(n, 3, generator=g, dtype=f64),
        quats=normalize_quat(torch.randn(n, 4, generator=g, dtype=f64)),
        scales=torch.rand(n, 3, generator=g, dtype=f64) * 0.1 + 0.01,
        opacities=torch.rand(n, generator=g, dtype=f64),
        sh=torch.randn(n, 4, 3, generator=g, dtype=f64),
    )


# ---------------------------------------------------------------------- kinematics


def test_forward_kinematics_three_joint_chain():
    """Chain 0 -> 1 -> 2 along +X, 1 m apart; root and joint 1 rotated 90 degrees about Z."""
    c = torch.tensor([[0.0, 0, 0], [1, 0, 0], [2, 0, 0]], dtype=f64)
    R = torch.stack([rot_z(90), rot_z(90), torch.eye(3, dtype=f64)])[None]
    t = torch.tensor([[0.5, -1.0, 2.0]], dtype=f64)
    G = forward_kinematics(R, c, torch.tensor([-1, 0, 1]), t)
    # by hand: joint 1 at Rz90 (1,0,0) = (0,1,0); joint 2 at (0,1,0) + Rz180 (1,0,0) = (-1,1,0)
    pos = torch.tensor([[0.0, 0, 0], [0, 1, 0], [-1, 1, 0]], dtype=f64) + t
    torch.testing.assert_close(G[0, :, :3, 3], pos)
    torch.testing.assert_close(G[0, 0, :3, :3], rot_z(90))
    torch.testing.assert_close(G[0, 1, :3, :3], rot_z(180))
    torch.testing.assert_close(G[0, 2, :3, :3], rot_z(180))
    # a rest point rigidly attached to joint 2, 0.5 m beyond it, ends at (-1.5, 1, 0) + t
    A = relative_transforms(G, c)
    p = apply_transforms(A[0, 2], torch.tensor([2.5, 0, 0], dtype=f64))
    torch.testing.assert_close(p, torch.tensor([-1.5, 1, 0], dtype=f64) + t[0])


def test_forward_kinematics_any_parent_order_and_batched_joints():
    # joint 0's parent is 2, the root; batch of 2 with per-sample rest joints.
    parents = torch.tensor([2, 2, -1])
    assert topological_order(parents) == [2, 0, 1]
    c = torch.randn(2, 3, 3, dtype=f64)
    R = random_rotations(6, 0).reshape(2, 3, 3, 3)
    G = forward_kinematics(R, c, parents)
    for b in range(2):
        root = rigid(R[b, 2], c[b, 2])
        torch.testing.assert_close(G[b, 2], root)
        torch.testing.assert_close(G[b, 0], root @ rigid(R[b, 0], c[b, 0] - c[b, 2]))
    with pytest.raises(ValueError, match="cycle"):
        topological_order(torch.tensor([-1, 2, 1]))


def test_rest_pose_gives_identity_relative_transforms():
    c = torch.randn(4, 3, dtype=f64)
    R = torch.eye(3, dtype=f64).expand(2, 4, 3, 3)
    A = relative_transforms(forward_kinematics(R, c, torch.tensor([-1, 0, 1, 1])), c)
    torch.testing.assert_close(A, torch.eye(4, dtype=f64).expand(2, 4, 4, 4))


def test_blend_one_hot_weights_give_the_joint_transform():
    A = rigid(random_rotations(10, 1).reshape(2, 5, 3, 3), torch.randn(2, 5, 3, dtype=f64))
    joint = torch.tensor([3, 0, 4, 4, 1, 2])
    w = torch.nn.functional.one_hot(joint, 5).to(f64)
    T = blend_transforms(w, A)
    assert T.shape == (2, 6, 4, 4)
    torch.testing.assert_close(T, A[:, joint])
    # and a 50/50 blend is the average
    w2 = torch.zeros(1, 5, dtype=f64)
    w2[0, 1] = w2[0, 2] = 0.5
    torch.testing.assert_close(blend_transforms(w2, A)[:, 0], 0.5 * (A[:, 1] + A[:, 2]))


# ---------------------------------------------------------------------- closest rotation


def polar_reference(M: torch.Tensor) -> torch.Tensor:
    """M (M^T M)^(-1/2) by eigendecomposition (for det M > 0)."""
    evals, evecs = torch.linalg.eigh(M.mT @ M)
    inv_sqrt = evecs @ torch.diag_embed(evals.rsqrt()) @ evecs.mT
    return M @ inv_sqrt


def test_closest_rotation_of_near_rotations():
    R = random_rotations(50, 2)
    g = torch.Generator().manual_seed(3)
    M = R + 0.05 * torch.randn(50, 3, 3, generator=g, dtype=f64)
    Q = closest_rotation(M)
    torch.testing.assert_close(Q.mT @ Q, torch.eye(3, dtype=f64).expand(50, 3, 3))
    torch.testing.assert_close(torch.det(Q), torch.ones(50, dtype=f64))
    torch.testing.assert_close(Q, polar_reference(M))
    torch.testing.assert_close(closest_rotation(R), R)


def test_closest_rotation_reflection_case():
    R = random_rotations(4, 4)
    M = R @ torch.diag(torch.tensor([3.0, 2.0, -1.0], dtype=f64))  # det < 0
    assert (torch.det(M) < 0).all()
    Q = closest_rotation(M)
    torch.testing.assert_close(torch.det(Q), torch.ones(4, dtype=f64))
    torch.testing.assert_close(Q, R)  # flip the weakest axis
    assert closest_rotation(torch.zeros(0, 3, 3)).shape == (0, 3, 3)
    with pytest.raises(ValueError, match="3, 3"):
        closest_rotation(torch.zeros(2, 3))


def test_closest_rotation_gradients_are_finite_at_exact_rotations():
    """Autograd through an SVD is NaN for repeated singular values (every exact rotation);
    the polar factor is smooth there and its gradient must be finite and correct."""
    R = torch.cat([torch.eye(3, dtype=f64)[None], random_rotations(3, 5)]).requires_grad_(True)
    (closest_rotation(R) * torch.randn(4, 3, 3, dtype=f64)).sum().backward()
    assert torch.isfinite(R.grad).all()
    assert torch.autograd.gradcheck(closest_rotation, (R.detach().clone().requires_grad_(),))
    g = torch.Generator().manual_seed(6)
    M = torch.randn(6, 3, 3, generator=g, dtype=f64)  # both signs of det
    assert (torch.det(M) < 0).any() and (torch.det(M) > 0).any()
    assert torch.autograd.gradcheck(closest_rotation, (M.requires_grad_(),))


# ---------------------------------------------------------------------- skin_gaussians


def test_rigid_transform_moves_gaussians_exactly():
    g = random_gaussians(20, 7)
    R = random_rotations(1, 8)[0]
    t = torch.tensor([0.3, -1.2, 2.0], dtype=f64)
    T = rigid(R, t).expand(20, 4, 4)
    out = skin_gaussians(g, T)
    torch.testing.assert_close(out.means, g.means @ R.T + t)
    torch.testing.assert_close(out.covariances(), R @ g.covariances() @ R.T)
    torch.testing.assert_close(out.scales, g.scales)
    torch.testing.assert_close(out.opacities, g.opacities)
    torch.testing.assert_close(out.sh, g.sh)
    # bound by index: 20 Gaussians on 5 vertices with different transforms
    Ts = rigid(random_rotations(5, 9), torch.randn(5, 3, dtype=f64))
    idx = torch.arange(20) % 5
    out = skin_gaussians(g, Ts, idx)
    Rv = Ts[idx, :3, :3]
    torch.testing.assert_close(out.means, apply_transforms(Ts[idx], g.means))
    torch.testing.assert_close(out.covariances(), Rv @ g.covariances() @ Rv.mT)
    same = skin_gaussians(g, Ts[idx])  # one Gaussian per vertex gives the same
    torch.testing.assert_close(same.means, out.means)
    torch.testing.assert_close(same.quats, out.quats)


def test_skin_gaussians_gradients_with_exact_rotations():
    g = random_gaussians(6, 10).requires_grad_(True)
    T = rigid(random_rotations(6, 11), torch.randn(6, 3, dtype=f64)).requires_grad_(True)
    out = skin_gaussians(g, T)
    (out.means.sum() + (out.quats * torch.arange(4, dtype=f64)).sum()).backward()
    assert torch.isfinite(T.grad).all() and torch.isfinite(g.quats.grad).all()


def test_skin_gaussians_errors():
    g = random_gaussians(4, 12)
    T = torch.eye(4, dtype=f64).expand(4, 4, 4)
    with pytest.raises(ValueError, match=r"\(V, 4, 4\)"):
        skin_gaussians(g, T[None])
    with pytest.raises(ValueError, match="vertex_index"):
        skin_gaussians(g, T[:3])
    with pytest.raises(ValueError, match=r"must be \(4,\)"):
        skin_gaussians(g, T, torch.zeros(3, dtype=torch.long))
    with pytest.raises(ValueError, match=r"in \[0, 4\)"):
        skin_gaussians(g, T, torch.tensor([0, 1, 2, 4]))
    with pytest.raises(ValueError, match=r"in \[0, 4\)"):
        skin_gaussians(g, T, torch.tensor([0, -1, 2, 3]))
    with pytest.raises(ValueError, match="integer"):
        skin_gaussians(g, T, torch.zeros(4))
    out = skin_gaussians(g, T, torch.tensor([0, 0, 1, 3], dtype=torch.int32))
    torch.testing.assert_close(out.means, g.means)


def test_pose_gaussians_puts_canonical_gaussians_on_the_posed_body_in_the_world(body):
    """Each Gaussian of a person's canonical set lands on its vertex of the body posed with
    the frame's parameters, moved by the camera's c2w; opacities and colours stay."""
    from gush3r.body import BodyParams
    from gush3r.body.skinning import pose_gaussians

    g = torch.Generator().manual_seed(21)
    J = len(body.joint_names)
    rot = quat_to_rotmat(normalize_quat(torch.cat([torch.ones(1, J, 1),
                                                   0.2 * torch.randn(1, J, 3, generator=g)],
                                                  -1)))
    params = BodyParams(rotations=rot, shape=torch.rand(1, 6, generator=g),
                        expression=torch.zeros(1, 0), translation=torch.randn(1, 3, generator=g),
                        model="anny")
    V = body.num_vertices
    canonical = Gaussians(means=torch.zeros(V, 3), quats=normalize_quat(torch.randn(V, 4,
                                                                                    generator=g)),
                          scales=torch.rand(V, 3, generator=g) * 0.01 + 0.001,
                          opacities=torch.rand(V, generator=g),
                          sh=torch.randn(V, 1, 3, generator=g))
    c2w = rigid(random_rotations(1, 22)[0], torch.randn(3, dtype=f64)).float()
    posed = pose_gaussians(body, canonical, params, c2w)
    verts = body(params).vertices[0]
    world = verts @ c2w[:3, :3].T + c2w[:3, 3]
    torch.testing.assert_close(posed.means, world, rtol=0, atol=1e-4)
    torch.testing.assert_close(posed.opacities, canonical.opacities)
    torch.testing.assert_close(posed.sh, canonical.sh)

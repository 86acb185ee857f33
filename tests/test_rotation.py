import math

import pytest
import torch

from gush3r.rotation import (
    normalize_quat,
    quat_conjugate,
    quat_multiply,
    quat_to_rotmat,
    rotmat_to_quat,
)


def random_quats(n: int, seed: int, dtype=torch.float64) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return normalize_quat(torch.randn(n, 4, generator=g, dtype=dtype))


def rodrigues(axis: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
    """Independent float64 reference: R = I + sin(a) [k]x + (1 - cos(a)) [k]x^2."""
    k = axis / axis.norm(dim=-1, keepdim=True)
    kx = torch.zeros(k.shape[:-1] + (3, 3), dtype=k.dtype)
    kx[..., 0, 1], kx[..., 0, 2] = -k[..., 2], k[..., 1]
    kx[..., 1, 0], kx[..., 1, 2] = k[..., 2], -k[..., 0]
    kx[..., 2, 0], kx[..., 2, 1] = -k[..., 1], k[..., 0]
    eye = torch.eye(3, dtype=k.dtype)
    a = angle[..., None, None]
    return eye + torch.sin(a) * kx + (1 - torch.cos(a)) * (kx @ kx)


def axis_angle_quat(axis: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
    k = axis / axis.norm(dim=-1, keepdim=True)
    return torch.cat([torch.cos(angle / 2)[..., None], torch.sin(angle / 2)[..., None] * k], -1)


def test_quat_to_rotmat_matches_rodrigues():
    g = torch.Generator().manual_seed(1)
    axis = torch.randn(200, 3, generator=g, dtype=torch.float64)
    angle = torch.rand(200, generator=g, dtype=torch.float64) * 2 * math.pi - math.pi
    R = quat_to_rotmat(axis_angle_quat(axis, angle))
    torch.testing.assert_close(R, rodrigues(axis, angle), rtol=0, atol=1e-13)


def test_quat_to_rotmat_is_rotation_and_normalises():
    q = random_quats(100, 2)
    R = quat_to_rotmat(q)
    eye = torch.eye(3, dtype=torch.float64).expand(100, 3, 3)
    torch.testing.assert_close(R.transpose(-1, -2) @ R, eye, rtol=0, atol=1e-13)
    torch.testing.assert_close(torch.linalg.det(R), torch.ones(100, dtype=torch.float64))
    scale = torch.rand(100, 1, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    torch.testing.assert_close(quat_to_rotmat(q * (scale + 0.1) * 7), R, rtol=0, atol=1e-13)
    torch.testing.assert_close(quat_to_rotmat(-q), R, rtol=0, atol=1e-14)


def test_quat_to_rotmat_identity_and_batch_shape():
    q = torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=torch.float64)
    torch.testing.assert_close(quat_to_rotmat(q), torch.eye(3, dtype=torch.float64))
    qb = random_quats(30, 4).reshape(2, 5, 3, 4)
    assert quat_to_rotmat(qb).shape == (2, 5, 3, 3, 3)


def test_quat_multiply_composes_rotations():
    a, b, c = random_quats(64, 5), random_quats(64, 6), random_quats(64, 7)
    torch.testing.assert_close(
        quat_to_rotmat(quat_multiply(a, b)),
        quat_to_rotmat(a) @ quat_to_rotmat(b),
        rtol=0,
        atol=1e-13,
    )
    torch.testing.assert_close(
        quat_multiply(quat_multiply(a, b), c),
        quat_multiply(a, quat_multiply(b, c)),
        rtol=0,
        atol=1e-14,
    )
    ident = torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=torch.float64)
    torch.testing.assert_close(quat_multiply(ident, a), a)
    torch.testing.assert_close(quat_multiply(a, quat_conjugate(a)), ident.expand(64, 4))
    # broadcasting: one quaternion times a batch
    torch.testing.assert_close(quat_multiply(a[0], b), quat_multiply(a[:1].expand(64, 4), b))


def test_quat_multiply_known_value():
    # i * j = k in Hamilton's convention
    i = torch.tensor([0.0, 1.0, 0.0, 0.0])
    j = torch.tensor([0.0, 0.0, 1.0, 0.0])
    torch.testing.assert_close(quat_multiply(i, j), torch.tensor([0.0, 0.0, 0.0, 1.0]))
    torch.testing.assert_close(quat_multiply(j, i), torch.tensor([0.0, 0.0, 0.0, -1.0]))


def test_rotmat_to_quat_round_trip_random():
    q = random_quats(500, 8)
    q_canon = q * torch.where(q[:, :1] < 0, -1.0, 1.0).to(q.dtype)
    q2 = rotmat_to_quat(quat_to_rotmat(q))
    assert (q2[:, 0] >= 0).all()
    torch.testing.assert_close(q2, q_canon, rtol=0, atol=1e-12)
    torch.testing.assert_close(q2.norm(dim=-1), torch.ones(500, dtype=torch.float64))


@pytest.mark.parametrize("dtype,atol", [(torch.float64, 1e-12), (torch.float32, 2e-6)])
def test_rotmat_to_quat_every_branch_and_half_turns(dtype, atol):
    g = torch.Generator().manual_seed(9)
    axes = torch.cat(
        [
            torch.eye(3, dtype=torch.float64),  # half turns about x, y, z: w = 0
            torch.randn(60, 3, generator=g, dtype=torch.float64),
        ]
    )
    angles = torch.cat(
        [
            torch.full((3,), math.pi, dtype=torch.float64),
            math.pi - torch.rand(20, generator=g, dtype=torch.float64) * 1e-3,  # near pi
            torch.rand(20, generator=g, dtype=torch.float64) * 1e-3 + 1e-4,  # near 0
            torch.rand(20, generator=g, dtype=torch.float64) * math.pi,
        ]
    )
    R = rodrigues(axes, angles)
    q = rotmat_to_quat(R.to(dtype))
    assert q.dtype == dtype
    assert (q[:, 0] >= 0).all()
    torch.testing.assert_close(quat_to_rotmat(q).to(torch.float64), R, rtol=0, atol=atol * 4)
    # every pivot of Shepperd's method is used
    sq = torch.stack(
        [
            1 + R[:, 0, 0] + R[:, 1, 1] + R[:, 2, 2],
            1 + R[:, 0, 0] - R[:, 1, 1] - R[:, 2, 2],
            1 - R[:, 0, 0] + R[:, 1, 1] - R[:, 2, 2],
            1 - R[:, 0, 0] - R[:, 1, 1] + R[:, 2, 2],
        ],
        -1,
    )
    assert set(sq.argmax(-1).tolist()) == {0, 1, 2, 3}


def test_rotmat_to_quat_batched_shape():
    q = random_quats(24, 10).reshape(2, 3, 4, 4)
    assert rotmat_to_quat(quat_to_rotmat(q)).shape == (2, 3, 4, 4)


def test_gradcheck():
    q = random_quats(6, 11).requires_grad_(True)
    assert torch.autograd.gradcheck(quat_to_rotmat, (q,))
    R = quat_to_rotmat(random_quats(6, 12)).requires_grad_(True)
    assert torch.autograd.gradcheck(rotmat_to_quat, (R,))
    b = random_quats(6, 13).requires_grad_(True)
    assert torch.autograd.gradcheck(quat_multiply, (q, b))


def test_normalize_quat_zero_stays_finite():
    q = torch.tensor([[0.0, 0.0, 0.0, 0.0], [2.0, 0.0, 0.0, 0.0]])
    out = normalize_quat(q)
    assert torch.isfinite(out).all()
    torch.testing.assert_close(out[1], torch.tensor([1.0, 0.0, 0.0, 0.0]))


@pytest.mark.parametrize(
    "fn,arg",
    [
        (quat_to_rotmat, torch.ones(5, 3)),
        (normalize_quat, torch.ones(4, 5)),
        (rotmat_to_quat, torch.ones(5, 3, 4)),
        (quat_to_rotmat, torch.ones(5, 4, dtype=torch.int64)),
    ],
)
def test_shape_and_dtype_errors(fn, arg):
    with pytest.raises(ValueError, match="must have"):
        fn(arg)

import math

import numpy as np
import pytest
import torch

from gush3r.rotation import normalize_quat, quat_to_rotmat
from gush3r.sh import (
    SH_C0,
    eval_sh,
    num_sh_bases,
    rgb_to_sh,
    rotate_sh,
    sh_basis,
    sh_degree_from_bases,
    sh_to_rgb,
    wigner_d_real,
)


def random_rotations(n: int, seed: int, dtype=torch.float64) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return quat_to_rotmat(normalize_quat(torch.randn(n, 4, generator=g, dtype=dtype)))


def random_dirs(n: int, seed: int, dtype=torch.float64) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    d = torch.randn(n, 3, generator=g, dtype=dtype)
    return d / d.norm(dim=-1, keepdim=True)


def test_num_bases_and_degree():
    assert [num_sh_bases(d) for d in range(4)] == [1, 4, 9, 16]
    assert [sh_degree_from_bases(k) for k in (1, 4, 9, 16)] == [0, 1, 2, 3]
    for bad in (2, 5, 25, 0):
        with pytest.raises(ValueError, match="1, 4, 9, 16"):
            sh_degree_from_bases(bad)
    with pytest.raises(ValueError, match="0..3"):
        num_sh_bases(4)
    with pytest.raises(TypeError):
        num_sh_bases(1.0)


def test_rgb_sh_inverse():
    rgb = torch.rand(50, 3, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    torch.testing.assert_close(sh_to_rgb(rgb_to_sh(rgb)), rgb, rtol=0, atol=1e-15)
    assert SH_C0 == pytest.approx(1 / (2 * math.sqrt(math.pi)), abs=1e-17)


def test_basis_constants_match_published_values():
    # magnitudes of the 3DGS (INRIA / gsplat) constants
    d = torch.tensor([[1.0, 2.0, 3.0]], dtype=torch.float64)
    x, y, z = (d / d.norm()).unbind(-1)
    b = sh_basis(3, d)[0]
    torch.testing.assert_close(b[1], -0.4886025119029199 * y[0])
    torch.testing.assert_close(b[4], 1.0925484305920792 * x[0] * y[0])
    torch.testing.assert_close(b[6], 0.31539156525252005 * (2 * z[0] ** 2 - x[0] ** 2 - y[0] ** 2))
    torch.testing.assert_close(b[8], 0.5462742152960396 * (x[0] ** 2 - y[0] ** 2))
    torch.testing.assert_close(b[9], -0.5900435899266435 * y[0] * (3 * x[0] ** 2 - y[0] ** 2))
    torch.testing.assert_close(b[10], 2.890611442640554 * x[0] * y[0] * z[0])
    torch.testing.assert_close(
        b[12], 0.3731763325901154 * z[0] * (2 * z[0] ** 2 - 3 * x[0] ** 2 - 3 * y[0] ** 2)
    )
    torch.testing.assert_close(b[14], 1.445305721320277 * z[0] * (x[0] ** 2 - y[0] ** 2))


def test_basis_is_orthonormal():
    # Gauss-Legendre in cos(theta) x uniform phi integrates these polynomials exactly
    nodes, weights = np.polynomial.legendre.leggauss(10)
    nphi = 20
    phi = (np.arange(nphi) + 0.5) * 2 * np.pi / nphi
    ct, ph = np.meshgrid(nodes, phi, indexing="ij")
    st = np.sqrt(1 - ct**2)
    dirs = torch.from_numpy(np.stack([st * np.cos(ph), st * np.sin(ph), ct], -1).reshape(-1, 3))
    w = torch.from_numpy((weights[:, None] * np.full(nphi, 2 * np.pi / nphi)).reshape(-1))
    Y = sh_basis(3, dirs)  # (S, 16)
    gram = (Y * w[:, None]).T @ Y
    torch.testing.assert_close(gram, torch.eye(16, dtype=torch.float64), rtol=0, atol=1e-12)


def test_basis_normalises_directions():
    d = random_dirs(20, 1)
    torch.testing.assert_close(sh_basis(3, d * 3.7), sh_basis(3, d))


def test_eval_sh_degree0_and_truncation():
    g = torch.Generator().manual_seed(2)
    sh = torch.randn(10, 16, 3, generator=g, dtype=torch.float64)
    d = random_dirs(10, 3)
    torch.testing.assert_close(eval_sh(sh, d, degree=0), SH_C0 * sh[:, 0])
    torch.testing.assert_close(eval_sh(sh[:, :4], d), eval_sh(sh, d, degree=1))
    manual = (sh_basis(3, d)[:, :, None] * sh).sum(1)
    torch.testing.assert_close(eval_sh(sh, d), manual)
    with pytest.raises(ValueError, match="exceeds"):
        eval_sh(sh[:, :4], d, degree=2)


@pytest.mark.parametrize("degree", [1, 2, 3])
def test_rotate_sh_rotated_function_at_rotated_direction(degree):
    g = torch.Generator().manual_seed(10 + degree)
    k = num_sh_bases(degree)
    sh = torch.randn(40, k, 3, generator=g, dtype=torch.float64)
    R = random_rotations(40, 20 + degree)  # one rotation per Gaussian
    d = random_dirs(40, 30 + degree)
    rotated = rotate_sh(sh, R)
    Rd = (R @ d[:, :, None])[..., 0]
    torch.testing.assert_close(eval_sh(rotated, Rd), eval_sh(sh, d), rtol=0, atol=1e-12)
    # a single rotation for all Gaussians
    R0 = R[0]
    rot0 = rotate_sh(sh, R0)
    torch.testing.assert_close(eval_sh(rot0, d @ R0.T), eval_sh(sh, d), rtol=0, atol=1e-12)
    # DC is untouched
    torch.testing.assert_close(rotated[:, 0], sh[:, 0], rtol=0, atol=0)


def test_rotate_sh_band1_closed_form():
    # band 1 is C1 * (a . d) with a = (-c[2], -c[0], c[1]); rotating gives a' = R a
    g = torch.Generator().manual_seed(4)
    sh = torch.randn(25, 4, 3, generator=g, dtype=torch.float64)
    R = random_rotations(25, 5)
    c = sh[:, 1:4]  # (N, 3 coeffs, 3 channels)
    a = torch.stack([-c[:, 2], -c[:, 0], c[:, 1]], dim=1)  # (N, 3 xyz, 3 ch)
    a_rot = R @ a
    expected = torch.stack([-a_rot[:, 1], a_rot[:, 2], -a_rot[:, 0]], dim=1)
    torch.testing.assert_close(rotate_sh(sh, R)[:, 1:4], expected, rtol=0, atol=1e-13)


def test_rotate_sh_composition_identity_orthogonality():
    g = torch.Generator().manual_seed(6)
    sh = torch.randn(30, 16, 3, generator=g, dtype=torch.float64)
    R1, R2 = random_rotations(2, 7)
    torch.testing.assert_close(
        rotate_sh(rotate_sh(sh, R1), R2), rotate_sh(sh, R2 @ R1), rtol=0, atol=1e-12
    )
    torch.testing.assert_close(
        rotate_sh(sh, torch.eye(3, dtype=torch.float64)), sh, rtol=0, atol=1e-13
    )
    for l, D in enumerate(wigner_d_real(R1, 3), start=1):
        assert D.shape == (2 * l + 1, 2 * l + 1)
        eye = torch.eye(2 * l + 1, dtype=torch.float64)
        torch.testing.assert_close(D @ D.T, eye, rtol=0, atol=1e-12)
        # energy per band is preserved
        band = slice(l * l, (l + 1) ** 2)
        torch.testing.assert_close(
            rotate_sh(sh, R1)[:, band].norm(dim=1), sh[:, band].norm(dim=1), rtol=1e-12, atol=0
        )


def test_rotate_sh_float32_and_degree0():
    g = torch.Generator().manual_seed(8)
    sh = torch.randn(100, 16, 3, generator=g)
    R = random_rotations(1, 9, torch.float32)[0]
    d = random_dirs(100, 10, torch.float32)
    out = rotate_sh(sh, R)
    assert out.dtype == torch.float32
    torch.testing.assert_close(eval_sh(out, d @ R.T), eval_sh(sh, d), rtol=0, atol=2e-5)
    dc = sh[:, :1]
    torch.testing.assert_close(rotate_sh(dc, R), dc)


def test_rotate_sh_gradients():
    g = torch.Generator().manual_seed(11)
    sh = torch.randn(3, 9, 3, generator=g, dtype=torch.float64, requires_grad=True)
    R = random_rotations(1, 12)[0].requires_grad_(True)
    assert torch.autograd.gradcheck(rotate_sh, (sh, R))

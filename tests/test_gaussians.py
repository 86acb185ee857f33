import math

import pytest
import torch

from gush3r import Gaussians
from gush3r.rotation import normalize_quat, quat_to_rotmat
from gush3r.sh import SH_C0, eval_sh, num_sh_bases, sh_to_rgb
from gush3r.sim3 import sim3_to_matrix


def make(n: int = 20, degree: int = 2, seed: int = 0, dtype=torch.float32) -> Gaussians:
    g = torch.Generator().manual_seed(seed)
    k = num_sh_bases(degree)
    return Gaussians(
        means=torch.randn(n, 3, generator=g, dtype=dtype),
        quats=normalize_quat(torch.randn(n, 4, generator=g, dtype=dtype)),
        scales=torch.rand(n, 3, generator=g, dtype=dtype) * 0.1 + 0.01,
        opacities=torch.rand(n, generator=g, dtype=dtype) * 0.9 + 0.05,
        sh=torch.randn(n, k, 3, generator=g, dtype=dtype),
    )


def fields(g: Gaussians) -> dict[str, torch.Tensor]:
    return {name: getattr(g, name) for name in Gaussians.FIELDS}


def random_similarity(seed: int, dtype=torch.float64) -> tuple[float, torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    R = quat_to_rotmat(normalize_quat(torch.randn(4, generator=g, dtype=dtype)))
    t = torch.randn(3, generator=g, dtype=dtype)
    s = 0.5 + float(torch.rand(1, generator=g))
    return s, R, t


# ---------------------------------------------------------------------- construction


def test_properties():
    g = make(17, 3)
    assert g.num == len(g) == 17
    assert g.sh_degree == 3
    assert g.dtype == torch.float32
    assert g.device == torch.device("cpu")
    assert "num=17" in repr(g) and "sh_degree=3" in repr(g)


@pytest.mark.parametrize(
    "field,value,match",
    [
        ("means", torch.ones(20, 2), r"means must have shape \(N, 3\)"),
        ("quats", torch.ones(20, 3), r"quats must have shape \(N, 4\)"),
        ("quats", torch.ones(19, 4), r"quats must have shape \(N, 4\) with N=20"),
        ("scales", torch.ones(21, 3), r"scales must have shape \(N, 3\)"),
        ("opacities", torch.ones(20, 1), r"opacities.*squeeze"),
        ("sh", torch.ones(20, 9), r"sh must have shape \(N, K, 3\)"),
        ("sh", torch.ones(20, 5, 3), r"K=5"),
        ("sh", torch.ones(19, 9, 3), r"sh must have shape"),
        ("scales", torch.ones(20, 3, dtype=torch.float64), r"scales has dtype torch.float64"),
    ],
)
def test_structure_errors_name_the_field(field, value, match):
    kw = fields(make(20, 2))
    kw[field] = value
    with pytest.raises(ValueError, match=match):
        Gaussians(**kw)


def test_integer_and_non_tensor_errors():
    kw = fields(make(5, 0))
    kw["means"] = torch.ones(5, 3, dtype=torch.int64)
    with pytest.raises(ValueError, match="means must have a floating dtype"):
        Gaussians(**kw)
    kw = fields(make(5, 0))
    kw["opacities"] = [0.5] * 5
    with pytest.raises(TypeError, match="opacities must be a torch.Tensor"):
        Gaussians(**kw)


def test_construction_does_not_check_values():
    # value checks are opt-in: a NaN does not stop construction
    kw = fields(make(5, 0))
    kw["means"] = kw["means"].clone()
    kw["means"][2, 1] = float("nan")
    g = Gaussians(**kw)
    with pytest.raises(ValueError, match=r"means has non-finite.*first at index 2"):
        g.validate()
    assert g.validate(check_values=False) is g


@pytest.mark.parametrize(
    "field,index,value,match",
    [
        ("sh", (3, 1, 2), float("inf"), "sh has non-finite"),
        ("scales", (4, 0), -0.1, "scales must be > 0"),
        ("scales", (4, 2), 0.0, "scales must be > 0"),
        ("opacities", (1,), 1.5, r"opacities must be in \[0, 1\]"),
        ("opacities", (1,), -0.25, r"opacities must be in \[0, 1\]"),
        ("quats", (0, 0), 3.0, "quats must have unit norm"),
    ],
)
def test_validate_values(field, index, value, match):
    g = make(6, 1)
    t = getattr(g, field).clone()
    t[index] = value
    with pytest.raises(ValueError, match=match):
        g.replace(**{field: t}).validate()


def test_validate_passes_and_returns_self():
    g = make(8, 3)
    assert g.validate() is g
    q = g.quats * 1.0005
    g.replace(quats=q).validate(quat_atol=1e-3)
    with pytest.raises(ValueError, match="tolerance 0.0001"):
        g.replace(quats=q).validate(quat_atol=1e-4)


def test_empty():
    g = Gaussians.empty(2, dtype=torch.float64)
    assert len(g) == 0 and g.sh_degree == 2 and g.dtype == torch.float64
    g.validate()


# ---------------------------------------------------------------------- from_points


def test_from_points_float_colours():
    gen = torch.Generator().manual_seed(1)
    means = torch.randn(30, 3, generator=gen, dtype=torch.float64)
    colors = torch.rand(30, 3, generator=gen, dtype=torch.float64)
    g = Gaussians.from_points(means, colors, scale=0.02, opacity=0.7, sh_degree=2).validate()
    assert g.sh_degree == 2 and g.dtype == torch.float64
    torch.testing.assert_close(g.means, means)
    torch.testing.assert_close(sh_to_rgb(g.sh[:, 0]), colors, rtol=0, atol=1e-15)
    torch.testing.assert_close(g.sh[:, 0], (colors - 0.5) / SH_C0)
    assert (g.sh[:, 1:] == 0).all()
    torch.testing.assert_close(g.scales, torch.full((30, 3), 0.02, dtype=torch.float64))
    torch.testing.assert_close(g.opacities, torch.full((30,), 0.7, dtype=torch.float64))
    expected_q = torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=torch.float64).expand(30, 4)
    torch.testing.assert_close(g.quats, expected_q)


def test_from_points_uint8_and_per_point_values():
    gen = torch.Generator().manual_seed(2)
    means = torch.randn(10, 3, generator=gen)
    colors = torch.randint(0, 256, (10, 3), generator=gen, dtype=torch.uint8)
    scale = torch.rand(10, generator=gen) + 0.1
    opacity = torch.rand(10, generator=gen)
    g = Gaussians.from_points(means, colors, scale=scale, opacity=opacity)
    torch.testing.assert_close(sh_to_rgb(g.sh[:, 0]), colors.float() / 255, rtol=0, atol=1e-6)
    torch.testing.assert_close(g.scales, scale[:, None].expand(10, 3))
    torch.testing.assert_close(g.opacities, opacity)


@pytest.mark.parametrize(
    "kwargs,match",
    [
        ({"colors": torch.full((4, 3), 1.5)}, r"colors must be in \[0, 1\]"),
        ({"colors": torch.ones(4, 4) * 0.5}, r"colors must be an \(4, 3\)"),
        ({"scale": -1.0}, "scale must be > 0"),
        ({"opacity": 1.2}, r"opacity must be in \[0, 1\]"),
        ({"scale": torch.ones(3)}, r"scale must be a float or an \(4,\) tensor"),
    ],
)
def test_from_points_errors(kwargs, match):
    args = {"means": torch.randn(4, 3), "colors": torch.full((4, 3), 0.3)}
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        Gaussians.from_points(**args)


# ---------------------------------------------------------------------- cat, indexing, conversion


def test_cat_pads_lower_degrees():
    a, b, c = make(3, 0, seed=1), make(4, 3, seed=2), make(5, 1, seed=3)
    g = Gaussians.cat([a, b, c])
    assert len(g) == 12 and g.sh_degree == 3
    torch.testing.assert_close(g.means, torch.cat([a.means, b.means, c.means]))
    torch.testing.assert_close(g.sh[:3, :1], a.sh)
    assert (g.sh[:3, 1:] == 0).all()
    torch.testing.assert_close(g.sh[3:7], b.sh)
    torch.testing.assert_close(g.sh[7:, :4], c.sh)
    assert (g.sh[7:, 4:] == 0).all()
    torch.testing.assert_close(g.opacities, torch.cat([a.opacities, b.opacities, c.opacities]))


def test_cat_errors():
    with pytest.raises(ValueError, match="at least one"):
        Gaussians.cat([])
    with pytest.raises(ValueError, match="item 1 has dtype torch.float64"):
        Gaussians.cat([make(2), make(2, dtype=torch.float64)])
    with pytest.raises(TypeError, match="item 1"):
        Gaussians.cat([make(2), "x"])


def test_getitem_variants():
    g = make(10, 1)
    mask = torch.tensor([True, False] * 5)
    sub = g[mask]
    assert len(sub) == 5
    torch.testing.assert_close(sub.means, g.means[mask])
    idx = torch.tensor([9, 0, 3, 3])
    sub = g[idx]
    torch.testing.assert_close(sub.sh, g.sh[idx])
    torch.testing.assert_close(g[[1, 2]].quats, g.quats[1:3])
    torch.testing.assert_close(g[2:8:3].scales, g.scales[2:8:3])
    one = g[-1]
    assert len(one) == 1
    torch.testing.assert_close(one.opacities, g.opacities[9:])
    assert len(g[g.opacities > 2]) == 0
    torch.testing.assert_close(g.select(mask).means, g.means[mask])


def test_getitem_errors():
    g = make(10, 1)
    with pytest.raises(ValueError, match=r"bool mask must have shape \(10,\)"):
        g[torch.ones(9, dtype=torch.bool)]
    with pytest.raises(IndexError, match="out of range"):
        g[10]
    with pytest.raises(ValueError, match="integer or bool"):
        g[torch.tensor([0.5])]
    with pytest.raises(ValueError, match="1-D"):
        g[torch.zeros(2, 2, dtype=torch.long)]


def test_to_detach_clone_requires_grad():
    g = make(6, 2)
    g64 = g.to(dtype=torch.float64)
    assert g64.dtype == torch.float64 and g64.sh.dtype == torch.float64
    torch.testing.assert_close(g64.means.float(), g.means)
    with pytest.raises(ValueError, match="dtype must be floating"):
        g.to(dtype=torch.int32)
    c = g.clone()
    c.means.add_(1.0)
    assert not torch.equal(c.means, g.means)
    g.requires_grad_()
    assert all(getattr(g, n).requires_grad for n in Gaussians.FIELDS)
    loss = sum(getattr(g, n).sum() for n in Gaussians.FIELDS)
    loss.backward()
    assert all(getattr(g, n).grad is not None for n in Gaussians.FIELDS)
    d = g.detach()
    assert not any(getattr(d, n).requires_grad for n in Gaussians.FIELDS)
    g.requires_grad_(False)
    assert not g.means.requires_grad


def test_covariances_float64_reference():
    g = make(15, 0, dtype=torch.float64)
    R = quat_to_rotmat(g.quats)
    expected = R @ torch.diag_embed(g.scales**2) @ R.transpose(-1, -2)
    torch.testing.assert_close(g.covariances(), expected, rtol=0, atol=1e-14)


# ---------------------------------------------------------------------- transform


def test_transform_similarity_float64():
    g = make(40, 3, seed=4, dtype=torch.float64)
    s, R, t = random_similarity(5)
    T = sim3_to_matrix(s, R, t)
    out = g.transform(T)
    torch.testing.assert_close(out.means, s * g.means @ R.T + t, rtol=0, atol=1e-13)
    torch.testing.assert_close(out.scales, s * g.scales, rtol=1e-14, atol=0)
    torch.testing.assert_close(out.opacities, g.opacities, rtol=0, atol=0)
    torch.testing.assert_close(out.quats.norm(dim=-1), torch.ones(40, dtype=torch.float64))
    torch.testing.assert_close(
        quat_to_rotmat(out.quats), R @ quat_to_rotmat(g.quats), rtol=0, atol=1e-13
    )
    # covariance of the transformed Gaussian = s^2 R Sigma R^T
    torch.testing.assert_close(
        out.covariances(), s**2 * R @ g.covariances() @ R.T, rtol=0, atol=1e-13
    )
    torch.testing.assert_close(out.sh[:, 0], g.sh[:, 0], rtol=0, atol=0)
    out.validate()


def test_transform_rotates_view_dependent_colour():
    g = make(30, 3, seed=6, dtype=torch.float64)
    s, R, t = random_similarity(7)
    out = g.transform(sim3_to_matrix(s, R, t))
    # a camera at world point c sees Gaussian i along (mean_i - c); after transforming the
    # scene and the camera together, the colour must be the same
    cam = torch.tensor([0.3, -2.0, 1.1], dtype=torch.float64)
    cam_t = s * R @ cam + t
    before = eval_sh(g.sh, g.means - cam)
    after = eval_sh(out.sh, out.means - cam_t)
    torch.testing.assert_close(after, before, rtol=0, atol=1e-12)
    # without rotation the bands are copied as they are
    same = g.transform(sim3_to_matrix(s, R, t), rotate_sh=False)
    torch.testing.assert_close(same.sh, g.sh, rtol=0, atol=0)
    assert not torch.allclose(eval_sh(same.sh, same.means - cam_t), before, atol=1e-3)


def test_transform_composition_and_identity():
    g = make(25, 2, seed=8, dtype=torch.float64)
    T1 = sim3_to_matrix(*random_similarity(9))
    T2 = sim3_to_matrix(*random_similarity(10))
    a = g.transform(T1).transform(T2)
    b = g.transform(T2 @ T1)
    for name in Gaussians.FIELDS:
        x, y = getattr(a, name), getattr(b, name)
        if name == "quats":  # q and -q are the same rotation
            x = x * torch.sign(x[:, :1])
            y = y * torch.sign(y[:, :1])
        torch.testing.assert_close(x, y, rtol=0, atol=1e-12)
    ident = g.transform(torch.eye(4, dtype=torch.float64))
    torch.testing.assert_close(ident.means, g.means)
    torch.testing.assert_close(ident.sh, g.sh, rtol=0, atol=1e-13)


def test_transform_float32():
    g = make(50, 3, seed=11)
    s, R, t = random_similarity(12, torch.float32)
    out = g.transform(sim3_to_matrix(s, R, t))
    assert out.dtype == torch.float32
    ref = g.to(dtype=torch.float64).transform(sim3_to_matrix(s, R, t).double())
    torch.testing.assert_close(out.means.double(), ref.means, rtol=0, atol=1e-5)
    torch.testing.assert_close(out.sh.double(), ref.sh, rtol=0, atol=1e-4)


def test_transform_gradients():
    g = make(4, 1, seed=13, dtype=torch.float64).requires_grad_()
    s, R, t = random_similarity(14)
    T = sim3_to_matrix(s, R, t).requires_grad_(True)

    def fn(T, means, quats, scales, sh):
        out = Gaussians(means, quats, scales, g.opacities, sh).transform(T)
        return out.means, out.quats, out.scales, out.sh

    assert torch.autograd.gradcheck(fn, (T, g.means, g.quats, g.scales, g.sh))


@pytest.mark.parametrize(
    "matrix,match",
    [
        (torch.diag(torch.tensor([1.0, 1.0, -1.0, 1.0], dtype=torch.float64)), "positive det"),
        (torch.diag(torch.tensor([1.0, 2.0, 1.0, 1.0], dtype=torch.float64)), "uniform scale"),
        (
            torch.tensor(
                [[1.0, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0.5, 0, 0, 1]], dtype=torch.float64
            ),
            r"last row",
        ),
        (torch.eye(3, dtype=torch.float64), r"shape \(4, 4\)"),
    ],
)
def test_transform_errors(matrix, match):
    with pytest.raises(ValueError, match=match):
        make(3, 0, dtype=torch.float64).transform(matrix)


def test_transform_half_turn_quaternions():
    # rotation by pi about z: exercises the non-w pivot of rotmat_to_quat
    g = make(10, 1, seed=15, dtype=torch.float64)
    c, s_ = math.cos(math.pi), math.sin(math.pi)
    T = torch.tensor(
        [[c, -s_, 0, 0], [s_, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]], dtype=torch.float64
    )
    out = g.transform(T)
    torch.testing.assert_close(
        quat_to_rotmat(out.quats), T[:3, :3] @ quat_to_rotmat(g.quats), rtol=0, atol=1e-13
    )


def test_validate_rejects_zero_quaternions_at_any_tolerance():
    g = make(6)
    q = g.quats.clone()
    q[2] = 0
    with pytest.raises(ValueError, match="zero quaternion at index 2"):
        g.replace(quats=q).validate(quat_atol=float("inf"))

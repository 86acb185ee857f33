import math

import numpy as np
import pytest
import torch

from gush3r import Camera, Gaussians
from gush3r.camera import world_to_camera
from gush3r.rotation import normalize_quat, quat_to_rotmat
from gush3r.sim3 import apply_sim3, sim3_to_matrix, umeyama_sim3


def random_rotations(n: int, seed: int, dtype=torch.float64) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return quat_to_rotmat(normalize_quat(torch.randn(n, 4, generator=g, dtype=dtype)))


def random_c2w(n: int, seed: int, dtype=torch.float64) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed + 1000)
    T = torch.zeros(n, 4, 4, dtype=dtype)
    T[:, :3, :3] = random_rotations(n, seed, dtype)
    T[:, :3, 3] = torch.randn(n, 3, generator=g, dtype=dtype) * 2
    T[:, 3, 3] = 1
    return T


def make_K(fx=120.0, fy=110.0, cx=33.5, cy=22.25, dtype=torch.float64) -> torch.Tensor:
    return torch.tensor([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=dtype)


# ---------------------------------------------------------------------- construction


def test_unbatched_properties():
    c2w = random_c2w(1, 0)[0]
    cam = Camera(make_K(), c2w, 64, 48)
    assert not cam.is_batched and cam.num_cameras == 1
    assert cam.width == 64 and cam.height == 48
    torch.testing.assert_close(cam.center, c2w[:3, 3])
    assert float(cam.fx) == 120.0 and float(cam.fy) == 110.0
    assert float(cam.cx) == 33.5 and float(cam.cy) == 22.25
    assert cam.dtype == torch.float64
    assert "width=64" in repr(cam)


def test_viewmat_closed_form_matches_inverse():
    c2w = random_c2w(5, 1)
    cam = Camera(make_K().expand(5, 3, 3), c2w, 32, 32)
    assert cam.is_batched and cam.num_cameras == 5
    torch.testing.assert_close(cam.viewmat, torch.linalg.inv(c2w), rtol=0, atol=1e-13)
    eye = torch.eye(4, dtype=torch.float64).expand(5, 4, 4)
    torch.testing.assert_close(cam.viewmat @ c2w, eye, rtol=0, atol=1e-13)
    torch.testing.assert_close(cam.center, c2w[:, :3, 3])
    single = Camera(make_K(), c2w[2], 32, 32)
    torch.testing.assert_close(single.viewmat, torch.linalg.inv(c2w[2]), rtol=0, atol=1e-13)


def test_world_to_camera_inverts_rigid_poses():
    c2w = random_c2w(7, 11).reshape(7, 1, 4, 4).expand(7, 2, 4, 4)  # any leading axes
    w2c = world_to_camera(c2w)
    assert w2c.shape == (7, 2, 4, 4) and w2c.dtype == torch.float64
    torch.testing.assert_close(w2c, torch.linalg.inv(c2w), rtol=0, atol=1e-13)
    torch.testing.assert_close(w2c @ c2w, torch.eye(4, dtype=torch.float64).expand_as(c2w),
                               rtol=0, atol=1e-13)
    # a world point lands at R^T (x - t) in the camera
    x = torch.randn(3, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    R, t = c2w[0, 0, :3, :3], c2w[0, 0, :3, 3]
    torch.testing.assert_close(w2c[0, 0, :3, :3] @ x + w2c[0, 0, :3, 3], R.T @ (x - t),
                               rtol=0, atol=1e-13)
    torch.testing.assert_close(world_to_camera(c2w[3, 0]), torch.linalg.inv(c2w[3, 0]),
                               rtol=0, atol=1e-13)
    back = world_to_camera(w2c)  # its own inverse: the rotation part exactly
    assert torch.equal(back[..., :3, :3], c2w[..., :3, :3])
    torch.testing.assert_close(back, c2w, rtol=0, atol=1e-13)
    # Camera.viewmat is this function of the camera's pose, bit for bit
    cam = Camera(make_K().expand(7, 3, 3), c2w[:, 0], 32, 32)
    assert torch.equal(cam.viewmat, world_to_camera(c2w[:, 0]))
    # differentiable
    c = c2w[:2, 0].clone().requires_grad_(True)
    world_to_camera(c)[..., :3, 3].sum().backward()
    assert c.grad is not None and torch.isfinite(c.grad).all()


def test_broadcast_unbatched_K_or_pose():
    c2w = random_c2w(3, 2)
    cam = Camera(make_K(), c2w, 10, 10)
    assert cam.K.shape == (3, 3, 3)
    cam2 = Camera(make_K().expand(4, 3, 3), c2w[0], 10, 10)
    assert cam2.c2w.shape == (4, 4, 4) and cam2.num_cameras == 4


def test_getitem_and_iteration():
    c2w = random_c2w(4, 3)
    Ks = torch.stack([make_K(fx=100.0 + i) for i in range(4)])
    cam = Camera(Ks, c2w, 20, 10)
    c = cam[2]
    assert not c.is_batched
    torch.testing.assert_close(c.c2w, c2w[2])
    assert float(c.fx) == 102.0
    torch.testing.assert_close(cam[-1].c2w, c2w[3])
    sub = cam[1:3]
    assert sub.is_batched and sub.num_cameras == 2
    assert [float(x.fx) for x in cam] == [100.0, 101.0, 102.0, 103.0]
    with pytest.raises(IndexError, match="out of range"):
        cam[4]
    single = cam[0]
    assert single[0] is single and single[-1] is single
    with pytest.raises(IndexError):
        single[1]
    assert len(list(single)) == 1


def test_to():
    cam = Camera(make_K(), random_c2w(1, 4)[0], 8, 8)
    c32 = cam.to(dtype=torch.float32)
    assert c32.K.dtype == torch.float32 and c32.c2w.dtype == torch.float32
    with pytest.raises(ValueError, match="floating"):
        cam.to(dtype=torch.int64)


@pytest.mark.parametrize(
    "kwargs,match",
    [
        ({"K": torch.ones(3, 4, dtype=torch.float64)}, r"K must have shape \(3, 3\)"),
        ({"c2w": torch.eye(3, dtype=torch.float64)}, r"c2w must have shape \(4, 4\)"),
        ({"K": make_K(fx=-5.0)}, "fx, fy > 0"),
        ({"K": make_K(fy=0.0)}, "fx, fy > 0"),
        (
            {"K": torch.tensor([[100.0, 0, 5], [0, 100, 5], [0.1, 0, 1]], dtype=torch.float64)},
            r"\[0, 0, 1\]",
        ),
        ({"width": 0}, "width must be >= 1"),
        ({"height": -3}, "height must be >= 1"),
        ({"width": 12.5}, "width must be an int"),
        ({"width": True}, "bool"),
        ({"K": make_K(dtype=torch.float32)}, "dtype"),
        ({"K": make_K().expand(3, 3, 3), "c2w": random_c2w(2, 5)}, "3 cameras but c2w has 2"),
    ],
)
def test_construction_errors(kwargs, match):
    args = {"K": make_K(), "c2w": random_c2w(1, 6)[0], "width": 16, "height": 16}
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        Camera(**args)


def test_pose_validation():
    c2w = random_c2w(1, 7)[0]
    bad = c2w.clone()
    bad[3, 0] = 0.5
    with pytest.raises(ValueError, match=r"last row must be \[0, 0, 0, 1\]"):
        Camera(make_K(), bad, 8, 8)
    bad = c2w.clone()
    bad[:3, :3] *= 1.01
    with pytest.raises(ValueError, match="not orthonormal"):
        Camera(make_K(), bad, 8, 8)
    bad = c2w.clone()
    bad[:3, 0] *= -1
    with pytest.raises(ValueError, match="reflection"):
        Camera(make_K(), bad, 8, 8)
    # tiny float32 drift is accepted
    ok = c2w.to(torch.float32)
    ok[:3, :3] *= 1 + 1e-6
    Camera(make_K(dtype=torch.float32), ok, 8, 8)
    # numpy integers are accepted for sizes
    cam = Camera(make_K(), c2w, np.int64(8), np.int32(6))
    assert type(cam.width) is int and cam.height == 6


# ---------------------------------------------------------------------- projection, constructors


def test_project_convention():
    c2w = random_c2w(1, 8)[0]
    K = make_K()
    cam = Camera(K, c2w, 64, 48)
    g = torch.Generator().manual_seed(9)
    p_cam = torch.randn(50, 3, generator=g, dtype=torch.float64)
    p_cam[:, 2] = p_cam[:, 2].abs() + 0.5
    p_world = p_cam @ c2w[:3, :3].T + c2w[:3, 3]
    uv, depth = cam.project(p_world)
    torch.testing.assert_close(depth, p_cam[:, 2], rtol=0, atol=1e-12)
    expected = torch.stack(
        [120.0 * p_cam[:, 0] / p_cam[:, 2] + 33.5, 110.0 * p_cam[:, 1] / p_cam[:, 2] + 22.25], -1
    )
    torch.testing.assert_close(uv, expected, rtol=0, atol=1e-10)
    batched = Camera(K, random_c2w(3, 10), 64, 48)
    uvb, db = batched.project(p_world)
    assert uvb.shape == (3, 50, 2) and db.shape == (3, 50)
    torch.testing.assert_close(uvb[1], batched[1].project(p_world)[0])


def test_from_fov():
    cam = Camera.from_fov(60.0, 200, 100)
    f = 100 / math.tan(math.radians(30))
    assert float(cam.fx) == pytest.approx(f) and float(cam.fy) == pytest.approx(f)
    assert float(cam.cx) == 100.0 and float(cam.cy) == 50.0
    # the edge of the field of view projects to the image border
    edge = torch.tensor([[math.tan(math.radians(30)), 0.0, 1.0]])
    uv, _ = cam.project(edge)
    assert float(uv[0, 0]) == pytest.approx(200.0, abs=1e-4)
    cb = Camera.from_fov(90.0, 32, 24, c2w=random_c2w(2, 11))
    assert cb.is_batched and cb.K.shape == (2, 3, 3) and cb.dtype == torch.float64
    with pytest.raises(ValueError, match="fov_x_deg"):
        Camera.from_fov(180.0, 32, 24)


def test_look_at():
    eye = torch.tensor([1.5, -2.0, 0.7], dtype=torch.float64)
    target = torch.tensor([-0.3, 0.4, 0.2], dtype=torch.float64)
    up = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
    cam = Camera.look_at(eye, target, up, fx=80.0, width=64, height=48)
    assert cam.dtype == torch.float64
    torch.testing.assert_close(cam.center, eye)
    R = cam.c2w[:3, :3]
    torch.testing.assert_close(R.T @ R, torch.eye(3, dtype=torch.float64), rtol=0, atol=1e-14)
    assert float(torch.linalg.det(R)) == pytest.approx(1.0)
    uv, depth = cam.project(target[None])
    torch.testing.assert_close(uv[0], torch.tensor([32.0, 24.0], dtype=torch.float64))
    assert float(depth[0]) == pytest.approx(float((target - eye).norm()))
    # world up appears upward in the image (smaller v), right is right of the target
    uv_up, _ = cam.project((target + 0.1 * up)[None])
    assert float(uv_up[0, 1]) < 24.0
    assert float(uv_up[0, 0]) == pytest.approx(32.0, abs=1e-9)


def test_look_at_identity_and_batch():
    cam = Camera.look_at([0.0, 0.0, 0.0], [0.0, 0.0, 5.0], [0.0, -1.0, 0.0], 50.0, 10, 10)
    torch.testing.assert_close(cam.c2w, torch.eye(4), rtol=0, atol=1e-7)
    assert cam.dtype == torch.float32 and float(cam.fy) == 50.0
    eyes = torch.tensor([[2.0, 0.0, 0.0], [0.0, 2.0, 0.0], [1.0, 1.0, 1.0]])
    cams = Camera.look_at(eyes, [0.0, 0.0, 0.0], [0.0, 0.0, 1.0], 50.0, 10, 10, fy=40.0)
    assert cams.num_cameras == 3 and float(cams.fy[0]) == 40.0
    uv, _ = cams.project(torch.zeros(1, 3))
    torch.testing.assert_close(uv[:, 0], torch.tensor([[5.0, 5.0]] * 3))


def test_look_at_errors():
    with pytest.raises(ValueError, match="eye and target must differ"):
        Camera.look_at([1.0, 2.0, 3.0], [1.0, 2.0, 3.0], [0.0, 0.0, 1.0], 50.0, 8, 8)
    with pytest.raises(ValueError, match="not parallel"):
        Camera.look_at([0.0, 0.0, 0.0], [0.0, 0.0, 3.0], [0.0, 0.0, 1.0], 50.0, 8, 8)


def test_scaled():
    cam = Camera(make_K(), random_c2w(1, 12)[0], 101, 50)
    half = cam.scaled(0.5)
    assert (half.width, half.height) == (51, 25)  # 50.5 rounds half up
    sx, sy = 51 / 101, 25 / 50
    torch.testing.assert_close(half.K[0], cam.K[0] * sx)
    torch.testing.assert_close(half.K[1], cam.K[1] * sy)
    torch.testing.assert_close(half.K[2], cam.K[2])
    g = torch.Generator().manual_seed(13)
    pts = cam.c2w[:3, 3] + torch.randn(20, 3, generator=g, dtype=torch.float64)
    pts = pts + 3 * cam.c2w[:3, 2]  # in front of the camera
    uv, _ = cam.project(pts)
    uv_half, _ = half.project(pts)
    torch.testing.assert_close(uv_half, uv * torch.tensor([sx, sy], dtype=torch.float64))
    double = cam.scaled(2.0)
    assert (double.width, double.height) == (202, 100)
    with pytest.raises(ValueError, match="positive"):
        cam.scaled(0.0)
    assert cam.scaled(1e-6).width == 1


# ---------------------------------------------------------------------- sim(3)


def test_sim3_helpers_are_still_importable_from_camera():
    import gush3r.camera as camera
    import gush3r.sim3 as sim3

    for name in sim3.__all__:
        assert getattr(camera, name) is getattr(sim3, name), name


def test_umeyama_recovers_exact_similarity():
    g = torch.Generator().manual_seed(14)
    src = torch.randn(50, 3, generator=g, dtype=torch.float64)
    R = random_rotations(1, 15)[0]
    s, t = 2.7, torch.tensor([0.5, -1.0, 3.0], dtype=torch.float64)
    dst = apply_sim3(src, s, R, t)
    s2, R2, t2 = umeyama_sim3(src, dst)
    assert float(s2) == pytest.approx(s, abs=1e-12)
    torch.testing.assert_close(R2, R, rtol=0, atol=1e-12)
    torch.testing.assert_close(t2, t, rtol=0, atol=1e-12)
    torch.testing.assert_close(apply_sim3(src, s2, R2, t2), dst, rtol=0, atol=1e-12)


def test_umeyama_least_squares_optimality_and_rigid():
    g = torch.Generator().manual_seed(16)
    src = torch.randn(40, 3, generator=g, dtype=torch.float64)
    dst = apply_sim3(src, 0.8, random_rotations(1, 17)[0], torch.ones(3, dtype=torch.float64))
    dst = dst + 0.05 * torch.randn(40, 3, generator=g, dtype=torch.float64)
    s, R, t = umeyama_sim3(src, dst)

    def cost(s, R, t):
        return float(((apply_sim3(src, s, R, t) - dst) ** 2).sum())

    best = cost(s, R, t)
    for i in range(20):
        dR = random_rotations(1, 100 + i)[0]
        # small rotation: interpolate towards the identity via the matrix exponential
        w = torch.linalg.matrix_exp(0.01 * (dR - dR.T) / 2)
        ds = 1 + 0.01 * float(torch.randn(1, generator=g))
        dt = 0.01 * torch.randn(3, generator=g, dtype=torch.float64)
        assert cost(s * ds, w @ R, t + dt) > best
    s1, R1, t1 = umeyama_sim3(src, dst, with_scale=False)
    assert float(s1) == 1.0
    assert float(torch.linalg.det(R1)) == pytest.approx(1.0)


def test_umeyama_mirrored_input_gives_proper_rotation():
    g = torch.Generator().manual_seed(18)
    src = torch.randn(30, 3, generator=g, dtype=torch.float64)
    dst = src * torch.tensor([1.0, 1.0, -1.0], dtype=torch.float64)
    _, R, _ = umeyama_sim3(src, dst)
    assert float(torch.linalg.det(R)) == pytest.approx(1.0)


def test_umeyama_batched_and_float32():
    g = torch.Generator().manual_seed(19)
    src = torch.randn(4, 25, 3, generator=g)
    R = random_rotations(4, 20, torch.float32)
    s = torch.tensor([0.5, 1.0, 2.0, 3.0])
    t = torch.randn(4, 3, generator=g)
    dst = apply_sim3(src, s, R, t)
    s2, R2, t2 = umeyama_sim3(src, dst)
    assert s2.shape == (4,) and R2.shape == (4, 3, 3) and t2.shape == (4, 3)
    assert s2.dtype == torch.float32
    torch.testing.assert_close(s2, s, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(R2, R, rtol=0, atol=1e-5)
    torch.testing.assert_close(t2, t, rtol=0, atol=1e-4)


def test_umeyama_errors():
    x = torch.randn(5, 3, generator=torch.Generator().manual_seed(21), dtype=torch.float64)
    with pytest.raises(ValueError, match="at least 3"):
        umeyama_sim3(x[:2], x[:2])
    with pytest.raises(ValueError, match="differ in shape"):
        umeyama_sim3(x, x[:4])
    with pytest.raises(ValueError, match="all equal"):
        umeyama_sim3(torch.ones(5, 3, dtype=torch.float64), x)
    with pytest.raises(ValueError, match=r"\(\.\.\., N, 3\)"):
        umeyama_sim3(x[:, :2], x[:, :2])


def test_sim3_matrix_consistent_with_apply_and_gaussians():
    g = torch.Generator().manual_seed(22)
    R = random_rotations(1, 23)[0]
    s, t = 1.7, torch.randn(3, generator=g, dtype=torch.float64)
    M = sim3_to_matrix(s, R, t)
    pts = torch.randn(10, 3, generator=g, dtype=torch.float64)
    homog = torch.cat([pts, torch.ones(10, 1, dtype=torch.float64)], 1) @ M.T
    torch.testing.assert_close(homog[:, :3], apply_sim3(pts, s, R, t))
    gs = Gaussians.from_points(pts, torch.full((10, 3), 0.25, dtype=torch.float64))
    torch.testing.assert_close(gs.transform(M).means, apply_sim3(pts, s, R, t))
    Mb = sim3_to_matrix(
        torch.tensor([1.0, 2.0], dtype=torch.float64),
        random_rotations(2, 24),
        torch.zeros(2, 3, dtype=torch.float64),
    )
    assert Mb.shape == (2, 4, 4)
    assert float(torch.linalg.det(Mb[1, :3, :3])) == pytest.approx(8.0)

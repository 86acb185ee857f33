"""The camera tracker (gush3r.stream.camera_tracker) and its window bundle adjustment
(gush3r.stream.window_ba): float64 checks of the pieces, an analytic Jacobian against finite
differences, and the tracker on exact images of a textured plane seen by known cameras."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize._numdiff import approx_derivative

cv2 = pytest.importorskip("cv2")

from gush3r.io.state import load_state, save_state  # noqa: E402
from gush3r.stream import window_ba as wb  # noqa: E402
from gush3r.stream.camera_tracker import (  # noqa: E402
    CameraTracker,
    CameraTrackerConfig,
    rotation_between_rays,
)

W, H = 256, 192
K = np.array([[220.0, 0, W / 2], [0, 220.0, H / 2], [0, 0, 1]])


def _rot(w) -> np.ndarray:
    return wb.rodrigues(np.asarray(w, dtype=np.float64))[0]


def _texture(seed: int, size: int = 1024) -> np.ndarray:
    """A textured wall: smoothed noise at several scales (uint8)."""
    rng = np.random.default_rng(seed)
    img = np.zeros((size, size))
    for s in (3, 9, 27):
        n = rng.random((size // s + 2, size // s + 2))
        img += cv2.resize(n, (size, size), interpolation=cv2.INTER_CUBIC)
    img = (img - img.min()) / (img.max() - img.min())
    return (img * 255).astype(np.uint8)


class PlaneScene:
    """A textured plane z = depth (world frame), seen by cameras ``c2w``: exact images by
    a homography, and exact depth maps."""

    def __init__(self, seed: int = 0, depth: float = 4.0, extent: float = 12.0):
        self.tex = _texture(seed)
        self.depth, self.extent = depth, extent
        n = self.tex.shape[0]
        s = n / extent  # texture pixels per metre, centred on the optical axis
        # world (x, y, 1) on the plane -> texture pixel
        self.A = np.array([[s, 0, n / 2], [0, s, n / 2], [0, 0, 1]])

    def render(self, c2w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        R, t = c2w[:3, :3], c2w[:3, 3]
        # camera ray through pixel -> plane point: X = t + lam R K^-1 p, X_z = depth
        Kinv = np.linalg.inv(K)
        ys, xs = np.mgrid[0:H, 0:W] + 0.5
        p = np.stack([xs, ys, np.ones_like(xs)], -1).reshape(-1, 3) @ Kinv.T
        d = p @ R.T
        lam = (self.depth - t[2]) / d[:, 2]
        X = t + lam[:, None] * d
        uv = np.stack([X[:, 0], X[:, 1], np.ones(len(X))], 1) @ self.A.T
        mx = uv[:, 0].reshape(H, W).astype(np.float32) - 0.5
        my = uv[:, 1].reshape(H, W).astype(np.float32) - 0.5
        img = cv2.remap(self.tex, mx, my, cv2.INTER_LINEAR)
        z = (lam * p[:, 2]).reshape(H, W)  # depth along the camera's z (p_z = 1)
        return img, z


def _pose(w, t) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = _rot(w), t
    return out


def _run(scene: PlaneScene, poses: list[np.ndarray], cfg: CameraTrackerConfig | None = None,
         depth_noise: float = 0.0, seed: int = 0):
    rng = np.random.default_rng(seed)
    tr = CameraTracker(cfg)
    st = tr.init_state()
    out = []
    for c2w in poses:
        img, z = scene.render(c2w)
        if depth_noise:
            z = z * (1 + depth_noise * rng.standard_normal(z.shape))
        est, st = tr.step(st, img, z, K, np.eye(4))
        out.append(est)
    return out, st


def _angle(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))))


def test_rodrigues_and_skew_against_closed_forms():
    rng = np.random.default_rng(1)
    w = rng.normal(0, 0.7, (20, 3))
    R = wb.rodrigues(w)
    for wi, Ri in zip(w, R, strict=False):
        ref = cv2.Rodrigues(wi.reshape(3, 1))[0]
        np.testing.assert_allclose(Ri, ref, atol=1e-12)
    v = rng.normal(size=(5, 3))
    u = rng.normal(size=(5, 3))
    np.testing.assert_allclose(np.einsum("nij,nj->ni", wb.skew(v), u), np.cross(v, u),
                               atol=1e-12)


def test_right_jacobian_is_the_derivative_of_exp():
    rng = np.random.default_rng(2)
    for w in [*rng.normal(0, 0.8, (6, 3)), np.array([1e-9, 0, 0])]:
        Jr = wb.right_jacobian(w)[0]
        d = rng.normal(size=3) * 1e-6
        lhs = _rot(w + d)
        rhs = _rot(w) @ _rot(Jr @ d)
        assert np.abs(lhs - rhs).max() < 1e-11


def _random_problem(seed: int, noise: float = 0.0):
    rng = np.random.default_rng(seed)
    F, P = 4, 60
    true = np.stack([_pose(rng.normal(0, 0.05, 3), rng.normal(0, 0.3, 3)) for _ in range(F)])
    true[0] = np.eye(4)
    host = rng.integers(0, F, P)
    uv = rng.uniform(20, [W - 20, H - 20], (P, 2))
    d = rng.uniform(3, 8, P)
    rays = np.concatenate([uv, np.ones((P, 1))], 1) @ np.linalg.inv(K).T
    X = np.einsum("pij,pj->pi", true[host, :3, :3], rays * d[:, None]) + true[host, :3, 3]
    op, of, ou = [], [], []
    for p in range(P):
        for f in range(F):
            if f == host[p]:
                continue
            xc = (X[p] - true[f, :3, 3]) @ true[f, :3, :3]
            if xc[2] <= 0.1:
                continue
            op.append(p)
            of.append(f)
            ou.append(K[:2, :2] @ (xc[:2] / xc[2]) + K[:2, 2] + noise * rng.normal(size=2))
    return true, host, uv, d, np.array(op), np.array(of), np.array(ou)


def test_window_jacobian_matches_finite_differences():
    true, host, uv, d, op, of, ou = _random_problem(3)
    prob = wb.WindowProblem(K, true.copy(), np.array([False, True, True, True]), host, uv, d,
                            op, of, ou)
    cfg = wb.WindowBAConfig()
    rng = np.random.default_rng(4)
    x = rng.normal(0, 0.05, 6 * 3 + len(host))
    rays = prob.rays()
    Ja = wb._jacobian(x, prob, 3, cfg, rays).toarray()
    Jn = approx_derivative(lambda y: wb._residuals(y, prob, 3, cfg, rays), x, method="3-point")
    assert np.abs(Ja - Jn).max() < 1e-5 * max(1.0, np.abs(Jn).max())


def test_window_recovers_perturbed_poses_and_depths():
    true, host, uv, d, op, of, ou = _random_problem(5)
    rng = np.random.default_rng(6)
    start = true.copy()
    for f in range(1, 4):
        start[f, :3, :3] = start[f, :3, :3] @ _rot(rng.normal(0, 0.01, 3))
        start[f, :3, 3] += rng.normal(0, 0.03, 3)
    noise = rng.normal(0, 0.05, len(d))
    d0 = d * np.exp(noise - noise.mean())  # the prior's depth, 5 % off, right on average
    # (the reprojections fix all but the scale; a weak prior then picks the mean log depth)
    prob = wb.WindowProblem(K, start, np.array([False, True, True, True]), host, uv, d0,
                            op, of, ou)
    poses, depth, info = wb.solve_window(prob, wb.WindowBAConfig(depth_sigma=10.0,
                                                                 max_evaluations=50))
    assert info["cost_after"] < 1e-3 * info["cost_before"]
    for f in range(4):
        assert _angle(poses[f, :3, :3].T @ true[f, :3, :3]) < 0.01
        assert np.linalg.norm(poses[f, :3, 3] - true[f, :3, 3]) < 1e-3
    np.testing.assert_allclose(depth, d, rtol=1e-3)


def test_rotation_between_rays_recovers_a_rotation():
    rng = np.random.default_rng(7)
    a = rng.normal(size=(50, 3))
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    Q = _rot(rng.normal(0, 0.5, 3))
    b = a @ Q.T + 1e-4 * rng.normal(size=a.shape)
    assert _angle(rotation_between_rays(a, b).T @ Q) < 0.02


def test_tracker_follows_a_pan():
    """A pure rotation (2 degrees a frame about y, some roll): the two-view rotation model."""
    scene = PlaneScene(seed=8)
    poses = [_pose([0.002 * i, np.radians(2.0) * i, 0.0], [0, 0, 0]) for i in range(12)]
    est, st = _run(scene, poses)
    assert [e.source for e in est] == ["track"] * 12
    for e, c2w in zip(est, poses, strict=False):
        assert _angle(e.c2w[:3, :3].T @ c2w[:3, :3]) < 0.1
        assert np.linalg.norm(e.c2w[:3, 3]) < 0.02
    assert st.keyframes >= 2  # the pan moved the image far enough for new keyframes


def test_tracker_follows_translation_in_the_priors_scale():
    """A sideways and forward walk: the metric path from PnP on the prior's depth, within
    1 % of its length with exact depth, 3.5 % with 5 % white noise on every pixel's depth
    (the keyframes' adjustment pulls it back; frames between them carry the noise)."""
    scene = PlaneScene(seed=9)
    poses = [_pose([0.0, np.radians(0.5) * i, 0.0], [0.06 * i, 0.01 * i, 0.04 * i])
             for i in range(15)]
    for noise, tol, tol_deg in ((0.0, 0.01, 0.1), (0.05, 0.035, 0.5)):
        est, _ = _run(scene, poses, depth_noise=noise)
        assert all(e.source == "track" for e in est)
        assert all(e.model == "pnp" for e in est[1:])  # a plane, but not a rotation
        err = max(np.linalg.norm(e.c2w[:3, 3] - c[:3, 3]) for e, c in zip(est, poses, strict=False))
        assert err < tol * np.linalg.norm(poses[-1][:3, 3]), (noise, err)
        deg = max(_angle(e.c2w[:3, :3].T @ c[:3, :3]) for e, c in zip(est, poses, strict=False))
        assert deg < tol_deg, (noise, deg)


def test_tracker_depth_scale_follows_a_prior_whose_scale_drifts():
    """The prior's depth 10 % too deep from frame 5 on: the scale the stage applies brings
    it back onto the map (about 1 / 1.1)."""
    scene = PlaneScene(seed=10)
    poses = [_pose([0, 0, 0], [0.05 * i, 0, 0]) for i in range(10)]
    tr = CameraTracker()
    st = tr.init_state()
    scales = []
    for i, c2w in enumerate(poses):
        img, z = scene.render(c2w)
        est, st = tr.step(st, img, z * (1.1 if i >= 5 else 1.0), K, np.eye(4))
        scales.append(est.scale)
    assert scales[0] == 1.0
    np.testing.assert_allclose(scales[1:5], 1.0, atol=0.01)
    np.testing.assert_allclose(scales[5:], 1 / 1.1, atol=0.01)


def test_tracker_falls_back_to_the_priors_motion_on_a_blank_frame_and_says_so():
    scene = PlaneScene(seed=11)
    poses = [_pose([0, np.radians(1.0) * i, 0], [0.02 * i, 0, 0]) for i in range(8)]
    prior = [_pose([0, 0, 0], [0.5 * i, 0, 0]) for i in range(8)]  # the prior's own cameras
    # PnP alone: on a single plane a small sideways step looks like a turn to the two-view
    # rotation model (test_tracker_follows_a_pan covers it)
    tr = CameraTracker(CameraTrackerConfig(two_view=False))
    st = tr.init_state()
    est = []
    for i, c2w in enumerate(poses):
        img, z = scene.render(c2w)
        if i == 4:
            img = np.full_like(img, 128)  # a cut to a white wall
        e, st = tr.step(st, img, z, K, prior[i])
        est.append(e)
    assert est[4].source == "prior" and est[4].model == "fallback"
    assert "tracks" in est[4].reason or "inliers" in est[4].reason
    # the fallback moves the last tracked pose by the prior's own step (0.5 m along x)
    np.testing.assert_allclose(est[4].c2w, est[3].c2w @ (np.linalg.inv(prior[3]) @ prior[4]),
                               atol=1e-9)
    assert all(e.source == "track" for i, e in enumerate(est) if i != 4)
    # frame 5 is found again from frame 3's tracks: on the true path, the map kept
    assert st.restarts == 0
    for i in (5, 6, 7):
        assert np.linalg.norm(est[i].c2w[:3, 3] - poses[i][:3, 3]) < 0.01
        assert _angle(est[i].c2w[:3, :3].T @ poses[i][:3, :3]) < 0.2


def test_tracker_starts_a_new_map_after_a_long_cut():
    """Four blank frames with relocalise=3: the fourth starts a new map (said as a
    restart), anchored at the pose the prior's motion gave it."""
    scene = PlaneScene(seed=15)
    poses = [_pose([0, np.radians(1.0) * i, 0], [0.02 * i, 0, 0]) for i in range(12)]
    tr = CameraTracker(CameraTrackerConfig(relocalise=3, two_view=False))
    st = tr.init_state()
    est = []
    for i, c2w in enumerate(poses):
        img, z = scene.render(c2w)
        if 3 <= i <= 6:
            img = np.full_like(img, 200)
        e, st = tr.step(st, img, z, K, c2w)  # a prior that knows the truth
        est.append(e)
    assert [e.source for e in est[3:7]] == ["prior"] * 4
    # the map started again on the cut's last blank frame, with nothing to track: frame 7
    # starts it again, on its own corners (its camera still the prior's motion)
    assert est[7].source == "prior" and st.restarts >= 2
    for i in range(8, 12):  # the prior's motion carried the pose over the cut
        assert est[i].source == "track"
        assert np.linalg.norm(est[i].c2w[:3, 3] - poses[i][:3, 3]) < 0.01


def test_static_mask_keeps_corners_off_people_and_low_confidence():
    tr = CameraTracker(CameraTrackerConfig(human_margin=3, border=4))
    depth = np.full((H, W), 3.0)
    depth[0, 0] = np.nan
    human = np.zeros((H, W))
    human[50:100, 60:120] = 0.9
    conf = np.full((H, W), 2.0)
    conf[150:, :] = 0.5
    m = tr.static_mask(depth, human, conf)
    assert not m[47:103, 57:123].any()  # the person, grown by 3
    assert m[40, 40] and m[120, 200]
    assert not m[150:].any() and not m[:4].any() and not m[:, -4:].any()
    tex = _texture(12)[:H, :W]
    uv = tr._corners(tex, m, None)
    assert len(uv) > 50
    assert not m[np.rint(uv[:, 1]).astype(int), np.rint(uv[:, 0]).astype(int)].sum() < len(uv)


def test_tracker_state_saves_and_resumes_to_the_same_cameras(tmp_path):
    scene = PlaneScene(seed=13)
    poses = [_pose([0, np.radians(1.5) * i, 0], [0.03 * i, 0, 0.02 * i]) for i in range(10)]
    frames = [scene.render(c) for c in poses]
    tr = CameraTracker()
    st = tr.init_state()
    full = []
    for i, (img, z) in enumerate(frames):
        e, st = tr.step(st, img, z, K, np.eye(4))
        full.append(e.c2w)
        if i == 5:
            save_state(tmp_path / "tracker", st)
    st2 = load_state(tmp_path / "tracker")
    for i in range(6, 10):
        e, st2 = tr.step(st2, *frames[i], K, np.eye(4))
        np.testing.assert_allclose(e.c2w, full[i], atol=1e-9)


def test_bad_inputs_name_the_problem():
    tr = CameraTracker()
    st = tr.init_state()
    with pytest.raises(ValueError, match="same"):
        tr.step(st, np.zeros((10, 12), np.uint8), np.ones((10, 11)), K, np.eye(4))
    with pytest.raises(ValueError, match="min_inliers"):
        CameraTrackerConfig(min_inliers=3)
    with pytest.raises(ValueError, match="flow_window"):
        CameraTrackerConfig(flow_window=10)
    img, z = PlaneScene(seed=14).render(np.eye(4))
    _, st = tr.step(st, img, z, K, np.eye(4))
    with pytest.raises(ValueError, match="frame 1"):
        tr.step(st, img[:-2], z[:-2], K, np.eye(4))

"""Geometric evaluation metrics: depth, camera trajectories, people.

Every expected value is computed independently of the code under test: by hand, by a float64
numpy derivation written differently, from a known transform, or (when installed) by ``evo``.
"""

import math

import numpy as np
import pytest
import torch

from gush3r.eval import depth as D
from gush3r.eval import people as H
from gush3r.eval import trajectory as T
from gush3r.rotation import normalize_quat, quat_to_rotmat


def rng(seed: int) -> np.random.Generator:
    return np.random.default_rng(seed)


def random_rotation(seed: int) -> np.ndarray:
    q = torch.from_numpy(rng(seed).normal(size=4))
    return quat_to_rotmat(normalize_quat(q)).numpy()


def rot_z(deg: float) -> np.ndarray:
    a = math.radians(deg)
    return np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1.0]])


def pose(R: np.ndarray, c) -> np.ndarray:
    P = np.eye(4)
    P[:3, :3] = R
    P[:3, 3] = c
    return P


def random_trajectory(n: int, seed: int) -> np.ndarray:
    """A smooth-ish random c2w trajectory, (n, 4, 4) float64."""
    r = rng(seed)
    centres = np.cumsum(r.normal(scale=0.3, size=(n, 3)), axis=0)
    return np.stack([pose(random_rotation(seed * 1000 + i), centres[i]) for i in range(n)])


# ====================================================================== depth


def test_confidence_metrics_are_still_importable_from_depth():
    from gush3r.eval import confidence

    assert D.confidence_auroc is confidence.confidence_auroc
    assert D.confidence_sweep is confidence.confidence_sweep


def test_per_pixel_metrics_hand_computed():
    gt = torch.tensor([[1.0, 2.0], [4.0, 0.0]])  # the 0 is missing
    pred = torch.tensor([[1.5, 2.0], [3.0, 7.0]])
    assert D.abs_rel(pred, gt) == pytest.approx((0.5 + 0.0 + 0.25) / 3, rel=1e-12)
    assert D.sq_rel(pred, gt) == pytest.approx((0.25 / 1 + 0.0 + 1.0 / 4) / 3, rel=1e-12)
    assert D.rmse(pred, gt) == pytest.approx(math.sqrt((0.25 + 0 + 1.0) / 3), rel=1e-12)
    want_log = math.sqrt((math.log(1.5) ** 2 + math.log(0.75) ** 2) / 3)
    assert D.log_rmse(pred, gt) == pytest.approx(want_log, rel=1e-12)
    # ratios 1.5, 1, 4/3: only the exact pixel is within 1.25; all within 1.25^2
    assert D.delta(pred, gt) == pytest.approx(1 / 3)
    assert D.delta(pred, gt, threshold=1.25**2) == pytest.approx(1.0)


def test_delta_is_strict_and_rejects_negative_predictions():
    gt = np.array([1.0, 1.0, 2.0, 3.0])
    pred = np.array([1.25, 0.8, -2.0, 3.0])  # ratio exactly 1.25, ~1.25, negative, exact
    r2 = max(0.8 / 1.0, 1.0 / 0.8)  # whatever 1 / 0.8 rounds to in float64
    want = (0 + (r2 < 1.25) + 0 + 1) / 4
    assert D.delta(pred, gt) == pytest.approx(want)
    with pytest.raises(ValueError, match="threshold"):
        D.delta(pred, gt, threshold=1.0)


def test_valid_mask_rules():
    gt = torch.tensor([0.5, 69.9, 70.0, 80.0, -1.0, 0.0, float("nan"), 3.0, 4.0])
    pred = torch.tensor([1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, float("inf"), 1.0])
    want = torch.tensor([True, True, False, False, False, False, False, False, True])
    assert torch.equal(D.valid_depth_mask(pred, gt), want)
    assert D.valid_depth_mask(pred, gt, max_depth=None)[2:4].all()
    user = torch.ones(9, dtype=torch.bool)
    user[0] = False
    assert torch.equal(D.valid_depth_mask(pred, gt, user.numpy()), want & user)


def test_median_alignment_is_lower_median_over_the_whole_sequence():
    r = rng(1)
    gt = r.uniform(0.5, 20.0, size=(3, 4, 6))
    gt[0, 0, :3] = 0.0  # missing
    gt[1, 2, 2] = 90.0  # beyond max_depth
    pred = gt * r.uniform(0.3, 0.4) + r.normal(scale=0.2, size=gt.shape)
    pred = np.abs(pred) + 0.05
    mask = (gt > 0) & (gt < 70)
    p, g = pred[mask], gt[mask]
    assert p.size % 2 == 0  # an even count, where the lower median differs from np.median
    lower = np.sort(g)[(g.size - 1) // 2] / np.sort(p)[(p.size - 1) // 2]
    res = D.video_depth_metrics(torch.from_numpy(pred), torch.from_numpy(gt), align="median")
    assert res["scale"] == pytest.approx(lower, rel=1e-12)
    assert res["shift"] == 0.0
    assert res["num_valid"] == p.size
    q = lower * p
    assert res["abs_rel"] == pytest.approx(np.mean(np.abs(q - g) / g), rel=1e-10)
    assert res["sq_rel"] == pytest.approx(np.mean((q - g) ** 2 / g), rel=1e-10)
    assert res["rmse"] == pytest.approx(np.sqrt(np.mean((q - g) ** 2)), rel=1e-10)
    ratio = np.maximum(q / g, g / q)
    for key, thr in (("delta_1.25", 1.25), ("delta_1.25^2", 1.5625), ("delta_1.25^3", 1.953125)):
        assert res[key] == pytest.approx(np.mean(ratio < thr))
    # one scale for all frames: differs from fitting frame 0 alone
    alone = D.video_depth_metrics(pred[:1], gt[:1], align="median")["scale"]
    assert alone != pytest.approx(res["scale"], rel=1e-6)


def test_scale_shift_matches_numpy_lstsq():
    r = rng(2)
    gt = r.uniform(1.0, 30.0, size=(4, 5, 7))
    pred = 0.4 * gt - 0.7 + r.normal(scale=0.5, size=gt.shape)
    valid = r.uniform(size=gt.shape) > 0.2
    res = D.video_depth_metrics(pred, gt, valid, align="scale_shift")
    m = valid & (gt < 70)
    A = np.stack([pred[m], np.ones(m.sum())], axis=1)
    (s, t), *_ = np.linalg.lstsq(A, gt[m], rcond=None)
    assert res["scale"] == pytest.approx(s, rel=1e-10)
    assert res["shift"] == pytest.approx(t, rel=1e-9, abs=1e-9)
    q = s * pred[m] + t
    assert res["rmse"] == pytest.approx(np.sqrt(np.mean((q - gt[m]) ** 2)), rel=1e-9)
    assert D.depth_alignment(pred, gt, valid, align="scale_shift") == pytest.approx((s, t))


def test_scale_irls_is_a_robust_l1_scale():
    r = rng(3)
    pred = r.uniform(1.0, 10.0, size=(2, 6, 8))
    gt = 2.5 * pred
    assert D.depth_alignment(pred, gt, align="scale")[0] == pytest.approx(2.5, rel=1e-9)
    # 15% gross outliers: the L1 scale stays near 2.5; the least-squares one does not
    out = r.uniform(size=gt.shape) < 0.15
    gt_noisy = np.where(out, gt * 3.0, gt * (1 + r.normal(scale=0.01, size=gt.shape)))
    s = D.depth_alignment(pred, gt_noisy, align="scale", max_depth=None)[0]
    assert abs(s - 2.5) < 0.05
    p, g = pred.ravel(), gt_noisy.ravel()
    # the L1 optimum is the p-weighted median of g / p; IRLS gets its objective within 0.1 %
    ratio = g / p
    order = np.argsort(ratio)
    cw = np.cumsum(p[order])
    s_star = ratio[order][np.searchsorted(cw, cw[-1] / 2)]

    def l1(x):
        return np.abs(x * p - g).sum()

    assert l1(s) <= l1(s_star) * 1.001
    # and the ten reweighting steps as the CUT3R code states them, re-done in numpy
    s_np = g.mean() / p.mean()
    for _ in range(10):
        w = 1.0 / (np.abs(s_np * p - g) + 1e-8)
        s_np = np.dot(w * p, g) / np.dot(w * p, p)
    assert s == pytest.approx(max(s_np, 1e-3), rel=1e-10)


def test_metric_alignment_and_post_clip():
    gt = torch.tensor([[[10.0, 20.0], [60.0, 65.0]]], dtype=torch.float64)
    pred = torch.tensor([[[12.0, 18.0], [75.0, 66.0]]], dtype=torch.float64)
    res = D.video_depth_metrics(pred, gt, align="metric")
    assert (res["scale"], res["shift"]) == (1.0, 0.0)
    assert res["abs_rel"] == pytest.approx((0.2 + 0.1 + 15 / 60 + 1 / 65) / 4)
    clipped = D.video_depth_metrics(pred, gt, align="metric", post_clip_max=70.0)
    assert clipped["abs_rel"] == pytest.approx((0.2 + 0.1 + 10 / 60 + 1 / 65) / 4)


def test_aggregate_weights_sequences_by_valid_pixels():
    r = rng(4)
    results = []
    for shape in [(1, 3, 3), (2, 5, 4), (3, 2, 2)]:
        gt = r.uniform(1, 10, size=shape)
        pred = gt * r.uniform(0.5, 2) + r.normal(scale=0.3, size=shape) + 0.5
        results.append(D.video_depth_metrics(pred, gt, align="median"))
        assert results[-1]["num_valid"] == int(np.prod(shape))
    agg = D.aggregate(results)
    w = np.array([r_["num_valid"] for r_ in results], dtype=float)
    for key in ("abs_rel", "sq_rel", "rmse", "log_rmse", "delta_1.25", "delta_1.25^3"):
        vals = np.array([r_[key] for r_ in results])
        assert agg[key] == pytest.approx(np.average(vals, weights=w), rel=1e-12)
    assert agg["num_valid"] == 9 + 40 + 12 and agg["num_sequences"] == 3
    hand = D.aggregate(
        [
            {**results[0], "abs_rel": 1.0, "num_valid": 1},
            {**results[1], "abs_rel": 5.0, "num_valid": 3},
        ]
    )
    assert hand["abs_rel"] == pytest.approx(4.0)


def test_depth_input_validation():
    gt = np.ones((2, 3, 4))
    with pytest.raises(ValueError, match="pred"):
        D.video_depth_metrics(np.ones((3, 4)), np.ones((3, 4)))
    with pytest.raises(ValueError, match="gt"):
        D.video_depth_metrics(gt, np.ones((2, 3, 5)))
    with pytest.raises(ValueError, match="valid"):
        D.video_depth_metrics(gt, gt, np.ones((2, 3), dtype=bool))
    with pytest.raises(ValueError, match="no valid pixel"):
        D.video_depth_metrics(gt, np.zeros((2, 3, 4)))
    with pytest.raises(ValueError, match="no valid pixel"):
        D.abs_rel(gt, gt * 100)
    with pytest.raises(ValueError, match="align"):
        D.video_depth_metrics(gt, gt, align="lstsq")
    with pytest.raises(ValueError, match="pred"):
        D.video_depth_metrics(-gt, gt, align="median")
    with pytest.raises(ValueError, match="constant"):
        D.depth_alignment(gt, gt * 2, align="scale_shift")
    with pytest.raises(TypeError, match="pred"):
        D.rmse([1.0], [1.0])
    with pytest.raises(ValueError, match="results"):
        D.aggregate([])
    with pytest.raises(ValueError, match="no valid pixel"):
        D.aggregate([{**D.video_depth_metrics(gt, gt), "num_valid": 0}])


# ====================================================================== trajectory


def test_transform_poses_moves_the_world_rigidly_with_the_cameras():
    c2w = random_trajectory(6, 5)
    s, R, t = 1.7, random_rotation(6), rng(6).normal(size=3)
    out = T.transform_poses(torch.from_numpy(c2w), s, torch.from_numpy(R), torch.from_numpy(t))
    out = out.numpy()
    x_cam = rng(7).normal(size=3)  # a point seen by every camera, in camera coordinates
    for P, Pn in zip(c2w, out, strict=True):
        X = P[:3, :3] @ x_cam + P[:3, 3]
        # the transformed camera sees the transformed point at the same direction, s times as far
        np.testing.assert_allclose(Pn[:3, :3] @ (s * x_cam) + Pn[:3, 3], s * R @ X + t, atol=1e-12)
        np.testing.assert_allclose(Pn[3], [0, 0, 0, 1])
    single = T.transform_poses(c2w[0], s, R, t)
    assert single.shape == (4, 4) and single.dtype == torch.float64
    np.testing.assert_allclose(single.numpy(), out[0], atol=1e-12)
    f32 = T.transform_poses(torch.from_numpy(c2w).float(), s, R, t)
    assert f32.dtype == torch.float32
    with pytest.raises(ValueError, match="s must"):
        T.transform_poses(c2w, -1.0, R, t)
    with pytest.raises(ValueError, match="c2w"):
        T.transform_poses(c2w[:, :3], s, R, t)


def test_sim3_alignment_recovers_a_known_similarity():
    gt = random_trajectory(20, 8)
    s, R, t = 0.37, random_rotation(9), np.array([1.0, -2.0, 0.5])
    # pred lives in another world: gt = s R pred + t, i.e. pred = inverse similarity of gt
    pred = T.transform_poses(gt, 1 / s, R.T, -(R.T @ t) / s).numpy()
    s_hat, R_hat, t_hat = T.align_trajectory(pred, gt)
    assert float(s_hat) == pytest.approx(s, rel=1e-10)
    np.testing.assert_allclose(R_hat.numpy(), R, atol=1e-10)
    np.testing.assert_allclose(t_hat.numpy(), t, atol=1e-10)
    assert T.ate(pred, gt) < 1e-10
    r = T.rpe(pred, gt)
    assert r["trans"] < 1e-10 and r["rot_deg"] < 1e-5 and r["num_pairs"] == 19
    # without the scale the fit cannot be exact; without alignment it is far off
    assert T.ate(pred, gt, align="se3") > 0.1
    assert T.ate(pred, gt, align="none") > T.ate(pred, gt, align="se3")
    # RPE rotation does not depend on the alignment at all
    assert T.rpe(pred, gt, align="none")["rot_deg"] < 1e-5
    m = T.trajectory_metrics(pred, gt)
    assert m["scale"] == pytest.approx(s, rel=1e-10) and m["ate"] < 1e-10


def test_ate_with_known_offsets():
    gt = random_trajectory(10, 10)
    offsets = rng(11).normal(scale=0.05, size=(10, 3))
    pred = gt.copy()
    pred[:, :3, 3] += offsets
    want = math.sqrt(np.mean(np.sum(offsets**2, axis=1)))
    assert T.ate(pred, gt, align="none") == pytest.approx(want, rel=1e-12)
    # aligning can only lower it
    assert T.ate(pred, gt, align="sim3") <= T.ate(pred, gt, align="se3") + 1e-12
    assert T.ate(pred, gt, align="se3") <= want + 1e-12
    # ATE after alignment ignores a global similarity applied to the prediction
    moved = T.transform_poses(pred, 3.0, random_rotation(12), np.array([5.0, 0, 0]))
    assert T.ate(moved, gt) == pytest.approx(T.ate(pred, gt), rel=1e-9)


def test_ate_of_a_static_camera_falls_back_to_the_rigid_fit():
    gt = np.stack([pose(np.eye(3), [1.0, 2.0, 3.0]) for _ in range(6)])  # never moves
    pred = gt.copy()
    jitter = rng(21).normal(scale=0.02, size=(6, 3))
    pred[:, :3, 3] += jitter
    want = math.sqrt(np.mean(np.sum((jitter - jitter.mean(0)) ** 2, axis=1)))
    m = T.trajectory_metrics(pred, gt)
    assert m["scale"] == 1.0
    assert m["ate"] == pytest.approx(want, rel=1e-9)
    assert T.ate(pred, gt, align="sim3") == pytest.approx(T.ate(pred, gt, align="se3"))


def test_rpe_hand_computed():
    gt = np.stack([pose(np.eye(3), [i, 0.0, 0.0]) for i in range(3)])
    pred = gt.copy()
    pred[2, :3, 3] = [2.0, 0.3, 0.0]
    r = T.rpe(pred, gt, align="none")
    assert r["trans"] == pytest.approx(0.3 / math.sqrt(2), rel=1e-12)
    assert r["rot_deg"] == pytest.approx(0.0, abs=1e-12)
    # camera 1 turned by 10 degrees about z, same centre
    pred = gt.copy()
    pred[1, :3, :3] = rot_z(10.0)
    r = T.rpe(pred, gt, align="none")
    assert r["rot_deg"] == pytest.approx(10.0, rel=1e-10)
    # pair (1, 2): the step (1, 0, 0) seen from a camera turned by 10 deg: |R(-10) e_x - e_x|
    assert r["trans"] == pytest.approx(math.sqrt((2 * math.sin(math.radians(5))) ** 2 / 2))
    assert T.rpe(pred, gt, delta=2, align="none")["num_pairs"] == 1


def test_rotation_angle_deg():
    Rs = np.stack([rot_z(a) for a in (0.0, 1e-7, 37.0, 90.0, 179.99, 180.0)])
    want = [0.0, 1e-7, 37.0, 90.0, 179.99, 180.0]
    np.testing.assert_allclose(T.rotation_angle_deg(Rs).numpy(), want, rtol=1e-8, atol=1e-10)
    R = random_rotation(13)
    w, v = np.linalg.eig(R)
    angle = math.degrees(abs(np.angle(w[np.argmax(np.abs(np.imag(w)))])))
    assert float(T.rotation_angle_deg(R)) == pytest.approx(angle, rel=1e-9)


def test_trajectory_input_validation():
    gt = random_trajectory(5, 14)
    with pytest.raises(ValueError, match="pred_c2w"):
        T.ate(gt[:, :3], gt)
    with pytest.raises(ValueError, match="gt_c2w has 4"):
        T.ate(gt, gt[:4])
    with pytest.raises(ValueError, match="at least 3"):
        T.ate(gt[:2], gt[:2])
    assert T.ate(gt[:1], gt[:1], align="none") == 0.0
    with pytest.raises(ValueError, match="at least 6"):
        T.rpe(gt, gt, delta=5)
    with pytest.raises(ValueError, match="delta"):
        T.rpe(gt, gt, delta=0)
    with pytest.raises(ValueError, match="align"):
        T.ate(gt, gt, align="sim(3)")
    bad = gt.copy()
    bad[0, 3, 0] = 1.0
    with pytest.raises(ValueError, match="last row"):
        T.ate(bad, gt)
    bad = gt.copy()
    bad[0, :3, :3] *= 1.1
    with pytest.raises(ValueError, match="orthonormal"):
        T.rpe(gt, bad)
    bad = gt.copy()
    bad[1, 0, 3] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        T.ate(bad, gt)


def test_ate_rpe_agree_with_evo():
    pytest.importorskip("evo")
    from evo import main_ape, main_rpe
    from evo.core.metrics import PoseRelation, Unit
    from evo.core.trajectory import PosePath3D

    gt = random_trajectory(25, 15)
    r = rng(16)
    noisy = []
    for P in gt:  # a small random rotation and a few centimetres of noise on every camera
        q = torch.tensor([1.0, *r.normal(scale=0.02, size=3)])
        Rn = quat_to_rotmat(normalize_quat(q)).numpy() @ P[:3, :3]
        noisy.append(pose(Rn, P[:3, 3] + r.normal(scale=0.05, size=3)))
    pred = T.transform_poses(np.stack(noisy), 0.6, random_rotation(17), r.normal(size=3)).numpy()

    def path(poses):
        return PosePath3D(poses_se3=[p.copy() for p in poses])

    ape = main_ape.ape(
        path(gt), path(pred), PoseRelation.translation_part, align=True, correct_scale=True
    )
    kw = dict(delta=1, delta_unit=Unit.frames, rel_delta_tol=0.01, all_pairs=True)
    rpe_t = main_rpe.rpe(
        path(gt), path(pred), PoseRelation.translation_part, align=True, correct_scale=True, **kw
    )
    rpe_r = main_rpe.rpe(
        path(gt), path(pred), PoseRelation.rotation_angle_deg, align=True, correct_scale=True, **kw
    )
    ours = T.trajectory_metrics(pred, gt)
    assert ours["ate"] == pytest.approx(ape.stats["rmse"], rel=1e-9)
    assert ours["rpe_trans"] == pytest.approx(rpe_t.stats["rmse"], rel=1e-9)
    assert ours["rpe_rot_deg"] == pytest.approx(rpe_r.stats["rmse"], rel=1e-7)
    assert ours["ate"] > 0.01  # not a trivial agreement


# ====================================================================== people: matching


def test_match_people_hand_case_and_radius_edge():
    pred = np.array([[0.0, 0.0], [10.0, 0.0]])
    gt = np.array([[9.0, 0.0], [1.0, 0.0]])
    assert H.match_people(pred, gt, radius=2.0) == [(1, 0), (0, 1)]
    # distance exactly 5 (3-4-5): inside at radius 5, outside just below
    assert H.match_people(np.zeros((1, 2)), np.array([[3.0, 4.0]]), 5.0) == [(0, 0)]
    assert H.match_people(np.zeros((1, 2)), np.array([[3.0, 4.0]]), 4.999) == []
    # two predictions on one ground truth: the nearer wins, the other is left over
    assert H.match_people(np.array([[0.0, 0.0], [0.5, 0.0]]), np.array([[0.4, 0.0]]), 3.0) == [
        (1, 0)
    ]
    assert H.match_people(np.zeros((0, 2)), gt, 2.0) == []
    assert H.match_people(pred, np.zeros((0,)), 2.0) == []
    for bad in (0.0, -1.0, float("inf"), "3"):
        with pytest.raises(ValueError, match="radius"):
            H.match_people(pred, gt, bad)
    with pytest.raises(ValueError, match="gt_uv"):
        H.match_people(pred, np.zeros((2, 3)), 1.0)


def test_match_people_is_permutation_invariant_and_one_to_one():
    r = rng(18)
    gt = r.uniform(0, 500, size=(12, 2))
    pred = np.concatenate([gt[:9] + r.normal(scale=6.0, size=(9, 2)), r.uniform(0, 500, (4, 2))])
    radius = 20.0
    base = set(H.match_people(pred, gt, radius))
    assert len({i for i, _ in base}) == len(base) == len({j for _, j in base})
    for _ in range(5):
        pp, pg = r.permutation(len(pred)), r.permutation(len(gt))
        got = H.match_people(torch.from_numpy(pred[pp]), torch.from_numpy(gt[pg]), radius)
        assert {(int(pp[i]), int(pg[j])) for i, j in got} == base
    d = np.linalg.norm(pred[:, None] - gt[None], axis=-1)
    assert all(d[i, j] <= radius for i, j in base)


def test_keypoint_box_iou_hand_computed():
    a = np.array([[[0.0, 0.0], [9.0, 9.0]]])  # box 10 x 10 pixels (inclusive)
    b = np.array([[[5.0, 0.0], [14.0, 9.0]], [[20.0, 20.0], [21.0, 30.0]]])
    iou = H.keypoint_box_iou(a, b).numpy()
    np.testing.assert_allclose(iou, [[50.0 / 150.0, 0.0]])


def test_match_people_keypoints_uses_the_spectral_norm():
    gt = np.array([[[0.0, 0.0], [100.0, 100.0]]])
    p1 = gt[0] + np.array([[10.0, 0.0], [10.0, 0.0]])  # spectral 14.1, Frobenius 14.1
    p2 = gt[0] + np.array([[12.0, 0.0], [0.0, 12.0]])  # spectral 12.0, Frobenius 17.0
    assert H.match_people_keypoints(np.stack([p1, p2]), gt) == [(1, 0)]
    # extra predicted joints beyond the ground truth's are ignored
    extra = np.concatenate([np.stack([p1, p2]), np.full((2, 3, 2), 1e4)], axis=1)
    assert H.match_people_keypoints(extra, gt) == [(1, 0)]


def test_match_people_keypoints_reproduces_the_early_stop():
    g0 = [[0.0, 0.0], [0.0, 100.0]]  # a one-pixel-wide box
    g1 = [[500.0, 500.0], [600.0, 600.0]]
    g2 = [[3.0, 0.0], [13.0, 100.0]]
    p0 = [[3.0, 0.0], [3.0, 100.0]]  # error 4.2 to g0 but IoU 0; error 10 to g2, IoU 0.09
    p1 = g1
    gt, pred = np.array([g0, g1, g2]), np.array([p0, p1])
    iou = H.keypoint_box_iou(pred, gt).numpy()
    assert iou[0, 0] == 0.0 and iou[0, 2] == pytest.approx(101 / 1111)
    # (p1, g1) matches; (p0, g0) is rejected for low IoU; 1 match + 1 rejection = 2 predictions,
    # so the loop stops before the acceptable (p0, g2)
    assert H.match_people_keypoints(pred, gt) == [(1, 1)]
    # without g0 the same prediction is matched to g2
    assert H.match_people_keypoints(pred, gt[1:]) == [(1, 0), (0, 1)]
    assert H.match_people_keypoints(np.zeros((0, 2, 2)), gt) == []
    with pytest.raises(ValueError, match="pred_kp"):
        H.match_people_keypoints(np.zeros((2, 1, 2)), gt)


def test_precision_recall_and_detection_metrics():
    assert H.precision_recall_f1(3, 1, 2) == pytest.approx(
        {"precision": 0.75, "recall": 0.6, "f1": 3 / 4.5}
    )
    empty = H.precision_recall_f1(0, 0, 0)
    assert all(math.isnan(v) for v in empty.values())
    with pytest.raises(ValueError, match="fp"):
        H.precision_recall_f1(1, -1, 0)
    pred = [
        np.array([[0.0, 0.0], [50.0, 50.0]]),  # 1 tp, 1 fp
        np.zeros((0, 2)),  # 2 fn
        np.array([[10.0, 10.0]]),  # 1 tp
    ]
    gt = [np.array([[1.0, 1.0]]), np.array([[5.0, 5.0], [9.0, 9.0]]), np.array([[11.0, 10.0]])]
    m = H.detection_metrics(pred, gt, radius=2.0)
    assert (m["tp"], m["fp"], m["fn"]) == (2, 1, 2)
    assert m["precision"] == pytest.approx(2 / 3) and m["recall"] == pytest.approx(0.5)
    # per-frame radius: the last frame's head is now out of reach
    m2 = H.detection_metrics(pred, gt, radius=[2.0, 2.0, 0.5])
    assert (m2["tp"], m2["fp"], m2["fn"]) == (1, 2, 3)
    with pytest.raises(ValueError, match="frames"):
        H.detection_metrics(pred, gt[:2], radius=2.0)
    with pytest.raises(ValueError, match="radius"):
        H.detection_metrics(pred, gt, radius=[1.0])


def test_head_radius():
    assert H.head_radius(300, 400) == pytest.approx(0.05 * 500)
    assert H.head_radius(300, 400, fraction=0.1) == pytest.approx(50.0)
    with pytest.raises(ValueError, match="width"):
        H.head_radius(0, 10)


# ====================================================================== people: 3D errors


def random_bodies(n: int, j: int, seed: int) -> np.ndarray:
    r = rng(seed)
    return r.normal(scale=0.3, size=(n, j, 3)) + r.normal(scale=3.0, size=(n, 1, 3))


def test_mpjpe_hand_computed_and_translation_invariant():
    gt = np.array([[[0.0, 0.0, 0.0], [0.0, 1.0, 0.0]]])
    pred = gt + np.array([2.0, -1.0, 7.0])
    pred[0, 1] += [0.003, 0.004, 0.0]  # 5 mm on joint 1, none on the root
    assert float(H.mpjpe(pred, gt)) == pytest.approx(2.5, rel=1e-9)
    assert float(H.mpjpe(pred, gt, unit_scale=1.0)) == pytest.approx(0.0025, rel=1e-9)
    gt_b, pred_b = random_bodies(4, 24, 19), random_bodies(4, 24, 20)
    base = H.mpjpe(pred_b, gt_b, root=[1, 2], reduction="none")
    shift = rng(21).normal(size=(4, 1, 3))
    moved = H.mpjpe(pred_b + shift, gt_b - 2 * shift, root=[1, 2], reduction="none")
    torch.testing.assert_close(moved, base, rtol=1e-12, atol=1e-9)
    # numpy: root = mean of the hips, mean over joints, mean over people
    rp = pred_b[:, [1, 2]].mean(1, keepdims=True)
    rg = gt_b[:, [1, 2]].mean(1, keepdims=True)
    per = np.linalg.norm((pred_b - rp) - (gt_b - rg), axis=-1).mean(1) * 1000
    np.testing.assert_allclose(base.numpy(), per, rtol=1e-12)
    assert float(H.mpjpe(pred_b, gt_b, root=[1, 2])) == pytest.approx(per.mean(), rel=1e-12)
    assert float(H.mpjpe(pred_b, gt_b)) != pytest.approx(per.mean(), rel=1e-6)  # root matters


def test_pve_aligns_by_the_given_roots():
    gt_v, pred_v = random_bodies(3, 50, 22), random_bodies(3, 50, 23)
    rg, rp = rng(24).normal(size=(3, 3)), rng(25).normal(size=(3, 3))
    got = H.pve(pred_v, gt_v, rp, rg, reduction="none").numpy()
    want = np.linalg.norm((pred_v - rp[:, None]) - (gt_v - rg[:, None]), axis=-1).mean(1) * 1000
    np.testing.assert_allclose(got, want, rtol=1e-12)
    t = rng(26).normal(size=(3, 3))
    moved = H.pve(pred_v + t[:, None], gt_v, rp + t, rg, reduction="none").numpy()
    np.testing.assert_allclose(moved, want, rtol=1e-10)
    with pytest.raises(ValueError, match="root_gt"):
        H.pve(pred_v, gt_v, rp, rg[:2])


def procrustes_numpy(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Least-squares s, R, t with a det +1 R, by orthogonal Procrustes; returns s R a + t."""
    a0, b0 = a - a.mean(0), b - b.mean(0)
    u, sig, vt = np.linalg.svd(a0.T @ b0)  # maximise trace(R a0^T b0)
    flip = np.diag([1.0, 1.0, np.sign(np.linalg.det(vt.T @ u.T))])
    R = vt.T @ flip @ u.T
    s = np.trace(np.diag(sig) @ flip) / np.sum(a0**2)
    return s * a0 @ R.T + b.mean(0)


def test_pa_mpjpe():
    gt = random_bodies(3, 17, 27)
    copies = np.stack(
        [0.8 * gt[k] @ random_rotation(28 + k).T + rng(40 + k).normal(size=3) for k in range(3)]
    )
    assert float(H.pa_mpjpe(copies, gt)) < 1e-9
    assert float(H.pa_pve(copies, gt)) < 1e-9
    assert float(H.mpjpe(copies, gt)) > 10.0
    noisy = copies + rng(29).normal(scale=0.02, size=copies.shape)
    got = H.pa_mpjpe(noisy, gt, reduction="none").numpy()
    want = [
        np.linalg.norm(procrustes_numpy(noisy[k], gt[k]) - gt[k], axis=-1).mean() * 1000
        for k in range(3)
    ]
    np.testing.assert_allclose(got, want, rtol=1e-9)
    assert float(H.pa_mpjpe(noisy, gt)) <= float(H.mpjpe(noisy, gt)) + 1e-9
    with pytest.raises(ValueError, match=">= 3 points"):
        H.pa_mpjpe(gt[:, :2], gt[:, :2])


def test_body_error_validation():
    a = random_bodies(2, 5, 30)
    with pytest.raises(ValueError, match="gt_joints"):
        H.mpjpe(a, a[:1])
    with pytest.raises(ValueError, match="pred_joints"):
        H.mpjpe(a[0], a[0])
    with pytest.raises(ValueError, match="root"):
        H.mpjpe(a, a, root=7)
    with pytest.raises(ValueError, match="reduction"):
        H.mpjpe(a, a, reduction="sum")
    bad = a.copy()
    bad[0, 0, 0] = np.inf
    with pytest.raises(ValueError, match="non-finite"):
        H.pa_mpjpe(bad, a)


def test_package_exports():
    import gush3r.eval as E

    for name in ("video_depth_metrics", "aggregate_video_depth", "ate", "rpe", "match_people"):
        assert callable(getattr(E, name))


def test_input_conversion_names_the_argument():
    from gush3r.eval.inputs import as_float64, as_tensor

    a = np.arange(6, dtype=np.float32).reshape(2, 3)
    t = as_tensor(a, "a")
    assert t.dtype == torch.float32 and np.shares_memory(t.numpy(), a)
    assert as_float64(a, "a").dtype == torch.float64
    with pytest.raises(TypeError, match="pred must be a torch.Tensor or numpy array, got list"):
        as_tensor([1.0], "pred")
    with pytest.raises(ValueError, match="mask must be real-valued"):
        as_float64(torch.ones(2, dtype=torch.bool), "mask")
    with pytest.raises(ValueError, match="gt has non-finite values"):
        as_float64(torch.tensor([1.0, float("nan")]), "gt", finite=True)
    assert torch.isnan(as_float64(torch.tensor([float("nan")]), "gt")).all()

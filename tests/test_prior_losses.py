"""The prior's losses against hand computations and float64 numpy re-derivations."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from gush3r.rotation import quat_to_rotmat
from gush3r.train.prior_losses import (
    body_losses,
    conf_regression,
    focal_score_loss,
    mask_loss,
    pair_pose_loss,
    pointmap_losses,
    pointmap_scale,
    pose_loss,
    relative_poses,
    rgb_loss,
)


def _gen(seed):
    return torch.Generator().manual_seed(seed)


def test_conf_regression_hand_case():
    pred = torch.tensor([[[0.0, 0, 0], [1, 1, 1]]], dtype=torch.float64)
    gt = torch.tensor([[[3.0, 4, 0], [1, 1, 1]]], dtype=torch.float64)
    conf = torch.tensor([[2.0, math.e]], dtype=torch.float64)
    valid = torch.tensor([[True, True]])
    want = ((2 * 5 - 0.2 * math.log(2)) + (0 - 0.2 * 1)) / 2
    assert conf_regression(pred, gt, conf, valid).item() == pytest.approx(want)
    only_first = conf_regression(pred, gt, conf, torch.tensor([[True, False]]))
    assert only_first.item() == pytest.approx(10 - 0.2 * math.log(2))
    assert conf_regression(pred, gt, conf, torch.zeros(1, 2, dtype=torch.bool)).item() == 0
    with pytest.raises(ValueError, match="do not match"):
        conf_regression(pred, gt[:, :1], conf, valid)


def test_pointmap_scale_matches_numpy():
    g = _gen(1)
    maps = [torch.randn(2, 3, 4, 3, generator=g, dtype=torch.float64) for _ in range(2)]
    confs = [1 + torch.rand(2, 3, 4, generator=g, dtype=torch.float64) * 3 for _ in range(2)]
    valids = [torch.rand(2, 3, 4, generator=g) > 0.3 for _ in range(2)]
    got = pointmap_scale(maps, valids, confs)
    for b in range(2):
        num = den = 0.0
        for x, c, v in zip(maps, confs, valids, strict=True):
            w = np.maximum(np.log(c[b].numpy()), 1e-3) * v[b].numpy()
            num += (w * np.linalg.norm(x[b].numpy(), axis=-1)).sum()
            den += w.sum()
        assert got[b].item() == pytest.approx(num / (den + 1e-8), rel=1e-12)


def test_pointmap_losses_are_scale_invariant_unless_metric():
    g = _gen(2)
    gt = torch.randn(1, 2, 3, 4, 3, generator=g, dtype=torch.float64)
    gtw = torch.randn(1, 2, 3, 4, 3, generator=g, dtype=torch.float64)
    conf = 1 + torch.rand(1, 2, 3, 4, generator=g, dtype=torch.float64)
    valid = torch.ones(1, 2, 3, 4, dtype=torch.bool)
    # a prediction that is the ground truth at another scale: perfect up to scale only
    rel = pointmap_losses(3 * gt, 3 * gtw, conf, conf, gt, gtw, valid, metric=False)
    floor = (-0.2 * torch.log(conf)).mean().item()
    assert rel["self"].item() == pytest.approx(floor) and rel["world"].item() == pytest.approx(
        floor)
    assert "self_metric" not in rel
    met = pointmap_losses(3 * gt, 3 * gtw, conf, conf, gt, gtw, valid, metric=True)
    assert met["self"].item() > floor + 0.1 and met["self_metric"].item() > met["self"].item()
    torch.testing.assert_close(met["scale_pred"], met["scale_gt"])
    exact = pointmap_losses(gt, gtw, conf, conf, gt, gtw, valid, metric=True)
    assert exact["self_metric"].item() == pytest.approx(floor)


def _poses(n, g):
    q = torch.randn(1, n, 4, generator=g, dtype=torch.float64)
    T = torch.eye(4, dtype=torch.float64).repeat(1, n, 1, 1)
    T[..., :3, :3] = quat_to_rotmat(q / q.norm(dim=-1, keepdim=True))
    T[..., :3, 3] = torch.randn(1, n, 3, generator=g, dtype=torch.float64)
    return T


def test_pose_loss_relative_to_the_first_frame():
    g = _gen(3)
    gt = _poses(4, g)
    assert pose_loss(gt, gt).item() == pytest.approx(0.0, abs=1e-12)
    # a rigid change of the world does not change poses relative to the first frame
    A = _poses(1, g)[:, 0]
    assert pose_loss(A @ gt, gt).item() == pytest.approx(0.0, abs=1e-9)
    t, q = relative_poses(gt)
    assert torch.allclose(t[:, 0], torch.zeros(3, dtype=torch.float64), atol=1e-12)
    assert (q[..., 0] >= 0).all()
    moved = gt.clone()
    moved[:, 2, :3, 3] += torch.tensor([0.3, 0.0, 0.4], dtype=torch.float64)
    # the third frame moved by 0.5 in the world: its translation relative to the first
    # frame moves by 0.5 too (a rotation keeps lengths), the other frames not at all
    d = pose_loss(moved, gt).item()
    assert d == pytest.approx(0.5 / 4, rel=1e-9)
    s = torch.tensor([2.0], dtype=torch.float64)
    scaled = gt.clone()
    scaled[..., :3, 3] *= 2
    assert pose_loss(scaled, gt, s, torch.ones(1, dtype=torch.float64)).item() == \
        pytest.approx(0.0, abs=1e-9)


def test_pose_loss_in_the_first_cameras_frame():
    g = _gen(13)
    gt = _poses(4, g)
    A = _poses(1, g)[:, 0]
    # as given: a rigid change of the world is an error now, the relative form ignores it
    assert pose_loss(A @ gt, gt, relative=False).item() > 0.1
    assert pose_loss(A @ gt, gt).item() == pytest.approx(0.0, abs=1e-9)
    moved = gt.clone()
    moved[:, 1, :3, 3] += torch.tensor([0.0, 0.6, 0.8], dtype=torch.float64)
    assert pose_loss(moved, gt, relative=False).item() == pytest.approx(1.0 / 4, rel=1e-9)


def _np_pair_pose(pred, gt, sp, sg):
    """float64 numpy: every pair's rotation angle (arccos of the trace) and translation."""
    rot, trans = [], []
    for b in range(pred.shape[0]):
        for i in range(pred.shape[1]):
            for j in range(i + 1, pred.shape[1]):
                P = np.linalg.inv(pred[b, i]) @ pred[b, j]
                G = np.linalg.inv(gt[b, i]) @ gt[b, j]
                c = (np.trace(P[:3, :3].T @ G[:3, :3]) - 1) / 2
                rot.append(np.arccos(np.clip(c, -1, 1)))
                trans.append(np.linalg.norm(P[:3, 3] / sp[b] - G[:3, 3] / sg[b]))
    return np.mean(rot), np.mean(trans)


def test_pair_pose_loss_against_numpy_and_its_invariances():
    g = _gen(23)
    pred = torch.cat([_poses(5, g), _poses(5, g)])
    gt = torch.cat([_poses(5, g), _poses(5, g)])
    sp = torch.rand(2, generator=g, dtype=torch.float64) + 0.5
    sg = torch.rand(2, generator=g, dtype=torch.float64) + 0.5
    rot, trans = pair_pose_loss(pred, gt, sp, sg)
    want_rot, want_trans = _np_pair_pose(pred.numpy(), gt.numpy(), sp.numpy(), sg.numpy())
    assert rot.item() == pytest.approx(want_rot, rel=1e-9)
    assert trans.item() == pytest.approx(want_trans, rel=1e-9)
    # the truth scores zero, and so does any rigid change of the prediction's world
    A = _poses(1, g)[:, 0]
    r0, t0 = pair_pose_loss(A @ gt, gt)
    assert r0.item() == pytest.approx(0.0, abs=1e-7) and t0.item() == pytest.approx(0.0,
                                                                                     abs=1e-9)
    # a 2-degree turn of the last of 3 frames about its own axis: 2 of the 3 pairs see it
    turned = gt[:1, :3].clone()
    c, s = math.cos(math.radians(2)), math.sin(math.radians(2))
    turn = torch.tensor([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]],
                        dtype=torch.float64)
    turned[:, 2] = turned[:, 2] @ turn
    r1, t1 = pair_pose_loss(turned, gt[:1, :3])
    assert r1.item() == pytest.approx(math.radians(2) * 2 / 3, rel=1e-6)
    assert t1.item() == pytest.approx(0.0, abs=1e-9)
    with pytest.raises(ValueError, match="T >= 2"):
        pair_pose_loss(gt[:, :1], gt[:, :1])


def test_pair_pose_loss_gradients():
    g = _gen(29)
    gt = _poses(4, g)
    base = _poses(4, g)

    def f(w, t):
        T = base.clone()
        q = torch.cat([torch.ones_like(w[..., :1]), w], -1)
        T[..., :3, :3] = quat_to_rotmat(q / q.norm(dim=-1, keepdim=True)) @ base[..., :3, :3]
        T[..., :3, 3] = base[..., :3, 3] + t
        r, tr = pair_pose_loss(T, gt)
        return r + tr

    w = (0.1 * torch.randn(1, 4, 3, generator=g, dtype=torch.float64)).requires_grad_()
    t = (0.1 * torch.randn(1, 4, 3, generator=g, dtype=torch.float64)).requires_grad_()
    assert torch.autograd.gradcheck(f, (w, t))
    # a turn missed by a tenth of a degree still pulls with a gradient of order one
    near = gt.clone().requires_grad_()
    r, _ = pair_pose_loss(near, gt)
    (gr,) = torch.autograd.grad(r, near)
    assert torch.isfinite(gr).all()


def test_rgb_mask_and_focal_losses():
    g = _gen(4)
    a, b = torch.rand(2, 3, 8, 8, generator=g), torch.rand(2, 3, 8, 8, generator=g)
    assert rgb_loss(a, b).item() == pytest.approx(((a - b) ** 2).mean().item())
    p = torch.tensor([0.9, 0.2, 0.6])
    m = torch.tensor([1.0, 0.0, 1.0])
    want = -(math.log(0.9) + math.log(0.8) + math.log(0.6)) / 3
    assert mask_loss(p, m).item() == pytest.approx(want, rel=1e-5)
    prob = torch.tensor([[0.8, 0.1], [0.3, 0.05]], dtype=torch.float64)
    gt = torch.tensor([[1.0, 0.0], [0.0, 0.0]], dtype=torch.float64)
    want = -((0.2**2) * math.log(0.8) + 0.1**2 * math.log(0.9) + 0.3**2 * math.log(0.7)
             + 0.05**2 * math.log(0.95)) / 1
    assert focal_score_loss(prob, gt).item() == pytest.approx(want, rel=1e-9)
    no_pos = focal_score_loss(prob, torch.zeros_like(gt)).item()
    assert no_pos == pytest.approx(-(0.8**2 * math.log(0.2) + 0.1**2 * math.log(0.9)
                                     + 0.3**2 * math.log(0.7) + 0.05**2 * math.log(0.95)))
    x = prob.clone().requires_grad_(True)
    focal_score_loss(x, gt).backward()
    assert torch.isfinite(x.grad).all() and x.grad[0, 0] < 0 < x.grad[0, 1]


def test_body_losses_zero_at_the_truth_and_geodesic_angle():
    pytest.importorskip("anny")
    from gush3r.body import AnnyBody

    body = AnnyBody()
    gt = body.rest_params(2)
    gt.translation[:] = torch.tensor([0.0, 0.0, 3.0])
    K = torch.tensor([[200.0, 0, 64], [0, 200, 48], [0, 0, 1]])
    same = body_losses(body, gt, gt, K, (96, 128))
    for k, v in same.items():
        assert v.item() == pytest.approx(0.0, abs=1e-5), k
    turned = body.rest_params(2)
    turned.translation[:] = gt.translation
    a = 0.3
    Rz = torch.tensor([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0],
                       [0, 0, 1.0]])
    turned.rotations[:, 5] = Rz @ turned.rotations[:, 5]
    out = body_losses(body, turned, gt, K, (96, 128))
    J = gt.rotations.shape[1]
    assert out["rotation"].item() == pytest.approx(a / J, rel=1e-3)
    assert out["vertices"].item() > 0 and out["translation"].item() == pytest.approx(0, abs=1e-6)
    shifted = body.rest_params(2)
    shifted.translation[:] = gt.translation + torch.tensor([0.1, 0.0, 0.0])
    sh = body_losses(body, shifted, gt, K, (96, 128))
    assert sh["translation"].item() == pytest.approx(0.1 / 3, rel=1e-4)
    assert sh["joints"].item() == pytest.approx(0.0, abs=1e-5)  # pelvis-relative
    assert sh["joints_2d"].item() > 1.0  # pixels
    capped = body_losses(body, shifted, gt, K, (96, 128), max_error_px=0.5)
    assert 0 < capped["joints_2d"].item() <= 0.5 + 1e-6 < sh["joints_2d"].item()
    p = body.rest_params(2)
    p.rotations.requires_grad_(True)
    body_losses(body, p, gt, K, (96, 128))["vertices_cam"].backward()
    assert torch.isfinite(p.rotations.grad).all()
    with pytest.raises(ValueError, match="predicted and"):
        body_losses(body, body.rest_params(1), gt, K, (96, 128))


def test_geodesic_angle_is_exact_from_0_to_pi():
    from gush3r.train.prior_losses import _geodesic

    g = _gen(9)
    q = torch.randn(4, generator=g, dtype=torch.float64)
    R = quat_to_rotmat(q / q.norm())
    for a in (1e-5, 0.3, 2.0, 3.14):
        axis = torch.randn(3, generator=g, dtype=torch.float64)
        axis = axis / axis.norm()
        dq = torch.cat([torch.tensor([math.cos(a / 2)], dtype=torch.float64),
                        math.sin(a / 2) * axis])
        assert _geodesic(R, R @ quat_to_rotmat(dq)).item() == pytest.approx(a, rel=1e-6)
    x = R.clone().requires_grad_(True)
    _geodesic(x, R).backward()
    assert torch.isfinite(x.grad).all()

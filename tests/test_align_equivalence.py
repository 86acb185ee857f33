"""Temporary: the camera and trajectory alignments through ``umeyama_sim3`` give the results
of their former own fits (frozen copies below) on seeded random trajectories."""

from __future__ import annotations

import pytest
import torch

from gush3r.camera import umeyama_sim3
from gush3r.eval.nvs import align_cameras
from gush3r.eval.trajectory import _aligned, _pair, transform_poses
from gush3r.rotation import quat_to_rotmat


def _old_align_cameras(pred_c2w, gt_c2w, min_spread=0.05):
    P, G = pred_c2w.double().cpu(), gt_c2w.double().cpu()
    M = (G[:, :3, :3] @ P[:, :3, :3].transpose(1, 2)).sum(0)
    U, _, Vh = torch.linalg.svd(M)
    d = torch.sign(torch.linalg.det(U @ Vh))
    R = U @ torch.diag(torch.tensor([1.0, 1.0, float(d)], dtype=torch.float64)) @ Vh
    cp, cg = P[:, :3, 3] @ R.T, G[:, :3, 3]
    cp0, cg0 = cp - cp.mean(0), cg - cg.mean(0)
    spread = float((cp0**2).sum())
    gt_rms = float((cg0**2).sum(-1).mean().sqrt())
    s = float((cp0 * cg0).sum()) / spread if gt_rms >= min_spread and spread > 0 else 1.0
    if not s > 0:
        s = 1.0
    t = cg.mean(0) - s * cp.mean(0)
    return s, R, t


def _old_aligned(pred_c2w, gt_c2w, align, min_frames):
    P, Q = _pair(pred_c2w, gt_c2w, max(min_frames, 3 if align != "none" else 1))
    scale = 1.0
    if align != "none":
        s, R, t = umeyama_sim3(P[:, :3, 3], Q[:, :3, 3], with_scale=align == "sim3")
        if align == "sim3" and not float(s) > 1e-9:
            s, R, t = umeyama_sim3(P[:, :3, 3], Q[:, :3, 3], with_scale=False)
        P = transform_poses(P, s, R, t)
        scale = float(s)
    return P, Q, scale


def _poses(n, g, kind):
    q = torch.randn(n, 4, generator=g, dtype=torch.float64)
    c2w = torch.eye(4, dtype=torch.float64).repeat(n, 1, 1)
    c2w[:, :3, :3] = quat_to_rotmat(q / q.norm(dim=-1, keepdim=True))
    if kind == "random":
        c2w[:, :3, 3] = torch.randn(n, 3, generator=g, dtype=torch.float64)
    elif kind == "line":
        c2w[:, :3, 3] = torch.linspace(0, 2, n, dtype=torch.float64)[:, None] * torch.randn(
            3, generator=g, dtype=torch.float64)
    elif kind == "jitter":
        c2w[:, :3, 3] = 0.01 * torch.randn(n, 3, generator=g, dtype=torch.float64)
    elif kind == "static":
        c2w[:, :3, 3] = torch.randn(3, generator=g, dtype=torch.float64)
    return c2w


def _noisy_similar(pred, g):
    q = torch.randn(4, generator=g, dtype=torch.float64)
    R = quat_to_rotmat(q / q.norm())
    s = float(torch.rand((), generator=g, dtype=torch.float64)) * 3 + 0.2
    t = torch.randn(3, generator=g, dtype=torch.float64)
    gt = pred.clone()
    gt[:, :3, :3] = R @ pred[:, :3, :3]
    gt[:, :3, 3] = s * pred[:, :3, 3] @ R.T + t
    dq = torch.cat([torch.ones(len(pred), 1, dtype=torch.float64),
                    0.1 * torch.randn(len(pred), 3, generator=g, dtype=torch.float64)], -1)
    small = quat_to_rotmat(dq / dq.norm(dim=-1, keepdim=True))
    gt[:, :3, :3] = small @ gt[:, :3, :3]
    gt[:, :3, 3] += 0.05 * torch.randn(len(pred), 3, generator=g, dtype=torch.float64)
    return gt


@pytest.mark.parametrize("seed", range(40))
@pytest.mark.parametrize("kind", ["random", "line", "jitter", "static"])
@pytest.mark.parametrize("n", [1, 2, 3, 5, 16])
def test_align_cameras_matches_its_former_fit(seed, kind, n):
    g = torch.Generator().manual_seed(seed)
    pred = _poses(n, g, kind)
    for gt in (_noisy_similar(pred, g), _poses(n, g, kind)):  # near-similar and unrelated
        s0, R0, t0 = _old_align_cameras(pred, gt)
        s1, R1, t1 = align_cameras(pred, gt)
        torch.testing.assert_close(R1, R0, atol=1e-12, rtol=0)
        if kind == "static" and gt is not None and float(
                (gt[:, :3, 3] - gt[:, :3, 3].mean(0)).square().sum(-1).mean().sqrt()) >= 0.05:
            # a bitwise-still predicted camera against a moving ground truth: both fits take
            # s = (round-off) / (round-off), whatever the rounding of the centres' mean gives
            continue
        assert abs(s1 - s0) <= 1e-12 * max(1.0, abs(s0))
        torch.testing.assert_close(t1, t0, atol=1e-11, rtol=1e-12)


@pytest.mark.parametrize("seed", range(40))
@pytest.mark.parametrize("kind", ["random", "line", "jitter", "static"])
@pytest.mark.parametrize("align", ["sim3", "se3", "none"])
def test_trajectory_alignment_matches_its_former_fit(seed, kind, align):
    g = torch.Generator().manual_seed(seed)
    n = 3 + seed % 7
    pred = _poses(n, g, kind)
    for gt in (_noisy_similar(pred, g), _poses(n, g, "random")):
        if kind == "static" and align != "none":
            continue  # zero variance: umeyama_sim3 raises in both
        P0, Q0, s0 = _old_aligned(pred, gt, align, 2)
        P1, Q1, s1 = _aligned(pred, gt, align, 2)
        assert s1 == s0
        assert torch.equal(P1, P0) and torch.equal(Q1, Q0)

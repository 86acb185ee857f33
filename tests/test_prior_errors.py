"""The simulated prior errors (gush3r.train.prior_errors): each magnitude measured back
against its setting over seeded draws, the blur against a float64 reference, and the
geometry kept consistent (points on their rays, the world pointmap moved by the camera)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from gush3r.train.prior_errors import (
    PriorErrors,
    gaussian_blur_valid,
    simulate_errors,
    smooth_field,
)

H, W = 48, 64


@pytest.fixture(scope="module")
def frame():
    """A prior frame of the tiny prior (random weights), its geometry replaced by a known
    surface, camera, confidence and mask."""
    from gush3r.foundation import Human3R
    from gush3r.foundation.preprocess import prepare_frame

    torch.manual_seed(0)
    model = Human3R.from_preset("tiny").eval()
    rgb = np.random.default_rng(0).uniform(size=(H, W, 3)).astype(np.float32)
    prep = prepare_frame(rgb, W, model.cfg.mhmr_img_res)
    with torch.no_grad():
        pf, _ = model.step(prep, model.init_state())
    h, w = pf.size
    v, u = torch.meshgrid(torch.arange(h) + 0.5, torch.arange(w) + 0.5, indexing="ij")
    z = 2.0 + 0.5 * torch.sin(u / 9) + 0.3 * torch.cos(v / 7)
    X = torch.stack(((u - w / 2) / 50 * z, (v - h / 2) / 50 * z, z), -1)
    c2w = torch.eye(4)
    c2w[:3, 3] = torch.tensor([0.3, -0.1, 0.5])
    gen = torch.Generator().manual_seed(1)
    conf = 1 + torch.rand(h, w, generator=gen) * 3
    mask = torch.zeros(h, w)
    mask[10:30, 20:40] = 1.0
    return dataclasses.replace(pf, pts_self=X[None].float(),
                               pts_world=(X + c2w[:3, 3])[None].float(), c2w=c2w[None],
                               conf_self=conf[None], conf_world=conf[None], human_mask=mask[None])


def _draws(frame, errors, n, seed=0):
    g = torch.Generator().manual_seed(seed)
    return [simulate_errors(frame, errors, g) for _ in range(n)]


def test_no_errors_is_the_truth(frame):
    out = simulate_errors(frame, PriorErrors(), torch.Generator().manual_seed(0))
    for name in ("pts_self", "pts_world", "c2w", "conf_self", "human_mask"):
        torch.testing.assert_close(getattr(out, name), getattr(frame, name), atol=1e-6, rtol=0)


def test_depth_scale_and_warp_match_their_settings(frame):
    z0 = frame.pts_self[0, ..., 2].double()
    outs = _draws(frame, PriorErrors(depth_scale=0.1), 300)
    logs = torch.stack([(o.pts_self[0, ..., 2].double() / z0).log() for o in outs])
    per_frame = logs.mean((1, 2))
    assert float((logs - per_frame[:, None, None]).abs().max()) < 1e-5  # one scale a frame
    assert abs(float(per_frame.std()) - 0.1) < 0.012
    outs = _draws(frame, PriorErrors(depth_warp=0.05, warp_cells=4), 200)
    logs = torch.stack([(o.pts_self[0, ..., 2].double() / z0).log() for o in outs])
    # at the grid's nodes (the corners among them) the warp is the draw itself
    corners = logs[:, [0, 0, -1, -1], [0, -1, 0, -1]]
    assert abs(float(corners.std()) - 0.05) < 0.006
    # and smooth: neighbours differ by a small part of that
    assert float((logs[:, :, 1:] - logs[:, :, :-1]).abs().mean()) < 0.05 / 10
    # points stay on their rays
    o = outs[0]
    X, Y = frame.pts_self[0].double(), o.pts_self[0].double()
    torch.testing.assert_close(Y[..., :2] / Y[..., 2:], X[..., :2] / X[..., 2:], atol=1e-5,
                               rtol=0)


def test_edge_blur_is_a_gaussian_over_valid_pixels():
    rng = np.random.default_rng(2)
    x = rng.normal(size=(20, 24))
    valid = rng.uniform(size=x.shape) > 0.2
    sigma = 1.3
    got = gaussian_blur_valid(torch.from_numpy(x), torch.from_numpy(valid), sigma).numpy()
    r = math.ceil(3 * sigma)
    ref = x.copy()
    for i in range(x.shape[0]):
        for j in range(x.shape[1]):
            if not valid[i, j]:
                continue
            num = den = 0.0
            for di in range(-r, r + 1):
                for dj in range(-r, r + 1):
                    a, b = i + di, j + dj
                    if 0 <= a < x.shape[0] and 0 <= b < x.shape[1] and valid[a, b]:
                        k = math.exp(-0.5 * (di * di + dj * dj) / sigma ** 2)
                        num += k * x[a, b]
                        den += k
            ref[i, j] = num / den
    np.testing.assert_allclose(got, ref, atol=1e-12)
    assert np.array_equal(got[~valid], x[~valid])  # invalid pixels keep their values


def test_camera_jitter_matches_its_setting_and_moves_the_world_points(frame):
    outs = _draws(frame, PriorErrors(camera_rotation=2.0, camera_translation=0.05), 300)
    R0 = frame.c2w[0, :3, :3].double()
    ang, tr = [], []
    med = float(frame.pts_self[0, ..., 2].median())
    for o in outs:
        R = R0.T @ o.c2w[0, :3, :3].double()
        ang.append(math.degrees(math.acos(max(-1.0, min(1.0, (float(R.trace()) - 1) / 2)))))
        tr.append(float((o.c2w[0, :3, 3] - frame.c2w[0, :3, 3]).norm()) / med)
    # a rotation vector N(0, s) per axis: the angle's RMS is s sqrt(3)
    assert abs(math.sqrt(np.mean(np.square(ang)) / 3) - 2.0) < 0.2
    assert abs(math.sqrt(np.mean(np.square(tr)) / 3) - 0.05) < 0.005
    o = outs[0]
    c2w = o.c2w[0].double()
    X = o.pts_self[0].double()
    torch.testing.assert_close(o.pts_world[0].double(), X @ c2w[:3, :3].T + c2w[:3, 3],
                               atol=1e-5, rtol=0)


def test_confidence_and_mask_errors_match_their_settings(frame):
    c0 = frame.conf_self[0].double() - 1
    outs = _draws(frame, PriorErrors(conf_noise=0.3), 20)
    n = torch.stack([((o.conf_self[0].double() - 1) / c0).log() for o in outs])
    assert abs(float(n.std()) - 0.3) < 0.01
    person = frame.human_mask[0] > 0.5
    outs = _draws(frame, PriorErrors(mask_miss=0.3, mask_phantom=0.1), 20)
    for o in outs:
        m = o.human_mask[0] > 0.5
        lost = float((person & ~m).sum()) / float(person.sum())
        added = float((~person & m).sum()) / float((~person).sum())
        assert abs(lost - 0.3) < 0.01 and abs(added - 0.1) < 0.01
    # in blobs, not salt and pepper: most lost pixels have a lost neighbour
    m = outs[0].human_mask[0] > 0.5
    lost = person & ~m
    nb = torch.zeros_like(lost)
    nb[:, 1:] |= lost[:, :-1]
    nb[:, :-1] |= lost[:, 1:]
    assert float((lost & nb).sum()) / float(lost.sum()) > 0.8


def test_levels_scale_and_bad_settings_are_named(frame):
    e = PriorErrors(depth_scale=0.1, mask_miss=0.6, camera_rotation=1.0)
    assert e.scaled(0) == PriorErrors(warp_cells=e.warp_cells)
    two = e.scaled(2)
    assert two.depth_scale == 0.2 and two.camera_rotation == 2.0 and two.mask_miss == 1.0
    with pytest.raises(ValueError, match="depth_warp"):
        PriorErrors(depth_warp=-1)
    with pytest.raises(ValueError, match="mask_miss"):
        PriorErrors(mask_miss=1.5)
    with pytest.raises(ValueError, match="level"):
        e.scaled(-1)
    # the same seed, the same errors
    a = simulate_errors(frame, two, torch.Generator().manual_seed(4))
    b = simulate_errors(frame, two, torch.Generator().manual_seed(4))
    assert torch.equal(a.pts_self, b.pts_self) and torch.equal(a.human_mask, b.human_mask)
    f = smooth_field(H, W, 4, torch.Generator().manual_seed(0))
    assert f.shape == (H, W) and float(f.std()) > 0.3

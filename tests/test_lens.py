"""Lens distortion (gush3r.data.lens) against OpenCV's camera model, and its use in the
prior's training clips: the image, depth, masks and heads move together."""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np
import pytest
import torch
from synth_pairs import two_sequences

from gush3r.data.lens import (
    Lens,
    LensAugment,
    corner_radius,
    distort,
    draw_lens,
    fit_lens,
    lens_warp,
    pixel_rays,
    project,
    undistort,
)
from gush3r.train.prior_data import ClipSpec, PriorClips, clip_targets
from gush3r.train.prior_task import PriorTaskConfig

K = np.array([[180.0, 0.0, 131.0], [0.0, 176.0, 94.0], [0.0, 0.0, 1.0]])
LENSES = [Lens(-0.3, 0.05), Lens(-0.12, -0.01), Lens(0.08, 0.02)]


@pytest.mark.parametrize("lens", LENSES)
def test_projection_matches_opencv(lens):
    rng = np.random.default_rng(11)
    pts = np.concatenate([rng.uniform(-0.7, 0.7, (300, 2)), np.ones((300, 1))], 1) \
        * rng.uniform(0.5, 6.0, (300, 1))
    ref, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), K,
                               np.array([lens.k1, lens.k2, 0.0, 0.0]))
    np.testing.assert_allclose(project(pts, K, lens), ref[:, 0], atol=1e-8)
    # and in polar form: the radius scales, the direction stays
    xy = pts[:, :2] / pts[:, 2:]
    r = np.linalg.norm(xy, axis=1)
    d = distort(xy, lens)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), r * (1 + lens.k1 * r**2
                                                              + lens.k2 * r**4), rtol=1e-12)
    np.testing.assert_allclose(d[:, 0] * xy[:, 1] - d[:, 1] * xy[:, 0], 0.0, atol=1e-12)


@pytest.mark.parametrize("lens", LENSES)
def test_undistort_inverts_distort_and_matches_opencv(lens):
    xy = np.random.default_rng(12).uniform(-0.75, 0.75, (400, 2))
    xd = distort(xy, lens)
    np.testing.assert_allclose(undistort(xd, lens), xy, atol=1e-12)
    uv = np.stack((K[0, 0] * xd[:, 0] + K[0, 2], K[1, 1] * xd[:, 1] + K[1, 2]), -1)
    ref = cv2.undistortPoints(uv[:, None], K, np.array([lens.k1, lens.k2, 0.0, 0.0]),
                              criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200,
                                        1e-14))
    np.testing.assert_allclose(undistort(xd, lens), ref[:, 0], atol=1e-7)
    assert np.array_equal(undistort(xd, Lens()), xd)
    # beyond the fold of a lens (the largest radius it reaches) nothing maps back
    fold = Lens(-0.3, 0.0)  # r (1 - 0.3 r^2) peaks at r = 1.054, radius 0.703
    assert np.isnan(undistort(np.array([[0.75, 0.0]]), fold)).all()
    assert np.isfinite(undistort(np.array([[0.65, 0.0]]), fold)).all()


def test_the_pinhole_warp_is_the_identity():
    w = lens_warp(K, 256, 192, Lens())
    assert np.array_equal(w.K_out, K)
    img = np.random.default_rng(1).uniform(size=(192, 256, 3)).astype(np.float32)
    assert np.array_equal(w.image(img), img)
    ids = np.random.default_rng(2).integers(0, 5, (192, 256))
    assert np.array_equal(w.nearest(ids), ids) and w.nearest(ids).dtype == ids.dtype


@pytest.mark.parametrize("lens", LENSES)
def test_warp_fills_the_frame_from_inside_the_render(lens):
    W, H = 256, 192
    w = lens_warp(K, W, H, lens)
    assert w.map_x.min() >= -1e-3 and w.map_x.max() <= W - 1 + 1e-3  # float32 maps
    assert w.map_y.min() >= -1e-3 and w.map_y.max() <= H - 1 + 1e-3
    # tight: some border pixel reaches the render's edge (the zoom is no larger than needed)
    slack = min(w.map_x.min(), w.map_y.min(), W - 1 - w.map_x.max(), H - 1 - w.map_y.max())
    assert slack < 1e-3
    assert (w.K_out[0, 0] > K[0, 0]) == (lens.k1 < 0)  # barrel zooms in, pincushion out
    # a distorted pixel samples the render where its ray meets it
    rays = pixel_rays(w.K_out, W, H, lens)
    src = np.stack((K[0, 0] * rays[..., 0] + K[0, 2], K[1, 1] * rays[..., 1] + K[1, 2]), -1)
    np.testing.assert_allclose(src[..., 0] - 0.5, w.map_x, atol=1e-3)
    np.testing.assert_allclose(src[..., 1] - 0.5, w.map_y, atol=1e-3)


def test_warped_image_is_the_scene_seen_through_the_lens():
    """A smooth pattern on a plane, rendered as a pinhole and warped, against the same
    pattern evaluated on the distorted pixels' rays (float64)."""
    W, H = 256, 192
    lens = Lens(-0.25, 0.03)

    def pattern(xy):  # the plane z = 2 carries sin patterns in its own coordinates
        p = 2.0 * xy
        return np.stack((0.5 + 0.4 * np.sin(3 * p[..., 0]), 0.5 + 0.4 * np.cos(2 * p[..., 1]),
                         0.5 + 0.3 * np.sin(p[..., 0] + p[..., 1])), -1)

    pin = pattern(pixel_rays(K, W, H, Lens()))
    w = lens_warp(K, W, H, lens)
    truth = pattern(pixel_rays(w.K_out, W, H, lens))
    out = w.image(pin.astype(np.float32))
    assert np.abs(out - truth).max() < 2e-3
    assert np.abs(pin - truth).mean() > 0.02  # the lens did move the pixels


def test_fit_lens_and_refusals():
    r = corner_radius(K, 256, 192)
    assert r == pytest.approx(np.hypot(131 / 180, 98 / 176))
    strong = Lens(-0.9, 0.0)
    assert not strong.monotonic_to(r)
    with pytest.raises(ValueError, match="not monotonic"):
        lens_warp(K, 256, 192, strong)
    fitted = fit_lens(strong, r)
    # -0.45 still folds before the corner (1 + 3 k1 r^2 < 0.05 there), -0.225 does not
    assert fitted.monotonic_to(r) and fitted.k1 == pytest.approx(-0.225)
    assert fit_lens(LENSES[0], r) == LENSES[0]
    with pytest.raises(ValueError, match="k1"):
        LensAugment(k1=(0.1, -0.1))
    with pytest.raises(ValueError, match="strength"):
        LensAugment().scaled(1.5)
    assert LensAugment().scaled(0.5).k1 == (-0.15, 0.05)


def test_draw_lens_spans_its_ranges():
    aug = LensAugment(p=0.5)
    lenses = [draw_lens(np.random.default_rng(i), aug) for i in range(400)]
    plain = sum(x.identity for x in lenses)
    assert 150 < plain < 250
    k1 = np.array([x.k1 for x in lenses if not x.identity])
    assert k1.min() >= -0.3 and k1.max() <= 0.1 and k1.min() < -0.25 and k1.max() > 0.05
    assert all(draw_lens(np.random.default_rng(i), LensAugment(p=0.0)).identity
               for i in range(20))


@pytest.fixture(scope="module")
def seq_dir(tmp_path_factory, body):
    return two_sequences(tmp_path_factory.mktemp("lens"), body,
                         (128, 96, 31, 2, "room"), (160, 120, 32, 1, "open"))


SPEC = ClipSpec(length=4, image_size=128)


@pytest.mark.parametrize("lens", [Lens(-0.3, 0.05), Lens(0.08, 0.02)])
def test_distorted_clip_targets_move_with_the_pixels(seq_dir, body, lens):
    from gush3r.data.sequence import Sequence

    seq = Sequence(seq_dir / "a")
    plain = clip_targets(seq, [0, 1, 2, 3], SPEC, body)
    dist = clip_targets(seq, [0, 1, 2, 3], SPEC, body, lens=lens)
    assert dist["img"].shape == plain["img"].shape
    assert not torch.equal(dist["img"], plain["img"])
    assert torch.equal(dist["c2w"], plain["c2w"])
    # barrel zooms in, pincushion out
    assert (dist["K"][0, 0, 0] > plain["K"][0, 0, 0]) == (lens.k1 < 0)
    n_heads = 0
    for t in range(4):
        # each distorted pixel's 3D point lies on the surface the pinhole frame sees there
        v = dist["valid"][t]
        X = dist["pts_self"][t][v].double()
        Kp = plain["K"][t].double()
        uv = X[:, :2] / X[:, 2:] * torch.stack([Kp[0, 0], Kp[1, 1]]) + Kp[:2, 2]
        col = uv[:, 0].floor().long().clamp(0, 127)
        row = uv[:, 1].floor().long().clamp(0, 95)
        z = plain["pts_self"][t][row, col, 2].double()
        rel = ((z - X[:, 2]).abs() / X[:, 2])
        assert float(rel.median()) < 1e-3 and float((rel < 0.02).float().mean()) > 0.9
        # and it projects back through the lens onto its own pixel centre
        Kd = dist["K"][t].numpy()
        back = project(X.numpy(), Kd, lens)
        rows, cols = torch.nonzero(v, as_tuple=True)
        np.testing.assert_allclose(back, np.stack((cols + 0.5, rows + 0.5), -1), atol=1e-4)
        # the world points are the camera points moved by the same camera
        c2w = dist["c2w"][t].double()
        assert torch.allclose(dist["pts_world"][t][v].double(),
                              X @ c2w[:3, :3].T + c2w[:3, 3], atol=1e-4)
        # heads: the same people, their cells where the lens puts their heads
        pd, pp = dist["people"][t], plain["people"][t]
        for i, h in enumerate(pd["head"]):
            assert min(float((h - g).norm()) for g in pp["head"]) < 1e-5
            uvh = project(h[None].double().numpy(), Kd, lens)[0]
            back = (pd["cell"][i].flip(-1) + 0.5 + pd["offset"][i]) * 14 * (128 / 224) \
                - torch.tensor([0.0, 16.0])
            np.testing.assert_allclose(back.numpy(), uvh, atol=1e-3)
            n_heads += 1
    # the barrel lens's zoom pushes this clip's one head (4 px from the top) out of frame
    assert n_heads == (0 if lens.k1 < 0 else 4)


def test_clips_draw_one_lens_each(seq_dir, body):
    spec = replace(SPEC, lens=LensAugment(p=1.0))
    plain = PriorClips(seq_dir, SPEC, body_model=body, seed=3)
    lensed = PriorClips(seq_dir, spec, body_model=body, seed=3)
    assert plain.lens_of(0) is None
    lens = lensed.lens_of(0)
    assert lens == lensed.lens_of(0) and lens != lensed.lens_of(1) and not lens.identity
    a, b = plain[0], lensed[0]
    assert a["source"] == b["source"] and not torch.equal(a["img"], b["img"])
    assert PriorTaskConfig(lens=0.5).lens == 0.5
    with pytest.raises(ValueError, match="lens"):
        PriorTaskConfig(lens=-0.1)

"""The end-of-stream plausibility checks (gush3r.app.plausibility): camera motion, image motion
measured from the frames alone, track lifetimes, and the warnings built on them, on a textured
plane seen by panning, dollying and still cameras (with a person-sized patch walking in front
of a still camera), rendered analytically: fast and seeded."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from gush3r.app import plausibility as P
from gush3r.body.base import BodyParams
from gush3r.camera import Camera
from gush3r.stream import Reconstruction
from gush3r.stream.reconstruction import FrameHuman

W, H = 96, 72
FX = 0.5 * W / math.tan(math.radians(30.0))  # 60 deg horizontal field of view
K = torch.tensor([[FX, 0.0, W / 2], [0.0, FX, H / 2], [0.0, 0.0, 1.0]], dtype=torch.float64)
DEPTH = 2.0  # the plane z = DEPTH in the world (the first camera's frame)


def yaw(deg: float, centre=(0.0, 0.0, 0.0)) -> torch.Tensor:
    a = math.radians(deg)
    T = torch.eye(4, dtype=torch.float64)
    T[:3, :3] = torch.tensor([[math.cos(a), 0, math.sin(a)], [0, 1, 0],
                              [-math.sin(a), 0, math.cos(a)]], dtype=torch.float64)
    T[:3, 3] = torch.tensor(centre, dtype=torch.float64)
    return T


class Texture:
    """A smooth seeded texture: grey 0.5 plus random sinusoids (periods 0.15 to 1 unit)."""

    def __init__(self, seed: int, n: int = 24) -> None:
        g = np.random.default_rng(seed)
        freq = g.uniform(1.0, 6.5, n) * 2 * np.pi
        angle = g.uniform(0, np.pi, n)
        self.k = np.stack([freq * np.cos(angle), freq * np.sin(angle)], -1)
        self.phase = g.uniform(0, 2 * np.pi, n)
        self.amp = g.uniform(0.5, 1.0, n) * 0.35 / np.sqrt(n)

    def __call__(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        arg = x[..., None] * self.k[:, 0] + y[..., None] * self.k[:, 1] + self.phase
        return 0.5 + (self.amp * np.sin(arg)).sum(-1)


def plane_frame(c2w: torch.Tensor, texture: Texture, patch=None) -> np.ndarray:
    """``(H, W, 3)`` float32: the textured plane z = DEPTH seen by camera ``c2w`` (K above);
    ``patch`` = (x0, y0, w, h, texture) pixels of a flat textured rectangle drawn on top (a
    person in front of the camera, its texture moving with it)."""
    u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    d = np.stack([(u - W / 2) / FX, (v - H / 2) / FX, np.ones_like(u)], -1)
    M = c2w.numpy()
    d = d @ M[:3, :3].T
    t = (DEPTH - M[2, 3]) / d[..., 2]
    g = texture(M[0, 3] + t * d[..., 0], M[1, 3] + t * d[..., 1])
    if patch is not None:
        x0, y0, pw, ph, tex = patch
        inside = (u >= x0) & (u < x0 + pw) & (v >= y0) & (v < y0 + ph)
        g = np.where(inside, tex((u - x0) / 40.0, (v - y0) / 40.0), g)
    rgb = np.stack([g, 0.9 * g + 0.05, 0.8 * g + 0.1], -1)
    return np.clip(rgb, 0, 1).astype(np.float32)


def reconstruction(c2ws, humans=None) -> Reconstruction:
    rec = Reconstruction(sh_degree=0)
    for t, c2w in enumerate(c2ws):
        rec.add_frame(Camera(K, c2w, W, H), humans=(humans or {}).get(t, []))
    return rec


N = 16
PAN = [yaw(1.0 * t) for t in range(N)]                            # 1 deg a frame
DOLLY = [yaw(0.0, (0.04 * t, 0.0, 0.01 * t)) for t in range(N)]    # 4 cm a frame sideways
STILL = [torch.eye(4, dtype=torch.float64) for _ in range(N)]


@pytest.fixture(scope="module")
def texture():
    return Texture(seed=3)


@pytest.fixture(scope="module")
def pan_frames(texture):
    return [plane_frame(c, texture) for c in PAN]


@pytest.fixture(scope="module")
def walker_frames(texture):
    """A still camera, a person-sized patch (30% of the width, 80% of the height) walking
    across 3 px a frame."""
    person = Texture(seed=11)
    return [plane_frame(STILL[t], texture, (8 + 3 * t, 8, 0.3 * W, 0.8 * H, person))
            for t in range(N)]


# ------------------------------------------------------------------------------- helpers
def test_camera_motion_and_extent():
    rec = reconstruction([yaw(2.0 * t, (0.1 * t, 0.0, 0.0)) for t in range(6)])
    rot, trans = P.camera_motion(rec, stride=2)
    assert rot.shape == trans.shape == (4,)
    np.testing.assert_allclose(rot, 4.0, atol=1e-6)
    np.testing.assert_allclose(trans, 0.2, atol=1e-9)
    assert P.camera_extent(rec) == pytest.approx((10.0, 0.5))
    assert P.camera_motion(rec, stride=6)[0].size == 0
    flow = P.camera_flow(rec, 2, depth=2.0, width_px=64)
    np.testing.assert_allclose(flow, FX / W * 64 * (math.radians(4.0) + 0.2 / 2.0))
    with pytest.raises(ValueError, match="stride"):
        P.camera_motion(rec, stride=0)


def test_thumbnail_is_grey_area_averaged_and_takes_torch(pan_frames):
    im = pan_frames[0]
    th = P.thumbnail(im)
    assert th.shape == (48, 64) and th.dtype == np.float32
    grey = im @ np.array([0.299, 0.587, 0.114], dtype=np.float32)
    assert th.mean() == pytest.approx(grey.mean(), abs=1e-4)
    np.testing.assert_allclose(P.thumbnail(torch.from_numpy(im)), th)
    np.testing.assert_allclose(P.thumbnail(th), th)  # a thumbnail stays as it is
    with pytest.raises(ValueError, match="RGB"):
        P.thumbnail(np.full((4, 4, 2), 0.5, dtype=np.float32))


def test_image_motion_measures_the_shift_of_the_content(texture):
    x = np.linspace(0, 3, 200)
    big = texture(*np.meshgrid(x, x[:150]))
    frames = [np.repeat(big[20:92, 20 + s:116 + s, None], 3, -1) for s in (0, 3, 6)]
    m = P.image_motion(frames, stride=1)                 # 3 px at 96 -> 2 px at 64
    np.testing.assert_allclose(m, 2.0, atol=0.35)
    assert P.image_motion(frames, stride=2)[0] == pytest.approx(4.0, abs=0.5)
    g = np.random.default_rng(0)
    noisy = [np.clip(frames[0] + g.normal(0, 0.02, frames[0].shape), 0, 1) for _ in range(3)]
    assert np.all(P.image_motion(noisy) == 0.0)          # noise is not motion
    flicker = [frames[0], 0.85 * frames[0] + 0.05]       # exposure is not motion either
    assert P.image_motion(flicker)[0] == 0.0
    flat = [np.full((H, W, 3), 0.4, np.float32) + g.normal(0, 1e-4, (H, W, 3))
            for _ in range(2)]
    assert np.isnan(P.image_motion(flat)[0])            # nothing to measure
    assert np.isnan(P.image_motion(frames, max_pairs=1)[1])


def test_image_motion_ignores_a_person_walking_in_front_of_a_still_camera(walker_frames,
                                                                           pan_frames):
    m = P.image_motion(walker_frames, stride=4)
    assert np.nanmax(m) < 0.5
    assert np.nanmin(P.image_motion(pan_frames, stride=4)) > 2.5  # 4 deg: about 3.9 px


def _body(seed: int) -> BodyParams:
    g = torch.Generator().manual_seed(seed)
    return BodyParams(rotations=torch.eye(3).expand(1, 2, 3, 3).clone(),
                      shape=torch.rand(1, 3, generator=g), expression=torch.zeros(1, 0),
                      translation=torch.randn(1, 3, generator=g), model="anny")


def _people(T: int, lifetimes: dict[int, range]) -> dict[int, list[FrameHuman]]:
    return {t: [FrameHuman(k, _body(10 * k + t)) for k, r in lifetimes.items() if t in r]
            for t in range(T)}


def test_track_lifetimes_and_short_limit():
    rec = reconstruction(STILL[:8], _people(8, {0: range(8), 4: range(2, 5)}))
    assert P.track_lifetimes(rec) == {0: 8, 4: 3}
    assert P.short_track_limit(8) == 3 and P.short_track_limit(120) == 6
    assert P.short_track_limit(2000) == 10


# -------------------------------------------------------------------------------- checks
def test_moving_cameras_that_move_in_the_reconstruction_give_no_warning(pan_frames, texture):
    result = P.check_plausibility(reconstruction(PAN), pan_frames)
    assert result["warnings"] == []
    c = result["cameras"]
    assert c["max_rotation_deg"] == pytest.approx(15.0) and c["pairs_moved"] == c["pairs"] > 0
    assert c["pairs_unexplained"] == 0
    dolly = [plane_frame(c2w, texture) for c2w in DOLLY]
    assert P.check_plausibility(reconstruction(DOLLY), dolly)["warnings"] == []


def test_still_cameras_under_moving_images_are_flagged(pan_frames, texture):
    result = P.check_plausibility(reconstruction(STILL), pan_frames)
    first, hint = result["warnings"]
    assert first.startswith("the cameras turn at most 0.0 deg and move at most 0 cm")
    assert f"over {N} frames" in first and "camera poses are likely wrong" in first
    assert hint == P.REAL_VIDEO_HINT and "huggingface.co/faneggg/human3r" in hint
    assert "--body smplx" in hint and "--decoders" in hint
    assert result["cameras"]["pairs_unexplained"] == result["cameras"]["pairs"]
    json.dumps(result)  # goes into summary.json as it is
    # another model: the same warning, no pointer to other weights
    assert P.plausibility_warnings(reconstruction(STILL), pan_frames,
                                   model_name="human3r_672S.safetensors") == [first]
    # cameras that move a tenth of the way are as wrong
    tenth = [yaw(0.1 * t) for t in range(N)]
    assert len(P.check_plausibility(reconstruction(tenth), pan_frames)["warnings"]) == 2
    dolly = [plane_frame(c2w, texture) for c2w in DOLLY]
    assert len(P.check_plausibility(reconstruction(STILL), dolly)["warnings"]) == 2


def test_a_still_camera_with_a_person_walking_is_not_flagged(walker_frames):
    result = P.check_plausibility(reconstruction(STILL), walker_frames)
    assert result["warnings"] == [] and result["cameras"]["pairs_moved"] == 0


def test_short_tracks_are_flagged(walker_frames):
    T = len(walker_frames)
    rec = reconstruction(STILL, _people(T, {0: range(T), 1: range(3, 5), 2: range(9, 10)}))
    result = P.check_plausibility(rec, walker_frames, model_name="tiny")
    tracks, hint = result["warnings"]
    assert tracks.startswith(f"2 of 3 people tracks are seen in fewer than 3 of {T} frames")
    assert "1 (2), 2 (1)" in tracks and hint == P.REAL_VIDEO_HINT
    assert result["tracks"]["frames_seen"] == {"0": T, "1": 2, "2": 1}
    long = reconstruction(STILL, _people(T, {0: range(T), 1: range(4, T)}))
    assert P.check_plausibility(long, walker_frames)["warnings"] == []
    # one short track among many is a person passing by
    many = {k: range(T) for k in range(4)} | {9: range(2)}
    assert P.check_plausibility(reconstruction(STILL, _people(T, many)),
                                walker_frames)["warnings"] == []


def test_inputs_are_checked_and_small_streams_pass(pan_frames):
    with pytest.raises(ValueError, match="15 images for 16 frames"):
        P.check_plausibility(reconstruction(PAN), pan_frames[:15])
    short = P.check_plausibility(reconstruction(STILL[:2]), pan_frames[:2])
    assert short["warnings"] == [] and short["cameras"]["pairs"] == 1
    assert P.scene_depth(reconstruction(STILL[:2])) is None
    assert P.check_plausibility(reconstruction([]), [])["warnings"] == []

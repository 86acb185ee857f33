"""The camera stage (gush3r.stream.cameras): a prior frame re-expressed under another camera
and depth scale (float64 checks, the people's bodies included), the stage's two sources, and
what a reconstruction records of them."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from gush3r.io.image import load_image
from gush3r.io.state import load_state, save_state
from gush3r.stream.cameras import (
    CameraConfig,
    CameraStage,
    CameraStageState,
    network_gray,
    with_camera,
)
from gush3r.stream.model import ModelSpec, load_model
from gush3r.stream.window_ba import rodrigues


@pytest.fixture(scope="module")
def model():
    return load_model(ModelSpec(cameras="prior"))


@pytest.fixture(scope="module")
def frames(demo_frames):
    return [load_image(p) for p in sorted(demo_frames.iterdir())]


def _c2w(seed: int) -> torch.Tensor:
    rng = np.random.default_rng(seed)
    out = np.eye(4)
    out[:3, :3] = rodrigues(rng.normal(0, 0.4, 3))[0]
    out[:3, 3] = rng.normal(0, 1.0, 3)
    return torch.from_numpy(out)


def test_with_camera_re_expresses_points_and_people(model, frames):
    pf, _ = model.prior.step(frames[0], model.prior.init_state())
    assert len(pf.humans), "the demo's first frame shows people"
    c2w, s = _c2w(1), 1.3
    out = with_camera(pf, c2w, s, {"source": "track"})
    R, t = c2w[:3, :3], c2w[:3, 3]
    ref_self = pf.pts_self.double() * s
    torch.testing.assert_close(out.pts_self.double(), ref_self, rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(out.pts_world.double(), ref_self @ R.T + t, rtol=1e-5,
                               atol=1e-5)
    torch.testing.assert_close(out.c2w[0].double(), c2w, rtol=0, atol=1e-6)
    assert out.camera_info == {"source": "track"}
    # the people: heads scaled with the depth, bodies moved but not resized, world
    # vertices those of their own body parameters under the new camera
    torch.testing.assert_close(out.humans.transl, pf.humans.transl * s)
    bm = model.body_model
    cam = bm(out.humans.body).vertices.double()
    torch.testing.assert_close(out.humans.vertices.double(), cam @ R.T + t, rtol=1e-4,
                               atol=1e-4)
    old = bm(pf.humans.body).vertices.double()
    size = (old.amax(1) - old.amin(1))
    torch.testing.assert_close(cam.amax(1) - cam.amin(1), size, rtol=1e-5, atol=1e-5)
    # the decoders' inputs are untouched
    assert out.image is pf.image and out.image_tokens is pf.image_tokens
    assert out.human_mask is pf.human_mask


def test_with_camera_at_the_priors_own_camera_keeps_the_people(model, frames):
    """The people follow the camera exactly; the world pointmap becomes the camera-frame one
    moved by the camera (the prior's own world head gives another: not a function of
    pts_self and c2w, which is why the stage re-expresses it)."""
    pf, _ = model.prior.step(frames[1], model.prior.init_state())
    c2w = pf.c2w[0].double()
    out = with_camera(pf, c2w, 1.0)
    torch.testing.assert_close(out.humans.vertices, pf.humans.vertices, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(out.humans.body.translation, pf.humans.body.translation)
    assert out.pts_self is pf.pts_self
    ref = pf.pts_self.double() @ c2w[:3, :3].T + c2w[:3, 3]
    torch.testing.assert_close(out.pts_world.double(), ref, rtol=1e-5, atol=1e-5)


def test_prior_source_passes_the_priors_frames_through(model, frames):
    stage = CameraStage(model.prior, CameraConfig("prior"))
    st = stage.init_state()
    inner = model.prior.init_state()
    for im in frames[:3]:
        a, st = stage.step(im, st)
        b, inner = model.prior.step(im, inner)
        assert a.camera_info == {"source": "prior", "model": "prior"}
        torch.testing.assert_close(a.c2w, b.c2w)
        torch.testing.assert_close(a.pts_world, b.pts_world)
    assert st.tracker is None and st.by_source == {"prior": 3}
    assert stage.cfg is model.prior.cfg  # the rest is the wrapped prior's


def test_track_source_anchors_the_first_camera_and_resumes(model, frames, tmp_path):
    stage = CameraStage(model.prior, CameraConfig("track"))
    st = stage.init_state()
    out = []
    for i, im in enumerate(frames):
        pf, st = stage.step(im, st)
        out.append(pf)
        if i == 2:
            save_state(tmp_path / "stage", st)
    assert out[0].camera_info["source"] == "track" and out[0].camera_info["model"] == "first"
    first, _ = model.prior.step(frames[0], model.prior.init_state())
    torch.testing.assert_close(out[0].c2w, first.c2w, atol=1e-6, rtol=0)  # the prior's world
    assert out[0].camera_info["depth_scale"] == 1.0
    assert isinstance(st, CameraStageState) and st.frames == len(frames)
    assert sum(st.by_source.values()) == len(frames)
    summary = st.summary("track")
    assert summary["frames"] == len(frames) and summary["fallback_count"] == len(st.fallbacks)
    # a resumed stage gives the same cameras
    st2 = load_state(tmp_path / "stage")
    for i in range(3, len(frames)):
        pf, st2 = stage.step(frames[i], st2)
        torch.testing.assert_close(pf.c2w, out[i].c2w, atol=1e-9, rtol=0)


def test_network_gray_is_the_rounded_luma():
    rng = np.random.default_rng(20)
    img = torch.from_numpy(rng.uniform(-0.1, 1.1, (1, 3, 7, 9))).float()
    ref = np.clip(img[0].double().numpy(), 0, 1)
    ref = np.floor((0.299 * ref[0] + 0.587 * ref[1] + 0.114 * ref[2]) * 255 + 0.5)
    out = network_gray(img)
    assert out.dtype == np.uint8 and out.shape == (7, 9)
    assert np.abs(out.astype(int) - ref).max() <= 1  # float32 rounding at the half


def test_camera_config_refuses_an_unknown_source():
    with pytest.raises(ValueError, match="cameras must be one of"):
        CameraConfig("colmap")
    with pytest.raises(ValueError, match="cameras must be one of"):
        ModelSpec(cameras="gps")


def test_a_reconstruction_records_each_frames_camera_source(demo_dir):
    from gush3r.stream import Reconstruction

    rec_dir = demo_dir / "reconstruction"
    rec = Reconstruction.load(rec_dir)
    sources = [rec.frame(t).camera_source for t in range(len(rec))]
    assert set(sources) <= {"track", "prior"} and "track" in sources
    cams = json.loads((rec_dir / "cameras.json").read_text())
    assert [f["camera_source"] for f in cams["frames"]] == sources
    summary = json.loads((rec_dir / "summary.json").read_text())
    block = summary["cameras"]
    assert block["source"] == "track"
    assert sum(block["frames_by_source"].values()) == len(rec)
    assert block["fallback_count"] == len(block["fallbacks"]) == sources.count("prior")
    assert block["tracker_ms_per_frame"] > 0

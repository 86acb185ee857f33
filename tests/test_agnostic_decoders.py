"""The prior-agnostic decoder variants (issue [any-prior]): the geometry features against a
float64 numpy reference, decoders that read no token of the prior, their files, and the
refusal of token decoders on a prior of other widths."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch

from gush3r.decoders import (
    HumanDecoderConfig,
    HumanGaussianDecoder,
    SceneDecoderConfig,
    SceneGaussianDecoder,
)
from gush3r.decoders.geometry import CHANNELS, geometry_features
from gush3r.decoders.weights import check_fits_prior, decoder_needs, load_decoders, save_decoders


def _surface(H=24, W=32, seed=0):
    """A smooth random surface seen by a pinhole (float64), its pointmap."""
    rng = np.random.default_rng(seed)
    v, u = np.meshgrid(np.arange(H) + 0.5, np.arange(W) + 0.5, indexing="ij")
    f, cx, cy = 30.0, W / 2, H / 2
    a = rng.normal(size=4)
    z = 2.0 + 0.3 * np.sin(u / 7 + a[0]) + 0.2 * np.cos(v / 5 + a[1]) + 0.01 * a[2] * u
    return np.stack(((u - cx) / f * z, (v - cy) / f * z, z), -1)


def _reference(X, conf, mask):
    """The features by numpy.gradient, every pixel valid."""
    z = X[..., 2]
    logz = np.log(z)
    du = np.gradient(X, axis=1)
    dv = np.gradient(X, axis=0)
    n = np.cross(du, dv)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    n = np.where((n * X).sum(-1, keepdims=True) > 0, -n, n)
    ld = logz - np.median(logz)
    edge = np.minimum(np.hypot(np.gradient(ld, axis=1), np.gradient(ld, axis=0)), 1.0)
    lc = np.log(np.maximum(conf, 1.0))
    lc = lc - np.median(lc)
    return np.stack((ld, n[..., 0], n[..., 1], n[..., 2], edge, lc, mask, np.ones_like(z)))


def test_geometry_features_match_a_float64_reference():
    X = _surface()
    rng = np.random.default_rng(1)
    conf = 1 + rng.exponential(2.0, X.shape[:2])
    mask = rng.uniform(size=X.shape[:2])
    got = geometry_features(torch.from_numpy(X), torch.from_numpy(conf),
                            torch.from_numpy(mask)).numpy()
    assert got.shape == (len(CHANNELS), *X.shape[:2])
    # numpy's median of an even count averages the middle two, torch's takes the lower:
    # compare the channels up to their constant offsets, and those offsets are small
    ref = _reference(X, conf, mask)
    for c in (0, 5):
        d = got[c] - ref[c]
        assert np.ptp(d) < 1e-12 and abs(d.mean()) < 0.05
    np.testing.assert_allclose(np.delete(got, [0, 5], 0), np.delete(ref, [0, 5], 0),
                               atol=1e-12)
    # the normals of a plane are its normal, facing the camera
    H, W = 20, 30
    v, u = np.meshgrid(np.arange(H) + 0.5, np.arange(W) + 0.5, indexing="ij")
    nrm = np.array([0.3, -0.2, -1.0]) / np.linalg.norm([0.3, -0.2, -1.0])
    rays = np.stack(((u - W / 2) / 25, (v - H / 2) / 25, np.ones_like(u)), -1)
    t = -3.0 / (rays @ nrm)  # the plane n . X = -3 (in front: n faces the camera)
    P = rays * t[..., None]
    g = geometry_features(torch.from_numpy(P), torch.ones(H, W, dtype=torch.float64),
                          torch.zeros(H, W, dtype=torch.float64))
    np.testing.assert_allclose(g[1:4].permute(1, 2, 0).numpy(), np.broadcast_to(nrm, P.shape),
                               atol=1e-12)


def test_geometry_features_are_scale_free_and_mark_missing_depth():
    X = torch.from_numpy(_surface(seed=3))
    conf = torch.full(X.shape[:2], 2.0, dtype=torch.float64)
    mask = torch.zeros(X.shape[:2], dtype=torch.float64)
    a = geometry_features(X, conf, mask)
    b = geometry_features(X * 7.5, conf * 3.0, mask)  # another prior's scale and confidence
    torch.testing.assert_close(a, b, atol=1e-12, rtol=0)
    # an occlusion edge: a near patch in front of the surface
    Y = X.clone()
    Y[8:16, 10:20] *= 0.5
    e = geometry_features(Y, conf, mask)[CHANNELS.index("edge")]
    assert float(e[8:16, 9].min()) > 0.3 and float(e[2:5, 2:5].max()) < 0.05
    # missing depth: zeros and valid 0, and the neighbours' normals are not made up
    Y[3, 4] = 0.0
    Y[5, 6, 2] = float("nan")
    g = geometry_features(Y, conf, mask)
    assert g[CHANNELS.index("valid"), 3, 4] == 0 and g[CHANNELS.index("valid"), 5, 6] == 0
    assert torch.isfinite(g).all() and (g[:7, 3, 4] == 0).all()
    assert (g[1:4, 3, 5] == 0).all()  # its central difference would use the missing pixel
    with pytest.raises(ValueError, match="conf must be"):
        geometry_features(X, conf[:-1], mask)
    with pytest.raises(ValueError, match="pts_self must be"):
        geometry_features(X[..., :2], conf, mask)


@pytest.fixture(scope="module")
def frame():
    """One real prior frame of the shipped tiny prior, on a small random image."""
    from gush3r.foundation import Human3R
    from gush3r.foundation.preprocess import prepare_frame

    torch.manual_seed(0)
    model = Human3R.from_pretrained("tiny").eval()
    rgb = np.random.default_rng(0).uniform(size=(96, 128, 3)).astype(np.float32)
    prep = prepare_frame(rgb, 128, model.cfg.mhmr_img_res)
    with torch.no_grad():
        pf, _ = model.step(prep, model.init_state())
    return pf


def _other_tokens(pf):
    """The frame with tokens of other widths and values (another prior's)."""
    g = torch.Generator().manual_seed(5)
    P = pf.image_tokens.shape[1]
    return dataclasses.replace(
        pf, image_tokens=torch.randn(1, P, 40, generator=g),
        hook_layers=[torch.randn(1, P, 24, generator=g) for _ in range(4)],
        human_tokens=torch.randn(1, pf.human_tokens.shape[1], 40, generator=g))


def test_the_geometry_scene_decoder_reads_no_tokens(frame):
    torch.manual_seed(1)
    dec = SceneGaussianDecoder(SceneDecoderConfig.agnostic()).eval()
    assert not hasattr(dec, "dpt") and not dec.cfg.needs_tokens
    with torch.no_grad():
        a = dec(frame)
        b = dec(_other_tokens(frame))
    H, W = frame.size
    assert a.means.shape == (H, W, 3) and a.sh.shape == (H, W, 4, 3)
    torch.testing.assert_close(a.opacities, b.opacities, atol=0, rtol=0)
    torch.testing.assert_close(a.scales, b.scales, atol=0, rtol=0)
    # it does read the geometry: another pointmap gives other Gaussians
    moved = dataclasses.replace(frame, pts_self=frame.pts_self * torch.linspace(
        0.5, 2.0, W)[None, None, :, None])
    with torch.no_grad():
        c = dec(moved)
    assert not torch.allclose(a.scales, c.scales)
    # and it learns: every parameter of its geometry encoder gets a gradient
    dec.train()
    out = dec(frame)
    (out.opacities.mean() + out.scales.mean() + out.sh.mean()).backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0
               for p in dec.geometry.parameters())


def test_the_agnostic_human_decoder_reads_no_tokens():
    torch.manual_seed(2)
    dec = HumanGaussianDecoder(HumanDecoderConfig.agnostic()).eval()
    K, V = 2, 50
    verts = torch.randn(K, V, 3) * 0.3
    img = torch.rand(1, 3, 24, 32)
    uv = torch.rand(K, V, 2) * torch.tensor([32.0, 24.0])
    appearance = dec.observe(img, uv, torch.rand(K, V).round(), None)
    mem = dec.initial_memory(K)
    with torch.no_grad():
        a = dec(torch.randn(1, 10, 96), torch.randn(K, 96), verts, mem, appearance)
        b = dec(None, None, verts, mem, appearance)  # no tokens at all: K from the vertices
    for ga, gb in zip(a.gaussians, b.gaussians, strict=True):
        torch.testing.assert_close(ga.sh, gb.sh, atol=0, rtol=0)
    # what the pixel branch remembers is what it decodes
    other = dec.observe(1 - img, uv, torch.ones(K, V), None)
    with torch.no_grad():
        c = dec(None, None, verts, mem, other)
    assert not torch.allclose(a.gaussians[0].sh, c.gaussians[0].sh)
    with pytest.raises(ValueError, match="cross_attention=False"):
        HumanDecoderConfig(tokens=False, pixels=True)
    with pytest.raises(ValueError, match="token_dim"):
        HumanDecoderConfig()
    with pytest.raises(ValueError, match="token_dims"):
        SceneDecoderConfig()
    with pytest.raises(ValueError, match="inputs must be"):
        SceneDecoderConfig(token_dims=(8, 8, 8, 8), inputs="pixels")


def test_files_say_what_they_need_and_token_decoders_refuse_other_priors(tmp_path):
    from gush3r.foundation.presets import preset

    tiny, big = preset("tiny"), preset("672S")
    sd = SceneGaussianDecoder(SceneDecoderConfig.agnostic())
    hd = HumanGaussianDecoder(HumanDecoderConfig.agnostic())
    path = save_decoders(sd, hd, tmp_path / "any.safetensors")
    sd2, hd2, meta = load_decoders(path)
    assert meta["needs"] == {"variant": "geometry", "tokens": None,
                             "outputs": decoder_needs(sd.cfg, hd.cfg)["outputs"]}
    from safetensors import safe_open

    with safe_open(str(path), framework="pt") as f:
        assert json.loads(f.metadata()["needs"])["variant"] == "geometry"
    for k, v in sd.state_dict().items():
        torch.testing.assert_close(sd2.state_dict()[k], v.half().float())
    for cfg in (tiny, big):
        check_fits_prior(sd2.cfg, hd2.cfg, cfg, str(path))  # any prior
    # the tiny-specific decoders fit tiny and are refused, naming the file and the widths,
    # on a released Human3R's layout
    ts = SceneDecoderConfig.for_foundation(tiny)
    th = HumanDecoderConfig.for_foundation(tiny)
    assert decoder_needs(ts, th)["variant"] == "tokens"
    check_fits_prior(ts, th, tiny, "tiny.safetensors")
    with pytest.raises(ValueError, match=r"tiny\.safetensors: .*hook_layers .*the prior gives "
                                         r"\[1024, 768, 768, 768\].*prior-agnostic"):
        check_fits_prior(ts, th, big, "tiny.safetensors", "prior 672S")
    mixed = decoder_needs(SceneDecoderConfig.agnostic(), th)
    assert mixed["variant"] == "mixed" and set(mixed["tokens"]) == {"image_tokens",
                                                                  "human_tokens"}


def test_reconstruct_runs_with_agnostic_decoders(demo_frames, tmp_path):
    from gush3r.cli import main

    torch.manual_seed(3)
    path = save_decoders(SceneGaussianDecoder(SceneDecoderConfig.agnostic()),
                         HumanGaussianDecoder(HumanDecoderConfig.agnostic()),
                         tmp_path / "any.safetensors",
                         reconstructor={"conf_threshold": 1.0})  # tiny's confidences
    out = tmp_path / "rec"
    assert main(["reconstruct", str(demo_frames), "--out", str(out), "--decoders", str(path),
                 "--max-frames", "3", "--confirm", "1/1", "--no-videos", "--no-images",
                 "--no-progress"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames"] == 3 and summary["scene_gaussians"] > 0
    assert summary["people"]["tracks"] > 0

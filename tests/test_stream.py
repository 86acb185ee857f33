"""GUSH3R core: decoders, the voxel scene map, tracking, the streaming reconstructor."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from gush3r.decoders import (
    GaussianAdapter,
    GaussianRanges,
    HumanDecoderConfig,
    HumanGaussianDecoder,
    SceneDecoderConfig,
    SceneGaussianDecoder,
)
from gush3r.decoders.human import fourier_encode
from gush3r.gaussians import Gaussians
from gush3r.stream import SceneMap, SceneMapConfig, Tracker, TrackerConfig
from gush3r.stream.scene_map import key_centres, voxel_keys
from gush3r.stream.tracking import Observation, hungarian


# -- adapter / decoders -------------------------------------------------------------------------
def test_adapter_ranges():
    ad = GaussianAdapter(1, GaussianRanges(0.5, 2.0, opacity_bias=0.0, sh_rest_scale=0.1))
    g = torch.Generator().manual_seed(0)
    raw = torch.randn(100, ad.channels, generator=g) * 10
    unit = torch.rand(100, generator=g) + 0.1
    op, q, s, sh = ad(raw, unit)
    assert ((op >= 0) & (op <= 1)).all()
    torch.testing.assert_close(q.norm(dim=-1), torch.ones(100))
    ratio = s / unit[:, None]
    assert (ratio >= 0.5 - 1e-6).all() and (ratio <= 2.0 + 1e-6).all()
    assert sh.shape == (100, 4, 3)
    torch.testing.assert_close(sh[:, 0], raw[:, 8:11])
    torch.testing.assert_close(sh[:, 1:], raw[:, 11:].reshape(100, 3, 3) * 0.1)
    zero = ad(torch.zeros(1, ad.channels), 1.0)
    assert zero[1].tolist() == [[1.0, 0.0, 0.0, 0.0]] and math.isclose(zero[0].item(), 0.5)
    with pytest.raises(ValueError, match="raw channels"):
        ad(torch.zeros(1, 3), 1.0)


@pytest.fixture(scope="module")
def tiny():
    from gush3r.foundation import Human3R, StreamConfig

    return Human3R.from_preset("tiny", StreamConfig(image_size=128))


def _frame(seed=0, shape=(96, 128, 3)):
    return np.random.default_rng(seed).integers(0, 256, shape, dtype=np.uint8)


def test_scene_decoder_shapes_and_scale_footprint(tiny):
    prior, _ = tiny.step(_frame())
    torch.manual_seed(0)
    dec = SceneGaussianDecoder(SceneDecoderConfig.for_foundation(tiny.cfg, sh_degree=2))
    with torch.no_grad():
        pix = dec(prior)
    H, W = prior.size
    assert pix.means.shape == (H, W, 3) and pix.quats.shape == (H, W, 4)
    assert pix.sh.shape == (H, W, 9, 3) and pix.opacities.shape == (H, W)
    assert torch.equal(pix.means, prior.pts_world[0])
    foot = prior.pts_self[0, ..., 2].clamp(min=1e-4) / prior.K[0, 0, 0]
    r = pix.scales / foot[..., None]
    lo, hi = dec.cfg.ranges.scale_min, dec.cfg.ranges.scale_max
    assert (r >= lo * (1 - 1e-5)).all() and (r <= hi * (1 + 1e-5)).all()
    g = pix.select(torch.ones(H, W, dtype=torch.bool))
    assert g.num == H * W and g.means.dtype == torch.float32
    # gradients reach the decoder
    pix = dec(prior)
    (pix.opacities.mean() + pix.sh.square().mean()).backward()
    assert dec.head[0].weight.grad.abs().sum() > 0 and dec.dpt.dpt.head[0].weight.grad is not None


def test_the_scene_head_as_a_pixel_mlp_is_its_convolutions(monkeypatch):
    from gush3r.decoders import scene

    torch.manual_seed(4)
    head = torch.nn.Sequential(torch.nn.Conv2d(7, 9, 1), torch.nn.GELU(),
                               torch.nn.Conv2d(9, 5, 1)).double()
    x = torch.randn(1, 7, 13, 11, dtype=torch.float64)
    want = head(x)[0].permute(1, 2, 0).reshape(-1, 5)
    monkeypatch.setattr(scene, "PIXEL_BLOCK", 50)  # 143 pixels: three blocks
    got = scene.pixel_mlp(head, x[0].permute(1, 2, 0).reshape(-1, 7))
    torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-12)
    with pytest.raises(ValueError, match="not per-pixel"):
        scene.pixel_mlp(torch.nn.Sequential(torch.nn.Conv2d(7, 5, 3)), got[:, :7])


def test_hgt_blocks_of_queries_change_nothing(monkeypatch):
    """The HGT's layers run over blocks of vertex queries: the same Gaussians, memory and
    gradients as one block of all of them."""
    from gush3r.decoders import human

    torch.manual_seed(3)
    dec = HumanGaussianDecoder(HumanDecoderConfig(token_dim=32, human_dim=24, dim=32,
                                                  depth=2, heads=4, pixels=False))
    args = (torch.randn(1, 12, 32), torch.randn(2, 24), torch.randn(2, 700, 3),
            dec.initial_memory(2))

    def run(block):
        monkeypatch.setattr(human, "QUERY_BLOCK", block)
        dec.zero_grad()
        out = dec(*args)
        loss = sum((g.sh ** 2).sum() + g.scales.sum() + g.opacities.sum()
                   for g in out.gaussians) + out.memory.square().sum()
        loss.backward()
        return out, {n: p.grad.clone() for n, p in dec.named_parameters()
                     if p.grad is not None}

    (a, ga), (b, gb) = run(128), run(10 ** 9)
    for x, y in zip(a.gaussians, b.gaussians, strict=True):
        for f in ("quats", "scales", "opacities", "sh"):
            torch.testing.assert_close(getattr(x, f), getattr(y, f), rtol=0, atol=1e-6)
    torch.testing.assert_close(a.memory, b.memory, rtol=0, atol=1e-6)
    assert ga.keys() == gb.keys() and len(ga) > 10
    for n in ga:
        torch.testing.assert_close(ga[n], gb[n], rtol=1e-4, atol=1e-5)


def test_human_decoder_outputs_and_memory():
    torch.manual_seed(0)
    cfg = HumanDecoderConfig(token_dim=32, human_dim=24, dim=32, depth=2, heads=4,
                             pixels=False)  # the token path (the pixel branch: test_appearance)
    dec = HumanGaussianDecoder(cfg)
    verts = torch.randn(2, 50, 3)
    out = dec(torch.randn(1, 12, 32), torch.randn(2, 24), verts, dec.initial_memory(2))
    assert len(out.gaussians) == 2 and out.memory.shape == (2, 32)
    for k in range(2):
        assert torch.equal(out.gaussians[k].means, verts[k])
        out.gaussians[k].validate()
    # the memory token changes what the vertices get
    out2 = dec(torch.randn(1, 12, 32), torch.randn(2, 24), verts, out.memory)
    assert not torch.allclose(out2.gaussians[0].sh, out.gaussians[0].sh)
    with pytest.raises(ValueError, match="memory"):
        dec(torch.randn(1, 12, 32), torch.randn(2, 24), verts, torch.zeros(1, 32))
    enc = fourier_encode(torch.tensor([[0.25, 0.0, 1.0]]), 2)
    assert enc.shape == (1, 15)
    want = torch.tensor([math.sin(math.pi / 4), math.sin(math.pi / 2)])
    torch.testing.assert_close(enc[0, 3:5], want)


# -- the voxel map --------------------------------------------------------------------------
def _random_gaussians(n, gen, deg=1, dtype=torch.float64, hemisphere=True):
    means = torch.rand(n, 3, generator=gen, dtype=dtype) * 0.2 - 0.1
    q = torch.randn(n, 4, generator=gen, dtype=dtype)
    if hemisphere:  # rotations within ~30 degrees of the identity: pairwise dots > 0
        q = 0.12 * q + torch.tensor([1.0, 0, 0, 0], dtype=dtype)
    q = q / q.norm(dim=-1, keepdim=True)
    if not hemisphere:
        q = q * torch.where(torch.rand(n, 1, generator=gen, dtype=dtype) < 0.5, -1.0, 1.0)
    return Gaussians(means=means, quats=q,
                     scales=torch.rand(n, 3, generator=gen, dtype=dtype) * 0.02 + 0.001,
                     opacities=torch.rand(n, generator=gen, dtype=dtype),
                     sh=torch.randn(n, (deg + 1) ** 2, 3, generator=gen, dtype=dtype))


def test_voxel_keys_round_trip():
    pts = torch.tensor([[0.01, -0.01, 5.0], [-3.2, 7.7, 0.0]], dtype=torch.float64)
    c = key_centres(voxel_keys(pts, 0.02), 0.02)
    assert ((c - pts).abs() <= 0.01 + 1e-12).all()
    with pytest.raises(ValueError, match="cannot be voxelised"):
        voxel_keys(torch.tensor([[1e9, 0, 0]], dtype=torch.float64), 0.001)


def test_scene_map_matches_brute_force():
    gen = torch.Generator().manual_seed(1)
    vs = 0.05
    m = SceneMap(SceneMapConfig(vs), sh_degree=1, dtype=torch.float64)
    batches = [_random_gaussians(n, gen) for n in (300, 200, 400)]
    confs = [torch.rand(b.num, generator=gen, dtype=torch.float64) * 5 + 1 for b in batches]
    for b, c in zip(batches, confs, strict=True):
        m.merge(b, c)
    allg = Gaussians.cat(batches)
    conf = torch.cat(confs)
    keys = voxel_keys(allg.means, vs)
    out = m.gaussians()
    assert len(m) == len(set(keys.tolist())) == out.num  # each occupied voxel once
    assert torch.equal(m.keys, torch.sort(m.keys).values)
    for j, key in enumerate(m.keys.tolist()):
        idx = (keys == key).nonzero()[:, 0]
        w = conf[idx]
        best = idx[torch.argmax(w)]
        torch.testing.assert_close(out.means[j], allg.means[best], rtol=0, atol=0)
        torch.testing.assert_close(out.opacities[j], (w * allg.opacities[idx]).sum() / w.sum())
        torch.testing.assert_close(out.scales[j], torch.exp(
            (w[:, None] * allg.scales[idx].log()).sum(0) / w.sum()))
        sh = (w[:, None, None] * allg.sh[idx]).sum(0) / w.sum()
        torch.testing.assert_close(out.sh[j], sh)
        assert ((allg.quats[idx] @ allg.quats[idx].T) > 0).all()  # no sign flips needed
        qm = (w[:, None] * allg.quats[idx]).sum(0)
        torch.testing.assert_close(out.quats[j], qm / qm.norm())


def test_scene_map_aligns_quaternion_signs():
    gen = torch.Generator().manual_seed(2)
    m = SceneMap(SceneMapConfig(1.0), sh_degree=0, dtype=torch.float64)
    g = _random_gaussians(50, gen, deg=0, hemisphere=False)
    g.means[:] = 0.5  # all in one voxel
    g.quats[:] = torch.tensor([0.8, 0.6, 0.0, 0.0], dtype=torch.float64) * torch.where(
        torch.arange(50)[:, None] % 2 == 0, 1.0, -1.0).double()
    m.merge(g, torch.ones(50, dtype=torch.float64))
    q = m.gaussians().quats[0]
    assert torch.allclose(q.abs(), torch.tensor([0.8, 0.6, 0.0, 0.0], dtype=torch.float64))
    with pytest.raises(ValueError, match="confidence"):
        m.merge(g, torch.ones(3, dtype=torch.float64))
    with pytest.raises(ValueError, match="SH degree"):
        m.merge(_random_gaussians(2, gen, deg=1), torch.ones(2, dtype=torch.float64))


def test_scene_map_memory_is_bounded_on_a_500_frame_loop(tmp_path):
    """A camera looping through the same room (ground-truth pointmaps, a little depth noise):
    the map stops growing once the room is covered."""
    from gush3r.body import AnnyBody
    from gush3r.data.sequence import Sequence
    from gush3r.data.synth import generate_sequence

    pytest.importorskip("anny")
    path = generate_sequence(tmp_path / "loop", num_frames=100, width=64, height=48, seed=11,
                             people=(1, 1), body=AnnyBody(), scene_kind="room",
                             camera_kind="orbit")
    seq = Sequence(path)
    frames = [seq.frame(i) for i in range(len(seq))]
    order = [i % 100 if (i // 100) % 2 == 0 else 99 - i % 100 for i in range(500)]  # ping-pong
    m = SceneMap(SceneMapConfig(0.05), sh_degree=0)
    gen = torch.Generator().manual_seed(3)
    counts = {}
    for n, i in enumerate(order, 1):
        fr = frames[i]
        H, W = fr.depth.shape
        v, u = torch.meshgrid(torch.arange(H) + 0.5, torch.arange(W) + 0.5, indexing="ij")
        z = fr.depth.double() + 0.002 * torch.randn(H, W, generator=gen, dtype=torch.float64)
        K = fr.K.double()
        pts = torch.stack(((u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z), -1)
        world = pts @ fr.c2w[:3, :3].T.double() + fr.c2w[:3, 3].double()
        keep = fr.depth_valid & (fr.instance_mask == 0)
        P = world[keep].float()
        g = Gaussians(means=P, quats=torch.tensor([[1.0, 0, 0, 0]]).expand(len(P), 4),
                      scales=torch.full((len(P), 3), 0.01), opacities=torch.full((len(P),), 0.9),
                      sh=torch.zeros(len(P), 1, 3))
        m.merge(g, torch.ones(len(P)))
        if n in (100, 500):
            counts[n] = len(m)
    assert counts[500] <= 1.1 * counts[100], counts
    assert m.nbytes() < 200 * counts[500]


# -- tracking -------------------------------------------------------------------------------
def test_hungarian_is_optimal():
    import itertools

    rng = np.random.default_rng(0)
    for n, k in ((3, 3), (4, 2), (2, 5), (5, 5)):
        c = rng.random((n, k))
        pairs = hungarian(c)
        assert len(pairs) == min(n, k)
        got = sum(c[r, j] for r, j in pairs)
        if n <= k:
            perms = itertools.permutations(range(k), n)
            best = min(sum(c[r, p[r]] for r in range(n)) for p in perms)
        else:
            perms = itertools.permutations(range(n), k)
            best = min(sum(c[p[j], j] for j in range(k)) for p in perms)
        assert math.isclose(got, best, rel_tol=1e-12)


def _every_detection():
    from gush3r.stream import ReconstructorConfig

    # random weights detect different spots in every frame: here each is a person at once
    return ReconstructorConfig(tracker=TrackerConfig(confirm_hits=1, confirm_window=1,
                                                     drop_outside=False,
                                                     duplicate_overlap=1.0))


EVERY_DETECTION = _every_detection()


def _obs(x, yaw=0.0, prior_id=None):
    c, s = math.cos(yaw), math.sin(yaw)
    R = torch.tensor([[c, 0, s], [0, 1.0, 0], [-s, 0, c]])
    return Observation(position=torch.tensor([x, 0.0, 3.0]), rotation=R,
                       shape=torch.full((6,), 0.5), prior_id=prior_id)


def test_tracker_reidentifies_a_person_who_was_hidden():
    tr = Tracker(TrackerConfig(use_prior_ids=False, max_missing=10, confirm_hits=1,
                                confirm_window=1))
    mem = lambda k: torch.arange(k * 4, dtype=torch.float32).reshape(k, 4) + 100  # noqa: E731
    assert tr.assign(0, [_obs(0.0), _obs(1.5)], mem) == [0, 1]
    tr.update_memory([0, 1], torch.tensor([[1.0] * 4, [2.0] * 4]))
    assert tr.assign(1, [_obs(1.45), _obs(0.05)], mem) == [1, 0]  # order of detections changed
    for t in range(2, 7):  # person 1 hidden
        assert tr.assign(t, [_obs(0.05 + 0.01 * t)], mem) == [0]
    ids = tr.assign(7, [_obs(0.12), _obs(1.4, yaw=0.3)], mem)
    assert ids == [0, 1]
    torch.testing.assert_close(tr.memory([1]), torch.tensor([[2.0] * 4]))  # memory kept
    # someone far away is a new person, and a track unseen too long is dropped
    assert tr.assign(8, [_obs(5.0)], mem) == [2]
    assert tr.assign(30, [_obs(1.4)], mem) == [3]
    assert 1 not in tr.tracks


def test_tracker_follows_prior_ids():
    tr = Tracker(TrackerConfig(use_prior_ids=True, confirm_hits=1, confirm_window=1))
    mem = lambda k: torch.zeros(k, 2)  # noqa: E731
    assert tr.assign(0, [_obs(0.0, prior_id=7), _obs(1.0, prior_id=3)], mem) == [0, 1]
    # positions swapped beyond the gates, ids follow the prior
    assert tr.assign(1, [_obs(1.0, prior_id=7), _obs(0.0, prior_id=3)], mem) == [0, 1]


# -- the reconstructor ----------------------------------------------------------------------
@pytest.fixture(scope="module")
def synth_seq(tmp_path_factory):
    pytest.importorskip("anny")
    from gush3r.body import AnnyBody
    from gush3r.data.sequence import Sequence
    from gush3r.data.synth import generate_sequence

    body = AnnyBody()
    path = generate_sequence(tmp_path_factory.mktemp("seq") / "s", num_frames=6, width=128,
                             height=96, seed=3, people=(2, 2), body=body)
    return Sequence(path), body


def _reconstructor(tiny, seq, body):
    from gush3r.stream import OraclePrior, StreamingReconstructor

    torch.manual_seed(0)
    sd = SceneGaussianDecoder(SceneDecoderConfig.for_foundation(tiny.cfg))
    hd = HumanGaussianDecoder(HumanDecoderConfig.for_foundation(tiny.cfg))
    return StreamingReconstructor(OraclePrior(seq, tiny, body), sd, hd)


def test_reconstructor_end_to_end(tiny, synth_seq, tmp_path):
    from gush3r.io.ply import load_ply
    from gush3r.stream import Reconstruction

    seq, body = synth_seq
    rec = _reconstructor(tiny, seq, body)
    results = [rec.step(i) for i in range(len(seq))]
    r = results[-1]
    assert r.scene.num == len(rec.reconstruction.scene_map) > 1000
    assert r.track_ids and set(r.humans) == set(r.track_ids)
    for k, tid in enumerate(r.track_ids):
        g = r.humans[tid]
        assert g.num == body.num_vertices
        # each track remembers what the camera saw of it (float16, one row per vertex)
        app = rec.tracker.tracks[tid].appearance
        assert app.dtype == torch.float16
        assert app.shape == (body.num_vertices, rec.human_decoder.cfg.appearance_channels)
        assert 0.05 < float((app[:, 0] > 0).float().mean()) < 0.95  # one side, not all
        # human Gaussian means are the skinned (posed) vertices
        torch.testing.assert_close(g.means, r.prior.humans.vertices[k], atol=2e-4, rtol=0)
    # pixels on people were not merged into the scene
    keep = rec.decoder.scene_keep(r.prior, r.camera)
    assert not (keep & (r.prior.human_mask[0] > 0.5)).any()
    assert r.new_scene_gaussians == int(keep.sum())
    out = rec.render(r.camera)
    assert out.rgb.shape == (96, 128, 3) and out.alpha.mean() > 0.5
    G = r.gaussians()
    G.validate()
    saved = rec.save(tmp_path / "rec")
    assert load_ply(saved / "scene.ply").num == r.scene.num
    for tid in r.humans:
        assert load_ply(saved / "humans" / f"track_{tid}.ply").num == body.num_vertices
    assert not (saved / "humans" / "posed").exists()  # posed PLYs only on request
    assert set(Reconstruction.load(saved).humans_at(5)) == set(r.humans)  # builds its Anny
    loaded = Reconstruction.load(saved, body_model=body)
    torch.testing.assert_close(loaded.scene_gaussians().means, r.scene.means)
    for tid, g in loaded.humans_at(5).items():
        torch.testing.assert_close(g.means, r.humans[tid].means, atol=1e-5, rtol=0)
    # re-posing with other body parameters moves the person
    tid = r.track_ids[0]
    b = rec.reconstruction.frame(5).humans[0].body
    moved = type(b)(b.rotations, b.shape, b.expression, b.translation + 0.5, b.model)
    g2 = rec.humans_at(5, {tid: moved})[tid]
    R = rec.reconstruction.camera(5).c2w[:3, :3].to(g2.means)
    shift = R @ torch.full((3,), 0.5).to(g2.means)
    torch.testing.assert_close(g2.means - rec.humans_at(5)[tid].means,
                               shift.expand_as(g2.means), atol=1e-4, rtol=0)


def test_reconstructor_is_causal(tiny, synth_seq):
    seq, body = synth_seq
    def stream(rec, n):
        out = []
        for i in range(n):
            out.append(rec.step(i))
            assert out[-1].scene.num  # read now: a frame's scene, before the next frame
        return out

    ra = stream(_reconstructor(tiny, seq, body), 3)
    b = _reconstructor(tiny, seq, body)
    rb = stream(b, 5)
    b.step(5)
    with pytest.raises(RuntimeError, match="frame 4: the map has changed"):
        rb[4]._scene()
    for i in range(3):
        assert torch.equal(ra[i].scene.means, rb[i].scene.means)
        assert torch.equal(ra[i].scene.sh, rb[i].scene.sh)
        for tid in ra[i].humans:
            assert torch.equal(ra[i].humans[tid].sh, rb[i].humans[tid].sh)


def test_reconstructor_with_the_foundation_model_directly(tiny, synth_seq):
    from gush3r.foundation import Human3R, StreamConfig
    from gush3r.stream import StreamingReconstructor

    seq, body = synth_seq
    model = Human3R(tiny.cfg, StreamConfig(image_size=128), body_model=body).eval()
    model.load_state_dict(tiny.state_dict())
    torch.manual_seed(0)
    rec = StreamingReconstructor(
        model, SceneGaussianDecoder(SceneDecoderConfig.for_foundation(tiny.cfg)),
        HumanGaussianDecoder(HumanDecoderConfig.for_foundation(tiny.cfg)))
    for i in range(2):
        r = rec.step(seq.read_rgb(i))
    assert set(r.humans) == set(r.track_ids)
    assert all(g.num == body.num_vertices for g in r.humans.values())
    with pytest.raises(ValueError, match="SH degree"):
        StreamingReconstructor(
            model, SceneGaussianDecoder(SceneDecoderConfig.for_foundation(tiny.cfg, sh_degree=0)),
            HumanGaussianDecoder(HumanDecoderConfig.for_foundation(tiny.cfg)))


def test_reconstructor_with_an_smplx_body_head(tmp_path):
    """The human path with the SMPL-X layout (released presets) on a small random model and a
    synthetic SMPL-X file with the real sizes."""
    from synthetic_smpl import write_synthetic_smplx  # benchmarks/, see conftest.py

    from gush3r.body.smplx import SMPLXBody
    from gush3r.foundation import BodyHeadLayout, Human3R, StreamConfig, preset
    from gush3r.stream import StreamingReconstructor

    path = tmp_path / "SMPLX_NEUTRAL.npz"
    write_synthetic_smplx(path, seed=0)
    body = SMPLXBody(path)
    # random weights score every cell near the head prior: keep the few local maxima of any
    cfg = preset("tiny").replace(body=BodyHeadLayout("smplx", 53, 10, 10), det_threshold=0.0,
                                 nms_kernel=7)
    torch.manual_seed(1)
    model = Human3R(cfg, StreamConfig(image_size=128), body_model=body).eval()
    rec = StreamingReconstructor(
        model, SceneGaussianDecoder(SceneDecoderConfig.for_foundation(cfg)),
        HumanGaussianDecoder(HumanDecoderConfig.for_foundation(cfg)), EVERY_DETECTION)
    for seed in range(3):
        r = rec.step(_frame(seed))
        if r.humans:
            break
    else:
        pytest.skip("random weights detected nobody")
    k, tid = 0, r.track_ids[0]
    assert r.humans[tid].num == body.num_vertices
    torch.testing.assert_close(r.humans[tid].means, r.prior.humans.vertices[k], atol=2e-4,
                               rtol=0)


def test_tracker_keeps_prior_identities_apart():
    tr = Tracker(TrackerConfig(use_prior_ids=True, confirm_hits=1, confirm_window=1))
    mem = lambda k: torch.zeros(k, 2)  # noqa: E731
    assert tr.assign(0, [_obs(0.0, prior_id=0), _obs(1.0, prior_id=1)], mem) == [0, 1]
    # person 1 absent; a new prior id close to where person 1 was must not take its track
    assert tr.assign(1, [_obs(0.0, prior_id=0), _obs(1.02, prior_id=7)], mem) == [0, 2]
    assert tr.assign(2, [_obs(1.0, prior_id=1)], mem) == [1]


def test_past_frames_are_posed_on_their_own_bodies(tiny, synth_seq):
    seq, body = synth_seq
    rec = _reconstructor(tiny, seq, body)
    results = [rec.step(i) for i in range(4)]
    for t in (0, 2):
        r = results[t]
        again = rec.humans_at(t)
        for k, tid in enumerate(r.track_ids):
            torch.testing.assert_close(again[tid].means, r.prior.humans.vertices[k], atol=2e-4,
                                       rtol=0)


def test_body_model_given_only_to_the_reconstructor(tiny, synth_seq):
    from gush3r.foundation import Human3R
    from gush3r.stream import StreamingReconstructor

    seq, body = synth_seq
    # random weights score every cell near the head prior: keep the few local maxima of any
    model = Human3R(tiny.cfg.replace(det_threshold=0.0, nms_kernel=7), tiny.stream)
    model.load_state_dict(tiny.state_dict())
    torch.manual_seed(0)
    rec = StreamingReconstructor(
        model, SceneGaussianDecoder(SceneDecoderConfig.for_foundation(tiny.cfg)),
        HumanGaussianDecoder(HumanDecoderConfig.for_foundation(tiny.cfg)), EVERY_DETECTION,
        body_model=body)
    assert model.body_model is None
    for i in range(3):
        r = rec.step(seq.read_rgb(i))
        if r.humans:
            break
    else:
        pytest.skip("random weights detected nobody")
    assert all(g.num == body.num_vertices for g in r.humans.values())


def test_far_points_are_dropped_not_fatal(tiny):
    from gush3r.stream import ReconstructorConfig, StreamingReconstructor

    rec = StreamingReconstructor(
        tiny, SceneGaussianDecoder(SceneDecoderConfig.for_foundation(tiny.cfg)),
        HumanGaussianDecoder(HumanDecoderConfig.for_foundation(tiny.cfg)),
        ReconstructorConfig(voxel_size=1e-6, conf_threshold=1.0))
    prior, _ = tiny.step(_frame(4))
    prior.pts_world[0, 0, 0] = torch.tensor([1e6, 0.0, 0.0])
    keep = rec.decoder.scene_keep(prior, None)
    assert not keep[0, 0] and keep.sum() > 0


def test_vertices_off_the_human_mask_are_not_remembered(tiny, synth_seq):
    """The pixel branch counts a seen vertex by the prior's human mask at its pixel: with an
    empty mask nothing is remembered (the person's colours fall back to grey), with the
    oracle's exact mask about the side the camera sees."""
    from dataclasses import replace

    seq, body = synth_seq
    rec = _reconstructor(tiny, seq, body)
    pf, _ = rec.prior.step(0, rec.prior.init_state())
    assert len(pf.humans)
    with torch.no_grad():
        d = rec.decoder(pf)
        empty = rec.decoder(replace(pf, human_mask=torch.zeros_like(pf.human_mask)))
    assert d.visible.shape == (len(pf.humans), body.num_vertices)
    assert float(d.appearance[..., 0].max()) > 0.5
    assert float(empty.appearance[..., 0].max()) == 0.0
    assert (d.appearance[..., 0] > 0).sum() <= d.visible.sum()


def test_people_appear_once_confirmed_and_tentative_ones_stay_out_of_the_scene(tiny, synth_seq):
    from dataclasses import replace

    from gush3r.stream.tracking import TrackerConfig

    class Detector:  # the oracle's frames as a detector would give them: not trusted
        def __init__(self, oracle):
            self.oracle = oracle

        def __getattr__(self, name):
            return getattr(self.oracle, name)

    seq, body = synth_seq
    rec = _reconstructor(tiny, seq, body)
    assert rec.step(0).track_ids  # the oracle's people are the truth: people at once
    rec.prior = Detector(rec.prior)
    # (the two people stand close: their body boxes overlap, so no duplicate suppression)
    rec.config = replace(rec.config, tracker=TrackerConfig(confirm_hits=2, confirm_window=4,
                                                           duplicate_overlap=1.0))
    rec.reset()
    first = rec.step(0)
    detected = len(first.prior.humans)
    assert detected >= 1
    # the first frame's people are tentative: no id, no Gaussians, nothing recorded
    assert first.track_ids == [] and first.tentative == detected and first.humans == {}
    assert rec.reconstruction.frame(0).humans == [] and not rec.reconstruction.tracks
    # their pixels are kept out of the scene all the same
    keep = rec.decoder.scene_keep(first.prior)
    assert first.new_scene_gaussians == int(keep.sum())
    assert not bool(keep[first.prior.human_mask[0] > 0.5].any())
    second = rec.step(1)
    assert len(second.track_ids) == len(second.prior.humans) and second.tentative == 0
    assert set(second.humans) == set(second.track_ids)
    assert all(rec.tracker.tracks[t].confirmed_at == 1 for t in second.track_ids)

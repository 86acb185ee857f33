"""Unit tests of the foundation model's parts (no reference files needed)."""

from __future__ import annotations

import argparse
import math
import warnings

import numpy as np
import pytest
import torch

from gush3r.foundation import (
    CheckpointError,
    Human3R,
    Human3RConfig,
    Human3RNet,
    StreamConfig,
    load_official,
    prepare_frame,
    preset,
)
from gush3r.foundation.detection import (
    TrackMemory,
    assign_ids,
    head_patch,
    log_optimal_transport,
    mhmr_to_image,
    nms,
)
from gush3r.foundation.focal import estimate_focal, intrinsics
from gush3r.foundation.heads.activations import (
    exp_radial,
    pose_activation,
    pose_to_c2w,
    rot6d_to_matrix,
)
from gush3r.foundation.official import parse_model_string, save_safetensors
from gush3r.foundation.preprocess import mhmr_mask_to_image, pad_to_square
from gush3r.foundation.recurrent import state_positions, ttt3r_gate
from gush3r.foundation.rope import RoPE2D, rope_2d


# -- RoPE ---------------------------------------------------------------------------------------
def _rope_reference(x: torch.Tensor, pos: torch.Tensor, base: float = 100.0) -> torch.Tensor:
    """float64, one pair at a time, straight from the definition."""
    x = x.double()
    B, Hh, N, D = x.shape
    out = x.clone()
    Q = D // 4
    for axis in range(2):
        off = axis * (D // 2)
        for j in range(Q):
            ang = pos[..., axis].double() * base ** (-j / Q)  # (B, N)
            c, s = torch.cos(ang)[:, None], torch.sin(ang)[:, None]
            u, v = x[..., off + j], x[..., off + j + Q]
            out[..., off + j] = u * c - v * s
            out[..., off + j + Q] = v * c + u * s
    return out


def test_rope_matches_definition_including_negative_positions():
    g = torch.Generator().manual_seed(1)
    x = torch.randn(2, 3, 7, 16, generator=g)
    pos = torch.randint(-3, 40, (2, 7, 2), generator=g)
    pos[0, 0] = torch.tensor([-1, -1])
    ours = rope_2d(x.double(), pos)
    torch.testing.assert_close(ours, _rope_reference(x, pos), atol=1e-12, rtol=0)
    assert (rope_2d(x, pos) - _rope_reference(x, pos)).abs().max() < 1e-5


def test_rope_is_relative_and_norm_preserving():
    g = torch.Generator().manual_seed(2)
    q = torch.randn(1, 1, 1, 32, generator=g, dtype=torch.float64)
    k = torch.randn(1, 1, 1, 32, generator=g, dtype=torch.float64)
    dots = []
    for shift in (torch.tensor([0, 0]), torch.tensor([5, -7])):
        pq = (torch.tensor([[[3, 4]]]) + shift)
        pk = (torch.tensor([[[-1, 9]]]) + shift)
        dots.append((rope_2d(q, pq) * rope_2d(k, pk)).sum().item())
    assert math.isclose(dots[0], dots[1], rel_tol=1e-10)
    r = rope_2d(q, torch.tensor([[[11, -2]]]))
    assert math.isclose(r.norm().item(), q.norm().item(), rel_tol=1e-12)


def test_rope_fp16_mode_rounds_like_float16():
    g = torch.Generator().manual_seed(3)
    x = torch.randn(1, 2, 5, 8, generator=g)
    pos = torch.randint(0, 9, (1, 5, 2), generator=g)
    y16 = RoPE2D(fp16=True)(x, pos)
    assert y16.dtype == torch.float32
    assert torch.equal(y16, y16.half().float())  # representable in float16
    assert (y16 - RoPE2D()(x, pos)).abs().max() < 1e-2
    with pytest.raises(ValueError, match="divisible by 4"):
        rope_2d(torch.randn(1, 1, 2, 6), torch.zeros(1, 2, 2, dtype=torch.long))


def test_state_positions_follow_the_official_grid():
    p = state_positions(22, 1)[0]
    assert p[:4].tolist() == [[0, 0], [0, 1], [0, 2], [0, 3]]
    assert p[-2:].tolist() == [[5, 0], [5, 1]]
    assert state_positions(768, 1)[0, 28].tolist() == [1, 0]  # width 27 -> 28 (even)
    assert state_positions(30, 1)[0, 6].tolist() == [1, 0]  # sqrt 5.47 -> 5 -> 6


# -- activations ------------------------------------------------------------------------------
def test_activations():
    g = torch.Generator().manual_seed(4)
    x = torch.randn(50, 3, generator=g, dtype=torch.float64)
    y = exp_radial(x)
    torch.testing.assert_close(y.norm(dim=-1), torch.expm1(x.norm(dim=-1)))
    torch.testing.assert_close(y / y.norm(dim=-1, keepdim=True), x / x.norm(dim=-1, keepdim=True))
    r = rot6d_to_matrix(torch.randn(20, 6, generator=g, dtype=torch.float64))
    eye = torch.eye(3, dtype=torch.float64)
    torch.testing.assert_close(r @ r.transpose(-1, -2), eye.expand(20, 3, 3))
    assert torch.allclose(torch.linalg.det(r), torch.ones(20, dtype=torch.float64))
    # identity 6D -> identity
    ident = rot6d_to_matrix(torch.eye(3)[:, :2].reshape(1, 6))
    torch.testing.assert_close(ident, torch.eye(3)[None])
    raw = torch.randn(10, 7, generator=g, dtype=torch.float64)
    p = pose_activation(raw)
    assert (p[:, 3] >= 0).all()
    assert torch.allclose(p[:, 3:].norm(dim=-1), torch.ones(10, dtype=torch.float64))
    T = pose_to_c2w(p)
    R = T[:, :3, :3]
    torch.testing.assert_close(R @ R.transpose(-1, -2), eye.expand(10, 3, 3))
    # rotation of a quaternion about z by 90 degrees
    q = torch.tensor([[0.0, 0, 0, math.cos(math.pi / 4), 0, 0, math.sin(math.pi / 4)]])
    torch.testing.assert_close(pose_to_c2w(q)[0, :3, :3] @ torch.tensor([1.0, 0, 0]),
                               torch.tensor([0.0, 1, 0]), atol=1e-6, rtol=0)


def test_ttt3r_gate_is_sigmoid_of_the_mean_logit():
    g = torch.Generator().manual_seed(5)
    logits = [torch.randn(1, 2, 4, 9, generator=g) for _ in range(3)]
    gate = ttt3r_gate(logits)
    want = torch.sigmoid(torch.stack(logits).mean(dim=(0, 2, 4)))
    torch.testing.assert_close(gate, want)


# -- human branch -----------------------------------------------------------------------------
def test_nms_keeps_local_maxima_only():
    s = torch.zeros(1, 1, 5, 5)
    s[0, 0, 1, 1], s[0, 0, 1, 2], s[0, 0, 4, 4] = 0.9, 0.5, 0.7
    out = nms(s)
    assert out[0, 0, 1, 1] == 0.9 and out[0, 0, 1, 2] == 0 and out[0, 0, 4, 4] == 0.7


def test_head_mapping_undoes_the_padding():
    # portrait 96x80 image padded into 126: 10.5 px columns on each side at scale 126/96
    uv = torch.tensor([[63.0, 63.0], [0.0, 0.0], [125.9, 125.9]])
    img = mhmr_to_image(uv, 126, 96, 80)
    torch.testing.assert_close(img[0], torch.tensor([63 * 96 / 126 - 8, 63 * 96 / 126]))
    assert img[1].tolist() == [0.0, 0.0] and img[2].tolist() == [79.0, 95.0]  # clamped
    r, c = head_patch(img, 16)
    assert r.tolist() == [3, 0, 5] and c.tolist() == [2, 0, 4]


def test_sinkhorn_marginals_and_tracking():
    g = torch.Generator().manual_seed(6)
    s = torch.randn(1, 3, 4, generator=g)
    la = log_optimal_transport(s, -1.0, 200)
    P = la.exp() / 7  # undo the m+n scaling
    torch.testing.assert_close(P[0, :-1].sum(-1), torch.full((3,), 1 / 7), atol=1e-5, rtol=0)
    torch.testing.assert_close(P[0, :, :-1].sum(0), torch.full((4,), 1 / 7), atol=1e-5, rtol=0)
    tok = torch.randn(1, 3, 16, generator=g) * 3
    ids, mem, la = assign_ids(TrackMemory(), tok)
    assert ids.tolist() == [[0, 1, 2]] and la is None and mem.max_id == 2
    # next frame: persons 2 and 0 seen again (slightly changed) plus a new one
    new = torch.cat((tok[:, 2:3] + 0.01, torch.randn(1, 1, 16, generator=g) * 3, tok[:, 0:1]), 1)
    ids, mem, la = assign_ids(mem, new)
    assert ids.tolist() == [[2, 3, 0]] and mem.max_id == 3
    assert mem.ids.tolist() == [[2, 3, 0, 1]]  # unmatched person 1 kept, after this frame's
    # person 1 comes back alone
    ids, mem, _ = assign_ids(mem, tok[:, 1:2] - 0.02)
    assert ids.tolist() == [[1]]


# -- preprocessing ----------------------------------------------------------------------------
def test_prepare_frame_shapes_and_errors():
    rng = np.random.default_rng(0)
    p = prepare_frame(rng.integers(0, 256, (480, 640, 3), dtype=np.uint8), 512, 896)
    assert p.img.shape == (1, 3, 384, 512) and p.img_mhmr.shape == (1, 3, 896, 896)
    assert p.mhmr_box == (0, 112, 896, 672)
    assert p.img.min() >= -1 and p.img.max() <= 1
    sq = prepare_frame(rng.random((300, 300, 3)), 512, 672)  # square -> 4:3 crop
    assert sq.img.shape == (1, 3, 384, 512)
    assert prepare_frame(rng.random((300, 300, 3)), 224, 112).img.shape == (1, 3, 224, 224)
    with pytest.raises(ValueError, match=r"\(H, W, 3\)"):
        prepare_frame(np.zeros((10, 10)), 512, 896)
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        prepare_frame(np.full((40, 40, 3), 2.0), 512, 896)
    with pytest.raises(ValueError, match="too small"):
        prepare_frame(np.zeros((8, 40, 3), np.uint8), 512, 896)


def test_mask_back_to_image_inverts_the_padding():
    yy, xx = torch.meshgrid(torch.arange(48.0), torch.arange(64.0), indexing="ij")
    img = (torch.sin(xx / 9) * torch.cos(yy / 7))[None, None]  # smooth: survives resizing
    padded, box = pad_to_square(img.expand(1, 3, 48, 64), 128)
    back = mhmr_mask_to_image(padded[:, 0], box, (48, 64))
    assert box == (0, 16, 128, 96)
    assert (back - img[:, 0]).abs().max() < 0.02  # a resize there and back
    assert (padded[0, 0, :16] == -1).all()


# -- focal ------------------------------------------------------------------------------------
def test_focal_recovers_a_pinhole_and_ignores_outliers():
    H, W, f = 48, 64, 57.0
    g = torch.Generator().manual_seed(8)
    z = 1 + 4 * torch.rand(H, W, generator=g, dtype=torch.float64)
    v, u = torch.meshgrid(torch.arange(H) + 0.5, torch.arange(W) + 0.5, indexing="ij")
    x = (u - W / 2) / f * z
    y = (v - H / 2) / f * z
    pts = torch.stack((x, y, z), -1)[None]
    assert abs(estimate_focal(pts).item() - f) < 1e-6
    noisy = pts.clone()
    idx = torch.randperm(H * W, generator=g)[: H * W // 20]
    noisy.view(1, -1, 3)[0, idx, :2] *= 3  # 5% gross outliers
    assert abs(estimate_focal(noisy).item() - f) < 0.5
    K = intrinsics(torch.tensor([f]), H, W)
    assert K[0].tolist() == [[f, 0, 32], [0, f, 24], [0, 0, 1]]


# -- config / presets / checkpoints -----------------------------------------------------------
def test_config_round_trip_and_validation():
    cfg = preset("tiny")
    assert Human3RConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match="divisible"):
        Human3RConfig(enc_dim=100, enc_heads=3)
    with pytest.raises(ValueError, match="unknown Human3R preset"):
        preset("999X")
    with pytest.raises(ValueError, match="unknown Human3RConfig fields"):
        Human3RConfig.from_dict({"nope": 1})
    assert preset("896L").hooks == (0, 6, 9, 12)


def test_released_presets_have_the_official_parameter_counts():
    with torch.device("meta"):
        counts = {n: sum(p.numel() for p in Human3RNet(preset(n)).parameters())
                  for n in ("672S", "896L")}
    # README of the reference data: real parameters (aliases once, buffers excluded)
    assert counts == {"672S": 848_016_494, "896L": 1_167_461_358}


@pytest.fixture(scope="module")
def tiny():
    return Human3R.from_preset("tiny", StreamConfig(image_size=128))


def test_safetensors_round_trip_and_official_pth(tiny, tmp_path):
    st = save_safetensors(tiny, tmp_path / "tiny.safetensors")
    back = load_official(st)
    for (k, a), (k2, b) in zip(tiny.state_dict().items(), back.state_dict().items(), strict=True):
        assert k == k2 and torch.equal(a, b), k
    assert back.cfg == tiny.cfg
    # an official-style .pth: DDP prefix, args namespace with the model string
    ns = argparse.Namespace(model="ARCroco3DStereo(ARCroco3DStereoConfig(enc_embed_dim=96))")
    pth = tmp_path / "x.pth"
    torch.save({"model": {"module." + k: v for k, v in tiny.state_dict().items()}, "args": ns},
               pth)
    with pytest.warns(UserWarning, match="pickle"):
        with pytest.raises(CheckpointError, match="does not match the model layout") as e:
            load_official(pth)
    assert "missing" in str(e.value) and "mis-shaped" in str(e.value)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        m = load_official(pth, preset="tiny")
    assert torch.equal(m.pose_token, tiny.pose_token)


def test_bad_checkpoints_give_clear_errors(tmp_path):
    with pytest.raises(CheckpointError, match="no such checkpoint"):
        load_official(tmp_path / "none.pth")
    trunc = tmp_path / "trunc.pth"
    torch.save({"model": {"a": torch.zeros(1000)}}, trunc)
    trunc.write_bytes(trunc.read_bytes()[:300])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with pytest.raises(CheckpointError, match="truncated"):
            load_official(trunc)
        foreign = tmp_path / "foreign.pth"
        torch.save({"model": {"fc.weight": torch.zeros(2, 2)}}, foreign)
        with pytest.raises(CheckpointError, match="matches no preset"):
            load_official(foreign)
        with pytest.raises(CheckpointError, match="unexpected"):
            load_official(foreign, preset="tiny")
    from safetensors.torch import save_file

    plain = tmp_path / "plain.safetensors"
    save_file({"x": torch.zeros(3)}, plain)
    with pytest.raises(CheckpointError, match="not a gush3r Human3R checkpoint"):
        load_official(plain)
    junk = tmp_path / "junk.safetensors"
    junk.write_bytes(b"\x01\x02")
    with pytest.raises(CheckpointError, match="safetensors"):
        load_official(junk)


def test_parse_model_string_rejects_code():
    with pytest.raises(CheckpointError, match="not a literal"):
        parse_model_string("ARCroco3DStereo(ARCroco3DStereoConfig(state_size=__import__('os')))")
    with pytest.raises(CheckpointError, match="no ARCroco3DStereoConfig"):
        parse_model_string("print(1)")


# -- streaming --------------------------------------------------------------------------------
def _frames(n, seed=0, shape=(96, 128, 3)):
    rng = np.random.default_rng(seed)
    base = rng.integers(0, 256, shape, dtype=np.uint8)
    return [np.roll(base, 3 * i, axis=1) for i in range(n)]


def test_step_outputs_shapes(tiny):
    prior, state = tiny.step(_frames(1)[0])
    H, W = prior.size
    assert (H, W) == (96, 128)
    assert prior.pts_world.shape == (1, H, W, 3) and prior.conf_world.shape == (1, H, W)
    assert prior.image_tokens.shape == (1, 6 * 8, 96) and prior.grid == (6, 8)
    assert [t.shape[-1] for t in prior.hook_layers] == [128, 96, 96, 96]
    assert prior.c2w.shape == (1, 4, 4) and prior.K.shape == (1, 3, 3)
    torch.testing.assert_close(prior.c2w[0, 3], torch.tensor([0.0, 0, 0, 1]))
    assert prior.human_mask.shape == (1, H, W)
    k = len(prior.humans)
    assert prior.humans.rotations.shape == (k, 104, 3, 3) and prior.humans.shape.shape == (k, 6)
    assert prior.humans.track_ids.tolist() == list(range(k))
    assert (prior.conf_world >= 1).all() and prior.rgb.min() >= 0 and prior.rgb.max() <= 1
    assert state.frames == 1 and not state.fresh


def test_streaming_is_causal_and_memory_is_constant(tiny):
    frames = _frames(6)
    s = None
    priors, sizes = [], []
    for f in frames:
        p, s = tiny.step(f, s)
        priors.append(p)
        sizes.append(s.tokens.numel() + s.mem.numel())
    s2 = None
    for i, f in enumerate(frames[:3]):
        p, s2 = tiny.step(f, s2)
        assert torch.equal(p.pts_world, priors[i].pts_world)
        assert torch.equal(p.human_tokens, priors[i].human_tokens)
    assert len(set(sizes)) == 1
    # a different later frame does not change earlier outputs; a different earlier one does
    p_alt, _ = tiny.step(frames[5], s2)
    assert not torch.equal(p_alt.pts_world, priors[3].pts_world)


def test_reset_every_restarts_the_state_and_chains_poses(tiny):
    frames = _frames(5, seed=1)
    model = Human3R(tiny.cfg, StreamConfig(image_size=128, reset_every=2)).eval()
    model.load_state_dict(tiny.state_dict())
    s = None
    out = []
    for f in frames:
        p, s = model.step(f, s)
        out.append(p)
    assert [p.reset_after for p in out] == [False, True, False, True, False]
    # frame 2 comes after a reset: its raw pose is relative to frame 1's, chained by it
    fresh_state = model.init_state()
    p1_alone, st = model.step(frames[1], fresh_state)
    p2_alone, _ = model.step(frames[2], st)
    torch.testing.assert_close(out[2].c2w[0], out[1].c2w[0] @ p2_alone.c2w[0], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(out[2].pts_self, p2_alone.pts_self)


def test_focal_modes(tiny):
    frames = _frames(3, seed=2)
    res = {}
    for mode in ("per_frame", "first", "mean"):
        m = Human3R(tiny.cfg, StreamConfig(image_size=128, focal=mode)).eval()
        m.load_state_dict(tiny.state_dict())
        s, fs = None, []
        for f in frames:
            p, s = m.step(f, s)
            fs.append(p.K[0, 0, 0].item())
        res[mode] = fs
    per = res["per_frame"]
    assert res["first"] == [per[0]] * 3
    for i in range(3):
        assert math.isclose(res["mean"][i], sum(per[: i + 1]) / (i + 1), rel_tol=1e-6)


def test_track_memory_is_capped(tiny):
    m = Human3R(tiny.cfg, StreamConfig(image_size=128, max_kept_tracks=2)).eval()
    m.load_state_dict(tiny.state_dict())
    s = None
    for f in _frames(4, seed=3):
        p, s = m.step(f, s)
    if s.tracks.tokens is not None:
        assert s.tracks.tokens.shape[1] <= max(2, len(p.humans))


def test_stream_config_validation():
    with pytest.raises(ValueError, match="reset_every"):
        StreamConfig(reset_every=0)
    with pytest.raises(ValueError, match="focal"):
        StreamConfig(focal="median")


def test_anny_body_model_gives_world_vertices(tiny):
    pytest.importorskip("anny")
    from gush3r.body import AnnyBody
    from gush3r.body.anny import ANNY_NUM_BONES

    body = AnnyBody()
    assert body.num_joints == ANNY_NUM_BONES
    m = Human3R(tiny.cfg, StreamConfig(image_size=128), body_model=body).eval()
    m.load_state_dict(tiny.state_dict())
    assert "body_model" not in dict(m.named_modules())
    # random weights score every cell near the head prior: keep the local maxima of any score
    m.cfg = m.cfg.replace(det_threshold=0.0, nms_kernel=3)
    p, _ = m.step(_frames(1, seed=4)[0])
    assert len(p.humans) > 0
    h = p.humans
    assert h.vertices.shape == (len(h), body.num_vertices, 3)
    assert h.body.model == "anny" and (h.body.shape >= 0).all() and (h.body.shape <= 1).all()
    with pytest.raises(ValueError, match="regresses 'anny'"):
        from gush3r.body.smplx import SMPLXBody

        object.__new__(SMPLXBody)  # noqa: B018 (type only)
        m.set_body_model(object.__new__(SMPLXBody))


def test_forward_frame_runs_with_gradients():
    torch.manual_seed(0)
    cfg = preset("tiny")
    net = Human3RNet(cfg)
    img = torch.rand(1, 3, 64, 96) * 2 - 1
    mh = torch.rand(1, 3, 224, 224) * 2 - 1
    s, mem = net.initial_state(1)
    r = net.forward_frame(img, mh, s, mem, fresh=True)
    loss = r.dense.pts3d_world.square().mean() + r.state_out.square().mean()
    loss.backward()
    assert net.enc_blocks[0].attn.qkv.weight.grad.abs().sum() > 0
    assert net.dec_blocks_state[0].mlp.fc1.weight.grad.abs().sum() > 0
    with pytest.raises(ValueError, match="batch 1"):
        net.forward_frame(img.expand(2, -1, -1, -1), mh.expand(2, -1, -1, -1), s, mem, fresh=True)
    with pytest.raises(ValueError, match="224x224"):
        net.forward_frame(img, mh[..., :56, :56], s, mem, fresh=True)


def test_keep_freed_memory_is_safe_to_call():
    import platform

    from gush3r.allocator import keep_freed_memory

    ok = keep_freed_memory()
    if platform.system() == "Linux" and platform.libc_ver()[0] == "glibc":
        assert ok is True
    else:
        assert ok is False
    assert keep_freed_memory() == ok  # idempotent
    x = torch.empty(5_000_000)  # a large block still allocates
    x.fill_(1.0)
    assert float(x.sum()) == 5_000_000
    with pytest.raises(ValueError):
        keep_freed_memory(-1)


def test_official_args_of_an_unavailable_class_are_read(tiny, tmp_path, monkeypatch):
    """Official checkpoints pickle their training config (an omegaconf object): reading one
    must not need that package, and the model string inside must still be found."""
    import importlib
    import sys

    mod_dir = tmp_path / "mods"
    mod_dir.mkdir()
    (mod_dir / "fake_cfg_pkg.py").write_text(
        "class Node:\n    def __init__(self, v):\n        self._val = v\n"
        "class DictCfg:\n    def __init__(self, d):\n        self._content = d\n")
    monkeypatch.syspath_prepend(str(mod_dir))
    fake = importlib.import_module("fake_cfg_pkg")
    s = ("ARCroco3DStereo(ARCroco3DStereoConfig(state_size=64, enc_embed_dim=128, "
         "enc_depth=4, enc_num_heads=2, dec_embed_dim=96, dec_depth=4, dec_num_heads=3, "
         "state_dec_num_heads=3))")
    args = fake.DictCfg({"lr": fake.Node(1e-4), "model": fake.Node(s)})
    pth = tmp_path / "ckpt.pth"
    torch.save({"model": {k: v.half() for k, v in tiny.state_dict().items()}, "args": args},
               pth)
    del sys.modules["fake_cfg_pkg"]
    monkeypatch.syspath_prepend(str(tmp_path / "nowhere"))
    sys.path.remove(str(mod_dir))
    from gush3r.foundation.official import read_official

    with pytest.warns(UserWarning, match="pickle"):
        sd, found = read_official(pth)
    assert found == s
    assert sd["pose_token"].dtype == torch.float16
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        m = load_official(pth, preset="tiny")  # float16 tensors are cast to float32
    assert m.pose_token.dtype == torch.float32
    torch.testing.assert_close(m.pose_token, tiny.pose_token.half().float())


def test_extreme_aspect_ratio_is_a_clear_error():
    with pytest.raises(ValueError, match="aspect ratio"):
        prepare_frame(np.zeros((20, 2000, 3), np.uint8), 512, 896)


def test_unusable_focal_estimates_fall_back(tiny, monkeypatch):
    import gush3r.foundation.human3r as human3r

    m = Human3R(tiny.cfg, StreamConfig(image_size=128, focal="mean")).eval()
    m.load_state_dict(tiny.state_dict())
    values = iter([float("nan"), -3.0, 150.0])
    monkeypatch.setattr(human3r, "estimate_focal", lambda pts: torch.tensor([next(values)]))
    s, fs = None, []
    for f in _frames(3, seed=5):
        p, s = m.step(f, s)
        fs.append(p.K[0, 0, 0].item())
    base = 128 / (2 * math.tan(math.radians(30)))
    assert math.isclose(fs[0], base, rel_tol=1e-6)  # NaN: the 60-degree default
    assert math.isclose(fs[1], base, rel_tol=1e-6)  # negative: unusable too
    assert math.isclose(fs[2], 150.0, rel_tol=1e-6)  # the unusable ones are not in the mean
    assert all(math.isfinite(f) and f > 0 for f in fs)


def test_pickled_container_subclasses_of_missing_modules(tiny, tmp_path, monkeypatch):
    import importlib
    import sys

    mod_dir = tmp_path / "m"
    mod_dir.mkdir()
    (mod_dir / "fake_edict.py").write_text(
        "class EDict(dict):\n    pass\nclass EList(list):\n    pass\n")
    monkeypatch.syspath_prepend(str(mod_dir))
    mod = importlib.import_module("fake_edict")
    args = mod.EDict(model="ARCroco3DStereo(ARCroco3DStereoConfig(state_size=64))",
                     steps=mod.EList([1, 2]))
    pth = tmp_path / "c.pth"
    torch.save({"model": tiny.state_dict(), "args": args}, pth)
    del sys.modules["fake_edict"]
    sys.path.remove(str(mod_dir))
    from gush3r.foundation.official import read_official

    with pytest.warns(UserWarning):
        sd, found = read_official(pth)
    assert len(sd) == len(tiny.state_dict())
    assert found is None or "ARCroco3DStereoConfig" in found


def test_prepare_accepts_video_frames(tmp_path):
    from gush3r.data.video import open_frames
    from gush3r.io.image import save_image

    rng = np.random.default_rng(1)
    for i in range(2):
        save_image(tmp_path / f"{i:03d}.png", rng.random((48, 64, 3)).astype(np.float32))
    frames = list(open_frames(tmp_path))
    p = prepare_frame(frames[0], 64, 112)
    q = prepare_frame(frames[0].rgb.numpy() if hasattr(frames[0].rgb, "numpy")
                      else frames[0].rgb, 64, 112)
    assert torch.equal(p.img, q.img) and p.img.shape == (1, 3, 48, 64)


def test_the_moved_modules_still_import_under_their_old_names():
    import gush3r.foundation.checkpoint as old_checkpoint
    import gush3r.foundation.model as old_model
    import gush3r.foundation.network as network
    import gush3r.foundation.official as official

    assert old_model.Human3RNet is network.Human3RNet
    assert old_model.NetOutputs is network.NetOutputs
    for name in ("CheckpointError", "convert_official", "read_checkpoint", "read_official",
                 "read_safetensors", "save_safetensors", "materialize", "parse_model_string"):
        assert getattr(old_checkpoint, name) is getattr(official, name), name

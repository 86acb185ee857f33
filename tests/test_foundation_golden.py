"""Our Human3R against the official code: state-dict manifests and golden outputs.

The golden files (../shared/reference/human3r/) hold the official classes' outputs with random
weights. Tolerance: the official encoder rounds q and k to float16 before its RoPE (we do the
same), which makes the encoder chaotic at the float16 rounding level: perturbing q by 1e-7
relative before the rounding moves the encoder output by ~3e-4 absolute (measured, see
docs/foundation.md). Float32 kernels of two machines differ by more than that, so the encoder
output can only match to ~1e-4; we require every output within 1e-4 relative (Frobenius) and
3e-4 of its largest value at any element. Everything after the encoder is checked much tighter
by feeding the golden encoder output in (1e-5).
"""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from gush3r.foundation import Human3R, Human3RConfig, Human3RNet, PreparedFrame, StreamConfig
from gush3r.foundation.detection import TrackMemory, assign_ids
from gush3r.foundation.preprocess import prepare_frame
from gush3r.foundation.presets import preset

REF = Path(__file__).resolve().parents[2] / "shared" / "reference" / "human3r"
GOLDENS = ["golden_tiny.pt", "golden_tiny_b.pt"]
MANIFESTS = {"672S": "manifest_672S.tsv", "896L": "manifest_896L.tsv"}


def _need(path: Path) -> None:
    if not path.exists():
        pytest.skip(f"reference file {path} is absent (only CI and developers have ../shared)")


_CACHE: dict[str, dict] = {}


def golden(name: str) -> dict:
    path = REF / name
    _need(path)
    if name not in _CACHE:
        _CACHE[name] = torch.load(path, weights_only=True)
    return _CACHE[name]


def build(g: dict, cls=Human3RNet):
    c = g["config"]
    cfg = Human3RConfig.from_official(c["arcroco3dstereo_config"], c["dinov2_tiny"],
                                      c["dpt_adapter_overrides"])
    if cls is Human3R:
        net = cls(cfg, StreamConfig(image_size=96))
    else:
        net = cls(cfg)
    result = torch.nn.Module.load_state_dict(net, g["state_dict"], strict=True)
    assert not result.missing_keys and not result.unexpected_keys
    return net.eval()


def assert_close(ours: torch.Tensor, ref: torch.Tensor, what: str, rel: float = 1e-4,
                 peak: float = 3e-4) -> None:
    assert tuple(ours.shape) == tuple(ref.shape), \
        f"{what}: shape {tuple(ours.shape)} vs {tuple(ref.shape)}"
    if ref.numel() == 0:
        return
    a, b = ours.detach().double(), ref.double()
    scale = b.abs().max().clamp(min=1e-6)
    frob = ((a - b).norm() / b.norm().clamp(min=1e-12)).item()
    worst = ((a - b).abs().max() / scale).item()
    assert frob <= rel and worst <= peak, f"{what}: relative {frob:.2e}, worst element {worst:.2e}"


# -- manifests --------------------------------------------------------------------------------
def _manifest(path: Path) -> dict[str, tuple[str, tuple[int, ...]]]:
    rows = {}
    for line in path.read_text().splitlines()[1:]:
        name, kind, shape, dtype, _numel, _alias = line.split("\t")
        dims = tuple(int(x) for x in shape.strip("[]").split(",") if x)
        assert dtype == "float32"
        rows[name] = (kind, dims)
    return rows


@pytest.mark.parametrize("name", sorted(MANIFESTS))
def test_preset_state_dict_matches_official_manifest(name):
    path = REF / MANIFESTS[name]
    _need(path)
    want = _manifest(path)
    with torch.device("meta"):
        net = Human3RNet(preset(name))
    sd = net.state_dict(keep_vars=True)
    assert set(sd) == set(want), (f"missing {sorted(set(want) - set(sd))[:5]}, "
                                  f"extra {sorted(set(sd) - set(want))[:5]}")
    buffers = {n for n, _ in net.named_buffers()}
    for k, (kind, dims) in want.items():
        assert tuple(sd[k].shape) == dims, f"{k}: {tuple(sd[k].shape)} vs {dims}"
        assert (k in buffers) == (kind == "buffer"), k


def test_official_model_string_gives_the_preset():
    from gush3r.foundation.official import parse_model_string

    s896 = ("ARCroco3DStereo(ARCroco3DStereoConfig(freeze='encoder_and_decoder_and_head', "
            "state_size=768, state_pe='2d', pos_embed='RoPE100', rgb_head=True, pose_head=True, "
            "msk_head=True, patch_embed_cls='PatchEmbedDust3R', img_size=(512,512), "
            "head_type='dpt', output_mode='pts3d+pose+smpl', depth_mode=('exp',-inf,inf), "
            "conf_mode=('exp',1,inf), pose_mode=('exp',-inf,inf), enc_embed_dim=1024, "
            "enc_depth=24, enc_num_heads=16, dec_embed_dim=768, dec_depth=12, dec_num_heads=12, "
            "landscape_only=False, backbone='dinov2_vitl14', mhmr_img_res=896))")
    assert Human3RConfig.from_official(parse_model_string(s896)) == preset("896L")
    s672 = s896.replace("dinov2_vitl14", "dinov2_vits14").replace("896", "672")
    assert Human3RConfig.from_official(parse_model_string(s672)) == preset("672S")


# -- preprocessing ----------------------------------------------------------------------------
@pytest.mark.parametrize("name", GOLDENS)
def test_preprocessing_reproduces_official_inputs(name):
    g = golden(name)
    res = g["config"]["arcroco3dstereo_config"]["mhmr_img_res"]
    for i, inp in enumerate(g["inputs"]):
        p = prepare_frame(inp["raw_rgb_uint8"].numpy(), size=96, mhmr_res=res)
        assert torch.equal(p.img, inp["img"]), f"view {i}: img differs"
        assert p.size == tuple(int(x) for x in inp["true_shape"][0])
        assert (p.img_mhmr - inp["img_mhmr"]).abs().max() < 5e-6, f"view {i}: img_mhmr differs"


# -- the replay of the official stream, view by view -----------------------------------------
def replay(net: Human3RNet, g: dict, use_ttt3r: bool):
    """Run the golden views as the official loop does; yield (view, result, ids, extra)."""
    state = mem = None
    fresh = True
    tracks = TrackMemory()
    for i, inp in enumerate(g["inputs"]):
        if state is None:
            state, mem = net.initial_state(1)
        with torch.no_grad():
            r = net.forward_frame(inp["img"], inp["img_mhmr"], state, mem, fresh=fresh,
                                  use_ttt3r=use_ttt3r, full_logits=use_ttt3r)
            fast = net.forward_frame(inp["img"], inp["img_mhmr"], state, mem, fresh=fresh,
                                     use_ttt3r=use_ttt3r)
        # the gate from q . mean(k) equals the one from the full logits
        if r.gate is not None:
            torch.testing.assert_close(fast.gate, r.gate, atol=1e-6, rtol=0)
        torch.testing.assert_close(fast.state_out, r.state_out, atol=1e-5, rtol=1e-5)
        extra = {"tracks_in": tracks}
        ids = None
        if r.n_humans:
            ids, tracks, extra["log_assign"] = assign_ids(tracks, r.human_tokens_out)
        state, mem, fresh = r.state_out, r.mem_out, False
        if bool(inp["reset"]):
            state, mem = net.initial_state(1)
            fresh = True
        extra["state_after"], extra["mem_after"] = state, mem
        yield i, r, ids, extra
    yield -1, None, None, {"tracks": tracks, "state": state, "mem": mem}


def _compare_view(r, ids, extra, out, i):
    d = r.dense
    pairs = {
        "pts3d_in_self_view": d.pts3d_self, "conf_self": d.conf_self, "rgb": d.rgb,
        "camera_pose": d.pose, "pts3d_in_other_view": d.pts3d_world, "conf": d.conf_world,
        "msk": r.mask, "smpl_scores": r.det_scores, "enc_feat": r.enc_feat,
        "mhmr_feat": r.dino_feat, "det_scores_raw": r.det_scores_raw, "state_in": r.state_in,
        "pose_in": r.pose_in, "state_new": r.state_new, "mem_in": r.mem_in,
        "mem_new": r.mem_new, "F_prime": r.image_tokens_out, "H_prime": r.human_tokens_out,
        "pose_token_out": r.pose_token_out,
        "fuse_in": torch.cat((r.dino_tokens, r.cut3r_tokens), -1),
        "fuse_out": r.human_in, "human_in": r.human_in,
        "global_img_feat": r.enc_feat.mean(dim=1, keepdim=True),
        "state_out": extra["state_after"], "mem_out": extra["mem_after"],
        "smpl_loc": r.head_loc[None],
    }
    for k, v in pairs.items():
        if k in out:
            assert_close(v, out[k], f"view {i} {k}")
    for k in ("enc_pos", "human_pos", "pose_pos", "state_pos", "img_pos_in"):
        if k in out:
            ours = {"enc_pos": r.enc_pos, "human_pos": r.human_pos, "img_pos_in": r.enc_pos,
                    "pose_pos": -torch.ones(1, 1, 2, dtype=torch.int64),
                    "state_pos": None}[k]
            if k == "state_pos":
                from gush3r.foundation.recurrent import state_positions
                ours = state_positions(r.state_in.shape[1], 1)
            assert torch.equal(ours.long(), out[k].long()), f"view {i} {k}"
    if "pose_retrieved" in out:
        assert r.pose_retrieved is not None, f"view {i}: memory should have been read"
        assert_close(r.pose_retrieved, out["pose_retrieved"], f"view {i} pose_retrieved")
    else:
        assert r.pose_retrieved is None or i == 0
    for j, layer in enumerate(r.decoder.layers[1:]):
        assert_close(layer, out["dec_layers"][j], f"view {i} dec layer {j + 1}")
    if "cross_attn_logits" in out:
        assert len(r.decoder.logits) == len(out["cross_attn_logits"])
        for j, lg in enumerate(r.decoder.logits):
            assert_close(lg, out["cross_attn_logits"][j], f"view {i} logits {j}")
    if r.gate is not None and "ttt3r_gate" in out:
        assert_close(r.gate, out["ttt3r_gate"], f"view {i} gate")
    n = out.get("n_humans", out["smpl_loc"].shape[1])
    assert r.n_humans == n, f"view {i}: {r.n_humans} humans vs {n}"
    if n:
        b = r.body
        for k, v in (("smpl_shape", b.shape), ("smpl_transl", b.transl),
                     ("smpl_rotmat", b.rotmat), ("smpl_expression", b.expression),
                     ("smpl_token_cat", torch.cat((r.human_tokens_out, r.dino_tokens), -1))):
            assert_close(v, out[k], f"view {i} {k}")
        assert torch.equal(ids, out["smpl_id"]), \
            f"view {i}: ids {ids.tolist()} vs {out['smpl_id'].tolist()}"
    else:
        assert "smpl_id" not in out and r.body is None
    if "track_log_assign" in out:
        tin = extra["tracks_in"]
        assert torch.equal(tin.ids, out["track_last_id_in"])
        assert_close(tin.tokens, out["track_last_tk_in"], f"view {i} tracker tokens in")
        assert_close(extra["log_assign"], out["track_log_assign"], f"view {i} log assignment",
                     rel=3e-4, peak=1e-3)


@pytest.mark.parametrize("ttt3r", [True, False], ids=["ttt3r", "cut3r"])
@pytest.mark.parametrize("name", GOLDENS)
def test_golden_stream_reproduces_every_output(name, ttt3r):
    g = golden(name)
    net = build(g)
    outs = g["outputs" if ttt3r else "outputs_no_ttt3r"]
    final = g["final_tracker" if ttt3r else "final_tracker_no_ttt3r"]
    for i, r, ids, extra in replay(net, g, ttt3r):
        if i < 0:
            t = extra["tracks"]
            assert torch.equal(t.ids, final["last_smpl_id"])
            assert t.max_id == final["max_smpl_id"]
            assert_close(t.tokens, final["last_smpl_tk"], "final tracker tokens")
            assert_close(extra["state"], final["state_feat"], "final state")
            assert_close(extra["mem"], final["mem"], "final memory")
            continue
        _compare_view(r, ids, extra, outs[i], i)


@pytest.mark.parametrize("name", GOLDENS)
def test_everything_after_the_encoder_is_exact(name):
    """Feed the golden encoder output: the rest (DINOv2 branch, detection, fusion, decoders,
    memory, heads) must match to float32 round-off."""
    g = golden(name)
    net = build(g)
    outs = g["outputs"]
    state, mem = net.initial_state(1)
    encode = net.encode
    for i in range(2):
        inp, out = g["inputs"][i], outs[i]
        net.encode = lambda img, _o=out: (_o["enc_feat"], encode(img)[1])
        with torch.no_grad():
            r = net.forward_frame(inp["img"], inp["img_mhmr"], state, mem, fresh=(i == 0))
        kw = dict(rel=1e-5, peak=2e-5)
        assert_close(r.dense.pts3d_world, out["pts3d_in_other_view"], "pts world", **kw)
        assert_close(r.dense.pts3d_self, out["pts3d_in_self_view"], "pts self", **kw)
        assert_close(r.dense.rgb, out["rgb"], "rgb", **kw)
        assert_close(r.dense.pose, out["camera_pose"], "pose", **kw)
        assert_close(r.image_tokens_out, out["F_prime"], "F'", **kw)
        assert_close(r.state_out, out["state_out"], "state", **kw)
        assert_close(r.mem_out, out["mem_out"], "mem", **kw)
        assert_close(r.dino_feat, out["mhmr_feat"], "dino", **kw)
        if r.n_humans:
            assert_close(r.body.rotmat, out["smpl_rotmat"], "rotmat", rel=2e-5, peak=5e-5)
            assert_close(r.body.transl, out["smpl_transl"], "transl", **kw)
        state, mem = out["state_out"], out["mem_out"]


# -- the streaming API on the golden streams ------------------------------------------------
def test_streaming_api_reproduces_golden_b_with_reset_and_chaining():
    """Human3R.step over the 5 raw frames with reset_every=4 does what the demo does: the
    reset frame's outputs kept, the copy run internally, later poses chained."""
    g = golden("golden_tiny_b.pt")
    net = build(g, cls=Human3R)
    net.stream = StreamConfig(image_size=96, use_ttt3r=True, reset_every=4)
    post = g["demo_postprocess"]
    raw = {}
    for inp, idx in zip(g["inputs"], g["run"]["raw_frame_index_per_view"], strict=True):
        raw.setdefault(idx, inp)
    kept = post["kept_view_indices"].tolist()
    state = net.init_state()
    expected_ids = [[0, 1], [0, 1, 2], [], [1], [0, 2]]
    for f in range(5):
        inp = raw[f]
        frame = PreparedFrame(img=inp["img"], img_mhmr=inp["img_mhmr"], source_size=(150, 130),
                              resized_size=(96, 83), crop_box=(1, 0), mhmr_box=(10, 0, 105, 126))
        prior, state = net.step(frame, state)
        view = kept[f]
        out = g["outputs"][view]
        assert_close(prior.pts_self, out["pts3d_in_self_view"], f"frame {f} pts self")
        assert_close(prior.c2w[0], post["camera_c2w_chained"][f], f"frame {f} chained pose")
        assert prior.humans.track_ids.tolist() == expected_ids[f]
        assert prior.reset_after == (f == 3)
        assert prior.human_mask.shape == (1, 96, 80)
        if f == 4:  # after the reset the world points are chained like the pose
            base = post["camera_c2w_chained"][3]
            want = out["pts3d_in_other_view"] @ base[:3, :3].T + base[:3, 3]
            assert_close(prior.pts_world, want, "frame 4 chained world points")
    assert state.tracks.ids.tolist() == [[0, 2, 1]]


def test_streaming_api_without_reset_matches_golden_tiny():
    g = golden("golden_tiny.pt")
    net = build(g, cls=Human3R)
    state = None
    for i, inp in enumerate(g["inputs"]):
        frame = prepare_frame(inp["raw_rgb_uint8"].numpy(), size=96, mhmr_res=112)
        prior, state = net.step(frame, state)
        out = g["outputs"][i]
        assert_close(prior.pts_world, out["pts3d_in_other_view"], f"frame {i} world points")
        assert_close(prior.image_tokens, out["F_prime"], f"frame {i} F'")
        assert_close(prior.human_tokens, out["H_prime"], f"frame {i} H'")
        assert prior.humans.track_ids.tolist() == out["smpl_id"][0].tolist()
        assert len(prior.hook_layers) == 4 and prior.hook_layers[3].shape == out["F_prime"].shape
        assert_close(prior.rgb, out["rgb"] * 0.5 + 0.5, f"frame {i} rgb")

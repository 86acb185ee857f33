"""The decoders' training: the loss terms (against hand computations and gradient checks), the
clips, the task (the prior frozen, only the chosen decoder trains, the body branch on the
ground-truth heads), an overfit run on one clip that must pass 30 dB on the input view, the
decoders file, the ablation switches of the Human Gaussian Decoder, ``gush3r train scene |
human`` / ``train export`` and the shipped decoders."""

from __future__ import annotations

import json
import math

import pytest
import torch
from synth_pairs import two_sequences

from gush3r.decoders import (
    HumanDecoderConfig,
    HumanGaussianDecoder,
    SceneDecoderConfig,
    SceneGaussianDecoder,
)
from gush3r.decoders.weights import (
    decoder_needs,
    load_decoders,
    save_decoders,
    shipped_decoders_path,
)
from gush3r.foundation import Human3R, StreamConfig
from gush3r.stream import ReconstructorConfig
from gush3r.stream.model import Gush3rModel
from gush3r.train.decoder_data import DecoderClips, DecoderClipSpec
from gush3r.train.decoder_losses import (
    composite,
    depth_l1,
    masked_lpips_loss,
    masked_mse,
    scale_ratio_reg,
    silhouette_bce,
)
from gush3r.train.decoder_task import DecoderTask, DecoderTaskConfig, psnr_of_mse


@pytest.fixture(scope="module")
def seq_dir(tmp_path_factory, body):
    return two_sequences(tmp_path_factory.mktemp("decoder_data"), body,
                         (64, 48, 41, 1, "room"), (96, 64, 43, 2, "room"))


def _model(body, oracle: bool, image_size: int = 64, margin: int = 2, **hcfg) -> Gush3rModel:
    torch.manual_seed(0)
    fm = Human3R.from_pretrained("tiny", StreamConfig(image_size=image_size), body_model=body)
    fm = fm.float().eval().requires_grad_(False)
    sd = SceneGaussianDecoder(SceneDecoderConfig.for_foundation(fm.cfg))
    hd = HumanGaussianDecoder(HumanDecoderConfig.for_foundation(fm.cfg, **hcfg))
    return Gush3rModel(fm, sd, hd, body, oracle=oracle,
                     config=ReconstructorConfig(conf_threshold=1.0, human_vertex_margin=margin))


# ----------------------------------------------------------------------------- losses


def test_scale_ratio_reg_is_eq_9():
    g = torch.Generator().manual_seed(1)
    s = torch.rand(50, 3, generator=g, dtype=torch.float64) * 2 + 0.01
    tau = 3.0
    want = sum(max(float(r.max() / r.min()) - tau, 0.0) for r in s) / 50
    assert abs(float(scale_ratio_reg(s, tau)) - want) < 1e-12
    assert float(scale_ratio_reg(s[:0], tau)) == 0.0
    assert torch.autograd.gradcheck(lambda x: scale_ratio_reg(x, tau), (s.clone()
                                    .requires_grad_(),))
    with pytest.raises(ValueError, match="scales must be"):
        scale_ratio_reg(s[:, :2], tau)


def test_masked_terms_against_hand_computation():
    g = torch.Generator().manual_seed(2)
    pred, target = (torch.rand(6, 5, 3, generator=g, dtype=torch.float64) for _ in range(2))
    mask = torch.rand(6, 5, generator=g) > 0.4
    sel = mask.nonzero()
    want = sum(float(((pred[y, x] - target[y, x]) ** 2).sum()) for y, x in sel) / (3 * len(sel))
    assert abs(float(masked_mse(pred, target, mask)) - want) < 1e-12
    alpha = torch.rand(6, 5, generator=g, dtype=torch.float64) * 0.98 + 0.01
    sil = torch.rand(6, 5, generator=g) > 0.5
    want = -sum(math.log(alpha[y, x]) if sil[y, x] else math.log(1 - alpha[y, x])
                for y, x in sel) / len(sel)
    assert abs(float(silhouette_bce(alpha, sil, mask)) - want) < 1e-10
    assert torch.autograd.gradcheck(lambda a: silhouette_bce(a, sil, mask),
                                    (alpha.clone().requires_grad_(),))
    depth = torch.rand(6, 5, generator=g, dtype=torch.float64) * 4
    gt = torch.rand(6, 5, generator=g, dtype=torch.float64) * 4
    want = sum(abs(2.0 * depth[y, x] - gt[y, x]) for y, x in sel) / len(sel)
    assert abs(float(depth_l1(depth, gt, mask, 2.0)) - float(want)) < 1e-12
    assert float(depth_l1(depth, gt, torch.zeros_like(mask))) == 0.0
    assert psnr_of_mse(0.01) == pytest.approx(20.0)


def test_masked_lpips_sees_only_the_mask():
    from gush3r.eval.lpips import LPIPS

    lp = LPIPS("alex")
    g = torch.Generator().manual_seed(3)
    pred = torch.rand(40, 48, 3, generator=g).requires_grad_()
    target = torch.rand(40, 48, 3, generator=g)
    mask = torch.zeros(40, 48, dtype=torch.bool)
    mask[10:30, 5:20] = True
    masked_lpips_loss(lp, pred, target, mask).backward()
    assert pred.grad[~mask].abs().max() == 0 and pred.grad[mask].abs().max() > 0
    assert torch.equal(composite(pred, target, mask)[~mask], target[~mask])
    # identical inside the mask: no distance whatever lies outside
    same = torch.where(mask[..., None], target, torch.rand(40, 48, 3, generator=g))
    assert float(masked_lpips_loss(lp, same, target, mask)) < 1e-7


# ------------------------------------------------------------------------------ clips


def test_clips_are_deterministic_and_well_placed(seq_dir):
    spec = DecoderClipSpec(inputs=3, heldout=2, min_gap=2, max_gap=3)
    a, b = DecoderClips(seq_dir, spec, seed=5), DecoderClips(seq_dir, spec, seed=5)
    assert len(a) == len(b) > 0
    for i in range(len(a)):
        s = a[i]
        assert s == b[i]
        ins, held = s["inputs"], s["heldout"]
        gaps = {y - x for x, y in zip(ins, ins[1:], strict=False)}
        assert len(gaps) == 1 and 2 <= gaps.pop() <= 3 and ins[-1] < 8
        assert len(held) == 2 and not set(held) & set(ins)
        assert all(ins[0] < h < ins[-1] for h in held)
        assert s["frames"] == sorted(ins + held)
    with pytest.raises(ValueError, match="do not fit"):
        DecoderClipSpec(inputs=2, heldout=3, min_gap=2)
    with pytest.raises(ValueError, match="min_gap"):
        DecoderClipSpec(min_gap=5, max_gap=4)


def test_task_config_names_the_bad_field():
    with pytest.raises(ValueError, match="w_depth"):
        DecoderTaskConfig(w_depth=-1)
    with pytest.raises(ValueError, match="decoder"):
        DecoderTaskConfig(decoder="both")


# ------------------------------------------------------------------------------- task


def _sample(seq_dir, name, inputs, heldout=()):
    return {"path": str(seq_dir / name), "inputs": list(inputs), "heldout": list(heldout),
            "frames": sorted(list(inputs) + list(heldout))}


def test_scene_task_trains_the_scene_decoder_only(seq_dir, body):
    em = _model(body, oracle=False, image_size=96)
    task = DecoderTask(em, DecoderTaskConfig(decoder="scene"))
    loss, logs = task([_sample(seq_dir, "b", [0, 4], [2])])
    assert torch.isfinite(loss) and logs["gaussians"] > 0
    assert set(logs) >= {"mse", "lpips", "depth", "reg", "psnr_input", "psnr_heldout"}
    loss.backward()
    assert all(p.grad is None for p in task.human_decoder.parameters())
    assert all(p.grad is None for p in em.prior.parameters())
    grads = [p.grad for p in task.scene_decoder.parameters()]
    assert all(g is not None for g in grads) and sum(float(g.abs().sum()) for g in grads) > 0
    assert "foundation" not in "".join(task.state_dict())  # checkpoints hold decoders only


def test_the_prior_runs_the_body_branch_on_the_ground_truth_heads(seq_dir, body):
    em = _model(body, oracle=False, image_size=96)
    task = DecoderTask(em, DecoderTaskConfig(decoder="human"))
    frames = task.stream_clip(_sample(seq_dir, "b", [0, 3], [1]))
    for f in frames.values():
        assert len(f.prior.humans) == len(f.slots)
        for s in f.slots:  # each detection is a person who is in the frame
            assert int((f.instance == s).sum()) >= 40
    assert all(sorted(f.slots) == [1, 2] for f in frames.values())


def test_human_task_trains_the_human_decoder_with_its_memory(seq_dir, body):
    em = _model(body, oracle=True)
    task = DecoderTask(em, DecoderTaskConfig(decoder="human"))
    sample = _sample(seq_dir, "a", [0, 4], [2])
    frames = task.stream_clip(sample)
    assert all(f.slots == [1] for f in frames.values())
    loss, logs, renders = task.human_clip(sample, frames)
    # one person: own view and the held-out view, for both inputs
    assert logs["renders"] == 4 and len(renders) == 4
    loss.backward()
    hd = task.human_decoder
    assert hd.memory_init.grad is not None and hd.memory_init.grad.abs().sum() > 0
    assert hd.image_encoder[0].weight.grad.abs().sum() > 0  # the pixel branch trains
    assert all(p.grad is None for p in task.scene_decoder.parameters())


def test_the_second_input_remembers_what_the_first_saw(seq_dir, body):
    """The task hands each person's appearance memory from one input to the next, as the
    stream's tracker does: the second input's memory has the first's sightings in it."""
    em = _model(body, oracle=True)
    task = DecoderTask(em, DecoderTaskConfig(decoder="human"))
    sample = _sample(seq_dir, "a", [0, 4], [2])
    frames = task.stream_clip(sample)
    seen = []
    orig = task.decoder.forward

    def spy(*a, **kw):
        d = orig(*a, **kw)
        seen.append((kw.get("appearance"), d.appearance))
        return d

    task.decoder.forward = spy
    task.human_clip(sample, frames)
    (first_in, first_out), (second_in, second_out) = seen
    assert first_in is None and second_in is not None
    torch.testing.assert_close(second_in, first_out)
    assert (second_out[..., 0] >= first_out[..., 0]).all()


def test_the_scene_loss_renders_the_merged_map(seq_dir, body):
    from gush3r.stream.scene_map import SceneMap, SceneMapConfig
    from gush3r.train.decoder_task import merged_scene

    g = torch.Generator().manual_seed(9)
    n = 400
    means = (torch.rand(n, 3, generator=g, dtype=torch.float64) * 0.1).requires_grad_()
    sh = torch.randn(n, 4, 3, generator=g, dtype=torch.float64).requires_grad_()
    from gush3r.gaussians import Gaussians

    gs = Gaussians(means=means, quats=torch.randn(n, 4, generator=g, dtype=torch.float64),
                   scales=torch.rand(n, 3, generator=g, dtype=torch.float64) + 0.01,
                   opacities=torch.rand(n, generator=g, dtype=torch.float64), sh=sh)
    conf = torch.rand(n, generator=g, dtype=torch.float64) + 0.5
    got = merged_scene(gs, conf, 0.02, 1)
    m = SceneMap(SceneMapConfig(0.02), 1, dtype=torch.float64)
    m.merge(gs.detach(), conf)
    want = m.gaussians()
    assert got.num == want.num < n
    torch.testing.assert_close(got.sh, want.sh)
    torch.testing.assert_close(got.means, want.means)
    got.sh.sum().backward()  # each Gaussian's share of its voxel's average
    assert sh.grad.abs().min() > 0
    em = _model(body, oracle=False, image_size=96)
    a = DecoderTask(em, DecoderTaskConfig(decoder="scene"))
    b = DecoderTask(em, DecoderTaskConfig(decoder="scene", merge=False))
    sample = _sample(seq_dir, "b", [0, 4], [2])
    frames = a.stream_clip(sample)
    la, lga, _ = a.scene_clip(sample, frames)
    lb, lgb, _ = b.scene_clip(sample, frames)
    assert lga["gaussians"] < lgb["gaussians"]


def test_overfitting_one_clip_passes_30_db_on_the_input_view(seq_dir, body):
    """The scene loss and its gradients through decode_frame and the rasterizer: one clip's
    input view, from 21 dB (the colour residual) past 30 dB in a few hundred steps (about 580
    on the machine this was written on; the per-pixel Gaussians overlap, so the decoder has to
    learn to sharpen)."""
    # the oracle's mask is exact: no margin of dropped pixels around the person (a ring of
    # holes that no decoder can fill caps the background's PSNR)
    em = _model(body, oracle=True, margin=0)
    task = DecoderTask(em, DecoderTaskConfig(decoder="scene", w_lpips=0.0, w_depth=0.0))
    sample = _sample(seq_dir, "a", [3])
    frames = task.stream_clip(sample)
    params = [p for p in task.parameters() if p.requires_grad]
    opt = torch.optim.Adam(params, lr=2e-3)
    hist = []
    for _ in range(900):
        loss, logs, _ = task.scene_clip(sample, frames)
        hist.append(logs["psnr_input"])
        if logs["psnr_input"] > 30:
            break
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        opt.step()
    assert hist[-1] > 30, hist[::50]


def _overfit_person(seq_dir, body, **hcfg) -> list[dict]:
    em = _model(body, oracle=True, **hcfg)
    task = DecoderTask(em, DecoderTaskConfig(decoder="human", w_part=0.0))
    sample = _sample(seq_dir, "a", [3])
    frames = task.stream_clip(sample)
    opt = torch.optim.Adam([p for p in task.parameters() if p.requires_grad], lr=3e-3)
    hist = []
    for _ in range(40):
        loss, logs, _ = task.human_clip(sample, frames)
        hist.append(dict(logs, loss=float(loss.detach())))
        opt.zero_grad()
        loss.backward()
        opt.step()
    return hist


def test_overfitting_one_person_lowers_their_loss(seq_dir, body):
    """The human loss and its gradients through the frame decoder and the rasterizer. The
    paper's decoder (no pixel branch) starts from a near-mean colour and gains more than 3 dB
    on the person; with the pixel branch the person starts at the colours under their
    vertices (23 dB here), and the loss falls by what spills past their silhouette."""
    paper = _overfit_person(seq_dir, body, pixels=False)
    assert paper[-1]["psnr_input"] > paper[0]["psnr_input"] + 3, (paper[0], paper[-1])
    assert paper[-1]["sil"] < paper[0]["sil"]
    ours = _overfit_person(seq_dir, body)
    assert ours[0]["psnr_input"] > paper[0]["psnr_input"] + 5  # the colours it was shown
    assert ours[-1]["loss"] < 0.7 * ours[0]["loss"], (ours[0], ours[-1])
    assert ours[-1]["sil"] < ours[0]["sil"] and ours[-1]["mse"] < ours[0]["mse"]


# --------------------------------------------------------------------- the decoders


def test_human_decoder_ablation_switches():
    torch.manual_seed(4)
    K, V, P, C = 2, 30, 12, 32
    img, hum = torch.randn(1, P, C), torch.randn(K, C)
    verts, mem = torch.randn(K, V, 3) * 0.5, torch.randn(K, 64)
    full = HumanGaussianDecoder(HumanDecoderConfig(token_dim=C, human_dim=C, pixels=False))
    out = full(img, hum, verts, mem)
    assert not torch.equal(out.memory, mem)
    no_mem = HumanGaussianDecoder(HumanDecoderConfig(token_dim=C, human_dim=C, memory=False,
                                                     pixels=False))
    a = no_mem(img, hum, verts, mem)
    b = no_mem(img, hum, verts, torch.randn(K, 64))
    assert torch.equal(a.memory, mem)
    assert torch.equal(a.gaussians[0].sh, b.gaussians[0].sh)  # the memory is not read
    no_x = HumanGaussianDecoder(HumanDecoderConfig(token_dim=C, human_dim=C,
                                                   cross_attention=False, pixels=False))
    a = no_x(img, hum, verts, mem)
    b = no_x(torch.randn(1, P, C), hum, verts, mem)
    assert torch.equal(a.gaussians[1].opacities, b.gaussians[1].opacities)
    c = full(torch.randn(1, P, C), hum, verts, mem)
    assert not torch.equal(out.gaussians[1].opacities, c.gaussians[1].opacities)
    # the pixel branch: another image under the vertices gives other colours
    pix = HumanGaussianDecoder(HumanDecoderConfig(token_dim=C, human_dim=C))
    uv, seen = torch.rand(K, V, 2) * 8, torch.ones(K, V)
    a = pix(img, hum, verts, mem, pix.observe(torch.rand(1, 3, 8, 8), uv, seen, None))
    b = pix(img, hum, verts, mem, pix.observe(torch.rand(1, 3, 8, 8), uv, seen, None))
    assert not torch.allclose(a.gaussians[0].sh, b.gaussians[0].sh)


def test_decoders_file_round_trip(tmp_path):
    torch.manual_seed(5)
    sd = SceneGaussianDecoder(SceneDecoderConfig(token_dims=(32, 48, 48, 48), sh_degree=1))
    hd = HumanGaussianDecoder(HumanDecoderConfig(token_dim=48, human_dim=48, memory=False))
    path = save_decoders(sd, hd, tmp_path / "d.safetensors", half=False,
                         reconstructor={"conf_threshold": 1.0}, info={"steps": 3})
    sd2, hd2, meta = load_decoders(path)
    assert sd2.cfg == sd.cfg and hd2.cfg == hd.cfg and not hd2.cfg.memory
    for a, b in ((sd, sd2), (hd, hd2)):
        for (k, v), (k2, v2) in zip(a.state_dict().items(), b.state_dict().items(), strict=True):
            assert k == k2 and torch.equal(v, v2)
    assert meta == {"reconstructor": {"conf_threshold": 1.0}, "info": {"steps": 3},
                    "needs": decoder_needs(sd.cfg, hd.cfg)}
    assert meta["needs"]["variant"] == "tokens"
    assert meta["needs"]["tokens"] == {"hook_layers": [32, 48, 48, 48], "patch_size": 16,
                                       "image_tokens": 48, "human_tokens": 48}
    half = save_decoders(sd, hd, tmp_path / "h.safetensors")
    sd3, _, _ = load_decoders(half)
    w, w3 = sd.head[0].weight, sd3.head[0].weight
    assert w3.dtype == torch.float32 and torch.allclose(w, w3, atol=1e-3, rtol=1e-3)
    assert half.stat().st_size < path.stat().st_size
    (tmp_path / "bad.safetensors").write_bytes(b"nope")
    with pytest.raises(ValueError, match="bad.safetensors"):
        load_decoders(tmp_path / "bad.safetensors")
    with pytest.raises(FileNotFoundError, match="missing.safetensors"):
        load_decoders(tmp_path / "missing.safetensors")


def test_a_version_1_decoders_file_loads_without_the_pixel_branch(tmp_path):
    """Files written before the pixel branch (version 1, no ``pixels`` in the human
    settings) load as the decoders they were; a current file keeps its pixel branch."""
    from safetensors import safe_open
    from safetensors.torch import save_file

    torch.manual_seed(6)
    sd = SceneGaussianDecoder(SceneDecoderConfig(token_dims=(32, 48, 48, 48)))
    old = HumanGaussianDecoder(HumanDecoderConfig(token_dim=48, human_dim=48, pixels=False))
    path = save_decoders(sd, old, tmp_path / "v2.safetensors", half=False)
    with safe_open(str(path), framework="pt") as f:
        meta, tensors = f.metadata(), {k: f.get_tensor(k) for k in f.keys()}
    human = json.loads(meta["human_config"])
    del human["pixels"]
    meta.update(version="1", human_config=json.dumps(human))
    save_file(tensors, str(tmp_path / "v1.safetensors"), metadata=meta)
    _, hd1, _ = load_decoders(tmp_path / "v1.safetensors")
    assert not hd1.cfg.pixels and not hasattr(hd1, "image_encoder")
    now = save_decoders(sd, HumanGaussianDecoder(HumanDecoderConfig(token_dim=48, human_dim=48)),
                        tmp_path / "now.safetensors")
    _, hd2, _ = load_decoders(now)
    assert hd2.cfg.pixels and hd2.image_encoder[0].weight.shape == (16, 3, 3, 3)


# ------------------------------------------------------------------------ command line


def test_train_scene_and_human_then_export(tmp_path, seq_dir):
    from gush3r.cli import main
    from gush3r.train.checkpoint import load_checkpoint

    common = ["--data", str(seq_dir), "--steps", "2", "--no-progress", "--prior", "oracle",
              "--set", "log_every=1", "--set", "task.max_gap=2"]
    assert main(["train", "scene", "--out", str(tmp_path / "s"), *common,
                 "--set", "batch_size=1"]) == 0
    assert main(["train", "human", "--out", str(tmp_path / "h"), *common]) == 0
    cfg = json.loads((tmp_path / "h" / "config.json").read_text())
    assert cfg["batch_size"] == 1 and cfg["lr"] == 1e-4 and cfg["weight_decay"] == 1e-4
    assert cfg["task"]["prior"] == "oracle" and cfg["task"]["decoder"] == "human"
    rows = [json.loads(x) for x in (tmp_path / "s" / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows if r["split"] == "train"] == [1, 2]
    out = tmp_path / "gush3r.safetensors"
    assert main(["train", "export", str(tmp_path / "s"), str(tmp_path / "h"), str(out),
                 "--no-half"]) == 0
    sd, hd, meta = load_decoders(out)
    ck = load_checkpoint(tmp_path / "h" / "checkpoint.pt")["model"]
    assert torch.equal(hd.head[0].weight, ck["human_decoder.head.0.weight"])
    assert meta["info"]["human"]["prior"] == "oracle"
    assert main(["train", "export", str(tmp_path / "s"), str(tmp_path / "s"),
                 str(tmp_path / "x.safetensors")]) == 2  # two scene runs: refused


def test_train_and_export_the_prior_agnostic_variant(tmp_path, seq_dir):
    from gush3r.cli import main

    common = ["--data", str(seq_dir), "--steps", "1", "--no-progress", "--prior", "oracle",
              "--set", "task.max_gap=2", "--set", "task.variant=geometry"]
    assert main(["train", "scene", "--out", str(tmp_path / "s"), *common,
                 "--set", "batch_size=1"]) == 0
    assert main(["train", "human", "--out", str(tmp_path / "h"), *common]) == 0
    out = tmp_path / "any.safetensors"
    assert main(["train", "export", str(tmp_path / "s"), str(tmp_path / "h"), str(out)]) == 0
    sd, hd, meta = load_decoders(out)
    assert meta["needs"]["variant"] == "geometry" and meta["needs"]["tokens"] is None
    assert not sd.cfg.needs_tokens and not hd.cfg.tokens and not hd.cfg.cross_attention
    # one geometry run with the shipped tiny human decoder beside it: a mixed file
    mixed = tmp_path / "mixed.safetensors"
    assert main(["train", "export", str(tmp_path / "s"), str(mixed)]) == 0
    assert load_decoders(mixed)[2]["needs"]["variant"] == "mixed"
    with pytest.raises(ValueError, match="variant must be one of"):
        DecoderTaskConfig(variant="pixels")


def test_train_human_under_torchrun_two_processes(tmp_path, seq_dir):
    """Two gloo processes, one clip each, the frozen scene decoder and the prior outside DDP:
    the run completes and both processes' values are averaged into one log row a step."""
    import os
    import socket
    import subprocess
    import sys

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    out = tmp_path / "ddp"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MASTER_ADDR": "127.0.0.1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2",
           "--master_port", str(port), "-m", "gush3r.cli", "--threads", "1", "train", "human",
           "--out", str(out), "--data", str(seq_dir), "--prior", "oracle", "--steps", "2",
           "--set", "log_every=1", "--set", "task.max_gap=2", "--no-progress"]
    r = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    rows = [json.loads(x) for x in (out / "log.jsonl").read_text().splitlines()]
    assert [x["step"] for x in rows] == [1, 2] and rows[0]["renders"] > 0


@pytest.mark.skipif(not shipped_decoders_path("tiny").is_file(),
                    reason="no shipped gush3r-tiny decoders in this checkout")
def test_shipped_model_builds_from_the_package_and_streams(seq_dir):
    from gush3r.data.sequence import Sequence
    from gush3r.stream import StreamingReconstructor

    rec = StreamingReconstructor.from_pretrained("tiny")
    assert rec.config.conf_threshold <= 1.0
    seq = Sequence(seq_dir / "a")
    for i in range(2):
        r = rec.step(seq.frame(i).rgb)
    assert r.new_scene_gaussians > 0 and len(rec.scene_gaussians()) > 0
    assert shipped_decoders_path("tiny").stat().st_size < 8e6


def test_the_warm_start_file_keeps_the_scene_weights_under_the_current_settings(tmp_path):
    import importlib.util
    from pathlib import Path

    from gush3r.decoders.adapter import GaussianRanges

    spec = importlib.util.spec_from_file_location(
        "decoder_warm_start", Path(__file__).parents[1] / "scripts" / "decoder_warm_start.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    torch.manual_seed(7)
    old_ranges = GaussianRanges(0.5, 3.0, opacity_bias=2.0, scale_init=0.15)
    sd = SceneGaussianDecoder(SceneDecoderConfig(token_dims=(32, 48, 48, 48), ranges=old_ranges))
    hd = HumanGaussianDecoder(HumanDecoderConfig(token_dim=48, human_dim=48, pixels=False))
    src = save_decoders(sd, hd, tmp_path / "before.safetensors", half=False)
    out = mod.warm_start(src, tmp_path / "warm.safetensors", human={"memory": False})
    sd2, hd2, meta = load_decoders(out)
    assert sd2.cfg.ranges == SceneDecoderConfig(token_dims=(32, 48, 48, 48)).ranges != old_ranges
    for k, v in sd.state_dict().items():
        assert torch.equal(sd2.state_dict()[k], v)
    assert hd2.cfg.pixels and not hd2.cfg.memory
    assert not hd2.head[-1].weight.any() and not hd2.head[-1].bias.any()
    assert meta["info"]["warm_start"]["from"] == "before.safetensors"

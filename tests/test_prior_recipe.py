"""The prior's training recipe of [prior-learns]: detection that fits tiny's grid (NMS, the
classifier's prior-probability bias, layouts that ignore inference rules), the depth-edge
loss, weight-decay groups, the warm start, the confidence's AUROC and threshold sweep, and
the validation that streams as inference does."""

from __future__ import annotations

import itertools
import json
import math
from dataclasses import replace

import pytest
import torch

from gush3r.eval.confidence import confidence_auroc, confidence_sweep
from gush3r.foundation.detection import detect, nms
from gush3r.foundation.presets import PRESETS, TINY, preset_name_of
from gush3r.train.prior_losses import depth_gradient_loss
from gush3r.train.trainer import decays, param_groups


# ------------------------------------------------------------------------------ detection
def _scores_with_heads(grid: int, cells: list[tuple[int, int]]) -> torch.Tensor:
    g = torch.Generator().manual_seed(3)
    scores = torch.rand(1, 1, grid, grid, generator=g) * 0.1  # background below threshold
    for k, (r, c) in enumerate(cells):
        scores[0, 0, r, c] = 0.9 - 0.2 * k
    return scores


def _kept(scores: torch.Tensor, kernel: int, threshold: float) -> list[tuple[int, int]]:
    d = detect(nms(scores, kernel).permute(0, 2, 3, 1), threshold)
    return sorted(zip(d.row.tolist(), d.col.tolist(), strict=True))


def test_two_heads_one_old_cell_apart_both_survive_tinys_detection():
    """Two people's heads 32 network pixels apart: neighbouring cells of the old 8 x 8 grid
    (112 px), where the 3 x 3 NMS kept one; two cells apart on tiny's 16 x 16 grid (224 px),
    where both survive it."""
    assert TINY.dino_grid == 16 and TINY.nms_kernel == 3
    old = _scores_with_heads(8, [(3, 4), (3, 5)])
    assert _kept(old, 3, 0.3) == [(3, 4)]
    assert _kept(old, 1, 0.3) == [(3, 4), (3, 5)]  # without NMS, both (and any duplicate)
    new = _scores_with_heads(16, [(6, 8), (6, 10)])
    assert _kept(new, TINY.nms_kernel, TINY.det_threshold) == [(6, 8), (6, 10)]
    # a duplicate in the cell beside a head is still suppressed
    dup = _scores_with_heads(16, [(6, 8), (6, 9)])
    assert _kept(dup, TINY.nms_kernel, TINY.det_threshold) == [(6, 8)]
    assert PRESETS["672S"].nms_kernel == 3 and PRESETS["672S"].mhmr_img_res == 672


def test_layout_ignores_the_inference_rules():
    older = TINY.replace(nms_kernel=3, det_threshold=0.2, match_threshold=0.5,
                         mhmr_img_res=112)
    assert preset_name_of(older) == "tiny" and older.layout() == TINY.layout()
    assert older.layout().nms_kernel == 3  # the defaults of the fields, not tiny's
    assert preset_name_of(TINY.replace(dec_depth=2)) is None


def test_fresh_classifier_starts_at_the_head_prior():
    from gush3r.foundation import Human3R
    from gush3r.foundation.heads.downstream import HEADS_PER_IMAGE, detection_prior_logit

    assert detection_prior_logit(8) == pytest.approx(math.log((2 / 64) / (1 - 2 / 64)))
    net = Human3R.from_preset("tiny")
    n = TINY.dino_grid ** 2
    g = torch.Generator().manual_seed(5)
    tokens = torch.randn(2, n, TINY.dino_dim, generator=g) * 0.5
    with torch.no_grad():
        p = net.downstream_head.detect(tokens)
    pi = HEADS_PER_IMAGE / n
    assert p.shape == (2, n, 1)
    # random hidden features move each cell a little around the prior, not around 0.5
    assert abs(float(p.mean()) - pi) < 0.03 and float(p.max()) < 0.3


# ---------------------------------------------------------------------------- edge loss
def _edge_loss_reference(pred, gt, valid, scales=3):
    """The depth-edge loss written out with loops over pixels, in float64."""
    p, g, v = pred.double(), gt.double(), valid.double()
    terms = []
    for k in range(scales):
        if k:
            H, W = p.shape[-2] // 2, p.shape[-1] // 2
            np_, ng, nv = (torch.zeros(*p.shape[:-2], H, W, dtype=torch.float64)
                           for _ in range(3))
            for i, j in itertools.product(range(H), range(W)):
                blk = (..., slice(2 * i, 2 * i + 2), slice(2 * j, 2 * j + 2))
                w = v[blk].sum((-1, -2))
                np_[..., i, j] = (p[blk] * v[blk]).sum((-1, -2)) / w.clamp(min=1e-6)
                ng[..., i, j] = (g[blk] * v[blk]).sum((-1, -2)) / w.clamp(min=1e-6)
                nv[..., i, j] = (w == 4).double()
            p, g, v = np_, ng, nv
        d = p.clamp(min=1e-3).log() - g.clamp(min=1e-3).log()
        total, count = 0.0, 0.0
        H, W = d.shape[-2:]
        for i, j in itertools.product(range(H), range(W)):
            for di, dj in ((0, 1), (1, 0)):
                if i + di < H and j + dj < W:
                    m = v[..., i, j] * v[..., i + di, j + dj]
                    total += float(((d[..., i + di, j + dj] - d[..., i, j]).abs() * m).sum())
                    count += float(m.sum())
        if count:
            terms.append(total / count)
    return sum(terms) / len(terms)


def test_depth_gradient_loss_matches_a_loop_reference_and_ignores_scale():
    g = torch.Generator().manual_seed(11)
    gt = 1 + 4 * torch.rand(2, 8, 12, generator=g)
    pred = gt * (1 + 0.2 * torch.randn(2, 8, 12, generator=g)).clamp(min=0.2)
    valid = torch.rand(2, 8, 12, generator=g) > 0.15
    got = float(depth_gradient_loss(pred, gt, valid))
    assert got == pytest.approx(_edge_loss_reference(pred, gt, valid), rel=1e-5)
    assert got > 0.01
    # one scale for the whole map moves no log-depth difference
    assert float(depth_gradient_loss(gt * 3.7, gt, valid)) < 1e-6
    with pytest.raises(ValueError, match="shape"):
        depth_gradient_loss(pred, gt[:1], valid)


def test_depth_gradient_loss_gradient_is_right():
    g = torch.Generator().manual_seed(12)
    gt = (1 + torch.rand(1, 8, 8, generator=g)).double()
    pred = (gt * (1 + 0.1 * torch.randn(1, 8, 8, generator=g, dtype=torch.float64))
            ).requires_grad_()
    valid = torch.rand(1, 8, 8, generator=g) > 0.2
    assert torch.autograd.gradcheck(lambda x: depth_gradient_loss(x, gt, valid), (pred,))


# --------------------------------------------------------------------- weight decay groups
def test_weight_decay_skips_norms_biases_and_tokens():
    from gush3r.foundation import Human3R

    net = Human3R.from_preset("tiny")
    named = dict(net.named_parameters())
    for name in ("register_tokens.weight", "pose_token", "backbone.encoder.cls_token",
                 "backbone.encoder.pos_embed", "pose_retriever.mem", "enc_norm.weight",
                 "enc_blocks.0.attn.qkv.bias"):
        assert not decays(name, named[name]), name
    for name in ("enc_blocks.0.attn.qkv.weight", "patch_embed.proj.weight",
                 "downstream_head.mlp_classif.0.weight", "decoder_embed.weight"):
        assert decays(name, named[name]), name
    decayed, kept = param_groups(net, 0.05)
    assert decayed["weight_decay"] == 0.05 and kept["weight_decay"] == 0.0
    assert len(decayed["params"]) + len(kept["params"]) == len(named)
    (single,) = param_groups(net, 0.05, exclude=False)
    assert len(single["params"]) == len(named)


def test_adamw_with_the_groups_leaves_a_bias_undecayed():
    lin = torch.nn.Linear(3, 2)
    torch.nn.init.normal_(lin.bias, generator=torch.Generator().manual_seed(0))
    w0, b0 = lin.weight.detach().clone(), lin.bias.detach().clone()
    opt = torch.optim.AdamW(param_groups(lin, 0.5), lr=0.1)
    lin.weight.grad = torch.zeros_like(lin.weight)
    lin.bias.grad = torch.zeros_like(lin.bias)
    opt.step()
    assert torch.equal(lin.bias, b0)  # no gradient, no decay
    assert torch.allclose(lin.weight, w0 * (1 - 0.1 * 0.5))


# ----------------------------------------------------------------------------- confidence
def _auroc_pairs(conf, err):
    """P(conf_good > conf_bad) + P(tie) / 2 over every (good, bad) pair, float64 loops."""
    good = err <= err.median()
    cg, cb = conf[good].double(), conf[~good].double()
    gt = (cg[:, None] > cb[None]).double() + 0.5 * (cg[:, None] == cb[None]).double()
    return float(gt.mean())


def test_confidence_auroc_equals_the_pairwise_count():
    g = torch.Generator().manual_seed(21)
    err = torch.rand(301, generator=g)
    conf = (1 - err + 0.4 * torch.randn(301, generator=g)).round(decimals=1)  # with ties
    got = confidence_auroc(conf, err)
    assert got == pytest.approx(_auroc_pairs(conf, err), abs=1e-12)
    assert 0.6 < got < 1.0
    assert confidence_auroc(-err, err) == pytest.approx(1.0)
    assert confidence_auroc(err, err) == pytest.approx(0.0)
    assert confidence_auroc(torch.ones(301), err) == pytest.approx(0.5)
    assert math.isnan(confidence_auroc(conf, torch.ones(301)))
    with pytest.raises(ValueError, match="finite"):
        confidence_auroc(torch.tensor([1.0, math.nan]), torch.tensor([0.1, 0.2]))


def test_confidence_sweep_keeps_the_most_confident():
    g = torch.Generator().manual_seed(22)
    err = torch.rand(1000, generator=g, dtype=torch.float64)
    conf = 2 - err  # perfectly ranked
    rows = confidence_sweep(conf, err, (1.0, 0.5))
    assert rows[0]["abs_rel_kept"] == pytest.approx(float(err.mean()))
    assert math.isnan(rows[0]["abs_rel_dropped"])
    order = err.sort().values
    assert rows[1]["abs_rel_kept"] == pytest.approx(float(order[:500].mean()))
    assert rows[1]["abs_rel_dropped"] == pytest.approx(float(order[500:].mean()))
    assert rows[1]["threshold"] == pytest.approx(float(2 - order[499]))
    assert int((conf >= rows[1]["threshold"]).sum()) == 500
    with pytest.raises(ValueError, match="fractions"):
        confidence_sweep(conf, err, (0.0,))


@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    pytest.importorskip("anny")
    from gush3r.body import AnnyBody
    from gush3r.data.sequence import Sequence
    from gush3r.data.synth import generate_sequence

    root = tmp_path_factory.mktemp("recipe")
    path = generate_sequence(root / "seq_a", num_frames=5, width=128, height=96, seed=24,
                             people=(2, 2), body=AnnyBody(), scene_kind="room")
    return Sequence(path)


def test_video_depth_scores_a_meaningful_confidence(synth, monkeypatch):
    """An oracle whose depth is wrong on a random third of the pixels, which it marks with a
    low confidence: the AUROC is 1, and keeping the confident two thirds drops the error."""
    from gush3r.eval.video_depth import video_depth
    from gush3r.stream import OraclePrior
    from gush3r.stream.model import Gush3rModel, load_model

    class NoisyOracle(OraclePrior):
        def step(self, index, state):
            pf, state = super().step(index, state)
            g = torch.Generator().manual_seed(100 + int(index))
            bad = torch.rand(pf.conf_self.shape, generator=g) < 1 / 3
            pf.pts_self = pf.pts_self * torch.where(bad, 1.5, 1.0)[..., None]
            conf = torch.where(bad, 1.2, 3.0)
            pf.conf_self, pf.conf_world = conf, conf.clone()
            return pf, state

    m = load_model(oracle=True, image_size=128)
    monkeypatch.setattr(Gush3rModel, "prior_for",
                        lambda self, s: NoisyOracle(s, self.prior, self.body_model))
    r = video_depth(m, [synth], align="metric", render=False)  # no scale: errors 0 or 0.5
    c = r["confidence"]
    assert c["auroc"] == pytest.approx(1.0) and c["auroc_world"] == pytest.approx(1.0)
    rows = {row["keep"]: row for row in c["sweep_world"]}
    assert rows[0.5]["abs_rel_kept"] < 1e-6 < rows[1.0]["abs_rel_kept"]
    assert rows[1.0]["abs_rel_kept"] == pytest.approx(r["prior"]["abs_rel"], rel=0.05)


# ------------------------------------------------------------------ warm start, validation
def test_warm_start_loads_the_shipped_prior_exactly(body):
    from gush3r.foundation import Human3R
    from gush3r.foundation.human3r import shipped_pretrained
    from gush3r.train.prior_run import warm_start

    if "tiny" not in shipped_pretrained():
        pytest.skip("no shipped tiny weights")
    net = Human3R.from_preset("tiny", body_model=body, seed=1)
    warm_start(net, "tiny")
    ref = Human3R.from_pretrained("tiny")
    for k, v in ref.state_dict().items():
        assert torch.equal(net.state_dict()[k], v), k
    assert net.cfg.nms_kernel == TINY.nms_kernel  # the run keeps its own rules
    other = Human3R(replace(TINY, dec_depth=2))
    with pytest.raises(ValueError, match="differs in dec_depth"):
        warm_start(other, "tiny")
    with pytest.raises(FileNotFoundError, match="neither"):
        warm_start(net, "/nonexistent/prior.safetensors")


def test_stream_metrics_score_the_inference_path(synth, body):
    """The validation's streaming scores are the test protocol's on the same frames."""
    from gush3r.eval.video_depth import prior_stream_scores, video_depth
    from gush3r.foundation import Human3R
    from gush3r.stream.model import Gush3rModel
    from gush3r.stream.reconstructor import StreamingReconstructor

    net = Human3R.from_pretrained("tiny", body_model=body).eval()
    got = prior_stream_scores(net, body, [synth], frames=3)
    ref = video_depth(Gush3rModel(net, None, None, body), [synth], align="median", max_frames=3,
                      render=False)
    assert got["abs_rel_median"] == pytest.approx(ref["prior"]["abs_rel"])
    assert got["ate"] == pytest.approx(ref["camera"]["ate"])
    assert ref["people"]["tp"] + ref["people"]["fn"] > 0  # people to find in these frames
    assert got["recall"] == pytest.approx(ref["people"]["recall"])
    assert got["mpjpe"] == pytest.approx(ref["people"]["mpjpe"])
    assert 0 <= got["conf_auroc"] <= 1
    assert set(got) >= {"abs_rel_metric", "delta_median", "delta_metric", "precision",
                        "mpjpe"}
    with pytest.raises(ValueError, match="no decoders"):
        StreamingReconstructor.from_model(Gush3rModel(net, None, None, body), net)


def test_train_prior_warm_start_is_recorded_and_resumes(tmp_path, synth):
    from gush3r.cli import main
    from gush3r.foundation import Human3R
    from gush3r.foundation.human3r import shipped_pretrained
    from gush3r.train.checkpoint import load_checkpoint

    if "tiny" not in shipped_pretrained():
        pytest.skip("no shipped tiny weights")
    run = tmp_path / "run"
    args = ["train", "prior", "--out", str(run), "--data", str(synth.path.parent), "--steps",
            "2", "--set", "batch_size=1", "--set", "task.clip_min=2", "--set",
            "task.clip_max=2", "--set", "warmup_steps=1", "--set", "lr=1e-12", "--no-progress"]
    assert main([*args, "--init", "tiny", "--stop-at", "1"]) == 0
    saved = json.loads((run / "config.json").read_text())
    assert saved["task"]["init"] == "tiny" and saved["decay_exclusions"] is True
    sd = load_checkpoint(run / "checkpoint.pt")["model"]
    ref = Human3R.from_pretrained("tiny").state_dict()["enc_blocks.0.attn.qkv.weight"]
    # a learning rate of 1e-12: the weights are the shipped ones after one step
    assert torch.allclose(sd["model.enc_blocks.0.attn.qkv.weight"], ref, atol=1e-6)
    assert main([*args, "--resume"]) == 0  # the recorded warm start needs no --init again
    assert load_checkpoint(run / "checkpoint.pt")["step"] == 2
    assert main(["train", "prior", "--out", str(tmp_path / "r2"), "--data",
                 str(synth.path.parent), "--init", str(tmp_path / "missing.safetensors")]) == 2

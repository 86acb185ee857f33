"""The prior's training task: clip targets (checked against the oracle prior and the body
model), the body branch on given detections, the Anny head translation, the task's loss and
gradients, the curriculum, on-the-fly data, and ``gush3r train prior`` / ``train export``
with a resume, and the shipped weights."""

from __future__ import annotations

import json
from dataclasses import replace

import pytest
import torch
from synth_pairs import two_sequences

from gush3r.foundation import Human3R
from gush3r.foundation.detection import Detections
from gush3r.foundation.human3r import anny_params_from_head, shipped_pretrained
from gush3r.train.prior_data import ClipSpec, PriorClips, clip_length_at, clip_targets
from gush3r.train.prior_task import PriorLoss, PriorTask, PriorTaskConfig


@pytest.fixture(scope="module")
def seq_dir(tmp_path_factory, body):
    return two_sequences(tmp_path_factory.mktemp("prior_data"), body,
                         (128, 96, 31, 2, "room"), (160, 120, 32, 1, "open"))


@pytest.fixture(scope="module")
def seq_a(seq_dir):
    from gush3r.data.sequence import Sequence

    return Sequence(seq_dir / "a")


SPEC = ClipSpec(length=4, image_size=128)


def test_clip_geometry_matches_the_oracle_prior(seq_a, body):
    from gush3r.stream import OraclePrior

    clip = clip_targets(seq_a, [0, 1, 2, 3], SPEC, body)
    assert clip["img"].shape == (4, 3, 96, 128) and clip["img_mhmr"].shape == (4, 3, 224, 224)
    fm = Human3R.from_preset("tiny", body_model=body)
    oracle = OraclePrior(seq_a, fm, body)
    state = oracle.init_state()
    for t in range(4):
        pf, state = oracle.step(t, state)
        v = clip["valid"][t]
        assert torch.equal(v, pf.conf_self[0] > 1)
        assert torch.allclose(clip["pts_self"][t][v], pf.pts_self[0][v].float(), atol=1e-4)
        assert torch.allclose(clip["pts_world"][t][v], pf.pts_world[0][v].float(), atol=1e-4)
        assert torch.allclose(clip["c2w"][t], pf.c2w[0].float(), atol=1e-5)
        assert torch.allclose(clip["K"][t], pf.K[0].float(), atol=1e-4)
    assert torch.allclose(clip["c2w"][0], torch.eye(4), atol=1e-6)


def test_resized_clip_depth_comes_from_the_nearest_source_pixel(seq_dir, body):
    from gush3r.data.sequence import Sequence

    seq = Sequence(seq_dir / "b")  # 160x120 -> the network's 128x96
    clip = clip_targets(seq, [2, 3], SPEC, body)
    assert clip["img"].shape[-2:] == (96, 128)
    fr = seq.frame(2)
    K0 = fr.K
    pts = clip["pts_self"][0][clip["valid"][0]].double()
    uv = pts[:, :2] / pts[:, 2:] * torch.stack([K0[0, 0], K0[1, 1]]) + K0[:2, 2]
    col, row = uv[:, 0].floor().long(), uv[:, 1].floor().long()
    assert torch.allclose(fr.depth[row, col].double(), pts[:, 2], rtol=1e-5)
    # the mask in the human branch's square covers as much, scaled by the fit (128 -> 224)
    inst = (fr.instance_mask > 0).float().sum() * (128 / 160) ** 2 * (224 / 128) ** 2
    assert abs(float(clip["mask"][0].sum()) - float(inst)) < 0.15 * float(inst) + 20


def test_people_targets_are_the_heads_cells_and_camera_frame_bodies(seq_a, body):
    clip = clip_targets(seq_a, [0, 1, 2, 3], SPEC, body)
    head_j = body.joint_names.index("head")
    total = 0
    for t, people in enumerate(clip["people"]):
        fr = seq_a.frame(t)
        w2c = torch.linalg.inv(fr.c2w)
        k = people["cell"].shape[0]
        total += k
        assert (people["offset"].abs() <= 0.5 + 1e-6).all()
        if not k:
            continue
        from gush3r.body.base import BodyParams

        params = BodyParams(people["rotations"], people["shape"],
                            torch.zeros(k, 0), people["translation"], "anny")
        out = body(params)
        assert torch.allclose(out.joints[:, head_j], people["head"], atol=1e-4)
        # the same people posed in the world and moved into the camera
        world = {b.person_id: b for b in fr.bodies}
        cams = []
        for b in world.values():
            o = body(b.params)
            A = (w2c @ b.model_to_world.double()).float()
            cams.append(o.joints[0, head_j] @ A[:3, :3].T + A[:3, 3])
        for h in people["head"]:
            assert min(float((h - c).norm()) for c in cams) < 1e-4
        # cell and offset give back the head's pixel in the padded square
        K = clip["K"][t]
        uv = people["head"][:, :2] / people["head"][:, 2:] * torch.stack([K[0, 0], K[1, 1]]) \
            + K[:2, 2]
        back = (people["cell"].flip(-1) + 0.5 + people["offset"]) * 14 * (128 / 224) \
            - torch.tensor([0.0, 16.0])  # 128x96 sits 16 px below the square's top
        assert torch.allclose(back, uv, atol=1e-3)
    assert total >= 4  # two people, four frames: most of them seen


def test_body_branch_on_given_detections(seq_a, body):
    torch.manual_seed(0)
    net = Human3R.from_preset("tiny", body_model=body)
    clip = clip_targets(seq_a, [0], SPEC, body)
    s, m = net.initial_state(1)
    with torch.no_grad():
        free = net.forward_frame(clip["img"][:1], clip["img_mhmr"][:1], s, m, fresh=True)
        same = net.forward_frame(clip["img"][:1], clip["img_mhmr"][:1], s, m, fresh=True,
                                 detections=free.detections)
        cell = torch.tensor([[2, 3], [5, 1], [0, 7]])
        forced = net.forward_frame(
            clip["img"][:1], clip["img_mhmr"][:1], s, m, fresh=True,
            detections=Detections(torch.zeros(3, dtype=torch.int64), cell[:, 0], cell[:, 1],
                                  torch.ones(3)))
    assert torch.equal(free.dense.pts3d_self, same.dense.pts3d_self)
    assert torch.equal(free.detections.score, same.detections.score)
    assert forced.n_humans == 3 and forced.body.rotmat.shape[:2] == (1, 3)
    n = net.cfg.dino_grid
    raw = forced.det_scores_raw[0, :, 0].reshape(n, n)
    assert torch.equal(forced.detections.score, raw[cell[:, 0], cell[:, 1]])


def test_anny_head_translation_puts_the_head_there(body):
    g = torch.Generator().manual_seed(4)
    k = 3
    rot = torch.linalg.matrix_exp(
        (lambda w: torch.stack([torch.zeros_like(w[..., 0]), -w[..., 2], w[..., 1], w[..., 2],
                                torch.zeros_like(w[..., 0]), -w[..., 0], -w[..., 1], w[..., 0],
                                torch.zeros_like(w[..., 0])], -1).reshape(*w.shape[:-1], 3, 3))(
            0.3 * torch.randn(k, body.num_joints, 3, generator=g)))
    shape = torch.rand(k, 6, generator=g)
    head = torch.randn(k, 3, generator=g) + torch.tensor([0.0, 0.0, 4.0])
    head.requires_grad_(True)
    p = anny_params_from_head(body, rot, shape, torch.zeros(k, 0), head)
    out = body(p)
    i = body.joint_names.index("head")
    assert torch.allclose(out.joints[:, i], head, atol=1e-5)
    out.vertices.sum().backward()
    assert torch.isfinite(head.grad).all() and head.grad.abs().sum() > 0


def test_task_loss_is_finite_and_reaches_every_trained_part(seq_dir, body):
    clips = PriorClips(seq_dir, SPEC, body_model=body)
    assert len(clips) == 2 * 3  # starts 0, 2, 4 of 8 frames for 4-frame clips
    frames = clips.frames_of(0, 8)
    steps = {b - a for a, b in zip(frames, frames[1:], strict=False)}
    assert frames[0] == 0 and len(frames) == 4 and len(steps) == 1 and steps <= {1, 2}
    net = Human3R.from_preset("tiny", body_model=body).train()
    task = PriorTask(net, body, PriorTaskConfig(clip_min=2, clip_max=3))
    loss_fn = PriorLoss(task)
    loss_fn.set_step(0)
    assert task.clip_length == 2
    loss, logs = loss_fn(task, [clips[0], clips[3]])
    assert torch.isfinite(loss) and logs["clip_length"] == 2 and logs["people"] > 0
    for term in ("self", "world", "self_metric", "pose", "rgb", "score", "mask", "rotation",
                 "joints_cam", "joints_2d", "head", "offset"):
        assert term in logs and logs[term] == logs[term]
    # the first T frames of a longer stream score as a T-frame stream (the validation reuses
    # one full-length pass per clip)
    with torch.no_grad():
        batch = [clips[0], clips[3]]
        longer = [task.run_clip(c, 4) for c in batch]
        again, logs2 = task.losses(batch, longer, 2)
    assert torch.allclose(again, loss.detach(), rtol=1e-5)
    assert logs2.keys() == logs.keys()
    loss.backward()
    for part in ("enc_blocks.0", "dec_blocks.3", "dec_blocks_state.0", "pose_retriever",
                 "downstream_head.dpt_self", "downstream_head.dpt_cross",
                 "downstream_head.dpt_rgb", "downstream_head.pose_head",
                 "downstream_head.mlp_classif", "downstream_head.mlp_offset",
                 "downstream_head.mlp_msk", "downstream_head.decpose",
                 "downstream_head.deccam", "backbone"):
        grads = [p.grad for n, p in net.named_parameters() if n.startswith(part)]
        assert grads and any(g is not None and g.abs().sum() > 0 for g in grads), part


def test_validation_scores_and_images(seq_a, body):
    from gush3r.eval.video_depth import prior_stream_scores
    from gush3r.train.prior_run import _val_fn

    net = Human3R.from_preset("tiny", body_model=body).eval()
    task = PriorTask(net, body, PriorTaskConfig(clip_min=2, clip_max=3))
    task.clip_length = 2
    clips = [clip_targets(seq_a, [0, 1, 2], SPEC, body), clip_targets(seq_a, [3, 4, 5], SPEC, body)]
    with torch.no_grad():
        scalars, images = _val_fn(task, clips, [seq_a], 0, prior_stream_scores)(task, 0)
        _, first = task([clips[0]])
        _, second = task([clips[1]])
    assert scalars["self"] == pytest.approx((first["self"] + second["self"]) / 2, rel=1e-5)
    rel = []
    for c in clips:  # median-aligned AbsRel per frame, written out here
        with torch.no_grad():
            out = task.run_clip(c, 3)
        for t in range(3):
            v = c["valid"][t]
            p, g = out["pts_self"][t, ..., 2][v], c["pts_self"][t, ..., 2][v]
            p = p * g.median() / p.median().clamp(min=1e-6)  # untrained: medians may be <= 0
            rel.append(float(((p - g).abs() / g).mean()))
    assert scalars["depth_abs_rel"] == pytest.approx(sum(rel) / len(rel), rel=1e-5)
    assert not any(k.startswith("stream_") for k in scalars)  # val_frames=0: clips only
    with torch.no_grad():
        streamed, _ = _val_fn(task, clips, [seq_a], 2, prior_stream_scores)(task, 0)
        unscored, _ = _val_fn(task, clips, [seq_a], 2, None)(task, 0)
    assert {"stream_abs_rel_median", "stream_ate", "stream_recall", "stream_precision",
            "stream_mpjpe", "stream_conf_auroc"} <= set(streamed)
    assert streamed["self"] == scalars["self"]
    assert not any(k.startswith("stream_") for k in unscored)  # no protocol given: clips only
    assert images["val/depth_pred_gt"].shape == (96, 256, 3)
    assert images["val/rgb_pred_gt"].shape == (96, 256, 3)


def test_curriculum():
    assert [clip_length_at(s, 4, 8, 100) for s in (0, 19, 20, 50, 99, 100, 500)] == \
        [4, 4, 5, 6, 8, 8, 8]
    assert clip_length_at(0, 4, 8, 0) == 8
    with pytest.raises(ValueError, match="clip_min"):
        PriorTaskConfig(clip_min=5, clip_max=4)
    with pytest.raises(ValueError, match="w_rgb"):
        PriorTaskConfig(w_rgb=-1.0)


def test_on_the_fly_clips_generate_once(tmp_path, body):
    clips = PriorClips(None, ClipSpec(length=2, image_size=64), generate=2, cache=tmp_path,
                       frames=4, size=(64, 48), people=(1, 1), body_model=body)
    assert len(clips) == 2 * 2
    assert not any(tmp_path.iterdir())  # nothing generated before it is read
    c = clips[2]
    assert c["img"].shape == (2, 3, 48, 64)
    made = sorted(p.name for p in tmp_path.iterdir())
    assert made == ["seq_0000001"]
    stamp = (tmp_path / made[0] / "meta.json").stat().st_mtime_ns
    PriorClips(None, ClipSpec(length=2, image_size=64), generate=2, cache=tmp_path, frames=4,
               size=(64, 48), people=(1, 1), body_model=body)[3]
    assert (tmp_path / made[0] / "meta.json").stat().st_mtime_ns == stamp  # read back
    with pytest.raises(ValueError, match="data folder"):
        PriorClips(None, ClipSpec())
    with pytest.raises(FileNotFoundError, match="does not exist"):
        PriorClips(tmp_path / "nope", ClipSpec())


def test_train_prior_command_resumes_and_exports(tmp_path, seq_dir):
    from gush3r.cli import main
    from gush3r.train.checkpoint import load_checkpoint

    run = tmp_path / "run"
    args = ["train", "prior", "--out", str(run), "--data", str(seq_dir), "--steps", "3",
            "--set", "batch_size=1", "--set", "task.clip_min=2", "--set", "task.clip_max=2",
            "--set", "warmup_steps=1", "--set", "log_every=1", "--set", "task.preset=tiny",
            "--no-progress"]
    assert main([*args, "--stop-at", "2"]) == 0
    assert load_checkpoint(run / "checkpoint.pt")["step"] == 2
    assert main([*args, "--resume"]) == 0
    rows = [json.loads(x) for x in (run / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows if r["split"] == "train"] == [1, 2, 3]
    assert all(r["clip_length"] == 2 for r in rows)
    # a resume takes the run's own settings: no --set again, and --steps extends it (the
    # defaults derived from --steps, the curriculum's length, stay the run's)
    assert main(["train", "prior", "--out", str(run), "--data", str(seq_dir), "--resume",
                 "--steps", "4", "--no-progress"]) == 0
    rows = [json.loads(x) for x in (run / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows if r["split"] == "train"] == [1, 2, 3, 4]
    assert json.loads((run / "config.json").read_text())["task"]["clip_max"] == 2
    # a setting that differs is still refused, named with both values
    assert main(["train", "prior", "--out", str(run), "--data", str(seq_dir), "--resume",
                 "--steps", "5", "--set", "lr=0.5", "--no-progress"]) == 2
    dst = tmp_path / "prior.safetensors"
    assert main(["train", "export", str(run), str(dst)]) == 0
    model = Human3R.from_official(dst)
    assert model.stream.image_size == 256  # the tiny layout's size, read from the file's config
    sd = load_checkpoint(run / "checkpoint.pt")["model"]
    w = sd["model.enc_blocks.0.attn.qkv.weight"]
    got = model.state_dict()["enc_blocks.0.attn.qkv.weight"]
    assert got.dtype == torch.float32
    assert torch.equal(got, w.half().float())
    assert main(["train", "prior", "--out", str(tmp_path / "r2"), "--data",
                 str(tmp_path / "missing")]) == 2
    assert main(["train", "prior", "--out", str(tmp_path / "r3"), "--data", str(seq_dir),
                 "--set", "task.clip_max=0"]) == 2


def test_train_prior_under_torchrun_two_processes(tmp_path, seq_dir):
    """Two gloo processes, one clip each: people in one process's clip and not in the
    other's must not break the gradient or the logged values' exchange."""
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
           "--master_port", str(port), "-m", "gush3r.cli", "--threads", "1", "train", "prior",
           "--out", str(out), "--data", str(seq_dir), "--steps", "2", "--set", "batch_size=1",
           "--set", "task.clip_min=2", "--set", "task.clip_max=2", "--set", "log_every=1",
           "--set", "warmup_steps=1", "--no-progress"]
    r = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    rows = [json.loads(x) for x in (out / "log.jsonl").read_text().splitlines()]
    assert [x["step"] for x in rows] == [1, 2]
    assert all(set(x) == set(rows[0]) for x in rows) and "joints_cam" in rows[0]


@pytest.mark.skipif("tiny" not in shipped_pretrained(), reason="no shipped tiny weights")
def test_shipped_tiny_weights_load_and_stream(seq_a, body):
    model = Human3R.from_pretrained("tiny", body_model=body)
    assert model.cfg.body.model == "anny" and model.stream.image_size == 256
    assert next(model.parameters()).dtype == torch.float32
    prior, state = model.step(seq_a.frame(0).rgb)
    assert torch.isfinite(prior.pts_self).all()
    with pytest.raises(ValueError, match="no shipped weights"):
        Human3R.from_pretrained("672S")


def test_preset_names_of_layouts():
    from gush3r.foundation.presets import PRESETS, image_size_for, preset_name_of

    for name, cfg in PRESETS.items():
        assert preset_name_of(cfg) == name
    other = replace(PRESETS["tiny"], dec_depth=2)
    assert preset_name_of(other) is None and image_size_for(other) == 512
    assert image_size_for(PRESETS["tiny"]) == 256


def test_task_refuses_a_smplx_head(body):
    net = Human3R(replace(Human3R.from_preset("tiny").cfg,
                          body=replace(Human3R.from_preset("tiny").cfg.body, model="smplx")))
    with pytest.raises(ValueError, match="Anny"):
        PriorTask(net, body, PriorTaskConfig())


def test_augmented_clips_change_the_images_only(seq_dir, body):
    from gush3r.data.augment import PhotoAugment

    spec = replace(SPEC, augment=PhotoAugment(p=1.0))
    plain = PriorClips(seq_dir, SPEC, body_model=body, seed=3)
    aug = PriorClips(seq_dir, spec, body_model=body, seed=3)
    assert plain.look_of(0) is None
    look = aug.look_of(0)
    assert look == aug.look_of(0) and look != aug.look_of(1)  # one look per clip, drawn anew
    a, b = plain[0], aug[0]
    assert a["source"] == b["source"]
    assert not torch.equal(a["img"], b["img"]) and not torch.equal(a["img_mhmr"], b["img_mhmr"])
    assert a["img"].shape == b["img"].shape and float(b["img"].abs().max()) <= 1.0
    for k in ("pts_self", "pts_world", "valid", "c2w", "K", "mask"):
        assert torch.equal(a[k], b[k]), k
    for pa, pb in zip(a["people"], b["people"], strict=True):
        for k in pa:
            assert torch.equal(pa[k], pb[k]), k
    assert PriorTaskConfig(augment=0.5).augment == 0.5
    with pytest.raises(ValueError, match="augment"):
        PriorTaskConfig(augment=2.0)

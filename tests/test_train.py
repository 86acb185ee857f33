"""The training framework: schedule, config and overrides, checkpoints (atomic, bit-for-bit
resume), DDP with two CPU processes under torchrun equal to one process with the doubled
batch, and the errors that stop a run."""

from __future__ import annotations

import json
import math
import os
import socket
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest
import torch

from gush3r.train import (
    TrainConfig,
    Trainer,
    apply_overrides,
    train_config_from_dict,
    train_config_to_dict,
    warmup_cosine,
)
from gush3r.train import checkpoint as ckpt_mod

sys.path.insert(0, str(Path(__file__).parent))
from train_toy import ToyData, toy_config, toy_loss, toy_model  # noqa: E402


def test_warmup_cosine_schedule():
    c = TrainConfig(steps=110, warmup_steps=10, min_lr_ratio=0.1)
    assert warmup_cosine(0, c) == pytest.approx(0.1)
    assert warmup_cosine(9, c) == pytest.approx(1.0)
    assert warmup_cosine(10, c) == pytest.approx(1.0)
    assert warmup_cosine(60, c) == pytest.approx(0.1 + 0.9 * 0.5)  # half way: cos = 0
    assert warmup_cosine(110, c) == pytest.approx(0.1)
    assert warmup_cosine(500, c) == pytest.approx(0.1)
    assert warmup_cosine(0, TrainConfig(steps=5, warmup_steps=0)) == pytest.approx(1.0)


@dataclass(frozen=True)
class _Task:
    clip_length: int = 4
    size: tuple[int, int] = (256, 192)
    name: str | None = None


def test_config_validation_and_overrides():
    with pytest.raises(ValueError, match=r"TrainConfig.lr = -1.0: must be a finite number > 0"):
        TrainConfig(lr=-1.0)
    with pytest.raises(ValueError, match="precision"):
        TrainConfig(precision="fp8")
    c = TrainConfig(task=_Task())
    d = apply_overrides(c, ["lr=3e-4", "steps=20", "betas=0.8,0.9", "task.clip_length=6",
                            "task.size=128,96", "task.name=x"])
    assert (d.lr, d.steps, d.betas) == (3e-4, 20, (0.8, 0.9))
    assert d.task == _Task(6, (128, 96), "x") and c.task == _Task()  # frozen: a copy
    with pytest.raises(ValueError, match="no setting 'lrr' in TrainConfig"):
        apply_overrides(c, ["lrr=1"])
    with pytest.raises(ValueError, match="override steps: 'ten' is not a int"):
        apply_overrides(c, ["steps=ten"])
    with pytest.raises(ValueError, match=r"TrainConfig.steps = 0: must be >= 1"):
        apply_overrides(c, ["steps=0"])
    with pytest.raises(ValueError, match="must look like name=value"):
        apply_overrides(c, ["lr"])
    back = train_config_from_dict(json.loads(json.dumps(train_config_to_dict(d))), _Task)
    assert back == d


def _trainer(tmp_path, steps, resume=False, batch=4, **kw):
    return Trainer(toy_model(), toy_loss, ToyData(), toy_config(batch, steps, **kw),
                   tmp_path, resume=resume, progress=False)


def test_resume_continues_bit_for_bit(tmp_path):
    straight = _trainer(tmp_path / "a", 10)
    h10 = straight.fit()
    first = _trainer(tmp_path / "b", 10)
    h5 = first.fit(stop_at=5)
    assert (tmp_path / "b" / "checkpoint.pt").is_file()
    second = _trainer(tmp_path / "b", 10, resume=True)
    assert second.step == 5
    h5b = second.fit()
    assert [h["loss"] for h in h5 + h5b] == [h["loss"] for h in h10]
    for (k, a), b in zip(straight.model.state_dict().items(),
                         second.model.state_dict().values(), strict=True):
        assert torch.equal(a, b), k
    # 16 batches of 4 per epoch: 10 steps stay in epoch 0
    assert (second.epoch, second.batch) == (0, 10)
    logged = [json.loads(line) for line in (tmp_path / "b" / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in logged] == list(range(1, 11))
    cfg = json.loads((tmp_path / "b" / "config.json").read_text())
    assert cfg["steps"] == 10 and cfg["seed"] == 5


def test_resume_refuses_other_settings_and_epochs_roll_over(tmp_path):
    _trainer(tmp_path, 3).fit()
    with pytest.raises(ValueError, match=r"other settings \(lr \S+ \(asked 0\.01\)\)"):
        Trainer(toy_model(), toy_loss, ToyData(), apply_overrides(toy_config(4, 6), ["lr=1e-2"]),
                tmp_path, resume=True, progress=False)
    from gush3r.train.trainer import _differences

    # a nested setting is named by its own differing fields
    assert _differences({"lr": 1, "task": {"a": 1, "b": 2}}, {"lr": 2, "task": {"a": 1, "b": 3}},
                        ["lr", "task"]) == ["lr 1 (asked 2)", "task.b 2 (asked 3)"]
    t = _trainer(tmp_path / "long", 20, batch=8)  # 8 batches of 8 per epoch
    t.fit()
    assert (t.epoch, t.batch) == (2, 4)


def test_nan_loss_stops_naming_the_step(tmp_path):
    def bad(model, batch):
        loss, logs = toy_loss(model, batch)
        return loss * float("nan"), logs

    t = Trainer(toy_model(), bad, ToyData(), toy_config(4, 3), tmp_path, progress=False)
    with pytest.raises(FloatingPointError, match=r"step 0: the loss is nan \(mse="):
        t.fit()


def test_bad_inputs_are_named(tmp_path):
    with pytest.raises(ValueError, match="fewer than one global batch"):
        Trainer(toy_model(), toy_loss, ToyData(n=3), toy_config(4, 3), tmp_path)
    frozen = toy_model().requires_grad_(False)
    with pytest.raises(ValueError, match="no trainable parameters"):
        Trainer(frozen, toy_loss, ToyData(), toy_config(4, 3), tmp_path)
    with pytest.raises(FileNotFoundError, match="nothing.pt"):
        ckpt_mod.load_checkpoint(tmp_path / "nothing.pt")
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="junk.pt: not a readable"):
        ckpt_mod.load_checkpoint(junk)


def test_a_crash_while_checkpointing_keeps_the_previous_checkpoint(tmp_path, monkeypatch):
    t = _trainer(tmp_path, 2)
    t.fit()
    before = (tmp_path / "checkpoint.pt").read_bytes()
    real = ckpt_mod.atomic_write_bytes

    def dies_half_way(path, chunks):
        data = b"".join(bytes(c) for c in chunks)

        def gen():
            yield data[: len(data) // 2]
            raise OSError("disk full")

        return real(path, gen())

    monkeypatch.setattr(ckpt_mod, "atomic_write_bytes", dies_half_way)
    with pytest.raises(OSError, match="disk full"):
        t.save()
    assert (tmp_path / "checkpoint.pt").read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".")) == []
    monkeypatch.setattr(ckpt_mod, "atomic_write_bytes", real)
    assert ckpt_mod.load_checkpoint(tmp_path / "checkpoint.pt")["step"] == 2


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_two_processes_equal_one_with_the_doubled_batch(tmp_path):
    """torchrun with gloo: 2 processes x batch 2 follow the same loss curve and reach the same
    weights as 1 process x batch 4 (same samples per step, gradients averaged)."""
    script = Path(__file__).parent / "train_toy.py"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MASTER_ADDR": "127.0.0.1"}
    runs = {}
    for name, nproc, batch in (("ddp", 2, 2), ("single", 1, 4)):
        out = tmp_path / name
        cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", str(nproc),
               "--master_port", str(_free_port()), str(script), str(out), str(batch), "6"]
        r = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
        assert r.returncode == 0, r.stderr[-2000:]
        runs[name] = (json.loads((out / "history.json").read_text()),
                      torch.load(out / "final.pt", weights_only=True))
    (ha, wa), (hb, wb) = runs["ddp"], runs["single"]
    assert len(ha) == len(hb) == 6
    for a, b in zip(ha, hb, strict=True):
        assert math.isclose(a, b, rel_tol=1e-5, abs_tol=1e-7), (ha, hb)
    for k in wa:
        torch.testing.assert_close(wa[k], wb[k], atol=1e-5, rtol=1e-5)


def test_time_limit_stops_at_a_checkpoint_and_set_step_sees_every_step(tmp_path):
    class Counting:
        def __init__(self) -> None:
            self.seen: list[int] = []

        def set_step(self, step: int) -> None:
            self.seen.append(step)

        def __call__(self, model, batch):
            return toy_loss(model, batch)

    loss = Counting()
    trainer = Trainer(toy_model(), loss, ToyData(), toy_config(4, 50), tmp_path, progress=False)
    hist = trainer.fit(time_limit_s=0.0)  # the first step passes the limit
    assert len(hist) == 1 and trainer.step == 1
    assert (tmp_path / "checkpoint.pt").is_file()
    again = Trainer(toy_model(), loss, ToyData(), toy_config(4, 50), tmp_path, resume=True,
                    progress=False)
    again.fit(stop_at=4)
    assert loss.seen == [0, 1, 2, 3]  # resumed at step 1, told each step before it runs


def test_validation_logs_scalars_and_writes_its_images(tmp_path):
    from gush3r.io.image import load_image

    seen = []

    def val(model, step):
        seen.append(step)
        img = torch.linspace(0, 1, 8 * 6 * 3).reshape(8, 6, 3)
        return {"score": float(step)}, {"val/render_target": img}

    t = Trainer(toy_model(), toy_loss, ToyData(), toy_config(4, 4, val_every=2), tmp_path,
                val_fn=val, progress=False)
    t.fit()
    assert seen == [2, 4]
    rows = [json.loads(x) for x in (tmp_path / "log.jsonl").read_text().splitlines()]
    assert [r["score"] for r in rows if r["split"] == "val"] == [2.0, 4.0]
    png = tmp_path / "images" / "val_render_target" / "step_0000004.png"
    back = load_image(png)
    assert back.shape == (8, 6, 3)
    assert torch.allclose(back, torch.linspace(0, 1, 144).reshape(8, 6, 3), atol=1 / 255)

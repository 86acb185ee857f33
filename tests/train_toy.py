"""A toy task for the training framework's tests: a small MLP with dropout regressing a
fixed random function of seeded inputs; a dataset whose samples draw noise from the global
generator (so resuming must restore it). Run by torchrun in tests/test_train.py:

    python -m torch.distributed.run --nproc_per_node 2 tests/train_toy.py OUT BATCH STEPS
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import torch
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from gush3r.train import TrainConfig, Trainer  # noqa: E402


class ToyData(torch.utils.data.Dataset):
    def __init__(self, n: int = 64, seed: int = 3, noise: float = 0.01) -> None:
        self.noise = noise
        g = torch.Generator().manual_seed(seed)
        self.x = torch.randn(n, 4, generator=g)
        w = torch.randn(4, 2, generator=g)
        self.y = torch.tanh(self.x @ w)

    def __len__(self) -> int:
        return len(self.x)

    def __getitem__(self, i: int):
        x = self.x[i] + self.noise * torch.randn(4) if self.noise else self.x[i]
        return {"x": x, "y": self.y[i]}


def toy_model(seed: int = 0) -> nn.Module:
    torch.manual_seed(seed)
    return nn.Sequential(nn.Linear(4, 32), nn.GELU(), nn.Dropout(0.1), nn.Linear(32, 2))


def toy_loss(model: nn.Module, batch: dict) -> tuple[torch.Tensor, dict[str, float]]:
    err = model(batch["x"]) - batch["y"]
    loss = err.square().mean()
    return loss, {"mse": float(loss.detach())}


def toy_config(batch: int, steps: int, **kw) -> TrainConfig:
    return TrainConfig(steps=steps, batch_size=batch, lr=3e-3, warmup_steps=2,
                       checkpoint_every=0, log_every=1, seed=5, **kw)


def main() -> None:
    out, batch, steps = Path(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3])
    # no random draws across processes (each rank would draw its own noise and dropout masks)
    data = ToyData(noise=0.0)
    model = toy_model()
    model[2].p = 0.0
    trainer = Trainer(model, toy_loss, data, toy_config(batch, steps), out, progress=False)
    hist = trainer.fit()
    if trainer.info.is_main:
        (out / "history.json").write_text(json.dumps([h["loss"] for h in hist]))
        torch.save({k: v for k, v in trainer.model.state_dict().items()}, out / "final.pt")


if __name__ == "__main__":
    main()

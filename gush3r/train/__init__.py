"""Training: one loop for every model gush3r trains (config, checkpoints, torchrun DDP,
logging); the models' own losses and data come with their tasks."""

from gush3r.train.checkpoint import load_checkpoint, save_checkpoint
from gush3r.train.config import (
    TrainConfig,
    apply_overrides,
    config_from_dict,
    config_to_dict,
    train_config_from_dict,
    train_config_to_dict,
)
from gush3r.train.distributed import DistInfo, init_distributed, shutdown_distributed
from gush3r.train.trainer import Trainer, warmup_cosine

__all__ = [
    "DistInfo",
    "TrainConfig",
    "Trainer",
    "apply_overrides",
    "config_from_dict",
    "config_to_dict",
    "train_config_from_dict",
    "train_config_to_dict",
    "init_distributed",
    "load_checkpoint",
    "save_checkpoint",
    "shutdown_distributed",
    "warmup_cosine",
]

"""Input conversion shared by the metric modules: numpy or torch in, a checked tensor out."""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

__all__ = ["as_float64", "as_tensor"]


def as_tensor(x: Tensor | np.ndarray, name: str) -> Tensor:
    """``x`` as a detached tensor (numpy arrays wrapped without a copy); names ``name`` in the
    :class:`TypeError` for anything else."""
    if isinstance(x, np.ndarray):
        x = torch.from_numpy(x)
    if not isinstance(x, Tensor):
        raise TypeError(f"{name} must be a torch.Tensor or numpy array, got {type(x).__name__}")
    return x.detach()


def as_float64(x: Tensor | np.ndarray, name: str, *, finite: bool = False) -> Tensor:
    """``x`` as a float64 tensor; refuses booleans and complex values, and with ``finite``
    NaN or infinite ones, naming ``name``."""
    x = as_tensor(x, name)
    if x.dtype == torch.bool or x.is_complex():
        raise ValueError(f"{name} must be real-valued, got {x.dtype}")
    x = x.to(torch.float64)
    if finite and not bool(torch.isfinite(x).all()):
        raise ValueError(f"{name} has non-finite values")
    return x

"""Gaussians as float64 numpy arrays: what the file writers (:mod:`gush3r.io.ply`,
:mod:`gush3r.io.splat`) convert from, so that every value is rounded once, on the way out."""

from __future__ import annotations

import numpy as np
import torch

from gush3r.gaussians import Gaussians

__all__ = ["gaussian_arrays"]


def gaussian_arrays(gaussians: Gaussians, what: str) -> dict[str, np.ndarray]:
    """The fields of ``gaussians`` (detached, on the CPU) as float64 arrays.

    Args:
        gaussians: the Gaussians (any device and floating dtype).
        what: the caller's name, for the error message.

    Returns:
        ``{field: array}`` for each of :attr:`Gaussians.FIELDS`: ``means (N, 3)``,
        ``quats (N, 4)``, ``scales (N, 3)``, ``opacities (N,)``, ``sh (N, K, 3)``.

    Raises:
        TypeError: ``gaussians`` is not a :class:`Gaussians`.
    """
    if not isinstance(gaussians, Gaussians):
        raise TypeError(f"{what}: expected Gaussians, got {type(gaussians).__name__}")
    g = gaussians.detach().to(device="cpu")
    return {name: getattr(g, name).to(torch.float64).numpy() for name in Gaussians.FIELDS}

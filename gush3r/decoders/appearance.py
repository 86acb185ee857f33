"""A person's appearance memory: per body vertex, a visibility-weighted running mean of what
the camera saw there (the pixel's colour and the Human Gaussian Decoder's image features).

Layout of an appearance tensor ``(K, V, 1 + 3 + C)`` (K people, V vertices): channel 0 the
accumulated weight ``w`` (0: never seen), channels 1-3 the mean colour in [0, 1], the rest
the mean features. It has a fixed size per person, whatever the length of the video, and is
saved and resumed with the person's track (:class:`gush3r.stream.tracking.Track`).

An update with this frame's samples ``s`` and weights ``a`` (1 where the vertex is seen,
0 where not): ``mean <- (w mean + a s) / (w + a)``, ``w <- min(w + a, cap)``. Until the cap
it is the plain mean of every sighting; after it, a running average over about the last
``cap`` sightings (a person whose lighting changes is followed). A vertex hidden now keeps
what it was when last seen.
"""

from __future__ import annotations

import torch
from torch import Tensor

from gush3r.typing import Float

__all__ = ["appearance_base", "empty_appearance", "update_appearance"]


def empty_appearance(k: int, vertices: int, features: int, *, device=None,
                     dtype: torch.dtype = torch.float32) -> Float[Tensor, "k V A"]:
    """``(k, V, 4 + features)`` appearance of people never seen (all weights 0)."""
    return torch.zeros(k, vertices, 4 + features, device=device, dtype=dtype)


def update_appearance(previous: Float[Tensor, "K V A"], samples: Float[Tensor, "K V A-1"],
                      weight: Float[Tensor, "K V"], cap: float) -> Float[Tensor, "K V A"]:
    """Fold this frame's samples into the memory (see the module docstring).

    Args:
        previous: ``(K, V, A)`` the appearance so far.
        samples: ``(K, V, A - 1)`` colour and features sampled this frame.
        weight: ``(K, V)`` in [0, 1], how much each sample counts (0: not seen).
        cap: the most weight a vertex accumulates (> 0).
    """
    if cap <= 0:
        raise ValueError(f"update_appearance: cap must be > 0, got {cap}")
    if previous.shape[:-1] != samples.shape[:-1] or previous.shape[-1] != samples.shape[-1] + 1:
        raise ValueError(f"update_appearance: previous {tuple(previous.shape)} and samples "
                         f"{tuple(samples.shape)} do not match (A and A - 1 channels)")
    if weight.shape != previous.shape[:-1]:
        raise ValueError(f"update_appearance: weight must be {tuple(previous.shape[:-1])}, "
                         f"got {tuple(weight.shape)}")
    w0 = previous[..., :1]
    a = weight[..., None].to(samples)
    total = w0 + a
    mean = torch.where(total > 0, (w0 * previous[..., 1:] + a * samples)
                       / total.clamp(min=1e-12), previous[..., 1:])
    return torch.cat((total.clamp(max=cap), mean), dim=-1)


def appearance_base(appearance: Float[Tensor, "K V A"]
                    ) -> tuple[Float[Tensor, "K V A-1"], Float[Tensor, "K V"]]:
    """What the decoder starts from per vertex: the remembered colour and features, and how
    well known they are, ``w / (1 + w)`` in [0, 1). A vertex never seen takes its person's
    weighted mean over the vertices seen (grey with zero features for a person never seen)."""
    w = appearance[..., 0]
    values = appearance[..., 1:]
    wsum = w.sum(-1, keepdim=True)  # (K, 1)
    person = (w[..., None] * values).sum(-2) / wsum.clamp(min=1e-12)  # (K, A-1)
    grey = torch.zeros_like(person)
    grey[..., :3] = 0.5
    person = torch.where(wsum > 0, person, grey)
    base = torch.where(w[..., None] > 0, values, person[:, None, :])
    return base, w / (1 + w)

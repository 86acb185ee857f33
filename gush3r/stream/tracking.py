"""Identities across frames and each person's appearance memory (GUSH3R sec. 3.4).

A detection takes the prior's track id when the prior gives one (Human3R matches its human
tokens); otherwise detections are matched to live tracks by the Hungarian algorithm on a cost
from body parameters (root position, root orientation, shape), with gating: a pair whose
position, rotation or shape difference exceeds its gate cannot match. Each track carries a
memory token ``m_k`` (created from the human decoder's learned initial token, replaced by the
decoder's output every time the person is seen). A track not seen for ``max_missing`` frames is
dropped; until then a person who reappears is re-identified with the same track and memory.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import Tensor


def hungarian(cost: np.ndarray) -> list[tuple[int, int]]:
    """Minimum-cost assignment of a rectangular cost matrix (rows to distinct columns or the
    reverse); returns the matched ``(row, col)`` pairs. O(n^3) shortest augmenting paths."""
    cost = np.asarray(cost, dtype=np.float64)
    if cost.size == 0:
        return []
    transposed = cost.shape[0] > cost.shape[1]
    a = cost.T if transposed else cost
    n, m = a.shape
    INF = float("inf")
    u = np.zeros(n + 1)
    v = np.zeros(m + 1)
    p = np.zeros(m + 1, dtype=np.int64)  # p[j]: row matched to column j (1-based), 0 = none
    way = np.zeros(m + 1, dtype=np.int64)
    for i in range(1, n + 1):
        p[0] = i
        j0 = 0
        minv = np.full(m + 1, INF)
        used = np.zeros(m + 1, dtype=bool)
        while True:
            used[j0] = True
            i0 = p[j0]
            cur = a[i0 - 1] - u[i0] - v[1:]
            free = ~used[1:]
            better = free & (cur < minv[1:])
            minv[1:][better] = cur[better]
            way[1:][better] = j0
            cand = np.where(free, minv[1:], INF)
            j1 = int(np.argmin(cand)) + 1
            delta = cand[j1 - 1]
            used_idx = np.nonzero(used)[0]
            u[p[used_idx]] += delta
            v[used_idx] -= delta
            minv[1:][free] -= delta
            j0 = j1
            if p[j0] == 0:
                break
        while j0:
            j1 = way[j0]
            p[j0] = p[j1]
            j0 = j1
    pairs = [(int(p[j]) - 1, j - 1) for j in range(1, m + 1) if p[j] != 0]
    return [(c, r) for r, c in pairs] if transposed else pairs


@dataclass(frozen=True)
class TrackerConfig:
    """Attributes:
        use_prior_ids: take the prior's track ids when it gives them.
        max_missing: frames a track survives unseen (its memory kept for re-identification).
        gate_position: metres; gate_rotation_deg: degrees; gate_shape: shape-vector distance.
    """

    use_prior_ids: bool = True
    max_missing: int = 60
    gate_position: float = 0.75
    gate_rotation_deg: float = 90.0
    gate_shape: float = 1.0

    def __post_init__(self) -> None:
        if self.max_missing < 0:
            raise ValueError("max_missing must be >= 0")


@dataclass
class Track:
    """One person: id, memory token ``(D,)``, last body summary and when last seen, and the
    appearance memory ``(V, A)`` of the Human Gaussian Decoder's pixel branch (None until
    the decoder has seen them, or without the pixel branch; float16, a fixed size per
    person: :mod:`gush3r.decoders.appearance`)."""

    id: int
    memory: Tensor
    last_seen: int
    position: Tensor
    rotation: Tensor
    shape: Tensor
    prior_id: int | None = None
    appearance: Tensor | None = None


@dataclass
class Observation:
    """What the tracker needs of one detected person (world frame).

    Attributes: position ``(3,)`` root/head position, rotation ``(3, 3)`` root orientation,
    shape ``(S,)``, prior_id: the prior's track id or None.
    """

    position: Tensor
    rotation: Tensor
    shape: Tensor
    prior_id: int | None = None


def rotation_angle(a: Tensor, b: Tensor) -> Tensor:
    """Geodesic angle (radians) between rotations ``(..., 3, 3)``."""
    c = ((a.transpose(-1, -2) @ b).diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2
    return torch.arccos(c.clamp(-1.0, 1.0))


@dataclass
class Tracker:
    """Assigns track ids and holds the memory tokens (see the module docstring)."""

    config: TrackerConfig = field(default_factory=TrackerConfig)
    tracks: dict[int, Track] = field(default_factory=dict)
    next_id: int = 0

    def cost(self, track: Track, obs: Observation) -> float:
        """Normalised matching cost, ``inf`` outside the gates or when both have different
        prior ids (and prior ids are used)."""
        c = self.config
        if (c.use_prior_ids and track.prior_id is not None and obs.prior_id is not None
                and track.prior_id != obs.prior_id):
            return math.inf
        dp = float((track.position - obs.position).norm())
        dr = math.degrees(float(rotation_angle(track.rotation, obs.rotation)))
        ds = float((track.shape - obs.shape).norm()) if track.shape.numel() else 0.0
        if dp > c.gate_position or dr > c.gate_rotation_deg or ds > c.gate_shape:
            return math.inf
        return dp / c.gate_position + dr / c.gate_rotation_deg + ds / c.gate_shape

    def assign(self, frame: int, observations: list[Observation],
               new_memory) -> list[int]:
        """Track ids of this frame's observations (creating tracks as needed).

        Args:
            frame: frame index (increasing).
            observations: the detected people.
            new_memory: ``f(k) -> (k, D)`` memory tokens for k new tracks.
        """
        self._expire(frame)
        ids: list[int | None] = [None] * len(observations)
        free = {tid for tid in self.tracks}
        if self.config.use_prior_ids:
            by_prior = {t.prior_id: t.id for t in self.tracks.values() if t.prior_id is not None}
            for i, o in enumerate(observations):
                if o.prior_id is not None and by_prior.get(o.prior_id) in free:
                    ids[i] = by_prior[o.prior_id]
                    free.discard(ids[i])
        rest = [i for i, t in enumerate(ids) if t is None]
        cand = sorted(free)
        if rest and cand:
            cost = np.array([[self.cost(self.tracks[t], observations[i]) for t in cand]
                             for i in rest])
            finite = np.where(np.isfinite(cost), cost, 1e9)
            for r, c in hungarian(finite):
                if np.isfinite(cost[r, c]):
                    ids[rest[r]] = cand[c]
        new = [i for i, t in enumerate(ids) if t is None]
        mems = new_memory(len(new)) if new else None
        for n, i in enumerate(new):
            tid = self.next_id
            self.next_id += 1
            o = observations[i]
            self.tracks[tid] = Track(tid, mems[n].detach().clone(), frame, o.position,
                                     o.rotation, o.shape, o.prior_id)
            ids[i] = tid
        for i, tid in enumerate(ids):
            t, o = self.tracks[tid], observations[i]
            t.last_seen, t.position, t.rotation, t.shape = frame, o.position, o.rotation, o.shape
            if o.prior_id is not None:
                t.prior_id = o.prior_id
        return [int(t) for t in ids]

    def memory(self, ids: list[int]) -> Tensor:
        """``(len(ids), D)`` memory tokens of tracks."""
        return torch.stack([self.tracks[i].memory for i in ids])

    def appearance(self, ids: list[int], vertices: int, channels: int) -> Tensor | None:
        """``(len(ids), V, A)`` float32 appearance memories of tracks (zeros, nothing seen,
        for a track without one); None when no track has one."""
        mems = [getattr(self.tracks[i], "appearance", None) for i in ids]
        if all(m is None for m in mems):
            return None
        like = next(m for m in mems if m is not None)
        return torch.stack([m.float() if m is not None and m.shape == (vertices, channels)
                            else like.new_zeros(vertices, channels, dtype=torch.float32)
                            for m in mems])

    def update_memory(self, ids: list[int], memory: Tensor,
                      appearance: Tensor | None = None) -> None:
        """Store the tracks' new memory tokens ``(len(ids), D)`` and appearance memories
        ``(len(ids), V, A)`` (kept in float16: weights up to the cap and colours in [0, 1]
        lose nothing that shows)."""
        for k, (i, m) in enumerate(zip(ids, memory, strict=True)):
            self.tracks[i].memory = m.detach().clone()
            if appearance is not None:
                self.tracks[i].appearance = appearance[k].detach().to(torch.float16).clone()

    def _expire(self, frame: int) -> None:
        limit = self.config.max_missing
        for tid in [t.id for t in self.tracks.values() if frame - t.last_seen > limit]:
            del self.tracks[tid]

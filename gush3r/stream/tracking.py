"""Identities across frames and each person's appearance memory (GUSH3R sec. 3.4).

A detection takes the prior's track id when the prior gives one (Human3R matches its human
tokens); otherwise detections are matched to tracks by the Hungarian algorithm on a cost from
body parameters (root position, root orientation, shape), with gating: a pair whose position,
rotation or shape difference exceeds its gate cannot match (the position gate widens by
``gate_growth`` metres for every frame a track has gone unseen, up to ``gate_position_max``).

Tracks earn their place, as in multi-object trackers: a detection nothing matches opens a
*tentative* track, which is confirmed once it has been matched in ``confirm_hits`` of its first
``confirm_window`` frames; one that can no longer reach that is dropped without trace. A
detection counts toward a tentative track only when the human mask supports its body
(:func:`mask_support` at least ``min_support``): the prior's detector and mask must agree.
Confirmed tracks are matched first, tentative ones get what is left. Only confirmed tracks
have an id (``0, 1, ...`` in order of confirmation), a memory token and a place in the
reconstruction: a tentative detection is returned as ``None``, so a person appears
``confirm_hits - 1`` frames late at best.

Each confirmed track carries a memory token ``m_k`` (created from the human decoder's learned
initial token at confirmation, replaced by the decoder's output every time the person is
seen). A confirmed track not seen for ``max_missing`` frames is dropped; until then a person
who reappears is re-identified with the same track and memory (the widened gate lets one who
moved while hidden, or whose position drifted with the camera, be found again).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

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
        max_missing: frames a confirmed track survives unseen (its memory kept for
            re-identification).
        gate_position: metres; gate_rotation_deg: degrees; gate_shape: shape-vector distance.
        gate_growth: metres the position gate widens per frame a track has gone unseen;
        gate_position_max: the widest it gets.
        confirm_hits, confirm_window: a tentative track is confirmed when matched in
            ``confirm_hits`` of its first ``confirm_window`` frames (1 and 1: every detection
            is a person at once, the tracker of earlier versions).
        min_support: the share of a detection's projected body vertices that must fall on the
            human mask for it to open or feed a tentative track (0: no check).
        open_score: the detection score a detection needs to open a tentative track (the
            prior's own threshold lets weaker ones feed tracks already open; 0: any).
        drop_outside: ignore detections whose head lies outside the image: Human3R's
            detector scores the padded square it sees, and a cell in the padding gives a
            head the prior clamps onto the image border (:class:`Observation`'s ``inside``).
        duplicate_overlap: of detections whose body boxes overlap by more than this
            (intersection over the smaller box), only the highest-scored is kept
            (:func:`suppress_duplicates`; 1: all kept).
    """

    use_prior_ids: bool = True
    max_missing: int = 60
    gate_position: float = 0.75
    gate_rotation_deg: float = 90.0
    gate_shape: float = 1.0
    gate_growth: float = 0.05
    gate_position_max: float = 1.5
    # chosen on 12 validation sequences (docs/results.md, "Tracks that earn their place"):
    # the best F1 of the confirmed people among the settings that keep one-frame flickers
    # out; the mask's support and a higher opening score cost more recall than they gain
    confirm_hits: int = 2
    confirm_window: int = 4
    min_support: float = 0.0
    open_score: float = 0.0
    drop_outside: bool = True
    duplicate_overlap: float = 0.5

    def __post_init__(self) -> None:
        if self.max_missing < 0:
            raise ValueError("TrackerConfig.max_missing must be >= 0")
        if not 1 <= self.confirm_hits <= self.confirm_window:
            raise ValueError(f"TrackerConfig: need 1 <= confirm_hits ({self.confirm_hits}) <= "
                             f"confirm_window ({self.confirm_window})")
        if not 0.0 < self.duplicate_overlap <= 1.0:
            raise ValueError(f"TrackerConfig.duplicate_overlap = {self.duplicate_overlap}: an "
                             "overlap in (0, 1]")
        if not 0.0 <= self.open_score <= 1.0:
            raise ValueError(f"TrackerConfig.open_score = {self.open_score}: a score in [0, 1]")
        if not 0.0 <= self.min_support <= 1.0:
            raise ValueError(f"TrackerConfig.min_support = {self.min_support}: a share in "
                             "[0, 1]")
        if self.gate_growth < 0 or self.gate_position_max < self.gate_position:
            raise ValueError("TrackerConfig: gate_growth must be >= 0 and gate_position_max "
                             ">= gate_position")


@dataclass
class Track:
    """One person: id, memory token ``(D,)``, last body summary and when last seen, and the
    appearance memory ``(V, A)`` of the Human Gaussian Decoder's pixel branch (None until
    the decoder has seen them, or without the pixel branch; float16, a fixed size per
    person: :mod:`gush3r.decoders.appearance`). ``born``: the frame its first detection was
    seen (tentative from then), ``confirmed_at``: the frame it was confirmed, ``hits``: the
    frames it was matched in."""

    id: int
    memory: Tensor
    last_seen: int
    position: Tensor
    rotation: Tensor
    shape: Tensor
    prior_id: int | None = None
    appearance: Tensor | None = None
    born: int = 0
    confirmed_at: int = 0
    hits: int = 1


@dataclass
class Tentative:
    """A track not yet confirmed: no id, no memory; what matching needs and its hits."""

    born: int
    last_seen: int
    position: Tensor
    rotation: Tensor
    shape: Tensor
    prior_id: int | None = None
    hits: int = 1


@dataclass
class Observation:
    """What the tracker needs of one detected person (world frame).

    Attributes: position ``(3,)`` root/head position, rotation ``(3, 3)`` root orientation,
    shape ``(S,)``, prior_id: the prior's track id or None, support: the share of its body on
    the human mask (:func:`mask_support`; 1 when not known), score: its detection score (1
    when not known), inside: its head lies inside the image (False: the prior clamped it onto
    the border, see :attr:`TrackerConfig.drop_outside`), box: ``(4,)`` its body's image box
    (:func:`body_boxes`; None: not known, never suppressed as a duplicate).
    """

    position: Tensor
    rotation: Tensor
    shape: Tensor
    prior_id: int | None = None
    support: float = 1.0
    score: float = 1.0
    inside: bool = True
    box: Tensor | None = None


def frame_observations(c2w: Tensor, transl: Tensor, body_rotations: Tensor,
                       body_shape: Tensor, prior_ids: Tensor | None = None,
                       support: Tensor | None = None, scores: Tensor | None = None,
                       head_uv: Tensor | None = None, size: tuple[int, int] | None = None,
                       boxes: Tensor | None = None) -> list[Observation]:
    """The tracker's view of one frame's K detections.

    Args:
        c2w: ``(4, 4)`` the frame's camera; transl: ``(K, 3)`` camera-frame head positions.
        body_rotations: ``(K, J, 3, 3)`` camera-frame joint rotations (root first);
            body_shape: ``(K, S)``.
        prior_ids: ``(K,)`` the prior's track ids (None or empty: none).
        support: ``(K,)`` :func:`mask_support` (None: 1, not known).
        scores: ``(K,)`` detection scores (None: 1, not known).
        head_uv: ``(K, 2)`` the heads' pixels as the prior gives them, clamped to the image
            of ``size = (H, W)``: a head on the clamp's border lies outside (None: inside).
        boxes: ``(K, 4)`` the bodies' image boxes (:func:`body_boxes`; None: not known).
    """
    inside = [True] * len(transl)
    if head_uv is not None and size is not None and len(head_uv):
        H, W = size
        u, v = head_uv[:, 0].double(), head_uv[:, 1].double()
        out = (u <= 0) | (u >= W - 1) | (v <= 0) | (v >= H - 1)
        inside = [not bool(x) for x in out]
    R, t = c2w[:3, :3], c2w[:3, 3]
    ids = prior_ids if prior_ids is not None and prior_ids.numel() else None
    return [Observation(position=R @ transl[k].to(R) + t,
                        rotation=R @ body_rotations[k, 0].to(R),
                        shape=body_shape[k].float(),
                        prior_id=int(ids[k]) if ids is not None else None,
                        support=float(support[k]) if support is not None else 1.0,
                        score=float(scores[k]) if scores is not None and scores.numel()
                        else 1.0, inside=inside[k],
                        box=boxes[k] if boxes is not None else None)
            for k in range(len(transl))]


def rotation_angle(a: Tensor, b: Tensor) -> Tensor:
    """Geodesic angle (radians) between rotations ``(..., 3, 3)``."""
    c = ((a.transpose(-1, -2) @ b).diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2
    return torch.arccos(c.clamp(-1.0, 1.0))


def _project(vertices: Tensor, c2w: Tensor, K: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """World-frame ``vertices (K, V, 3)`` through camera ``c2w (4, 4)`` and ``K (3, 3)``:
    float64 pixel columns ``u`` and rows ``r`` ``(K, V)`` and which lie in front of it."""
    v = vertices.detach().double()
    w2c = torch.linalg.inv(c2w.detach().double())
    cam = v @ w2c[:3, :3].T + w2c[:3, 3]
    z = cam[..., 2]
    Kd = K.detach().double()
    zs = z.clamp(min=1e-6)
    return (Kd[0, 0] * cam[..., 0] / zs + Kd[0, 2], Kd[1, 1] * cam[..., 1] / zs + Kd[1, 2],
            z > 1e-6)


def mask_support(vertices: Tensor, c2w: Tensor, K: Tensor, mask: Tensor,
                 threshold: float = 0.5) -> Tensor:
    """The share of each body's vertices that project onto the human mask.

    Args:
        vertices: ``(K, V, 3)`` world-frame vertices.
        c2w: ``(4, 4)`` the frame's camera; K: ``(3, 3)`` its intrinsics.
        mask: ``(H, W)`` human-mask probability (or bool), the camera's pixels.
        threshold: a pixel is on the mask above this.

    Returns:
        ``(K,)`` float64 in [0, 1]: of the vertices that project inside the image (in front
        of the camera), the share that land on a mask pixel (0 for a body wholly outside
        the image): a person at the border is judged by the part the camera sees.
    """
    u, r, front = _project(vertices, c2w, K)
    H, W = mask.shape[-2:]
    col, row = u.floor().long(), r.floor().long()
    inside = front & (col >= 0) & (col < W) & (row >= 0) & (row < H)
    m = mask.detach().double() > threshold
    on = torch.zeros_like(inside)
    on[inside] = m[row[inside], col[inside]]
    count = inside.sum(-1)
    return torch.where(count > 0, on.sum(-1).double() / count.clamp(min=1).double(),
                       torch.zeros_like(count, dtype=torch.float64))


def body_boxes(vertices: Tensor, c2w: Tensor, K: Tensor, size: tuple[int, int]) -> Tensor:
    """``(K, 4)`` float64 image boxes ``(x0, y0, x1, y1)`` of the bodies' projected vertices
    (``vertices (K, V, 3)`` world frame, the vertices in front of the camera), clipped to the
    image ``size = (H, W)``; an empty box (zero area) for a body wholly outside."""
    u, r, front = _project(vertices, c2w, K)
    H, W = size
    inf = torch.tensor(float("inf"), dtype=torch.float64)
    x0 = torch.where(front, u, inf).amin(-1).clamp(0, W)
    y0 = torch.where(front, r, inf).amin(-1).clamp(0, H)
    x1 = torch.where(front, u, -inf).amax(-1).clamp(0, W)
    y1 = torch.where(front, r, -inf).amax(-1).clamp(0, H)
    return torch.stack([x0, y0, torch.maximum(x1, x0), torch.maximum(y1, y0)], -1)


def box_overlap(boxes: Tensor) -> Tensor:
    """``(K, K)`` intersection over the smaller box's area of ``(K, 4)`` boxes (1: one box
    inside the other; 0 for an empty box)."""
    b = boxes.double()
    lo = torch.maximum(b[:, None, :2], b[None, :, :2])
    hi = torch.minimum(b[:, None, 2:], b[None, :, 2:])
    inter = (hi - lo).clamp(min=0).prod(-1)
    area = (b[:, 2:] - b[:, :2]).clamp(min=0).prod(-1)
    small = torch.minimum(area[:, None], area[None, :])
    return torch.where(small > 0, inter / small.clamp(min=1e-12), torch.zeros_like(inter))


def suppress_duplicates(boxes: Tensor, scores: Tensor, threshold: float) -> list[bool]:
    """Which detections to keep when several are one person: greedily by score, a detection
    whose body box overlaps a kept one's by more than ``threshold`` (:func:`box_overlap`) is
    dropped. ``threshold >= 1`` keeps everyone."""
    n = int(boxes.shape[0])
    if threshold >= 1.0 or n < 2:
        return [True] * n
    ov = box_overlap(boxes)
    order = torch.argsort(scores.double(), descending=True, stable=True).tolist()
    keep = [False] * n
    kept: list[int] = []
    for i in order:
        if all(float(ov[i, j]) <= threshold for j in kept):
            keep[i] = True
            kept.append(i)
    return keep


def _observe(track: Track | Tentative, frame: int, obs: Observation) -> None:
    """A track (confirmed or tentative) matched to ``obs`` in ``frame``: one more hit, and
    what matching compares taken from the observation."""
    track.last_seen, track.position, track.rotation = frame, obs.position, obs.rotation
    track.shape = obs.shape
    track.hits += 1
    if obs.prior_id is not None:
        track.prior_id = obs.prior_id


@dataclass
class Tracker:
    """Assigns track ids and holds the memory tokens (see the module docstring)."""

    config: TrackerConfig = field(default_factory=TrackerConfig)
    tracks: dict[int, Track] = field(default_factory=dict)
    next_id: int = 0
    tentative: list[Tentative] = field(default_factory=list)
    #: tentative tracks dropped without being confirmed (a count: nothing else is kept)
    dropped: int = 0

    def _gate(self, missing: int) -> float:
        c = self.config
        return min(c.gate_position + c.gate_growth * max(missing - 1, 0), c.gate_position_max)

    def cost(self, track: Track | Tentative, obs: Observation, frame: int | None = None
             ) -> float:
        """Normalised matching cost, ``inf`` outside the gates or when both have different
        prior ids (and prior ids are used); ``frame`` (the current one) widens the position
        gate of a track unseen since before the previous frame."""
        c = self.config
        if (c.use_prior_ids and track.prior_id is not None and obs.prior_id is not None
                and track.prior_id != obs.prior_id):
            return math.inf
        gate = self._gate(frame - track.last_seen) if frame is not None else c.gate_position
        dp = float((track.position - obs.position).norm())
        dr = math.degrees(float(rotation_angle(track.rotation, obs.rotation)))
        ds = float((track.shape - obs.shape).norm()) if track.shape.numel() else 0.0
        if dp > gate or dr > c.gate_rotation_deg or ds > c.gate_shape:
            return math.inf
        return dp / gate + dr / c.gate_rotation_deg + ds / c.gate_shape

    def _match(self, frame: int, tracks: list, observations: list[Observation],
               rows: list[int]) -> dict[int, int]:
        """Hungarian matching of observations ``rows`` to ``tracks``: ``{row: track index}``."""
        if not rows or not tracks:
            return {}
        cost = np.array([[self.cost(t, observations[i], frame) for t in tracks] for i in rows])
        finite = np.where(np.isfinite(cost), cost, 1e9)
        return {rows[r]: c for r, c in hungarian(finite) if np.isfinite(cost[r, c])}

    def assign(self, frame: int, observations: list[Observation],
               new_memory, *, trusted: bool = False) -> list[int | None]:
        """Track ids of this frame's observations: a confirmed track's id, or None for a
        detection that is (or opened, or fed) a tentative track or was left out.

        Args:
            frame: frame index (increasing).
            observations: the detected people.
            new_memory: ``f(k) -> (k, D)`` memory tokens for k newly confirmed tracks.
            trusted: the observations are the truth (the oracle prior's people): each is a
                person at once, and none is dropped as a detector's mistake (no confirmation,
                no head or duplicate or support check); matching and gates as always.
        """
        c = self.config
        if trusted:
            c = replace(c, confirm_hits=1, confirm_window=1, min_support=0.0, open_score=0.0,
                        drop_outside=False, duplicate_overlap=1.0)
        self._expire(frame)
        ids: list[int | None] = [None] * len(observations)
        # observations matched to a confirmed track, or left out (a head outside the image)
        taken: set[int] = {i for i, o in enumerate(observations)
                           if c.drop_outside and not o.inside}
        if c.duplicate_overlap < 1.0:
            rest = [i for i, o in enumerate(observations) if i not in taken and o.box is not None]
            if len(rest) > 1:
                keep = suppress_duplicates(torch.stack([observations[i].box for i in rest]),
                                           torch.tensor([observations[i].score for i in rest]),
                                           c.duplicate_overlap)
                taken |= {i for i, k in zip(rest, keep, strict=True) if not k}
        free = set(self.tracks)
        if c.use_prior_ids:
            by_prior = {t.prior_id: t.id for t in self.tracks.values() if t.prior_id is not None}
            for i, o in enumerate(observations):
                if i not in taken and o.prior_id is not None and \
                        by_prior.get(o.prior_id) in free:
                    ids[i] = by_prior[o.prior_id]
                    free.discard(ids[i])
                    taken.add(i)
        cand = sorted(free)
        rest = [i for i in range(len(observations)) if i not in taken]
        for i, k in self._match(frame, [self.tracks[t] for t in cand], observations,
                                rest).items():
            ids[i] = cand[k]
            taken.add(i)
        for i, tid in enumerate(ids):
            if tid is not None:
                _observe(self.tracks[tid], frame, observations[i])
        # what is left feeds or opens tentative tracks, when the mask supports it
        supported = [i for i, o in enumerate(observations)
                     if i not in taken and o.support >= c.min_support]
        matched = self._match(frame, self.tentative, observations, supported)
        confirmed: list[tuple[int, Tentative]] = []
        for i in supported:
            o = observations[i]
            if i in matched:
                tent = self.tentative[matched[i]]
                _observe(tent, frame, o)
            elif o.score >= c.open_score:
                tent = Tentative(frame, frame, o.position, o.rotation, o.shape, o.prior_id)
                self.tentative.append(tent)
            else:
                continue
            if tent.hits >= c.confirm_hits:
                confirmed.append((i, tent))
        if confirmed:
            mems = new_memory(len(confirmed))
            for n, (i, tent) in enumerate(confirmed):
                tid = self.next_id
                self.next_id += 1
                self.tracks[tid] = Track(tid, mems[n].detach().clone(), frame, tent.position,
                                         tent.rotation, tent.shape, tent.prior_id,
                                         born=tent.born, confirmed_at=frame, hits=tent.hits)
                ids[i] = tid
            done = {id(t) for _, t in confirmed}
            self.tentative = [t for t in self.tentative if id(t) not in done]
        return [None if t is None else int(t) for t in ids]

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
        c = self.config
        for tid in [t.id for t in self.tracks.values() if frame - t.last_seen > c.max_missing]:
            del self.tracks[tid]
        # a tentative track that cannot reach confirm_hits inside its window is dropped
        keep = [t for t in self.tentative
                if t.hits + max(t.born + c.confirm_window - frame, 0) >= c.confirm_hits]
        self.dropped += len(self.tentative) - len(keep)
        self.tentative = keep

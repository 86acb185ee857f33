"""The metric voxel map of scene Gaussians (GUSH3R eq. 5: ``G_t = Voxelize(G_{t-1}, Ĝ_t)``).

Space is cut into cubes of ``voxel_size`` metres. Each occupied voxel holds one Gaussian:

- its **centre** is the centre of the highest-confidence Gaussian that ever fell in it;
- its other attributes are **confidence-weighted averages** over every Gaussian that fell in
  it, in every frame, kept as running sums (the map never stores members):
  opacity averaged as a probability in [0, 1]; scales averaged in log space (a geometric mean,
  so a few large splats do not dominate); SH coefficients averaged linearly (colour is linear
  in them); quaternions sign-aligned to the quaternion of the voxel's highest-confidence member
  (``q`` and ``-q`` are the same rotation), summed with the weights and normalised on export.

A merge costs what the new frame touches, not what the map holds: each new Gaussian's voxel
is found by binary search in the map's sorted keys, the voxels it falls in are updated in place
and the ones it creates appended (O(N log M) for N new Gaussians and M voxels; see
:class:`SceneMap`). Memory is a few arrays per occupied voxel, bounded if asked
(:class:`SceneMapConfig`: voxels no later frame confirmed are dropped, and a cap evicts the
lowest-weight ones).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import torch
from torch import Tensor

from gush3r.gaussians import Gaussians
from gush3r.typing import Float, Int, Shaped

_BITS = 21
_OFFSET = 1 << (_BITS - 1)
_MASK = (1 << _BITS) - 1


def voxel_keys(means: Float[Tensor, "N 3"], voxel_size: float) -> Int[Tensor, " N"]:
    """``(N, 3)`` metres -> ``(N,)`` int64 keys of the voxels holding them.

    Integer voxel coordinates must lie in ``[-2^20, 2^20)`` (about +-1000 km at 1 mm)."""
    ijk = torch.floor(means / voxel_size).to(torch.int64)
    if ijk.numel() and (ijk.min() < -_OFFSET or ijk.max() >= _OFFSET):
        raise ValueError(f"points beyond +-{_OFFSET * voxel_size:.3g} m cannot be voxelised "
                         f"at {voxel_size} m")
    ijk = ijk + _OFFSET
    return (ijk[:, 0] << (2 * _BITS)) | (ijk[:, 1] << _BITS) | ijk[:, 2]


def key_centres(keys: Int[Tensor, " V"], voxel_size: float) -> Float[Tensor, "V 3"]:
    """Inverse of :func:`voxel_keys`: ``(V,)`` keys -> ``(V, 3)`` voxel centres (metres)."""
    ijk = torch.stack(((keys >> (2 * _BITS)) & _MASK, (keys >> _BITS) & _MASK, keys & _MASK), -1)
    return ((ijk - _OFFSET).to(torch.float64) + 0.5) * voxel_size


#: rows the tail may hold before it is sorted into the main block, at least (and as many as
#: the main block); evicted rows are dropped once they are a quarter of the map, or this many
_MIN_TAIL = 16384


@dataclass
class SceneMapConfig:
    """Attributes:
        voxel_size: cube side in metres.
        min_weight: voxels whose accumulated weight is below this are not exported.
        unconfirmed_after: a voxel that no merge after the one that created it has touched
            within this many merges (frames) is dropped (0: never). A surface the prior sees
            consistently is hit again by the next frames; the points of a frame the prior got
            wrong are not, and without this a weak prior grows the map with the video.
        max_voxels: when the map holds more voxels than this, the lowest-weight ones are
            dropped until it holds ``evict_to`` of it (0: no cap).
        evict_to: the fraction of ``max_voxels`` a full map is cut down to (below 1, so that
            eviction, a pass over the map, happens once per many frames, not every frame).
    """

    voxel_size: float = 0.02
    min_weight: float = 0.0
    unconfirmed_after: int = 0
    max_voxels: int = 0
    evict_to: float = 0.9

    def __post_init__(self) -> None:
        if not self.voxel_size > 0:
            raise ValueError(f"voxel_size must be > 0 metres, got {self.voxel_size}")
        if self.unconfirmed_after < 0:
            raise ValueError(f"unconfirmed_after must be >= 0 merges, got "
                             f"{self.unconfirmed_after}")
        if self.max_voxels < 0:
            raise ValueError(f"max_voxels must be >= 0 (0: no cap), got {self.max_voxels}")
        if not 0 < self.evict_to < 1:
            raise ValueError(f"evict_to must be in (0, 1), got {self.evict_to}")


def _merge_sorted(a: Int[Tensor, " A"], b: Int[Tensor, " B"]
                  ) -> tuple[Int[Tensor, " A"], Int[Tensor, " B"]]:
    """Where the elements of two sorted key arrays with no key in common go in their sorted
    union: ``(pos_a, pos_b)``."""
    pa = torch.arange(a.numel(), device=a.device) + torch.searchsorted(b, a)
    pb = torch.arange(b.numel(), device=b.device) + torch.searchsorted(a, b)
    return pa, pb


def _merged_run(ka: Tensor, ra: Tensor, kb: Tensor, rb: Tensor) -> tuple[Tensor, Tensor]:
    """Two sorted runs of (keys, rows) with no key in common, as one (new tensors)."""
    pa, pb = _merge_sorted(ka, kb)
    keys = torch.empty(ka.numel() + kb.numel(), dtype=ka.dtype, device=ka.device)
    rows = torch.empty_like(keys)
    keys[pa], keys[pb] = ka, kb
    rows[pa], rows[pb] = ra, rb
    return keys, rows


class SceneMap:
    """Accumulated scene Gaussians in a metric voxel grid.

    Args:
        config: voxel size and the memory bound.
        sh_degree: SH degree of the Gaussians it will hold.

    Storage (one row per occupied voxel): a *main* block of rows sorted by voxel key, then a
    *tail* of the rows created since (with a sorted index of its keys), in buffers with spare
    capacity. :meth:`merge` finds each new Gaussian's voxel by binary search in both, updates
    the rows it touches in place and appends the voxels it creates to the tail: O(N log M) for
    N new Gaussians and a map of M voxels, with no pass over the whole map (the tail's index is
    a few sorted runs of halving sizes, merged as a binary counter carries: O(log T) runs,
    each key merged O(log T) times). When the tail outgrows the main block (or dropped rows
    are a quarter of the map) the two are sorted into one main block again: amortised, a few
    row copies per created voxel. The result is the same as folding every Gaussian ever
    merged at once (ties of confidence go to the earliest member), to the order of the float
    additions, which is kept: old voxel first, then the new members in their order.

    The arrays below (one row per voxel, sorted by key) are gathered on access (a copy;
    O(M)): ``keys`` the voxel keys; ``center``, ``best_conf``, ``best_quat`` of the voxel's
    highest-confidence member; ``weight`` the sum of its members' confidences, and the
    weighted sums ``sum_quat``, ``sum_log_scale``, ``sum_opacity``, ``sum_sh``; ``born`` the
    merge that created the voxel and ``confirmed`` whether a later merge fell in it.

    Each :meth:`merge` is one frame (:attr:`merges` counts them). :attr:`evicted` counts the
    voxels the bound of :class:`SceneMapConfig` dropped, by rule.

    :meth:`snapshot` and :meth:`restore` undo the merges since the latest snapshot (a frame
    that failed half-way); the rows a merge overwrites are journaled for it.
    """

    # the public arrays (gathered on access by __getattr__; no instance holds them)
    keys: Int[Tensor, " V"]
    center: Float[Tensor, "V 3"]
    best_conf: Float[Tensor, " V"]
    best_quat: Float[Tensor, "V 4"]
    weight: Float[Tensor, " V"]
    sum_quat: Float[Tensor, "V 4"]
    sum_log_scale: Float[Tensor, "V 3"]
    sum_opacity: Float[Tensor, " V"]
    sum_sh: Float[Tensor, "V K 3"]
    born: Int[Tensor, " V"]
    confirmed: Shaped[Tensor, " V"]

    _NAMES = ("keys", "center", "best_conf", "best_quat", "weight", "sum_quat",
              "sum_log_scale", "sum_opacity", "sum_sh", "born", "confirmed")
    _ALL = _NAMES + ("alive",)

    def __init__(self, config: SceneMapConfig | None = None, sh_degree: int = 0,
                 device: torch.device | str = "cpu", dtype: torch.dtype = torch.float32) -> None:
        self._config = config or SceneMapConfig()
        self.sh_degree = sh_degree
        self._dtype = dtype
        self._device = torch.device(device)
        self._buf: dict[str, Tensor] = self._empty(0)
        self._n = 0     # rows in use
        self._ms = 0    # rows [0, ms) are the sorted main block; [ms, n) the tail
        self._live = 0  # rows not evicted
        # the tail's index: sorted runs of (keys, rows), each at most half the one before
        self._runs: list[tuple[Tensor, Tensor]] = []
        #: merges so far (frames)
        self.merges = 0
        #: voxels dropped by the memory bound: "unconfirmed" and "cap"
        self.evicted = {"unconfirmed": 0, "cap": 0}
        self._pending: deque[tuple[int, Tensor]] = deque()  # (merge, keys it created)
        self._journal: list[tuple[Tensor, dict[str, Tensor]] | None] | None = None

    # -- storage ----------------------------------------------------------------------------
    def _empty(self, rows: int) -> dict[str, Tensor]:
        K = (self.sh_degree + 1) ** 2
        shapes = {"keys": (), "center": (3,), "best_conf": (), "best_quat": (4,), "weight": (),
                  "sum_quat": (4,), "sum_log_scale": (3,), "sum_opacity": (), "sum_sh": (K, 3),
                  "born": (), "confirmed": (), "alive": ()}
        types = {"keys": torch.int64, "born": torch.int32, "confirmed": torch.bool,
                 "alive": torch.bool}
        return {k: torch.empty((rows,) + s, dtype=types.get(k, self._dtype),
                               device=self._device) for k, s in shapes.items()}

    def __len__(self) -> int:
        """Occupied voxels (those dropped by the memory bound are not)."""
        return self._live

    @property
    def voxel_size(self) -> float:
        return self.config.voxel_size

    @property
    def config(self) -> SceneMapConfig:
        return self._config

    @config.setter
    def config(self, value: SceneMapConfig) -> None:
        """New settings (the voxel size must stay); the voxels awaiting confirmation are
        those the new ``unconfirmed_after`` still allows."""
        if value.voxel_size != self._config.voxel_size and self._n:
            raise ValueError(f"a map of {self._config.voxel_size} m voxels cannot change its "
                             f"voxel size to {value.voxel_size}")
        self._config = value
        self._rebuild_pending()

    def _rebuild_pending(self) -> None:
        """The voxels still awaiting confirmation, by the merge that created them (from
        ``born`` and ``confirmed``: what a loaded map or new settings need)."""
        self._pending = deque()
        K = self._config.unconfirmed_after
        if not K or not self._n:
            return
        B = self._buf
        rows = self._order()
        rows = rows[~B["confirmed"][rows] & (B["born"][rows] >= self.merges - K)]
        born = B["born"][rows]
        for b in torch.unique(born).tolist():
            self._pending.append((int(b), B["keys"][rows[born == b]]))

    @property
    def device(self) -> torch.device:
        return self._device

    @property
    def dtype(self) -> torch.dtype:
        return self._dtype

    @property
    def tail(self) -> int:
        """Rows created since the main block was last sorted."""
        return self._n - self._ms

    def nbytes(self) -> int:
        """Bytes the map's buffers hold (spare capacity included) and its tail index."""
        return sum(t.numel() * t.element_size() for t in self._buf.values()) + \
            sum(k.numel() + r.numel() for k, r in self._runs) * 8

    def _lookup(self, keys: Int[Tensor, " N"]) -> Int[Tensor, " N"]:
        """The rows holding ``keys`` (live or dropped), -1 where none does."""
        rows = torch.full_like(keys, -1)
        if self._ms:
            main = self._buf["keys"][:self._ms]
            p = torch.searchsorted(main, keys).clamp_(max=self._ms - 1)
            rows = torch.where(main.index_select(0, p) == keys, p, rows)
        for run_keys, run_rows in self._runs:
            p = torch.searchsorted(run_keys, keys).clamp_(max=run_keys.numel() - 1)
            rows = torch.where(run_keys.index_select(0, p) == keys,
                               run_rows.index_select(0, p), rows)
        return rows

    def _add_run(self, keys: Int[Tensor, " A"], rows: Int[Tensor, " A"]) -> None:
        """Index new tail rows (``keys`` sorted): a new run, merged with the runs before it
        while they are less than twice its size (so the runs halve in size: O(log T) of them,
        and each row is merged O(log T) times)."""
        runs = self._runs
        runs.append((keys, rows))
        while len(runs) > 1 and runs[-2][0].numel() < 2 * runs[-1][0].numel():
            (ka, ra), (kb, rb) = runs.pop(-2), runs.pop()
            runs.append(_merged_run(ka, ra, kb, rb))

    def _tail_index(self) -> tuple[Int[Tensor, " T"], Int[Tensor, " T"]]:
        """The tail's keys in order and their rows (all runs merged)."""
        if not self._runs:
            empty = torch.zeros(0, dtype=torch.int64, device=self._device)
            return empty, empty
        k, r = self._runs[0]
        for kb, rb in self._runs[1:]:
            k, r = _merged_run(k, r, kb, rb)
        return k, r

    def _order(self, mask: Tensor | None = None) -> Int[Tensor, " R"]:
        """The live rows (and, with ``mask (n,)``, only those where it holds) in key order."""
        alive = self._buf["alive"][:self._n]
        ok = alive if mask is None else alive & mask
        ra = ok[:self._ms].nonzero()[:, 0]
        tail = self._tail_index()[1]
        rb = tail[ok[tail]]
        if not rb.numel():
            return ra
        keys = self._buf["keys"]
        return _merged_run(keys[ra], ra, keys[rb], rb)[1]

    def _gather(self, name: str, rows: Tensor | None = None) -> Tensor:
        return self._buf[name][self._order() if rows is None else rows]

    def __getattr__(self, name: str) -> Tensor:
        # the public arrays (keys, center, ...): gathered live rows in key order (a copy)
        if name in SceneMap._NAMES and "_buf" in self.__dict__:
            return self._gather(name)
        raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")

    def _grow(self, rows: int) -> None:
        """Room for ``rows`` more rows (new buffers, 1.5 times larger at least)."""
        cap = self._buf["keys"].shape[0]
        if self._n + rows <= cap:
            return
        grown = max(cap + cap // 2, 1024)
        if self.config.max_voxels:  # no spare room far beyond what the cap lets the map hold
            grown = min(grown, self.config.max_voxels + self.config.max_voxels // 8)
        new = self._empty(max(self._n + rows, grown))
        for k, t in self._buf.items():
            new[k][:self._n] = t[:self._n]
        self._buf = new
        self._new_buffers()

    def _compact(self) -> None:
        """Sort the live rows into one main block (new buffers; dropped rows go)."""
        order = self._order()
        n = order.numel()
        new = self._empty(n + n // 4)
        for k, t in self._buf.items():
            new[k][:n] = t[order]
        self._buf, self._n, self._ms, self._live = new, n, n, n
        self._new_buffers()
        self._runs = []

    def _new_buffers(self) -> None:
        # the buffers a snapshot holds are left as they are from here on: what the journal
        # records after this is of other buffers, and not needed to restore those
        if self._journal is not None:
            self._journal.append(None)

    def _write(self, rows: Tensor, values: dict[str, Tensor]) -> None:
        """Overwrite existing ``rows`` (journaled for :meth:`restore`)."""
        if not rows.numel():
            return
        if self._journal is not None:
            self._journal.append((rows, {k: self._buf[k][rows] for k in values}))
        for k, v in values.items():
            self._buf[k][rows] = v

    def _drop(self, rows: Tensor, rule: str) -> None:
        rows = rows[self._buf["alive"][rows]]
        if rows.numel():
            self._write(rows, {"alive": torch.zeros(rows.numel(), dtype=torch.bool,
                                                    device=rows.device)})
            self._live -= int(rows.numel())
            self.evicted[rule] += int(rows.numel())

    # -- merging ------------------------------------------------------------------------------
    def merge(self, gaussians: Gaussians, confidence: Float[Tensor, " N"]) -> None:
        """Fold new Gaussians into the map (one frame's).

        Args:
            gaussians: N Gaussians (world frame) with this map's SH degree.
            confidence: ``(N,)`` positive weights (the prior's confidence).
        """
        N = gaussians.num
        if confidence.shape != (N,):
            raise ValueError(f"confidence must be ({N},), got {tuple(confidence.shape)}")
        if gaussians.sh.shape[1] != (self.sh_degree + 1) ** 2:
            raise ValueError(f"map holds SH degree {self.sh_degree}, got Gaussians with "
                             f"{gaussians.sh.shape[1]} coefficients")
        if N and not bool((confidence > 0).all()):
            raise ValueError("confidences must be > 0")
        t = self.merges
        if N:
            self._fold(gaussians, confidence, t)
        self.merges = t + 1
        self._expire(t)
        self._cap()
        if self.tail > max(_MIN_TAIL, self._ms) or \
                self._n - self._live > max(_MIN_TAIL, self._n // 4):
            self._compact()

    def _fold(self, g: Gaussians, confidence: Tensor, t: int) -> None:
        dt = self._dtype
        B = self._buf
        w = confidence.to(dt)
        q = g.quats.to(dt) / g.quats.to(dt).norm(dim=-1, keepdim=True)
        new_keys = voxel_keys(g.means.to(torch.float64), self.voxel_size)
        uniq, inv = torch.unique(new_keys, sorted=True, return_inverse=True)
        V = uniq.numel()
        # each voxel's row (members of one voxel share it), and whether it holds a live voxel
        urow = torch.full((V,), -1, dtype=torch.int64, device=uniq.device)
        if self._n:
            urow.scatter_(0, inv, self._lookup(new_keys))
        has = urow >= 0
        old = has & B["alive"].index_select(0, urow.clamp(min=0)) if self._n else has
        oi = old.nonzero()[:, 0]
        orow = urow[oi]
        # members: the touched live voxels (as their running sums), then the new Gaussians
        minv = torch.cat((oi, inv))
        conf = torch.cat((B["best_conf"].index_select(0, orow), w))
        centers = torch.cat((B["center"].index_select(0, orow), g.means.to(dt)))
        best_q = torch.cat((B["best_quat"].index_select(0, orow), q))
        weights = torch.cat((B["weight"].index_select(0, orow), w))
        sq = torch.cat((B["sum_quat"].index_select(0, orow), q * w[:, None]))
        sl = torch.cat((B["sum_log_scale"].index_select(0, orow),
                        torch.log(g.scales.to(dt)) * w[:, None]))
        so = torch.cat((B["sum_opacity"].index_select(0, orow), g.opacities.to(dt) * w))
        ssh = torch.cat((B["sum_sh"].index_select(0, orow), g.sh.to(dt) * w[:, None, None]))
        # the highest-confidence member of each voxel (ties: the earliest member)
        M = conf.numel()
        m = torch.full((V,), -torch.inf, dtype=dt, device=conf.device)
        m = m.scatter_reduce(0, minv, conf, reduce="amax")
        idx = torch.arange(M, device=conf.device)
        cand = torch.where(conf == m[minv], idx, torch.full_like(idx, M))
        best = torch.full((V,), M, dtype=torch.int64, device=conf.device)
        best = best.scatter_reduce(0, minv, cand, reduce="amin")
        ref_q = best_q.index_select(0, best)
        # sign-align every member's quaternion sum to its voxel's best quaternion
        sign = torch.where((sq * ref_q[minv]).sum(-1) < 0, -1.0, 1.0).to(dt)
        sq = sq * sign[:, None]

        def add(values: Tensor) -> Tensor:
            # rows flattened: index_add_ of 1-D rows is the fast path (same additions, in
            # the same order)
            flat = values.reshape(values.shape[0], -1)
            out = torch.zeros((V, flat.shape[1]), dtype=dt, device=values.device)
            return out.index_add_(0, minv, flat).reshape((V,) + values.shape[1:])

        born = torch.full((V,), t, dtype=torch.int32, device=uniq.device)
        born[oi] = B["born"].index_select(0, orow)
        confirmed = old.clone()  # a live voxel hit again is confirmed; a new one is not
        vals = {"keys": uniq, "center": centers.index_select(0, best), "best_conf": m,
                "best_quat": ref_q,
                "weight": add(weights), "sum_quat": add(sq), "sum_log_scale": add(sl),
                "sum_opacity": add(so), "sum_sh": add(ssh), "born": born,
                "confirmed": confirmed, "alive": torch.ones(V, dtype=torch.bool,
                                                            device=uniq.device)}
        created = ~old
        self._live += int(created.sum())
        if self.config.unconfirmed_after:
            self._pending.append((t, uniq[created]))
        if not self._n:  # the first merge: the map is these voxels, sorted (no copies)
            self._buf, self._n, self._ms = vals, V, V
            self._new_buffers()
            return
        hi = has.nonzero()[:, 0]
        self._write(urow[hi], {k: v.index_select(0, hi) for k, v in vals.items()})
        fresh = (~has).nonzero()[:, 0]
        a = int(fresh.numel())
        if a:
            self._grow(a)
            B = self._buf
            for k, v in vals.items():
                torch.index_select(v, 0, fresh, out=B[k][self._n:self._n + a])
            rows = torch.arange(self._n, self._n + a, device=uniq.device)
            fk = uniq[fresh]
            self._add_run(fk, rows)
            self._n += a

    def _expire(self, t: int) -> None:
        """Drop the voxels created ``unconfirmed_after`` merges ago that none since touched."""
        # (pending is empty unless unconfirmed_after is set: the config's setter rebuilds it)
        K = self.config.unconfirmed_after
        while self._pending and self._pending[0][0] <= t - K:
            made, keys = self._pending.popleft()
            if not keys.numel():
                continue
            rows = self._lookup(keys)
            rows = rows[rows >= 0]
            B = self._buf
            rows = rows[~B["confirmed"][rows] & (B["born"][rows] == made)]
            self._drop(rows, "unconfirmed")

    def _cap(self) -> None:
        """Over ``max_voxels``: drop the lowest-weight voxels down to ``evict_to`` of it."""
        cap = self.config.max_voxels
        if not cap or self._live <= cap:
            return
        live = self._buf["alive"][:self._n].nonzero()[:, 0]
        excess = self._live - int(cap * self.config.evict_to)
        low = torch.topk(self._buf["weight"][live], excess, largest=False, sorted=False).indices
        self._drop(live[low], "cap")
        self._compact()  # a pass over the map already: the dropped rows go now

    # -- export -------------------------------------------------------------------------------
    def _export(self, rows: Tensor) -> Gaussians:
        B = self._buf
        w = B["weight"][rows]
        if self.config.min_weight > 0:
            rows = rows[w > self.config.min_weight]
            w = B["weight"][rows]
        w = w[:, None]
        q = B["sum_quat"][rows]
        qn = q.norm(dim=-1, keepdim=True)
        # opposite quaternions can cancel; fall back to the best member's
        q = torch.where(qn > 1e-12 * w, q / qn.clamp(min=1e-30), B["best_quat"][rows])
        return Gaussians(means=B["center"][rows], quats=q,
                         scales=torch.exp(B["sum_log_scale"][rows] / w),
                         opacities=B["sum_opacity"][rows] / w[:, 0],
                         sh=B["sum_sh"][rows] / w[:, :, None])

    def gaussians(self) -> Gaussians:
        """The map as Gaussians (one per occupied voxel with enough weight), in key order
        (a copy: later merges do not change it)."""
        return self._export(self._order())

    def gaussians_in_view(self, camera, settings=None) -> Gaussians:
        """The Gaussians of :meth:`gaussians` that a rasterisation from ``camera`` can draw,
        in the same order: a conservative test on each voxel's centre and largest scale
        (the screen box the rasterizer's projection gives is at most the one of an
        isotropic Gaussian of that scale, plus its dilation), so the image is the one of
        the whole map, at the cost of a pass over the centres instead of an export and
        projection of every Gaussian.

        Args:
            camera: a :class:`~gush3r.camera.Camera`.
            settings: the :class:`~gush3r.render.RasterConfig` of the rasterisation (its near
                plane and dilation; default the default).
        """
        from gush3r.render.settings import DEFAULT_SETTINGS

        s = settings or DEFAULT_SETTINGS
        n = self._n
        if not n:
            return self._export(self._order())
        B = self._buf
        view = camera.viewmat.to(self._dtype)
        p = B["center"][:n] @ view[:3, :3].T + view[:3, 3]
        z = p[:, 2]
        z_min = s.near_plane * (1 - 1e-3) - 1e-6  # the near plane, less float32's rounding
        near = z >= z_min
        K = camera.K.to(self._dtype)
        fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
        W, H = camera.width, camera.height
        zs = z.clamp_min(z_min)
        # the rasterizer clamps x/z and y/z to 1.3 times the half field of view
        ux = (p[:, 0] / zs).abs().clamp(max=float(cx.abs().max((W - cx).abs()) / fx
                                              + 0.3 * 0.5 * W / fx))
        uy = (p[:, 1] / zs).abs().clamp(max=float(cy.abs().max((H - cy).abs()) / fy
                                              + 0.3 * 0.5 * H / fy))
        # ||J||_F bounds the Jacobian's gain; sigma the largest axis of the (log-mean) scale
        gain = torch.sqrt(fx ** 2 * (1 + ux ** 2) + fy ** 2 * (1 + uy ** 2)) / zs
        sigma = torch.exp(B["sum_log_scale"][:n].amax(-1) / B["weight"][:n])
        r = 3.34 * torch.sqrt((gain * sigma) ** 2 + s.eps2d) + 2.0
        mx, my = fx * p[:, 0] / zs + cx, fy * p[:, 1] / zs + cy
        inside = near & (mx + r > 0) & (mx - r < W) & (my + r > 0) & (my - r < H)
        return self._export(self._order(inside))

    # -- state --------------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Shaped[Tensor, "..."]]:
        """The map's arrays (live voxels in key order; copies) and its settings."""
        order = self._order()
        sd = {k: self._buf[k][order] for k in self._NAMES}
        c = self.config
        return sd | {
            "voxel_size": torch.tensor(c.voxel_size, dtype=torch.float64),
            "min_weight": torch.tensor(c.min_weight, dtype=torch.float64),
            "unconfirmed_after": torch.tensor(c.unconfirmed_after, dtype=torch.int64),
            "max_voxels": torch.tensor(c.max_voxels, dtype=torch.int64),
            "evict_to": torch.tensor(c.evict_to, dtype=torch.float64),
            "merges": torch.tensor(self.merges, dtype=torch.int64),
            "evicted": torch.tensor([self.evicted["unconfirmed"], self.evicted["cap"]],
                                    dtype=torch.int64)}

    def load_state_dict(self, sd: dict[str, Shaped[Tensor, "..."]]) -> None:
        """Take the arrays of ``sd`` (from :meth:`state_dict`, of this or an earlier version:
        voxels without ``born`` and ``confirmed`` count as confirmed)."""
        n = int(sd["keys"].numel())
        buf = {k: sd[k] for k in self._NAMES if k in sd}
        if "born" not in buf:
            buf["born"] = torch.zeros(n, dtype=torch.int32, device=sd["keys"].device)
            buf["confirmed"] = torch.ones(n, dtype=torch.bool, device=sd["keys"].device)
        buf["alive"] = torch.ones(n, dtype=torch.bool, device=sd["keys"].device)
        self._buf = {k: buf[k] for k in self._ALL}
        self._n = self._ms = self._live = n
        self._runs = []
        self.merges = int(sd["merges"]) if "merges" in sd else 0
        if "evicted" in sd:
            e = sd["evicted"].tolist()
            self.evicted = {"unconfirmed": int(e[0]), "cap": int(e[1])}
        self._journal = None
        self._rebuild_pending()

    @classmethod
    def from_state_dict(cls, sd: dict[str, Shaped[Tensor, "..."]]) -> "SceneMap":
        K = sd["sum_sh"].shape[1]
        deg = int(round(K ** 0.5)) - 1
        cfg = SceneMapConfig(float(sd["voxel_size"]), float(sd["min_weight"]),
                             unconfirmed_after=int(sd.get("unconfirmed_after", 0)),
                             max_voxels=int(sd.get("max_voxels", 0)),
                             evict_to=float(sd.get("evict_to", 0.9)))
        m = cls(cfg, deg, device=sd["center"].device, dtype=sd["center"].dtype)
        m.load_state_dict(sd)
        return m

    def snapshot(self) -> tuple:
        """What :meth:`restore` needs to undo the merges from now on (cheap: references, and
        from now on a journal of the rows merges overwrite). A new snapshot ends the last."""
        self._journal = []
        return (self._buf, self._n, self._ms, self._live, list(self._runs),
                self.merges, dict(self.evicted), list(self._pending), self._journal)

    def restore(self, snap: tuple) -> None:
        """Undo every merge since ``snap`` (:meth:`snapshot`'s, the latest)."""
        (buf, n, ms, live, runs, merges, evicted, pending, journal) = snap
        if journal is not self._journal:
            raise RuntimeError("SceneMap.restore: not the latest snapshot")
        # the rows overwritten in the snapshot's buffers (until new ones replaced them)
        undo = journal[:journal.index(None)] if None in journal else journal
        for rows, old in reversed(undo):
            for k, v in old.items():
                buf[k][rows] = v
        self._buf, self._n, self._ms, self._live = buf, n, ms, live
        self._runs = list(runs)
        self.merges, self.evicted = merges, evicted
        self._pending = deque(pending)
        self._journal = []

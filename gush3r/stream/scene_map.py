"""The metric voxel map of scene Gaussians (GUSH3R eq. 5: ``G_t = Voxelize(G_{t-1}, Ĝ_t)``).

Space is cut into cubes of ``voxel_size`` metres. Each occupied voxel holds one Gaussian:

- its **centre** is the centre of the highest-confidence Gaussian that ever fell in it;
- its other attributes are **confidence-weighted averages** over every Gaussian that fell in
  it, in every frame, kept as running sums (the map never stores members):
  opacity averaged as a probability in [0, 1]; scales averaged in log space (a geometric mean,
  so a few large splats do not dominate); SH coefficients averaged linearly (colour is linear
  in them); quaternions sign-aligned to the quaternion of the voxel's highest-confidence member
  (``q`` and ``-q`` are the same rotation), summed with the weights and normalised on export.

Merging is vectorised (one ``torch.unique`` over the old voxels and the new Gaussians, then
scatter reductions); memory is a few arrays per occupied voxel.
"""

from __future__ import annotations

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


@dataclass
class SceneMapConfig:
    """Attributes:
        voxel_size: cube side in metres.
        min_weight: voxels whose accumulated weight is below this are not exported.
    """

    voxel_size: float = 0.02
    min_weight: float = 0.0

    def __post_init__(self) -> None:
        if not self.voxel_size > 0:
            raise ValueError(f"voxel_size must be > 0 metres, got {self.voxel_size}")


class SceneMap:
    """Accumulated scene Gaussians in a metric voxel grid (sorted by voxel key).

    Args:
        config: voxel size etc.
        sh_degree: SH degree of the Gaussians it will hold.

    Attributes (one row per occupied voxel, ``V`` of them, sorted by key): ``keys`` the voxel
    keys; ``center``, ``best_conf``, ``best_quat`` of the voxel's highest-confidence member;
    ``weight`` the sum of its members' confidences, and the weighted sums ``sum_quat``,
    ``sum_log_scale``, ``sum_opacity``, ``sum_sh``.
    """

    keys: Int[Tensor, " V"]
    center: Float[Tensor, "V 3"]
    best_conf: Float[Tensor, " V"]
    best_quat: Float[Tensor, "V 4"]
    weight: Float[Tensor, " V"]
    sum_quat: Float[Tensor, "V 4"]
    sum_log_scale: Float[Tensor, "V 3"]
    sum_opacity: Float[Tensor, " V"]
    sum_sh: Float[Tensor, "V K 3"]

    def __init__(self, config: SceneMapConfig | None = None, sh_degree: int = 0,
                 device: torch.device | str = "cpu", dtype: torch.dtype = torch.float32) -> None:
        self.config = config or SceneMapConfig()
        self.sh_degree = sh_degree
        K = (sh_degree + 1) ** 2
        z = lambda *s: torch.zeros(*s, device=device, dtype=dtype)  # noqa: E731
        self.keys = torch.zeros(0, dtype=torch.int64, device=device)
        self.center = z(0, 3)
        self.best_conf = z(0)
        self.best_quat = z(0, 4)
        self.weight = z(0)
        self.sum_quat = z(0, 4)
        self.sum_log_scale = z(0, 3)
        self.sum_opacity = z(0)
        self.sum_sh = z(0, K, 3)

    def __len__(self) -> int:
        return int(self.keys.numel())

    @property
    def voxel_size(self) -> float:
        return self.config.voxel_size

    def nbytes(self) -> int:
        return sum(t.numel() * t.element_size() for t in self._arrays())

    _NAMES = ("keys", "center", "best_conf", "best_quat", "weight", "sum_quat",
              "sum_log_scale", "sum_opacity", "sum_sh")

    def _arrays(self) -> list[Tensor]:
        return [getattr(self, k) for k in self._NAMES]

    def merge(self, gaussians: Gaussians, confidence: Float[Tensor, " N"]) -> None:
        """Fold new Gaussians into the map.

        Args:
            gaussians: N Gaussians (world frame) with this map's SH degree.
            confidence: ``(N,)`` positive weights (the prior's confidence).
        """
        N = gaussians.num
        if confidence.shape != (N,):
            raise ValueError(f"confidence must be ({N},), got {tuple(confidence.shape)}")
        if gaussians.sh.shape[1] != self.sum_sh.shape[1]:
            raise ValueError(f"map holds SH degree {self.sh_degree}, got Gaussians with "
                             f"{gaussians.sh.shape[1]} coefficients")
        if N == 0:
            return
        if not bool((confidence > 0).all()):
            raise ValueError("confidences must be > 0")
        dt = self.center.dtype
        g = gaussians
        w = confidence.to(dt)
        q = g.quats.to(dt) / g.quats.to(dt).norm(dim=-1, keepdim=True)
        # members: the old voxels (as their running sums) then the new Gaussians
        keys = torch.cat((self.keys, voxel_keys(g.means.to(torch.float64), self.voxel_size)))
        conf = torch.cat((self.best_conf, w))
        centers = torch.cat((self.center, g.means.to(dt)))
        best_q = torch.cat((self.best_quat, q))
        weights = torch.cat((self.weight, w))
        sq = torch.cat((self.sum_quat, q * w[:, None]))
        sl = torch.cat((self.sum_log_scale, torch.log(g.scales.to(dt)) * w[:, None]))
        so = torch.cat((self.sum_opacity, g.opacities.to(dt) * w))
        ssh = torch.cat((self.sum_sh, g.sh.to(dt) * w[:, None, None]))
        uniq, inv = torch.unique(keys, sorted=True, return_inverse=True)
        V = uniq.numel()
        # the highest-confidence member of each voxel (ties: the earliest member)
        m = torch.full((V,), -torch.inf, dtype=dt, device=conf.device)
        m = m.scatter_reduce(0, inv, conf, reduce="amax")
        idx = torch.arange(keys.numel(), device=keys.device)
        big = torch.full_like(idx, keys.numel())
        cand = torch.where(conf == m[inv], idx, big)
        best = torch.full((V,), keys.numel(), dtype=torch.int64, device=keys.device)
        best = best.scatter_reduce(0, inv, cand, reduce="amin")
        ref_q = best_q[best]
        # sign-align every member's quaternion sum to its voxel's best quaternion
        sign = torch.where((sq * ref_q[inv]).sum(-1) < 0, -1.0, 1.0).to(dt)
        sq = sq * sign[:, None]

        def add(values: Tensor) -> Tensor:
            out = torch.zeros((V,) + values.shape[1:], dtype=dt, device=values.device)
            return out.index_add_(0, inv, values)

        self.keys = uniq
        self.center = centers[best]
        self.best_conf = m
        self.best_quat = ref_q
        self.weight = add(weights)
        self.sum_quat = add(sq)
        self.sum_log_scale = add(sl)
        self.sum_opacity = add(so)
        self.sum_sh = add(ssh)

    def gaussians(self) -> Gaussians:
        """The map as Gaussians (one per occupied voxel with enough weight)."""
        keep = self.weight > self.config.min_weight if self.config.min_weight > 0 else \
            torch.ones_like(self.weight, dtype=torch.bool)
        w = self.weight[keep][:, None]
        q = self.sum_quat[keep]
        qn = q.norm(dim=-1, keepdim=True)
        # opposite quaternions can cancel; fall back to the best member's
        q = torch.where(qn > 1e-12 * w, q / qn.clamp(min=1e-30), self.best_quat[keep])
        return Gaussians(means=self.center[keep], quats=q,
                         scales=torch.exp(self.sum_log_scale[keep] / w),
                         opacities=self.sum_opacity[keep] / w[:, 0],
                         sh=self.sum_sh[keep] / w[:, :, None])

    def state_dict(self) -> dict[str, Shaped[Tensor, "..."]]:
        """The map's arrays (references, not copies) and its settings."""
        return dict(zip(self._NAMES, self._arrays(), strict=True)) | {
            "voxel_size": torch.tensor(self.voxel_size, dtype=torch.float64),
            "min_weight": torch.tensor(self.config.min_weight, dtype=torch.float64)}

    def load_state_dict(self, sd: dict[str, Shaped[Tensor, "..."]]) -> None:
        """Take the arrays of ``sd`` (from :meth:`state_dict`; kept, not copied)."""
        for k in self._NAMES:
            setattr(self, k, sd[k])

    @classmethod
    def from_state_dict(cls, sd: dict[str, Shaped[Tensor, "..."]]) -> "SceneMap":
        K = sd["sum_sh"].shape[1]
        deg = int(round(K ** 0.5)) - 1
        m = cls(SceneMapConfig(float(sd["voxel_size"]), float(sd["min_weight"])), deg,
                device=sd["center"].device, dtype=sd["center"].dtype)
        m.load_state_dict(sd)
        return m

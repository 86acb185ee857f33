"""The :class:`Gaussians` container: a set of 3D Gaussians with activated attributes.

Conventions (see ``DESIGN.md``): means in metres (world frame), quaternions ``wxyz`` unit norm,
scales linear (standard deviations along the local axes, not log), opacities in ``[0, 1]`` (not
logits), colours as SH coefficients ``(N, K, 3)`` with ``K = (deg + 1) ** 2`` and
``colour(d) = max(0, 0.5 + SH(d))``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass
from typing import ClassVar

import torch
from torch import Tensor

from gush3r.rotation import normalize_quat, quat_multiply, quat_to_rotmat, rotmat_to_quat
from gush3r.sh import num_sh_bases, rgb_to_sh, sh_degree_from_bases
from gush3r.sh import rotate_sh as _rotate_sh
from gush3r.typing import Float, Shaped

__all__ = ["Gaussians"]

_Index = int | slice | Tensor | Sequence[int] | Sequence[bool]


@dataclass(eq=False)
class Gaussians:
    """``N`` 3D Gaussians with activated attributes.

    Attributes:
        means: ``(N, 3)`` centres, metres.
        quats: ``(N, 4)`` orientations, wxyz, unit norm.
        scales: ``(N, 3)`` standard deviations along the local axes, linear, positive.
        opacities: ``(N,)`` in ``[0, 1]``.
        sh: ``(N, K, 3)`` SH colour coefficients, ``K = (deg + 1) ** 2``, ``deg`` in ``0..3``.

    Construction checks only what is cheap and never synchronises with a GPU: that every field
    is a tensor of the right shape, the same ``N``, one floating dtype and one device, and that
    ``K`` is a square in ``{1, 4, 9, 16}``. Value checks (finite, positive scales, opacities in
    ``[0, 1]``, unit quaternions) are opt-in through :meth:`validate`, so that building
    containers inside a training step stays cheap.
    """

    means: Float[Tensor, "N 3"]
    quats: Float[Tensor, "N 4"]
    scales: Float[Tensor, "N 3"]
    opacities: Float[Tensor, " N"]
    sh: Float[Tensor, "N K 3"]

    FIELDS: ClassVar[tuple[str, ...]] = ("means", "quats", "scales", "opacities", "sh")

    def __post_init__(self) -> None:
        self._check_structure()

    # ------------------------------------------------------------------ validation

    def _check_structure(self) -> None:
        for name in self.FIELDS:
            value = getattr(self, name)
            if not isinstance(value, Tensor):
                raise TypeError(
                    f"Gaussians.{name} must be a torch.Tensor, got {type(value).__name__}"
                )
        if self.means.ndim != 2 or self.means.shape[1] != 3:
            raise ValueError(
                f"Gaussians.means must have shape (N, 3), got {tuple(self.means.shape)}"
            )
        n = self.means.shape[0]
        expected = {
            "quats": ((n, 4), "(N, 4)"),
            "scales": ((n, 3), "(N, 3)"),
            "opacities": ((n,), "(N,)"),
        }
        for name, (shape, text) in expected.items():
            got = tuple(getattr(self, name).shape)
            if got != shape:
                hint = ""
                if name == "opacities" and got == (n, 1):
                    hint = " (squeeze the last dimension: opacities.squeeze(-1))"
                raise ValueError(
                    f"Gaussians.{name} must have shape {text} with N={n} from means, "
                    f"got {got}{hint}"
                )
        sh_shape = tuple(self.sh.shape)
        if self.sh.ndim != 3 or sh_shape[0] != n or sh_shape[2] != 3:
            raise ValueError(
                f"Gaussians.sh must have shape (N, K, 3) with N={n} from means, got {sh_shape}"
            )
        try:
            sh_degree_from_bases(sh_shape[1])
        except ValueError:
            raise ValueError(
                f"Gaussians.sh has K={sh_shape[1]} bases; K must be (deg+1)^2 in "
                f"{{1, 4, 9, 16}} (deg 0..3)"
            ) from None
        dtype, device = self.means.dtype, self.means.device
        if not self.means.is_floating_point():
            raise ValueError(f"Gaussians.means must have a floating dtype, got {dtype}")
        for name in self.FIELDS[1:]:
            value = getattr(self, name)
            if value.dtype != dtype:
                raise ValueError(
                    f"Gaussians.{name} has dtype {value.dtype} but means has {dtype}; "
                    "all fields must share one floating dtype"
                )
            if value.device != device:
                raise ValueError(
                    f"Gaussians.{name} is on {value.device} but means is on {device}; "
                    "all fields must be on one device"
                )

    def validate(self, check_values: bool = True, *, quat_atol: float = 1e-3) -> Gaussians:
        """Check the container; raise ``ValueError`` naming the field and the problem.

        Args:
            check_values: also check values (this reads them, i.e. synchronises with a GPU):
                all fields finite, scales > 0, opacities in ``[0, 1]``,
                ``| |q| - 1 | <= quat_atol``.
            quat_atol: tolerance on the quaternion norm.

        Returns:
            ``self``, so that ``g = Gaussians(...).validate()`` reads naturally.
        """
        self._check_structure()
        if not check_values:
            return self
        with torch.no_grad():
            for name in self.FIELDS:
                value = getattr(self, name)
                bad = ~torch.isfinite(value)
                if value.ndim > 1:
                    bad = bad.flatten(1).any(dim=1)
                _raise_if_any(bad, f"Gaussians.{name} has non-finite values (NaN or inf)")
            _raise_if_any(
                (self.scales <= 0).any(dim=1), "Gaussians.scales must be > 0 (linear scales)"
            )
            _raise_if_any(
                (self.opacities < 0) | (self.opacities > 1),
                "Gaussians.opacities must be in [0, 1] (activated, not logits)",
            )
            norms = self.quats.norm(dim=1)
            zero = norms == 0  # no rotation at any tolerance
            if zero.any():
                first = int(zero.nonzero()[0, 0])
                raise ValueError(f"Gaussians.quats has a zero quaternion at index {first}")
            norm_err = (norms - 1).abs()
            _raise_if_any(
                norm_err > quat_atol,
                f"Gaussians.quats must have unit norm (tolerance {quat_atol})",
            )
        return self

    # ------------------------------------------------------------------ properties

    @property
    def num(self) -> int:
        """Number of Gaussians ``N``."""
        return self.means.shape[0]

    def __len__(self) -> int:
        return self.num

    @property
    def sh_degree(self) -> int:
        """SH degree ``deg`` (``K = (deg + 1) ** 2``)."""
        return sh_degree_from_bases(self.sh.shape[1])

    @property
    def device(self) -> torch.device:
        return self.means.device

    @property
    def dtype(self) -> torch.dtype:
        return self.means.dtype

    def __repr__(self) -> str:
        return (
            f"Gaussians(num={self.num}, sh_degree={self.sh_degree}, dtype={self.dtype}, "
            f"device={self.device})"
        )

    # ------------------------------------------------------------------ construction

    @classmethod
    def empty(
        cls,
        sh_degree: int = 0,
        *,
        device: torch.device | str | None = None,
        dtype: torch.dtype = torch.float32,
    ) -> Gaussians:
        """A container with ``N = 0`` Gaussians of the given SH degree."""
        k = num_sh_bases(sh_degree)
        kw = {"device": device, "dtype": dtype}
        return cls(
            means=torch.empty(0, 3, **kw),
            quats=torch.empty(0, 4, **kw),
            scales=torch.empty(0, 3, **kw),
            opacities=torch.empty(0, **kw),
            sh=torch.empty(0, k, 3, **kw),
        )

    @classmethod
    def from_points(
        cls,
        means: Float[Tensor, "N 3"],
        colors: Shaped[Tensor, "N 3"],
        scale: float | Float[Tensor, " N"] = 0.01,
        opacity: float | Float[Tensor, " N"] = 0.5,
        *,
        sh_degree: int = 0,
    ) -> Gaussians:
        """Isotropic Gaussians with identity orientation at points with colours.

        Args:
            means: ``(N, 3)`` floating positions; sets the dtype and device.
            colors: ``(N, 3)`` floating RGB in ``[0, 1]``, or ``uint8`` in ``[0, 255]``.
                They become the DC SH coefficient ``(c - 0.5) / C0``.
            scale: isotropic standard deviation, a positive float or ``(N,)`` tensor.
            opacity: a float or ``(N,)`` tensor in ``[0, 1]``.
            sh_degree: SH degree of the result; bands above 0 are zero.

        Returns:
            :class:`Gaussians` with ``N`` entries.
        """
        if not isinstance(means, Tensor) or means.ndim != 2 or means.shape[1] != 3:
            shape = tuple(means.shape) if isinstance(means, Tensor) else type(means).__name__
            raise ValueError(f"from_points: means must be an (N, 3) tensor, got {shape}")
        if not means.is_floating_point():
            raise ValueError(f"from_points: means must be floating, got {means.dtype}")
        n, dtype, device = means.shape[0], means.dtype, means.device
        if not isinstance(colors, Tensor) or tuple(colors.shape) != (n, 3):
            shape = tuple(colors.shape) if isinstance(colors, Tensor) else type(colors).__name__
            raise ValueError(f"from_points: colors must be an ({n}, 3) tensor, got {shape}")
        if colors.dtype == torch.uint8:
            colors = colors.to(device=device, dtype=dtype) / 255.0
        elif colors.is_floating_point():
            colors = colors.to(device=device, dtype=dtype)
            if n and (colors.min() < 0 or colors.max() > 1):
                raise ValueError(
                    "from_points: floating colors must be in [0, 1] "
                    f"(got min {colors.min().item():.4g}, max {colors.max().item():.4g}); "
                    "pass uint8 for 0..255"
                )
        else:
            raise ValueError(
                f"from_points: colors must be floating in [0, 1] or uint8, got {colors.dtype}"
            )
        scale_t = _per_point(scale, n, "scale", dtype, device)
        if n and (scale_t <= 0).any():
            raise ValueError("from_points: scale must be > 0")
        opacity_t = _per_point(opacity, n, "opacity", dtype, device)
        if n and ((opacity_t < 0) | (opacity_t > 1)).any():
            raise ValueError("from_points: opacity must be in [0, 1]")
        k = num_sh_bases(sh_degree)
        sh = torch.zeros(n, k, 3, dtype=dtype, device=device)
        sh[:, 0] = rgb_to_sh(colors)
        quats = torch.zeros(n, 4, dtype=dtype, device=device)
        quats[:, 0] = 1.0
        return cls(
            means=means,
            quats=quats,
            scales=scale_t[:, None].expand(n, 3).clone(),
            opacities=opacity_t.clone(),
            sh=sh,
        )

    @classmethod
    def cat(cls, items: Sequence[Gaussians]) -> Gaussians:
        """Concatenate containers along ``N``.

        Containers of lower SH degree are padded with zero coefficients up to the highest
        degree among ``items`` (a zero band adds nothing to the colour). All items must share
        dtype and device.

        Args:
            items: a non-empty sequence of :class:`Gaussians`.

        Returns:
            :class:`Gaussians` with ``sum(len(g) for g in items)`` entries.
        """
        items = list(items)
        if not items:
            raise ValueError("Gaussians.cat needs at least one Gaussians, got an empty sequence")
        for i, g in enumerate(items):
            if not isinstance(g, Gaussians):
                raise TypeError(f"Gaussians.cat: item {i} is a {type(g).__name__}, not Gaussians")
            if g.dtype != items[0].dtype or g.device != items[0].device:
                raise ValueError(
                    f"Gaussians.cat: item {i} has dtype {g.dtype} on {g.device}, item 0 has "
                    f"{items[0].dtype} on {items[0].device}; convert with .to() first"
                )
        k = max(g.sh.shape[1] for g in items)
        shs = []
        for g in items:
            pad = k - g.sh.shape[1]
            shs.append(torch.nn.functional.pad(g.sh, (0, 0, 0, pad)) if pad else g.sh)
        return cls(
            means=torch.cat([g.means for g in items]),
            quats=torch.cat([g.quats for g in items]),
            scales=torch.cat([g.scales for g in items]),
            opacities=torch.cat([g.opacities for g in items]),
            sh=torch.cat(shs),
        )

    # ------------------------------------------------------------------ selection, conversion

    def __getitem__(self, index: _Index) -> Gaussians:
        """Select Gaussians; the result is always a :class:`Gaussians` (``N`` kept as a dim).

        Args:
            index: a ``(N,)`` bool mask, an integer index tensor or list, a slice, or an int
                (which gives a container with one Gaussian).
        """
        n = self.num
        if isinstance(index, bool):
            raise TypeError("Gaussians index must not be a bool; use a (N,) bool mask")
        if isinstance(index, int):
            if not -n <= index < n:
                raise IndexError(f"Gaussians index {index} out of range for N={n}")
            index = index % n
            index = slice(index, index + 1)
        elif not isinstance(index, (slice, Tensor)):
            index = torch.as_tensor(index, device=self.device)
        if isinstance(index, Tensor):
            index = index.to(self.device)
            if index.dtype == torch.bool:
                if tuple(index.shape) != (n,):
                    raise ValueError(
                        f"Gaussians bool mask must have shape ({n},), got {tuple(index.shape)}"
                    )
            elif index.is_floating_point() or index.is_complex():
                raise ValueError(
                    f"Gaussians index tensor must be integer or bool, got {index.dtype}"
                )
            elif index.ndim != 1:
                raise ValueError(
                    f"Gaussians index tensor must be 1-D, got shape {tuple(index.shape)}"
                )
        return self._map(lambda t: t[index])

    def select(self, index: _Index) -> Gaussians:
        """Same as ``self[index]``."""
        return self[index]

    def _map(self, fn) -> Gaussians:
        return type(self)(**{name: fn(getattr(self, name)) for name in self.FIELDS})

    def replace(self, **changes: Float[Tensor, "N ..."]) -> Gaussians:
        """A copy with some fields replaced (``dataclasses.replace``; fields are shared)."""
        return dataclasses.replace(self, **changes)

    def to(
        self,
        device: torch.device | str | None = None,
        dtype: torch.dtype | None = None,
    ) -> Gaussians:
        """Move and/or cast every field; ``dtype`` must be floating."""
        if dtype is not None and not dtype.is_floating_point:
            raise ValueError(f"Gaussians.to: dtype must be floating, got {dtype}")
        return self._map(lambda t: t.to(device=device, dtype=dtype))

    def detach(self) -> Gaussians:
        """Every field detached from the autograd graph (storage shared)."""
        return self._map(Tensor.detach)

    def clone(self) -> Gaussians:
        """Every field cloned (new storage; stays in the autograd graph)."""
        return self._map(Tensor.clone)

    def requires_grad_(self, flag: bool = True) -> Gaussians:
        """Set ``requires_grad`` on every field in place; returns ``self``."""
        for name in self.FIELDS:
            getattr(self, name).requires_grad_(flag)
        return self

    # ------------------------------------------------------------------ geometry

    def rotmats(self) -> Float[Tensor, "N 3 3"]:
        """``(N, 3, 3)`` rotation matrices of :attr:`quats`."""
        return quat_to_rotmat(self.quats)

    def covariances(self) -> Float[Tensor, "N 3 3"]:
        """``(N, 3, 3)`` world covariances ``R diag(scales^2) R^T``."""
        R = self.rotmats()
        M = R * self.scales[:, None, :]
        return M @ M.transpose(-1, -2)

    def transform(self, T: Float[Tensor, "4 4"], *, rotate_sh: bool = True,
                  atol: float = 1e-4) -> Gaussians:
        """Apply a rigid or similarity transform ``x -> s R x + t``.

        ``T`` is ``[[s R, t], [0, 0, 0, 1]]`` with ``R`` a rotation (det +1) and ``s > 0`` a
        uniform scale; ``s`` is recovered as ``det(T[:3, :3]) ** (1/3)``. Then:

        - means ``-> s R m + t``;
        - quats ``-> q(R) * q`` (Hamilton product), renormalised;
        - scales ``-> s * scales``; opacities unchanged;
        - SH: the DC term is unchanged. With ``rotate_sh=True`` (default) bands 1..3 are rotated
          with the real Wigner-D matrices (:func:`gush3r.sh.rotate_sh`), so each Gaussian shows
          the same colour along the transformed viewing direction as before. With
          ``rotate_sh=False`` the view-dependent bands are copied as they are, i.e. NOT rotated
          (exact only for degree 0 or ``R = I``).

        Differentiable with respect to the fields and to ``T``.

        Args:
            T: ``(4, 4)`` transform (cast to this container's dtype and device).
            rotate_sh: rotate the view-dependent SH bands.
            atol: tolerance for ``R`` to be orthonormal and the last row to be ``[0, 0, 0, 1]``.

        Returns:
            a new :class:`Gaussians`.
        """
        if not isinstance(T, Tensor):
            T = torch.as_tensor(T)
        if tuple(T.shape) != (4, 4):
            raise ValueError(f"transform: T must have shape (4, 4), got {tuple(T.shape)}")
        T = T.to(device=self.device, dtype=self.dtype)
        s, R, t = _decompose_similarity(T, atol)
        means = s * (self.means @ R.transpose(0, 1)) + t
        quats = normalize_quat(quat_multiply(rotmat_to_quat(R), self.quats))
        sh = _rotate_sh(self.sh, R) if rotate_sh else self.sh.clone()
        return type(self)(
            means=means,
            quats=quats,
            scales=s * self.scales,
            opacities=self.opacities.clone(),
            sh=sh,
        )


# ---------------------------------------------------------------------- helpers


def _raise_if_any(bad: Tensor, message: str) -> None:
    count = int(bad.sum().item())
    if count:
        first = int(torch.nonzero(bad)[0, 0].item())
        raise ValueError(f"{message}: {count} bad entries, first at index {first}")


def _per_point(
    value: float | Tensor, n: int, name: str, dtype: torch.dtype, device: torch.device
) -> Tensor:
    if isinstance(value, Tensor):
        if value.ndim == 0:
            return value.to(device=device, dtype=dtype).expand(n)
        if tuple(value.shape) != (n,):
            raise ValueError(
                f"from_points: {name} must be a float or an ({n},) tensor, "
                f"got shape {tuple(value.shape)}"
            )
        return value.to(device=device, dtype=dtype)
    return torch.full((n,), float(value), dtype=dtype, device=device)


def _decompose_similarity(T: Tensor, atol: float) -> tuple[Tensor, Tensor, Tensor]:
    """Split ``(4, 4)`` ``[[s R, t], [0, 1]]`` into ``s ()``, ``R (3, 3)``, ``t (3,)``."""
    Td = T.detach()
    bottom = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=T.dtype, device=T.device)
    if not torch.allclose(Td[3], bottom, rtol=0.0, atol=atol):
        raise ValueError(f"transform: last row of T must be [0, 0, 0, 1], got {Td[3].tolist()}")
    A = T[:3, :3]
    det = torch.linalg.det(A)
    if not det.detach() > 0:
        raise ValueError(
            f"transform: det(T[:3, :3]) = {det.item():.6g}; a rigid or similarity transform "
            "needs a positive determinant (no reflection, no degenerate scale)"
        )
    s = det.pow(1.0 / 3.0)
    R = A / s
    eye = torch.eye(3, dtype=T.dtype, device=T.device)
    err = (R.detach().transpose(0, 1) @ R.detach() - eye).abs().max().item()
    if err > atol:
        raise ValueError(
            f"transform: T[:3, :3] is not a uniform scale times a rotation "
            f"(max |R^T R - I| = {err:.3g} > atol {atol})"
        )
    return s, R, T[:3, 3]

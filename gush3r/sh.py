"""Real spherical harmonics (degrees 0..3) as used by 3D Gaussian Splatting.

Conventions (the INRIA / gsplat ones, see ``DESIGN.md``):

- coefficients are ``(..., K, 3)`` with ``K = (deg + 1) ** 2`` bases ordered band by band,
  ``m = -l .. l`` inside band ``l``;
- the colour seen along a direction ``d`` is ``max(0, 0.5 + sum_k sh[k] * Y_k(d))``;
- the basis is the real orthonormal one with the 3DGS sign convention, e.g. band 1 is
  ``(-C1 * y, C1 * z, -C1 * x)`` for a unit direction ``(x, y, z)``.

``rotate_sh`` rotates the coefficients with the real Wigner-D matrices of each band, so that
the rotated function evaluated at the rotated direction equals the original one at the
original direction.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

__all__ = [
    "MAX_SH_DEGREE",
    "SH_C0",
    "eval_sh",
    "num_sh_bases",
    "rgb_to_sh",
    "rotate_sh",
    "sh_basis",
    "sh_degree_from_bases",
    "sh_to_rgb",
    "wigner_d_real",
]

MAX_SH_DEGREE = 3
SH_C0 = 0.28209479177387814  # 1 / (2 sqrt(pi))

# Normalisation constants of the real SH basis, written from their closed forms.
_C1 = math.sqrt(3.0 / (4.0 * math.pi))
_C2 = (
    math.sqrt(15.0 / math.pi) / 2.0,
    -math.sqrt(15.0 / math.pi) / 2.0,
    math.sqrt(5.0 / math.pi) / 4.0,
    -math.sqrt(15.0 / math.pi) / 2.0,
    math.sqrt(15.0 / math.pi) / 4.0,
)
_C3 = (
    -math.sqrt(35.0 / (2.0 * math.pi)) / 4.0,
    math.sqrt(105.0 / math.pi) / 2.0,
    -math.sqrt(21.0 / (2.0 * math.pi)) / 4.0,
    math.sqrt(7.0 / math.pi) / 4.0,
    -math.sqrt(21.0 / (2.0 * math.pi)) / 4.0,
    math.sqrt(105.0 / math.pi) / 4.0,
    -math.sqrt(35.0 / (2.0 * math.pi)) / 4.0,
)


def num_sh_bases(degree: int) -> int:
    """Number of SH bases ``K = (degree + 1) ** 2`` for ``degree`` in ``0..3``."""
    if isinstance(degree, bool) or not isinstance(degree, int):
        raise TypeError(f"SH degree must be an int, got {type(degree).__name__}")
    if not 0 <= degree <= MAX_SH_DEGREE:
        raise ValueError(f"SH degree must be in 0..{MAX_SH_DEGREE}, got {degree}")
    return (degree + 1) ** 2


def sh_degree_from_bases(num_bases: int) -> int:
    """Inverse of :func:`num_sh_bases`: 1, 4, 9, 16 -> 0, 1, 2, 3; anything else is an error."""
    if isinstance(num_bases, bool) or not isinstance(num_bases, int):
        raise TypeError(f"number of SH bases must be an int, got {type(num_bases).__name__}")
    for degree in range(MAX_SH_DEGREE + 1):
        if (degree + 1) ** 2 == num_bases:
            return degree
    raise ValueError(
        f"number of SH bases must be one of 1, 4, 9, 16 (degree 0..{MAX_SH_DEGREE}), "
        f"got {num_bases}"
    )


def rgb_to_sh(rgb: Tensor) -> Tensor:
    """DC SH coefficient whose colour is ``rgb``: ``(rgb - 0.5) / C0``.

    Args:
        rgb: ``(..., 3)`` colours (usually in ``[0, 1]``).

    Returns:
        ``(..., 3)`` DC coefficients (the ``k = 0`` slice of ``sh``).
    """
    return (rgb - 0.5) / SH_C0


def sh_to_rgb(sh_dc: Tensor) -> Tensor:
    """Colour of a DC SH coefficient: ``0.5 + C0 * sh_dc`` (not clamped).

    Args:
        sh_dc: ``(..., 3)`` DC coefficients.

    Returns:
        ``(..., 3)`` colours.
    """
    return 0.5 + SH_C0 * sh_dc


def sh_basis(degree: int, dirs: Tensor) -> Tensor:
    """Real SH basis functions evaluated at directions.

    Args:
        degree: SH degree in ``0..3``.
        dirs: ``(..., 3)`` directions; they are normalised here (need not be unit).

    Returns:
        ``(..., (degree + 1) ** 2)`` basis values, band by band, ``m = -l .. l``.
    """
    num = num_sh_bases(degree)
    if not isinstance(dirs, Tensor) or dirs.ndim < 1 or dirs.shape[-1] != 3:
        shape = tuple(dirs.shape) if isinstance(dirs, Tensor) else type(dirs).__name__
        raise ValueError(f"dirs must be a tensor of shape (..., 3), got {shape}")
    d = dirs / dirs.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    x, y, z = d.unbind(-1)
    out = [torch.full_like(x, SH_C0)]
    if degree >= 1:
        out += [-_C1 * y, _C1 * z, -_C1 * x]
    if degree >= 2:
        xx, yy, zz = x * x, y * y, z * z
        out += [
            _C2[0] * x * y,
            _C2[1] * y * z,
            _C2[2] * (2.0 * zz - xx - yy),
            _C2[3] * x * z,
            _C2[4] * (xx - yy),
        ]
    if degree >= 3:
        out += [
            _C3[0] * y * (3.0 * xx - yy),
            _C3[1] * x * y * z,
            _C3[2] * y * (4.0 * zz - xx - yy),
            _C3[3] * z * (2.0 * zz - 3.0 * xx - 3.0 * yy),
            _C3[4] * x * (4.0 * zz - xx - yy),
            _C3[5] * z * (xx - yy),
            _C3[6] * x * (xx - 3.0 * yy),
        ]
    basis = torch.stack(out, dim=-1)
    assert basis.shape[-1] == num
    return basis


def eval_sh(sh: Tensor, dirs: Tensor, degree: int | None = None) -> Tensor:
    """Evaluate SH coefficients along directions (without the ``+0.5`` and clamp).

    Args:
        sh: ``(..., K, 3)`` coefficients, ``K = (deg + 1) ** 2``.
        dirs: ``(..., 3)`` directions (broadcast against ``sh``'s leading dims; normalised here).
        degree: use only bands ``0..degree`` (default: all of ``sh``).

    Returns:
        ``(..., 3)`` values ``sum_k sh[..., k, :] * Y_k(dirs)``.
    """
    if not isinstance(sh, Tensor) or sh.ndim < 2 or sh.shape[-1] != 3:
        shape = tuple(sh.shape) if isinstance(sh, Tensor) else type(sh).__name__
        raise ValueError(f"sh must be a tensor of shape (..., K, 3), got {shape}")
    full = sh_degree_from_bases(sh.shape[-2])
    if degree is None:
        degree = full
    if degree > full:
        raise ValueError(f"degree {degree} exceeds the degree {full} of sh (K={sh.shape[-2]})")
    basis = sh_basis(degree, dirs)  # (..., k)
    k = basis.shape[-1]
    return (basis[..., :, None] * sh[..., :k, :]).sum(dim=-2)


# --- rotation (real Wigner-D matrices) --------------------------------------------------------

_SAMPLE_DIRS_COUNT = 64
_PINV_CACHE: dict[tuple[torch.dtype, torch.device], tuple[Tensor, list[Tensor]]] = {}


def _fibonacci_dirs(n: int) -> Tensor:
    """``(n, 3)`` float64 unit directions spread evenly on the sphere."""
    i = torch.arange(n, dtype=torch.float64) + 0.5
    z = 1.0 - 2.0 * i / n
    r = torch.sqrt(1.0 - z * z)
    phi = i * math.pi * (3.0 - math.sqrt(5.0))
    return torch.stack([r * torch.cos(phi), r * torch.sin(phi), z], dim=-1)


def _band_pinvs(dtype: torch.dtype, device: torch.device) -> tuple[Tensor, list[Tensor]]:
    """Sample directions ``(S, 3)`` and, per band l = 1..3, ``pinv(Y_l(dirs))`` ``(2l+1, S)``."""
    key = (dtype, device)
    if key not in _PINV_CACHE:
        dirs = _fibonacci_dirs(_SAMPLE_DIRS_COUNT)
        basis = sh_basis(MAX_SH_DEGREE, dirs)  # (S, 16) float64
        pinvs = [torch.linalg.pinv(basis[:, l * l : (l + 1) ** 2]) for l in range(1, 4)]
        _PINV_CACHE[key] = (
            dirs.to(device=device, dtype=dtype),
            [p.to(device=device, dtype=dtype) for p in pinvs],
        )
    return _PINV_CACHE[key]


def wigner_d_real(R: Tensor, degree: int) -> list[Tensor]:
    """Real-basis Wigner-D matrices of a rotation for bands ``1..degree``.

    ``D_l`` satisfies ``Y_l(R^T d) = D_l @ Y_l(d)`` for every direction ``d``, where ``Y_l`` is
    the column of the ``2l + 1`` basis functions of band ``l``. It is obtained exactly (up to
    rounding) by evaluating the basis at ``S = 64`` fixed directions and their rotations and
    solving the linear system with a precomputed pseudo-inverse: the band is closed under
    rotation, so the least-squares system is consistent and its solution is the Wigner matrix.

    Args:
        R: ``(..., 3, 3)`` rotation matrices.
        degree: highest band, ``0..3``.

    Returns:
        list of ``degree`` tensors, ``D_l`` of shape ``(..., 2l+1, 2l+1)`` for ``l = 1..degree``.
    """
    num_sh_bases(degree)
    if not isinstance(R, Tensor) or R.ndim < 2 or R.shape[-2:] != (3, 3):
        shape = tuple(R.shape) if isinstance(R, Tensor) else type(R).__name__
        raise ValueError(f"R must be a tensor of shape (..., 3, 3), got {shape}")
    if degree == 0:
        return []
    dirs, pinvs = _band_pinvs(R.dtype, R.device)
    # rows of dirs @ R are (R^T d)^T
    rotated = torch.matmul(dirs, R)  # (..., S, 3)
    basis_rot = sh_basis(degree, rotated)  # (..., S, K)
    mats = []
    for l in range(1, degree + 1):
        b = basis_rot[..., l * l : (l + 1) ** 2]  # (..., S, 2l+1) = Y0 @ D^T
        mats.append(torch.matmul(pinvs[l - 1], b).transpose(-1, -2))
    return mats


def rotate_sh(sh: Tensor, R: Tensor) -> Tensor:
    """Rotate SH coefficients so that the colour field turns with the rotation ``R``.

    The result ``sh'`` satisfies ``eval_sh(sh', R @ d) == eval_sh(sh, d)`` for all directions
    ``d``. The DC band is unchanged; bands 1..3 are multiplied by their real Wigner-D matrices.

    Args:
        sh: ``(..., K, 3)`` coefficients, ``K`` in ``{1, 4, 9, 16}``.
        R: ``(3, 3)`` rotation, or ``(..., 3, 3)`` broadcastable with ``sh``'s leading dims
            (e.g. one rotation per Gaussian, ``(N, 3, 3)`` for ``sh`` of ``(N, K, 3)``).

    Returns:
        ``(..., K, 3)`` rotated coefficients (same dtype as ``sh``).
    """
    if not isinstance(sh, Tensor) or sh.ndim < 2 or sh.shape[-1] != 3:
        shape = tuple(sh.shape) if isinstance(sh, Tensor) else type(sh).__name__
        raise ValueError(f"sh must be a tensor of shape (..., K, 3), got {shape}")
    degree = sh_degree_from_bases(sh.shape[-2])
    if degree == 0:
        return sh.clone()
    mats = wigner_d_real(R.to(sh.dtype), degree)
    bands = [sh[..., :1, :]]
    for l, D in enumerate(mats, start=1):
        c = sh[..., l * l : (l + 1) ** 2, :]  # (..., 2l+1, 3)
        # c'_i = sum_j D_ji c_j
        bands.append(torch.matmul(D.transpose(-1, -2), c))
    return torch.cat(bands, dim=-2)

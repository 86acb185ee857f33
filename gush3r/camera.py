"""Pinhole cameras (OpenCV convention). (The sim(3) alignment helpers are :mod:`gush3r.sim3`.)

Conventions (see ``DESIGN.md``):

- camera axes are OpenCV: x right, y down, z forward (the camera looks along +z);
- poses are camera-to-world ``c2w`` 4x4, ``x_world = R x_cam + t``;
- intrinsics ``K`` are 3x3 in pixels with pixel centres at ``+0.5`` (gsplat): the pixel in
  column ``i``, row ``j`` covers ``[i, i + 1) x [j, j + 1)`` and its centre is
  ``(i + 0.5, j + 0.5)``; a camera point ``p`` projects to ``u = fx p_x / p_z + cx``,
  ``v = fy p_y / p_z + cy``. The image spans ``[0, width] x [0, height]``.
"""

from __future__ import annotations

import math
import operator
from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from gush3r.sim3 import apply_sim3, sim3_to_matrix, umeyama_sim3  # moved to sim3; kept one release
from gush3r.typing import Float

__all__ = [
    "ORTHONORMAL_ATOL",
    "Camera",
    "apply_sim3",
    "sim3_to_matrix",
    "umeyama_sim3",
    "world_to_camera",
]

ORTHONORMAL_ATOL = 1e-4
"""Tolerance on ``max |R^T R - I|`` and on the fixed rows of ``K`` and ``c2w``."""


@dataclass(eq=False)
class Camera:
    """One pinhole camera, or ``C`` cameras sharing one image size.

    Attributes:
        K: ``(3, 3)`` or ``(C, 3, 3)`` intrinsics in pixels, ``[[fx, s, cx], [0, fy, cy],
            [0, 0, 1]]``, pixel centres at ``+0.5``.
        c2w: ``(4, 4)`` or ``(C, 4, 4)`` camera-to-world pose, OpenCV axes.
        width: image width in pixels (``>= 1``).
        height: image height in pixels (``>= 1``).

    If exactly one of ``K`` and ``c2w`` is batched the other is broadcast (expanded, storage
    shared) to ``C``. Construction checks shapes, dtype and device, ``K``'s last row
    ``[0, 0, 1]`` and ``K[1, 0] == 0``, ``fx, fy > 0``, ``c2w``'s last row ``[0, 0, 0, 1]`` and
    its rotation orthonormal with det +1 (within :data:`ORTHONORMAL_ATOL`).
    """

    K: Float[Tensor, "*C 3 3"]
    c2w: Float[Tensor, "*C 4 4"]
    width: int
    height: int

    def __post_init__(self) -> None:
        for name in ("K", "c2w"):
            value = getattr(self, name)
            if not isinstance(value, Tensor):
                raise TypeError(f"Camera.{name} must be a torch.Tensor, got {type(value).__name__}")
            if not value.is_floating_point():
                raise ValueError(f"Camera.{name} must have a floating dtype, got {value.dtype}")
        if self.K.dtype != self.c2w.dtype:
            raise ValueError(f"Camera.K has dtype {self.K.dtype} but c2w has {self.c2w.dtype}")
        if self.K.device != self.c2w.device:
            raise ValueError(f"Camera.K is on {self.K.device} but c2w is on {self.c2w.device}")
        if self.K.shape[-2:] != (3, 3) or self.K.ndim not in (2, 3):
            raise ValueError(
                f"Camera.K must have shape (3, 3) or (C, 3, 3), got {tuple(self.K.shape)}"
            )
        if self.c2w.shape[-2:] != (4, 4) or self.c2w.ndim not in (2, 3):
            raise ValueError(
                f"Camera.c2w must have shape (4, 4) or (C, 4, 4), got {tuple(self.c2w.shape)}"
            )
        if self.K.ndim == 3 and self.c2w.ndim == 3 and self.K.shape[0] != self.c2w.shape[0]:
            raise ValueError(
                f"Camera.K has {self.K.shape[0]} cameras but c2w has {self.c2w.shape[0]}"
            )
        if self.K.ndim == 3 and self.c2w.ndim == 2:
            self.c2w = self.c2w.expand(self.K.shape[0], 4, 4)
        elif self.c2w.ndim == 3 and self.K.ndim == 2:
            self.K = self.K.expand(self.c2w.shape[0], 3, 3)
        self.width = _as_size(self.width, "width")
        self.height = _as_size(self.height, "height")
        self._check_values()

    def _check_values(self) -> None:
        tol = ORTHONORMAL_ATOL
        with torch.no_grad():
            K = self.K.detach().reshape(-1, 3, 3)
            P = self.c2w.detach().reshape(-1, 4, 4)
            last = torch.tensor([0.0, 0.0, 1.0], dtype=K.dtype, device=K.device)
            bottom = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=P.dtype, device=P.device)
            R = P[:, :3, :3]
            eye = torch.eye(3, dtype=P.dtype, device=P.device)
            ortho_err = (R.transpose(-1, -2) @ R - eye).abs().amax(dim=(-1, -2))
            checks = [
                (~torch.isfinite(K).flatten(1).all(dim=1), "K has non-finite values"),
                (
                    ((K[:, 2] - last).abs() > tol).any(dim=1) | (K[:, 1, 0].abs() > tol),
                    "K must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]]",
                ),
                (~((K[:, 0, 0] > 0) & (K[:, 1, 1] > 0)), "K must have fx, fy > 0"),
                (~torch.isfinite(P).flatten(1).all(dim=1), "c2w has non-finite values"),
                (((P[:, 3] - bottom).abs() > tol).any(dim=1), "c2w last row must be [0, 0, 0, 1]"),
                (
                    ortho_err > tol,
                    f"c2w rotation is not orthonormal (max |R^T R - I| > {tol})",
                ),
            ]
            for bad, message in checks:
                _raise_first(bad, message, K if message.startswith("K") else P, self.is_batched)
            det = torch.linalg.det(R) if R.numel() else torch.ones(0, dtype=P.dtype)
            _raise_first(
                ~(det > 0),
                "c2w rotation has det -1 (a reflection); need det +1",
                P,
                self.is_batched,
            )

    # ------------------------------------------------------------------ properties

    @property
    def is_batched(self) -> bool:
        return self.c2w.ndim == 3

    @property
    def num_cameras(self) -> int:
        """``C`` for a batched camera, 1 otherwise."""
        return self.c2w.shape[0] if self.is_batched else 1

    @property
    def dtype(self) -> torch.dtype:
        return self.c2w.dtype

    @property
    def device(self) -> torch.device:
        return self.c2w.device

    @property
    def fx(self) -> Float[Tensor, "*C"]:
        """``()`` or ``(C,)``."""
        return self.K[..., 0, 0]

    @property
    def fy(self) -> Float[Tensor, "*C"]:
        """``()`` or ``(C,)``."""
        return self.K[..., 1, 1]

    @property
    def cx(self) -> Float[Tensor, "*C"]:
        """``()`` or ``(C,)``."""
        return self.K[..., 0, 2]

    @property
    def cy(self) -> Float[Tensor, "*C"]:
        """``()`` or ``(C,)``."""
        return self.K[..., 1, 2]

    @property
    def viewmat(self) -> Float[Tensor, "*C 4 4"]:
        """World-to-camera ``(4, 4)`` or ``(C, 4, 4)``: ``[[R^T, -R^T t], [0, 0, 0, 1]]``
        (:func:`world_to_camera` of :attr:`c2w`)."""
        return world_to_camera(self.c2w)

    @property
    def center(self) -> Float[Tensor, "*C 3"]:
        """Camera centre in world coordinates, ``(3,)`` or ``(C, 3)``."""
        return self.c2w[..., :3, 3]

    def __repr__(self) -> str:
        batch = f"C={self.num_cameras}, " if self.is_batched else ""
        return (
            f"Camera({batch}width={self.width}, height={self.height}, dtype={self.dtype}, "
            f"device={self.device})"
        )

    # ------------------------------------------------------------------ indexing, conversion

    def __getitem__(self, index: int | slice) -> Camera:
        """``int`` -> an unbatched camera; ``slice`` -> a batched camera."""
        if isinstance(index, bool):
            raise TypeError("Camera index must be an int or a slice, not a bool")
        if isinstance(index, slice):
            if not self.is_batched:
                raise TypeError("slicing needs a batched Camera; this one is unbatched")
            return Camera(self.K[index], self.c2w[index], self.width, self.height)
        try:
            i = operator.index(index)
        except TypeError:
            raise TypeError(
                f"Camera index must be an int or a slice, got {type(index).__name__}"
            ) from None
        n = self.num_cameras
        if not -n <= i < n:
            raise IndexError(f"Camera index {i} out of range for {n} camera(s)")
        if not self.is_batched:
            return self
        return Camera(self.K[i], self.c2w[i], self.width, self.height)

    def __iter__(self) -> Iterator[Camera]:
        for i in range(self.num_cameras):
            yield self[i]

    def to(
        self, device: torch.device | str | None = None, dtype: torch.dtype | None = None
    ) -> Camera:
        """Move and/or cast ``K`` and ``c2w``; ``dtype`` must be floating."""
        if dtype is not None and not dtype.is_floating_point:
            raise ValueError(f"Camera.to: dtype must be floating, got {dtype}")
        return Camera(
            self.K.to(device=device, dtype=dtype),
            self.c2w.to(device=device, dtype=dtype),
            self.width,
            self.height,
        )

    # ------------------------------------------------------------------ construction

    @classmethod
    def from_fov(
        cls,
        fov_x_deg: float,
        width: int,
        height: int,
        c2w: Float[Tensor, "*C 4 4"] | None = None,
    ) -> Camera:
        """Camera with square pixels and the principal point at the image centre.

        ``fx = fy = (width / 2) / tan(fov_x / 2)``, ``cx = width / 2``, ``cy = height / 2``.

        Args:
            fov_x_deg: horizontal field of view in degrees, in ``(0, 180)``.
            width: image width in pixels.
            height: image height in pixels.
            c2w: ``(4, 4)`` or ``(C, 4, 4)`` pose; identity (float32) if omitted.
        """
        if not 0.0 < float(fov_x_deg) < 180.0:
            raise ValueError(f"from_fov: fov_x_deg must be in (0, 180), got {fov_x_deg}")
        width, height = _as_size(width, "width"), _as_size(height, "height")
        if c2w is None:
            c2w = torch.eye(4)
        f = 0.5 * width / math.tan(math.radians(float(fov_x_deg)) / 2.0)
        K = torch.tensor(
            [[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]],
            dtype=c2w.dtype,
            device=c2w.device,
        )
        return cls(K, c2w, width, height)

    @classmethod
    def look_at(
        cls,
        eye: Float[Tensor, "3"] | Sequence[float],
        target: Float[Tensor, "3"] | Sequence[float],
        up: Float[Tensor, "3"] | Sequence[float],
        fx: float,
        width: int,
        height: int,
        *,
        fy: float | None = None,
    ) -> Camera:
        """Camera at ``eye`` looking at ``target``, OpenCV axes.

        The camera's z axis points from ``eye`` to ``target``, its x axis (image right) is
        ``normalize(z x up)`` and its y axis (image down) is ``z x x``, so ``up`` (a world
        direction, e.g. ``(0, 0, 1)`` for a z-up world) appears pointing up in the image.
        The principal point is the image centre.

        Args:
            eye: ``(3,)`` or ``(C, 3)`` camera centres.
            target: ``(3,)`` or ``(C, 3)`` points looked at.
            up: ``(3,)`` or ``(C, 3)`` world up direction, not parallel to ``target - eye``.
            fx: focal length in pixels; ``fy`` defaults to ``fx``.
            width: image width in pixels.
            height: image height in pixels.

        Returns:
            an unbatched camera if all of ``eye``, ``target``, ``up`` are ``(3,)``, else a
            batched one; dtype of ``eye`` if it is a floating tensor, else float32.
        """
        ref = eye if isinstance(eye, Tensor) and eye.is_floating_point() else None
        dtype = ref.dtype if ref is not None else torch.float32
        device = ref.device if ref is not None else None
        e, tg, u = (torch.as_tensor(v, dtype=dtype, device=device) for v in (eye, target, up))
        for name, v in (("eye", e), ("target", tg), ("up", u)):
            if v.shape[-1:] != (3,) or v.ndim > 2:
                raise ValueError(
                    f"look_at: {name} must have shape (3,) or (C, 3), got {tuple(v.shape)}"
                )
        e, tg, u = torch.broadcast_tensors(e, tg, u)
        forward = tg - e
        dist = forward.norm(dim=-1, keepdim=True)
        if not (dist > 0).all():
            raise ValueError("look_at: eye and target must differ")
        forward = forward / dist
        right = torch.linalg.cross(forward, u)
        rn = right.norm(dim=-1, keepdim=True)
        if (
            not (rn > 1e-8 * u.norm(dim=-1, keepdim=True).clamp_min(1e-30)).all()
            or not (u.norm(dim=-1) > 0).all()
        ):
            raise ValueError("look_at: up must be non-zero and not parallel to target - eye")
        right = right / rn
        down = torch.linalg.cross(forward, right)
        R = torch.stack([right, down, forward], dim=-1)  # columns
        c2w = torch.zeros(e.shape[:-1] + (4, 4), dtype=dtype, device=e.device)
        c2w[..., :3, :3] = R
        c2w[..., :3, 3] = e
        c2w[..., 3, 3] = 1.0
        width, height = _as_size(width, "width"), _as_size(height, "height")
        fx_ = float(fx)
        fy_ = fx_ if fy is None else float(fy)
        K = torch.tensor(
            [[fx_, 0.0, width / 2.0], [0.0, fy_, height / 2.0], [0.0, 0.0, 1.0]],
            dtype=dtype,
            device=e.device,
        )
        return cls(K, c2w, width, height)

    def scaled(self, factor: float) -> Camera:
        """The same camera for an image resized by ``factor``.

        The new size is ``round(width * factor)``, ``round(height * factor)`` (half up, at least
        1). ``K``'s first row is multiplied by ``new_width / width`` and its second row by
        ``new_height / height`` (the exact ratios after rounding), so that the image borders
        ``0`` and ``width`` map to ``0`` and ``new_width``; with pixel centres at ``+0.5`` no
        further offset is needed.
        """
        if not float(factor) > 0 or not math.isfinite(float(factor)):
            raise ValueError(f"scaled: factor must be a positive finite number, got {factor}")
        new_w = max(1, math.floor(self.width * float(factor) + 0.5))
        new_h = max(1, math.floor(self.height * float(factor) + 0.5))
        scale = torch.tensor(
            [new_w / self.width, new_h / self.height, 1.0], dtype=self.dtype, device=self.device
        )
        return Camera(self.K * scale[:, None], self.c2w, new_w, new_h)

    # ------------------------------------------------------------------ projection

    def project(self, points: Float[Tensor, "N 3"]
                ) -> tuple[Float[Tensor, "*C N 2"], Float[Tensor, "*C N"]]:
        """Project world points to pixels (no clipping, no near plane).

        Args:
            points: ``(N, 3)`` world points.

        Returns:
            ``uv`` ``(N, 2)`` (or ``(C, N, 2)`` if batched) pixel coordinates with centres at
            ``+0.5``, and ``depth`` ``(N,)`` (or ``(C, N)``), the camera-space z.
        """
        if not isinstance(points, Tensor) or points.ndim != 2 or points.shape[1] != 3:
            shape = tuple(points.shape) if isinstance(points, Tensor) else type(points).__name__
            raise ValueError(f"project: points must be an (N, 3) tensor, got {shape}")
        V = self.viewmat
        p = points @ V[..., :3, :3].transpose(-1, -2) + V[..., None, :3, 3]
        z = p[..., 2]
        uvw = p @ self.K.transpose(-1, -2)
        return uvw[..., :2] / z[..., None], z


def world_to_camera(c2w: Float[Tensor, "*B 4 4"]) -> Float[Tensor, "*B 4 4"]:
    """The inverse ``[[R^T, -R^T t], [0, 0, 0, 1]]`` of rigid camera-to-world poses
    ``c2w = [[R, t], [0, 0, 0, 1]]`` (no check that ``R`` is a rotation; its dtype and device,
    differentiable). :attr:`Camera.viewmat` is this of a camera's ``c2w``."""
    R = c2w[..., :3, :3]
    t = c2w[..., :3, 3:]
    Rt = R.transpose(-1, -2)
    top = torch.cat([Rt, -(Rt @ t)], dim=-1)
    bottom = torch.zeros_like(c2w[..., 3:, :])
    bottom[..., 0, 3] = 1.0
    return torch.cat([top, bottom], dim=-2)


def _raise_first(bad: Tensor, message: str, values: Tensor, batched: bool) -> None:
    if bool(bad.any()):
        i = int(torch.nonzero(bad)[0, 0])
        where = f" (camera {i} of {bad.shape[0]})" if batched else ""
        raise ValueError(f"Camera.{message}{where}; got {values[i].tolist()}")


def _as_size(value: int, name: str) -> int:
    if isinstance(value, bool):
        raise ValueError(f"Camera.{name} must be an int >= 1, got a bool")
    try:
        n = operator.index(value)
    except TypeError:
        raise ValueError(f"Camera.{name} must be an int >= 1, got {value!r}") from None
    if n < 1:
        raise ValueError(f"Camera.{name} must be >= 1, got {n}")
    return int(n)

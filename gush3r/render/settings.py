"""The compositing rules every rasterizer backend follows (gsplat's classic mode)."""

from __future__ import annotations

from dataclasses import dataclass

TILE_SIZE = 16
"""Side of a screen tile in pixels; fixed in the C++ backend."""


@dataclass(frozen=True)
class RasterConfig:
    """Constants of projection and compositing.

    Attributes:
        eps2d: added to both diagonal entries of every 2D covariance (screen-space dilation,
            in pixels^2), so that no splat is thinner than a pixel.
        near_plane, far_plane: Gaussians whose camera-space depth lies outside
            [near_plane, far_plane] (metres) are culled.
        alpha_min: a Gaussian whose alpha at a pixel is below this is skipped there
            (1/255); a Gaussian whose opacity is below it is culled.
        alpha_max: alphas are clamped to this (0.99, as the original 3DGS rasterizer; gsplat
            uses 0.999, see docs/rendering.md).
        transmittance_min: a pixel stops compositing before the Gaussian that would bring its
            transmittance to this value or below.
    """

    eps2d: float = 0.3
    near_plane: float = 0.01
    far_plane: float = 1e10
    alpha_min: float = 1.0 / 255.0
    alpha_max: float = 0.99
    transmittance_min: float = 1e-4

    def __post_init__(self) -> None:
        if not self.eps2d >= 0:
            raise ValueError(f"RasterConfig.eps2d must be >= 0, got {self.eps2d}")
        if not 0 < self.near_plane < self.far_plane:
            raise ValueError(
                "RasterConfig needs 0 < near_plane < far_plane, got "
                f"near_plane={self.near_plane}, far_plane={self.far_plane}"
            )
        if not 0 < self.alpha_min < self.alpha_max < 1:
            raise ValueError(
                "RasterConfig needs 0 < alpha_min < alpha_max < 1, got "
                f"alpha_min={self.alpha_min}, alpha_max={self.alpha_max}"
            )
        if not 0 < self.transmittance_min < 1:
            raise ValueError(
                f"RasterConfig.transmittance_min must be in (0, 1), got {self.transmittance_min}"
            )


DEFAULT_SETTINGS = RasterConfig()


#: the old name of :class:`RasterConfig` (deprecated; kept for one release)
RasterSettings = RasterConfig

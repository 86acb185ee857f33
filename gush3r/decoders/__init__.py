"""GUSH3R's two decoders: scene Gaussians per pixel, human Gaussians per body vertex."""

from gush3r.decoders.adapter import GaussianAdapter, GaussianRanges
from gush3r.decoders.human import HumanDecoderConfig, HumanGaussianDecoder
from gush3r.decoders.scene import PixelGaussians, SceneDecoderConfig, SceneGaussianDecoder

__all__ = [
    "GaussianAdapter",
    "GaussianRanges",
    "HumanDecoderConfig",
    "HumanGaussianDecoder",
    "PixelGaussians",
    "SceneDecoderConfig",
    "SceneGaussianDecoder",
]

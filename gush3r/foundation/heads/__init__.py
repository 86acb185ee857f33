"""Prediction heads of the Human3R-family model."""

from gush3r.foundation.heads.downstream import DownstreamHead
from gush3r.foundation.heads.dpt import DPTHead

__all__ = ["DPTHead", "DownstreamHead"]

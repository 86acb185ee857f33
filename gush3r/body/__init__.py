"""Parametric body models behind one interface, and skinning of Gaussians."""

from gush3r.body.base import BodyModel, BodyOutput, BodyParams, CanonicalBody
from gush3r.body.skinning import skin_gaussians

__all__ = ["BodyModel", "BodyOutput", "BodyParams", "CanonicalBody", "skin_gaussians"]

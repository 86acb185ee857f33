"""Parametric body models behind one interface (Anny, SMPL, SMPL-X), and skinning of Gaussians."""

from gush3r.body.anny import AnnyBody
from gush3r.body.base import BodyModel, BodyOutput, BodyParams, CanonicalBody
from gush3r.body.skinning import pose_gaussians, skin_gaussians
from gush3r.body.smpl import SMPLBody
from gush3r.body.smplx import SMPLXBody

__all__ = [
    "AnnyBody",
    "BodyModel",
    "BodyOutput",
    "BodyParams",
    "CanonicalBody",
    "SMPLBody",
    "SMPLXBody",
    "pose_gaussians",
    "skin_gaussians",
]

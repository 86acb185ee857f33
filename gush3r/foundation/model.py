"""Moved to :mod:`gush3r.foundation.network`; kept for one release."""

from gush3r.foundation.network import (  # noqa: F401
    IMAGENET_MEAN,
    IMAGENET_STD,
    Human3RNet,
    NetOutputs,
)

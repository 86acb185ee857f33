"""The frozen foundation model: our own implementation of the Human3R architecture.

``Human3R.from_preset(name)`` / ``Human3R.from_official(path)``, then ``init_state()`` and
``step(frame, state) -> (PriorFrame, state)``. See ``docs/foundation.md``.
"""

from gush3r.foundation.config import BodyHeadLayout, Human3RConfig
from gush3r.foundation.human3r import Human3R, Human3RState, StreamConfig, load_official
from gush3r.foundation.network import Human3RNet, NetOutputs
from gush3r.foundation.official import CheckpointError, convert_official
from gush3r.foundation.preprocess import PreparedFrame, prepare_frame
from gush3r.foundation.presets import PRESETS, preset
from gush3r.foundation.prior import HumanPriors, PriorFrame

__all__ = [
    "PRESETS",
    "BodyHeadLayout",
    "CheckpointError",
    "Human3R",
    "Human3RConfig",
    "Human3RNet",
    "Human3RState",
    "HumanPriors",
    "NetOutputs",
    "PreparedFrame",
    "PriorFrame",
    "StreamConfig",
    "convert_official",
    "load_official",
    "prepare_frame",
    "preset",
]

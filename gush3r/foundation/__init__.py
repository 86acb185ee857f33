"""The frozen foundation model: our own implementation of the Human3R architecture.

``Human3R.from_preset(name)`` / ``Human3R.from_official(path)``, then ``init_state()`` and
``step(frame, state) -> (PriorFrame, state)``. See ``docs/foundation.md``.
"""

from gush3r.foundation.checkpoint import CheckpointError, convert_official, load_official
from gush3r.foundation.config import BodyHeadLayout, Human3RConfig
from gush3r.foundation.model import FrameResult, Human3RNet
from gush3r.foundation.preprocess import PreparedFrame, prepare_frame
from gush3r.foundation.presets import PRESETS, preset
from gush3r.foundation.prior import HumanPriors, PriorFrame
from gush3r.foundation.streaming import Human3R, Human3RState, StreamConfig

__all__ = [
    "PRESETS",
    "BodyHeadLayout",
    "CheckpointError",
    "FrameResult",
    "Human3R",
    "Human3RConfig",
    "Human3RNet",
    "Human3RState",
    "HumanPriors",
    "PreparedFrame",
    "PriorFrame",
    "StreamConfig",
    "convert_official",
    "load_official",
    "prepare_frame",
    "preset",
]

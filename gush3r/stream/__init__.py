"""Streaming reconstruction: the voxel scene map, tracking, the reconstructor and its result,
the oracle prior."""

from gush3r.stream.oracle import OraclePrior
from gush3r.stream.reconstruction import Reconstruction
from gush3r.stream.reconstructor import (
    DecodedFrame,
    FrameResult,
    ReconstructorConfig,
    StreamingReconstructor,
)
from gush3r.stream.scene_map import SceneMap, SceneMapConfig
from gush3r.stream.tracking import Tracker, TrackerConfig

__all__ = [
    "DecodedFrame",
    "FrameResult",
    "OraclePrior",
    "Reconstruction",
    "ReconstructorConfig",
    "SceneMap",
    "SceneMapConfig",
    "StreamingReconstructor",
    "Tracker",
    "TrackerConfig",
]

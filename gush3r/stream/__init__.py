"""Streaming reconstruction: the voxel scene map, tracking, the reconstructor, the oracle."""

from gush3r.stream.oracle import OraclePrior
from gush3r.stream.reconstructor import (
    FrameResult,
    LoadedReconstruction,
    ReconstructorConfig,
    StreamingReconstructor,
)
from gush3r.stream.scene_map import SceneMap, SceneMapConfig
from gush3r.stream.tracking import Tracker, TrackerConfig

__all__ = [
    "FrameResult",
    "LoadedReconstruction",
    "OraclePrior",
    "ReconstructorConfig",
    "SceneMap",
    "SceneMapConfig",
    "StreamingReconstructor",
    "Tracker",
    "TrackerConfig",
]

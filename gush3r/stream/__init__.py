"""Streaming reconstruction: the assembled model and its loader, the pure per-frame decode,
the voxel scene map, tracking, the reconstructor and its result, the oracle prior."""

from gush3r.stream.config import ReconstructorConfig
from gush3r.stream.decode import DecodedFrame, FrameDecoder
from gush3r.stream.model import Gush3rModel, ModelSpec, load_model
from gush3r.stream.oracle import OraclePrior
from gush3r.stream.reconstruction import Reconstruction
from gush3r.stream.reconstructor import FrameResult, StreamingReconstructor
from gush3r.stream.scene_map import SceneMap, SceneMapConfig
from gush3r.stream.tracking import Tracker, TrackerConfig

__all__ = [
    "DecodedFrame",
    "FrameDecoder",
    "FrameResult",
    "Gush3rModel",
    "ModelSpec",
    "OraclePrior",
    "Reconstruction",
    "ReconstructorConfig",
    "SceneMap",
    "SceneMapConfig",
    "StreamingReconstructor",
    "Tracker",
    "TrackerConfig",
    "load_model",
]

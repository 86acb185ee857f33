"""Data: the on-disk Sequence format, datasets over it, and video and image-folder input.

The synthetic generator lives in :mod:`gush3r.data.synth` (imported on demand: it needs the
body models and the renderer).
"""

from gush3r.data.datasets import ClipDataset, FrameDataset
from gush3r.data.sequence import (
    BodyTrack,
    Frame,
    FrameBody,
    Sequence,
    SequenceMeta,
    SequenceWriter,
    is_sequence,
)
from gush3r.data.video import FrameSource, TruncatedVideoWarning, VideoFrame, open_frames

__all__ = [
    "BodyTrack",
    "ClipDataset",
    "Frame",
    "FrameBody",
    "FrameDataset",
    "FrameSource",
    "Sequence",
    "SequenceMeta",
    "SequenceWriter",
    "TruncatedVideoWarning",
    "VideoFrame",
    "is_sequence",
    "open_frames",
]

"""Data: the on-disk Sequence format, datasets over it, video and image-folder input, and
readers of public datasets' native layouts (NeuMan, EMDB, BEDLAM) behind :func:`open_dataset`.

The synthetic generator lives in :mod:`gush3r.data.synth` (imported on demand: it needs the
body models and the renderer).
"""

from gush3r.data.bedlam import BedlamSequence
from gush3r.data.datasets import ClipDataset, FrameDataset
from gush3r.data.emdb import EmdbSequence
from gush3r.data.external import ExternalSequence
from gush3r.data.neuman import NeumanSequence, neuman_splits
from gush3r.data.open import DATASET_FORMATS, open_dataset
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
    "DATASET_FORMATS",
    "BedlamSequence",
    "BodyTrack",
    "ClipDataset",
    "EmdbSequence",
    "ExternalSequence",
    "Frame",
    "FrameBody",
    "FrameDataset",
    "FrameSource",
    "NeumanSequence",
    "Sequence",
    "SequenceMeta",
    "SequenceWriter",
    "TruncatedVideoWarning",
    "VideoFrame",
    "is_sequence",
    "neuman_splits",
    "open_dataset",
    "open_frames",
]

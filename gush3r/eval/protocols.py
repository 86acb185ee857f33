"""The paper's evaluation protocols: moved, one module each, to :mod:`gush3r.eval.nvs`
(novel view synthesis), :mod:`gush3r.eval.video_depth` (video depth, with the prior's cameras
and people) and :mod:`gush3r.eval.speed`; the stage profiler to :mod:`gush3r.profiling`.
These names are kept here for one release."""

from gush3r.eval.nvs import NVSConfig, align_cameras, input_frames, nvs, nvs_window, windows
from gush3r.eval.speed import SPEED_STAGES, speed
from gush3r.eval.video_depth import video_depth
from gush3r.profiling import StageTimer

__all__ = [
    "NVSConfig",
    "SPEED_STAGES",
    "StageTimer",
    "align_cameras",
    "input_frames",
    "nvs",
    "nvs_window",
    "speed",
    "video_depth",
    "windows",
]

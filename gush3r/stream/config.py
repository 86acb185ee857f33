"""The reconstructor's settings: what a frame's decode keeps for the scene, the voxel size,
tracking, retirement and the decoders' precision; and their JSON form (a manifest's, a
decoders file's)."""

from __future__ import annotations

from dataclasses import dataclass, field

from gush3r.configs import config_from_dict
from gush3r.precision import check_precision
from gush3r.stream.scene_map import SceneMapConfig
from gush3r.stream.tracking import TrackerConfig

__all__ = ["ReconstructorConfig", "reconstructor_config_from_dict", "scene_map_config"]


@dataclass(frozen=True)
class ReconstructorConfig:
    """Attributes:
        conf_threshold: drop scene pixels whose prior world confidence is below this (>= 1
            for Human3R).
        human_mask_threshold: drop scene pixels whose human-mask probability is above this.
        human_vertex_margin: also drop pixels within this many pixels of a projected body
            vertex at that vertex's depth (0: off; a body pixel the mask missed).
        human_vertex_depth_tolerance: how near (relative to the vertex's depth) a pixel's
            depth must be to count as the body's (``inf``: every pixel of the margin, the
            rule of earlier versions, which also dropped the background around people).
        voxel_size: metres.
        tracker: identity matching settings.
        retire_after: with an output folder, a track unseen for this many frames has its
            canonical Gaussians dropped from memory at the next save (read back from the
            folder when needed; a re-identified person gets new ones from the decoder).
        precision: the decoders' compute, ``"fp32"`` or ``"bf16"`` (autocast; the Gaussians
            come out float32 either way, :mod:`gush3r.precision`).
        scene_unconfirmed_after: drop a scene voxel that no frame after the one that created
            it has fallen in within this many frames (0: keep every voxel, eq. 5 as the
            paper has it). Bounds the map of a video whose prior is inconsistent from frame
            to frame; sparse views (an evaluation's 4 inputs) need it off.
            (:class:`~gush3r.stream.scene_map.SceneMapConfig`'s ``unconfirmed_after``.)
        scene_max_gaussians: the most voxels the scene map holds; beyond it the lowest-weight
            tenth is dropped (0: no cap). The default bounds the map at about 0.4 GB.
    """

    conf_threshold: float = 1.5
    human_mask_threshold: float = 0.5
    human_vertex_margin: int = 2
    human_vertex_depth_tolerance: float = 0.1
    voxel_size: float = 0.01
    tracker: TrackerConfig = field(default_factory=TrackerConfig)
    retire_after: int = 30
    precision: str = "fp32"
    scene_unconfirmed_after: int = 0
    scene_max_gaussians: int = 3_000_000

    def __post_init__(self) -> None:
        check_precision(self.precision)
        if self.scene_unconfirmed_after < 0:
            raise ValueError(f"scene_unconfirmed_after must be >= 0 frames (0: off), got "
                             f"{self.scene_unconfirmed_after}")
        if self.scene_max_gaussians < 0:
            raise ValueError(f"scene_max_gaussians must be >= 0 (0: no cap), got "
                             f"{self.scene_max_gaussians}")
        if not self.human_vertex_depth_tolerance > 0:
            raise ValueError(f"human_vertex_depth_tolerance must be > 0, got "
                             f"{self.human_vertex_depth_tolerance}")
        if self.retire_after < 0:
            raise ValueError(f"retire_after must be >= 0, got {self.retire_after}")


def scene_map_config(config: ReconstructorConfig) -> SceneMapConfig:
    """The scene map's settings under a reconstructor's: voxel size and memory bound."""
    return SceneMapConfig(config.voxel_size, unconfirmed_after=config.scene_unconfirmed_after,
                          max_voxels=config.scene_max_gaussians)


def reconstructor_config_from_dict(d: dict) -> ReconstructorConfig:
    """A :class:`ReconstructorConfig` from its JSON form (a manifest's, a decoders file's;
    missing keys take their defaults, unknown keys are refused naming them)."""
    return config_from_dict(ReconstructorConfig, d, where="the saved reconstructor config")

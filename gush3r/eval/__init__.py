"""Evaluation: image metrics, geometric metrics (depth, camera trajectories, people) and the
paper's protocols.

- :mod:`gush3r.eval.metrics`: PSNR, SSIM, LPIPS (official weights), region and partial LPIPS;
- :mod:`gush3r.eval.depth`: AbsRel, SqRel, RMSE, delta and the CUT3R / Human3R video-depth
  protocol (one alignment per sequence, valid-pixel weighted dataset aggregate);
- :mod:`gush3r.eval.confidence`: how well a per-pixel confidence ranks the pixels by error;
- :mod:`gush3r.eval.trajectory`: ATE / RPE after sim(3) Umeyama alignment (CUT3R + evo);
- :mod:`gush3r.eval.people`: detection by head matching, MPJPE / PVE / PA-MPJPE;
- the protocols, one module each: :mod:`gush3r.eval.nvs` (novel view synthesis),
  :mod:`gush3r.eval.video_depth` (video depth, with the prior's cameras and people),
  :mod:`gush3r.eval.speed` (per-stage time and memory); :mod:`gush3r.eval.model` builds what
  they evaluate (:mod:`gush3r.eval.protocols` re-exports them for one release).
"""

from gush3r.eval import depth, people, trajectory
from gush3r.eval.depth import abs_rel, delta, depth_alignment, rmse, sq_rel, video_depth_metrics
from gush3r.eval.depth import aggregate as aggregate_video_depth
from gush3r.eval.metrics import LPIPS, masked_lpips, partial_lpips, psnr, ssim
from gush3r.eval.people import (
    detection_metrics,
    match_people,
    match_people_keypoints,
    mpjpe,
    pa_mpjpe,
    pa_pve,
    pve,
)
from gush3r.eval.trajectory import (
    align_trajectory,
    ate,
    rpe,
    trajectory_metrics,
    transform_poses,
)

__all__ = [
    "LPIPS",
    "masked_lpips",
    "partial_lpips",
    "psnr",
    "ssim",
    "abs_rel",
    "aggregate_video_depth",
    "align_trajectory",
    "ate",
    "delta",
    "depth",
    "depth_alignment",
    "detection_metrics",
    "match_people",
    "match_people_keypoints",
    "mpjpe",
    "pa_mpjpe",
    "pa_pve",
    "people",
    "pve",
    "rmse",
    "rpe",
    "sq_rel",
    "trajectory",
    "trajectory_metrics",
    "transform_poses",
    "video_depth_metrics",
]

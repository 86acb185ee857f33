"""The camera stage: between the prior and the decoders, the camera each frame is given.

:class:`CameraStage` wraps a :class:`~gush3r.foundation.prior.Prior` and is one itself (the
stream, evaluation and training see a prior whose frames carry the chosen camera). Its
``source`` (:data:`CAMERA_SOURCES`):

- ``"prior"``: the prior's own camera (``c2w`` of the pose head), untouched;
- ``"track"``: the causal tracker of :mod:`gush3r.stream.camera_tracker` on the prior's depth,
  with the prior's camera for a frame the tracker cannot follow (said per frame).

With ``track``, :func:`with_camera` rebuilds everything that depends on the pose from the
camera-frame outputs, so the decoders, the merge, the people's tracker and the saved cameras
agree: the frame's depth is rescaled to the tracked map (``pts_self`` times the frame's
scale), the world pointmap is ``pts_self`` moved by the new ``c2w``, the people's head
positions and root translations scale with the depth and their world vertices follow the new
pose. Each frame's :attr:`PriorFrame.camera_info
<gush3r.foundation.prior.PriorFrame.camera_info>` says which source gave its camera.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import torch
from torch import Tensor

from gush3r.configs import config_from_dict
from gush3r.foundation.prior import PriorFrame
from gush3r.stream.camera_tracker import (
    CameraEstimate,
    CameraTracker,
    CameraTrackerConfig,
    CameraTrackerState,
)

__all__ = ["CAMERA_SOURCES", "CameraConfig", "CameraStage", "CameraStageState",
           "camera_config_from_dict", "network_gray", "with_camera"]

#: where a frame's camera comes from
CAMERA_SOURCES = ("prior", "track")


@dataclass(frozen=True)
class CameraConfig:
    """Attributes:
        source: ``"prior"`` or ``"track"`` (:data:`CAMERA_SOURCES`).
        tracker: the tracker's settings (``track``).
        rescale_depth: with ``track``, rescale each frame's depth to the tracked map (False:
            the prior's depth as it is, only the pose replaced).
    """

    source: str = "track"
    tracker: CameraTrackerConfig = field(default_factory=CameraTrackerConfig)
    rescale_depth: bool = True

    def __post_init__(self) -> None:
        if self.source not in CAMERA_SOURCES:
            raise ValueError(f"cameras must be one of {list(CAMERA_SOURCES)}, got "
                             f"{self.source!r}")


def camera_config_from_dict(d: dict) -> CameraConfig:
    """A :class:`CameraConfig` from its JSON form (unknown keys refused, naming them)."""
    return config_from_dict(CameraConfig, d, where="the camera settings")


@dataclass
class CameraStageState:
    """The stage's state: the wrapped prior's and the tracker's, and what a summary says.

    Attributes:
        prior: the wrapped prior's state.
        tracker: the tracker's (None with ``source="prior"``).
        frames: frames so far; by_source: frames per camera source.
        fallbacks: ``[frame, reason]`` of each frame the tracker could not follow.
        keyframes: the tracker's keyframes; seconds: time spent tracking.
    """

    prior: Any
    tracker: CameraTrackerState | None = None
    frames: int = 0
    by_source: dict = field(default_factory=dict)
    fallbacks: list = field(default_factory=list)
    keyframes: int = 0
    seconds: float = 0.0

    def summary(self, source: str) -> dict:
        """summary.json's ``cameras`` block."""
        n = max(self.frames, 1)
        return {"source": source, "frames": self.frames,
                "frames_by_source": dict(self.by_source),
                "fallbacks": [list(f) for f in self.fallbacks[:50]],
                "fallback_count": len(self.fallbacks), "keyframes": self.keyframes,
                "tracker_ms_per_frame": round(1000 * self.seconds / n, 2)}


def network_gray(image: Tensor) -> np.ndarray:
    """``(1, 3, H, W)`` in [0, 1] -> ``(H, W)`` uint8 luma."""
    rgb = image[0].detach().float().clamp(0, 1).cpu()
    y = 0.299 * rgb[0] + 0.587 * rgb[1] + 0.114 * rgb[2]
    return (y * 255 + 0.5).to(torch.uint8).numpy()


def with_camera(prior_frame: PriorFrame, c2w: Tensor, scale: float = 1.0,
                info: dict | None = None) -> PriorFrame:
    """The prior frame with camera ``c2w (4, 4)`` and its depth times ``scale``: ``pts_self``
    scaled, ``pts_world`` re-expressed from it, the people's head positions and root
    translations scaled (their bodies keep their size), their world vertices moved; ``info``
    becomes :attr:`~gush3r.foundation.prior.PriorFrame.camera_info`."""
    dt = prior_frame.pts_self.dtype
    c2w = c2w.to(device=prior_frame.pts_self.device, dtype=torch.float64)
    pts_self = prior_frame.pts_self if scale == 1.0 else prior_frame.pts_self * scale
    R, t = c2w[:3, :3].to(dt), c2w[:3, 3].to(dt)
    pts_world = pts_self @ R.T + t
    h = prior_frame.humans
    humans = h
    if len(h):
        old = prior_frame.c2w[0].to(torch.float64)
        shift = (scale - 1.0) * h.transl  # (K, 3) camera frame
        body = h.body
        if body is not None and scale != 1.0:
            body = replace(body, translation=body.translation + shift.to(body.translation))
        verts = h.vertices
        if verts is not None:
            Ro, to = old[:3, :3].to(verts), old[:3, 3].to(verts)
            cam = (verts - to) @ Ro + shift[:, None].to(verts)
            verts = cam @ R.T.to(verts) + t.to(verts)
        humans = replace(h, transl=h.transl * scale, body=body, vertices=verts)
    return replace(prior_frame, pts_self=pts_self, pts_world=pts_world,
                   c2w=c2w.to(prior_frame.c2w.dtype)[None], humans=humans,
                   camera_info=info)


class CameraStage:
    """A prior whose frames carry the camera of ``config.source`` (see the module).

    Args:
        prior: the wrapped prior (:class:`~gush3r.foundation.Human3R`, an oracle, ...).
        config: the source and the tracker's settings.

    Everything else a caller asks of the stage (``prepare``, ``cfg``, ``stream``, ...) is
    the wrapped prior's.
    """

    def __init__(self, prior, config: CameraConfig | None = None) -> None:
        self.inner = prior
        self.config = config or CameraConfig()
        self.tracker = CameraTracker(self.config.tracker)

    def __getattr__(self, name: str):
        if name in ("inner", "config", "tracker"):
            raise AttributeError(name)
        return getattr(self.inner, name)

    @property
    def body_model(self):
        return self.inner.body_model

    def body_params(self, *args, **kwargs):
        return self.inner.body_params(*args, **kwargs)

    def init_state(self) -> CameraStageState:
        tracker = self.tracker.init_state() if self.config.source == "track" else None
        return CameraStageState(self.inner.init_state(), tracker)

    def step(self, frame, state: CameraStageState | None = None, **kwargs
             ) -> tuple[PriorFrame, CameraStageState]:
        """The wrapped prior's step, then the frame's camera (``kwargs`` go to the prior)."""
        if state is None:
            state = self.init_state()
        prior_frame, inner = self.inner.step(frame, state.prior, **kwargs)
        if self.config.source == "prior":
            info = {"source": "prior", "model": "prior"}
            out = replace(prior_frame, camera_info=info)
            return out, _advance(state, inner, None, info, 0.0)
        t0 = time.perf_counter()
        est, tracker = self.track(prior_frame, state.tracker)
        seconds = time.perf_counter() - t0
        info = est.to_json()
        scale = est.scale if self.config.rescale_depth else 1.0
        out = with_camera(prior_frame, torch.from_numpy(est.c2w), scale, info)
        return out, _advance(state, inner, tracker, info, seconds, est)

    def track(self, prior_frame: PriorFrame, state: CameraTrackerState
              ) -> tuple[CameraEstimate, CameraTrackerState]:
        """The tracker's camera of one prior frame."""
        depth = prior_frame.pts_self[0, ..., 2].detach().double().cpu().numpy()
        human = prior_frame.human_mask[0].detach().float().cpu().numpy()
        conf = prior_frame.conf_self[0].detach().float().cpu().numpy()
        K = prior_frame.K[0].detach().double().cpu().numpy()
        prior_c2w = prior_frame.c2w[0].detach().double().cpu().numpy()
        return self.tracker.step(state, network_gray(prior_frame.image), depth, K, prior_c2w,
                                 human=human, conf=conf)


def _advance(state: CameraStageState, inner, tracker, info: dict, seconds: float,
             est: CameraEstimate | None = None) -> CameraStageState:
    by = dict(state.by_source)
    by[info["source"]] = by.get(info["source"], 0) + 1
    fallbacks = list(state.fallbacks)
    if est is not None and est.reason is not None:
        fallbacks.append([state.frames, est.reason])
    return CameraStageState(prior=inner, tracker=tracker, frames=state.frames + 1,
                            by_source=by, fallbacks=fallbacks,
                            keyframes=state.keyframes + int(bool(est and est.keyframe)),
                            seconds=state.seconds + seconds)

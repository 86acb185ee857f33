"""A causal camera tracker on the prior's depth (GUSH3R's ``track`` camera source).

Per frame, from the network image, the prior's camera-frame depth, its human mask and
confidence, and its focal length:

1. **tracks on the static scene**: corners (OpenCV's Shi-Tomasi ``goodFeaturesToTrack``) on
   the pixels that are confident, not on a person (the human mask dilated) and not at the
   border, followed frame to frame by pyramidal Lucas-Kanade (``calcOpticalFlowPyrLK``) with
   a forward-backward check; a track that lands on a person ends;
2. **the pose**: each tracked corner is a 3D map point, lifted with the prior's depth when its
   keyframe saw it, so PnP with RANSAC (``solvePnPRansac``, then Levenberg-Marquardt on the
   inliers) gives the camera in the prior's metric scale. Against the last keyframe, a
   homography and an essential matrix are fitted too (``findHomography``,
   ``findEssentialMat``): when the homography explains as many correspondences (a pan, a
   nearly pure rotation, where PnP on coarse depth trades rotation for translation) and a
   rotation alone explains them too (a plane seen by a moving camera also fits a
   homography), the rotation comes from the two views' rays alone and only the centre from
   the points;
3. **keyframes and a window bundle adjustment**: a frame whose tracks have thinned, or moved
   far from the last keyframe's, becomes a keyframe: new corners are lifted, and the last
   keyframes' poses and their points' depths are adjusted together
   (:mod:`gush3r.stream.window_ba`, under a prior that keeps points near the prior's depth);
4. **the depth scale**: the prior's depth of the frame against the map's depth at the inlier
   points (their median ratio), which the camera stage applies to the frame's pointmap so
   depth and cameras agree;
5. **failure said, not hidden**: too few tracks or inliers (a white wall, a blur, a cut)
   gives the frame the last tracked pose moved by the prior's own relative motion, and the
   map starts again from that frame (``source = "prior"`` and the reason in the frame's
   :class:`CameraEstimate`).

OpenCV does the image work (the field's standard feature tracker and robust two-view and PnP
solvers, fast on two cores); the window adjustment is SciPy's least squares. Everything here
is numpy; the state a stream saves (:class:`CameraTrackerState`) holds tensors.
"""

from __future__ import annotations

import time
from contextlib import contextmanager
from dataclasses import dataclass, field, replace

import numpy as np
import torch
from torch import Tensor

from gush3r.stream.window_ba import WindowBAConfig, WindowProblem, points_world, solve_window

__all__ = ["CameraEstimate", "CameraTracker", "CameraTrackerConfig", "CameraTrackerState",
           "rotation_between_rays"]


def _cv2():
    try:
        import cv2
    except ImportError as e:  # pragma: no cover - a core dependency
        raise ImportError("the camera tracker needs OpenCV: pip install opencv-python-headless"
                          ) from e
    cv2.setNumThreads(1)
    return cv2


@dataclass(frozen=True)
class CameraTrackerConfig:
    """Attributes:
        max_corners: corners a keyframe tracks at most.
        corner_quality: Shi-Tomasi quality level (relative to the strongest corner).
        corner_distance: pixels between corners at least.
        border: pixels off the image border where no corner is taken.
        human_margin: pixels the prior's human mask is grown by before corners are taken.
        human_threshold: a pixel whose human-mask probability is above this is a person's.
        conf_threshold: corners only where the prior's camera-frame confidence is at least
            this (Human3R's confidences are >= 1).
        flow_window: Lucas-Kanade window (pixels, odd).
        flow_levels: pyramid levels above the image.
        flow_check: the forward-backward error (pixels) beyond which a track ends.
        ransac_px: inlier threshold of PnP, homography and essential matrix (pixels).
        min_inliers: fewer PnP inliers than this and the frame falls back to the prior.
        min_inlier_ratio: likewise when the inliers are fewer than this share of the tracks.
        two_view: let the two views' rays give the rotation when a homography explains as
            many correspondences as the essential matrix (``rotation_ratio`` of its inliers)
            and a pure rotation explains as many as the homography (a pan).
        rotation_ratio: see ``two_view``.
        rotation_px: a correspondence a pure rotation explains is within this many pixels
            of where the rotation takes it (tighter than ``ransac_px``: a translation that
            moves the image less than this is taken for a rotation).
        keyframe_tracks: a new keyframe when the tracks alive fall below this share of those
            the last keyframe started with,
        keyframe_parallax: or when they have moved this many pixels (median) since it,
        keyframe_gap: or after this many frames.
        window: keyframes the bundle adjustment spans (1: none).
        ba: the bundle adjustment's noise model and budget.
        max_scale_step: the depth scale may change by at most this factor from one frame to
            the next (a guard against a bad fit; the median ratio is clamped to it).
        fixed_intrinsics: track every frame with the first frame's intrinsics (the prior
            estimates a focal length per frame; False, the default: each frame's own, which
            measured better on the real clips' total rotation and ATE, worse on their
            rotation error: scripts/camera_sources.py, docs/results-real.md).
        relocalise: after a frame the tracker cannot follow, the next ones are tracked from
            the last frame it followed (its tracks and map), for at most this many frames
            in a row; then the map starts again from the current frame (0: at once).
    """

    max_corners: int = 400
    corner_quality: float = 0.001
    corner_distance: int = 6
    border: int = 6
    human_margin: int = 6
    human_threshold: float = 0.5
    conf_threshold: float = 1.0
    flow_window: int = 15
    flow_levels: int = 3
    flow_check: float = 1.0
    ransac_px: float = 1.5
    min_inliers: int = 20
    min_inlier_ratio: float = 0.3
    two_view: bool = True
    rotation_ratio: float = 0.95
    rotation_px: float = 0.75
    keyframe_tracks: float = 0.7
    keyframe_parallax: float = 12.0
    keyframe_gap: int = 8
    window: int = 5
    ba: WindowBAConfig = field(default_factory=WindowBAConfig)
    max_scale_step: float = 1.25
    fixed_intrinsics: bool = False
    relocalise: int = 3

    def __post_init__(self) -> None:
        positive = ("max_corners", "corner_quality", "corner_distance", "flow_window",
                    "flow_check", "ransac_px", "rotation_px", "min_inliers",
                    "keyframe_parallax",
                    "keyframe_gap", "window")
        for name in positive:
            if not getattr(self, name) > 0:
                raise ValueError(f"CameraTrackerConfig.{name} must be > 0, got "
                                 f"{getattr(self, name)}")
        for name in ("min_inlier_ratio", "keyframe_tracks", "rotation_ratio",
                     "human_threshold"):
            if not 0 <= getattr(self, name) <= 1:
                raise ValueError(f"CameraTrackerConfig.{name} must be in [0, 1], got "
                                 f"{getattr(self, name)}")
        if self.flow_window % 2 == 0:
            raise ValueError(f"CameraTrackerConfig.flow_window must be odd, got "
                             f"{self.flow_window}")
        if self.min_inliers < 6:
            raise ValueError(f"CameraTrackerConfig.min_inliers must be >= 6 (PnP), got "
                             f"{self.min_inliers}")
        if self.relocalise < 0:
            raise ValueError(f"CameraTrackerConfig.relocalise must be >= 0, got "
                             f"{self.relocalise}")
        if not self.max_scale_step >= 1:
            raise ValueError(f"CameraTrackerConfig.max_scale_step must be >= 1, got "
                             f"{self.max_scale_step}")


@dataclass
class CameraTrackerState:
    """What the tracker carries from frame to frame (tensors, so a stream can save it).

    Attributes:
        frames: frames tracked so far.
        gray: ``(H, W)`` uint8, the last frame's image.
        c2w: ``(4, 4)`` float64, the last frame's camera.
        prior_c2w: ``(4, 4)`` float64, the prior's camera of the last frame (its relative
            motion is the fallback's).
        scale: the last frame's depth scale.
        track_uv: ``(N, 2)`` where the live tracks are in the last frame.
        track_point: ``(N,)`` int64, their map points.
        points: ``(M, 3)`` float64, the map points in the world.
        point_host: ``(M,)`` int64, the keyframe that lifted each (an index into the
            keyframe lists).
        point_host_uv: ``(M, 2)``; point_depth: ``(M,)`` its depth in the host.
        kf_c2w: ``(F, 4, 4)`` float64, the keyframes' cameras (the last ``window``).
        kf_ids: ``(F,)`` int64, their keyframe numbers.
        kf_obs: per keyframe, ``(n, 3)`` float64 rows ``(point, u, v)``.
        kf_tracks: how many tracks the last keyframe started with.
        kf_frame: the frame number of the last keyframe.
        keyframes: keyframes made so far.
        restarts: how many times the map started again.
        lost: frames in a row the tracker could not follow (``gray`` and the tracks are
            then the last followed frame's).
        K: ``(3, 3)`` float64, the intrinsics tracked with (``fixed_intrinsics``: the first
            frame's).
    """

    frames: int = 0
    gray: Tensor | None = None
    c2w: Tensor | None = None
    prior_c2w: Tensor | None = None
    scale: float = 1.0
    track_uv: Tensor | None = None
    track_point: Tensor | None = None
    points: Tensor | None = None
    point_host: Tensor | None = None
    point_host_uv: Tensor | None = None
    point_depth: Tensor | None = None
    kf_c2w: Tensor | None = None
    kf_ids: Tensor | None = None
    kf_obs: list = field(default_factory=list)
    kf_tracks: int = 0
    kf_frame: int = 0
    keyframes: int = 0
    restarts: int = 0
    lost: int = 0
    K: Tensor | None = None


@dataclass(frozen=True)
class CameraEstimate:
    """One frame's camera from the tracker.

    Attributes:
        c2w: ``(4, 4)`` float64 camera-to-world.
        scale: the factor the prior's depth of this frame is multiplied by to agree with
            the map (1 for the first frame).
        source: ``"track"``, or ``"prior"`` when the tracker fell back.
        model: how the pose was found: ``"first"``, ``"pnp"``, ``"rotation"`` (the two-view
            rotation with the centre from the points), ``"fallback"``.
        tracks: live tracks into this frame; inliers: PnP inliers.
        keyframe: this frame became a keyframe.
        reason: why the tracker fell back (None otherwise).
    """

    c2w: np.ndarray
    scale: float
    source: str
    model: str
    tracks: int
    inliers: int
    keyframe: bool
    reason: str | None = None

    def to_json(self) -> dict:
        d = {"source": self.source, "model": self.model, "tracks": self.tracks,
             "inliers": self.inliers, "keyframe": self.keyframe,
             "depth_scale": round(float(self.scale), 5)}
        if self.reason is not None:
            d["reason"] = self.reason
        return d


def rotation_between_rays(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The rotation ``Q (3, 3)`` that best takes unit rays ``a (N, 3)`` onto ``b (N, 3)``
    (``b ≈ Q a``, least squares: Kabsch without centring, since rays share an origin)."""
    H = a.T @ b
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(Vt.T @ U.T))
    D = np.diag([1.0, 1.0, d])
    return Vt.T @ D @ U.T


def _np(t: Tensor | None) -> np.ndarray | None:
    return None if t is None else t.detach().cpu().numpy()


def _t(a: np.ndarray) -> Tensor:
    return torch.from_numpy(np.ascontiguousarray(a))


def _pose_to_rt(c2w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """c2w -> OpenCV's (rvec, tvec) of world-to-camera."""
    cv2 = _cv2()
    R = c2w[:3, :3].T
    t = -R @ c2w[:3, 3]
    return cv2.Rodrigues(R)[0].reshape(3), t


def _rt_to_pose(rvec: np.ndarray, tvec: np.ndarray) -> np.ndarray:
    cv2 = _cv2()
    R = cv2.Rodrigues(np.asarray(rvec, dtype=np.float64).reshape(3, 1))[0]
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ np.asarray(tvec, dtype=np.float64).reshape(3)
    return out


def _project(K: np.ndarray, c2w: np.ndarray, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World points ``(N, 3)`` -> pixels ``(N, 2)`` and depths ``(N,)``."""
    xc = (X - c2w[:3, 3]) @ c2w[:3, :3]
    z = xc[:, 2]
    zs = np.where(np.abs(z) > 1e-9, z, 1e-9)
    uv = np.stack([K[0, 0] * xc[:, 0] / zs + K[0, 2], K[1, 1] * xc[:, 1] / zs + K[1, 2]], 1)
    return uv, z


def _seen_by_last_keyframe(state: CameraTrackerState, pid: np.ndarray
                           ) -> tuple[np.ndarray, np.ndarray]:
    """Which of the tracks ``pid (N,)`` the last keyframe observed: their indices into
    ``pid`` (in its order) and where the keyframe saw them, ``(n, 2)``."""
    obs = _np(state.kf_obs[-1])
    kf_pt = obs[:, 0].astype(np.int64)  # one row per point
    idx = np.flatnonzero(np.isin(pid, kf_pt))
    order = np.argsort(kf_pt)
    rows = order[np.searchsorted(kf_pt, pid[idx], sorter=order)]
    return idx, obs[rows, 1:3]


def _sample(img: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Nearest-pixel values of ``img (H, W)`` at ``uv (N, 2)`` (clamped to the image)."""
    H, W = img.shape
    x = np.clip(np.rint(uv[:, 0]).astype(np.int64), 0, W - 1)
    y = np.clip(np.rint(uv[:, 1]).astype(np.int64), 0, H - 1)
    return img[y, x]


class CameraTracker:
    """The tracker (stateless: :meth:`step` takes a :class:`CameraTrackerState` and returns
    the next).

    Args:
        config: its settings.
    """

    def __init__(self, config: CameraTrackerConfig | None = None) -> None:
        self.config = config or CameraTrackerConfig()
        #: seconds spent per stage so far (``flow``, ``pose``, ``two_view``, ``keyframe``;
        #: what ``benchmarks/camera_tracker.py`` reports)
        self.times: dict[str, float] = {}

    @contextmanager
    def _timed(self, stage: str):
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.times[stage] = self.times.get(stage, 0.0) + time.perf_counter() - t0

    def init_state(self) -> CameraTrackerState:
        return CameraTrackerState()

    # -- the masks ----------------------------------------------------------------------------
    def static_mask(self, depth: np.ndarray, human: np.ndarray | None,
                    conf: np.ndarray | None) -> np.ndarray:
        """``(H, W)`` bool: where corners may be taken and tracks may live: finite positive
        depth, confidence at least ``conf_threshold``, off the dilated human mask, away
        from the border."""
        cv2 = _cv2()
        c = self.config
        ok = np.isfinite(depth) & (depth > 0)
        if conf is not None:
            ok &= conf >= c.conf_threshold
        if human is not None:
            person = (human > c.human_threshold).astype(np.uint8)
            if c.human_margin > 0:
                k = 2 * c.human_margin + 1
                person = cv2.dilate(person, np.ones((k, k), np.uint8))
            ok &= person == 0
        b = c.border
        if b > 0:
            ok[:b], ok[-b:], ok[:, :b], ok[:, -b:] = False, False, False, False
        return ok

    # -- one frame ------------------------------------------------------------------------------
    def step(self, state: CameraTrackerState, gray: np.ndarray, depth: np.ndarray,
             K: np.ndarray, prior_c2w: np.ndarray, *, human: np.ndarray | None = None,
             conf: np.ndarray | None = None) -> tuple[CameraEstimate, CameraTrackerState]:
        """Track one frame.

        Args:
            state: the state after the previous frame (``init_state()`` for the first).
            gray: ``(H, W)`` uint8 image.
            depth: ``(H, W)`` the prior's camera-frame depth (metres).
            K: ``(3, 3)`` intrinsics (the prior's).
            prior_c2w: ``(4, 4)`` the prior's own camera (its first frame anchors the world;
                its relative motion is the fallback).
            human: ``(H, W)`` the prior's human-mask probability (None: no people).
            conf: ``(H, W)`` the prior's camera-frame confidence (None: all confident).

        Returns:
            ``(estimate, state)``.
        """
        gray = np.ascontiguousarray(gray, dtype=np.uint8)
        depth = np.asarray(depth, dtype=np.float64)
        K = np.asarray(K, dtype=np.float64)
        prior_c2w = np.asarray(prior_c2w, dtype=np.float64)
        if gray.ndim != 2 or gray.shape != depth.shape:
            raise ValueError(f"CameraTracker.step: image {gray.shape} and depth {depth.shape} "
                             f"must be the same (H, W)")
        valid = self.static_mask(depth, human, conf)
        if self.config.fixed_intrinsics and state.K is not None:
            K = _np(state.K)
        if state.frames == 0 or state.gray is None:
            return self._start(state, gray, depth, valid, K, prior_c2w, prior_c2w,
                               model="first", source="track", reason=None, scale=1.0)
        if tuple(state.gray.shape) != gray.shape:
            raise ValueError(f"CameraTracker.step: frame {state.frames} is {gray.shape}, the "
                             f"stream's frames are {tuple(state.gray.shape)}")
        return self._track(state, gray, depth, valid, K, prior_c2w)

    def _fallback_pose(self, state: CameraTrackerState, prior_c2w: np.ndarray) -> np.ndarray:
        """The last pose moved by the prior's own motion since the last frame."""
        last, prev_prior = _np(state.c2w), _np(state.prior_c2w)
        rel = np.linalg.inv(prev_prior) @ prior_c2w
        return last @ rel

    def _start(self, state: CameraTrackerState, gray, depth, valid, K, c2w, prior_c2w, *,
               model: str, source: str, reason: str | None, scale: float
               ) -> tuple[CameraEstimate, CameraTrackerState]:
        """A new map from this frame alone (the first frame, or after a failure)."""
        uv = self._corners(gray, valid, None)
        d = _sample(depth, uv) * scale if len(uv) else np.zeros(0)
        X = self._lift(K, c2w, uv, d)
        n = len(uv)
        st = CameraTrackerState(
            frames=state.frames + 1, gray=_t(gray), c2w=_t(c2w), prior_c2w=_t(prior_c2w),
            scale=float(scale), track_uv=_t(uv), track_point=_t(np.arange(n, dtype=np.int64)),
            points=_t(X), point_host=_t(np.zeros(n, dtype=np.int64)), point_host_uv=_t(uv),
            point_depth=_t(d), kf_c2w=_t(c2w[None]), kf_ids=_t(np.zeros(1, dtype=np.int64)),
            kf_obs=[_t(np.concatenate([np.arange(n)[:, None], uv], 1).astype(np.float64))],
            kf_tracks=n, kf_frame=state.frames, keyframes=state.keyframes + 1,
            restarts=state.restarts + (1 if state.frames else 0),
            K=state.K if state.K is not None else _t(K))
        est = CameraEstimate(c2w, float(scale), source, model, n, 0, True, reason)
        return est, st

    def _corners(self, gray: np.ndarray, valid: np.ndarray, existing: np.ndarray | None
                 ) -> np.ndarray:
        """``(N, 2)`` float64 new corners on ``valid``, away from ``existing`` tracks."""
        cv2 = _cv2()
        c = self.config
        mask = valid.astype(np.uint8) * 255
        want = c.max_corners
        if existing is not None and len(existing):
            for x, y in np.rint(existing).astype(int):
                cv2.circle(mask, (int(x), int(y)), c.corner_distance, 0, -1)
            want = c.max_corners - len(existing)
        if want <= 0 or not mask.any():
            return np.zeros((0, 2))
        pts = cv2.goodFeaturesToTrack(gray, maxCorners=int(want), qualityLevel=c.corner_quality,
                                      minDistance=c.corner_distance, mask=mask, blockSize=3)
        return np.zeros((0, 2)) if pts is None else pts.reshape(-1, 2).astype(np.float64)

    @staticmethod
    def _lift(K: np.ndarray, c2w: np.ndarray, uv: np.ndarray, d: np.ndarray) -> np.ndarray:
        rays = np.concatenate([uv, np.ones((len(uv), 1))], 1) @ np.linalg.inv(K).T
        return (rays * d[:, None]) @ c2w[:3, :3].T + c2w[:3, 3]

    def _flow(self, prev: np.ndarray, cur: np.ndarray, uv: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray]:
        """Lucas-Kanade of ``uv (N, 2)`` from ``prev`` into ``cur``: new positions and which
        survived the forward-backward check."""
        cv2 = _cv2()
        c = self.config
        if len(uv) == 0:
            return uv, np.zeros(0, dtype=bool)
        p0 = uv.astype(np.float32).reshape(-1, 1, 2)
        lk = dict(winSize=(c.flow_window, c.flow_window), maxLevel=c.flow_levels,
                  criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 20, 0.03))
        p1, st1, _ = cv2.calcOpticalFlowPyrLK(prev, cur, p0, None, **lk)
        p0b, st2, _ = cv2.calcOpticalFlowPyrLK(cur, prev, p1, None, **lk)
        fb = np.linalg.norm((p0b - p0).reshape(-1, 2), axis=1)
        ok = (st1.reshape(-1) == 1) & (st2.reshape(-1) == 1) & (fb < c.flow_check)
        return p1.reshape(-1, 2).astype(np.float64), ok

    def _track(self, state: CameraTrackerState, gray, depth, valid, K, prior_c2w
               ) -> tuple[CameraEstimate, CameraTrackerState]:
        cv2 = _cv2()
        c = self.config
        uv_prev, pid = _np(state.track_uv), _np(state.track_point)
        with self._timed("flow"):
            uv, ok = self._flow(_np(state.gray), gray, uv_prev)
        H, W = gray.shape
        inside = (uv[:, 0] >= 0) & (uv[:, 0] <= W - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= H - 1)
        ok &= inside
        if len(uv):
            ok &= _sample(valid, uv)  # a track that lands on a person (or off the depth) ends
        uv, pid = uv[ok], pid[ok]
        X = _np(state.points)[pid]
        last = _np(state.c2w)
        fall = self._fallback_pose(state, prior_c2w)
        if len(uv) < c.min_inliers:
            return self._lose(state, gray, depth, valid, K, fall, prior_c2w,
                              f"{len(uv)} tracks (fewer than {c.min_inliers})")
        rvec, tvec = _pose_to_rt(last)
        with self._timed("pose"):
            found, rvec, tvec, inl = cv2.solvePnPRansac(
                X, uv, K, None, rvec.copy().reshape(3, 1), tvec.copy().reshape(3, 1),
                useExtrinsicGuess=True, iterationsCount=100, reprojectionError=c.ransac_px,
                confidence=0.999, flags=cv2.SOLVEPNP_ITERATIVE)
        n_in = 0 if (not found or inl is None) else len(inl)
        if n_in < c.min_inliers or n_in < c.min_inlier_ratio * len(uv):
            return self._lose(state, gray, depth, valid, K, fall, prior_c2w,
                              f"{n_in} PnP inliers of {len(uv)} tracks")
        inl = inl.reshape(-1)
        with self._timed("pose"):
            rvec, tvec = cv2.solvePnPRefineLM(X[inl], uv[inl], K, None, rvec, tvec)
        pose = _rt_to_pose(rvec, tvec)
        model = "pnp"
        if c.two_view:
            with self._timed("two_view"):
                rot = self._rotation_model(state, uv, pid, K)
            if rot is not None:
                pose = self._centre_given_rotation(K, rot, X[inl], uv[inl], pose)
                model = "rotation"
        # keep the inliers (the outliers' tracks end: a moving object, a bad match)
        resid = np.linalg.norm(_project(K, pose, X)[0] - uv, axis=1)
        keep = resid < 2 * c.ransac_px
        uv, pid, X = uv[keep], pid[keep], X[keep]
        scale = self._scale(state, K, pose, X, uv, depth)
        st = replace(state, frames=state.frames + 1, gray=_t(gray), c2w=_t(pose),
                     prior_c2w=_t(prior_c2w), scale=scale, track_uv=_t(uv),
                     track_point=_t(pid), lost=0)
        keyframe = self._wants_keyframe(state, uv, pid)
        if keyframe:
            with self._timed("keyframe"):
                pose, st = self._keyframe(st, gray, depth, valid, K, pose, uv, pid, scale)
        est = CameraEstimate(pose, scale, "track", model, int(len(ok)), n_in, keyframe)
        return est, st

    def _lose(self, state: CameraTrackerState, gray, depth, valid, K, fall, prior_c2w,
              reason: str) -> tuple[CameraEstimate, CameraTrackerState]:
        """A frame the tracker cannot follow: the prior's motion gives its camera; the next
        frame is tracked from the last followed one, or, after ``relocalise`` such frames,
        the map starts again here."""
        c = self.config
        # nothing to find the next frame from (the map began on a frame without corners)
        empty = state.track_uv is None or len(state.track_uv) < c.min_inliers
        if state.lost + 1 > c.relocalise or empty:
            return self._start(state, gray, depth, valid, K, fall, prior_c2w, model="fallback",
                               source="prior", scale=state.scale, reason=reason)
        st = replace(state, frames=state.frames + 1, c2w=_t(fall), prior_c2w=_t(prior_c2w),
                     lost=state.lost + 1)
        return CameraEstimate(fall, state.scale, "prior", "fallback", 0, 0, False, reason), st

    def _rotation_model(self, state: CameraTrackerState, uv: np.ndarray, pid: np.ndarray,
                        K: np.ndarray) -> np.ndarray | None:
        """The camera's rotation (c2w) from the last keyframe's rays when a homography
        explains the correspondences as well as an essential matrix; else None."""
        cv2 = _cv2()
        c = self.config
        b, p_kf = _seen_by_last_keyframe(state, pid)
        if len(b) < c.min_inliers:
            return None
        p_cur = uv[b]
        Hm, h_in = cv2.findHomography(p_kf, p_cur, cv2.RANSAC, c.ransac_px)
        try:
            _, e_in = cv2.findEssentialMat(p_kf, p_cur, K, cv2.RANSAC, 0.999, c.ransac_px)
        except cv2.error:  # a degenerate configuration (no motion): no essential matrix
            e_in = None
        if Hm is None or h_in is None:
            return None
        nh = int(h_in.sum())
        ne = 0 if e_in is None else int(e_in.sum())
        if nh < c.min_inliers or nh < c.rotation_ratio * ne:
            return None
        m = h_in.reshape(-1).astype(bool)
        Kinv = np.linalg.inv(K)

        def rays(p):
            r = np.concatenate([p, np.ones((len(p), 1))], 1) @ Kinv.T
            return r / np.linalg.norm(r, axis=1, keepdims=True)

        ra, rb = rays(p_kf), rays(p_cur)
        Q = rotation_between_rays(ra[m], rb[m])  # b_cur = Q b_kf
        # a plane seen while the camera moves also fits a homography: the rotation alone must
        # explain the correspondences too (rotation-compensated parallax under the threshold)
        for _ in range(2):
            pred = ra @ Q.T @ K.T
            resid = np.linalg.norm(pred[:, :2] / pred[:, 2:3] - p_cur, axis=1)
            ok = resid < c.rotation_px
            if ok.sum() < c.min_inliers:
                return None
            Q = rotation_between_rays(ra[ok], rb[ok])
        if ok.sum() < c.rotation_ratio * nh:
            return None
        R_kf = _np(state.kf_c2w)[-1][:3, :3]
        return R_kf @ Q.T

    @staticmethod
    def _centre_given_rotation(K: np.ndarray, R: np.ndarray, X: np.ndarray, uv: np.ndarray,
                               start: np.ndarray, iters: int = 5) -> np.ndarray:
        """The camera centre that best reprojects ``X`` onto ``uv`` with rotation ``R``
        (c2w) held (Gauss-Newton from ``start``'s centre)."""
        c = start[:3, 3].copy()
        fx, fy = K[0, 0], K[1, 1]
        for _ in range(iters):
            xc = (X - c) @ R
            z = np.maximum(xc[:, 2], 1e-6)
            pu = fx * xc[:, 0] / z + K[0, 2] - uv[:, 0]
            pv = fy * xc[:, 1] / z + K[1, 2] - uv[:, 1]
            # d xc / d c = -R^T
            dxc = -R.T[None]  # (1, 3, 3) rows: d xc_i / d c
            Ju = fx * (dxc[:, 0] / z[:, None] - xc[:, 0:1] * dxc[:, 2] / z[:, None] ** 2)
            Jv = fy * (dxc[:, 1] / z[:, None] - xc[:, 1:2] * dxc[:, 2] / z[:, None] ** 2)
            J = np.concatenate([Ju, Jv], 0)
            r = np.concatenate([pu, pv], 0)
            step = np.linalg.lstsq(J, -r, rcond=None)[0]
            c = c + step
            if np.linalg.norm(step) < 1e-9:
                break
        out = np.eye(4)
        out[:3, :3], out[:3, 3] = R, c
        return out

    def _scale(self, state: CameraTrackerState, K, pose, X, uv, depth) -> float:
        """The factor that takes the prior's depth of this frame onto the map's."""
        if len(X) == 0:
            return state.scale
        _, z_map = _project(K, pose, X)
        z_prior = _sample(depth, uv)
        ok = (z_map > 0) & (z_prior > 0) & np.isfinite(z_prior)
        if ok.sum() < 5:
            return state.scale
        s = float(np.median(z_map[ok] / z_prior[ok]))
        m = self.config.max_scale_step
        return float(np.clip(s, state.scale / m, state.scale * m))

    def _wants_keyframe(self, state: CameraTrackerState, uv: np.ndarray, pid: np.ndarray
                        ) -> bool:
        c = self.config
        if state.frames - state.kf_frame >= c.keyframe_gap:
            return True
        if len(uv) < c.keyframe_tracks * max(state.kf_tracks, 1):
            return True
        a, kf_uv = _seen_by_last_keyframe(state, pid)
        if not len(a):
            return True
        moved = np.median(np.linalg.norm(uv[a] - kf_uv, axis=1))
        return bool(moved > c.keyframe_parallax)

    def _keyframe(self, st: CameraTrackerState, gray, depth, valid, K, pose, uv, pid,
                  scale) -> tuple[np.ndarray, CameraTrackerState]:
        """Make this frame a keyframe: new corners lifted, the window adjusted."""
        c = self.config
        new_uv = self._corners(gray, valid, uv)
        d = _sample(depth, new_uv) * scale if len(new_uv) else np.zeros(0)
        X_new = self._lift(K, pose, new_uv, d)
        points = _np(st.points)
        m0 = len(points)
        kf_ids = _np(st.kf_ids)
        kf_no = int(kf_ids[-1]) + 1
        new_ids = np.arange(m0, m0 + len(new_uv), dtype=np.int64)
        points = np.concatenate([points, X_new], 0)
        host = np.concatenate([_np(st.point_host), np.full(len(new_uv), kf_no)])
        host_uv = np.concatenate([_np(st.point_host_uv), new_uv], 0)
        host_d = np.concatenate([_np(st.point_depth), d])
        all_uv = np.concatenate([uv, new_uv], 0)
        all_pid = np.concatenate([pid, new_ids])
        obs = np.concatenate([all_pid[:, None].astype(np.float64), all_uv], 1)
        kf_c2w = np.concatenate([_np(st.kf_c2w), pose[None]], 0)[-c.window:]
        kf_ids = np.concatenate([kf_ids, [kf_no]])[-c.window:]
        kf_obs = ([*st.kf_obs, _t(obs)])[-c.window:]
        if len(kf_ids) >= 2 and c.window >= 2:
            kf_c2w, points = self._adjust(K, kf_c2w, kf_ids, kf_obs, points, host, host_uv,
                                          host_d)
            pose = kf_c2w[-1]
        # the map keeps only the points a live track or a window keyframe still sees
        used = np.unique(np.concatenate([all_pid, *[_np(o)[:, 0].astype(np.int64)
                                                     for o in kf_obs]]))
        remap = -np.ones(len(points), dtype=np.int64)
        remap[used] = np.arange(len(used))
        kf_obs = [_t(np.concatenate([remap[_np(o)[:, 0].astype(np.int64)][:, None]
                                     .astype(np.float64), _np(o)[:, 1:3]], 1))
                  for o in kf_obs]
        st = replace(st, c2w=_t(pose), track_uv=_t(all_uv), track_point=_t(remap[all_pid]),
                     points=_t(points[used]), point_host=_t(host[used]),
                     point_host_uv=_t(host_uv[used]), point_depth=_t(host_d[used]),
                     kf_c2w=_t(kf_c2w), kf_ids=_t(kf_ids), kf_obs=kf_obs,
                     kf_tracks=len(all_uv), kf_frame=st.frames - 1,
                     keyframes=st.keyframes + 1)
        return pose, st

    def _adjust(self, K, kf_c2w, kf_ids, kf_obs, points, host, host_uv, host_d):
        """The window bundle adjustment: returns the keyframes' poses and the points."""
        obs = [_np(o) for o in kf_obs]
        slot = {int(k): i for i, k in enumerate(kf_ids)}
        # points seen by at least two window keyframes (their host counts if in the window)
        seen: dict[int, list[tuple[int, np.ndarray]]] = {}
        for i, o in enumerate(obs):
            for row in o:
                seen.setdefault(int(row[0]), []).append((i, row[1:3]))
        pts = [p for p, v in seen.items() if len(v) >= 2]
        if not pts:
            return kf_c2w, points
        pts = np.array(sorted(pts))
        inside = np.array([int(host[p]) in slot for p in pts])
        # a point hosted before the window: re-host it at its first window observation
        h_slot = np.empty(len(pts), dtype=np.int64)
        h_uv = np.empty((len(pts), 2))
        h_d = np.empty(len(pts))
        for j, p in enumerate(pts):
            if inside[j]:
                h_slot[j] = slot[int(host[p])]
                h_uv[j] = host_uv[p]
                h_d[j] = host_d[p]
            else:
                i, uv0 = seen[p][0]
                h_slot[j] = i
                h_uv[j] = uv0
                xc = (points[p] - kf_c2w[i][:3, 3]) @ kf_c2w[i][:3, :3]
                h_d[j] = max(float(xc[2]), 1e-3)
        o_pt, o_fr, o_uv = [], [], []
        for j, p in enumerate(pts):
            for i, uv0 in seen[p]:
                if i != h_slot[j]:
                    o_pt.append(j)
                    o_fr.append(i)
                    o_uv.append(uv0)
        if not o_pt:
            return kf_c2w, points
        free = np.ones(len(kf_ids), dtype=bool)
        free[0] = False
        prob = WindowProblem(K=K, poses=kf_c2w.copy(), free=free, host=h_slot, host_uv=h_uv,
                             depth0=h_d, obs_point=np.array(o_pt), obs_frame=np.array(o_fr),
                             obs_uv=np.array(o_uv))
        poses, depth, info = solve_window(prob, self.config.ba)
        if not np.isfinite(poses).all() or info["cost_after"] > info["cost_before"]:
            return kf_c2w, points
        R, t = poses[:, :3, :3], poses[:, :3, 3]
        rho = np.log(depth / prob.depth0)
        Xw = points_world(prob, R, t, rho)
        points = points.copy()
        points[pts] = Xw  # (each point's host depth stays the prior's: the next window's prior)
        return poses, points

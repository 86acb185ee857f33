"""A small sliding-window bundle adjustment for the camera tracker
(:mod:`gush3r.stream.camera_tracker`): the last keyframes' poses and their points' depths,
under a prior that keeps each point near the depth the foundation model gave it.

Each point lives on the ray of the keyframe that first saw it (its *host*): ``X = R_h (d K^-1
[u_h, 1]) + t_h`` with ``d = d0 exp(rho)``, ``d0`` the prior's depth there (rescaled to the
map) and ``rho`` the one parameter the point has. A keyframe's pose ``c2w = (R, t)`` moves as
``R = R0 exp([w]x)``, ``t = t0 + v``. The residuals, in units of their noise:

- every observation of a point in a window keyframe other than its host: the reprojection
  error in pixels / ``pixel_sigma`` (robust: Huber at ``huber`` sigmas);
- every point: ``rho / depth_sigma`` (the prior's depth, relative).

The oldest window keyframe, and any host older than the window, stays fixed (the gauge; the
depth prior fixes the scale). Solved by :func:`scipy.optimize.least_squares` (trust region, the
Jacobian analytic and sparse: SO(3)'s right Jacobian for the rotations).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares
from scipy.sparse import coo_matrix, csr_matrix

__all__ = ["WindowBAConfig", "WindowProblem", "right_jacobian", "rodrigues", "skew",
           "solve_window"]


@dataclass(frozen=True)
class WindowBAConfig:
    """Attributes:
        pixel_sigma: the noise of a tracked point's position (pixels).
        huber: where the reprojection residual's loss turns linear (in sigmas).
        depth_sigma: how far (relative, as log depth) a point may move off its prior depth
            at one sigma.
        max_evaluations: the solver's budget of residual evaluations.
    """

    pixel_sigma: float = 1.0
    huber: float = 2.0
    depth_sigma: float = 0.15
    max_evaluations: int = 12

    def __post_init__(self) -> None:
        for name in ("pixel_sigma", "huber", "depth_sigma"):
            if not getattr(self, name) > 0:
                raise ValueError(f"WindowBAConfig.{name} must be > 0, got {getattr(self, name)}")
        if self.max_evaluations < 1:
            raise ValueError(f"WindowBAConfig.max_evaluations must be >= 1, got "
                             f"{self.max_evaluations}")


def rodrigues(w: np.ndarray) -> np.ndarray:
    """Rotation vectors ``(N, 3)`` -> rotation matrices ``(N, 3, 3)`` (float64)."""
    w = np.asarray(w, dtype=np.float64).reshape(-1, 3)
    theta = np.linalg.norm(w, axis=1)
    k = np.where(theta[:, None] > 1e-12, w / np.maximum(theta, 1e-300)[:, None], 0.0)
    Kx = np.zeros((len(w), 3, 3))
    Kx[:, 0, 1], Kx[:, 0, 2] = -k[:, 2], k[:, 1]
    Kx[:, 1, 0], Kx[:, 1, 2] = k[:, 2], -k[:, 0]
    Kx[:, 2, 0], Kx[:, 2, 1] = -k[:, 1], k[:, 0]
    s, c = np.sin(theta)[:, None, None], np.cos(theta)[:, None, None]
    return np.eye(3)[None] + s * Kx + (1 - c) * (Kx @ Kx)


def skew(v: np.ndarray) -> np.ndarray:
    """``(N, 3)`` -> ``(N, 3, 3)`` cross-product matrices ``[v]x``."""
    v = np.asarray(v, dtype=np.float64).reshape(-1, 3)
    S = np.zeros((len(v), 3, 3))
    S[:, 0, 1], S[:, 0, 2] = -v[:, 2], v[:, 1]
    S[:, 1, 0], S[:, 1, 2] = v[:, 2], -v[:, 0]
    S[:, 2, 0], S[:, 2, 1] = -v[:, 1], v[:, 0]
    return S


def right_jacobian(w: np.ndarray) -> np.ndarray:
    """``(N, 3)`` -> ``(N, 3, 3)``: SO(3)'s right Jacobian,
    ``Exp(w + d) ≈ Exp(w) Exp(J_r(w) d)``."""
    w = np.asarray(w, dtype=np.float64).reshape(-1, 3)
    th = np.linalg.norm(w, axis=1)[:, None, None]
    W = skew(w)
    small = th < 1e-6
    ths = np.where(small, 1.0, th)
    a = np.where(small, 0.5, (1 - np.cos(ths)) / ths ** 2)
    b = np.where(small, 1.0 / 6.0, (ths - np.sin(ths)) / ths ** 3)
    return np.eye(3)[None] - a * W + b * (W @ W)


@dataclass
class WindowProblem:
    """One window's bundle adjustment.

    Attributes:
        K: ``(3, 3)`` intrinsics.
        poses: ``(F, 4, 4)`` camera-to-world of the frames involved (window keyframes and
            older hosts), float64.
        free: ``(F,)`` bool, the poses that move.
        host: ``(P,)`` each point's host frame (an index into ``poses``).
        host_uv: ``(P, 2)`` where the host saw it (pixels).
        depth0: ``(P,)`` its prior depth in the host (> 0).
        obs_point, obs_frame: ``(O,)`` the observations: which point, in which frame
            (never the point's host).
        obs_uv: ``(O, 2)`` where (pixels).
    """

    K: np.ndarray
    poses: np.ndarray
    free: np.ndarray
    host: np.ndarray
    host_uv: np.ndarray
    depth0: np.ndarray
    obs_point: np.ndarray
    obs_frame: np.ndarray
    obs_uv: np.ndarray

    def rays(self) -> np.ndarray:
        """``(P, 3)`` the host rays ``K^-1 [u, v, 1]`` (z = 1)."""
        uv1 = np.concatenate([self.host_uv, np.ones((len(self.host_uv), 1))], axis=1)
        return uv1 @ np.linalg.inv(self.K).T


def _unpack(problem: WindowProblem, x: np.ndarray, n_free: int):
    d = x[: 6 * n_free].reshape(n_free, 6)
    rho = x[6 * n_free:]
    R = problem.poses[:, :3, :3].copy()
    t = problem.poses[:, :3, 3].copy()
    idx = np.flatnonzero(problem.free)
    if n_free:
        R[idx] = R[idx] @ rodrigues(d[:, :3])
        t[idx] = t[idx] + d[:, 3:]
    return R, t, rho


def points_world(problem: WindowProblem, R: np.ndarray, t: np.ndarray, rho: np.ndarray
                 ) -> np.ndarray:
    """``(P, 3)`` the points in the world under poses ``R (F, 3, 3)``, ``t (F, 3)`` and log
    depth corrections ``rho (P,)``."""
    cam = problem.rays() * (problem.depth0 * np.exp(rho))[:, None]
    h = problem.host
    return np.einsum("pij,pj->pi", R[h], cam) + t[h]


def _geometry(x: np.ndarray, problem: WindowProblem, n_free: int, rays: np.ndarray):
    R, t, rho = _unpack(problem, x, n_free)
    q = rays * (problem.depth0 * np.exp(rho))[:, None]  # (P, 3) host camera frame
    h = problem.host
    X = np.einsum("pij,pj->pi", R[h], q) + t[h]
    f, p = problem.obs_frame, problem.obs_point
    xc = np.einsum("oji,oj->oi", R[f], X[p] - t[f])  # R^T (X - t)
    return R, t, rho, q, X, xc


def _residuals(x: np.ndarray, problem: WindowProblem, n_free: int, cfg: WindowBAConfig,
               rays: np.ndarray) -> np.ndarray:
    _, _, rho, _, _, xc = _geometry(x, problem, n_free, rays)
    z = np.maximum(xc[:, 2], 1e-6)
    K = problem.K
    u = K[0, 0] * xc[:, 0] / z + K[0, 2]
    v = K[1, 1] * xc[:, 1] / z + K[1, 2]
    r = np.stack([u - problem.obs_uv[:, 0], v - problem.obs_uv[:, 1]], axis=1)
    r = r.reshape(-1) / cfg.pixel_sigma
    return np.concatenate([r, rho / cfg.depth_sigma])


def _jacobian(x: np.ndarray, problem: WindowProblem, n_free: int, cfg: WindowBAConfig,
              rays: np.ndarray) -> csr_matrix:
    """The residuals' Jacobian, analytic and sparse (rows as :func:`_residuals`)."""
    R, t, rho, q, X, xc = _geometry(x, problem, n_free, rays)
    P, O = len(problem.host), len(problem.obs_point)
    f, p = problem.obs_frame, problem.obs_point
    h = problem.host[p]
    K = problem.K
    z = np.maximum(xc[:, 2], 1e-6)
    Jp = np.zeros((O, 2, 3))  # d(u, v) / d xc
    Jp[:, 0, 0] = K[0, 0] / z
    Jp[:, 0, 2] = -K[0, 0] * xc[:, 0] / z ** 2
    Jp[:, 1, 1] = K[1, 1] / z
    Jp[:, 1, 2] = -K[1, 1] * xc[:, 1] / z ** 2
    Jp /= cfg.pixel_sigma
    RfT = np.transpose(R[f], (0, 2, 1))
    d = x[: 6 * n_free].reshape(n_free, 6)
    col = -np.ones(len(problem.poses), dtype=np.int64)
    col[np.flatnonzero(problem.free)] = np.arange(n_free)
    Jr = np.zeros((len(problem.poses), 3, 3))
    Jr[:] = np.eye(3)
    if n_free:
        Jr[np.flatnonzero(problem.free)] = right_jacobian(d[:, :3])
    rows, cols, vals = [], [], []
    base = np.stack([2 * np.arange(O), 2 * np.arange(O) + 1], axis=1)  # (O, 2)

    def add(frames: np.ndarray, J6: np.ndarray) -> None:  # J6 (O, 2, 6)
        c = col[frames]
        ok = c >= 0
        rr = np.repeat(base[ok][:, :, None], 6, axis=2)  # (n, 2, 6)
        cc = np.broadcast_to((6 * c[ok])[:, None, None] + np.arange(6), rr.shape)
        rows.append(rr.reshape(-1))
        cols.append(cc.reshape(-1))
        vals.append(J6[ok].reshape(-1))

    # the observing frame: xc = Exp(J_r dw)^T R^T (X - t - dv)
    Jf = np.concatenate([skew(xc) @ Jr[f], -RfT], axis=2)  # (O, 3, 6)
    add(f, Jp @ Jf)
    # the host: X = R_h Exp(J_r dw) q + t_h + dv
    Jh = np.concatenate([-RfT @ R[h] @ skew(q[p]) @ Jr[h], RfT], axis=2)
    add(h, Jp @ Jh)
    # the point's log depth: dX / drho = R_h q
    dX = np.einsum("oij,oj->oi", R[h], q[p])
    Jrho = np.einsum("oij,oj->oi", Jp @ RfT, dX)  # (O, 2)
    rows.append(base.reshape(-1))
    cols.append(np.repeat(6 * n_free + p, 2))
    vals.append(Jrho.reshape(-1))
    rows.append(2 * O + np.arange(P))
    cols.append(6 * n_free + np.arange(P))
    vals.append(np.full(P, 1.0 / cfg.depth_sigma))
    r, c, v = np.concatenate(rows), np.concatenate(cols), np.concatenate(vals)
    return coo_matrix((v, (r, c)), shape=(2 * O + P, 6 * n_free + P)).tocsr()


def solve_window(problem: WindowProblem, cfg: WindowBAConfig | None = None
                 ) -> tuple[np.ndarray, np.ndarray, dict]:
    """Adjust the free poses and every point's depth.

    Returns:
        ``(poses (F, 4, 4), depth (P,), info)``: the adjusted camera-to-world poses (fixed
        ones as given), each point's depth in its host, and ``{"cost_before", "cost_after",
        "evaluations"}`` (half the sum of squared robust residuals).
    """
    cfg = cfg or WindowBAConfig()
    n_free = int(np.count_nonzero(problem.free))
    P = len(problem.host)
    if len(problem.obs_point) == 0 or P == 0:
        return problem.poses.copy(), problem.depth0.copy(), {
            "cost_before": 0.0, "cost_after": 0.0, "evaluations": 0}
    x0 = np.zeros(6 * n_free + P)
    rays = problem.rays()
    sol = least_squares(_residuals, x0, jac=_jacobian, method="trf", tr_solver="lsmr",
                        loss="huber", f_scale=cfg.huber, max_nfev=cfg.max_evaluations,
                        args=(problem, n_free, cfg, rays), x_scale="jac", ftol=1e-5,
                        xtol=1e-7)
    r0 = _residuals(x0, problem, n_free, cfg, rays)
    R, t, rho = _unpack(problem, sol.x, n_free)
    poses = problem.poses.copy()
    poses[:, :3, :3], poses[:, :3, 3] = R, t
    return poses, problem.depth0 * np.exp(rho), {
        "cost_before": float(_huber_cost(r0, cfg.huber)), "cost_after": float(sol.cost),
        "evaluations": int(sol.nfev)}


def _huber_cost(r: np.ndarray, c: float) -> float:
    z = r * r
    rho = np.where(z <= c * c, z, 2 * c * np.sqrt(z) - c * c)
    return 0.5 * float(rho.sum())

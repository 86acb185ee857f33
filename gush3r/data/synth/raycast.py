"""Ray casting with Embree (``embreex``): nearest hits of many rays against a few meshes.

One Embree scene is built per frame from the static mesh and the posed people (building the
static part again costs well under a millisecond); :meth:`RayCaster.cast` returns per ray the
hit distance along the (unnormalised) direction, the geometry and triangle hit and Embree's
barycentric coordinates ``(u, v)``: the hit point is ``(1 - u - v) v0 + u v1 + v v2``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Hits", "cast_rays", "pixel_rays"]


def _embree():
    try:
        from embreex import rtcore_scene
        from embreex.mesh_construction import TriangleMesh
    except ImportError as err:  # pragma: no cover - embreex is a dependency
        raise ImportError("the synthetic generator ray casts with Embree: pip install embreex"
                          ) from err
    return rtcore_scene, TriangleMesh


@dataclass
class Hits:
    """Nearest hits of ``N`` rays.

    Attributes:
        t: ``(N,)`` float32 ray parameter of the hit (``inf`` for a miss); with directions of
            unit camera-z component it is the z-depth.
        geom: ``(N,)`` int32 index of the mesh hit (order given to :func:`cast_rays`), -1
            for a miss.
        prim: ``(N,)`` int32 triangle index within that mesh.
        u: ``(N,)`` float32 barycentric coordinate of vertex 1.
        v: ``(N,)`` float32 barycentric coordinate of vertex 2.
    """

    t: np.ndarray
    geom: np.ndarray
    prim: np.ndarray
    u: np.ndarray
    v: np.ndarray

    def __getitem__(self, index) -> Hits:
        return Hits(self.t[index], self.geom[index], self.prim[index], self.u[index],
                    self.v[index])


def cast_rays(meshes: list[tuple[np.ndarray, np.ndarray]], origins: np.ndarray,
              directions: np.ndarray) -> Hits:
    """Nearest hits of rays ``origins, directions (N, 3)`` against ``meshes``, a list of
    ``(vertices (V, 3), faces (F, 3))``; empty meshes are skipped (never hit)."""
    rtcore_scene, TriangleMesh = _embree()
    scene = rtcore_scene.EmbreeScene()
    ids = []
    for k, (v, f) in enumerate(meshes):
        if len(f) == 0:
            continue
        TriangleMesh(scene, np.ascontiguousarray(v, np.float32),
                     np.ascontiguousarray(f, np.int32))
        ids.append(k)
    n = len(origins)
    if not ids:
        return Hits(np.full(n, np.inf, np.float32), np.full(n, -1, np.int32),
                    np.zeros(n, np.int32), np.zeros(n, np.float32), np.zeros(n, np.float32))
    out = scene.run(np.ascontiguousarray(origins, np.float32),
                    np.ascontiguousarray(directions, np.float32), output=1)
    g = out["geomID"].astype(np.int32)
    hit = g >= 0
    lut = np.asarray(ids, np.int32)
    geom = np.where(hit, lut[np.clip(g, 0, len(ids) - 1)], -1).astype(np.int32)
    t = np.where(hit, out["tfar"], np.float32(np.inf)).astype(np.float32)
    return Hits(t=t, geom=geom, prim=np.where(hit, out["primID"], 0).astype(np.int32),
                u=out["u"].astype(np.float32), v=out["v"].astype(np.float32))


def pixel_rays(K: np.ndarray, width: int, height: int, supersample: int = 1) -> np.ndarray:
    """Camera-frame ray directions with z = 1 through sample points of every pixel,
    ``(S, H * W, 3)`` float64 with ``S = supersample**2`` samples per pixel on a regular grid
    (offsets ``(a + 0.5) / supersample``; 1 sample = the pixel centre ``(i + 0.5, j + 0.5)``),
    row-major pixels."""
    Kinv = np.linalg.inv(np.asarray(K, np.float64))
    j, i = np.mgrid[0:height, 0:width]
    s = int(supersample)
    out = []
    for a in range(s):
        for b in range(s):
            u = i + (b + 0.5) / s
            v = j + (a + 0.5) / s
            pix = np.stack([u.ravel(), v.ravel(), np.ones(u.size)], -1)
            d = pix @ Kinv.T
            out.append(d / d[:, 2:3])
    return np.stack(out)

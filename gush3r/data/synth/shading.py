"""Shading of ray hits: procedural albedo times Lambert lighting, a sky for misses.

``colour = albedo * (ambient + diffuse * max(0, n . l))`` with one directional light ``l`` and
the normal ``n`` turned towards the viewer (surfaces are two-sided); no shadows. The albedo
is a :class:`~.textures.Texture` evaluated at the hit's interpolated 3D texture coordinates.
Normals are per face (the static scene) or interpolated from per-vertex normals (people).
Rays that miss get a vertical sky gradient from horizon to zenith.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gush3r.data.synth.raycast import Hits
from gush3r.data.synth.textures import Texture

__all__ = ["Lighting", "Surface", "face_normals", "shade", "vertex_normals"]


@dataclass
class Surface:
    """A mesh as the shader needs it.

    Attributes:
        faces: ``(F, 3)`` int vertex indices.
        tex_coords: ``(V, 3)`` float32 texture coordinates.
        material: ``(F,)`` int index into ``materials``.
        materials: textures.
        normals: ``(F, 3)`` unit face normals, or ``(V, 3)`` unit vertex normals when
            ``smooth``.
        smooth: whether ``normals`` are per vertex.
    """

    faces: np.ndarray
    tex_coords: np.ndarray
    material: np.ndarray
    materials: list[Texture]
    normals: np.ndarray
    smooth: bool = False


@dataclass
class Lighting:
    """``light_dir (3,)`` unit towards the light; ``up (3,)`` the scene's up in the current
    frame; levels; ``sky`` horizon and zenith colours."""

    light_dir: np.ndarray
    up: np.ndarray
    ambient: float
    diffuse: float
    sky: tuple[tuple, tuple]


def face_normals(vertices: np.ndarray, faces: np.ndarray, normalize: bool = True) -> np.ndarray:
    """``(F, 3)`` face normals (area-weighted when not normalised)."""
    v = vertices[faces]
    n = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    if normalize:
        n = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-20)
    return n


def vertex_normals(vertices: np.ndarray, faces: np.ndarray,
                   area_normals: np.ndarray | None = None) -> np.ndarray:
    """``(V, 3)`` float32 unit vertex normals: area-weighted means of the adjacent faces'
    (``area_normals (F, 3)``: the unnormalised face normals, when already computed)."""
    fn = (face_normals(vertices.astype(np.float32), faces, normalize=False)
          if area_normals is None else area_normals)
    V = len(vertices)
    idx = faces.ravel()
    out = np.empty((V, 3), np.float32)
    for c in range(3):
        out[:, c] = np.bincount(idx, weights=np.repeat(fn[:, c], 3), minlength=V)
    return out / np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-20)


def sky_colour(directions: np.ndarray, lighting: Lighting) -> np.ndarray:
    """``(N, 3)`` sky colour of (unnormalised) view directions ``(N, 3)``."""
    d = directions / np.linalg.norm(directions, axis=1, keepdims=True)
    e = np.clip(d @ lighting.up, 0.0, 1.0) ** 0.6
    horizon, zenith = (np.asarray(c, np.float32) for c in lighting.sky)
    return (horizon + e[:, None] * (zenith - horizon)).astype(np.float32)


def shade(hits: Hits, directions: np.ndarray, surfaces: list[Surface | None],
          lighting: Lighting) -> np.ndarray:
    """``(N, 3)`` float32 colours of the rays ``directions (N, 3)`` with ``hits``;
    ``surfaces[k]`` describes mesh ``k`` of the ray cast."""
    rgb = np.empty((len(directions), 3), np.float32)
    miss = hits.geom < 0
    rgb[miss] = sky_colour(directions[miss], lighting)
    light = np.asarray(lighting.light_dir, np.float32)
    for k, surf in enumerate(surfaces):
        if surf is None:
            continue
        idx = np.nonzero(hits.geom == k)[0]
        if len(idx) == 0:
            continue
        f = hits.prim[idx]
        u, v = hits.u[idx, None], hits.v[idx, None]
        w0 = 1.0 - u - v
        tri = surf.faces[f]
        tc = surf.tex_coords
        p = w0 * tc[tri[:, 0]] + u * tc[tri[:, 1]] + v * tc[tri[:, 2]]
        if surf.smooth:
            nv = surf.normals
            n = w0 * nv[tri[:, 0]] + u * nv[tri[:, 1]] + v * nv[tri[:, 2]]
            n = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        else:
            n = surf.normals[f]
        d = directions[idx]
        n = np.where((np.sum(n * d, axis=1) > 0)[:, None], -n, n)
        lam = lighting.ambient + lighting.diffuse * np.clip(n @ light, 0.0, None)
        albedo = np.empty((len(idx), 3), np.float32)
        mats = surf.material[f]
        for m in np.unique(mats):
            sel = mats == m
            albedo[sel] = surf.materials[int(m)](p[sel])
        rgb[idx] = albedo * lam[:, None].astype(np.float32)
    return np.clip(rgb, 0.0, 1.0)

"""Imaging one frame: colour, z-depth and instance ids by ray casting.

Rays start at the camera centre through pixel sample points (pixel centres at ``+0.5``);
their camera-frame directions have ``z = 1``, so Embree's hit parameter is the z-depth along
the camera axis. Depth and instance ids come from the pixel-centre rays; with
``supersample = s > 1`` the colour is the mean of ``s x s`` regular samples per pixel (for odd
``s`` the middle one is the centre ray and is reused). Misses have depth 0 (invalid) and id 0.
People whose posed vertices all fall outside the view are left out of the ray cast.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from gush3r.data.synth.raycast import cast_rays, pixel_rays
from gush3r.data.synth.scene import TriMesh
from gush3r.data.synth.shading import Lighting, Surface, face_normals, shade, vertex_normals
from gush3r.data.synth.textures import Texture

__all__ = ["FrameRenderer", "PersonMesh", "RenderedFrame"]


@dataclass
class PersonMesh:
    """A posed person: ``vertices (V, 3)`` in the world; ``faces (F, 3)``; ``tex_coords
    (V, 3)``, ``material (F,)``, ``materials`` as in :class:`~.shading.Surface`."""

    vertices: np.ndarray
    faces: np.ndarray
    tex_coords: np.ndarray
    material: np.ndarray
    materials: list[Texture]


@dataclass
class RenderedFrame:
    """``rgb (H, W, 3)`` float32 in [0, 1]; ``depth (H, W)`` float32 metres (0 = no hit);
    ``ids (H, W)`` int32 (0 background, ``k`` person ``k - 1``); ``timing`` seconds spent per
    stage (``"raycast"``, ``"shading"``)."""

    rgb: np.ndarray
    depth: np.ndarray
    ids: np.ndarray
    timing: dict[str, float] = field(default_factory=dict)


def _compact(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The vertices ``faces`` use and the faces renumbered (Embree's build costs per vertex
    too); triangle order is kept, so hit triangle indices are unchanged."""
    used = np.zeros(len(vertices), bool)
    used[faces.ravel()] = True
    index = np.cumsum(used, dtype=np.int32) - 1
    return vertices[used], index[faces]


class FrameRenderer:
    """Renders frames of one static scene with one set of intrinsics.

    Args:
        static: the static mesh, in the world frame the cameras use.
        materials: its textures.
        K: ``(3, 3)`` intrinsics.
        width, height: image size.
        lighting: light and sky, in the same world frame.
        supersample: colour samples per pixel side.
    """

    def __init__(self, static: TriMesh, materials: list[Texture], K: np.ndarray, width: int,
                 height: int, lighting: Lighting, supersample: int = 1,
                 cull_back_faces: bool = True) -> None:
        if supersample < 1:
            raise ValueError(f"supersample must be >= 1, got {supersample}")
        self.width, self.height = int(width), int(height)
        self.K = np.asarray(K, np.float64)
        self.lighting = lighting
        self.supersample = int(supersample)
        self.cull_back_faces = bool(cull_back_faces)
        self._static_v = static.vertices.astype(np.float32)
        self._static_f = static.faces.astype(np.int32)
        self._static = Surface(static.faces, static.tex_coords, static.material, materials,
                               face_normals(static.vertices, static.faces).astype(np.float32))
        self._samples = pixel_rays(self.K, self.width, self.height, self.supersample)
        s = self.supersample
        self._centre_index = (s * s) // 2 if s % 2 == 1 else None
        self._centre = (self._samples[self._centre_index] if self._centre_index is not None
                        else pixel_rays(self.K, self.width, self.height, 1)[0])

    def _in_view(self, c2w: np.ndarray, vertices: np.ndarray) -> bool:
        R, o = c2w[:3, :3], c2w[:3, 3]
        p = (vertices - o) @ R
        if (np.abs(p[:, 2]) < 0.3).any():
            return True
        front = p[:, 2] > 0
        uv = p[front] @ self.K.T
        u, v = uv[:, 0] / uv[:, 2], uv[:, 1] / uv[:, 2]
        return bool(((u > -1) & (u < self.width + 1) & (v > -1) & (v < self.height + 1)).any())

    def render(self, c2w: np.ndarray, people: list[PersonMesh]) -> RenderedFrame:
        """Renders the scene and ``people`` (person ``k`` gets id ``k + 1``) seen from
        ``c2w (4, 4)`` (OpenCV camera-to-world)."""
        c2w = np.asarray(c2w, np.float64)
        R, o = c2w[:3, :3], c2w[:3, 3]
        t0 = time.perf_counter()
        t_normals = 0.0
        meshes = [(self._static_v, self._static_f)]
        surfaces: list[Surface | None] = [self._static]
        kept: list[np.ndarray | None] = [None]
        for person in people:
            if not self._in_view(c2w, person.vertices):
                meshes.append((person.vertices[:0], person.faces[:0]))
                surfaces.append(None)
                kept.append(None)
                continue
            tn = time.perf_counter()
            fn = face_normals(person.vertices, person.faces, normalize=False)
            surfaces.append(Surface(person.faces, person.tex_coords, person.material,
                                    person.materials,
                                    vertex_normals(person.vertices, person.faces, fn),
                                    smooth=True))
            t_normals += time.perf_counter() - tn
            if self.cull_back_faces:
                # A closed surface is always first hit on a face turned towards the camera.
                v0 = person.vertices[person.faces[:, 0]]
                front = np.nonzero(np.einsum("fi,fi->f", fn, v0 - o.astype(np.float32)) < 0)[0]
                meshes.append(_compact(person.vertices, person.faces[front]))
                kept.append(front.astype(np.int32))
            else:
                meshes.append((person.vertices, person.faces))
                kept.append(None)
        n = self.width * self.height
        centre_dirs = (self._centre @ R.T).astype(np.float32)
        extra = [k for k in range(len(self._samples))
                 if self.supersample > 1 and k != self._centre_index]
        dirs = np.concatenate([centre_dirs] + [(self._samples[k] @ R.T).astype(np.float32)
                                               for k in extra])
        origins = np.broadcast_to(o.astype(np.float32), dirs.shape)
        hits = cast_rays(meshes, origins, dirs)
        for k, front in enumerate(kept):
            if front is not None:
                sel = hits.geom == k
                hits.prim[sel] = front[hits.prim[sel]]
        centre = hits[:n]
        samples = [(hits[(i + 1) * n:(i + 2) * n], dirs[(i + 1) * n:(i + 2) * n])
                   for i in range(len(extra))]
        t1 = time.perf_counter()
        rgb = shade(centre, centre_dirs, surfaces, self.lighting)
        if self.supersample > 1:
            acc = rgb if self._centre_index is not None else np.zeros_like(rgb)
            for hits, d in samples:
                acc = acc + shade(hits, d, surfaces, self.lighting)
            rgb = acc / np.float32(self.supersample**2)
        t2 = time.perf_counter()
        hit = centre.geom >= 0
        depth = np.where(hit, centre.t, 0.0).astype(np.float32)
        ids = np.where(centre.geom > 0, centre.geom, 0).astype(np.int32)
        shape = (self.height, self.width)
        return RenderedFrame(rgb=rgb.reshape(*shape, 3), depth=depth.reshape(shape),
                             ids=ids.reshape(shape),
                             timing={"raycast": t1 - t0 - t_normals,
                                     "shading": t2 - t1 + t_normals})

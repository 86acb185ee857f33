"""Procedural static scenes: rooms and open sets built from boxes, as one triangle mesh.

Scene frame: Y-up, metres, the floor at ``y = 0`` (the generator re-expresses everything in
the first camera's frame at the end). A :class:`StaticScene` holds the merged mesh (per-vertex
3D texture coordinates, a material per face), the materials (:class:`~.textures.Texture`),
the rectangle where people and cameras may be, the furniture footprints to walk around, and
the lighting (one directional light plus ambient, a sky gradient for rays that miss).

- **room**: floor, ceiling and four walls of a 4.5-10 m x 4.5-10 m room, 2.5-3.3 m high;
  2-7 pieces of furniture-like blocks (cabinets and shelves against walls, tables on four
  legs, boxes, pillars, sofas) placed without overlaps;
- **open**: a large ground (30-50 m square), distant building-like blocks and a few nearby
  obstacles; the sky shows above the horizon.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from gush3r.data.synth.textures import Texture, random_texture

__all__ = ["Footprint", "StaticScene", "TriMesh", "box_mesh", "random_scene"]


@dataclass
class TriMesh:
    """Triangles with per-vertex texture coordinates and a material index per face.

    Attributes:
        vertices: ``(V, 3)`` float64 positions.
        faces: ``(F, 3)`` int64 vertex indices.
        tex_coords: ``(V, 3)`` float32 3D texture coordinates.
        material: ``(F,)`` int32 index into the scene's materials.
    """

    vertices: np.ndarray
    faces: np.ndarray
    tex_coords: np.ndarray
    material: np.ndarray

    @staticmethod
    def merge(meshes: list[TriMesh]) -> TriMesh:
        offsets = np.cumsum([0] + [len(m.vertices) for m in meshes])[:-1]
        return TriMesh(
            vertices=np.concatenate([m.vertices for m in meshes]),
            faces=np.concatenate([m.faces + o for m, o in zip(meshes, offsets, strict=True)]),
            tex_coords=np.concatenate([m.tex_coords for m in meshes]),
            material=np.concatenate([m.material for m in meshes]),
        )

    def transformed(self, T: np.ndarray) -> TriMesh:
        """The mesh with its vertices moved by the 4x4 ``T`` (texture coordinates kept)."""
        v = self.vertices @ T[:3, :3].T + T[:3, 3]
        return TriMesh(v, self.faces, self.tex_coords, self.material)


# Box corners (unit cube, bottom centre at the origin) and its 12 outward triangles.
_CORNERS = np.array([[x, y, z] for x in (-0.5, 0.5) for y in (0.0, 1.0) for z in (-0.5, 0.5)])
_BOX_FACES = np.array([
    [0, 1, 3], [0, 3, 2],   # -x
    [4, 6, 7], [4, 7, 5],   # +x
    [0, 4, 5], [0, 5, 1],   # -z
    [2, 3, 7], [2, 7, 6],   # +z
    [0, 2, 6], [0, 6, 4],   # -y
    [1, 5, 7], [1, 7, 3],   # +y
])


def box_mesh(bottom_center, size, yaw: float, material: int,
             tex_offset=(0.0, 0.0, 0.0)) -> TriMesh:
    """A box of ``size (sx, sy, sz)`` standing on ``bottom_center``, turned by ``yaw`` about +Y.
    Texture coordinates are the box's own axes (plus ``tex_offset``), so patterns follow it."""
    local = _CORNERS * np.asarray(size, np.float64)
    c, s = np.cos(yaw), np.sin(yaw)
    R = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
    v = local @ R.T + np.asarray(bottom_center, np.float64)
    return TriMesh(v, _BOX_FACES.copy(), (local + np.asarray(tex_offset)).astype(np.float32),
                   np.full(len(_BOX_FACES), material, np.int32))


def _quad(corners: np.ndarray, material: int) -> TriMesh:
    """Two triangles over 4 corners (in order); texture coordinates = positions."""
    return TriMesh(np.asarray(corners, np.float64), np.array([[0, 1, 2], [0, 2, 3]]),
                   np.asarray(corners, np.float32), np.full(2, material, np.int32))


@dataclass(frozen=True)
class Footprint:
    """An obstacle's floor rectangle: centre ``(x, z)``, half sizes, yaw about +Y."""

    center: tuple[float, float]
    half: tuple[float, float]
    yaw: float

    def contains(self, xz: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """``(N,)`` whether points ``xz (N, 2)`` lie within ``margin`` of the rectangle."""
        d = np.asarray(xz, np.float64) - np.asarray(self.center)
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        # Into the box's frame: inverse of the yaw rotation (x' = c x - s z, z' = s x + c z).
        lx = c * d[:, 0] - s * d[:, 1]
        lz = s * d[:, 0] + c * d[:, 1]
        return (np.abs(lx) <= self.half[0] + margin) & (np.abs(lz) <= self.half[1] + margin)


@dataclass
class StaticScene:
    """A static scene; see the module docstring.

    Attributes:
        kind: ``"room"`` or ``"open"``.
        mesh: every static triangle.
        materials: textures indexed by ``mesh.material``.
        area: ``(xmin, xmax, zmin, zmax)`` floor rectangle for people and cameras.
        obstacles: footprints of the blocks standing on the floor.
        height: ceiling height (rooms) or a nominal 3 m (open sets).
        light_dir: ``(3,)`` unit vector towards the light.
        ambient: ambient light level.
        diffuse: directional light level.
        sky: ``((3,), (3,))`` horizon and zenith colours for rays that miss.
    """

    kind: str
    mesh: TriMesh
    materials: list[Texture]
    area: tuple[float, float, float, float]
    obstacles: list[Footprint] = field(default_factory=list)
    height: float = 3.0
    light_dir: np.ndarray = field(default_factory=lambda: np.array([0.3, 0.8, 0.5]))
    ambient: float = 0.4
    diffuse: float = 0.7
    sky: tuple[tuple, tuple] = ((0.8, 0.85, 0.9), (0.35, 0.55, 0.85))

    def free(self, xz: np.ndarray, margin: float = 0.3) -> np.ndarray:
        """``(N,)`` whether points ``xz (N, 2)`` are inside the area (``margin`` from its
        edges) and at least ``margin`` from every obstacle."""
        xz = np.atleast_2d(np.asarray(xz, np.float64))
        x0, x1, z0, z1 = self.area
        ok = ((xz[:, 0] >= x0 + margin) & (xz[:, 0] <= x1 - margin)
              & (xz[:, 1] >= z0 + margin) & (xz[:, 1] <= z1 - margin))
        for ob in self.obstacles:
            ok &= ~ob.contains(xz, margin)
        return ok

    def segment_free(self, a, b, margin: float = 0.3, step: float = 0.1) -> bool:
        """Whether the straight walk from ``a`` to ``b`` (``(2,)`` each) stays free."""
        a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
        n = max(2, int(np.ceil(np.linalg.norm(b - a) / step)) + 1)
        t = np.linspace(0.0, 1.0, n)[:, None]
        return bool(self.free(a + t * (b - a), margin).all())

    def sample_free(self, rng: np.random.Generator, margin: float = 0.4,
                    tries: int = 200) -> np.ndarray:
        """A random free floor point ``(2,)`` (the area's centre if none is found)."""
        x0, x1, z0, z1 = self.area
        for _ in range(tries):
            p = np.array([rng.uniform(x0, x1), rng.uniform(z0, z1)])
            if self.free(p, margin)[0]:
                return p
        return np.array([(x0 + x1) / 2, (z0 + z1) / 2])


def _sky(rng: np.random.Generator) -> tuple[tuple, tuple]:
    horizon = (rng.uniform(0.75, 0.95), rng.uniform(0.78, 0.95), rng.uniform(0.8, 0.98))
    zenith = (rng.uniform(0.2, 0.45), rng.uniform(0.35, 0.6), rng.uniform(0.65, 0.95))
    return horizon, zenith


def _light(rng: np.random.Generator) -> np.ndarray:
    az = rng.uniform(0.0, 2 * np.pi)
    el = np.radians(rng.uniform(25.0, 75.0))
    return np.array([np.cos(el) * np.sin(az), np.sin(el), np.cos(el) * np.cos(az)])


class _Builder:
    def __init__(self, rng: np.random.Generator) -> None:
        self.rng = rng
        self.meshes: list[TriMesh] = []
        self.materials: list[Texture] = []
        self.obstacles: list[Footprint] = []

    def material(self, **kw) -> int:
        self.materials.append(random_texture(self.rng, **kw))
        return len(self.materials) - 1

    def box(self, bottom, size, yaw, mat, obstacle=True) -> None:
        off = self.rng.uniform(-5.0, 5.0, size=3)
        self.meshes.append(box_mesh(bottom, size, yaw, mat, off))
        if obstacle and bottom[1] < 0.3:
            self.obstacles.append(Footprint((float(bottom[0]), float(bottom[2])),
                                            (size[0] / 2, size[2] / 2), float(yaw)))

    def fits(self, center, half, yaw, margin=0.25) -> bool:
        """Whether a new footprint overlaps no earlier one (checked on its corners, centre
        and edge midpoints, both ways)."""
        new = Footprint(tuple(center), tuple(half), yaw)
        pts = _footprint_points(new)
        for ob in self.obstacles:
            if ob.contains(pts, margin).any() or new.contains(_footprint_points(ob), margin).any():
                return False
        return True


def _footprint_points(f: Footprint) -> np.ndarray:
    hx, hz = f.half
    local = np.array([[sx * hx, sz * hz] for sx in (-1, 0, 1) for sz in (-1, 0, 1)])
    c, s = np.cos(f.yaw), np.sin(f.yaw)
    # box frame -> floor: x = c lx + s lz, z = -s lx + c lz (yaw about +Y)
    return np.stack([c * local[:, 0] + s * local[:, 1], -s * local[:, 0] + c * local[:, 1]],
                    -1) + np.asarray(f.center)


def _furniture(b: _Builder, kind: str, center, yaw: float, mat: int, height: float) -> None:
    rng = b.rng
    c, s = np.cos(yaw), np.sin(yaw)

    def at(lx, lz):  # a point in the piece's own floor axes
        return (center[0] + c * lx + s * lz, center[1] - s * lx + c * lz)

    if kind == "table":
        w, d, h = rng.uniform(0.8, 1.8), rng.uniform(0.6, 1.0), rng.uniform(0.7, 0.8)
        t = 0.05
        x, z = at(0.0, 0.0)
        b.box((x, h - t, z), (w, t, d), yaw, mat, obstacle=False)
        leg = 0.05
        for sx in (-1, 1):
            for sz in (-1, 1):
                lx, lz = at(sx * (w / 2 - leg), sz * (d / 2 - leg))
                b.box((lx, 0.0, lz), (leg, h - t, leg), yaw, mat, obstacle=False)
        b.obstacles.append(Footprint(tuple(center), (w / 2, d / 2), yaw))
    elif kind == "sofa":
        w, d = rng.uniform(1.4, 2.2), rng.uniform(0.8, 1.0)
        x, z = at(0.0, 0.0)
        b.box((x, 0.0, z), (w, 0.45, d), yaw, mat, obstacle=True)
        bx, bz = at(0.0, -d / 2 + 0.1)
        b.box((bx, 0.45, bz), (w, 0.45, 0.2), yaw, mat, obstacle=False)
    elif kind == "pillar":
        a = rng.uniform(0.25, 0.5)
        x, z = at(0.0, 0.0)
        b.box((x, 0.0, z), (a, height, a), yaw, mat)
    elif kind == "cabinet":
        w, d, h = rng.uniform(0.6, 2.0), rng.uniform(0.35, 0.6), rng.uniform(0.8, 2.2)
        x, z = at(0.0, 0.0)
        b.box((x, 0.0, z), (w, h, d), yaw, mat)
    else:  # "box": a crate, maybe a second one on top
        a = rng.uniform(0.3, 0.8, size=3)
        x, z = at(0.0, 0.0)
        b.box((x, 0.0, z), tuple(a), yaw, mat)
        if rng.uniform() < 0.3:
            top = a * rng.uniform(0.5, 0.9, size=3)
            top[1] = rng.uniform(0.2, 0.5)
            b.box((x, a[1], z), tuple(top), yaw + rng.uniform(-0.4, 0.4), mat, obstacle=False)


def _furniture_half(kind: str) -> tuple[float, float]:
    """A generous footprint half size used for placement before the sizes are drawn."""
    return {"table": (0.95, 0.55), "sofa": (1.15, 0.55), "pillar": (0.3, 0.3),
            "cabinet": (1.05, 0.35), "box": (0.45, 0.45)}[kind]


def random_room(rng: np.random.Generator) -> StaticScene:
    b = _Builder(rng)
    w, d, h = rng.uniform(4.5, 10.0), rng.uniform(4.5, 10.0), rng.uniform(2.5, 3.3)
    x0, x1, z0, z1 = -w / 2, w / 2, -d / 2, d / 2
    floor = b.material(kinds=("checker", "wood", "noise", "stripes"), size=0.6)
    b.meshes.append(_quad([[x0, 0, z0], [x0, 0, z1], [x1, 0, z1], [x1, 0, z0]], floor))
    ceiling = b.material(kinds=("solid", "noise"), size=1.0,
                         colour=tuple(rng.uniform(0.75, 0.95, size=3)))
    b.meshes.append(_quad([[x0, h, z0], [x1, h, z0], [x1, h, z1], [x0, h, z1]], ceiling))
    wall = b.material(kinds=("solid", "noise", "stripes", "gradient"), size=0.8)
    corners = [(x0, z0), (x1, z0), (x1, z1), (x0, z1)]
    for k in range(4):
        (ax, az), (bx, bz) = corners[k], corners[(k + 1) % 4]
        mat = wall if rng.uniform() < 0.6 else b.material(
            kinds=("solid", "noise", "stripes", "gradient", "checker"), size=0.8)
        b.meshes.append(_quad([[ax, 0, az], [bx, 0, bz], [bx, h, bz], [ax, h, az]], mat))
    for _ in range(int(rng.integers(2, 8))):
        kind = str(rng.choice(["cabinet", "cabinet", "table", "box", "box", "pillar", "sofa"]))
        half = _furniture_half(kind)
        mat = b.material(kinds=("solid", "wood", "noise", "checker", "stripes"), size=0.3)
        for _try in range(30):
            if kind in ("cabinet", "sofa"):  # against a wall, facing the room
                side = int(rng.integers(4))
                t = rng.uniform(-0.5, 0.5)
                if side == 0:
                    center, yaw = (t * (w - 2 * half[0]), z0 + half[1] + 0.02), 0.0
                elif side == 1:
                    center, yaw = (x1 - half[1] - 0.02, t * (d - 2 * half[0])), np.pi / 2
                elif side == 2:
                    center, yaw = (t * (w - 2 * half[0]), z1 - half[1] - 0.02), np.pi
                else:
                    center, yaw = (x0 + half[1] + 0.02, t * (d - 2 * half[0])), -np.pi / 2
            else:
                center = (rng.uniform(x0 + 0.8, x1 - 0.8), rng.uniform(z0 + 0.8, z1 - 0.8))
                yaw = rng.uniform(0, np.pi)
            if b.fits(center, half, yaw):
                _furniture(b, kind, center, yaw, mat, h)
                break
    return StaticScene(kind="room", mesh=TriMesh.merge(b.meshes), materials=b.materials,
                       area=(x0, x1, z0, z1), obstacles=b.obstacles, height=h,
                       light_dir=_light(rng), ambient=float(rng.uniform(0.3, 0.5)),
                       diffuse=float(rng.uniform(0.5, 0.75)), sky=_sky(rng))


def random_open_set(rng: np.random.Generator) -> StaticScene:
    b = _Builder(rng)
    g = rng.uniform(15.0, 25.0)
    ground = b.material(kinds=("checker", "noise", "gradient", "stripes"), size=1.5)
    b.meshes.append(_quad([[-g, 0, -g], [-g, 0, g], [g, 0, g], [g, 0, -g]], ground))
    a = rng.uniform(5.0, 8.0)
    for _ in range(int(rng.integers(4, 12))):  # distant buildings
        r = rng.uniform(a + 3.0, g - 4.0)
        phi = rng.uniform(0, 2 * np.pi)
        size = (rng.uniform(2.0, 7.0), rng.uniform(2.0, 10.0), rng.uniform(2.0, 7.0))
        mat = b.material(kinds=("solid", "checker", "stripes", "noise", "gradient"), size=1.0)
        b.box((r * np.cos(phi), 0.0, r * np.sin(phi)), size, rng.uniform(0, np.pi), mat,
              obstacle=False)
    for _ in range(int(rng.integers(1, 6))):  # nearby obstacles
        kind = str(rng.choice(["box", "pillar", "cabinet", "table"]))
        half = _furniture_half(kind)
        mat = b.material(kinds=("solid", "wood", "noise", "checker", "stripes"), size=0.3)
        for _try in range(30):
            center = (rng.uniform(-a + 1, a - 1), rng.uniform(-a + 1, a - 1))
            yaw = rng.uniform(0, np.pi)
            if b.fits(center, half, yaw):
                _furniture(b, kind, center, yaw, mat, rng.uniform(2.0, 4.0))
                break
    return StaticScene(kind="open", mesh=TriMesh.merge(b.meshes), materials=b.materials,
                       area=(-a, a, -a, a), obstacles=b.obstacles, height=3.0,
                       light_dir=_light(rng), ambient=float(rng.uniform(0.3, 0.5)),
                       diffuse=float(rng.uniform(0.55, 0.8)), sky=_sky(rng))


def random_scene(rng: np.random.Generator, kind: str | None = None) -> StaticScene:
    """A room (70 %) or an open set (30 %), or the given ``kind``."""
    if kind is None:
        kind = "room" if rng.uniform() < 0.7 else "open"
    if kind == "room":
        return random_room(rng)
    if kind == "open":
        return random_open_set(rng)
    raise ValueError(f"scene kind must be 'room' or 'open', got {kind!r}")

"""Synthetic sequences: plan (scene, camera, people) from a seed, render, write.

Everything is drawn from ``numpy.random.SeedSequence(seed)`` (spawned streams for the
counts, the scene, the camera and each person; no global random state), so a seed gives the
same sequence on every run. The scene is built Y-up; at the end everything is re-expressed
in the first camera's frame (the world of CUT3R / Human3R): ``c2w[0]`` is the identity, and
for every other pose ``X_world = inv(c2w_scene[0]) X_scene``.

Per person and frame the writer stores the Anny parameters (float32) and ``model_to_world``
(float64); the posed mesh in the world is ``model_to_world @ AnnyBody().forward(params)
.vertices``, exactly what was ray cast (:func:`posed_people`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from gush3r.body import AnnyBody, BodyParams
from gush3r.data.sequence import FrameBody, Sequence, SequenceMeta, SequenceWriter
from gush3r.data.synth.appearance import Appearance, random_appearance
from gush3r.data.synth.cameras import CameraTrack, random_camera
from gush3r.data.synth.gait import Gait
from gush3r.data.synth.imaging import FrameRenderer, PersonMesh
from gush3r.data.synth.motion import PersonMotion, random_motion
from gush3r.data.synth.rig import BodyRig
from gush3r.data.synth.scene import StaticScene, TriMesh, random_scene
from gush3r.data.synth.shading import Lighting
from gush3r.data.synth.splits import SPLIT_SEEDS, split_of_seed, split_seed
from gush3r.data.synth.textures import naturalised

__all__ = ["FPS", "GENERATOR_VERSION", "PersonPlan", "SequencePlan", "default_body",
           "generate_sequence", "generate_sequences", "plan_sequence", "posed_people",
           "sequence_name"]

GENERATOR = "gush3r.data.synth"
GENERATOR_VERSION = 1
#: the texture sets: the procedural kinds, or with natural images' statistics mixed in
TEXTURES = ("procedural", "natural")
FPS = 30.0
MAX_PEOPLE = 8
_FORWARD_CHUNK = 8  # frames per batched body forward

_BODY: AnnyBody | None = None


def default_body() -> AnnyBody:
    """One shared ``AnnyBody()`` (float32, CPU), built on first use."""
    global _BODY
    if _BODY is None:
        _BODY = AnnyBody()
    return _BODY


def sequence_name(seed: int) -> str:
    """``seq_{seed:07d}``: the folder name of seed ``seed``."""
    return f"seq_{seed:07d}"


@dataclass
class PersonPlan:
    """One person: look, motion (scene frame) and the float32 parameters as stored."""

    person_id: int
    appearance: Appearance
    motion: PersonMotion
    rotations: np.ndarray    # (T, J, 3, 3) float32
    translation: np.ndarray  # (T, 3) float32
    shape: np.ndarray        # (6,) float32

    def params(self, frames) -> BodyParams:
        """:class:`BodyParams` (float32) of frames ``frames`` (indices)."""
        frames = np.atleast_1d(frames)
        n = len(frames)
        return BodyParams(rotations=torch.from_numpy(self.rotations[frames]),
                          shape=torch.from_numpy(np.repeat(self.shape[None], n, 0)),
                          expression=torch.zeros(n, 0),
                          translation=torch.from_numpy(self.translation[frames]),
                          model="anny")


@dataclass
class SequencePlan:
    """Everything a sequence is made of, before rendering.

    Attributes:
        seed, num_frames, width, height, fps: the settings.
        scene: the static scene (scene frame, Y-up).
        camera: the camera path (scene frame).
        world_from_scene: ``(4, 4)`` ``inv(camera.c2w[0])``.
        c2w: ``(T, 4, 4)`` camera poses in the world (frame 0 = identity).
        static: the static mesh in the world.
        lighting: light and sky in the world.
        people: the people, ids ``0..P-1``.
    """

    seed: int
    num_frames: int
    width: int
    height: int
    fps: float
    scene: StaticScene
    camera: CameraTrack
    world_from_scene: np.ndarray
    c2w: np.ndarray
    static: TriMesh
    lighting: Lighting
    people: list[PersonPlan]

    @property
    def K(self) -> np.ndarray:
        return self.camera.K


def _check_people(people: tuple[int, int]) -> tuple[int, int]:
    lo, hi = (int(x) for x in people)
    if not 0 <= lo <= hi <= MAX_PEOPLE:
        raise ValueError(f"--people: between 0 and {MAX_PEOPLE} people per sequence (a count "
                         f"like 2 or a range like 1-4), got {lo}-{hi}")
    return lo, hi


def plan_sequence(seed: int, num_frames: int, width: int, height: int,
                  people: tuple[int, int] = (1, 2), *, body: AnnyBody | None = None,
                  fps: float = FPS, scene_kind: str | None = None,
                  camera_kind: str | None = None, textures: str = "procedural"
                  ) -> SequencePlan:
    """Draws a sequence from ``seed``: a scene (``scene_kind`` ``"room"``/``"open"`` or
    random), a camera path (``camera_kind`` or random), ``people[0]..people[1]`` people.

    ``textures="natural"`` then turns about half the scene's materials and of the clothes
    into dead leaves of their own colours (:func:`~.textures.naturalised`: natural images'
    edges and spectrum), drawn from a stream of their own, so everything else is the
    procedural plan's."""
    if textures not in TEXTURES:
        raise ValueError(f"textures must be one of {TEXTURES}, got {textures!r}")
    if num_frames < 1:
        raise ValueError(f"num_frames must be >= 1, got {num_frames}")
    lo, hi = _check_people(people)
    body = body if body is not None else default_body()
    count_ss, scene_ss, camera_ss, people_ss = np.random.SeedSequence(int(seed)).spawn(4)
    num_people = int(np.random.default_rng(count_ss).integers(lo, hi + 1))
    scene = random_scene(np.random.default_rng(scene_ss), scene_kind)
    camera = random_camera(np.random.default_rng(camera_ss), scene, num_frames, fps, width,
                           height, camera_kind)
    w0 = np.linalg.inv(camera.c2w[0])
    c2w = w0[None] @ camera.c2w
    c2w[0] = np.eye(4)
    plans = []
    for k, ss in enumerate(people_ss.spawn(num_people)):
        rng = np.random.default_rng(ss)
        look = random_appearance(rng, body)
        shape32 = look.shape.astype(np.float32)
        rig = BodyRig.from_body(body, shape32.astype(np.float64))
        # Later people may walk in from outside the view or cross in front of someone.
        u = rng.uniform()
        enter = k > 0 and u < 0.3
        cross = plans[int(rng.integers(k))].motion.position[0] if k > 0 and u > 0.7 else None
        motion = random_motion(rng, scene, Gait(rig), camera.stage, num_frames, fps,
                               enter=enter, cross=cross)
        plans.append(PersonPlan(k, look, motion, motion.rotations.astype(np.float32),
                                motion.translation.astype(np.float32), shape32))
    if textures == "natural":
        trng = np.random.default_rng([int(seed), 0x7E47])
        scene.materials[:] = [naturalised(trng, m) for m in scene.materials]
        for person in plans:  # the clothes (top and bottom), not the skin, hair or shoes
            mats = person.appearance.materials
            mats[2:4] = [naturalised(trng, m, 0.4) for m in mats[2:4]]
    R0 = w0[:3, :3]
    lighting = Lighting(light_dir=R0 @ scene.light_dir, up=R0 @ np.array([0.0, 1.0, 0.0]),
                        ambient=scene.ambient, diffuse=scene.diffuse, sky=scene.sky)
    return SequencePlan(seed=int(seed), num_frames=num_frames, width=width, height=height,
                        fps=fps, scene=scene, camera=camera, world_from_scene=w0, c2w=c2w,
                        static=scene.mesh.transformed(w0), lighting=lighting, people=plans)


def posed_people(plan: SequencePlan, frames, body: AnnyBody | None = None
                 ) -> tuple[np.ndarray, np.ndarray]:
    """The meshes that are rendered: world vertices ``(P, n, V, 3)`` float32 and
    ``model_to_world (P, n, 4, 4)`` float64 of frames ``frames (n,)``.

    ``model_to_world`` turns the person to its heading, puts it at its floor position and
    lifts it so that its lowest vertex touches the floor (in the scene frame), then goes to
    the world (first camera) frame; the vertices are ``model_to_world`` applied to
    ``body.forward(params)`` of the stored (float32) parameters.
    """
    body = body if body is not None else default_body()
    frames = np.atleast_1d(np.asarray(frames))
    P, n = len(plan.people), len(frames)
    if P == 0:
        return np.zeros((0, n, body.num_vertices, 3), np.float32), np.zeros((0, n, 4, 4))
    params = [p.params(frames) for p in plan.people]
    batch = BodyParams(rotations=torch.cat([p.rotations for p in params]),
                       shape=torch.cat([p.shape for p in params]),
                       expression=torch.cat([p.expression for p in params]),
                       translation=torch.cat([p.translation for p in params]), model="anny")
    with torch.no_grad():
        verts = body.forward(batch).vertices.reshape(P, n, -1, 3).double().numpy()
    M = np.empty((P, n, 4, 4))
    for k, person in enumerate(plan.people):
        heights = -verts[k, :, :, 1].min(axis=1)
        M[k] = plan.world_from_scene[None] @ person.motion.model_to_world(frames, heights)
    world = np.einsum("pnij,pnvj->pnvi", M[..., :3, :3], verts) + M[:, :, None, :3, 3]
    return world.astype(np.float32), M


def _settings(people: tuple[int, int], supersample: int, fps: float, scene_kind: str | None,
              camera_kind: str | None, cull_back_faces: bool,
              textures: str = "procedural") -> dict:
    """Everything besides seed, frame count and size that changes a sequence's files
    (``textures`` only when not the default, so earlier sequences still resume)."""
    out = {"generator_version": GENERATOR_VERSION, "people": [int(people[0]), int(people[1])],
           "supersample": int(supersample), "fps": float(fps), "scene_kind": scene_kind,
           "camera_kind": camera_kind, "cull_back_faces": bool(cull_back_faces)}
    if textures != "procedural":
        out["textures"] = textures
    return out


def _is_complete(path: Path, num_frames: int, width: int, height: int, seed: int,
                 settings: dict) -> bool:
    """Whether ``path`` holds the finished sequence these arguments make (resuming skips it).

    Raises:
        FileExistsError: ``path`` holds a finished sequence made with other settings (a
            rerun never replaces finished data silently: pass ``overwrite=True``).
    """
    try:
        meta = Sequence(path).meta
    except (OSError, ValueError):
        return False
    wanted = {"frames": num_frames, "size": f"{width}x{height}", "seed": seed,
              "settings": settings}
    have = {"frames": meta.num_frames, "size": f"{meta.width}x{meta.height}",
            "seed": meta.seed, "settings": meta.extra.get("settings")}
    if meta.source.startswith(GENERATOR) and have == wanted:
        return True
    diff = [f"{k} {have[k]} (asked {wanted[k]})" for k in ("frames", "size", "seed")
            if have[k] != wanted[k]]
    if have["settings"] != wanted["settings"]:
        old, new = have["settings"] or {}, wanted["settings"]
        keys = [*new, *(k for k in old if k not in new)]
        diff += [f"{k} {old.get(k)} (asked {new.get(k)})" for k in keys
                 if old.get(k) != new.get(k)]
    if not meta.source.startswith(GENERATOR):
        diff = [f"it comes from {meta.source or 'elsewhere'}, not the generator"]
    raise FileExistsError(f"{path} holds a finished sequence made with other settings: "
                          f"{'; '.join(diff)}; pass overwrite=True (--overwrite) to replace "
                          "it, or choose another folder")


def generate_sequence(path: str | Path, num_frames: int, width: int, height: int, seed: int,
                      people: tuple[int, int] = (1, 2), split: str | None = None,
                      progress: bool = False, *, supersample: int = 1, fps: float = FPS,
                      overwrite: bool = False, body: AnnyBody | None = None,
                      scene_kind: str | None = None, camera_kind: str | None = None,
                      cull_back_faces: bool = True, timing: dict[str, float] | None = None,
                      textures: str = "procedural") -> Path:
    """Generates one sequence of seed ``seed`` into the folder ``path``.

    A finished sequence already at ``path`` with the same seed, frame count, size and settings
    (people range, supersampling, fps, scene/camera kinds, culling, generator version) is kept
    (resuming); anything else there is replaced. ``split`` is recorded in the metadata
    (default: the split whose seed range holds ``seed``). ``supersample``: colour samples
    per pixel side. ``scene_kind`` / ``camera_kind`` fix the scene (``"room"``, ``"open"``)
    and camera path (:data:`~.cameras.CAMERA_KINDS`) instead of drawing them.
    ``cull_back_faces=False`` ray casts people's back faces too (same images, slower; for
    benchmarks). ``textures``: ``"procedural"`` or ``"natural"`` (:func:`plan_sequence`).
    ``timing``, when given, receives the seconds spent per stage (``plan``,
    ``body``, ``raycast``, ``shading``, ``writing``). Returns ``path``.
    """
    path = Path(path)
    settings = _settings(people, supersample, fps, scene_kind, camera_kind, cull_back_faces,
                         textures)
    if not overwrite and _is_complete(path, num_frames, width, height, seed, settings):
        return path
    body = body if body is not None else default_body()
    clock = timing if timing is not None else {}
    for key in ("plan", "body", "raycast", "shading", "writing"):
        clock.setdefault(key, 0.0)
    t0 = time.perf_counter()
    plan = plan_sequence(seed, num_frames, width, height, people, body=body, fps=fps,
                         scene_kind=scene_kind, camera_kind=camera_kind, textures=textures)
    renderer = FrameRenderer(plan.static, plan.scene.materials, plan.K, width, height,
                             plan.lighting, supersample, cull_back_faces=cull_back_faces)
    clock["plan"] += time.perf_counter() - t0
    P = len(plan.people)
    meta = SequenceMeta(
        num_frames=num_frames, width=width, height=height, fps=fps, body_model="anny",
        num_people=P, person_ids=list(range(P)), source=f"{GENERATOR} v{GENERATOR_VERSION}",
        seed=int(seed), split=split if split is not None else split_of_seed(int(seed)),
        extra={"generator": GENERATOR, "generator_version": GENERATOR_VERSION,
               "scene": plan.scene.kind, "camera": plan.camera.kind,
               "fov_x_deg": plan.camera.fov_x_deg, "supersample": supersample,
               "world": "first camera (OpenCV)", "settings": settings,
               "behaviours": [sorted(set(p.motion.behaviour.tolist())) for p in plan.people]})
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=num_frames, desc=path.name, unit="frame", leave=False)
    with SequenceWriter(path, meta, overwrite=True) as writer:
        for start in range(0, num_frames, _FORWARD_CHUNK):
            frames = np.arange(start, min(start + _FORWARD_CHUNK, num_frames))
            t0 = time.perf_counter()
            verts, M = posed_people(plan, frames, body)
            clock["body"] += time.perf_counter() - t0
            for i, f in enumerate(frames):
                meshes = [PersonMesh(verts[k, i], body_faces(body), p.appearance.tex_coords,
                                     p.appearance.face_material, p.appearance.materials)
                          for k, p in enumerate(plan.people)]
                out = renderer.render(plan.c2w[f], meshes)
                clock["raycast"] += out.timing["raycast"]
                clock["shading"] += out.timing["shading"]
                t0 = time.perf_counter()
                bodies = [FrameBody(person_id=p.person_id, params=p.params([f]),
                                    model_to_world=torch.from_numpy(M[k, i].copy()),
                                    visible=bool((out.ids == k + 1).any()))
                          for k, p in enumerate(plan.people)]
                writer.add_frame(out.rgb, out.depth, out.ids, plan.K, plan.c2w[f], bodies)
                clock["writing"] += time.perf_counter() - t0
                if bar is not None:
                    bar.update(1)
        t0 = time.perf_counter()
    clock["writing"] += time.perf_counter() - t0  # close(): cameras, bodies, meta, rename
    if bar is not None:
        bar.close()
    return path


_FACES: dict[int, np.ndarray] = {}


def body_faces(body: AnnyBody) -> np.ndarray:
    """``(F, 3)`` int32 faces of ``body`` (cached)."""
    key = id(body)
    if key not in _FACES:
        _FACES[key] = body.faces.cpu().numpy().astype(np.int32)
    return _FACES[key]


def _seeds(seed: int, n: int, split: str | None) -> list[int]:
    if split is None:
        return [seed + i for i in range(n)]
    lo, hi = SPLIT_SEEDS.get(split, (0, 0))
    first = seed if lo <= seed < hi else split_seed(split, seed)
    if n and not first + n - 1 < hi:
        raise ValueError(f"{n} sequences from seed {first} leave the {split!r} seed range "
                         f"[{lo}, {hi})")
    return [first + i for i in range(n)]


def _worker_init() -> None:
    import torch

    torch.set_num_threads(1)  # the processes share the cores; threads inside would oversubscribe


def _generate_one(job: tuple) -> Path:
    """One sequence in a worker process (module level, so it can be sent to a pool)."""
    path, num_frames, width, height, seed, people, split, kwargs = job
    return generate_sequence(path, num_frames, width, height, seed, people, split,
                             progress=False, **kwargs)


def generate_sequences(out_dir: str | Path, num_sequences: int, num_frames: int, width: int,
                       height: int, seed: int, people: tuple[int, int] = (1, 2),
                       split: str | None = None, progress: bool = True, workers: int = 1,
                       **kwargs) -> list[Path]:
    """Generates ``num_sequences`` sequences into ``out_dir/seq_{seed:07d}/``.

    Seeds: ``seed + i`` without ``split``. With ``split``, the seeds stay in the split's
    range (:data:`~.splits.SPLIT_SEEDS`): a ``seed`` inside the range is taken as it is,
    any other is an index into the range (``split_seed(split, seed + i)``), so
    ``split="val", seed=0`` gives seeds 1000000, 1000001, ... Finished sequences are
    skipped, so an interrupted run resumes. ``workers > 1`` generates that many sequences at
    a time in worker processes of one thread each (each sequence is fully determined by its
    seed: the files are the same bytes as a one-thread run's; float sums inside torch depend
    on the thread count, so a many-thread run may differ in the last bits). Keyword arguments go to
    :func:`generate_sequence`. Returns the sequence folders in order.
    """
    if num_sequences < 0:
        raise ValueError(f"num_sequences must be >= 0, got {num_sequences}")
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ValueError(f"seed must be an integer >= 0, got {seed!r}")
    _check_people(people)
    out_dir = Path(out_dir)
    seeds = _seeds(seed, num_sequences, split)
    paths = [out_dir / sequence_name(s) for s in seeds]
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=num_sequences, desc="synth", unit="seq")
    settings = _settings(people, kwargs.get("supersample", 1), kwargs.get("fps", FPS),
                         kwargs.get("scene_kind"), kwargs.get("camera_kind"),
                         kwargs.get("cull_back_faces", True),
                         kwargs.get("textures", "procedural"))
    todo = [(p, s) for s, p in zip(seeds, paths, strict=True)
            if kwargs.get("overwrite") or not _is_complete(p, num_frames, width, height, s,
                                                           settings)]
    skipped = num_sequences - len(todo)
    if bar is not None:
        bar.set_postfix(skipped=skipped)
        bar.update(skipped)
    if workers == 1 or len(todo) <= 1:
        for p, s in todo:
            generate_sequence(p, num_frames, width, height, s, people, split,
                              progress=progress, **kwargs)
            if bar is not None:
                bar.update(1)
    else:
        import multiprocessing as mp

        jobs = [(p, num_frames, width, height, s, people, split,
                 {k: v for k, v in kwargs.items() if k != "body"}) for p, s in todo]
        with mp.get_context("spawn").Pool(min(workers, len(jobs)), _worker_init) as pool:
            for _ in pool.imap_unordered(_generate_one, jobs):
                if bar is not None:
                    bar.update(1)
    if bar is not None:
        bar.close()
    return paths

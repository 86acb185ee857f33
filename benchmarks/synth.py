"""Speed of the synthetic generator (frames per second, written to disk), with baselines
measured in the same run.

Rows (the same seeds in every row, 2 people by default, sequences of ``--frames`` frames):

- ``embree``: :func:`gush3r.data.synth.generate_sequence` as the CLI runs it (Embree ray
  casting, back faces of people culled, 1 colour sample per pixel); frames/s over the whole
  run and the time per frame of each stage: ``plan`` (scene, camera, people's motion and IK;
  once per sequence, amortised), ``body`` (Anny forward + model_to_world), ``raycast``
  (Embree scene build + rays), ``shading`` (normals, textures, Lambert), ``writing`` (PNGs,
  npz, meta);
- ``embree ss=2``: 2x2 colour samples per pixel (anti-aliasing) for comparison;
- ``embree no-cull``: people's back faces kept (identical images; the Embree build costs
  per triangle);
- ``raycast only``: rays per second of the Embree caster against trimesh's pure-numpy
  ``ray_triangle`` caster (the non-Embree fallback) on the same meshes of a few frames, on a
  subset of the pixels (every ``--stride``-th; the fallback is too slow for whole frames);
  the ratio is the speed-up of Embree.

Run from the repository root::

    python benchmarks/synth.py                         # 256x192, 2 people, 2 x 24 frames
    python benchmarks/synth.py --threads 2 --frames 48 --sequences 2 --json out.json
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from gush3r.data.synth import generate_sequence, plan_sequence, posed_people  # noqa: E402
from gush3r.data.synth.generator import body_faces, default_body  # noqa: E402
from gush3r.data.synth.raycast import cast_rays, pixel_rays  # noqa: E402

STAGES = ("plan", "body", "raycast", "shading", "writing")


def run_generator(args, body, label: str, **kw) -> dict:
    timing: dict[str, float] = {}
    frames = 0
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="gush3r_bench_synth_") as tmp:
        for i in range(args.sequences):
            generate_sequence(Path(tmp) / f"s{i}", args.frames, args.width, args.height,
                              args.seed + i, (args.people, args.people), body=body,
                              timing=timing, **kw)
            frames += args.frames
    wall = time.perf_counter() - t0
    row = {"row": label, "frames": frames, "seconds": wall, "fps": frames / wall}
    row.update({f"{k}_ms": 1000.0 * timing.get(k, 0.0) / frames for k in STAGES})
    return row


def raycast_baseline(args, body) -> dict:
    """Embree vs trimesh's ray_triangle on the same rays and meshes."""
    import trimesh
    from trimesh.ray.ray_triangle import RayMeshIntersector

    plan = plan_sequence(args.seed, args.baseline_frames, args.width, args.height,
                         (args.people, args.people), body=body)
    verts, _ = posed_people(plan, np.arange(args.baseline_frames), body)
    faces = body_faces(body)
    rays = pixel_rays(plan.K, args.width, args.height)[0][::args.stride]
    t_embree = t_base = 0.0
    n = 0
    agree = []
    for f in range(args.baseline_frames):
        c2w = plan.c2w[f]
        d = (rays @ c2w[:3, :3].T).astype(np.float32)
        o = np.broadcast_to(c2w[:3, 3].astype(np.float32), d.shape)
        meshes = [(plan.static.vertices, plan.static.faces)] + [
            (verts[k, f], faces) for k in range(len(plan.people))]
        t0 = time.perf_counter()
        hits = cast_rays(meshes, o, d)
        t_embree += time.perf_counter() - t0
        offsets = np.cumsum([0] + [len(v) for v, _ in meshes])
        mesh = trimesh.Trimesh(np.concatenate([v for v, _ in meshes]),
                               np.concatenate([f_ + off for (_, f_), off in
                                               zip(meshes, offsets[:-1], strict=True)]),
                               process=False)
        t0 = time.perf_counter()
        tri = RayMeshIntersector(mesh).intersects_first(o.astype(np.float64),
                                                        d.astype(np.float64))
        t_base += time.perf_counter() - t0
        agree.append(float(((tri >= 0) == (hits.geom >= 0)).mean()))
        n += len(d)
    return {"row": "raycast only", "rays": n, "embree_rays_per_s": n / t_embree,
            "trimesh_rays_per_s": n / t_base, "speedup": t_base / t_embree,
            "hit_agreement": float(np.mean(agree))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--size", default="256x192", help="WxH")
    ap.add_argument("--people", type=int, default=2)
    ap.add_argument("--frames", type=int, default=24)
    ap.add_argument("--sequences", type=int, default=2)
    ap.add_argument("--seed", type=int, default=1000)
    ap.add_argument("--threads", type=int, default=None, help="torch threads")
    ap.add_argument("--baseline-frames", type=int, default=2)
    ap.add_argument("--stride", type=int, default=16, help="pixel subset for the fallback")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    args.width, args.height = (int(s) for s in args.size.lower().split("x"))
    if args.threads:
        torch.set_num_threads(args.threads)
    body = default_body()
    generate_sequence(Path(tempfile.mkdtemp()) / "warm", 2, 32, 24, 0, (1, 1), body=body)

    rows = [run_generator(args, body, "embree"),
            run_generator(args, body, "embree ss=2", supersample=2),
            run_generator(args, body, "embree no-cull", cull_back_faces=False)]
    base = rows[0]["fps"]
    print(f"synthetic generator, {args.width}x{args.height}, {args.people} people, "
          f"{args.sequences} x {args.frames} frames, torch threads {torch.get_num_threads()}")
    head = f"{'row':<16}{'frames/s':>9}{'ratio':>7}" + "".join(
        f"{k + ' ms':>11}" for k in STAGES)
    print(head)
    for r in rows:
        print(f"{r['row']:<16}{r['fps']:>9.2f}{r['fps'] / base:>7.2f}" + "".join(
            f"{r[k + '_ms']:>11.1f}" for k in STAGES))
    try:
        import rtree  # noqa: F401  (trimesh's ray_triangle needs it)
    except ImportError:
        print("\nray casting only: skipped, trimesh's ray_triangle needs 'rtree' "
              "(pip install rtree)")
        return _dump(args, rows)
    rc = raycast_baseline(args, body)
    print(f"\nray casting only ({rc['rays']} rays over {args.baseline_frames} frames, "
          f"every {args.stride}th pixel):")
    print(f"  embree        {rc['embree_rays_per_s']:12.0f} rays/s (incl. scene build)")
    print(f"  trimesh numpy {rc['trimesh_rays_per_s']:12.0f} rays/s   "
          f"embree speed-up x{rc['speedup']:.0f}, hit agreement {rc['hit_agreement']:.4f}")
    rows.append(rc)
    _dump(args, rows)


def _dump(args, rows) -> None:
    if args.json is not None:
        args.json.write_text(json.dumps(rows, indent=2) + "\n")


if __name__ == "__main__":
    main()

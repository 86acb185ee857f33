"""Speed of the body models' ``forward`` (posed vertices + canonical-to-posed vertex
transforms), with baselines measured in the same run.

For every model in :data:`MODELS` and every batch size B, under ``torch.no_grad``:

- ``batched``: one ``forward`` of B bodies in float32 (what the pipeline calls);
- ``loop``: the same B bodies as B calls with batch 1, float32 (the baseline: a per-person
  loop, what a caller that does not batch pays); ``loop/batched`` is the speed-up of batching;
- ``float64``: one batched ``forward`` of the same model built in float64 (the precision a
  reference check uses), ``float64/batched`` its cost relative to float32.

Each time is the median of ``--repeats`` runs after a warm-up of
at least 3 calls and 0.3 s. Random poses: every joint
rotated by up to about 1 rad about a random axis; the mean shape.

SMPL-X: without ``--smplx PATH`` a synthetic stand-in with the real sizes (10475 vertices,
55 joints, 20908 faces, ``shapedirs`` 10 + 10) is written to a temporary folder
(``write_synthetic_smplx`` of ``benchmarks/synthetic_smpl.py``); the cost of ``forward`` depends
only on the sizes, so the times hold for the real file. With ``--smplx`` the user's licensed
file is used.

Adding a model: append ``(name, factory)`` to :data:`MODELS`, the factory taking the parsed
arguments and a dtype and returning a :class:`~gush3r.body.base.BodyModel` (or ``None`` with a
printed reason to skip it).

Run from the repository root::

    python benchmarks/body.py                       # batches 1 4 16, 5 repeats
    python benchmarks/body.py --batches 1 4 --repeats 3 --threads 2
    python benchmarks/body.py --smplx ~/.cache/gush3r/body_models/smplx/SMPLX_NEUTRAL.npz
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from functools import partial
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from synthetic_smpl import write_synthetic_smplx  # noqa: E402  (benchmarks/, this folder)

from gush3r.body.base import BodyModel, BodyParams  # noqa: E402
from gush3r.body.smplx import SMPLXBody  # noqa: E402
from gush3r.rotation import normalize_quat, quat_to_rotmat  # noqa: E402

_TMP = tempfile.TemporaryDirectory(prefix="gush3r_bench_body_")


def smplx_factory(args: argparse.Namespace, dtype: torch.dtype) -> BodyModel | None:
    path = args.smplx
    if path is None:
        path = Path(_TMP.name) / "SMPLX_NEUTRAL.npz"
        if not path.exists():
            write_synthetic_smplx(path, seed=0)
    return SMPLXBody(path, dtype=dtype)


def anny_factory(args: argparse.Namespace, dtype: torch.dtype) -> BodyModel | None:
    """Anny (13718 vertices, 104 bones); the first run builds anny's cache (about a minute)."""
    try:
        import anny  # noqa: F401
    except ImportError:
        print("anny: skipped, the optional package 'anny' is not installed (pip install anny)")
        return None
    from gush3r.body.anny import AnnyBody

    return AnnyBody(dtype=dtype)


#: (name, factory) of every benchmarked model.
MODELS: list[tuple[str, Callable[[argparse.Namespace, torch.dtype], BodyModel | None]]] = [
    ("smplx", smplx_factory),
    ("anny", anny_factory),
]


def random_params(model: BodyModel, batch: int, seed: int) -> BodyParams:
    """The model's rest parameters with every joint rotated by a random rotation (quaternion
    with w = 1 and xyz ~ N(0, 0.3^2), about up to 1 rad)."""
    g = torch.Generator().manual_seed(seed)
    p = model.rest_params(batch)
    q = torch.randn(batch, model.num_joints, 4, generator=g, dtype=torch.float64) * 0.3
    q[..., 0] = 1.0
    rot = quat_to_rotmat(normalize_quat(q)).to(p.rotations.dtype)
    return BodyParams(rot, p.shape, p.expression, p.translation, p.model)


def split(p: BodyParams) -> list[BodyParams]:
    return [BodyParams(p.rotations[b:b + 1], p.shape[b:b + 1], p.expression[b:b + 1],
                       p.translation[b:b + 1], p.model) for b in range(p.batch_size)]


def _loop(model: BodyModel, params: list[BodyParams]) -> list:
    return [model.forward(p) for p in params]


def median_time(fn: Callable[[], object], repeats: int, warmup_s: float = 0.3) -> float:
    # Warm up for at least 3 calls and warmup_s seconds: right after the models are loaded
    # the first several calls pay for fresh pages and thread start-up (2x slower).
    t_end, n = time.perf_counter() + warmup_s, 0
    while n < 3 or time.perf_counter() < t_end:
        fn()
        n += 1
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def bench_model(name: str, factory, args: argparse.Namespace) -> list[dict]:
    model32 = factory(args, torch.float32)
    model64 = factory(args, torch.float64)
    if model32 is None or model64 is None:
        return []
    rows = []
    for batch in args.batches:
        p32 = random_params(model32, batch, seed=batch)
        p64 = p32.to(dtype=torch.float64)
        ones = split(p32)
        with torch.no_grad():
            t_batched = median_time(partial(model32.forward, p32), args.repeats)
            t_loop = median_time(partial(_loop, model32, ones), args.repeats)
            t_64 = median_time(partial(model64.forward, p64), args.repeats)
            err = (model32.forward(p32).vertices.double()
                   - model64.forward(p64).vertices).abs().max().item()
        rows.append({"model": name, "V": model32.num_vertices, "B": batch,
                     "batched": t_batched, "loop": t_loop, "float64": t_64, "err": err})
    return rows


def print_table(rows: list[dict]) -> None:
    head = (f"{'model':<8} {'V':>6} {'B':>3} {'batched ms':>11} {'ms/body':>8} "
            f"{'loop ms':>9} {'loop/batched':>13} {'float64 ms':>11} {'f64/batched':>12} "
            f"{'|f32-f64| m':>12}")
    print(head)
    print("-" * len(head))
    for r in rows:
        print(f"{r['model']:<8} {r['V']:>6} {r['B']:>3} {r['batched'] * 1e3:>11.2f} "
              f"{r['batched'] * 1e3 / r['B']:>8.2f} {r['loop'] * 1e3:>9.2f} "
              f"{r['loop'] / r['batched']:>13.2f} {r['float64'] * 1e3:>11.2f} "
              f"{r['float64'] / r['batched']:>12.2f} {r['err']:>12.1e}")


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--smplx", type=Path, default=None,
                    help="a real SMPLX_NEUTRAL.npz (default: a synthetic one, same sizes)")
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 4, 16])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=None, help="torch.set_num_threads")
    ap.add_argument("--models", nargs="+", default=None,
                    help=f"subset of {[n for n, _ in MODELS]}")
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, CPU, no_grad, "
          f"median of {args.repeats}")
    rows = []
    for name, factory in MODELS:
        if args.models is None or name in args.models:
            rows += bench_model(name, factory, args)
    print_table(rows)


if __name__ == "__main__":
    main()

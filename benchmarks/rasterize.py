"""Speed of the ``cpu`` rasterizer against plain-PyTorch baselines, measured in the same run.

What is measured, for every scene and image size:

- ``backend="cpu"`` forward (under ``torch.no_grad``) and forward+backward, where the loss is
  ``(rgb * w).sum() + depth.mean()`` (``w`` a fixed random ``(H, W, 3)`` weight) and the
  backward reaches every Gaussian attribute (means, quats, scales, opacities, sh);
- the same two numbers for ``benchmarks/torch_tiles.py``, a vectorised-PyTorch tile renderer
  with the same rules (skipped, printed as ``-``, where its padded work, estimated from the
  projection and binning alone, would take more than about a minute for the row: N = 1M);
- ``backend="reference"`` (dense float64 torch) forward, only where ``N * H * W`` is small
  enough for its memory (about 80 bytes per element);
- the speed-ups ``torch_tiles / cpu``, and the number of (tile, Gaussian) pairs;
- where the time goes (``--stages``, default 1M Gaussians at 512x512): each extension call
  on its own, and the glue around them in ``rasterize``;
- with ``--against REV``: the same stages of the extension as it was at an earlier git
  revision, built from that revision's sources, calls alternating in one process.

Each time is the median of ``--repeats`` runs after one warm-up. Before timing, the baseline is
checked against ``backend="cpu"`` on a small scene (``torch_tiles.check_agreement``).

Scenes:

- ``random``: :func:`random_scene`, N Gaussians in the frustum of a camera at the origin looking
  down +z at depths 2..6 m, square images (the scene the performance targets refer to);
- ``garden``: the points of ``../shared/data/gsplat-garden/test_garden.npz`` (relative to the
  repository root) as isotropic Gaussians (scale from the 3 nearest neighbours, see
  :func:`knn_mean_distance`), opacity 0.8, SH degree 0 from the colours, camera 0 at the file's
  resolution and at 512 px wide. Skipped with a printed reason when the file is absent.

On a machine with CUDA and gsplat, ``backend="cpu"`` is also compared with ``backend="gsplat"``
(image differences, per-attribute gradient differences and timings on a 256x256 10k scene).

Run from the repository root::

    python benchmarks/rasterize.py                     # sizes 256 512, counts 10k 100k 1M
    python benchmarks/rasterize.py --quick             # counts 10k 100k, size 256, 2 repeats
    python benchmarks/rasterize.py --counts 10000 --sizes 256 --repeats 1 --threads 2
    python benchmarks/rasterize.py --counts 1000000 --sizes 512 --no-garden --stages 1000000:512
    python benchmarks/rasterize.py --counts 1000000 --sizes 512 --no-garden --against 38b5059

Results (table rows, machine info) go to ``--json`` (default
``benchmarks/results/rasterize.json``), written atomically.
"""

from __future__ import annotations

import argparse
import datetime
import hashlib
import json
import math
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

ROOT = Path(__file__).resolve().parents[1]
for _p in (ROOT, ROOT / "benchmarks"):
    if str(_p) not in sys.path:
        sys.path.insert(0, str(_p))

from torch_tiles import (  # noqa: E402
    bin_tiles,
    check_agreement,
    needs_checkpoint,
    padded_elements,
    plan_chunks,
    render_torch_tiles,
)

from gush3r.camera import Camera  # noqa: E402
from gush3r.gaussians import Gaussians  # noqa: E402
from gush3r.render import rasterize  # noqa: E402
from gush3r.render.reference import project_reference  # noqa: E402
from gush3r.render.settings import DEFAULT_SETTINGS  # noqa: E402

GARDEN = ROOT.parent / "shared" / "data" / "gsplat-garden" / "test_garden.npz"
DEFAULT_JSON = ROOT / "benchmarks" / "results" / "rasterize.json"

REFERENCE_MAX_ELEMENTS = 3e7
"""Largest N*H*W for the dense float64 reference (~80 bytes per element: ~2.4 GB)."""

TORCH_TILES_MAX_SECONDS = 60.0
"""torch_tiles is skipped where its estimated time for one row (warm-up + repeats, forward and
forward+backward) exceeds this."""

TORCH_TILES_NS_PER_ELEMENT = 90.0
"""Rough cost of torch_tiles per padded (tile pixel, pair) element for one forward plus one
forward+backward (about 25 + 65 ns on a 2-core Xeon), for the skip rule."""


# ---------------------------------------------------------------------- scenes


def random_scene(n: int, size: int, seed: int = 0) -> tuple[Gaussians, Camera]:
    """N random Gaussians in the frustum of a square camera at the origin looking down +z.

    Depths uniform in [2, 6] m, x and y uniform in +-0.6 z, random unit quaternions, scales
    exp(N(-4.2, 0.5)) m, opacities uniform in [0.05, 0.95], SH degree 3 with coefficients
    N(0, 0.3); fx = fy = 0.9 size, cx = cy = size / 2.
    """
    gen = torch.Generator().manual_seed(seed)
    z = 2.0 + 4.0 * torch.rand(n, generator=gen)
    xy = (torch.rand(n, 2, generator=gen) * 2.0 - 1.0) * 0.6 * z[:, None]
    means = torch.cat([xy, z[:, None]], 1)
    quats = torch.nn.functional.normalize(torch.randn(n, 4, generator=gen), dim=1)
    scales = torch.exp(-4.2 + 0.5 * torch.randn(n, 3, generator=gen))
    opacities = 0.05 + 0.9 * torch.rand(n, generator=gen)
    sh = 0.3 * torch.randn(n, 16, 3, generator=gen)
    f = 0.9 * size
    K = torch.tensor([[f, 0.0, size / 2], [0.0, f, size / 2], [0.0, 0.0, 1.0]])
    return Gaussians(means, quats, scales, opacities, sh), Camera(K, torch.eye(4), size, size)


def knn_mean_distance(points: Tensor, k: int = 3, subset: int = 20000, probes: int = 2000,
                      chunk: int = 4096, seed: int = 0) -> Tensor:
    """Mean distance of every point to its ``k`` nearest neighbours, approximately.

    Exact all-pairs distances for 139k points cost ~1 min on two cores, so: each point's k
    nearest neighbours are searched in a random ``subset`` of the points only (chunked float64
    ``torch.cdist``; a point never counts as its own neighbour). Those distances are too long by
    a factor set by the sampling rate and the local dimension of the point cloud (surfaces, not
    volumes), so they are multiplied by one global factor: the median, over ``probes`` random
    points, of exact k-NN distance (against all points) / subset k-NN distance. About 10 s.

    Args:
        points: ``(N, 3)``.

    Returns:
        ``(N,)`` float32 distances, at least 1e-6.
    """
    n = points.shape[0]
    gen = torch.Generator().manual_seed(seed)
    p = points.to(torch.float64)
    p = p - p.mean(0)

    def knn(queries: Tensor, qidx: Tensor, base_idx: Tensor) -> Tensor:
        pos = torch.full((n,), -1, dtype=torch.long)
        pos[base_idx] = torch.arange(base_idx.numel())
        base = p[base_idx]
        out = []
        for b in range(0, queries.shape[0], chunk):
            d = torch.cdist(queries[b:b + chunk], base)
            own = pos[qidx[b:b + chunk]]
            rows = torch.nonzero(own >= 0).squeeze(1)
            d[rows, own[rows]] = math.inf  # not one's own neighbour
            out.append(d.topk(k, dim=1, largest=False).values.mean(1))
        return torch.cat(out)

    everyone = torch.arange(n)
    if n <= subset:
        return knn(p, everyone, everyone).clamp_min(1e-6).float()
    sub = torch.randperm(n, generator=gen)[:subset]
    approx = knn(p, everyone, sub)
    probe = torch.randperm(n, generator=gen)[:probes]
    exact = knn(p[probe], probe, everyone)
    ratio = exact / approx[probe].clamp_min(1e-12)
    factor = float(ratio[torch.isfinite(ratio) & (ratio > 0)].median())
    return (approx * factor).clamp_min(1e-6).float()


def garden_scenes(path: Path = GARDEN) -> tuple[list[tuple[str, Gaussians, Camera]], str]:
    """The garden points as Gaussians with camera 0 at the file's size and at 512 px wide.

    Returns:
        ``[(label, gaussians, camera), ...]`` and a note (why it was skipped, or how long the
        neighbour search took).
    """
    if not path.is_file():
        return [], f"garden skipped: {path} is absent"
    data = np.load(path)
    means = torch.from_numpy(np.asarray(data["means3d"], dtype=np.float32))
    colors = torch.from_numpy(np.asarray(data["colors"], dtype=np.uint8))
    viewmat = torch.from_numpy(np.asarray(data["viewmats"][0], dtype=np.float64))
    K = torch.from_numpy(np.asarray(data["Ks"][0], dtype=np.float32))
    width, height = int(data["width"]), int(data["height"])
    t0 = time.perf_counter()
    scale = knn_mean_distance(means)
    knn_s = time.perf_counter() - t0
    g = Gaussians.from_points(means, colors, scale=scale, opacity=0.8)
    c2w = torch.linalg.inv(viewmat).float()
    camera = Camera(K, c2w, width, height)
    small = camera.scaled(512 / width)
    return ([("garden", g, camera), ("garden", g, small)],
            f"garden: {g.num} points, 3-NN scales in {knn_s:.1f} s")


# ---------------------------------------------------------------------- timing


def median_ms(fn: Callable[[], object], repeats: int) -> float:
    """Median wall time of ``fn`` in milliseconds over ``repeats`` runs after one warm-up."""
    fn()
    times = []
    for _ in range(max(1, repeats)):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times)


RenderFn = Callable[[Gaussians, Camera], tuple[Tensor, Tensor, Tensor]]


def cpu_render(g: Gaussians, cam: Camera) -> tuple[Tensor, Tensor, Tensor]:
    out = rasterize(g, cam, sh_degree=g.sh_degree, backend="cpu")
    return out.rgb, out.depth, out.alpha


def reference_render(g: Gaussians, cam: Camera) -> tuple[Tensor, Tensor, Tensor]:
    out = rasterize(g, cam, sh_degree=g.sh_degree, backend="reference")
    return out.rgb, out.depth, out.alpha


def tiles_render(g: Gaussians, cam: Camera) -> tuple[Tensor, Tensor, Tensor]:
    return render_torch_tiles(g, cam, g.sh_degree)


def with_grad_leaves(g: Gaussians) -> tuple[Gaussians, list[Tensor]]:
    """A copy of ``g`` whose five fields are leaves requiring grad."""
    leaves = [getattr(g, f).detach().clone().requires_grad_(True) for f in Gaussians.FIELDS]
    return Gaussians(*leaves), leaves


def loss_weights(cam: Camera, seed: int = 1) -> Tensor:
    gen = torch.Generator().manual_seed(seed)
    return torch.rand(cam.height, cam.width, 3, generator=gen)


def time_forward(render: RenderFn, g: Gaussians, cam: Camera, repeats: int) -> float:
    def run() -> None:
        with torch.no_grad():
            render(g, cam)

    return median_ms(run, repeats)


def time_forward_backward(render: RenderFn, g: Gaussians, cam: Camera, repeats: int) -> float:
    gg, leaves = with_grad_leaves(g)
    w = loss_weights(cam)

    def run() -> None:
        for leaf in leaves:
            leaf.grad = None
        rgb, depth, _alpha = render(gg, cam)
        loss = (rgb * w).sum() + depth.mean()
        loss.backward()

    return median_ms(run, repeats)


def torch_tiles_work(g: Gaussians, cam: Camera) -> tuple[int, int]:
    """(tile pairs, padded elements) of torch_tiles for this scene: projection + binning."""
    with torch.no_grad():
        f32 = torch.float32
        mean2d, _conic, depth, radii, valid = project_reference(
            g.means.float(), g.quats.float(), g.scales.float(), g.opacities.float(),
            cam.viewmat.to(f32), cam.K.to(f32), cam.width, cam.height, DEFAULT_SETTINGS)
        bins = bin_tiles(mean2d[valid], radii[valid], depth[valid], cam.width, cam.height)
        _order, chunks = plan_chunks(bins.tile_count)
        return bins.num_pairs, padded_elements(chunks)


# ---------------------------------------------------------------------- rows


@dataclass
class Row:
    scene: str
    n: int
    width: int
    height: int
    pairs: int | None = None
    cpu_fwd_ms: float | None = None
    cpu_fwdbwd_ms: float | None = None
    tiles_fwd_ms: float | None = None
    tiles_fwdbwd_ms: float | None = None
    reference_fwd_ms: float | None = None
    tiles_checkpointed: bool | None = None
    notes: list[str] = field(default_factory=list)

    @property
    def speedup_fwd(self) -> float | None:
        return _ratio(self.tiles_fwd_ms, self.cpu_fwd_ms)

    @property
    def speedup_fwdbwd(self) -> float | None:
        return _ratio(self.tiles_fwdbwd_ms, self.cpu_fwdbwd_ms)

    def as_dict(self) -> dict:
        d = dict(self.__dict__)
        d["speedup_fwd"] = self.speedup_fwd
        d["speedup_fwdbwd"] = self.speedup_fwdbwd
        return d


def _ratio(a: float | None, b: float | None) -> float | None:
    return None if a is None or b is None or b <= 0 else a / b


def measure(scene: str, g: Gaussians, cam: Camera, repeats: int) -> Row:
    """Times every backend on one scene and camera."""
    row = Row(scene, g.num, cam.width, cam.height)
    pairs, elements = torch_tiles_work(g, cam)
    row.pairs = pairs
    row.cpu_fwd_ms = time_forward(cpu_render, g, cam, repeats)
    row.cpu_fwdbwd_ms = time_forward_backward(cpu_render, g, cam, repeats)
    estimate_s = (repeats + 1) * elements * TORCH_TILES_NS_PER_ELEMENT * 1e-9
    if estimate_s <= TORCH_TILES_MAX_SECONDS:
        row.tiles_checkpointed = needs_checkpoint(elements)
        row.tiles_fwd_ms = time_forward(tiles_render, g, cam, repeats)
        row.tiles_fwdbwd_ms = time_forward_backward(tiles_render, g, cam, repeats)
    else:
        row.notes.append(f"torch_tiles skipped: {elements:.2e} padded elements, estimated "
                         f"{estimate_s:.0f} s > {TORCH_TILES_MAX_SECONDS:.0f} s for this row")
    work = g.num * cam.width * cam.height
    if work <= REFERENCE_MAX_ELEMENTS:
        row.reference_fwd_ms = time_forward(reference_render, g, cam, repeats)
    else:
        row.notes.append(f"reference skipped: N*H*W = {work:.1e} > {REFERENCE_MAX_ELEMENTS:.0e}")
    return row


# ---------------------------------------------------------------------- stages


StageFn = Callable[[object], object]


def stage_calls(ext, n: int, size: int) -> tuple[Gaussians, Camera, dict[str, StageFn]]:
    """``random_scene(n, size)`` and one call per stage of the CPU extension, each a function of
    the extension module (so that two builds can run the same calls); the inputs of the later
    stages are made once with ``ext``. The value check is the extension's one pass."""
    from gush3r.render.settings import DEFAULT_SETTINGS as S

    g, cam = random_scene(n, size, seed=0)
    vm, K = cam.viewmat, cam.K
    fields = [getattr(g, f) for f in Gaussians.FIELDS]
    proj = (*fields, vm, K, size, size, 3, S.eps2d, S.near_plane, S.far_plane, S.alpha_min)
    m2, con, dep, rad, col = ext.project_forward(*proj)
    toff, tlist, psrc, goff = ext.bin_gaussians(m2, dep, rad, size, size)
    feats = torch.cat([col, dep[:, None]], 1).contiguous()
    raster = (m2, con, g.opacities, feats, rad, toff, tlist, size, size, S.alpha_min,
              S.alpha_max, S.transmittance_min)
    _out, t_final, last = ext.rasterize_forward(*raster)
    gen = torch.Generator().manual_seed(2)
    g_feat = torch.rand(size, size, 4, generator=gen)
    g_alpha = torch.rand(size, size, generator=gen)
    v_proj = [torch.randn(n, 2, generator=gen), torch.randn(n, 3, generator=gen),
              torch.randn(n, generator=gen), torch.randn(n, 3, generator=gen)]
    calls: dict[str, StageFn] = {
        "value check": lambda e: e.all_valid(*fields),
        "project": lambda e: e.project_forward(*proj),
        "bin (sort)": lambda e: e.bin_gaussians(m2, dep, rad, size, size),
        "composite": lambda e: e.rasterize_forward(*raster),
        "composite backward": lambda e: e.rasterize_backward(
            m2, con, g.opacities, feats, rad, toff, tlist, psrc, goff, t_final, last, g_feat,
            g_alpha, size, size, S.alpha_min, S.alpha_max),
        "project backward": lambda e: e.project_backward(
            g.means, g.quats, g.scales, g.sh, vm, K, size, size, 3, S.eps2d, S.near_plane,
            S.far_plane, rad, *v_proj),
    }
    return g, cam, calls


def stage_times(n: int, size: int, repeats: int) -> dict[str, float]:
    """Where the time of ``backend="cpu"`` goes on ``random_scene(n, size)``: each extension
    call on its own (median ms), and the full forward and forward+backward through
    ``rasterize`` for the glue around them (value check, feature concatenation, autograd)."""
    from gush3r.render._extension import load_extension

    ext = load_extension()
    g, cam, calls = stage_calls(ext, n, size)
    times = {name: median_ms(lambda f=f: f(ext), repeats) for name, f in calls.items()}
    times["forward (rasterize)"] = time_forward(cpu_render, g, cam, repeats)
    times["forward+backward (rasterize)"] = time_forward_backward(cpu_render, g, cam, repeats)
    fwd_parts = times["value check"] + times["project"] + times["bin (sort)"] + times["composite"]
    bwd_parts = times["composite backward"] + times["project backward"]
    times["glue, forward"] = times["forward (rasterize)"] - fwd_parts
    times["glue, backward"] = times["forward+backward (rasterize)"] - times["forward (rasterize)"] \
        - bwd_parts
    return times


def build_revision(rev: str) -> tuple[object, list[str]]:
    """The CPU extension as it was at git revision ``rev`` of this repository, compiled (once,
    cached under a name of its own) with the current flags; returns the module and the source
    files it was built from."""
    from torch.utils import cpp_extension

    from gush3r.render import _extension

    csrc = "gush3r/render/csrc"
    names = subprocess.run(["git", "-C", str(ROOT), "ls-tree", "--name-only", f"{rev}:{csrc}"],
                           capture_output=True, text=True, check=True).stdout.split()
    commit = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", rev],
                            capture_output=True, text=True, check=True).stdout.strip()
    flags = _extension.build_flags()
    tag = hashlib.sha256(" ".join(flags).encode()).hexdigest()[:8]
    name = f"gush3r_cpu_rev_{commit}_{tag}"
    src_dir = _extension.cache_dir() / name / "src"
    src_dir.mkdir(parents=True, exist_ok=True)
    for n in names:
        text = subprocess.run(["git", "-C", str(ROOT), "show", f"{rev}:{csrc}/{n}"],
                              capture_output=True, check=True).stdout
        (src_dir / n).write_bytes(text)
    sources = sorted(str(src_dir / n) for n in names if n.endswith(".cpp"))
    print(f"building the extension of {rev} ({commit}): {', '.join(Path(x).name for x in sources)}",
          flush=True)
    module = cpp_extension.load(name=name, sources=sources, extra_cflags=flags,
                                extra_ldflags=["-fopenmp"] if "-fopenmp" in flags else [],
                                build_directory=str(src_dir.parent))
    return module, sources


def compare_revision(rev: str, n: int, size: int, repeats: int) -> list[tuple[str, float, float]]:
    """Each extension stage of revision ``rev`` against the current build on
    ``random_scene(n, size)``, calls alternating in one process; rows (stage, then ms, now ms),
    medians. The value check compares the torch checks (what rasterize ran before the
    extension had one) with the extension's one pass."""
    from gush3r.render._extension import load_extension

    old, _ = build_revision(rev)
    new = load_extension()
    g, _cam, calls = stage_calls(new, n, size)
    # the old tree checked values with the torch checks alone
    stages = {name: (f, f) for name, f in calls.items()}
    stages["value check"] = (lambda e: g.validate(check_values=True, quat_atol=float("inf")),
                             calls["value check"])
    rows = []
    for name, (f_old, f_new) in stages.items():
        f_old(old), f_new(new)  # warm-up
        t_old, t_new = [], []
        for _ in range(max(1, repeats)):
            for f, e, ts in ((f_old, old, t_old), (f_new, new, t_new)):
                t0 = time.perf_counter()
                f(e)
                ts.append(1e3 * (time.perf_counter() - t0))
        rows.append((name, statistics.median(t_old), statistics.median(t_new)))
    return rows


# ---------------------------------------------------------------------- gsplat comparison


def compare_gsplat(repeats: int) -> dict:
    """backend='cpu' vs backend='gsplat' on a 256x256 scene of 10k Gaussians (CUDA only)."""
    if not torch.cuda.is_available():
        return {"skipped": "CUDA is not available"}
    from gush3r.render.gsplat_backend import gsplat_available

    if not gsplat_available():
        return {"skipped": "gsplat is not installed"}
    g, cam = random_scene(10000, 256, seed=0)
    gc = Gaussians(*(getattr(g, f).cuda() for f in Gaussians.FIELDS))
    camc = cam.to("cuda")
    w = loss_weights(cam)

    def render_gs(gg: Gaussians, cc: Camera) -> tuple[Tensor, Tensor, Tensor]:
        out = rasterize(gg, cc, sh_degree=gg.sh_degree, backend="gsplat")
        return out.rgb, out.depth, out.alpha

    def grads(render: RenderFn, gg: Gaussians, cc: Camera, ww: Tensor
              ) -> tuple[tuple[Tensor, ...], list[Tensor]]:
        g2, leaves = with_grad_leaves(gg)
        rgb, depth, alpha = render(g2, cc)
        ((rgb * ww).sum() + depth.mean()).backward()
        return (rgb.detach(), depth.detach(), alpha.detach()), [x.grad for x in leaves]

    out_c, grad_c = grads(cpu_render, g, cam, w)
    out_g, grad_g = grads(render_gs, gc, camc, w.cuda())
    result: dict = {"image_max_abs_diff": {}, "grad_rel_diff": {}}
    for name, a, b in zip(("rgb", "depth", "alpha"), out_c, out_g, strict=True):
        result["image_max_abs_diff"][name] = float((a - b.cpu()).abs().max())
    for name, a, b in zip(Gaussians.FIELDS, grad_c, grad_g, strict=True):
        if a is None or b is None:  # a backend that does not reach this attribute
            result["grad_rel_diff"][name] = None
            continue
        b = b.cpu()
        result["grad_rel_diff"][name] = float((a - b).norm() / b.norm().clamp_min(1e-30))

    def cuda_timed(fn: Callable[[], object]) -> Callable[[], None]:
        def run() -> None:
            fn()
            torch.cuda.synchronize()
        return run

    gcg, leaves = with_grad_leaves(gc)
    wc = w.cuda()

    def gs_fwd() -> None:
        with torch.no_grad():
            render_gs(gc, camc)

    def gs_fwdbwd() -> None:
        for leaf in leaves:
            leaf.grad = None
        rgb, depth, _ = render_gs(gcg, camc)
        ((rgb * wc).sum() + depth.mean()).backward()

    result["timings_ms"] = {
        "cpu_fwd": time_forward(cpu_render, g, cam, repeats),
        "cpu_fwdbwd": time_forward_backward(cpu_render, g, cam, repeats),
        "gsplat_fwd": median_ms(cuda_timed(gs_fwd), repeats),
        "gsplat_fwdbwd": median_ms(cuda_timed(gs_fwdbwd), repeats),
    }
    result["device"] = torch.cuda.get_device_name(0)
    result["note"] = "gsplat clamps alpha at 0.999, the cpu backend at 0.99"
    return result


# ---------------------------------------------------------------------- output


def machine_info() -> dict:
    cpu = platform.processor() or "unknown"
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as fh:
            for line in fh:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT,
                                capture_output=True, text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        commit = ""
    return {
        "date": datetime.datetime.now().astimezone().isoformat(timespec="seconds"),
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "cpu_model": cpu,
        "logical_cpus": os.cpu_count(),
        "python": platform.python_version(),
        "platform": platform.platform(),
        "git_commit": commit,
    }


def _fmt(x: float | None, spec: str = ".1f") -> str:
    return "-" if x is None else format(x, spec)


HEADER = ("scene", "N", "size", "cpu fwd ms", "cpu f+b ms", "tt fwd ms", "tt f+b ms",
          "ref fwd ms", "x fwd", "x f+b", "pairs")


def format_table(rows: list[Row]) -> str:
    cells = [HEADER]
    for r in rows:
        tt_fb = _fmt(r.tiles_fwdbwd_ms) + ("*" if r.tiles_checkpointed else "")
        cells.append((r.scene, str(r.n), f"{r.width}x{r.height}", _fmt(r.cpu_fwd_ms),
                      _fmt(r.cpu_fwdbwd_ms), _fmt(r.tiles_fwd_ms), tt_fb,
                      _fmt(r.reference_fwd_ms), _fmt(r.speedup_fwd, ".1f"),
                      _fmt(r.speedup_fwdbwd, ".1f"), "-" if r.pairs is None else str(r.pairs)))
    widths = [max(len(c[i]) for c in cells) for i in range(len(HEADER))]
    lines = ["  ".join(c[i].rjust(widths[i]) for i in range(len(c))) for c in cells]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def write_json(path: Path, payload: dict) -> None:
    """Writes ``payload`` to ``path`` atomically (temp file in the same folder, then replace)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            json.dump(payload, fh, indent=2)
            fh.write("\n")
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", type=int, nargs="+", default=[256, 512],
                    help="square image sizes of the random scene (default: 256 512)")
    ap.add_argument("--counts", type=int, nargs="+", default=[10000, 100000, 1000000],
                    help="numbers of random Gaussians (default: 10000 100000 1000000)")
    ap.add_argument("--repeats", type=int, default=3, help="timed runs per number (median)")
    ap.add_argument("--json", type=Path, default=DEFAULT_JSON, help="where to write results")
    ap.add_argument("--quick", action="store_true",
                    help="counts 10000 100000, size 256, 2 repeats")
    ap.add_argument("--threads", type=int, default=None, help="torch.set_num_threads(N)")
    ap.add_argument("--no-garden", action="store_true", help="skip the garden scene")
    ap.add_argument("--small", type=int, nargs=2, default=[2000, 96], metavar=("N", "SIZE"),
                    help="one small random scene where the float64 reference fits too "
                         "(default 2000 Gaussians at 96x96; N=0 to skip)")
    ap.add_argument("--against", default=None, metavar="REV",
                    help="also time each stage of the extension as it was at git revision REV "
                         "against the current one, alternating in this process (on --stages' "
                         "scene)")
    ap.add_argument("--stages", default="1000000:512", metavar="N:SIZE",
                    help="time each stage of the cpu backend on this random scene "
                         "(default 1000000:512; 'none' to skip)")
    args = ap.parse_args(argv)
    if args.quick:
        args.counts, args.sizes, args.repeats = [10000, 100000], [256], 2
        args.stages = "100000:256" if args.stages == "1000000:512" else args.stages
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    t_start = time.perf_counter()
    info = machine_info()
    print(f"torch {info['torch']}, {info['threads']} threads, {info['cpu_model']}")
    diffs = check_agreement()
    print("torch_tiles vs cpu (64x48, 1000 Gaussians), max abs diff: "
          + ", ".join(f"{k} {v:.1e}" for k, v in diffs.items()))

    rows: list[Row] = []
    if args.small[0] > 0:
        g, cam = random_scene(args.small[0], args.small[1], seed=0)
        rows.append(measure("small", g, cam, args.repeats))
        print(f"  done small N={args.small[0]} {args.small[1]}x{args.small[1]}", flush=True)
    for n in args.counts:
        for size in args.sizes:
            g, cam = random_scene(n, size, seed=0)
            rows.append(measure("random", g, cam, args.repeats))
            print(f"  done random N={n} {size}x{size}", flush=True)
    garden_note = "garden skipped: --no-garden"
    if not args.no_garden:
        scenes, garden_note = garden_scenes()
        print(garden_note)
        for label, g, cam in scenes:
            rows.append(measure(label, g, cam, args.repeats))
            print(f"  done {label} {cam.width}x{cam.height}", flush=True)

    print()
    print(format_table(rows))
    print("times: median of repeats after a warm-up; x = torch_tiles time / cpu time; "
          "tt = torch_tiles; * = its chunks checkpointed to keep autograd memory under 2 GB "
          "(recomputed in backward: about 1.5x the plain fwd+bwd time)")
    for r in rows:
        for note in r.notes:
            print(f"  {r.scene} N={r.n} {r.width}x{r.height}: {note}")

    stages: dict[str, float] = {}
    if args.stages != "none":
        n_st, size_st = (int(x) for x in args.stages.split(":"))
        stages = stage_times(n_st, size_st, args.repeats)
        print(f"\nstages of the cpu backend, random N={n_st} {size_st}x{size_st} (median ms):")
        for k, v in stages.items():
            print(f"  {k:30s} {v:8.1f}")

    against: list[tuple[str, float, float]] = []
    if args.against:
        spec = args.stages if args.stages != "none" else "1000000:512"
        n_ab, size_ab = (int(x) for x in spec.split(":"))
        against = compare_revision(args.against, n_ab, size_ab, args.repeats)
        print(f"\n{args.against} against now, random N={n_ab} {size_ab}x{size_ab} "
              "(median ms, calls alternating):")
        for k, a, b in against:
            print(f"  {k:22s} {a:8.1f} -> {b:8.1f}  ({a / b:.2f}x)")
        print(f"  {'sum':22s} {sum(r[1] for r in against):8.1f} -> "
              f"{sum(r[2] for r in against):8.1f}")

    gs = compare_gsplat(args.repeats)
    if "skipped" in gs:
        print(f"cpu vs gsplat comparison skipped: {gs['skipped']}")
    else:
        print(f"cpu vs gsplat (random 10k, 256x256, {gs['device']}; {gs['note']}):")
        print("  image max abs diff: " + ", ".join(
            f"{k} {v:.2e}" for k, v in gs["image_max_abs_diff"].items()))
        print("  grad relative diff: " + ", ".join(
            f"{k} {_fmt(v, '.2e')}" for k, v in gs["grad_rel_diff"].items()))
        print("  ms: " + ", ".join(f"{k} {v:.2f}" for k, v in gs["timings_ms"].items()))

    wall = time.perf_counter() - t_start
    payload = {
        "machine": info,
        "args": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
        "agreement_max_abs_diff": diffs,
        "garden": garden_note,
        "rows": [r.as_dict() for r in rows],
        "stages": {"scene": args.stages, "median_ms": stages},
        "against": {"revision": args.against,
                    "rows": [{"stage": k, "then_ms": a, "now_ms": b} for k, a, b in against]},
        "gsplat": gs,
        "wall_s": wall,
    }
    write_json(args.json, payload)
    print(f"wrote {args.json} ({wall:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())

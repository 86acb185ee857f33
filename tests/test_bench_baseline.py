"""The benchmark's plain-PyTorch baseline (benchmarks/torch_tiles.py) renders what the cpu
backend renders, and the benchmark's helpers (benchmarks/rasterize.py) behave."""

import importlib.util
import json
import sys
from pathlib import Path

import pytest
import torch

from gush3r import Gaussians
from gush3r.render import rasterize

BENCH = Path(__file__).resolve().parents[1] / "benchmarks"


def _load(name: str):
    if name in sys.modules:
        return sys.modules[name]
    if str(BENCH) not in sys.path:
        sys.path.insert(0, str(BENCH))
    spec = importlib.util.spec_from_file_location(name, BENCH / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


tt = _load("torch_tiles")
bench = _load("rasterize")


def test_agrees_with_cpu_backend():
    diffs = tt.check_agreement(n=1000, width=64, height=48, atol=1e-4)
    assert set(diffs) == {"rgb", "depth", "alpha"}
    assert all(v <= 1e-4 for v in diffs.values())


@pytest.mark.parametrize("checkpointed", [False, True])
def test_dense_scene_outputs_and_gradients_match_cpu(checkpointed):
    # large opaque splats so that pixels reach the transmittance stop
    g, cam = tt.agreement_scene(2500, 64, 48, seed=3)
    g = Gaussians(g.means, g.quats, g.scales * 2.0, g.opacities, g.sh)
    w = torch.rand(48, 64, 3, generator=torch.Generator().manual_seed(1))
    results = {}
    for which in ("tiles", "cpu"):
        gg, leaves = bench.with_grad_leaves(g)
        if which == "tiles":
            stats = {}
            budget = 0 if checkpointed else 1 << 40
            rgb, depth, alpha = tt.render_torch_tiles(gg, cam, 3, mem_budget_bytes=budget,
                                                      chunk_elements=1 << 16, stats=stats)
            assert stats["checkpointed"] is checkpointed
            assert stats["chunks"] > 1
        else:
            out = rasterize(gg, cam, sh_degree=3, backend="cpu")
            rgb, depth, alpha = out.rgb, out.depth, out.alpha
        ((rgb * w).sum() + depth.mean() + alpha.sum()).backward()
        results[which] = ((rgb.detach(), depth.detach(), alpha.detach()),
                          [x.grad for x in leaves])
    (img_t, grad_t), (img_c, grad_c) = results["tiles"], results["cpu"]
    assert float(1 - img_c[2].max()) < 2e-4  # the stop rule is exercised
    for a, b in zip(img_t, img_c, strict=True):
        assert (a - b).abs().max() <= 1e-4
    for name, a, b in zip(Gaussians.FIELDS, grad_t, grad_c, strict=True):
        assert float((a - b).norm() / b.norm()) < 1e-4, name


def test_binning_counts_pairs_per_touched_tile():
    # one Gaussian at (20, 20) with radius 5 touches tiles x, y in {0, 1}; one culled nowhere
    mean2d = torch.tensor([[20.0, 20.0], [100.0, 8.0]])
    radii = torch.tensor([[5, 5], [3, 3]])
    bins = tt.bin_tiles(mean2d, radii, torch.tensor([2.0, 1.0]), 64, 32)
    assert (bins.tiles_x, bins.tiles_y) == (4, 2)
    assert bins.tile_count.tolist() == [1, 1, 0, 0, 1, 1, 0, 0]
    order, chunks = tt.plan_chunks(bins.tile_count, chunk_elements=256)
    assert sorted(order.tolist()) == list(range(8))
    assert chunks[-1][2] == 0 and tt.padded_elements(chunks) == 4 * 256


def test_random_scene_is_in_the_frustum():
    g, cam = bench.random_scene(2000, 128, seed=1)
    assert g.num == 2000 and g.sh_degree == 3 and (cam.width, cam.height) == (128, 128)
    z = g.means[:, 2]
    assert z.min() >= 2.0 and z.max() <= 6.0
    assert (g.means[:, :2].abs() <= 0.6 * z[:, None] + 1e-6).all()
    assert torch.allclose(g.quats.norm(dim=1), torch.ones(2000), atol=1e-5)
    assert g.opacities.min() >= 0.05 and g.opacities.max() <= 0.95
    assert float(cam.K[0, 0]) == pytest.approx(0.9 * 128) and float(cam.K[0, 2]) == 64.0


def test_knn_mean_distance_on_a_grid():
    side = torch.arange(12, dtype=torch.float32)
    grid = torch.stack(torch.meshgrid(side, side, side, indexing="ij"), -1).reshape(-1, 3)
    exact = bench.knn_mean_distance(grid, subset=10_000)  # exact path: 1728 points
    inner = ((grid > 0) & (grid < 11)).all(1)
    assert torch.allclose(exact[inner], torch.ones(int(inner.sum())))
    approx = bench.knn_mean_distance(grid, subset=300, probes=300)  # subset + calibration
    assert float(approx[inner].median()) == pytest.approx(1.0, rel=0.15)


def test_table_and_atomic_json(tmp_path):
    row = bench.Row("random", 10, 32, 32, pairs=5, cpu_fwd_ms=1.0, cpu_fwdbwd_ms=2.0,
                    tiles_fwd_ms=10.0, tiles_fwdbwd_ms=30.0)
    text = bench.format_table([row])
    assert "32x32" in text and "10.0" in text and "15.0" in text and "-" in text
    path = tmp_path / "sub" / "r.json"
    bench.write_json(path, {"rows": [row.as_dict()]})
    data = json.loads(path.read_text())
    assert data["rows"][0]["speedup_fwdbwd"] == 15.0
    assert [p.name for p in path.parent.iterdir()] == ["r.json"]


def test_stage_times_name_every_stage():
    times = bench.stage_times(3000, 64, repeats=1)
    stages = ("value check", "project", "bin (sort)", "composite", "composite backward",
              "project backward", "forward (rasterize)", "forward+backward (rasterize)")
    assert all(times[k] > 0 for k in stages), times
    assert times["forward+backward (rasterize)"] > times["composite backward"]
    assert {"glue, forward", "glue, backward"} <= set(times)


def test_stream_timeline_helpers():
    """benchmarks/stream.py's long stream: the walk forth and back, the slope, the table."""
    st = _load("stream")
    assert [st.pingpong(i, 4) for i in range(9)] == [0, 1, 2, 3, 2, 1, 0, 1, 2]
    assert st.pingpong(5, 1) == 0
    y = [0.2 + 0.001 * i / 1000 for i in range(400)]  # 1 ms per 1000 frames
    assert abs(st.slope_ms_per_1000(y) - 1.0) < 1e-6
    frames = [{"total": 0.5, "prior": 0.1, "scene": 1000 + i, "rss_mb": 500.0}
              for i in range(300)]
    rows = st.summarise("now", {"frames": frames})
    assert rows[0].startswith("| now | prior | 100.0 | 100.0 | +0.0 %")
    assert rows[0].endswith("| 100.0 / 100.0 |")
    assert any("scene Gaussians | 1100 | 1299" in r for r in rows)

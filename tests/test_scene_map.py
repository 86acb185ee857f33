"""The voxel map's incremental merge, its undo journal, its memory bound and its culled export
([stream-speed]): each against a reference that folds every Gaussian at once."""

from __future__ import annotations

import math

import pytest
import torch

from gush3r import Camera, Gaussians
from gush3r.render import rasterize
from gush3r.stream import scene_map as sm
from gush3r.stream.scene_map import SceneMap, SceneMapConfig, voxel_keys


def _gaussians(n: int, gen: torch.Generator, *, span: int = 12, vs: float = 0.05,
               dtype=torch.float64, deg: int = 1) -> Gaussians:
    """Gaussians on a coarse lattice of ``span`` voxels a side (many share voxels), jittered
    inside them."""
    cell = torch.randint(-span // 2, span // 2, (n, 3), generator=gen).to(dtype)
    means = (cell + 0.05 + 0.9 * torch.rand(n, 3, generator=gen, dtype=dtype)) * vs
    q = torch.randn(n, 4, generator=gen, dtype=dtype)
    return Gaussians(means=means, quats=q / q.norm(dim=-1, keepdim=True),
                     scales=torch.rand(n, 3, generator=gen, dtype=dtype) * 0.02 + 0.001,
                     opacities=torch.rand(n, generator=gen, dtype=dtype) * 0.9 + 0.05,
                     sh=torch.randn(n, (deg + 1) ** 2, 3, generator=gen, dtype=dtype))


def _fold_all(batches, confs, vs: float) -> dict[int, dict]:
    """Eq. 5 frame by frame, one voxel at a time (float64, Python): a voxel's members are its
    running sums, then the frame's Gaussians in it; the best member is the first with the
    highest confidence, and every member's weighted quaternion is sign-aligned to it."""
    out: dict[int, dict] = {}
    for g, c in zip(batches, confs, strict=True):
        keys = voxel_keys(g.means.double(), vs).tolist()
        frame: dict[int, list[int]] = {}
        for i, k in enumerate(keys):
            frame.setdefault(k, []).append(i)
        for k, idx in frame.items():
            v = out.get(k)
            q = [g.quats[i].double() / g.quats[i].double().norm() for i in idx]
            members = [(float(c[i]), g.means[i].double(), q[j], float(c[i]) * q[j],
                        float(c[i]), float(c[i]) * g.scales[i].double().log(),
                        float(c[i]) * float(g.opacities[i]), float(c[i]) * g.sh[i].double())
                       for j, i in enumerate(idx)]
            if v is not None:
                members.insert(0, (v["best_conf"], v["center"], v["best_quat"], v["sum_quat"],
                                   v["weight"], v["sum_log_scale"], v["sum_opacity"],
                                   v["sum_sh"]))
            best = max(range(len(members)), key=lambda j: (members[j][0], -j))
            ref = members[best][2]
            sq = sum(m[3] * (-1.0 if float(m[3] @ ref) < 0 else 1.0) for m in members)
            out[k] = {"best_conf": members[best][0], "center": members[best][1],
                      "best_quat": ref, "sum_quat": sq,
                      "weight": sum(m[4] for m in members),
                      "sum_log_scale": sum(m[5] for m in members),
                      "sum_opacity": sum(m[6] for m in members),
                      "sum_sh": sum(m[7] for m in members)}
    for v in out.values():
        w = v["weight"]
        v.update(quat=v["sum_quat"] / v["sum_quat"].norm(), scale=torch.exp(
            v["sum_log_scale"] / w), opacity=v["sum_opacity"] / w, sh=v["sum_sh"] / w)
    return out


@pytest.fixture
def small_tail(monkeypatch):
    """A tail of at most 64 rows (or as many as the main block): the streams below sort
    it into the main block many times."""
    monkeypatch.setattr(sm, "_MIN_TAIL", 64)


def test_incremental_merge_equals_folding_everything_at_once(small_tail):
    gen = torch.Generator().manual_seed(11)
    vs = 0.05
    m = SceneMap(SceneMapConfig(vs), sh_degree=1, dtype=torch.float64)
    batches, confs = [], []
    compactions = 0
    for f in range(40):
        g = _gaussians(int(torch.randint(1, 400, (1,), generator=gen)), gen, vs=vs,
                       span=6 + f)  # the map grows: new voxels every frame, and revisits
        c = torch.randint(1, 4, (g.num,), generator=gen).double()  # many ties of confidence
        tail = m.tail
        m.merge(g, c)
        compactions += m.tail < tail
        # the tail's index: runs halving in size, O(log T) of them
        sizes = [k.numel() for k, _ in m._runs]
        assert sum(sizes) == m.tail and len(sizes) <= math.log2(max(m.tail, 1)) + 1
        assert all(a >= 2 * b for a, b in zip(sizes, sizes[1:], strict=False))
        batches.append(g)
        confs.append(c)
    assert compactions >= 3  # the tail was sorted into the main block along the way
    ref = _fold_all(batches, confs, vs)
    out = m.gaussians()
    keys = m.keys
    assert keys.tolist() == sorted(ref) and out.num == len(m) == len(ref)
    torch.testing.assert_close(m.weight, torch.tensor([ref[k]["weight"] for k in sorted(ref)],
                                                      dtype=torch.float64),
                               rtol=1e-12, atol=1e-12)
    for name, field in (("center", "means"), ("quat", "quats"), ("scale", "scales"),
                        ("sh", "sh")):
        want = torch.stack([ref[k][name] for k in sorted(ref)])
        if name == "center":  # the earliest of the highest-confidence members, exactly
            assert torch.equal(getattr(out, field), want)
        else:
            torch.testing.assert_close(getattr(out, field), want, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(out.opacities, torch.tensor([ref[k]["opacity"]
                                                            for k in sorted(ref)],
                                                           dtype=torch.float64))
    assert bool(m.confirmed.any()) and not bool(m.confirmed.all())


def test_float32_stream_is_the_one_shot_fold_to_rounding(small_tail):
    """float32, the stream's dtype: the same map as float64 to float32 rounding."""
    gen = torch.Generator().manual_seed(12)
    a = SceneMap(SceneMapConfig(0.05), sh_degree=1)
    b = SceneMap(SceneMapConfig(0.05), sh_degree=1, dtype=torch.float64)
    for f in range(25):
        g = _gaussians(300, gen, span=8 + f)
        c = torch.rand(g.num, generator=gen, dtype=torch.float64) * 3 + 1
        a.merge(g.to(dtype=torch.float32), c.float())
        b.merge(g, c)
    ga, gb = a.gaussians(), b.gaussians()
    assert torch.equal(a.keys, b.keys)
    for f in ("means", "quats", "scales", "opacities", "sh"):
        torch.testing.assert_close(getattr(ga, f).double(), getattr(gb, f),
                                   rtol=2e-5, atol=2e-5)


def test_restore_undoes_merges_in_place_growth_and_compaction(small_tail):
    gen = torch.Generator().manual_seed(13)
    m = SceneMap(SceneMapConfig(0.05, unconfirmed_after=2, max_voxels=900), sh_degree=1,
                 dtype=torch.float64)
    for f in range(6):
        m.merge(_gaussians(300, gen, span=8 + 2 * f), torch.rand(300, generator=gen,
                                                                  dtype=torch.float64) + 1)
    before = m.state_dict()
    evicted, merges = dict(m.evicted), m.merges
    snap = m.snapshot()
    for f in range(4):  # in-place updates, new rows, evictions and sorts of the tail
        m.merge(_gaussians(500, gen, span=14 + 3 * f), torch.rand(500, generator=gen,
                                                                   dtype=torch.float64) + 1)
    assert m.evicted != evicted
    m.restore(snap)
    after = m.state_dict()
    assert after.keys() == before.keys()
    for k in before:
        assert torch.equal(after[k], before[k]), k
    assert m.merges == merges and m.evicted == evicted
    # and the restored map goes on as the untouched one would
    twin = SceneMap.from_state_dict(before)
    g = _gaussians(400, gen, span=10)
    c = torch.rand(400, generator=gen, dtype=torch.float64) + 1
    m.merge(g, c)
    twin.merge(g, c)
    assert torch.equal(m.weight, twin.weight) and torch.equal(m.center, twin.center)
    with pytest.raises(RuntimeError, match="latest snapshot"):
        m.restore(snap) if m.snapshot() is not snap else None


def test_unconfirmed_voxels_are_dropped_after_k_merges():
    vs = 1.0
    m = SceneMap(SceneMapConfig(vs, unconfirmed_after=2), sh_degree=0, dtype=torch.float64)

    def at(*cells):
        p = torch.tensor(cells, dtype=torch.float64) + 0.5
        n = len(cells)
        return Gaussians(means=p, quats=torch.tensor([[1.0, 0, 0, 0]]).double().expand(n, 4),
                         scales=torch.full((n, 3), 0.1).double(),
                         opacities=torch.full((n,), 0.5).double(),
                         sh=torch.zeros(n, 1, 3).double()), torch.ones(n).double()

    m.merge(*at((0, 0, 0), (1, 0, 0)))      # merge 0 creates A and B
    m.merge(*at((0, 0, 0)))                 # merge 1 confirms A
    assert len(m) == 2
    m.merge(*at((5, 5, 5)))                 # merge 2: B is 2 merges old, unconfirmed: dropped
    assert len(m) == 2 and m.evicted == {"unconfirmed": 1, "cap": 0}
    assert sorted(m.gaussians().means[:, 0].tolist()) == [0.5, 5.5]
    m.merge(*at((1, 0, 0)))                 # B again: a new voxel, its old sums forgotten
    assert m.weight.tolist() == [2.0, 1.0, 1.0]
    m.merge(*at((0, 0, 0)))
    m.merge(*at((0, 0, 0)))                 # C (merge 2) and B (merge 3) go
    assert len(m) == 1 and m.evicted["unconfirmed"] == 3
    assert m.weight.tolist() == [4.0]


def test_the_cap_drops_the_lowest_weights():
    gen = torch.Generator().manual_seed(14)
    m = SceneMap(SceneMapConfig(0.05, max_voxels=500, evict_to=0.8), sh_degree=0,
                 dtype=torch.float64)
    weights = []
    for _ in range(8):
        g = _gaussians(200, gen, span=40, deg=0)
        c = torch.rand(200, generator=gen, dtype=torch.float64) * 5 + 0.1
        m.merge(g, c)
        assert len(m) <= 500
        weights.append(m.weight)
    assert m.evicted["cap"] > 0
    # what was dropped weighed no more than what was kept when it was dropped
    keep = SceneMap(SceneMapConfig(0.05, max_voxels=500, evict_to=0.8), sh_degree=0,
                    dtype=torch.float64)
    gen = torch.Generator().manual_seed(14)
    for _ in range(8):
        g = _gaussians(200, gen, span=40, deg=0)
        c = torch.rand(200, generator=gen, dtype=torch.float64) * 5 + 0.1
        before = {k: w for k, w in zip(keep.keys.tolist(), keep.weight.tolist(), strict=True)}
        n_before = len(keep)
        keep.merge(g, c)
        if keep.evicted["cap"] and n_before + 200 > 500:
            after = set(keep.keys.tolist())
            gone = [w for k, w in before.items() if k not in after]
            stay = [w for k, w in before.items() if k in after]
            if gone and stay:
                assert max(gone) <= max(stay)
    with pytest.raises(ValueError, match="max_voxels"):
        SceneMapConfig(0.01, max_voxels=-1)
    with pytest.raises(ValueError, match="unconfirmed_after"):
        SceneMapConfig(0.01, unconfirmed_after=-2)


def test_state_dict_round_trip_and_an_earlier_versions_map(tmp_path):
    from safetensors.torch import load_file, save

    gen = torch.Generator().manual_seed(15)
    m = SceneMap(SceneMapConfig(0.05, unconfirmed_after=3, max_voxels=10_000), sh_degree=1)
    for _ in range(5):
        m.merge(_gaussians(300, gen, dtype=torch.float32), torch.rand(300) + 1)
    (tmp_path / "m.safetensors").write_bytes(save({k: v.contiguous()
                                                   for k, v in m.state_dict().items()}))
    back = SceneMap.from_state_dict(load_file(tmp_path / "m.safetensors"))
    assert back.config == m.config and back.merges == m.merges == 5
    for k in ("keys", "center", "weight", "sum_sh", "born", "confirmed"):
        assert torch.equal(getattr(back, k), getattr(m, k)), k
    old = {k: v for k, v in m.state_dict().items()
           if k in ("keys", "center", "best_conf", "best_quat", "weight", "sum_quat",
                    "sum_log_scale", "sum_opacity", "sum_sh", "voxel_size", "min_weight")}
    earlier = SceneMap.from_state_dict(old)  # a map saved before [stream-speed]
    assert bool(earlier.confirmed.all()) and earlier.config.unconfirmed_after == 0
    torch.testing.assert_close(earlier.gaussians().sh, m.gaussians().sh, rtol=0, atol=0)


def test_culled_export_renders_the_same_image():
    """Gaussians all around the camera (behind it, across the image's edges, large ones near
    it): the culled export draws exactly the image of the whole map, with fewer Gaussians."""
    gen = torch.Generator().manual_seed(16)
    n = 6000
    m = SceneMap(SceneMapConfig(0.02), sh_degree=1)
    means = (torch.rand(n, 3, generator=gen) - 0.5) * torch.tensor([8.0, 6.0, 8.0])
    q = torch.randn(n, 4, generator=gen)
    scales = torch.exp(torch.randn(n, 3, generator=gen) * 0.8 - 3.5)
    scales[:50] = 0.4  # a few large ones
    g = Gaussians(means=means, quats=q / q.norm(dim=-1, keepdim=True), scales=scales,
                  opacities=torch.rand(n, generator=gen) * 0.9 + 0.05,
                  sh=torch.randn(n, 4, 3, generator=gen) * 0.5)
    m.merge(g, torch.rand(n, generator=gen) + 1)
    for yaw in (0.0, 1.1, 2.5):
        c, s = torch.cos(torch.tensor(yaw)), torch.sin(torch.tensor(yaw))
        c2w = torch.eye(4, dtype=torch.float64)
        c2w[:3, :3] = torch.tensor([[c, 0, s], [0, 1, 0], [-s, 0, c]], dtype=torch.float64)
        c2w[:3, 3] = torch.tensor([0.3, -0.2, -0.5], dtype=torch.float64)
        K = torch.tensor([[70.0, 0, 41.0], [0, 75.0, 29.0], [0, 0, 1]], dtype=torch.float64)
        cam = Camera(K, c2w, 80, 60)
        full, culled = m.gaussians(), m.gaussians_in_view(cam)
        assert 0 < culled.num < 0.7 * full.num
        a = rasterize(full, cam, sh_degree=1, backend="cpu")
        b = rasterize(culled, cam, sh_degree=1, backend="cpu")
        assert torch.equal(a.rgb, b.rgb) and torch.equal(a.alpha, b.alpha)
        assert torch.equal(a.depth, b.depth)

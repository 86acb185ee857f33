"""Each kernel of the C++ rasterizer on its own against a pure-torch float64 twin built from
the stages of :mod:`gush3r.render.reference`: projection (forward and backward), binning
with the depth sort, and compositing (forward and backward). tests/test_render.py checks
the whole pipeline; here a wrong kernel is named by the test that fails."""

from __future__ import annotations

import math

import pytest
import torch
from render_scenes import random_scene, rotated_camera

from gush3r.render import reference as ref
from gush3r.render._extension import load_extension
from gush3r.render.settings import DEFAULT_SETTINGS, TILE_SIZE, RasterConfig

F64 = torch.float64


@pytest.fixture(scope="module")
def ext():
    return load_extension()


# ----------------------------------------------------------------------------- projection

def project_twin(means, quats, scales, opacities, sh, viewmat, K, width, height, sh_degree,
                 settings):
    """float64 twin of ext.project_forward: means2d (N,2), conics (N,3) as (a, b, c) of
    [[a, b], [b, c]], depths (N,), radii (N,2) long (0 where culled), colors (N,3) and
    valid (N,) bool. Differentiable w.r.t. means, quats, scales and sh."""
    mean2d, conic, depth, radii, valid = ref.project_reference(
        means, quats, scales, opacities, viewmat, K, width, height, settings)
    conics = torch.stack([conic[:, 0, 0], conic[:, 0, 1], conic[:, 1, 1]], -1)
    colors = ref.sh_colors(means, sh, viewmat, sh_degree)
    return mean2d, conics, depth, radii * valid[:, None], colors, valid


@torch.no_grad()
def projection_knife_edges(means, opacities, viewmat, mean2d, conics, depth, width, height,
                           settings):
    """(N,) bool: Gaussians whose culling or integer radii a float32 kernel may decide the
    other way: depth within rounding of near_plane, opacity of alpha_min, a radius within
    1e-4 of a whole pixel, a box side within rounding of the image border, a determinant
    within 1e-5 relative of 0."""
    a, b, c = conics.unbind(-1)
    adj = torch.stack([c, -b, a], -1)  # the 2D covariance up to a positive factor
    rel_det = (adj[:, 0] * adj[:, 2] - adj[:, 1] ** 2) / (adj[:, 0] * adj[:, 2])
    t = means @ viewmat[:3, :3].T + viewmat[:3, 3]
    edge = (depth - settings.near_plane).abs() <= 1e-5 * (1 + t.norm(dim=-1))
    edge |= (opacities - settings.alpha_min).abs() <= 1e-6
    # the twin's conics are inverses only where depth, opacity and determinant pass
    pre = (depth >= settings.near_plane) & (depth <= settings.far_plane)
    pre &= opacities >= settings.alpha_min
    edge |= pre & ~(rel_det.abs() > 1e-5)
    pre &= rel_det > 1e-5
    cov = adj / (a * c - b * b)[:, None]  # (xx, xy, yy)
    op = opacities.clamp_min(settings.alpha_min)
    extend = torch.sqrt(2 * torch.log(op / settings.alpha_min)).clamp(max=3.33)
    exact = extend[:, None] * torch.stack([cov[:, 0], cov[:, 2]], -1).clamp_min(0).sqrt()
    edge |= pre & ((exact - exact.round()).abs() <= 1e-4 * exact.clamp_min(1)).any(-1)
    r = torch.ceil(exact)
    tol = 1e-5 * (1 + mean2d.abs())
    for side in (mean2d - r, mean2d + r):
        near = ((side.abs() <= tol) | ((side[:, 0] - width).abs() <= tol[:, 0])[:, None]
                | ((side[:, 1] - height).abs() <= tol[:, 1])[:, None]).any(-1)
        edge |= pre & near
    return edge


def edge_case_scene(cam, seed: int, sh_degree: int):
    """random_scene's 300 Gaussians plus placed ones (in the camera frame): behind the camera,
    at its centre, just beyond and before the near plane, far outside the image, outside but
    reaching in, point-like (2D covariance = the dilation alone), needle-like (rank 1) and
    below alpha_min. Returns means, quats, scales, opacities, sh (float32) and the index of
    the first placed Gaussian."""
    g = random_scene(300, seed, sh_degree, world_c2w=cam.c2w)
    placed = torch.tensor([[0.0, 0.0, -1.0], [0.0, 0.0, 0.0], [0.001, 0.0, 0.02],
                           [0.0, 0.001, 0.005], [30.0, 2.0, 3.0], [1.9, 0.1, 2.0],
                           [0.1, -0.05, 2.0], [-0.1, 0.1, 2.5], [0.0, 0.0, 2.0]])
    n = placed.shape[0]
    scales = torch.tensor([[0.1] * 3, [0.1] * 3, [1e-3] * 3, [1e-3] * 3, [0.1] * 3,
                           [0.9, 0.3, 0.5], [1e-8] * 3, [0.5, 1e-9, 1e-9], [0.2] * 3])
    opac = torch.tensor([0.8, 0.8, 0.8, 0.8, 0.8, 0.8, 0.8, 0.8, 0.003])
    gen = torch.Generator().manual_seed(seed)
    quats = torch.nn.functional.normalize(torch.randn(n, 4, generator=gen), dim=-1)
    sh = torch.randn(n, g.sh.shape[1], 3, generator=gen) * 0.3
    R, t = cam.c2w[:3, :3].float(), cam.c2w[:3, 3].float()
    return (torch.cat([g.means, placed @ R.T + t]), torch.cat([g.quats, quats]),
            torch.cat([g.scales, scales]), torch.cat([g.opacities, opac]),
            torch.cat([g.sh, sh]), 300)


PROJECTION_CASES = [(0, 0, DEFAULT_SETTINGS), (1, 3, DEFAULT_SETTINGS),
                    (2, 1, RasterConfig(eps2d=0.0, near_plane=0.5, alpha_min=0.02))]


def _projected(ext, seed: int, sh_degree: int, settings: RasterConfig, W: int = 53, H: int = 41):
    """The edge-case scene of ``seed`` (its inputs, the index of its first placed Gaussian,
    the view and intrinsics) and the kernel's projection of it."""
    cam = rotated_camera(W, H, seed)
    means, quats, scales, opac, sh, first = edge_case_scene(cam, seed, sh_degree)
    view, K = cam.viewmat.float(), cam.K.float()
    out = ext.project_forward(means, quats, scales, opac, sh, view, K, W, H, sh_degree,
                              settings.eps2d, settings.near_plane, settings.far_plane,
                              settings.alpha_min)
    return (means, quats, scales, opac, sh), first, view, K, out


@pytest.mark.parametrize("seed,sh_degree,settings", PROJECTION_CASES)
def test_projection_forward_matches_twin(ext, seed, sh_degree, settings):
    W, H = 53, 41
    (means, quats, scales, opac, sh), first, view, K, (m2, con, dep, rad, col) = _projected(
        ext, seed, sh_degree, settings, W, H)
    d64 = [x.double() for x in (means, quats, scales, opac, sh, view, K)]
    tm2, tcon, tdep, trad, tcol, valid = project_twin(*d64, W, H, sh_degree, settings)
    knife = projection_knife_edges(d64[0], d64[3], d64[5], tm2, tcon, tdep, W, H, settings)
    assert knife.float().mean() <= 0.03, f"{int(knife.sum())} knife-edge Gaussians"
    drawn = (rad > 0).any(-1)
    same = ~knife
    assert torch.equal(drawn[same], valid[same]), "culling differs from the twin"
    assert 0.2 < valid.float().mean() < 0.95  # both kinds are tested
    for x in (m2, con, dep, col):
        assert (x[~drawn] == 0).all(), "a culled Gaussian has non-zero outputs"
    both = drawn & valid & same
    assert torch.equal(rad[both].long(), trad[both]), "integer radii differ"
    torch.testing.assert_close(m2[both].double(), tm2[both], rtol=2e-6, atol=1e-4)
    torch.testing.assert_close(dep[both].double(), tdep[both], rtol=1e-6, atol=0)
    torch.testing.assert_close(col[both].double(), tcol[both], rtol=0, atol=2e-6)
    # conics: float32 loses about cond = cov_xx cov_yy / det of the inverse's precision
    a, b, c = tcon[both].unbind(-1)
    cond = a * c / (a * c - b * b)
    err = (con[both].double() - tcon[both]).abs().amax(-1) / tcon[both].abs().amax(-1)
    assert (err <= 5e-6 * (10 + cond)).all(), f"conic error {(err / (10 + cond)).max():.3g}"
    # the placed Gaussians: behind, at the centre, before the near plane, far outside and
    # below alpha_min are culled; the others are drawn
    expect = torch.tensor([False, False, True, False, False, True, True, True, False])
    if settings.near_plane > 0.02:
        expect[2] = False
    placed = torch.ones(9, dtype=torch.bool)
    if settings.eps2d == 0:  # without the dilation the point and the needle are degenerate
        placed[6:8] = False
    assert torch.equal(valid[first:][placed], expect[placed])
    assert torch.equal(drawn[first:][placed], expect[placed])
    if settings.eps2d > 0:  # a point-like Gaussian is the dilation alone: conic = I / eps2d
        point = first + 6
        torch.testing.assert_close(con[point].double(),
                                   torch.tensor([1 / settings.eps2d, 0, 1 / settings.eps2d],
                                                dtype=F64), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("seed,sh_degree,settings", PROJECTION_CASES)
def test_projection_backward_matches_autograd_of_twin(ext, seed, sh_degree, settings):
    W, H = 53, 41
    (means, quats, scales, opac, sh), first, view, K, (_m2, _con, _dep, rad, _col) = \
        _projected(ext, seed, sh_degree, settings, W, H)
    n = means.shape[0]
    gen = torch.Generator().manual_seed(100 + seed)
    v_m2, v_con, v_dep, v_col = (torch.randn(n, k, generator=gen, dtype=F64).squeeze(-1)
                                 for k in (2, 3, 1, 3))
    v_con = v_con * 10.0  # conics are ~0.01-1 px^-2: a comparable share of the loss
    got = ext.project_backward(means, quats, scales, sh, view, K, W, H, sh_degree,
                               settings.eps2d, settings.near_plane, settings.far_plane, rad,
                               v_m2.float(), v_con.float(), v_dep.float(), v_col.float())
    leaves = [x.double().requires_grad_(True) for x in (means, quats, scales, sh)]
    tm2, tcon, tdep, _trad, tcol, valid = project_twin(
        leaves[0], leaves[1], leaves[2], opac.double(), leaves[3], view.double(), K.double(),
        W, H, sh_degree, settings)
    knife = projection_knife_edges(leaves[0].detach(), opac.double(), view.double(),
                                   tm2.detach(), tcon.detach(), tdep.detach(), W, H, settings)
    drawn = (rad > 0).any(-1)
    keep = valid & drawn & ~knife
    keep[first + 6:first + 8] = False  # point and needle: their shape gradients are noise
    keep = keep.double()
    loss = ((tm2 * v_m2).sum(-1) + (tcon * v_con).sum(-1) + tdep * v_dep
            + (tcol * v_col).sum(-1))
    (loss * keep).sum().backward()
    a, b, c = tcon.detach().unbind(-1)
    cond = (a * c / (a * c - b * b)).nan_to_num(1.0)
    rows = keep.bool()
    for name, g_kernel, leaf in zip(("means", "quats", "scales", "sh"), got, leaves, strict=True):
        assert (g_kernel[~drawn] == 0).all(), f"{name}: culled Gaussians got gradients"
        gk, gt = g_kernel[rows].double().flatten(1), leaf.grad[rows].flatten(1)
        scale = gt.norm(dim=-1)
        assert scale.median() > 0, f"{name}: zero reference gradients (degenerate scene)"
        # float32 loses about (10 + cond) ulps of a row; rows whose gradient is itself
        # rounding noise (a quaternion of an isotropic Gaussian) get a floor of the median
        err = (gk - gt).norm(dim=-1)
        tol = 3e-6 * (10 + cond[rows]) * scale + 1e-5 * scale.median()
        worst = (err / tol).max().item()
        assert worst <= 1, f"gradient of {name}: error {worst:.3g} x the tolerance"
    assert rows.sum() > 100


# ----------------------------------------------------------------------------- binning

def bin_twin(means2d, depths, radii, width, height):
    """Twin of ext.bin_gaussians: tile_offsets (T+1,), tile_list (M,) (Gaussian ids by tile,
    then depth, ties in id order), pair_src (M,) (each pair's slot in Gaussian-major order:
    a Gaussian's tiles row by row) and gauss_offsets (N+1,), all long. The boxes are computed
    in the dtype of means2d (the kernel: float32)."""
    tiles_x, tiles_y = math.ceil(width / TILE_SIZE), math.ceil(height / TILE_SIZE)
    visible = (radii > 0).any(-1)
    x0, x1, y0, y1 = (v.long() for v in ref.tile_rects(means2d, radii, width, height))
    counts = torch.where(visible, (x1 - x0) * (y1 - y0), torch.zeros_like(x0))
    goff = torch.cat([counts.new_zeros(1), counts.cumsum(0)])
    pairs = []  # (tile, rank in depth order, Gaussian, slot)
    for rank, g in enumerate(ref.depth_order(depths, counts > 0).tolist()):
        k = 0
        for ty in range(y0[g], y1[g]):
            for tx in range(x0[g], x1[g]):
                pairs.append((ty * tiles_x + tx, rank, g, int(goff[g]) + k))
                k += 1
    pairs.sort()
    p = torch.tensor(pairs, dtype=torch.long).reshape(-1, 4)
    toff = torch.searchsorted(p[:, 0].contiguous(), torch.arange(tiles_x * tiles_y + 1))
    return toff, p[:, 2], p[:, 3], goff


def random_binning_input(n: int, width: int, height: int, seed: int):
    """means2d (N,2) float32 in and around the image, depths (N,) float32 with many exact
    ties and negatives, radii (N,2) int32 with culled (0, 0), one-sided (0, r) and boxes
    larger than the image."""
    gen = torch.Generator().manual_seed(seed)
    m2 = torch.rand(n, 2, generator=gen) * torch.tensor([width + 80.0, height + 80.0]) - 40
    m2[: n // 10] = torch.randint(-2, 5, (n // 10, 2), generator=gen).float() * TILE_SIZE
    depths = torch.randn(n, generator=gen) * 3
    tied = torch.rand(n, generator=gen) < 0.4
    depths = torch.where(tied, torch.randint(0, 4, (n,), generator=gen).float() * 0.5, depths)
    radii = torch.randint(0, 30, (n, 2), generator=gen, dtype=torch.int32)
    kind = torch.randint(0, 10, (n,), generator=gen)
    radii[kind == 0] = 0
    radii[kind == 1, 0] = 0
    radii[kind == 2] = 200
    return m2, depths, radii


@pytest.mark.parametrize("size,seed", [((53, 37), 0), ((16, 16), 1), ((100, 7), 2)])
def test_binning_and_depth_sort_match_twin(ext, size, seed):
    W, H = size
    m2, depths, radii = random_binning_input(300, W, H, seed)
    got = ext.bin_gaussians(m2, depths, radii, W, H)
    want = bin_twin(m2, depths, radii, W, H)
    names = ("tile_offsets", "tile_list", "pair_src", "gauss_offsets")
    for name, g, w in zip(names, got, want, strict=True):
        assert g.dtype == torch.int32
        assert torch.equal(g.long(), w), f"{name} differs from the twin"
    assert want[1].numel() > 60
    assert len(set(want[1].tolist())) > 60  # many Gaussians, some in several tiles


def test_binning_of_projected_gaussians_matches_twin(ext):
    W, H = 61, 45
    cam = rotated_camera(W, H, 4)
    g = random_scene(400, 4, 0, world_c2w=cam.c2w)
    s = DEFAULT_SETTINGS
    m2, _con, dep, rad, _col = ext.project_forward(
        g.means, g.quats, g.scales, g.opacities, g.sh, cam.viewmat, cam.K, W, H, 0, s.eps2d,
        s.near_plane, s.far_plane, s.alpha_min)
    got = ext.bin_gaussians(m2, dep, rad, W, H)
    for g_, w in zip(got, bin_twin(m2, dep, rad, W, H), strict=True):
        assert torch.equal(g_.long(), w)


def test_depth_ties_keep_id_order(ext):
    """Five Gaussians over tile 0: equal depths keep id order, distinct ones sort by depth."""
    m2 = torch.full((5, 2), 8.0)
    radii = torch.full((5, 2), 3, dtype=torch.int32)
    toff, tlist, _, _ = ext.bin_gaussians(m2, torch.zeros(5), radii, 32, 16)
    assert tlist.tolist() == [0, 1, 2, 3, 4] and toff.tolist() == [0, 5, 5]
    _, tlist, _, _ = ext.bin_gaussians(m2, torch.tensor([2.0, 1.0, 2.0, -1.0, 1.0]), radii,
                                       32, 16)
    assert tlist.tolist() == [3, 1, 4, 0, 2]


# ----------------------------------------------------------------------------- compositing

def composite_twin(means2d, conics, opacities, feats, tile_offsets, tile_list, width, height,
                   settings):
    """Twin of ext.rasterize_forward given the kernel's tile lists, in the inputs' dtype:
    every pixel of a tile against every Gaussian of its list (no screen boxes). Returns
    out (H,W,F), T_final (H,W), last (H,W) long (index in the tile's list of the last
    contributor, -1 if none) and knife (H,W) bool (pixels with a threshold decision within
    1e-4 relative, see reference.threshold_pixels). Differentiable w.r.t. the float inputs."""
    dt = means2d.dtype
    tiles_x = math.ceil(width / TILE_SIZE)
    pix = ref.pixel_centres(width, height, dt)
    ptile = (pix[:, 1] // TILE_SIZE) * tiles_x + pix[:, 0] // TILE_SIZE
    a, b, c = conics.unbind(-1)
    conic22 = torch.stack([a, b, b, c], -1).reshape(-1, 2, 2)
    idx, outs, trans, lasts, knives = [], [], [], [], []
    for t in range(tile_offsets.numel() - 1):
        ids = tile_list[tile_offsets[t]:tile_offsets[t + 1]].long()
        p = (ptile == t).nonzero().squeeze(-1)
        if ids.numel() == 0 or p.numel() == 0:
            continue
        sigma, alpha = ref.splat_alphas(means2d[ids], conic22[ids], opacities[ids], pix[p],
                                        settings)
        reach = (sigma >= 0).detach()
        ok = reach & (alpha.detach() >= settings.alpha_min)
        taken, wgt = ref.composite(alpha, ok, settings)
        pos = torch.arange(ids.numel()).expand_as(ok)
        idx.append(p)
        outs.append(wgt @ feats[ids])
        trans.append(torch.prod(1 - taken, 1))
        lasts.append(torch.where(taken.detach() > 0, pos, -1).amax(1))
        knives.append(ref.threshold_pixels(alpha.detach(), reach, ok, settings, rel=1e-4))
    P, F = height * width, feats.shape[1]
    if not idx:
        return (feats.new_zeros(height, width, F), feats.new_ones(height, width),
                torch.full((height, width), -1), torch.zeros(height, width, dtype=torch.bool))
    idx = torch.cat(idx)
    out = feats.new_zeros(P, F).index_copy(0, idx, torch.cat(outs))
    T = feats.new_ones(P).index_copy(0, idx, torch.cat(trans))
    last = torch.full((P,), -1).index_copy(0, idx, torch.cat(lasts))
    knife = torch.zeros(P, dtype=torch.bool).index_copy(0, idx, torch.cat(knives))
    return (out.reshape(height, width, F), T.reshape(height, width),
            last.reshape(height, width), knife.reshape(height, width))


def random_splats(n: int, width: int, height: int, F: int, seed: int, settings):
    """Projected 2D Gaussians as the kernels take them (float32): means2d (N,2) in and around
    the image (dense on the left), conics (N,3) of dilated covariances (round, elongated,
    thin and large ones), opacities (N,) (some clamped to alpha_max at a pixel centre, some
    just above alpha_min), feats (N,F), depths (N,) with ties, radii (N,2) int32 from
    reference.screen_radii."""
    gen = torch.Generator().manual_seed(seed)
    m2 = torch.rand(n, 2, generator=gen, dtype=F64)
    m2[:, 0] = m2[:, 0] ** 2  # dense (opaque) on the left, sparse on the right
    m2 = m2 * torch.tensor([width + 16.0, height + 16.0], dtype=F64) - 8
    theta = torch.rand(n, generator=gen, dtype=F64) * math.pi
    std = torch.exp(torch.randn(n, 2, generator=gen, dtype=F64) * 0.5) * 1.2
    kind = torch.randint(0, 10, (n,), generator=gen)
    std[kind == 0, 1] = 0.05  # thin: the dilation dominates one axis
    std[kind == 1] *= 5  # large
    cs, sn = torch.cos(theta), torch.sin(theta)
    R = torch.stack([cs, -sn, sn, cs], -1).reshape(n, 2, 2)
    cov = R @ torch.diag_embed(std ** 2) @ R.transpose(1, 2)
    cov = cov + settings.eps2d * torch.eye(2, dtype=F64)
    inv = torch.linalg.inv(cov)
    conics = torch.stack([inv[:, 0, 0], inv[:, 0, 1], inv[:, 1, 1]], -1)
    opac = torch.rand(n, generator=gen, dtype=F64) * 0.75 + 0.1
    opac[kind == 2] = 0.9995  # centred on a pixel: clamped to alpha_max there
    m2[kind == 2] = m2[kind == 2].floor() + 0.5
    opac[kind == 3] = settings.alpha_min * 1.5
    radii = ref.screen_radii(cov, opac, settings).to(torch.int32)
    depths = torch.rand(n, generator=gen) * 4 + 1
    depths[kind == 4] = 2.0
    feats = torch.randn(n, F, generator=gen) * 0.5 + 0.5
    return m2.float(), conics.float(), opac.float(), feats, depths, radii


COMPOSITE_CASES = [(3, 0, DEFAULT_SETTINGS), (1, 1, DEFAULT_SETTINGS), (4, 2, DEFAULT_SETTINGS),
                   (2, 3, RasterConfig(alpha_min=0.02, alpha_max=0.9, transmittance_min=0.05)),
                   (3, 4, RasterConfig(alpha_min=1e-3))]  # 1e-3: capped radii, whole tiles


def kernel_composite(ext, splats, W, H, settings):
    m2, con, op, feats, depths, radii = splats
    toff, tlist, psrc, goff = ext.bin_gaussians(m2, depths, radii, W, H)
    out, T, last = ext.rasterize_forward(m2, con, op, feats, radii, toff, tlist, W, H,
                                         settings.alpha_min, settings.alpha_max,
                                         settings.transmittance_min)
    return (toff, tlist, psrc, goff), (out, T, last)


@pytest.mark.parametrize("F,seed,settings", COMPOSITE_CASES)
def test_compositing_forward_matches_twin(ext, F, seed, settings):
    W, H = 45, 35
    splats = random_splats(300, W, H, F, seed, settings)
    (toff, tlist, _, _), (out, T, last) = kernel_composite(ext, splats, W, H, settings)
    m2, con, op, feats = (x.double() for x in splats[:4])
    t_out, t_T, t_last, knife = composite_twin(m2, con, op, feats, toff, tlist, W, H, settings)
    assert knife.float().mean() <= 0.02, f"{knife.float().mean():.1%} knife-edge pixels"
    keep = ~knife
    assert torch.equal(last.long()[keep], t_last[keep]), "last contributors differ"
    torch.testing.assert_close(out.double()[keep], t_out[keep], rtol=0, atol=2e-5)
    torch.testing.assert_close(T.double()[keep], t_T[keep], rtol=1e-4, atol=1e-7)
    stopped = t_T < settings.transmittance_min / (1 - settings.alpha_max) - 1e-12
    length = (toff[1:] - toff[:-1]).long()
    tiles_x = math.ceil(W / TILE_SIZE)
    ys, xs = torch.meshgrid(torch.arange(H), torch.arange(W), indexing="ij")
    list_len = length[(ys // TILE_SIZE) * tiles_x + xs // TILE_SIZE]
    early = keep & (t_last < list_len - 1) & stopped
    assert early.sum() > 10, "no pixel reached the early stop: the scene tests too little"
    assert (keep & (t_T > 0.5)).sum() > 10, "every pixel is opaque: the scene tests too little"


@pytest.mark.parametrize("F,seed,settings", COMPOSITE_CASES)
def test_compositing_backward_matches_autograd_of_twin(ext, F, seed, settings):
    W, H = 45, 35
    splats = random_splats(300, W, H, F, seed, settings)
    (toff, tlist, psrc, goff), (out, T, last) = kernel_composite(ext, splats, W, H, settings)
    m2, con, op, feats, _, radii = splats
    leaves = [x.double().requires_grad_(True) for x in (m2, con, op, feats)]
    t_out, t_T, _t_last, knife = composite_twin(*leaves, toff, tlist, W, H, settings)
    gen = torch.Generator().manual_seed(200 + seed)
    keep = (~knife).double()
    g_out = torch.randn(H, W, F, generator=gen, dtype=F64) * keep[..., None]
    g_alpha = torch.randn(H, W, generator=gen, dtype=F64) * keep
    ((t_out * g_out).sum() + ((1 - t_T) * g_alpha).sum()).backward()
    got = ext.rasterize_backward(m2, con, op, feats, radii, toff, tlist, psrc, goff, T, last,
                                 g_out.float(), g_alpha.float(), W, H, settings.alpha_min,
                                 settings.alpha_max)
    names = ("means2d", "conics", "opacities", "colours")
    for name, g_kernel, leaf in zip(names, got, leaves, strict=True):
        want = leaf.grad
        scale = want.norm().item()
        assert scale > 0, f"reference gradient of {name} is zero: the scene is degenerate"
        rel = (g_kernel.double() - want).norm().item() / scale
        assert rel <= 1e-4, f"gradient of {name}: relative error {rel:.3g}"
        worst = ((g_kernel.double() - want).abs().max() / want.abs().max()).item()
        assert worst <= 1e-3, f"gradient of {name}: worst element error {worst:.3g}"

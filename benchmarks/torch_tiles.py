"""A plain vectorised-PyTorch tile rasterizer: the speed baseline of ``benchmarks/rasterize.py``.

This is not part of the package. It is what a careful PyTorch user would write without custom
kernels, with the same rules as every ``gush3r.render`` backend (gsplat classic mode, see
``gush3r/render/reference.py``):

1. projection in float32 torch (``project_reference``) and SH colours (``sh_basis``);
2. tile binning in torch: one (tile, Gaussian) pair per 16x16 tile that a Gaussian's screen
   box ``mean +- radius`` touches, built with ``repeat_interleave``/``arange`` and ordered by
   one ``torch.sort`` of the key ``tile * N + depth rank``;
3. compositing per chunk of tiles with padded ``(tiles, 256 pixels, K)`` tensors (K the largest
   pair count in the chunk; tiles are grouped by pair count to keep padding small): alpha,
   the early-stop rule through ``cumprod``/``cumsum``, transmittance, weights, and a batched
   matrix product for colour and depth.

Python loops run only over chunks of tiles, never over pixels or Gaussians. Everything is
differentiable through torch autograd. Under autograd the activations of every chunk are kept
for the backward pass; when they would exceed ``mem_budget_bytes`` each chunk is wrapped in
``torch.utils.checkpoint`` (recomputed during backward), so memory stays bounded.

Usage::

    rgb, depth, alpha = render_torch_tiles(gaussians, camera, sh_degree=3)
    check_agreement()   # raises if it disagrees with backend="cpu"
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor
from torch.utils.checkpoint import checkpoint

from gush3r.camera import Camera
from gush3r.gaussians import Gaussians
from gush3r.render import rasterize
from gush3r.render.reference import project_reference
from gush3r.render.settings import DEFAULT_SETTINGS, TILE_SIZE, RasterConfig
from gush3r.sh import sh_basis

__all__ = [
    "BYTES_PER_ELEMENT_GRAD",
    "TileBins",
    "bin_tiles",
    "check_agreement",
    "needs_checkpoint",
    "padded_elements",
    "plan_chunks",
    "render_torch_tiles",
]

PIXELS_PER_TILE = TILE_SIZE * TILE_SIZE

BYTES_PER_ELEMENT_GRAD = 52
"""Approximate bytes autograd keeps per (tile pixel, pair) element until backward."""

DEFAULT_CHUNK_ELEMENTS = 1 << 20
"""Elements (tiles x 256 x K) per compositing chunk (small enough to stay in cache:
four times faster than 1 << 23 on a 2-core Xeon)."""

DEFAULT_MEM_BUDGET = 2 * 1024**3
"""Bytes autograd may keep across chunks before chunks are checkpointed instead."""


@dataclass
class TileBins:
    """The (tile, Gaussian) pairs of one camera, sorted by tile then depth.

    Attributes:
        gauss: ``(M,)`` long, index (into the compacted valid Gaussians) of each pair.
        tile_start: ``(T,)`` long, first pair of each tile.
        tile_count: ``(T,)`` long, number of pairs of each tile.
        tiles_x, tiles_y: tile grid.
    """

    gauss: Tensor
    tile_start: Tensor
    tile_count: Tensor
    tiles_x: int
    tiles_y: int

    @property
    def num_pairs(self) -> int:
        return int(self.gauss.numel())

    @property
    def num_tiles(self) -> int:
        return self.tiles_x * self.tiles_y


def bin_tiles(mean2d: Tensor, radii: Tensor, depth: Tensor, width: int, height: int) -> TileBins:
    """Bins valid Gaussians into 16x16 tiles.

    Args:
        mean2d: ``(Nv, 2)`` pixel positions (centres at +0.5) of the valid Gaussians.
        radii: ``(Nv, 2)`` long screen-box half sizes.
        depth: ``(Nv,)`` camera-space depths, the sort key within a tile (ties by index).
        width, height: image size.
    """
    with torch.no_grad():
        ts = TILE_SIZE
        tiles_x, tiles_y = math.ceil(width / ts), math.ceil(height / ts)
        n = mean2d.shape[0]
        m = mean2d.detach()
        r = radii.to(m.dtype)
        x0 = torch.floor((m[:, 0] - r[:, 0]) / ts).clamp(0, tiles_x).long()
        x1 = torch.ceil((m[:, 0] + r[:, 0]) / ts).clamp(0, tiles_x).long()
        y0 = torch.floor((m[:, 1] - r[:, 1]) / ts).clamp(0, tiles_y).long()
        y1 = torch.ceil((m[:, 1] + r[:, 1]) / ts).clamp(0, tiles_y).long()
        span_x = x1 - x0
        count = span_x * (y1 - y0)  # (Nv,)
        rank = torch.empty(n, dtype=torch.long)
        rank[torch.argsort(depth.detach(), stable=True)] = torch.arange(n)
        gid = torch.repeat_interleave(torch.arange(n), count)  # (M,)
        first = torch.cumsum(count, 0) - count  # first pair slot of each Gaussian
        local = torch.arange(gid.numel()) - first[gid]
        sx = span_x[gid]
        tile = (y0[gid] + local // sx) * tiles_x + x0[gid] + local % sx
        key = tile * max(n, 1) + rank[gid]
        order = torch.sort(key).indices
        tile_count = torch.bincount(tile, minlength=tiles_x * tiles_y)
        tile_start = torch.cumsum(tile_count, 0) - tile_count
        return TileBins(gid[order], tile_start, tile_count, tiles_x, tiles_y)


def plan_chunks(tile_count: Tensor, chunk_elements: int = DEFAULT_CHUNK_ELEMENTS
                ) -> tuple[Tensor, list[tuple[int, int, int]]]:
    """Groups tiles into compositing chunks.

    Tiles are ordered by decreasing pair count (so that a chunk's padding to its largest
    count is small) and cut greedily so that ``tiles * 256 * K <= chunk_elements`` (at least
    one tile per chunk).

    Returns:
        ``order`` ``(T,)`` long (tile ids in processing order) and a list of chunks
        ``(begin, end, K)``: positions ``[begin, end)`` in ``order``, padded pair count K.
    """
    counts, order = torch.sort(tile_count, descending=True, stable=True)
    per_tile = torch.clamp(counts, min=1) * PIXELS_PER_TILE  # elements of one tile
    chunks: list[tuple[int, int, int]] = []
    begin, total = 0, counts.numel()
    while begin < total:
        k = int(counts[begin])
        if k == 0:  # the remaining tiles are empty
            chunks.append((begin, total, 0))
            break
        # the first tile has the largest count, so the chunk costs (#tiles) * 256 * k
        fit = max(1, chunk_elements // int(per_tile[begin]))
        end = min(total, begin + fit)
        chunks.append((begin, end, k))
        begin = end
    return order, chunks


def padded_elements(chunks: list[tuple[int, int, int]]) -> int:
    """Total (tile pixel, padded pair) elements of a chunk plan: the baseline's work."""
    return sum((e - b) * PIXELS_PER_TILE * k for b, e, k in chunks)


def needs_checkpoint(elements: int, mem_budget_bytes: int = DEFAULT_MEM_BUDGET) -> bool:
    """Whether a render of ``elements`` padded elements under autograd checkpoints its chunks."""
    return elements * BYTES_PER_ELEMENT_GRAD > mem_budget_bytes


def _composite_chunk(mean2d: Tensor, conic: Tensor, opac: Tensor, feats: Tensor, gidx: Tensor,
                     slot_ok: Tensor, pix: Tensor, alpha_min: float, alpha_max: float,
                     t_min: float) -> tuple[Tensor, Tensor]:
    """Composites one chunk of tiles.

    Args:
        mean2d (Nv,2), conic (Nv,3) = (a, b, c), opac (Nv,), feats (Nv,F): valid Gaussians.
        gidx: ``(Tc, K)`` long pair Gaussians per tile, depth order, padded with any index.
        slot_ok: ``(Tc, K)`` bool, False on padding.
        pix: ``(Tc, 256, 2)`` pixel centres.

    Returns:
        features ``(Tc, 256, F)`` = sum_i w_i f_i and alpha ``(Tc, 256)`` = sum_i w_i.
    """
    m = mean2d[gidx]  # (Tc,K,2)
    cn = conic[gidx]  # (Tc,K,3)
    dx = m[:, None, :, 0] - pix[:, :, None, 0]  # (Tc,256,K)
    dy = m[:, None, :, 1] - pix[:, :, None, 1]
    sigma = 0.5 * (cn[:, None, :, 0] * dx * dx + cn[:, None, :, 2] * dy * dy) \
        + cn[:, None, :, 1] * dx * dy
    alpha = (opac[gidx][:, None, :] * torch.exp(-sigma)).clamp(max=alpha_max)
    with torch.no_grad():
        ok = slot_ok[:, None, :] & (sigma >= 0) & (alpha >= alpha_min)
        t_next = torch.cumprod(torch.where(ok, 1.0 - alpha, torch.ones_like(alpha)), dim=-1)
        stopped = torch.cumsum((ok & (t_next <= t_min)).to(torch.int32), dim=-1) > 0
        keep = ok & ~stopped
    a = torch.where(keep, alpha, torch.zeros_like(alpha))
    one_minus = 1.0 - a
    trans = torch.cumprod(torch.cat([torch.ones_like(a[..., :1]), one_minus[..., :-1]], -1), -1)
    w = a * trans  # (Tc,256,K)
    return torch.bmm(w, feats[gidx]), w.sum(-1)


def _tile_pixels(tiles: Tensor, tiles_x: int, dtype: torch.dtype) -> Tensor:
    """``(Tc,)`` tile ids -> ``(Tc, 256, 2)`` pixel centres (x, y), row-major in the tile."""
    i = torch.arange(PIXELS_PER_TILE)
    px = (tiles % tiles_x)[:, None] * TILE_SIZE + (i % TILE_SIZE)[None]
    py = (tiles // tiles_x)[:, None] * TILE_SIZE + (i // TILE_SIZE)[None]
    return torch.stack([px, py], -1).to(dtype) + 0.5


def render_torch_tiles(
    gaussians: Gaussians,
    camera: Camera,
    sh_degree: int | None = None,
    *,
    settings: RasterConfig = DEFAULT_SETTINGS,
    chunk_elements: int = DEFAULT_CHUNK_ELEMENTS,
    mem_budget_bytes: int = DEFAULT_MEM_BUDGET,
    stats: dict | None = None,
) -> tuple[Tensor, Tensor, Tensor]:
    """Renders one unbatched camera on a black background with vectorised torch.

    Args:
        gaussians: N Gaussians (CPU tensors; computed in float32).
        camera: unbatched camera.
        sh_degree: SH degree to evaluate; the Gaussians' own if None.
        settings: the compositing constants (as :func:`gush3r.render.rasterize`).
        chunk_elements: tiles x 256 x K elements per compositing chunk.
        mem_budget_bytes: autograd memory allowed across chunks before checkpointing.
        stats: if a dict, receives ``pairs``, ``elements``, ``chunks`` and ``checkpointed``.

    Returns:
        rgb ``(H, W, 3)``, expected depth ``(H, W)`` (0 where alpha is 0) and alpha ``(H, W)``,
        float32, differentiable w.r.t. every Gaussian attribute.
    """
    if camera.is_batched:
        raise ValueError("render_torch_tiles: needs an unbatched camera")
    deg = gaussians.sh_degree if sh_degree is None else int(sh_degree)
    f32 = torch.float32
    width, height = int(camera.width), int(camera.height)
    viewmat = camera.viewmat.detach().to(f32)
    K = camera.K.detach().to(f32)
    g = gaussians
    means, quats, scales = g.means.to(f32), g.quats.to(f32), g.scales.to(f32)
    opacities, sh = g.opacities.to(f32), g.sh.to(f32)

    mean2d, conic22, depth, radii, valid = project_reference(
        means, quats, scales, opacities, viewmat, K, width, height, settings)
    vid = torch.nonzero(valid).squeeze(1)
    campos = -viewmat[:3, :3].T @ viewmat[:3, 3]
    v = means[vid] - campos
    dirs = v / v.norm(dim=-1, keepdim=True).clamp_min(1e-30)
    nb = (deg + 1) ** 2
    colors = ((sh_basis(deg, dirs)[:, :, None] * sh[vid, :nb, :]).sum(1) + 0.5).clamp_min(0.0)
    mean2d_v = mean2d[vid]
    conic_v = torch.stack([conic22[vid, 0, 0], conic22[vid, 0, 1], conic22[vid, 1, 1]], -1)
    depth_v = depth[vid]
    feats = torch.cat([colors, depth_v[:, None]], -1)  # (Nv, 4)
    opac_v = opacities[vid]

    bins = bin_tiles(mean2d_v, radii[vid], depth_v, width, height)
    order, chunks = plan_chunks(bins.tile_count, chunk_elements)
    elements = padded_elements(chunks)
    use_ckpt = torch.is_grad_enabled() and needs_checkpoint(elements, mem_budget_bytes)
    if stats is not None:
        stats.update(pairs=bins.num_pairs, elements=elements, chunks=len(chunks),
                     checkpointed=use_ckpt)

    consts = (settings.alpha_min, settings.alpha_max, settings.transmittance_min)
    outs: list[Tensor] = []
    alphas: list[Tensor] = []
    for begin, end, k in chunks:
        tiles = order[begin:end]
        if k == 0 or bins.num_pairs == 0:
            outs.append(feats.new_zeros(end - begin, PIXELS_PER_TILE, feats.shape[1]))
            alphas.append(feats.new_zeros(end - begin, PIXELS_PER_TILE))
            continue
        slot = torch.arange(k)
        cnt = bins.tile_count[tiles]
        slot_ok = slot[None, :] < cnt[:, None]  # (Tc,K)
        pair = torch.where(slot_ok, bins.tile_start[tiles][:, None] + slot[None, :], 0)
        gidx = torch.where(slot_ok, bins.gauss[pair], 0)
        pix = _tile_pixels(tiles, bins.tiles_x, f32)
        args = (mean2d_v, conic_v, opac_v, feats, gidx, slot_ok, pix, *consts)
        if use_ckpt:
            out, alp = checkpoint(_composite_chunk, *args, use_reentrant=False)
        else:
            out, alp = _composite_chunk(*args)
        outs.append(out)
        alphas.append(alp)

    inverse = torch.empty_like(order)
    inverse[order] = torch.arange(order.numel())
    tx, ty = bins.tiles_x, bins.tiles_y
    ts = TILE_SIZE
    out_img = torch.cat(outs)[inverse].reshape(ty, tx, ts, ts, -1).permute(0, 2, 1, 3, 4)
    out_img = out_img.reshape(ty * ts, tx * ts, -1)[:height, :width]
    alpha = torch.cat(alphas)[inverse].reshape(ty, tx, ts, ts).permute(0, 2, 1, 3)
    alpha = alpha.reshape(ty * ts, tx * ts)[:height, :width]
    rgb = out_img[..., :3]
    positive = alpha > 0
    exp_depth = torch.where(positive, out_img[..., 3] / torch.where(positive, alpha, 1.0),
                            torch.zeros_like(alpha))
    return rgb, exp_depth, alpha


def agreement_scene(n: int = 1000, width: int = 64, height: int = 48, seed: int = 0
                    ) -> tuple[Gaussians, Camera]:
    """A small random scene in front of a camera at the origin (SH degree 3)."""
    gen = torch.Generator().manual_seed(seed)
    z = 2.0 + 3.0 * torch.rand(n, generator=gen)
    xy = (torch.rand(n, 2, generator=gen) * 2 - 1) * 0.6 * z[:, None]
    means = torch.cat([xy, z[:, None]], 1)
    quats = torch.nn.functional.normalize(torch.randn(n, 4, generator=gen), dim=1)
    scales = torch.exp(torch.randn(n, 3, generator=gen) * 0.5 - 3.0)
    opacities = 0.05 + 0.9 * torch.rand(n, generator=gen)
    sh = torch.randn(n, 16, 3, generator=gen) * 0.3
    f = 0.9 * width
    K = torch.tensor([[f, 0.0, width / 2], [0.0, f, height / 2], [0.0, 0.0, 1.0]])
    return Gaussians(means, quats, scales, opacities, sh), Camera(K, torch.eye(4), width, height)


def check_agreement(n: int = 1000, width: int = 64, height: int = 48, atol: float = 1e-4,
                    seed: int = 0) -> dict[str, float]:
    """Renders a small random scene with this baseline and with ``backend="cpu"``.

    Returns:
        the max abs differences of rgb, depth and alpha.

    Raises:
        AssertionError: if any difference exceeds ``atol``.
    """
    gaussians, camera = agreement_scene(n, width, height, seed)
    with torch.no_grad():
        rgb, depth, alpha = render_torch_tiles(gaussians, camera, 3)
        ref = rasterize(gaussians, camera, sh_degree=3, backend="cpu")
    diffs = {
        "rgb": float((rgb - ref.rgb).abs().max()),
        "depth": float((depth - ref.depth).abs().max()),
        "alpha": float((alpha - ref.alpha).abs().max()),
    }
    bad = {k: v for k, v in diffs.items() if not v <= atol}
    if bad:
        raise AssertionError(f"torch_tiles disagrees with backend='cpu' beyond {atol}: {bad}")
    return diffs

"""The Human Gaussian Decoder's pixel branch: vertex visibility, bilinear sampling, the
appearance memory, and the scene filter's depth-tested margin."""

from __future__ import annotations

import math

import pytest
import torch

from gush3r.camera import Camera
from gush3r.decoders import HumanDecoderConfig, HumanGaussianDecoder
from gush3r.decoders.appearance import appearance_base, empty_appearance, update_appearance
from gush3r.decoders.visibility import (
    body_margin,
    point_zbuffer,
    sample_at,
    vertex_normals,
    vertex_visibility,
)
from gush3r.sh import sh_to_rgb


def _intrinsics(f=60.0, W=80, H=64, dtype=torch.float64):
    return torch.tensor([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1]], dtype=dtype)


def _sphere(n_lat=24, n_lon=48, radius=1.0, centre=(0.0, 0.0, 0.0), dtype=torch.float64):
    """A UV sphere: vertices ``(V, 3)`` and outward-wound triangles ``(F, 3)``."""
    lat = torch.linspace(0, math.pi, n_lat + 1, dtype=dtype)[1:-1]
    lon = torch.arange(n_lon, dtype=dtype) * (2 * math.pi / n_lon)
    la, lo = torch.meshgrid(lat, lon, indexing="ij")
    ring = torch.stack((la.sin() * lo.cos(), la.cos(), la.sin() * lo.sin()), -1).reshape(-1, 3)
    verts = torch.cat((torch.tensor([[0, 1.0, 0]], dtype=dtype), ring,
                       torch.tensor([[0, -1.0, 0]], dtype=dtype)))
    faces = []
    R = n_lat - 1
    for j in range(n_lon):
        j2 = (j + 1) % n_lon
        faces.append((0, 1 + j2, 1 + j))
        for i in range(R - 1):
            a, b = 1 + i * n_lon + j, 1 + i * n_lon + j2
            c, d = a + n_lon, b + n_lon
            faces += [(a, b, d), (a, d, c)]
        last = 1 + (R - 1) * n_lon
        faces.append((len(verts) - 1, last + j, last + j2))
    verts = verts * radius + torch.tensor(centre, dtype=dtype)
    return verts, torch.tensor(faces, dtype=torch.int64)


# -- geometry ----------------------------------------------------------------------------------
def test_point_zbuffer_matches_a_loop():
    g = torch.Generator().manual_seed(2)
    H, W = 12, 16
    uv = torch.rand(300, 2, generator=g, dtype=torch.float64) * torch.tensor([W + 4, H + 4]) - 2
    z = torch.rand(300, generator=g, dtype=torch.float64) * 4 - 0.5
    ref = torch.full((H, W), math.inf, dtype=torch.float64)
    for (u, v), d in zip(uv.tolist(), z.tolist(), strict=True):
        if d > 1e-6 and 0 <= u < W and 0 <= v < H:
            ref[int(v), int(u)] = min(ref[int(v), int(u)], d)
    assert torch.equal(point_zbuffer(uv, z, (H, W), window=1), ref)
    pooled = torch.full_like(ref, math.inf)
    for i in range(H):
        for j in range(W):
            pooled[i, j] = ref[max(i - 1, 0):i + 2, max(j - 1, 0):j + 2].min()
    assert torch.equal(point_zbuffer(uv, z, (H, W), window=3), pooled)
    with pytest.raises(ValueError, match="odd"):
        point_zbuffer(uv, z, (H, W), window=2)


def test_vertex_normals_are_the_area_weighted_face_normals():
    verts, faces = _sphere(8, 12)
    g = torch.Generator().manual_seed(3)
    verts = verts + 0.03 * torch.randn(verts.shape, generator=g, dtype=torch.float64)
    n = vertex_normals(verts[None], faces)[0]
    ref = torch.zeros_like(verts)
    for a, b, c in faces.tolist():
        fn = torch.linalg.cross(verts[b] - verts[a], verts[c] - verts[a])
        for i in (a, b, c):
            ref[i] += fn
    ref = ref / ref.norm(dim=-1, keepdim=True)
    torch.testing.assert_close(n, ref)
    assert ((n * verts).sum(-1) > 0).all()  # outward on a sphere about the origin


def _ray_hits_sphere_first(p: torch.Tensor, centre: torch.Tensor, r: float) -> torch.Tensor:
    """Whether the ray from the origin to each point ``p`` meets the sphere before ``p``."""
    d = p / p.norm(dim=-1, keepdim=True)
    b = (d * centre).sum(-1)
    disc = b ** 2 - (centre.square().sum() - r ** 2)
    t0 = b - disc.clamp(min=0).sqrt()
    return (disc > 0) & (t0 > 0) & (t0 < p.norm(dim=-1) - 1e-6)


def test_visibility_matches_ray_casting_for_two_spheres():
    """A sphere half hidden behind another, seen from the origin: the analytic answer is
    front-facing and not behind the other sphere."""
    W, H = 256, 192
    K = _intrinsics(200.0, W, H)
    front_c, back_c = torch.tensor([-0.3, 0.0, 3.0]), torch.tensor([0.35, 0.1, 4.5])
    va, faces = _sphere(40, 80, 0.5, tuple(front_c.tolist()))
    vb, _ = _sphere(40, 80, 0.6, tuple(back_c.tolist()))
    pts = torch.stack((va, vb)).float()
    normals = vertex_normals(pts, faces)
    cam = Camera(K, torch.eye(4, dtype=torch.float64), W, H)  # the world is its frame
    uv, vis = vertex_visibility(pts, cam, normals=normals, tolerance=0.08)
    assert uv.shape == (2, va.shape[0], 2) and vis.dtype == torch.bool
    facing = torch.stack([((v - c) * v).sum(-1) < 0 for v, c in ((va, front_c), (vb, back_c))])
    hidden_b = _ray_hits_sphere_first(vb, front_c.double(), 0.5)
    ref = facing.clone()
    ref[1] &= ~hidden_b
    agree = (vis == ref).double().mean()
    assert agree > 0.97, float(agree)
    # what it calls seen is seen (a wrong colour is worse than none); the misses are the
    # pixels at the occluder's edge
    assert (vis & ~ref).sum() <= 2
    assert vis[0][facing[0]].double().mean() > 0.99
    assert vis[1][ref[1]].double().mean() > 0.85
    # without the facing test, the far side of each sphere is still z-tested away
    _, vis_nf = vertex_visibility(pts, cam, tolerance=0.08)
    assert vis_nf[0][~facing[0]].double().mean() < 0.05


def test_sample_at_is_bilinear_and_differentiable():
    g = torch.Generator().manual_seed(4)
    feats = torch.randn(1, 3, 6, 7, generator=g, dtype=torch.float64)
    uv = torch.rand(5, 4, 2, generator=g, dtype=torch.float64) * torch.tensor([6.0, 5.0]) + 0.5
    out = sample_at(feats, uv)
    assert out.shape == (5, 4, 3)
    ref = torch.empty_like(out)
    for i in range(5):
        for j in range(4):
            x, y = float(uv[i, j, 0]) - 0.5, float(uv[i, j, 1]) - 0.5
            x0, y0 = math.floor(x), math.floor(y)
            fx, fy = x - x0, y - y0
            v = 0
            for dx, wx in ((0, 1 - fx), (1, fx)):
                for dy, wy in ((0, 1 - fy), (1, fy)):
                    xi, yi = min(max(x0 + dx, 0), 6), min(max(y0 + dy, 0), 5)
                    v = v + wx * wy * feats[0, :, yi, xi]
            ref[i, j] = v
    torch.testing.assert_close(out, ref)
    f = feats.clone().requires_grad_(True)
    p = uv[:2, :2].clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda a, b: sample_at(a, b), (f, p))
    with pytest.raises(ValueError, match="1, C, H, W"):
        sample_at(feats[0], uv)


def test_body_margin_keeps_the_background_and_occluders():
    H, W = 20, 24
    depth = torch.full((H, W), 5.0, dtype=torch.float64)  # a wall
    depth[8:12, 8:12] = 2.02  # the person's own pixels the mask missed
    depth[0:20, 14] = 1.0  # a pole in front of the person
    uv = torch.tensor([[u + 0.5, v + 0.5] for v in range(8, 12) for u in range(8, 16)],
                      dtype=torch.float64)
    z = torch.full((uv.shape[0],), 2.0, dtype=torch.float64)
    m = body_margin(uv, z, depth, 2, 0.1)
    assert m[8:12, 8:12].all()  # at the body's depth
    assert not m[:, 14].any()  # the occluder
    assert not m[6:14, 16:18].any() and not m[6, 8]  # the wall around the person
    old = body_margin(uv, z, depth, 2)  # every pixel of the margin
    assert old[6:14, 6:18].all() and not old[0:5].any()


# -- the appearance memory -----------------------------------------------------------------------
def test_appearance_is_the_mean_of_sightings_then_a_running_average():
    g = torch.Generator().manual_seed(5)
    K, V, C = 2, 30, 5
    app = empty_appearance(K, V, C - 3, dtype=torch.float64)
    samples = torch.rand(6, K, V, C, generator=g, dtype=torch.float64)
    seen = (torch.rand(6, K, V, generator=g) < 0.6).double()
    for t in range(6):
        app = update_appearance(app, samples[t], seen[t], cap=100.0)
    n = seen.sum(0)
    mean = (seen[..., None] * samples).sum(0) / n.clamp(min=1)[..., None]
    torch.testing.assert_close(app[..., 0], n)
    torch.testing.assert_close(app[..., 1:][n > 0], mean[n > 0])
    assert (app[..., 1:][n == 0] == 0).all()
    # at the cap, a new sighting moves the mean by 1 / (cap + 1)
    full = update_appearance(empty_appearance(1, 1, 0, dtype=torch.float64),
                             torch.tensor([[[0.0, 0, 0]]], dtype=torch.float64),
                             torch.tensor([[4.0]], dtype=torch.float64), cap=4.0)
    nxt = update_appearance(full, torch.tensor([[[1.0, 1, 1]]], dtype=torch.float64),
                            torch.ones(1, 1, dtype=torch.float64), cap=4.0)
    torch.testing.assert_close(nxt[0, 0], torch.tensor([4.0, 0.2, 0.2, 0.2], dtype=torch.float64))
    with pytest.raises(ValueError, match="cap"):
        update_appearance(app, samples[0], seen[0], cap=0)
    with pytest.raises(ValueError, match="do not match"):
        update_appearance(app, samples[0][..., :2], seen[0], cap=1)


def test_appearance_base_fills_unseen_vertices_with_the_persons_mean():
    app = empty_appearance(2, 3, 0, dtype=torch.float64)
    app[0, 0] = torch.tensor([1.0, 1.0, 0.0, 0.0], dtype=torch.float64)
    app[0, 1] = torch.tensor([3.0, 0.0, 1.0, 0.0], dtype=torch.float64)
    base, known = appearance_base(app)
    torch.testing.assert_close(base[0, 2], torch.tensor([0.25, 0.75, 0.0], dtype=torch.float64))
    torch.testing.assert_close(base[1], torch.full((3, 3), 0.5, dtype=torch.float64))
    torch.testing.assert_close(known[0], torch.tensor([0.5, 0.75, 0.0], dtype=torch.float64))


# -- the decoder --------------------------------------------------------------------------------
def _decoder(**kw) -> HumanGaussianDecoder:
    torch.manual_seed(0)
    cfg = HumanDecoderConfig(token_dim=32, human_dim=24, dim=32, depth=1, heads=4, sh_degree=0,
                             **kw)
    return HumanGaussianDecoder(cfg)


def _zero_head(dec: HumanGaussianDecoder) -> HumanGaussianDecoder:
    with torch.no_grad():
        dec.head[-1].weight.zero_()
        dec.head[-1].bias.zero_()
    return dec


def test_pixel_branch_colours_are_a_residual_on_the_sampled_pixels():
    dec = _zero_head(_decoder())
    g = torch.Generator().manual_seed(6)
    image = torch.rand(1, 3, 16, 20, generator=g)
    uv = torch.rand(1, 40, 2, generator=g) * torch.tensor([20.0, 16.0])
    seen = torch.ones(1, 40)
    app = dec.observe(image, uv, seen, None)
    assert app.shape == (1, 40, dec.cfg.appearance_channels)
    out = dec(torch.randn(1, 12, 32), torch.randn(1, 24), torch.randn(1, 40, 3),
              dec.initial_memory(1), app)
    rgb = sh_to_rgb(out.gaussians[0].sh[:, 0])
    torch.testing.assert_close(rgb, sample_at(image, uv[0]), atol=1e-5, rtol=0)
    assert out.gaussians[0].opacities.min() > 0.9  # the high initial opacity
    with pytest.raises(ValueError, match="appearance"):
        dec(torch.randn(1, 12, 32), torch.randn(1, 24), torch.randn(1, 40, 3),
            dec.initial_memory(1))
    # gradients reach the image encoder through the remembered features
    dec2 = _decoder()
    app = dec2.observe(image, uv, seen, None)
    out = dec2(torch.randn(1, 12, 32), torch.randn(1, 24), torch.randn(1, 40, 3),
               dec2.initial_memory(1), app)
    (out.gaussians[0].sh.square().sum() + out.gaussians[0].opacities.sum()).backward()
    assert dec2.image_encoder[0].weight.grad.abs().sum() > 0


def test_the_pixel_ablation_is_the_papers_decoder():
    dec = _decoder(pixels=False)
    assert not hasattr(dec, "image_encoder") and dec.cfg.appearance_channels == 4
    out = dec(torch.randn(1, 12, 32), torch.randn(2, 24), torch.randn(2, 40, 3),
              dec.initial_memory(2))
    assert len(out.gaussians) == 2
    with pytest.raises(RuntimeError, match="pixel branch"):
        dec.observe(torch.rand(1, 3, 8, 8), torch.rand(2, 40, 2), torch.ones(2, 40), None)


def test_a_person_seen_from_the_front_then_the_back_keeps_both_colours():
    """A sphere 'person' seen from the front in red, then from behind in blue: the decoded
    Gaussians are red on the front and blue on the back (the back frame hides the front)."""
    dec = _zero_head(_decoder())
    W, H = 96, 80
    K = _intrinsics(80.0, W, H)
    verts, faces = _sphere(20, 40, 0.5)
    pts = verts.float()[None]  # the person stays; the camera goes round
    normals = vertex_normals(pts, faces)
    app = None
    colours = {"front": torch.tensor([0.9, 0.1, 0.1]), "back": torch.tensor([0.1, 0.2, 0.9])}
    for side, sign in (("front", 1.0), ("back", -1.0)):
        # a camera 3 m away on the -z (front) or +z (back) side, looking at the sphere
        c2w = torch.eye(4, dtype=torch.float64)
        c2w[:3, :3] = torch.diag(torch.tensor([sign, 1.0, sign], dtype=torch.float64))
        c2w[2, 3] = -3.0 * sign
        uv, vis = vertex_visibility(pts, Camera(K, c2w, W, H), normals=normals)
        image = colours[side][None, :, None, None].expand(1, 3, H, W)
        app = dec.observe(image, uv, vis.float(), app)
    out = dec(torch.randn(1, 12, 32), torch.randn(1, 24), verts.float()[None],
              dec.initial_memory(1), app)
    rgb = sh_to_rgb(out.gaussians[0].sh[:, 0])
    front = verts[:, 2] < -0.2  # the side the first camera saw
    back = verts[:, 2] > 0.2
    torch.testing.assert_close(rgb[front], colours["front"].expand(int(front.sum()), 3),
                               atol=1e-4, rtol=0)
    torch.testing.assert_close(rgb[back], colours["back"].expand(int(back.sum()), 3),
                               atol=1e-4, rtol=0)


def test_a_seen_vertex_keeps_its_colour_and_the_decoder_colours_the_rest():
    """With ``residual_damping = 1`` a fully seen vertex's colour is what the camera saw,
    whatever the head says; an unseen one's is the person's mean plus the head's residual;
    with 0 the residual acts everywhere."""
    g = torch.Generator().manual_seed(7)
    image = torch.rand(1, 3, 16, 20, generator=g)
    uv = torch.rand(1, 40, 2, generator=g) * torch.tensor([20.0, 16.0])
    seen = (torch.arange(40) < 25).float()[None]
    args = (torch.randn(1, 12, 32, generator=g), torch.randn(1, 24, generator=g),
            torch.randn(1, 40, 3, generator=g))
    dec = _decoder()
    with torch.no_grad():
        dec.head[-1].bias.normal_(0, 0.5, generator=g)
    app = dec.observe(image, uv, seen, None)
    rgb = sh_to_rgb(dec(*args, dec.initial_memory(1), app).gaussians[0].sh[:, 0])
    sampled = sample_at(image, uv[0])
    torch.testing.assert_close(rgb[:25], sampled[:25], atol=1e-5, rtol=0)
    mean = sampled[:25].mean(0)
    assert (rgb[25:] - mean).abs().max() > 0.05
    free = _decoder(residual_damping=0.0)
    free.load_state_dict(dec.state_dict())
    rgb_free = sh_to_rgb(free(*args, free.initial_memory(1), app).gaussians[0].sh[:, 0])
    assert (rgb_free[:25] - sampled[:25]).abs().max() > 0.05
    torch.testing.assert_close(rgb_free[25:], rgb[25:])


def test_both_decoders_share_the_image_encoder_layout():
    from gush3r.decoders.scene import image_encoder

    enc = image_encoder((4, 6))
    x = torch.rand(1, 3, 9, 11)
    assert enc(x).shape == (1, 6, 9, 11)
    assert [type(m).__name__ for m in enc] == ["Conv2d", "GELU", "Conv2d", "GELU"]
    ref = torch.nn.functional.gelu(enc[2](torch.nn.functional.gelu(enc[0](x))))
    torch.testing.assert_close(enc(x), ref)
    assert torch.equal(image_encoder(())(x), x)  # no layers: the image itself
    dec = _decoder(cnn_dims=(4, 6))
    assert [tuple(m.weight.shape) for m in dec.image_encoder if hasattr(m, "weight")] == \
        [(4, 3, 3, 3), (6, 4, 3, 3)]

"""The cpu rasterizer against the dense float64 reference: images, gradients, edge cases."""

from __future__ import annotations

import math

import pytest
import torch
from render_scenes import orbit_cameras, random_scene, rotated_camera

from gush3r import Camera, Gaussians
from gush3r.render import RasterConfig, rasterize
from gush3r.render.reference import knife_edge_pixels
from gush3r.render.settings import DEFAULT_SETTINGS

FIELDS = ("means", "quats", "scales", "opacities", "sh")


def leaf_copy(g: Gaussians, dtype=None) -> Gaussians:
    return Gaussians(*[getattr(g, f).detach().clone().to(dtype or getattr(g, f).dtype)
                       .requires_grad_(True) for f in FIELDS])


def loss_weights(h: int, w: int, seed: int, batch: tuple[int, ...] = ()):
    gen = torch.Generator().manual_seed(seed)
    return (torch.randn(*batch, h, w, 3, generator=gen, dtype=torch.float64),
            torch.randn(*batch, h, w, generator=gen, dtype=torch.float64),
            torch.randn(*batch, h, w, generator=gen, dtype=torch.float64))


def off_knife_edges(weights, knife):
    """The loss weights with the knife-edge pixels set to 0, so that gradients compare only
    where the two renderers must take the same decisions."""
    keep = (~knife).to(torch.float64)
    return (weights[0] * keep[..., None], weights[1] * keep, weights[2] * keep)


def render_and_grad(g: Gaussians, cam: Camera, backend: str, weights, background, sh_degree=None):
    dtype = torch.float64 if backend == "reference" else torch.float32
    leaves = leaf_copy(g, dtype)
    bg = background.clone().to(dtype).requires_grad_(True)
    out = rasterize(leaves, cam, background=bg, backend=backend, sh_degree=sh_degree)
    wr, wd, wa = (x.to(dtype) for x in weights)
    loss = (out.rgb * wr).sum() + (out.depth * wd).sum() + (out.alpha * wa).sum()
    loss.backward()
    grads = {f: getattr(leaves, f).grad for f in FIELDS}
    grads["background"] = bg.grad
    return out, grads


def knife_edges(g: Gaussians, cam: Camera, settings: RasterConfig = DEFAULT_SETTINGS):
    """(C,H,W) or (H,W) bool: the pixels where the float64 oracle takes a decision within
    float32 rounding of a threshold (see reference.knife_edge_pixels)."""
    views = cam.viewmat.reshape(-1, 4, 4)
    Ks = cam.K.reshape(-1, 3, 3)
    masks = torch.stack([knife_edge_pixels(g.means, g.quats, g.scales, g.opacities, views[c],
                                           Ks[c], cam.width, cam.height, settings)
                         for c in range(views.shape[0])])
    return masks if cam.is_batched else masks[0]


def assert_images_close(a, b, atol=1e-4, knife=None):
    """Max abs error <= atol on every pixel; where ``knife`` (a knife_edges mask) is set, a
    float32 renderer may take a threshold decision the other way: there at most 2 % of the
    pixels may differ, each by at most about one alpha_min contribution (0.01 relative)."""
    for name in ("rgb", "depth", "alpha"):
        x, y = getattr(a, name).double(), getattr(b, name).double()
        err = (x - y).abs()
        if knife is not None:
            mask = knife[..., None] if err.ndim > knife.ndim else knife
            mask = mask.expand_as(err)
            assert mask.float().mean() <= 0.02, f"{name}: {mask.float().mean():.1%} knife edges"
            edge = 0.01 * max(1.0, y.abs().max().item())
            worst = err[mask].max().item() if mask.any() else 0.0
            assert worst <= edge, f"{name}: error {worst:.3g} > {edge:.3g} at a knife edge"
            err = torch.where(mask, torch.zeros_like(err), err)
        err = err.max().item()
        assert err <= atol, f"{name}: max abs error {err:.3g} > {atol}"


def assert_grads_close(ga, gb, rtol=1e-3):
    for name, ref in gb.items():
        got = ga[name].double()
        scale = ref.norm().item()
        assert scale > 0, f"reference gradient of {name} is zero: the test scene is degenerate"
        rel = (got - ref).norm().item() / scale
        assert rel <= rtol, f"gradient of {name}: relative error {rel:.3g} > {rtol}"
        worst = (got - ref).abs().max().item() / ref.abs().max().item()
        assert worst <= 10 * rtol, f"gradient of {name}: worst element error {worst:.3g}"


@pytest.mark.parametrize("seed,n,sh_degree", [(0, 500, 0), (1, 1200, 1), (2, 2000, 3),
                                              (3, 900, 2)])
def test_cpu_matches_reference_forward_and_gradients(seed, n, sh_degree):
    cam = rotated_camera(64, 48, seed)
    g = random_scene(n, seed, sh_degree, world_c2w=cam.c2w)
    bg = torch.tensor([0.2, 0.5, 0.9])
    weights = loss_weights(48, 64, seed)
    knife = knife_edges(g, cam)
    weights = off_knife_edges(weights, knife)
    out_c, g_c = render_and_grad(g, cam, "cpu", weights, bg)
    out_r, g_r = render_and_grad(g, cam, "reference", weights, bg)
    assert out_c.rgb.dtype == torch.float32 and out_r.rgb.dtype == torch.float64
    assert out_r.alpha.max() > 0.999  # some pixels reach the early stop
    assert out_r.rgb.std() > 0.05  # a structured image
    assert_images_close(out_c, out_r, knife=knife)
    assert_grads_close(g_c, g_r)


def test_lower_sh_degree_than_stored():
    cam = rotated_camera(40, 32, 5)
    g = random_scene(600, 5, 3, world_c2w=cam.c2w)
    bg = torch.tensor([0.0, 0.1, 0.3])
    weights = loss_weights(32, 40, 5)
    knife = knife_edges(g, cam)
    weights = off_knife_edges(weights, knife)
    out_c, g_c = render_and_grad(g, cam, "cpu", weights, bg, sh_degree=1)
    out_r, g_r = render_and_grad(g, cam, "reference", weights, bg, sh_degree=1)
    assert_images_close(out_c, out_r, knife=knife)
    assert g_c["sh"][:, 4:].abs().max() == 0  # bands above degree 1 are unused
    assert_grads_close(g_c, g_r)


@pytest.mark.parametrize("size", [(1, 1), (37, 23), (16, 80), (81, 7)])
def test_odd_image_sizes(size):
    w, h = size
    cam = rotated_camera(w, h, 7)
    g = random_scene(400, 7, 1, world_c2w=cam.c2w)
    out_c = rasterize(g, cam, backend="cpu")
    out_r = rasterize(g, cam, backend="reference")
    assert out_c.rgb.shape == (h, w, 3) and out_c.depth.shape == (h, w)
    assert out_c.alpha.shape == (h, w)
    assert_images_close(out_c, out_r, knife=knife_edges(g, cam))


def test_huge_gaussians_cover_the_image():
    cam = rotated_camera(48, 40, 8)
    gen = torch.Generator().manual_seed(8)
    n = 12
    means = torch.randn(n, 3, generator=gen) * 0.3 + torch.tensor([0.0, 0.0, 4.0])
    means = means @ cam.c2w[:3, :3].T + cam.c2w[:3, 3]
    quats = torch.nn.functional.normalize(torch.randn(n, 4, generator=gen), dim=-1)
    scales = torch.exp(torch.randn(n, 3, generator=gen) * 0.3) * 3.0  # metres: beyond the view
    g = Gaussians(means, quats, scales, torch.rand(n, generator=gen) * 0.3 + 0.05,
                  torch.randn(n, 4, 3, generator=gen) * 0.3)
    weights = loss_weights(40, 48, 8)
    knife = knife_edges(g, cam)
    weights = off_knife_edges(weights, knife)
    bg = torch.tensor([1.0, 1.0, 1.0])
    out_c, g_c = render_and_grad(g, cam, "cpu", weights, bg)
    out_r, g_r = render_and_grad(g, cam, "reference", weights, bg)
    assert out_r.alpha.min() > 0.2
    assert_images_close(out_c, out_r, knife=knife)
    assert_grads_close(g_c, g_r)


def test_batched_cameras_equal_single_calls():
    cams = orbit_cameras(3, 40, 30)
    g = random_scene(800, 9, 2, world_c2w=None)
    bgs = torch.rand(3, 3, generator=torch.Generator().manual_seed(9))
    batched = rasterize(g, cams, backend="cpu", background=bgs)
    assert batched.rgb.shape == (3, 30, 40, 3) and batched.alpha.shape == (3, 30, 40)
    for c in range(3):
        single = rasterize(g, cams[c], backend="cpu", background=bgs[c])
        for name in ("rgb", "depth", "alpha"):
            torch.testing.assert_close(getattr(batched, name)[c], getattr(single, name),
                                       rtol=0, atol=1e-5)  # batched viewmat rounding
    assert (batched.alpha[0] - batched.alpha[2]).abs().max() > 0.1  # the views differ
    ref = rasterize(g, cams, backend="reference")
    assert_images_close(rasterize(g, cams, backend="cpu"), ref, knife=knife_edges(g, cams))


def test_modes_return_what_was_asked():
    cam = rotated_camera(32, 24, 10)
    g = random_scene(300, 10, 0, world_c2w=cam.c2w)
    full = rasterize(g, cam, backend="cpu")
    rgb = rasterize(g, cam, backend="cpu", mode="rgb")
    dep = rasterize(g, cam, backend="cpu", mode="depth")
    alp = rasterize(g, cam, backend="cpu", mode="alpha")
    assert rgb.depth is None and dep.rgb is None and alp.rgb is None and alp.depth is None
    torch.testing.assert_close(rgb.rgb, full.rgb, rtol=0, atol=1e-6)
    torch.testing.assert_close(dep.depth, full.depth, rtol=0, atol=1e-6)
    torch.testing.assert_close(alp.alpha, full.alpha, rtol=0, atol=0)


def test_expected_depth_of_one_opaque_splat():
    cam = Camera(torch.tensor([[50.0, 0, 16], [0, 50.0, 16], [0, 0, 1]]), torch.eye(4), 32, 32)
    g = Gaussians(torch.tensor([[0.0, 0.0, 2.5]]), torch.tensor([[1.0, 0, 0, 0]]),
                  torch.full((1, 3), 0.3), torch.tensor([0.9]), torch.zeros(1, 1, 3) + 0.4)
    out = rasterize(g, cam, backend="cpu")
    covered = out.alpha > 0
    assert covered.sum() > 100
    torch.testing.assert_close(out.depth[covered], torch.full_like(out.depth[covered], 2.5),
                               rtol=1e-5, atol=0)
    assert (out.depth[~covered] == 0).all()
    # pixel centres (15.5, 15.5).. are 0.5 px from the mean in x and y; the 2D variance is
    # (0.3 m * 50 px / 2.5 m)^2 + eps2d
    var = (0.3 * 50 / 2.5) ** 2 + 0.3
    expected = 0.9 * math.exp(-0.5 * (0.25 + 0.25) / var)
    torch.testing.assert_close(out.alpha[15:17, 15:17], torch.full((2, 2), expected),
                               rtol=1e-5, atol=0)


def test_empty_scene_gives_background():
    cam = rotated_camera(20, 10, 11)
    g = Gaussians.empty(sh_degree=2)
    g = leaf_copy(g)
    bg = torch.tensor([0.3, 0.6, 0.1], requires_grad=True)
    out = rasterize(g, cam, background=bg, backend="cpu")
    assert (out.alpha == 0).all() and (out.depth == 0).all()
    torch.testing.assert_close(out.rgb, bg.detach().expand(10, 20, 3))
    out.rgb.sum().backward()
    torch.testing.assert_close(bg.grad, torch.full((3,), 200.0))
    assert g.means.grad.shape == (0, 3)


def test_everything_culled():
    cam = Camera(torch.tensor([[30.0, 0, 10], [0, 30.0, 10], [0, 0, 1]]), torch.eye(4), 20, 20)
    gen = torch.Generator().manual_seed(12)
    n = 50
    means = torch.randn(n, 3, generator=gen)
    means[:, 2] = -means[:, 2].abs() - 0.1  # behind the camera
    g = Gaussians(means, torch.tensor([[1.0, 0, 0, 0]]).expand(n, 4).contiguous(),
                  torch.full((n, 3), 0.1), torch.full((n,), 0.5), torch.rand(n, 1, 3))
    g = leaf_copy(g)
    out = rasterize(g, cam, backend="cpu")
    assert (out.alpha == 0).all()
    (out.rgb.sum() + out.alpha.sum()).backward()
    assert (g.means.grad == 0).all() and (g.opacities.grad == 0).all()


def test_gradients_are_deterministic():
    cam = rotated_camera(64, 48, 13)
    g = random_scene(1500, 13, 3, world_c2w=cam.c2w)
    weights = loss_weights(48, 64, 13)
    bg = torch.tensor([0.1, 0.2, 0.3])
    _, a = render_and_grad(g, cam, "cpu", weights, bg)
    _, b = render_and_grad(g, cam, "cpu", weights, bg)
    for name in a:
        assert torch.equal(a[name], b[name]), name


def test_float64_inputs_render_on_cpu_backend():
    cam = rotated_camera(24, 24, 14, dtype=torch.float64)
    g = random_scene(200, 14, 1, world_c2w=cam.c2w).to(dtype=torch.float64)
    out = rasterize(g, cam, backend="cpu")
    assert out.rgb.dtype == torch.float32
    assert_images_close(out, rasterize(g, cam, backend="reference"), knife=knife_edges(g, cam))


def test_settings_change_the_rules():
    cam = rotated_camera(32, 32, 15)
    g = random_scene(500, 15, 0, world_c2w=cam.c2w)
    s = RasterConfig(eps2d=0.1, alpha_max=0.999, near_plane=0.5, transmittance_min=1e-3)
    a = rasterize(g, cam, backend="cpu", settings=s)
    b = rasterize(g, cam, backend="reference", settings=s)
    assert_images_close(a, b, knife=knife_edges(g, cam, s))
    assert (a.alpha - rasterize(g, cam, backend="cpu").alpha).abs().max() > 1e-3


def test_settings_validation():
    with pytest.raises(ValueError, match="near_plane"):
        RasterConfig(near_plane=0.0)
    with pytest.raises(ValueError, match="alpha_max"):
        RasterConfig(alpha_max=1.0)
    with pytest.raises(ValueError, match="transmittance_min"):
        RasterConfig(transmittance_min=0.0)
    with pytest.raises(ValueError, match="eps2d"):
        RasterConfig(eps2d=-1.0)


def test_bad_arguments_get_clear_errors():
    cam = rotated_camera(8, 8, 16)
    g = random_scene(10, 16, 1)
    with pytest.raises(ValueError, match="backend must be one of"):
        rasterize(g, cam, backend="opengl")
    with pytest.raises(ValueError, match="needs CUDA tensors"):
        rasterize(g, cam, backend="gsplat")
    with pytest.raises(ValueError, match="sh_degree must be in"):
        rasterize(g, cam, sh_degree=2)
    with pytest.raises(ValueError, match="background must have shape"):
        rasterize(g, cam, background=torch.zeros(4))
    with pytest.raises(ValueError, match="mode must be one of"):
        rasterize(g, cam, mode="normals")
    with pytest.raises(TypeError, match="must be a Gaussians"):
        rasterize(g.means, cam)
    with pytest.raises(TypeError, match="must be a Camera"):
        rasterize(g, cam.K)


@pytest.mark.parametrize("field,value,message", [
    ("means", float("nan"), "rasterize: Gaussians.means has non-finite.*first at index 3"),
    ("sh", float("inf"), "rasterize: Gaussians.sh has non-finite"),
    ("scales", -0.1, "rasterize: Gaussians.scales must be > 0.*first at index 3"),
    ("opacities", 1.5, r"rasterize: Gaussians.opacities must be in \[0, 1\].*first at index 3"),
])
def test_bad_values_are_named(field, value, message):
    cam = rotated_camera(8, 8, 17)
    g = random_scene(10, 17, 1)
    bad = getattr(g, field).clone()
    bad[3] = value
    with pytest.raises(ValueError, match=message):
        rasterize(g.replace(**{field: bad}), cam)


def tiny_scene(dtype=torch.float64) -> tuple[Gaussians, Camera]:
    """Three overlapping Gaussians well inside a 12x10 view (no culling boundary nearby)."""
    gen = torch.Generator().manual_seed(21)
    means = torch.tensor([[0.05, 0.02, 2.0], [-0.1, 0.05, 2.4], [0.12, -0.06, 2.9]])
    quats = torch.nn.functional.normalize(torch.randn(3, 4, generator=gen), dim=-1)
    scales = torch.tensor([[0.12, 0.2, 0.08], [0.25, 0.1, 0.15], [0.18, 0.3, 0.2]])
    opac = torch.tensor([0.55, 0.7, 0.8])
    sh = torch.randn(3, 4, 3, generator=gen) * 0.3
    g = Gaussians(means, quats, scales, opac, sh).to(dtype=dtype)
    K = torch.tensor([[14.0, 0, 6.2], [0, 13.0, 4.9], [0, 0, 1]], dtype=dtype)
    return g, Camera(K, torch.eye(4, dtype=dtype), 12, 10)


def test_reference_gradients_pass_gradcheck():
    from gush3r.render.reference import render_reference
    from gush3r.render.settings import DEFAULT_SETTINGS

    g, cam = tiny_scene()
    inputs = [getattr(g, f).clone().requires_grad_(True) for f in FIELDS]

    def fn(means, quats, scales, opac, sh):
        rgb, dep, alpha = render_reference(means, quats, scales, opac, sh, cam.viewmat, cam.K,
                                           12, 10, 1, DEFAULT_SETTINGS)
        return rgb, dep, alpha

    assert torch.autograd.gradcheck(fn, inputs, eps=1e-6, atol=1e-6, rtol=1e-4)


def test_cpu_gradients_match_finite_differences():
    g, cam = tiny_scene()
    weights = loss_weights(10, 12, 22)
    bg = torch.tensor([0.3, 0.2, 0.1], dtype=torch.float64)

    def loss_of(gs: Gaussians, backend: str) -> torch.Tensor:
        out = rasterize(gs, cam, background=bg, backend=backend)
        wr, wd, wa = (w.to(out.rgb.dtype) for w in weights)
        return (out.rgb * wr).sum() + (out.depth * wd).sum() + (out.alpha * wa).sum()

    _, grads = render_and_grad(g, cam, "cpu", weights, bg)
    eps = 1e-6
    for name in FIELDS:
        base = getattr(g, name)
        fd = torch.zeros_like(base)
        for i in range(base.numel()):
            plus, minus = base.clone(), base.clone()
            plus.view(-1)[i] += eps
            minus.view(-1)[i] -= eps
            lp = loss_of(g.replace(**{name: plus}), "reference")
            lm = loss_of(g.replace(**{name: minus}), "reference")
            fd.view(-1)[i] = (lp - lm) / (2 * eps)
        err = (grads[name].double() - fd).abs().max().item()
        assert err <= 1e-3 * fd.abs().max().item() + 1e-5, f"{name}: {err:.3g} vs finite diff."


def test_gsplat_backend_matches_cpu():
    """Parity with gsplat on a GPU machine (alpha_max 0.999 on both sides, gsplat's clamp)."""
    if not torch.cuda.is_available():
        pytest.skip("no CUDA device: the gsplat backend is checked on GPU machines only")
    pytest.importorskip("gsplat", reason="gsplat is not installed (pip install 'gush3r[gpu]')")
    s = RasterConfig(alpha_max=0.999)
    cam = rotated_camera(128, 96, 18)
    g = random_scene(5000, 18, 3, world_c2w=cam.c2w)
    a = rasterize(g, cam, backend="cpu", settings=s)
    b = rasterize(g.to(device="cuda"), cam.to(device="cuda"), backend="gsplat", settings=s)
    for name in ("rgb", "depth", "alpha"):
        err = (getattr(a, name) - getattr(b, name).cpu()).abs()
        assert err.mean() < 1e-4 and err.max() < 2e-2, name


def test_extreme_gaussians_stay_finite():
    """Means far beyond the frustum's sides and enormous scales (radii past the int range)."""
    cam = rotated_camera(40, 30, 19)
    base = random_scene(300, 19, 1, world_c2w=cam.c2w)
    n = 6
    means = torch.tensor([[1e4, 0.0, 0.0101], [-1e6, 3e5, 0.02], [0.0, 0.0, 1e9],
                          [0.1, 0.1, 3.0], [2e3, -2e3, 1.0], [0.0, 0.0, 0.0105]])
    means = means @ cam.c2w[:3, :3].T + cam.c2w[:3, 3]
    scales = torch.tensor([[1e4, 1e4, 1e4], [1e5, 1.0, 1e5], [1e8, 1e8, 1e8],
                           [1e-6, 1e-6, 1e-6], [5e3, 5e3, 5e3], [2.0, 2.0, 2.0]])
    extreme = Gaussians(means, torch.tensor([[1.0, 0, 0, 0]]).repeat(n, 1), scales,
                        torch.full((n,), 0.5), torch.rand(n, 4, 3) * 0.2)
    g = leaf_copy(Gaussians.cat([base, extreme]))
    out = rasterize(g, cam, backend="cpu")
    for name in ("rgb", "depth", "alpha"):
        assert torch.isfinite(getattr(out, name)).all(), name
    ref = rasterize(g, cam, backend="reference")
    for name in ("rgb", "alpha"):
        assert (getattr(out, name).double() - getattr(ref, name)).abs().max() <= 1e-4, name
    # a splat 1e9 m away: float32 depth is exact to ~1e-7 relative per step, not to 1e-4 m,
    # and a build without FMA (GUSH3R_CPU_ARCH='') rounds its sums to about 2e-5
    rel = (out.depth.double() - ref.depth).abs() / ref.depth.abs().clamp_min(1.0)
    assert rel.max() <= 5e-5
    (out.rgb.sum() + out.depth.sum() + out.alpha.sum()).backward()
    for f in FIELDS:
        assert torch.isfinite(getattr(g, f).grad).all(), f


def test_lowered_alpha_min_matches_reference():
    """With alpha_min below opacity/255.8 the 3.33-sigma cap cuts splats at tile edges."""
    cam = rotated_camera(80, 64, 23)
    g = random_scene(600, 23, 1, world_c2w=cam.c2w)
    g = g.replace(opacities=g.opacities.clamp_min(0.5))
    s = RasterConfig(alpha_min=1e-4)
    weights = loss_weights(64, 80, 23)
    knife = knife_edges(g, cam, s)
    weights = off_knife_edges(weights, knife)
    bg = torch.tensor([0.4, 0.4, 0.4])
    leaves_c, leaves_r = leaf_copy(g), leaf_copy(g, torch.float64)
    out_c = rasterize(leaves_c, cam, backend="cpu", settings=s, background=bg)
    out_r = rasterize(leaves_r, cam, backend="reference", settings=s, background=bg.double())
    assert_images_close(out_c, out_r, knife=knife)
    for out in (out_c, out_r):
        wr, wd, wa = (w.to(out.rgb.dtype) for w in weights)
        ((out.rgb * wr).sum() + (out.depth * wd).sum() + (out.alpha * wa).sum()).backward()
    assert_grads_close({f: getattr(leaves_c, f).grad for f in FIELDS},
                       {f: getattr(leaves_r, f).grad for f in FIELDS})


def test_zero_quaternion_is_rejected():
    cam = rotated_camera(8, 8, 24)
    g = random_scene(10, 24, 0)
    q = g.quats.clone()
    q[4] = 0
    with pytest.raises(ValueError, match="zero quaternion at index 4"):
        rasterize(g.replace(quats=q), cam)


def test_extension_rejects_wrong_inputs():
    from gush3r.render._extension import load_extension

    ext = load_extension()
    m2 = torch.zeros(3, 2, dtype=torch.float64)
    with pytest.raises(RuntimeError, match="means2d must be float32"):
        ext.bin_gaussians(m2, torch.zeros(3), torch.zeros(3, 2, dtype=torch.int32), 8, 8)
    g = random_scene(4, 25, 1)
    cam = rotated_camera(8, 8, 25)
    with pytest.raises(RuntimeError, match="sh_degree must be in 0..3"):
        ext.project_forward(g.means, g.quats, g.scales, g.opacities, g.sh, cam.viewmat, cam.K,
                            8, 8, 2, 0.3, 0.01, 1e10, 1 / 255)


def test_knife_edge_pixels_flag_threshold_decisions():
    """A Gaussian whose alpha at one pixel is alpha_min to 1e-9 is flagged there; 1 % more
    opacity moves it off the edge; an early stop right at T_min is flagged too."""
    from gush3r.render.reference import project_reference

    cam = rotated_camera(32, 32, 31)
    f64 = torch.float64
    means = (torch.tensor([[0.05, -0.03, 3.0]], dtype=f64) @ cam.c2w[:3, :3].T.to(f64)
             + cam.c2w[:3, 3].to(f64))
    quats = torch.nn.functional.normalize(torch.randn(1, 4, generator=torch.Generator()
                                                      .manual_seed(31), dtype=f64), dim=-1)
    scales = torch.tensor([[0.3, 0.2, 0.25]], dtype=f64)
    view, K = cam.viewmat.to(f64), cam.K.to(f64)
    s = DEFAULT_SETTINGS
    m2, conic, _, _, _ = project_reference(means, quats, scales, torch.ones(1, dtype=f64), view,
                                           K, 32, 32, s)
    px, py = int(m2[0, 0]) + 3, int(m2[0, 1]) + 1  # a pixel on the flank
    d = m2[0] - torch.tensor([px + 0.5, py + 0.5], dtype=f64)
    sigma = 0.5 * (conic[0, 0, 0] * d[0] ** 2 + conic[0, 1, 1] * d[1] ** 2) \
        + conic[0, 0, 1] * d[0] * d[1]
    assert 0.5 < sigma.item() < 5.5, "the probe pixel must lie on the Gaussian's flank"
    at_edge = (s.alpha_min * torch.exp(sigma)).reshape(1)
    mask = knife_edge_pixels(means, quats, scales, at_edge, view, K, 32, 32, s)
    assert mask[py, px] and mask.sum() <= 4
    off = knife_edge_pixels(means, quats, scales, at_edge * 1.01, view, K, 32, 32, s)
    assert not off.any()
    # transmittance: alpha 1 - T_min at the centre pixel of an opaque splat stops exactly there
    s2 = RasterConfig(transmittance_min=0.25)
    c = m2[0].floor().long()
    d = m2[0] - (c.to(f64) + 0.5)
    sigma_c = 0.5 * (conic[0, 0, 0] * d[0] ** 2 + conic[0, 1, 1] * d[1] ** 2) \
        + conic[0, 0, 1] * d[0] * d[1]
    stop = (0.75 * torch.exp(sigma_c)).reshape(1)
    assert stop.item() <= 1.0
    mask = knife_edge_pixels(means, quats, scales, stop, view, K, 32, 32, s2)
    assert mask[c[1], c[0]]


@pytest.mark.parametrize("field,index,value", [
    ("means", 0, float("nan")), ("means", 39999, float("-inf")), ("quats", 17000, float("nan")),
    ("scales", 20000, float("inf")), ("scales", 5, 0.0), ("scales", 33333, -1e-30),
    ("opacities", 16384, float("nan")), ("opacities", 2, -1e-7), ("opacities", 39998, 1.0001),
    ("sh", 25000, float("inf")), ("quats", 12345, 0.0),
])
def test_the_fast_value_check_finds_each_bad_value(field, index, value):
    """The extension's one-pass check (used by rasterize before the named torch checks) finds
    one bad value among 40k Gaussians, wherever its parallel chunk puts it."""
    from gush3r.render._extension import load_extension

    ext = load_extension()
    g = random_scene(40000, 33, 3)
    g = g.replace(opacities=g.opacities.clone().index_fill_(0, torch.tensor([0, 1]), 0.0)
                  .index_fill_(0, torch.tensor([2, 3]), 1.0))  # the bounds themselves are fine
    args = [getattr(g, f) for f in FIELDS]
    assert ext.all_valid(*args)
    bad = getattr(g, field).clone()
    if field == "quats" and value == 0.0:
        bad[index] = 0.0  # the whole quaternion
    else:
        bad.view(bad.shape[0], -1)[index, -1] = value
    assert not ext.all_valid(*[bad if f == field else getattr(g, f) for f in FIELDS])


def test_one_thread_fallback_renders_the_same_bits():
    """While the machine is busy the loops run on the calling thread (parallel.h): the images
    and every gradient are bit-identical to the multi-threaded run's."""
    from gush3r.render._extension import load_extension

    ext = load_extension()
    cam = rotated_camera(80, 64, 41)
    g = random_scene(3000, 41, 3, world_c2w=cam.c2w)
    weights = loss_weights(64, 80, 41)
    bg = torch.tensor([0.3, 0.2, 0.1])
    ext.run_serially_for(0.0)
    out_p, g_p = render_and_grad(g, cam, "cpu", weights, bg)
    ext.run_serially_for(60.0)
    try:
        assert ext.parallel_state()[1] > 50.0
        out_s, g_s = render_and_grad(g, cam, "cpu", weights, bg)
    finally:
        ext.run_serially_for(0.0)
    assert ext.parallel_state()[1] == 0.0
    for name in ("rgb", "depth", "alpha"):
        assert torch.equal(getattr(out_p, name), getattr(out_s, name)), name
    for name in g_p:
        assert torch.equal(g_p[name], g_s[name]), name

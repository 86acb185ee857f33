"""Test-time refinement (gush3r.stream.refine, gush3r refine, reconstruct --refine, eval nvs
--refine): the loss and the SE(3) correction against float64 references, the scene kept off
the human pixels, density control bounded by the cap, interruption, the result's files."""

from __future__ import annotations

import json

import pytest
import torch

from gush3r.camera import Camera
from gush3r.eval.metrics import psnr, ssim
from gush3r.gaussians import Gaussians
from gush3r.render import rasterize
from gush3r.stream.reconstruction import Reconstruction, pack_mask, unpack_mask
from gush3r.stream.refine import (
    DiskFrames,
    RefineConfig,
    TensorFrames,
    _move,
    _Refiner,
    next_step_fits,
    photometric_loss,
    refine,
    refined_label,
    run_refinement,
    se3_exp,
    working_camera,
)


def _camera(W=48, H=32, x=0.0) -> Camera:
    K = torch.tensor([[40.0, 0, W / 2], [0, 40.0, H / 2], [0, 0, 1]])
    c2w = torch.eye(4)
    c2w[0, 3] = x
    return Camera(K, c2w, W, H)


def _scene(n=400, seed=0, x_range=(-0.6, 0.6)) -> Gaussians:
    g = torch.Generator().manual_seed(seed)
    means = torch.stack([torch.empty(n).uniform_(*x_range, generator=g),
                         torch.empty(n).uniform_(-0.4, 0.4, generator=g),
                         torch.empty(n).uniform_(1.8, 2.2, generator=g)], -1)
    sh = torch.randn(n, 4, 3, generator=g) * 0.3
    return Gaussians(means=means, quats=torch.randn(n, 4, generator=g),
                     scales=torch.full((n, 3), 0.03), opacities=torch.full((n,), 0.8), sh=sh)


def _rec(g: Gaussians, cams: list[Camera], masks=None) -> Reconstruction:
    rec = Reconstruction(1, voxel_size=1e-4)
    rec.scene_map.merge(g, torch.ones(g.num))
    for i, c in enumerate(cams):
        rec.add_frame(c, [], None if masks is None else masks[i])
    return rec


def _targets(g: Gaussians, cams: list[Camera]) -> TensorFrames:
    with torch.no_grad():
        return TensorFrames({i: rasterize(g, c, mode="rgb", background=torch.zeros(3)).rgb
                             .clamp(0, 1) for i, c in enumerate(cams)})


# -- numerics -----------------------------------------------------------------------------------
def test_photometric_loss_is_3dgs_l1_and_dssim_over_the_mask():
    g = torch.Generator().manual_seed(1)
    a, b = torch.rand(20, 24, 3, generator=g), torch.rand(20, 24, 3, generator=g)
    m = torch.rand(20, 24, generator=g) > 0.4
    l1 = (a.double() - b.double()).abs().mean(-1)[m].mean()
    want = 0.8 * l1 + 0.2 * (1 - ssim(a.double(), b.double(), m))
    assert float(photometric_loss(a, b, m, 0.2)) == pytest.approx(float(want), rel=1e-5)
    full = 0.8 * (a - b).abs().mean() + 0.2 * (1 - ssim(a, b))
    assert float(photometric_loss(a, b, None)) == pytest.approx(float(full), rel=1e-5)
    assert float(photometric_loss(a, b, torch.zeros(20, 24, dtype=torch.bool))) == 0.0


def test_se3_exp_is_the_rigid_motion_of_its_twist_and_differentiable():
    g = torch.Generator().manual_seed(2)
    xi = torch.randn(6, generator=g, dtype=torch.float64) * 0.3
    E = se3_exp(xi)
    w, v = xi[:3], xi[3:]
    th = w.norm()
    k = w / th
    Kx = torch.tensor([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]], dtype=xi.dtype)
    R = torch.eye(3, dtype=xi.dtype) + th.sin() * Kx + (1 - th.cos()) * Kx @ Kx
    V = (torch.eye(3, dtype=xi.dtype) + (1 - th.cos()) / th * Kx
         + (th - th.sin()) / th * Kx @ Kx)
    torch.testing.assert_close(E[:3, :3], R, atol=1e-10, rtol=0)
    torch.testing.assert_close(E[:3, 3], V @ v, atol=1e-10, rtol=0)
    torch.testing.assert_close(E[3], torch.tensor([0, 0, 0, 1.0], dtype=xi.dtype))
    assert torch.autograd.gradcheck(lambda x: se3_exp(x), (xi.clone().requires_grad_(),))


def test_moving_gaussians_matches_the_rigid_transform():
    g = _scene(50, seed=3).to(dtype=torch.float64)
    A = se3_exp(torch.tensor([0.1, -0.2, 0.05, 0.3, -0.1, 0.2], dtype=torch.float64))
    got, want = _move(g, A), g.transform(A, rotate_sh=False)
    torch.testing.assert_close(got.means, want.means)
    torch.testing.assert_close(got.quats * got.quats[:, :1].sign(),
                               want.quats * want.quats[:, :1].sign())


def test_masks_pack_and_unpack():
    m = torch.rand(7, 13, generator=torch.Generator().manual_seed(4)) > 0.5
    torch.testing.assert_close(unpack_mask(pack_mask(m), 13, 7), m)
    with pytest.raises(ValueError, match="cannot hold"):
        unpack_mask(pack_mask(m), 130, 7)


def test_disk_frames_round_trip_and_clean_up():
    im = torch.rand(6, 5, 3, generator=torch.Generator().manual_seed(5))
    with DiskFrames.from_images([(3, im)]) as d:
        assert d.frames() == [3]
        assert (d.image(3) - im).abs().max() <= 0.5 / 255 + 1e-6
        folder = d.folder
        with pytest.raises(KeyError, match="frame 4"):
            d.image(4)
    assert not folder.exists()


# -- the optimisation ---------------------------------------------------------------------------
def test_refinement_fits_the_frames_and_the_result_saves_and_loads(tmp_path):
    true = _scene(seed=6)
    cams = [_camera(x=x) for x in (-0.1, 0.0, 0.1)]
    start = true.replace(sh=true.sh + 0.4 * torch.randn(true.sh.shape,
                                                        generator=torch.Generator()
                                                        .manual_seed(7)))
    rec = _rec(start, cams)
    frames = _targets(true, cams)
    rep = refine(rec, frames, RefineConfig(seconds=60, max_steps=60, densify_every=0),
                 progress=False)
    assert rep.stopped == "steps" and rep.steps == 60 and rep.frames == 3
    assert rep.psnr_after > rep.psnr_before + 3
    assert rec.refined["steps"] == 60 and rec.num_scene_gaussians == true.num
    out = rec.render(cams[1], background=torch.zeros(3)).rgb.clamp(0, 1)
    assert float(psnr(out, frames.image(1))) == pytest.approx(rep.psnr_after, abs=0.5)
    # the refined scene is the result's scene, in memory and in its files
    rec.save(tmp_path / "r")
    back = Reconstruction.load(tmp_path / "r")
    torch.testing.assert_close(back.scene_gaussians().sh, rec.scene_gaussians().sh)
    assert back.refined == rec.refined and "yes: 60 steps" in refined_label(back.refined)
    m = json.loads((tmp_path / "r" / "manifest.json").read_text())
    assert m["refined"]["psnr_after"] == pytest.approx(rep.psnr_after)
    assert "scene_refined.safetensors" in m["files"] and m["scene_gaussians"] == true.num
    assert refined_label(None).startswith("no")


def test_the_scene_is_not_trained_on_the_human_pixels():
    cam = _camera(64, 32)
    left = _scene(200, seed=8, x_range=(-0.7, -0.45))   # projects inside the left quarter
    right = _scene(200, seed=9, x_range=(0.25, 0.7))
    g = Gaussians.cat([left, right])
    mask = torch.zeros(32, 64, dtype=torch.bool)
    mask[:, :40] = True                                   # the "person": the left side
    rec = _rec(g, [cam], [mask])
    with torch.no_grad():
        z = left.means[:, 2]
        u = 40 * left.means[:, 0] / z + 32
    # 3 sigma (2 px) inside the mask, clear of the dilation (4 px) and the SSIM window (5 px)
    assert float(u.max()) + 2 < 40 + 4 - 5
    target = TensorFrames({0: torch.rand(32, 64, 3, generator=torch.Generator().manual_seed(1))})
    rep, st = run_refinement(rec, target, RefineConfig(seconds=60, max_steps=15,
                                                       densify_every=0), progress=False)
    assert rep.steps == 15
    # the Gaussians seen only through the mask did not move; the others did
    torch.testing.assert_close(st.scene.sh[:200], rec.scene_gaussians().sh[:200])
    torch.testing.assert_close(st.scene.means[:200], rec.scene_gaussians().means[:200])
    assert (st.scene.sh[200:] - rec.scene_gaussians().sh[200:]).abs().max() > 1e-3
    assert rec.refined is None  # run_refinement leaves the reconstruction as it was


def test_refinement_at_a_working_size_shrinks_frames_masks_and_cameras_alike():
    # the geometry of the test above at twice the size, refined at its size: the same rules
    K = torch.tensor([[80.0, 0, 64], [0, 80.0, 32], [0, 0, 1]])
    cam = Camera(K, torch.eye(4), 128, 64)
    left = _scene(200, seed=8, x_range=(-0.7, -0.45))
    right = _scene(200, seed=9, x_range=(0.25, 0.7))
    g = Gaussians.cat([left, right])
    mask = torch.zeros(64, 128, dtype=torch.bool)
    mask[:, :80] = True
    rec = _rec(g, [cam], [mask])
    big = torch.rand(64, 128, 3, generator=torch.Generator().manual_seed(1))
    cfg = RefineConfig(seconds=60, max_steps=15, densify_every=0, working_size=64)
    rep, st = run_refinement(rec, TensorFrames({0: big}), cfg, progress=False)
    assert rep.size == [64, 32] and rep.steps == 15
    torch.testing.assert_close(st.scene.sh[:200], rec.scene_gaussians().sh[:200])
    assert (st.scene.sh[200:] - rec.scene_gaussians().sh[200:]).abs().max() > 1e-3
    # what a step sees: the frame averaged 2x2, the mask by area, the camera halved
    yy, xx = torch.meshgrid(torch.arange(64.0), torch.arange(128.0), indexing="ij")
    smooth = torch.stack([xx / 128, yy / 64, 0.5 + 0.3 * torch.sin(xx / 9 + yy / 7)], -1)
    r = _Refiner(rec, TensorFrames({0: smooth}), cfg)
    want = smooth.reshape(32, 2, 64, 2, 3).mean((1, 3))
    torch.testing.assert_close(r.image(0)[1:-1, 1:-1], want[1:-1, 1:-1], atol=5e-3, rtol=0)
    m, _ = r.masks(0)
    assert m.shape == (32, 64) and bool(m[:, :40].all()) and not bool(m[:, 40:].any())
    torch.testing.assert_close(r.camera(0).K, cam.scaled(0.5).K)
    # at its own size (None) or a larger working size nothing shrinks
    for ws in (None, 512):
        assert _Refiner(rec, TensorFrames({0: big}),
                        RefineConfig(working_size=ws)).camera(0).width == 128
    with pytest.raises(ValueError, match="working_size"):
        RefineConfig(working_size=8)


def test_working_camera_rounds_as_camera_scaled_does():
    K = torch.tensor([[500.0, 0, 512], [0, 500.0, 2.5], [0, 0, 1]], dtype=torch.float64)
    cam = Camera(K, torch.eye(4, dtype=torch.float64), 1024, 5)
    w = working_camera(cam, 512)
    # 2.5 rows round half up (Python's round would give 2), K by the exact ratios, float32
    assert (w.width, w.height) == (512, 3) and w.K.dtype == torch.float32
    torch.testing.assert_close(w.K, (K * torch.tensor([0.5, 0.6, 1.0], dtype=torch.float64)
                                     [:, None]).float())
    wide = Camera(K, torch.eye(4, dtype=torch.float64), 768, 400)
    assert (working_camera(wide, 512).width, working_camera(wide, 512).height) == (512, 267)
    for ws in (None, 1024, 4096):  # no larger than the frame: as it is, in float32
        same = working_camera(cam, ws)
        assert (same.width, same.height) == (1024, 5) and same.K.dtype == torch.float32


def test_a_step_that_would_overrun_the_budget_is_not_started(monkeypatch):
    assert next_step_fits(0.0, 2.0, [], 1.5) and not next_step_fits(0.6, 2.0, [], 1.5)
    # the median of the last five steps: one slow step does not stop it, three do
    assert next_step_fits(7.0, 10.0, [1, 1, 1, 1, 9], 0.1)
    assert not next_step_fits(7.0, 10.0, [1, 1, 9, 9, 9], 0.1)
    # a fake clock: each step takes 1.5 s, the set-up 1 s, the probes nothing
    now = [0.0]
    real_init, real_step = _Refiner.__init__, _Refiner.step

    def init(self, *a, **k):
        real_init(self, *a, **k)
        now[0] += 1.0

    def step(self, t):
        now[0] += 1.5
        return real_step(self, t)

    monkeypatch.setattr(_Refiner, "__init__", init)
    monkeypatch.setattr(_Refiner, "step", step)
    true = _scene(100, seed=14)
    cams = [_camera()]
    rep, _ = run_refinement(_rec(true, cams), _targets(true, cams),
                            RefineConfig(seconds=10, densify_every=0), progress=False,
                            clock=lambda: now[0])
    # set-up 1 s + 6 steps = 10 s; the first step's guess (three probe renders) was 0 s
    assert rep.steps == 6 and rep.seconds == pytest.approx(10.0) and rep.stopped == "time"
    now[0] = 0.0
    rep, _ = run_refinement(_rec(true, cams), _targets(true, cams),
                            RefineConfig(seconds=2, densify_every=0), progress=False,
                            clock=lambda: now[0])
    assert rep.steps == 0 or rep.seconds <= 2.5  # the first step is guessed, then measured
    assert rep.steps <= 1


def test_density_control_prunes_and_never_passes_the_cap():
    true = _scene(300, seed=10)
    g = true.replace(opacities=true.opacities.clone())
    g.opacities[:20] = 0.001  # below 3DGS's prune threshold
    cams = [_camera(x=x) for x in (-0.1, 0.1)]
    rec = _rec(g, cams)
    cfg = RefineConfig(seconds=60, max_steps=30, densify_every=5, densify_from=5,
                       densify_grad=0.0, max_gaussians=330)
    rep, st = run_refinement(rec, _targets(true, cams), cfg, progress=False)
    assert rep.densified["pruned"] >= 20
    assert rep.densified["cloned"] + rep.densified["split"] > 0
    assert max(row[4] for row in rep.curve) <= 330 and st.scene.num <= 330


def test_camera_corrections_recover_a_shifted_camera():
    true = _scene(500, seed=11)
    cams = [_camera(x=0.0), _camera(x=0.1)]
    frames = _targets(true, cams)
    wrong = [cams[0], _camera(x=0.13)]  # the second camera is 3 cm off
    rec = _rec(true, wrong)
    cfg = RefineConfig(seconds=60, max_steps=80, cameras=True, scene=False, people=False,
                       lr_camera_translation=2e-2, lr_camera_rotation=1e-3, lambda_dssim=0.0)
    rep, st = run_refinement(rec, frames, cfg, progress=False)
    x = float(st.frames[1].camera.c2w[0, 3])
    assert abs(x - 0.1) < 0.01, x
    assert float(st.frames[0].camera.c2w[0, 3]) == 0.0  # the anchor
    assert rep.psnr_after > rep.psnr_before


def test_an_interruption_keeps_the_state_so_far():
    true = _scene(seed=12)
    cams = [_camera()]
    rec = _rec(true.replace(sh=true.sh * 0.2), cams)

    def stop(_seconds, _state):
        raise KeyboardInterrupt

    rep = refine(rec, _targets(true, cams), RefineConfig(seconds=60, densify_every=0),
                 progress=False, checkpoints=[1e-9], on_checkpoint=stop)
    # the checkpoint runs before the first step of its second; the stop is kept, not raised
    assert rep.stopped == "interrupted" and rec.refined["stopped"] == "interrupted"


def test_bad_settings_and_frames_are_named():
    with pytest.raises(ValueError, match="seconds"):
        RefineConfig(seconds=0)
    with pytest.raises(ValueError, match="nothing to refine"):
        RefineConfig(scene=False, people=False)
    rec = _rec(_scene(20), [_camera()])
    with pytest.raises(ValueError, match="none of the reconstruction's 1 frames"):
        refine(rec, TensorFrames({}), progress=False)
    with pytest.raises(ValueError, match="frame 0's image is"):
        refine(rec, TensorFrames({0: torch.zeros(5, 5, 3)}), progress=False)


# -- people, the stream, the command line -------------------------------------------------------
@pytest.fixture(scope="module")
def people_rec(tmp_path_factory):
    """A two-frame stream of the demo sequence's people (oracle prior, random decoders)."""
    pytest.importorskip("anny")
    from gush3r.body import AnnyBody
    from gush3r.data.sequence import Sequence
    from gush3r.data.synth import generate_sequence
    from gush3r.decoders import (
        HumanDecoderConfig,
        HumanGaussianDecoder,
        SceneDecoderConfig,
        SceneGaussianDecoder,
    )
    from gush3r.foundation import Human3R, StreamConfig
    from gush3r.stream import OraclePrior, StreamingReconstructor

    torch.manual_seed(0)
    tiny = Human3R.from_preset("tiny", StreamConfig(image_size=96))
    body = AnnyBody()
    path = generate_sequence(tmp_path_factory.mktemp("ref") / "s", num_frames=2, width=96,
                             height=64, seed=5, people=(1, 1), body=body, scene_kind="room")
    seq = Sequence(path)
    sd = SceneGaussianDecoder(SceneDecoderConfig.for_foundation(tiny.cfg))
    hd = HumanGaussianDecoder(HumanDecoderConfig.for_foundation(tiny.cfg))
    stream = StreamingReconstructor(OraclePrior(seq, tiny, body), sd, hd, body_model=body)
    for i in range(2):
        stream.step(i)
    return stream, seq


def test_people_are_refined_with_bounded_offsets_and_posed_with_them(people_rec):
    stream, seq = people_rec
    rec = stream.reconstruction
    assert rec.frame(0).human_mask is not None  # the stream keeps the prior's masks
    frames = TensorFrames({t: seq.frame(t).rgb.float() for t in range(2)})
    cfg = RefineConfig(seconds=60, max_steps=6, scene=False, densify_every=0,
                       lr_offsets=1e-2)
    rep, st = run_refinement(rec, frames, cfg, progress=False)
    (tid,) = rec.tracks
    canon, off = st.tracks[tid]
    assert 0 < float(off.abs().max()) <= cfg.max_offset
    assert (canon.sh - rec.canonical(tid).sh).abs().max() > 0
    before = rec.humans_at(0)[tid].means
    rec.set_refined(st.scene, st.tracks, st.frames, {"steps": rep.steps})
    after = rec.humans_at(0)[tid].means
    moved = (after - before).norm(dim=-1)
    # each component is bounded (tanh), skinned by a near-rigid transform
    assert 0 < float(moved.max()) <= 3 ** 0.5 * cfg.max_offset * 1.05
    # a refined reconstruction is not a map the stream can add to
    with pytest.raises(ValueError, match="was refined"):
        stream.step(1)


def test_gush3r_refine_writes_a_new_folder_and_in_place(demo_dir, tmp_path, capsys):
    import shutil

    from gush3r.cli import main
    from gush3r.io.jsonfile import read_json

    src = tmp_path / "rec"
    shutil.copytree(demo_dir / "reconstruction", src)
    before = read_json(src / "summary.json")
    new = tmp_path / "refined"
    assert main(["refine", str(src), "--seconds", "3", "--out", str(new), "--no-progress"]) == 0
    said = capsys.readouterr().out
    assert "gush3r refine:" in said
    # the plan came first: the budget, the working size, what the videos will cost
    plan = said.split("\n")[0]
    assert plan.startswith("refine: 3 s of optimisation on 6 frames at 256x192; then the "
                           "videos: about") and "--no-videos skips them" in plan
    s = read_json(new / "summary.json")
    assert s["refine"]["steps"] > 0 and s["complete"] and s["frames"] == before["frames"]
    assert (new / "render_input.mp4").is_file() and (new / "scene_refined.safetensors").is_file()
    assert read_json(src / "summary.json").get("refine") is None  # the source is untouched
    assert main(["info", str(new)]) == 0
    assert "refined: yes" in capsys.readouterr().out
    from gush3r.viewer import ReconstructionViewer, ViewerConfig

    assert ReconstructionViewer(new, ViewerConfig(port=0)).refined_text().startswith(
        "refined: yes")
    # in place: the same folder, refined, its outputs written again
    assert main(["refine", str(src), "--seconds", "3", "--no-progress"]) == 0
    assert read_json(src / "manifest.json")["refined"]["steps"] > 0
    assert read_json(src / "summary.json")["refine"]["steps"] > 0
    assert main(["refine", str(tmp_path / "nothing"), "--no-progress"]) == 2


def test_ctrl_c_during_gush3r_refine_writes_the_state_so_far(demo_dir, tmp_path, monkeypatch):
    import shutil

    import gush3r.stream.refine as refine_module
    from gush3r.app.refine import refine_result
    from gush3r.io.jsonfile import read_json

    src = tmp_path / "rec"
    shutil.copytree(demo_dir / "reconstruction", src)
    real = refine_module._Refiner.step
    calls = []

    def step(self, t):
        calls.append(t)
        if len(calls) == 4:
            raise KeyboardInterrupt
        return real(self, t)

    monkeypatch.setattr(refine_module._Refiner, "step", step)
    notes = []
    summary = refine_result(src, seconds=60, out=tmp_path / "out", progress=False,
                            log=notes.append)
    assert summary["refine"]["stopped"] == "interrupted" and summary["refine"]["steps"] == 3
    assert any("interrupted after 3 steps" in n for n in notes)
    assert read_json(tmp_path / "out" / "manifest.json")["refined"]["steps"] == 3
    assert not list(tmp_path.glob(".out.*"))  # no partial folder left beside it


def test_reconstruct_with_refine_writes_a_refined_result(demo_frames, tmp_path):
    from gush3r.cli import main
    from gush3r.io.jsonfile import read_json
    from gush3r.stream import Reconstruction

    out = tmp_path / "rec"
    assert main(["reconstruct", str(demo_frames), "--out", str(out), "--refine", "2",
                 "--no-videos", "--no-progress"]) == 0
    s = read_json(out / "summary.json")
    assert s["settings"]["refine"] == 2 and s["refine"]["steps"] > 0
    assert s["refine"]["seconds"] <= s["refine"]["wall_seconds"]  # (the budget: a fake clock)
    rec = Reconstruction.load(out)
    assert rec.refined["steps"] == s["refine"]["steps"]
    assert rec.frame(0).human_mask is not None  # the prior's masks are in the chunks
    assert s["scene_gaussians"] == rec.num_scene_gaussians
    from gush3r.app import ReconstructConfig

    with pytest.raises(ValueError, match="--refine"):
        ReconstructConfig(refine=-1)


def test_gush3r_refine_at_a_working_size_without_videos(demo_dir, tmp_path, capsys):
    import shutil

    from gush3r.cli import main
    from gush3r.io.jsonfile import read_json

    src = tmp_path / "rec"
    shutil.copytree(demo_dir / "reconstruction", src)
    new = tmp_path / "small"
    assert main(["refine", str(src), "--seconds", "3", "--out", str(new), "--working-size",
                 "128", "--no-videos", "--no-progress"]) == 0
    plan = capsys.readouterr().out.split("\n")[0]
    assert plan == ("refine: 3 s of optimisation on 6 frames at 128x96; then the outputs (no "
                    "videos: a few seconds)")
    s = read_json(new / "summary.json")
    assert s["refine"]["size"] == [128, 96] and s["refine"]["videos_estimate_s"] == 0.0
    assert s["settings"]["videos"] is False and s["network_size"] == [256, 192]
    assert not (new / "render_input.mp4").exists() and not (new / "orbit.mp4").exists()
    # the refined scene renders at the network size as before (the same 3D Gaussians)
    from gush3r.stream import Reconstruction

    rec = Reconstruction.load(new)
    assert rec.render(rec.camera(0), 0).rgb.shape == (192, 256, 3)
    with pytest.raises(ValueError, match="working_size must be >= 16"):
        from gush3r.app.refine import refine_result

        refine_result(src, seconds=1, working_size=8, progress=False)


def test_refine_config_takes_the_working_size_from_the_run_or_the_caller():
    from gush3r.app import ReconstructConfig
    from gush3r.app.refine import refine_config

    assert refine_config(ReconstructConfig(), 5, cameras=False).working_size == 512
    assert refine_config(ReconstructConfig(refine_size=300), 5,
                         cameras=False).working_size == 300
    assert refine_config(ReconstructConfig(refine_size=0), 5, cameras=False).working_size \
        is None
    assert refine_config(ReconstructConfig(), 5, cameras=False,
                         working_size=0).working_size is None
    assert refine_config(ReconstructConfig(), 5, cameras=False,
                         working_size=64).working_size == 64
    for bad in (8, -1, True, 300.0):
        with pytest.raises(ValueError, match="--refine-size"):
            ReconstructConfig(refine_size=bad)


def test_outputs_plan_names_the_working_size_the_videos_and_their_cost(monkeypatch):
    from types import SimpleNamespace

    import gush3r.app.reconstruct_outputs as outputs
    import gush3r.app.videos as videos
    from gush3r.app import ReconstructConfig
    from gush3r.app.refine import outputs_plan

    K = torch.tensor([[400.0, 0, 384], [0, 400.0, 200], [0, 0, 1]])
    rec = _rec(_scene(50, seed=15), [Camera(K, torch.eye(4), 768, 400)] * 3)
    stream = SimpleNamespace(reconstruction=rec, prior=None)
    crop = {"source_size": [1920, 1080], "resized_size": [768, 432], "crop_box": [0, 16]}
    asked = []
    monkeypatch.setattr(outputs, "_network_crop", lambda s, f: crop)
    monkeypatch.setattr(videos, "video_seconds",
                        lambda r, n, m, c, size: asked.append((n, m, size)) or 100.0)
    cfg = RefineConfig(seconds=30)
    est, line = outputs_plan(stream, None, ReconstructConfig(), cfg)
    assert est == 100.0 and asked == [(3, 24, (1920, 1080))]
    assert line == ("refine: 30 s of optimisation on 3 frames at 512x267; then the videos: "
                    "about 100 s (render_input.mp4 and orbit.mp4, 3 + 24 frames rendered at "
                    "1920x1080); --video-size 540 makes them about 25 s, --no-videos skips "
                    "them")
    _, own = outputs_plan(stream, None, ReconstructConfig(orbit_frames=5),
                          RefineConfig(seconds=30, working_size=None, frames=2))
    assert own.startswith("refine: 30 s of optimisation on 2 frames at 768x400;")
    assert asked[-1] == (3, 5, (1920, 1080))
    est, off = outputs_plan(stream, None, ReconstructConfig(videos=False), cfg)
    assert est == 0.0 and off.endswith("then the outputs (no videos: a few seconds)")


def test_gush3r_refine_refuses_an_input_that_changed(demo_dir, tmp_path):
    import shutil

    from gush3r.app.refine import refine_result
    from gush3r.io.jsonfile import read_json, write_json

    src = tmp_path / "rec"
    shutil.copytree(demo_dir / "reconstruction", src)
    m = read_json(src / "manifest.json")
    m["meta"]["input_fingerprint"]["source_frames"] += 1  # as if a frame had been removed
    write_json(src / "manifest.json", m)
    before = sorted(p.name for p in src.iterdir())
    with pytest.raises(ValueError, match="has changed since .* nothing was written"):
        refine_result(src, seconds=1, progress=False)
    assert sorted(p.name for p in src.iterdir()) == before
    assert read_json(src / "manifest.json").get("refined") is None

"""The evaluation protocols: the frame rules, camera alignment, the network crop, and the NVS /
video-depth / speed protocols end to end on generated sequences (oracle and model priors),
with a colour-copy scene decoder whose renders must reproduce the ground truth (so a wrong
camera, alignment or crop fails), and the ``gush3r eval`` command."""

from __future__ import annotations

import json

import pytest
import torch

from gush3r.decoders.scene import PixelGaussians, SceneGaussianDecoder
from gush3r.eval.metrics import psnr
from gush3r.eval.nvs import NVSConfig, align_cameras, input_frames, nvs, windows
from gush3r.eval.speed import speed
from gush3r.eval.video_depth import video_depth
from gush3r.foundation.preprocess import NetworkCrop
from gush3r.rotation import quat_to_rotmat
from gush3r.sh import SH_C0
from gush3r.sim3 import sim3_to_matrix
from gush3r.stream.model import load_model
from gush3r.stream.reconstructor import StreamingReconstructor


def test_the_former_protocols_module_re_exports_the_moved_names():
    import gush3r.eval.nvs as nvs_module
    import gush3r.eval.protocols as protocols
    import gush3r.eval.speed as speed_module
    import gush3r.eval.video_depth as video_depth_module
    import gush3r.profiling as profiling

    homes = {"StageTimer": profiling, "speed": speed_module, "SPEED_STAGES": speed_module,
             "video_depth": video_depth_module}
    for name in protocols.__all__:
        assert getattr(protocols, name) is getattr(homes.get(name, nvs_module), name)


def test_windows_and_input_frames_rule():
    assert windows(10, 32) == [(0, 10)]
    assert windows(70, 32) == [(0, 32), (32, 32)]
    assert windows(70, 32, max_windows=1) == [(0, 32)]
    assert input_frames(0, 32, 4) == [0, 10, 21, 31]  # round(k * 31 / 3)
    assert input_frames(0, 6, 3) == [0, 3, 5]  # 2.5 rounds up
    assert input_frames(32, 32, 16)[1:3] == [34, 36]  # 2.07, 4.13
    assert input_frames(5, 3, 3) == [5, 6, 7]
    with pytest.raises(ValueError, match="cannot hold"):
        input_frames(0, 3, 4)
    with pytest.raises(ValueError, match="must exceed views"):
        NVSConfig(views=4, span=4)
    with pytest.raises(ValueError, match="body_source must be"):
        NVSConfig(body_source="smpl")


def _random_poses(n: int, gen: torch.Generator, line: bool = False) -> torch.Tensor:
    q = torch.randn(n, 4, generator=gen, dtype=torch.float64)
    c2w = torch.eye(4, dtype=torch.float64).repeat(n, 1, 1)
    c2w[:, :3, :3] = quat_to_rotmat(q / q.norm(dim=-1, keepdim=True))
    if line:
        c2w[:, :3, 3] = torch.linspace(0, 2, n, dtype=torch.float64)[:, None] * torch.tensor(
            [1.0, 0.3, -0.2], dtype=torch.float64)
    else:
        c2w[:, :3, 3] = torch.randn(n, 3, generator=gen, dtype=torch.float64)
    return c2w


@pytest.mark.parametrize("n", [2, 5])  # 2: the fewest input views a window has
@pytest.mark.parametrize("line", [False, True])
def test_align_cameras_recovers_a_similarity(line, n):
    g = torch.Generator().manual_seed(4 + line)
    pred = _random_poses(n, g, line)
    q = torch.randn(4, generator=g, dtype=torch.float64)
    R = quat_to_rotmat(q / q.norm())
    s, t = 1.7, torch.randn(3, generator=g, dtype=torch.float64)
    T = sim3_to_matrix(torch.tensor(s, dtype=torch.float64), R, t)
    gt = T @ pred
    gt[:, :3, :3] = R @ pred[:, :3, :3]  # rotations carry no scale
    s2, R2, t2 = align_cameras(pred, gt)
    assert abs(s2 - s) < 1e-9
    torch.testing.assert_close(R2, R, atol=1e-9, rtol=0)
    torch.testing.assert_close(t2, t, atol=1e-9, rtol=0)


@pytest.mark.parametrize("seed", range(5))
def test_align_cameras_rotation_is_the_chordal_mean(seed):
    # cameras a noisy similarity apart (orientations off by ~30 degrees each, centres by
    # 0.3): R maximises trace(R^T sum_i R_gt,i R_pred,i^T) over rotations, and s, t are the
    # least-squares fit of the centres given R
    g = torch.Generator().manual_seed(seed)
    pred = _random_poses(6, g)
    q = torch.randn(4, generator=g, dtype=torch.float64)
    Rw = quat_to_rotmat(q / q.norm())
    dq = torch.cat([torch.ones(6, 1, dtype=torch.float64),
                    0.25 * torch.randn(6, 3, generator=g, dtype=torch.float64)], -1)
    gt = pred.clone()
    gt[:, :3, :3] = quat_to_rotmat(dq / dq.norm(dim=-1, keepdim=True)) @ Rw @ pred[:, :3, :3]
    gt[:, :3, 3] = 1.3 * pred[:, :3, 3] @ Rw.T + 0.3 * torch.randn(6, 3, generator=g,
                                                                  dtype=torch.float64)
    s, R, t = align_cameras(pred, gt)
    assert 0.5 < s < 3 and float((R - Rw).abs().max()) > 1e-3  # a fit, not the truth
    M = (gt[:, :3, :3] @ pred[:, :3, :3].transpose(1, 2)).sum(0)
    torch.testing.assert_close(R.T @ R, torch.eye(3, dtype=torch.float64), atol=1e-12, rtol=0)
    assert abs(float(torch.linalg.det(R)) - 1) < 1e-12
    best = float((R * M).sum())
    for _ in range(200):
        w = 0.05 * torch.randn(3, generator=g, dtype=torch.float64)
        q = torch.cat([torch.ones(1, dtype=torch.float64), w / 2])
        Q = quat_to_rotmat(q / q.norm()) @ R
        assert float((Q * M).sum()) <= best + 1e-12
    cp, cg = pred[:, :3, 3] @ R.T, gt[:, :3, 3]

    def loss(scale, shift):
        return float(((scale * cp + shift - cg) ** 2).sum())

    for ds in (1e-4, -1e-4):
        assert loss(s, t) <= loss(s + ds, t)
    for _ in range(20):
        assert loss(s, t) <= loss(s, t + 1e-4 * torch.randn(3, generator=g,
                                                           dtype=torch.float64))


def test_align_cameras_static_camera_keeps_unit_scale():
    g = torch.Generator().manual_seed(7)
    pred = _random_poses(1, g).repeat(4, 1, 1)
    gt = pred.clone()
    gt[:, :3, 3] += torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64)
    s, R, t = align_cameras(pred, gt)
    assert s == 1.0
    torch.testing.assert_close(R, torch.eye(3, dtype=torch.float64), atol=1e-12, rtol=0)
    torch.testing.assert_close(t, torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64))
    with pytest.raises(ValueError, match=r"\(N, 4, 4\)"):
        align_cameras(pred[:, :3], gt[:, :3])


def test_network_crop_maps_ground_truth_into_network_pixels():
    g = torch.Generator().manual_seed(8)
    depth = torch.rand(60, 80, generator=g)
    crop = NetworkCrop(source_size=(60, 80), resized_size=(30, 40), crop_box=(4, 3),
                       size=(16, 32))
    out = crop.apply(depth)
    assert out.shape == (16, 32)
    # output pixel (r, c) = resized pixel (r + 3, c + 4) = source pixel 2 (r + 3), 2 (c + 4)
    assert out[5, 7] == depth[2 * (5 + 3) + 1, 2 * (7 + 4) + 1]
    with pytest.raises(ValueError, match="expected"):
        crop.apply(depth[:10])


@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    pytest.importorskip("anny")
    from gush3r.body import AnnyBody
    from gush3r.data.sequence import Sequence
    from gush3r.data.synth import generate_sequence

    root = tmp_path_factory.mktemp("evalseq")
    path = generate_sequence(root / "seq_a", num_frames=9, width=96, height=64, seed=21,
                             people=(1, 1), body=AnnyBody(), scene_kind="room", supersample=2)
    return root, Sequence(path)


class ColourCopyDecoder(SceneGaussianDecoder):
    """A scene decoder that copies the prior's image into opaque pixel-footprint Gaussians
    (what a perfect decoder of the input view does): renders then reproduce the frames."""

    def forward(self, prior) -> PixelGaussians:
        H, W = prior.size
        depth = prior.pts_self[0, ..., 2].clamp(min=1e-4)
        unit = (depth / prior.K[0, 0, 0])[..., None].expand(H, W, 3)
        rgb = prior.image[0].permute(1, 2, 0)
        sh = torch.zeros(H, W, (self.cfg.sh_degree + 1) ** 2, 3)
        sh[:, :, 0] = (rgb - 0.5) / SH_C0
        quats = torch.zeros(H, W, 4)
        quats[..., 0] = 1
        return PixelGaussians(means=prior.pts_world[0], quats=quats, scales=0.3 * unit,
                              opacities=torch.full((H, W), 0.99), sh=sh)


@pytest.fixture(scope="module")
def oracle_model():
    m = load_model(oracle=True, image_size=96)
    m.scene_decoder = ColourCopyDecoder(m.scene_decoder.cfg)
    return m


def test_nvs_with_a_colour_copy_decoder(synth, oracle_model, monkeypatch):
    import gush3r.eval.nvs as nvs_module

    _, seq = synth
    r = nvs(oracle_model, [seq], NVSConfig(views=4, span=9, body_source="gt"))
    (w,) = r["windows"]
    assert w["inputs"] == [0, 3, 5, 8] and abs(w["scale"] - 1) < 1e-6
    assert w["matched_people"] == 1 and w["tracks"] == 1
    assert r["input"]["scene"]["frames"] == 4 and r["target"]["full"]["frames"] == 5
    for kind in ("input", "target"):
        for region in ("full", "scene", "human"):
            assert all(v == v for v in r[kind][region].values())  # no NaN
    # the ground-truth camera after alignment renders what the reconstructor renders from its
    # own camera (an independent stream of the same frames)
    rec = StreamingReconstructor.from_model(oracle_model, oracle_model.prior_for(seq))
    cams = [rec.step(i).camera for i in w["inputs"]]
    for t, (i, row) in enumerate(zip(w["inputs"], w["frames"]["input"], strict=True)):
        out = rec.render(cams[t], t, background=torch.zeros(3))
        want = psnr(out.rgb.clamp(0, 1), seq.frame(i).rgb).item()
        assert row["frame"] == i and abs(row["full"]["psnr"] - want) < 1e-3
    # copied pixels land where they came from (blurred by the splats: the synthetic textures
    # are grainy) ...
    assert r["input"]["scene"]["psnr"] > 16 and r["input"]["scene"]["ssim"] > 0.65
    assert r["target"]["scene"]["psnr"] > 16 and r["target"]["scene"]["ssim"] > 0.65
    # ... and a camera alignment off by 5 degrees is seen
    real = nvs_module.align_cameras

    def off(pred, gt):
        s, R, t = real(pred, gt)
        a = torch.tensor(5.0, dtype=torch.float64).deg2rad()
        Rz = torch.eye(3, dtype=torch.float64)
        Rz[0, 0] = Rz[1, 1] = a.cos()
        Rz[0, 1], Rz[1, 0] = -a.sin(), a.sin()
        return s, Rz @ R, t

    monkeypatch.setattr(nvs_module, "align_cameras", off)
    bad = nvs(oracle_model, [seq], NVSConfig(views=4, span=9, body_source="gt"))
    assert bad["target"]["scene"]["ssim"] < r["target"]["scene"]["ssim"] - 0.1
    monkeypatch.setattr(nvs_module, "align_cameras", real)
    # the oracle's bodies are the ground truth: both body settings give the same renders
    r2 = nvs(oracle_model, [seq], NVSConfig(views=4, span=9, body_source="prior"))
    assert abs(r2["target"]["human"]["psnr"] - r["target"]["human"]["psnr"]) < 1e-3


def test_nvs_scores_each_refinement_budget_on_the_input_frames_only(synth, oracle_model):
    _, seq = synth
    with pytest.raises(ValueError, match="budgets"):
        NVSConfig(refine=(0.0,))
    r = nvs(oracle_model, [seq], NVSConfig(views=4, span=9, body_source="gt",
                                           refine=(1.0, 2.0)))
    (w,) = r["windows"]
    rows = w["refined"]
    assert [row["seconds"] for row in rows] == [1.0, 2.0]
    rep = rows[-1]["refine"]
    assert rep["frames"] == 4 and rep["steps"] > 0  # the 4 input frames, never the targets
    assert rep["psnr_after"] > rep["psnr_before"]
    assert rows[-1]["input"]["full"]["frames"] == 4 and rows[-1]["target"]["full"]["frames"] == 5
    assert [p["seconds"] for p in r["refined"]] == [1.0, 2.0]
    assert r["refined"][1]["input"]["full"]["psnr"] == rows[1]["input"]["full"]["psnr"]


def test_nvs_with_the_model_prior_runs(synth):
    _, seq = synth
    m = load_model(image_size=96)
    r = nvs(m, [seq], NVSConfig(views=3, span=6, body_source="prior"))
    assert r["target"]["full"]["frames"] == 3
    assert 0 < r["target"]["full"]["psnr"] < 60 and 0 <= r["target"]["full"]["lpips"] <= 2


def test_video_depth_oracle_prior_is_exact(synth, oracle_model):
    _, seq = synth
    r = video_depth(oracle_model, [seq], align="metric")
    assert r["prior"]["abs_rel"] < 1e-6 and r["prior"]["delta_1.25"] == 1.0
    assert r["prior"]["num_valid"] > 0.9 * 96 * 64 * 9
    assert r["render"]["abs_rel"] < 0.15  # opaque footprint Gaussians on the true surface


def _head_oracle_class():
    from gush3r.stream import OraclePrior

    class HeadOracle(OraclePrior):
        """The oracle prior with its people's head pixels filled in from their bodies: a
        perfect detector and body regressor, for the people metrics."""

        def step(self, index, state):
            pf, state = super().step(index, state)
            h = pf.humans
            if len(h):
                bm = self.body_model
                j = bm(h.body).joints[:, bm.joint_names.index("head")].double()
                K = pf.K[0].double()
                h.head_uv = torch.stack([K[0, 0] * j[:, 0] / j[:, 2] + K[0, 2],
                                         K[1, 1] * j[:, 1] / j[:, 2] + K[1, 2]], -1).float()
            return pf, state

    return HeadOracle


def test_video_depth_people_and_camera_metrics(synth, monkeypatch):
    from gush3r.stream.model import Gush3rModel

    _, seq = synth
    m = load_model(oracle=True, image_size=96)
    m.oracle = False  # score the people as if they came from a model
    head_oracle = _head_oracle_class()
    monkeypatch.setattr(Gush3rModel, "prior_for",
                        lambda self, s: head_oracle(s, self.prior, self.body_model))
    r = video_depth(m, [seq], align="metric", max_frames=4)
    people = r["people"]
    assert people["recall"] == 1.0 and people["precision"] == 1.0 and people["fn"] == 0
    assert people["matched"] == people["tp"] > 0
    assert people["mpjpe"] < 1e-2 and people["pve"] < 1e-2  # mm
    assert r["camera"]["ate"] < 1e-6 and r["camera"]["rpe_rot_deg"] < 1e-4


def test_video_depth_untrained_model_reports_instead_of_crashing(synth):
    _, seq = synth
    m = load_model(image_size=96, pretrained=False)
    r = video_depth(m, [seq], align="median", max_frames=3)
    assert r["settings"]["max_frames"] == 3
    assert "failed_sequences" in r["prior"]
    assert r["camera"]["ate"] >= 0 and r["camera"]["sequences"] == 1
    assert r["people"]["tp"] + r["people"]["fn"] == 3  # one visible person, 3 frames


def test_video_depth_prior_only_scores_the_same_prior(synth):
    _, seq = synth
    m = load_model(image_size=96, pretrained=False)
    full = video_depth(m, [seq], align="metric", max_frames=3)
    alone = video_depth(m, [seq], align="metric", max_frames=3, render=False)
    assert "render" not in alone and "render" in full
    for k in ("abs_rel", "delta_1.25", "rmse"):
        assert alone["prior"][k] == pytest.approx(full["prior"][k], rel=1e-6), k
    assert alone["camera"]["ate"] == pytest.approx(full["camera"]["ate"], rel=1e-6, abs=1e-9)
    assert alone["people"]["tp"] == full["people"]["tp"]


def test_speed_reports_every_stage(synth, oracle_model):
    _, seq = synth
    r = speed(oracle_model, seq, frames=3)
    st = r["seconds_per_frame"]
    assert set(st) == {"prior", "scene decoder", "filter+merge", "humans", "render", "total"}
    assert all(v >= 0 for v in st.values()) and st["total"] >= st["prior"]
    assert r["fps"] > 0 and r["peak_rss_mb"] > 0
    assert "step" not in vars(oracle_model.scene_decoder)  # wrappers removed


def test_gush3r_eval_writes_json_and_table(synth, tmp_path, capsys):
    from gush3r.cli import main

    root, _ = synth
    out = tmp_path / "res.json"
    code = main(["eval", "nvs", "--data", str(root), "--format", "synth", "--model", "tiny",
                 "--prior", "oracle", "--views", "3", "--span", "6", "--image-size", "96",
                 "--out", str(out)])
    assert code == 0
    data = json.loads(out.read_text())
    assert data["protocol"] == "nvs" and len(data["rows"]) == 1
    assert data["rows"][0]["settings"]["views"] == 3
    md = out.with_suffix(".md").read_text()
    assert "Human-Scene PSNR" in md and "+ GT prior" in md
    assert "Held-out views" in capsys.readouterr().out
    depth = ["eval", "depth", "--data", str(root), "--prior", "oracle", "--image-size", "96",
             "--max-frames", "3", "--align", "metric", "--out", str(out)]
    assert main(depth) == 2  # res.json exists: not replaced silently
    assert "--overwrite" in capsys.readouterr().err
    assert json.loads(out.read_text())["protocol"] == "nvs"
    code = main([*depth, "--overwrite"])
    assert code == 0 and "AbsRel" in out.with_suffix(".md").read_text()


def test_gush3r_eval_bad_input_is_named(tmp_path, capsys):
    from gush3r.cli import main

    code = main(["eval", "nvs", "--data", str(tmp_path / "nowhere"), "--out",
                 str(tmp_path / "r.json")])
    assert code == 2
    assert "nowhere" in capsys.readouterr().err
    assert not (tmp_path / "r.json").exists()


def test_oracle_prior_without_depth_is_refused(tmp_path):
    import numpy as np

    from gush3r.data.sequence import Sequence, SequenceMeta, SequenceWriter

    meta = SequenceMeta(num_frames=2, width=64, height=48, fps=30, body_model=None,
                        person_ids=[], source="test")
    rng = np.random.default_rng(3)
    K = np.array([[50.0, 0, 32], [0, 50, 24], [0, 0, 1]])
    with SequenceWriter(tmp_path / "nodepth", meta) as w:
        for _ in range(2):
            w.add_frame(rng.integers(0, 256, (48, 64, 3), dtype=np.uint8), np.zeros((48, 64)),
                        np.zeros((48, 64), dtype=np.int64), K, np.eye(4))
    m = load_model(oracle=True, image_size=64)
    with pytest.raises(ValueError, match="needs ground-truth depth"):
        m.prior_for(Sequence(tmp_path / "nodepth"))


def test_oracle_prior_with_another_body_model_is_refused(synth, monkeypatch):
    _, seq = synth
    m = load_model(oracle=True, image_size=64)
    monkeypatch.setattr(seq.meta, "body_model", "smpl")
    with pytest.raises(ValueError, match="'smpl', with the model's body model, 'anny'"):
        m.prior_for(seq)


def test_align_cameras_ignores_the_jitter_of_a_still_camera():
    g = torch.Generator().manual_seed(11)
    base = _random_poses(1, g)
    for _ in range(10):
        pred, gt = base.repeat(4, 1, 1), base.repeat(4, 1, 1)
        pred[:, :3, 3] += 0.002 * torch.randn(4, 3, generator=g, dtype=torch.float64)
        gt[:, :3, 3] += 0.002 * torch.randn(4, 3, generator=g, dtype=torch.float64)
        assert align_cameras(pred, gt)[0] == 1.0

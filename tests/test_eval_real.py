"""The real-footage protocol (gush3r.eval.real): its clip manifest, its metrics against
hand-made cases whose answer is known (a COLMAP-like reference built from a synthetic
sequence's true cameras, rotated, scaled and moved), and the whole protocol, COLMAP
included, on 8 frames of a shared real clip."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from gush3r.eval.clips import MANIFEST, Clip, find_clips, load_manifest
from gush3r.eval.colmap import ColmapConfig, ColmapReference
from gush3r.eval.real_metrics import (
    camera_metrics,
    camera_motion,
    depth_metrics,
    fit_reference_sim3,
    path_extent,
    people_metrics,
    relative_rotations,
)
from gush3r.eval.trajectory import ate as sim3_ate
from gush3r.eval.trajectory import rotation_angle_deg

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"
RUNNER = SHARED / "phalp-runner" / "runner.mp4"


def _rot(axis_angle) -> np.ndarray:
    """Rodrigues' formula: the rotation of an axis-angle vector."""
    w = np.asarray(axis_angle, dtype=np.float64)
    a = float(np.linalg.norm(w))
    if a < 1e-15:
        return np.eye(3)
    k = w / a
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(a) * Kx + (1 - math.cos(a)) * Kx @ Kx


def _path(n: int, rng: np.random.Generator) -> np.ndarray:
    """``(n, 4, 4)`` a camera that turns and moves."""
    P = np.tile(np.eye(4), (n, 1, 1))
    w = rng.normal(size=3)
    for i in range(n):
        P[i, :3, :3] = _rot(w / np.linalg.norm(w) * 0.08 * i + rng.normal(scale=0.01, size=3))
        P[i, :3, 3] = [0.3 * i, 0.05 * i * i, rng.normal(scale=0.1)]
    return P


def _similar(P: np.ndarray, s: float, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """The poses ``P`` in a world mapped by ``x -> s R x + t`` (what COLMAP's arbitrary world
    does to the same cameras)."""
    Q = P.copy()
    Q[:, :3, :3] = R @ P[:, :3, :3]
    Q[:, :3, 3] = s * P[:, :3, 3] @ R.T + t
    return Q


def _random_sim3(rng):
    return float(rng.uniform(0.2, 5.0)), _rot(rng.normal(size=3)), rng.normal(size=3) * 3


# -- cameras -------------------------------------------------------------------------------------


def test_camera_metrics_of_true_cameras_in_a_similar_world_are_zero():
    rng = np.random.default_rng(0)
    P = _path(12, rng)
    s, R, t = _random_sim3(rng)
    Q = _similar(P, s, R, t)
    m = camera_metrics(P, Q)
    assert m["rot_err_median_deg"] < 1e-6 and m["rot_err_max_deg"] < 1e-6
    assert m["ate"] < 1e-9 and m["ate_fraction"] < 1e-9
    assert m["scale"] == pytest.approx(s, rel=1e-9)
    total = float(rotation_angle_deg(torch.from_numpy(P[0, :3, :3].T @ P[-1, :3, :3])))
    assert total > 5
    assert m["total_rot_deg"] == pytest.approx(total, abs=1e-9)
    assert m["ref_total_rot_deg"] == pytest.approx(total, abs=1e-9)
    # the extent: the largest distance between two reference centres, by brute force
    c = Q[:, :3, 3]
    assert m["path_extent"] == pytest.approx(max(np.linalg.norm(a - b) for a in c for b in c))


def test_camera_metrics_measure_a_known_rotation_error():
    rng = np.random.default_rng(1)
    P = _path(9, rng)
    Q = _similar(P, *_random_sim3(rng))
    bad = P.copy()
    bad[4, :3, :3] = bad[4, :3, :3] @ _rot([0.0, math.radians(5.0), 0.0])  # frame 4 off by 5°
    m = camera_metrics(bad, Q)
    assert m["rot_err_max_deg"] == pytest.approx(5.0, abs=1e-6)
    assert m["rot_err_median_deg"] < 1e-6  # 7 of the 8 frames after the first are right
    # a camera that does not turn: its total is 0, the reference's is the truth's
    still = np.tile(np.eye(4), (9, 1, 1))
    still[:, :3, 3] = P[:, :3, 3]
    m = camera_metrics(still, Q)
    assert m["total_rot_deg"] < 1e-9
    assert m["ref_total_rot_deg"] == pytest.approx(
        float(rotation_angle_deg(torch.from_numpy(P[0, :3, :3].T @ P[-1, :3, :3]))), abs=1e-9)
    assert m["rot_err_max_deg"] == pytest.approx(m["ref_max_rot_deg"], abs=1e-9)


def test_camera_motion_of_a_known_path():
    rng = np.random.default_rng(5)
    P = _path(7, rng)
    m = camera_motion(P)
    angles = [float(rotation_angle_deg(torch.from_numpy(P[0, :3, :3].T @ p[:3, :3])))
              for p in P]
    steps = [float(rotation_angle_deg(torch.from_numpy(a[:3, :3].T @ b[:3, :3])))
             for a, b in zip(P[:-1], P[1:], strict=True)]
    assert m["total_rot_deg"] == pytest.approx(angles[-1], abs=1e-9) and angles[-1] > 5
    assert m["max_rot_deg"] == pytest.approx(max(angles), abs=1e-9)
    assert m["step_rot_median_deg"] == pytest.approx(float(np.median(steps)), abs=1e-9)
    assert m["path_extent"] == pytest.approx(path_extent(P)) and m["frames"] == 7
    still = np.tile(np.eye(4), (5, 1, 1))
    assert camera_motion(still)["total_rot_deg"] < 1e-9
    assert camera_motion(still)["path_extent"] == 0.0
    with pytest.raises(ValueError, match="at least 2"):
        camera_motion(still[:1])


def test_camera_ate_is_the_sim3_ate_over_the_extent():
    rng = np.random.default_rng(2)
    P = _path(10, rng)
    Q = _similar(P, *_random_sim3(rng))
    noisy = P.copy()
    noisy[:, :3, 3] += rng.normal(scale=0.2, size=(10, 3))
    m = camera_metrics(noisy, Q)
    want = sim3_ate(torch.from_numpy(noisy), torch.from_numpy(Q))
    assert m["ate"] == pytest.approx(want, rel=1e-9) and m["ate"] > 0
    assert m["ate_fraction"] == pytest.approx(want / path_extent(Q), rel=1e-9)
    # a reference that only turns has no path: the fraction is not a number
    turn = Q.copy()
    turn[:, :3, 3] = Q[0, :3, 3]
    assert math.isnan(camera_metrics(noisy, turn)["ate_fraction"])


def test_relative_rotations_and_bad_poses():
    rng = np.random.default_rng(3)
    P = _path(4, rng)
    rel = relative_rotations(P)
    assert np.allclose(rel[0], np.eye(3))
    assert np.allclose(rel[2], P[0, :3, :3].T @ P[2, :3, :3])
    bad = P.copy()
    bad[1, 0, 0] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        camera_metrics(bad, P)
    with pytest.raises(ValueError, match="at least 3"):
        camera_metrics(P[:2], P[:2])
    with pytest.raises(ValueError, match=r"\(F, 4, 4\)"):
        camera_metrics(P[:, :3], P[:, :3])


def test_fit_reference_sim3_recovers_the_similarity():
    rng = np.random.default_rng(4)
    P = _path(8, rng)
    s, R, t = _random_sim3(rng)
    Q = _similar(P, s, R, t)
    s2, R2, t2 = fit_reference_sim3(P, Q)
    assert s2 == pytest.approx(s, rel=1e-9)
    assert np.allclose(R2, R, atol=1e-9) and np.allclose(t2, t, atol=1e-8)
    # cameras that only turn: the centres fix no scale; given one (the depth's), R and t are
    # still recovered
    turn = P.copy()
    turn[:, :3, 3] = P[0, :3, 3]
    Qt = _similar(turn, s, R, t)
    s3, R3, t3 = fit_reference_sim3(turn, Qt, scale=s)
    assert s3 == s and np.allclose(R3, R, atol=1e-9) and np.allclose(t3, t, atol=1e-8)
    assert fit_reference_sim3(turn, Qt)[0] == 1.0  # no spread: scale 1, not a division by 0


# -- depth ---------------------------------------------------------------------------------------


def test_depth_metrics_known_scales():
    rng = np.random.default_rng(5)
    z = rng.uniform(0.5, 8.0, size=400)
    frame = np.repeat(np.arange(4), 100)
    m = depth_metrics(z / 3.0, 7.0 * z, frame, camera_scale=21.0)
    assert m["median_scale"] == pytest.approx(21.0)
    assert m["abs_rel"] < 1e-12 and m["delta_1.25"] == 1.0
    assert m["frame_scale_spread"] < 1e-12
    assert m["scale_ratio"] == pytest.approx(1.0) and m["abs_rel_camera_scale"] < 1e-12
    # the camera's scale twice the depth's: every point is off by 100 %
    m = depth_metrics(z, z, frame, camera_scale=2.0)
    assert m["abs_rel_camera_scale"] == pytest.approx(1.0)
    assert m["delta_1.25_camera_scale"] == 0.0
    # each frame its own scale: the spread is the std of the log scales
    scales = np.array([1.0, 2.0, 4.0, 8.0])
    m = depth_metrics(z, z * scales[frame], frame)
    assert m["frame_scale_spread"] == pytest.approx(np.log(scales).std())
    # a known error after the median scale: pred off by +10 % on half the points
    pred = z.copy()
    pred[::2] *= 1.1
    m = depth_metrics(pred, z, frame)
    g = z * 1.0
    p = pred * m["median_scale"]
    assert m["abs_rel"] == pytest.approx(float(np.mean(np.abs(p - g) / g)))
    # nothing valid: NaN, named by the count
    e = depth_metrics(np.zeros(3), np.ones(3), np.zeros(3))
    assert e["points"] == 0 and math.isnan(e["abs_rel"])
    with pytest.raises(ValueError, match="predictions"):
        depth_metrics(np.ones(3), np.ones(2), np.zeros(3))


def _synthetic_clip(demo_dir, rng):
    """The demo's synthetic sequence as a clip: its network frames, true depth and cameras,
    and a COLMAP-like reference made of its true cameras and depth points in a world moved by
    a random similarity (``(frames, depth, masks, true c2w, ref, (s, R, t))``)."""
    from gush3r.data.sequence import Sequence
    from gush3r.eval.real import ClipFrames
    from gush3r.foundation.preprocess import prepare_frame

    (path,) = sorted((demo_dir / "input").iterdir())
    seq = Sequence(path)
    n = len(seq)
    frames = ClipFrames([], [], [], [], (seq.meta.height, seq.meta.width), 30.0)
    depth, masks, pts, of, ouv = [], [], [], [], []
    K = seq.intrinsics()[0].double().numpy()
    P = seq.poses().double().numpy()
    for i in range(n):
        fr = seq.frame(i)
        prep = prepare_frame(fr.rgb, max(seq.meta.width, seq.meta.height), 224)
        frames.indices.append(i)
        frames.prepared.append(prep)
        frames.images.append(prep.rgb01()[0].permute(1, 2, 0))
        d = fr.depth.double()
        depth.append(prep.crop.apply(d.float()))
        masks.append(prep.crop.apply(fr.instance_mask) > 0)
        # points: pixel centres of the true depth (off the people), lifted with the true camera
        H, W = d.shape
        v, u = np.nonzero(((d > 0) & (fr.instance_mask == 0)).numpy())
        pick = rng.choice(len(u), size=min(300, len(u)), replace=False)
        u, v = u[pick] + 0.5, v[pick] + 0.5
        z = d.numpy()[v.astype(int), u.astype(int)]
        cam = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], -1)
        pts.append(cam @ P[i, :3, :3].T + P[i, :3, 3])
        of.append(np.full(len(u), i))
        ouv.append(np.stack([u, v], -1))
    s, R, t = _random_sim3(rng)
    Q = _similar(P, s, R, t)
    X = s * np.concatenate(pts) @ R.T + t
    ref = ColmapReference(Q, np.ones(n, bool), K, seq.meta.width, seq.meta.height, X,
                          np.concatenate(of), np.arange(len(X)), np.concatenate(ouv))
    return frames, depth, masks, P, ref, (s, R, t)


def test_depth_at_reference_points_of_a_similar_world_is_exact(demo_dir):
    from gush3r.eval.real import _depth_pairs

    rng = np.random.default_rng(6)
    frames, depth, masks, P, ref, (s, R, t) = _synthetic_clip(demo_dir, rng)
    ours, theirs, which = _depth_pairs(ref, frames, list(range(len(frames))), depth, masks, 0)
    assert len(ours) > 100 and set(which.tolist()) == set(range(len(frames)))
    m = depth_metrics(ours, theirs, which, camera_scale=camera_metrics(P, ref.c2w)["scale"])
    assert m["median_scale"] == pytest.approx(s, rel=1e-5)
    assert m["abs_rel"] < 1e-5 and m["delta_1.25"] == 1.0
    assert m["scale_ratio"] == pytest.approx(1.0, rel=1e-5)
    # the people's dilated masks take points away, never add
    n_off = len(_depth_pairs(ref, frames, list(range(len(frames))), depth, masks, 6)[0])
    assert n_off <= len(ours)
    # each frame's point depths are the points' z in that camera (by the inverse pose)
    for f in (0, len(frames) - 1):
        z, uv = ref.frame_depths(f)
        xyz, uv2 = ref.frame_points(f)
        w2c = np.linalg.inv(ref.c2w[f])
        assert np.allclose(z, (xyz @ w2c[:3, :3].T + w2c[:3, 3])[:, 2], rtol=1e-12, atol=1e-12)
        assert np.array_equal(uv, uv2) and len(z) > 10
    # a failed triangulation (a point almost at its camera's centre) is not a depth
    import dataclasses

    c2w = ref.c2w[0]
    near = c2w[:3, :3] @ np.array([0.0, 0.0, 1e-9]) + c2w[:3, 3]
    bad = dataclasses.replace(
        ref, points=np.concatenate([ref.points, near[None]]),
        obs_frame=np.append(ref.obs_frame, 0), obs_point=np.append(ref.obs_point, len(ref.points)),
        obs_uv=np.concatenate([ref.obs_uv, [[ref.width / 2, ref.height / 2]]]))
    o2, t2, w2 = _depth_pairs(bad, frames, list(range(len(frames))), depth, masks, 0)
    assert len(o2) == len(ours) and depth_metrics(o2, t2, w2)["abs_rel"] < 1e-5


def test_reference_camera_renders_what_the_true_camera_does(demo_dir):
    """Gaussians in the true world seen by the true camera == the same Gaussians mapped into
    the reference's world by the fitted similarity, seen by the reference's camera."""
    from gush3r.camera import Camera
    from gush3r.eval.real import _reference_camera
    from gush3r.gaussians import Gaussians
    from gush3r.render import rasterize
    from gush3r.sim3 import sim3_to_matrix

    rng = np.random.default_rng(7)
    frames, _, _, P, ref, _ = _synthetic_clip(demo_dir, rng)
    s, R, t = fit_reference_sim3(P, ref.c2w)
    T = sim3_to_matrix(torch.tensor(s), torch.from_numpy(R), torch.from_numpy(t)).float()
    g = torch.Generator().manual_seed(7)
    f = len(frames) // 2
    cam = torch.from_numpy(P[f]).float()
    n = 3000
    local = torch.stack([torch.rand(n, generator=g) * 4 - 2, torch.rand(n, generator=g) * 3 - 1.5,
                         torch.rand(n, generator=g) * 4 + 2], -1)
    means = local @ cam[:3, :3].T + cam[:3, 3]
    scene = Gaussians.from_points(means, torch.rand(n, 3, generator=g), scale=0.03)
    Hn, Wn = frames.crop.size
    K = frames.crop.intrinsics(torch.from_numpy(ref.K)).float()
    a = rasterize(scene, Camera(K, cam, Wn, Hn), background=torch.zeros(3)).rgb
    b = rasterize(scene.transform(T), _reference_camera(ref, frames, f),
                  background=torch.zeros(3)).rgb
    assert a.abs().max() > 0.1
    assert (a - b).abs().max() < 2e-3


def test_novel_views_leave_out_input_frames_the_reference_did_not_register(demo_dir):
    """An input frame COLMAP did not register (NaN pose) is streamed but not scored: the
    row has the registered inputs' scores, not a camera error."""
    from gush3r.eval.metrics import LPIPS
    from gush3r.eval.real import RealConfig, _nvs_row
    from gush3r.stream.model import load_model

    rng = np.random.default_rng(8)
    frames, _, masks, _, ref, _ = _synthetic_clip(demo_dir, rng)
    model = load_model()
    frames.prepared = [model.prior.prepare(seq_rgb) for seq_rgb in _demo_rgb(demo_dir)]
    frames.images = [p.rgb01()[0].permute(1, 2, 0).float() for p in frames.prepared]
    masks = [torch.zeros(im.shape[:2], dtype=torch.bool) for im in frames.images]
    ref.registered[2] = False
    ref.c2w[2] = np.nan
    row = _nvs_row(model, frames, ref, 2, masks, RealConfig(every=(2,)), LPIPS("alex"), set())
    assert "error" not in row, row.get("error")
    assert row["inputs"] == 3 and row["target"]["full"]["frames"] == 3  # frames 1, 3, 5
    assert row["input"]["full"]["frames"] == 2  # frames 0 and 4; 2 is not registered
    scored = sorted(r["frame"] for r in row["frames"]["input"])
    assert scored == [0, 4]
    assert math.isfinite(row["target"]["full"]["psnr"])


def _demo_rgb(demo_dir) -> list:
    from gush3r.data.sequence import Sequence

    (path,) = sorted((demo_dir / "input").iterdir())
    seq = Sequence(path)
    return [seq.frame(i).rgb for i in range(len(seq))]


# -- people --------------------------------------------------------------------------------------


def test_people_metrics_count_tracks_against_the_manifest():
    tracks = {1: list(range(10)), 2: [3], 3: [5, 6]}
    det = [1, 1, 1, 2, 1, 2, 2, 1, 1, 1]
    m = people_metrics(tracks, det, 1, min_frames=2)
    assert m["tracks"] == 3 and m["phantom_tracks"] == 2 and m["missed_people"] == 0
    assert m["tracks_per_person"] == 3.0 and m["short_tracks"] == 1
    assert m["frames_count_right"] == pytest.approx(0.7)
    assert m["frames_over"] == pytest.approx(0.3) and m["frames_under"] == 0.0
    assert m["lifetimes"] == {"1": [0, 9, 10], "2": [3, 3, 1], "3": [5, 6, 2]}
    assert m["lifetime_median"] == 2.0
    none = people_metrics(tracks, det, 0)
    assert none["phantom_tracks"] == 3 and math.isnan(none["tracks_per_person"])
    crowd = people_metrics(tracks, det, 4)
    assert crowd["missed_people"] == 2 and crowd["phantom_tracks"] == 0
    assert crowd["frames_under"] == 1.0
    empty = people_metrics({}, [0, 0, 0], 2)
    assert empty["tracks"] == 0 and empty["missed_people"] == 2
    with pytest.raises(ValueError, match="people"):
        people_metrics({}, [0], -1)
    # people in the background may be tracked: neither missed nor phantom
    bg = people_metrics(tracks, det, 1, background=1)
    assert bg["phantom_tracks"] == 1 and bg["missed_people"] == 0
    assert bg["frames_count_right"] == 1.0 and bg["frames_over"] == 0.0
    assert people_metrics(tracks, det, 1, background=5)["phantom_tracks"] == 0
    with pytest.raises(ValueError, match="background"):
        people_metrics({}, [0], 1, background=-1)


# -- the manifest --------------------------------------------------------------------------------


def test_the_shipped_manifest_covers_what_the_benchmark_needs():
    clips = load_manifest(MANIFEST)
    assert len(clips) >= 6
    assert any(c.people == 0 for c in clips)
    assert {c.setting for c in clips} == {"indoor", "outdoor"}
    assert any(c.camera == "still" for c in clips)
    assert any(c.camera != "still" for c in clips)
    assert any(1 <= c.people <= 4 for c in clips)
    for c in clips:
        assert c.source and c.licence and c.description
    names = {c.name for c in clips}
    assert {"tennis", "runner"} <= names  # the two in ../shared/data, which CI has


def test_find_clips_a_folder_of_its_own_and_bad_entries(tmp_path):
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "a.mp4").write_bytes(b"")
    (tmp_path / "clips.json").write_text(json.dumps([
        {"name": "mine", "file": "mine/a.mp4", "source": "me", "licence": "CC0",
         "frames": [0, 10, 2], "people": 0, "camera": "still", "setting": "indoor"}]))
    found, missing = find_clips(tmp_path)
    assert [c.name for c in found] == ["mine"] and found[0].path == tmp_path / "mine/a.mp4"
    assert found[0].frame_indices(7) == [0, 2, 4, 6]
    assert {c.name for c, _ in missing} >= {"tennis", "runner"}
    assert all("not found" in why and "published at" in why for _, why in missing)
    with pytest.raises(ValueError, match="unknown clip"):
        find_clips(tmp_path, only=["nope"])
    with pytest.raises(FileNotFoundError, match="no such folder"):
        find_clips(tmp_path / "absent")
    bad = tmp_path / "bad.json"
    for entry, message in (({"name": "x", "file": "x", "source": "s", "licence": "l",
                             "colour": 1}, "unknown field"),
                           ({"name": "x", "file": "x", "source": "s"}, "has no licence"),
                           ({"name": "x", "file": "x", "source": "s", "licence": "l",
                             "frames": [5, 2, 1]}, "frames must be"),
                           ({"name": "x", "file": "x", "source": "s", "licence": "l",
                             "camera": "drone"}, "camera must be")):
        bad.write_text(json.dumps([entry]))
        with pytest.raises(ValueError, match=message):
            load_manifest(bad)
    bad.write_text(json.dumps([{"name": "x", "file": "x", "source": "s", "licence": "l"}] * 2))
    with pytest.raises(ValueError, match="names repeat"):
        load_manifest(bad)
    with pytest.raises(ValueError, match="at least 3"):
        from gush3r.eval.real import load_clip_frames

        load_clip_frames(Clip("short", "f", "s", "l", frames=(0, 2, 1),
                              path=_still_frames(tmp_path / "f", 2)), _Prep(), 64)


class _Prep:
    """A stand-in for a prior's ``prepare`` (only what load_clip_frames asks of it)."""

    def prepare(self, rgb):
        from gush3r.foundation.preprocess import prepare_frame

        return prepare_frame(rgb, 64, 64)


def _still_frames(folder: Path, n: int, source: Path | None = None) -> Path:
    """``n`` copies of one image (a real frame when ``source`` is given): a camera that never
    moves, which COLMAP cannot register."""
    from PIL import Image

    folder.mkdir(parents=True, exist_ok=True)
    if source is not None:
        from gush3r.data.video import open_frames

        rgb = next(iter(open_frames(source, size=320))).rgb.numpy()
        im = Image.fromarray((rgb * 255).astype(np.uint8))
    else:
        im = Image.fromarray(np.random.default_rng(0).integers(0, 255, (48, 64, 3), np.uint8))
    for i in range(n):
        im.save(folder / f"{i:03d}.png")
    return folder


def test_reference_save_load_and_intrinsics(tmp_path):
    rng = np.random.default_rng(8)
    ref = ColmapReference(rng.normal(size=(5, 4, 4)), rng.random(5) > 0.3,
                          np.array([[100.0, 0, 32], [0, 100.0, 24], [0, 0, 1]]), 64, 48,
                          rng.normal(size=(20, 3)), rng.integers(0, 5, 30),
                          rng.integers(0, 20, 30), rng.random((30, 2)) * 40, {"colmap": "x"})
    ref.save(tmp_path / "r")
    back = ColmapReference.load(tmp_path / "r")
    for k in ("c2w", "registered", "K", "points", "obs_frame", "obs_point", "obs_uv"):
        assert np.array_equal(getattr(back, k), getattr(ref, k)), k
    assert (back.width, back.height, back.info) == (64, 48, {"colmap": "x"})
    K2 = ref.intrinsics_at(128, 96)
    assert np.allclose(K2, [[200, 0, 64], [0, 200, 48], [0, 0, 1]])
    xyz, uv = ref.frame_points(2)
    assert len(xyz) == int((ref.obs_frame == 2).sum()) == len(uv)
    with pytest.raises(ValueError, match="mask must be"):
        ColmapConfig(mask="people")
    # the field of view across the long side: 64 px at f = 100 -> 2 atan(32 / 100)
    assert ref.fov_deg == pytest.approx(math.degrees(2 * math.atan(0.32)))
    tall = ColmapReference(ref.c2w, ref.registered, np.array(
        [[50.0, 0, 24], [0, 32.0, 32], [0, 0, 1]]), 48, 64, ref.points, ref.obs_frame,
        ref.obs_point, ref.obs_uv)
    assert tall.fov_deg == pytest.approx(90.0)  # portrait: fy over the height, 2 atan(1)
    tall.K[1, 1] = np.nan
    assert math.isnan(tall.fov_deg)


def test_reference_masks_follow_the_network_crop():
    from gush3r.eval.real import _reference_masks
    from gush3r.foundation.preprocess import NetworkCrop

    # a 200x100 source resized to 100x50, then cropped 80x40 at (10, 5)
    crop = NetworkCrop((100, 200), (50, 100), (10, 5), (40, 80))
    m = torch.zeros(40, 80, dtype=torch.bool)
    m[10, 20] = True  # network pixel (20, 10) = resized (30, 15) = source [60, 62) x [30, 32)
    (r,) = _reference_masks([m], crop, (200, 100))  # the reference at the source's size
    ys, xs = np.nonzero(r)
    assert set(xs.tolist()) == {60, 61} and set(ys.tolist()) == {30, 31}


# -- the protocol, COLMAP included, on a real clip -------------------------------------------------


def test_eval_real_end_to_end_on_a_shared_clip(tmp_path):
    """`gush3r eval real` on 8 frames of the shared runner clip (COLMAP at 256 px), with a
    clip that COLMAP cannot register (the same frame 8 times, and no people): the JSON, the
    table, the pictures, the cache."""
    pytest.importorskip("pycolmap", reason="pip install -e .[eval] brings pycolmap")
    if not RUNNER.is_file():
        pytest.skip(f"test data {RUNNER} is absent (only CI and developers have ../shared)")
    from gush3r.cli import main

    own = tmp_path / "own"
    _still_frames(own / "frozen", 8, RUNNER)
    (own / "clips.json").write_text(json.dumps([
        {"name": "frozen", "file": "frozen", "source": "the runner clip's first frame",
         "licence": "MIT", "frames": [0, 8, 1], "people": 0, "camera": "still",
         "setting": "indoor", "description": "one frame eight times"}]))
    out = tmp_path / "real.json"
    args = ["eval", "real", "--clips", str(SHARED), "--clips", str(own), "--only",
            "runner,frozen", "--max-frames", "8", "--colmap-size", "256", "--every", "2",
            "--cache", str(tmp_path / "cache"), "--figures", str(tmp_path / "fig"),
            "--out", str(out)]
    assert main(args) == 0
    res = json.loads(out.read_text())
    rows = {r["clip"]: r for r in res["clips"]}
    run = rows["runner"]
    assert run["frames"] == 8 and run["manifest"]["people"] == 1
    assert run["reference"]["registered"] >= 7 and run["reference"]["enough"]
    assert "COLMAP" in run["reference"]["colmap"] and not run["reference"]["cached"]
    c = run["cameras"]
    assert c["scored"] and c["frames"] == run["reference"]["registered"]
    assert c["ref_total_rot_deg"] > 0.5  # the real camera turns; COLMAP sees it
    assert all(math.isfinite(c[k]) for k in ("rot_err_median_deg", "ate_fraction", "scale"))
    assert run["depth"]["points"] > 100 and 0 < run["depth"]["abs_rel"] < 1
    (nv,) = run["nvs"]
    assert nv["every"] == 2 and nv["targets"] >= 3
    for region in ("full", "static"):
        assert 5 < nv["target"][region]["psnr"] < 40
    assert run["people"]["people"] == 1 and run["people"]["tracks"] >= 0
    assert run["speed"]["fps"] > 0 and "prior" in run["speed"]["seconds_per_frame"]
    om = run["own_motion"]
    assert om["frames"] == 8 and om["max_rot_deg"] >= om["total_rot_deg"] >= 0
    if run["reference"]["registered"] == 8:  # the same first and last frames
        assert om["total_rot_deg"] == pytest.approx(c["total_rot_deg"], abs=1e-6)
    frozen = rows["frozen"]
    assert math.isfinite(frozen["own_motion"]["total_rot_deg"])
    assert frozen["reference"]["registered_fraction"] < 0.9
    assert not frozen["reference"]["enough"] and "cameras" not in frozen
    assert "no camera" in frozen["note"]
    assert frozen["people"]["people"] == 0
    assert frozen["people"]["phantom_tracks"] == frozen["people"]["tracks"]
    md = out.with_suffix(".md").read_text()
    assert "| runner |" in md and "too few: left out" in md and "frozen" in md
    assert md.count("| frozen | still |") == 2  # the camera rows and our cameras alone
    assert (tmp_path / "fig" / "runner.png").is_file()
    assert (tmp_path / "fig" / "real_clips.png").is_file()
    # again: the references come from the cache, the numbers are the same
    out2 = tmp_path / "again.json"
    assert main(args[:-1] + [str(out2)]) == 0
    again = {r["clip"]: r for r in json.loads(out2.read_text())["clips"]}
    assert again["runner"]["reference"]["cached"]
    assert again["runner"]["cameras"]["ref_total_rot_deg"] == c["ref_total_rot_deg"]


def test_eval_real_says_what_is_missing(tmp_path, capsys):
    from gush3r.cli import main

    out = tmp_path / "r.json"
    assert main(["eval", "real", "--out", str(out)]) == 2
    assert "--clips" in capsys.readouterr().err
    assert main(["eval", "nvs", "--out", str(out)]) == 2
    assert "--data" in capsys.readouterr().err
    pytest.importorskip("pycolmap")
    assert main(["eval", "real", "--clips", str(tmp_path), "--out", str(out)]) == 2
    err = capsys.readouterr()
    assert "none of the manifest's clips" in err.err and "published at" in err.out
    assert not out.exists()


def test_the_registration_cell_says_why_a_reference_is_left_out():
    from gush3r.eval.report import _reg

    def row(**ref):
        return {"frames": 40, "reference": {"registered": 40, "registered_fraction": 1.0,
                                            "fov_deg": 60.0, "enough": True, "left_out": None,
                                            **ref}}

    assert _reg(row()) == "40/40"
    assert _reg(row(relaxed=True)) == "40/40 (relaxed)"
    assert _reg(row(registered=3, registered_fraction=0.075, enough=False,
                    left_out="too few")) == "3/40 (too few: left out)"
    assert _reg(row(relaxed=True, fov_deg=8.2, enough=False, left_out="field of view")) == \
        "40/40 (relaxed, field of view 8°: left out)"
    assert _reg({"frames": 3}) == "-"


def test_the_picture_shows_an_input_frame_and_a_held_out_one_after_it():
    from gush3r.eval.real_figure import figure_frame

    for n in range(3, 80):
        for every in [(), (2,), (4,), (2, 4), (3, 2)]:
            f = figure_frame(n, every)
            assert 0 <= f < n and abs(f - n // 2) < max([1, *[math.lcm(*every)] * bool(every)])
            if every and f + 1 < n and f >= math.lcm(*every):
                assert all(f % k == 0 for k in every)  # an input of every stream ...
                assert all((f + 1) % k != 0 for k in every)  # ... and the next one held out
    assert figure_frame(50, (2, 4)) == 24 and figure_frame(50) == 25
    assert figure_frame(5, (4,)) == 2  # too short to move back: the middle

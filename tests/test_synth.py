"""The synthetic generator: geometry of what it writes, determinism, splits, the walk cycle."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest
import torch

pytest.importorskip("anny")
pytest.importorskip("embreex")

from gush3r.data.sequence import Sequence  # noqa: E402
from gush3r.data.synth import (  # noqa: E402
    SPLIT_SEEDS,
    generate_sequence,
    generate_sequences,
    plan_sequence,
    posed_people,
    sequence_name,
    split_of_seed,
    split_seed,
)
from gush3r.data.synth import generator as gen  # noqa: E402
from gush3r.data.synth.gait import Gait  # noqa: E402
from gush3r.data.synth.raycast import pixel_rays  # noqa: E402
from gush3r.data.synth.rig import BodyRig, forward_kinematics_np  # noqa: E402
from gush3r.data.synth.textures import KINDS, Texture, random_texture  # noqa: E402
from gush3r.data.synth.walkcycle import load_walk_cycle  # noqa: E402

F, W, H = 6, 96, 72
SEED = 11
SETTINGS = dict(num_frames=F, width=W, height=H, people=(2, 2), camera_kind="orbit",
                scene_kind="room")


@pytest.fixture(scope="module")
def body():
    return gen.default_body()


@pytest.fixture(scope="module")
def seq_dir(tmp_path_factory, body):
    root = tmp_path_factory.mktemp("synth")
    return generate_sequence(root / "a", seed=SEED, body=body, **SETTINGS)


@pytest.fixture(scope="module")
def seq(seq_dir):
    return Sequence(seq_dir)


# ------------------------------------------------------------------------------ geometry


def _unproject(depth, K, c2w, rows, cols):
    z = depth[rows, cols].astype(np.float64)
    pix = np.stack([cols + 0.5, rows + 0.5, np.ones_like(z)], -1)
    cam = (pix @ np.linalg.inv(K).T) * z[:, None]
    return cam @ c2w[:3, :3].T + c2w[:3, 3]


def _static_agreement(seq, a, b):
    """Share of frame a's static pixels, seen unoccluded in frame b, whose depth agrees
    within 1 cm with frame b's, and how many pixels were compared.

    Frame b's depth is sampled where the point projects by interpolating inverse depth
    bilinearly between the four nearest pixel centres, which is exact on a plane (1/z is
    affine in pixel coordinates there). Only points whose 4x4 block of pixels in b is static
    and planar (second differences of 1/z vanish) are compared, so creases and depth edges,
    where interpolation is meaningless, are left out.
    """
    fa, fb = seq.frame(a), seq.frame(b)
    K = fa.K.numpy()
    da, db = fa.depth.numpy(), fb.depth.numpy()
    static_a = fa.depth_valid.numpy() & (fa.instance_mask.numpy() == 0)
    static_b = fb.depth_valid.numpy() & (fb.instance_mask.numpy() == 0)
    inv_b = 1.0 / np.maximum(db.astype(np.float64), 1e-6)
    rows, cols = np.nonzero(static_a)
    X = _unproject(da, K, fa.c2w.numpy(), rows, cols)
    w2c = np.linalg.inv(fb.c2w.numpy())
    cam = X @ w2c[:3, :3].T + w2c[:3, 3]
    z = cam[:, 2]
    uv = cam @ K.T
    x = uv[:, 0] / uv[:, 2] - 0.5   # continuous pixel-centre grid coordinates
    y = uv[:, 1] / uv[:, 2] - 0.5
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    inside = (z > 0) & (x0 >= 1) & (y0 >= 1) & (x0 < W - 2) & (y0 < H - 2)
    x0, y0, x, y, z = x0[inside], y0[inside], x[inside], y[inside], z[inside]
    ok = np.ones(len(z), bool)
    D = np.empty((4, 4, len(z)))
    for i, dy in enumerate((-1, 0, 1, 2)):
        for j, dx in enumerate((-1, 0, 1, 2)):
            ok &= static_b[y0 + dy, x0 + dx]
            D[i, j] = inv_b[y0 + dy, x0 + dx]
    second = np.concatenate([
        (D[:, :-2] - 2 * D[:, 1:-1] + D[:, 2:]).reshape(-1, len(z)),
        (D[:-2] - 2 * D[1:-1] + D[2:]).reshape(-1, len(z)),
    ])
    planar = np.abs(second).max(axis=0) <= 1e-3 * D[1:3, 1:3].mean(axis=(0, 1))
    fx, fy = x - x0, y - y0
    interp = (D[1, 1] * (1 - fx) * (1 - fy) + D[1, 2] * fx * (1 - fy)
              + D[2, 1] * (1 - fx) * fy + D[2, 2] * fx * fy)
    zb = 1.0 / interp
    seen = ok & planar & (zb >= z - 0.02)   # not hidden behind something nearer in b
    agree = np.abs(zb - z) <= 0.01
    return float(agree[seen].mean()), int(seen.sum())


@pytest.mark.parametrize("a, b", [(0, 5), (1, 3), (4, 2)])
def test_static_depth_agrees_across_frames(seq, a, b):
    assert not np.allclose(seq.frame(a).c2w.numpy(), seq.frame(b).c2w.numpy())
    share, count = _static_agreement(seq, a, b)
    assert count > 0.2 * W * H
    assert share >= 0.99


def test_world_is_first_camera(seq):
    c2w = seq.poses().numpy()
    np.testing.assert_allclose(c2w[0], np.eye(4), atol=1e-12)
    K = seq.intrinsics().numpy()[0]
    fov = 2 * np.degrees(np.arctan(W / 2 / K[0, 0]))
    assert 50.0 <= fov <= 75.0
    np.testing.assert_allclose(K[:2, 2], [W / 2, H / 2])
    assert seq.meta.num_people == 2 and seq.meta.body_model == "anny"
    assert seq.meta.seed == SEED and seq.meta.split == split_of_seed(SEED)


def test_stored_params_reproduce_rendered_mesh(seq, body):
    plan = plan_sequence(SEED, F, W, H, (2, 2), body=body, camera_kind="orbit",
                         scene_kind="room")
    rendered, M = posed_people(plan, np.arange(F), body)
    for k in range(2):
        track = seq.body_track(k)
        assert bool(track.present.all())
        with torch.no_grad():
            v = body.forward(track.params).vertices.double().numpy()
        m2w = track.model_to_world.numpy()
        world = np.einsum("fij,fvj->fvi", m2w[:, :3, :3], v) + m2w[:, None, :3, 3]
        assert np.abs(world - rendered[k]).max() < 1e-5
        np.testing.assert_array_equal(m2w, M[k])


def _silhouette(vertices, faces, K, c2w):
    """Ray cast one mesh at every pixel centre with trimesh's Embree intersector: a hit
    mask and the z-depth of the hits."""
    import trimesh
    from trimesh.ray.ray_pyembree import RayMeshIntersector

    mesh = trimesh.Trimesh(vertices, faces, process=False)
    rows, cols = np.mgrid[0:H, 0:W]
    pix = np.stack([cols.ravel() + 0.5, rows.ravel() + 0.5, np.ones(W * H)], -1)
    d = pix @ np.linalg.inv(K).T @ c2w[:3, :3].T
    o = np.broadcast_to(c2w[:3, 3], d.shape)
    loc, ray, _ = RayMeshIntersector(mesh).intersects_location(o, d, multiple_hits=False)
    hit = np.zeros(W * H, bool)
    depth = np.full(W * H, np.inf)
    hit[ray] = True
    depth[ray] = (loc - c2w[:3, 3]) @ c2w[:3, 2]
    return hit.reshape(H, W), depth.reshape(H, W)


def test_instance_mask_is_mesh_projection(seq, body):
    faces = body.faces.numpy()
    checked = 0
    for i in (0, 3, 5):
        fr = seq.frame(i)
        K, c2w = fr.K.numpy(), fr.c2w.numpy()
        depth = np.where(fr.depth_valid.numpy(), fr.depth.numpy(), np.inf)
        for k, b in enumerate(fr.bodies):
            with torch.no_grad():
                v = body.forward(b.params).vertices[0].double().numpy()
            m2w = b.model_to_world.numpy()
            hit, zk = _silhouette(v @ m2w[:3, :3].T + m2w[:3, 3], faces, K, c2w)
            expected = hit & ~(depth < zk - 0.02)   # minus what is in front of the person
            mask = fr.instance_mask.numpy() == k + 1
            assert b.visible == bool(mask.any())
            if expected.sum() < 20:
                continue
            iou = (mask & expected).sum() / (mask | expected).sum()
            assert iou >= 0.98, (i, k, iou)
            checked += 1
    assert checked >= 2


# --------------------------------------------------------------------------- determinism


def _digest(folder):
    out = {}
    for p in sorted(folder.rglob("*")):
        if not p.is_file():
            continue
        rel = p.relative_to(folder).as_posix()
        out[rel] = hashlib.sha256(p.read_bytes()).hexdigest()  # every file, byte for byte
    return out


def test_same_seed_same_files_other_seed_differs(seq_dir, tmp_path, body):
    again = generate_sequence(tmp_path / "again", seed=SEED, body=body, **SETTINGS)
    assert _digest(again) == _digest(seq_dir)
    other = generate_sequence(tmp_path / "other", seed=SEED + 1, body=body, **SETTINGS)
    a, b = _digest(seq_dir), _digest(other)
    assert a["rgb/000000.png"] != b["rgb/000000.png"]
    assert a["bodies.npz"] != b["bodies.npz"]


def test_generate_sequences_resumes(tmp_path, body, monkeypatch):
    kw = dict(num_frames=2, width=32, height=24, people=(1, 1), split="val", progress=False,
              body=body)
    paths = generate_sequences(tmp_path, 1, seed=3, **kw)
    assert paths == [tmp_path / sequence_name(split_seed("val", 3))]
    assert Sequence(paths[0]).meta.split == "val"

    def fail(*args, **kwargs):
        raise AssertionError("a finished sequence was generated again")

    monkeypatch.setattr(gen, "generate_sequence", fail)
    assert generate_sequences(tmp_path, 1, seed=3, **kw) == paths
    # a seed inside the split's range is used as it is
    assert generate_sequences(tmp_path, 1, seed=1_000_003, **kw) == paths
    with pytest.raises(ValueError):
        generate_sequences(tmp_path, 2, seed=1_099_999, **kw)
    # other settings (here the people range) over a finished sequence: refused, naming them,
    # unless overwrite=True
    with pytest.raises(FileExistsError, match=r"other settings: people \[1, 1\] \(asked "
                                              r"\[1, 2\]\).*--overwrite"):
        generate_sequences(tmp_path, 1, seed=3, **{**kw, "people": (1, 2)})
    with pytest.raises(AssertionError, match="generated again"):
        generate_sequences(tmp_path, 1, seed=3, overwrite=True, **{**kw, "people": (1, 2)})


# ---------------------------------------------------------------------------------- parts


def test_splits_are_disjoint():
    ranges = sorted(SPLIT_SEEDS.values())
    assert all(a[1] <= b[0] for a, b in zip(ranges[:-1], ranges[1:], strict=True))
    assert split_seed("train", 0) == 0 and split_seed("val", 0) == 1_000_000
    assert split_seed("test", 5) == 1_100_005
    assert split_of_seed(1_000_123) == "val" and split_of_seed(2_000_000) is None
    with pytest.raises(ValueError):
        split_seed("val", 100_000)
    with pytest.raises(ValueError):
        split_seed("dev", 0)


def test_pixel_rays_through_pixel_centres():
    K = np.array([[50.0, 0.0, 16.0], [0.0, 50.0, 12.0], [0.0, 0.0, 1.0]])
    d = pixel_rays(K, 32, 24)[0].reshape(24, 32, 3)
    uv = d @ K.T
    np.testing.assert_allclose(uv[3, 5], [5.5, 3.5, 1.0])
    s = pixel_rays(K, 32, 24, supersample=2)
    assert s.shape == (4, 32 * 24, 3)
    np.testing.assert_allclose(s.mean(0), pixel_rays(K, 32, 24)[0])


def test_textures_are_deterministic_and_bounded():
    rng = np.random.default_rng(0)
    p = rng.uniform(-3, 3, size=(500, 3))
    for kind in KINDS:
        tex = random_texture(np.random.default_rng(1), kinds=(kind,))
        a, b = tex(p), tex(p)
        assert a.shape == (500, 3) and a.dtype == np.float32
        np.testing.assert_array_equal(a, b)
        assert (a >= 0).all() and (a <= 1).all()
    with pytest.raises(ValueError):
        Texture("marble", (0.5, 0.5, 0.5))


def test_walk_cycle_keys_and_loop():
    cyc = load_walk_cycle()
    assert cyc.period == 40.0 and cyc.rig == "default_no_toes"
    (x, y, z) = cyc.curves[("root", "location")]
    np.testing.assert_allclose(y(y.frames), y.values, atol=1e-9)   # passes through its keys
    drift = cyc.drift("root", "location")
    assert 0.7 < drift[1] < 0.85                                   # metres walked per cycle
    ph = np.array([0.0, 1.0, 2.25])
    s = cyc.sample("left_foot_ik", "location", ph)
    np.testing.assert_allclose(s[0], s[1], atol=1e-9)              # detrended: periodic


def test_gait_stance_foot_stays_put(body):
    shape = np.array([0.5, 0.7, 0.5, 0.5, 0.5, 0.5])
    rig = BodyRig.from_body(body, shape)
    gait = Gait(rig)
    n = 60
    phase = np.arange(n) / n
    R, t = gait.poses(phase, np.ones(n))
    _, p = forward_kinematics_np(rig, R, t)
    travel = phase * gait.stride               # the body moves along +Z
    ankles = np.stack([p[:, rig.index(f"foot.{s}")] for s in "LR"], 1)   # (n, 2, 3)
    ankles[..., 2] += travel[:, None]
    low = np.argmin(ankles[..., 1], axis=1)
    step = np.linalg.norm(np.diff(ankles, axis=0), axis=-1)               # (n - 1, 2)
    stance = step[np.arange(n - 1), low[:-1]]
    assert np.median(stance) < 0.005
    assert 0.6 < gait.stride < 1.1
    # IK reaches the ankle targets: the legs are neither stretched nor dislocated.
    hip = p[:, rig.index("upperleg01.L")]
    reach = np.linalg.norm(p[:, rig.index("foot.L")] - hip, axis=1)
    assert reach.max() <= rig.length("upperleg01.L", "lowerleg01.L", "foot.L") + 1e-6


def test_rest_bone_frames_follow_the_bones(body):
    shape = torch.full((1, 6), 0.5)
    frames = body.rest_bone_frames(shape)[0].numpy()
    np.testing.assert_allclose(frames.transpose(0, 2, 1) @ frames, np.broadcast_to(
        np.eye(3), frames.shape), atol=1e-9)
    _, joints = body.shaped(shape)
    j = joints[0].double().numpy()
    names = body.joint_names
    for bone, child in (("upperleg01.L", "lowerleg01.L"), ("lowerarm01.R", "wrist.R"),
                        ("spine04", "spine03")):
        d = j[names.index(child)] - j[names.index(bone)]
        assert frames[names.index(bone)][:, 1] @ (d / np.linalg.norm(d)) > 0.95


def test_worker_processes_write_the_same_bytes(tmp_path):
    from gush3r.data.synth import generate_sequences

    kw = dict(num_sequences=2, num_frames=2, width=48, height=32, seed=40, people=(1, 1),
              progress=False)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # workers run one thread each: float sums depend on the count
    try:
        one = generate_sequences(tmp_path / "one", workers=1, **kw)
    finally:
        torch.set_num_threads(threads)
    two = generate_sequences(tmp_path / "two", workers=2, **kw)
    for a, b in zip(one, two, strict=True):
        files = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
        assert files == sorted(p.relative_to(b) for p in b.rglob("*") if p.is_file())
        for f in files:
            assert (a / f).read_bytes() == (b / f).read_bytes(), f
    with pytest.raises(ValueError, match="workers must be >= 1"):
        generate_sequences(tmp_path / "x", workers=0, **kw)

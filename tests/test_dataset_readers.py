"""Readers of NeuMan, EMDB and BEDLAM (gush3r.data.{neuman,emdb,bedlam}) and open_dataset, on
tiny fixture trees written here in the datasets' native layouts (seeded random content).

Each camera test computes where a known 3D point lands from the dataset's own convention
(COLMAP's world-to-camera quaternions, EMDB's world-to-camera extrinsics, BEDLAM's Unreal
yaw/pitch/roll), puts a marker on that pixel, and checks that the reader's ``K`` and ``c2w``
project the point (converted to our world) onto it.
"""

from __future__ import annotations

import csv
import math
import pickle
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image
from synthetic_smpl import write_synthetic_smpl, write_synthetic_smplx  # benchmarks/, conftest.py
from test_exr import write_exr
from test_smpl_pickles import write_joblib

from gush3r.body import SMPLBody, SMPLXBody
from gush3r.data import (
    BedlamSequence,
    EmdbSequence,
    FrameBody,
    FrameDataset,
    NeumanSequence,
    Sequence,
    SequenceMeta,
    SequenceWriter,
    neuman_splits,
    open_dataset,
)
from gush3r.data.bedlam import HUMAN3R_TEST_SCENES

# ---------------------------------------------------------------------- shared helpers


def quat_wxyz_to_matrix(q):
    """Hamilton quaternion (w, x, y, z) -> rotation, as COLMAP (Eigen) defines it."""
    w, v = q[0], np.asarray(q[1:])
    n = w * w + v @ v
    w, v = w / math.sqrt(n), v / math.sqrt(n)
    cross = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return (w * w - v @ v) * np.eye(3) + 2 * np.outer(v, v) + 2 * w * cross


def axis_angle(aa):
    angle = np.linalg.norm(aa)
    if angle < 1e-12:
        return np.eye(3)
    k = aa / angle
    cross = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(angle) * cross + (1 - math.cos(angle)) * cross @ cross


def project(frame_or_K, c2w, X):
    """Pixel (u, v) and depth of world point X with intrinsics K and camera-to-world c2w."""
    K = np.asarray(frame_or_K, dtype=np.float64)
    c2w = np.asarray(c2w, dtype=np.float64)
    x = c2w[:3, :3].T @ (np.asarray(X) - c2w[:3, 3])
    return (K @ (x / x[2]))[:2], x[2]


def noise_image(rng, W, H, high=100):
    return rng.integers(0, high, size=(H, W, 3), dtype=np.uint8)


def put_marker(img, uv, radius=0):
    u, v = int(math.floor(uv[0])), int(math.floor(uv[1]))
    img[max(v - radius, 0):v + radius + 1, max(u - radius, 0):u + radius + 1] = 255
    return u, v


def save_png(path, array):
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(array).save(path)


def assert_marker_hit(seq, i, X):
    f = seq.frame(i)
    uv, z = project(f.K, f.c2w, X)
    u, v = int(math.floor(uv[0])), int(math.floor(uv[1]))
    assert f.rgb[v, u].min() > 0.8, (i, uv)
    return uv, z, f


# ---------------------------------------------------------------------- NeuMan fixture

NEU_W, NEU_H, NEU_N = 40, 30, 12
NEU_X = np.array([0.15, -0.1, 4.0])  # a world point (COLMAP units) every camera sees
NEU_SCALES = np.array([2.3, 2.4, 2.5, 2.5, 2.6, 2.7, 2.4, 2.5, 2.6, 2.5, 2.5, 2.55])


def write_colmap_dense(path, depth):
    """COLMAP's dense .bin: "width&height&channels&" then the (width, height, channels)
    float32 array in column-major order."""
    H, W = depth.shape
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(f"{W}&{H}&1&".encode() + depth.astype("<f4").T.tobytes(order="F"))


def make_neuman(root: Path, rng, *, depth=True, smpl=True) -> dict:
    names = [f"{i:05d}.png" for i in range(NEU_N)]
    fx, fy, cx, cy = 36.0, 35.0, 20.3, 14.8
    (root / "sparse").mkdir(parents=True)
    (root / "sparse" / "cameras.txt").write_text(
        "# Camera list with one line of data per camera:\n"
        "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n# Number of cameras: 1\n"
        f"1 PINHOLE {NEU_W} {NEU_H} {fx} {fy} {cx} {cy}\n")
    lines = ["# Image list with two lines of data per image:",
             "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME",
             "#   POINTS2D[] as (X, Y, POINT3D_ID)",
             f"# Number of images: {NEU_N}, mean observations per image: 1"]
    info = {"names": names, "w2c": {}, "uv": {}, "z": {}}
    for n in rng.permutation(NEU_N):  # images.txt is not in name order
        q = np.concatenate([[1.0], rng.normal(size=3) * 0.05])
        q /= np.linalg.norm(q)
        t = rng.normal(size=3) * 0.2
        R = quat_wxyz_to_matrix(q)
        info["w2c"][n] = (R, t)
        x = R @ NEU_X + t
        info["uv"][n] = (fx * x[0] / x[2] + cx, fy * x[1] / x[2] + cy)
        info["z"][n] = x[2]
        pose = " ".join(repr(float(v)) for v in (*q, *t))
        lines.append(f"{n + 7} {pose} 1 {names[n]}")
        lines.append("" if n % 2 else "12.5 3.25 -1 20.0 10.0 0")
        img = noise_image(rng, NEU_W, NEU_H)
        put_marker(img, info["uv"][n])
        save_png(root / "images" / names[n], img)
        seg = np.full((NEU_H, NEU_W), 255, np.uint8)
        seg[5:20, 8 + n % 3:18] = 0  # the person
        save_png(root / "segmentations" / names[n], seg)
        if depth and n != 5:  # frame 5 has no MVS depth
            d = rng.uniform(1.0, 9.0, size=(NEU_H, NEU_W)).astype(np.float32)
            u, v = (int(math.floor(c)) for c in info["uv"][n])
            d[v, u] = x[2]
            d[0, 0] = -1.0  # COLMAP's invalid
            write_colmap_dense(root / "depth_maps" / f"{names[n]}.geometric.bin", d)
    (root / "sparse" / "images.txt").write_text("\n".join(lines) + "\n")
    (root / "sparse" / "points3D.txt").write_text(
        "# 3D point list with one line of data per point:\n"
        "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)\n"
        "# Number of points: 2, mean track length: 1.0\n"
        f"1 {NEU_X[0]} {NEU_X[1]} {NEU_X[2]} 255 0 0 0.5 7 0\n2 1.0 2.0 3.0 0 255 0 0.5 8 0\n")
    if smpl:
        align, poses, betas = {}, [], []
        for n, name in enumerate(names):
            R = axis_angle(rng.normal(size=3))
            M = np.eye(4)
            M[:3, :3], M[:3, 3] = NEU_SCALES[n] * R, rng.normal(size=3)
            align[name] = M[:3, :].T.astype(np.float32)  # world = [v, 1] @ A
            poses.append(rng.normal(size=72).astype(np.float32) * 0.3)
            betas.append((rng.normal(size=10) * 0.5).astype(np.float32))
        np.save(root / "alignments.npy", align, allow_pickle=True)
        write_joblib(root / "smpl_output_optimized.pkl",
                     {1: {"pose": poses, "betas": betas}}, protocol=4)
        info.update(align=align, poses=poses, betas=betas)
    return info


@pytest.fixture(scope="module")
def neuman(tmp_path_factory):
    root = tmp_path_factory.mktemp("neuman") / "bike"
    return root, make_neuman(root, np.random.default_rng(11))


# ---------------------------------------------------------------------- NeuMan tests


def test_neuman_split_rule():
    # data_io/neuman_helper.py, create_split_files, worked by hand:
    # N=12: num_val=2, step=int(1/2*12)=6, held=[3, 9] -> test [3], val [9]
    assert neuman_splits(12) == {"train": [0, 1, 2, 4, 5, 6, 7, 8, 10, 11], "val": [9],
                                 "test": [3]}
    # N=23: num_val=4, step=int(0.25*23)=5, held=[2, 7, 12, 17, 22]
    s = neuman_splits(23)
    assert s["test"] == [2, 7] and s["val"] == [12, 17, 22] and len(s["train"]) == 18
    # N=104: num_val=20, step=int(5.2)=5, held=2, 7, ..., 102 (21 frames)
    s = neuman_splits(104)
    assert s["test"] == list(range(2, 52, 5)) and s["val"] == list(range(52, 104, 5))
    for n in (7, 9):
        with pytest.raises(ValueError, match="at least 10 frames"):
            neuman_splits(n)


def test_neuman_frames_cameras_and_units(neuman):
    root, info = neuman
    seq = NeumanSequence(root)
    assert isinstance(seq, Sequence) and len(seq) == NEU_N
    assert seq.names == info["names"]  # file-name order, not images.txt order
    m = seq.meta
    assert (m.width, m.height, m.body_model, m.person_ids, m.split) == (40, 30, "smpl", [0],
                                                                         None)
    k = 1 / np.median(NEU_SCALES)
    assert seq.metres_per_unit == pytest.approx(k) and m.extra["splits"] == neuman_splits(NEU_N)
    assert seq.splits["test"] == [3]
    for i in range(NEU_N):
        uv, z, f = assert_marker_hit(seq, i, NEU_X * k)
        np.testing.assert_allclose(uv, info["uv"][i], atol=1e-6)  # COLMAP's own projection
        assert z == pytest.approx(info["z"][i] * k)
        R, t = info["w2c"][i]
        np.testing.assert_allclose(f.c2w[:3, :3].numpy(), R.T, atol=1e-12)
    cams = seq.cameras()
    assert cams.K.shape == (NEU_N, 3, 3) and cams.c2w.dtype == torch.float64
    xyz, rgb = seq.point_cloud()
    np.testing.assert_allclose(xyz[0], NEU_X * k) and rgb[0].tolist() == [255, 0, 0]
    colmap = NeumanSequence(root, units="colmap")
    assert colmap.metres_per_unit == 1.0
    assert_marker_hit(colmap, 0, NEU_X)


def test_neuman_masks_and_depth(neuman):
    root, info = neuman
    seq = NeumanSequence(root)
    assert seq.has_depth and seq.has_masks
    k = seq.metres_per_unit
    f = seq.frame(2)
    seg = np.asarray(Image.open(root / "segmentations" / info["names"][2]))
    assert torch.equal(f.instance_mask, torch.from_numpy((seg != 255).astype(np.int64)))
    assert f.instance_mask.dtype == torch.int64 and set(f.instance_mask.unique().tolist()) == {0, 1}
    u, v = (int(math.floor(c)) for c in info["uv"][2])
    assert f.depth[v, u].item() == pytest.approx(info["z"][2] * k, rel=1e-6)
    assert not f.depth_valid[0, 0] and f.depth[0, 0] == 0  # negative = invalid
    assert f.depth_valid.sum() == NEU_W * NEU_H - 1 and f.depth.dtype == torch.float32
    f5 = seq.frame(5)  # no depth file: no depth, as NeuMan
    assert not f5.depth_valid.any() and (f5.depth == 0).all()
    trimmed = NeumanSequence(root, max_depth_percentile=95).frame(2)
    assert 0.03 < 1 - trimmed.depth_valid.float().mean().item() < 0.08


def test_neuman_bodies(neuman, tmp_path):
    root, info = neuman
    seq = NeumanSequence(root)
    k = seq.metres_per_unit
    assert seq.has_bodies and seq.body_dims == (24, 10, 0)
    model = SMPLBody(write_synthetic_smpl(tmp_path / "SMPL_NEUTRAL.npz", num_vertices=60,
                                          num_faces=None, seed=3), dtype=torch.float64)
    for i in (0, 7):
        (b,) = seq.frame_bodies(i)
        assert isinstance(b, FrameBody) and b.person_id == 0 and b.visible
        assert b.params.model == "smpl" and b.params.expression.shape == (1, 0)
        np.testing.assert_allclose(b.params.shape[0].numpy(), info["betas"][i], atol=1e-6)
        R = np.stack([axis_angle(a) for a in info["poses"][i].astype(np.float64).reshape(24, 3)])
        np.testing.assert_allclose(b.params.rotations[0].numpy(), R, atol=1e-6)
        verts = model(b.params.to(dtype=torch.float64)).vertices[0].numpy()
        m2w = b.model_to_world.numpy()
        world = verts @ m2w[:3, :3].T + m2w[:3, 3]
        expected = np.hstack([verts, np.ones((len(verts), 1))]) @ info["align"][info["names"][i]]
        np.testing.assert_allclose(world, expected * k, atol=1e-5)
    track = seq.body_track(0)
    assert track.params.shape.shape == (NEU_N, 10) and track.present.all()
    np.testing.assert_allclose(track.params.shape[3].numpy(), info["betas"][3], atol=1e-6)
    np.testing.assert_allclose(seq.body_arrays()["shape"][0], np.mean(info["betas"], axis=0),
                               atol=1e-6)
    assert NeumanSequence(root, smpl=None).has_bodies is False


def test_neuman_is_lazy_and_errors_name_files(tmp_path):
    root = tmp_path / "scene"
    info = make_neuman(root, np.random.default_rng(2), depth=False)
    (root / "images" / info["names"][4]).write_bytes(b"not a png")
    seq = NeumanSequence(root)  # construction reads no image
    assert not seq.has_depth and not seq.frame(0).depth_valid.any()
    with pytest.raises(ValueError, match="00004.png: cannot read image"):
        seq.frame(4)
    with pytest.raises(IndexError):
        seq.frame(NEU_N)
    save_png(root / "segmentations" / info["names"][1], np.zeros((10, 10), np.uint8))
    with pytest.raises(ValueError, match="00001.png: image is 10x10, expected 40x30"):
        seq.frame(1)
    write_colmap_dense(root / "depth_maps" / f"{info['names'][2]}.geometric.bin",
                       np.ones((5, 5)))
    with pytest.raises(ValueError, match="geometric.bin: depth map is 5x5"):
        NeumanSequence(root).frame(2)
    (root / "depth_maps" / f"{info['names'][2]}.geometric.bin").write_bytes(b"40&30&1&\x00")
    with pytest.raises(ValueError, match="header says 40x30x1 values"):
        NeumanSequence(root).frame(2)
    (root / "alignments.npy").rename(root / "moved.npy")
    with pytest.raises(FileNotFoundError, match="alignments.npy does not exist"):
        NeumanSequence(root)
    assert not NeumanSequence(root, units="colmap", smpl=None).has_bodies
    (root / "moved.npy").rename(root / "alignments.npy")
    with pytest.raises(FileNotFoundError, match="smpl_output_romp.pkl"):
        NeumanSequence(root, smpl="romp")
    (root / "images" / info["names"][3]).unlink()
    with pytest.raises(FileNotFoundError, match="00003.png does not exist"):
        NeumanSequence(root)
    (root / "sparse" / "images.txt").write_text("1 0.5 0 0 TX 0 0 1 00000.png\n\n")
    with pytest.raises(ValueError, match="images.txt: malformed image line"):
        NeumanSequence(root)
    (root / "sparse" / "images.txt").unlink()
    with pytest.raises(FileNotFoundError, match="images.txt does not exist"):
        NeumanSequence(root)


# ---------------------------------------------------------------------- EMDB fixture

EMDB_W, EMDB_H, EMDB_N = 36, 48, 4
EMDB_X = np.array([0.3, 1.2, -0.4])  # metres, EMDB world


def look_at_w2c(eye, target, rng):
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(rng.normal(size=3), z)
    x /= np.linalg.norm(x)
    R = np.stack([x, np.cross(z, x), z])  # rows: camera axes in the world
    E = np.eye(4)
    E[:3, :3], E[:3, 3] = R, -R @ eye
    return E


def make_emdb(seq_dir: Path, rng, **changes) -> dict:
    K = np.array([[40.0, 0, 17.6], [0, 41.0, 24.3], [0, 0, 1]])
    extr = np.stack([look_at_w2c(EMDB_X + rng.normal(size=3) + [0, 0, 4], EMDB_X, rng)
                     for _ in range(EMDB_N)])
    data = {
        "gender": "female", "name": f"{seq_dir.parent.name}_{seq_dir.name}", "emdb1": True,
        "emdb2": False, "n_frames": EMDB_N,
        "good_frames_mask": np.array([True, True, False, True]),
        "camera": {"intrinsics": K, "extrinsics": extr, "width": EMDB_W, "height": EMDB_H},
        "smpl": {"poses_root": rng.normal(size=(EMDB_N, 3)),
                 "poses_body": rng.normal(size=(EMDB_N, 69)) * 0.2,
                 "trans": rng.normal(size=(EMDB_N, 3)), "betas": rng.normal(size=10)},
        "kp2d": rng.normal(size=(EMDB_N, 24, 2)),
        "bboxes": {"bboxes": rng.normal(size=(EMDB_N, 4)), "invalid_idxs": np.array([2])},
    }
    for key, value in changes.items():
        section, _, name = key.rpartition(".")
        target = data[section] if section else data
        if value is None:
            del target[name]
        else:
            target[name] = value
    uv = []
    for i in range(EMDB_N):
        x = extr[i, :3, :3] @ EMDB_X + extr[i, :3, 3]
        uv.append((K @ (x / x[2]))[:2])
        img = np.zeros((EMDB_H, EMDB_W, 3), np.uint8)  # JPEG: a 5x5 marker on black
        put_marker(img, uv[-1], radius=2)
        (seq_dir / "images").mkdir(parents=True, exist_ok=True)
        Image.fromarray(img).save(seq_dir / "images" / f"{i:05d}.jpg", quality=95)
    with open(seq_dir / f"{seq_dir.parent.name}_{seq_dir.name}_data.pkl", "wb") as f:
        pickle.dump(data, f, protocol=4)
    return {"data": data, "uv": uv}


# ---------------------------------------------------------------------- EMDB tests


def test_emdb_cameras_bodies_and_missing_modalities(tmp_path):
    seq_dir = tmp_path / "emdb" / "P3" / "12_outdoor_test"
    info = make_emdb(seq_dir, np.random.default_rng(5))
    seq = EmdbSequence(seq_dir)
    m = seq.meta
    assert (len(seq), m.width, m.height, m.fps, m.body_model) == (4, 36, 48, 30.0, "smpl")
    assert m.split == "test" and m.extra["smpl_gender"] == "female" and m.extra["emdb1"]
    extr = info["data"]["camera"]["extrinsics"]
    for i in range(EMDB_N):
        uv, _, f = assert_marker_hit(seq, i, EMDB_X)
        np.testing.assert_allclose(uv, info["uv"][i], atol=1e-9)
        np.testing.assert_allclose(f.c2w.numpy(), np.linalg.inv(extr[i]), atol=1e-12)
    f = seq.frame(1)
    assert not seq.has_depth and not f.depth_valid.any() and (f.depth == 0).all()
    assert not seq.has_masks and (f.instance_mask == 0).all()
    track = seq.body_track(0)
    assert track.visible.tolist() == [True, True, False, True] and track.present.all()
    assert torch.equal(track.model_to_world, torch.eye(4, dtype=torch.float64).expand(4, 4, 4))
    smpl = info["data"]["smpl"]
    aa = np.concatenate([smpl["poses_root"], smpl["poses_body"]], axis=1).reshape(4, 24, 3)
    np.testing.assert_allclose(track.params.rotations[2, 5].numpy(), axis_angle(aa[2, 5]),
                               atol=1e-6)
    np.testing.assert_allclose(track.params.translation.numpy(), smpl["trans"], atol=1e-6)
    np.testing.assert_allclose(track.params.shape[0].numpy(), smpl["betas"], atol=1e-6)
    # A user-supplied masks/ folder is read (not part of the release).
    mask = np.zeros((EMDB_H, EMDB_W), np.uint8)
    mask[10:20, 5:9] = 200
    save_png(seq_dir / "masks" / "00001.png", mask)
    with_masks = EmdbSequence(seq_dir)
    assert with_masks.has_masks and with_masks.frame(1).instance_mask.sum() == 40


def test_emdb_errors_name_file_and_key(tmp_path):
    rng = np.random.default_rng(6)
    seq_dir = tmp_path / "P0" / "01_a"
    with pytest.raises(FileNotFoundError, match="does not exist"):
        EmdbSequence(seq_dir)
    make_emdb(seq_dir, rng, **{"smpl.trans": None})
    with pytest.raises(ValueError, match="P0_01_a_data.pkl: missing key 'smpl.trans'"):
        EmdbSequence(seq_dir)
    make_emdb(seq_dir, rng, **{"camera.extrinsics": np.zeros((3, 4, 4))})
    with pytest.raises(ValueError, match=r"'camera.extrinsics' must have shape \(4, 4, 4\)"):
        EmdbSequence(seq_dir)
    make_emdb(seq_dir, rng, gender="robot")
    with pytest.raises(ValueError, match="gender"):
        EmdbSequence(seq_dir)
    (seq_dir / "P0_01_a_data.pkl").unlink()
    with pytest.raises(FileNotFoundError, match="P0_01_a_data.pkl does not exist"):
        EmdbSequence(seq_dir)


# ---------------------------------------------------------------------- BEDLAM fixture

BED_W, BED_H = 48, 27  # 16:9, as the 36 x 20.25 mm sensor
BED_SCENE = HUMAN3R_TEST_SCENES[2]
BED_P_UNREAL = np.array([480.0, 35.0, 150.0])  # cm, Unreal world
BED_CAMS = [  # x, y, z (cm), yaw, pitch, roll (deg), focal length (mm)
    (10.0, -20.0, 160.0, 4.0, -6.0, 3.0, 30.0),
    (15.0, -10.0, 158.0, -8.0, 2.5, -4.0, 32.0),
    (22.0, 5.0, 150.0, 12.0, 8.0, 10.0, 28.0),
    (30.0, 12.0, 155.0, 3.0, -3.0, 0.0, 36.0),
    (35.0, 20.0, 162.0, -2.0, 0.0, 7.0, 30.0),
]


def unreal_projection(cam, p):
    """Pixel and forward distance (cm) of Unreal point p for a BEDLAM camera, from the
    documented rotation order (bedlam_render, unreal/render/unreal_coordinate_system.md),
    computed in a right-handed mirror of Unreal (X forward, Y left, Z up): yaw to the right
    is -yaw about Z, pitch up is -pitch about the local left axis, roll clockwise is +roll
    about the local forward axis."""
    x, y, z, yaw, pitch, roll, fl = cam

    def rot(axis, deg):
        return axis_angle(np.eye(3)[axis] * math.radians(deg))

    R = rot(2, -yaw) @ rot(1, -pitch) @ rot(0, roll)  # camera -> mirrored world
    local = R.T @ ((p - np.array([x, y, z])) * [1, -1, 1])
    forward, left, up = local
    fx, fy = fl / 36.0 * BED_W, fl / 20.25 * BED_H
    return np.array([BED_W / 2 - fx * left / forward, BED_H / 2 - fy * up / forward]), forward


def make_bedlam(root: Path, rng, *, scene=BED_SCENE, frames=(0, 1, 2, 3, 4)) -> dict:
    sd = root / scene
    seq = "seq_000000"
    sd.mkdir(parents=True)
    with open(sd / "be_seq.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["Index", "Type", "Body", "X", "Y", "Z", "Yaw", "Pitch", "Roll", "Comment"])
        w.writerow([0, "Comment", "None", 0, 0, 0, 0, 0, 0, "target_fps=30"])
        w.writerow([1, "Group", "None", 0, 0, 150, 0, 0, 0, f"sequence_name={seq};frames=5"])
        w.writerow([2, "Body", "rp_alice_posed_001_1234", 100, 0, 0, 90, 0, 0,
                    "start_frame=3;texture_body=x"])
        w.writerow([3, "Body", "rp_bob_posed_002_0042", 200, 50, 0, 45, 0, 0, "start_frame=0"])
        w.writerow([4, "Group", "None", 0, 0, 150, 0, 0, 0, "sequence_name=seq_000001;frames=5"])
        w.writerow([5, "Body", "rp_carl_posed_003_0001", 0, 0, 0, 0, 0, 0, "start_frame=0"])
    cam_csv = sd / "ground_truth" / "camera" / f"{seq}_camera.csv"
    cam_csv.parent.mkdir(parents=True)
    uv, forward = {}, {}
    with open(cam_csv, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["name", "x", "y", "z", "yaw", "pitch", "roll", "focal_length",
                    "sensor_width", "sensor_height", "hfov"])
        for n in range(5):
            cam = BED_CAMS[n]
            w.writerow([f"{seq}_{n:04d}.png", *cam, 36, 20.25, 52])
            uv[n], forward[n] = unreal_projection(cam, BED_P_UNREAL)
    for n in frames:
        stem = f"{seq}_{n:04d}"
        img = noise_image(rng, BED_W, BED_H)
        put_marker(img, uv[n])
        save_png(sd / "png" / seq / f"{stem}.png", img)
        d = rng.uniform(100, 3000, size=(BED_H, BED_W)).astype(np.float32)
        u, v = (int(math.floor(c)) for c in uv[n])
        d[v, u] = forward[n]
        d[0, :3] = [np.inf, 25000.0, np.nan]  # sky: invalid (> 200 m, not finite)
        write_exr(sd / "depth" / seq / f"{stem}_depth.exr", {"Depth": d})
        env = np.full((BED_H, BED_W), 255, np.uint8)
        env[2:10, 2:8] = 0
        env[12:20, 30:40] = 0
        env[25, 45] = 0  # a person pixel in no actor mask
        save_png(sd / "masks" / seq / f"{stem}_env.png", env)
        body = np.zeros_like(env)
        body[2:10, 2:8] = 255
        save_png(sd / "masks" / seq / f"{stem}_00_body.png", body)
        cloth = np.zeros_like(env)
        cloth[12:20, 30:40] = 255
        save_png(sd / "masks" / seq / f"{stem}_01_clothing.png", cloth)
    # Labels: person 0 (alice) in frames 0, 1, 3, 4; person 1 (bob) in 1..3; a row of another
    # sequence. One row per (person, image), a body's rows in frame order, body after body.
    rows = [(seq, n, "rp_alice_posed_001") for n in (0, 1, 3, 4)]
    rows += [(seq, n, "rp_bob_posed_002") for n in (1, 2, 3)]
    rows += [("seq_000001", 0, "rp_carl_posed_003")]
    R = len(rows)
    betas = {"rp_alice_posed_001": rng.normal(size=11), "rp_bob_posed_002": rng.normal(size=11),
             "rp_carl_posed_003": rng.normal(size=11)}
    cam_ext = np.tile(np.eye(4), (R, 1, 1))
    cam_ext[:, :3, 3] = rng.normal(size=(R, 3))
    labels = {
        "imgname": np.array([f"{s}/{s}_{n:04d}.png" for s, n, _ in rows]),
        "pose_cam": rng.normal(size=(R, 165)) * 0.3,
        "shape": np.stack([betas[sub] for *_, sub in rows]),
        "trans_cam": rng.normal(size=(R, 3)) + [0, 0, 5],
        "cam_ext": cam_ext, "cam_int": np.tile(np.eye(3), (R, 1, 1)),
        "gender": np.array(["female"] * R), "sub": np.array([sub for *_, sub in rows]),
        "center": rng.normal(size=(R, 2)), "scale": rng.uniform(size=R),
    }
    (root / "processed_labels").mkdir(exist_ok=True)
    np.savez(root / "processed_labels" / f"{scene}_30fps.npz", **labels)
    return {"scene_dir": sd, "uv": uv, "forward": forward, "labels": labels, "rows": rows}


@pytest.fixture(scope="module")
def bedlam(tmp_path_factory):
    root = tmp_path_factory.mktemp("bedlam")
    return make_bedlam(root, np.random.default_rng(21))


# ---------------------------------------------------------------------- BEDLAM tests


@pytest.mark.filterwarnings("ignore:.*in no actor mask")
def test_bedlam_cameras_depth_and_masks(bedlam):
    seq = BedlamSequence(bedlam["scene_dir"], "seq_000000")
    m = seq.meta
    assert (len(seq), m.width, m.height, m.fps, m.split) == (5, 48, 27, 30.0, "test")
    X = BED_P_UNREAL[[1, 2, 0]] * [1, -1, 1] / 100  # ours = (Y, -Z, X) / 100
    for i in range(5):
        uv, z, f = assert_marker_hit(seq, i, X)
        np.testing.assert_allclose(uv, bedlam["uv"][i], atol=1e-9)
        u, v = (int(math.floor(c)) for c in uv)
        assert f.depth[v, u].item() == pytest.approx(bedlam["forward"][i] / 100, rel=1e-6)
        assert z == pytest.approx(bedlam["forward"][i] / 100)  # EXR depth is z-depth, cm
        c2w = f.c2w.numpy()
        np.testing.assert_allclose(c2w[:3, 3], np.array(BED_CAMS[i][:3])[[1, 2, 0]]
                                   * [1, -1, 1] / 100)
        assert np.linalg.det(c2w[:3, :3]) == pytest.approx(1.0)
    f = seq.frame(0)
    assert not f.depth_valid[0, :3].any() and f.depth_valid.sum() == BED_W * BED_H - 3
    ids = f.instance_mask
    assert (ids[2:10, 2:8] == 1).all() and (ids[12:20, 30:40] == 2).all()
    assert ids.sum() == 48 + 2 * 80  # background (env 255) is 0; the stray pixel stays 0
    with pytest.warns(UserWarning, match="in no actor mask"):
        BedlamSequence(bedlam["scene_dir"], "seq_000000").read_mask(1)


@pytest.mark.filterwarnings("ignore:.*in no actor mask")
def test_bedlam_bodies(bedlam, tmp_path):
    seq = BedlamSequence(bedlam["scene_dir"], "seq_000000")
    assert seq.meta.body_model == "smplx" and seq.body_dims == (55, 11, 0)
    assert seq.meta.person_ids == [0, 1]
    lab = bedlam["labels"]
    alice, bob = seq.body_track(0), seq.body_track(1)
    assert alice.present.tolist() == [True, True, False, True, True]
    assert bob.present.tolist() == [False, True, True, True, False]
    assert [b.person_id for b in seq.frame_bodies(1)] == [0, 1]
    model = SMPLXBody(write_synthetic_smplx(tmp_path / "x.npz", num_vertices=120,
                                            layout="v1.1", seed=2), num_betas=11,
                      dtype=torch.float64)
    for row, (_, n, sub) in enumerate(bedlam["rows"][:7]):
        slot = 0 if sub == "rp_alice_posed_001" else 1
        (b,) = [b for b in seq.frame_bodies(n) if b.person_id == slot]
        np.testing.assert_allclose(b.model_to_world.numpy(), seq.poses()[n].numpy())
        np.testing.assert_allclose(b.params.translation[0].numpy(),
                                   lab["trans_cam"][row] + lab["cam_ext"][row, :3, 3], atol=1e-6)
        R = axis_angle(lab["pose_cam"][row].reshape(55, 3)[22])  # the jaw
        np.testing.assert_allclose(b.params.rotations[0, 22].numpy(), R, atol=1e-6)
        np.testing.assert_allclose(b.params.shape[0].numpy(), lab["shape"][row], atol=1e-6)
        cam_joints = model.posed_joints(b.params.to(dtype=torch.float64))[0].numpy()
        world = cam_joints @ seq.poses()[n, :3, :3].numpy().T + seq.poses()[n, :3, 3].numpy()
        back = (world - seq.poses()[n, :3, 3].numpy()) @ seq.poses()[n, :3, :3].numpy()
        np.testing.assert_allclose(back, cam_joints, atol=1e-9)  # camera frame -> world
    sample = FrameDataset(seq, size=None, max_people=3)[1]  # the datasets accept readers
    assert sample["body_present"].tolist() == [True, True, False]
    assert sample["rgb"].shape == (3, BED_H, BED_W)


def test_bedlam_frame_rate_split_and_errors(tmp_path):
    info = make_bedlam(tmp_path, np.random.default_rng(8), scene="20221010_3-10_500_x",
                       frames=(0, 2, 4))
    seq = BedlamSequence(info["scene_dir"], "seq_000000")
    assert seq.meta.fps == 15.0 and seq.meta.split == "train" and seq.frame_numbers == [0, 2, 4]
    assert seq.body_track(1).present.tolist() == [False, True, False]
    (tmp_path / "processed_labels").rename(tmp_path / "elsewhere")
    with pytest.warns(UserWarning, match="no SMPL-X labels"):
        bare = BedlamSequence(info["scene_dir"], "seq_000000")
    assert not bare.has_bodies and bare.meta.body_model is None
    explicit = BedlamSequence(info["scene_dir"], "seq_000000", labels=tmp_path / "elsewhere")
    assert explicit.has_bodies
    with pytest.raises(FileNotFoundError, match="_6fps.npz or"):
        BedlamSequence(info["scene_dir"], "seq_000000", labels=tmp_path)
    closeup = tmp_path / "20221011_1_250_batch01hand_closeup_suburb_a"
    (closeup / "png" / "seq_000000").mkdir(parents=True)
    with pytest.raises(ValueError, match="closeup"):
        BedlamSequence(closeup, "seq_000000")
    with pytest.raises(FileNotFoundError, match="seq_000009 does not exist"):
        BedlamSequence(info["scene_dir"], "seq_000009")
    cam_csv = info["scene_dir"] / "ground_truth" / "camera" / "seq_000000_camera.csv"
    lines = cam_csv.read_text().splitlines()
    cam_csv.write_text("\n".join(lines[:3]) + "\n")  # rows of frames 0 and 1 only
    with pytest.raises(ValueError, match="no row for seq_000000_0002.png"):
        BedlamSequence(info["scene_dir"], "seq_000000", labels=tmp_path / "elsewhere")
    cam_csv.unlink()
    with pytest.raises(FileNotFoundError, match="seq_000000_camera.csv does not exist"):
        BedlamSequence(info["scene_dir"], "seq_000000", labels=tmp_path / "elsewhere")


# ---------------------------------------------------------------------- open_dataset


def write_synth_sequence(path, rng):
    meta = SequenceMeta(num_frames=0, width=8, height=6, source="test")
    with SequenceWriter(path, meta) as w:
        for _ in range(2):
            w.add_frame(noise_image(rng, 8, 6), rng.uniform(1, 2, size=(6, 8)),
                        np.zeros((6, 8), np.int64),
                        np.array([[8.0, 0, 4], [0, 8, 3], [0, 0, 1]]), np.eye(4))


def test_open_dataset_finds_sequences_in_each_layout(tmp_path, neuman, bedlam):
    rng = np.random.default_rng(9)
    for name in ("b", "a"):
        write_synth_sequence(tmp_path / "synth" / name, rng)
    found = open_dataset(tmp_path / "synth", "synth")
    assert [s.path.name for s in found] == ["a", "b"] and all(type(s) is Sequence for s in found)
    assert len(open_dataset(tmp_path / "synth" / "a", "synth")) == 1

    neuman_root = neuman[0].parent
    assert [s.path.name for s in open_dataset(neuman_root, "neuman")] == ["bike"]
    (seq,) = open_dataset(neuman[0], "neuman", units="colmap")
    assert isinstance(seq, NeumanSequence) and seq.metres_per_unit == 1.0

    for subject, seq_name in (("P0", "01_walk"), ("P0", "02_run"), ("P7", "05_jump")):
        make_emdb(tmp_path / "emdb" / subject / seq_name, rng)
    assert [s.meta.extra["name"] for s in open_dataset(tmp_path / "emdb", "emdb")] == [
        "P0_01_walk", "P0_02_run", "P7_05_jump"]
    assert len(open_dataset(tmp_path / "emdb" / "P0", "emdb")) == 2
    assert len(open_dataset(tmp_path / "emdb" / "P7" / "05_jump", "emdb")) == 1

    (seq,) = open_dataset(bedlam["scene_dir"].parent, "bedlam")
    assert isinstance(seq, BedlamSequence) and seq.meta.extra["sequence"] == "seq_000000"

    with pytest.raises(ValueError, match="unknown dataset format 'kitti'"):
        open_dataset(tmp_path, "kitti")
    with pytest.raises(FileNotFoundError, match="does not exist"):
        open_dataset(tmp_path / "nothing", "emdb")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="no neuman sequences found"):
        open_dataset(tmp_path / "empty", "neuman")
    with pytest.raises(ValueError, match="takes no options"):
        open_dataset(tmp_path / "synth", "synth", units="colmap")

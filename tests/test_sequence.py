"""The on-disk Sequence format: round trip, atomic finish, errors; datasets over it."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from PIL import Image

from gush3r.body import BodyParams
from gush3r.data import (
    ClipDataset,
    FrameBody,
    FrameDataset,
    Sequence,
    SequenceMeta,
    SequenceWriter,
    is_sequence,
)

W, H, J, S, E = 32, 24, 5, 4, 2


def _rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def _c2w(rng: np.random.Generator) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = _rotation(rng)
    m[:3, 3] = rng.normal(size=3)
    return m


def _K(fx: float = 30.0, w: int = W, h: int = H) -> np.ndarray:
    return np.array([[fx, 0.0, w / 2 + 0.25], [0.0, fx * 1.1, h / 2 - 0.5], [0.0, 0.0, 1.0]])


def _params(rng: np.random.Generator, shape: np.ndarray) -> BodyParams:
    rot = np.stack([_rotation(rng) for _ in range(J)])[None]
    return BodyParams(
        rotations=torch.from_numpy(rot).float(),
        shape=torch.from_numpy(shape)[None].float(),
        expression=torch.from_numpy(rng.normal(size=(1, E))).float(),
        translation=torch.from_numpy(rng.normal(size=(1, 3))).float(),
        model="anny",
    )


def write_sequence(path, num_frames=4, people=(3, 7), seed=0, **meta_kw):
    """A small sequence; person people[1] is absent in frame 2 and invisible in frame 1.

    Returns what was written, per frame."""
    rng = np.random.default_rng(seed)
    meta = SequenceMeta(num_frames=num_frames, width=W, height=H, fps=12.5,
                        body_model="anny" if people else None, person_ids=list(people),
                        source="test", seed=seed, split="val", extra={"note": [1, 2]},
                        **meta_kw)
    shapes = {pid: rng.uniform(size=S).astype(np.float32) for pid in people}
    written = []
    with SequenceWriter(path, meta) as w:
        for i in range(num_frames):
            rgb = rng.integers(0, 256, size=(H, W, 3), dtype=np.uint8)
            depth = rng.uniform(0.3, 20.0, size=(H, W))
            depth[0, :4] = [0.0, np.nan, np.inf, -1.0]
            depth[0, 4] = 70.0  # beyond 65.535 m: stored as invalid
            mask = rng.integers(0, len(people) + 1, size=(H, W))
            K, c2w = _K(30.0 + i), _c2w(rng)
            bodies = []
            for k, pid in enumerate(people):
                if k == 1 and i == 2:
                    continue
                bodies.append(FrameBody(pid, _params(rng, shapes[pid]),
                                        torch.from_numpy(_c2w(rng)),
                                        visible=not (k == 1 and i == 1)))
            w.add_frame(rgb, torch.from_numpy(depth), mask, K, torch.from_numpy(c2w), bodies)
            written.append({"rgb": rgb, "depth": depth, "mask": mask, "K": K, "c2w": c2w,
                            "bodies": bodies})
    return written


# ---------------------------------------------------------------------------- round trip


def test_round_trip(tmp_path):
    path = tmp_path / "seq"
    written = write_sequence(path)
    assert is_sequence(path) and not (tmp_path / "seq.partial").exists()
    seq = Sequence(path)
    assert len(seq) == 4
    m = seq.meta
    assert (m.width, m.height, m.fps, m.num_people, m.person_ids) == (W, H, 12.5, 2, [3, 7])
    assert (m.body_model, m.seed, m.split, m.source, m.extra) == ("anny", 0, "val", "test",
                                                                  {"note": [1, 2]})
    raw = json.loads((path / "meta.json").read_text())
    assert raw["format"] == "gush3r-sequence" and raw["version"] == 1
    assert raw["depth_unit_m"] == 0.001

    for i, wr in enumerate(written):
        f = seq.frame(i)
        assert f.index == i
        assert f.rgb.dtype == torch.float32 and f.rgb.shape == (H, W, 3)
        assert torch.equal((f.rgb * 255).round().to(torch.uint8), torch.from_numpy(wr["rgb"]))
        assert np.array_equal(seq.read_rgb(i), wr["rgb"])
        assert f.instance_mask.dtype == torch.int64
        assert np.array_equal(f.instance_mask.numpy(), wr["mask"])
        d = wr["depth"]
        valid = np.isfinite(d) & (d > 0) & (d <= 65.535)
        assert np.array_equal(f.depth_valid.numpy(), valid)
        assert not f.depth_valid[0, :5].any() and (f.depth[~f.depth_valid] == 0).all()
        assert np.abs(f.depth.numpy()[valid] - d[valid]).max() <= 0.0005 + 1e-6
        assert f.K.dtype == torch.float64 and np.array_equal(f.K.numpy(), wr["K"])
        assert np.array_equal(f.c2w.numpy(), wr["c2w"])
        assert f.camera.width == W
        ids = [b.person_id for b in wr["bodies"]]
        assert [b.person_id for b in f.bodies] == ids
        for got, want in zip(f.bodies, wr["bodies"], strict=True):
            for name in ("rotations", "shape", "expression", "translation"):
                assert torch.equal(getattr(got.params, name), getattr(want.params, name)), name
            assert got.params.model == "anny"
            assert torch.equal(got.model_to_world, want.model_to_world)
            assert got.visible == want.visible

    cams = seq.cameras()
    assert cams.num_cameras == 4 and cams.K.dtype == torch.float64
    assert np.array_equal(cams.c2w.numpy(), np.stack([w["c2w"] for w in written]))

    p = seq.body_params(7)
    assert p.batch_size == 4 and p.rotations.shape == (4, J, 3, 3) and p.shape.shape == (4, S)
    assert torch.equal(p.rotations[3], written[3]["bodies"][1].params.rotations[0])
    assert torch.equal(p.shape[0], p.shape[3])
    track = seq.body_track(7)
    assert track.present.tolist() == [True, True, False, True]
    assert track.visible.tolist() == [True, False, False, True]
    assert torch.equal(track.params.rotations[2], torch.eye(3).expand(J, 3, 3))  # filler
    assert track.model_to_world.shape == (4, 4, 4)
    with pytest.raises(ValueError, match="no person 5"):
        seq.body_params(5)


def test_float_rgb_is_rounded_and_num_frames_recorded(tmp_path):
    meta = SequenceMeta(num_frames=99, width=4, height=2)
    rgb = torch.linspace(0, 1, 24).reshape(2, 4, 3)
    with SequenceWriter(tmp_path / "s", meta) as w:
        w.add_frame(rgb, torch.ones(2, 4), np.zeros((2, 4), np.int64), _K(5.0, 4, 2), np.eye(4))
    seq = Sequence(tmp_path / "s")
    assert len(seq) == 1 and seq.meta.num_frames == 1
    assert np.array_equal(seq.read_rgb(0), (rgb.numpy() * 255 + 0.5).astype(np.uint8))
    assert seq.frame(0).bodies == [] and not (tmp_path / "s" / "bodies.npz").exists()


# ---------------------------------------------------------------------------- atomic finish


def test_interrupted_write_leaves_no_sequence(tmp_path):
    path = tmp_path / "seq"
    with pytest.raises(KeyboardInterrupt):
        with SequenceWriter(path, SequenceMeta(2, W, H)) as w:
            w.add_frame(np.zeros((H, W, 3), np.uint8), np.ones((H, W)), np.zeros((H, W), int),
                        _K(), np.eye(4))
            raise KeyboardInterrupt
    assert not path.exists() and not (tmp_path / "seq.partial").exists()

    # a crash (no close, no abort) leaves only the .partial folder, never read as a sequence
    w = SequenceWriter(path, SequenceMeta(2, W, H))
    w.add_frame(np.zeros((H, W, 3), np.uint8), np.ones((H, W)), np.zeros((H, W), int), _K(),
                np.eye(4))
    assert not path.exists() and not is_sequence(path)
    with pytest.raises(FileNotFoundError, match="unfinished"):
        Sequence(path)
    with pytest.raises(ValueError, match="unfinished"):
        Sequence(tmp_path / "seq.partial")
    del w
    # the next writer to the same path starts over
    write_sequence(path, num_frames=1, people=())
    assert len(Sequence(path)) == 1 and not (tmp_path / "seq.partial").exists()


def test_overwrite(tmp_path):
    path = tmp_path / "seq"
    write_sequence(path, num_frames=2, people=())
    with pytest.raises(FileExistsError, match="overwrite"):
        SequenceWriter(path, SequenceMeta(1, W, H))
    with SequenceWriter(path, SequenceMeta(1, W, H), overwrite=True) as w:
        w.add_frame(np.zeros((H, W, 3), np.uint8), np.ones((H, W)), np.zeros((H, W), int),
                    _K(), np.eye(4))
    assert len(Sequence(path)) == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["seq"]


# ---------------------------------------------------------------------------- errors


def test_writer_rejects_bad_frames(tmp_path):
    meta = SequenceMeta(1, W, H, body_model="anny", num_people=1)
    rgb, depth, mask = np.zeros((H, W, 3), np.uint8), np.ones((H, W)), np.zeros((H, W), int)
    rng = np.random.default_rng(0)
    with SequenceWriter(tmp_path / "s", meta) as w:
        with pytest.raises(ValueError, match="frame 0: rgb must be"):
            w.add_frame(np.zeros((H, W + 1, 3)), depth, mask, _K(), np.eye(4))
        with pytest.raises(ValueError, match="instance_mask values"):
            w.add_frame(rgb, depth, mask + 2, _K(), np.eye(4))
        with pytest.raises(ValueError, match="orthonormal"):
            w.add_frame(rgb, depth, mask, _K(), np.diag([2.0, 1.0, 1.0, 1.0]))
        body = FrameBody(5, _params(rng, np.zeros(S, np.float32)), torch.eye(4))
        with pytest.raises(ValueError, match="person_id 5 is not in"):
            w.add_frame(rgb, depth, mask, _K(), np.eye(4), [body])
        body.person_id = 0
        body.params.model = "smplx"
        with pytest.raises(ValueError, match="belong to 'smplx'"):
            w.add_frame(rgb, depth, mask, _K(), np.eye(4), [body])
        body.params.model = "anny"
        w.add_frame(rgb, depth, mask, _K(), np.eye(4), [body])
        other = FrameBody(0, _params(rng, np.ones(S, np.float32)), torch.eye(4))
        with pytest.raises(ValueError, match="shape changed"):
            w.add_frame(rgb, depth, mask, _K(), np.eye(4), [other])
    assert len(Sequence(tmp_path / "s")) == 1
    with pytest.raises(ValueError, match="num_people is 2 but person_ids has 1"):
        SequenceMeta(1, W, H, num_people=2, person_ids=[4])
    with pytest.raises(ValueError, match="split"):
        SequenceMeta(1, W, H, split="training")


def test_reader_errors_name_the_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        Sequence(tmp_path / "nothing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="meta.json"):
        Sequence(tmp_path / "empty")

    path = tmp_path / "seq"
    write_sequence(path, num_frames=3)
    meta_path = path / "meta.json"
    good = json.loads(meta_path.read_text())
    for change, pattern in (({"format": "other"}, "not a gush3r sequence"),
                            ({"version": 2}, "version 2 .*newer")):
        meta_path.write_text(json.dumps({**good, **change}))
        with pytest.raises(ValueError, match=pattern):
            Sequence(path)
    meta_path.write_text("{not json")
    with pytest.raises(ValueError, match="meta.json: not valid JSON"):
        Sequence(path)
    meta_path.write_text(json.dumps({**good, "num_frames": 5}))
    with pytest.raises(ValueError, match=r"cameras.npz: K must have shape \(5, 3, 3\)"):
        Sequence(path)
    meta_path.write_text(json.dumps(good))

    seq = Sequence(path)
    with pytest.raises(IndexError, match="frame 3 out of range"):
        seq.frame(3)
    (path / "rgb" / "000001.png").unlink()
    with pytest.raises(FileNotFoundError, match=r"rgb/000001.png"):
        seq.frame(1)
    Image.fromarray(np.zeros((H, W + 2), np.uint8)).save(path / "masks" / "000002.png")
    with pytest.raises(ValueError, match=r"masks/000002.png: image is 34x24"):
        seq.frame(2)
    (path / "bodies.npz").write_bytes(b"garbage")
    with pytest.raises(ValueError, match="bodies.npz: cannot read"):
        Sequence(path)


# ---------------------------------------------------------------------------- datasets


BLOB_K = np.array([[50.0, 0.0, 31.0], [0.0, 55.0, 25.0], [0.0, 0.0, 1.0]])


def _blob_sequence(path, u: float, v: float, width=64, height=48):
    """One frame: a Gaussian blob centred at continuous pixel (u, v), a person mask around it."""
    xs = np.arange(width) + 0.5
    ys = np.arange(height) + 0.5
    g = np.exp(-((xs[None] - u) ** 2 + (ys[:, None] - v) ** 2) / (2 * 3.0**2))
    rgb = np.repeat(g[..., None], 3, axis=2)
    mask = (np.abs(xs[None] - u) < 4) & (np.abs(ys[:, None] - v) < 4)
    with SequenceWriter(path, SequenceMeta(1, width, height, num_people=1)) as w:
        w.add_frame(rgb, np.full((height, width), 2.0), mask.astype(int), BLOB_K, np.eye(4))


def _centroid(img: torch.Tensor) -> tuple[float, float]:
    h, w = img.shape
    wsum = img.sum()
    u = float((img.sum(0) * (torch.arange(w) + 0.5)).sum() / wsum)
    v = float((img.sum(1) * (torch.arange(h) + 0.5)).sum() / wsum)
    return u, v


@pytest.mark.parametrize("size,crop,mode", [((48, 40), None, "center"),
                                             (40, (30, 20), "center"),
                                             ((96, 60), (80, 56), "random")])
def test_resize_and_crop_keep_K_consistent(tmp_path, size, crop, mode):
    X = torch.tensor([-0.3, 0.2, 2.0], dtype=torch.float64)  # camera = world
    uv = (torch.from_numpy(BLOB_K) @ X / X[2])[:2]
    _blob_sequence(tmp_path / "t", float(uv[0]), float(uv[1]))
    ds = FrameDataset(tmp_path / "t", size=size, crop=crop, crop_mode=mode,
                      generator=torch.Generator().manual_seed(3))
    sample = ds[0]
    rgb, K2 = sample["rgb"], sample["K"].double()
    h, w = rgb.shape[-2:]
    rw, rh = (size, round(48 * size / 64)) if isinstance(size, int) else size
    assert (w, h) == (crop or (rw, rh))
    uv2 = (K2 @ X / X[2])[:2]
    # the intrinsics follow the resize ratios and the crop offset ...
    sx, sy = rw / 64, rh / 48
    x0, y0 = float(uv[0] * sx - uv2[0]), float(uv[1] * sy - uv2[1])
    assert x0 == pytest.approx(round(x0), abs=1e-4) and y0 == pytest.approx(round(y0), abs=1e-4)
    if mode == "center":
        assert (round(x0), round(y0)) == ((rw - w) // 2, (rh - h) // 2)
    # ... and the image content: the blob is where K2 projects the point
    cu, cv = _centroid(rgb[0])
    assert cu == pytest.approx(float(uv2[0]), abs=0.1)
    assert cv == pytest.approx(float(uv2[1]), abs=0.1)
    # depth and masks are resized by the nearest pixel, no new values
    assert set(sample["instance_mask"].unique().tolist()) == {0, 1}
    assert sample["instance_mask"][int(cv), int(cu)] == 1
    assert torch.all(sample["depth"] == 2.0) and sample["depth_valid"].all()


def test_clip_dataset_lengths_and_consecutive_frames(tmp_path):
    write_sequence(tmp_path / "a", num_frames=5, people=(3, 7), seed=1)
    write_sequence(tmp_path / "b", num_frames=3, people=(0,), seed=2)
    paths = [tmp_path / "a", tmp_path / "b"]
    assert len(ClipDataset(paths, 3, size=None)) == 3 + 1
    assert len(ClipDataset(paths, 3, stride=2, size=None)) == 2 + 1
    assert len(ClipDataset(paths, 3, frame_step=2, size=None)) == 1
    assert len(FrameDataset(paths, size=None)) == 8
    with pytest.raises(ValueError, match="no sequence has the 7 frames"):
        ClipDataset(paths, 7)

    ds = ClipDataset(paths, 3, stride=2, size=None, max_people=2)
    seqs = [Sequence(p) for p in paths]
    for n, (s, start) in enumerate([(0, 0), (0, 2), (1, 0)]):
        sample = ds[n]
        assert sample["sequence"] == s
        assert sample["frames"].tolist() == [start, start + 1, start + 2]
        assert sample["rgb"].shape == (3, 3, H, W)
        assert sample["depth"].shape == sample["instance_mask"].shape == (3, H, W)
        for t in range(3):
            f = seqs[s].frame(start + t)
            assert torch.equal(sample["rgb"][t], f.rgb.permute(2, 0, 1))
            assert torch.equal(sample["c2w"][t], f.c2w.float())
        assert sample["body_rotations"].shape == (3, 2, J, 3, 3)
    b = ds[2]  # sequence b: one person, slot 1 is padding
    assert b["person_ids"].tolist() == [0, -1]
    assert not b["body_present"][:, 1].any() and b["body_present"][:, 0].all()
    a = ds[1]  # frames 2..4 of a: person 7 absent in frame 2
    assert a["body_present"][:, 1].tolist() == [False, True, True]

    loader = torch.utils.data.DataLoader(ds, batch_size=2)
    batch = next(iter(loader))
    assert batch["rgb"].shape == (2, 3, 3, H, W) and batch["K"].shape == (2, 3, 3, 3)

    frames = FrameDataset(paths, size=16, max_people=2)
    item = frames[6]
    assert item["frame"] == 1 and item["sequence"] == 1
    assert item["rgb"].shape == (3, 12, 16) and item["K"].shape == (3, 3)
    assert item["body_rotations"].shape == (2, J, 3, 3)
    assert math.isclose(float(item["K"][0, 0]), 31.0 * 16 / 32)


def test_npz_files_are_byte_reproducible():
    import numpy as np

    from gush3r.data.sequence_writer import _npz_bytes

    a = np.arange(12, dtype=np.float64).reshape(3, 4)
    b = np.ones((2, 2), dtype=bool)
    first = _npz_bytes(K=a, visible=b)
    assert first == _npz_bytes(K=a, visible=b)
    import io

    loaded = np.load(io.BytesIO(first))
    assert np.array_equal(loaded["K"], a) and np.array_equal(loaded["visible"], b)


def test_failed_close_leaves_no_partial_folder(tmp_path):
    from gush3r.data.sequence import SequenceMeta, SequenceWriter

    path = tmp_path / "seq"
    meta = SequenceMeta(num_frames=1, width=4, height=3)
    with pytest.raises(FileExistsError, match="appeared while writing"):
        with SequenceWriter(path, meta) as w:
            w.add_frame(np.zeros((3, 4, 3), np.uint8), np.ones((3, 4)), np.zeros((3, 4), int),
                        np.array([[2.0, 0, 2], [0, 2, 1.5], [0, 0, 1]]), np.eye(4))
            path.mkdir()  # someone else finished first
    assert not w.partial_path.exists()


def test_random_crops_differ_across_dataloader_workers(tmp_path):
    write_sequence(tmp_path / "s", num_frames=4, people=())
    seq = Sequence(tmp_path / "s")
    ds = FrameDataset(tmp_path / "s", size=None, crop=(W // 2, H // 2), crop_mode="random",
                      generator=torch.Generator().manual_seed(5))

    def offsets(batch):  # crop offsets: original principal point minus the cropped one
        out = []
        for K, f in zip(batch["K"], batch["frame"], strict=True):
            orig = torch.as_tensor(seq.frame(int(f.reshape(-1)[0])).K, dtype=torch.float64)
            out.append(tuple((orig[:2, 2] - K.reshape(3, 3)[:2, 2].double()).tolist()))
        return out

    loader = torch.utils.data.DataLoader(ds, batch_size=2, num_workers=2, shuffle=False)
    per_worker = [offsets(b) for b in loader]  # batch 0 from worker 0, batch 1 from worker 1
    assert per_worker[0] != per_worker[1]

"""The videos at a useful size: ``video_size`` (the source's size up to 1080p, even, never
upscaled), ``source_camera`` (the network camera re-expressed for the whole source frame) and
``render_input.mp4`` / ``orbit.mp4`` rendered at that size from the Gaussians, not upscaled."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from gush3r.app.exports import source_intrinsics
from gush3r.app.videos import (
    check_video_size,
    source_camera,
    video_seconds,
    video_size,
    write_orbit_video,
    write_render_input_video,
)
from gush3r.camera import Camera
from gush3r.data.transforms import crop_intrinsics, resize_image, scale_intrinsics


# ------------------------------------------------------------------------------ video_size
@pytest.mark.parametrize(("source", "limit", "expected"), [
    ((3840, 2160), 1080, (1920, 1080)),   # 4K landscape -> 1080p
    ((2160, 3840), 1080, (1080, 1920)),   # 4K portrait -> 1080x1920
    ((1920, 1080), 1080, (1920, 1080)),   # already 1080p
    ((3840, 2160), 720, (1280, 720)),
    ((640, 480), 1080, (640, 480)),       # small: not upscaled
    ((641, 481), 1080, (640, 480)),       # odd: made even (down)
    ((4096, 1714), 1080, (1920, 802)),    # 2.39:1 film: the long side bounds it
    ((3000, 3000), 1080, (1080, 1080)),   # square
    ((1080, 1350), 1080, (1080, 1350)),   # 4:5 portrait at its size
    ((3, 5), 1080, (2, 4)),
])
def test_video_size_cases(source, limit, expected):
    assert video_size(*source, limit=limit) == expected


def test_video_size_is_even_never_upscaled_and_fits_the_box():
    rng = np.random.default_rng(3)
    for _ in range(300):
        w, h = (int(v) for v in rng.integers(3, 8000, size=2))
        limit = int(rng.integers(16, 2200))
        W, H = video_size(w, h, limit)
        assert W % 2 == 0 and H % 2 == 0 and W >= 2 and H >= 2
        assert W <= w and H <= h
        assert min(W, H) <= limit and max(W, H) <= limit * 16 / 9 + 1e-6
        # the aspect ratio kept (to the rounding down of each side to even)
        s = W / w
        assert abs(H - h * s) <= 2 + 1e-6 or abs(W - w * H / h) <= 2 + 1e-6
        # as large as the box allows: one more even step would break a bound
        if min(W, H) > 2:
            s_max = min(1.0, limit / min(w, h), limit * 16 / 9 / max(w, h))
            assert W >= w * s_max - 2 and H >= h * s_max - 2


@pytest.mark.parametrize("limit", [0, 15, -1080, 4321, 1080.5, True, "1080", None])
def test_video_size_rejects_bad_limits_naming_the_option(limit):
    with pytest.raises(ValueError, match="--video-size"):
        video_size(1920, 1080, limit)
    with pytest.raises(ValueError, match="--video-size"):
        check_video_size(limit)


def test_check_video_size_accepts_integers():
    assert check_video_size(1080) == 1080 and check_video_size(np.int64(720)) == 720
    assert check_video_size(16) == 16 and check_video_size(4320) == 4320


def test_video_size_rejects_bad_sources():
    with pytest.raises(ValueError, match="width"):
        video_size(0, 1080)
    with pytest.raises(ValueError, match="height"):
        video_size(1920, -2)


# ------------------------------------------------------------------------------ source_camera
def _random_case(rng: np.random.Generator, skew: bool = False):
    """A random network camera, crop and output size (float64, nothing zero)."""
    W0, H0 = (int(v) for v in rng.integers(200, 4000, size=2))
    long = int(rng.integers(96, 700))
    s = long / max(W0, H0)
    Wr, Hr = max(round(W0 * s), 40), max(round(H0 * s), 40)
    x0, y0 = int(rng.integers(1, Wr // 4)), int(rng.integers(1, Hr // 4))
    w, h = Wr - 2 * x0, Hr - 2 * y0
    crop = {"source_size": [W0, H0], "resized_size": [Wr, Hr], "crop_box": [x0, y0]}
    fx, fy = rng.uniform(0.5, 2.0, size=2) * max(w, h)
    cx, cy = rng.uniform(0.3, 0.7) * w, rng.uniform(0.3, 0.7) * h
    sk = rng.uniform(-3.0, 3.0) if skew else 0.0
    K = torch.tensor([[fx, sk, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=torch.float64)
    q = torch.tensor(rng.normal(size=4))
    q = q / q.norm()
    a, b, c, d = q.tolist()
    R = torch.tensor([[1 - 2 * (c * c + d * d), 2 * (b * c - a * d), 2 * (b * d + a * c)],
                      [2 * (b * c + a * d), 1 - 2 * (b * b + d * d), 2 * (c * d - a * b)],
                      [2 * (b * d - a * c), 2 * (c * d + a * b), 1 - 2 * (b * b + c * c)]],
                     dtype=torch.float64)
    c2w = torch.eye(4, dtype=torch.float64)
    c2w[:3, :3], c2w[:3, 3] = R, torch.tensor(rng.normal(size=3))
    size = video_size(W0, H0, int(rng.integers(100, 1200)))
    return Camera(K, c2w, w, h), crop, size


def test_source_camera_matches_source_intrinsics_then_the_resize():
    rng = np.random.default_rng(11)
    for _ in range(50):
        cam, crop, (W, H) = _random_case(rng)
        out = source_camera(cam, crop, (W, H))
        (W0, H0) = crop["source_size"]
        K_src = source_intrinsics(cam.K.numpy(), crop)
        expected = np.diag([W / W0, H / H0, 1.0]) @ K_src
        np.testing.assert_allclose(out.K.numpy(), expected, rtol=1e-12, atol=1e-9)
        assert (out.width, out.height) == (W, H) and out.K.dtype == torch.float64
        assert torch.equal(out.c2w, cam.c2w)


def _project(p_cam: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Camera-frame points ``(N, 3)`` -> pixel coordinates ``(N, 2)``."""
    uvw = p_cam @ K.T
    return uvw[:, :2] / uvw[:, 2:]


def test_source_camera_projects_points_where_the_crop_and_resize_put_them():
    """Hand computation in float64: a world point's network pixel ``(u, v)`` (continuous,
    centres at +0.5) lies at ``((u + left) W0 / Wr) W / W0`` in the output; skew included."""
    rng = np.random.default_rng(12)
    for _ in range(30):
        cam, crop, (W, H) = _random_case(rng, skew=True)
        out = source_camera(cam, crop, (W, H))
        (W0, H0), (Wr, Hr), (x0, y0) = crop["source_size"], crop["resized_size"], \
            crop["crop_box"]
        p_cam = torch.tensor(rng.uniform([-1, -1, 0.5], [1, 1, 5], size=(20, 3)))

        uv = _project(p_cam, cam.K)
        u_out = (uv[:, 0] + x0) * (W0 / Wr) * (W / W0)
        v_out = (uv[:, 1] + y0) * (H0 / Hr) * (H / H0)
        np.testing.assert_allclose(_project(p_cam, out.K).numpy(),
                                   torch.stack([u_out, v_out], -1).numpy(), rtol=1e-11,
                                   atol=1e-8)


def test_source_camera_keeps_dtype_and_batches():
    rng = np.random.default_rng(13)
    cam, crop, size = _random_case(rng)
    c32 = Camera(cam.K.float(), cam.c2w.float(), cam.width, cam.height)
    out = source_camera(c32, crop, size)
    assert out.K.dtype == torch.float32
    np.testing.assert_allclose(out.K.double().numpy(), source_camera(cam, crop, size).K,
                               rtol=1e-6)
    batch = Camera(torch.stack([cam.K, cam.K * torch.tensor([2.0, 2.0, 1.0])[:, None]]),
                   cam.c2w, cam.width, cam.height)
    outs = source_camera(batch, crop, size)
    assert outs.K.shape == (2, 3, 3)
    torch.testing.assert_close(outs.K[0], source_camera(cam, crop, size).K)
    with pytest.raises(ValueError, match="crop"):
        source_camera(cam, {"source_size": [10, 10]}, size)


# ------------------------------------------------------------------------------ end to end
SOURCE = (320, 240)
RESIZED = (80, 60)
CROP_BOX = (8, 6)
CROP = {"source_size": list(SOURCE), "resized_size": list(RESIZED), "crop_box": list(CROP_BOX)}


@pytest.fixture(scope="module")
def scene():
    """A tiny reconstruction of a torus (2 frames) whose network image (64x48) is cut from
    a 320x240 source as ``CROP`` says, and the source frames (rendered at 320x240)."""
    from gush3r.procedural import frame_scene, torus_scene
    from gush3r.render import rasterize
    from gush3r.stream import Reconstruction

    g = torus_scene(12_000, seed=1)
    rec = Reconstruction(sh_degree=1, voxel_size=0.004)
    rec.scene_map.merge(g, torch.ones(g.num))
    frames = []
    for az in (20.0, 35.0):
        src = frame_scene(g, az, 30.0, width=SOURCE[0], height=SOURCE[1])
        src = Camera(src.K.double(), src.c2w.double(), *SOURCE)
        # the network camera, built independently of source_camera
        K = scale_intrinsics(src.K, RESIZED[0] / SOURCE[0], RESIZED[1] / SOURCE[1])
        K = crop_intrinsics(K, *CROP_BOX)
        rec.add_frame(Camera(K, src.c2w, RESIZED[0] - 2 * CROP_BOX[0],
                             RESIZED[1] - 2 * CROP_BOX[1]), [])
        with torch.no_grad():
            frames.append(rasterize(rec.scene_gaussians(), src, sh_degree=1).rgb.clamp(0, 1))
    return rec, frames


def _read_video(path) -> list[np.ndarray]:
    import av

    with av.open(str(path)) as c:
        return [f.to_ndarray(format="rgb24").astype(np.float64) / 255.0
                for f in c.decode(c.streams.video[0])]


def _gradient_energy(img: np.ndarray) -> float:
    return float(np.square(np.diff(img, axis=0)).mean() + np.square(np.diff(img, axis=1)).mean())


def test_source_camera_at_the_resized_size_renders_the_network_image_pixel_for_pixel(scene):
    """At ``size = resized_size`` the output's pixel grid holds the network image's grid
    (offset by the crop box): the renders agree pixel for pixel."""
    rec, _ = scene
    cam = rec.camera(0)
    with torch.no_grad():
        net = rec.render(cam, 0).rgb
        full = rec.render(source_camera(cam, CROP, RESIZED), 0).rgb
    x0, y0 = CROP_BOX
    assert full.shape == (RESIZED[1], RESIZED[0], 3) and float(net.std()) > 0.05
    torch.testing.assert_close(full[y0:y0 + cam.height, x0:x0 + cam.width], net,
                               atol=2e-4, rtol=0)


def test_render_input_video_at_the_source_size_is_rendered_not_upscaled(scene, tmp_path):
    rec, frames = scene
    size = video_size(*SOURCE, limit=120)
    assert size == (160, 120)
    n = write_render_input_video(rec, iter(frames), tmp_path / "ri.mp4", 10.0, crop=CROP,
                                 size=size)
    assert n == 2
    video = _read_video(tmp_path / "ri.mp4")
    assert len(video) == 2
    W, H = size
    for t, frame in enumerate(video):
        assert frame.shape == (H, 2 * W, 3)
        inp, ren = frame[:, :W], frame[:, W:]
        below = slice(16, H)  # under the labels
        # the input half: the whole source frame, resized
        want_in = resize_image(frames[t].permute(2, 0, 1), W, H).permute(1, 2, 0).numpy()
        assert np.abs(inp[below] - want_in[below]).mean() < 0.03
        # the render half: rendered at the video's size with the source camera
        with torch.no_grad():
            direct = rec.render(source_camera(rec.camera(t), CROP, size), t).rgb
        assert np.abs(ren[below] - direct.clamp(0, 1).numpy()[below]).mean() < 0.03
        # ... and sharper than the network-resolution render (same view) upscaled
        with torch.no_grad():
            small = rec.render(source_camera(rec.camera(t), CROP, RESIZED), t).rgb
        up = resize_image(small.permute(2, 0, 1), W, H).permute(1, 2, 0).clamp(0, 1).numpy()
        assert _gradient_energy(ren[below]) > 1.3 * _gradient_energy(up[below])


def test_orbit_video_at_the_source_size(scene, tmp_path):
    rec, _ = scene
    size = (160, 120)
    assert write_orbit_video(rec, tmp_path / "orbit.mp4", 10.0, 3, crop=CROP, size=size) == 3
    video = _read_video(tmp_path / "orbit.mp4")
    assert len(video) == 3 and all(f.shape == (120, 320, 3) for f in video)


def test_videos_at_the_network_size_as_before(scene, tmp_path):
    rec, _ = scene
    cam = rec.camera(0)
    with torch.no_grad():
        crops = [rec.render(rec.camera(t), t).rgb.clamp(0, 1) for t in range(len(rec))]
    assert write_render_input_video(rec, crops, tmp_path / "ri.mp4", 10.0) == 2
    assert _read_video(tmp_path / "ri.mp4")[0].shape == (cam.height, 2 * cam.width, 3)
    assert write_orbit_video(rec, tmp_path / "o.mp4", 10.0, 2) == 2
    assert _read_video(tmp_path / "o.mp4")[0].shape == (cam.height, 2 * cam.width, 3)


def test_video_seconds_is_the_faster_of_two_renders_times_the_frames(scene, monkeypatch):
    import gush3r.app.videos as videos

    rec, _ = scene
    seen, costs, now = [], iter([3.0, 0.5]), [0.0]

    def render(r, cam, t):  # the first render pays a warm-up, the second does not
        seen.append((cam.width, cam.height, t))
        now[0] += next(costs)
        return None

    monkeypatch.setattr(videos, "render_frame", render)
    assert video_seconds(rec, 2, 24, CROP, (160, 120), clock=lambda: now[0]) == \
        pytest.approx(0.5 * 26)
    # at the videos' size, the middle frame, twice
    assert seen == [(160, 120, 1), (160, 120, 1)]
    seen.clear()
    costs, now[0] = iter([1.0, 2.0]), 0.0
    assert video_seconds(rec, 2, 2, clock=lambda: now[0]) == pytest.approx(4.0)
    assert seen[0][:2] == (rec.camera(1).width, rec.camera(1).height)  # the network's size
    assert video_seconds(rec, 0, 0) == 0.0
    with pytest.raises(ValueError, match="both crop and size"):
        video_seconds(rec, 2, 2, crop=CROP)


def test_bad_video_arguments(scene, tmp_path):
    rec, frames = scene
    with pytest.raises(ValueError, match="both crop and size"):
        write_render_input_video(rec, frames, tmp_path / "a.mp4", 10.0, crop=CROP)
    with pytest.raises(ValueError, match="both crop and size"):
        write_orbit_video(rec, tmp_path / "b.mp4", 10.0, 2, size=(160, 120))
    small = [f[:100] for f in frames]
    with pytest.raises(ValueError, match=r"source frame 0 has shape \(100, 320, 3\)"):
        write_render_input_video(rec, small, tmp_path / "c.mp4", 10.0, crop=CROP,
                                 size=(160, 120))
    assert not (tmp_path / "c.mp4").exists() and not (tmp_path / ".c.mp4.partial").exists()


def test_render_input_takes_video_frames_and_uint8(scene, tmp_path):
    from gush3r.data.video import VideoFrame

    rec, frames = scene
    inputs = [VideoFrame(0, 0.0, frames[0]),
              (frames[1].numpy() * 255 + 0.5).astype(np.uint8)]
    assert write_render_input_video(rec, inputs, tmp_path / "ri.mp4", 10.0, crop=CROP,
                                    size=(160, 120)) == 2
    a, b = _read_video(tmp_path / "ri.mp4")
    want = resize_image(frames[1].permute(2, 0, 1), 160, 120).permute(1, 2, 0).numpy()
    assert np.abs(b[16:, :160] - want[16:]).mean() < 0.03

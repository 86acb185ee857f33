import os
from pathlib import Path

import numpy as np
import pytest
import torch

import gush3r.io.atomic as atomic_mod
from gush3r import Gaussians
from gush3r.io.atomic import atomic_write_bytes
from gush3r.io.gaussian_arrays import gaussian_arrays
from gush3r.io.ply import OPACITY_MAX, OPACITY_MIN, load_ply, read_ply_vertices, save_ply
from gush3r.io.splat import load_splat, save_splat
from gush3r.rotation import normalize_quat, quat_to_rotmat
from gush3r.sh import SH_C0, num_sh_bases

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
DONUT = DATA / "donut-3dgs" / "fused.ply"
DONUT_N = 45624


def donut_path() -> Path:
    if not DONUT.is_file():
        reason = f"test data {DONUT} is absent"
        print(reason)
        pytest.skip(reason)
    return DONUT


def make(n: int = 50, degree: int = 3, seed: int = 0, dtype=torch.float32) -> Gaussians:
    g = torch.Generator().manual_seed(seed)
    k = num_sh_bases(degree)
    return Gaussians(
        means=torch.randn(n, 3, generator=g, dtype=dtype),
        quats=normalize_quat(torch.randn(n, 4, generator=g, dtype=dtype)),
        scales=torch.exp(torch.rand(n, 3, generator=g, dtype=dtype) * 8 - 9),
        opacities=torch.rand(n, generator=g, dtype=dtype) * 0.98 + 0.01,
        sh=torch.randn(n, k, 3, generator=g, dtype=dtype),
    )


def assert_bitwise_equal(a: Gaussians, b: Gaussians) -> None:
    for name in Gaussians.FIELDS:
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype and x.shape == y.shape, name
        assert torch.equal(x.view(torch.int32), y.view(torch.int32)), f"{name} differs"


PLY_TYPES = {"f4": "float", "f8": "double", "u1": "uchar", "i4": "int", "i2": "short"}


def write_custom_ply(
    path: Path,
    columns: dict[str, np.ndarray],
    fmt: str = "<",
    extra_elements: str = "",
    extra_after: bytes = b"",
) -> None:
    """Test helper: write a PLY with the given (name -> typed array) vertex properties.

    fmt: '<' or '>' for binary, 'ascii' for ASCII.
    """
    n = len(next(iter(columns.values())))
    fmt_name = {"<": "binary_little_endian", ">": "binary_big_endian", "ascii": "ascii"}[fmt]
    lines = ["ply", f"format {fmt_name} 1.0", "comment written by the gush3r tests"]
    lines.append(extra_elements.rstrip("\n")) if extra_elements else None
    lines.append(f"element vertex {n}")
    for name, arr in columns.items():
        lines.append(f"property {PLY_TYPES[arr.dtype.str[1:]]} {name}")
    lines.append("end_header")
    header = ("\n".join(lines) + "\n").encode("ascii")
    if fmt == "ascii":
        rows = []
        for i in range(n):
            rows.append(" ".join(repr(arr[i].item()) for arr in columns.values()))
        body = ("\n".join(rows) + "\n").encode("ascii")
    else:
        dt = np.dtype([(name, fmt + arr.dtype.str[1:]) for name, arr in columns.items()])
        rec = np.empty(n, dtype=dt)
        for name, arr in columns.items():
            rec[name] = arr
        body = rec.tobytes()
    path.write_bytes(header + body + extra_after)


def raw_columns(g: Gaussians) -> dict[str, np.ndarray]:
    """Stored (INRIA) representation of g, computed here independently in float64."""
    n, k = g.sh.shape[:2]
    sh = g.sh.double().numpy()
    cols = {"x": g.means[:, 0], "y": g.means[:, 1], "z": g.means[:, 2]}
    cols = {key: v.double().numpy() for key, v in cols.items()}
    for c in range(3):
        cols[f"f_dc_{c}"] = sh[:, 0, c]
    for c in range(3):
        for j in range(1, k):
            cols[f"f_rest_{c * (k - 1) + j - 1}"] = sh[:, j, c]
    op = g.opacities.double().numpy()
    cols["opacity"] = np.log(op / (1 - op))
    for i in range(3):
        cols[f"scale_{i}"] = np.log(g.scales[:, i].double().numpy())
    for i in range(4):
        cols[f"rot_{i}"] = g.quats[:, i].double().numpy()
    return {key: v.astype(np.float32) for key, v in cols.items()}


# ---------------------------------------------------------------------- layout


@pytest.mark.parametrize("degree", [0, 1, 2, 3])
def test_save_layout_is_inria(tmp_path, degree):
    g = make(7, degree, seed=degree)
    path = save_ply(tmp_path / "g.ply", g)
    data = path.read_bytes()
    k = num_sh_bases(degree)
    names = (
        ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
        + [f"f_rest_{i}" for i in range(3 * (k - 1))]
        + ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
    )
    header = (
        "ply\nformat binary_little_endian 1.0\nelement vertex 7\n"
        + "".join(f"property float {n}\n" for n in names)
        + "end_header\n"
    ).encode()
    assert data.startswith(header)
    assert len(data) == len(header) + 7 * len(names) * 4
    table = np.frombuffer(data[len(header) :], dtype="<f4").reshape(7, len(names))
    expected = raw_columns(g)
    for i, name in enumerate(names):
        if name in ("nx", "ny", "nz"):
            assert (table[:, i] == 0).all()
        elif name == "opacity":
            np.testing.assert_allclose(table[:, i], expected[name], rtol=1e-6, atol=1e-6)
        else:
            np.testing.assert_array_equal(table[:, i], expected[name], err_msg=name)


def test_f_rest_is_channel_major(tmp_path):
    n, k = 3, 16
    sh = torch.arange(1, n * k * 3 + 1, dtype=torch.float32).reshape(n, k, 3)  # sh[i, j, c]
    g = make(n, 3).replace(sh=sh)
    props = read_ply_vertices(save_ply(tmp_path / "g.ply", g))
    for c in range(3):
        for j in range(1, k):
            np.testing.assert_array_equal(props[f"f_rest_{c * (k - 1) + j - 1}"], sh[:, j, c])
        np.testing.assert_array_equal(props[f"f_dc_{c}"], sh[:, 0, c])


# ---------------------------------------------------------------------- round trips


@pytest.mark.parametrize("degree", [0, 1, 2, 3])
def test_round_trip_random(tmp_path, degree):
    g = make(300, degree, seed=10 + degree)
    a = tmp_path / "a.ply"
    save_ply(a, g)
    h = load_ply(a)
    assert h.sh_degree == degree and len(h) == 300
    for name in ("means", "sh", "quats"):
        assert torch.equal(getattr(h, name), getattr(g, name)), name
    torch.testing.assert_close(h.opacities, g.opacities, rtol=1e-5, atol=1e-7)
    torch.testing.assert_close(h.scales, g.scales, rtol=1e-5, atol=0)
    # save(load(save(g))) writes the same bytes
    b = tmp_path / "b.ply"
    save_ply(b, h)
    assert a.read_bytes() == b.read_bytes()
    # and load is idempotent from there on
    assert_bitwise_equal(load_ply(b), h)


def test_round_trip_stable_over_wide_value_ranges(tmp_path):
    # many stored values over the whole useful range: logit opacity in [-87, 17], log scale in
    # [-20, 5]; load(save(load(f))) must equal load(f) bitwise, save(load(save)) same bytes
    n = 200_000
    gen = np.random.default_rng(1)
    cols = {
        name: gen.standard_normal(n).astype(np.float32)
        for name in ["x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2"]
    }
    cols["opacity"] = gen.uniform(-87.0, 17.0, n).astype(np.float32)
    cols["opacity"][: n // 2] = gen.uniform(-3, 3, n // 2).astype(np.float32)
    for i in range(3):
        cols[f"scale_{i}"] = gen.uniform(-20.0, 5.0, n).astype(np.float32)
    for i in range(4):
        cols[f"rot_{i}"] = gen.standard_normal(n).astype(np.float32)
    f = tmp_path / "f.ply"
    write_custom_ply(f, cols)
    g1 = load_ply(f)
    assert (g1.opacities >= OPACITY_MIN).all() and (g1.opacities <= OPACITY_MAX).all()
    s1 = save_ply(tmp_path / "s1.ply", g1)
    g2 = load_ply(s1)
    assert_bitwise_equal(g2, g1)
    s2 = save_ply(tmp_path / "s2.ply", g2)
    assert s1.read_bytes() == s2.read_bytes()


def test_opacity_extremes(tmp_path):
    g = make(6, 0)
    op = torch.tensor([0.0, 1.0, 1e-30, 0.99999994, 0.5, 1e-7], dtype=torch.float32)
    path = save_ply(tmp_path / "e.ply", g.replace(opacities=op))
    stored = read_ply_vertices(path)["opacity"]
    assert np.isfinite(stored).all()
    assert stored[0] == pytest.approx(-87.33654, abs=1e-3)
    assert stored[1] == pytest.approx(16.635532, abs=1e-4)
    h = load_ply(path)
    expected = torch.tensor(
        [OPACITY_MIN, OPACITY_MAX, 1e-30, 0.99999994, 0.5, 1e-7], dtype=torch.float32
    )
    # 0 and 1 are clamped; small opacities are only as exact as a float32 logit allows
    torch.testing.assert_close(h.opacities, expected, rtol=1e-6, atol=0)
    assert torch.equal(h.opacities[[0, 1, 3, 4]], expected[[0, 1, 3, 4]])


def test_float64_gaussians_and_dtype_device_options(tmp_path):
    g = make(20, 1, dtype=torch.float64)
    path = save_ply(tmp_path / "d.ply", g)
    h = load_ply(path, dtype=torch.float64)
    assert h.dtype == torch.float64
    torch.testing.assert_close(h.means, g.means, rtol=0, atol=1e-6)
    torch.testing.assert_close(h.opacities, g.opacities, rtol=1e-6, atol=1e-7)
    with pytest.raises(ValueError, match="floating"):
        load_ply(path, dtype=torch.int32)


def test_empty_round_trip(tmp_path):
    path = save_ply(tmp_path / "empty.ply", Gaussians.empty(2))
    h = load_ply(path)
    assert len(h) == 0 and h.sh_degree == 2


# ---------------------------------------------------------------------- the donut file


def test_donut_load():
    path = donut_path()
    g = load_ply(path)
    assert len(g) == DONUT_N and g.sh_degree == 0 and g.dtype == torch.float32
    g.validate(quat_atol=1e-6)
    props = read_ply_vertices(path)
    assert list(props) == [
        "x",
        "y",
        "z",
        "f_dc_0",
        "f_dc_1",
        "f_dc_2",
        "opacity",
        "scale_0",
        "scale_1",
        "scale_2",
        "rot_0",
        "rot_1",
        "rot_2",
        "rot_3",
    ]
    np.testing.assert_array_equal(g.means[:, 1].numpy(), props["y"])
    np.testing.assert_array_equal(g.sh[:, 0, 2].numpy(), props["f_dc_2"])
    op64 = 1 / (1 + np.exp(-props["opacity"].astype(np.float64)))
    np.testing.assert_array_equal(g.opacities.numpy(), op64.astype(np.float32))
    np.testing.assert_allclose(g.scales[:, 0].numpy(), np.exp(props["scale_0"]), rtol=1e-6)
    q = np.stack([props[f"rot_{i}"] for i in range(4)], 1).astype(np.float64)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    np.testing.assert_allclose(g.quats.numpy(), q, rtol=0, atol=2e-7)


def test_donut_round_trips(tmp_path):
    path = donut_path()
    g = load_ply(path)
    a = save_ply(tmp_path / "a.ply", g)
    assert_bitwise_equal(load_ply(a), g)  # load(save(load(file))) == load(file)
    b = save_ply(tmp_path / "b.ply", load_ply(a))
    assert a.read_bytes() == b.read_bytes()  # save(load(save(g))) same bytes
    # the re-saved file is in the full INRIA layout (with normals), same values
    raw_in, raw_out = read_ply_vertices(path), read_ply_vertices(a)
    assert "nx" in raw_out and (raw_out["nx"] == 0).all()
    np.testing.assert_array_equal(raw_in["x"], raw_out["x"])
    np.testing.assert_allclose(raw_out["opacity"], raw_in["opacity"], rtol=1e-5, atol=1e-5)


# ---------------------------------------------------------------------- reader flexibility


def test_any_order_extra_properties_types_no_normals(tmp_path):
    g = make(40, 1, seed=3)
    cols = raw_columns(g)
    names = list(cols)
    rng = np.random.default_rng(4)
    rng.shuffle(names)
    mixed = {name: cols[name] for name in names}
    mixed["x"] = mixed["x"].astype(np.float64)  # double
    mixed["red"] = rng.integers(0, 255, 40).astype(np.uint8)  # extra uchar
    mixed["label"] = rng.integers(-5, 5, 40).astype(np.int32)  # extra int
    path = tmp_path / "mixed.ply"
    write_custom_ply(path, mixed)
    ref_path = save_ply(tmp_path / "ref.ply", g)
    assert_bitwise_equal(load_ply(path), load_ply(ref_path))


def test_uchar_and_short_values_are_converted(tmp_path):
    g = make(5, 0, seed=5)
    cols = raw_columns(g)
    cols["f_dc_0"] = np.array([1, 2, 3, 4, 250], dtype=np.uint8)
    cols["f_dc_1"] = np.array([-7, 2, 3, 4, 300], dtype=np.int16)
    path = tmp_path / "u.ply"
    write_custom_ply(path, cols)
    h = load_ply(path)
    assert h.sh[:, 0, 0].tolist() == [1, 2, 3, 4, 250]
    assert h.sh[:, 0, 1].tolist() == [-7, 2, 3, 4, 300]


@pytest.mark.parametrize("fmt", [">", "ascii"])
def test_big_endian_and_ascii(tmp_path, fmt):
    g = make(30, 2, seed=6)
    cols = raw_columns(g)
    path = tmp_path / "other.ply"
    write_custom_ply(path, cols, fmt=fmt)
    ref = load_ply(save_ply(tmp_path / "ref.ply", g))
    assert_bitwise_equal(load_ply(path), ref)


@pytest.mark.parametrize("fmt", ["<", "ascii"])
def test_other_elements_are_skipped(tmp_path, fmt):
    g = make(12, 0, seed=7)
    cols = raw_columns(g)
    path = tmp_path / "el.ply"
    if fmt == "ascii":
        extra_el = "element camera 2\nproperty float fx\nproperty float fy"
        # the camera element (2 lines) precedes the vertices: rewrite by hand
        write_custom_ply(path, cols, fmt="ascii", extra_elements=extra_el)
        text = path.read_bytes().split(b"end_header\n")
        path.write_bytes(text[0] + b"end_header\n100 200\n300 400\n" + text[1] + b"3 0 1 2\n")
    else:
        extra_el = "element camera 2\nproperty float fx\nproperty double fy"
        write_custom_ply(path, cols, fmt="<", extra_elements=extra_el)
        head, body = path.read_bytes().split(b"end_header\n")
        cam = np.array([(1.0, 2.0), (3.0, 4.0)], dtype=[("fx", "<f4"), ("fy", "<f8")]).tobytes()
        path.write_bytes(head + b"end_header\n" + cam + body)
    ref = load_ply(save_ply(tmp_path / "ref.ply", g))
    assert_bitwise_equal(load_ply(path), ref)


def test_crlf_header(tmp_path):
    g = make(4, 0, seed=8)
    cols = raw_columns(g)
    path = tmp_path / "crlf.ply"
    write_custom_ply(path, cols)
    head, body = path.read_bytes().split(b"end_header\n")
    path.write_bytes(head.replace(b"\n", b"\r\n") + b"end_header\r\n" + body)
    assert_bitwise_equal(load_ply(path), load_ply(save_ply(tmp_path / "r.ply", g)))


def test_zero_quaternion_becomes_identity_with_warning(tmp_path):
    cols = raw_columns(make(3, 0, seed=9))
    for i in range(4):
        cols[f"rot_{i}"][1] = 0.0
    path = tmp_path / "z.ply"
    write_custom_ply(path, cols)
    with pytest.warns(UserWarning, match="zero"):
        h = load_ply(path)
    assert h.quats[1].tolist() == [1.0, 0.0, 0.0, 0.0]


def test_unnormalised_quaternions_are_normalised(tmp_path):
    g = make(10, 0, seed=10)
    cols = raw_columns(g)
    for i in range(4):
        cols[f"rot_{i}"] = cols[f"rot_{i}"] * np.float32(3.5)
    path = tmp_path / "q.ply"
    write_custom_ply(path, cols)
    h = load_ply(path)
    torch.testing.assert_close(h.quats, g.quats, rtol=0, atol=3e-7)
    torch.testing.assert_close(quat_to_rotmat(h.quats), quat_to_rotmat(g.quats))


# ---------------------------------------------------------------------- errors


def test_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.ply"):
        load_ply(tmp_path / "nope.ply")


def test_not_a_ply(tmp_path):
    path = tmp_path / "x.ply"
    path.write_bytes(b"\x89PNG\r\n\x1a\n....")
    with pytest.raises(ValueError, match=r"x\.ply: not a PLY file"):
        load_ply(path)
    path.write_bytes(b"")
    with pytest.raises(ValueError, match="not a PLY file"):
        load_ply(path)


def test_truncated_binary(tmp_path):
    path = save_ply(tmp_path / "t.ply", make(10, 1))
    data = path.read_bytes()
    path.write_bytes(data[:-13])
    per_vertex = (9 + 9 + 8) * 4
    with pytest.raises(
        ValueError,
        match=rf"t\.ply: truncated.*{10 * per_vertex} bytes "
        rf"expected.*found {10 * per_vertex - 13}",
    ):
        load_ply(path)


def test_truncated_header_and_ascii(tmp_path):
    path = tmp_path / "h.ply"
    path.write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty float x\n")
    with pytest.raises(ValueError, match="end_header"):
        load_ply(path)
    cols = raw_columns(make(5, 0, seed=11))
    write_custom_ply(path, cols, fmt="ascii")
    lines = path.read_bytes().splitlines(keepends=True)
    path.write_bytes(b"".join(lines[:-2]))
    with pytest.raises(ValueError, match="expected 5 vertex lines, found 3"):
        load_ply(path)


def test_missing_property(tmp_path):
    cols = raw_columns(make(5, 0, seed=12))
    del cols["scale_1"]
    path = tmp_path / "m.ply"
    write_custom_ply(path, cols)
    with pytest.raises(ValueError, match=r"m\.ply: missing required vertex property scale_1"):
        load_ply(path)


def test_bad_f_rest(tmp_path):
    cols = raw_columns(make(5, 1, seed=13))
    del cols["f_rest_8"]
    path = tmp_path / "r.ply"
    write_custom_ply(path, cols)
    with pytest.raises(ValueError, match="found 8 f_rest"):
        load_ply(path)
    cols = raw_columns(make(5, 1, seed=13))
    cols["f_rest_9"] = cols.pop("f_rest_4")
    write_custom_ply(path, cols)
    with pytest.raises(ValueError, match="missing f_rest_4"):
        load_ply(path)


def test_header_errors(tmp_path):
    path = tmp_path / "b.ply"
    base = "ply\nformat {fmt} 1.0\nelement vertex 1\nproperty {t} x\nend_header\n"
    path.write_bytes(base.format(fmt="binary_middle_endian", t="float").encode())
    with pytest.raises(ValueError, match="unsupported PLY format"):
        load_ply(path)
    path.write_bytes(base.format(fmt="binary_little_endian", t="quad").encode())
    with pytest.raises(ValueError, match="unknown PLY property type 'quad'"):
        load_ply(path)
    path.write_bytes(
        b"ply\nformat binary_little_endian 1.0\nelement vertex 1\n"
        b"property list uchar int idx\nend_header\n"
    )
    with pytest.raises(ValueError, match="list properties"):
        load_ply(path)
    path.write_bytes(b"ply\nformat ascii 1.0\nelement face 1\nproperty float a\nend_header\n1\n")
    with pytest.raises(ValueError, match="no 'vertex' element"):
        load_ply(path)


# ---------------------------------------------------------------------- atomic writes


def test_atomic_write_failure_leaves_nothing(tmp_path):
    target = tmp_path / "out.bin"

    def chunks():
        yield b"partial data"
        raise RuntimeError("boom")

    with pytest.raises(RuntimeError, match="boom"):
        atomic_write_bytes(target, chunks())
    assert list(tmp_path.iterdir()) == []
    target.write_bytes(b"old")
    with pytest.raises(RuntimeError, match="boom"):
        atomic_write_bytes(target, chunks())
    assert target.read_bytes() == b"old"
    assert list(tmp_path.iterdir()) == [target]


def test_save_ply_failure_leaves_no_partial_file(tmp_path, monkeypatch):
    g = make(10, 1)
    target = tmp_path / "g.ply"

    def failing_replace(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(atomic_mod.os, "replace", failing_replace)
    with pytest.raises(OSError, match="disk full"):
        save_ply(target, g)
    assert list(tmp_path.iterdir()) == []
    monkeypatch.undo()
    # invalid input fails before anything is written
    with pytest.raises(ValueError, match="scales must be > 0"):
        save_ply(target, g.replace(scales=-g.scales))
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(FileNotFoundError, match="does not exist"):
        save_ply(tmp_path / "missing" / "g.ply", g)
    save_ply(target, g)
    assert [p.name for p in tmp_path.iterdir()] == ["g.ply"]
    assert os.stat(target).st_mode & 0o777 == 0o644


# ---------------------------------------------------------------------- float64 arrays


def test_gaussian_arrays_are_the_fields_in_float64_on_the_cpu():
    g = make(7, 2, seed=30).requires_grad_(True)
    a = gaussian_arrays(g, "here")
    assert list(a) == list(Gaussians.FIELDS)
    for name in Gaussians.FIELDS:
        x = getattr(g, name)
        assert a[name].dtype == np.float64 and a[name].shape == tuple(x.shape), name
        np.testing.assert_array_equal(a[name], x.detach().double().numpy())
    with pytest.raises(TypeError, match="here: expected Gaussians, got dict"):
        gaussian_arrays({}, "here")


# ---------------------------------------------------------------------- .splat


def test_splat_functions_are_still_importable_from_io_ply():
    import gush3r.io.ply as ply
    import gush3r.io.splat as splat

    assert ply.load_splat is splat.load_splat and ply.save_splat is splat.save_splat


def test_splat_layout_known_values(tmp_path):
    # colours outside [0, 1] are clipped; inside they are truncated to 8 bits
    dc = (torch.tensor([[0.5, -0.1, 1.2], [0.2, 0.9, 0.4]]) - 0.5) / SH_C0
    g = Gaussians(
        means=torch.tensor([[1.0, 2.0, 3.0], [-1.0, -2.0, -3.0]]),
        quats=torch.tensor([[1.0, 0.0, 0.0, 0.0], [0.5, -0.5, 0.5, -0.5]]),
        scales=torch.tensor([[0.1, 0.2, 0.3], [1.0, 1.0, 1.0]]),
        opacities=torch.tensor([1.0, 0.5]),
        sh=dc[:, None, :],
    )
    path = save_splat(tmp_path / "k.splat", g)
    data = path.read_bytes()
    assert len(data) == 64
    # Gaussian 1 (volume 1 * opacity 0.5) comes before Gaussian 0 (0.006 * 1)
    first = data[:32]
    assert np.frombuffer(first[:12], "<f4").tolist() == [-1.0, -2.0, -3.0]
    assert np.frombuffer(first[12:24], "<f4").tolist() == [1.0, 1.0, 1.0]
    rgb = np.clip(np.array([0.2, 0.9, 0.4]), 0, 1) * 255
    assert list(first[24:28]) == [int(v) for v in rgb] + [127]
    assert list(first[28:32]) == [192, 64, 192, 64]
    second = data[32:]
    np.testing.assert_array_equal(
        np.frombuffer(second[:24], "<f4"), np.array([1, 2, 3, 0.1, 0.2, 0.3], dtype=np.float32)
    )
    assert list(second[24:28]) == [127, 0, 255, 255]
    assert list(second[28:32]) == [255, 128, 128, 128]


def test_splat_round_trip_lossy(tmp_path):
    g = make(500, 3, seed=20)
    g = g.replace(sh=g.sh * 0.5)  # keep most colours inside [0, 1]
    path = save_splat(tmp_path / "r.splat", g)
    assert path.stat().st_size == 500 * 32
    h = load_splat(path)
    assert len(h) == 500 and h.sh_degree == 0
    importance = (g.scales.double().prod(1) * g.opacities.double()).numpy()
    order = torch.from_numpy(np.argsort(-importance, kind="stable"))
    ref = g[order]
    assert torch.equal(h.means, ref.means) and torch.equal(h.scales, ref.scales)
    rgb_true = (0.5 + SH_C0 * ref.sh[:, 0]).clamp(0, 1)
    rgb = 0.5 + SH_C0 * h.sh[:, 0]
    diff = rgb_true - rgb  # truncation: decoded <= true, by less than 1/255
    assert (diff >= -1e-6).all() and (diff < 1 / 255 + 1e-6).all()
    dop = ref.opacities - h.opacities
    assert (dop >= -1e-6).all() and (dop < 1 / 255 + 1e-6).all()
    # rotation error of the 8-bit quaternion: a few degrees at most
    cos_half = (h.quats * ref.quats).sum(-1).abs().clamp(max=1)
    angle = 2 * torch.rad2deg(torch.acos(cos_half))
    assert angle.max() < 3.0
    h.validate()


def test_splat_donut(tmp_path):
    g = load_ply(donut_path())
    h = load_splat(save_splat(tmp_path / "d.splat", g))
    assert len(h) == DONUT_N
    torch.testing.assert_close(h.means.sort(0).values, g.means.sort(0).values, rtol=0, atol=0)


def test_splat_errors(tmp_path):
    path = tmp_path / "bad.splat"
    path.write_bytes(b"\x00" * 33)
    with pytest.raises(ValueError, match="not a multiple of 32"):
        load_splat(path)
    with pytest.raises(FileNotFoundError, match="missing.splat"):
        load_splat(tmp_path / "missing.splat")
    assert len(load_splat(save_splat(tmp_path / "e.splat", Gaussians.empty()))) == 0

"""SMPLXBody against an independent float64 LBS written here (numpy, loops over joints), on
seeded synthetic files with the real SMPL-X key names and shapes (the real model is licensed
and not available to the tests)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from synthetic_smpl import write_synthetic_smplx  # benchmarks/, see conftest.py

from gush3r.body import BodyModel, BodyParams, SMPLXBody, skin_gaussians
from gush3r.body.skinning import apply_transforms
from gush3r.body.smpl_files import load_model_arrays
from gush3r.body.smplx import (
    SMPLX,
    SMPLX_JOINT_NAMES,
    SMPLX_PARENTS,
    human3r_to_smplx_rotations,
    smplx_to_human3r_rotations,
)
from gush3r.gaussians import Gaussians

# ---------------------------------------------------------------------- independent reference


def rodrigues(axis: np.ndarray, angle: float) -> np.ndarray:
    k = axis / np.linalg.norm(axis)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K


def random_rotations(rng: np.random.Generator, B: int, J: int = 55, max_angle=1.2):
    out = np.empty((B, J, 3, 3))
    for b in range(B):
        for j in range(J):
            out[b, j] = rodrigues(rng.normal(size=3), rng.uniform(-max_angle, max_angle))
    return out


def reference_lbs(path, rot, betas, expr, transl):
    """Plain SMPL-X LBS in float64. rot (B,55,3,3), betas (B,nb), expr (B,ne), transl (B,3)
    numpy. Returns vertices (B,V,3), joints (B,55,3)."""
    d = np.load(path)
    vt = d["v_template"].astype(np.float64)
    sd = d["shapedirs"].astype(np.float64)
    n_shape = 300 if sd.shape[2] == 400 else 10
    pd = d["posedirs"].astype(np.float64)
    if pd.shape[0] == 486:  # (486, 3V) layout
        pd = pd.T.reshape(vt.shape[0], 3, 486)
    Jr = d["J_regressor"].astype(np.float64)
    W = d["weights"].astype(np.float64)
    par = d["kintree_table"][0].astype(np.int64)
    nb, ne = betas.shape[1], expr.shape[1]
    verts, joints = [], []
    for b in range(rot.shape[0]):
        vs = vt + sd[:, :, :nb] @ betas[b] + sd[:, :, n_shape:n_shape + ne] @ expr[b]
        c = Jr @ vs
        feat = np.concatenate([(rot[b, j] - np.eye(3)).reshape(9) for j in range(1, 55)])
        vp = vs + pd @ feat
        G = np.zeros((55, 4, 4))
        for j in range(55):  # the SMPL-X tree has parents before children
            L = np.eye(4)
            L[:3, :3] = rot[b, j]
            if j == 0:
                L[:3, 3] = c[0] + transl[b]
                G[j] = L
            else:
                L[:3, 3] = c[j] - c[par[j]]
                G[j] = G[par[j]] @ L
        A = G.copy()
        for j in range(55):
            A[j, :3, 3] = G[j, :3, 3] - G[j, :3, :3] @ c[j]
        T = np.einsum("vj,jab->vab", W, A)
        verts.append(np.einsum("vab,vb->va", T[:, :3, :3], vp) + T[:, :3, 3])
        joints.append(G[:, :3, 3])
    return np.stack(verts), np.stack(joints)


def make_params(model, rng, B, *, rot=None, scale=1.0):
    rot = random_rotations(rng, B) if rot is None else rot
    return BodyParams(
        rotations=torch.tensor(rot, dtype=model.dtype),
        shape=torch.tensor(rng.normal(size=(B, model.num_betas)) * scale, dtype=model.dtype),
        expression=torch.tensor(rng.normal(size=(B, model.num_expression)) * scale,
                                dtype=model.dtype),
        translation=torch.tensor(rng.normal(size=(B, 3)), dtype=model.dtype),
        model="smplx",
    )


def reference_of(path, p: BodyParams):
    return reference_lbs(path, p.rotations.double().numpy(), p.shape.double().numpy(),
                         p.expression.double().numpy(), p.translation.double().numpy())


# ---------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def full_path(tmp_path_factory):
    """Real sizes: V = 10475, F = 20908, shapedirs (V, 3, 20), float32, root 4294967295."""
    return write_synthetic_smplx(tmp_path_factory.mktemp("smplx") / "SMPLX_NEUTRAL.npz", seed=3)


@pytest.fixture(scope="module")
def full_model(full_path):
    return SMPLXBody(full_path)


@pytest.fixture(scope="module")
def small_path(tmp_path_factory):
    """V = 60, the v1.1 layout (shapedirs 300 + 100), float64, root -1."""
    return write_synthetic_smplx(tmp_path_factory.mktemp("smplx_small") / "small.npz",
                                 num_vertices=60, layout="v1.1", seed=5,
                                 float_dtype=np.float64, root_parent=-1)


@pytest.fixture(scope="module")
def small64(small_path):
    return SMPLXBody(small_path, dtype=torch.float64)


# ---------------------------------------------------------------------- against the reference


def test_full_size_matches_reference(full_model, full_path):
    assert full_model.num_vertices == 10475 and full_model.faces.shape == (20908, 3)
    assert full_model.parents[0] == -1
    rng = np.random.default_rng(0)
    p = make_params(full_model, rng, 2)
    out = full_model(p)
    v_ref, j_ref = reference_of(full_path, p)
    assert np.abs(out.vertices.double().numpy() - v_ref).max() < 1e-5
    assert np.abs(out.joints.double().numpy() - j_ref).max() < 1e-5
    assert out.vertex_transforms.shape == (2, 10475, 4, 4)
    assert out.joint_transforms.shape == (2, 55, 4, 4)


def test_float64_matches_reference_with_v11_split(small64, small_path):
    rng = np.random.default_rng(1)
    for B in (1, 3):
        p = make_params(small64, rng, B, scale=2.0)
        out = small64(p)
        v_ref, j_ref = reference_of(small_path, p)
        np.testing.assert_allclose(out.vertices.numpy(), v_ref, atol=1e-10, rtol=0)
        np.testing.assert_allclose(out.joints.numpy(), j_ref, atol=1e-10, rtol=0)


def test_more_betas_and_fewer_expression(small_path):
    m = SMPLXBody(small_path, num_betas=16, num_expression=3, dtype=torch.float64)
    p = make_params(m, np.random.default_rng(2), 2)
    v_ref, _ = reference_of(small_path, p)
    np.testing.assert_allclose(m(p).vertices.numpy(), v_ref, atol=1e-10, rtol=0)


def test_transposed_posedirs_layout(tmp_path, small_path, small64):
    d = dict(np.load(small_path))
    d["posedirs"] = d["posedirs"].reshape(-1, 486).T.copy()  # (486, 3V)
    np.savez(tmp_path / "t.npz", **d)
    m = SMPLXBody(tmp_path / "t.npz", dtype=torch.float64)
    p = make_params(m, np.random.default_rng(3), 2)
    torch.testing.assert_close(m(p).vertices, small64(p).vertices, rtol=0, atol=1e-12)
    v_ref, _ = reference_of(tmp_path / "t.npz", p)
    np.testing.assert_allclose(m(p).vertices.numpy(), v_ref, atol=1e-10, rtol=0)


def test_zero_pose_zero_shape_is_the_template(full_model, full_path, small64, small_path):
    for model, path in ((full_model, full_path), (small64, small_path)):
        d = np.load(path)
        out = model(model.template_params(2))
        tol = 1e-6 if model.dtype == torch.float32 else 1e-12
        np.testing.assert_allclose(out.vertices[1].double().numpy(), d["v_template"],
                                   atol=tol, rtol=0)
        np.testing.assert_allclose(out.joints[0].double().numpy(),
                                   d["J_regressor"].astype(np.float64) @ d["v_template"],
                                   atol=tol, rtol=0)


def test_pose_offsets_vanish_at_rest(small64):
    eye = torch.eye(3, dtype=torch.float64).expand(2, 55, 3, 3).clone()
    assert small64.pose_offsets(eye).abs().max() == 0
    eye[:, 0] = torch.tensor(rodrigues(np.array([0.3, 1, 0.2]), 0.9))  # the root does not count
    assert small64.pose_offsets(eye).abs().max() == 0
    eye[:, 5] = eye[:, 0]
    assert small64.pose_offsets(eye).abs().max() > 0


# ---------------------------------------------------------------------- canonical and transforms


def test_vertex_transforms_map_canonical_to_posed(full_model):
    rng = np.random.default_rng(4)
    for B in (1, 3):
        p = make_params(full_model, rng, B)
        out = full_model(p)
        can = full_model.canonical(p.shape, p.expression)
        moved = apply_transforms(out.vertex_transforms, can.vertices)
        assert (moved - out.vertices).abs().max() < 1e-5


def test_vertex_transforms_exact_in_float64(small64):
    p = make_params(small64, np.random.default_rng(5), 3, scale=2.0)
    out = small64(p)
    can = small64.canonical(p.shape, p.expression)
    torch.testing.assert_close(apply_transforms(out.vertex_transforms, can.vertices),
                               out.vertices, rtol=0, atol=1e-12)
    assert (out.vertex_transforms[..., 3, :] == torch.tensor([0.0, 0, 0, 1],
                                                             dtype=torch.float64)).all()


def test_rest_params_is_the_canonical_a_pose(small64, small_path):
    rest = small64.rest_params(2)
    assert rest.shape.abs().max() == 0 and rest.translation.abs().max() == 0
    out = small64(rest)
    can = small64.canonical(rest.shape, rest.expression)
    torch.testing.assert_close(out.vertices, can.vertices, rtol=0, atol=1e-12)
    torch.testing.assert_close(out.joint_transforms, can.joint_transforms, rtol=0, atol=1e-12)
    eye = torch.eye(4, dtype=torch.float64).expand_as(out.vertex_transforms)
    torch.testing.assert_close(out.vertex_transforms, eye, rtol=0, atol=1e-10)
    # The A-pose against the reference, pose offsets included.
    v_ref, j_ref = reference_of(small_path, rest)
    np.testing.assert_allclose(can.vertices.numpy(), v_ref, atol=1e-10, rtol=0)
    # Shoulders rotated -45 / +45 degrees about +Z, nothing else.
    R = rest.rotations[0]
    ls, rs = SMPLX_JOINT_NAMES.index("left_shoulder"), SMPLX_JOINT_NAMES.index("right_shoulder")
    c, s = math.cos(math.pi / 4), math.sin(math.pi / 4)
    torch.testing.assert_close(R[ls], torch.tensor([[c, s, 0], [-s, c, 0], [0, 0, 1.0]],
                                                   dtype=torch.float64))
    torch.testing.assert_close(R[rs], torch.tensor([[c, -s, 0], [s, c, 0], [0, 0, 1.0]],
                                                   dtype=torch.float64))
    others = [j for j in range(55) if j not in (ls, rs)]
    assert (R[others] == torch.eye(3, dtype=torch.float64)).all()


def test_load_model_arrays_puts_the_file_in_our_layouts(tmp_path):
    V, P = 40, SMPLX.num_pose_features
    path = write_synthetic_smplx(tmp_path / "m.npz", num_vertices=V, layout="v1.1", seed=5)
    raw = dict(np.load(path))
    a = load_model_arrays(SMPLX, path, num_betas=4, num_expression=3)
    assert {k: v.dtype for k, v in a.items()} == {
        "v_template": np.float64, "shape_basis": np.float64, "pose_basis": np.float64,
        "J_regressor": np.float64, "weights": np.float64, "parents": np.int64,
        "faces": np.int64}
    for key in ("v_template", "J_regressor", "weights"):
        np.testing.assert_array_equal(a[key], raw[key].astype(np.float64))
    # the first 4 of the 300 shape directions, then the first 3 of the 100 expression ones
    dirs = raw["shapedirs"].astype(np.float64)
    want = np.concatenate([dirs[:, :, :4], dirs[:, :, 300:303]], axis=2)  # (V, 3, 7)
    assert a["shape_basis"].shape == (7, 3 * V)
    for k in range(7):
        np.testing.assert_array_equal(a["shape_basis"][k], want[:, :, k].reshape(-1))
    assert a["pose_basis"].shape == (P, 3 * V)
    for k in (0, 17, P - 1):
        np.testing.assert_array_equal(a["pose_basis"][k],
                                      raw["posedirs"][:, :, k].astype(np.float64).reshape(-1))
    assert a["parents"].tolist() == SMPLX_PARENTS  # the root's 4294967295 read as -1
    np.testing.assert_array_equal(a["faces"], raw["f"])
    # posedirs stored as (9 (J - 1), 3V) reads the same
    raw["posedirs"] = raw["posedirs"].reshape(3 * V, P).T
    np.savez(tmp_path / "t.npz", **raw)
    b = load_model_arrays(SMPLX, tmp_path / "t.npz", num_betas=4, num_expression=3)
    np.testing.assert_array_equal(b["pose_basis"], a["pose_basis"])
    with pytest.raises(ValueError, match="num_expression=101, but the file has 100"):
        load_model_arrays(SMPLX, path, num_betas=4, num_expression=101)


def test_a_pose_lowers_arms_on_a_t_pose_skeleton(tmp_path):
    """With joints on a T-pose skeleton (arms along +-X), the A-pose elbows end 45 degrees
    below their shoulders."""
    V = 55 * 2
    d = dict(np.load(write_synthetic_smplx(tmp_path / "a.npz", num_vertices=V, seed=1)))
    pos = np.zeros((55, 3))
    ls, rs = SMPLX_JOINT_NAMES.index("left_shoulder"), SMPLX_JOINT_NAMES.index("right_shoulder")
    le, re = SMPLX_JOINT_NAMES.index("left_elbow"), SMPLX_JOINT_NAMES.index("right_elbow")
    pos[ls], pos[le] = [0.2, 1.4, 0], [0.45, 1.4, 0]
    pos[rs], pos[re] = [-0.2, 1.4, 0], [-0.45, 1.4, 0]
    d["v_template"] = np.concatenate([pos, pos + 0.01])
    d["J_regressor"] = np.eye(55, V)  # joint j = vertex j
    np.savez(tmp_path / "b.npz", **d)
    m = SMPLXBody(tmp_path / "b.npz", dtype=torch.float64)
    j = m.canonical(torch.zeros(1, 10, dtype=torch.float64)).joints[0].numpy()
    for sh, el in ((ls, le), (rs, re)):
        arm = j[el] - j[sh]
        assert abs(np.linalg.norm(arm) - 0.25) < 1e-9
        assert abs(math.degrees(math.atan2(-arm[1], abs(arm[0]))) - 45.0) < 1e-9
        assert abs(arm[2]) < 1e-12


def test_root_rotation_rotates_the_whole_body_about_the_root(small64, small_path):
    d = np.load(small_path)
    R = rodrigues(np.array([0.2, -1.0, 0.4]), 1.1)
    p = small64.template_params(1)
    p.rotations[0, 0] = torch.tensor(R)
    p.translation[0] = torch.tensor([0.1, -0.2, 0.3], dtype=torch.float64)
    out = small64(p)
    c0 = d["J_regressor"][0] @ d["v_template"]
    expected = (d["v_template"] - c0) @ R.T + c0 + [0.1, -0.2, 0.3]
    np.testing.assert_allclose(out.vertices[0].numpy(), expected, atol=1e-12, rtol=0)


def test_batch_equals_one_at_a_time(full_model):
    p = make_params(full_model, np.random.default_rng(6), 3)
    out = full_model(p)
    for b in range(3):
        one = BodyParams(p.rotations[b:b + 1], p.shape[b:b + 1], p.expression[b:b + 1],
                         p.translation[b:b + 1], "smplx")
        o = full_model(one)
        torch.testing.assert_close(o.vertices[0], out.vertices[b], rtol=0, atol=1e-5)
        torch.testing.assert_close(o.vertex_transforms[0], out.vertex_transforms[b],
                                   rtol=0, atol=1e-5)


def test_empty_expression_means_zeros(small64):
    p = make_params(small64, np.random.default_rng(7), 2)
    zero = BodyParams(p.rotations, p.shape, torch.zeros(2, 10, dtype=torch.float64),
                      p.translation, "smplx")
    empty = BodyParams(p.rotations, p.shape, torch.zeros(2, 0, dtype=torch.float64),
                       p.translation, "smplx")
    torch.testing.assert_close(small64(empty).vertices, small64(zero).vertices)


def test_skinning_gaussians_on_canonical_vertices(small64):
    p = make_params(small64, np.random.default_rng(8), 1)
    can = small64.canonical(p.shape, p.expression)
    g = Gaussians.from_points(can.vertices[0], torch.full((60, 3), 0.5, dtype=torch.float64))
    out = small64(p)
    posed = skin_gaussians(g, out.vertex_transforms[0])
    torch.testing.assert_close(posed.means, out.vertices[0], rtol=0, atol=1e-12)


# ---------------------------------------------------------------------- interface and errors


def test_protocol_and_properties(small64):
    assert isinstance(small64, BodyModel)
    assert small64.name == "smplx" and small64.num_joints == 55
    assert small64.joint_names[0] == "pelvis" and small64.joint_names[15] == "head"
    assert small64.joint_names[22:25] == ["jaw", "left_eye", "right_eye"]
    assert small64.joint_names[25] == "left_index1" and small64.joint_names[40] == "right_index1"
    assert len(set(small64.joint_names)) == 55
    w = small64.skinning_weights
    assert w.shape == (60, 55)
    torch.testing.assert_close(w.sum(1), torch.ones(60, dtype=torch.float64))
    assert small64.faces.dtype == torch.long and small64.parents.dtype == torch.long
    assert small64.state_dict() == {}  # the licensed arrays never go into checkpoints


def test_params_of_another_model_are_refused(small64):
    p = small64.rest_params(1)
    with pytest.raises(ValueError, match="anny"):
        small64(BodyParams(p.rotations, p.shape, p.expression, p.translation, "anny"))
    with pytest.raises(ValueError, match="joints"):
        small64(BodyParams(p.rotations[:, :24], p.shape, p.expression, p.translation, "smplx"))
    with pytest.raises(ValueError, match="shape"):
        small64(BodyParams(p.rotations, p.shape[:, :3], p.expression, p.translation, "smplx"))


def test_missing_file_says_how_to_get_it(tmp_path, monkeypatch):
    monkeypatch.setenv("GUSH3R_SMPLX_DIR", str(tmp_path / "env"))
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    with pytest.raises(FileNotFoundError) as err:
        SMPLXBody()
    msg = str(err.value)
    assert "licensed" in msg and "https://smpl-x.is.tue.mpg.de" in msg and "v1.1" in msg
    assert str(tmp_path / "env" / "SMPLX_NEUTRAL.npz") in msg
    assert str(tmp_path / "home/.cache/gush3r/body_models/smplx/SMPLX_NEUTRAL.npz") in msg
    with pytest.raises(FileNotFoundError, match="smpl-x.is.tue.mpg.de"):
        SMPLXBody(tmp_path / "nope.npz")


def test_default_locations_are_searched(tmp_path, monkeypatch, small_path):
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    monkeypatch.setenv("GUSH3R_SMPLX_DIR", str(tmp_path / "env"))
    (tmp_path / "env").mkdir()
    (tmp_path / "env" / "SMPLX_NEUTRAL.npz").write_bytes(small_path.read_bytes())
    assert SMPLXBody().path == tmp_path / "env" / "SMPLX_NEUTRAL.npz"
    assert SMPLXBody(tmp_path / "env").num_vertices == 60  # a folder works too
    monkeypatch.delenv("GUSH3R_SMPLX_DIR")
    cache = tmp_path / "home" / ".cache" / "gush3r" / "body_models" / "smplx"
    cache.mkdir(parents=True)
    (cache / "SMPLX_NEUTRAL.npz").write_bytes(small_path.read_bytes())
    assert SMPLXBody().path == cache / "SMPLX_NEUTRAL.npz"


def _broken(tmp_path, small_path, **changes):
    d = dict(np.load(small_path))
    for k, v in changes.items():
        if v is None:
            del d[k]
        else:
            d[k] = v
    path = tmp_path / "broken.npz"
    np.savez(path, **d)
    return path


@pytest.mark.parametrize("key", ["v_template", "shapedirs", "posedirs", "J_regressor",
                                 "weights", "kintree_table", "f"])
def test_missing_key(tmp_path, small_path, key):
    path = _broken(tmp_path, small_path, **{key: None})
    with pytest.raises(ValueError, match=f"'{key}' is missing") as err:
        SMPLXBody(path)
    assert str(path) in str(err.value)


@pytest.mark.parametrize("key,value,match", [
    ("shapedirs", np.zeros((60, 3, 30)), "30 directions"),
    ("shapedirs", np.zeros((61, 3, 20)), "'shapedirs' must be"),
    ("posedirs", np.zeros((60, 3, 480)), "'posedirs' must be"),
    ("J_regressor", np.zeros((55, 59)), "'J_regressor' must be"),
    ("weights", np.zeros((60, 52)), "'weights' must be"),
    ("weights", np.full((60, 55), 0.5), "summing to 1"),
    ("kintree_table", np.zeros((2, 52), dtype=np.int64), "'kintree_table' must be"),
    ("f", np.full((5, 3), 60, dtype=np.int64), "outside"),
    ("v_template", np.full((60, 3), np.nan), "non-finite"),
])  # fmt: skip
def test_bad_arrays(tmp_path, small_path, key, value, match):
    path = _broken(tmp_path, small_path, **{key: value})
    with pytest.raises(ValueError, match=match) as err:
        SMPLXBody(path)
    assert str(path) in str(err.value) and key in str(err.value)


def test_kintree_root_spellings(tmp_path, small_path):
    kt = np.load(small_path)["kintree_table"].copy()
    kt[0, 0] = -1
    for table in (kt.astype(np.int32), np.where(kt < 0, 4294967295, kt).astype(np.uint32)):
        m = SMPLXBody(_broken(tmp_path, small_path, kintree_table=table))
        assert m.parents.tolist() == [-1, *kt[0, 1:].tolist()]


def test_bad_kintree_and_pickles(tmp_path, small_path):
    kt = np.load(small_path)["kintree_table"].copy()
    kt[0, 3] = 5
    kt[0, 5] = 3  # 3 -> 5 -> 3: a cycle
    with pytest.raises(ValueError, match="cycle"):
        SMPLXBody(_broken(tmp_path, small_path, kintree_table=kt))
    obj = np.empty((), dtype=object)
    obj[()] = {"sparse": True}
    with pytest.raises(ValueError, match="pickled"):
        SMPLXBody(_broken(tmp_path, small_path, J_regressor=obj))
    with pytest.raises(ValueError, match="num_betas"):
        SMPLXBody(small_path, num_betas=301)
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="junk.npz"):
        SMPLXBody(tmp_path / "junk.npz")


# ---------------------------------------------------------------------- Human3R layout


def test_human3r_rotation_layout():
    rng = np.random.default_rng(9)
    h = torch.tensor(random_rotations(rng, 2, 53))
    s = human3r_to_smplx_rotations(h)
    assert s.shape == (2, 55, 3, 3)
    torch.testing.assert_close(s[:, 0:22], h[:, 0:22])  # root + 21 body
    torch.testing.assert_close(s[:, 22], h[:, 52])  # jaw
    torch.testing.assert_close(s[:, 23:25], torch.eye(3, dtype=torch.float64).expand(2, 2, 3, 3))
    torch.testing.assert_close(s[:, 25:40], h[:, 22:37])  # left hand
    torch.testing.assert_close(s[:, 40:55], h[:, 37:52])  # right hand
    torch.testing.assert_close(smplx_to_human3r_rotations(s), h)
    with pytest.raises(ValueError, match="53"):
        human3r_to_smplx_rotations(s)


def test_human3r_round_trip_and_convention(small64, small_path):
    rng = np.random.default_rng(10)
    B = 3
    rot = torch.tensor(random_rotations(rng, B, 53))
    betas = torch.tensor(rng.normal(size=(B, 10)))
    expr = torch.tensor(rng.normal(size=(B, 10)))
    head_t = torch.tensor(rng.normal(size=(B, 3)) + [0, 0, 4])
    p = small64.from_human3r(rot, betas, expr, head_t)
    assert p.model == "smplx" and p.rotations.shape == (B, 55, 3, 3)
    out = small64(p)
    torch.testing.assert_close(out.joints[:, 15], head_t, rtol=0, atol=1e-12)
    back = small64.to_human3r(p)
    for key, value in (("rotations", rot), ("betas", betas), ("expression", expr),
                       ("head_translation", head_t)):
        torch.testing.assert_close(back[key], value, rtol=0, atol=1e-12)
    p2 = small64.from_human3r(**back)
    torch.testing.assert_close(p2.translation, p.translation, rtol=0, atol=1e-12)

    # Human3R's own convention: pose with a zero root, rotate about the pelvis, then put
    # the head at smpl_transl: v_cam = R (v - head) + transl.
    rot55 = human3r_to_smplx_rotations(rot).numpy()
    root = rot55[:, 0].copy()
    rot55[:, 0] = np.eye(3)
    v, j = reference_lbs(small_path, rot55, betas.numpy(), expr.numpy(), np.zeros((B, 3)))
    v_cam = np.einsum("bij,bvj->bvi", root, v - j[:, 15:16]) + head_t.numpy()[:, None]
    np.testing.assert_allclose(out.vertices.numpy(), v_cam, atol=1e-10, rtol=0)


def test_human3r_needs_ten_coefficients(small_path):
    m = SMPLXBody(small_path, num_betas=16)
    with pytest.raises(ValueError, match="10 betas"):
        m.to_human3r(m.rest_params(1))


# ---------------------------------------------------------------------- gradients


def test_gradients_reach_rotations_and_shape(full_model):
    p = make_params(full_model, np.random.default_rng(11), 2)
    for t in (p.rotations, p.shape, p.expression, p.translation):
        t.requires_grad_(True)
    out = full_model(p)
    (out.vertices.square().sum() + out.vertex_transforms.sum()).backward()
    for t in (p.rotations, p.shape, p.expression, p.translation):
        assert t.grad is not None and torch.isfinite(t.grad).all() and t.grad.abs().sum() > 0


def test_gradcheck_small_model(tmp_path):
    path = write_synthetic_smplx(tmp_path / "g.npz", num_vertices=12, seed=2,
                                 float_dtype=np.float64)
    m = SMPLXBody(path, num_betas=3, num_expression=2, dtype=torch.float64)
    rng = np.random.default_rng(12)
    base = torch.tensor(random_rotations(rng, 1))
    joints = [0, 3, 16, 18, 22]  # root, spine, shoulder, elbow, jaw

    def f(rot_sub, betas, expr, transl):
        rot = base.index_copy(1, torch.tensor(joints), rot_sub)
        out = m(BodyParams(rot, betas, expr, transl, "smplx"))
        return out.vertices, out.vertex_transforms, out.joints

    inputs = (base[:, joints].clone().requires_grad_(True),
              torch.tensor(rng.normal(size=(1, 3)), requires_grad=True),
              torch.tensor(rng.normal(size=(1, 2)), requires_grad=True),
              torch.tensor(rng.normal(size=(1, 3)), requires_grad=True))
    assert torch.autograd.gradcheck(f, inputs, fast_mode=True)

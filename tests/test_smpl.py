"""SMPLBody on seeded synthetic files with the real SMPL key names and shapes (the real model is
licensed), against an independent float64 LBS written here; the official ``.pkl`` layout
(a Python 2 pickle with a scipy sparse ``J_regressor`` and chumpy arrays) without scipy or
chumpy code running."""

from __future__ import annotations

import pickle
import sys
import types

import numpy as np
import pytest
import torch
from synthetic_smpl import write_synthetic_smpl, write_synthetic_smplx  # benchmarks/, conftest.py

from gush3r.body import BodyModel, BodyParams, SMPLBody, SMPLXBody
from gush3r.body.skinning import apply_transforms
from gush3r.body.smpl import SMPL_JOINT_NAMES, SMPL_PARENTS, find_smpl_file


def rotation(axis_angle: np.ndarray) -> np.ndarray:
    """Exponential map of a skew matrix (a series, not Rodrigues' formula)."""
    x, y, z = axis_angle
    S = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    out, term = np.eye(3), np.eye(3)
    for n in range(1, 30):
        term = term @ S / n
        out = out + term
    return out


def smpl_reference(path, rotations, betas, translation):
    """Posed SMPL vertices and joints in float64: per body, the rest joints, the pose blend
    shapes, the world transform of each joint by recursion up the tree, then the weighted
    sum of each joint's rigid motion of the rest-pose vertex."""
    d = np.load(path)
    V = d["v_template"].shape[0]
    parents = [int(p) if p < 24 else -1 for p in d["kintree_table"][0]]
    W = d["weights"].astype(np.float64)
    out_v, out_j = [], []
    for R, beta, t in zip(rotations, betas, translation, strict=True):
        shaped = d["v_template"] + np.einsum("vck,k->vc", d["shapedirs"][..., :beta.size], beta)
        rest = d["J_regressor"] @ shaped
        feat = np.concatenate([(R[j] - np.eye(3)).ravel() for j in range(1, 24)])
        posed_rest = shaped + (d["posedirs"].reshape(V * 3, 207) @ feat).reshape(V, 3)
        world = {}

        def transform(j, R=R, rest=rest, t=t, world=world):
            if j not in world:
                local = np.eye(4)
                local[:3, :3] = R[j]
                p = parents[j]
                local[:3, 3] = rest[j] + t if p < 0 else rest[j] - rest[p]
                world[j] = local if p < 0 else transform(p) @ local
            return world[j]

        G = np.stack([transform(j) for j in range(24)])
        moved = np.zeros((V, 3))
        for j in range(24):
            x = posed_rest - rest[j]
            moved += W[:, j:j + 1] * (x @ G[j, :3, :3].T + G[j, :3, 3])
        out_v.append(moved)
        out_j.append(G[:, :3, 3])
    return np.stack(out_v), np.stack(out_j)


def random_params(model, rng, B):
    rot = np.stack([[rotation(rng.normal(size=3) * 0.5) for _ in range(24)] for _ in range(B)])
    return BodyParams(torch.tensor(rot, dtype=model.dtype),
                      torch.tensor(rng.normal(size=(B, model.num_betas)), dtype=model.dtype),
                      torch.zeros(B, 0, dtype=model.dtype),
                      torch.tensor(rng.normal(size=(B, 3)), dtype=model.dtype), "smpl")


def check_against_reference(model, path, p, atol):
    out = model(p)
    v_ref, j_ref = smpl_reference(path, p.rotations.double().numpy(), p.shape.double().numpy(),
                                  p.translation.double().numpy())
    np.testing.assert_allclose(out.vertices.double().numpy(), v_ref, atol=atol, rtol=0)
    np.testing.assert_allclose(out.joints.double().numpy(), j_ref, atol=atol, rtol=0)


@pytest.fixture(scope="module")
def small_path(tmp_path_factory):
    return write_synthetic_smpl(tmp_path_factory.mktemp("smpl") / "SMPL_NEUTRAL.npz",
                                num_vertices=50, num_faces=None, num_betas=300, seed=7,
                                float_dtype=np.float64, root_parent=-1)


@pytest.fixture(scope="module")
def small64(small_path):
    return SMPLBody(small_path, dtype=torch.float64)


def test_real_sizes_and_protocol(tmp_path):
    path = write_synthetic_smpl(tmp_path / "SMPL_NEUTRAL.npz", seed=1)
    m = SMPLBody(path)
    assert isinstance(m, BodyModel) and m.name == "smpl"
    assert (m.num_vertices, m.num_joints, m.num_betas, m.num_expression) == (6890, 24, 10, 0)
    assert m.faces.shape == (13776, 3) and m.skinning_weights.shape == (6890, 24)
    assert m.parents.tolist() == SMPL_PARENTS and m.joint_names == SMPL_JOINT_NAMES
    assert SMPL_PARENTS[22:] == [20, 21] and SMPL_JOINT_NAMES[22:] == ["left_hand", "right_hand"]
    assert m.state_dict() == {}  # the licensed arrays never reach a checkpoint
    check_against_reference(m, path, random_params(m, np.random.default_rng(0), 2), 2e-5)


def test_float64_matches_reference(small64, small_path):
    rng = np.random.default_rng(2)
    for B in (1, 3):
        check_against_reference(small64, small_path, random_params(small64, rng, B), 1e-10)
    m = SMPLBody(small_path, num_betas=300, dtype=torch.float64)
    check_against_reference(m, small_path, random_params(m, rng, 2), 1e-10)


def test_canonical_a_pose_and_exact_vertex_transforms(small64):
    p = random_params(small64, np.random.default_rng(3), 3)
    out = small64(p)
    can = small64.canonical(p.shape)
    torch.testing.assert_close(apply_transforms(out.vertex_transforms, can.vertices),
                               out.vertices, rtol=0, atol=1e-12)
    rest = small64.rest_params(1)
    assert rest.expression.shape == (1, 0)
    torch.testing.assert_close(small64(rest).vertices, small64.canonical(rest.shape).vertices,
                               rtol=0, atol=1e-12)
    turned = [j for j in range(24) if not torch.equal(rest.rotations[0, j],
                                                       torch.eye(3, dtype=torch.float64))]
    assert [SMPL_JOINT_NAMES[j] for j in turned] == ["left_shoulder", "right_shoulder"]


def test_params_of_another_model_and_bad_shapes(small64):
    p = random_params(small64, np.random.default_rng(4), 1)
    with pytest.raises(ValueError, match="'smplx' model"):
        small64(BodyParams(p.rotations, p.shape, p.expression, p.translation, "smplx"))
    with pytest.raises(ValueError, match="expression must be"):
        small64(BodyParams(p.rotations, p.shape, torch.zeros(1, 10, dtype=torch.float64),
                           p.translation, "smpl"))
    with pytest.raises(ValueError, match=r"rotations must be \(B, 24, 3, 3\)"):
        small64._check_rotations(torch.zeros(1, 55, 3, 3))


def test_smplx_is_unchanged_by_the_shared_code(tmp_path):
    m = SMPLXBody(write_synthetic_smplx(tmp_path / "x.npz", num_vertices=80, seed=2))
    assert (m.name, m.num_joints, m.num_expression) == ("smplx", 55, 10)
    with pytest.raises(ValueError, match="SMPL-X key 'f' is missing"):
        d = dict(np.load(tmp_path / "x.npz"))
        del d["f"]
        np.savez(tmp_path / "y.npz", **d)
        SMPLXBody(tmp_path / "y.npz")


# ---------------------------------------------------------------------- the official .pkl


@pytest.fixture
def fake_chumpy(monkeypatch):
    """A stand-in ``chumpy.ch.Ch`` class, only so that pickle can write what real SMPL files
    hold (gush3r must read it without chumpy)."""
    module = types.ModuleType("chumpy.ch")

    class Ch:
        def __init__(self, x):
            self.x = x
            self._dirty_vars = {"x"}

    Ch.__module__, Ch.__qualname__ = "chumpy.ch", "Ch"
    module.Ch = Ch
    monkeypatch.setitem(sys.modules, "chumpy", types.ModuleType("chumpy"))
    monkeypatch.setitem(sys.modules, "chumpy.ch", module)
    return Ch


def write_official_pkl(npz_path, pkl_path, Ch=None):
    sparse = pytest.importorskip("scipy.sparse")
    d = dict(np.load(npz_path))
    d["J_regressor"] = sparse.csc_matrix(d["J_regressor"])
    d["f"] = d["f"].astype(np.uint32)
    d["kintree_table"] = d["kintree_table"].astype(np.int64)
    d["bs_style"], d["bs_type"] = "lbs", "lrotmin"
    if Ch is not None:
        d["shapedirs"], d["v_template"] = Ch(d["shapedirs"]), Ch(d["v_template"])
    with open(pkl_path, "wb") as f:
        pickle.dump(d, f, protocol=2)
    return pkl_path


def test_official_pkl_layout_gives_the_same_model(tmp_path, small_path, small64, fake_chumpy):
    pkl = write_official_pkl(small_path, tmp_path / "SMPL_MALE.pkl", fake_chumpy)
    m = SMPLBody(tmp_path, gender="male", dtype=torch.float64)  # a folder: SMPL_MALE.{npz,pkl}
    assert m.path == pkl and m.gender == "male"
    p = random_params(m, np.random.default_rng(5), 2)
    torch.testing.assert_close(m(p).vertices, small64(p).vertices, rtol=0, atol=1e-12)


def test_pickles_that_would_run_code_are_refused(tmp_path, small_path):
    d = dict(np.load(small_path))
    d["J_regressor"] = types.SimpleNamespace(x=1)
    with open(tmp_path / "evil.pkl", "wb") as f:
        pickle.dump(d, f)
    with pytest.raises(ValueError, match="refusing to load pickled types.SimpleNamespace") as e:
        SMPLBody(tmp_path / "evil.pkl")
    assert "evil.pkl" in str(e.value)


def test_missing_file_says_where_and_how(tmp_path, monkeypatch, small_path):
    monkeypatch.setenv("GUSH3R_SMPL_DIR", str(tmp_path / "env"))
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    with pytest.raises(FileNotFoundError) as err:
        SMPLBody(gender="female")
    msg = str(err.value)
    assert "licensed" in msg and "smpl.is.tue.mpg.de" in msg and "smplify" in msg
    assert str(tmp_path / "env" / "SMPL_FEMALE.npz") in msg
    assert str(tmp_path / "env" / "SMPL_FEMALE.pkl") in msg
    (tmp_path / "env").mkdir()
    (tmp_path / "env" / "SMPL_FEMALE.npz").write_bytes(small_path.read_bytes())
    assert find_smpl_file(gender="female") == tmp_path / "env" / "SMPL_FEMALE.npz"
    with pytest.raises(ValueError, match="gender"):
        SMPLBody(gender="other")


@pytest.mark.parametrize("key,value,match", [
    ("J_regressor", np.zeros((55, 50)), r"SMPL key 'J_regressor' must be \(24, 50\)"),
    ("posedirs", np.zeros((50, 3, 486)), "'posedirs' must be"),
    ("weights", np.full((50, 24), 0.5), "summing to 1"),
    ("kintree_table", np.zeros((2, 55), dtype=np.int64), "'kintree_table' must be"),
    ("shapedirs", np.zeros((50, 3, 5)), "num_betas=10, but the file has 5"),
])  # fmt: skip
def test_bad_arrays_name_file_and_key(tmp_path, small_path, key, value, match):
    d = dict(np.load(small_path))
    d[key] = value
    np.savez(tmp_path / "bad.npz", **d)
    with pytest.raises(ValueError, match=match) as err:
        SMPLBody(tmp_path / "bad.npz")
    assert "bad.npz" in str(err.value)

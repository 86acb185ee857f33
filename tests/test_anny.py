"""AnnyBody: counts, frames, the canonical A-pose, exact canonical-to-posed transforms, and
agreement with the ``anny`` package's own forward (its model, in its Z-up frame).

Needs the optional ``anny`` package (skipped without it, except the import test). The first
run builds anny's cache (about a minute, see docs/body-models.md); later runs load it."""

from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from gush3r.body import BodyModel, BodyParams, skin_gaussians
from gush3r.body.anny import ANNY_NUM_BONES, ANNY_PHENOTYPES, ANNY_TO_MODEL
from gush3r.body.anny_data import anny_cache_dir, load_anny_model
from gush3r.body.skinning import apply_transforms
from gush3r.gaussians import Gaussians
from gush3r.rotation import quat_to_rotmat

ROOT = Path(__file__).resolve().parents[1]


def test_gush3r_imports_without_anny():
    """``import gush3r.body`` never needs anny; AnnyBody() without it says how to install."""
    code = (
        "import sys\n"
        "sys.modules['anny'] = None  # makes `import anny` raise ImportError\n"
        "import gush3r, gush3r.body\n"
        "from gush3r.body import AnnyBody\n"
        "try:\n"
        "    AnnyBody()\n"
        "except ImportError as err:\n"
        "    assert 'pip install anny' in str(err), err\n"
        "    print('ok')\n"
    )
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                         timeout=120)
    assert res.returncode == 0 and res.stdout.strip() == "ok", res.stderr


def test_cache_dir(monkeypatch, tmp_path):
    monkeypatch.setenv("GUSH3R_CACHE_DIR", str(tmp_path))
    assert anny_cache_dir() == tmp_path / "anny"
    assert anny_cache_dir(tmp_path / "x") == tmp_path / "x"
    monkeypatch.delenv("GUSH3R_CACHE_DIR")
    assert anny_cache_dir() == Path.home() / ".cache" / "gush3r" / "anny"


# ------------------------------------------------------------------------------ with anny

@pytest.fixture(scope="module")
def anny():
    try:
        import anny
    except ImportError:
        print("\nSKIP: the optional package 'anny' is not installed (pip install anny)")
        pytest.skip("the optional package 'anny' is not installed (pip install anny)")
    return anny


@pytest.fixture(scope="module")
def body(anny):
    from gush3r.body import AnnyBody

    before = anny.paths.get_anny_cache_path()
    model = AnnyBody()
    assert anny.paths.get_anny_cache_path() == before  # anny's global setting restored
    return model


def test_load_anny_model_reads_the_built_cache_and_restores_annys_setting(anny, body):
    before = anny.paths.get_anny_cache_path()
    model = load_anny_model(body.cache_dir)  # built by the fixture: a load, not a build
    assert anny.paths.get_anny_cache_path() == before
    assert isinstance(model, anny.Anny)
    assert tuple(model.phenotype_labels) == ANNY_PHENOTYPES
    assert model.bone_count == ANNY_NUM_BONES
    assert any(body.cache_dir.glob("*/build_compact_model_data_*.safetensors"))


def random_rotations(B: int, J: int, gen: torch.Generator, max_angle: float | None = None):
    """Uniform random rotations, or axis-angle ones with |angle| <= max_angle."""
    if max_angle is None:
        return quat_to_rotmat(torch.randn(B, J, 4, generator=gen))
    axis = torch.nn.functional.normalize(torch.randn(B, J, 3, generator=gen), dim=-1)
    angle = (torch.rand(B, J, 1, generator=gen) * 2 - 1) * max_angle
    half = angle / 2
    return quat_to_rotmat(torch.cat([torch.cos(half), torch.sin(half) * axis], dim=-1))


def random_params(body, B: int, seed: int, max_angle: float | None = 1.0) -> BodyParams:
    gen = torch.Generator().manual_seed(seed)
    return BodyParams(rotations=random_rotations(B, body.num_joints, gen, max_angle),
                      shape=torch.rand(B, 6, generator=gen),
                      expression=torch.zeros(B, 0),
                      translation=torch.randn(B, 3, generator=gen),
                      model="anny")


def joint(body, name: str) -> int:
    return body.joint_names.index(name)


def test_counts_and_weights(body):
    assert isinstance(body, BodyModel)
    assert body.name == "anny"
    assert body.num_vertices == 13718
    assert body.num_joints == 104 == len(body.joint_names) == len(set(body.joint_names))
    assert body.faces.shape == (27420, 3) and body.faces.dtype == torch.long
    assert int(body.faces.min()) == 0 and int(body.faces.max()) == body.num_vertices - 1
    assert body.joint_names[0] == "root" and int(body.parents[0]) == -1
    assert (body.parents[1:] >= 0).all()
    assert body.phenotype_names == ANNY_PHENOTYPES
    assert tuple(body.anny_model().phenotype_labels) == ANNY_PHENOTYPES
    W = body.skinning_weights
    assert W.shape == (13718, 104) and (W >= 0).all()
    torch.testing.assert_close(W.sum(1), torch.ones(13718), atol=1e-6, rtol=0)


def test_vertex_transforms_map_canonical_to_posed(body):
    for seed, max_angle in ((0, 1.0), (1, None)):
        params = random_params(body, 3, seed, max_angle)
        out = body(params)
        canon = body.canonical(params.shape)
        assert out.vertices.shape == (3, 13718, 3)
        assert out.vertex_transforms.shape == (3, 13718, 4, 4)
        assert out.joints.shape == (3, 104, 3) and out.joint_transforms.shape == (3, 104, 4, 4)
        skinned = apply_transforms(out.vertex_transforms, canon.vertices)
        assert (skinned - out.vertices).abs().max() < 1e-5
    # and through skin_gaussians, one Gaussian per vertex
    V = body.num_vertices
    g = Gaussians(canon.vertices[0], torch.tensor([[1.0, 0, 0, 0]]).repeat(V, 1),
                  torch.full((V, 3), 0.01), torch.full((V,), 0.5), torch.zeros(V, 1, 3))
    posed = skin_gaussians(g, out.vertex_transforms[0])
    assert (posed.means - out.vertices[0]).abs().max() < 1e-5


def test_matches_anny_forward(body):
    model = body.anny_model()
    for seed, max_angle in ((2, 0.8), (3, None)):
        params = random_params(body, 2, seed, max_angle)
        out = body(params)
        inputs = body.to_anny_inputs(params)
        ref = model(**inputs)
        C = ANNY_TO_MODEL
        assert (ref["vertices"] @ C.T - out.vertices.double()).abs().max() < 1e-4
        assert (ref["bone_poses"][..., :3, 3] @ C.T - out.joints.double()).abs().max() < 1e-4
        # Anny's rest mesh of the phenotype is our identity pose (Anny's blend, our frame)
        rest = body(BodyParams(torch.eye(3).expand(2, 104, 3, 3), params.shape,
                               params.expression, torch.zeros(2, 3), "anny"))
        assert (ref["rest_vertices"] @ C.T - rest.vertices.double()).abs().max() < 1e-4
        back = body.from_anny_inputs(**inputs)
        torch.testing.assert_close(back.rotations, params.rotations, atol=1e-5, rtol=0)
        torch.testing.assert_close(back.translation, params.translation, atol=1e-5, rtol=0)
        torch.testing.assert_close(back.shape, params.shape, atol=1e-6, rtol=0)


def test_root_rotation_rotates_the_body_about_the_root(body):
    gen = torch.Generator().manual_seed(4)
    params = body.rest_params(2)
    params.shape = torch.rand(2, 6, generator=gen)
    R = random_rotations(2, 1, gen)[:, 0]
    canon = body.canonical(params.shape)
    params.rotations[:, 0] = R
    out = body(params)
    root = canon.joints[:, :1]  # (B, 1, 3)
    expected = ((canon.vertices - root) @ R.transpose(-1, -2)) + root
    assert (out.vertices - expected).abs().max() < 1e-5
    # translation moves the root
    params.translation = torch.tensor([[0.1, -0.2, 0.3], [1.0, 2.0, 3.0]])
    moved = body(params)
    assert (moved.vertices - out.vertices - params.translation[:, None]).abs().max() < 1e-5
    assert (moved.joints[:, 0] - root[:, 0] - params.translation).abs().max() < 1e-5


def arm_angles(body, joints: torch.Tensor, side: str):
    """Degrees below horizontal of shoulder->elbow and elbow->wrist, and their out-of-plane
    (Z) fraction."""
    s, e, w = (joints[:, joint(body, f"{b}.{side}")] for b in ("upperarm01", "lowerarm01", "wrist"))
    out = []
    for d in (e - s, w - e):
        out.append(torch.rad2deg(torch.atan2(-d[:, 1], d[:, [0, 2]].norm(dim=1))))
        out.append(d[:, 2].abs() / d.norm(dim=1))
    return out


def test_a_pose_frames_and_facing(body):
    mean = body.canonical(torch.full((1, 6), 0.5))
    gen = torch.Generator().manual_seed(5)
    S = torch.cat([torch.rand(16, 6, generator=gen), torch.zeros(1, 6), torch.ones(1, 6)])
    others = body.canonical(S)
    for side, sign in (("L", 1), ("R", -1)):
        upper, upper_z, fore, fore_z = arm_angles(body, mean.joints, side)
        assert abs(float(upper) - 45) < 0.01 and abs(float(fore) - 45) < 0.01
        assert float(upper_z) < 1e-4 and float(fore_z) < 1e-4  # frontal plane, straight elbow
        upper, _, fore, _ = arm_angles(body, others.joints, side)
        assert ((upper - 45).abs() < 4).all() and ((fore - 45).abs() < 4).all()
        # left arm towards +X
        assert sign * float(mean.joints[0, joint(body, f"wrist.{side}"), 0]) > 0.3
    J = mean.joints[0]
    V = mean.vertices[0]
    # Y-up: head above feet; standing height of the mean phenotype about 1.6 m
    assert J[joint(body, "head"), 1] - J[joint(body, "foot.L"), 1] > 1.2
    assert 1.5 < float(V[:, 1].max() - V[:, 1].min()) < 1.8
    # facing +Z: eyes in front of the head joint, toes in front of the feet, nose in front
    assert J[joint(body, "eye.L"), 2] > J[joint(body, "head"), 2] + 0.03
    assert J[joint(body, "toe1-1.R"), 2] > J[joint(body, "foot.R"), 2] + 0.05
    head = V[V[:, 1] > J[joint(body, "eye.L"), 1] - 0.05]
    assert head[:, 2].max() > J[joint(body, "head"), 2] + 0.08
    # rest_params is the mean-phenotype A-pose, forward of it the canonical body
    rp = body.rest_params(1)
    torch.testing.assert_close(rp.shape, torch.full((1, 6), 0.5))
    assert rp.expression.shape == (1, 0) and not rp.translation.any()
    out = body(rp)
    assert (out.vertices - mean.vertices).abs().max() < 1e-6
    torch.testing.assert_close(out.vertex_transforms, torch.eye(4).expand(1, 13718, 4, 4),
                               atol=1e-5, rtol=0)


def test_phenotype_changes_the_shape(body):
    def height(value):
        s = torch.full((1, 6), 0.5)
        s[0, ANNY_PHENOTYPES.index("height")] = value
        v = body.canonical(s).vertices[0]
        return float(v[:, 1].max() - v[:, 1].min())

    h = [height(x) for x in (0.0, 0.5, 1.0)]
    assert h[0] + 0.05 < h[1] < h[2] - 0.05
    s = torch.full((1, 6), 0.5)
    s[0, ANNY_PHENOTYPES.index("weight")] = 1.0
    assert (body.canonical(s).vertices - body.canonical(torch.full((1, 6), 0.5)).vertices
            ).abs().max() > 0.01


def test_canonical_depends_on_phenotype_only(body):
    params = random_params(body, 2, 6)
    first = body.canonical(params.shape)
    body(params)  # a forward in between changes nothing
    again = body.canonical(params.shape)
    assert torch.equal(first.vertices, again.vertices)
    assert torch.equal(first.joint_transforms, again.joint_transforms)
    a_pose = body(BodyParams(body.a_pose_rotations.expand(2, -1, -1, -1), params.shape,
                             params.expression, torch.zeros(2, 3), "anny"))
    assert (a_pose.vertices - first.vertices).abs().max() < 1e-6
    other = body.canonical(params.shape.flip(0))
    assert (other.vertices - first.vertices).abs().max() > 0.01


def test_batches(body):
    params = random_params(body, 3, 7)
    out = body(params)
    for b in range(3):
        one = body(BodyParams(params.rotations[b:b + 1], params.shape[b:b + 1],
                              params.expression[b:b + 1], params.translation[b:b + 1], "anny"))
        assert one.vertices.shape == (1, 13718, 3)
        assert (one.vertices[0] - out.vertices[b]).abs().max() < 1e-5
        assert (one.vertex_transforms[0] - out.vertex_transforms[b]).abs().max() < 1e-5
    torch.testing.assert_close(body.posed_joints(params), out.joints)


def test_gradients(body):
    params = random_params(body, 2, 8)
    rot = params.rotations.clone().requires_grad_(True)
    shape = params.shape.clone().requires_grad_(True)
    transl = params.translation.clone().requires_grad_(True)
    out = body(BodyParams(rot, shape, params.expression, transl, "anny"))
    w = torch.randn(out.vertices.shape, generator=torch.Generator().manual_seed(9))
    loss = (out.vertices * w).sum() + out.vertex_transforms.sum() + out.joints.sum()
    loss.backward()
    for g in (rot.grad, shape.grad, transl.grad):
        assert g is not None and torch.isfinite(g).all() and g.abs().max() > 0
    assert (shape.grad.abs() > 0).all()  # every phenotype value moves the body


def test_rejects_wrong_params(body):
    good = body.rest_params(2)

    def with_(**kw):
        fields = dict(rotations=good.rotations, shape=good.shape, expression=good.expression,
                      translation=good.translation, model="anny")
        fields.update(kw)
        return BodyParams(**fields)

    with pytest.raises(ValueError, match="smplx"):
        body(with_(model="smplx"))
    with pytest.raises(ValueError, match="55 joints"):
        body(with_(rotations=torch.eye(3).expand(2, 55, 3, 3)))
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        body(with_(shape=torch.full((2, 6), 1.5)))
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        body(with_(shape=torch.full((2, 6), -0.1)))
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        body(with_(shape=torch.full((2, 6), math.nan)))
    with pytest.raises(ValueError, match=r"\(B, 6\)"):
        body(with_(shape=torch.zeros(2, 10)))
    with pytest.raises(ValueError, match="expression"):
        body(with_(expression=torch.zeros(2, 10)))
    with pytest.raises(ValueError, match="not finite"):
        body(with_(rotations=torch.full((2, 104, 3, 3), math.nan)))
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        body.canonical(torch.full((1, 6), 2.0))

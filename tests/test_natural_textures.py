"""Natural-image textures for the synthetic data (dead leaves, ``textures="natural"``)."""

from __future__ import annotations

import numpy as np
import pytest

from gush3r.data.sequence import Sequence
from gush3r.data.synth import generate_sequence
from gush3r.data.synth.generator import plan_sequence
from gush3r.data.synth.textures import Texture, dead_leaves, naturalised, random_texture


def _slice(tex: Texture, n: int = 256, side: float = 4.0) -> np.ndarray:
    x, y = np.meshgrid(np.linspace(0, side, n), np.linspace(0, side, n))
    p = np.stack([x.ravel(), y.ravel(), np.full(n * n, 0.37)], 1)
    return tex(p).reshape(n, n, 3)


def _spectrum_slope(g: np.ndarray) -> float:
    """The log-log slope of the radially averaged power spectrum (natural images: about
    -2)."""
    n = g.shape[0]
    F = np.abs(np.fft.fftshift(np.fft.fft2(g - g.mean()))) ** 2
    yy, xx = np.indices(F.shape)
    r = np.hypot(yy - n / 2, xx - n / 2).astype(int)
    prof = np.bincount(r.ravel(), F.ravel()) / np.bincount(r.ravel())
    f = np.arange(4, n // 4)
    return float(np.polyfit(np.log(f), np.log(prof[f]), 1)[0])


def test_dead_leaves_have_natural_statistics():
    tex = Texture("leaves", (0.6, 0.3, 0.2), (0.2, 0.4, 0.6), scale=1.0, octaves=3, salt=5,
                  grain=0.0)
    img = _slice(tex)
    assert img.dtype == np.float32 and (img >= 0).all() and (img <= 1).all()
    g = img.mean(-1)
    # a power law near natural images' (-2); white noise is 0, a smooth blend far steeper
    assert -3.2 < _spectrum_slope(g) < -1.8
    # flat leaves with sharp edges: most neighbours equal, yet many distinct leaves
    same = (np.abs(np.diff(g, axis=1)) < 1e-6).mean()
    assert same > 0.85 and len(np.unique(np.round(g, 5))) > 60
    # leaves at several sizes: the finest level adds leaves the coarse one lacks
    p = np.random.default_rng(0).uniform(0, 4, (4000, 3))
    w1, _ = dead_leaves(p, 9, levels=1)
    w3, _ = dead_leaves(p, 9, levels=3)
    assert len(np.unique(w3)) > 1.5 * len(np.unique(w1))
    np.testing.assert_array_equal(dead_leaves(p, 9)[0], dead_leaves(p, 9)[0])


def test_naturalised_keeps_colours_and_scale():
    rng = np.random.default_rng(3)
    tex = random_texture(rng, kinds=("stripes",), size=0.5)
    assert naturalised(np.random.default_rng(1), tex, p=0.0) is tex
    leaf = naturalised(np.random.default_rng(1), tex, p=1.0)
    assert leaf.kind == "leaves" and leaf.color_a == tex.color_a and leaf.scale == tex.scale
    solid = random_texture(rng, kinds=("solid",))
    assert naturalised(np.random.default_rng(2), solid, p=1.0).color_b != solid.color_b


def test_natural_plans_change_only_the_materials(body):
    a = plan_sequence(3200, 6, 128, 96, (2, 3), body=body)
    b = plan_sequence(3200, 6, 128, 96, (2, 3), body=body, textures="natural")
    np.testing.assert_array_equal(a.c2w, b.c2w)
    for pa, pb in zip(a.people, b.people, strict=True):
        np.testing.assert_array_equal(pa.rotations, pb.rotations)
        assert pa.appearance.materials[:2] == pb.appearance.materials[:2]  # skin, hair
    kinds_a = [m.kind for m in a.scene.materials]
    kinds_b = [m.kind for m in b.scene.materials]
    assert "leaves" not in kinds_a and "leaves" in kinds_b and len(kinds_a) == len(kinds_b)
    with pytest.raises(ValueError, match="textures"):
        plan_sequence(3200, 6, 128, 96, (2, 3), body=body, textures="photos")


def test_natural_sequences_record_their_textures(tmp_path, body):
    path = generate_sequence(tmp_path / "n", 2, 96, 72, 3201, (1, 1), body=body,
                             textures="natural")
    assert Sequence(path).meta.extra["settings"]["textures"] == "natural"
    with pytest.raises(FileExistsError, match="textures"):
        generate_sequence(tmp_path / "n", 2, 96, 72, 3201, (1, 1), body=body)
    plain = generate_sequence(tmp_path / "p", 2, 96, 72, 3201, (1, 1), body=body)
    assert "textures" not in Sequence(plain).meta.extra["settings"]
    assert not np.array_equal(Sequence(path).frame(0).rgb.numpy(),
                              Sequence(plain).frame(0).rgb.numpy())

"""People's look: phenotypes, body parts from the skinning weights, clothing materials.

Body parts come from the dominant bone of each triangle (the bone with the largest skinning
weight summed over its three vertices): ``head`` (neck, head, eyes), ``torso`` (root,
spine, clavicles, shoulders), ``upper_arm``, ``lower_arm``, ``hand`` (wrist, fingers),
``hips`` (Anny's ``pelvis.L/R``), ``upper_leg``, ``lower_leg``, ``foot`` (foot, toes).
Head triangles above the eyes or behind the ears are ``hair``, unless the person is bald.

Clothing per person: a top (torso and upper arms, lower arms with long sleeves), a bottom
(hips and upper legs, lower legs for trousers), shoes; skin on the rest. Every piece gets a
procedural texture (solid, stripes, checker, value noise) evaluated at the canonical A-pose
position of the surface, so patterns move with the body.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
import torch

from gush3r.body import AnnyBody
from gush3r.data.synth.textures import Texture, random_texture

__all__ = ["PARTS", "Appearance", "bone_part", "face_parts", "random_appearance",
           "random_phenotype"]

PARTS = ("head", "torso", "upper_arm", "lower_arm", "hand", "hips", "upper_leg", "lower_leg",
         "foot", "hair")

#: Phenotype ranges (order of ``ANNY_PHENOTYPES``): adults of all builds.
PHENOTYPE_RANGES = ((0.0, 1.0), (0.5, 0.9), (0.2, 0.8), (0.2, 0.8), (0.2, 0.8), (0.2, 0.8))

_SKIN = np.array([[0.96, 0.80, 0.69], [0.89, 0.67, 0.54], [0.78, 0.55, 0.40],
                  [0.60, 0.40, 0.27], [0.42, 0.27, 0.17], [0.29, 0.19, 0.12]])
_HAIR = np.array([[0.08, 0.06, 0.05], [0.22, 0.14, 0.08], [0.45, 0.30, 0.16],
                  [0.80, 0.68, 0.45], [0.55, 0.55, 0.55], [0.50, 0.20, 0.08]])


def bone_part(name: str) -> str:
    """The body part of one of Anny's bones."""
    base = name.split(".")[0]
    if base.startswith(("neck", "head", "eye")):
        return "head"
    if base.startswith(("upperarm",)):
        return "upper_arm"
    if base.startswith(("lowerarm",)):
        return "lower_arm"
    if base.startswith(("wrist", "finger", "metacarpal")):
        return "hand"
    if base.startswith("pelvis"):
        return "hips"
    if base.startswith("upperleg"):
        return "upper_leg"
    if base.startswith("lowerleg"):
        return "lower_leg"
    if base.startswith(("foot", "toe")):
        return "foot"
    return "torso"  # root, spine, clavicle, shoulder


@functools.lru_cache(maxsize=2)
def _face_bones(body: AnnyBody) -> np.ndarray:
    W = body.skinning_weights.detach().double().cpu().numpy()
    f = body.faces.cpu().numpy()
    return np.argmax(W[f[:, 0]] + W[f[:, 1]] + W[f[:, 2]], axis=1)


def face_parts(body: AnnyBody, canonical: np.ndarray, hair: bool) -> np.ndarray:
    """``(F,)`` index into :data:`PARTS` of every triangle of ``body`` (canonical vertices
    ``(V, 3)`` of the person decide where the hair is)."""
    names = body.joint_names
    lut = np.array([PARTS.index(bone_part(n)) for n in names])
    parts = lut[_face_bones(body)]
    if hair:
        f = body.faces.cpu().numpy()
        centre = canonical[f].mean(axis=1)
        eye = 0.5 * (canonical_joint(body, canonical, "eye.L")
                     + canonical_joint(body, canonical, "eye.R"))
        head = parts == PARTS.index("head")
        above = centre[:, 1] > eye[1] + 0.035
        behind = (centre[:, 2] < eye[2] - 0.09) & (centre[:, 1] > eye[1] - 0.06)
        parts = np.where(head & (above | behind), PARTS.index("hair"), parts)
    return parts


def canonical_joint(body: AnnyBody, canonical: np.ndarray, name: str) -> np.ndarray:
    """Approximate canonical position of bone ``name``: the weighted mean of its vertices."""
    j = body.joint_names.index(name)
    w = body.skinning_weights[:, j].detach().double().cpu().numpy()
    return (w[:, None] * canonical).sum(0) / max(w.sum(), 1e-12)


@dataclass
class Appearance:
    """One person's look.

    Attributes:
        shape: ``(6,)`` phenotype values.
        materials: textures; ``face_material`` indexes them.
        face_material: ``(F,)`` int32.
        tex_coords: ``(V, 3)`` float32 canonical vertices (texture coordinates).
    """

    shape: np.ndarray
    materials: list[Texture]
    face_material: np.ndarray
    tex_coords: np.ndarray


def random_phenotype(rng: np.random.Generator) -> np.ndarray:
    return np.array([rng.uniform(lo, hi) for lo, hi in PHENOTYPE_RANGES])


def _garment(rng: np.random.Generator, size: float, colour=None) -> Texture:
    kinds = ("solid", "solid", "stripes", "checker", "noise")
    return random_texture(rng, kinds=kinds, size=size, colour=colour, contrast=0.3)


def random_appearance(rng: np.random.Generator, body: AnnyBody,
                      shape: np.ndarray | None = None) -> Appearance:
    """A random phenotype (unless given) and outfit for ``body``."""
    if shape is None:
        shape = random_phenotype(rng)
    with torch.no_grad():
        canonical = body.canonical(torch.as_tensor(shape[None], dtype=body.dtype)).vertices[0]
    canonical = canonical.double().cpu().numpy()
    bald = rng.uniform() < 0.1
    parts = face_parts(body, canonical, hair=not bald)
    skin_tone = _SKIN[rng.integers(len(_SKIN))] * rng.uniform(0.92, 1.05)
    skin = Texture("noise", tuple(np.clip(skin_tone, 0, 1)),
                   tuple(np.clip(skin_tone * 0.93, 0, 1)), scale=0.04, octaves=2, grain=0.02,
                   salt=int(rng.integers(2**31 - 1)))
    hair_c = _HAIR[rng.integers(len(_HAIR))] * rng.uniform(0.85, 1.1)
    hair = Texture("noise", tuple(np.clip(hair_c, 0, 1)), tuple(np.clip(hair_c * 0.7, 0, 1)),
                   scale=0.01, octaves=2, grain=0.05, salt=int(rng.integers(2**31 - 1)))
    top = _garment(rng, rng.uniform(0.03, 0.12))
    bottom_colours = [(0.15, 0.22, 0.40), (0.08, 0.08, 0.09), (0.60, 0.52, 0.38),
                      (0.35, 0.35, 0.37), None]
    c = bottom_colours[rng.integers(len(bottom_colours))]
    bottom = _garment(rng, rng.uniform(0.03, 0.12), colour=c)
    shoe_c = tuple(float(x) for x in rng.uniform(0.03, 0.35) * np.ones(3)
                   + rng.uniform(-0.03, 0.03, size=3)) if rng.uniform() < 0.7 else None
    shoes = random_texture(rng, kinds=("solid",), colour=shoe_c)
    materials = [skin, hair, top, bottom, shoes]
    long_sleeves = rng.uniform() < 0.5
    trousers = rng.uniform() < 0.7
    by_part = {"head": 0, "hair": 1, "torso": 2, "upper_arm": 2,
               "lower_arm": 2 if long_sleeves else 0, "hand": 0, "hips": 3, "upper_leg": 3,
               "lower_leg": 3 if trousers else 0, "foot": 4}
    lut = np.array([by_part[p] for p in PARTS], np.int32)
    return Appearance(shape=np.asarray(shape, np.float64), materials=materials,
                      face_material=lut[parts], tex_coords=canonical.astype(np.float32))

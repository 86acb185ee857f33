"""The Anny body model (NAVER LABS' ``anny`` package) behind the :class:`BodyModel` interface.

Anny is a MakeHuman-based parametric body: 6 phenotype values in ``[0, 1]`` blend shape
targets into a rest mesh (13,718 vertices, 27,420 triangles with the ``"anny"`` topology) and a
rest skeleton (104 bones with the ``"anny"`` rig), which linear blend skinning poses. Its code
is Apache-2.0 and its data (MakeHuman assets) CC0, so it ships and runs offline.

What is taken from ``anny`` and what is ours:

- ``anny`` builds the model data once (about a minute, cached on disk: :mod:`gush3r.body.anny_data`)
  and computes, at every call, the blend-shape coefficients of the phenotype values
  (``anny.models.phenotype.phenotype_blendshape_weights`` and the compact-basis projection);
- everything else is plain torch on buffers extracted here: the rest mesh and rest joints of a
  phenotype (template + coefficients x blend shapes), the canonical A-pose, forward kinematics
  and skinning (:mod:`gush3r.body.skinning`). No warp, no ``anny`` forward at run time.

Frames: Anny is Z-up, the person facing -Y, their left towards +X (Blender's convention). Ours
is Y-up, facing +Z, left towards +X (SMPL-X's). One fixed rotation, ``ANNY_TO_MODEL`` (-90
degrees about X: ``x' = x, y' = z, z' = -y``), takes every Anny position and axis to ours; it is
applied once to the extracted data. Units are metres in both. The origin is Anny's: the root
bone (between the hips) sits near it, about 0.8 m above the feet for the mean phenotype.

Pose parameters: ``BodyParams.rotations[:, j]`` is bone ``j``'s local rotation relative to its
parent, expressed in the model axes of the rest pose (SMPL-X's convention), and identity
rotations give Anny's rest pose of that phenotype (the blended mesh as it is, before skinning;
an A-pose with arms about 48 degrees down and elbows bent forward). The root rotates the body
about the root bone's rest position, which ``translation`` then moves. Anny's own forward takes
different deltas (see :meth:`AnnyBody.to_anny_inputs`).

Canonical A-pose (:meth:`AnnyBody.canonical`, :meth:`AnnyBody.rest_params`): the rest pose with
two bones per arm turned, all others identity:

- ``upperarm01.L/.R``: the smallest rotation taking the shoulder-to-elbow direction
  (``upperarm01`` head to ``lowerarm01`` head) to 45 degrees below horizontal in the frontal
  plane (direction ``(+-cos 45, -sin 45, 0)``);
- ``lowerarm01.L/.R``: the smallest rotation taking the elbow-to-wrist direction onto the upper
  arm's, i.e. a straight elbow.

The rotations are computed once from the mean phenotype (0.5 everywhere), then used as fixed
constants for every phenotype (:attr:`AnnyBody.a_pose_rotations`): 3.45 degrees for the upper
arms (about an axis close to +Z for the left arm, -Z for the right, lifting them from Anny's
48.4 degrees) and 43.1 degrees for the elbows. So ``forward`` of the A-pose rotations is exactly
``canonical(shape)`` for every phenotype; away from the mean phenotype the arms are 42 to 47
degrees below horizontal and the elbows nearly straight.
"""

from __future__ import annotations

import os
from pathlib import Path

import torch
from torch import Tensor

from gush3r.body.anny_data import anny_cache_dir, import_anny, load_anny_model
from gush3r.body.base import BodyOutput, BodyParams, CanonicalBody, check_params
from gush3r.body.skinning import (
    apply_transforms,
    blend_transforms,
    forward_kinematics,
    relative_transforms,
    rigid,
)

__all__ = ["ANNY_NUM_BONES", "ANNY_PHENOTYPES", "ANNY_TO_MODEL", "AnnyBody"]

#: Names and order of the phenotype values in ``BodyParams.shape`` (Anny's "default" set).
ANNY_NUM_BONES = 104  # bones of the "anny" rig (checked against the built model in tests)
ANNY_PHENOTYPES = ("gender", "age", "muscle", "weight", "height", "proportions")

#: Anny's frame (Z-up, facing -Y) to ours (Y-up, facing +Z): ``p_ours = ANNY_TO_MODEL @ p_anny``.
ANNY_TO_MODEL = torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]],
                             dtype=torch.float64)

_A_POSE_ARM_ANGLE_DEG = 45.0


def _rotation_between(a: Tensor, b: Tensor) -> Tensor:
    """The smallest rotation taking unit vector ``a (3,)`` to unit vector ``b (3,)``
    (Rodrigues; ``a`` and ``b`` must not be opposite)."""
    v = torch.linalg.cross(a, b)
    c = torch.dot(a, b)
    zero = torch.zeros((), dtype=a.dtype)
    K = torch.stack([torch.stack([zero, -v[2], v[1]]),
                     torch.stack([v[2], zero, -v[0]]),
                     torch.stack([-v[1], v[0], zero])])
    return torch.eye(3, dtype=a.dtype) + K + K @ K / (1.0 + c)


class AnnyBody(torch.nn.Module):
    """Anny (13,718 vertices, 104 bones, 6 phenotype values) as a :class:`BodyModel`.

    Args:
        cache_dir: folder of ``anny``'s built model data
            (:func:`~gush3r.body.anny_data.anny_cache_dir`). The first
            construction builds it (about 70 s, saying so on stderr; 0.8 GB are written, and
            all but the 51 MB ``v14/build_compact_model_data_*.safetensors`` that later loads
            read are removed after the build); later ones load it in well under a second.
        dtype: floating type of the buffers and outputs (the data is extracted in float64).
        device: device of the buffers.

    ``BodyParams`` for this model: ``rotations (B, 104, 3, 3)`` (see the module docstring),
    ``shape (B, 6)`` phenotype values in ``[0, 1]`` in the order :data:`ANNY_PHENOTYPES`,
    ``expression (B, 0)``, ``translation (B, 3)``, ``model="anny"``.

    Raises:
        ImportError: when ``anny`` is not installed (``pip install anny``).
    """

    name = "anny"

    def __init__(self, *, cache_dir: str | os.PathLike | None = None,
                 dtype: torch.dtype = torch.float32,
                 device: torch.device | str | None = None) -> None:
        super().__init__()
        self._cache_dir = anny_cache_dir(cache_dir)
        self._anny_model = None
        model = load_anny_model(self._cache_dir)
        labels = list(model.phenotype_labels)
        if tuple(labels) != ANNY_PHENOTYPES:
            raise RuntimeError(f"anny: expected the phenotypes {ANNY_PHENOTYPES}, got {labels}")
        if model.phenotype_blendshape_projection is None:
            raise RuntimeError("anny: expected compacted phenotype blend shapes")
        if model.blendshapes.shape[0] != model.phenotype_blendshape_projection.shape[1]:
            raise RuntimeError("anny: blend shapes other than the phenotype ones are present")

        f64 = torch.float64
        C = ANNY_TO_MODEL
        template = model.template_vertices.detach().to(f64)
        V, J = template.shape[0], model.bone_count
        parents = torch.tensor([int(p) for p in model.bone_parents], dtype=torch.long)
        if parents[0] >= 0 or (parents[1:] < 0).any():
            raise RuntimeError("anny: expected a single root bone, first")
        weights = torch.zeros(V, J, dtype=f64).scatter_add_(
            1, model.vertex_bone_indices.long(), model.vertex_bone_weights.to(f64))
        weights = weights / weights.sum(dim=1, keepdim=True)

        # Rest data in our frame: p_ours = C @ p_anny, as rows p @ C^T. Non-persistent buffers:
        # .to() moves them, state_dict() leaves them out (they come from anny's cache).
        to_model = C.T

        def buf(name: str, value: Tensor) -> None:
            self.register_buffer(name, value.detach().clone(), persistent=False)

        self._joint_names = [str(n) for n in model.bone_labels]
        buf("_template_vertices", template @ to_model)                        # (V, 3)
        buf("_vertex_blendshapes", model.blendshapes.to(f64) @ to_model)       # (K, V, 3)
        buf("_template_joints", model.template_bone_heads.to(f64) @ to_model)  # (J, 3)
        buf("_joint_blendshapes", model.bone_heads_blendshapes.to(f64) @ to_model)  # (K, J, 3)
        buf("_weights", weights)                                               # (V, J)
        buf("_faces", model.faces.long())                                      # (F, 3)
        buf("_parents", parents)                                               # (J,)
        buf("_phenotype_mask", model.stacked_phenotype_blend_shapes_mask.to(f64))
        buf("_phenotype_projection", model.phenotype_blendshape_projection.to(f64))
        self._extrapolate = bool(model.extrapolate_phenotypes)
        # The A-pose rotations, and the inverse of the 3x3 part of its blended transforms,
        # which does not depend on the phenotype (world rotations do not depend on positions).
        buf("_a_pose", self._compute_a_pose())                                 # (J, 3, 3)
        GA = forward_kinematics(self._a_pose[None], self._template_joints, self._parents)
        a_blend = blend_transforms(self._weights, GA)[0, :, :3, :3]
        if torch.linalg.det(a_blend).abs().min() < 1e-6:
            raise RuntimeError("anny: the skinning weights make the A-pose degenerate")
        buf("_a_pose_blend_inv", torch.linalg.inv(a_blend))                   # (V, 3, 3)
        self.to(device=device, dtype=dtype)

    # ----------------------------------------------------------------------------- properties

    @property
    def dtype(self) -> torch.dtype:
        return self._template_vertices.dtype

    @property
    def device(self) -> torch.device:
        return self._template_vertices.device

    @property
    def num_vertices(self) -> int:
        return self._template_vertices.shape[0]

    @property
    def num_joints(self) -> int:
        return len(self._joint_names)

    @property
    def num_phenotypes(self) -> int:
        return len(ANNY_PHENOTYPES)

    @property
    def faces(self) -> Tensor:
        """``(27420, 3)`` long triangles."""
        return self._faces

    @property
    def joint_names(self) -> list[str]:
        """Anny's bone names, root first (``"root"``, ``"pelvis.L"``, ..., ``"eye.R"``)."""
        return list(self._joint_names)

    @property
    def phenotype_names(self) -> tuple[str, ...]:
        return ANNY_PHENOTYPES

    @property
    def parents(self) -> Tensor:
        return self._parents

    @property
    def skinning_weights(self) -> Tensor:
        """``(V, J)`` Anny's skinning weights (at most 9 bones per vertex), rows summing to 1."""
        return self._weights

    @property
    def a_pose_rotations(self) -> Tensor:
        """``(J, 3, 3)`` local rotations of the canonical A-pose (see the module docstring)."""
        return self._a_pose

    @property
    def cache_dir(self) -> Path:
        return self._cache_dir

    # ------------------------------------------------------------------------------ the model

    def shaped(self, shape: Tensor) -> tuple[Tensor, Tensor]:
        """Anny's rest pose (identity rotations) of phenotypes ``shape (B, 6)``: vertices
        ``(B, V, 3)`` and joints ``(B, J, 3)`` in our frame (Anny's blend of its phenotype
        targets, before any skinning)."""
        shape = self._check_shape(shape)
        c = self._blendshape_coefficients(shape)
        vertices = self._template_vertices + torch.einsum("bk,kvd->bvd", c,
                                                          self._vertex_blendshapes)
        joints = self._template_joints + torch.einsum("bk,kjd->bjd", c, self._joint_blendshapes)
        return vertices, joints

    def canonical(self, shape: Tensor, expression: Tensor | None = None) -> CanonicalBody:
        """The canonical A-pose (module docstring) of phenotypes ``shape (B, 6)``: vertices
        ``(B, V, 3)``, joints ``(B, J, 3)``, joint transforms ``(B, J, 4, 4)``, translation
        zero. ``expression`` must be ``None`` or ``(B, 0)``."""
        if expression is not None and (expression.ndim != 2 or expression.shape[1] != 0):
            raise ValueError("anny: the model has no expression coefficients; expression "
                             f"must be None or (B, 0), got {tuple(expression.shape)}")
        vertices, joints = self.shaped(shape)
        T, G = self._blend(self._a_pose.expand(vertices.shape[0], -1, -1, -1), joints)
        return CanonicalBody(vertices=apply_transforms(T, vertices), joints=G[..., :3, 3],
                             joint_transforms=G)

    def rest_params(self, batch_size: int = 1) -> BodyParams:
        """The canonical A-pose, mean phenotype (0.5 for all six values), zero translation."""
        kw = dict(dtype=self.dtype, device=self.device)
        return BodyParams(
            rotations=self._a_pose.expand(batch_size, -1, -1, -1).clone(),
            shape=torch.full((batch_size, self.num_phenotypes), 0.5, **kw),
            expression=torch.zeros(batch_size, 0, **kw),
            translation=torch.zeros(batch_size, 3, **kw),
            model=self.name,
        )

    def template_params(self, batch_size: int = 1) -> BodyParams:
        """Identity rotations (Anny's rest pose), mean phenotype, zero translation."""
        p = self.rest_params(batch_size)
        p.rotations = torch.eye(3, dtype=self.dtype, device=self.device).expand_as(
            p.rotations).clone()
        return p

    def forward(self, params: BodyParams) -> BodyOutput:
        """Posed vertices ``(B, V, 3)``, joints ``(B, J, 3)``, canonical-to-posed vertex
        transforms ``(B, V, 4, 4)`` and joint transforms ``(B, J, 4, 4)``; inputs are cast
        to the model's dtype and device. Differentiable w.r.t. rotations, phenotype and
        translation.

        ``vertex_transforms`` maps :meth:`canonical` vertices (same phenotype) exactly onto
        ``vertices``: ``T_v = T_v(theta) @ T_v(A)^-1`` with ``T_v(.)`` the blended LBS
        transforms from the rest pose of the pose and of the A-pose.
        """
        rotations, translation = self._check_params(params)
        vertices, joints = self.shaped(params.shape)
        T, G = self._blend(rotations, joints, translation)
        M, t = T[..., :3, :3], T[..., :3, 3]
        # T_v(A) = [MA | tA]: MA is fixed (its inverse precomputed), tA depends on the phenotype.
        GA = forward_kinematics(self._a_pose.expand_as(rotations), joints, self._parents)
        tA = self._weights @ relative_transforms(GA, joints)[..., :3, 3]      # (B, V, 3)
        M_canon = M @ self._a_pose_blend_inv
        return BodyOutput(
            vertices=apply_transforms(T, vertices),
            joints=G[..., :3, 3],
            vertex_transforms=rigid(M_canon, t - (M_canon @ tA[..., None])[..., 0]),
            joint_transforms=G,
        )

    def posed_joints(self, params: BodyParams) -> Tensor:
        """``(B, J, 3)`` posed joint positions only (forward kinematics, no vertices)."""
        rotations, translation = self._check_params(params)
        _, joints = self.shaped(params.shape)
        return forward_kinematics(rotations, joints, self._parents, translation)[..., :3, 3]

    def rest_bone_frames(self, shape: Tensor) -> Tensor:
        """``(B, J, 3, 3)`` float64 rest orientation of every bone of phenotypes ``shape (B, 6)``
        in our frame: column 1 (``y``) points along the bone, columns 0 and 2 follow the bone's
        roll, as in Blender/MakeHuman rigs (anny's rest bone poses, rotated by
        :data:`ANNY_TO_MODEL`; the root's is the identity). A Blender pose-bone rotation ``Q``
        (in the bone's own axes) is the local rotation ``F @ Q @ F.T`` of :class:`BodyParams`.
        Loads :meth:`anny_model` on first use."""
        rest, _, _, _ = self._anny_frames(shape)
        return ANNY_TO_MODEL @ rest

    # ------------------------------------------------------------------- Anny's own interface

    def anny_model(self):
        """The underlying ``anny.Anny`` model (float64, CPU, torch LBS), loaded from the cache
        on first use and kept. Its inputs and outputs are in Anny's frame (Z-up); see
        :meth:`to_anny_inputs`."""
        if self._anny_model is None:
            # Not a submodule: .to() and state_dict() leave it alone.
            object.__setattr__(self, "_anny_model", load_anny_model(self._cache_dir))
        return self._anny_model

    def to_anny_inputs(self, params: BodyParams) -> dict[str, Tensor]:
        """Inputs of ``anny_model()(**inputs)`` that pose Anny as ``params`` do:
        ``pose_parameters (B, J, 4, 4)`` and ``phenotype_kwargs (B, 6)``, float64 on the CPU.
        Anny's outputs are then in its frame: ``vertices_ours = vertices @ ANNY_TO_MODEL.T``.

        Anny's default ``"local-ref"`` deltas ``D_c`` differ from our rotations ``R_c``:
        they act in world axes on a fixed reference orientation ``U_c`` of each bone (not its
        rest orientation ``P_c``, which depends on the phenotype: up to 6 degrees apart for the
        mean phenotype, 60 for extreme ones), identity deltas give that reference pose, and the
        root's delta is its world pose (origin, not its rest position). With
        ``A_c = U_c P_c^T`` and ``R'_c = C^T R_c C`` (``C = ANNY_TO_MODEL``):
        ``D_c = A_parent R'_c A_c^T`` with zero translation, and for the root
        ``D_0 = U_0 R'_0 P_0 U_0^T``, ``d_0 = U_0 (h_0 + C^T t)``, ``h_0`` the root's rest
        position. (This needs ``U_0 = P_0``, as anny offsets the root's children without
        ``A_0``; both are the identity in anny's data, which is checked.) Not differentiable.
        """
        self._check_params(params)
        R_c, U, h0, phenotypes = self._anny_frames(params.shape)
        C = ANNY_TO_MODEL
        rot = C.T @ params.rotations.detach().cpu().to(torch.float64) @ C
        A = U @ R_c.transpose(-1, -2)                                 # (B, J, 3, 3)
        A_par = A[:, self._parents.cpu().clamp_min(0)]
        D = A_par @ rot @ A.transpose(-1, -2)
        D[:, 0] = U[:, 0] @ rot[:, 0] @ R_c[:, 0] @ U[:, 0].transpose(-1, -2)
        t = params.translation.detach().cpu().to(torch.float64) @ C   # C^T t as rows
        d = torch.zeros(D.shape[:-1], dtype=torch.float64)
        d[:, 0] = (U[:, 0] @ (h0 + t)[..., None])[..., 0]
        return {"pose_parameters": rigid(D, d), "phenotype_kwargs": phenotypes}

    def from_anny_inputs(self, pose_parameters: Tensor, phenotype_kwargs: Tensor) -> BodyParams:
        """The inverse of :meth:`to_anny_inputs`: ``BodyParams`` of Anny's ``"local-ref"``
        deltas ``(B, J, 4, 4)`` (rotations only for non-root bones: a non-zero translation,
        which stretches a bone, cannot be represented and raises) and phenotypes ``(B, 6)``."""
        pose = pose_parameters.detach().cpu().to(torch.float64)
        if pose.ndim != 4 or pose.shape[1:] != (self.num_joints, 4, 4):
            raise ValueError(f"anny: pose_parameters must be (B, {self.num_joints}, 4, 4), "
                             f"got {tuple(pose.shape)}")
        if pose[:, 1:, :3, 3].abs().max() > 1e-6:
            raise ValueError("anny: non-root bone translations cannot be represented")
        R_c, U, h0, phenotypes = self._anny_frames(phenotype_kwargs)
        C = ANNY_TO_MODEL
        D, d = pose[..., :3, :3], pose[:, 0, :3, 3]
        A = U @ R_c.transpose(-1, -2)
        A_par = A[:, self._parents.cpu().clamp_min(0)]
        rot = A_par.transpose(-1, -2) @ D @ A
        rot[:, 0] = U[:, 0].transpose(-1, -2) @ D[:, 0] @ U[:, 0] @ R_c[:, 0].transpose(-1, -2)
        t = (U[:, 0].transpose(-1, -2) @ d[..., None])[..., 0] - h0
        kw = dict(dtype=self.dtype, device=self.device)
        return BodyParams(rotations=(C @ rot @ C.T).to(**kw),
                          shape=phenotypes.to(**kw),
                          expression=torch.zeros(pose.shape[0], 0, **kw),
                          translation=(t @ C.T).to(**kw), model=self.name)

    # ------------------------------------------------------------------------------ internals

    def _blendshape_coefficients(self, shape: Tensor) -> Tensor:
        """``(B, 6)`` phenotypes -> ``(B, K)`` coefficients of the compact blend shapes, by
        ``anny``'s own phenotype interpolation (pure torch)."""
        phenotype = import_anny().models.phenotype
        anchors = phenotype.make_phenotype_anchors(shape.dtype, shape.device)
        w = phenotype.phenotype_blendshape_weights(
            shape, list(ANNY_PHENOTYPES), anchors, self._phenotype_mask,
            extrapolate=self._extrapolate)
        return w @ self._phenotype_projection

    def _blend(self, rotations: Tensor, rest_joints: Tensor,
                   translation: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """Per-vertex LBS transforms from the rest pose ``(B, V, 4, 4)`` and the joints' world
        transforms ``(B, J, 4, 4)`` for local ``rotations (B, J, 3, 3)``."""
        G = forward_kinematics(rotations, rest_joints, self._parents, translation)
        return blend_transforms(self._weights, relative_transforms(G, rest_joints)), G

    def _compute_a_pose(self) -> Tensor:
        """The A-pose rotations, from the mean phenotype's rest joints (float64)."""
        shape = torch.full((1, self.num_phenotypes), 0.5, dtype=self.dtype)
        joints = self.shaped(shape)[1][0]
        names = self._joint_names
        rotations = torch.eye(3, dtype=self.dtype).repeat(self.num_joints, 1, 1)
        angle = torch.deg2rad(torch.tensor(_A_POSE_ARM_ANGLE_DEG, dtype=self.dtype))
        for side, sign in (("L", 1.0), ("R", -1.0)):
            shoulder, elbow, wrist = (joints[names.index(f"{bone}.{side}")]
                                      for bone in ("upperarm01", "lowerarm01", "wrist"))
            if sign * (elbow[0] - shoulder[0]) <= 0:
                raise RuntimeError(f"anny: the {side} arm does not point away from the body")
            target = torch.stack([sign * torch.cos(angle), -torch.sin(angle),
                                  torch.zeros((), dtype=self.dtype)])
            upper = _rotation_between(torch.nn.functional.normalize(elbow - shoulder, dim=0),
                                      target)
            forearm = upper @ torch.nn.functional.normalize(wrist - elbow, dim=0)
            # lowerarm01's parents (upperarm02) carry `upper`: local = upper^T @ world @ upper.
            lower = upper.T @ _rotation_between(forearm, target) @ upper
            rotations[names.index(f"upperarm01.{side}")] = upper
            rotations[names.index(f"lowerarm01.{side}")] = lower
        return rotations

    def _anny_frames(self, shape: Tensor):
        """Anny-frame rest orientations ``(B, J, 3, 3)``, reference orientations ``(B, J, 3, 3)``
        and root rest position ``(B, 3)`` of phenotypes ``shape``, float64 CPU."""
        self._check_shape(shape)
        model = self.anny_model()
        phenotypes = shape.detach().cpu().to(torch.float64)
        empty = phenotypes.new_zeros(phenotypes.shape[0], 0)
        with torch.no_grad():
            coeffs = model._get_phenotype_blendshape_coefficients(phenotypes, empty, empty)
            rest = model.get_rest_model(coeffs)
        P = rest["rest_bone_poses"]
        U = model.reference_bone_orientations.to(torch.float64).expand_as(P[..., :3, :3])
        if (U[:, 0] - P[:, 0, :3, :3]).abs().max() > 1e-6:
            raise NotImplementedError("anny: the root's reference and rest orientations differ; "
                                      "the conversion to anny's deltas assumes they are equal")
        return P[..., :3, :3], U, P[:, 0, :3, 3], phenotypes

    def _check_shape(self, shape: Tensor) -> Tensor:
        """Validates phenotypes ``(B, 6)`` in ``[0, 1]``; returns them cast to the model."""
        if shape.ndim != 2 or shape.shape[1] != self.num_phenotypes:
            raise ValueError(f"anny: shape must be (B, {self.num_phenotypes}) phenotype values "
                             f"{ANNY_PHENOTYPES}, got {tuple(shape.shape)}")
        if not shape.is_floating_point():
            raise ValueError(f"anny: shape must be floating point, got {shape.dtype}")
        shape = shape.to(device=self.device, dtype=self.dtype)
        if not bool(((shape >= 0) & (shape <= 1)).all()):
            raise ValueError("anny: phenotype values (BodyParams.shape) must lie in [0, 1] "
                             f"(order {ANNY_PHENOTYPES})")
        return shape

    def _check_params(self, params: BodyParams) -> tuple[Tensor, Tensor]:
        """Validates ``params``; returns its rotations and translation cast to the model."""
        check_params(self, params)
        if params.expression.shape[1] != 0:
            raise ValueError("anny: the model has no expression coefficients; "
                             f"BodyParams.expression must be (B, 0), got "
                             f"{tuple(params.expression.shape)}")
        if not torch.isfinite(params.translation).all():
            raise ValueError("anny: BodyParams.translation is not finite")
        kw = dict(device=self.device, dtype=self.dtype)
        return params.rotations.to(**kw), params.translation.to(**kw)

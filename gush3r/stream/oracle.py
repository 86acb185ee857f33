"""An oracle prior: PriorFrames from a Sequence's ground truth (the paper's "+GT" rows).

Geometry, cameras, bodies and masks come from the sequence; tokens from a foundation model run
on the same frames (the decoders need them):

- the network image: the frame centre-cropped to multiples of the patch size (intrinsics
  moved with the crop);
- pointmaps: depth back-projected through the ground-truth intrinsics, in the first camera's
  frame (the world of CUT3R/Human3R); confidence ``valid_conf`` where the depth is valid, 1
  elsewhere, where the depth is the sequence's ``max_depth_m`` (no surface within the range
  a sequence stores: the sky), so that a threshold of 1 keeps the sky and one above drops it;
- camera: the ground-truth pose relative to the first frame, the ground-truth K;
- humans: every visible person, with their ground-truth body parameters moved into the camera
  frame, their person id as track id, and as human token the mean of the foundation's image
  tokens F'_t over the patches their mask covers (weighted by coverage);
- human mask: the ground-truth instance mask.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import torch
from torch import Tensor

from gush3r.body.base import BodyModel, BodyParams
from gush3r.camera import world_to_camera
from gush3r.data.sequence import Sequence
from gush3r.foundation.preprocess import NetworkCrop, PreparedFrame, pad_to_square
from gush3r.foundation.prior import HumanPriors, PriorFrame


@dataclass(frozen=True)
class OracleState:
    foundation_state: object
    frame: int = 0
    world_from_seq: Tensor | None = None  # (4, 4) inverse of the first camera's pose


def rigid_body_params(model, params: BodyParams, A: Tensor) -> BodyParams:
    """Move body parameters by a rigid transform ``A (4, 4)``: the posed body becomes
    ``A @ posed`` (the root rotates about its rest position, then ``translation`` moves it)."""
    dt = params.rotations.dtype
    A = A.to(dt)
    RA, tA = A[:3, :3], A[:3, 3]
    J0 = model.canonical(params.shape, params.expression).joints[:, 0].to(dt)  # (B, 3)
    rot = params.rotations.clone()
    rot[:, 0] = RA @ rot[:, 0]
    trans = (J0 + params.translation) @ RA.T + tA - J0
    return replace(params, rotations=rot, translation=trans)


class OraclePrior:
    """PriorFrames of a :class:`~gush3r.data.sequence.Sequence` (``step(index, state)``).

    Args:
        sequence: the ground truth.
        foundation: a :class:`~gush3r.foundation.Human3R` whose tokens are used.
        body_model: the sequence's body model (``AnnyBody`` for synthetic sequences).
        valid_conf: confidence of pixels with valid depth.
    """

    def __init__(self, sequence: Sequence, foundation, body_model: BodyModel | None,
                 valid_conf: float = 10.0
                 ) -> None:
        self.sequence = sequence
        self.foundation = foundation
        self.body_model = body_model
        self.valid_conf = valid_conf

    def init_state(self) -> OracleState:
        return OracleState(self.foundation.init_state())

    def body_params(self, rotations: Tensor, shape: Tensor, expression: Tensor,
                    transl: Tensor, body_model: BodyModel | None = None) -> BodyParams:
        """The foundation's conversion of body-head outputs (the oracle's own people already
        come with :class:`BodyParams`)."""
        return self.foundation.body_params(rotations, shape, expression, transl,
                                           body_model=body_model or self.body_model)

    def network_crop(self, height: int, width: int) -> NetworkCrop:
        """The network image of a ``width x height`` frame: its centred crop to multiples of
        the patch size (no resize)."""
        p = self.foundation.cfg.patch_size
        H, W = height // p * p, width // p * p
        if H == 0 or W == 0:
            raise ValueError(f"{self.sequence.path}: frames of {width}x{height} are smaller "
                             f"than the patch size {p}")
        return NetworkCrop.centred((height, width), (H, W))

    def step(self, index: int | None, state: OracleState) -> tuple[PriorFrame, OracleState]:
        """The prior of frame ``index`` (None: the next one). Frames come in increasing
        order and may skip (the sparse input frames of the NVS protocol); the world stays
        the first streamed frame's camera."""
        i = state.frame if index is None else int(index)
        if i < state.frame:
            raise ValueError(f"the oracle streams frames in increasing order: frame {i} "
                             f"after frame {state.frame - 1}")
        if i >= len(self.sequence):
            raise IndexError(f"{self.sequence.path}: frame {i} of {len(self.sequence)}")
        fr = self.sequence.frame(i)
        p = self.foundation.cfg.patch_size
        H0, W0 = fr.rgb.shape[:2]
        crop = self.network_crop(H0, W0)
        (x0, y0), (H, W) = crop.crop_box, crop.size
        rgb = fr.rgb[y0:y0 + H, x0:x0 + W].float()
        depth = fr.depth[y0:y0 + H, x0:x0 + W].float()
        valid = fr.depth_valid[y0:y0 + H, x0:x0 + W]
        mask = fr.instance_mask[y0:y0 + H, x0:x0 + W]
        K = crop.intrinsics(fr.K.double())
        world_from_seq = (state.world_from_seq if state.world_from_seq is not None
                          else world_to_camera(fr.c2w.double()))
        c2w = world_from_seq @ fr.c2w.double()

        img = (rgb.permute(2, 0, 1)[None] - 0.5) / 0.5
        mhmr, box = pad_to_square(img, self.foundation.cfg.mhmr_img_res)
        prep = PreparedFrame(img=img, img_mhmr=mhmr, source_size=crop.source_size,
                             resized_size=crop.resized_size, crop_box=crop.crop_box, mhmr_box=box)
        fprior, fstate = self.foundation.step(prep, state.foundation_state)

        dev = fprior.image_tokens.device
        depth, valid, mask, rgb, K, c2w = (x.to(dev) for x in (depth, valid, mask, rgb, K, c2w))
        v, u = torch.meshgrid(torch.arange(H, dtype=torch.float64, device=dev) + 0.5,
                              torch.arange(W, dtype=torch.float64, device=dev) + 0.5,
                              indexing="ij")
        # no depth (sky: nothing within the sequence's depth range): at that range's end
        z = torch.where(valid, depth.double(), float(self.sequence.meta.max_depth_m))
        pts_self = torch.stack(((u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z), -1)
        pts_world = pts_self @ c2w[:3, :3].T + c2w[:3, 3]
        conf = torch.where(valid, self.valid_conf, 1.0).float()
        humans = self._humans(fr, mask, fprior.image_tokens, c2w, (H, W), p, K)
        prior = PriorFrame(
            index=i, image=rgb.permute(2, 0, 1)[None], image_tokens=fprior.image_tokens,
            grid=fprior.grid, hook_layers=fprior.hook_layers, pose_token=fprior.pose_token,
            human_tokens=humans.tokens[None], pts_world=pts_world.float()[None],
            conf_world=conf[None], pts_self=pts_self.float()[None], conf_self=conf[None],
            rgb=rgb[None], c2w=c2w.float()[None], K=K.float()[None], humans=humans,
            human_mask=(mask > 0).float()[None], detection_scores=fprior.detection_scores,
            crop=crop)
        return prior, OracleState(fstate, i + 1, world_from_seq)

    def _humans(self, fr, mask: Tensor, tokens: Tensor, c2w: Tensor, size, p: int,
                K: Tensor) -> HumanPriors:
        H, W = size
        ids = list(self.sequence.meta.person_ids)
        bodies = [b for b in fr.bodies if b.visible]
        C = tokens.shape[-1]
        w2c = world_to_camera(c2w)
        rows = {"ids": [], "tok": [], "params": [], "verts": [], "transl": []}
        for b in bodies:
            slot = ids.index(b.person_id) + 1
            m = (mask == slot).float()
            if m.sum() == 0:
                continue
            cover = torch.nn.functional.avg_pool2d(m[None, None], p)[0, 0].reshape(-1)
            tok = (cover[:, None] * tokens[0]).sum(0) / cover.sum()
            A = w2c @ b.model_to_world.double()
            cam = rigid_body_params(self.body_model, b.params, A)
            out = self.body_model(cam)
            head = out.joints[0, self.body_model.joint_names.index("head")]
            rows["ids"].append(b.person_id)
            rows["tok"].append(tok)
            rows["params"].append(cam)
            rows["verts"].append(out.vertices[0] @ c2w[:3, :3].T.to(out.vertices)
                                 + c2w[:3, 3].to(out.vertices))
            rows["transl"].append(head)
        J = self.body_model.num_joints
        if not rows["ids"]:
            return HumanPriors.empty(
                token_dim=C, dino_dim=0, num_joints=J,
                num_shape=self.body_model.rest_params(1).shape.shape[1], num_expression=0,
                like=tokens, num_vertices=self.body_model.num_vertices)
        params = rows["params"]
        body = BodyParams(torch.cat([q.rotations for q in params]),
                          torch.cat([q.shape for q in params]),
                          torch.cat([q.expression for q in params]),
                          torch.cat([q.translation for q in params]), params[0].model)
        k = len(params)
        tok = torch.stack(rows["tok"])
        rot = body.rotations.float()
        # the heads' pixels, clamped to the image as the prior's are (a head outside the
        # image lands on its border)
        transl = torch.stack(rows["transl"])
        head = transl.double()
        Kd = K.double().to(head.device)
        uv = head[:, :2] / head[:, 2:].clamp(min=1e-6) * Kd.diagonal()[:2] + Kd[:2, 2]
        uv = torch.stack((uv[:, 0].clamp(0, W - 1), uv[:, 1].clamp(0, H - 1)), -1).float()
        patch = torch.div(uv, p, rounding_mode="floor").long()
        return HumanPriors(
            track_ids=torch.tensor(rows["ids"], dtype=torch.int64), scores=torch.ones(k),
            head_uv=uv, head_patch=patch[:, [1, 0]],
            tokens=tok, fused_tokens=tok, dino_tokens=tok.new_zeros(k, 0), rotations=rot,
            pose6d=rot[..., :2].reshape(k, -1), shape=body.shape.float(),
            expression=body.expression.float(), transl=transl.float(),
            body=body, vertices=torch.stack(rows["verts"]).float())

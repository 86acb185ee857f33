"""The prior's training task: clips through the streaming recurrence, with CUT3R's and
Human3R's losses (:mod:`gush3r.train.prior_losses`).

Each clip starts from the model's initial state and runs frame after frame through
:meth:`~gush3r.foundation.network.Human3RNet.forward_frame`, the very call
:meth:`~gush3r.foundation.Human3R.step` streams with (fresh first frame, TTT3R gate, pose
memory), each frame's state feeding the next, and the losses are taken over the whole clip, so
gradients flow back through the state. One departure, as Human3R trains: the body branch runs
on the ground-truth heads' cells (``detections=``) instead of the thresholded scores, so every
visible person gets a body and the outputs line up with the targets; the score map itself is
trained by the focal loss, the sub-cell offset by L1.

The loss is ``w_pointmap (self + world) + w_metric (self_metric + world_metric) + w_pose pose
+ w_pair_rot pair_rot + w_pair_trans pair_trans + w_rgb rgb + w_edges edges + w_score score
+ w_offset offset + w_mask mask + sum_k w_body_k body_k`` with the terms of
:mod:`~gush3r.train.prior_losses` (confidence-weighted pointmap regression normalised by the
ground truth's scale and in metres, camera pose in the first camera's frame, every frame
pair's relative motion (off unless weighted), colour MSE, CenterNet focal detection, mask BCE,
and through :class:`~gush3r.body.AnnyBody` the body terms: geodesic rotations, phenotype, root
and head translation, joints and vertices, 2D).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from gush3r.body.base import BodyModel, BodyParams
from gush3r.foundation.detection import Detections
from gush3r.foundation.heads.activations import pose_to_c2w
from gush3r.foundation.human3r import anny_params_from_head
from gush3r.train.config import check_loss_weights
from gush3r.train.prior_data import clip_length_at
from gush3r.train.prior_losses import (
    body_losses,
    depth_gradient_loss,
    focal_score_loss,
    mask_loss,
    pair_pose_loss,
    pointmap_losses,
    pose_loss,
    rgb_loss,
)

__all__ = ["PriorLoss", "PriorTask", "PriorTaskConfig", "depth_abs_rel"]


@dataclass(frozen=True)
class PriorTaskConfig:
    """The prior task's settings (``task.NAME=value`` on the command line).

    Attributes:
        preset: the layout trained (``tiny``).
        init: the weights the run started from (``--init``: ``tiny`` or a file), None for
            fresh ones.
        clip_min, clip_max: the curriculum's clip lengths (frames).
        curriculum_steps: steps over which the clip length rises from min to max.
        max_stride: strides between a clip's frames, drawn per clip in ``1..max_stride``.
        alpha: the confidence regulariser of the pointmap regression (CUT3R: 0.2).
        val_frames: validation streams this many frames of each validation sequence through
            the model as inference does (0: only the fixed clips' losses).
        augment: strength of the photometric augmentation of the training clips, 0 (off) to
            1 (:class:`~gush3r.data.augment.PhotoAugment`'s ranges); validation is never
            augmented.
        lens: strength of the lens distortion of the training clips, 0 (pinhole) to 1
            (:class:`~gush3r.data.lens.LensAugment`'s ranges); validation is never distorted.
        w_*: loss weights (see the module docstring).
    """

    preset: str = "tiny"
    init: str | None = None
    clip_min: int = 4
    clip_max: int = 8
    curriculum_steps: int = 2000
    max_stride: int = 2
    alpha: float = 0.2
    val_frames: int = 16
    augment: float = 0.0
    lens: float = 0.0
    w_pointmap: float = 1.0
    w_metric: float = 0.5
    w_pose: float = 1.0
    # every pair's relative rotation (radians) and translation; off in the shipped recipe
    w_pair_rot: float = 0.0
    w_pair_trans: float = 0.0
    w_rgb: float = 1.0
    w_edges: float = 0.0
    # detection weighs as much as the four camera-frame position terms together, which
    # measure one thing (where the person is) four ways; chosen by validation recall and
    # precision against w_score 1 with those terms at 1 or 0.25 (docs/models.md)
    w_score: float = 2.0
    w_offset: float = 0.5
    w_mask: float = 0.5
    w_rotation: float = 0.5
    w_shape: float = 1.0
    w_translation: float = 0.25
    w_head: float = 0.25
    w_joints: float = 2.0
    w_vertices: float = 2.0
    w_joints_cam: float = 0.25
    w_vertices_cam: float = 0.25
    w_joints_2d: float = 0.01

    def __post_init__(self) -> None:
        if not 1 <= self.clip_min <= self.clip_max:
            raise ValueError(f"PriorTaskConfig: need 1 <= clip_min ({self.clip_min}) <= "
                             f"clip_max ({self.clip_max})")
        for name in ("augment", "lens"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"PriorTaskConfig.{name} = {getattr(self, name)}: a strength "
                                 "in [0, 1]")
        if self.max_stride < 1 or self.curriculum_steps < 0 or self.val_frames < 0:
            raise ValueError("PriorTaskConfig: max_stride must be >= 1, curriculum_steps and "
                             "val_frames >= 0")
        check_loss_weights(self)


_BODY_TERMS = ("rotation", "shape", "translation", "head", "joints", "vertices", "joints_cam",
               "vertices_cam", "joints_2d")


def depth_abs_rel(pred: Tensor, gt: Tensor, valid: Tensor) -> float:
    """AbsRel of a depth map after median alignment (a validation number)."""
    p, g = pred[valid], gt[valid]
    if p.numel() == 0:
        return float("nan")
    p = p * (g.median() / p.median().clamp(min=1e-6))
    return float(((p - g).abs() / g).mean())


class PriorTask(nn.Module):
    """The model under training and its losses: ``task(batch) -> (loss, logs)``.

    Args:
        model: a :class:`~gush3r.foundation.Human3R` (Anny body head).
        body_model: the :class:`~gush3r.body.AnnyBody` of the targets.
        cfg: the task's settings.
    """

    def __init__(self, model: nn.Module, body_model: BodyModel, cfg: PriorTaskConfig) -> None:
        super().__init__()
        if model.cfg.body.model != "anny":
            raise ValueError(f"the prior task trains Anny body heads; this layout's is "
                             f"{model.cfg.body.model!r}")
        self.model = model
        object.__setattr__(self, "body_model", body_model)  # not a submodule: not trained
        self.cfg = cfg
        self.clip_length = cfg.clip_max

    def run_clip(self, clip: dict, length: int) -> dict:
        """The model's outputs over the first ``length`` frames of ``clip``, streamed."""
        net = self.model
        state, mem = net.initial_state(1)
        out: dict[str, list] = {k: [] for k in ("pts_self", "conf_self", "pts_world",
                                                "conf_world", "rgb", "c2w", "score", "mask",
                                                "offset", "body")}
        p = net.cfg.dino_patch
        for t in range(length):
            people = clip["people"][t]
            k = people["cell"].shape[0]
            dev = clip["img"].device
            dets = Detections(image=torch.zeros(k, dtype=torch.int64, device=dev),
                              row=people["cell"][:, 0], col=people["cell"][:, 1],
                              score=torch.ones(k, device=dev))
            r = net.forward_frame(clip["img"][t:t + 1], clip["img_mhmr"][t:t + 1], state, mem,
                                  fresh=t == 0, detections=dets)
            state, mem = r.state_out, r.mem_out
            d = r.dense
            out["pts_self"].append(d.pts3d_self[0])
            out["conf_self"].append(d.conf_self[0])
            out["pts_world"].append(d.pts3d_world[0])
            out["conf_world"].append(d.conf_world[0])
            out["rgb"].append(d.rgb[0])
            out["c2w"].append(pose_to_c2w(d.pose[0]))
            out["score"].append(r.det_scores_raw[0, :, 0])
            out["mask"].append(r.mask[0, ..., 0])
            cells = people["cell"].flip(-1).to(r.head_loc)
            out["offset"].append(r.head_loc / p - cells - 0.5 if k else r.head_loc[:0])
            out["body"].append(r.body)
        return {k: (v if k in ("body", "offset") else torch.stack(v)) for k, v in out.items()}

    def forward(self, batch: list[dict]) -> tuple[Tensor, dict[str, float]]:
        T = min(self.clip_length, min(clip["img"].shape[0] for clip in batch))
        return self.losses(batch, [self.run_clip(clip, T) for clip in batch], T)

    def losses(self, batch: list[dict], runs: list[dict], T: int
               ) -> tuple[Tensor, dict[str, float]]:
        """The loss and its logged terms over the first ``T`` frames of ``runs`` (the
        :meth:`run_clip` outputs of ``batch``'s clips, which may be longer: a stream is causal,
        so their first ``T`` frames are what a ``T``-frame run gives)."""
        c = self.cfg

        def stack(src: list[dict], key: str) -> Tensor:
            return torch.stack([x[key][:T] for x in src])

        pm = pointmap_losses(stack(runs, "pts_self"), stack(runs, "pts_world"),
                             stack(runs, "conf_self"), stack(runs, "conf_world"),
                             stack(batch, "pts_self"), stack(batch, "pts_world"),
                             stack(batch, "valid"), metric=True, alpha=c.alpha)
        terms: dict[str, Tensor] = {
            "self": pm["self"], "world": pm["world"], "self_metric": pm["self_metric"],
            "world_metric": pm["world_metric"],
            "pose": pose_loss(stack(runs, "c2w"), stack(batch, "c2w"), pm["scale_gt"],
                              pm["scale_gt"], relative=False),
            "rgb": rgb_loss(stack(runs, "rgb"), stack(batch, "img").permute(0, 1, 3, 4, 2)),
            "mask": mask_loss(stack(runs, "mask"), stack(batch, "mask")),
        }
        if (c.w_pair_rot or c.w_pair_trans) and T >= 2:
            terms["pair_rot"], terms["pair_trans"] = pair_pose_loss(
                stack(runs, "c2w"), stack(batch, "c2w"), pm["scale_gt"], pm["scale_gt"])
        if c.w_edges:  # off by default: no pass over the depth maps when unweighted
            terms["edges"] = depth_gradient_loss(stack(runs, "pts_self")[..., 2],
                                                 stack(batch, "pts_self")[..., 2],
                                                 stack(batch, "valid"))
        n = self.model.cfg.dino_grid
        score_gt = torch.zeros(len(batch), T, n * n, device=terms["rgb"].device)
        for b, clip in enumerate(batch):
            for t in range(T):
                cell = clip["people"][t]["cell"]
                score_gt[b, t, cell[:, 0] * n + cell[:, 1]] = 1.0
        terms["score"] = focal_score_loss(stack(runs, "score"), score_gt)
        people = [(run["body"][t], run["offset"][t], clip["people"][t], clip["K"][t])
                  for run, clip in zip(runs, batch, strict=True) for t in range(T)
                  if clip["people"][t]["cell"].shape[0]]
        num = sum(g["cell"].shape[0] for _, _, g, _ in people)
        if people:
            terms.update(self._body_terms(people, tuple(batch[0]["img"].shape[-2:])))
        loss = (c.w_pointmap * (terms["self"] + terms["world"])
                + c.w_metric * (terms["self_metric"] + terms["world_metric"])
                + c.w_pose * terms["pose"] + c.w_rgb * terms["rgb"]
                + c.w_score * terms["score"] + c.w_mask * terms["mask"])
        if "pair_rot" in terms:
            loss = loss + c.w_pair_rot * terms["pair_rot"] + c.w_pair_trans * terms["pair_trans"]
        if c.w_edges:
            loss = loss + c.w_edges * terms["edges"]
        if people:
            loss = loss + c.w_offset * terms["offset"]
            for name in _BODY_TERMS:
                loss = loss + getattr(c, f"w_{name}") * terms[name]
        # the same names in every batch (processes average them together): 0 without people
        logs = dict.fromkeys((*_BODY_TERMS, "offset"), 0.0)
        logs.update({k: float(v.detach()) for k, v in terms.items()})
        logs["clip_length"] = float(T)
        logs["people"] = float(num)
        return loss, logs

    def _body_terms(self, people: list, image_size: tuple[int, int]) -> dict[str, Tensor]:
        bm = self.body_model
        rot = torch.cat([b.rotmat[0] for b, _, _, _ in people])
        shape = torch.cat([b.shape[0] for b, _, _, _ in people])
        expr = torch.cat([b.expression[0] for b, _, _, _ in people])
        head = torch.cat([b.transl[0] for b, _, _, _ in people])
        pred = anny_params_from_head(bm, rot, shape, expr, head)
        g = {k: torch.cat([x[2][k] for x in people]) for k in
             ("rotations", "shape", "translation", "head", "offset")}
        gt = BodyParams(g["rotations"], g["shape"], shape.new_zeros(shape.shape[0], 0),
                        g["translation"], "anny")
        K = torch.cat([x[3].expand(x[2]["cell"].shape[0], 3, 3) for x in people])
        terms = body_losses(bm, pred, gt, K, image_size, min_depth=0.1,
                            max_error_px=float(max(image_size)) / 4)
        # on the raw phenotypes (the clamp to [0, 1] would stop gradients outside it)
        terms["shape"] = (shape - g["shape"]).abs().mean()
        terms["head"] = (head - g["head"]).abs().mean()
        terms["offset"] = (torch.cat([o for _, o, _, _ in people]) - g["offset"]).abs().mean()
        return terms


class PriorLoss:
    """``loss_fn(net, batch)`` for :class:`~gush3r.train.Trainer`: runs the (possibly
    DDP-wrapped) :class:`PriorTask`, and sets the curriculum's clip length from the step."""

    def __init__(self, task: PriorTask) -> None:
        self.task = task

    def set_step(self, step: int) -> None:
        c = self.task.cfg
        self.task.clip_length = clip_length_at(step, c.clip_min, c.clip_max,
                                               c.curriculum_steps)

    def __call__(self, net: nn.Module, batch: list[dict]) -> tuple[Tensor, dict[str, float]]:
        return net(batch)

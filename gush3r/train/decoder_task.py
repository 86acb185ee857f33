"""The decoders' training task (GUSH3R sec. 3.5, eq. 8-11, appendix A.1).

Per clip (:mod:`gush3r.train.decoder_data`), the frozen prior streams over the clip's frames in
time order from a fresh state; the input frames are decoded by the task's
:class:`~gush3r.stream.decode.FrameDecoder` (the very module the stream calls), the Gaussians
are rendered by :func:`~gush3r.render.rasterize` and compared with the frames by the losses
of :mod:`~gush3r.train.decoder_losses` with :class:`~gush3r.eval.LPIPS`
(AlexNet, the official weights):

- **scene** (eq. 8): the input frames' kept Gaussians, merged in the voxel map as the stream
  merges them (eq. 5, ``merge``), are rendered into every frame of the clip, each with the
  prior's camera of that frame (the Gaussians live in the prior's world):
  ``w_mse MSE + w_lpips LPIPS + w_depth |s D - D_gt| + w_reg L_reg`` on the ground-truth
  background pixels; ``D`` is the rendered depth where the render is opaque
  (alpha > 0.5) and ``s`` brings the prior's depth to metres (the median ratio of ground-truth
  to prior depth over the clip's input frames, 1 for the oracle prior); L_reg is eq. 9 over
  the Gaussians.
- **human** (eq. 10-11): each person of each input frame, decoded with their memory token
  and appearance memory (the previous input's outputs for the same person; the learned
  initial token and an empty memory at first sight), is posed and rendered alone, on black,
  into their own frame with that frame's body parameters and into each held-out frame where
  they are seen with that frame's body parameters:
  ``w_mse MSE + w_part L_part + w_sil BCE + w_reg L_reg`` against the frame masked to that
  person (other people's pixels do not count); L_part is the full image plus
  the upper-body and face crops from the projected joints (eq. 11).

Held-out views are weighted by ``w_heldout``. With Human3R as the prior the body branch runs
on the ground-truth people's head cells (``detections=``, as Human3R trains), so every
visible person has a body and an identity; the oracle prior has them by construction.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import torch
from torch import Tensor, nn

from gush3r.body.base import BodyModel
from gush3r.body.skinning import pose_gaussians
from gush3r.camera import Camera
from gush3r.data.sequence import Sequence
from gush3r.eval.lpips import LPIPS
from gush3r.eval.metrics import body_region_boxes
from gush3r.foundation.detection import Detections
from gush3r.foundation.prior import PriorFrame
from gush3r.gaussians import Gaussians
from gush3r.render import rasterize
from gush3r.stream.decode import prior_camera
from gush3r.stream.model import DECODER_VARIANTS, DECODERS_FRESH, Gush3rModel, ModelSpec, load_model
from gush3r.stream.scene_map import SceneMap, SceneMapConfig
from gush3r.train.config import check_loss_weights
from gush3r.train.decoder_losses import (
    depth_l1,
    masked_lpips_loss,
    masked_mse,
    part_lpips_loss,
    scale_ratio_reg,
    silhouette_bce,
)
from gush3r.train.prior_data import ClipSpec, _people

__all__ = ["ClipFrame", "DecoderTask", "DecoderTaskConfig", "prior_spec", "psnr_of_mse",
           "task_model"]

SCENE_TERMS = ("mse", "lpips", "depth", "reg")
HUMAN_TERMS = ("mse", "part", "sil", "reg")


@dataclass(frozen=True)
class DecoderTaskConfig:
    """The decoders' task (``task.NAME=value`` on the command line).

    Attributes:
        decoder: ``"scene"`` or ``"human"``, the one that trains (the other is not used).
        prior: ``"tiny"`` (the shipped prior), ``"oracle"`` (ground-truth geometry, cameras,
            bodies and masks, the tiny prior's tokens), or the path of a Human3R checkpoint
            (official ``.pth`` or ours).
        inputs, heldout, min_gap, max_gap: the clips (:class:`DecoderClipSpec`).
        w_mse, w_lpips, w_depth, w_reg, tau: the scene loss (appendix A.1's weights; tau is
            eq. 9's threshold, which the paper does not give).
        w_human_mse, w_part, w_sil, w_human_reg, human_tau: the human loss.
        w_heldout: weight of the held-out views against the input views.
        depth_align: scale the prior's rendered depth to the ground truth's per clip (the
            tiny prior is not metric enough for a metre-valued L1; the oracle's scale is 1).
        memory, cross_attention, pixels: the Human Gaussian Decoder's memory token, image
            cross-attention and pixel branch (False: the ablations of Table 4, and of the
            pixel branch).
        conf_threshold: the reconstructor's confidence threshold for scene pixels (1.0 keeps
            every pixel of the tiny prior, whose confidences stay near 1).
        lpips_net: the LPIPS network of the losses.
        merge: the scene loss renders the input frames' Gaussians merged in the voxel map
            (eq. 5, the reconstructor's voxel size; gradients flow through the averages), as
            the stream and the evaluation hold them (False: concatenated, earlier versions).
        variant: fresh decoders' variant, ``"tokens"`` (the paper's) or ``"geometry"`` (the
            prior-agnostic ones, :meth:`~gush3r.decoders.SceneDecoderConfig.agnostic`; the
            human decoder then has no cross-attention, whatever ``cross_attention`` says).
    """

    decoder: str = "scene"
    prior: str = "tiny"
    inputs: int = 2
    heldout: int = 1
    min_gap: int = 2
    max_gap: int = 4
    w_mse: float = 1.0
    w_lpips: float = 0.2
    w_depth: float = 0.1
    w_reg: float = 0.05
    tau: float = 4.0
    w_human_mse: float = 1.0
    w_part: float = 0.5
    w_sil: float = 1.0
    w_human_reg: float = 100.0
    human_tau: float = 4.0
    w_heldout: float = 1.0
    depth_align: bool = True
    memory: bool = True
    cross_attention: bool = True
    pixels: bool = True
    conf_threshold: float = 1.0
    lpips_net: str = "alex"
    merge: bool = True
    variant: str = "tokens"

    def __post_init__(self) -> None:
        if self.decoder not in ("scene", "human"):
            raise ValueError(f"DecoderTaskConfig.decoder must be 'scene' or 'human', got "
                             f"{self.decoder!r}")
        check_loss_weights(self)
        if self.variant not in DECODER_VARIANTS:
            raise ValueError(f"DecoderTaskConfig.variant must be one of {DECODER_VARIANTS}, "
                             f"got {self.variant!r}")
        if not (self.tau >= 1 and self.human_tau >= 1):
            raise ValueError("DecoderTaskConfig: tau and human_tau are scale ratios, >= 1")


def psnr_of_mse(mse: float) -> float:
    """PSNR (dB) of a mean squared error of images in [0, 1]."""
    return 10 * math.log10(1.0 / mse) if mse > 0 else math.inf


def prior_spec(prior: str) -> ModelSpec:
    """The :class:`~gush3r.stream.model.ModelSpec` of a ``--prior`` value (see
    :class:`DecoderTaskConfig`): ``"oracle"`` is the tiny prior's tokens under the oracle."""
    from pathlib import Path

    if prior not in ("tiny", "oracle") and not Path(prior).is_file():
        raise FileNotFoundError(f"--prior {prior}: not 'tiny', 'oracle' or an existing "
                                f"Human3R checkpoint file")
    return ModelSpec(prior="tiny" if prior == "oracle" else prior, oracle=prior == "oracle")


@dataclass
class ClipFrame:
    """One streamed frame of a clip: the prior's output and the targets in its pixels.

    Attributes:
        prior: the :class:`~gush3r.foundation.PriorFrame`.
        camera: the prior's camera of the frame (float32: what the renders use).
        image: ``(H, W, 3)`` the network image in [0, 1] (the target).
        instance: ``(H, W)`` int ground-truth instance mask (0 background, ``k`` the
            sequence's person ``k - 1``).
        depth: ``(H, W)`` ground-truth depth (0 where invalid); valid ``(H, W)`` bool.
        slots: per detection of the prior (its order), the instance value of that person.
    """

    prior: PriorFrame
    camera: Camera
    image: Tensor
    instance: Tensor
    depth: Tensor
    valid: Tensor
    slots: list[int]


class DecoderTask(nn.Module):
    """The decoders and their losses: ``task(batch) -> (loss, logs)`` (see the module
    docstring). Only ``cfg.decoder``'s parameters train.

    Args:
        model: the assembled model (:class:`~gush3r.stream.model.Gush3rModel`: prior, both
            decoders, body model, oracle flag, reconstructor config).
        cfg: the task's settings.
        lpips: the LPIPS network (default: ``cfg.lpips_net`` with the shipped weights).

    Submodules: ``decoder``, the :class:`~gush3r.stream.decode.FrameDecoder` over the model's
    decoders (what trains), and the frozen ``prior`` and ``lpips`` (so ``.to(device)`` moves
    them). The task's ``state_dict`` holds the two decoders only, under the keys
    ``scene_decoder.*`` and ``human_decoder.*`` (the checkpoint format of earlier versions;
    the frozen parts are not saved, and loading does not expect them).
    """

    #: the checkpoint's key prefixes -> the submodules they are
    CHECKPOINT_KEYS = {"scene_decoder.": "decoder.scene_decoder.",
                       "human_decoder.": "decoder.human_decoder."}

    def __init__(self, model: Gush3rModel, cfg: DecoderTaskConfig, lpips: LPIPS | None = None
                 ) -> None:
        super().__init__()
        self.cfg = cfg
        self.model = model  # a dataclass, not a module: its parts are registered below
        self.decoder = model.frame_decoder()
        other = self.human_decoder if cfg.decoder == "scene" else self.scene_decoder
        other.requires_grad_(False)
        self.prior = model.prior.requires_grad_(False)
        self.lpips = (lpips or LPIPS(cfg.lpips_net)).requires_grad_(False)
        self._seqs: dict[str, Sequence] = {}
        fc = model.prior.cfg
        self._spec = ClipSpec(mhmr_res=fc.mhmr_img_res, dino_patch=fc.dino_patch,
                              min_person_pixels=40)
        self.register_state_dict_post_hook(_to_checkpoint_keys)
        self.register_load_state_dict_pre_hook(_from_checkpoint_keys)
        self.register_load_state_dict_post_hook(_frozen_parts_not_expected)

    @property
    def scene_decoder(self):
        return self.decoder.scene_decoder

    @property
    def human_decoder(self):
        return self.decoder.human_decoder

    @property
    def sh_degree(self) -> int:
        return self.decoder.sh_degree

    @property
    def device(self) -> torch.device:
        return next(self.scene_decoder.parameters()).device

    def _sequence(self, path: str) -> Sequence:
        seq = self._seqs.get(path)
        if seq is None:
            if len(self._seqs) > 64:
                self._seqs.clear()
            seq = self._seqs[path] = Sequence(path)
        return seq

    # -- the prior over a clip --------------------------------------------------------------------
    def _gt_detections(self, seq: Sequence, fr, prep, instance: Tensor
                       ) -> tuple[Detections, list[int]]:
        """The ground-truth people's head cells in the human branch's grid, and their ids
        (``instance``: the frame's instance mask in the network's pixels)."""
        K = prep.crop.intrinsics(fr.K.double())
        ppl = _people(fr.bodies, seq.meta.person_ids, self.model.body_model, K,
                      torch.linalg.inv(fr.c2w.double()), instance, prep.size, self._spec)
        k = ppl["cell"].shape[0]
        dev = self.device
        dets = Detections(image=torch.zeros(k, dtype=torch.int64, device=dev),
                          row=ppl["cell"][:, 0].to(dev), col=ppl["cell"][:, 1].to(dev),
                          score=torch.ones(k, device=dev))
        return dets, ppl["person"].tolist()

    @torch.no_grad()
    def stream_clip(self, sample: dict) -> dict[int, ClipFrame]:
        """The prior over ``sample["frames"]`` (time order, fresh state), by frame index."""
        seq = self._sequence(sample["path"])
        em = self.model
        prior = em.prior_for(seq)
        state = prior.init_state()
        ids = list(seq.meta.person_ids)
        out: dict[int, ClipFrame] = {}
        dev = self.device
        for f in sample["frames"]:
            fr = seq.frame(f)
            inp, crop = em.prior_input(prior, seq, f, fr.rgb)
            instance = crop.apply(fr.instance_mask)
            if em.oracle:
                pf, state = prior.step(inp, state)
                pids = pf.humans.track_ids.tolist()
            else:
                dets, pids = self._gt_detections(seq, fr, inp, instance)
                pf, state = prior.step(inp, state, detections=dets)
            cam = prior_camera(pf, torch.float32)
            depth = crop.apply(torch.where(fr.depth_valid, fr.depth, torch.zeros_like(fr.depth)))
            out[f] = ClipFrame(prior=pf, camera=cam, image=pf.image[0].permute(1, 2, 0).float(),
                               instance=instance.to(dev),
                               depth=depth.float().to(dev), valid=(depth > 0).to(dev),
                               slots=[ids.index(p) + 1 for p in pids])
        return out

    # -- losses -----------------------------------------------------------------------------------
    def forward(self, batch: list[dict]) -> tuple[Tensor, dict[str, float]]:
        loss, logs = None, {}
        for sample in batch:
            frames = self.stream_clip(sample)
            fn = self.scene_clip if self.cfg.decoder == "scene" else self.human_clip
            l_clip, lg, _ = fn(sample, frames)
            loss = l_clip if loss is None else loss + l_clip
            for k, v in lg.items():
                logs[k] = logs.get(k, 0.0) + v / len(batch)
        return loss / len(batch), logs

    def _depth_scale(self, frames: dict[int, ClipFrame], inputs: list[int]) -> float:
        if not self.cfg.depth_align or self.model.oracle:
            return 1.0
        ratios = []
        for i in inputs:
            f = frames[i]
            z = f.prior.pts_self[0, ..., 2]
            m = f.valid & (f.instance == 0) & (z > 1e-6)
            if m.any():
                ratios.append((f.depth[m] / z[m]).median())
        return float(torch.stack(ratios).median()) if ratios else 1.0

    def scene_clip(self, sample: dict, frames: dict[int, ClipFrame]
                   ) -> tuple[Tensor, dict[str, float], dict]:
        """The scene loss of one clip, its logged terms, and the renders (for images)."""
        c = self.cfg
        decoded = [self.decoder(frames[i].prior, humans=False) for i in sample["inputs"]]
        scene = Gaussians.cat([d.scene() for d in decoded])
        if c.merge:  # as the stream holds them: merged in the voxel map (eq. 5)
            conf = torch.cat([frames[i].prior.conf_world[0][d.keep]
                              for i, d in zip(sample["inputs"], decoded, strict=True)])
            scene = merged_scene(scene, conf, self.decoder.config.voxel_size, self.sh_degree)
        s = self._depth_scale(frames, sample["inputs"])
        sums = {k: [] for k in SCENE_TERMS}
        total = scene.means.new_zeros(())
        renders = {}
        psnr = {"input": [], "heldout": []}
        views = [(v, "input") for v in sample["inputs"]] + [(v, "heldout")
                                                            for v in sample["heldout"]]
        wsum = 0.0
        for v, kind in views:
            f = frames[v]
            out = rasterize(scene, f.camera, background=torch.zeros(3, device=self.device),
                            sh_degree=self.sh_degree, check_inputs=False)
            bg = f.instance == 0
            mse = masked_mse(out.rgb, f.image, bg)
            lp = masked_lpips_loss(self.lpips, out.rgb, f.image, bg)
            dep = depth_l1(out.depth, f.depth, bg & f.valid & (out.alpha.detach() > 0.5), s)
            w = 1.0 if kind == "input" else c.w_heldout
            total = total + w * (c.w_mse * mse + c.w_lpips * lp + c.w_depth * dep)
            wsum += w
            sums["mse"].append(float(mse.detach()))
            sums["lpips"].append(float(lp.detach()))
            sums["depth"].append(float(dep.detach()))
            psnr[kind].append(psnr_of_mse(float(mse.detach())))
            renders[v] = out
        reg = scale_ratio_reg(scene.scales, c.tau)
        total = total / max(wsum, 1e-8) + c.w_reg * reg
        logs = {k: sum(v) / len(v) for k, v in sums.items() if k != "reg"}
        logs["reg"] = float(reg.detach())
        logs["psnr_input"] = sum(psnr["input"]) / len(psnr["input"])
        logs["psnr_heldout"] = (sum(psnr["heldout"]) / len(psnr["heldout"])
                                if psnr["heldout"] else logs["psnr_input"])
        logs["gaussians"] = float(scene.means.shape[0])
        return total, logs, renders

    def human_clip(self, sample: dict, frames: dict[int, ClipFrame]
                   ) -> tuple[Tensor, dict[str, float], dict]:
        """The human loss of one clip (summed over people and views, then averaged), its
        logged terms, and the renders ``{(view frame, slot, input frame): output}``."""
        c = self.cfg
        hd = self.human_decoder
        bm = self.model.body_model
        memory: dict[int, Tensor] = {}
        appearance: dict[int, Tensor] = {}
        total = None
        sums = {k: 0.0 for k in HUMAN_TERMS}
        psnr = {"input": [], "heldout": []}
        renders = {}
        wsum, n = 0.0, 0
        names = bm.joint_names
        for i in sample["inputs"]:
            f = frames[i]
            if not f.slots:
                continue
            init = hd.initial_memory(1)[0]
            mem = torch.stack([memory.get(s, init) for s in f.slots])
            app = None
            if hd.cfg.pixels and any(s in appearance for s in f.slots):
                empty = hd.initial_appearance(1, bm.num_vertices, device=self.device)[0]
                app = torch.stack([appearance.get(s, empty) for s in f.slots])
            d = self.decoder(f.prior, mem, scene=False, appearance=app)
            for k, slot in enumerate(f.slots):
                memory[slot] = d.memory[k]
                if d.appearance is not None:
                    appearance[slot] = d.appearance[k]
            for k, slot in enumerate(f.slots):
                reg = scale_ratio_reg(d.canonical[k].scales, c.human_tau)
                for v in [i] + list(sample["heldout"]):
                    fv = frames[v]
                    if slot not in fv.slots:
                        continue
                    body = (d.body.select(k) if v == i
                            else fv.prior.humans.body.select(fv.slots.index(slot)))
                    posed = pose_gaussians(bm, d.canonical[k], body, fv.camera.c2w)
                    out = rasterize(posed, fv.camera, background=torch.zeros(3, device=self.device),
                                    sh_degree=self.sh_degree, check_inputs=False)
                    m = fv.instance == slot
                    wmap = ~((fv.instance > 0) & ~m)
                    target = fv.image * m[..., None]
                    mse = masked_mse(out.rgb, target, wmap)
                    sil = silhouette_bce(out.alpha, m, wmap)
                    with torch.no_grad():
                        j = bm.posed_joints(body)[0].to(fv.camera.K)
                        uv = (j[:, :2] / j[:, 2:].clamp(min=1e-3)) * torch.stack(
                            [fv.camera.K[0, 0], fv.camera.K[1, 1]]) + fv.camera.K[:2, 2]
                        boxes = {r: b[0] for r, b in body_region_boxes(uv[None], names).items()}
                    part = part_lpips_loss(self.lpips, out.rgb, target, wmap, boxes)
                    w = 1.0 if v == i else c.w_heldout
                    term = w * (c.w_human_mse * mse + c.w_part * part + c.w_sil * sil
                                + c.w_human_reg * reg)
                    total = term if total is None else total + term
                    wsum += w
                    n += 1
                    sums["mse"] += float(mse.detach())
                    sums["part"] += float(part.detach())
                    sums["sil"] += float(sil.detach())
                    sums["reg"] += float(reg.detach())
                    pm = float(masked_mse(out.rgb.detach(), target, m))
                    psnr["input" if v == i else "heldout"].append(psnr_of_mse(pm))
                    renders[(v, slot, i)] = out
        if total is None:  # nobody seen: a zero loss that still touches the decoder
            total = sum(p.sum() for p in hd.parameters() if p.requires_grad) * 0.0
            logs = dict.fromkeys(HUMAN_TERMS, 0.0)
            logs.update(psnr_input=0.0, psnr_heldout=0.0, renders=0.0)
            return total, logs, renders
        logs = {k: v / n for k, v in sums.items()}
        logs["psnr_input"] = sum(psnr["input"]) / max(len(psnr["input"]), 1)
        logs["psnr_heldout"] = (sum(psnr["heldout"]) / len(psnr["heldout"])
                                if psnr["heldout"] else logs["psnr_input"])
        logs["renders"] = float(n)
        return total / wsum, logs, renders


def merged_scene(gaussians: Gaussians, confidence: Tensor, voxel_size: float,
                 sh_degree: int) -> Gaussians:
    """``gaussians`` merged as the stream's voxel map merges them (eq. 5,
    :class:`~gush3r.stream.scene_map.SceneMap`, in the Gaussians' dtype), differentiable
    with respect to the attributes (each voxel's centre is its most confident member's)."""
    m = SceneMap(SceneMapConfig(voxel_size), sh_degree, device=gaussians.means.device,
                 dtype=gaussians.means.dtype)
    m.merge(gaussians, confidence.to(gaussians.means))
    return m.gaussians()


def task_model(cfg: DecoderTaskConfig, body_model: BodyModel | None = None, device: str = "cpu",
               seed: int = 0, init: str | None = None) -> Gush3rModel:
    """The model a task trains (:func:`~gush3r.stream.model.load_model`): the prior of
    ``cfg.prior``, fresh decoders (with ``cfg``'s memory and cross-attention switches; or
    those of a decoders file ``init``), the reconstructor with ``cfg.conf_threshold``."""
    spec = replace(prior_spec(cfg.prior), decoders=DECODERS_FRESH if init is None else init,
                   device=str(device), seed=seed, memory=cfg.memory,
                   cross_attention=cfg.cross_attention, pixels=cfg.pixels,
                   conf_threshold=cfg.conf_threshold, variant=cfg.variant)
    model = load_model(spec, body_model=body_model)
    model.name = f"gush3r {cfg.prior}"
    return model


def _to_checkpoint_keys(module: nn.Module, state: dict, prefix: str, local_metadata) -> None:
    """State-dict post-hook: the decoders' keys as the checkpoint names them; nothing else."""
    items = list(state.items())
    state.clear()
    for key, value in items:
        if not key.startswith(prefix):
            state[key] = value
            continue
        rel = key[len(prefix):]
        for saved, ours in DecoderTask.CHECKPOINT_KEYS.items():
            if rel.startswith(ours):
                state[prefix + saved + rel[len(ours):]] = value


def _from_checkpoint_keys(module: nn.Module, state: dict, prefix: str, local_metadata, strict,
                          missing, unexpected, errors) -> None:
    """Load pre-hook: a checkpoint's decoder keys -> the submodules'."""
    for key in list(state):
        rel = key[len(prefix):] if key.startswith(prefix) else None
        for saved, ours in DecoderTask.CHECKPOINT_KEYS.items():
            if rel is not None and rel.startswith(saved):
                state[prefix + ours + rel[len(saved):]] = state.pop(key)


def _frozen_parts_not_expected(module: nn.Module, incompatible) -> None:
    """Load post-hook: a checkpoint holds no frozen part (prior, LPIPS, body model)."""
    kept = [k for k in incompatible.missing_keys
            if any(ours in k for ours in DecoderTask.CHECKPOINT_KEYS.values())]
    incompatible.missing_keys[:] = kept

"""Streaming Human3R: one call per frame, explicit state, constant memory.

>>> model = Human3R.from_preset("tiny")
>>> state = model.init_state()
>>> for frame in frames:                      # (H, W, 3) uint8 RGB
...     prior, state = model.step(frame, state)

The state (:class:`Human3RState`) holds everything carried between frames: CUT3R's state
tokens and pose memory, the tracker's kept human tokens, the pose chain across resets and the
focal statistics. Its size does not depend on the number of frames seen.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Literal

import torch
from torch import Tensor

from gush3r.body.base import BodyModel, BodyParams
from gush3r.foundation.config import Human3RConfig
from gush3r.foundation.detection import TrackMemory, assign_ids, mhmr_to_image
from gush3r.foundation.focal import estimate_focal, intrinsics
from gush3r.foundation.heads.activations import pose_to_c2w
from gush3r.foundation.network import Human3RNet, NetOutputs
from gush3r.foundation.official import materialize, read_checkpoint
from gush3r.foundation.preprocess import PreparedFrame, mhmr_mask_to_image, prepare_frame
from gush3r.foundation.prior import HumanPriors, PriorFrame
from gush3r.precision import autocast, check_precision, to_float32


@dataclass(frozen=True)
class StreamConfig:
    """How :meth:`Human3R.step` runs.

    Attributes:
        image_size: long edge of the network image (the demo's ``--size``).
        use_ttt3r: gated state update (TTT3R); False: CUT3R's replacement update.
        reset_every: reset the state after every N-th frame (the demo's ``--reset_interval``);
            poses and world points are chained across the reset. None: never.
        focal: ``"per_frame"`` (estimate on each frame), ``"first"`` (the first frame's
            estimate for the whole stream) or ``"mean"`` (running mean of the estimates so
            far, causal).
        grad: keep autograd graphs (training); off, steps run under ``torch.no_grad``.
        max_kept_tracks: most human tokens the tracker keeps (this frame's first, then the
            most recently unmatched); the official tracker keeps all, which grows with the
            number of distinct people. None: no cap.
        precision: ``"fp32"``, or ``"bf16"``: the network runs under bfloat16 autocast and
            its outputs (and the recurrent state) come back as float32
            (:mod:`gush3r.precision`).
    """

    image_size: int = 512
    use_ttt3r: bool = True
    reset_every: int | None = None
    focal: Literal["per_frame", "first", "mean"] = "per_frame"
    grad: bool = False
    max_kept_tracks: int | None = 256
    precision: str = "fp32"

    def __post_init__(self) -> None:
        check_precision(self.precision)
        if self.max_kept_tracks is not None and self.max_kept_tracks < 1:
            raise ValueError(f"max_kept_tracks must be >= 1 or None, got {self.max_kept_tracks}")
        if self.reset_every is not None and self.reset_every < 1:
            raise ValueError(f"reset_every must be >= 1 or None, got {self.reset_every}")
        if self.focal not in ("per_frame", "first", "mean"):
            raise ValueError(f"focal must be 'per_frame', 'first' or 'mean', got {self.focal!r}")
        if self.image_size < 32:
            raise ValueError(f"image_size {self.image_size} is too small")


@dataclass(frozen=True)
class Human3RState:
    """Everything carried from one frame to the next (constant size).

    Attributes:
        tokens: ``(1, S, C)`` state tokens; mem: ``(1, M, 2C)`` pose memory.
        fresh: the next frame starts a (re)started stream (learned pose token, no gate).
        frames: frames seen so far.
        tracks: the tracker's kept tokens and ids.
        base_c2w: ``(4, 4)`` pose of the current chunk's world in the first camera's world.
        focal_first / focal_sum / focal_count: focal statistics (``StreamConfig.focal``).
    """

    tokens: Tensor
    mem: Tensor
    fresh: bool = True
    frames: int = 0
    tracks: TrackMemory = field(default_factory=TrackMemory)
    base_c2w: Tensor = field(default_factory=lambda: torch.eye(4))
    focal_first: float | None = None
    focal_sum: float = 0.0
    focal_count: int = 0

    def nbytes(self) -> int:
        """Bytes held in tensors (for memory checks)."""
        total = 0
        for t in (self.tokens, self.mem, self.base_c2w, self.tracks.tokens, self.tracks.ids):
            if t is not None:
                total += t.numel() * t.element_size()
        return total


class Human3R(Human3RNet):
    """Human3R with the streaming API. Parameters keep the official state-dict names.

    Args:
        cfg: the architecture.
        stream: how :meth:`step` runs.
        body_model: optional :class:`gush3r.body.SMPLXBody` (SMPL-X layouts) or
            :class:`gush3r.body.AnnyBody` (Anny layouts); with it each frame's humans also get
            :class:`BodyParams` and posed world-space vertices.
    """

    def __init__(self, cfg: Human3RConfig, stream: StreamConfig | None = None,
                 body_model: BodyModel | None = None) -> None:
        super().__init__(cfg)
        self.stream = stream or StreamConfig()
        # kept outside the module tree: its buffers are not part of Human3R's state dict
        object.__setattr__(self, "body_model", None)
        if body_model is not None:
            self.set_body_model(body_model)

    # -- construction -------------------------------------------------------------------------
    @classmethod
    def from_preset(cls, name: str, stream: StreamConfig | None = None,
                    body_model: BodyModel | None = None,
                    seed: int | None = 0) -> "Human3R":
        """A model of a named layout with freshly initialised weights (see
        :mod:`gush3r.foundation.presets`)."""
        from gush3r.foundation.presets import PRESET_IMAGE_SIZE, preset

        cfg = preset(name)
        if stream is None:
            stream = StreamConfig(image_size=PRESET_IMAGE_SIZE.get(name, 512))
        if seed is not None:
            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(seed)
                model = cls(cfg, stream, body_model)
        else:
            model = cls(cfg, stream, body_model)
        return model.eval()

    @classmethod
    def from_pretrained(cls, name: str = "tiny", stream: StreamConfig | None = None,
                        body_model: BodyModel | None = None, *,
                        map_location: str | torch.device = "cpu"
                        ) -> "Human3R":
        """The trained weights that ship with the package (no network access): ``"tiny"``
        (trained by gush3r on synthetic sequences, Anny body head; see docs/models.md).
        Float16 files are loaded into float32.

        Raises:
            ValueError: a name with no shipped weights (the released Human3R checkpoints do
                not ship: load them with :meth:`from_official`).
        """
        path = pretrained_path(name)
        if not path.is_file():
            raise ValueError(f"no shipped weights for {name!r} ({path} is missing); shipped: "
                             f"{shipped_pretrained() or 'none'}; the released Human3R "
                             "checkpoints load with Human3R.from_official(path)")
        return cls.from_official(path, stream, body_model, map_location=map_location)

    @classmethod
    def from_official(cls, path: str | os.PathLike, stream: StreamConfig | None = None,
                      body_model: BodyModel | None = None, *, preset: str | None = None,
                      map_location: str | torch.device = "cpu") -> "Human3R":
        """Load an official Human3R checkpoint (``.pth``) or our converted ``.safetensors``,
        every weight strictly (see :mod:`gush3r.foundation.official`).

        Args:
            path: the checkpoint.
            stream: how it streams (default: at the image size its layout is meant for:
                256 for ``tiny``, 512 for the released presets).
            preset: the layout to use when the file has no config (or to override it).
            map_location: the device the weights are loaded on.

        Raises:
            CheckpointError: unreadable files, or weights that do not fit the layout.
        """
        cfg, sd = read_checkpoint(path, preset=preset)
        if stream is None:
            from gush3r.foundation.presets import image_size_for

            stream = StreamConfig(image_size=image_size_for(cfg))
        model = materialize(lambda: cls(cfg, stream, None), sd, str(path), map_location)
        if body_model is not None:
            model.set_body_model(body_model)
        return model.eval()

    def set_body_model(self, body_model: BodyModel) -> None:
        """Attach the body model that turns body-head outputs into meshes (not moved by
        ``.to()``: keep it on the model's device)."""
        layout = self.cfg.body
        name = type(body_model).__name__.lower()
        expected = "smplx" if layout.model == "smplx" else "anny"
        if expected not in name:
            raise ValueError(f"this model's body head regresses {layout.model!r} parameters; "
                             f"got a {type(body_model).__name__}")
        if layout.model == "anny" and body_model.num_joints != layout.n_joints:
            raise ValueError(f"body head has {layout.n_joints} joints, the Anny model has "
                             f"{body_model.num_joints}")
        object.__setattr__(self, "body_model", body_model)

    # -- streaming ----------------------------------------------------------------------------
    def prepare(self, frame) -> PreparedFrame:
        """Preprocess a raw RGB frame for this model (see :func:`prepare_frame`)."""
        return prepare_frame(frame, self.stream.image_size, self.cfg.mhmr_img_res)

    def init_state(self) -> Human3RState:
        """The state before the first frame."""
        with torch.set_grad_enabled(self.stream.grad):
            tokens, mem = self.initial_state(1)
        dev = tokens.device
        return Human3RState(tokens=tokens, mem=mem,
                            base_c2w=torch.eye(4, dtype=tokens.dtype, device=dev))

    def step(self, frame, state: Human3RState | None = None, *,
             detections=None) -> tuple[PriorFrame, Human3RState]:
        """Process the next frame.

        Args:
            frame: ``(H, W, 3)`` RGB (uint8, or float in [0, 1]), a PIL image, or a
                :class:`PreparedFrame`.
            state: the state returned by the previous call (None: a new stream).
            detections: a :class:`~gush3r.foundation.detection.Detections` of DINOv2 cells to
                run the body branch on instead of the thresholded scores (training the
                decoders on ground-truth people, as Human3R trains; None: the model's own).

        Returns:
            The :class:`PriorFrame` of this frame and the state for the next one.
        """
        if state is None:
            state = self.init_state()
        prep = frame if isinstance(frame, PreparedFrame) else self.prepare(frame)
        dev = self.pose_token.device
        img = prep.img.to(dev, self.pose_token.dtype)
        img_mhmr = prep.img_mhmr.to(dev, self.pose_token.dtype)
        with torch.set_grad_enabled(self.stream.grad):
            return self._step(prep, img, img_mhmr, state, detections)

    def _step(self, prep: PreparedFrame, img: Tensor, img_mhmr: Tensor, state: Human3RState,
              detections=None) -> tuple[PriorFrame, Human3RState]:
        sc = self.stream
        r = self._forward(img, img_mhmr, state.tokens, state.mem, fresh=state.fresh,
                          use_ttt3r=sc.use_ttt3r, detections=detections)
        tracks = state.tracks
        if r.n_humans:
            ids, tracks, _ = self._track(tracks, r)
        else:
            ids = torch.zeros(0, dtype=torch.int64, device=img.device)
        base = state.base_c2w.float()
        c2w_raw = pose_to_c2w(r.dense.pose.float())[0]  # float32 even for a half model
        c2w = base @ c2w_raw
        reset = sc.reset_every is not None and (state.frames + 1) % sc.reset_every == 0
        if reset:
            # As the official demo: the reset view's own outputs are kept, then the same image
            # runs again from the initial state to start the next chunk (its outputs are
            # dropped, the tracker sees it), and later poses are chained by this view's pose.
            s0, m0 = self.initial_state(1)
            r2 = self._forward(img, img_mhmr, s0, m0, fresh=True, use_ttt3r=sc.use_ttt3r)
            if r2.n_humans:
                _, tracks, _ = self._track(tracks, r2)
            new_tokens, new_mem, new_base = r2.state_out, r2.mem_out, c2w
        else:
            new_tokens, new_mem, new_base = r.state_out, r.mem_out, base
        H, W = prep.size
        focal_base = max(H, W) / (2 * math.tan(math.radians(30)))  # a 60-degree field of view
        focal_est = float(estimate_focal(r.dense.pts3d_self.float())[0])
        valid = math.isfinite(focal_est) and focal_est > 0
        # an unusable estimate (a degenerate pointmap) falls back to the last good one, then to
        # a 60-degree field of view; estimates are kept within [0.1, 10] x that focal
        if valid:
            focal_est = min(max(focal_est, 0.1 * focal_base), 10 * focal_base)
        else:
            focal_est = (state.focal_sum / state.focal_count if state.focal_count
                         else focal_base)
        f_first = state.focal_first if state.focal_first is not None else focal_est
        f_sum = state.focal_sum + (focal_est if valid else 0.0)
        f_count = state.focal_count + (1 if valid else 0)
        mean = f_sum / f_count if f_count else focal_est
        focal = {"per_frame": focal_est, "first": f_first, "mean": mean}[sc.focal]
        prior = self._prior(prep, r, ids, c2w, base, focal, state.frames, reset)
        new_state = replace(state, tokens=new_tokens, mem=new_mem, fresh=False,
                            frames=state.frames + 1, tracks=tracks, base_c2w=new_base,
                            focal_first=f_first, focal_sum=f_sum, focal_count=f_count)
        return prior, new_state

    def _forward(self, img: Tensor, *args, **kwargs) -> NetOutputs:
        """:meth:`forward_frame` in the stream's precision; with bf16 its outputs come back as
        float32 (with fp32 nothing is cast or copied)."""
        precision = self.stream.precision
        if precision == "fp32":
            return self.forward_frame(img, *args, **kwargs)
        with autocast(precision, img.device):
            r = self.forward_frame(img, *args, **kwargs)
        return to_float32(r)

    def _track(self, tracks: TrackMemory, r: NetOutputs):
        cfg = self.cfg
        ids, tracks, log_assign = assign_ids(tracks, r.human_tokens_out, dustbin=cfg.match_dustbin,
                                             iters=cfg.match_iters,
                                             threshold=cfg.match_threshold)
        cap = self.stream.max_kept_tracks
        if cap is not None and tracks.tokens.shape[1] > cap:
            tracks = TrackMemory(tracks.tokens[:, :cap], tracks.ids[:, :cap], tracks.max_id)
        return ids, tracks, log_assign

    def _prior(self, prep: PreparedFrame, r: NetOutputs, ids: Tensor, c2w: Tensor,
               base: Tensor, focal: float, index: int, reset: bool) -> PriorFrame:
        cfg = self.cfg
        H, W = prep.size
        p = cfg.patch_size
        dense = r.dense
        Rb, tb = base[:3, :3].to(dense.pts3d_world), base[:3, 3].to(dense.pts3d_world)
        pts_world = dense.pts3d_world @ Rb.T + tb
        K = intrinsics(torch.tensor([focal], dtype=torch.float32, device=c2w.device), H, W)
        humans = self._humans(r, ids, c2w, H, W)
        mask = mhmr_mask_to_image(r.mask[..., 0], prep.mhmr_box, (H, W))
        return PriorFrame(
            index=index, image=prep.rgb01().to(c2w.device), image_tokens=r.image_tokens_out,
            grid=(H // p, W // p), hook_layers=r.image_hook_layers,
            pose_token=r.pose_token_out[:, 0],
            human_tokens=r.human_tokens_out, pts_world=pts_world, conf_world=dense.conf_world,
            pts_self=dense.pts3d_self, conf_self=dense.conf_self, rgb=dense.rgb * 0.5 + 0.5,
            c2w=c2w[None], K=K, humans=humans, human_mask=mask,
            detection_scores=r.det_scores[..., 0], reset_after=reset, crop=prep.crop)

    def _humans(self, r: NetOutputs, ids: Tensor, c2w: Tensor, H: int, W: int) -> HumanPriors:
        cfg = self.cfg
        k = r.n_humans
        dd, bd = cfg.dec_dim, cfg.dino_dim
        J = cfg.body.n_joints
        if k == 0:
            empty = HumanPriors.empty(token_dim=dd, dino_dim=bd, num_joints=J,
                                      num_shape=cfg.body.n_shape,
                                      num_expression=cfg.body.n_expression, like=r.enc_feat)
            return replace(empty, track_ids=ids, head_patch=r.head_rc)
        b = r.body
        uv = mhmr_to_image(r.head_loc, cfg.mhmr_img_res, H, W)
        body, verts = None, None
        if self.body_model is not None:
            body = self.body_params(b.rotmat[0], b.shape[0], b.expression[0], b.transl[0])
            out = self.body_model(body)
            verts = (out.vertices @ c2w[:3, :3].T.to(out.vertices)
                     + c2w[:3, 3].to(out.vertices))
        return HumanPriors(
            track_ids=ids[0], scores=r.detections.score, head_uv=uv, head_patch=r.head_rc,
            tokens=r.human_tokens_out[0], fused_tokens=r.human_in[0],
            dino_tokens=r.dino_tokens[0], rotations=b.rotmat[0], pose6d=b.pose6d[0],
            shape=b.shape[0], expression=b.expression[0], transl=b.transl[0], body=body,
            vertices=verts)

    def body_params(self, rotations: Tensor, shape: Tensor, expression: Tensor,
                    transl: Tensor, body_model: BodyModel | None = None) -> BodyParams:
        """Body-head outputs of K humans -> camera-frame :class:`BodyParams` of the body model
        (``body_model``, default this model's)."""
        body_model = body_model if body_model is not None else self.body_model
        if body_model is None:
            raise RuntimeError("no body model: pass body_model= (SMPLXBody or AnnyBody)")
        if self.cfg.body.model == "smplx":
            return body_model.from_human3r(rotations, shape, expression, transl)
        return anny_params_from_head(body_model, rotations, shape, expression, transl)


def anny_params_from_head(body_model: BodyModel, rotations: Tensor, shape: Tensor,
                          expression: Tensor, head: Tensor) -> BodyParams:
    """Anny body-head outputs -> camera-frame :class:`BodyParams`: phenotypes clamped to
    ``[0, 1]``, and the root translation that puts the posed head joint at ``head``.

    Args:
        rotations: ``(K, J, 3, 3)``; shape: ``(K, 6)``; expression: ``(K, 0)``;
        head: ``(K, 3)`` camera-frame head-joint position (the ``deccam`` output).
    """
    params = BodyParams(rotations=rotations, shape=shape.clamp(0.0, 1.0),
                        expression=expression, translation=torch.zeros_like(head),
                        model="anny")
    i = body_model.joint_names.index("head")
    at_zero = body_model.posed_joints(params)[:, i].to(head)
    return replace(params, translation=head - at_zero)


def pretrained_path(name: str) -> Path:
    """Where the shipped weights of ``name`` live: ``gush3r/weights/prior-{name}.safetensors``."""
    return Path(__file__).resolve().parent.parent / "weights" / f"prior-{name}.safetensors"


def shipped_pretrained() -> list[str]:
    """The names :meth:`Human3R.from_pretrained` can load."""
    folder = pretrained_path("x").parent
    return sorted(p.name[len("prior-"):-len(".safetensors")]
                  for p in folder.glob("prior-*.safetensors"))


def load_official(path: str | os.PathLike, *, stream: StreamConfig | None = None,
                  body_model: BodyModel | None = None, preset: str | None = None,
                  map_location: str | torch.device = "cpu") -> Human3R:
    """:meth:`Human3R.from_official` as a function: a :class:`Human3R` from an official ``.pth``
    or a converted ``.safetensors`` file, every weight loaded strictly."""
    return Human3R.from_official(path, stream, body_model, preset=preset,
                                 map_location=map_location)

"""The pure per-frame decode: a prior frame and its people's memory tokens in, the frame's
scene Gaussians (with the pixels kept for the scene) and its people's canonical Gaussians
out.

:class:`FrameDecoder` is what streaming and training share (DESIGN.md: "the per-frame decode
is a pure, differentiable function; streaming wraps it under no_grad with the map and the
tracker"): :class:`~gush3r.stream.StreamingReconstructor` calls it under ``no_grad`` and
merges its output; :class:`~gush3r.train.decoder_task.DecoderTask` holds it as a submodule and
renders its output with gradients. It stores nothing between frames.

Per frame (GUSH3R sec. 3.2-3.4):

1. the frame's :class:`~gush3r.camera.Camera` from the prior (built once, float64, and handed
   on: to the scene filter, to the :class:`DecodedFrame`, to the reconstruction);
2. the Scene Gaussian Decoder's per-pixel Gaussians and :meth:`FrameDecoder.scene_keep`, the
   pixels that go to the scene: confident, not on a person (the human mask and a margin around
   the projected body vertices), finite and within what the voxel keys address;
3. each person's camera-frame body parameters (:meth:`FrameDecoder.body`: the prior's own, or
   converted from its body-head outputs), their canonical vertices, and the Human Gaussian
   Decoder's canonical Gaussians and new memory tokens.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from gush3r.body.base import BodyModel, BodyParams
from gush3r.body.skinning import pose_gaussians
from gush3r.camera import Camera
from gush3r.decoders.human import HumanGaussianDecoder
from gush3r.decoders.scene import PixelGaussians, SceneGaussianDecoder
from gush3r.foundation.prior import PriorFrame
from gush3r.gaussians import Gaussians
from gush3r.precision import autocast
from gush3r.stream.config import ReconstructorConfig

__all__ = ["MAX_COORD_VOXELS", "DecodedFrame", "FrameDecoder", "prior_camera"]

#: voxel coordinates the keys can address (2^20), less a margin
MAX_COORD_VOXELS = float(2 ** 20 - 2)

BodyParamsFn = Callable[..., BodyParams]


def prior_camera(prior_frame: PriorFrame, dtype: torch.dtype = torch.float64) -> Camera:
    """The frame's camera as the prior sees it: intrinsics ``K (3, 3)`` and pose
    ``c2w (4, 4)`` of batch element 0, the network image's size."""
    H, W = prior_frame.size
    return Camera(prior_frame.K[0].to(dtype), prior_frame.c2w[0].to(dtype), W, H)


@dataclass
class DecodedFrame:
    """What :class:`FrameDecoder` returns (differentiable with respect to the decoders'
    parameters).

    Attributes:
        pixels: per-pixel scene Gaussians ``(H, W)``, world frame (None when the scene was
            not decoded).
        keep: ``(H, W)`` bool, the pixels that go to the scene (None likewise).
        canonical: the K people's canonical Gaussians (detection order), body-model frame.
        memory: ``(K, D)`` their new memory tokens.
        body: their camera-frame body parameters (batch K; None when K = 0).
        camera: the frame's camera (intrinsics and pose from the prior, float64).
    """

    pixels: PixelGaussians | None
    keep: Tensor | None
    canonical: list[Gaussians]
    memory: Tensor
    body: BodyParams | None
    camera: Camera

    @property
    def humans(self) -> list[Gaussians]:
        """The people's canonical Gaussians (the name of earlier versions; kept for one
        release): :attr:`canonical`."""
        return self.canonical

    def scene(self) -> Gaussians:
        """The kept pixels' Gaussians."""
        return self.pixels.select(self.keep)

    def posed_humans(self, body_model: BodyModel, bodies: list[BodyParams] | None = None,
                     c2w: Tensor | None = None) -> list[Gaussians]:
        """The people posed in the world: with their own body parameters and camera, or with
        ``bodies`` (one camera-frame batch-1 set per person) and ``c2w`` ``(4, 4)`` (another
        frame's)."""
        c2w = self.camera.c2w if c2w is None else c2w
        out = []
        for k, g in enumerate(self.canonical):
            b = bodies[k] if bodies is not None else self.body.select(k)
            out.append(pose_gaussians(body_model, g, b, c2w))
        return out


class FrameDecoder(nn.Module):
    """GUSH3R's decode of one frame (pure; differentiable with respect to the decoders).

    Args:
        scene_decoder, human_decoder: the two decoders (same SH degree).
        body_model: the body model of the prior's people (needed for people; a frame
            without people decodes without one).
        config: the scene filter's thresholds and margin, the voxel size (which bounds the
            coordinates kept) and the decoders' precision.
        body_params: the prior's conversion of body-head outputs into camera-frame
            :class:`~gush3r.body.BodyParams` (:meth:`Prior.body_params
            <gush3r.foundation.prior.Prior.body_params>`), for priors whose people come
            without them; not a submodule (the prior is not part of what trains or saves).

    The decoders and the body model are submodules: ``.to(device)`` moves them, and a
    training task that holds a FrameDecoder optimises the decoders' parameters.
    """

    def __init__(self, scene_decoder: SceneGaussianDecoder,
                 human_decoder: HumanGaussianDecoder, body_model: BodyModel | None = None,
                 config: ReconstructorConfig | None = None,
                 body_params: BodyParamsFn | None = None) -> None:
        super().__init__()
        if scene_decoder.cfg.sh_degree != human_decoder.cfg.sh_degree:
            raise ValueError(f"scene and human decoders must share an SH degree, got "
                             f"{scene_decoder.cfg.sh_degree} and {human_decoder.cfg.sh_degree}")
        self.scene_decoder = scene_decoder
        self.human_decoder = human_decoder
        self.body_model = body_model
        self.config = config or ReconstructorConfig()
        self.body_params = body_params

    @property
    def sh_degree(self) -> int:
        return self.scene_decoder.cfg.sh_degree

    def forward(self, prior_frame: PriorFrame, memory: Tensor | None = None, *,
                scene: bool = True, humans: bool = True,
                body: BodyParams | None = None) -> DecodedFrame:
        """Decode one prior frame (nothing is stored; the prior's tensors are inputs).

        Args:
            prior_frame: the frame's prior.
            memory: ``(K, D)`` memory tokens of its K people (detection order); None: the
                learned initial token for everyone (new tracks; differentiable).
            scene, humans: run the Scene / Human Gaussian Decoder (training one decoder
                skips the other: its outputs are then None, and an empty list of people).
            body: the people's body parameters if the caller has them already
                (:meth:`body`'s; the stream computes them once for its tracker too).
        """
        camera = prior_camera(prior_frame)
        region = autocast(self.config.precision, prior_frame.image.device)
        with region:
            pixels = self.scene_decoder(prior_frame) if scene else None
        keep = self.scene_keep(prior_frame, camera) if scene else None
        h = prior_frame.humans
        K = len(h) if humans else 0
        if memory is None:
            memory = self.human_decoder.initial_memory(K)
        if K == 0:
            return DecodedFrame(pixels, keep, [], memory, None, camera)
        if body is None:
            body = self.body(prior_frame)
        canon = self._body_model().canonical(body.shape, body.expression).vertices
        with region:
            out = self.human_decoder(prior_frame.image_tokens, h.tokens, canon.to(memory),
                                     memory)
        return DecodedFrame(pixels, keep, out.gaussians, out.memory.float(), body, camera)

    def _body_model(self) -> BodyModel:
        if self.body_model is None:
            raise RuntimeError("human Gaussians need a body model: give the foundation model "
                               "body_model= (AnnyBody for tiny, SMPLXBody for released presets) "
                               "or pass body_model= to StreamingReconstructor")
        return self.body_model

    def body(self, prior_frame: PriorFrame) -> BodyParams:
        """The frame's people's camera-frame body parameters (batch K, detection order):
        the prior's own, or its body-head outputs converted by ``body_params``."""
        body_model = self._body_model()
        h = prior_frame.humans
        if h.body is not None:
            return h.body
        if self.body_params is None:
            raise RuntimeError("the prior's people come without body parameters and this "
                               "FrameDecoder has no body_params= conversion (the prior's "
                               "body_params)")
        return self.body_params(h.rotations, h.shape, h.expression, h.transl,
                                body_model=body_model)

    def scene_keep(self, prior_frame: PriorFrame, camera: Camera | None = None) -> Tensor:
        """``(H, W)`` bool: the pixels whose Gaussians go to the scene: world confidence at
        least ``conf_threshold``, human-mask probability at most ``human_mask_threshold``,
        farther than ``human_vertex_margin`` pixels from every projected body vertex, and a
        finite point the voxel keys can address. ``camera``: the frame's (default: built
        from the prior frame)."""
        c = self.config
        keep = prior_frame.conf_world[0] >= c.conf_threshold
        keep &= prior_frame.human_mask[0] <= c.human_mask_threshold
        pts = prior_frame.pts_world[0]
        # finite and within what the voxel keys can address (far "sky" points are dropped)
        keep &= torch.isfinite(pts).all(-1) & (pts.abs().amax(-1) < MAX_COORD_VOXELS
                                               * c.voxel_size)
        verts = prior_frame.humans.vertices
        if c.human_vertex_margin > 0 and verts is not None and len(prior_frame.humans):
            H, W = prior_frame.size
            if camera is None:
                camera = prior_camera(prior_frame)
            if camera.K.device != verts.device:
                camera = camera.to(verts.device)
            uv, z = camera.project(verts.reshape(-1, 3).double())
            ok = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
            occ = torch.zeros(1, 1, H, W, device=keep.device)
            u = uv[ok].floor().long()
            occ[0, 0, u[:, 1], u[:, 0]] = 1.0
            r = c.human_vertex_margin
            occ = torch.nn.functional.max_pool2d(occ, 2 * r + 1, stride=1, padding=r)
            keep &= occ[0, 0].to(keep.device) == 0
        return keep

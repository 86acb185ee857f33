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
from gush3r.decoders.visibility import (
    body_margin,
    sample_at,
    vertex_normals,
    vertex_visibility,
)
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
        appearance: ``(K, V, A)`` their appearance memories with this frame folded in (None
            without the Human Gaussian Decoder's pixel branch or people).
        visible: ``(K, V)`` bool, the vertices the camera saw this frame (None likewise).
    """

    pixels: PixelGaussians | None
    keep: Tensor | None
    canonical: list[Gaussians]
    memory: Tensor
    body: BodyParams | None
    camera: Camera
    appearance: Tensor | None = None
    visible: Tensor | None = None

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
                body: BodyParams | None = None,
                appearance: Tensor | None = None,
                people: list[int] | None = None) -> DecodedFrame:
        """Decode one prior frame (nothing is stored; the prior's tensors are inputs).

        Args:
            prior_frame: the frame's prior.
            memory: ``(K, D)`` memory tokens of its K people (detection order); None: the
                learned initial token for everyone (new tracks; differentiable).
            scene, humans: run the Scene / Human Gaussian Decoder (training one decoder
                skips the other: its outputs are then None, and an empty list of people).
            body: the people's body parameters if the caller has them already
                (:meth:`body`'s; the stream computes them once for its tracker too).
            appearance: ``(K, V, A)`` their appearance memories so far (None: nothing seen
                yet, new tracks); used by the Human Gaussian Decoder's pixel branch.
            people: decode only the detections at these positions (the tracker's confirmed
                people; K is then ``len(people)``: ``memory`` and ``appearance`` are these
                people's, ``body`` every detection's); the scene filter still sees every
                detection (a tentative person's pixels stay out of the scene). None: every
                detection.
        """
        camera = prior_camera(prior_frame)
        region = autocast(self.config.precision, prior_frame.image.device)
        with region:
            pixels = self.scene_decoder(prior_frame) if scene else None
        keep = self.scene_keep(prior_frame, camera) if scene else None
        if people is not None and humans:
            if body is not None:
                body = body.select(torch.as_tensor(people, dtype=torch.int64))
            prior_frame = prior_frame.with_people(people)
        h = prior_frame.humans
        K = len(h) if humans else 0
        if memory is None:
            memory = self.human_decoder.initial_memory(K)
        if K == 0:
            return DecodedFrame(pixels, keep, [], memory, None, camera)
        if body is None:
            body = self.body(prior_frame)
        bm = self._body_model()
        canon = bm.canonical(body.shape, body.expression).vertices
        hd = self.human_decoder
        visible = None
        if hd.cfg.pixels:
            uv, visible = self.vertex_pixels(prior_frame, body, camera)
            weight = visible.float()
            if hd.cfg.visibility_mask:  # a vertex off the person's pixels counts for less
                mask = prior_frame.human_mask[None].float().to(uv.device)
                weight = weight * sample_at(mask, uv)[..., 0].clamp(0, 1)
            appearance = hd.observe(prior_frame.image, uv, weight, appearance)
        with region:
            out = hd(prior_frame.image_tokens, h.tokens, canon.to(memory), memory, appearance)
        return DecodedFrame(pixels, keep, out.gaussians, out.memory.float(), body, camera,
                            appearance if hd.cfg.pixels else None, visible)

    def world_vertices(self, prior_frame: PriorFrame, body: BodyParams, camera: Camera
                       ) -> Tensor:
        """``(K, V, 3)`` the people's posed vertices in the world frame: the prior's own, or
        posed from camera-frame ``body`` and moved by ``camera``'s pose."""
        verts = prior_frame.humans.vertices
        if verts is not None:
            return verts
        cam = self._body_model()(body).vertices
        c2w = camera.c2w.to(cam)
        return cam @ c2w[:3, :3].T + c2w[:3, 3]

    def vertex_pixels(self, prior_frame: PriorFrame, body: BodyParams,
                      camera: Camera | None = None) -> tuple[Tensor, Tensor]:
        """Where the people's vertices project, ``uv (K, V, 2)``, and which the camera sees,
        ``(K, V)`` bool (:func:`~gush3r.decoders.visibility.vertex_visibility` with the
        Human Gaussian Decoder's tolerance, and the body model's faces for the facing
        test). ``camera``: the frame's (default: built from the prior frame)."""
        cfg = self.human_decoder.cfg
        if camera is None:
            camera = prior_camera(prior_frame)
        pts = self.world_vertices(prior_frame, body, camera)
        if camera.K.device != pts.device:
            camera = camera.to(pts.device)
        faces = getattr(self.body_model, "faces", None)
        normals = vertex_normals(pts, faces) if faces is not None else None
        return vertex_visibility(pts, camera, normals=normals,
                                 tolerance=cfg.visibility_tolerance,
                                 window=cfg.visibility_window)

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
        not a body pixel the mask missed, and a finite point the voxel keys can address.
        ``camera``: the frame's (default: built from the prior frame).

        A body pixel the mask missed: within ``human_vertex_margin`` pixels of a projected
        body vertex and at that vertex's depth (the nearest vertex around the pixel), within
        ``human_vertex_depth_tolerance`` of it (relative); pixels nearer (an occluder) or
        farther (the background beside a person) stay in the scene."""
        c = self.config
        keep = prior_frame.conf_world[0] >= c.conf_threshold
        keep &= prior_frame.human_mask[0] <= c.human_mask_threshold
        pts = prior_frame.pts_world[0]
        # finite and within what the voxel keys can address (far "sky" points are dropped)
        keep &= torch.isfinite(pts).all(-1) & (pts.abs().amax(-1) < MAX_COORD_VOXELS
                                               * c.voxel_size)
        verts = prior_frame.humans.vertices
        if c.human_vertex_margin > 0 and verts is not None and len(prior_frame.humans):
            if camera is None:
                camera = prior_camera(prior_frame)
            if camera.K.device != verts.device:
                camera = camera.to(verts.device)
            uv, z = camera.project(verts.reshape(-1, 3).double())
            depth = prior_frame.pts_self[0, ..., 2].to(uv)
            keep &= ~body_margin(uv, z, depth, c.human_vertex_margin,
                                 c.human_vertex_depth_tolerance).to(keep.device)
        return keep

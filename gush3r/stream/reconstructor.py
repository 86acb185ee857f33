"""The streaming reconstructor: a video in, a dynamic 3DGS scene out, one frame at a time. It
holds the state of a stream only (the prior's state, the tracker, the reconstruction, its
folder); the per-frame decode is :class:`~gush3r.stream.decode.FrameDecoder`'s.

Per frame, :meth:`StreamingReconstructor.step`:

1. the prior (the foundation model, or an :class:`~gush3r.stream.oracle.OraclePrior`) gives a
   :class:`~gush3r.foundation.PriorFrame`;
2. the tracker gives each detected person a track id and its memory token;
3. :attr:`~StreamingReconstructor.decoder`, the :class:`~gush3r.stream.decode.FrameDecoder`:
   a pure and differentiable function of the prior frame and the memory tokens (what training
   holds): the frame's camera, the Scene Gaussian Decoder's per-pixel Gaussians, the mask of
   the pixels kept for the scene (confident, not on people), and each person's canonical
   Gaussians and new memory token from the Human Gaussian Decoder;
4. :meth:`~StreamingReconstructor.accumulate` (no gradients): the kept Gaussians are merged
   into the voxel map, canonical Gaussians and memory tokens stored per track, the frame's
   camera and body parameters recorded in the :class:`~gush3r.stream.Reconstruction`.

With ``out=DIR`` the result is saved every ``save_every`` frames (atomically; frames and
retired tracks then leave memory), by :meth:`~StreamingReconstructor.run` also when the stream
fails or is interrupted, and :meth:`~StreamingReconstructor.resume` continues it.
"""

from __future__ import annotations

import copy
import functools
import os
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field, replace
from pathlib import Path

import torch
from torch import Tensor

from gush3r.body.base import BodyModel, BodyParams
from gush3r.body.skinning import pose_gaussians
from gush3r.camera import Camera
from gush3r.configs import config_to_dict
from gush3r.decoders.human import HumanGaussianDecoder
from gush3r.decoders.scene import SceneGaussianDecoder
from gush3r.foundation.prior import Prior, PriorFrame
from gush3r.gaussians import Gaussians
from gush3r.io.outputs import HeldLock
from gush3r.io.state import load_state, state_files
from gush3r.stream.config import (
    ReconstructorConfig,
    reconstructor_config_from_dict,
    scene_map_config,
)
from gush3r.stream.decode import DecodedFrame, FrameDecoder, prior_camera
from gush3r.stream.model import DECODERS_SHIPPED, Gush3rModel, ModelSpec, load_model
from gush3r.stream.oracle import OraclePrior
from gush3r.stream.reconstruction import (
    FrameHuman,
    Reconstruction,
    check_writable,
)
from gush3r.stream.tracking import Tracker, body_boxes, frame_observations, mask_support

__all__ = ["FrameResult", "StreamingReconstructor"]
# DecodedFrame, ReconstructorConfig and reconstructor_config_from_dict moved to
# gush3r.stream.decode and gush3r.stream.config; importable from here for one release.


@dataclass
class FrameResult:
    """What :meth:`StreamingReconstructor.step` returns.

    Attributes:
        index: frame index.
        prior: the prior frame (:class:`~gush3r.foundation.PriorFrame`).
        camera: this frame's camera (intrinsics from the prior).
        scene: the accumulated scene Gaussians after this frame (G^s_t); exported from the
            map on first access (a copy of the whole map: a stream that does not ask pays
            nothing), which must come before the next frame is merged.
        track_ids: this frame's confirmed people's track ids, in the prior's detection
            order (a detection that is not a confirmed person has none).
        tentative: how many of the frame's detections were not confirmed people.
        new_scene_gaussians: how many per-pixel Gaussians were merged this frame.
        scene_gaussians: how many the map holds after this frame (no export).
        humans: posed human Gaussians at this frame, by track id (G^h_{t,k}); posed on first
            access (skinning costs as much as the rest of a frame), from the canonical
            Gaussians of this frame.
    """

    index: int
    prior: PriorFrame
    camera: Camera
    track_ids: list[int]
    new_scene_gaussians: int
    scene_gaussians: int = 0
    tentative: int = 0
    _pose: Callable[[], dict[int, Gaussians]] = field(repr=False, default=dict)
    _scene: Callable[[], Gaussians] | None = field(repr=False, default=None)

    @functools.cached_property
    def scene(self) -> Gaussians:
        if self._scene is None:
            raise RuntimeError("this FrameResult holds no scene")
        return self._scene()

    @property
    def prior_frame(self) -> PriorFrame:
        """The prior frame (:attr:`prior`, under the name the package uses for it)."""
        return self.prior

    @functools.cached_property
    def humans(self) -> dict[int, Gaussians]:
        return self._pose()

    def gaussians(self) -> Gaussians:
        """G_t: the scene and every person at this frame."""
        return Gaussians.cat([self.scene, *self.humans.values()])


def _device_of(module) -> torch.device:
    p = next(module.parameters(), None)
    return p.device if p is not None else torch.device("cpu")


class StreamingReconstructor:
    """GUSH3R's online reconstruction.

    Args:
        prior: a :class:`~gush3r.foundation.prior.Prior` (:class:`~gush3r.foundation.Human3R`,
            :class:`~gush3r.stream.OraclePrior`).
        scene_decoder, human_decoder: the two decoders (same SH degree).
        config: thresholds, voxel size, tracking, retirement.
        body_model: the body model of the prior's people (default: the prior's
            ``body_model``); needed for human Gaussians.
        out: folder to save the result into while streaming (see :meth:`run`).
        save_every: frames between saves into ``out`` (0: only when :meth:`save` is called or
            :meth:`run` ends).
        posed_ply: also write posed people per frame at the complete save (the end of
            :meth:`run`, or :meth:`save` with ``complete=True``); the periodic saves of a
            running stream skip them, since each would re-pose every frame so far.
        overwrite: ``out`` may hold a previous result, replaced at the first save (without
            it, that is an error now).

    With ``out``, the reconstructor holds ``out``'s one-writer lock
    (:func:`gush3r.io.outputs.output_lock`) from its construction until :meth:`close` (or
    the end of a ``with`` block, or garbage collection): another process writing there fails
    at once, naming this one.
    """

    def __init__(self, prior: Prior, scene_decoder: SceneGaussianDecoder,
                 human_decoder: HumanGaussianDecoder, config: ReconstructorConfig | None = None,
                 body_model: BodyModel | None = None, *, out: str | os.PathLike | None = None,
                 save_every: int = 0, posed_ply: bool = False, overwrite: bool = False) -> None:
        if save_every < 0:
            raise ValueError(f"save_every must be >= 0, got {save_every}")
        self.prior = prior
        body_model = body_model if body_model is not None else getattr(prior, "body_model", None)
        #: the pure per-frame decode (the decoders, the body model, the scene filter)
        self.decoder = FrameDecoder(scene_decoder, human_decoder, body_model,
                                    config or ReconstructorConfig(),
                                    body_params=getattr(prior, "body_params", None))
        self.sh_degree = self.decoder.sh_degree
        self.out = None if out is None else Path(out)
        self.save_every = int(save_every)
        self.posed_ply = posed_ply
        self.overwrite = bool(overwrite)
        self._lock: HeldLock | None = None
        if self.out is not None:
            self._lock = HeldLock(self.out, "StreamingReconstructor")
            try:
                check_writable(self.out, overwrite=overwrite)  # now, not after some frames
            except BaseException:
                self.close()
                raise
        self.reset()

    def close(self) -> None:
        """Let other processes write ``out`` (the lock is released; nothing else changes)."""
        if self._lock is not None:
            self._lock.release()
            self._lock = None

    def __enter__(self) -> StreamingReconstructor:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @classmethod
    def from_model(cls, model: Gush3rModel, prior: Prior | None = None, *,
                   config: ReconstructorConfig | None = None, **kw) -> StreamingReconstructor:
        """A fresh reconstructor with an assembled model's decoders, body model and settings
        (or ``config``), over ``prior`` (default: the model's own prior behind its camera
        stage, :meth:`Gush3rModel.prior_for(None) <gush3r.stream.model.Gush3rModel.prior_for>`;
        an evaluation passes
        :meth:`Gush3rModel.prior_for <gush3r.stream.model.Gush3rModel.prior_for>`'s).
        Keyword arguments go to the constructor (``out=``, ``save_every=``, ...).

        Raises:
            ValueError: a prior-only model (no decoders).
        """
        sd, hd = model.decoders()
        return cls(model.prior_for(None) if prior is None else prior, sd, hd,
                   config or model.config,
                   body_model=model.body_model, **kw)

    @classmethod
    def from_pretrained(cls, name: str = "tiny", *, device: str | torch.device = "cpu",
                        config: ReconstructorConfig | None = None, decoders: str | None = None,
                        **kw) -> StreamingReconstructor:
        """GUSH3R with the weights that ship with the package (no network access): the
        trained prior ``name`` (:meth:`Human3R.from_pretrained`), the decoders trained on it
        (``gush3r/weights/gush3r-NAME.safetensors``, or the file ``decoders``) and the body
        model (:class:`~gush3r.body.AnnyBody` for ``tiny``), assembled by
        :func:`gush3r.stream.model.load_model`. ``config`` defaults to the settings the
        decoders were trained with; other keyword arguments go to the constructor
        (``out=``, ``save_every=``, ...). See docs/models.md.

        Raises:
            ValueError: a name with no shipped prior or decoders.
        """
        from gush3r.foundation.human3r import pretrained_path, shipped_pretrained

        if not pretrained_path(name).is_file():
            raise ValueError(f"no shipped weights for {name!r}; shipped: "
                             f"{shipped_pretrained() or 'none'}; the released Human3R "
                             "checkpoints load with gush3r.stream.model.load_model("
                             "prior=PATH, decoders=...)")
        model = load_model(ModelSpec(prior=name, decoders=decoders or DECODERS_SHIPPED,
                                     device=str(device)))
        return cls.from_model(model, config=config, **kw)

    @property
    def config(self) -> ReconstructorConfig:
        """The settings (the frame decoder's: one copy)."""
        return self.decoder.config

    @config.setter
    def config(self, value: ReconstructorConfig) -> None:
        self.decoder.config = value

    @property
    def body_model(self) -> BodyModel | None:
        """The body model of the prior's people (the frame decoder's)."""
        return self.decoder.body_model

    @property
    def scene_decoder(self) -> SceneGaussianDecoder:
        """The Scene Gaussian Decoder (the frame decoder's)."""
        return self.decoder.scene_decoder

    @property
    def human_decoder(self) -> HumanGaussianDecoder:
        """The Human Gaussian Decoder (the frame decoder's)."""
        return self.decoder.human_decoder

    @property
    def foundation(self) -> Prior:
        """The prior (the name of earlier versions)."""
        return self.prior

    def reset(self) -> None:
        """Forget everything (a new video)."""
        self.reconstruction = Reconstruction(
            self.sh_degree, self.config.voxel_size, self.body_model,
            device=_device_of(self.scene_decoder), config=config_to_dict(self.config),
            map_config=scene_map_config(self.config))
        self.tracker = Tracker(self.config.tracker)
        self._prior_state = None
        self._resume_skip = 0

    # -- the differentiable part ------------------------------------------------------------------
    def decode_frame(self, prior: PriorFrame, memory: Tensor | None = None, *,
                     scene: bool = True, humans: bool = True) -> DecodedFrame:
        """Decode one prior frame: :class:`~gush3r.stream.decode.FrameDecoder` (pure and
        differentiable with respect to the decoders; nothing is stored).

        Args:
            prior: the frame's prior frame.
            memory: ``(K, D)`` memory tokens of its K people (detection order); None: the
                learned initial token for everyone.
            scene, humans: run the Scene / Human Gaussian Decoder.
        """
        return self.decoder(prior, memory, scene=scene, humans=humans)

    # -- streaming ----------------------------------------------------------------------------
    def track(self, prior: PriorFrame, t: int, body: BodyParams | None = None
              ) -> list[int | None]:
        """Track ids of the frame's people (detection order), creating and confirming tracks
        as needed; None for a detection that is not (yet) a confirmed person
        (:mod:`gush3r.stream.tracking`). ``body``: their body parameters if already known,
        :meth:`FrameDecoder.body <gush3r.stream.decode.FrameDecoder.body>`'s."""
        h = prior.humans
        if len(h) == 0:
            self.tracker.assign(t, [], self.human_decoder.initial_memory)
            return []
        if body is None:
            body = self.decoder.body(prior)
        # the oracle's people are the truth: no check against a detector's mistakes
        trusted = isinstance(self.prior, OraclePrior)
        support, boxes = (None, None) if trusted else self._detection_checks(prior, body)
        obs = frame_observations(prior.c2w[0], h.transl, body.rotations, body.shape,
                                 h.track_ids, support, h.scores, h.head_uv, prior.size, boxes)
        return self.tracker.assign(t, obs, self.human_decoder.initial_memory, trusted=trusted)

    def _detection_checks(self, prior: PriorFrame, body: BodyParams
                 ) -> tuple[Tensor | None, Tensor | None]:
        """``(K,)`` the share of each detected body on the human mask and ``(K, 4)`` their
        image boxes, each only when the tracker's settings ask for it (None otherwise, or
        without a mask or body model to measure them with)."""
        c = self.tracker.config
        want_support = c.min_support > 0 and prior.human_mask is not None
        want_boxes = c.duplicate_overlap < 1.0
        if not (want_support or want_boxes) or (prior.humans.vertices is None
                                                and self.body_model is None):
            return None, None
        camera = prior_camera(prior)
        verts = self.decoder.world_vertices(prior, body, camera)
        support = mask_support(verts, camera.c2w, camera.K, prior.human_mask[0]) \
            if want_support else None
        boxes = body_boxes(verts, camera.c2w, camera.K, prior.size) if want_boxes else None
        return support, boxes

    @torch.no_grad()
    def accumulate(self, prior: PriorFrame, decoded: DecodedFrame, track_ids: list[int]
                   ) -> FrameResult:
        """Merge a decoded frame into the reconstruction (no gradients)."""
        rec = self.reconstruction
        _check_not_refined(rec)
        t = len(rec)
        new = decoded.pixels.select(decoded.keep)
        rec.scene_map.merge(new.detach(), prior.conf_world[0][decoded.keep])
        humans = []
        if track_ids:
            self.tracker.update_memory(track_ids, decoded.memory, decoded.appearance)
            for k, tid in enumerate(track_ids):
                rec.set_track(tid, decoded.canonical[k], decoded.memory[k], t)
                humans.append(FrameHuman(tid, decoded.body.select(k).detach()))
        rec.add_frame(decoded.camera, humans, _mask_at(prior.human_mask, decoded.camera),
                      prior.camera_info)
        canon = {h.track_id: rec.canonical(h.track_id) for h in humans}
        c2w = decoded.camera.c2w
        scene_map, merges = rec.scene_map, rec.scene_map.merges

        def posed() -> dict[int, Gaussians]:
            with torch.no_grad():
                return self.pose(humans, c2w, canon)

        def scene() -> Gaussians:
            if scene_map is not self.reconstruction.scene_map or scene_map.merges != merges:
                raise RuntimeError(f"FrameResult.scene of frame {t}: the map has changed "
                                   f"since (later frames were merged); read it before the "
                                   f"next step, or use reconstruction.scene_gaussians()")
            return scene_map.gaussians()

        return FrameResult(index=t, prior=prior, camera=decoded.camera, track_ids=track_ids,
                           new_scene_gaussians=new.num, scene_gaussians=len(scene_map),
                           _pose=posed, _scene=scene)

    def pose(self, humans: list[FrameHuman], c2w: Tensor,
             canonical: dict[int, Gaussians] | None = None) -> dict[int, Gaussians]:
        """The people of a frame posed in the world, by track id (with the given canonical
        Gaussians, default the tracks' current ones)."""
        canon = canonical if canonical is not None else {
            h.track_id: self.reconstruction.canonical(h.track_id) for h in humans}
        return {h.track_id: pose_gaussians(self.body_model, canon[h.track_id], h.body, c2w)
                for h in humans}

    def _appearance(self, ids: list[int]) -> Tensor | None:
        """The tracks' appearance memories for the decoder's pixel branch (None: none yet)."""
        cfg = self.human_decoder.cfg
        if not ids or not cfg.pixels or self.body_model is None:
            return None
        return self.tracker.appearance(ids, self.body_model.num_vertices, cfg.appearance_channels)

    @torch.no_grad()
    def step(self, frame) -> FrameResult:
        """Process the next frame (whatever the prior's ``step`` takes); saves into ``out``
        every ``save_every`` frames. A frame enters whole or not at all: if anything fails
        (or is interrupted) inside, the reconstruction, the tracker and the prior's state are
        as they were before it."""
        _check_not_refined(self.reconstruction)
        if self._prior_state is None:
            self._prior_state = self.prior.init_state()
        snapshot = self.reconstruction.snapshot()
        tracker = copy.deepcopy(self.tracker)
        try:
            prior, state = self.prior.step(frame, self._prior_state)
            t = len(self.reconstruction)
            # the people's body parameters, once: the tracker and the decoder both need them
            body = self.decoder.body(prior) if len(prior.humans) else None
            found = self.track(prior, t, body)
            people = [k for k, i in enumerate(found) if i is not None]
            ids = [int(found[k]) for k in people]
            memory = self.tracker.memory(ids) if ids else None
            appearance = self._appearance(ids)
            decoded = self.decoder(prior, memory, body=body, appearance=appearance,
                                   people=people if len(people) < len(found) else None)
            result = self.accumulate(prior, decoded, ids)
            result.tentative = len(found) - len(ids)
        except BaseException:
            self.reconstruction.restore(snapshot)
            self.tracker = tracker
            raise
        self._prior_state = state
        if self.out is not None and self.save_every and len(self.reconstruction) \
                % self.save_every == 0:
            self.save(complete=False)
        return result

    def run(self, frames: Iterable, *, progress: Callable[[FrameResult], None] | None = None
            ) -> Reconstruction:
        """Stream ``frames`` (after :meth:`resume`, the ones already reconstructed are skipped:
        give the same source from its start), then save into ``out`` as complete. If the
        stream fails or is interrupted, the frames done so far are saved (marked incomplete)
        before the error propagates, so a rerun can :meth:`resume` from them."""
        skip, self._resume_skip = self._resume_skip, 0
        try:
            for i, frame in enumerate(frames):
                if i < skip:
                    continue
                r = self.step(frame)
                if progress is not None:
                    progress(r)
        except BaseException:
            if self.out is not None and len(self.reconstruction):
                self.save(complete=False)
            raise
        if self.out is not None:
            self.save(complete=True)
        return self.reconstruction

    @property
    def prior_state(self):
        """The prior's state after the last frame (None before the first): with a camera
        stage, a :class:`~gush3r.stream.cameras.CameraStageState`, whose ``summary`` is
        summary.json's ``cameras`` block."""
        return self._prior_state

    # -- queries (the reconstruction's) ---------------------------------------------------------
    def scene_gaussians(self) -> Gaussians:
        """The accumulated scene Gaussians so far."""
        return self.reconstruction.scene_gaussians()

    def humans_at(self, t: int, body_params: dict[int, BodyParams] | None = None
                  ) -> dict[int, Gaussians]:
        """See :meth:`Reconstruction.humans_at`."""
        return self.reconstruction.humans_at(t, body_params)

    def render(self, camera: Camera, t: int | None = None, **kw):
        """See :meth:`Reconstruction.render`."""
        return self.reconstruction.render(camera, t, **kw)

    # -- files ----------------------------------------------------------------------------------
    def save(self, folder: str | os.PathLike | None = None, *, complete: bool = True) -> Path:
        """Save the reconstruction (default: into ``out``) with what :meth:`resume` needs;
        then retire tracks unseen for ``config.retire_after`` frames."""
        target = Path(folder) if folder is not None else self.out
        if target is None:
            raise ValueError("save: no folder given and no out= folder set")
        state = {"tracker": self.tracker}
        if self._prior_state is not None:
            state["prior"] = self._prior_state
        bind = self.out is not None and target.resolve() == self.out.resolve()
        path = self.reconstruction.save(target, posed_ply=self.posed_ply and complete,
                                        complete=complete, state=state,
                                        bind=bind or self.out is None,
                                        overwrite=bind and self.overwrite)
        if self.reconstruction.folder is not None and \
                self.reconstruction.folder.resolve() == path.resolve():
            self.reconstruction.retire(self.config.retire_after)
        return path

    @classmethod
    def resume(cls, folder: str | os.PathLike, prior: Prior, scene_decoder: SceneGaussianDecoder,
               human_decoder: HumanGaussianDecoder, config: ReconstructorConfig | None = None,
               body_model=None, *, save_every: int = 0, posed_ply: bool = False
               ) -> StreamingReconstructor:
        """Continue a stream saved in ``folder`` (its reconstruction, tracker and prior state);
        :meth:`run` then skips the frames already done. The decoders and prior must be the
        ones that made it; ``config`` defaults to the one it was made with."""
        out = Path(folder)
        body_model = body_model if body_model is not None else getattr(prior, "body_model", None)
        device = _device_of(scene_decoder)
        rec = Reconstruction.load(out, body_model, device=device)
        if config is None:
            config = reconstructor_config_from_dict(rec.config)
        self = cls(prior, scene_decoder, human_decoder, config, body_model,
                   save_every=save_every, posed_ply=posed_ply)
        self.out = out
        self._lock = HeldLock(out, "StreamingReconstructor.resume")
        # the memory bound is the config's (a result of an earlier version saved none)
        rec.scene_map.config = replace(scene_map_config(config),
                                       voxel_size=rec.scene_map.voxel_size,
                                       min_weight=rec.scene_map.config.min_weight)
        self.reconstruction = rec
        self._resume_skip = len(rec)
        missing = [n for n in ("tracker", "prior")
                   if not state_files(out / "state" / n)[0].is_file()]
        if missing and len(rec):
            raise ValueError(f"{out}: cannot resume, the result holds no {' and no '.join(missing)}"
                             f" state (state/); reconstruct again")
        if len(rec):
            self.tracker = load_state(out / "state" / "tracker", map_location=device)
            self._prior_state = load_state(out / "state" / "prior", map_location=device)
        return self


def _mask_at(mask: Tensor | None, camera) -> Tensor | None:
    """The prior's ``(1, H, W)`` human-mask probability as a ``(H', W')`` bool mask at the
    camera's size (nearest neighbour when they differ), for the frame record."""
    if mask is None:
        return None
    m = mask[0].detach().float().cpu()
    if tuple(m.shape) != (camera.height, camera.width):
        m = torch.nn.functional.interpolate(m[None, None], size=(camera.height, camera.width),
                                            mode="nearest")[0, 0]
    return m > 0.5


def _check_not_refined(rec) -> None:
    if rec.refined:
        raise ValueError("this reconstruction was refined (gush3r refine): its scene is no "
                         "longer the voxel map a stream adds to; reconstruct again to go on, "
                         "then refine")

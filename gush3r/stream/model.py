"""The assembled model: the prior, the two decoders, the body model and the reconstructor's
settings, put together in one place.

:func:`load_model` is the one way a model is built from a description (:class:`ModelSpec`):
the presets (shipped trained weights or fresh ones), official Human3R checkpoints, the shipped
decoders, a decoders file or fresh decoders, and the oracle prior (ground-truth geometry on
the model's tokens). :meth:`StreamingReconstructor.from_pretrained
<gush3r.stream.StreamingReconstructor.from_pretrained>`, ``gush3r reconstruct``, evaluation,
training and the benchmarks all call it, so a model means the same thing everywhere.

:class:`Gush3rModel` is what it returns: the parts, and what a run needs of them (the prior
for a sequence, the frame decoder, the prior's input for a dataset frame and the crop the
network sees); :meth:`StreamingReconstructor.from_model
<gush3r.stream.StreamingReconstructor.from_model>` streams with it (the reconstructor sits
above this module: it holds a stream's state, this the model's parts).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field, replace
from pathlib import Path

import torch
from torch import Tensor

from gush3r.body.base import BodyModel
from gush3r.decoders import (
    HumanDecoderConfig,
    HumanGaussianDecoder,
    SceneDecoderConfig,
    SceneGaussianDecoder,
)
from gush3r.decoders.scene import SCENE_INPUTS
from gush3r.foundation.preprocess import NetworkCrop
from gush3r.foundation.prior import Prior
from gush3r.precision import SlowPrecisionWarning, bf16_warning, check_precision
from gush3r.stream.cameras import CAMERA_SOURCES, CameraConfig, CameraStage
from gush3r.stream.config import ReconstructorConfig, reconstructor_config_from_dict
from gush3r.stream.decode import FrameDecoder
from gush3r.stream.oracle import OraclePrior
from gush3r.stream.tracking import TrackerConfig

__all__ = ["BODY_MODEL_NAMES", "DECODERS_FRESH", "DECODERS_SHIPPED", "DEFAULT_CAMERAS",
           "Gush3rModel", "ModelSpec", "load_body_model", "load_model"]

#: ``ModelSpec.decoders``: the decoders that ship for the preset (an error if there are none)
DECODERS_SHIPPED = "shipped"
#: ``ModelSpec.decoders``: freshly initialised decoders (seeded by ``ModelSpec.seed``)
DECODERS_FRESH = "fresh"
BODY_MODEL_NAMES = ("anny", "smplx")
#: the cameras a model streams with unless told (chosen by measurement: docs/results-real.md)
DEFAULT_CAMERAS = "track"


#: the decoders' variants: the paper's (reading the prior's tokens) or prior-agnostic (the
#: scene decoder's ``inputs``, which names them)
DECODER_VARIANTS = SCENE_INPUTS


@dataclass(frozen=True)
class ModelSpec:
    """What :func:`load_model` builds.

    Attributes:
        prior: ``"tiny"`` (the shipped trained weights, :meth:`Human3R.from_pretrained`), a
            preset name (``672S``, ...; random weights unless shipped), or the path of a
            checkpoint (an official Human3R ``.pth`` or our ``.safetensors``).
        oracle: stream the oracle prior (ground-truth geometry, cameras, bodies and masks) on
            that model's tokens (the paper's "+GT" rows).
        decoders: None (the shipped decoders when the preset has some and ``pretrained``,
            else fresh ones), :data:`DECODERS_SHIPPED` (the shipped ones, or an error),
            :data:`DECODERS_FRESH`, or a decoders file (``gush3r train export``), whose
            reconstructor settings (the confidence threshold) come with it.
        body_model_name: ``"anny"`` or ``"smplx"`` (with ``smplx`` the path of
            ``SMPLX_NEUTRAL.npz``); ignored when :func:`load_model` is given a body model.
        image_size: the network image's long side (default: the preset's).
        pretrained: use a preset's shipped prior weights and decoders when there are some
            (False: random).
        precision: ``"fp32"`` or ``"bf16"`` (bfloat16 autocast in the prior and the decoders).
        device: where the model lives.
        seed: seeds torch's random generator at the start of the load, and again just
            before fresh decoders are made (the same seed gives the same decoders whatever
            the prior).
        memory, cross_attention, pixels: fresh Human Gaussian Decoders' memory token, image
            cross-attention and pixel branch (False: the ablations of Table 4, and of the
            pixel branch).
        conf_threshold: the reconstructor's confidence threshold, overriding the decoders
            file's (None: the file's, or the default).
        scene_unconfirmed_after, scene_max_gaussians: the scene map's memory bound
            (:class:`~gush3r.stream.config.ReconstructorConfig`'s), overriding the decoders
            file's (None: the file's, or the default).
        cameras: where the stream's cameras come from (:data:`~gush3r.stream.cameras.
            CAMERA_SOURCES`): ``"track"`` (the camera tracker on the prior's depth, the
            default: it measures better on the synthetic test split and on real clips,
            docs/results-real.md) or ``"prior"`` (the pose head's). The oracle's cameras are
            the ground truth whatever this says.
        variant: fresh decoders' variant: ``"tokens"`` (the paper's, reading the prior's
            tokens) or ``"geometry"`` (prior-agnostic: :meth:`~gush3r.decoders.
            SceneDecoderConfig.agnostic`, :meth:`~gush3r.decoders.HumanDecoderConfig.agnostic`);
            a decoders file says its own.
        confirm: ``(hits, window)``: the tracker confirms a person matched in ``hits`` of
            their first ``window`` frames (:class:`~gush3r.stream.tracking.TrackerConfig`),
            overriding the decoders file's (None: the file's, or the default).
    """

    prior: str = "tiny"
    oracle: bool = False
    decoders: str | None = None
    body_model_name: str = "anny"
    smplx: str | None = None
    image_size: int | None = None
    pretrained: bool = True
    precision: str = "fp32"
    device: str = "cpu"
    seed: int = 0
    memory: bool = True
    cross_attention: bool = True
    pixels: bool = True
    conf_threshold: float | None = None
    scene_unconfirmed_after: int | None = None
    scene_max_gaussians: int | None = None
    cameras: str = DEFAULT_CAMERAS
    confirm: tuple[int, int] | None = None
    variant: str = "tokens"

    def __post_init__(self) -> None:
        check_precision(self.precision)
        if self.variant not in DECODER_VARIANTS:
            raise ValueError(f"variant must be one of {list(DECODER_VARIANTS)}, got "
                             f"{self.variant!r}")
        if self.confirm is not None:  # the tracker's own check
            TrackerConfig(confirm_hits=self.confirm[0], confirm_window=self.confirm[1])
        if self.cameras not in CAMERA_SOURCES:
            raise ValueError(f"cameras must be one of {list(CAMERA_SOURCES)}, got "
                             f"{self.cameras!r}")
        if self.body_model_name not in BODY_MODEL_NAMES:
            raise ValueError(f"body must be one of {list(BODY_MODEL_NAMES)}, got "
                             f"{self.body_model_name!r}")


@dataclass
class Gush3rModel:
    """An assembled GUSH3R model.

    Attributes:
        prior: the foundation model (a :class:`~gush3r.foundation.Human3R`), frozen.
        scene_decoder, human_decoder: the decoders (None for a prior-only model: the video
            depth protocol without renders, which never reconstructs).
        body_model: the body model of the prior's body head (and of the oracle's bodies).
        oracle: stream :class:`~gush3r.stream.OraclePrior` (ground-truth geometry, cameras,
            bodies and masks; the prior gives tokens) instead of the prior's own.
        config: the reconstructor's settings.
        name: the row label in result tables.
        cameras: the camera stage's settings (:class:`~gush3r.stream.cameras.CameraConfig`):
            which source gives the stream's cameras.
    """

    prior: Prior
    scene_decoder: SceneGaussianDecoder | None
    human_decoder: HumanGaussianDecoder | None
    body_model: BodyModel
    oracle: bool = False
    config: ReconstructorConfig = field(default_factory=ReconstructorConfig)
    name: str = "gush3r"
    cameras: CameraConfig = field(default_factory=lambda: CameraConfig(DEFAULT_CAMERAS))

    @property
    def foundation(self) -> Prior:
        """The prior (the name of earlier versions; kept for one release)."""
        return self.prior

    def prior_for(self, sequence=None) -> Prior:
        """The prior that streams ``sequence`` (None: a video without ground truth): the
        model's own behind the camera stage (:attr:`cameras`), or an oracle over the
        sequence's ground truth (which must have bodies of this body model and depth; its
        cameras are the ground truth's)."""
        if not self.oracle:
            return CameraStage(self.prior, self.cameras)
        if sequence is None:
            raise ValueError(f"{self.name}: the oracle prior streams a dataset sequence, "
                             f"not a video without ground truth")
        if not sequence.has_bodies and sequence.meta.num_people:
            raise ValueError(f"{sequence.path}: the oracle prior needs body parameters")
        ours = getattr(self.body_model, "name", None)
        if sequence.has_bodies and sequence.meta.body_model != ours:
            raise ValueError(f"{sequence.path}: the oracle prior poses the sequence's own "
                             f"bodies, which are {sequence.meta.body_model!r}, with the "
                             f"model's body model, {ours!r} (use the model's prior, or a "
                             f"model with a {sequence.meta.body_model!r} body)")
        if len(sequence) and not bool(sequence.frame(0).depth_valid.any()):
            raise ValueError(f"{sequence.path}: the oracle prior needs ground-truth depth "
                             f"and this sequence has none (use the model's prior)")
        return OraclePrior(sequence, self.prior, self.body_model)

    def decoders(self) -> tuple[SceneGaussianDecoder, HumanGaussianDecoder]:
        """``(scene_decoder, human_decoder)``; a prior-only model has none (an error naming
        the model)."""
        if self.scene_decoder is None or self.human_decoder is None:
            raise ValueError(f"{self.name}: a prior-only model has no decoders to reconstruct "
                             "with (evaluate it with render=False)")
        return self.scene_decoder, self.human_decoder

    def frame_decoder(self) -> FrameDecoder:
        """The per-frame decode over this model's decoders (their parameters, not copies)."""
        sd, hd = self.decoders()
        return FrameDecoder(sd, hd, self.body_model, self.config,
                            body_params=self.prior.body_params)

    def prior_input(self, prior: Prior, sequence, i: int, rgb: Tensor | None = None
                    ) -> tuple[object, NetworkCrop]:
        """What ``prior.step`` takes for frame ``i`` of a dataset ``sequence`` and the crop
        the network sees.

        Args:
            rgb: the frame's ``(H, W, 3)`` image if already read.
        """
        if isinstance(prior, OraclePrior):
            return i, prior.network_crop(sequence.meta.height, sequence.meta.width)
        if rgb is None:
            rgb = sequence.frame(i).rgb
        prep = prior.prepare(rgb)
        return prep, prep.crop


def load_body_model(name: str = "anny", smplx: str | None = None) -> BodyModel:
    """The body model called ``name``: ``"anny"`` (:class:`~gush3r.body.AnnyBody`, free) or
    ``"smplx"`` (:class:`~gush3r.body.SMPLXBody` over the user's ``SMPLX_NEUTRAL.npz`` at
    ``smplx``)."""
    if name == "anny":
        from gush3r.body import AnnyBody

        return AnnyBody()
    if name == "smplx":
        from gush3r.body import SMPLXBody

        return SMPLXBody(smplx)
    raise ValueError(f"body must be one of {list(BODY_MODEL_NAMES)}, got {name!r}")


def _load_prior(spec: ModelSpec, body_model: BodyModel):
    """``(prior, label)``: the foundation model of ``spec.prior``, frozen, on the device."""
    from gush3r.foundation import Human3R, StreamConfig
    from gush3r.foundation.human3r import shipped_pretrained
    from gush3r.foundation.presets import PRESETS

    stream = None if spec.image_size is None else StreamConfig(image_size=spec.image_size)
    name = spec.prior
    if name in PRESETS and spec.pretrained and name in shipped_pretrained():
        prior, label = Human3R.from_pretrained(name, stream, body_model=body_model), \
            f"{name} (trained)"
    elif name in PRESETS:
        prior, label = Human3R.from_preset(name, stream, body_model=body_model), \
            f"{name} (random weights)"
    else:
        path = Path(name)
        if not path.is_file():
            raise FileNotFoundError(f"--model {name}: neither a preset ({sorted(PRESETS)}) "
                                    f"nor an existing checkpoint file")
        prior, label = Human3R.from_official(path, stream, body_model=body_model), path.stem
    prior = prior.float().to(spec.device).eval().requires_grad_(False)
    prior.stream = replace(prior.stream, precision=spec.precision)
    return prior, label


def _decoders_path(spec: ModelSpec) -> Path | None:
    """The decoders file ``spec`` names (None: fresh decoders)."""
    from gush3r.decoders.weights import shipped_decoders_path
    from gush3r.foundation.presets import PRESETS

    if spec.decoders == DECODERS_FRESH:
        return None
    if spec.decoders == DECODERS_SHIPPED:
        path = shipped_decoders_path(spec.prior)
        if not path.is_file():
            raise ValueError(f"no shipped decoders for {spec.prior!r} ({path} is missing)")
        return path
    if spec.decoders is not None:
        return Path(spec.decoders)
    if spec.pretrained and spec.prior in PRESETS and shipped_decoders_path(spec.prior).is_file():
        return shipped_decoders_path(spec.prior)
    return None


def load_model(spec: ModelSpec | None = None, *, body_model: BodyModel | None = None,
               **fields) -> Gush3rModel:
    """Assemble the model ``spec`` describes (keyword ``fields`` override its fields, so
    ``load_model(prior="672S", oracle=True)`` works too).

    Args:
        spec: what to build (default: the shipped ``tiny`` model).
        body_model: the body model to use (default: ``spec.body_model_name``'s).

    Raises:
        ValueError: ``decoders="shipped"`` for a preset without shipped decoders; a bad
            precision or body model name.
        FileNotFoundError: a checkpoint or decoders file that does not exist.
    """
    from gush3r.decoders.weights import check_fits_prior, load_decoders

    spec = replace(spec or ModelSpec(), **fields)
    if spec.precision == "bf16":
        slow = bf16_warning(spec.device)
        if slow is not None:
            warnings.warn(slow, SlowPrecisionWarning, stacklevel=2)
    torch.manual_seed(spec.seed)  # what follows the load draws reproducibly
    path = _decoders_path(spec)  # before anything is built: a missing file fails at once
    if path is not None and not path.is_file():
        raise FileNotFoundError(f"{path}: no such decoder weights file")
    bm = body_model if body_model is not None else load_body_model(spec.body_model_name,
                                                                   spec.smplx)
    prior, label = _load_prior(spec, bm)
    config = ReconstructorConfig()
    if path is not None:
        sd, hd, meta = load_decoders(path, spec.device)
        check_fits_prior(sd.cfg, hd.cfg, prior.cfg, str(path), f"prior {spec.prior}")
        config = reconstructor_config_from_dict(meta["reconstructor"])
        label += f", decoders {path.stem}"
    else:
        torch.manual_seed(spec.seed)
        if spec.variant == "geometry":
            sd = SceneGaussianDecoder(SceneDecoderConfig.agnostic())
            hd = HumanGaussianDecoder(HumanDecoderConfig.agnostic(memory=spec.memory))
        else:
            sd = SceneGaussianDecoder(SceneDecoderConfig.for_foundation(prior.cfg))
            hd = HumanGaussianDecoder(HumanDecoderConfig.for_foundation(
                prior.cfg, memory=spec.memory, cross_attention=spec.cross_attention,
                pixels=spec.pixels))
        sd, hd = sd.to(spec.device).eval(), hd.to(spec.device).eval()
        label += ", random decoders"
    config = replace(config, precision=spec.precision)
    if spec.conf_threshold is not None:
        config = replace(config, conf_threshold=spec.conf_threshold)
    for name in ("scene_unconfirmed_after", "scene_max_gaussians"):
        if getattr(spec, name) is not None:
            config = replace(config, **{name: getattr(spec, name)})
    if spec.confirm is not None:
        config = replace(config, tracker=replace(config.tracker, confirm_hits=spec.confirm[0],
                                                 confirm_window=spec.confirm[1]))
    if spec.precision != "fp32":
        label += f", {spec.precision}"
    name = f"gush3r {label}" + (" + GT prior" if spec.oracle else "")
    if spec.cameras != DEFAULT_CAMERAS and not spec.oracle:
        name += f", {spec.cameras} cameras"
    return Gush3rModel(prior, sd, hd, bm, oracle=spec.oracle, config=config, name=name,
                       cameras=CameraConfig(spec.cameras))

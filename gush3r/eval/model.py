"""What an evaluation runs: a foundation model (or the oracle prior on it), the two decoders and
the body model, and how a dataset frame becomes the prior's input.

:class:`EvalModel` builds a fresh :class:`~gush3r.stream.StreamingReconstructor` per evaluation
window, with either the foundation model itself as the prior (``oracle=False``) or an
:class:`~gush3r.stream.OraclePrior` over the sequence's ground truth (``oracle=True``, the
paper's "+GT" rows), and tells for every frame which crop of the dataset image the network saw
(:class:`NetworkCrop`), so that ground-truth maps can be compared in the network's pixels.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import torch
from torch import Tensor

from gush3r.data.transforms import resize_nearest
from gush3r.decoders import (
    HumanDecoderConfig,
    HumanGaussianDecoder,
    SceneDecoderConfig,
    SceneGaussianDecoder,
)
from gush3r.foundation.preprocess import PreparedFrame
from gush3r.stream import OraclePrior, ReconstructorConfig, StreamingReconstructor

__all__ = ["EvalModel", "NetworkCrop", "load_eval_model"]


@dataclass(frozen=True)
class NetworkCrop:
    """How a ``source_size`` dataset image became the network image: resized to
    ``resized_size`` then cropped at ``crop_box`` to ``size`` (all ``(height, width)``,
    ``crop_box`` ``(left, top)``)."""

    source_size: tuple[int, int]
    resized_size: tuple[int, int]
    crop_box: tuple[int, int]
    size: tuple[int, int]

    def apply(self, values: Tensor) -> Tensor:
        """``(H0, W0)`` map (depth, mask) -> ``(H, W)`` in the network's pixels, nearest
        pixel centre (no depth value or instance id is invented)."""
        if values.ndim != 2 or tuple(values.shape) != self.source_size:
            raise ValueError(f"NetworkCrop.apply: map of {tuple(values.shape)}, expected "
                             f"{self.source_size}")
        Hr, Wr = self.resized_size
        v = resize_nearest(values, Wr, Hr)
        x0, y0 = self.crop_box
        H, W = self.size
        return v[y0:y0 + H, x0:x0 + W]

    def map_pixels(self, uv: Tensor) -> Tensor:
        """``(N, 2)`` pixel positions ``(x, y)`` in the dataset image -> the network image's
        (pixel centres at +0.5 in both)."""
        H0, W0 = self.source_size
        Hr, Wr = self.resized_size
        scale = uv.new_tensor([Wr / W0, Hr / H0])
        return uv * scale - uv.new_tensor(self.crop_box, dtype=uv.dtype)


@dataclass
class EvalModel:
    """A model under evaluation.

    Attributes:
        foundation: a :class:`~gush3r.foundation.Human3R`.
        scene_decoder, human_decoder: the decoders (None for an evaluation of the prior
            alone: ``video_depth(..., render=False)``, which never builds a reconstructor).
        body_model: the body model of the foundation's body head (and of the oracle's bodies).
        oracle: use :class:`~gush3r.stream.OraclePrior` (ground-truth geometry, cameras,
            bodies and masks; the foundation gives tokens) instead of the foundation's own.
        config: the reconstructor's settings.
        name: the row label in result tables.
    """

    foundation: object
    scene_decoder: SceneGaussianDecoder | None
    human_decoder: HumanGaussianDecoder | None
    body_model: object
    oracle: bool = False
    config: ReconstructorConfig = field(default_factory=ReconstructorConfig)
    name: str = "gush3r"

    def prior(self, sequence):
        """The prior for ``sequence``: the foundation, or an oracle over the sequence."""
        if self.oracle:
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
            return OraclePrior(sequence, self.foundation, self.body_model)
        return self.foundation

    def reconstructor(self, prior) -> StreamingReconstructor:
        """A fresh reconstructor over ``prior``."""
        if self.scene_decoder is None or self.human_decoder is None:
            raise ValueError(f"{self.name}: a prior-only model has no decoders to reconstruct "
                             "with (evaluate it with render=False)")
        return StreamingReconstructor(prior, self.scene_decoder, self.human_decoder, self.config,
                                      body_model=self.body_model)

    def prior_input(self, prior, sequence, i: int, rgb: Tensor | None = None
                    ) -> tuple[object, NetworkCrop]:
        """What ``prior.step`` takes for frame ``i`` and the crop the network sees.

        Args:
            rgb: the frame's ``(H, W, 3)`` image if already read.
        """
        if isinstance(prior, OraclePrior):
            H0, W0 = sequence.meta.height, sequence.meta.width
            x0, y0, W, H = prior.network_crop(H0, W0)
            return i, NetworkCrop((H0, W0), (H0, W0), (x0, y0), (H, W))
        if rgb is None:
            rgb = sequence.frame(i).rgb
        prep: PreparedFrame = prior.prepare(rgb)
        return prep, NetworkCrop(prep.source_size, prep.resized_size, prep.crop_box, prep.size)


def load_eval_model(model: str = "tiny", *, oracle: bool = False, body: str = "anny",
                    smplx: str | None = None, device: str = "cpu", seed: int = 0,
                    image_size: int | None = None, pretrained: bool = True,
                    decoders: str | None = None, precision: str = "fp32") -> EvalModel:
    """Build an :class:`EvalModel` from a command-line style description.

    Args:
        model: ``"tiny"`` (the shipped trained weights, :meth:`Human3R.from_pretrained`), a
            preset name (``672S``, ...; random weights), or a checkpoint path (an official
            Human3R ``.pth`` or our ``.safetensors``).
        oracle: use the oracle prior (ground truth) on that model's tokens.
        body: ``"anny"`` or ``"smplx"`` (with ``smplx`` the path of ``SMPLX_NEUTRAL.npz``).
        device: ``"cpu"`` or ``"cuda"``.
        seed: seeds the random initialisation of whatever has no trained weights.
        image_size: the network image's long side (default: the preset's).
        pretrained: use a preset's shipped weights (prior and decoders) when there are some
            (False: random).
        decoders: a decoders file (``gush3r train export``) instead of the shipped one; its
            reconstructor settings (the confidence threshold) come with it.
        precision: ``"fp32"`` or ``"bf16"`` (bfloat16 autocast in the prior and the
            decoders, :mod:`gush3r.precision`).
    """
    from gush3r.foundation import Human3R, StreamConfig
    from gush3r.foundation.human3r import shipped_pretrained
    from gush3r.foundation.presets import PRESETS

    torch.manual_seed(seed)
    if body == "anny":
        from gush3r.body import AnnyBody

        body_model = AnnyBody()
    elif body == "smplx":
        from gush3r.body import SMPLXBody

        body_model = SMPLXBody(smplx)
    else:
        raise ValueError(f"body must be 'anny' or 'smplx', got {body!r}")
    from dataclasses import replace

    from gush3r.precision import check_precision

    check_precision(precision)
    stream = None if image_size is None else StreamConfig(image_size=image_size)
    if model in PRESETS and pretrained and model in shipped_pretrained():
        foundation = Human3R.from_pretrained(model, stream, body_model=body_model)
        label = f"{model} (trained)"
    elif model in PRESETS:
        foundation = Human3R.from_preset(model, stream, body_model=body_model)
        label = f"{model} (random weights)"
    else:
        path = Path(model)
        if not path.is_file():
            raise FileNotFoundError(f"--model {model}: neither a preset ({sorted(PRESETS)}) "
                                    f"nor an existing checkpoint file")
        foundation = Human3R.from_official(path, stream, body_model=body_model)
        label = path.stem
    foundation = foundation.to(device).eval()
    foundation.stream = replace(foundation.stream, precision=precision)
    from gush3r.decoders.weights import load_decoders, shipped_decoders_path
    from gush3r.stream.reconstructor import reconstructor_config_from_dict

    if decoders is None and pretrained and model in PRESETS and \
            shipped_decoders_path(model).is_file():
        decoders = str(shipped_decoders_path(model))
    config = ReconstructorConfig()
    if decoders is not None:
        sd, hd, meta = load_decoders(decoders, device)
        config = reconstructor_config_from_dict(meta["reconstructor"])
        label += f", decoders {Path(decoders).stem}"
    else:
        sd = SceneGaussianDecoder(SceneDecoderConfig.for_foundation(foundation.cfg))
        hd = HumanGaussianDecoder(HumanDecoderConfig.for_foundation(foundation.cfg))
        sd, hd = sd.to(device).eval(), hd.to(device).eval()
        label += ", random decoders"
    config = replace(config, precision=precision)
    if precision != "fp32":
        label += f", {precision}"
    name = f"gush3r {label}" + (" + GT prior" if oracle else "")
    return EvalModel(foundation, sd, hd, body_model, oracle=oracle, config=config, name=name)

"""Moved: the assembled model lives in :mod:`gush3r.stream.model` (``Gush3rModel``,
``load_model``) and the network crop in :mod:`gush3r.foundation.preprocess`
(``NetworkCrop``). These names are kept for one release."""

from __future__ import annotations

from gush3r.foundation.preprocess import NetworkCrop
from gush3r.stream.model import Gush3rModel, ModelSpec, load_model

__all__ = ["EvalModel", "NetworkCrop", "load_eval_model"]

#: the assembled model (:class:`gush3r.stream.model.Gush3rModel`)
EvalModel = Gush3rModel


def load_eval_model(model: str = "tiny", *, oracle: bool = False, body: str = "anny",
                    smplx: str | None = None, device: str = "cpu", seed: int = 0,
                    image_size: int | None = None, pretrained: bool = True,
                    decoders: str | None = None, precision: str = "fp32") -> Gush3rModel:
    """:func:`gush3r.stream.model.load_model` under its earlier name and arguments
    (``model`` is :attr:`ModelSpec.prior`, ``body`` :attr:`ModelSpec.body_model_name`)."""
    return load_model(ModelSpec(prior=model, oracle=oracle, body_model_name=body, smplx=smplx,
                                device=device, seed=seed, image_size=image_size,
                                pretrained=pretrained, decoders=decoders,
                                precision=precision))

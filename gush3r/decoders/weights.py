"""The decoders' weight files: both decoders in one safetensors file with their settings.

Layout: tensors ``scene.NAME`` and ``human.NAME`` (the two state dicts); metadata
``format = "gush3r-decoders"``, ``version``, ``scene_config`` / ``human_config`` (the
configs as JSON), ``needs`` (what of a prior's outputs they read, :func:`decoder_needs`:
JSON), ``reconstructor`` (the :class:`~gush3r.stream.ReconstructorConfig` fields
the decoders were trained with, JSON) and free-form ``info`` (JSON: prior, steps, ...).
:meth:`~gush3r.stream.StreamingReconstructor.from_pretrained` reads the shipped file.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import save

from gush3r.configs import config_from_dict, config_to_dict  # also named here, as before
from gush3r.decoders.human import HumanDecoderConfig, HumanGaussianDecoder
from gush3r.decoders.scene import SceneDecoderConfig, SceneGaussianDecoder
from gush3r.io.atomic import atomic_write_bytes

__all__ = ["DECODERS_FORMAT", "check_fits_prior", "config_from_dict", "config_to_dict",
           "decoder_needs", "load_decoders", "save_decoders", "shipped_decoders_path"]

#: what every Human3R-style prior outputs, which every decoder variant reads
PRIOR_OUTPUTS = ("image", "pts_self", "pts_world", "conf_self", "human_mask", "K", "c2w",
                 "bodies")


def decoder_needs(scene: SceneDecoderConfig, human: HumanDecoderConfig) -> dict:
    """What two decoders read of a prior: ``{"variant": "tokens" | "geometry" | "mixed",
    "outputs": [...], "tokens": {...} | None}``, ``tokens`` naming the widths they fit
    (``hook_layers``, ``patch_size``, ``image_tokens``, ``human_tokens``) when either
    reads the prior's tokens."""
    tokens: dict = {}
    if scene.needs_tokens:
        tokens["hook_layers"] = list(scene.token_dims)
        tokens["patch_size"] = scene.patch_size
    if human.tokens:
        tokens["image_tokens"] = human.token_dim
        tokens["human_tokens"] = human.human_dim
    variant = ("tokens" if scene.needs_tokens and human.tokens else
               "geometry" if not (scene.needs_tokens or human.tokens) else "mixed")
    return {"variant": variant, "outputs": list(PRIOR_OUTPUTS), "tokens": tokens or None}


def check_fits_prior(scene: SceneDecoderConfig, human: HumanDecoderConfig, prior_cfg,
                     where: str, prior_name: str = "this prior") -> None:
    """Refuse, naming ``where`` (the file) and both widths, decoders that read tokens of
    other widths than ``prior_cfg`` (a :class:`~gush3r.foundation.Human3RConfig`) gives."""
    want = decoder_needs(scene, human)["tokens"] or {}
    d = int(prior_cfg.dec_dim)
    have = {"hook_layers": [int(prior_cfg.enc_dim), d, d, d],
            "patch_size": int(prior_cfg.patch_size), "image_tokens": d, "human_tokens": d}
    bad = [f"{k} {want[k]} (the prior gives {have[k]})" for k in want if want[k] != have[k]]
    if bad:
        raise ValueError(f"{where}: these decoders read the prior's tokens and were trained "
                         f"on another prior's: they need {'; '.join(bad)} from "
                         f"{prior_name}. Use decoders trained on this prior, or the "
                         "prior-agnostic decoders (variant 'geometry'), which read no tokens")

DECODERS_FORMAT = "gush3r-decoders"
#: 2: the Human Gaussian Decoder's pixel branch (version-1 files are read without it)
DECODERS_VERSION = 2


def shipped_decoders_path(name: str) -> Path:
    """Where the package keeps the decoders trained for preset ``name``."""
    return Path(__file__).resolve().parent.parent / "weights" / f"gush3r-{name}.safetensors"


def save_decoders(scene: SceneGaussianDecoder, human: HumanGaussianDecoder,
                  path: str | os.PathLike, *, half: bool = True,
                  reconstructor: dict | None = None, info: dict | None = None) -> Path:
    """Write both decoders to ``path`` (atomically; float16 with ``half``)."""
    dt = torch.float16 if half else torch.float32
    tensors = {}
    for prefix, m in (("scene.", scene), ("human.", human)):
        for k, v in m.state_dict().items():
            v = v.detach().cpu()
            tensors[prefix + k] = (v.to(dt) if v.is_floating_point() else v).contiguous()
    meta = {"format": DECODERS_FORMAT, "version": str(DECODERS_VERSION),
            "scene_config": json.dumps(config_to_dict(scene.cfg)),
            "human_config": json.dumps(config_to_dict(human.cfg)),
            "needs": json.dumps(decoder_needs(scene.cfg, human.cfg)),
            "reconstructor": json.dumps(reconstructor or {}),
            "info": json.dumps(info or {})}
    out = Path(path)
    atomic_write_bytes(out, [save(tensors, metadata=meta)])
    return out


def load_decoders(path: str | os.PathLike, device: str | torch.device = "cpu"
                  ) -> tuple[SceneGaussianDecoder, HumanGaussianDecoder, dict]:
    """Both decoders of a file written by :func:`save_decoders` (float32, eval mode), and
    its metadata ``{"reconstructor": dict, "info": dict, "needs": dict}`` (``needs``
    derived from the decoders' settings, :func:`decoder_needs`, so files written before it
    was recorded have it too); errors name the file."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{p}: no such decoder weights file")
    try:
        with safe_open(str(p), framework="pt") as f:
            meta = f.metadata() or {}
            tensors = {k: f.get_tensor(k) for k in f.keys()}
    except (SafetensorError, OSError) as exc:
        raise ValueError(f"{p}: not a readable safetensors file ({exc})") from None
    if meta.get("format") != DECODERS_FORMAT:
        raise ValueError(f"{p}: not a gush3r decoders file (format {meta.get('format')!r})")
    if int(meta.get("version", 0)) > DECODERS_VERSION:
        raise ValueError(f"{p}: version {meta.get('version')}, written by a newer gush3r")
    try:
        scfg = config_from_dict(SceneDecoderConfig, json.loads(meta["scene_config"]),
                                where=f"{p} (scene_config)")
        hjson = json.loads(meta["human_config"])
        if int(meta.get("version", 0)) < 2:
            hjson.setdefault("pixels", False)  # written before the pixel branch
        hcfg = config_from_dict(HumanDecoderConfig, hjson, where=f"{p} (human_config)")
    except (KeyError, json.JSONDecodeError, TypeError) as exc:
        raise ValueError(f"{p}: unreadable decoder settings ({exc})") from None
    scene, human = SceneGaussianDecoder(scfg), HumanGaussianDecoder(hcfg)
    for prefix, m in (("scene.", scene), ("human.", human)):
        sd = {k[len(prefix):]: v.float() if v.is_floating_point() else v
              for k, v in tensors.items() if k.startswith(prefix)}
        try:
            m.load_state_dict(sd)
        except RuntimeError as exc:
            raise ValueError(f"{p}: the {prefix[:-1]} decoder's weights do not fit its "
                             f"settings ({str(exc).splitlines()[0]})") from None
    info = {"reconstructor": json.loads(meta.get("reconstructor") or "{}"),
            "info": json.loads(meta.get("info") or "{}"),
            "needs": decoder_needs(scfg, hcfg)}
    return scene.to(device).eval(), human.to(device).eval(), info

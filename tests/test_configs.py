"""gush3r.configs: the one dict <-> dataclass converter, and every config of the package through
it (and through the names each kept: ``Human3RConfig.to_dict``, ``SequenceMeta.from_dict`` ...)."""

from __future__ import annotations

import dataclasses
import json
import types
import typing
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import pytest
from torch import Tensor

from gush3r.app.reconstruct_settings import ReconstructConfig
from gush3r.configs import config_from_dict, config_to_dict
from gush3r.data.sequence_schema import SequenceMeta
from gush3r.decoders.adapter import GaussianRanges
from gush3r.decoders.human import HumanDecoderConfig
from gush3r.decoders.scene import SceneDecoderConfig
from gush3r.eval.colmap import ColmapConfig
from gush3r.eval.nvs import NVSConfig
from gush3r.eval.real import RealConfig
from gush3r.foundation.config import BodyHeadLayout, Human3RConfig
from gush3r.foundation.human3r import StreamConfig
from gush3r.render.settings import RasterConfig
from gush3r.stream.config import ReconstructorConfig, reconstructor_config_from_dict
from gush3r.stream.model import ModelSpec
from gush3r.stream.refine import RefineConfig
from gush3r.stream.scene_map import SceneMapConfig
from gush3r.stream.tracking import TrackerConfig
from gush3r.train import config as train_config
from gush3r.train.config import TrainConfig
from gush3r.train.decoder_task import DecoderTaskConfig
from gush3r.train.prior_task import PriorTaskConfig
from gush3r.typing import Float

_WORDS = ("bf16", "fp32", "smplx", "anny", "human", "scene", "vgg", "alex", "672S", "gt",
          "first", "mean", "/tmp/x.npz", "val", "test")


def _proposals(typ: Any, value: Any, rng: np.random.Generator) -> list[Any]:
    """Values other than ``value`` of the annotation ``typ``, likeliest accepted first."""
    origin = typing.get_origin(typ)
    if origin in (typing.Union, types.UnionType):
        out = []
        for a in typing.get_args(typ):
            if a is not type(None):
                seed = value if value is not None else {int: 0, float: 0.0, str: ""}.get(a)
                out += _proposals(a, seed, rng) if seed is not None or dataclasses.is_dataclass(
                    a) else []
        return out
    if origin is Literal:
        return [v for v in typing.get_args(typ) if v != value]
    if isinstance(typ, type) and dataclasses.is_dataclass(typ):
        return [_vary(value if value is not None else typ(), rng)]
    if typ is bool:
        return [not value]
    if typ is int:
        return [value + int(rng.integers(1, 4)), max(value - int(rng.integers(1, 4)), 0),
                int(rng.integers(1, 9))]
    if typ is float:
        u = float(rng.uniform(0.05, 0.45))
        return [value * (1 + u) if value else u, value * (1 - u), u]
    if typ is str:
        return [w for w in _WORDS if w != value]
    if origin is tuple:
        args = typing.get_args(typ)
        if len(args) == 2 and args[1] is Ellipsis:
            if not value and args[0] in (int, float):  # an empty variadic tuple: two items
                return [tuple(args[0](int(rng.integers(1, 9))) for _ in range(2))]
            args = (args[0],) * len(value)
        if typing.get_origin(args[0]) is None and args[0] in (int, float):
            scaled = tuple(a(v * 2) if v else a(1) for a, v in zip(args, value, strict=True))
            steps = tuple(v + (int(rng.integers(1, 4)) if a is int else float(rng.uniform(0, .1)))
                          for a, v in zip(args, value, strict=True))
            shrunk = tuple(a(v * float(rng.uniform(0.5, 0.95))) if a is float else v + 1
                           for a, v in zip(args, value, strict=True))
            return [scaled, steps, shrunk]
    if origin is list:
        return [[3, 7]]
    if origin is dict:
        return [{"generator": "test", "levels": [1, 2], "nested": {"a": 0.5, "b": None}}]
    return []


def _vary(cfg: Any, rng: np.random.Generator) -> Any:
    """``cfg`` with as many fields as its checks allow changed to seeded random values."""
    hints = typing.get_type_hints(type(cfg))
    for f in dataclasses.fields(cfg):
        for candidate in _proposals(hints[f.name], getattr(cfg, f.name), rng):
            try:
                cfg = dataclasses.replace(cfg, **{f.name: candidate})
                break
            except (ValueError, TypeError):
                continue
    return cfg


def _required(cls: type) -> dict[str, Any]:
    return {SceneDecoderConfig: {"token_dims": (32, 32, 32, 32)},
            HumanDecoderConfig: {"token_dim": 32, "human_dim": 16},
            SequenceMeta: {"num_frames": 5, "width": 64, "height": 48}}.get(cls, {})


#: every settings dataclass the package saves or reads as JSON
CONFIGS = [BodyHeadLayout, ColmapConfig, DecoderTaskConfig, GaussianRanges, HumanDecoderConfig,
           Human3RConfig, ModelSpec, NVSConfig, PriorTaskConfig, RasterConfig, RealConfig,
           ReconstructConfig, RefineConfig, ReconstructorConfig, SceneDecoderConfig,
           SceneMapConfig, SequenceMeta, StreamConfig, TrackerConfig, TrainConfig]


@pytest.mark.parametrize("cls", CONFIGS, ids=lambda c: c.__name__)
def test_every_config_round_trips_through_json_with_changed_values(cls):
    rng = np.random.default_rng(sum(map(ord, cls.__name__)))
    default = cls(**_required(cls))
    cfg = _vary(default, rng)
    changed = [f.name for f in dataclasses.fields(cfg)
               if getattr(cfg, f.name) != getattr(default, f.name)]
    assert len(changed) >= max(1, len(dataclasses.fields(cfg)) // 2), changed
    d = config_to_dict(cfg)
    # the form the old converters saved (dataclasses.asdict, then JSON)
    assert d == json.loads(json.dumps(dataclasses.asdict(cfg)))
    back = config_from_dict(cls, json.loads(json.dumps(d)))
    assert back == cfg and type(back) is cls
    assert config_from_dict(cls, d, where="x.json") == cfg


def test_each_config_keeps_its_own_names_for_the_converter():
    rng = np.random.default_rng(7)
    h = _vary(Human3RConfig(), rng)
    assert h.body != BodyHeadLayout() and h.img_size != (512, 512)
    assert Human3RConfig.from_dict(json.loads(json.dumps(h.to_dict()))) == h
    r = _vary(ReconstructorConfig(), rng)
    assert r.tracker != TrackerConfig()
    assert reconstructor_config_from_dict(json.loads(json.dumps(config_to_dict(r)))) == r
    s = _vary(ReconstructConfig(), rng)
    assert ReconstructConfig.from_dict(json.loads(json.dumps(dataclasses.asdict(s)))) == s
    m = _vary(SequenceMeta(5, 64, 48), rng)
    text = json.loads(json.dumps(m.to_dict()))
    assert list(text)[:2] == ["format", "version"]
    assert SequenceMeta.from_dict(text) == m


def test_nested_dataclasses_and_tuples_are_rebuilt_from_the_annotations():
    d = {"token_dims": [96, 64, 64, 64], "cnn_dims": [8, 16, 24],
         "ranges": {"scale_min": 0.3, "scale_max": 2.5}}
    cfg = config_from_dict(SceneDecoderConfig, d)
    assert cfg.token_dims == (96, 64, 64, 64) and cfg.cnn_dims == (8, 16, 24)
    assert cfg.ranges == GaussianRanges(scale_min=0.3, scale_max=2.5)
    assert cfg.dpt_layer_dims == SceneDecoderConfig.__dataclass_fields__["dpt_layer_dims"].default
    out = config_to_dict(cfg)
    assert out["ranges"] == dataclasses.asdict(cfg.ranges) and out["cnn_dims"] == [8, 16, 24]


@dataclass(frozen=True)
class _Inner:
    a: int = 1
    b: tuple[float, float] = (0.5, 1.5)


@dataclass(frozen=True)
class _Outer:
    name: str
    inner: _Inner = field(default_factory=_Inner)
    maybe: _Inner | None = None
    pairs: tuple[tuple[int, int], ...] = ()
    inners: list[_Inner] = field(default_factory=list)
    table: dict[str, _Inner] = field(default_factory=dict)
    points: Float[Tensor, "N 3"] | None = None
    anything: Any = None


def test_optional_nested_lists_and_dicts_of_dataclasses():
    cfg = _Outer("o", _Inner(3, (1.0, 2.0)), _Inner(4), ((1, 2), (3, 4)),
                 [_Inner(5), _Inner(6, (0.0, 0.25))], {"k": _Inner(7)}, anything=[1, 2])
    d = json.loads(json.dumps(config_to_dict(cfg)))
    assert d["maybe"] == {"a": 4, "b": [0.5, 1.5]} and d["pairs"] == [[1, 2], [3, 4]]
    back = config_from_dict(_Outer, d)
    assert back == cfg
    assert back.anything == [1, 2]  # Any: left as read
    assert config_from_dict(_Outer, {"name": "o", "maybe": None}).maybe is None


def test_unknown_keys_are_refused_naming_them_and_the_file():
    with pytest.raises(ValueError, match=r"run/manifest\.json: unknown TrackerConfig fields: "
                                         r"\['gate_colour', 'zzz'\]"):
        config_from_dict(TrackerConfig, {"zzz": 1, "max_missing": 3, "gate_colour": 2.0},
                         where="run/manifest.json")
    with pytest.raises(ValueError, match=r"a\.json: tracker: unknown TrackerConfig fields: "
                                         r"\['nope'\]"):
        config_from_dict(ReconstructorConfig, {"tracker": {"nope": 1}}, where="a.json")
    with pytest.raises(ValueError, match="unknown ReconstructorConfig fields: .'voxel'."):
        reconstructor_config_from_dict({"voxel": 0.1})
    with pytest.raises(ValueError, match="unknown Human3RConfig fields"):
        Human3RConfig.from_dict({"nope": 1})
    # strict=False ignores them, nested ones too
    cfg = config_from_dict(ReconstructorConfig, {"voxel": 0.1, "tracker": {"nope": 1,
                                                                           "max_missing": 9}},
                           strict=False)
    assert cfg == ReconstructorConfig(tracker=TrackerConfig(max_missing=9))


def test_missing_keys_take_their_defaults_and_missing_required_ones_are_named():
    assert config_from_dict(ReconstructorConfig, {}) == ReconstructorConfig()
    assert config_from_dict(ReconstructorConfig, {"tracker": {"max_missing": 5}}) == (
        ReconstructorConfig(tracker=TrackerConfig(max_missing=5)))
    @dataclasses.dataclass(frozen=True)
    class Needs:
        width: int
        depth: int = 2

    with pytest.raises(ValueError, match=r"h\.json: missing Needs fields: \['width'\]"):
        config_from_dict(Needs, {"depth": 8}, where="h.json")
    # a token decoder's settings without one of its widths: the class names it
    with pytest.raises(ValueError, match="needs token_dim and human_dim"):
        config_from_dict(HumanDecoderConfig, {"token_dim": 8}, where="h.json")
    with pytest.raises(ValueError, match="needs a JSON object"):
        config_from_dict(TrackerConfig, [1, 2])
    with pytest.raises(TypeError, match="not a dataclass instance"):
        config_to_dict(TrackerConfig)


def test_values_are_checked_by_the_class_itself():
    with pytest.raises(ValueError, match="retire_after"):
        config_from_dict(ReconstructorConfig, {"retire_after": -1})


def test_the_train_config_records_and_reads_the_task_by_name():
    rng = np.random.default_rng(3)
    task = _vary(DecoderTaskConfig(), rng)
    cfg = _vary(TrainConfig(task=task), rng)
    assert cfg.task == task and cfg.betas != (0.9, 0.999)
    d = train_config.config_to_dict(cfg)
    assert d["task"]["__class__"] == "gush3r.train.decoder_task.DecoderTaskConfig"
    assert {k: v for k, v in d["task"].items() if k != "__class__"} == config_to_dict(task)
    assert isinstance(d["betas"], list)
    back = train_config.config_from_dict(json.loads(json.dumps(d)), DecoderTaskConfig)
    assert back == cfg
    with pytest.raises(ValueError, match="give task_type"):
        train_config.config_from_dict(d)
    with pytest.raises(ValueError, match="config_from_dict: unknown TrainConfig fields: "
                                         r"\['stepz'\]"):
        train_config.config_from_dict({"stepz": 3})


def test_files_written_before_the_converter_read_the_same():
    # a training checkpoint's config.json as gush3r wrote it before (task marker first)
    old_train = json.loads(
        '{"steps": 40, "batch_size": 1, "lr": 0.0003, "weight_decay": 0.0001, '
        '"betas": [0.9, 0.95], "decay_exclusions": true, "warmup_steps": 4, '
        '"min_lr_ratio": 0.1, "grad_clip": 1.0, "seed": 2, "precision": "fp32", '
        '"log_every": 5, "val_every": 0, "checkpoint_every": 20, "num_workers": 0, '
        '"task": {"__class__": "gush3r.train.prior_task.PriorTaskConfig", "preset": "tiny", '
        '"init": null, "clip_min": 3, "clip_max": 5}}')
    cfg = train_config.config_from_dict(old_train, PriorTaskConfig)
    assert cfg == TrainConfig(steps=40, batch_size=1, lr=3e-4, betas=(0.9, 0.95),
                              warmup_steps=4, seed=2, log_every=5, checkpoint_every=20,
                              task=PriorTaskConfig(clip_min=3, clip_max=5))
    # a meta.json (format and version are the file's, not the dataclass's; unknown keys
    # ignored, as before)
    meta = SequenceMeta.from_dict({"format": "gush3r-sequence", "version": 1, "num_frames": 3,
                                   "width": 8, "height": 6, "person_ids": [4, 2],
                                   "later_key": 1, "extra": {"a": [1, 2]}})
    assert meta == SequenceMeta(3, 8, 6, person_ids=[4, 2], extra={"a": [1, 2]})
    with pytest.raises(ValueError, match=r"m\.json: missing keys \['height'\]"):
        SequenceMeta.from_dict({"format": "gush3r-sequence", "version": 1, "num_frames": 3,
                                "width": 8}, where="m.json")
    with pytest.raises(ValueError, match=r"m\.json: SequenceMeta\.fps must be positive"):
        SequenceMeta.from_dict({"format": "gush3r-sequence", "version": 1, "num_frames": 3,
                                "width": 8, "height": 6, "fps": -1}, where="m.json")
    # a summary's settings, from a gush3r that had a setting this one does not
    assert ReconstructConfig.from_dict({"size": 128, "retired_option": True}) == (
        ReconstructConfig(size=128))


def test_the_shipped_weights_read_as_before():
    from gush3r.decoders.weights import load_decoders, shipped_decoders_path

    scene, human, meta = load_decoders(shipped_decoders_path("tiny"))
    assert isinstance(scene.cfg.token_dims, tuple) and isinstance(scene.cfg.ranges,
                                                                  GaussianRanges)
    assert isinstance(human.cfg.ranges, GaussianRanges)
    assert reconstructor_config_from_dict(meta["reconstructor"]).conf_threshold == (
        meta["reconstructor"].get("conf_threshold", ReconstructorConfig().conf_threshold))


def test_reconstruct_settings_is_the_old_name_of_reconstruct_config():
    import importlib

    # gush3r.app.reconstruct is the function there; the module is the one of that name
    for module in map(importlib.import_module, ("gush3r.app", "gush3r.app.reconstruct")):
        assert module.ReconstructSettings is ReconstructConfig
        assert {"ReconstructConfig", "ReconstructSettings"} <= set(module.__all__)

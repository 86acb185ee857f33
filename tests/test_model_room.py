"""The model room (gush3r.stream.model), the pure per-frame decode (gush3r.stream.decode) and
the network crop (gush3r.foundation.preprocess.NetworkCrop): one way to assemble a model, one
decode that training holds as a submodule, one description of how a frame becomes the
network image."""

from __future__ import annotations

import pytest
import torch

from gush3r.camera import Camera
from gush3r.foundation.preprocess import NetworkCrop, prepare_frame
from gush3r.stream.model import DECODERS_FRESH, ModelSpec, load_model


def _state(module) -> dict[str, torch.Tensor]:
    return {k: v.clone() for k, v in module.state_dict().items()}


# ------------------------------------------------------------------------- NetworkCrop


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_network_crop_maps_intrinsics_as_it_maps_pixels(seed):
    """A world point projected with the source intrinsics then mapped into the network's
    pixels lands where the network intrinsics project it."""
    g = torch.Generator().manual_seed(seed)
    H0, W0 = 300 + int(torch.randint(0, 200, (1,), generator=g)), 400
    crop = NetworkCrop((H0, W0), (H0 // 2, W0 // 2), (int(torch.randint(0, 9, (1,),
                       generator=g)), 3), (H0 // 2 - 16, W0 // 2 - 32))
    f = 300 + 200 * torch.rand(2, generator=g, dtype=torch.float64)
    K = torch.tensor([[f[0], 0.0, W0 / 2 + 7], [0.0, f[1], H0 / 2 - 5], [0.0, 0.0, 1.0]],
                     dtype=torch.float64)
    c2w = torch.eye(4, dtype=torch.float64)
    pts = torch.randn(50, 3, generator=g, dtype=torch.float64) + torch.tensor([0, 0, 5.0],
                                                                                dtype=torch.float64)
    uv_src, _ = Camera(K, c2w, W0, H0).project(pts)
    H, W = crop.size
    uv_net, _ = Camera(crop.intrinsics(K), c2w, W, H).project(pts)
    torch.testing.assert_close(crop.map_pixels(uv_src), uv_net, rtol=0, atol=1e-9)


def test_network_crop_forms():
    crop = NetworkCrop.centred((101, 130), (96, 128))
    assert crop.crop_box == (1, 2) and crop.resized_size == (101, 130)
    assert crop.to_json() == {"source_size": [130, 101], "resized_size": [130, 101],
                              "crop_box": [1, 2]}
    m = torch.arange(101 * 130).reshape(101, 130)
    assert torch.equal(crop.apply(m), m[2:98, 1:129])
    with pytest.raises(ValueError, match=r"map of \(10, 10\), expected \(101, 130\)"):
        crop.apply(torch.zeros(10, 10))


def test_prepared_frame_crop_is_its_fields():
    g = torch.Generator().manual_seed(5)
    prep = prepare_frame(torch.rand(75, 133, 3, generator=g), size=96, mhmr_res=64)
    c = prep.crop
    assert (c.source_size, c.resized_size, c.crop_box, c.size) == (
        prep.source_size, prep.resized_size, prep.crop_box, prep.size)
    assert c.size == tuple(prep.img.shape[-2:])


# ------------------------------------------------------------------------- load_model


def test_load_model_spec_errors_come_before_any_building(tmp_path):
    with pytest.raises(ValueError, match="precision"):
        ModelSpec(precision="fp8")
    with pytest.raises(ValueError, match="body must be one of"):
        ModelSpec(body_model_name="smpl")
    with pytest.raises(ValueError, match="no shipped decoders for '672S'"):
        load_model(prior="672S", decoders="shipped")  # a large preset: never built
    with pytest.raises(FileNotFoundError, match="nope.safetensors"):
        load_model(prior="672S", decoders=str(tmp_path / "nope.safetensors"))
    with pytest.raises(FileNotFoundError, match="neither a preset"):
        load_model(prior=str(tmp_path / "missing.pth"), decoders=DECODERS_FRESH)


def test_fresh_decoders_depend_on_the_seed_only(body):
    a = load_model(decoders=DECODERS_FRESH, seed=3, image_size=64, body_model=body)
    b = load_model(decoders=DECODERS_FRESH, seed=3, image_size=64, pretrained=False,
                   body_model=body)
    c = load_model(decoders=DECODERS_FRESH, seed=4, image_size=64, body_model=body)
    sa, sb, sc = _state(a.scene_decoder), _state(b.scene_decoder), _state(c.scene_decoder)
    assert all(torch.equal(sa[k], sb[k]) for k in sa)  # trained or random prior: same
    assert any(not torch.equal(sa[k], sc[k]) for k in sa)
    assert a.name == "gush3r tiny (trained), random decoders"
    assert b.name == "gush3r tiny (random weights), random decoders"
    # the prior is frozen, float32, in eval mode
    assert not any(p.requires_grad for p in a.prior.parameters())
    assert not a.prior.training and next(a.prior.parameters()).dtype == torch.float32


def test_load_model_overrides_and_oracle(body):
    m = load_model(decoders=DECODERS_FRESH, image_size=64, oracle=True, conf_threshold=1.25,
                   memory=False, body_model=body)
    assert m.oracle and m.name.endswith("+ GT prior")
    assert m.config.conf_threshold == 1.25
    assert m.human_decoder.cfg.memory is False and m.human_decoder.cfg.cross_attention


# ------------------------------------------------------------------------- FrameDecoder


@pytest.fixture(scope="module")
def model(body):
    return load_model(decoders=DECODERS_FRESH, seed=0, image_size=64, body_model=body)


def _prior_frame(model, seed: int):
    g = torch.Generator().manual_seed(seed)
    frame = torch.rand(48, 64, 3, generator=g)
    pf, _ = model.prior.step(frame, model.prior.init_state())
    return pf


def test_frame_decoder_is_pure_and_differentiable(model):
    from gush3r.stream.decode import prior_camera

    dec = model.frame_decoder()
    pf = _prior_frame(model, 1)
    a, b = dec(pf), dec(pf)
    torch.testing.assert_close(a.pixels.means, b.pixels.means, rtol=0, atol=0)
    assert torch.equal(a.keep, b.keep)
    cam = prior_camera(pf)
    assert a.camera.K.dtype == torch.float64
    torch.testing.assert_close(a.camera.c2w, cam.c2w, rtol=0, atol=0)
    # the decoders' parameters get gradients through the decode
    with torch.enable_grad():
        for p in dec.scene_decoder.parameters():
            p.requires_grad_(True)
        d = dec(pf, humans=False)
        (d.pixels.opacities.sum() + d.pixels.sh.sum()).backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0
               for p in dec.scene_decoder.parameters())
    assert d.canonical == [] and d.body is None
    for p in dec.scene_decoder.parameters():
        p.grad = None


def test_the_stream_decodes_with_its_frame_decoder(model):
    from gush3r.stream import StreamingReconstructor

    rec = StreamingReconstructor.from_model(model)
    pf = _prior_frame(model, 2)
    d1, d2 = rec.decode_frame(pf), model.frame_decoder()(pf)
    torch.testing.assert_close(d1.pixels.sh, d2.pixels.sh, rtol=0, atol=0)
    assert rec.config is rec.decoder.config and rec.body_model is rec.decoder.body_model
    assert rec.scene_decoder is model.scene_decoder
    with pytest.raises(ValueError, match="prior-only model has no decoders"):
        StreamingReconstructor.from_model(type(model)(model.prior, None, None,
                                                      model.body_model))


def test_decoder_task_checkpoint_holds_the_decoders_under_their_old_keys(model):
    from gush3r.train.decoder_task import DecoderTask, DecoderTaskConfig

    task = DecoderTask(model, DecoderTaskConfig(decoder="scene"))
    sd = task.state_dict()
    orig = {k: v.clone() for k, v in sd.items()}
    assert sd and all(k.startswith(("scene_decoder.", "human_decoder.")) for k in sd)
    assert set(sd) == ({f"scene_decoder.{k}" for k in model.scene_decoder.state_dict()}
                       | {f"human_decoder.{k}" for k in model.human_decoder.state_dict()})
    # the frozen parts are submodules (they move with the task) but not saved
    assert task.prior is model.prior and task.decoder.scene_decoder is model.scene_decoder
    # a change each key sees alike (some decoder weights are tied: one tensor, two keys)
    changed = {k: v + 0.5 if v.is_floating_point() else v.clone() for k, v in orig.items()}
    task.load_state_dict(changed)  # strict: no prior, LPIPS or body keys expected
    after = task.state_dict()
    assert all(torch.equal(after[k], changed[k]) for k in changed)
    with pytest.raises(RuntimeError, match="Missing key"):
        task.load_state_dict({k: v for k, v in changed.items()
                              if not k.startswith("human_decoder.")})
    task.load_state_dict(orig)

"""bf16 precision: the networks run under bfloat16 autocast, what leaves them is float32, and
the shipped models' outputs stay within the documented tolerance of float32 (docs/
performance.md#precision: median relative depth change 0.4-0.9 %, same people and ids)."""

from __future__ import annotations

from dataclasses import dataclass, replace

import pytest
import torch

from gush3r.precision import autocast, check_precision, fast_bf16, to_float32


def test_check_precision_names_the_choices():
    assert check_precision("bf16") == "bf16"
    with pytest.raises(ValueError, match="fp32, bf16"):
        check_precision("fp16")


def test_to_float32_walks_dataclasses_and_containers():
    @dataclass
    class Inner:
        x: torch.Tensor
        n: int

    @dataclass
    class Outer:
        inner: Inner
        items: list
        table: dict
        keep: torch.Tensor

    g = torch.Generator().manual_seed(0)
    b = torch.randn(3, generator=g).bfloat16()
    out = to_float32(Outer(Inner(b, 4), [b, (b, 1)], {"a": b}, torch.arange(3)))
    assert out.inner.x.dtype == torch.float32 and out.inner.n == 4
    assert out.items[0].dtype == out.items[1][0].dtype == out.table["a"].dtype == torch.float32
    assert out.keep.dtype == torch.int64
    assert torch.equal(out.inner.x, b.float())
    d = torch.randn(2, dtype=torch.float64, generator=g)
    assert to_float32(d) is d  # float64 is kept


def test_autocast_runs_matmuls_in_bf16_only_when_asked():
    g = torch.Generator().manual_seed(1)
    a, b = torch.randn(8, 8, generator=g), torch.randn(8, 8, generator=g)
    with autocast("fp32", "cpu"):
        assert (a @ b).dtype == torch.float32
    with autocast("bf16", "cpu"):
        assert (a @ b).dtype == torch.bfloat16
    assert isinstance(fast_bf16("cpu"), bool)


def test_the_adapter_activates_bf16_raw_values_in_float32():
    from gush3r.decoders.adapter import GaussianAdapter, raw_channels

    ad = GaussianAdapter(1)
    g = torch.Generator().manual_seed(2)
    raw = torch.randn(50, raw_channels(1), generator=g)
    ref = ad(raw, 0.01)
    with autocast("bf16", "cpu"):
        out = ad(raw.bfloat16(), 0.01)
    for r, o in zip(ref, out, strict=True):
        assert o.dtype == torch.float32
        assert torch.allclose(o, r, rtol=0.02, atol=0.02)  # bf16 rounding of the inputs only


@pytest.fixture(scope="module")
def frames(demo_frames):
    from gush3r.data.video import open_frames

    return list(open_frames(demo_frames))


def test_the_shipped_stream_in_bf16_stays_close_to_fp32(frames):
    from gush3r.stream import StreamingReconstructor

    results = {}
    for p in ("fp32", "bf16"):
        rec = StreamingReconstructor.from_pretrained("tiny")
        rec.prior.stream = replace(rec.prior.stream, precision=p)
        rec.config = replace(rec.config, precision=p)
        torch.manual_seed(0)
        results[p] = []
        for f in frames:
            results[p].append(rec.step(f))
            assert results[p][-1].scene.num  # a frame's scene is read before the next frame
    for a, b in zip(results["fp32"], results["bf16"], strict=True):
        pa, pb = a.prior, b.prior
        assert pb.pts_world.dtype == pb.c2w.dtype == torch.float32
        za, zb = pa.pts_self[..., 2], pb.pts_self[..., 2]
        assert float(((za - zb).abs() / za.abs()).median()) < 0.02
        assert float((pa.c2w - pb.c2w)[0, :3, 3].norm()) < 0.02
        assert a.track_ids == b.track_ids  # the same people, with the same ids
        g = b.scene
        assert g.means.dtype == g.sh.dtype == g.opacities.dtype == torch.float32
    # the scenes render alike from the last input camera (their Gaussian counts differ by up
    # to ~10 %: tiny's confidences sit just above its threshold, 1.001-1.34 against 1.0, and
    # points move across voxel boundaries, so bf16's rounding changes what is kept and merged)
    from gush3r.eval.metrics import psnr
    from gush3r.render import rasterize

    a, b = results["fp32"][-1], results["bf16"][-1]
    with torch.no_grad():
        ra = rasterize(a.gaussians(), a.camera.to(dtype=torch.float32)).rgb
        rb = rasterize(b.gaussians(), a.camera.to(dtype=torch.float32)).rgb
    assert float(psnr(rb[None].clamp(0, 1), ra[None].clamp(0, 1))) > 25.0
    people = [g for r in results["bf16"] for g in r.humans.values()]
    assert people and all(g.sh.dtype == torch.float32 for g in people)


def test_bf16_warns_on_a_cpu_that_emulates_it(monkeypatch):
    """A CPU with neither AMX-BF16 nor AVX512-BF16 emulates bf16: asking for it warns,
    naming the CPU feature; a CPU with either does not."""
    import warnings

    from gush3r import precision
    from gush3r.precision import SlowPrecisionWarning, bf16_warning
    from gush3r.stream.model import ModelSpec, load_model

    monkeypatch.setattr(precision, "_cpu_flags", lambda: frozenset({"avx2", "fma"}))
    msg = bf16_warning("cpu")
    assert msg is not None and "AVX512-BF16" in msg and "AMX-BF16" in msg
    with pytest.warns(SlowPrecisionWarning, match="avx512_bf16"):
        load_model(ModelSpec(prior="tiny", pretrained=False, precision="bf16"))
    with warnings.catch_warnings():
        warnings.simplefilter("error", SlowPrecisionWarning)
        load_model(ModelSpec(prior="tiny", pretrained=False))  # fp32: no word
    for flags in ({"avx512_bf16"}, {"amx_bf16", "amx_tile"}):
        monkeypatch.setattr(precision, "_cpu_flags", lambda f=flags: frozenset(f))
        assert bf16_warning("cpu") is None

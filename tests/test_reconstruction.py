"""The reconstruction as a structure: the differentiable per-frame decode, files that are safe
(owned folders only, atomic, incremental, resumable), Y-down canonical PLYs, retirement of
unseen tracks, bounded memory over 2,000 frames, the state files and ``gush3r info DIR``."""

from __future__ import annotations

import json
from dataclasses import dataclass, replace

import pytest
import torch

from gush3r.decoders import (
    HumanDecoderConfig,
    HumanGaussianDecoder,
    SceneDecoderConfig,
    SceneGaussianDecoder,
)
from gush3r.foundation.prior import HumanPriors, Prior
from gush3r.io.state import load_state, save_state
from gush3r.render import rasterize
from gush3r.stream import (
    OraclePrior,
    Reconstruction,
    ReconstructorConfig,
    StreamingReconstructor,
)
from gush3r.stream.result_files import Y_DOWN
from gush3r.stream.tracking import TrackerConfig


@pytest.fixture(scope="module")
def tiny():
    from gush3r.foundation import Human3R, StreamConfig

    torch.manual_seed(0)
    return Human3R.from_preset("tiny", StreamConfig(image_size=96))


@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    pytest.importorskip("anny")
    from gush3r.body import AnnyBody
    from gush3r.data.sequence import Sequence
    from gush3r.data.synth import generate_sequence

    body = AnnyBody()
    path = generate_sequence(tmp_path_factory.mktemp("rec") / "s", num_frames=8, width=96,
                             height=64, seed=5, people=(2, 2), body=body, scene_kind="room")
    return Sequence(path), body


def _decoders(tiny, seed=0, **human):
    torch.manual_seed(seed)
    sd = SceneGaussianDecoder(SceneDecoderConfig.for_foundation(tiny.cfg))
    hd = HumanGaussianDecoder(HumanDecoderConfig.for_foundation(tiny.cfg, **human))
    return sd, hd


def _rec(tiny, synth, **kw):
    seq, body = synth
    sd, hd = _decoders(tiny)
    return StreamingReconstructor(OraclePrior(seq, tiny, body), sd, hd, body_model=body, **kw)


def test_priors_satisfy_the_protocol(tiny, synth):
    seq, body = synth
    assert isinstance(tiny, Prior) and isinstance(OraclePrior(seq, tiny, body), Prior)
    e = HumanPriors.empty(token_dim=8, dino_dim=4, num_joints=3, num_shape=2,
                          num_expression=0, like=torch.zeros(1, dtype=torch.float64),
                          num_vertices=5)
    assert len(e) == 0 and e.tokens.shape == (0, 8) and e.vertices.shape == (0, 5, 3)
    assert e.rotations.shape == (0, 3, 3, 3) and e.tokens.dtype == torch.float64


def test_gradients_reach_every_decoder_parameter_and_not_the_prior(tiny, synth):
    seq, body = synth
    rec = _rec(tiny, synth)
    prior = OraclePrior(seq, tiny, body)
    with torch.no_grad():
        pf, _ = prior.step(0, prior.init_state())
    tiny.zero_grad(set_to_none=True)
    d = rec.decode_frame(pf)  # memory None: the learned initial token
    assert len(d.humans) >= 1 and d.memory.requires_grad
    g = d.scene()
    people = d.posed_humans(body)
    from gush3r.gaussians import Gaussians

    out = rasterize(Gaussians.cat([g, *people]), d.camera.to(dtype=torch.float32),
                    sh_degree=rec.sh_degree)
    loss = out.rgb.square().mean() + out.depth.mean() + d.memory.square().sum()
    loss.backward()
    for dec in (rec.scene_decoder, rec.human_decoder):
        for name, p in dec.named_parameters():
            assert p.grad is not None and p.grad.abs().sum() > 0, name
    assert all(p.grad is None for p in tiny.parameters())
    # decode_frame stored nothing
    assert len(rec.reconstruction) == 0 and not rec.reconstruction.tracks


def _stream(rec, n):
    return [rec.step(i) for i in range(n)]


def test_saved_and_reloaded_reconstruction_renders_the_same(tiny, synth, tmp_path):
    rec = _rec(tiny, synth)
    res = _stream(rec, 6)
    live = [rec.render(res[t].camera, t).rgb for t in (2, 5)]
    saved = rec.save(tmp_path / "out")
    loaded = Reconstruction.load(saved, body_model=synth[1])
    assert len(loaded) == 6 and loaded.tracks == rec.reconstruction.tracks
    for t, img in zip((2, 5), live, strict=True):
        again = loaded.render(loaded.camera(t).to(dtype=torch.float32), t).rgb
        assert (again - img).abs().max() < 1e-6
    # the live result now reads saved frames back from its chunk: same again
    assert (rec.render(res[2].camera, 2).rgb - live[0]).abs().max() < 1e-6


def test_canonical_plys_are_y_down_and_posed_plys_only_on_request(tiny, synth, tmp_path):
    from gush3r.io.ply import load_ply

    rec = _rec(tiny, synth, posed_ply=True)
    _stream(rec, 3)
    out = rec.save(tmp_path / "r")
    body = synth[1]
    for tid in rec.reconstruction.tracks:
        ply = load_ply(out / "humans" / f"track_{tid}.ply")
        back = ply.transform(Y_DOWN)
        torch.testing.assert_close(back.means, rec.reconstruction.canonical(tid).means,
                                   atol=1e-5, rtol=0)
        head = body.joint_names.index("head")
        canon = body.canonical(body.rest_params(1).shape).joints[0]
        assert canon[head, 1] > canon[0, 1]  # the body model is Y-up ...
        top = ply.means[:, 1].argmin()  # ... the PLY Y-down: the head has the smallest y
        assert ply.means[top, 1] < ply.means[:, 1].mean() - 0.5
    posed = sorted(p.name for p in (out / "humans" / "posed").iterdir())
    assert len(posed) == sum(len(rec.reconstruction.frame(t).humans) for t in range(3))
    info = json.loads((out / "manifest.json").read_text())
    assert info["posed_ply"] and info["complete"] and info["frames"] == 3


def test_save_refuses_folders_it_does_not_own(tiny, synth, tmp_path):
    rec = _rec(tiny, synth)
    _stream(rec, 2)
    stranger = tmp_path / "mine"
    stranger.mkdir()
    (stranger / "thesis.tex").write_text("do not delete")
    with pytest.raises(FileExistsError, match="thesis.tex"):
        rec.save(stranger)
    assert sorted(p.name for p in stranger.iterdir()) == ["thesis.tex"]
    assert (stranger / "thesis.tex").read_text() == "do not delete"
    afile = tmp_path / "result"
    afile.write_text("a file")
    with pytest.raises(FileExistsError, match="existing file"):
        rec.save(afile)
    assert afile.read_text() == "a file" and not (tmp_path / "result.old").exists()
    with pytest.raises(FileExistsError, match="thesis.tex"):
        StreamingReconstructor(rec.prior, rec.scene_decoder, rec.human_decoder, out=stranger)
    # a previous result is replaced
    first = rec.save(tmp_path / "ok")
    rec.step(2)
    again = rec.save(tmp_path / "ok")
    assert first == again and json.loads((again / "manifest.json").read_text())["frames"] == 3
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".")) == []


def test_a_result_without_people_is_replaced_with_overwrite(tmp_path):
    """Its humans/ folder is empty: an empty folder holds no data and does not block
    --overwrite (a user's file beside it still does)."""
    out = tmp_path / "empty"
    Reconstruction(1).save(out)
    assert (out / "humans").is_dir() and not any((out / "humans").iterdir())
    with pytest.raises(FileExistsError, match="overwrite"):
        Reconstruction(1).save(out)
    Reconstruction(1).save(out, overwrite=True)
    (out / "humans" / "notes.txt").write_text("mine")
    with pytest.raises(FileExistsError, match="notes.txt"):
        Reconstruction(1).save(out, overwrite=True)
    assert (out / "humans" / "notes.txt").read_text() == "mine"


class _Crash(Exception):
    pass


def _frames_until(n_ok):
    for i in range(100):
        if i == n_ok:
            raise _Crash(f"corrupt frame {i}")
        yield i


def test_a_killed_stream_leaves_a_loadable_result_that_resumes(tiny, synth, tmp_path):
    seq, body = synth
    straight = _rec(tiny, synth)
    want = _stream(straight, 8)[-1]
    out = tmp_path / "run"
    rec = _rec(tiny, synth, out=out, save_every=3)
    with pytest.raises(_Crash):
        rec.run(_frames_until(5))
    part = Reconstruction.load(out, body_model=body)
    assert len(part) == 5 and not part.complete  # frames 0-4 (saved at the failure)
    assert len(part.scene_gaussians()) > 0
    sd, hd = rec.scene_decoder, rec.human_decoder
    again = StreamingReconstructor.resume(out, OraclePrior(seq, tiny, body), sd, hd,
                                          body_model=body, save_every=3)
    assert len(again.reconstruction) == 5
    # the appearance memories come back with their tracks
    assert rec.tracker.tracks and set(again.tracker.tracks) == set(rec.tracker.tracks)
    for tid, t in rec.tracker.tracks.items():
        assert t.appearance is not None and t.appearance[:, 0].max() > 0
        assert torch.equal(again.tracker.tracks[tid].appearance, t.appearance)
    again.run(range(8))
    done = Reconstruction.load(out, body_model=body)
    assert len(done) == 8 and done.complete
    got = done.scene_gaussians()
    assert got.num == want.scene.num
    torch.testing.assert_close(got.means, want.scene.means, atol=1e-6, rtol=0)
    torch.testing.assert_close(got.sh, want.scene.sh, atol=1e-6, rtol=0)
    for tid, g in done.humans_at(7).items():
        torch.testing.assert_close(g.means, want.humans[tid].means, atol=1e-5, rtol=0)
        torch.testing.assert_close(g.sh, want.humans[tid].sh, atol=1e-5, rtol=0)


def test_unseen_tracks_are_retired_and_read_back(tiny, synth, tmp_path):
    seq, body = synth
    rec = _rec(tiny, synth, out=tmp_path / "ret", save_every=2,
               config=ReconstructorConfig(retire_after=0,
                                          tracker=TrackerConfig(confirm_hits=1,
                                                                confirm_window=1)))
    _stream(rec, 2)
    r = rec.reconstruction
    canon = {t: r.canonical(t).means.clone() for t in r.tracks}
    assert r.nbytes() > 0
    # every track was seen at the last frame: retire_after=0 retires them right after the save
    assert not r._canonical and r.tracks
    for t, m in canon.items():
        torch.testing.assert_close(r.canonical(t).means, m)
        assert r.canonical(t) is r.canonical(t)  # read back once, then kept (a few tracks)
    rec.step(2)  # seen again: new canonical Gaussians from the decoder, in memory
    assert set(r._canonical) == {h.track_id for h in r.frame(2).humans}


def test_state_files_round_trip_and_refuse_foreign_classes(tmp_path):
    from gush3r.stream.tracking import Track, Tracker

    g = torch.Generator().manual_seed(1)
    tr = Tracker()
    tr.tracks[3] = Track(3, torch.randn(8, generator=g), 7, torch.randn(3, generator=g),
                         torch.eye(3), torch.randn(2, generator=g), prior_id=None)
    tr.next_id = 4
    state = {"tracker": tr, "pair": (1, 2.5), "none": None, "names": ["a", "b"]}
    save_state(tmp_path / "s", state)
    back = load_state(tmp_path / "s")
    assert back["pair"] == (1, 2.5) and back["none"] is None and back["names"] == ["a", "b"]
    t = back["tracker"]
    assert isinstance(t, Tracker) and t.next_id == 4 and set(t.tracks) == {3}
    assert torch.equal(t.tracks[3].memory, tr.tracks[3].memory) and t.config == tr.config
    doc = json.loads((tmp_path / "s.json").read_text())
    doc["tree"]["none"] = {"__dataclass__": "subprocess.Popen", "fields": {}}
    (tmp_path / "s.json").write_text(json.dumps(doc))
    with pytest.raises(ValueError, match="not a gush3r class"):
        load_state(tmp_path / "s")
    with pytest.raises(TypeError, match="state.x is a set"):
        save_state(tmp_path / "bad", {"x": {1, 2}})
    with pytest.raises(FileNotFoundError, match="nothing.json"):
        load_state(tmp_path / "nothing")


def test_gush3r_info_describes_a_reconstruction(tiny, synth, tmp_path, capsys):
    from gush3r.cli import main

    rec = _rec(tiny, synth)
    _stream(rec, 2)
    out = rec.save(tmp_path / "r", complete=False)
    assert main(["info", str(out)]) == 0
    text = capsys.readouterr().out
    assert "gush3r reconstruction, 2 frames" in text and "incomplete" in text
    assert f"{len(rec.reconstruction.tracks)} tracks" in text


def _rss_mb() -> float:
    import os

    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


@dataclass(frozen=True)
class _LoopState:
    inner: object
    lap: int = 0


class _LoopingPrior(OraclePrior):
    """The oracle over a sequence played back and forth for ever: people leave (hidden for
    whole passes, their tracks unseen), come back (re-identified by their prior ids), and every
    fourth lap new people arrive (new ids)."""

    def init_state(self):
        return _LoopState(super().init_state())

    def step(self, t, state):
        n = len(self.sequence)
        lap, k = divmod(int(t), n)
        i = k if lap % 2 == 0 else n - 1 - k
        inner = replace(state.inner, frame=i)
        pf, inner = super().step(i, inner)
        h = pf.humans
        if len(h):
            keep = torch.ones(len(h), dtype=torch.bool)
            if lap % 3 == 1:
                keep[0] = False  # the person leaves for a lap
            idx = torch.nonzero(keep).flatten()
            h = replace(h, **{f: getattr(h, f)[idx] for f in (
                "track_ids", "scores", "head_uv", "head_patch", "tokens", "fused_tokens",
                "dino_tokens", "rotations", "pose6d", "shape", "expression", "transl",
                "vertices")}, body=h.body.select(idx))
            h = replace(h, track_ids=h.track_ids + 100 * (lap // 4))
            pf = replace(pf, humans=h, human_tokens=h.tokens[None])
        return pf, _LoopState(inner, lap)


def test_memory_is_flat_over_2000_frames(tiny, tmp_path):
    pytest.importorskip("anny")
    from gush3r.body import AnnyBody
    from gush3r.data.sequence import Sequence
    from gush3r.data.synth import generate_sequence

    body = AnnyBody()
    path = generate_sequence(tmp_path / "loop", num_frames=50, width=64, height=48, seed=12,
                             people=(1, 1), body=body, scene_kind="room", camera_kind="orbit")
    seq = Sequence(path)
    sd, hd = _decoders(tiny, dim=16, depth=1, heads=1, mlp_hidden=16)
    rec = StreamingReconstructor(
        _LoopingPrior(seq, tiny, body), sd, hd, body_model=body, out=tmp_path / "out",
        save_every=100, config=ReconstructorConfig(voxel_size=0.05, retire_after=20,
                                                   human_vertex_margin=0))
    rss, nbytes = {}, {}
    for t in range(2000):
        rec.step(t)
        if (t + 1) % 100 == 0:
            rss[t + 1], nbytes[t + 1] = _rss_mb(), rec.reconstruction.nbytes()
    r = Reconstruction.load(tmp_path / "out", body_model=body)
    assert len(r) == 2000 and len(r.tracks) >= 10  # people came and went
    assert set(r.humans_at(1999)) and r.frame(37).camera.width == 64
    warm = 500
    for t in range(warm + 100, 2001, 100):
        assert nbytes[t] <= 1.1 * nbytes[warm], (t, nbytes[t], nbytes[warm])
        assert rss[t] <= 1.1 * rss[warm], (t, rss[t], rss[warm])


def test_read_json_names_the_file(tmp_path):
    from gush3r.io.jsonfile import read_json

    good = tmp_path / "a.json"
    good.write_text('{"x": [1, 2]}')
    assert read_json(good) == {"x": [1, 2]}
    bad = tmp_path / "b.json"
    bad.write_bytes(b"{not json")
    with pytest.raises(ValueError, match="b.json: not valid JSON"):
        read_json(bad)
    with pytest.raises(ValueError, match="not a gush3r reconstruction manifest"):
        (tmp_path / "r").mkdir()
        (tmp_path / "r" / "manifest.json").write_text('{"format": "other"}')
        Reconstruction.load(tmp_path / "r")


def test_a_frame_that_fails_half_way_leaves_nothing_behind(tiny, synth, tmp_path, monkeypatch):
    """A failure inside a frame (out of memory in a decoder, Ctrl-C): the saved result, the
    tracker and the prior's state are those before the frame, and resuming gives the straight
    run's result."""
    seq, body = synth
    want = _stream(_rec(tiny, synth), 8)[-1]
    out = tmp_path / "mid"
    rec = _rec(tiny, synth, out=out, save_every=2)
    real = StreamingReconstructor.accumulate
    calls = {"n": 0}

    def flaky(self, prior, decoded, ids):
        calls["n"] += 1
        if calls["n"] == 6:  # frame 5: the scene map is merged, then the failure
            real(self, prior, decoded, ids)
            raise MemoryError("simulated out of memory")
        return real(self, prior, decoded, ids)

    monkeypatch.setattr(StreamingReconstructor, "accumulate", flaky)
    with pytest.raises(MemoryError):
        rec.run(range(8))
    monkeypatch.setattr(StreamingReconstructor, "accumulate", real)
    part = Reconstruction.load(out, body_model=body)
    assert len(part) == 5
    again = StreamingReconstructor.resume(out, OraclePrior(seq, tiny, body), rec.scene_decoder,
                                          rec.human_decoder, body_model=body)
    again.run(range(8))
    got = Reconstruction.load(out, body_model=body).scene_gaussians()
    assert got.num == want.scene.num
    torch.testing.assert_close(got.means, want.scene.means, atol=1e-6, rtol=0)


def test_loading_and_saving_again_keeps_what_resuming_needs(tiny, synth, tmp_path):
    seq, body = synth
    out = tmp_path / "k"
    rec = _rec(tiny, synth, out=out)
    with pytest.raises(_Crash):
        rec.run(_frames_until(4))
    Reconstruction.load(out, body_model=body).save(out, posed_ply=True)
    assert sorted(p.name for p in (out / "state").iterdir()) == [
        "prior.json", "prior.safetensors", "tracker.json", "tracker.safetensors"]
    again = StreamingReconstructor.resume(out, OraclePrior(seq, tiny, body), rec.scene_decoder,
                                          rec.human_decoder, body_model=body)
    assert len(again.reconstruction) == 4
    # a result without its state cannot be resumed, and says so
    for f in (out / "state").iterdir():
        f.unlink()
    with pytest.raises(ValueError, match="cannot resume"):
        StreamingReconstructor.resume(out, OraclePrior(seq, tiny, body), rec.scene_decoder,
                                      rec.human_decoder, body_model=body)


def test_a_copy_saved_elsewhere_does_not_take_over_the_stream(tiny, synth, tmp_path):
    import shutil

    rec = _rec(tiny, synth, out=tmp_path / "a", save_every=3)
    _stream(rec, 2)
    rec.save(tmp_path / "b")  # a snapshot
    _stream_from(rec, 2, 6)
    shutil.rmtree(tmp_path / "b")
    assert rec.reconstruction.folder == (tmp_path / "a").resolve()
    assert len(rec.reconstruction._frames) == 0  # saved at frame 6 into a and dropped
    assert len(Reconstruction.load(tmp_path / "a")) == 6


def _stream_from(rec, a, b):
    return [rec.step(i) for i in range(a, b)]


def test_symlinked_output_and_strangers_leftovers(tiny, synth, tmp_path):
    real = tmp_path / "scratch" / "run"
    real.mkdir(parents=True)
    link = tmp_path / "out"
    link.symlink_to(real, target_is_directory=True)
    rec = _rec(tiny, synth, out=link, save_every=1)
    _stream(rec, 2)
    assert (real / "manifest.json").is_file() and link.is_symlink()
    assert len(Reconstruction.load(link)) == 2
    # folders named like our leftovers but not ours are never touched
    theirs = tmp_path / ".res.old"
    theirs.mkdir()
    (theirs / "thesis.tex").write_text("mine")
    with pytest.raises(FileExistsError, match="not a gush3r result"):
        rec.save(tmp_path / "res")
    assert (theirs / "thesis.tex").read_text() == "mine" and not (tmp_path / "res").exists()
    blocker = tmp_path / ".res2.partial"
    blocker.mkdir()
    (blocker / "x").write_text("mine")
    with pytest.raises(FileExistsError, match="not a gush3r partial save"):
        rec.save(tmp_path / "res2")
    assert (blocker / "x").read_text() == "mine"


def test_manifest_chunks_are_checked(tiny, synth, tmp_path):
    rec = _rec(tiny, synth)
    _stream(rec, 2)
    out = rec.save(tmp_path / "m")
    mf = out / "manifest.json"
    doc = json.loads(mf.read_text())
    doc["chunks"][0][2] = "../../etc/passwd"
    mf.write_text(json.dumps(doc))
    with pytest.raises(ValueError, match="is not frames/000000-EEEEEE.npz"):
        Reconstruction.load(out)
    doc["chunks"][0][2] = "frames/000000-000002.npz"
    doc["frames"] = 3
    mf.write_text(json.dumps(doc))
    with pytest.raises(ValueError, match="chunks end at frame 2, but it says 3"):
        Reconstruction.load(out)


def test_state_files_store_shared_tensors_once_and_detect_torn_pairs(tmp_path):
    t = torch.arange(4.0)
    save_state(tmp_path / "s", {"a": t, "b": t, "view": t[:2]})
    back = load_state(tmp_path / "s")
    assert torch.equal(back["a"], t) and torch.equal(back["view"], t[:2])
    js = (tmp_path / "s.json").read_text()
    save_state(tmp_path / "s", {"a": t + 1})
    (tmp_path / "s.json").write_text(js)  # a crash between the two files
    with pytest.raises(ValueError, match="not written together"):
        load_state(tmp_path / "s")

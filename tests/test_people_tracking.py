"""Tracks that earn their place (gush3r.stream.tracking): tentative tracks confirmed in N of M
frames, dropped without trace otherwise, the human mask's support, re-identification through a
widened gate, old saved trackers, and the mask-support measure against a float64 reference."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from gush3r.stream.tracking import Observation, Tracker, TrackerConfig, mask_support


def _obs(x, support=1.0, shape=0.5, prior_id=None):
    return Observation(position=torch.tensor([x, 0.0, 3.0]), rotation=torch.eye(3),
                       shape=torch.full((6,), shape), prior_id=prior_id, support=support)


def _mem(k):
    return torch.randn(k, 4)


def test_a_track_is_confirmed_in_n_of_m_frames_and_has_no_id_before():
    tr = Tracker(TrackerConfig(use_prior_ids=False, confirm_hits=3, confirm_window=5))
    assert tr.assign(0, [_obs(0.0)], _mem) == [None]
    assert tr.assign(1, [], _mem) == []  # a miss inside the window is allowed
    assert tr.assign(2, [_obs(0.02)], _mem) == [None]
    assert not tr.tracks and tr.next_id == 0 and len(tr.tentative) == 1
    assert tr.assign(3, [_obs(0.04)], _mem) == [0]
    t = tr.tracks[0]
    assert (t.born, t.confirmed_at, t.hits) == (0, 3, 3) and not tr.tentative
    assert tr.assign(4, [_obs(0.05)], _mem) == [0]  # confirmed: at once from now on


def test_a_flicker_is_dropped_without_trace():
    tr = Tracker(TrackerConfig(use_prior_ids=False, confirm_hits=3, confirm_window=5))
    assert tr.assign(0, [_obs(0.0)], _mem) == [None]
    assert tr.assign(3, [_obs(0.0)], _mem) == [None]  # 2 hits; frame 4 is its last chance
    assert tr.assign(4, [], _mem) == []
    assert len(tr.tentative) == 1
    assert tr.assign(5, [], _mem) == []
    assert not tr.tentative and not tr.tracks and tr.next_id == 0 and tr.dropped == 1
    # a later detection there starts from nothing
    assert tr.assign(6, [_obs(0.0)], _mem) == [None]


def test_unsupported_detections_open_nothing_but_feed_confirmed_tracks():
    tr = Tracker(TrackerConfig(use_prior_ids=False, confirm_hits=2, confirm_window=3,
                               min_support=0.5))
    for f in range(5):  # the detector fires, the mask does not agree
        assert tr.assign(f, [_obs(2.0, support=0.2)], _mem) == [None]
    assert not tr.tentative and not tr.tracks
    assert tr.assign(5, [_obs(0.0, support=0.9)], _mem) == [None]
    assert tr.assign(6, [_obs(0.0, support=0.8)], _mem) == [0]
    # once confirmed, an occluded view (little mask under the body) keeps the identity
    assert tr.assign(7, [_obs(0.03, support=0.1)], _mem) == [0]


def test_confirmed_tracks_are_matched_first():
    tr = Tracker(TrackerConfig(use_prior_ids=False, confirm_hits=2, confirm_window=2))
    tr.assign(0, [_obs(0.0)], _mem)
    assert tr.assign(1, [_obs(0.0)], _mem) == [0]
    tr.assign(2, [_obs(0.0), _obs(0.5)], _mem)  # a tentative one beside the person
    # the person moves toward where the tentative track was: the confirmed one takes them
    ids = tr.assign(3, [_obs(0.3), _obs(0.55)], _mem)
    assert ids[0] == 0 and ids[1] == 1


def test_reidentification_through_the_widened_gate():
    cfg = TrackerConfig(use_prior_ids=False, confirm_hits=1, confirm_window=1,
                        gate_position=0.5, gate_growth=0.1, gate_position_max=1.2,
                        max_missing=30)
    tr = Tracker(cfg)
    assert tr.assign(0, [_obs(0.0)], _mem) == [0]
    memory = tr.tracks[0].memory.clone()
    # back after 8 unseen frames, 0.9 m away: beyond the gate of a live track (0.5), inside
    # the widened one (0.5 + 0.1 * 8 capped at 1.2)
    assert tr.assign(9, [_obs(0.9)], _mem) == [0]
    torch.testing.assert_close(tr.tracks[0].memory, memory)
    # a person 0.9 m from a track seen in the previous frame is somebody else
    assert tr.assign(10, [_obs(1.8)], _mem) == [1]
    assert tr._gate(1) == 0.5 and tr._gate(100) == 1.2


def test_prior_ids_confirm_and_keep_identities():
    tr = Tracker(TrackerConfig(use_prior_ids=True, confirm_hits=2, confirm_window=3))
    assert tr.assign(0, [_obs(0.0, prior_id=7)], _mem) == [None]
    assert tr.assign(1, [_obs(3.0, prior_id=7)], _mem) == [None]  # a different prior id...
    assert tr.assign(2, [_obs(0.0, prior_id=7)], _mem) == [0]
    assert tr.tracks[0].prior_id == 7
    assert tr.assign(3, [_obs(2.0, prior_id=7)], _mem) == [0]  # followed beyond the gates


def test_tentative_tracks_are_saved_and_an_earlier_state_loads(tmp_path):
    import json

    from gush3r.io.state import load_state, save_state

    tr = Tracker(TrackerConfig(use_prior_ids=False, confirm_hits=2, confirm_window=3))
    tr.assign(0, [_obs(0.0)], _mem)
    tr.assign(1, [_obs(0.0), _obs(2.0)], _mem)  # one confirmed, one tentative
    save_state(tmp_path / "t", tr)
    back = load_state(tmp_path / "t")
    assert set(back.tracks) == {0} and len(back.tentative) == 1
    assert back.tentative[0].hits == 1 and back.config == tr.config
    assert back.assign(2, [_obs(0.01), _obs(2.0)], _mem) == [0, 1]  # it goes on as it was
    # a tracker saved before tentative tracks existed: every track confirmed, none pending
    doc = json.loads((tmp_path / "t.json").read_text())
    for name in ("tentative", "dropped"):
        del doc["tree"]["fields"][name]
    for name in ("born", "confirmed_at", "hits"):
        del doc["tree"]["fields"]["tracks"]["__intdict__"][0][1]["fields"][name]
    for name in ("confirm_hits", "confirm_window", "min_support", "open_score",
                 "gate_growth", "gate_position_max"):
        del doc["tree"]["fields"]["config"]["fields"][name]
    (tmp_path / "t.json").write_text(json.dumps(doc))
    old = load_state(tmp_path / "t")
    assert old.tentative == [] and old.dropped == 0 and set(old.tracks) == {0}
    assert old.tracks[0].hits == 1 and old.config.confirm_hits == TrackerConfig().confirm_hits


def test_config_checks_name_the_field():
    with pytest.raises(ValueError, match="confirm_hits"):
        TrackerConfig(confirm_hits=4, confirm_window=3)
    with pytest.raises(ValueError, match="min_support"):
        TrackerConfig(min_support=1.5)
    with pytest.raises(ValueError, match="gate_position_max"):
        TrackerConfig(gate_position=1.0, gate_position_max=0.5)


def _support_reference(v, c2w, K, mask, thr=0.5):
    w2c = np.linalg.inv(c2w)
    out = []
    H, W = mask.shape
    for body in v:
        on = n = 0
        for p in body:
            c = w2c[:3, :3] @ p + w2c[:3, 3]
            if c[2] <= 1e-6:
                continue
            u = K[0, 0] * c[0] / c[2] + K[0, 2]
            r = K[1, 1] * c[1] / c[2] + K[1, 2]
            col, row = math.floor(u), math.floor(r)
            if not (0 <= col < W and 0 <= row < H):
                continue
            n += 1
            if mask[row, col] > thr:
                on += 1
        out.append(on / n if n else 0.0)
    return np.array(out)


def test_mask_support_against_float64_reference():
    g = torch.Generator().manual_seed(11)
    H, W = 40, 56
    K = torch.tensor([[50.0, 0, 28], [0, 50.0, 20], [0, 0, 1]], dtype=torch.float64)
    ang = 0.2
    c2w = torch.eye(4, dtype=torch.float64)
    c2w[:3, :3] = torch.tensor([[math.cos(ang), 0, math.sin(ang)], [0, 1, 0],
                                [-math.sin(ang), 0, math.cos(ang)]], dtype=torch.float64)
    c2w[:3, 3] = torch.tensor([0.3, -0.1, 0.2], dtype=torch.float64)
    centres = torch.tensor([[0.9, 0.0, 2.5], [-1.5, 0.3, 3.0], [0.5, 0.0, -4.0]],
                           dtype=torch.float64)
    verts = centres[:, None] + 0.4 * torch.randn(3, 200, 3, generator=g, dtype=torch.float64)
    mask = torch.rand(H, W, generator=g)
    mask[:, : W // 2] = 0.0  # half the image has no person
    got = mask_support(verts.float(), c2w, K, mask)
    want = _support_reference(verts.float().double().numpy(), c2w.numpy(), K.numpy(),
                              mask.double().numpy())
    np.testing.assert_allclose(got.numpy(), want, atol=1e-12)
    assert got.dtype == torch.float64 and got.shape == (3,)
    # a body wholly on the mask, and one where the mask is empty
    full = torch.ones(H, W)
    near = torch.tensor([[0.0, 0.0, 3.0]]) + 0.05 * torch.randn(1, 50, 3, generator=g)
    assert float(mask_support(near, torch.eye(4), K.float(), full)[0]) == 1.0
    assert float(mask_support(near, torch.eye(4), K.float(), torch.zeros(H, W))[0]) == 0.0


def test_a_weak_detection_feeds_a_track_but_does_not_open_one():
    tr = Tracker(TrackerConfig(use_prior_ids=False, confirm_hits=2, confirm_window=3,
                               open_score=0.5))
    weak = _obs(0.0)
    weak.score = 0.35
    assert tr.assign(0, [weak], _mem) == [None] and not tr.tentative
    strong = _obs(0.0)
    strong.score = 0.7
    assert tr.assign(1, [strong], _mem) == [None] and len(tr.tentative) == 1
    assert tr.assign(2, [weak], _mem) == [0]  # the weak one confirms the open track
    with pytest.raises(ValueError, match="open_score"):
        TrackerConfig(open_score=2.0)


def test_body_boxes_against_projection():
    from gush3r.stream.tracking import body_boxes

    g = torch.Generator().manual_seed(5)
    K = torch.tensor([[100.0, 0, 64], [0, 100.0, 48], [0, 0, 1]], dtype=torch.float64)
    c2w = torch.eye(4, dtype=torch.float64)
    c2w[:3, 3] = torch.tensor([0.1, -0.2, 0.3], dtype=torch.float64)
    v = torch.tensor([0.0, 0.0, 4.0], dtype=torch.float64) + 0.3 * torch.randn(
        2, 50, 3, generator=g, dtype=torch.float64)
    v[1] += torch.tensor([0.0, 0.0, -20.0], dtype=torch.float64)  # wholly behind the camera
    b = body_boxes(v, c2w, K, (96, 128))
    cam = v[0] - c2w[:3, 3]
    uv = cam[:, :2] / cam[:, 2:] * 100 + torch.tensor([64.0, 48.0], dtype=torch.float64)
    want = torch.cat([uv.min(0).values, uv.max(0).values]).clamp(min=0)
    want[[0, 2]] = want[[0, 2]].clamp(max=128)
    want[[1, 3]] = want[[1, 3]].clamp(max=96)
    torch.testing.assert_close(b[0], want)
    assert float((b[1, 2:] - b[1, :2]).prod()) == 0.0


def test_duplicate_detections_of_one_person_are_suppressed():
    from gush3r.stream.tracking import box_overlap, suppress_duplicates

    boxes = torch.tensor([[10.0, 10, 50, 110], [15, 20, 45, 90], [70, 10, 110, 110],
                          [0, 0, 0, 0]])
    ov = box_overlap(boxes)
    assert float(ov[0, 1]) == pytest.approx(1.0)  # the second box lies inside the first
    assert float(ov[0, 2]) == 0.0 and float(ov[3, 0]) == 0.0
    assert torch.allclose(ov, ov.T)
    scores = torch.tensor([0.4, 0.9, 0.5, 0.3])
    assert suppress_duplicates(boxes, scores, 0.6) == [False, True, True, True]
    assert suppress_duplicates(boxes, scores, 1.0) == [True] * 4
    half = torch.tensor([[0.0, 0, 10, 10], [5, 0, 15, 10]])
    assert float(box_overlap(half)[0, 1]) == pytest.approx(0.5)
    assert suppress_duplicates(half, torch.tensor([0.5, 0.6]), 0.5) == [True, True]
    assert suppress_duplicates(half, torch.tensor([0.5, 0.6]), 0.4) == [False, True]


def test_heads_outside_the_image_and_duplicates_are_left_out():
    from gush3r.stream.tracking import frame_observations

    c2w = torch.eye(4, dtype=torch.float64)
    transl = torch.tensor([[0.0, 0.0, 3.0], [1.0, 0.0, 3.0], [1.05, 0.1, 3.0]],
                          dtype=torch.float64)
    rot = torch.eye(3, dtype=torch.float64).expand(3, 2, 3, 3)
    shape = torch.full((3, 6), 0.5)
    uv = torch.tensor([[40.0, 0.0], [90.0, 50.0], [92.0, 60.0]])  # the first one clamped
    boxes = torch.tensor([[30.0, 0, 50, 80], [80, 40, 100, 120], [82, 45, 99, 118]])
    obs = frame_observations(c2w, transl, rot, shape, scores=torch.tensor([0.9, 0.5, 0.6]),
                             head_uv=uv, size=(120, 160), boxes=boxes)
    assert [o.inside for o in obs] == [False, True, True]
    assert [o.score for o in obs] == pytest.approx([0.9, 0.5, 0.6])
    tr = Tracker(TrackerConfig(use_prior_ids=False, confirm_hits=1, confirm_window=1,
                               duplicate_overlap=0.7))
    assert tr.assign(0, obs, _mem) == [None, None, 0]  # outside; a duplicate; the best one
    keep_all = Tracker(TrackerConfig(use_prior_ids=False, confirm_hits=1, confirm_window=1,
                                     drop_outside=False, duplicate_overlap=1.0))
    assert keep_all.assign(0, obs, _mem) == [0, 1, 2]
    with pytest.raises(ValueError, match="duplicate_overlap"):
        TrackerConfig(duplicate_overlap=0.0)


def test_trusted_observations_are_people_at_once():
    tr = Tracker(TrackerConfig(use_prior_ids=False, confirm_hits=3, confirm_window=5,
                               duplicate_overlap=0.5))
    a, b = _obs(0.0), _obs(0.3)
    a.inside = False
    a.box = b.box = torch.tensor([0.0, 0, 10, 10])
    assert tr.assign(0, [a, b], _mem, trusted=True) == [0, 1]
    assert tr.assign(1, [a, b], _mem) == [None, 1]  # untrusted: the outside head is ignored

"""Choose the people tracker's settings: replay recorded detections through each setting.

Streams each sequence once through the model's prior (behind its camera stage, as
``gush3r reconstruct`` does) and records every frame's detections as the tracker sees them
(:func:`gush3r.stream.tracking.frame_observations`, with the human mask's support), and, on
synthetic sequences, the visible true people's head pixels. Then each tracker setting of the
grid replays the recorded frames (the tracker alone: milliseconds), and is scored against the
truth: per-frame precision and recall of the confirmed people (head matching, the test
protocol's), confirmed tracks, phantom tracks (matched to a true person in under half their
frames), tracks per true person, and the latency (frames from a person's first detection to
their first confirmed frame). Real clips (``--clips``, the eval manifest) are scored by the
count of confirmed tracks only.

    python scripts/tune_tracker.py --data data/val --out tracker.json
    python scripts/tune_tracker.py --clips ~/gush3r-clips --clips ../shared/data --out real.json
"""

from __future__ import annotations

import argparse
import itertools
import json
import statistics
from pathlib import Path

import torch

from gush3r.eval.people import head_radius, match_people
from gush3r.stream.model import ModelSpec, load_model
from gush3r.stream.tracking import (
    Tracker,
    TrackerConfig,
    body_boxes,
    frame_observations,
    mask_support,
)


def record(model, prior, frames, gt_of=None) -> list[dict]:
    """Per frame: the observations, the detections' head pixels and the truth's (if any)."""
    state = prior.init_state()
    out = []
    for i, inp in enumerate(frames):
        with torch.no_grad():
            pf, state = prior.step(inp, state)
        h = pf.humans
        row = {"obs": [], "uv": h.head_uv.double().cpu() if len(h) else torch.zeros(0, 2)}
        if len(h) and h.body is not None:
            sup = mask_support(h.vertices, pf.c2w[0], pf.K[0], pf.human_mask[0])
            boxes = body_boxes(h.vertices, pf.c2w[0], pf.K[0], pf.size)
            row["obs"] = frame_observations(pf.c2w[0].double(), h.transl.double(),
                                            h.body.rotations.double(), h.body.shape,
                                            h.track_ids, sup, h.scores, h.head_uv, pf.size,
                                            boxes)
            row["support"] = [float(x) for x in sup]
        if gt_of is not None:
            row["gt_uv"], row["gt_ids"], row["radius"] = gt_of(i, pf)
        out.append(row)
    return out


def replay(frames: list[dict], cfg: TrackerConfig) -> dict:
    """One setting over one recorded sequence: per-frame confirmed ids and the counts."""
    tr = Tracker(cfg)
    ids_per_frame = []
    for t, row in enumerate(frames):
        ids_per_frame.append(tr.assign(t, row["obs"], lambda k: torch.zeros(k, 1)))
    tracks = {i for ids in ids_per_frame for i in ids if i is not None}
    res = {"tracks": len(tracks), "dropped": tr.dropped}
    if "gt_uv" not in frames[0]:
        return res
    tp = fp = fn = 0
    hits: dict[int, list[int | None]] = {}  # track -> the true person of each of its frames
    person_tracks: dict[int, set[int]] = {}
    first_det: dict[int, int] = {}
    first_conf: dict[int, int] = {}
    for t, (row, ids) in enumerate(zip(frames, ids_per_frame, strict=True)):
        gt_uv, gt_ids = row["gt_uv"], row["gt_ids"]
        pairs = match_people(row["uv"], gt_uv, row["radius"]) if len(row["uv"]) and \
            len(gt_uv) else []
        by_det = dict(pairs)
        for _, g in pairs:
            first_det.setdefault(gt_ids[g], t)
        conf = [d for d, i in enumerate(ids) if i is not None]
        matched_gt = set()
        for d in conf:
            g = by_det.get(d)
            hits.setdefault(ids[d], []).append(None if g is None else gt_ids[g])
            if g is None:
                fp += 1
            else:
                tp += 1
                matched_gt.add(g)
                person_tracks.setdefault(gt_ids[g], set()).add(ids[d])
                first_conf.setdefault(gt_ids[g], t)
        fn += len(gt_uv) - len(matched_gt)
    phantom = sum(1 for v in hits.values() if sum(x is not None for x in v) < 0.5 * len(v))
    lat = [first_conf[p] - first_det[p] for p in first_conf if p in first_det]
    res.update({"tp": tp, "fp": fp, "fn": fn, "phantom": phantom,
                "people": len({p for row in frames for p in row["gt_ids"]}),
                "tracks_per_person": [len(v) for v in person_tracks.values()],
                "latency": lat})
    return res


def total(results: list[dict]) -> dict:
    out = {"tracks": sum(r["tracks"] for r in results)}
    if "tp" in results[0]:
        tp, fp, fn = (sum(r[k] for r in results) for k in ("tp", "fp", "fn"))
        prec = tp / (tp + fp) if tp + fp else float("nan")
        rec = tp / (tp + fn) if tp + fn else float("nan")
        tpp = [x for r in results for x in r["tracks_per_person"]]
        lat = [x for r in results for x in r["latency"]]
        out.update({"precision": prec, "recall": rec,
                    "f1": 2 * prec * rec / (prec + rec) if prec + rec else 0.0,
                    "phantom": sum(r["phantom"] for r in results),
                    "people": sum(r["people"] for r in results),
                    "tracks_per_person": statistics.fmean(tpp) if tpp else float("nan"),
                    "latency_mean": statistics.fmean(lat) if lat else float("nan")})
    return out


def _record_sequence(model, seq, frames: int) -> list[dict]:
    """One synthetic sequence recorded with its truth (the counted heads and their ids)."""
    from gush3r.eval.video_depth import _gt_people_in_camera

    bm = model.body_model
    prior = model.prior_for(seq)
    crops: dict[int, object] = {}

    def inputs():
        for i in range(min(len(seq), frames)):
            fr = seq.frame(i)
            inp, crops[i] = model.prior_input(prior, seq, i, fr.rgb)
            yield inp

    def gt_of(i, pf):
        fr, crop = seq.frame(i), crops[i]
        g = _gt_people_in_camera(fr, bm, crop)
        H, W = crop.size
        return g["uv"].double(), _kept_ids(fr, crop, bm), head_radius(W, H)

    return record(model, prior, inputs(), gt_of)


def synthetic(model, root: str, limit: int, frames: int) -> dict[str, list[dict]]:
    """The first ``limit`` sequences of ``root``, recorded with their truth."""
    from gush3r.data.open import open_dataset

    return {str(seq.path): _record_sequence(model, seq, frames)
            for seq in open_dataset(root, "synth")[:limit]}


def _kept_ids(fr, crop, bm):
    """The person ids of the heads _gt_people_in_camera keeps (same rule, same order)."""
    head = bm.joint_names.index("head")
    bodies = [b for b in fr.bodies if b.visible]
    heads = []
    for b in bodies:
        out = bm(b.params)
        m2w = b.model_to_world.double()
        heads.append(out.joints[0, head].double() @ m2w[:3, :3].T + m2w[:3, 3])
    if not heads:
        return []
    uv, z = fr.camera.project(torch.stack(heads))
    uv = crop.map_pixels(uv)
    H, W = crop.size
    seen = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
    return [b.person_id for b, s in zip(bodies, seen.tolist(), strict=True) if s]


def real(model, clip_roots: list[str], size: int) -> dict[str, list[dict]]:
    """The manifest's clips found under ``clip_roots``, their manifest frames, recorded."""
    from gush3r.eval.clips import find_clips
    from gush3r.eval.real import load_clip_frames

    out = {}
    found, _ = find_clips(clip_roots)
    for clip in found:
        if clip.path is None:
            continue
        prior = model.prior_for(None)
        frames = load_clip_frames(clip, prior, 64)
        out[clip.name] = record(model, prior, frames.prepared)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", help="synthetic sequences (scored against their truth)")
    ap.add_argument("--clips", action="append", default=[], help="real clip folders")
    ap.add_argument("--prior", default="tiny")
    ap.add_argument("--limit", type=int, default=12)
    ap.add_argument("--frames", type=int, default=24)
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--hits", default="1/1,2/3,2/4,3/5,3/6,4/6")
    ap.add_argument("--support", default="0,0.05,0.1,0.2")
    ap.add_argument("--gate", default="0.75,1.5")
    ap.add_argument("--rotation", default="90", help="rotation gates (degrees; 180: off)")
    ap.add_argument("--shape", default="1.0", help="shape gates")
    ap.add_argument("--open", default="0", help="scores a detection needs to open a track")
    ap.add_argument("--prior-ids", default="1", help="use the prior's track ids (1) or not (0)")
    ap.add_argument("--dedup", default="1", help="duplicate suppression overlaps (1: none)")
    ap.add_argument("--outside", default="1", help="drop heads outside the image (1) or not")
    ap.add_argument("--cache", default=None, help="recorded detections: read if there, "
                    "else written (a replay without streaming again)")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()

    if args.cache and Path(args.cache).is_file():
        recorded = torch.load(args.cache, weights_only=False)
    else:
        model = load_model(ModelSpec(prior=args.prior, decoders=None))
        recorded = synthetic(model, args.data, args.limit, args.frames) if args.data else \
            real(model, args.clips, args.size)
        if args.cache:
            torch.save(recorded, args.cache)
    grid = []
    for hm, sup, gate, rot, shp, op, pid, dd, outside in itertools.product(
            args.hits.split(","), args.support.split(","), args.gate.split(","),
            args.rotation.split(","), args.shape.split(","), args.open.split(","),
            args.prior_ids.split(","), args.dedup.split(","), args.outside.split(",")):
        n, m = (int(x) for x in hm.split("/"))
        g = float(gate)
        cfg = TrackerConfig(confirm_hits=n, confirm_window=m, min_support=float(sup),
                            gate_position=g, gate_position_max=max(g, 1.5),
                            gate_rotation_deg=float(rot), gate_shape=float(shp),
                            open_score=float(op), use_prior_ids=pid == "1",
                            duplicate_overlap=float(dd), drop_outside=outside == "1")
        per = {name: replay(frames, cfg) for name, frames in recorded.items()}
        row = {"confirm": hm, "min_support": float(sup), "gate": g, "rotation": float(rot),
               "shape": float(shp), "open_score": float(op), "prior_ids": pid == "1",
               "dedup": float(dd), "drop_outside": outside == "1",
               **total(list(per.values())), "per": per}
        grid.append(row)
        keys = [k for k in ("precision", "recall", "f1", "tracks", "phantom", "people",
                            "tracks_per_person", "latency_mean") if k in row]
        print(f"{hm:>4} support {float(sup):.2f} gate {g:.2f} rot {float(rot):.0f} shape "
              f"{float(shp):.1f} open {float(op):.2f} ids {pid} dedup {float(dd):.2f} "
              f"outside {outside}: "
              + ", ".join(
            f"{k} {row[k]:.3f}" if isinstance(row[k], float) else f"{k} {row[k]}"
            for k in keys) + ("" if args.data else "  " + " ".join(
                f"{c}:{r['tracks']}" for c, r in per.items())))
    sup_stats = [s for fr in recorded.values() for row in fr for s in row.get("support", [])]
    if sup_stats:
        q = torch.tensor(sup_stats).quantile(torch.tensor([0.1, 0.25, 0.5, 0.75, 0.9]))
        print("support quantiles 10/25/50/75/90 %:", [round(float(x), 3) for x in q])
    if args.out:
        Path(args.out).write_text(json.dumps({"grid": grid, "settings": vars(args)}, indent=1,
                                             default=str))


if __name__ == "__main__":
    main()

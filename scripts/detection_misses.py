"""Where the prior's detector misses people: recall by size, occlusion, border and distance.

Streams the first ``--frames`` frames of each synthetic sequence through the prior (behind its
camera stage) and, for every visible true person whose head is in the network image (the
people the test protocol counts), records whether a detection matched them (head matching,
the protocol's) and four attributes:

- size: the person's pixels in the network image (their instance mask);
- occlusion: 1 - the share of their body's projected vertices that land on their own pixels
  (0: fully seen; high: another person or the scene in front);
- border: the share of their projected vertices outside the image (cut by the frame);
- distance: the root's depth, metres.

Prints recall per quartile of each attribute (and the false detections per frame), so the
training data can be aimed at the worst bins.

    python scripts/detection_misses.py --data data/test --limit 20 --frames 16 --out misses.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from gush3r.data.open import open_dataset
from gush3r.eval.people import head_radius, match_people
from gush3r.stream.model import ModelSpec, load_model


def _people(fr, bm, crop):
    """The counted true people of a frame: head pixels and the four attributes."""
    head = bm.joint_names.index("head")
    w2c = torch.linalg.inv(fr.camera.c2w.double())
    inst = crop.apply(fr.instance_mask.float())
    H, W = crop.size
    rows = []
    for b in fr.bodies:
        if not b.visible:
            continue
        out = bm(b.params)
        m2w = b.model_to_world.double()
        A = w2c @ m2w
        verts = out.vertices[0].double() @ A[:3, :3].T + A[:3, 3]
        hd = out.joints[0, head].double() @ m2w[:3, :3].T + m2w[:3, 3]
        uv, z = fr.camera.project(hd[None])
        uv = crop.map_pixels(uv)[0]
        if not (z[0] > 0 and 0 <= uv[0] < W and 0 <= uv[1] < H):
            continue
        vu, vz = fr.camera.project(verts @ torch.linalg.inv(w2c)[:3, :3].T
                                   + torch.linalg.inv(w2c)[:3, 3])
        vu = crop.map_pixels(vu)
        col, row = vu[:, 0].floor().long(), vu[:, 1].floor().long()
        inside = (vz > 0) & (col >= 0) & (col < W) & (row >= 0) & (row < H)
        slot = 1 + list(fr.person_ids).index(b.person_id) if hasattr(fr, "person_ids") \
            else None
        own = inst > 0 if slot is None else inst == slot
        on = own[row[inside], col[inside]].double().mean() if inside.any() else torch.tensor(0.)
        rows.append({"uv": uv, "size": int(own.sum()), "occlusion": float(1 - on),
                     "border": float(1 - inside.double().mean()),
                     "distance": float((A[:3, :3] @ out.joints[0, 0].double() + A[:3, 3])[2])})
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", required=True)
    ap.add_argument("--prior", default="tiny")
    ap.add_argument("--limit", type=int, default=20)
    ap.add_argument("--frames", type=int, default=16)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()

    model = load_model(ModelSpec(prior=args.prior, decoders=None))
    bm = model.body_model
    people, false_det, frames = [], 0, 0
    for seq in open_dataset(args.data, "synth")[: args.limit]:
        prior = model.prior_for(seq)
        state = prior.init_state()
        for i in range(min(len(seq), args.frames)):
            fr = seq.frame(i)
            fr.person_ids = seq.meta.person_ids
            inp, crop = model.prior_input(prior, seq, i, fr.rgb)
            with torch.no_grad():
                pf, state = prior.step(inp, state)
            gt = _people(fr, bm, crop)
            frames += 1
            H, W = crop.size
            pred = pf.humans.head_uv.double().cpu() if len(pf.humans) else torch.zeros(0, 2)
            guv = torch.stack([g["uv"] for g in gt]) if gt else torch.zeros(0, 2)
            pairs = match_people(pred, guv, head_radius(W, H)) if len(pred) and gt else []
            hit = {j for _, j in pairs}
            false_det += len(pred) - len(pairs)
            for j, g in enumerate(gt):
                people.append({k: v for k, v in g.items() if k != "uv"} | {"found": j in hit})
    found = np.array([p["found"] for p in people], dtype=float)
    print(f"{len(people)} people in {frames} frames: recall {found.mean():.3f}, "
          f"{false_det / max(frames, 1):.2f} false detections per frame")
    table = {}
    for attr in ("size", "occlusion", "border", "distance"):
        x = np.array([p[attr] for p in people], dtype=float)
        edges = np.unique(np.quantile(x, [0, 0.25, 0.5, 0.75, 1.0]))
        rows = []
        for lo, hi in zip(edges[:-1], edges[1:], strict=True):
            sel = (x >= lo) & ((x <= hi) if hi == edges[-1] else (x < hi))
            if sel.any():
                rows.append({"from": float(lo), "to": float(hi), "people": int(sel.sum()),
                             "recall": float(found[sel].mean())})
        table[attr] = rows
        print(f"{attr}: " + "; ".join(f"[{r['from']:.3g}, {r['to']:.3g}] {r['recall']:.2f} "
                                      f"({r['people']})" for r in rows))
    if args.out:
        Path(args.out).write_text(json.dumps({"people": len(people), "frames": frames,
                                              "recall": float(found.mean()),
                                              "false_per_frame": false_det / max(frames, 1),
                                              "bins": table, "settings": vars(args)},
                                             indent=1))


if __name__ == "__main__":
    main()

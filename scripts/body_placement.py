"""Where the prior's bodies are wrong, by part, and what two corrections of their distance do.

Streams the first ``--frames`` frames of each sequence through the model's prior (behind its
camera stage, as ``gush3r reconstruct`` does), matches its detections to the visible true
people by head position (the test protocol's matching), and splits each matched body's error
(:func:`gush3r.eval.placement.placement_errors`): root distance along the viewing ray and
across it, the global orientation, the size, the articulation. Rows: the prior's bodies; the
same moved along their rays to the pointmap's depth under their mask
(:func:`~gush3r.eval.placement.pointmap_depth_scale`); to where their silhouette fits the
prior's mask, or the true one (:func:`~gush3r.eval.placement.silhouette_depth_scale`); and an
oracle moved to the true depth under the true bodies' pixels (what a perfect pointmap would
give the first correction).

Rows marked "in the scene's scale" divide the predicted bodies by the frame's scene scale
(the median of the prior's depth over the truth's off the people, the video-depth protocol's
alignment) before comparing. A reconstruction is scored after its cameras are aligned by a
similarity (the NVS protocol), so what puts a person in the right place in a novel view is a
body consistent with its own scene, not a metric one: these rows measure that.

    python scripts/body_placement.py --data data/test --limit 20 --frames 16 --out placement.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from gush3r.data.open import open_dataset
from gush3r.eval.people import head_radius, match_people
from gush3r.eval.placement import (
    placement_errors,
    pointmap_depth_scale,
    silhouette_depth_scale,
    summarise_placement,
)
from gush3r.eval.video_depth import _gt_people_in_camera
from gush3r.stream.model import ModelSpec, load_model


def _moved(joints: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """Joints ``(N, J, 3)`` with each body's root moved from r to scale * r (size kept)."""
    return joints + (scale[:, None, None] - 1) * joints[:, :1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", required=True)
    ap.add_argument("--prior", default="tiny", help="the prior: tiny or a .safetensors file")
    ap.add_argument("--limit", type=int, default=20)
    ap.add_argument("--frames", type=int, default=16)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()

    model = load_model(ModelSpec(prior=args.prior, decoders=None))
    bm = model.body_model
    names = ("prior", "pointmap", "silhouette", "silhouette, true mask", "oracle depth")
    rows: dict[str, dict[str, list[torch.Tensor]]] = {
        **{n: {} for n in names}, **{f"{n}, in the scene's scale": {} for n in names[:3]}}
    scales: list[float] = []
    for seq in open_dataset(args.data, "synth")[: args.limit]:
        prior = model.prior_for(seq)
        state = prior.init_state()
        for i in range(min(len(seq), args.frames)):
            fr = seq.frame(i)
            inp, crop = model.prior_input(prior, seq, i, fr.rgb)
            with torch.no_grad():
                pf, state = prior.step(inp, state)
            h = pf.humans
            gt = _gt_people_in_camera(fr, bm, crop)
            if not len(h) or gt["joints"] is None or h.body is None:
                continue
            H, W = crop.size
            pairs = match_people(h.head_uv.double().cpu(), gt["uv"].double(), head_radius(W, H))
            if not pairs:
                continue
            ip = [a for a, _ in pairs]
            ig = [b for _, b in pairs]
            with torch.no_grad():
                out = bm(h.body)
            pj = out.joints[ip].double()
            gj = gt["joints"][ig].double()
            K = pf.K[0].double()
            s_pm, _ = pointmap_depth_scale(out.vertices.double(), pf.pts_self[0],
                                           pf.human_mask[0], pf.K[0])
            s_si, _ = silhouette_depth_scale(out.vertices.double(), pf.human_mask[0], pf.K[0],
                                             out.joints[:, 0].double())
            true_mask = (crop.apply(fr.instance_mask.float()) > 0).float()
            s_st, _ = silhouette_depth_scale(out.vertices.double(), true_mask, pf.K[0],
                                             out.joints[:, 0].double())
            # the oracle: the true depth under the true bodies' own pixels (all of them)
            depth = crop.apply(torch.where(fr.depth_valid, fr.depth, torch.zeros_like(fr.depth)))
            gt_pts = torch.zeros(H, W, 3, dtype=torch.float64)
            gt_pts[..., 2] = depth.double()
            s_or, _ = pointmap_depth_scale(out.vertices.double(), gt_pts, true_mask, pf.K[0],
                                           max_change=0.9)
            # the frame's scene scale: the prior's depth over the truth's, off the people
            zp = pf.pts_self[0][..., 2].double()
            off = (depth > 0) & (zp > 0) & (true_mask < 0.5)
            r = float((zp[off] / depth.double()[off]).median()) if int(off.sum()) > 100 else 1.0
            moved = {"prior": pj, "pointmap": _moved(pj, s_pm[ip]),
                     "silhouette": _moved(pj, s_si[ip]),
                     "silhouette, true mask": _moved(pj, s_st[ip]),
                     "oracle depth": _moved(pj, s_or[ip])}
            for name in names[:3]:
                moved[f"{name}, in the scene's scale"] = moved[name] / r
            for name, joints in moved.items():
                for k, v in placement_errors(joints, gj, K).items():
                    rows[name].setdefault(k, []).append(v)
            scales.extend(float(x) for x in s_pm[ip])
    summary = {name: summarise_placement({k: torch.cat(v) for k, v in parts.items()})
               for name, parts in rows.items()}
    keys = ["count", "world", "root", "depth", "depth_signed", "depth_rel", "lateral",
            "image_px", "orientation_deg", "mpjpe", "mpjpe_rot", "pa_mpjpe"]
    print("| bodies | " + " | ".join(keys) + " |")
    print("|---" * (len(keys) + 1) + "|")
    for name, s in summary.items():
        print(f"| {name} | " + " | ".join(
            f"{s.get(k, float('nan')):.3f}" if k == "depth_rel" else
            f"{s.get(k, float('nan')):.0f}" if k != "count" else str(s.get(k, 0))
            for k in keys) + " |")
    if args.out:
        Path(args.out).write_text(json.dumps({"summary": summary, "pointmap_scales": scales,
                                              "settings": vars(args)}, indent=1))


if __name__ == "__main__":
    main()

"""How wrong a prior is, in the terms of gush3r.train.prior_errors.PriorErrors.

Streams the first ``--frames`` frames of each sequence through the prior (behind its camera
stage, as ``gush3r reconstruct`` does) and through the oracle (the truth in the same
network pixels), and fits each magnitude:

- depth_scale: the spread over frames of the log median depth ratio (prior over truth, off
  the people), after removing each sequence's mean (novel views align a sequence's scale);
- depth_warp: the spread of the remaining log ratio averaged over ``warp_cells`` x
  ``warp_cells`` blocks (its low frequencies; block means spread less than the warp's grid
  values, so this is a lower bound);
- edge_blur: the blur (pixels) of the true log depth whose 95th percentile of the depth
  gradient matches the prior's (sharp edges are what a blurred prior lacks);
- camera_rotation, camera_translation: the frame-to-frame relative pose error, per axis and
  per frame (divided by sqrt(2) for two frames' independent errors, and by sqrt(3) for the
  axes), the translation over the median depth, after the sequence's similarity;
- conf_noise: the spread of the prior's own log confidence within a frame (a prior's
  confidence has no truth to compare with);
- mask_miss, mask_phantom: the share of true person pixels the prior's mask misses, and of
  the other pixels it claims.

    python scripts/prior_error_magnitudes.py --data data/val --frames 16 --out errors.json
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np
import torch

from gush3r.camera import world_to_camera
from gush3r.data.open import open_dataset
from gush3r.decoders.geometry import depth_edges
from gush3r.sim3 import umeyama_sim3
from gush3r.stream.model import ModelSpec, load_model
from gush3r.train.prior_errors import PriorErrors, gaussian_blur_valid


def _grad95(logz: torch.Tensor, valid: torch.Tensor) -> float:
    """The 95th percentile of the depth-edge channel over the valid pixels (the gradient
    taken everywhere, as over a dense map)."""
    v = depth_edges(logz, torch.ones_like(valid))[valid]
    return float(torch.quantile(v, 0.95)) if v.numel() else float("nan")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", required=True)
    ap.add_argument("--prior", default="tiny")
    ap.add_argument("--limit", type=int, default=12)
    ap.add_argument("--frames", type=int, default=16)
    ap.add_argument("--warp-cells", type=int, default=4)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()

    model = load_model(ModelSpec(prior=args.prior, decoders=None))
    oracle = load_model(ModelSpec(prior=args.prior, decoders=None, oracle=True),
                        body_model=model.body_model)
    scales, warps, blurs, confs, miss, phantom, rots, trans = [], [], [], [], [], [], [], []
    sigmas = [0.0, 0.5, 1.0, 1.5, 2.0, 3.0, 4.0, 6.0]
    for seq in open_dataset(args.data, "synth")[: args.limit]:
        pp, po = model.prior_for(seq), oracle.prior_for(seq)
        sp, so = pp.init_state(), po.init_state()
        seq_scales, cams_p, cams_o, depth_med = [], [], [], []
        for i in range(min(len(seq), args.frames)):
            fr = seq.frame(i)
            inp, _ = model.prior_input(pp, seq, i, fr.rgb)
            ino, _ = oracle.prior_input(po, seq, i, fr.rgb)
            with torch.no_grad():
                fp, sp = pp.step(inp, sp)
                fo, so = po.step(ino, so)
            zp = fp.pts_self[0, ..., 2].double()
            zo = fo.pts_self[0, ..., 2].double()
            person = fo.human_mask[0] > 0.5
            ok = (zp > 0) & (zo > 0) & torch.isfinite(zp) & torch.isfinite(zo)
            off = ok & ~person
            if int(off.sum()) < 100:
                continue
            lr = (zp / zo).log()
            m = float(lr[off].median())
            seq_scales.append(m)
            e = torch.where(off, lr - m, torch.zeros_like(lr))
            n = args.warp_cells
            H, W = e.shape
            blocks = []
            for a in range(n):
                for b in range(n):
                    sl = (slice(a * H // n, (a + 1) * H // n), slice(b * W // n, (b + 1) * W // n))
                    if int(off[sl].sum()) > 20:
                        blocks.append(float(e[sl][off[sl]].mean()))
            if len(blocks) > 1:
                warps.append(float(np.std(blocks)))
            target = _grad95(zp.clamp(min=1e-6).log(), ok)
            truth = zo.clamp(min=1e-6).log()
            got = [abs(_grad95(gaussian_blur_valid(truth, ok, s), ok) - target) for s in sigmas]
            blurs.append(sigmas[int(np.argmin(got))])
            c = fp.conf_self[0].double().clamp(min=1.0).log()
            confs.append(float(c[ok].std()))
            pm = fp.human_mask[0] > 0.5
            if int(person.sum()):
                miss.append(float((person & ~pm).sum()) / float(person.sum()))
            phantom.append(float((~person & pm).sum()) / float((~person).sum()))
            cams_p.append(fp.c2w[0].double())
            cams_o.append(fo.c2w[0].double())
            depth_med.append(float(zo[off].median()))
        if len(seq_scales) > 1:
            scales += list(np.asarray(seq_scales) - np.mean(seq_scales))
        if len(cams_p) > 2:
            P = torch.stack(cams_p)
            O = torch.stack(cams_o)
            s, R, t = umeyama_sim3(P[:, :3, 3], O[:, :3, 3], with_scale=True)
            A = P.clone()
            A[:, :3, :3] = R @ P[:, :3, :3]
            A[:, :3, 3] = (s * (R @ P[:, :3, 3].T)).T + t
            for k in range(1, len(A)):
                rel_p = world_to_camera(A[k - 1]) @ A[k]
                rel_o = world_to_camera(O[k - 1]) @ O[k]
                d = world_to_camera(rel_o) @ rel_p
                ang = math.acos(max(-1.0, min(1.0, (float(d[:3, :3].trace()) - 1) / 2)))
                rots.append(math.degrees(ang))
                trans.append(float(d[:3, 3].norm()) / depth_med[k])
    per_axis = math.sqrt(2) * math.sqrt(3)
    errors = PriorErrors(
        depth_scale=float(np.std(scales)) if scales else 0.0,
        depth_warp=float(np.mean(warps)) if warps else 0.0, warp_cells=args.warp_cells,
        edge_blur=float(np.median(blurs)) if blurs else 0.0,
        camera_rotation=float(np.sqrt(np.mean(np.square(rots)))) / per_axis if rots else 0.0,
        camera_translation=float(np.sqrt(np.mean(np.square(trans)))) / per_axis
        if trans else 0.0,
        conf_noise=float(np.mean(confs)) if confs else 0.0,
        mask_miss=float(np.mean(miss)) if miss else 0.0,
        mask_phantom=float(np.mean(phantom)) if phantom else 0.0)
    out = {"errors": {k: round(v, 4) if isinstance(v, float) else v
                      for k, v in errors.__dict__.items()},
           "frames": len(blurs), "settings": vars(args)}
    print(json.dumps(out["errors"], indent=1))
    if args.out:
        Path(args.out).write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()

"""Why the prior's camera barely moves: its pose head against the rigid fit of its own
pointmaps, on training-split and test-split sequences.

The prior gives each frame two pointmaps of the same pixels: ``pts_self`` in the frame's own
camera and ``pts_world`` in the first camera's. The rigid (Umeyama, with scale) fit of the one
onto the other is the camera the world pointmap implies. If that fit follows the true motion
where the pose head does not, the head (or its loss) is what fails, not the geometry.

    python scripts/pose_diagnosis.py ~/data/train-diag ~/data/test --frames 16 --out pose.json

Per sequence and source (pose head, pointmap fit, the truth): the total rotation from the
first to the last frame and the median rotation error of each frame relative to the first;
then the medians per folder.
"""

from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path

import numpy as np
import torch

from gush3r.data.open import open_dataset
from gush3r.eval.real_metrics import camera_metrics
from gush3r.sim3 import umeyama_sim3
from gush3r.stream.model import ModelSpec, load_model


def pointmap_camera(pts_self: torch.Tensor, pts_world: torch.Tensor, conf: torch.Tensor,
                    keep: float = 0.5) -> np.ndarray:
    """``(H, W, 3)`` maps of one frame -> the ``(4, 4)`` c2w that maps ``pts_self`` onto
    ``pts_world`` (scale folded out), from its most confident ``keep`` of the pixels."""
    a = pts_self.reshape(-1, 3).double()
    b = pts_world.reshape(-1, 3).double()
    c = conf.reshape(-1).double()
    ok = torch.isfinite(a).all(-1) & torch.isfinite(b).all(-1) & (a[:, 2] > 0)
    idx = torch.nonzero(ok).squeeze(1)
    idx = idx[c[idx].argsort(descending=True)[: max(16, int(keep * len(idx)))]]
    s, R, t = umeyama_sim3(a[idx], b[idx])
    T = np.eye(4)
    T[:3, :3] = R.numpy()
    T[:3, 3] = t.numpy() / float(s)
    return T


def diagnose(prior, seq, frames: int) -> dict:
    n = min(frames, len(seq))
    state = prior.init_state()
    head, fit, gt = [], [], []
    with torch.no_grad():
        for i in range(n):
            f = seq.frame(i)
            pf, state = prior.step(prior.prepare(f.rgb), state)
            head.append(pf.c2w[0].double().numpy())
            fit.append(pointmap_camera(pf.pts_self[0], pf.pts_world[0], pf.conf_world[0]))
            gt.append(f.c2w.double().numpy())
    gt = np.linalg.inv(gt[0])[None] @ np.stack(gt)
    out = {}
    for name, poses in (("head", np.stack(head)), ("fit", np.stack(fit))):
        m = camera_metrics(poses, gt)
        out[name] = {"total_deg": m["total_rot_deg"], "rot_err_deg": m["rot_err_median_deg"],
                     "ate": m["ate"]}
    out["truth"] = {"total_deg": camera_metrics(gt, gt)["total_rot_deg"]}
    out["motion"] = str((seq.meta.extra or {}).get("camera", ""))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("folders", nargs="+", help="folders of synthetic sequences")
    ap.add_argument("--frames", type=int, default=16)
    ap.add_argument("--limit", type=int, default=12, help="sequences per folder")
    ap.add_argument("--model", default=None, help="a prior file (default: the shipped tiny)")
    ap.add_argument("--out", required=True)
    a = ap.parse_args()
    torch.set_num_threads(1)
    spec = ModelSpec(cameras="prior") if a.model is None else \
        ModelSpec(prior=a.model, cameras="prior")
    prior = load_model(spec).prior
    result = {}
    for folder in a.folders:
        rows = {}
        for k, seq in enumerate(open_dataset(folder, "synth")):
            if k >= a.limit:
                break
            rows[seq.path.name] = diagnose(prior, seq, a.frames)
            r = rows[seq.path.name]
            print(Path(folder).name, seq.path.name, r["motion"],
                  f"truth {r['truth']['total_deg']:.1f}°  head {r['head']['total_deg']:.2f}° "
                  f"(err {r['head']['rot_err_deg']:.2f})  fit {r['fit']['total_deg']:.2f}° "
                  f"(err {r['fit']['rot_err_deg']:.2f})", flush=True)
        med = {src: {k: statistics.median(r[src][k] for r in rows.values())
                     for k in rows[next(iter(rows))][src]}
               for src in ("head", "fit", "truth")}
        result[str(folder)] = {"sequences": rows, "median": med}
        print(Path(folder).name, "medians", json.dumps(med), flush=True)
    Path(a.out).write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()

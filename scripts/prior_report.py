"""The numbers of docs/models.md and docs/results.md for a trained prior.

Reads a training run's ``log.jsonl`` (curves: a markdown table every ``--every`` steps and a
PNG of the loss terms and the validation depth error) and evaluates weights files on test
sequences with the [eval] video-depth protocol, prior only (depth AbsRel / delta < 1.25 with
one median scale per sequence and metric, camera ATE / RPE, people recall / precision /
MPJPE / PVE), writing everything to ``--out`` (JSON and markdown).

    python scripts/prior_report.py --run runs/tiny --test data/test \\
        --weights gush3r/weights/prior-tiny.safetensors runs/tiny/prior-fp32.safetensors \\
        --out runs/tiny/report
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

CURVE_TERMS = ("loss", "self", "world", "self_metric", "pose", "rgb", "score", "mask",
               "joints_cam", "head", "rotation")
#: the validation's streamed test protocol (gush3r.eval.video_depth.prior_stream_scores)
VAL_TERMS = ("stream_abs_rel_median", "stream_abs_rel_metric", "stream_ate", "stream_recall",
             "stream_precision", "stream_mpjpe", "stream_conf_auroc")
VAL_LABELS = ("AbsRel", "AbsRel metric", "ATE (m)", "recall", "precision", "MPJPE (mm)",
              "conf AUROC")


def curves(run: Path, every: int, png: Path | None) -> str:
    rows = [json.loads(x) for x in (run / "log.jsonl").read_text().splitlines()]
    train = [r for r in rows if r["split"] == "train"]
    val = {r["step"]: r for r in rows if r["split"] == "val"}
    lines = ["| step | clip | " + " | ".join(CURVE_TERMS) + " | val AbsRel (clips) |",
             "|" + "---|" * (len(CURVE_TERMS) + 3)]
    for r in train:
        if r["step"] % every and r is not train[-1]:
            continue
        # the mean of the logged steps since the previous row (the train loss is noisy)
        win = [x for x in train if r["step"] - every < x["step"] <= r["step"]]
        cells = []
        for k in CURVE_TERMS:
            have = [x[k] for x in win if k in x]
            cells.append(f"{sum(have) / len(have):.3f}" if have else "-")
        v = val.get(r["step"], {}).get("depth_abs_rel")
        lines.append(f"| {r['step']} | {int(r['clip_length'])} | " + " | ".join(cells)
                     + f" | {'-' if v is None else f'{v:.3f}'} |")
    if any(VAL_TERMS[0] in r for r in val.values()):
        lines += ["", "Validation, streamed as inference streams (the val sequences' first "
                  "frames, the test protocol):", "",
                  "| step | " + " | ".join(VAL_LABELS) + " |",
                  "|" + "---|" * (len(VAL_TERMS) + 1)]
        for step in sorted(val):
            r = val[step]
            lines.append(f"| {step} | " + " | ".join(
                f"{r[k]:.3f}" if k != "stream_mpjpe" else f"{r[k]:.0f}" for k in VAL_TERMS)
                + " |")
    if png is not None:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        streamed = [s for s in sorted(val) if VAL_TERMS[0] in val[s]]
        fig, axes = plt.subplots(1, 3 if streamed else 2,
                                 figsize=(15 if streamed else 10, 3.6))
        for k in ("loss", "self", "self_metric", "pose", "score", "joints_cam"):
            xs = [r["step"] for r in train if k in r]
            ys = [r[k] for r in train if k in r]
            sm = [sum(ys[max(0, i - 9):i + 1]) / len(ys[max(0, i - 9):i + 1])
                  for i in range(len(ys))]
            axes[0].plot(xs, sm, label=k)
        axes[0].set_yscale("log")
        axes[0].set_xlabel("step")
        axes[0].set_title("training loss terms (mean of 10 logged steps)")
        axes[0].legend(fontsize=7)
        vs = sorted(val)
        axes[1].plot(vs, [val[s]["depth_abs_rel"] for s in vs], "o-")
        axes[1].set_xlabel("step")
        axes[1].set_title("validation depth AbsRel (median-aligned)")
        if streamed:
            for k, label in zip(VAL_TERMS, VAL_LABELS, strict=True):
                if k in ("stream_mpjpe", "stream_ate"):
                    continue
                axes[2].plot(streamed, [val[s][k] for s in streamed], "o-", label=label)
            axes[2].set_xlabel("step")
            axes[2].set_ylim(0, 1)
            axes[2].set_title("validation, streamed (test protocol)")
            axes[2].legend(fontsize=7)
        fig.tight_layout()
        png.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(png, dpi=80)
    return "\n".join(lines)


def evaluate(weights: Path, test: Path, frames: int | None) -> dict:
    from gush3r.data.open import open_dataset
    from gush3r.eval.video_depth import video_depth
    from gush3r.stream.model import load_model

    seqs = open_dataset(str(test), "synth")
    out = {"weights": str(weights), "sequences": len(seqs),
           "people_per_sequence": sum(s.meta.num_people for s in seqs) / len(seqs)}
    for align in ("median", "metric"):
        m = load_model(prior=str(weights))
        t0 = time.perf_counter()
        r = video_depth(m, seqs, align=align, max_frames=frames, render=False)
        out[align] = {"depth": r["prior"], "camera": r["camera"], "people": r.get("people"),
                      "confidence": r.get("confidence"), "seconds": time.perf_counter() - t0}
    return out


def detection_sweep(weights: Path, test: Path, frames: int | None, low: float = 0.05,
                    thresholds=(0.05, 0.1, 0.15, 0.2, 0.25, 0.3, 0.35, 0.4, 0.5, 0.6, 0.7),
                    nms_kernel: int | None = None) -> list[dict]:
    """Recall / precision against the score threshold: one streaming pass with the model's
    threshold lowered to ``low`` keeping every detection's score, then each threshold keeps
    the detections above it. Approximate for thresholds other than the model's own: the
    extra detections' human tokens also enter the decoder (and the recurrent state).
    ``nms_kernel``: another NMS than the file's."""
    from dataclasses import replace

    import torch

    from gush3r.data.open import open_dataset
    from gush3r.eval.people import detection_metrics, head_radius
    from gush3r.eval.video_depth import _gt_people_in_camera
    from gush3r.stream.model import load_model

    m = load_model(prior=str(weights))
    m.foundation.cfg = replace(m.foundation.cfg, det_threshold=low,
                               nms_kernel=nms_kernel or m.foundation.cfg.nms_kernel)
    preds, gts, radii = [], [], []
    for seq in open_dataset(str(test), "synth"):
        state = m.foundation.init_state()
        n = len(seq) if frames is None else min(frames, len(seq))
        for i in range(n):
            fr = seq.frame(i)
            inp, crop = m.prior_input(m.foundation, seq, i, fr.rgb)
            with torch.no_grad():
                pf, state = m.foundation.step(inp, state)
            h = pf.humans
            preds.append((h.head_uv.double().cpu(), h.scores.double().cpu()))
            gts.append(_gt_people_in_camera(fr, m.body_model, crop)["uv"].double())
            radii.append(head_radius(crop.size[1], crop.size[0]))
    rows = []
    for t in thresholds:
        kept = [uv[sc >= t] for uv, sc in preds]
        rows.append({"threshold": t, **detection_metrics(kept, gts, radii)})
    return rows


def table(results: list[dict]) -> str:
    lines = ["| weights | AbsRel (median) | δ<1.25 (median) | AbsRel (metric) | δ<1.25 (metric) "
             "| ATE (m) | RPE trans (m) | RPE rot (°) | recall | precision | MPJPE (mm) "
             "| PVE (mm) | PA-MPJPE (mm) | conf AUROC |", "|" + "---|" * 14]
    for r in results:
        md, mt = r["median"]["depth"], r["metric"]["depth"]
        c, p = r["median"]["camera"], r["median"]["people"] or {}
        auroc = (r["median"].get("confidence") or {}).get("auroc", float("nan"))
        lines.append(
            f"| {Path(r['weights']).name} | {md['abs_rel']:.3f} | {md['delta_1.25']:.3f} | "
            f"{mt['abs_rel']:.3f} | {mt['delta_1.25']:.3f} | {c['ate']:.3f} | "
            f"{c['rpe_trans']:.3f} | {c['rpe_rot_deg']:.2f} | {p.get('recall', float('nan')):.3f}"
            f" | {p.get('precision', float('nan')):.3f} | {p.get('mpjpe', float('nan')):.0f} | "
            f"{p.get('pve', float('nan')):.0f} | {p.get('pa_mpjpe', float('nan')):.0f} | "
            f"{auroc:.3f} |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--run", type=Path, help="a training run folder (curves)")
    ap.add_argument("--test", type=Path, help="test sequences")
    ap.add_argument("--weights", type=Path, nargs="*", default=[])
    ap.add_argument("--frames", type=int, default=None, help="first N frames per sequence")
    ap.add_argument("--every", type=int, default=200)
    ap.add_argument("--nms", type=int, nargs="*", default=None,
                    help="detection sweeps with these NMS kernels (default: the file's)")
    ap.add_argument("--png", type=Path, default=None)
    ap.add_argument("--out", type=Path, required=True, help="output stem (.json, .md)")
    args = ap.parse_args()
    md, res = [], {}
    if args.run:
        md += ["## Curves", "", curves(args.run, args.every, args.png), ""]
    if args.weights:
        results = [evaluate(w, args.test, args.frames) for w in args.weights]
        res["eval"] = results
        md += ["## Test sequences", "", table(results), ""]
        conf = results[0]["median"].get("confidence")
        if conf:
            md += ["## What a world-confidence threshold keeps", "",
                   f"{Path(results[0]['weights']).name}: AUROC of the confidence against the "
                   f"per-pixel depth error {conf['auroc']:.3f} (self), "
                   f"{conf['auroc_world']:.3f} (world), mean of {conf['sequences']} sequences",
                   "", "| keep | threshold | AbsRel kept | AbsRel dropped |", "|---|---|---|---|"]
            md += [f"| {r['keep']:.2f} | {r['threshold']:.4f} | {r['abs_rel_kept']:.3f} | "
                   f"{r['abs_rel_dropped']:.3f} |" for r in conf["sweep_world"]] + [""]
        for k in args.nms or [None]:
            sweep = detection_sweep(args.weights[0], args.test, args.frames, nms_kernel=k)
            res[f"detection_sweep_nms{k or 'file'}"] = sweep
            md += [f"## Detection against the score threshold (NMS {k or 'of the file'})", "",
                   "| threshold | recall | precision | F1 |", "|---|---|---|---|"]
            md += [f"| {r['threshold']:.2f} | {r['recall']:.3f} | {r['precision']:.3f} | "
                   f"{r['f1']:.3f} |" for r in sweep] + [""]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.with_suffix(".json").write_text(json.dumps(res, indent=1, default=float))
    args.out.with_suffix(".md").write_text("\n".join(md))
    print("\n".join(md))


if __name__ == "__main__":
    main()

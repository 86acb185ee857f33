"""The numbers of docs/models.md and docs/results.md for trained decoders.

``curves``: the training curves of decoder runs (``log.jsonl``): a markdown table every
``--every`` steps (means of the logged steps since the previous row) and a PNG of the input and
held-out view PSNR (train, smoothed; validation points).

``nvs``: the [eval] novel-view protocol (``gush3r.eval.nvs.nvs``) on test sequences for
rows ``LABEL=DECODERS[:oracle][:VIEWS][:NAME=VALUE,...]`` (a decoders file from ``gush3r
train export``; the shipped tiny prior, or the oracle prior over the ground truth; input views
per window; reconstructor settings overriding the file's, e.g. ``voxel_size=0.02`` or
``human_vertex_depth_tolerance=inf``), written to ``--out`` as JSON and markdown (input-view
and held-out-view tables, and the mean number of scene Gaussians per window).

    python scripts/decoder_report.py curves --runs runs/scene runs/human --out runs/report
    python scripts/decoder_report.py nvs --test data/test --limit 10 --out runs/report/nvs \\
        --row "gush3r=gush3r/weights/gush3r-tiny.safetensors:model:4" \\
        --row "gush3r + GT prior=gush3r/weights/gush3r-tiny.safetensors:oracle:4"
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def _smooth(ys: list[float], n: int = 20) -> list[float]:
    return [sum(ys[max(0, i - n + 1):i + 1]) / len(ys[max(0, i - n + 1):i + 1])
            for i in range(len(ys))]


def curves(runs: list[Path], every: int, out: Path) -> str:
    """The curves table (markdown) of each run, and ``out/curves.png``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(runs), figsize=(5 * len(runs), 3.6), squeeze=False)
    text = []
    for ax, run in zip(axes[0], runs, strict=True):
        rows = [json.loads(x) for x in (run / "log.jsonl").read_text().splitlines()]
        # a run stopped between checkpoints logs its last steps twice: keep the later ones
        rows = list({(r["split"], r["step"]): r for r in rows}.values())
        rows.sort(key=lambda r: r["step"])
        train = [r for r in rows if r["split"] == "train" and r.get("psnr_input", 0) > 0]
        val = [r for r in rows if r["split"] == "val"]
        terms = [k for k in ("loss", "mse", "lpips", "depth", "part", "sil", "reg",
                             "psnr_input", "psnr_heldout") if train and k in train[0]]
        lines = [f"**{run.name}**", "", "| step | " + " | ".join(terms) + " | val PSNR input |"
                 " val PSNR held-out |", "|" + "---|" * (len(terms) + 3)]
        last = 0
        for r in train:
            if r["step"] - last < every and r is not train[-1]:
                continue
            win = [x for x in train if last < x["step"] <= r["step"]]
            last = r["step"]
            cells = [f"{sum(x[k] for x in win) / len(win):.3f}" for k in terms]
            v = [x for x in val if x["step"] <= r["step"]]
            vi = f"{v[-1]['psnr_input']:.2f}" if v else "-"
            vh = f"{v[-1]['psnr_heldout']:.2f}" if v else "-"
            lines.append(f"| {r['step']} | " + " | ".join(cells) + f" | {vi} | {vh} |")
        text.append("\n".join(lines))
        for k, c in (("psnr_input", "C0"), ("psnr_heldout", "C1")):
            xs = [r["step"] for r in train]
            ax.plot(xs, _smooth([r[k] for r in train]), color=c, label=f"train {k[5:]}")
            ax.plot([r["step"] for r in val], [r[k] for r in val], "o", color=c,
                    label=f"val {k[5:]}")
        ax.set_title(run.name)
        ax.set_xlabel("step")
        ax.set_ylabel("PSNR (dB)")
        ax.legend(fontsize=7)
    fig.tight_layout()
    out.mkdir(parents=True, exist_ok=True)
    fig.savefig(out / "curves.png", dpi=110)
    return "\n\n".join(text)


def _row(spec: str) -> tuple[str, str, bool, int, dict[str, float]]:
    label, _, rest = spec.partition("=")
    parts = rest.split(":")
    path = parts[0]
    oracle = len(parts) > 1 and parts[1] == "oracle"
    views = int(parts[2]) if len(parts) > 2 and parts[2] else 4
    settings = {}
    if len(parts) > 3 and parts[3]:
        for item in parts[3].split(","):
            name, _, value = item.partition("=")
            settings[name] = float(value)
    return label, path, oracle, views, settings


def nvs_rows(specs: list[str], test: Path, limit: int | None, out: Path) -> dict:
    from dataclasses import replace

    import torch

    from gush3r.data.open import open_dataset
    from gush3r.eval.lpips import LPIPS
    from gush3r.eval.nvs import NVSConfig, nvs
    from gush3r.eval.report import nvs_table
    from gush3r.stream.model import load_model

    seqs = open_dataset(test, "synth")[:limit]
    lp = LPIPS("alex")
    rows = []
    for spec in specs:
        label, path, oracle, views, settings = _row(spec)
        t0 = time.perf_counter()
        m = load_model(oracle=oracle, decoders=path)
        m.name = label
        if settings:
            m.config = replace(m.config, **{k: (int(v) if isinstance(getattr(m.config, k), int)
                                                else v) for k, v in settings.items()})
        with torch.no_grad():
            r = nvs(m, seqs, NVSConfig(views=views), lpips=lp)
        r["seconds"] = time.perf_counter() - t0
        r["views"] = views
        r["settings_override"] = settings
        r["scene_gaussians"] = sum(w["scene_gaussians"] for w in r["windows"]) / len(r["windows"])
        r.pop("windows")
        rows.append(r)
        print(f"{label}: input PSNR {r['input']['full']['psnr']:.2f}, held-out "
              f"{r['target']['full']['psnr']:.2f}, {r['scene_gaussians']:.0f} scene Gaussians "
              f"({r['seconds']:.0f} s)", flush=True)
    sizes = "\n".join(f"| {r['model']} | {r['scene_gaussians']:.0f} |" for r in rows)
    md = ("### Input views\n\n" + nvs_table(rows, "input") + "\n\n### Held-out views\n\n"
          + nvs_table(rows, "target") + "\n\n### Scene Gaussians per window\n\n"
          "| Method | Gaussians |\n|---|---|\n" + sizes + "\n")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps({"sequences": [str(s.path) for s in seqs],
                                                    "rows": rows}, indent=1, default=float))
    out.with_suffix(".md").write_text(md)
    print(md)
    return {"rows": rows}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("curves")
    c.add_argument("--runs", type=Path, nargs="+", required=True)
    c.add_argument("--every", type=int, default=100)
    c.add_argument("--out", type=Path, required=True)
    n = sub.add_parser("nvs")
    n.add_argument("--test", type=Path, required=True)
    n.add_argument("--row", action="append", required=True,
                   help="LABEL=DECODERS[:model|oracle][:VIEWS]")
    n.add_argument("--limit", type=int, default=None)
    n.add_argument("--out", type=Path, required=True)
    a = ap.parse_args()
    if a.cmd == "curves":
        md = curves(a.runs, a.every, a.out)
        (a.out / "curves.md").write_text(md + "\n")
        print(md)
    else:
        nvs_rows(a.row, a.test, a.limit, a.out)


if __name__ == "__main__":
    main()

"""Markdown tables of protocol results, shaped like the paper's tables."""

from __future__ import annotations

import math

__all__ = ["depth_table", "geometry_table", "nvs_table", "speed_table", "table"]


def _f(x, digits: int) -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{digits}f}"


def nvs_table(rows: list[dict], views: str = "target") -> str:
    """Tables 2/3/6 of the paper: per model row, PSNR / SSIM / LPIPS on the full image
    ("Human-Scene"), the scene and the people, and the stream's frames/s; ``views`` is
    ``"target"`` (held-out frames) or ``"input"``; a row evaluated with ``--refine`` is
    followed by one row per budget (its FPS is the stream's)."""
    head = ("| Method | Human-Scene PSNR ↑ | SSIM ↑ | LPIPS ↓ | Scene PSNR ↑ | SSIM ↑ | LPIPS ↓ "
            "| Human PSNR ↑ | SSIM ↑ | LPIPS ↓ | FPS ↑ |")
    lines = [head, "|" + "---|" * 11]
    for r in rows:
        variants = [(r["model"], r)] + [
            (f"{r['model']} + refine {b['seconds']:g} s ({b['mean_steps']:.0f} steps)", b)
            for b in r.get("refined") or []]
        for name, v in variants:
            cells = [name]
            for region in ("full", "scene", "human"):
                m = v[views][region]
                cells += [_f(m["psnr"], 2), _f(m["ssim"], 3), _f(m["lpips"], 3)]
            cells.append(_f(r["stream_fps"], 2))
            lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def depth_table(rows: list[dict]) -> str:
    """Table 5 of the paper: AbsRel and delta < 1.25 (and SqRel, RMSE) per depth source."""
    lines = ["| Method | AbsRel ↓ | δ < 1.25 ↑ | SqRel ↓ | RMSE ↓ | sequences |",
             "|---|---|---|---|---|---|"]
    for r in rows:
        for source, label in (("prior", "prior depth"), ("render", "rendered Gaussians")):
            if source not in r:  # a prior-only evaluation
                continue
            m = r[source]
            if "error" in m:
                lines.append(f"| {r['model']}: {label} | - | - | - | - | 0 |")
                continue
            lines.append(f"| {r['model']}: {label} | {_f(m['abs_rel'], 3)} | "
                         f"{_f(m['delta_1.25'], 3)} | {_f(m['sq_rel'], 3)} | "
                         f"{_f(m['rmse'], 3)} | {m['num_sequences']} |")
    return "\n".join(lines)


def geometry_table(rows: list[dict]) -> str:
    """The prior's cameras (ATE, RPE) and people (detection, MPJPE / PVE) per model row."""
    lines = ["| Method | ATE (m) ↓ | RPE trans (m) ↓ | RPE rot (°) ↓ | recall ↑ | precision ↑ "
             "| MPJPE (mm) ↓ | PVE (mm) ↓ | PA-MPJPE (mm) ↓ |", "|" + "---|" * 9]
    for r in rows:
        c, p = r.get("camera") or {}, r.get("people") or {}
        lines.append(f"| {r['model']} | {_f(c.get('ate'), 3)} | {_f(c.get('rpe_trans'), 3)} | "
                     f"{_f(c.get('rpe_rot_deg'), 2)} | {_f(p.get('recall'), 3)} | "
                     f"{_f(p.get('precision'), 3)} | {_f(p.get('mpjpe'), 1)} | "
                     f"{_f(p.get('pve'), 1)} | {_f(p.get('pa_mpjpe'), 1)} |")
    return "\n".join(lines)


def speed_table(rows: list[dict]) -> str:
    """Seconds per frame of each stage, frames/s and peak memory, per model row."""
    stages = list(rows[0]["seconds_per_frame"]) if rows else []
    lines = ["| Method | " + " | ".join(f"{s} (s)" for s in stages) + " | FPS | peak RSS (MB) |",
             "|" + "---|" * (len(stages) + 3)]
    for r in rows:
        t = r["seconds_per_frame"]
        lines.append(f"| {r['model']} | " + " | ".join(_f(t[s], 4) for s in stages)
                     + f" | {_f(r['fps'], 2)} | {r['peak_rss_mb']:.0f} |")
    return "\n".join(lines)


def table(protocol: str, rows: list[dict]) -> str:
    """The markdown report of one protocol's result rows."""
    if protocol == "nvs":
        v = rows[0]["settings"]["views"] if rows else "?"
        return (f"Held-out views ({v}-view input):\n\n{nvs_table(rows, 'target')}\n\n"
                f"Input views:\n\n{nvs_table(rows, 'input')}\n")
    if protocol == "depth":
        return (f"Video depth ({rows[0]['settings']['align']} alignment per sequence):\n\n"
                f"{depth_table(rows)}\n\nThe prior's cameras and people (same pass; people "
                f"not scored for the oracle):\n\n{geometry_table(rows)}\n")
    if protocol == "speed":
        return speed_table(rows) + "\n"
    raise ValueError(f"unknown protocol {protocol!r}")

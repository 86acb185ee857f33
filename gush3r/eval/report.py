"""Markdown tables of protocol results, shaped like the paper's tables."""

from __future__ import annotations

import math

__all__ = ["depth_table", "geometry_table", "nvs_table", "real_table", "speed_table", "table"]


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


def _reg(r: dict) -> str:
    ref = r.get("reference")
    if not ref:
        return "-"
    notes = ["relaxed"] if ref.get("relaxed") else []
    if not ref["enough"]:
        notes.append(f"field of view {ref['fov_deg']:.0f}°: left out"
                     if ref.get("left_out") == "field of view" else "too few: left out")
    mark = f" ({', '.join(notes)})" if notes else ""
    return f"{ref['registered']}/{r['frames']}{mark}"


def _section(out: list[str], title: str, header: str) -> None:
    """Append a titled markdown table's head: a blank line, the title, a blank line, the
    header row and its separator (as many columns as the header has)."""
    out += ["", title, "", header, "|" + "---|" * (header.count("|") - 1)]


def real_table(result: dict) -> str:
    """The real-footage protocol's report (:func:`gush3r.eval.real.real`): cameras against
    COLMAP, depth at its points, held-out views, people and speed, one row per clip, and the
    summary."""
    rows = [r for r in result["clips"] if "error" not in r]
    out = [f"Model: {result['model']}. Clips: {len(rows)} evaluated"
           + (f", {len(result['missing'])} not found ("
              + ", ".join(m["clip"] for m in result["missing"]) + ")"
              if result.get("missing") else "") + "."]
    for r in result["clips"]:
        if "error" in r:
            out.append(f"- {r['clip']}: failed: {r['error']}")
        elif r.get("note"):
            out.append(f"- {r['clip']}: {r['note']}")
    _section(out, "Cameras against COLMAP (rotation relative to the first frame; ATE after "
                  "sim(3), as a fraction of COLMAP's path):",
             "| Clip | camera | frames | COLMAP registered | rot. err. median (°) | max (°) | "
             "total rot. ours (°) | COLMAP (°) | ATE / path | focal ours / COLMAP |")
    for r in rows:
        c = r.get("cameras") or {}
        scored = c.get("scored")

        def cell(k: str, d: int = 2, c=c, scored=scored) -> str:
            return _f(c.get(k), d) if scored else "-"

        out.append(f"| {r['clip']} | {r['manifest']['camera']} | {r['frames']} | {_reg(r)} | "
                   f"{cell('rot_err_median_deg')} | {cell('rot_err_max_deg')} | "
                   f"{cell('total_rot_deg')} | {cell('ref_total_rot_deg')} | "
                   f"{cell('ate_fraction', 3)} | {_f(c.get('focal_ratio'), 2)} |")
    _section(out, "Our cameras alone, every clip (a still camera should show about 0; the "
                  "manifest's camera motion beside):",
             "| Clip | camera | total rot. (°) | max rot. from the first (°) | median step (°) | "
             "path extent (m) |")
    for r in rows:
        m = r.get("own_motion")
        if m:
            out.append(f"| {r['clip']} | {r['manifest']['camera']} | "
                       f"{_f(m['total_rot_deg'], 2)} | {_f(m['max_rot_deg'], 2)} | "
                       f"{_f(m['step_rot_median_deg'], 3)} | {_f(m['path_extent'], 3)} |")
    _section(out, "Depth of the prior at COLMAP's points, off the people (one median scale per "
                  "clip; the metric scale cannot be checked):",
             "| Clip | points | AbsRel ↓ | δ < 1.25 ↑ | per-frame scale spread (log) | "
             "camera scale / depth scale |")
    for r in rows:
        d = r.get("depth")
        if not d:
            out.append(f"| {r['clip']} | - | - | - | - | - |")
            continue
        out.append(f"| {r['clip']} | {d['points']} | {_f(d['abs_rel'], 3)} | "
                   f"{_f(d['delta_1.25'], 3)} | {_f(d['frame_scale_spread'], 3)} | "
                   f"{_f(d.get('scale_ratio'), 2)} |")
    _section(out, "Held-out frames rendered from COLMAP's cameras (reconstruct from every k-th "
                  "frame; static: off the people):",
             "| Clip | k | PSNR ↑ | SSIM ↑ | LPIPS ↓ | static PSNR ↑ | SSIM ↑ | LPIPS ↓ | "
             "input PSNR ↑ | input, own cameras ↑ | frames |")
    for r in rows:
        for n in r.get("nvs", []):
            if "error" in n:
                out.append(f"| {r['clip']} | {n['every']} | {n['error']} |" + " |" * 8)
                continue
            variants = [("", n)] + ([(f" + refine {n['refined']['seconds']:g} s "
                                       f"({n['refined']['steps']} steps)", n["refined"])]
                                    if "refined" in n else [])
            for label, v in variants:
                t, st = v["target"]["full"], v["target"]["static"]
                out.append(f"| {r['clip']}{label} | {n['every']} | {_f(t['psnr'], 2)} | "
                           f"{_f(t['ssim'], 3)} | {_f(t['lpips'], 3)} | {_f(st['psnr'], 2)} | "
                           f"{_f(st['ssim'], 3)} | {_f(st['lpips'], 3)} | "
                           f"{_f(v['input']['full']['psnr'], 2)} | "
                           f"{_f(v.get('input_own_camera_psnr'), 2) if not label else '-'} | "
                           f"{t['frames']} |")
    _section(out, "People (tracks against the manifest's count) and speed (the stream, per "
                  "stage, median s/frame):",
             "| Clip | people | tracks | phantom | missed | tracks / person | frames counted "
             "right | median lifetime (frames) | FPS | prior (s) | scene (s) | humans (s) |")
    for r in rows:
        p, sp = r["people"], r["speed"]
        t = sp["seconds_per_frame"]
        bg = f" (+{p['background']} far)" if p.get("background") else ""
        out.append(f"| {r['clip']} | {p['people']}{bg} | {p['tracks']} | {p['phantom_tracks']} | "
                   f"{p['missed_people']} | {_f(p['tracks_per_person'], 1)} | "
                   f"{_f(p['frames_count_right'], 2)} | {_f(p['lifetime_median'], 0)} | "
                   f"{_f(sp['fps'], 2)} | {_f(t.get('prior'), 3)} | "
                   f"{_f(t.get('scene decoder', 0) + t.get('filter+merge', 0), 3)} | "
                   f"{_f(t.get('humans'), 3)} |")
    s = result.get("summary") or {}
    if s:
        nv = "; ".join(f"every {k.split('_')[1]}{' refined' if k.endswith('refined') else ''}: "
                       f"held-out PSNR {_f(v['full'], 2)} (static {_f(v['static'], 2)})"
                       for k, v in s.items() if k.startswith("every_"))
        out += ["", f"Summary (medians over clips): rotation error "
                    f"{_f(s['rot_err_median_deg'], 2)}° over {s['camera_clips']} clips with "
                    f"cameras, total rotation ours / COLMAP "
                    f"{_f(s['total_rot_ratio'], 3)}, ATE / path {_f(s['ate_fraction'], 3)}; depth "
                    f"AbsRel {_f(s['depth_abs_rel'], 3)}, δ {_f(s['depth_delta'], 3)}; {nv}; "
                    f"{s['tracks']} tracks for {s['people']} people ({s['phantom_tracks']} "
                    f"phantom at least, {s['missed_people']} missed); {_f(s['fps'], 2)} "
                    f"frames/s."]
    return "\n".join(out) + "\n"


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

"""One picture per clip of the real-footage protocol: the input frame, the reconstruction from
the input camera, a held-out frame and its render from the reference camera, and our camera
path against the reference's seen from above (:func:`clip_figure`); :func:`sheet` stacks
several clips' pictures into one."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

__all__ = ["camera_paths", "clip_figure", "figure_frame", "reference_depth_scale", "sheet",
           "top_view"]

from gush3r.eval.colmap import ColmapReference
from gush3r.eval.real_metrics import fit_reference_sim3, transform_reference

OURS = (230, 60, 50)
REFERENCE = (40, 170, 70)


def top_view(ours: np.ndarray, ref: np.ndarray, size: int, tick: float) -> Tensor:
    """``(size, size, 3)`` image in [0, 1]: camera centres and viewing directions of ``ours``
    (red) and ``ref`` (green), ``(F, 4, 4)`` poses in one world, seen from above the first
    reference camera (its x to the right, its z, the viewing direction, up); ``tick`` is the
    length of the viewing-direction marks in world units."""
    from PIL import Image, ImageDraw

    R0, c0 = ref[0, :3, :3], ref[0, :3, 3]

    def plane(x: np.ndarray) -> np.ndarray:  # world points -> (right, forward)
        loc = (x - c0) @ R0
        return np.stack([loc[:, 0], loc[:, 2]], -1)

    paths = []
    for poses, colour in ((ref, REFERENCE), (ours, OURS)):
        c = poses[:, :3, 3]
        tip = c + tick * poses[:, :3, 2]
        paths.append((plane(c), plane(tip), colour))
    allp = np.concatenate([np.concatenate([a, b]) for a, b, _ in paths])
    lo, hi = allp.min(0), allp.max(0)
    span = float(max((hi - lo).max(), 1e-9)) * 1.15
    mid = (lo + hi) / 2
    img = Image.new("RGB", (size, size), (255, 255, 255))
    draw = ImageDraw.Draw(img)

    def px(p: np.ndarray) -> list[tuple[float, float]]:
        q = (p - mid) / span * (size - 8)
        return [(size / 2 + x, size / 2 - y) for x, y in q]

    for c, tip, colour in paths:
        pc, pt = px(c), px(tip)
        step = max(1, len(pc) // 12)
        for i in range(0, len(pc), step):
            draw.line([pc[i], pt[i]], fill=tuple(v // 2 + 127 for v in colour), width=1)
        if len(pc) > 1:
            draw.line(pc, fill=colour, width=2)
        draw.ellipse([pc[0][0] - 3, pc[0][1] - 3, pc[0][0] + 3, pc[0][1] + 3], fill=colour)
    draw.text((4, 2), "COLMAP", fill=REFERENCE)
    draw.text((4, 13), "ours", fill=OURS)
    return torch.from_numpy(np.asarray(img).astype(np.float32) / 255)


def figure_frame(n: int, every: tuple[int, ...] = ()) -> int:
    """The clip frame a clip's picture shows as its input: the middle one, moved back to an
    input frame of every novel-view stream (a multiple of each ``k``), so that the frame
    after it is a held-out one and the picture shows two different frames."""
    step = math.lcm(*every) if every else 1
    mid = n // 2
    return mid - mid % step if mid >= step else mid


def _upscale(im: Tensor, factor: int) -> Tensor:
    return im.repeat_interleave(factor, 0).repeat_interleave(factor, 1) if factor > 1 else im


def clip_figure(path: Path, clip, frames, full: dict, ref, row: dict, factor: int = 2) -> Path:
    """Write the clip's picture (see the module docstring) to ``path`` (PNG) and return it."""
    from PIL import Image

    from gush3r.io.atomic import atomic_write_bytes
    from gush3r.io.panels import label_panels

    mid = figure_frame(len(frames), tuple(r["every"] for r in row.get("nvs", [])))
    rec = full["rec"].reconstruction
    with torch.no_grad():
        own = rec.render(rec.camera(mid), mid, background=torch.zeros(3)).rgb.clamp(0, 1)
    panels = [frames.images[mid], own.float().cpu()]
    labels = [f"input frame {frames.indices[mid]}", "ours, input camera"]
    nvs = next((r for r in row.get("nvs", []) if "_renders" in r), None)
    if nvs is not None:
        held = [p for p in sorted(nvs["_renders"]) if p % nvs["every"] != 0]
        if held:
            p = min(held, key=lambda q: (abs(q - mid), -q))  # the nearest, after it on a tie
            panels += [frames.images[p], nvs["_renders"][p]]
            labels += [f"held-out frame {frames.indices[p]}", f"ours, COLMAP camera "
                                                              f"(every {nvs['every']})"]
    H = panels[0].shape[0]
    panels = [_upscale(p, factor) for p in panels]
    if ref.registered.sum() >= 2:
        scale = row.get("depth", {}).get("median_scale")
        scale = scale if scale and np.isfinite(scale) else None
        ours_w, ref_w = camera_paths(full["c2w"].numpy(), ref, scale)
        panels.append(top_view(ours_w, ref_w, H * factor, 0.1 * reference_depth_scale(ref)))
        labels.append("cameras from above")
    img = label_panels(panels, labels)
    import io

    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="PNG")
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, [buf.getvalue()])
    return path


def sheet(paths: list[Path], out: Path, width: int | None = None) -> Path:
    """Stack clip pictures (PNG files) into one, each row scaled to the widest (or
    ``width``) and left-aligned on white."""
    from PIL import Image

    from gush3r.io.atomic import atomic_write_bytes

    ims = [Image.open(p).convert("RGB") for p in paths]
    if not ims:
        raise ValueError("sheet: no pictures")
    W = width or max(i.width for i in ims)
    rows = [i if i.width <= W else i.resize((W, round(i.height * W / i.width))) for i in ims]
    canvas = Image.new("RGB", (W, sum(r.height for r in rows)), (255, 255, 255))
    y = 0
    for r in rows:
        canvas.paste(r, (0, y))
        y += r.height
    import io

    buf = io.BytesIO()
    canvas.save(buf, format="PNG", optimize=True)
    atomic_write_bytes(out, [buf.getvalue()])
    return out


def camera_paths(ours: np.ndarray, ref: ColmapReference, scale: float
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Our ``(F, 4, 4)`` cameras mapped into the reference world (registered frames) by the
    camera fit with the given scale, and the reference's: for the top view."""
    idx = np.flatnonzero(ref.registered)
    s, R, t = fit_reference_sim3(ours[idx], ref.c2w[idx], scale=scale)
    return transform_reference(ours[idx], s, R, t), ref.c2w[idx]


def reference_depth_scale(ref: ColmapReference) -> float:
    """A typical distance from the reference cameras to their points (for drawing)."""
    d = []
    for f in np.flatnonzero(ref.registered)[:: max(1, ref.num_frames // 10)]:
        z, _ = ref.frame_depths(int(f))
        if len(z):
            d.append(float(np.median(z)))
    return float(np.median(d)) if d else 1.0

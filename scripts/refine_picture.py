"""The README's before/after picture of the test-time refinement (issue [refine]).

A clip out of the synthetic training domain: ``benchmarks/stream.py``'s garden clip (the real
captured points of Mip-NeRF 360's "garden", ``../shared/data``, rendered along a 15-degree
swing) written as PNG frames; ``gush3r reconstruct`` with the shipped model; ``gush3r refine``
of that result into a second folder; then frame ``--frame`` of each, rendered from its own
input camera, beside the input:

    input (the network image) | feed-forward | refined (S s)

and a second row the same for ``gush3r demo``'s synthetic sequence with two people (test
seed 0, never trained on). Writes ``--png`` and prints the PSNR of the panels against the
input.

    python scripts/refine_picture.py --work /tmp/refine_pic --seconds 60 \\
        --png docs/images/refine_garden.png

``--clip PATH`` takes a real video or frame folder for the first row instead (its first
``--frames`` frames), e.g. a [real-eval] clip:

    python scripts/refine_picture.py --work /tmp/refine_pic --seconds 60 \\
        --clip ~/gush3r-clips/cut3r-hall/frames --png docs/images/refine_before_after.png
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
for _p in (ROOT, ROOT / "benchmarks"):
    if str(_p) not in sys.path:
        sys.path.insert(0, str(_p))


def panel(rec_dir: Path, frame: int):
    """Frame ``frame`` of the result in ``rec_dir`` from its own camera, ``(H, W, 3)``."""
    import torch

    from gush3r.camera import Camera
    from gush3r.stream import Reconstruction

    rec = Reconstruction.load(rec_dir)
    c = rec.camera(frame)
    cam = Camera(c.K.float(), c.c2w.float(), c.width, c.height)
    with torch.no_grad():
        return rec.render(cam, frame, background=torch.zeros(3), mode="rgb").rgb.clamp(0, 1)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--work", required=True, help="a new folder for the clip and results")
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--frames", type=int, default=24)
    ap.add_argument("--frame", type=int, default=12)
    ap.add_argument("--png", default=str(ROOT / "docs" / "images" / "refine_garden.png"))
    ap.add_argument("--clip", help="a real video or frame folder for the first row")
    a = ap.parse_args(argv)

    import torch
    from stream import garden_clip

    from gush3r.app.demo import DemoConfig, run_demo
    from gush3r.app.reconstruct import ReconstructConfig, reconstruct
    from gush3r.app.refine import refine_result
    from gush3r.eval.metrics import psnr
    from gush3r.io.image import load_image, save_image

    work = Path(a.work)
    work.mkdir(parents=True, exist_ok=False)
    if a.clip:
        clip = Path(a.clip).expanduser()
    else:
        clip = work / "garden"
        clip.mkdir()
        for t, im in enumerate(garden_clip(a.frames, 384, 288)):
            save_image(clip / f"frame_{t:04d}.png", torch.from_numpy(im).float() / 255)
    ff = work / "feedforward"
    reconstruct(str(clip), ff, ReconstructConfig(size=256, orbit_frames=24,
                                                 max_frames=a.frames, video_size=540),
                progress=False)
    run_demo(work / "demo", DemoConfig(frames=a.frames), progress=False, log=lambda _: None)
    rows, out = [], {}
    first = clip.stem if a.clip else "garden"
    for name, src in ((first, ff), ("demo", work / "demo" / "reconstruction")):
        refined = work / f"{name}_refined"
        summary = refine_result(src, seconds=a.seconds, out=refined, progress=False)
        net = load_image(src / "images" / f"frame_{a.frame:06d}.jpg")
        before, after = panel(src, a.frame), panel(refined, a.frame)
        rows.append(torch.cat([net, before, after], 1))
        r = summary["refine"]
        out[name] = {"psnr_feedforward": float(psnr(before, net)),
                     "psnr_refined": float(psnr(after, net)), "steps": r["steps"],
                     "seconds": r["seconds"], "frames": r["frames"],
                     "probe_before": r["psnr_before"], "probe_after": r["psnr_after"],
                     "gaussians": [r["gaussians_before"], r["gaussians_after"]]}
    width = max(x.shape[1] for x in rows)
    rows = [torch.nn.functional.pad(x, (0, 0, 0, width - x.shape[1])) for x in rows]
    save_image(Path(a.png), torch.cat(rows, 0))
    print(json.dumps(out, indent=1))
    (work / "picture.json").write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

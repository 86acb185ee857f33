"""The implausibility warning on the real clips: with the stream's cameras (the default
tracker, or ``--cameras prior``) and with the same reconstruction's cameras forced still.

The camera check of :func:`gush3r.app.plausibility.check_plausibility` should stay silent
where the cameras follow the footage and fire where they do not. Each clip is streamed once
per camera source (the shipped model); the still case reuses the stream's reconstruction
with every frame's camera replaced by the first frame's.

    python scripts/plausibility_real.py --clips /work/shared/data --clips ~/gush3r-clips \\
        --out plaus.json

Prints per clip: the manifest's camera motion, then per case whether the camera warning
fired and the pairs it rests on (unexplained / moved).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from gush3r.app.plausibility import check_plausibility
from gush3r.camera import Camera
from gush3r.eval.clips import find_clips
from gush3r.eval.real import load_clip_frames
from gush3r.stream import StreamingReconstructor
from gush3r.stream.model import ModelSpec, load_model


class StillCameras:
    """A reconstruction seen with every frame's camera replaced by the first frame's."""

    def __init__(self, rec) -> None:
        self.rec = rec

    def __len__(self) -> int:
        return len(self.rec)

    def camera(self, t: int) -> Camera:
        c, c0 = self.rec.camera(t), self.rec.camera(0)
        return Camera(c.K, c0.c2w, c.width, c.height)

    def __getattr__(self, name):
        return getattr(self.rec, name)


def camera_check(rec, images) -> dict:
    res = check_plausibility(rec, images)
    cams = res.get("cameras") or {}
    fired = any("camera poses are likely wrong" in w for w in res.get("warnings", []))
    return {"fired": fired, "unexplained": cams.get("pairs_unexplained"),
            "moved": cams.get("pairs_moved"), "pairs": cams.get("pairs"),
            "max_rotation_deg": cams.get("max_rotation_deg")}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--clips", action="append", required=True)
    ap.add_argument("--only", help="these clips only (comma-separated)")
    ap.add_argument("--sources", default="track,prior")
    ap.add_argument("--out", required=True)
    a = ap.parse_args()
    torch.set_num_threads(1)
    clips, _ = find_clips(a.clips, only=a.only.split(",") if a.only else None)
    result = {}
    for clip in clips:
        row = {"camera": clip.camera}
        for source in a.sources.split(","):
            model = load_model(ModelSpec(cameras=source))
            cf = load_clip_frames(clip, model.prior, 640)
            stream = StreamingReconstructor.from_model(model)
            with torch.no_grad():
                for inp in cf.prepared:
                    stream.step(inp)
            rec = stream.reconstruction
            row[source] = camera_check(rec, cf.images)
            if source == a.sources.split(",")[0]:
                row["still"] = camera_check(StillCameras(rec), cf.images)
        result[clip.name] = row
        print(clip.name, clip.camera, {k: (v["fired"], v["unexplained"], v["moved"])
                                       for k, v in row.items() if isinstance(v, dict)},
              flush=True)
    Path(a.out).write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()

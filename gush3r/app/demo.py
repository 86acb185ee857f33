"""``gush3r demo``: the method end to end on what ships with the package.

A short synthetic sequence with two people walking in a room is generated
(:mod:`gush3r.data.synth`), reconstructed with the shipped model (:func:`~gush3r.app.
reconstruct.reconstruct`), and summed up in one picture: the input, the reconstruction from
the input camera, a novel view and its depth. Everything is written into one folder::

    OUT/input/seq_NNNNNNN/     the generated sequence (rgb/, depth, masks, cameras, bodies)
    OUT/reconstruction/        what `gush3r reconstruct` writes (scene.ply, videos, ...)
    OUT/demo.png               input | reconstruction | novel view | depth
    OUT/demo.json              what was run, and the summary
"""

from __future__ import annotations

import re
import time
from dataclasses import dataclass
from pathlib import Path

from gush3r.app.reconstruct import ReconstructConfig, reconstruct
from gush3r.io.jsonfile import write_json

__all__ = ["DemoConfig", "DemoSettings", "run_demo"]

DEMO_FORMAT = "gush3r-demo"


@dataclass
class DemoConfig:
    """The demo's sequence: ``frames`` frames of ``width x height`` with ``people`` people,
    from the test split's seed ``seed`` (never trained on)."""

    frames: int = 24
    width: int = 256
    height: int = 192
    people: int = 2
    seed: int = 0

    def __post_init__(self) -> None:
        if self.frames < 2:
            raise ValueError(f"--frames must be >= 2, got {self.frames}")
        if not 1 <= self.people <= 8:
            raise ValueError(f"--people must be in 1..8, got {self.people}")
        if self.seed < 0:
            raise ValueError(f"--seed must be >= 0, got {self.seed}")


#: what a demo folder holds (an interrupted demo holds some of it, demo.json first)
DEMO_FILES = {"input", "reconstruction", "demo.png", "demo.json"}
#: the files of a generated sequence, inside ``input/seq_NNNNNNN/``
_SEQUENCE_FILE = re.compile(r"(rgb|depth|masks)/\d{6}\.png|meta\.json|cameras\.npz|bodies\.npz")


def demo_files(out: Path) -> set[str]:
    """What of ``out`` the demo wrote (relative paths): ``demo.json``, ``demo.png``, the
    generated sequence's files under ``input/`` (in folders whose ``meta.json`` is a gush3r
    sequence) and the reconstruction's (:func:`gush3r.io.outputs.owned_files`)."""
    from gush3r.io.outputs import owned_files, read_ledger
    from gush3r.stream.result_files import PARTIAL_MARK, result_files

    owned = {"demo.json", "demo.png"}
    for seq in sorted((out / "input").glob("seq_*")):
        if (read_ledger(seq / "meta.json") or {}).get("format") != "gush3r-sequence":
            continue
        for p in seq.rglob("*"):
            rel = p.relative_to(seq).as_posix()
            if p.is_file() and _SEQUENCE_FILE.fullmatch(rel):
                owned.add(f"input/{seq.name}/{rel}")
    rec = out / "reconstruction"
    owned |= {f"reconstruction/{f}"
              for f in owned_files(rec, result_files(rec) | {PARTIAL_MARK})}
    return owned


def _check_demo_folder(out: Path, overwrite: bool) -> None:
    """Refuse an ``out`` the demo may not write (nothing is touched); with ``overwrite``,
    remove a previous demo's files (only those, :func:`demo_files`)."""
    from gush3r.io.outputs import describe_entries, replace_owned

    if out.exists() and not out.is_dir():
        raise FileExistsError(f"{out} is an existing file: choose another --out folder")
    if not out.is_dir() or not any(out.iterdir()):
        return
    names = {p.name for p in out.iterdir()}
    if "demo.json" not in names:
        shown = describe_entries(sorted(names))
        raise FileExistsError(f"{out} holds files that are not a gush3r demo ({shown}); "
                              "nothing was written: choose an empty or new --out folder")
    if not overwrite:
        raise FileExistsError(f"{out} holds a previous gush3r demo: give --overwrite to "
                              "replace it, or another --out; nothing was written")
    replace_owned(out, demo_files(out), what="a previous gush3r demo")


def run_demo(out: str | Path = "demo_out", settings: DemoConfig | None = None, *,
             model: ReconstructConfig | None = None, overwrite: bool = False,
             progress: bool = True, log=print) -> dict:
    """Generate, reconstruct and picture a sequence (see the module docstring); returns what
    ``demo.json`` holds (the settings, the timings and the reconstruction's summary).

    ``out`` must be new or empty, or hold a previous demo and ``overwrite`` be given (then
    only that demo's files are removed: anything else inside makes it refuse, naming it).
    The folder's one-writer lock is held throughout (:mod:`gush3r.io.outputs`)."""
    from gush3r.io.outputs import output_lock

    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with output_lock(out, "gush3r demo"):
        return _run_demo(out, settings, model, overwrite, progress, log)


def _run_demo(out: Path, settings: DemoConfig | None, model: ReconstructConfig | None,
              overwrite: bool, progress: bool, log) -> dict:
    from gush3r.app.videos import label_panels, orbit_camera_at, render_frame, scene_depth
    from gush3r.data.synth import generate_sequences
    from gush3r.io.image import load_image, save_image
    from gush3r.io.outputs import check_can_write
    from gush3r.io.video import VideoWriter  # noqa: F401 - fail early without an encoder
    from gush3r.stream import Reconstruction

    settings = settings or DemoConfig()
    _check_demo_folder(out, overwrite)
    check_can_write(out, 30_000 * settings.frames + int(2e8), what="the demo")
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "demo.json", {"format": DEMO_FORMAT, "status": "running",
                                   "settings": settings.__dict__, "files": ["demo.json"]})
    t0 = time.perf_counter()
    log(f"gush3r demo: generating a {settings.frames}-frame sequence with "
        f"{settings.people} people ({settings.width}x{settings.height})")
    (seq,) = generate_sequences(out / "input", 1, settings.frames, settings.width,
                                settings.height, seed=settings.seed,
                                people=(settings.people, settings.people), split="test",
                                progress=progress, overwrite=True)
    synth_s = time.perf_counter() - t0
    t1 = time.perf_counter()
    rec_dir = out / "reconstruction"
    model = model or ReconstructConfig()
    if not model.images:
        raise ValueError("the demo's picture reads the reconstruction's images/: keep "
                         "ReconstructConfig.images on")
    summary = reconstruct(seq / "rgb", rec_dir, model,
                          progress=progress, log=log)
    rec_s = time.perf_counter() - t1
    rec = Reconstruction.load(rec_dir)
    t = len(rec) // 2
    image = load_image(rec_dir / "images" / f"frame_{t:06d}.jpg")  # as the network saw it
    cam = rec.camera(t)
    rgb, _ = render_frame(rec, cam, t)
    novel = orbit_camera_at(cam, 25.0, scene_depth(rec))
    novel_rgb, novel_depth = render_frame(rec, novel, t)
    panel = label_panels([image, rgb, novel_rgb, novel_depth],
                         [f"input, frame {t}", "reconstruction", "novel view", "depth"])
    picture = save_image(out / "demo.png", panel)
    result = {"format": DEMO_FORMAT, "status": "done", "settings": settings.__dict__,
              "sequence": str(seq),
              "seconds": {"synth": synth_s, "reconstruct": rec_s,
                          "total": time.perf_counter() - t0},
              "picture": str(picture), "reconstruction": summary}
    result["files"] = sorted(demo_files(out))
    write_json(out / "demo.json", result)
    log(f"gush3r demo: done in {result['seconds']['total']:.0f} s (synthetic data "
        f"{synth_s:.0f} s, reconstruction {rec_s:.0f} s) -> {picture}")
    log(f"  look at it: gush3r view {rec_dir}")
    return result


#: the old name of :class:`DemoConfig` (deprecated; kept for one release)
DemoSettings = DemoConfig

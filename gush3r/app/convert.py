"""Conversions behind ``gush3r convert``: Gaussian files between the INRIA PLY and ``.splat``
layouts, and a reconstruction's frames to one PLY each (scene and that frame's people), for
viewers that read single files.
"""

from __future__ import annotations

import os
from pathlib import Path

from gush3r.gaussians import Gaussians

__all__ = ["convert_gaussians", "export_frames", "is_pickle_file", "parse_frame_range"]


def is_pickle_file(path: str | os.PathLike) -> bool:
    """Whether ``path`` is read with Python pickle: a PyTorch zip checkpoint or a raw pickle."""
    with open(path, "rb") as f:
        head = f.read(4)
    return head.startswith(b"PK\x03\x04") or (len(head) >= 2 and head[0] == 0x80
                                              and 2 <= head[1] <= 5)


def convert_gaussians(src: str | os.PathLike, dst: str | os.PathLike, *,
                      overwrite: bool = False) -> tuple[Path, int]:
    """``src`` (``.ply`` or ``.splat``) written as ``dst`` (the other one, or the same kind
    re-written); returns ``(dst, number of Gaussians)``. ``.splat`` keeps colour at SH
    degree 0 and 8-bit colour and opacity (its layout), so PLY -> splat -> PLY loses the
    view-dependent colour. An existing ``dst`` is replaced only with ``overwrite``."""
    from gush3r.io.outputs import check_new_file
    from gush3r.io.ply import load_ply, save_ply
    from gush3r.io.splat import load_splat, save_splat

    src, dst = Path(src), Path(dst)
    readers = {".ply": load_ply, ".splat": load_splat}
    writers = {".ply": save_ply, ".splat": save_splat}
    if src.suffix.lower() not in readers:
        raise ValueError(f"{src}: give a .ply or .splat file")
    if dst.suffix.lower() not in writers:
        raise ValueError(f"{dst}: the output must end in .ply or .splat")
    check_new_file(dst, overwrite=overwrite)
    g: Gaussians = readers[src.suffix.lower()](src)
    return writers[dst.suffix.lower()](dst, g), g.num


def parse_frame_range(text: str | None, num_frames: int) -> range:
    """``"A:B"`` (B excluded), ``"A:B:K"``, ``"A"`` (one frame) or None (all) as a range of
    frames inside ``[0, num_frames)``; errors say what is wrong."""
    if text is None or text == "":
        return range(num_frames)
    parts = str(text).split(":")
    try:
        nums = [int(p) if p else None for p in parts]
    except ValueError:
        raise ValueError(f"--frames {text!r}: give A:B, A:B:K or A (frame numbers)") from None
    if len(nums) == 1:
        a = nums[0]
        if a is None or not 0 <= a < num_frames:
            raise ValueError(f"--frames {text}: frame {a} is outside 0..{num_frames - 1}")
        return range(a, a + 1)
    if len(nums) > 3:
        raise ValueError(f"--frames {text!r}: give A:B, A:B:K or A")
    a = nums[0] or 0
    b = num_frames if nums[1] is None else min(nums[1], num_frames)  # as Python slices
    k = nums[2] if len(nums) == 3 and nums[2] is not None else 1
    if k < 1 or not 0 <= a < b:
        raise ValueError(f"--frames {text}: need 0 <= A < B and K >= 1, with A inside "
                         f"0..{num_frames - 1} (B is cut to {num_frames})")
    return range(a, b, k)


FRAMES_FORMAT = "gush3r-frames"


def export_frames(folder: str | os.PathLike, dst: str | os.PathLike,
                  frames: range | None = None, *, scene: bool = True, overwrite: bool = False,
                  progress: bool = False) -> list[Path]:
    """Each frame of the reconstruction in ``folder`` as ``dst/frame_NNNNNN.ply``: the scene
    (unless ``scene=False``) and the people seen in that frame, posed, in the world frame.

    ``dst`` must be new or empty, or hold a previous export (its ledger ``frames.json``
    lists what it wrote) and ``overwrite`` be given; anything else inside makes it refuse,
    naming it. The folder's one-writer lock is held throughout, and the export is written
    beside ``dst`` and swapped in whole (:func:`gush3r.io.transaction.replace_folder`): a
    failure leaves ``dst`` as it was, and a replacement removes only the previous export's
    files. ``frames.json``, written last, lists the files and says ``complete``."""
    from gush3r.io.outputs import output_lock

    dst = Path(dst)
    with output_lock(dst, "gush3r convert"):
        return _export_frames(Path(folder), dst, frames, scene, overwrite, progress)


def _check_frames_folder(dst: Path, overwrite: bool) -> None:
    from gush3r.io.outputs import describe_entries, read_ledger

    if dst.exists() and not dst.is_dir():
        raise FileExistsError(f"{dst} is an existing file: give a folder for the frames")
    if not dst.is_dir() or not any(dst.iterdir()):
        return
    ledger = read_ledger(dst / "frames.json")
    if ledger is None or ledger.get("format") != FRAMES_FORMAT:
        names = sorted(p.name for p in dst.iterdir())
        raise FileExistsError(f"{dst} holds other files ({describe_entries(names, 3)}); give "
                              "a new or empty folder")
    if not overwrite:
        raise FileExistsError(f"{dst} holds the frames of an earlier export (of "
                              f"{ledger.get('source')}): give --overwrite to replace them, or "
                              "another folder")


def _is_export(folder: Path) -> bool:
    """Whether ``folder`` holds a finished export of frames (its ledger)."""
    from gush3r.io.outputs import read_ledger

    return (read_ledger(folder / "frames.json") or {}).get("format") == FRAMES_FORMAT


def _export_frames(folder: Path, dst: Path, frames: range | None, scene: bool,
                   overwrite: bool, progress: bool) -> list[Path]:
    from gush3r.io.jsonfile import write_json
    from gush3r.io.outputs import check_can_write
    from gush3r.io.ply import save_ply
    from gush3r.io.transaction import replace_folder
    from gush3r.stream import Reconstruction

    rec = Reconstruction.load(folder)
    frames = range(len(rec)) if frames is None else frames
    _check_frames_folder(dst, overwrite)
    check_can_write(dst, what="the frames")
    names = [f"frame_{t:06d}.ply" for t in frames]
    it = frames
    if progress:
        from tqdm import tqdm
        it = tqdm(frames, desc="frames", unit="frame")
    with replace_folder(dst, is_ours=_is_export, command="gush3r convert",
                        what="export of frames") as tmp:
        for t in it:
            if scene:
                g = rec.gaussians_at(t)
            else:
                people = [p.detach().to("cpu") for p in rec.humans_at(t).values()]
                g = Gaussians.cat(people) if people else Gaussians.empty(rec.sh_degree)
            save_ply(tmp / f"frame_{t:06d}.ply", g.detach().to("cpu"))
        write_json(tmp / "frames.json", {
            "format": FRAMES_FORMAT, "source": str(Path(folder).resolve()),
            "frames": list(frames), "scene": scene, "complete": True,
            "files": ["frames.json", *names]})
    return [dst / name for name in names]

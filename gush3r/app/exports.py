"""What other tools read from a reconstruction: cameras (OpenCV and nerfstudio layouts) and each
person's per-frame body parameters.

Pure functions of a :class:`~gush3r.stream.Reconstruction`; the writers put their files in a
result folder atomically (``docs/formats.md`` describes every field).
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from gush3r.io.atomic import atomic_write_bytes
from gush3r.stream import Reconstruction

__all__ = ["OPENCV_TO_OPENGL", "body_tracks", "cameras_json", "source_intrinsics",
           "transforms_json", "write_body_tracks"]

#: c2w (OpenCV: x right, y down, z forward) @ this = c2w in OpenGL / nerfstudio axes
#: (x right, y up, z backward)
OPENCV_TO_OPENGL = np.diag([1.0, -1.0, -1.0, 1.0])


def source_intrinsics(K: np.ndarray, crop: dict) -> np.ndarray:
    """The network image's ``K (3, 3)`` in the source frame's pixels, given how the network
    image was made (``crop``: ``source_size``, ``resized_size`` as ``[W, H]`` and ``crop_box``
    ``[left, top]``: the source resized, then cropped)."""
    (W0, H0), (Wr, Hr), (x0, y0) = crop["source_size"], crop["resized_size"], crop["crop_box"]
    sx, sy = Wr / W0, Hr / H0
    out = np.array(K, dtype=np.float64)
    out[0, 0], out[0, 2] = out[0, 0] / sx, (out[0, 2] + x0) / sx
    out[1, 1], out[1, 2] = out[1, 1] / sy, (out[1, 2] + y0) / sy
    return out


def cameras_json(rec: Reconstruction, *, every: int = 1, fps: float = 30.0,
                 crop: dict | None = None) -> dict:
    """Every frame's camera, OpenCV axes, camera-to-world, in the prior's world (which it
    anchors near the first camera).

    Args:
        every: the source frames between two reconstructed frames (``--every``).
        fps: the source's frame rate (for ``timestamp_s``).
        crop: how the network image was made from a source frame (``source_size``,
            ``resized_size``, ``crop_box``); with it each frame also gets ``K_source``, the
            intrinsics in the source's pixels.

    Returns:
        ``{"convention", "world", "network_crop", "frames": [{"frame", "source_index",
        "timestamp_s", "width", "height", "fx", "fy", "cx", "cy", "K" (3x3), "K_source",
        "c2w" (4x4), "camera_source" ("prior" or "track")}]}``; ``K``, ``width`` and
        ``height`` are the network image's.
    """
    frames = []
    for t in range(len(rec)):
        cam = rec.camera(t)
        K = cam.K.double()
        row = {
            "frame": t, "source_index": t * every, "timestamp_s": t * every / fps,
            "width": cam.width, "height": cam.height,
            "fx": float(K[0, 0]), "fy": float(K[1, 1]), "cx": float(K[0, 2]),
            "cy": float(K[1, 2]), "K": K.tolist()}
        if crop is not None:
            row["K_source"] = source_intrinsics(K.numpy(), crop).tolist()
        row["c2w"] = cam.c2w.double().tolist()
        row["camera_source"] = rec.frame(t).camera_source
        frames.append(row)
    return {"convention": "OpenCV: x right, y down, z forward; c2w maps camera to world "
                          "coordinates; pixel centres at +0.5; K is the network image's "
                          "(the source frame resized to resized_size, then cropped at "
                          "crop_box), K_source the same camera in the source's pixels",
            "world": "the prior's world frame (about the first frame's camera), metres at the "
                     "prior's scale", "network_crop": crop, "frames": frames}


def transforms_json(rec: Reconstruction, image_paths: list[str] | None = None) -> dict:
    """A nerfstudio-style ``transforms.json``: per frame ``fl_x, fl_y, cx, cy, w, h`` and the
    camera-to-world ``transform_matrix`` in OpenGL axes; ``file_path`` when the input frames
    were saved (``image_paths``, relative to the folder)."""
    if image_paths is not None and len(image_paths) != len(rec):
        raise ValueError(f"transforms_json: {len(image_paths)} image paths for {len(rec)} "
                         "frames")
    frames = []
    for t in range(len(rec)):
        cam = rec.camera(t)
        K = cam.K.double()
        row = {"fl_x": float(K[0, 0]), "fl_y": float(K[1, 1]), "cx": float(K[0, 2]),
               "cy": float(K[1, 2]), "w": cam.width, "h": cam.height,
               "transform_matrix": (cam.c2w.double().numpy() @ OPENCV_TO_OPENGL).tolist()}
        if image_paths is not None:
            row["file_path"] = image_paths[t]
        frames.append(row)
    out: dict = {"camera_model": "OPENCV", "k1": 0.0, "k2": 0.0, "p1": 0.0, "p2": 0.0}
    if frames:
        first = frames[0]
        out.update({k: first[k] for k in ("fl_x", "fl_y", "cx", "cy", "w", "h")})
    out["frames"] = frames
    return out


def body_tracks(rec: Reconstruction) -> dict[int, dict[str, np.ndarray]]:
    """Per track id, the frames it was seen in and its camera-frame body parameters there:
    ``frame (F,)``, ``rotations (F, J, 3, 3)``, ``shape (F, S)``, ``expression (F, E)``,
    ``translation (F, 3)`` and the frame's camera ``c2w (F, 4, 4)`` (world = c2w @ camera)."""
    rows: dict[int, list] = {}
    for t in range(len(rec)):
        fr = rec.frame(t)
        for h in fr.humans:
            rows.setdefault(h.track_id, []).append((t, h.body, fr.camera.c2w))
    out = {}
    for tid, items in sorted(rows.items()):
        out[tid] = {
            "frame": np.array([t for t, _, _ in items], dtype=np.int64),
            **{k: np.stack([getattr(b, k)[0].detach().cpu().float().numpy()
                            for _, b, _ in items])
               for k in ("rotations", "shape", "expression", "translation")},
            "c2w": np.stack([c.double().numpy() for _, _, c in items]),
        }
    return out


def write_body_tracks(rec: Reconstruction, folder: Path) -> list[Path]:
    """``humans/track_K_bodies.npz`` for every track (see :func:`body_tracks`)."""
    written = []
    (folder / "humans").mkdir(exist_ok=True)
    model = np.array(rec.body_model_name or "")
    for tid, arrays in body_tracks(rec).items():
        buf = io.BytesIO()
        np.savez(buf, body_model=model, **arrays)
        written.append(atomic_write_bytes(folder / "humans" / f"track_{tid}_bodies.npz",
                                          [buf.getvalue()]))
    return written


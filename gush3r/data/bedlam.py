"""BEDLAM (Black et al., CVPR 2023) sequences, read in place.

Release read: the BEDLAM (v1) per-scene downloads of https://bedlam.is.tue.mpg.de (images
``-png``, ground truth ``-gt``, depth and masks), extracted into one folder per scene, plus the
processed SMPL-X labels (``bedlam_labels/all_npz_12_{training,validation}.zip``, one
``<scene>_6fps.npz`` or ``<scene>_30fps.npz`` per scene), as
``AdrienBousquieEPFL/Human3R`` (``docs/train.md``, ``scripts/fetch_bedlam.sh``,
``datasets_preprocess/preprocess_bedlam.py``, modified from CUT3R's) reads them::

    SCENE/                                   e.g. 20221019_3-8_250_highbmihand_orbit_stadium
      be_seq.csv                             sequences and their bodies
      png/seq_000000/seq_000000_0000.png     1280x720 frames at 30 fps (or every 5th: 6 fps)
      ground_truth/camera/seq_000000_camera.csv
      depth/seq_000000/seq_000000_0000_depth.exr
      masks/seq_000000/seq_000000_0000_env.png        255 = environment
      masks/seq_000000/seq_000000_0000_00_body.png    actor 00's body (and _clothing, _hair)
    LABELS/SCENE_6fps.npz                    SMPL-X per (person, image)

Facts and their sources:

- **Units and axes** (``PerceivingSystems/bedlam_render``, ``unreal/render/
  unreal_coordinate_system.md``): Unreal coordinates, centimetres, X forward, Y right, Z up;
  the camera looks along +X; rotations yaw (about world Z, left-handed: positive turns right),
  then pitch (about the new local Y: positive looks up), then roll (about the new local X:
  positive turns clockwise). We convert the world to a right-handed, OpenCV-like frame in
  metres, ``(x, y, z)_ours = (Y, -Z, X)_unreal / 100`` (the permutation of BEDLAM's
  ``data_processing/df_full_body.py``, ``unreal2cv2``, and Human3R's
  ``convert_translation_to_opencv``), and the camera to OpenCV axes (x = the camera's right,
  y = its down, z = its forward), which gives the same world-to-camera rotation as Human3R's
  ``convert_rotation_to_opencv(rotation_matrix_unreal(yaw, pitch, roll))``.
- **Camera CSV** (``ground_truth/camera/<seq>_camera.csv``, columns ``name,x,y,z,yaw,pitch,
  roll,focal_length,sensor_width,sensor_height,hfov``, one row per image ``name``): the
  position in cm, angles in degrees, focal length and the 36 x 20.25 mm sensor in mm. ``K``:
  ``fx = focal_length / sensor_width * W``, ``fy = focal_length / sensor_height * H``,
  ``cx = W / 2``, ``cy = H / 2`` (``df_full_body.py``, ``get_cam_int``; Human3R the same).
  The principal point at the image centre is ``W / 2`` exactly with pixel centres at
  ``+0.5``, our convention.
- **Depth** (``bedlam_render``, ``tools/post_render_pipeline/exr_save_depth_masks.py``): a
  one-channel float32 EXR, channel ``Depth``, Unreal's scene depth in cm (z-depth); Human3R
  reads ``channels['Depth']`` and divides by 100. Non-finite depths and depths over
  ``max_depth_m`` (200 m, as Human3R's and CUT3R's BEDLAM loaders,
  ``src/dust3r/datasets/bedlam.py``) are invalid. The EXR is decoded by
  :func:`gush3r.io.exr.read_exr_channel` (NONE, RLE, ZIPS, ZIP compression; the files are
  ZIP); other compressions need the ``OpenEXR`` package.
- **Masks** (``exr_save_depth_masks.py``, ``process_masks``): ``<frame>_env.png`` is 255 on
  the environment (Human3R inverts it to a human mask); ``<frame>_{k:02}_{body,clothing,
  hair}.png`` are 255 on actor ``k``, the ``k``-th body of the sequence in ``be_seq.csv``
  (the render script names actors ``be_actor_{index:02}``, ``unreal/render/Core/Python/
  create_level_sequences_csv.py``). Instance id ``k + 1`` = person ``k``. Non-environment
  pixels in no actor's mask go to the only person of a one-person sequence, else stay 0.
- **Bodies** (``pixelite1201/BEDLAM``, ``data_processing/ReadMe.md`` and
  ``df_full_body.py``): the label npz has one row per (person, image), ``imgname``
  (``seq_000000/seq_000000_0000.png``), ``pose_cam (165,)`` (axis-angle SMPL-X, root, 21 body,
  jaw, two eyes, 15 + 15 hand joints: SMPL-X's 55-joint order), ``shape`` (11 betas of the
  neutral SMPL-X model, as Human3R reads it), ``trans_cam``, ``cam_ext``, ``sub``. The body in
  the camera frame is ``SMPL-X(pose_cam, shape, transl=trans_cam + cam_ext[:3, 3])`` (Human3R:
  ``transl = trans_cam + cam_ext[:, 3][:3]``; BEDLAM adds ``cam_ext``'s translation after the
  model); we keep those camera-frame parameters and set ``model_to_world`` to the frame's
  ``c2w``. ``cam_ext``'s rotation is not used: BEDLAM's labels assume a camera without yaw
  (``df_full_body.py``, ``get_global_orient``), so cameras come from the camera CSV, as in
  Human3R. Rows of a person are consecutive, in frame order, one body of ``be_seq.csv`` after
  another (``df_full_body.py`` loops over bodies, then images); a person is a body of
  ``be_seq.csv`` (matched by ``sub``, the body name without its motion number). A person is
  ``present`` (and ``visible``) in the frames that have its row: BEDLAM drops rows with fewer
  than 8 joints in the image or vertices behind the camera, and a 6 fps label file has rows
  for every 5th frame only. Neutral SMPL-X, flat hand mean, no expression.
- **Split**: BEDLAM's test labels are not public; like Human3R (``preprocess_bedlam.py``,
  ``test_list``), the scenes ``20221018_1_250_batch01hand_zoom_suburb_b``,
  ``20221018_3_250_batch01hand_orbit_archVizUI3_time15`` and
  ``20221019_3-8_250_highbmihand_orbit_stadium`` are ``"test"``, the others ``"train"``.
- Not supported: ``closeup`` scenes, whose images are stored rotated by 90 degrees (BEDLAM's
  ``ReadMe.md``; Human3R and CUT3R skip them).
"""

from __future__ import annotations

import csv
import math
import os
import re
import warnings
from pathlib import Path

import numpy as np

from gush3r.data.external import (
    ExternalSequence,
    axis_angle_to_rotmat,
    dataset_meta,
    empty_body_arrays,
    read_image,
    require_file,
)
from gush3r.io.exr import read_exr_channel

__all__ = [
    "BEDLAM_FPS",
    "HUMAN3R_TEST_SCENES",
    "BedlamSequence",
    "bedlam_sequences",
    "is_bedlam_scene",
    "unreal_camera_to_opencv",
]

BEDLAM_FPS = 30.0
SENSOR_MM = (36.0, 20.25)
HUMAN3R_TEST_SCENES = (
    "20221018_1_250_batch01hand_zoom_suburb_b",
    "20221018_3_250_batch01hand_orbit_archVizUI3_time15",
    "20221019_3-8_250_highbmihand_orbit_stadium",
)
_ACTOR_PARTS = ("body", "clothing", "hair")
NUM_SMPLX_JOINTS = 55


# ---------------------------------------------------------------------- cameras


def _unreal_to_ours(v: np.ndarray) -> np.ndarray:
    """Unreal ``(X fwd, Y right, Z up)`` vectors ``(..., 3)`` -> ours ``(Y, -Z, X)``."""
    return np.stack([v[..., 1], -v[..., 2], v[..., 0]], axis=-1)


def unreal_camera_to_opencv(x: float, y: float, z: float, yaw: float, pitch: float,
                            roll: float) -> np.ndarray:
    """A BEDLAM camera (Unreal location in cm, yaw/pitch/roll in degrees) -> ``(4, 4)``
    OpenCV camera-to-world in our world (module docstring), metres.

    The camera's forward/right/up axes start as Unreal's X/Y/Z; yaw turns forward towards
    right about Z, pitch turns forward towards up about the new right axis, roll turns right
    towards down (clockwise, seen from behind) about the new forward axis.
    """
    cy, sy = math.cos(math.radians(yaw)), math.sin(math.radians(yaw))
    cp, sp = math.cos(math.radians(pitch)), math.sin(math.radians(pitch))
    cr, sr = math.cos(math.radians(roll)), math.sin(math.radians(roll))
    forward, right, up = np.array([cy, sy, 0.0]), np.array([-sy, cy, 0.0]), np.eye(3)[2]
    forward, up = cp * forward + sp * up, -sp * forward + cp * up
    right, up = cr * right - sr * up, sr * right + cr * up
    c2w = np.eye(4)
    c2w[:3, :3] = _unreal_to_ours(np.stack([right, -up, forward])).T  # columns: x, y, z
    c2w[:3, 3] = _unreal_to_ours(np.array([x, y, z])) / 100.0
    return c2w


def _camera_rows(path: Path) -> dict[str, dict[str, float]]:
    require_file(path, "BEDLAM camera ground truth")
    need = ("x", "y", "z", "yaw", "pitch", "roll", "focal_length")
    rows = {}
    with open(path, newline="", encoding="utf-8") as f:
        reader = csv.DictReader(f)
        missing = [k for k in ("name", *need) if k not in (reader.fieldnames or [])]
        if missing:
            raise ValueError(f"{path}: missing columns {missing} (has {reader.fieldnames})")
        for n, row in enumerate(reader):
            try:
                values = {k: float(row[k]) for k in need}
                for k, default in zip(("sensor_width", "sensor_height"), SENSOR_MM,
                                      strict=True):
                    values[k] = float(row.get(k) or default)
            except (TypeError, ValueError):
                raise ValueError(f"{path}: malformed row {n + 2}: {row}") from None
            rows[row["name"]] = values
    return rows


# ---------------------------------------------------------------------- bodies


def _csv_bodies(path: Path, sequence: str) -> list[str] | None:
    """The subjects (``sub``) of the bodies of ``sequence`` in ``be_seq.csv``, in order, or
    None without the file."""
    if not path.is_file():
        return None
    subs, current = [], None
    with open(path, newline="", encoding="utf-8") as f:
        reader = csv.DictReader(f)
        if not {"Type", "Body", "Comment"} <= set(reader.fieldnames or []):
            raise ValueError(f"{path}: missing columns Type, Body, Comment")
        for row in reader:
            if row["Type"] == "Group":
                fields = dict(kv.split("=", 1) for kv in row["Comment"].split(";") if "=" in kv)
                current = fields.get("sequence_name")
            elif row["Type"] == "Body" and current == sequence:
                subs.append("_".join(row["Body"].split("_")[:-1]))
    return subs


def _find_labels(scene_dir: Path, scene: str, labels: str | os.PathLike[str] | None
                 ) -> Path | None:
    if labels is not None and Path(labels).is_file():
        return Path(labels)
    if labels is not None:
        folders = [Path(labels)]
        if not folders[0].is_dir():
            raise FileNotFoundError(f"BEDLAM labels {labels} do not exist")
    else:
        folders = [scene_dir, scene_dir.parent / "processed_labels"]
    for folder in folders:
        for suffix in ("_6fps.npz", "_30fps.npz"):  # Human3R's order
            if (folder / f"{scene}{suffix}").is_file():
                return folder / f"{scene}{suffix}"
    if labels is not None:
        raise FileNotFoundError(f"no {scene}_6fps.npz or {scene}_30fps.npz in {labels}")
    return None


def _label_rows(path: Path, sequence: str) -> dict[str, np.ndarray]:
    try:
        npz = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise ValueError(f"{path}: not a readable .npz ({exc})") from None
    with npz:
        keys = ("imgname", "pose_cam", "shape", "trans_cam", "cam_ext")
        missing = [k for k in keys if k not in npz.files]
        if missing:
            raise ValueError(f"{path}: missing arrays {missing} (has {sorted(npz.files)})")
        names = npz["imgname"].astype(str)
        rows = np.flatnonzero(np.char.startswith(names, f"{sequence}/"))
        out = {k: npz[k][rows] for k in keys[1:]}
        out["imgname"] = names[rows]
        out["sub"] = npz["sub"].astype(str)[rows] if "sub" in npz.files else None
    n = rows.size
    for key, shape in (("pose_cam", (n, NUM_SMPLX_JOINTS * 3)), ("trans_cam", (n, 3)),
                       ("cam_ext", (n, 4, 4))):
        if out[key].shape != shape:
            raise ValueError(f"{path}: {key} must be (N, {', '.join(map(str, shape[1:]))}), "
                             f"got {out[key].shape[1:]} per row")
    if out["shape"].ndim != 2:
        raise ValueError(f"{path}: shape must be (N, S), got {out['shape'].shape}")
    return out


def _runs(rows: dict[str, np.ndarray], frame_of: dict[str, int]) -> list[list[int]]:
    """Row indices split into people: a new person starts where ``sub`` changes or the
    frame number stops increasing (BEDLAM writes a body's rows in frame order, body after
    body). Rows of images that are not frames of the sequence are dropped."""
    runs: list[list[int]] = []
    last_frame, last_sub = None, None
    for r, name in enumerate(rows["imgname"]):
        f = frame_of.get(name.split("/")[-1])
        if f is None:
            continue
        sub = None if rows["sub"] is None else rows["sub"][r]
        if not runs or sub != last_sub or f <= last_frame:
            runs.append([])
        runs[-1].append(r)
        last_frame, last_sub = f, sub
    return runs


# ---------------------------------------------------------------------- the reader


def is_bedlam_scene(path: str | os.PathLike[str]) -> bool:
    """Whether ``path`` has BEDLAM's ``png/`` and ``ground_truth/camera/`` folders."""
    p = Path(path)
    return (p / "png").is_dir() and (p / "ground_truth" / "camera").is_dir()


def _scene_name(scene_dir: Path) -> str:
    return re.sub(r"_(6|30)fps$", "", scene_dir.name)


class BedlamSequence(ExternalSequence):
    """One sequence of a BEDLAM scene (see the module docstring for layout and conventions).

    Args:
        scene: the scene folder.
        sequence: the sequence name, e.g. ``"seq_000000"`` (a folder of ``png/``).
        labels: the label ``.npz``, or a folder holding ``<scene>_6fps.npz`` /
            ``<scene>_30fps.npz``; ``None`` looks in the scene folder and in
            ``../processed_labels/`` and reads no bodies (with a warning) when there is none.
        max_depth_m: depths above it are invalid (Human3R/CUT3R: 200 m).

    Attributes:
        names: the image file name of every frame.
        frame_numbers: BEDLAM's frame number of every frame (the ``_XXXX`` of its name).
    """

    def __init__(self, scene: str | os.PathLike[str], sequence: str, *,
                 labels: str | os.PathLike[str] | None = None,
                 max_depth_m: float = 200.0) -> None:
        scene_dir = Path(scene)
        name = _scene_name(scene_dir)
        if "closeup" in name:
            raise ValueError(f"{scene_dir}: BEDLAM closeup scenes store their images rotated "
                             "by 90 degrees; they are not supported (Human3R and CUT3R skip "
                             "them too)")
        png = scene_dir / "png" / sequence
        if not png.is_dir():
            raise FileNotFoundError(f"{png} does not exist (the frames of {sequence})")
        pattern = re.compile(rf"{re.escape(sequence)}_(\d+)\.png")
        found = sorted((int(m.group(1)), p.name) for p in png.iterdir()
                       if (m := pattern.fullmatch(p.name)))
        if not found:
            raise ValueError(f"{png}: no {sequence}_XXXX.png frames")
        self.frame_numbers = [n for n, _ in found]
        self.names = [f for _, f in found]
        F = len(found)
        from PIL import Image

        with Image.open(png / self.names[0]) as im:
            width, height = im.size

        cam_csv = scene_dir / "ground_truth" / "camera" / f"{sequence}_camera.csv"
        rows = _camera_rows(cam_csv)
        K, c2w = np.zeros((F, 3, 3)), np.zeros((F, 4, 4))
        for i, frame_name in enumerate(self.names):
            if frame_name not in rows:
                raise ValueError(f"{cam_csv}: no row for {frame_name}")
            r = rows[frame_name]
            K[i] = [[r["focal_length"] / r["sensor_width"] * width, 0.0, width / 2.0],
                    [0.0, r["focal_length"] / r["sensor_height"] * height, height / 2.0],
                    [0.0, 0.0, 1.0]]
            c2w[i] = unreal_camera_to_opencv(r["x"], r["y"], r["z"], r["yaw"], r["pitch"],
                                             r["roll"])
        steps = np.diff(self.frame_numbers)
        fps = BEDLAM_FPS / (int(np.gcd.reduce(steps)) if steps.size else 1)

        label_file = _find_labels(scene_dir, name, labels)
        if label_file is None:
            warnings.warn(f"{scene_dir}: no SMPL-X labels ({name}_6fps.npz or _30fps.npz); "
                          "reading no bodies (pass labels=...)", stacklevel=2)
        subs = _csv_bodies(scene_dir / "be_seq.csv", sequence)
        bodies = None if label_file is None else self._bodies_of(label_file, sequence, subs,
                                                                c2w)
        P = 0 if bodies is None else bodies["present"].shape[0]
        meta = dataset_meta(
            num_frames=F, width=width, height=height, fps=fps,
            body_model=None if bodies is None else "smplx", person_ids=list(range(P)),
            source="BEDLAM (bedlam.is.tue.mpg.de)",
            split="test" if name in HUMAN3R_TEST_SCENES else "train",
            extra={"dataset": "bedlam", "scene": name, "sequence": sequence,
                   "labels": None if label_file is None else label_file.name,
                   "smplx_gender": "neutral",
                   "smplx_num_betas": None if bodies is None else bodies["shape"].shape[1]},
        )
        self._png = png
        self._depth = scene_dir / "depth" / sequence
        self._masks = scene_dir / "masks" / sequence
        self.has_depth = self._depth.is_dir()
        self.has_masks = self._masks.is_dir()
        self.max_depth_m = max_depth_m
        self._warned_masks = False
        super().__init__(png, meta, K, c2w, bodies, cam_csv)

    def _bodies_of(self, path: Path, sequence: str, subs: list[str] | None,
                   c2w: np.ndarray) -> dict[str, np.ndarray] | None:
        rows = _label_rows(path, sequence)
        frame_of = {n: i for i, n in enumerate(self.names)}
        runs = _runs(rows, frame_of)
        if subs is None:
            slots = list(range(len(runs)))
            P = len(runs)
        else:
            slots, used = [], set()
            for run in runs:
                sub = None if rows["sub"] is None else rows["sub"][run[0]]
                free = [k for k in range(len(subs)) if k not in used
                        and (sub is None or subs[k] == sub)]
                if not free:
                    raise ValueError(f"{path}: rows of {sub!r} in {sequence} match no unused "
                                     "body of be_seq.csv")
                used.add(free[0])
                slots.append(free[0])
            P = len(subs)
        if P == 0:
            return None
        S = rows["shape"].shape[1]
        out = empty_body_arrays(P, len(self.names), (NUM_SMPLX_JOINTS, S, 0))
        for slot, run in zip(slots, runs, strict=True):
            shapes = rows["shape"][run]
            if not np.allclose(shapes, shapes[0], atol=1e-6):
                raise ValueError(f"{path}: person {slot} of {sequence} changes shape")
            out["shape"][slot] = shapes[0]
            frames = [frame_of[rows["imgname"][r].split("/")[-1]] for r in run]
            aa = rows["pose_cam"][run].reshape(len(run), NUM_SMPLX_JOINTS, 3)
            out["rotations"][slot, frames] = axis_angle_to_rotmat(aa)
            out["translation"][slot, frames] = rows["trans_cam"][run] + rows["cam_ext"][run,
                                                                                        :3, 3]
            out["model_to_world"][slot, frames] = c2w[frames]
            out["present"][slot, frames] = True
        out["visible"] = out["present"].copy()
        return out

    # ------------------------------------------------------------------ frames

    def _stem(self, i: int) -> str:
        return self.names[i][: -len(".png")]

    def rgb_path(self, i: int) -> Path:
        return self._png / self.names[i]

    def depth_metres(self, i: int) -> np.ndarray | None:
        if not self.has_depth:
            return None
        d = read_exr_channel(self._depth / f"{self._stem(i)}_depth.exr", "Depth")
        if (d.shape[1], d.shape[0]) != self.size:
            raise ValueError(f"{self._depth / f'{self._stem(i)}_depth.exr'}: depth is "
                             f"{d.shape[1]}x{d.shape[0]}, the images {self.size[0]}x"
                             f"{self.size[1]}")
        d = d / np.float32(100.0)
        d[~(d <= self.max_depth_m)] = 0  # also NaN
        return d

    def instance_ids(self, i: int) -> np.ndarray | None:
        if not self.has_masks:
            return None
        stem = self._masks / self._stem(i)
        human = read_image(Path(f"{stem}_env.png"), self.size, "L") < 128
        ids = np.zeros(human.shape, np.uint8)
        P = self.meta.num_people
        for k in range(P):
            for part in _ACTOR_PARTS:
                path = Path(f"{stem}_{k:02d}_{part}.png")
                if path.is_file():
                    ids[(read_image(path, self.size, "L") >= 128) & (ids == 0)] = k + 1
        ids[~human] = 0
        rest = human & (ids == 0)
        if rest.any():
            if P == 1:
                ids[rest] = 1
            elif not self._warned_masks:
                self._warned_masks = True
                warnings.warn(f"{stem}_env.png: {int(rest.sum())} person pixels are in no "
                              "actor mask; they are left as background", stacklevel=3)
        return ids


def bedlam_sequences(scene: str | os.PathLike[str], **options) -> list[BedlamSequence]:
    """Every sequence of a BEDLAM scene (the folders of ``png/``, in name order); ``options``
    go to :class:`BedlamSequence`."""
    png = Path(scene) / "png"
    if not png.is_dir():
        raise FileNotFoundError(f"{png} does not exist (a BEDLAM scene has png/<sequence>/)")
    return [BedlamSequence(scene, p.name, **options)
            for p in sorted(png.iterdir()) if p.is_dir()]

"""NeuMan (Jiang et al., ECCV 2022) scenes, read in place as sequences.

Release read: the scene folders of ``dataset.zip`` (``apple/ml-neuman``, ``README.md`` and
``setup_data_and_models.sh``: ``bike``, ``citron``, ``jogging``, ``lab``, ``parkinglot``,
``seattle``), which are the ``output/`` folders of NeuMan's preprocessing
(``preprocess/gen_run.py``)::

    SCENE/
      images/00000.png ...            undistorted frames (COLMAP image_undistorter)
      sparse/cameras.txt              COLMAP text model of the undistorted images
      sparse/images.txt
      sparse/points3D.txt
      depth_maps/00000.png.geometric.bin   COLMAP MVS depth (patch_match_stereo), optional
      mono_depth/00000.png            BoostingMonocularDepth, relative (not read)
      segmentations/00000.png         Detectron2 person mask: 255 = background
      smpl_output_optimized.pkl       SMPL fits (joblib), refined on the silhouettes
      smpl_output_romp.pkl            the ROMP estimates they started from
      alignments.npy                  per frame, the SMPL frame -> scene transform

Facts and their sources (all ``apple/ml-neuman``):

- **Frames** are the images listed in ``sparse/images.txt``, in the order of their file names
  (``data_io/colmap_helper.py``, ``ColmapAsciiReader.read_captures(order="video")``, as
  ``data_io/neuman_helper.py``, ``NeuManReader.read_captures`` calls it); every one must exist
  in ``images/``.
- **Cameras**: ``images.txt`` holds world-to-camera ``QW QX QY QZ TX TY TZ`` per image
  (``cameras/camera_pose.py``, "Translation and rotation are world to camera"), COLMAP's
  OpenCV axes; ``cameras.txt`` holds ``PINHOLE`` (``fx fy cx cy``), ``SIMPLE_PINHOLE`` or
  ``SIMPLE_RADIAL`` (``f cx cy k``) or ``OPENCV`` intrinsics; NeuMan ignores the distortion
  (``read_cameras``), and so do we, with a warning when it is not zero. COLMAP puts the
  centre of the top-left pixel at ``(0.5, 0.5)``, our convention, so ``K`` is used as is.
- **Masks**: ``segmentations/<image name>`` (or ``<image name>.npy``); 255 is background,
  anything else the person (``NeuManCapture.mask``: ``mask[mask == 255] = 1; mask = 1 -
  mask``). Instance id 1 = person 0.
- **Depth**: ``depth_maps/<image name>.geometric.bin``, COLMAP's dense format (a text header
  ``width&height&channels&``, then float32 in column-major order: ``cameras/contents.py``,
  ``read_array``), z-depth in scene units; negative values are invalid (``read_colmap_bin``).
  NeuMan also drops depths above each map's 95th percentile; ``max_depth_percentile=95``
  does the same. A frame without its file has no depth (NeuMan: zeros). The maintainers
  confirm the release ships these ``.bin`` files (``apple/ml-neuman`` issue #99).
  ``mono_depth/`` (16-bit PNG / 10000, BoostingMonocularDepth) is relative and is not read.
- **SMPL** (neutral model, 24 joints, 10 betas): ``smpl_output_{optimized,romp}.pkl`` is a
  ``joblib.dump`` of ``{1: {"pose": [(72,)] * N, "betas": [(10,)] * N, ...}}``
  (``preprocess/optimize_smpl.py``, ``preprocess/export_alignment.py``); frame ``i`` of the
  scene uses entry ``int(<image name stem>)`` (``NeuManReader.read_smpls``), and NeuMan's
  training uses ``optimized`` (``train.py``, ``--smpl_type``). The pose is axis-angle, root
  first, with no translation; ``alignments.npy`` maps each frame's SMPL vertices to the scene:
  ``world = [v, 1] @ A`` with ``A`` the ``(4, 3)`` matrix stored under the image name
  (``export_alignment.py``, ``solve_transformation``), so ``model_to_world = [[A^T],
  [0, 0, 0, 1]]``. Its 3x3 part is ``s R`` with ``s`` the per-frame scale NeuMan solved by
  standing the (metric) SMPL body on the scene's ground plane (``solve_scale``). Betas vary
  per frame: :meth:`frame_bodies` and :meth:`body_track` give each frame's, the
  ``bodies.npz``-layout arrays their mean.
- **Units**: COLMAP's scene has an arbitrary scale. With ``units="metric"`` (default) the
  world, the cameras, the depth and ``model_to_world`` are divided by the median of the
  per-frame SMPL scales ``s = det(A[:3, :3]) ** (1/3)``, which makes the scene metric to the
  extent that the SMPL fit is (a person about 1.7 m tall); ``units="colmap"`` keeps COLMAP
  units. ``meta.extra["metres_per_unit"]`` is the factor applied.
- **Split**: :func:`neuman_splits`, the rule of ``data_io/neuman_helper.py``,
  ``create_split_files`` (used by ``train.py`` and ``render_test_views.py``): of ``N``
  frames, ``num_val = N // 5``, ``step = int(1 / num_val * N)``, the held-out frames are
  ``range(N)[step // 2::step]``; the first half (rounded down) of them is ``test``, the rest
  ``val``, every other frame ``train``. ``meta.split`` is ``None`` (a scene holds all three);
  :attr:`NeumanSequence.splits` and ``meta.extra["splits"]`` list the frame indices.
- **Frame rate**: not recorded (frames were taken every 10th video frame,
  ``preprocess/gen_run.py``); ``meta.fps`` is the ``fps`` argument.
"""

from __future__ import annotations

import os
import re
import warnings
from pathlib import Path

import numpy as np
import torch

from gush3r.data.external import (
    ExternalSequence,
    PerFrameShapeMixin,
    axis_angle_to_rotmat,
    dataset_meta,
    empty_body_arrays,
    read_image,
    require_file,
)
from gush3r.io.safe_pickle import load_npy_object, load_pickle
from gush3r.rotation import quat_to_rotmat

__all__ = [
    "NeumanSequence",
    "is_neuman_scene",
    "neuman_splits",
    "read_colmap_cameras",
    "read_colmap_dense",
    "read_colmap_images",
    "read_colmap_points",
]

SMPL_FILES = ("optimized", "romp")
NUM_SMPL_JOINTS, NUM_SMPL_BETAS = 24, 10


# ---------------------------------------------------------------------- the split rule


def neuman_splits(num_frames: int) -> dict[str, list[int]]:
    """NeuMan's train/val/test frames of a scene with ``num_frames`` frames (in file-name
    order), as ``data_io/neuman_helper.py``, ``create_split_files`` chooses them.

    Raises:
        ValueError: fewer than 10 frames (NeuMan's own code then fails an assertion: a
            split would be empty).
    """
    num_val = num_frames // 5
    held: list[int] = []
    if num_val > 0:
        step = int(1 / num_val * num_frames)  # as NeuMan computes it, in floating point
        held = list(range(num_frames))[step // 2::step]
    half = len(held) // 2
    test, val = held[:half], held[half:]
    train = [i for i in range(num_frames) if i not in set(held)]
    if not (train and val and test):
        raise ValueError(f"NeuMan's split rule needs at least 10 frames (every split "
                         f"non-empty), got {num_frames}")
    return {"train": train, "val": val, "test": test}


# ---------------------------------------------------------------------- COLMAP text model


def _data_lines(path: Path) -> list[str]:
    require_file(path, "COLMAP text model")
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise ValueError(f"{path}: not a text file ({exc})") from None
    return [line for line in text.splitlines() if not line.startswith("#")]


def read_colmap_cameras(path: Path) -> dict[int, tuple[str, int, int, np.ndarray]]:
    """``cameras.txt`` -> ``{camera_id: (model, width, height, params)}``."""
    cams = {}
    for n, line in enumerate(_data_lines(path)):
        tok = line.split()
        if not tok:
            continue
        try:
            cams[int(tok[0])] = (tok[1], int(tok[2]), int(tok[3]),
                                 np.array([float(t) for t in tok[4:]]))
        except (ValueError, IndexError):
            raise ValueError(f"{path}: malformed camera line {n + 1}: {line!r}") from None
    if not cams:
        raise ValueError(f"{path}: no cameras")
    return cams


def read_colmap_images(path: Path) -> list[tuple[str, np.ndarray, np.ndarray, int]]:
    """``images.txt`` -> ``[(name, qvec wxyz (4,), tvec (3,), camera_id)]`` in file order
    (world-to-camera; every image's second line, its 2D points, is skipped)."""
    lines = _data_lines(path)
    out = []
    i = 0
    while i < len(lines):
        tok = lines[i].split()
        if not tok:
            i += 1
            continue
        try:
            if len(tok) < 10:
                raise ValueError
            q = np.array([float(t) for t in tok[1:5]])
            t = np.array([float(t) for t in tok[5:8]])
            out.append((" ".join(tok[9:]), q, t, int(tok[8])))
        except ValueError:
            raise ValueError(f"{path}: malformed image line {lines[i]!r} (expected IMAGE_ID QW "
                             "QX QY QZ TX TY TZ CAMERA_ID NAME)") from None
        i += 2
    if not out:
        raise ValueError(f"{path}: no images")
    return out


def read_colmap_points(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """``points3D.txt`` -> xyz ``(N, 3)`` float64 and rgb ``(N, 3)`` uint8."""
    xyz, rgb = [], []
    for line in _data_lines(path):
        tok = line.split()
        if not tok:
            continue
        try:
            xyz.append([float(t) for t in tok[1:4]])
            rgb.append([int(t) for t in tok[4:7]])
        except ValueError:
            raise ValueError(f"{path}: malformed point line {line!r}") from None
    return np.array(xyz, np.float64).reshape(-1, 3), np.array(rgb, np.uint8).reshape(-1, 3)


def read_colmap_dense(path: Path) -> np.ndarray:
    """A COLMAP dense map (``.bin``: ``width&height&channels&`` then float32, column-major)
    -> ``(H, W)`` (one channel) or ``(H, W, C)`` float32."""
    raw = require_file(path, "COLMAP dense map").read_bytes()
    parts = raw.split(b"&", 3)
    try:
        if len(parts) != 4:
            raise ValueError
        w, h, c = (int(p) for p in parts[:3])
    except ValueError:
        raise ValueError(f"{path}: not a COLMAP dense map (no width&height&channels& "
                         "header)") from None
    if len(parts[3]) != 4 * w * h * c:
        raise ValueError(f"{path}: header says {w}x{h}x{c} values, the file holds "
                         f"{len(parts[3])} bytes after it")
    data = np.frombuffer(parts[3], dtype="<f4")
    arr = data.reshape((w, h, c), order="F").transpose(1, 0, 2)
    return np.ascontiguousarray(arr[..., 0] if c == 1 else arr)


def _intrinsics(model: str, params: np.ndarray, where: Path) -> np.ndarray:
    models = {"SIMPLE_PINHOLE": 3, "PINHOLE": 4, "SIMPLE_RADIAL": 4, "RADIAL": 5, "OPENCV": 8}
    if model not in models or params.size != models[model]:
        raise ValueError(f"{where}: unsupported camera {model} with {params.size} parameters "
                         f"(NeuMan reads {sorted(models)})")
    if model in ("PINHOLE", "OPENCV"):
        fx, fy, cx, cy = params[:4]
        distortion = params[4:]
    else:
        fx = fy = params[0]
        cx, cy = params[1:3]
        distortion = params[3:]
    if np.any(distortion != 0):
        warnings.warn(f"{where}: {model} distortion {distortion.tolist()} is ignored, as "
                      "NeuMan ignores it (its images are undistorted)", stacklevel=3)
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def is_neuman_scene(path: str | os.PathLike[str]) -> bool:
    """Whether ``path`` looks like a NeuMan scene (``sparse/images.txt`` and ``images/``)."""
    p = Path(path)
    return (p / "sparse" / "images.txt").is_file() and (p / "images").is_dir()


# ---------------------------------------------------------------------- the reader


class NeumanSequence(PerFrameShapeMixin, ExternalSequence):
    """A NeuMan scene (see the module docstring for the layout and conventions).

    Args:
        path: the scene folder.
        smpl: which fits to read, ``"optimized"`` (NeuMan's default) or ``"romp"``; ``None``
            reads no bodies.
        units: ``"metric"`` (divide by the SMPL alignment scale; needs ``alignments.npy``) or
            ``"colmap"`` (COLMAP's arbitrary units).
        fps: ``meta.fps`` (NeuMan does not record it).
        max_depth_percentile: drop depths above this percentile of each map, as NeuMan's
            loader does with 95; ``None`` keeps them all.

    Attributes:
        splits: ``{"train", "val", "test"}`` -> frame indices (:func:`neuman_splits`), or
            ``None`` for a scene of fewer than 10 frames (where NeuMan's rule fails).
        names: the image file name of every frame.
        metres_per_unit: the factor applied to COLMAP's units.
    """

    has_masks = True

    def __init__(self, path: str | os.PathLike[str], *, smpl: str | None = "optimized",
                 units: str = "metric", fps: float = 30.0,
                 max_depth_percentile: float | None = None) -> None:
        root = Path(path)
        if not root.is_dir():
            raise FileNotFoundError(f"NeuMan scene folder {root} does not exist")
        if units not in ("metric", "colmap"):
            raise ValueError(f"units must be 'metric' or 'colmap', got {units!r}")
        if smpl is not None and smpl not in SMPL_FILES:
            raise ValueError(f"smpl must be one of {SMPL_FILES} or None, got {smpl!r}")
        sparse = root / "sparse"
        cams = read_colmap_cameras(sparse / "cameras.txt")
        images = sorted(read_colmap_images(sparse / "images.txt"), key=lambda r: r[0])
        self.names = [name for name, *_ in images]
        for name in self.names:
            require_file(root / "images" / name, f"listed in {sparse / 'images.txt'}")
        sizes = set()
        K, w2c = [], []
        for name, q, t, cam_id in images:
            if cam_id not in cams:
                raise ValueError(f"{sparse / 'images.txt'}: image {name} has camera {cam_id}, "
                                 f"not in {sparse / 'cameras.txt'}")
            model, width, height, params = cams[cam_id]
            sizes.add((width, height))
            K.append(_intrinsics(model, params, sparse / "cameras.txt"))
            m = np.eye(4)
            m[:3, :3] = quat_to_rotmat(torch.from_numpy(q)).numpy()
            m[:3, 3] = t
            w2c.append(m)
        if len(sizes) != 1:
            raise ValueError(f"{sparse / 'cameras.txt'}: the images have different sizes "
                             f"{sorted(sizes)}; a sequence has one")
        (width, height), F = sizes.pop(), len(images)
        try:
            self.splits: dict[str, list[int]] | None = neuman_splits(F)
        except ValueError:  # fewer than 10 frames: NeuMan's rule has no split
            self.splits = None

        alignments = self._alignments(root) if (units == "metric" or smpl) else None
        if units == "metric":
            scales = np.cbrt([np.linalg.det(a[:3, :3]) for a in alignments])
            if not np.all(scales > 0):
                raise ValueError(f"{root / 'alignments.npy'}: alignments with non-positive "
                                 "scale")
            self.metres_per_unit = float(1.0 / np.median(scales))
        else:
            self.metres_per_unit = 1.0
        k = self.metres_per_unit
        c2w = np.linalg.inv(np.stack(w2c))
        c2w[:, :3, 3] *= k

        bodies, smpl_file = None, None
        if smpl is not None:
            smpl_file = root / f"smpl_output_{smpl}.pkl"
            bodies = self._bodies_of(smpl_file, alignments, k)
        meta = dataset_meta(
            num_frames=F, width=width, height=height, fps=fps,
            body_model=None if bodies is None else "smpl", person_ids=[0] if bodies else [],
            source="NeuMan (apple/ml-neuman)", split=None,
            extra={"dataset": "neuman", "scene": root.name, "units": units,
                   "metres_per_unit": k, "splits": self.splits, "smpl_gender": "neutral",
                   "smpl_file": None if smpl_file is None else smpl_file.name},
        )
        self._depth_dir = root / "depth_maps"
        self._mask_dir = root / "segmentations"
        self.has_depth = self._depth_dir.is_dir()
        self.max_depth_percentile = max_depth_percentile
        self._root = root
        super().__init__(root, meta, np.stack(K), c2w, bodies, sparse / "images.txt")

    # ------------------------------------------------------------------ construction

    def _alignments(self, root: Path) -> list[np.ndarray]:
        path = root / "alignments.npy"
        if not path.is_file():
            raise FileNotFoundError(
                f"{path} does not exist: NeuMan's SMPL-to-scene alignment, needed for "
                "units='metric' and for the bodies (pass units='colmap', smpl=None without it)"
            )
        table = load_npy_object(path)
        if not isinstance(table, dict):
            raise ValueError(f"{path}: expected a dict image name -> (4, 3) array, got "
                             f"{type(table).__name__}")
        out = []
        for name in self.names:
            if name not in table:
                raise ValueError(f"{path}: no alignment for image {name}")
            a = np.asarray(table[name], dtype=np.float64)
            if a.shape != (4, 3) or not np.isfinite(a).all():
                raise ValueError(f"{path}: alignment of {name} must be a finite (4, 3) array, "
                                 f"got shape {a.shape}")
            out.append(a)
        return out

    def _bodies_of(self, path: Path, alignments: list[np.ndarray], k: float
                   ) -> dict[str, np.ndarray]:
        raw = load_pickle(require_file(path, "NeuMan's SMPL fits"))
        if not (isinstance(raw, dict) and len(raw) == 1):
            raise ValueError(f"{path}: expected a dict holding one person's fits, got "
                             f"{type(raw).__name__}")
        fits = next(iter(raw.values()))
        arrays = {}
        for key, width in (("pose", NUM_SMPL_JOINTS * 3), ("betas", NUM_SMPL_BETAS)):
            if not isinstance(fits, dict) or key not in fits:
                raise ValueError(f"{path}: missing {key!r}")
            try:
                a = np.asarray(fits[key], dtype=np.float64)
            except (TypeError, ValueError):
                raise ValueError(f"{path}: {key!r} is not a list of arrays") from None
            if a.ndim != 2 or a.shape[1] != width:
                raise ValueError(f"{path}: {key!r} must be (N, {width}), got {a.shape}")
            arrays[key] = a
        F = len(self.names)
        out = empty_body_arrays(1, F, (NUM_SMPL_JOINTS, NUM_SMPL_BETAS, 0))
        shapes = np.zeros((1, F, NUM_SMPL_BETAS), np.float32)
        scale = np.diag([k, k, k, 1.0])
        for i, name in enumerate(self.names):
            stem = Path(name).stem
            if not re.fullmatch(r"\d+", stem) or int(stem) >= len(arrays["pose"]):
                raise ValueError(f"{path}: frame {name} has no fit (NeuMan indexes the fits by "
                                 f"the number in the image name; there are "
                                 f"{len(arrays['pose'])})")
            j = int(stem)
            out["rotations"][0, i] = axis_angle_to_rotmat(arrays["pose"][j].reshape(-1, 3))
            shapes[0, i] = arrays["betas"][j]
            m2w = np.eye(4)
            m2w[:3, :] = alignments[i].T
            out["model_to_world"][0, i] = scale @ m2w
        out["shape"][0] = shapes[0].mean(axis=0)
        out["present"][:] = True
        out["visible"][:] = True  # NeuMan asserts every mask has person pixels
        self._frame_shape = shapes
        return out

    # ------------------------------------------------------------------ frames

    def rgb_path(self, i: int) -> Path:
        return self._root / "images" / self.names[i]

    def depth_metres(self, i: int) -> np.ndarray | None:
        if not self.has_depth:
            return None
        path = self._depth_dir / f"{self.names[i]}.geometric.bin"
        if not path.is_file():
            return None
        d = read_colmap_dense(path)
        if d.ndim != 2:
            raise ValueError(f"{path}: a depth map has one channel, got {d.shape[2]}")
        if (d.shape[1], d.shape[0]) != self.size:
            raise ValueError(f"{path}: depth map is {d.shape[1]}x{d.shape[0]}, the images "
                             f"{self.size[0]}x{self.size[1]}")
        d = np.where(d > 0, d, 0).astype(np.float32)
        if self.max_depth_percentile is not None and (d > 0).any():
            d[d > np.percentile(d[d > 0], self.max_depth_percentile)] = 0
        return d * np.float32(self.metres_per_unit)

    def instance_ids(self, i: int) -> np.ndarray:
        name = self.names[i]
        npy = self._mask_dir / f"{name}.npy"
        if npy.is_file():
            m = np.load(npy, allow_pickle=False)
            if (m.shape[1], m.shape[0]) != self.size:
                raise ValueError(f"{npy}: mask is {m.shape[1]}x{m.shape[0]}, expected "
                                 f"{self.size[0]}x{self.size[1]}")
            m = m if m.ndim == 2 else m[..., 0]
        else:
            m = read_image(self._mask_dir / name, self.size, "L")
        return (m != 255).astype(np.uint8)

    def point_cloud(self) -> tuple[np.ndarray, np.ndarray]:
        """COLMAP's sparse points in this sequence's units: xyz ``(N, 3)`` float64 and rgb
        ``(N, 3)`` uint8 (``sparse/points3D.txt``)."""
        xyz, rgb = read_colmap_points(self._root / "sparse" / "points3D.txt")
        return xyz * self.metres_per_unit, rgb

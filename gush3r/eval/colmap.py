"""Reference cameras and 3D points of a real clip by COLMAP (pycolmap), cached per clip.

The protocol of the paper's NeuMan evaluation (cameras of a monocular video from COLMAP), run
here with pycolmap (``pip install -e .[eval]``): SIFT features on the clip's frames (resized so
the long side is :attr:`ColmapConfig.size`), optionally masked off the people
(:attr:`ColmapConfig.mask`), sequential matching (each frame with the next
:attr:`ColmapConfig.overlap` frames, quadratic overlap on), incremental mapping, one shared
camera (``SIMPLE_PINHOLE``: one focal length, the principal point at the centre; the focal
length is refined by COLMAP's bundle adjustment). When mapping splits the clip into several
models the largest is kept; frames outside it count as not registered.

A :class:`ColmapReference` holds, per frame, the camera-to-world pose (OpenCV axes, like ours;
NaN where not registered), the intrinsics at the reference image size, the triangulated points
and which frame sees which point where. COLMAP's world has an arbitrary scale and origin: every
comparison aligns first (:mod:`gush3r.eval.real`).

:func:`cached_reference` stores it under ``cache_dir/<name>-<key>/`` where the key hashes the
clip's frames (their pixels), the settings and the COLMAP version, so a changed setting or a
new COLMAP never reuses an old reference; the stored JSON says which version and settings made
it.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from gush3r.image_metrics import dilate_mask

__all__ = ["ColmapConfig", "ColmapReference", "cached_reference", "colmap_reference",
           "colmap_version", "require_pycolmap"]

_MASKS = ("none", "prior")
_MODELS = ("SIMPLE_PINHOLE", "PINHOLE")


@dataclass(frozen=True)
class ColmapConfig:
    """Settings of the COLMAP reference.

    Attributes:
        size: the long side (pixels) of the images COLMAP sees (the source frames resized).
        mask: ``"none"`` (features everywhere; RANSAC rejects the people's motion) or
            ``"prior"`` (no features on the prior's human mask, dilated by ``mask_dilate``).
        mask_dilate: pixels (at ``size``) the human mask grows by.
        max_features: SIFT features per image.
        overlap: sequential matching: each frame is matched with the next ``overlap`` frames.
        camera_model: ``"SIMPLE_PINHOLE"`` (one focal) or ``"PINHOLE"`` (fx, fy).
        seed: COLMAP's random seed (a reference is repeatable).
        threads: threads of extraction, matching and mapping.
        relaxed_retry: when mapping registers fewer than ``retry_below`` of the frames, map
            again with a relaxed initialisation (the first pair's triangulation angle 4°
            instead of 16°, 50 inliers instead of 100): a camera that barely moves or only
            turns gives too little parallax for COLMAP's default first pair. The result says
            ``relaxed: true``; its cameras are less certain.
        retry_below: see ``relaxed_retry``.
    """

    size: int = 640
    mask: str = "none"
    mask_dilate: int = 8
    max_features: int = 4096
    overlap: int = 10
    camera_model: str = "SIMPLE_PINHOLE"
    seed: int = 0
    threads: int = 2
    relaxed_retry: bool = True
    retry_below: float = 0.9

    def __post_init__(self) -> None:
        if self.size < 32:
            raise ValueError(f"ColmapConfig.size must be >= 32 pixels, got {self.size}")
        if self.mask not in _MASKS:
            raise ValueError(f"ColmapConfig.mask must be one of {_MASKS}, got {self.mask!r}")
        if self.camera_model not in _MODELS:
            raise ValueError(f"ColmapConfig.camera_model must be one of {_MODELS}, got "
                             f"{self.camera_model!r}")
        for name in ("mask_dilate", "max_features", "overlap", "threads"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < (0 if name == "mask_dilate" else 1):
                raise ValueError(f"ColmapConfig.{name} must be a positive int, got {v!r}")


@dataclass
class ColmapReference:
    """COLMAP's reconstruction of one clip.

    Attributes:
        c2w: ``(F, 4, 4)`` float64 camera-to-world per frame (OpenCV axes), NaN where the frame
            is not registered.
        registered: ``(F,)`` bool.
        K: ``(3, 3)`` float64 intrinsics at ``(width, height)`` (pixel centres at +0.5).
        width, height: the reference images' size.
        points: ``(P, 3)`` float64 triangulated points.
        obs_frame, obs_point: ``(O,)`` int64: observation ``o`` is point ``obs_point[o]`` seen
            in frame ``obs_frame[o]`` ...
        obs_uv: ``(O, 2)`` float64 ... at this pixel of the reference image.
        info: what made it: COLMAP version, settings, seconds, models, reprojection error.
    """

    c2w: np.ndarray
    registered: np.ndarray
    K: np.ndarray
    width: int
    height: int
    points: np.ndarray
    obs_frame: np.ndarray
    obs_point: np.ndarray
    obs_uv: np.ndarray
    info: dict = field(default_factory=dict)

    @property
    def num_frames(self) -> int:
        return int(self.registered.shape[0])

    @property
    def registered_fraction(self) -> float:
        return float(self.registered.mean()) if self.num_frames else 0.0

    @property
    def fov_deg(self) -> float:
        """The field of view across the long side of the image, from the reference's focal
        length (NaN without a model): a camera COLMAP could not pin down drifts to a very
        long focal length (a few degrees), the sign of a degenerate reference."""
        long_side, f = ((self.width, self.K[0, 0]) if self.width >= self.height
                        else (self.height, self.K[1, 1]))
        if not (np.isfinite(f) and f > 0):
            return float("nan")
        return float(np.degrees(2 * np.arctan(0.5 * long_side / f)))

    def intrinsics_at(self, width: int, height: int) -> np.ndarray:
        """``(3, 3)`` intrinsics for the same frames at ``width x height`` (a resize, no
        crop)."""
        sx, sy = width / self.width, height / self.height
        K = self.K.copy()
        K[0] *= sx
        K[1] *= sy
        return K

    def frame_points(self, f: int) -> tuple[np.ndarray, np.ndarray]:
        """The points frame ``f`` sees: ``(xyz (n, 3), uv (n, 2))`` (uv at the reference
        size)."""
        sel = self.obs_frame == f
        return self.points[self.obs_point[sel]], self.obs_uv[sel]

    def frame_depths(self, f: int) -> tuple[np.ndarray, np.ndarray]:
        """The depth of the points frame ``f`` sees in its camera and where it sees them:
        ``(z (n,), uv (n, 2))`` (uv at the reference size; ``f`` must be registered)."""
        xyz, uv = self.frame_points(f)
        R, c = self.c2w[f, :3, :3], self.c2w[f, :3, 3]
        return (xyz - c) @ R[:, 2], uv

    def save(self, folder: Path) -> None:
        """``reference.npz`` and ``reference.json`` in ``folder`` (written aside, then
        renamed)."""
        from gush3r.io.atomic import atomic_write_bytes

        folder.mkdir(parents=True, exist_ok=True)
        import io

        buf = io.BytesIO()
        np.savez_compressed(buf, c2w=self.c2w, registered=self.registered, K=self.K,
                            size=np.array([self.width, self.height]), points=self.points,
                            obs_frame=self.obs_frame, obs_point=self.obs_point,
                            obs_uv=self.obs_uv)
        atomic_write_bytes(folder / "reference.npz", [buf.getvalue()])
        atomic_write_bytes(folder / "reference.json",
                           [json.dumps(self.info, indent=1, default=float).encode()])

    @classmethod
    def load(cls, folder: Path) -> ColmapReference:
        z = np.load(folder / "reference.npz")
        info = json.loads((folder / "reference.json").read_text())
        w, h = (int(v) for v in z["size"])
        return cls(c2w=z["c2w"], registered=z["registered"].astype(bool), K=z["K"], width=w,
                   height=h, points=z["points"], obs_frame=z["obs_frame"],
                   obs_point=z["obs_point"], obs_uv=z["obs_uv"], info=info)


def require_pycolmap():
    """The pycolmap module, or a RuntimeError saying how to install it."""
    try:
        import pycolmap
    except ImportError:
        raise RuntimeError("gush3r eval real needs pycolmap for its reference cameras: "
                          "pip install -e '.[eval]' (or pip install pycolmap)") from None
    return pycolmap


def colmap_version() -> str:
    """pycolmap's version and the COLMAP it wraps."""
    pc = require_pycolmap()
    return f"pycolmap {pc.__version__} ({getattr(pc, 'COLMAP_version', 'COLMAP ?')})"


def colmap_reference(images: list[np.ndarray], cfg: ColmapConfig | None = None,
                     masks: list[np.ndarray] | None = None, *, work_dir: Path | None = None,
                     log=None) -> ColmapReference:
    """Run COLMAP on a clip's frames (see the module docstring).

    Args:
        images: ``F`` frames ``(H, W, 3)`` uint8, all of one size (already resized to the
            reference size: the long side ``cfg.size``).
        cfg: settings.
        masks: with ``cfg.mask == "prior"``: ``F`` bool ``(H, W)`` human masks at the images'
            size (True: a person), dilated here.
        work_dir: where COLMAP's database and images go (default: a temporary folder, removed
            after).
        log: called with one line per stage.
    """
    pc = require_pycolmap()
    from PIL import Image

    cfg = cfg or ColmapConfig()
    if not images:
        raise ValueError("colmap_reference: no frames")
    H, W = images[0].shape[:2]
    if any(im.shape != images[0].shape or im.dtype != np.uint8 for im in images):
        raise ValueError("colmap_reference: every frame must be (H, W, 3) uint8 of one size")
    if cfg.mask == "prior" and (masks is None or len(masks) != len(images)):
        raise ValueError("colmap_reference: mask='prior' needs one human mask per frame")
    F = len(images)
    _quiet(pc)
    own = work_dir is None
    root = Path(tempfile.mkdtemp(prefix="gush3r-colmap-")) if own else Path(work_dir)
    t0 = time.perf_counter()
    try:
        img_dir, mask_dir, out_dir = root / "images", root / "masks", root / "sparse"
        for d in (img_dir, mask_dir, out_dir):
            shutil.rmtree(d, ignore_errors=True)
            d.mkdir(parents=True)
        db = root / "database.db"
        db.unlink(missing_ok=True)
        names = [f"{i:06d}.png" for i in range(F)]
        for i, im in enumerate(images):
            Image.fromarray(im).save(img_dir / names[i])
            if cfg.mask == "prior":
                keep = ~dilate_mask(torch.from_numpy(np.asarray(masks[i], bool)),
                                    cfg.mask_dilate).numpy()
                Image.fromarray((keep * 255).astype(np.uint8)).save(
                    mask_dir / f"{names[i]}.png")
        reader = pc.ImageReaderOptions()
        reader.camera_model = cfg.camera_model
        if cfg.mask == "prior":
            reader.mask_path = str(mask_dir)
        ext = pc.FeatureExtractionOptions()
        ext.num_threads = cfg.threads
        ext.sift.max_num_features = cfg.max_features
        pc.extract_features(db, img_dir, camera_mode=pc.CameraMode.SINGLE,
                            reader_options=reader, extraction_options=ext,
                            device=pc.Device.cpu)
        t_ext = time.perf_counter()
        pairing = pc.SequentialPairingOptions()
        pairing.overlap = cfg.overlap
        pairing.quadratic_overlap = True
        matching = pc.FeatureMatchingOptions()
        matching.num_threads = cfg.threads
        pc.match_sequential(db, matching_options=matching, pairing_options=pairing,
                            device=pc.Device.cpu)
        t_match = time.perf_counter()
        models = _map(pc, db, img_dir, out_dir, cfg, relaxed=False)
        ref = _read_model(models, names, W, H)
        relaxed = cfg.relaxed_retry and ref.registered_fraction < cfg.retry_below
        if relaxed:
            shutil.rmtree(out_dir)
            out_dir.mkdir()
            again = _map(pc, db, img_dir, out_dir, cfg, relaxed=True)
            ref2 = _read_model(again, names, W, H)
            relaxed = ref2.registered.sum() > ref.registered.sum()
            if relaxed:
                models, ref = again, ref2
        t_map = time.perf_counter()
        if log:
            log(f"colmap: {F} frames {W}x{H}: features {t_ext - t0:.1f} s, matching "
                f"{t_match - t_ext:.1f} s, mapping {t_map - t_match:.1f} s, "
                f"{len(models)} model(s), {int(ref.registered.sum())} frames registered"
                + (" (relaxed initialisation)" if relaxed else ""))
    finally:
        if own:
            shutil.rmtree(root, ignore_errors=True)
    ref.info = {"colmap": colmap_version(), "settings": asdict(cfg), "frames": F,
                "size": [W, H], "models": len(models),
                "registered": int(ref.registered.sum()),
                "registered_fraction": ref.registered_fraction,
                "points": int(ref.points.shape[0]), "relaxed": bool(relaxed), **ref.info,
                "seconds": time.perf_counter() - t0}
    return ref


def _map(pc, db: Path, img_dir: Path, out_dir: Path, cfg: ColmapConfig, *, relaxed: bool
         ) -> dict:
    """COLMAP's incremental mapping (the relaxed first pair: see ``relaxed_retry``)."""
    opts = pc.IncrementalPipelineOptions()
    opts.num_threads = cfg.threads
    opts.random_seed = cfg.seed
    opts.mapper.random_seed = cfg.seed
    opts.triangulation.random_seed = cfg.seed
    opts.extract_colors = False
    if relaxed:
        opts.mapper.init_min_tri_angle = 4.0
        opts.mapper.init_min_num_inliers = 50
    return pc.incremental_mapping(db, img_dir, out_dir, options=opts)


def _quiet(pc) -> None:
    """COLMAP's own log (a line per image and stage on stderr) down to errors; the stages'
    times are logged here instead."""
    try:
        pc.logging.minloglevel = int(pc.logging.Level.ERROR.value)
    except (AttributeError, TypeError, ValueError):
        pass


def _read_model(models: dict, names: list[str], W: int, H: int) -> ColmapReference:
    """The largest of COLMAP's models as a :class:`ColmapReference` over all ``names``."""
    F = len(names)
    c2w = np.full((F, 4, 4), np.nan)
    registered = np.zeros(F, bool)
    empty = ColmapReference(c2w, registered, np.full((3, 3), np.nan), W, H, np.zeros((0, 3)),
                            np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 2)),
                            {"reprojection_error": float("nan")})
    if not models:
        return empty
    rec = max(models.values(), key=lambda r: r.num_reg_images())
    index = {n: i for i, n in enumerate(names)}
    pid_of = {pid: j for j, pid in enumerate(sorted(rec.points3D))}
    points = np.array([rec.points3D[p].xyz for p in sorted(rec.points3D)],
                      dtype=np.float64).reshape(-1, 3)
    K = None
    of, op, ouv = [], [], []
    for im in rec.images.values():
        has_pose = im.has_pose if not callable(getattr(im, "has_pose", None)) else im.has_pose()
        if im.name not in index or not has_pose:
            continue
        f = index[im.name]
        pose = im.cam_from_world() if callable(im.cam_from_world) else im.cam_from_world
        cfw = np.asarray(pose.matrix(), dtype=np.float64)
        w2c = np.eye(4)
        w2c[:3] = cfw
        c2w[f] = np.linalg.inv(w2c)
        registered[f] = True
        if K is None:
            K = np.asarray(rec.cameras[im.camera_id].calibration_matrix(), dtype=np.float64)
        for p in im.points2D:
            if p.has_point3D() and p.point3D_id in pid_of:
                of.append(f)
                op.append(pid_of[p.point3D_id])
                ouv.append(p.xy)
    if K is None:
        return empty
    # COLMAP's pixel centres are at +0.5 (its principal point W/2 is the image centre), as ours
    return ColmapReference(c2w, registered, K, W, H, points, np.asarray(of, np.int64),
                           np.asarray(op, np.int64), np.asarray(ouv, np.float64).reshape(-1, 2),
                           {"reprojection_error": float(rec.compute_mean_reprojection_error())})


def reference_key(images: list[np.ndarray], cfg: ColmapConfig,
                  masks: list[np.ndarray] | None = None) -> str:
    """The cache key: a hash of the frames' pixels (and masks when used), the settings and
    the COLMAP version."""
    h = hashlib.sha256()
    settings = {k: v for k, v in asdict(cfg).items() if k != "threads"}  # same result
    h.update(json.dumps({"cfg": settings, "colmap": colmap_version()},
                        sort_keys=True).encode())
    for im in images:
        h.update(np.ascontiguousarray(im).tobytes())
    if cfg.mask == "prior" and masks is not None:
        for m in masks:
            h.update(np.packbits(np.asarray(m, bool)).tobytes())
    return h.hexdigest()[:16]


def cached_reference(cache_dir: Path, name: str, images: list[np.ndarray],
                     cfg: ColmapConfig | None = None, masks: list[np.ndarray] | None = None,
                     *, log=None) -> tuple[ColmapReference, bool]:
    """The clip's reference from ``cache_dir`` (``(ref, True)``) or made now and stored
    there (``(ref, False)``); see :func:`colmap_reference`."""
    cfg = cfg or ColmapConfig()
    folder = Path(cache_dir) / f"{name}-{reference_key(images, cfg, masks)}"
    if (folder / "reference.npz").is_file() and (folder / "reference.json").is_file():
        return ColmapReference.load(folder), True
    ref = colmap_reference(images, cfg, masks, log=log)
    ref.save(folder)
    return ref, False

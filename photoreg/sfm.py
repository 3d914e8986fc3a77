"""Relative orientation of the photos through pycolmap (structure from motion).

:func:`run_sfm` takes image files and a work folder (pycolmap needs a database and an image
folder on disk) and returns an :class:`SfMModel`: calibrated cameras in an arbitrary frame,
sparse points with colours and tracks, and the names of the photos that could not be oriented
with the reason. Everything in the returned model follows photoreg's conventions (world→camera
pose, OpenCV pixel centres, full-resolution pixels); the pycolmap reconstruction it also holds is
at the SfM image size and in COLMAP's pixel convention.

Steps
-----
1. **Images.** Photos larger than ``max_image_size`` (longer side) are downscaled into
   ``work_dir/images`` (the others are linked); cameras and pixels are scaled back to full
   resolution at the end (exact per-axis scale, pixel-centre convention kept, as
   :meth:`Camera.scaled`).
2. **Cameras.** Intrinsics are shared per group: with ``shared_intrinsics`` all photos of the same
   size and EXIF focal length form one group (one COLMAP camera), otherwise each photo has its own.
   ``known_cameras`` (full-resolution intrinsics, e.g. from a calibration) fix a photo's
   intrinsics; photos with equal known intrinsics share a camera. The COLMAP camera model is
   ``camera_model`` for unknown intrinsics and the smallest model that holds a known camera exactly
   (PINHOLE / RADIAL / OPENCV / FULL_OPENCV) otherwise.
3. **Features.** ``features="colmap"``: pycolmap SIFT (RootSIFT). ``features="photoreg"``: the
   pyramid SIFT + NCC matcher of :mod:`photoreg.match`, run per pair; its matched points are merged
   into per-image keypoints (points within ``merge_radius`` pixels are one keypoint), written into the
   COLMAP database with the matches, and verified by pycolmap's two-view geometric verification.
4. **Pairs.** ``exhaustive`` (all pairs; fine up to a few hundred photos), ``sequential`` (each
   photo with the next ``sequential_overlap`` ones, in the given order), ``spatial`` (the
   ``neighbors`` nearest by approximate positions: ``positions=`` or the poses of
   ``known_cameras``), ``retrieval`` (vocabulary-free image retrieval: RootSIFT on thumbnails,
   a k-means codebook built from these photos, VLAD vectors, the ``neighbors`` most similar
   photos plus the sequential neighbours). The last three grow about linearly with the number of
   photos.
5. **Mapping.** pycolmap incremental mapping (seeded, ``num_threads``); the largest model is kept,
   photos of other models or of none are listed in ``unregistered`` with the reason.

:func:`register_remaining` tries the unregistered photos again one by one: 2D–3D
correspondences from their verified matches to registered photos' tracks, then resection.

pycolmap results vary slightly from run to run even when seeded (multithreaded matching and
bundle adjustment); ``num_threads=1`` removes most of it.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import math
import os
import shutil
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .camera import Camera
from .errors import InputError, ReconstructionError
from .formats import read_image
from .formats.colmap import PIXEL_SHIFT, camera_from_pycolmap, camera_to_pycolmap, colmap_params
from .progress import ProgressFn

log = logging.getLogger(__name__)

#: file in an SfM work folder once its feature extraction finished (the database is then reused by reuse_database)
FEATURES_DONE = "features.done"

__all__ = ["SfMConfig", "SfMModel", "run_sfm", "register_remaining", "select_pairs", "camera_from_colmap",
           "camera_to_colmap", "colmap_model_for", "SUPPORTED_CAMERA_MODELS"]

#: COLMAP camera models photoreg converts exactly (OpenCV distortion k1 k2 p1 p2 k3)
SUPPORTED_CAMERA_MODELS = ("SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV", "FULL_OPENCV")
_FEATURES = ("colmap", "photoreg")
_PAIRING = ("exhaustive", "sequential", "spatial", "retrieval")


# ============================================================================== config
@dataclass
class SfMConfig:
    """Options of :func:`run_sfm` (TOML table ``[sfm]``)."""

    #: "colmap" (pycolmap SIFT + matching) or "photoreg" (photoreg.match pyramid SIFT + NCC)
    features: str = "colmap"
    #: longer image side used for SfM (photos are downscaled; None = full resolution)
    max_image_size: int | None = 3200
    #: SIFT features per image (colmap features)
    max_num_features: int = 8192
    #: COLMAP camera model for photos of unknown intrinsics (see SUPPORTED_CAMERA_MODELS)
    camera_model: str = "SIMPLE_RADIAL"
    #: one camera per group of photos with the same size and EXIF focal (else one per photo)
    shared_intrinsics: bool = True
    #: refine unknown intrinsics in the mapper's bundle adjustments
    refine_intrinsics: bool = True
    #: refine the intrinsics of ``known_cameras`` too (they are only a starting point)
    refine_known_intrinsics: bool = False
    refine_principal_point: bool = False
    #: pair selection: exhaustive | sequential | spatial | retrieval
    pairing: str = "exhaustive"
    sequential_overlap: int = 5
    #: partners per photo for spatial / retrieval pairing
    neighbors: int = 8
    #: minimum verified inlier matches for a pair (two-view geometry) and for the mapper
    min_num_inliers: int = 15
    #: epipolar RANSAC threshold of the two-view verification, in SfM-image pixels
    verification_max_error: float = 4.0
    guided_matching: bool = False
    #: photoreg features: matched points closer than this (SfM-image pixels) are one keypoint
    merge_radius: float = 1.0
    #: photoreg features: options passed to photoreg.match.MatchConfig (e.g. {"levels": 1})
    match_options: dict = field(default_factory=dict)
    #: keep several models when the photos fall apart into groups (only the largest is returned)
    multiple_models: bool = True
    #: threads for pycolmap (-1 = all cores); 1 makes the mapper (nearly) deterministic
    num_threads: int = -1
    #: seed of pycolmap's random generators (None = not seeded)
    random_seed: int | None = 0
    #: JPEG quality of downscaled SfM images
    jpeg_quality: int = 95

    def __post_init__(self):
        from .errors import ConfigError

        if self.features not in _FEATURES:
            raise ConfigError(f"{self.features!r} is not one of {list(_FEATURES)}", field="sfm.features")
        if self.pairing not in _PAIRING:
            raise ConfigError(f"{self.pairing!r} is not one of {list(_PAIRING)}", field="sfm.pairing")
        if self.camera_model not in SUPPORTED_CAMERA_MODELS:
            raise ConfigError(f"{self.camera_model!r} is not one of {list(SUPPORTED_CAMERA_MODELS)}",
                              field="sfm.camera_model")
        if self.max_image_size is not None and self.max_image_size < 64:
            raise ConfigError(f"max_image_size must be ≥ 64 or None, got {self.max_image_size}",
                              field="sfm.max_image_size")
        if self.sequential_overlap < 1 or self.neighbors < 1:
            raise ConfigError("sequential_overlap and neighbors must be ≥ 1", field="sfm.neighbors")
        if self.min_num_inliers < 5:
            raise ConfigError(f"min_num_inliers must be ≥ 5, got {self.min_num_inliers}", field="sfm.min_num_inliers")

    def replace(self, **changes) -> SfMConfig:
        return dataclasses.replace(self, **changes)


# ============================================================================== model
@dataclass(eq=False)
class SfMModel:
    """A sparse model in photoreg's conventions (see the module docstring).

    ``tracks[i]`` lists the observations of ``points3d[i]`` as ``(image name, (u, v))`` with
    full-resolution OpenCV pixels. ``camera_ids`` maps every photo (registered or not) to its
    intrinsics group and ``intrinsics`` to its full-resolution intrinsics (identity pose; for
    unregistered photos the prior from EXIF or ``known_cameras``). ``keypoint_points[name]`` is
    ``(keypoint indices in the database, point indices)`` of the photo's observations.
    """

    cameras: dict[str, Camera]
    points3d: np.ndarray
    colors: np.ndarray
    tracks: list[list[tuple[str, np.ndarray]]]
    reconstruction: object | None = None
    unregistered: dict[str, str] = field(default_factory=dict)
    camera_ids: dict[str, int] = field(default_factory=dict)
    intrinsics: dict[str, Camera] = field(default_factory=dict)
    camera_models: dict[int, str] = field(default_factory=dict)
    keypoint_points: dict[str, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)
    database_path: Path | None = None
    image_dir: Path | None = None
    #: SfM image size (w, h) of each photo (keypoints in the database are at this size)
    sfm_sizes: dict[str, tuple[int, int]] = field(default_factory=dict)
    stats: dict = field(default_factory=dict)

    def __post_init__(self):
        self.points3d = np.asarray(self.points3d, dtype=np.float64).reshape(-1, 3)
        n = len(self.points3d)
        if self.colors is None or len(self.colors) == 0:
            self.colors = np.full((n, 3), 128, np.uint8)
        self.colors = np.asarray(self.colors, dtype=np.uint8).reshape(-1, 3)
        if len(self.tracks) != n or len(self.colors) != n:
            raise InputError(f"SfMModel: {n} points but {len(self.tracks)} tracks and {len(self.colors)} colours")
        for name, cam in self.cameras.items():
            self.intrinsics.setdefault(name, cam.copy(R=np.eye(3), t=np.zeros(3)))
        if not self.camera_ids:
            self.camera_ids = _group_by_intrinsics(self.intrinsics)

    # ---------------------------------------------------------------- queries
    @property
    def names(self) -> list[str]:
        return sorted(self.cameras)

    @property
    def num_points(self) -> int:
        return len(self.points3d)

    def track_lengths(self) -> np.ndarray:
        return np.array([len(t) for t in self.tracks], dtype=np.int64)

    def observations(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """(pixels (K, 2), point indices (K,)) of one photo."""
        uv, idx = [], []
        for i, tr in enumerate(self.tracks):
            for n, p in tr:
                if n == name:
                    uv.append(p)
                    idx.append(i)
        return np.asarray(uv, dtype=np.float64).reshape(-1, 2), np.asarray(idx, dtype=np.int64)

    def all_observations(self) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """Every photo's (pixels (K, 2), point indices (K,)), in one pass over the tracks."""
        acc: dict[str, tuple[list, list]] = {}
        for i, tr in enumerate(self.tracks):
            for n, p in tr:
                a = acc.setdefault(n, ([], []))
                a[0].append(p)
                a[1].append(i)
        return {n: (np.asarray(u, dtype=np.float64).reshape(-1, 2), np.asarray(j, dtype=np.int64))
                for n, (u, j) in acc.items()}

    def reprojection_errors(self) -> dict[str, np.ndarray]:
        """Per photo, the reprojection error (px) of each of its observations (photoreg's projection)."""
        out = {}
        for name, (uv, idx) in self.all_observations().items():
            cam = self.cameras.get(name)
            if cam is None:
                continue
            out[name] = np.linalg.norm(cam.project(self.points3d[idx]) - uv, axis=1)
        return out

    def copy(self) -> SfMModel:
        rec = self.reconstruction
        if rec is not None:
            from ._colmap import pycolmap

            rec = pycolmap.Reconstruction(rec)
        return dataclasses.replace(
            self, cameras={k: c.copy() for k, c in self.cameras.items()}, points3d=self.points3d.copy(),
            colors=self.colors.copy(), tracks=[list(t) for t in self.tracks], reconstruction=rec,
            unregistered=dict(self.unregistered), camera_ids=dict(self.camera_ids),
            intrinsics={k: c.copy() for k, c in self.intrinsics.items()}, camera_models=dict(self.camera_models),
            keypoint_points={k: (a.copy(), b.copy()) for k, (a, b) in self.keypoint_points.items()},
            sfm_sizes=dict(self.sfm_sizes), stats=dict(self.stats))

    def summary(self) -> dict:
        tl = self.track_lengths()
        errs = self.reprojection_errors()
        allerr = np.concatenate(list(errs.values())) if errs else np.zeros(0)
        return {"registered": len(self.cameras), "unregistered": dict(self.unregistered),
                "points": self.num_points, "observations": int(tl.sum()),
                "mean_track_length": float(tl.mean()) if len(tl) else 0.0,
                "mean_reprojection_error_px": float(allerr.mean()) if allerr.size else float("nan")}


def _group_by_intrinsics(intrinsics: dict[str, Camera]) -> dict[str, int]:
    groups: dict[tuple, int] = {}
    out = {}
    for name in sorted(intrinsics):
        c = intrinsics[name]
        key = (c.width, c.height, c.fx, c.fy, c.cx, c.cy, *c.dist.tolist())
        out[name] = groups.setdefault(key, len(groups) + 1)
    return out


# ============================================================================== COLMAP cameras
# Conversions (and the 0.5 px pixel-centre shift) live in photoreg/formats/colmap.py; SfM keypoints written to or read
# from the database are shifted with its PIXEL_SHIFT.
def colmap_model_for(camera: Camera) -> str:
    """The COLMAP model photoreg writes for ``camera`` (PINHOLE / OPENCV / FULL_OPENCV by its distortion)."""
    return colmap_params(camera)[0]


def camera_to_colmap(camera: Camera, model: str | None = None, camera_id: int = 1):
    """photoreg :class:`Camera` → pycolmap.Camera; a single-focal model takes fx ≈ fy (within 1e-3) as equal."""
    if model in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL") and camera.fx != camera.fy \
            and abs(camera.fx - camera.fy) <= 1e-3 * camera.fx:
        f = 0.5 * (camera.fx + camera.fy)
        camera = camera.copy(fx=f, fy=f)
    return camera_to_pycolmap(camera, int(camera_id), model)


def camera_from_colmap(cam, name: str = "") -> Camera:
    """pycolmap.Camera → photoreg :class:`Camera` (intrinsics only)."""
    return camera_from_pycolmap(cam, name=name)


@contextlib.contextmanager
def _colmap_log_level():
    """COLMAP's own (glog) messages only at warning level and above unless this logger is at DEBUG."""
    from ._colmap import pycolmap

    lg = getattr(pycolmap, "logging", None)
    if lg is None or log.isEnabledFor(logging.DEBUG):
        yield
        return
    old = lg.minloglevel
    lg.minloglevel = max(int(old), 1)
    try:
        yield
    finally:
        lg.minloglevel = old


def _rescale_camera(cam: Camera, width: int, height: int) -> Camera:
    """Exact per-axis rescale of intrinsics to a new image size (pixel-centre convention kept)."""
    sx, sy = width / cam.width, height / cam.height
    return cam.copy(width=width, height=height, fx=cam.fx * sx, fy=cam.fy * sy,
                    cx=(cam.cx + 0.5) * sx - 0.5, cy=(cam.cy + 0.5) * sy - 0.5)


def _pose_from_image(img) -> tuple[np.ndarray, np.ndarray]:
    T = img.cam_from_world()
    return np.asarray(T.rotation.matrix(), dtype=np.float64), np.asarray(T.translation, dtype=np.float64)


# ============================================================================== images
@dataclass
class _Photo:
    name: str
    path: Path
    width: int
    height: int
    sfm_width: int
    sfm_height: int
    prior: Camera | None = None  # full-resolution intrinsics prior (EXIF) or known camera
    known: bool = False

    def to_full(self, uv: np.ndarray) -> np.ndarray:
        """SfM-image OpenCV pixels → full-resolution OpenCV pixels."""
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        sx, sy = self.width / self.sfm_width, self.height / self.sfm_height
        return np.stack([(uv[:, 0] + 0.5) * sx - 0.5, (uv[:, 1] + 0.5) * sy - 0.5], axis=1)


def _sfm_size(w: int, h: int, max_size: int) -> tuple[int, int]:
    """SfM image size with the longer side ≤ ``max_size``, the same scale on both axes where possible.

    ``(w, h) = a · (w, h) / gcd(w, h)`` for an integer ``a`` keeps the aspect exactly (3072×2048 → 999×666
    for 1000); when that would shrink the image by more than 10% beyond ``max_size`` the nearest sizes are used
    (the per-axis scales then differ by less than half a pixel over the image).
    """
    g = math.gcd(w, h)
    unit = max(w, h) // g
    a = max_size // unit
    if a >= 1 and a * unit >= 0.9 * max_size:
        return a * (w // g), a * (h // g)
    s = max_size / max(w, h)
    return max(1, round(w * s)), max(1, round(h * s))


def _prepare_images(paths: list[Path], image_dir: Path, max_size: int | None, jpeg_quality: int,
                    progress: ProgressFn | None) -> list[_Photo]:
    import cv2


    image_dir.mkdir(parents=True, exist_ok=True)
    photos = []
    for i, p in enumerate(paths):
        img = read_image(p, "photo")  # the stored pixels, as pycolmap reads them (cv2.imread failed on a turned TIFF)
        h, w = img.shape[:2]
        dst = image_dir / p.name
        if max_size is not None and max(w, h) > max_size:
            sw, sh = _sfm_size(w, h, max_size)
            small = cv2.resize(img, (sw, sh), interpolation=cv2.INTER_AREA)
            tmp = dst.with_name(".tmp-" + dst.name)
            params = [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)] if dst.suffix.lower() in (".jpg", ".jpeg") else []
            if not cv2.imwrite(str(tmp), small, params):
                raise InputError(f"cannot write the downscaled SfM image {tmp}", path=p)
            os.replace(tmp, dst)
        else:
            sw, sh = w, h
            if dst.exists() or dst.is_symlink():
                dst.unlink()
            try:
                dst.symlink_to(p.resolve())
            except OSError:
                shutil.copy2(p, dst)
        photos.append(_Photo(p.name, p, w, h, sw, sh))
        if progress is not None:
            progress(i + 1, len(paths), f"preparing images ({p.name})")
    return photos


def _exif_prior(photo: _Photo, model: str) -> Camera | None:
    """Full-resolution intrinsics prior from the original file's EXIF (None without a focal length)."""
    from ._colmap import pycolmap

    opts = pycolmap.ImageReaderOptions()
    opts.camera_model = model
    try:
        cam = pycolmap.infer_camera_from_image(str(photo.path), opts)
    except Exception as e:  # noqa: BLE001 - pycolmap raises plain RuntimeErrors
        log.debug("no EXIF camera for %s: %s", photo.name, e)
        return None
    if cam is None or not cam.has_prior_focal_length:
        return None
    try:
        c = camera_from_colmap(cam, photo.name)
    except InputError:
        return None
    if (c.width, c.height) != (photo.width, photo.height):
        c = _rescale_camera(c, photo.width, photo.height)
    return c


# ============================================================================== pairs
def select_pairs(names: Sequence[str], method: str = "exhaustive", *, overlap: int = 5, neighbors: int = 8,
                 positions: dict[str, np.ndarray] | None = None, images: dict[str, np.ndarray] | None = None,
                 seed: int = 0) -> list[tuple[str, str]]:
    """Image pairs to match, each as (a, b) with a before b in ``names``.

    ``spatial`` needs ``positions`` (approximate centres) for the photos; photos without one are
    paired sequentially. ``retrieval`` needs ``images`` (thumbnails or SfM images, any size).
    """
    names = list(names)
    n = len(names)
    index = {nm: i for i, nm in enumerate(names)}
    pairs: set[tuple[int, int]] = set()

    def add(i, j):
        if i != j:
            pairs.add((min(i, j), max(i, j)))

    if method == "exhaustive":
        for i in range(n):
            for j in range(i + 1, n):
                add(i, j)
    elif method == "sequential":
        for i in range(n):
            for j in range(i + 1, min(n, i + 1 + overlap)):
                add(i, j)
    elif method == "spatial":
        if not positions:
            raise InputError("pairing 'spatial' needs approximate photo positions (positions= or known_cameras with "
                             "poses); use 'retrieval' or 'sequential' otherwise", field="sfm.pairing")
        have = [i for i, nm in enumerate(names) if nm in positions]
        if len(have) >= 2:
            from scipy.spatial import cKDTree

            P = np.array([np.asarray(positions[names[i]], dtype=np.float64).reshape(3) for i in have])
            k = min(neighbors + 1, len(have))
            _, nn = cKDTree(P).query(P, k=k)
            for a, row in enumerate(np.atleast_2d(nn)):
                for b in row[1:]:
                    add(have[a], have[int(b)])
        for i in range(n):  # photos without a position: sequential neighbours
            if names[i] not in positions:
                for j in range(max(0, i - overlap), min(n, i + 1 + overlap)):
                    add(i, j)
    elif method == "retrieval":
        if images is None:
            raise InputError("pairing 'retrieval' needs the images", field="sfm.pairing")
        desc = _vlad_descriptors([images[nm] for nm in names], seed=seed)
        sim = desc @ desc.T
        np.fill_diagonal(sim, -np.inf)
        k = min(neighbors, n - 1)
        for i in range(n):
            for j in np.argsort(-sim[i])[:k]:
                add(i, int(j))
            if i + 1 < n:
                add(i, i + 1)
    else:
        raise InputError(f"unknown pairing {method!r}; use one of {list(_PAIRING)}", field="sfm.pairing")
    return [(names[i], names[j]) for i, j in sorted(pairs) if names[i] in index and names[j] in index]


def _thumbnail(path: Path, size: int = 480) -> np.ndarray:
    """Grey image with the longer side at most ``size``."""
    import cv2


    g = read_image(path, "SfM image", cv2.IMREAD_GRAYSCALE)  # the stored pixels, as pycolmap reads them
    s = size / max(g.shape)
    if s < 1:
        g = cv2.resize(g, (max(1, round(g.shape[1] * s)), max(1, round(g.shape[0] * s))), interpolation=cv2.INTER_AREA)
    return g


def _vlad_descriptors(images: list[np.ndarray], *, thumb: int = 480, n_features: int = 600, k: int = 32,
                      seed: int = 0) -> np.ndarray:
    """Vocabulary-free global descriptors: RootSIFT on thumbnails, a k-means codebook from these images, VLAD."""
    import cv2

    from .match import to_gray

    sift = cv2.SIFT_create(nfeatures=n_features)
    per = []
    for img in images:
        g = to_gray(img)
        s = thumb / max(g.shape)
        if s < 1:
            g = cv2.resize(g, (max(1, round(g.shape[1] * s)), max(1, round(g.shape[0] * s))),
                           interpolation=cv2.INTER_AREA)
        _, d = sift.detectAndCompute(g, None)
        if d is None:
            d = np.zeros((0, 128), np.float32)
        d = np.sqrt(d / np.maximum(d.sum(axis=1, keepdims=True), 1e-12)).astype(np.float32)
        per.append(d)
    alld = np.vstack([d for d in per if len(d)]) if any(len(d) for d in per) else np.zeros((0, 128), np.float32)
    if len(alld) < k:
        return np.eye(len(images), dtype=np.float64)  # no texture: every pair equally (dis)similar
    rng = np.random.default_rng(seed)
    sample = alld[rng.choice(len(alld), size=min(len(alld), 20000), replace=False)]
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 1e-4)
    cv2.setRNGSeed(int(seed))
    _, _, centers = cv2.kmeans(sample, k, None, crit, 2, cv2.KMEANS_PP_CENTERS)
    out = np.zeros((len(images), k * 128))
    for i, d in enumerate(per):
        if not len(d):
            continue
        a = np.argmin(((d[:, None, :] - centers[None]) ** 2).sum(-1), axis=1)
        v = np.zeros((k, 128))
        np.add.at(v, a, d - centers[a])
        v = np.sign(v) * np.sqrt(np.abs(v))  # power normalization
        v /= np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1e-12)  # intra-normalization
        v = v.ravel()
        out[i] = v / max(np.linalg.norm(v), 1e-12)
    return out


# ============================================================================== photoreg features
def _merge_points(pts: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """Cluster points closer than ``radius`` (connected components); returns (centres, label per point)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    if len(pts) == 0:
        return np.zeros((0, 2)), np.zeros(0, np.int64)
    pairs = cKDTree(pts).query_pairs(radius, output_type="ndarray")
    n = len(pts)
    g = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n)) if len(pairs) else \
        coo_matrix((n, n))
    _, lab = connected_components(g, directed=False)
    cnt = np.bincount(lab)
    centres = np.stack([np.bincount(lab, weights=pts[:, 0]) / cnt, np.bincount(lab, weights=pts[:, 1]) / cnt], 1)
    return centres, lab.astype(np.int64)


def _photoreg_features(photos: list[_Photo], image_dir: Path, pairs: list[tuple[str, str]], config: SfMConfig,
                       progress: ProgressFn | None):
    """Match every pair with photoreg.match; merge points into keypoints. Returns (keypoints, matches)."""
    import cv2

    from .match import MatchConfig, match_images

    mcfg = MatchConfig(**{"ransac_threshold": max(1.0, config.verification_max_error / 2), **config.match_options})
    gray: dict[str, np.ndarray] = {}  # small cache: pairs come sorted by their first photo

    def load(nm):
        if nm in gray:
            gray[nm] = gray.pop(nm)  # most recently used last
        else:
            # the stored pixels (not turned by an EXIF Orientation): the keypoints go to pycolmap, which reads those
            gray[nm] = read_image(image_dir / nm, "SfM image", cv2.IMREAD_GRAYSCALE)
            while len(gray) > 16:
                gray.pop(next(iter(gray)))
        return gray[nm]

    raw: dict[str, list[np.ndarray]] = {p.name: [] for p in photos}
    counts = {p.name: 0 for p in photos}
    pair_refs = []
    for k, (a, b) in enumerate(pairs):
        m = match_images(load(a), load(b), config=mcfg)
        if m.n_inliers >= config.min_num_inliers:
            pa, pb = m.inlier_points()
            ia = counts[a] + np.arange(len(pa))
            ib = counts[b] + np.arange(len(pb))
            raw[a].append(pa)
            raw[b].append(pb)
            counts[a] += len(pa)
            counts[b] += len(pb)
            pair_refs.append((a, b, ia, ib))
        else:
            log.debug("photoreg matches %s–%s: %d inliers (%s)", a, b, m.n_inliers, m.reason)
        if progress is not None:
            progress(k + 1, len(pairs), f"matching {a}–{b}")
    keypoints, labels = {}, {}
    for nm, lst in raw.items():
        pts = np.vstack(lst) if lst else np.zeros((0, 2))
        keypoints[nm], labels[nm] = _merge_points(pts, config.merge_radius)
    matches = {}
    for a, b, ia, ib in pair_refs:
        mm = np.unique(np.stack([labels[a][ia], labels[b][ib]], 1), axis=0)
        # a keypoint matched to several keypoints of the other image: keep none of them (ambiguous)
        ua, ca = np.unique(mm[:, 0], return_counts=True)
        ub, cb = np.unique(mm[:, 1], return_counts=True)
        ok = np.isin(mm[:, 0], ua[ca == 1]) & np.isin(mm[:, 1], ub[cb == 1])
        matches[(a, b)] = mm[ok]
    return keypoints, matches


# ============================================================================== run_sfm
def run_sfm(image_paths: Sequence, work_dir, *, config: SfMConfig | None = None,
            known_cameras: dict[str, Camera] | None = None, positions: dict[str, np.ndarray] | None = None,
            progress: ProgressFn | None = None, reuse_database: bool = False) -> SfMModel:
    """Structure from motion over ``image_paths`` (see the module docstring).

    ``work_dir`` receives ``images/`` (SfM images), ``database.db`` and ``sparse/``; an existing
    database there is replaced, unless ``reuse_database`` (pycolmap features only) and the earlier run finished
    its feature extraction: then the pairs it has matched are not matched again, so a run interrupted in
    matching (hours on hundreds of photos) goes on where it stopped. The caller keeps
    ``work_dir`` to one set of photos and options. ``known_cameras`` maps image names (file names) to
    full-resolution intrinsics; ``positions`` maps names to approximate centres (for ``pairing="spatial"``).
    Raises :class:`ReconstructionError` when no model could be built, naming what was found.
    """
    with _colmap_log_level():
        return _run_sfm(image_paths, work_dir, config=config, known_cameras=known_cameras, positions=positions,
                        progress=progress, reuse_database=reuse_database)


def _run_sfm(image_paths: Sequence, work_dir, *, config: SfMConfig | None, known_cameras, positions,
             progress: ProgressFn | None, reuse_database: bool = False) -> SfMModel:
    from ._colmap import pycolmap

    cfg = config or SfMConfig()
    t_start = time.perf_counter()
    paths = [Path(p) for p in image_paths]
    if len(paths) < 2:
        raise InputError(f"structure from motion needs at least 2 photos, got {len(paths)}")
    names = [p.name for p in paths]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise InputError(f"photo file names must be unique (pycolmap keys images by name); duplicated: {dup}")
    known = dict(known_cameras or {})
    unknown_known = sorted(set(known) - set(names))
    if unknown_known:
        raise InputError(f"known_cameras names {unknown_known} are not among the photos {names[:5]}...")
    work = Path(work_dir)
    work.mkdir(parents=True, exist_ok=True)
    image_dir = work / "images"
    db_path = work / "database.db"
    reused = None
    done_marker = work / FEATURES_DONE  # extraction finished: resumed at matching (each group gets one camera)
    if reuse_database and cfg.features == "colmap" and db_path.is_file() and done_marker.is_file():
        try:
            with pycolmap.Database.open(db_path) as db:
                reused = (db.num_images(), db.num_matched_image_pairs())
        except Exception as e:  # noqa: BLE001 - a damaged database is made again
            log.warning("%s: the database of an earlier run cannot be read (%s); it is made again", db_path, e)
    if reused is None:
        for p in (db_path, Path(str(db_path) + "-wal"), Path(str(db_path) + "-shm"), done_marker):
            if p.exists():
                p.unlink()
    else:
        log.info("%s: an interrupted run's database (%d photos, %d matched pairs): only what it lacks is done",
                 db_path, *reused)
    sparse = work / "sparse"
    if sparse.exists():
        shutil.rmtree(sparse)
    sparse.mkdir(parents=True)

    def stage(k, msg):
        if progress is not None:
            progress(k, 5, msg)

    if cfg.random_seed is not None:
        pycolmap.set_random_seed(int(cfg.random_seed))

    stage(0, "preparing images")
    photos = _prepare_images(paths, image_dir, cfg.max_image_size, cfg.jpeg_quality, None)
    by_name = {p.name: p for p in photos}
    for p in photos:
        if p.name in known:
            kc = known[p.name]
            if (kc.width, kc.height) != (p.width, p.height):
                raise InputError(f"known camera is {kc.width}×{kc.height} but the photo is {p.width}×{p.height}",
                                 path=p.path)
            p.prior, p.known = kc.copy(R=np.eye(3), t=np.zeros(3), name=p.name), True
        else:
            p.prior = _exif_prior(p, cfg.camera_model)

    # ---- camera groups: (model, params string at SfM size or "", names)
    groups: list[tuple[str, str, list[str], bool]] = []
    if cfg.shared_intrinsics:
        keyed: dict[tuple, list[str]] = {}
        for p in photos:
            if p.known:
                k = ("known", p.width, p.height, p.prior.fx, p.prior.fy, p.prior.cx, p.prior.cy,
                     *p.prior.dist.tolist())
            else:
                k = ("exif", p.width, p.height, None if p.prior is None else round(p.prior.fx, 1))
            keyed.setdefault(k, []).append(p.name)
        group_lists = list(keyed.values())
    else:
        group_lists = [[p.name] for p in photos]
    for members in group_lists:
        p0 = by_name[members[0]]
        if p0.known:
            model = colmap_model_for(p0.prior)
            c = camera_to_colmap(_rescale_camera(p0.prior, p0.sfm_width, p0.sfm_height), model)
            groups.append((model, ",".join(repr(float(v)) for v in c.params), members, True))
        elif p0.prior is not None:
            c = camera_to_colmap(_rescale_camera(p0.prior, p0.sfm_width, p0.sfm_height), cfg.camera_model)
            groups.append((cfg.camera_model, ",".join(repr(float(v)) for v in c.params), members, False))
        else:
            groups.append((cfg.camera_model, "", members, False))

    nthreads = int(cfg.num_threads)
    stage(1, "extracting features")
    t = time.perf_counter()
    for model, params, members, _ in groups:
        reader = pycolmap.ImageReaderOptions()
        reader.camera_model = model
        reader.camera_params = params
        mode = pycolmap.CameraMode.SINGLE if cfg.shared_intrinsics else pycolmap.CameraMode.PER_IMAGE
        if cfg.features == "colmap":
            ext = pycolmap.FeatureExtractionOptions()
            ext.num_threads = nthreads
            ext.max_image_size = max(max(by_name[m].sfm_width, by_name[m].sfm_height) for m in members)
            ext.sift.max_num_features = int(cfg.max_num_features)
            pycolmap.extract_features(db_path, image_dir, image_names=members, camera_mode=mode,
                                      reader_options=reader, extraction_options=ext, device=pycolmap.Device.cpu)
        else:
            if not db_path.exists():
                pycolmap.Database.open(db_path).close()  # import_images needs an existing database
            pycolmap.import_images(db_path, image_dir, camera_mode=mode, image_names=members, options=reader)
    t_extract = time.perf_counter() - t
    if cfg.features == "colmap":
        done_marker.write_text("feature extraction finished\n")

    with pycolmap.Database.open(db_path) as db:
        db_images = {im.name: im for im in db.read_all_images()}
    missing = sorted(set(names) - set(db_images))
    if missing:
        raise ReconstructionError(f"pycolmap did not import photos {missing} (unreadable by COLMAP's image reader?)")

    # ---- pairs and matching
    stage(2, "matching")
    t = time.perf_counter()
    pos = dict(positions or {})
    if cfg.pairing == "spatial" and not pos:
        pos = {n: c.center for n, c in known.items() if np.any(c.t != 0) or np.any(c.R != np.eye(3))}
    thumbs = None
    if cfg.pairing == "retrieval":
        thumbs = {n: _thumbnail(image_dir / n) for n in names}
    pairs = select_pairs(names, cfg.pairing, overlap=cfg.sequential_overlap, neighbors=cfg.neighbors,
                         positions=pos, images=thumbs, seed=cfg.random_seed or 0)
    if not pairs:
        raise ReconstructionError("no image pairs were selected for matching")
    verify = pycolmap.TwoViewGeometryOptions()
    verify.min_num_inliers = int(cfg.min_num_inliers)
    verify.ransac.max_error = float(cfg.verification_max_error)
    if cfg.random_seed is not None:
        verify.ransac.random_seed = int(cfg.random_seed)
    if cfg.features == "colmap":
        mopt = pycolmap.FeatureMatchingOptions()
        mopt.num_threads = nthreads
        mopt.guided_matching = bool(cfg.guided_matching)
        if cfg.pairing == "exhaustive":
            pycolmap.match_exhaustive(db_path, matching_options=mopt, verification_options=verify,
                                      device=pycolmap.Device.cpu)
        else:
            pair_file = work / "pairs.txt"
            tmp = work / ".pairs.txt.tmp"
            tmp.write_text("".join(f"{a} {b}\n" for a, b in pairs))
            os.replace(tmp, pair_file)
            popt = pycolmap.ImportedPairingOptions()
            popt.match_list_path = pair_file
            pycolmap.match_image_pairs(db_path, matching_options=mopt, pairing_options=popt,
                                       verification_options=verify, device=pycolmap.Device.cpu)
    else:
        def mprog(d, n, msg):
            if progress is not None:
                progress(2, 5, f"{msg} ({d}/{n})")

        kps, matches = _photoreg_features(photos, image_dir, pairs, cfg, mprog)
        with pycolmap.Database.open(db_path) as db:
            for nm, k in kps.items():
                db.write_keypoints(db_images[nm].image_id, (k + PIXEL_SHIFT).astype(np.float32))
            for (a, b), mm in matches.items():
                if len(mm):
                    db.write_matches(db_images[a].image_id, db_images[b].image_id, mm.astype(np.uint32))
        vopt = pycolmap.GeometricVerifierOptions()
        vopt.num_threads = nthreads
        pycolmap.geometric_verification(db_path, verifier_options=vopt, two_view_geometry_options=verify)
    t_match = time.perf_counter() - t

    # ---- mapping
    stage(3, "incremental mapping")
    t = time.perf_counter()
    opts = pycolmap.IncrementalPipelineOptions()
    opts.min_num_matches = int(cfg.min_num_inliers)
    opts.multiple_models = bool(cfg.multiple_models)
    opts.num_threads = nthreads
    if cfg.random_seed is not None:
        opts.random_seed = int(cfg.random_seed)
    all_known = all(g[3] for g in groups)
    if known and not cfg.refine_known_intrinsics:
        # known cameras are held constant (constant_cameras below); the switch is for the others
        refine_f = cfg.refine_intrinsics and not all_known
    else:
        refine_f = cfg.refine_intrinsics or bool(known)
    opts.ba_refine_focal_length = bool(refine_f)
    opts.ba_refine_extra_params = bool(refine_f)
    opts.ba_refine_principal_point = bool(refine_f and cfg.refine_principal_point)
    opts.mapper.abs_pose_refine_focal_length = bool(refine_f)
    opts.mapper.abs_pose_refine_extra_params = bool(refine_f)
    with pycolmap.Database.open(db_path) as db:
        cams_db = {im.name: im.camera_id for im in db.read_all_images()}
    known_cam_ids = {cams_db[n] for _, _, members, is_known in groups if is_known for n in members}
    if known_cam_ids and not cfg.refine_known_intrinsics:
        opts.constant_cameras = set(int(c) for c in known_cam_ids)
        opts.mapper.constant_cameras = set(int(c) for c in known_cam_ids)
    n_registered = [0]

    def next_image():
        n_registered[0] += 1
        if progress is not None:
            progress(3, 5, f"incremental mapping: {n_registered[0]} photos registered")

    try:
        recs = pycolmap.incremental_mapping(db_path, image_dir, sparse, options=opts, next_image_callback=next_image)
    except Exception as e:  # noqa: BLE001 - pycolmap raises RuntimeError with COLMAP's message
        raise ReconstructionError(f"pycolmap incremental mapping failed: {e}") from e
    t_map = time.perf_counter() - t
    diag = _match_diagnostics(db_path, cfg.min_num_inliers)
    if not recs:
        raise ReconstructionError(
            "pycolmap could not build any model from the photos: " + _explain(diag, names)
            + "; try more overlapping photos, features='photoreg', a larger max_image_size or exhaustive pairing")
    order = sorted(recs, key=lambda k: recs[k].num_reg_images(), reverse=True)
    rec = recs[order[0]]

    # ---- convert
    stage(4, "converting the model")
    model = _model_from_reconstruction(rec, by_name, db_path, image_dir, groups, cams_db)
    reg = set(model.cameras)
    other = {}
    for k in order[1:]:
        r = recs[k]
        nm_other = sorted(r.images[i].name for i in r.reg_image_ids())
        for nm in nm_other:
            if nm not in reg:
                other[nm] = (f"registered only in a separate model of {len(nm_other)} photos "
                             f"({', '.join(nm_other[:4])}{'...' if len(nm_other) > 4 else ''}) that shares too "
                             "few matches with the main model")
    for nm in names:
        if nm not in reg:
            model.unregistered[nm] = other.get(nm) or _reason(diag, nm, reg)
    model.stats.update(t_extract=t_extract, t_match=t_match, t_map=t_map, t_total=time.perf_counter() - t_start,
                       pairs=len(pairs), models=len(recs), features=cfg.features, pairing=cfg.pairing,
                       max_image_size=cfg.max_image_size, verified_pairs=diag["n_verified"],
                       reused_database=None if reused is None else {"photos": reused[0], "matched_pairs": reused[1]})
    log.info("SfM: %d/%d photos registered, %d points (%.1f s: extract %.1f, match %.1f, map %.1f)",
             len(reg), len(names), model.num_points, model.stats["t_total"], t_extract, t_match, t_map)
    stage(5, "done")
    return model


def _model_from_reconstruction(rec, photos: dict[str, _Photo], db_path: Path, image_dir: Path, groups,
                               cams_db: dict[str, int]) -> SfMModel:
    cameras: dict[str, Camera] = {}
    img_name = {}
    for iid in rec.reg_image_ids():
        img = rec.images[iid]
        ph = photos[img.name]
        c = camera_from_colmap(rec.cameras[img.camera_id], img.name)
        c = _rescale_camera(c, ph.width, ph.height)
        R, t = _pose_from_image(img)
        cameras[img.name] = c.with_pose(R, t)
        img_name[iid] = img.name
    pids = sorted(rec.point3D_ids())
    pts = np.zeros((len(pids), 3))
    cols = np.zeros((len(pids), 3), np.uint8)
    tracks: list[list[tuple[str, np.ndarray]]] = []
    kp_acc: dict[str, tuple[list, list]] = {}
    pts2d_cache = {}
    for i, pid in enumerate(pids):
        p = rec.point3D(pid)
        pts[i] = p.xyz
        cols[i] = p.color
        tr = []
        for el in p.track.elements:
            nm = img_name.get(el.image_id)
            if nm is None:
                continue
            if el.image_id not in pts2d_cache:
                pts2d_cache[el.image_id] = np.array([q.xy for q in rec.images[el.image_id].points2D]).reshape(-1, 2)
            xy = pts2d_cache[el.image_id][el.point2D_idx] - PIXEL_SHIFT
            tr.append((nm, photos[nm].to_full(xy)[0]))
            a = kp_acc.setdefault(nm, ([], []))
            a[0].append(el.point2D_idx)
            a[1].append(i)
        tracks.append(tr)
    model_of_group = {}
    for model_name, _, members, _ in groups:
        for m in members:
            model_of_group[cams_db[m]] = model_name
    intrinsics = {}
    from ._colmap import pycolmap

    with pycolmap.Database.open(db_path) as db:
        for nm, cid in cams_db.items():
            if nm in cameras:
                intrinsics[nm] = cameras[nm].copy(R=np.eye(3), t=np.zeros(3))
            else:
                c = camera_from_colmap(db.read_camera(cid), nm)
                intrinsics[nm] = _rescale_camera(c, photos[nm].width, photos[nm].height)
    # registered photos of the same group share the refined intrinsics
    refined = {}
    for nm, c in cameras.items():
        refined.setdefault(cams_db[nm], c)
    for nm, cid in cams_db.items():
        if nm not in cameras and cid in refined:
            r = refined[cid]
            intrinsics[nm] = _rescale_camera(r.copy(R=np.eye(3), t=np.zeros(3), name=nm), photos[nm].width,
                                             photos[nm].height)
    return SfMModel(cameras=cameras, points3d=pts, colors=cols, tracks=tracks, reconstruction=rec,
                    camera_ids={nm: int(cid) for nm, cid in cams_db.items()}, intrinsics=intrinsics,
                    camera_models={int(cid): rec.cameras[cid].model.name if cid in rec.cameras else
                                   model_of_group.get(cid, "SIMPLE_RADIAL") for cid in set(cams_db.values())},
                    keypoint_points={nm: (np.asarray(a, np.int64), np.asarray(b, np.int64))
                                     for nm, (a, b) in kp_acc.items()},
                    database_path=db_path, image_dir=image_dir,
                    sfm_sizes={nm: (ph.sfm_width, ph.sfm_height) for nm, ph in photos.items()})


def _match_diagnostics(db_path: Path, min_inliers: int) -> dict:
    from ._colmap import pycolmap

    with pycolmap.Database.open(db_path) as db:
        id_name = {im.image_id: im.name for im in db.read_all_images()}
        nkp = {nm: db.num_keypoints_for_image(i) for i, nm in id_name.items()}
        pair_ids, nums = db.read_two_view_geometry_num_inliers()
    inl: dict[str, dict[str, int]] = {nm: {} for nm in id_name.values()}
    n_verified = 0
    for pid, n in zip(pair_ids, nums):
        a, b = pycolmap.pair_id_to_image_pair(pid)
        na, nb = id_name.get(a), id_name.get(b)
        if na is None or nb is None:
            continue
        inl[na][nb] = int(n)
        inl[nb][na] = int(n)
        n_verified += int(n >= min_inliers)
    return {"keypoints": nkp, "inliers": inl, "min": min_inliers, "n_verified": n_verified}


def _reason(diag: dict, name: str, registered: set[str]) -> str:
    nkp = diag["keypoints"].get(name, 0)
    if nkp < 50:
        return f"only {nkp} features found (blurred, over/under-exposed or textureless photo?)"
    partners = diag["inliers"].get(name, {})
    good = {k: v for k, v in partners.items() if v >= diag["min"]}
    if not good:
        best = max(partners.values(), default=0)
        return (f"no verified matches with any other photo ({nkp} features; best pair has {best} inliers, "
                f"need {diag['min']}): no overlap, or too different in viewpoint or lighting")
    reg_good = {k: v for k, v in good.items() if k in registered}
    if not reg_good:
        return (f"matched only photos that are themselves unregistered ({', '.join(sorted(good)[:4])})")
    best = max(reg_good.items(), key=lambda kv: kv[1])
    return (f"verified matches with {len(reg_good)} registered photos (best {best[0]}: {best[1]} inliers) but too few "
            "of them lie on triangulated points for the mapper's resection; see register_remaining")


def _explain(diag: dict, names: list[str]) -> str:
    nk = [diag["keypoints"].get(n, 0) for n in names]
    return (f"{len(names)} photos, {int(np.median(nk)) if nk else 0} features per photo (median), "
            f"{diag['n_verified']} verified pairs (≥ {diag['min']} inliers)")


# ============================================================================== register_remaining
def register_remaining(model: SfMModel, *, known_cameras: dict[str, Camera] | None = None, min_inliers: int = 30,
                       max_error_px: float = 4.0, refine_intrinsics: bool = False,
                       progress: ProgressFn | None = None) -> tuple[SfMModel, dict]:
    """Try the photos SfM could not register, one by one, by resection on the model's points.

    2D–3D correspondences come from each photo's verified matches (in the database) to keypoints
    of registered photos that lie on tracks; the pose is found by robust resection in the frame
    of ``model`` (so a model already transferred to the scan gives scan-frame poses). A photo that
    gets registered joins the tracks of its inlier points. Returns a new model and a report
    ``{name: {"registered": bool, "reason"/"inliers"/"rmse_px": ...}}``.
    """
    from ._colmap import pycolmap

    out = model.copy()
    report: dict[str, dict] = {}
    if not out.unregistered:
        return out, report
    if out.database_path is None or not Path(out.database_path).exists():
        for nm in out.unregistered:
            report[nm] = {"registered": False, "reason": "the SfM database is not available"}
        return out, report
    known = dict(known_cameras or {})
    with pycolmap.Database.open(out.database_path) as db:
        ids = {im.name: im.image_id for im in db.read_all_images()}
        todo = [n for n in sorted(out.unregistered) if n in ids]
        changed = True
        rounds = 0
        while changed and todo:
            changed = False
            rounds += 1
            for nm in list(todo):
                kp = np.asarray(db.read_keypoints(ids[nm]), dtype=np.float64)
                if kp.size == 0:
                    report[nm] = {"registered": False, "reason": "no keypoints in the database"}
                    todo.remove(nm)
                    continue
                sw, sh = out.sfm_sizes.get(nm, (None, None))
                intr = known.get(nm) or out.intrinsics.get(nm)
                if intr is None or sw is None:
                    report[nm] = {"registered": False, "reason": "no intrinsics for this photo"}
                    todo.remove(nm)
                    continue
                ph = _Photo(nm, Path(nm), intr.width, intr.height, sw, sh)
                kp_full = ph.to_full(kp[:, :2] - PIXEL_SHIFT)
                q_idx, p_idx = [], []
                for other, (okp, opt) in out.keypoint_points.items():
                    if other not in out.cameras or other not in ids:
                        continue
                    try:
                        m = np.asarray(db.read_two_view_geometry(ids[nm], ids[other]).inlier_matches)
                    except Exception:  # noqa: BLE001 - no geometry for this pair
                        continue
                    if m.size == 0:
                        continue
                    lut = dict(zip(okp.tolist(), opt.tolist()))
                    for a, b in m:
                        j = lut.get(int(b))
                        if j is not None:
                            q_idx.append(int(a))
                            p_idx.append(j)
                if not q_idx:
                    report[nm] = {"registered": False, "reason": "no verified matches to points of registered photos"}
                    continue
                corr = np.unique(np.stack([q_idx, p_idx], 1), axis=0)
                res = _resect(kp_full[corr[:, 0]], out.points3d[corr[:, 1]], intr, max_error_px,
                              refine_intrinsics=refine_intrinsics and nm not in known)
                if res is None or res[1].sum() < min_inliers:
                    n_in = 0 if res is None else int(res[1].sum())
                    report[nm] = {"registered": False, "correspondences": len(corr), "inliers": n_in,
                                  "reason": f"resection found {n_in} inliers of {len(corr)} 2D–3D correspondences "
                                            f"(need {min_inliers})"}
                    continue
                cam, inl = res
                cam.name = nm
                out.cameras[nm] = cam
                out.intrinsics[nm] = cam.copy(R=np.eye(3), t=np.zeros(3))
                sel = corr[inl]
                # one observation per point: the first keypoint wins
                _, first = np.unique(sel[:, 1], return_index=True)
                sel = sel[np.sort(first)]
                for a, j in sel:
                    out.tracks[j].append((nm, kp_full[a]))
                out.keypoint_points[nm] = (sel[:, 0].astype(np.int64), sel[:, 1].astype(np.int64))
                err = np.linalg.norm(cam.project(out.points3d[sel[:, 1]]) - kp_full[sel[:, 0]], axis=1)
                report[nm] = {"registered": True, "correspondences": len(corr), "inliers": int(inl.sum()),
                              "rmse_px": float(np.sqrt(np.mean(err ** 2))), "round": rounds}
                del out.unregistered[nm]
                todo.remove(nm)
                changed = True
                if progress is not None:
                    progress(len(report), len(model.unregistered), f"registered {nm}")
    return out, report


def _resect(pts2d: np.ndarray, pts3d: np.ndarray, intr: Camera, max_error_px: float, *,
            refine_intrinsics: bool = False) -> tuple[Camera, np.ndarray] | None:
    """Robust absolute pose of a camera with intrinsics ``intr``; returns (Camera, inlier mask) or None.

    Uses :func:`photoreg.resection.resect` where that module is present, else pycolmap's LO-RANSAC P3P
    with non-linear refinement.
    """
    if len(pts2d) < 6:
        return None
    try:
        from . import resection  # noqa: F401

        have_resect = hasattr(resection, "resect")
    except ImportError:
        have_resect = False
    if have_resect:
        try:
            return _resect_photoreg(pts2d, pts3d, intr, max_error_px, refine_intrinsics)
        except (TypeError, AttributeError) as e:  # an API this code does not know: fall back
            log.debug("photoreg.resection.resect could not be used (%s); using pycolmap", e)
    return _resect_pycolmap(pts2d, pts3d, intr, max_error_px, refine_intrinsics)


def _resect_photoreg(pts2d, pts3d, intr, max_error_px, refine_intrinsics):
    from .errors import RegistrationError
    from .resection import ResectionConfig, resect

    cfg = ResectionConfig(threshold_px=float(max_error_px), refine_focal=bool(refine_intrinsics),
                          refine_dist=("k1", "k2") if refine_intrinsics else ())
    try:
        r = resect(pts2d, pts3d, (intr.width, intr.height), camera=intr, config=cfg)
    except RegistrationError as e:
        log.debug("resection failed: %s", e)
        return None
    return r.camera, np.asarray(r.inliers, dtype=bool)


def _resect_pycolmap(pts2d, pts3d, intr, max_error_px, refine_intrinsics):
    from ._colmap import pycolmap

    model = colmap_model_for(intr)
    pc = camera_to_colmap(intr, model)
    est = pycolmap.AbsolutePoseEstimationOptions()
    est.ransac.max_error = float(max_error_px)
    est.ransac.random_seed = 0
    ref = pycolmap.AbsolutePoseRefinementOptions()
    ref.refine_focal_length = bool(refine_intrinsics)
    ref.refine_extra_params = bool(refine_intrinsics and intr.has_distortion)
    # COLMAP pixel convention for the 2D points
    r = pycolmap.estimate_and_refine_absolute_pose(np.asarray(pts2d, np.float64) + PIXEL_SHIFT,
                                                   np.asarray(pts3d, np.float64), pc, est, ref)
    if r is None:
        return None
    T = r["cam_from_world"]
    cam = camera_from_colmap(pc, intr.name) if refine_intrinsics else intr.copy()
    cam = cam.with_pose(np.asarray(T.rotation.matrix()), np.asarray(T.translation))
    inl = np.asarray(r["inlier_mask"], dtype=bool)
    if not math.isfinite(cam.fx):
        return None
    return cam, inl

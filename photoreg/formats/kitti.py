"""KITTI LiDAR ↔ camera data: Velodyne scans (``velodyne/*.bin``) and calibration (``calib/*.txt``).

* ``read_velodyne(path)``: a ``.bin`` file of float32 records ``(x, y, z, reflectance)`` in the
  Velodyne frame (metres, x forward, z up; reflectance in [0, 1]) → :class:`~photoreg.scan.Scan`
  with ``intensity`` = reflectance, ``intensity_range = (0, 1)`` and the sensor at the origin
  (``station`` = identity). The points keep the Velodyne frame as the world frame. Records with
  non-finite coordinates are kept here and dropped (and counted) by :func:`photoreg.formats.load_scans`, as in
  every scan format; the grid is made from the finite ones.
  KITTI stores the points laser by laser, each a sweep of increasing azimuth; with ``grid=True``
  (default) the sweeps (split where the azimuth wraps from +π to −π) become rows ordered by their
  median elevation (row 0 highest) and the azimuth becomes the column
  (``col = ⌊(π − az) / 2π · ncols⌋``, ``ncols`` from the median azimuth step), so the scan is a
  structured (row, column) scan like a terrestrial one: grid-neighbour spacing and footprints,
  and a native grid image.
* ``read_calib(path)``: the object-benchmark calibration text (``P0``–``P3``, ``R0_rect``,
  ``Tr_velo_to_cam``, ...) → the :class:`~photoreg.camera.Camera` of the left colour camera
  (``image_2``) in the Velodyne frame. KITTI projects ``X_velo`` as
  ``P2 · R0_rect · Tr_velo_to_cam · X``; ``P2`` has a non-zero 4th column (the baseline to the
  reference camera 0), so the camera is the RQ decomposition of
  ``P2 @ [[R0_rect · Tr], [0 0 0 1]]`` (:meth:`Camera.from_projection`), which moves the camera
  centre to camera 2's own position. KITTI images are rectified: no distortion. Pixel centres
  follow OpenCV (KITTI's ``P`` matrices use the same convention).
"""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path

import numpy as np

from ..camera import Camera
from ..errors import InputError
from ..scan import Scan

__all__ = ["read_velodyne", "read_calib", "read_calib_matrices"]

log = logging.getLogger(__name__)

#: the usual size of KITTI colour images (it varies slightly between drives)
KITTI_IMAGE_SIZE = (1242, 375)


def read_velodyne(path, grid: bool = True) -> Scan:
    """Read a KITTI Velodyne ``.bin`` scan (float32 x, y, z, reflectance records)."""
    path = Path(path)
    if not path.is_file():
        raise InputError("Velodyne scan not found", path=path)
    size = path.stat().st_size
    if size == 0:
        raise InputError("the Velodyne file is empty", path=path)
    if size % 16:
        raise InputError(f"file size {size} bytes is not a multiple of 16 (float32 x, y, z, reflectance "
                         "records); not a KITTI Velodyne .bin file", path=path)
    data = np.fromfile(path, dtype="<f4").reshape(-1, 4)
    scan = Scan(data[:, :3].astype(np.float64), data[:, 3].copy(), station=np.eye(4), source=str(path),
                name=path.stem, intensity_range=(0.0, 1.0))
    if not grid:
        return scan  # non-finite records are dropped and counted by load_scans, as for every format
    ok = np.isfinite(scan.xyz).all(axis=1)
    g = _sweep_grid(scan.xyz[ok]) if ok.any() else None
    if g is None:
        return scan
    full = np.zeros((len(scan), 2), np.int64)  # a non-finite record (dropped by load_scans) has no cell: (0, 0)
    full[ok] = g[0]
    return dataclasses.replace(scan, grid=full, grid_shape=g[1])


def _sweep_grid(xyz: np.ndarray):
    """(grid (N, 2), shape) from the laser-by-laser sweep order, or None when the order is not that."""
    az = np.arctan2(xyz[:, 1], xyz[:, 0])
    el = np.arctan2(xyz[:, 2], np.hypot(xyz[:, 0], xyz[:, 1]))
    starts = np.concatenate([[0], np.flatnonzero(np.diff(az) < -np.pi) + 1, [len(xyz)]])
    n_seg = len(starts) - 1
    if not 2 <= n_seg <= 256:
        return None
    seg = np.repeat(np.arange(n_seg), np.diff(starts))
    med = np.array([np.median(el[a:b]) for a, b in zip(starts[:-1], starts[1:])])
    row_of_seg = np.empty(n_seg, np.int64)
    row_of_seg[np.argsort(-med, kind="stable")] = np.arange(n_seg)
    steps = np.abs(np.diff(az))
    steps = steps[(steps > 0) & (steps < 0.05)]
    if not len(steps):
        return None
    ncols = int(np.clip(round(2 * np.pi / float(np.median(steps))), 16, 1 << 16))
    col = np.floor((np.pi - az) / (2 * np.pi) * ncols).astype(np.int64) % ncols
    return np.stack([row_of_seg[seg], col], axis=1), (n_seg, ncols)


def read_calib_matrices(path) -> dict[str, np.ndarray]:
    """All ``KEY: v1 v2 ...`` rows of a KITTI calibration file as float64 arrays (3×4 / 3×3 shaped)."""
    path = Path(path)
    if not path.is_file():
        raise InputError("KITTI calibration file not found", path=path)
    out: dict[str, np.ndarray] = {}
    for ln, line in enumerate(path.read_text(encoding="utf-8", errors="replace").splitlines(), 1):
        line = line.strip()
        if not line:
            continue
        if ":" not in line:
            raise InputError(f"line {ln}: expected 'KEY: values', got {line[:60]!r}", path=path)
        key, vals = line.split(":", 1)
        try:
            v = np.array([float(x) for x in vals.split()], dtype=np.float64)
        except ValueError:
            raise InputError(f"line {ln}: non-numeric values for {key.strip()!r}", path=path,
                             field=key.strip()) from None
        if v.size == 12:
            v = v.reshape(3, 4)
        elif v.size == 9:
            v = v.reshape(3, 3)
        out[key.strip()] = v
    return out


def read_calib(path, image_size=None, *, camera: str = "P2", name: str = "") -> Camera:
    """The camera ``camera`` (default the colour camera ``P2``) in the Velodyne frame.

    ``image_size`` (width, height): when omitted, the size of the matching ``image_2/<stem>.png``
    next to the ``calib`` folder is used if that file exists, else the usual 1242×375.
    """
    path = Path(path)
    m = read_calib_matrices(path)
    for key in (camera, "R0_rect", "Tr_velo_to_cam"):
        if key not in m:
            alt = {"R0_rect": "R_rect", "Tr_velo_to_cam": "Tr_velo_cam"}.get(key)
            if alt and alt in m:
                m[key] = m[alt]
                continue
            raise InputError(f"calibration lacks {key!r} (has {sorted(m)})", path=path, field=key)
    P = np.asarray(m[camera])
    R0 = np.asarray(m["R0_rect"])
    Tr = np.asarray(m["Tr_velo_to_cam"])
    if P.shape != (3, 4) or R0.shape != (3, 3) or Tr.shape != (3, 4):
        raise InputError(f"unexpected matrix shapes: {camera} {P.shape} (3×4), R0_rect {R0.shape} (3×3), "
                         f"Tr_velo_to_cam {Tr.shape} (3×4)", path=path)
    T = np.eye(4)
    T[:3, :3] = R0 @ Tr[:, :3]
    T[:3, 3] = R0 @ Tr[:, 3]
    if image_size is None:
        image_size = _image_size_near(path) or KITTI_IMAGE_SIZE
    w, h = (int(x) for x in image_size)
    return Camera.from_projection(P @ T, w, h, name=name or path.stem)


def _image_size_near(calib_path: Path):
    """The size of the frame's ``image_2`` photo, or None (with a warning: the usual size is used) when there is
    none or it cannot be read."""
    from .cameras import image_size

    img = calib_path.parent.parent / "image_2" / (calib_path.stem + ".png")
    w, h = KITTI_IMAGE_SIZE
    if not img.is_file():
        log.warning("%s: no %s to take the image size from; assuming KITTI's usual %d×%d (give the image size to "
                    "be sure)", calib_path, img, w, h)
        return None
    try:
        return image_size(img)
    except InputError as e:
        log.warning("%s; assuming KITTI's usual image size %d×%d for %s", e, w, h, calib_path)
        return None

"""Scan model: a laser scan as points with intensity, optional colour, normals and grid.

* ``xyz`` is float64 (N, 3) in metres, in the scan's (possibly georeferenced) world frame.
  Large coordinates are kept in float64; :meth:`Scan.local_offset` gives a rounded origin to
  subtract before any float32 work (rendering, Open3D).
* ``intensity`` is kept as read (float32 values of the file's own scale, e.g. uint16 LAS
  intensity or 0..1 E57 reflectance); ``intensity_range`` records the file's declared limits
  when it has them. Normalization happens only for rendering and matching.
* ``rgb`` is uint8 (N, 3); ``normals`` float32 (N, 3).
* ``grid`` is int32 (N, 2) of (row, column) for structured scans (E57 row/column index, PTX
  order), with ``grid_shape = (rows, columns)``.
* ``station`` is the scanner pose as a 4×4 scanner→world transform (the scanner's own frame:
  origin at the instrument centre). Points are always stored in the world frame.
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass, field

import numpy as np

from .errors import InputError

__all__ = ["Scan", "ScanImage"]

log = logging.getLogger(__name__)


@dataclass
class ScanImage:
    """An image embedded in a scan file (E57 ``images2D``): station panorama or pinhole image.

    ``kind`` is ``"pinhole"``, ``"spherical"``, ``"cylindrical"`` or ``"visual"`` (a visual
    reference without a projection model). ``pose`` is the sensor→world 4×4 transform when the
    file gives one. ``intrinsics`` holds the model's fields as the file names them (for a
    pinhole: focalLength, pixelWidth, pixelHeight, principalPointX/Y, imageWidth/Height,
    and distortion where given). ``load()`` returns the decoded image (uint8, BGR or grey).
    """

    name: str
    kind: str
    width: int
    height: int
    pose: np.ndarray | None = None
    intrinsics: dict = field(default_factory=dict)
    guid: str = ""
    _loader: object = None

    def load(self) -> np.ndarray:
        if self._loader is None:
            raise InputError(f"image {self.name!r} has no data", field="images2D")
        return self._loader()

    def camera(self):
        """A :class:`~photoreg.camera.Camera` for pinhole images (in the scan's world frame)."""
        from .camera import Camera

        if self.kind != "pinhole":
            raise InputError(f"image {self.name!r} is {self.kind}, not a pinhole image", field="images2D")
        it = self.intrinsics
        cv = it.get("distortion") or {}
        f = float(it.get("focalLength", 0) or 0)
        pw, ph = float(it.get("pixelWidth", 0) or 0), float(it.get("pixelHeight", 0) or 0)
        if f > 0 and pw > 0 and ph > 0:
            fx, fy = f / pw, f / ph
            cx, cy = float(it.get("principalPointX", 0)), float(it.get("principalPointY", 0))
        elif float(cv.get("CV_FX", 0) or 0) > 0 and float(cv.get("CV_FY", 0) or 0) > 0:
            fx, fy, cx, cy = (float(cv[k]) for k in ("CV_FX", "CV_FY", "CV_CX", "CV_CY"))
        else:
            raise InputError(f"pinhole image {self.name!r} has no usable focal length (focalLength={f}, "
                             f"pixelWidth={pw}, pixelHeight={ph}, no CV_FX/CV_FY)", field="images2D.focalLength")
        dist = np.zeros(5)
        for i, k in enumerate(("k1", "k2", "p1", "p2", "k3")):
            if k in it:
                dist[i] = float(it[k])
        R = np.eye(3)
        t = np.zeros(3)
        if self.pose is not None:
            R = self.pose[:3, :3].T
            t = -R @ self.pose[:3, 3]
        return Camera(self.width, self.height, fx, fy, cx, cy, dist, R, t, name=self.name)


@dataclass
class Scan:
    xyz: np.ndarray
    intensity: np.ndarray | None = None
    rgb: np.ndarray | None = None
    normals: np.ndarray | None = None
    grid: np.ndarray | None = None
    grid_shape: tuple[int, int] | None = None
    station: np.ndarray | None = None
    source: str = ""
    name: str = ""
    intensity_range: tuple[float, float] | None = None
    images: list[ScanImage] = field(default_factory=list)
    #: every station pose (4×4 scanner→world) of a merged scan; a single scan's is ``[station]``
    stations: list = field(default_factory=list)

    def __post_init__(self):
        xyz = np.asarray(self.xyz, dtype=np.float64)
        if xyz.ndim != 2 or xyz.shape[1] != 3:
            raise InputError(f"scan points must be (N, 3), got shape {xyz.shape}", path=self.source or None,
                             field="xyz")
        self.xyz = np.ascontiguousarray(xyz)
        n = len(self.xyz)
        if self.intensity is not None:
            self.intensity = np.asarray(self.intensity, dtype=np.float32).reshape(-1)
            self._check_len("intensity", self.intensity, n)
        if self.rgb is not None:
            rgb = np.asarray(self.rgb)
            if rgb.dtype != np.uint8:
                rgb = _to_uint8_colour(rgb)
            self.rgb = rgb.reshape(-1, 3)
            self._check_len("rgb", self.rgb, n)
        if self.normals is not None:
            self.normals = np.asarray(self.normals, dtype=np.float32).reshape(-1, 3)
            self._check_len("normals", self.normals, n)
        if self.grid is not None:
            self.grid = np.asarray(self.grid, dtype=np.int32).reshape(-1, 2)
            self._check_len("grid", self.grid, n)
            if self.grid_shape is None and n:
                self.grid_shape = (int(self.grid[:, 0].max()) + 1, int(self.grid[:, 1].max()) + 1)
        if self.station is not None:
            self.station = np.asarray(self.station, dtype=np.float64).reshape(4, 4)
        self.stations = [np.asarray(t, dtype=np.float64).reshape(4, 4) for t in self.stations]
        if self.station is not None and len(self.stations) <= 1:  # one station: ``station`` is authoritative
            self.stations = [self.station]

    def _check_len(self, name, arr, n):
        if len(arr) != n:
            raise InputError(f"{name} has {len(arr)} entries for {n} points", path=self.source or None,
                             field=name)

    def __len__(self) -> int:
        return len(self.xyz)

    @property
    def has_intensity(self) -> bool:
        return self.intensity is not None

    @property
    def has_colour(self) -> bool:
        return self.rgb is not None

    @property
    def station_position(self) -> np.ndarray | None:
        return None if self.station is None else self.station[:3, 3].copy()

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        if not len(self):
            return np.zeros(3), np.zeros(3)
        return self.xyz.min(axis=0), self.xyz.max(axis=0)

    def local_offset(self, step: float = 1000.0) -> np.ndarray:
        """A rounded origin near the points (multiple of ``step`` metres) for float32 work."""
        if not len(self):
            return np.zeros(3)
        c = np.median(self.xyz[:: max(1, len(self) // 10000)], axis=0)
        return np.round(c / step) * step

    def subset(self, index) -> Scan:
        """The scan restricted to a boolean mask or index array (grid and images kept)."""
        idx = np.asarray(index)
        def take(a):
            return None if a is None else a[idx]
        return dataclasses.replace(self, xyz=self.xyz[idx], intensity=take(self.intensity), rgb=take(self.rgb),
                                   normals=take(self.normals), grid=take(self.grid))

    def finite(self) -> Scan:
        """Drop points with non-finite coordinates, with a warning that counts them.

        Every scan reader goes through this (:func:`photoreg.formats.load_scans`), so NaN or infinite
        coordinates are treated alike in every format: dropped and counted, never kept (they would make the
        bounds and everything after them NaN)."""
        ok = np.isfinite(self.xyz).all(axis=1)
        if ok.all():
            return self
        log.warning("%s: dropping %d of %d point(s) with non-finite (NaN or infinite) coordinates",
                    self.source or self.name or "scan", int((~ok).sum()), len(ok))
        return self.subset(ok)

    @staticmethod
    def concatenate(scans: list[Scan], name: str = "") -> Scan:
        """Merge scans (e.g. all stations of a file). Grid and station are dropped unless single; every
        station pose stays in ``stations`` (the seed search's viewpoints)."""
        if len(scans) == 1:
            return scans[0]
        if not scans:
            raise InputError("no scans to merge", field="scans")
        def cat(attr):
            vals = [getattr(s, attr) for s in scans]
            if any(v is None for v in vals):
                return None
            return np.concatenate(vals)
        return Scan(np.concatenate([s.xyz for s in scans]), cat("intensity"), cat("rgb"), cat("normals"),
                    source=scans[0].source, name=name or scans[0].name,
                    images=[im for s in scans for im in s.images], stations=[t for s in scans for t in s.stations])

    def summary(self) -> dict:
        lo, hi = self.bounds()
        d = {"name": self.name, "source": self.source, "points": len(self),
             "bounds_min": lo.tolist(), "bounds_max": hi.tolist(),
             "intensity": None, "colour": self.has_colour, "normals": self.normals is not None,
             "grid": list(self.grid_shape) if self.grid_shape else None,
             "station": None if self.station is None else self.station[:3, 3].tolist(),
             "stations": len(self.stations),
             "images": [f"{im.name} ({im.kind} {im.width}×{im.height})" for im in self.images]}
        if self.intensity is not None and len(self):
            d["intensity"] = [float(np.nanmin(self.intensity)), float(np.nanmax(self.intensity))]
        return d


def _to_uint8_colour(rgb) -> np.ndarray:
    rgb = np.asarray(rgb)
    if np.issubdtype(rgb.dtype, np.floating):
        mx = float(np.nanmax(rgb)) if rgb.size else 1.0
        scale = 255.0 if mx <= 1.0 + 1e-6 else (255.0 / 65535.0 if mx > 255 else 1.0)
        return np.clip(np.round(rgb * scale), 0, 255).astype(np.uint8)
    mx = int(rgb.max()) if rgb.size else 0
    if mx > 255:
        return (rgb.astype(np.uint32) >> 8).astype(np.uint8)
    return rgb.astype(np.uint8)

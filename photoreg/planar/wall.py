"""Near-planar wall: wall frame, orthographic intensity image, control points, Delaunay
parameterization, check points and the textured wall.

The seed method (laser echo intensity based texture mapping, section 3.2): for a nearly planar
wall DLT is degenerate, so the photos are merged into a mosaic (:mod:`photoreg.planar.mosaic`),
the mosaic is matched against the scan's intensity image and the matched *control points* drive
a 2D Delaunay parameterization: three points picked on the mesh define a reference plane nearly
parallel to the wall, the wall is mapped through the triangulation of the control points
(incremental Delaunay) and every vertex's UV is interpolated in its control triangle; the user
adds control points by hand where the automatic ones are sparse (boundaries).

* :class:`WallFrame` — the reference plane: origin, right/up axes in the plane and the normal
  towards the viewer (``axes`` rows, right-handed: right × up = normal). From three picked
  points (:meth:`WallFrame.from_points`) or a robust plane fit (:func:`fit_wall_plane`: RANSAC,
  then least squares over the inliers). Plane coordinates ``(s, t)`` in metres, ``h`` the
  height above the plane (towards the viewer).
* :func:`render_ortho` — an orthographic intensity image of the wall on that plane, with its
  pixel→plane map (exactly linear) and pixel→3D map. photoreg's renderer has no orthographic
  camera, so this is its own z-buffer: the scan points are binned on a coarse grid in plane
  coordinates, points more than ``occlusion_tolerance`` below the highest point of their cell
  (hidden behind a nearer surface) are dropped, and the survivors are splatted bilinearly onto
  the pixel grid (each point's value spread over the four pixel centres around it, normalized by
  the summed weights: an unbiased tent-kernel resampling with no blocky nearest-point splats);
  holes up to ``max_edge_factor`` × the point spacing are filled (push–pull), larger ones stay
  empty. The pixel→3D map is the mesh surface under the pixel (ray cast along −normal)
  when a mesh is given, else the interpolated scan height.
* Control points (:class:`ControlPoints`): automatic ones from matching the mosaic with the
  ortho image (:func:`auto_control_points`: pyramid SIFT + NCC/LSM seeds, then guided NCC + LSM on
  a dense set of corners predicted through the seeds' own Delaunay map, on *high-passed* images —
  the low-frequency radiometric differences between laser intensity and photo, e.g. moisture that
  darkens the near infrared, otherwise bias every NCC peak) and manual ones
  (:func:`read_control_points`: CSV or JSON, a mesh point or vertex id ↔ a mosaic pixel).
  :func:`merge_control_points` validates them (fewer than 3, collinear, duplicated, outside the
  mosaic or off the wall are :class:`~photoreg.errors.InputError`), removes automatic points
  next to manual ones and rejects outliers: a RANSAC homography plane→mosaic as the gross-error
  check, then a local check (each point against an affine map fitted to its neighbours).
  Beyond the seed: :func:`smooth_control_points` replaces each automatic point's mosaic position
  by a robust local quadratic fit over its ``k`` neighbours (Delaunay interpolation passes exactly
  through its nodes, so their matching noise would reach the UVs unreduced; manual points are kept
  as given). Measured on the synthetic wall (3.8 mm scan): 0.18 → 0.10 px median, 1.46 → 0.76 px max
  against the truth.
* :class:`WallMap` — the parameterization: SciPy/Qhull Delaunay of the control points in plane
  coordinates in incremental mode (:meth:`WallMap.add_points` inserts more points, e.g. manual
  ones, into the existing triangulation; Qhull inserts points one at a time — a Bowyer–Watson
  style insertion rather than the Lawson flips of the seed, with the same Delaunay result; where
  the incremental mode cannot start — fewer than 4 points, or a cocircular first simplex, as a
  user's grid of clicks is — the points are triangulated in one batch instead),
  barycentric interpolation of mosaic coordinates. Outside the hull: the affine map of the nearest
  well-shaped (not sparse) triangle (``outside="affine"``; the hull's own triangles are often
  slivers) or a global homography (``"homography"``); those vertices are
  flagged, and so are vertices in *sparse* triangles (an edge longer than ``sparse_factor`` × the
  control points' median spacing: interpolated across a gap, where manual points are wanted).
  Queries are sorted in raster order before ``find_simplex`` (200× faster).
* :func:`check_points` — held-out control points (designated ones, or leave-one-out over all,
  O(n): deleting a point from a Delaunay triangulation only re-triangulates its star, which is
  the Delaunay triangulation of its link vertices) report their error in mosaic pixels and in mm
  on the wall (through the local affine map of the triangle they fall in).
* :func:`texture_wall` — the wall mesh with per-vertex UVs into the mosaic (one texture page, or
  tiles of at most ``max_page`` px with overlap), exported by the texturing backend
  (:func:`photoreg.texture.export_obj` / :func:`~photoreg.texture.export_glb`).
* :func:`process_wall` runs everything and returns a :class:`WallResult` with a report.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import cv2
import numpy as np

from ..errors import InputError, RegistrationError
from ..mesh import Mesh
from ..scan import Scan
from .mosaic import Mosaic, MosaicConfig, apply_homography, build_mosaic, fill_invalid

__all__ = ["WallFrame", "fit_wall_plane", "OrthoImage", "render_ortho", "ControlPoints", "auto_control_points",
           "smooth_control_points", "highpass", "ManualPoint",
           "read_control_points", "resolve_control_points", "merge_control_points", "validate_control_points",
           "WallMap", "check_points", "vertex_uvs", "texture_wall", "WallConfig", "WallResult", "process_wall",
           "draw_control_points", "parse_plane_points"]

log = logging.getLogger(__name__)


# ============================================================================ the reference plane
@dataclass
class WallFrame:
    """Reference plane: ``X = origin + s·right + t·up + h·normal`` (rows of ``axes``: right, up, normal)."""

    origin: np.ndarray
    axes: np.ndarray
    source: str = "fit"
    stats: dict = field(default_factory=dict)

    def __post_init__(self):
        self.origin = np.asarray(self.origin, np.float64).reshape(3)
        self.axes = np.asarray(self.axes, np.float64).reshape(3, 3)

    @property
    def normal(self) -> np.ndarray:
        return self.axes[2]

    def to_plane(self, X) -> np.ndarray:
        """World points (N, 3) → (N, 3) plane coordinates (s, t, h)."""
        return (np.asarray(X, np.float64).reshape(-1, 3) - self.origin) @ self.axes.T

    def to_world(self, sth) -> np.ndarray:
        """Plane coordinates (N, 2) or (N, 3) → world points (N, 3)."""
        p = np.asarray(sth, np.float64)
        p = p.reshape(-1, p.shape[-1])
        if p.shape[1] == 2:
            p = np.hstack([p, np.zeros((len(p), 1))])
        return self.origin + p @ self.axes

    def to_dict(self) -> dict:
        return {"origin": self.origin.tolist(), "right": self.axes[0].tolist(), "up": self.axes[1].tolist(),
                "normal": self.axes[2].tolist(), "source": self.source, **self.stats}

    @classmethod
    def from_normal(cls, origin, normal, *, toward=None, up=(0.0, 0.0, 1.0), points=None, source="fit",
                    stats=None) -> WallFrame:
        """Frame with the given normal (flipped to face ``toward``); right = up × normal (viewer's right)."""
        n = np.asarray(normal, np.float64)
        n = n / np.linalg.norm(n)
        o = np.asarray(origin, np.float64)
        if toward is not None and np.dot(np.asarray(toward, np.float64) - o, n) < 0:
            n = -n
        u = np.asarray(up, np.float64)
        r = np.cross(u, n)
        if np.linalg.norm(r) < 0.2:  # a floor or ceiling: the points' major axis is "right"
            if points is not None and len(points) >= 3:
                P = np.asarray(points, np.float64) - o
                P = P - np.outer(P @ n, n)
                r = np.linalg.svd(P - P.mean(0), full_matrices=False)[2][0]
            else:
                r = np.cross([0.0, 1.0, 0.0] if abs(n[1]) < 0.9 else [1.0, 0.0, 0.0], n)
        r = r / np.linalg.norm(r)
        up_ = np.cross(n, r)
        return cls(o, np.stack([r, up_, n]), source, dict(stats or {}))

    @classmethod
    def from_points(cls, p1, p2, p3, *, toward=None, up=(0.0, 0.0, 1.0)) -> WallFrame:
        """The plane through three picked points (the seed's manual reference plane)."""
        P = np.asarray([p1, p2, p3], np.float64).reshape(3, 3)
        n = np.cross(P[1] - P[0], P[2] - P[0])
        span = max(np.linalg.norm(P[1] - P[0]), np.linalg.norm(P[2] - P[0]), np.linalg.norm(P[2] - P[1]))
        if span <= 0 or np.linalg.norm(n) < 1e-3 * span * span:
            raise InputError("the three plane points are collinear (or coincide); pick three points spread over "
                             "the wall", field="plane_points")
        return cls.from_normal(P.mean(0), n, toward=toward, up=up, points=P, source="three points")


def fit_wall_plane(points, *, toward=None, threshold: float = 0.05, up=(0.0, 0.0, 1.0), max_points: int = 50000,
                   iterations: int = 500, seed: int = 0) -> WallFrame:
    """Robust plane of the wall's points (mesh vertices or scan): RANSAC, then least squares.

    ``toward`` (a point on the viewer's side, e.g. the scanner station) orients the normal.
    ``threshold`` (m) is the RANSAC inlier distance; the final fit uses points within 2×threshold.
    """
    P = np.asarray(points, np.float64).reshape(-1, 3)
    P = P[np.isfinite(P).all(1)]
    if len(P) < 3:
        raise InputError(f"need at least 3 points to fit the wall plane, got {len(P)}", field="points")
    rng = np.random.default_rng(seed)
    S = P[rng.choice(len(P), max_points, replace=False)] if len(P) > max_points else P
    c0 = S.mean(0)
    best, best_n, best_o = -1, None, None
    for _ in range(iterations):
        a, b, c = S[rng.choice(len(S), 3, replace=False)]
        n = np.cross(b - a, c - a)
        ln = np.linalg.norm(n)
        if ln < 1e-12:
            continue
        n /= ln
        cnt = int((np.abs((S - a) @ n) < threshold).sum())
        if cnt > best:
            best, best_n, best_o = cnt, n, a
    if best_n is None:
        raise InputError("the wall's points are collinear: no plane fits them", field="points")
    n, o = best_n, best_o
    for _ in range(3):
        inl = S[np.abs((S - o) @ n) < 2 * threshold]
        if len(inl) < 3:
            break
        o = inl.mean(0)
        n = np.linalg.svd(inl - o, full_matrices=False)[2][2]
    d = (S - o) @ n
    inl = np.abs(d) < 2 * threshold
    stats = {"inlier_fraction": float(inl.mean()), "rms_m": float(np.sqrt(np.mean(d[inl] ** 2))),
             "max_abs_m": float(np.abs(d[inl]).max()), "points": int(len(P))}
    if inl.mean() < 0.5:
        log.warning("only %.0f %% of the points lie within %.3f m of the wall plane: is this a near-planar wall?",
                    100 * inl.mean(), 2 * threshold)
    if toward is None:
        toward = c0 + n  # arbitrary side
        log.warning("no viewer position (scanner station) to orient the wall normal: the side is arbitrary")
    return WallFrame.from_normal(o, n, toward=toward, up=up, points=S[inl], source="robust fit", stats=stats)


# ============================================================================ orthographic image
@dataclass(eq=False)
class OrthoImage:
    """Orthographic intensity image of the wall on its plane.

    Pixel ``(x, y)`` (OpenCV centres) is plane point ``s = s0 + x·pixel_size``,
    ``t = t0 − y·pixel_size`` (image up = wall up). ``image`` float32 [0, 1] (0 where empty),
    ``mask`` valid pixels, ``height`` (H, W) the scan's height above the plane (NaN where empty).
    """

    frame: WallFrame
    pixel_size: float
    s0: float
    t0: float
    image: np.ndarray
    mask: np.ndarray
    height: np.ndarray
    stats: dict = field(default_factory=dict)
    _scene: object = field(default=None, repr=False)
    _offset: np.ndarray | None = field(default=None, repr=False)

    @property
    def shape(self) -> tuple[int, int]:
        return self.mask.shape

    @property
    def image_u8(self) -> np.ndarray:
        return np.clip(self.image * 255.0 + 0.5, 0, 255).astype(np.uint8)

    def pixel_to_plane(self, xy) -> np.ndarray:
        xy = np.asarray(xy, np.float64).reshape(-1, 2)
        return np.stack([self.s0 + xy[:, 0] * self.pixel_size, self.t0 - xy[:, 1] * self.pixel_size], 1)

    def plane_to_pixel(self, st) -> np.ndarray:
        st = np.asarray(st, np.float64).reshape(-1, 2)
        return np.stack([(st[:, 0] - self.s0) / self.pixel_size, (self.t0 - st[:, 1]) / self.pixel_size], 1)

    def surface_points(self, xy) -> np.ndarray:
        """(N, 3) world points of the wall under ortho pixels ``xy`` (mesh if given, else scan height)."""
        st = self.pixel_to_plane(xy)
        if self._scene is not None:
            return _cast_to_mesh(self._scene, self._offset, self.frame, st, self.stats.get("h_max", 1.0) + 0.5)
        h = _bilinear_nan(self.height, np.asarray(xy, np.float64).reshape(-1, 2))
        return self.frame.to_world(np.hstack([st, h[:, None]]))


def _bilinear_nan(img: np.ndarray, xy: np.ndarray) -> np.ndarray:
    H, W = img.shape
    x = np.clip(xy[:, 0], 0, W - 1)
    y = np.clip(xy[:, 1], 0, H - 1)
    x0 = np.clip(np.floor(x).astype(int), 0, W - 2) if W > 1 else np.zeros(len(x), int)
    y0 = np.clip(np.floor(y).astype(int), 0, H - 2) if H > 1 else np.zeros(len(y), int)
    fx, fy = x - x0, y - y0
    x1, y1 = np.minimum(x0 + 1, W - 1), np.minimum(y0 + 1, H - 1)
    v = (img[y0, x0] * (1 - fx) * (1 - fy) + img[y0, x1] * fx * (1 - fy) + img[y1, x0] * (1 - fx) * fy
         + img[y1, x1] * fx * fy)
    near = img[np.round(y).astype(int), np.round(x).astype(int)]
    return np.where(np.isfinite(v), v, near)


def _mesh_scene(mesh: Mesh):
    off = np.round(mesh.vertices.mean(0), 0) if mesh.n_vertices else np.zeros(3)
    return mesh.raycasting_scene(off), off


def _cast_to_mesh(scene, offset, frame: WallFrame, st: np.ndarray, h0: float) -> np.ndarray:
    """Mesh points under plane points ``st`` (rays from height ``h0`` along −normal); NaN on a miss."""
    import open3d as o3d

    o = frame.to_world(np.hstack([st, np.full((len(st), 1), h0)])) - offset
    d = np.broadcast_to(-frame.normal, o.shape)
    rays = np.hstack([o, d]).astype(np.float32)
    ans = scene.cast_rays(o3d.core.Tensor(rays))
    th = ans["t_hit"].numpy().astype(np.float64)
    out = o + d * th[:, None] + offset
    out[~np.isfinite(th)] = np.nan
    return out


def _spacing(st: np.ndarray, rng, k: int = 5000) -> float:
    from scipy.spatial import cKDTree

    tree = cKDTree(st)
    q = st[rng.choice(len(st), min(k, len(st)), replace=False)]
    d, _ = tree.query(q, k=2)
    return float(np.median(d[:, 1]))


def render_ortho(scan: Scan, frame: WallFrame, *, pixel_size: float | None = None, bounds=None,
                 mesh: Mesh | None = None, attribute: str = "intensity", normalize: str = "percentile",
                 occlusion_tolerance: float = 0.05, max_edge_factor: float = 4.0, max_pixels: float = 6.0e7,
                 seed: int = 0) -> OrthoImage:
    """Orthographic intensity image of the scan on the wall plane (see the module docstring).

    ``bounds`` ``(s_min, t_min, s_max, t_max)`` in plane metres (default: the mesh's extent, else
    the scan's); ``pixel_size`` (m) defaults to the median point spacing of the scan on the wall.
    """
    from ..render import normalize_intensity

    t_start = time.perf_counter()
    if scan is None or len(scan) == 0:
        raise InputError("the scan has no points", field="scan")
    vals = getattr(scan, attribute, None) if attribute != "intensity" else scan.intensity
    if vals is None:
        raise InputError(f"the scan has no {attribute!r}; an intensity (or reflectance) scan is needed for the "
                         "control points", field="attribute")
    vals = np.asarray(vals, np.float64)
    if vals.ndim == 2:  # colour → luminance
        vals = vals[:, :3] @ np.array([0.299, 0.587, 0.114])
    sth = frame.to_plane(scan.xyz)
    ok = np.isfinite(sth).all(1) & np.isfinite(vals)
    if bounds is None:
        src = frame.to_plane(mesh.vertices) if mesh is not None and mesh.n_vertices else sth[ok]
        lo, hi = src[:, :2].min(0), src[:, :2].max(0)
        bounds = (lo[0], lo[1], hi[0], hi[1])
    s_lo, t_lo, s_hi, t_hi = map(float, bounds)
    if not (s_hi > s_lo and t_hi > t_lo):
        raise InputError(f"empty ortho bounds {bounds}", field="bounds")
    ok &= (sth[:, 0] >= s_lo) & (sth[:, 0] <= s_hi) & (sth[:, 1] >= t_lo) & (sth[:, 1] <= t_hi)
    if ok.sum() < 3:
        raise InputError("no scan points fall on the wall's extent in the plane (is the scan of this wall?)",
                         field="scan")
    sth, vals = sth[ok], vals[ok]
    rng = np.random.default_rng(seed)
    spacing = _spacing(sth[:, :2], rng)
    ps = float(pixel_size) if pixel_size else spacing
    if not ps > 0:
        raise InputError(f"pixel_size must be > 0, got {pixel_size}", field="pixel_size")
    while (s_hi - s_lo) * (t_hi - t_lo) / ps ** 2 > max_pixels:
        ps *= 1.25
    # occlusion: keep the points near the highest (nearest to the viewer) in each coarse cell
    cell = max(4 * ps, 3 * spacing)
    ci = np.floor((sth[:, 0] - s_lo) / cell).astype(np.int64)
    cj = np.floor((t_hi - sth[:, 1]) / cell).astype(np.int64)
    key = cj * (ci.max() + 1) + ci
    hmax = np.full(int(key.max()) + 1, -np.inf)
    np.maximum.at(hmax, key, sth[:, 2])
    vis = sth[:, 2] >= hmax[key] - occlusion_tolerance
    sth, vals = sth[vis], vals[vis]
    W = int(math.floor((s_hi - s_lo) / ps)) + 1
    H = int(math.floor((t_hi - t_lo) / ps)) + 1
    # bilinear splatting: every point spreads its value over the 4 pixel centres around it (a tent
    # kernel one pixel wide), normalized by the accumulated weight; then small holes are filled
    fx = (sth[:, 0] - s_lo) / ps
    fy = (t_hi - sth[:, 1]) / ps
    x0 = np.floor(fx).astype(np.int64)
    y0 = np.floor(fy).astype(np.int64)
    ax, ay = fx - x0, fy - y0
    acc_w = np.zeros((H + 1) * (W + 1))
    acc_v = np.zeros_like(acc_w)
    acc_h = np.zeros_like(acc_w)
    for dx, dy, w in ((0, 0, (1 - ax) * (1 - ay)), (1, 0, ax * (1 - ay)), (0, 1, (1 - ax) * ay), (1, 1, ax * ay)):
        idx = (y0 + dy) * (W + 1) + (x0 + dx)
        acc_w += np.bincount(idx, w, minlength=acc_w.size)
        acc_v += np.bincount(idx, w * vals, minlength=acc_w.size)
        acc_h += np.bincount(idx, w * sth[:, 2], minlength=acc_w.size)
    acc_w = acc_w.reshape(H + 1, W + 1)[:H, :W]
    acc_v = acc_v.reshape(H + 1, W + 1)[:H, :W]
    acc_h = acc_h.reshape(H + 1, W + 1)[:H, :W]
    covered = acc_w > 1e-3
    with np.errstate(invalid="ignore", divide="ignore"):
        img = np.where(covered, acc_v / acc_w, 0.0).astype(np.float32)
        hgt = np.where(covered, acc_h / acc_w, np.nan)
    # holes up to ~max_edge_factor × spacing across are filled (push–pull); larger empty areas stay empty
    r = max(1, int(math.ceil(0.5 * max_edge_factor * spacing / ps)))
    ker = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
    mask = cv2.morphologyEx(covered.astype(np.uint8), cv2.MORPH_CLOSE, ker) > 0
    fill = mask & ~covered
    if fill.any():
        img = np.where(fill, fill_invalid(img, covered), img).astype(np.float32)
        hgt = np.where(fill, fill_invalid(np.nan_to_num(hgt), covered), hgt)
    image = normalize_intensity(img, normalize, mask)
    image[~mask] = 0
    scene, off = (None, None)
    if mesh is not None:
        scene, off = _mesh_scene(mesh)
    stats = {"size": [W, H], "pixel_size_m": ps, "point_spacing_m": spacing, "points_used": int(len(sth)),
             "points_hidden": int((~vis).sum()), "coverage": float(mask.mean()),
             "h_max": float(np.nanmax(hgt)) if mask.any() else 1.0, "bounds": [s_lo, t_lo, s_hi, t_hi],
             "seconds": round(time.perf_counter() - t_start, 3)}
    log.info("ortho image %d×%d px at %.1f mm (scan spacing %.1f mm), coverage %.2f", W, H, ps * 1e3, spacing * 1e3,
             stats["coverage"])
    return OrthoImage(frame, ps, s_lo, t_hi, image, mask, hgt.reshape(H, W), stats, scene, off)


# ============================================================================ control points
_SOURCES = ("auto", "manual")


@dataclass
class ControlPoints:
    """Correspondences wall ↔ mosaic: plane (N, 2) metres, mosaic (N, 2) px, xyz (N, 3) world.

    ``source`` (N,) "auto" | "manual"; ``check`` (N,) held out as check points; ``score`` NCC (NaN for
    manual ones); ``names`` (N,).
    """

    plane: np.ndarray
    mosaic: np.ndarray
    xyz: np.ndarray
    source: np.ndarray
    check: np.ndarray
    score: np.ndarray
    names: list

    def __post_init__(self):
        self.plane = np.asarray(self.plane, np.float64).reshape(-1, 2)
        n = len(self.plane)
        self.mosaic = np.asarray(self.mosaic, np.float64).reshape(n, 2)
        self.xyz = np.asarray(self.xyz, np.float64).reshape(n, 3)
        self.source = np.asarray(self.source, dtype="<U6").reshape(n)
        self.check = np.asarray(self.check, bool).reshape(n)
        self.score = np.asarray(self.score, np.float64).reshape(n)
        self.names = [str(x) for x in self.names]
        if len(self.names) != n:
            raise InputError(f"{len(self.names)} names for {n} control points", field="names")

    def __len__(self) -> int:
        return len(self.plane)

    @classmethod
    def empty(cls) -> ControlPoints:
        return cls(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros((0, 3)), np.zeros(0, "<U6"), np.zeros(0, bool),
                   np.zeros(0), [])

    def subset(self, keep) -> ControlPoints:
        k = np.asarray(keep)
        idx = np.flatnonzero(k) if k.dtype == bool else k
        return ControlPoints(self.plane[idx], self.mosaic[idx], self.xyz[idx], self.source[idx], self.check[idx],
                             self.score[idx], [self.names[i] for i in idx])

    @staticmethod
    def concatenate(items: list[ControlPoints]) -> ControlPoints:
        items = [c for c in items if len(c)]
        if not items:
            return ControlPoints.empty()
        return ControlPoints(np.concatenate([c.plane for c in items]), np.concatenate([c.mosaic for c in items]),
                             np.concatenate([c.xyz for c in items]), np.concatenate([c.source for c in items]),
                             np.concatenate([c.check for c in items]), np.concatenate([c.score for c in items]),
                             sum((c.names for c in items), []))

    def to_rows(self) -> list[dict]:
        return [{"name": self.names[i], "source": str(self.source[i]), "check": bool(self.check[i]),
                 "x": self.xyz[i, 0], "y": self.xyz[i, 1], "z": self.xyz[i, 2], "s": self.plane[i, 0],
                 "t": self.plane[i, 1], "u": self.mosaic[i, 0], "v": self.mosaic[i, 1], "score": self.score[i]}
                for i in range(len(self))]


@dataclass
class ManualPoint:
    """One row of a manual control-point file: a mesh point (xyz) or vertex id ↔ a mosaic pixel."""

    name: str
    mosaic: tuple
    xyz: tuple | None = None
    vertex: int | None = None
    check: bool = False
    row: int = 0
    source: str | None = None  # the file it was read from (named in errors)


def _float(v, where, path):
    try:
        f = float(v)
    except (TypeError, ValueError):
        raise InputError(f"{where}: {v!r} is not a number", path=path) from None
    if not math.isfinite(f):
        raise InputError(f"{where}: {v!r} is not finite", path=path)
    return f


def _bool(v) -> bool:
    if isinstance(v, bool):
        return v
    return str(v).strip().lower() in ("1", "true", "yes", "y", "check")


def _parse_entry(d: dict, i: int, path) -> ManualPoint:
    where = f"control point {i + 1}"
    name = str(d.get("name") or d.get("id") or f"cp{i + 1}")
    where = f"control point {i + 1} ({name})"
    if "mosaic" in d:
        m = d["mosaic"]
        if not isinstance(m, (list, tuple)) or len(m) != 2:
            raise InputError(f"{where}: 'mosaic' must be [u, v] pixels", path=path)
        uv = (_float(m[0], where, path), _float(m[1], where, path))
    elif "u" in d and "v" in d:
        uv = (_float(d["u"], where, path), _float(d["v"], where, path))
    else:
        raise InputError(f"{where}: no mosaic pixel (give 'u' and 'v', or 'mosaic': [u, v])", path=path)
    xyz, vert = None, None
    if d.get("vertex") not in (None, ""):
        try:
            vert = int(str(d["vertex"]).strip().lstrip("vV"))
        except ValueError:
            raise InputError(f"{where}: vertex {d['vertex']!r} is not an integer id", path=path) from None
    elif "xyz" in d:
        p = d["xyz"]
        if not isinstance(p, (list, tuple)) or len(p) != 3:
            raise InputError(f"{where}: 'xyz' must be [x, y, z]", path=path)
        xyz = tuple(_float(v, where, path) for v in p)
    elif all(k in d and d[k] not in (None, "") for k in ("x", "y", "z")):
        xyz = tuple(_float(d[k], where, path) for k in ("x", "y", "z"))
    else:
        raise InputError(f"{where}: no wall point (give x, y, z in metres or a mesh 'vertex' id)", path=path)
    return ManualPoint(name, uv, xyz, vert, _bool(d.get("check", False)), i + 1)


def parse_plane_points(spec) -> list:
    """Three picked plane points: a list of [x, y, z] / vertex ids (``123`` or ``"v123"``), or a string
    ``"x,y,z; x,y,z; x,y,z"`` (``v123`` for a vertex id). Returns [x, y, z] lists and int vertex ids."""
    if isinstance(spec, str):
        spec = [p.strip() for p in spec.replace("|", ";").split(";") if p.strip()]
    spec = list(spec)
    if len(spec) != 3:
        raise InputError(f"the reference plane needs exactly 3 picked points, got {len(spec)}", field="plane_points")
    out = []
    for p in spec:
        if isinstance(p, (int, np.integer)) and not isinstance(p, bool):
            out.append(int(p))
        elif isinstance(p, str) and p.strip().lower().startswith("v"):
            try:
                out.append(int(p.strip()[1:]))
            except ValueError:
                raise InputError(f"plane point {p!r} is not a vertex id like v123", field="plane_points") from None
        else:
            try:
                xyz = [float(x) for x in (p.replace(" ", ",").split(",") if isinstance(p, str) else p) if x != ""]
            except (TypeError, ValueError):
                raise InputError(f"plane point {p!r} is not 'x,y,z' or a vertex id", field="plane_points") from None
            if len(xyz) != 3:
                raise InputError(f"plane point {p!r} is not 'x,y,z'", field="plane_points")
            out.append(xyz)
    return out


def read_control_points(path) -> tuple[list[ManualPoint], list | None]:
    """Manual control points from CSV or JSON; returns (points, plane_points or None).

    CSV: a header with ``u, v`` (mosaic pixel, OpenCV centres) and either ``x, y, z`` (a point on
    the mesh, metres, scan frame) or ``vertex`` (mesh vertex id); optional ``name`` and ``check``
    (1: a check point, not used for the mapping). JSON: a list of objects with ``mosaic: [u, v]``
    and ``xyz: [x, y, z]`` or ``vertex``, optional ``name``/``check``; or ``{"points": [...],
    "plane": [three points or vertex ids]}``.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError("control-point file not found", path=path)
    plane = None
    if path.suffix.lower() == ".json":
        try:
            data = json.loads(path.read_text())
        except (OSError, ValueError) as e:
            raise InputError(f"not valid JSON: {e}", path=path) from None
        if isinstance(data, dict):
            plane = data.get("plane")
            data = data.get("points", data.get("control_points"))
        if not isinstance(data, list):
            raise InputError("expected a list of control points or {'points': [...]}", path=path)
        entries = data
    else:
        try:
            text = path.read_text()
        except OSError as e:
            raise InputError(f"cannot read: {e}", path=path) from None
        numbered = [(k + 1, ln) for k, ln in enumerate(text.splitlines())
                    if ln.strip() and not ln.lstrip().startswith("#")]
        lines = [ln for _, ln in numbered]
        if not lines:
            raise InputError("the control-point file is empty", path=path)
        dialect = csv.Sniffer().sniff(lines[0], delimiters=",;\t ") if len(lines[0]) else csv.excel
        rd = csv.DictReader(lines, dialect=dialect)
        if rd.fieldnames is None:
            raise InputError("no header line (expected e.g. 'name,x,y,z,u,v' or 'name,vertex,u,v')", path=path)
        header = [f.strip() for f in rd.fieldnames]
        rd.fieldnames = [f.lower() for f in header]
        alias = {"mosaic_x": "u", "mosaic_y": "v", "px": "u", "py": "v", "vertex_id": "vertex", "id": "name"}
        rd.fieldnames = [alias.get(f, f) for f in rd.fieldnames]
        entries = []
        for r in rd:
            # more fields than the header (e.g. decimal commas in a comma-separated file), or fewer (DictReader
            # fills the missing ones with None): a cut-off row
            n = len(rd.fieldnames) + len(r.get(None) or ()) - sum(v is None for k, v in r.items() if k is not None)
            if n != len(rd.fieldnames):
                hint = (" (decimal commas? use a point as the decimal separator)"
                        if n > len(rd.fieldnames) and dialect.delimiter == "," else "")
                raise InputError(f"line {numbered[rd.line_num - 1][0]}: {n} fields, the header has "
                                 f"{len(rd.fieldnames)}{hint}; expected columns {dialect.delimiter.join(header)}",
                                 path=path, field="control_points")
            entries.append({k: (v.strip() if isinstance(v, str) else v) for k, v in r.items() if k})
        if dialect.delimiter != ",":  # semicolon / tab files (European locales) may use decimal commas
            entries = [{k: (v.replace(",", ".") if isinstance(v, str) and k != "name" else v) for k, v in e.items()}
                       for e in entries]
    if not all(isinstance(e, dict) for e in entries):
        raise InputError("every control point must be an object / a CSV row", path=path)
    pts = [dataclasses.replace(_parse_entry(e, i, path), source=str(path)) for i, e in enumerate(entries)]
    if plane is not None:
        plane = parse_plane_points(plane)
    return pts, plane


def _resolve_point(p, mesh: Mesh | None, where: str, path=None) -> np.ndarray:
    if isinstance(p, (int, np.integer)):
        if mesh is None:
            raise InputError(f"{where}: vertex id {p} given but there is no mesh", path=path)
        if not 0 <= int(p) < mesh.n_vertices:
            raise InputError(f"{where}: vertex id {p} is outside the mesh (0..{mesh.n_vertices - 1})", path=path)
        return mesh.vertices[int(p)].copy()
    return np.asarray(p, np.float64).reshape(3)


def resolve_control_points(points: list[ManualPoint], frame: WallFrame, mosaic: Mosaic, *, mesh: Mesh | None = None,
                           max_distance: float = 0.1, path=None) -> ControlPoints:
    """Manual points → :class:`ControlPoints`, checked: vertex ids in range, mosaic pixels inside the
    mosaic's photos, points on the wall (within ``max_distance`` m of the mesh), no duplicates."""
    if not points:
        return ControlPoints.empty()
    path = path or points[0].source
    xyz = np.stack([_resolve_point(p.vertex if p.vertex is not None else p.xyz, mesh,
                                   f"control point {p.row} ({p.name})", path) for p in points])
    uv = np.array([p.mosaic for p in points], np.float64)
    W, H = mosaic.width, mosaic.height
    for p, (u, v) in zip(points, uv):
        if not (-0.5 <= u < W - 0.5 and -0.5 <= v < H - 0.5):
            raise InputError(f"control point {p.row} ({p.name}): mosaic pixel ({u:.1f}, {v:.1f}) is outside the "
                             f"mosaic image ({W}×{H} px)", path=path)
        if not mosaic.mask[int(round(v)), int(round(u))]:
            raise InputError(f"control point {p.row} ({p.name}): mosaic pixel ({u:.1f}, {v:.1f}) is outside the "
                             "photos (an empty area of the mosaic)", path=path)
    if mesh is not None and mesh.n_faces:
        import open3d as o3d

        scene, off = _mesh_scene(mesh)
        d = scene.compute_distance(o3d.core.Tensor((xyz - off).astype(np.float32))).numpy()
        for p, dd in zip(points, d):
            if dd > max_distance:
                raise InputError(f"control point {p.row} ({p.name}) is {dd:.3f} m from the wall mesh (max "
                                 f"{max_distance} m): not a point on this wall (wrong frame or units?)", path=path)
    st = frame.to_plane(xyz)[:, :2]
    names = [p.name for p in points]
    _check_duplicates(st, uv, names, path)
    return ControlPoints(st, uv, xyz, ["manual"] * len(points), [p.check for p in points],
                         np.full(len(points), np.nan), names)


def _check_duplicates(st, uv, names, path=None, tol_m: float = 1e-4, tol_px: float = 0.05):
    from scipy.spatial import cKDTree

    for arr, tol, what in ((st, tol_m, "wall point"), (uv, tol_px, "mosaic pixel")):
        if len(arr) < 2:
            continue
        pairs = sorted(cKDTree(arr).query_pairs(tol))
        if pairs:
            i, j = pairs[0]
            raise InputError(f"control points {names[i]!r} and {names[j]!r} have the same {what} "
                             f"({', '.join(f'{x:.4f}' for x in arr[i])}): duplicated control point "
                             f"({len(pairs)} duplicate pair(s))", path=path)


def validate_control_points(cps: ControlPoints, *, what: str = "control points", path=None) -> None:
    """At least 3 points, not collinear (neither on the wall nor in the mosaic), no duplicates."""
    n = len(cps)
    if n < 3:
        raise InputError(f"need at least 3 {what} to parameterize the wall, got {n}; add control points by hand "
                         "(--control-points) where the automatic matching found none", path=path)
    _check_duplicates(cps.plane, cps.mosaic, cps.names, path)
    for arr, sp in ((cps.plane, "on the wall"), (cps.mosaic, "in the mosaic")):
        c = arr - arr.mean(0)
        sv = np.linalg.svd(c, compute_uv=False)
        if sv[0] <= 0 or sv[1] < 1e-6 * sv[0] * math.sqrt(n) or sv[1] / sv[0] < 1e-3:
            raise InputError(f"the {n} {what} are collinear {sp} (they span a line, not an area): add points off "
                             "that line", path=path)


def _local_residuals(st: np.ndarray, uv: np.ndarray, k: int) -> np.ndarray:
    """Distance (px) of every point from the affine map fitted to its k nearest neighbours (itself excluded)."""
    from scipy.spatial import cKDTree

    n = len(st)
    k = min(k, n - 1)
    if k < 4:
        return np.zeros(n)
    _, nn = cKDTree(st).query(st, k=k + 1)
    nn = nn[:, 1:]
    c = st.mean(0)
    sc = max(float(np.ptp(st, axis=0).max()), 1e-9)
    X = (st - c) / sc
    A = np.concatenate([X[nn], np.ones((n, k, 1))], axis=2)  # (n, k, 3)
    B = uv[nn]  # (n, k, 2)
    AtA = np.einsum("nki,nkj->nij", A, A) + 1e-9 * np.eye(3)
    AtB = np.einsum("nki,nkj->nij", A, B)
    coef = np.linalg.solve(AtA, AtB)  # (n, 3, 2)
    pred = np.einsum("ni,nij->nj", np.hstack([X, np.ones((n, 1))]), coef)
    return np.linalg.norm(pred - uv, axis=1)


def smooth_control_points(cps: ControlPoints, k: int = 24, *, which: str = "auto") -> tuple[ControlPoints, dict]:
    """Denoise the mosaic positions of the ``which`` control points by local quadratic regression.

    The plane→mosaic map of a near-planar wall is smooth (relief parallax of a bulge, homographies)
    while every automatic point carries its own matching noise; each point is replaced by the value at
    its own plane position of a quadratic fitted (Gaussian-weighted, then reweighted against outliers)
    to its ``k`` nearest points of the same kind (itself included). Delaunay interpolation passes
    exactly through its control points, so this noise would otherwise reach the UVs unreduced.
    Returns (points, report with the mean shift applied).
    """
    from scipy.spatial import cKDTree

    idx = np.flatnonzero((cps.source == which) & ~cps.check)
    out = cps.subset(np.arange(len(cps)))
    if k < 7 or len(idx) < k:
        return out, {"smoothed": 0}
    P = cps.plane[idx]
    M = cps.mosaic[idx]
    d, nn = cKDTree(P).query(P, k=k)
    h = np.maximum(d[:, -1:], 1e-9)
    Q = (P[nn] - P[:, None, :]) / h[:, :, None]  # (n, k, 2) local coordinates, |q| ≤ 1
    A = np.stack([np.ones_like(Q[..., 0]), Q[..., 0], Q[..., 1], Q[..., 0] ** 2, Q[..., 0] * Q[..., 1],
                  Q[..., 1] ** 2], axis=2)
    B = M[nn]
    w = np.exp(-2.0 * (d / h) ** 2)
    for _ in range(3):
        Aw = A * w[:, :, None]
        coef = np.linalg.solve(np.einsum("nki,nkj->nij", Aw, A) + 1e-9 * np.eye(6), np.einsum("nki,nkj->nij", Aw, B))
        r = np.linalg.norm(np.einsum("nki,nij->nkj", A, coef) - B, axis=2)
        sig = 1.4826 * np.median(r, axis=1, keepdims=True) + 1e-6
        w = np.exp(-2.0 * (d / h) ** 2) / np.maximum(1.0, r / (2.0 * sig))  # Huber-like
    new = coef[:, 0, :]  # the fit at q = 0
    shift = np.linalg.norm(new - M, axis=1)
    out.mosaic[idx] = new
    return out, {"smoothed": int(len(idx)), "k": int(k), "shift_px": {"median": float(np.median(shift)),
                                                                       "p90": float(np.percentile(shift, 90))}}


def merge_control_points(auto: ControlPoints, manual: ControlPoints, *, gross_threshold_px: float = 15.0,
                         local_k: int = 10, local_sigma: float = 3.5, local_min_px: float = 1.5,
                         manual_radius_m: float = 0.0, seed: int = 0) -> tuple[ControlPoints, dict]:
    """Merge automatic and manual control points and reject outliers; returns (points, report).

    Automatic points closer than ``manual_radius_m`` (default: 1.5× the automatic points' median
    spacing) to a manual one are dropped (the manual point wins). Gross errors: points off a RANSAC
    homography plane→mosaic by more than ``gross_threshold_px``. Then twice: points off the affine
    map of their ``local_k`` neighbours by more than ``max(local_sigma·σ, local_min_px)`` (σ robust).
    Manual points are reported by these checks but only dropped by the gross one.
    """
    from scipy.spatial import cKDTree

    rep: dict = {"auto_in": len(auto), "manual_in": len(manual)}
    if len(manual) and len(auto):
        rad = manual_radius_m
        if rad <= 0 and len(auto) > 3:
            d, _ = cKDTree(auto.plane).query(auto.plane, k=2)
            rad = 1.5 * float(np.median(d[:, 1]))
        if rad > 0:
            d, _ = cKDTree(manual.plane).query(auto.plane, k=1)
            near = d < rad
            rep["auto_near_manual_dropped"] = int(near.sum())
            rep["superseded"] = [auto.names[i] for i in np.flatnonzero(near)]  # not outliers: a manual point is near
            auto = auto.subset(~near)
    cps = ControlPoints.concatenate([auto, manual])
    n = len(cps)
    if n < 4:
        rep.update(gross_rejected=0, local_rejected=0, kept=n)
        return cps, rep
    keep = np.ones(n, bool)
    cv2.setRNGSeed(seed)
    Hm, inl = cv2.findHomography(cps.plane, cps.mosaic, cv2.RANSAC, gross_threshold_px, maxIters=5000,
                                 confidence=0.999)
    if Hm is not None:
        d = np.linalg.norm(apply_homography(Hm, cps.plane) - cps.mosaic, axis=1)
        gross = d > gross_threshold_px
        keep &= ~gross
        rep["gross_rejected"] = int(gross.sum())
        rep["gross_rejected_manual"] = [cps.names[i] for i in np.flatnonzero(gross & (cps.source == "manual"))]
        rep["homography_residual_px"] = {"median": float(np.median(d[~gross])) if (~gross).any() else None,
                                         "p90": float(np.percentile(d[~gross], 90)) if (~gross).any() else None}
        for nm in rep["gross_rejected_manual"]:
            log.warning("manual control point %s is off the wall's homography by more than %.1f px: rejected",
                        nm, gross_threshold_px)
    else:
        rep["gross_rejected"] = 0
    loc_total = 0
    flagged_manual: set = set()
    for _ in range(2):
        idx = np.flatnonzero(keep & ~cps.check)
        if len(idx) < 6:
            break
        r = _local_residuals(cps.plane[idx], cps.mosaic[idx], local_k)
        sig = 1.4826 * float(np.median(r))
        bad = r > max(local_sigma * sig, local_min_px)
        man = cps.source[idx] == "manual"
        flagged_manual |= {cps.names[i] for i in idx[bad & man]}
        drop = idx[bad & ~man]
        keep[drop] = False
        loc_total += len(drop)
        rep["local_sigma_px"] = sig
        if not len(drop):
            break
    rep["local_rejected"] = loc_total
    rep["manual_flagged_local"] = sorted(flagged_manual)
    for nm in sorted(flagged_manual):
        log.warning("manual control point %s disagrees with its neighbours (kept; check it)", nm)
    rep["kept"] = int(keep.sum())
    return cps.subset(keep), rep


def highpass(img: np.ndarray, sigma: float, mask: np.ndarray | None = None) -> np.ndarray:
    """uint8 high-pass of a grey image: minus its Gaussian blur (σ px), stretched around 128.

    Cross-modal matching (laser intensity ↔ photo) suffers most from low-frequency radiometric
    differences (moisture in the near infrared, lamp fall-off, vignetting) that tilt the grey values
    across an NCC template and bias its peak; removing them halves the control-point error here.
    """
    f = img.astype(np.float32)
    m = np.ones(f.shape, bool) if mask is None else np.asarray(mask, bool)
    if not m.all():
        f = fill_invalid(f, m)
    h = f - cv2.GaussianBlur(f, (0, 0), float(sigma))
    sd = float(np.std(h[m])) if m.any() else 1.0
    return np.clip(128.0 + h * (127.0 / (4.0 * max(sd, 1e-6))), 0, 255).astype(np.uint8)


def auto_control_points(mosaic: Mosaic, ortho: OrthoImage, *, grid_step_px: float = 0.0, search_px: float = 6.0,
                        template: int = 0, max_points: int = 6000, gross_threshold_px: float = 15.0,
                        highpass_sigma_px: float = 3.0, seed: int = 0, progress=None) -> tuple[ControlPoints, dict]:
    """Automatic control points: the mosaic matched against the ortho intensity image.

    1. Seeds: :func:`~photoreg.match.match_images` ortho (A) ↔ mosaic grey (B), the ``render``
       preset (CLAHE, pyramid SIFT, cross-modal NCC + LSM), homography RANSAC with
       ``gross_threshold_px`` (mosaic px) as the gross-error check.
    2. Their Delaunay map predicts every point of a dense set in the mosaic: Shi–Tomasi corners of the
       ortho image at least ``grid_step_px`` apart (default 0.8 % of its longer side), plus the seeds.
    3. Guided NCC + least-squares matching within ``search_px`` mosaic px of the prediction, on
       high-passed images (:func:`highpass`, σ = ``highpass_sigma_px`` ortho px and the same on the
       wall in the mosaic). Ortho and mosaic positions become plane and mosaic coordinates.
    """
    from ..match import MatchConfig, guided_match, match_images, to_gray

    t0 = time.perf_counter()
    rep: dict = {}
    A = ortho.image_u8
    B = to_gray(mosaic.image)
    cfg = MatchConfig.preset("render", verify="homography", ransac_threshold=float(gross_threshold_px), seed=seed)
    if template:
        cfg = cfg.replace(ncc_template=int(template))
    m = match_images(A, B, mask_a=ortho.mask, mask_b=mosaic.mask, config=cfg, progress=progress)
    pa, pb = m.inlier_points()
    rep["seeds"] = {"matches": len(m), "inliers": len(pa), "reason": m.reason}
    if len(pa) < 8:
        raise RegistrationError(f"the mosaic and the scan's intensity image did not match ({len(pa)} seed matches; "
                                f"{m.reason or 'too few inliers'}); give control points by hand (--control-points)")
    seed_map = WallMap(pa, pb, outside="homography")
    simp = np.arange(len(seed_map.simplices))
    ratio = float(np.median(np.sqrt(np.abs(np.linalg.det(seed_map.jacobian(simp))))))  # mosaic px per ortho px
    rep["mosaic_px_per_ortho_px"] = ratio
    if highpass_sigma_px > 0:
        A2 = highpass(A, highpass_sigma_px, ortho.mask)
        B2 = highpass(B, highpass_sigma_px * ratio, mosaic.mask)
        pre = "none"
    else:
        A2, B2, pre = A, B, "clahe"
    step = grid_step_px or max(6.0, 0.008 * max(A.shape))
    m8 = cv2.erode(ortho.mask.astype(np.uint8), np.ones((5, 5), np.uint8)) * 255
    c = cv2.goodFeaturesToTrack(A2, maxCorners=int(max_points), qualityLevel=0.005, minDistance=float(step), mask=m8,
                                blockSize=5)
    corners = np.zeros((0, 2)) if c is None else c.reshape(-1, 2).astype(np.float64)
    pts = np.concatenate([pa, corners])
    pts = pts[_thin(pts, 0.5 * step)]
    gcfg = MatchConfig.preset("render_guided", verify="homography", ransac_threshold=float(gross_threshold_px),
                              ncc_min=0.6, seed=seed, ncc_template=cfg.ncc_template, lsm=True, preprocess=pre)

    def pred(uv):
        out, _ = seed_map.map(uv)
        return out

    g = guided_match(A2, B2, pred, search_radius_px=float(search_px), pts_a=pts, mask_a=ortho.mask,
                     mask_b=mosaic.mask, config=gcfg)
    ga, gb = g.inlier_points()
    rep["guided"] = {"points": len(pts), "matches": len(g), "inliers": len(ga), "reason": g.reason,
                     "grid_step_px": step, "highpass_sigma_px": highpass_sigma_px}
    if len(ga) < 3:
        raise RegistrationError(f"guided matching of the mosaic and the scan's intensity image failed ({g.reason}); "
                                "give control points by hand (--control-points)")
    score = g.scores[g.inliers]
    st = ortho.pixel_to_plane(ga)
    xyz = ortho.surface_points(ga)
    names = [f"auto{i + 1}" for i in range(len(st))]
    cps = ControlPoints(st, gb, xyz, ["auto"] * len(st), np.zeros(len(st), bool), score, names)
    rep.update(points=len(cps), seconds=round(time.perf_counter() - t0, 3))
    return cps, rep


def _thin(pts: np.ndarray, min_dist: float) -> np.ndarray:
    """Indices of a greedy subset with no two points closer than ``min_dist`` (earlier points win)."""
    from scipy.spatial import cKDTree

    if len(pts) < 2 or min_dist <= 0:
        return np.arange(len(pts))
    tree = cKDTree(pts)
    taken = np.zeros(len(pts), bool)
    blocked = np.zeros(len(pts), bool)
    for i in range(len(pts)):
        if blocked[i]:
            continue
        taken[i] = True
        blocked[tree.query_ball_point(pts[i], min_dist)] = True
    return np.flatnonzero(taken)


# ============================================================================ the parameterization
class WallMap:
    """Delaunay parameterization of the control points: plane coordinates → mosaic pixels.

    Built incrementally (``scipy.spatial.Delaunay(..., incremental=True)``); :meth:`add_points`
    inserts more control points into the same triangulation. ``outside``: ``"affine"`` (the affine map
    of the nearest well-shaped triangle, extrapolated) or ``"homography"`` (a global homography of all
    points).
    """

    def __init__(self, plane, mosaic, *, outside: Literal["affine", "homography"] = "affine",
                 sparse_factor: float = 5.0):
        self.sparse_factor = float(sparse_factor)
        if outside not in ("affine", "homography"):
            raise InputError(f"outside must be 'affine' or 'homography', got {outside!r}", field="outside")
        self.outside = outside
        P = np.asarray(plane, np.float64).reshape(-1, 2)
        M = np.asarray(mosaic, np.float64).reshape(-1, 2)
        if len(P) != len(M):
            raise InputError(f"{len(P)} plane points for {len(M)} mosaic points", field="mosaic")
        if len(P) < 3:
            raise InputError(f"need at least 3 control points to triangulate, got {len(P)}", field="control_points")
        self._scale = max(float(np.ptp(P, axis=0).max()), 1e-12)
        self._centre = P.mean(0)
        self._tri = self._delaunay(self._norm(P))
        self.values = M.copy()
        self._refresh()

    def _norm(self, P):
        return (np.asarray(P, np.float64) - self._centre) / self._scale

    def _delaunay(self, Pn):
        """Delaunay of normalized points: incremental, or in one batch where Qhull's incremental mode cannot start
        (fewer than 4 points, or a cocircular first simplex, as a rectangular grid of clicks is): the batch
        options (``Qz``, a point at infinity) take degenerate input. The triangulation is the same."""
        from scipy.spatial import Delaunay, QhullError

        try:
            return Delaunay(Pn, incremental=True)
        except QhullError:
            pass
        try:
            return Delaunay(Pn)
        except QhullError as e:
            raise InputError(f"the control points cannot be triangulated (collinear or coincident?): "
                             f"{str(e).splitlines()[0]}", field="control_points") from None

    def add_points(self, plane, mosaic) -> None:
        """Insert more control points into the triangulation (incremental Delaunay; re-triangulated in one batch
        where the triangulation is not incremental or Qhull's insertion fails)."""
        from scipy.spatial import QhullError

        P = np.asarray(plane, np.float64).reshape(-1, 2)
        M = np.asarray(mosaic, np.float64).reshape(-1, 2)
        if not len(P):
            return
        try:
            self._tri.add_points(self._norm(P))
        except (QhullError, RuntimeError):  # RuntimeError: not in incremental mode
            self._tri = self._delaunay(np.concatenate([self._tri.points, self._norm(P)]))
        self.values = np.concatenate([self.values, M])
        self._refresh()

    def _refresh(self) -> None:
        tri = self._tri
        self.simplices = tri.simplices
        self.n_points = len(self.values)
        used = np.zeros(self.n_points, bool)
        used[tri.simplices.ravel()] = True
        self.unused = np.flatnonzero(~used)  # coincident points Qhull left out
        self._H = None
        self._ext_tree = None
        # sparse triangles: an edge longer than sparse_factor × the median nearest-neighbour spacing
        P = tri.points
        T = P[tri.simplices]
        e = np.stack([np.linalg.norm(T[:, k] - T[:, (k + 1) % 3], axis=1) for k in range(3)], 1)
        nn = np.full(len(P), np.inf)
        for k in range(3):
            np.minimum.at(nn, tri.simplices[:, k], np.minimum(e[:, k], e[:, (k + 2) % 3]))
        self.spacing = float(np.median(nn[np.isfinite(nn)]) * self._scale) if np.isfinite(nn).any() else 0.0
        self.max_edge = self.sparse_factor * self.spacing
        self.sparse_simplex = e.max(1) * self._scale > self.max_edge

    @property
    def plane_points(self) -> np.ndarray:
        return self._tri.points * self._scale + self._centre

    @property
    def homography(self) -> np.ndarray:
        """Global homography plane → mosaic of all control points (least squares)."""
        if self._H is None:
            P = self.plane_points
            H, _ = cv2.findHomography(P, self.values, 0)
            if H is None:
                H = np.eye(3)
            self._H = H
        return self._H

    def locate(self, plane) -> tuple[np.ndarray, np.ndarray]:
        """(simplex (N,) −1 outside, barycentric (N, 3)) of plane points; queried in raster order."""
        q = self._norm(np.asarray(plane, np.float64).reshape(-1, 2))
        n = len(q)
        simp = np.full(n, -1, np.int64)
        fin = np.isfinite(q).all(1)
        idx = np.flatnonzero(fin)
        if len(idx):
            cell = 1.0 / max(64.0, math.sqrt(len(self.values)) * 4)
            order = idx[np.lexsort((q[idx, 0], np.floor(q[idx, 1] / cell)))]
            simp[order] = self._tri.find_simplex(q[order])
        bary = np.full((n, 3), np.nan)
        ins = simp >= 0
        bary[ins] = self._bary(simp[ins], q[ins])
        return simp, bary

    def _bary(self, simp, q):
        T = self._tri.transform[simp]
        b2 = np.einsum("nij,nj->ni", T[:, :2], q - T[:, 2])
        return np.hstack([b2, 1 - b2.sum(1, keepdims=True)])

    def _nearest_hull_simplex(self, q: np.ndarray) -> np.ndarray:
        """The extrapolating triangle of normalized points outside the hull: the nearest well-shaped one.

        The hull's own triangles are often slivers (long edges between far-apart boundary points) whose
        affine maps are ill-conditioned across their short side; the nearest triangle that is not
        sparse (by centroid) extrapolates smoothly."""
        from scipy.spatial import cKDTree

        if getattr(self, "_ext_tree", None) is None:
            good = np.flatnonzero(~self.sparse_simplex)
            if not len(good):
                good = np.arange(len(self.simplices))
            cen = self._tri.points[self.simplices[good]].mean(1)
            self._ext_tree, self._ext_idx = cKDTree(cen), good
        _, k = self._ext_tree.query(q)
        return self._ext_idx[np.asarray(k, np.int64)]

    def map(self, plane, return_sparse: bool = False):
        """Plane points (N, 2) → (mosaic pixels (N, 2), outside-the-hull flags (N,)[, sparse flags (N,)]).

        ``sparse``: inside the hull but in a triangle with an edge longer than ``max_edge``
        (``sparse_factor`` × the control points' median spacing): interpolated over a gap, where
        manual control points are wanted.
        """
        P = np.asarray(plane, np.float64).reshape(-1, 2)
        simp, bary = self.locate(P)
        out = np.full((len(P), 2), np.nan)
        ins = simp >= 0
        V = self.values
        tri = self.simplices
        out[ins] = np.einsum("ni,nij->nj", bary[ins], V[tri[simp[ins]]])
        outside = ~ins & np.isfinite(P).all(1)
        if outside.any():
            if self.outside == "homography":
                out[outside] = apply_homography(self.homography, P[outside])
            else:
                q = self._norm(P[outside])
                hs = self._nearest_hull_simplex(q)
                b = self._bary(hs, q)
                out[outside] = np.einsum("ni,nij->nj", b, V[tri[hs]])
        if return_sparse:
            sparse = np.zeros(len(P), bool)
            sparse[ins] = self.sparse_simplex[simp[ins]]
            return out, outside, sparse
        return out, outside

    def jacobian(self, simp: np.ndarray) -> np.ndarray:
        """(N, 2, 2) d(mosaic px)/d(plane m) of the affine map of each simplex."""
        T = self._tri.transform[simp][:, :2]  # bary(λ1, λ2) = T (q − r)
        V = self.values[self.simplices[simp]]  # (N, 3, 2)
        # m = λ1 V0 + λ2 V1 + (1 − λ1 − λ2) V2 → dm/dq = [V0 − V2, V1 − V2] T / scale
        D = np.stack([V[:, 0] - V[:, 2], V[:, 1] - V[:, 2]], axis=2)  # (N, 2, 2): columns per λ
        return np.einsum("nij,njk->nik", D, T) / self._scale


def vertex_uvs(mesh: Mesh, frame: WallFrame, wall_map: WallMap, mosaic_size):
    """(uvs (V, 2) OBJ convention, mosaic px (V, 2), outside-the-hull flags (V,), sparse flags (V,)) of every
    mesh vertex (see :meth:`WallMap.map`)."""
    st = frame.to_plane(mesh.vertices)[:, :2]
    px, outside, sparse = wall_map.map(st, return_sparse=True)
    W, H = mosaic_size
    uv = np.stack([(px[:, 0] + 0.5) / W, 1.0 - (px[:, 1] + 0.5) / H], 1)
    return uv, px, outside, sparse


def _loo_predictions(plane: np.ndarray, mosaic: np.ndarray, outside: str, max_points: int = 0, seed: int = 0):
    """Leave-one-out prediction of control points from the others (O(n), see module docstring).

    With ``max_points`` > 0 only a random subset of that size is predicted (the others: NaN, outside).
    """
    from scipy.spatial import Delaunay, QhullError

    n = len(plane)
    wm = WallMap(plane, mosaic, outside=outside)
    todo = np.ones(n, bool)
    if 0 < max_points < n:
        todo[:] = False
        todo[np.random.default_rng(seed).choice(n, max_points, replace=False)] = True
    tri = wm._tri
    indptr, indices = tri.vertex_neighbor_vertices
    hull_v = np.zeros(n, bool)
    hull_v[tri.convex_hull.ravel()] = True
    pred = np.full((n, 2), np.nan)
    jac = np.full((n, 2, 2), np.nan)
    out = np.zeros(n, bool)
    sparse = np.zeros(n, bool)
    Pn = tri.points
    for k in range(n):
        nb = indices[indptr[k]:indptr[k + 1]]
        if not todo[k]:
            continue
        if hull_v[k] or len(nb) < 3:
            out[k] = True
            continue
        try:
            loc = Delaunay(Pn[nb])
        except QhullError:
            out[k] = True
            continue
        s = int(loc.find_simplex(Pn[k][None])[0])
        if s < 0:
            out[k] = True
            continue
        T = loc.transform[s]
        b2 = T[:2] @ (Pn[k] - T[2])
        b = np.array([b2[0], b2[1], 1 - b2.sum()])
        V = mosaic[nb[loc.simplices[s]]]
        pred[k] = b @ V
        tp = Pn[nb[loc.simplices[s]]]
        sparse[k] = max(np.linalg.norm(tp[i] - tp[(i + 1) % 3]) for i in range(3)) * wm._scale > wm.max_edge
        D = np.stack([V[0] - V[2], V[1] - V[2]], axis=1)
        jac[k] = D @ T[:2] / wm._scale
    return pred, jac, out, todo, sparse


def check_points(cps: ControlPoints, *, mode: Literal["designated", "loo"] = "designated",
                 outside: str = "affine", max_points: int = 500, seed: int = 0) -> dict:
    """Errors of held-out control points, in mosaic px and mm on the wall.

    ``designated``: the points with ``check`` set, predicted by the map of the others.
    ``loo``: every non-check point predicted by all other non-check points (leave-one-out; at most
    ``max_points`` of them, a random subset, are evaluated).
    Points outside the hull of the others are extrapolated, and points in sparse triangles
    (:meth:`WallMap.map`) interpolated over a gap: both are listed apart (``outside``, ``sparse``), not
    in the statistics.
    """
    use = ~cps.check
    if use.sum() < 3:
        raise InputError(f"need at least 3 control points besides the check points, got {int(use.sum())}",
                         field="control_points")
    if mode == "designated":
        if not cps.check.any():
            return {"mode": mode, "n": 0}
        wm = WallMap(cps.plane[use], cps.mosaic[use], outside=outside)
        idx = np.flatnonzero(cps.check)
        pred, out, sparse = wm.map(cps.plane[idx], return_sparse=True)
        simp, _ = wm.locate(cps.plane[idx])
        jac = np.full((len(idx), 2, 2), np.nan)
        jac[simp >= 0] = wm.jacobian(simp[simp >= 0])
        if (simp < 0).any():
            hs = wm._nearest_hull_simplex(wm._norm(cps.plane[idx][simp < 0]))
            jac[simp < 0] = wm.jacobian(hs)
    elif mode == "loo":
        idx = np.flatnonzero(use)
        pred, jac, out, todo, sparse = _loo_predictions(cps.plane[idx], cps.mosaic[idx], outside, max_points, seed)
        idx, pred, jac, out, sparse = idx[todo], pred[todo], jac[todo], out[todo], sparse[todo]
    else:
        raise InputError(f"mode must be 'designated' or 'loo', got {mode!r}", field="mode")
    err = pred - cps.mosaic[idx]
    epx = np.linalg.norm(err, axis=1)
    emm = np.full(len(idx), np.nan)
    ok = np.isfinite(jac).all(axis=(1, 2)) & np.isfinite(err).all(1)
    if ok.any():
        det = np.linalg.det(jac[ok])
        good = np.abs(det) > 1e-12
        sub = np.flatnonzero(ok)[good]
        emm[sub] = 1e3 * np.linalg.norm(np.linalg.solve(jac[sub], err[sub][:, :, None])[:, :, 0], axis=1)
    ins = ~out & ~sparse & np.isfinite(epx)

    def stats(v):
        v = v[np.isfinite(v)]
        if not len(v):
            return None
        return {"median": float(np.median(v)), "p90": float(np.percentile(v, 90)),
                "rms": float(np.sqrt(np.mean(v * v))), "max": float(v.max())}

    return {"mode": mode, "n": int(len(idx)), "n_inside": int(ins.sum()), "n_outside": int(out.sum()),
            "n_sparse": int((sparse & ~out).sum()),
            "error_px": stats(epx[ins]), "error_mm": stats(emm[ins]),
            "points": [{"name": cps.names[i], "source": str(cps.source[i]), "error_px": float(epx[k]),
                        "error_mm": float(emm[k]), "dx": float(err[k, 0]), "dy": float(err[k, 1]),
                        "outside": bool(out[k]), "sparse": bool(sparse[k])} for k, i in enumerate(idx)]}


# ============================================================================ texture
def texture_wall(mesh: Mesh, mosaic: Mosaic, uv_px: np.ndarray, *, max_page: int = 8192,
                 fill: bool = True) -> tuple[Mesh, dict]:
    """The wall mesh textured from the mosaic through per-vertex mosaic pixels ``uv_px`` (V, 2).

    One RGB page if the mosaic fits ``max_page``; else overlapping tiles (each face goes to a tile
    that contains its whole UV footprint). Faces with a corner off the photos get one neutral colour
    (the mosaic's mean, a strip of 8 rows under each page) instead of stretched border texels; pixels
    outside the photos are filled smoothly (push–pull), so bilinear lookups at the border stay clean.
    """
    img = mosaic.image
    if fill and not mosaic.mask.all():
        img = np.clip(fill_invalid(img, mosaic.mask) + 0.5, 0, 255).astype(np.uint8)
    rgb = np.ascontiguousarray(img[:, :, ::-1])
    H, W = rgb.shape[:2]
    F = mesh.faces
    inside = _in_mosaic(uv_px, mosaic)
    bare = ~inside[F].all(1) if fill else np.zeros(len(F), bool)
    neutral = mosaic.image[mosaic.mask].mean(0)[::-1] if mosaic.mask.any() else np.full(3, 128.0)
    strip_rows = 8
    uv_px = np.where(np.isfinite(uv_px), uv_px, -1.0)
    rep: dict = {"faces_untextured": int(bare.sum()), "neutral_rgb": neutral.round(1).tolist()}

    def page(block):
        strip = np.broadcast_to(np.round(neutral).astype(np.uint8), (strip_rows, block.shape[1], 3))
        return np.ascontiguousarray(np.vstack([block, strip]))

    if max(W, H + strip_rows) <= max_page:
        tiles = [(0, 0, W, H)]
        face_page = np.zeros(len(F), np.int64)
    else:
        fp = uv_px[F]
        lo = np.clip(np.floor(fp.min(1)).astype(np.int64), 0, [W - 1, H - 1])
        hi = np.clip(np.ceil(fp.max(1)).astype(np.int64), 0, [W - 1, H - 1])
        ext = int((hi - lo)[~bare].max()) if (~bare).any() else 0
        th, tw = max_page - strip_rows, max_page
        margin = ext + 8
        if margin * 2 >= th:
            raise InputError(f"faces span {ext} mosaic px: cannot tile the texture into {max_page} px pages",
                             field="max_page")
        tiles, face_page = [], np.full(len(F), -1, np.int64)
        for ty in range(0, max(1, H - margin), th - margin):
            for tx in range(0, max(1, W - margin), tw - margin):
                x1, y1 = min(W, tx + tw), min(H, ty + th)
                sel = (face_page < 0) & ~bare & (lo[:, 0] >= tx) & (lo[:, 1] >= ty) & (hi[:, 0] < x1) & (hi[:, 1] < y1)
                if sel.any():
                    face_page[sel] = len(tiles)
                    tiles.append((tx, ty, x1, y1))
        if not tiles:
            tiles = [(0, 0, min(W, tw), min(H, th))]
        face_page[face_page < 0] = 0
    pages = [page(rgb[y0:y1, x0:x1]) for x0, y0, x1, y1 in tiles]
    uvs, fuv = [], np.zeros_like(F)
    base = 0
    for k, (x0, y0, _, _) in enumerate(tiles):
        ph, pw = pages[k].shape[:2]
        sel = np.flatnonzero((face_page == k) & ~bare)
        if len(tiles) == 1:  # shared per-vertex UVs
            u = np.stack([(uv_px[:, 0] - x0 + 0.5) / pw, 1.0 - (uv_px[:, 1] - y0 + 0.5) / ph], 1)
            fuv[sel] = F[sel] + base
        else:  # per-corner UVs of this page's faces
            c = uv_px[F[sel]].reshape(-1, 2) - [x0, y0]
            u = np.stack([(c[:, 0] + 0.5) / pw, 1.0 - (c[:, 1] + 0.5) / ph], 1)
            fuv[sel] = base + np.arange(3 * len(sel)).reshape(-1, 3)
        uvs.append(u)
        base += len(u)
    ph0 = pages[0].shape[0]
    uvs.append(np.array([[0.5, 1.0 - (ph0 - strip_rows / 2) / ph0]]))  # centre of page 0's neutral strip
    fuv[bare] = base
    face_page[bare] = 0
    out = mesh.copy()
    out.uvs = np.concatenate(uvs)
    out.face_uvs = fuv
    out.face_material = face_page
    out.textures = pages
    rep.update(pages=len(pages), page_sizes=[[p.shape[1], p.shape[0]] for p in pages])
    return out, rep


def draw_control_points(ortho: OrthoImage, mosaic: Mosaic, cps: ControlPoints, wall_map: WallMap | None = None,
                        rejected: ControlPoints | None = None, max_width: int = 2000) -> np.ndarray:
    """BGR image: the ortho image (top) and the mosaic (bottom) with the control points and their
    triangulation (grey; sparse triangles red): automatic green, manual blue, check points red,
    rejected orange crosses."""
    def panel(base, pts_of, tri_pts):
        g = base if base.ndim == 3 else cv2.cvtColor(base, cv2.COLOR_GRAY2BGR)
        f = max_width / g.shape[1]
        g = cv2.resize(g, None, fx=f, fy=f, interpolation=cv2.INTER_AREA if f < 1 else cv2.INTER_LINEAR)
        g = (0.6 * g).astype(np.uint8)
        sh = 16
        if wall_map is not None and tri_pts is not None:
            P = np.round((tri_pts + 0.5) * f * sh - 0.5 * sh).astype(np.int32)
            for s, sparse in zip(wall_map.simplices, wall_map.sparse_simplex):
                if not sparse:
                    cv2.polylines(g, [P[s]], True, (170, 170, 170), 1, cv2.LINE_AA, shift=4)
            for s in wall_map.simplices[wall_map.sparse_simplex]:  # gaps: manual control points wanted
                cv2.polylines(g, [P[s]], True, (0, 0, 230), 1, cv2.LINE_AA, shift=4)
        def dot(pts, col, cross=False):
            for p in np.round((pts + 0.5) * f - 0.5).astype(int):
                if cross:
                    cv2.drawMarker(g, (int(p[0]), int(p[1])), col, cv2.MARKER_TILTED_CROSS, 8, 1)
                else:
                    cv2.circle(g, (int(p[0]), int(p[1])), 3, col, -1, cv2.LINE_AA)
        for src, col in (("auto", (60, 220, 60)), ("manual", (255, 140, 30))):
            sel = (cps.source == src) & ~cps.check
            dot(pts_of(cps.subset(sel)), col)
        dot(pts_of(cps.subset(cps.check)), (40, 40, 255))
        if rejected is not None and len(rejected):
            dot(pts_of(rejected), (0, 165, 255), cross=True)
        return g

    top = panel(ortho.image_u8, lambda c: ortho.plane_to_pixel(c.plane),
                ortho.plane_to_pixel(wall_map.plane_points) if wall_map is not None else None)
    bot = panel(mosaic.image, lambda c: c.mosaic, wall_map.values if wall_map is not None else None)
    w = max(top.shape[1], bot.shape[1])
    pad = lambda a: np.pad(a, ((0, 0), (0, w - a.shape[1]), (0, 0)))  # noqa: E731
    return np.vstack([pad(top), np.zeros((8, w, 3), np.uint8), pad(bot)])


# ============================================================================ the whole job
@dataclass
class WallConfig:
    """Options of :func:`process_wall` (TOML table ``[wall]``, ``[wall.mosaic]`` for the mosaic)."""

    mosaic: MosaicConfig = field(default_factory=MosaicConfig)
    #: reference plane: three points ([x, y, z] or vertex ids) or None for a robust fit of the mesh/scan
    plane_points: list | None = None
    plane_threshold: float = 0.05
    #: ortho image pixel size (m); 0: the scan's point spacing
    ortho_pixel_size: float = 0.0
    occlusion_tolerance: float = 0.05
    #: automatic control points (mosaic ↔ ortho intensity matching)
    auto: bool = True
    auto_grid_step_px: float = 0.0
    auto_search_px: float = 6.0
    auto_max_points: int = 6000
    #: high-pass σ (ortho px) of the images matched for the control points (0: CLAHE instead)
    highpass_sigma_px: float = 3.0
    #: local quadratic smoothing of the automatic control points over this many neighbours (0: off)
    smooth_k: int = 40
    #: gross-error check: RANSAC homography threshold, mosaic px
    gross_threshold_px: float = 15.0
    local_k: int = 10
    local_sigma: float = 3.5
    local_min_px: float = 1.5
    #: fraction of the automatic control points held out as check points (spread over the wall)
    check_fraction: float = 0.1
    #: leave-one-out check over all control points as well
    loo: bool = True
    #: outside the control points' hull: nearest triangle's affine map, or a global homography
    outside: Literal["affine", "homography"] = "affine"
    max_page: int = 8192
    max_manual_distance: float = 0.1
    seed: int = 0

    def __post_init__(self):
        if not 0.0 <= self.check_fraction < 1.0:
            raise InputError(f"check_fraction must be in [0, 1), got {self.check_fraction}",
                             field="wall.check_fraction")
        if not self.ortho_pixel_size >= 0:
            raise InputError(f"ortho_pixel_size must be ≥ 0 (metres; 0: the scan's spacing), got "
                             f"{self.ortho_pixel_size}", field="wall.ortho_pixel_size")


@dataclass(eq=False)
class WallResult:
    mosaic: Mosaic
    frame: WallFrame
    ortho: OrthoImage
    control_points: ControlPoints
    rejected: ControlPoints
    wall_map: WallMap
    mesh: Mesh
    uv_px: np.ndarray
    outside: np.ndarray
    sparse: np.ndarray
    report: dict


def _pick_checks(cps: ControlPoints, fraction: float, seed: int) -> np.ndarray:
    """Spread a fraction of the automatic points over the wall as check points (farthest-point order)."""
    auto = np.flatnonzero((cps.source == "auto") & ~cps.check)
    k = int(round(fraction * len(auto)))
    if k <= 0 or len(auto) - k < 3:
        return cps.check.copy()
    rng = np.random.default_rng(seed)
    P = cps.plane[auto]
    chosen = [int(rng.integers(len(P)))]
    d = np.linalg.norm(P - P[chosen[0]], axis=1)
    # every other point of a farthest-point ordering: spread, and each check point keeps neighbours
    order = [chosen[0]]
    for _ in range(min(len(P) - 1, 2 * k - 1)):
        j = int(np.argmax(d))
        order.append(j)
        d = np.minimum(d, np.linalg.norm(P - P[j], axis=1))
    pick = auto[np.array(order[1::2][:k])]
    chk = cps.check.copy()
    chk[pick] = True
    return chk


def process_wall(images, scan: Scan, mesh: Mesh, *, names=None, intrinsics=None, manual=None,
                 config: WallConfig | None = None, mosaic: Mosaic | None = None, progress=None) -> WallResult:
    """Mosaic → wall frame → ortho image → control points → Delaunay map → UVs → textured wall.

    ``manual``: a list of :class:`ManualPoint` (e.g. from :func:`read_control_points`) or None;
    ``mosaic``: a mosaic built before (then ``images`` is not used).
    """
    cfg = config or WallConfig()
    t_all = time.perf_counter()
    times: dict = {}
    if mesh is None or mesh.n_faces == 0:
        raise InputError("the wall path needs the wall's mesh (PROJECT/mesh/*.ply or .obj) to texture", field="mesh")

    def stage(k, msg):
        if progress is not None:
            progress(k, 7, msg)

    stage(0, "mosaic")
    t = time.perf_counter()
    mos = mosaic if mosaic is not None else build_mosaic(images, names=names, intrinsics=intrinsics,
                                                          config=cfg.mosaic)
    times["mosaic"] = round(time.perf_counter() - t, 3)

    stage(1, "wall frame")
    t = time.perf_counter()
    toward = scan.station_position if scan is not None and scan.station is not None else None
    if toward is None and mesh.n_vertices:
        toward = mesh.vertices.mean(0) + 10.0 * mesh.vertex_normals().astype(np.float64).mean(0)
    if cfg.plane_points:
        picked = parse_plane_points(cfg.plane_points)
        pp = [_resolve_point(p, mesh, f"plane point {i + 1}") for i, p in enumerate(picked)]
        frame = WallFrame.from_points(*pp, toward=toward)
    else:
        frame = fit_wall_plane(mesh.vertices, toward=toward, threshold=cfg.plane_threshold, seed=cfg.seed)
    times["frame"] = round(time.perf_counter() - t, 3)

    stage(2, "ortho image")
    t = time.perf_counter()
    ortho = render_ortho(scan, frame, pixel_size=cfg.ortho_pixel_size or None, mesh=mesh,
                         occlusion_tolerance=cfg.occlusion_tolerance, seed=cfg.seed)
    times["ortho"] = round(time.perf_counter() - t, 3)

    stage(3, "control points")
    t = time.perf_counter()
    auto_rep: dict = {}
    auto = ControlPoints.empty()
    if cfg.auto:
        try:
            auto, auto_rep = auto_control_points(mos, ortho, grid_step_px=cfg.auto_grid_step_px,
                                                 search_px=cfg.auto_search_px, max_points=cfg.auto_max_points,
                                                 gross_threshold_px=cfg.gross_threshold_px,
                                                 highpass_sigma_px=cfg.highpass_sigma_px, seed=cfg.seed)
        except RegistrationError as e:
            if not manual:
                raise
            log.warning("automatic control points failed (%s): using the manual ones only", e)
            auto_rep = {"failed": str(e)}
    man = resolve_control_points(list(manual or []), frame, mos, mesh=mesh, max_distance=cfg.max_manual_distance)
    merged, merge_rep = merge_control_points(auto, man, gross_threshold_px=cfg.gross_threshold_px,
                                             local_k=cfg.local_k, local_sigma=cfg.local_sigma,
                                             local_min_px=cfg.local_min_px, seed=cfg.seed)
    kept_names = set(merged.names)
    both = ControlPoints.concatenate([auto, man])
    rejected = both.subset(np.array([nm not in kept_names for nm in both.names], bool))
    merged.check = _pick_checks(merged, cfg.check_fraction, cfg.seed)
    validate_control_points(merged.subset(~merged.check), what="control points (besides check points)")
    raw = merged
    smooth_rep: dict = {"smoothed": 0}
    if cfg.smooth_k:
        merged, smooth_rep = smooth_control_points(merged, cfg.smooth_k)
    times["control_points"] = round(time.perf_counter() - t, 3)

    stage(4, "parameterization")
    t = time.perf_counter()
    use = ~merged.check
    order = np.concatenate([np.flatnonzero(use & (merged.source == "auto")),
                            np.flatnonzero(use & (merged.source == "manual"))])
    first = order[: max(3, int((merged.source[order] == "auto").sum()))]
    wm = WallMap(merged.plane[first], merged.mosaic[first], outside=cfg.outside)
    rest = order[len(first):]
    if len(rest):
        wm.add_points(merged.plane[rest], merged.mosaic[rest])  # manual points: incremental insertion
    uv, px, outside, sparse = vertex_uvs(mesh, frame, wm, (mos.width, mos.height))
    times["parameterization"] = round(time.perf_counter() - t, 3)

    stage(5, "check points")
    t = time.perf_counter()
    chk = check_points(merged, mode="designated", outside=cfg.outside)
    loo = check_points(raw, mode="loo", outside=cfg.outside) if cfg.loo else None
    times["check_points"] = round(time.perf_counter() - t, 3)

    stage(6, "texture")
    t = time.perf_counter()
    textured, tex_rep = texture_wall(mesh, mos, px, max_page=cfg.max_page)
    times["texture"] = round(time.perf_counter() - t, 3)
    times["total"] = round(time.perf_counter() - t_all, 3)
    stage(7, "done")

    # control-point distribution: counts in a 4 × 3 grid over the wall's extent
    st_v = frame.to_plane(mesh.vertices)[:, :2]
    lo, hi = st_v.min(0), st_v.max(0)
    gx = np.clip(((merged.plane[:, 0] - lo[0]) / max(hi[0] - lo[0], 1e-9) * 4).astype(int), 0, 3)
    gy = np.clip(((hi[1] - merged.plane[:, 1]) / max(hi[1] - lo[1], 1e-9) * 3).astype(int), 0, 2)
    grid = np.zeros((3, 4), int)
    np.add.at(grid, (gy, gx), 1)
    rep = {"mosaic": mos.report, "frame": frame.to_dict(), "ortho": ortho.stats, "auto": auto_rep,
           "merge": merge_rep, "smoothing": smooth_rep,
           "control_points": {"used": int(use.sum()), "auto": int((use & (merged.source == "auto")).sum()),
                              "manual": int((use & (merged.source == "manual")).sum()),
                              "check": int(merged.check.sum()),
                              "rejected": len(rejected) - len(merge_rep.get("superseded", [])),
                              "superseded": len(merge_rep.get("superseded", [])),
                              "not_triangulated": int(len(wm.unused)),
                              "distribution_grid_4x3": grid.tolist(),
                              "hull_area_fraction": _hull_fraction(merged.plane[use], st_v)},
           "check_points": chk, "leave_one_out": loo,
           "vertices": {"total": int(mesh.n_vertices), "outside_hull": int(outside.sum()),
                        "in_sparse_triangles": int(sparse.sum()), "sparse_max_edge_m": wm.max_edge,
                        "outside_mosaic": int((~_in_mosaic(px, mos)).sum())},
           "texture": tex_rep, "times_s": times}
    cp = chk.get("error_px") or {}
    log.info("wall: %d control points (%d auto, %d manual), check points median %.2f px; %d of %d vertices outside "
             "the hull", rep["control_points"]["used"], rep["control_points"]["auto"], rep["control_points"]["manual"],
             cp.get("median", float("nan")), int(outside.sum()), mesh.n_vertices)
    return WallResult(mos, frame, ortho, merged, rejected, wm, textured, px, outside, sparse, rep)


def _hull_fraction(P: np.ndarray, V: np.ndarray) -> float:
    from scipy.spatial import ConvexHull, QhullError

    try:
        return float(ConvexHull(P).volume / max(ConvexHull(V).volume, 1e-12))
    except (QhullError, ValueError):
        return 0.0


def _in_mosaic(px: np.ndarray, mos: Mosaic) -> np.ndarray:
    ok = np.isfinite(px).all(1) & (px[:, 0] >= -0.5) & (px[:, 1] >= -0.5) & (px[:, 0] < mos.width - 0.5) & \
        (px[:, 1] < mos.height - 0.5)
    out = np.zeros(len(px), bool)
    q = np.round(px[ok]).astype(int)
    out[np.flatnonzero(ok)] = mos.mask[np.clip(q[:, 1], 0, mos.height - 1), np.clip(q[:, 0], 0, mos.width - 1)]
    return out

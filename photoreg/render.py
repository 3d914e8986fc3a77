"""Intensity renderer: pinhole and panoramic views of a scan, with depth, index and validity maps.

Renders feed photo↔scan matching and resection (called in loops), so they are built for speed:
the per-point and per-pixel passes are compiled (numba, :mod:`photoreg._zkernel`, parallel over
image bands or rows), the image-wide filters are OpenCV calls.

* **Prepared scan** (:func:`prepare_scan`, cached on the scan object): finite points shifted by a
  rounded offset near their median (float64) and stored as float32 (N, 3) in Morton order, cut
  into blocks of 4096 with bounding boxes; per-point spacing and footprint lattice vectors. The
  camera pose is moved into the local frame in float64, so georeferenced coordinates (UTM,
  10⁶ m) lose no precision.
* **Projection**: blocks outside the frustum are skipped; the rest go through one compiled pass
  (float64 transform, OpenCV k1 k2 p1 p2 k3 distortion up to its monotone radius, image and near
  bounds) that also computes the footprints.
* **Footprints**: a point covers the pixels of its footprint: the image of the disk
  ``{α eh + β ev : α² + β² ≤ (0.75 · splat_scale)²}`` spanned by its scan-lattice vectors (grid
  neighbours, or a tangent basis from normals), an ellipse that follows perspective, surface
  slant and scan anisotropy (so grazing silhouettes do not spill), widened to ≥ ½ px as in EWA
  splatting; without a lattice a disk of radius ``0.75 · splat_scale · f · spacing / z``
  (spacing from a voxel-hash density). Radii are capped at ``max_splat_radius``.
* **Z-buffer**: each pixel keeps the minimum int64 key ``(float32 bits of z_eff) << 32 | sample``,
  ``z_eff = z (1 + tol · δ² / (r + ½)²)``: below the depth tolerance the point nearest to the
  pixel wins, a surface nearer by more than the tolerance always wins. A second pass shows, at
  each pixel, the front-surface point nearest to its centre (:func:`_reselect_nearest`).
* **Occlusion safety**: far points must not show through gaps between the points of a near
  surface. A pixel is hidden when along at least 3 of 4 image axes there are clearly nearer
  pixels *on both sides* within a few pixels (one-sided line erosions of the 2×2 min-pooled
  depth). Silhouettes (nearer on one side only) and slopes (nearer on one side, farther on the
  other) survive. With a ``mesh``, the mesh depth (Open3D ray casting) decides visibility
  instead, and pixels of the surface without a point are filled with per-vertex intensity (the
  mesh's own ``intensity`` / colours, or sampled from the nearest scan point; NaN, i.e. empty,
  where the scanner saw nothing near) and get the nearest shown point's index when it is close.
* **Hole filling**: empty pixels inside a morphological closing of the valid mask (holes up to
  about ``2·fill_holes + 1`` px across) take the nearest-depth 8-neighbour's point, iteratively;
  larger empty regions stay empty.

Pixel convention is OpenCV's (``(0, 0)`` the centre of the top-left pixel). The point shown at
a pixel projects within ``radius + 0.5`` px of that pixel centre in the L∞ (Chebyshev) norm
(``Render.radius``; filled pixels add 1 per step).
"""

from __future__ import annotations

import logging
import math
import time
import weakref
from collections import OrderedDict
from dataclasses import dataclass, field

import numpy as np

from .camera import Camera
from .errors import InputError
from .scan import Scan

__all__ = ["Render", "RenderScan", "prepare_scan", "render_pinhole", "render_panorama", "render_grid",
           "normalize_intensity", "NORMALIZE_METHODS"]

log = logging.getLogger(__name__)

NORMALIZE_METHODS = ("percentile", "rank", "clahe", "minmax", None)
_FOOTPRINT = 0.75  # disk radius per projected point spacing: covers a square lattice (≥ 1/√2)
_ANISO = 40.0  # grid lattice vectors more anisotropic than this are across a depth edge


# ============================================================================ result
@dataclass(eq=False)
class Render:
    """One rendered view of a scan.

    ``image`` float32 (H, W) or (H, W, 3) in [0, 1], NaN-free, 0 where empty; ``depth`` float32
    camera z in metres (range from the station for panoramas and grid images), NaN where empty;
    ``index`` int64 index into the scan's points of the point shown, −1 where empty; ``mask`` the
    valid pixels; ``camera`` the camera rendered (None for panoramas and grid images).
    ``radius`` float32: footprint radius (px) of the point shown (the point projects within
    ``radius + 0.5`` px, L∞, of the pixel centre). In mesh mode a few mesh-filled pixels may be
    valid with ``index == -1`` (no scan point near); their depth is the mesh's.
    """

    image: np.ndarray
    depth: np.ndarray
    index: np.ndarray
    mask: np.ndarray
    camera: Camera | None
    radius: np.ndarray | None = None
    kind: str = "pinhole"
    station: np.ndarray | None = None  # 4×4 scanner→world for panoramas / grid images
    stats: dict = field(default_factory=dict)
    _xyz: np.ndarray | None = field(default=None, repr=False)

    @property
    def shape(self) -> tuple[int, int]:
        return self.mask.shape

    @property
    def width(self) -> int:
        return self.mask.shape[1]

    @property
    def height(self) -> int:
        return self.mask.shape[0]

    @property
    def coverage(self) -> float:
        """Fraction of valid pixels."""
        return float(self.mask.mean()) if self.mask.size else 0.0

    @property
    def image_u8(self) -> np.ndarray:
        """The image as uint8 (RGB order for colour renders)."""
        return np.clip(self.image * 255.0 + 0.5, 0, 255).astype(np.uint8)

    def _pixels(self, uv) -> tuple[np.ndarray, np.ndarray]:
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        h, w = self.mask.shape
        with np.errstate(invalid="ignore"):
            ix = np.floor(uv[:, 0] + 0.5)
            iy = np.floor(uv[:, 1] + 0.5)
            ok = (ix >= 0) & (ix < w) & (iy >= 0) & (iy < h)
        flat = np.full(len(uv), -1, np.int64)
        flat[ok] = iy[ok].astype(np.int64) * w + ix[ok].astype(np.int64)
        return flat, ok

    def point_index(self, uv) -> np.ndarray:
        """Index of the scan point shown at pixel coordinates ``uv`` (nearest pixel); −1 where empty."""
        flat, ok = self._pixels(uv)
        out = np.full(len(flat), -1, np.int64)
        out[ok] = self.index.reshape(-1)[flat[ok]]
        return out

    def points(self, uv) -> np.ndarray:
        """(N, 3) float64 world xyz of the scan points shown at ``uv`` (nearest pixel), NaN where empty."""
        idx = self.point_index(uv)
        out = np.full((len(idx), 3), np.nan)
        if self._xyz is not None:
            good = idx >= 0
            out[good] = self._xyz[idx[good]]
        return out

    def surface_points(self, uv) -> np.ndarray:
        """(N, 3) float64 world points on the rendered surface at ``uv``: the pixel's ray at its depth.

        Sub-pixel exact along the ray (unlike :meth:`points`, which returns the nearest scan point).
        """
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        flat, ok = self._pixels(uv)
        d = np.full(len(uv), np.nan)
        d[ok] = self.depth.reshape(-1)[flat[ok]]
        if self.kind == "pinhole" and self.camera is not None:
            return self.camera.unproject(uv, d)
        if self.kind == "panorama" and self.station is not None:
            dirs = panorama_directions(uv, self.width, self.height)
            return (dirs * d[:, None]) @ self.station[:3, :3].T + self.station[:3, 3]  # float64: small
        return self.points(uv)


# ============================================================================ prepared scan
class RenderScan:
    """A scan prepared for rendering: float32 local coordinates (N, 3), spacing, attributes.

    Non-finite points are dropped and the rest are stored in Morton (Z-curve) order of a
    1024³ voxel grid (``ids`` maps local indices back to scan indices), cut into blocks of
    4096 consecutive points with bounding boxes: a render projects only the blocks inside the
    camera's frustum, and neighbouring points write neighbouring pixels (cache-friendly
    z-buffer). Build with :func:`prepare_scan` (cached per scan object).
    """

    def __init__(self, scan: Scan, offset=None):
        if not isinstance(scan, Scan):
            raise InputError(f"expected a Scan, got {type(scan).__name__}", field="scan")
        self.scan = scan
        self._xyz_ref = weakref.ref(scan.xyz)
        n_all = len(scan.xyz)
        if n_all == 0:
            raise InputError("scan has no points; nothing to render", path=scan.source or None, field="xyz")
        finite = np.isfinite(scan.xyz).all(axis=1)
        n_bad = n_all - int(finite.sum())
        if n_bad == n_all:
            raise InputError("scan has no finite point coordinates (all NaN/inf)", path=scan.source or None,
                             field="xyz")
        if n_bad:
            log.warning("scan %s: %d of %d points have non-finite coordinates; they are not rendered",
                        scan.name or scan.source or "", n_bad, n_all)
            self.ids = np.flatnonzero(finite).astype(np.int64)
            xyz = scan.xyz[finite]
        else:
            self.ids = None
            xyz = scan.xyz
        if offset is None:
            sub = xyz[:: max(1, len(xyz) // 20000)]
            offset = np.round(np.median(sub, axis=0))
        self.offset = np.asarray(offset, dtype=np.float64).reshape(3)
        local = np.ascontiguousarray((xyz - self.offset).astype(np.float32))
        del xyz
        self.n = len(local)
        self.blocks = None  # (starts (B+1,), lo (B, 3), hi (B, 3)) of Morton-ordered point blocks
        if self.n >= 4 * _BLOCK:
            order = _morton_order(local)
            local = _take_rows(local, order)
            self.ids = order if self.ids is None else self.ids[order]
            starts = np.arange(0, self.n + _BLOCK, _BLOCK)
            starts[-1] = self.n
            starts = np.unique(starts)
            self.blocks = (starts, np.minimum.reduceat(local, starts[:-1], axis=0),
                           np.maximum.reduceat(local, starts[:-1], axis=0))
        self.local = local
        self._spacing: np.ndarray | None = None
        self._basis = None
        self._tree = None
        self._attr_cache: dict = {}
        self._padded: dict = {}

    def __reduce__(self):  # a pickled scan carries no render cache (it is rebuilt on demand)
        return (_no_cache, ())

    # ------------------------------------------------------------------ helpers
    def original_index(self, j: np.ndarray) -> np.ndarray:
        """Scan indices of local point indices ``j`` (−1 kept)."""
        j = np.asarray(j)
        if self.ids is None:
            return j.astype(np.int64, copy=False)
        from . import _zkernel

        return _zkernel.take(self.ids, j, -1)

    def _take(self, arr):
        return arr if self.ids is None else arr[self.ids]

    def padded(self, vals: np.ndarray) -> np.ndarray:
        """``vals`` with one zero row appended (the gather sentinel of empty pixels).

        Cached for the scan's own attributes (from :meth:`values`), rebuilt for caller arrays.
        """
        hit = self._padded.get(id(vals))
        if hit is not None and hit[0] is vals:
            return hit[1]
        out = np.zeros((len(vals) + 1,) + vals.shape[1:], np.float32)
        out[:-1] = vals
        if any(v[0] is vals for v in self._attr_cache.values()):
            self._padded[id(vals)] = (vals, out)
        return out

    def _geometry(self) -> None:
        t0 = time.perf_counter()
        s = basis = None
        if self.scan.grid is not None and self.scan.grid_shape is not None:
            res = _grid_geometry(self.local, self._take(self.scan.grid), self.scan.grid_shape)
            if res is not None:
                s, basis = res
        if s is None:
            s = _spacing_hash(self.local)
        if basis is None and self.scan.normals is not None:
            basis = _normal_basis(self._take(self.scan.normals), s)
        self._spacing = s
        self._basis = basis
        log.debug("spacing of %d points: median %.4g m, footprint basis %s (%.2f s)", self.n,
                  float(np.median(s[::97])), "yes" if basis is not None else "no", time.perf_counter() - t0)

    @property
    def spacing(self) -> np.ndarray:
        """Per-point local sampling distance (metres, float32): 1/√(surface density)."""
        if self._spacing is None:
            self._geometry()
        return self._spacing

    @property
    def basis(self):
        """Per-point lattice vectors ``(eh, ev, ok)`` (float32 (N, 3) ×2, bool (N,)) or None.

        From the scan grid (the shorter of the vectors to the two neighbours along each grid
        axis), or a tangent basis × spacing from the scan's normals. Splat footprints are the
        projections of ``{α eh + β ev : α² + β² ≤ 0.75²}`` (ellipses). None: isotropic disks.
        """
        if self._spacing is None:
            self._geometry()
        return self._basis

    def tree(self):
        from scipy.spatial import cKDTree

        if self._tree is None:
            self._tree = cKDTree(self.local, balanced_tree=False, compact_nodes=False)
        return self._tree

    def values(self, attribute) -> tuple[np.ndarray, str]:
        """Raw per-point values (N,) or (N, 3) float32 for ``attribute`` and its kind."""
        if isinstance(attribute, str):
            key = attribute
            if key in self._attr_cache:
                return self._attr_cache[key]
            scan = self.scan
            if key == "intensity":
                if scan.intensity is None:
                    if scan.rgb is None:  # geometry only: depth, index map and mask are still what was asked
                        log.warning("scan %s has no intensity and no colour: the image is uniform (depth, index "
                                    "map and mask are rendered)", scan.name or scan.source or "")
                        v = np.ones(len(scan.xyz), np.float32), "none"
                        self._attr_cache[key] = v
                        return v
                    log.warning("scan %s has no intensity; rendering the luminance of its colours",
                                scan.name or scan.source or "")
                    rgb = self._take(scan.rgb).astype(np.float32)
                    v = (rgb[:, 0] * 0.299 + rgb[:, 1] * 0.587 + rgb[:, 2] * 0.114).astype(np.float32), "gray8"
                else:
                    v = self._take(scan.intensity).astype(np.float32, copy=False), "intensity"
            elif key in ("rgb", "color", "colour"):
                if scan.rgb is None:
                    raise InputError("scan has no colour (rgb) to render; use attribute='intensity'",
                                     path=scan.source or None, field="rgb")
                v = self._take(scan.rgb).astype(np.float32), "rgb8"
            else:
                raise InputError(f"unknown attribute {attribute!r}; expected 'intensity', 'rgb' or a per-point "
                                 "array", field="attribute")
            self._attr_cache[key] = v
            return v
        arr = np.asarray(attribute)
        if arr.ndim == 0 or arr.shape[0] != len(self.scan.xyz) or arr.ndim > 2 or (arr.ndim == 2 and
                                                                                    arr.shape[1] not in (1, 3)):
            raise InputError(f"attribute array has shape {arr.shape}; expected ({len(self.scan.xyz)},) or "
                             f"({len(self.scan.xyz)}, 3)", field="attribute")
        if arr.ndim == 2 and arr.shape[1] == 1:
            arr = arr[:, 0]
        kind = "rgb8" if arr.ndim == 2 and arr.dtype == np.uint8 else "array"
        return self._take(arr).astype(np.float32, copy=False), kind


_BLOCK = 4096


def _part1by2(x: np.ndarray) -> np.ndarray:
    """Spread the low 10 bits of x so that there are two zero bits between each (Morton code)."""
    x = x.astype(np.uint64) & np.uint64(0x3FF)
    x = (x | (x << np.uint64(16))) & np.uint64(0x030000FF)
    x = (x | (x << np.uint64(8))) & np.uint64(0x0300F00F)
    x = (x | (x << np.uint64(4))) & np.uint64(0x030C30C3)
    x = (x | (x << np.uint64(2))) & np.uint64(0x09249249)
    return x


def _morton_order(local: np.ndarray) -> np.ndarray:
    """Permutation sorting points by the Morton code of their cell in a 1024³ grid of the bounds."""
    lo = local.min(axis=0)
    ext = float(np.max(local.max(axis=0) - lo))
    scale = 1023.0 / ext if ext > 0 else 0.0
    code = np.zeros(len(local), np.uint64)
    for a in range(3):
        c = ((local[:, a] - lo[a]) * np.float32(scale)).astype(np.uint32)
        code |= _part1by2(c) << np.uint64(a)
    return np.argsort(code.astype(np.uint32))


_CACHE_ATTR = "_photoreg_render_cache"


def _no_cache():
    return None


def prepare_scan(scan, *, refresh: bool = False) -> RenderScan:
    """The :class:`RenderScan` of ``scan``, cached on the scan object (``refresh`` rebuilds it).

    The cache lives as long as the scan (no global registry) and notices a replaced
    ``scan.xyz`` array, not in-place edits of it: pass ``refresh=True`` after modifying
    coordinates in place.
    """
    if isinstance(scan, RenderScan):
        return scan
    if not isinstance(scan, Scan):
        raise InputError(f"expected a Scan, got {type(scan).__name__}", field="scan")
    rs = getattr(scan, "__dict__", {}).get(_CACHE_ATTR)
    if isinstance(rs, RenderScan) and not refresh and rs.scan is scan and rs._xyz_ref() is scan.xyz:
        return rs
    rs = RenderScan(scan)
    try:
        object.__setattr__(scan, _CACHE_ATTR, rs)
    except AttributeError:  # a Scan subclass with __slots__: no caching
        pass
    return rs


# ============================================================================ spacing
def _grid_geometry(local: np.ndarray, grid: np.ndarray, shape):
    """(spacing, (eh, ev, ok)) from grid neighbours, or None when the grid is too sparse.

    Along each grid axis a point takes the shorter of the vectors to its two neighbours (robust to a
    depth edge on one side); a vector more than 40× longer than the other axis' is across an edge
    (``ok`` False: isotropic fallback). Spacing is √|eh × ev| where ``ok``, else the shorter length.
    """
    rows, cols = int(shape[0]), int(shape[1])
    n = len(local)
    if rows <= 0 or cols <= 0 or rows * cols > 4 * n + 1000:  # very sparse grid: not informative
        return None
    valid = (grid[:, 0] >= 0) & (grid[:, 0] < rows) & (grid[:, 1] >= 0) & (grid[:, 1] < cols)
    cell = np.where(valid, grid[:, 0].astype(np.int64) * cols + grid[:, 1], -1)
    vi = np.flatnonzero(valid)
    cell_v = cell[vi]
    if len(vi) == n == rows * cols and np.array_equal(cell_v, np.arange(n)):
        G = local.reshape(rows, cols, 3)  # dense and in row order already
    else:
        G = np.full((rows * cols, 3), np.nan, np.float32)  # dense (row, column) image of the coordinates
        _put_rows(G, cell_v, _take_rows(local, vi))
        G = G.reshape(rows, cols, 3)
    out = []
    for axis in (1, 0):
        D = np.diff(G, axis=axis)  # vector from each cell to its next neighbour along the axis
        with np.errstate(invalid="ignore"):
            L = np.sqrt(np.einsum("...k,...k->...", D, D))
        L[~np.isfinite(L)] = np.inf
        shape = (rows, cols)
        E = np.zeros((rows, cols, 3), np.float32)
        LE = np.full(shape, np.inf, np.float32)
        fw = (slice(None), slice(0, cols - 1)) if axis == 1 else (slice(0, rows - 1), slice(None))
        bw = (slice(None), slice(1, cols)) if axis == 1 else (slice(1, rows), slice(None))
        E[fw] = D
        LE[fw] = L
        Lb = np.full(shape, np.inf, np.float32)
        Lb[bw] = L
        use_b = Lb < LE
        Eb = np.zeros((rows, cols, 3), np.float32)
        Eb[bw] = D
        E = np.where(use_b[..., None], Eb, E)
        LE = np.minimum(LE, Lb)
        del D, L, Eb, Lb, use_b
        e_pts = np.zeros((n, 3), np.float32)
        l_pts = np.full(n, np.inf, np.float32)
        _put_rows(e_pts, vi, _take_rows(E.reshape(-1, 3), cell_v))
        l_pts[vi] = LE.reshape(-1).take(cell_v)
        out.append((e_pts, l_pts))
        del E, LE
    del G
    (eh, lh), (ev, lv) = out
    if not (np.isfinite(lh) | np.isfinite(lv)).any():
        return None
    with np.errstate(invalid="ignore"):
        ok = np.isfinite(lh) & np.isfinite(lv) & (lh <= _ANISO * lv) & (lv <= _ANISO * lh) & (lh > 0) & (lv > 0)
    c0 = eh[:, 1] * ev[:, 2] - eh[:, 2] * ev[:, 1]
    c1 = eh[:, 2] * ev[:, 0] - eh[:, 0] * ev[:, 2]
    c2 = eh[:, 0] * ev[:, 1] - eh[:, 1] * ev[:, 0]
    area = np.sqrt(c0 * c0 + c1 * c1 + c2 * c2)
    del c0, c1, c2
    short = np.fmin(lh, lv)
    with np.errstate(invalid="ignore"):
        s = np.where(ok, np.sqrt(area), short).astype(np.float32)
        ok &= s > 0.2 * short  # lattice vectors nearly parallel: not a usable basis
    good = np.isfinite(s) & (s > 0)
    if not good.any():
        return None
    s[~good] = np.median(s[good])
    cap = 4.0 * float(np.percentile(s[good][:: max(1, int(good.sum()) // 100000)], 90))
    np.minimum(s, cap, out=s)
    bad = np.flatnonzero(~ok)
    eh[bad] = 0
    ev[bad] = 0
    return s, (eh, ev, ok)


def _normal_basis(normals: np.ndarray, s: np.ndarray):
    """Tangent lattice vectors (spacing × orthonormal tangents) from per-point normals."""
    nrm = normals.astype(np.float32)
    ln = np.sqrt(np.einsum("ij,ij->i", nrm, nrm))
    ok = np.isfinite(ln) & (ln > 1e-6)
    nrm = nrm / np.where(ok, ln, 1)[:, None]
    a = np.zeros_like(nrm)
    a[np.arange(len(nrm)), np.where(np.abs(nrm[:, 0]) < 0.9, 0, 1)] = 1.0
    t1 = np.cross(nrm, a)
    t1 /= np.maximum(np.sqrt(np.einsum("ij,ij->i", t1, t1)), 1e-12)[:, None]
    t2 = np.cross(nrm, t1)
    eh = (t1 * s[:, None]).astype(np.float32)
    ev = (t2 * s[:, None]).astype(np.float32)
    eh[~ok] = 0
    ev[~ok] = 0
    return eh, ev, ok


def _spacing_hash(local: np.ndarray) -> np.ndarray:
    """Per-point spacing 1/√(surface density) from voxel-hash counts over 3×3×3 voxel blocks.

    A global spacing from a subsample's nearest neighbours sets the voxel size (≈ 3.5 spacings);
    the density of each voxel is its block's count over the block's cross-section area.
    """
    from scipy.spatial import cKDTree

    n = len(local)
    if n < 8:
        ext = float(np.max(local.max(axis=0) - local.min(axis=0))) if n > 1 else 1.0
        return np.full(n, max(ext, 1e-3), np.float32)
    rng = np.random.default_rng(12345)
    m = min(n, 20000)
    sample = np.sort(rng.choice(n, m, replace=False)) if m < n else np.arange(n)
    sp = local[sample].astype(np.float64)
    d, _ = cKDTree(sp).query(sp, k=2)
    dn = d[:, 1]
    dn = dn[dn > 0]
    if not len(dn):
        return np.full(n, 1e-3, np.float32)
    # median NN distance of a 2-D Poisson sample of density ρq is 0.47/√(ρq); spacing = 1/√ρ
    s0 = float(np.median(dn)) * math.sqrt(m / n) / 0.47
    h = 3.5 * s0
    lo = local.min(axis=0)
    ijk = np.empty((3, n), np.int64)
    for a in range(3):
        ijk[a] = ((local[:, a] - lo[a]) / h).astype(np.int64)
    n_slots = 1 << max(10, int(math.ceil(math.log2(max(16, n // 2)))))  # ≈ 6 points per voxel: load ≤ 1/3
    mask = n_slots - 1
    p1, p2, p3 = 73856093, 19349663, 83492791

    def hsh(i, j, k):
        return ((i * p1) ^ (j * p2) ^ (k * p3)) & mask

    slot = hsh(ijk[0], ijk[1], ijk[2])
    counts = np.bincount(slot, minlength=n_slots).astype(np.float32)
    occ = np.flatnonzero(counts)
    rep = np.zeros((3, n_slots), np.int32 if int(ijk.max()) < 2**31 - 2 else np.int64)
    rep[:, slot] = ijk  # a representative voxel per slot (collisions: any of them)
    ri, rj, rk = (rep[a, occ].astype(np.int64) for a in range(3))
    block = np.zeros(len(occ), np.float32)
    for di in (-1, 0, 1):
        for dj in (-1, 0, 1):
            for dk in (-1, 0, 1):
                qi, qj, qk = ri + di, rj + dj, rk + dk
                hq = hsh(qi, qj, qk)
                same = (rep[0, hq] == qi) & (rep[1, hq] == qj) & (rep[2, hq] == qk)  # not a colliding voxel
                block += np.where(same, counts[hq], np.float32(0))
    side = 3.0 * h
    s_occ = side * np.sqrt(1.15 / np.maximum(block, 1.0))
    s_slot = np.zeros(n_slots, np.float32)
    s_slot[occ] = s_occ
    s = s_slot[slot]
    # isolated points (tiny counts) would get huge footprints: cap at 4× the global spacing
    return np.minimum(s, 4.0 * s0).astype(np.float32)


# ============================================================================ normalization
def normalize_intensity(values, method="percentile", mask=None, *, lo: float = 1.0, hi: float = 99.0,
                        clip_limit: float = 2.0, tiles: int = 8) -> np.ndarray:
    """Map values to float32 [0, 1]: percentile stretch, rank equalization, CLAHE, min–max or none.

    ``values`` (…) or (H, W, 3); ``mask`` (bool, the values' shape or (H, W) for colour) selects
    the values that define the mapping; elsewhere (and at NaN) the result is 0. ``"percentile"``
    stretches [p_lo, p_hi] linearly; ``"rank"`` equalizes by rank (exact for ≤ 200k values, on a
    subsample above); ``"clahe"`` (2-D images only) is OpenCV CLAHE after a percentile stretch
    (colour: on the L channel of Lab); ``"minmax"`` stretches [min, max]; ``None`` only clips to
    [0, 1]. Colour values are stretched with one mapping for all channels.
    """
    if method not in NORMALIZE_METHODS:
        raise InputError(f"unknown normalization {method!r}; expected one of {NORMALIZE_METHODS}",
                         field="normalize")
    v = np.asarray(values, dtype=np.float32)
    colour = v.ndim == 3 and v.shape[2] == 3
    fin = np.isfinite(v).all(axis=2) if colour else np.isfinite(v)
    m = fin if mask is None else (np.asarray(mask, dtype=bool) & fin)
    out = np.zeros(v.shape, np.float32)
    if not m.any():
        return out
    if method == "clahe":
        if v.ndim not in (2, 3) or (v.ndim == 3 and not colour):
            raise InputError(f"CLAHE needs a 2-D image, got values of shape {v.shape}", field="normalize")
        return _clahe(v, m, lo, hi, clip_limit, tiles)
    step = max(1, int(np.count_nonzero(m)) // 400_000)  # the mapping is estimated on ≈ 400 k values
    mf = m.reshape(-1)
    vf = v.reshape(len(mf), -1) if colour else v.reshape(-1)
    flat = (vf[::step][mf[::step]] if step > 1 else vf[mf]).reshape(-1)  # (K,) or (K·3,): a subsample
    if not flat.size:
        flat = vf[mf].reshape(-1)
    if method is None:
        res = np.clip(np.nan_to_num(v, nan=0.0), 0.0, 1.0)
    elif method == "rank":
        res = _rank(v, flat)
    else:
        sub = flat[:: max(1, flat.size // 1_000_000)]
        if method == "minmax":
            mm = m[..., None] if colour else m
            a = float(np.min(v, where=mm, initial=np.inf))
            b = float(np.max(v, where=mm, initial=-np.inf))
        else:
            a, b = (float(x) for x in np.percentile(sub, [lo, hi]))
        if not b > a:
            a, b = float(flat.min()), float(flat.max())
        if b > a:
            res = (v - np.float32(a)) * np.float32(1.0 / (b - a))
            np.maximum(res, np.float32(0), out=res)
            np.minimum(res, np.float32(1), out=res)
        else:
            res = np.full(v.shape, 0.5, np.float32)
    return np.where(m[..., None] if colour else m, res, np.float32(0)).astype(np.float32, copy=False)


def _rank(v: np.ndarray, flat: np.ndarray) -> np.ndarray:
    sub = flat[:: max(1, flat.size // 200_000)]
    xs, inv, cnt = np.unique(sub, return_inverse=True, return_counts=True)
    if len(xs) == 1:
        return np.full(v.shape, 0.5, np.float32)
    ends = np.cumsum(cnt)
    mid_rank = (ends - 0.5 * cnt) / float(len(sub))  # mid-rank of ties, in (0, 1)
    ys = (mid_rank - mid_rank[0]) / (mid_rank[-1] - mid_rank[0])
    res = np.interp(np.nan_to_num(v, nan=float(xs[0])), xs, ys).astype(np.float32)
    return res


def _clahe(v, m, lo, hi, clip_limit, tiles) -> np.ndarray:
    import cv2

    colour = v.ndim == 3
    base = normalize_intensity(v, "percentile", m, lo=lo, hi=hi)
    if colour:
        lab = cv2.cvtColor(base, cv2.COLOR_RGB2Lab)
        L = lab[:, :, 0] / 100.0
    else:
        L = base
    fillv = float(np.median(L[m][:: max(1, int(m.sum()) // 200000)]))
    Lf = np.where(m, L, fillv)
    L16 = np.clip(Lf * 65535.0 + 0.5, 0, 65535).astype(np.uint16)
    cl = cv2.createCLAHE(clipLimit=float(clip_limit), tileGridSize=(int(tiles), int(tiles)))
    Lo = cl.apply(L16).astype(np.float32) / 65535.0
    if colour:
        lab[:, :, 0] = Lo * 100.0
        res = np.clip(cv2.cvtColor(lab, cv2.COLOR_Lab2RGB), 0.0, 1.0)
    else:
        res = Lo
    out = np.zeros(v.shape, np.float32)
    out[m] = res[m]
    return out


def _prescale(vals: np.ndarray, kind: str, scan: Scan, method) -> np.ndarray:
    """Fixed (view-independent) scaling used with ``normalize=None``."""
    if method is not None:
        return vals
    if kind in ("rgb8", "gray8"):
        return vals * np.float32(1 / 255.0)
    if kind == "intensity" and scan.intensity_range is not None:
        a, b = scan.intensity_range
    else:
        fin = vals[np.isfinite(vals)]
        if not fin.size:
            return vals
        a, b = float(fin.min()), float(fin.max())
    if b > a:
        return (vals - np.float32(a)) * np.float32(1.0 / (b - a))
    return vals


# ============================================================================ z-buffer core
def _zbuffer(u, v, z, r, width, height, tol, *, q=None, wrap=False):
    """Splat points into a z-buffer; returns (sample row per pixel (H·W), ``len(z)`` where empty; n_samples).

    ``u, v`` float32 pixel coordinates already inside the image, ``z`` > 0 depth, ``r`` float32
    footprint (bounding) radius in pixels or None; ``q = (qa, qb, qc)``: elliptical footprints
    ``qa dx² + qb dx dy + qc dy² ≤ 1`` inside the bounding disk. A pixel keeps the sample with the
    smallest ``(z_eff, row)``, ``z_eff = z (1 + tol δ² / (r + ½)²)`` (compiled kernel,
    :mod:`photoreg._zkernel`).
    """
    from . import _zkernel

    return _zkernel.splat(u, v, z, r, q, tol, width, height, wrap)


def _line_kernels(R: int):
    ks = []
    for dx, dy in ((1, 0), (0, 1), (1, 1), (1, -1)):
        pair = []
        for sgn in (1, -1):
            k = np.zeros((2 * R + 1, 2 * R + 1), np.uint8)
            for s in range(R + 1):
                k[R + sgn * s * dy, R + sgn * s * dx] = 1
            pair.append(k)
        ks.append(pair)
    return ks


def _occluded(depth: np.ndarray, R: int, rel: float) -> np.ndarray:
    """Pixels with clearly nearer pixels on both sides along ≥ 3 of 4 axes within R px.

    For R ≥ 3 the directional minima are taken on the 2×2 min-pooled depth (cells 1…⌈R/2⌉ away,
    the pixel's own cell excluded); cells whose deepest pixel passes are then checked per pixel.
    """
    import cv2

    inf = float("inf")
    H, W = depth.shape
    c = np.float32(1.0 / (1.0 + rel))
    if R < 3:
        thr = depth * c
        count = np.zeros(depth.shape, np.uint8)
        for kp, kn in _line_kernels(R):
            ep = cv2.erode(depth, kp, anchor=(R, R), borderType=cv2.BORDER_CONSTANT, borderValue=inf)
            en = cv2.erode(depth, kn, anchor=(R, R), borderType=cv2.BORDER_CONSTANT, borderValue=inf)
            count += (ep < thr) & (en < thr)
        return (count >= 3) & np.isfinite(depth)
    H2, W2 = (H + 1) // 2, (W + 1) // 2
    d = np.full((2 * H2, 2 * W2), np.inf, np.float32)
    d[:H, :W] = depth
    dmin = np.minimum(np.minimum(d[0::2, 0::2], d[0::2, 1::2]), np.minimum(d[1::2, 0::2], d[1::2, 1::2]))
    dz = np.where(np.isfinite(d), d, np.float32(0))
    dmax = np.maximum(np.maximum(dz[0::2, 0::2], dz[0::2, 1::2]), np.maximum(dz[1::2, 0::2], dz[1::2, 1::2]))
    R2 = (R + 1) // 2
    thr = dmax * c
    count = np.zeros((H2, W2), np.uint8)
    maps = []
    for kp, kn in _line_kernels(R2):
        kp = kp.copy()
        kn = kn.copy()
        kp[R2, R2] = 0  # exclude the pixel's own cell
        kn[R2, R2] = 0
        ep = cv2.erode(dmin, kp, anchor=(R2, R2), borderType=cv2.BORDER_CONSTANT, borderValue=inf)
        en = cv2.erode(dmin, kn, anchor=(R2, R2), borderType=cv2.BORDER_CONSTANT, borderValue=inf)
        count += (ep < thr) & (en < thr)
        maps.append((ep, en))
    cells = np.flatnonzero(count >= 3)
    out = np.zeros(H * W, bool)
    if not len(cells):
        return out.reshape(H, W)
    cy, cx = np.divmod(cells, W2)
    for oy in (0, 1):
        for ox in (0, 1):
            py = 2 * cy + oy
            px = 2 * cx + ox
            inside = (py < H) & (px < W)
            py, px, cc = py[inside], px[inside], cells[inside]
            dp = depth[py, px] * c
            cnt = np.zeros(len(cc), np.uint8)
            for ep, en in maps:
                cnt += (ep.reshape(-1)[cc] < dp) & (en.reshape(-1)[cc] < dp)
            hit = (cnt >= 3) & np.isfinite(dp)
            out[py[hit] * W + px[hit]] = True
    return out.reshape(H, W)


def _fill_holes(jbuf: np.ndarray, depth: np.ndarray, rad: np.ndarray, width: int, height: int, steps: int,
                region: np.ndarray | None = None) -> int:
    """Fill small holes in place from the nearest-depth 8-neighbour, ``steps`` times. Returns count."""
    import cv2

    valid = jbuf >= 0
    if steps <= 0 or valid.all() or not valid.any():
        return 0
    k = 2 * steps + 1
    closed = cv2.morphologyEx(valid.reshape(height, width).astype(np.uint8), cv2.MORPH_CLOSE,
                              cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k)))
    holes = (closed.reshape(-1) > 0) & ~valid
    if region is not None:
        holes &= region
    from . import _zkernel

    return _zkernel.fill(np.flatnonzero(holes), jbuf, depth, rad, width, height, steps)


def _reselect_nearest(rows: np.ndarray, u, v, z, r, sel, width: int, height: int, tol: float, R: int = 2):
    """Among the front-surface points near each pixel, show the one that projects closest to it.

    The z-buffer lets the nearest sample win within a footprint; on a slanted surface that is
    systematically the point on the near side, which shifts the rendered texture by a good part
    of a footprint (measured: 0.6 px on the synthetic grotto at 4 px per scan point). Here each
    pixel looks at the points shown within ``R`` px whose depth is within ``tol`` of its own and
    whose footprint covers it, and takes the one nearest to its centre: the image becomes the
    Voronoi image of the visible points, unbiased. Depth and index follow the chosen point.
    Returns (local point index, depth, radius) per pixel, as :func:`_decode`.
    """
    from . import _zkernel

    return _zkernel.reselect(rows, u, v, z, r, sel, width, height, tol, R)


def _decode(rows: np.ndarray, z: np.ndarray, r: np.ndarray | None, sel: np.ndarray):
    """Sample row per pixel (``len(z)``: empty) → (local point index (−1), depth (inf), radius (0)) per pixel."""
    from . import _zkernel

    jdt = np.int32 if len(sel) == 0 or int(sel[-1]) < 2**31 - 1 else np.int64
    jbuf = _zkernel.take(sel.astype(jdt, copy=False), rows, -1)
    depth = _zkernel.take(np.asarray(z, np.float32), rows, np.inf)
    rad = _zkernel.take(np.asarray(r, np.float32), rows, 0) if r is not None else np.zeros(rows.shape, np.float32)
    return jbuf, depth, rad


def _auto_occlusion_radius(rad: np.ndarray, jbuf: np.ndarray) -> int:
    step = max(1, rad.size // 200_000)
    rs_, js_ = rad[::step], jbuf[::step]
    rv = rs_[js_ >= 0]
    if not rv.size:
        return 2
    med = float(np.median(rv))
    return int(np.clip(math.ceil(2.0 * med + 1.0), 2, 8))


def _finish(rs: RenderScan, vals: np.ndarray, kind: str, jbuf: np.ndarray, depth: np.ndarray, rad: np.ndarray,
            width: int, height: int, normalize, extra_img=None):
    """Gather values, normalize, assemble the output arrays."""
    from . import _zkernel

    have = jbuf >= 0
    colour = vals.ndim == 2
    if colour:
        raw = _take_rows(rs.padded(vals), np.where(have, jbuf, len(vals)))
    else:
        raw = _zkernel.take(np.asarray(vals, np.float32), jbuf, 0)
    valid = have
    if extra_img is not None:
        fill_vals, fill_mask = extra_img
        fi = np.flatnonzero(fill_mask)
        good = np.isfinite(fill_vals).all(axis=1) if fill_vals.ndim == 2 else np.isfinite(fill_vals)
        raw[fi[good]] = fill_vals[good]
        valid = have.copy()
        valid[fi[good]] = True
        drop = fi[~good]
        if len(drop):  # unknown values (no scan point near the surface): leave empty
            valid[drop] = False
            jbuf[drop] = -1
    raw = raw.reshape((height, width, 3) if colour else (height, width))
    vmask = valid.reshape(height, width)
    raw = _prescale(raw, kind, rs.scan, normalize)
    image = normalize_intensity(raw, normalize, vmask)
    dep = np.where(vmask, depth.reshape(height, width), np.float32(np.nan))
    if extra_img is not None:
        jbuf[~valid] = -1
    index = rs.original_index(jbuf).reshape(height, width)
    rad2 = np.where(vmask, rad.reshape(height, width), np.float32(0))
    return image, dep, index, vmask, rad2


#: the largest image rendered, in pixels (a render's buffers take a few tens of bytes a pixel: ~10 GB here)
MAX_RENDER_PIXELS = 250_000_000


def check_render_size(width: int, height: int, *, path=None, field: str = "width/height") -> None:
    """A render of ``width`` × ``height`` pixels is possible: positive, at most :data:`MAX_RENDER_PIXELS`."""
    if width <= 0 or height <= 0:
        raise InputError(f"image size must be positive, got {width}×{height}", path=path, field=field)
    if width * height > MAX_RENDER_PIXELS:
        raise InputError(f"a {width}×{height} render is {width * height / 1e6:.4g} megapixels; at most "
                         f"{MAX_RENDER_PIXELS / 1e6:.0f} are rendered: give a smaller size", path=path, field=field)


# ============================================================================ pinhole
def _check_camera(camera):
    if not isinstance(camera, Camera):
        raise InputError(f"expected a Camera, got {type(camera).__name__}", field="camera")
    for k in ("R", "t", "dist"):
        if not np.isfinite(getattr(camera, k)).all():
            raise InputError(f"camera {camera.name!r} has non-finite values in {k}", field=k)
    check_render_size(camera.width, camera.height)


def _normalized_bounds(camera: Camera, margin: float = 2.0):
    """Conservative box of normalized (undistorted) coordinates of the image, or None."""
    w, h = camera.width, camera.height
    n = 64
    us = np.linspace(-0.5 - margin, w - 0.5 + margin, n)
    vs = np.linspace(-0.5 - margin, h - 0.5 + margin, n)
    border = np.concatenate([np.stack([us, np.full(n, vs[0])], 1), np.stack([us, np.full(n, vs[-1])], 1),
                             np.stack([np.full(n, us[0]), vs], 1), np.stack([np.full(n, us[-1]), vs], 1)])
    xy = camera.pixels_to_normalized(border)
    if not np.isfinite(xy).all():
        return None
    lo = xy.min(axis=0)
    hi = xy.max(axis=0)
    pad = 0.05 * (hi - lo)
    return lo - pad, hi + pad


def _rotate(X: np.ndarray, R, t=None) -> np.ndarray:
    """``X @ R.T + t`` for float32 (N, 3) rows via ``cv2.transform`` (numpy's matmul of an (N, 3)
    array by a 3×3 one is orders of magnitude slower here)."""
    import cv2

    M = np.zeros((3, 4))
    M[:, :3] = R
    if t is not None:
        M[:, 3] = t
    X = np.ascontiguousarray(X, dtype=np.float32)
    return cv2.transform(X.reshape(-1, 1, 3), M).reshape(-1, 3)


def _take_rows(a: np.ndarray, idx) -> np.ndarray:
    """``a[idx]`` for a C-contiguous (N, k) array, via a void view (one memcpy per row: 3–4× faster)."""
    a = np.ascontiguousarray(a)
    v = a.view(np.dtype((np.void, a.dtype.itemsize * a.shape[1]))).reshape(-1)
    return v.take(idx).view(a.dtype).reshape(-1, a.shape[1])


def _put_rows(dst: np.ndarray, idx, src: np.ndarray) -> None:
    """``dst[idx] = src`` for C-contiguous (N, k) arrays of one dtype (void views)."""
    vt = np.dtype((np.void, dst.dtype.itemsize * dst.shape[1]))
    dst.view(vt).reshape(-1)[idx] = np.ascontiguousarray(src, dtype=dst.dtype).view(vt).reshape(-1)


def _project_pinhole(rs: RenderScan, camera: Camera, near: float, splat: bool = False, splat_scale: float = 1.0,
                     max_splat_radius: float = 8.0):
    """(sel, u, v, z, r, q) of the points inside the image (float32, local point indices ``sel``).

    Blocks outside the frustum are culled; the rest are projected (with distortion, dropping
    points beyond its monotone radius) by one compiled pass that also computes the footprints
    when ``splat``: bounding radii ``r = 0.75 · splat_scale · f · spacing / z`` and, with a lattice
    basis, the footprint ellipses ``q = (qa, qb, qc)``: the image of the disk
    ``{α eh + β ev : |(α, β)| ≤ 0.75 · splat_scale}`` under the projection's Jacobian
    (``δᵀ S⁻¹ δ ≤ 1``, ``S = A Aᵀ + ¼ I``: the ¼ px² keeps thin ellipses ≥ ½ px wide, as in EWA
    splatting; ellipses only from 1.5 px, below which the isotropic disk is as good), shrunk to
    ``max_splat_radius`` when larger. ``r`` and ``q`` are None without ``splat`` (resp. a basis).
    """
    from . import _zkernel

    R = camera.R
    t_loc = camera.t + R @ rs.offset
    w, h = camera.width, camera.height
    dist = camera.has_distortion
    if dist:
        box = _normalized_bounds(camera)
        nb = None if box is None else (box[0][0], box[1][0], box[0][1], box[1][1])
        rmax = camera.monotone_radius()
    else:
        nb = ((-0.5 - camera.cx) / camera.fx, (w - 0.5 - camera.cx) / camera.fx,
              (-0.5 - camera.cy) / camera.fy, (h - 0.5 - camera.cy) / camera.fy)
        rmax = math.inf
    P = np.concatenate([R, t_loc[:, None]], axis=1)
    runs = _visible_runs(rs, R, t_loc, nb, near)
    basis = rs.basis if splat else None
    return _zkernel.project(rs.local, runs, P, (camera.fx, camera.fy, camera.cx, camera.cy),
                            np.asarray(camera.dist, np.float64) if dist else None,
                            rmax * rmax if math.isfinite(rmax) else math.inf, w, h, near,
                            spacing=rs.spacing if splat else None, basis=basis,
                            kfoot=_FOOTPRINT * splat_scale, rmax_splat=max_splat_radius)


def _visible_runs(rs: RenderScan, R, t_loc, nb, near):
    """Index ranges [s0, s1) of the point blocks that may be inside the frustum.

    ``nb = (xmin, xmax, ymin, ymax)`` bounds of normalized image coordinates (None: near plane
    only). A block is culled when all 8 corners of its box are outside one frustum plane.
    """
    if rs.blocks is None:
        return [(0, rs.n)]
    starts, lo, hi = rs.blocks
    B = len(lo)
    corners = np.empty((B, 8, 3), np.float32)
    for k in range(8):
        corners[:, k] = np.where([(k >> a) & 1 for a in range(3)], hi, lo)
    Xc = _rotate(corners.reshape(-1, 3), R, t_loc).reshape(B, 8, 3)
    x, y, zc = Xc[..., 0], Xc[..., 1], Xc[..., 2]
    out = (zc < near).all(axis=1)
    if nb is not None:
        x0, x1, y0, y1 = (np.float32(v) for v in nb)
        out |= (x < x0 * zc).all(axis=1) | (x > x1 * zc).all(axis=1)
        out |= (y < y0 * zc).all(axis=1) | (y > y1 * zc).all(axis=1)
    vis = ~out
    if not vis.any():
        return []
    edges = np.diff(np.concatenate([[0], vis.astype(np.int8), [0]]))
    b0 = np.flatnonzero(edges == 1)
    b1 = np.flatnonzero(edges == -1)
    return [(int(starts[a]), int(starts[b])) for a, b in zip(b0, b1)]


def _empty_render(width, height, camera, kind, rs, colour, station=None, stats=None) -> Render:
    shape = (height, width, 3) if colour else (height, width)
    return Render(np.zeros(shape, np.float32), np.full((height, width), np.nan, np.float32),
                  np.full((height, width), -1, np.int64), np.zeros((height, width), bool), camera,
                  np.zeros((height, width), np.float32), kind, station, stats or {}, rs.scan.xyz)


def render_pinhole(scan, camera: Camera, *, attribute="intensity", normalize="percentile", splat: bool = True,
                   splat_scale: float = 1.0, mesh=None, depth_tolerance: float = 0.01, fill_holes=True,
                   occlusion: bool = True, occlusion_radius: int | None = None, max_splat_radius: float = 8.0,
                   near: float = 1e-3, progress=None) -> Render:
    """Render ``scan`` (a :class:`~photoreg.scan.Scan` or :class:`RenderScan`) seen by ``camera``.

    ``attribute``: ``"intensity"``, ``"rgb"`` or a per-point array (N,) / (N, 3). ``normalize``:
    see :func:`normalize_intensity` (computed over the valid pixels of this view; ``None`` uses a
    fixed scaling: /255 for colours, the scan's ``intensity_range`` or its min–max otherwise).
    ``splat``: footprints from point spacing and depth (× ``splat_scale``, capped at
    ``max_splat_radius`` px). ``mesh``: the scan's :class:`~photoreg.mesh.Mesh`; its depth decides
    visibility and fills the surface. ``depth_tolerance``: relative depth below which two samples
    count as one surface. ``fill_holes``: True (2 px), False/0 or a number of pixel steps.
    ``occlusion``: the screen-space visibility test (point mode). A camera that sees nothing gives
    an empty render and a warning.
    """
    t0 = time.perf_counter()
    rs = prepare_scan(scan)
    _check_camera(camera)
    if not (depth_tolerance >= 0 and math.isfinite(depth_tolerance)):
        raise InputError(f"depth_tolerance must be ≥ 0, got {depth_tolerance}", field="depth_tolerance")
    if not (splat_scale > 0 and math.isfinite(splat_scale)):
        raise InputError(f"splat_scale must be > 0, got {splat_scale}", field="splat_scale")
    vals, kind = rs.values(attribute)
    colour = vals.ndim == 2
    w, h = camera.width, camera.height
    steps = 2 if fill_holes is True else int(fill_holes or 0)
    stats: dict = {"points": rs.n}
    if progress is not None:
        progress(0, 4, "project")
    sel, u, v, z, r, q = _project_pinhole(rs, camera, near, splat, splat_scale, max_splat_radius)
    stats["in_view"] = int(len(sel))
    t1 = time.perf_counter()
    if not len(sel):
        log.warning("camera %r sees none of the %d scan points (all behind it or outside the image); "
                    "empty render", camera.name, rs.n)
        stats["time_s"] = time.perf_counter() - t0
        return _empty_render(w, h, camera, "pinhole", rs, colour, stats=stats)
    t2 = t1  # footprints come with the projection
    mesh_fill = None
    if mesh is not None:
        zm, hit = _mesh_depth(mesh, rs, camera)
        pix = (np.minimum((v + np.float32(0.5)).astype(np.int64), h - 1) * w
               + np.minimum((u + np.float32(0.5)).astype(np.int64), w - 1))
        zmp = zm.take(pix)
        tol = np.float32(max(depth_tolerance, 1e-4))
        on = np.isfinite(zmp) & (np.abs(z - zmp) <= tol * zmp)
        keep = np.flatnonzero(on)
        stats["culled_by_mesh"] = int(len(sel) - len(keep))
        sel, u, v, z = sel[keep], u[keep], v[keep], z[keep]
        if r is not None:
            r = r[keep]
        if q is not None:
            q = tuple(a[keep] for a in q)
    if progress is not None:
        progress(1, 4, "z-buffer")
    rows, n_samples = _zbuffer(u, v, z, r, w, h, depth_tolerance, q=q)
    stats["samples"] = int(n_samples)
    if r is not None:
        jbuf, depth, rad = _reselect_nearest(rows, u, v, z, r, sel, w, h, max(depth_tolerance, 1e-4))
    else:
        jbuf, depth, rad = _decode(rows, z, r, sel)
    del rows
    t3 = time.perf_counter()
    if progress is not None:
        progress(2, 4, "visibility")
    if mesh is not None:
        # splat samples that spill off the surface (silhouettes) or onto another surface
        zmf = zm.reshape(-1)
        with np.errstate(invalid="ignore"):  # inf − inf where neither the scan nor the mesh is seen
            bad = (jbuf >= 0) & ~(np.isfinite(zmf) & (np.abs(depth - zmf)
                                                      <= np.float32(max(depth_tolerance, 1e-4) * 2) * zmf))
        jbuf[bad] = -1
        depth[bad] = np.inf
        stats["mesh_rejected_pixels"] = int(bad.sum())
        mesh_fill = _mesh_fill(mesh, rs, camera, vals, attribute, zm, hit, jbuf, depth, rad, w, h, stats)
        depth = np.where(hit.reshape(-1), zmf, np.inf).astype(np.float32)
    else:
        if occlusion:
            R_occ = occlusion_radius or _auto_occlusion_radius(rad, jbuf)
            rel = depth_tolerance + 3.0 * R_occ / (0.5 * (camera.fx + camera.fy))
            occ = _occluded(depth.reshape(h, w), R_occ, rel).reshape(-1)
            jbuf[occ] = -1
            depth[occ] = np.inf
            stats["occluded_pixels"] = int(occ.sum())
            stats["occlusion_radius"] = R_occ
        stats["filled_pixels"] = _fill_holes(jbuf, depth, rad, w, h, steps)
    t4 = time.perf_counter()
    if progress is not None:
        progress(3, 4, "image")
    image, dep, index, vmask, rad2 = _finish(rs, vals, kind, jbuf, depth, rad, w, h, normalize, mesh_fill)
    t5 = time.perf_counter()
    stats.update(coverage=float(vmask.mean()), t_project=t1 - t0, t_radius=t2 - t1, t_zbuffer=t3 - t2,
                 t_visibility=t4 - t3, t_image=t5 - t4, time_s=t5 - t0)
    if progress is not None:
        progress(4, 4, "done")
    if not vmask.any():
        log.warning("camera %r: render is empty", camera.name)
    return Render(image, dep, index, vmask, camera, rad2, "pinhole", None, stats, rs.scan.xyz)


# ============================================================================ mesh mode
_RAY_CACHE: OrderedDict = OrderedDict()
_MESH_CACHE: dict = {}


def _camera_rays_normalized(camera: Camera) -> np.ndarray:
    """(H, W, 2) float32 undistorted normalized coordinates of the pixel centres (NaN: none).

    Distorted cameras' grids (an iterative inversion) are cached for the last two intrinsics. The
    inversion is solved exactly on every ``_RAY_STEP``-th pixel and interpolated bilinearly in between
    (the inverse distortion is smooth: 0.0007 px off at most at 1600 × 1200 with k1 = 0.1, in 0.2 s
    against 1–2 s for the exact grid); cells where the interpolation error could exceed 0.01 px (near the
    end of the distortion's monotone branch) are solved exactly.
    """
    key = (camera.width, camera.height, camera.fx, camera.fy, camera.cx, camera.cy, tuple(camera.dist))
    if not camera.has_distortion:
        xs = ((np.arange(camera.width) - camera.cx) / camera.fx).astype(np.float32)
        ys = ((np.arange(camera.height) - camera.cy) / camera.fy).astype(np.float32)
        xy = np.empty((camera.height, camera.width, 2), np.float32)
        xy[:, :, 0] = xs[None, :]
        xy[:, :, 1] = ys[:, None]
        return xy
    if key in _RAY_CACHE:
        _RAY_CACHE.move_to_end(key)
        return _RAY_CACHE[key]
    xy = _undistorted_grid(camera)
    _RAY_CACHE[key] = xy
    while len(_RAY_CACHE) > 2:
        _RAY_CACHE.popitem(last=False)
    return xy


_RAY_STEP = 4


def _undistorted_grid(camera: Camera, step: int = _RAY_STEP) -> np.ndarray:
    """(H, W, 2) float32 :meth:`Camera.pixels_to_normalized` of every pixel centre, through a coarse grid."""
    w, h = camera.width, camera.height
    gx = np.arange(0, w - 1 + step, step, dtype=np.float64)
    gy = np.arange(0, h - 1 + step, step, dtype=np.float64)
    gu, gv = np.meshgrid(gx, gy)
    coarse = camera.pixels_to_normalized(np.stack([gu.ravel(), gv.ravel()], axis=1)).reshape(len(gy), len(gx), 2)
    # bilinear interpolation: pixel (u, v) between nodes ⌊u / step⌋ and the next one
    u = np.arange(w)
    v = np.arange(h)
    iu = np.minimum(u // step, len(gx) - 2)
    iv = np.minimum(v // step, len(gy) - 2)
    fu = ((u - gx[iu]) / step)[None, :, None]
    fv = ((v - gy[iv]) / step)[:, None, None].astype(np.float32)
    rows = ((1 - fu) * coarse[:, iu] + fu * coarse[:, iu + 1]).astype(np.float32)  # (nodes in y, W, 2)
    xy = rows[iv]
    xy *= 1 - fv
    xy += fv * rows[iv + 1]
    # cells where the interpolation would be off by more than tol_px (the bilinear error is about an eighth
    # of the second difference between nodes: large near the end of the monotone branch) or that touch a
    # node without an inverse are solved exactly, pixel by pixel (NaN where no inverse exists)
    tol_px = 0.01
    d2 = np.zeros(coarse.shape[:2])
    with np.errstate(invalid="ignore"):
        if len(gx) > 2:
            dx = np.abs(coarse[:, 2:] - 2 * coarse[:, 1:-1] + coarse[:, :-2]).max(axis=2)
            d2 = np.maximum(d2, np.pad(dx, ((0, 0), (1, 1)), mode="edge"))
        if len(gy) > 2:
            dy = np.abs(coarse[2:] - 2 * coarse[1:-1] + coarse[:-2]).max(axis=2)
            d2 = np.maximum(d2, np.pad(dy, ((1, 1), (0, 0)), mode="edge"))
        d2[~np.isfinite(coarse).all(axis=2)] = np.inf
        node_bad = ~(d2 * max(camera.fx, camera.fy) / 8.0 <= tol_px)
    cell_bad = node_bad[:-1, :-1] | node_bad[:-1, 1:] | node_bad[1:, :-1] | node_bad[1:, 1:]
    bad = cell_bad[iv][:, iu] | ~np.isfinite(xy).all(axis=2)
    if bad.any():
        vb, ub = np.nonzero(bad)
        xy[vb, ub] = camera.pixels_to_normalized(np.stack([ub, vb], axis=1).astype(np.float64))
    return xy


def _mesh_entry(mesh, rs: RenderScan) -> dict:
    key = (id(mesh), tuple(rs.offset))
    e = _MESH_CACHE.get(key)
    if e is None or e["mesh"]() is not mesh:
        if mesh.n_faces == 0:
            raise InputError("mesh has no faces", path=mesh.source or None, field="faces")
        e = {"mesh": weakref.ref(mesh), "scene": mesh.raycasting_scene(rs.offset),
             "per_scan": weakref.WeakKeyDictionary()}
        _MESH_CACHE[key] = e
        weakref.finalize(mesh, _MESH_CACHE.pop, key, None)
    return e


def _mesh_depth(mesh, rs: RenderScan, camera: Camera):
    """Mesh depth (camera z, float32 H·W, inf where missed) and the hit mask; keeps the ray result."""
    import open3d as o3d

    e = _mesh_entry(mesh, rs)
    xy = _camera_rays_normalized(camera)
    h, w = xy.shape[:2]
    dc = np.empty((h, w, 3), np.float32)
    dc[:, :, :2] = xy
    dc[:, :, 2] = 1.0
    R = camera.R.astype(np.float32)
    d = _rotate(dc.reshape(-1, 3), R.T)  # world (local) directions with camera z = 1
    C = (camera.center - rs.offset).astype(np.float32)
    rays = np.empty((h * w, 6), np.float32)
    rays[:, :3] = C
    rays[:, 3:] = d
    bad = ~np.isfinite(d).all(axis=1)
    rays[bad, 3:] = (0.0, 0.0, 1.0)
    ans = e["scene"].cast_rays(o3d.core.Tensor(rays))
    t = ans["t_hit"].numpy().astype(np.float32)
    t[bad] = np.inf
    hit = np.isfinite(t)
    e["last"] = (ans["primitive_ids"].numpy(), ans["primitive_uvs"].numpy(), hit)
    return t, hit


def _vertex_values(mesh, rs: RenderScan, vals: np.ndarray, attribute, e: dict) -> np.ndarray:
    """Per-vertex values: the mesh's own intensity/colours, else the nearest scan point's value.

    Sampled values are NaN at vertices with no scan point within 3 spacings + half a mesh edge
    (surfaces the scanner did not see stay empty rather than get a far point's value).
    """
    key = attribute if isinstance(attribute, str) else None
    cache = e["per_scan"].setdefault(rs, {"values": {}})
    if key is not None and key in cache["values"]:
        return cache["values"][key]
    out = None
    if attribute == "intensity" and vals.ndim == 1 and "intensity" in mesh.attributes:
        a = np.asarray(mesh.attributes["intensity"], dtype=np.float32).reshape(-1)
        if len(a) == mesh.n_vertices:
            out = a
    elif attribute in ("rgb", "color", "colour") and mesh.colors is not None:
        out = mesh.colors.astype(np.float32)
    if out is None:
        if "nn" not in cache:
            V = (mesh.vertices - rs.offset).astype(np.float32)
            dist, nn = rs.tree().query(V, k=1, workers=-1)
            f = mesh.faces
            edge = np.linalg.norm(mesh.vertices[f[:, 0]] - mesh.vertices[f[:, 1]], axis=1)
            half_edge = 0.5 * float(np.median(edge)) if len(edge) else 0.0
            cache["nn"] = (nn, dist <= 3.0 * rs.spacing[nn] + half_edge)
        nn, near = cache["nn"]
        out = vals[nn].astype(np.float32)
        out[~near] = np.nan
    if key is not None:
        cache["values"][key] = out
    return out


def _mesh_fill(mesh, rs, camera, vals, attribute, zm, hit, jbuf, depth, rad, w, h, stats):
    """Values for mesh pixels without a scan point; also assigns them the nearest point in view."""
    import cv2

    e = _mesh_entry(mesh, rs)
    prim, uvb, _ = e["last"]
    hitf = hit.reshape(-1)
    need = hitf & (jbuf < 0)
    fill_idx = np.flatnonzero(need)
    stats["mesh_filled_pixels"] = int(len(fill_idx))
    if not len(fill_idx):
        return None
    vv = _vertex_values(mesh, rs, vals, attribute, e)
    f = mesh.faces[prim.reshape(-1)[fill_idx].astype(np.int64)]
    b = uvb.reshape(-1, 2)[fill_idx].astype(np.float32)
    w0 = 1.0 - b[:, 0] - b[:, 1]
    if vv.ndim == 1:
        fv = w0 * vv[f[:, 0]] + b[:, 0] * vv[f[:, 1]] + b[:, 1] * vv[f[:, 2]]
    else:
        fv = w0[:, None] * vv[f[:, 0]] + b[:, :1] * vv[f[:, 1]] + b[:, 1:] * vv[f[:, 2]]
    # nearest scan point shown in the image (distance-transform labels), accepted when 3-D close
    have = jbuf >= 0
    if have.any():
        src = np.where(have.reshape(h, w), 0, 1).astype(np.uint8)
        dist, lab = cv2.distanceTransformWithLabels(src, cv2.DIST_L2, 5, labelType=cv2.DIST_LABEL_PIXEL)
        zero_pix = np.flatnonzero(have)  # labels are assigned to zero pixels in raster order
        labf = lab.reshape(-1)[fill_idx]
        okl = (labf >= 1) & (labf <= len(zero_pix))
        q = np.where(okl, zero_pix[np.clip(labf - 1, 0, len(zero_pix) - 1)], -1)
        jq = np.where(q >= 0, jbuf[np.maximum(q, 0)], -1)
        xy = _camera_rays_normalized(camera).reshape(-1, 2)[fill_idx]
        zf = zm.reshape(-1)[fill_idx]
        Xc = np.stack([xy[:, 0] * zf, xy[:, 1] * zf, zf], axis=1)
        Xl = _rotate(Xc.astype(np.float32) - (camera.t + camera.R @ rs.offset).astype(np.float32), camera.R.T)
        P = _take_rows(rs.local, np.maximum(jq, 0))
        d3 = np.linalg.norm(Xl - P, axis=1)
        sp = rs.spacing[np.maximum(jq, 0)]
        accept = (jq >= 0) & (d3 <= 2.0 * sp + 2.0 * zf / camera.fx)
        jbuf[fill_idx[accept]] = jq[accept]
        rad[fill_idx[accept]] = rad[q[accept]] + dist.reshape(-1)[fill_idx[accept]]
        stats["mesh_filled_with_point"] = int(accept.sum())
    return fv.astype(np.float32), need


# ============================================================================ panorama / grid
def panorama_directions(uv, width: int, height: int) -> np.ndarray:
    """Unit directions (scanner frame) of equirectangular pixel coordinates (see :func:`render_panorama`)."""
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    az = np.pi - (uv[:, 0] + 0.5) * (2 * np.pi / width)
    el = np.pi / 2 - (uv[:, 1] + 0.5) * (np.pi / height)
    ce = np.cos(el)
    return np.stack([ce * np.cos(az), ce * np.sin(az), np.sin(el)], axis=1)


def _station_matrix(scan: Scan, station) -> np.ndarray:
    if station is None:
        station = scan.station
    if station is None:
        raise InputError("scan has no station pose (a panorama needs one; E57/PTX scans carry it): pass station= "
                         "(4×4 scanner→world or a 3-D position), or render it from a camera (CLI: --camera)",
                         path=scan.source or None, field="station")
    st = np.asarray(station, dtype=np.float64)
    if st.shape == (3,):
        T = np.eye(4)
        T[:3, 3] = st
        st = T
    if st.shape != (4, 4) or not np.isfinite(st).all():
        raise InputError(f"station must be a finite 4×4 matrix or 3-vector, got shape {st.shape}",
                         field="station")
    return st


def _panorama_width(rs: RenderScan, rng: np.ndarray, P_z: np.ndarray) -> int:
    """Width of a panorama at the scan's angular resolution (the median over the points of the width
    that gives each its own pixel, from spacing, range and elevation; a grid's column count only spans
    the scanned window), even, 256–8192 px; √(2N) without spacing.
    At most √(200 N), so that the points fill ≥ 1 % of the pixels (a scan seen from far away would
    otherwise get a huge, nearly empty image)."""
    k = max(1, rs.n // 200_000)
    sp, rg, zs = rs.spacing[::k], rng[::k], P_z[::k]
    ok = np.isfinite(sp) & (sp > 0) & np.isfinite(rg) & (rg > 1e-6)
    if ok.sum() >= 8:
        # a point per pixel: an equirectangular pixel spans (2π / W)² cos(elevation) sr
        cos_el = np.sqrt(np.clip(1.0 - (zs[ok] / rg[ok]) ** 2, 1e-4, 1.0))
        width = float(np.median(2 * math.pi * np.sqrt(cos_el) * rg[ok] / sp[ok]))
    else:
        width = math.sqrt(2.0 * rs.n)
    width = int(np.clip(min(width, math.sqrt(200.0 * rs.n)), 256, 8192))
    return width + width % 2


def render_panorama(scan, *, station=None, width: int | None = None, height: int | None = None,
                    attribute="intensity", normalize="percentile", splat: bool = True, splat_scale: float = 1.0,
                    depth_tolerance: float = 0.01, fill_holes=True, occlusion: bool = True,
                    max_splat_radius: float = 8.0, progress=None) -> Render:
    """Equirectangular render from the scanner station (``scan.station`` or ``station``).

    Scanner frame: x forward at the image centre, z up. Column ``u`` maps azimuth
    ``π − 2π (u + ½) / W`` (azimuth increases to the left, as seen from inside), row ``v`` maps
    elevation ``π/2 − π (v + ½) / H`` (zenith at the top). ``depth`` is the range from the
    station. Default size: the scan's own angular resolution over 360° (a pixel per scan step, from
    the points' spacing over their range; 256–8192 px wide) × half of it.
    """
    t0 = time.perf_counter()
    rs = prepare_scan(scan)
    st = _station_matrix(rs.scan, station)
    vals, kind = rs.values(attribute)
    Rs = st[:3, :3]
    ts = st[:3, 3] - rs.offset
    P = _rotate(rs.local, Rs.T, -Rs.T @ ts)  # scanner frame (N, 3)
    rng = np.sqrt(np.einsum("ij,ij->i", P, P))
    if width is None:
        width = _panorama_width(rs, rng, P[:, 2])
    width = int(width)
    height = int(height if height is not None else max(1, width // 2))
    check_render_size(width, height)
    ok = rng > np.float32(1e-6)
    sel = np.flatnonzero(ok)
    x, y, zz, rr = P[sel, 0], P[sel, 1], P[sel, 2], rng[sel]
    az = np.arctan2(y, x)
    el = np.arcsin(np.clip(zz / rr, -1, 1))
    u = ((np.float32(np.pi) - az) * np.float32(width / (2 * np.pi)) - np.float32(0.5)).astype(np.float32)
    v = ((np.float32(np.pi / 2) - el) * np.float32(height / np.pi) - np.float32(0.5)).astype(np.float32)
    np.clip(u, -0.5, width - 0.5001, out=u)
    np.clip(v, -0.5, height - 0.5001, out=v)
    r = None
    if splat:
        pxr = 0.5 * (width / (2 * np.pi) + height / np.pi)
        r = rs.spacing[sel] * np.float32(_FOOTPRINT * splat_scale * pxr) / rr
        r /= np.sqrt(np.maximum(np.cos(el), np.float32(0.2)))
        np.minimum(r, np.float32(max_splat_radius), out=r)
    rows, n_samples = _zbuffer(u, v, rr, r, width, height, depth_tolerance, wrap=True)
    jbuf, depth, rad = _decode(rows, rr, r, sel)
    del rows
    stats: dict = {"points": rs.n, "in_view": int(len(sel)), "samples": int(n_samples)}
    if occlusion:
        R_occ = _auto_occlusion_radius(rad, jbuf)
        rel = depth_tolerance + 3.0 * R_occ * (2 * np.pi / width)
        occ = _occluded(depth.reshape(height, width), R_occ, rel).reshape(-1)
        jbuf[occ] = -1
        depth[occ] = np.inf
        stats["occluded_pixels"] = int(occ.sum())
    steps = 2 if fill_holes is True else int(fill_holes or 0)
    stats["filled_pixels"] = _fill_holes(jbuf, depth, rad, width, height, steps)
    image, dep, index, vmask, rad2 = _finish(rs, vals, kind, jbuf, depth, rad, width, height, normalize)
    stats.update(coverage=float(vmask.mean()), time_s=time.perf_counter() - t0)
    if stats["coverage"] < 0.01:
        log.warning("panorama %d×%d from station %s: the scan covers only %.2g %% of the view (is the station "
                    "right? a scan seen from far away fills a few pixels)", width, height,
                    np.round(st[:3, 3], 3).tolist(), 100 * stats["coverage"])
    if progress is not None:
        progress(1, 1, "panorama")
    return Render(image, dep, index, vmask, None, rad2, "panorama", st, stats, rs.scan.xyz)


def render_grid(scan, attribute="intensity", normalize="percentile", *, progress=None) -> Render:
    """The native row/column image of a structured scan (E57 / PTX grid), with an exact index map.

    Pixel (row, col) shows the point whose grid index is (row, col); cells without a return are
    empty. ``depth`` is the range from the station (or from the origin when the scan has none).
    """
    if not isinstance(scan, Scan | RenderScan):
        raise InputError(f"expected a Scan, got {type(scan).__name__}", field="scan")
    s = scan.scan if isinstance(scan, RenderScan) else scan
    if s.grid is None or s.grid_shape is None:
        raise InputError("scan has no row/column grid (structured E57/PTX scans and KITTI sweeps have one); "
                         "render a panorama instead (render_panorama; CLI: --panorama)", path=s.source or None,
                         field="grid")
    rows, cols = (int(x) for x in s.grid_shape)
    if rows <= 0 or cols <= 0:
        raise InputError(f"grid shape must be positive, got {rows}×{cols}", path=s.source or None, field="grid")
    if not len(s.xyz):
        raise InputError("scan has no points; nothing to render", path=s.source or None, field="xyz")
    rs = prepare_scan(s) if np.isfinite(s.xyz).any() else None
    g = s.grid.astype(np.int64)
    ok = (g[:, 0] >= 0) & (g[:, 0] < rows) & (g[:, 1] >= 0) & (g[:, 1] < cols) & np.isfinite(s.xyz).all(axis=1)
    if not ok.all():
        log.warning("grid render: %d points without a valid grid cell or coordinates are left out", int((~ok).sum()))
    idx = np.flatnonzero(ok)
    index = np.full(rows * cols, -1, np.int64)
    index[g[idx, 0] * cols + g[idx, 1]] = idx
    index = index.reshape(rows, cols)
    mask = index >= 0
    origin = s.station[:3, 3] if s.station is not None else np.zeros(3)
    depth = np.full((rows, cols), np.nan, np.float32)
    depth[mask] = np.linalg.norm(s.xyz[index[mask]] - origin, axis=1).astype(np.float32)
    if rs is None:
        raise InputError("scan has no finite point coordinates (all NaN/inf)", path=s.source or None, field="xyz")
    vals, kind = rs.values(attribute)
    # values are on rs's finite subset: map scan index → local index
    if rs.ids is None:
        loc = index
    else:
        inv = np.full(len(s.xyz), -1, np.int64)
        inv[rs.ids] = np.arange(len(rs.ids))
        loc = np.where(mask, inv[np.maximum(index, 0)], -1)
    colour = vals.ndim == 2
    raw = np.zeros((rows, cols, 3) if colour else (rows, cols), np.float32)
    raw[mask] = vals[loc[mask]]
    raw = _prescale(raw, kind, s, normalize)
    image = normalize_intensity(raw, normalize, mask)
    if progress is not None:
        progress(1, 1, "grid")
    return Render(image, depth, index, mask, None, np.zeros((rows, cols), np.float32), "grid", s.station,
                  {"points": len(s.xyz), "coverage": float(mask.mean())}, s.xyz)

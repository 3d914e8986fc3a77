"""Photo mosaic of a near-planar wall: pairwise homographies → global adjustment → exposure
compensation → seams → multi-band blending (Burt–Adelson multi-resolution spline).

The seed method merges the photos of a near-planar wall "into a large image in the cost of little
local distortion" by the multi-resolution spline, then matches that mosaic against the scan's
intensity image (:mod:`photoreg.planar.wall`). Steps of :func:`build_mosaic`:

1. **Undistortion.** With calibrated intrinsics each photo is resampled into a distortion-free
   pinhole camera with the same focal lengths, on a canvas enlarged to keep every source pixel
   (``Mosaic.cameras``). Without intrinsics the photos are used as they are (a warning: lens
   distortion then shows as seam misalignment).
2. **Pairs.** SIFT on every photo once (downscaled to ``screen_side``) finds the overlapping
   pairs (a robust homography with at least ``pair_min_inliers`` inliers); those pairs are matched
   precisely with :func:`photoreg.match.match_images` (pyramid SIFT seeds, full-resolution NCC and
   least-squares matching, homography RANSAC with ``pair_threshold`` px, loose enough for the
   parallax of a bulging wall).
3. **Global adjustment.** Every photo's homography to the mosaic (the reference photo's, chosen
   as the most central node of the pair graph, is fixed) is initialized along a maximum spanning
   tree of the pair graph and refined jointly: ``min Σ ρ(|H_i x_i − H_j x_j|²)`` over all pairwise
   matches, mosaic pixels, soft-L1 loss (scipy ``least_squares``, sparse Jacobian, each H as an
   8-parameter update in normalized photo coordinates).
4. **Exposure compensation.** One gain per photo and colour channel in *linear light* (sRGB
   decoded), from the mean colours of every overlap (the quadratic of OpenCV's GainCompensator:
   overlap differences with σ_N, gains pulled to 1 with σ_g).
5. **Seams.** Voronoi seams by default: each mosaic pixel shows the photo whose principal point
   (mapped into the mosaic) is nearest, i.e. the photo it is most central in (least lens falloff,
   seams in the middle of the overlaps, the widest room for blending), except within
   ``seam_border_px`` of a photo's edge, where the photo reaching farther past it wins; or a graph cut on colour and
   gradient differences (OpenCV ``GraphCutSeamFinder``, ``seam="graphcut"``). Seams are found on a
   reduced canvas (``seam_megapix``), brought to full resolution and corrected where a label's
   photo has no data.
6. **Blending.** OpenCV ``MultiBandBlender`` (Burt–Adelson). The number of bands follows the
   overlaps: ``floor(log2(d)) − 1`` for the smallest median distance ``d`` between a seam and
   the border of its overlap, so the coarsest band's transition zone (≈ ±2^(bands+1) px) stays
   inside the overlap. Outside its valid area each photo is filled smoothly (push–pull) so the
   coarse bands never mix in black.
7. **Seam error** (measured, not assumed): probes every ``seam_probe_step`` px along every seam;
   at each probe the two adjacent warped photos are compared by NCC (21 px template, sub-pixel
   peak) and the displacement between them is the misalignment of the mosaic there. Photos of a
   bulging wall are not related by homographies, so this is the parallax left after the
   adjustment; ``report['seams']`` gives its median, 90th percentile and maximum per seam.

Coordinates: OpenCV pixel convention ((0, 0) is the centre of the top-left pixel).
``Mosaic.homographies[i]`` maps pixels of the *undistorted* photo ``i`` (camera
``Mosaic.cameras[i]``) to mosaic pixels; :meth:`Mosaic.photo_to_mosaic` starts from the original
(distorted) photo pixels.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from typing import Literal

import cv2
import numpy as np

from ..camera import Camera
from ..errors import InputError, RegistrationError

__all__ = ["MosaicConfig", "Mosaic", "build_mosaic", "srgb_to_linear", "linear_to_srgb", "fill_invalid",
           "apply_homography", "undistort_photo"]

log = logging.getLogger(__name__)


@dataclass
class MosaicConfig:
    """Options of :func:`build_mosaic` (TOML table ``[wall.mosaic]``)."""

    #: longer side (px) of the copies used to find the overlapping pairs
    screen_side: int = 1000
    #: robust-homography inliers (at screen resolution) for two photos to count as overlapping
    pair_min_inliers: int = 25
    #: homography RANSAC threshold of the precise pairwise matches, full-resolution px (parallax!)
    pair_threshold: float = 4.0
    #: pyramid levels of the precise matching (see MatchConfig.levels)
    match_levels: int = 2
    #: matches per pair used by the adjustment (spatially spread subset)
    max_matches_per_pair: int = 1500
    #: joint adjustment of all homographies (False: spanning-tree chaining only)
    adjust: bool = True
    #: soft-L1 scale of the adjustment, mosaic px
    adjust_f_scale: float = 1.0
    #: photo used as the mosaic frame (-1: the most central of the pair graph)
    reference: int = -1
    #: mosaic pixels per reference-photo pixel
    scale: float = 1.0
    #: largest allowed mosaic side (px); a larger canvas is an error (photos not of one plane?)
    max_side: int = 40000
    #: gain compensation in linear light
    exposure: bool = True
    #: noise of the overlap means (linear light, 0..1) and spread of the gains around 1: the gains are
    #: held to 1 only on average (σ_g = 1), so exposure differences of ±35 % are fully compensated
    exposure_sigma_n: float = 0.01
    exposure_sigma_g: float = 1.0
    #: seam finder
    seam: Literal["graphcut", "voronoi"] = "voronoi"
    #: Voronoi seams keep this far (px) from a photo's edge where another photo allows it
    seam_border_px: float = 64.0
    #: resolution of the seam search (megapixels of the reduced canvas)
    seam_megapix: float = 0.3
    #: multi-band levels (0: from the overlap size)
    bands: int = 0
    max_bands: int = 7
    #: NCC probes along the seams every this many px (0: no seam measurement)
    seam_probe_step: int = 12
    seam_probe_template: int = 21
    seam_probe_search: int = 6
    seed: int = 0

    def __post_init__(self):
        if self.seam not in ("graphcut", "voronoi"):
            raise InputError(f"seam must be 'graphcut' or 'voronoi', got {self.seam!r}", field="mosaic.seam")
        if not self.scale > 0:
            raise InputError(f"scale must be > 0, got {self.scale}", field="mosaic.scale")
        if self.pair_threshold <= 0:
            raise InputError(f"pair_threshold must be > 0, got {self.pair_threshold}", field="mosaic.pair_threshold")
        if not 0 <= self.bands <= 12:
            raise InputError(f"bands must be in 0..12, got {self.bands}", field="mosaic.bands")


@dataclass(eq=False)
class Mosaic:
    """A blended mosaic and the homography of every photo into it.

    ``image`` BGR uint8 (H, W, 3), ``mask`` valid pixels, ``labels`` int16 (H, W) the photo shown at
    each pixel (−1 none), ``homographies`` (n, 3, 3) undistorted photo px → mosaic px,
    ``cameras`` the undistorted cameras (None without intrinsics), ``source_cameras`` the given
    (distorted) intrinsics, ``gains`` (n, 3) linear-light gains (B, G, R), ``pairs`` one record
    per matched pair, ``seams`` per seam ``(i, j)``: probe points (N, 2), NCC displacement of photo
    j relative to photo i (N, 2) and scores; ``report`` all figures.
    """

    image: np.ndarray
    mask: np.ndarray
    labels: np.ndarray
    homographies: np.ndarray
    names: list[str]
    cameras: list[Camera] | None
    source_cameras: list[Camera] | None
    gains: np.ndarray
    reference: int
    bands: int
    pairs: list[dict] = field(default_factory=list)
    seams: dict = field(default_factory=dict)
    report: dict = field(default_factory=dict)

    @property
    def width(self) -> int:
        return int(self.image.shape[1])

    @property
    def height(self) -> int:
        return int(self.image.shape[0])

    @property
    def n_photos(self) -> int:
        return len(self.homographies)

    def undistorted_pixels(self, i: int, uv) -> np.ndarray:
        """Original (distorted) pixels of photo ``i`` → pixels of its undistorted image."""
        uv = np.asarray(uv, np.float64).reshape(-1, 2)
        if self.cameras is None:
            return uv.copy()
        src, und = self.source_cameras[i], self.cameras[i]
        xy = src.pixels_to_normalized(uv)
        return np.stack([und.fx * xy[:, 0] + und.cx, und.fy * xy[:, 1] + und.cy], axis=1)

    def photo_to_mosaic(self, i: int, uv) -> np.ndarray:
        """Original pixels (N, 2) of photo ``i`` → mosaic pixels (N, 2)."""
        return apply_homography(self.homographies[i], self.undistorted_pixels(i, uv))

    def mosaic_to_photo(self, i: int, xy) -> np.ndarray:
        """Mosaic pixels (N, 2) → original (distorted) pixels of photo ``i``."""
        und = apply_homography(np.linalg.inv(self.homographies[i]), xy)
        if self.cameras is None:
            return und
        c = self.cameras[i]
        xy_n = np.stack([(und[:, 0] - c.cx) / c.fx, (und[:, 1] - c.cy) / c.fy], axis=1)
        return self.source_cameras[i].normalized_to_pixels(xy_n)

    def homographies_dict(self) -> dict:
        """JSON-ready record of every photo's homography (undistorted photo px → mosaic px)."""
        out = {"mosaic_size": [self.width, self.height], "reference": self.names[self.reference],
               "convention": "x_mosaic ~ H x_undistorted_photo; OpenCV pixel centres", "photos": []}
        for i, n in enumerate(self.names):
            rec = {"name": n, "H": np.asarray(self.homographies[i]).tolist(), "gains_bgr": self.gains[i].tolist()}
            if self.cameras is not None:
                rec["undistorted_camera"] = self.cameras[i].to_dict()
            out["photos"].append(rec)
        return out


# ============================================================================ helpers
def apply_homography(H, pts) -> np.ndarray:
    """Points (N, 2) through a 3×3 homography (NaN where the point maps to infinity)."""
    p = np.asarray(pts, np.float64).reshape(-1, 2)
    H = np.asarray(H, np.float64)
    w = H[2, 0] * p[:, 0] + H[2, 1] * p[:, 1] + H[2, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        x = (H[0, 0] * p[:, 0] + H[0, 1] * p[:, 1] + H[0, 2]) / w
        y = (H[1, 0] * p[:, 0] + H[1, 1] * p[:, 1] + H[1, 2]) / w
    bad = ~(np.abs(w) > 1e-12)
    out = np.stack([x, y], axis=1)
    out[bad] = np.nan
    return out


_SRGB_LUT = None


def srgb_to_linear(img) -> np.ndarray:
    """sRGB-encoded uint8 (or float in [0, 1]) → linear float32 in [0, 1]."""
    global _SRGB_LUT
    a = np.asarray(img)
    if a.dtype == np.uint8:
        if _SRGB_LUT is None:
            x = np.arange(256, dtype=np.float32) / 255.0
            _SRGB_LUT = np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4).astype(np.float32)
        return _SRGB_LUT[a]
    x = np.clip(a.astype(np.float32), 0, 1)
    return np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4).astype(np.float32)


def linear_to_srgb(x) -> np.ndarray:
    """Linear float in [0, 1] → sRGB-encoded float32 in [0, 1]."""
    x = np.clip(np.asarray(x, np.float32), 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055).astype(np.float32)


def fill_invalid(img: np.ndarray, mask: np.ndarray, min_side: int = 4) -> np.ndarray:
    """Fill pixels outside ``mask`` smoothly from the valid ones (push–pull), float32, any channels."""
    img = np.asarray(img, np.float32)
    m = np.asarray(mask, bool)
    if m.all() or not m.any():
        return img.copy()
    squeeze = img.ndim == 2
    a = img[:, :, None] if squeeze else img
    levels = [(a * m[:, :, None], m.astype(np.float32))]
    while min(levels[-1][1].shape[:2]) > min_side:
        v, w = levels[-1]
        v2 = cv2.pyrDown(v)
        w2 = cv2.pyrDown(w)
        if v2.ndim == 2:
            v2 = v2[:, :, None]
        levels.append((v2, w2))
    v, w = levels[-1]
    cur = v / np.maximum(w, 1e-6)[:, :, None]
    for v, w in reversed(levels[:-1]):
        up = cv2.pyrUp(cur, dstsize=(v.shape[1], v.shape[0]))
        if up.ndim == 2:
            up = up[:, :, None]
        ww = np.clip(w, 0, 1)[:, :, None]
        known = v / np.maximum(w, 1e-6)[:, :, None]
        cur = ww * known + (1 - ww) * up
    out = np.where(m[:, :, None], a, cur)
    return out[:, :, 0] if squeeze else out


def _as_bgr8(img, name: str) -> np.ndarray:
    a = np.asarray(img)
    if a.ndim == 2:
        a = np.repeat(a[:, :, None], 3, axis=2)
    if a.ndim != 3 or a.shape[2] not in (3, 4):
        raise InputError(f"photo {name!r}: expected a grey or BGR image, got shape {a.shape}", field="images")
    a = a[:, :, :3]
    if a.dtype == np.uint16:
        a = (a.astype(np.float32) / 257.0 + 0.5).astype(np.uint8)
    elif a.dtype != np.uint8:
        f = a.astype(np.float32)
        f = f / 255.0 if f.max() > 1.5 else f
        a = np.clip(f * 255 + 0.5, 0, 255).astype(np.uint8)
    return np.ascontiguousarray(a)


def undistort_photo(image: np.ndarray, camera: Camera, max_growth: float = 1.5):
    """Resample a photo into a distortion-free camera that keeps every source pixel.

    Returns ``(image_u, mask_u, camera_u)``: same focal lengths, canvas enlarged (at most
    ``max_growth`` per side) to the bounding box of the undistorted border of the photo.
    """
    h, w = image.shape[:2]
    if camera.width != w or camera.height != h:
        raise InputError(f"intrinsics are for {camera.width}×{camera.height} images, photo {camera.name!r} is "
                         f"{w}×{h}", field="intrinsics")
    if not camera.has_distortion:
        return image, np.ones((h, w), bool), camera.copy()
    n = 64
    t = np.linspace(0, 1, n)
    border = np.concatenate([np.stack([t * (w - 1), np.zeros(n)], 1), np.stack([t * (w - 1), np.full(n, h - 1.0)], 1),
                             np.stack([np.zeros(n), t * (h - 1)], 1), np.stack([np.full(n, w - 1.0), t * (h - 1)], 1)])
    xy = camera.pixels_to_normalized(border)
    u = camera.fx * xy[:, 0] + camera.cx
    v = camera.fy * xy[:, 1] + camera.cy
    x0 = max(math.floor(u.min()), -math.floor((max_growth - 1) / 2 * w))
    y0 = max(math.floor(v.min()), -math.floor((max_growth - 1) / 2 * h))
    x1 = min(math.ceil(u.max()), w - 1 + math.floor((max_growth - 1) / 2 * w))
    y1 = min(math.ceil(v.max()), h - 1 + math.floor((max_growth - 1) / 2 * h))
    x0, y0 = min(x0, 0), min(y0, 0)
    x1, y1 = max(x1, w - 1), max(y1, h - 1)
    cam_u = camera.copy(dist=np.zeros(5), width=x1 - x0 + 1, height=y1 - y0 + 1, cx=camera.cx - x0,
                        cy=camera.cy - y0)
    mx, my = camera.undistort_maps(cam_u)
    und = cv2.remap(image, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    ok = (mx >= -0.5) & (mx <= w - 0.5) & (my >= -0.5) & (my <= h - 0.5)
    return und, ok, cam_u


def _norm_T(w: int, h: int) -> np.ndarray:
    s = max(w, h) / 2.0
    return np.array([[1 / s, 0, -(w - 1) / 2 / s], [0, 1 / s, -(h - 1) / 2 / s], [0, 0, 1.0]])


def _spread_subset(pts: np.ndarray, k: int, rng: np.random.Generator) -> np.ndarray:
    """Indices of at most ``k`` points spread over their bounding box (one per grid cell first)."""
    n = len(pts)
    if n <= k:
        return np.arange(n)
    lo, hi = pts.min(0), pts.max(0)
    g = max(1, int(math.sqrt(k)))
    cell = np.floor((pts - lo) / np.maximum(hi - lo, 1e-9) * (g - 1e-9)).astype(np.int64)
    key = cell[:, 0] * g + cell[:, 1]
    order = rng.permutation(n)
    _, first = np.unique(key[order], return_index=True)
    sel = order[first]
    if len(sel) < k:
        rest = np.setdiff1d(np.arange(n), sel)
        sel = np.concatenate([sel, rng.choice(rest, k - len(sel), replace=False)])
    return np.sort(sel[:k])


# ============================================================================ pairs
def _screen_features(gray: np.ndarray, mask: np.ndarray, side: int):
    s = min(1.0, side / max(gray.shape))
    g = cv2.resize(gray, None, fx=s, fy=s, interpolation=cv2.INTER_AREA) if s < 1 else gray
    m = cv2.resize(mask.astype(np.uint8), (g.shape[1], g.shape[0]), interpolation=cv2.INTER_NEAREST) if s < 1 \
        else mask.astype(np.uint8)
    m = cv2.erode(m, np.ones((5, 5), np.uint8)) * 255
    sift = cv2.SIFT_create(nfeatures=4000)
    kp, d = sift.detectAndCompute(g, m)
    if d is None or not len(kp):
        return np.zeros((0, 2)), np.zeros((0, 128), np.float32)
    d = d.astype(np.float32)
    d /= np.abs(d).sum(1, keepdims=True) + 1e-7
    pts = (np.array([k.pt for k in kp]) + 0.5) / s - 0.5
    return pts, np.sqrt(d)


def _screen_pair(fa, fb, threshold: float, seed: int) -> tuple[int, np.ndarray | None]:
    (pa, da), (pb, db) = fa, fb
    if len(da) < 8 or len(db) < 8:
        return 0, None
    bf = cv2.BFMatcher(cv2.NORM_L2)
    km = bf.knnMatch(da, db, k=2)
    good = [m[0] for m in km if len(m) == 2 and m[0].distance < 0.8 * m[1].distance]
    if len(good) < 8:
        return len(good), None
    a = pa[[m.queryIdx for m in good]]
    b = pb[[m.trainIdx for m in good]]
    cv2.setRNGSeed(seed)
    H, inl = cv2.findHomography(b, a, cv2.USAC_MAGSAC, threshold, maxIters=5000, confidence=0.999)
    if H is None or inl is None:
        return 0, None
    return int(inl.sum()), H


def _overlap_ok(H_ab: np.ndarray, wa: int, ha: int, wb: int, hb: int) -> bool:
    """B's frame, mapped into A by H_ab, overlaps A (and the map is not wildly degenerate)."""
    c = apply_homography(H_ab, [[0, 0], [wb, 0], [wb, hb], [0, hb]])
    if not np.isfinite(c).all():
        return False
    area = abs(cv2.contourArea(c.astype(np.float32)))
    return 0.05 * wb * hb < area < 20 * wb * hb


# ============================================================================ adjustment
def _spanning_tree(n: int, edges: list[tuple[int, int, float]], ref: int):
    """Maximum spanning tree (Prim) from ``ref``: parent per node (−1 for ref / unreachable)."""
    w = np.zeros((n, n))
    for i, j, s in edges:
        w[i, j] = w[j, i] = max(w[i, j], s)
    parent = np.full(n, -1)
    done = np.zeros(n, bool)
    done[ref] = True
    order = [ref]
    while True:
        best, bi, bj = 0.0, -1, -1
        for i in np.flatnonzero(done):
            cand = np.where(~done & (w[i] > best), w[i], 0)
            j = int(np.argmax(cand))
            if cand[j] > best:
                best, bi, bj = cand[j], i, j
        if bj < 0:
            break
        parent[bj] = bi
        done[bj] = True
        order.append(bj)
    return parent, order, done


def _choose_reference(n: int, edges: list[tuple[int, int, float]]) -> int:
    """The most central photo: smallest eccentricity in the pair graph, then most inliers."""
    adj = [[] for _ in range(n)]
    strength = np.zeros(n)
    for i, j, s in edges:
        adj[i].append(j)
        adj[j].append(i)
        strength[i] += s
        strength[j] += s
    ecc = np.zeros(n)
    for s0 in range(n):
        dist = {s0: 0}
        queue = [s0]
        while queue:
            nxt = []
            for u in queue:
                for v in adj[u]:
                    if v not in dist:
                        dist[v] = dist[u] + 1
                        nxt.append(v)
            queue = nxt
        ecc[s0] = max(dist.values()) if len(dist) == n else n + (n - len(dist))
    return int(np.lexsort((-strength, ecc))[0])


def _adjust(Hs: np.ndarray, sizes, ref: int, obs: list[tuple[int, int, np.ndarray, np.ndarray]], f_scale: float):
    """Joint refinement of all homographies (photo px → mosaic px) with ``Hs[ref]`` fixed."""
    from scipy.optimize import least_squares
    from scipy.sparse import lil_matrix

    n = len(Hs)
    free = [i for i in range(n) if i != ref]
    col = {i: k for k, i in enumerate(free)}
    T = [_norm_T(w, h) for w, h in sizes]
    Ti = [np.linalg.inv(t) for t in T]
    ia = np.concatenate([np.full(len(a), i) for i, j, a, b in obs])
    ib = np.concatenate([np.full(len(a), j) for i, j, a, b in obs])
    xa = np.concatenate([a for i, j, a, b in obs])
    xb = np.concatenate([b for i, j, a, b in obs])
    # points in normalized photo coordinates
    na = np.empty_like(xa)
    nb = np.empty_like(xb)
    for i in range(n):
        sa, sb = ia == i, ib == i
        na[sa] = apply_homography(T[i], xa[sa])
        nb[sb] = apply_homography(T[i], xb[sb])
    base = np.stack([Hs[i] @ Ti[i] for i in range(n)])  # normalized photo → mosaic, before the update

    def mats(p):
        M = base.copy()
        for i in free:
            q = p[8 * col[i]: 8 * col[i] + 8]
            D = np.array([[1 + q[0], q[1], q[2]], [q[3], 1 + q[4], q[5]], [q[6], q[7], 1.0]])
            M[i] = base[i] @ D
        return M

    def proj(M, idx, pts):
        Mi = M[idx]
        w = Mi[:, 2, 0] * pts[:, 0] + Mi[:, 2, 1] * pts[:, 1] + Mi[:, 2, 2]
        x = (Mi[:, 0, 0] * pts[:, 0] + Mi[:, 0, 1] * pts[:, 1] + Mi[:, 0, 2]) / w
        y = (Mi[:, 1, 0] * pts[:, 0] + Mi[:, 1, 1] * pts[:, 1] + Mi[:, 1, 2]) / w
        return np.stack([x, y], 1)

    def resid(p):
        M = mats(p)
        return (proj(M, ia, na) - proj(M, ib, nb)).ravel()

    m = len(ia)
    sp = lil_matrix((2 * m, 8 * len(free)), dtype=np.int8)
    for which in (ia, ib):
        for i in free:
            rows = np.flatnonzero(which == i)
            if not len(rows):
                continue
            r2 = np.concatenate([2 * rows, 2 * rows + 1])
            for c in range(8):
                sp[r2, 8 * col[i] + c] = 1
    r0 = resid(np.zeros(8 * len(free)))
    sol = least_squares(resid, np.zeros(8 * len(free)), jac_sparsity=sp, x_scale="jac", loss="soft_l1",
                        f_scale=f_scale, method="trf", max_nfev=200)
    M = mats(sol.x)
    out = np.stack([M[i] @ T[i] for i in range(n)])
    out /= out[:, 2:3, 2:3]
    r1 = sol.fun.reshape(-1, 2)
    return out, np.linalg.norm(r0.reshape(-1, 2), axis=1), np.linalg.norm(r1, axis=1), int(sol.nfev)


# ============================================================================ exposure
def _gains(lows: list, masks: list, sigma_n: float, sigma_g: float) -> tuple[np.ndarray, list]:
    """Per-photo, per-channel gains (n, 3) from overlap means of linear images on a common canvas."""
    n = len(lows)
    A = np.zeros((3, n, n))
    b = np.zeros((3, n))
    alpha, beta = 1.0 / sigma_n ** 2, 1.0 / sigma_g ** 2
    over = []
    for i in range(n):
        A[:, i, i] += 1e-9
        for j in range(n):
            if i == j:
                continue
            ov = masks[i] & masks[j]
            N = int(ov.sum())
            if N < 50:
                continue
            Ii = lows[i][ov].mean(0)
            Ij = lows[j][ov].mean(0)
            A[:, i, i] += N * (alpha * Ii * Ii + beta)
            A[:, i, j] -= N * alpha * Ii * Ij
            b[:, i] += N * beta
            if i < j:
                over.append((i, j, N))
    g = np.stack([np.linalg.solve(A[c], b[c]) for c in range(3)], axis=1)
    return g, over


# ============================================================================ seams
def _centre_labels(masks: list, bboxes: list, shape, centres: np.ndarray, border: float) -> np.ndarray:
    """Voronoi partition by the photos' principal points, kept away from the photos' borders.

    Each pixel goes to the photo with the highest ``min(d_border, border) − 1e-3·|x − centre|``: where
    several photos have data at least ``border`` px inside their edges, the one it is most central in;
    closer to an edge, the photo reaching farthest past it (so seams do not run along a photo's edge,
    which would leave no room for blending).
    """
    H, W = shape
    best = np.full((H, W), -np.inf, np.float32)
    lab = np.full((H, W), -1, np.int16)
    for i, (m, (x0, y0, x1, y1)) in enumerate(zip(masks, bboxes)):
        xs = np.arange(x0, x1, dtype=np.float32) - np.float32(centres[i, 0])
        ys = np.arange(y0, y1, dtype=np.float32) - np.float32(centres[i, 1])
        d = np.sqrt(ys[:, None] ** 2 + xs[None, :] ** 2)
        db = cv2.distanceTransform(np.pad(m.astype(np.uint8), 1), cv2.DIST_L2, 3)[1:-1, 1:-1]
        score = np.minimum(db, np.float32(border)) - np.float32(1e-3) * d
        sub = best[y0:y1, x0:x1]
        upd = (score > sub) & m
        sub[upd] = score[upd]
        lab[y0:y1, x0:x1][upd] = i
    return lab


def _graphcut_labels(imgs: list, masks: list, bboxes: list, shape, init: np.ndarray) -> np.ndarray:
    """OpenCV graph-cut seams on the reduced canvas; falls back to ``init`` where it leaves gaps."""
    finder = cv2.detail.GraphCutSeamFinder("COST_COLOR_GRAD")
    src = [cv2.UMat(np.ascontiguousarray(im.astype(np.float32))) for im in imgs]
    corners = [(int(b[0]), int(b[1])) for b in bboxes]
    # start from the Voronoi partition: the graph cut only moves seams inside overlaps
    ms = [cv2.UMat(np.ascontiguousarray(m.astype(np.uint8) * 255)) for m in masks]
    out = finder.find(src, corners, ms)
    lab = np.full(shape, -1, np.int16)
    for i, (m, (x0, y0, x1, y1)) in enumerate(zip(out, bboxes)):
        mm = (m.get() if isinstance(m, cv2.UMat) else np.asarray(m)) > 0
        mm &= masks[i]
        sub = lab[y0:y1, x0:x1]
        sub[mm & (sub < 0)] = i
    gap = (lab < 0) & (init >= 0)
    lab[gap] = init[gap]
    return lab


def _seam_pixels(labels: np.ndarray):
    """Pairs of 4-neighbour pixels with different labels ≥ 0: dict (i, j) → (N, 2) points (x, y), i < j."""
    out: dict = {}
    for dy, dx in ((0, 1), (1, 0)):
        a = labels[: labels.shape[0] - dy, : labels.shape[1] - dx]
        b = labels[dy:, dx:]
        sel = (a != b) & (a >= 0) & (b >= 0)
        ys, xs = np.nonzero(sel)
        la, lb = a[sel], b[sel]
        for i, j in set(zip(la.tolist(), lb.tolist())):
            k = (min(i, j), max(i, j))
            s = (la == i) & (lb == j)
            pts = np.stack([xs[s] + dx / 2, ys[s] + dy / 2], 1).astype(np.float64)
            out[k] = np.concatenate([out[k], pts]) if k in out else pts
    return out


def _grid_pick(pts: np.ndarray, step: float) -> np.ndarray:
    if not len(pts):
        return pts
    key = np.floor(pts / step).astype(np.int64)
    _, first = np.unique(key[:, 0] * 1_000_003 + key[:, 1], return_index=True)
    return pts[np.sort(first)]


# ============================================================================ main
def build_mosaic(images, *, names=None, intrinsics=None, config: MosaicConfig | None = None,
                 progress=None) -> Mosaic:
    """Mosaic of photos of one near-planar wall (see the module docstring).

    ``images``: BGR (or grey) arrays as OpenCV loads them; ``intrinsics``: one :class:`Camera` for
    all photos or one per photo (only the intrinsics and distortion are used), or None.
    """
    from ..match import MatchConfig, match_images

    cfg = config or MosaicConfig()
    t_all = time.perf_counter()
    times: dict = {}
    n = len(images)
    if n < 1:
        raise InputError("no photos to mosaic", field="images")
    names = list(names) if names is not None else [f"photo_{i}" for i in range(n)]
    if len(names) != n:
        raise InputError(f"{len(names)} names for {n} photos", field="names")
    imgs = [_as_bgr8(im, nm) for im, nm in zip(images, names)]

    def report(k, total, msg):
        if progress is not None:
            progress(k, total, msg)

    # 1. undistortion
    t = time.perf_counter()
    src_cams = None
    if intrinsics is not None:
        src_cams = list(intrinsics) if isinstance(intrinsics, (list, tuple)) else [intrinsics] * n
        if len(src_cams) != n:
            raise InputError(f"{len(src_cams)} cameras for {n} photos", field="intrinsics")
        und, vmask, cams = [], [], []
        for im, c, nm in zip(imgs, src_cams, names):
            u, m, cu = undistort_photo(im, c.copy(name=nm))
            und.append(u)
            vmask.append(m)
            cams.append(cu)
    else:
        log.warning("mosaic without intrinsics: lens distortion is not removed and will show as seam misalignment")
        und, vmask, cams = imgs, [np.ones(im.shape[:2], bool) for im in imgs], None
    sizes = [(u.shape[1], u.shape[0]) for u in und]
    grays = [cv2.cvtColor(u, cv2.COLOR_BGR2GRAY) for u in und]
    times["undistort"] = round(time.perf_counter() - t, 3)

    # 2. overlapping pairs, then precise matches
    t = time.perf_counter()
    report(0, 6, "screening pairs")
    feats = [_screen_features(g, m, cfg.screen_side) for g, m in zip(grays, vmask)]
    cand = []
    screen_thr = 3.0 * max(1.0, max(max(s) for s in sizes) / cfg.screen_side)
    for i in range(n):
        for j in range(i + 1, n):
            k, H = _screen_pair(feats[i], feats[j], screen_thr, cfg.seed)
            if k >= cfg.pair_min_inliers and H is not None and _overlap_ok(H, *sizes[i], *sizes[j]):
                cand.append((i, j, k))
    times["screen"] = round(time.perf_counter() - t, 3)
    t = time.perf_counter()
    mcfg = MatchConfig.preset("planar", ransac_threshold=cfg.pair_threshold, levels=cfg.match_levels,
                              seed=cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    pairs, obs, edges = [], [], []
    for k, (i, j, ks) in enumerate(cand):
        report(1, 6, f"matching pair {k + 1}/{len(cand)}")
        mt = match_images(grays[i], grays[j], mask_a=vmask[i], mask_b=vmask[j], config=mcfg)
        pa, pb = mt.inlier_points()
        rec = {"i": i, "j": j, "a": names[i], "b": names[j], "screen_inliers": ks, "matches": len(mt),
               "inliers": len(pa), "reason": mt.reason}
        if len(pa) < max(12, cfg.pair_min_inliers // 2):
            rec["used"] = False
            pairs.append(rec)
            continue
        sel = _spread_subset(pa, cfg.max_matches_per_pair, rng)
        rec["used"] = True
        pairs.append(rec)
        obs.append((i, j, pa[sel], pb[sel]))
        edges.append((i, j, float(len(pa))))
    times["match"] = round(time.perf_counter() - t, 3)
    if n > 1 and not edges:
        raise RegistrationError(f"no two of the {n} photos overlap enough to be mosaicked ({n * (n - 1) // 2} "
                                f"pair(s) screened, {len(cand)} passed the screening, {len(pairs)} matched without "
                                "enough inliers); photos must overlap by ~30 % or more")

    # 3. reference, spanning tree, joint adjustment
    t = time.perf_counter()
    report(2, 6, "adjusting homographies")
    ref = cfg.reference if 0 <= cfg.reference < n else (_choose_reference(n, edges) if edges else 0)
    parent, order, reached = _spanning_tree(n, edges, ref)
    if not reached.all():
        missing = [names[i] for i in np.flatnonzero(~reached)]
        raise RegistrationError(f"photos {missing} do not overlap the others (no chain of matched pairs to "
                                f"{names[ref]}); remove them or add photos that bridge the gap")
    pair_H = {}
    for i, j, a, b in obs:
        Hab, _ = cv2.findHomography(b, a, 0)  # x_i ≃ H x_j
        pair_H[(i, j)] = Hab
        pair_H[(j, i)] = np.linalg.inv(Hab)
    Hs = np.zeros((n, 3, 3))
    Hs[ref] = np.diag([cfg.scale, cfg.scale, 1.0])
    for v in order[1:]:
        Hs[v] = Hs[parent[v]] @ pair_H[(parent[v], v)]
        Hs[v] /= Hs[v][2, 2]
    adj_rep: dict = {"reference": names[ref]}
    if obs:
        r_before = None
        if cfg.adjust and n > 1:
            Hs, r_before, r_after, nfev = _adjust(Hs, sizes, ref, obs, cfg.adjust_f_scale)
            adj_rep.update(nfev=nfev, residual_px_before={"median": float(np.median(r_before)),
                                                          "p90": float(np.percentile(r_before, 90))})
        res = []
        for i, j, a, b in obs:
            d = np.linalg.norm(apply_homography(Hs[i], a) - apply_homography(Hs[j], b), axis=1)
            res.append(d)
            for rec in pairs:
                if rec["i"] == i and rec["j"] == j:
                    rec["residual_px"] = {"median": float(np.median(d)), "p90": float(np.percentile(d, 90)),
                                          "max": float(d.max())}
        allr = np.concatenate(res)
        adj_rep["residual_px"] = {"median": float(np.median(allr)), "p90": float(np.percentile(allr, 90)),
                                  "max": float(allr.max()), "n": int(len(allr))}
    times["adjust"] = round(time.perf_counter() - t, 3)

    # canvas
    corners = []
    for i in range(n):
        w, h = sizes[i]
        c = apply_homography(Hs[i], [[-0.5, -0.5], [w - 0.5, -0.5], [w - 0.5, h - 0.5], [-0.5, h - 0.5]])
        if not np.isfinite(c).all():
            raise RegistrationError(f"photo {names[i]} maps to infinity in the mosaic (a photo of another plane, "
                                    "or a wrong match chain)")
        corners.append(c)
    allc = np.concatenate(corners)
    x0, y0 = np.floor(allc.min(0) + 0.5)
    x1, y1 = np.ceil(allc.max(0) - 0.5)
    Wc, Hc = int(x1 - x0 + 1), int(y1 - y0 + 1)
    if max(Wc, Hc) > cfg.max_side:
        raise RegistrationError(f"the mosaic would be {Wc}×{Hc} px (max_side {cfg.max_side}): the photos are "
                                "probably not of one plane, or a pair was mismatched; check report pairs")
    Tsh = np.array([[1, 0, -x0], [0, 1, -y0], [0, 0, 1.0]])
    Hs = np.stack([Tsh @ H for H in Hs])
    Hs /= Hs[:, 2:3, 2:3]

    # 4. warp every photo (bbox), exposure gains on a reduced canvas
    t = time.perf_counter()
    report(3, 6, "warping photos")
    bboxes, warped, wmask = [], [], []
    for i in range(n):
        c = apply_homography(Tsh, corners[i])
        bx0, by0 = np.maximum(np.floor(c.min(0)).astype(int), 0)
        bx1, by1 = np.minimum(np.ceil(c.max(0)).astype(int) + 1, [Wc, Hc])
        T = np.array([[1, 0, -bx0], [0, 1, -by0], [0, 0, 1.0]]) @ Hs[i]
        size = (int(bx1 - bx0), int(by1 - by0))
        wi = cv2.warpPerspective(und[i], T, size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        wm = cv2.warpPerspective(vmask[i].astype(np.uint8) * 255, T, size, flags=cv2.INTER_LINEAR,
                                 borderMode=cv2.BORDER_CONSTANT)
        wm = cv2.erode((wm >= 254).astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
        bboxes.append((int(bx0), int(by0), int(bx1), int(by1)))
        warped.append(wi)
        wmask.append(wm)
    f_low = min(1.0, 1200.0 / max(Wc, Hc))
    Wl, Hl = max(1, round(Wc * f_low)), max(1, round(Hc * f_low))

    def to_low(arr, interp):
        out = []
        for a, (bx0, by0, bx1, by1) in zip(arr, bboxes):
            canvas = np.zeros((Hc, Wc) + a.shape[2:], a.dtype) if f_low == 1.0 else None
            if canvas is not None:
                canvas[by0:by1, bx0:bx1] = a
                out.append(canvas)
                continue
            S = np.array([[f_low, 0, (f_low - 1) / 2 + f_low * bx0], [0, f_low, (f_low - 1) / 2 + f_low * by0],
                          [0, 0, 1]])
            out.append(cv2.warpAffine(a, S[:2], (Wl, Hl), flags=interp, borderMode=cv2.BORDER_CONSTANT))
        return out

    low_m = [m > 0 for m in to_low([m.astype(np.uint8) for m in wmask], cv2.INTER_NEAREST)]
    gains = np.ones((n, 3))
    gain_rep: dict = {}
    if cfg.exposure and n > 1:
        low_lin = [srgb_to_linear(im) for im in to_low(warped, cv2.INTER_AREA)]
        gains, over = _gains(low_lin, low_m, cfg.exposure_sigma_n, cfg.exposure_sigma_g)
        gain_rep = {"gains_bgr": gains.tolist(), "overlaps": len(over)}
    if not np.isfinite(gains).all() or (gains <= 0).any():
        log.warning("exposure compensation failed (gains %s): not applied", gains.tolist())
        gains = np.ones((n, 3))
    for i in range(n):
        if np.allclose(gains[i], 1.0):
            continue
        lin = srgb_to_linear(warped[i]) * gains[i].astype(np.float32)[None, None, :]
        warped[i] = np.clip(linear_to_srgb(lin) * 255 + 0.5, 0, 255).astype(np.uint8)
    times["warp_exposure"] = round(time.perf_counter() - t, 3)

    # 5. seams
    t = time.perf_counter()
    report(4, 6, "finding seams")
    f_seam = min(1.0, math.sqrt(cfg.seam_megapix * 1e6 / (Wc * Hc)))
    Ws, Hs_ = max(1, round(Wc * f_seam)), max(1, round(Hc * f_seam))
    sb = []
    s_img, s_m = [], []
    for i, (bx0, by0, bx1, by1) in enumerate(bboxes):
        sx0, sy0 = int(math.floor(bx0 * f_seam)), int(math.floor(by0 * f_seam))
        sx1, sy1 = min(Ws, int(math.ceil(bx1 * f_seam))), min(Hs_, int(math.ceil(by1 * f_seam)))
        S = np.array([[f_seam, 0, (f_seam - 1) / 2 + f_seam * bx0 - sx0],
                      [0, f_seam, (f_seam - 1) / 2 + f_seam * by0 - sy0]])
        sz = (max(1, sx1 - sx0), max(1, sy1 - sy0))
        s_img.append(cv2.warpAffine(warped[i], S, sz, flags=cv2.INTER_AREA))
        s_m.append(cv2.warpAffine(wmask[i].astype(np.uint8), S, sz, flags=cv2.INTER_NEAREST) > 0)
        sb.append((sx0, sy0, sx0 + sz[0], sy0 + sz[1]))
    centres = np.stack([apply_homography(Hs[i], [[sizes[i][0] / 2 - 0.5, sizes[i][1] / 2 - 0.5]])[0]
                        if cams is None else apply_homography(Hs[i], [[cams[i].cx, cams[i].cy]])[0] for i in range(n)])
    lab_s = _centre_labels(s_m, sb, (Hs_, Ws), (centres + 0.5) * f_seam - 0.5, cfg.seam_border_px * f_seam)
    seam_method = "voronoi"
    if cfg.seam == "graphcut" and n > 1:
        try:
            lab_s = _graphcut_labels(s_img, s_m, sb, (Hs_, Ws), lab_s)
            seam_method = "graphcut"
        except cv2.error as e:  # pragma: no cover - depends on the OpenCV build
            log.warning("graph-cut seam finder failed (%s): Voronoi seams used", e)
    labels = cv2.resize(lab_s, (Wc, Hc), interpolation=cv2.INTER_NEAREST).astype(np.int16) if f_seam < 1 \
        else lab_s.astype(np.int16)
    # a label whose photo has no data at full resolution → the Voronoi label there
    bad = np.zeros((Hc, Wc), bool)
    anyv = np.zeros((Hc, Wc), bool)
    for i, (bx0, by0, bx1, by1) in enumerate(bboxes):
        sub = labels[by0:by1, bx0:bx1]
        bad[by0:by1, bx0:bx1] |= (sub == i) & ~wmask[i]
        anyv[by0:by1, bx0:bx1] |= wmask[i]
    bad |= (labels < 0) & anyv
    bad |= (labels >= 0) & ~anyv
    if bad.any():
        vor = _centre_labels(wmask, bboxes, (Hc, Wc), centres, cfg.seam_border_px)
        labels[bad] = vor[bad]
    times["seams"] = round(time.perf_counter() - t, 3)

    # 6. bands from the overlaps, multi-band blending
    t = time.perf_counter()
    report(5, 6, "blending")
    seam_px = _seam_pixels(labels)
    dists, pooled = {}, []
    for (i, j), pts in seam_px.items():
        ov = np.zeros((Hl, Wl), np.uint8)
        ov[low_m[i] & low_m[j]] = 1
        d = cv2.distanceTransform(np.pad(ov, 1), cv2.DIST_L2, 3)[1:-1, 1:-1] / f_low
        q = np.clip(np.round((pts + 0.5) * f_low - 0.5).astype(int), 0, [Wl - 1, Hl - 1])
        dd = d[q[:, 1], q[:, 0]]
        pooled.append(dd)
        dists[f"{i}-{j}"] = {"seam_px": int(len(dd)), "median_half_width_px": float(np.median(dd))}
    if cfg.bands > 0:
        bands = cfg.bands
    elif pooled:
        # the seam's distance to the border of its overlap, pooled over all seam pixels: its lower quartile
        d25 = float(np.percentile(np.concatenate(pooled), 25))
        bands = int(np.clip(math.floor(math.log2(max(d25, 2.0))) - 1, 1, cfg.max_bands))
    else:
        bands = cfg.max_bands
    blender = cv2.detail.MultiBandBlender(0, bands)
    blender.prepare((0, 0, Wc, Hc))
    for i, (bx0, by0, bx1, by1) in enumerate(bboxes):
        lab_i = labels[by0:by1, bx0:bx1] == i
        if not lab_i.any():
            continue
        filled = fill_invalid(warped[i], wmask[i])
        blender.feed(np.clip(filled + 0.5, 0, 255).astype(np.int16), lab_i.astype(np.uint8) * 255,
                     (int(bx0), int(by0)))
    out, out_mask = blender.blend(None, None)
    image = np.clip(np.asarray(out), 0, 255).astype(np.uint8)
    mask = np.asarray(out_mask) > 0
    image[~mask] = 0
    times["blend"] = round(time.perf_counter() - t, 3)

    # 7. seam error
    t = time.perf_counter()
    seams, seam_rep = {}, {}
    if cfg.seam_probe_step > 0:
        seams, seam_rep = _measure_seams(seam_px, warped, wmask, bboxes, cfg)
    times["seam_error"] = round(time.perf_counter() - t, 3)
    times["total"] = round(time.perf_counter() - t_all, 3)
    report(6, 6, "done")
    rep = {"photos": n, "size": [Wc, Hc], "reference": names[ref], "pairs_screened": len(cand),
           "pairs_used": len(obs), "adjustment": adj_rep, "exposure": gain_rep, "seam_method": seam_method,
           "bands": bands, "seam_overlap_half_width_px": dists, "seams": seam_rep,
           "undistorted": cams is not None, "coverage": float(mask.mean()), "times_s": times}
    log.info("mosaic of %d photos: %d×%d px, %d pairs, residual median %.2f px, %d bands, seam error median %s px",
             n, Wc, Hc, len(obs), adj_rep.get("residual_px", {}).get("median", float("nan")), bands,
             seam_rep.get("all", {}).get("median"))
    return Mosaic(image=image, mask=mask, labels=labels, homographies=Hs, names=names, cameras=cams,
                  source_cameras=src_cams, gains=gains, reference=ref, bands=bands, pairs=pairs, seams=seams,
                  report=rep)


def _measure_seams(seam_px: dict, warped: list, wmask: list, bboxes: list, cfg: MosaicConfig):
    """NCC displacement of photo j against photo i at probes along each seam (i, j)."""
    from ..match import refine_ncc

    half = cfg.seam_probe_template // 2
    margin = half + cfg.seam_probe_search + 3
    seams, rep = {}, {}
    alld = []
    for (i, j), pts in sorted(seam_px.items()):
        probes = _grid_pick(pts, cfg.seam_probe_step)
        ai, aj = bboxes[i], bboxes[j]
        x0, y0 = max(ai[0], aj[0]), max(ai[1], aj[1])
        x1, y1 = min(ai[2], aj[2]), min(ai[3], aj[3])
        inside = ((probes[:, 0] >= x0 + margin) & (probes[:, 0] < x1 - margin) & (probes[:, 1] >= y0 + margin)
                  & (probes[:, 1] < y1 - margin))
        probes = probes[inside]
        if len(probes) < 3 or x1 <= x0 or y1 <= y0:
            continue
        ci = warped[i][y0 - ai[1]:y1 - ai[1], x0 - ai[0]:x1 - ai[0]]
        cj = warped[j][y0 - aj[1]:y1 - aj[1], x0 - aj[0]:x1 - aj[0]]
        mi = wmask[i][y0 - ai[1]:y1 - ai[1], x0 - ai[0]:x1 - ai[0]]
        mj = wmask[j][y0 - aj[1]:y1 - aj[1], x0 - aj[0]:x1 - aj[0]]
        loc = probes - [x0, y0]
        pb, score, ok = refine_ncc(ci, cj, loc, loc, template=cfg.seam_probe_template, search=cfg.seam_probe_search,
                                   mask_a=mi, mask_b=mj, min_std=4.0, min_score=0.8, max_ambiguity=0.9)
        d = pb - loc
        seams[(i, j)] = {"points": probes, "shift": d, "score": score, "ok": ok}
        dn = np.linalg.norm(d[ok], axis=1)
        if len(dn):
            alld.append(dn)
            rep[f"{i}-{j}"] = {"probes": int(len(probes)), "measured": int(ok.sum()),
                               "median": float(np.median(dn)), "p90": float(np.percentile(dn, 90)),
                               "max": float(dn.max())}
    if alld:
        a = np.concatenate(alld)
        rep["all"] = {"measured": int(len(a)), "median": float(np.median(a)), "p90": float(np.percentile(a, 90)),
                      "max": float(a.max()), "rms": float(np.sqrt(np.mean(a * a)))}
    return seams, rep

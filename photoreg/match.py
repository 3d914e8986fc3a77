"""Pyramid SIFT + normalized cross-correlation matching, photo↔photo and photo↔render.

The seed method: SIFT on the *top* level of an image pyramid (the image downscaled by
``2**levels``), descriptors matched with a FLANN k-d tree (Lowe ratio + mutual check); each
match is passed down to the original resolution, where normalized cross-correlation (NCC)
searches near the propagated position for a match of higher precision; RANSAC removes outliers.

* The NCC template is a square of ``ncc_template`` pixels around the point in image A. The
  search window in B is *warped into A's frame* with the local similarity given by the two SIFT
  keypoints (scale ratio and orientation difference), so scale and rotation changes between the
  images do not spoil the correlation. Where B is the finer image by a factor ≥ 2, B is sampled
  from its own pyramid level (no aliasing). The peak is located to sub-pixel precision by a
  quadratic fit on the 3×3 neighbourhood, then the window is re-centred and fitted again (less
  pixel-locking bias). A peak below ``ncc_min``, or with a second local maximum above
  ``ncc_ambiguity × peak``, or on the border of the search window, is dropped.
* Cross-modal preprocessing (``preprocess``): ``equalize`` (histogram equalization over the
  valid pixels), ``clahe``, ``gradient`` (gradient magnitude normalized by its local mean: insensitive to
  contrast reversals and to the radiometric transfer between laser intensity and photo). NCC can run on
  the raw grey values, on gradient magnitudes or on high-passed grey values (``ncc_preprocess``:
  ``highpass`` subtracts a Gaussian blur of σ = ``ncc_highpass_sigma``, so the photo's shading and the
  scanner's incidence falloff, slow differences that otherwise dominate a template's variance, drop out).
* Guided matching can check each match forward–backward (``ncc_backward_px``): B's template at the match,
  searched back in A, must land within that distance of the start. Cross-modal matches that fail it are
  located by neither image alone (measured on the synthetic grotto at the true pose: they carry most of
  the > 1 px errors).
* Masks (``True`` = valid pixel, e.g. the render's ``mask``) keep features and templates off
  invalid pixels; invalid pixels are filled smoothly (push–pull) first so that their borders do not create
  edges.
* Verification: fundamental matrix (photo↔photo, photo↔perspective render), homography (planar
  scenes) or none (leave it to PnP-RANSAC in resection). OpenCV's USAC MAGSAC++ by default.

Coordinates are full-resolution pixels in the OpenCV convention ((0, 0) is the centre of the top-left
pixel). A pyramid level ``l`` pixel ``x_l`` is ``x = (x_l + 0.5)·2**l − 0.5`` at full resolution.

Bad input (empty or uniform images, everything masked, too few features) gives an empty
:class:`Matches` whose ``reason`` says why; malformed input (wrong shapes or types) raises
:class:`~photoreg.errors.InputError`.

Typical use::

    m = match_images(photo_a, photo_b)                                   # relative orientation
    m = match_images(photo, render.image_u8, mask_b=render.mask,         # photo ↔ scan render
                     config=MatchConfig.preset("render"))
    xyz = render.surface_points(m.pts_b[m.inliers])                      # → 2D–3D for resection
    m = guided_match(render.image_u8, photo, lambda uv: cam.project(render.surface_points(uv)),
                     search_radius_px=12, mask_a=render.mask)            # with an approximate pose

Images are BGR (OpenCV order) when they have colour; a colour render's ``image_u8`` is RGB, so
pass ``image_u8[:, :, ::-1]`` (:func:`match_candidates` does this for Render objects).

Measured (tools/bench_match.py): on Strecha fountain-P11 pairs at 3072×2048 the pyramid+NCC
matches lie a median 0.12–0.26 px from the ground-truth epipolar lines (full-resolution SIFT
0.15–0.30 px) in 1/5–1/7 of the time; on the synthetic grotto, CLAHE on both images roughly
triples the correct photo↔render matches over plain grey values; on KITTI (sparse mobile LiDAR
reflectance) SIFT finds no correct match at all and guided NCC with the true pose is only a few
times above chance — direct methods (photoreg.refine) are the tool there.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import cv2
import numpy as np

from .config import bounded, check_bounds
from .errors import ConfigError, InputError

log = logging.getLogger(__name__)

__all__ = ["MatchConfig", "Matches", "to_gray", "preprocess_image", "match_images", "guided_match",
           "refine_ncc", "verify_matches", "draw_matches", "symmetric_epipolar_distance",
           "fundamental_from_cameras", "detect_sift", "match_descriptors", "match_candidates"]

Preprocess = Literal["none", "equalize", "clahe", "gradient"]
Verify = Literal["fundamental", "homography", "none"]
_PREPROCESS = ("none", "equalize", "clahe", "gradient")
_VERIFY = ("fundamental", "homography", "none")
_RANSAC = ("magsac", "ransac", "usac_default", "usac_accurate", "lmeds")
_MATCHER = ("flann", "bf")
_NCC_PRE = ("none", "gradient", "highpass")
_WARP = ("local", "similarity", "global", "none")


@dataclass
class MatchConfig:
    """Options of :func:`match_images` / :func:`guided_match` (TOML table ``[match]``)."""

    #: pyramid levels above full resolution: SIFT runs on the image downscaled by 2**levels
    levels: int = bounded(2, ge=0, le=6)
    #: fewer levels are used where the top level's longer side would fall below this (small images)
    min_top_size: int = bounded(480, ge=16)
    rootsift: bool = True
    #: Lowe ratio (nearest / second-nearest descriptor distance)
    ratio: float = bounded(0.8, gt=0, le=1)
    #: keep only matches that are each other's nearest neighbour
    mutual: bool = True
    #: SIFT features per image at the top level (strongest kept; 0 = no limit)
    max_features: int = bounded(8000, ge=0)
    #: SIFT contrast threshold (OpenCV default 0.04; lower finds more features in low-contrast renders)
    contrast_threshold: float = bounded(0.04, gt=0)
    #: descriptor matcher: FLANN randomized k-d trees or brute force
    matcher: Literal["flann", "bf"] = "flann"
    flann_trees: int = bounded(4, ge=1)
    flann_checks: int = bounded(64, ge=1)
    #: preprocessing of both images before SIFT
    preprocess: Preprocess = "none"
    clahe_clip: float = bounded(3.0, gt=0)
    clahe_tiles: int = bounded(8, ge=1)
    #: refine every propagated match by NCC at full resolution
    ncc: bool = True
    #: template side in pixels (odd) at full resolution of image A
    ncc_template: int = bounded(21, ge=5)
    #: search radius in pixels (in A's frame) around the propagated position
    ncc_search: int = bounded(8, ge=1)
    #: minimum NCC peak
    ncc_min: float = bounded(0.7, ge=-1, le=1)
    #: drop a match whose second local NCC maximum reaches this fraction of the peak (ambiguous)
    ncc_ambiguity: float = bounded(0.9, gt=0, le=1)
    #: warp of B's window into A's frame: the scale ratio and orientation difference of the SIFT keypoints,
    #: per match ("similarity"), as the median over the ``ncc_warp_neighbors`` nearest seeds ("local"), as the
    #: median over all seeds ("global"), or none
    ncc_warp: Literal["local", "similarity", "global", "none"] = "local"
    ncc_warp_neighbors: int = bounded(12, ge=1)
    #: correlate grey values, gradient magnitudes, or high-passed grey values (grey minus its Gaussian blur of
    #: ``ncc_highpass_sigma``: removes shading and other slow radiometric differences between the images)
    ncc_preprocess: Literal["none", "gradient", "highpass"] = "none"
    ncc_highpass_sigma: float = bounded(4.0, gt=0)
    #: templates with a grey-value standard deviation below this (0..255 scale) are not matched
    ncc_min_std: float = bounded(2.0, ge=0)
    #: minimum fraction of valid (unmasked) pixels in the template and in B's window at the peak
    ncc_min_valid: float = bounded(0.8, ge=0, le=1)
    #: guided matching: minimum distance (A pixels) between the corners searched (0: ¾ of the template half-size)
    guided_spacing_px: float = bounded(0.0, ge=0)
    #: guided matching: forward–backward check — B's template at the match is searched back in A and the match is
    #: dropped when it lands more than this many A pixels from where it started (0: no check)
    ncc_backward_px: float = bounded(0.0, ge=0)
    #: NCC passes: the second re-centres the window on the sub-pixel peak and fits again
    ncc_iterations: int = bounded(2, ge=1)
    #: least-squares matching after NCC: affine shape + linear radiometry per patch (higher precision)
    lsm: bool = True
    lsm_iterations: int = bounded(10, ge=1)
    #: drop LSM results whose a-posteriori position standard deviation exceeds this (A pixels)
    lsm_max_sigma: float = bounded(0.3, gt=0)
    #: what to do with matches where LSM fails: "drop" them or "keep" the NCC position
    lsm_fallback: Literal["drop", "keep"] = "drop"
    #: geometric verification of the final matches
    verify: Verify = "fundamental"
    ransac_method: Literal["magsac", "ransac", "usac_default", "usac_accurate", "lmeds"] = "magsac"
    #: RANSAC threshold in full-resolution pixels (epipolar distance or homography transfer error)
    ransac_threshold: float = bounded(1.0, gt=0)
    ransac_confidence: float = bounded(0.9999, gt=0, lt=1)
    ransac_max_iters: int = bounded(10000, ge=1)
    #: fewer matches than this before verification → empty result
    min_matches: int = bounded(8, ge=1)
    #: features are kept this many full-resolution pixels away from masked pixels
    mask_margin: int = bounded(8, ge=0)
    #: random seed (FLANN trees, RANSAC) for reproducible results
    seed: int = bounded(0, ge=0)

    def __post_init__(self):
        def _chk(name, allowed):
            v = getattr(self, name)
            if v not in allowed:
                raise ConfigError(f"{v!r} is not one of {list(allowed)}", field=f"match.{name}")

        _chk("preprocess", _PREPROCESS)
        _chk("verify", _VERIFY)
        _chk("ransac_method", _RANSAC)
        _chk("matcher", _MATCHER)
        _chk("ncc_preprocess", _NCC_PRE)
        _chk("ncc_warp", _WARP)
        check_bounds(self, "match")
        if self.ncc_template % 2 == 0:
            raise ConfigError(f"ncc_template must be odd, got {self.ncc_template}", field="match.ncc_template")

    def replace(self, **changes) -> MatchConfig:
        return dataclasses.replace(self, **changes)

    @classmethod
    def preset(cls, name: str, **changes) -> MatchConfig:
        """Measured starting points (tools/bench_match.py, synthetic grotto photo ↔ intensity render).

        ``photo``: photo↔photo, F. ``render``: photo↔scan render — CLAHE on both images, ratio 0.9,
        31 px NCC templates, a coarser SIFT level (top ≥ 300 px: the render's splats make it blurrier than
        the photo), lower SIFT contrast threshold, F with a 2 px threshold (render resampling).
        ``render_guided``: for :func:`guided_match` with a render template (no LSM: it fits the splats).
        ``render_locate``: guided photo→render matching at a good pose (locate_photo's refinement rounds):
        41 px templates (≈ 9 scan points across at ≈ 4.5 px per point), NCC on high-passed grey (σ 4 px),
        corners every 7.5 px, forward–backward check at 0.3 px. Synthetic grotto at the true pose
        (tests/test_resection.py oracle, 12 photos, 2 seeds): RMSE 0.92 → 0.43 px, pose error unchanged or
        smaller, with the edge clearance of locate_photo (see the issue-5 note).
        ``planar``: homography."""
        presets = {
            "photo": {},
            "render": {"preprocess": "clahe", "ransac_threshold": 2.0, "ratio": 0.9, "ncc_template": 31,
                       "min_top_size": 300, "contrast_threshold": 0.02},
            "render_guided": {"preprocess": "clahe", "ransac_threshold": 2.0, "ncc_min": 0.5, "lsm": False},
            "render_locate": {"preprocess": "clahe", "ransac_threshold": 2.0, "ncc_min": 0.5, "lsm": False,
                              "ncc_template": 41, "ncc_preprocess": "highpass", "ncc_highpass_sigma": 4.0,
                              "ncc_backward_px": 0.3, "guided_spacing_px": 7.5},
            "planar": {"verify": "homography", "ransac_threshold": 1.5},
        }
        if name not in presets:
            raise ConfigError(f"unknown match preset {name!r}; expected one of {', '.join(presets)}",
                              field="match.preset")
        return cls(**{**presets[name], **changes})


@dataclass
class Matches:
    """Correspondences between image A and image B.

    ``pts_a``/``pts_b`` are (N, 2) float64 full-resolution sub-pixel coordinates, ``scores`` the
    NCC peaks (NaN where NCC was not run), ``inliers`` the verification result (all ``True`` when
    ``verify="none"``), ``model`` the 3×3 F or H (None without verification). ``reason`` says why
    there are no (or too few) matches; ``stats`` counts what each stage kept, with timings.
    """

    pts_a: np.ndarray
    pts_b: np.ndarray
    scores: np.ndarray
    inliers: np.ndarray
    reason: str = ""
    stats: dict = field(default_factory=dict)
    model: np.ndarray | None = None
    #: "fundamental", "homography" or "" (no model)
    model_kind: str = ""
    #: descriptor distance ratio of each match (NaN for guided NCC matches)
    ratios: np.ndarray | None = None

    def __post_init__(self):
        self.pts_a = np.asarray(self.pts_a, dtype=np.float64).reshape(-1, 2)
        self.pts_b = np.asarray(self.pts_b, dtype=np.float64).reshape(-1, 2)
        n = len(self.pts_a)
        self.scores = np.asarray(self.scores, dtype=np.float64).reshape(n)
        self.inliers = np.asarray(self.inliers, dtype=bool).reshape(n)
        self.ratios = (np.full(n, np.nan) if self.ratios is None
                       else np.asarray(self.ratios, dtype=np.float64).reshape(n))

    @classmethod
    def empty(cls, reason: str, stats: dict | None = None) -> Matches:
        z = np.zeros((0, 2))
        return cls(z, z.copy(), np.zeros(0), np.zeros(0, bool), reason=reason, stats=dict(stats or {}))

    def __len__(self) -> int:
        return len(self.pts_a)

    @property
    def n_inliers(self) -> int:
        return int(self.inliers.sum())

    def inlier_points(self) -> tuple[np.ndarray, np.ndarray]:
        return self.pts_a[self.inliers], self.pts_b[self.inliers]

    def subset(self, keep) -> Matches:
        keep = np.asarray(keep)
        return dataclasses.replace(self, pts_a=self.pts_a[keep], pts_b=self.pts_b[keep], scores=self.scores[keep],
                                   inliers=self.inliers[keep], ratios=self.ratios[keep])

    def swapped(self) -> Matches:
        """The same matches from B to A (the model is transposed / inverted accordingly)."""
        model = self.model
        if model is not None:
            model = model.T.copy() if self.model_kind == "fundamental" else np.linalg.inv(model)
        return dataclasses.replace(self, pts_a=self.pts_b.copy(), pts_b=self.pts_a.copy(), model=model)

    def to_dict(self) -> dict:
        return {"n_matches": len(self), "n_inliers": self.n_inliers, "reason": self.reason,
                "model_kind": self.model_kind,
                "model": None if self.model is None else np.asarray(self.model).tolist(),
                "stats": self.stats}


# ============================================================================ grey images
def _robust_range(values: np.ndarray, lo_pct=0.1, hi_pct=99.9) -> tuple[float, float]:
    v = values.ravel()
    if v.size > 1_000_000:
        v = v[:: v.size // 1_000_000 + 1]
    v = v[np.isfinite(v)]
    if v.size == 0:
        return 0.0, 1.0
    lo, hi = np.percentile(v, [lo_pct, hi_pct])
    if not hi > lo:
        lo, hi = float(v.min()), float(v.max())
    return float(lo), float(hi)


def to_gray(image, dtype=np.uint8) -> np.ndarray:
    """The one place where images become single-channel grey.

    Accepts (H, W), (H, W, 1), (H, W, 3) BGR and (H, W, 4) BGRA arrays of uint8, uint16, other
    integers, bool or float. uint8 is kept as is; 16-bit and other integers are stretched
    between their 0.1 and 99.9 percentiles; floats within [0, 1] are scaled by 255, other floats
    stretched like integers. NaN/inf become 0. ``dtype=np.uint8`` (default) returns uint8,
    ``dtype=np.float32`` the same grey values as float32 in [0, 1] (no quantization).
    """
    if image is None:
        raise InputError("image is None (was it read correctly?)", field="image")
    img = np.asarray(image)
    if img.dtype == object or img.size == 0 or img.ndim not in (2, 3):
        raise InputError(f"expected an (H, W) or (H, W, C) image array, got shape {img.shape} dtype {img.dtype}",
                         field="image")
    if img.ndim == 3:
        c = img.shape[2]
        if c == 1:
            img = img[:, :, 0]
        elif c in (3, 4):
            if img.dtype == np.bool_:
                img = img.astype(np.uint8) * 255
            work = img if img.dtype in (np.uint8, np.uint16, np.float32) else img.astype(np.float32)
            if work.dtype == np.float32:
                work = np.nan_to_num(work, nan=0.0, posinf=0.0, neginf=0.0)
            img = cv2.cvtColor(np.ascontiguousarray(work), cv2.COLOR_BGR2GRAY if c == 3 else cv2.COLOR_BGRA2GRAY)
        else:
            raise InputError(f"expected 1, 3 (BGR) or 4 (BGRA) channels, got {c}", field="image")
    out_float = np.dtype(dtype) == np.float32
    if img.dtype == np.uint8:
        return img.astype(np.float32) / 255.0 if out_float else np.ascontiguousarray(img)
    if img.dtype == np.bool_:
        g = img.astype(np.float32)
    elif np.issubdtype(img.dtype, np.integer):
        lo, hi = _robust_range(img)
        g = (img.astype(np.float32) - lo) / max(hi - lo, 1e-12)
    elif np.issubdtype(img.dtype, np.floating):
        f = img.astype(np.float32)
        finite = np.isfinite(f)
        f = np.where(finite, f, 0.0).astype(np.float32)
        fv = f[finite] if not finite.all() else f
        if fv.size and fv.min() >= -1e-6 and fv.max() <= 1.0 + 1e-6:
            g = f
        else:
            lo, hi = _robust_range(fv)
            g = (f - lo) / max(hi - lo, 1e-12)
    else:
        raise InputError(f"unsupported image dtype {img.dtype}", field="image")
    g = np.clip(g, 0.0, 1.0).astype(np.float32)
    if out_float:
        return g
    return (g * 255.0 + 0.5).astype(np.uint8)


def _check_mask(mask, shape, which: str) -> np.ndarray | None:
    if mask is None:
        return None
    m = np.asarray(mask)
    if m.ndim == 3 and m.shape[2] == 1:
        m = m[:, :, 0]
    if m.shape != tuple(shape):
        raise InputError(f"mask of image {which} has shape {m.shape}, the image is {tuple(shape)}",
                         field=f"mask_{which.lower()}")
    return m.astype(bool) if m.dtype == np.bool_ else m > 0


def _fill_invalid(g: np.ndarray, mask: np.ndarray | None) -> np.ndarray:
    """Fill masked-out pixels of float image ``g`` smoothly from the valid ones (push–pull)."""
    if mask is None or mask.all():
        return g
    if not mask.any():
        return np.zeros_like(g)
    w = mask.astype(np.float32)
    v = g * w
    levels = [(v, w)]
    while min(levels[-1][0].shape) > 4:
        v2, w2 = cv2.pyrDown(levels[-1][0]), cv2.pyrDown(levels[-1][1])
        levels.append((v2, w2))
    # pull: from the coarsest, fill pixels with little weight from the level above
    fv, fw = levels[-1]
    est = np.where(fw > 1e-6, fv / np.maximum(fw, 1e-6), float(g[mask].mean())).astype(np.float32)
    for v_l, w_l in reversed(levels[:-1]):
        up = cv2.resize(est, (v_l.shape[1], v_l.shape[0]), interpolation=cv2.INTER_LINEAR)
        a = np.clip(w_l, 0.0, 1.0)
        own = np.where(w_l > 1e-6, v_l / np.maximum(w_l, 1e-6), up)
        est = (a * own + (1 - a) * up).astype(np.float32)
    return np.where(mask, g, est).astype(np.float32)


def _gradient_magnitude(g: np.ndarray, sigma: float = 1.0) -> np.ndarray:
    if sigma > 0:
        g = cv2.GaussianBlur(g, (0, 0), sigma)
    gx = cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3)
    return cv2.magnitude(gx, gy)


def _highpass(g: np.ndarray, sigma: float) -> np.ndarray:
    """``g`` minus its Gaussian blur (σ = ``sigma`` px): keeps texture, drops shading."""
    g = g.astype(np.float32)
    return (g - cv2.GaussianBlur(g, (0, 0), float(sigma), borderType=cv2.BORDER_REFLECT)).astype(np.float32)


def preprocess_image(gray, method: str = "none", mask=None, *, clahe_clip: float = 3.0,
                     clahe_tiles: int = 8) -> np.ndarray:
    """Radiometric normalization of a grey image for matching (uint8 out).

    ``none``: as is; ``equalize``: histogram equalization computed over the valid pixels;
    ``clahe``: contrast-limited adaptive equalization; ``gradient``: gradient magnitude divided
    by its local mean (a local contrast normalization, blind to the sign and scale of edges).
    Masked pixels are filled smoothly first so the mask border creates no edges.
    """
    if method not in _PREPROCESS:
        raise ConfigError(f"{method!r} is not one of {list(_PREPROCESS)}", field="match.preprocess")
    g8 = to_gray(gray)
    m = _check_mask(mask, g8.shape, "A")
    if method == "none" and m is None:
        return g8
    g = _fill_invalid(g8.astype(np.float32), m)
    if method == "none":
        return np.clip(g + 0.5, 0, 255).astype(np.uint8)
    if method == "equalize":
        vals = g8[m] if m is not None else g8.ravel()
        if vals.size == 0:
            return np.zeros_like(g8)
        hist = np.bincount(vals.ravel(), minlength=256).astype(np.float64)
        cdf = np.cumsum(hist)
        cdf = (cdf - cdf[0]) / max(cdf[-1] - cdf[0], 1.0)
        lut = np.clip(np.round(cdf * 255), 0, 255).astype(np.uint8)
        return lut[np.clip(g + 0.5, 0, 255).astype(np.uint8)]
    if method == "clahe":
        t = max(1, int(clahe_tiles))
        return cv2.createCLAHE(clipLimit=float(clahe_clip), tileGridSize=(t, t)).apply(
            np.clip(g + 0.5, 0, 255).astype(np.uint8))
    # gradient: magnitude / local mean magnitude
    mag = _gradient_magnitude(g, 1.0)
    if m is not None:
        mag[~m] = 0
    s = max(8.0, 0.02 * max(g.shape))
    local = cv2.GaussianBlur(mag, (0, 0), s)
    norm = mag / (local + 1e-3 * float(mag.max() + 1e-6) + 1e-6)
    lo, hi = _robust_range(norm, 0.0, 99.5)
    return np.clip(norm / max(hi, 1e-6) * 255.0 + 0.5, 0, 255).astype(np.uint8)


# ============================================================================ pyramid + SIFT
def _n_levels(shape, levels: int, min_top_size: int) -> int:
    long_side = max(shape[:2])
    if long_side <= min_top_size:
        return 0
    return int(max(0, min(levels, math.floor(math.log2(long_side / max(1, min_top_size))))))


def _pyramid(img: np.ndarray, n: int) -> list[np.ndarray]:
    pyr = [img]
    for _ in range(n):
        if min(pyr[-1].shape[:2]) < 2:
            break
        pyr.append(cv2.pyrDown(pyr[-1]))
    return pyr


def _mask_pyramid(mask: np.ndarray | None, n: int, margin_full: int) -> list[np.ndarray | None]:
    """Masks per level: a pixel is valid when the whole full-resolution footprint (plus margin) is."""
    if mask is None:
        return [None] * (n + 1)
    m = mask.astype(np.uint8)
    if margin_full > 0:
        m = cv2.erode(m, cv2.getStructuringElement(cv2.MORPH_RECT, (2 * margin_full + 1, 2 * margin_full + 1)))
    out = [m.astype(bool)]
    f = m.astype(np.float32)
    for _ in range(n):
        f = cv2.pyrDown(f)
        out.append(f > 0.999)
    return out


@dataclass
class _Features:
    pts: np.ndarray  # (N,2) full-res
    size: np.ndarray  # (N,) full-res keypoint diameter
    angle: np.ndarray  # (N,) degrees
    desc: np.ndarray  # (N,128) float32
    level: int


def detect_sift(gray_u8: np.ndarray, mask: np.ndarray | None, level: int, config: MatchConfig) -> _Features:
    """SIFT on one (already downscaled) image; coordinates returned at full resolution of level 0."""
    sift = cv2.SIFT_create(nfeatures=max(0, int(config.max_features)), contrastThreshold=config.contrast_threshold)
    m8 = None if mask is None else mask.astype(np.uint8) * 255
    kps, desc = sift.detectAndCompute(gray_u8, m8)
    if desc is None or len(kps) == 0:
        z = np.zeros((0, 2))
        return _Features(z, np.zeros(0), np.zeros(0), np.zeros((0, 128), np.float32), level)
    pts = np.array([k.pt for k in kps], dtype=np.float64)
    size = np.array([k.size for k in kps], dtype=np.float64)
    angle = np.array([k.angle for k in kps], dtype=np.float64)
    desc = desc.astype(np.float32)
    if config.rootsift:
        desc /= np.abs(desc).sum(axis=1, keepdims=True) + 1e-7
        desc = np.sqrt(desc)
    s = float(2 ** level)
    return _Features((pts + 0.5) * s - 0.5, size * s, angle, np.ascontiguousarray(desc), level)


def match_descriptors(da: np.ndarray, db: np.ndarray, config: MatchConfig) -> tuple[np.ndarray, np.ndarray, dict]:
    """Ratio test (+ mutual check): returns index pairs (M, 2), distance ratios (M,) and counts."""
    stats = {}
    if len(da) < 2 or len(db) < 2:
        return np.zeros((0, 2), int), np.zeros(0), {"ratio_matches": 0, "mutual_matches": 0}
    if config.matcher == "flann":
        cv2.setRNGSeed(int(config.seed))
        params = {"algorithm": 1, "trees": int(config.flann_trees)}
        search = {"checks": int(config.flann_checks)}
        idx_b = cv2.flann_Index(db, params)
        nn_ab, d_ab = idx_b.knnSearch(da, 2, params=search)
        d_ab = np.sqrt(np.maximum(d_ab, 0))
        if config.mutual:
            idx_a = cv2.flann_Index(da, params)
            nn_ba, _ = idx_a.knnSearch(db, 1, params=search)
            nn_ba = nn_ba[:, 0]
    else:
        bf = cv2.BFMatcher(cv2.NORM_L2)
        km = bf.knnMatch(da, db, k=2)
        nn_ab = np.array([[m[0].trainIdx, m[1].trainIdx] if len(m) > 1 else [m[0].trainIdx, -1] for m in km])
        d_ab = np.array([[m[0].distance, m[1].distance] if len(m) > 1 else [m[0].distance, np.inf] for m in km])
        if config.mutual:
            nn_ba = np.array([m.trainIdx for m in sorted(bf.match(db, da), key=lambda m: m.queryIdx)])
    nn_ab = nn_ab.astype(np.int64)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = d_ab[:, 0] / np.where(d_ab[:, 1] > 0, d_ab[:, 1], np.inf)
    ratio = np.where(np.isfinite(ratio), ratio, 0.0)
    ok = (ratio < config.ratio) & (nn_ab[:, 0] >= 0)
    stats["ratio_matches"] = int(ok.sum())
    if config.mutual:
        ia = np.arange(len(da))
        ok &= nn_ba[np.clip(nn_ab[:, 0], 0, len(db) - 1)] == ia
    stats["mutual_matches"] = int(ok.sum())
    ia = np.nonzero(ok)[0]
    return np.stack([ia, nn_ab[ia, 0]], axis=1), ratio[ia], stats


# ============================================================================ NCC refinement
def _sample_tiles(img: np.ndarray, centers: np.ndarray, maps: np.ndarray, half: int,
                  border_value: float = 0.0) -> np.ndarray:
    """Sample (N, S, S) tiles ``img[c + M·d]`` for offsets d ∈ [−half, half]², bilinear."""
    n = len(centers)
    s = 2 * half + 1
    d = np.arange(-half, half + 1, dtype=np.float32)
    dx, dy = np.meshgrid(d, d)  # (S,S): dx along columns
    out = np.empty((n, s, s), np.float32)
    chunk = max(1, 30000 // s)
    for i0 in range(0, n, chunk):
        # float32 throughout: cv2.remap takes float32 maps (and interpolates at 1/32 px) anyway
        c = np.asarray(centers[i0:i0 + chunk], np.float32)
        M = np.asarray(maps[i0:i0 + chunk], np.float32)
        mx = c[:, 0, None, None] + M[:, 0, 0, None, None] * dx + M[:, 0, 1, None, None] * dy
        my = c[:, 1, None, None] + M[:, 1, 0, None, None] * dx + M[:, 1, 1, None, None] * dy
        k = len(c)
        tiles = cv2.remap(img, mx.reshape(k * s, s), my.reshape(k * s, s),
                          cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=border_value)
        out[i0:i0 + k] = tiles.reshape(k, s, s)
    return out


def _quad_peak(res: np.ndarray, iy: int, ix: int) -> tuple[float, float]:
    """Sub-pixel offset of the peak at (iy, ix) by separable parabola fits (|offset| ≤ 0.5)."""
    def fit(a, b, c):
        den = a - 2 * b + c
        if not np.isfinite(den) or den >= 0:
            return 0.0
        return float(np.clip(0.5 * (a - c) / den, -0.5, 0.5))

    h, w = res.shape
    ox = fit(res[iy, ix - 1], res[iy, ix], res[iy, ix + 1]) if 0 < ix < w - 1 else 0.0
    oy = fit(res[iy - 1, ix], res[iy, ix], res[iy + 1, ix]) if 0 < iy < h - 1 else 0.0
    return ox, oy


class _NccResult:
    __slots__ = ("pts_b", "score", "second", "ok", "why")

    def __init__(self, n):
        self.pts_b = np.full((n, 2), np.nan)
        self.score = np.full(n, np.nan)
        self.second = np.full(n, np.nan)
        self.ok = np.zeros(n, bool)
        self.why = np.zeros(n, np.int8)  # 0 ok, 1 flat/invalid template, 2 invalid window, 3 border peak, 4 weak


def _ncc_search(tmpl_img: np.ndarray, tmpl_mask: np.ndarray | None, pyr_b: list[np.ndarray],
                mpyr_b: list[np.ndarray | None], pts_a: np.ndarray, pts_b: np.ndarray, maps: np.ndarray,
                half: int, radius: int, *, min_std: float, min_valid: float, iterations: int,
                min_score: float = -1.0) -> _NccResult:
    """Core NCC search: template around ``pts_a`` in A (identity frame), B window warped by ``maps``.

    ``maps[i]`` (2×2) takes an offset in A's frame to B's full-resolution frame. Images are float32 on
    a 0..255 scale; ``pyr_b`` is B's pyramid (level 0 = full resolution) used for anti-aliased sampling
    where B is finer than A.
    """
    n = len(pts_a)
    res_out = _NccResult(n)
    if n == 0:
        return res_out
    s_t = 2 * half + 1
    eye = np.broadcast_to(np.eye(2), (n, 2, 2))
    T = _sample_tiles(tmpl_img, pts_a, eye, half)
    valid_t = np.ones(n, bool)
    if tmpl_mask is not None:
        mt = _sample_tiles(tmpl_mask, pts_a, eye, half)
        valid_t = (mt > 0.5).mean(axis=(1, 2)) >= min_valid
    std_t = T.reshape(n, -1).std(axis=1)
    valid_t &= std_t >= min_std
    res_out.why[~valid_t] = 1
    # choose B's pyramid level by the scale of the map (sample no finer than A's pixels)
    scale = np.sqrt(np.abs(np.linalg.det(maps)))
    lev = np.clip(np.floor(np.log2(np.maximum(scale, 1e-6))), 0, len(pyr_b) - 1).astype(int)
    cur_b = pts_b.astype(np.float64).copy()
    rad = radius
    alive = valid_t & np.isfinite(cur_b).all(axis=1) & np.isfinite(maps).all(axis=(1, 2))
    for it in range(iterations):
        if it > 0:
            rad = 2
        score = np.full(n, np.nan)
        second = np.full(n, np.nan)
        off = np.zeros((n, 2))
        win_valid = np.ones(n, bool)
        border = np.zeros(n, bool)
        for L in np.unique(lev[alive]) if alive.any() else []:
            sel = np.nonzero(alive & (lev == L))[0]
            f = float(2 ** L)
            c_l = cur_b[sel] / f  # cv2.pyrDown: level-L pixel k is centred on full-res pixel 2**L k
            m_l = maps[sel] / f
            W = _sample_tiles(pyr_b[L], c_l, m_l, half + rad, border_value=np.nan)
            mw = None
            if mpyr_b[L] is not None:
                mw = _sample_tiles(mpyr_b[L], c_l, m_l, half + rad)
            has_nan = ~np.isfinite(W).all(axis=(1, 2))
            if has_nan.any():
                nan_tiles = ~np.isfinite(W)
                W = np.where(nan_tiles, 0.0, W).astype(np.float32)
            for j, i in enumerate(sel):
                res = cv2.matchTemplate(W[j], T[i], cv2.TM_CCOEFF_NORMED)
                if not np.isfinite(res).all():
                    res = np.nan_to_num(res, nan=-1.0, posinf=-1.0, neginf=-1.0)
                iy, ix = np.unravel_index(int(np.argmax(res)), res.shape)
                pk = float(res[iy, ix])
                # validity of the window footprint at the peak
                vfrac = 1.0 - float(nan_tiles[j, iy:iy + s_t, ix:ix + s_t].mean()) if has_nan[j] else 1.0
                if mw is not None:
                    vfrac = min(vfrac, float((mw[j, iy:iy + s_t, ix:ix + s_t] > 0.5).mean()))
                win_valid[i] = vfrac >= min_valid
                border[i] = (ix == 0 or iy == 0 or ix == res.shape[1] - 1 or iy == res.shape[0] - 1) and rad > 0
                ox, oy = _quad_peak(res, iy, ix)
                off[i] = (ix - rad + ox, iy - rad + oy)
                score[i] = pk
                if it == 0 and res.size > 1:
                    dil = cv2.dilate(res, np.ones((3, 3), np.uint8))
                    locmax = (res >= dil) & (res > -1)
                    locmax[max(0, iy - 2):iy + 3, max(0, ix - 2):ix + 3] = False
                    second[i] = float(res[locmax].max()) if locmax.any() else -1.0
        upd = alive & np.isfinite(score)
        cur_b[upd] = cur_b[upd] + np.einsum("nij,nj->ni", maps[upd], off[upd])
        res_out.score[upd] = score[upd]
        if it == 0:
            res_out.second[upd] = second[upd]
        bad_w = alive & ~win_valid
        res_out.why[bad_w] = 2
        bad_b = alive & win_valid & border
        res_out.why[bad_b] = 3
        alive &= win_valid & ~border
        if it == 0:
            weak = alive & ~(score >= min_score)
            res_out.why[weak] = 4
            alive &= ~weak
    res_out.ok = alive & np.isfinite(res_out.score)
    res_out.pts_b = np.where(res_out.ok[:, None], cur_b, np.nan)
    return res_out


def _lsm_refine(tmpl_img: np.ndarray, pyr_b: list[np.ndarray], pts_a: np.ndarray, pts_b: np.ndarray,
                maps: np.ndarray, half: int, *, iterations: int = 10, max_shift: float = 2.0,
                max_sigma: float = 0.3):
    """Least-squares matching: affine geometry + linear radiometry, Gauss–Newton, all patches at once.

    Refines B's position ``pts_b`` and local map ``maps`` (A offsets → B offsets) of every patch so that
    ``T(d) ≈ r0 + r1·B(c + M d)`` over the template ``T`` around ``pts_a`` in A. Returns
    ``(pts_b, maps, zncc, sigma, ok)``: ``sigma`` is the a-posteriori standard deviation of the
    position (A pixels); ``ok`` is False where it diverged, moved more than ``max_shift`` A pixels, changed
    scale by more than 1.5×, or is worse determined than ``max_sigma``.
    """
    n = len(pts_a)
    s = 2 * half + 1
    if n == 0:
        z = np.zeros(0)
        return np.zeros((0, 2)), np.zeros((0, 2, 2)), z, z, np.zeros(0, bool)
    eye = np.broadcast_to(np.eye(2), (n, 2, 2))
    T = _sample_tiles(tmpl_img, pts_a, eye, half).reshape(n, -1).astype(np.float64)
    g = np.arange(-half, half + 1, dtype=np.float64)
    dx, dy = (a.ravel() for a in np.meshgrid(g, g))
    wgt = np.exp(-0.5 * (dx * dx + dy * dy) / (0.75 * half) ** 2)
    c = np.asarray(pts_b, np.float64).copy()
    M = np.asarray(maps, np.float64).copy()
    c0, det0 = c.copy(), np.abs(np.linalg.det(M))
    r0 = np.zeros(n)
    r1 = np.ones(n)
    alive = np.isfinite(c).all(1) & np.isfinite(M).all(axis=(1, 2)) & (det0 > 1e-9)
    nlev = len(pyr_b)

    def sample(idx, margin):
        out = np.full((len(idx), s + 2 * margin, s + 2 * margin), np.nan, np.float32)
        det = np.abs(np.linalg.det(M[idx]))
        lev = np.clip(np.floor(0.5 * np.log2(np.maximum(det, 1e-12))), 0, nlev - 1).astype(int)
        for L in np.unique(lev):
            sel = np.nonzero(lev == L)[0]
            f = float(2 ** L)
            out[sel] = _sample_tiles(pyr_b[L], c[idx[sel]] / f, M[idx[sel]] / f, half + margin,
                                     border_value=np.nan)
        return out.astype(np.float64)

    first = True
    active = alive.copy()
    dxy = np.stack([dx, dy], 1).astype(np.float32)
    wgt32 = wgt.astype(np.float32)
    for _ in range(iterations):
        idx = np.nonzero(active & alive)[0]
        if len(idx) == 0:
            break
        W = sample(idx, 1).astype(np.float32)
        Bw = W[:, 1:-1, 1:-1].reshape(len(idx), -1)
        gx = 0.5 * (W[:, 1:-1, 2:] - W[:, 1:-1, :-2]).reshape(len(idx), -1)
        gy = 0.5 * (W[:, 2:, 1:-1] - W[:, :-2, 1:-1]).reshape(len(idx), -1)
        bad = ~np.isfinite(W).all(axis=(1, 2))
        if first:  # radiometric start: match mean and spread
            mt, st = T[idx].mean(1), T[idx].std(1)
            mb, sb = np.nanmean(Bw, 1), np.nanstd(Bw, 1)
            r1[idx] = np.where(sb > 1e-6, st / np.maximum(sb, 1e-6), 1.0)
            r0[idx] = mt - r1[idx] * mb
            first = False
        Bw, gx, gy = (np.nan_to_num(a) for a in (Bw, gx, gy))
        e = (T[idx] - (r0[idx, None] + r1[idx, None] * Bw)).astype(np.float32)
        rr = r1[idx, None].astype(np.float32)
        J = np.empty((len(idx), len(dx), 8), np.float32)
        J[:, :, 0] = rr * gx
        J[:, :, 1] = rr * gy
        J[:, :, 2:4] = J[:, :, 0:1] * dxy
        J[:, :, 4:6] = J[:, :, 1:2] * dxy
        J[:, :, 6] = 1.0
        J[:, :, 7] = Bw
        JwT = (J * wgt32[None, :, None]).transpose(0, 2, 1)
        H = np.matmul(JwT, J).astype(np.float64)
        b = np.matmul(JwT, e[:, :, None])[:, :, 0].astype(np.float64)
        H += np.eye(8)[None] * (1e-9 * np.trace(H, axis1=1, axis2=2)[:, None, None] + 1e-12)
        try:
            delta = np.linalg.solve(H, b[:, :, None])[:, :, 0]
        except np.linalg.LinAlgError:
            delta = np.zeros((len(idx), 8))
        bad |= ~np.isfinite(delta).all(1)
        delta[bad] = 0
        Mi = M[idx]
        c[idx] += np.einsum("nij,nj->ni", Mi, delta[:, :2])
        M[idx] = Mi @ (np.eye(2)[None] + delta[:, 2:6].reshape(-1, 2, 2))
        r0[idx] += delta[:, 6]
        r1[idx] += delta[:, 7]
        alive[idx[bad]] = False
        step = np.linalg.norm(delta[:, :2], axis=1) + half * np.abs(delta[:, 2:6]).max(1)
        active[idx[step < 2e-3]] = False
    # final quality: ZNCC and a-posteriori precision of the position
    idx = np.arange(n)
    W = sample(idx, 1)
    Bw = W[:, 1:-1, 1:-1].reshape(n, -1)
    gx = 0.5 * (W[:, 1:-1, 2:] - W[:, 1:-1, :-2]).reshape(n, -1)
    gy = 0.5 * (W[:, 2:, 1:-1] - W[:, :-2, 1:-1]).reshape(n, -1)
    finite = np.isfinite(W).all(axis=(1, 2))
    Bw, gx, gy = (np.nan_to_num(a) for a in (Bw, gx, gy))
    tc = T - T.mean(1, keepdims=True)
    bc = Bw - Bw.mean(1, keepdims=True)
    zncc = (tc * bc).sum(1) / np.maximum(np.sqrt((tc * tc).sum(1) * (bc * bc).sum(1)), 1e-12)
    e = T - (r0[:, None] + r1[:, None] * Bw)
    s0 = np.sqrt((wgt * e * e).sum(1) / max(wgt.sum() - 8, 1.0))
    rr = r1[:, None]
    G = np.stack([rr * gx, rr * gy], 2)
    Hc = np.matmul((G * wgt[None, :, None]).transpose(0, 2, 1), G)
    with np.errstate(divide="ignore", invalid="ignore"):
        det = Hc[:, 0, 0] * Hc[:, 1, 1] - Hc[:, 0, 1] ** 2
        lam_min = 0.5 * (Hc[:, 0, 0] + Hc[:, 1, 1]) - np.sqrt(0.25 * (Hc[:, 0, 0] - Hc[:, 1, 1]) ** 2
                                                              + Hc[:, 0, 1] ** 2)
        sigma = s0 / np.sqrt(np.maximum(lam_min, 1e-30))
    shift = np.linalg.norm(np.linalg.solve(M, (c - c0)[:, :, None])[:, :, 0], axis=1) if n else np.zeros(0)
    ratio = np.abs(np.linalg.det(M)) / np.maximum(det0, 1e-12)
    ok = (alive & finite & np.isfinite(c).all(1) & (shift <= max_shift) & (ratio > 1 / 2.25) & (ratio < 2.25)
          & (sigma <= max_sigma) & (det > 0))
    return c, M, zncc, sigma, ok


def _prep_ncc_image(gray_f: np.ndarray, mask, mode: str, highpass_sigma: float = 4.0) -> np.ndarray:
    """Float32 image on a 0..255 scale for NCC (filled where masked)."""
    g = _fill_invalid(gray_f.astype(np.float32) * 255.0, mask)
    if mode == "gradient":
        g = _gradient_magnitude(g, 1.0)
    elif mode == "highpass":
        g = _highpass(g, highpass_sigma)
    return g.astype(np.float32)


def refine_ncc(img_a, img_b, pts_a, pts_b, *, template: int = 21, search: int = 8, maps=None, mask_a=None,
               mask_b=None, min_std: float = 2.0, min_valid: float = 0.8, iterations: int = 2,
               preprocess: str = "none", min_score: float = -1.0, max_ambiguity: float = 1.0,
               return_second: bool = False):
    """Refine ``pts_b`` (correspondences of ``pts_a``) by normalized cross-correlation.

    A ``template``×``template`` patch around each point of A is searched within ``search`` pixels
    (A's frame) of the predicted point in B, whose window is warped into A's frame by ``maps``
    ((N, 2, 2) or (2, 2) linear map from A offsets to B offsets; identity when None). Returns
    ``(pts_b_refined (N, 2), scores (N,), ok (N,))``; ``ok`` is False where the template is flat or
    masked, the window leaves B, or the peak is on the border of the search window (the true peak
    lies further away), below ``min_score``, or ambiguous (second local maximum ≥
    ``max_ambiguity`` × peak). With ``return_second`` also the second local maximum per point.
    """
    ga = to_gray(img_a, np.float32)
    gb = to_gray(img_b, np.float32)
    ma = _check_mask(mask_a, ga.shape, "A")
    mb = _check_mask(mask_b, gb.shape, "B")
    pts_a = np.asarray(pts_a, np.float64).reshape(-1, 2)
    pts_b = np.asarray(pts_b, np.float64).reshape(-1, 2)
    if len(pts_a) != len(pts_b):
        raise InputError(f"pts_a has {len(pts_a)} points, pts_b {len(pts_b)}", field="pts_b")
    if template < 3 or template % 2 == 0:
        raise InputError(f"template must be odd and ≥ 3, got {template}", field="template")
    n = len(pts_a)
    if maps is None:
        maps = np.broadcast_to(np.eye(2), (n, 2, 2)).copy()
    else:
        maps = np.asarray(maps, np.float64)
        maps = np.broadcast_to(maps, (n, 2, 2)).copy() if maps.shape == (2, 2) else maps.reshape(n, 2, 2)
    A = _prep_ncc_image(ga, ma, preprocess)
    B = _prep_ncc_image(gb, mb, preprocess)
    scale = np.sqrt(np.abs(np.linalg.det(maps))) if n else np.ones(0)
    nlev = int(np.clip(np.floor(np.log2(max(1.0, float(scale.max()) if n else 1.0))), 0, 6))
    pyr_b = _pyramid(B, nlev)
    mpyr_b = _mask_pyramid(mb, len(pyr_b) - 1, 0)
    mpyr_b = [None if m is None else m.astype(np.float32) for m in mpyr_b]
    r = _ncc_search(A, None if ma is None else ma.astype(np.float32), pyr_b, mpyr_b, pts_a, pts_b, maps,
                    template // 2, int(search), min_std=min_std, min_valid=min_valid, iterations=iterations,
                    min_score=min_score)
    ok = r.ok.copy()
    if max_ambiguity < 1.0:
        ok &= ~(r.second >= max_ambiguity * r.score)
    if return_second:
        return r.pts_b, r.score, ok, r.second
    return r.pts_b, r.score, ok


# ============================================================================ verification
def _ransac_flag(method: str, homography: bool) -> int:
    if method == "magsac":
        return cv2.USAC_MAGSAC
    if method == "usac_default":
        return cv2.USAC_DEFAULT
    if method == "usac_accurate":
        return cv2.USAC_ACCURATE
    if method == "lmeds":
        return cv2.LMEDS if homography else cv2.FM_LMEDS
    return cv2.RANSAC if homography else cv2.FM_RANSAC


def verify_matches(pts_a, pts_b, kind: str = "fundamental", *, method: str = "magsac", threshold: float = 1.0,
                   confidence: float = 0.9999, max_iters: int = 10000, seed: int = 0):
    """Robust F or H between point sets: returns ``(model or None, inlier mask (N,))``."""
    pa = np.asarray(pts_a, np.float64).reshape(-1, 2)
    pb = np.asarray(pts_b, np.float64).reshape(-1, 2)
    n = len(pa)
    if kind == "none":
        return None, np.ones(n, bool)
    need = 8 if kind == "fundamental" else 4
    if n < need:
        return None, np.zeros(n, bool)
    cv2.setRNGSeed(int(seed))
    flag = _ransac_flag(method, kind == "homography")
    try:
        if kind == "fundamental":
            model, mask = cv2.findFundamentalMat(pa, pb, flag, float(threshold), float(confidence), int(max_iters))
            if model is not None and model.shape != (3, 3):  # 7-point may return several stacked
                model = model[:3]
        else:
            model, mask = cv2.findHomography(pa, pb, flag, float(threshold), maxIters=int(max_iters),
                                             confidence=float(confidence))
    except cv2.error as e:
        log.debug("verification failed: %s", e)
        return None, np.zeros(n, bool)
    if model is None or mask is None:
        return None, np.zeros(n, bool)
    return model, mask.ravel().astype(bool)


def fundamental_from_cameras(cam_a, cam_b) -> np.ndarray:
    """F with ``x_bᵀ F x_a = 0`` for two :class:`~photoreg.camera.Camera` objects (distortion ignored)."""
    R = cam_b.R @ cam_a.R.T
    t = cam_b.t - R @ cam_a.t
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    F = np.linalg.inv(cam_b.K).T @ tx @ R @ np.linalg.inv(cam_a.K)
    return F / np.linalg.norm(F)


def symmetric_epipolar_distance(F, pts_a, pts_b) -> np.ndarray:
    """Mean of the two point-to-epipolar-line distances (pixels) per match, ``x_bᵀ F x_a = 0``."""
    pa = np.hstack([np.asarray(pts_a, np.float64).reshape(-1, 2), np.ones((len(pts_a), 1))])
    pb = np.hstack([np.asarray(pts_b, np.float64).reshape(-1, 2), np.ones((len(pts_b), 1))])
    la = pa @ F.T  # lines in B
    lb = pb @ F  # lines in A
    num = np.abs(np.sum(pb * la, axis=1))
    d_b = num / np.hypot(la[:, 0], la[:, 1])
    d_a = num / np.hypot(lb[:, 0], lb[:, 1])
    return 0.5 * (d_a + d_b)


# ============================================================================ main entry points
class _Prepared:
    """One image ready for matching: grey, masks, SIFT pyramid, NCC pyramid."""

    def __init__(self, image, mask, config: MatchConfig, which: str, need_ncc: bool):
        g8 = np.asarray(image)
        if g8.dtype == np.uint8 and (g8.ndim == 2 or (g8.ndim == 3 and g8.shape[2] in (1, 3, 4))):
            self.gray255 = to_gray(g8).astype(np.float32)  # one pass: grey uint8 → float 0..255
        else:
            self.gray255 = to_gray(image, np.float32) * np.float32(255.0)
        self.shape = self.gray255.shape
        self.mask = _check_mask(mask, self.shape, which)
        self.levels = _n_levels(self.shape, config.levels, config.min_top_size)
        g255 = _fill_invalid(self.gray255, self.mask)
        self.pyr = _pyramid(g255, self.levels)
        self.levels = len(self.pyr) - 1
        self.mpyr = _mask_pyramid(self.mask, self.levels, config.mask_margin)
        top = np.clip(self.pyr[-1] + 0.5, 0, 255).astype(np.uint8)
        top_mask = None if self.mask is None else _mask_pyramid(self.mask, self.levels, 0)[-1]
        self.top = preprocess_image(top, config.preprocess, top_mask, clahe_clip=config.clahe_clip,
                                    clahe_tiles=config.clahe_tiles)
        self.valid_fraction = 1.0 if self.mask is None else float(self.mask.mean())
        self.ncc_pyr = None
        if need_ncc:
            if config.ncc_preprocess == "gradient":
                self.ncc_pyr = [_gradient_magnitude(p, 1.0) for p in self.pyr]
            elif config.ncc_preprocess == "highpass":
                self.ncc_pyr = [_highpass(p, config.ncc_highpass_sigma) for p in self.pyr]
            else:
                self.ncc_pyr = self.pyr
            self.ncc_mask = None if self.mask is None else self.mask.astype(np.float32)
            self.ncc_mpyr = [None if self.mask is None else m.astype(np.float32)
                             for m in _mask_pyramid(self.mask, self.levels, 0)]


def _report(progress, i, n, msg):
    if progress is not None:
        progress(i, n, msg)


def _flatness_reason(p: _Prepared, which: str) -> str:
    if min(p.shape) < 16:
        return f"image {which} is too small to match ({p.shape[1]}×{p.shape[0]} px; need at least 16×16)"
    if p.mask is not None and not p.mask.any():
        return f"image {which} is entirely masked out"
    step = max(1, int(math.sqrt(p.gray255.size / 250_000)))
    g = p.gray255[::step, ::step]
    valid = g[p.mask[::step, ::step]] if p.mask is not None else g
    if valid.size == 0 or float(valid.std()) < 0.5:
        return f"image {which} has no texture (uniform grey values)"
    return ""


def match_images(img_a, img_b, *, mask_a=None, mask_b=None, config: MatchConfig | None = None,
                 progress: Callable | None = None) -> Matches:
    """Pyramid SIFT seeds → full-resolution NCC refinement → robust verification.

    ``img_a``/``img_b``: grey, BGR, 16-bit or float arrays of any sizes (see :func:`to_gray`).
    ``mask_a``/``mask_b``: optional boolean validity masks (e.g. ``Render.mask``). Returns
    :class:`Matches` in full-resolution pixels; an empty result has a ``reason``.
    """
    cfg = config or MatchConfig()
    t0 = time.perf_counter()
    stats: dict = {}
    nstep = 5
    _report(progress, 0, nstep, "preparing images")
    pa = _Prepared(img_a, mask_a, cfg, "A", cfg.ncc)
    pb = _Prepared(img_b, mask_b, cfg, "B", cfg.ncc)
    stats.update(size_a=list(pa.shape[::-1]), size_b=list(pb.shape[::-1]), levels_a=pa.levels, levels_b=pb.levels)
    stats["t_prepare"] = time.perf_counter() - t0
    for p, w in ((pa, "A"), (pb, "B")):
        why = _flatness_reason(p, w)
        if why:
            return Matches.empty(why, stats)
    _report(progress, 1, nstep, "SIFT on the pyramid top")
    t = time.perf_counter()
    fa = detect_sift(pa.top, pa.mpyr[-1], pa.levels, cfg)
    fb = detect_sift(pb.top, pb.mpyr[-1], pb.levels, cfg)
    stats.update(keypoints_a=len(fa.pts), keypoints_b=len(fb.pts), t_sift=time.perf_counter() - t)
    if len(fa.pts) < 2 or len(fb.pts) < 2:
        which = "A" if len(fa.pts) < 2 else "B"
        return Matches.empty(f"too few SIFT features in image {which} ({min(len(fa.pts), len(fb.pts))}): "
                             "no texture at the pyramid top; try fewer levels or preprocess='clahe'", stats)
    _report(progress, 2, nstep, "matching descriptors")
    t = time.perf_counter()
    pairs, ratios, mstats = match_descriptors(fa.desc, fb.desc, cfg)
    stats.update(mstats)
    stats["t_match"] = time.perf_counter() - t
    if len(pairs) < cfg.min_matches:
        return Matches.empty(f"only {len(pairs)} descriptor matches passed the ratio{' and mutual' * cfg.mutual} "
                             f"test (need {cfg.min_matches}); the images may not overlap or differ too much in "
                             "radiometry (try preprocess='clahe' or 'gradient', or guided_match)", stats)
    ia, ib = pairs[:, 0], pairs[:, 1]
    p_a, p_b = fa.pts[ia], fb.pts[ib]
    scores = np.full(len(ia), np.nan)
    if cfg.ncc:
        _report(progress, 3, nstep, "NCC refinement at full resolution")
        t = time.perf_counter()
        maps = _seed_maps(p_a, fa.size[ia], fb.size[ib], fa.angle[ia], fb.angle[ib], cfg.ncc_warp,
                          cfg.ncc_warp_neighbors)
        # search radius: the top-level localisation error is about one top-level pixel of each image
        radius = int(max(cfg.ncc_search, 1))
        r = _ncc_search(pa.ncc_pyr[0], pa.ncc_mask if pa.mask is not None else None, pb.ncc_pyr, pb.ncc_mpyr,
                        p_a, p_b, maps, cfg.ncc_template // 2, radius, min_std=cfg.ncc_min_std,
                        min_valid=cfg.ncc_min_valid, iterations=cfg.ncc_iterations, min_score=cfg.ncc_min)
        amb = r.second >= cfg.ncc_ambiguity * r.score
        keep = r.ok & ~amb
        stats.update(ncc_attempted=len(ia), ncc_flat_or_masked=int((r.why == 1).sum()),
                     ncc_window_invalid=int((r.why == 2).sum()), ncc_border_peak=int((r.why == 3).sum()),
                     ncc_weak=int((r.why == 4).sum()), ncc_ambiguous=int((r.ok & amb).sum()),
                     ncc_kept=int(keep.sum()), t_ncc=time.perf_counter() - t)
        p_a, p_b, scores, ratios, maps = p_a[keep], r.pts_b[keep], r.score[keep], ratios[keep], maps[keep]
        if cfg.lsm and len(p_a):
            t = time.perf_counter()
            p_b, p_a, scores, ratios, lstats = _apply_lsm(pa, pb, p_a, p_b, maps, scores, ratios, cfg)
            stats.update(lstats, t_lsm=time.perf_counter() - t)
        # several seeds may converge on the same point: keep the best score
        if len(p_b):
            key = np.round(np.hstack([p_a, p_b]) * 2).astype(np.int64)
            order = np.argsort(-scores, kind="stable")
            _, first = np.unique(key[order], axis=0, return_index=True)
            sel = np.sort(order[first])
            p_a, p_b, scores, ratios = p_a[sel], p_b[sel], scores[sel], ratios[sel]
        stats["ncc_unique"] = len(p_a)
        if len(p_a) < cfg.min_matches:
            return Matches.empty(f"only {len(p_a)} matches survived NCC refinement (of {len(ia)} seeds; "
                                 f"ncc_min={cfg.ncc_min}); for photo↔scan pairs try ncc_preprocess='gradient' or "
                                 "a lower ncc_min", stats)
    _report(progress, 4, nstep, "geometric verification")
    return _finish(p_a, p_b, scores, ratios, cfg, stats, t0, progress, nstep)


def _seed_maps(p_a, size_a, size_b, angle_a, angle_b, mode: str, k: int) -> np.ndarray:
    """Local maps (N, 2, 2) A→B from the SIFT keypoints' scale ratios and orientation differences."""
    n = len(p_a)
    log_s = np.log(np.maximum(size_b, 1e-9) / np.maximum(size_a, 1e-9))
    th = np.radians(angle_b - angle_a)
    if mode == "none" or n == 0:
        return np.broadcast_to(np.eye(2), (n, 2, 2)).copy()
    if mode in ("global", "local"):
        # circular median around the mean direction, then robust medians
        ref = math.atan2(np.sin(th).sum(), np.cos(th).sum())
        dth = np.angle(np.exp(1j * (th - ref)))
        if mode == "global" or n <= 2:
            log_s = np.full(n, np.median(log_s))
            th = np.full(n, ref + np.median(dth))
        else:
            from scipy.spatial import cKDTree

            kk = int(min(max(1, k), n))
            _, nb = cKDTree(p_a).query(p_a, k=kk)
            nb = nb.reshape(n, kk)
            log_s = np.median(log_s[nb], axis=1)
            th = ref + np.median(dth[nb], axis=1)
    s = np.exp(log_s)
    c, sn = np.cos(th) * s, np.sin(th) * s
    return np.stack([np.stack([c, -sn], 1), np.stack([sn, c], 1)], 1)


def _apply_lsm(pa: _Prepared, pb: _Prepared, p_a, p_b, maps, scores, ratios, cfg: MatchConfig):
    c, _M, zncc, sigma, ok = _lsm_refine(pa.ncc_pyr[0], pb.ncc_pyr, p_a, p_b, maps, cfg.ncc_template // 2,
                                         iterations=cfg.lsm_iterations, max_sigma=cfg.lsm_max_sigma)
    ok &= zncc >= cfg.ncc_min
    st = {"lsm_ok": int(ok.sum()), "lsm_median_sigma": float(np.median(sigma[ok])) if ok.any() else float("nan")}
    if cfg.lsm_fallback == "keep":
        p_b = np.where(ok[:, None], c, p_b)
        scores = np.where(ok, zncc, scores)
        return p_b, p_a, scores, ratios, st
    return c[ok], p_a[ok], zncc[ok], ratios[ok], st


def _finish(p_a, p_b, scores, ratios, cfg: MatchConfig, stats: dict, t0: float, progress, nstep: int) -> Matches:
    t = time.perf_counter()
    model, inl = verify_matches(p_a, p_b, cfg.verify, method=cfg.ransac_method, threshold=cfg.ransac_threshold,
                                confidence=cfg.ransac_confidence, max_iters=cfg.ransac_max_iters, seed=cfg.seed)
    stats.update(inliers=int(inl.sum()), t_verify=time.perf_counter() - t, t_total=time.perf_counter() - t0)
    reason = ""
    if cfg.verify != "none" and model is None:
        reason = f"{cfg.verify} verification found no model in {len(p_a)} matches"
    _report(progress, nstep, nstep, "done")
    log.debug("match: %s", {k: (round(v, 3) if isinstance(v, float) else v) for k, v in stats.items()})
    return Matches(p_a, p_b, scores, inl, reason=reason, stats=stats, model=model,
                   model_kind=cfg.verify if model is not None else "", ratios=ratios)


def _local_maps_from_callable(pred, pts: np.ndarray, delta: float) -> tuple[np.ndarray, np.ndarray]:
    p0 = np.asarray(pred(pts), np.float64).reshape(-1, 2)
    ex = np.array([delta, 0.0])
    ey = np.array([0.0, delta])
    jx = (np.asarray(pred(pts + ex), np.float64).reshape(-1, 2) - np.asarray(pred(pts - ex), np.float64)
          .reshape(-1, 2)) / (2 * delta)
    jy = (np.asarray(pred(pts + ey), np.float64).reshape(-1, 2) - np.asarray(pred(pts - ey), np.float64)
          .reshape(-1, 2)) / (2 * delta)
    maps = np.stack([jx, jy], axis=2)  # columns: d/dx, d/dy
    return p0, maps


def _detect_corners(g255: np.ndarray, mask: np.ndarray | None, n: int, min_distance: float) -> np.ndarray:
    g = g255.astype(np.float32)
    m8 = None if mask is None else mask.astype(np.uint8) * 255
    c = cv2.goodFeaturesToTrack(g, maxCorners=int(n), qualityLevel=0.005, minDistance=float(min_distance),
                                mask=m8, blockSize=5, useHarrisDetector=False)
    if c is None:
        return np.zeros((0, 2))
    return c.reshape(-1, 2).astype(np.float64)


def guided_match(img_a, img_b, pred_b_from_a, *, search_radius_px: float, pts_a=None, mask_a=None, mask_b=None,
                 config: MatchConfig | None = None, max_points: int = 2000, progress: Callable | None = None
                 ) -> Matches:
    """NCC matching along predicted positions (geometric guidance from an approximate pose).

    ``pred_b_from_a`` is either a callable mapping (N, 2) points of A to their predicted (N, 2)
    positions in B (NaN where unknown; e.g. through the scan's depth and the approximate cameras), or
    a pair ``(pts_a, pts_b_pred)``. With a callable, the points of A are ``pts_a`` if given, else
    corners detected in A (Shi–Tomasi on the grey image, at most ``max_points``), and the local warp of
    each template is the callable's Jacobian; with a pair, a robust similarity fitted to the pairs gives
    the warp. Each point is searched by NCC within ``search_radius_px`` (B pixels) of its prediction;
    weak, ambiguous or border peaks are dropped; then ``config.verify`` applies.
    """
    cfg = config or MatchConfig()
    t0 = time.perf_counter()
    stats: dict = {"guided": True, "search_radius_px": float(search_radius_px)}
    nstep = 4
    _report(progress, 0, nstep, "preparing images")
    pa = _Prepared(img_a, mask_a, cfg, "A", True)
    pb = _Prepared(img_b, mask_b, cfg, "B", True)
    stats.update(size_a=list(pa.shape[::-1]), size_b=list(pb.shape[::-1]))
    for p, w in ((pa, "A"), (pb, "B")):
        why = _flatness_reason(p, w)
        if why:
            return Matches.empty(why, stats)
    half = cfg.ncc_template // 2
    _report(progress, 1, nstep, "predicting positions")
    if callable(pred_b_from_a):
        if pts_a is None:
            spacing = cfg.guided_spacing_px if cfg.guided_spacing_px > 0 else max(3.0, half * 0.75)
            pts = _detect_corners(pa.ncc_pyr[0] if cfg.ncc_preprocess == "none" else pa.pyr[0], pa.mpyr[0],
                                  max_points, spacing)
        else:
            pts = np.asarray(pts_a, np.float64).reshape(-1, 2)
        stats["points_a"] = len(pts)
        if len(pts) == 0:
            return Matches.empty("no corners found in image A to guide", stats)
        pred, maps = _local_maps_from_callable(pred_b_from_a, pts, max(1.0, half / 2))
    else:
        try:
            pts, pred = (np.asarray(x, np.float64).reshape(-1, 2) for x in pred_b_from_a)
        except (TypeError, ValueError):
            raise InputError("pred_b_from_a must be a callable or a pair (pts_a, pts_b_pred) of (N, 2) arrays",
                             field="pred_b_from_a") from None
        if len(pts) != len(pred):
            raise InputError(f"pts_a has {len(pts)} points, pts_b_pred {len(pred)}", field="pred_b_from_a")
        stats["points_a"] = len(pts)
        ok = np.isfinite(pts).all(1) & np.isfinite(pred).all(1)
        A2 = None
        if ok.sum() >= 3:
            A2, _ = cv2.estimateAffinePartial2D(pts[ok], pred[ok], method=cv2.LMEDS)
        lin = np.eye(2) if A2 is None else A2[:, :2]
        maps = np.broadcast_to(lin, (len(pts), 2, 2)).copy()
        if cfg.ncc_warp == "none":
            maps[:] = np.eye(2)
    good = np.isfinite(pred).all(1) & np.isfinite(maps).all(axis=(1, 2)) & np.isfinite(pts).all(1)
    if len(maps):
        with np.errstate(invalid="ignore"):
            good &= np.abs(np.linalg.det(np.where(np.isfinite(maps), maps, 0.0))) > 1e-6
    if pb.mask is not None and good.any():  # predictions on invalid pixels of B cannot match
        ij = np.round(np.where(good[:, None], pred, 0)).astype(np.int64)
        inside = (ij[:, 0] >= 0) & (ij[:, 0] < pb.shape[1]) & (ij[:, 1] >= 0) & (ij[:, 1] < pb.shape[0])
        good &= inside
        good[good] &= pb.mask[ij[good, 1], ij[good, 0]]
    stats["predicted"] = int(good.sum())
    if good.sum() == 0:
        return Matches.empty("no point of A has a prediction in B", stats)
    pts, pred, maps = pts[good], pred[good], maps[good]
    scale = np.sqrt(np.abs(np.linalg.det(maps)))
    radius = int(math.ceil(float(search_radius_px) / max(float(np.median(scale)), 1e-6)))
    radius = max(1, radius)
    stats["search_radius_a_px"] = radius
    _report(progress, 2, nstep, "NCC search")
    t = time.perf_counter()
    r = _ncc_search(pa.ncc_pyr[0], pa.ncc_mask if pa.mask is not None else None, pb.ncc_pyr, pb.ncc_mpyr,
                    pts, pred, maps, half, radius, min_std=cfg.ncc_min_std, min_valid=cfg.ncc_min_valid,
                    iterations=cfg.ncc_iterations, min_score=cfg.ncc_min)
    amb = r.second >= cfg.ncc_ambiguity * r.score
    keep = r.ok & ~amb
    stats.update(ncc_attempted=len(pts), ncc_flat_or_masked=int((r.why == 1).sum()),
                 ncc_window_invalid=int((r.why == 2).sum()), ncc_border_peak=int((r.why == 3).sum()),
                 ncc_weak=int((r.why == 4).sum()), ncc_ambiguous=int((r.ok & amb).sum()), ncc_kept=int(keep.sum()),
                 t_ncc=time.perf_counter() - t)
    p_a, p_b, scores, maps = pts[keep], r.pts_b[keep], r.score[keep], maps[keep]
    if cfg.ncc_backward_px > 0 and len(p_a):
        t = time.perf_counter()
        back = _backward_check(pa, pb, p_a, p_b, maps, half, cfg)
        stats.update(backward_dropped=int((~back).sum()), t_backward=time.perf_counter() - t)
        p_a, p_b, scores, maps = p_a[back], p_b[back], scores[back], maps[back]
    ratios = np.full(len(p_a), np.nan)
    if cfg.lsm and len(p_a):
        t = time.perf_counter()
        p_b, p_a, scores, ratios, lstats = _apply_lsm(pa, pb, p_a, p_b, maps, scores, ratios, cfg)
        stats.update(lstats, t_lsm=time.perf_counter() - t)
    if len(p_a) < cfg.min_matches:
        return Matches.empty(f"only {len(p_a)} guided NCC matches (of {len(pts)} predicted points; ncc_min="
                             f"{cfg.ncc_min}); widen search_radius_px or try ncc_preprocess='gradient'", stats)
    _report(progress, 3, nstep, "geometric verification")
    return _finish(p_a, p_b, scores, ratios, cfg, stats, t0, progress, nstep)


def _backward_check(pa: _Prepared, pb: _Prepared, p_a, p_b, maps, half: int, cfg: MatchConfig) -> np.ndarray:
    """Forward–backward consistency: B's template at ``p_b`` searched in A near ``p_a`` must come back to ``p_a``.

    A match whose two directions disagree is not located by the images alone (cross-modal differences, a
    template straddling a depth edge, repeated texture): its position is a compromise of the template's
    contents. Returns a boolean mask of the matches within ``cfg.ncc_backward_px`` (A pixels) of their start.
    """
    with np.errstate(all="ignore"):
        inv = np.linalg.inv(maps)
    bmask = pb.ncc_mask if pb.mask is not None else None
    r = _ncc_search(pb.ncc_pyr[0], bmask, pa.ncc_pyr, pa.ncc_mpyr, p_b, p_a, inv, half, 2, min_std=0.0,
                    min_valid=cfg.ncc_min_valid, iterations=cfg.ncc_iterations)
    d = np.linalg.norm(r.pts_b - p_a, axis=1)
    with np.errstate(invalid="ignore"):
        return r.ok & (d <= cfg.ncc_backward_px)


def match_candidates(img_a, candidates, *, mask_a=None, config: MatchConfig | None = None,
                     progress: Callable | None = None) -> tuple[int, list[Matches]]:
    """Match ``img_a`` against several versions of the other view; pick the one that verifies best.

    ``candidates`` is a sequence of images, ``(image, mask)`` pairs, or objects with ``.image`` /
    ``.image_u8`` and ``.mask`` (e.g. the intensity render and the colour render of the same
    viewpoint). Returns ``(best_index, all_matches)``: the best has the most verified inliers
    (``-1`` when none has any).
    """
    results = []
    for k, cand in enumerate(candidates):
        if hasattr(cand, "mask") and (hasattr(cand, "image_u8") or hasattr(cand, "image")):
            img = cand.image_u8 if hasattr(cand, "image_u8") else cand.image
            if img.ndim == 3 and img.shape[2] == 3:
                img = img[:, :, ::-1]  # renders are RGB, images here are BGR
            mb = cand.mask
        elif isinstance(cand, (tuple, list)) and len(cand) == 2:
            img, mb = cand
        else:
            img, mb = cand, None
        results.append(match_images(img_a, img, mask_a=mask_a, mask_b=mb, config=config))
        _report(progress, k + 1, len(candidates), f"candidate {k}")
    counts = [m.n_inliers for m in results]
    best = int(np.argmax(counts)) if counts and max(counts) > 0 else -1
    return best, results


# ============================================================================ visualisation
def _atomic_imwrite(path, image) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # a plain temporary name (mkstemp would create it owner-only, 0600, and the image would keep that mode)
    tmp = str(path.with_name(f".{path.stem}.tmp{os.getpid()}{path.suffix or '.png'}"))
    try:
        if not cv2.imwrite(tmp, image):
            raise InputError("could not write image (unsupported extension?)", path=path)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def _to_bgr8(img) -> np.ndarray:
    g = np.asarray(img)
    if g.ndim == 3 and g.shape[2] in (3, 4) and g.dtype == np.uint8:
        return np.ascontiguousarray(g[:, :, :3])
    return cv2.cvtColor(to_gray(g), cv2.COLOR_GRAY2BGR)


def draw_matches(img_a, img_b, matches: Matches, path=None, *, max_width: int = 2400, max_lines: int = 400,
                 show_outliers: bool = True) -> np.ndarray:
    """Side-by-side visualisation: inliers green, outliers red, points with circles.

    Both images are scaled to the same height; the result is at most ``max_width`` wide. Written
    atomically to ``path`` (PNG/JPEG by extension) when given. Returns the BGR uint8 image.
    """
    a = _to_bgr8(img_a)
    b = _to_bgr8(img_b)
    h = max(a.shape[0], b.shape[0])
    sa, sb = h / a.shape[0], h / b.shape[0]
    total_w = a.shape[1] * sa + b.shape[1] * sb
    k = min(1.0, max_width / total_w)
    sa, sb = sa * k, sb * k
    A = cv2.resize(a, (max(1, round(a.shape[1] * sa)), max(1, round(a.shape[0] * sa))), interpolation=cv2.INTER_AREA)
    B = cv2.resize(b, (max(1, round(b.shape[1] * sb)), max(1, round(b.shape[0] * sb))), interpolation=cv2.INTER_AREA)
    H = max(A.shape[0], B.shape[0])
    canvas = np.zeros((H, A.shape[1] + B.shape[1], 3), np.uint8)
    canvas[:A.shape[0], :A.shape[1]] = A
    canvas[:B.shape[0], A.shape[1]:] = B
    n = len(matches)
    idx = np.arange(n)
    if not show_outliers:
        idx = idx[matches.inliers]
    if len(idx) > max_lines:
        idx = np.random.default_rng(0).choice(idx, max_lines, replace=False)
    lw = max(1, round(H / 700))
    for i in sorted(idx, key=lambda i: matches.inliers[i]):
        p = ((matches.pts_a[i] + 0.5) * sa - 0.5)
        q = ((matches.pts_b[i] + 0.5) * sb - 0.5) + np.array([A.shape[1], 0])
        col = (0, 220, 0) if matches.inliers[i] else (0, 0, 230)
        p_i, q_i = tuple(int(round(v)) for v in p), tuple(int(round(v)) for v in q)
        cv2.line(canvas, p_i, q_i, col, lw, cv2.LINE_AA)
        cv2.circle(canvas, p_i, 2 * lw, col, lw, cv2.LINE_AA)
        cv2.circle(canvas, q_i, 2 * lw, col, lw, cv2.LINE_AA)
    text = f"{n} matches, {matches.n_inliers} inliers" + (f" ({matches.reason})" if matches.reason else "")
    (tw, th), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, 0.6 * lw, lw)
    cv2.rectangle(canvas, (4, 4), (16 + tw, 16 + 20 * lw + base - th + th), (0, 0, 0), -1)
    cv2.putText(canvas, text, (10, 10 + 20 * lw), cv2.FONT_HERSHEY_SIMPLEX, 0.6 * lw, (255, 255, 255), lw,
                cv2.LINE_AA)
    if path is not None:
        _atomic_imwrite(path, canvas)
    return canvas

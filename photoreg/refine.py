"""Direct refinement of a photo's pose against a scan where features fail: mutual information + edges.

Laser intensity and photos often share too little texture for feature matching (sparse mobile
LiDAR, other wavelengths and lighting, photos of the far side of what was scanned). Given a coarse
pose (an automatic estimate, a few control points, an SfM transfer), :func:`refine_direct`
maximizes a *point-based* similarity between the photo and the scan points visible from the
current pose.

**Objective.** The visible points (the index map of an intensity render at the current pose,
:func:`photoreg.render.render_pinhole`, so occlusion is handled; re-computed every round as the
pose moves) are projected with the camera model (OpenCV distortion included) and the photo is
sampled bilinearly at their projections. Points fade out over ``border_ramp_px`` at the image
border, so points leaving the image change the objective continuously. The objective has an
analytic gradient (chain rule through the projection; image gradients from Sobel filters) and is
maximized by L-BFGS-B over the pose (rotation increment about the camera axes, camera centre) and
optionally the focal length, in *whitened* parameters (unit = 1 px RMS image motion, so
rotation–translation trade-offs are as easy to follow as any other direction).

* **Mutual information** (``mi``) between the scan intensity of each point (rank-normalized,
  binned) and the photo's grey value (histogram-equalized) at its projection, or its gradient
  magnitude (``mi_channel="gradient"``). By default both sides are *local contrast*: the photo
  minus its Gaussian mean over ``mi_highpass_px`` and the intensity minus its mean over the same
  footprint (normalized convolution of the visible points splatted bilinearly at their own
  projections, sampled there), which removes the low-frequency shading (lamp fall-off, incidence
  angle, vignetting) that biases MI at coarse resolutions. (Taking that mean from the render image
  at the first pixel of each point's splat put it up to half a splat up-left of the point: on the
  grotto that moved the optimum by ~0.3 px and one start in five to a 0.9° wrong pose.) The joint histogram uses a cubic
  B-spline Parzen window on the photo axis (Mattes et al.), so MI is differentiable:
  ``dMI = Σ_p [w_p Σ_ab dK_p PMI_ab + dw_p (pmi_p − MI)] / Σ w``. MI is invariant to the
  radiometric transfer between the modalities, monotone or not. Reported in nats, with
  NID = 1 − MI / H(A, B).
* **Edge alignment** (``edge``): points on depth discontinuities (the near side of a relative
  depth jump above ``depth_edge_ratio``, a second difference so smooth slopes do not count) and on
  intensity edges are scored by the photo's edge map ``E = m / (m + τ)`` (``m`` the gradient
  magnitude of the blurred photo, ``τ`` its median) minus its local mean (``edge_highpass_px``:
  moving the points into clutter does not pay): the weighted mean of ``E`` over the edge points.
  It needs no shared texture, only shared outlines (far-side photos, other lighting).
  ``edge_map="idt"`` replaces ``E`` by Levinson & Thrun's inverse distance transform
  ``αE + (1 − α) max_q E(q) γ^d`` (a broad basin) and ``depth_edge_weighting="jump"`` weights
  scan-line depth edges by √(range jump): both measured on KITTI and *not* better there (the
  single-frame edge score is maximized away from the truth once all 6 DoF are free), so off by default. Dense scans
  take both kinds of edges from the render; a structured scan that is sparse in the view (mobile
  LiDAR) takes depth jumps along its scan lines and intensity edges from its own grid image,
  since the render fills the gaps between sparse scan lines with steps that look like edges.
  Render depth edges also include the near side of *gaps* in the render that have a farther
  surface across them (``shadow_edges``): a camera beside the station sees, next to each
  occluder's outline on the side away from the station, background the scanner could not see,
  so that outline is a gap, not a depth jump. And they are scored at the render's outline, not
  at the points (``edge_at_outline``: a fixed image offset per point, re-measured every round):
  the last points of a surface lie on average half a point spacing inside its outline (≈ 1.3 px
  on the 0.2° grotto at 640 px), while the photo's edge is at the outline. With a 0.2° grotto
  scan (denser than the photo) the points inside the outlines, and one of the pillar's two
  outlines missing, pulled the pose sideways: 0.24° / 14.5 mm from the true pose, the edge term
  alone 0.40°; now 0.027° / 1.4 mm (edge term alone 0.08°); over 3 scenes × 2 photos 0.03–0.09°,
  as with the 0.4° scan (0.05–0.08°).
* **Combined**: ``S = w_mi · MI / se_mi + w_edge · edge / se_edge``, each term in units of its
  sampling standard error at the round's start (``normalize_terms``), so a term on few points
  weighs less.

**Coarse to fine.** A Gaussian pyramid down to about ``coarse_size`` px, used down to ``finest_level``
or, for a photo finer than the scan, to the finest level with at least ``min_point_density`` visible
points per pixel (measured at the start pose): with several px between the points the objective
samples photo detail the scan does not resolve, and at 1 MP / 6 MP with a 0.4° grotto scan the
full-resolution levels ended 0.09° / 0.41° off and "too flat" (now 0.05° / 0.06°, the finest level
used 577 / 707 px wide). The finest level used always refines the full pose with both terms. At the coarsest level an
exhaustive search over rotations (± ``search_deg`` about the camera axes, grid of
``search_step_px``; the best grid maxima refined locally) gives a wide basin; the coarse levels
then refine the rotation only (a low-resolution image hardly tells rotation from translation) and
MI only (coarse edge maps are cluttered); the ``pose_levels`` / ``edge_levels`` finest levels
refine the full pose with both terms. Each round may move the points by at most ``max_step_px``
(px of its level); the whole refinement at most ``max_rotation_deg`` and ``max_translation``
(default: a quarter of the median depth of the visible points) from the start, else it stops
("ran away"). When the end scores lower than the start (both with the end's point set at the verdict's
level), the start is returned and assessed instead, with the reason (KITTI frame 1 from its true
extrinsics: the descent ended 6.25° away at a score of 17.6 against 19.8).

**Speed.** The per-point work of each evaluation (projection with its Jacobian, bilinear samples, border
fade; the MI histogram and its gradient) and the rotation search's grid (one pass per rotation) are
compiled (numba, :mod:`photoreg._mikernel`; each equals the NumPy model of this module, tested): on
the grotto a refinement from 3° / 10 cm takes 6.6–6.9 s at 1 MP and 8.4–9.5 s at 6 MP on 2 cores
(``tools/bench_direct.py``; 15.9 s and 30.1 s in NumPy).

**Trust.** At the final pose, at the finest level used that is at most ``assess_max_width`` px wide
(so that "1 px" means about the same misalignment relative to the scan's point spacing whatever
the photo's size), with the point set held fixed:

* ``peak_z``: the height of the score above random poses ``check_radius_px`` away, in robust
  standard deviations of the score over those poses (its background noise);
* ``sharpness``: the curvature of ``S`` along its weakest direction as the drop, in the same
  noise units, for a 1-px misalignment in that direction (``H`` by central differences of the
  analytic gradient, relative to the image-motion metric);
* ``agreement_px``: the two terms optimized separately from the final pose, the RMS image
  distance between their optima (px of the full image). A term without a significant peak of its
  own (``trust["term_peak_z"]`` below ``min_peak_z``) takes no part: far-side photos have edges but
  no shared texture;
* uncertainty per photo: the sandwich covariance ``H⁻¹ B H⁻¹`` of the M-estimator (``B`` the sum
  of the outer products of the per-point gradient contributions, inflated by the number of points
  within one blur footprint, whose errors are correlated), as ``std_center`` (world axes, metres),
  ``std_angles_deg`` (about the camera's x, y, z axes) and ``std_focal_px``. It is the
  noise-limited precision; systematic differences between the modalities are not in it.

``mi_edge_clearance_px`` (off by default) leaves MI points within that many level px of a relative
depth jump above ``mi_jump_ratio`` (or of the covered area's border) out; measured on the grotto
(2 scenes × 2 photos, from the true pose) it changed the final error by ±0.03° either way, i.e.
within the scatter of the estimate, so it is not used.

The result has ``converged=False`` and a ``reason`` when the objective is flat or not at a maximum
(curvature ≤ 0, ``sharpness`` below ``min_sharpness``), the peak is not significant (``peak_z``
below ``min_peak_z``), the terms disagree (``agreement_px`` above ``max_disagreement_px``) or the
refinement ran away. :class:`~photoreg.errors.RegistrationError` is raised only for unusable input
(a uniform photo, no scan point visible from the start, no usable term);
:class:`~photoreg.errors.InputError` for malformed arguments.

Integration: ``photoreg locate … --refine direct`` and the register pipeline call
:func:`refine_direct` with the located camera and keep the refined camera when ``converged``;
:meth:`DirectResult.to_dict` goes into the per-photo report, :func:`draw_overlay` gives the
before/after edge overlays.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field

import cv2
import numpy as np

from .camera import Camera, rotation_from_rvec
from .errors import InputError, RegistrationError

log = logging.getLogger(__name__)

__all__ = ["DirectConfig", "DirectResult", "refine_direct", "score_camera", "perturb_camera", "PhotoPyramid",
           "draw_overlay"]

_TERMS = ("mi", "edge")
_MI_CHANNELS = ("grey", "gradient")
_N_STACK = 6  # channels of a level: M, Mu, Mv (MI image and its gradient), E, Eu, Ev (edge map and gradient)


# ============================================================================ config / result
@dataclass
class DirectConfig:
    """Settings of :func:`refine_direct` (defaults measured by ``tools/eval_kitti_direct.py`` and the tests)."""

    terms: tuple[str, ...] = ("mi", "edge")  # which terms the objective has
    w_mi: float = 1.0
    w_edge: float = 1.0
    mi_highpass_px: float = 4.0  # MI on local contrast: photo and intensity minus their means over this σ (level px)
    edge_highpass_px: float = 6.0  # edge map minus its local mean over this σ (level px)
    edge_map: str = "contrast"  # contrast: E minus its local mean | idt: Levinson–Thrun inverse distance transform
    edge_idt_gamma: float = 0.9  # idt: decay per px of the level (0.9: a basin of ~20 level px)
    edge_idt_alpha: float = 1.0 / 3.0  # idt: weight of the edge map itself against its spread
    depth_edge_weighting: str = "ratio"  # ratio: relative 2nd difference | jump: √(range jump, m) (grid scans)
    depth_edge_min_jump: float = 0.3  # jump weighting: range jumps (m) below this are not edges
    normalize_terms: bool = True  # each term in units of its sampling standard error (else MI / mi_scale + edge)
    mi_scale: float = 0.1  # MI (nats) of a typical aligned cross-modal pair (used when normalize_terms is False)
    mi_channel: str = "grey"  # grey | gradient: the photo channel MI compares the scan intensity with
    bins: int = 24  # MI histogram bins per axis (the photo axis gets the cubic B-spline window)
    refine_focal: bool = False
    levels: int | None = None  # pyramid levels; None: coarsest level about ``coarse_size`` px wide
    coarse_size: int = 200
    finest_level: int = 0  # 0: the full-resolution photo is the last level ...
    min_point_density: float = 0.05  # ... or the finest level with at least this many visible points per px (0: off)
    blur_px: float = 1.0  # Gaussian blur (σ, px of the level) after the pyramid reduction
    max_points: int = 40000  # MI points per round at most (random subset of the visible points)
    max_edge_points: int = 20000
    points_per_pixel: float = 0.25  # at coarse levels at most this many points per level pixel ...
    min_level_points: int = 8000  # ... but at least this many
    depth_edge_ratio: float = 0.08  # relative depth jump that makes a depth discontinuity
    mi_jump_ratio: float = 0.03  # MI points are kept clear of relative depth jumps above this (dense scans) ...
    mi_edge_clearance_px: float = 0.0  # ... by this many px of the level (0: off)
    depth_edge_radius: int = 2  # neighbourhood (px of the render) searched for the jump
    shadow_edges: bool = True  # render depth edges: also the near side of uncovered gaps (scan shadows) ...
    shadow_edge_width: float = 0.1  # ... at most this fraction of the image width wide
    edge_at_outline: bool = True  # render depth edges are scored at the outline, not at the point inside it
    depth_edges: str = "auto"  # auto | render | grid (range jumps along the scan lines of a structured scan)
    sparse_density: float = 0.25  # visible points per covered render pixel below which a scan counts as sparse
    grid_intensity_edges: bool = True  # sparse structured scans: intensity edges from the scan's grid image
    intensity_edge_weight: float = 0.3  # weight of render-intensity edge points relative to depth edges (dense)
    intensity_edge_quantile: float = 0.9  # render gradient quantile above which a point is an intensity edge
    render_max_pixels: int = 1_500_000  # visibility renders are at most this size
    border_ramp_px: float = 4.0  # points fade out over this many px (of the level) at the image border
    max_step_px: float = 4.0  # bound on the displacement per round (px of the level)
    search_deg: float = 4.0  # exhaustive rotation search ± this at the coarsest level first (0: off)
    search_step_px: float = 2.0  # its grid step (px of the coarsest level)
    search_candidates: int = 4  # grid maxima refined locally
    pose_levels: int = 2  # the full pose is refined at this many finest levels, only the rotation above them
    edge_levels: int = 2  # the edge term is used at this many finest levels (coarse edge maps are cluttered)
    max_rounds: int = 4  # rounds (visibility → optimization) per level
    max_iter: int = 40  # L-BFGS-B iterations per round
    tol_px: float = 0.05  # a level is done when a round moves the points less than this (px of the level)
    max_rotation_deg: float = 12.0  # bound on the total change from the start
    max_translation: float | None = None  # metres; None: 0.25 × median depth of the visible points
    min_points: int = 100
    min_peak_z: float = 5.0  # peak height above poses 8 px away, in robust standard deviations
    min_sharpness: float = 0.05  # score drop per px (of the finest level used) along the weakest direction, noise units
    max_disagreement_px: float = 2.0
    check_radius_px: float = 8.0  # radius of the random poses the peak is compared with (px of the assessed level)
    check_samples: int = 24
    assess_max_width: int = 1000  # the verdict is made at the finest level at most this wide (px)
    seed: int = 0

    def __post_init__(self):
        self.terms = tuple(self.terms)
        bad = [t for t in self.terms if t not in _TERMS]
        if bad or not self.terms:
            raise InputError(f"unknown or no objective terms {list(self.terms)}; valid: {', '.join(_TERMS)}",
                             field="terms")
        if self.depth_edges not in ("auto", "render", "grid"):
            raise InputError(f"unknown depth_edges {self.depth_edges!r}; valid: auto, render, grid",
                             field="depth_edges")
        if self.edge_map not in ("contrast", "idt"):
            raise InputError(f"unknown edge_map {self.edge_map!r}; valid: contrast, idt", field="edge_map")
        if self.depth_edge_weighting not in ("ratio", "jump"):
            raise InputError(f"unknown depth_edge_weighting {self.depth_edge_weighting!r}; valid: ratio, jump",
                             field="depth_edge_weighting")
        if not 0 < self.edge_idt_gamma < 1:
            raise InputError(f"edge_idt_gamma must be within (0, 1), got {self.edge_idt_gamma}", field="edge_idt_gamma")
        if self.mi_channel not in _MI_CHANNELS:
            raise InputError(f"unknown mi_channel {self.mi_channel!r}; valid: {', '.join(_MI_CHANNELS)}",
                             field="mi_channel")
        if not 4 <= int(self.bins) <= 256:
            raise InputError(f"bins must be within 4…256, got {self.bins}", field="bins")
        self.bins = int(self.bins)
        for name in ("max_step_px", "blur_px", "mi_scale", "check_radius_px", "tol_px", "max_rotation_deg"):
            v = getattr(self, name)
            if not (v > 0 and math.isfinite(v)):
                raise InputError(f"{name} must be positive, got {v}", field=name)
        if self.w_mi < 0 or self.w_edge < 0 or (self.w_mi == 0 and self.w_edge == 0):
            raise InputError("w_mi and w_edge must be ≥ 0 and not both 0", field="w_mi/w_edge")
        if self.max_translation is not None and not self.max_translation > 0:
            raise InputError(f"max_translation must be positive, got {self.max_translation}", field="max_translation")


@dataclass
class DirectResult:
    """Outcome of :func:`refine_direct`.

    ``camera``: the refined camera (the start camera when the refinement failed before moving).
    ``score`` / ``score_start``: the combined objective at the end / at the start (finest level,
    same point set). ``terms`` / ``terms_start``: ``{"mi": nats, "nid": …, "edge": 0…1}``.
    ``sharpness``, ``peak_z``, ``agreement_px``, ``trust``: see the module docstring.
    ``std_center`` (metres, world axes), ``std_angles_deg`` (about the camera axes), ``std_focal_px``.
    ``reason``: why it did not converge ("" when it did). ``history``: one entry per round.
    """

    camera: Camera
    converged: bool
    score: float
    score_start: float
    terms: dict = field(default_factory=dict)
    terms_start: dict = field(default_factory=dict)
    std_angles_deg: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    std_center: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    std_focal_px: float = math.nan
    sharpness: float = math.nan
    peak_z: float = math.nan
    agreement_px: float = math.nan
    reason: str = ""
    trust: dict = field(default_factory=dict)
    history: list = field(default_factory=list)
    n_points: int = 0
    n_edge_points: int = 0
    rotation_change_deg: float = 0.0
    center_change: float = 0.0
    time_s: float = 0.0
    evaluations: int = 0  # objective evaluations (value or value + gradient)

    def summary(self) -> str:
        state = "converged" if self.converged else f"NOT converged ({self.reason})"
        t = self.terms
        terms = ", ".join(f"{k} {t[k]:.3f}{' nats' if k == 'mi' else ''}" for k in ("mi", "edge")
                          if math.isfinite(t.get(k, math.nan)))
        agree = f", terms agree to {self.agreement_px:.2f} px" if math.isfinite(self.agreement_px) else ""
        sig = (f"σC {np.linalg.norm(self.std_center) * 1000:.1f} mm, σangles {np.max(self.std_angles_deg):.4f}°"
               if np.all(np.isfinite(self.std_angles_deg)) else "no uncertainty (not at a maximum)")
        return (f"direct refinement {state}: score {self.score_start:.3f} → {self.score:.3f} ({terms}), "
                f"peak {self.peak_z:.1f}σ, sharpness {self.sharpness:.2f}/px{agree}, "
                f"moved {self.rotation_change_deg:.3f}° / {self.center_change * 1000:.1f} mm, {sig}")

    def to_dict(self) -> dict:
        def f(v):
            return None if v is None or (isinstance(v, float) and not math.isfinite(v)) else v

        return {
            "converged": bool(self.converged), "reason": self.reason, "score": f(float(self.score)),
            "score_start": f(float(self.score_start)), "terms": {k: f(float(v)) for k, v in self.terms.items()},
            "terms_start": {k: f(float(v)) for k, v in self.terms_start.items()},
            "sharpness": f(float(self.sharpness)), "peak_z": f(float(self.peak_z)),
            "agreement_px": f(float(self.agreement_px)),
            "std_angles_deg": [f(float(v)) for v in self.std_angles_deg],
            "std_center_m": [f(float(v)) for v in self.std_center], "std_focal_px": f(float(self.std_focal_px)),
            "rotation_change_deg": float(self.rotation_change_deg), "center_change_m": float(self.center_change),
            "n_points": int(self.n_points), "n_edge_points": int(self.n_edge_points),
            "time_s": float(self.time_s), "evaluations": int(self.evaluations), "trust": self.trust,
            "camera": self.camera.to_dict(),
        }


# ============================================================================ photo pyramid
@dataclass
class _Level:
    scale: float  # level pixels per full-resolution pixel
    stack: np.ndarray  # (H, W, 6) float32: M, dM/du, dM/dv, E, dE/du, dE/dv
    blur: float

    @property
    def shape(self) -> tuple[int, int]:
        return self.stack.shape[:2]


def _gray_float(photo) -> np.ndarray:
    from .match import to_gray

    g = to_gray(photo, dtype=np.float32)
    if g.size == 0 or g.shape[0] < 8 or g.shape[1] < 8:
        raise RegistrationError(f"photo of shape {g.shape} is too small for direct refinement (≥ 8×8 px)")
    if float(g.max() - g.min()) < 1e-6:
        raise RegistrationError("photo is uniform (no grey-level variation); direct refinement needs image content")
    return g


def _equalize(g: np.ndarray) -> np.ndarray:
    """Histogram equalization of a float image in [0, 1] (fine bins, float output)."""
    q = np.clip((g * 4095.0 + 0.5).astype(np.int32), 0, 4095)
    h = np.bincount(q.ravel(), minlength=4096).astype(np.float64)
    c = np.cumsum(h)
    c = (c - 0.5 * h) / c[-1]
    return c[q].astype(np.float32)


def _deriv(img: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    du = cv2.Sobel(img, cv2.CV_32F, 1, 0, ksize=3, scale=1.0 / 8.0, borderType=cv2.BORDER_REPLICATE)
    dv = cv2.Sobel(img, cv2.CV_32F, 0, 1, ksize=3, scale=1.0 / 8.0, borderType=cv2.BORDER_REPLICATE)
    return du, dv


def _idt(E: np.ndarray, gamma: float, alpha: float) -> np.ndarray:
    """Inverse distance transform of an edge map: ``α E + (1 − α) max_q E(q) γ^d(p, q)`` (chessboard d).

    Iterated 3×3 dilations, until ``γ^k`` < 2 % of the maximum: a broad, monotone basin around every edge.
    """
    M = E.astype(np.float32, copy=True)
    k = np.ones((3, 3), np.uint8)
    n = int(math.ceil(math.log(0.02) / math.log(gamma)))
    g = np.float32(gamma)
    for _ in range(n):
        M = np.maximum(E, g * cv2.dilate(M, k))
    return (alpha * E + (1 - alpha) * M).astype(np.float32)


def _blur(img: np.ndarray, sigma: float) -> np.ndarray:
    if sigma <= 0:
        return img
    return cv2.GaussianBlur(img, (0, 0), sigma, borderType=cv2.BORDER_REPLICATE)


class PhotoPyramid:
    """The photo prepared for :func:`refine_direct`: per level the MI image, the edge map and their gradients.

    Build once per photo and pass it as ``photo`` to several calls (e.g. many starts) to save the
    preparation time.
    """

    def __init__(self, photo, n_levels: int, *, blur_px: float = 1.0, mi_channel: str = "grey",
                 highpass_px: float = 0.0, edge_highpass_px: float = 0.0, edge_map: str = "contrast",
                 idt_gamma: float = 0.9, idt_alpha: float = 1.0 / 3.0):
        g = _gray_float(photo)
        self.full_shape = g.shape
        self.mi_channel = mi_channel
        eq = _equalize(g)
        self.levels: list[_Level] = []
        cur_g, cur_e = g, eq
        for lev in range(n_levels):
            if lev:
                cur_g = cv2.pyrDown(cur_g)
                cur_e = cv2.pyrDown(cur_e)
            s = blur_px
            gb = _blur(cur_g, s)
            gu, gv = _deriv(gb)
            mag = np.sqrt(gu * gu + gv * gv)
            tau = max(float(np.median(mag)), 1e-4)
            E = mag / (mag + tau)
            if edge_map == "idt":  # Levinson & Thrun (RSS 2013): D = αE + (1 − α) max_q E(q) γ^d(p, q)
                E = _blur(_idt(E, idt_gamma, idt_alpha), 0.5 * s)
            else:
                E = _blur(E, 0.5 * s)
            if edge_highpass_px > 0 and edge_map != "idt":  # edges relative to the local clutter
                E = E - _blur(E, edge_highpass_px)
            if mi_channel == "gradient":
                M = _equalize(np.clip(mag / max(float(np.percentile(mag, 99.5)), 1e-6), 0, 1))
                M = _blur(M, 0.5 * s)
            elif highpass_px > 0:
                hp = gb - _blur(gb, highpass_px)
                lo_, hi_ = np.percentile(hp, [0.5, 99.5])
                M = _blur(_equalize(np.clip((hp - lo_) / max(hi_ - lo_, 1e-6), 0, 1).astype(np.float32)), 0.5 * s)
            else:
                M = _blur(cur_e, s)
            Mu, Mv = _deriv(M)
            Eu, Ev = _deriv(E)
            stack = np.ascontiguousarray(np.stack([M, Mu, Mv, E, Eu, Ev], axis=2).astype(np.float32))
            self.levels.append(_Level(0.5**lev, stack, s))

    @classmethod
    def for_config(cls, photo, n_levels: int, cfg: DirectConfig) -> PhotoPyramid:
        """The pyramid ``cfg`` asks for (blur, MI channel, high-pass, edge map)."""
        return cls(photo, n_levels, blur_px=cfg.blur_px, mi_channel=cfg.mi_channel, highpass_px=cfg.mi_highpass_px,
                   edge_highpass_px=cfg.edge_highpass_px, edge_map=cfg.edge_map, idt_gamma=cfg.edge_idt_gamma,
                   idt_alpha=cfg.edge_idt_alpha)

    @staticmethod
    def n_levels_for(shape, coarse_size: int) -> int:
        """Levels down to a coarsest level about ``coarse_size`` px wide and at least ¾ of that high (the
        shorter side): a wide photo (KITTI's 1242 × 375) keeps a coarsest level of 621 × 188 px, not a
        155 × 47 px strip in which the rotation search finds spurious maxima (measured on KITTI from 2° /
        20 cm: frame 0 ended 0.14–1.9° off instead of 5–9°); 4:3 and 3:2 photos are unaffected."""
        c = max(16, coarse_size)
        ratio = min(max(shape[0], shape[1]) / c, min(shape[0], shape[1]) / (0.75 * c))
        return max(1, 1 + int(math.floor(math.log2(max(1.0, ratio)))))

    def level_camera(self, camera: Camera, lev: int) -> Camera:
        """``camera`` for the image of level ``lev``: cv2.pyrDown centres output pixel i on input pixel 2i."""
        L = self.levels[lev]
        h, w = L.shape
        s = 0.5**lev
        return camera.copy(width=w, height=h, fx=camera.fx * s, fy=camera.fy * s, cx=camera.cx * s, cy=camera.cy * s)


def _splat(uv: np.ndarray, val: np.ndarray, w: int, h: int) -> np.ndarray:
    """Bilinear splat (H, W) float32 of the values ``val`` at pixel coordinates ``uv`` (outside: dropped)."""
    out = np.zeros(h * w, np.float64)
    u0 = np.floor(uv[:, 0]).astype(np.int64)
    v0 = np.floor(uv[:, 1]).astype(np.int64)
    fu = uv[:, 0] - u0
    fv = uv[:, 1] - v0
    for du, dv, wt in ((0, 0, (1 - fu) * (1 - fv)), (1, 0, fu * (1 - fv)), (0, 1, (1 - fu) * fv), (1, 1, fu * fv)):
        uu, vv = u0 + du, v0 + dv
        ok = (uu >= 0) & (uu < w) & (vv >= 0) & (vv < h)
        out += np.bincount(vv[ok] * w + uu[ok], weights=(wt * val)[ok], minlength=h * w)
    return out.reshape(h, w).astype(np.float32)


def _sample(stack: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear samples (N, C) float32 of ``stack`` (H, W, C) at pixel coordinates ``uv`` (clamped to the image)."""
    h, w, c = stack.shape
    u = np.clip(uv[:, 0], 0.0, w - 1.000001)
    v = np.clip(uv[:, 1], 0.0, h - 1.000001)
    u0 = u.astype(np.int64)
    v0 = v.astype(np.int64)
    fu = (u - u0).astype(np.float32)[:, None]
    fv = (v - v0).astype(np.float32)[:, None]
    flat = stack.reshape(-1, c)
    i00 = v0 * w + u0
    a = np.take(flat, i00, axis=0)
    b = np.take(flat, i00 + 1, axis=0)
    top = a + (b - a) * fu
    a = np.take(flat, i00 + w, axis=0)
    b = np.take(flat, i00 + w + 1, axis=0)
    bot = a + (b - a) * fu
    return top + (bot - top) * fv


# ============================================================================ projection with Jacobian
def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def _left_jacobian(w: np.ndarray) -> np.ndarray:
    th = float(np.linalg.norm(w))
    W = _skew(w)
    if th < 1e-8:
        return np.eye(3) + 0.5 * W
    return np.eye(3) + (1 - math.cos(th)) / th**2 * W + (th - math.sin(th)) / th**3 * (W @ W)


class _Pose:
    """Parameterization around a base camera: x = (ω / s_r, δC / s_t[, δlog f / s_f]) in ~pixel units."""

    def __init__(self, camera: Camera, offset: np.ndarray, z_med: float, refine_focal: bool):
        self.cam = camera
        self.R0 = camera.R.copy()
        self.C0 = camera.center - offset  # local frame
        self.offset = offset
        f = 0.5 * (camera.fx + camera.fy)
        self.s_r = 1.0 / f
        self.s_t = max(z_med, 1e-6) / f
        self.s_f = 1.0 / (0.5 * math.hypot(camera.width, camera.height))
        self.k = 7 if refine_focal else 6

    def unpack(self, x: np.ndarray):
        w = x[:3] * self.s_r
        R = rotation_from_rvec(w) @ self.R0
        C = self.C0 + x[3:6] * self.s_t
        ef = math.exp(x[6] * self.s_f) if self.k == 7 else 1.0
        return w, R, C, ef

    def camera(self, x: np.ndarray, full: Camera | None = None) -> Camera:
        """The camera of parameters ``x`` (intrinsics of ``full`` if given, else of the base camera)."""
        _, R, C, ef = self.unpack(np.asarray(x, dtype=np.float64))
        base = full or self.cam
        c = base.copy(fx=base.fx * ef, fy=base.fy * ef)
        return c.with_center(R, C + self.offset)

    def project(self, X: np.ndarray, x: np.ndarray, cam: Camera, jac: bool):
        """Pixels (N, 2) in ``cam``'s image (its intrinsics, the pose of ``x``), and ∂uv/∂x (N, 2, k)."""
        w, R, C, ef = self.unpack(x)
        Xc = (X - C) @ R.T
        z = np.maximum(Xc[:, 2], 1e-9)
        xn = Xc[:, 0] / z
        yn = Xc[:, 1] / z
        k1, k2, p1, p2, k3 = cam.dist
        fx, fy = cam.fx * ef, cam.fy * ef
        r2 = xn * xn + yn * yn
        s = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        xd = xn * s + 2 * p1 * xn * yn + p2 * (r2 + 2 * xn * xn)
        yd = yn * s + p1 * (r2 + 2 * yn * yn) + 2 * p2 * xn * yn
        uv = np.stack([fx * xd + cam.cx, fy * yd + cam.cy], axis=1)
        if not jac:
            return uv, None
        ds = k1 + r2 * (2 * k2 + 3 * k3 * r2)
        dxx = s + 2 * xn * xn * ds + 2 * p1 * yn + 6 * p2 * xn
        dxy = 2 * xn * yn * ds + 2 * p1 * xn + 2 * p2 * yn
        dyy = s + 2 * yn * yn * ds + 6 * p1 * yn + 2 * p2 * xn
        iz = 1.0 / z
        # A = diag(f) · D · ∂(xn, yn)/∂Xc   (N, 2, 3)
        A = np.empty((len(X), 2, 3))
        A[:, 0, 0] = fx * dxx * iz
        A[:, 0, 1] = fx * dxy * iz
        A[:, 0, 2] = -fx * (dxx * xn + dxy * yn) * iz
        A[:, 1, 0] = fy * dxy * iz
        A[:, 1, 1] = fy * dyy * iz
        A[:, 1, 2] = -fy * (dxy * xn + dyy * yn) * iz
        J = np.empty((len(X), 2, self.k))
        # ∂Xc/∂ω = −[Xc]× J_l(ω)
        Jl = _left_jacobian(w) * self.s_r
        # A @ (−[Xc]×): rows a; (a × Xc)ᵀ ... compute −A[Xc]× = A × columns
        Xc0, Xc1, Xc2 = Xc[:, 0], Xc[:, 1], Xc[:, 2]
        for r in range(2):
            a0, a1, a2 = A[:, r, 0], A[:, r, 1], A[:, r, 2]
            # the row a · (−[Xc]×) is Xc × a, since a · (−Xc × v) = v · (Xc × a)
            m0 = Xc1 * a2 - Xc2 * a1
            m1 = Xc2 * a0 - Xc0 * a2
            m2 = Xc0 * a1 - Xc1 * a0
            M = np.stack([m0, m1, m2], axis=1)
            J[:, r, :3] = M @ Jl
        J[:, :, 3:6] = -np.einsum("nij,jk->nik", A, R) * self.s_t
        if self.k == 7:
            J[:, 0, 6] = fx * xd * self.s_f
            J[:, 1, 6] = fy * yd * self.s_f
        return uv, J


# ============================================================================ point sets
@dataclass
class _Points:
    X: np.ndarray  # (N, 3) local coordinates (float64)
    a_bin: np.ndarray  # (N,) int: scan-intensity bin (−1: no MI for this point)
    edge_w: np.ndarray  # (N,) float: edge weight (0: not an edge point)
    edge_kind: np.ndarray  # (N,) int8: 1 depth discontinuity, 2 intensity edge, 0 neither
    mi_idx: np.ndarray  # indices into X of the MI points
    edge_idx: np.ndarray  # indices into X of the edge points
    z_med: float
    n_visible: int
    n_depth_edges: int
    n_intensity_edges: int
    covered_px: float = 0.0  # pixels of ``camera`` the visible points cover (render coverage, scaled)
    edge_off: np.ndarray | None = None  # (N, 2) px of ``camera``: depth-edge point → the outline it marks
    off_width: int = 0  # width (px) of the camera ``edge_off`` is measured in


def _point_intensity(scan) -> np.ndarray | None:
    if scan.intensity is not None:
        return np.asarray(scan.intensity, dtype=np.float64)
    if scan.rgb is not None:
        return scan.rgb.astype(np.float64) @ np.array([0.299, 0.587, 0.114])
    return None


_GRID_EDGE_CACHE: dict = {}


def _grid_depth_jumps(scan, absolute: bool = False) -> np.ndarray:
    """Per point: relative range jump to its scan-line neighbours (second difference along the grid row).

    ``(r_prev + r_next − 2 r) / r`` (one-sided where a neighbour is missing): large on the near side of an
    occluding edge, about 0 on smooth surfaces seen at any angle. Cached per scan object.
    """
    import weakref

    key = (id(scan), absolute)
    hit = _GRID_EDGE_CACHE.get(key)
    if hit is not None and hit[0]() is scan and hit[1] is scan.xyz:
        return hit[2]
    n = len(scan.xyz)
    g = scan.grid.astype(np.int64)
    origin = scan.station[:3, 3] if scan.station is not None else np.zeros(3)
    rng_ = np.linalg.norm(scan.xyz - origin, axis=1)
    order = np.lexsort((g[:, 1], g[:, 0]))
    rows, cols, r = g[order, 0], g[order, 1], rng_[order]
    max_gap = 3
    prev_ok = np.zeros(n, bool)
    prev_ok[1:] = (rows[1:] == rows[:-1]) & (cols[1:] - cols[:-1] <= max_gap)
    next_ok = np.zeros(n, bool)
    next_ok[:-1] = prev_ok[1:]
    rp = np.where(prev_ok, np.roll(r, 1), np.nan)
    rn = np.where(next_ok, np.roll(r, -1), np.nan)
    if absolute:  # the larger range step to a scan-line neighbour behind this point (m), 0 if none
        j = np.maximum(np.nan_to_num(rp - r, nan=0.0), np.nan_to_num(rn - r, nan=0.0))
        out = np.zeros(n, np.float32)
        out[order] = np.maximum(j, 0.0)
        _GRID_EDGE_CACHE[key] = (weakref.ref(scan), scan.xyz, out)
        weakref.finalize(scan, _GRID_EDGE_CACHE.pop, key, None)
        return out
    with np.errstate(invalid="ignore", divide="ignore"):
        both = prev_ok & next_ok
        j = np.where(both, rp + rn - 2 * r, np.where(prev_ok, rp - r, np.where(next_ok, rn - r, 0.0)))
        j = j / np.maximum(r, 1e-6)
    out = np.zeros(n, np.float32)
    out[order] = np.nan_to_num(j, nan=0.0)
    _GRID_EDGE_CACHE[key] = (weakref.ref(scan), scan.xyz, out)
    weakref.finalize(scan, _GRID_EDGE_CACHE.pop, key, None)
    return out


def _grid_intensity_edges(scan, inten: np.ndarray) -> np.ndarray:
    """Per point: intensity gradient magnitude in the scan's own (row, column) grid image (rank-normalized,
    smoothed by normalized convolution over one cell). Cached per scan object."""
    import weakref

    key = ("int", id(scan))
    hit = _GRID_EDGE_CACHE.get(key)
    if hit is not None and hit[0]() is scan and hit[1] is scan.xyz:
        return hit[2]
    rows, cols = (int(v) for v in scan.grid_shape)
    g = scan.grid.astype(np.int64)
    ok = (g[:, 0] >= 0) & (g[:, 0] < rows) & (g[:, 1] >= 0) & (g[:, 1] < cols)
    order = np.argsort(inten, kind="stable")
    rk = np.empty(len(inten), np.float32)
    rk[order] = (np.arange(len(inten)) + 0.5) / len(inten)
    img = np.zeros((rows, cols), np.float32)
    m = np.zeros((rows, cols), np.float32)
    img[g[ok, 0], g[ok, 1]] = rk[ok]
    m[g[ok, 0], g[ok, 1]] = 1.0
    sm = _blur(img, 1.0) / np.maximum(_blur(m, 1.0), 1e-6)
    gu, gv = _deriv(sm)
    gm = np.sqrt(gu * gu + gv * gv)
    gm[cv2.erode(m, np.ones((3, 3), np.uint8)) < 1] = 0  # not at the border of the covered cells
    out = np.zeros(len(inten), np.float32)
    out[ok] = gm[g[ok, 0], g[ok, 1]]
    _GRID_EDGE_CACHE[key] = (weakref.ref(scan), scan.xyz, out)
    weakref.finalize(scan, _GRID_EDGE_CACHE.pop, key, None)
    return out


def _shadow_edge_weights(depth: np.ndarray, valid: np.ndarray, ratio: float, max_px: float) -> np.ndarray:
    """Depth-edge weights (H, W) of the covered pixels on the near side of an uncovered gap of the render.

    Seen from a camera away from the station, every occluder hides, next to its outline on the side away
    from the station, a strip of background the scanner could not see (its scan shadow): the render shows
    a gap there, not a depth jump, so only the occluder's other outline counted as a depth edge and the
    edge term pulled the points sideways. A covered pixel bordering a gap (at most ``max_px`` wide along
    its row or column) is an occluding outline when the surface across the gap is farther by more than
    ``ratio``. The far end of a shadow (the background seen again), gaps that reach the image border and
    the ends of the coverage are not edges.
    """
    h, w = depth.shape
    across = np.zeros((h, w), np.float32)
    for D, H, A in ((depth, ~valid, across), (depth.T, ~valid.T, across.T)):  # along rows, then columns
        P = np.zeros((H.shape[0], H.shape[1] + 2), np.int8)
        P[:, 1:-1] = H
        d = np.diff(P, axis=1)
        st = np.argwhere(d == 1)  # gap starts at column c: its near border is c − 1
        en = np.argwhere(d == -1)  # gap ends at column c − 1: its far border is c
        if not len(st):
            continue
        r, a, b = st[:, 0], st[:, 1] - 1, en[:, 1]
        ok = (a >= 0) & (b < H.shape[1]) & (b - a - 1 <= max_px)
        r, a, b = r[ok], a[ok], b[ok]
        np.maximum.at(A, (r, a), D[r, b])
        np.maximum.at(A, (r, b), D[r, a])
    with np.errstate(divide="ignore", invalid="ignore"):
        jump = np.where(valid & (across > 0), (across - depth) / np.maximum(depth, 1e-6), 0.0)
    return np.clip((jump - ratio) / ratio, 0.0, 1.0).astype(np.float32)


def _outline_offsets(far: np.ndarray, uv: np.ndarray, max_px: float = 3.0) -> np.ndarray:
    """Image offsets (N, 2) from depth-edge points at pixels ``uv`` of a render to the outline they are next to.

    The last scan point on the near side of an outline lies on average half a point spacing inside it
    (more at grazing outlines, ~1.3 px on the 0.2° grotto at 640 px), and the band of pixels that marks
    depth-edge points adds to that; the photo's edge is at the outline. The render's outline (its splats
    close the gaps between the points) is the boundary of ``far`` (gaps and pixels behind a jump): the
    offset goes to the midpoint between the nearest ``far`` pixel and its neighbour on the point's side.
    Offsets longer than ``max_px`` (no outline near the point) are 0.
    """
    h, w = far.shape
    if not far.any() or len(uv) == 0:
        return np.zeros((len(uv), 2))
    dist, lab = cv2.distanceTransformWithLabels((~far).astype(np.uint8), cv2.DIST_L2, 5,
                                                labelType=cv2.DIST_LABEL_PIXEL)
    fy, fx = np.nonzero(far)  # label k (1-based) ↔ the k-th zero pixel in row-major order
    ij = np.clip(np.round(np.nan_to_num(uv, nan=-1.0)).astype(np.int64), 0, [w - 1, h - 1])
    k = lab[ij[:, 1], ij[:, 0]].astype(np.int64) - 1
    q = np.stack([fx[np.clip(k, 0, len(fx) - 1)], fy[np.clip(k, 0, len(fx) - 1)]], axis=1).astype(np.float64)
    d = q - uv
    n = np.linalg.norm(d, axis=1)
    step = np.where(np.abs(d[:, 0]) >= np.abs(d[:, 1]), np.abs(d[:, 0]), np.abs(d[:, 1]))
    off = d * np.clip(1.0 - 0.5 / np.maximum(step, 1e-9), 0.0, None)[:, None]  # half a pixel back from q's centre
    bad = (k < 0) | ~np.isfinite(n) | (np.linalg.norm(off, axis=1) > max_px)
    off[bad] = 0.0
    return off


def _select_points(scan, offset, camera: Camera, mesh, cfg: DirectConfig, rng, bins: int,
                   margin: float = 0.0, max_points: int | None = None, lev: int = 0) -> _Points:
    """Visible points (from a render at ``camera``), their intensity bins and edge weights.

    Points that project within ``margin`` px of the image border are left out. Depth edges come from
    the render's depth map (dense scans: relative depth jumps and the near side of gaps with a farther
    surface across them, each point with its image offset to the outline it marks) or, for a structured
    scan that is sparse in this view (fewer visible points than ``sparse_density`` per render pixel,
    e.g. mobile LiDAR), from range jumps along its scan lines: the render fills the gaps between sparse
    scan lines with steps that would look like edges.
    """
    from .render import render_pinhole

    rc = camera
    npx = camera.width * camera.height
    if npx > cfg.render_max_pixels:
        rc = camera.scaled(math.sqrt(cfg.render_max_pixels / npx))
    inten = _point_intensity(scan)
    r = render_pinhole(scan, rc, attribute="intensity" if inten is not None else
                       np.zeros(len(scan.xyz), np.float32), normalize="rank", mesh=mesh)
    idx_map = r.index
    valid = idx_map >= 0
    # one entry per visible point (a point shown in several pixels counts once)
    vis, first = np.unique(idx_map[valid], return_index=True)
    n_vis = len(vis)
    if n_vis == 0:
        return _Points(np.zeros((0, 3)), np.zeros(0, np.int64), np.zeros(0), np.zeros(0, np.int8),
                       np.zeros(0, np.int64), np.zeros(0, np.int64), math.nan, 0, 0, 0)
    pix = np.flatnonzero(valid.ravel())[first]  # a pixel showing each point
    sparse = n_vis < cfg.sparse_density * float(valid.sum())
    mode = cfg.depth_edges
    if mode == "auto":
        mode = "grid" if (sparse and scan.grid is not None) else "render"
    if mode == "grid" and scan.grid is None:
        raise InputError("depth_edges='grid' needs a structured scan (row/column grid)", field="depth_edges")
    wd_vis = np.zeros(n_vis, np.float32)
    wi_vis = np.zeros(n_vis, np.float32)
    off_vis = None
    ratio = cfg.depth_edge_ratio
    if mode == "grid" and cfg.depth_edge_weighting == "jump":  # Levinson & Thrun: √(range jump) on the near side
        jump = _grid_depth_jumps(scan, absolute=True)[vis]
        wd_vis = np.where(jump >= cfg.depth_edge_min_jump, np.sqrt(np.clip(jump, 0, 4.0) / 4.0), 0.0)
        wd_vis = wd_vis.astype(np.float32)
    elif mode == "grid":
        jump = _grid_depth_jumps(scan)[vis]
        wd_vis = np.clip((jump - ratio) / ratio, 0.0, 1.0).astype(np.float32)
    else:
        depth = np.where(valid, r.depth, 0.0).astype(np.float32)
        k = 2 * int(cfg.depth_edge_radius) + 1
        ker = np.ones((k, k), np.uint8)
        dmax = cv2.dilate(depth, ker)
        dmin = cv2.erode(np.where(valid, depth, np.float32(np.inf)).astype(np.float32), ker)
        dmin = np.where(np.isfinite(dmin), dmin, depth)
        # asymmetry of the neighbourhood: a jump up on one side that a smooth slope does not explain
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            jump = np.where(valid, (dmax + dmin - 2 * depth) / np.maximum(depth, 1e-6), 0.0)
        w_depth = np.clip((jump - ratio) / ratio, 0.0, 1.0).astype(np.float32)
        w_depth[~valid] = 0
        if cfg.shadow_edges:  # occluding contours against the scan's shadow (uncovered pixels behind them)
            w_depth = np.maximum(w_depth, _shadow_edge_weights(depth, valid, ratio, cfg.shadow_edge_width * rc.width))
        wd = np.zeros(len(scan.xyz), np.float32)
        np.maximum.at(wd, idx_map[valid], w_depth[valid])
        wd_vis = wd[vis]
        if cfg.edge_at_outline and (wd_vis > 0).any():
            # the far side of the outlines: gaps and pixels beyond a jump from a nearer neighbour
            with np.errstate(over="ignore", invalid="ignore"):
                far = ~valid | (depth > dmin * (1.0 + ratio))
            off_vis = np.zeros((n_vis, 2))
            sel_e = np.flatnonzero(wd_vis > 0)
            off_vis[sel_e] = _outline_offsets(far, rc.project(scan.xyz[vis[sel_e]])) * (camera.width / rc.width)
    # intensity edges of the render (dense scans; inside the covered area: coverage borders are not edges)
    if not sparse and cfg.intensity_edge_weight > 0:
        img = r.image if r.image.ndim == 2 else r.image.mean(axis=2)
        inner = cv2.erode(valid.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
        gu, gv = _deriv(_blur(img.astype(np.float32), 1.0))
        gm = np.sqrt(gu * gu + gv * gv)
        if inner.any():
            thr = float(np.quantile(gm[inner], cfg.intensity_edge_quantile))
            if thr > 0:
                w_int = np.clip((gm - thr) / thr, 0.0, 1.0) * cfg.intensity_edge_weight
                w_int[~inner] = 0
                wi = np.zeros(len(scan.xyz), np.float32)
                np.maximum.at(wi, idx_map[valid], w_int[valid].astype(np.float32))
                wi_vis = wi[vis]
    elif sparse and scan.grid is not None and cfg.intensity_edge_weight > 0 and inten is not None \
            and cfg.grid_intensity_edges:
        gi = _grid_intensity_edges(scan, inten)[vis]
        vals_ = gi[gi > 0]
        if len(vals_):
            thr = float(np.quantile(gi, cfg.intensity_edge_quantile))
            if thr > 0:
                wi_vis = (np.clip((gi - thr) / thr, 0.0, 1.0) * cfg.intensity_edge_weight).astype(np.float32)
    ew = np.maximum(wd_vis, wi_vis).astype(np.float64)
    # MI points near depth jumps / the coverage border (dense scans): what is seen there changes with the
    # pose (occlusion) and the photo's blur and high-pass mix both surfaces
    clear_ok = np.ones(n_vis, bool)
    if cfg.mi_edge_clearance_px > 0 and (not sparse or scan.grid is None or n_vis >= 0.05 * float(valid.sum())):
        dep = np.where(valid, r.depth, 0.0).astype(np.float32)
        k3 = np.ones((3, 3), np.uint8)
        dmx = cv2.dilate(dep, k3)
        dmn = cv2.erode(np.where(valid, dep, np.float32(np.inf)).astype(np.float32), k3)
        with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
            jm = valid & ((dmx - dmn) > cfg.mi_jump_ratio * np.maximum(dep, 1e-6))
        jm |= valid & (cv2.erode(valid.astype(np.uint8), k3) == 0)
        dist = cv2.distanceTransform((~jm).astype(np.uint8), cv2.DIST_L2, 5)
        rad = cfg.mi_edge_clearance_px * 2**lev * rc.width / camera.width
        clear_ok = dist.ravel()[pix] >= rad
        log.debug("MI clearance: %.1f %% of the covered pixels at jumps, %d of %d points kept",
                  100 * jm.sum() / max(valid.sum(), 1), clear_ok.sum(), n_vis)
    # points near the image border may leave it within a round: keep them out
    if margin > 0:
        uvp = camera.project(scan.xyz[vis])
        inside = camera.in_image(np.nan_to_num(uvp, nan=-1e9), margin=margin)
    else:
        inside = np.ones(n_vis, bool)
    ew[~inside] = 0
    n_de = int((wd_vis > 0).sum())
    n_ie = int((wi_vis > 0).sum())
    # MI points: rank-normalized intensity, binned
    if inten is not None:
        iv_vals = inten[vis]
        if cfg.mi_highpass_px > 0:  # intensity minus its local mean (normalized convolution of the points)
            sig = cfg.mi_highpass_px * 2**lev * rc.width / camera.width
            img = (r.image if r.image.ndim == 2 else r.image.mean(axis=2)).astype(np.float32)
            val = img.ravel()[pix]  # the point's own (normalized) intensity: its splat shows it
            # the local mean is taken from the points splatted bilinearly at their own projections and
            # sampled there: the render image (nearest-depth splats) and the first pixel of a splat are
            # offset from the point by up to half a splat, which shifted the high-passed intensity and
            # biased the optimum by ~0.3 px on the grotto
            uv_r = np.nan_to_num(rc.project(scan.xyz[vis]), nan=-1.0)
            acc = _splat(uv_r, val, rc.width, rc.height)
            cnt = _splat(uv_r, np.ones(n_vis, np.float32), rc.width, rc.height)
            loc = _blur(acc, sig) / np.maximum(_blur(cnt, sig), 1e-6)
            loc_p = _sample(loc[:, :, None], uv_r)[:, 0]
            iv_vals = (val - loc_p).astype(np.float64)
        order = np.argsort(iv_vals, kind="stable")
        ranks = np.empty(n_vis)
        ranks[order] = (np.arange(n_vis) + 0.5) / n_vis
        a_bin = np.minimum((ranks * bins).astype(np.int64), bins - 1)
        if np.ptp(iv_vals) <= 0:
            a_bin[:] = -1
    else:
        a_bin = np.full(n_vis, -1, np.int64)
    cap = cfg.max_points if max_points is None else min(cfg.max_points, int(max_points))
    cap_e = cfg.max_edge_points if max_points is None else min(cfg.max_edge_points, int(max_points))
    # subsets by a fixed pseudo-random key per scan point: the same points stay selected from round to
    # round (as long as they are visible), so the objective does not change with each new sample
    key = (vis.astype(np.float64) * 0.6180339887498949 + cfg.seed * 0.1234567) % 1.0
    mi_all = np.flatnonzero((a_bin >= 0) & inside & clear_ok)
    if len(mi_all) > cap:
        mi_all = np.sort(mi_all[np.argpartition(key[mi_all], cap)[:cap]])
    edge_all = np.flatnonzero(ew > 0)
    if len(edge_all) > cap_e:
        ek = key[edge_all] / ew[edge_all]
        edge_all = np.sort(edge_all[np.argpartition(ek, cap_e)[:cap_e]])
    keep = np.union1d(mi_all, edge_all)
    remap = np.full(n_vis, -1, np.int64)
    remap[keep] = np.arange(len(keep))
    X = scan.xyz[vis[keep]] - offset
    zs = r.depth.ravel()[pix]
    kind = np.where(wd_vis >= wi_vis, 1, 2).astype(np.int8)
    kind[ew == 0] = 0
    if off_vis is not None:  # intensity edges stay at their points
        off_vis[wi_vis > wd_vis] = 0.0
    return _Points(X, a_bin[keep], ew[keep], kind[keep], remap[mi_all], remap[edge_all], float(np.median(zs)), n_vis,
                   n_de, n_ie, float(valid.sum()) * npx / float(rc.width * rc.height),
                   None if off_vis is None else off_vis[keep], camera.width)


# ============================================================================ objective
def _bspline_weights(fr: np.ndarray):
    """Cubic B-spline weights (N, 4) of bins i0−1 … i0+2 for fractional positions ``fr`` ∈ [0, 1), and d/dfr."""
    f2 = fr * fr
    f3 = f2 * fr
    g = 1.0 - fr
    w = np.stack([g * g * g / 6.0, (3 * f3 - 6 * f2 + 4) / 6.0, (-3 * f3 + 3 * f2 + 3 * fr + 1) / 6.0, f3 / 6.0],
                 axis=1)
    d = np.stack([-0.5 * g * g, 1.5 * f2 - 2 * fr, -1.5 * f2 + fr + 0.5, 0.5 * f2], axis=1)
    return w, d


def _mi(a_bin: np.ndarray, b: np.ndarray, bins: int, grad: bool, w: np.ndarray | None = None):
    """MI (nats) and NID of binned ``a`` and continuous ``b`` ∈ [0, 1] (cubic B-spline Parzen window on b).

    ``w`` (N,): per-point weights (1 by default). With ``grad`` also returns ``∂MI/∂b_p`` (N,) and
    ``∂MI/∂w_p`` (N,): ``MI = Σ_ab p_ab PMI_ab`` with ``p_ab = Σ_p w_p K_p(a, b) / Σ_p w_p``, so
    ``dMI = Σ_p [w_p Σ_ab dK_p PMI_ab + dw_p (pmi_p − MI)] / Σ w`` (``pmi_p = Σ_ab K_p PMI_ab``).
    """
    nb = bins
    t = np.clip(b, 0.0, 1.0) * (nb - 1)
    i0 = np.floor(t).astype(np.int64)
    fr = t - i0
    nbp = nb + 4  # padded photo axis: bin j ↔ column j + 2
    offs = np.arange(-1, 3)
    wts, dw = _bspline_weights(fr)  # (N, 4)
    flat = a_bin[:, None] * nbp + (i0[:, None] + offs[None, :] + 2)
    wsum = float(len(b)) if w is None else float(w.sum())
    if wsum <= 0:
        z = np.zeros(len(b))
        return 0.0, 1.0, (z, z) if grad else None
    kw = wts if w is None else wts * w[:, None]
    p = np.bincount(flat.ravel(), weights=kw.ravel(), minlength=bins * nbp).reshape(bins, nbp) / wsum
    pa = p.sum(axis=1)
    pb = p.sum(axis=0)
    nz = p > 0
    with np.errstate(divide="ignore", invalid="ignore"):
        lp = np.where(nz, np.log(np.where(nz, p, 1.0)), 0.0)
        lpb = np.log(np.where(pb > 0, pb, 1.0))
        lpa = np.log(np.where(pa > 0, pa, 1.0))
    h_ab = -float((p * lp).sum())
    h_a = -float((pa * lpa).sum())
    h_b = -float((pb * lpb).sum())
    mi = h_a + h_b - h_ab
    nid = 1.0 - mi / h_ab if h_ab > 0 else 1.0
    if not grad:
        return mi, nid, None
    PMI = np.where(nz, lp - lpb[None, :] - lpa[:, None], 0.0).reshape(-1)
    Lp = PMI[flat]  # (N, 4)
    db = (dw * Lp).sum(axis=1) * ((nb - 1) / wsum)
    if w is not None:
        db *= w
    db[(b < 0) | (b > 1)] = 0.0
    dwp = ((wts * Lp).sum(axis=1) - mi) / wsum
    return mi, nid, (db, dwp)


def _pmi(a_bin: np.ndarray, b: np.ndarray, bins: int) -> np.ndarray:
    """Pointwise mutual information of each point, ``Σ_ab K_p(a, b) PMI_ab`` (its MI contribution)."""
    nb = bins
    t = np.clip(b, 0.0, 1.0) * (nb - 1)
    i0 = np.floor(t).astype(np.int64)
    nbp = nb + 4
    wts, _ = _bspline_weights(t - i0)
    flat = a_bin[:, None] * nbp + (i0[:, None] + np.arange(-1, 3)[None, :] + 2)
    p = np.bincount(flat.ravel(), weights=wts.ravel(), minlength=bins * nbp).reshape(bins, nbp) / len(b)
    pa = p.sum(axis=1)
    pb = p.sum(axis=0)
    with np.errstate(divide="ignore", invalid="ignore"):
        L = np.where(p > 0, np.log(np.where(p > 0, p, 1.0)) - np.log(np.where(pa > 0, pa, 1.0))[:, None]
                     - np.log(np.where(pb > 0, pb, 1.0))[None, :], 0.0)
    return (wts * L.reshape(-1)[flat]).sum(axis=1)


def _border_weights(uv: np.ndarray, w: int, h: int, ramp: float):
    """Weights (N,) ramping from 0 at the image border to 1 at ``ramp`` px inside, and their ∂/∂(u, v) (N, 2)."""
    def ramp1(x, lo, hi):
        a = np.clip((x - lo) / ramp, 0.0, 1.0)
        b = np.clip((hi - x) / ramp, 0.0, 1.0)
        da = np.where((x > lo) & (x < lo + ramp), 1.0 / ramp, 0.0)
        db = np.where((x < hi) & (x > hi - ramp), -1.0 / ramp, 0.0)
        return a * b, da * b + a * db

    ru, dru = ramp1(uv[:, 0], 0.0, w - 1.0)
    rv, drv = ramp1(uv[:, 1], 0.0, h - 1.0)
    return ru * rv, np.stack([dru * rv, ru * drv], axis=1)


class _Objective:
    """S(x) and ∇S(x) for one level and one fixed point set."""

    evaluations = 0  # all evaluations in this process (refine_direct reports its own share)

    def __init__(self, pose: _Pose, pts: _Points, level: _Level, cam_level: Camera, cfg: DirectConfig,
                 weights=None):
        self.pose = pose
        self.pts = pts
        self.L = level
        self.cam = cam_level
        self.cfg = cfg
        self.bins = cfg.bins
        w_mi, w_edge = weights if weights is not None else (cfg.w_mi, cfg.w_edge)
        self.use_mi = "mi" in cfg.terms and len(pts.mi_idx) >= cfg.min_points and w_mi > 0
        self.a_mi = pts.a_bin[pts.mi_idx]
        self.use_edge = "edge" in cfg.terms and len(pts.edge_idx) >= max(10, cfg.min_points // 4) and w_edge > 0
        ew = pts.edge_w[pts.edge_idx]
        self.ew = ew / ew.sum() if len(ew) and ew.sum() > 0 else ew
        # the edge samples' offsets from their points, px of this level (None: at the points)
        self.e_off = None
        if pts.edge_off is not None and len(pts.edge_idx):
            self.e_off = pts.edge_off[pts.edge_idx] * (cam_level.width / max(pts.off_width, 1))
        self.n_eval = 0
        self.se = self._standard_errors() if cfg.normalize_terms else {"mi": cfg.mi_scale, "edge": 1.0}
        self.w_mi = w_mi / self.se["mi"] if self.use_mi else 0.0
        self.w_edge = w_edge / self.se["edge"] if self.use_edge else 0.0

    def _standard_errors(self) -> dict:
        """Sampling standard errors of the terms at x = 0 (the weights that make S a sum of z-values)."""
        uv, _ = self.pose.project(self.pts.X, np.zeros(self.pose.k), self.cam, False)
        vals = _sample(self.L.stack, uv)
        se = {"mi": 1.0, "edge": 1.0}
        if self.use_mi:
            mi_i = self.pts.mi_idx
            pmi = _pmi(self.pts.a_bin[mi_i], vals[mi_i, 0], self.bins)
            se["mi"] = max(float(np.std(pmi)) / math.sqrt(len(pmi)), 1e-6)
        if self.use_edge:
            e_uv = uv[self.pts.edge_idx] + (self.e_off if self.e_off is not None else 0.0)
            e = _sample(self.L.stack, e_uv)[:, 3]
            m = float((self.ew * e).sum())
            var = float((self.ew * (e - m) ** 2).sum())
            n_eff = 1.0 / max(float((self.ew**2).sum()), 1e-12)
            se["edge"] = max(math.sqrt(var / n_eff), 1e-6)
        return se

    def evaluate(self, x, grad: bool = True, per_point: bool = False):
        """(S, ∇S, terms, per-point gradient contributions (N, k) if ``per_point``).

        Points fade out over ``border_ramp_px`` at the image border (weights in the histogram and the edge
        mean), so points leaving the image change the objective continuously.
        """
        self.n_eval += 1
        _Objective.evaluations += 1
        x = np.asarray(x, dtype=np.float64)
        uv, J, vals, bw, dbw = self.points(x, grad)
        h, w = self.L.shape
        S = 0.0
        g = np.zeros(self.pose.k)
        terms: dict = {}
        contrib = np.zeros((len(uv), self.pose.k)) if per_point else None
        if self.use_mi and not per_point:  # one compiled pass: histogram, then the gradient added to g
            from ._mikernel import mi_term

            mi, nid = mi_term(self.a_mi, self.pts.mi_idx, vals, bw, dbw, J, self.bins, grad, self.w_mi, g)
            terms["mi"], terms["nid"] = mi, nid
            S += self.w_mi * mi
        elif self.use_mi:
            mi_i = self.pts.mi_idx
            mi, nid, d = _mi(self.a_mi, vals[mi_i, 0], self.bins, grad, bw[mi_i])
            terms["mi"], terms["nid"] = mi, nid
            S += self.w_mi * mi
            if grad:
                db, dwp = d
                gu = db * vals[mi_i, 1] + dwp * dbw[mi_i, 0]
                gv = db * vals[mi_i, 2] + dwp * dbw[mi_i, 1]
                c = self.w_mi * (gu[:, None] * J[mi_i, 0, :] + gv[:, None] * J[mi_i, 1, :])
                g += c.sum(axis=0)
                if per_point:
                    contrib[mi_i] += c
        if self.use_edge:
            e_i = self.pts.edge_idx
            if self.e_off is not None:  # depth edges are scored at their outlines (a fixed image offset)
                uv_e = uv[e_i] + self.e_off
                vals_e = _sample(self.L.stack, uv_e)
                bw_e, dbw_e = _border_weights(uv_e, w, h, self.cfg.border_ramp_px)
            else:
                vals_e, bw_e, dbw_e = vals[e_i], bw[e_i], dbw[e_i]
            v = self.ew * bw_e
            vs = float(v.sum())
            E = vals_e[:, 3]
            edge = float((v * E).sum() / vs) if vs > 0 else 0.0
            terms["edge"] = edge
            S += self.w_edge * edge
            if grad and vs > 0:
                gu = (v * vals_e[:, 4] + self.ew * dbw_e[:, 0] * (E - edge)) / vs
                gv = (v * vals_e[:, 5] + self.ew * dbw_e[:, 1] * (E - edge)) / vs
                c = self.w_edge * (gu[:, None] * J[e_i, 0, :] + gv[:, None] * J[e_i, 1, :])
                g += c.sum(axis=0)
                if per_point:
                    contrib[e_i] += c
        return S, (g if grad else None), terms, contrib

    def points(self, x, grad: bool):
        """(uv, ∂uv/∂x or None, samples of the level's stack, border fade, its ∂/∂uv) of all points at ``x``:
        ``_Pose.project``, ``_sample`` and ``_border_weights`` in one compiled pass."""
        from ._mikernel import points_eval

        pose = self.pose
        w_, R, C, ef = pose.unpack(np.asarray(x, dtype=np.float64))
        return points_eval(self.pts.X, R, C, self.cam, ef, _left_jacobian(w_) * pose.s_r, pose.s_t, pose.s_f, pose.k,
                           grad, self.L.stack, self.cfg.border_ramp_px)

    def fun(self, x):
        S, g, _, _ = self.evaluate(x)
        return -S, -g

    def value(self, x) -> tuple[float, dict]:
        S, _, terms, _ = self.evaluate(x, grad=False)
        return S, terms

    def displacement_px(self, x) -> float:
        """RMS image displacement (px of the level) of the points for parameters ``x``."""
        uv0, _ = self.pose.project(self.pts.X, np.zeros(self.pose.k), self.cam, False)
        uv1, _ = self.pose.project(self.pts.X, np.asarray(x, dtype=np.float64), self.cam, False)
        return float(np.sqrt(np.mean(((uv1 - uv0) ** 2).sum(axis=1))))


def _maximize(obj: _Objective, bound: float, max_iter: int, x0=None, free=None) -> np.ndarray:
    """Maximize S over the parameters (those in the slice ``free``; all by default) from ``x0``.

    The optimization runs in *whitened* coordinates ``y = G^½ (x − x0)`` (``G`` the displacement metric:
    ``|y|`` is the RMS image motion of the points in px), bounded by ±``bound`` per coordinate. Pose
    directions that move the image little (rotation against translation for distant points) are
    then as easy to move along as any other, and the bound limits the image motion of one call.
    """
    from scipy.optimize import minimize

    k = obj.pose.k
    x0 = np.zeros(k) if x0 is None else np.asarray(x0, dtype=np.float64)
    idx = np.arange(k) if free is None else np.arange(k)[free]
    G = _displacement_metric(obj)[np.ix_(idx, idx)]
    lam, V = np.linalg.eigh(0.5 * (G + G.T))
    lam = np.maximum(lam, 1e-9 * max(float(lam.max()), 1e-12))
    W = (V / np.sqrt(lam)) @ V.T  # G^-½

    def fun(y):
        x = x0.copy()
        x[idx] += W @ y
        f, g = obj.fun(x)
        return f, W.T @ g[idx]

    res = minimize(fun, np.zeros(len(idx)), jac=True, method="L-BFGS-B", bounds=[(-bound, bound)] * len(idx),
                   options={"maxiter": int(max_iter), "ftol": 1e-10, "gtol": 1e-7, "maxls": 30})
    x = x0.copy()
    x[idx] += W @ np.asarray(res.x, dtype=np.float64)
    return x


# ============================================================================ helpers
def perturb_camera(camera: Camera, rotation_deg: float, translation: float, rng) -> Camera:
    """``camera`` with its rotation turned by ``rotation_deg`` about a random axis and its centre moved by
    ``translation`` (metres) in a random direction (``rng`` a numpy Generator)."""
    ax = rng.standard_normal(3)
    ax /= np.linalg.norm(ax)
    d = rng.standard_normal(3)
    d /= np.linalg.norm(d)
    R = rotation_from_rvec(ax * math.radians(rotation_deg)) @ camera.R
    return camera.with_center(R, camera.center + d * translation)


def _check_inputs(photo, scan, camera):
    from .scan import Scan

    if not isinstance(scan, Scan):
        raise InputError(f"expected a Scan, got {type(scan).__name__}", field="scan")
    if not isinstance(camera, Camera):
        raise InputError(f"expected a Camera as the start pose, got {type(camera).__name__}", field="camera_init")
    if len(scan) == 0:
        raise RegistrationError("the scan has no points; nothing to refine against")
    if not isinstance(photo, PhotoPyramid):
        arr = np.asarray(photo)
        if arr.ndim < 2:
            raise InputError(f"photo must be an image array, got shape {arr.shape}", field="photo")
        h, w = arr.shape[:2]
    else:
        h, w = photo.full_shape
    if (w, h) != (camera.width, camera.height):
        raise InputError(f"photo is {w}×{h} px but the camera is {camera.width}×{camera.height}; pass the camera "
                         "of this photo (or scale it with Camera.scaled)", field="camera_init")


def _pose_change(a: Camera, b: Camera) -> tuple[float, float]:
    return a.pose_error(b)


def _robust_sd(v: np.ndarray) -> float:
    v = np.asarray(v, dtype=np.float64)
    v = v[np.isfinite(v)]
    if len(v) < 3:
        return math.nan
    return float(1.4826 * np.median(np.abs(v - np.median(v))))


# ============================================================================ main
def score_camera(photo, scan, camera: Camera, *, mesh=None, config: DirectConfig | None = None,
                 level: int = 0) -> dict:
    """The objective's terms for ``camera`` at pyramid ``level`` (visibility from a render at ``camera``).

    Returns ``{"score", "mi", "nid", "edge", "n_points", "n_edge_points"}``: for sweeps and diagnostics.
    """
    cfg = config or DirectConfig()
    _check_inputs(photo, scan, camera)
    pyr = photo if isinstance(photo, PhotoPyramid) else PhotoPyramid.for_config(photo, level + 1, cfg)
    from .render import prepare_scan

    offset = prepare_scan(scan).offset
    cam_l = pyr.level_camera(camera, level)
    pts = _select_points(scan, offset, camera, mesh, cfg, np.random.default_rng(cfg.seed), cfg.bins)
    if pts.n_visible == 0:
        return {"score": math.nan, "n_points": 0, "n_edge_points": 0}
    pose = _Pose(camera, offset, pts.z_med, cfg.refine_focal)
    obj = _Objective(pose, pts, pyr.levels[level], cam_l, cfg)
    S, terms = obj.value(np.zeros(pose.k))
    return {"score": S, **terms, "n_points": len(pts.mi_idx), "n_edge_points": len(pts.edge_idx)}


def refine_direct(photo, scan, camera_init: Camera, *, mesh=None, config: DirectConfig | None = None,
                  progress=None) -> DirectResult:
    """Refine ``camera_init`` (pose, optionally focal length) of ``photo`` against ``scan`` by MI + edges.

    ``photo``: the image (uint8/uint16/float, grey or BGR) or a :class:`PhotoPyramid` of it;
    ``camera_init``: the start camera (intrinsics of this photo). ``mesh``: the scan's mesh, for
    visibility and dense renders. ``progress(done, total, message)`` is called once per round.
    See the module docstring for the method and the meaning of the result.
    """
    t0 = time.perf_counter()
    n_eval0 = _Objective.evaluations
    cfg = config or DirectConfig()
    _check_inputs(photo, scan, camera_init)
    from .render import prepare_scan

    if isinstance(photo, PhotoPyramid):
        pyr = photo
    else:
        shape = np.asarray(photo).shape[:2]
        n_lev = cfg.levels if cfg.levels is not None else PhotoPyramid.n_levels_for(shape, cfg.coarse_size)
        pyr = PhotoPyramid.for_config(photo, max(1, int(n_lev)), cfg)
    n_lev = len(pyr.levels) if cfg.levels is None else min(int(cfg.levels), len(pyr.levels))
    finest = min(max(0, int(cfg.finest_level)), n_lev - 1)
    level_order = list(range(n_lev - 1, finest - 1, -1))
    offset = prepare_scan(scan).offset
    rng = np.random.default_rng(cfg.seed)
    cam = camera_init.copy()
    history: list[dict] = []
    total_rounds = len(level_order) * cfg.max_rounds
    done_rounds = 0
    max_trans = cfg.max_translation
    reason = ""
    ran_away = False
    if cfg.min_point_density > 0 and finest < n_lev - 1:
        # levels finer than the scan are not used: with a few px between the points the objective samples
        # photo detail the scan does not resolve (rough, aliased), and its curvature is not that of the verdict
        p0 = _select_points(scan, offset, cam, mesh, cfg, rng, cfg.bins, max_points=1)
        dens = p0.n_visible / max(p0.covered_px, 1.0)
        while finest < n_lev - 1 and dens * 4.0**finest < cfg.min_point_density:
            finest += 1
        level_order = list(range(n_lev - 1, finest - 1, -1))
        total_rounds = len(level_order) * cfg.max_rounds
        log.debug("%d visible points per 1000 px: finest level %d", int(1000 * dens), finest)
    if cfg.search_deg > 0:
        cam, info = _search_rotation(pyr, scan, offset, mesh, cam, level_order[0], cfg, rng)
        if info:
            history.append(info)
            if max_trans is None:
                max_trans = 0.25 * info["z_med"]
    for lev in level_order:
        cam_l = pyr.level_camera(cam, lev)
        for rnd in range(cfg.max_rounds):
            pts = _select_points(scan, offset, cam, mesh, cfg, rng, cfg.bins, margin=2 * cfg.max_step_px * 2**lev,
                                 max_points=_level_cap(pyr, lev, cfg), lev=lev)
            if max_trans is None and pts.n_visible:
                max_trans = 0.25 * pts.z_med
            if pts.n_visible < cfg.min_points:
                if not history:
                    raise RegistrationError(
                        f"photo {camera_init.name!r}: only {pts.n_visible} scan points are visible from the start "
                        f"pose (need {cfg.min_points}); check the start pose and that the scan covers the view")
                reason = f"only {pts.n_visible} scan points visible at level {lev}"
                break
            pose = _Pose(cam_l, offset, pts.z_med, cfg.refine_focal)
            obj = _Objective(pose, pts, pyr.levels[lev], cam_l, cfg, weights=_level_weights(lev, cfg, finest))
            if not (obj.use_mi or obj.use_edge):
                raise RegistrationError(
                    f"photo {camera_init.name!r}: the objective has no usable term (MI points "
                    f"{len(pts.mi_idx)}, edge points {len(pts.edge_idx)}); the scan needs intensity or "
                    "depth edges in view")
            S0, _ = obj.value(np.zeros(pose.k))
            free = slice(0, 3) if lev >= cfg.pose_levels and lev > finest else None
            x = _maximize(obj, cfg.max_step_px, cfg.max_iter, free=free)
            S1, terms = obj.value(x)
            if S1 < S0:  # the line search may end slightly worse: keep the start
                x = np.zeros(pose.k)
                S1 = S0
            disp = obj.displacement_px(x)
            new_full = pose.camera(x, full=cam)
            cam_l = pose.camera(x)
            cam = new_full
            done_rounds += 1
            rot, ctr = _pose_change(cam, camera_init)
            history.append({"level": lev, "round": rnd, "score_before": S0, "score": S1, "moved_px": disp,
                            "n_points": len(pts.mi_idx), "n_edge_points": len(pts.edge_idx),
                            "rotation_change_deg": rot, "center_change": ctr, **terms})
            log.debug("level %d round %d: S %.4f → %.4f, moved %.3f px, %d/%d points", lev, rnd, S0, S1, disp,
                      len(pts.mi_idx), len(pts.edge_idx))
            if progress is not None:
                progress(done_rounds, total_rounds, f"level {lev} round {rnd}: score {S1:.3f}")
            if rot > cfg.max_rotation_deg or (max_trans is not None and ctr > max_trans):
                ran_away = True
                reason = (f"ran away from the start: moved {rot:.2f}° and {ctr:.3f} m (bounds "
                          f"{cfg.max_rotation_deg:.1f}°, {max_trans:.3f} m)")
                break
            if disp < cfg.tol_px:
                break
        if ran_away or reason:
            break
    if progress is not None:
        progress(total_rounds, total_rounds, f"assessing (after {done_rounds} rounds of up to {total_rounds})")
    # the verdict is made at a fixed working resolution (sharpness and peak height are per pixel)
    assess_lev = finest
    while assess_lev + 1 < n_lev and pyr.levels[assess_lev].shape[1] > cfg.assess_max_width:
        assess_lev += 1
    res = _assess(pyr, scan, offset, mesh, camera_init, cam, assess_lev, cfg, rng)
    if res.score_start > res.score + 1e-6 * max(1.0, abs(res.score)):
        # the start scores higher, with the end's own point set: keep the start
        log.info("%s: the refinement ended lower than it started (score %.3f < %.3f at the end's points); "
                 "the start pose is kept", camera_init.name or "photo", res.score, res.score_start)
        reason = ((reason + "; ") if reason else "") + (
            f"the refinement ended lower than it started (score {res.score:.3f} < {res.score_start:.3f}): "
            "the result is the start pose")
        res = _assess(pyr, scan, offset, mesh, camera_init, camera_init.copy(), assess_lev, cfg, rng)
    res.history = history
    rot, ctr = _pose_change(res.camera, camera_init)
    res.rotation_change_deg, res.center_change = rot, ctr
    if reason:
        res.converged = False
        res.reason = reason + ("; " + res.reason if res.reason else "")
    res.time_s = time.perf_counter() - t0
    res.evaluations = _Objective.evaluations - n_eval0
    log.info("%s: %s (%.2f s)", camera_init.name or "photo", res.summary(), res.time_s)
    return res


def _level_weights(lev: int, cfg: DirectConfig, finest: int = 0) -> tuple[float, float]:
    """(w_mi, w_edge) at level ``lev``: the edge term only at the ``edge_levels`` finest levels and at the finest
    level used (unless alone)."""
    use_edge = lev < cfg.edge_levels or lev <= finest or "mi" not in cfg.terms or cfg.w_mi == 0
    return cfg.w_mi, (cfg.w_edge if use_edge else 0.0)


def _level_cap(pyr: PhotoPyramid, lev: int, cfg: DirectConfig) -> int:
    h, w = pyr.levels[lev].shape
    return max(cfg.min_level_points, int(cfg.points_per_pixel * h * w))


def _search_rotation(pyr: PhotoPyramid, scan, offset, mesh, cam: Camera, lev: int, cfg: DirectConfig, rng):
    """Exhaustive search over rotations (±``search_deg`` about the camera axes) at level ``lev``.

    The objective is evaluated on a grid of ``search_step_px`` (level px) with the point set of the
    start pose; the best few grid cells are refined locally and the best result is returned.
    """
    cam_l = pyr.level_camera(cam, lev)
    f = 0.5 * (cam_l.fx + cam_l.fy)
    R_px = math.radians(cfg.search_deg) * f
    pts = _select_points(scan, offset, cam, mesh, cfg, rng, cfg.bins,
                         margin=(R_px + 2 * cfg.max_step_px) * 2**lev, max_points=_level_cap(pyr, lev, cfg), lev=lev)
    if pts.n_visible < cfg.min_points:
        return cam, None
    pose = _Pose(cam_l, offset, pts.z_med, cfg.refine_focal)
    obj = _Objective(pose, pts, pyr.levels[lev], cam_l, cfg, weights=_level_weights(lev, cfg))
    if not (obj.use_mi or obj.use_edge):
        return cam, None
    step = cfg.search_step_px
    n = int(math.ceil(R_px / step))
    ax = np.arange(-n, n + 1) * step  # pitch / yaw in px units (1 unit = 1/f rad)
    # roll: the same step at the mean distance of the points from the principal point
    uv, _ = pose.project(pts.X, np.zeros(pose.k), cam_l, False)
    rad = float(np.sqrt(np.mean((uv[:, 0] - cam_l.cx) ** 2 + (uv[:, 1] - cam_l.cy) ** 2)))
    roll_step = step / max(rad, 1.0) * f  # in units of 1/f rad
    nr = int(math.ceil(R_px / roll_step))
    roll = np.arange(-nr, nr + 1) * roll_step
    S0, _ = obj.value(np.zeros(pose.k))
    # all cells in one compiled pass (the objective's value with the start's point set)
    from ._mikernel import search_scores

    cells = np.stack(np.meshgrid(ax, ax, roll, indexing="ij"), axis=-1).reshape(-1, 3)
    Rs = np.array([rotation_from_rvec(c * pose.s_r) for c in cells])
    mi_i, e_i = pts.mi_idx, pts.edge_idx
    scores = search_scores(
        Rs, cam_l, pyr.levels[lev].stack, ramp=cfg.border_ramp_px, bins=cfg.bins,
        Xc_mi=(pts.X[mi_i] - pose.C0) @ pose.R0.T if obj.use_mi else None,
        a_bin=pts.a_bin[mi_i] if obj.use_mi else None, w_mi=obj.w_mi,
        Xc_edge=(pts.X[e_i] - pose.C0) @ pose.R0.T if obj.use_edge else None,
        edge_w=obj.ew if obj.use_edge else None, edge_off=obj.e_off if obj.use_edge else None,
        w_edge=obj.w_edge).reshape(len(ax), len(ax), len(roll))
    _Objective.evaluations += len(cells)  # each cell is one evaluation of the objective's value
    # local maxima of the grid, best first
    from scipy.ndimage import maximum_filter

    peaks = np.argwhere(scores >= maximum_filter(scores, size=3, mode="nearest"))
    peaks = peaks[np.argsort(-scores[tuple(peaks.T)])][: cfg.search_candidates]
    best_x, best_S = np.zeros(pose.k), S0
    for i, j, q in peaks:
        x0 = np.zeros(pose.k)
        x0[:3] = (ax[i], ax[j], roll[q])
        x = _maximize(obj, 2 * step, cfg.max_iter, x0=x0, free=slice(0, 3))
        Sx = obj.value(x)[0]
        if Sx > best_S:
            best_x, best_S = x, Sx
    new = pose.camera(best_x, full=cam)
    info = {"level": lev, "round": "search", "score_before": S0, "score": best_S,
            "moved_px": obj.displacement_px(best_x), "grid": [len(ax), len(ax), len(roll)], "z_med": pts.z_med,
            "rotation_change_deg": new.pose_error(cam)[0], "center_change": new.pose_error(cam)[1]}
    log.debug("rotation search at level %d over %s cells: S %.4f → %.4f", lev, info["grid"], S0, best_S)
    return new, info


def _assess(pyr: PhotoPyramid, scan, offset, mesh, cam_start: Camera, cam: Camera, lev: int, cfg: DirectConfig,
            rng) -> DirectResult:
    """Score, curvature, uncertainty and agreement at the final pose (fixed point set at ``lev``)."""
    cam_l = pyr.level_camera(cam, lev)
    pts = _select_points(scan, offset, cam, mesh, cfg, rng, cfg.bins,
                         margin=(cfg.check_radius_px + cfg.max_step_px) * 2**lev, lev=lev)
    base = DirectResult(camera=cam, converged=False, score=math.nan, score_start=math.nan)
    if pts.n_visible < cfg.min_points:
        base.reason = f"only {pts.n_visible} scan points visible at the final pose"
        return base
    pose = _Pose(cam_l, offset, pts.z_med, cfg.refine_focal)
    obj = _Objective(pose, pts, pyr.levels[lev], cam_l, cfg)
    k = pose.k
    S, g, terms, contrib = obj.evaluate(np.zeros(k), per_point=True)
    base.score, base.terms = S, terms
    base.n_points, base.n_edge_points = len(pts.mi_idx), len(pts.edge_idx)
    # score at the start pose with the same point set (in this pose's parameters)
    xs = _params_of(pose, cam_start, offset)
    base.score_start, base.terms_start = obj.value(xs)
    # Hessian of S by central differences of the analytic gradient
    h = 0.5
    H = np.zeros((k, k))
    for i in range(k):
        e = np.zeros(k)
        e[i] = h
        _, gp, _, _ = obj.evaluate(e)
        _, gm, _, _ = obj.evaluate(-e)
        H[:, i] = (gp - gm) / (2 * h)
    H = -0.5 * (H + H.T)  # curvature of −S: positive definite at a maximum
    # background: random poses at check_radius_px (finest-level px ≈ level px · 2^lev)
    radius = cfg.check_radius_px
    dirs = rng.standard_normal((cfg.check_samples, k))
    far_S, far_terms = [], []
    for d in dirs:
        xd = d / max(obj.displacement_px(d), 1e-9) * radius  # exactly `radius` px RMS displacement
        s_, t_ = obj.value(xd)
        far_S.append(s_)
        far_terms.append(t_)
    far_S = np.array(far_S)
    noise = _robust_sd(far_S)
    med = float(np.median(far_S))
    peak_z = (S - med) / noise if noise > 0 else math.nan
    term_z = {}
    for name in ("mi", "edge"):
        if name in terms:
            v = np.array([t[name] for t in far_terms])
            sd = _robust_sd(v)
            term_z[name] = (terms[name] - float(np.median(v))) / sd if sd > 0 else math.nan
    # curvature in pixels: Hessian in px² units via the displacement metric of the parameters
    Jpx = _displacement_metric(obj)  # G: RMS px² displacement = xᵀ G x
    evals = _gen_eigvals(H, Jpx)
    lam_min = float(evals.min()) if len(evals) else math.nan
    sharp = 0.5 * lam_min / noise if noise > 0 and math.isfinite(lam_min) else math.nan
    # sandwich covariance, inflated by the number of points per blur footprint
    std_ang = np.full(3, np.nan)
    std_c = np.full(3, np.nan)
    std_f = math.nan
    try:
        if not (np.all(np.isfinite(evals)) and lam_min > 0):  # not at a maximum: no Gaussian uncertainty
            raise np.linalg.LinAlgError
        Hi = np.linalg.inv(H)
        B = contrib.T @ contrib
        h_, w_ = pyr.levels[lev].shape
        footprint = math.pi * (2.0 * pyr.levels[lev].blur) ** 2
        kappa = max(1.0, len(pts.X) * footprint / float(h_ * w_))
        cov = Hi @ B @ Hi * kappa
        sd = np.sqrt(np.clip(np.diag(cov), 0, None))
        std_ang = np.degrees(sd[:3] * pose.s_r)
        covC = cov[3:6, 3:6] * pose.s_t**2
        std_c = np.sqrt(np.clip(np.diag(covC), 0, None))
        if k == 7:
            std_f = float(sd[6] * pose.s_f * cam.fx)
    except np.linalg.LinAlgError:
        pass
    base.std_angles_deg, base.std_center, base.std_focal_px = std_ang, std_c, std_f
    # agreement of the two terms: optimize each alone from here
    agree = math.nan
    sig_terms = [t for t in ("mi", "edge") if t in term_z and term_z[t] >= cfg.min_peak_z]
    if obj.use_mi and obj.use_edge and len(sig_terms) == 2:
        ob_mi = _Objective(pose, pts, pyr.levels[lev], cam_l, cfg, weights=(1.0, 0.0))
        ob_e = _Objective(pose, pts, pyr.levels[lev], cam_l, cfg, weights=(0.0, 1.0))
        x_mi = _maximize(ob_mi, cfg.max_step_px, cfg.max_iter)
        x_e = _maximize(ob_e, cfg.max_step_px, cfg.max_iter)
        agree = obj.displacement_px(x_mi - x_e) * (2.0**lev)
    base.sharpness, base.peak_z, base.agreement_px = sharp, peak_z, agree
    base.trust = {"peak_z": peak_z, "term_peak_z": term_z, "noise": noise, "background_median": med,
                  "curvature_eigenvalues_px": evals.tolist(), "sharpness": sharp, "agreement_px": agree,
                  "significant_terms": sig_terms, "gradient_norm": float(np.linalg.norm(g)), "level": lev}
    # verdict
    reasons = []
    if not (np.all(np.isfinite(evals)) and lam_min > 0):
        reasons.append("objective is flat or not at a maximum (curvature ≤ 0 along some direction)")
    elif not sharp >= cfg.min_sharpness:
        reasons.append(f"objective is too flat: sharpness {sharp:.2f} < {cfg.min_sharpness}")
    if not peak_z >= cfg.min_peak_z:
        reasons.append(f"score peak is not significant: {peak_z:.1f}σ above poses {radius:g} px away "
                       f"(need {cfg.min_peak_z:g})")
    if math.isfinite(agree) and agree > cfg.max_disagreement_px:
        reasons.append(f"MI and edge terms disagree by {agree:.2f} px (> {cfg.max_disagreement_px:g})")
    base.converged = not reasons
    base.reason = "; ".join(reasons)
    return base


def _params_of(pose: _Pose, cam: Camera, offset) -> np.ndarray:
    """Parameters x of ``pose`` that give ``cam``'s pose (and focal ratio)."""
    from .camera import rvec_from_rotation

    w = rvec_from_rotation(cam.R @ pose.R0.T)
    x = np.zeros(pose.k)
    x[:3] = w / pose.s_r
    x[3:6] = (cam.center - offset - pose.C0) / pose.s_t
    if pose.k == 7:
        x[6] = math.log(cam.fx / pose.cam.fx) / pose.s_f
    return x


def _displacement_metric(obj: _Objective) -> np.ndarray:
    """G (k×k): mean squared point displacement (px²) ≈ xᵀ G x for small parameter changes x."""
    uv, J = obj.pose.project(obj.pts.X, np.zeros(obj.pose.k), obj.cam, True)
    Jf = J.reshape(-1, obj.pose.k)
    return Jf.T @ Jf / len(uv)


def _gen_eigvals(H: np.ndarray, G: np.ndarray) -> np.ndarray:
    """Eigenvalues of H relative to the metric G (curvature per px² of RMS displacement)."""
    from scipy.linalg import eigh

    try:
        return np.asarray(eigh(H, G, eigvals_only=True), dtype=np.float64)
    except (np.linalg.LinAlgError, ValueError):
        return np.full(H.shape[0], np.nan)


def draw_overlay(photo, scan, camera: Camera, *, mesh=None, config: DirectConfig | None = None,
                 max_width: int = 2400) -> np.ndarray:
    """The photo (grey, BGR uint8) with the scan's edge points drawn at their projections by ``camera``.

    Depth discontinuities are red, render-intensity edges yellow (brightness ∝ weight): aligned
    outlines lie on the photo's edges. For before/after overlays in reports.
    """
    from .match import to_gray
    from .render import prepare_scan

    cfg = config or DirectConfig()
    g = to_gray(photo)
    img = cv2.cvtColor((g.astype(np.float32) * 0.7).astype(np.uint8), cv2.COLOR_GRAY2BGR)
    offset = prepare_scan(scan).offset
    pts = _select_points(scan, offset, camera, mesh, cfg, np.random.default_rng(cfg.seed), cfg.bins)
    if len(pts.X):
        uv = camera.project(pts.X + offset)
        if pts.edge_off is not None:  # depth edges where they are scored: at their outlines
            uv = uv + pts.edge_off
        e = pts.edge_idx
        ok = np.isfinite(uv[e]).all(axis=1)
        e = e[ok]
        col = np.zeros((len(e), 3))
        w = pts.edge_w[e]
        depth_like = pts.edge_kind[e] == 1
        col[depth_like] = (0, 0, 255)
        col[~depth_like] = (0, 230, 255)
        col *= (0.4 + 0.6 * np.clip(w / max(float(w.max()), 1e-9), 0, 1))[:, None]
        ij = np.round(uv[e]).astype(np.int64)
        h, wd = img.shape[:2]
        inside = (ij[:, 0] >= 0) & (ij[:, 0] < wd) & (ij[:, 1] >= 0) & (ij[:, 1] < h)
        for dy in (0, 1):
            for dx in (0, 1):
                yy = np.clip(ij[inside, 1] + dy, 0, h - 1)
                xx = np.clip(ij[inside, 0] + dx, 0, wd - 1)
                img[yy, xx] = col[inside].astype(np.uint8)
    if img.shape[1] > max_width:
        f = max_width / img.shape[1]
        img = cv2.resize(img, (max_width, max(1, round(img.shape[0] * f))), interpolation=cv2.INTER_AREA)
    return img

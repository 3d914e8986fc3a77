"""Absolute orientation of one photo from 2D–3D correspondences (space resection).

The steps, as in the seed method ("the DLT algorithm is adopted to get the parameters of the
image", "RANSAC … to calculate the camera parameters", then "a non-linear least square
optimization"), plus what it left out (lens distortion, planar scenes, uncertainty):

1. **Planarity test.** The singular values ``s1 ≥ s2 ≥ s3`` of the centred 3D points give the
   relative thickness ``s3 / s1``. Below ``ResectionConfig.planar_ratio`` the set counts as
   planar: the 11-parameter DLT is degenerate there (a plane's image fixes only a homography).
2. **Initial camera.**
   * ``dlt`` — unknown intrinsics, non-planar points: LO-RANSAC over the Hartley-normalized
     6-point DLT (hypotheses batched in numpy, MSAC scoring, cheirality), local optimization by a
     linear re-fit on the consensus set; ``P`` is decomposed into ``K [R | t]`` by RQ.
   * ``usac`` — known (approximate) intrinsics, the default there: OpenCV ``solvePnPRansac``
     with USAC MAGSAC++ (minimal P3P samples, σ-consensus local optimization), distortion applied.
   * ``p3p`` — known intrinsics: pycolmap's LO-RANSAC P3P (``estimate_and_refine_absolute_pose``),
     distortion by COLMAP's OPENCV model. Measured on the benchmark: as accurate as ``usac`` after
     our refinement, about 2× slower overall.
   * ``planar`` — taken automatically for planar sets: a LO-RANSAC homography from plane
     coordinates to pixels, focal length from the homography (Zhang's two constraints, principal
     point at the image centre, square pixels) when it is not given, then IPPE, which returns
     *both* plane-normal solutions. Each is refined with the full 3D points and the one with the
     lower reprojection error among those that keep the points in front of the camera is kept;
     both are listed in ``report["planar"]`` and a near-tie is logged and flagged
     (``report["planar"]["ambiguous"]``) — no silent flip.
3. **Non-linear refinement** (:func:`refine_camera`): ``scipy.optimize.least_squares`` (TRF,
   ``x_scale='jac'``, robust ``soft_l1`` loss) over the pose (rotation increment in the camera
   frame and the camera centre), focal length, optionally the principal point, and the
   distortion terms named in ``refine_dist`` (OpenCV k1 k2 p1 p2 k3). It alternates with
   re-classification of the inliers on the full model (distortion included), so points at the
   image border that the linear model could not fit come back in.
4. **Uncertainty.** The Gauss–Newton covariance ``σ² (JᵀJ)⁻¹`` on the inliers gives standard
   deviations of the camera centre (world axes, metres), the three rotation angles (about the
   camera's x, y, z axes, degrees) and the focal length (pixels). When the focal length is unknown
   and the data do not determine it (a plane seen head-on, or turned about an image axis), the
   result is refused with a :class:`RegistrationError`; with a given focal length it is then held
   fixed instead.

:func:`locate_photo` wraps this in the render → match → resect loop against a scan.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from dataclasses import dataclass, field

import numpy as np

from .camera import Camera, rotation_from_rvec
from .config import bounded, check_bounds
from .errors import InputError, RegistrationError

log = logging.getLogger(__name__)

__all__ = [
    "ResectionConfig",
    "Resection",
    "LocateConfig",
    "edge_distance",
    "clear_of_depth_edges",
    "dlt",
    "planarity",
    "resect",
    "refine_camera",
    "reprojection_errors",
    "manual_point_residuals",
    "overlay_image",
    "locate_photo",
    "read_control_points",
]

_DIST_NAMES = ("k1", "k2", "p1", "p2", "k3")
_METHODS = ("auto", "dlt", "p3p", "usac", "planar")


@dataclass
class ResectionConfig:
    """Settings of :func:`resect` (defaults chosen by ``tools/bench_resection.py``)."""

    method: str = "auto"  # auto | dlt | p3p | usac | planar ; auto: planar → planar, intrinsics → usac, else dlt
    threshold_px: float = 4.0  # inlier threshold on the reprojection error of the full model (pixels)
    max_iters: int = 5000  # RANSAC hypotheses at most
    min_iters: int = 50
    confidence: float = 0.9999
    refine_focal: bool = True
    refine_pp: bool = False
    refine_aspect: bool = False  # fy/fx free (otherwise kept: 1 for estimated intrinsics, as given otherwise)
    refine_dist: tuple[str, ...] = ("k1", "k2")
    loss: str = "soft_l1"  # scipy least_squares loss (soft_l1 works; huber / cauchy stall there)
    f_scale: float | None = None  # robust loss scale in pixels; None: threshold_px / 2
    linear_threshold_factor: float = 2.0  # the distortion-free RANSAC models use threshold × this
    min_points: int = 6
    min_inliers: int = 12  # consensus needed (for fewer points: at least min_points and half of them)
    planar_ratio: float = 0.02  # s3/s1 of the centred 3D points below which the set is planar
    max_focal_rel_std: float = 0.02  # an estimated focal length less certain than this is refused
    lo_rounds: int = 6  # refine ↔ re-classify rounds
    min_points_per_dist_param: int = 15  # distortion terms are estimated only with this many inliers each
    seed: int = 0

    def __post_init__(self):
        if self.method not in _METHODS:
            raise InputError(f"unknown resection method {self.method!r}; valid: {', '.join(_METHODS)}",
                             field="method")
        bad = [d for d in self.refine_dist if d not in _DIST_NAMES]
        if bad:
            raise InputError(f"unknown distortion terms {bad}; valid: {', '.join(_DIST_NAMES)}", field="refine_dist")
        self.refine_dist = tuple(self.refine_dist)
        if not self.threshold_px > 0:
            raise InputError(f"threshold_px must be positive, got {self.threshold_px}", field="threshold_px")
        if self.min_points < 6:
            raise InputError("min_points must be at least 6 (the DLT needs 6 points)", field="min_points")


@dataclass
class Resection:
    """The oriented camera and how well the correspondences support it.

    ``residuals`` (N,) are reprojection errors in pixels of *all* input correspondences under the
    final camera (NaN where a point falls behind it); ``inliers`` marks those below the threshold.
    ``std_center`` (world axes, metres), ``std_angles_deg`` (rotations about the camera's x, y, z
    axes) and ``std_focal_px`` come from the covariance of the final refinement (NaN when the
    focal length was held fixed). ``report`` holds the diagnostics (inlier ratio, RMSE, median, a
    residual histogram, the refined parameters and their standard deviations, the planar branch's
    candidates, the refinement rounds); ``points2d``/``points3d`` are the input correspondences.
    """

    camera: Camera
    inliers: np.ndarray
    rmse_px: float
    residuals: np.ndarray
    n_inliers: int
    planar: bool
    method: str
    std_center: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    std_angles_deg: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    std_focal_px: float = math.nan
    #: σ of the centre / angles with the principal point held fixed counted as uncertain (NaN where it was refined)
    std_center_pp: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    std_angles_pp_deg: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    report: dict = field(default_factory=dict)
    points2d: np.ndarray | None = None  # the correspondences the camera was estimated from (N, 2) ...
    points3d: np.ndarray | None = None  # ... and (N, 3)

    def summary(self) -> str:
        c = self.camera
        return (f"{self.method}{' (planar)' if self.planar else ''}: {self.n_inliers}/{len(self.inliers)} inliers, "
                f"RMSE {self.rmse_px:.3f} px, f {c.fx:.1f} px, k1 {c.dist[0]:+.4f}, "
                f"σC {np.linalg.norm(self.std_center) * 1000:.1f} mm, σangles {np.max(self.std_angles_deg):.4f}°"
                + self._pp_note())

    def _pp_note(self) -> str:
        """Where the principal point was held fixed and that matters: the σ with it uncertain."""
        a, c = np.max(self.std_angles_pp_deg), np.linalg.norm(self.std_center_pp)
        a0, c0 = np.max(self.std_angles_deg), np.linalg.norm(self.std_center)
        if not (np.isfinite(a) and np.isfinite(c)) or (a <= 1.5 * a0 and c <= 1.5 * c0):
            return ""
        sp = self.report.get("pp_prior_px", math.nan)
        return (f" (principal point held fixed; unknown to ±{sp:.0f} px it gives σC {c * 1000:.1f} mm, σangles "
                f"{a:.4f}°: refine_pp / --refine-pp estimates it)")


# =============================================================================== utilities
def _check_points(pts2d, pts3d) -> tuple[np.ndarray, np.ndarray]:
    uv = np.asarray(pts2d, dtype=np.float64)
    X = np.asarray(pts3d, dtype=np.float64)
    if uv.ndim != 2 or uv.shape[1] != 2:
        raise InputError(f"pts2d must be (N, 2), got shape {uv.shape}", field="pts2d")
    if X.ndim != 2 or X.shape[1] != 3:
        raise InputError(f"pts3d must be (N, 3), got shape {X.shape}", field="pts3d")
    if len(uv) != len(X):
        raise InputError(f"{len(uv)} image points but {len(X)} 3D points", field="pts2d/pts3d")
    if not (np.isfinite(uv).all() and np.isfinite(X).all()):
        raise InputError("correspondences contain NaN or infinite coordinates", field="pts2d/pts3d")
    return uv, X


def planarity(pts3d) -> dict:
    """Shape of a 3D point set: ``ratio = s3/s1`` of the centred points, the plane and its axes.

    Returns ``{"ratio", "singular_values", "centroid", "axes"}``; ``axes`` is a rotation whose rows are
    the two in-plane directions and the normal (``axes[2] = axes[0] × axes[1]``).
    """
    X = np.asarray(pts3d, dtype=np.float64).reshape(-1, 3)
    c = X.mean(axis=0)
    _, s, Vt = np.linalg.svd(X - c, full_matrices=False)
    s = s / math.sqrt(max(len(X), 1))
    axes = Vt.copy()
    if axes.shape[0] < 3:  # fewer than 3 points
        axes = np.eye(3)
        s = np.concatenate([s, np.zeros(3 - len(s))])
    axes[2] = np.cross(axes[0], axes[1])
    ratio = float(s[2] / s[0]) if s[0] > 0 else 0.0
    return {"ratio": ratio, "singular_values": s, "centroid": c, "axes": axes}


def reprojection_errors(camera: Camera, pts2d, pts3d) -> np.ndarray:
    """Per-point reprojection error in pixels (NaN behind the camera)."""
    uv = camera.project(pts3d)
    return np.linalg.norm(uv - np.asarray(pts2d, dtype=np.float64), axis=1)


def manual_point_residuals(camera: Camera, uv, xyz, labels, threshold_px: float):
    """Each manual control point's reprojection error under ``camera`` and whether it agrees with the pose
    (finite and at most ``threshold_px``, :attr:`LocateConfig.control_threshold_px` in ``register`` and
    ``locate``): ``(errors, ok, rejected)``, ``rejected`` as ``"LABEL (E px)"`` for each point that does not."""
    e = reprojection_errors(camera, uv, xyz)
    ok = np.isfinite(e) & (e <= threshold_px)
    rejected = [f"{labels[k]} ({e[k]:.1f} px)" for k in np.flatnonzero(~ok)]
    return e, ok, rejected


def _hartley2d(uv):
    c = uv.mean(axis=0)
    d = np.linalg.norm(uv - c, axis=1).mean()
    s = math.sqrt(2) / d if d > 0 else 1.0
    T = np.array([[s, 0, -s * c[0]], [0, s, -s * c[1]], [0, 0, 1.0]])
    return T, (uv - c) * s, s


def _hartley3d(X):
    c = X.mean(axis=0)
    d = np.linalg.norm(X - c, axis=1).mean()
    s = math.sqrt(3) / d if d > 0 else 1.0
    T = np.eye(4)
    T[:3, :3] *= s
    T[:3, 3] = -s * c
    return T, (X - c) * s


def _dlt_rows(xn, Xn):
    """DLT design matrices for (..., n, 2) image and (..., n, 3) world points → (..., 2n, 12)."""
    one = np.ones(Xn.shape[:-1] + (1,))
    Xh = np.concatenate([Xn, one], axis=-1)  # (..., n, 4)
    z = np.zeros_like(Xh)
    x = xn[..., 0:1]
    y = xn[..., 1:2]
    r1 = np.concatenate([Xh, z, -x * Xh], axis=-1)
    r2 = np.concatenate([z, Xh, -y * Xh], axis=-1)
    A = np.stack([r1, r2], axis=-2)  # (..., n, 2, 12)
    return A.reshape(A.shape[:-3] + (-1, 12))


def _dlt_solve(xn, Xn) -> np.ndarray:
    """Normalized-coordinate P (..., 3, 4) from the smallest right singular vector."""
    A = _dlt_rows(xn, Xn)
    if A.ndim == 2 and A.shape[0] > 12:
        A = np.linalg.qr(A, mode="r")  # same null space, smaller SVD
    _, _, Vt = np.linalg.svd(A)
    return Vt[..., -1, :].reshape(A.shape[:-2] + (3, 4))


def _camera_from_P(P, width, height, *, square=True, centre_pp=False) -> tuple[Camera, dict]:
    """Decompose P into a Camera; report the raw K (skew, aspect) for plausibility checks."""
    from .camera import rq

    M = P[:, :3]
    if np.linalg.det(M) < 0:
        P = -P
        M = -M
    K, R = rq(M)  # P = λ K [R | t] with λ = K[2, 2] before normalization
    lam = K[2, 2]
    K = K / lam
    t = np.linalg.solve(K, P[:, 3] / lam)
    fx, fy, skew = K[0, 0], K[1, 1], K[0, 1]
    info = {"fx": float(fx), "fy": float(fy), "skew": float(skew), "cx": float(K[0, 2]), "cy": float(K[1, 2])}
    if square:
        f = math.sqrt(abs(fx * fy))
        fx = fy = f
    cx, cy = (K[0, 2], K[1, 2]) if not centre_pp else ((width - 1) / 2, (height - 1) / 2)
    cam = Camera(width, height, abs(fx), abs(fy), cx, cy, np.zeros(5), R, t)
    return cam, info


def dlt(pts2d, pts3d, image_size=None) -> tuple[np.ndarray, Camera]:
    """Normalized DLT (Hartley): the 3×4 projection ``P`` (pixel units, ‖P‖ = 1) and its decomposition.

    Needs at least 6 points not all on one plane. ``image_size`` (w, h) goes into the Camera;
    without it the size is guessed from the principal point. Skew is dropped and ``fx, fy`` kept
    as estimated.
    """
    uv, X = _check_points(pts2d, pts3d)
    if len(uv) < 6:
        raise RegistrationError(f"the DLT needs at least 6 correspondences, got {len(uv)}; add control points")
    pl = planarity(X)
    if pl["ratio"] < 1e-9:
        raise RegistrationError(f"the {len(X)} points are coplanar (thickness/extent {pl['ratio']:.1e}): the DLT is "
                                "degenerate; use resect(), which switches to the planar solver")
    T2, xn, _ = _hartley2d(uv)
    T3, Xn = _hartley3d(X)
    Pn = _dlt_solve(xn, Xn)
    P = np.linalg.solve(T2, Pn) @ T3
    P /= np.linalg.norm(P)
    if image_size is None:
        Pd = P if np.linalg.det(P[:, :3]) > 0 else -P
        from .camera import rq

        K, _ = rq(Pd[:, :3])
        K /= K[2, 2]
        image_size = (max(1, round(2 * K[0, 2] + 1)), max(1, round(2 * K[1, 2] + 1)))
    cam, _ = _camera_from_P(P, int(image_size[0]), int(image_size[1]), square=False)
    return P, cam


# =============================================================================== LO-RANSAC
def _lo_ransac(N, k, solve, score, cfg: ResectionConfig, rng, n_sub=256, n_full=4):
    """Generic batched LO-RANSAC (MSAC scoring).

    ``solve(idx)`` maps a (B, k) index batch (or a boolean mask, for the local re-fit) to models
    (B, ...); ``score(models, sel)`` returns (MSAC costs (B,), inlier masks (B, n)) on the points
    ``sel``. Every hypothesis is scored on a fixed random subset first, the best ``n_full`` of each
    batch on all points; a new best is improved by linear re-fits on its consensus set.
    Returns (model, inlier mask, hypotheses tried).
    """
    sub = rng.choice(N, size=n_sub, replace=False) if N > n_sub else slice(None)
    best_cost, best_inl, best_M = np.inf, None, None
    n_needed, tried, batch = cfg.max_iters, 0, 128
    log_fail = math.log(max(1e-12, 1 - cfg.confidence))
    while tried < max(cfg.min_iters, min(n_needed, cfg.max_iters)):
        idx = rng.integers(0, N, size=(batch, k))
        srt = np.sort(idx, axis=1)
        idx = idx[(np.diff(srt, axis=1) > 0).all(axis=1)]
        tried += batch
        if not len(idx):
            continue
        M = solve(idx)
        if not isinstance(sub, slice):
            c_sub, _ = score(M, sub)
            M = M[np.argsort(c_sub)[:n_full]]
        cost, inl = score(M, slice(None))
        b = int(np.argmin(cost))
        if cost[b] < best_cost:
            M_b, inl_b, cost_b = M[b], inl[b], cost[b]
            for _ in range(4):  # local optimization: linear re-fit on the consensus set
                if inl_b.sum() < k:
                    break
                M_lo = solve(inl_b)[None]
                c_lo, i_lo = score(M_lo, slice(None))
                if not c_lo[0] < cost_b:
                    break
                M_b, inl_b, cost_b = M_lo[0], i_lo[0], c_lo[0]
            best_cost, best_inl, best_M = cost_b, inl_b, M_b
            eps = best_inl.sum() / N
            denom = math.log1p(-(eps ** k)) if eps < 1 else -math.inf
            n_needed = int(math.ceil(log_fail / denom)) if denom < 0 else cfg.min_iters
    if best_M is None:
        return None, np.zeros(N, bool), tried
    return best_M, best_inl, tried


def _ransac_dlt(uv, X, thr, cfg: ResectionConfig, rng) -> tuple[np.ndarray, np.ndarray, int]:
    """LO-RANSAC over the 6-point DLT, with cheirality. Returns (P in pixels, inlier mask, hypotheses)."""
    N = len(uv)
    T2, xn, s2 = _hartley2d(uv)
    T3, Xn = _hartley3d(X)
    Xh = np.hstack([Xn, np.ones((N, 1))])
    thr_n2 = (thr * s2) ** 2

    def solve(idx):
        if idx.dtype == bool:
            return _dlt_solve(xn[idx], Xn[idx])
        return _dlt_solve(xn[idx], Xn[idx])

    def score(P, sel):
        pr = np.einsum("bij,nj->bin", P, Xh[sel])
        w = pr[:, 2]
        sign = np.sign(np.linalg.det(P[:, :, :3]))[:, None]
        with np.errstate(divide="ignore", invalid="ignore"):
            e2 = (pr[:, 0] / w - xn[sel, 0]) ** 2 + (pr[:, 1] / w - xn[sel, 1]) ** 2
        e2 = np.where((w * sign > 0) & np.isfinite(e2), e2, np.inf)
        return np.minimum(e2, thr_n2).sum(axis=1), e2 < thr_n2

    Pn, inl, tried = _lo_ransac(N, 6, solve, score, cfg, rng)
    if Pn is None:
        return None, inl, tried
    P = np.linalg.solve(T2, Pn) @ T3
    return P / np.linalg.norm(P), inl, tried


def _homography_solve(xa, xb) -> np.ndarray:
    """DLT homographies (..., 3, 3) mapping xa (..., n, 2) to xb (..., n, 2)."""
    one = np.ones(xa.shape[:-1] + (1,))
    ah = np.concatenate([xa, one], axis=-1)
    z = np.zeros_like(ah)
    r1 = np.concatenate([ah, z, -xb[..., 0:1] * ah], axis=-1)
    r2 = np.concatenate([z, ah, -xb[..., 1:2] * ah], axis=-1)
    A = np.stack([r1, r2], axis=-2).reshape(xa.shape[:-2] + (-1, 9))
    if A.ndim == 2 and A.shape[0] > 9:
        A = np.linalg.qr(A, mode="r")
    if A.shape[-2] < 9:  # minimal 4-point samples: pad to a square system
        A = np.concatenate([A, np.zeros(A.shape[:-2] + (9 - A.shape[-2], 9))], axis=-2)
    _, _, Vt = np.linalg.svd(A)
    return Vt[..., -1, :].reshape(A.shape[:-2] + (3, 3))


def _ransac_homography(q, uv, thr, cfg: ResectionConfig, rng) -> tuple[np.ndarray | None, np.ndarray, int]:
    """LO-RANSAC homography from plane coordinates ``q`` to pixels (forward transfer error)."""
    N = len(q)
    Ta, qa, _ = _hartley2d(q)
    Tb, xb, sb = _hartley2d(uv)
    thr_n2 = (thr * sb) ** 2
    qh = np.hstack([qa, np.ones((N, 1))])

    def solve(idx):
        return _homography_solve(qa[idx], xb[idx])

    def score(H, sel):
        pr = np.einsum("bij,nj->bin", H, qh[sel])
        w = pr[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            e2 = (pr[:, 0] / w - xb[sel, 0]) ** 2 + (pr[:, 1] / w - xb[sel, 1]) ** 2
        e2 = np.where(np.isfinite(e2), e2, np.inf)
        return np.minimum(e2, thr_n2).sum(axis=1), e2 < thr_n2

    Hn, inl, tried = _lo_ransac(N, 4, solve, score, cfg, rng)
    if Hn is None:
        return None, inl, tried
    H = np.linalg.solve(Tb, Hn) @ Ta
    return H / H[2, 2] if abs(H[2, 2]) > 1e-300 else H, inl, tried


# =============================================================================== calibrated solvers
def _pycolmap_camera(camera: Camera):
    from ._colmap import pycolmap

    k1, k2, p1, p2, k3 = camera.dist
    cx, cy = camera.cx + 0.5, camera.cy + 0.5  # COLMAP pixel centres are at +0.5
    if k3 != 0:
        return pycolmap.Camera(model="FULL_OPENCV", width=camera.width, height=camera.height,
                               params=[camera.fx, camera.fy, cx, cy, k1, k2, p1, p2, k3, 0, 0, 0])
    return pycolmap.Camera(model="OPENCV", width=camera.width, height=camera.height,
                           params=[camera.fx, camera.fy, cx, cy, k1, k2, p1, p2])


def _solve_p3p(uv, X, camera: Camera, thr, cfg: ResectionConfig, seed: int):
    from ._colmap import pycolmap

    eo = pycolmap.AbsolutePoseEstimationOptions()
    eo.ransac.max_error = float(thr)
    eo.ransac.confidence = cfg.confidence
    eo.ransac.max_num_trials = int(cfg.max_iters)
    eo.ransac.min_num_trials = int(cfg.min_iters)
    eo.ransac.min_inlier_ratio = 0.01
    eo.ransac.random_seed = int(seed)
    eo.ransac.num_threads = 1
    ro = pycolmap.AbsolutePoseRefinementOptions()
    ro.refine_focal_length = False
    ro.refine_extra_params = False
    ro.print_summary = False
    res = pycolmap.estimate_and_refine_absolute_pose(uv + 0.5, X, _pycolmap_camera(camera), eo, ro)
    if res is None:
        return None, np.zeros(len(uv), bool)
    T = res["cam_from_world"]
    cam = camera.with_pose(T.rotation.matrix(), np.asarray(T.translation))
    return cam, np.asarray(res["inlier_mask"], dtype=bool)


def _solve_usac(uv, X, camera: Camera, thr, cfg: ResectionConfig, seed: int):
    import cv2

    up = cv2.UsacParams()
    up.threshold = float(thr)
    up.confidence = cfg.confidence
    up.maxIterations = int(cfg.max_iters)
    up.score = cv2.SCORE_METHOD_MAGSAC
    up.loMethod = cv2.LOCAL_OPTIM_SIGMA
    up.sampler = cv2.SAMPLING_UNIFORM
    up.randomGeneratorState = int(seed) & 0x7FFFFFFF
    try:
        ok, _K, rvec, tvec, inl = cv2.solvePnPRansac(X.astype(np.float64), uv.astype(np.float64), camera.K,
                                                     camera.dist, params=up)
    except cv2.error as e:
        log.debug("solvePnPRansac failed: %s", e)
        return None, np.zeros(len(uv), bool)
    mask = np.zeros(len(uv), bool)
    if not ok or inl is None:
        return None, mask
    mask[np.asarray(inl).ravel()] = True
    return camera.with_pose(rotation_from_rvec(rvec), np.asarray(tvec).ravel()), mask


# =============================================================================== planar branch
def _focal_from_homography(H, width, height) -> float | None:
    """Focal length (px) from a plane→image homography: Zhang's constraints, pp at the centre, square pixels."""
    d = float(max(width, height))
    S = np.array([[1 / d, 0, -(width - 1) / 2 / d], [0, 1 / d, -(height - 1) / 2 / d], [0, 0, 1.0]])
    Hn = S @ H
    h1, h2 = Hn[:, 0], Hn[:, 1]
    a = np.array([h1[0] * h2[0] + h1[1] * h2[1], h1[0] ** 2 + h1[1] ** 2 - h2[0] ** 2 - h2[1] ** 2])
    b = np.array([h1[2] * h2[2], h1[2] ** 2 - h2[2] ** 2])
    aa = float(a @ a)
    if aa <= 0:
        return None
    w = -float(a @ b) / aa  # w = 1 / f² (normalized units)
    if not w > 0:
        return None
    f = d / math.sqrt(w)
    return f if 0.2 * d < f < 20 * d else None


def _planar_init(uv, X, width, height, camera: Camera | None, thr, cfg: ResectionConfig, pl: dict, rng):
    """Homography + IPPE (both normals) → refined candidates; returns (camera, inliers, report)."""
    import cv2

    c, B = pl["centroid"], pl["axes"]
    q = (X - c) @ B[:2].T
    rep: dict = {"ratio": pl["ratio"]}
    if camera is not None and camera.has_distortion:  # homography on undistorted pixels
        xy = camera.pixels_to_normalized(uv)
        uv_u = np.stack([xy[:, 0] * camera.fx + camera.cx, xy[:, 1] * camera.fy + camera.cy], axis=1)
    else:
        uv_u = uv
    # (OpenCV 5.1's USAC_MAGSAC findHomography returned 6 of 705 inliers on a clean oblique wall here:
    # our own batched LO-RANSAC is used instead)
    H, inl, tried = _ransac_homography(q, uv_u, float(thr), cfg, rng)
    rep["hypotheses"] = tried
    if H is None or int(inl.sum()) < 4:
        raise RegistrationError(f"planar point set ({len(X)} points): no homography with 4+ consistent matches "
                                f"within {thr:.1f} px; the matches look wrong — try an initial pose or control points")
    if camera is None:
        f = _focal_from_homography(H, width, height)
        rep["focal_source"] = "homography" if f is not None else "default (homography degenerate)"
        if f is None:
            f = float(max(width, height))
        base = Camera(width, height, f, f, (width - 1) / 2, (height - 1) / 2)
        rep["focal_homography_px"] = f
    else:
        base = camera.copy()
        rep["focal_source"] = "given"
    objp = np.column_stack([q, np.zeros(len(q))])
    K = base.K
    n, rvecs, tvecs, _errs = cv2.solvePnPGeneric(objp[inl], uv_u[inl], K, None, flags=cv2.SOLVEPNP_IPPE)
    cands = []
    for rv, tv in zip(rvecs[:n], tvecs[:n]):
        Ro = rotation_from_rvec(rv)
        R = Ro @ B
        t = np.asarray(tv).ravel() - R @ c
        cam = base.with_pose(R, t)
        z = cam.to_camera(X[inl])[:, 2]
        front = float((z > 0).mean())
        try:
            cam_r, _ = refine_camera(cam, uv[inl], X[inl], refine_focal=False, refine_pp=False, refine_dist=(),
                                     loss=cfg.loss, f_scale=_fscale(cfg), covariance=False)
        except RegistrationError:
            cam_r = cam
        e = reprojection_errors(cam_r, uv[inl], X[inl])
        front_r = float((cam_r.to_camera(X[inl])[:, 2] > 0).mean())
        rmse = float(np.sqrt(np.nanmean(np.minimum(e, 4 * thr) ** 2))) if np.isfinite(e).any() else math.inf
        cands.append({"camera": cam_r, "rmse_px": rmse, "front": min(front, front_r),
                      "normal_world": (R[2] @ B[2]) * B[2]})
    if not cands:
        raise RegistrationError("planar point set: IPPE found no pose from the homography inliers; "
                                "try an initial pose or control points")
    ok = [k for k in cands if k["front"] >= 0.9] or cands
    ok.sort(key=lambda k: k["rmse_px"])
    best = ok[0]
    others = [k for k in cands if k is not best]
    rep["candidates"] = [{"rmse_px": k["rmse_px"], "in_front": k["front"], "chosen": k is best} for k in cands]
    amb = False
    if others:
        o = others[0]
        dr, _ = best["camera"].pose_error(o["camera"])
        ratio = o["rmse_px"] / max(best["rmse_px"], 1e-12)
        rep["rotation_between_deg"] = dr
        rep["rmse_ratio"] = ratio
        amb = dr > 1.0 and ratio < 1.2 and o["front"] >= 0.9
        if amb:
            log.warning("planar resection is ambiguous: the two plane-normal solutions differ by %.1f° and their "
                        "reprojection errors by only %.0f%% (%.2f vs %.2f px); kept the lower one", dr,
                        100 * (ratio - 1), best["rmse_px"], o["rmse_px"])
    rep["ambiguous"] = amb
    return best["camera"], inl, rep


# =============================================================================== refinement
def _project_params(X, R, C, fx, fy, cx, cy, dist, jac: bool = False):
    """Project with explicit parameters; with ``jac`` also the pieces of the analytic Jacobian."""
    Xc = (X - C) @ R.T
    z = Xc[:, 2]
    zc = np.where(z > 1e-12, z, 1e-12)
    x = Xc[:, 0] / zc
    y = Xc[:, 1] / zc
    k1, k2, p1, p2, k3 = dist
    r2 = x * x + y * y
    s = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * s + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * s + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    uv = np.stack([fx * xd + cx, fy * yd + cy], axis=1)
    if not jac:
        return uv, z
    ds = k1 + r2 * (2 * k2 + 3 * k3 * r2)  # ds/d(r²)
    dxx = s + 2 * x * x * ds + 2 * p1 * y + 6 * p2 * x
    dxy = 2 * x * y * ds + 2 * p1 * x + 2 * p2 * y
    dyy = s + 2 * y * y * ds + 6 * p1 * y + 2 * p2 * x
    parts = {"Xc": Xc, "z": zc, "x": x, "y": y, "r2": r2, "xd": xd, "yd": yd,
             "D": np.stack([np.stack([dxx, dxy], -1), np.stack([dxy, dyy], -1)], -2)}  # d(xd,yd)/d(x,y)
    return uv, z, parts


def _so3_left_jacobian(w) -> np.ndarray:
    th = float(np.linalg.norm(w))
    W = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
    if th < 1e-8:
        return np.eye(3) + 0.5 * W
    return np.eye(3) + (1 - math.cos(th)) / th**2 * W + (th - math.sin(th)) / th**3 * (W @ W)


def _fscale(cfg: ResectionConfig) -> float:
    return cfg.f_scale if cfg.f_scale is not None else cfg.threshold_px / 2


class _Problem:
    """Parameter vector, residuals and analytic Jacobian of the camera refinement (see refine_camera)."""

    def __init__(self, camera: Camera, uv, X, refine_focal, refine_pp, refine_dist, refine_aspect):
        R0 = camera.R.copy()
        aspect = camera.fy / camera.fx
        names = ["wx", "wy", "wz", "Cx", "Cy", "Cz"]
        x0 = [0.0, 0.0, 0.0, *camera.center]
        if refine_focal:
            names.append("f")
            x0.append(camera.fx)
        if refine_aspect:
            names.append("fy")
            x0.append(camera.fy)
        if refine_pp:
            names += ["cx", "cy"]
            x0 += [camera.cx, camera.cy]
        didx = [_DIST_NAMES.index(d) for d in refine_dist]
        names += list(refine_dist)
        x0 += [camera.dist[i] for i in didx]
        x0 = np.asarray(x0, dtype=np.float64)

        def unpack(x):
            R = rotation_from_rvec(x[0:3]) @ R0
            C = x[3:6]
            i = 6
            fx = camera.fx
            fy = None
            if refine_focal:
                fx = x[i]
                i += 1
            if refine_aspect:
                fy = x[i]
                i += 1
            cx, cy = camera.cx, camera.cy
            if refine_pp:
                cx, cy = x[i], x[i + 1]
                i += 2
            dist = camera.dist.copy()
            for j, di in enumerate(didx):
                dist[di] = x[i + j]
            return R, C, fx, fx * aspect if fy is None else fy, cx, cy, dist

        def resid(x, Xs=X, uvs=uv):
            p, _ = _project_params(Xs, *unpack(x))
            return (p - uvs).ravel()

        def jac(x, Xs=X, uvs=uv):
            R, C, fx, fy, cx, cy, dist = unpack(x)
            _, _, q = _project_params(Xs, R, C, fx, fy, cx, cy, dist, jac=True)
            n = len(Xs)
            z, xx, yy, r2 = q["z"], q["x"], q["y"], q["r2"]
            # d(x, y)/d(Xc): (n, 2, 3)
            dn = np.zeros((n, 2, 3))
            dn[:, 0, 0] = 1 / z
            dn[:, 0, 2] = -xx / z
            dn[:, 1, 1] = 1 / z
            dn[:, 1, 2] = -yy / z
            F = np.array([fx, fy])
            dpix = F[None, :, None] * np.einsum("nij,njk->nik", q["D"], dn)  # d(u,v)/d(Xc): (n, 2, 3)
            Xc = q["Xc"]
            skew = np.zeros((n, 3, 3))  # -[Xc]x
            skew[:, 0, 1], skew[:, 0, 2] = Xc[:, 2], -Xc[:, 1]
            skew[:, 1, 0], skew[:, 1, 2] = -Xc[:, 2], Xc[:, 0]
            skew[:, 2, 0], skew[:, 2, 1] = Xc[:, 1], -Xc[:, 0]
            Jw = np.einsum("nij,njk->nik", dpix, skew) @ _so3_left_jacobian(x[0:3])
            JC = -dpix @ R
            cols = [Jw, JC]
            if refine_focal:
                cols.append(np.stack([q["xd"], (aspect if not refine_aspect else 0.0) * q["yd"]], -1)[:, :, None])
            if refine_aspect:
                cols.append(np.stack([np.zeros(n), q["yd"]], -1)[:, :, None])
            if refine_pp:
                e = np.zeros((n, 2, 2))
                e[:, 0, 0] = e[:, 1, 1] = 1.0
                cols.append(e)
            for d in refine_dist:
                if d in ("k1", "k2", "k3"):
                    pw = r2 ** {"k1": 1, "k2": 2, "k3": 3}[d]
                    col = np.stack([fx * xx * pw, fy * yy * pw], -1)
                elif d == "p1":
                    col = np.stack([fx * 2 * xx * yy, fy * (r2 + 2 * yy * yy)], -1)
                else:
                    col = np.stack([fx * (r2 + 2 * xx * xx), fy * 2 * xx * yy], -1)
                cols.append(col[:, :, None])
            return np.concatenate(cols, axis=2).reshape(2 * n, -1)

        self.x0, self.names, self.unpack, self.resid, self.jac = x0, names, unpack, resid, jac


def local_origin(X, limit: float = 1.0e4) -> np.ndarray | None:
    """A rounded origin (whole metres) near points whose coordinates exceed ``limit`` m (georeferenced:
    UTM eastings/northings ≈ 10⁵–10⁷ m), else None.

    The minimal solvers, the DLT and the homography lose most of their digits on such coordinates (a
    UTM-placed copy of the synthetic grotto: 9 of 12 seeds failed and the rest were 0.13° off), so
    :func:`resect`, :func:`refine_camera` and :func:`photoreg.align.adjust` work on ``X − origin``."""
    X = np.asarray(X, dtype=np.float64).reshape(-1, 3)
    if not len(X):
        return None
    c = np.median(X[:: max(1, len(X) // 10000)], axis=0)
    if not (np.isfinite(c).all() and np.abs(c).max() > limit):
        return None
    # only the large coordinates move: X − o is then exact (Sterbenz) and (X − o) + o gives X back bit for bit
    return np.where(np.abs(c) > limit, np.round(c), 0.0)


#: standard deviation (per axis, as a fraction of the larger image side) of a principal point held at its assumed
#: place: the image centre of an unknown camera is typically 0.2–1 % of the width off (the demo's: 0.25 % / 0.6 %)
PP_PRIOR_FRACTION = 0.005


def refine_camera(camera: Camera, pts2d, pts3d, *, refine_focal: bool = True, refine_pp: bool = False,
                  refine_dist=("k1", "k2"), loss: str = "soft_l1", f_scale: float = 1.0, max_nfev: int = 200,
                  refine_aspect: bool = False, covariance: bool = True,
                  tr_solver: str = "auto", pp_prior_px: float | None = None) -> tuple[Camera, dict]:
    """Non-linear least-squares refinement of a camera on 2D–3D correspondences.

    Parameters: rotation increment ``ω`` (camera frame, ``R = exp([ω]×) R0``), camera centre ``C``
    (world), focal ``f`` (``fx`` with the aspect ``fy/fx`` kept, or ``fy`` free too with
    ``refine_aspect``), ``cx, cy`` when ``refine_pp``,
    and the distortion terms named in ``refine_dist``. Robust ``loss`` with scale ``f_scale``
    pixels (``soft_l1``; scipy's huber and cauchy stall on this problem).

    Returns the camera and a dict: ``names``, ``cov`` (parameter covariance ``σ²(JᵀJ)⁻¹`` over the
    points the robust fit kept), ``std`` (name → standard deviation), ``std_center`` (3,) m,
    ``std_angles_deg`` (3,), ``std_focal_px``, ``sigma_px``, ``cost``, ``nfev``, ``n_used``. Without
    ``refine_pp`` also ``std_center_pp`` / ``std_angles_pp_deg``: the same with the principal point held fixed taken
    as uncertain by ``pp_prior_px`` (default :data:`PP_PRIOR_FRACTION` of the larger image side) per axis, the
    "consider covariance" of the fixed parameter: an 8 px offset of the true principal point, unmodelled, moved a
    pose from 10 control points by 0.29° while σangles said 0.0085°.
    """
    from scipy.optimize import least_squares

    uv, X = _check_points(pts2d, pts3d)
    o = local_origin(X)
    if o is not None:  # georeferenced points: solve in a local frame (see local_origin)
        cam, info = refine_camera(camera.shifted(o), uv, X - o, refine_focal=refine_focal, refine_pp=refine_pp,
                                  refine_dist=refine_dist, loss=loss, f_scale=f_scale, max_nfev=max_nfev,
                                  refine_aspect=refine_aspect, covariance=covariance, tr_solver=tr_solver,
                                  pp_prior_px=pp_prior_px)
        return cam.shifted(-o), info
    refine_dist = tuple(refine_dist)
    refine_aspect = refine_aspect and refine_focal
    n_par = 6 + int(refine_focal) + int(refine_aspect) + 2 * int(refine_pp) + len(refine_dist)
    if 2 * len(uv) < n_par:
        raise RegistrationError(f"refinement of {n_par} parameters needs at least {math.ceil(n_par / 2)} points, "
                                f"got {len(uv)}")
    pb = _Problem(camera, uv, X, refine_focal, refine_pp, refine_dist, refine_aspect)
    x0, names, unpack, resid, jac = pb.x0, pb.names, pb.unpack, pb.resid, pb.jac
    if tr_solver == "auto":  # scipy's exact solver SVDs the tall Jacobian: slow under BLAS thread contention
        tr_solver = "exact" if 2 * len(uv) <= 600 else "lsmr"
    sol = least_squares(resid, x0, jac=jac, loss=loss, f_scale=f_scale, x_scale="jac", method="trf",
                        tr_solver=tr_solver, max_nfev=max_nfev)
    x = sol.x
    R, C, fx, fy, cx, cy, dist = unpack(x)
    vals = np.array([fx, fy, cx, cy, *np.ravel(dist), *np.ravel(C)], np.float64)
    if not (fx > 0 and fy > 0 and np.isfinite(vals).all()):  # wrong matches can drive the focal through zero
        raise RegistrationError(f"the refinement diverged (focal {float(fx):.4g} px, principal point "
                                f"{float(cx):.4g}, {float(cy):.4g}): the correspondences do not fit one camera")
    out = camera.copy(fx=float(fx), fy=float(fy), cx=float(cx), cy=float(cy), dist=dist, R=R, t=-R @ C)
    info = {"names": names, "cost": float(sol.cost), "nfev": int(sol.nfev), "success": bool(sol.success),
            "std": {}, "std_center": np.full(3, np.nan), "std_angles_deg": np.full(3, np.nan),
            "std_focal_px": math.nan, "sigma_px": math.nan, "n_used": len(uv)}
    if not covariance:
        return out, info
    # covariance on the points the robust fit kept, plain Gauss–Newton, σ² from their residuals
    r = resid(x).reshape(-1, 2)
    rc = np.abs(r).ravel()
    sig = 1.4826 * float(np.median(rc)) if len(rc) else 0.0
    keep = (np.abs(r) <= max(3.0 * sig, 1e-9)).all(axis=1)
    if keep.sum() * 2 <= len(x) + 1:
        keep[:] = True
    Xk, uvk = X[keep], uv[keep]
    J = jac(x, Xk, uvk)
    rk = resid(x, Xk, uvk)
    dof = max(1, rk.size - len(x))
    s2 = float(rk @ rk) / dof
    try:
        JtJ = J.T @ J
        d = np.sqrt(np.diag(JtJ))
        d[d == 0] = 1.0
        Ninv = np.linalg.inv(JtJ / np.outer(d, d)) / np.outer(d, d)
        cov = s2 * Ninv
        if not np.isfinite(cov).all():
            raise np.linalg.LinAlgError
    except np.linalg.LinAlgError:
        cov = np.full((len(x), len(x)), np.inf)
    std = np.sqrt(np.abs(np.diag(cov)))
    info.update(cov=cov, sigma_px=math.sqrt(s2), n_used=int(keep.sum()),
                std={n: float(s) for n, s in zip(names, std)},
                std_center=std[3:6].copy(), std_angles_deg=np.degrees(std[0:3]))
    if not refine_pp and np.isfinite(cov).all():
        # the principal point held fixed is itself uncertain: its effect on the estimate ("consider covariance",
        # Schmidt): dx/dc = −(JᵀJ)⁻¹ Jᵀ J_c with J_c the residuals' derivative in (cx, cy), an identity per point
        sp = PP_PRIOR_FRACTION * max(camera.width, camera.height) if pp_prior_px is None else float(pp_prior_px)
        Jc = np.stack([J[0::2].sum(axis=0), J[1::2].sum(axis=0)], axis=1)  # Jᵀ J_c, (p, 2)
        S = -Ninv @ Jc
        std_pp = np.sqrt(np.abs(np.diag(cov + sp * sp * (S @ S.T))))
        info.update(pp_prior_px=sp, std_center_pp=std_pp[3:6].copy(), std_angles_pp_deg=np.degrees(std_pp[0:3]))
    if refine_focal:
        info["std_focal_px"] = float(std[6])
    return out, info


# =============================================================================== resect
def _histogram(res, thr) -> dict:
    edges = np.concatenate([np.linspace(0, thr, 9), [np.inf]])
    fin = res[np.isfinite(res)]
    counts, _ = np.histogram(fin, bins=edges)
    return {"edges_px": [float(e) for e in edges[:-1]] + ["inf"], "counts": counts.tolist(),
            "behind_camera": int((~np.isfinite(res)).sum())}


def _required_inliers(cfg: ResectionConfig, n: int) -> int:
    return max(cfg.min_points, min(cfg.min_inliers, math.ceil(0.5 * n)))


def _registration_advice() -> str:
    return ("try: a closer initial pose (--init), manual control points (--control-points u,v,X,Y,Z), "
            "a larger inlier threshold (locate --threshold PX; threshold_px under [resection] in a project's "
            "configuration) for blurred or strongly distorted photos, or check that the photo shows this scan")


def resect(pts2d, pts3d, image_size, *, camera: Camera | None = None, config: ResectionConfig | None = None,
           rng=None) -> Resection:
    """Orient a camera from 2D–3D correspondences with outliers (see the module docstring).

    ``image_size`` is (width, height). ``camera`` gives known or approximate intrinsics (its pose is
    ignored); without it the focal length comes from the DLT (or the homography for planar sets),
    with square pixels and the principal point at the image centre (unless ``refine_pp``).
    ``rng`` is a numpy Generator or seed (default: ``config.seed``).
    Raises :class:`RegistrationError` when too few points, too few inliers, or an undetermined
    focal length leave no trustworthy camera.
    """
    t_start = time.perf_counter()
    cfg = config or ResectionConfig()
    uv, X = _check_points(pts2d, pts3d)
    o = local_origin(X)
    if o is not None:  # georeferenced points: every solver runs in a local frame (see local_origin)
        r = resect(uv, X - o, image_size, camera=camera, config=config, rng=rng)
        return dataclasses.replace(r, camera=r.camera.shifted(-o), points3d=X)
    width, height = (int(v) for v in image_size)
    if camera is not None and (camera.width, camera.height) != (width, height):
        raise InputError(f"camera is {camera.width}×{camera.height} but image_size is {width}×{height}; "
                         "scale the camera with Camera.scaled", field="image_size")
    rng = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(cfg.seed if rng is None else rng)
    N = len(uv)
    if N < cfg.min_points:
        raise RegistrationError(f"only {N} 2D–3D correspondences; at least {cfg.min_points} are needed for a "
                                f"camera (the DLT needs 6); {_registration_advice()}")
    pl = planarity(X)
    planar = pl["ratio"] < cfg.planar_ratio
    known = camera is not None
    method = cfg.method
    if method == "auto":  # measured (tools/bench_resection.py): usac as accurate as p3p and 2× faster
        method = "planar" if planar else ("usac" if known else "dlt")
    elif method == "dlt" and planar:
        log.info("points are planar (s3/s1 = %.3g): DLT is degenerate, using the planar solver", pl["ratio"])
        method = "planar"
    if method in ("p3p", "usac") and not known:
        raise InputError(f"method {method!r} needs known intrinsics (camera=...); use 'dlt' or 'auto'", field="method")
    thr = cfg.threshold_px
    thr_lin = thr * cfg.linear_threshold_factor
    report: dict = {"n_points": N, "planarity": pl["ratio"], "planar": planar, "method": method,
                    "threshold_px": thr, "intrinsics": "given" if known else "estimated"}
    need = _required_inliers(cfg, N)
    seed = int(rng.integers(0, 2**31 - 1))

    # ---------------------------------------------------------------- initial camera
    cam0 = None
    if method == "dlt":
        uv_lin = uv
        if known and camera.has_distortion:
            xy = camera.pixels_to_normalized(uv)
            uv_lin = np.stack([xy[:, 0] * camera.fx + camera.cx, xy[:, 1] * camera.fy + camera.cy], axis=1)
        P, inl, tried = _ransac_dlt(uv_lin, X, thr_lin, cfg, rng)
        report["hypotheses"] = tried
        if P is not None and inl.sum() >= need:
            dcam, kinfo = _camera_from_P(P, width, height, square=not cfg.refine_aspect,
                                         centre_pp=not cfg.refine_pp)
            report["dlt_intrinsics"] = kinfo
            if known:
                cam0 = camera.with_pose(dcam.R, dcam.t)
            else:
                cam0 = dcam
                aspect = kinfo["fy"] / kinfo["fx"] if kinfo["fx"] else math.inf
                if not (0.8 < aspect < 1.25) or abs(kinfo["skew"]) > 0.1 * abs(kinfo["fx"]):
                    raise RegistrationError(
                        f"the best DLT camera from {int(inl.sum())} of {N} correspondences is not a physical camera "
                        f"(aspect fy/fx {aspect:.2f}, skew {kinfo['skew']:.0f} px): the correspondences look like "
                        f"outliers; {_registration_advice()}")
    elif method == "planar":
        cam0, inl, prep = _planar_init(uv, X, width, height, camera, thr_lin, cfg, pl, rng)
        report["planar_solution"] = prep
    elif method == "p3p":
        cam0, inl = _solve_p3p(uv, X, camera, thr_lin, cfg, seed)
    else:
        cam0, inl = _solve_usac(uv, X, camera, thr_lin, cfg, seed)
    n0 = int(inl.sum()) if inl is not None else 0
    report["initial_inliers"] = n0
    if cam0 is None or n0 < need:
        raise RegistrationError(
            f"only {n0} of {N} correspondences agree with one camera within {thr_lin:.1f} px ({method}); "
            f"at least {need} are needed — the matches are mostly wrong; {_registration_advice()}")

    # ---------------------------------------------------------------- refine ↔ re-classify
    cam = cam0
    refine_focal = cfg.refine_focal or not known
    fs = _fscale(cfg)
    info: dict = {}
    focal_note = None
    dist_terms: tuple = ()
    history = []
    focal_checked = not (refine_focal and known)

    def refine(c, sel, terms, focal, cov):
        return refine_camera(c, uv[sel], X[sel], refine_focal=focal, refine_pp=cfg.refine_pp, refine_dist=terms,
                             loss=cfg.loss, f_scale=fs, refine_aspect=cfg.refine_aspect, covariance=cov)

    for rnd in range(cfg.lo_rounds):
        n_in = int(inl.sum())
        max_terms = n_in // max(1, cfg.min_points_per_dist_param)
        dist_terms = cfg.refine_dist[:max_terms] if rnd > 0 else ()
        try:
            new, info = refine(cam, inl, dist_terms, refine_focal, not focal_checked)
        except RegistrationError:
            break
        # guard: distortion must stay invertible over the inliers' field
        while dist_terms and not _dist_ok(new, uv[inl]):
            dist_terms = dist_terms[:-1]
            new, info = refine(cam, inl, dist_terms, refine_focal, not focal_checked)
        if not focal_checked:  # given focal length: free it only where the points determine it
            focal_checked = True
            if not (info["std_focal_px"] < cfg.max_focal_rel_std * new.fx):
                sigma_f = info["std_focal_px"]
                refine_focal = False
                new, info = refine(cam, inl, dist_terms, False, False)
                focal_note = (f"focal length held at the given {new.fx:.1f} px: the points do not determine it "
                              f"(σf {sigma_f:.3g} px)")
        cam = new
        res = reprojection_errors(cam, uv, X)
        new_inl = np.isfinite(res) & (res < thr)
        history.append({"round": rnd, "inliers": int(new_inl.sum()), "dist": list(dist_terms),
                        "rmse_px": float(np.sqrt(np.mean(res[new_inl] ** 2))) if new_inl.any() else math.nan})
        changed = new_inl != inl
        if new_inl.sum() < need:
            inl = new_inl
            break
        inl = new_inl
        if rnd > 0 and changed.sum() == 0 and tuple(dist_terms) == tuple(cfg.refine_dist[:max_terms]):
            break
    res = reprojection_errors(cam, uv, X)
    inl = np.isfinite(res) & (res < thr)
    n_in = int(inl.sum())
    if n_in >= need:  # final polish on the final inliers, with the covariance
        try:
            cam, info = refine(cam, inl, dist_terms, refine_focal, True)
            res = reprojection_errors(cam, uv, X)
            inl = np.isfinite(res) & (res < thr)
            n_in = int(inl.sum())
        except RegistrationError:
            pass
    report["rounds"] = history
    report["focal_note"] = focal_note
    if focal_note:
        log.info(focal_note)
    if n_in < need:
        raise RegistrationError(
            f"after refinement only {n_in} of {N} correspondences are within {thr:.1f} px ({method}); at least {need} "
            f"are needed; {_registration_advice()}")
    if not known and not (info.get("std_focal_px", math.inf) < cfg.max_focal_rel_std * cam.fx):
        shape = "on a plane" if planar else "nearly on a plane" if pl["ratio"] < 0.1 else "in depth"
        what = f"{n_in} inlier points {shape} (thickness/extent {pl['ratio']:.2g})"
        raise RegistrationError(
            f"the focal length is not determined by these correspondences: {what}, f ≈ {cam.fx:.0f} ± "
            f"{info.get('std_focal_px', math.inf):.3g} px. A plane seen head-on, or turned about an image axis, fixes "
            "the pose only for a known focal length; too few or too clustered points do not fix it either: pass "
            "approximate intrinsics (camera=..., e.g. from EXIF), add control points off the plane or spread over "
            "the image, or use photos taken at an oblique angle")
    rmse = float(np.sqrt(np.mean(res[inl] ** 2)))
    report.update(n_inliers=n_in, inlier_ratio=n_in / N, rmse_px=rmse, median_px=float(np.median(res[inl])),
                  histogram=_histogram(res, thr), refined=info.get("names", []), std=info.get("std", {}),
                  sigma_px=info.get("sigma_px", math.nan), distortion_terms=list(dist_terms),
                  time_s=time.perf_counter() - t_start)
    if "pp_prior_px" in info:
        report.update(pp_prior_px=info["pp_prior_px"], std_center_pp=np.asarray(info["std_center_pp"]).tolist(),
                      std_angles_pp_deg=np.asarray(info["std_angles_pp_deg"]).tolist())
    return Resection(camera=cam, inliers=inl, rmse_px=rmse, residuals=res, n_inliers=n_in, planar=planar,
                     method=method, std_center=np.asarray(info.get("std_center", np.full(3, np.nan))),
                     std_angles_deg=np.asarray(info.get("std_angles_deg", np.full(3, np.nan))),
                     std_focal_px=float(info.get("std_focal_px", math.nan)),
                     std_center_pp=np.asarray(info.get("std_center_pp", np.full(3, np.nan))),
                     std_angles_pp_deg=np.asarray(info.get("std_angles_pp_deg", np.full(3, np.nan))),
                     report=report, points2d=uv,
                     points3d=X)


def _dist_ok(cam: Camera, uv) -> bool:
    """The distortion is monotone out to the farthest inlier (with a margin) and to the image corners."""
    rmax = cam.monotone_radius()
    if not math.isfinite(rmax):
        return True
    corners = np.array([[0, 0], [cam.width - 1, 0], [0, cam.height - 1], [cam.width - 1, cam.height - 1]], float)
    pts = np.vstack([uv, corners])
    xyd = np.stack([(pts[:, 0] - cam.cx) / cam.fx, (pts[:, 1] - cam.cy) / cam.fy], axis=1)
    xy = cam.undistort_normalized(xyd)
    if not np.isfinite(xy).all():
        return False
    return float(np.linalg.norm(xy, axis=1).max()) < 0.95 * rmax


# =============================================================================== control points, overlay
def read_control_points(path, *, labels: bool = False):
    """A CSV of manual control points: columns ``u,v,X,Y,Z`` (pixels, world metres), header optional.

    Extra columns (e.g. a name first) are allowed when a header names u, v, X, Y, Z; a ``name`` / ``id`` /
    ``label`` / ``point`` column labels the points. Comma, semicolon (then decimal commas are read), tab or
    space separated; a UTF-8 byte-order mark (Excel's "CSV UTF-8") is ignored. Returns ``(uv (N, 2),
    xyz (N, 3))``, and with ``labels`` also each point's label (its name, else ``line N``).
    """
    import csv
    from pathlib import Path

    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"cannot read control points: {getattr(e, 'strerror', None) or e}", path=path) from None
    # (line number in the file, row), blank and # comment lines left out
    lines = [(i, ln) for i, ln in enumerate(text.splitlines(), start=1)
             if ln.strip() and not ln.lstrip().startswith("#")]
    delim = ","
    if lines:
        first = lines[0][1]
        if ";" in first:  # European locales: ';' separates and ',' is the decimal mark
            delim = ";"
        elif "\t" in first:
            delim = "\t"
        elif "," not in first:
            delim = " "
    rows = [(i, [v.strip() for v in r if v.strip() != ""] if delim == " " else [v.strip() for v in r])
            for (i, _), r in zip(lines, csv.reader((ln for _, ln in lines), delimiter=delim,
                                                   skipinitialspace=True))]
    if delim != ",":
        rows = [(i, [v.replace(",", ".") for v in r]) for i, r in rows]
    trailing = {i for i, r in rows if r and r[-1] == ""}
    rows = [(i, r[:-1] if i in trailing else r) for i, r in rows]  # a trailing separator
    if not rows:
        raise InputError("no control points (expected CSV columns u,v,X,Y,Z)", path=path)
    cols = [0, 1, 2, 3, 4]
    name_col = None
    head = [c.strip().lower() for c in rows[0][1]]

    def numeric(r):
        try:
            [float(v) for v in r]
            return True
        except ValueError:
            return False

    if not numeric(rows[0][1]):
        want = ["u", "v", "x", "y", "z"]
        missing = [w for w in want if w not in head]
        if missing:
            raise InputError(f"line {rows[0][0]}: {rows[0][1]} is neither 5 numbers u,v,X,Y,Z nor a header naming "
                             f"them (it lacks column(s) {', '.join(missing)}); with a name column, give a header "
                             "such as name,u,v,X,Y,Z", path=path) from None
        cols = [head.index(w) for w in want]
        name_col = next((head.index(k) for k in ("name", "id", "label", "point") if k in head), None)
        width, of, columns = len(head), "the header has", ",".join(rows[0][1])
        rows = rows[1:]
    elif len(rows[0][1]) != 5:
        raise InputError(f"line {rows[0][0]}: {len(rows[0][1])} numbers without a header; which are u,v,X,Y,Z is "
                         "ambiguous: add a header such as id,u,v,X,Y,Z", path=path)
    else:
        width, of, columns = 5, "the first row has", "u,v,X,Y,Z"
    if not rows:
        raise InputError("no control points: the file has a header only (expected rows u,v,X,Y,Z)", path=path)
    data, names = [], []
    for i, r in rows:
        if len(r) == width - 1 and i in trailing:  # its last field is empty (a spreadsheet's empty name cell)
            r = [*r, ""]
        if len(r) != width:  # more: e.g. decimal commas in a comma-separated file (every number split in two)
            hint = " (decimal commas? use a point as the decimal separator)" if len(r) > width and delim == "," else ""
            raise InputError(f"line {i}: {len(r)} fields, {of} {width}{hint}; expected columns {columns}", path=path,
                             field="control_points")
        try:
            vals = [float(r[c]) for c in cols]
        except (ValueError, IndexError):
            raise InputError(f"line {i}: expected 5 numbers u,v,X,Y,Z, got {r}", path=path) from None
        if not np.isfinite(vals).all():
            raise InputError(f"line {i}: NaN or infinite value in {r}", path=path)
        data.append(vals)
        names.append(r[name_col] if name_col is not None and name_col < len(r) and r[name_col] else f"line {i}")
    a = np.array(data, dtype=np.float64).reshape(-1, 5)
    if labels:
        return a[:, :2].copy(), a[:, 2:].copy(), names
    return a[:, :2].copy(), a[:, 2:].copy()


def check_control_points(uv, labels, image_size, *, path, image_name: str, min_points: int = 6) -> None:
    """The checks of one photo's manual control points (``register``'s ``control_points/`` files and
    ``locate --control-points``): at least ``min_points`` of them (a resection with unknown focal length, the DLT,
    needs 6) and every pixel inside the photo (``image_size`` = (width, height); OpenCV pixel centres, so the
    photo spans −0.5 … width − 0.5). A failed check is an :class:`InputError` naming ``path`` and the point."""
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    if len(uv) < min_points:
        raise InputError(f"{len(uv)} control points; a photo needs at least {min_points} (a resection with unknown "
                         "focal length)", path=path, field="control_points")
    w, h = image_size
    outside = np.flatnonzero(~((uv[:, 0] >= -0.5) & (uv[:, 0] <= w - 0.5) & (uv[:, 1] >= -0.5)
                               & (uv[:, 1] <= h - 0.5)))
    if len(outside):
        k = int(outside[0])
        raise InputError(f"{labels[k]}: pixel ({uv[k, 0]:g}, {uv[k, 1]:g}) is outside the {w}×{h} photo {image_name}"
                         + (f" (and {len(outside) - 1} more)" if len(outside) > 1 else ""),
                         path=path, field="control_points")


def overlay_image(image, camera: Camera, pts2d=None, pts3d=None, inliers=None, *, scan_xyz=None,
                  max_scan_points: int = 60000, vector_scale: float = 10.0, seed: int = 0) -> np.ndarray:
    """The photo with projected scan points and correspondence residuals drawn on it (BGR uint8).

    ``scan_xyz`` points (a random subset) are drawn as small dots coloured by depth (near red →
    far blue) where they project inside the image; correspondences are drawn as a circle at the
    measured position (green inliers, red outliers) and a line to the projection of their 3D point,
    the residual magnified ``vector_scale`` times.
    """
    import cv2

    img = np.asarray(image)
    if img.dtype != np.uint8:
        from .match import to_gray

        img = to_gray(img)
    out = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR) if img.ndim == 2 else img[:, :, :3].copy()
    h, w = out.shape[:2]
    cam = camera if (camera.width, camera.height) == (w, h) else camera.scaled(w / camera.width)
    s = w / camera.width
    if scan_xyz is not None and len(scan_xyz):
        xyz = np.asarray(scan_xyz, dtype=np.float64)
        if len(xyz) > max_scan_points:
            xyz = xyz[np.random.default_rng(seed).choice(len(xyz), max_scan_points, replace=False)]
        uv, z = cam.project(xyz, return_depth=True)
        ok = np.isfinite(uv).all(axis=1) & cam.in_image(np.nan_to_num(uv, nan=-1e9))
        if ok.any():
            zz = z[ok]
            lo, hi = np.percentile(zz, [2, 98])
            t = np.clip((zz - lo) / max(hi - lo, 1e-9), 0, 1)
            cmap = cv2.applyColorMap((255 * (1 - t)).astype(np.uint8)[:, None], cv2.COLORMAP_JET)[:, 0]
            ij = np.round(uv[ok]).astype(int)
            out[ij[:, 1], ij[:, 0]] = (0.35 * out[ij[:, 1], ij[:, 0]] + 0.65 * cmap).astype(np.uint8)
    if pts2d is not None and pts3d is not None and len(pts2d):
        uv_obs = np.asarray(pts2d, dtype=np.float64) * s
        uv_prj = cam.project(pts3d)
        inl = np.ones(len(uv_obs), bool) if inliers is None else np.asarray(inliers, bool)
        for a, b, ok in zip(uv_obs, uv_prj, inl):
            col = (0, 220, 0) if ok else (0, 0, 255)
            pa = (int(round(a[0])), int(round(a[1])))
            cv2.circle(out, pa, 2, col, 1, cv2.LINE_AA)
            if np.isfinite(b).all():
                tip = a + vector_scale * (b - a)
                if np.abs(tip).max() < 1e6:
                    cv2.line(out, pa, (int(round(tip[0])), int(round(tip[1]))), col, 1, cv2.LINE_AA)
    return out


# =============================================================================== locate_photo
@dataclass
class LocateConfig:
    """Settings of :func:`locate_photo` (render → match → resect, iterated)."""

    resection: ResectionConfig = field(default_factory=lambda: ResectionConfig(threshold_px=3.0))
    match: object = None  # MatchConfig of the SIFT rounds (None: preset "render", verification left to resection)
    guided_match: object = None  # MatchConfig of the guided rounds (None: preset "render_locate", no verification)
    guided_radius_px: float = 4.0  # NCC search radius of the guided rounds (grown with the last pose change)
    guided_points: int = 3000
    #: guided rounds drop matches whose render pixel lies closer than this (px) to a depth discontinuity or to the
    #: edge of the scan's coverage (their templates straddle two surfaces: the render's silhouettes are only as
    #: good as its splats, and the surfaces' parallax moves with the pose); None: half the guided template; 0: off
    edge_clearance_px: float | None = None
    max_rounds: int = bounded(8, ge=1)  # render → match → resect rounds at most
    stop_motion_px: float = 0.05  # stop when the last pose change moves the inliers' projections less than this
    attribute: str = "intensity"
    normalize: str | None = "percentile"
    control_threshold_px: float = 10.0  # inlier threshold for manual control points
    search_scale: float = 0.5  # photo and panoramas are matched at this scale during the search
    search_fov_deg: float = 60.0  # assumed horizontal field of view when no intrinsics are given
    search_grid: tuple[int, int, int] = (3, 3, 2)  # interior candidate positions per axis of the scan's box
    search_ring: int = 8  # candidate positions on a ring around the scan (objects seen from outside)
    search_min_inliers: int = 15
    search_accept_inliers: int = 40  # stop searching once a candidate has this many inliers
    search_clearance_rel: float = 0.08  # candidates closer than this × box diagonal to the scan are dropped
    search_max_seconds: float | None = None  # stop trying candidates after this long (None: try them all)
    #: the rounds run on the photo reduced so that neighbouring scan points land about this many pixels apart
    #: (median at the start pose), when the photo is finer than that: a render cannot show detail the scan
    #: does not have, and the matching's pixel sizes (templates, radii, thresholds) then mean the same on a
    #: 6000 px photo as on a 1600 px one. None or 0: always the full resolution.
    work_spacing_px: float | None = bounded(3.5, ge=0.0)
    min_work_width: int = bounded(800, ge=16)  # ... but never narrower than this (px)

    def __post_init__(self):
        check_bounds(self)
        if isinstance(self.resection, dict):
            self.resection = ResectionConfig(**self.resection)


def _photo_gray(photo):
    from .match import to_gray

    return to_gray(photo)


def _pano_stations(scan, cfg: LocateConfig, station: bool, search: bool) -> list[tuple[str, np.ndarray]]:
    out = []
    if scan.station is not None:
        out.append(("station", np.asarray(scan.station, dtype=np.float64)))
    elif scan.stations:  # a merged multi-station scan: every station is a viewpoint
        out += [(f"station {k + 1}", np.asarray(t, dtype=np.float64)) for k, t in enumerate(scan.stations)]
    elif station:
        raise InputError("the scan has no station pose: use --init, --control-points or --search",
                         path=scan.source or None, field="station")
    if not search:
        return out
    from scipy.spatial import cKDTree

    xyz = scan.xyz[:: max(1, len(scan) // 200000)]
    lo, hi = np.percentile(xyz, 1, axis=0), np.percentile(xyz, 99, axis=0)
    diag = float(np.linalg.norm(hi - lo))
    tree = cKDTree(xyz)
    cands = []
    gx, gy, gz = cfg.search_grid
    for fx in np.linspace(0.2, 0.8, gx) if gx > 1 else [0.5]:
        for fy in np.linspace(0.2, 0.8, gy) if gy > 1 else [0.5]:
            for fz in np.linspace(0.3, 0.6, gz) if gz > 1 else [0.45]:
                cands.append(("grid", lo + (hi - lo) * np.array([fx, fy, fz])))
    ctr = 0.5 * (lo + hi)
    for k in range(cfg.search_ring):
        a = 2 * math.pi * k / max(cfg.search_ring, 1)
        cands.append(("ring", ctr + 0.75 * diag * np.array([math.cos(a), math.sin(a), 0.0])))
    for kind, pos in cands:
        d, _ = tree.query(pos)
        if d < cfg.search_clearance_rel * diag:
            continue
        T = np.eye(4)
        T[:3, 3] = pos
        out.append((kind, T))
    return out


def _seed_from_panoramas(gray, scan, stations, intrinsics, cfg: LocateConfig, progress):
    """Match the photo against a panorama from each candidate station; best verified pose."""
    import cv2

    from .match import MatchConfig, match_images
    from .render import render_panorama

    H, W = gray.shape[:2]
    s = cfg.search_scale
    small = cv2.resize(gray, (max(16, round(W * s)), max(16, round(H * s))), interpolation=cv2.INTER_AREA)
    f = intrinsics.fx if intrinsics is not None else 0.5 * W / math.tan(math.radians(cfg.search_fov_deg) / 2)
    pw = int(np.clip(2 * math.pi * f * s, 512, 8192))
    pw += pw % 2
    mcfg = cfg.match.replace(levels=0) if cfg.match is not None else MatchConfig.preset("render", verify="none",
                                                                                        levels=0)
    rcfg = ResectionConfig(**{**cfg.resection.__dict__, "threshold_px": max(cfg.resection.threshold_px, 4.0),
                              "method": "auto"})
    small_cam = intrinsics.scaled(small.shape[1] / W) if intrinsics is not None else None
    best, tried = None, []
    t0 = time.perf_counter()
    for k, (kind, T) in enumerate(stations):
        if cfg.search_max_seconds is not None and k and time.perf_counter() - t0 > cfg.search_max_seconds:
            tried.append({"kind": "time limit", "reason": f"search stopped after {time.perf_counter() - t0:.0f} s "
                          f"(search_max_seconds = {cfg.search_max_seconds:g}), {k} of {len(stations)} candidates "
                          "tried", "inliers": 0})
            break
        if progress is not None:
            progress(k, len(stations), f"search: panorama {k + 1}/{len(stations)} ({kind})")
        pano = render_panorama(scan, station=T, width=pw, attribute=cfg.attribute, normalize=cfg.normalize)
        m = match_images(small, pano.image_u8, mask_b=pano.mask, config=mcfg)
        entry = {"kind": kind, "position": T[:3, 3].tolist(), "matches": len(m), "inliers": 0, "reason": m.reason}
        tried.append(entry)
        if len(m) < cfg.search_min_inliers:
            continue
        X = pano.surface_points(m.pts_b)
        ok = np.isfinite(X).all(axis=1)
        if ok.sum() < cfg.search_min_inliers:
            continue
        try:
            r = resect(m.pts_a[ok], X[ok], small.shape[1::-1], camera=small_cam, config=rcfg)
        except RegistrationError as e:
            entry["reason"] = str(e).split(";")[0]
            continue
        entry["inliers"] = r.n_inliers
        entry["rmse_px"] = r.rmse_px
        if r.n_inliers >= cfg.search_min_inliers and (best is None or r.n_inliers > best.n_inliers):
            best = r
        if best is not None and best.n_inliers >= cfg.search_accept_inliers:
            break
    if best is None:
        raise RegistrationError(
            f"no viewpoint found: panoramas from {len(stations)} candidate position(s) gave at most "
            f"{max((t['inliers'] for t in tried), default=0)} verified matches (need {cfg.search_min_inliers})"
            + (f" — {tried[-1]['reason']}" if tried and tried[-1].get("kind") == "time limit" else "")
            + "; give an approximate pose (--init) or ≥ 6 control points (--control-points)")
    cam = best.camera.scaled(W / small.shape[1])
    cam = cam.copy(width=W, height=H)
    return cam, tried


_EDGE_REL = 0.03  # relative depth jump between neighbouring render pixels that makes a depth discontinuity


def edge_distance(render) -> np.ndarray:
    """(H, W) float32: distance (px) of each pixel of ``render`` to the nearest depth discontinuity or empty pixel.

    A pixel is on a discontinuity when a neighbour (3×3) is nearer or farther by more than 3 % of its depth.
    """
    import cv2

    d = np.where(render.mask, render.depth, np.nan).astype(np.float32)
    fin = np.isfinite(d)
    k = np.ones((3, 3), np.uint8)
    mx = cv2.dilate(np.where(fin, d, np.float32(0)), k, borderType=cv2.BORDER_REPLICATE)
    mn = cv2.erode(np.where(fin, d, np.float32(np.inf)), k, borderType=cv2.BORDER_REPLICATE)
    with np.errstate(invalid="ignore"):
        edge = ~fin | (mx > d * np.float32(1 + _EDGE_REL)) | (mn < d * np.float32(1 - _EDGE_REL))
    return cv2.distanceTransform((~edge).astype(np.uint8), cv2.DIST_L2, 3)


def clear_of_depth_edges(render, pts, clearance: float) -> np.ndarray:
    """Boolean mask: render pixel coordinates ``pts`` (N, 2) at least ``clearance`` px from a depth edge."""
    ij = np.round(np.asarray(pts, np.float64).reshape(-1, 2)).astype(np.int64)
    ij[:, 0] = np.clip(ij[:, 0], 0, render.width - 1)
    ij[:, 1] = np.clip(ij[:, 1], 0, render.height - 1)
    return edge_distance(render)[ij[:, 1], ij[:, 0]] >= clearance


def _working_scale(scan, cam: Camera, cfg: LocateConfig) -> tuple[float, float]:
    """(factor ≤ 1 the photo is reduced by for the locate rounds, median spacing of the scan's points in the
    photo (px; NaN when not measured)): see ``LocateConfig.work_spacing_px``."""
    if not cfg.work_spacing_px or cam.width <= cfg.min_work_width:
        return 1.0, math.nan
    from .render import prepare_scan

    rs = prepare_scan(scan)
    idx = np.random.default_rng(0).choice(rs.n, min(rs.n, 50_000), replace=False)
    c = cam.shifted(rs.offset)
    uv, z = c.project(rs.local[idx].astype(np.float64), return_depth=True)
    ok = (z > 0) & c.in_image(uv)
    if ok.sum() < 100:
        return 1.0, math.nan
    spacing_px = float(np.median(0.5 * (c.fx + c.fy) * rs.spacing[idx][ok] / z[ok]))
    s = min(1.0, cfg.work_spacing_px / max(spacing_px, 1e-9))
    s = max(s, cfg.min_work_width / cam.width)
    return (1.0 if s > 0.9 else s), spacing_px  # above 0.9: not worth a resampling


def _reduce_image(img: np.ndarray, s: float) -> np.ndarray:
    """``img`` reduced by ``s`` (< 1) with the pixel-centre mapping ``u' = (u + ½) s − ½`` exact in both axes
    (``cv2.resize`` would scale each axis by its own rounded size ratio): Gaussian anti-aliasing, then an
    affine resampling."""
    import cv2

    h, w = img.shape[:2]
    sigma = 0.5 * math.sqrt(max(1.0 / (s * s) - 1.0, 0.0))
    src = cv2.GaussianBlur(img, (0, 0), sigma) if sigma > 0.1 else img
    M = np.array([[s, 0.0, 0.5 * s - 0.5], [0.0, s, 0.5 * s - 0.5]])
    return cv2.warpAffine(src, M, (max(1, int(w * s)), max(1, int(h * s))), flags=cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_REPLICATE)


def _unscale_resection(r: Resection, s: float, size: tuple[int, int]) -> Resection:
    """A resection made on the photo reduced by ``s``, at full resolution (``size``): camera, correspondences,
    residuals and RMSE in full-resolution pixels."""
    cam = r.camera.scaled(1.0 / s).copy(width=size[0], height=size[1])
    p2 = None if r.points2d is None else (np.asarray(r.points2d, np.float64) + 0.5) / s - 0.5
    res = np.asarray(r.residuals, np.float64) / s
    inl = np.asarray(r.inliers, bool)
    rmse = float(np.sqrt(np.mean(res[inl] ** 2))) if inl.any() else r.rmse_px / s
    report = {**r.report, "working_scale": s}
    if "pp_prior_px" in report:
        report["pp_prior_px"] = report["pp_prior_px"] / s
    return dataclasses.replace(r, camera=cam, points2d=p2, residuals=res, rmse_px=rmse,
                               std_focal_px=r.std_focal_px / s, report=report)


def _pixel_motion(a: Camera, b: Camera, X) -> float:
    ua, ub = a.project(X), b.project(X)
    d = np.linalg.norm(ua - ub, axis=1)
    d = d[np.isfinite(d)]
    return float(np.percentile(d, 90)) if len(d) else math.inf


def locate_photo(photo, scan, *, init: Camera | None = None, intrinsics: Camera | None = None, mesh=None,
                 control_points=None, station: bool = False, search: bool = False, config=None,
                 progress=None) -> Resection:
    """Orient one photo in the scan frame: render → match → resect, until the pose stops moving.

    Initial viewpoint, in this order: ``control_points`` (``(uv, xyz)`` arrays, ≥ 6, e.g. from
    :func:`read_control_points`), ``init`` (an approximate Camera: pose and intrinsics), the scan
    station panorama (``station=True``), or the automatic ``search`` (panoramas rendered from the
    station and from candidate positions in and around the scan; the one whose matches give the
    most verified inliers wins). ``intrinsics`` gives known/approximate intrinsics when ``init``
    does not (else they are estimated). Then each round renders the scan (``mesh``: visibility from
    the mesh) from the current camera, matches the photo to it (SIFT in the first round, NCC
    guided by the current pose afterwards: preset ``render_locate``, matches closer than
    ``edge_clearance_px`` to a depth edge of the render dropped), turns the matched render pixels into 3D points and
    resects. It stops when a guided round moves the inliers' projections by less than
    ``stop_motion_px`` (90th percentile). The returned :class:`Resection` has ``report["locate"]``
    with the rounds.
    """
    from .match import MatchConfig, guided_match, match_images
    from .render import render_pinhole

    t0 = time.perf_counter()
    cfg = config if isinstance(config, LocateConfig) else LocateConfig(
        resection=config if isinstance(config, ResectionConfig) else ResectionConfig(threshold_px=3.0))
    img = np.asarray(photo)
    if img.ndim not in (2, 3) or img.shape[0] < 16 or img.shape[1] < 16:
        raise InputError(f"photo must be an image array, got shape {img.shape}", field="photo")
    H, W = img.shape[:2]
    gray = _photo_gray(img)
    if len(scan) == 0:
        raise InputError("the scan has no points", path=scan.source or None)

    def fit_size(c: Camera | None) -> Camera | None:
        if c is None or (c.width, c.height) == (W, H):
            return c
        if abs(c.width / W - c.height / H) > 0.01 * c.width / W:
            raise InputError(f"camera is {c.width}×{c.height} but the photo is {W}×{H} (different aspect)",
                             field="camera")
        return c.scaled(W / c.width).copy(width=W, height=H)

    init, intrinsics = fit_size(init), fit_size(intrinsics)
    rep: dict = {"rounds": []}
    r0 = None
    if control_points is not None:
        uv, xyz = control_points
        ccfg = ResectionConfig(**{**cfg.resection.__dict__, "threshold_px": cfg.control_threshold_px,
                                  "refine_dist": (), "method": "auto"})
        r0 = resect(uv, xyz, (W, H), camera=intrinsics or init, config=ccfg)
        cam = r0.camera
        rep["seed"] = {"kind": "control_points", "n": len(uv), "rmse_px": r0.rmse_px, "n_inliers": r0.n_inliers}
    elif init is not None:
        cam = init
        rep["seed"] = {"kind": "init"}
    elif station or search:
        stations = _pano_stations(scan, cfg, station, search)
        if not stations:
            raise RegistrationError("no candidate viewpoints: the scan has no station and no free space for the "
                                    "search; give --init or --control-points")
        cam, tried = _seed_from_panoramas(gray, scan, stations, intrinsics, cfg, progress)
        rep["seed"] = {"kind": "search" if search else "station", "candidates": tried}
    else:
        raise InputError("no initial viewpoint: give init=, control_points=, station=True or search=True",
                         field="init")
    if intrinsics is not None and init is None:  # known intrinsics, estimated pose
        cam = intrinsics.with_pose(cam.R, cam.t)
    known = init is not None or intrinsics is not None
    full_size = (W, H)
    s_work, spacing_px = _working_scale(scan, cam, cfg)
    if s_work < 1.0:  # the rounds on the reduced photo; the result goes back to full resolution below
        gray = _reduce_image(gray, s_work)
        H, W = gray.shape[:2]
        cam = cam.scaled(s_work).copy(width=W, height=H)  # the pixel-centre mapping of _reduce_image
        rep["working_scale"] = s_work
        log.info("locate: the scan's points are %.1f px apart in the %d×%d photo: rounds at %d×%d (×%.3f)",
                 spacing_px, full_size[0], full_size[1], W, H, s_work)
    mcfg = cfg.match if cfg.match is not None else MatchConfig.preset("render", verify="none")
    gcfg = cfg.guided_match if cfg.guided_match is not None else MatchConfig.preset("render_locate", verify="none")
    result = None
    radius = max(cfg.guided_radius_px, 2.0)
    sift_next = True
    for rnd in range(cfg.max_rounds):
        if progress is not None:
            progress(rnd, cfg.max_rounds, f"round {rnd + 1}: render, match, resect")
        rt = time.perf_counter()
        render = render_pinhole(scan, cam, attribute=cfg.attribute, normalize=cfg.normalize, mesh=mesh)
        if render.coverage < 0.01:
            raise RegistrationError(f"round {rnd + 1}: the scan covers {100 * render.coverage:.1f} % of the view "
                                    "from the current pose estimate; give a closer initial pose")
        rimg = render.image_u8
        kind = "sift" if sift_next else "guided"
        edge_dropped = 0
        if sift_next:
            m = match_images(gray, rimg, mask_b=render.mask, config=mcfg)
        else:
            m = guided_match(gray, rimg, lambda p: p, search_radius_px=radius, mask_b=render.mask, config=gcfg,
                             max_points=cfg.guided_points)
            if len(m) < 3 * cfg.resection.min_inliers:  # guidance failed: back to SIFT
                kind = f"sift (guided gave {len(m)})"
                m = match_images(gray, rimg, mask_b=render.mask, config=mcfg)
            elif cfg.edge_clearance_px != 0:
                clear = gcfg.ncc_template // 2 if cfg.edge_clearance_px is None else cfg.edge_clearance_px
                away = clear_of_depth_edges(render, m.pts_b, clear)
                if away.sum() >= 3 * cfg.resection.min_inliers:
                    edge_dropped = int((~away).sum())
                    m = m.subset(away)
        X = render.surface_points(m.pts_b)
        ok = np.isfinite(X).all(axis=1)
        entry = {"round": rnd + 1, "matching": kind, "matches": len(m), "with_3d": int(ok.sum()),
                 "match_reason": m.reason, "near_depth_edges": edge_dropped}
        try:
            r = resect(m.pts_a[ok], X[ok], (W, H), camera=cam if (known or rnd > 0 or result is not None) else None,
                       config=cfg.resection)
        except RegistrationError as e:
            entry["error"] = str(e)
            rep["rounds"].append(entry)
            if result is not None:
                break
            if r0 is not None:  # features fail (e.g. across modalities): the control points' pose stands
                rep["features_failed"] = f"round {rnd + 1} ({kind} matching, {int(ok.sum())} 2D–3D): {e}"
                result = r0
                break
            raise RegistrationError(f"round {rnd + 1} ({kind} matching, {int(ok.sum())} 2D–3D): {e}") from None
        dth, dc = r.camera.pose_error(cam)
        motion = _pixel_motion(cam, r.camera, X[ok][r.inliers])
        entry.update(n_inliers=r.n_inliers, rmse_px=r.rmse_px, moved_deg=dth, moved_m=dc, motion_px=motion,
                     time_s=time.perf_counter() - rt)
        rep["rounds"].append(entry)
        log.info("locate round %d (%s): %d matches, %s; moved %.4f° %.1f mm", rnd + 1, kind, len(m), r.summary(),
                 dth, dc * 1000)
        cam = r.camera
        result = r
        known = True
        sift_next = False
        radius = float(np.clip(2.0 * motion + 2.0, cfg.guided_radius_px, 24.0))
        if motion < cfg.stop_motion_px and kind == "guided":
            rep["converged"] = True
            break
    else:
        rep["converged"] = False
    if s_work < 1.0 and result is not r0:
        result = _unscale_resection(result, s_work, full_size)
    if r0 is not None and result is not r0:
        # features that pass their own checks but contradict the control points (wrong matches that happen
        # to agree with each other) lose to the points the user gave
        e = reprojection_errors(result.camera, r0.points2d[r0.inliers], r0.points3d[r0.inliers])
        med = float(np.nanmedian(e)) if np.isfinite(e).any() else math.inf
        rep["control_points_median_px"] = med
        if not med <= max(cfg.control_threshold_px, 3.0 * r0.rmse_px):
            rep["features_failed"] = (f"the feature pose puts the control points {med:.1f} px (median) from their "
                                      "pixels: kept the control points' pose")
            result = r0
    rep["time_s"] = time.perf_counter() - t0
    result.report["locate"] = rep
    if progress is not None:
        n_run = len(rep["rounds"])  # the bar ends full; the label says how many of the rounds ran
        progress(cfg.max_rounds, cfg.max_rounds, f"done after {n_run} round{'s' if n_run != 1 else ''} "
                 f"(of up to {cfg.max_rounds})")
    return result

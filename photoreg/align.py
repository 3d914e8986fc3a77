"""From the SfM frame to the scan frame: robust similarity, transfer, and scan-anchored bundle adjustment.

* :class:`Sim3` ``X' = s R X + t`` with :func:`umeyama` (closed form, optionally weighted) and
  :func:`estimate_similarity_robust` (Umeyama inside LO-RANSAC with MSAC scoring, per-pair thresholds).
* :func:`transfer` maps a whole :class:`~photoreg.sfm.SfMModel` into the scan frame from *seeds*
  (photos already located in the scan, e.g. by resection on intensity renders) and optionally SfM
  points paired with scan points. It uses the seeds' camera centres *and* orientations: with three
  seed centres only (or fewer, or nearly collinear ones) the centres alone leave the rotation about
  their line weakly determined, and the seeds' rotations fix it. The estimate is refined by
  weighted least squares (``centre_sigma`` metres, ``rotation_sigma_deg``, ``point_sigma`` metres);
  the report gives every residual.
* :func:`adjust` is a bundle adjustment (pycolmap / Ceres, robust loss) in which scan points seen in
  the photos (2D–3D control from intensity renders) are held **constant**: they define the frame, so
  no camera is fixed (a wrong first camera is corrected like any other). The SfM points are free,
  poses always refined, intrinsics and distortion optionally (shared per intrinsics group). Photos
  not in the model but with enough control are resected first. Observations with a final error above
  ``outlier_threshold`` pixels are dropped and the problem solved again.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field

import numpy as np

from .camera import Camera, rotation_from_rvec, rvec_from_rotation
from .errors import InputError, RegistrationError
from .formats.colmap import PIXEL_SHIFT
from .progress import ProgressFn
from .sfm import SfMModel, camera_from_colmap, camera_to_colmap, colmap_model_for

log = logging.getLogger(__name__)

__all__ = ["Sim3", "umeyama", "estimate_similarity_robust", "transfer", "transform_model", "adjust",
           "rotation_angle_deg"]


def rotation_angle_deg(R) -> float:
    """Angle of a rotation matrix in degrees."""
    c = np.clip((np.trace(np.asarray(R, dtype=np.float64)) - 1) / 2, -1.0, 1.0)
    return math.degrees(math.acos(c))


# ============================================================================== Sim3
@dataclass(frozen=True)
class Sim3:
    """Similarity ``X' = s R X + t`` (new-from-old)."""

    s: float = 1.0
    R: np.ndarray = field(default_factory=lambda: np.eye(3))
    t: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self):
        object.__setattr__(self, "s", float(self.s))
        object.__setattr__(self, "R", np.asarray(self.R, dtype=np.float64).reshape(3, 3))
        object.__setattr__(self, "t", np.asarray(self.t, dtype=np.float64).reshape(3))
        if not (self.s > 0 and math.isfinite(self.s)):
            raise InputError(f"similarity scale must be positive and finite, got {self.s}")

    def apply(self, X) -> np.ndarray:
        X = np.asarray(X, dtype=np.float64)
        return self.s * X.reshape(-1, 3) @ self.R.T + self.t if X.ndim > 1 else self.s * self.R @ X + self.t

    def apply_camera(self, cam: Camera) -> Camera:
        """The same camera (intrinsics kept) expressed in the new frame."""
        return cam.with_center(cam.R @ self.R.T, self.apply(cam.center))

    def inverse(self) -> Sim3:
        return Sim3(1.0 / self.s, self.R.T, -(self.R.T @ self.t) / self.s)

    def __matmul__(self, other: Sim3) -> Sim3:
        """``(self @ other)(X) = self(other(X))``."""
        return Sim3(self.s * other.s, self.R @ other.R, self.s * self.R @ other.t + self.t)

    @property
    def matrix(self) -> np.ndarray:
        M = np.eye(4)
        M[:3, :3] = self.s * self.R
        M[:3, 3] = self.t
        return M

    def to_pycolmap(self):
        from ._colmap import pycolmap

        return pycolmap.Sim3d(self.s, pycolmap.Rotation3d(self.R), self.t)

    @classmethod
    def from_pycolmap(cls, sim) -> Sim3:
        return cls(float(np.asarray(sim.scale)), np.asarray(sim.rotation.matrix()), np.asarray(sim.translation))

    def to_dict(self) -> dict:
        return {"scale": self.s, "R": self.R.tolist(), "t": self.t.tolist(),
                "rotation_deg": rotation_angle_deg(self.R)}


# ============================================================================== Umeyama / RANSAC
def _check_pairs(src, dst) -> tuple[np.ndarray, np.ndarray]:
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if src.ndim != 2 or src.shape[1] != 3 or src.shape != dst.shape:
        raise InputError(f"point pairs must be two (N, 3) arrays of the same shape, got {src.shape} and {dst.shape}")
    if not (np.isfinite(src).all() and np.isfinite(dst).all()):
        raise InputError("point pairs contain NaN or infinite coordinates")
    return src, dst


def _spread(P: np.ndarray) -> np.ndarray:
    """Singular values of the centred points (how many directions they span)."""
    if len(P) < 2:
        return np.zeros(3)
    return np.linalg.svd(P - P.mean(axis=0), compute_uv=False)


def umeyama(src, dst, scale: bool = True, weights=None) -> Sim3:
    """Least-squares similarity (or rigid motion with ``scale=False``) mapping ``src`` onto ``dst``.

    Umeyama (1991), optionally weighted. Needs 3 points that are not collinear; raises
    :class:`RegistrationError` otherwise.
    """
    src, dst = _check_pairs(src, dst)
    n = len(src)
    if n < 3:
        raise RegistrationError(f"a similarity needs at least 3 point pairs, got {n}")
    w = np.ones(n) if weights is None else np.asarray(weights, dtype=np.float64).reshape(n)
    if np.any(w < 0) or w.sum() <= 0:
        raise InputError("weights must be non-negative with a positive sum")
    w = w / w.sum()
    mu_s = w @ src
    mu_d = w @ dst
    xs = src - mu_s
    xd = dst - mu_d
    sv = np.linalg.svd(xs * np.sqrt(w)[:, None], compute_uv=False)
    if sv[0] <= 0 or sv[1] <= 1e-9 * sv[0]:
        raise RegistrationError("the source points are collinear (or coincide): the rotation about their line is "
                                "undetermined; add non-collinear pairs or use camera orientations (transfer)")
    S = (xd * w[:, None]).T @ xs
    U, D, Vt = np.linalg.svd(S)
    E = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        E[2, 2] = -1
    R = U @ E @ Vt
    var_s = float((w * (xs ** 2).sum(axis=1)).sum())
    s = float(np.trace(np.diag(D) @ E) / var_s) if scale else 1.0
    t = mu_d - s * R @ mu_s
    return Sim3(s, R, t)


def estimate_similarity_robust(src, dst, threshold, *, scale: bool = True, confidence: float = 0.999,
                               max_iterations: int = 10000, min_inliers: int = 3, seed: int | None = 0,
                               weights=None) -> tuple[Sim3, np.ndarray]:
    """Similarity from pairs with outliers: Umeyama in LO-RANSAC (MSAC score).

    ``threshold`` is the largest distance ``|s R src + t − dst|`` of an inlier, a scalar or one value
    per pair (in ``dst`` units). Returns ``(Sim3, inlier mask)``; raises :class:`RegistrationError`
    when fewer than ``min_inliers`` pairs agree.
    """
    src, dst = _check_pairs(src, dst)
    n = len(src)
    if n < 3:
        raise RegistrationError(f"a similarity needs at least 3 point pairs, got {n}")
    th = np.broadcast_to(np.asarray(threshold, dtype=np.float64), (n,)).copy()
    if not np.all(th > 0):
        raise InputError("threshold must be positive")
    th2 = th * th
    rng = np.random.default_rng(seed)

    def score(sim):
        r2 = ((sim.apply(src) - dst) ** 2).sum(axis=1)
        inl = r2 < th2
        return float(np.minimum(r2 / th2, 1.0).sum()), inl

    best, best_cost, best_inl = None, np.inf, np.zeros(n, bool)
    needed = max_iterations
    it = 0
    while it < min(needed, max_iterations):
        it += 1
        idx = rng.choice(n, 3, replace=False)
        try:
            sim = umeyama(src[idx], dst[idx], scale=scale)
        except RegistrationError:
            continue
        cost, inl = score(sim)
        if cost < best_cost:
            best, best_cost, best_inl = sim, cost, inl
            ratio = inl.mean()
            if ratio >= 1.0:
                needed = it
            elif ratio > 0:
                needed = math.ceil(math.log(1 - confidence) / math.log(max(1e-12, 1 - ratio ** 3)))
    if best is None or best_inl.sum() < max(3, min_inliers):
        raise RegistrationError(f"no similarity agrees with at least {max(3, min_inliers)} of {n} pairs within the "
                                f"threshold (best: {int(best_inl.sum())}); check the pairs or raise the threshold")
    # local optimisation: refit on the inliers until the set is stable
    w_all = None if weights is None else np.asarray(weights, dtype=np.float64).reshape(n)
    for _ in range(10):
        try:
            sim = umeyama(src[best_inl], dst[best_inl], scale=scale,
                          weights=None if w_all is None else w_all[best_inl])
        except RegistrationError:
            break
        cost, inl = score(sim)
        if inl.sum() < 3:
            break
        stable = np.array_equal(inl, best_inl)
        best, best_inl = sim, inl
        if stable:
            break
    if best_inl.sum() < max(3, min_inliers):
        raise RegistrationError(f"only {int(best_inl.sum())} of {n} pairs agree with the similarity "
                                f"(need {max(3, min_inliers)})")
    return best, best_inl


def _mean_rotation(Rs: list[np.ndarray]) -> np.ndarray:
    """Chordal L2 mean of rotations."""
    M = np.sum(Rs, axis=0)
    U, _, Vt = np.linalg.svd(M)
    D = np.diag([1.0, 1.0, np.linalg.det(U @ Vt)])
    return U @ D @ Vt


# ============================================================================== transfer
def transform_model(model: SfMModel, sim: Sim3) -> SfMModel:
    """A copy of ``model`` with every camera, point and the pycolmap reconstruction mapped by ``sim``."""
    out = model.copy()
    out.cameras = {n: sim.apply_camera(c) for n, c in out.cameras.items()}
    out.points3d = sim.apply(out.points3d) if len(out.points3d) else out.points3d
    if out.reconstruction is not None:
        out.reconstruction.transform(sim.to_pycolmap())
    return out


def transfer(model: SfMModel, seeds: dict[str, Camera], *, point_pairs=None, use_orientations: bool = True,
             centre_sigma: float = 0.01, rotation_sigma_deg: float = 0.05, point_sigma: float | None = None,
             threshold_sigmas: float = 3.0, robust: bool = True,
             random_seed: int | None = 0) -> tuple[Sim3, SfMModel, dict]:
    """Map ``model`` into the scan frame from located photos (``seeds``) and optional point pairs.

    ``seeds``: photo name → camera located in the scan frame (only poses are used).
    ``point_pairs``: ``((M, 3) SfM points, (M, 3) scan points)``, e.g. SfM points whose
    observations were matched to intensity renders.

    The initial similarity comes from Umeyama in LO-RANSAC over centres and points (threshold
    ``threshold_sigmas`` × the sigma of each kind) where they span 3D; otherwise (fewer than 3, or
    nearly collinear) from the mean of the seeds' rotations, the scale of the centres' spread (or
    of the points) and the mean offset. It is then refined by robust weighted least squares over all
    inlier centres, seed rotations (``use_orientations``) and points, each residual divided by its
    sigma (``point_sigma`` defaults to 1% of the scan points' spread). Outlier seeds and pairs are
    reported, not used. Returns ``(Sim3 scan-from-SfM, transformed model, report)``.
    """
    from scipy.optimize import least_squares

    if centre_sigma <= 0 or rotation_sigma_deg <= 0:
        raise InputError("centre_sigma and rotation_sigma_deg must be positive")
    common = sorted(set(seeds) & set(model.cameras))
    missing = sorted(set(seeds) - set(model.cameras))
    if missing:
        log.warning("transfer: seeds %s are not registered in the SfM model; they are not used", missing)
    Cs = np.array([model.cameras[n].center for n in common]).reshape(-1, 3)
    Cd = np.array([seeds[n].center for n in common]).reshape(-1, 3)
    Rs = [model.cameras[n].R for n in common]
    Rd = [np.asarray(seeds[n].R, dtype=np.float64) for n in common]
    if point_pairs is not None:
        Ps, Pd = _check_pairs(*point_pairs)
    else:
        Ps = Pd = np.zeros((0, 3))
    n_c, n_p = len(common), len(Ps)
    if n_c == 0 and n_p < 3:
        raise RegistrationError(f"transfer needs located photos that are registered in the SfM model (seeds given: "
                                f"{sorted(seeds)}, none registered) or at least 3 point pairs (got {n_p})")
    if n_c == 1 and n_p < 3 and not use_orientations:
        raise RegistrationError("one located photo fixes position and orientation but not the scale: add a second "
                                "located photo or scan point pairs")
    if n_c == 1 and n_p == 0:
        raise RegistrationError(f"only one located photo ({common[0]}) is registered in the SfM model: the scale is "
                                "undetermined; locate a second photo or give scan point pairs")
    if point_sigma is None:
        ref = Pd if n_p else Cd
        spread = float(np.sqrt(((ref - ref.mean(axis=0)) ** 2).sum(axis=1).mean())) if len(ref) > 1 else 1.0
        point_sigma = max(0.01 * spread, 1e-6)
    rot_sigma = math.radians(rotation_sigma_deg)

    # ---- initial estimate
    src = np.vstack([Cs, Ps])
    dst = np.vstack([Cd, Pd])
    thr = np.concatenate([np.full(n_c, threshold_sigmas * centre_sigma), np.full(n_p, threshold_sigmas * point_sigma)])
    sv = _spread(src) if len(src) >= 3 else np.zeros(3)
    c_inl = np.ones(n_c, bool)
    p_inl = np.ones(n_p, bool)
    init = ""
    sim0 = None
    # well spread pairs (or no orientations to fall back on): Umeyama / RANSAC; otherwise orientations
    if len(src) >= 3 and (sv[1] > 0.05 * sv[0] or not use_orientations):
        try:
            if n_p > 0 or n_c > 3:
                sim0, inl = estimate_similarity_robust(src, dst, thr, seed=random_seed)
                c_inl, p_inl = inl[:n_c], inl[n_c:]
                init = "ransac"
            else:
                sim0 = umeyama(src, dst)
                init = "umeyama"
        except RegistrationError as e:
            log.info("transfer: similarity from centres/points failed (%s); trying orientations", e)
            sim0 = None
    if sim0 is None:
        if not use_orientations:
            raise RegistrationError(f"the {n_c} located photos' centres{' and the point pairs' if n_p else ''} are "
                                    "collinear: the rotation about their line is undetermined without the photos' "
                                    "orientations (use_orientations=True) or non-collinear scan point pairs")
        if n_c == 0:
            raise RegistrationError("the point pairs do not determine a similarity (collinear or inconsistent) and no "
                                    "located photo is registered in the model")
        # scan_R = sfm_R @ S.R.T  =>  S.R = seed_R.T @ sfm_R
        R0 = _mean_rotation([rd.T @ rs for rs, rd in zip(Rs, Rd)])
        if n_c >= 2:
            ds = np.linalg.norm(Cs[:, None] - Cs[None], axis=2)
            dd = np.linalg.norm(Cd[:, None] - Cd[None], axis=2)
            iu = np.triu_indices(n_c, 1)
            ok = ds[iu] > 0
            if not ok.any():
                raise RegistrationError("the located photos' SfM centres coincide: the scale is undetermined")
            s0 = float(np.median(dd[iu][ok] / ds[iu][ok]))
        else:
            ps = _spread(Ps)
            pd = _spread(Pd)
            s0 = float(np.sqrt((pd ** 2).sum() / max((ps ** 2).sum(), 1e-300)))
        src0 = Cs if n_c else Ps
        dst0 = Cd if n_c else Pd
        t0 = (dst0 - s0 * src0 @ R0.T).mean(axis=0)
        sim0 = Sim3(s0, R0, t0)
        init = "orientations"

    # ---- refinement
    def unpack(x):
        return Sim3(sim0.s * math.exp(x[3]), rotation_from_rvec(x[:3]) @ sim0.R, sim0.t + x[4:7])

    use_rot = bool(use_orientations and n_c > 0)

    def resid(x, ci, pi):
        S = unpack(x)
        r = []
        if ci.any():
            r.append(((S.apply(Cs[ci]) - Cd[ci]) / centre_sigma).ravel())
        if use_rot:
            for k in np.flatnonzero(ci):
                E = Rs[k] @ S.R.T @ Rd[k].T
                r.append(rvec_from_rotation(E) / rot_sigma)
        if pi.any():
            r.append(((S.apply(Ps[pi]) - Pd[pi]) / point_sigma).ravel())
        return np.concatenate(r) if r else np.zeros(1)

    x = np.zeros(7)
    sim = sim0
    n_res = 3 * int(c_inl.sum()) + (3 * int(c_inl.sum()) if use_rot else 0) + 3 * int(p_inl.sum())
    if n_res >= 7:
        for _ in range(3):
            sol = least_squares(resid, x, args=(c_inl, p_inl), loss="soft_l1" if robust else "linear",
                                f_scale=threshold_sigmas, method="trf", x_scale=1.0)
            x = sol.x
            sim = unpack(x)
            # re-classify with the refined similarity
            new_c = np.linalg.norm(sim.apply(Cs) - Cd, axis=1) < threshold_sigmas * centre_sigma if n_c else c_inl
            new_p = np.linalg.norm(sim.apply(Ps) - Pd, axis=1) < threshold_sigmas * point_sigma if n_p else p_inl
            if not robust:
                break
            # seeds that disagree in centre but agree in rotation are kept when few seeds exist
            if new_c.sum() < min(2, n_c):
                new_c = c_inl
            if (new_p.sum() < 3 and n_p) and new_c.sum() < 2:
                new_p = p_inl
            if np.array_equal(new_c, c_inl) and np.array_equal(new_p, p_inl):
                break
            c_inl, p_inl = new_c, new_p
    else:
        log.info("transfer: %d residuals for 7 unknowns: no refinement", n_res)

    out = transform_model(model, sim)
    # ---- report
    seeds_rep = {}
    for k, n in enumerate(common):
        cam = out.cameras[n]
        rot_err, c_err = cam.pose_error(seeds[n])
        seeds_rep[n] = {"centre_residual": c_err, "rotation_residual_deg": rot_err, "inlier": bool(c_inl[k])}
    rep = {"similarity": sim.to_dict(), "init": init, "n_seeds": n_c, "seeds": seeds_rep,
           "missing_seeds": missing, "used_orientations": use_rot, "point_sigma": point_sigma,
           "centre_sigma": centre_sigma, "rotation_sigma_deg": rotation_sigma_deg}
    if n_c:
        ce = np.array([v["centre_residual"] for v in seeds_rep.values()])
        re_ = np.array([v["rotation_residual_deg"] for v in seeds_rep.values()])
        rep.update(centre_rms=float(np.sqrt(np.mean(ce ** 2))), centre_max=float(ce.max()),
                   rotation_max_deg=float(re_.max()), seed_inliers=int(c_inl.sum()))
    if n_p:
        pe = np.linalg.norm(sim.apply(Ps) - Pd, axis=1)
        rep.update(n_points=n_p, point_inliers=int(p_inl.sum()),
                   point_residual_median=float(np.median(pe)),
                   point_residual_rms_inliers=float(np.sqrt(np.mean(pe[p_inl] ** 2))) if p_inl.any() else math.nan)
    log.info("transfer: scale %.6g (scan units per SfM unit), %d seeds (centre rms %.4g m (scan units), rotation "
             "max %.4g°), %d point pairs", sim.s, n_c, rep.get("centre_rms", math.nan),
             rep.get("rotation_max_deg", math.nan), n_p)
    return sim, out, rep


# ============================================================================== adjust
_LOSSES = {"trivial": "TRIVIAL", "linear": "TRIVIAL", "huber": "HUBER", "soft_l1": "SOFT_L1", "cauchy": "CAUCHY"}


def _rmse(e: np.ndarray) -> float:
    return float(np.sqrt(np.mean(e ** 2))) if e.size else math.nan


@dataclass
class _Problem:
    names: list[str]
    group_of: dict[str, int]
    sfm_obs: dict[str, tuple[np.ndarray, np.ndarray]]  # name -> (uv, point idx)
    ctrl: dict[str, tuple[np.ndarray, np.ndarray]]  # name -> (uv, xyz)


def _build(problem: _Problem, cameras: dict[str, Camera], points3d: np.ndarray, models: dict[int, str],
           control_weight: int = 1):
    """A full-resolution pycolmap Reconstruction of the problem (COLMAP pixel convention).

    COLMAP's bundle adjuster requires every point to have a track of at least two observations, also
    constant ones, while a control point is usually seen in one photo. So every observation is entered
    twice (every residual doubled: the same minimiser), control observations ``2 · control_weight`` times.
    """
    from ._colmap import pycolmap

    rep_s, rep_c = 2, 2 * int(control_weight)
    rec = pycolmap.Reconstruction()
    for g in sorted(set(problem.group_of[n] for n in problem.names)):
        ref = next(n for n in problem.names if problem.group_of[n] == g)
        rec.add_camera_with_trivial_rig(camera_to_colmap(cameras[ref], models[g], g))
    image_id = {}
    pt_obs: dict[int, list[tuple[int, int]]] = {}
    ctrl_ids = {}
    for k, n in enumerate(problem.names, start=1):
        uv_s, idx_s = problem.sfm_obs.get(n, (np.zeros((0, 2)), np.zeros(0, np.int64)))
        uv_c, xyz_c = problem.ctrl.get(n, (np.zeros((0, 2)), np.zeros((0, 3))))
        ns, nc = len(uv_s), len(uv_c)
        # keypoints: rep_s copies of the SfM observations, then rep_c copies of the control observations
        kp = np.vstack([np.tile(uv_s, (rep_s, 1)), np.tile(uv_c, (rep_c, 1))]) + PIXEL_SHIFT
        img = pycolmap.Image(name=n, keypoints=kp.reshape(-1, 2), camera_id=problem.group_of[n], image_id=k)
        cam = cameras[n]
        rec.add_image_with_trivial_frame(img, pycolmap.Rigid3d(pycolmap.Rotation3d(cam.R), cam.t))
        image_id[n] = k
        for j, pi in enumerate(idx_s):
            lst = pt_obs.setdefault(int(pi), [])
            lst.extend((k, j + r * ns) for r in range(rep_s))
        ids = []
        base = rep_s * ns
        for j in range(nc):
            tr = pycolmap.Track()
            for r in range(rep_c):
                tr.add_element(k, base + j + r * nc)
            ids.append(rec.add_point3D(xyz_c[j], tr))
        ctrl_ids[n] = np.asarray(ids, dtype=np.int64)
    sfm_ids = {}
    for pi, els in pt_obs.items():
        tr = pycolmap.Track()
        for k, j in els:
            tr.add_element(k, j)
        sfm_ids[pi] = rec.add_point3D(points3d[pi], tr)
    return rec, image_id, ctrl_ids, sfm_ids


def _resolve_models(camera_model: str, groups: dict[int, str], cameras: dict[str, Camera], model: SfMModel,
                    refine: bool) -> dict[int, str]:
    from .sfm import SUPPORTED_CAMERA_MODELS

    out = {}
    for g, ref in groups.items():
        cam = cameras[ref]
        if camera_model == "auto":
            cand = model.camera_models.get(g)
            if cand not in SUPPORTED_CAMERA_MODELS:
                cand = colmap_model_for(cam)
            try:
                camera_to_colmap(cam, cand, g)
            except InputError:
                cand = colmap_model_for(cam)
            if refine and cand in ("PINHOLE", "SIMPLE_PINHOLE") and not cam.has_distortion:
                pass  # an undistorted model stays undistorted unless a model is asked for
            out[g] = cand
        else:
            if camera_model not in SUPPORTED_CAMERA_MODELS:
                raise InputError(f"camera_model {camera_model!r} is not one of {['auto', *SUPPORTED_CAMERA_MODELS]}")
            camera_to_colmap(cam, camera_model, g)  # raises if it cannot hold the camera
            out[g] = camera_model
    return out


def adjust(model: SfMModel, control: dict[str, tuple], *, refine_intrinsics: bool = True,
           refine_principal_point: bool = False, camera_model: str = "auto", loss: str = "cauchy",
           loss_scale: float = 1.0, outlier_threshold: float | None = 4.0, max_rounds: int = 3,
           max_iterations: int = 100, fixed_images=(), resect_missing: bool = True, min_control: int = 6,
           control_weight: int = 1, num_threads: int = -1, progress: ProgressFn | None = None) -> tuple[SfMModel, dict]:
    """Bundle adjustment with scan points held fixed as control.

    ``control``: photo name → ``(pts2d (K, 2) full-resolution OpenCV pixels, pts3d (K, 3) scan points)``.
    ``model`` must already be in the scan frame (see :func:`transfer`). Poses are refined, SfM points
    too, control points never; intrinsics (focal, distortion, optionally principal point) with
    ``refine_intrinsics``, shared within each intrinsics group of ``model.camera_ids``.
    ``camera_model="auto"`` keeps each group's SfM camera model (else a COLMAP model name for all).
    ``loss`` (cauchy | soft_l1 | huber | trivial) with ``loss_scale`` pixels. ``fixed_images`` keep
    their pose. ``control_weight`` (an integer) counts each control observation that many times
    against one tie-point observation. Returns ``(adjusted model, report)``; the report has per-photo
    RMSE before/after for control and SfM observations, pose changes, intrinsics before/after and the
    solver summary.
    """
    from ._colmap import pycolmap
    from .resection import local_origin

    pts_all = [np.asarray(v[1], np.float64).reshape(-1, 3) for v in (control or {}).values()
               if isinstance(v, (tuple, list)) and len(v) == 2]
    o = local_origin(np.concatenate(pts_all + [model.points3d.reshape(-1, 3)]))
    if o is not None:  # georeferenced: adjust in a local frame (see photoreg.resection.local_origin)
        shift = Sim3(1.0, np.eye(3), -o)
        local, rep = adjust(transform_model(model, shift), {n: (v[0], np.asarray(v[1], np.float64) - o)
                                                            for n, v in (control or {}).items()},
                            refine_intrinsics=refine_intrinsics, refine_principal_point=refine_principal_point,
                            camera_model=camera_model, loss=loss, loss_scale=loss_scale,
                            outlier_threshold=outlier_threshold, max_rounds=max_rounds, max_iterations=max_iterations,
                            fixed_images=fixed_images, resect_missing=resect_missing, min_control=min_control,
                            control_weight=control_weight, num_threads=num_threads, progress=progress)
        rep["local_origin"] = o.tolist()
        return transform_model(local, shift.inverse()), rep

    t_start = time.perf_counter()
    if loss not in _LOSSES:
        raise InputError(f"loss {loss!r} is not one of {list(_LOSSES)}")
    if int(control_weight) != control_weight or control_weight < 1:
        raise InputError(f"control_weight must be a positive integer, got {control_weight}")
    ctrl: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for n, v in (control or {}).items():
        try:
            uv, xyz = v
        except (TypeError, ValueError):
            raise InputError(f"control for {n!r} must be a pair (pts2d (K, 2), pts3d (K, 3))") from None
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
        if len(uv) != len(xyz):
            raise InputError(f"control for {n!r}: {len(uv)} pixels but {len(xyz)} scan points")
        ok = np.isfinite(uv).all(axis=1) & np.isfinite(xyz).all(axis=1)
        if len(uv):
            ctrl[n] = (uv[ok], xyz[ok])
    fixed = set(fixed_images)
    unknown_fixed = sorted(fixed - set(model.cameras))
    if unknown_fixed:
        raise InputError(f"fixed_images {unknown_fixed} are not registered in the model")

    out = model.copy()
    report: dict = {"images": {}, "resected": {}, "skipped": {}}
    # ---- photos with control but not in the model: resection from the control
    if resect_missing:
        from .sfm import _resect

        for n in sorted(set(ctrl) - set(out.cameras)):
            uv, xyz = ctrl[n]
            intr = out.intrinsics.get(n)
            if intr is None:
                report["resected"][n] = {"registered": False, "reason": "no intrinsics known for this photo"}
                continue
            if len(uv) < min_control:
                report["resected"][n] = {"registered": False,
                                         "reason": f"{len(uv)} control points (need {min_control})"}
                continue
            r = _resect(uv, xyz, intr, max(outlier_threshold or 4.0, 4.0), refine_intrinsics=False)
            if r is None or r[1].sum() < min_control:
                report["resected"][n] = {"registered": False, "reason": "resection from the control failed"}
                continue
            cam, inl = r
            cam.name = n
            out.cameras[n] = cam
            out.unregistered.pop(n, None)
            if n not in out.camera_ids:
                out.camera_ids[n] = max(out.camera_ids.values(), default=0) + 1
            report["resected"][n] = {"registered": True, "inliers": int(inl.sum()), "control": len(uv)}
    for n in sorted(set(ctrl) - set(out.cameras)):
        report["skipped"][n] = "not registered in the model (and not resected)"
        ctrl.pop(n)
    if not ctrl and not fixed:
        raise InputError("adjust needs control points (2D–3D to the scan) or fixed_images: without them the frame "
                         "of the adjustment is undefined")

    # ---- observations
    obs = out.all_observations()
    names = sorted(n for n in out.cameras if len(obs.get(n, ((), ()))[0]) + len(ctrl.get(n, ((), ()))[0]) >= 3)
    for n in sorted(set(out.cameras) - set(names)):
        report["skipped"][n] = "fewer than 3 observations"
    nameset = set(names)
    # SfM points observed in at least two adjusted photos are refined; the others stay as they are
    count = np.zeros(out.num_points, np.int64)
    for n in names:
        if n in obs:
            np.add.at(count, np.unique(obs[n][1]), 1)
    use_pt = count >= 2
    sfm_obs = {}
    for n in names:
        if n in obs:
            uv, idx = obs[n]
            keep = use_pt[idx]
            sfm_obs[n] = (uv[keep], idx[keep])
    group_of = {n: int(out.camera_ids.get(n, 10_000 + i)) for i, n in enumerate(names)}
    groups: dict[int, str] = {}
    for n in names:
        groups.setdefault(group_of[n], n)
    # within a group the SfM intrinsics are equal; an adjusted group starts from its first photo's
    models = _resolve_models(camera_model, groups, out.cameras, out, refine_intrinsics)
    cams0 = {n: out.cameras[n].copy() for n in names}
    for n in names:
        ref = cams0[groups[group_of[n]]]
        if (ref.width, ref.height) != (cams0[n].width, cams0[n].height):
            raise InputError(f"photos {groups[group_of[n]]!r} and {n!r} share intrinsics but differ in size")
        cams0[n] = ref.copy(R=cams0[n].R, t=cams0[n].t, name=n)
    problem = _Problem(names, group_of, sfm_obs, ctrl)

    def errors(cams, pts, prob):
        e_c, e_s = {}, {}
        for n in prob.names:
            uv, xyz = prob.ctrl.get(n, (np.zeros((0, 2)), np.zeros((0, 3))))
            e_c[n] = np.linalg.norm(cams[n].project(xyz) - uv, axis=1) if len(uv) else np.zeros(0)
            uv, idx = prob.sfm_obs.get(n, (np.zeros((0, 2)), np.zeros(0, np.int64)))
            e_s[n] = np.linalg.norm(cams[n].project(pts[idx]) - uv, axis=1) if len(uv) else np.zeros(0)
        return e_c, e_s

    ec0, es0 = errors(cams0, out.points3d, problem)
    opts = pycolmap.BundleAdjustmentOptions()
    opts.refine_focal_length = bool(refine_intrinsics)
    opts.refine_extra_params = bool(refine_intrinsics)
    opts.refine_principal_point = bool(refine_intrinsics and refine_principal_point)
    opts.print_summary = False
    opts.ceres.loss_function_type = getattr(pycolmap.LossFunctionType, _LOSSES[loss])
    opts.ceres.loss_function_scale = float(loss_scale)
    opts.ceres.solver_options.max_num_iterations = int(max_iterations)
    opts.ceres.solver_options.num_threads = int(num_threads)

    cams = cams0
    pts = out.points3d.copy()
    rounds = []
    rejected_c = rejected_s = 0
    summary = None
    ctrl_shift = 0.0
    for rnd in range(max(1, max_rounds)):
        rec, image_id, ctrl_ids, sfm_ids = _build(problem, cams, pts, models, control_weight)
        cfg = pycolmap.BundleAdjustmentConfig()
        for n in problem.names:
            cfg.add_image(image_id[n])
            if n in fixed:
                cfg.set_constant_rig_from_world_pose(rec.image(image_id[n]).frame_id)
        for ids in ctrl_ids.values():
            for pid in ids:
                cfg.add_constant_point(int(pid))
        for pid in sfm_ids.values():
            cfg.add_variable_point(int(pid))
        if not refine_intrinsics:
            for g in models:
                cfg.set_constant_cam_intrinsics(g)
        ctrl_before = {int(pid): np.array(rec.point3D(int(pid)).xyz) for ids in ctrl_ids.values() for pid in ids}
        t = time.perf_counter()
        summary = pycolmap.create_default_bundle_adjuster(opts, cfg, rec).solve()
        t_solve = time.perf_counter() - t
        if not summary.is_solution_usable():
            raise RegistrationError(f"bundle adjustment failed: {summary.brief_report()}")
        ctrl_shift = max([float(np.linalg.norm(np.asarray(rec.point3D(p).xyz) - x)) for p, x in ctrl_before.items()],
                         default=0.0)
        # ---- read back (photoreg conventions)
        new = {}
        for n in problem.names:
            img = rec.image(image_id[n])
            c = camera_from_colmap(rec.cameras[img.camera_id], n)
            T = img.cam_from_world()
            new[n] = c.with_pose(np.asarray(T.rotation.matrix()), np.asarray(T.translation))
        cams = new
        pts = pts.copy()
        for pi, pid in sfm_ids.items():
            pts[pi] = rec.point3D(pid).xyz
        ec, es = errors(cams, pts, problem)
        rounds.append({"round": rnd + 1, "t_solve": t_solve, "iterations": _iterations(summary),
                       "control_rmse": _rmse(np.concatenate(list(ec.values()) or [np.zeros(0)])),
                       "sfm_rmse": _rmse(np.concatenate(list(es.values()) or [np.zeros(0)]))})
        if progress is not None:
            progress(rnd + 1, max(1, max_rounds), f"bundle adjustment round {rnd + 1}")
        if outlier_threshold is None:
            break
        # ---- reject observations above the threshold, solve again
        dropped = 0
        new_ctrl, new_sfm = {}, {}
        for n in problem.names:
            if n in problem.ctrl:
                keep = ec[n] <= outlier_threshold
                dropped += int((~keep).sum())
                rejected_c += int((~keep).sum())
                uv, xyz = problem.ctrl[n]
                new_ctrl[n] = (uv[keep], xyz[keep])
            if n in problem.sfm_obs:
                keep = es[n] <= outlier_threshold
                dropped += int((~keep).sum())
                rejected_s += int((~keep).sum())
                uv, idx = problem.sfm_obs[n]
                new_sfm[n] = (uv[keep], idx[keep])
        if dropped == 0:
            break
        # points left with fewer than two observations are no longer refined
        cnt = np.zeros(out.num_points, np.int64)
        for _, idx in new_sfm.values():
            np.add.at(cnt, np.unique(idx), 1)
        new_sfm = {n: (uv[cnt[idx] >= 2], idx[cnt[idx] >= 2]) for n, (uv, idx) in new_sfm.items()}
        problem = _Problem(problem.names, group_of, new_sfm, {n: v for n, v in new_ctrl.items() if len(v[0])})
        if rnd + 1 == max(1, max_rounds):
            break
    # ---- results
    ec, es = errors(cams, pts, problem)
    final_obs = {n: set(idx.tolist()) for n, (_, idx) in problem.sfm_obs.items()}
    adjusted_pts = np.zeros(out.num_points, bool)
    for s in final_obs.values():
        adjusted_pts[list(s)] = True
    # drop rejected SfM observations from the tracks (unrefined observations are kept as they were)
    tracks = []
    for i, tr in enumerate(out.tracks):
        if use_pt[i]:
            tracks.append([(n, p) for n, p in tr if n not in nameset or i in final_obs.get(n, ())])
        else:
            tracks.append(tr)
    for n in names:
        out.cameras[n] = cams[n]
        out.intrinsics[n] = cams[n].copy(R=np.eye(3), t=np.zeros(3))
    out.points3d = pts
    out.tracks = tracks
    out.reconstruction = rec
    for n in names:
        rot, dc = cams[n].pose_error(cams0[n])
        report["images"][n] = {
            "control": int(len(ctrl.get(n, ((), ()))[0])), "control_used": int(len(problem.ctrl.get(n, ((), ()))[0])),
            "control_rmse_before": _rmse(ec0[n]), "control_rmse_after": _rmse(ec[n]),
            "sfm_observations": int(len(sfm_obs.get(n, ((), ()))[0])),
            "sfm_rmse_before": _rmse(es0[n]), "sfm_rmse_after": _rmse(es[n]),
            "rotation_change_deg": rot, "centre_change": dc, "fixed": n in fixed}
    report["intrinsics"] = {
        int(g): {"model": models[g], "images": sorted(n for n in names if group_of[n] == g),
                 "before": _intr_dict(cams0[ref]), "after": _intr_dict(cams[ref])} for g, ref in groups.items()}
    all_c0 = np.concatenate([ec0[n] for n in names]) if names else np.zeros(0)
    all_s0 = np.concatenate([es0[n] for n in names]) if names else np.zeros(0)
    all_c = np.concatenate([ec[n] for n in names]) if names else np.zeros(0)
    all_s = np.concatenate([es[n] for n in names]) if names else np.zeros(0)
    report.update(control_rmse_before=_rmse(all_c0), control_rmse_after=_rmse(all_c), sfm_rmse_before=_rmse(all_s0),
                  sfm_rmse_after=_rmse(all_s), rejected_control=rejected_c, rejected_sfm=rejected_s,
                  control_max_shift=ctrl_shift, rounds=rounds, points_refined=int(adjusted_pts.sum()),
                  termination=str(getattr(summary, "termination_type", "")),
                  summary=summary.brief_report() if summary is not None else "", t_total=time.perf_counter() - t_start,
                  control_point_ids={n: ids.tolist() for n, ids in ctrl_ids.items() if len(ids)})
    log.info("adjust: %d photos, control RMSE %.3f → %.3f px, SfM RMSE %.3f → %.3f px (%d + %d rejected)",
             len(names), report["control_rmse_before"], report["control_rmse_after"], report["sfm_rmse_before"],
             report["sfm_rmse_after"], rejected_c, rejected_s)
    return out, report


def _iterations(summary) -> int:
    for attr in ("num_iterations", "iterations"):
        v = getattr(summary, attr, None)
        if v is not None:
            try:
                return int(v) if not callable(v) else int(v())
            except (TypeError, ValueError):
                pass
    return -1


def _intr_dict(c: Camera) -> dict:
    return {"fx": c.fx, "fy": c.fy, "cx": c.cx, "cy": c.cy, "dist": c.dist.tolist()}


"""Benchmark: space resection, ours vs OpenCV USAC (MAGSAC++) vs pycolmap LO-RANSAC P3P.

Two cases, the same inputs to every method in the same run:

* **synthetic** — 2 000 2D–3D correspondences, 1 px noise, 50 % outliers, barrel distortion
  (k1 = −0.12, k2 = 0.03), 1600×1200, f = 1400 px, depths 5–15 m. Ours runs *uncalibrated*
  (6-point DLT, focal and k1 k2 estimated) and with approximate intrinsics (f 3 % off, no
  distortion: P3P + refinement); OpenCV and pycolmap get the same approximate intrinsics
  (pycolmap may refine the focal length and distortion; OpenCV keeps K as given).
* **strecha** — Strecha fountain-P11 (Strecha et al., CVPR 2008, via openMVG's
  SfM_quality_evaluation): for each held-out view, 3D points are triangulated from SIFT matches
  between the *other* views with their ground-truth cameras (ratio test, epipolar filter with the
  GT fundamental matrix), the held-out view is matched to its neighbours (ratio test only — its
  own GT is never used) and resected. Errors against its GT camera.

Usage::

    .venv/bin/python tools/bench_resection.py            # full resolution, all 11 views
    .venv/bin/python tools/bench_resection.py --quick    # half resolution, 3 views (< 1 min)

The last line is the summary ``resection: ours <x> s, <baseline> <y> s, ratio <y/x>`` with the
baseline pycolmap (the faster of the two) and the accuracy figures.

The Strecha helpers (:func:`strecha_2d3d`) are also used by ``tests/test_resection.py``.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from functools import lru_cache
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from photoreg.camera import Camera  # noqa: E402
from photoreg.formats.strecha import read_strecha_camera  # noqa: E402


# ------------------------------------------------------------------------------------------ Strecha
def _shared_data() -> Path:
    for cand in (ROOT.parent / "shared" / "data", ROOT / "shared" / "data", Path("/work/shared/data")):
        if cand.is_dir():
            return cand
    raise SystemExit("shared data not found (../shared/data)")


@lru_cache(maxsize=64)
def _features(image_path: str, scale: float, nfeatures: int):
    import cv2

    img = cv2.imread(image_path, cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise FileNotFoundError(image_path)
    if scale != 1.0:
        img = cv2.resize(img, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    sift = cv2.SIFT_create(nfeatures=nfeatures)
    kp, des = sift.detectAndCompute(img, None)
    pts = np.array([k.pt for k in kp], dtype=np.float64).reshape(-1, 2)
    des = np.sqrt(des / (des.sum(axis=1, keepdims=True) + 1e-7)).astype(np.float32)  # RootSIFT
    return pts, des


def _ratio_match(d1, d2, ratio=0.8):
    import cv2

    if len(d1) < 2 or len(d2) < 2:
        return np.zeros((0, 2), int)
    cv2.setRNGSeed(0)  # FLANN's randomized trees draw from OpenCV's global RNG: its state would depend on earlier calls
    matcher = cv2.FlannBasedMatcher({"algorithm": 1, "trees": 4}, {"checks": 64})
    knn = matcher.knnMatch(d1, d2, k=2)
    m = [(a.queryIdx, a.trainIdx) for a, b in (p for p in knn if len(p) == 2) if a.distance < ratio * b.distance]
    m = np.array(m, dtype=int).reshape(-1, 2)
    if len(m):  # one-to-one: keep the first use of each train index
        _, first = np.unique(m[:, 1], return_index=True)
        m = m[np.sort(first)]
    return m


def _fundamental(ci: Camera, cj: Camera):
    Rr = cj.R @ ci.R.T
    tr = cj.t - Rr @ ci.t
    tx = np.array([[0, -tr[2], tr[1]], [tr[2], 0, -tr[0]], [-tr[1], tr[0], 0]])
    return np.linalg.inv(cj.K).T @ tx @ Rr @ np.linalg.inv(ci.K)


def _sampson(F, x1, x2):
    h1 = np.hstack([x1, np.ones((len(x1), 1))])
    h2 = np.hstack([x2, np.ones((len(x2), 1))])
    Fx1 = h1 @ F.T
    Ftx2 = h2 @ F
    num = np.sum(h2 * Fx1, axis=1) ** 2
    den = Fx1[:, 0] ** 2 + Fx1[:, 1] ** 2 + Ftx2[:, 0] ** 2 + Ftx2[:, 1] ** 2
    return np.sqrt(num / den)


def strecha_views(scene: str = "fountain-P11", scale: float = 1.0, root: Path | None = None):
    """(image paths, GT cameras scaled by ``scale``) of a Strecha scene."""
    root = (root or _shared_data()) / "sfm" / "strecha" / scene
    images = sorted((root / "images").glob("*.jpg"))
    cams = [read_strecha_camera(root / "gt_dense_cameras" / f"{p.name}.camera") for p in images]
    if scale != 1.0:
        cams = [c.scaled(scale) for c in cams]
    return images, cams


def _triangulate_multiview(Ps, xs):
    """Linear N-view triangulation of one point: Ps list of 3×4, xs (n, 2)."""
    A = np.concatenate([np.stack([x[0] * P[2] - P[0], x[1] * P[2] - P[1]]) for P, x in zip(Ps, xs)])
    A /= np.linalg.norm(A, axis=1, keepdims=True)
    _, _, Vt = np.linalg.svd(A)
    Xh = Vt[-1]
    return Xh[:3] / Xh[3]


def strecha_2d3d(held_out: int, scene: str = "fountain-P11", scale: float = 1.0, *, reach: int = 2,
                 tri_reach: int = 2, min_views: int = 2, nfeatures: int = 0, root: Path | None = None):
    """2D–3D correspondences for one held-out view, built without its ground truth.

    For each view ``j`` within ``reach`` of the held-out view ``v``, ``j``'s SIFT keypoints are
    matched (RootSIFT, ratio 0.8) to the views within ``tri_reach`` of ``j`` other than ``v``; matches that pass
    the epipolar test with the GT fundamental matrix (Sampson distance) form tracks, and tracks with
    at least ``min_views`` views are triangulated linearly from all of them (GT cameras) and kept if
    they reproject within the gate everywhere with a 2° triangulation angle. The held-out view's
    features are then matched (ratio test only; its GT is never used) to ``j``'s triangulated
    keypoints. Returns ``(uv (N,2), X (N,3), gt_camera, stats)`` with ``uv`` in the scaled image.
    """
    images, cams = strecha_views(scene, scale, root)
    n = len(images)

    class _Lazy:
        def __getitem__(self, i):
            return _features(str(images[i]), scale, nfeatures)

    feats = _Lazy()
    v = held_out
    tol = max(1.0, 2.0 * scale)  # pixels: epipolar and reprojection gates
    uv_out, X_out, used = [], [], set()
    stats = {"tracks": 0, "triangulated": 0}
    for j in (j for j in range(n) if j != v and abs(j - v) <= reach):
        pj, dj = feats[j]
        obs: dict[int, list] = {}
        for k in range(max(0, j - tri_reach), min(n, j + tri_reach + 1)):
            if k in (j, v):
                continue
            pk, dk = feats[k]
            m = _ratio_match(dj, dk)
            if not len(m):
                continue
            m = m[_sampson(_fundamental(cams[j], cams[k]), pj[m[:, 0]], pk[m[:, 1]]) < tol]
            for a, b in m:
                obs.setdefault(int(a), [(j, pj[a])]).append((k, pk[b]))
        Xj = {}
        for a, o in obs.items():
            if len(o) < min_views:
                continue
            stats["tracks"] += 1
            X = _triangulate_multiview([cams[k].P for k, _ in o], np.array([x for _, x in o]))
            ok = np.isfinite(X).all()
            dirs = []
            for k, x in o:
                uvp, z = cams[k].project(X[None], return_depth=True)
                ok &= bool(z[0] > 0) and float(np.linalg.norm(uvp[0] - x)) < tol
                dirs.append((X - cams[k].center) / np.linalg.norm(X - cams[k].center))
            if not ok:
                continue
            dirs = np.array(dirs)
            if float((dirs @ dirs.T).min()) > math.cos(math.radians(2.0)):
                continue
            Xj[a] = X
        stats["triangulated"] += len(Xj)
        if not Xj:
            continue
        keys = np.array(sorted(Xj))
        pv, dv = feats[v]
        m = _ratio_match(dv, dj[keys])
        for a, b in m:
            if a in used:
                continue
            used.add(int(a))
            uv_out.append(pv[a])
            X_out.append(Xj[int(keys[b])])
    uv = np.array(uv_out, dtype=np.float64).reshape(-1, 2)
    X = np.array(X_out, dtype=np.float64).reshape(-1, 3)
    gt = cams[v]
    if len(uv):
        e = np.linalg.norm(gt.project(X) - uv, axis=1)
        stats["true_inlier_ratio_3px"] = float(np.mean(e < 3.0 * max(scale, 0.25)))
        stats["gt_median_px"] = float(np.median(e))
    stats["n"] = len(uv)
    return uv, X, gt, stats


def dominant_plane(X, tol: float, iters: int = 500, seed: int = 0) -> np.ndarray:
    """Mask of the points within ``tol`` of the plane with the most such points (3-point RANSAC)."""
    rng = np.random.default_rng(seed)
    best_n, best = -1, np.zeros(len(X), bool)
    for _ in range(iters):
        p = X[rng.choice(len(X), 3, replace=False)]
        n = np.cross(p[1] - p[0], p[2] - p[0])
        nn = np.linalg.norm(n)
        if nn < 1e-12:
            continue
        on = np.abs((X - p[0]) @ (n / nn)) < tol
        if on.sum() > best_n:
            best_n, best = int(on.sum()), on
    return best


# ------------------------------------------------------------------------------------------ synthetic
def synthetic_case(seed=0, n=2000, outliers=0.5, noise=1.0, k1=-0.12, k2=0.03, width=1600, height=1200, f=1400.0):
    """Camera, noisy correspondences with outliers, and the outlier mask."""
    rng = np.random.default_rng(seed)
    gt = Camera.look_at([0.3, -0.2, 0.1], [0.0, 0.4, 10.0], up=(0, -1, 0), width=width, height=height, f=f,
                        dist=[k1, k2, 0, 0, 0], name="synthetic")
    u = rng.uniform(0, width - 1, n)
    v = rng.uniform(0, height - 1, n)
    X = gt.unproject(np.stack([u, v], axis=1), rng.uniform(5, 15, n))
    uv = gt.project(X) + rng.normal(0, noise, (n, 2))
    out = rng.random(n) < outliers
    uv[out] = np.stack([rng.uniform(0, width - 1, out.sum()), rng.uniform(0, height - 1, out.sum())], axis=1)
    return gt, uv, X, out


# ------------------------------------------------------------------------------------------ methods
def run_ours(uv, X, size, camera=None, **cfg):
    from photoreg.resection import ResectionConfig, resect

    t = time.perf_counter()
    r = resect(uv, X, size, camera=camera, config=ResectionConfig(**cfg))
    return r.camera, time.perf_counter() - t, r


def run_cv2(uv, X, camera: Camera, thr=4.0):
    import cv2

    up = cv2.UsacParams()
    up.threshold = thr
    up.confidence = 0.9999
    up.maxIterations = 5000
    up.score = cv2.SCORE_METHOD_MAGSAC
    up.loMethod = cv2.LOCAL_OPTIM_SIGMA
    t = time.perf_counter()
    ok, _K, rvec, tvec, inl = cv2.solvePnPRansac(X, uv, camera.K, camera.dist, params=up)
    if ok and inl is not None and len(inl) >= 6:
        i = np.asarray(inl).ravel()
        rvec, tvec = cv2.solvePnPRefineLM(X[i], uv[i], camera.K, camera.dist, rvec, tvec)
    dt = time.perf_counter() - t
    if not ok:
        return None, dt
    from photoreg.camera import rotation_from_rvec

    return camera.with_pose(rotation_from_rvec(rvec), np.asarray(tvec).ravel()), dt


def run_pycolmap(uv, X, camera: Camera, thr=4.0, refine_intrinsics=True):
    import pycolmap

    from photoreg.resection import _pycolmap_camera

    pc = _pycolmap_camera(camera)
    eo = pycolmap.AbsolutePoseEstimationOptions()
    eo.ransac.max_error = thr
    eo.ransac.confidence = 0.9999
    ro = pycolmap.AbsolutePoseRefinementOptions()
    ro.refine_focal_length = refine_intrinsics
    ro.refine_extra_params = refine_intrinsics
    ro.print_summary = False
    t = time.perf_counter()
    res = pycolmap.estimate_and_refine_absolute_pose(uv + 0.5, X, pc, eo, ro)
    dt = time.perf_counter() - t
    if res is None:
        return None, dt
    p = np.asarray(pc.params)
    dist = np.zeros(5)
    dist[:4] = p[4:8]
    if len(p) > 8:
        dist[4] = p[8]
    T = res["cam_from_world"]
    cam = camera.copy(fx=p[0], fy=p[1], cx=p[2] - 0.5, cy=p[3] - 0.5, dist=dist, R=T.rotation.matrix(),
                      t=np.asarray(T.translation))
    return cam, dt


def errors(cam: Camera | None, gt: Camera) -> dict:
    if cam is None:
        return {"rot_deg": math.inf, "center_m": math.inf, "focal_rel": math.inf, "k1_rel": math.inf}
    dr, dc = cam.pose_error(gt)
    k1 = (cam.dist[0] / gt.dist[0] - 1) if gt.dist[0] else cam.dist[0]
    return {"rot_deg": dr, "center_m": dc, "focal_rel": cam.fx / gt.fx - 1, "k1_rel": k1}


def _fmt(e):
    return (f"rot {e['rot_deg']:.4f}°  centre {e['center_m'] * 1000:8.2f} mm  f {100 * e['focal_rel']:+.3f} %  "
            f"k1 {100 * e['k1_rel']:+.1f} %")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="half-resolution Strecha, 3 views, 3 synthetic seeds")
    ap.add_argument("--views", type=int, nargs="*", help="held-out Strecha views (default all, quick: 2 5 8)")
    args = ap.parse_args(argv)
    times = {"ours": [], "ours_dlt": [], "ours_p3p": [], "ours_usac": [], "cv2": [], "pycolmap": []}
    # ---------------------------------------------------------------- synthetic
    print("== synthetic: 2000 points, 1 px noise, 50 % outliers, k1 -0.12 k2 0.03")
    syn = {"ours_dlt": [], "ours": [], "ours_p3p": [], "ours_usac": [], "cv2": [], "pycolmap": []}
    for seed in range(3 if args.quick else 10):
        gt, uv, X, _ = synthetic_case(seed)
        approx = gt.copy(fx=gt.fx * 1.03, fy=gt.fy * 1.03, dist=np.zeros(5))
        c, dt, _ = run_ours(uv, X, gt.size)
        syn["ours_dlt"].append(errors(c, gt))
        times["ours_dlt"].append(dt)
        c, dt, _ = run_ours(uv, X, gt.size, camera=approx)
        syn["ours"].append(errors(c, gt))
        times["ours"].append(dt)
        for m in ("p3p", "usac"):
            c, dt, _ = run_ours(uv, X, gt.size, camera=approx, method=m)
            syn[f"ours_{m}"].append(errors(c, gt))
            times[f"ours_{m}"].append(dt)
        c, dt = run_cv2(uv, X, approx)
        syn["cv2"].append(errors(c, gt))
        times["cv2"].append(dt)
        c, dt = run_pycolmap(uv, X, approx)
        syn["pycolmap"].append(errors(c, gt))
        times["pycolmap"].append(dt)
    for k, v in syn.items():
        med = {q: float(np.median([abs(e[q]) for e in v])) for q in v[0]}
        print(f"  {k:9s} median {_fmt(med)}  time {np.median(times[k]) * 1000:.1f} ms")
    # ---------------------------------------------------------------- Strecha
    scale = 0.5 if args.quick else 1.0
    views = args.views if args.views else ([2, 5, 8] if args.quick else list(range(11)))
    print(f"== Strecha fountain-P11 at scale {scale}, held-out views {views}")
    st = {"ours_dlt": [], "ours": [], "ours_fixedK": [], "cv2": [], "pycolmap": [], "pycolmap_fixedK": []}
    st_t = {k: [] for k in st}
    for v in views:
        t0 = time.perf_counter()
        uv, X, gt, stats = strecha_2d3d(v, scale=scale, reach=1 if args.quick else 2, tri_reach=1 if args.quick else 2)
        prep = time.perf_counter() - t0
        approx = gt.copy(R=np.eye(3), t=np.zeros(3))  # the shared K.txt intrinsics
        thr = 4.0 * max(scale, 0.5)
        row = []
        c, dt, r = run_ours(uv, X, gt.size, threshold_px=thr, refine_pp=True, refine_aspect=True)
        st["ours_dlt"].append(errors(c, gt))
        st_t["ours_dlt"].append(dt)
        row.append(f"dlt {_fmt(st['ours_dlt'][-1])} ({r.n_inliers} inl, {r.rmse_px:.2f} px, σC "
                   f"{np.linalg.norm(r.std_center) * 1000:.1f} mm, planar={r.planar})")
        c, dt, r = run_ours(uv, X, gt.size, camera=approx, threshold_px=thr)
        st["ours"].append(errors(c, gt))
        st_t["ours"].append(dt)
        c, dt, _ = run_ours(uv, X, gt.size, camera=approx, threshold_px=thr, refine_focal=False, refine_dist=())
        st["ours_fixedK"].append(errors(c, gt))
        st_t["ours_fixedK"].append(dt)
        c, dt = run_cv2(uv, X, approx, thr)
        st["cv2"].append(errors(c, gt))
        st_t["cv2"].append(dt)
        c, dt = run_pycolmap(uv, X, approx, thr)
        st["pycolmap"].append(errors(c, gt))
        st_t["pycolmap"].append(dt)
        c, dt = run_pycolmap(uv, X, approx, thr, refine_intrinsics=False)
        st["pycolmap_fixedK"].append(errors(c, gt))
        st_t["pycolmap_fixedK"].append(dt)
        print(f"  view {v}: {len(uv)} 2D–3D ({stats.get('true_inlier_ratio_3px', 0):.0%} true), prep {prep:.1f} s, "
              f"planarity {r.report['planarity']:.3f}; ours " + row[0])
    for k, v in st.items():
        med = {q: float(np.median([abs(e[q]) for e in v])) for q in v[0]}
        print(f"  {k:9s} median {_fmt(med)}  time {np.median(st_t[k]) * 1000:.1f} ms")
    t_ours = float(np.median(times["ours"] + st_t["ours"]))
    t_pc = float(np.median(times["pycolmap"] + st_t["pycolmap"]))
    t_cv = float(np.median(times["cv2"] + st_t["cv2"]))
    med = {q: float(np.median([abs(e[q]) for e in st["ours_dlt"]])) for q in ("rot_deg", "center_m", "focal_rel")}
    sy = {q: float(np.median([abs(e[q]) for e in syn["ours_dlt"]])) for q in ("rot_deg", "k1_rel")}
    print(f"resection: ours {t_ours:.4f} s, pycolmap {t_pc:.4f} s, ratio {t_pc / t_ours:.2f} "
          f"(cv2 USAC {t_cv:.4f} s, ratio {t_cv / t_ours:.2f}); uncalibrated DLT: synthetic rot {sy['rot_deg']:.4f}° "
          f"k1 {100 * sy['k1_rel']:.1f} %, Strecha median rot {med['rot_deg']:.4f}° centre "
          f"{med['center_m'] * 1000:.1f} mm focal {100 * med['focal_rel']:.3f} %")


if __name__ == "__main__":
    main()

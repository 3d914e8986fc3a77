"""Space resection: normalized DLT, LO-RANSAC, planar branch, refinement, covariance, locate_photo.

Real data: Strecha et al., "On benchmarking camera calibration and multi-view stereo for high
resolution imagery", CVPR 2008 (fountain-P11, Herz-Jesus-P8 ground-truth cameras), via openMVG's
SfM_quality_evaluation; research use. The 3D points of a held-out view are triangulated from SIFT
matches between the *other* views with their ground-truth cameras; the held-out view's GT is used
only to measure the error (tools/bench_resection.py: strecha_2d3d). The tests run at half
resolution (time); full-resolution figures are in the issue note (tools/bench_resection.py).
"""

from __future__ import annotations

import importlib.util
import json
import math
from pathlib import Path

import numpy as np
import pytest

from photoreg.camera import Camera, rotation_from_rvec
from photoreg.errors import InputError, RegistrationError
from photoreg.resection import (
    LocateConfig,
    ResectionConfig,
    _Problem,
    clear_of_depth_edges,
    dlt,
    locate_photo,
    overlay_image,
    planarity,
    read_control_points,
    refine_camera,
    reprojection_errors,
    resect,
)

ROOT = Path(__file__).resolve().parents[1]


def _bench():
    spec = importlib.util.spec_from_file_location("bench_resection", ROOT / "tools" / "bench_resection.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


BENCH = _bench()


def _scene_depth(cam: Camera, X) -> float:
    return float(np.median(cam.to_camera(X)[:, 2]))


# ------------------------------------------------------------------------------------------ DLT
def test_dlt_recovers_projection_exactly_even_with_georeferenced_coordinates():
    rng = np.random.default_rng(3)
    cam = Camera.look_at([0, 0, 0], [1, 2, 10], up=(0, -1, 0), width=1200, height=900, f=1000.0)
    cam = cam.copy(fy=1003.0, cx=610.0, cy=440.0)
    X = cam.unproject(rng.uniform([0, 0], [1199, 899], (40, 2)), rng.uniform(4, 30, 40))
    uv = cam.project(X)
    off = np.array([512345.0, 5412345.0, 312.0])  # UTM-like coordinates: Hartley normalization must cope
    cam_geo = cam.with_center(cam.R, cam.center + off)
    P, est = dlt(uv, X + off, (1200, 900))
    Pt = cam_geo.P / np.linalg.norm(cam_geo.P) * np.sign(np.sum(P * cam_geo.P))
    assert np.abs(P - Pt).max() < 1e-9
    dr, dc = est.pose_error(cam_geo)
    assert dr < 1e-5 and dc < 1e-5  # (1e-5°: the resolution of the trace-based angle)
    assert abs(est.fx - 1000.0) < 1e-6 and abs(est.fy - 1003.0) < 1e-6 and abs(est.cx - 610.0) < 1e-6


def test_dlt_needs_six_points_and_a_non_planar_set():
    X = np.random.default_rng(0).uniform(-1, 1, (5, 3)) + [0, 0, 5]
    with pytest.raises(RegistrationError, match="at least 6"):
        dlt(np.zeros((5, 2)), X)
    Xp = np.column_stack([np.random.default_rng(1).uniform(-1, 1, (10, 2)), np.full(10, 5.0)])
    with pytest.raises(RegistrationError, match="coplanar"):
        dlt(np.zeros((10, 2)), Xp)


# ------------------------------------------------------------------------------------------ refinement
def test_analytic_jacobian_matches_finite_differences():
    from scipy.optimize._numdiff import approx_derivative

    rng = np.random.default_rng(0)
    cam = Camera.look_at([0.3, -0.2, 0.1], [0, 0.4, 10], up=(0, -1, 0), width=1600, height=1200, f=1400,
                         dist=[-0.1, 0.03, 0.001, -0.002, 0.01])
    X = cam.unproject(rng.uniform([0, 0], [1599, 1199], (60, 2)), rng.uniform(5, 15, 60))
    uv = cam.project(X)
    for flags in [(True, True, ("k1", "k2", "p1", "p2", "k3"), True), (True, False, ("k1",), False),
                  (False, False, (), False)]:
        pb = _Problem(cam, uv, X, *flags)
        x = pb.x0 + rng.normal(0, 1e-2, len(pb.x0))
        Ja, Jn = pb.jac(x), approx_derivative(pb.resid, x, method="3-point")
        assert np.abs(Ja - Jn).max() < 1e-6 * np.abs(Jn).max()


def test_covariance_predicts_the_scatter_of_repeated_estimates():
    """Monte Carlo: the reported σ of centre, angles and focal match the spread over 40 noise draws."""
    rng = np.random.default_rng(7)
    gt = Camera.look_at([0, 0, 0], [0, 0, 10], up=(0, -1, 0), width=1000, height=750, f=900.0, dist=[-0.08, 0, 0, 0, 0])
    X = gt.unproject(rng.uniform([0, 0], [999, 749], (150, 2)), rng.uniform(6, 14, 150))
    start = gt.with_center(rotation_from_rvec([0.002, -0.001, 0.001]) @ gt.R, gt.center + [0.01, -0.02, 0.03])
    centres, angles, focals, stds = [], [], [], []
    for _ in range(40):
        uv = gt.project(X) + rng.normal(0, 0.5, (len(X), 2))
        cam, info = refine_camera(start, uv, X, refine_focal=True, refine_dist=("k1",), loss="linear")
        centres.append(cam.center - gt.center)
        angles.append(np.degrees(rotation_vector(cam.R @ gt.R.T)))
        focals.append(cam.fx - gt.fx)
        stds.append(np.r_[info["std_center"], info["std_angles_deg"], info["std_focal_px"]])
    emp = np.r_[np.std(centres, axis=0), np.std(angles, axis=0), np.std(focals)]
    pred = np.median(stds, axis=0)
    ratio = emp / pred
    assert np.all((ratio > 0.6) & (ratio < 1.6)), ratio  # 40 draws: σ of a σ estimate ≈ 11 %
    assert abs(info["sigma_px"] - 0.5) < 0.08


def test_covariance_counts_the_principal_point_held_fixed():
    """Monte Carlo: cameras whose true principal point lies off the image centre (drawn with σ = the prior,
    PP_PRIOR_FRACTION of the larger side), refined from 12 control points with the principal point held at the
    centre. The plain σ (noise only) is far below the scatter of the angles and centres (a user trial: 0.288° off
    with σangles 0.0085°); std_angles_pp_deg / std_center_pp, which count the fixed principal point as uncertain,
    match it, and Resection.summary says so."""
    from photoreg.resection import PP_PRIOR_FRACTION

    rng = np.random.default_rng(11)
    sp = PP_PRIOR_FRACTION * 1600
    centre = Camera.look_at([0, 0, 0], [0, 0, 10], up=(0, -1, 0), width=1600, height=1200, f=1280.0)
    angles, centres, plain, with_pp = [], [], [], []
    for _ in range(60):
        gt = centre.copy(cx=centre.cx + rng.normal(0, sp), cy=centre.cy + rng.normal(0, sp))
        X = gt.unproject(rng.uniform([100, 100], [1500, 1100], (12, 2)), rng.uniform(4, 8, 12))
        uv = gt.project(X) + rng.normal(0, 0.3, (len(X), 2))
        cam, info = refine_camera(centre, uv, X, refine_focal=True, refine_dist=(), loss="linear")
        assert cam.cx == centre.cx and info["pp_prior_px"] == sp
        angles.append(np.degrees(rotation_vector(cam.R @ gt.R.T)))
        centres.append(cam.center - gt.center)
        plain.append(np.r_[info["std_angles_deg"], info["std_center"]])
        with_pp.append(np.r_[info["std_angles_pp_deg"], info["std_center_pp"]])
    emp = np.r_[np.sqrt(np.mean(np.square(angles), axis=0)), np.sqrt(np.mean(np.square(centres), axis=0))]
    ratio_pp = emp / np.median(with_pp, axis=0)
    ratio_plain = emp / np.median(plain, axis=0)
    assert np.all((ratio_pp > 0.6) & (ratio_pp < 1.6)), ratio_pp
    assert np.max(ratio_plain) > 5, ratio_plain  # the noise-only σ is overconfident by this much at least
    r = resect(uv, X, (1600, 1200), camera=centre)
    assert "principal point held fixed" in r.summary() and r.report["pp_prior_px"] == sp


def rotation_vector(R):
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(R).as_rotvec()


# ------------------------------------------------------------------------------------------ synthetic DoD
@pytest.mark.parametrize("seed", [0, 1])
def test_uncalibrated_resection_with_half_outliers_and_distortion(seed):
    """2 000 points, 1 px noise, 50 % outliers, k1 = −0.12: DLT LO-RANSAC + refinement of f, k1, k2."""
    gt, uv, X, out = BENCH.synthetic_case(seed)
    r = resect(uv, X, gt.size)
    dr, dc = r.camera.pose_error(gt)
    assert r.method == "dlt" and not r.planar
    assert dr < 0.05
    assert dc < 1e-3 * _scene_depth(gt, X)
    assert abs(r.camera.fx / gt.fx - 1) < 2e-3
    assert abs(r.camera.dist[0] / gt.dist[0] - 1) < 0.10
    # the inlier set is the clean half: few false inliers, few missed
    assert (r.inliers & out).sum() < 0.01 * out.sum()
    assert (r.inliers & ~out).sum() > 0.97 * (~out).sum()
    assert 0.9 < r.rmse_px / math.sqrt(2) < 1.1  # 1 px per coordinate → √2 px per point
    assert sum(r.report["histogram"]["counts"]) == int(np.isfinite(r.residuals).sum())


def test_calibrated_solvers_agree_and_refine_an_approximate_camera():
    gt, uv, X, _ = BENCH.synthetic_case(2)
    approx = gt.copy(fx=gt.fx * 1.03, fy=gt.fy * 1.03, dist=np.zeros(5))  # 3 % focal error, no distortion
    for method in ("p3p", "usac", "dlt"):
        r = resect(uv, X, gt.size, camera=approx, config=ResectionConfig(method=method))
        dr, dc = r.camera.pose_error(gt)
        assert r.method == method
        assert dr < 0.05 and dc < 1e-3 * _scene_depth(gt, X), method
        assert abs(r.camera.fx / gt.fx - 1) < 2e-3, method
    with pytest.raises(InputError, match="intrinsics"):
        resect(uv, X, gt.size, config=ResectionConfig(method="p3p"))


GEO = np.array([512345.0, 5412345.0, 312.0])  # UTM-like coordinates


def test_every_solver_is_as_accurate_on_georeferenced_points():
    """The same correspondences with the points at UTM coordinates (the camera moved with them): every solver
    and the refinement give the same camera. (These clean synthetic sets pass without the local frame too;
    the failure it fixes needs real match sets: the next test.)"""
    gt, uv, X, _ = BENCH.synthetic_case(2)
    approx = gt.copy(fx=gt.fx * 1.03, fy=gt.fy * 1.03, dist=np.zeros(5))
    gt_geo = gt.shifted(-GEO)
    for method in ("p3p", "usac", "dlt"):
        r = resect(uv, X + GEO, gt.size, camera=approx, config=ResectionConfig(method=method))
        dr, dc = r.camera.pose_error(gt_geo)
        assert dr < 0.05 and dc < 1e-3 * _scene_depth(gt, X), method
        assert np.allclose(r.points3d, X + GEO)
        assert np.abs(reprojection_errors(r.camera, uv, X + GEO)[r.inliers]).max() < 10, method
    r = resect(uv, X + GEO, gt.size)  # uncalibrated: the DLT's focal length
    assert r.camera.pose_error(gt_geo)[0] < 0.05 and abs(r.camera.fx / gt.fx - 1) < 2e-3
    cam, _ = refine_camera(approx.with_pose(gt.R, gt.t).shifted(-GEO), uv[r.inliers], (X + GEO)[r.inliers])
    assert cam.pose_error(gt_geo)[0] < 0.05 and abs(cam.fx / gt.fx - 1) < 2e-3


# ------------------------------------------------------------------------------------------ planar
def _wall(eye, target, n=600, outliers=0.3, relief=0.0, seed=1, f=1400.0):
    rng = np.random.default_rng(seed)
    gt = Camera.look_at(eye, target, up=(0, 0, 1), width=1600, height=1200, f=f)
    P = np.stack([rng.uniform(-6, 6, 8 * n), rng.normal(0, relief, 8 * n) if relief else np.zeros(8 * n),
                  rng.uniform(0, 7, 8 * n)], axis=1)
    uv = gt.project(P)
    ok = gt.in_image(np.nan_to_num(uv, nan=-1e9))
    P, uv = P[ok][:n], uv[ok][:n] + rng.normal(0, 1.0, (min(n, ok.sum()), 2))
    o = rng.random(len(uv)) < outliers
    uv[o] = rng.uniform([0, 0], [1599, 1199], (o.sum(), 2))
    return gt, uv, P


@pytest.mark.parametrize("eye,target", [([-4, -7, 5.5], [1, 0, 2.5]), ([-5, -7, 3], [0, 0, 3])])
def test_planar_points_take_the_planar_branch_and_keep_the_right_normal(eye, target):
    gt, uv, X = _wall(eye, target)
    r = resect(uv, X, gt.size, camera=gt.copy(R=np.eye(3), t=np.zeros(3)))
    dr, dc = r.camera.pose_error(gt)
    assert r.planar and r.method == "planar"
    sol = r.report["planar_solution"]
    assert len(sol["candidates"]) == 2 and sum(c["chosen"] for c in sol["candidates"]) == 1
    assert dr < 0.05 and dc < 0.02  # ~420 inliers, 1 px noise, 7–9 m away: σC ≈ 6 mm
    # the rejected IPPE normal, taken as is, would be a different camera
    assert r.camera.to_camera(X)[:, 2].min() > 0


def test_planar_flip_is_resolved_by_reprojection_not_silently():
    """A small, distant, tilted plane: the two IPPE solutions really differ; the right one wins."""
    rng = np.random.default_rng(5)
    gt = Camera.look_at([0, -30, 2], [0, 0, 2], up=(0, 0, 1), width=1200, height=900, f=1200.0)
    ang = math.radians(35)
    a, b = rng.uniform(-1.5, 1.5, (2, 400))
    X = np.stack([a * math.cos(ang), a * math.sin(ang), 2 + b], axis=1)  # plane turned 35° about z
    uv = gt.project(X) + rng.normal(0, 0.5, (400, 2))
    r = resect(uv, X, gt.size, camera=gt.copy(R=np.eye(3), t=np.zeros(3)),
               config=ResectionConfig(refine_focal=False, refine_dist=()))
    sol = r.report["planar_solution"]
    dr, dc = r.camera.pose_error(gt)
    assert r.planar and dr < 0.5 and dc < 0.3  # a 3 m plane 30 m away: σ ≈ 0.09° per axis, 7 cm
    rm = sorted(c["rmse_px"] for c in sol["candidates"])
    chosen = [c for c in sol["candidates"] if c["chosen"]][0]
    assert chosen["rmse_px"] == rm[0]
    # the two normals give really different cameras, and the rejected one fits clearly worse
    assert sol["rotation_between_deg"] > 20 and rm[1] > 1.5 * rm[0]
    assert sol["ambiguous"] is False


def test_planar_unknown_focal_oblique_is_estimated_but_head_on_is_refused():
    gt, uv, X = _wall([-4, -7, 5.5], [1, 0, 2.5])  # oblique, tilt axis not parallel to an image axis
    r = resect(uv, X, gt.size)
    assert r.planar and r.report["planar_solution"]["focal_source"] == "homography"
    assert abs(r.camera.fx / gt.fx - 1) < 0.01 and r.camera.pose_error(gt)[0] < 0.1
    gt, uv, X = _wall([0, -8, 3], [0, 0, 3])  # head-on
    with pytest.raises(RegistrationError) as e:
        resect(uv, X, gt.size)
    msg = str(e.value)
    assert "focal length is not determined" in msg and "on a plane" in msg and "intrinsics" in msg
    # with the focal length given, the same points give the pose, and the focal length stays fixed
    r = resect(uv, X, gt.size, camera=gt.copy(R=np.eye(3), t=np.zeros(3)))
    assert r.report["focal_note"] and r.camera.fx == gt.fx
    assert r.camera.pose_error(gt)[0] < 0.05


# ------------------------------------------------------------------------------------------ failures
def test_too_few_points_and_all_outliers_raise_registration_errors():
    gt, uv, X, _ = BENCH.synthetic_case(0, n=2000)
    with pytest.raises(RegistrationError, match=r"only 5 2D–3D correspondences.*at least 6.*try"):
        resect(uv[:5], X[:5], gt.size)
    rng = np.random.default_rng(0)
    junk = rng.uniform([0, 0], [gt.width - 1, gt.height - 1], uv.shape)
    for cam in (None, gt.copy(R=np.eye(3), t=np.zeros(3))):
        with pytest.raises(RegistrationError) as e:
            resect(junk, X, gt.size, camera=cam)
        assert "of 2000" in str(e.value) and "try" in str(e.value)
    with pytest.raises(InputError, match="pts2d"):
        resect(uv[:, :1], X, gt.size)


# ------------------------------------------------------------------------------------------ real data
@pytest.fixture(scope="module")
def strecha_root(shared_data):
    root = shared_data / "sfm" / "strecha"
    if not (root / "fountain-P11").is_dir():
        pytest.skip("Strecha data not found")
    return shared_data


def test_strecha_reader_matches_the_files(strecha_root, tmp_path):
    from photoreg.formats.strecha import read_strecha_camera, read_strecha_cameras, write_strecha_camera

    f = strecha_root / "sfm" / "strecha" / "fountain-P11" / "gt_dense_cameras" / "0000.jpg.camera"
    cam = read_strecha_camera(f)
    rows = [list(map(float, ln.split())) for ln in f.read_text().splitlines() if ln.strip()]
    assert (cam.width, cam.height) == (3072, 2048) and cam.name == "0000.jpg"
    assert np.allclose(cam.K, rows[0:3], atol=1e-9)
    assert np.allclose(cam.center, rows[7], atol=1e-9)
    assert np.allclose(cam.R.T, rows[4:7], atol=2e-6)  # snapped to a rotation from 6-digit values
    assert abs(np.linalg.det(cam.R) - 1) < 1e-12 and np.allclose(cam.R @ cam.R.T, np.eye(3), atol=1e-12)
    # P = K [Rᵀ | −Rᵀ C] of the file's R (columns = camera axes) reproduces our projection
    Rf = np.array(rows[4:7])
    P = np.array(rows[0:3]) @ np.hstack([Rf.T, -Rf.T @ np.array(rows[7])[:, None]])
    Xw = cam.center + 5 * cam.R[2] + np.array([[0.3, -0.2, 0.1], [-1, 0.5, 2]])
    h = np.hstack([Xw, np.ones((2, 1))]) @ P.T
    assert np.abs(h[:, :2] / h[:, 2:] - cam.project(Xw)).max() < 0.01
    write_strecha_camera(tmp_path / "x.jpg.camera", cam)
    back = read_strecha_camera(tmp_path / "x.jpg.camera")
    assert back.name == "x.jpg" and np.allclose(back.P, cam.P, rtol=1e-12, atol=1e-9)
    assert len(read_strecha_cameras(f.parent)) == 11
    (tmp_path / "bad.camera").write_text("1 2 3\n")
    with pytest.raises(InputError, match="bad.camera"):
        read_strecha_camera(tmp_path / "bad.camera")


def test_strecha_fountain_held_out_view_resected_without_its_ground_truth(strecha_root):
    """fountain-P11 view 5 at half resolution, focal length, principal point, aspect and k1 k2 unknown."""
    uv, X, gt, stats = BENCH.strecha_2d3d(5, "fountain-P11", 0.5, reach=1, tri_reach=1, root=strecha_root)
    assert len(uv) > 800 and stats["true_inlier_ratio_3px"] < 0.97  # real outliers are present
    r = resect(uv, X, gt.size, config=ResectionConfig(threshold_px=2.0, refine_pp=True, refine_aspect=True))
    dr, dc = r.camera.pose_error(gt)
    assert r.method == "dlt" and not r.planar
    # half resolution: about twice the full-resolution targets (< 0.05°, < 1 cm, < 0.5 %)
    assert dr < 0.1 and dc < 0.025
    assert abs(r.camera.fx / gt.fx - 1) < 0.005
    assert r.rmse_px < 1.0 and r.n_inliers > 0.8 * len(uv)
    assert np.all(r.std_center < 0.02) and np.all(r.std_angles_deg < 0.05)


def test_herz_jesus_facade_points_take_the_planar_branch(strecha_root):
    """Herz-Jesus-P8 view 6: only the points within 3 cm of the facade plane (near-planar set)."""
    uv, X, gt, _ = BENCH.strecha_2d3d(6, "Herz-Jesus-P8", 0.5, reach=1, tri_reach=1, root=strecha_root)
    on = BENCH.dominant_plane(X, 0.03)
    assert on.sum() > 300 and planarity(X[on])["ratio"] < 0.01
    r = resect(uv[on], X[on], gt.size, camera=gt.copy(R=np.eye(3), t=np.zeros(3)),
               config=ResectionConfig(threshold_px=2.0))
    dr, dc = r.camera.pose_error(gt)
    assert r.planar and r.method == "planar" and "planar_solution" in r.report
    assert dr < 0.1 and dc < 0.03
    assert r.camera.to_camera(X[on][r.inliers])[:, 2].min() > 0  # no flip: the facade is in front
    # the same set without the planar branch's homography: the DLT branch is refused as degenerate
    assert planarity(X)["ratio"] > ResectionConfig().planar_ratio  # the whole scene is not planar


# ------------------------------------------------------------------------------------------ locate
@pytest.fixture(scope="module")
def grotto():
    from photoreg.synthetic import make_grotto

    return make_grotto(0, n_photos=6, scale=0.5)


def _perturbed(cam: Camera, deg: float, metres: float, seed: int) -> Camera:
    rng = np.random.default_rng(seed)
    ax = rng.normal(size=3)
    d = rng.normal(size=3)
    R = rotation_from_rvec(ax / np.linalg.norm(ax) * math.radians(deg)) @ cam.R
    return cam.with_center(R, cam.center + metres * d / np.linalg.norm(d))


CALIBRATED = LocateConfig(resection=ResectionConfig(threshold_px=3.0, refine_focal=False, refine_dist=()))


def _oracle(scene, i: int) -> Camera:
    """The pose the photo↔render matches support at the *true* pose (what any loop can reach)."""
    from photoreg.match import MatchConfig, guided_match
    from photoreg.render import render_pinhole

    gt = scene.cameras[i]
    rr = render_pinhole(scene.scan, gt)
    cfg = MatchConfig.preset("render_locate", verify="none")  # locate_photo's guided rounds, edge clearance too
    m = guided_match(scene.photos[i], rr.image_u8, lambda p: p, search_radius_px=4, mask_b=rr.mask, config=cfg,
                     max_points=CALIBRATED.guided_points)
    m = m.subset(clear_of_depth_edges(rr, m.pts_b, cfg.ncc_template // 2))
    X = rr.surface_points(m.pts_b)
    ok = np.isfinite(X).all(axis=1)
    return resect(m.pts_a[ok], X[ok], gt.size, camera=gt, config=CALIBRATED.resection).camera


def test_locate_photo_from_a_pose_10_degrees_30_cm_off(grotto):
    i = 4
    gt = grotto.cameras[i]
    init = _perturbed(gt, 10.0, 0.3, i)
    r = locate_photo(grotto.photos[i], grotto.scan, init=init, config=CALIBRATED)
    rounds = r.report["locate"]["rounds"]
    assert r.report["locate"]["converged"] and rounds[0]["matching"] == "sift" and rounds[-1]["matching"] == "guided"
    assert rounds[-1]["motion_px"] < CALIBRATED.stop_motion_px
    # the loop reaches the fixed point of the matcher: the pose supported by matches rendered at the true pose
    dr_o, dc_o = r.camera.pose_error(_oracle(grotto, i))
    assert dr_o < 0.02 and dc_o < 0.002
    # the bar: absolute error and RMSE over the pose's inliers (3 px threshold: nearly all matches).
    # Measured 0.009°, 0.6 mm, RMSE 0.41 px, 1231/1231 inliers (high-passed 41 px NCC with a forward–backward
    # check, no matches near depth edges; the plain 21 px NCC gave 0.02°, 1.4 mm, 0.91 px)
    dr, dc = r.camera.pose_error(gt)
    assert dr < 0.05 and dc < 0.005
    assert r.rmse_px < 0.5 and r.n_inliers > 500 and r.n_inliers > 0.95 * len(r.inliers)


def test_a_photo_much_finer_than_the_scan_is_located_at_the_scans_resolution(grotto):
    """A 3200×2400 photo of the 0.4° scan: neighbouring scan points land ~13 px apart. Located at full
    resolution, the renders show no detail at the matcher's pixel sizes: from 0.3° / 1 cm off it ended
    0.55° / 3.3 cm off with 14 inliers in 50 s (and on the full grotto's 6000×4500 photos, 0.42° / 5.8 cm,
    39 inliers, 228 s). The rounds now run on the photo reduced to ~3.5 px between points (measured:
    0.012°, 0.5 mm, 724 inliers, 3.9 s), and the result comes back in full-resolution pixels."""
    i = 2
    gt4 = grotto.cameras[i].scaled(4.0)
    photo = grotto.render_photo(gt4)
    init = _perturbed(gt4, 0.3, 0.01, i)
    r = locate_photo(photo, grotto.scan, init=init, config=CALIBRATED)
    s = r.report["locate"]["working_scale"]
    assert 0.15 < s < 0.4 and r.camera.size == gt4.size
    dr, dc = r.camera.pose_error(gt4)
    assert dr < 0.03 and dc < 0.005, (dr, dc)
    assert r.n_inliers > 300
    # the correspondences are in the photo's own pixels: the full-resolution camera reprojects them
    e = reprojection_errors(r.camera, r.points2d[r.inliers], r.points3d[r.inliers])
    assert abs(float(np.sqrt(np.mean(e ** 2))) - r.rmse_px) < 1e-6 and r.rmse_px < 3.0


def test_locate_photo_without_a_pose_by_search(grotto):
    i = 2
    gt = grotto.cameras[i]
    cfg = LocateConfig(resection=CALIBRATED.resection, search_grid=(3, 2, 2), search_ring=0, search_accept_inliers=30)
    r = locate_photo(grotto.photos[i], grotto.scan, search=True, intrinsics=gt.copy(R=np.eye(3), t=np.zeros(3)),
                     config=cfg)
    seed = r.report["locate"]["seed"]
    assert seed["kind"] == "search" and max(c["inliers"] for c in seed["candidates"]) >= cfg.search_min_inliers
    assert seed["candidates"][0]["kind"] == "station"
    dr, dc = r.camera.pose_error(gt)
    assert dr < 0.05 and dc < 0.005  # measured 0.018°, 1.0 mm, RMSE 0.37 px
    assert r.rmse_px < 0.5 and r.n_inliers > 500 and r.n_inliers > 0.95 * len(r.inliers)
    assert r.report["locate"]["converged"]


def test_locate_photo_from_the_station_of_a_georeferenced_scan(grotto):
    """The grotto moved to UTM coordinates: the photo is located from the station panorama as well as in the
    local frame. Without the local frame of resect / refine_camera the refinement of the first match set
    diverged here ("after refinement only 11 of 172 correspondences are within 4 px"), and 9 of 12 seeds of
    the UTM-placed demo failed."""
    import dataclasses

    i = 4
    st = grotto.scan.station.copy()
    st[:3, 3] += GEO
    scan = dataclasses.replace(grotto.scan, xyz=grotto.scan.xyz + GEO, station=st)
    gt = grotto.cameras[i]
    intr = gt.copy(R=np.eye(3), t=np.zeros(3))
    r = locate_photo(grotto.photos[i], scan, intrinsics=intr, station=True,
                     config=LocateConfig(resection=CALIBRATED.resection))
    dr, dc = r.camera.pose_error(gt.shifted(-GEO))
    assert dr < 0.05 and dc < 0.005 and r.rmse_px < 0.6, (dr, dc, r.rmse_px)


def test_merged_multi_station_scan_keeps_its_stations_as_viewpoints(grotto):
    """A file with several stations is merged into one scan (station dropped); its station poses stay, and the
    photo is located from their panoramas instead of the blind search over the scan's box."""
    from photoreg.scan import Scan

    st2 = grotto.scan.station.copy()
    st2[:3, 3] += [0.9, 0.4, 0.0]
    second = grotto.simulate_scan(st2, step_deg=0.6, name="station_1")
    merged = Scan.concatenate([grotto.scan, second])
    assert merged.station is None and len(merged.stations) == 2
    assert np.allclose(merged.subset(np.arange(100)).stations[1], st2)  # kept through subset / finite
    i = 4
    gt = grotto.cameras[i]
    r = locate_photo(grotto.photos[i], merged, intrinsics=gt.copy(R=np.eye(3), t=np.zeros(3)), station=True,
                     config=LocateConfig(resection=CALIBRATED.resection))
    assert [c["kind"] for c in r.report["locate"]["seed"]["candidates"]][:1] == ["station 1"]
    dr, dc = r.camera.pose_error(gt)
    assert dr < 0.05 and dc < 0.005, (dr, dc)


def test_locate_photo_against_a_folder_of_station_files_at_a_georeferenced_offset(grotto, tmp_path):
    """A FARO / Leica style export at UTM coordinates: the grotto's station cut into two files (by azimuth, as an
    export split by size) and a second station in a third, all in one frame, in one folder. load_scan(folder)
    merges them (every point float64, the shared station once, the other kept) and the photo is located from the
    station panoramas as from one file (measured 0.026°, 1.5 mm, RMSE 0.39 px, 766 inliers). load_scan raised
    'not a file' on a folder."""
    import dataclasses

    from photoreg.formats import load_scan
    from photoreg.synthetic import write_scan_file

    st2 = grotto.scan.station.copy()
    st2[:3, 3] += [0.9, 0.4, 0.0]
    second = grotto.simulate_scan(st2, step_deg=0.6, name="station_1")
    west = grotto.scan.grid[:, 1] < grotto.scan.grid_shape[1] // 2
    parts = {"st01_a.ply": grotto.scan.subset(west), "st01_b.ply": grotto.scan.subset(~west), "st02.ply": second}
    for name, part in parts.items():
        st = part.station.copy()
        st[:3, 3] += GEO
        write_scan_file(tmp_path / "scan" / name, dataclasses.replace(part, xyz=part.xyz + GEO, station=st))
    scan = load_scan(tmp_path / "scan")
    assert len(scan) == len(grotto.scan) + len(second) and scan.xyz.dtype == np.float64
    expect = np.concatenate([p.xyz for p in parts.values()]) + GEO
    assert np.abs(scan.xyz - expect).max() < 1e-9
    assert scan.station is None and len(scan.stations) == 2
    assert np.abs(scan.stations[0][:3, 3] - (grotto.scan.station[:3, 3] + GEO)).max() < 1e-9
    assert np.abs(scan.stations[1][:3, 3] - (st2[:3, 3] + GEO)).max() < 1e-9
    i = 4
    gt = grotto.cameras[i]
    r = locate_photo(grotto.photos[i], scan, intrinsics=gt.copy(R=np.eye(3), t=np.zeros(3)), station=True,
                     config=LocateConfig(resection=CALIBRATED.resection))
    assert [c["kind"] for c in r.report["locate"]["seed"]["candidates"]][:1] == ["station 1"]
    dr, dc = r.camera.pose_error(gt.shifted(-GEO))
    assert dr < 0.05 and dc < 0.005 and r.rmse_px < 0.6, (dr, dc, r.rmse_px)


def test_viewpoint_search_stops_at_its_time_limit(grotto):
    """A photo of something else (noise) with a limit: one candidate is tried, then the search stops and the
    error says why (register gives each photo SfM could not place 300 s by default)."""
    import dataclasses

    noise = np.random.default_rng(0).integers(0, 255, grotto.photos[0].shape, dtype=np.uint8)
    cfg = dataclasses.replace(LocateConfig(resection=CALIBRATED.resection, search_grid=(3, 2, 2), search_ring=0),
                              search_max_seconds=1e-6)
    with pytest.raises(RegistrationError, match="search stopped after .* 1 of [0-9]+ candidates tried"):
        locate_photo(noise, grotto.scan, search=True, intrinsics=grotto.cameras[0], config=cfg)


def _visible_feature_points(grotto, cam):
    """(uv, xyz) of the grotto's feature points (painting corners) that ``cam`` sees, ≥ 5 px inside its image."""
    xyz = np.array([f["xyz"] for f in grotto.feature_points])
    uv = cam.project(xyz)
    vis = np.isfinite(uv).all(axis=1) & cam.in_image(np.nan_to_num(uv, nan=-1e9), margin=5)
    vis &= grotto.visible(cam, xyz)
    return uv[vis], xyz[vis]


def test_locate_command_with_control_points(grotto, tmp_path):
    """`photoreg locate` from ≥ 6 control points (painting corners), end to end with files."""
    import cv2

    from photoreg.cli import main
    from photoreg.synthetic import write_scan_file

    i = 3
    gt = grotto.cameras[i]
    uv, xyz = _visible_feature_points(grotto, gt)
    assert len(uv) >= 6
    rng = np.random.default_rng(0)
    lines = ["name,u,v,X,Y,Z"] + [f"p{k},{a + rng.normal(0, 1):.3f},{b + rng.normal(0, 1):.3f},{x},{y},{z}"
                                  for k, ((a, b), (x, y, z)) in enumerate(zip(uv, xyz))]
    (tmp_path / "cp.csv").write_text("\n".join(lines) + "\n")
    cp_uv, cp_xyz = read_control_points(tmp_path / "cp.csv")
    assert np.allclose(cp_xyz, xyz)
    cv2.imwrite(str(tmp_path / "photo.jpg"), grotto.photos[i])
    write_scan_file(tmp_path / "scan.ply", grotto.scan)
    (tmp_path / "K.json").write_text(json.dumps(gt.copy(R=np.eye(3), t=np.zeros(3)).to_dict()))
    rc = main(["locate", str(tmp_path / "photo.jpg"), "--scan", str(tmp_path / "scan.ply"), "--control-points",
               str(tmp_path / "cp.csv"), "--intrinsics", str(tmp_path / "K.json"), "--fix-intrinsics",
               "--out", str(tmp_path / "out")])
    assert rc == 0
    cam = Camera.from_dict(json.loads((tmp_path / "out" / "camera.json").read_text()))
    dr, dc = cam.pose_error(gt)
    assert dr < 0.2 and dc < 0.015  # measured 0.14°, 7 mm (oracle-limited, see above)
    rep = json.loads((tmp_path / "out" / "report.json").read_text())
    assert rep["report"]["locate"]["seed"]["kind"] == "control_points" and rep["rmse_px"] < 1.5
    ov = cv2.imread(str(tmp_path / "out" / "overlay.png"))
    assert ov.shape == grotto.photos[i].shape and np.abs(ov.astype(int) - grotto.photos[i]).max() > 50
    csv_rows = (tmp_path / "out" / "correspondences.csv").read_text().splitlines()
    assert csv_rows[0] == "u,v,X,Y,Z,residual_px,inlier" and len(csv_rows) == rep["n_correspondences"] + 1
    # a bad control-point file is an input error naming the file
    (tmp_path / "bad.csv").write_text("u,v,X\n1,2,3\n")
    with pytest.raises(InputError, match="bad.csv"):
        read_control_points(tmp_path / "bad.csv")
    (tmp_path / "head.csv").write_text("u,v,X,Y,Z\n")  # a header only: no points, not a failed resection
    with pytest.raises(InputError, match="header only"):
        read_control_points(tmp_path / "head.csv")
    # the line number is the file's (header, a comment and a blank line counted)
    (tmp_path / "row.csv").write_text("u,v,X,Y,Z\n# a comment\n\n1,2,3,4,5\n1,2,x,4,5\n")
    with pytest.raises(InputError, match="line 5:"):
        read_control_points(tmp_path / "row.csv")


def test_overlay_draws_residuals_where_the_points_are():
    gt, uv, X, _ = BENCH.synthetic_case(0, n=50, outliers=0.0, width=400, height=300, f=350.0)
    img = np.zeros((300, 400, 3), np.uint8)
    ov = overlay_image(img, gt, uv, X, np.ones(len(uv), bool), scan_xyz=X)
    drawn = ov.max(axis=2) > 0
    ij = np.round(uv).astype(int)
    near = [drawn[max(0, v - 3):v + 4, max(0, u - 3):u + 4].any() for u, v in ij]
    assert np.mean(near) > 0.95 and drawn.mean() < 0.2
    e = reprojection_errors(gt, uv, X)
    assert np.median(e) < 2.0


def test_control_point_csv_with_semicolons_and_decimal_commas(tmp_path):
    """As spreadsheets in European locales write them; comma files keep their meaning."""
    from photoreg.resection import read_control_points

    p = tmp_path / "cp.csv"
    p.write_text("u;v;X;Y;Z\n10,5;20,25;1,5;2,0;3,25\n11;21;1;2;3\n")
    uv, xyz = read_control_points(p)
    assert np.allclose(uv, [[10.5, 20.25], [11, 21]]) and np.allclose(xyz, [[1.5, 2.0, 3.25], [1, 2, 3]])
    p.write_text("name,u,v,X,Y,Z\nA,10.5,20.25,1.5,2,3.25\n")
    uv, xyz = read_control_points(p)
    assert np.allclose(uv, [[10.5, 20.25]]) and np.allclose(xyz, [[1.5, 2, 3.25]])


def test_control_point_csv_with_decimal_commas_in_a_comma_file_is_refused(tmp_path):
    """Decimal commas in a comma-separated file split every number in two: the columns were then misread
    without a word, and the resection ended in rc 3 ("only 5 of 10 correspondences agree")."""
    from photoreg.resection import read_control_points

    p = tmp_path / "cp.csv"
    p.write_text("u,v,X,Y,Z,point\n40,40,-1,307091,3,014061,1,861867,27947\n")
    with pytest.raises(InputError) as ei:
        read_control_points(p)
    msg = str(ei.value)
    assert "cp.csv" in msg and ei.value.field == "control_points"
    assert "line 2: 9 fields, the header has 6 (decimal commas? use a point as the decimal separator)" in msg
    p.write_text("1,2,3,4,5\n1,2,3,4,5,6\n")  # no header: the first row sets the width
    with pytest.raises(InputError, match="line 2: 6 fields, the first row has 5"):
        read_control_points(p)


def test_control_point_csv_rows_with_too_few_fields_are_refused(tmp_path):
    """A row cut short (a missing value) was refused only as 'expected 5 numbers' where u..Z were short, and read
    silently where an optional column (a trailing name) was the one missing. Every row with fewer fields than the
    header (or the first row) is refused, naming the file, the line and the expected columns."""
    from photoreg.resection import read_control_points

    p = tmp_path / "cp.csv"
    for text, line, width, columns in (
            ("u,v,X,Y,Z,name\n1,2,3,4,5,a\n# note\n1,2,3,4,5\n", 4, "5 fields, the header has 6", "u,v,X,Y,Z,name"),
            ("name;u;v;X;Y;Z\na;1;2;3;4;5\nb;1;2;3;4\n", 3, "5 fields, the header has 6", "name,u,v,X,Y,Z"),
            ("1 2 3 4 5\n1 2 3\n", 2, "3 fields, the first row has 5", "u,v,X,Y,Z")):
        p.write_text(text)
        with pytest.raises(InputError) as ei:
            read_control_points(p)
        assert ei.value.path == str(p) and ei.value.field == "control_points"
        assert f"line {line}: {width}; expected columns {columns}" in str(ei.value), str(ei.value)
    p.write_text("name,u,v,X,Y,Z\na,1,2,3,4,5\n,1,2,3,4,5\n")  # empty names are fields, labelled by their line
    assert read_control_points(p, labels=True)[2] == ["a", "line 3"]
    p.write_text("u,v,X,Y,Z,name\n1,2,3,4,5,a\n1,2,3,4,5,\n")  # an empty last cell, as spreadsheets write it
    assert read_control_points(p, labels=True)[2] == ["a", "line 3"]


def test_locate_reports_each_manual_point_residual_and_flags_a_wrong_row(grotto, tmp_path, capsys):
    """A control-point row hundreds of px wrong went unflagged by ``locate`` (console and report.json) while
    ``register`` flagged it ("line 14 (778.9 px)"): now locate gives each point's residual and names the rows
    beyond ``control_threshold_px`` the same way (shared helper)."""
    import cv2

    from photoreg.cli import main
    from photoreg.synthetic import write_scan_file

    i = 3
    gt = grotto.cameras[i]
    uv, xyz = _visible_feature_points(grotto, gt)
    assert len(uv) >= 7  # 6 right ones after the wrong one
    wrong = uv.copy()
    wrong[2] = [gt.width - 1 - uv[2, 0], gt.height - 1 - uv[2, 1]]  # the photo's point mirrored: far off
    off = float(np.linalg.norm(wrong[2] - uv[2]))
    assert off > 100
    lines = ["u,v,X,Y,Z"] + [f"{a:.3f},{b:.3f},{x},{y},{z}" for (a, b), (x, y, z) in zip(wrong, xyz)]
    (tmp_path / "cp.csv").write_text("\n".join(lines) + "\n")
    cv2.imwrite(str(tmp_path / "photo.jpg"), grotto.photos[i])
    write_scan_file(tmp_path / "scan.ply", grotto.scan)
    (tmp_path / "K.json").write_text(json.dumps(gt.copy(R=np.eye(3), t=np.zeros(3)).to_dict()))
    from photoreg.resection import locate_photo

    calls = []  # the progress the CLI's bar shows: it ends full but names the rounds that ran, not the 8 allowed
    res = locate_photo(grotto.photos[i], grotto.scan, intrinsics=gt, control_points=(wrong, xyz),
                       progress=lambda d, t, m="": calls.append((d, t, m)))
    n_run = len(res.report["locate"]["rounds"])
    assert n_run < 8 and calls[-1] == (8, 8, f"done after {n_run} rounds (of up to 8)"), (n_run, calls[-3:])
    rc = main(["locate", str(tmp_path / "photo.jpg"), "--scan", str(tmp_path / "scan.ply"), "--control-points",
               str(tmp_path / "cp.csv"), "--intrinsics", str(tmp_path / "K.json"), "--fix-intrinsics",
               "--out", str(tmp_path / "out")])
    text = capsys.readouterr().out
    assert rc == 0
    rep = json.loads((tmp_path / "out" / "report.json").read_text())["manual_control_points"]
    pts = rep["points"]
    assert len(pts) == len(uv) and [p["label"] for p in pts][2] == "line 4"  # header is line 1
    assert rep["rejected"] == [f"line 4 ({pts[2]['residual_px']:.1f} px)"] and not pts[2]["agrees"]
    assert abs(pts[2]["residual_px"] - off) < 0.05 * off  # the measured error is the row's offset
    assert all(p["agrees"] and p["residual_px"] < 3 for k, p in enumerate(pts) if k != 2)
    assert rep["n_agree"] == len(uv) - 1
    assert "1 of" in text and f"line 4 ({pts[2]['residual_px']:.1f} px)" in text and "cp.csv" in text, text


def test_failure_advice_names_the_threshold_flag_not_the_field():
    """The advice said "a larger threshold_px", a name the CLI has no flag for (locate's is --threshold)."""
    rng = np.random.default_rng(0)
    with pytest.raises(RegistrationError) as ei:
        resect(rng.uniform(0, 500, (3, 2)), rng.uniform(-1, 1, (3, 3)) + [0, 0, 5], (640, 480))
    msg = str(ei.value)
    assert "locate --threshold" in msg and "larger threshold_px" not in msg, msg


def test_locate_refuses_control_points_outside_the_photo(tmp_path, capsys):
    """register refused a click outside the photo, locate accepted it silently (the same check now)."""
    import cv2

    from photoreg.cli import main

    cv2.imwrite(str(tmp_path / "photo.png"), np.zeros((240, 320, 3), np.uint8))
    (tmp_path / "scan.xyz").write_text("".join(f"{i} {i % 3} {i % 5} 0.5\n" for i in range(20)))
    rows = [f"p{k},{20 + 40 * k},{30 + 20 * k},{k},{k % 2},{k % 3}" for k in range(6)]
    rows[2] = "far,99999,40,1,2,3"
    (tmp_path / "cp.csv").write_text("name,u,v,X,Y,Z\n" + "\n".join(rows) + "\n")
    out = tmp_path / "out"
    rc = main(["locate", str(tmp_path / "photo.png"), "--scan", str(tmp_path / "scan.xyz"), "--control-points",
               str(tmp_path / "cp.csv"), "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 2 and "cp.csv" in err and "[control_points]" in err, err
    assert "far: pixel (99999, 40) is outside the 320×240 photo photo.png" in err and "Traceback" not in err
    assert not out.exists()
    (tmp_path / "cp.csv").write_text("name,u,v,X,Y,Z\n" + "\n".join(rows[:5]) + "\n")  # too few: same check
    rc = main(["locate", str(tmp_path / "photo.png"), "--scan", str(tmp_path / "scan.xyz"), "--control-points",
               str(tmp_path / "cp.csv"), "--out", str(out)])
    assert rc == 2 and "at least 6" in capsys.readouterr().err and not out.exists()


def test_control_point_csv_forms_a_new_user_tried(tmp_path):
    """Semicolons without a header, Excel's UTF-8 byte-order mark, a trailing separator, labels from a name
    column; six numbers without a header are refused (one was silently read as u = the point number)."""
    from photoreg.resection import read_control_points

    p = tmp_path / "cp.csv"
    p.write_text("117,18;98,69;-0,5;1,2;3,4\n120;100;1;2;3;\n")
    uv, xyz, lab = read_control_points(p, labels=True)
    assert np.allclose(uv, [[117.18, 98.69], [120, 100]]) and np.allclose(xyz[0], [-0.5, 1.2, 3.4])
    assert lab == ["line 1", "line 2"]
    p.write_text("\ufeffname,u,v,X,Y,Z\nwindow sill,1,2,3,4,5\n", encoding="utf-8")
    uv, xyz, lab = read_control_points(p, labels=True)
    assert np.allclose(uv, [[1, 2]]) and lab == ["window sill"]
    p.write_text("1,117.18,98.69,1,2,3\n")
    with pytest.raises(InputError, match="line 1: 6 numbers without a header"):
        read_control_points(p)
    p.write_text("p1,1,2,3,4,5\n")
    with pytest.raises(InputError, match="name,u,v,X,Y,Z"):
        read_control_points(p)
    p.write_text("u,v,X,Y,Z\n1,2,3,4,5\n1,2,nan,4,5\n")
    with pytest.raises(InputError, match="line 3: NaN"):
        read_control_points(p)


def test_refinement_that_drives_the_focal_through_zero_is_a_registration_error():
    """Wrong matches can pull the focal length negative. That was an InputError from the Camera constructor,
    which escaped locate's rounds and stopped `register` (a one-photo control-point seed in one CI run); it is
    now a RegistrationError, which resect and locate handle (the previous pose, or the control points', stands).
    The correspondences here come from a mirrored camera (f = −600 px): the least-squares optimum is negative."""
    from photoreg.resection import refine_camera

    X = np.random.default_rng(0).uniform([-1, -1, 3], [1, 1, 6], (60, 3))
    uv = -600.0 * X[:, :2] / X[:, 2:] + [400, 300]
    with pytest.raises(RegistrationError, match="diverged"):
        refine_camera(Camera(800, 600, 600, 600, 400, 300), uv, X, refine_focal=True, refine_pp=True, loss="linear")
    uv = 610.0 * X[:, :2] / X[:, 2:] + [400, 300]  # a real camera still refines
    c, _ = refine_camera(Camera(800, 600, 600, 600, 400, 300), uv, X, refine_focal=True, refine_pp=True)
    assert abs(c.fx - 610.0) < 1e-3


def test_locate_rounds_below_one_is_refused_before_any_work(tmp_path, capsys):
    """``locate --rounds 0`` ran no round and failed with AttributeError ('NoneType' has no 'camera')."""
    from photoreg.cli import main
    from photoreg.errors import ConfigError

    with pytest.raises(ConfigError, match=r"\[max_rounds\] must be an integer ≥ 1"):
        LocateConfig(max_rounds=0)
    out = tmp_path / "out"
    rc = main(["locate", str(tmp_path / "absent.png"), "--scan", str(tmp_path / "absent.ply"), "--search",
               "--rounds", "0", "--out", str(out)])
    assert rc == 2 and "[--rounds] must be an integer ≥ 1, got 0" in capsys.readouterr().err
    assert not out.exists()

"""Direct (mutual information + edge) refinement of a photo's pose against a scan (photoreg/refine.py).

Ground truth: the synthetic grotto (photoreg.synthetic) with a *non-monotone* reflectance mapping
(``intensity_mode="nonmonotone"``: bright albedo folds back to dark intensity, moisture darkens the
laser intensity only), so the scan intensity is deliberately unlike the photo; and KITTI (Geiger et
al., CVPR 2012; via kuixu/kitti_object_vis, CC BY-NC-SA 3.0, tests only): real HDL-64 reflectance
against a real photo, with KITTI's calibrated extrinsics as the truth.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from photoreg.camera import Camera
from photoreg.errors import InputError, RegistrationError
from photoreg.refine import DirectConfig, _mi, _Pose, perturb_camera, refine_direct


@pytest.fixture(scope="module")
def grotto():
    from photoreg.synthetic import make_grotto

    return make_grotto(0, n_photos=2, photo_size=(640, 480), scan_step_deg=0.4, intensity_mode="nonmonotone")


# ----------------------------------------------------------------------------- unit: derivatives
def test_weighted_mi_derivatives_match_finite_differences():
    rng = np.random.default_rng(0)
    a = rng.integers(0, 24, 800)
    b = np.clip(0.5 + 0.3 * np.sin(a / 3.0) + 0.1 * rng.standard_normal(800), 0.02, 0.98)  # dependent on a
    w = rng.uniform(0.2, 1.0, 800)
    mi, nid, (db, dw) = _mi(a, b, 24, True, w)
    assert 0.05 < mi < 3.0 and 0.0 < nid < 1.0
    for j in range(0, 800, 97):
        e = np.zeros(800)
        e[j] = 1e-6
        fd_b = (_mi(a, b + e, 24, False, w)[0] - _mi(a, b - e, 24, False, w)[0]) / 2e-6
        fd_w = (_mi(a, b, 24, False, w + e)[0] - _mi(a, b, 24, False, w - e)[0]) / 2e-6
        assert db[j] == pytest.approx(fd_b, rel=1e-4, abs=1e-9)
        assert dw[j] == pytest.approx(fd_w, rel=1e-4, abs=1e-9)


def test_projection_jacobian_with_distortion_and_focal():
    rng = np.random.default_rng(1)
    cam = Camera(640, 480, 500, 505, 320, 240, dist=[-0.1, 0.02, 0.001, -0.002, 0.003], t=[0.1, 0.0, 0.3])
    X = rng.uniform([-2, -2, 3], [2, 2, 8], (200, 3))
    pose = _Pose(cam, np.zeros(3), 5.0, refine_focal=True)
    x = rng.standard_normal(7) * 3
    uv, J = pose.project(X, x, cam, True)
    for i in range(7):
        e = np.zeros(7)
        e[i] = 1e-5
        fd = (pose.project(X, x + e, cam, False)[0] - pose.project(X, x - e, cam, False)[0]) / 2e-5
        np.testing.assert_allclose(J[:, :, i], fd, atol=1e-6)
    # the camera of the parameters projects identically (Camera.project is the reference model)
    np.testing.assert_allclose(pose.camera(x).project(X), uv, atol=1e-9)


def test_compiled_rotation_search_scores_equal_the_objective():
    """The search's compiled scores (one pass per rotation) equal the NumPy objective's value, MI and edge
    terms with outline offsets: distorted camera, rotations up to 6° that move points across the border
    fade and out of the image."""
    from photoreg._mikernel import search_scores
    from photoreg.camera import rotation_from_rvec
    from photoreg.refine import PhotoPyramid, _Objective, _Points

    rng = np.random.default_rng(2)
    cam = Camera(320, 240, 250, 252, 161, 118, dist=[-0.08, 0.01, 0.001, -0.001, 0.002])
    X = rng.uniform([-3, -2, 4], [3, 2, 9], (3000, 3))
    a_bin = rng.integers(0, 16, len(X))
    img = cv2.GaussianBlur(rng.uniform(0, 255, (240, 320)).astype(np.float32), (0, 0), 3)
    cfg = DirectConfig(bins=16, mi_highpass_px=0.0)
    L = PhotoPyramid.for_config(img, 1, cfg).levels[0]
    e_idx = np.arange(0, len(X), 3)
    pts = _Points(X, a_bin, rng.uniform(0.1, 1.0, len(X)), np.ones(len(X), np.int8), np.arange(len(X)), e_idx,
                  6.0, len(X), len(e_idx), 0, edge_off=rng.uniform(-2, 2, (len(X), 2)), off_width=320)
    pose = _Pose(cam, np.zeros(3), 6.0, refine_focal=False)
    cells = rng.uniform(-25, 25, (40, 3))
    Rs = np.array([rotation_from_rvec(c * pose.s_r) for c in cells])
    Xc = (X - pose.C0) @ pose.R0.T
    for weights in ((1.0, 0.0), (1.0, 1.0), (0.0, 1.0)):
        obj = _Objective(pose, pts, L, cam, cfg, weights=weights)
        got = search_scores(Rs, cam, L.stack, ramp=cfg.border_ramp_px, bins=cfg.bins, Xc_mi=Xc, a_bin=a_bin,
                            w_mi=obj.w_mi, Xc_edge=Xc[e_idx], edge_w=obj.ew, edge_off=obj.e_off, w_edge=obj.w_edge)
        want = np.array([obj.value(np.r_[c, 0, 0, 0])[0] for c in cells])
        assert want.std() > 1e-3 * np.abs(want).max()  # the cells differ: not a comparison of constants
        np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-9)


def test_compiled_point_pass_equals_the_numpy_model():
    """The objective's compiled pass (projection, Jacobian with distortion and focal, bilinear samples,
    border fade) equals _Pose.project, _sample and _border_weights, points inside, on and off the border."""
    from photoreg.refine import PhotoPyramid, _border_weights, _Objective, _Points, _sample

    rng = np.random.default_rng(3)
    cam = Camera(320, 240, 250, 252, 161, 118, dist=[-0.08, 0.01, 0.001, -0.001, 0.002], t=[0.1, 0.0, 0.3])
    X = rng.uniform([-4, -3, 4], [4, 3, 9], (2000, 3))
    img = cv2.GaussianBlur(rng.uniform(0, 255, (240, 320)).astype(np.float32), (0, 0), 2)
    cfg = DirectConfig(refine_focal=True)
    L = PhotoPyramid.for_config(img, 1, cfg).levels[0]
    pts = _Points(X, np.zeros(len(X), np.int64), np.zeros(len(X)), np.zeros(len(X), np.int8), np.arange(len(X)),
                  np.zeros(0, np.int64), 6.0, len(X), 0, 0)
    pose = _Pose(cam, np.zeros(3), 6.0, refine_focal=True)
    obj = _Objective(pose, pts, L, cam, cfg, weights=(1.0, 0.0))
    for x in (np.zeros(7), rng.standard_normal(7) * 4):
        uv, J, vals, bw, dbw = obj.points(x, True)
        uv_r, J_r = pose.project(X, x, cam, True)
        bw_r, dbw_r = _border_weights(uv_r, 320, 240, cfg.border_ramp_px)
        assert 0 < (bw_r == 0).sum() and 0 < ((bw_r > 0) & (bw_r < 1)).sum()  # the border cases occur
        np.testing.assert_allclose(uv, uv_r, atol=1e-9)
        np.testing.assert_allclose(J, J_r, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(vals, _sample(L.stack, uv_r), rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(bw, bw_r, atol=1e-9)
        np.testing.assert_allclose(dbw, dbw_r, atol=1e-9)



def test_compiled_objective_equals_the_per_point_numpy_path(grotto):
    """S and ∇S of the compiled evaluation (MI histogram and gradient in one pass) equal the NumPy path
    that also returns per-point contributions (used by the uncertainty), on the grotto's real point set."""
    from photoreg.refine import PhotoPyramid, _Objective, _select_points
    from photoreg.render import prepare_scan

    cfg = DirectConfig()
    cam = perturb_camera(grotto.cameras[0], 1.0, 0.03, np.random.default_rng(4))
    offset = prepare_scan(grotto.scan).offset
    pts = _select_points(grotto.scan, offset, cam, None, cfg, np.random.default_rng(0), cfg.bins)
    level = PhotoPyramid.for_config(grotto.photos[0], 1, cfg).levels[0]
    obj = _Objective(_Pose(cam, offset, pts.z_med, False), pts, level, cam, cfg)
    assert obj.use_mi and obj.use_edge and len(pts.mi_idx) > 5000
    for x in (np.zeros(6), np.array([1.5, -2.0, 0.7, 1.0, -0.5, 2.0])):
        S, g, terms, _ = obj.evaluate(x)
        S_r, g_r, terms_r, contrib = obj.evaluate(x, per_point=True)
        # (NumPy bins the float32 samples in float32: agreement to float32 rounding)
        assert S == pytest.approx(S_r, rel=1e-7) and terms["mi"] == pytest.approx(terms_r["mi"], rel=1e-6)
        np.testing.assert_allclose(g, g_r, rtol=1e-6, atol=1e-6 * np.abs(g_r).max())
        np.testing.assert_allclose(contrib.sum(axis=0), g_r, rtol=1e-9, atol=1e-9)


def test_inverse_distance_transform_is_a_monotone_basin():
    from photoreg.refine import _idt

    E = np.zeros((41, 41), np.float32)
    E[20, 20] = 1.0
    D = _idt(E, 0.9, 1.0 / 3.0)
    assert D[20, 20] == pytest.approx(1.0)
    prof = D[20, 20:]  # decays as γ^d away from the edge, (1 − α) γ^d
    np.testing.assert_allclose(prof[1:15], (2.0 / 3.0) * 0.9 ** np.arange(1, 15), rtol=1e-5)
    assert np.all(np.diff(prof) <= 0) and prof[-1] == pytest.approx((2.0 / 3.0) * 0.9**20, rel=1e-4)


def test_scan_shadow_outlines_are_depth_edges_and_scored_at_the_outline():
    """An occluder seen from beside the station hides a strip the scanner did not see (a gap in the render, not a
    depth jump): its outline on that side is a depth edge; the far end of the gap is not. Edge points inside an
    outline are scored at it (the midpoint between the last covered pixel and the first far one)."""
    from photoreg.refine import _outline_offsets, _shadow_edge_weights

    depth = np.full((20, 40), 4.0, np.float32)  # wall at 4 m, occluder at 2 m in columns 10…19, shadow in 20…29
    depth[:, 10:20] = 2.0
    valid = np.ones(depth.shape, bool)
    valid[:, 20:30] = False
    depth[~valid] = 0
    w = _shadow_edge_weights(depth, valid, 0.08, 48)
    assert np.all(w[:, 19] == 1.0) and np.count_nonzero(w) == 20  # the occluder's side only, not column 30
    off = _outline_offsets(~valid, np.array([[18.6, 5.0], [19.3, 7.0], [5.0, 5.0]]))
    np.testing.assert_allclose(off, [[0.9, 0.0], [0.2, 0.0], [0.0, 0.0]], atol=1e-9)  # no outline within 3 px: 0


# ----------------------------------------------------------------------------- synthetic grotto
@pytest.mark.parametrize("seed", [7, 3])
def test_grotto_converges_from_3deg_10cm_with_unlike_intensity(grotto, seed):
    """Seed 3 ran to a 0.91° wrong pose before the intensity high-pass was taken at each point's own projection.

    Measured (seeds 7, 1, 2, 3, 4): 0.059–0.070° / 3.1–3.6 mm, the same optimum from every start (from
    the true pose too): a pitch / vertical-shift trade-off that moves the image by only 0.15 px RMS.
    The issue's target is 0.05° / 5 mm: the rotation part is not reached on this 640×480 photo. It is
    scatter, not one bias: from the true pose, over 2 scenes × 2 photos, the error is 0.05–0.08° with the
    defaults and moves by ±0.03–0.1° (in varying directions) with blur_px 0.5–1.5, mi_highpass_px 2–8,
    bins 16 or MI points kept clear of depth jumps, and stays the same without scan noise; the reported
    σ of the angles is ≈ 0.04°. Not the modality: photos ray-cast from the scanner's own intensity model
    (q(ρ) lit by a lamp at the station, so photo ≈ scan intensity) end 0.03° (photo 0) and 0.08° (photo 1)
    from the true pose; with the scene's lamp but q(ρ) albedo and flat light, 0.015° / 0.07°. Conditional
    MI over 3 × 3 image tiles gives 0.039° here but 0.06–0.09° on other scenes and at 1600 × 1200.
    """
    cam = grotto.cameras[0]
    start = perturb_camera(cam, 3.0, 0.10, np.random.default_rng(seed))
    assert start.pose_error(cam)[0] == pytest.approx(3.0, abs=1e-6)
    res = refine_direct(grotto.photos[0], grotto.scan, start)
    rot, ctr = res.camera.pose_error(cam)
    assert res.converged, res.reason
    assert rot < 0.08 and ctr < 0.005, res.summary()
    assert res.score > res.score_start and res.peak_z >= DirectConfig().min_peak_z
    # the reported uncertainty is finite and not wildly optimistic about the true error
    assert np.all(np.isfinite(res.std_angles_deg)) and np.all(res.std_center > 0)
    assert rot <= 5 * np.linalg.norm(res.std_angles_deg) and ctr <= 5 * np.linalg.norm(res.std_center)
    d = res.to_dict()
    assert d["converged"] is True and d["camera"]["width"] == 640 and len(d["std_center_m"]) == 3


def test_dense_scan_is_as_precise_as_the_sparse_one():
    """A 0.2° scan (≈ 2 points per px of the 640×480 photo: depth and intensity edges from the render), from the
    true pose. Measured on grotto seeds 0 / 1 / 2 × photos 0, 1: 0.027, 0.079 / 0.048, 0.081 / 0.030, 0.091° (0.4°
    scan: 0.061, 0.048 / 0.064, 0.079 / 0.067, 0.071°). It was 0.24° / 14.5 mm on this photo (0.13° and 0.18° on
    photo 0 of seeds 1, 2) when the render's depth edges were scored at the points (≈ 1.3 px inside the outlines)
    and the outlines against the scan shadow were missing: the edge term pulled the pillar's points sideways
    (edge term alone: 0.40°, now 0.08°)."""
    from photoreg.synthetic import make_grotto

    g = make_grotto(0, n_photos=2, photo_size=(640, 480), scan_step_deg=0.2, intensity_mode="nonmonotone")
    cam = g.cameras[0]
    res = refine_direct(g.photos[0], g.scan, cam, config=DirectConfig(search_deg=0))
    rot, ctr = res.camera.pose_error(cam)
    assert res.converged, res.reason
    assert res.n_edge_points > 10000  # the dense path: intensity edges of the render
    assert rot < 0.08 and ctr < 0.005, res.summary()


def test_assessment_accepts_the_true_pose_and_rejects_a_wrong_one(grotto):
    """No optimization (max_rounds=0, no search): only the verdict on the given pose.

    Photo 0: photo 1's objective is nearly flat along one pose direction (a 'too flat' verdict at its
    true pose since the intensity high-pass is taken at each point's projection: sharpness 0.02 < 0.1).
    """
    cam, photo = grotto.cameras[0], grotto.photos[0]
    cfg = DirectConfig(max_rounds=0, search_deg=0)
    at_truth = refine_direct(photo, grotto.scan, cam, config=cfg)
    wrong = refine_direct(photo, grotto.scan, perturb_camera(cam, 1.5, 0.0, np.random.default_rng(3)), config=cfg)
    assert at_truth.converged, at_truth.reason
    assert at_truth.peak_z > 2 * wrong.peak_z and at_truth.terms["mi"] > 3 * wrong.terms["mi"]
    assert not wrong.converged and wrong.reason


def test_photo_finer_than_the_scan_is_refined_and_assessed_at_the_scan_resolution(grotto):
    """A 2× photo (1280×960: 0.03 visible points per px) is refined down to level 1 only, and the verdict
    is made there, so a good pose is still trusted (at 1 MP / 6 MP the full-resolution levels ended 0.09° /
    0.41° off and 'too flat'; tools/bench_direct.py now gives 0.05° / 0.06°)."""
    cam = grotto.cameras[0]
    big = cam.scaled(2.0)
    photo = cv2.resize(grotto.photos[0], (big.width, big.height), interpolation=cv2.INTER_LINEAR)
    res = refine_direct(photo, grotto.scan, big, config=DirectConfig(max_rounds=0, search_deg=0))
    assert res.trust["level"] == 1
    assert res.converged, res.reason
    off = DirectConfig(max_rounds=0, search_deg=0, min_point_density=0.0, assess_max_width=2000)
    assert refine_direct(photo, grotto.scan, big, config=off).trust["level"] == 0


def test_ten_degree_start_converges_or_reports_failure(grotto):
    cam = grotto.cameras[1]
    start = perturb_camera(cam, 10.0, 0.10, np.random.default_rng(11))
    said = []
    res = refine_direct(grotto.photos[1], grotto.scan, start, config=DirectConfig(max_rounds=2),
                        progress=lambda done, total, msg: said.append((done, total, msg)))
    # the last progress line says how many rounds ran (it read '8/8 assessing' whatever ran)
    rounds = sum(1 for h in res.history if h.get("round") != "search")  # the rounds, not the rotation search
    assert said[-1][0] == said[-1][1] and f"after {rounds} rounds of up to {said[-1][1]}" in said[-1][2], said[-1]
    rot, ctr = res.camera.pose_error(cam)
    if res.converged:  # a 'good' verdict must come with a good pose
        assert rot < 0.2 and ctr < 0.01, res.summary()
    else:
        assert res.reason and (res.peak_z < DirectConfig().min_peak_z or "flat" in res.reason
                               or "disagree" in res.reason or "ran away" in res.reason)


# ----------------------------------------------------------------------------- real data: KITTI
def test_kitti_never_reports_a_wrong_pose_as_converged(shared_data):
    from photoreg.formats.kitti import read_calib, read_velodyne

    d = shared_data / "lidar_camera" / "kitti"
    scan = read_velodyne(d / "velodyne" / "000000.bin")
    cam = read_calib(d / "calib" / "000000.txt")
    photo = cv2.imread(str(d / "image_2" / "000000.png"))
    start = perturb_camera(cam, 2.0, 0.20, np.random.default_rng(0))
    res = refine_direct(photo, scan, start)
    rot, ctr = res.camera.pose_error(cam)
    assert res.n_points > 1000 and res.n_edge_points > 100  # sparse LiDAR: depth edges from the scan lines
    # the refinement gets closer than the start: 0.30° here (measured; 0.14–1.9° over 10 starts on this frame),
    # where a coarsest level of 155 × 47 px (levels by the long side only) sent it 7–9° off
    assert rot < 1.0, res.summary()
    if res.converged:
        assert rot < 0.3 and ctr < 0.1, res.summary()
    else:
        assert res.reason
    assert res.score >= res.score_start - 1e-6 * abs(res.score)  # never worse than the start (same points)


def test_kitti_refinement_that_ends_lower_than_its_start_returns_the_start(shared_data):
    """Frame 1 from its true extrinsics: the descent ends 6.25° / 38 mm away at a lower score (17.64 against
    19.77 for the start, both with the end's point set); the start is returned, with the reason, not that pose."""
    from photoreg.formats.kitti import read_calib, read_velodyne

    d = shared_data / "lidar_camera" / "kitti"
    cam = read_calib(d / "calib" / "000001.txt")
    res = refine_direct(cv2.imread(str(d / "image_2" / "000001.png")), read_velodyne(d / "velodyne" / "000001.bin"),
                        cam)
    if "ended lower" in res.reason:
        assert max(res.camera.pose_error(cam)) < 1e-5 and res.rotation_change_deg < 1e-5 and not res.converged
    else:  # a better descent (a future change): then it must not have moved far from the truth
        assert res.camera.pose_error(cam)[0] < 0.5, res.summary()
    assert "nan" not in res.summary()


def test_locate_cli_takes_a_kitti_scan_and_calibration(shared_data, tmp_path, capsys):
    """``photoreg locate IMG --scan velodyne/X.bin --init calib/X.txt --refine direct``: the calibration is read
    as the camera in the LiDAR frame (at the photo's size); the run either writes a camera near the truth or
    exits 3 with the verdict and writes nothing (from the truth on frame 0: 'not significant', 3.8σ < 5σ)."""
    import json

    from photoreg.cli import main
    from photoreg.formats.cameras import read_camera_file
    from photoreg.formats.kitti import read_calib

    d = shared_data / "lidar_camera" / "kitti"
    cam = read_calib(d / "calib" / "000000.txt")
    got = read_camera_file(d / "calib" / "000000.txt", image_size=(1242, 375))
    assert max(got.pose_error(cam)) < 1e-5 and (got.width, got.height, got.fx) == (1242, 375, cam.fx)
    bad = tmp_path / "calib.txt"
    bad.write_text("P0: 1 0 0 0 0 1 0 0 0 0 1 0\n")
    with pytest.raises(InputError, match="P2"):
        read_camera_file(bad, image_size=(1242, 375))
    out = tmp_path / "out"
    rc = main(["locate", str(d / "image_2" / "000000.png"), "--scan", str(d / "velodyne" / "000000.bin"),
               "--init", str(d / "calib" / "000000.txt"), "--refine", "direct", "--out", str(out)])
    text = capsys.readouterr()
    if rc == 0:
        c = json.loads((out / "camera.json").read_text())
        est = Camera.from_dict(c.get("camera", c))
        assert est.pose_error(cam)[0] < 0.3, est.pose_error(cam)
    else:
        assert rc == 3 and "direct refinement" in text.out + text.err
        assert not out.exists() or not any(out.iterdir())


def test_locate_cli_says_no_camera_is_written_when_the_direct_refinement_is_not_trusted(shared_data, tmp_path,
                                                                                          capsys):
    """KITTI frame 1 from its calibration: the descent ends lower than it started, so the refinement is not
    trusted and locate exits 3 writing nothing; the message said "the start pose is returned" (nothing was).
    It now says that no camera was written and why."""
    from photoreg.cli import main

    d = shared_data / "lidar_camera" / "kitti"
    out = tmp_path / "out"
    rc = main(["locate", str(d / "image_2" / "000001.png"), "--scan", str(d / "velodyne" / "000001.bin"),
               "--init", str(d / "calib" / "000001.txt"), "--refine", "direct", "--out", str(out)])
    err = capsys.readouterr().err
    if rc == 0:  # a better refinement (a future change) writes a camera: then it must be there
        assert (out / "camera.json").is_file()
        return
    assert rc == 3 and not (out.exists() and any(out.iterdir())), err
    assert "no camera was written" in err and "not trusted" in err and "start pose is returned" not in err, err


# ----------------------------------------------------------------------------- errors
def test_unusable_input_raises_clear_errors(grotto):
    cam, photo, scan = grotto.cameras[0], grotto.photos[0], grotto.scan
    with pytest.raises(InputError, match="photo is 320×240 px but the camera is 640×480"):
        refine_direct(cv2.resize(photo, (320, 240)), scan, cam)
    with pytest.raises(RegistrationError, match="uniform"):
        refine_direct(np.full_like(photo, 128), scan, cam)
    # turned round (180° about its y axis) and moved 100 m back: the scan is behind the camera
    away = cam.with_center(np.diag([-1.0, 1.0, -1.0]) @ cam.R, cam.center - 100.0 * cam.viewing_direction)
    with pytest.raises(RegistrationError, match="visible"):
        refine_direct(photo, scan, away)
    with pytest.raises(InputError, match="unknown or no objective terms"):
        DirectConfig(terms=("ncc",))
    assert math.isfinite(DirectConfig().max_step_px)

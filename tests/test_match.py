"""Pyramid SIFT + NCC matching (photoreg.match): accuracy on real data and synthetic ground truth.

Real data: Strecha et al., "On benchmarking camera calibration and multi-view stereo for high
resolution imagery", CVPR 2008 — fountain-P11 images (3072×2048) and ground-truth cameras, via
openMVG/SfM_quality_evaluation (research use). Synthetic: photoreg.synthetic.make_grotto (exact
geometry) rendered with photoreg.render.render_pinhole.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys

import cv2
import numpy as np
import pytest

from photoreg.camera import rotation_from_rvec
from photoreg.errors import ConfigError, InputError
from photoreg.match import (
    MatchConfig,
    Matches,
    draw_matches,
    fundamental_from_cameras,
    guided_match,
    match_candidates,
    match_images,
    refine_ncc,
    symmetric_epipolar_distance,
    to_gray,
)

FOUNTAIN = "sfm/strecha/fountain-P11"


def _fountain(shared_data, name):
    from photoreg.formats.strecha import read_strecha_camera

    root = shared_data / FOUNTAIN
    img = cv2.imread(str(root / "images" / f"{name}.jpg"))
    assert img is not None
    return img, read_strecha_camera(root / "gt_dense_cameras" / f"{name}.jpg.camera")


@pytest.fixture(scope="module")
def fountain_small(shared_data):
    """Two adjacent fountain images at 1024×683 (fast tests that need real texture)."""
    a, _ = _fountain(shared_data, "0004")
    b, _ = _fountain(shared_data, "0005")
    size = (1024, 683)
    return (cv2.resize(a, size, interpolation=cv2.INTER_AREA), cv2.resize(b, size, interpolation=cv2.INTER_AREA))


# ----------------------------------------------------------------------------- grey conversion, config
def test_to_gray_handles_layouts_and_depths():
    rng = np.random.default_rng(0)
    bgr = rng.integers(0, 256, (40, 50, 3), dtype=np.uint8)
    g = to_gray(bgr)
    assert g.dtype == np.uint8 and g.shape == (40, 50)
    ref = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)
    assert np.array_equal(g, ref)
    assert np.array_equal(to_gray(cv2.cvtColor(bgr, cv2.COLOR_BGR2BGRA)), ref)
    assert np.array_equal(to_gray(ref[:, :, None]), ref)
    # float in [0, 1] is scaled by 255 without stretching; float32 output keeps the values
    f = ref.astype(np.float64) / 255.0
    assert np.abs(to_gray(f).astype(int) - ref).max() <= 1
    assert np.allclose(to_gray(ref, np.float32), ref / 255.0, atol=1e-6)
    # 16-bit (12 bits used) is stretched to the full 8-bit range, monotone in the input
    g12 = (ref.astype(np.uint16) * 16 + 3)
    s = to_gray(g12)
    assert s.max() >= 250 and s.min() <= 5
    order = np.argsort(g12.ravel(), kind="stable")
    assert np.all(np.diff(s.ravel()[order].astype(int)) >= 0)
    # NaN / inf in floats do not propagate
    fn = f.copy()
    fn[0, 0] = np.nan
    fn[1, 1] = np.inf
    assert np.isfinite(to_gray(fn, np.float32)).all()
    for bad in (None, np.zeros((4, 4, 2)), np.zeros(5), np.zeros((0, 3))):
        with pytest.raises(InputError):
            to_gray(bad)


def test_config_validation_and_presets():
    with pytest.raises(ConfigError, match="preprocess"):
        MatchConfig(preprocess="sharpen")
    with pytest.raises(ConfigError, match="ncc_template"):
        MatchConfig(ncc_template=20)
    with pytest.raises(ConfigError, match="levels"):
        MatchConfig(levels=-1)
    assert MatchConfig.preset("render").preprocess == "clahe"
    assert MatchConfig.preset("planar", ransac_threshold=3.0).verify == "homography"
    with pytest.raises(ConfigError, match="photo"):
        MatchConfig.preset("nope")
    from photoreg.config import from_dict

    with pytest.raises(ConfigError, match="levles"):
        from_dict(MatchConfig, {"levles": 2})


# ----------------------------------------------------------------------------- real data: accuracy and speed
def test_strecha_pyramid_ncc_more_precise_than_full_resolution_sift(shared_data):
    """Fountain-P11 0004↔0005 at 3072×2048: epipolar distances to the ground-truth F."""
    a, ca = _fountain(shared_data, "0004")
    b, cb = _fountain(shared_data, "0005")
    F = fundamental_from_cameras(ca, cb)
    ours = match_images(a, b)
    base = match_images(a, b, config=MatchConfig(levels=0, ncc=False))
    assert ours.stats["levels_a"] == 2 and ours.stats["levels_b"] == 2 and base.stats["levels_a"] == 0
    d_ours = symmetric_epipolar_distance(F, *ours.inlier_points())
    d_base = symmetric_epipolar_distance(F, *base.inlier_points())
    med_ours, med_base = float(np.median(d_ours)), float(np.median(d_base))
    print(f"fountain 0004-0005: pyramid+NCC {ours.n_inliers} inliers, median {med_ours:.3f} px "
          f"({ours.stats['t_total']:.2f} s); full-res SIFT {base.n_inliers} inliers, median {med_base:.3f} px "
          f"({base.stats['t_total']:.2f} s)")
    assert ours.n_inliers >= 200 and base.n_inliers >= 200
    assert med_ours < 0.5
    assert med_ours < 0.95 * med_base
    # the verified matches are real: ≥ 95 % within 1 px of the true epipolar line
    assert np.mean(d_ours < 1.0) > 0.95
    assert ours.model_kind == "fundamental" and ours.model.shape == (3, 3)


@pytest.mark.parametrize("angle,scale", [(25.0, 0.8), (60.0, 1.0), (0.0, 0.5)])
def test_local_warp_recovers_rotation_and_scale(fountain_small, angle, scale):
    """A known similarity: the SIFT-derived template warp makes NCC work under rotation and scale."""
    a = fountain_small[1]
    h, w = a.shape[:2]
    M = cv2.getRotationMatrix2D(((w - 1) / 2, (h - 1) / 2), angle, scale)
    b = cv2.warpAffine(a, M, (w, h), flags=cv2.INTER_CUBIC)
    mb = cv2.warpAffine(np.ones((h, w), np.uint8), M, (w, h), flags=cv2.INTER_NEAREST) > 0
    cfg = MatchConfig(verify="homography")
    m = match_images(a, b, mask_b=mb, config=cfg)
    err = np.linalg.norm(m.pts_a @ M[:, :2].T + M[:, 2] - m.pts_b, axis=1)
    assert m.n_inliers >= 100
    assert np.median(err[m.inliers]) < 0.1
    assert np.mean(err[m.inliers] < 1.0) > 0.98
    if angle >= 25 or scale <= 0.5:
        unwarped = match_images(a, b, mask_b=mb, config=cfg.replace(ncc_warp="none"))
        assert unwarped.n_inliers < 0.25 * m.n_inliers


def test_refine_ncc_subpixel_shift(fountain_small):
    g = to_gray(fountain_small[0])
    shift = np.array([3.35, -2.6])
    b = cv2.warpAffine(g, np.float64([[1, 0, shift[0]], [0, 1, shift[1]]]), g.shape[::-1], flags=cv2.INTER_CUBIC)
    rng = np.random.default_rng(1)
    pts = rng.uniform([60, 60], [g.shape[1] - 60, g.shape[0] - 60], (200, 2))
    guess = pts + np.round(shift)
    out, score, ok = refine_ncc(g, b, pts, guess, template=21, search=4)
    assert ok.sum() >= 150
    err = np.linalg.norm(out[ok] - (pts[ok] + shift), axis=1)
    assert np.median(err) < 0.1 and np.percentile(err, 90) < 0.25
    assert np.all(score[ok] > 0.5)
    # a search too small to reach the true peak reports border peaks instead of a wrong answer
    _, _, ok_small = refine_ncc(g, b, pts, pts - 6, template=21, search=2)
    assert ok_small.mean() < 0.1


# ----------------------------------------------------------------------------- robustness: always a clear answer
def test_inputs_of_any_kind_give_matches_or_a_reason(fountain_small):
    a, b = fountain_small
    base = match_images(a, b)
    assert base.n_inliers >= 100 and base.reason == ""
    g16 = cv2.cvtColor(a, cv2.COLOR_BGR2GRAY).astype(np.uint16) * 257
    variants = {
        "grey": cv2.cvtColor(a, cv2.COLOR_BGR2GRAY),
        "16-bit": g16,
        "float": a.astype(np.float32) / 255.0,
    }
    for name, img in variants.items():
        m = match_images(img, b)
        assert m.n_inliers >= 0.7 * base.n_inliers, name
    # different sizes: B at 0.6×; coordinates stay in each image's own pixels
    small = cv2.resize(b, None, fx=0.6, fy=0.6, interpolation=cv2.INTER_AREA)
    m = match_images(a, small)
    assert m.n_inliers >= 50
    assert m.pts_b[:, 0].max() < small.shape[1] and m.pts_b[:, 1].max() < small.shape[0]
    # the matches agree with the full-size result mapped through the scale
    Fs = np.diag([1 / 0.6, 1 / 0.6, 1.0]).T @ base.model  # x_smallᵀ S⁻ᵀ F x_a = 0
    d = symmetric_epipolar_distance(Fs, *m.inlier_points())
    assert np.median(d) < 1.0
    # no texture, nothing valid, too small, unrelated noise → zero matches and a reason
    uniform = np.full((400, 500), 128, np.uint8)
    noise = np.random.default_rng(0).integers(0, 256, a.shape[:2], dtype=np.uint8)
    cases = {
        "texture": match_images(uniform, b),
        "masked": match_images(a, b, mask_a=np.zeros(a.shape[:2], bool)),
        "small": match_images(np.zeros((8, 9, 3), np.uint8), b),
        "descriptor": match_images(noise, b),
        "guided-texture": guided_match(uniform, b, lambda p: p, search_radius_px=10),
        "guided-prediction": guided_match(a, b, lambda p: np.full_like(p, np.nan), search_radius_px=10),
    }
    for word, m in cases.items():
        assert len(m) == 0 and m.n_inliers == 0, word
        assert m.reason, word
        assert word.split("-")[-1] in m.reason or "masked" in m.reason or "prediction" in m.reason, (word, m.reason)
    with pytest.raises(InputError, match="mask"):
        match_images(a, b, mask_a=np.ones((10, 10), bool))


def test_draw_matches_and_cli(fountain_small, tmp_path):
    a, b = fountain_small
    pa, pb = tmp_path / "a.png", tmp_path / "b.jpg"
    cv2.imwrite(str(pa), a)
    cv2.imwrite(str(pb), b)
    m = match_images(a, b)
    vis = draw_matches(a, b, m, tmp_path / "vis" / "m.png")
    back = cv2.imread(str(tmp_path / "vis" / "m.png"))
    assert back is not None and back.shape == vis.shape and vis.shape[1] == a.shape[1] + b.shape[1]
    assert not list((tmp_path / "vis").glob("*.tmp*"))
    # inlier lines are drawn green
    green = (vis[:, :, 1] > 200) & (vis[:, :, 0] < 50) & (vis[:, :, 2] < 50)
    assert green.sum() > 1000
    out = tmp_path / "out"
    r = subprocess.run([sys.executable, "-m", "photoreg", "match", str(pa), str(pb), "--out", str(out)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    rows = (out / "matches.csv").read_text().strip().splitlines()
    summary = json.loads((out / "matches.json").read_text())
    assert rows[0].startswith("xa,ya,xb,yb") and len(rows) - 1 == summary["n_matches"] > 100
    assert sum(int(r_.split(",")[-1]) for r_ in rows[1:]) == summary["n_inliers"]
    assert cv2.imread(str(out / "matches.png")) is not None
    # outputs get the usual file mode (the umask's), not the owner-only 0600 of a mkstemp temporary
    umask = os.umask(0)
    os.umask(umask)
    for f in ("matches.csv", "matches.json", "matches.png"):
        assert (out / f).stat().st_mode & 0o777 == 0o666 & ~umask, f
    blank = tmp_path / "blank.png"
    cv2.imwrite(str(blank), np.full((300, 300), 90, np.uint8))
    r = subprocess.run([sys.executable, "-m", "photoreg", "match", str(blank), str(pb), "--out", str(out)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 1 and "texture" in r.stdout
    r = subprocess.run([sys.executable, "-m", "photoreg", "match", str(tmp_path / "missing.png"), str(pb)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "missing.png" in r.stderr and "Traceback" not in r.stderr


# ----------------------------------------------------------------------------- synthetic grotto: photo ↔ scan render
@pytest.fixture(scope="module")
def grotto():
    from photoreg.synthetic import make_grotto

    return make_grotto(0, n_photos=2, scale=0.5)


def _perturbed(cam, deg, metres, seed):
    rng = np.random.default_rng(seed)
    ax = rng.normal(size=3)
    ax /= np.linalg.norm(ax)
    d = rng.normal(size=3)
    d /= np.linalg.norm(d)
    R = rotation_from_rvec(ax * math.radians(deg)) @ cam.R
    return cam.copy(R=R, t=-R @ (cam.center + metres * d))


def test_grotto_photo_vs_intensity_render_off_pose(grotto):
    """Photo ↔ intensity render from a viewpoint 5° / 10 cm off: correct = within 2 px of the truth
    (render index map → scan point → projected into the ground-truth photo camera)."""
    from photoreg.render import render_pinhole

    total = {"none": 0, "clahe": 0}
    for i, (photo, cam) in enumerate(zip(grotto.photos, grotto.cameras)):
        cam_r = _perturbed(cam, 5.0, 0.10, seed=1 + i).copy(dist=np.zeros(5))
        r = render_pinhole(grotto.scan, cam_r)
        for pre in ("none", "clahe"):
            m = match_images(photo, r.image_u8, mask_b=r.mask, config=MatchConfig.preset("render", preprocess=pre))
            err = np.linalg.norm(cam.project(r.points(m.pts_b)) - m.pts_a, axis=1)
            ok_inl = (np.nan_to_num(err, nan=1e9) < 2.0) & m.inliers
            total[pre] += int(ok_inl.sum())
            print(f"grotto photo {i} ↔ render ({pre}): {len(m)} matches, {m.n_inliers} inliers, "
                  f"{int(ok_inl.sum())} correct inliers")
            if pre != "clahe":
                continue
            assert ok_inl.sum() >= 50
            assert ok_inl.sum() / max(m.n_inliers, 1) >= 0.6
            # the index map gives the nearest scan point (splats ≈ 3 px here); along the pixel's ray
            # the matches are closer still
            err_s = np.linalg.norm(cam.project(r.surface_points(m.pts_b)) - m.pts_a, axis=1)
            assert np.mean(np.nan_to_num(err_s[m.inliers], nan=1e9) < 2.0) > 0.85
    # the measured lever: CLAHE on both images finds more correct matches than plain grey values
    assert total["clahe"] > 1.1 * total["none"]
    # the choice between renders is made by verification: the intensity render beats a blank one
    blank = np.zeros_like(r.image_u8)
    best, allm = match_candidates(photo, [(blank, r.mask), (r.image_u8, r.mask)],
                                  config=MatchConfig.preset("render"))
    assert best == 1 and allm[0].n_inliers == 0 and allm[1].n_inliers == m.n_inliers


def test_guided_match_along_predicted_positions(grotto):
    """Render → photo with an approximate photo pose (0.3° / 1 cm off): guided NCC along predictions."""
    from photoreg.render import render_pinhole

    photo, cam = grotto.photos[1], grotto.cameras[1]
    cam_r = _perturbed(cam, 5.0, 0.10, seed=2).copy(dist=np.zeros(5))
    r = render_pinhole(grotto.scan, cam_r)
    cam_approx = _perturbed(cam, 0.3, 0.01, seed=3)

    def predict(uv):
        return cam_approx.project(r.surface_points(uv))

    cfg = MatchConfig.preset("render_guided", verify="none")
    m = guided_match(r.image_u8, photo, predict, search_radius_px=12, mask_a=r.mask, config=cfg)
    truth = cam.project(r.surface_points(m.pts_a))
    err = np.linalg.norm(truth - m.pts_b, axis=1)
    pred_err = np.linalg.norm(truth - predict(m.pts_a), axis=1)
    print(f"guided: {len(m)} matches, median error {np.median(err):.2f} px (prediction {np.median(pred_err):.2f} px)")
    assert len(m) >= 100
    assert np.mean(err < 2.0) > 0.9
    # the matches are limited by the render's resampling (≈ 0.5–0.9 px), not by the prediction
    assert np.median(err) < min(1.0, 0.5 * np.median(pred_err))
    # the pair form (points and predictions as arrays) gives the same kind of result
    m2 = guided_match(r.image_u8, photo, (m.pts_a, predict(m.pts_a)), search_radius_px=12, mask_a=r.mask, config=cfg)
    err2 = np.linalg.norm(cam.project(r.surface_points(m2.pts_a)) - m2.pts_b, axis=1)
    assert len(m2) >= 0.8 * len(m) and np.mean(err2 < 2.0) > 0.9


def test_matches_container_roundtrip():
    m = Matches(np.arange(8.0).reshape(4, 2), np.arange(8.0).reshape(4, 2) + 1, np.ones(4),
                np.array([1, 0, 1, 1], bool), model=np.eye(3), model_kind="homography")
    s = m.subset(m.inliers)
    assert len(s) == 3 and s.n_inliers == 3
    w = m.swapped()
    assert np.array_equal(w.pts_a, m.pts_b) and np.allclose(w.model, np.eye(3))
    d = m.to_dict()
    assert d["n_matches"] == 4 and d["n_inliers"] == 3 and json.dumps(d)
    e = Matches.empty("nothing")
    assert len(e) == 0 and e.reason == "nothing" and e.pts_a.shape == (0, 2)


@pytest.mark.parametrize("toml, field", [
    ("[match]\nlevels = true\n", "[match.levels] expected an integer, got the boolean"),
    ("[match]\nratio = nan\n", "[match.ratio] expected a number, got nan"),
    ("[match]\nmax_features = -1\n", "[match.max_features] must be an integer ≥ 0"),
    ("[match]\nflann_checks = -4\n", "[match.flann_checks] must be an integer ≥ 1"),
    ("[match]\nflann_trees = 0\n", "[match.flann_trees] must be an integer ≥ 1"),  # was a cv2.error
    ("[match]\nransac_confidence = 7\n", "[match.ransac_confidence] must be a number > 0 and < 1"),
    ("[match]\nmin_matches = -3\n", "[match.min_matches]"),
])
def test_match_config_types_and_ranges_are_checked(tmp_path, toml, field):
    """A boolean is not a number, NaN not a value, and every numeric field has its range (they ran, or crashed
    in OpenCV)."""
    from photoreg.config import from_dict, load_toml

    p = tmp_path / "m.toml"
    p.write_text(toml)
    with pytest.raises(ConfigError) as e:
        from_dict(MatchConfig, load_toml(p)["match"], source=p, prefix="match")
    assert field in str(e.value) and "m.toml" in str(e.value), str(e.value)


def test_match_cli_config_file_and_flag_errors(tmp_path):
    """A non-table [match], a typo'd table, a non-UTF-8 file (tracebacks or ignored) and ``--threshold nan``
    (it ran) are refused, naming the file and the field, before any output."""
    img = tmp_path / "a.png"
    cv2.imwrite(str(img), np.full((64, 64), 90, np.uint8))
    out = tmp_path / "out"
    cases = [("match = 5\n", "[match] must be a table"), ("[matchh]\nlevels = 2\n", "[matchh] unknown table"),
             (b"\xff\xfe[match]\n", "not UTF-8")]
    for i, (text, want) in enumerate(cases):
        cfg = tmp_path / f"c{i}.toml"
        cfg.write_bytes(text if isinstance(text, bytes) else text.encode())
        r = subprocess.run([sys.executable, "-m", "photoreg", "match", str(img), str(img), "--config", str(cfg),
                            "--out", str(out)], capture_output=True, text=True, timeout=120)
        assert r.returncode == 2 and want in r.stderr and f"c{i}.toml" in r.stderr, r.stderr
        assert "Traceback" not in r.stderr and not out.exists()
    r = subprocess.run([sys.executable, "-m", "photoreg", "match", str(img), str(img), "--threshold", "nan",
                        "--out", str(out)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "[--threshold] must be a number > 0, got nan" in r.stderr, r.stderr
    assert not out.exists()

"""Relative orientation (pycolmap SfM), transfer into the scan frame, scan-anchored bundle adjustment.

Real data: Strecha et al., "On benchmarking camera calibration and multi-view stereo for high
resolution imagery", CVPR 2008 — fountain-P11 and Herz-Jesus-P8 (3072×2048, ground-truth cameras
from a laser scan, metres), via openMVG/SfM_quality_evaluation, in ../shared/data/sfm/strecha.

The issue's bar (median centre error < 1 cm, rotation < 0.05° for the cameras that were not seeds)
is stated for full resolution; tools/eval_strecha_transfer.py measures that. To stay within the test
time budget the SfM here runs at 1000 px (3.07× coarser pixels, 4096 features). We keep the *full*
1 cm / 0.05° bar anyway (measured at 1000 px: fountain 3.3 mm / 0.029°, Herz-Jesus 6.3 mm / 0.025°),
which is stricter than scaling it with the pixel size; pycolmap's run-to-run variation (threads)
is well inside that margin. The SfM uses the benchmark's K as known intrinsics: with a
self-calibrated principal point at the image centre the rotation bias is ~0.5° (the true one is
15–17 px off-centre), which no similarity can remove.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from photoreg.align import Sim3, adjust, estimate_similarity_robust, transfer, umeyama
from photoreg.camera import Camera, rotation_from_rvec
from photoreg.errors import InputError, RegistrationError
from photoreg.formats.strecha import read_strecha_cameras
from photoreg.sfm import SfMConfig, SfMModel, register_remaining, run_sfm, select_pairs

SFM_SIZE = 1000


def _strecha(shared_data, ds):
    folder = shared_data / "sfm" / "strecha" / ds
    if not folder.is_dir():
        pytest.skip(f"{folder} not found")
    return sorted((folder / "images").glob("*.jpg")), read_strecha_cameras(folder / "gt_dense_cameras")


def _intrinsics(gt):
    return {n: c.copy(R=np.eye(3), t=np.zeros(3)) for n, c in gt.items()}


def _seeds(names):
    return [names[0], names[len(names) // 2], names[-1]]


def _errors(cams, gt, names):
    return np.array([cams[n].pose_error(gt[n]) for n in names])  # (rotation deg, centre m)


@pytest.fixture(scope="module")
def fountain(shared_data, tmp_path_factory):
    images, gt = _strecha(shared_data, "fountain-P11")
    cfg = SfMConfig(max_image_size=SFM_SIZE, max_num_features=4096, num_threads=2)
    model = run_sfm(images, tmp_path_factory.mktemp("fountain"), config=cfg, known_cameras=_intrinsics(gt))
    return model, gt, [p.name for p in images]


@pytest.fixture(scope="module")
def herzjesus(shared_data, tmp_path_factory):
    """Herz-Jesus-P8 plus a flat grey photo that cannot be registered (no features)."""
    import cv2

    images, gt = _strecha(shared_data, "Herz-Jesus-P8")
    work = tmp_path_factory.mktemp("herzjesus")
    grey = work / "grey.png"
    cv2.imwrite(str(grey), np.full((666, 999), 128, np.uint8))
    cfg = SfMConfig(max_image_size=SFM_SIZE, max_num_features=4096, num_threads=2)
    model = run_sfm([*images, grey], work / "sfm", config=cfg, known_cameras=_intrinsics(gt))
    return model, gt, [p.name for p in images]


@pytest.mark.parametrize("which", ["fountain", "herzjesus"])
def test_strecha_transfer_from_three_seeds(which, request):
    model, gt, names = request.getfixturevalue(which)
    assert sorted(model.cameras) == names, model.unregistered
    assert model.summary()["mean_reprojection_error_px"] < 1.5  # full-resolution pixels (SfM at 1000 px)
    # known intrinsics held constant through the mapper, scaled back to full resolution exactly
    for n in names:
        c, g = model.cameras[n], gt[n]
        assert abs(c.fx - g.fx) < 1e-6 and abs(c.cy - g.cy) < 1e-6, n
    seeds = _seeds(names)
    sim, out, rep = transfer(model, {n: gt[n] for n in seeds})
    others = [n for n in names if n not in seeds]
    e = _errors(out.cameras, gt, others)
    assert np.median(e[:, 1]) < 0.01, e
    assert np.median(e[:, 0]) < 0.05, e
    assert e[:, 1].max() < 0.03 and e[:, 0].max() < 0.1, e
    # the report gives the seed residuals, and they agree with a recomputation
    for n in seeds:
        r_deg, c_m = out.cameras[n].pose_error(gt[n])
        assert rep["seeds"][n]["centre_residual"] == pytest.approx(c_m, abs=1e-9)
        assert rep["seeds"][n]["rotation_residual_deg"] == pytest.approx(r_deg, abs=1e-9)
        assert c_m < 0.02 and r_deg < 0.1
    # the whole model moved: points too (fountain's scene is ~5-10 m from the cameras)
    d = np.linalg.norm(out.points3d - np.median(out.points3d, axis=0), axis=1)
    assert 1.0 < np.median(d) < 20.0
    assert np.allclose(out.points3d, sim.apply(model.points3d))
    if which == "herzjesus":
        # the three seed centres are nearly collinear: the orientations fix the roll about their line
        assert rep["init"] == "orientations"
        _, out2, _ = transfer(model, {n: gt[n] for n in seeds}, use_orientations=False)
        e2 = _errors(out2.cameras, gt, others)
        assert np.median(e2[:, 0]) > 3 * np.median(e[:, 0]), (e2, e)
        # the flat grey photo is reported with a reason
        assert "grey.png" in model.unregistered
        assert "features" in model.unregistered["grey.png"]


def test_register_remaining_by_resection(fountain):
    """A registered photo taken out of the model comes back by resection on the tracks (scan frame)."""
    model, gt, names = fountain
    _, scan_model, _ = transfer(model, {n: gt[n] for n in _seeds(names)})
    drop = "0004.jpg"
    m = scan_model.copy()
    ref = m.cameras.pop(drop)
    m.tracks = [[(n, p) for n, p in tr if n != drop] for tr in m.tracks]
    m.keypoint_points.pop(drop)
    m.unregistered[drop] = "taken out for the test"
    out, rep = register_remaining(m)
    assert rep[drop]["registered"], rep
    assert drop not in out.unregistered and drop in out.cameras
    r_deg, c_m = out.cameras[drop].pose_error(ref)
    assert r_deg < 0.02 and c_m < 0.005, (r_deg, c_m)
    r_deg, c_m = out.cameras[drop].pose_error(gt[drop])
    assert r_deg < 0.05 and c_m < 0.01, (r_deg, c_m)
    assert rep[drop]["rmse_px"] < 2.0
    assert rep[drop]["inliers"] > 100
    # the photo rejoined the tracks of its inlier points
    assert 100 < len(out.observations(drop)[1]) <= rep[drop]["inliers"]


def test_sfm_with_photoreg_features(shared_data, tmp_path):
    """Pyramid SIFT + NCC matches written into the COLMAP database, verified and mapped by pycolmap.

    Five fountain photos at 800 px, sequential pairs (overlap 2, 7 pairs). Measured: 5/5 registered,
    ~660 points, 0.37 px, the two non-seed cameras at 0.02° / 4 mm. Bars: 0.1° and 1.5 cm (3.8× coarser
    pixels than full resolution, few points).
    """
    images, gt = _strecha(shared_data, "fountain-P11")
    images = images[:5]
    cfg = SfMConfig(features="photoreg", pairing="sequential", sequential_overlap=2, max_image_size=800,
                    num_threads=2, match_options={"levels": 1})
    model = run_sfm(images, tmp_path, config=cfg, known_cameras=_intrinsics({p.name: gt[p.name] for p in images}))
    names = [p.name for p in images]
    assert sorted(model.cameras) == names, model.unregistered
    assert model.stats["pairs"] == 7
    assert model.num_points > 300
    assert model.summary()["mean_reprojection_error_px"] < 1.0
    assert model.track_lengths().min() >= 2
    seeds = _seeds(names)
    _, out, _ = transfer(model, {n: gt[n] for n in seeds})
    e = _errors(out.cameras, gt, [n for n in names if n not in seeds])
    assert e[:, 0].max() < 0.1 and e[:, 1].max() < 0.015, e


def test_sfm_interrupted_in_matching_resumes_with_the_pairs_it_had(shared_data, tmp_path):
    """Hours of matching on hundreds of photos were lost when a run was killed: the database went with the step's
    temporary folder and was made again. With ``reuse_database`` (what register does, in a folder that outlives a
    killed run), a database whose feature extraction finished is kept and only the pairs it lacks are matched.

    Interruption emulated on five fountain photos at 600 px: one photo's pairs are deleted, and one kept pair's
    inliers halved (a marker: a pair matched again would have them all back)."""
    from photoreg._colmap import pycolmap

    images, gt = _strecha(shared_data, "fountain-P11")
    images = images[:5]
    cfg = SfMConfig(max_image_size=600, max_num_features=2048, num_threads=2)
    known = _intrinsics({p.name: gt[p.name] for p in images})
    work = tmp_path / "sfm"
    m1 = run_sfm(images, work, config=cfg, known_cameras=known, reuse_database=True)
    assert m1.stats["reused_database"] is None and len(m1.cameras) == 5
    db_path = work / "database.db"
    with pycolmap.Database.open(db_path) as db:
        ids = {im.name: im.image_id for im in db.read_all_images()}
        n_pairs = db.num_matched_image_pairs()
        gone = ids[images[2].name]
        for other in ids.values():
            if other != gone and db.exists_matches(gone, other):
                db.delete_matches(gone, other)
                db.delete_two_view_geometry(gone, other)
        a, b = ids[images[0].name], ids[images[1].name]
        tvg = db.read_two_view_geometry(a, b)
        full = len(tvg.inlier_matches)
        tvg.inlier_matches = tvg.inlier_matches[: full // 2]
        db.update_two_view_geometry(a, b, tvg)
        kept = db.num_matched_image_pairs()
    assert kept < n_pairs
    m2 = run_sfm(images, work, config=cfg, known_cameras=known, reuse_database=True)
    assert m2.stats["reused_database"] == {"photos": 5, "matched_pairs": kept}
    assert len(m2.cameras) == 5
    with pycolmap.Database.open(db_path) as db:
        assert db.num_matched_image_pairs() == n_pairs  # the lost pairs matched again
        assert len(db.read_two_view_geometry(a, b).inlier_matches) == full // 2  # the kept pair was not
    # the same model up to its similarity: relative rotations between the photos agree
    from photoreg.align import rotation_angle_deg

    n0 = images[0].name
    for p in images[1:]:
        r1 = m1.cameras[p.name].R @ m1.cameras[n0].R.T
        r2 = m2.cameras[p.name].R @ m2.cameras[n0].R.T
        assert rotation_angle_deg(r1 @ r2.T) < 0.2, p.name
    m3 = run_sfm(images, work, config=cfg, known_cameras=known)  # not asked: made again
    assert m3.stats["reused_database"] is None


def test_retrieval_pairs_follow_the_capture_order(shared_data):
    """Vocabulary-free retrieval pairing: fountain was shot along an arc, so similar photos are neighbours."""
    import cv2

    images, _ = _strecha(shared_data, "fountain-P11")
    thumbs = {p.name: cv2.imread(str(p), cv2.IMREAD_REDUCED_GRAYSCALE_4) for p in images}
    names = [p.name for p in images]
    pairs = select_pairs(names, "retrieval", neighbors=2, images=thumbs)
    idx = {n: i for i, n in enumerate(names)}
    gaps = np.array([abs(idx[a] - idx[b]) for a, b in pairs])
    assert len(pairs) <= len(names) * 3  # linear in the number of photos, not quadratic
    assert np.mean(gaps <= 2) >= 0.8, sorted(zip(gaps, pairs))
    assert all((names[i], names[i + 1]) in pairs for i in range(len(names) - 1))


def test_select_pairs_sequential_and_spatial():
    names = [f"{i:02d}.jpg" for i in range(10)]
    seq = select_pairs(names, "sequential", overlap=3)
    assert len(seq) == sum(min(3, 9 - i) for i in range(10))
    pos = {n: np.array([i * 1.0, 0.0, 0.0]) for i, n in enumerate(names)}
    pos["05.jpg"] = np.array([100.0, 0, 0])  # far away: paired only with its nearest neighbours
    sp = select_pairs(names, "spatial", neighbors=2, positions=pos)
    partners = sorted({b if a == "05.jpg" else a for a, b in sp if "05.jpg" in (a, b)})
    assert partners == ["08.jpg", "09.jpg"]
    with pytest.raises(InputError):
        select_pairs(names, "spatial")


def test_sfm_refuses_a_truncated_photo_naming_it(tmp_path):
    """SfM read photos with cv2.imread, which decodes a truncated JPEG into a grey lower part with only an OpenCV
    warning: it went on to match it. Photos are read by formats.read_image, which names the file and the fault."""
    import cv2

    rng = np.random.default_rng(0)
    paths = []
    for n in ("a.jpg", "b.jpg"):
        paths.append(tmp_path / n)
        assert cv2.imwrite(str(paths[-1]), rng.integers(0, 256, (48, 64, 3), dtype=np.uint8))
    data = paths[1].read_bytes()
    paths[1].write_bytes(data[: len(data) // 2])
    with pytest.raises(InputError) as ei:
        run_sfm(paths, tmp_path / "work", config=SfMConfig(num_threads=1))
    assert str(paths[1]) in str(ei.value) and "truncated" in str(ei.value)


# ============================================================================ similarity
def _random_sim(rng) -> Sim3:
    return Sim3(float(rng.uniform(0.2, 5.0)), rotation_from_rvec(rng.normal(size=3)), rng.normal(size=3) * 10)


def test_umeyama_recovers_a_similarity():
    rng = np.random.default_rng(1)
    S = _random_sim(rng)
    X = rng.normal(size=(20, 3))
    est = umeyama(X, S.apply(X))
    assert est.s == pytest.approx(S.s, rel=1e-10)
    assert np.allclose(est.R, S.R, atol=1e-10) and np.allclose(est.t, S.t, atol=1e-9)
    rigid = umeyama(X, S.apply(X), scale=False)
    assert rigid.s == 1.0
    # weights: a grossly wrong pair with zero weight has no influence
    Y = S.apply(X)
    Y[0] += 50
    w = np.ones(20)
    w[0] = 0
    est = umeyama(X, Y, weights=w)
    assert np.allclose(est.apply(X[1:]), Y[1:], atol=1e-9)
    with pytest.raises(RegistrationError):
        umeyama(np.outer(np.arange(5.0), [1, 2, 3]), np.outer(np.arange(5.0), [1, 2, 3]))


def test_robust_similarity_with_outliers():
    rng = np.random.default_rng(2)
    S = _random_sim(rng)
    X = rng.uniform(-5, 5, size=(200, 3))
    Y = S.apply(X) + rng.normal(0, 0.001, X.shape)
    bad = rng.choice(200, 60, replace=False)
    Y[bad] += rng.normal(0, 3, (60, 3)) + 1.0
    est, inl = estimate_similarity_robust(X, Y, threshold=0.01)
    truth = np.ones(200, bool)
    truth[bad] = False
    assert (inl == truth).mean() > 0.99
    assert est.s == pytest.approx(S.s, rel=1e-3)
    assert math.degrees(np.arccos(np.clip((np.trace(est.R @ S.R.T) - 1) / 2, -1, 1))) < 0.01
    with pytest.raises(RegistrationError):
        estimate_similarity_robust(X, rng.normal(size=X.shape) * 100, threshold=1e-6, max_iterations=300)


def _toy_model(cams: dict[str, Camera], S: Sim3, rng, noise_deg=0.0, noise_c=0.0, points=None) -> SfMModel:
    """The cameras (and points) expressed in an arbitrary SfM frame: X_sfm = S⁻¹(X_scan), plus noise."""
    Si = S.inverse()
    out = {}
    for n, c in cams.items():
        cc = Si.apply_camera(c)
        dR = rotation_from_rvec(rng.normal(size=3) * math.radians(noise_deg) / math.sqrt(3))
        out[n] = cc.with_center(dR @ cc.R, cc.center + rng.normal(size=3) * noise_c * Si.s)
    P = np.zeros((0, 3)) if points is None else Si.apply(points)
    return SfMModel(cameras=out, points3d=P, colors=None, tracks=[[] for _ in range(len(P))])


def test_transfer_log_line_gives_units(caplog):
    """The transfer's line said 'scale 0.236271 … centre rms 0.007011' without units: the scale is scan units per
    SfM unit, the centre residual in scan units (metres)."""
    import logging

    rng = np.random.default_rng(5)
    cams = {f"c{i}": Camera.look_at([i * 0.5, (i % 3) * 0.4, 1.5 + (i % 2) * 0.3], [1.0, 5, 1.2], width=1000,
                                    height=800, f=900, name=f"c{i}") for i in range(6)}
    S = _random_sim(rng)
    model = _toy_model(cams, S, rng, noise_deg=0.01, noise_c=0.002)
    with caplog.at_level(logging.INFO, logger="photoreg.align"):
        sim, _, rep = transfer(model, {n: cams[n] for n in ("c0", "c2", "c3", "c5")})
    line = next(m for m in caplog.messages if m.startswith("transfer: scale"))
    assert f"scale {sim.s:.6g} (scan units per SfM unit)" in line, line
    assert f"centre rms {rep['centre_rms']:.4g} m (scan units)" in line, line


def test_transfer_collinear_seeds_needs_orientations():
    rng = np.random.default_rng(3)
    cams = {f"c{i}": Camera.look_at([i * 0.5, 0, 1.5], [i * 0.5 + 0.3, 5, 1.2], width=1000, height=800, f=900,
                                    name=f"c{i}") for i in range(8)}
    S = _random_sim(rng)
    model = _toy_model(cams, S, rng, noise_deg=0.01, noise_c=0.002)
    seeds = {n: cams[n] for n in ("c0", "c3", "c7")}  # on one line
    sim, out, rep = transfer(model, seeds)
    assert rep["init"] == "orientations"
    e = _errors(out.cameras, cams, [n for n in cams if n not in seeds])
    assert e[:, 0].max() < 0.05 and e[:, 1].max() < 0.01, e
    # without orientations the roll about the line rests on the centres' 2 mm noise ...
    _, out2, rep2 = transfer(model, seeds, use_orientations=False)
    e2 = _errors(out2.cameras, cams, [n for n in cams if n not in seeds])
    assert not rep2["used_orientations"]
    assert e2[:, 0].max() > 10 * e[:, 0].max(), (e2, e)
    # ... and with exactly collinear centres it is undetermined: refused, not guessed
    exact = _toy_model(cams, S, rng)
    with pytest.raises(RegistrationError, match="collinear"):
        transfer(exact, seeds, use_orientations=False)
    # one seed alone cannot fix the scale ...
    with pytest.raises(RegistrationError):
        transfer(model, {"c0": cams["c0"]})
    # ... one seed plus scan point pairs (20% wrong) can
    P = rng.uniform([-2, 3, 0], [4, 8, 3], size=(100, 3))
    model_p = _toy_model(cams, S, np.random.default_rng(4), points=P)
    Q = P.copy()
    Q[:20] += rng.normal(0, 1.0, (20, 3)) + 0.5
    sim, out3, rep3 = transfer(model_p, {"c0": cams["c0"]}, point_pairs=(model_p.points3d, Q), point_sigma=0.01)
    assert rep3["point_inliers"] == 80
    e3 = _errors(out3.cameras, cams, list(cams))
    assert e3[:, 0].max() < 1e-5 and e3[:, 1].max() < 1e-6, e3  # degrees (acos precision), metres
    assert rep3["point_residual_rms_inliers"] < 1e-6


# ============================================================================ scan-anchored BA
def _room_points(rng, n):
    """Points on the inside of a 3 × 3 × 2.5 m room (floor, ceiling, back, left, right walls), bumpy by ±3 cm."""
    face = rng.integers(0, 5, n)
    u, v = rng.uniform(0, 1, n), rng.uniform(0, 1, n)
    b = rng.uniform(-0.03, 0.03, n)
    walls = [np.stack([-1.5 + 3 * u, 3 * v, b], 1), np.stack([-1.5 + 3 * u, 3 * v, 2.5 + b], 1),
             np.stack([-1.5 + 3 * u, 3 + b, 2.5 * v], 1), np.stack([-1.5 + b, 3 * u, 2.5 * v], 1),
             np.stack([1.5 + b, 3 * u, 2.5 * v], 1)]
    return np.choose(face[:, None], walls)


@pytest.fixture(scope="module")
def ba_case():
    """Eight photos in a ~3 m room, 0.3 px noise; 120 control points per photo with 5% gross errors (8–30 px).

    The SfM model starts with every camera wrong (0.5° / 3 cm, also the first one), focal +1.5 %,
    k1 +30 %, k2 = 0, SfM points 1 cm off; "im3" has no control (tied by SfM points only); "im5" is
    not registered in the model (resected from its control inside adjust).
    """
    rng = np.random.default_rng(0)
    X = _room_points(rng, 6000)
    dist = [-0.12, 0.03, 0, 0, 0]
    gt = {}
    for i in range(8):
        eye = [-1.0 + 2.0 * i / 7, 0.3 + 0.1 * (i % 2), 1.3 + 0.1 * (i % 3)]
        tgt = [-1.2 * math.sin(0.9 * (i - 3.5) / 3.5), 3.0, 1.0 + 0.3 * (i % 2)]
        c = Camera.look_at(eye, tgt, width=1200, height=900, f=950.0, dist=dist, name=f"im{i}")
        gt[c.name] = c.copy(cx=603.2, cy=446.1)
    control, tracks, n_bad = {}, [[] for _ in range(len(X))], 0
    for name, c in gt.items():
        uv = c.project(X)
        vis = np.flatnonzero(np.isfinite(uv).all(1) & c.in_image(np.nan_to_num(uv, nan=-1e9), margin=2))
        uv = uv[vis] + rng.normal(0, 0.3, (len(vis), 2))
        is_c = np.zeros(len(vis), bool)
        is_c[rng.choice(len(vis), 120, replace=False)] = True
        uvc = uv[is_c].copy()
        k = len(uvc) // 20
        uvc[:k] += rng.choice([-1, 1], (k, 2)) * rng.uniform(8, 30, (k, 2))
        if name != "im3":
            control[name] = (uvc, X[vis[is_c]])
            n_bad += k
        for j, p in zip(vis[~is_c], uv[~is_c]):
            tracks[j].append((name, p))
    keep = [i for i in range(len(X)) if len(tracks[i]) >= 2]
    pert = {}
    for n, c in gt.items():
        dR = rotation_from_rvec(rng.normal(size=3) / math.sqrt(3) * math.radians(0.5))
        pc = c.copy(fx=c.fx * 1.015, fy=c.fy * 1.015, dist=[c.dist[0] * 1.3, 0, 0, 0, 0])
        pert[n] = pc.with_center(dR @ c.R, c.center + rng.normal(0, 0.03, 3))
    cams = {n: c for n, c in pert.items() if n != "im5"}
    model = SfMModel(cameras=cams, points3d=X[keep] + rng.normal(0, 0.01, (len(keep), 3)), colors=None,
                     tracks=[tracks[i] for i in keep], camera_ids={n: 1 for n in gt},
                     intrinsics={n: c.copy(R=np.eye(3), t=np.zeros(3)) for n, c in pert.items()},
                     camera_models={1: "RADIAL"}, unregistered={"im5": "not registered by SfM"})
    return model, control, gt, pert, n_bad


def test_adjust_with_fixed_control_recovers_cameras(ba_case):
    model, control, gt, pert, n_bad = ba_case
    e0 = _errors(pert, gt, sorted(gt))
    assert e0[:, 0].min() > 0.1 and e0[0, 0] > 0.1 and e0[0, 1] > 0.01  # the first camera is wrong too
    out, rep = adjust(model, control)
    assert rep["resected"]["im5"]["registered"], rep["resected"]
    assert sorted(out.cameras) == sorted(gt)
    e = _errors(out.cameras, gt, sorted(gt))
    assert e[:, 0].max() < 0.02, e  # degrees
    assert e[:, 1].max() < 0.002, e  # metres
    for n, c in out.cameras.items():
        assert abs(c.fx / gt[n].fx - 1) < 0.002 and abs(c.fy / gt[n].fy - 1) < 0.002, (n, c.fx)
        assert abs(c.dist[0] / gt[n].dist[0] - 1) < 0.10, (n, c.dist)
    # the control points did not move; the reconstruction still holds them exactly
    assert rep["control_max_shift"] == 0.0
    rec = out.reconstruction
    for n, ids in rep["control_point_ids"].items():
        used = np.array([rec.point3D(int(i)).xyz for i in ids])
        given = control[n][1]
        # every adjusted control point is one of the given scan points, bit for bit
        assert all((np.abs(given - p).sum(axis=1) == 0).any() for p in used), n
    # the gross control errors were rejected (and about only those)
    assert n_bad * 0.8 <= rep["rejected_control"] <= n_bad * 1.5, (rep["rejected_control"], n_bad)
    assert rep["control_rmse_before"] > 5 and rep["control_rmse_after"] < 0.6
    assert rep["sfm_rmse_after"] < 0.5
    assert rep["images"]["im0"]["rotation_change_deg"] == pytest.approx(
        out.cameras["im0"].pose_error(pert["im0"])[0], abs=1e-9)
    # SfM points moved towards the truth: their reprojection agrees with the noise level
    errs = out.reprojection_errors()
    assert np.median(np.concatenate(list(errs.values()))) < 0.5


def test_adjust_of_a_georeferenced_model_is_as_accurate(ba_case):
    """The same case at UTM coordinates: adjust works in a local frame, so the cameras come out as accurate as
    in the local case and the control points are still the given ones, bit for bit."""
    from photoreg.align import transform_model

    model, control, gt, pert, n_bad = ba_case
    geo = np.array([512345.0, 5412345.0, 312.0])
    shift = Sim3(1.0, np.eye(3), geo)
    out, rep = adjust(transform_model(model, shift), {n: (uv, X + geo) for n, (uv, X) in control.items()})
    o = np.array(rep["local_origin"])  # the points' rounded median, the small z left alone
    assert np.abs(o[:2] - geo[:2]).max() < 10 and o[2] == 0.0 and np.all(o == np.round(o))
    gt_geo = {n: c.shifted(-geo) for n, c in gt.items()}
    e = _errors(out.cameras, gt_geo, sorted(gt))
    assert e[:, 0].max() < 0.02 and e[:, 1].max() < 0.002, e
    assert rep["control_rmse_after"] < 0.6 and rep["control_max_shift"] == 0.0
    rec = out.reconstruction
    for n, ids in rep["control_point_ids"].items():
        used = np.array([rec.point3D(int(i)).xyz for i in ids])
        given = control[n][1] + geo
        assert all((np.abs(given - p).sum(axis=1) == 0).any() for p in used), n


def test_adjust_needs_control_or_fixed_images(ba_case):
    model = ba_case[0]
    with pytest.raises(InputError):
        adjust(model, {})
    with pytest.raises(InputError):
        adjust(model, {"im0": (np.zeros((3, 2)), np.zeros((4, 3)))})

"""The main job end to end: ``register_project`` on a small synthetic grotto (no poses given).

Ground truth: :func:`photoreg.synthetic.make_grotto` (exact cameras, intrinsics and distortion).
Also: resuming after a kill, skipped photos with reasons, camera files that pycolmap reads back.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from photoreg.camera import Camera

N_PHOTOS = 7


@pytest.fixture(scope="module")
def grotto_project(tmp_path_factory):
    from photoreg.synthetic import make_grotto

    root = tmp_path_factory.mktemp("grotto")
    scene = make_grotto(0, n_photos=N_PHOTOS, scale=0.5)
    scene.save(root)
    return root


def _gt(root: Path) -> dict[str, Camera]:
    gt = json.loads((root / "ground_truth.json").read_text())
    return {Path(c["image"]).name: Camera.from_dict(c) for c in gt["cameras"]}


@pytest.fixture(scope="module")
def registered(grotto_project, tmp_path_factory):
    from photoreg.pipeline.register import RegisterConfig, register_project

    root = tmp_path_factory.mktemp("reg") / "project"
    shutil.copytree(grotto_project, root)
    # a photo that cannot be decoded and one that shows nothing of the scene
    (root / "photos" / "IMG_9998.jpg").write_bytes(b"\xff\xd8\xff\xe0 truncated")
    rng = np.random.default_rng(0)
    import cv2

    cv2.imwrite(str(root / "photos" / "IMG_9999.jpg"), rng.integers(0, 255, (600, 800, 3), dtype=np.uint8))
    t0 = time.perf_counter()
    rep = register_project(root, config=RegisterConfig(seeds=3), ground_truth=_gt(root))
    return root, rep, time.perf_counter() - t0


def test_every_photo_registered_close_to_ground_truth(registered):
    from photoreg.pipeline.register import evaluate_against_ground_truth

    root, rep, seconds = registered
    gt = _gt(root)
    cams = {n: Camera.from_dict(d) for n, d in rep["cameras"].items()}
    ev = evaluate_against_ground_truth(cams, gt)
    assert ev["registered"] == N_PHOTOS, rep["skipped"]
    med = ev["median"]
    print(f"register: {seconds:.0f} s, median rotation {med['rotation_deg']:.4f}°, centre "
          f"{med['centre_m'] * 1000:.2f} mm, focal {med['focal_rel'] * 100:.3f} %, k1 {med['k1_rel'] * 100:.1f} %")
    # Bars measured for this small scene (800×600 photos, 0.4° scan): see the issue note for the
    # full-size demo figures.
    assert med["rotation_deg"] < 0.1
    assert med["centre_m"] < 0.01
    assert med["focal_rel"] < 0.01
    worst = max(r["rotation_deg"] for r in ev["per_image"].values() if r)
    assert worst < 0.3


def test_skipped_photos_are_named_with_reasons(registered):
    _, rep, _ = registered
    assert "IMG_9998.jpg" in rep["skipped"] and "unreadable" in rep["skipped"]["IMG_9998.jpg"]
    assert "IMG_9999.jpg" in rep["skipped"]
    html = (Path(rep["project"]) / "report" / "report.html").read_text()
    assert "Against ground truth" in html and rep["ground_truth"]["registered"] == N_PHOTOS


def test_camera_files_are_read_back(registered):
    import pycolmap

    from photoreg.formats.cameras import read_cameras

    root, rep, _ = registered
    cams = {n: Camera.from_dict(d) for n, d in rep["cameras"].items()}
    rec = pycolmap.Reconstruction(str(root / "cameras" / "colmap"))
    assert rec.num_reg_images() == len(cams)
    # the adjusted SfM tie points with their tracks: what COLMAP / OpenMVS take depth ranges and neighbour views
    # from (the scan control points, exported before, are mostly one photo's each: mean track length 1.0)
    assert rec.num_points3D() > 1000 and rec.compute_mean_reprojection_error() < 1.5, rec.summary()
    assert np.mean([p.track.length() for p in rec.points3D.values()]) > 2.0, rec.summary()
    assert all(sum(p.has_point3D() for p in im.points2D) > 100 for im in rec.images.values()), rec.summary()
    for fmt in ("colmap", "metashape", "opencv", "nerfstudio"):
        back = {c.name: c for c in read_cameras(root / "cameras" / fmt)}
        for n, c in cams.items():
            b = back.get(n) or back.get(Path(n).stem)
            assert b is not None, (fmt, n, sorted(back))
            assert np.abs(b.R - c.R).max() < 1e-9 and np.abs(b.center - c.center).max() < 1e-9, fmt
            assert abs(b.fx - c.fx) < 1e-6 and np.abs(b.dist - c.dist).max() < 1e-9, fmt
    # OpenMVS: the scan control points with their views, the resampled photos where scene.mvs says
    from photoreg.formats.openmvs import read_mvs

    sc = read_mvs(root / "cameras" / "openmvs" / "scene.mvs", points=True)
    assert len(sc.vertices) > 1000 and all(len(v[0]) >= 2 for v in sc.views)  # each point links a pair of views
    assert all((root / "cameras" / "openmvs" / im["name"]).is_file() for im in sc.images)
    # nerfstudio's file_path is relative to transforms.json: it must reach the photos
    doc = json.loads((root / "cameras" / "nerfstudio" / "transforms.json").read_text())
    assert all((root / "cameras" / "nerfstudio" / fr["file_path"]).is_file() for fr in doc["frames"])
    # texturing takes register's cameras/ folder as it is (its OpenCV export)
    from photoreg.formats.cameras import read_posed_cameras

    posed = {c.name: c for c in read_posed_cameras(root / "cameras")}
    assert set(posed) == set(cams) and all(np.abs(posed[n].P - c.P).max() < 1e-6 for n, c in cams.items())


def test_register_compares_with_reference_cameras(registered, tmp_path):
    """``--reference``: a finished project resumes every step and reports each photo's error against
    reference cameras in any format the camera readers take (the demo's ground_truth.json here, and the
    run's own COLMAP export, which must agree with the run to rounding)."""
    root, rep, _ = registered
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    base = [sys.executable, "-m", "photoreg", "register", str(root)]
    r = subprocess.run(base + ["--reference", str(root / "ground_truth.json")], env=env, capture_output=True,
                       text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "IMG_0001.jpg: rotation" in r.stdout and "median: rotation" in r.stdout
    assert "photos (this run: " in r.stdout and "steps resumed: 01_sfm, 02_seeds" in r.stdout, r.stdout
    assert "registered (this run: " in (root / "report" / "report.html").read_text()
    ev = json.loads((root / "report" / "report.json").read_text())["ground_truth"]
    assert ev["registered"] == len(rep["registered"]) and ev["median"]["rotation_deg"] < 0.05
    r = subprocess.run(base + ["--reference", str(root / "cameras" / "colmap")], env=env, capture_output=True,
                       text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    ev = json.loads((root / "report" / "report.json").read_text())["ground_truth"]
    # our own COLMAP export read back: equal to float rounding (acos resolves ~1e-6° near 0; the text has 17 digits)
    assert ev["median"]["rotation_deg"] < 1e-5 and ev["median"]["centre_m"] < 1e-6
    bad = tmp_path / "other.json"
    bad.write_text(json.dumps({"cameras": [dict(rep["cameras"]["IMG_0001.jpg"], name="DSC_1.jpg")]}))
    r = subprocess.run(base + ["--reference", str(bad)], env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode != 0 and "other.json" in r.stderr and "DSC_1.jpg" in r.stderr, r.stderr[-2000:]


def test_pmvs_and_bundler_exports_carry_resampled_photos(registered):
    """The photos have distortion and an off-centre principal point, which PMVS and Bundler cannot hold
    (nor mvs-texturing the distortion):
    their folders get the photos resampled into cameras they can. A scan point must show the same image
    content in the photo (through its own camera) and in the resampled image (through the exported one):
    correlation over ~1500 points ≥ 0.999, and clearly above the same with a 1 px shift (measured on the
    demo: 0.9998 against 0.997)."""
    import cv2

    from photoreg.formats import load_scan
    from photoreg.formats.cameras import read_cameras

    root, rep, _ = registered
    cams = {n: Camera.from_dict(d) for n, d in rep["cameras"].items()}
    X = load_scan(next((root / "scan").iterdir())).xyz[::40]

    def sample(img, uv):
        m = uv.astype(np.float32).reshape(-1, 1, 2)
        return cv2.remap(img, m[..., 0], m[..., 1], cv2.INTER_LINEAR).ravel()

    for fmt in ("pmvs", "bundler", "mvstex", "openmvs"):
        back = read_cameras(root / "cameras" / fmt)
        assert len(back) == len(cams), rep["steps"]["export"]
        for i, b in enumerate(back[:2]):
            name = Path(b.name).name
            own = cams[name]
            assert not b.has_distortion
            img = root / "cameras" / fmt / {"pmvs": f"visualize/{i:08d}.jpg", "openmvs": f"images/{b.name}"}.get(
                fmt, b.name)
            a_img = cv2.imread(str(root / "photos" / name), cv2.IMREAD_GRAYSCALE).astype(np.float32)
            b_img = cv2.imread(str(img), cv2.IMREAD_GRAYSCALE).astype(np.float32)
            uv0, d0 = own.project(X, return_depth=True)
            uv1 = b.project(X)
            ok = (d0 > 0) & np.all((uv0 > 5) & (uv0 < [own.width - 6, own.height - 6]), axis=1) & \
                np.all((uv1 > 5) & (uv1 < [b.width - 6, b.height - 6]), axis=1)
            assert ok.sum() > 500
            va, vb = sample(a_img, uv0[ok]), sample(b_img, uv1[ok])
            shifted = sample(b_img, uv1[ok] + [1.0, 0.0])
            r, r_shift = np.corrcoef(va, vb)[0, 1], np.corrcoef(va, shifted)[0, 1]
            assert r >= 0.999 and (1 - r) < 0.5 * (1 - r_shift), (fmt, name, r, r_shift)
    # Bundler's points carry their view lists (Bundle2PMVS / CMVS read them), in the resampled cameras' pixels
    from photoreg.formats.bundler import read_bundle_out

    b = read_bundle_out(root / "cameras" / "bundler" / "bundle.out")
    back = read_cameras(root / "cameras" / "bundler")
    assert len(b.points) > 100 and all(len(v) >= 2 for v in b.views)
    res = []
    for X, v in zip(b.points[::10], b.views[::10]):
        for ci, _key, x, y in v:
            c = back[int(ci)]
            res.append(np.linalg.norm(c.project(X[None])[0] - [x + (c.width - 1) / 2, (c.height - 1) / 2 - y]))
    assert np.median(res) < 1.0 and np.percentile(res, 95) < 3.0, (np.median(res), np.percentile(res, 95))


def test_killed_run_resumes_from_last_finished_step(grotto_project, tmp_path):
    root = tmp_path / "project"
    shutil.copytree(grotto_project, root)
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    cmd = [sys.executable, "-m", "photoreg", "-q", "register", str(root), "--seeds", "2"]
    p = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    done = root / "work" / "01_sfm" / "step.json"

    def checkpoints():  # photos the control step has finished (its per-photo checkpoints)
        return sorted(q.stem for d in (root / "work").glob(".04_control.partial-*") for q in d.glob("*.json"))

    t0 = time.time()
    while len(checkpoints()) < 2 and p.poll() is None and time.time() - t0 < 900:
        time.sleep(0.2)
    os.killpg(p.pid, signal.SIGKILL)
    p.wait()
    kept = checkpoints()
    assert done.exists() and len(kept) >= 2, ("the run did not reach the control step", kept)
    first = json.loads(done.read_text())["finished"]
    mtime = done.stat().st_mtime_ns
    assert not (root / "work" / "07_export").exists()
    r = subprocess.run(cmd[:3] + cmd[4:], env=env, capture_output=True, text=True, timeout=1200)  # not quiet
    assert r.returncode == 0, r.stderr[-2000:]
    assert done.stat().st_mtime_ns == mtime and json.loads(done.read_text())["finished"] == first
    # the photos the killed run had finished in the control step are not located again
    again = [ln for ln in r.stdout.splitlines() if ln.strip().startswith("control ")]
    assert not [n for n in kept if any(f"control {n}:" in ln for ln in again)], (kept, again)
    assert len(again) == N_PHOTOS - len(kept), (kept, again)
    assert not checkpoints()
    assert (root / "work" / "07_export" / "step.json").is_file()
    assert (root / "cameras" / "colmap").is_dir()
    # the killed step's temporary folder is cleaned up by the rerun
    assert not [d.name for d in (root / "work").iterdir() if ".tmp" in d.name]


def test_resume_depends_neither_on_the_path_spelling_nor_on_the_export_formats(registered, monkeypatch, caplog):
    """The project run again by a relative path, with other export formats: steps 01–06 are reused (the
    fingerprints held the path as typed, and the formats, so SfM or the control step ran again); only
    the export runs."""
    import logging

    from photoreg.pipeline.register import STEPS, RegisterConfig, register_project, run_time_text

    root, rep0, _ = registered
    monkeypatch.chdir(root.parent)
    with caplog.at_level(logging.INFO, logger="photoreg.pipeline"):
        rep = register_project(Path(root.name), config=RegisterConfig(seeds=3, formats=["colmap", "opencv"]))
    reused = {s for s in STEPS if any(f"step {s}: already done" in m for m in caplog.messages)}
    assert reused == set(STEPS) - {"07_export"}, sorted(reused)
    # the time printed is this run's, said as such where steps were resumed (it read as the registration's)
    assert rep0["resumed"] == [] and run_time_text(rep0) == f"in {rep0['seconds']} s"
    assert rep["resumed"] == STEPS[:-1] and run_time_text(rep) == (
        f"(this run: {rep['seconds']} s; steps resumed: {', '.join(STEPS[:-1])})")
    assert sorted(p.name for p in (root / "work" / "07_export" / "cameras").iterdir()) == ["colmap", "opencv"]
    register_project(root, config=RegisterConfig(seeds=3))  # the other tests read every format


def test_export_of_some_formats_keeps_the_other_formats_folders(registered, caplog):
    """``register --formats colmap,metashape`` on a finished project: only those two are rewritten; the other
    formats' folders (bundler, pmvs, openmvs with their resampled photos, ...) stay as they were (the export
    replaced the whole cameras/ folder, so they were deleted silently). When the registration's cameras have
    changed since those folders were written, a warning names them."""
    import logging

    from photoreg.pipeline.register import CAMERA_FORMATS, RegisterConfig, register_project

    root, _, _ = registered
    cams_dir = root / "cameras"

    def files(fmt):
        return {str(p.relative_to(cams_dir)): (p.stat().st_ino, p.stat().st_mtime_ns, p.stat().st_size)
                for p in sorted((cams_dir / fmt).rglob("*")) if p.is_file()}

    others = [f for f in CAMERA_FORMATS if f not in ("colmap", "metashape")]
    before = {f: files(f) for f in CAMERA_FORMATS}
    assert all(before.values()) and any("undistorted/" in k for k in before["bundler"]), sorted(before)
    (cams_dir / "NOTES.txt").write_text("a user's file\n")
    with caplog.at_level(logging.INFO, logger="photoreg.pipeline"):
        register_project(root, config=RegisterConfig(seeds=3, formats=["colmap", "metashape"]))
    assert sorted(p.name for p in cams_dir.iterdir()) == sorted([*CAMERA_FORMATS, "NOTES.txt"])
    assert {f: files(f) for f in others} == {f: before[f] for f in others}  # the very same files, untouched
    for f in ("colmap", "metashape"):  # rewritten by this export
        assert files(f) and files(f) != before[f], f
    assert any("kept" in m and "bundler" in m and "NOTES.txt" in m for m in caplog.messages), caplog.messages
    assert not [r for r in caplog.records if r.levelno >= logging.WARNING and "other cameras" in r.message]
    # the registration's cameras change (here its last step's file is edited, standing for a re-registration):
    # the formats kept from before no longer match them, and the warning says which
    final = root / "work" / "06_direct" / "cameras.json"
    text = final.read_text()
    doc = json.loads(text)
    doc["cameras"][0]["t"][0] += 0.01
    final.write_text(json.dumps(doc))
    caplog.clear()
    try:
        with caplog.at_level(logging.INFO, logger="photoreg.pipeline"):
            register_project(root, config=RegisterConfig(seeds=3, formats=["colmap", "metashape"]))
        warned = [r.message for r in caplog.records if r.levelno == logging.WARNING and "other cameras" in r.message]
        assert len(warned) == 1 and all(f in warned[0] for f in others) and "metashape" not in warned[0], warned
    finally:
        final.write_text(text)
        (cams_dir / "NOTES.txt").unlink()
        register_project(root, config=RegisterConfig(seeds=3))  # the other tests read every format


def test_direct_refinement_step_reuses_earlier_steps_and_reports_per_photo(registered):
    """Runs last in this module: re-registers the fixture's project in place with the direct step on.

    Every direct pose the refinement trusts is used (``direct_min_control`` above any photo's
    control), so the test measures the direct poses themselves against the ground truth.
    """
    from photoreg.pipeline.register import RegisterConfig, evaluate_against_ground_truth, register_project

    root, rep0, _ = registered
    gt = _gt(root)
    before = {n: Camera.from_dict(d) for n, d in rep0["cameras"].items()}
    done = {s: json.loads((root / "work" / s / "step.json").read_text())["finished"]
            for s in ("01_sfm", "02_seeds", "04_control", "05_adjust")}
    names = sorted(before)[:2]
    rep = register_project(root, config=RegisterConfig(seeds=3, direct_refine=True, direct_photos=names,
                                                       direct_min_control=10**9, direct={"max_rounds": 2}))
    # the direct settings do not invalidate the earlier steps
    for s, t in done.items():
        assert json.loads((root / "work" / s / "step.json").read_text())["finished"] == t, s
    assert rep["steps"]["direct"]["refined"] == names
    after = {n: Camera.from_dict(d) for n, d in rep["cameras"].items()}
    for n in names:
        d = rep["per_image"][n]["direct"]
        assert d["accepted"] is not None and d["used"] == d["accepted"], d
        assert d["score"] is not None and len(d["std_angles_deg"]) == 3
        rot, ctr = after[n].pose_error(gt[n])
        if d["used"]:  # a trusted direct pose is close to the truth (measured 0.02–0.07° / 1–4 mm)
            assert rot < 0.15 and ctr < 0.01, (n, rot, ctr, d)
        else:
            assert d["reason"] and np.allclose(after[n].R, before[n].R)
    for n in set(before) - set(names):  # photos not asked for are untouched
        assert np.allclose(after[n].R, before[n].R) and np.allclose(after[n].center, before[n].center)
    assert evaluate_against_ground_truth(after, gt)["median"]["rotation_deg"] < 0.1



def _click_control_points(root: Path, name: str, n: int, rng, wrong: int | None = None) -> int:
    """``control_points/<stem>.csv``: ``n`` scan points spread over the photo, at their true pixels + 0.5 px noise
    (a careful user's clicks); ``wrong``: that row is clicked 47 px off. Returns the row count."""
    from photoreg.formats import load_scan
    from photoreg.render import render_pinhole

    cam = _gt(root)[name]
    scan = load_scan(next((root / "scan").iterdir())).finite()
    r = render_pinhole(scan, cam)
    ys, xs = np.nonzero(r.index >= 0)
    pick = rng.choice(len(ys), min(4000, len(ys)), replace=False)
    pts = np.stack([xs[pick], ys[pick]], 1).astype(float)
    chosen, d = [0], np.linalg.norm(pts - pts[0], axis=1)
    for _ in range(n - 1):  # farthest-point spread, as a user picks points all over the photo
        j = int(np.argmax(d))
        chosen.append(j)
        d = np.minimum(d, np.linalg.norm(pts - pts[j], axis=1))
    X = scan.xyz[r.index[ys[pick][chosen], xs[pick][chosen]]]
    uv = cam.project(X) + rng.normal(0, 0.5, (len(X), 2))
    if wrong is not None:  # 47 px towards the image centre (a click outside the photo is an input error)
        c = np.array([cam.width / 2.0, cam.height / 2.0])
        uv[wrong] += 47.0 * (c - uv[wrong]) / np.linalg.norm(c - uv[wrong])
    (root / "control_points").mkdir(exist_ok=True)
    rows = ["name,u,v,X,Y,Z"] + [f"p{i},{a[0]:.2f},{a[1]:.2f},{b[0]:.4f},{b[1]:.4f},{b[2]:.4f}"
                                 for i, (a, b) in enumerate(zip(uv, X))]
    (root / "control_points" / f"{Path(name).stem}.csv").write_text("\n".join(rows) + "\n")
    return len(rows) - 1


@pytest.fixture(scope="module")
def unlike_grotto(tmp_path_factory):
    """The grotto with a scan intensity deliberately unlike the photos (``intensity_mode="nonmonotone"``, as in
    the direct refinement's tests: bright albedo folds back to dark intensity) and the scanner camera's colour."""
    from photoreg.synthetic import make_grotto

    root = tmp_path_factory.mktemp("unlike") / "project"
    make_grotto(0, n_photos=N_PHOTOS, scale=0.5, intensity_mode="nonmonotone", scan_colour=True).save(root)
    return root


def test_manual_control_points_register_photos_the_scan_intensity_does_not_match(unlike_grotto, tmp_path):
    """Matched on the intensity, SIFT between a photo and the scan's render finds nothing (on the 12-photo scene
    every seed candidate tried failed, station panorama and search, about a minute each, before manual points were
    read). With 12 clicked points on each of two photos, one click 47 px off, those photos seed the SfM model's
    transfer and every photo is registered.

    Measured on the 12-photo scene: 12/12, median 0.047° / 2.2 mm, 43 s after SfM (with the direct step on:
    0.074° / 4.8 mm, so it stays off); here 7 photos."""
    from photoreg.pipeline.register import RegisterConfig, register_project

    root = tmp_path / "unlike"
    shutil.copytree(unlike_grotto, root)
    rng = np.random.default_rng(5)
    names = ["IMG_0002.jpg", "IMG_0006.jpg"]
    _click_control_points(root, names[0], 12, rng, wrong=3)
    _click_control_points(root, names[1], 12, rng)
    rep = register_project(root, config=RegisterConfig(seeds=2, formats=["colmap"], attribute="intensity"),
                           ground_truth=_gt(root))
    assert rep["matching_attribute"] == "intensity"
    ev = rep["ground_truth"]
    assert ev["registered"] == N_PHOTOS, rep["skipped"]
    assert sorted(rep["steps"]["seeds"]["located"]) == names  # the clicked photos are the seeds
    med = ev["median"]
    assert med["rotation_deg"] < 0.1 and med["centre_m"] < 0.005, med
    assert max(r["rotation_deg"] for r in ev["per_image"].values()) < 0.2
    # the wrong click is rejected; the others agree with the final camera (the user's own check, in the report)
    assert rep["per_image"][names[0]]["manual_control_points"] == 11
    assert rep["per_image"][names[1]]["manual_control_points"] == 12
    for n in names:
        assert rep["per_image"][n]["manual_rmse_px"] < 1.5, rep["per_image"][n]
    assert "manual points" in (root / "report" / "report.html").read_text()
    rows = (root / "report" / "manual_control_points.csv").read_text().splitlines()
    assert rows[0] == "photo,file,point,u,v,X,Y,Z,residual_px,used" and len(rows) == 25
    wrong = [r.split(",") for r in rows[1:] if r.split(",")[2] == "p3" and r.startswith(names[0])][0]
    assert wrong[1] == "IMG_0002.csv" and wrong[-1] == "0" and float(wrong[-2]) > 20  # the click 47 px off
    assert sum(r.endswith(",1") for r in rows[1:]) == 23
    rejected = rep["steps"]["control"]["manual_rejected"][names[0]]
    assert len(rejected) == 1 and rejected[0].startswith("p3 (")


def test_scan_colour_is_matched_when_the_intensity_is_unlike_the_photos(unlike_grotto, tmp_path):
    """``attribute = "auto"`` takes a scan's real colour (a scanner camera's: the photos' own modality) over its
    intensity. The option was ignored before (every render was the intensity), so this scene failed every seed.

    Measured on the 12-photo scene: 12/12, median 0.016° / 2.2 mm, 106 s with SfM."""
    from photoreg.pipeline.register import RegisterConfig, register_project

    root = tmp_path / "colour"
    shutil.copytree(unlike_grotto, root)
    rep = register_project(root, config=RegisterConfig(seeds=2, formats=["colmap"]), ground_truth=_gt(root))
    assert rep["matching_attribute"] == "rgb"
    ev = rep["ground_truth"]
    assert ev["registered"] == N_PHOTOS, rep["skipped"]
    assert ev["median"]["rotation_deg"] < 0.05 and ev["median"]["centre_m"] < 0.005, ev["median"]


def test_unusable_scan_colour_falls_back_to_the_intensity(tmp_path):
    """``auto`` prefers a scan's colour, but a scanner camera's colour can be unusable (exposure, a misaligned
    camera): here every point's colour is noise and the intensity matches the photos. Each seed tries the colour,
    then the intensity; the one that locates goes first for the next seeds and the photos' control.

    Measured (7 photos, 2 seeds): before, matched on the colour only (what the seed step did); now 7/7,
    median 0.018° / 1.2 mm, 82 s with SfM; the first seed 40 s (colour failed, then intensity), the second 6 s."""
    from photoreg.pipeline.register import RegisterConfig, register_project
    from photoreg.synthetic import make_grotto

    root = tmp_path / "badcolour"
    g = make_grotto(0, n_photos=N_PHOTOS, scale=0.5, scan_colour=True)
    g.scan.rgb = np.random.default_rng(0).integers(0, 256, g.scan.rgb.shape).astype(g.scan.rgb.dtype)
    g.save(root)
    rep = register_project(root, config=RegisterConfig(seeds=2, formats=["colmap"]), ground_truth=_gt(root))
    assert rep["matching_attribute"] == "intensity"
    seeds = json.loads((root / "work" / "02_seeds" / "seeds.json").read_text())
    assert seeds["attribute"] == "intensity" and len(seeds["located"]) == 2, seeds["failed"]
    assert all(r["attribute"] == "intensity" for r in seeds["located"].values())
    ev = rep["ground_truth"]
    assert ev["registered"] == N_PHOTOS, rep["skipped"]
    assert ev["median"]["rotation_deg"] < 0.05 and ev["median"]["centre_m"] < 0.005, ev["median"]


def test_one_photo_with_manual_points_carries_the_whole_model(unlike_grotto, tmp_path):
    """One located photo fixes the SfM model's pose but not its scale: the scale comes from that photo's SfM
    points paired with the scan points its render shows there. Before, the other photos went to the viewpoint
    search one by one (11 minutes on the 12-photo scene) and 1 of 12 was registered.

    Measured on the 12-photo scene (12 clicks on IMG_0007, one wrong): 12/12, median 0.061° / 3.7 mm, 44 s
    after SfM.

    The control step used to locate the seed a second time from the same photo, points, intrinsics and attribute
    (the same camera again, 4 of the 37 s here); it reuses the seed's result."""
    from photoreg.pipeline.register import RegisterConfig, register_project

    root = tmp_path / "one"
    shutil.copytree(unlike_grotto, root)
    _click_control_points(root, "IMG_0004.jpg", 12, np.random.default_rng(8), wrong=5)
    rep = register_project(root, config=RegisterConfig(seeds=1, formats=["colmap"], attribute="intensity"),
                           ground_truth=_gt(root))
    assert rep["steps"]["seeds"]["located"] == ["IMG_0004.jpg"] and not rep["steps"]["seeds"]["failed"]
    ev = rep["ground_truth"]
    assert ev["registered"] == N_PHOTOS, rep["skipped"]
    assert ev["median"]["rotation_deg"] < 0.15 and ev["median"]["centre_m"] < 0.01, ev["median"]
    seeds = json.loads((root / "work" / "02_seeds" / "seeds.json").read_text())["located"]
    control = json.loads((root / "work" / "04_control" / "control.json").read_text())
    assert [n for n, r in control["report"].items() if r.get("seed_reused")] == ["IMG_0004.jpg"], control["report"]
    assert control["located"]["IMG_0004.jpg"]["camera"] == seeds["IMG_0004.jpg"]["camera"]


def test_report_overlay_of_an_unreadable_photo_is_a_warning(tmp_path, caplog):
    """The report read photos for its overlays with cv2.imread: a missing one was skipped silently and a
    truncated JPEG drawn half grey. Photos go through formats.read_image; an unreadable one is a warning naming
    it, and the report is still written (the overlay is an illustration)."""
    import logging

    import cv2

    from photoreg.pipeline import Project
    from photoreg.report import write_report

    cam = Camera(64, 48, 60.0, 60.0, 31.5, 23.5, name="a.jpg")
    photos = tmp_path / "photos"
    photos.mkdir()
    assert cv2.imwrite(str(photos / "a.jpg"), np.full((48, 64, 3), 128, np.uint8))
    data = (photos / "a.jpg").read_bytes()
    (photos / "a.jpg").write_bytes(data[: len(data) // 2])
    X = np.array([[0.0, 0.0, 5.0], [0.5, 0.2, 5.0], [-0.3, 0.1, 4.0]])
    control = {"a.jpg": (cam.project(X), X)}
    report = {"cameras": {"a.jpg": cam.to_dict()}, "per_image": {"a.jpg": {}}, "photos": 1}
    with caplog.at_level(logging.WARNING):
        out = write_report(Project(tmp_path), report, photos_dir=photos, control=control)
    assert out.is_file() and not (tmp_path / "report" / "overlays" / "a.png").exists()
    assert f"{photos / 'a.jpg'}: photo: the JPEG is truncated" in caplog.text and "no overlay" in caplog.text


def test_report_files_of_photos_sharing_a_stem_do_not_overwrite_each_other(tmp_path):
    """IMG_1.jpg and IMG_1.png are two photos of one project: the report drew both onto overlays/IMG_1.png (and
    residuals/IMG_1.png), both rows showing the last. They now get a file each, named by the whole name."""
    import cv2

    from photoreg.pipeline import Project
    from photoreg.report import write_report

    (tmp_path / "photos").mkdir()
    cam = Camera(64, 48, 50.0, 50.0, 31.5, 23.5, R=np.eye(3), t=np.zeros(3))
    cv2.imwrite(str(tmp_path / "photos" / "IMG_1.jpg"), np.zeros((48, 64, 3), np.uint8))
    cv2.imwrite(str(tmp_path / "photos" / "IMG_1.png"), np.full((48, 64, 3), 255, np.uint8))
    cv2.imwrite(str(tmp_path / "photos" / "IMG_2.jpg"), np.zeros((48, 64, 3), np.uint8))
    X = np.random.default_rng(0).uniform([-1, -1, 4], [1, 1, 6], (20, 3))
    uv = cam.project(X)
    names = ["IMG_1.jpg", "IMG_1.png", "IMG_2.jpg"]
    report = {"cameras": {n: cam.to_dict() for n in names}, "per_image": {}, "photos": 3}
    html = write_report(Project(tmp_path), report, photos_dir=tmp_path / "photos",
                        control={n: (uv, X) for n in names}).read_text()
    rd = tmp_path / "report"
    assert sorted(p.name for p in (rd / "overlays").iterdir()) == ["IMG_1.jpg.png", "IMG_1.png.png", "IMG_2.png"]
    assert sorted(p.name for p in (rd / "residuals").iterdir()) == ["IMG_1.jpg.png", "IMG_1.png.png", "IMG_2.png"]
    a, b = (cv2.imread(str(rd / "overlays" / f"IMG_1.{s}.png")) for s in ("jpg", "png"))
    assert a.mean() < b.mean()  # each drawn on its own photo
    assert "overlays/IMG_1.jpg.png" in html and "overlays/IMG_1.png.png" in html


def test_overlay_has_a_legend_naming_the_colours(tmp_path):
    """The overlays had no key to their colours: a strip below the photo now names them with the counts."""
    import cv2

    from photoreg.report import overlay_png

    cam = Camera.look_at([0, 0, 0], [0, 0, 5.0], up=(0, -1, 0), width=320, height=240, f=300)
    X = np.array([[0.0, 0.0, 5.0], [0.5, 0.2, 5.0], [-0.5, 0.3, 5.0]])
    overlay_png(np.full((240, 320, 3), 128, np.uint8), cam, X, np.array([0.3, 1.5, 4.0]), tmp_path / "o.png")
    img = cv2.imread(str(tmp_path / "o.png"))
    assert img.shape == (260, 320, 3)
    strip = img[240:].reshape(-1, 3).astype(int)
    for col in ((0, 200, 0), (0, 220, 255), (0, 0, 255)):  # each colour's dot is in the strip
        assert (np.abs(strip - col).sum(1) < 30).sum() >= 10, col

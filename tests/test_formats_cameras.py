"""Calibrated camera files (issue 6): every writer round-trips, every convention is checked against
the format's own projection formula, pycolmap reads our COLMAP models, and the real-data readers
agree with each other and with ground truth.

Real data (../shared/data, see its README):
* PMVS2 outputs of Middlebury templeSparseRing (Seitz et al., CVPR 2006; cameras are the
  Middlebury ground truth ``templeSR_par.txt``) and of Bundler's kermit example (Snavely et al.,
  SIGGRAPH 2006; ``bundle.out`` included, PMVS cameras made the Bundle2PMVS way).
"""

from __future__ import annotations

import json
import logging
import math
from pathlib import Path

import numpy as np
import pytest

from photoreg.camera import Camera, rotation_from_rvec
from photoreg.errors import InputError
from photoreg.formats import bundler, colmap, metashape, nerfstudio, opencv_json, pmvs
from photoreg.formats.cameras import FORMATS, detect_camera_format, read_cameras, write_cameras

TOL = 1e-9

DISTORTIONS = [
    np.zeros(5),
    np.array([-0.12, 0.03, 0.0, 0.0, 0.0]),
    np.array([0.08, -0.02, 0.0011, -0.0007, 0.0]),
    np.array([-0.2, 0.11, -0.0009, 0.0013, -0.031]),
]


def _random_cameras(seed: int = 0, n: int = 6, centred: bool = False, distortion=None) -> list[Camera]:
    rng = np.random.default_rng(seed)
    cams = []
    for i in range(n):
        w, h = int(rng.integers(320, 4000)), int(rng.integers(240, 3000))
        f = float(rng.uniform(0.6, 2.0) * w)
        eye = rng.normal(size=3) * rng.uniform(1, 50) + rng.normal(size=3) * 1e3 * (i == 2)  # one far from origin
        d = DISTORTIONS[i % len(DISTORTIONS)] if distortion is None else distortion(i)
        c = Camera.look_at(eye, eye + rng.normal(size=3), up=rng.normal(size=3), width=w, height=h, f=f, dist=d,
                           name=f"IMG_{i:04d}.jpg")
        if not centred:
            c = c.copy(fy=f * rng.uniform(0.98, 1.02), cx=c.cx + rng.uniform(-40, 40), cy=c.cy + rng.uniform(-30, 30))
        cams.append(c)
    return cams


def _errors(a: Camera, b: Camera) -> dict[str, float]:
    """Largest differences: intrinsics in px (relative to f for the focal), distortion, R, t, centre."""
    scale = max(1.0, float(np.abs(a.t).max()))
    return {"K": float(np.abs(a.K - b.K).max()), "dist": float(np.abs(a.dist - b.dist).max()),
            "R": float(np.abs(a.R - b.R).max()), "t": float(np.abs(a.t - b.t).max()) / scale,
            "size": float(abs(a.width - b.width) + abs(a.height - b.height))}


def _assert_same(cams_a, cams_b, tol=TOL, names=True):
    assert len(cams_a) == len(cams_b)
    worst = {}
    for a, b in zip(cams_a, cams_b):
        e = _errors(a, b)
        for k, v in e.items():
            worst[k] = max(worst.get(k, 0.0), v)
        if names:
            assert a.name == b.name
    assert all(v <= tol for v in worst.values()), worst
    return worst


def _points(cam: Camera, n=50, seed=3):
    """World points in front of ``cam`` that project inside its image."""
    rng = np.random.default_rng(seed)
    uv = rng.uniform([0, 0], [cam.width - 1, cam.height - 1], size=(n, 2))
    xy = np.stack([(uv[:, 0] - cam.cx) / cam.fx, (uv[:, 1] - cam.cy) / cam.fy], 1) * 0.8
    z = rng.uniform(2, 20, n)
    Xc = np.hstack([xy * z[:, None], z[:, None]])
    return (Xc - cam.t) @ cam.R


# ------------------------------------------------------------------------------------------- COLMAP
@pytest.mark.parametrize("binary", [False, True])
def test_colmap_round_trip_and_pycolmap_reads_it(tmp_path, binary):
    pycolmap = pytest.importorskip("pycolmap")
    cams = _random_cameras(1)
    pts = np.random.default_rng(2).normal(size=(20, 3))
    rgb = np.random.default_rng(3).integers(0, 256, size=(20, 3)).astype(np.uint8)
    files = colmap.write_colmap(tmp_path, cams, binary=binary, points3d=pts, colors=rgb)
    ext = ".bin" if binary else ".txt"
    assert sorted(p.name for p in files) == sorted(b + ext for b in ("cameras", "images", "points3D", "rigs",
                                                                       "frames"))
    _assert_same(cams, colmap.read_colmap(tmp_path))
    # pycolmap's own reader, converted by hand (its pixel centre is at (0.5, 0.5))
    rec = pycolmap.Reconstruction(str(tmp_path))
    assert rec.num_reg_images() == len(cams) and rec.num_points3D() == 20
    by_name = {img.name: img for img in rec.images.values()}
    models = []
    for c in cams:
        img = by_name[c.name]
        pc = rec.camera(img.camera_id)
        models.append(pc.model.name)
        p = np.asarray(pc.params)
        fx, fy, cx, cy = p[:4]
        d = np.zeros(5)
        if pc.model.name == "OPENCV":
            d[:4] = p[4:8]
        elif pc.model.name == "FULL_OPENCV":
            d[:] = p[4:9]
            assert np.all(p[9:] == 0)
        m = np.asarray(img.cam_from_world().matrix())
        back = Camera(pc.width, pc.height, fx, fy, cx - 0.5, cy - 0.5, d, m[:, :3], m[:, 3], img.name)
        _assert_same([c], [back])
        # projections agree with pycolmap's camera model
        X = _points(c)
        uv_ours = c.project(X)
        uv_pyc = pc.img_from_cam(c.to_camera(X)) - 0.5
        assert np.abs(uv_ours - uv_pyc).max() < 1e-7
    assert models == ["PINHOLE", "OPENCV", "OPENCV", "FULL_OPENCV", "PINHOLE", "OPENCV"]
    xyz = np.array([rec.point3D(i).xyz for i in sorted(rec.point3D_ids())])
    assert np.abs(xyz - pts).max() == 0
    assert np.array_equal(np.array([rec.point3D(i).color for i in sorted(rec.point3D_ids())]), rgb)
    xyz2, rgb2, _ = colmap.read_colmap_points3d(tmp_path)
    assert np.array_equal(xyz2, pts) and np.array_equal(rgb2, rgb)


@pytest.mark.parametrize("binary", [False, True])
def test_colmap_without_rigs_frames_and_pycolmap_written_models(tmp_path, binary):
    pycolmap = pytest.importorskip("pycolmap")
    cams = _random_cameras(4, n=4)
    colmap.write_colmap(tmp_path / "a", cams, binary=binary, rigs=False)
    assert not list((tmp_path / "a").glob("rigs.*"))
    rec = pycolmap.Reconstruction(str(tmp_path / "a"))  # pycolmap 4.2.1 makes trivial rigs/frames itself
    _assert_same(cams, colmap.cameras_from_reconstruction(rec))
    # and our reader reads what pycolmap writes
    rec2 = colmap.reconstruction_from_cameras(cams, points3d=np.ones((3, 3)))
    (tmp_path / "b").mkdir()
    (rec2.write_binary if binary else rec2.write_text)(str(tmp_path / "b"))
    _assert_same(cams, colmap.read_colmap(tmp_path / "b"))
    assert colmap.read_colmap_points3d(tmp_path / "b")[0].shape == (3, 3)


def test_colmap_helpers(tmp_path):
    pytest.importorskip("pycolmap")
    c = _random_cameras(5, n=3)[2]
    pc = colmap.camera_to_pycolmap(c, camera_id=7)
    assert pc.camera_id == 7 and pc.model.name == "OPENCV"
    assert pc.principal_point_x == c.cx + 0.5 and pc.principal_point_y == c.cy + 0.5
    R, t = colmap.pose_from_rigid3d(colmap.rigid3d_from_pose(c.R, c.t))
    assert np.abs(R - c.R).max() < 1e-15 and np.abs(t - c.t).max() == 0
    # shared intrinsics: one COLMAP camera
    same = [c.copy(name=f"{i}.jpg", t=c.t + i) for i in range(3)]
    colmap.write_colmap(tmp_path, same)
    assert len([ln for ln in (tmp_path / "cameras.txt").read_text().splitlines() if not ln.startswith("#")]) == 1
    _assert_same(same, colmap.read_colmap(tmp_path))
    # forced models
    assert colmap.colmap_params(c.copy(dist=np.zeros(5), fy=c.fx), "SIMPLE_PINHOLE")[0] == "SIMPLE_PINHOLE"
    with pytest.raises(InputError, match="cannot represent"):
        colmap.colmap_params(c, "PINHOLE")
    # models we read but do not write
    sr = colmap.camera_from_colmap_params("SIMPLE_RADIAL", 100, 80, [90, 50, 40, 0.1])
    assert (sr.fx, sr.fy, sr.cx, sr.cy) == (90, 90, 49.5, 39.5) and sr.dist[0] == 0.1
    with pytest.raises(InputError, match="OPENCV_FISHEYE"):
        colmap.camera_from_colmap_params(5, 100, 80, [1] * 8)
    with pytest.raises(InputError, match="k4"):
        colmap.camera_from_colmap_params("FULL_OPENCV", 100, 80, [1, 1, 1, 1, 0, 0, 0, 0, 0, 0.1, 0, 0])


def test_colmap_images_txt_cut_off_is_refused(tmp_path, caplog):
    """images.txt cut after its first image was read as a one-image model, silently: its header comment (which
    COLMAP and our writer write) declares the number of images."""
    colmap.write_colmap(tmp_path, _random_cameras(4, n=2))
    path = tmp_path / "images.txt"
    text = path.read_text()
    assert "# Number of images: 2" in text
    lines = text.splitlines(keepends=True)
    first = next(i for i, ln in enumerate(lines) if not ln.startswith("#"))
    path.write_text("".join(lines[:first + 1]) + lines[first + 1][:30])  # image 1 and part of its points line
    with pytest.raises(InputError) as ei:
        colmap.read_colmap(tmp_path)
    msg = str(ei.value)
    assert "images.txt" in msg and ei.value.field == "Number of images" and "declares 2 images" in msg
    assert "holds 1" in msg and "truncated" in msg
    path.write_text(text.replace("Number of images: 2", "Number of images: 1"))  # stale the other way: a warning
    with caplog.at_level(logging.WARNING):
        assert len(colmap.read_colmap(tmp_path)) == 2
    assert "declares 1 images, the file holds 2" in caplog.text


def test_colmap_images_txt_points2d_lines_are_checked(tmp_path):
    """images.txt's POINTS2D lines were skipped unread: a file cut inside one (or with a malformed one, or cut
    before the last image's) read without complaint. Each is checked (X Y POINT3D_ID triplets) and the total
    is held to the header's mean observations per image."""
    rng = np.random.default_rng(3)
    cams = _random_cameras(5, n=2)
    X = rng.normal(size=(50, 3)) + [0, 0, 5]
    obs = [(np.arange(50), rng.uniform(0, 300, (50, 2))) for _ in cams]
    colmap.write_colmap(tmp_path, cams, points3d=X, observations=obs)
    path = tmp_path / "images.txt"
    text = path.read_text()
    lines = text.splitlines(keepends=True)
    first = next(i for i, ln in enumerate(lines) if not ln.startswith("#"))
    pts = lines[first + 1].split()
    for bad, want in ((" ".join(pts[:-1]), "not a multiple of 3"),  # cut inside a triplet
                      (" ".join(pts[:-3] + ["1.5", "2.5", "x"]), "malformed")):
        path.write_text("".join(lines[:first + 1]) + bad + "\n" + "".join(lines[first + 2:]))
        with pytest.raises(InputError) as ei:
            colmap.read_colmap(tmp_path)
        msg = str(ei.value)
        assert str(path) in msg and ei.value.field == "POINTS2D" and f"line {first + 2}:" in msg and want in msg
    path.write_text("".join(lines[:first + 3]))  # cut after the second image line: its POINTS2D line is lost
    with pytest.raises(InputError) as ei:
        colmap.read_colmap(tmp_path)
    assert str(path) in str(ei.value) and ei.value.field == "mean observations per image"
    assert "hold 50" in str(ei.value) and "truncated" in str(ei.value)
    path.write_text(text)
    assert len(colmap.read_colmap(tmp_path)) == 2


def test_colmap_names_and_stale_files(tmp_path):
    cams = [c.copy(name=f"photo {i}.jpg") for i, c in enumerate(_random_cameras(6, n=2))]
    with pytest.raises(InputError, match="whitespace"):
        colmap.write_colmap(tmp_path, cams)
    colmap.write_colmap(tmp_path, cams, binary=True)  # binary names may hold spaces
    assert [c.name for c in colmap.read_colmap(tmp_path)] == ["photo 0.jpg", "photo 1.jpg"]
    text = [c.copy(name=f"p{i}.jpg") for i, c in enumerate(cams)]
    colmap.write_colmap(tmp_path, text)  # replaces the binary model
    assert not list(tmp_path.glob("*.bin"))
    assert [c.name for c in read_cameras(tmp_path)] == ["p0.jpg", "p1.jpg"]


def test_colmap_malformed(tmp_path):
    cams = _random_cameras(7, n=3)
    colmap.write_colmap(tmp_path, cams, binary=True)
    data = (tmp_path / "images.bin").read_bytes()
    (tmp_path / "images.bin").write_bytes(data[:-30])
    with pytest.raises(InputError) as ei:
        colmap.read_colmap(tmp_path)
    assert "images.bin" in str(ei.value) and ei.value.field and "truncated" in str(ei.value)
    t = tmp_path / "t"
    colmap.write_colmap(t, cams)
    lines = (t / "cameras.txt").read_text().splitlines()
    (t / "cameras.txt").write_text("\n".join(lines[:-1] + ["3 OPENCV 640 480 1 2"]) + "\n")
    with pytest.raises(InputError) as ei:
        colmap.read_colmap(t)
    assert "cameras.txt" in str(ei.value) and ei.value.field == "params"
    with pytest.raises(InputError, match="no COLMAP model"):
        colmap.read_colmap(tmp_path / "nothing")


# ------------------------------------------------------------------------------------------- Metashape
def _metashape_project(cal: dict, w: int, h: int, Xc: np.ndarray) -> np.ndarray:
    """The Metashape manual's frame-camera formula, verbatim (corner-origin pixels)."""
    x, y = Xc[:, 0] / Xc[:, 2], Xc[:, 1] / Xc[:, 2]
    r2 = x * x + y * y
    g = {k: cal.get(k, 0.0) for k in ("f", "cx", "cy", "b1", "b2", "k1", "k2", "k3", "k4", "p1", "p2")}
    rad = 1 + g["k1"] * r2 + g["k2"] * r2**2 + g["k3"] * r2**3 + g["k4"] * r2**4
    xp = x * rad + g["p1"] * (r2 + 2 * x * x) + 2 * g["p2"] * x * y
    yp = y * rad + g["p2"] * (r2 + 2 * y * y) + 2 * g["p1"] * x * y
    u = w * 0.5 + g["cx"] + xp * g["f"] + xp * g["b1"] + yp * g["b2"]
    v = h * 0.5 + g["cy"] + yp * g["f"]
    return np.stack([u, v], 1)


def test_metashape_round_trip_and_convention(tmp_path):
    import xml.etree.ElementTree as ET

    cams = _random_cameras(8)
    path = metashape.write_metashape_xml(tmp_path / "cameras.xml", cams, pixel_size_mm=0.0041)
    back = metashape.read_metashape_xml(path)
    worst = _assert_same(cams, back)
    assert worst["K"] < 1e-9
    root = ET.parse(path).getroot()
    sensors = {s.get("id"): s for s in root.iter("sensor")}
    for cam_el, c in zip(root.iter("camera"), cams):
        cal_el = sensors[cam_el.get("sensor_id")].find("calibration")
        cal = {e.tag: float(e.text) for e in cal_el if e.tag != "resolution"}
        assert cal.get("p1", 0.0) == c.dist[3] and cal.get("p2", 0.0) == c.dist[2]  # swapped w.r.t. OpenCV
        assert cal["cx"] == c.cx + 0.5 - c.width / 2
        T = np.array([float(v) for v in cam_el.find("transform").text.split()]).reshape(4, 4)
        assert np.abs(T - c.cam_to_world).max() < 1e-12  # camera→world
        X = _points(c)
        uv_ms = _metashape_project(cal, c.width, c.height, c.to_camera(X)) - 0.5
        assert np.abs(uv_ms - c.project(X)).max() < 1e-8


def test_metashape_chunk_transform(tmp_path):
    from photoreg.camera import rotation_from_rvec

    cams = _random_cameras(9, n=3)
    Rc, Tc, s = rotation_from_rvec([0.3, -1.1, 0.4]), np.array([4.0e6, 1.2e5, 310.0]), 2.5
    p = metashape.write_metashape_xml(tmp_path / "a.xml", cams, chunk_transform=(Rc, Tc, s))
    _assert_same(cams, metashape.read_metashape_xml(p), tol=1e-9)
    local = metashape.read_metashape_xml(p, apply_transform=False)
    for c, lc in zip(cams, local):
        assert np.abs(s * Rc @ lc.center + Tc - c.center).max() < 1e-6
    # Metashape ≤ 1.5 puts the transform on the chunk: the same cameras come out
    text = p.read_text()
    comp_tf = text[text.index("        <transform>\n          <rotation"):text.index("        <partition>")]
    old = text.replace(comp_tf, "").replace("    <cameras", comp_tf.replace("        ", "    ", 1) + "    <cameras", 1)
    (tmp_path / "old.xml").write_text(old)
    assert "<rotation" in old and old.index("<rotation") > old.index("</components>")
    _assert_same(cams, metashape.read_metashape_xml(tmp_path / "old.xml"), tol=1e-9)


def test_metashape_real_style_file_and_errors(tmp_path):
    """A file in the layout Metashape exports (sensor with initial + adjusted calibration, an
    unaligned camera, b1) and the error cases."""
    xml = """<?xml version="1.0" encoding="UTF-8"?>
<document version="1.5.0">
  <chunk label="Chunk 1" enabled="true">
    <sensors next_id="1">
      <sensor id="0" label="unknown" type="frame">
        <resolution width="6000" height="4000"/>
        <property name="pixel_width" value="0.0039"/>
        <calibration type="frame" class="initial"><resolution width="6000" height="4000"/><f>5000</f></calibration>
        <calibration type="frame" class="adjusted">
          <resolution width="6000" height="4000"/>
          <f>5123.25</f><cx>12.5</cx><cy>-7.25</cy><b1>1.5</b1>
          <k1>-0.05</k1><k2>0.02</k2><k3>-0.001</k3><p1>0.0003</p1><p2>-0.0002</p2>
        </calibration>
      </sensor>
    </sensors>
    <cameras next_id="2" next_group_id="0">
      <camera id="0" sensor_id="0" label="DSC_0001">
        <transform>1 0 0 10 0 1 0 20 0 0 1 30 0 0 0 1</transform>
      </camera>
      <camera id="1" sensor_id="0" label="DSC_0002"/>
    </cameras>
  </chunk>
</document>
"""
    (tmp_path / "c.xml").write_text(xml)
    (c,) = metashape.read_metashape_xml(tmp_path / "c.xml")
    assert c.name == "DSC_0001" and (c.width, c.height) == (6000, 4000)
    assert c.fy == 5123.25 and c.fx == 5124.75
    assert c.cx == 3000 + 12.5 - 0.5 and c.cy == 2000 - 7.25 - 0.5
    assert np.array_equal(c.dist, [-0.05, 0.02, -0.0002, 0.0003, -0.001])
    assert np.array_equal(c.center, [10, 20, 30]) and np.array_equal(c.R, np.eye(3))
    assert read_cameras(tmp_path / "c.xml")[0].fx == c.fx  # dispatch detects the XML
    for bad, field in [(xml.replace("<b1>1.5</b1>", "<b2>0.4</b2>"), "b2"),
                       (xml.replace("<k3>-0.001</k3>", "<k4>0.001</k4>"), "k4"),
                       (xml.replace('type="frame">', 'type="spherical">', 1), "sensor type"),
                       (xml.replace("10 0 1 0 20", "10 0 1 0"), None),
                       (xml[: len(xml) // 2], "xml")]:
        (tmp_path / "bad.xml").write_text(bad)
        with pytest.raises(InputError) as ei:
            metashape.read_metashape_xml(tmp_path / "bad.xml")
        assert "bad.xml" in str(ei.value)
        if field:
            assert ei.value.field == field
    (tmp_path / "bad.xml").write_text(xml.replace("<b1>1.5</b1>", "<b2>0.4</b2>"))
    assert metashape.read_metashape_xml(tmp_path / "bad.xml", drop_skew=True)[0].fx == 5123.25


# ------------------------------------------------------------------------------------------- Bundler
def _bundler_project(f, k1, k2, Rb, tb, w, h, X):
    """The Bundler manual's projection, verbatim, then centre-origin/y-up → OpenCV pixels."""
    P = X @ Rb.T + tb
    p = -P[:, :2] / P[:, 2:3]
    r2 = (p * p).sum(1)
    pp = f * (1 + k1 * r2 + k2 * r2 * r2)[:, None] * p
    return np.stack([pp[:, 0] + (w - 1) / 2, (h - 1) / 2 - pp[:, 1]], 1)


def test_bundler_round_trip_and_convention(tmp_path):
    cams = _random_cameras(10, centred=True, distortion=lambda i: [0.03 * (i - 2), -0.01 * i, 0, 0, 0])
    pts = np.random.default_rng(0).normal(size=(7, 3))
    files = write_cameras(tmp_path, cams, "bundler", points3d=pts)
    assert [p.name for p in files] == ["bundle.out", "list.txt"]
    sizes = [(c.width, c.height) for c in cams]
    _assert_same(cams, bundler.read_bundler(tmp_path / "bundle.out", image_sizes=sizes))
    _assert_same(cams, read_cameras(tmp_path, image_sizes=sizes))
    b = bundler.read_bundle_out(tmp_path / "bundle.out")
    assert np.array_equal(b.points, pts) and all(len(v) == 0 for v in b.views)
    for i, c in enumerate(cams):
        X = _points(c)
        uv = _bundler_project(b.f[i], b.k[i, 0], b.k[i, 1], b.R[i], b.t[i], c.width, c.height, X)
        assert np.abs(uv - c.project(X)).max() < 1e-8
    # view lists: each observation as "cam key x y", x right / y up from the image centre (the manual's p')
    pts = _points(cams[0])[:7]
    obs = [(np.array([0, 3, 5]), cams[0].project(pts[[0, 3, 5]])), (np.zeros(0, int), np.zeros((0, 2))),
           (np.array([3]), np.array([[10.5, 20.25]]))] + [(np.zeros(0, int), np.zeros((0, 2)))] * (len(cams) - 3)
    bundler.write_bundler(tmp_path / "v", cams, points3d=pts, observations=obs)
    bv = bundler.read_bundle_out(tmp_path / "v" / "bundle.out")
    assert [len(v) for v in bv.views] == [1, 0, 0, 2, 0, 1, 0]
    assert np.array_equal(bv.views[3][:, :2], [[0, 1], [2, 0]])  # camera, key (index in the camera's list)
    c2 = cams[2]
    assert np.allclose(bv.views[3][1, 2:], [10.5 - (c2.width - 1) / 2, (c2.height - 1) / 2 - 20.25], atol=1e-4)
    for j in (0, 3, 5):  # camera 0's: the manual's projection of the point lands on the listed x, y
        _ci, _key, x, y = bv.views[j][0]
        c0 = cams[0]
        pp = _bundler_project(bv.f[0], bv.k[0, 0], bv.k[0, 1], bv.R[0], bv.t[0], c0.width, c0.height, pts[j:j + 1])
        assert np.abs(pp[0] - [x + (c0.width - 1) / 2, (c0.height - 1) / 2 - y]).max() < 1e-3
    with pytest.raises(InputError, match="observation lists"):
        bundler.write_bundler(tmp_path / "w", cams, points3d=pts, observations=obs[:2])
    with pytest.raises(InputError, match="point indices"):
        bundler.write_bundler(tmp_path / "w", cams, points3d=pts, observations=[(np.array([9]), np.zeros((1, 2)))]
                              + obs[1:])
    with pytest.raises(InputError, match="not finite"):
        bundler.write_bundler(tmp_path / "w", cams, points3d=pts,
                              observations=[(np.array([1]), np.full((1, 2), np.nan))] + obs[1:])
    assert not (tmp_path / "w").exists()
    with pytest.raises(InputError, match="cannot be written exactly"):
        bundler.write_bundler(tmp_path / "x", _random_cameras(11, n=2))
    approx = bundler.write_bundler(tmp_path / "x", _random_cameras(11, n=2), strict=False)
    assert approx[0].is_file()


def test_bundler_malformed(tmp_path):
    cams = _random_cameras(12, n=3, centred=True, distortion=lambda i: np.zeros(5))
    bundler.write_bundler(tmp_path, cams, points3d=np.zeros((2, 3)))
    text = (tmp_path / "bundle.out").read_text().splitlines()
    (tmp_path / "bundle.out").write_text("\n".join(text[:9]) + "\n")  # cut inside camera 1
    with pytest.raises(InputError) as ei:
        bundler.read_bundler(tmp_path / "bundle.out", image_sizes=(640, 480))
    msg = str(ei.value)
    assert "bundle.out" in msg and "truncated" in msg and ei.value.field == "camera 1 rotation"
    (tmp_path / "bundle.out").write_text("\n".join(text[:7] + ["0.1 0.2 x"] + text[8:]) + "\n")
    with pytest.raises(InputError) as ei:
        bundler.read_bundle_out(tmp_path / "bundle.out")
    assert "line 8" in str(ei.value) and ei.value.field == "camera 1 intrinsics"
    (tmp_path / "bundle.out").write_text("\n".join(text[:2] + ["-500 0 0"] + text[3:]) + "\n")
    with pytest.raises(InputError) as ei:
        bundler.read_bundler(tmp_path / "bundle.out", image_sizes=(640, 480))
    assert "bundle.out" in str(ei.value) and "camera 0" in str(ei.value) and ei.value.field == "fx/fy"
    (tmp_path / "bundle.out").write_text("\n".join(text) + "\n")
    (tmp_path / "list.txt").write_text("a.jpg\n")
    with pytest.raises(InputError, match="1 image names for 3 cameras"):
        bundler.read_bundler(tmp_path / "bundle.out", image_sizes=(640, 480))
    (tmp_path / "list.txt").write_text("a.jpg\nb.jpg\nc.jpg\n")
    with pytest.raises(InputError, match="image_sizes"):
        bundler.read_bundler(tmp_path / "bundle.out")


def test_kermit_bundler_reader(shared_data):
    k = shared_data / "pmvs" / "kermit"
    names = [f"kermit{i:03d}.jpg" for i in range(11)]
    b = bundler.read_bundle_out(k / "bundle.out")
    assert len(b.f) == 11 and len(b.points) == 634 and (b.f == 0).sum() == 2
    cams = bundler.read_bundler(k / "bundle.out", image_names=names, image_sizes=(640, 480))
    assert [c.name for c in cams] == [n for i, n in enumerate(names) if i not in (4, 6)]
    assert cams[0].fx == pytest.approx(688.36191949) and cams[0].dist[0] == pytest.approx(-0.043298174566)
    # the reconstructed points lie in front of the cameras that see them
    for j, v in enumerate(b.views[:100]):
        for cam_idx in v[:, 0].astype(int):
            assert bundler.camera_from_bundler(b.f[cam_idx], 0, 0, b.R[cam_idx], b.t[cam_idx], 640, 480).to_camera(
                b.points[j])[0, 2] > 0


def test_kermit_pmvs_agrees_with_bundler(shared_data):
    """kermit's PMVS P = −K'[R|t] (Bundle2PMVS) decomposes to the Bundler camera minus its distortion (the same K:
    Bundle2PMVS's convention; photoreg's own exports scale the focal so the resampled photos have no black border)."""
    k = shared_data / "pmvs" / "kermit"
    names = [f"kermit{i:03d}.jpg" for i in range(11)]
    by_name = {c.name: c for c in bundler.read_bundler(k / "bundle.out", image_names=names, image_sizes=(640, 480))}
    pm = pmvs.read_pmvs_cameras(k)  # image size from visualize/, names from image_list.txt
    assert len(pm) == 9 and pm[4].name == "kermit005.jpg" and pm[0].size == (640, 480)
    worst = _assert_same([by_name[c.name].copy(dist=np.zeros(5)) for c in pm], pm, tol=1e-8)
    assert worst["K"] < 1e-8 and worst["R"] < 1e-10 and worst["t"] < 1e-10


# ------------------------------------------------------------------------------------------- PMVS
def test_temple_pmvs_matches_middlebury(shared_data):
    pm = pmvs.read_pmvs_cameras(shared_data / "pmvs" / "templeSparseRing")
    gt = {}
    for ln in (shared_data / "sfm" / "middlebury" / "templeSparseRing" / "templeSR_par.txt").read_text().splitlines():
        tok = ln.split()
        if len(tok) == 22:
            v = np.array(tok[1:], dtype=float)
            gt[tok[0]] = Camera.from_K(v[:9].reshape(3, 3), 640, 480, R=v[9:18].reshape(3, 3), t=v[18:21],
                                       name=tok[0])
    assert len(pm) == 16 and {c.name for c in pm} <= set(gt)
    worst = _assert_same([gt[c.name] for c in pm], pm, tol=1e-6)
    assert worst["K"] < 1e-6 and worst["R"] < 1e-9 and worst["t"] < 1e-9


def test_pmvs_readers_on_other_real_folders(shared_data):
    """dino (Middlebury) and a third party's PMVS run without patches (projectionapp_partial)."""
    dino = read_cameras(shared_data / "pmvs" / "dinoSparseRing")
    assert len(dino) == 16 and dino[0].name == "dinoSR0001.png"
    third = read_cameras(shared_data / "pmvs" / "projectionapp_partial")
    assert len(third) == 50 and third[0].size == (828, 1292) and third[0].name == "00000000"
    assert detect_camera_format(shared_data / "pmvs" / "kermit") == "pmvs"  # despite its bundle.out


def test_pmvs_round_trip(tmp_path):
    cams = _random_cameras(13, n=4)
    with pytest.raises(InputError, match="undistort=True"):
        pmvs.write_pmvs_cameras(tmp_path, cams)
    files = pmvs.write_pmvs_cameras(tmp_path, cams, undistort=True)
    assert [p.name for p in files] == ["00000000.txt", "00000001.txt", "00000002.txt", "00000003.txt",
                                       "image_list.txt"]
    for i, c in enumerate(cams):
        back = pmvs.read_pmvs_camera(tmp_path / "txt" / f"{i:08d}.txt", image_size=c.size)
        _assert_same([pmvs.undistorted_camera(c)], [back])
    # image sizes from visualize/
    import cv2

    (tmp_path / "visualize").mkdir()
    for i, c in enumerate(cams):
        cv2.imwrite(str(tmp_path / "visualize" / f"{i:08d}.jpg"), np.zeros((c.height, c.width), np.uint8))
    _assert_same([pmvs.undistorted_camera(c) for c in cams], read_cameras(tmp_path))
    (tmp_path / "txt" / "00000001.txt").write_text("CONTOUR\n1 2 3 4\n5 6 7 8\n")
    with pytest.raises(InputError) as ei:
        pmvs.read_pmvs_cameras(tmp_path)
    assert "00000001.txt" in str(ei.value) and ei.value.field == "P"


# ------------------------------------------------------------------------------------------- OpenCV / nerfstudio
@pytest.mark.parametrize("suffix", [".json", ".yml", ".xml"])
def test_opencv_round_trip(tmp_path, suffix):
    cams = _random_cameras(14, n=4)
    if suffix == ".json":
        files = opencv_json.write_opencv_cameras(tmp_path, cams)
        assert [p.name for p in files] == [c.name + ".json" for c in cams]
        d = json.loads(files[3].read_text())
        assert d["distortion_coefficients"] == cams[3].dist.tolist() and len(d["camera_matrix"]) == 3
        back = read_cameras(tmp_path)
    else:
        back = [opencv_json.read_opencv_camera(opencv_json.write_opencv_camera(tmp_path / f"{i}{suffix}", c))
                for i, c in enumerate(cams)]
    _assert_same(cams, back)
    only_rvec = {k: v for k, v in opencv_json.camera_to_opencv_dict(cams[1]).items() if k not in ("R", "t")}
    assert _errors(cams[1], opencv_json.camera_from_opencv_dict(only_rvec))["R"] < 1e-12
    (tmp_path / "bad.json").write_text('{"image_width": 10, "image_height": 10}')
    with pytest.raises(InputError) as ei:
        opencv_json.read_opencv_camera(tmp_path / "bad.json")
    assert ei.value.field == "camera_matrix" and "bad.json" in str(ei.value)


def test_nerfstudio_round_trip_and_convention(tmp_path):
    cams = _random_cameras(15, distortion=lambda i: DISTORTIONS[i % 4])
    p = nerfstudio.write_transforms_json(tmp_path / "transforms.json", cams)
    doc = json.loads(p.read_text())
    assert "fl_x" not in doc and doc["frames"][0]["file_path"] == "images/IMG_0000.jpg"  # per-frame intrinsics
    _assert_same(cams, read_cameras(tmp_path))
    shared = [cams[1].copy(R=c.R, t=c.t, name=c.name) for c in cams]
    nerfstudio.write_transforms_json(tmp_path / "s.json", shared, image_dir=None)
    doc = json.loads((tmp_path / "s.json").read_text())
    assert doc["fl_x"] == shared[0].fx and doc["cx"] == shared[0].cx + 0.5 and "fl_x" not in doc["frames"][0]
    _assert_same(shared, nerfstudio.read_transforms_json(tmp_path / "s.json"))
    # nerfstudio's ray for a pixel: through (j + 0.5, i + 0.5), OpenGL camera (x right, y up, z back)
    for fr, c in zip(doc["frames"], shared):
        T = np.array(fr["transform_matrix"])
        X = _points(c.copy(dist=np.zeros(5)), n=5)
        uv = c.copy(dist=np.zeros(5)).project(X)  # undistorted pixel coordinates, OpenCV convention
        u_ns, v_ns = uv[:, 0] + 0.5, uv[:, 1] + 0.5
        d_cam = np.stack([(u_ns - doc["cx"]) / doc["fl_x"], -(v_ns - doc["cy"]) / doc["fl_y"], -np.ones(5)], 1)
        d_w = d_cam @ T[:3, :3].T
        to_pt = X - T[:3, 3]
        cos = (d_w * to_pt).sum(1) / np.linalg.norm(d_w, axis=1) / np.linalg.norm(to_pt, axis=1)
        assert np.abs(cos - 1).max() < 1e-12


def test_nerfstudio_blender_style_and_errors(tmp_path):
    import cv2

    (tmp_path / "train").mkdir()
    cv2.imwrite(str(tmp_path / "train" / "r_0.png"), np.zeros((40, 60), np.uint8))
    c2w = np.eye(4)
    c2w[:3, 3] = [0, 0, 4]  # looking down −Z at the origin (OpenGL camera)
    doc = {"camera_angle_x": 2 * math.atan(0.5), "frames": [{"file_path": "./train/r_0", "transform_matrix":
                                                             c2w.tolist()}]}
    (tmp_path / "transforms.json").write_text(json.dumps(doc))
    (c,) = read_cameras(tmp_path)
    assert (c.width, c.height, c.cx, c.cy) == (60, 40, 29.5, 19.5) and c.fx == pytest.approx(60, rel=1e-14)
    assert np.abs(c.project([[0, 0, 0]]) - [29.5, 19.5]).max() < 1e-12  # the origin is straight ahead
    doc["frames"][0]["k4"] = 0.1
    doc.update(w=60, h=40)
    (tmp_path / "transforms.json").write_text(json.dumps(doc))
    with pytest.raises(InputError) as ei:
        read_cameras(tmp_path)
    assert ei.value.field == "k4"


# ------------------------------------------------------------------------------------------- dispatch
def _blank_png(path: Path, w: int, h: int) -> None:
    import cv2

    cv2.imwrite(str(path), np.zeros((h, w), np.uint8))


def test_mvstex_round_trip_and_convention(tmp_path):
    """mvs-texturing's .cam: the pose as is, f over the larger side (MVE ``CameraInfo::fill_calibration``,
    landscape and portrait), the principal point over the size in MVE pixels, whose top-left centre is (0.5, 0.5)
    (texrecon's ``get_pixel_coords`` subtracts 0.5). Checked against MVE's projection formula, written out here."""
    from photoreg.formats import mvstex

    cams = [c.copy(dist=np.zeros(5)) for c in _random_cameras(21, n=4)]
    cams[1] = cams[1].copy(width=1200, height=1800, cx=611.3, cy=905.2)  # portrait
    files = write_cameras(tmp_path, cams, "mvstex")
    assert [p.name for p in files] == [f"{Path(c.name).stem}.cam" for c in cams]
    for c, p in zip(cams, files):
        _blank_png(tmp_path / f"{Path(c.name).stem}.jpg", c.width, c.height)
        v = [float(x) for x in p.read_text().split()]
        t, R, (f, d0, d1, pa, ppx, ppy) = np.array(v[:3]), np.array(v[3:12]).reshape(3, 3), v[12:]
        w, h = c.width, c.height
        ax, ay = (f * h / pa, f * h) if w / h * pa < 1 else (f * w, f * w * pa)  # fill_calibration
        K = np.array([[ax, 0, w * ppx], [0, ay, h * ppy], [0, 0, 1.0]])
        X = _points(c)
        x = (X @ R.T + t) @ K.T
        np.testing.assert_allclose(x[:, :2] / x[:, 2:] - 0.5, c.project(X), atol=1e-6)
        assert d0 == d1 == 0.0
    back = read_cameras(tmp_path)
    _assert_same(cams, back)
    assert detect_camera_format(files[0]) == "mvstex"
    with pytest.raises(InputError, match="lens distortion"):
        mvstex.write_mvstex_cameras(tmp_path / "d", [cams[0].copy(dist=[0.1, 0, 0, 0, 0])])
    with pytest.raises(InputError, match=r"share a file stem \(IMG_1.jpg and IMG_1.png\)"):  # named the folder only
        mvstex.write_mvstex_cameras(tmp_path / "s", cams[:2], image_names=["IMG_1.jpg", "IMG_1.png"])
    (tmp_path / "x").mkdir()
    (tmp_path / "x" / "a.cam").write_text("0 0 0 1 0 0 0 1 0 0 0 1\n0.8 0 0 1 0.5 0.5\n")
    with pytest.raises(InputError, match="no image a.jpg"):
        read_cameras(tmp_path / "x")
    _blank_png(tmp_path / "x" / "a.png", 64, 48)
    (tmp_path / "x" / "a.cam").write_text("0 0 0 1 0 0\n")
    with pytest.raises(InputError, match="18 numbers"):
        read_cameras(tmp_path / "x")


def test_openmvs_sample_scene_round_trips_byte_for_byte(tmp_path, shared_data):
    """OpenMVS's own sample scene (Sceaux, MVSI version 3: 11 images, 12,683 points with 45,518 views and colours)
    parsed whole and written back is the same file: the layout the writer uses is the format's."""
    from photoreg.formats.openmvs import read_mvs, write_mvs

    src = shared_data / "texturing" / "openmvs_sceaux" / "scene.mvs"
    scene = read_mvs(src, points=True)
    assert len(scene.vertices) == 12683 and sum(len(v[0]) for v in scene.views) == 45518
    out = write_mvs(tmp_path / "rt.mvs", scene)
    assert out.read_bytes() == src.read_bytes()


def test_openmvs_writer_keeps_cameras_points_and_views(tmp_path, caplog):
    from photoreg.formats.openmvs import read_mvs

    cams = [c.copy(dist=np.zeros(5)) for c in _random_cameras(8, n=4)]
    cams[3] = cams[1].copy(R=cams[3].R, t=cams[3].t, name=cams[3].name)  # shares cams[1]'s intrinsics
    xyz = np.array([[1.0, 2.0, 3.0], [4.0, 5.0, 6.5], [7.0, 8.0, 9.0]])
    rgb = np.array([[10, 20, 30], [40, 50, 60], [70, 80, 90]], np.uint8)
    obs = [(np.array([0, 1]), np.zeros((2, 2))), (np.array([1]), np.zeros((1, 2))), (np.zeros(0, int), None),
           (np.array([1]), np.zeros((1, 2)))]
    files = write_cameras(tmp_path, cams, "openmvs", image_names=[f"images/{c.name}" for c in cams],
                          points3d=(xyz, rgb), observations=obs)
    assert files == [tmp_path / "scene.mvs"] and detect_camera_format(tmp_path) == "openmvs"
    _assert_same(cams, read_cameras(tmp_path))  # names: the images' file names
    sc = read_mvs(files[0], points=True)
    assert len(sc.platforms) == 3 and [im["name"] for im in sc.images][0] == f"images/{cams[0].name}"
    np.testing.assert_allclose(sc.vertices, xyz[:2])  # the point no photo sees is left out
    assert [v[0].tolist() for v in sc.views] == [[0], [0, 1, 3]] and sc.colors.tolist() == rgb[:2].tolist()
    with pytest.raises(InputError, match="lens distortion"):
        write_cameras(tmp_path / "d", [cams[0].copy(dist=[0.1, 0, 0, 0, 0])], "openmvs")
    import logging

    with caplog.at_level(logging.WARNING):
        write_cameras(tmp_path / "geo", cams, "openmvs", points3d=(xyz + 5.3e6, rgb), observations=obs)
    assert "float32" in caplog.text


def test_dispatch_every_format(tmp_path):
    cams = _random_cameras(16, n=3, centred=True, distortion=lambda i: [0.01 * i, -0.003, 0, 0, 0])
    sizes = [(c.width, c.height) for c in cams]
    worst = {}
    for fmt in FORMATS:
        d = tmp_path / fmt
        ref = [pmvs.undistorted_camera(c) for c in cams] if fmt in ("pmvs", "mvstex", "openmvs") else cams
        files = write_cameras(d, cams, fmt, points3d=np.zeros((4, 3)), undistort=True) if fmt == "pmvs" else \
            write_cameras(d, ref, fmt, points3d=np.zeros((4, 3)))
        assert all(p.is_file() for p in files)
        assert detect_camera_format(d) == fmt
        if fmt == "bundler":
            back = read_cameras(d, image_sizes=sizes)
        elif fmt == "pmvs":
            back = [pmvs.read_pmvs_camera(p, image_size=s) for p, s in zip(files, sizes)]
        elif fmt == "mvstex":  # the images beside the .cam files give the sizes
            for c in cams:
                _blank_png(d / f"{Path(c.name).stem}.jpg", c.width, c.height)
            back = read_cameras(d)
        else:
            back = read_cameras(d)
        worst[fmt] = _assert_same(ref, back)
        assert not list(d.rglob(".*.tmp*"))  # atomic writes leave no temporary files
    assert set(worst) == set(FORMATS)
    with pytest.raises(InputError, match="unknown camera format"):
        write_cameras(tmp_path, cams, "vrml")
    with pytest.raises(InputError, match="unique"):
        write_cameras(tmp_path / "dup", [cams[0], cams[0]], "colmap")
    with pytest.raises(InputError, match="not found"):
        read_cameras(tmp_path / "missing")
    assert detect_camera_format(Path(write_cameras(tmp_path / "m", cams, "metashape")[0])) == "metashape"


def test_read_camera_file_picks_one_camera_by_name_or_image(tmp_path):
    """One reader for every single-camera input (render --camera, locate --init/--intrinsics, info)."""
    import json

    from photoreg.errors import InputError
    from photoreg.formats.cameras import read_camera_file

    a = Camera(640, 480, 500.0, 500.0, 320.0, 240.0, name="IMG_0001")
    b = Camera(640, 480, 600.0, 600.0, 320.0, 240.0, name="IMG_0002")
    gt = tmp_path / "ground_truth.json"
    gt.write_text(json.dumps({"cameras": [dict(a.to_dict(), image="photos/IMG_0001.jpg"),
                                          dict(b.to_dict(), image="photos/IMG_0002.jpg")]}))
    assert read_camera_file(gt, "IMG_0002").fx == 600.0
    assert read_camera_file(gt, "IMG_0001.jpg").fx == 500.0  # the entry's image name
    assert read_camera_file(gt, image=tmp_path / "x" / "IMG_0002.jpg").fx == 600.0  # locate: by the photo
    with pytest.raises(InputError, match="holds 2 cameras.*IMG_0001"):
        read_camera_file(gt)
    with pytest.raises(InputError, match="no camera named 'nope'"):
        read_camera_file(gt, "nope")
    rep = tmp_path / "camera.json"  # locate's report form
    rep.write_text(json.dumps({"camera": b.to_dict(), "rmse_px": 0.3}))
    assert read_camera_file(rep).fx == 600.0
    with pytest.raises(InputError, match="camera file not found"):
        read_camera_file(tmp_path / "missing.json")
    # the OpenCV JSON register writes, and a transforms.json, are camera files too
    write_cameras(tmp_path / "ocv", [b], "opencv", image_names=["IMG_0002.jpg"])
    assert read_camera_file(tmp_path / "ocv" / "IMG_0002.jpg.json").fx == 600.0
    tj = write_cameras(tmp_path / "ns", [a, b], "nerfstudio", image_names=["IMG_0001.jpg", "IMG_0002.jpg"])[0]
    assert read_camera_file(tj, "IMG_0002.jpg").fx == 600.0


def test_read_camera_file_lists_one_name_per_camera_and_counts_the_rest(tmp_path):
    """12 cameras answering to name, image file name and stem: the message listed 20 names (10 cameras, each twice)
    and said nothing of the other 2. Now 10 cameras once each, then how many more."""
    import json

    from photoreg.errors import InputError
    from photoreg.formats.cameras import read_camera_file

    cams = [Camera(640, 480, 500.0 + i, 500.0, 320.0, 240.0, name=f"IMG_{i:04d}") for i in range(1, 13)]
    gt = tmp_path / "ground_truth.json"
    gt.write_text(json.dumps({"cameras": [dict(c.to_dict(), image=f"photos/{c.name}.jpg") for c in cams]}))
    for name, want in ((None, "holds 12 cameras; choose one by name"), ("nope", "no camera named 'nope'; known")):
        with pytest.raises(InputError) as e:
            read_camera_file(gt, name)
        msg = str(e.value)
        assert want in msg, msg
        listed = msg[msg.index("IMG_0001"):].rstrip(")").split(", ")
        assert listed == [f"IMG_{i:04d}.jpg" for i in range(1, 11)] + ["… and 2 more"], msg
    assert read_camera_file(gt, "IMG_0012").fx == 512.0  # the names left out of the list still answer


def test_read_posed_cameras_takes_every_format_and_refuses_a_missing_pose(tmp_path):
    """Texturing's reader: a camera without R or t is an error (it silently became the identity pose)."""
    from photoreg.formats.cameras import read_posed_cameras

    rng = np.random.default_rng(4)
    cams = [Camera(640, 480, 500.0 + 10 * i, 500.0 + 10 * i, 319.5, 239.5, dist=[0.05, -0.01, 0, 0, 0],
                   R=rotation_from_rvec(rng.normal(0, 0.3, 3)), t=rng.normal(0, 1, 3), name=f"IMG_{i:04d}.jpg")
            for i in range(3)]
    for fmt in ("colmap", "colmap-bin", "metashape", "opencv", "nerfstudio"):
        write_cameras(tmp_path / "cameras" / fmt, cams, fmt)
    for where in (tmp_path / "cameras", tmp_path / "cameras" / "colmap", tmp_path / "cameras" / "metashape",
                  tmp_path / "cameras" / "nerfstudio" / "transforms.json"):
        back = {c.name: c for c in read_posed_cameras(where)}
        assert set(back) == {c.name for c in cams}, where
        assert all(np.abs(back[c.name].P - c.P).max() < 1e-6 for c in cams), where
    ours = tmp_path / "cams.json"
    d = [c.to_dict() for c in cams]
    del d[1]["R"]
    ours.write_text(json.dumps(d))
    with pytest.raises(InputError, match=r"\[R\].*camera 1 .*no pose"):
        read_posed_cameras(ours)


@pytest.mark.parametrize("binary", [False, True])
def test_colmap_points_with_tracks_read_by_pycolmap(tmp_path, binary):
    """Points with their observations (register writes its scan control points so): pycolmap reads the
    tracks, its own projection of each point lands on the written POINTS2D (COLMAP's +0.5 px), and the
    ERROR column is the mean reprojection error."""
    import pycolmap

    rng = np.random.default_rng(2)
    cams = [Camera(800, 600, 700.0, 700.0, 401.3, 298.2, dist=[0.03, 0.0, 0, 0, 0],
                   R=rotation_from_rvec(rng.normal(0, 0.05, 3)), t=np.array([0.3 * i, 0, 0]), name=f"IMG_{i}.jpg")
            for i in range(3)]
    X = np.column_stack([rng.uniform(-1, 1, 200), rng.uniform(-0.7, 0.7, 200), rng.uniform(4, 6, 200)])
    obs = []
    for i, c in enumerate(cams):
        pid = np.flatnonzero(rng.random(200) < 0.7 - 0.2 * i)
        uv = c.project(X[pid]) + rng.normal(0, 0.3, (len(pid), 2))
        obs.append((pid, uv))
    write_cameras(tmp_path / "m", cams, "colmap-bin" if binary else "colmap", points3d=X, observations=obs)
    rec = pycolmap.Reconstruction(str(tmp_path / "m"))
    assert rec.num_points3D() == 200
    seen = np.zeros(200, int)
    for pid, _ in obs:
        seen[pid] += 1
    for k, p in rec.points3D.items():
        assert p.track.length() == seen[k - 1]
        assert np.allclose(p.xyz, X[k - 1])
    for iid, im in rec.images.items():
        pid, uv = obs[iid - 1]
        pts2d = np.array([q.xy for q in im.points2D])
        assert np.allclose(pts2d, uv + 0.5)
        proj = np.array([rec.cameras[im.camera_id].img_from_cam(im.cam_from_world() * X[j]) for j in pid])
        assert np.abs(proj - (cams[iid - 1].project(X[pid]) + 0.5)).max() < 1e-6
    errs = np.array([p.error for p in rec.points3D.values()])
    assert 0.1 < np.median(errs[seen > 0]) < 0.8  # the 0.3 px noise


def _cam_dict(**over):
    d = {"name": "photo.png", "width": 320, "height": 240, "fx": 277.1, "fy": 277.1, "cx": 159.5, "cy": 119.5,
         "dist": [0.0] * 5, "R": [[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]], "t": [0.0, 1.0, 0.0]}
    d.update(over)
    return d


@pytest.mark.parametrize("over, field, want", [
    ({"fx": "277.1"}, "fx", "expected a number (pixels), got '277.1'"),  # was accepted
    ({"fx": True, "width": True}, "width", "expected a whole number of pixels, got True"),  # a 1×1 camera, f=1
    ({"t": [0, True, 0]}, "t", "expected 3 numbers"),
    ({"name": 5}, "name", "as a string"),
    ({"R": [[2.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]]}, "R", "R is not a rotation (RᵀR ≠ I or det ≠ +1)"),
    ({"R": [[0.0] * 3] * 3}, "R", "R is not a rotation"),
    ({"R": [[-1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]]}, "R", "det = -1"),  # a reflection
    ({"dist": [float("nan"), 0, 0, 0, 0]}, "dist", "dist has non-finite values"),  # was "[R/t]", no file
    ({"t": [float("nan"), 0, 0]}, "t", "t has non-finite values"),
])
def test_camera_json_values_are_typed_and_r_is_a_rotation(tmp_path, over, field, want):
    """The one camera reader (read_camera_file / read_posed_cameras → Camera.from_dict) names the file, the
    field and the camera."""
    from photoreg.formats.cameras import read_camera_file, read_posed_cameras

    p = tmp_path / "cam.json"
    p.write_text(json.dumps(_cam_dict(**over)))
    for read in (read_camera_file, read_posed_cameras):
        with pytest.raises(InputError) as e:
            read(p)
        assert want in str(e.value) and e.value.field == field and e.value.path == str(p), str(e.value)


def test_camera_json_tolerates_float_noise_in_r_and_names_a_bad_list_entry(tmp_path):
    from photoreg.formats.cameras import read_camera_file, read_posed_cameras

    R = rotation_from_rvec([0.3, -0.2, 0.1])
    p = tmp_path / "cams.json"
    p.write_text(json.dumps([_cam_dict(R=np.round(R, 6).tolist()), 5]))
    with pytest.raises(InputError) as e:
        read_posed_cameras(p)
    assert "entry 1 is 5" in str(e.value) and e.value.field == "cameras[1]" and "cams.json" in str(e.value)
    p.write_text(json.dumps([_cam_dict(R=np.round(R, 6).tolist())]))  # 6 decimals: RᵀR − I ≈ 1e-6
    assert np.allclose(read_camera_file(p).R, R, atol=1e-6)


def test_image_size_refuses_truncated_and_undecodable_photos(tmp_path, shared_data):
    """image_size (the size of the photos beside a bundle.out, a nerfstudio / MVS-Texturing scene, ...) read the
    header with Pillow and fell back to OpenCV on any exception: a cut-off copy whose header survived gave its size
    silently. Now a truncated JPEG (Strecha fountain-P11, 3072×2048) or PNG (Middlebury templeSR0001, 640×480) at any
    cut raises InputError naming the copy; the intact files and a Radiance .hdr (no Pillow reader: OpenCV) are
    measured."""
    import cv2

    from photoreg.formats.cameras import image_size

    photos = [shared_data / "sfm/strecha/fountain-P11/images/0000.jpg",
              shared_data / "sfm/middlebury/templeSparseRing/templeSR0001.png"]
    for src in photos:
        if not src.is_file():
            pytest.skip(f"{src} not found")
        data = src.read_bytes()
        h, w = cv2.imread(str(src), cv2.IMREAD_UNCHANGED).shape[:2]
        assert image_size(src) == (w, h) and (w, h) in ((3072, 2048), (640, 480))
        for cut in (len(data) // 2, len(data) - 300, 200):
            bad = tmp_path / f"cut{cut}{src.suffix}"
            bad.write_bytes(data[:cut])
            with pytest.raises(InputError, match="truncated") as ei:
                image_size(bad)
            assert str(bad) in str(ei.value)
    junk = tmp_path / "junk.jpg"
    junk.write_bytes(b"this is not an image" * 20)
    with pytest.raises(InputError, match="cannot decode") as ei:
        image_size(junk)
    assert str(junk) in str(ei.value)
    hdr = tmp_path / "radiance.hdr"
    cv2.imwrite(str(hdr), np.ones((30, 40, 3), np.float32))
    assert image_size(hdr) == (40, 30)

"""Scan readers (photoreg.formats: E57, PTX, LAS/LAZ, PLY, PTS) on real files and round trips.

Real files: ``../shared/data/scans`` — libE57Format test data (asmaloney/libE57Format-test-data,
CC0; ``reference/`` from libe57.org under its test-data licence), PDAL test data (BSD) for
PTX / PTS / LAS, laspy test data (BSD). Each file is checked against what it declares itself
(E57 headers read through pye57, LAS headers through laspy, PTX headers and PTS count lines
parsed here) plus a few values PDAL's own tests assert.
"""

from __future__ import annotations

import logging
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import SHARED_DATA as DATA  # ../shared/data, or PHOTOREG_SHARED_DATA

from photoreg.errors import InputError
from photoreg.formats import detect_scan_format, list_scan_images, load_scan, load_scans
from photoreg.formats.e57 import quaternion_to_matrix

SCANS = DATA / "scans"
SCAN_SUFFIXES = {".e57", ".ptx", ".las", ".laz", ".ply", ".pts", ".xyz", ".txt"}


def _scan_files() -> list[Path]:
    if not SCANS.is_dir():
        return []
    return sorted(p for p in SCANS.rglob("*") if p.is_file() and p.suffix.lower() in SCAN_SUFFIXES)


needs_data = pytest.mark.skipif(not SCANS.is_dir(), reason=f"shared scan data not found at {SCANS} "
                                "(set PHOTOREG_SHARED_DATA or put shared/ beside the repository)")

# files that must fail, and a word their message must contain
BROKEN = {
    "bad-crc.e57": "checksum",
    "InvalidCVHeader.e57": "section header",
    "ZeroPointsInvalid.e57": "section header",
}
# valid E57 files that hold no data3D scan at all
NO_SCANS = {"empty.e57", "测试点云.e57", "test filename äöü.e57", "PinholeImageWithDistortionParameters.e57"}


def _rel(p: Path) -> str:
    return str(p.relative_to(SCANS))


# --------------------------------------------------------------------------- every real file
@needs_data
@pytest.mark.parametrize("path", _scan_files(), ids=_rel)
def test_every_scan_file_reads_or_fails_clearly(path: Path):
    if path.name in BROKEN:
        with pytest.raises(InputError) as ei:
            load_scans(path)
        assert path.name in str(ei.value)
        assert BROKEN[path.name] in str(ei.value)
        return
    scans = load_scans(path)
    if path.name in NO_SCANS:
        assert scans == []
        with pytest.raises(InputError, match="no scans"):
            load_scan(path)
        return
    assert scans
    for s in scans:
        assert s.xyz.dtype == np.float64 and s.xyz.shape[1] == 3
        assert np.isfinite(s.xyz).all()
        assert s.source == str(path)
        if s.intensity is not None:
            assert s.intensity.dtype == np.float32 and len(s.intensity) == len(s)
        if s.rgb is not None:
            assert s.rgb.dtype == np.uint8
    fmt = detect_scan_format(path)
    {"e57": _check_e57, "las": _check_las, "ptx": _check_ptx, "pts": _check_pts}[fmt](path, scans)


def _check_e57(path: Path, scans):
    """Against pye57's own reader: header point counts, transformed xyz, intensity and limits."""
    import pye57

    e = pye57.E57(str(path))
    try:
        assert len(scans) == e.scan_count
        for i, s in enumerate(scans):
            h = e.get_header(i)
            has_i = "intensity" in h.point_fields
            ref = e.read_scan(i, intensity=has_i, transform=True, ignore_missing_fields=True)
            xyz = np.stack([ref["cartesianX"], ref["cartesianY"], ref["cartesianZ"]], axis=1)
            assert len(s) == len(xyz) <= h.point_count
            if "cartesianInvalidState" not in h.point_fields:
                assert len(s) == h.point_count
            np.testing.assert_allclose(s.xyz, xyz, rtol=0, atol=1e-9)
            assert s.has_intensity == has_i
            if has_i:
                np.testing.assert_array_equal(s.intensity, ref["intensity"])
                try:
                    lo, hi = h.intensityMinimum, h.intensityMaximum
                except Exception:  # noqa: BLE001 - no intensityLimits
                    lo = hi = None
                if lo is not None and hi > lo:
                    assert s.intensity_range == (lo, hi)
                    assert s.intensity.min() >= lo and s.intensity.max() <= hi
            assert s.has_colour == ("colorRed" in h.point_fields)
    finally:
        e.close()


def _check_las(path: Path, scans):
    import laspy

    las = laspy.read(str(path))
    (s,) = scans
    assert len(s) == las.header.point_count == len(las.points)
    np.testing.assert_array_equal(s.xyz[:, 0], np.asarray(las.x))
    np.testing.assert_array_equal(s.xyz[:, 2], np.asarray(las.z))
    np.testing.assert_array_equal(s.intensity, np.asarray(las.intensity, dtype=np.float32))
    assert s.intensity_range == (0.0, 65535.0)


def _ptx_blocks(path: Path):
    """Independent parse: (rows, cols, number of non-'0 0 0' points) per scan."""
    lines = [ln.split() for ln in path.read_text().splitlines() if ln.strip()]
    out, i = [], 0
    while i < len(lines):
        cols, rows = int(lines[i][0]), int(lines[i + 1][0])
        pts = lines[i + 10:i + 10 + rows * cols]
        out.append((rows, cols, sum(1 for p in pts if any(float(v) != 0 for v in p[:3]))))
        i += 10 + rows * cols
    return out


def _check_ptx(path: Path, scans):
    blocks = _ptx_blocks(path)
    assert len(scans) == len(blocks)
    for s, (rows, cols, kept) in zip(scans, blocks):
        assert len(s) == kept
        assert s.grid_shape == (rows, cols)
        assert s.grid[:, 0].max() < rows and s.grid[:, 1].max() < cols
        assert s.station is not None
        assert s.intensity_range == (0.0, 1.0)


def _check_pts(path: Path, scans):
    first = path.read_text().split("\n", 1)[0].split()
    (s,) = scans
    if len(first) == 1:
        assert len(s) == int(first[0])
    else:
        assert len(s) == sum(1 for ln in path.read_text().splitlines() if ln.strip())


# --------------------------------------------------------------------------- known values
@needs_data
def test_ptx_values_pdal_asserts():
    """Values from PDAL's PtxReaderTest (which scales intensity by 4096; we keep it as read)."""
    s = load_scan(SCANS / "ptx" / "1.2-with-color.ptx")
    assert len(s) == 15 * 71
    np.testing.assert_allclose(s.xyz[0], [637012.24, 849028.31, 431.66])
    np.testing.assert_allclose(s.xyz[489], [635770.47, 851464.67, 422.28])
    assert s.rgb[0].tolist() == [68, 77, 88] and s.rgb[489].tolist() == [105, 85, 114]
    assert s.intensity[0] == np.float32(0.034912) and s.intensity[489] == np.float32(0.019775)
    assert s.grid[489].tolist() == [489 % 71, 489 // 71]

    c = load_scan(SCANS / "ptx" / "complex-transform.ptx")
    assert len(c) == 4  # 8 of the 12 grid cells are "0 0 0"
    np.testing.assert_allclose(c.xyz[0], [-3.034408, -3.173781, -1.823750], atol=2e-6)
    assert c.rgb[0].tolist() == [33, 38, 24]
    assert c.grid.tolist() == [[4, 0], [5, 0], [0, 1], [1, 1]]
    np.testing.assert_allclose(c.station[:3, 3], [-3.028748, -3.819741, -1.384333])

    a, b = load_scans(SCANS / "ptx" / "multiple-and-transform.ptx")
    np.testing.assert_allclose(a.xyz, b.xyz, rtol=0, atol=1e-6)  # same points, the first transformed
    assert a.rgb is None and b.rgb is None
    assert len(load_scan(SCANS / "ptx" / "multiple-and-transform.ptx")) == 8

    n = load_scan(SCANS / "ptx" / "no-color.ptx")
    np.testing.assert_allclose(n.xyz[14], [635795.24, 849310.43, 426.61])
    assert n.intensity[14] == np.float32(0.035645)


@needs_data
def test_pts_values_pdal_asserts(caplog):
    t = load_scan(SCANS / "pts" / "test.pts")
    assert len(t) == 19
    np.testing.assert_allclose(t.xyz[0], [3.980972, -2.006119, -0.010086])
    assert t.rgb[0].tolist() == [97, 59, 38] and t.intensity[0] == -1035
    assert t.intensity_range == (-2048.0, 2047.0)
    with caplog.at_level(logging.WARNING):
        b = load_scan(SCANS / "pts" / "bunny_8.pts")  # declares 8 points, has 9 lines
    assert len(b) == 8 and b.intensity is None
    assert "ignored" in caplog.text
    np.testing.assert_allclose(b.xyz[0], [-0.037829, 0.12794, 0.004474])
    s = load_scan(SCANS / "pts" / "site_56_8.pts")  # no count line
    assert len(s) == 8 and s.intensity[0] == -255
    np.testing.assert_allclose(s.xyz[0], [6691.797611, 17.347517, 1203.033447])


@needs_data
def test_las_values():
    s = load_scan(SCANS / "las" / "simple.las")
    assert len(s) == 1065 and s.rgb is not None
    a = load_scan(SCANS / "las" / "autzen_trim.laz")
    assert len(a) == 110000 and a.intensity.max() == 254
    p = load_scan(SCANS / "las" / "plane.laz")
    assert len(p) == 28185 and (p.intensity.min(), p.intensity.max()) == (2816, 37888)
    assert p.rgb is None  # the colour dimensions are all zero
    assert np.ptp(p.xyz[:, 0]) < 2.5 and np.ptp(p.xyz[:, 1]) < 2.5  # a 2×2 m plane
    c = load_scan(SCANS / "las" / "simple1_4.las")  # 16-bit colour → shifted to 8 bits
    assert c.rgb.max() == 65024 >> 8


@needs_data
def test_e57_values_and_merge(caplog):
    assert len(load_scan(SCANS / "e57" / "reference" / "bunnyInt32.e57")) == 30571
    cube = load_scan(SCANS / "e57" / "self" / "ColouredCubeFloat.e57")
    assert len(cube) == 7680 and cube.intensity is None and cube.rgb.max() == 255
    np.testing.assert_allclose(cube.bounds()[0], [-0.5] * 3)
    # 16-bit colour (0..65535 limits) from las2e57, which pye57's uint8 buffers cannot read
    c16 = load_scan(SCANS / "e57" / "3rdParty" / "las2e57" / "ColourRepresentation.e57")
    assert len(c16) == 153 and sorted(np.unique(c16.rgb, axis=0).tolist()) == [[0, 0, 255], [0, 255, 0], [255, 0, 0]]
    ab = load_scans(SCANS / "e57" / "A_B.e57")
    assert [len(s) for s in ab] == [2, 4]
    with caplog.at_level(logging.WARNING):
        m = load_scan(SCANS / "e57" / "A_B.e57")
    # its two scans' intensities are on scales ~300× apart (0–0.873 and 0–257.9): each is mapped to 0–1 by its own
    assert len(m) == 6 and m.intensity_range == (0.0, 1.0) and "different scales" in caplog.text
    spans = [s.intensity_range[1] - s.intensity_range[0] for s in ab]
    assert spans[0] == pytest.approx(0.873047, abs=1e-5) and spans[1] == pytest.approx(257.8960266113281)
    np.testing.assert_allclose(m.intensity, np.concatenate([(s.intensity - s.intensity_range[0]) / w
                                                            for s, w in zip(ab, spans)]), rtol=1e-6)
    caplog.clear()
    with pytest.raises(InputError, match="2 scans"):
        load_scan(SCANS / "e57" / "A_B.e57", merge=False)
    with caplog.at_level(logging.WARNING):
        d = load_scan(SCANS / "e57" / "A_B_different_dims.e57")  # one scan intensity-only, one colour-only
    assert len(d) == 2 and d.intensity is None and d.rgb is None
    assert "intensity present in 1 of 2" in caplog.text
    z = load_scan(SCANS / "e57" / "self" / "ZeroPoints.e57")  # a valid scan of zero points
    assert len(z) == 0


@needs_data
@pytest.mark.parametrize("name", ["测试点云.e57", "test filename äöü.e57"])
def test_e57_unicode_names(name):
    path = SCANS / "e57" / "self" / name
    assert detect_scan_format(path) == "e57"
    assert load_scans(path) == []
    assert list_scan_images(path) == []
    with pytest.raises(InputError) as ei:
        load_scan(path)
    assert name in str(ei.value)


@needs_data
def test_e57_pinhole_images_with_distortion():
    path = SCANS / "e57" / "self" / "PinholeImageWithDistortionParameters.e57"
    ims = list_scan_images(path)
    assert [im.name for im in ims] == ["JPEG Image Test 1", "JPEG Image Test 2", "JPEG Image Test 3"]
    assert all(im.kind == "pinhole" and (im.width, im.height) == (1, 1) and im.pose is None for im in ims)
    d = ims[0].intrinsics
    assert d["distortion"]["Type"] == "Testing type"
    assert (d["k1"], d["k2"], d["k3"], d["p1"], d["p2"]) == pytest.approx((1.01, 2.02, 3.03, 11.11, 12.12))
    assert d["distortion"]["CV_FX"] == pytest.approx(31.31)
    assert ims[1].intrinsics["k3"] == 0.0
    assert "distortion" not in ims[2].intrinsics
    assert ims[0].guid == "Pinhole Image 1 - JPEG Image GUID"
    img = ims[0].load()
    assert img.dtype == np.uint8 and img.shape == (1, 1, 3)
    with pytest.raises(InputError, match="embedded images only"):
        load_scan(path)


@needs_data
def test_other_ply_files_read_as_points():
    """PMVS point clouds (diffuse colour, normals) and an OpenMVS mesh (faces) read as vertices."""
    kermit = DATA / "pmvs" / "kermit" / "models" / "option-0000.ply"
    mesh = DATA / "texturing" / "openmvs_sceaux" / "scene_mesh.ply"
    if not (kermit.is_file() and mesh.is_file()):
        pytest.skip("PMVS / OpenMVS sample PLYs not present")
    k = load_scan(kermit)
    assert len(k) == 11616 and k.rgb is not None and k.normals is not None and k.intensity is None
    m = load_scan(mesh)
    assert len(m) == 7378


# --------------------------------------------------------------------------- round trips
def _write_e57_cartesian(path: Path, rng):
    import pye57

    n = 60
    rows, cols = np.divmod(np.arange(n), 12)
    data = {
        "cartesianX": rng.uniform(-5, 5, n), "cartesianY": rng.uniform(-5, 5, n), "cartesianZ": rng.uniform(-1, 3, n),
        "intensity": rng.uniform(0, 1, n).astype(np.float32),
        "colorRed": rng.integers(0, 256, n).astype(np.uint8), "colorGreen": rng.integers(0, 256, n).astype(np.uint8),
        "colorBlue": rng.integers(0, 256, n).astype(np.uint8),
        "rowIndex": rows.astype(np.uint16), "columnIndex": cols.astype(np.uint16),
        "cartesianInvalidState": np.where(np.arange(n) % 9 == 4, 2, 0).astype(np.int8),
    }
    q = np.array([0.8, 0.2, -0.3, 0.4])
    q /= np.linalg.norm(q)
    t = np.array([1000.0, -2000.0, 50.0])
    e = pye57.E57(str(path), mode="w")
    e.write_scan_raw(data, name="station 1", rotation=q, translation=t)
    e.close()
    return data, q, t


def test_e57_round_trip_pose_grid_invalid(tmp_path):
    rng = np.random.default_rng(3)
    path = tmp_path / "tiny.e57"
    data, q, t = _write_e57_cartesian(path, rng)
    (s,) = load_scans(path)
    ok = data["cartesianInvalidState"] == 0
    R = quaternion_to_matrix(*q)
    local = np.stack([data["cartesianX"], data["cartesianY"], data["cartesianZ"]], axis=1)
    # pye57 writes coordinates as float32
    np.testing.assert_allclose(s.xyz, local[ok].astype(np.float32) @ R.T + t, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(s.intensity, data["intensity"][ok])
    np.testing.assert_array_equal(s.rgb, np.stack([data[c][ok] for c in ("colorRed", "colorGreen", "colorBlue")], 1))
    np.testing.assert_array_equal(s.grid, np.stack([data["rowIndex"], data["columnIndex"]], 1)[ok])
    assert s.grid_shape == (5, 12)
    np.testing.assert_allclose(s.station[:3, :3], R, atol=1e-12)
    np.testing.assert_allclose(s.station[:3, 3], t)
    assert s.name == "station 1"
    assert s.intensity_range == (float(data["intensity"].min()), float(data["intensity"].max()))
    # consistent with pye57's read_scan(transform=True)
    import pye57

    ref = pye57.E57(str(path)).read_scan(0, transform=True, ignore_missing_fields=True)
    np.testing.assert_allclose(s.xyz[:, 1], ref["cartesianY"], atol=1e-9)


def _write_e57_spherical_with_image(path: Path, png: np.ndarray):
    """A spherical-only scan (integer intensity, 16-bit colour) and a pinhole PNG, via the libE57 nodes."""
    import pye57
    from pye57 import libe57

    e = pye57.E57(str(path), mode="w")
    imf = e.image_file
    scan = libe57.StructureNode(imf)
    scan.set("guid", libe57.StringNode(imf, "{sph-guid}"))
    scan.set("name", libe57.StringNode(imf, "sph"))
    limits = libe57.StructureNode(imf)
    limits.set("intensityMinimum", libe57.FloatNode(imf, 0.0))
    limits.set("intensityMaximum", libe57.FloatNode(imf, 2047.0))
    scan.set("intensityLimits", limits)
    proto = libe57.StructureNode(imf)
    for k in ("sphericalRange", "sphericalAzimuth", "sphericalElevation"):
        proto.set(k, libe57.FloatNode(imf, 0.0))
    proto.set("intensity", libe57.IntegerNode(imf, 0, 0, 2047))
    for k in ("colorRed", "colorGreen", "colorBlue"):
        proto.set(k, libe57.IntegerNode(imf, 0, 0, 65535))
    proto.set("sphericalInvalidState", libe57.IntegerNode(imf, 0, 0, 2))
    cv = libe57.CompressedVectorNode(imf, proto, libe57.VectorNode(imf, True))
    scan.set("points", cv)
    e.data3d.append(scan)
    m = 9
    ll = np.longlong  # pye57 reads numpy's "l" (int64 on Linux) as 32-bit: use "q"
    arr = {"sphericalRange": np.linspace(1, 3, m), "sphericalAzimuth": np.linspace(-np.pi, np.pi, m),
           "sphericalElevation": np.linspace(-1.0, 1.0, m), "intensity": (np.arange(m) * 200).astype(ll),
           "colorRed": np.full(m, 65535, ll), "colorGreen": np.full(m, 32768, ll), "colorBlue": np.zeros(m, ll),
           "sphericalInvalidState": np.array([0, 0, 1, 0, 0, 0, 0, 2, 0], ll)}
    bufs = libe57.VectorSourceDestBuffer()
    for k, a in arr.items():
        bufs.append(libe57.SourceDestBuffer(imf, k, a, m, True, True))
    w = cv.writer(bufs)
    w.write(m)
    w.close()

    blob_bytes = np.ascontiguousarray(png.ravel())
    im = libe57.StructureNode(imf)
    im.set("guid", libe57.StringNode(imf, "{img-guid}"))
    im.set("name", libe57.StringNode(imf, "cam0"))
    im.set("associatedData3DGuid", libe57.StringNode(imf, "{sph-guid}"))
    pose = libe57.StructureNode(imf)
    rot = libe57.StructureNode(imf)
    for k, v in zip("wxyz", (0.0, 1.0, 0.0, 0.0)):
        rot.set(k, libe57.FloatNode(imf, v))
    tr = libe57.StructureNode(imf)
    for k, v in zip("xyz", (0.1, 0.2, 0.3)):
        tr.set(k, libe57.FloatNode(imf, v))
    pose.set("rotation", rot)
    pose.set("translation", tr)
    im.set("pose", pose)
    rep = libe57.StructureNode(imf)
    blob = libe57.BlobNode(imf, len(blob_bytes))
    rep.set("pngImage", blob)
    rep.set("imageWidth", libe57.IntegerNode(imf, 8))
    rep.set("imageHeight", libe57.IntegerNode(imf, 6))
    for k, v in (("focalLength", 0.008), ("pixelWidth", 1e-5), ("pixelHeight", 1e-5), ("principalPointX", 3.5),
                 ("principalPointY", 2.5)):
        rep.set(k, libe57.FloatNode(imf, v))
    im.set("pinholeRepresentation", rep)
    e.root["images2D"].append(im)
    blob.write(blob_bytes, 0, len(blob_bytes))
    e.close()
    return arr


def test_e57_round_trip_spherical_and_image(tmp_path):
    img = np.zeros((6, 8, 3), np.uint8)
    img[..., 2] = 200
    img[0, 0] = (1, 2, 3)
    ok, png = cv2.imencode(".png", img)
    assert ok
    path = tmp_path / "sph.e57"
    arr = _write_e57_spherical_with_image(path, png)
    (s,) = load_scans(path)
    keep = arr["sphericalInvalidState"] == 0
    r, az, el = arr["sphericalRange"][keep], arr["sphericalAzimuth"][keep], arr["sphericalElevation"][keep]
    expect = np.stack([r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), r * np.sin(el)], axis=1)
    np.testing.assert_allclose(s.xyz, expect, atol=1e-6)  # FloatNode default precision is double
    np.testing.assert_array_equal(s.intensity, arr["intensity"][keep].astype(np.float32))
    assert s.intensity_range == (0.0, 2047.0)
    assert s.rgb.tolist() == [[255, 128, 0]] * int(keep.sum())
    np.testing.assert_array_equal(s.station, np.eye(4))  # scanner-centric scan without a pose
    (im,) = s.images
    assert list_scan_images(path)[0].name == "cam0"
    assert (im.kind, im.width, im.height, im.guid) == ("pinhole", 8, 6, "{img-guid}")
    assert im.intrinsics["focalLength"] == 0.008 and im.intrinsics["principalPointX"] == 3.5
    np.testing.assert_allclose(im.pose[:3, :3], np.diag([1.0, -1.0, -1.0]), atol=1e-12)
    np.testing.assert_allclose(im.pose[:3, 3], [0.1, 0.2, 0.3])
    np.testing.assert_array_equal(im.load(), img)
    cam = im.camera()
    assert cam.fx == pytest.approx(800.0) and cam.cx == 3.5


def test_las_round_trip(tmp_path):
    import laspy

    rng = np.random.default_rng(5)
    n = 500
    hdr = laspy.LasHeader(point_format=3, version="1.2")
    hdr.scales = np.array([0.001, 0.001, 0.001])
    hdr.offsets = np.array([500000.0, 4000000.0, 0.0])
    las = laspy.LasData(hdr)
    x = np.round(rng.uniform(500000, 500100, n), 3)
    y = np.round(rng.uniform(4000000, 4000100, n), 3)
    z = np.round(rng.uniform(0, 30, n), 3)
    las.x, las.y, las.z = x, y, z
    inten = rng.integers(0, 65536, n).astype(np.uint16)
    las.intensity = inten
    rgb16 = rng.integers(0, 65536, (n, 3)).astype(np.uint16)
    las.red, las.green, las.blue = rgb16.T
    for suffix in (".las", ".laz"):
        path = tmp_path / f"tiny{suffix}"
        las.write(str(path))
        s = load_scan(path)
        np.testing.assert_allclose(s.xyz, np.stack([x, y, z], 1), rtol=0, atol=1e-6)
        np.testing.assert_array_equal(s.intensity, inten.astype(np.float32))
        np.testing.assert_array_equal(s.rgb, (rgb16 >> 8).astype(np.uint8))
        assert s.intensity_range == (0.0, 65535.0)
    trunc = tmp_path / "trunc.las"
    trunc.write_bytes((tmp_path / "tiny.las").read_bytes()[:4000])
    with pytest.raises(InputError, match="truncated") as ei:
        load_scan(trunc)
    assert "trunc.las" in str(ei.value)


@pytest.mark.parametrize("text", [False, True])
@pytest.mark.parametrize("iname", ["intensity", "scalar_Intensity", "reflectance"])
def test_ply_round_trip(tmp_path, text, iname):
    from plyfile import PlyData, PlyElement

    rng = np.random.default_rng(7)
    n = 40
    v = np.zeros(n, dtype=[("x", "f8"), ("y", "f8"), ("z", "f8"), (iname, "f4"), ("red", "u1"), ("green", "u1"),
                           ("blue", "u1"), ("nx", "f4"), ("ny", "f4"), ("nz", "f4")])
    for c in ("x", "y", "z"):
        v[c] = rng.uniform(-10, 10, n)
    v[iname] = rng.uniform(0, 1000, n).astype(np.float32)
    for c in ("red", "green", "blue"):
        v[c] = rng.integers(0, 256, n)
    nrm = rng.normal(size=(n, 3))
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    v["nx"], v["ny"], v["nz"] = nrm.T.astype(np.float32)
    faces = np.zeros(2, dtype=[("vertex_indices", "i4", (3,))])
    faces["vertex_indices"] = [[0, 1, 2], [2, 3, 4]]
    path = tmp_path / "cloud.ply"
    PlyData([PlyElement.describe(v, "vertex"), PlyElement.describe(faces, "face")], text=text).write(str(path))
    s = load_scan(path)
    np.testing.assert_allclose(s.xyz, np.stack([v["x"], v["y"], v["z"]], 1), rtol=1e-15 if not text else 1e-6)
    np.testing.assert_allclose(s.intensity, v[iname], rtol=1e-6)
    np.testing.assert_array_equal(s.rgb, np.stack([v["red"], v["green"], v["blue"]], 1))
    np.testing.assert_allclose(s.normals, nrm, atol=1e-6)
    assert s.intensity_range is None  # float property: no declared range


def test_ply_integer_intensity_and_missing_xyz(tmp_path):
    from plyfile import PlyData, PlyElement

    v = np.zeros(3, dtype=[("x", "f4"), ("y", "f4"), ("z", "f4"), ("scalar_reflectance", "u2")])
    v["scalar_reflectance"] = [0, 1000, 65535]
    PlyData([PlyElement.describe(v, "vertex")]).write(str(tmp_path / "a.ply"))
    s = load_scan(tmp_path / "a.ply")
    assert s.intensity.tolist() == [0, 1000, 65535] and s.intensity_range == (0.0, 65535.0)
    w = np.zeros(3, dtype=[("x", "f4"), ("y", "f4")])
    PlyData([PlyElement.describe(w, "vertex")]).write(str(tmp_path / "b.ply"))
    with pytest.raises(InputError, match="x/y/z") as ei:
        load_scan(tmp_path / "b.ply")
    assert "b.ply" in str(ei.value)


def test_ptx_round_trip_transform_missing_multi(tmp_path):
    rng = np.random.default_rng(11)
    rows, cols = 4, 3
    local = rng.uniform(-5, 5, (rows * cols, 3))
    local[[1, 6, 7]] = 0.0
    inten = rng.uniform(0, 1, rows * cols)
    a = 0.3
    R = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    t = np.array([10.0, 20.0, 1.5])
    M = np.eye(4)
    M[:3, :3] = R.T  # row-vector convention
    M[3, :3] = t

    def num(*vals):
        return " ".join(format(float(v), ".17g") for v in vals)

    def block(pts, M, pos, axes, intensity):
        head = [f"{cols}", f"{rows}", num(*pos)] + [num(*ax) for ax in axes] + [num(*row) for row in M]
        body = ["0 0 0" if not p.any() else num(*p, i) for p, i in zip(pts, intensity)]
        return "\n".join(head + body) + "\n"

    text = block(local, M, t, R.T, inten) + "\n" + block(local, np.eye(4), np.zeros(3), np.eye(3), inten)
    path = tmp_path / "two.ptx"
    path.write_text(text)
    s1, s2 = load_scans(path)
    keep = local.any(axis=1)
    np.testing.assert_allclose(s1.xyz, local[keep] @ R.T + t, atol=1e-12)
    np.testing.assert_allclose(s2.xyz, local[keep], atol=0)
    idx = np.flatnonzero(keep)
    np.testing.assert_array_equal(s1.grid, np.stack([idx % rows, idx // rows], 1))
    np.testing.assert_allclose(s1.station[:3, :3], R)
    np.testing.assert_allclose(s1.station[:3, 3], t)
    np.testing.assert_array_equal(s1.intensity, inten[keep].astype(np.float32))
    assert s1.grid_shape == (rows, cols) and s1.rgb is None
    # truncated → clear error
    bad = tmp_path / "cut.ptx"
    bad.write_text("\n".join(text.splitlines()[:15]) + "\n")
    with pytest.raises(InputError, match="truncated") as ei:
        load_scans(bad)
    assert "cut.ptx" in str(ei.value)


def test_pts_variants_and_dispatch(tmp_path):
    (tmp_path / "a.xyz").write_text("1 2 3 10 20 30\n4 5 6 40 50 60\n")  # x y z r g b
    a = load_scan(tmp_path / "a.xyz")
    assert a.rgb.tolist() == [[10, 20, 30], [40, 50, 60]] and a.intensity is None
    (tmp_path / "b.txt").write_text("//X,Y,Z,Intensity\n1.5,2,3,0.25\n4,5,6,0.5\n")  # CSV with a header row
    b = load_scan(tmp_path / "b.txt")
    assert b.xyz.tolist() == [[1.5, 2, 3], [4, 5, 6]] and b.intensity.tolist() == [0.25, 0.5]
    (tmp_path / "c.pts").write_text("2\n1 2 3 -100 1 2 3\n4 5 6 200 4 5 6\n1\n7 8 9 0 7 8 9\n")  # two blocks
    c = load_scans(tmp_path / "c.pts")
    assert [len(s) for s in c] == [2, 1] and c[0].intensity_range == (-2048.0, 2047.0)
    assert len(load_scan(tmp_path / "c.pts")) == 3
    (tmp_path / "d.dat").write_text("0.0 1.0 2.0\n3.0 4.0 5.0\n")  # unknown suffix, sniffed as text
    assert len(load_scan(tmp_path / "d.dat")) == 2
    (tmp_path / "e.dat").write_bytes(b"\x00\x01\x02binary junk" * 10)
    with pytest.raises(InputError, match="supported formats") as ei:
        load_scan(tmp_path / "e.dat")
    assert "e.dat" in str(ei.value) and "E57" in str(ei.value)
    (tmp_path / "f.e57").write_text("not an e57")
    with pytest.raises(InputError, match="signature") as ei:
        load_scan(tmp_path / "f.e57")
    assert "f.e57" in str(ei.value)
    (tmp_path / "g.pts").write_text("1 2 3\n4 five 6\n")
    with pytest.raises(InputError, match="line 2"):
        load_scan(tmp_path / "g.pts")
    with pytest.raises(InputError, match="not found"):
        load_scan(tmp_path / "missing.las")
    (tmp_path / "empty.ptx").write_text("")
    with pytest.raises(InputError, match="empty"):
        load_scan(tmp_path / "empty.ptx")


def test_text_that_is_no_point_cloud_is_refused(tmp_path, shared_data):
    """Strecha's images/K.txt (a 3×3 intrinsic matrix; Strecha et al. 2008) was read as 3 points, and Middlebury's
    templeSR_par.txt (Seitz et al. 2006: a count, then 'name k11..t3' lines) failed on 'line 2: expected
    numbers': both are UnknownFormatErrors naming the file. Matrix-shaped text declared by a count line or named
    .xyz, and 2 or 5 points, are still points."""
    from photoreg.errors import UnknownFormatError

    k = shared_data / "sfm/strecha/fountain-P11/images/K.txt"
    par = shared_data / "sfm/middlebury/templeSparseRing/templeSR_par.txt"
    with pytest.raises(UnknownFormatError, match=r"3 lines of 3 numbers, the shape of a 3×3 matrix") as ei:
        load_scan(k)
    assert str(k) in str(ei.value)
    with pytest.raises(UnknownFormatError, match="not a text point cloud") as ei:
        load_scan(par)
    assert str(par) in str(ei.value) and "line 2" not in str(ei.value)
    (tmp_path / "p.txt").write_text("1 0 0 0\n0 1 0 0\n0 0 1 0\n")  # a 3×4 P
    with pytest.raises(UnknownFormatError, match="3×4 matrix"):
        load_scan(tmp_path / "p.txt")
    (tmp_path / "k.txt").write_text("3\n" + k.read_text())  # a count line says these are 3 points
    assert load_scan(tmp_path / "k.txt").xyz.tolist() == np.loadtxt(k).tolist()
    (tmp_path / "k3.xyz").write_text(k.read_text())  # so does the suffix
    assert len(load_scan(tmp_path / "k3.xyz")) == 3
    rows = np.arange(15.0).reshape(5, 3)
    np.savetxt(tmp_path / "five.txt", rows)
    assert load_scan(tmp_path / "five.txt").xyz.tolist() == rows.tolist()
    (tmp_path / "notes.txt").write_text("scanned on 3 May\nstation 2 of 4\n")
    with pytest.raises(UnknownFormatError, match="not a text point cloud"):
        load_scan(tmp_path / "notes.txt")


def test_ply_scan_keeps_its_grid_and_station(tmp_path):
    """The PLY photoreg writes for a structured scan holds row/column and the station (comments): both come
    back, so a PLY project gets the station panorama and the native grid image like an E57 one."""
    from photoreg.formats import load_scan
    from photoreg.synthetic import make_grotto, write_scan_file

    scan = make_grotto(1, n_photos=1, scale=0.25, scan_step_deg=1.0).scan
    p = tmp_path / "scan.ply"
    write_scan_file(p, scan)
    back = load_scan(p)
    assert back.grid_shape == scan.grid_shape and np.array_equal(back.grid, scan.grid)
    assert np.abs(back.station - scan.station).max() < 1e-12
    assert np.abs(back.xyz - scan.xyz).max() < 1e-6


# --------------------------------------------------------------------------- a folder of scan files (one per station)
FOLDER_GEO = np.array([412345.678, 5412345.123, 312.5])  # UTM-like: float32 anywhere would lose decimetres


@pytest.fixture(scope="module")
def two_stations():
    """Two stations of the synthetic grotto (coarse) moved to UTM-like coordinates, as a FARO / Leica project
    exports them: one file per station, already registered into one frame."""
    import dataclasses

    from photoreg.synthetic import make_grotto

    scene = make_grotto(1, n_photos=1, scale=0.25, scan_step_deg=1.0)
    st2 = scene.scan.station.copy()
    st2[:3, 3] += [0.9, 0.4, 0.0]
    out = []
    for s in (scene.scan, scene.simulate_scan(st2, step_deg=1.5, name="station_1")):
        st = s.station.copy()
        st[:3, 3] += FOLDER_GEO
        out.append(dataclasses.replace(s, xyz=s.xyz + FOLDER_GEO, station=st))
    return out


def test_a_folder_of_scan_files_reads_as_their_concatenation(tmp_path, two_stations, caplog):
    """load_scan(folder) is the merge of its files' scans (by name): every point in float64 at the georeferenced
    offset, every station pose, one INFO line per file; a README beside them is passed over. It raised 'not a
    file (a scan file is expected)'."""
    from photoreg.scan import Scan
    from photoreg.synthetic import write_scan_file

    folder = tmp_path / "site"
    a, b = two_stations
    write_scan_file(folder / "st02.ply", b)  # written first: the order is the names', not the files'
    write_scan_file(folder / "st01.ply", a)
    (folder / "README.txt").write_text("FARO export, 2 stations\n")
    with caplog.at_level(logging.INFO, logger="photoreg.formats"):
        merged = load_scan(folder)
    assert [r.getMessage() for r in caplog.records if "reading scan file" in r.getMessage()] == [
        f"{folder}: reading scan file 1 of 2: st01.ply", f"{folder}: reading scan file 2 of 2: st02.ply"]
    assert len(load_scans(folder)) == 2
    ref = Scan.concatenate([load_scan(folder / "st01.ply"), load_scan(folder / "st02.ply")])
    assert len(merged) == len(ref) == len(a) + len(b) > 3000
    assert merged.xyz.dtype == np.float64
    assert np.abs(merged.xyz - np.concatenate([a.xyz, b.xyz])).max() < 1e-9
    assert np.array_equal(merged.xyz, ref.xyz) and np.array_equal(merged.intensity, ref.intensity)
    assert merged.station is None and len(merged.stations) == 2
    assert np.abs(merged.stations[0] - a.station).max() < 1e-9 and np.abs(merged.stations[1] - b.station).max() < 1e-9
    assert merged.name == "site" and merged.source == str(folder)
    lo, hi = merged.bounds()
    assert np.all(lo > FOLDER_GEO - 5) and np.all(hi < FOLDER_GEO + 5)


def test_a_folder_of_files_with_different_attributes_or_no_scan_file(tmp_path, two_stations, caplog):
    """Files that differ in attributes (one E57 with intensity, one PLY without) follow merge_scans' rule: a
    warning naming the file without, and the merged scan has none; a folder with no scan file names itself and
    the accepted suffixes."""
    import dataclasses

    from photoreg.synthetic import write_scan_file

    a, b = two_stations
    write_scan_file(tmp_path / "mixed" / "a.e57", a)
    write_scan_file(tmp_path / "mixed" / "b.ply", dataclasses.replace(b, intensity=None))
    with caplog.at_level(logging.WARNING):
        merged = load_scan(tmp_path / "mixed")
    assert len(merged) == len(a) + len(b) and merged.intensity is None and len(merged.stations) == 2
    assert any("intensity present in 1 of 2 scans (none in b.ply)" in r.getMessage() for r in caplog.records)
    assert np.abs(merged.xyz[:len(a)] - a.xyz).max() < 1e-5  # E57: float32 in the scanner frame, pose in float64
    (tmp_path / "none").mkdir()
    (tmp_path / "none" / "notes.txt").write_text("scanned on 3 May\n")
    for f in (load_scan, load_scans):
        with pytest.raises(InputError, match=r"no scan file in this folder \(expected one of \[.*'\.e57'.*'\.ptx'"
                           ) as e:
            f(tmp_path / "none")
        assert str(tmp_path / "none") in str(e.value)


def test_info_describes_a_folder_of_scan_files_and_still_a_colmap_model(tmp_path, two_stations):
    """photoreg info FOLDER of scan files: the merged scan (files, stations, points, bounds at the offset); it said
    'no camera files recognised in this folder'. A COLMAP text model (its points3D.txt holds lines of numbers, as a
    text scan does) is still described as cameras."""
    from photoreg.camera import Camera
    from photoreg.formats.colmap import write_colmap_text
    from photoreg.info import describe
    from photoreg.synthetic import write_scan_file

    a, b = two_stations
    write_scan_file(tmp_path / "site" / "st01.ply", a)
    write_scan_file(tmp_path / "site" / "st02.ply", b)
    d = describe(tmp_path / "site")
    assert d["type"] == "scan" and d["files"] == ["st01.ply", "st02.ply"] and d["scans"] == 2
    assert d["stations"] == 2 and d["points"] == len(a) + len(b)
    lo = np.minimum(a.xyz.min(axis=0), b.xyz.min(axis=0))
    assert np.abs(np.asarray(d["bounds_min"]) - lo).max() < 1e-9
    assert d["scan 1"]["source"] == str(tmp_path / "site" / "st02.ply")
    cams = [Camera.look_at([0, 0, 0], [0, 0, 5], up=(0, -1, 0), width=640, height=480, f=500.0, name=f"im{k}.jpg")
            for k in range(2)]
    write_colmap_text(tmp_path / "model", cams, points3d=np.random.default_rng(0).normal(size=(20, 3)),
                      colors=np.full((20, 3), 128, np.uint8))
    from photoreg.formats import is_scan_candidate

    assert is_scan_candidate(tmp_path / "model" / "points3D.txt")  # the case that must not turn it into a scan
    d = describe(tmp_path / "model")
    assert d["type"] == "cameras" and d["format"] == "colmap" and d["count"] == 2


# --------------------------------------------------------------------------- damaged text scans, non-finite points
def _ptx_text(matrix_rows, points) -> str:
    head = [str(len(points)), "1", "0 0 0", "1 0 0", "0 1 0", "0 0 1", *matrix_rows]
    return "\n".join(head + points) + "\n"


def test_damaged_text_scans_name_the_line_and_what_was_expected(tmp_path):
    rows = [f"{i}.5 {i}.25 1.0 0.5" for i in range(6)]
    short = tmp_path / "short.xyz"  # a 2-column line mid-file was read as a NaN point, with no line number
    short.write_text("\n".join(rows[:3] + ["7.5 8.5"] + rows[3:]) + "\n")
    with pytest.raises(InputError) as ei:
        load_scan(short)
    msg = str(ei.value)
    assert "short.xyz" in msg and "line 4" in msg and "2 column(s), expected at least 3" in msg and ei.value.field
    cut = tmp_path / "cut.pts"  # the count line says 40, the file ends after 3 points and a cut-off line
    cut.write_text("40\n" + "\n".join(rows[:3]) + "\n1.5 2")
    with pytest.raises(InputError) as ei:
        load_scans(cut)
    msg = str(ei.value)
    assert "cut.pts" in msg and "declares 40 points, the file ends after 3" in msg and "line 5" in msg
    assert "truncated" in msg and "ignored" not in msg and ei.value.field == "point count"
    identity = ["1 0 0 0", "0 1 0 0", "0 0 1 0", "0 0 0 1"]
    pts = ["1 2 3 0.5", "2 3 4 0.5", "3 4 5 0.5"]
    badmat = tmp_path / "badmat.ptx"  # a 3-number matrix row: "does not start with a PTX header", no line
    badmat.write_text(_ptx_text(["1 0 0", *identity[1:]], pts))
    with pytest.raises(InputError) as ei:
        load_scan(badmat)
    msg = str(ei.value)
    assert "badmat.ptx" in msg and "line 7" in msg and "expected 4 numbers (transformation matrix row)" in msg


def test_non_finite_points_are_dropped_and_counted_in_every_format(tmp_path, caplog):
    from plyfile import PlyData, PlyElement

    ptx = tmp_path / "nan.ptx"  # 0 0 0 (no return) is dropped silently, NaN / inf are counted
    ptx.write_text(_ptx_text(["1 0 0 0", "0 1 0 0", "0 0 1 0", "0 0 0 1"],
                             ["1 2 3 0.5", "nan nan nan 0.5", "0 0 0 0", "inf 1 2 0.5"]))
    ply = tmp_path / "nan.ply"
    v = np.zeros(4, dtype=[("x", "f8"), ("y", "f8"), ("z", "f8"), ("intensity", "f4")])
    v["x"] = [1, np.nan, 2, 3]
    v["z"] = [1, 1, np.inf, 1]
    PlyData([PlyElement.describe(v, "vertex")]).write(str(ply))
    xyz = tmp_path / "nan.xyz"
    xyz.write_text("1 2 3\nnan 2 3\n4 5 6\n")
    for path, kept, dropped in ((ptx, 1, 2), (ply, 2, 2), (xyz, 2, 1)):
        caplog.clear()
        with caplog.at_level(logging.WARNING):
            s = load_scan(path)
        assert len(s) == kept and np.isfinite(s.xyz).all() and np.isfinite(s.bounds()).all(), path.name
        assert f"{path.name}: dropping {dropped} of {kept + dropped} point(s) with non-finite" in caplog.text
    assert load_scan(ptx).grid.tolist() == [[0, 0]]  # the grid index of a kept point is its place in the file


def _velodyne_records(n_lasers: int = 3, n_az: int = 200) -> np.ndarray:
    """float32 (x, y, z, reflectance) records laser by laser, each a sweep of increasing azimuth (as KITTI's)."""
    az = np.linspace(-np.pi + 0.01, np.pi - 0.01, n_az)
    rec = []
    for k in range(n_lasers):
        el = 0.05 - 0.02 * k
        rec.append(np.column_stack([10 * np.cos(az), 10 * np.sin(az), np.full(n_az, 10 * np.tan(el)),
                                    np.full(n_az, 0.5)]))
    return np.concatenate(rec).astype("<f4")


def test_kitti_non_finite_records_are_dropped_and_counted_like_every_format(tmp_path, caplog):
    """A KITTI .bin with NaN / inf records was refused outright, while every other scan reader drops such
    points and counts them (load_scans); the grid is made from the finite records."""
    rec = _velodyne_records()
    (tmp_path / "clean.bin").write_bytes(rec.tobytes())
    bad = rec.copy()
    bad[[5, 250, 401], 0] = [np.nan, np.inf, np.nan]
    (tmp_path / "nan.bin").write_bytes(bad.tobytes())
    clean = load_scan(tmp_path / "clean.bin")
    with caplog.at_level(logging.WARNING):
        s = load_scan(tmp_path / "nan.bin")
    assert "nan.bin: dropping 3 of 600 point(s) with non-finite" in caplog.text
    assert len(s) == 597 and np.isfinite(s.xyz).all()
    keep = np.ones(600, bool)
    keep[[5, 250, 401]] = False
    assert clean.grid_shape == s.grid_shape == (3, clean.grid_shape[1])
    assert np.array_equal(s.grid, clean.grid[keep]) and np.allclose(s.xyz, clean.xyz[keep])


def test_a_scan_whose_points_are_all_non_finite_is_refused(tmp_path, caplog):
    """A file whose every point is NaN read as an empty scan (info showed 0 points, exit 0; later steps failed
    with less clear messages): it is an InputError naming the file. A file with no points is unchanged."""
    from plyfile import PlyData, PlyElement

    v = np.full(5, np.nan, dtype=[("x", "f8"), ("y", "f8"), ("z", "f8")])
    PlyData([PlyElement.describe(v, "vertex")]).write(str(tmp_path / "allnan.ply"))
    rec = _velodyne_records(2, 20)
    rec[:, 2] = np.nan
    (tmp_path / "allnan.bin").write_bytes(rec.tobytes())
    (tmp_path / "allnan.xyz").write_text("nan 1 2\n1 inf 2\n")
    for path, n in ((tmp_path / "allnan.ply", 5), (tmp_path / "allnan.bin", 40), (tmp_path / "allnan.xyz", 2)):
        for load in (load_scan, load_scans):
            with pytest.raises(InputError) as ei:
                load(path)
            assert str(path) in str(ei.value) and ei.value.field == "xyz", path.name
            assert f"all {n} points have non-finite" in str(ei.value)
    PlyData([PlyElement.describe(np.zeros(0, dtype=v.dtype), "vertex")]).write(str(tmp_path / "zero.ply"))
    assert len(load_scan(tmp_path / "zero.ply")) == 0


def test_scans_on_different_intensity_scales_are_merged_on_one(two_stations, caplog):
    """Station files on clearly different intensity scales (an E57's 0–1 reflectance beside a 16-bit LAS export) are
    each mapped to 0–1 by their own range before merging, with a warning naming the scales: merged as read, a render
    of the merged scan stretched over the view showed the 0–1 station's points black. One scale: values unchanged."""
    import dataclasses

    from photoreg.camera import Camera
    from photoreg.formats import merge_scans
    from photoreg.render import render_pinhole

    a, b = two_stations
    a = dataclasses.replace(a, intensity_range=(0.0, 1.0))
    b16 = dataclasses.replace(b, intensity=(b.intensity * 65535.0).astype(np.float32), intensity_range=(0.0, 65535.0))
    same = merge_scans([a, dataclasses.replace(b, intensity_range=(0.0, 1.0))])
    assert np.array_equal(same.intensity, np.concatenate([a.intensity, b.intensity])) and same.intensity_range == (0, 1)
    with caplog.at_level(logging.WARNING):
        merged = merge_scans([a, b16])
    assert merged.intensity_range == (0.0, 1.0)
    assert np.abs(merged.intensity[len(a):] - b.intensity).max() < 1e-5
    assert np.abs(merged.intensity[:len(a)] - a.intensity).max() < 1e-6
    assert any("different scales" in r.getMessage() and "65535" in r.getMessage() for r in caplog.records)
    # what it is for: in a render of the merged scan both stations' points have their contrast
    eye = a.station[:3, 3]
    cam = Camera.look_at(eye, eye + np.array([1.0, 0.3, -0.1]), width=320, height=240, fov_deg=70.0)
    r = render_pinhole(merged, cam)
    from_a = r.mask & (r.index >= 0) & (r.index < len(a))
    assert from_a.sum() > 1000
    assert np.median(r.image_u8[from_a]) > 40  # as read, the 0–1 station was stretched against 0–65535: ~0

"""Intensity renderer: index/depth exactness, occlusion safety, coverage, panoramas, grid images.

Ground truth: the synthetic grotto (:func:`photoreg.synthetic.make_grotto`, exact mesh, scan and
photo cameras); KITTI object-benchmark frames (LiDAR + photo with calibrated extrinsics; Geiger
et al., "Are we ready for autonomous driving?", CVPR 2012; CC BY-NC-SA 3.0, via
kuixu/kitti_object_vis); PDAL's PTX test files (BSD).
"""

from __future__ import annotations

import json
import logging
import math

import cv2
import numpy as np
import pytest

from photoreg.camera import Camera, rotation_from_rvec
from photoreg.errors import InputError
from photoreg.render import (
    normalize_intensity,
    prepare_scan,
    render_grid,
    render_panorama,
    render_pinhole,
)
from photoreg.scan import Scan

GEO = np.array([4.5e5, 5.3e6, 300.0])


# ----------------------------------------------------------------------------- scenes
@pytest.fixture(scope="module")
def grotto():
    """Grotto with 400×300 photo cameras and a 0.4° scan: about 2.2 px per scan point in the photos."""
    from photoreg.synthetic import make_grotto

    return make_grotto(0, n_photos=3, scale=0.25, scan_step_deg=0.1, texel_size=0.006, supersample=1)


def _scanned_mask(scene, cam, cc) -> np.ndarray:
    """Pixels whose true surface point the scanner saw (line of sight from the station, in range)."""
    st = scene.station
    S = st[:3, 3]
    xyz = cc["xyz"].reshape(-1, 3)
    ok = np.isfinite(xyz).all(axis=1)
    d = xyz[ok] - S
    L = np.linalg.norm(d, axis=1)
    _, _, t_hit = scene._cast(S, d / L[:, None])
    el = np.degrees(np.arcsin((d @ st[:3, :3])[:, 2] / L))
    info = scene.meta["scans"][scene.scan.name]
    vis = (np.abs(t_hit - L) <= 0.005 + 0.003 * L) & (el >= info["elevation_deg"][0]) & (L >= 0.3)
    out = np.zeros(len(xyz), bool)
    out[np.flatnonzero(ok)] = vis
    return out.reshape(cam.height, cam.width)


def _linf_to_pixel(r, cam):
    vv, uu = np.nonzero(r.mask)
    X = r.points(np.stack([uu, vv], axis=1).astype(float))
    uv = cam.project(X)
    return np.abs(uv - np.stack([uu, vv], axis=1)).max(axis=1), X


def _two_planes(n_near=6000, n_far=400_000, seed=0, offset=np.zeros(3)):
    """A sparse random near plate (z = 3, 1×1 m) in front of a dense far wall (z = 6, 6×4 m)."""
    rng = np.random.default_rng(seed)
    near = np.c_[rng.uniform(-0.5, 0.5, (n_near, 2)), np.full(n_near, 3.0)]
    far = np.c_[rng.uniform(-3, 3, n_far), rng.uniform(-2, 2, n_far), np.full(n_far, 6.0)]
    xyz = np.vstack([near, far])
    inten = np.r_[np.full(n_near, 0.9), 0.2 + 0.1 * rng.random(n_far)].astype(np.float32)
    rgb = np.vstack([np.tile([200, 30, 30], (n_near, 1)), np.tile([20, 40, 220], (n_far, 1))]).astype(np.uint8)
    return Scan(xyz + offset, inten, rgb=rgb), n_near


def _plate_camera(offset=np.zeros(3), w=640, h=480, f=700.0):
    return Camera.look_at(np.array([0.2, 0.1, 0.0]) + offset, np.array([0.0, 0.0, 6.0]) + offset,
                          up=(0.0, -1.0, 0.0), width=w, height=h, f=f, name="plate")


# ----------------------------------------------------------------------------- grotto ground truth
def test_grotto_index_depth_coverage(grotto):
    """Every GT photo camera, at ≈2.2 px/point (native) and ≈4.4 px/point (2× the size).

    Measured: the index map's point projects within radius + ½ px (L∞) of its pixel; its depth is
    within 1 % of the mesh's true depth on the scanned surface (no bleed-through); coverage of the
    scanned surface's silhouette ≥ 95 %; footprint radii consistent with the projected spacing.
    """
    step = math.radians(grotto.meta["scans"][grotto.scan.name]["step_deg"])
    for cam0 in grotto.cameras:
        for s in (1.0, 2.0):
            cam = cam0.scaled(s)
            cc = grotto.cast_camera(cam)
            td = cc["depth"]
            sv = _scanned_mask(grotto, cam, cc)
            r = render_pinhole(grotto.scan, cam)
            linf, X = _linf_to_pixel(r, cam)
            assert np.isfinite(X).all()
            assert np.mean(linf <= r.radius[r.mask] + 0.5 + 1e-3) >= 0.99
            zp = cam.to_camera(X)[:, 2]
            tdm = td[r.mask]
            ok = sv[r.mask] & np.isfinite(tdm)
            rel = np.abs(zp[ok] - tdm[ok]) / tdm[ok]
            assert np.mean(rel <= 0.01) >= 0.99, (cam.name, s, np.mean(rel <= 0.01))
            assert r.mask[sv].mean() >= 0.95, (cam.name, s, r.mask[sv].mean())
            # the tolerance is not trivially large: radius ≈ 0.75 · projected spacing (range · step · f / z)
            rng_st = np.linalg.norm(X - grotto.station[:3, 3], axis=1)
            expect = 0.75 * cam.fx * rng_st * step / zp
            ratio = np.median(r.radius[r.mask] / expect)
            assert 0.5 < ratio < 2.0, ratio
            # depth map is the shown point's depth
            assert np.allclose(r.depth[r.mask], zp, rtol=1e-4)


def test_grotto_splats_matter_and_mesh_mode(grotto):
    cam = grotto.cameras[1].scaled(2.0)  # ≈ 4.4 px per scan point
    cc = grotto.cast_camera(cam)
    td = cc["depth"]
    sv = _scanned_mask(grotto, cam, cc)
    bare = render_pinhole(grotto.scan, cam, splat=False, fill_holes=False, occlusion=False)
    full = render_pinhole(grotto.scan, cam)
    assert bare.mask[sv].mean() < 0.3 < 0.95 <= full.mask[sv].mean()
    m = render_pinhole(grotto.scan, cam, mesh=grotto.mesh)
    # mesh depth decides visibility: every shown point lies on the visible surface
    have = m.index >= 0
    vv, uu = np.nonzero(have)
    zp = cam.to_camera(grotto.scan.xyz[m.index[have]])[:, 2]
    rel = np.abs(zp - td[have]) / td[have]
    assert np.mean(rel <= 0.01) >= 0.999
    # the mesh fills the surface: at least the point-mode coverage, ≥ 95 % of the mesh silhouette
    sil = np.isfinite(td)
    assert m.mask[sil].mean() >= max(0.95, full.mask[sil].mean())
    assert np.mean(np.abs(m.depth - td)[m.mask] / td[m.mask] < 1e-3) > 0.999  # silhouette rays may differ
    assert np.isfinite(m.image).all() and m.image.min() >= 0 and m.image.max() <= 1


def test_surface_points_on_mesh(grotto):
    cam = grotto.cameras[0]
    r = render_pinhole(grotto.scan, cam)
    cc = grotto.cast_camera(cam)
    sv = _scanned_mask(grotto, cam, cc)
    vv, uu = np.nonzero(r.mask & sv)
    P = r.surface_points(np.stack([uu, vv], axis=1).astype(float))
    err = np.linalg.norm(P - cc["xyz"][vv, uu], axis=1) / cc["depth"][vv, uu]
    assert np.mean(err <= 0.01) >= 0.99


def test_default_panorama_has_the_scans_angular_resolution(grotto, caplog):
    """A pixel per scan step over 360°: the grotto's grid spans 360° (0.4°: 900 columns). A 90° window of
    it (as a PTX holds) gets the same width, not its own column count; a scan seen from far away a small
    image and a warning."""
    import dataclasses

    scan = grotto.scan
    cols = scan.grid_shape[1]
    full = render_panorama(scan, fill_holes=False, occlusion=False)
    assert 0.85 * cols <= full.shape[1] <= 1.15 * cols and full.shape[0] == full.shape[1] // 2
    st = grotto.station
    d = (scan.xyz - st[:3, 3]) @ st[:3, :3]
    win = np.abs(np.degrees(np.arctan2(d[:, 1], d[:, 0]))) < 45
    part = dataclasses.replace(scan.subset(win), grid=None, grid_shape=None)
    r = render_panorama(part, fill_holes=False, occlusion=False)
    assert 0.8 * cols <= r.shape[1] <= 1.2 * cols, (r.shape, full.shape)  # measured 0.86 × (hashed spacing)
    far = np.eye(4)
    far[:3, 3] = st[:3, 3] + np.array([5e4, 0, 0])
    with caplog.at_level(logging.WARNING, logger="photoreg.render"):
        small = render_panorama(scan, station=far, fill_holes=False, occlusion=False)
    assert small.shape[1] <= 8192 and small.stats["coverage"] < 0.01
    assert any("covers only" in m for m in caplog.messages)


def test_panorama_from_station(grotto):
    scan = grotto.scan
    r = render_panorama(scan, width=1024)
    assert r.shape == (512, 1024) and r.camera is None
    vv, uu = np.nonzero(r.mask)
    X = r.points(np.stack([uu, vv], axis=1).astype(float))
    st = grotto.station
    d = (X - st[:3, 3]) @ st[:3, :3]
    rng = np.linalg.norm(d, axis=1)
    assert np.allclose(r.depth[r.mask], rng, rtol=1e-4)
    az = np.arctan2(d[:, 1], d[:, 0])
    el = np.arcsin(d[:, 2] / rng)
    u = (np.pi - az) * 1024 / (2 * np.pi) - 0.5
    v = (np.pi / 2 - el) * 512 / np.pi - 0.5
    du = np.abs((u - uu + 512) % 1024 - 512)
    assert np.mean(np.maximum(du, np.abs(v - vv)) <= r.radius[r.mask] + 0.5 + 1e-3) >= 0.99
    # inside the scanned elevation band the panorama is nearly complete (the niche's mouth is open)
    rows = slice(int(512 * 5 / 180), int(512 * 140 / 180))
    grid_cov = render_grid(scan).coverage
    assert r.mask[rows].mean() >= 0.95 * grid_cov
    sp = r.surface_points(np.stack([uu, vv], axis=1).astype(float))
    assert np.median(np.linalg.norm(sp - X, axis=1)) < 0.02


def test_grid_image_of_synthetic_e57(grotto, tmp_path):
    """E57 with rowIndex/columnIndex (written by photoreg.synthetic, read by photoreg.formats)."""
    import pye57

    from photoreg.formats import load_scan
    from photoreg.synthetic import write_scan_file

    path = tmp_path / "grotto.e57"
    write_scan_file(path, grotto.scan)
    raw = pye57.E57(str(path)).read_scan_raw(0)
    rows, cols = int(raw["rowIndex"].max()) + 1, int(raw["columnIndex"].max()) + 1
    scan = load_scan(path)
    r = render_grid(scan)
    assert r.shape == (rows, cols)
    rr, cc = np.nonzero(r.mask)
    assert np.array_equal(scan.grid[r.index[r.mask]], np.stack([rr, cc], axis=1))
    assert r.mask.sum() == len(np.unique(scan.grid[:, 0] * cols + scan.grid[:, 1]))
    assert np.isfinite(r.image).all() and 0 <= r.image.min() and r.image.max() <= 1


# ----------------------------------------------------------------------------- real files
def _ptx_header_and_points(path):
    lines = path.read_text().splitlines()
    cols, rows = int(lines[0]), int(lines[1])
    pts = np.array([[float(x) for x in ln.split()[:3]] for ln in lines[10:10 + rows * cols]])
    return rows, cols, pts


@pytest.mark.parametrize("name", ["1.2-with-color.ptx", "no-color.ptx", "complex-transform.ptx",
                                  "multiple-and-transform.ptx"])
def test_grid_image_of_real_ptx(shared_data, name):
    from photoreg.formats import load_scans

    path = shared_data / "scans" / "ptx" / name
    rows, cols, pts = _ptx_header_and_points(path)
    scan = load_scans(path)[0]
    r = render_grid(scan, attribute="rgb" if scan.rgb is not None else "intensity")
    assert r.shape == (rows, cols)
    rr, cc = np.nonzero(r.mask)
    assert np.array_equal(scan.grid[r.index[r.mask]], np.stack([rr, cc], axis=1))
    file_valid = ~(pts == 0).all(axis=1)
    assert r.mask.sum() == file_valid.sum()
    if name in ("1.2-with-color.ptx", "no-color.ptx"):  # identity transforms: file coordinates = world
        k = cc * rows + rr  # PTX lists points column after column
        assert np.allclose(scan.xyz[r.index[r.mask]], pts[k])


def test_grid_requires_structured_scan(shared_data):
    from photoreg.formats import load_scan

    scan = load_scan(shared_data / "scans" / "e57" / "reference" / "bunnyDouble.e57")
    with pytest.raises(InputError, match="grid"):
        render_grid(scan)
    r = render_panorama(scan, station=np.zeros(3), width=256, attribute=np.ones(len(scan)), normalize=None)
    assert r.coverage > 0


# ----------------------------------------------------------------------------- KITTI
def _occlusion_edges(depth, tau=0.15, k=4):
    """Near-side pixels of depth discontinuities that are smooth on their own side (not ground steps)."""
    d = np.where(np.isfinite(depth), depth, np.nan)
    H, W = d.shape

    def shift(a, dy, dx):  # out[p] = a[p + (dy, dx)]
        out = np.full_like(a, np.nan)
        out[max(-dy, 0):H + min(-dy, 0), max(-dx, 0):W + min(-dx, 0)] = \
            a[max(dy, 0):H + min(dy, 0), max(dx, 0):W + min(dx, 0)]
        return out

    E = np.zeros(d.shape, bool)
    with np.errstate(invalid="ignore"):
        for dy, dx in ((0, 1), (1, 0), (0, -1), (-1, 0)):
            J = (shift(d, dy, dx) - d) / d
            S = np.abs(shift(d, -k * dy, -k * dx) - d) / d
            E |= np.nan_to_num((J > tau) & (S < J / 3), nan=False)
    return E


def _edge_score(edge_falloff, r):
    """Mean of exp(−distance to the nearest Canny edge / 3 px) over the render's depth edges."""
    E = _occlusion_edges(r.depth)
    return float(edge_falloff[E].mean())


def test_kitti_depth_edges_align_with_photo(shared_data, tmp_path):
    from photoreg.formats.kitti import read_calib, read_velodyne

    root = shared_data / "lidar_camera" / "kitti"
    totals_gt, totals_rot = 0.0, np.zeros(6)
    for frame in ("000000", "000001", "000002"):
        scan = read_velodyne(root / "velodyne" / f"{frame}.bin")
        cam = read_calib(root / "calib" / f"{frame}.txt")
        img = cv2.imread(str(root / "image_2" / f"{frame}.png"))
        assert (cam.width, cam.height) == (img.shape[1], img.shape[0])
        gray = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
        canny = cv2.Canny(cv2.GaussianBlur(gray, (5, 5), 1.2), 50, 150)
        falloff = np.exp(-cv2.distanceTransform((canny == 0).astype(np.uint8), cv2.DIST_L2, 5) / 3.0)
        r = render_pinhole(scan, cam)
        assert r.coverage > 0.4
        gt = _edge_score(falloff, r)
        rot = []
        for ax in range(3):
            for sg in (1, -1):
                rv = np.zeros(3)
                rv[ax] = sg * math.radians(1.0)
                c2 = cam.with_center(rotation_from_rvec(rv) @ cam.R, cam.center)
                rot.append(_edge_score(falloff, render_pinhole(scan, c2)))
        logging.getLogger(__name__).info("KITTI %s edge score: GT %.4f, 1° rotations %s", frame, gt,
                                         np.round(rot, 4))
        if frame != "000001":  # 000001 is taken at speed (unsynchronised sweep): checked in the sum only
            assert gt > max(rot), (frame, gt, rot)
        totals_gt += gt
        totals_rot += rot
        if frame == "000000":
            vis = img.copy()
            vis[r.mask] = (0.55 * vis[r.mask] + 0.45 * cv2.applyColorMap(
                np.clip(255 * (r.depth[r.mask] - 3) / 40, 0, 255).astype(np.uint8), cv2.COLORMAP_TURBO)[:, 0])
            vis[_occlusion_edges(r.depth)] = (0, 0, 255)
            assert cv2.imwrite(str(tmp_path / "kitti_overlay.png"), vis)
    assert totals_gt > totals_rot.max() * 1.03


def test_kitti_readers(shared_data):
    from photoreg.formats.kitti import read_calib, read_calib_matrices, read_velodyne

    root = shared_data / "lidar_camera" / "kitti"
    scan = read_velodyne(root / "velodyne" / "000000.bin")
    raw = np.fromfile(root / "velodyne" / "000000.bin", np.float32).reshape(-1, 4)
    assert len(scan) == len(raw) and np.array_equal(scan.intensity, raw[:, 3])
    assert 60 <= scan.grid_shape[0] <= 70  # 64 lasers (+ split first/last sweep)
    cam = read_calib(root / "calib" / "000000.txt")
    m = read_calib_matrices(root / "calib" / "000000.txt")
    T = np.eye(4)
    T[:3, :3] = m["R0_rect"] @ m["Tr_velo_to_cam"][:, :3]
    T[:3, 3] = m["R0_rect"] @ m["Tr_velo_to_cam"][:, 3]
    X = scan.xyz[scan.xyz[:, 0] > 4][::50]
    p = (m["P2"] @ T @ np.c_[X, np.ones(len(X))].T).T
    assert np.abs(cam.project(X) - p[:, :2] / p[:, 2:]).max() < 1e-4
    # the baseline (4th column of P2) moves camera 2 off camera 0 by ≈ 6 cm
    R0T = np.linalg.inv(T)
    assert 0.04 < np.linalg.norm(cam.center - R0T[:3, 3]) < 0.08


def test_kitti_bad_files(tmp_path):
    from photoreg.formats.kitti import read_calib, read_velodyne

    (tmp_path / "bad.bin").write_bytes(b"\x00" * 10)
    with pytest.raises(InputError, match="multiple of 16"):
        read_velodyne(tmp_path / "bad.bin")
    (tmp_path / "c.txt").write_text("P2: 1 0 0 0 0 1 0 0 0 0 1 0\n")
    with pytest.raises(InputError, match="R0_rect"):
        read_calib(tmp_path / "c.txt", image_size=(100, 100))


def test_kitti_calib_image_size_from_an_unreadable_image_is_a_warning(tmp_path, caplog):
    """read_calib takes the image size from image_2/<frame>.png; an empty or damaged one was skipped silently
    (cv2.imread gave None) and the usual 1242×375 used. It is read through image_size / read_image: a warning
    names the image and what is wrong; a missing one is a warning too."""
    import logging

    from photoreg.formats.kitti import read_calib

    (tmp_path / "calib").mkdir()
    (tmp_path / "image_2").mkdir()
    calib = tmp_path / "calib" / "000007.txt"
    calib.write_text("P2: 700 0 600 0 0 700 180 0 0 0 1 0\nR0_rect: 1 0 0 0 1 0 0 0 1\n"
                     "Tr_velo_to_cam: 0 -1 0 0 0 0 -1 0 1 0 0 0\n")
    img = tmp_path / "image_2" / "000007.png"
    cv2.imwrite(str(img), np.zeros((50, 100, 3), np.uint8))
    assert read_calib(calib).size == (100, 50)
    for damage, why in ((lambda: img.write_bytes(b""), "empty"), (lambda: img.write_bytes(b"not a png"), "decode"),
                        (lambda: img.unlink(), "no ")):
        damage()
        caplog.clear()
        with caplog.at_level(logging.WARNING):
            assert read_calib(calib).size == (1242, 375)
        assert str(img) in caplog.text and why in caplog.text and "1242×375" in caplog.text


# ----------------------------------------------------------------------------- occlusion, precision, colour
def test_sparse_near_plate_hides_far_wall():
    """Poisson-sampled near plate (≈ 7 px between points) over a dense far wall: no bleed-through."""
    scan, n_near = _two_planes()
    cam = _plate_camera()
    X = np.array([[x, y, 3.0] for x in (-0.5, 0.5) for y in (-0.5, 0.5)])
    uv = cam.project(X)
    poly = cv2.convexHull(uv.astype(np.float32)).astype(np.int32)
    inside = np.zeros((cam.height, cam.width), np.uint8)
    cv2.fillConvexPoly(inside, poly, 1)
    inside = cv2.erode(inside, np.ones((9, 9), np.uint8)).astype(bool)

    def bleed(r):
        return float(np.mean(r.mask[inside] & (r.index[inside] >= n_near)))

    full = render_pinhole(scan, cam)
    bare = render_pinhole(scan, cam, splat=False, occlusion=False, fill_holes=False)
    assert bleed(bare) > 0.5  # the test scene does have gaps to see through
    assert bleed(full) < 0.01
    assert full.mask[inside].mean() > 0.99
    # the plate's silhouette is kept: outside it the far wall shows
    outside = ~cv2.dilate(inside.astype(np.uint8), np.ones((41, 41), np.uint8)).astype(bool)
    assert np.mean(full.index[outside & full.mask] >= n_near) > 0.999


def test_georeferenced_offset_keeps_precision():
    scan0, _ = _two_planes(n_far=100_000)
    scan1, _ = _two_planes(n_far=100_000, offset=GEO)
    r0 = render_pinhole(scan0, _plate_camera())
    r1 = render_pinhole(scan1, _plate_camera(offset=GEO))
    both = r0.mask & r1.mask
    assert both.mean() > 0.9 and np.mean(r0.mask == r1.mask) > 0.999
    assert np.mean(r0.index[both] == r1.index[both]) > 0.995
    assert np.allclose(r0.depth[both], r1.depth[both], rtol=1e-5)
    rs = prepare_scan(scan1)
    assert np.abs(rs.local).max() < 10  # float32 work happens in a local frame
    P = r1.points(np.array([[320.0, 240.0]]))
    assert np.allclose(P - GEO, r0.points(np.array([[320.0, 240.0]])), atol=1e-9)


def test_rgb_and_array_attributes():
    scan, n_near = _two_planes(n_far=100_000)
    cam = _plate_camera()
    r = render_pinhole(scan, cam, attribute="rgb", normalize=None)
    assert r.image.shape == (cam.height, cam.width, 3) and r.image_u8.dtype == np.uint8
    assert np.array_equal(r.image_u8[r.mask], scan.rgb[r.index[r.mask]])
    vals = np.arange(len(scan), dtype=np.float64)
    ra = render_pinhole(scan, cam, attribute=vals, normalize="minmax")
    assert np.allclose(ra.image[ra.mask] * (vals.max() - vals.min()), vals[ra.index[ra.mask]], atol=1.0)
    with pytest.raises(InputError, match="attribute"):
        render_pinhole(scan, cam, attribute=np.ones(5))
    with pytest.raises(InputError, match="rgb"):
        render_pinhole(Scan(scan.xyz, scan.intensity), cam, attribute="rgb")


def test_distorted_camera_index_is_exact():
    scan, _ = _two_planes(n_far=200_000)
    cam = _plate_camera().copy(dist=np.array([-0.25, 0.08, 0.001, -0.001, 0.0]))
    r = render_pinhole(scan, cam)
    linf, _ = _linf_to_pixel(r, cam)
    assert np.mean(linf <= r.radius[r.mask] + 0.5 + 1e-3) >= 0.995
    assert r.coverage > 0.9


# ----------------------------------------------------------------------------- normalization
def test_normalize_methods():
    rng = np.random.default_rng(1)
    img = (rng.gamma(2.0, 30.0, (200, 300)) + np.linspace(0, 200, 300)[None, :]).astype(np.float32)
    mask = np.ones(img.shape, bool)
    mask[:20] = False
    img[5, 5] = np.nan
    p = normalize_intensity(img, "percentile", mask)
    lo, hi = np.percentile(img[mask], [1, 99])
    assert p.dtype == np.float32 and np.isfinite(p).all() and (p[~mask] == 0).all()
    assert abs(np.mean(p[mask] <= 0) - 0.01) < 0.003 and abs(np.mean(p[mask] >= 1) - 0.01) < 0.003
    assert np.allclose(p[mask & (img > lo) & (img < hi)], ((img - lo) / (hi - lo))[mask & (img > lo) & (img < hi)],
                       atol=1e-4)
    r = normalize_intensity(img, "rank", mask)
    hist = np.histogram(r[mask], bins=10, range=(0, 1))[0] / mask.sum()
    assert np.abs(hist - 0.1).max() < 0.01  # equalized
    c = normalize_intensity(img, "clahe", mask)
    assert np.isfinite(c).all() and c.min() >= 0 and c.max() <= 1 and (c[~mask] == 0).all()

    def local_contrast(a):
        return float(np.mean([a[y:y + 20, x:x + 20].std() for y in range(20, 200, 20) for x in range(0, 300, 20)]))

    assert local_contrast(c) > 1.2 * local_contrast(p)
    with pytest.raises(InputError, match="normalization"):
        normalize_intensity(img, "histeq")
    assert (normalize_intensity(np.full(10, 3.0), "percentile") == 0.5).all()


# ----------------------------------------------------------------------------- bad input
def test_bad_input(caplog):
    cam = _plate_camera()
    with pytest.raises(InputError, match="no points"):
        render_pinhole(Scan(np.zeros((0, 3)), np.zeros(0)), cam)
    with pytest.raises(InputError, match="finite"):
        render_pinhole(Scan(np.full((10, 3), np.nan), np.zeros(10)), cam)
    scan, _ = _two_planes(n_far=50_000)
    xyz = scan.xyz.copy()
    xyz[::7] = np.nan
    nan_scan = Scan(xyz, scan.intensity)
    r = render_pinhole(nan_scan, cam)
    assert r.coverage > 0.9 and np.isfinite(nan_scan.xyz[r.index[r.mask]]).all()
    away = Camera.look_at(np.zeros(3), np.array([0.0, 0.0, -5.0]), up=(0, -1, 0), width=64, height=48, f=50)
    with caplog.at_level(logging.WARNING, logger="photoreg.render"):
        e = render_pinhole(scan, away)
    assert not e.mask.any() and (e.index == -1).all() and np.isnan(e.depth).all() and (e.image == 0).all()
    assert any("sees none" in m for m in caplog.messages)
    with pytest.raises(InputError, match="camera"):
        render_pinhole(scan, cam.copy(t=np.array([np.nan, 0, 0])))
    with pytest.raises(InputError, match="Camera"):
        render_pinhole(scan, "cam.json")
    with pytest.raises(InputError, match="station"):
        render_panorama(scan)
    assert np.isnan(e.points(np.array([[1.0, 1.0], [-5.0, 3.0]]))).all()


# ----------------------------------------------------------------------------- spacing, CLI
def test_spacing_estimates():
    from photoreg.render import RenderScan

    # regular 1 cm lattice on a tilted plane, unstructured: voxel-hash spacing
    g = np.stack(np.meshgrid(np.arange(400), np.arange(300)), -1).reshape(-1, 2) * 0.01
    R = rotation_from_rvec([0.3, -0.5, 0.2])
    xyz = np.c_[g, np.zeros(len(g))] @ R.T + [1, 2, 3]
    s = RenderScan(Scan(xyz, np.zeros(len(xyz)))).spacing
    assert abs(np.median(s) / 0.01 - 1) < 0.25
    # structured: grid neighbours, anisotropic 1 cm × 3 cm
    rows, cols = np.divmod(np.arange(len(g)), 400)
    xyz2 = np.c_[cols * 0.01, rows * 0.03, np.zeros(len(g))]
    rs = RenderScan(Scan(xyz2, np.zeros(len(g)), grid=np.stack([rows, cols], 1)))
    assert abs(np.median(rs.spacing) / math.sqrt(0.01 * 0.03) - 1) < 0.02
    eh, ev, ok = rs.basis
    assert ok.mean() > 0.99 and np.allclose(np.median(np.abs(eh[ok]), axis=0), [0.01, 0, 0], atol=1e-6)


def test_geometry_only_scan_renders_depth_index_and_mask(caplog):
    """A scan with neither intensity nor colour (e.g. the E57 bunny): a uniform image and a warning, but the
    depth, index map and mask as for any scan (it used to be an error)."""
    scan, _ = _two_planes(n_far=50_000)
    bare = Scan(scan.xyz)
    cam = _plate_camera(w=320, h=240, f=350)
    with caplog.at_level("WARNING", logger="photoreg.render"):
        r = render_pinhole(bare, cam)
    ref = render_pinhole(scan, cam)
    assert "no intensity and no colour" in caplog.text
    assert r.coverage > 0.9 and np.array_equal(r.index, ref.index) and np.array_equal(r.mask, ref.mask)
    assert np.nanmax(np.abs(r.depth - ref.depth)) == 0.0


def test_cli_render(tmp_path):
    from photoreg.cli import main

    scan, _ = _two_planes(n_far=50_000)
    from photoreg.synthetic import write_scan_file

    write_scan_file(tmp_path / "s.ply", scan)
    cam = _plate_camera(w=320, h=240, f=350)
    (tmp_path / "gt.json").write_text(json.dumps({"cameras": [cam.to_dict(), cam.copy(name="b").to_dict()]}))
    rc = main(["-q", "render", str(tmp_path / "s.ply"), "--camera", str(tmp_path / "gt.json"), "--name", "plate",
               "--out", str(tmp_path / "out")])
    assert rc == 0
    img = cv2.imread(str(tmp_path / "out" / "plate.png"), cv2.IMREAD_UNCHANGED)
    depth = cv2.imread(str(tmp_path / "out" / "plate_depth.tiff"), cv2.IMREAD_UNCHANGED)
    idx = np.load(tmp_path / "out" / "plate_index.npy")
    meta = json.loads((tmp_path / "out" / "plate.json").read_text())
    assert img.shape == (240, 320) and depth.dtype == np.float32 and idx.shape == (240, 320)
    assert meta["coverage"] > 0.9 and np.nanmin(depth) > 2.9 and np.nanmax(depth) < 6.2
    assert not list((tmp_path / "out").glob(".*tmp*"))
    assert main(["-q", "render", str(tmp_path / "s.ply"), "--camera", str(tmp_path / "gt.json"),
                 "--out", str(tmp_path / "o2")]) == 2
    assert main(["-q", "render", str(tmp_path / "s.ply"), "--grid", "--out", str(tmp_path / "o3")]) == 2
    # a photo that does not exist: an input error before anything is rendered or written
    assert main(["-q", "render", str(tmp_path / "s.ply"), "--camera", str(tmp_path / "gt.json"), "--name", "plate",
                 "--photo", str(tmp_path / "nope.png"), "--out", str(tmp_path / "o4")]) == 2
    assert not (tmp_path / "o4").exists()
    # pick: the scan point a render pixel shows, in the scan's own coordinates (for manual control points)
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-m", "photoreg", "pick", str(tmp_path / "out" / "plate.json"), "100,80",
                        "200.4,150.6"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    rows = [ln.split(",") for ln in r.stdout.strip().splitlines()]
    assert rows[0] == ["u", "v", "X", "Y", "Z", "point"] and len(rows) == 3
    from photoreg.formats import load_scan

    xyz = load_scan(tmp_path / "s.ply").xyz
    for (u, v), row in zip([(100, 80), (200, 151)], rows[1:]):
        j = int(row[5])
        assert j == idx[v, u] and np.allclose([float(x) for x in row[2:5]], xyz[j], atol=1e-6)
        assert np.linalg.norm(cam.project(xyz[j:j + 1])[0] - [u, v]) < 3.0  # it shows that pixel
    r = subprocess.run([sys.executable, "-m", "photoreg", "pick", str(tmp_path / "out" / "plate.json"), "400,10"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "outside the 320×240 render" in r.stderr


def test_cli_render_takes_every_camera_format_texture_reads(tmp_path):
    """``render --camera`` reads the camera files and folders ``texture --cameras`` reads (a COLMAP folder, a
    Metashape XML, register's cameras/ folder), ``--name`` picking one: it said 'camera file not found' for the
    folder and 'cannot parse camera JSON' for the XML. The render is the JSON camera's."""
    from photoreg.cli import main
    from photoreg.formats.cameras import write_cameras
    from photoreg.synthetic import write_scan_file

    scan, _ = _two_planes(n_far=20_000)
    write_scan_file(tmp_path / "s.ply", scan)
    cam = _plate_camera(w=160, h=120, f=175)
    cams, names = [cam, cam.copy(name="b", t=cam.t + [0.3, 0.0, 0.0])], ["plate.jpg", "b.jpg"]
    (tmp_path / "cam.json").write_text(json.dumps(cam.to_dict()))
    for fmt in ("colmap", "metashape", "opencv"):
        write_cameras(tmp_path / "cameras" / fmt, cams, fmt, image_names=names)
    base = ["-q", "render", str(tmp_path / "s.ply"), "--stem", "r", "--out"]
    assert main([*base, str(tmp_path / "json"), "--camera", str(tmp_path / "cam.json")]) == 0
    ref = np.load(tmp_path / "json" / "r_index.npy")
    for what, name in (("cameras/colmap", "plate"), ("cameras/metashape/cameras.xml", "plate.jpg"),
                       ("cameras", "plate.jpg")):
        out = tmp_path / what.replace("/", "_")
        assert main([*base, str(out), "--camera", str(tmp_path / what), "--name", name]) == 0, what
        got = Camera.from_dict(json.loads((out / "r.json").read_text())["camera"])
        assert max(got.pose_error(cam)) < 1e-6 and abs(got.fx - cam.fx) < 1e-6, what
        assert np.mean(np.load(out / "r_index.npy") == ref) > 0.999, what


def test_cli_render_says_every_file_it_wrote(tmp_path, caplog):
    """The 'wrote …' line listed {.png,_depth.tiff,_index.npy,_mask.png,.json} also when --photo added
    _overlay.png: it lists the files of the set as written, each of which exists."""
    from photoreg.cli import main
    from photoreg.synthetic import write_scan_file

    scan, _ = _two_planes(n_far=5_000)
    write_scan_file(tmp_path / "s.ply", scan)
    cam = _plate_camera(w=64, h=48, f=70)
    (tmp_path / "cam.json").write_text(json.dumps(cam.to_dict()))
    cv2.imwrite(str(tmp_path / "photo.png"), np.full((48, 64, 3), 90, np.uint8))
    for extra in ([], ["--photo", str(tmp_path / "photo.png")]):
        out = tmp_path / f"out{len(extra)}"
        caplog.clear()
        with caplog.at_level(logging.INFO, logger="photoreg"):
            assert main(["render", str(tmp_path / "s.ply"), "--camera", str(tmp_path / "cam.json"),
                         "--out", str(out), *extra]) == 0
        line = next(m for m in caplog.messages if m.startswith("wrote "))
        said = line[line.index("{") + 1:line.index("}")].split(",")
        assert sorted("plate" + x for x in said) == sorted(p.name for p in out.iterdir()), line
        assert ("_overlay.png" in said) == bool(extra), line


def test_cli_render_and_pick_take_a_folder_of_scan_files(tmp_path, capsys):
    """render SCAN and pick take a folder of scan files (one per station) with no option of their own: the render
    shows both files' points and pick gives back a point of the second file in its georeferenced float64
    coordinates. render said 'not a file (a scan file is expected)'."""
    from photoreg.cli import main
    from photoreg.formats import load_scan
    from photoreg.synthetic import write_scan_file

    scan, n_near = _two_planes(n_far=50_000, offset=GEO)
    write_scan_file(tmp_path / "site" / "a_far.ply", scan.subset(np.arange(n_near, len(scan))))
    write_scan_file(tmp_path / "site" / "b_near.ply", scan.subset(np.arange(n_near)))
    cam = _plate_camera(offset=GEO, w=320, h=240, f=350)
    (tmp_path / "cam.json").write_text(json.dumps(cam.to_dict()))
    assert main(["-q", "render", str(tmp_path / "site"), "--camera", str(tmp_path / "cam.json"),
                 "--out", str(tmp_path / "out")]) == 0
    idx = np.load(tmp_path / "out" / "plate_index.npy")
    merged = load_scan(tmp_path / "site")
    assert len(merged) == len(scan)
    u, v = 160, 120  # the near plate, in front: a point of the second file (b_near.ply)
    j = int(idx[v, u])
    assert j >= len(scan) - n_near
    capsys.readouterr()
    assert main(["-q", "pick", str(tmp_path / "out" / "plate.json"), f"{u},{v}"]) == 0
    row = capsys.readouterr().out.strip().splitlines()[1].split(",")
    assert int(row[5]) == j and np.abs(np.array([float(x) for x in row[2:5]]) - merged.xyz[j]).max() < 1e-6
    assert abs(float(row[2]) - GEO[0]) < 1 and abs(float(row[4]) - (GEO[2] + 3.0)) < 1e-6


def test_cli_render_write_failure_names_the_file_and_the_os_reason(tmp_path, capsys):
    """cv2.imwrite only returns False: the error was 'cannot write image' without a reason (and a failing
    clean-up of the temporary name was an OSError traceback)."""
    from photoreg.cli import main
    from photoreg.synthetic import write_scan_file

    scan, _ = _two_planes(n_far=5_000)
    write_scan_file(tmp_path / "s.ply", scan)
    (tmp_path / "cam.json").write_text(json.dumps(_plate_camera(w=64, h=48, f=70).to_dict()))
    out = tmp_path / "out"
    stem = "x" * 300  # too long a file name for the file system: an OS error even as root
    assert main(["-q", "render", str(tmp_path / "s.ply"), "--camera", str(tmp_path / "cam.json"), "--stem", stem,
                 "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert f"{stem}.png: cannot write file: File name too long" in err and "Traceback" not in err, err
    assert not list(out.iterdir())


def test_cli_render_stem_is_the_camera_names_stem(tmp_path):
    """A camera named after its photo ('views/photo.png') gave photo.png.png, photo.png_depth.tiff, ... (and
    wrote into a views/ sub-folder)."""
    from photoreg.cli import main
    from photoreg.synthetic import write_scan_file

    scan, _ = _two_planes(n_far=5_000)
    write_scan_file(tmp_path / "s.ply", scan)
    (tmp_path / "cam.json").write_text(json.dumps(_plate_camera(w=64, h=48, f=70).copy(name="views/photo.png")
                                                  .to_dict()))
    out = tmp_path / "out"
    assert main(["-q", "render", str(tmp_path / "s.ply"), "--camera", str(tmp_path / "cam.json"),
                 "--out", str(out)]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["photo.json", "photo.png", "photo_depth.tiff",
                                                    "photo_index.npy", "photo_mask.png"]
    # a --stem with folders would write outside --out ('../../x' did): refused before any work
    with pytest.raises(SystemExit) as e:
        main(["-q", "render", str(tmp_path / "s.ply"), "--camera", str(tmp_path / "cam.json"),
              "--out", str(tmp_path / "out2"), "--stem", "../x"])
    assert e.value.code == 2
    assert not (tmp_path / "out2").exists() and not (tmp_path / "x.png").exists()
    # a folder in the way of one file: none of the set is written (they were, file by file, up to it)
    (tmp_path / "out3" / "photo_index.npy").mkdir(parents=True)
    assert main(["-q", "render", str(tmp_path / "s.ply"), "--camera", str(tmp_path / "cam.json"),
                 "--out", str(tmp_path / "out3")]) == 2
    assert sorted(p.name for p in (tmp_path / "out3").iterdir()) == ["photo_index.npy"]


def test_cli_pick_refuses_a_damaged_index_map_and_non_finite_points(tmp_path, capsys):
    """A corrupt STEM_index.npy was a numpy ValueError traceback (pickled data); a scan whose picked point is
    NaN printed 'u,v,nan,...' as a control point with exit 0 (the scan readers now drop NaN points, so such a
    scan no longer matches the render's index map, which pick says)."""
    from photoreg.cli import main
    from photoreg.formats import load_scan
    from photoreg.synthetic import write_scan_file

    scan, _ = _two_planes(n_far=5_000)
    write_scan_file(tmp_path / "s.ply", scan)
    (tmp_path / "cam.json").write_text(json.dumps(_plate_camera(w=64, h=48, f=70).copy(name="v").to_dict()))
    assert main(["-q", "render", str(tmp_path / "s.ply"), "--camera", str(tmp_path / "cam.json"),
                 "--out", str(tmp_path / "r")]) == 0
    index = np.load(tmp_path / "r" / "v_index.npy")
    j = int(index[24, 32])
    assert j >= 0
    nan = load_scan(tmp_path / "s.ply")
    nan.xyz[j, 0] = np.nan
    write_scan_file(tmp_path / "nan.ply", nan)
    capsys.readouterr()
    out_csv = tmp_path / "cp.csv"
    assert main(["-q", "pick", str(tmp_path / "r" / "v.json"), "32,24", "--scan", str(tmp_path / "nan.ply"),
                 "--out", str(out_csv)]) == 2
    err = capsys.readouterr().err
    # the reader drops (and counts) the NaN point, so the scan is one point short of the render's
    assert "nan.ply: [scan]" in err and "not the scan this render was made from" in err, err
    assert not out_csv.exists()
    np.save(tmp_path / "r" / "v_index.npy", np.array([{"a": 1}], dtype=object), allow_pickle=True)
    assert main(["-q", "pick", str(tmp_path / "r" / "v.json"), "32,24"]) == 2
    err = capsys.readouterr().err
    assert "v_index.npy: cannot read the render's index map" in err and "Traceback" not in err, err
    np.save(tmp_path / "r" / "v_index.npy", np.zeros(5))
    assert main(["-q", "pick", str(tmp_path / "r" / "v.json"), "32,24"]) == 2
    assert "v_index.npy: the index map is a float64 array of shape (5,)" in capsys.readouterr().err


def test_compiled_zbuffer_matches_brute_force_and_is_thread_safe(grotto):
    """The compiled kernels: each pixel keeps min (z_eff, row) over the footprint samples that cover
    it (checked against a brute-force loop in numpy), and renders from several threads at once
    (the pipeline's thread pools) equal the serial render."""
    from concurrent.futures import ThreadPoolExecutor

    from photoreg import render as R

    rng = np.random.default_rng(3)
    w, h, n = 64, 48, 1500
    u = rng.uniform(-0.5, w - 0.51, n).astype(np.float32)
    v = rng.uniform(-0.5, h - 0.51, n).astype(np.float32)
    z = rng.uniform(1.0, 1.2, n).astype(np.float32)
    r = rng.choice([0.5, 1.2, 2.6, 4.0], n).astype(np.float32)
    rows, ns = R._zbuffer(u, v, z, r, w, h, 0.01)
    best = np.full(w * h, np.inf)
    ref = np.full(w * h, n)
    count = 0
    for i in range(n):
        cx, cy = min(int(u[i] + 0.5), w - 1), min(int(v[i] + 0.5), h - 1)
        reach = int(math.ceil(r[i])) if r[i] >= 1 else 0
        for dy in range(-reach, reach + 1):
            for dx in range(-reach, reach + 1):
                d2 = dx * dx + dy * dy
                x, y = cx + dx, cy + dy
                if d2 > r[i] ** 2 and d2 > 0 or not (0 <= x < w and 0 <= y < h):
                    continue
                ze = z[i] * (np.float32(1) + np.float32(0.01) / (r[i] + np.float32(0.5)) ** 2 * np.float32(d2))
                count += 1
                p = y * w + x
                if (ze, i) < (best[p], ref[p]):
                    best[p], ref[p] = ze, i
    assert ns == count
    assert np.array_equal(rows, ref)

    scene = grotto
    cams = [c.scaled(s) for c in scene.cameras for s in (1.0, 1.5)]
    serial = [render_pinhole(scene.scan, c).index for c in cams]
    with ThreadPoolExecutor(4) as pool:
        parallel = list(pool.map(lambda c: render_pinhole(scene.scan, c).index, cams))
    assert all(np.array_equal(a, b) for a, b in zip(serial, parallel))


def test_shown_points_are_unbiased_at_4_px_per_point(grotto):
    """At ≈4.4 px per scan point each pixel shows the front point nearest to its centre: the offset
    from pixel centre to the shown point's projection averages out in every image quadrant (a
    nearest-depth z-buffer alone shifts the texture towards the near side of slanted surfaces by
    up to 0.6 px, in opposite directions on the left and right of a view)."""
    for cam0 in grotto.cameras:
        cam = cam0.scaled(2.0)
        r = render_pinhole(grotto.scan, cam)
        vv, uu = np.nonzero(r.mask)
        d = cam.project(r.points(np.stack([uu, vv], axis=1).astype(float))) - np.stack([uu, vv], axis=1)
        for qx in (0, 1):
            for qy in (0, 1):
                q = ((uu >= cam.width / 2) == qx) & ((vv >= cam.height / 2) == qy)
                if q.sum() < 2000:
                    continue
                m = d[q].mean(axis=0)
                assert np.abs(m).max() < 0.1, (cam.name, qx, qy, m)


def test_render_and_pick_refuse_bad_numbers_before_any_work(tmp_path, capsys):
    """A 10⁷×10⁷ camera or a 10⁷-wide panorama were numpy memory-error tracebacks; ``--scale nan`` and
    ``pick --radius -3`` were accepted. Refused, naming the file / flag, nothing written."""
    from photoreg.cli import main
    from photoreg.render import MAX_RENDER_PIXELS, check_render_size

    cam = _plate_camera(w=320, h=240, f=350).to_dict()
    cam.update(width=10_000_000, height=10_000_000)
    (tmp_path / "huge.json").write_text(json.dumps(cam))
    out = tmp_path / "out"
    scan = tmp_path / "absent.ply"  # the small inputs are checked first: the scan is never read
    assert main(["render", str(scan), "--camera", str(tmp_path / "huge.json"), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "huge.json: [width/height] a 10000000×10000000 render" in err and "at most 250" in err, err
    assert main(["render", str(scan), "--panorama", "--width", "10000000", "--out", str(out)]) == 2
    assert "[--width/--height] a 10000000×5000000 render" in capsys.readouterr().err
    for argv in (["render", str(scan), "--camera", str(tmp_path / "huge.json"), "--scale", "nan", "--out", str(out)],
                 ["pick", str(tmp_path / "r.json"), "10,10", "--radius", "-3"]):
        with pytest.raises(SystemExit) as e:
            main(argv)
        assert e.value.code == 2
        err = capsys.readouterr().err
        assert "must be a number > 0, got 'nan'" in err or "argument --radius: must be a number ≥ 0" in err, err
    assert not out.exists()
    with pytest.raises(InputError, match="megapixels"):
        check_render_size(MAX_RENDER_PIXELS + 1, 1)
    check_render_size(20000, 10000)


def test_mesh_rays_of_a_distorted_camera_match_the_exact_inversion():
    """Mesh renders cast one ray per pixel; the per-pixel inversion of the distortion took 1–6 s at
    1600 × 1200 (half of a register control round). The grid is now solved on every 4th pixel and
    interpolated, exactly where interpolation would be off (near the end of the monotone branch,
    where k1 = −0.6 leaves the corners without an inverse): within 0.02 px of the exact inversion."""
    from photoreg.render import _undistorted_grid

    for dist in [(0.1, 0.02, 0, 0, 0), (-0.3, 0.1, 0.001, -0.002, 0.0), (-0.6, 0, 0, 0, 0)]:
        cam = Camera(400, 300, 320.0, 321.0, 201.3, 148.9, list(dist), np.eye(3), np.zeros(3), "c")
        g = _undistorted_grid(cam)
        uu, vv = np.meshgrid(np.arange(400.0), np.arange(300.0))
        ex = cam.pixels_to_normalized(np.stack([uu.ravel(), vv.ravel()], 1)).reshape(300, 400, 2)
        fin = np.isfinite(ex).all(2)
        assert np.array_equal(fin, np.isfinite(g).all(2)), dist
        assert (np.abs(g - ex)[fin] * 321.0).max() < 0.02, dist
        if dist[0] == -0.6:
            assert 0 < (~fin).sum() < fin.sum()  # the case has pixels without an inverse

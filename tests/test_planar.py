"""The near-planar wall path (photoreg.planar, ``photoreg wall``).

Synthetic ground truth: :func:`photoreg.synthetic.make_wall` (8 × 3.6 m painted wall, a 2 cm bulge,
six photos with lens distortion, exposure and white-balance differences, a scan whose NIR intensity
differs from the photos' colours). Truth of a mosaic position: the wall point projected with the
ground-truth camera of the photo the mosaic shows there (``mosaic_labels.png``), then through that
photo's mosaic homography (``mosaic_homographies.json``).

Real data: ``../shared/data/planar/homogr`` (Lebeda, Matas, Chum, "Fixing the locally optimized
RANSAC", BMVC 2012; via danini/magsac; research use): planar image pairs with hand-annotated
correspondences and a ground-truth homography.
"""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from photoreg.camera import Camera
from photoreg.errors import InputError
from photoreg.planar.mosaic import Mosaic, MosaicConfig, apply_homography, build_mosaic
from photoreg.planar.wall import (
    ControlPoints,
    ManualPoint,
    WallFrame,
    WallMap,
    _loo_predictions,
    check_points,
    fit_wall_plane,
    merge_control_points,
    read_control_points,
    render_ortho,
    resolve_control_points,
    texture_wall,
    validate_control_points,
)
from photoreg.scan import Scan


# ============================================================================ synthetic wall, end to end
@pytest.fixture(scope="module")
def wall_run(tmp_path_factory):
    """make_wall → project folder → ``photoreg wall PROJECT`` → outputs (read back as the user would)."""
    from photoreg.cli import main
    from photoreg.synthetic import make_wall

    scene = make_wall(0, n_photos=6, scale=0.5, scan_step_deg=0.025, bulge=0.02)
    proj = tmp_path_factory.mktemp("wall")
    scene.save(proj)
    c = scene.cameras[0]
    (proj / "intrinsics.json").write_text(json.dumps({k: v for k, v in c.to_dict().items() if k not in ("R", "t")}))
    out = proj / "out"
    assert main(["wall", str(proj), "--out", str(out)]) == 0
    rep = json.loads((out / "report.json").read_text())
    hom = json.loads((out / "mosaic_homographies.json").read_text())
    labels = cv2.imread(str(out / "mosaic_labels.png"), cv2.IMREAD_UNCHANGED).astype(np.int64) - 1
    verts = np.loadtxt(out / "vertices.csv", delimiter=",", skiprows=1)
    return {"scene": scene, "proj": proj, "out": out, "report": rep, "hom": hom, "labels": labels, "verts": verts}


def _truth(run, X):
    """True mosaic pixels (N, 2) of world points (NaN where no photo the mosaic shows there sees them)."""
    scene, hom, labels = run["scene"], run["hom"], run["labels"]
    out = np.full((len(X), 2), np.nan)
    for i, (cam, rec) in enumerate(zip(scene.cameras, hom["photos"])):
        cu = Camera.from_dict(rec["undistorted_camera"])
        uv = cam.project(X)
        Xc = X @ cam.R.T + cam.t
        und = np.stack([cu.fx * Xc[:, 0] / Xc[:, 2] + cu.cx, cu.fy * Xc[:, 1] / Xc[:, 2] + cu.cy], 1)
        m = apply_homography(np.array(rec["H"]), und)
        ok = cam.in_image(np.nan_to_num(uv, nan=-9.0)) & np.isfinite(m).all(1)
        q = np.round(m[ok]).astype(int)
        inb = (q[:, 0] >= 0) & (q[:, 1] >= 0) & (q[:, 0] < labels.shape[1]) & (q[:, 1] < labels.shape[0])
        idx = np.flatnonzero(ok)[inb]
        sel = labels[q[inb, 1], q[inb, 0]] == i
        out[idx[sel]] = m[idx[sel]]
    return out


def test_wall_outputs_written(wall_run):
    out = wall_run["out"]
    names = {p.name for p in out.iterdir()}
    for f in ("mosaic.png", "mosaic_labels.png", "mosaic_homographies.json", "ortho.png", "control_points.csv",
              "control_points.png", "vertices.csv", "wall.obj", "wall.mtl", "wall.glb", "report.json"):
        assert f in names
    assert not [n for n in names if n.startswith(".tmp")]
    from photoreg.mesh import read_mesh

    m = read_mesh(out / "wall.obj")
    assert m.n_faces == wall_run["scene"].mesh.n_faces and m.textures
    assert wall_run["report"]["mosaic"]["photos"] == 6 and wall_run["report"]["mosaic"]["undistorted"]


def test_mosaic_seam_error_below_one_pixel(wall_run):
    """Seams: the NCC-measured displacement between the two photos meeting there, and the true one."""
    import open3d as o3d

    rep = wall_run["report"]["mosaic"]
    meas = rep["seams"]["all"]
    assert meas["measured"] >= 150
    assert meas["median"] < 0.5 and meas["p90"] < 1.0, meas
    assert 3 <= rep["bands"] <= 7  # from the overlap size (half-widths of ~40–100 px)
    # truth along the seams: the wall point photo i shows there, seen by photo j through its homography
    scene, hom, labels = wall_run["scene"], wall_run["hom"], wall_run["labels"]
    rc = scene.mesh.raycasting_scene()
    errs = []
    for axis in (0, 1):
        a, b = (labels[:, :-1], labels[:, 1:]) if axis == 0 else (labels[:-1], labels[1:])
        ys, xs = np.nonzero((a != b) & (a >= 0) & (b >= 0))
        for y, x in list(zip(ys, xs))[::12]:
            i, j = int(a[y, x]), int(b[y, x])
            m = np.array([[x + 0.5 * (axis == 0), y + 0.5 * (axis == 1)]])
            ci, cu = scene.cameras[i], Camera.from_dict(hom["photos"][i]["undistorted_camera"])
            und = apply_homography(np.linalg.inv(hom["photos"][i]["H"]), m)[0]
            d = np.array([(und[0] - cu.cx) / cu.fx, (und[1] - cu.cy) / cu.fy, 1.0]) @ ci.R
            t = rc.cast_rays(o3d.core.Tensor(np.hstack([ci.center, d])[None].astype(np.float32)))["t_hit"].numpy()[0]
            X = ci.center + t * d
            cj, cuj = scene.cameras[j], Camera.from_dict(hom["photos"][j]["undistorted_camera"])
            Xc = cj.R @ X + cj.t
            mj = apply_homography(np.array(hom["photos"][j]["H"]), [[cuj.fx * Xc[0] / Xc[2] + cuj.cx,
                                                                     cuj.fy * Xc[1] / Xc[2] + cuj.cy]])
            errs.append(float(np.linalg.norm(mj[0] - m[0])))
    errs = np.array(errs)
    assert len(errs) > 100
    assert np.median(errs) < 0.5 and np.percentile(errs, 90) < 1.0, (np.median(errs), np.percentile(errs, 90))


def test_check_points_below_one_pixel_and_one_mm(wall_run):
    """Held-out automatic control points: their error as measured (report) and against the truth."""
    chk = wall_run["report"]["check_points"]
    assert chk["n_inside"] >= 50
    assert chk["error_px"]["median"] < 1.0 and chk["error_mm"]["median"] < 1.0, chk["error_px"]
    rows = [r for r in _read_csv(wall_run["out"] / "control_points.csv")]
    used = [r for r in rows if r["status"] == "used"]
    check = [r for r in rows if r["status"] == "check"]
    wm = WallMap([[float(r["s"]), float(r["t"])] for r in used], [[float(r["u"]), float(r["v"])] for r in used])
    pred, outside, sparse = wm.map([[float(r["s"]), float(r["t"])] for r in check], return_sparse=True)
    truth = _truth(wall_run, np.array([[float(r[k]) for k in "xyz"] for r in check]))
    e = np.linalg.norm(pred - truth, axis=1)[~outside & ~sparse]
    e = e[np.isfinite(e)]
    gsd_mm = chk["error_mm"]["median"] / chk["error_px"]["median"]  # mm per mosaic px on the wall
    assert 2.5 < gsd_mm < 5.0
    assert np.median(e) < 0.3 and np.median(e) * gsd_mm < 1.0 and np.percentile(e, 90) < 1.0, np.percentile(e, [50, 90])


def _read_csv(path):
    import csv

    with open(path) as f:
        return list(csv.DictReader(f))


def test_vertex_uvs_within_one_pixel_of_truth(wall_run):
    """Every vertex inside the control points' hull (and not in a sparse triangle) within 1 px of the truth."""
    v = wall_run["verts"]
    px, outside, sparse = v[:, 1:3], v[:, 3] > 0, v[:, 4] > 0
    truth = _truth(wall_run, wall_run["scene"].mesh.vertices)
    e = np.linalg.norm(px - truth, axis=1)
    good = ~outside & ~sparse & np.isfinite(e)
    assert good.sum() > 0.35 * len(v)
    assert e[good].max() < 1.0 and np.median(e[good]) < 0.25, (e[good].max(), np.median(e[good]))
    # flags are honest: the flagged vertices are the ones that may be off
    assert np.nanmedian(e[sparse]) > np.median(e[good])
    rep = wall_run["report"]["vertices"]
    assert rep["outside_hull"] == int(outside.sum()) and rep["in_sparse_triangles"] == int(sparse.sum())


def test_textured_wall_renders_like_the_photo(wall_run):
    """The textured wall seen from a ground-truth camera matches that photo (after a colour fit)."""
    from photoreg.mesh import read_mesh
    from photoreg.texture import render_textured

    scene = wall_run["scene"]
    m = read_mesh(wall_run["out"] / "wall.obj")
    cam = scene.cameras[2]
    img, mask = render_textured(m, cam)[:2]
    photo = cv2.cvtColor(scene.photos[2], cv2.COLOR_BGR2RGB).astype(np.float32)
    g_r = cv2.GaussianBlur(cv2.cvtColor(img.astype(np.float32), cv2.COLOR_RGB2GRAY), (0, 0), 1.0)
    g_p = cv2.GaussianBlur(cv2.cvtColor(photo, cv2.COLOR_RGB2GRAY), (0, 0), 1.0)
    sel = mask & (cv2.erode(mask.astype(np.uint8), np.ones((9, 9), np.uint8)) > 0)
    a, b = g_r[sel] - g_r[sel].mean(), g_p[sel] - g_p[sel].mean()
    ncc = float((a * b).sum() / np.sqrt((a * a).sum() * (b * b).sum()))
    assert sel.mean() > 0.5 and ncc > 0.9, ncc


def test_manual_points_fill_sparse_areas_via_cli(wall_run, tmp_path):
    """An operator adds control points where the automatic ones are sparse (simulated clicks: the truth
    + 0.3 px noise); ``photoreg wall --mosaic`` reuses the mosaic; the sparse vertices shrink and the
    UVs there improve; the manual points are kept (incremental insertion)."""
    from photoreg.cli import main

    v = wall_run["verts"]
    sparse = v[:, 4] > 0
    X = wall_run["scene"].mesh.vertices
    truth = _truth(wall_run, X)
    cand = np.flatnonzero(sparse & np.isfinite(truth).all(1))
    assert len(cand) >= 20
    rng = np.random.default_rng(1)
    pick = cand[rng.choice(len(cand), min(60, len(cand)), replace=False)]
    uv = truth[pick] + rng.normal(0, 0.3, (len(pick), 2))
    lines = ["name,vertex,u,v"] + [f"m{k},{i},{u:.3f},{w:.3f}" for k, (i, (u, w)) in enumerate(zip(pick, uv))]
    cp = tmp_path / "manual.csv"
    cp.write_text("\n".join(lines) + "\n")
    out2 = tmp_path / "out2"
    assert main(["wall", str(wall_run["proj"]), "--mosaic", str(wall_run["out"]), "--control-points", str(cp),
                 "--out", str(out2), "--no-loo", "--no-glb"]) == 0
    rep = json.loads((out2 / "report.json").read_text())
    assert rep["control_points"]["manual"] == len(pick)
    # automatic points next to a manual one are "superseded", not reported as outliers ("rejected")
    import csv

    rows = list(csv.DictReader((out2 / "control_points.csv").read_text().splitlines()))
    sup = [r for r in rows if r["status"] == "superseded"]
    assert len(sup) == rep["control_points"]["superseded"] == len(rep["merge"]["superseded"]) > 0
    assert all(r["source"] == "auto" for r in sup)
    v2 = np.loadtxt(out2 / "vertices.csv", delimiter=",", skiprows=1)
    assert (v2[:, 4] > 0).sum() < 0.75 * sparse.sum()
    e1 = np.linalg.norm(v[:, 1:3] - truth, axis=1)[cand]
    e2 = np.linalg.norm(v2[:, 1:3] - truth, axis=1)[cand]
    q1, q2 = np.nanpercentile(e1, 90), np.nanpercentile(e2, 90)
    assert q2 < 0.5 * q1 and np.nanmedian(e2) < 0.5, (q1, q2, np.nanmedian(e2))


def test_manual_points_alone_map_the_wall(wall_run, tmp_path, caplog):
    """``--no-auto`` with a user's control points only: the map was built from the first 3 of them in Qhull's
    incremental mode, which needs 4 in general position, so every manual-only run failed ("cannot be
    triangulated (collinear or coincident?)"), also the fall-back the tool itself suggests when the automatic
    points fail. 36 clicks on a 6 × 6 grid of vertices (cocircular quadruples, as a user's grid is), 0.3 px noise.

    Measured median UV error inside the clicks' hull (piecewise-affine across the bulged wall, so it falls with
    the grid's spacing): 5.5 / 2.05 / 1.03 px for 4 × 4 / 6 × 6 / 8 × 8 clicks."""
    from photoreg.cli import main

    X = wall_run["scene"].mesh.vertices
    truth = _truth(wall_run, X)
    cand = np.flatnonzero(np.isfinite(truth).all(1))
    st = X[cand][:, [0, 2]]
    lo, hi = np.percentile(st, 10, axis=0), np.percentile(st, 90, axis=0)
    pick = []
    for gx in np.linspace(lo[0], hi[0], 6):
        for gz in np.linspace(lo[1], hi[1], 6):
            pick.append(cand[np.argmin(np.linalg.norm(st - [gx, gz], axis=1))])
    pick = np.unique(pick)
    rng = np.random.default_rng(3)
    uv = truth[pick] + rng.normal(0, 0.3, (len(pick), 2))
    cp = tmp_path / "manual.csv"
    cp.write_text("\n".join(["name,vertex,u,v"] + [f"m{k},{i},{u:.3f},{w:.3f}"
                                                   for k, (i, (u, w)) in enumerate(zip(pick, uv))]) + "\n")
    out = tmp_path / "manual_only"
    assert main(["wall", str(wall_run["proj"]), "--mosaic", str(wall_run["out"]), "--control-points", str(cp),
                 "--no-auto", "--out", str(out), "--no-loo", "--no-glb"]) == 0
    rep = json.loads((out / "report.json").read_text())
    assert rep["control_points"]["auto"] == 0 and rep["control_points"]["manual"] == len(pick) >= 30
    # the clicks span the 10–90 % range: the vertices beyond lie outside their hull, a WARNING with the fraction
    # (it was a plain line of the summary, exit 0 as now)
    n_out, total = rep["vertices"]["outside_hull"], rep["vertices"]["total"]
    warned = [r.getMessage() for r in caplog.records if r.levelname == "WARNING" and "outside the control" in
              r.getMessage()]
    assert 0 < n_out < total and len(warned) == 1, (n_out, total, warned)
    assert warned[0].startswith(f"{n_out} of {total} vertices ({100 * n_out / total:.1f} % of the wall's) lie "
                                "outside the control points' hull"), warned
    v = np.loadtxt(out / "vertices.csv", delimiter=",", skiprows=1)
    inside = (v[:, 3] == 0) & np.isfinite(truth).all(1)  # within the clicks' hull
    err = np.linalg.norm(v[inside, 1:3] - truth[inside], axis=1)
    assert inside.sum() > 50 and np.median(err) < 3.0, (inside.sum(), np.median(err))


def test_wallmap_takes_three_points_and_a_cocircular_start():
    """Qhull's incremental mode cannot start from 3 points or from 4 cocircular ones; the map then
    triangulates in one batch (and re-triangulates on insertion), with the same affine reproduction."""
    P3 = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    wm = WallMap(P3, _affine(P3))
    q = np.array([[0.2, 0.3]])
    assert np.abs(wm.map(q)[0] - _affine(q)).max() < 1e-9
    g = np.stack(np.meshgrid(np.arange(4.0), np.arange(4.0)), -1).reshape(-1, 2)
    first = [0, 1, 4, 5]  # the unit square: cocircular
    rest = np.setdiff1d(np.arange(len(g)), first)
    wm = WallMap(g[first], _affine(g[first]))
    wm.add_points(g[rest], _affine(g[rest]))
    Q = np.random.default_rng(0).uniform(0, 3, (500, 2))
    out, outside = wm.map(Q)
    assert not outside.any() and np.abs(out - _affine(Q)).max() < 1e-8 and len(wm.unused) == 0


# ============================================================================ mosaic (fast, synthetic)
def _canvas(h=520, w=1500, seed=3):
    import skimage.data

    rng = np.random.default_rng(seed)
    pics = [skimage.data.astronaut(), skimage.data.coffee(), skimage.data.chelsea()]
    tex = np.concatenate([cv2.resize(p[:, :, :3], (500, 512)) for p in pics], axis=1)[:, :, ::-1]
    tex = cv2.resize(tex, (w, h)).astype(np.float32)
    tex += rng.normal(0, 6, tex.shape).astype(np.float32)
    return np.clip(tex, 0, 255).astype(np.uint8)


def test_build_mosaic_recovers_homographies_and_gains():
    """Three views of one flat picture (known canvas → photo homographies and gains): the mosaic maps
    every view onto one frame within 0.1 px, equalizes the gains, and measures seams within 0.1 px."""
    canvas = _canvas()
    from photoreg.planar.mosaic import linear_to_srgb, srgb_to_linear

    canvas = (canvas * 0.75).astype(np.uint8)  # no clipping after the gains
    G, imgs, gains = [], [], [1.0, 1.25, 0.8]
    for k, (x0, g) in enumerate(zip((0, 420, 840), gains)):
        Hk = np.array([[1.0, 0.03 * (k - 1), -x0], [0.02 * (1 - k), 1.0, 10.0], [1e-5 * (k - 1), 0, 1.0]])
        img = cv2.warpPerspective(canvas, Hk, (640, 480), flags=cv2.INTER_LINEAR)
        imgs.append(np.clip(255 * linear_to_srgb(srgb_to_linear(img) * g) + 0.5, 0, 255).astype(np.uint8))
        G.append(Hk)
    m = build_mosaic(imgs, config=MosaicConfig(seam_probe_step=10))
    assert m.report["pairs_used"] >= 2 and m.reference == 1
    pts = np.stack(np.meshgrid(np.linspace(450, 1050, 9), np.linspace(100, 400, 5)), -1).reshape(-1, 2)
    for i, j in ((0, 1), (1, 2)):
        pi = apply_homography(m.homographies[i] @ G[i], pts)
        pj = apply_homography(m.homographies[j] @ G[j], pts)
        ok = np.isfinite(pi).all(1)
        inside = [(apply_homography(G[k], pts)[:, 0] > 5) & (apply_homography(G[k], pts)[:, 0] < 635) for k in (i, j)]
        sel = ok & inside[0] & inside[1]
        assert sel.sum() >= 5
        assert np.abs(pi[sel] - pj[sel]).max() < 0.1
    # photo k was exposed × gains[k] in linear light: the compensation undoes it (relative to the others)
    comp = m.gains * np.array(gains)[:, None]
    assert np.allclose(comp / comp.mean(0), 1.0, atol=0.03), m.gains
    assert m.report["seams"]["all"]["median"] < 0.1
    assert m.mask.mean() > 0.8 and m.image.shape[1] > 1300
    assert m.report["seam_method"] == "voronoi" and 3 <= m.bands <= 7
    g = build_mosaic(imgs, config=MosaicConfig(seam="graphcut", seam_probe_step=10))
    assert g.report["seam_method"] == "graphcut" and np.array_equal(g.labels >= 0, m.labels >= 0)
    assert np.abs(g.homographies - m.homographies).max() < 1e-9
    assert g.report["seams"]["all"]["p90"] < 0.2


def test_mosaic_disconnected_photo_is_an_error():
    canvas = _canvas()
    a = canvas[:480, :640]
    b = canvas[:480, 400:1040]
    noise = np.random.default_rng(0).integers(0, 255, (480, 640, 3), dtype=np.uint8)
    from photoreg.errors import RegistrationError

    with pytest.raises(RegistrationError, match="do not overlap"):
        build_mosaic([a, b, noise], names=["a", "b", "noise"])
    # no pair at all: the message counts the pairs screened (it said 'screened 0 candidate pairs' for 1)
    with pytest.raises(RegistrationError, match=r"1 pair\(s\) screened, 0 passed the screening"):
        build_mosaic([a, noise], names=["a", "noise"])


# ============================================================================ wall frame and ortho image
def test_fit_wall_plane_and_frame_axes():
    rng = np.random.default_rng(0)
    s, t = rng.uniform(-3, 3, 4000), rng.uniform(0, 3, 4000)
    n_true = np.array([0.05, -1.0, 0.02]) / np.linalg.norm([0.05, -1.0, 0.02])
    r = np.cross([0, 0, 1.0], n_true)
    r /= np.linalg.norm(r)
    u = np.cross(n_true, r)
    X = np.outer(s, r) + np.outer(t, u) + np.outer(rng.normal(0, 0.004, 4000), n_true) + [0, 5.0, 0]
    X[:400] += np.outer(rng.uniform(0.3, 1.0, 400), n_true)  # 10 % clutter in front of the wall
    f = fit_wall_plane(X, toward=[0, -3.0, 1.5])
    assert np.degrees(np.arccos(abs(f.normal @ n_true))) < 0.2
    assert f.normal @ ([0, -3.0, 1.5] - f.origin) > 0  # towards the viewer
    assert np.allclose(np.cross(f.axes[0], f.axes[1]), f.normal, atol=1e-9)  # right × up = normal
    assert f.axes[1][2] > 0.99 and f.axes[0][0] > 0.99  # up is up, right is +x seen from −y
    assert np.abs(f.to_plane(f.to_world([[1.0, 2.0, 0.3]])) - [1.0, 2.0, 0.3]).max() < 1e-12
    g = WallFrame.from_points(X[500], X[900], X[1400], toward=[0, -3.0, 1.5])
    assert np.degrees(np.arccos(abs(g.normal @ n_true))) < 1.0
    with pytest.raises(InputError, match="collinear"):
        WallFrame.from_points([0, 0, 0], [1, 0, 0], [2, 0, 0])


def test_render_ortho_pixel_to_plane_is_exact():
    """A scan of a flat wall with a known intensity pattern: the ortho image samples it at its pixels."""
    rng = np.random.default_rng(0)
    n = 120000
    s, t = rng.uniform(0, 2.0, n), rng.uniform(0, 1.0, n)

    def f(s, t):
        return 0.5 + 0.4 * np.sin(2 * np.pi * s / 0.23) * np.cos(2 * np.pi * t / 0.17)

    X = np.stack([s, np.zeros(n), t], 1)
    scan = Scan(X, f(s, t).astype(np.float32))
    frame = WallFrame.from_normal([0, 0, 0], [0, -1, 0], toward=[0, -5, 0])
    o = render_ortho(scan, frame, pixel_size=0.01, normalize=None, bounds=(0, 0, 2.0, 1.0))
    yy, xx = np.mgrid[5:95, 5:195]
    st = o.pixel_to_plane(np.stack([xx.ravel(), yy.ravel()], 1))
    err = np.abs(o.image[yy, xx].ravel() - f(st[:, 0], st[:, 1]))
    assert o.mask[yy, xx].all() and np.median(err) < 0.03, np.median(err)
    assert np.allclose(o.plane_to_pixel(st), np.stack([xx.ravel(), yy.ravel()], 1))


# ============================================================================ control points and map
def _affine(P):
    return np.stack([300 * P[:, 0] + 20 * P[:, 1] + 5, -10 * P[:, 0] - 280 * P[:, 1] + 900], 1)


def test_wallmap_interpolates_affine_exactly_incremental_and_flags_outside():
    rng = np.random.default_rng(0)
    P = rng.uniform(0, 4, (200, 2))
    wm = WallMap(P[:150], _affine(P[:150]))
    wm.add_points(P[150:], _affine(P[150:]))  # incremental insertion
    Q = rng.uniform(-1, 5, (3000, 2))
    out, outside = wm.map(Q)
    assert np.abs(out - _affine(Q)).max() < 1e-8  # affine maps are reproduced inside and extrapolated outside
    from scipy.spatial import Delaunay

    batch = Delaunay(P)
    assert np.array_equal(outside, batch.find_simplex(Q) < 0)
    wh = WallMap(P, _affine(P), outside="homography")
    assert np.abs(wh.map(Q)[0] - _affine(Q)).max() < 1e-4  # cv2.findHomography: float32 inside


def test_leave_one_out_matches_brute_force():
    rng = np.random.default_rng(2)
    P = rng.uniform(0, 1, (80, 2))
    M = np.stack([np.sin(3 * P[:, 0]) * 100, np.cos(2 * P[:, 1]) * 100 + P[:, 0] ** 2 * 50], 1)
    pred, _, out, _, _ = _loo_predictions(P, M, "affine")
    for k in range(0, 80, 7):
        if out[k]:
            continue
        keep = np.arange(80) != k
        ref, o = WallMap(P[keep], M[keep]).map(P[k:k + 1])
        assert not o[0] and np.abs(ref[0] - pred[k]).max() < 1e-9


def _cps(P, M, names=None, source="auto"):
    n = len(P)
    return ControlPoints(P, M, np.hstack([P, np.zeros((n, 1))]), [source] * n, np.zeros(n, bool), np.zeros(n),
                         names or [f"p{i}" for i in range(n)])


def test_outliers_rejected_and_check_points_report_px_and_mm():
    rng = np.random.default_rng(0)
    P = rng.uniform(0, 2, (400, 2))
    M = _affine(P) + rng.normal(0, 0.2, (400, 2))
    M[:8] += [40, -30]  # gross errors
    M[8:16] += [3, 2]  # local errors
    kept, rep = merge_control_points(_cps(P, M), ControlPoints.empty())
    names = set(kept.names)
    assert not any(f"p{i}" in names for i in range(16)) and rep["gross_rejected"] >= 8
    assert len(kept) >= 370
    kept.check[::10] = True
    chk = check_points(kept)
    # σ = 0.2 px noise on each coordinate, 300 px per metre: errors ~ 0.3 px ≈ 1 mm
    assert 0.15 < chk["error_px"]["median"] < 0.5
    assert chk["error_mm"]["median"] == pytest.approx(chk["error_px"]["median"] / 300 * 1e3, rel=0.15)
    loo = check_points(kept, mode="loo")
    assert loo["n_inside"] > 200 and loo["error_px"]["median"] < 0.5


def test_control_point_errors_fewer_collinear_duplicated():
    with pytest.raises(InputError, match="at least 3"):
        validate_control_points(_cps(np.array([[0, 0], [1, 0.0]]), np.array([[0, 0], [5, 5.0]])))
    P = np.stack([np.linspace(0, 1, 6), np.linspace(0, 2, 6)], 1)
    with pytest.raises(InputError, match="collinear"):
        validate_control_points(_cps(P, _affine(P)))
    with pytest.raises(InputError, match="collinear|triangulated"):
        WallMap(P, _affine(P))
    P = np.array([[0, 0], [1, 0], [0, 1], [1, 0.0]])
    with pytest.raises(InputError, match="duplicated"):
        validate_control_points(_cps(P, _affine(P) + np.arange(4)[:, None]))


def _toy_mosaic(w=400, h=300):
    img = np.full((h, w, 3), 120, np.uint8)
    mask = np.ones((h, w), bool)
    mask[:, :20] = False
    return Mosaic(img, mask, np.where(mask, 0, -1).astype(np.int16), np.eye(3)[None], ["a"], None, None,
                  np.ones((1, 3)), 0, 1)


def test_manual_points_outside_image_vertex_and_duplicates(tmp_path):
    from photoreg.mesh import Mesh

    mesh = Mesh([[0, 0, 0], [2, 0, 0], [0, 0, 2], [2, 0, 2]], [[0, 1, 2], [1, 3, 2]])
    frame = WallFrame.from_normal([0, 0, 0], [0, -1, 0], toward=[0, -5, 0])
    mos = _toy_mosaic()
    ok = [ManualPoint("a", (50.0, 50.0), (0.5, 0, 0.5)), ManualPoint("b", (300.0, 60.0), vertex=3),
          ManualPoint("c", (100.0, 250.0), (1.0, 0.0, 1.5))]
    cps = resolve_control_points(ok, frame, mos, mesh=mesh)
    assert len(cps) == 3 and np.allclose(cps.xyz[1], [2, 0, 2]) and (cps.source == "manual").all()
    with pytest.raises(InputError, match="outside the mosaic image"):
        resolve_control_points(ok + [ManualPoint("d", (401.0, 10.0), (1, 0, 1), row=4)], frame, mos, mesh=mesh)
    with pytest.raises(InputError, match="outside the photos"):
        resolve_control_points(ok + [ManualPoint("d", (5.0, 10.0), (1, 0, 1), row=4)], frame, mos, mesh=mesh)
    with pytest.raises(InputError, match="outside the mesh"):
        resolve_control_points(ok + [ManualPoint("d", (60.0, 10.0), vertex=9, row=4)], frame, mos, mesh=mesh)
    with pytest.raises(InputError, match="from the wall mesh"):
        resolve_control_points(ok + [ManualPoint("d", (60.0, 10.0), (1, -0.5, 1), row=4)], frame, mos, mesh=mesh)
    with pytest.raises(InputError, match="duplicated"):
        resolve_control_points(ok + [ManualPoint("d", (60.0, 10.0), vertex=3, row=4)], frame, mos, mesh=mesh)
    # files: CSV with vertex ids or xyz, JSON with a plane
    p = tmp_path / "cp.csv"
    p.write_text("# manual points\nname,x,y,z,vertex,u,v,check\nA,0.5,0,0.5,,50,50,0\nB,,,,3,300,60,1\n")
    pts, plane = read_control_points(p)
    assert [q.name for q in pts] == ["A", "B"] and pts[1].vertex == 3 and pts[1].check and plane is None
    p.write_text("name,u,v\nA,1,2\n")
    with pytest.raises(InputError, match="no wall point"):
        read_control_points(p)
    # semicolons with decimal commas (European spreadsheets); a point off the mesh names the file
    p.write_text("name;x;y;z;u;v\nA;0,5;0;0,5;50,5;50\nB;1,0;-0,5;1,0;100;250\n")
    pts, _ = read_control_points(p)
    assert pts[0].xyz == (0.5, 0.0, 0.5) and pts[0].mosaic == (50.5, 50.0)
    with pytest.raises(InputError, match="cp.csv.*from the wall mesh"):
        resolve_control_points(pts, frame, mos, mesh=mesh)
    # decimal commas in a comma file split every number: the extra fields were dropped without a word
    p.write_text("# manual points\nname,vertex,u,v\n\nA,3,50.5,60\nB,4,100,5,200,25\n")
    with pytest.raises(InputError, match=r"line 5: 6 fields, the header has 4 \(decimal commas"):
        read_control_points(p)
    # a row cut short: "None is not a number" without a line, or read silently when the optional "check" was cut
    for text, line, n in (("name,x,y,z,u,v,check\nA,0.5,0,0.5,50,50,0\nB,1,-0.5,1,100,250\n", 3, 6),
                          ("name,vertex,u,v\nA,3,50.5,60\n\nB,4,100\n", 4, 3)):
        p.write_text(text)
        header = text.split("\n")[0]
        with pytest.raises(InputError, match=rf"cp.csv: \[control_points\] line {line}: {n} fields, the header has "
                                             rf"{header.count(',') + 1}; expected columns {header}$"):
            read_control_points(p)
    j = tmp_path / "cp.json"
    j.write_text(json.dumps({"plane": ["v0", "v1", "v2"], "points": [{"vertex": 1, "mosaic": [3, 4]}]}))
    pts, plane = read_control_points(j)
    assert plane == [0, 1, 2] and pts[0].mosaic == (3.0, 4.0)
    with pytest.raises(InputError, match="not found"):
        read_control_points(tmp_path / "missing.csv")


def test_texture_wall_tiles_reproduce_the_mosaic():
    """Tiled pages (max_page smaller than the mosaic) sample the same colours as the mosaic itself."""
    from photoreg.mesh import Mesh
    from photoreg.texture.metrics import sample_texture

    canvas = _canvas(300, 700)
    mos = Mosaic(canvas, np.ones(canvas.shape[:2], bool), np.zeros(canvas.shape[:2], np.int16), np.eye(3)[None],
                 ["a"], None, None, np.ones((1, 3)), 0, 1)
    xs, ys = np.meshgrid(np.linspace(2, 690, 40), np.linspace(2, 290, 18))
    px = np.stack([xs.ravel(), ys.ravel()], 1)
    F = []
    for r in range(17):
        for c in range(39):
            a = r * 40 + c
            F += [[a, a + 1, a + 40], [a + 1, a + 41, a + 40]]
    mesh = Mesh(np.hstack([px / 100, np.zeros((len(px), 1))]), np.array(F))
    for max_page in (8192, 256):
        tm, rep = texture_wall(mesh, mos, px, max_page=max_page)
        assert all(max(sz) <= max_page for sz in rep["page_sizes"])
        assert (rep["pages"] == 1) == (max_page > 1000)
        f = np.arange(mesh.n_faces)
        bary = np.tile([[1 / 3, 1 / 3, 1 / 3]], (len(f), 1))
        got = sample_texture(tm, f, bary)
        cen = px[mesh.faces].mean(1)
        ref = cv2.remap(canvas[:, :, ::-1].astype(np.float32), cen[:, 0].astype(np.float32)[None],
                        cen[:, 1].astype(np.float32)[None], cv2.INTER_LINEAR)[0]
        assert np.median(np.abs(got - ref)) < 1.0
    assert rep["pages"] > 3


# ============================================================================ real planar pairs
def _pair(shared_data, name):
    d = shared_data / "planar" / "homogr"
    if not d.is_dir():
        pytest.skip("planar/homogr not in the shared data")
    ext = ".png" if (d / f"{name}A.png").is_file() else ".jpg"
    A = cv2.imread(str(d / f"{name}A{ext}"))
    B = cv2.imread(str(d / f"{name}B{ext}"))
    v = np.loadtxt(d / f"{name}_vpts.txt", comments="#")
    return A, B, v[:, :2], v[:, 3:5], np.loadtxt(d / f"{name}_H_BtoA.txt")


def test_homogr_annotated_points_leave_one_out(shared_data):
    """Hand-annotated points as control points (leave-one-out) vs the ground-truth homography: inside
    the others' hull the Delaunay map transfers within a few px; a global homography is exact here."""
    errs = []
    for name in ("boat", "city", "BostonLib"):
        _, _, xa, xb, H = _pair(shared_data, name)
        truth = apply_homography(H, xb)
        for k in range(len(xa)):
            keep = np.arange(len(xa)) != k
            p, o = WallMap(xb[keep], xa[keep]).map(xb[k:k + 1])
            if not o[0]:
                errs.append(np.linalg.norm(p[0] - truth[k]))
            Hk, _ = cv2.findHomography(xb[keep], xa[keep], 0)
            assert np.linalg.norm(apply_homography(Hk, xb[k:k + 1])[0] - truth[k]) < 0.5
    assert len(errs) >= 5 and np.median(errs) < 6.0, errs


def test_homogr_automatic_control_points_at_ground_truth_points(shared_data):
    """Automatic matches as control points: error at the annotated points < 2 px median."""
    from photoreg.match import MatchConfig, match_images
    from photoreg.planar.wall import smooth_control_points

    errs = []
    for name in ("boat", "BostonLib"):
        A, B, xa, xb, H = _pair(shared_data, name)
        m = match_images(B, A, config=MatchConfig.preset("planar", ransac_threshold=3.0))
        pb, pa = m.inlier_points()
        assert len(pa) > 50
        cps, _ = merge_control_points(_cps(pb, pa), ControlPoints.empty(), gross_threshold_px=10.0)
        cps, _ = smooth_control_points(cps, 40)
        pred, outside = WallMap(cps.plane, cps.mosaic).map(xb)
        errs += list(np.linalg.norm(pred - apply_homography(H, xb), axis=1)[~outside])
    assert len(errs) >= 10 and np.median(errs) < 2.0, errs


def test_cli_wall_input_errors(tmp_path, capsys):
    from photoreg.cli import main

    assert main(["wall", str(tmp_path / "missing")]) == 2
    (tmp_path / "photos").mkdir()
    cv2.imwrite(str(tmp_path / "photos" / "a.png"), np.zeros((8, 8, 3), np.uint8))
    (tmp_path / "scan").mkdir()
    (tmp_path / "scan" / "s.xyz").write_text("0 0 0\n")
    assert main(["wall", str(tmp_path)]) == 2
    assert "no mesh" in capsys.readouterr().err
    (tmp_path / "mesh").mkdir()
    (tmp_path / "mesh" / "m.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 0 1\nf 1 2 3\n")
    bad = tmp_path / "cp.csv"
    bad.write_text("name,vertex,u\nA,1,2\n")
    assert main(["wall", str(tmp_path), "--control-points", str(bad)]) == 2
    assert "no mosaic pixel" in capsys.readouterr().err
    assert main(["wall", str(tmp_path), "--no-auto"]) == 2
    assert "needs manual control points" in capsys.readouterr().err


def test_wall_mosaic_label_map_is_read_by_read_image(tmp_path, caplog):
    """--mosaic FOLDER: mosaic_labels.png was read by cv2.imread: a truncated one failed as 'labels do not match
    the mosaic image' (or decoded), with nothing on what was wrong; a missing one was silently one label."""
    import logging

    from photoreg.commands.wall import load_mosaic

    cv2.imwrite(str(tmp_path / "mosaic.png"), np.full((8, 10, 3), 200, np.uint8))
    (tmp_path / "mosaic_homographies.json").write_text(json.dumps(
        {"photos": [{"name": "a.png", "H": np.eye(3).tolist()}, {"name": "b.png", "H": np.eye(3).tolist()}]}))
    lab_p = tmp_path / "mosaic_labels.png"
    lab = np.ones((8, 10), np.uint16)
    lab[:, 5:] = 2
    cv2.imwrite(str(lab_p), lab)
    assert np.array_equal(load_mosaic(tmp_path).labels, lab.astype(np.int16) - 1)
    data = lab_p.read_bytes()
    lab_p.write_bytes(data[:-20])
    with pytest.raises(InputError) as ei:
        load_mosaic(tmp_path)
    assert str(lab_p) in str(ei.value) and "mosaic label map" in str(ei.value) and "truncated" in str(ei.value)
    cv2.imwrite(str(lab_p), np.ones((8, 9), np.uint16))
    with pytest.raises(InputError) as ei:
        load_mosaic(tmp_path)
    assert str(lab_p) in str(ei.value) and "9×8" in str(ei.value) and "size 10×8" in str(ei.value)
    lab_p.unlink()
    with caplog.at_level(logging.WARNING):
        assert (load_mosaic(tmp_path).labels == 0).all()
    assert "no mosaic_labels.png" in caplog.text and "a.png" in caplog.text

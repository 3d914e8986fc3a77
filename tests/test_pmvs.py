"""The PMVS path (issue 9, seed 000): readers, patch ↔ point association, meshing, candidates,
cost-based selection, the study presets with held-out-view PSNR, export, and the CLI.

Data (../shared/data/pmvs, see its README): PMVS2 runs of Furukawa & Ponce's PMVS on the Middlebury
templeSparseRing / dinoSparseRing (Seitz et al. 2006, research use) and on Bundler's kermit example
(Snavely et al.), plus a third party's run without a .patch file (AntonyHwang/ProjectionAppGUI).
"""

from __future__ import annotations

import re

import numpy as np
import pytest

from photoreg.errors import InputError
from photoreg.formats.pmvs import (
    PatchSet,
    read_pmvs_folder,
    read_pmvs_options,
    read_pmvs_patches,
    read_pmvs_ply,
    read_pmvs_pset,
)
from photoreg.pmvs import (
    PmvsConfig,
    associate_patches,
    face_candidates,
    in_frame,
    load_images,
    mesh_points,
    point_spacing,
    select_pmvs_views,
    texture_pmvs_data,
    vertex_images,
    write_pmvs_outputs,
)

SETS = ("templeSparseRing", "dinoSparseRing", "kermit")


@pytest.fixture(scope="module")
def pmvs(shared_data):
    root = shared_data / "pmvs"
    if not root.is_dir():
        pytest.skip("no PMVS data")
    return root


@pytest.fixture(scope="module")
def folders(pmvs):
    return {name: read_pmvs_folder(pmvs / name) for name in SETS}


def _fast_texture(**kw):
    from photoreg.texture import TextureConfig

    return TextureConfig(level=False, blend=False, **kw)


# ============================================================================================ readers
@pytest.mark.parametrize("name", SETS)
def test_patches_read_and_associate(folders, pmvs, name):
    f = folders[name]
    text = (pmvs / name / "models" / "option-0000.patch").read_text()
    header = int(text.split()[1])
    blocks = len(re.findall(r"^PATCH[SA]\s*$", text, flags=re.M))
    assert len(f.patches) == f.patches.header_count == header == blocks
    # every image index refers to a camera of the folder
    assert set(np.unique(f.patches.visible_idx)) <= set(f.image_ids)
    assert np.diff(f.patches.visible_ptr).min() >= 1  # PMVS keeps patches seen in ≥ 1 image
    # option file: timages lists exactly the cameras
    assert f.options["timages"] == f.image_ids
    # association: every patch finds its own PLY point, one to one, duplicates included
    a = associate_patches(f.points.xyz, f.patches)
    assert a.report["matched"] == len(f.patches) and a.report["unmatched_patches"] == 0
    assert len(np.unique(a.patch_point)) == len(f.patches)
    np.testing.assert_array_equal(f.points.xyz[a.patch_point], f.patches.positions)
    _, cnt = np.unique(f.points.xyz, axis=0, return_counts=True)
    assert a.report["points_with_duplicates"] == int(cnt[cnt > 1].sum())
    assert a.report["unmatched_points"] == len(f.points) - len(f.patches)
    # the .pset holds the same points to its 6 printed digits
    assert len(f.pset) == len(f.points)
    scale = np.abs(f.points.xyz).max()
    assert np.abs(f.pset.xyz - f.points.xyz).max() < 1e-5 * scale


def test_association_duplicates_take_distinct_points():
    """Exact duplicates (the seed's single-precision issue): a taken point is never reused."""
    rng = np.random.default_rng(3)
    base = rng.random((50, 3))
    xyz = np.vstack([base, base[:10], base[:4]])  # 10 coordinates twice, 4 three times
    order = rng.permutation(len(xyz))
    xyz = xyz[order]
    pos = np.vstack([base, base[:10], base[:4]])
    n = len(pos)
    ps = PatchSet(pos, np.tile([0.0, 0.0, 1.0], (n, 1)), np.zeros((n, 3)), np.arange(n + 1), np.zeros(n, np.int64),
                  np.zeros(n + 1, np.int64), np.zeros(0, np.int64), np.arange(n))
    a = associate_patches(xyz, ps)
    assert a.report["matched"] == n and len(np.unique(a.patch_point)) == n
    np.testing.assert_array_equal(xyz[a.patch_point], pos)
    assert a.report["points_with_duplicates"] == 10 * 2 + 4  # 6 pairs + 4 triples = 12 + 12
    assert a.report["max_multiplicity"] == 3
    # a point farther than the tolerance is not associated
    ps2 = PatchSet(pos + 1e-3, ps.normals, ps.scores, ps.visible_ptr, ps.visible_idx, ps.possible_ptr,
                   ps.possible_idx, ps.lines)
    assert associate_patches(xyz, ps2).report["unmatched_patches"] == n


def _patch_lines(pmvs, n):
    """The real temple patch file cut to its first ``n`` patches (header fixed to n)."""
    lines = (pmvs / "templeSparseRing" / "models" / "option-0000.patch").read_text().splitlines()
    starts = [i for i, ln in enumerate(lines) if ln.strip() == "PATCHS"]
    out = lines[: starts[n]]
    out[1] = str(n)
    return out, starts[:n]


def _expect_error(path, line: int, *words):
    with pytest.raises(InputError) as e:
        read_pmvs_patches(path, image_ids=range(16))
    msg = str(e.value)
    assert str(path) in msg and f"line {line}:" in msg, msg
    for w in words:
        assert w in msg, msg
    return msg


def test_malformed_patch_files(pmvs, tmp_path):
    lines, starts = _patch_lines(pmvs, 20)
    p = tmp_path / "x.patch"
    p.write_text("\n".join(lines) + "\n")
    ok = read_pmvs_patches(p, image_ids=range(16))
    assert len(ok) == 20
    # truncated inside patch 19's visible image list
    vis_line = starts[19] + 5  # PATCHS, pos, normal, scores, count, list (0-based index of the list line)
    cut = lines[:vis_line] + [" ".join(lines[vis_line].split()[:1])]
    p.write_text("\n".join(cut))
    _expect_error(p, vis_line + 1, "truncated", "patch 19")
    # header announces more patches than the file has
    more = list(lines)
    more[1] = "21"
    p.write_text("\n".join(more) + "\n")
    _expect_error(p, len(more), "announces 21 patches", "ends after 20")
    # header announces fewer
    fewer = list(lines)
    fewer[1] = "19"
    p.write_text("\n".join(fewer) + "\n")
    _expect_error(p, starts[19] + 1, "after the 19 patches")
    # image index out of range in patch 5's visible list
    bad = list(lines)
    li = starts[5] + 5
    toks = bad[li].split()
    toks[-1] = "16"
    bad[li] = " ".join(toks)
    p.write_text("\n".join(bad) + "\n")
    _expect_error(p, li + 1, "patch 5", "image 16")
    # a count that disagrees with the list: the next patch's tag is read as an image index
    wrong = list(lines)
    cnt_line = starts[3] + 6  # possibly-visible count of patch 3
    wrong[cnt_line] = str(int(wrong[cnt_line]) + 1)
    p.write_text("\n".join(wrong) + "\n")
    _expect_error(p, starts[4] + 1, "'PATCHS' is not an integer")
    # a non-number in a position
    nn = list(lines)
    nn[starts[2] + 1] = "0.1 abc 0.3 1"
    p.write_text("\n".join(nn) + "\n")
    _expect_error(p, starts[2] + 2, "'abc' is not a number")
    # wrong header word
    p.write_text("PATCHEZ\n1\n")
    _expect_error(p, 1, "expected 'PATCHES'")
    # truncated pset line
    ps = tmp_path / "x.pset"
    ps.write_text("0 0 0 0 0 1\n1 1 1 0 0\n")
    with pytest.raises(InputError, match=r"line 2: 5 numbers, expected 6"):
        read_pmvs_pset(ps)
    opt = tmp_path / "option-x"
    opt.write_text("level 1\ntimages 3 0 1\n")
    with pytest.raises(InputError, match="announces 3 images but lists 2"):
        read_pmvs_options(opt)


def test_folder_cameras_cross_checked(pmvs, folders):
    k = folders["kermit"]
    # bundle.out (registered cameras, Bundle2PMVS order) agrees with the txt/ P matrices
    c = k.report["bundler_vs_txt"]
    assert c["max_rotation_deg"] < 1e-2 and c["max_focal_rel"] < 1e-6
    assert c["max_center_diff"] < 1e-6 * np.ptp(k.points.xyz, axis=0).max()
    p = read_pmvs_folder(pmvs / "projectionapp_partial")
    assert p.patches is None and len(p.points) == len(p.pset) and len(p.cameras) == len(p.cameras_v2) == 50
    c = p.report["cameras_v2_vs_txt"]
    assert c["max_rotation_deg"] < 0.2 and c["max_focal_rel"] < 1e-4
    assert c["max_center_diff"] < 1e-4 * np.ptp(p.points.xyz, axis=0).max()
    ply = read_pmvs_ply(pmvs / "templeSparseRing" / "models" / "option-0000.ply")
    np.testing.assert_allclose(ply.quality, folders["templeSparseRing"].patches.scores[:, 0], rtol=1e-6)


# ============================================================================================ meshing
def test_meshers_and_crop(folders):
    pts = folders["templeSparseRing"].points
    sp = point_spacing(pts.xyz)
    from scipy.spatial import cKDTree

    tree = cKDTree(pts.xyz)
    for mesher in ("ball", "alpha"):
        m, rep = mesh_points(pts, PmvsConfig(mesher=mesher))
        assert m.n_faces > len(pts) // 2, rep
        d, j = tree.query(m.vertices)
        assert d.max() < 1e-5 * sp  # vertices are the PMVS points (up to the centring offset round trip)
        # faces are oriented like the PMVS normals (towards the cameras)
        cen_j = tree.query(m.vertices[m.faces].mean(1))[1]
        agree = np.einsum("ij,ij->i", m.face_normals(), pts.normals[cen_j])
        assert np.mean(agree > 0) > 0.9, mesher
    m, rep = mesh_points(pts, PmvsConfig(mesher="poisson", poisson_depth=6))
    d, _ = tree.query(m.vertices)
    assert m.n_faces > 5000 and d.max() <= rep["trim_distance"] + 1e-12
    lo, hi = np.percentile(pts.xyz, 20, axis=0), np.percentile(pts.xyz, 80, axis=0)
    mc, rc = mesh_points(pts, PmvsConfig(mesher="ball", bbox=(tuple(lo), tuple(hi))))
    assert rc["points"] < len(pts) and mc.n_faces > 0
    assert (mc.vertices >= lo - 1e-12).all() and (mc.vertices <= hi + 1e-12).all()


def test_face_candidates_rules():
    import scipy.sparse as sp

    sets = [{0, 1}, {1, 2}, {1}, {0}, {0, 2}, set(), {3}]
    rows = [i for i, s in enumerate(sets) for _ in s]
    cols = [c for s in sets for c in sorted(s)]
    vi = sp.csr_matrix((np.ones(len(rows), bool), (rows, cols)), shape=(len(sets), 4))
    faces = np.array([[0, 1, 2], [3, 4, 5], [5, 6, 3], [5, 5, 5]])
    cand, rep = face_candidates(faces, vi, "vote")
    assert cand[0].tolist() == [False, True, False, False]  # image 1: all three vertices
    assert cand[1].tolist() == [True, False, False, False]  # image 0: 2 of 3 (vertex 5 has no patch)
    assert cand[2].tolist() == [True, False, False, True]  # no image in two vertices: the single ones
    assert not cand[3].any()
    assert (rep["faces_3_of_3"], rep["faces_2_of_3"], rep["faces_1_of_3"], rep["faces_without_candidates"]) == \
        (1, 1, 1, 1)
    union, _ = face_candidates(faces, vi, "union")
    assert union[0].tolist() == [True, True, True, False]
    inter, _ = face_candidates(faces, vi, "intersection")
    assert inter[0].tolist() == [False, True, False, False] and not inter[1].any()


# ============================================================================================ selection
def test_cost_selection_on_patch_candidates(folders):
    from photoreg.texture import prepare_views, visibility

    f = folders["kermit"]
    mesh, _ = mesh_points(f.points, PmvsConfig(mesher="ball"))
    a = associate_patches(f.points.xyz, f.patches)
    vimg, vrep = vertex_images(mesh.vertices, f.points.xyz, a, f.patches.visibility_matrix(f.image_ids))
    assert vrep["on_points"] == mesh.n_vertices and vrep["without_images"] == 0
    cand, crep = face_candidates(mesh.faces, vimg)
    assert crep["faces_3_of_3"] > 0.9 * mesh.n_faces
    images = load_images(f)
    views = prepare_views(f.cameras, images)
    vis = visibility(mesh, views)
    has = cand.any(1)
    # (1, 0, 0) = least 1 − |cos θ| among the candidates; the weights are normalized: (5, 0, 0) is the same
    lab, rep = select_pmvs_views(vis, mesh, cand, "cost", weights=(1, 0, 0))
    ang = np.where(cand, 1 - np.abs(vis.cos), np.inf)
    assert np.array_equal(lab[has], ang[has].argmin(1)) and (lab[~has] == -1).all()
    lab5, rep5 = select_pmvs_views(vis, mesh, cand, "cost", weights=(5, 0, 0))
    assert np.array_equal(lab, lab5) and rep5["weights"] == pytest.approx([1.0, 0.0, 0.0])
    # (0, 0, 1): least distance of the projected face to the image centre
    lab, _ = select_pmvs_views(vis, mesh, cand, "cost", weights=(0, 0, 1))
    cd = np.where(cand, vis.center_dist, np.inf)
    assert np.array_equal(lab[has], cd[has].argmin(1))
    # (0, 0, 0): every candidate costs 0: the first (lowest index) candidate
    lab, rep = select_pmvs_views(vis, mesh, cand, "cost", weights=(0, 0, 0))
    assert np.array_equal(lab[has], cand[has].argmax(1))
    # random: any view the face projects into, spread over them
    fr = in_frame(mesh, views.cameras)
    lab, _ = select_pmvs_views(vis, mesh, cand, "random", frame=fr, seed=1)
    ok = lab >= 0
    assert fr[np.flatnonzero(ok), lab[ok]].all() and (ok == fr.any(1)).all()
    expect = (fr / np.maximum(fr.sum(1, keepdims=True), 1)).sum(0)
    got = np.bincount(lab[ok], minlength=len(views))
    assert np.abs(got - expect).max() < 5 * np.sqrt(expect.max()) + 5
    with pytest.raises(InputError, match="non-negative"):
        select_pmvs_views(vis, mesh, cand, "cost", weights=(1, -1, 0))


# ============================================================================================ study (held-out PSNR)
@pytest.mark.parametrize("name", ["templeSparseRing", "dinoSparseRing"])
def test_study_cost_beats_random(folders, name, tmp_path):
    """Texture from 15 views, render into the 16th, PSNR within the object's mask (black background)."""
    f = folders[name]
    cfg = PmvsConfig(mesher="poisson", poisson_depth=6, study=True, study_runs=("w111", "random"), method="mrf",
                     texture=_fast_texture())
    res = texture_pmvs_data(f, cfg)
    runs = {r["name"]: r for r in res.study}
    assert set(runs) == {"w111", "random", "mrf_default"}
    h = res.report["study_holdout"]
    assert h["index"] == 15 and all(r["holdout"] == 15 for r in res.study)
    assert res.report["candidates"]["mode"] == "both"
    for r in runs.values():
        assert r["object_coverage"] > 0.7 and np.isfinite(r["psnr"]) and np.isfinite(r["ssim"])
    # the seed's equal-weights cost function beats the random-image baseline by a clear margin
    assert runs["w111"]["psnr"] > runs["random"]["psnr"] + 1.5, runs
    assert runs["w111"]["ssim"] > runs["random"]["ssim"] + 0.05, runs
    # and the MRF default (reported beside it) is of the same quality
    assert abs(runs["mrf_default"]["psnr"] - runs["w111"]["psnr"]) < 2.0, runs
    # the held-out render in the first run looks like the photo where the object is (not a constant)
    render, photo, mask = res.renders["w111"]
    assert np.corrcoef(render[mask].ravel(), photo[mask].ravel())[0, 1] > 0.6
    # the MRF run's textured mesh exports to OBJ and GLB that trimesh and Open3D load
    paths = write_pmvs_outputs(res, tmp_path / name)
    _check_exports(paths["obj"], paths["glb"], res.mesh.n_faces)
    assert (tmp_path / name / "heldout_w111.png").is_file() and (tmp_path / name / "study.json").is_file()


# ============================================================================================ export, CLI
def _check_exports(obj, glb, faces):
    import open3d as o3d
    import trimesh

    tm = trimesh.load(obj, force="mesh", process=False)
    assert len(tm.faces) == faces
    assert isinstance(tm.visual, trimesh.visual.TextureVisuals) and tm.visual.uv is not None
    assert tm.visual.material.image is not None
    sc = trimesh.load(glb)
    geoms = list(sc.geometry.values()) if isinstance(sc, trimesh.Scene) else [sc]
    assert sum(len(g.faces) for g in geoms) == faces
    for g in geoms:
        img = g.visual.material.baseColorTexture
        assert img is not None and max(img.size) <= 8192
    for path in (obj, glb):
        om = o3d.io.read_triangle_mesh(str(path), enable_post_processing=True)
        assert len(om.triangles) == faces and om.has_triangle_uvs() and om.has_textures(), path
        assert all(0 < max(np.asarray(t).shape[:2]) <= 8192 for t in om.textures)
        uv = np.asarray(om.triangle_uvs)
        assert uv.min() >= -1e-6 and uv.max() <= 1 + 1e-6


def test_cli_kermit_obj_glb(pmvs, folders, tmp_path):
    """The mesh is an input too (any mesh file: here an OFF written by trimesh)."""
    import json

    import trimesh

    from photoreg.cli import main

    mesh, _ = mesh_points(folders["kermit"].points, PmvsConfig(mesher="ball"))
    off = tmp_path / "kermit.off"
    trimesh.Trimesh(mesh.vertices, mesh.faces, process=False).export(off)
    out = tmp_path / "out"
    rc = main(["-q", "pmvs", str(pmvs / "kermit"), "--out", str(out), "--mesh", str(off), "--method", "cost",
               "--weights", "1", "1", "1", "--no-blend"])
    assert rc == 0
    rep = json.loads((out / "report.json").read_text())
    assert rep["meshing"]["mesher"] == "given" and rep["meshing"]["faces"] == mesh.n_faces
    assert rep["vertex_images"]["on_points"] == mesh.n_vertices  # the OFF's vertices are the PMVS points
    assert rep["association"]["unmatched_patches"] == 0
    assert rep["texture"]["selection"]["method"] == "cost"
    assert rep["candidates"]["mode"] == "both" and rep["candidates"]["faces_none"] < 0.01 * rep["meshing"]["faces"]
    assert all(max(s) <= 8192 for s in rep["texture"]["packing"]["page_sizes"])
    _check_exports(out / "textured.obj", out / "textured.glb", rep["meshing"]["faces"])
    # bad input: a clear error and exit status 2
    assert main(["pmvs", str(tmp_path), "--out", str(out)]) == 2


def test_texture_cli_finds_the_visualize_images_of_pmvs_cameras(pmvs, tmp_path):
    """``texture --cameras <PMVS folder> --images <its visualize/>``: the cameras are named after the original photos
    (image_list.txt: templeSR0001.png …) and every view was dropped with 'no image for camera'; their images are
    visualize/NNNNNNNN.jpg. With them found, a held-out view is rendered better than a constant colour."""
    import json

    from photoreg.cli import main
    from photoreg.formats.pmvs import read_pmvs_image_list
    from photoreg.mesh import write_mesh

    folder = pmvs / "templeSparseRing"
    mesh, _ = mesh_points(read_pmvs_folder(folder).points, PmvsConfig(mesher="ball"))
    write_mesh(tmp_path / "temple.ply", mesh)
    out = tmp_path / "out"
    rc = main(["-q", "texture", "--mesh", str(tmp_path / "temple.ply"), "--cameras", str(folder), "--images",
               str(folder / "visualize"), "--out", str(out), "--no-level", "--no-blend", "--no-glb",
               "--holdout", "templeSR0005.png"])
    assert rc == 0
    rep = json.loads((out / "report.json").read_text())
    names = sorted(read_pmvs_image_list(folder).values())
    assert len(names) == 16 and sorted(rep["inputs"]["views_used"] + ["templeSR0005.png"]) == names
    held = rep["heldout"]
    assert held["psnr_raw"] > held["baseline_constant_colour_psnr"] + 1 and held["ssim_raw"] > 0.3, held


def test_folder_without_patch_textures(pmvs, tmp_path):
    """A third party's PMVS folder with no .patch: candidates by ray casting; it still textures."""
    f = read_pmvs_folder(pmvs / "projectionapp_partial")
    cfg = PmvsConfig(mesher="poisson", poisson_depth=6, method="cost", views=tuple(range(0, 50, 8)),
                     texture=_fast_texture(texel_scale=0.5, depth_max_side=640))
    res = texture_pmvs_data(f, cfg)
    assert "association" not in res.report and res.report["candidates"]["mode"] == "raycast"
    labels = res.labels
    assert (labels >= 0).mean() > 0.8
    paths = write_pmvs_outputs(res, tmp_path / "papp")
    _check_exports(paths["obj"], paths["glb"], res.mesh.n_faces)


def test_poisson_depth_is_bounded_and_the_flag_named(tmp_path, capsys):
    """--depth 0 aborted the process in Open3D (rc 134, "terminate called"); --depth 30 ran until killed."""
    from photoreg.cli import main
    from photoreg.errors import ConfigError
    from photoreg.pmvs import PmvsConfig

    for bad in (0, 1, 15, 30):
        with pytest.raises(ConfigError, match=r"\[pmvs.poisson_depth\] must be an integer ≥ 2 and ≤ 14"):
            PmvsConfig(poisson_depth=bad)
    assert PmvsConfig(poisson_depth=12).poisson_depth == 12
    out = tmp_path / "out"
    assert main(["pmvs", str(tmp_path / "absent"), "--out", str(out), "--depth", "0"]) == 2
    assert "[--depth] must be an integer ≥ 2 and ≤ 14, got 0" in capsys.readouterr().err
    assert not out.exists()

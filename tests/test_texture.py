"""Texturing backend (photoreg.texture): visibility, selection, charts/atlas, bake, colour, misalignment,
export, metrics, OpenMVS cameras and the ``photoreg texture`` command.

Data: the OpenMVS Sceaux sample (cdcseacave/openMVS_sample, AGPL-3.0; ../shared/data/texturing/
openmvs_sceaux: scene.mvs cameras, 10 photos of 2832×2128, scene_mesh.ply 14,709 faces), used here at
a quarter of the image size and scored against the reference tool ../shared/tools/heldout_psnr.py;
the synthetic grotto (photoreg.synthetic.make_grotto: exact mesh, cameras with distortion, photos
with exposure/white-balance differences, vignetting, noise and JPEG); and a procedural plane scene
built here (exact photos of a known pattern, optionally with distortion and pose errors).
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from photoreg.camera import Camera
from photoreg.errors import InputError
from photoreg.mesh import Mesh
from photoreg.texture import (
    TextureConfig,
    export_glb,
    export_obj,
    face_adjacency,
    heldout_metrics,
    pack_charts,
    prepare_views,
    select_views,
    texture_mesh,
    visibility,
)
from photoreg.texture.atlas import build_charts
from photoreg.texture.selection import _data_cost, mrf_energy

ROI_00005 = (200, 950, 2600, 1650)


# ----------------------------------------------------------------------------- a procedural plane scene
def _pattern(X):
    """RGB (0..255) of a known multi-scale pattern on the plane z = 0 (world x, y in metres)."""
    x, y = X[:, 0], X[:, 1]
    r = 128 + 60 * np.sin(2 * np.pi * x / 0.37) + 40 * np.sin(2 * np.pi * (x + y) / 0.11)
    g = 128 + 70 * np.sin(2 * np.pi * y / 0.29) + 30 * np.cos(2 * np.pi * (x - 2 * y) / 0.07)
    b = 128 + 50 * np.sin(2 * np.pi * (x * x + y * y) / 0.5) + 40 * np.sin(2 * np.pi * x / 0.05)
    return np.clip(np.stack([r, g, b], 1), 0, 255)


def _plane_mesh(n=40, size=2.0):
    t = np.linspace(-size / 2, size / 2, n + 1)
    xx, yy = np.meshgrid(t, t)
    V = np.stack([xx.ravel(), yy.ravel(), np.zeros(xx.size)], 1)
    i = np.arange(n)[:, None] * (n + 1) + np.arange(n)[None, :]
    a, b, c, d = i.ravel(), i.ravel() + 1, i.ravel() + n + 1, i.ravel() + n + 2
    F = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])
    return Mesh(V, F)


def _photo(cam: Camera, exposure=1.0):
    """Exact photo (BGR uint8) of the pattern plane through a (possibly distorted) camera."""
    u, v = np.meshgrid(np.arange(cam.width, dtype=float), np.arange(cam.height, dtype=float))
    d = cam.unproject(np.stack([u.ravel(), v.ravel()], 1))
    C = cam.center
    s = -C[2] / d[:, 2]
    X = C + s[:, None] * d
    col = _pattern(X) * exposure
    ok = (s > 0) & (np.abs(X[:, 0]) <= 1) & (np.abs(X[:, 1]) <= 1)
    col[~ok] = 0
    return np.clip(col + 0.5, 0, 255).astype(np.uint8).reshape(cam.height, cam.width, 3)[..., ::-1].copy()


def _plane_cameras(n=5, dist=None, w=320, h=240):
    cams = []
    for k in range(n):
        a = np.radians(-30 + 60 * k / max(1, n - 1))
        eye = np.array([1.6 * np.sin(a), -0.3, 1.6 * np.cos(a)])
        cams.append(Camera.look_at(eye, [0.1 * np.sin(3 * k), 0.0, 0.0], up=(0, 1, 0), width=w, height=h, f=300,
                                   dist=dist, name=f"v{k}"))
    return cams


@pytest.fixture(scope="module")
def plane():
    cams = _plane_cameras(5, dist=(-0.08, 0.01, 0, 0, 0))
    expo = [1.0, 0.8, 1.15, 0.9, 1.05]
    return _plane_mesh(), cams, [_photo(c, e) for c, e in zip(cams, expo)]


def _novel_camera(dist=None):
    return Camera.look_at([0.2, 0.25, 1.4], [0.05, 0.0, 0.0], up=(0, 1, 0), width=320, height=240, f=320,
                          dist=dist, name="novel")


# ----------------------------------------------------------------------------- plane: accuracy and structure
def test_plane_texture_matches_pattern_in_novel_view_with_distortion(plane):
    mesh, cams, photos = plane
    res = texture_mesh(mesh, cams, photos, TextureConfig(texel_scale=1.0, max_page=1024))
    rep = res.report
    assert rep["faces_dropped"] == 0 and res.mesh.n_faces == mesh.n_faces
    assert len(rep["views_undistorted"]) == 5
    cam = _novel_camera(dist=(0.05, 0, 0, 0, 0))
    m = heldout_metrics(res.mesh, cam, _photo(cam), ssim=False, face_mask=res.charts.face_chart >= 0)
    # different exposures (0.8–1.15) per photo: after view gains + leveling + blending the texture is
    # close to the pattern up to one global colour transform
    assert m["psnr_colour_fit"] >= 30.0, m
    assert all(w <= 1024 and h <= 1024 and (w & (w - 1)) == 0 and (h & (h - 1)) == 0
               for w, h in rep["packing"]["page_sizes"])
    g = np.asarray(rep["view_gains"]["gains"])[:, 1]
    expo = np.array([1.0, 0.8, 1.15, 0.9, 1.05])
    # the recovered gains undo the exposures (sRGB values are linear in the exposure here)
    assert np.allclose(g * expo / np.exp(np.log(g * expo).mean()), 1.0, atol=0.03), g


def test_mrf_lowers_the_energy_of_the_greedy_labelling(plane):
    mesh, cams, photos = plane
    views = prepare_views(cams, photos)
    vis = visibility(mesh, views)
    pairs, _ = face_adjacency(mesh.faces)
    labels, rep = select_views(vis, mesh, pairs, method="mrf", smoothness=0.3, mrf_data="gmi")
    D = _data_cost(vis, "gmi")
    greedy = np.where(vis.visible.any(1), D.argmin(1), -1)
    assert mrf_energy(labels, D, pairs, 0.3) < 0.8 * mrf_energy(greedy, D, pairs, 0.3)
    assert rep["energy"] < rep["energy_greedy"]
    g_seams = (greedy[pairs[:, 0]] != greedy[pairs[:, 1]]).sum()
    assert rep["seam_edges"] < 0.7 * g_seams
    assert (labels >= 0).sum() == vis.visible.any(1).sum()
    # the default data term (seed-000 cost) too
    lab_c, rep_c = select_views(vis, mesh, pairs, method="mrf")
    assert rep_c["data_term"] == "cost" and rep_c["energy"] < rep_c["energy_greedy"]
    for method in ("cost", "region"):
        lab, r = select_views(vis, mesh, pairs, method=method)
        assert (lab >= 0).sum() == vis.visible.any(1).sum(), method  # every visible face gets a view
        assert vis.visible[np.flatnonzero(lab >= 0), lab[lab >= 0]].all(), method
    _, r = select_views(vis, mesh, pairs, method="cost", cost_weights=(2, 0, 2))
    assert r["weights"] == [0.5, 0.0, 0.5]
    with pytest.raises(InputError, match="selection method"):
        select_views(vis, mesh, pairs, method="best")
    with pytest.raises(InputError, match="cost weights"):
        select_views(vis, mesh, pairs, method="cost", cost_weights=(0, 0, 0))


def test_degenerate_nonmanifold_and_blind_views_are_handled_and_reported(plane):
    mesh, cams, photos = plane
    V = np.vstack([mesh.vertices, [[0.05, 0.05, 0.3], [3.0, 3.0, 0.0]]])
    nv = len(mesh.vertices)
    e0, e1 = mesh.faces[0, 0], mesh.faces[0, 1]
    F = np.vstack([mesh.faces,
                   [[e0, e0, e1]],  # degenerate (repeated vertex)
                   [[e0, e1, nv]],  # a fin: third face on the edge e0–e1 (non-manifold)
                   [[nv + 1, nv + 1, nv + 1]]])  # a point-face far away
    bad = Mesh(V, F)
    away = Camera.look_at([0, 0, -3.0], [0, 0, -6.0], up=(0, 1, 0), width=160, height=120, f=150, name="away")
    res = texture_mesh(bad, cams[:3] + [away], photos[:3] + [np.zeros((120, 160, 3), np.uint8)],
                       TextureConfig(max_page=1024))
    rep = res.report
    assert rep["visibility"]["degenerate_faces"] >= 2
    assert rep["visibility"]["views_seeing_nothing"] == ["away"]
    assert rep["faces_dropped"] == 0 and res.mesh.n_faces == bad.n_faces
    assert rep["faces_filled"] >= 2
    assert np.isfinite(res.mesh.uvs).all() and (res.mesh.uvs >= 0).all() and (res.mesh.uvs <= 1).all()


def test_unseen_faces_are_filled_smoothly_from_the_rim():
    """Faces no photo sees were filled with the colour of the nearest seen face (18.6 RMS on this
    ramp: streaks). The harmonic fill blends from the whole rim: 4.9 RMS measured."""
    from photoreg.texture.bake import fill_colors

    n = 41
    xs, ys = np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n))
    V = np.stack([xs.ravel(), ys.ravel(), np.zeros(n * n)], 1)
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    F = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])
    cen = V[F].mean(1)
    truth = np.stack([255 * cen[:, 0], 255 * cen[:, 1], 128 + 100 * np.sin(3 * cen[:, 0])], 1).astype(np.float32)
    hole = np.hypot(cen[:, 0] - 0.5, cen[:, 1] - 0.5) < 0.25
    col = truth.copy()
    col[hole] = np.nan
    # an island (two faces of their own, seen by nothing) takes the global mean
    F2 = np.vstack([F, [[n * n, n * n + 1, n * n + 2], [n * n + 1, n * n + 3, n * n + 2]]])
    col2 = np.vstack([col, np.full((2, 3), np.nan, np.float32)])
    pairs, _ = face_adjacency(F2)
    out = fill_colors(col2, pairs)
    assert out.dtype == np.float32 and np.isfinite(out).all()
    assert np.array_equal(out[:len(F)][~hole], truth[~hole])  # seen faces keep their colour
    rms = float(np.sqrt(np.mean((out[:len(F)][hole] - truth[hole]) ** 2)))
    assert rms < 7.0, rms
    assert np.allclose(out[len(F):], np.nanmean(col, axis=0), atol=1e-3)


def test_filled_faces_shade_smoothly_across_their_edges(plane):
    """A strip hanging below the plane's far edge, hidden from every photo, is filled from the plane's
    colours. Each filled face used to be one flat colour (jumps at every edge); its corners now carry
    vertex colours interpolated over the face, so two filled faces agree on their shared edge (measured:
    largest jump at an edge midpoint 0.25 grey levels; 11 at the 95th percentile with flat faces)."""
    from photoreg.texture.metrics import sample_texture

    mesh, cams, photos = plane
    n = 40
    V = mesh.vertices
    edge = np.flatnonzero(np.isclose(V[:, 1], 1.0))
    edge = edge[np.argsort(V[edge, 0])]
    rows = [edge]
    Vs = [V]
    for k in range(1, 6):  # five rows of vertices below the edge, 0.1 m apart
        Vs.append(np.stack([V[edge, 0], np.ones(n + 1), np.full(n + 1, -0.1 * k)], 1))
        rows.append(len(V) + (k - 1) * (n + 1) + np.arange(n + 1))
    Fs = [mesh.faces]
    for r0, r1 in zip(rows[:-1], rows[1:]):
        Fs += [np.stack([r0[:-1], r1[:-1], r1[1:]], 1), np.stack([r0[:-1], r1[1:], r0[1:]], 1)]
    strip = Mesh(np.vstack(Vs), np.vstack(Fs))
    res = texture_mesh(strip, cams, photos, TextureConfig(max_page=1024))
    filled = np.flatnonzero(res.charts.face_chart < 0)
    assert len(filled) >= 2 * n * 5  # the strip
    pairs, shared = face_adjacency(strip.faces)
    both = np.isin(pairs[:, 0], filled) & np.isin(pairs[:, 1], filled)
    pairs, shared = pairs[both], shared[both]

    def bary_of(faces, verts):  # barycentric coordinates of the midpoint of edge (a, b) in each face
        out = np.zeros((len(faces), 3))
        for k in range(3):
            out[:, k] = 0.5 * ((strip.faces[faces, k] == verts[:, 0]) | (strip.faces[faces, k] == verts[:, 1]))
        return out

    s0 = sample_texture(res.mesh, pairs[:, 0], bary_of(pairs[:, 0], shared))
    s1 = sample_texture(res.mesh, pairs[:, 1], bary_of(pairs[:, 1], shared))
    jump = np.abs(s0 - s1).max(1)
    inner = sample_texture(res.mesh, filled, np.full((len(filled), 3), 1 / 3))
    assert inner.std(0).max() > 5  # the fill varies along the strip (the plane's colours), it is not flat grey
    assert np.percentile(jump, 95) < 2.0 and jump.max() < 4.0, (np.percentile(jump, 95), jump.max())


def _assert_inside_pages_without_overlap(ch, pk):
    """Every chart's rectangle lies inside its page, and no two overlap."""
    for p, (w, h) in enumerate(pk.page_sizes):
        occ = np.zeros((h, w), np.int32)
        for c in np.flatnonzero(pk.chart_page == p):
            x, y = pk.chart_offset[c]
            cw, chh = ch.bbox[c, 2] - ch.bbox[c, 0], ch.bbox[c, 3] - ch.bbox[c, 1]
            assert x + cw <= w and y + chh <= h
            occ[y:y + chh, x:x + cw] += 1
        assert occ.max() <= 1


def _round_robin_charts(mesh, cams, photos, padding: int):
    """(charts, labels, visibility): faces labelled with the cameras in turn (-1 where that one does not see the
    face), so many small charts."""
    views = prepare_views(cams, photos)
    vis = visibility(mesh, views)
    pairs, _ = face_adjacency(mesh.faces)
    labels = np.arange(mesh.n_faces) % len(cams)
    labels[~vis.visible[np.arange(mesh.n_faces), labels]] = -1
    return build_charts(mesh, labels, views.cameras, pairs, scale=1.0, padding=padding), labels, vis


def test_packing_respects_page_limit_and_lowers_texel_scale(plane):
    mesh, cams, photos = plane
    res = texture_mesh(mesh, cams, photos, TextureConfig(max_page=256, blend=False))
    rep = res.report
    assert rep["texel_scale"] < 1.0  # the 320 px charts cannot fit 256² pages at one texel per pixel
    assert all(w <= 256 and h <= 256 for w, h in rep["packing"]["page_sizes"])
    # many small charts into small pages: several pages, rectangles never overlap
    ch, _, _ = _round_robin_charts(mesh, cams, photos, padding=2)
    pk = pack_charts(ch, max_page=256)
    assert pk.report["pages"] > 1
    _assert_inside_pages_without_overlap(ch, pk)
    with pytest.raises(InputError, match="power of two"):
        pack_charts(ch, max_page=1000)


def test_charts_over_four_pages_of_area_pack_and_large_scales_drop_until_charts_fit(plane):
    mesh, cams, photos = plane
    # every chart fits a 256² page but together they exceed 4 pages of area: the first candidate page side was
    # above max_page, none was tried, and pack_charts failed with a TypeError
    ch, labels, vis = _round_robin_charts(mesh, cams, photos, padding=8)
    assert (ch.bbox[:, 2:] - ch.bbox[:, :2]).max() <= 256 and ch.report["chart_texels"] > 4 * 256 ** 2
    pk = pack_charts(ch, max_page=256, merge=False)
    assert pk.report["pages"] >= 5 and all(w <= 256 and h <= 256 for w, h in pk.page_sizes)
    _assert_inside_pages_without_overlap(ch, pk)
    res = texture_mesh(mesh, cams, photos, TextureConfig(max_page=256, padding=8, blend=False, level=False),
                       labels=labels, vis=vis)
    assert res.report["packing"]["pages"] >= 5
    # a texel scale of 4 (1280 px charts): lowered until every chart fits a 256² page (eight steps of 0.9 left
    # charts of 465 texels and an error)
    for sel in ("cost", "region"):
        res = texture_mesh(mesh, cams, photos, TextureConfig(max_page=256, texel_scale=4.0, blend=False,
                                                             level=False, selection=sel), vis=vis)
        assert 0.5 < res.report["texel_scale"] < 4.0
        assert (res.charts.bbox[:, 2:] - res.charts.bbox[:, :2]).max() <= 256
        assert all(w <= 256 and h <= 256 for w, h in res.report["packing"]["page_sizes"])


def test_manual_uv_edit_moves_uvs_with_falloff(plane):
    mesh, cams, photos = plane
    base = texture_mesh(mesh, cams, photos, TextureConfig(max_page=1024, blend=False, level=False))
    lab = base.labels
    f0 = int(np.flatnonzero(lab >= 0)[len(lab) // 2])
    view = cams[lab[f0]].name
    p = mesh.vertices[mesh.faces[f0, 0]]
    edit = {"point": p.tolist(), "radius": 0.3, "pixels": [3.0, -2.0], "view": view}
    ed = texture_mesh(mesh, cams, photos, TextureConfig(max_page=1024, blend=False, level=False, uv_edits=[edit]))
    assert np.array_equal(ed.labels, lab)

    def texel(res, f, k):
        mi = res.mesh.face_material[f]
        h, w = res.mesh.textures[mi].shape[:2]
        uv = res.mesh.uvs[res.mesh.face_uvs[f, k]]
        return np.array([uv[0] * w, (1 - uv[1]) * h])

    def chart_origin(res, f):
        c = res.charts.face_chart[f]
        return res.packing.chart_offset[c] - res.charts.bbox[c, :2]

    # position of the corner in its view's frame = texel - chart origin
    d0 = (texel(ed, f0, 0) - chart_origin(ed, f0)) - (texel(base, f0, 0) - chart_origin(base, f0))
    assert np.allclose(d0, [3.0, -2.0], atol=1e-6)
    far = np.flatnonzero((np.linalg.norm(mesh.vertices[mesh.faces[:, 0]] - p, axis=1) > 0.35) & (lab >= 0))[:50]
    for f in far:
        d = (texel(ed, f, 0) - chart_origin(ed, f)) - (texel(base, f, 0) - chart_origin(base, f))
        assert np.allclose(d, 0, atol=1e-6)


def test_automatic_misalignment_correction_lowers_seam_score():
    """Cameras perturbed by ~1 px-equivalent (alternate ±1 px yaw): the correction along seams
    measurably lowers the seam score of the texture (blending off, to look at the raw seams)."""
    mesh = _plane_mesh(30)
    true = _plane_cameras(5, w=400, h=300)
    photos = [_photo(c) for c in true]
    from photoreg.camera import rotation_from_rvec

    pert = []
    for k, c in enumerate(true):
        ang = (1.0 if k % 2 else -1.0) * 1.2 / c.fx  # ±1.2 px at the image centre
        R = rotation_from_rvec([0.0, ang, 0.0]) @ c.R
        pert.append(c.with_center(R, c.center))
    cfg = dict(max_page=2048, blend=False, level=False, smoothness=0.05)
    off = texture_mesh(mesh, pert, photos, TextureConfig(**cfg))
    on = texture_mesh(mesh, pert, photos, TextureConfig(adjust=True, **cfg))
    assert on.report["adjust"]["accepted"] > 20
    assert 0.5 < on.report["adjust"]["median_shift_px"] < 5.0
    assert on.report["seams"]["seam_score"] < 0.9 * off.report["seams"]["seam_score"], \
        (on.report["seams"], off.report["seams"])


def test_obj_and_glb_load_in_trimesh_and_open3d(plane, tmp_path):
    import open3d as o3d
    import trimesh

    mesh, cams, photos = plane
    res = texture_mesh(mesh, cams, photos, TextureConfig(max_page=1024, blend=False))
    obj = export_obj(res.mesh, tmp_path / "m.obj")
    glb = export_glb(res.mesh, tmp_path / "m.glb")
    t = trimesh.load(obj, process=False, force="mesh")
    assert len(t.faces) == mesh.n_faces and t.visual.uv is not None
    g = trimesh.load(glb, force="mesh", process=False)
    assert len(g.faces) == mesh.n_faces
    assert g.visual.material.baseColorTexture is not None
    # the GLB keeps positions (node translation applied), turned from the scan's z up to glTF's +y up (it lay on
    # its side in viewers), and texture coordinates
    from photoreg.texture.export import Z_UP_TO_GLTF

    up = mesh.vertices @ Z_UP_TO_GLTF.T
    assert np.allclose(np.sort(g.vertices, axis=0)[[0, -1]], np.sort(up, axis=0)[[0, -1]], atol=1e-5)
    assert np.allclose(Z_UP_TO_GLTF @ [0, 0, 1], [0, 1, 0]) and np.isclose(np.linalg.det(Z_UP_TO_GLTF), 1.0)
    flat = export_glb(res.mesh, tmp_path / "z.glb", z_up=False)
    gz = trimesh.load(flat, force="mesh", process=False)
    assert np.allclose(np.sort(gz.vertices, axis=0)[[0, -1]], np.sort(mesh.vertices, axis=0)[[0, -1]], atol=1e-5)
    o = o3d.io.read_triangle_mesh(str(obj), True)
    assert len(o.triangles) == mesh.n_faces and o.has_triangle_uvs() and o.has_textures()
    og = o3d.io.read_triangle_model(str(glb))
    assert sum(len(m.mesh.triangles) for m in og.meshes) == mesh.n_faces
    # GLB structure: header, 4-byte aligned chunks, buffer views inside the buffer
    b = glb.read_bytes()
    magic, ver, total = np.frombuffer(b[:12], "<u4")
    assert magic == 0x46546C67 and ver == 2 and total == len(b)
    jl = int(np.frombuffer(b[12:16], "<u4")[0])
    js = json.loads(b[20:20 + jl])
    blen = js["buffers"][0]["byteLength"]
    assert all(v["byteOffset"] + v["byteLength"] <= blen and v["byteOffset"] % 4 == 0 for v in js["bufferViews"])


def test_obj_and_glb_keep_the_mesh_vertex_normals(plane, tmp_path):
    import open3d as o3d
    import trimesh

    from photoreg.mesh import read_mesh
    from photoreg.texture.export import Z_UP_TO_GLTF

    mesh, cams, photos = plane
    mesh = mesh.copy()
    # normals of a dome over the plane (smooth shading differs from the flat face normal), not unit length as stored
    n = np.column_stack([0.4 * mesh.vertices[:, 0], 0.4 * mesh.vertices[:, 1], np.ones(mesh.n_vertices)]) * 3.0
    mesh.normals = n
    unit = n / np.linalg.norm(n, axis=1, keepdims=True)
    res = texture_mesh(mesh, cams, photos, TextureConfig(max_page=1024, blend=False))
    obj = export_obj(res.mesh, tmp_path / "m.obj")
    text = obj.read_text().splitlines()
    assert sum(ln.startswith("vn ") for ln in text) == mesh.n_vertices
    f = next(ln for ln in text if ln.startswith("f "))
    assert all(len(c.split("/")) == 3 and c.split("/")[0] == c.split("/")[2] for c in f.split()[1:])
    back = read_mesh(obj)  # the project's reader: same faces, uvs and normals
    assert back.n_faces == mesh.n_faces and back.uvs is not None
    assert np.allclose(back.normals, unit, atol=1e-6)
    sc = trimesh.load(obj, process=False)  # a scene of one mesh per material (force="mesh" drops the normals)
    parts = list(sc.geometry.values()) if isinstance(sc, trimesh.Scene) else [sc]
    assert sum(len(t.faces) for t in parts) == mesh.n_faces
    for t in parts:
        near = np.argmin(((t.vertices[:, None, :2] - mesh.vertices[None, :, :2]) ** 2).sum(-1), axis=1)
        assert np.allclose(t.vertex_normals, unit[near], atol=1e-5)
    o = o3d.io.read_triangle_mesh(str(obj), True)
    assert o.has_vertex_normals() and len(o.triangles) == mesh.n_faces
    on = np.asarray(o.vertex_normals)
    near = np.argmin(((np.asarray(o.vertices)[:, None, :2] - mesh.vertices[None, :, :2]) ** 2).sum(-1), axis=1)
    assert np.allclose(on, unit[near], atol=1e-5)
    # GLB: a NORMAL accessor (float32 VEC3, one per POSITION) in every primitive, unit, turned z up → y up
    glb = export_glb(res.mesh, tmp_path / "m.glb")
    b = glb.read_bytes()
    jl = int(np.frombuffer(b[12:16], "<u4")[0])
    js = json.loads(b[20:20 + jl])
    binb = b[20 + jl + 8:]
    blen = js["buffers"][0]["byteLength"]
    assert len(binb) >= blen
    for prim in js["meshes"][0]["primitives"]:
        assert set(prim["attributes"]) == {"POSITION", "TEXCOORD_0", "NORMAL"}
    acc = js["accessors"]
    pa, na = acc[prim["attributes"]["POSITION"]], acc[prim["attributes"]["NORMAL"]]
    assert na["componentType"] == 5126 and na["type"] == "VEC3" and na["count"] == pa["count"]
    assert "min" in pa and "max" in pa
    for a in acc:
        v = js["bufferViews"][a["bufferView"]]
        size = {"VEC3": 12, "VEC2": 8, "SCALAR": 4}[a["type"]]
        assert v["byteOffset"] + v["byteLength"] <= blen and a["count"] * size <= v["byteLength"]
    def arr(a):
        v = js["bufferViews"][a["bufferView"]]
        return np.frombuffer(binb[v["byteOffset"]:v["byteOffset"] + v["byteLength"]], "<f4").reshape(-1, 3)
    pos = arr(pa).astype(float) + js["nodes"][0]["translation"]
    nrm = arr(na).astype(float)
    assert np.allclose(np.linalg.norm(nrm, axis=1), 1, atol=1e-6)
    src = pos @ Z_UP_TO_GLTF  # back to the scan frame
    near = np.argmin(((src[:, None, :2] - mesh.vertices[None, :, :2]) ** 2).sum(-1), axis=1)
    assert np.allclose(nrm, unit[near] @ Z_UP_TO_GLTF.T, atol=1e-5)
    g = trimesh.load(glb, force="mesh", process=False)
    assert len(g.faces) == mesh.n_faces
    og = o3d.io.read_triangle_model(str(glb))
    assert all(m.mesh.has_vertex_normals() for m in og.meshes)


def test_cli_texture_json_cameras(plane, tmp_path, caplog):
    mesh, cams, photos = plane
    from photoreg.cli import main
    from photoreg.mesh import write_mesh

    write_mesh(tmp_path / "mesh.ply", mesh)
    (tmp_path / "images").mkdir()
    for c, p in zip(cams, photos):
        cv2.imwrite(str(tmp_path / "images" / f"{c.name}.png"), p)
    (tmp_path / "cameras.json").write_text(json.dumps([c.to_dict() for c in cams]))
    assert main(["-q", "texture", str(tmp_path), "--max-page", "1024", "--holdout", "v2"]) == 0
    rep = json.loads((tmp_path / "texture" / "report.json").read_text())
    assert rep["views"] == 4 and rep["heldout"]["psnr_colour_fit"] > 25
    assert (tmp_path / "texture" / "model.obj").is_file() and (tmp_path / "texture" / "model.glb").is_file()
    assert not list((tmp_path / "texture").glob(".tmp*"))
    assert main(["-q", "texture", "--mesh", str(tmp_path / "mesh.ply")]) == 2  # incomplete arguments
    # a folder in the way of one output file: none of the set is written (the OBJ and pages without their MTL
    # were, file by file), and the message names it
    blocked = tmp_path / "blocked"
    (blocked / "model.glb").mkdir(parents=True)
    args = ["texture", "--mesh", str(tmp_path / "mesh.ply"), "--cameras", str(tmp_path / "cameras.json"),
            "--images", str(tmp_path / "images"), "--max-page", "512", "--out", str(blocked)]
    assert main(args) == 2
    assert sorted(p.name for p in blocked.iterdir()) == ["model.glb"]
    with pytest.raises(SystemExit) as e:  # --name with folders wrote outside --out
        main(args + ["--name", "../escaped"])
    assert e.value.code == 2 and not (tmp_path / "escaped.obj").exists()
    # cameras naming images in a sub-folder (Bundler's list.txt: undistorted/…) the --images folder lacks: the
    # images of the same name are used, with a warning (they were used silently, though an undistorted copy has
    # other cameras); where the sub-folder is there, no warning
    import logging

    (tmp_path / "cameras_sub.json").write_text(json.dumps([c.copy(name=f"undistorted/{c.name}.png").to_dict()
                                                           for c in cams]))
    sub = ["-q", "texture", "--mesh", str(tmp_path / "mesh.ply"), "--cameras", str(tmp_path / "cameras_sub.json"),
           "--max-page", "512", "--no-glb"]
    with caplog.at_level(logging.WARNING):
        assert main(sub + ["--images", str(tmp_path / "images"), "--out", str(tmp_path / "t_sub")]) == 0
    assert f"{len(cams)} camera(s) name an image in a sub-folder" in caplog.text, caplog.text
    caplog.clear()
    shutil.copytree(tmp_path / "images", tmp_path / "set" / "undistorted")
    with caplog.at_level(logging.WARNING):
        assert main(sub + ["--images", str(tmp_path / "set"), "--out", str(tmp_path / "t_set")]) == 0
    assert "name an image in a sub-folder" not in caplog.text


def test_single_view_texture_prints_no_seams_and_writes_strict_json(plane, tmp_path, capsys):
    mesh, cams, photos = plane
    from photoreg.cli import main
    from photoreg.mesh import write_mesh

    write_mesh(tmp_path / "mesh.ply", mesh)
    (tmp_path / "images").mkdir()
    cv2.imwrite(str(tmp_path / "images" / "v2.png"), photos[2])
    (tmp_path / "cameras.json").write_text(json.dumps([cams[2].to_dict()]))
    out = tmp_path / "out"
    assert main(["texture", "--mesh", str(tmp_path / "mesh.ply"), "--cameras", str(tmp_path / "cameras.json"),
                 "--images", str(tmp_path / "images"), "--max-page", "1024", "--no-glb", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "no seams (one view)" in printed and "nan" not in printed.lower(), printed
    text = (out / "report.json").read_text()
    assert "NaN" not in text
    rep = json.loads(text, parse_constant=lambda c: pytest.fail(f"report.json holds {c}"))
    assert rep["views"] == 1 and rep["seams"]["seam_score"] is None and rep["seams"]["seam_edges"] == 0


def test_no_view_sees_any_face_is_an_input_error_leaving_no_output(plane, tmp_path):
    """A mesh whose faces all turn away from the photos (or cameras looking elsewhere) was an IndexError in
    bake.face_colors; now an InputError naming the mesh file and what to check, and nothing is written."""
    mesh, cams, photos = plane
    from photoreg.cli import main
    from photoreg.mesh import read_mesh, write_mesh
    from photoreg.texture import texture_mesh

    flipped = tmp_path / "backfacing.ply"
    write_mesh(flipped, Mesh(mesh.vertices, mesh.faces[:, ::-1]))
    with pytest.raises(InputError, match="no photo sees any face of the mesh.*face orientation") as e:
        texture_mesh(read_mesh(flipped), cams[:2], photos[:2])
    assert e.value.path == str(flipped)
    (tmp_path / "images").mkdir()
    for c, p in zip(cams[:2], photos[:2]):
        cv2.imwrite(str(tmp_path / "images" / f"{c.name}.png"), p)
    (tmp_path / "cameras.json").write_text(json.dumps([c.to_dict() for c in cams[:2]]))
    out = tmp_path / "out"
    assert main(["-q", "texture", "--mesh", str(flipped), "--cameras", str(tmp_path / "cameras.json"),
                 "--images", str(tmp_path / "images"), "--out", str(out)]) == 2
    assert not out.exists()


# ----------------------------------------------------------------------------- synthetic grotto
@pytest.fixture(scope="module")
def grotto():
    from photoreg.synthetic import make_grotto

    return make_grotto(0, n_photos=7, scale=0.3, scan_step_deg=3.0, texel_size=0.006, mesh_spacing=0.08)


def test_grotto_textured_render_matches_ground_truth_render(grotto):
    sc = grotto
    ho = 3
    cams = [c for i, c in enumerate(sc.cameras) if i != ho]
    ims = [p for i, p in enumerate(sc.photos) if i != ho]
    res = texture_mesh(sc.mesh, cams, ims)
    assert res.report["faces_dropped"] == 0
    prm = {k: v for k, v in sc.photo_params[ho].items() if k in ("exposure", "white_balance")}
    gt = sc.render_photo(sc.cameras[ho], noise=0, vignetting=0, jpeg_quality=None, **prm)
    m = heldout_metrics(res.mesh, sc.cameras[ho], gt, ssim=False, face_mask=res.charts.face_chart >= 0)
    assert m["psnr_colour_fit"] >= 30.0, m
    assert m["eval_pixels"] > 0.3 * gt.shape[0] * gt.shape[1]


# ----------------------------------------------------------------------------- real: OpenMVS Sceaux
@pytest.fixture(scope="module")
def sceaux(shared_data):
    from photoreg.formats.openmvs import mvs_cameras, read_mvs
    from photoreg.mesh import read_mesh

    d = shared_data / "texturing" / "openmvs_sceaux"
    if not d.is_dir():
        pytest.skip("Sceaux data not found")
    scene = read_mvs(d / "scene.mvs")
    cams = mvs_cameras(scene)
    return d, scene, cams, read_mesh(d / "scene_mesh.ply")


def test_openmvs_reader_matches_reference_and_projects_the_mesh(sceaux, tmp_path):
    d, scene, cams, mesh = sceaux
    assert scene.version == 3 and len(cams) == 11
    assert cams[0].width == 2832 and cams[0].height == 2128
    sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "shared" / "tools"))
    ref_mod = pytest.importorskip("read_openmvs")
    ref = ref_mod.load_mvs(str(d / "scene.mvs"), read_points=False)
    for i, c in enumerate(cams):
        rc = ref_mod.image_camera(ref, i)
        assert np.allclose(rc["K"], c.K) and np.allclose(rc["R"], c.R) and np.allclose(rc["t"], c.t)
    uv = cams[5].project(mesh.vertices)
    inside = cams[5].in_image(uv)
    assert inside.mean() > 0.8
    from photoreg.formats.openmvs import read_mvs

    bad = d.parent / "nonexistent.mvs"
    with pytest.raises(InputError):
        read_mvs(bad)
    from photoreg.commands.texture import _image_path, load_cameras

    trunc = tmp_path / "t.mvs"
    trunc.write_bytes((d / "scene.mvs").read_bytes()[:300])
    with pytest.raises(InputError, match="truncated"):
        read_mvs(trunc)

    cl = load_cameras(d / "scene.mvs")
    assert [c.name for c in cl] == [c.name for c in cams]
    assert _image_path(d / "images", "00010.jpg") is None and _image_path(d / "images", "00003.png") is not None


def test_sceaux_quarter_scale_heldout_agrees_with_reference_tool(sceaux, tmp_path):
    d, scene, cams, mesh = sceaux
    s = 0.25
    cams = [c for c in cams if (d / "images" / c.name).is_file()]
    ho = next(c for c in cams if c.name == "00005.jpg")
    train = [c for c in cams if c is not ho]
    ims = [cv2.resize(cv2.imread(str(d / "images" / c.name)), None, fx=s, fy=s, interpolation=cv2.INTER_AREA)
           for c in train]
    res = texture_mesh(mesh, [c.scaled(s) for c in train], ims, TextureConfig(selection="cost"))
    assert res.report["faces_dropped"] == 0 and res.report["views"] == 9
    photo = cv2.imread(str(d / "images" / "00005.jpg"))
    ours = heldout_metrics(res.mesh, ho, photo, roi=ROI_00005, scale=s, ssim=False)
    obj = export_obj(res.mesh, tmp_path / "m.obj")
    tool = Path(__file__).resolve().parents[2] / "shared" / "tools" / "heldout_psnr.py"
    if not tool.is_file():
        pytest.skip("reference tool not found")
    (tmp_path / "cam.json").write_text(json.dumps({"K": ho.K.tolist(), "R": ho.R.tolist(), "t": ho.t.tolist(),
                                                   "width": ho.width, "height": ho.height}))
    subprocess.run([sys.executable, str(tool), "--obj", str(obj), "--cam", str(tmp_path / "cam.json"), "--image",
                    str(d / "images" / "00005.jpg"), "--out", str(tmp_path / "ref"), "--scale", str(s), "--roi",
                    *map(str, ROI_00005)], check=True, capture_output=True)
    ref = json.loads((tmp_path / "ref" / "metrics.json").read_text())
    assert abs(ours["psnr_colour_fit"] - ref["psnr_colour_fit"]) < 0.1, (ours, ref)
    assert abs(ours["psnr_raw"] - ref["psnr_raw"]) < 0.1
    # the castle front, colour-fitted, is well above the constant-colour floor
    assert ours["psnr_colour_fit"] > ours["baseline_constant_colour_psnr"] + 3.0, ours


def test_grotto_misalignment_correction_with_perturbed_cameras(grotto):
    """Cameras rotated by 1 px-equivalent (random axis in the image plane): the automatic
    correction lowers the seam score (raw seams: blending off)."""
    from photoreg.camera import rotation_from_rvec

    sc = grotto
    rng = np.random.default_rng(1)
    pert = []
    for c in sc.cameras:
        ax = rng.normal(size=3)
        ax[2] = 0
        pert.append(c.with_center(rotation_from_rvec(ax / np.linalg.norm(ax) / c.fx) @ c.R, c.center))
    off = texture_mesh(sc.mesh, pert, sc.photos, TextureConfig(blend=False))
    on = texture_mesh(sc.mesh, pert, sc.photos, TextureConfig(blend=False, adjust=True))
    assert 0.3 < on.report["adjust"]["median_shift_px"] < 3.0
    assert on.report["seams"]["seam_score"] < 0.97 * off.report["seams"]["seam_score"], \
        (on.report["seams"], off.report["seams"])

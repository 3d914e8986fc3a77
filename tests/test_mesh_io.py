"""Mesh model: PLY / OBJ round trips, attributes, textures, errors."""

from __future__ import annotations

import numpy as np
import pytest

from photoreg.errors import InputError
from photoreg.mesh import Mesh, read_mesh, write_mesh


def _mesh(rng, n=50, offset=(4.5e5, 5.3e6, 312.0)):
    v = rng.uniform(-5, 5, (n, 3)) + np.asarray(offset)
    f = rng.integers(0, n, (2 * n, 3))
    return Mesh(v, f, normals=rng.normal(size=(n, 3)), colors=rng.integers(0, 256, (n, 3)),
                attributes={"intensity": rng.uniform(0, 1, n)})


def _textured(rng, pages=((16, 32), (8, 8))):
    """A mesh with one UV triple per face corner and texture pages of the given sizes (faces spread over them)."""
    m = _mesh(rng)
    m.uvs = rng.uniform(0, 1, (3 * m.n_faces, 2))
    m.face_uvs = np.arange(3 * m.n_faces).reshape(-1, 3)
    m.face_material = rng.integers(0, len(pages), m.n_faces)
    m.textures = [rng.integers(0, 256, (h, w, 3), dtype=np.uint8) for h, w in pages]
    return m


@pytest.mark.parametrize("binary", [True, False])
def test_ply_round_trip_keeps_float64_and_attributes(tmp_path, binary):
    rng = np.random.default_rng(0)
    m = _mesh(rng)
    p = tmp_path / "m.ply"
    write_mesh(p, m, binary=binary)
    r = read_mesh(p)
    assert np.array_equal(r.vertices, m.vertices)  # georeferenced coordinates survive exactly
    assert np.array_equal(r.faces, m.faces)
    assert np.array_equal(r.colors, m.colors)
    assert np.allclose(r.normals, m.normals, atol=1e-6)
    assert np.allclose(r.attributes["intensity"], m.attributes["intensity"], atol=1e-7)
    assert not list(tmp_path.glob(".*tmp*"))  # no temporary left behind


def test_obj_round_trip_with_texture_pages(tmp_path):
    rng = np.random.default_rng(1)
    m = _textured(rng)
    p = tmp_path / "tex" / "model.obj"
    write_mesh(p, m)
    assert (tmp_path / "tex" / "model.mtl").is_file()
    r = read_mesh(p)
    assert np.array_equal(r.vertices, m.vertices)
    # faces are regrouped by material on write: compare as sets of (face, uv, material)
    key = {(tuple(f), tuple(np.round(m.uvs[t].ravel(), 5)), k)
           for f, t, k in zip(m.faces, m.face_uvs, m.face_material)}
    key2 = {(tuple(f), tuple(np.round(r.uvs[t].ravel(), 5)), k)
            for f, t, k in zip(r.faces, r.face_uvs, r.face_material)}
    assert key == key2
    assert np.array_equal(r.textures[0], m.textures[0]) and np.array_equal(r.textures[1], m.textures[1])


def test_obj_missing_or_damaged_texture_is_a_warning_and_the_mesh_reads_without_textures(tmp_path, caplog):
    """A texture image named by the MTL that was missing or unreadable became a None page, silently (a truncated
    PNG decoded half grey). Now each is a warning naming the MTL, its line, the material and the image, and the
    mesh is read with its geometry and UVs but no textures (the commands that read meshes use the geometry)."""
    import logging

    rng = np.random.default_rng(2)
    m = _textured(rng)
    p = tmp_path / "model.obj"
    write_mesh(p, m)
    mtl = tmp_path / "model.mtl"
    lines = mtl.read_text().splitlines()
    pages = [ln.split()[-1] for ln in lines if ln.startswith("map_Kd")]
    map_line = next(i for i, ln in enumerate(lines, 1) if ln.startswith("map_Kd") and ln.endswith(pages[1]))
    png = tmp_path / pages[1]
    data = png.read_bytes()
    for damage, why in ((lambda: png.unlink(), "not found"), (lambda: png.write_bytes(data[:-20]), "truncated")):
        png.write_bytes(data)
        damage()
        caplog.clear()
        with caplog.at_level(logging.WARNING):
            r = read_mesh(p)
        assert r.textures == [] and np.array_equal(r.vertices, m.vertices) and r.uvs is not None
        assert f"{mtl}: line {map_line}: map_Kd of material" in caplog.text and str(png) in caplog.text
        assert why in caplog.text and "read without its textures" in caplog.text
    mtl.unlink()
    caplog.clear()
    with caplog.at_level(logging.WARNING):
        assert read_mesh(p).textures == []
    assert f"{p}: line 2: mtllib {mtl}: not found" in caplog.text and "read without its textures" in caplog.text


def test_obj_material_with_only_a_kd_colour_is_a_page_of_that_colour(tmp_path, caplog):
    """A material with a ``Kd`` colour and no ``map_Kd`` gave a None page: writing the mesh again (texture export)
    failed inside OpenCV ('img data type = object'). Now it is a 1×1 page of the colour, so the OBJ and GLB writers
    take it; a material with neither (or one the MTL lacks) leaves the mesh untextured, with a warning where other
    materials had pages."""
    import logging

    from photoreg.texture.export import export_glb

    rng = np.random.default_rng(4)
    m = _textured(rng)
    p = tmp_path / "model.obj"
    write_mesh(p, m)
    mtl = tmp_path / "model.mtl"
    text = mtl.read_text()
    mtl.write_text(text.replace("Kd 1 1 1\n", "Kd 0.8 0.1 0.1\n", 1).replace("map_Kd model_0.png\n", "", 1))
    r = read_mesh(p)
    assert len(r.textures) == 2 and r.textures[0].shape == (1, 1, 3) and r.textures[0].ravel().tolist() == [204, 26, 26]
    assert np.array_equal(r.textures[1], m.textures[1]) and np.array_equal(r.face_material, np.sort(m.face_material))
    out = tmp_path / "again" / "model.obj"
    write_mesh(out, r)
    back = read_mesh(out)
    assert back.textures[0].ravel().tolist() == [204, 26, 26] and np.array_equal(back.textures[1], m.textures[1])
    export_glb(r, tmp_path / "model.glb")
    assert (tmp_path / "model.glb").stat().st_size > 0
    mtl.write_text(text.replace("map_Kd model_0.png\n", "", 1).replace("Kd 1 1 1\n", "", 1))
    caplog.clear()
    with caplog.at_level(logging.WARNING):
        r = read_mesh(p)
    assert r.textures == [] and r.uvs is not None and "'material_0' have no map_Kd or Kd colour" in caplog.text
    write_mesh(tmp_path / "plain.obj", r)  # untextured: geometry only
    assert read_mesh(tmp_path / "plain.obj").n_faces == m.n_faces


def test_obj_texture_names_with_spaces_and_map_options(tmp_path):
    """``map_Kd`` took its last token as the file: 'my texture.png' (and a name after options such as
    '-s 1 1 1') lost its first part and the page was missing. The options are skipped and the rest is the name."""
    rng = np.random.default_rng(3)
    m = _textured(rng, pages=((16, 32),))
    page = m.textures[0]
    p = tmp_path / "model.obj"
    write_mesh(p, m)
    mtl = tmp_path / "model.mtl"
    old = next(ln.split()[-1] for ln in mtl.read_text().splitlines() if ln.startswith("map_Kd"))
    (tmp_path / old).rename(tmp_path / "my texture page.png")
    mtl.write_text("\n".join(("map_Kd -s 1 1 1 -o 0 0 0 my texture page.png" if ln.startswith("map_Kd") else ln)
                             for ln in mtl.read_text().splitlines()) + "\n")
    r = read_mesh(p)
    assert len(r.textures) == 1 and np.array_equal(r.textures[0], page)


def test_obj_polygons_are_triangulated(tmp_path):
    p = tmp_path / "quad.obj"
    p.write_text("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nf 1 2 3 4\nf -4 -3 -2\n")
    m = read_mesh(p)
    assert m.faces.tolist() == [[0, 1, 2], [0, 2, 3], [0, 1, 2]]
    assert m.face_areas().sum() == pytest.approx(1.5)


def test_normals_point_outward_on_a_box():
    import open3d as o3d

    box = o3d.geometry.TriangleMesh.create_box(1, 2, 3)
    m = Mesh.from_open3d(box)
    centre = m.vertices.mean(axis=0)
    fc = m.vertices[m.faces].mean(axis=1)
    assert (np.einsum("ij,ij->i", m.face_normals(), fc - centre) > 0).all()
    assert m.face_areas().sum() == pytest.approx(2 * (1 * 2 + 2 * 3 + 1 * 3))


def test_bad_meshes_raise_input_error(tmp_path):
    with pytest.raises(InputError, match="out of range"):
        Mesh(np.zeros((3, 3)), [[0, 1, 3]])
    bad = tmp_path / "bad.obj"
    bad.write_text("v 0 0 0\nv 1 x 0\n")
    with pytest.raises(InputError, match="bad.obj.*line 2"):
        read_mesh(bad)
    junk = tmp_path / "junk.ply"
    junk.write_bytes(b"ply\nformat nonsense\n")
    with pytest.raises(InputError, match="junk.ply"):
        read_mesh(junk)
    other = tmp_path / "mesh.stl"
    other.write_text("solid x\n")
    with pytest.raises(InputError, match="unsupported"):
        read_mesh(other)


@pytest.mark.parametrize("suffix, field", [(".ply", "vertex.y"), (".obj", "v")])
def test_non_finite_vertices_are_refused_naming_the_file_and_field(tmp_path, suffix, field):
    """A NaN vertex made texturing crash (IndexError in bake.face_colors: every face unseen); the reader refuses
    it, saying how many vertices and faces are affected."""
    v = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [1, np.nan, 0]])
    p = tmp_path / f"nan{suffix}"
    write_mesh(p, Mesh(v, [[0, 1, 2], [1, 3, 2]]))
    with pytest.raises(InputError) as e:
        read_mesh(p)
    assert e.value.path == str(p) and e.value.field == field, str(e.value)
    assert "1 of 4 vertices have non-finite coordinates" in str(e.value) and "1 face(s)" in str(e.value)

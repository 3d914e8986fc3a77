"""Triangle mesh model with PLY / OBJ input and output.

``vertices`` float64 (V, 3); ``faces`` int64 (F, 3), counter-clockwise seen from outside;
optional per-vertex ``normals`` (float32), ``colors`` (uint8 RGB) and scalar ``attributes``
(e.g. intensity); optional texture: ``uvs`` float64 (T, 2) in OpenGL/OBJ convention
(u right, v up, (0, 0) the bottom-left corner of the texture image), ``face_uvs`` int64 (F, 3)
indices into ``uvs``, ``face_material`` int (F,) indices into ``textures`` (one image per page).
"""

from __future__ import annotations

import dataclasses
import logging
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import InputError

log = logging.getLogger(__name__)

__all__ = ["Mesh", "read_mesh", "write_mesh"]


@dataclass
class Mesh:
    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray | None = None
    colors: np.ndarray | None = None
    uvs: np.ndarray | None = None
    face_uvs: np.ndarray | None = None
    face_material: np.ndarray | None = None
    textures: list = field(default_factory=list)
    attributes: dict = field(default_factory=dict)
    source: str = ""

    def __post_init__(self):
        self.vertices = np.ascontiguousarray(np.asarray(self.vertices, dtype=np.float64).reshape(-1, 3))
        f = np.asarray(self.faces)
        self.faces = np.ascontiguousarray(f.astype(np.int64).reshape(-1, 3))
        nv = len(self.vertices)
        if len(self.faces) and (self.faces.min() < 0 or self.faces.max() >= nv):
            raise InputError(f"face indices out of range [0, {nv})", path=self.source or None, field="faces")
        if self.normals is not None:
            self.normals = np.asarray(self.normals, dtype=np.float32).reshape(-1, 3)
        if self.colors is not None:
            self.colors = np.asarray(self.colors, dtype=np.uint8).reshape(-1, 3)
        if self.uvs is not None:
            self.uvs = np.asarray(self.uvs, dtype=np.float64).reshape(-1, 2)
            if self.face_uvs is None:
                self.face_uvs = self.faces.copy()
        if self.face_uvs is not None:
            self.face_uvs = np.asarray(self.face_uvs, dtype=np.int64).reshape(-1, 3)

    @property
    def n_vertices(self) -> int:
        return len(self.vertices)

    @property
    def n_faces(self) -> int:
        return len(self.faces)

    def copy(self) -> Mesh:
        return dataclasses.replace(self, vertices=self.vertices.copy(), faces=self.faces.copy(),
                                   attributes=dict(self.attributes), textures=list(self.textures))

    def face_normals(self) -> np.ndarray:
        v = self.vertices
        n = np.cross(v[self.faces[:, 1]] - v[self.faces[:, 0]], v[self.faces[:, 2]] - v[self.faces[:, 0]])
        ln = np.linalg.norm(n, axis=1, keepdims=True)
        return n / np.where(ln > 0, ln, 1)

    def face_areas(self) -> np.ndarray:
        v = self.vertices
        n = np.cross(v[self.faces[:, 1]] - v[self.faces[:, 0]], v[self.faces[:, 2]] - v[self.faces[:, 0]])
        return 0.5 * np.linalg.norm(n, axis=1)

    def vertex_normals(self) -> np.ndarray:
        v = self.vertices
        n = np.cross(v[self.faces[:, 1]] - v[self.faces[:, 0]], v[self.faces[:, 2]] - v[self.faces[:, 0]])
        vn = np.zeros_like(v)
        for k in range(3):
            np.add.at(vn, self.faces[:, k], n)
        ln = np.linalg.norm(vn, axis=1, keepdims=True)
        return (vn / np.where(ln > 0, ln, 1)).astype(np.float32)

    def bounds(self):
        return self.vertices.min(axis=0), self.vertices.max(axis=0)

    def to_open3d(self, offset=None):
        """Legacy Open3D TriangleMesh (vertices minus ``offset``)."""
        import open3d as o3d

        off = np.zeros(3) if offset is None else np.asarray(offset, dtype=np.float64)
        m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(self.vertices - off),
                                      o3d.utility.Vector3iVector(self.faces.astype(np.int32)))
        if self.colors is not None:
            m.vertex_colors = o3d.utility.Vector3dVector(self.colors / 255.0)
        return m

    def raycasting_scene(self, offset=None):
        """Open3D tensor RaycastingScene of this mesh (float32, vertices minus ``offset``)."""
        import open3d as o3d

        off = np.zeros(3) if offset is None else np.asarray(offset, dtype=np.float64)
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.core.Tensor((self.vertices - off).astype(np.float32)),
                            o3d.core.Tensor(self.faces.astype(np.uint32)))
        return scene

    @classmethod
    def from_open3d(cls, m, offset=None) -> Mesh:
        off = np.zeros(3) if offset is None else np.asarray(offset, dtype=np.float64)
        colors = None
        if m.has_vertex_colors():
            colors = np.clip(np.asarray(m.vertex_colors) * 255 + 0.5, 0, 255).astype(np.uint8)
        normals = np.asarray(m.vertex_normals) if m.has_vertex_normals() else None
        return cls(np.asarray(m.vertices) + off, np.asarray(m.triangles), normals=normals, colors=colors)


# ----------------------------------------------------------------------------- IO
_PLY_INTENSITY = ("intensity", "scalar_intensity", "reflectance", "scalar_reflectance", "remission")


def read_mesh(path) -> Mesh:
    """Read a PLY or OBJ triangle mesh (polygons are fan-triangulated). Vertices with non-finite coordinates
    (NaN / inf) are an :class:`InputError` naming the file and the coordinate: a mesh's faces reference them, and
    one such vertex leaves every face unseen by ray casting and texturing."""
    path = Path(path)
    if not path.is_file():
        raise InputError("mesh file not found", path=path)
    suf = path.suffix.lower()
    if suf == ".ply":
        mesh = _read_ply(path)
    elif suf == ".obj":
        mesh = _read_obj(path)
    else:
        raise InputError(f"unsupported mesh format {suf!r}; expected .ply or .obj", path=path)
    bad = ~np.isfinite(mesh.vertices)
    if bad.any():
        rows = np.flatnonzero(bad.any(axis=1))
        i, axis = int(rows[0]), "xyz"[int(np.argmax(bad[rows[0]]))]
        n_faces = int(np.isin(mesh.faces, rows).any(axis=1).sum())
        field = f"vertex.{axis}" if suf == ".ply" else "v"
        raise InputError(f"{len(rows)} of {mesh.n_vertices} vertices have non-finite coordinates (first: vertex {i} "
                         f"= {mesh.vertices[i].tolist()}), used by {n_faces} face(s); expected finite x, y, z",
                         path=path, field=field)
    return mesh


def write_mesh(path, mesh: Mesh, *, binary: bool = True, texture_name: str | None = None) -> None:
    """Write a PLY (binary by default) or OBJ (+ MTL + PNG pages when textured), atomically."""
    path = Path(path)
    suf = path.suffix.lower()
    if suf == ".ply":
        _write_ply(path, mesh, binary)
    elif suf == ".obj":
        _write_obj(path, mesh, texture_name)
    else:
        raise InputError(f"unsupported mesh format {suf!r}; expected .ply or .obj", path=path)


def _fan(polys):
    tris = []
    for p in polys:
        p = list(p)
        for k in range(1, len(p) - 1):
            tris.append((p[0], p[k], p[k + 1]))
    return np.asarray(tris, dtype=np.int64).reshape(-1, 3)


def _read_ply(path: Path) -> Mesh:
    from plyfile import PlyData

    try:
        ply = PlyData.read(str(path))
    except Exception as e:  # plyfile raises several kinds
        raise InputError(f"cannot parse PLY: {e}", path=path) from None
    if "vertex" not in ply:
        raise InputError("PLY has no 'vertex' element", path=path, field="vertex")
    v = ply["vertex"].data
    names = {n.lower(): n for n in v.dtype.names}
    for k in ("x", "y", "z"):
        if k not in names:
            raise InputError(f"PLY vertex element lacks property {k!r}", path=path, field=f"vertex.{k}")
    xyz = np.stack([np.asarray(v[names[k]], dtype=np.float64) for k in "xyz"], axis=1)
    faces = np.zeros((0, 3), np.int64)
    face_uvs = uvs = None
    if "face" in ply:
        fd = ply["face"].data
        fn = [n for n in fd.dtype.names if n in ("vertex_indices", "vertex_index")]
        if not fn:
            raise InputError("PLY face element lacks 'vertex_indices'", path=path, field="face.vertex_indices")
        col = fd[fn[0]]
        try:
            arr = np.stack(col).astype(np.int64)
            faces = arr if arr.shape[1] == 3 else _fan(arr)
        except ValueError:
            faces = _fan(col)
        if "texcoord" in fd.dtype.names and len(fd) and len(faces) == len(fd):
            tc = np.stack(fd["texcoord"]).astype(np.float64).reshape(-1, 2)
            if len(tc) == 3 * len(faces):
                uvs = tc
                face_uvs = np.arange(len(tc)).reshape(-1, 3)
    normals = None
    if all(k in names for k in ("nx", "ny", "nz")):
        normals = np.stack([v[names[k]] for k in ("nx", "ny", "nz")], axis=1)
    colors = None
    for trip in (("red", "green", "blue"), ("r", "g", "b"), ("diffuse_red", "diffuse_green", "diffuse_blue")):
        if all(k in names for k in trip):
            c = np.stack([v[names[k]] for k in trip], axis=1)
            if np.issubdtype(c.dtype, np.floating):
                c = np.clip(c * (255 if c.max(initial=0) <= 1 else 1) + 0.5, 0, 255)
            colors = c.astype(np.uint8)
            break
    if uvs is None and (all(k in names for k in ("u", "v")) or all(k in names for k in ("s", "t"))):
        a, b = ("u", "v") if "u" in names else ("s", "t")
        uvs = np.stack([v[names[a]], v[names[b]]], axis=1).astype(np.float64)
        face_uvs = faces.copy()
    attrs = {}
    for key in _PLY_INTENSITY:
        for cand in (key, "scalar_" + key):
            if cand in names:
                attrs["intensity"] = np.asarray(v[names[cand]], dtype=np.float32)
                break
        if attrs:
            break
    return Mesh(xyz, faces, normals=normals, colors=colors, uvs=uvs, face_uvs=face_uvs, attributes=attrs,
                source=str(path))


def _atomic_path(path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    return path.with_name(f".{path.name}.tmp{os.getpid()}")


def _write_ply(path: Path, mesh: Mesh, binary: bool) -> None:
    from plyfile import PlyData, PlyElement

    fields = [("x", "f8"), ("y", "f8"), ("z", "f8")]
    if mesh.normals is not None:
        fields += [("nx", "f4"), ("ny", "f4"), ("nz", "f4")]
    if mesh.colors is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    for k, a in mesh.attributes.items():
        if np.asarray(a).shape == (mesh.n_vertices,):
            fields.append((k, "f4"))
    vert = np.empty(mesh.n_vertices, dtype=fields)
    vert["x"], vert["y"], vert["z"] = mesh.vertices.T
    if mesh.normals is not None:
        vert["nx"], vert["ny"], vert["nz"] = mesh.normals.T
    if mesh.colors is not None:
        vert["red"], vert["green"], vert["blue"] = mesh.colors.T
    for k, a in mesh.attributes.items():
        if np.asarray(a).shape == (mesh.n_vertices,):
            vert[k] = a
    els = [PlyElement.describe(vert, "vertex")]
    ffields = [("vertex_indices", "i4", (3,))]
    if mesh.uvs is not None and mesh.face_uvs is not None:
        ffields.append(("texcoord", "f4", (6,)))
    face = np.empty(mesh.n_faces, dtype=ffields)
    face["vertex_indices"] = mesh.faces.astype(np.int32)
    if len(ffields) > 1:
        face["texcoord"] = mesh.uvs[mesh.face_uvs].reshape(-1, 6)
    els.append(PlyElement.describe(face, "face"))
    tmp = _atomic_path(path)
    try:
        PlyData(els, text=not binary).write(str(tmp))
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def _read_obj(path: Path) -> Mesh:
    import cv2

    v, vt, vn, faces, fuv, fmat = [], [], [], [], [], []
    materials: dict[str, int] = {}
    textures: list = []
    mtl_maps: dict[str, tuple[Path, int, str | None, list[float] | None]] = {}
    lost_textures = False
    normal_per_vertex = True  # every face corner names the vn of its v's index (as written here)
    current = -1
    base = path.parent
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError as e:
        raise InputError(f"cannot read OBJ: {e}", path=path) from None
    for ln, line in enumerate(text.splitlines(), 1):
        if not line or line[0] == "#":
            continue
        parts = line.split()
        if not parts:
            continue
        tag = parts[0]
        try:
            if tag == "v":
                v.append([float(x) for x in parts[1:4]])
            elif tag == "vt":
                vt.append([float(x) for x in parts[1:3]])
            elif tag == "vn":
                vn.append([float(x) for x in parts[1:4]])
            elif tag == "f":
                idx = [p.split("/") for p in parts[1:]]
                vi = [int(p[0]) for p in idx]
                ti = [int(p[1]) if len(p) > 1 and p[1] else 0 for p in idx]
                vi = [i - 1 if i > 0 else len(v) + i for i in vi]
                ti = [i - 1 if i > 0 else (len(vt) + i if i < 0 else -1) for i in ti]
                ni = [int(p[2]) if len(p) > 2 and p[2] else 0 for p in idx]
                ni = [i - 1 if i > 0 else (len(vn) + i if i < 0 else -1) for i in ni]
                normal_per_vertex &= ni == vi
                for k in range(1, len(vi) - 1):
                    faces.append((vi[0], vi[k], vi[k + 1]))
                    fuv.append((ti[0], ti[k], ti[k + 1]))
                    fmat.append(current)
            elif tag == "mtllib":
                maps = _read_mtl(base / " ".join(parts[1:]), path, ln)
                lost_textures |= maps is None
                mtl_maps.update(maps or {})
            elif tag == "usemtl":
                name = " ".join(parts[1:])
                if name not in materials:
                    materials[name] = len(materials)
                    tex = mtl_maps.get(name)
                    img = None
                    if tex is not None and tex[2] is not None:
                        img = _read_texture(tex, name, base)
                        lost_textures |= img is None
                        if img is not None and img.ndim == 3:
                            img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB if img.shape[2] == 3 else cv2.COLOR_BGRA2RGBA)
                    elif tex is not None and tex[3] is not None:  # a plain colour: a 1×1 page of it
                        img = np.full((1, 1, 3), np.round(np.clip(tex[3], 0, 1) * 255), np.uint8)
                    textures.append(img)
                current = materials[name]
        except (ValueError, IndexError):
            raise InputError(f"line {ln}: malformed {tag!r} record: {line[:80]!r}", path=path) from None
    if not v:
        raise InputError("OBJ has no vertices", path=path, field="v")
    faces_a = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    uvs = face_uvs = None
    fuv_a = np.asarray(fuv, dtype=np.int64).reshape(-1, 3)
    if vt and len(fuv_a) and (fuv_a >= 0).all():
        uvs = np.asarray(vt, dtype=np.float64)
        face_uvs = fuv_a
    fm = np.asarray(fmat, dtype=np.int64) if materials else None
    if lost_textures:  # a page missing from the list would give its faces another material's colours
        log.warning("%s: read without its textures (a material library or texture image is missing or unreadable, "
                    "see above)", path)
        textures = []
    elif any(t is None for t in textures):  # materials with neither map_Kd nor Kd (or not in the MTL): no texture
        if any(t is not None for t in textures):
            log.warning("%s: read without its textures (material(s) %s have no map_Kd or Kd colour)", path,
                        ", ".join(repr(m) for m, k in materials.items() if textures[k] is None))
        textures = []
    normals = np.asarray(vn, dtype=np.float32) if vn and len(vn) == len(v) and normal_per_vertex else None
    return Mesh(np.asarray(v, dtype=np.float64), faces_a, normals=normals, uvs=uvs, face_uvs=face_uvs,
                face_material=fm, textures=textures, source=str(path))


def _read_texture(tex: tuple, material: str, base: Path):
    """The image a material's ``map_Kd`` names, or None (with a warning naming the MTL, its line, the material and
    the image) when it is missing or unreadable: the mesh is then read without textures, its geometry is usable."""
    from .formats import read_image

    mtl, ln, image = tex[:3]
    try:
        return read_image(base / image, "texture image")
    except InputError as e:
        log.warning("%s: line %d: map_Kd of material %r: %s", mtl, ln, material, e)
        return None


def _read_mtl(path: Path, obj: Path, obj_line: int) -> dict[str, tuple] | None:
    """material → (MTL file, line, image named by its ``map_Kd`` or None, ``Kd`` colour r, g, b in 0..1 or None); None,
    with a warning, when the MTL is missing or unreadable (the mesh is read without its textures)."""
    out: dict[str, tuple[Path, int, str | None, list[float] | None]] = {}
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError as e:
        log.warning("%s: line %d: mtllib %s: %s", obj, obj_line, path,
                    "not found" if isinstance(e, FileNotFoundError) else (e.strerror or e))
        return None
    name = None
    for ln, line in enumerate(text.splitlines(), 1):
        parts = line.split()
        if not parts:
            continue
        if parts[0] == "newmtl":
            name = " ".join(parts[1:])
            out[name] = (path, ln, None, None)
        elif parts[0] == "map_Kd" and name is not None:
            out[name] = (path, ln, _map_file(line.strip()[len("map_Kd"):]), out[name][3])
        elif parts[0] == "Kd" and name is not None:
            try:  # "Kd r [g b]" (g, b default to r); "Kd spectral ..." / "Kd xyz ..." are not colours we read
                rgb = [float(x) for x in parts[1:4]]
            except ValueError:
                rgb = []
            if rgb:
                out[name] = (*out[name][:3], rgb if len(rgb) == 3 else [rgb[0]] * 3)
    return out


#: MTL texture-map options and how many arguments they take (-o/-s/-t take 1 to 3 numbers)
_MAP_OPTIONS = {"-blendu": 1, "-blendv": 1, "-bm": 1, "-boost": 1, "-cc": 1, "-clamp": 1, "-imfchan": 1,
                "-mm": 2, "-texres": 1, "-type": 1, "-o": 3, "-s": 3, "-t": 3}


def _map_file(rest: str) -> str:
    """The file name of a ``map_Kd`` statement after its options (``-s 1 1 1 -o 0 0 0 my texture.png`` gives
    ``my texture.png``: names with spaces are kept whole)."""
    tok = rest.split()
    i = 0
    while i < len(tok) and tok[i] in _MAP_OPTIONS:
        n = _MAP_OPTIONS[tok[i]]
        i += 1
        for _ in range(n):
            if i >= len(tok) - 1:
                break
            if n == 3:  # up to three numbers
                try:
                    float(tok[i])
                except ValueError:
                    break
            i += 1
    return " ".join(tok[i:])


def _write_obj(path: Path, mesh: Mesh, texture_name: str | None) -> None:
    """OBJ with optional MTL and one PNG per texture page (written atomically, OBJ last)."""
    import cv2

    stem = texture_name or path.stem
    path.parent.mkdir(parents=True, exist_ok=True)
    textured = mesh.uvs is not None and mesh.face_uvs is not None and len(mesh.textures) > 0
    written = []
    lines = [f"# photoreg mesh: {mesh.n_vertices} vertices, {mesh.n_faces} faces"]
    if textured:
        mtl = path.with_name(stem + ".mtl")
        mtl_lines = []
        for k, img in enumerate(mesh.textures):
            png = f"{stem}_{k}.png" if len(mesh.textures) > 1 else f"{stem}.png"
            arr = np.asarray(img)
            if arr.ndim == 3:
                arr = cv2.cvtColor(arr, cv2.COLOR_RGB2BGR if arr.shape[2] == 3 else cv2.COLOR_RGBA2BGRA)
            tmp = _atomic_path(path.with_name(png)).with_suffix(".png")
            if not cv2.imwrite(str(tmp), arr):
                raise InputError("cannot write texture PNG", path=path.with_name(png))
            written.append((tmp, path.with_name(png)))
            mtl_lines += [f"newmtl material_{k}", "Ka 1 1 1", "Kd 1 1 1", "Ks 0 0 0", "d 1", "illum 1",
                          f"map_Kd {png}", ""]
        tmp = _atomic_path(mtl)
        tmp.write_text("\n".join(mtl_lines))
        written.append((tmp, mtl))
        lines.append(f"mtllib {mtl.name}")
    body = ["\n".join(lines)]
    body.append(_fmt_rows("v", mesh.vertices, "%.17g"))
    if textured:
        body.append(_fmt_rows("vt", mesh.uvs, "%.10f"))
    normals = unit_normals(mesh)
    if normals is not None:  # one vn per vertex, same index as its v (smooth shading in viewers)
        body.append(_fmt_rows("vn", normals, "%.7g"))
    f1 = mesh.faces + 1
    if textured:
        t1 = mesh.face_uvs + 1
        fm = mesh.face_material if mesh.face_material is not None else np.zeros(mesh.n_faces, np.int64)
        for k in range(len(mesh.textures)):
            sel = np.flatnonzero(fm == k)
            if not len(sel):
                continue
            body.append(f"usemtl material_{k}")
            arr = np.stack([f1[sel, 0], t1[sel, 0], f1[sel, 1], t1[sel, 1], f1[sel, 2], t1[sel, 2]], axis=1)
            if normals is not None:
                body.append("\n".join(f"f {a}/{b}/{a} {c}/{d}/{c} {e}/{g}/{e}" for a, b, c, d, e, g in arr.tolist()))
            else:
                body.append("\n".join(f"f {a}/{b} {c}/{d} {e}/{g}" for a, b, c, d, e, g in arr.tolist()))
    elif normals is not None:
        body.append("\n".join(f"f {a}//{a} {b}//{b} {c}//{c}" for a, b, c in f1.tolist()))
    else:
        body.append(_fmt_rows("f", f1, "%d"))
    tmp = _atomic_path(path)
    tmp.write_text("\n".join(b for b in body if b) + "\n")
    for t, final in written:
        os.replace(t, final)
    os.replace(tmp, path)


def unit_normals(mesh: Mesh) -> np.ndarray | None:
    """The mesh's vertex normals as unit float32 vectors (None without normals); a zero or non-finite normal is
    replaced by the area-weighted normal of the vertex's faces (exporters need unit normals: glTF requires them)."""
    if mesh.normals is None or len(mesh.normals) != mesh.n_vertices:
        return None
    n = np.asarray(mesh.normals, np.float64)
    ln = np.linalg.norm(n, axis=1)
    bad = ~(np.isfinite(ln) & (ln > 1e-12))
    n = n / np.where(bad, 1.0, ln)[:, None]
    if bad.any():
        n[bad] = mesh.vertex_normals()[bad]
        still = np.linalg.norm(n, axis=1) < 0.5  # vertices of no (or only degenerate) face
        n[still] = (0.0, 0.0, 1.0)
    return n.astype(np.float32)


def _fmt_rows(tag: str, arr, fmt: str) -> str:
    if not len(arr):
        return ""
    import io

    buf = io.StringIO()
    np.savetxt(buf, np.asarray(arr), fmt=fmt, delimiter=" ")
    return "\n".join(f"{tag} {row}" for row in buf.getvalue().splitlines())

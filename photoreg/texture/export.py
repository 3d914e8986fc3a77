"""Export a textured mesh: Wavefront OBJ + MTL + PNG pages, and binary glTF 2.0 (GLB).

OBJ goes through :func:`photoreg.mesh.write_mesh` (atomic; ``Kd 1 1 1`` white diffuse so viewers
do not darken the texture). The GLB is written here: one node, one mesh with one primitive per
page (POSITION float32, TEXCOORD_0 float32 with glTF's top-left origin, NORMAL float32 (unit) where the mesh
has vertex normals, uint32 indices), PNG
images embedded in the binary chunk, unlit-friendly materials (metallic 0, roughness 1). The mesh
is centred before the float32 conversion and the node carries the offset as its translation, so
georeferenced coordinates keep their precision.
"""

from __future__ import annotations

import json
import os
import struct
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..mesh import Mesh, unit_normals, write_mesh

__all__ = ["export_obj", "export_glb"]


def _check(mesh: Mesh):
    if mesh.uvs is None or mesh.face_uvs is None or not mesh.textures:
        raise InputError("mesh has no texture (uvs, face_uvs, textures) to export")


def export_obj(mesh: Mesh, path, *, texture_name: str | None = None) -> Path:
    """Write ``path`` (.obj) with its .mtl and one PNG per page next to it; returns the path."""
    _check(mesh)
    path = Path(path)
    if path.suffix.lower() != ".obj":
        raise InputError("OBJ export path must end in .obj", path=path)
    write_mesh(path, mesh, texture_name=texture_name)
    return path


def _png_bytes(img: np.ndarray) -> bytes:
    import cv2

    a = np.asarray(img)
    if a.ndim == 3:
        a = cv2.cvtColor(a[..., :3], cv2.COLOR_RGB2BGR)
    ok, buf = cv2.imencode(".png", a, [cv2.IMWRITE_PNG_COMPRESSION, 1])
    if not ok:
        raise InputError("cannot encode a texture page as PNG")
    return buf.tobytes()


#: scan frame (z up, as levelled scanners and georeferenced frames are) → glTF's frame (+y up, +z towards the
#: viewer): (x, y, z) → (x, z, −y), a rotation of −90° about x
Z_UP_TO_GLTF = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])


def export_glb(mesh: Mesh, path, *, z_up: bool = True) -> Path:
    """Write a binary glTF 2.0 file with the textures embedded; returns the path.

    glTF is +y up; with ``z_up`` (the scan frame is z up) the model is turned by :data:`Z_UP_TO_GLTF`, so viewers
    and Blender's importer show it upright (it lay on its side). The OBJ keeps the scan frame as it is."""
    _check(mesh)
    path = Path(path)
    F = mesh.n_faces
    # one glTF vertex per distinct (vertex, uv) corner
    key = mesh.faces.astype(np.int64) * (len(mesh.uvs) + 1) + mesh.face_uvs
    uk, inv = np.unique(key.ravel(), return_inverse=True)
    vid = uk // (len(mesh.uvs) + 1)
    tid = uk % (len(mesh.uvs) + 1)
    turn = Z_UP_TO_GLTF if z_up else np.eye(3)
    offset = 0.5 * (mesh.vertices.min(0) + mesh.vertices.max(0)) if mesh.n_vertices else np.zeros(3)
    pos = ((mesh.vertices[vid] - offset) @ turn.T).astype(np.float32)  # float64 difference, then float32
    offset = turn @ offset
    uv = mesh.uvs[tid].astype(np.float32)
    uv[:, 1] = 1.0 - uv[:, 1]
    idx = inv.reshape(F, 3).astype(np.uint32)
    mat = mesh.face_material if mesh.face_material is not None else np.zeros(F, np.int64)
    chunks: list[bytes] = []
    views, accessors = [], []
    blen = 0

    def add(data: bytes, target=None) -> int:
        nonlocal blen
        pad = (-blen) % 4
        if pad:
            chunks.append(b"\0" * pad)
            blen += pad
        view = {"buffer": 0, "byteOffset": blen, "byteLength": len(data)}
        if target:
            view["target"] = target
        views.append(view)
        chunks.append(data)
        blen += len(data)
        return len(views) - 1

    bv = add(pos.tobytes(), 34962)
    accessors.append({"bufferView": bv, "componentType": 5126, "count": len(pos), "type": "VEC3",
                      "min": pos.min(0).tolist() if len(pos) else [0, 0, 0],
                      "max": pos.max(0).tolist() if len(pos) else [0, 0, 0]})
    bv = add(uv.tobytes(), 34962)
    accessors.append({"bufferView": bv, "componentType": 5126, "count": len(uv), "type": "VEC2"})
    attributes = {"POSITION": 0, "TEXCOORD_0": 1}
    normals = unit_normals(mesh)
    if normals is not None:  # turned like the positions, renormalised after the float32 rounding
        nrm = normals[vid].astype(np.float64) @ turn.T
        nrm = (nrm / np.linalg.norm(nrm, axis=1, keepdims=True)).astype(np.float32)
        bv = add(nrm.tobytes(), 34962)
        accessors.append({"bufferView": bv, "componentType": 5126, "count": len(nrm), "type": "VEC3"})
        attributes["NORMAL"] = len(accessors) - 1
    prims, images, textures, materials = [], [], [], []
    for k, page in enumerate(mesh.textures):
        sel = np.flatnonzero(mat == k)
        if not len(sel):
            continue
        ib = idx[sel].ravel()
        bv = add(ib.tobytes(), 34963)
        accessors.append({"bufferView": bv, "componentType": 5125, "count": int(ib.size), "type": "SCALAR",
                          "min": [int(ib.min())], "max": [int(ib.max())]})
        ia = len(accessors) - 1
        bvi = add(_png_bytes(page))
        images.append({"bufferView": bvi, "mimeType": "image/png", "name": f"page_{k}"})
        textures.append({"source": len(images) - 1, "sampler": 0})
        materials.append({"name": f"material_{k}", "doubleSided": True,
                          "pbrMetallicRoughness": {"baseColorTexture": {"index": len(textures) - 1},
                                                   "metallicFactor": 0.0, "roughnessFactor": 1.0}})
        prims.append({"attributes": dict(attributes), "indices": ia,
                      "material": len(materials) - 1, "mode": 4})
    gltf = {"asset": {"version": "2.0", "generator": "photoreg"}, "scene": 0, "scenes": [{"nodes": [0]}],
            "nodes": [{"mesh": 0, "name": "textured", "translation": [float(x) for x in offset]}],
            "meshes": [{"primitives": prims}], "accessors": accessors, "bufferViews": views,
            "buffers": [{"byteLength": blen}], "images": images, "textures": textures, "materials": materials,
            "samplers": [{"magFilter": 9729, "minFilter": 9987, "wrapS": 33071, "wrapT": 33071}]}
    js = json.dumps(gltf, separators=(",", ":")).encode()
    js += b" " * ((-len(js)) % 4)
    binb = b"".join(chunks)
    binb += b"\0" * ((-len(binb)) % 4)
    total = 12 + 8 + len(js) + 8 + len(binb)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    with open(tmp, "wb") as f:
        f.write(struct.pack("<III", 0x46546C67, 2, total))
        f.write(struct.pack("<II", len(js), 0x4E4F534A))
        f.write(js)
        f.write(struct.pack("<II", len(binb), 0x004E4942))
        f.write(binb)
    os.replace(tmp, path)
    return path

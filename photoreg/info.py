"""``photoreg info``: a short summary of a scan, mesh or camera file."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .errors import InputError

MESH_SUFFIXES = {".obj"}
SCAN_SUFFIXES = {".e57", ".ptx", ".las", ".laz", ".pts", ".xyz"}


def _ply_has_faces(path: Path) -> bool:
    with open(path, "rb") as f:
        head = f.read(4096)
    for line in head.split(b"\n"):
        if line.startswith(b"element face"):
            return int(line.split()[2]) > 0
        if line.startswith(b"end_header"):
            break
    return False


def describe(path) -> dict:
    path = Path(path)
    if not path.exists():
        raise InputError("file not found", path=path)
    if path.is_dir():
        raise InputError("is a folder; expected a scan, mesh or camera file", path=path)
    suf = path.suffix.lower()
    from .formats.cameras import is_kitti_calib, read_camera_entries

    if suf in (".json", ".camera") or (suf == ".txt" and is_kitti_calib(path)):
        from .camera import Camera

        entries = read_camera_entries(path)
        return _describe_cameras([e if isinstance(e, Camera) else Camera.from_dict(e, source=path)
                                  for _, e in entries[:50]], len(entries))
    if suf in MESH_SUFFIXES or (suf == ".ply" and _ply_has_faces(path)):
        from .mesh import read_mesh

        m = read_mesh(path)
        lo, hi = m.bounds() if m.n_vertices else (np.zeros(3), np.zeros(3))
        return {"type": "mesh", "vertices": m.n_vertices, "faces": m.n_faces, "bounds_min": lo.tolist(),
                "bounds_max": hi.tolist(), "normals": m.normals is not None, "colours": m.colors is not None,
                "uvs": m.uvs is not None, "textures": len(m.textures),
                "attributes": sorted(m.attributes)}
    try:
        from .formats import detect_scan_format, list_scan_images, load_scans
    except ImportError as e:  # pragma: no cover - during bootstrap
        raise InputError(f"scan readers unavailable: {e}", path=path) from None
    scans = load_scans(path)
    out = {"type": "scan", "scans": len(scans), "points": int(sum(len(s) for s in scans))}
    for i, s in enumerate(scans):
        out[f"scan {i}"] = s.summary()
    if detect_scan_format(path) == "e57":  # embedded images2D (an E57 may hold images only)
        ims = list_scan_images(path)
        if ims:
            out["images"] = [f"{im.name}: {im.kind} {im.width}×{im.height}" for im in ims]
    return out


def _describe_cameras(cams, count=None) -> dict:
    out = {"type": "cameras", "count": len(cams) if count is None else count}
    for cam in cams:
        out[cam.name or f"camera {len(out) - 2}"] = (
            f"{cam.width}×{cam.height} f=({cam.fx:.2f}, {cam.fy:.2f}) c=({cam.cx:.2f}, {cam.cy:.2f}) "
            f"k1={cam.dist[0]:+.4f} centre={np.round(cam.center, 4).tolist()}")
    return out

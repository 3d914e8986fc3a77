"""``photoreg info``: a short summary of a scan, mesh or camera file, or of a folder (a camera model, or scan files:
one per station, merged)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .errors import InputError, UnknownFormatError

MESH_SUFFIXES = {".obj"}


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
    suf = path.suffix.lower()
    from .formats.cameras import is_camera_model, is_kitti_calib, read_camera_entries

    if path.is_dir() and not (path / "opencv").is_dir() and not _detects_as_cameras(path) and _scan_folder(path):
        return _describe_scans(path)  # a folder of scan files (one per station), not a camera model
    if is_camera_model(path):
        return _describe_camera_model(path)
    if suf == ".glb":
        return _describe_glb(path)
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
    return _describe_scans(path)


def _detects_as_cameras(path: Path) -> bool:
    """Whether the camera readers recognise ``path`` (a COLMAP model, register's cameras/, ...)."""
    from .formats.cameras import detect_camera_format

    try:
        detect_camera_format(path)
    except InputError:
        return False
    return True


def _scan_folder(path: Path) -> bool:
    """Whether a folder holds scan files (:func:`photoreg.formats.is_scan_candidate`)."""
    from .formats import is_scan_candidate

    return any(is_scan_candidate(p) for p in path.iterdir())


def _describe_scans(path: Path) -> dict:
    """A scan file's scans; a folder's: those of all its scan files (file names, stations and points in all)."""
    try:
        from .formats import (
            detect_scan_format,
            distinct_stations,
            list_scan_images,
            load_scans,
            require_points,
            scan_files,
        )
    except ImportError as e:  # pragma: no cover - during bootstrap
        raise InputError(f"scan readers unavailable: {e}", path=path) from None
    try:
        scans = load_scans(path)
    except UnknownFormatError as e:  # the scan readers were the last to try: nothing reads the file
        if path.is_dir():
            raise  # a scan file of the folder that is none: the error names it
        from .formats.cameras import FORMATS

        raise UnknownFormatError(f"not a recognised scan, camera or mesh format. As a scan: {e.message}. Camera "
                                 f"formats: {', '.join(FORMATS)}, our .json, Strecha .camera, KITTI calib .txt; mesh "
                                 f"formats: {', '.join(sorted(MESH_SUFFIXES))}, .ply with faces, .glb", path=path
                                 ) from None
    out = {"type": "scan", "scans": len(scans), "points": int(sum(len(s) for s in scans))}
    if path.is_dir():  # merged by load_scan: every station pose kept, the bounds of all files
        files = scan_files(path)
        out["files"] = [f.name for f in files]
        out["stations"] = len(distinct_stations([t for s in scans for t in s.stations]))  # as load_scan merges them
        pts = [s.xyz for s in scans if len(s)]
        if pts:
            out["bounds_min"] = np.min([p.min(axis=0) for p in pts], axis=0).tolist()
            out["bounds_max"] = np.max([p.max(axis=0) for p in pts], axis=0).tolist()
        ims = list_scan_images(path)
    else:
        ims = list_scan_images(path) if detect_scan_format(path) == "e57" else []  # an E57 may hold images only
    if not ims:
        require_points(path, scans, "nothing to describe")
    for i, s in enumerate(scans):
        out[f"scan {i}"] = s.summary()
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


def _describe_camera_model(path: Path) -> dict:
    """Cameras of a folder (COLMAP model, register's ``cameras/``, PMVS ``txt/``, ...) or of a Bundler /
    Metashape / OpenMVS / COLMAP file."""
    from .formats.cameras import detect_camera_format, read_cameras, read_posed_cameras

    if path.suffix.lower() == ".mvs" or (path.is_dir() and (path / "opencv").is_dir()):
        return _typed("openmvs" if path.suffix.lower() == ".mvs" else "register cameras/ (opencv)",
                      _describe_cameras(read_posed_cameras(path)))
    fmt = detect_camera_format(path)
    if fmt == "bundler":
        from .formats.bundler import read_bundle_out

        bundle = path if path.is_file() else next(p for p in (path / "bundle.out", path / "bundle" / "bundle.out")
                                                  if p.is_file())
        try:
            cams = read_cameras(bundle, fmt)
        except InputError:  # the images that give the sizes are not beside it: the file's own contents
            b = read_bundle_out(bundle)
            reg = np.flatnonzero(b.registered)
            return {"type": "cameras", "format": "bundler", "count": len(b.f), "registered": len(reg),
                    "points": len(b.points), "focal_px": [float(b.f[reg].min()), float(b.f[reg].max())] if len(reg)
                    else None, "note": "image sizes unknown (Bundler does not store them; no images beside it)"}
        return _typed(fmt, _describe_cameras(cams))
    return _typed(fmt, _describe_cameras(read_cameras(path, fmt)))


def _typed(fmt: str, d: dict) -> dict:
    return {"type": d["type"], "format": fmt, **d}


def _describe_glb(path: Path) -> dict:
    """A binary glTF's header and scene contents (meshes, primitives, triangles, textures)."""
    import json
    import struct

    data = path.read_bytes()
    if len(data) < 20 or data[:4] != b"glTF":
        raise InputError("not a binary glTF (no 'glTF' magic)", path=path)
    version, length = struct.unpack_from("<II", data, 4)
    clen, ctype = struct.unpack_from("<II", data, 12)
    if ctype != 0x4E4F534A or 20 + clen > len(data):
        raise InputError("the first chunk is not the JSON chunk", path=path)
    try:
        doc = json.loads(data[20:20 + clen])
    except ValueError as e:
        raise InputError(f"the JSON chunk does not parse: {e}", path=path) from None
    acc = doc.get("accessors", [])
    prims = [pr for m in doc.get("meshes", []) for pr in m.get("primitives", [])]
    tris = sum(acc[pr["indices"]]["count"] // 3 for pr in prims if "indices" in pr and pr["indices"] < len(acc))
    verts = {pr["attributes"]["POSITION"] for pr in prims if "POSITION" in pr.get("attributes", {})}
    return {"type": "mesh", "format": f"glTF {version} binary", "bytes": length, "meshes": len(doc.get("meshes", [])),
            "primitives": len(prims), "triangles": tris,
            "vertices": sum(acc[a]["count"] for a in verts if a < len(acc)),
            "materials": len(doc.get("materials", [])), "textures": len(doc.get("images", []))}

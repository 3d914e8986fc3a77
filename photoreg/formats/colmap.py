"""COLMAP sparse models: text and binary writers and readers, and pycolmap conversions.

Convention (COLMAP, and pycolmap 4.x):

* **Pixels**: COLMAP puts the centre of the top-left pixel at ``(0.5, 0.5)`` (its image
  coordinates measure from the image *corner*); photoreg/OpenCV put it at ``(0, 0)``. So
  ``cx_colmap = cx + 0.5`` and ``cy_colmap = cy + 0.5``. **This is the only place in photoreg
  where that shift is made**: :func:`colmap_params` and :func:`camera_from_colmap_params`.
* **Pose**: world→camera ``x_cam = R X + t`` stored as the quaternion ``QW QX QY QZ`` (Hamilton,
  scalar first) of ``R`` and ``TX TY TZ = t``; camera axes x right, y down, z forward — the same
  as photoreg, so poses pass unchanged.
* **Camera models** written: ``PINHOLE`` (fx fy cx cy) without distortion, ``OPENCV``
  (fx fy cx cy k1 k2 p1 p2) when k3 = 0, ``FULL_OPENCV`` (… k3 k4 k5 k6 with k4 = k5 = k6 = 0, so
  the rational denominator is 1) when k3 ≠ 0. Read: those plus ``SIMPLE_PINHOLE``,
  ``SIMPLE_RADIAL`` and ``RADIAL``; other models (fisheye, …) raise :class:`InputError`.
* **Files**: ``cameras``, ``images`` and ``points3D`` (``.txt`` or ``.bin``) plus, as COLMAP ≥ 3.12
  writes them, ``rigs`` and ``frames`` with one trivial rig per camera and one frame per image.
  pycolmap 4.2.1 reads folders with or without rigs/frames (without, it makes the trivial ones).
  Only registered images are listed (COLMAP writes no unregistered ones either). Text image
  names cannot contain whitespace (COLMAP's text reader splits on spaces); the binary format can.
  When a folder holds both kinds, the binary model is read (as COLMAP does).

Binary layout (little endian), as written by COLMAP 3.12 / pycolmap 4.2.1::

    cameras.bin  u64 n; n × (u32 camera_id, i32 model_id, u64 width, u64 height, f64 params[])
    images.bin   u64 n; n × (u32 image_id, f64 qw qx qy qz, f64 tx ty tz, u32 camera_id, name\\0,
                             u64 n2d, n2d × (f64 x, f64 y, u64 point3D_id))
    points3D.bin u64 n; n × (u64 id, f64 x y z, u8 r g b, f64 error, u64 len, len × (u32 image_id, u32 idx))
    rigs.bin     u64 n; n × (u32 rig_id, u32 n_sensors, i32 ref_type, u32 ref_id, non-ref sensors…)
    frames.bin   u64 n; n × (u32 frame_id, u32 rig_id, f64 qw qx qy qz tx ty tz, u32 n_data,
                             n_data × (i32 sensor_type, u32 sensor_id, u64 data_id))
"""

from __future__ import annotations

import logging
import re
import struct
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ..camera import Camera
from ..errors import InputError
from .cameras import atomic_write, fmt_floats, located, read_text_file, resolve_names, split_points

__all__ = [
    "COLMAP_MODELS", "colmap_params", "camera_from_colmap_params", "write_colmap", "write_colmap_text",
    "write_colmap_binary", "read_colmap", "read_colmap_points3d", "camera_to_pycolmap", "camera_from_pycolmap",
    "rigid3d_from_pose", "pose_from_rigid3d", "reconstruction_from_cameras", "cameras_from_reconstruction",
    "quaternion_from_rotation", "rotation_from_quaternion",
]

log = logging.getLogger(__name__)

#: model name → (COLMAP model id, parameter names)
COLMAP_MODELS: dict[str, tuple[int, tuple[str, ...]]] = {
    "SIMPLE_PINHOLE": (0, ("f", "cx", "cy")),
    "PINHOLE": (1, ("fx", "fy", "cx", "cy")),
    "SIMPLE_RADIAL": (2, ("f", "cx", "cy", "k")),
    "RADIAL": (3, ("f", "cx", "cy", "k1", "k2")),
    "OPENCV": (4, ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2")),
    "FULL_OPENCV": (6, ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6")),
}
_MODEL_BY_ID = {v[0]: k for k, v in COLMAP_MODELS.items()}
_OTHER_MODEL_IDS = {5: "OPENCV_FISHEYE", 7: "FOV", 8: "SIMPLE_RADIAL_FISHEYE", 9: "RADIAL_FISHEYE",
                    10: "THIN_PRISM_FISHEYE", 11: "RAD_TAN_THIN_PRISM_FISHEYE", 12: "SIMPLE_DIVISION",
                    13: "DIVISION", 14: "SIMPLE_FISHEYE", 15: "FISHEYE", 16: "EUCM", 17: "EQUIRECTANGULAR"}
_NUM_PARAMS_OTHER = {5: 8, 7: 5, 8: 4, 9: 5, 10: 12, 11: 16, 12: 4, 13: 5, 14: 3, 15: 4, 16: 6, 17: 0}
#: the shift between photoreg/OpenCV pixel coordinates and COLMAP's
PIXEL_SHIFT = 0.5
_CAMERA_SENSOR = 0  # COLMAP SensorType::CAMERA
_BASE_NAMES = ("cameras", "images", "points3D", "rigs", "frames")


# ------------------------------------------------------------------------------------------- rotations
def quaternion_from_rotation(R) -> np.ndarray:
    """Unit quaternion ``(qw, qx, qy, qz)`` of a rotation matrix (qw ≥ 0)."""
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(np.asarray(R, dtype=np.float64)).as_quat()
    q = np.array([w, x, y, z])
    return -q if q[0] < 0 else q


def rotation_from_quaternion(q) -> np.ndarray:
    """Rotation matrix of a quaternion ``(qw, qx, qy, qz)`` (normalized first, like COLMAP)."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


# ------------------------------------------------------------------------------------------- intrinsics
def colmap_params(camera: Camera, model: str | None = None) -> tuple[str, list[float]]:
    """(COLMAP model name, parameters in COLMAP's pixel convention) for ``camera``.

    ``model=None`` picks PINHOLE / OPENCV / FULL_OPENCV by the distortion (module docstring).
    A model that cannot represent the camera exactly raises :class:`InputError`.
    """
    k1, k2, p1, p2, k3 = (float(v) for v in camera.dist)
    cx, cy = camera.cx + PIXEL_SHIFT, camera.cy + PIXEL_SHIFT
    if model is None:
        model = "PINHOLE" if not camera.has_distortion else ("OPENCV" if k3 == 0 else "FULL_OPENCV")
    model = model.upper()
    if model not in COLMAP_MODELS:
        raise InputError(f"COLMAP model {model!r} cannot be written; choose one of {', '.join(COLMAP_MODELS)}",
                         field="model")
    single_f = model in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL")
    allowed = {"SIMPLE_PINHOLE": (), "PINHOLE": (), "SIMPLE_RADIAL": ("k1",), "RADIAL": ("k1", "k2"),
               "OPENCV": ("k1", "k2", "p1", "p2"), "FULL_OPENCV": ("k1", "k2", "p1", "p2", "k3")}[model]
    lost = [n for n, v in zip(("k1", "k2", "p1", "p2", "k3"), (k1, k2, p1, p2, k3)) if v != 0 and n not in allowed]
    if lost or (single_f and camera.fx != camera.fy):
        why = f"non-zero {', '.join(lost)}" if lost else f"fx={camera.fx} ≠ fy={camera.fy}"
        raise InputError(f"camera {camera.name!r}: COLMAP model {model} cannot represent it ({why})", field="model")
    f = camera.fx
    params = {"SIMPLE_PINHOLE": [f, cx, cy], "PINHOLE": [camera.fx, camera.fy, cx, cy],
              "SIMPLE_RADIAL": [f, cx, cy, k1], "RADIAL": [f, cx, cy, k1, k2],
              "OPENCV": [camera.fx, camera.fy, cx, cy, k1, k2, p1, p2],
              "FULL_OPENCV": [camera.fx, camera.fy, cx, cy, k1, k2, p1, p2, k3, 0.0, 0.0, 0.0]}[model]
    return model, [float(v) for v in params]


def camera_from_colmap_params(model: str | int, width: int, height: int, params, *, R=None, t=None, name: str = "",
                              source=None) -> Camera:
    """A :class:`Camera` from COLMAP intrinsics (COLMAP pixel convention) and an optional pose."""
    if isinstance(model, int | np.integer):
        mid = int(model)
        if mid not in _MODEL_BY_ID:
            raise InputError(f"camera model {_OTHER_MODEL_IDS.get(mid, mid)} is not supported (photoreg reads "
                             f"{', '.join(COLMAP_MODELS)})", path=source, field="model")
        model = _MODEL_BY_ID[mid]
    model = str(model).upper()
    if model not in COLMAP_MODELS:
        raise InputError(f"camera model {model} is not supported (photoreg reads {', '.join(COLMAP_MODELS)}); "
                         "undistort the images with COLMAP's image_undistorter first", path=source, field="model")
    p = [float(v) for v in params]
    names = COLMAP_MODELS[model][1]
    if len(p) != len(names):
        raise InputError(f"{model} needs {len(names)} parameters ({' '.join(names)}), got {len(p)}",
                         path=source, field="params")
    dist = np.zeros(5)
    if model in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL"):
        fx = fy = p[0]
        cx, cy = p[1], p[2]
        dist[: len(p) - 3] = p[3:]
    else:
        fx, fy, cx, cy = p[:4]
        if model == "OPENCV":
            dist[:4] = p[4:8]
        elif model == "FULL_OPENCV":
            if any(v != 0 for v in p[9:12]):
                raise InputError(f"FULL_OPENCV with k4..k6 = {p[9:12]} (rational model) cannot be represented by "
                                 "photoreg's 5-coefficient distortion", path=source, field="params")
            dist[:] = p[4:9]
    with located(source, f"camera {name!r}" if name else ""):
        return Camera(width, height, fx, fy, cx - PIXEL_SHIFT, cy - PIXEL_SHIFT, dist,
                      np.eye(3) if R is None else R, np.zeros(3) if t is None else t, name)


def _intrinsics_key(c: Camera) -> tuple:
    return (c.width, c.height, c.fx, c.fy, c.cx, c.cy, *c.dist.tolist())


def _model_layout(cameras: Sequence[Camera], share_intrinsics: bool, model: str | None):
    """(COLMAP cameras as (id, model, w, h, params), camera id of each image)."""
    cams: list[tuple[int, str, int, int, list[float]]] = []
    ids: list[int] = []
    seen: dict[tuple, int] = {}
    for c in cameras:
        key = _intrinsics_key(c)
        if share_intrinsics and key in seen:
            ids.append(seen[key])
            continue
        m, params = colmap_params(c, model)
        cid = len(cams) + 1
        cams.append((cid, m, c.width, c.height, params))
        seen[key] = cid
        ids.append(cid)
    return cams, ids


# ------------------------------------------------------------------------------------------- writers
def _remove_stale(folder: Path, keep_ext: str, rigs: bool) -> None:
    other = ".txt" if keep_ext == ".bin" else ".bin"
    for base in _BASE_NAMES:
        p = folder / (base + other)
        if p.is_file():
            log.info("%s: removing the stale %s model file so readers see the new model", folder, p.name)
            p.unlink()
    if not rigs:
        for base in ("rigs", "frames"):
            (folder / (base + keep_ext)).unlink(missing_ok=True)


def write_colmap(folder, cameras: Sequence[Camera], *, binary: bool = False, points3d=None, colors=None,
                 image_names=None, share_intrinsics: bool = True, model: str | None = None,
                 rigs: bool = True, observations=None) -> list[Path]:
    """Write a COLMAP sparse model of ``cameras`` (and optional points) into ``folder``.

    ``share_intrinsics`` gives cameras with identical intrinsics one COLMAP camera. ``model``
    forces a COLMAP camera model for all cameras. ``rigs`` also writes rigs/frames (COLMAP ≥ 3.12).
    Points (``points3d`` (N,3) with ``colors`` (N,3), or see :func:`split_points`) get empty tracks,
    unless ``observations`` gives them: one ``(point_index (k,), uv (k, 2))`` per camera (photoreg
    pixels; indices into ``points3d``), written as the images' POINTS2D and the points' tracks, with
    each point's ERROR its mean reprojection error (px) — what COLMAP / OpenMVS take depth ranges from.
    Model files of the other kind (.txt vs .bin) in ``folder`` are removed. Returns the files written.
    """
    folder = Path(folder)
    cameras = list(cameras)
    names = resolve_names(cameras, image_names)
    if not binary:
        for n in names:
            if not n or re.search(r"\s", n):
                raise InputError(f"image name {n!r} contains whitespace, which COLMAP's text format cannot hold; "
                                 "rename the image or write the binary model", field="image_names")
    pts = split_points(points3d, colors)
    obs = _observations(observations, cameras, pts)
    cams, cam_ids = _model_layout(cameras, share_intrinsics, model)
    folder.mkdir(parents=True, exist_ok=True)
    ext = ".bin" if binary else ".txt"
    _remove_stale(folder, ext, rigs)
    writer = _write_binary_files if binary else _write_text_files
    files = writer(cams, cameras, cam_ids, names, pts, rigs, obs)
    return [atomic_write(folder / (base + ext), data) for base, data in files]


def _observations(observations, cameras, pts):
    """Checked observations → (per image (point ids (k,), COLMAP uv (k, 2)), per point (track (m, 2) of
    (image id, point2D index)), per point error) or None."""
    if observations is None:
        return None
    if pts is None:
        raise InputError("observations need points3d", field="observations")
    if len(observations) != len(cameras):
        raise InputError(f"{len(observations)} observation lists for {len(cameras)} cameras", field="observations")
    n = len(pts[0])
    per_img, img_ids, p2d, pid_all, err_sum = [], [], [], [], np.zeros(n)
    for i, (c, ob) in enumerate(zip(cameras, observations), start=1):
        pid = np.asarray(ob[0], dtype=np.int64).reshape(-1)
        uv = np.asarray(ob[1], dtype=np.float64).reshape(-1, 2)
        if len(pid) != len(uv) or (len(pid) and (pid.min() < 0 or pid.max() >= n)):
            raise InputError(f"observations of camera {i}: {len(pid)} point indices (0…{n - 1} expected) for "
                             f"{len(uv)} pixels", field="observations")
        per_img.append((pid, uv + PIXEL_SHIFT))
        img_ids.append(np.full(len(pid), i, np.int64))
        p2d.append(np.arange(len(pid), dtype=np.int64))
        pid_all.append(pid)
        if len(pid):
            np.add.at(err_sum, pid, np.linalg.norm(c.project(pts[0][pid]) - uv, axis=1))
    pid_all = np.concatenate(pid_all) if pid_all else np.zeros(0, np.int64)
    order = np.argsort(pid_all, kind="stable")
    tracks_flat = np.stack([np.concatenate(img_ids)[order], np.concatenate(p2d)[order]], axis=1) if len(order) \
        else np.zeros((0, 2), np.int64)
    counts = np.bincount(pid_all, minlength=n)
    tracks = np.split(tracks_flat, np.cumsum(counts)[:-1])
    err = np.where(counts > 0, err_sum / np.maximum(counts, 1), -1.0)
    return per_img, tracks, err


def write_colmap_text(folder, cameras: Sequence[Camera], **kw) -> list[Path]:
    """:func:`write_colmap` with ``binary=False``."""
    return write_colmap(folder, cameras, binary=False, **kw)


def write_colmap_binary(folder, cameras: Sequence[Camera], **kw) -> list[Path]:
    """:func:`write_colmap` with ``binary=True``."""
    return write_colmap(folder, cameras, binary=True, **kw)


def _write_text_files(cams, cameras, cam_ids, names, pts, rigs, obs=None):
    n_img = len(cameras)
    out = []
    lines = ["# Camera list with one line of data per camera:", "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]",
             f"# Number of cameras: {len(cams)}"]
    lines += [f"{cid} {m} {w} {h} {fmt_floats(p)}" for cid, m, w, h, p in cams]
    out.append(("cameras", "\n".join(lines) + "\n"))
    lines = ["# Image list with two lines of data per image:",
             "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME",
             "#   POINTS2D[] as (X, Y, POINT3D_ID)",
             f"# Number of images: {n_img}, mean observations per image: "
             f"{0 if obs is None else sum(len(o[0]) for o in obs[0]) / max(n_img, 1):g}"]
    for i, (c, cid, name) in enumerate(zip(cameras, cam_ids, names), start=1):
        q = quaternion_from_rotation(c.R)
        lines.append(f"{i} {fmt_floats(q)} {fmt_floats(c.t)} {cid} {name}")
        if obs is None:
            lines.append("")
        else:
            pid, uv = obs[0][i - 1]
            lines.append(" ".join(f"{fmt_floats(x)} {k + 1}" for x, k in zip(uv, pid.tolist())))
    out.append(("images", "\n".join(lines) + "\n"))
    n_pts = 0 if pts is None else len(pts[0])
    mean_track = 0 if obs is None or not n_pts else sum(len(t) for t in obs[1]) / n_pts
    lines = ["# 3D point list with one line of data per point:",
             "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)",
             f"# Number of points: {n_pts}, mean track length: {mean_track:g}"]
    if pts is not None:
        xyz, rgb = pts
        if obs is None:
            lines += [f"{k} {fmt_floats(p)} {r} {g} {b} -1" for k, (p, (r, g, b)) in
                      enumerate(zip(xyz, rgb.tolist()), start=1)]
        else:
            for k, (p, (r, g, b), e, tr) in enumerate(zip(xyz, rgb.tolist(), obs[2], obs[1]), start=1):
                trs = " ".join(f"{a} {b_}" for a, b_ in tr.tolist())
                lines.append(f"{k} {fmt_floats(p)} {r} {g} {b} {fmt_floats([e])}" + (f" {trs}" if trs else ""))
    out.append(("points3D", "\n".join(lines) + "\n"))
    if rigs:
        lines = ["# Rig calib list with one line of data per calib:",
                 "#   RIG_ID, NUM_SENSORS, REF_SENSOR_TYPE, REF_SENSOR_ID, SENSORS[] as (SENSOR_TYPE, SENSOR_ID, "
                 "HAS_POSE, [QW, QX, QY, QZ, TX, TY, TZ])", f"# Number of rigs: {len(cams)}"]
        lines += [f"{cid} 1 CAMERA {cid}" for cid, *_ in cams]
        out.append(("rigs", "\n".join(lines) + "\n"))
        lines = ["# Frame list with one line of data per frame:",
                 "#   FRAME_ID, RIG_ID, RIG_FROM_WORLD[QW, QX, QY, QZ, TX, TY, TZ], NUM_DATA_IDS, DATA_IDS[] as "
                 "(SENSOR_TYPE, SENSOR_ID, DATA_ID)", f"# Number of frames: {n_img}"]
        for i, (c, cid) in enumerate(zip(cameras, cam_ids), start=1):
            lines.append(f"{i} {cid} {fmt_floats(quaternion_from_rotation(c.R))} {fmt_floats(c.t)} 1 CAMERA {cid} {i}")
        out.append(("frames", "\n".join(lines) + "\n"))
    return out


def _write_binary_files(cams, cameras, cam_ids, names, pts, rigs, obs=None):
    out = []
    b = bytearray(struct.pack("<Q", len(cams)))
    for cid, m, w, h, p in cams:
        b += struct.pack("<IiQQ", cid, COLMAP_MODELS[m][0], w, h) + struct.pack(f"<{len(p)}d", *p)
    out.append(("cameras", bytes(b)))
    b = bytearray(struct.pack("<Q", len(cameras)))
    for i, (c, cid, name) in enumerate(zip(cameras, cam_ids, names), start=1):
        b += struct.pack("<I4d3dI", i, *quaternion_from_rotation(c.R), *c.t, cid)
        b += name.encode("utf-8") + b"\x00"
        if obs is None:
            b += struct.pack("<Q", 0)
        else:
            pid, uv = obs[0][i - 1]
            rec = np.zeros(len(pid), dtype=[("x", "<f8"), ("y", "<f8"), ("id", "<i8")])
            rec["x"], rec["y"], rec["id"] = uv[:, 0], uv[:, 1], pid + 1
            b += struct.pack("<Q", len(pid)) + rec.tobytes()
    out.append(("images", bytes(b)))
    n_pts = 0 if pts is None else len(pts[0])
    b = bytearray(struct.pack("<Q", n_pts))
    if pts is not None:
        for k, (p, c) in enumerate(zip(pts[0], pts[1].tolist()), start=1):
            if obs is None:
                b += struct.pack("<Q3d3BdQ", k, *p, *c, -1.0, 0)
            else:
                tr = obs[1][k - 1]
                b += struct.pack("<Q3d3BdQ", k, *p, *c, float(obs[2][k - 1]), len(tr))
                b += np.asarray(tr, dtype="<u4").tobytes()
    out.append(("points3D", bytes(b)))
    if rigs:
        b = bytearray(struct.pack("<Q", len(cams)))
        for cid, *_ in cams:
            b += struct.pack("<IIiI", cid, 1, _CAMERA_SENSOR, cid)
        out.append(("rigs", bytes(b)))
        b = bytearray(struct.pack("<Q", len(cameras)))
        for i, (c, cid) in enumerate(zip(cameras, cam_ids), start=1):
            b += struct.pack("<II4d3dI", i, cid, *quaternion_from_rotation(c.R), *c.t, 1)
            b += struct.pack("<iIQ", _CAMERA_SENSOR, cid, i)
        out.append(("frames", bytes(b)))
    return out


# ------------------------------------------------------------------------------------------- readers
def _model_kind(folder: Path, binary: bool | None) -> bool:
    has_bin = (folder / "cameras.bin").is_file() and (folder / "images.bin").is_file()
    has_txt = (folder / "cameras.txt").is_file() and (folder / "images.txt").is_file()
    if binary is None:
        if not (has_bin or has_txt):
            raise InputError("no COLMAP model here (expected cameras.txt + images.txt or cameras.bin + images.bin)",
                             path=folder)
        return has_bin
    if binary and not has_bin:
        raise InputError("no binary COLMAP model here (cameras.bin + images.bin)", path=folder)
    if not binary and not has_txt:
        raise InputError("no text COLMAP model here (cameras.txt + images.txt)", path=folder)
    return binary


def read_colmap(folder, binary: bool | None = None) -> list[Camera]:
    """The registered images of a COLMAP model as :class:`Camera` objects (in image-id order).

    ``binary=None`` reads the binary model when present, else the text one. Camera names are
    the image names.
    """
    folder = Path(folder)
    if folder.is_file():
        folder = folder.parent
    if _model_kind(folder, binary):
        cams = _read_cameras_bin(folder / "cameras.bin")
        images = _read_images_bin(folder / "images.bin")
        src = folder / "images.bin"
    else:
        cams = _read_cameras_txt(folder / "cameras.txt")
        images = _read_images_txt(folder / "images.txt")
        src = folder / "images.txt"
    out = []
    for iid in sorted(images):
        q, t, cid, name = images[iid]
        if cid not in cams:
            raise InputError(f"image {iid} ({name}) refers to camera {cid}, which cameras lacks", path=src,
                             field="CAMERA_ID")
        model, w, h, params, csrc = cams[cid]
        out.append(camera_from_colmap_params(model, w, h, params, R=rotation_from_quaternion(q), t=t, name=name,
                                             source=csrc))
    return out


def read_colmap_points3d(folder, binary: bool | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(xyz (N,3) float64, rgb (N,3) uint8, error (N,)) of a COLMAP model's points3D (tracks skipped)."""
    folder = Path(folder)
    if _model_kind(folder, binary):
        path = folder / "points3D.bin"
        data = _read_bytes(path)
        rd = _Reader(data, path)
        n = rd.unpack("<Q", "number of points")[0]
        xyz, rgb, err = np.empty((n, 3)), np.empty((n, 3), np.uint8), np.empty(n)
        for k in range(n):
            _, x, y, z, r, g, b, e, length = rd.unpack("<Q3d3BdQ", f"point {k}")
            xyz[k], rgb[k], err[k] = (x, y, z), (r, g, b), e
            rd.skip(8 * length, f"track of point {k}")
        return xyz, rgb, err
    path = folder / "points3D.txt"
    rows = []
    for ln_no, ln in enumerate(read_text_file(path, "COLMAP points3D.txt").splitlines(), start=1):
        ln = ln.strip()
        if not ln or ln.startswith("#"):
            continue
        tok = ln.split()
        try:
            rows.append([float(v) for v in tok[1:8]])
        except ValueError:
            raise InputError(f"line {ln_no}: malformed point", path=path, field="POINT3D") from None
        if len(rows[-1]) != 7:
            raise InputError(f"line {ln_no}: expected ID X Y Z R G B ERROR", path=path, field="POINT3D")
    a = np.array(rows, dtype=np.float64).reshape(-1, 7)
    return a[:, :3].copy(), a[:, 3:6].astype(np.uint8), a[:, 6].copy()


def _read_cameras_txt(path: Path) -> dict:
    cams = {}
    for ln_no, ln in enumerate(read_text_file(path, "COLMAP cameras.txt").splitlines(), start=1):
        ln = ln.strip()
        if not ln or ln.startswith("#"):
            continue
        tok = ln.split()
        try:
            cid, model, w, h = int(tok[0]), tok[1], int(tok[2]), int(tok[3])
            params = [float(v) for v in tok[4:]]
        except (ValueError, IndexError):
            raise InputError(f"line {ln_no}: expected CAMERA_ID MODEL WIDTH HEIGHT PARAMS[], got {ln[:80]!r}",
                             path=path, field="CAMERA") from None
        cams[cid] = (model, w, h, params, f"{path}:{ln_no}")
    return cams


def _read_images_txt(path: Path) -> dict:
    images = {}
    lines = read_text_file(path, "COLMAP images.txt").splitlines()
    declared = None  # COLMAP's header comment "# Number of images: N, mean observations per image: M"
    mean_obs = None
    n_obs = 0  # observations read (POINTS2D entries with a 3D point: POINT3D_ID ≠ -1, what COLMAP's mean counts)
    i = 0
    while i < len(lines):
        ln = lines[i].strip()
        i += 1
        if ln.startswith("#"):
            m = re.match(r"#\s*Number of images:\s*(\d+)(?:\s*,\s*mean observations per image:\s*([0-9.eE+-]+))?", ln)
            if m and declared is None:
                declared = int(m.group(1))
                try:
                    mean_obs = None if m.group(2) is None else float(m.group(2))
                except ValueError:
                    mean_obs = None
            continue
        if not ln:
            continue
        tok = ln.split()
        try:
            iid = int(tok[0])
            q = [float(v) for v in tok[1:5]]
            t = [float(v) for v in tok[5:8]]
            cid = int(tok[8])
            name = tok[9]
        except (ValueError, IndexError):
            raise InputError(f"line {i}: expected IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME, got {ln[:80]!r}",
                             path=path, field="IMAGE") from None
        if len(q) != 4 or len(t) != 3 or not np.isfinite(q + t).all() or np.linalg.norm(q) == 0:
            raise InputError(f"line {i}: bad pose of image {iid}", path=path, field="IMAGE")
        images[iid] = (q, t, cid, name)
        if i < len(lines):  # the POINTS2D line (possibly empty) follows every image line; the last may be absent
            n_obs += _count_points2d(lines[i], path, i + 1, iid)
        i += 1
    if declared is not None and len(images) < declared:
        raise InputError(f"the header declares {declared} images, the file holds {len(images)}; the file is "
                         "truncated (or the header comment is stale: correct it)", path=path, field="Number of images")
    if mean_obs is not None and declared:
        want = mean_obs * declared
        if n_obs < want - max(0.5, 1e-5 * want):
            raise InputError(f"the header declares {mean_obs:g} observations per image ({round(want)} in all), the "
                             f"POINTS2D lines hold {n_obs}; the file is truncated (or the header comment is stale: "
                             "correct it)", path=path, field="mean observations per image")
    if declared is not None and len(images) > declared:
        log.warning("%s: the header declares %d images, the file holds %d (a stale header comment?); reading all",
                    path, declared, len(images))
    return images


def _count_points2d(line: str, path: Path, ln_no: int, iid: int) -> int:
    """Check an images.txt POINTS2D line (``X Y POINT3D_ID`` triplets, ID -1 for none); the number of entries with
    a 3D point. The readers' callers use no observations, so they are checked, not kept."""
    tok = line.split()
    if len(tok) % 3:
        raise InputError(f"line {ln_no}: the POINTS2D line of image {iid} has {len(tok)} values, not a multiple of 3 "
                         "(X Y POINT3D_ID triplets); the line is cut off or malformed", path=path, field="POINTS2D")
    try:
        xy = np.array([float(v) for j, v in enumerate(tok) if j % 3 != 2])
        ids = np.array([int(v) for v in tok[2::3]], dtype=np.int64)
    except ValueError as e:
        raise InputError(f"line {ln_no}: the POINTS2D line of image {iid} is malformed ({e}; expected X Y POINT3D_ID "
                         "triplets: two numbers and an integer id, -1 for none)", path=path, field="POINTS2D") from None
    if not np.isfinite(xy).all():
        raise InputError(f"line {ln_no}: the POINTS2D line of image {iid} has non-finite pixel coordinates", path=path,
                         field="POINTS2D")
    return int((ids != -1).sum())


def _read_bytes(path: Path) -> bytes:
    try:
        return path.read_bytes()
    except FileNotFoundError:
        raise InputError("COLMAP model file not found", path=path) from None
    except OSError as e:
        raise InputError(f"cannot read COLMAP model file: {e.strerror or e}", path=path) from None


class _Reader:
    def __init__(self, data: bytes, path: Path):
        self.data, self.pos, self.path = data, 0, path

    def unpack(self, fmt: str, what: str):
        n = struct.calcsize(fmt)
        if self.pos + n > len(self.data):
            raise InputError(f"file ends inside {what} (offset {self.pos}, {len(self.data)} bytes); the file is "
                             "truncated", path=self.path, field=what)
        v = struct.unpack_from(fmt, self.data, self.pos)
        self.pos += n
        return v

    def skip(self, n: int, what: str):
        if self.pos + n > len(self.data):
            raise InputError(f"file ends inside {what}; the file is truncated", path=self.path, field=what)
        self.pos += n

    def cstring(self, what: str) -> str:
        end = self.data.find(b"\x00", self.pos)
        if end < 0:
            raise InputError(f"file ends inside {what}; the file is truncated", path=self.path, field=what)
        s = self.data[self.pos:end].decode("utf-8", "replace")
        self.pos = end + 1
        return s


def _read_cameras_bin(path: Path) -> dict:
    rd = _Reader(_read_bytes(path), path)
    cams = {}
    for k in range(rd.unpack("<Q", "number of cameras")[0]):
        cid, mid, w, h = rd.unpack("<IiQQ", f"camera {k}")
        if mid in _MODEL_BY_ID:
            n = len(COLMAP_MODELS[_MODEL_BY_ID[mid]][1])
        elif mid in _NUM_PARAMS_OTHER:
            n = _NUM_PARAMS_OTHER[mid]
        else:
            raise InputError(f"camera {cid}: unknown model id {mid}", path=path, field="model_id")
        params = rd.unpack(f"<{n}d", f"parameters of camera {cid}")
        cams[cid] = (mid, w, h, list(params), f"{path} (camera {cid})")
    return cams


def _read_images_bin(path: Path) -> dict:
    rd = _Reader(_read_bytes(path), path)
    images = {}
    for k in range(rd.unpack("<Q", "number of images")[0]):
        vals = rd.unpack("<I4d3dI", f"image {k}")
        iid, q, t, cid = vals[0], list(vals[1:5]), list(vals[5:8]), vals[8]
        name = rd.cstring(f"name of image {iid}")
        n2d = rd.unpack("<Q", f"points2D count of image {iid}")[0]
        rd.skip(24 * n2d, f"points2D of image {iid}")
        images[iid] = (q, t, cid, name)
    return images


# ------------------------------------------------------------------------------------------- pycolmap
def rigid3d_from_pose(R, t):
    """``pycolmap.Rigid3d`` (cam_from_world) from a world→camera ``R``, ``t``."""
    from .._colmap import pycolmap

    return pycolmap.Rigid3d(np.hstack([np.asarray(R, dtype=np.float64).reshape(3, 3),
                                       np.asarray(t, dtype=np.float64).reshape(3, 1)]))


def pose_from_rigid3d(rigid) -> tuple[np.ndarray, np.ndarray]:
    """World→camera ``(R, t)`` of a ``pycolmap.Rigid3d`` cam_from_world."""
    m = np.asarray(rigid.matrix(), dtype=np.float64)
    return m[:, :3].copy(), m[:, 3].copy()


def camera_to_pycolmap(camera: Camera, camera_id: int = 1, model: str | None = None):
    """``pycolmap.Camera`` with ``camera``'s intrinsics (COLMAP pixel convention)."""
    from .._colmap import pycolmap

    m, params = colmap_params(camera, model)
    return pycolmap.Camera(model=m, width=camera.width, height=camera.height, params=params, camera_id=camera_id)


def camera_from_pycolmap(cam, image=None, name: str | None = None) -> Camera:
    """:class:`Camera` from a ``pycolmap.Camera`` and, optionally, its ``pycolmap.Image`` (pose, name)."""
    R = t = None
    if image is not None:
        if not image.has_pose:
            raise InputError(f"image {image.name!r} is not registered (has no pose)", field="image")
        R, t = pose_from_rigid3d(image.cam_from_world())
        if name is None:
            name = image.name
    return camera_from_colmap_params(cam.model.name, cam.width, cam.height, np.asarray(cam.params), R=R, t=t,
                                     name=name or "")


def reconstruction_from_cameras(cameras: Sequence[Camera], *, points3d=None, colors=None, image_names=None,
                                share_intrinsics: bool = True, model: str | None = None):
    """A ``pycolmap.Reconstruction`` holding ``cameras`` (trivial rigs and frames) and optional points.

    Image ids are 1, 2, … in the order of ``cameras``; camera ids 1, 2, … per distinct intrinsics.
    """
    from .._colmap import pycolmap

    cameras = list(cameras)
    names = resolve_names(cameras, image_names)
    cams, cam_ids = _model_layout(cameras, share_intrinsics, model)
    rec = pycolmap.Reconstruction()
    for cid, m, w, h, params in cams:
        rec.add_camera_with_trivial_rig(pycolmap.Camera(model=m, width=w, height=h, params=params, camera_id=cid))
    for i, (c, cid, name) in enumerate(zip(cameras, cam_ids, names), start=1):
        img = pycolmap.Image(name=name, camera_id=cid, image_id=i)
        rec.add_image_with_trivial_frame(img, rigid3d_from_pose(c.R, c.t))
    pts = split_points(points3d, colors)
    if pts is not None:
        for p, c in zip(*pts):
            rec.add_point3D(p, pycolmap.Track(), c)
    return rec


def cameras_from_reconstruction(rec) -> list[Camera]:
    """The registered images of a ``pycolmap.Reconstruction`` as cameras, in image-id order."""
    out = []
    for iid in sorted(rec.reg_image_ids()):
        img = rec.image(iid)
        out.append(camera_from_pycolmap(rec.camera(img.camera_id), img))
    return out


"""nerfstudio / instant-ngp ``transforms.json``: writer and reader.

Layout (nerfstudio's data format)::

    {"camera_model": "OPENCV", "fl_x", "fl_y", "cx", "cy", "w", "h", "k1", "k2", "k3", "k4", "p1", "p2",
     "frames": [{"file_path": "images/IMG_0001.jpg", "transform_matrix": 4×4, [per-frame intrinsics]}]}

Intrinsics shared by all cameras go at the top level; otherwise every frame carries its own
(nerfstudio reads per-frame values first).

Conventions:

* **Axes**: ``transform_matrix`` is camera→world with OpenGL/Blender camera axes (x right, **y up,
  z back**): ``c2w_gl = c2w_cv · diag(1, −1, −1, 1)`` where ``c2w_cv = [Rᵀ | C]`` is photoreg's.
  The world frame is left as it is (``ns-process-data`` also permutes and recentres the world and
  records that in ``applied_transform``; the reader can undo it with ``undo_applied_transform``).
* **Pixels**: nerfstudio casts the ray of pixel ``(i, j)`` through ``(j + 0.5, i + 0.5)``
  (``Cameras.get_image_coords(pixel_offset=0.5)``), i.e. the top-left pixel's centre is at
  ``(0.5, 0.5)`` like COLMAP's: ``cx_ns = cx + 0.5``, ``cy_ns = cy + 0.5`` (its COLMAP importer
  copies COLMAP's cx unchanged, consistently).
* **Distortion**: ``OPENCV`` is OpenCV's model with an extra ``k4 r⁸`` radial term (nerfstudio's
  ``radial_and_tangential_undistort``: ``x' = x d + 2 p1 x y + p2 (r² + 2x²)``), so k1 k2 k3 p1 p2
  map one to one and k4 must be 0. ``PINHOLE``/``SIMPLE_PINHOLE`` (no distortion) are read too;
  fisheye and equirectangular models raise :class:`InputError`.

instant-ngp / NeRF-synthetic files with only ``camera_angle_x`` (and no ``w``/``h``) are read by
taking the size from the image file (``fl_x = w / (2 tan(camera_angle_x / 2))``, centred ``cx``).
"""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ..camera import Camera
from ..errors import InputError
from .cameras import atomic_write, image_size, located, read_text_file, resolve_names

__all__ = ["write_transforms_json", "read_transforms_json", "GL_FROM_CV"]

log = logging.getLogger(__name__)

#: right-multiplying a camera→world matrix by this switches OpenCV ↔ OpenGL camera axes (its own inverse)
GL_FROM_CV = np.diag([1.0, -1.0, -1.0, 1.0])
PIXEL_OFFSET = 0.5
_INTR = ("fl_x", "fl_y", "cx", "cy", "w", "h", "k1", "k2", "k3", "k4", "p1", "p2")


def _intrinsics(c: Camera) -> dict:
    k1, k2, p1, p2, k3 = (float(v) for v in c.dist)
    return {"fl_x": c.fx, "fl_y": c.fy, "cx": c.cx + PIXEL_OFFSET, "cy": c.cy + PIXEL_OFFSET, "w": c.width,
            "h": c.height, "k1": k1, "k2": k2, "k3": k3, "k4": 0.0, "p1": p1, "p2": p2}


def write_transforms_json(path, cameras: Sequence[Camera], *, image_names=None, image_dir: str | None = "images",
                          extra: dict | None = None) -> Path:
    """Write ``cameras`` as a nerfstudio ``transforms.json`` (``camera_model`` OPENCV).

    ``file_path`` is ``<image_dir>/<name>`` (just the name when ``image_dir`` is None or empty).
    ``extra`` adds top-level keys (e.g. ``{"ply_file_path": "points.ply"}``).
    """
    path = Path(path)
    cameras = list(cameras)
    names = resolve_names(cameras, image_names)
    intr = [_intrinsics(c) for c in cameras]
    shared = all(d == intr[0] for d in intr)
    doc: dict = {"camera_model": "OPENCV"}
    if shared:
        doc.update(intr[0])
    frames = []
    for c, n, d in zip(cameras, names, intr):
        fr = {"file_path": f"{image_dir.rstrip('/')}/{n}" if image_dir else n,
              "transform_matrix": (c.cam_to_world @ GL_FROM_CV).tolist()}
        if not shared:
            fr.update(d)
        frames.append(fr)
    doc["frames"] = frames
    if extra:
        doc.update(extra)
    return atomic_write(path, json.dumps(doc, indent=2) + "\n")


def _num(d: dict, key: str, path, where: str) -> float:
    try:
        v = float(d[key])
    except (TypeError, ValueError):
        raise InputError(f"{where}: {key!r} is not a number: {d[key]!r}", path=path, field=key) from None
    if not math.isfinite(v):
        raise InputError(f"{where}: {key!r} is not finite", path=path, field=key)
    return v


def _frame_image(path: Path, file_path: str) -> Path | None:
    p = path.parent / file_path
    if p.is_file():
        return p
    for suf in (".png", ".jpg", ".jpeg", ".PNG", ".JPG"):
        q = p.with_name(p.name + suf)
        if q.is_file():
            return q
    return None


def read_transforms_json(path, *, image_dir: str | None = "images", undo_applied_transform: bool = False
                         ) -> list[Camera]:
    """Cameras of a ``transforms.json`` in frame order.

    Names are the frames' ``file_path`` without a leading ``./`` and ``<image_dir>/`` (the
    writer's default layout). ``undo_applied_transform`` maps poses back through the inverse of
    a recorded ``applied_transform`` (3×4 or 4×4) into the original world frame.
    """
    path = Path(path)
    text = read_text_file(path, "transforms.json")
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as e:
        raise InputError(f"not valid JSON ({e.msg} at line {e.lineno} column {e.colno})", path=path,
                         field="json") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("frames"), list):
        raise InputError("no 'frames' list; not a nerfstudio transforms.json", path=path, field="frames")
    A = None
    if undo_applied_transform and doc.get("applied_transform") is not None:
        a = np.asarray(doc["applied_transform"], dtype=np.float64)
        A = np.eye(4)
        A[: a.shape[0], :] = a
        A = np.linalg.inv(A)
    out = []
    for i, fr in enumerate(doc["frames"]):
        where = f"frame {i}"
        if not isinstance(fr, dict) or "transform_matrix" not in fr or "file_path" not in fr:
            raise InputError(f"{where} lacks file_path or transform_matrix", path=path, field="frames")
        d = {**{k: v for k, v in doc.items() if k in _INTR or k in ("camera_model", "camera_angle_x",
                                                                    "camera_angle_y")}, **fr}
        model = str(d.get("camera_model", "OPENCV")).upper()
        if model not in ("OPENCV", "PINHOLE", "SIMPLE_PINHOLE", "PERSPECTIVE"):
            raise InputError(f"{where}: camera_model {model} is not supported (OPENCV, PINHOLE)", path=path,
                             field="camera_model")
        file_path = str(fr["file_path"])
        if "w" in d and "h" in d:
            w, h = int(_num(d, "w", path, where)), int(_num(d, "h", path, where))
        else:
            img = _frame_image(path, file_path)
            if img is None:
                raise InputError(f"{where}: no w/h and the image {file_path!r} is not there to measure", path=path,
                                 field="w")
            w, h = image_size(img)
        if "fl_x" in d:
            fx = _num(d, "fl_x", path, where)
            fy = _num(d, "fl_y", path, where) if "fl_y" in d else fx
        elif "camera_angle_x" in d:
            fx = 0.5 * w / math.tan(0.5 * _num(d, "camera_angle_x", path, where))
            fy = 0.5 * h / math.tan(0.5 * _num(d, "camera_angle_y", path, where)) if "camera_angle_y" in d else fx
        else:
            raise InputError(f"{where}: no focal length (fl_x or camera_angle_x)", path=path, field="fl_x")
        cx = _num(d, "cx", path, where) if "cx" in d else w / 2
        cy = _num(d, "cy", path, where) if "cy" in d else h / 2
        k = {n: (_num(d, n, path, where) if n in d else 0.0) for n in ("k1", "k2", "k3", "k4", "p1", "p2")}
        if k["k4"] != 0:
            raise InputError(f"{where}: k4 = {k['k4']} cannot be represented (photoreg uses k1 k2 p1 p2 k3)",
                             path=path, field="k4")
        if model != "OPENCV" and any(k.values()):
            raise InputError(f"{where}: {model} with distortion coefficients", path=path, field="camera_model")
        try:
            T = np.asarray(fr["transform_matrix"], dtype=np.float64)
        except (TypeError, ValueError):
            raise InputError(f"{where}: transform_matrix is not numeric", path=path, field="transform_matrix") from None
        if T.shape not in ((4, 4), (3, 4)) or not np.isfinite(T).all():
            raise InputError(f"{where}: transform_matrix must be 4×4 (or 3×4), got {T.shape}", path=path,
                             field="transform_matrix")
        if T.shape == (3, 4):
            T = np.vstack([T, [0, 0, 0, 1]])
        if A is not None:
            T = A @ T
        c2w = T @ GL_FROM_CV
        Rc2w = c2w[:3, :3]
        if np.abs(Rc2w.T @ Rc2w - np.eye(3)).max() > 1e-6 or np.linalg.det(Rc2w) < 0:
            raise InputError(f"{where}: the rotation part of transform_matrix is not a rotation", path=path,
                             field="transform_matrix")
        R = Rc2w.T
        name = file_path.removeprefix("./")
        if image_dir:
            name = name.removeprefix(image_dir.rstrip("/") + "/")
        if name.startswith("../") or name.startswith("/"):  # images kept elsewhere (register: ../../photos/)
            name = Path(name).name
        with located(path, where):
            out.append(Camera(w, h, fx, fy, cx - PIXEL_OFFSET, cy - PIXEL_OFFSET,
                              [k["k1"], k["k2"], k["p1"], k["p2"], k["k3"]], R, -R @ c2w[:3, 3], name))
    return out

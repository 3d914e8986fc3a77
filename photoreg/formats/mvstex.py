"""mvs-texturing (``texrecon``) / MVE ``.cam`` files: one per image, beside the image of the same stem.

Layout (mvs-texturing README, "Within a scene folder a .cam file has to be given for each image")::

    tx ty tz R00 R01 R02 R10 R11 R12 R20 R21 R22      world → camera: x_cam = R X + t
    f d0 d1 paspect ppx ppy

Intrinsics are MVE's ``CameraInfo`` (``fill_calibration``): with ``paspect = fy / fx``, a landscape
image (``w / h · paspect ≥ 1``) has ``fx = f · w``, a portrait one ``fy = f · h`` (f is normalized by
the larger side); the principal point is ``(ppx · w, ppy · h)`` in MVE pixels, whose top-left pixel
centre is ``(0.5, 0.5)`` (mvs-texturing's ``get_pixel_coords`` subtracts 0.5), so ``cx = ppx · w − 0.5``
in OpenCV pixels. MVE's axes are OpenCV's (x right, y down, z forward). ``d0 d1`` are MVE's radial
distortion, which mvs-texturing does not apply to its images: the writer takes distortion-free cameras
(resample the photos first, as ``register`` does for this export) and writes ``0 0``.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ..camera import Camera
from ..errors import InputError
from .cameras import atomic_write, fmt_floats, image_size, read_text_file, resolve_names

__all__ = ["write_mvstex_cameras", "read_mvstex_cameras", "mvstex_lines", "camera_from_mvstex"]

_IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".tif", ".tiff", ".JPG", ".JPEG", ".PNG", ".TIF", ".TIFF")


def mvstex_lines(camera: Camera) -> str:
    """The two lines of ``camera``'s ``.cam`` file (distortion-free cameras only)."""
    if camera.has_distortion:
        raise InputError(f"camera {camera.name!r} has lens distortion, which mvs-texturing does not apply: "
                         "write the photos undistorted into a distortion-free camera", field="dist")
    w, h = camera.width, camera.height
    paspect = camera.fy / camera.fx
    f = camera.fy / h if (w / h) * paspect < 1.0 else camera.fx / w
    ext = fmt_floats([*camera.t, *np.asarray(camera.R).reshape(-1)])
    intr = fmt_floats([f, 0.0, 0.0, paspect, (camera.cx + 0.5) / w, (camera.cy + 0.5) / h])
    return f"{ext}\n{intr}\n"


def camera_from_mvstex(text: str, width: int, height: int, *, name: str = "", path=None) -> Camera:
    """A camera from the text of a ``.cam`` file and its image's size."""
    tok = text.split()
    try:
        v = [float(x) for x in tok[:18]]
    except ValueError:
        raise InputError("expected 18 numbers (t, R row-major, then f d0 d1 paspect ppx ppy)", path=path) from None
    if len(v) < 18 or not np.isfinite(v).all():
        raise InputError(f"expected 18 numbers (t, R row-major, then f d0 d1 paspect ppx ppy), got {len(v)}",
                         path=path)
    t, R = np.array(v[:3]), np.array(v[3:12]).reshape(3, 3)
    f, d0, d1, paspect, ppx, ppy = v[12:18]
    if not (f > 0 and paspect > 0):
        raise InputError(f"focal length {f} and pixel aspect {paspect} must be positive (f = 0: an unregistered "
                         "view)", path=path, field="f")
    if (width / height) * paspect < 1.0:
        fy = f * height
        fx = fy / paspect
    else:
        fx = f * width
        fy = fx * paspect
    # MVE's d0 d1 distort the normalized radius as 1 + d0 r² + d1 r⁴ (Bundler's model): OpenCV's k1 k2
    return Camera(width, height, fx, fy, ppx * width - 0.5, ppy * height - 0.5, dist=[d0, d1, 0, 0, 0], R=R, t=t,
                  name=name)


def write_mvstex_cameras(folder, cameras: Sequence[Camera], *, image_names=None) -> list[Path]:
    """``<stem>.cam`` per camera in ``folder`` (the images, same stems, go beside them)."""
    folder = Path(folder)
    names = resolve_names(cameras, image_names)
    stems = [Path(n).stem for n in names]
    shared = sorted({s for s in stems if stems.count(s) > 1})
    if shared:
        clash = "; ".join(" and ".join(n for n in names if Path(n).stem == s) for s in shared)
        raise InputError(f"photos share a file stem ({clash}): mvs-texturing pairs <stem>.cam with one <stem>.jpg; "
                         "rename one of them", field="image_names")
    folder.mkdir(parents=True, exist_ok=True)
    return [atomic_write(folder / f"{s}.cam", mvstex_lines(c)) for c, s in zip(cameras, stems)]


def read_mvstex_cameras(folder, *, image_dir=None) -> list[Camera]:
    """The cameras of a mvs-texturing scene folder: every ``<stem>.cam`` with its image (the size) in the folder
    or in ``image_dir``."""
    folder = Path(folder)
    files = sorted(folder.glob("*.cam"))
    if not files:
        raise InputError("no .cam files in this folder", path=folder)
    out = []
    for p in files:
        img = next((d / f"{p.stem}{s}" for d in (folder, Path(image_dir) if image_dir else folder)
                    for s in _IMAGE_SUFFIXES if (d / f"{p.stem}{s}").is_file()), None)
        if img is None:
            raise InputError(f"no image {p.stem}.jpg/.png beside it (its size normalizes the focal length)", path=p)
        w, h = image_size(img)
        out.append(camera_from_mvstex(read_text_file(p, "mvs-texturing camera"), w, h, name=img.name, path=p))
    return out

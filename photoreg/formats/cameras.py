"""Calibrated camera files: one entry point to write and read every supported format.

``write_cameras(dest, cameras, fmt)`` and ``read_cameras(path, fmt=None)`` dispatch to the
format modules; each module handles its own conventions and documents them:

============== ============================================== ===========================================
``fmt``        what is written                                convention handled in
============== ============================================== ===========================================
``colmap``     ``cameras.txt images.txt points3D.txt``        :mod:`.colmap` (pixel centre at 0.5)
               (+ ``rigs.txt frames.txt``, COLMAP ≥ 3.12)
``colmap-bin`` the same as ``.bin``                           :mod:`.colmap`
``metashape``  Agisoft Metashape cameras XML                  :mod:`.metashape` (camera→world, principal
                                                              point from the image centre, P1/P2 swapped)
``bundler``    ``bundle.out`` v0.3 + ``list.txt``             :mod:`.bundler` (−Z view, y up, centre origin)
``pmvs``       ``txt/NNNNNNNN.txt`` 3×4 P matrices            :mod:`.pmvs` (undistorted images only)
``opencv``     one ``<image>.json`` per camera                :mod:`.opencv_json`
``nerfstudio`` ``transforms.json``                            :mod:`.nerfstudio` (OpenGL axes, +0.5 px)
============== ============================================== ===========================================

Every reader returns :class:`~photoreg.camera.Camera` objects in photoreg's own conventions
(world→camera pose, OpenCV pixel centres, OpenCV ``k1 k2 p1 p2 k3``). Writers write atomically
(temporary name, then rename) and return the paths they wrote.

This module also holds the small helpers the format modules share (atomic writes, number
formatting that round-trips float64 exactly, image-size probing, image-name resolution).
"""

from __future__ import annotations

import logging
import os
from collections.abc import Sequence
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from ..camera import Camera
from ..errors import InputError

__all__ = ["FORMATS", "write_cameras", "read_cameras", "detect_camera_format", "read_camera_file",
           "read_camera_entries", "is_kitti_calib", "is_camera_model", "read_posed_cameras"]

log = logging.getLogger(__name__)

#: the formats ``write_cameras`` / ``read_cameras`` understand
FORMATS = ["colmap", "colmap-bin", "metashape", "bundler", "pmvs", "opencv", "nerfstudio", "mvstex", "openmvs"]
_ALIASES = {"colmap-text": "colmap", "colmap-txt": "colmap", "colmap_text": "colmap", "colmap-binary": "colmap-bin",
            "colmap_bin": "colmap-bin", "agisoft": "metashape", "photoscan": "metashape", "bundle": "bundler",
            "opencv-json": "opencv", "opencv_json": "opencv", "json": "opencv", "transforms": "nerfstudio",
            "instant-ngp": "nerfstudio", "mvs-texturing": "mvstex", "texrecon": "mvstex", "mve": "mvstex",
            "mvs": "openmvs"}
_POINT_FORMATS = {"colmap", "colmap-bin", "bundler", "openmvs"}


# ------------------------------------------------------------------------------------------- helpers
def fmt_float(v) -> str:
    """Shortest decimal text that reads back as exactly the same float64."""
    return repr(float(v))


def fmt_floats(values, sep: str = " ") -> str:
    return sep.join(repr(float(v)) for v in np.asarray(values, dtype=np.float64).ravel())


def atomic_write(path, data: str | bytes) -> Path:
    """Write ``data`` to ``path`` through a temporary name and a rename; returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        if isinstance(data, bytes):
            tmp.write_bytes(data)
        else:
            with open(tmp, "w", encoding="utf-8", newline="\n") as f:
                f.write(data)
        os.replace(tmp, path)
    except OSError as e:
        try:
            tmp.unlink(missing_ok=True)
        except OSError:  # e.g. the name is too long to exist at all
            pass
        raise InputError(f"cannot write file: {e.strerror or e}", path=path) from None
    return path


def read_text_file(path, what: str) -> str:
    path = Path(path)
    try:
        return path.read_text(encoding="utf-8", errors="replace")
    except FileNotFoundError:
        raise InputError(f"{what} not found", path=path) from None
    except OSError as e:
        raise InputError(f"cannot read {what}: {e.strerror or e}", path=path) from None


@contextmanager
def located(path, where: str = ""):
    """Give an :class:`InputError` raised inside (e.g. by ``Camera(...)``) the file and entry it came from."""
    try:
        yield
    except InputError as e:
        if e.path is not None:
            raise
        msg = str(e)
        if e.field is not None:
            msg = msg.removeprefix(f"[{e.field}] ")
        raise InputError(f"{where}: {msg}" if where else msg, path=path, field=e.field) from None


def image_size(path) -> tuple[int, int]:
    """(width, height) of an image file, decoding only its header where Pillow reads the format (OpenCV decodes the
    rest). A missing, empty or truncated file raises :class:`InputError` naming it, even where its header is intact
    (:func:`~photoreg.formats.read_image_bytes`, the check :func:`~photoreg.formats.read_image` makes)."""
    import io

    from PIL import Image

    from . import read_image, read_image_bytes

    path = Path(path)
    what = "image (to find its size)"
    data = read_image_bytes(path, what)
    try:
        with Image.open(io.BytesIO(data)) as im:
            return int(im.size[0]), int(im.size[1])
    except (OSError, ValueError, Image.DecompressionBombError):  # a format Pillow lacks (Radiance .hdr, ...)
        pass
    img = read_image(path, what)  # OpenCV; names the file where it cannot decode it either
    return int(img.shape[1]), int(img.shape[0])


def resolve_names(cameras: Sequence[Camera], image_names=None, default: str = "{i:08d}.jpg") -> list[str]:
    """Image names for ``cameras``: ``image_names``, else each camera's ``name``, else ``default``.

    Names must be unique (every format keys its cameras by image name).
    """
    if image_names is not None:
        names = [str(n) for n in image_names]
        if len(names) != len(cameras):
            raise InputError(f"{len(names)} image names given for {len(cameras)} cameras", field="image_names")
    else:
        names = [c.name or default.format(i=i) for i, c in enumerate(cameras)]
    seen: dict[str, int] = {}
    for i, n in enumerate(names):
        if n in seen:
            raise InputError(f"image name {n!r} is used by cameras {seen[n]} and {i}; names must be unique "
                             "(pass image_names=)", field="image_names")
        seen[n] = i
    return names


def split_points(points3d, colors=None) -> tuple[np.ndarray, np.ndarray] | None:
    """Normalize the optional points argument: ``(N,3)``, ``(N,6)`` xyz+rgb, or ``(xyz, rgb)``.

    Colours are 0–255; float colours that are all ≤ 1 are taken as 0–1 and scaled. Without
    colours, points are grey (128).
    """
    if points3d is None:
        return None
    if isinstance(points3d, tuple | list) and len(points3d) == 2 and np.ndim(points3d[0]) == 2:
        points3d, colors = points3d
    xyz = np.asarray(points3d, dtype=np.float64)
    if xyz.ndim != 2 or xyz.shape[1] not in (3, 6):
        raise InputError(f"points3d must be (N, 3) or (N, 6) xyz+rgb, got shape {xyz.shape}", field="points3d")
    if xyz.shape[1] == 6:
        if colors is None:
            colors = xyz[:, 3:]
        xyz = xyz[:, :3]
    if colors is None:
        rgb = np.full((len(xyz), 3), 128, dtype=np.uint8)
    else:
        c = np.asarray(colors)
        if c.shape != (len(xyz), 3):
            raise InputError(f"colors must be (N, 3) for {len(xyz)} points, got {c.shape}", field="colors")
        if np.issubdtype(c.dtype, np.floating) and c.size and c.max() <= 1.0:
            c = c * 255.0
        rgb = np.clip(np.rint(c.astype(np.float64)), 0, 255).astype(np.uint8)
    return xyz, rgb


# ------------------------------------------------------------------------------------------- dispatch
def _canonical(fmt: str) -> str:
    f = str(fmt).strip().lower()
    f = _ALIASES.get(f, f)
    if f not in FORMATS:
        raise InputError(f"unknown camera format {fmt!r}; choose one of {', '.join(FORMATS)}", field="fmt")
    return f


def write_cameras(folder_or_path, cameras: Sequence[Camera], fmt: str, *, points3d=None, image_names=None,
                  **opts) -> list[Path]:
    """Write ``cameras`` in ``fmt`` (one of :data:`FORMATS`); returns the files written.

    ``folder_or_path`` is a folder for ``colmap``, ``colmap-bin``, ``pmvs`` and ``opencv``; for
    ``metashape`` (``cameras.xml``), ``bundler`` (``bundle.out`` + ``list.txt``) and ``nerfstudio``
    (``transforms.json``) either a folder or the file itself. ``points3d`` — ``(N,3)``, ``(N,6)``
    xyz+rgb or ``(xyz, rgb)`` — goes to COLMAP's ``points3D`` and Bundler's point section (other
    formats ignore it with a log message). ``image_names`` overrides the cameras' names. Other
    keyword options go to the format's writer (see each module).
    """
    f = _canonical(fmt)
    cameras = list(cameras)
    if not cameras:
        raise InputError("no cameras to write", path=folder_or_path)
    for i, c in enumerate(cameras):
        if not isinstance(c, Camera):
            raise InputError(f"cameras[{i}] is a {type(c).__name__}, not a Camera", field="cameras")
    if points3d is not None and f not in _POINT_FORMATS:
        log.info("%s: the %s format holds no 3D points; points3d ignored", folder_or_path, f)
        points3d = None
    dest = Path(folder_or_path)
    if f in ("colmap", "colmap-bin"):
        from .colmap import write_colmap

        return write_colmap(dest, cameras, binary=(f == "colmap-bin"), points3d=points3d, image_names=image_names,
                            **opts)
    if f == "metashape":
        from .metashape import write_metashape_xml

        path = dest if dest.suffix.lower() == ".xml" else dest / "cameras.xml"
        return [write_metashape_xml(path, cameras, image_names=image_names, **opts)]
    if f == "bundler":
        from .bundler import write_bundler

        return write_bundler(dest, cameras, image_names=image_names, points3d=points3d, **opts)
    if f == "pmvs":
        from .pmvs import write_pmvs_cameras

        return write_pmvs_cameras(dest, cameras, image_names=image_names, **opts)
    if f == "opencv":
        from .opencv_json import write_opencv_cameras

        return write_opencv_cameras(dest, cameras, image_names=image_names, **opts)
    if f == "mvstex":
        from .mvstex import write_mvstex_cameras

        return write_mvstex_cameras(dest, cameras, image_names=image_names, **opts)
    if f == "openmvs":
        from .openmvs import write_openmvs

        return write_openmvs(dest, cameras, image_names=image_names, points3d=split_points(points3d), **opts)
    from .nerfstudio import write_transforms_json

    path = dest if dest.suffix.lower() == ".json" else dest / "transforms.json"
    return [write_transforms_json(path, cameras, image_names=image_names, **opts)]


def _head(path: Path, n: int = 4096) -> str:
    try:
        with open(path, "rb") as fh:
            return fh.read(n).decode("utf-8", "replace")
    except OSError as e:
        raise InputError(f"cannot read file: {e.strerror or e}", path=path) from None


def detect_camera_format(path) -> str:
    """The format (one of :data:`FORMATS`) of a camera file or folder, from its names and contents."""
    path = Path(path)
    if not path.exists():
        raise InputError("camera file or folder not found", path=path)
    if path.is_dir():
        for sub in (path, path / "sparse", path / "sparse" / "0"):
            if (sub / "cameras.bin").is_file() and (sub / "images.bin").is_file():
                return "colmap-bin"
            if (sub / "cameras.txt").is_file() and (sub / "images.txt").is_file():
                return "colmap"
        if (path / "txt").is_dir() and any((path / "txt").glob("*.txt")):
            return "pmvs"  # before Bundler: a PMVS folder made from Bundler may keep its bundle.out
        if (path / "bundle.out").is_file() or (path / "bundle" / "bundle.out").is_file():
            return "bundler"
        if (path / "transforms.json").is_file():
            return "nerfstudio"
        if (path / "cameras.xml").is_file():
            return "metashape"
        if (path / "scene.mvs").is_file() or len(list(path.glob("*.mvs"))) == 1:
            return "openmvs"
        xmls = sorted(path.glob("*.xml"))
        if len(xmls) == 1 and "<document" in _head(xmls[0]):
            return "metashape"
        if any("camera_matrix" in _head(p) for p in sorted(path.glob("*.json"))[:3]):
            return "opencv"
        if any(path.glob("*.cam")):
            return "mvstex"
        raise InputError("no camera files recognised in this folder (looked for COLMAP cameras/images, bundle.out, "
                         "transforms.json, txt/ P matrices, a Metashape XML, OpenCV JSON, mvs-texturing .cam, .mvs)",
                         path=path)
    name, suf = path.name.lower(), path.suffix.lower()
    if name in ("cameras.txt", "images.txt", "points3d.txt", "rigs.txt", "frames.txt"):
        return "colmap"
    if name in ("cameras.bin", "images.bin", "points3d.bin", "rigs.bin", "frames.bin"):
        return "colmap-bin"
    head = _head(path)
    if suf == ".out" or head.startswith("# Bundle file"):
        return "bundler"
    if suf == ".cam":
        return "mvstex"
    if suf == ".mvs" or head.startswith("MVSI"):
        return "openmvs"
    if head.lstrip().startswith("CONTOUR"):
        return "pmvs"
    if "<document" in head or "<chunk" in head:
        return "metashape"
    if "<opencv_storage" in head or head.startswith("%YAML") or suf in (".yml", ".yaml"):
        return "opencv"
    if suf == ".json":
        if '"frames"' in head or "transform_matrix" in head:
            return "nerfstudio"
        return "opencv"
    raise InputError(f"unknown camera file format (suffix {suf or 'none'!r}); supported: {', '.join(FORMATS)}",
                     path=path)


def read_cameras(path, fmt: str | None = None, **opts) -> list[Camera]:
    """Read the cameras of a file or folder; the format is detected when ``fmt`` is None.

    Keyword options go to the format's reader (e.g. ``image_sizes=`` for Bundler, whose files
    do not store the image size).
    """
    path = Path(path)
    f = detect_camera_format(path) if fmt is None else _canonical(fmt)
    if f in ("colmap", "colmap-bin"):
        from .colmap import read_colmap

        if path.is_file():
            path = path.parent
        elif not (path / "cameras.txt").exists() and not (path / "cameras.bin").exists():
            for sub in (path / "sparse", path / "sparse" / "0"):
                if (sub / "cameras.txt").exists() or (sub / "cameras.bin").exists():
                    path = sub
                    break
        return read_colmap(path, binary=None if fmt is None else (f == "colmap-bin"), **opts)
    if f == "metashape":
        from .metashape import read_metashape_xml

        if path.is_dir():
            cand = path / "cameras.xml"
            path = cand if cand.is_file() else next(iter(sorted(path.glob("*.xml"))), cand)
        return read_metashape_xml(path, **opts)
    if f == "bundler":
        from .bundler import read_bundler

        if path.is_dir():
            path = path / "bundle.out" if (path / "bundle.out").is_file() else path / "bundle" / "bundle.out"
        return read_bundler(path, **opts)
    if f == "pmvs":
        from .pmvs import read_pmvs_camera, read_pmvs_cameras

        return read_pmvs_cameras(path, **opts) if path.is_dir() else [read_pmvs_camera(path, **opts)]
    if f == "opencv":
        from .opencv_json import read_opencv_camera, read_opencv_cameras

        return read_opencv_cameras(path, **opts) if path.is_dir() else [read_opencv_camera(path, **opts)]
    if f == "mvstex":
        from .mvstex import read_mvstex_cameras

        return read_mvstex_cameras(path if path.is_dir() else path.parent, **opts)
    if f == "openmvs":
        from .openmvs import mvs_cameras, read_mvs

        if path.is_dir():
            path = path / "scene.mvs" if (path / "scene.mvs").is_file() else next(iter(sorted(path.glob("*.mvs"))))
        return mvs_cameras(read_mvs(path), **opts)
    from .nerfstudio import read_transforms_json

    return read_transforms_json(path / "transforms.json" if path.is_dir() else path, **opts)


# ------------------------------------------------------------------------------------------- one camera
def is_kitti_calib(path) -> bool:
    """Whether ``path`` looks like a KITTI calibration (it names ``Tr_velo_to_cam``)."""
    try:
        with open(path, "rb") as f:
            head = f.read(8192)
    except OSError:
        return False
    return b"Tr_velo_to_cam" in head or b"Tr_velo_cam" in head


def read_camera_entries(path, image_size=None) -> list[tuple[set[str], dict | Camera]]:
    """The cameras of a single-camera file, each with the names it answers to.

    ``path``: our camera JSON (``Camera.to_dict``; a ``{"camera": …}`` report such as ``locate``'s
    ``camera.json``; a ``{"cameras": [...]}`` list such as a synthetic ``ground_truth.json``, whose
    entries also answer to their ``image`` name and stem; or a bare list), a Strecha ``.camera`` file,
    or a KITTI ``calib/*.txt`` (camera ``P2`` in the Velodyne frame, ``image_size`` (w, h) or the size
    of the matching ``image_2`` photo). JSON entries stay dicts until one is chosen.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError("camera file not found", path=path)
    if path.suffix.lower() == ".camera":
        from .strecha import read_strecha_camera

        cam = read_strecha_camera(path)
        return [({cam.name} - {""}, cam)]
    if path.suffix.lower() == ".txt":  # camera files in .txt are KITTI calibrations (its error names what lacks)
        from .kitti import read_calib

        cam = read_calib(path, image_size)
        return [({cam.name} - {""}, cam)]
    import json

    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as e:
        raise InputError(f"cannot parse camera JSON: {e}", path=path) from None
    if isinstance(data, dict) and "camera_matrix" in data:  # an OpenCV camera JSON (our opencv/ export)
        from .opencv_json import read_opencv_camera

        cam = read_opencv_camera(path)
        return [({cam.name, Path(cam.name).stem} - {""}, cam)]
    if isinstance(data, dict) and isinstance(data.get("frames"), list):  # nerfstudio transforms.json
        from .nerfstudio import read_transforms_json

        return [({c.name, Path(c.name).name, Path(c.name).stem} - {""}, c) for c in read_transforms_json(path)]
    if isinstance(data, dict) and ("cameras" in data or "views" in data):
        entries = data.get("cameras", data.get("views"))
        if isinstance(entries, dict):
            entries = list(entries.values())
    elif isinstance(data, dict):
        entries = [data["camera"] if isinstance(data.get("camera"), dict) else data]
    else:
        entries = data
    if not isinstance(entries, list) or not entries:
        raise InputError("expected a camera object, a list of them or a 'cameras' list", path=path, field="cameras")
    for i, e in enumerate(entries):
        if not isinstance(e, dict):
            raise InputError(f"entry {i} is {e!r}"[:200] + "; expected a camera object (width, height, fx, fy, cx, "
                             "cy, dist, R, t)", path=path, field=f"cameras[{i}]")

    def names(e):
        out = {str(e.get("name", ""))}
        if e.get("image"):
            out |= {str(e["image"]), Path(str(e["image"])).name, Path(str(e["image"])).stem}
        return out - {""}

    return [(names(e), e) for e in entries]


def is_camera_model(path) -> bool:
    """Whether ``path`` is a camera folder or a multi-camera file of :func:`read_cameras`' formats (COLMAP,
    Metashape XML, Bundler, PMVS, OpenMVS ``.mvs``, register's ``cameras/``, ...) rather than a file of
    :func:`read_camera_entries` (our JSON, Strecha ``.camera``, KITTI calibration)."""
    path = Path(path)
    if path.is_dir() or path.suffix.lower() == ".mvs":
        return True
    if not path.is_file() or path.suffix.lower() in (".json", ".camera"):
        return False
    try:
        detect_camera_format(path)
    except InputError:  # a KITTI calibration, a scan or a mesh
        return False
    return True


def _name_list(names: list[str], limit: int = 10) -> str:
    """``a, b, c`` — at most ``limit`` names, then how many more."""
    more = len(names) - limit
    return ", ".join(names[:limit]) + (f", … and {more} more" if more > 0 else "")


def read_camera_file(path, name: str | None = None, *, image=None, image_size=None) -> Camera:
    """One :class:`Camera` from a camera file: the formats of :func:`read_camera_entries`, or any camera file
    or folder :func:`read_posed_cameras` reads (COLMAP, Metashape XML, Bundler, register's ``cameras/``, ...),
    whose cameras answer to their name, its file name and its stem.

    A file with several cameras needs ``name``, or ``image`` (a photo path whose name or stem one of
    them answers to); otherwise the error lists the names it holds.
    """
    path = Path(path)
    if is_camera_model(path):
        entries = [({c.name, Path(c.name).name, Path(c.name).stem} - {""}, c) for c in read_posed_cameras(path)]
    else:
        entries = read_camera_entries(path, image_size)
    # one name per camera in messages: the longest without a folder (the image file name where there is one)
    labels = sorted(max((x for x in n if "/" not in x), key=len, default=min(n, default="?")) for n, _ in entries)
    if name is None and image is not None and len(entries) > 1:
        for cand in (Path(image).name, Path(image).stem):
            if any(cand in n for n, _ in entries):
                name = cand
                break
    if name is not None:
        hits = [e for n, e in entries if name in n]
        if not hits:
            raise InputError(f"no camera named {name!r}; known: {_name_list(labels)}", path=path, field="name")
        entry = hits[0]
    elif len(entries) == 1:
        entry = entries[0][1]
    else:
        raise InputError(f"holds {len(entries)} cameras; choose one by name ({_name_list(labels)})",
                         path=path, field="name")
    return entry if isinstance(entry, Camera) else Camera.from_dict(entry, source=path)


# ------------------------------------------------------------------------------------------- posed cameras
_POSE_KEYS = ("R", "t")  # what Camera.from_dict reads


def read_posed_cameras(path, *, image_dir=None) -> list[Camera]:
    """Every posed camera of a file or folder, for steps that need poses (texturing).

    Accepted: our camera JSON in every form :func:`read_camera_entries` takes (and OpenCV JSON /
    ``transforms.json`` files); an OpenMVS ``.mvs`` scene; any format of :func:`read_cameras` (COLMAP
    text/binary folders, Metashape XML, Bundler — image sizes from ``image_dir`` —, PMVS ``txt/``,
    OpenCV JSON folders); and ``register``'s ``cameras/`` folder (its ``opencv/`` export, else
    ``colmap/``). An entry of our JSON without a pose (``R``/``t``) is an error, not the identity.
    """
    path = Path(path)
    if not path.exists():
        raise InputError("camera file or folder not found", path=path)
    if path.is_dir():
        for sub in ("opencv", "colmap", "colmap-bin", "metashape"):  # register's cameras/ folder
            if (path / sub).is_dir() and not (path / "cameras.txt").exists():
                return read_posed_cameras(path / sub, image_dir=image_dir)
    if path.is_file() and path.suffix.lower() == ".mvs":
        from .openmvs import mvs_cameras, read_mvs

        return mvs_cameras(read_mvs(path))
    if path.is_file() and path.suffix.lower() == ".json":
        out = []
        for i, (_, e) in enumerate(read_camera_entries(path)):
            if isinstance(e, dict):
                missing = [k for k in _POSE_KEYS if k not in e]
                if missing:
                    raise InputError(f"camera {i} ({e.get('name', '?')!r}) has no pose: field {missing[0]!r} is "
                                     "missing (texturing needs posed cameras)", path=path, field=missing[0])
                e = Camera.from_dict(e, source=path)
            out.append(e)
        return out
    opts = {}
    if detect_camera_format(path) in ("bundler", "mvstex") and image_dir is not None:
        opts["image_dir"] = image_dir
    cams = read_cameras(path, **opts)
    if not cams:
        raise InputError("no posed cameras in this file", path=path)
    return cams

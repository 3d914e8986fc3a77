"""Bundler ``bundle.out`` (v0.3) + ``list.txt``: writer and reader.

Layout (Bundler v0.3 user manual)::

    # Bundle file v0.3
    <num_cameras> <num_points>
    <f> <k1> <k2>                 per camera, 5 lines: focal (px), radial distortion
    <R row 0> / <R row 1> / <R row 2>
    <t>
    <x y z> / <r g b> / <n> <cam key x y> × n      per point, 3 lines (the view list)

An unregistered camera is all zeros (f = 0); the readers skip it. ``list.txt`` names the image
of each camera, one a line (the first token; ``name 0 <focal>`` lines are allowed).

Convention (Bundler manual)::

    P  = R X + t                      (Bundler camera: x right, y UP, looking down −Z)
    p  = −P / P.z                     (perspective division)
    p' = f · (1 + k1 ‖p‖² + k2 ‖p‖⁴) · p

and ``p'`` is in pixels from the image centre, x right and **y up**; the image spans
``[−w/2, w/2] × [−h/2, h/2]``. In photoreg terms: ``R = diag(1,−1,−1) · R_bundler``,
``t = diag(1,−1,−1) · t_bundler``; ``p = (x, −y)`` of the normalized OpenCV point, so
``‖p‖ = r`` and the distortion is exactly OpenCV's ``k1 k2`` (p1 = p2 = k3 = 0) with ``fx = fy = f``;
pixels ``u = p'_x + (w−1)/2``, ``v = (h−1)/2 − p'_y`` (the image centre is at ``(w−1)/2`` in OpenCV's
pixel-centre convention — the same centre Bundle2PMVS uses for its PMVS ``K``). Bundler's own
``RadialUndistort`` resamples about ``w/2`` instead, half a pixel off; that touches its
undistorted images, not these cameras.

Bundler cannot store the image size, a principal point off the centre, ``fx ≠ fy`` or
tangential / k3 distortion: the writer refuses such cameras (``strict=True``) or approximates
them with a warning; the reader takes the sizes from ``image_sizes=`` or the image files.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..camera import Camera
from ..errors import InputError
from .cameras import atomic_write, fmt_floats, image_size, located, read_text_file, resolve_names, split_points

__all__ = ["BundleFile", "read_bundle_out", "read_bundler", "write_bundler", "camera_from_bundler",
           "bundler_from_camera", "read_list_file"]

log = logging.getLogger(__name__)

_FLIP = np.diag([1.0, -1.0, -1.0])


@dataclass
class BundleFile:
    """The raw contents of a ``bundle.out`` (Bundler's conventions, all cameras incl. unregistered)."""

    version: float
    f: np.ndarray  # (n,)
    k: np.ndarray  # (n, 2) k1 k2
    R: np.ndarray  # (n, 3, 3) Bundler world→camera rotations
    t: np.ndarray  # (n, 3)
    points: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    colors: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.uint8))
    views: list = field(default_factory=list)  # per point: (k, 4) array of camera, key, x, y

    @property
    def registered(self) -> np.ndarray:
        return self.f != 0


# ------------------------------------------------------------------------------------------- conversion
def camera_from_bundler(f: float, k1: float, k2: float, R, t, width: int, height: int, name: str = "") -> Camera:
    """photoreg :class:`Camera` of one Bundler camera (see the module docstring)."""
    return Camera(width, height, f, f, (width - 1) / 2, (height - 1) / 2, [k1, k2, 0.0, 0.0, 0.0],
                  _FLIP @ np.asarray(R, dtype=np.float64).reshape(3, 3),
                  _FLIP @ np.asarray(t, dtype=np.float64).reshape(3), name)


def bundler_from_camera(camera: Camera, strict: bool = True, tol_px: float = 1e-6):
    """``(f, k1, k2, R_bundler, t_bundler)`` of ``camera``; refuses what Bundler cannot hold.

    ``strict=False`` approximates instead (f = mean of fx, fy; principal point and p1 p2 k3
    dropped) with a warning.
    """
    k1, k2, p1, p2, k3 = (float(v) for v in camera.dist)
    problems = []
    if abs(camera.fx - camera.fy) > 1e-9 * camera.fy:
        problems.append(f"fx={camera.fx} ≠ fy={camera.fy}")
    if abs(camera.cx - (camera.width - 1) / 2) > tol_px or abs(camera.cy - (camera.height - 1) / 2) > tol_px:
        problems.append(f"principal point ({camera.cx}, {camera.cy}) is not the image centre "
                        f"({(camera.width - 1) / 2}, {(camera.height - 1) / 2})")
    if p1 or p2 or k3:
        problems.append(f"p1={p1}, p2={p2}, k3={k3} (Bundler has only k1, k2)")
    if problems:
        msg = f"camera {camera.name!r} cannot be written exactly to Bundler: " + "; ".join(problems)
        if strict:
            raise InputError(msg + "; resample the image to a centred, square-pixel camera, or pass strict=False "
                             "to approximate", field="camera")
        log.warning("%s (approximated)", msg)
    f = camera.fy if abs(camera.fx - camera.fy) <= 1e-9 * camera.fy else 0.5 * (camera.fx + camera.fy)
    return f, k1, k2, _FLIP @ camera.R, _FLIP @ camera.t


def _view_lists(observations, cameras, n: int) -> list[str]:
    """Per point the view-list line ``<m> <cam key x y> …`` (Bundler pixels: centre origin, y up)."""
    if observations is None:
        return ["0"] * n
    if len(observations) != len(cameras):
        raise InputError(f"{len(observations)} observation lists for {len(cameras)} cameras", field="observations")
    entries: list[list[str]] = [[] for _ in range(n)]
    for ci, (c, ob) in enumerate(zip(cameras, observations)):
        pid = np.asarray(ob[0], dtype=np.int64).reshape(-1)
        uv = np.asarray(ob[1], dtype=np.float64).reshape(-1, 2)
        if len(pid) != len(uv) or (len(pid) and (pid.min() < 0 or pid.max() >= n)):
            raise InputError(f"observations of camera {ci}: {len(pid)} point indices (0…{n - 1} expected) for "
                             f"{len(uv)} pixels", field="observations")
        if not np.isfinite(uv).all():
            raise InputError(f"observations of camera {ci}: pixel coordinates are not finite", field="observations")
        x = uv[:, 0] - (c.width - 1) / 2
        y = (c.height - 1) / 2 - uv[:, 1]
        for key, (j, xx, yy) in enumerate(zip(pid.tolist(), x.tolist(), y.tolist())):
            entries[j].append(f"{ci} {key} {xx:.4f} {yy:.4f}")
    return [" ".join([str(len(e))] + e) for e in entries]


# ------------------------------------------------------------------------------------------- reading
class _Tokens:
    """Whitespace tokens with their line numbers (Bundler reads with fscanf, so layout is free)."""

    def __init__(self, text: str, path: Path, start_line: int):
        self.tok: list[str] = []
        self.line: list[int] = []
        for no, ln in enumerate(text.splitlines()[start_line:], start=start_line + 1):
            parts = ln.split()
            self.tok += parts
            self.line += [no] * len(parts)
        self.i = 0
        self.path = path

    def numbers(self, n: int, what: str, expect: str) -> list[float]:
        if self.i + n > len(self.tok):
            raise InputError(f"file ends inside {what} (expected {expect}); the file is truncated", path=self.path,
                             field=what)
        try:
            v = [float(x) for x in self.tok[self.i:self.i + n]]
        except ValueError:
            bad = next(x for x in self.tok[self.i:self.i + n] if not _is_float(x))
            ln = self.line[self.i + self.tok[self.i:self.i + n].index(bad)]
            raise InputError(f"line {ln}: {what}: {bad!r} is not a number", path=self.path, field=what) from None
        self.i += n
        return v

    def integer(self, what: str) -> int:
        v = self.numbers(1, what, "an integer")[0]
        if v != int(v) or v < 0:
            raise InputError(f"line {self.line[self.i - 1]}: {what} must be a non-negative integer, got {v}",
                             path=self.path, field=what)
        return int(v)


def _is_float(x: str) -> bool:
    try:
        float(x)
        return True
    except ValueError:
        return False


def read_bundle_out(path) -> BundleFile:
    """Parse a ``bundle.out`` (v0.1–v0.3) into a :class:`BundleFile`; malformed files raise InputError."""
    path = Path(path)
    text = read_text_file(path, "Bundler bundle.out")
    lines = text.splitlines()
    if not lines:
        raise InputError("the file is empty", path=path, field="header")
    first = lines[0].strip()
    start = 1
    version = 0.1
    if first.startswith("#") or first.startswith("v"):
        try:
            version = float(first.lstrip("#").strip().removeprefix("Bundle file").strip().lstrip("v"))
        except ValueError:
            raise InputError(f"unreadable header {first[:60]!r}; expected '# Bundle file v0.3'", path=path,
                             field="header") from None
    else:
        start = 0
    if version >= 0.4:
        raise InputError(f"Bundle file v{version} is not supported (v0.1–v0.3 are)", path=path, field="header")
    tk = _Tokens(text, path, start)
    n_cam = tk.integer("number of cameras")
    n_pts = tk.integer("number of points")
    f = np.zeros(n_cam)
    k = np.zeros((n_cam, 2))
    R = np.zeros((n_cam, 3, 3))
    t = np.zeros((n_cam, 3))
    for i in range(n_cam):
        if version < 0.2:
            f[i] = tk.numbers(1, f"camera {i} focal", "f")[0]
        else:
            f[i], k[i, 0], k[i, 1] = tk.numbers(3, f"camera {i} intrinsics", "f k1 k2")
        R[i] = np.array(tk.numbers(9, f"camera {i} rotation", "3 rows of 3 numbers")).reshape(3, 3)
        t[i] = tk.numbers(3, f"camera {i} translation", "3 numbers")
        if f[i] != 0 and abs(np.linalg.det(R[i]) - 1) > 1e-3:
            raise InputError(f"camera {i}: R is not a rotation (det {np.linalg.det(R[i]):.4f})", path=path,
                             field=f"camera {i} rotation")
    pts = np.zeros((n_pts, 3))
    cols = np.zeros((n_pts, 3), np.uint8)
    views = []
    per_view = 4 if version >= 0.3 else 2
    for j in range(n_pts):
        pts[j] = tk.numbers(3, f"point {j} position", "x y z")
        cols[j] = np.clip(np.rint(tk.numbers(3, f"point {j} color", "r g b")), 0, 255)
        nv = tk.integer(f"point {j} view count")
        v = np.array(tk.numbers(nv * per_view, f"point {j} view list", f"{nv} × (camera key x y)"))
        v = v.reshape(nv, per_view)
        if per_view == 2:
            v = np.hstack([v, np.full((nv, 2), np.nan)])
        if nv and (v[:, 0].max() >= n_cam or v[:, 0].min() < 0):
            raise InputError(f"point {j}: view list refers to a camera ≥ {n_cam}", path=path,
                             field=f"point {j} view list")
        views.append(v)
    return BundleFile(version, f, k, R, t, pts, cols, views)


def read_list_file(path) -> list[str]:
    """Image names of a Bundler ``list.txt`` (first token of each non-empty line)."""
    path = Path(path)
    return [ln.split()[0] for ln in read_text_file(path, "Bundler list file").splitlines() if ln.strip()]


def _find_list(bundle_path: Path) -> Path | None:
    for cand in (bundle_path.parent / "list.txt", bundle_path.parent.parent / "list.txt"):
        if cand.is_file():
            return cand
    return None


def read_bundler(path, list_path=None, *, image_names=None, image_sizes=None, image_dir=None) -> list[Camera]:
    """Registered cameras of a ``bundle.out`` as photoreg cameras, in file order.

    Names come from ``image_names`` (one per camera of the file, registered or not), else from
    ``list_path`` (default: ``list.txt`` next to the bundle file or one folder up), else
    ``camera_NNNN``. Image sizes, which Bundler does not store, come from ``image_sizes`` — one
    ``(w, h)`` for all, a list per camera, or a dict by name — else from the image files
    (relative to the list file, the bundle file or ``image_dir``).
    """
    path = Path(path)
    b = read_bundle_out(path)
    n = len(b.f)
    list_file = None
    if image_names is not None:
        names = [str(x) for x in image_names]
    else:
        list_file = Path(list_path) if list_path is not None else _find_list(path)
        names = read_list_file(list_file) if list_file is not None else [f"camera_{i:04d}" for i in range(n)]
    if len(names) < n:
        raise InputError(f"{len(names)} image names for {n} cameras", path=list_file or path, field="image names")
    sizes = _sizes(image_sizes, names, n, path, list_file, image_dir, b.registered)
    out = []
    for i in np.flatnonzero(b.registered):
        w, h = sizes[i]
        with located(path, f"camera {i} ({names[i]})"):
            out.append(camera_from_bundler(b.f[i], b.k[i, 0], b.k[i, 1], b.R[i], b.t[i], w, h, names[i]))
    return out


def _sizes(image_sizes, names, n, path, list_file, image_dir, registered) -> list[tuple[int, int] | None]:
    if image_sizes is not None:
        if isinstance(image_sizes, dict):
            missing = [names[i] for i in range(n) if registered[i] and names[i] not in image_sizes]
            if missing:
                raise InputError(f"image_sizes lacks {missing[:3]}", path=path, field="image_sizes")
            return [tuple(image_sizes[names[i]]) if names[i] in image_sizes else None for i in range(n)]
        arr = np.asarray(image_sizes)
        if arr.shape == (2,):
            return [(int(arr[0]), int(arr[1]))] * n
        if arr.shape == (n, 2):
            return [(int(a), int(b)) for a, b in arr]
        raise InputError(f"image_sizes must be (w, h), {n} pairs or a dict by name; got shape {arr.shape}",
                         path=path, field="image_sizes")
    roots = [p for p in (list_file.parent if list_file else None, path.parent, Path(image_dir) if image_dir else None)
             if p is not None]
    out: list[tuple[int, int] | None] = []
    for i in range(n):
        if not registered[i]:
            out.append(None)
            continue
        cands = [r / names[i] for r in roots] + [r / Path(names[i]).name for r in roots]
        found = next((c for c in cands if c.is_file()), None)
        if found is None:
            raise InputError(f"camera {i} ({names[i]}): image not found to get its size (Bundler files do not store "
                             "it); pass image_sizes=(w, h) or image_dir=", path=path, field="image_sizes")
        out.append(image_size(found))
    return out


# ------------------------------------------------------------------------------------------- writing
def write_bundler(dest, cameras: Sequence[Camera], *, image_names=None, points3d=None, colors=None,
                  observations=None, strict: bool = True, list_name: str = "list.txt") -> list[Path]:
    """Write ``bundle.out`` (v0.3) and ``list.txt``; ``dest`` is a folder or the ``.out`` path.

    Points (``points3d`` (N,3) + ``colors``) get their view lists from ``observations``: one
    ``(point_index (k,), uv (k, 2))`` per camera, ``uv`` in that camera's (OpenCV) pixels; the key of an
    observation is its index in the camera's list (there are no ``.key`` files). Without
    ``observations`` the view lists are empty; Bundle2PMVS / CMVS need them (``vis.dat``). Returns both paths.
    """
    dest = Path(dest)
    bundle = dest if dest.suffix.lower() == ".out" else dest / "bundle.out"
    cameras = list(cameras)
    names = resolve_names(cameras, image_names)
    for nm in names:
        if any(ch.isspace() for ch in nm):
            raise InputError(f"image name {nm!r} contains whitespace, which list.txt cannot hold",
                             field="image_names")
    pts = split_points(points3d, colors)
    n_pts = 0 if pts is None else len(pts[0])
    lines = ["# Bundle file v0.3", f"{len(cameras)} {n_pts}"]
    for c in cameras:
        f, k1, k2, Rb, tb = bundler_from_camera(c, strict=strict)
        lines.append(fmt_floats([f, k1, k2]))
        lines += [fmt_floats(row) for row in Rb]
        lines.append(fmt_floats(tb))
    if pts is not None:
        views = _view_lists(observations, cameras, len(pts[0]))
        for p, col, vl in zip(pts[0], pts[1].tolist(), views):
            lines += [fmt_floats(p), f"{col[0]} {col[1]} {col[2]}", vl]
    elif observations is not None:
        raise InputError("observations need points3d", field="observations")
    list_path = bundle.parent / list_name
    return [atomic_write(bundle, "\n".join(lines) + "\n"), atomic_write(list_path, "\n".join(names) + "\n")]

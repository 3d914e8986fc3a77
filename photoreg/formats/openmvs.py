"""OpenMVS binary scenes (``.mvs``, "MVSI" stream versions 0–7): platforms, cameras, images, poses, points.

Layout (OpenMVS ``libs/MVS/Interface.h``): header ``MVSI`` + uint32 version + uint32 reserved,
then ``platforms``, ``images``, ``vertices`` (float32 position + views: uint32 image index, float32
confidence), ``verticesNormal`` (3 float32), ``verticesColor`` (3 uint8), and from version 1 the
``lines`` / ``linesNormal`` / ``linesColor`` vectors and from version 2 ``transform`` (4×4 float64).
Little-endian; a vector is a uint64 count then its elements; a string is a uint64 length then UTF-8
bytes; matrices are row-major float64. The reader parses the points on request (``points=True``, up to
version 5); :func:`write_mvs` writes version 3 (what OpenMVS's own sample scene uses; later OpenMVS
versions read it), which the round trip of that sample scene checks byte for byte.

Conventions of the format and how they map onto :class:`~photoreg.camera.Camera`:

* ``Platform.Camera.K`` is in pixels of the stored resolution when the camera stores one
  (width, height > 0), otherwise normalized by ``max(width, height)``. Integer pixel
  coordinates are pixel centres, as in photoreg (no shift needed). Images are undistorted.
* ``Pose.R`` rotates world → camera and ``Pose.C`` is the centre, so ``t = -R C``. The image pose
  composes the platform pose with the camera's pose on the platform:
  ``R = R_cam R_pose``, ``C = R_poseᵀ C_cam + C_pose``.
"""

from __future__ import annotations

import logging
import struct
from dataclasses import dataclass, field
from pathlib import Path, PureWindowsPath

import numpy as np

from ..camera import Camera
from ..errors import InputError

__all__ = ["MvsScene", "read_mvs", "write_mvs", "write_openmvs", "mvs_cameras"]

log = logging.getLogger(__name__)
NO_ID = 0xFFFFFFFF


@dataclass
class MvsScene:
    version: int
    platforms: list = field(default_factory=list)  # [{name, cameras: [{name, width, height, K, R, C}], poses}]
    images: list = field(default_factory=list)  # [{name, mask, platform, camera, pose, id}]
    source: str = ""
    vertices: np.ndarray | None = None  # (N, 3) float32, with points=True
    views: list = field(default_factory=list)  # per vertex: (image indices uint32, confidences float32)
    normals: np.ndarray | None = None  # (N, 3) float32 or empty
    colors: np.ndarray | None = None  # (N, 3) uint8 or empty
    transform: np.ndarray | None = None  # 4×4 float64

    def image_names(self) -> list[str]:
        return [Path(PureWindowsPath(im["name"]).as_posix()).name for im in self.images]


class _Stream:
    def __init__(self, data: bytes, path):
        self.b = data
        self.o = 0
        self.path = path

    def take(self, fmt: str):
        n = struct.calcsize("<" + fmt)
        if self.o + n > len(self.b):
            raise InputError(f"truncated OpenMVS scene (needed {n} bytes at offset {self.o})", path=self.path)
        v = struct.unpack_from("<" + fmt, self.b, self.o)
        self.o += n
        return v

    def u32(self) -> int:
        return self.take("I")[0]

    def count(self, what: str) -> int:
        n = self.take("Q")[0]
        if n > 10_000_000:
            raise InputError(f"implausible {what} count {n} at offset {self.o - 8}: not an OpenMVS scene?",
                             path=self.path)
        return n

    def string(self) -> str:
        n = self.count("string length")
        if self.o + n > len(self.b):
            raise InputError("truncated OpenMVS scene (string)", path=self.path)
        s = self.b[self.o:self.o + n].decode("utf-8", errors="replace")
        self.o += n
        return s

    def mat33(self) -> np.ndarray:
        return np.array(self.take("9d"), dtype=np.float64).reshape(3, 3)

    def vec3(self) -> np.ndarray:
        return np.array(self.take("3d"), dtype=np.float64)


def read_mvs(path, *, points: bool = False) -> MvsScene:
    """Parse the platforms and images of an OpenMVS ``.mvs`` scene (and its sparse points with ``points``)."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as e:
        raise InputError(f"cannot read OpenMVS scene: {e}", path=path) from None
    s = _Stream(data, path)
    version = 0
    if data[:4] == b"MVSI":
        s.o = 4
        version = s.u32()
        s.u32()
        if version > 7:
            raise InputError(f"unsupported MVSI stream version {version} (this reader knows 0–7)", path=path)
    elif len(data) < 16:
        raise InputError("not an OpenMVS scene (file too short, no 'MVSI' header)", path=path)

    platforms = []
    for _ in range(s.count("platform")):
        name = s.string()
        cams = []
        for _ in range(s.count("camera")):
            c = {"name": s.string()}
            c["band"] = s.string() if version > 3 else ""
            c["width"], c["height"] = (s.u32(), s.u32()) if version > 0 else (0, 0)
            c["K"] = s.mat33()
            c["R"] = s.mat33()
            c["C"] = s.vec3()
            cams.append(c)
        poses = [{"R": s.mat33(), "C": s.vec3()} for _ in range(s.count("pose"))]
        platforms.append({"name": name, "cameras": cams, "poses": poses})
    images = []
    for _ in range(s.count("image")):
        im = {"name": s.string()}
        im["mask"] = s.string() if version > 4 else ""
        im["platform"], im["camera"], im["pose"] = s.u32(), s.u32(), s.u32()
        im["id"] = s.u32() if version > 2 else NO_ID
        if version > 6:
            s.take("3f")  # min / avg / max depth
            for _ in range(s.count("view score")):
                s.take("II4f")
        images.append(im)
    scene = MvsScene(version, platforms, images, str(path))
    if points:
        if version > 5:
            raise InputError(f"reading the points of MVSI version {version} is not supported (≤ 5)", path=path)
        n = s.count("vertex")
        X = np.empty((n, 3), np.float32)
        for i in range(n):
            X[i] = s.take("3f")
            k = s.count("view")
            a = np.frombuffer(s.b, np.dtype([("id", "<u4"), ("c", "<f4")]), k, s.o) if k else np.zeros(0, [
                ("id", "<u4"), ("c", "<f4")])
            s.o += 8 * k
            scene.views.append((a["id"].astype(np.uint32), a["c"].astype(np.float32)))
        scene.vertices = X
        k = s.count("normal")
        scene.normals = np.array(s.take(f"{3 * k}f"), np.float32).reshape(-1, 3)
        k = s.count("colour")
        scene.colors = np.array(s.take(f"{3 * k}B"), np.uint8).reshape(-1, 3)
        if version > 0:
            for what in ("line", "line normal", "line colour"):
                if s.count(what):
                    raise InputError("scenes with lines are not supported", path=path)
            if version > 1:
                scene.transform = np.array(s.take("16d"), np.float64).reshape(4, 4)
    return scene


def _pack_string(v: str) -> bytes:
    b = v.encode("utf-8")
    return struct.pack("<Q", len(b)) + b


def write_mvs(path, scene: MvsScene) -> Path:
    """Write ``scene`` as an MVSI version 3 stream (atomically)."""
    from .cameras import atomic_write

    out = [b"MVSI", struct.pack("<II", 3, 0), struct.pack("<Q", len(scene.platforms))]
    for pl in scene.platforms:
        out += [_pack_string(pl["name"]), struct.pack("<Q", len(pl["cameras"]))]
        for c in pl["cameras"]:
            out += [_pack_string(c["name"]), struct.pack("<II", c["width"], c["height"]),
                    struct.pack("<9d", *np.asarray(c["K"], np.float64).ravel()),
                    struct.pack("<9d", *np.asarray(c["R"], np.float64).ravel()),
                    struct.pack("<3d", *np.asarray(c["C"], np.float64).ravel())]
        out.append(struct.pack("<Q", len(pl["poses"])))
        for p in pl["poses"]:
            out += [struct.pack("<9d", *np.asarray(p["R"], np.float64).ravel()),
                    struct.pack("<3d", *np.asarray(p["C"], np.float64).ravel())]
    out.append(struct.pack("<Q", len(scene.images)))
    for im in scene.images:
        out += [_pack_string(im["name"]), struct.pack("<IIII", im["platform"], im["camera"], im["pose"], im["id"])]
    X = np.zeros((0, 3), np.float32) if scene.vertices is None else np.asarray(scene.vertices, "<f4").reshape(-1, 3)
    if len(scene.views) != len(X):
        raise InputError(f"{len(X)} vertices but {len(scene.views)} view lists", path=path)
    out.append(struct.pack("<Q", len(X)))
    vt = np.dtype([("id", "<u4"), ("c", "<f4")])
    for x, (ids, conf) in zip(X, scene.views):
        a = np.empty(len(ids), vt)
        a["id"], a["c"] = ids, conf
        out += [x.tobytes(), struct.pack("<Q", len(a)), a.tobytes()]
    for arr, dt in ((scene.normals, "<f4"), (scene.colors, "u1")):
        a = np.zeros((0, 3), dt) if arr is None else np.ascontiguousarray(arr, dt).reshape(-1, 3)
        out += [struct.pack("<Q", len(a)), a.tobytes()]
    out.append(struct.pack("<QQQ", 0, 0, 0))  # lines, their normals and colours
    T = np.eye(4) if scene.transform is None else np.asarray(scene.transform, np.float64)
    out.append(struct.pack("<16d", *T.ravel()))
    return atomic_write(Path(path), b"".join(out))


def write_openmvs(path, cameras, *, image_names=None, points3d=None, observations=None) -> list[Path]:
    """An OpenMVS scene of distortion-free ``cameras`` (``scene.mvs``; images named ``image_names``, paths
    relative to the scene file). One platform per distinct intrinsics and size, a pose per image.

    ``points3d = (xyz (N, 3), rgb (N, 3) uint8)`` and ``observations`` (per camera: (point indices, uv)) become
    the sparse points with their views, which OpenMVS's densification takes its depth ranges and neighbour
    views from. Positions are float32 in the format: a georeferenced scene loses precision there (warned).
    """
    from .cameras import resolve_names

    path = Path(path)
    if path.suffix.lower() != ".mvs":
        path = path / "scene.mvs"
    cameras = list(cameras)
    names = resolve_names(cameras, image_names)
    for c in cameras:
        if c.has_distortion:
            raise InputError(f"camera {c.name!r} has lens distortion; OpenMVS images are undistorted: resample the "
                             "photo into a distortion-free camera first", field="dist")
    platforms, key_of = [], {}
    images = []
    for i, (c, n) in enumerate(zip(cameras, names)):
        key = (c.width, c.height, *np.round(c.K.ravel(), 9))
        if key not in key_of:
            key_of[key] = len(platforms)
            platforms.append({"name": f"platform{len(platforms)}", "cameras": [
                {"name": f"camera{len(platforms)}", "band": "", "width": c.width, "height": c.height, "K": c.K,
                 "R": np.eye(3), "C": np.zeros(3)}], "poses": []})
        pl = platforms[key_of[key]]
        pl["poses"].append({"R": c.R, "C": c.center})
        images.append({"name": n, "mask": "", "platform": key_of[key], "camera": 0, "pose": len(pl["poses"]) - 1,
                       "id": i})
    scene = MvsScene(3, platforms, images, str(path))
    if points3d is not None:
        xyz, rgb = points3d
        xyz = np.asarray(xyz, np.float64).reshape(-1, 3)
        if len(xyz) and np.abs(xyz).max() > 1e5:
            log.warning("%s: scene coordinates up to %.3g m are stored as float32 by OpenMVS (about %.2g m steps)",
                        path, np.abs(xyz).max(), np.spacing(np.float32(np.abs(xyz).max())))
        seen: list[list[int]] = [[] for _ in range(len(xyz))]
        for ci, (pid, _uv) in enumerate(observations or []):
            for p in np.asarray(pid, np.int64):
                seen[p].append(ci)
        keep = [k for k in range(len(xyz)) if len(seen[k]) >= 1]
        scene.vertices = xyz[keep].astype(np.float32)
        scene.views = [(np.array(sorted(set(seen[k])), np.uint32), np.zeros(len(set(seen[k])), np.float32))
                       for k in keep]
        scene.colors = np.asarray(rgb, np.uint8).reshape(-1, 3)[keep]
    return [write_mvs(path, scene)]


def _full_k(cam: dict, width: int, height: int) -> np.ndarray:
    """OpenMVS ``Platform::GetFullK``: pixel K for an image of ``width`` × ``height``."""
    K = cam["K"].copy()
    stored = cam["width"] > 0 and cam["height"] > 0
    if stored and cam["width"] == width and cam["height"] == height:
        return K
    scale = float(max(width, height)) / (float(max(cam["width"], cam["height"])) if stored else 1.0)
    normalized = K[0, 2] < 3 and K[1, 2] < 3
    K[0, 0] *= scale
    K[1, 1] *= scale
    K[0, 1] *= scale
    if normalized:
        K[0, 2] *= scale
        K[1, 2] *= scale
    else:
        K[0, 2] = (K[0, 2] + 0.5) * scale - 0.5
        K[1, 2] = (K[1, 2] + 0.5) * scale - 0.5
    return K


def mvs_cameras(scene: MvsScene, sizes: dict | None = None) -> list[Camera]:
    """One :class:`Camera` per posed image (unposed images are skipped with a warning).

    ``sizes`` maps an image name to its ``(width, height)``; needed when the scene's cameras are
    normalized (no stored resolution), optional otherwise (K is rescaled to the given size).
    """
    out = []
    names = scene.image_names()
    for im, name in zip(scene.images, names):
        if im["pose"] == NO_ID or im["platform"] >= len(scene.platforms):
            log.warning("%s: image %s has no pose; skipped", scene.source, name)
            continue
        plat = scene.platforms[im["platform"]]
        if im["camera"] >= len(plat["cameras"]) or im["pose"] >= len(plat["poses"]):
            raise InputError(f"image {name} refers to a missing camera/pose", path=scene.source)
        cam, pose = plat["cameras"][im["camera"]], plat["poses"][im["pose"]]
        size = (sizes or {}).get(name)
        if size is None:
            if not (cam["width"] > 0 and cam["height"] > 0):
                raise InputError(f"camera of {name} is normalized; give the image size", path=scene.source)
            size = (cam["width"], cam["height"])
        K = _full_k(cam, *size)
        R = cam["R"] @ pose["R"]
        C = pose["R"].T @ cam["C"] + pose["C"]
        out.append(Camera.from_K(K, size[0], size[1], R=R, t=-R @ C, name=name))
    return out

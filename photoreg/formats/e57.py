"""ASTM E57 scans and their embedded images, through pye57's libE57Format bindings.

The reader uses the low-level node API (``pye57.libe57``) rather than ``E57.read_scan`` so that
files with any subset of the optional fields read: no intensity, no colour, no row/column index,
16-bit colour, spherical coordinates only, extension fields (``nor:normalX``...).

Conventions:

* Every ``data3D`` entry is one :class:`~photoreg.scan.Scan`. Points are stored in the file's
  world frame: ``X_world = R @ X_local + t`` with ``R`` from the scan's pose quaternion
  (w, x, y, z; normalized) and ``t`` its translation — the same transform as pye57's
  ``read_scan(transform=True)``. ``station`` is that 4×4 scanner→world transform. Without a
  pose, the E57 default (identity) is used as the station only for scanner-centric scans
  (spherical coordinates or a row/column grid); unstructured clouds without a pose get
  ``station=None``.
* Spherical coordinates (range, azimuth, elevation) become cartesian as
  ``x = r cos(el) cos(az)``, ``y = r cos(el) sin(az)``, ``z = r sin(el)`` (E57 standard).
* Points whose ``cartesianInvalidState`` (or ``sphericalInvalidState`` when spherical
  coordinates are used) is not 0 are dropped (1: direction only, 2: no return).
* Intensity is kept as read (float32); ``intensity_range`` is the scan's ``intensityLimits``
  when present and non-degenerate, else the bounds of an integer intensity field, else None.
* Colour is scaled to uint8 with ``colorLimits`` (or the colour fields' declared bounds):
  integer limits map like a bit shift (0..65535 → ``v >> 8``, 0..255 unchanged), float limits
  (e.g. 0..1) are scaled and rounded.
* ``grid`` holds (rowIndex, columnIndex); ``grid_shape`` comes from ``indexBounds`` when given.
* ``images2D`` entries become :class:`~photoreg.scan.ScanImage` objects on the scan whose guid
  matches ``associatedData3DGuid`` (else on the first scan), with a lazy loader that decodes the
  JPEG/PNG blob. ``pose`` is the image sensor→world transform as the file gives it (the E57
  sensor frame; no axis convention change is made here).
* libE57Format errors (bad checksum, bad CompressedVector sections...) become
  :class:`~photoreg.errors.InputError` naming the file and the reason.
"""

from __future__ import annotations

import logging
import re
import struct
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..scan import Scan, ScanImage

__all__ = ["read_e57", "list_e57_images", "quaternion_to_matrix"]

log = logging.getLogger(__name__)

_CHUNK = 1 << 20  # points per read call

_KIND = {
    "pinholeRepresentation": "pinhole",
    "sphericalRepresentation": "spherical",
    "cylindricalRepresentation": "cylindrical",
    "visualReferenceRepresentation": "visual",
}
_DIST_KEYS = {"CV_K1": "k1", "CV_K2": "k2", "CV_K3": "k3", "CV_K4": "k4", "CV_K5": "k5", "CV_K6": "k6",
              "CV_P1": "p1", "CV_P2": "p2"}


def _libe57():
    try:
        from pye57 import libe57
    except ImportError as e:  # pragma: no cover - dependency is declared
        raise InputError(f"reading E57 needs pye57 ({e}); pip install pye57") from None
    return libe57


def _reason(exc: Exception) -> str:
    text = str(exc).strip()
    first = text.splitlines()[0] if text else type(exc).__name__
    return first.replace("**** Got an e57 exception: ", "")


def quaternion_to_matrix(w: float, x: float, y: float, z: float) -> np.ndarray:
    """Rotation matrix of the quaternion (w, x, y, z), normalized first."""
    q = np.array([w, x, y, z], dtype=np.float64)
    n = np.linalg.norm(q)
    if n < 1e-12:
        return np.eye(3)
    w, x, y, z = q / n
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


# --------------------------------------------------------------------------- node helpers
def _child(node, name):
    try:
        if node.isDefined(name):
            return node[name]
    except Exception:  # noqa: BLE001 - libE57 raises its own type for odd paths
        return None
    return None


def _value(node, name, default=None):
    c = _child(node, name)
    if c is None or not hasattr(c, "value"):
        return default
    try:
        return c.value()
    except Exception:  # noqa: BLE001
        return default


def _pose(node) -> np.ndarray | None:
    p = _child(node, "pose")
    if p is None:
        return None
    T = np.eye(4)
    rot = _child(p, "rotation")
    if rot is not None:
        T[:3, :3] = quaternion_to_matrix(_value(rot, "w", 1.0), _value(rot, "x", 0.0), _value(rot, "y", 0.0),
                                         _value(rot, "z", 0.0))
    tr = _child(p, "translation")
    if tr is not None:
        T[:3, 3] = [_value(tr, "x", 0.0), _value(tr, "y", 0.0), _value(tr, "z", 0.0)]
    return T


def _field_bounds(proto, name) -> tuple[float, float] | None:
    """Declared (min, max) of an integer / scaled-integer prototype field, else None."""
    libe57 = _libe57()
    c = _child(proto, name)
    try:
        if isinstance(c, libe57.ScaledIntegerNode):
            return float(c.scaledMinimum()), float(c.scaledMaximum())
        if isinstance(c, libe57.IntegerNode):
            return float(c.minimum()), float(c.maximum())
    except libe57.E57Exception:
        return None
    return None


def _limits(header, group: str, lo_name: str, hi_name: str) -> tuple[float, float] | None:
    g = _child(header, group)
    if g is None:
        return None
    lo, hi = _value(g, lo_name), _value(g, hi_name)
    if lo is None or hi is None:
        return None
    lo, hi = float(lo), float(hi)
    if not (np.isfinite(lo) and np.isfinite(hi)) or hi <= lo:
        return None
    return lo, hi


def _fields(struct_node) -> list[str]:
    return [struct_node.get(i).elementName() for i in range(struct_node.childCount())]


# --------------------------------------------------------------------------- raw file checks
def _cv_sections(path: Path) -> list[tuple[int, int, int, int]] | None:
    """(fileOffset, recordCount, sectionId, sectionLength) of every ``points`` CompressedVector.

    libE57Format does not look at the binary section of a CompressedVector that declares zero
    records, so a broken section there (``InvalidCVHeader.e57``) would pass silently; this
    parses the XML and section headers itself. Returns None when the layout is not understood.
    """
    try:
        with open(path, "rb") as f:
            head = f.read(48)
            if len(head) < 48 or head[:8] != b"ASTM-E57":
                return None
            _, _maj, _min, phys_len, xml_off, xml_len, page = struct.unpack("<8sIIQQQQ", head)
            if page <= 4 or xml_len > (64 << 20):
                return None

            def logical(phys: int, n: int) -> bytes:
                out = bytearray()
                pos = phys
                while len(out) < n:
                    page_start = pos - pos % page
                    avail = page_start + page - 4 - pos
                    if avail <= 0:
                        pos = page_start + page
                        continue
                    f.seek(pos)
                    chunk = f.read(min(avail, n - len(out)))
                    if not chunk:
                        break
                    out += chunk
                    pos += len(chunk)
                return bytes(out)

            xml = logical(xml_off, xml_len).decode("utf-8", "replace")
            out = []
            for m in re.finditer(r"<points\b([^>]*)>", xml):
                attrs = m.group(1)
                if "CompressedVector" not in attrs:
                    continue
                fo = re.search(r'fileOffset\s*=\s*["\'](\d+)["\']', attrs)
                rc = re.search(r'recordCount\s*=\s*["\'](\d+)["\']', attrs)
                if not fo or not rc:
                    return None
                off = int(fo.group(1))
                sid, length = -1, 0
                if 0 < off < phys_len:
                    sec = logical(off, 16)
                    if len(sec) == 16:
                        sid = sec[0]
                        length = struct.unpack("<Q", sec[8:16])[0]
                out.append((off, int(rc.group(1)), sid, length))
            return out
    except (OSError, struct.error, ValueError):
        return None


def _check_zero_record_sections(path: Path, n_scans: int) -> None:
    secs = _cv_sections(path)
    if secs is None or len(secs) != n_scans:
        return
    for i, (off, count, sid, length) in enumerate(secs):
        if count == 0 and (off < 48 or sid != 1 or length < 32):
            raise InputError(f"scan {i}: the points section header is invalid (fileOffset={off}, "
                             f"section id {sid}, length {length}); the file is corrupt — re-export it",
                             path=path, field="data3D")


# --------------------------------------------------------------------------- points
def _read_points(imf, libe57, header, path: Path, index: int) -> dict[str, np.ndarray]:
    points = _child(header, "points")
    if points is None:
        raise InputError(f"scan {index} has no points node", path=path, field="data3D")
    proto = libe57.StructureNode(points.prototype())
    names = set(_fields(proto))
    n = int(points.childCount())

    want: dict[str, type] = {}
    if {"cartesianX", "cartesianY", "cartesianZ"} <= names:
        for k in ("cartesianX", "cartesianY", "cartesianZ"):
            want[k] = np.float64
        state = "cartesianInvalidState"
    elif {"sphericalRange", "sphericalAzimuth", "sphericalElevation"} <= names:
        for k in ("sphericalRange", "sphericalAzimuth", "sphericalElevation"):
            want[k] = np.float64
        state = "sphericalInvalidState"
    else:
        raise InputError(f"scan {index} has neither cartesian nor spherical coordinates "
                         f"(fields: {sorted(names)})", path=path, field="data3D")
    if state in names:
        want[state] = np.int8
    if "intensity" in names:
        want["intensity"] = np.float32
    if {"colorRed", "colorGreen", "colorBlue"} <= names:
        for k in ("colorRed", "colorGreen", "colorBlue"):
            b = _field_bounds(proto, k)
            want[k] = np.uint16 if b is not None and b[0] >= 0 and b[1] <= 65535 else np.float32
    for k in ("rowIndex", "columnIndex"):
        if k in names:
            want[k] = np.longlong  # format "q": pye57 maps "l" (numpy int64 on Linux) to 32 bits
    normal_names = [("nor:normalX", "nor:normalY", "nor:normalZ")]
    for trio in normal_names:
        if set(trio) <= names:
            for k in trio:
                want[k] = np.float32

    # Fixed buffers, refilled by read() and copied out: pye57's read(new_buffers) overload returns
    # the capacity instead of the number of records read, so it cannot be used to read in place.
    cap = min(_CHUNK, max(n, 1))
    chunk = {k: np.zeros(cap, dtype=t) for k, t in want.items()}
    data = {k: np.zeros(n, dtype=t) for k, t in want.items()}
    total = 0
    try:
        bufs = libe57.VectorSourceDestBuffer()
        for k, arr in chunk.items():
            bufs.append(libe57.SourceDestBuffer(imf, k, arr, cap, True, True))
        reader = points.reader(bufs)  # validates the section even for zero records
        try:
            while total < n:
                got = int(reader.read())
                if got <= 0:
                    break
                got = min(got, n - total)
                for k, arr in chunk.items():
                    data[k][total:total + got] = arr[:got]
                total += got
        finally:
            reader.close()
    except libe57.E57Exception as e:
        raise InputError(f"scan {index}: cannot read points: {_reason(e)}", path=path, field="data3D") from None
    if total != n:
        log.warning("%s: scan %d declares %d points, %d read", path, index, n, total)
    return {k: v[:total] for k, v in data.items()}


def _colour_to_uint8(v: np.ndarray, lim: tuple[float, float] | None) -> np.ndarray:
    """One colour channel → uint8 given its declared (min, max)."""
    if lim is None or lim[1] <= lim[0] or lim[1] > 1e9:
        mx = float(v.max()) if v.size else 255.0
        lim = (0.0, 1.0 if mx <= 1.0 else (255.0 if mx <= 255.0 else 65535.0))
    lo, hi = lim
    if np.issubdtype(v.dtype, np.integer) and lo == 0:
        if hi == 255:
            return np.minimum(v, 255).astype(np.uint8)
        if hi == 65535:
            return (v >> 8).astype(np.uint8)
    f = v.astype(np.float32)
    if lo == int(lo) and hi == int(hi) and hi - lo >= 255:
        out = np.floor((f - lo) * np.float32(256.0 / (hi - lo + 1)))  # integer limits: like a bit shift
    else:
        out = np.round((f - lo) * np.float32(255.0 / (hi - lo)))
    return np.clip(out, 0, 255).astype(np.uint8)


def _scan_from(imf, libe57, header, path: Path, index: int) -> Scan:
    d = _read_points(imf, libe57, header, path, index)
    if "cartesianX" in d:
        local = np.stack([d["cartesianX"], d["cartesianY"], d["cartesianZ"]], axis=1)
        state = d.get("cartesianInvalidState")
        spherical = False
    else:
        r, az, el = d["sphericalRange"], d["sphericalAzimuth"], d["sphericalElevation"]
        rc = r * np.cos(el)
        local = np.stack([rc * np.cos(az), rc * np.sin(az), r * np.sin(el)], axis=1)
        state = d.get("sphericalInvalidState")
        spherical = True
    # points the file marks invalid; non-finite coordinates of valid ones are dropped and counted by load_scans
    keep = np.ones(len(local), bool) if state is None else state == 0
    n_drop = int((~keep).sum())
    if n_drop:
        log.info("%s: scan %d: dropping %d invalid point(s)", path, index, n_drop)

    pose = _pose(header)
    if keep.all():
        def sel(a):
            return a
    else:
        def sel(a):
            return a[keep]
    xyz = sel(local)
    if pose is not None and not np.array_equal(pose, np.eye(4)):
        xyz = xyz @ pose[:3, :3].T + pose[:3, 3]

    proto = libe57.StructureNode(header["points"].prototype())
    intensity = sel(d["intensity"]) if "intensity" in d else None
    irange = None
    if intensity is not None:
        irange = _limits(header, "intensityLimits", "intensityMinimum", "intensityMaximum")
        if irange is None:
            b = _field_bounds(proto, "intensity")
            if b is not None and b[1] > b[0]:
                irange = b

    rgb = None
    if "colorRed" in d:
        chans = []
        for c, lo_n, hi_n in (("colorRed", "colorRedMinimum", "colorRedMaximum"),
                              ("colorGreen", "colorGreenMinimum", "colorGreenMaximum"),
                              ("colorBlue", "colorBlueMinimum", "colorBlueMaximum")):
            lim = _limits(header, "colorLimits", lo_n, hi_n) or _field_bounds(proto, c)
            chans.append(_colour_to_uint8(sel(d[c]), lim))
        rgb = np.stack(chans, axis=1)

    normals = None
    if "nor:normalX" in d:
        normals = sel(np.stack([d["nor:normalX"], d["nor:normalY"], d["nor:normalZ"]], axis=1))

    grid = grid_shape = None
    if "rowIndex" in d and "columnIndex" in d:
        grid = sel(np.stack([d["rowIndex"], d["columnIndex"]], axis=1))
        ib = _child(header, "indexBounds")
        if ib is not None:
            rmax, cmax = _value(ib, "rowMaximum"), _value(ib, "columnMaximum")
            if rmax is not None and cmax is not None:
                grid_shape = (int(rmax) + 1, int(cmax) + 1)
        if grid_shape is None and len(grid):
            grid_shape = (int(grid[:, 0].max()) + 1, int(grid[:, 1].max()) + 1)
        if grid_shape is not None and len(grid) and (grid.max(axis=0) >= np.asarray(grid_shape)).any():
            grid_shape = (int(grid[:, 0].max()) + 1, int(grid[:, 1].max()) + 1)

    station = pose
    if station is None and (spherical or grid is not None):
        station = np.eye(4)

    name = _value(header, "name") or _value(header, "description") or f"{path.stem} #{index}"
    return Scan(xyz, intensity, rgb, normals, grid, grid_shape, station, source=str(path), name=str(name),
                intensity_range=irange)


# --------------------------------------------------------------------------- images
def _images(imf, path: Path) -> list[tuple[ScanImage, str]]:
    root = imf.root()
    images = _child(root, "images2D")
    out: list[tuple[ScanImage, str]] = []
    if images is None:
        return out
    for i in range(images.childCount()):
        node = images[i]
        rep_name = next((r for r in _KIND if _child(node, r) is not None), None)
        if rep_name is None:
            log.warning("%s: images2D[%d] has no known representation; skipped", path, i)
            continue
        rep = _child(node, rep_name)
        blob_name = next((b for b in ("jpegImage", "pngImage") if _child(rep, b) is not None), None)
        intr: dict = {}
        for f in _fields(rep):
            c = rep[f]
            if hasattr(c, "byteCount"):
                intr[f + "Size"] = int(c.byteCount())
            elif hasattr(c, "value"):
                intr[f] = c.value()
        dist = _child(node, "dist:distortion")
        if dist is not None:
            raw = {}
            for f in _fields(dist):
                c = dist[f]
                if hasattr(c, "value"):
                    raw[f.split(":", 1)[-1]] = c.value()
            intr["distortion"] = raw
            for k, v in raw.items():
                if k in _DIST_KEYS:
                    intr[_DIST_KEYS[k]] = float(v)
        name = _value(node, "name") or _value(node, "description") or f"image {i}"
        loader = None
        if blob_name is not None:
            loader = _BlobLoader(str(path), i, rep_name, blob_name, str(name))
        im = ScanImage(name=str(name), kind=_KIND[rep_name], width=int(intr.get("imageWidth", 0)),
                       height=int(intr.get("imageHeight", 0)), pose=_pose(node), intrinsics=intr,
                       guid=str(_value(node, "guid", "")), _loader=loader)
        out.append((im, str(_value(node, "associatedData3DGuid", "") or "")))
    return out


class _BlobLoader:
    """Reopens the E57 file and decodes one image blob (JPEG/PNG) with OpenCV."""

    def __init__(self, path: str, index: int, rep: str, blob: str, name: str):
        self.path, self.index, self.rep, self.blob, self.name = path, index, rep, blob, name

    def __call__(self) -> np.ndarray:
        import cv2

        libe57 = _libe57()
        try:
            imf = libe57.ImageFile(self.path, "r")
        except libe57.E57Exception as e:
            raise InputError(f"cannot open E57 file: {_reason(e)}", path=self.path) from None
        try:
            node = imf.root()["images2D"][self.index][self.rep][self.blob]
            n = int(node.byteCount())
            buf = np.empty(n, dtype=np.uint8)
            node.read(buf, 0, n)
        except libe57.E57Exception as e:
            raise InputError(f"image {self.name!r}: cannot read {self.blob}: {_reason(e)}", path=self.path,
                             field="images2D") from None
        finally:
            imf.close()
        img = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
        if img is None:
            raise InputError(f"image {self.name!r}: {self.blob} ({n} bytes) could not be decoded", path=self.path,
                             field="images2D")
        return img

    def __repr__(self) -> str:
        return f"_BlobLoader({self.path!r}, images2D[{self.index}].{self.rep}.{self.blob})"


# --------------------------------------------------------------------------- public
def _open(path: Path):
    libe57 = _libe57()
    if not path.is_file():
        raise InputError("file not found", path=path)
    try:
        return libe57, libe57.ImageFile(str(path), "r")
    except libe57.E57Exception as e:
        raise InputError(f"not a readable E57 file: {_reason(e)}", path=path) from None


def read_e57(path, *, images: bool = True) -> list[Scan]:
    """Every ``data3D`` scan of an E57 file, in the world frame, with its images attached."""
    path = Path(path)
    libe57, imf = _open(path)
    try:
        root = imf.root()
        data3d = _child(root, "data3D")
        n_scans = 0 if data3d is None else int(data3d.childCount())
        _check_zero_record_sections(path, n_scans)
        scans = []
        guids = []
        for i in range(n_scans):
            header = data3d[i]
            scans.append(_scan_from(imf, libe57, header, path, i))
            guids.append(str(_value(header, "guid", "") or ""))
        if len(scans) == 1 and scans[0].name == f"{path.stem} #0":
            scans[0].name = path.stem
        if images and scans:
            by_guid = {g: s for g, s in zip(guids, scans) if g}
            for im, assoc in _images(imf, path):
                (by_guid.get(assoc) or scans[0]).images.append(im)
        return scans
    except libe57.E57Exception as e:
        raise InputError(f"cannot read E57 structure: {_reason(e)}", path=path) from None
    finally:
        imf.close()


def list_e57_images(path) -> list[ScanImage]:
    """The ``images2D`` entries of an E57 file (also when it holds no scans)."""
    path = Path(path)
    libe57, imf = _open(path)
    try:
        return [im for im, _ in _images(imf, path)]
    except libe57.E57Exception as e:
        raise InputError(f"cannot read E57 images2D: {_reason(e)}", path=path) from None
    finally:
        imf.close()

"""Readers and writers of external formats; this package level dispatches laser-scan files.

``load_scans(path)`` returns every scan (station) of a file, ``load_scan(path)`` one scan (the
only one, or all merged), ``list_scan_images(path)`` the images embedded in it (E57 ``images2D``).
``path`` may also be a folder of scan files (one file per station, all in one frame, as FARO / Leica
exports are): every scan file in it (:func:`scan_files`, by name) is read, and their scans are returned,
merged or listed together.
The format is chosen from the content first (E57 ``ASTM-E57``, LAS/LAZ ``LASF``, PLY ``ply``
signatures; a PTX header), then from the suffix (``.ptx``; ``.pts``, ``.xyz`` as PTS-style text; ``.txt``,
``.asc``, ``.csv`` too, but only when a line of at least 3 numbers is among the first 20, since other text
files share these suffixes). Anything else raises :class:`~photoreg.errors.UnknownFormatError` naming the
file and listing the supported formats.

Points are float64 in the file's world frame; intensity is kept as read (see each reader's
module docstring for its conventions). Reader modules are imported lazily, so importing this
package does not import pye57, laspy or plyfile.
"""

from __future__ import annotations

import logging
from pathlib import Path

from ..errors import InputError, UnknownFormatError
from ..scan import Scan, ScanImage

__all__ = ["load_scan", "load_scans", "list_scan_images", "detect_scan_format", "is_scan_candidate", "scan_files",
           "require_points",
           "merge_scans", "read_image",
           "read_image_bytes", "image_problem", "exif_orientation",
           "SCAN_FORMATS", "SCAN_SUFFIXES"]

log = logging.getLogger(__name__)


def _jpeg_truncated(data: bytes) -> bool:
    """Whether a JPEG stream ends before its end-of-image marker (a cut-off download or copy).

    The header segments are walked by their lengths up to the first start-of-scan (an EXIF thumbnail
    inside APP1 has markers of its own); after it, ``FF D9`` can only be the end of the image, since
    the entropy-coded data stuffs every ``FF`` byte. Data after the marker (trailers) is allowed.
    """
    i, n = 2, len(data)
    while i + 4 <= n:
        if data[i] != 0xFF:
            return False  # not a marker where one should be: leave the verdict to the decoder
        m = data[i + 1]
        if m == 0xFF:  # fill byte
            i += 1
            continue
        if m == 0xD8 or 0xD0 <= m <= 0xD7 or m == 0x01:
            i += 2
            continue
        seg = int.from_bytes(data[i + 2:i + 4], "big")
        if m == 0xDA:  # start of scan: the end-of-image marker must follow somewhere
            return data.find(b"\xff\xd9", i + 2 + seg) < 0
        if m == 0xD9:
            return False
        i += 2 + seg
    return True


def image_problem(data: bytes) -> str | None:
    """What is wrong with an image file's bytes that decoders only warn about or fail on without a message
    (None: nothing seen)."""
    if not data:
        return "the file is empty (0 bytes; was the copy cut off?)"
    if data[:2] == b"\xff\xd8":
        return "the JPEG is truncated (its end-of-image marker is missing; was the copy cut off?)" \
            if _jpeg_truncated(data) else None
    if data[:8] == b"\x89PNG\r\n\x1a\n" and b"IEND" not in data[-64:]:
        return "the PNG is truncated (no IEND chunk at its end; was the copy cut off?)"
    return None


#: EXIF Orientation values → what a viewer does to the stored pixels before showing them
EXIF_ORIENTATIONS = {2: "mirrored", 3: "rotated 180°", 4: "mirrored vertically", 5: "mirrored and rotated 90°",
                     6: "rotated 90° clockwise", 7: "mirrored and rotated 90°", 8: "rotated 90° counter-clockwise"}


def exif_orientation(data: bytes) -> int:
    """The EXIF Orientation tag (274) of a JPEG's APP1 segment or of a TIFF's first IFD; 1 (as stored) when the
    file has none or it cannot be parsed."""
    tiff = None
    if data[:2] == b"\xff\xd8":
        i, n = 2, len(data)
        while i + 4 <= n and data[i] == 0xFF:
            m = data[i + 1]
            if m == 0xFF:
                i += 1
                continue
            if m in (0xDA, 0xD9):  # start of scan: no more header segments
                break
            seg = int.from_bytes(data[i + 2:i + 4], "big")
            if m == 0xE1 and data[i + 4:i + 10] == b"Exif\0\0":
                tiff = data[i + 10:i + 2 + seg]
                break
            i += 2 + seg
    elif data[:4] in (b"II*\0", b"MM\0*"):
        tiff = data
    if not tiff or tiff[:2] not in (b"II", b"MM"):
        return 1
    bo = "little" if tiff[:2] == b"II" else "big"
    ifd = int.from_bytes(tiff[4:8], bo)
    count = int.from_bytes(tiff[ifd:ifd + 2], bo)
    for k in range(count):
        e = ifd + 2 + 12 * k
        if e + 12 > len(tiff):
            break
        if int.from_bytes(tiff[e:e + 2], bo) == 274:
            v = int.from_bytes(tiff[e + 8:e + 10], bo)
            return v if v in EXIF_ORIENTATIONS else 1
    return 1


def read_image(path, what: str = "image", flags: int | None = None):
    """An image file as OpenCV reads it (``flags`` default ``IMREAD_UNCHANGED``); a missing, empty, truncated or
    undecodable file raises :class:`InputError` naming it (checked first: OpenCV would only print a
    warning, and decodes a truncated JPEG into a grey lower part).

    The stored pixels are returned whatever the flags: an EXIF Orientation tag is not applied (OpenCV applies it
    for every flag but ``IMREAD_UNCHANGED``), because pycolmap reads the stored pixels too, and every camera
    photoreg computes or writes refers to the image as its file stores it (see :func:`exif_orientation`)."""
    import cv2
    import numpy as np

    path = Path(path)
    data = read_image_bytes(path, what)
    if flags is None or flags == cv2.IMREAD_UNCHANGED:
        flags = cv2.IMREAD_UNCHANGED  # never applies the orientation
    else:
        flags |= cv2.IMREAD_IGNORE_ORIENTATION
    buf = np.frombuffer(data, np.uint8)
    turn = exif_orientation(data) if data[:4] in (b"II*\0", b"MM\0*") else 1
    if turn != 1:  # OpenCV's TIFF decoder turns the image whatever the flags (and squashes it when reducing)
        full = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
        if full is not None:
            ok, untagged = cv2.imencode(".tiff", np.ascontiguousarray(_UNTURN[turn](full)))
            buf = untagged if ok else buf
    img = cv2.imdecode(buf, flags)
    if img is None:
        raise InputError(f"cannot decode {what} (not an image OpenCV can read?)", path=path)
    return img


def read_image_bytes(path, what: str = "image") -> bytes:
    """The bytes of an image file; a folder, a missing, unreadable, empty or truncated file raises :class:`InputError`
    naming it (:func:`image_problem`)."""
    path = Path(path)
    if path.is_dir():
        raise InputError(f"{what} is a folder, not an image file", path=path)
    if not path.is_file():
        raise InputError(f"{what} not found", path=path)
    try:
        data = path.read_bytes()
    except OSError as e:
        raise InputError(f"cannot read {what}: {e.strerror or e}", path=path) from None
    why = image_problem(data)
    if why is not None:
        raise InputError(f"{what}: {why}", path=path)
    return data


#: EXIF Orientation → the operation that gives back the stored pixels from the image a viewer shows
_UNTURN = {1: lambda a: a, 2: lambda a: a[:, ::-1], 3: lambda a: a[::-1, ::-1], 4: lambda a: a[::-1],
           5: lambda a: a.swapaxes(0, 1), 6: lambda a: a.swapaxes(0, 1)[::-1],
           7: lambda a: a[::-1, ::-1].swapaxes(0, 1), 8: lambda a: a.swapaxes(0, 1)[:, ::-1]}


#: format key → human description (used in error messages)
SCAN_FORMATS = {
    "e57": "E57 (.e57)",
    "ptx": "Leica PTX (.ptx)",
    "las": "LAS/LAZ (.las, .laz)",
    "ply": "PLY point cloud (.ply)",
    "pts": "PTS / XYZ text (.pts, .xyz, .txt, .asc, .csv)",
    "kitti": "KITTI Velodyne binary (.bin: float32 x, y, z, reflectance)",
}
_SUFFIX = {".e57": "e57", ".ptx": "ptx", ".las": "las", ".laz": "las", ".ply": "ply", ".pts": "pts",
           ".xyz": "pts", ".txt": "pts", ".asc": "pts", ".csv": "pts",
           ".bin": "kitti"}
SCAN_SUFFIXES = tuple(_SUFFIX)
#: suffixes other text files have too (notes, a camera matrix): such a file is a point cloud only by its content
TEXT_SUFFIXES = (".txt", ".asc", ".csv")
_SIGNATURE = {"e57": b"ASTM-E57", "las": b"LASF", "ply": b"ply"}


def _supported() -> str:
    return "supported formats: " + "; ".join(SCAN_FORMATS.values())


def _looks_like_ptx(head: bytes) -> bool:
    lines = [ln.strip() for ln in head.replace(b"\r", b"").split(b"\n")]
    if len(lines) < 11:
        return False
    if not (lines[0].isdigit() and lines[1].isdigit()):
        return False
    try:
        counts = [len([float(t) for t in ln.split()]) for ln in lines[2:10]]
    except ValueError:
        return False
    return counts == [3, 3, 3, 3, 4, 4, 4, 4]


def _starts_like_ptx(head: bytes) -> bool:
    """The first two lines are counts (columns, rows), as a PTX header's are."""
    lines = head.lstrip().replace(b"\r", b"").split(b"\n")
    return len(lines) > 2 and lines[0].strip().isdigit() and lines[1].strip().isdigit()


def _looks_like_text_points(head: bytes) -> bool:
    try:
        text = head.decode("utf-8")
    except UnicodeDecodeError:
        text = head[:-4].decode("utf-8", "ignore")  # the cut may split a character
    if "\x00" in text:
        return False
    for ln in text.splitlines()[:20]:
        toks = ln.replace(",", " ").replace(";", " ").split()
        if not toks or ln.lstrip().startswith(("#", "//", "%")):
            continue
        try:
            vals = [float(t) for t in toks]
        except ValueError:
            continue
        if len(vals) >= 3:
            return True
    return False


def is_scan_candidate(path) -> bool:
    """Whether a file found in a folder (a project's ``scan/``) is one for the scan readers: one of their suffixes
    (:data:`SCAN_SUFFIXES`), and for the generic text ones (:data:`TEXT_SUFFIXES`) lines of numbers in its first
    4 KiB, so a README or notes file beside the scan is passed over. The file is not checked further
    (:func:`detect_scan_format` does that)."""
    path = Path(path)
    suf = path.suffix.lower()
    if path.name.startswith(".") or suf not in _SUFFIX or not path.is_file():
        return False
    if suf not in TEXT_SUFFIXES:
        return True
    try:
        with open(path, "rb") as f:
            return _looks_like_text_points(f.read(4096))
    except OSError:
        return True  # unreadable: counted, so that detect_scan_format names the problem


def scan_files(folder) -> list[Path]:
    """The scan files of a folder (:func:`is_scan_candidate`), sorted by name; :class:`InputError` naming the folder
    and the accepted suffixes when it holds none. Sub-folders are not looked into."""
    folder = Path(folder)
    files = sorted((p for p in folder.iterdir() if is_scan_candidate(p)), key=lambda p: p.name)
    if not files:
        raise InputError(f"no scan file in this folder (expected one of {sorted(SCAN_SUFFIXES)}; "
                         f"{'/'.join(TEXT_SUFFIXES)} files count when they hold lines of numbers)", path=folder)
    return files


def detect_scan_format(path) -> str:
    """The reader key (``"e57"``, ``"ptx"``, ``"las"``, ``"ply"``, ``"pts"``) for a scan file."""
    path = Path(path)
    if not path.exists():
        raise InputError("file not found", path=path)
    if not path.is_file():
        raise InputError("not a file (a scan file is expected)", path=path)
    try:
        with open(path, "rb") as f:
            head = f.read(4096)
    except OSError as e:
        raise InputError(f"cannot read file: {e.strerror or e}", path=path) from None
    if not head.strip():
        raise InputError("the file is empty", path=path)
    by_suffix = _SUFFIX.get(path.suffix.lower())
    for key, sig in _SIGNATURE.items():
        if head.startswith(sig) and (key != "ply" or head[3:4] in (b"\n", b"\r")):
            if by_suffix not in (None, key):
                log.info("%s: content is %s despite the %s suffix", path, SCAN_FORMATS[key], path.suffix)
            return key
    if by_suffix in _SIGNATURE:
        raise InputError(f"has the {path.suffix} suffix but does not start with the {SCAN_FORMATS[by_suffix]} "
                         f"signature {_SIGNATURE[by_suffix]!r} (starts with {head[:8]!r}); the file is damaged or "
                         f"not of that format", path=path)
    if _looks_like_ptx(head):
        return "ptx"
    if by_suffix == "ptx":
        if _starts_like_ptx(head):  # the reader names the header line that is wrong and what it expected
            return "ptx"
        raise InputError(f"has the .ptx suffix but does not start with a PTX header (columns, rows, scanner "
                         f"position and axes, a 4×4 transform; starts with {head[:16]!r})", path=path)
    if by_suffix is not None and path.suffix.lower() not in TEXT_SUFFIXES:
        return by_suffix
    if _looks_like_text_points(head):
        if by_suffix is None:
            log.info("%s: unknown suffix; reading as PTS-style text", path)
        return "pts"
    if by_suffix is not None:
        raise UnknownFormatError(f"not a text point cloud: none of its first lines holds 3 or more numbers (x y z "
                                 f"...; starts with {head[:40]!r}); {_supported()}", path=path)
    raise UnknownFormatError(f"unknown scan format (suffix {path.suffix or 'none'!r}, starts with {head[:8]!r}); "
                             f"{_supported()}", path=path)


def load_scans(path) -> list[Scan]:
    """Every scan (station) in the file, points in the world frame. May be empty (an E57 without data3D).

    A folder: the scans of every scan file in it (:func:`scan_files`, by name), file after file, one INFO line per
    file read; each file is read (and checked) as on its own.

    Points with non-finite coordinates are dropped here, for every format, with a warning that counts them
    (:meth:`Scan.finite`); a reader drops only what its format marks as missing (PTX ``0 0 0``, E57's
    invalid state). A file whose points are all non-finite raises :class:`InputError` (a file without points keeps
    its format's own message, or reads as an empty scan)."""
    import numpy as np

    path = Path(path)
    if path.is_dir():
        files = scan_files(path)
        out: list[Scan] = []
        for k, f in enumerate(files, 1):
            log.info("%s: reading scan file %d of %d: %s", path, k, len(files), f.name)
            out.extend(load_scans(f))
        return out
    scans = _read_scans(path)
    n = sum(len(s) for s in scans)
    if n and not any(np.isfinite(s.xyz).all(axis=1).any() for s in scans):
        raise InputError(f"all {n} points have non-finite (NaN or infinite) coordinates; the file has no usable "
                         "point (was it exported with invalid points kept as NaN only?)", path=path, field="xyz")
    return [s.finite() for s in scans]


def _read_scans(path: Path) -> list[Scan]:
    fmt = detect_scan_format(path)
    if fmt == "e57":
        from .e57 import read_e57

        return read_e57(path)
    if fmt == "ptx":
        from .ptx import read_ptx

        return read_ptx(path)
    if fmt == "las":
        from .las import read_las

        return read_las(path)
    if fmt == "ply":
        from .plyscan import read_ply_points

        return read_ply_points(path)
    if fmt == "kitti":
        from .kitti import read_velodyne

        return [read_velodyne(path)]
    from .pts import read_pts

    return read_pts(path)


def require_points(path, scans: list[Scan], purpose: str) -> None:
    """:class:`InputError` naming the file when its scans hold no point at all (a 0-row PLY, a header-only PTS, an
    E57 scan of 0 points); ``purpose`` says what cannot be done (info, register and wall share the message)."""
    if sum(len(s) for s in scans):
        return
    held = f"{len(scans)} scan(s) of 0 points" if scans else "no scans"
    what = "the folder's scan files hold" if Path(path).is_dir() else "the file holds"
    raise InputError(f"{what} no points ({held}); {purpose} (was it exported empty?)", path=path,
                     field="points")


def load_scan(path, merge: bool = True) -> Scan:
    """The file's single scan, or all its scans merged into one (``merge=True``).

    Raises :class:`InputError` when the file holds no scan at all, or several with ``merge=False``.
    Merging keeps intensity / colour / normals only when every scan has them (with a warning
    otherwise), drops grid and station, joins the intensity ranges and keeps every image and every station
    pose (``stations``). A folder of scan files: the scans of all its files merged the same way (named after
    the folder, its ``source``), a station pose that several files share kept once; a folder of one file with
    one scan gives that scan.
    """
    path = Path(path)
    folder = path.is_dir()
    scans = load_scans(path)
    if not scans:
        raise InputError(("the folder's scan files hold" if folder else "the file holds") + " no scans (no point clouds"
                         + ("; it has embedded images only: see list_scan_images)" if _has_images(path) else ")"),
                         path=path)
    if len(scans) == 1:
        return scans[0]
    if not merge:
        raise InputError(f"the {'folder' if folder else 'file'} holds {len(scans)} scans; use load_scans() or "
                         "merge=True", path=path)
    if folder:
        merged = merge_scans(scans, name=path.name, source=str(path))
        merged.stations = distinct_stations(merged.stations)
        return merged
    return merge_scans(scans, name=path.stem)


def distinct_stations(stations: list) -> list:
    """Station poses (4×4) with repeats dropped (equal within 1e-6): a station split over several files (an export
    cut by size) is one viewpoint."""
    import numpy as np

    kept: list = []
    for t in stations:
        if not any(np.allclose(t, k, rtol=0.0, atol=1e-6) for k in kept):
            kept.append(t)
    return kept


def _has_images(path: Path) -> bool:
    try:
        return bool(list_scan_images(path))
    except InputError:
        return False


def merge_scans(scans: list[Scan], name: str = "", source: str | None = None) -> Scan:
    """Merge scans of one file or folder (see :func:`load_scan`); ``source``: the merged scan's (default: the first
    scan's), which the warnings name."""
    if len(scans) == 1:
        return scans[0]
    where = source or scans[0].source
    for attr in ("intensity", "rgb", "normals"):
        have = [getattr(s, attr) is not None for s in scans]
        if any(have) and not all(have):
            lacking = sorted({Path(s.source).name for s in scans if getattr(s, attr) is None and s.source})
            which = f" (none in {', '.join(lacking)})" if source and lacking else ""  # a folder: name the files
            log.warning("%s: %s present in %d of %d scans%s; the merged scan has none", where, attr,
                        sum(have), len(scans), which)
    merged = Scan.concatenate(scans, name=name)
    if source:
        merged.source = source
    if merged.intensity is not None:
        _merge_intensity_scales(scans, merged, where)
    return merged


def _intensity_span(s: Scan) -> tuple[float, float]:
    """A scan's intensity scale: its declared limits, else the range of its values."""
    if s.intensity_range is not None:
        return float(s.intensity_range[0]), float(s.intensity_range[1])
    import numpy as np

    v = s.intensity[np.isfinite(s.intensity)] if len(s) else np.zeros(1, np.float32)
    return (float(v.min()), float(v.max())) if len(v) else (0.0, 1.0)


def _merge_intensity_scales(scans: list[Scan], merged: Scan, where) -> None:
    """The merged scan's intensity scale. Scans on one scale (one scanner's export) keep their values, with the
    union of their declared limits. Scans on clearly different scales (spans more than 4× apart: an E57's 0–1
    reflectance beside a LAS file's 0–65535, 8-bit beside 16-bit) are each mapped to 0–1 by their own limits
    (declared, else their values' range), with a warning: merged as read, the render's contrast stretch over a view
    would show the small-scale scan's points black."""
    spans = [_intensity_span(s) for s in scans]
    widths = [max(b - a, 1e-12) for a, b in spans]
    if max(widths) <= 4.0 * min(widths):
        ranges = [s.intensity_range for s in scans]
        if all(r is not None for r in ranges):
            merged.intensity_range = (float(min(r[0] for r in ranges)), float(max(r[1] for r in ranges)))
        return
    o = 0
    for s, (a, _), w in zip(scans, spans, widths):
        n = len(s)
        merged.intensity[o:o + n] = (merged.intensity[o:o + n] - a) / w
        o += n
    merged.intensity_range = (0.0, 1.0)
    by_file = len({s.source for s in scans}) == len(scans)  # a folder's files, else the scans of one file

    def label(i, s):
        return Path(s.source).name if by_file and s.source else (s.name or f"scan {i + 1}")

    log.warning("%s: the scans' intensities are on different scales (%s); each is mapped to 0–1 by its own range",
                where, ", ".join(f"{label(i, s)}: {a:g}–{b:g}" for i, (s, (a, b)) in enumerate(zip(scans, spans))))


def list_scan_images(path) -> list[ScanImage]:
    """Images embedded in a scan file (E57 ``images2D``); other formats have none. A folder: those of its scan
    files, by name."""
    path = Path(path)
    if path.is_dir():
        return [im for f in scan_files(path) for im in list_scan_images(f)]
    if detect_scan_format(path) != "e57":
        return []
    from .e57 import list_e57_images

    return list_e57_images(path)

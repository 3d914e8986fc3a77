"""PTS / XYZ text point clouds (Leica PTS, CloudCompare ASCII, plain ``x y z`` files).

Layout, as found in the wild (and in PDAL's test files)::

    19                                  <- optional point count (one integer alone on a line)
    x y z [intensity [r g b]]           <- one point per line, whitespace (or comma) separated
    ...
    12                                  <- a Leica PTS may hold several blocks, each with a count
    ...

Conventions:

* Each counted block is one :class:`~photoreg.scan.Scan` (``load_scans``); a file without a count
  line is a single block of every numeric line.
* Columns: 3 → ``x y z``; 4 → ``x y z intensity``; 6 → ``x y z r g b`` when the last three are
  integers in 0..255, else ``x y z nx ny nz`` when they are unit vectors; 7 → ``x y z intensity
  r g b`` (Leica PTS); more than 7 → the first 7 as PTS, the rest ignored with a warning.
* Intensity is kept as read (Leica PTS writes −2048..2047). ``intensity_range`` is set to
  (−2048, 2047) only when the values are in that range and some are negative (the Leica signature);
  otherwise it is ``None`` because text files declare no range.
* A count line that disagrees with the data: the declared count wins when more lines follow
  (the surplus is ignored with a warning, like PDAL); a block the file ends inside is an
  :class:`~photoreg.errors.InputError` (a truncated file), like a truncated PTX.
* A point line with fewer than 3 numbers is an error naming the line (it was read as a NaN point).
* A ``.txt`` / ``.asc`` / ``.csv`` file (or one of an unknown suffix) of 3 or 4 lines of 3 or 4 numbers and no
  count line (3×3, 3×4, 4×3, 4×4) is refused as a matrix (camera intrinsics ``K.txt``, a rotation, a projection,
  a transform), not read as 3 or 4 points. Smaller files (1–2 points) and larger ones are read, and so is a
  matrix-shaped block that a count line declares, or one in a ``.pts`` / ``.xyz`` file (named as points).

The module also holds the fast text helpers the PTX reader uses (numpy's C ``loadtxt`` over
newline-aligned chunks, with a ragged-row fallback).
"""

from __future__ import annotations

import io
import logging
import warnings
from pathlib import Path

import numpy as np

from ..errors import InputError, UnknownFormatError
from ..scan import Scan

__all__ = ["read_pts"]

log = logging.getLogger(__name__)

_CHUNK_BYTES = 32 << 20  # parse text in ~32 MB pieces aligned on newlines
LEICA_PTS_RANGE = (-2048.0, 2047.0)


# --------------------------------------------------------------------------- text helpers
def next_line(data: bytes, pos: int) -> tuple[bytes, int]:
    """The line starting at ``pos`` (without its end of line) and the offset after it."""
    end = data.find(b"\n", pos)
    if end < 0:
        return data[pos:].rstrip(b"\r"), len(data)
    return data[pos:end].rstrip(b"\r"), end + 1


def advance_lines(data: bytes, pos: int, n: int) -> tuple[int, int]:
    """Offset after ``n`` lines starting at ``pos``, and how many lines were missing at the end."""
    if n <= 0:
        return pos, 0
    start = pos
    arr = np.frombuffer(data, dtype=np.uint8)
    size = len(arr)
    remaining = n
    while pos < size:
        chunk = arr[pos:pos + _CHUNK_BYTES]
        nl = np.flatnonzero(chunk == 10)
        if len(nl) >= remaining:
            return pos + int(nl[remaining - 1]) + 1, 0
        remaining -= len(nl)
        pos += len(chunk)
    tail = max(start, data.rfind(b"\n") + 1)
    if data[tail:].strip():  # a last line without a newline
        remaining -= 1
    return size, remaining


def parse_numeric_lines(data: bytes, start: int, end: int, *, path, first_line: int = 1) -> np.ndarray:
    """Parse ``data[start:end]`` (whole lines of numbers) into a float64 (N, K) array.

    Lines with fewer columns than the widest line are padded with NaN (PTX writers sometimes
    write missing points as a bare ``0 0 0``). Raises :class:`InputError` naming the file and
    line for non-numeric content.
    """
    pieces = []
    pos = start
    line_no = first_line
    while pos < end:
        stop = min(end, pos + _CHUNK_BYTES)
        if stop < end:
            nl = data.find(b"\n", stop)
            stop = end if nl < 0 or nl >= end else nl + 1
        chunk = data[pos:stop]
        if b"," in chunk or b";" in chunk:
            chunk = chunk.replace(b",", b" ").replace(b";", b" ")
        if chunk.strip():
            pieces.append(_parse_chunk(chunk, path, line_no))
        line_no += chunk.count(b"\n")
        pos = stop
    if not pieces:
        return np.zeros((0, 3))
    width = max(p.shape[1] for p in pieces)
    if any(p.shape[1] != width for p in pieces):
        pieces = [_pad(p, width) for p in pieces]
    return pieces[0] if len(pieces) == 1 else np.concatenate(pieces)


def _pad(a: np.ndarray, width: int) -> np.ndarray:
    if a.shape[1] == width:
        return a
    out = np.full((len(a), width), np.nan)
    out[:, :a.shape[1]] = a
    return out


def _loadtxt(chunk: bytes) -> np.ndarray:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        return np.loadtxt(io.BytesIO(chunk), dtype=np.float64, ndmin=2, comments=None)


def _parse_chunk(chunk: bytes, path, line_no: int) -> np.ndarray:
    try:
        return _loadtxt(chunk)
    except ValueError:
        pass
    # ragged rows: parse each group of lines with the same number of columns in one go
    raw = chunk.split(b"\n")
    where = [i for i, ln in enumerate(raw) if ln.strip()]  # index in the chunk of each non-blank line
    lines = [raw[i] for i in where]
    counts = np.fromiter((len(ln.split()) for ln in lines), dtype=np.int64, count=len(lines))
    if not len(lines):
        return np.zeros((0, 3))
    out = np.full((len(lines), int(counts.max())), np.nan)
    try:
        for c in np.unique(counts):
            rows = np.flatnonzero(counts == c)
            out[rows, :c] = _loadtxt(b"\n".join(lines[i] for i in rows)).reshape(len(rows), c)
    except ValueError:
        pass
    else:
        short = np.flatnonzero(counts < 3)
        if len(short) and counts.max() >= 3:  # a point needs x y z: a shorter line is damage, not a point
            j = int(short[0])
            cut = where[j] == len(raw) - 1  # the chunk's last line, without an end of line
            more = f" (and {len(short) - 1} more such line(s))" if len(short) > 1 else ""
            raise InputError(f"line {line_no + where[j]}: {counts[j]} column(s), expected at least 3 (x y z), as the "
                             f"other lines have{more}"
                             + ("; it is the last line and has no end of line: is the file truncated?" if cut else ""),
                             path=path, field="xyz")
        return out
    for i, raw in enumerate(chunk.split(b"\n")):  # find the offending line for the message
        try:
            [float(t) for t in raw.split()]
        except ValueError:
            text = raw.decode("utf-8", "replace").strip()
            raise InputError(f"line {line_no + i}: expected numbers, got {text[:80]!r}", path=path) from None
    last = line_no + chunk.count(b"\n")
    raise InputError(f"lines {line_no}..{last}: unreadable numbers", path=path)


def _is_int_token(tok: bytes) -> bool:
    t = tok.lstrip(b"+")
    return t.isdigit()


def _is_numeric_line(line: bytes) -> bool:
    toks = line.replace(b",", b" ").replace(b";", b" ").split()
    if not toks:
        return False
    try:
        [float(t) for t in toks]
    except ValueError:
        return False
    return True


def read_nonempty_bytes(path: Path) -> bytes:
    """The file's bytes; InputError naming the file when it cannot be read or is empty (PTS and PTX)."""
    try:
        data = path.read_bytes()
    except OSError as e:
        raise InputError(f"cannot read file: {e.strerror or e}", path=path) from None
    if not data.strip():
        raise InputError("the file is empty", path=path)
    return data


# --------------------------------------------------------------------------- PTS reader
#: shapes of a count-less file that are a matrix, not points (see the module docstring)
_MATRIX_SHAPES = {(3, 3): "camera intrinsics K or a rotation", (3, 4): "a projection P = K [R | t]",
                  (4, 4): "a 4×4 transform", (4, 3): "a rotation and a translation"}


def read_pts(path) -> list[Scan]:
    """Read a PTS / XYZ / ASCII point file: one :class:`Scan` per counted block."""
    path = Path(path)
    data = read_nonempty_bytes(path)

    pos = 0
    line_no = 1
    # header lines of column names or comments (e.g. "//X Y Z", "# x y z") before the data
    while pos < len(data):
        line, nxt = next_line(data, pos)
        s = line.strip()
        if s and _is_numeric_line(s):
            break
        if s and not (s.startswith((b"#", b"//", b"%")) or s[:1].isalpha()):
            raise InputError(f"line {line_no}: not a PTS/XYZ line: {s[:80].decode('utf-8', 'replace')!r}",
                             path=path)
        pos, line_no = nxt, line_no + 1

    blocks: list[tuple[np.ndarray, int | None]] = []
    while pos < len(data):
        line, nxt = next_line(data, pos)
        toks = line.split()
        if not toks:
            pos, line_no = nxt, line_no + 1
            continue
        if len(toks) == 1 and _is_int_token(toks[0]):
            count = int(toks[0])
            start = nxt
            end, missing = advance_lines(data, start, count)
            if missing:
                cut = not data.endswith(b"\n")  # the last line stops short of its end of line
                if cut:
                    end = data.rfind(b"\n") + 1 if data.rfind(b"\n") >= start else start
                held = sum(1 for ln in data[start:end].split(b"\n") if ln.strip())
                last = line_no + count - missing
                raise InputError(f"line {line_no}: the block declares {count} points, the file ends after {held}"
                                 + (f" (and a cut-off line {last})" if cut else "") + "; the file is truncated",
                                 path=path, field="point count")
            arr = parse_numeric_lines(data, start, end, path=path, first_line=line_no + 1)
            if len(arr) < count:
                log.warning("%s: block at line %d declares %d points but holds %d (blank lines?)", path, line_no,
                            count, len(arr))
            blocks.append((arr, count))
            line_no += 1 + count - missing
            pos = end
            if pos < len(data):
                nxt_line, _ = next_line(data, pos)
                nt = nxt_line.split()
                if nt and not (len(nt) == 1 and _is_int_token(nt[0])):
                    rest = data[pos:].count(b"\n") + (0 if data.endswith(b"\n") else 1)
                    log.warning("%s: %d line(s) after the %d declared points (line %d on) are ignored",
                                path, rest, count, line_no)
                    break
        else:
            arr = parse_numeric_lines(data, pos, len(data), path=path, first_line=line_no)
            blocks.append((arr, None))
            break

    from . import SCAN_SUFFIXES, TEXT_SUFFIXES

    generic = path.suffix.lower() in TEXT_SUFFIXES or path.suffix.lower() not in SCAN_SUFFIXES
    if generic and len(blocks) == 1 and blocks[0][1] is None and blocks[0][0].shape in _MATRIX_SHAPES:
        r, c = blocks[0][0].shape
        raise UnknownFormatError(f"holds {r} lines of {c} numbers, the shape of a {r}×{c} matrix "
                                 f"({_MATRIX_SHAPES[r, c]}), not a point cloud; were these {r} points, put the count "
                                 f"line '{r}' first (PTS)", path=path)
    scans = []
    for k, (arr, _count) in enumerate(blocks):
        name = path.stem if len(blocks) == 1 else f"{path.stem} #{k}"
        scans.append(columns_to_scan(arr, path=path, name=name))
    return scans


def columns_to_scan(arr: np.ndarray, *, path, name: str) -> Scan:
    """Interpret a numeric (N, K) table as PTS columns (see the module docstring)."""
    n, k = arr.shape if arr.ndim == 2 else (0, 3)
    if n == 0:
        return Scan(np.zeros((0, 3)), source=str(path), name=name)
    if k < 3:
        raise InputError(f"expected at least 3 columns (x y z), found {k}", path=path)
    xyz = arr[:, :3]  # non-finite coordinates are dropped (and counted) by load_scans, as for every format
    intensity = rgb = normals = None
    if k == 4 or k == 5 or k >= 7:
        intensity = arr[:, 3]
        if k == 5:
            log.warning("%s: 5 columns; reading x y z intensity and ignoring the 5th", path)
        if k >= 7:
            rgb = arr[:, 4:7]
            if k > 7:
                log.warning("%s: %d columns; reading x y z intensity r g b and ignoring the rest", path, k)
    elif k == 6:
        extra = np.nan_to_num(arr[:, 3:6])
        if np.all(extra == np.round(extra)) and extra.min() >= 0 and extra.max() <= 255:
            rgb = extra
        elif np.allclose(np.linalg.norm(extra, axis=1), 1.0, atol=1e-2):
            normals = extra
        else:
            raise InputError("6 columns that are neither x y z r g b (0..255) nor x y z nx ny nz", path=path)
    if rgb is not None:
        rgb = np.clip(np.round(np.nan_to_num(rgb)), 0, 255).astype(np.uint8)
    irange = None
    if intensity is not None:
        fin = intensity[np.isfinite(intensity)]
        if fin.size and fin.min() < 0 and fin.min() >= LEICA_PTS_RANGE[0] and fin.max() <= LEICA_PTS_RANGE[1]:
            irange = LEICA_PTS_RANGE
    return Scan(xyz, intensity, rgb, normals, source=str(path), name=name, intensity_range=irange)

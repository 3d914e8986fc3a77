"""Leica PTX: gridded scans in text, one or more per file.

Each scan is a 10-line header followed by ``columns × rows`` point lines::

    15                       number of columns
    71                       number of rows
    tx ty tz                 scanner registered position (world)
    ax ay az                 scanner registered X axis (world)
    bx by bz                 scanner registered Y axis
    cx cy cz                 scanner registered Z axis
    r11 r12 r13 0            4×4 transformation matrix, written for row vectors:
    r21 r22 r23 0            [x y z 1] · M = world point, i.e. the last row is the
    r31 r32 r33 0            translation (the column-vector transform is M.T)
    tx  ty  tz  1
    x y z intensity [r g b]  points in the scanner's frame, column after column

Conventions:

* Points are transformed to the world frame with the 4×4 matrix (checked against PDAL's
  expected values for ``complex-transform.ptx`` and the two identical clouds of
  ``multiple-and-transform.ptx``).
* Missing points are written as ``0 0 0`` (scanner frame); they are dropped silently (non-finite
  ones are dropped with a warning that counts them, as in every format), and the grid
  index of every kept point is its position in the file: point ``i`` → column ``i // rows``,
  row ``i % rows`` (rows as stored, not flipped). ``grid_shape = (rows, columns)``.
* ``station`` (scanner→world) is the column-vector form of the 4×4 matrix; when that matrix is
  the identity (points already registered) it is built from the registered position and axes.
* Intensity is kept as read (PTX writes 0..1); ``intensity_range = (0, 1)`` when every value
  lies in it. Colour is uint8.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..scan import Scan
from .pts import advance_lines, next_line, parse_numeric_lines, read_nonempty_bytes

__all__ = ["read_ptx"]

log = logging.getLogger(__name__)


def _numbers(line: bytes, n: int, path, line_no: int, what: str) -> np.ndarray:
    toks = line.split()
    try:
        vals = [float(t) for t in toks]
    except ValueError:
        vals = []
    if len(vals) != n:
        text = line.decode("utf-8", "replace").strip()
        raise InputError(f"line {line_no}: expected {n} numbers ({what}), got {text[:80]!r}", path=path,
                         field="PTX header")
    return np.asarray(vals)


def _count(line: bytes, path, line_no: int, what: str) -> int:
    tok = line.strip()
    if not tok.isdigit():
        text = tok.decode("utf-8", "replace")
        raise InputError(f"line {line_no}: expected the number of {what}, got {text[:80]!r}", path=path,
                         field="PTX header")
    return int(tok)


def read_ptx(path) -> list[Scan]:
    """Read every scan of a PTX file (points in the world frame, see the module docstring)."""
    path = Path(path)
    data = read_nonempty_bytes(path)

    scans: list[Scan] = []
    pos = 0
    line_no = 1
    while True:
        # skip blank lines between scans
        while pos < len(data):
            line, nxt = next_line(data, pos)
            if line.strip():
                break
            pos, line_no = nxt, line_no + 1
        if pos >= len(data):
            break
        header = []
        for _ in range(10):
            if pos >= len(data):
                raise InputError(f"line {line_no}: file ends inside a scan header (scan {len(scans)})", path=path,
                                 field="PTX header")
            line, pos = next_line(data, pos)
            header.append(line)
            line_no += 1
        h0 = line_no - 10
        cols = _count(header[0], path, h0, "columns")
        rows = _count(header[1], path, h0 + 1, "rows")
        position = _numbers(header[2], 3, path, h0 + 2, "scanner position")
        axes = np.stack([_numbers(header[3 + i], 3, path, h0 + 3 + i, "scanner axis") for i in range(3)])
        M = np.stack([_numbers(header[6 + i], 4, path, h0 + 6 + i, "transformation matrix row") for i in range(4)])

        n = rows * cols
        start = pos
        end, missing = advance_lines(data, start, n)
        arr = parse_numeric_lines(data, start, end, path=path, first_line=line_no)
        if missing:
            raise InputError(f"scan {len(scans)}: the file ends after {n - missing} of the {cols}×{rows} = {n} "
                             f"points its header declares; the file is truncated", path=path)
        if len(arr) != n:
            log.warning("%s: scan %d declares %d×%d = %d points but holds %d (blank lines?)", path, len(scans),
                        cols, rows, n, len(arr))
        line_no += n - missing
        pos = end
        scans.append(_to_scan(arr, rows, cols, position, axes, M, path=path, name=f"{path.stem} #{len(scans)}"))
    if len(scans) == 1:
        scans[0].name = path.stem
    return scans


def _to_scan(arr: np.ndarray, rows: int, cols: int, position, axes, M, *, path, name: str) -> Scan:
    k = arr.shape[1] if len(arr) else 4
    if len(arr) and k < 3:
        raise InputError(f"scan {name!r}: expected x y z [intensity [r g b]], found {k} column(s)", path=path)
    local = arr[:, :3] if len(arr) else np.zeros((0, 3))
    idx = np.arange(len(arr))
    keep = np.any(local != 0.0, axis=1)  # 0 0 0: no return; NaN / inf ones are counted by load_scans
    local = local[keep]
    idx = idx[keep]
    T = M.T.copy()  # column-vector form: world = T @ [x y z 1]
    if np.allclose(T, np.eye(4), rtol=0, atol=1e-12):
        xyz = local.copy()
        S = np.eye(4)
        S[:3, :3] = axes.T
        S[:3, 3] = position
        station = S if np.any(axes) else np.eye(4)
    else:
        xyz = local @ T[:3, :3].T + T[:3, 3]
        station = T
        S = np.eye(4)
        S[:3, :3] = axes.T
        S[:3, 3] = position
        if np.any(axes) and not np.allclose(S, T, atol=1e-4 * max(1.0, np.abs(T[:3, 3]).max())):
            log.warning("%s: scan %r: registered position/axes disagree with the transformation matrix; "
                        "using the matrix", path, name)
    intensity = rgb = None
    if k >= 4:
        intensity = arr[keep, 3]
    if k >= 7:
        rgb = np.clip(np.round(np.nan_to_num(arr[keep, 4:7])), 0, 255).astype(np.uint8)
    elif k not in (3, 4):
        log.warning("%s: scan %r has %d columns; reading x y z intensity only", path, name, k)
    grid = np.stack([idx % rows, idx // rows], axis=1) if rows > 0 else np.zeros((0, 2))
    irange = None
    if intensity is not None:
        fin = intensity[np.isfinite(intensity)]
        if fin.size == 0 or (fin.min() >= 0.0 and fin.max() <= 1.0):
            irange = (0.0, 1.0)
    return Scan(xyz, intensity, rgb, None, grid, (rows, cols), station, source=str(path), name=name,
                intensity_range=irange)

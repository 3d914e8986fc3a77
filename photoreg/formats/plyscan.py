"""PLY point clouds (the ``vertex`` element) through plyfile, keeping intensity.

Open3D's legacy reader drops custom scalar properties, so scans are read with plyfile.

Conventions:

* Properties are matched case-insensitively. Coordinates ``x y z`` (float64). Intensity: the
  first of :data:`INTENSITY_NAMES` present (``intensity``, ``scalar_intensity``,
  ``reflectance``, ``remission``... as CloudCompare, PDAL, Cyclone and others write them), kept as
  read (float32). Colour: ``red/green/blue``, ``r/g/b`` or ``diffuse_red/...`` (8-bit kept,
  16-bit shifted down, floats in 0..1 scaled). Normals: ``nx ny nz`` (or ``normal_x``...).
* ``intensity_range`` is the range of the property's integer type (e.g. uchar → 0..255) and
  ``None`` for float properties (PLY declares no limits).
* A PLY with faces is read as its vertices (the faces are ignored).
* Structured scans: ``row column`` integer properties give the scan grid (its shape from a
  ``comment photoreg_grid_shape R C`` or the largest indices), ``comment photoreg_station`` + 16
  numbers the station pose (4×4, scanner → world), as :func:`photoreg.synthetic.write_scan_file`
  writes them.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..scan import Scan

__all__ = ["read_ply_points", "INTENSITY_NAMES"]

log = logging.getLogger(__name__)

INTENSITY_NAMES = ("intensity", "scalar_intensity", "reflectance", "scalar_reflectance", "remission",
                   "scalar_remission", "amplitude", "scalar_amplitude", "intensities", "scalar_intensities")
_COLOUR_NAMES = (("red", "green", "blue"), ("r", "g", "b"), ("diffuse_red", "diffuse_green", "diffuse_blue"),
                 ("scalar_red", "scalar_green", "scalar_blue"))
_NORMAL_NAMES = (("nx", "ny", "nz"), ("normal_x", "normal_y", "normal_z"), ("normalx", "normaly", "normalz"))


def read_ply_points(path) -> list[Scan]:
    """Read the vertices of a PLY file as one :class:`Scan`."""
    try:
        from plyfile import PlyData, PlyParseError
    except ImportError as e:  # pragma: no cover - declared dependency
        raise InputError(f"reading PLY needs plyfile ({e}); pip install plyfile") from None
    path = Path(path)
    if not path.is_file():
        raise InputError("file not found", path=path)
    try:
        with open(path, "rb") as f:
            ply = PlyData.read(f)
    except PlyParseError as e:
        raise InputError(f"malformed PLY: {e}", path=path) from None
    except (OSError, ValueError, EOFError, IndexError) as e:
        raise InputError(f"cannot read PLY: {e}", path=path) from None

    names = [el.name for el in ply.elements]
    if "vertex" not in names:
        raise InputError(f"PLY has no 'vertex' element (elements: {names})", path=path, field="vertex")
    v = ply["vertex"].data
    props = {p.lower(): p for p in (v.dtype.names or ())}
    if not all(c in props for c in ("x", "y", "z")):
        raise InputError(f"PLY vertices have no x/y/z properties (properties: {list(props.values())})",
                         path=path, field="vertex")
    others = [el.name for el in ply.elements if el.name != "vertex" and el.count]
    if others:
        log.info("%s: reading %d vertices as points; ignoring %s", path, len(v),
                 ", ".join(f"{ply[e].count} {e}" for e in others))

    xyz = np.stack([np.asarray(v[props[c]], dtype=np.float64) for c in ("x", "y", "z")], axis=1)

    intensity = None
    irange = None
    for cand in INTENSITY_NAMES:
        if cand in props:
            raw = np.asarray(v[props[cand]])
            intensity = raw.astype(np.float32)
            if np.issubdtype(raw.dtype, np.integer):
                info = np.iinfo(raw.dtype)
                irange = (float(info.min), float(info.max))
            break

    rgb = None
    for trio in _COLOUR_NAMES:
        if all(c in props for c in trio):
            rgb = np.stack([np.asarray(v[props[c]]) for c in trio], axis=1)
            if np.issubdtype(rgb.dtype, np.floating):
                rgb = rgb.astype(np.float64)
            break

    normals = None
    for trio in _NORMAL_NAMES:
        if all(c in props for c in trio):
            normals = np.stack([np.asarray(v[props[c]], dtype=np.float32) for c in trio], axis=1)
            break

    grid = grid_shape = station = None
    if "row" in props and "column" in props:
        grid = np.stack([np.asarray(v[props["row"]], dtype=np.int64), np.asarray(v[props["column"]], dtype=np.int64)],
                        axis=1)
    for c in ply.comments:
        tok = c.split()
        try:
            if tok[:1] == ["photoreg_station"] and len(tok) == 17:
                station = np.array([float(x) for x in tok[1:]]).reshape(4, 4)
            elif tok[:1] == ["photoreg_grid_shape"] and len(tok) == 3:
                grid_shape = (int(tok[1]), int(tok[2]))
        except ValueError:
            raise InputError(f"comment {c!r} holds non-numbers", path=path, field=tok[0]) from None
    if grid is not None and grid_shape is None and len(grid):
        grid_shape = (int(grid[:, 0].max()) + 1, int(grid[:, 1].max()) + 1)
    if grid is not None and (len(grid) == 0 or grid.min() < 0 or grid[:, 0].max() >= grid_shape[0]
                             or grid[:, 1].max() >= grid_shape[1]):
        log.warning("%s: row/column properties outside the grid %s; grid ignored", path, grid_shape)
        grid = grid_shape = None
    return [Scan(xyz, intensity, rgb, normals, source=str(path), name=path.stem, intensity_range=irange,
                 grid=grid, grid_shape=grid_shape, station=station)]

"""LAS / LAZ point clouds through laspy (LAZ needs the ``lazrs`` backend: ``pip install "laspy[lazrs]"``).

Conventions:

* ``xyz`` are the scaled coordinates (``X * scale + offset``) in float64, as georeferenced as
  the file is.
* ``intensity`` is the uint16 LAS intensity as float32, unchanged; ``intensity_range`` is the
  format's declared range (0, 65535) (many writers use only 0..255: renderers stretch by
  percentiles anyway).
* ``rgb``: LAS colour is 16-bit by the specification, but many writers store 8-bit values; the
  channels are shifted down by 8 bits only when some value exceeds 255. A colour dimension
  that is zero everywhere (``plane.laz``) is treated as "no colour recorded" and dropped.
* Normals come from extra-bytes dimensions named ``nx/ny/nz``, ``normal_x/y/z`` or
  ``normalx/y/z`` (any case), when present.
* A LAS file is one scan (no station pose).
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..scan import Scan

__all__ = ["read_las", "LAS_INTENSITY_RANGE"]

log = logging.getLogger(__name__)

LAS_INTENSITY_RANGE = (0.0, 65535.0)
_NORMAL_NAMES = (("nx", "ny", "nz"), ("normal_x", "normal_y", "normal_z"), ("normalx", "normaly", "normalz"))


def read_las(path) -> list[Scan]:
    """Read a LAS or LAZ file as one :class:`Scan`."""
    try:
        import laspy
    except ImportError as e:  # pragma: no cover - declared dependency
        raise InputError(f"reading LAS/LAZ needs laspy ({e}); pip install 'laspy[lazrs]'") from None
    path = Path(path)
    if not path.is_file():
        raise InputError("file not found", path=path)
    compressed = False
    quiet = logging.getLogger("laspy")  # it logs a failed read itself (twice) before raising: we raise one message
    level = quiet.level
    quiet.setLevel(logging.CRITICAL)
    try:
        with laspy.open(str(path)) as reader:
            header = reader.header
            compressed = bool(getattr(reader.header, "are_points_compressed", False))
        if not compressed:
            need = int(header.offset_to_point_data) + int(header.point_count) * int(header.point_format.size)
            have = path.stat().st_size
            if have < need:
                raise InputError(f"the file is truncated: the header declares {header.point_count} points "
                                 f"({need} bytes) but the file has {have} bytes", path=path)
        las = laspy.read(str(path))
    except InputError:
        raise
    except MemoryError:
        raise
    except Exception as e:  # noqa: BLE001 - laspy and its LAZ backends raise many types
        msg = f"{type(e).__name__}: {e}" if not isinstance(e, laspy.errors.LaspyException) else str(e)
        if "backend" in msg.lower():
            msg += " (LAZ needs a decompression backend: pip install 'laspy[lazrs]')"
        elif compressed or path.suffix.lower() == ".laz":
            msg += " (truncated or corrupt LAZ?)"
        raise InputError(f"cannot read LAS/LAZ: {msg}", path=path) from None
    finally:
        quiet.setLevel(level)

    n = len(las.points)
    declared = int(las.header.point_count)
    if n != declared:
        log.warning("%s: header declares %d points, %d read", path, declared, n)
    xyz = np.stack([np.asarray(las.x, dtype=np.float64), np.asarray(las.y, dtype=np.float64),
                    np.asarray(las.z, dtype=np.float64)], axis=1)
    dims = list(las.point_format.dimension_names)
    intensity = np.asarray(las.intensity, dtype=np.float32) if "intensity" in dims else None

    rgb = None
    if {"red", "green", "blue"} <= set(dims):
        c = np.stack([np.asarray(las.red), np.asarray(las.green), np.asarray(las.blue)], axis=1)
        if c.size and not c.any():
            log.info("%s: colour channels are zero everywhere; treated as no colour", path)
        elif c.size:
            rgb = (c >> 8).astype(np.uint8) if int(c.max()) > 255 else c.astype(np.uint8)

    normals = None
    lower = {d.lower(): d for d in dims}
    for trio in _NORMAL_NAMES:
        if all(t in lower for t in trio):
            normals = np.stack([np.asarray(las[lower[t]], dtype=np.float32) for t in trio], axis=1)
            break

    return [Scan(xyz, intensity, rgb, normals, source=str(path), name=path.stem,
                 intensity_range=LAS_INTENSITY_RANGE if intensity is not None else None)]

"""photoreg: register photographs to laser scans; calibrated cameras and textured meshes."""

from __future__ import annotations

__version__ = "0.1.0"

from .camera import Camera  # noqa: E402
from .errors import ConfigError, InputError, PhotoregError, ReconstructionError, RegistrationError  # noqa: E402
from .mesh import Mesh, read_mesh, write_mesh  # noqa: E402
from .scan import Scan, ScanImage  # noqa: E402


def load_scan(path, merge: bool = True):
    """Read a scan file (E57, PTX, LAS/LAZ, PLY, PTS, KITTI .bin), or a folder of them (merged); see
    :mod:`photoreg.formats`."""
    from .formats import load_scan as _load

    return _load(path, merge=merge)


__all__ = ["Camera", "Scan", "ScanImage", "Mesh", "read_mesh", "write_mesh", "load_scan", "PhotoregError",
           "InputError", "ConfigError", "RegistrationError", "ReconstructionError", "__version__"]

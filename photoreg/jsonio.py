"""JSON helpers shared by the writers: numpy arrays/scalars and paths as plain JSON values."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def json_default(o):
    """``json.dumps(..., default=json_default)``: arrays → lists, numpy scalars → numbers, paths → str."""
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def strict_json(o):
    """``o`` with NaN / ±inf floats (also inside numpy arrays) as ``None``: the JSON other tools parse (``NaN`` is
    Python's extension, which ``JSON.parse`` and most readers refuse)."""
    if isinstance(o, float):
        return o if np.isfinite(o) else None
    if isinstance(o, dict):
        return {k: strict_json(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [strict_json(v) for v in o]
    if isinstance(o, np.ndarray):
        return strict_json(o.tolist())
    if isinstance(o, np.generic):
        return strict_json(o.item())
    return o

"""Saving and loading an :class:`~photoreg.sfm.SfMModel` between pipeline steps.

The model is stored as ``model.json`` (cameras, intrinsics, groups, unregistered photos, stats)
plus ``model.npz`` (points, colours, tracks flattened as (point, image, u, v) rows and the
keypoint↔point tables). The pycolmap reconstruction (at the SfM image size, COLMAP
conventions) is stored beside them in ``colmap/``.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from ..camera import Camera
from ..errors import InputError
from ..jsonio import json_default as _default


def save_model(model, folder: Path) -> None:
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    names = sorted(set(model.cameras) | set(model.intrinsics) | {n for t in model.tracks for n, _ in t})
    idx = {n: i for i, n in enumerate(names)}
    rows = [(p, idx[n], float(uv[0]), float(uv[1])) for p, t in enumerate(model.tracks) for n, uv in t]
    tr = np.asarray(rows, dtype=np.float64).reshape(-1, 4)
    kp = {f"kp_{k}": np.stack([a, b]) for k, (a, b) in model.keypoint_points.items()}
    meta = {"names": names, "cameras": {k: c.to_dict() for k, c in model.cameras.items()},
            "intrinsics": {k: c.to_dict() for k, c in model.intrinsics.items()},
            "unregistered": model.unregistered, "camera_ids": model.camera_ids,
            "camera_models": {str(k): v for k, v in model.camera_models.items()},
            "database_path": _rel(model.database_path, folder),
            "image_dir": _rel(model.image_dir, folder),
            "sfm_sizes": {k: list(v) for k, v in model.sfm_sizes.items()},
            "stats": model.stats, "kp_names": sorted(model.keypoint_points)}
    tmp = folder / f".model.npz.tmp{os.getpid()}.npz"
    np.savez_compressed(tmp, points3d=model.points3d, colors=model.colors, tracks=tr, **kp)
    os.replace(tmp, folder / "model.npz")
    if model.reconstruction is not None:
        rec_dir = folder / "colmap"
        rec_dir.mkdir(exist_ok=True)
        model.reconstruction.write(str(rec_dir))
    tmpj = folder / f".model.json.tmp{os.getpid()}"
    tmpj.write_text(json.dumps(meta, indent=1, default=_default))
    os.replace(tmpj, folder / "model.json")


def load_model(folder: Path):
    from ..sfm import SfMModel

    folder = Path(folder)
    try:
        meta = json.loads((folder / "model.json").read_text())
        arr = np.load(folder / "model.npz")
    except (OSError, ValueError) as e:
        raise InputError(f"cannot read the saved model: {e}", path=folder) from None
    names = meta["names"]
    tr = arr["tracks"]
    n = len(arr["points3d"])
    tracks: list[list] = [[] for _ in range(n)]
    for p, i, u, v in tr:
        tracks[int(p)].append((names[int(i)], np.array([u, v])))
    kp = {k: (arr[f"kp_{k}"][0], arr[f"kp_{k}"][1]) for k in meta.get("kp_names", []) if f"kp_{k}" in arr}
    rec = None
    if (folder / "colmap").is_dir():
        from .._colmap import pycolmap

        rec = pycolmap.Reconstruction(str(folder / "colmap"))
    return SfMModel(reconstruction=rec,
        cameras={k: Camera.from_dict(d) for k, d in meta["cameras"].items()},
        points3d=arr["points3d"], colors=arr["colors"], tracks=tracks,
        unregistered=meta.get("unregistered", {}), camera_ids=meta.get("camera_ids", {}),
        intrinsics={k: Camera.from_dict(d) for k, d in meta.get("intrinsics", {}).items()},
        camera_models={int(k): v for k, v in meta.get("camera_models", {}).items()},
        keypoint_points=kp,
        database_path=_unrel(meta.get("database_path"), folder),
        image_dir=_unrel(meta.get("image_dir"), folder),
        sfm_sizes={k: tuple(v) for k, v in meta.get("sfm_sizes", {}).items()}, stats=meta.get("stats", {}))


def _rel(p, folder: Path) -> str | None:
    """Paths inside the step folder are stored relative to it (the step folder is renamed when done)."""
    if not p:
        return None
    p = Path(p).resolve()
    base = Path(folder).resolve().parent
    try:
        return "@step/" + str(p.relative_to(base))
    except ValueError:
        return str(p)


def _unrel(s: str | None, folder: Path) -> Path | None:
    if not s:
        return None
    if s.startswith("@step/"):
        return Path(folder).resolve().parent / s[len("@step/"):]
    return Path(s)

"""``photoreg pick``: the scan point a pixel of a render shows (for manual control points).

    photoreg pick DIR/STEM.json U,V [U,V ...] [--scan SCAN] [--out POINTS.csv]

``--out`` names a CSV file (written under a temporary name and renamed, so an existing file is replaced
whole); a folder there is refused.

``DIR/STEM.json`` is what ``photoreg render`` wrote (it names the scan; ``STEM_index.npy`` beside it maps
each pixel to its scan point). Pick features in ``STEM.png`` with any image viewer, then this prints the
scan coordinates of each pixel: ``u,v,X,Y,Z,point`` (float64, the scan's own frame, georeferenced or not).
A pixel the render left empty takes the nearest shown point within ``--radius`` px (default 2), else it is
reported and left out. Pair the rows with the same features' pixels in the photo to make
``control_points/<photo>.csv`` (``u,v,X,Y,Z``).
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np

from ..cli import number, register
from ..errors import InputError

log = logging.getLogger(__name__)


def add_arguments(p) -> None:
    p.add_argument("render", type=Path, help="the .json that photoreg render wrote (STEM.json)")
    p.add_argument("pixels", nargs="+", help="render pixels U,V (OpenCV convention: (0,0) is the top-left pixel)")
    p.add_argument("--scan", type=Path, help="the scan file or folder (default: the one the render names)")
    p.add_argument("--radius", type=number(float, ge=0), default=2.0, help="search radius (px) around an empty pixel")
    p.add_argument("--out", type=Path, help="write the rows to this CSV file, replacing it if it exists (default: "
                   "print them); its folder is created")
    p.set_defaults(out_file="CSV")  # --out is a file, not an output folder


def _pixels(values: list[str]) -> np.ndarray:
    out = []
    for s in values:
        try:
            u, v = (float(x) for x in s.replace(";", ",").split(","))
        except ValueError:
            raise InputError(f"pixel {s!r} is not U,V (two numbers)", field="pixels") from None
        out.append((u, v))
    return np.array(out, np.float64).reshape(-1, 2)


def run(args) -> int:
    from ..formats import load_scan
    from ..formats.cameras import atomic_write

    meta_path = Path(args.render)
    if meta_path.suffix.lower() != ".json":
        raise InputError("expected the .json that photoreg render wrote (STEM.json)", path=meta_path)
    try:
        meta = json.loads(meta_path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise InputError(f"cannot read the render's description: {e}", path=meta_path) from None
    index_path = meta_path.with_name(f"{meta_path.stem}_index.npy")
    if not index_path.is_file():
        raise InputError(f"no {index_path.name} beside it (render writes STEM_index.npy)", path=meta_path)
    try:
        index = np.load(index_path)  # allow_pickle=False: an object array is refused, not unpickled
    except (OSError, ValueError, EOFError) as e:
        raise InputError(f"cannot read the render's index map ({e}); expected the int64 array render writes: "
                         "render again", path=index_path) from None
    if not isinstance(index, np.ndarray) or index.ndim != 2 or not np.issubdtype(index.dtype, np.integer):
        what = f"{index.dtype} array of shape {index.shape}" if isinstance(index, np.ndarray) else type(index).__name__
        raise InputError(f"the index map is a {what}; expected the 2-D integer array render writes: render again",
                         path=index_path)
    named = meta.get("scan") if isinstance(meta.get("scan"), str) else ""
    scan_path = args.scan or Path(named)
    if not args.scan and named and not scan_path.is_absolute() and (meta_path.parent / scan_path).exists():
        scan_path = meta_path.parent / scan_path  # an older render: relative to where it was run
    if not (args.scan or named) or not Path(scan_path).exists():  # a file, or a folder of scan files
        raise InputError(f"the scan it names ({meta.get('scan')!r}) is not found here; give --scan", path=meta_path,
                         field="scan")
    uv = _pixels(args.pixels)
    h, w = index.shape
    scan = load_scan(scan_path)
    if int(index.max(initial=-1)) >= len(scan):
        raise InputError(f"the index map refers to point {int(index.max())} but the scan has {len(scan)}: not the "
                         "scan this render was made from", path=scan_path, field="scan")
    ys, xs = np.nonzero(index >= 0)
    rows = ["u,v,X,Y,Z,point"]
    missing, bad = [], []
    for u, v in uv:
        if not (-0.5 <= u <= w - 0.5 and -0.5 <= v <= h - 0.5):
            raise InputError(f"pixel ({u:g}, {v:g}) is outside the {w}×{h} render", field="pixels")
        x, y = int(round(u)), int(round(v))
        j = int(index[y, x])
        if j < 0 and len(xs):
            d2 = (xs - u) ** 2 + (ys - v) ** 2
            k = int(np.argmin(d2))
            if d2[k] <= args.radius ** 2:
                j = int(index[ys[k], xs[k]])
        if j < 0:
            missing.append(f"({u:g}, {v:g})")
            continue
        X = scan.xyz[j]
        if not np.isfinite(X).all():
            bad.append(f"({u:g}, {v:g}) → point {j} {np.round(X, 6).tolist()}")
            continue
        rows.append(f"{u:g},{v:g},{X[0]:.6f},{X[1]:.6f},{X[2]:.6f},{j}")
    if bad:  # a render never shows such a point: the scan is not the one it was made from, or is damaged
        raise InputError(f"pixel(s) {', '.join(bad)} show scan points with non-finite coordinates, not usable as "
                         "control points: is this the scan the render was made from?", path=scan_path, field="scan")
    text = "\n".join(rows) + "\n"
    if args.out:
        atomic_write(args.out, text)
        print(f"{len(rows) - 1} points written to {args.out}")
    else:
        print(text, end="")
    if missing:
        log.warning("no scan point within %g px of %s (the render is empty there)", args.radius, ", ".join(missing))
    return 0 if len(rows) > 1 else 1


register("pick", "scan coordinates of render pixels (for manual control points)", add_arguments, run)

"""``photoreg render``: render a scan into an intensity image with depth, index and mask maps.

    photoreg render SCAN --camera CAM.json [--name IMG_0001] [--mesh MESH] --out DIR
    photoreg render SCAN --panorama [--width 4096] --out DIR
    photoreg render SCAN --grid --out DIR

``CAM.json`` is a :meth:`Camera.to_dict` object, a list of them, or a synthetic
``ground_truth.json`` (``cameras`` list), or any camera file or folder ``texture --cameras`` reads
(COLMAP, Metashape XML, Bundler, OpenMVS, register's ``cameras/<format>``, ...); pick one of several
with ``--name``, matched against the camera name, its image file name or stem. Outputs in ``DIR`` (each
written to a temporary name, then renamed):
``<stem>.png`` (8-bit image), ``<stem>_depth.tiff`` (float32 metres, NaN empty),
``<stem>_index.npy`` (int64 point index, −1 empty), ``<stem>_mask.png``, ``<stem>.json``
(camera, statistics) and, with ``--photo``, ``<stem>_overlay.png`` (render edges on the photo).
"""

from __future__ import annotations

import io
import json
import logging
from pathlib import Path

import numpy as np

from ..cli import file_stem, number, register
from ..errors import InputError
from ..formats.cameras import atomic_write
from ..jsonio import strict_json
from ..outputs import output_set

log = logging.getLogger(__name__)


def add_arguments(p) -> None:
    p.add_argument("scan", type=Path, help="scan file (E57, PTX, LAS/LAZ, PLY, PTS, KITTI .bin), or a folder of "
                   "them (one per station, in one frame: merged)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--camera", type=Path, help="camera file or folder: our JSON (Camera.to_dict, a list, "
                   "ground_truth.json), COLMAP, Metashape XML, Bundler, OpenMVS, register's cameras/<format>, ...")
    g.add_argument("--panorama", action="store_true", help="equirectangular render from the scanner station")
    g.add_argument("--grid", action="store_true", help="native row/column image of a structured scan")
    p.add_argument("--name", help="camera to render when the file holds several (name, image file name or stem)")
    p.add_argument("--mesh", type=Path, help="the scan's mesh (PLY/OBJ): decides visibility, fills the surface")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--stem", type=file_stem,
                   help="output file stem (default: the camera name without its folder and image suffix, "
                   "'panorama' or 'grid')")
    p.add_argument("--attribute", default="intensity", choices=("intensity", "rgb"))
    p.add_argument("--normalize", default="percentile", choices=("percentile", "rank", "clahe", "minmax", "none"))
    p.add_argument("--scale", type=number(float, gt=0), default=1.0,
                   help="render at this fraction of the camera's size")
    p.add_argument("--width", type=number(int, ge=1),
                   help="panorama width (default: the scan's angular resolution over 360°, 256–8192)")
    p.add_argument("--height", type=number(int, ge=1), help="panorama height (default width/2)")
    p.add_argument("--no-splat", action="store_true", help="one pixel per point")
    p.add_argument("--splat-scale", type=number(float, gt=0), default=1.0, help="footprint size factor")
    p.add_argument("--no-fill", action="store_true", help="do not fill small holes")
    p.add_argument("--photo", type=Path, help="photo to overlay the render's depth edges on")


def load_camera(path: Path, name: str | None = None):
    """A :class:`Camera` from a camera file (:func:`photoreg.formats.cameras.read_camera_file`)."""
    from ..formats.cameras import read_camera_file

    return read_camera_file(path, name)


def _load_scan(path: Path):
    from ..formats import load_scan  # every scan format, KITTI .bin included

    return load_scan(path)


def _name_stem(name: str | None) -> str:
    """A camera name as an output stem: its last path part, less an image suffix (photo.png → photo)."""
    from ..pipeline import PHOTO_SUFFIXES

    p = Path(name or "")
    return p.stem if p.suffix.lower() in PHOTO_SUFFIXES else p.name


def _imwrite(path: Path, img) -> None:
    """Encode by the suffix and write atomically; a failure names the file and the OS reason."""
    import cv2

    ok, buf = cv2.imencode(path.suffix, img)
    if not ok:
        raise InputError(f"cannot encode the image as {path.suffix}", path=path)
    atomic_write(path, buf.tobytes())


def depth_edge_mask(depth: np.ndarray, rel: float = 0.1) -> np.ndarray:
    """Near-side pixels of depth discontinuities (neighbour farther by more than ``rel``)."""
    d = np.where(np.isfinite(depth), depth, np.nan)
    e = np.zeros(d.shape, bool)
    with np.errstate(invalid="ignore"):
        for ax in (0, 1):
            a = d[:-1] if ax == 0 else d[:, :-1]
            b = d[1:] if ax == 0 else d[:, 1:]
            j = np.abs(a - b) > rel * np.fmin(a, b)
            ea = np.nan_to_num(j & (a < b), nan=False)
            eb = np.nan_to_num(j & (b < a), nan=False)
            if ax == 0:
                e[:-1] |= ea
                e[1:] |= eb
            else:
                e[:, :-1] |= ea
                e[:, 1:] |= eb
    return e


def run(args) -> int:
    import cv2

    from ..formats import read_image
    from ..mesh import read_mesh
    from ..progress import bar
    from ..render import check_render_size, render_grid, render_panorama, render_pinhole

    if not (args.camera or args.panorama or args.grid):
        raise InputError("choose what to render: --camera CAM.json, --panorama or --grid", field="camera")
    normalize = None if args.normalize == "none" else args.normalize
    # the small inputs first (a bad camera or photo fails before a large scan is read), nothing written
    # until everything is rendered
    camera = None
    if not (args.grid or args.panorama):
        camera = load_camera(args.camera, args.name)
        check_render_size(camera.width, camera.height, path=args.camera, field="width/height")
        if args.scale != 1.0:
            camera = camera.scaled(args.scale)
            check_render_size(camera.width, camera.height, field="--scale")
    elif args.panorama and args.width is not None:
        check_render_size(args.width, args.height or max(1, args.width // 2), field="--width/--height")
    photo = None if args.photo is None else read_image(args.photo, "photo", cv2.IMREAD_COLOR)
    scan = _load_scan(args.scan)
    log.info("%s: %d points", args.scan, len(scan))
    if args.grid:
        r = render_grid(scan, attribute=args.attribute, normalize=normalize)
        stem = args.stem or "grid"
    elif args.panorama:
        r = render_panorama(scan, width=args.width, height=args.height, attribute=args.attribute,
                            normalize=normalize, splat=not args.no_splat, splat_scale=args.splat_scale,
                            fill_holes=not args.no_fill)
        stem = args.stem or "panorama"
    else:
        mesh = read_mesh(args.mesh) if args.mesh else None
        r = render_pinhole(scan, camera, attribute=args.attribute, normalize=normalize, splat=not args.no_splat,
                           splat_scale=args.splat_scale, mesh=mesh, fill_holes=not args.no_fill,
                           progress=bar("render"))
        stem = args.stem or _name_stem(camera.name) or "render"
    img = r.image_u8
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    vis = None
    if photo is not None:
        if photo.shape[:2] != r.mask.shape:
            photo = cv2.resize(photo, (r.width, r.height), interpolation=cv2.INTER_AREA)
        vis = photo.copy()
        vis[r.mask] = (0.6 * vis[r.mask] + 0.4 * cv2.cvtColor(r.image_u8 if r.image.ndim == 2 else
                                                                 r.image_u8[..., 0], cv2.COLOR_GRAY2BGR)[r.mask])
        vis[depth_edge_mask(r.depth)] = (0, 0, 255)
    out = Path(args.out)
    meta = {"scan": str(Path(args.scan).resolve()), "kind": r.kind, "width": r.width, "height": r.height,
            "coverage": r.coverage, "camera": None if camera is None else camera.to_dict(),
            "station": None if r.station is None else np.asarray(r.station).tolist(),
            "stats": {k: (float(v) if isinstance(v, float | np.floating) else v) for k, v in r.stats.items()}}
    with output_set(out, "render", last=(f"{stem}.json",)) as tmp:  # the JSON (what pick reads) last
        _imwrite(tmp / f"{stem}.png", img)
        _imwrite(tmp / f"{stem}_mask.png", (r.mask * 255).astype(np.uint8))
        _imwrite(tmp / f"{stem}_depth.tiff", r.depth.astype(np.float32))
        npy = io.BytesIO()
        np.save(npy, r.index)
        atomic_write(tmp / f"{stem}_index.npy", npy.getvalue())
        if vis is not None:
            _imwrite(tmp / f"{stem}_overlay.png", vis)
        atomic_write(tmp / f"{stem}.json", json.dumps(strict_json(meta), indent=2, default=str))
        written = sorted(p.name[len(stem):] for p in tmp.iterdir())  # what the set holds, said as it is
    log.info("wrote %s/%s{%s}: coverage %.1f %%", out, stem, ",".join(written), 100 * r.coverage)
    return 0


register("render", "render the scan into an intensity image (+ depth, index and mask maps)", add_arguments, run)

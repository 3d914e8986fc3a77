"""``photoreg wall PROJECT``: texture a near-planar wall from a photo mosaic and control points.

    photoreg wall PROJECT [--control-points CP.csv] [--out DIR] [--intrinsics CAM.json]
                          [--plane-points "x,y,z; x,y,z; x,y,z"] [--no-auto] [--mosaic DIR|IMAGE]

``PROJECT`` has ``photos/``, ``scan/`` (with intensity) and ``mesh/`` (the wall's mesh), and
optionally ``intrinsics.json`` (a :meth:`Camera.to_dict` object — or a list, one per photo, by
name — giving the calibrated lens: the photos are undistorted before the mosaic) and
``photoreg.toml`` with a ``[wall]`` table (:class:`photoreg.planar.wall.WallConfig`, the mosaic
options in ``[wall.mosaic]``). ``CP.csv`` / ``.json``: manual control points (see
:func:`photoreg.planar.wall.read_control_points`; mosaic pixels refer to ``mosaic.png`` of a
previous run with the same photos and options).

Outputs in ``DIR`` (default ``PROJECT/wall``), written to a temporary folder and moved in at the
end: ``mosaic.png``, ``mosaic_labels.png`` (index + 1 of the photo shown at each pixel, 0: none),
``mosaic_homographies.json`` (each photo's homography into the mosaic),
``ortho.png`` (orthographic intensity image of the wall), ``control_points.csv`` (used, check and
rejected points), ``control_points.png`` (their distribution and triangulation over the ortho
image and the mosaic; sparse triangles red), ``vertices.csv`` (each mesh vertex's mosaic pixel and
its flags: outside the control points' hull, in a sparse triangle), ``wall.obj`` + ``.mtl`` +
texture PNG(s), ``wall.glb``, ``report.json``.
"""

from __future__ import annotations

import csv
import io
import json
import logging
import time
from pathlib import Path

from ..cli import file_stem, register
from ..errors import InputError
from ..formats import read_image
from ..jsonio import strict_json

log = logging.getLogger("photoreg.wall")


def add_arguments(p):
    p.add_argument("project", type=Path, help="project folder with photos/, scan/ and mesh/")
    p.add_argument("--control-points", type=Path, help="manual control points (CSV or JSON)")
    p.add_argument("--out", type=Path, help="output folder (default PROJECT/wall)")
    p.add_argument("--intrinsics", type=Path,
                   help="calibrated intrinsics (Camera JSON; default PROJECT/intrinsics.json)")
    p.add_argument("--plane-points", help="three points (or vertex ids v123) picking the reference plane: "
                   "'x,y,z; x,y,z; x,y,z' (default: robust plane fit of the mesh)")
    p.add_argument("--no-auto", action="store_true", help="manual control points only (no mosaic ↔ scan matching)")
    p.add_argument("--mosaic", type=Path, help="reuse a mosaic: the output folder of an earlier run (mosaic.png, "
                   "mosaic_homographies.json, mosaic_labels.png) or a mosaic image made elsewhere (PNG/TIFF; "
                   "alpha or non-black pixels are its valid area)")
    p.add_argument("--no-loo", action="store_true", help="skip the leave-one-out check of the control points")
    p.add_argument("--ortho-pixel-size", type=float, help="ortho image pixel size in metres (default: scan spacing)")
    p.add_argument("--check-fraction", type=float, help="fraction of automatic points held out as check points")
    p.add_argument("--seam", choices=["voronoi", "graphcut"], help="mosaic seam finder")
    p.add_argument("--outside", choices=["affine", "homography"], help="mapping outside the control points' hull")
    p.add_argument("--max-page", type=int, help="texture page side limit (default 8192)")
    p.add_argument("--no-glb", action="store_true", help="do not write the GLB")
    p.add_argument("--name", type=file_stem, default="wall",
                   help="base name of the textured mesh files (default: wall)")


def _load_config(project: Path):
    from ..config import from_dict
    from ..pipeline import read_project_config
    from ..planar.wall import WallConfig

    path = project / "photoreg.toml"
    return from_dict(WallConfig, read_project_config(path).get("wall", {}), source=path, prefix="wall")


def _load_intrinsics(path: Path, photo_names: list[str]):
    from ..camera import Camera

    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise InputError(f"cannot read intrinsics JSON: {e}", path=path) from None
    if isinstance(data, dict) and "cameras" in data:
        data = data["cameras"]
    if isinstance(data, dict):
        return Camera.from_dict(data, source=path)
    if not isinstance(data, list) or not data:
        raise InputError("expected a Camera object or a list of them", path=path)
    cams = [Camera.from_dict(d, source=path) for d in data]
    if len(cams) == 1:
        return cams[0]
    by = {}
    for c in cams:
        by[c.name] = c
        by[Path(c.name).stem] = c
    out = []
    for n in photo_names:
        c = by.get(n, by.get(Path(n).stem))
        if c is None:
            raise InputError(f"no intrinsics for photo {n!r} (names: {sorted(by)[:6]}...)", path=path)
        out.append(c)
    return out


def load_mosaic(path: Path):
    """A :class:`~photoreg.planar.mosaic.Mosaic` from an earlier run's folder or from a mosaic image."""
    import cv2
    import numpy as np

    from ..camera import Camera
    from ..planar.mosaic import Mosaic

    path = Path(path)
    img_p = path / "mosaic.png" if path.is_dir() else path
    img = read_image(img_p, "mosaic image")
    if img.ndim == 2:
        img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    if img.dtype != np.uint8:
        img = (img.astype(np.float32) / 257.0 + 0.5).astype(np.uint8)
    if img.shape[2] == 4:
        mask, img = img[:, :, 3] > 0, np.ascontiguousarray(img[:, :, :3])
    else:
        mask = img.max(axis=2) > 0
    H_p, lab_p = path / "mosaic_homographies.json", path / "mosaic_labels.png"
    names, Hs, cams, gains, ref = ["mosaic"], np.eye(3)[None], None, np.ones((1, 3)), 0
    labels = np.where(mask, 0, -1).astype(np.int16)
    if path.is_dir() and H_p.is_file():
        try:
            d = json.loads(H_p.read_text())
            names = [r["name"] for r in d["photos"]]
            Hs = np.array([r["H"] for r in d["photos"]], np.float64)
            gains = np.array([r.get("gains_bgr", [1, 1, 1]) for r in d["photos"]], np.float64)
            if all("undistorted_camera" in r for r in d["photos"]):
                cams = [Camera.from_dict(r["undistorted_camera"], source=H_p) for r in d["photos"]]
            ref = names.index(d.get("reference", names[0])) if d.get("reference") in names else 0
        except (KeyError, ValueError, TypeError) as e:
            raise InputError(f"malformed mosaic homographies: {e}", path=H_p) from None
        if lab_p.is_file():
            lab = read_image(lab_p, "mosaic label map")
            if lab.ndim != 2 or lab.shape != mask.shape:
                chan = "" if lab.ndim == 2 else f" with {lab.shape[2]} channels"
                raise InputError(f"the label map is {lab.shape[1]}×{lab.shape[0]}{chan}; expected a one-channel image "
                                 f"of the mosaic's size {mask.shape[1]}×{mask.shape[0]}", path=lab_p)
            labels = lab.astype(np.int32).astype(np.int16) - 1
        else:
            log.warning("%s: no mosaic_labels.png: every mosaic pixel is taken as the first photo's (%s)", path,
                        names[0] if names else "?")
    return Mosaic(image=img, mask=mask, labels=labels, homographies=Hs, names=names, cameras=cams,
                  source_cameras=None, gains=gains, reference=ref, bands=0,
                  report={"loaded_from": str(path), "size": [img.shape[1], img.shape[0]], "photos": len(names),
                          "pairs_used": 0, "bands": 0, "seams": {}})


def _atomic_png(path: Path, img) -> None:
    import cv2

    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise InputError("cannot encode PNG", path=path)
    path.write_bytes(buf.tobytes())


def _cp_csv(res) -> str:
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["name", "source", "status", "x", "y", "z", "s", "t", "u", "v", "score"])
    superseded = set(res.report.get("merge", {}).get("superseded", []))
    for status, cps in (("used", res.control_points), ("rejected", res.rejected)):
        for r in cps.to_rows():
            st = "check" if (status == "used" and r["check"]) else status
            if status == "rejected" and r["name"] in superseded:
                st = "superseded"  # an automatic point next to a manual one, which replaces it
            w.writerow([r["name"], r["source"], st] + [f"{r[k]:.6f}" for k in ("x", "y", "z", "s", "t")]
                       + [f"{r['u']:.3f}", f"{r['v']:.3f}", f"{r['score']:.3f}"])
    return buf.getvalue()


def _vertices_csv(res) -> str:
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["vertex", "mosaic_x", "mosaic_y", "outside_hull", "sparse"])
    for i, ((x, y), o, sp) in enumerate(zip(res.uv_px, res.outside, res.sparse)):
        w.writerow([i, f"{x:.3f}", f"{y:.3f}", int(o), int(sp)])
    return buf.getvalue()


def write_outputs(res, out: Path, *, name: str = "wall", glb: bool = True, t0: float | None = None) -> Path:
    """Write a :class:`~photoreg.planar.wall.WallResult` into ``out`` (see the module docstring), atomically:
    everything goes to a temporary folder first and is moved in at the end (``report.json`` last)."""
    import numpy as np

    from ..outputs import output_set
    from ..planar.wall import draw_control_points
    from ..texture import export_glb, export_obj

    rep = res.report
    out = Path(out)
    with output_set(out, "wall") as tmp:
        _atomic_png(tmp / "mosaic.png", res.mosaic.image)
        lab = res.mosaic.labels.astype(np.int32) + 1
        _atomic_png(tmp / "mosaic_labels.png", lab.astype(np.uint8 if lab.max() < 256 else np.uint16))
        (tmp / "mosaic_homographies.json").write_text(json.dumps(res.mosaic.homographies_dict(), indent=1))
        _atomic_png(tmp / "ortho.png", res.ortho.image_u8)
        (tmp / "control_points.csv").write_text(_cp_csv(res))
        (tmp / "vertices.csv").write_text(_vertices_csv(res))
        _atomic_png(tmp / "control_points.png", draw_control_points(res.ortho, res.mosaic, res.control_points,
                                                                    res.wall_map, res.rejected))
        export_obj(res.mesh, tmp / f"{name}.obj")
        if glb:
            export_glb(res.mesh, tmp / f"{name}.glb")
        if t0 is not None:
            rep["times_s"]["export"] = round(time.perf_counter() - t0 - rep["times_s"]["total"], 3)
        (tmp / "report.json").write_text(json.dumps(strict_json(rep), indent=1, default=float))
    return out


def run(args) -> int:
    import dataclasses

    import cv2

    from ..formats import load_scan, require_points
    from ..mesh import read_mesh
    from ..pipeline import Project, require_folder
    from ..planar.wall import process_wall, read_control_points
    from ..progress import bar

    proj = Project(require_folder(args.project, "project folder"))
    cfg = _load_config(proj.root)
    changes = {}
    if args.plane_points:
        changes["plane_points"] = args.plane_points
    if args.no_auto:
        changes["auto"] = False
    if args.ortho_pixel_size:
        changes["ortho_pixel_size"] = args.ortho_pixel_size
    if args.check_fraction is not None:
        changes["check_fraction"] = args.check_fraction
    if args.outside:
        changes["outside"] = args.outside
    if args.max_page:
        changes["max_page"] = args.max_page
    if args.seam:
        changes["mosaic"] = dataclasses.replace(cfg.mosaic, seam=args.seam)
    if args.no_loo:
        changes["loo"] = False
    cfg = dataclasses.replace(cfg, **changes)
    photos = proj.photos()
    mesh_p = proj.mesh_path()
    if mesh_p is None:
        raise InputError("project has no mesh (mesh/*.ply or .obj): the wall path textures the wall's mesh",
                         path=proj.root, field="mesh")
    manual, plane = None, None
    if args.control_points:
        manual, plane = read_control_points(args.control_points)
        if plane is not None and not cfg.plane_points:
            cfg = dataclasses.replace(cfg, plane_points=plane)
    if not cfg.auto and not manual:
        raise InputError("--no-auto needs manual control points (--control-points)")
    names = [p.name for p in photos]
    intr_p = args.intrinsics or next((q for q in (proj.root / "intrinsics.json", proj.root / "cameras" /
                                                  "intrinsics.json") if q.is_file()), None)
    intr = _load_intrinsics(intr_p, names) if intr_p is not None else None
    if intr is None:
        log.warning("no intrinsics (PROJECT/intrinsics.json or --intrinsics): the photos are not undistorted")
    mosaic = load_mosaic(args.mosaic) if args.mosaic else None
    images = []
    for p in photos if mosaic is None else []:
        images.append(read_image(p, "photo", cv2.IMREAD_COLOR))
    scan_p = proj.scan_path()  # the file, or scan/ when it holds several (merged)
    scan = load_scan(scan_p)  # non-finite points dropped (and counted) by the reader
    require_points(scan_p, [scan], "nothing to match the wall's photos to")
    mesh = read_mesh(mesh_p)
    t0 = time.perf_counter()
    res = process_wall(images, scan, mesh, names=names, intrinsics=intr, manual=manual, config=cfg,
                       mosaic=mosaic, progress=bar("wall"))
    rep = res.report
    rep["inputs"] = {"photos": names, "scan": str(scan_p), "mesh": str(mesh_p),
                     "intrinsics": str(intr_p) if intr_p else None,
                     "control_points": str(args.control_points) if args.control_points else None}
    out = args.out or proj.root / "wall"
    write_outputs(res, out, name=args.name, glb=not args.no_glb, t0=t0)
    m = rep["mosaic"]
    cp = rep["control_points"]
    chk = rep["check_points"]
    seam = m.get("seams", {}).get("all", {})
    if mosaic:  # a reused mosaic: its seams were measured by the run that made it
        print(f"mosaic {m['size'][0]}×{m['size'][1]} px loaded from {args.mosaic}")
    else:
        print(f"mosaic {m['size'][0]}×{m['size'][1]} px from {m['photos']} photos ({m['pairs_used']} pairs, "
              f"{m['bands']} bands), seam error median {seam.get('median', float('nan')):.2f} px, "
              f"p90 {seam.get('p90', float('nan')):.2f} px")
    sup = f", {cp['superseded']} automatic replaced by manual ones" if cp.get("superseded") else ""
    print(f"control points: {cp['used']} used ({cp['auto']} automatic, {cp['manual']} manual), {cp['check']} check, "
          f"{cp['rejected']} rejected{sup}; hull covers {100 * cp['hull_area_fraction']:.0f} % of the wall")
    if chk.get("error_px"):
        print(f"check points: median {chk['error_px']['median']:.2f} px / {chk['error_mm']['median']:.2f} mm, "
              f"p90 {chk['error_px']['p90']:.2f} px / {chk['error_mm']['p90']:.2f} mm ({chk['n_inside']} points)")
    v = rep["vertices"]
    print(f"vertices: {v['total']}, {v['outside_hull']} outside the control points' hull, "
          f"{v['in_sparse_triangles']} in sparse triangles (add control points there) → {out}")
    if v["outside_hull"]:  # said as a warning: their UVs are extrapolated, not interpolated between control points
        log.warning("%d of %d vertices (%.1f %% of the wall's) lie outside the control points' hull (it covers %.0f "
                    "%% of the wall): their texture coordinates are extrapolated (%s); add control points there "
                    "(--control-points)", v["outside_hull"], v["total"], 100 * v["outside_hull"] / max(1, v["total"]),
                    100 * cp["hull_area_fraction"], cfg.outside)
    return 0


register("wall", "texture a near-planar wall: photo mosaic, control points, Delaunay UVs", add_arguments, run)

"""``photoreg texture``: texture a mesh from posed photos (OBJ + MTL + PNG pages, GLB, report.json).

Two forms::

    photoreg texture --mesh M.ply --cameras CAMS --images DIR --out DIR
    photoreg texture PROJECT            # a register project (mesh/, cameras/, photos/) or a folder with
                                        # mesh.ply | mesh.obj | scene_mesh.ply, cameras.json | scene.mvs
                                        # and images/ → PROJECT/texture/

``CAMS`` is any camera file or folder photoreg reads (:func:`photoreg.formats.cameras.read_posed_cameras`):
our JSON list of camera dicts (:meth:`photoreg.camera.Camera.to_dict`, or ``{"cameras": [...]}``), an
OpenMVS scene (``.mvs``), a COLMAP model folder, Metashape XML, Bundler ``bundle.out``, OpenCV JSON,
nerfstudio ``transforms.json``, or ``register``'s ``cameras/`` folder. Images are found by the camera's name in
DIR (or by its stem with any image suffix), those of a PMVS folder also by their index (its
``visualize/NNNNNNNN.jpg``, where ``image_list.txt`` names the camera after the original photo); cameras whose
image is missing are dropped with a warning. ``--holdout NAME`` textures without that view and scores the result in it.
"""

from __future__ import annotations

import dataclasses
import glob
import json
import logging
import math
import re
import time
from pathlib import Path

from ..cli import file_stem, flag_errors, register
from ..errors import InputError
from ..jsonio import strict_json
from ..outputs import output_set

log = logging.getLogger("photoreg.texture")
_IMG_SUFFIXES = (".jpg", ".jpeg", ".png", ".tif", ".tiff", ".JPG", ".JPEG", ".PNG", ".TIF", ".TIFF")


def add_arguments(p):
    p.add_argument("project", nargs="?", type=Path, help="project folder (instead of --mesh/--cameras/--images)")
    p.add_argument("--mesh", type=Path, help="mesh to texture (.ply / .obj)")
    p.add_argument("--cameras", type=Path, help="camera file or folder: our JSON, OpenMVS .mvs, COLMAP, Metashape "
                   "XML, Bundler, OpenCV JSON, transforms.json, a PMVS folder, or register's cameras/ folder")
    p.add_argument("--images", type=Path, help="folder of the photos")
    p.add_argument("--out", type=Path, help="output folder (default PROJECT/texture)")
    p.add_argument("--selection", choices=["mrf", "cost", "region"], help="view selection (default: the project's "
                   "[texture] selection, else mrf)")
    p.add_argument("--texel-scale", type=float, help="texels per photo pixel (default 1)")
    p.add_argument("--max-page", type=int, help="page side limit, a power of two (default 8192)")
    p.add_argument("--no-level", action="store_true", help="skip global seam leveling")
    p.add_argument("--no-blend", action="store_true", help="skip multi-band blending")
    p.add_argument("--adjust", action="store_true", help="automatic local misalignment correction along seams")
    p.add_argument("--uv-edits", type=Path, help="JSON of manual UV edits (point, displacement|pixels, radius)")
    p.add_argument("--no-glb", action="store_true", help="do not write the GLB")
    p.add_argument("--holdout", help="leave this view out and report held-out PSNR/SSIM in it")
    p.add_argument("--name", type=file_stem, default="model", help="base name of the output files (default: model)")


def _find(project: Path, names) -> Path | None:
    for n in names:
        if (project / n).exists():
            return project / n
    return None


def load_cameras(path: Path, image_dir: Path | None = None):
    """Posed cameras from any camera file or folder photoreg reads (see
    :func:`photoreg.formats.cameras.read_posed_cameras`)."""
    from ..formats.cameras import read_posed_cameras

    return read_posed_cameras(path, image_dir=image_dir)


def _image_path(image_dir: Path, name: str) -> Path | None:
    p = image_dir / name
    if p.is_file():
        return p
    stem = Path(name).stem
    for s in _IMG_SUFFIXES:
        q = image_dir / (stem + s)
        if q.is_file():
            return q
    return None


def run(args) -> int:

    from ..formats import read_image
    from ..mesh import read_mesh
    from ..pipeline import require_folder
    from ..progress import bar
    from ..texture import TextureConfig, export_glb, export_obj, heldout_metrics, read_uv_edits, texture_mesh

    if args.project is not None:
        proj = require_folder(args.project, "project folder")
        mesh_p = args.mesh or _find(proj, ["mesh.ply", "mesh.obj", "mesh/mesh.ply", "mesh/mesh.obj", "scan_mesh.ply",
                                           "scene_mesh.ply"])
        if mesh_p is None and (proj / "mesh").is_dir():
            mesh_p = next(iter(sorted(q for q in (proj / "mesh").iterdir() if q.suffix.lower() in (".ply", ".obj"))),
                          None)
        cams_p = args.cameras or _find(proj, ["cameras.json", "cameras/cameras.json", "scene.mvs", "cameras"])
        img_d = args.images or _find(proj, ["images", "photos"])
        out = args.out or proj / "texture"
        missing = [n for n, v in (("mesh (mesh.ply / mesh.obj / mesh/)", mesh_p),
                                  ("cameras (cameras.json / scene.mvs / register's cameras/)", cams_p),
                                  ("images/ or photos/", img_d)) if v is None]
        if missing:
            raise InputError(f"project lacks {', '.join(missing)}; or give --mesh/--cameras/--images", path=proj)
    else:
        if not (args.mesh and args.cameras and args.images and args.out):
            raise InputError("give a PROJECT folder, or all of --mesh, --cameras, --images and --out")
        mesh_p, cams_p, img_d, out = args.mesh, args.cameras, args.images, args.out
    cfg = TextureConfig()
    if args.project is not None:  # the project's [texture] table (every table of the file checked)
        from ..config import from_dict
        from ..pipeline import read_project_config

        toml = args.project / "photoreg.toml"
        cfg = from_dict(TextureConfig, read_project_config(toml).get("texture", {}), source=toml, prefix="texture")
    over = {k: v for k, v in (("selection", args.selection), ("texel_scale", args.texel_scale),
                              ("max_page", args.max_page)) if v is not None}
    over.update({k: False for k, flag in (("level", args.no_level), ("blend", args.no_blend)) if flag})
    if args.adjust:
        over["adjust"] = True
    if args.uv_edits:
        over["uv_edits"] = read_uv_edits(args.uv_edits)
    with flag_errors({"selection": "--selection", "texel_scale": "--texel-scale", "max_page": "--max-page"}):
        cfg = dataclasses.replace(cfg, **over)
    require_folder(img_d, "image folder", field="--images")
    mesh = read_mesh(mesh_p)
    from ..formats.pmvs import pmvs_image_stems

    cams = load_cameras(cams_p, img_d)
    index = pmvs_image_stems(cams_p)  # a PMVS camera named after its original photo; its image is NNNNNNNN.*
    used, images, by_stem = [], [], []
    for c in cams:
        p = _image_path(img_d, c.name) or (_image_path(img_d, index[c.name]) if c.name in index else None)
        if p is None:
            log.warning("no image for camera %r in %s: view dropped", c.name, img_d)
            continue
        if Path(c.name).parent != Path(".") and p != img_d / c.name:
            by_stem.append(f"{c.name} → {p.name}")
        im = read_image(p, "photo")
        used.append(c)
        images.append(im)
    if by_stem:  # e.g. Bundler's list.txt names undistorted/ copies: the cameras are theirs, not the originals'
        log.warning("%d camera(s) name an image in a sub-folder that %s does not have; the image of the same name "
                    "there is used (%s%s): check it is that image (an undistorted copy has other cameras)",
                    len(by_stem), img_d, ", ".join(by_stem[:3]), ", …" if len(by_stem) > 3 else "")
    holdout = None
    if args.holdout:
        hits = [i for i, c in enumerate(used) if args.holdout in (c.name, Path(c.name).stem)]
        if not hits:
            raise InputError(f"held-out view {args.holdout!r} is not among {[c.name for c in used]}")
        holdout = (used.pop(hits[0]), images.pop(hits[0]))
    if not used:
        raise InputError("no camera has an image", path=img_d)
    t0 = time.perf_counter()
    res = texture_mesh(mesh, used, images, cfg, progress=bar("texture"))
    report = res.report
    report["inputs"] = {"mesh": str(mesh_p), "cameras": str(cams_p), "images": str(img_d),
                        "views_used": [c.name for c in used]}
    with output_set(out, "texture") as tmp:
        export_obj(res.mesh, tmp / f"{args.name}.obj")
        if not args.no_glb:
            export_glb(res.mesh, tmp / f"{args.name}.glb")
        report["times_s"]["export"] = round(time.perf_counter() - t0 - report["times_s"]["total"], 3)
        if holdout is not None:
            m = heldout_metrics(res.mesh, holdout[0], holdout[1])
            report["heldout"] = {"view": holdout[0].name, **m}
        (tmp / "report.json").write_text(json.dumps(strict_json(report), indent=1, default=float))
        new = {f.name for f in tmp.iterdir()}
    # pages of an earlier run under this name that this one did not write (fewer or other pages)
    for old in [*out.glob(f"{glob.escape(args.name)}*.png"), out / f"{args.name}.glb"]:
        if old.name not in new and old.is_file() and re.fullmatch(re.escape(args.name) + r"(_\d+\.png|\.png|\.glb)",
                                                                  old.name):
            old.unlink()
            log.info("removed %s (written by an earlier run, not by this one)", old)
    pk = report["packing"]
    sc = report["seams"].get("seam_score")
    if sc is not None and math.isfinite(sc):
        seams = f"seam score {sc:.2f}"
    elif not report["seams"].get("seam_edges"):  # one chart: no edge between two charts to score
        seams = "no seams (one view)" if report["views"] == 1 else "no seams (one chart)"
    else:
        seams = "seam score n/a (no texture detail inside the charts to compare with)"
    print(f"textured {report['faces']} faces from {report['views']} views: {report['charts']['charts']} charts, "
          f"{pk['pages']} page(s) {pk['page_sizes']}, occupancy {pk['occupancy_rectangles']:.2f}, "
          f"{seams}, {report['times_s']['total']:.1f} s → {out}")
    if report["faces_filled"]:  # their colour is interpolated from the neighbouring seen faces
        print(f"  {report['faces_filled']} faces ({100 * report['faces_filled'] / max(report['faces'], 1):.0f} %) are "
              "seen by no photo: their colour is filled in from seen neighbours (add photos of those areas)")
    if holdout is not None:
        h = report["heldout"]
        print(f"held-out {h['view']}: PSNR {h['psnr_raw']:.2f} dB raw, {h['psnr_colour_fit']:.2f} dB colour-fitted")
    return 0


register("texture", "texture a mesh from posed photos (OBJ/MTL/PNG, GLB)", add_arguments, run)

"""``photoreg pmvs PMVS_DIR --out DIR``: mesh and texture a PMVS2 folder (seed 000), or run its study.

Writes ``DIR/textured.obj`` (+ .mtl + PNG pages), ``DIR/textured.glb``, ``DIR/mesh.ply`` and
``DIR/report.json``. With ``--study`` the seed's six runs and ``--method`` each texture the mesh
without the held-out view ``--holdout`` (default: the last) and are scored in it: ``DIR/study.json``
and one comparison PNG per run (photo | render); the textured files are then those of ``--method``
without the held-out view.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from ..cli import flag_errors, register

log = logging.getLogger(__name__)


def add_arguments(p):
    from ..pmvs import MESHERS, METHODS

    p.add_argument("pmvs_dir", type=Path, metavar="PMVS_DIR", help="PMVS folder (txt/, visualize/, models/)")
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="output folder")
    p.add_argument("--mesh", type=Path, metavar="M", help="use this mesh (PLY / OBJ) instead of meshing the points")
    p.add_argument("--method", choices=METHODS, default="mrf", help="view selection (default: mrf)")
    p.add_argument("--weights", type=float, nargs=3, default=(1.0, 1.0, 1.0), metavar=("W0", "W1", "W2"),
                   help="cost weights: viewing angle, brightness, distance to the image centre (normalized to "
                   "sum 1; 0 0 0 = first visible image)")
    p.add_argument("--mesher", choices=MESHERS, default="poisson", help="surface reconstruction (default: poisson)")
    p.add_argument("--depth", type=int, default=8, help="Poisson octree depth (default: 8)")
    p.add_argument("--bbox", type=float, nargs=6, metavar=("XMIN", "YMIN", "ZMIN", "XMAX", "YMAX", "ZMAX"),
                   help="crop the points and the mesh to this box")
    p.add_argument("--option", help="the model to use (models/<option>.*; default: the first one)")
    p.add_argument("--candidates", choices=("both", "patch", "raycast"), default="both",
                   help="face candidates: patch visibility ∩ ray casting (default), patches only, ray casting only")
    p.add_argument("--study", action="store_true",
                   help="run the seed's six presets and the chosen method, each scored in a held-out view")
    p.add_argument("--holdout", type=int, help="index of the held-out view of the study (default: the last)")
    p.add_argument("--no-blend", action="store_true", help="no seam leveling or multi-band blending")
    p.add_argument("--texel-scale", type=float, default=1.0, help="texels per photo pixel (default: 1)")
    p.add_argument("--max-page", type=int, default=8192, help="largest atlas page side (default: 8192)")
    p.add_argument("--seed", type=int, default=0, help="random seed (random baseline)")


def run(args) -> int:
    from ..cli import _print
    from ..pmvs import PmvsConfig, texture_pmvs, write_pmvs_outputs
    from ..progress import bar
    from ..texture import TextureConfig

    bbox = None if args.bbox is None else (tuple(args.bbox[:3]), tuple(args.bbox[3:]))
    with flag_errors({"texel_scale": "--texel-scale", "max_page": "--max-page", "seed": "--seed",
                      "pmvs.poisson_depth": "--depth", "pmvs.seed": "--seed"}):
        tc = TextureConfig(level=not args.no_blend, blend=not args.no_blend, texel_scale=args.texel_scale,
                           max_page=args.max_page, seed=args.seed)
        cfg = PmvsConfig(option=args.option, mesher=args.mesher, poisson_depth=args.depth, bbox=bbox,
                         method=args.method, weights=tuple(args.weights), candidates=args.candidates,
                         study=args.study, holdout=args.holdout, seed=args.seed, texture=tc)
    mesh = _read_any_mesh(args.mesh) if args.mesh is not None else None
    res = texture_pmvs(args.pmvs_dir, cfg, mesh=mesh, progress=bar("pmvs"))
    paths = write_pmvs_outputs(res, args.out)
    rep = res.report
    a = rep.get("association")
    if a:
        _print(f"patches: {a['patches']} ({a['matched']} associated, {a['points_with_duplicates']} points with "
               f"duplicates, {a['unmatched_points']} points without a patch)")
    else:
        _print("no .patch file: face candidates from ray casting")
    m = rep["meshing"]
    _print(f"mesh ({m['mesher']}): {m.get('faces')} faces, {m.get('vertices')} vertices")
    if res.study:
        h = rep["study_holdout"]
        _print(f"study, held-out view {h['index']} ({h['name']}):")
        for r in res.study:
            _print(f"  {r['name']:<12} PSNR {r['psnr']:6.2f} dB  SSIM {r.get('ssim', float('nan')):.3f}  "
                   f"({r['charts']} charts)")
    if res.textured is not None:
        p = res.textured.report["packing"]
        _print(f"textured: {res.textured.report['charts']['charts']} charts on {p['pages']} page(s) "
               f"{p['page_sizes']}")
    for k in ("obj", "glb", "study", "report"):
        if k in paths:
            _print(f"wrote {paths[k]}")
    return 0


def _read_any_mesh(path: Path):
    """PLY / OBJ through photoreg; other mesh files (STL, OFF, GLB, ...) through trimesh."""
    from ..errors import InputError
    from ..mesh import Mesh, read_mesh

    if path.suffix.lower() in (".ply", ".obj"):
        return read_mesh(path)
    if not path.is_file():
        raise InputError("mesh file not found", path=path)
    import trimesh

    try:
        tm = trimesh.load(path, force="mesh", process=False)
    except Exception as e:  # noqa: BLE001 - trimesh raises many kinds
        raise InputError(f"cannot read the mesh: {e}", path=path) from None
    if not hasattr(tm, "faces") or len(tm.faces) == 0:
        raise InputError("the file holds no triangle mesh", path=path)
    return Mesh(np.asarray(tm.vertices), np.asarray(tm.faces), source=str(path))


register("pmvs", "mesh and texture a PMVS2 folder (patch visibility, cost-based view selection)", add_arguments, run)

"""``photoreg register PROJECT``: orient all photos in the scan frame and write camera files."""

from __future__ import annotations

from pathlib import Path

from ..cli import register


def add_arguments(p):
    p.add_argument("project", type=Path, help="project folder with scan/, photos/ and optionally mesh/")
    p.add_argument("--seeds", type=int, help="photos to locate against the scan (default 3)")
    p.add_argument("--seed-start", choices=["auto", "station", "search"], help="first viewpoint of the seeds")
    p.add_argument("--from", dest="from_step", metavar="STEP",
                   help="rerun from this step (01_sfm, 02_seeds, 03_transfer, 04_control, 05_adjust, 06_direct, "
                        "07_export)")
    p.add_argument("--formats", help="comma-separated camera formats (default: all)")
    p.add_argument("--strict", action="store_true", help="exit with status 3 when any photo was skipped (default: "
                   "only when none was oriented)")
    p.add_argument("--direct", action="store_true",
                   help="refine each photo directly against the scan (MI + edges) as the last step")
    p.add_argument("--reference", type=Path, metavar="CAMERAS",
                   help="cameras to compare the result with, in the scan frame (a camera file or folder: our JSON or "
                        "a ground_truth.json, COLMAP, Metashape XML, Bundler, OpenMVS, ...): each photo's rotation, "
                        "centre, focal and k1 error is printed and goes into the report")


def run(args) -> int:
    import dataclasses

    from ..pipeline import Project
    from ..pipeline.register import ground_truth_lines, load_config, reference_cameras, register_project, run_time_text
    from ..progress import bar

    cfg = load_config(Project(args.project))
    changes = {}
    if args.seeds is not None:
        changes["seeds"] = args.seeds
    if args.seed_start:
        changes["seed_start"] = args.seed_start
    if getattr(args, "direct", False):
        changes["direct_refine"] = True
    if args.formats:
        changes["formats"] = [f.strip() for f in args.formats.split(",") if f.strip()]
    if changes:
        cfg = dataclasses.replace(cfg, **changes)
        cfg.__post_init__()
    ref = reference_cameras(args.reference, Project(args.project), say=print) if args.reference else None
    rep = register_project(args.project, config=cfg, force_from=args.from_step, echo=print, progress=bar("register"),
                           ground_truth=ref)
    print(f"registered {len(rep['registered'])} of {rep['photos']} photos {run_time_text(rep)}")
    if ref:
        print(f"against {args.reference}:")
        for line in ground_truth_lines(rep["ground_truth"], rep["skipped"])[1:]:
            print(line)
    for n, why in rep["skipped"].items():
        print(f"  skipped {n}: {why}")
    print(f"cameras: {Path(args.project) / 'cameras'}")
    for fmt, what in rep["steps"]["export"].get("formats", {}).items():
        if isinstance(what, str):  # a format that cannot hold these cameras or names
            print(f"  {fmt}: {what}")
    print(f"report:  {Path(args.project) / 'report' / 'report.html'}")
    if not rep["registered"] or (args.strict and rep["skipped"]):
        return 3
    return 0


register("register", "orient every photo of a project in the scan frame; write camera files and a report",
         add_arguments, run)

"""``photoreg locate IMAGE --scan SCAN``: orient one photo in the scan frame.

Initial viewpoint (one of): ``--init CAM`` (approximate camera: our JSON, a Strecha ``.camera``
file or a KITTI ``calib/*.txt``: camera ``P2`` in the Velodyne frame), ``--control-points CP.csv``
(≥ 6 rows ``u,v,X,Y,Z``), ``--station`` (the scanner station panorama) or ``--search``
(panoramas from candidate positions in and around the scan). Then the scan is rendered from the
estimate, matched to the photo and the camera re-estimated until it stops moving
(:func:`photoreg.resection.locate_photo`).

Writes into ``--out`` (default ``./locate``): ``camera.json`` (the camera: intrinsics, distortion,
world→camera pose, plus standard deviations of centre, angles and focal length),
``report.json`` (inliers, RMSE, residual histogram, per-round log, configuration),
``correspondences.csv`` (``u,v,X,Y,Z,residual_px,inlier``) and ``overlay.png`` (projected scan
points coloured by depth; correspondences with their residuals ×10, inliers green, outliers red).
Every file is written under a temporary name and renamed. Exit status 0 on success, 3 when the
photo could not be oriented (the message says what was found and what to try), 2 on bad input.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np

from ..cli import flag_errors, register
from ..errors import InputError
from ..jsonio import strict_json

log = logging.getLogger(__name__)


def add_arguments(p) -> None:
    p.add_argument("image", type=Path, help="the photo (JPEG, PNG, TIFF)")
    p.add_argument("--scan", type=Path, required=True, help="laser scan (E57, PTX, LAS/LAZ, PLY, PTS, "
                   "KITTI Velodyne .bin), or a folder of scan files (one per station, in one frame: merged)")
    p.add_argument("--mesh", type=Path, help="mesh of the scan (PLY/OBJ): visibility for the renders")
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--init", type=Path, help="approximate camera (JSON camera, a Strecha .camera file or "
                   "a KITTI calib .txt)")
    g.add_argument("--control-points", type=Path, help="CSV of ≥ 6 manual control points u,v,X,Y,Z")
    g.add_argument("--station", action="store_true", help="start from the scanner station panorama")
    g.add_argument("--search", action="store_true", help="search candidate viewpoints around the scan")
    p.add_argument("--intrinsics", type=Path, help="known intrinsics (camera JSON; its pose is ignored)")
    p.add_argument("--fix-intrinsics", action="store_true",
                   help="keep focal length and distortion as given (calibrated camera)")
    p.add_argument("--refine-pp", action="store_true", help="also estimate the principal point")
    p.add_argument("--threshold", type=float, default=3.0, help="inlier threshold in pixels (default 3)")
    p.add_argument("--rounds", type=int, default=8, help="render→match→resect rounds at most (default 8)")
    p.add_argument("--refine", choices=["features", "direct"], default="features",
                   help="features: render→match→resect only (default); direct: then refine by mutual information "
                        "and edge alignment (also used from --init when the features fail, as on sparse LiDAR)")
    p.add_argument("--out", type=Path, default=Path("locate"), help="output folder (default: ./locate)")


def _atomic(path: Path, data) -> None:
    from ..formats.cameras import atomic_write

    atomic_write(path, data)


def run(args) -> int:
    import cv2

    from ..formats import load_scan, read_image
    from ..formats.cameras import read_camera_file
    from ..progress import bar
    from ..resection import (
        LocateConfig,
        ResectionConfig,
        check_control_points,
        locate_photo,
        overlay_image,
        read_control_points,
    )

    with flag_errors({"threshold_px": "--threshold", "max_rounds": "--rounds"}):  # before the large reads
        rcfg = ResectionConfig(threshold_px=args.threshold, refine_focal=not args.fix_intrinsics,
                               refine_dist=() if args.fix_intrinsics else ("k1", "k2"), refine_pp=args.refine_pp)
        cfg = LocateConfig(resection=rcfg, max_rounds=args.rounds)
    photo = read_image(args.image, "photo", cv2.IMREAD_COLOR)
    scan = load_scan(args.scan)
    mesh = None
    if args.mesh is not None:
        from ..mesh import read_mesh

        mesh = read_mesh(args.mesh)
    size = (photo.shape[1], photo.shape[0])
    init = read_camera_file(args.init, image=args.image, image_size=size) if args.init else None
    intrinsics = read_camera_file(args.intrinsics, image=args.image, image_size=size) if args.intrinsics else None
    cps = None
    if args.control_points:
        uv, xyz, labels = read_control_points(args.control_points, labels=True)
        check_control_points(uv, labels, size, path=args.control_points, image_name=args.image.name)
        cps = (uv, xyz)
        cp_labels = labels
    from ..errors import RegistrationError

    try:
        res = locate_photo(photo, scan, init=init, intrinsics=intrinsics, mesh=mesh, control_points=cps,
                           station=args.station, search=args.search, config=cfg, progress=bar("locate"))
    except RegistrationError as e:
        if args.refine != "direct" or init is None:
            raise
        print(f"{args.image.name}: feature-based locating failed ({e}); refining --init directly")
        res = None
    if res is not None and res.report.get("locate", {}).get("features_failed"):
        print(f"{args.image.name}: pose from the control points only; features: "
              f"{res.report['locate']['features_failed']}")
        if init is None and intrinsics is None:
            print("  warning: no --intrinsics: the focal length comes from the control points alone and the lens "
                  "distortion is taken as zero (k1 = 0); give --intrinsics (e.g. the camera of a registered photo "
                  "of the same lens) for a precise pose")
    direct = None
    if args.refine == "direct":
        from ..refine import refine_direct

        start = res.camera if res is not None else init
        direct = refine_direct(photo, scan, start, mesh=mesh, progress=bar("direct"))
        if direct.converged or res is not None:
            print(f"{args.image.name}: {direct.summary()}")
        if not direct.converged:
            if res is None:
                raise RegistrationError(f"{args.image}: direct refinement did not converge ({direct.reason}); "
                                        "no camera was written: the refinement is not trusted (locate writes a "
                                        "camera only from a converged refinement; no option writes an untrusted "
                                        "one); try a closer --init or manual --control-points")
        elif res is None:
            return _write_direct_only(args, direct)
        elif res.n_inliers < 50:  # weak feature support: the direct optimum is the better estimate
            res.camera = direct.camera
            res.report["direct"] = direct.to_dict()
            res.method = "direct"  # the figures written are the direct optimum's
            res.std_center = np.asarray(direct.std_center, float)
            res.std_angles_deg = np.asarray(direct.std_angles_deg, float)
            res.std_focal_px = float(getattr(direct, "std_focal_px", np.nan))
        else:  # well-supported features are more precise (measured on the grotto): direct is a check only
            print(f"  kept the feature-based pose ({res.n_inliers} inliers); the direct optimum is "
                  f"{direct.rotation_change_deg:.3f}° / {direct.center_change * 1000:.1f} mm from it")
            res.report["direct_check"] = direct.to_dict()
    cam = res.camera.copy(name=args.image.name)
    manual = None
    if cps is not None:  # each manual point's residual under the pose written, flagged as register does
        from ..resection import manual_point_residuals

        e, ok, rejected = manual_point_residuals(cam, *cps, cp_labels, cfg.control_threshold_px)
        manual = {"file": str(args.control_points), "threshold_px": cfg.control_threshold_px,
                  "n_agree": int(ok.sum()), "rejected": rejected,
                  "points": [{"label": str(lab), "u": float(u), "v": float(v), "residual_px": float(r),
                              "agrees": bool(k)} for lab, (u, v), r, k in zip(cp_labels, cps[0], e, ok)]}
        fin = e[np.isfinite(e)]
        print(f"{args.image.name}: manual control points: {int(ok.sum())} of {len(ok)} within "
              f"{cfg.control_threshold_px:g} px of the pose (median {np.median(fin) if len(fin) else np.nan:.2f} px)")
        if rejected:
            print(f"  {len(rejected)} of {len(ok)} manual points disagree with the pose (more than "
                  f"{cfg.control_threshold_px:g} px): {', '.join(rejected)} ({args.control_points})")
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    cam_d = cam.to_dict()
    cam_d.update(center=cam.center.tolist(), std_center_m=res.std_center.tolist(),
                 std_angles_deg=res.std_angles_deg.tolist(), std_focal_px=res.std_focal_px)
    _atomic(out / "camera.json", json.dumps(strict_json(cam_d), indent=2) + "\n")
    rep = {"image": str(args.image), "scan": str(args.scan), "method": res.method, "planar": res.planar,
           "n_inliers": res.n_inliers, "n_correspondences": len(res.inliers), "rmse_px": res.rmse_px,
           "std_center_m": res.std_center.tolist(), "std_angles_deg": res.std_angles_deg.tolist(),
           "std_focal_px": res.std_focal_px, "report": res.report,
           **({"manual_control_points": manual} if manual is not None else {})}
    _atomic(out / "report.json", json.dumps(strict_json(rep), indent=2, default=_jsonable) + "\n")
    lines = ["u,v,X,Y,Z,residual_px,inlier"]
    for (u, v), (x, y, z), e, i in zip(res.points2d, res.points3d, res.residuals, res.inliers):
        lines.append(f"{u:.4f},{v:.4f},{x:.6f},{y:.6f},{z:.6f},{e:.4f},{int(i)}")
    _atomic(out / "correspondences.csv", "\n".join(lines) + "\n")
    ov = overlay_image(photo, cam, res.points2d, res.points3d, res.inliers, scan_xyz=scan.xyz)
    ok, buf = cv2.imencode(".png", ov)
    if not ok:  # pragma: no cover
        raise InputError("cannot encode the overlay PNG", path=out / "overlay.png")
    _atomic(out / "overlay.png", buf.tobytes())
    c = cam.center
    if "direct" in res.report:  # the direct optimum replaced the feature / control-point pose
        print(f"{args.image.name}: pose from the direct refinement: {direct.summary()}")
        sd = np.asarray(direct.std_center, float)
        print(f"  centre {c[0]:.4f} {c[1]:.4f} {c[2]:.4f} m (σ {np.linalg.norm(sd) * 1000:.1f} mm), "
              f"written to {out}/camera.json")
        return 0
    print(f"{args.image.name}: {res.summary()}")
    print(f"  centre {c[0]:.4f} {c[1]:.4f} {c[2]:.4f} m (σ {np.linalg.norm(res.std_center) * 1000:.1f} mm), "
          f"written to {out}/camera.json")
    return 0


def _write_direct_only(args, direct) -> int:
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    cam = direct.camera.copy(name=args.image.name)
    d = cam.to_dict()
    d.update(center=cam.center.tolist(), std_center_m=np.asarray(direct.std_center).tolist(),
             std_angles_deg=np.asarray(direct.std_angles_deg).tolist(), method="direct")
    _atomic(out / "camera.json", json.dumps(strict_json(d), indent=2) + "\n")
    doc = strict_json({"image": str(args.image), "direct": direct.to_dict()})
    _atomic(out / "report.json", json.dumps(doc, indent=2, default=_jsonable) + "\n")
    print(f"  written to {out}/camera.json")
    return 0


def _jsonable(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, (np.bool_,)):
        return bool(o)
    return str(o)


register("locate", "orient one photo in the scan frame (render → match → resect)", add_arguments, run)

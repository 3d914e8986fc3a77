"""Evaluation: direct (MI + edge) refinement vs feature-based resection on KITTI, from perturbed extrinsics.

Data: 3 KITTI object-benchmark frames (Geiger et al., CVPR 2012; via kuixu/kitti_object_vis,
CC BY-NC-SA 3.0) in ``../shared/data/lidar_camera/kitti``: an HDL-64 scan (``read_velodyne``) and
the left colour image with its calibrated camera (``read_calib``), which is the ground truth.

For each frame, ``--n`` starts are drawn by turning the true camera by ``--rot`` degrees about a
random axis and moving its centre by ``--trans`` metres in a random direction (fixed seeds:
``numpy.random.default_rng(seed + 1000·frame + i)``). From each start:

* **ours**: :func:`photoreg.refine.refine_direct` with the default :class:`DirectConfig`
  (overrides with ``--set key=value``);
* **baseline**: feature-based resection on the same start, :func:`photoreg.resection.locate_photo`
  (render from the start → SIFT/NCC matches photo↔render → P3P/RANSAC → refinement, iterated),
  intrinsics held fixed. A raised ``RegistrationError`` counts as a failure.

Reported per method: median rotation / centre error over all starts, over the starts a method
declares successful, the fraction declared successful ("converged"), the fraction within the
issue's target (rotation < 0.1°, centre < 3 cm) and the *false accepts* (declared successful
but rotation > 0.3° or centre > 10 cm). ``--overlays DIR`` writes before/after edge overlays.

Usage::

    .venv/bin/python tools/eval_kitti_direct.py            # 3 frames × 10 starts (≈ 3 min on 2 cores)
    .venv/bin/python tools/eval_kitti_direct.py --quick    # 1 frame × 2 starts, no baseline (< 1 min)

Last line: ``eval_kitti_direct: ours median <r>° <c> cm (converged a/n, within target b/n, false accepts c),
resection median <r>° <c> cm (ok d/n), time ours <x> s, resection <y> s, ratio <y/x>``.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

FRAMES = ("000000", "000001", "000002")


def _data_dir() -> Path:
    for cand in (ROOT.parent / "shared" / "data", ROOT / "shared" / "data", Path("/work/shared/data")):
        if (cand / "lidar_camera" / "kitti").is_dir():
            return cand / "lidar_camera" / "kitti"
    raise SystemExit("KITTI data not found (expected ../shared/data/lidar_camera/kitti)")


def _parse_set(items) -> dict:
    out = {}
    for it in items or []:
        k, _, v = it.partition("=")
        try:
            out[k] = eval(v, {"__builtins__": {}}, {})  # numbers, tuples, True/False, None
        except Exception:
            out[k] = v
    return out


def _stats(rows, key_ok) -> dict:
    rot = np.array([r["rot"] for r in rows])
    ctr = np.array([r["ctr"] for r in rows])
    ok = np.array([r[key_ok] for r in rows], bool)
    target = (rot < 0.1) & (ctr < 0.03)
    false_acc = ok & ((rot > 0.3) | (ctr > 0.10))
    return {"median_rot": float(np.median(rot)), "median_ctr": float(np.median(ctr)),
            "median_rot_ok": float(np.median(rot[ok])) if ok.any() else math.nan,
            "median_ctr_ok": float(np.median(ctr[ok])) if ok.any() else math.nan,
            "n": len(rows), "ok": int(ok.sum()), "target": int(target.sum()), "false_accepts": int(false_acc.sum()),
            "time": float(np.mean([r["time"] for r in rows]))}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="1 frame × 2 starts, no baseline")
    ap.add_argument("--frames", nargs="*", default=None)
    ap.add_argument("--n", type=int, default=10, help="starts per frame")
    ap.add_argument("--rot", type=float, default=2.0, help="start rotation error (degrees)")
    ap.add_argument("--trans", type=float, default=0.20, help="start centre error (metres)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-baseline", action="store_true")
    ap.add_argument("--set", action="append", help="DirectConfig override key=value (repeatable)")
    ap.add_argument("--overlays", type=Path, help="write before/after overlays (PNG) into this folder")
    args = ap.parse_args(argv)

    import cv2

    from photoreg.errors import PhotoregError
    from photoreg.formats.kitti import read_calib, read_velodyne
    from photoreg.refine import DirectConfig, PhotoPyramid, draw_overlay, perturb_camera, refine_direct
    from photoreg.resection import LocateConfig, ResectionConfig, locate_photo

    frames = args.frames or (FRAMES[:1] if args.quick else FRAMES)
    n = 2 if args.quick else args.n
    baseline = not (args.no_baseline or args.quick)
    cfg = DirectConfig(**_parse_set(args.set))
    d = _data_dir()
    ours, base = [], []
    for fi, fr in enumerate(frames):
        scan = read_velodyne(d / "velodyne" / f"{fr}.bin")
        cam = read_calib(d / "calib" / f"{fr}.txt")
        photo = cv2.imread(str(d / "image_2" / f"{fr}.png"))
        n_lev = cfg.levels or PhotoPyramid.n_levels_for(photo.shape[:2], cfg.coarse_size)
        pyr = PhotoPyramid.for_config(photo, n_lev, cfg)
        for i in range(n):
            start = perturb_camera(cam, args.rot, args.trans, np.random.default_rng(args.seed + 1000 * fi + i))
            t0 = time.perf_counter()
            res = refine_direct(pyr, scan, start, config=cfg)
            dt = time.perf_counter() - t0
            rot, ctr = res.camera.pose_error(cam)
            ours.append({"rot": rot, "ctr": ctr, "ok": res.converged, "time": dt})
            print(f"{fr} #{i}: ours {rot:.3f}° {ctr * 100:.1f} cm {'converged' if res.converged else 'FLAGGED'} "
                  f"({dt:.1f} s; peak {res.peak_z:.1f}σ, MI {res.terms.get('mi', math.nan):.3f}"
                  f"{'' if res.converged else '; ' + res.reason})", flush=True)
            if args.overlays:
                args.overlays.mkdir(parents=True, exist_ok=True)
                cv2.imwrite(str(args.overlays / f"kitti_{fr}_{i}_before.png"), draw_overlay(photo, scan, start))
                cv2.imwrite(str(args.overlays / f"kitti_{fr}_{i}_after.png"), draw_overlay(photo, scan, res.camera))
                cv2.imwrite(str(args.overlays / f"kitti_{fr}_truth.png"), draw_overlay(photo, scan, cam))
            if baseline:
                t0 = time.perf_counter()
                try:
                    loc = locate_photo(photo, scan, init=start, config=LocateConfig(
                        resection=ResectionConfig(threshold_px=3.0, refine_focal=False, refine_dist=())))
                    brot, bctr = loc.camera.pose_error(cam)
                    bok = True
                    note = f"{loc.n_inliers} inliers"
                except PhotoregError as e:
                    brot, bctr, bok, note = args.rot, args.trans, False, str(e).split(";")[0][:80]
                bdt = time.perf_counter() - t0
                base.append({"rot": brot, "ctr": bctr, "ok": bok, "time": bdt})
                print(f"{fr} #{i}: resection {brot:.3f}° {bctr * 100:.1f} cm {'ok' if bok else 'FAILED'} "
                      f"({bdt:.1f} s; {note})", flush=True)
    s = _stats(ours, "ok")
    print(f"ours: median {s['median_rot']:.3f}° / {s['median_ctr'] * 100:.1f} cm over all {s['n']} starts; "
          f"over the converged {s['median_rot_ok']:.3f}° / {s['median_ctr_ok'] * 100:.1f} cm; converged "
          f"{s['ok']}/{s['n']}, within target {s['target']}/{s['n']}, false accepts {s['false_accepts']}")
    line = (f"eval_kitti_direct: ours median {s['median_rot']:.3f}° {s['median_ctr'] * 100:.1f} cm "
            f"(converged {s['ok']}/{s['n']}, within target {s['target']}/{s['n']}, false accepts "
            f"{s['false_accepts']})")
    if base:
        b = _stats(base, "ok")
        print(f"resection: median {b['median_rot']:.3f}° / {b['median_ctr'] * 100:.1f} cm; ok {b['ok']}/{b['n']}, "
              f"within target {b['target']}/{b['n']}, false accepts {b['false_accepts']}")
        line += (f", resection median {b['median_rot']:.3f}° {b['median_ctr'] * 100:.1f} cm (ok {b['ok']}/{b['n']}), "
                 f"time ours {s['time']:.2f} s, resection {b['time']:.2f} s, ratio {b['time'] / s['time']:.2f}")
    else:
        line += f", time ours {s['time']:.2f} s"
    print(line)
    return 0


if __name__ == "__main__":
    sys.exit(main())

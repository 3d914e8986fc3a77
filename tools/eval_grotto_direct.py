"""Evaluation: direct (MI + edge) refinement on the synthetic grotto with a scan intensity unlike the photo.

Scene: :func:`photoreg.synthetic.make_grotto` with ``intensity_mode="nonmonotone"`` (the scan's
intensity is a non-monotone function of the painted albedo, and the photos are lit by a lamp the
scan does not see), at ``--scale`` (1.0: the scene's own 1600 × 1200 photos and 0.2° scan; 0.5:
800 × 600 and 0.4°, as in the tests). For every photo one start is drawn by turning the true camera
by ``--rot`` degrees about a random axis and moving its centre by ``--trans`` metres
(``numpy.random.default_rng(100 + photo)``), and :func:`photoreg.refine.refine_direct` runs with the
default :class:`~photoreg.refine.DirectConfig` (overrides with ``--set key=value``).

Reported per photo: rotation / centre error against the truth, the verdict (converged or flagged)
and the time; then the median over the photos and how many are within the issue's target
(rotation < 0.05°, centre < 5 mm).

    .venv/bin/python tools/eval_grotto_direct.py                    # scene 0, 12 photos (≈ 4 min on 2 cores)
    .venv/bin/python tools/eval_grotto_direct.py --scene 1 --scale 0.5

Last line: ``eval_grotto_direct: median <r>° <c> mm, within target <a>/<n>, converged <b>/<n>,
false accepts <f>, <t> s per photo`` (false accept: declared converged but rotation > 0.3° or centre > 3 cm).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scene", type=int, default=0, help="make_grotto seed")
    ap.add_argument("--scale", type=float, default=1.0, help="photo size and scan density (1.0: 1600×1200, 0.2°)")
    ap.add_argument("--photos", type=int, default=12)
    ap.add_argument("--rot", type=float, default=3.0, help="start rotation error (degrees)")
    ap.add_argument("--trans", type=float, default=0.10, help="start centre error (metres)")
    ap.add_argument("--set", action="append", help="DirectConfig override key=value (repeatable)")
    args = ap.parse_args(argv)

    from photoreg.refine import DirectConfig, perturb_camera, refine_direct
    from photoreg.synthetic import make_grotto

    sys.path.insert(0, str(ROOT / "tools"))
    from eval_kitti_direct import _parse_set

    cfg = DirectConfig(**_parse_set(args.set))
    t0 = time.perf_counter()
    sc = make_grotto(args.scene, n_photos=args.photos, scale=args.scale, intensity_mode="nonmonotone")
    h, w = sc.photos[0].shape[:2]
    print(f"scene {args.scene}: {len(sc.scan)} scan points, {len(sc.photos)} photos {w}×{h}, "
          f"{time.perf_counter() - t0:.1f} s", flush=True)
    rows = []
    for i, cam in enumerate(sc.cameras):
        start = perturb_camera(cam, args.rot, args.trans, np.random.default_rng(100 + i))
        res = refine_direct(sc.photos[i], sc.scan, start, config=cfg)
        rot, ctr = res.camera.pose_error(cam)
        rows.append((rot, ctr, res.converged, res.time_s))
        print(f"photo {i}: {rot:.4f}° {ctr * 1000:.2f} mm {'converged' if res.converged else 'FLAGGED'} "
              f"({res.time_s:.1f} s{'' if res.converged else '; ' + res.reason})", flush=True)
    a = np.array(rows, dtype=float)
    rot, ctr, ok = a[:, 0], a[:, 1], a[:, 2].astype(bool)
    within = int(((rot < 0.05) & (ctr < 0.005)).sum())
    false_acc = int((ok & ((rot > 0.3) | (ctr > 0.03))).sum())
    n = len(a)
    print(f"eval_grotto_direct: median {np.median(rot):.4f}° {np.median(ctr) * 1000:.2f} mm, within target "
          f"{within}/{n}, converged {int(ok.sum())}/{n}, false accepts {false_acc}, {a[:, 3].mean():.1f} s per photo")
    return 0


if __name__ == "__main__":
    sys.exit(main())

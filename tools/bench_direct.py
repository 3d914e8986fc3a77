"""Benchmark: time per direct (MI + edge) refinement at 1 MP and 6 MP, vs a render-per-iteration objective.

Scene: the synthetic grotto (``make_grotto(0, intensity_mode="nonmonotone")``, 0.4° scan, ≈ 270 k
points), photo 0 rendered at 1155×866 (1.0 MP) and 2828×2121 (6.0 MP) with the same camera
(scaled intrinsics). The start is the true camera turned by 3° and moved by 10 cm (fixed seed).

* **ours**: :func:`photoreg.refine.refine_direct`, default :class:`DirectConfig` — the point-based
  objective (visible points projected and the photo sampled at their projections; visibility
  re-rendered once per round, at most ``render_max_pixels``).
* **baseline**: the same optimization done the classic way, with a full intensity render of the
  scan at the photo's size for every objective evaluation (``render_pinhole`` + MI over the
  covered pixels). It is not run to the end: one evaluation is timed (median of 3) and multiplied
  by the number of evaluations ours needed, which is what that approach would cost with the same
  optimizer path.

Usage::

    .venv/bin/python tools/bench_direct.py            # 1 MP and 6 MP
    .venv/bin/python tools/bench_direct.py --quick    # 1 MP only (< 1 min)

Last line: ``bench_direct: ours <x> s, render-per-iteration <y> s, ratio <y/x>`` (the largest size
run) with the accuracy figures.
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

SIZES = {"1MP": 1155, "6MP": 2828}


def _render_mi_eval(scan, camera, gray) -> float:
    """One render-per-iteration objective evaluation: full render + MI over the covered pixels."""
    from photoreg.render import render_pinhole

    r = render_pinhole(scan, camera, normalize="rank")
    m = r.mask
    a = np.minimum((r.image[m] * 24).astype(np.int64), 23)
    b = np.minimum((gray[m] * 24).astype(np.int64), 23)
    h = np.bincount(a * 24 + b, minlength=576).reshape(24, 24).astype(np.float64)
    p = h / max(h.sum(), 1.0)
    pa, pb = p.sum(1), p.sum(0)
    nz = p > 0
    return float((p[nz] * np.log(p[nz] / (pa[:, None] * pb[None, :])[nz])).sum())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="1 MP only")
    ap.add_argument("--overlays", type=Path, help="write before/after overlays (PNG) into this folder")
    args = ap.parse_args(argv)

    import cv2

    from photoreg.match import to_gray
    from photoreg.refine import draw_overlay, perturb_camera, refine_direct
    from photoreg.synthetic import make_grotto

    t0 = time.perf_counter()
    base_w = SIZES["1MP"]
    sc = make_grotto(0, n_photos=1, photo_size=(base_w, round(base_w * 0.75)), scan_step_deg=0.4,
                     intensity_mode="nonmonotone")
    print(f"scene: {len(sc.scan)} scan points, {time.perf_counter() - t0:.1f} s", flush=True)
    sizes = ["1MP"] if args.quick else ["1MP", "6MP"]
    last = None
    for name in sizes:
        w = SIZES[name]
        cam = sc.cameras[0] if w == base_w else sc.cameras[0].scaled(w / base_w)
        photo = sc.photos[0] if w == base_w else sc.render_photo(cam)
        start = perturb_camera(cam, 3.0, 0.10, np.random.default_rng(7))
        t0 = time.perf_counter()
        res = refine_direct(photo, sc.scan, start)
        t_ours = time.perf_counter() - t0
        rot, ctr = res.camera.pose_error(cam)
        gray = to_gray(photo, dtype=np.float32)
        ts = []
        for _ in range(3):
            t1 = time.perf_counter()
            _render_mi_eval(sc.scan, start, gray)
            ts.append(time.perf_counter() - t1)
        t_eval = float(np.median(ts))
        t_base = t_eval * res.evaluations
        print(f"{name} ({cam.width}×{cam.height}): ours {t_ours:.2f} s ({res.evaluations} evaluations, "
              f"{'converged' if res.converged else 'NOT converged: ' + res.reason}; peak {res.peak_z:.1f}σ, "
              f"sharpness {res.sharpness:.2f}, finest level {res.trust.get('level')}), error {rot:.4f}° / "
              f"{ctr * 1000:.1f} mm; render-per-iteration {t_eval:.3f} s per evaluation → {t_base:.1f} s",
              flush=True)
        if args.overlays:
            args.overlays.mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(args.overlays / f"grotto_{name}_before.png"), draw_overlay(photo, sc.scan, start))
            cv2.imwrite(str(args.overlays / f"grotto_{name}_after.png"), draw_overlay(photo, sc.scan, res.camera))
        last = (name, t_ours, t_base, rot, ctr)
    name, t_ours, t_base, rot, ctr = last
    ratio = t_base / t_ours if t_ours > 0 else math.nan
    print(f"bench_direct: ours {t_ours:.2f} s, render-per-iteration {t_base:.1f} s, ratio {ratio:.1f} "
          f"({name}; error {rot:.4f}° / {ctr * 1000:.1f} mm)")
    return 0


if __name__ == "__main__":
    sys.exit(main())

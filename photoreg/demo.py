"""``photoreg demo [DIR]``: make the synthetic grotto, register its photos, report the error.

The scene (scan, mesh, photos, ground truth) is deterministic from the seed; the registration
sees only the scan, the mesh and the photos. Its cameras are then compared with the ground truth.
"""

from __future__ import annotations

import json
import time
from pathlib import Path


def run_demo(folder, *, seed: int = 0, n_photos: int = 12, quick: bool = False, echo=print) -> int:
    from .camera import Camera
    from .pipeline import write_json_atomic
    from .pipeline.register import ground_truth_lines, register_project
    from .progress import bar
    from .synthetic import make_grotto

    folder = Path(folder)
    t0 = time.perf_counter()
    gt_path = folder / "ground_truth.json"
    if gt_path.is_file():
        made = json.loads(gt_path.read_text())
        meta = made.get("meta", {})
        asked = {"seed": seed, "photos": n_photos}
        has = {"seed": made.get("seed"), "photos": meta.get("n_photos")}
        differ = [f"{k} {has[k]} (asked {asked[k]})" for k in asked if has[k] is not None and has[k] != asked[k]]
        echo(f"using the grotto already in {folder}" + (f", made with {', '.join(differ)}" if differ else "")
             + " (delete the folder to make it again)")
    else:
        echo(f"making the synthetic grotto (seed {seed}, {n_photos} photos) in {folder}")
        scene = make_grotto(seed, n_photos=n_photos, scale=0.5 if quick else 1.0)
        written = scene.save(folder)
        for k, v in written.items():
            echo(f"  wrote {k}: " + (f"{len(v)} files in {Path(v[0]).parent}" if isinstance(v, list) and v else str(v)))
    gt = json.loads(gt_path.read_text())
    gt_cams = {Path(c.get("image", c["name"])).name: Camera.from_dict(c) for c in gt["cameras"]}
    echo(f"scene ready in {time.perf_counter() - t0:.1f} s; registering the photos (no poses given)")
    rep = register_project(folder, echo=echo, progress=bar("register"), ground_truth=gt_cams)
    ev = rep["ground_truth"]
    write_json_atomic(folder / "report" / "ground_truth_errors.json", ev)
    echo("")
    for line in ground_truth_lines(ev, rep["skipped"]):
        echo(line)
    echo(f"camera files: {folder / 'cameras'}")
    echo(f"report: {folder / 'report' / 'report.html'}")
    echo(f"demo finished in {time.perf_counter() - t0:.1f} s")
    return 0 if ev["registered"] else 3

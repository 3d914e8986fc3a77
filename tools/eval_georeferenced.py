"""Check: the main job on a georeferenced copy of the demo grotto (UTM-like coordinates).

Makes a copy of a demo project (``photoreg demo DIR`` output: ``scan/``, ``mesh/``, ``photos/``,
``ground_truth.json``) with every coordinate moved by ``--offset`` (default 4.5e5, 5.3e6, 300 m: a UTM
easting / northing), runs ``register`` on it and prints the errors of each exported camera format
against the moved ground truth.

    .venv/bin/python tools/eval_georeferenced.py demo /tmp/demo_utm

Last line: ``eval_georeferenced: <n>/<total> registered, median rotation <r>° centre <c> mm``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from photoreg.camera import Camera  # noqa: E402
from photoreg.formats import load_scan  # noqa: E402
from photoreg.formats.cameras import read_cameras  # noqa: E402
from photoreg.mesh import read_mesh, write_mesh  # noqa: E402
from photoreg.pipeline.register import evaluate_against_ground_truth, register_project  # noqa: E402
from photoreg.synthetic import write_scan_file  # noqa: E402


def georeference(src: Path, dst: Path, offset: np.ndarray) -> None:
    if dst.exists():
        shutil.rmtree(dst)
    (dst / "scan").mkdir(parents=True)
    (dst / "mesh").mkdir()
    shutil.copytree(src / "photos", dst / "photos")
    scan = load_scan(next((src / "scan").iterdir()))
    st = None
    if scan.station is not None:
        st = scan.station.copy()
        st[:3, 3] += offset
    write_scan_file(dst / "scan" / "scan.e57", dataclasses.replace(scan, xyz=scan.xyz + offset, station=st))
    meshes = sorted((src / "mesh").iterdir()) if (src / "mesh").is_dir() else []
    if meshes:
        m = read_mesh(meshes[0])
        m.vertices = m.vertices + offset
        write_mesh(dst / "mesh" / "mesh.ply", m)
    gt = json.loads((src / "ground_truth.json").read_text())
    for c in gt["cameras"]:
        c["t"] = (np.asarray(c["t"]) - np.asarray(c["R"]) @ offset).tolist()  # the same camera, moved
    (dst / "ground_truth.json").write_text(json.dumps(gt))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("demo", type=Path, help="a demo project (photoreg demo DIR)")
    ap.add_argument("out", type=Path, help="where the georeferenced copy goes (replaced)")
    ap.add_argument("--offset", type=float, nargs=3, default=(4.5e5, 5.3e6, 300.0))
    args = ap.parse_args(argv)
    georeference(args.demo, args.out, np.asarray(args.offset, dtype=np.float64))
    register_project(args.out, echo=print)
    gt = json.loads((args.out / "ground_truth.json").read_text())
    g = {Path(c.get("image", c["name"])).name: Camera.from_dict(c) for c in gt["cameras"]}
    ev = None
    for fmt in sorted(p.name for p in (args.out / "cameras").iterdir()):
        cams = {Path(c.name).name: c for c in read_cameras(args.out / "cameras" / fmt)}
        ev = evaluate_against_ground_truth(cams, g)
        m = ev["median"] or {"rotation_deg": float("nan"), "centre_m": float("nan")}
        print(f"{fmt:11s} {ev['registered']}/{ev['total']}: median rotation {m['rotation_deg']:.4f}°, centre "
              f"{m['centre_m'] * 1000:.2f} mm")
    m = ev["median"] or {"rotation_deg": float("nan"), "centre_m": float("nan")}
    print(f"eval_georeferenced: {ev['registered']}/{ev['total']} registered, median rotation {m['rotation_deg']:.4f}° "
          f"centre {m['centre_m'] * 1000:.2f} mm")
    return 0 if ev["registered"] else 3


if __name__ == "__main__":
    raise SystemExit(main())

"""Benchmark: pinhole render of a large structured scan vs Open3D's ``project_to_depth_image``.

Scene: a terrestrial scan (row/column grid, a 100° × 80° window, 10 M rays) of a 10 × 8 × 4 m
room with a pillar, georeferenced at (4.5e5, 5.3e6, 300); a 3072 × 2048 camera (95° field of
view) 1 m ahead of the scanner (closer to the walls, so footprints are splatted).
Ours: :func:`photoreg.render.render_pinhole` producing the image, depth, index map and validity
mask with splats, occlusion test and hole filling. Baseline: Open3D's tensor
``PointCloud.project_to_depth_image`` (depth only, one pixel per point) on the same points given
to it in a local float32 frame (its best case). The one-off preparation of the scan (local
float32 copy, spacing and footprint basis, cached per scan) is timed separately.

    .venv/bin/python tools/bench_render.py            # 10 M points, 3072 × 2048
    .venv/bin/python tools/bench_render.py --quick    # 1 M points, 972 × 648 (same points per pixel)

Both are timed in wall-clock and in process CPU time (best of ``--repeat`` interleaved runs each).
Our kernels run on ``--threads`` threads (default: all cores); Open3D uses its own thread pool.
Measured on a 2-core machine, Open3D's projection is much slower on two threads than on one
(0.56–0.71 s wall, 1.2–1.4 s CPU, against 0.17 s on one core: its parallel z-buffer contends), and
on a loaded machine it runs as if on one core. For the per-core comparison run the whole benchmark
on one core: ``taskset -c 0 .venv/bin/python tools/bench_render.py --threads 1``.

Last lines: ``render (cpu): ours <x> s, open3d <y> s, ratio <y/x>`` and
``render: ours <x> s, open3d <y> s, ratio <y/x>`` (wall).
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from photoreg.camera import Camera  # noqa: E402
from photoreg.scan import Scan  # noqa: E402

OFFSET = np.array([4.5e5, 5.3e6, 300.0])


def room_scan(n_points: int, seed: int = 0) -> Scan:
    """A structured scan (azimuth 100°, elevation ±40°) of a box room with a pillar, ``n_points`` rays."""
    rng = np.random.default_rng(seed)
    az_range, el_range = 100.0, 80.0
    rows = int(round(math.sqrt(n_points * el_range / az_range)))
    cols = int(round(n_points / rows))
    S = np.array([3.1, 2.3, 1.6])
    el = np.radians(np.linspace(el_range / 2, -el_range / 2, rows))
    az = np.radians(np.linspace(az_range / 2, -az_range / 2, cols)) - math.radians(15.0)
    lo, hi = np.array([0.0, 0.0, 0.0]), np.array([10.0, 8.0, 4.0])
    plo, phi = np.array([5.0, 3.5, 0.0]), np.array([5.6, 4.1, 4.0])  # pillar
    xyz = np.empty((rows * cols, 3))
    ce = np.cos(el)
    for r0 in range(0, rows, 256):
        e = slice(r0, min(rows, r0 + 256))
        d = np.stack([ce[e, None] * np.cos(az)[None, :], ce[e, None] * np.sin(az)[None, :],
                      np.broadcast_to(np.sin(el)[e, None], (e.stop - e.start, cols))], axis=2).reshape(-1, 3)
        d = np.where(np.abs(d) < 1e-12, 1e-12, d)
        with np.errstate(divide="ignore", invalid="ignore"):
            t_out = np.min(np.where(d > 0, (hi - S) / d, (lo - S) / d), axis=1)
            t1 = (plo - S) / d
            t2 = (phi - S) / d
            t_in = np.max(np.minimum(t1, t2), axis=1)
            t_ex = np.min(np.maximum(t1, t2), axis=1)
        hit_p = (t_in <= t_ex) & (t_in > 0)
        t = np.where(hit_p, np.minimum(t_in, t_out), t_out)
        xyz[r0 * cols:e.stop * cols] = S + t[:, None] * d
    xyz += rng.normal(0, 0.001, xyz.shape)
    x, y, z = xyz.T
    inten = (0.35 + 0.12 * np.sin(7 * x) * np.cos(5 * y) + 0.08 * np.sin(23 * z + 3 * x)
             + 0.3 * ((np.floor(2 * x) + np.floor(2 * y) + np.floor(2 * z)) % 2) + rng.normal(0, 0.01, len(x)))
    rr, cc = np.divmod(np.arange(rows * cols), cols)
    st = np.eye(4)
    st[:3, 3] = S + OFFSET
    return Scan(xyz + OFFSET, np.clip(inten, 0, 1).astype(np.float32), grid=np.stack([rr, cc], 1),
                grid_shape=(rows, cols), station=st, name="room", intensity_range=(0.0, 1.0))


def bench_camera(width=3072, height=2048) -> Camera:
    S = np.array([3.1, 2.3, 1.6])
    d = np.array([math.cos(math.radians(-15.0)), math.sin(math.radians(-15.0)), 0.0])
    eye = S + 1.0 * d + np.array([0.0, 0.3, -0.1]) + OFFSET  # 1 m ahead of the scanner
    return Camera.look_at(eye, eye + d, width=width, height=height, fov_deg=95.0, name="bench")


class Open3DBaseline:
    """Open3D's tensor ``project_to_depth_image`` on the same points in a local float32 frame."""

    def __init__(self, scan: Scan, cam: Camera, offset: np.ndarray):
        import open3d as o3d

        self.o3d = o3d
        self.pcd = o3d.t.geometry.PointCloud(o3d.core.Tensor((scan.xyz - offset).astype(np.float32)))
        ext = np.eye(4)
        ext[:3, :3] = cam.R
        ext[:3, 3] = cam.t + cam.R @ offset
        self.K = o3d.core.Tensor(cam.K)
        self.E = o3d.core.Tensor(ext)
        self.size = (cam.width, cam.height)

    def __call__(self) -> np.ndarray:
        img = self.pcd.project_to_depth_image(self.size[0], self.size[1], self.K, self.E, depth_scale=1.0,
                                              depth_max=100.0)
        return np.asarray(img.as_tensor().numpy())[:, :, 0]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="1 M points instead of 10 M")
    ap.add_argument("--points", type=int, default=None)
    ap.add_argument("--size", default=None, help="image WxH (default 3072x2048; --quick: 972x648)")
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--png", type=Path, default=None, help="write the render here (PNG)")
    ap.add_argument("--threads", type=int, default=None, help="threads for our compiled kernels (default: all)")
    args = ap.parse_args(argv)
    if args.threads:
        import numba

        numba.set_num_threads(args.threads)
    n = args.points or (1_000_000 if args.quick else 10_000_000)
    from photoreg.render import prepare_scan, render_pinhole

    t0 = time.perf_counter()
    scan = room_scan(n)
    w, h = (int(x) for x in (args.size or ("972x648" if args.quick and not args.points else "3072x2048")).split("x"))
    cam = bench_camera(w, h)
    print(f"scene: {len(scan):,} points ({scan.grid_shape[0]}×{scan.grid_shape[1]} grid), "
          f"{cam.width}×{cam.height} image, {time.perf_counter() - t0:.1f} s to make", flush=True)
    t0 = time.perf_counter()
    rs = prepare_scan(scan)
    _ = rs.basis
    t_prep = time.perf_counter() - t0
    print(f"prepare (once per scan: local float32, spacing, footprint basis): {t_prep:.2f} s", flush=True)
    base_fn = Open3DBaseline(scan, cam, rs.offset)
    render_pinhole(scan, cam)  # compiled kernels load from their cache (or compile) once
    ours = base = ours_cpu = base_cpu = math.inf
    rend = depth = None
    for _ in range(args.repeat):  # interleaved, best of each: the machine's load hits both alike
        t0, c0 = time.perf_counter(), time.process_time()
        r = render_pinhole(scan, cam)
        dt, dc = time.perf_counter() - t0, time.process_time() - c0
        ours_cpu = min(ours_cpu, dc)
        if dt < ours:
            ours, rend = dt, r
        t0, c0 = time.perf_counter(), time.process_time()
        d = base_fn()
        dt, dc = time.perf_counter() - t0, time.process_time() - c0
        base_cpu = min(base_cpu, dc)
        if dt < base:
            base, depth = dt, d
    st = rend.stats
    print(f"ours: {ours:.3f} s; {st['in_view']:,} points in view, {st['samples']:,} samples, coverage "
          f"{st['coverage']:.3f}, filled {st.get('filled_pixels', 0):,}, occluded {st.get('occluded_pixels', 0):,}; "
          f"project+footprint {st['t_project']:.3f} z-buffer {st['t_zbuffer']:.3f} "
          f"visibility {st['t_visibility']:.3f} image {st['t_image']:.3f}", flush=True)
    cov_o3d = float((depth > 0).mean())
    both = (depth > 0) & rend.mask
    agree = float(np.mean(np.abs(rend.depth[both] - depth[both]) <= 0.01 * depth[both])) if both.any() else 0.0
    print(f"open3d: {base:.3f} s; coverage {cov_o3d:.3f} (no splats); depth agreement where both valid "
          f"(1 %): {agree:.4f}", flush=True)
    if args.png is not None:
        import cv2

        args.png.parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(args.png), rend.image_u8)
    import numba

    print(f"threads: ours {numba.get_num_threads()}; load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    print(f"render (cpu): ours {ours_cpu:.3f} s, open3d {base_cpu:.3f} s, ratio {base_cpu / ours_cpu:.2f}")
    print(f"render: ours {ours:.3f} s, open3d {base:.3f} s, ratio {base / ours:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

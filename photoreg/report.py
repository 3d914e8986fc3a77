"""Quality report of a registration: ``report/report.json``, ``report/report.html``, overlays.

For every registered photo: control points, RMSE, centre / angle standard deviations, an overlay
thumbnail (scan points projected into the photo, coloured by reprojection error) and the
residual histogram. Photos that were skipped are listed with the reason.
"""

from __future__ import annotations

import html
import logging
import os
from pathlib import Path

import numpy as np

from .errors import InputError
from .formats import read_image
from .pipeline import Project, write_json_atomic

log = logging.getLogger(__name__)


def residual_histogram_png(errors: np.ndarray, path: Path, *, width: int = 360, height: int = 160,
                           max_px: float = 3.0) -> None:
    """A small histogram of reprojection errors (pixels) drawn with OpenCV."""
    import cv2

    img = np.full((height, width, 3), 255, np.uint8)
    e = np.asarray(errors, float)
    e = e[np.isfinite(e)]
    bins = 30
    h, _ = np.histogram(np.clip(e, 0, max_px), bins=bins, range=(0, max_px))
    top = max(int(h.max()), 1)
    bw = (width - 40) / bins
    for i, c in enumerate(h):
        x0 = int(30 + i * bw)
        y1 = height - 20
        y0 = int(y1 - (height - 40) * c / top)
        cv2.rectangle(img, (x0, y0), (int(x0 + bw) - 1, y1), (180, 110, 40), -1)
    cv2.line(img, (30, height - 20), (width - 10, height - 20), (0, 0, 0), 1)
    for v in range(int(max_px) + 1):
        x = int(30 + v / max_px * (width - 40))
        cv2.putText(img, f"{v}", (x - 4, height - 5), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)
    cv2.putText(img, f"n={len(e)} rmse={np.sqrt(np.mean(e ** 2)) if len(e) else float('nan'):.2f}px",
                (40, 15), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1)
    _imwrite(path, img)


def overlay_png(photo, camera, pts3d, errors, path: Path, *, max_width: int = 640, rejected=None) -> None:
    """Photo thumbnail with the control points projected: green < 1 px, yellow < 2 px, red beyond (a legend strip
    below names the colours and counts them); ``rejected``
    ``(uv, xyz)`` manual points left out are drawn as magenta crosses at the click, joined to where the final
    camera puts their scan point."""
    import cv2

    img = photo if photo.ndim == 3 else cv2.cvtColor(photo, cv2.COLOR_GRAY2BGR)
    s = min(1.0, max_width / img.shape[1])
    thumb = cv2.resize(img, (round(img.shape[1] * s), round(img.shape[0] * s)), interpolation=cv2.INTER_AREA)
    uv = camera.project(pts3d)
    colours = ((0, 200, 0), (0, 220, 255), (0, 0, 255))
    counts = [0, 0, 0]
    for (u, v), e in zip(uv, errors):
        if not np.isfinite(u):
            continue
        k = 0 if e < 1 else (1 if e < 2 else 2)
        counts[k] += 1
        cv2.circle(thumb, (int(round((u + 0.5) * s - 0.5)), int(round((v + 0.5) * s - 0.5))), 2, colours[k], -1)
    if rejected is not None and len(rejected[0]):

        def px(p):
            return int(round((p[0] + 0.5) * s - 0.5)), int(round((p[1] + 0.5) * s - 0.5))

        for a, b in zip(np.asarray(rejected[0], float), camera.project(rejected[1])):
            cv2.drawMarker(thumb, px(a), (255, 0, 255), cv2.MARKER_TILTED_CROSS, 10, 2)
            if np.isfinite(b).all():
                cv2.line(thumb, px(a), px(b), (255, 0, 255), 1, cv2.LINE_AA)
    _imwrite(path, _with_legend(thumb, counts, len(rejected[0]) if rejected is not None else 0))


def _with_legend(thumb, counts, n_rejected: int = 0):
    """``thumb`` with a strip below it naming the point colours (reprojection error) and their counts."""
    import cv2

    items = [((0, 200, 0), f"< 1 px: {counts[0]}"), ((0, 220, 255), f"1-2 px: {counts[1]}"),
             ((0, 0, 255), f"> 2 px: {counts[2]}")]
    h = 20
    strip = np.full((h, thumb.shape[1], 3), 40, np.uint8)
    x = 6
    font, scale = cv2.FONT_HERSHEY_SIMPLEX, 0.4
    for col, text in items:
        cv2.circle(strip, (x + 3, h // 2), 4, col, -1)
        cv2.putText(strip, text, (x + 11, h // 2 + 4), font, scale, (230, 230, 230), 1, cv2.LINE_AA)
        x += 22 + cv2.getTextSize(text, font, scale, 1)[0][0]
    if n_rejected:
        cv2.drawMarker(strip, (x + 3, h // 2), (255, 0, 255), cv2.MARKER_TILTED_CROSS, 8, 2)
        cv2.putText(strip, f"manual, left out: {n_rejected}", (x + 11, h // 2 + 4), font, scale, (230, 230, 230), 1,
                    cv2.LINE_AA)
    return np.vstack([thumb, strip])


def _imwrite(path: Path, img) -> None:
    import cv2

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp{os.getpid()}{path.suffix}")
    cv2.imwrite(str(tmp), img)
    os.replace(tmp, path)


def write_report(project: Project, report: dict, *, photos_dir: Path, scan_loader=None, control=None,
                 rejected=None) -> Path:
    """Write report.json, overlays and report.html into ``project.report_dir``; returns the HTML path.
    ``rejected``: {photo: (uv, xyz)} manual control points the run left out (drawn on the overlays)."""
    import cv2

    from .camera import Camera
    from .pipeline.register import run_time_text
    from .resection import reprojection_errors

    rd = project.report_dir
    rd.mkdir(parents=True, exist_ok=True)
    rows = []
    stems = [Path(n).stem for n in report.get("cameras", {})]
    for name in sorted(report.get("cameras", {})):
        # a photo's files are named by its stem, by its whole name where another photo shares the stem (IMG_1.jpg
        # and IMG_1.png drew onto the same overlays/IMG_1.png, both rows showing the last)
        key = Path(name).stem if stems.count(Path(name).stem) == 1 else Path(name).name
        cam = Camera.from_dict(report["cameras"][name])
        d = report["per_image"].get(name, {})
        ov = hist = None
        if control and name in control:
            uv, X = control[name]
            e = reprojection_errors(cam, uv, X)
            photo = None
            try:  # the stored pixels, which the cameras refer to (no EXIF Orientation applied)
                photo = read_image(photos_dir / name, "photo", cv2.IMREAD_COLOR)
            except InputError as err:  # the overlay is an illustration: the report goes on without it
                log.warning("%s; the report has no overlay for it", err)
            if photo is not None and len(X):
                sel = np.linspace(0, len(X) - 1, min(len(X), 1500)).astype(int)
                ov = f"overlays/{key}.png"
                overlay_png(photo, cam, X[sel], e[sel], rd / ov, rejected=(rejected or {}).get(name))
            hist = f"residuals/{key}.png"
            residual_histogram_png(e, rd / hist)
        rows.append((name, cam, d, ov, hist))
    write_json_atomic(rd / "report.json", report)
    h = ["<!doctype html><meta charset='utf-8'><title>photoreg report</title>",
         "<style>body{font-family:sans-serif;margin:2em}table{border-collapse:collapse}"
         "td,th{border:1px solid #ccc;padding:4px 8px;font-size:13px}img{max-width:320px}</style>",
         f"<h1>Registration report</h1><p>{html.escape(str(report.get('project')))} — scan "
         f"{html.escape(str(report.get('scan')))}; {len(rows)} of {report.get('photos')} photos registered "
         f"{html.escape(run_time_text(report))}.</p>"]
    if report.get("skipped"):
        h.append("<h2>Skipped</h2><ul>" + "".join(
            f"<li><b>{html.escape(k)}</b>: {html.escape(str(v))}</li>" for k, v in report["skipped"].items())
            + "</ul>")
    if (rd / "manual_control_points.csv").is_file():
        h.append("<p>Manual control points, each with its residual under the final camera and whether it was used: "
                 "<a href='manual_control_points.csv'>manual_control_points.csv</a>.</p>")
    if report.get("ground_truth"):
        med = report["ground_truth"].get("median", {})
        h.append("<h2>Against ground truth</h2><p>" + ", ".join(
            f"median {html.escape(k)} = {v:.4g}" for k, v in med.items()) + "</p>")
    h.append("<h2>Photos</h2><table><tr><th>photo</th><th>f (px)</th><th>k1</th><th>control (outliers)</th>"
             "<th>RMSE of the inliers (px)</th><th>tie points: RMSE after the adjustment (px)</th>"
             "<th>manual points: used of given, RMSE / max (px)</th>"
             "<th>σ centre, own resection (mm)</th><th>σ angles, own resection (°)</th><th>overlay</th>"
             "<th>residuals</th></tr>")
    for name, cam, d, ov, hist in rows:
        sc = d.get("std_center_m")  # lists read back from JSON hold null where a figure is undefined
        sa = d.get("std_angles_deg")
        sc = np.asarray(sc, float) if sc else None
        sa = np.asarray(sa, float) if sa else None
        man = (f"{d['manual_control_points']} of {d.get('manual_given', d['manual_control_points'])}: "
               f"{d['manual_rmse_px']:.2f} / {d['manual_max_px']:.2f}" if d.get("manual_control_points") else "")
        tie = (d.get("adjustment") or {}).get("sfm_rmse_after")
        tie = f"{tie:.3f}" if isinstance(tie, float) and np.isfinite(tie) else "—"
        rm = d.get("control_rmse_px")
        rm = f"{rm:.3f}" if isinstance(rm, float) and np.isfinite(rm) else "—"
        nc = f"{d['control_points']} ({d.get('control_outliers', 0)})" if "control_points" in d else "— (SfM only)"
        h.append(
            f"<tr><td>{html.escape(name)}</td><td>{cam.fx:.2f}</td><td>{cam.dist[0]:+.4f}</td>"
            f"<td>{nc}</td><td>{rm}</td><td>{tie}</td>"
            f"<td>{man}</td><td>{np.linalg.norm(sc) * 1000:.2f}</td>" if sc is not None else
            f"<tr><td>{html.escape(name)}</td><td>{cam.fx:.2f}</td><td>{cam.dist[0]:+.4f}</td>"
            f"<td>{nc}</td><td>{rm}</td><td>{tie}</td>"
            f"<td>{man}</td><td></td>")
        h.append(f"<td>{np.max(sa):.4f}</td>" if sa is not None else "<td></td>")
        h.append(f"<td>{f'<img src={ov!r}>' if ov else ''}</td><td>{f'<img src={hist!r}>' if hist else ''}</td></tr>")
    h.append("</table>")
    out = rd / "report.html"
    tmp = out.with_name(f".report.html.tmp{os.getpid()}")
    tmp.write_text("\n".join(h), encoding="utf-8")
    os.replace(tmp, out)
    return out

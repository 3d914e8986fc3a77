"""Orchestration of steps over a project folder: fixed layout, resumable, atomic outputs.

A project folder::

    PROJECT/
      photoreg.toml         optional configuration (tables per step, see configs/default.toml)
      scan/                 the scan: one file of any format the scan readers take (photoreg.formats.SCAN_SUFFIXES),
                            or several (one per station, all in one frame, as FARO / Leica exports are), merged
      mesh/                 optional mesh of the scan (PLY/OBJ)
      photos/               the photographs (JPEG/PNG/TIFF)
      work/<NN_step>/       each step's outputs; a step is finished when its folder holds step.json
      cameras/              calibrated camera files (COLMAP, Metashape, Bundler, PMVS, OpenCV, nerfstudio)
      report/               report.json, report.html, overlays

A step writes into ``work/.<name>.tmp-<pid>/`` and renames it to ``work/<name>/`` when it is done,
so an interrupted run leaves no half-written step and the next run resumes after the last
finished one. A step whose inputs changed (fingerprint of the inputs' paths, sizes and mtimes,
plus the step's configuration) runs again, and so do the steps after it.
"""

from __future__ import annotations

import hashlib
import importlib
import json
import logging
import os
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from ..errors import ConfigError, InputError
from ..jsonio import json_default as _json_default
from ..jsonio import strict_json

log = logging.getLogger(__name__)

PHOTO_SUFFIXES = {".jpg", ".jpeg", ".png", ".tif", ".tiff", ".bmp"}


def require_folder(path, what: str, field: str | None = None) -> Path:
    """``path`` as a Path when it is an existing folder; else an :class:`InputError` that says whether it is
    missing or a file (``what``: e.g. "project folder", "image folder")."""
    path = Path(path)
    if path.is_dir():
        return path
    if path.exists():
        raise InputError(f"is a file, where the {what} was expected", path=path, field=field)
    raise InputError(f"{what} not found", path=path, field=field)
MESH_SUFFIXES = {".ply", ".obj"}


#: the tables of a project's photoreg.toml and the options class that checks each ("module", "class"); the
#: pmvs command takes a PMVS folder and its options on the command line, so there is no [pmvs] table
PROJECT_TABLES = {
    "register": ("photoreg.pipeline.register", "RegisterConfig"),
    "sfm": ("photoreg.sfm", "SfMConfig"),
    "wall": ("photoreg.planar.wall", "WallConfig"),
    "texture": ("photoreg.texture", "TextureConfig"),
}


def read_project_config(path: Path) -> dict:
    """The tables of a project's ``photoreg.toml`` (no file: none). Every table is checked against its options
    class whichever command reads the file, so a typo in the ``[texture]`` table stops ``register`` too, before
    any work; unknown tables are errors that list the valid ones."""
    from ..config import check_tables, from_dict, load_toml

    path = Path(path)
    if not path.is_file():
        return {}
    data = load_toml(path)
    if "pmvs" in data and "pmvs" not in PROJECT_TABLES:
        raise ConfigError("the pmvs command reads no project file (its options are command-line flags, see photoreg "
                          "pmvs --help): remove this table", path=path, field="pmvs")
    check_tables(data, PROJECT_TABLES, path)
    for name, (mod, cls) in PROJECT_TABLES.items():
        if name in data:
            from_dict(getattr(importlib.import_module(mod), cls), data[name], source=path, prefix=name)
    return data


@dataclass
class Project:
    root: Path

    def __post_init__(self):
        self.root = Path(self.root)

    # -- layout
    @property
    def work(self) -> Path:
        return self.root / "work"

    @property
    def cameras_dir(self) -> Path:
        return self.root / "cameras"

    @property
    def report_dir(self) -> Path:
        return self.root / "report"

    @property
    def config_path(self) -> Path:
        return self.root / "photoreg.toml"

    def photos(self) -> list[Path]:
        d = self.root / "photos"
        if not d.is_dir():
            raise InputError("project has no photos/ folder; put the photographs there", path=self.root,
                             field="photos")
        out = sorted(p for p in d.iterdir() if p.suffix.lower() in PHOTO_SUFFIXES and not p.name.startswith("."))
        nested = sorted(q for q in d.iterdir() if q.is_dir() and not q.name.startswith(".")
                        and any(f.suffix.lower() in PHOTO_SUFFIXES for f in q.rglob("*")))
        if nested:  # not used: said, since a user who sorted photos into folders would otherwise miss them
            log.warning("%s: photos in the sub-folder(s) %s are not used (only photos/ itself is read); move them up "
                        "into photos/ to register them", d, ", ".join(q.name for q in nested))
        if not out:
            raise InputError(f"no photos (expected one of {sorted(PHOTO_SUFFIXES)})"
                             + (f"; sub-folders {', '.join(q.name for q in nested)} hold some: photos/ itself is read"
                                if nested else ""), path=d, field="photos")
        return out

    def scan_files(self) -> list[Path]:
        """The scan files in ``scan/`` (those :func:`photoreg.formats.scan_files` reads: by name, notes and hidden
        files passed over), each checked by :func:`~photoreg.formats.detect_scan_format`, so a damaged or
        mislabelled one is named now, not after SfM."""
        from ..formats import SCAN_SUFFIXES, detect_scan_format, scan_files

        d = self.root / "scan"
        if not d.is_dir():
            raise InputError(f"project has no scan (expected scan/ with one of {sorted(SCAN_SUFFIXES)})",
                             path=self.root, field="scan")
        try:
            files = scan_files(d)
        except InputError as e:  # the readers' own rule and message, as the project's
            raise InputError(f"project has no scan in scan/: {e.message}", path=self.root, field="scan") from None
        for f in files:
            detect_scan_format(f)
        return files

    def scan_path(self, say=None, files: list[Path] | None = None) -> Path:
        """What the scan readers are given: the one scan file, or with several (one per station) the ``scan/``
        folder, whose files :func:`photoreg.formats.load_scan` reads and merges (said through ``say``, default
        the log). ``files``: :meth:`scan_files`, when the caller has them already."""
        files = self.scan_files() if files is None else files
        if len(files) == 1:
            return files[0]
        shown = ", ".join(p.name for p in files[:5]) + (f", … ({len(files) - 5} more)" if len(files) > 5 else "")
        (say or log.info)(f"scan/ holds {len(files)} scan files ({shown}): merged into one scan (their stations in "
                          "one frame)")
        return self.root / "scan"

    def mesh_path(self) -> Path | None:
        d = self.root / "mesh"
        files = sorted(p for p in d.iterdir() if p.suffix.lower() in MESH_SUFFIXES) if d.is_dir() else []
        return files[0] if files else None

    def control_point_files(self, photos: list[Path], say=None) -> dict[str, Path]:
        """Manual control points per photo: ``control_points/<photo name or stem>.csv`` ({photo name: file}).

        A CSV that names no photo is an error (a typo would otherwise be ignored silently), and so is a
        photo with two files; other files (notes, a README) are passed over with a note."""
        d = self.root / "control_points"
        if not d.is_dir():
            return {}
        by_key = {}
        for p in photos:
            by_key.setdefault(p.name.lower(), p.name)
            by_key.setdefault(p.stem.lower(), p.name)
        out: dict[str, Path] = {}
        for f in sorted(d.iterdir()):
            if f.name.startswith(".") or not f.is_file():
                continue
            if f.suffix.lower() != ".csv":
                (say or log.info)(f"control_points/{f.name}: not a .csv file, not read")
                continue
            name = by_key.get(f.stem.lower())
            if name is None:
                raise InputError(f"names no photo in photos/ (expected <photo name>.csv, e.g. "
                                 f"{photos[0].stem}.csv)", path=f, field="control_points")
            if name in out:
                raise InputError(f"photo {name} has two control-point files ({out[name].name}, {f.name})",
                                 path=d, field="control_points")
            out[name] = f
        return out

    def step_dir(self, name: str) -> Path:
        return self.work / name

    def is_done(self, name: str) -> bool:
        return (self.step_dir(name) / "step.json").is_file()

    def step_record(self, name: str) -> dict:
        p = self.step_dir(name) / "step.json"
        return json.loads(p.read_text()) if p.is_file() else {}


def fingerprint(paths: list[Path], config: dict | None = None, root: Path | None = None) -> str:
    """Cheap fingerprint of input files (path, size, mtime) and a configuration.

    Paths count relative to ``root`` (the project folder; else resolved), so a project keeps its finished
    steps however its path is spelled (``register demo`` vs ``register /abs/demo``) and when it is moved
    with its files' times (``mv``, ``cp -a``)."""
    h = hashlib.sha256()
    base = Path(root).resolve() if root is not None else None
    for p in sorted(Path(x) for x in paths):
        key = Path(p).resolve()
        if base is not None:
            try:
                key = key.relative_to(base)
            except ValueError:
                pass
        try:
            st = p.stat()
            h.update(f"{key}|{st.st_size}|{st.st_mtime_ns}".encode())
        except FileNotFoundError:
            h.update(f"{key}|missing".encode())
    h.update(json.dumps(config or {}, sort_keys=True, default=str).encode())
    return h.hexdigest()[:16]


@dataclass
class StepResult:
    summary: dict = field(default_factory=dict)


def run_step(project: Project, name: str, fn: Callable[[Path], dict], *, fingerprint_: str = "",
             force: bool = False) -> tuple[dict, bool]:
    """Run ``fn(tmp_dir) -> summary`` unless ``work/<name>`` is finished with the same fingerprint.

    Returns (summary, ran). The step's files appear under ``work/<name>/`` only when it finished.
    """
    final = project.step_dir(name)
    rec = project.step_record(name)
    if not force and rec and rec.get("fingerprint") == fingerprint_:
        log.info("step %s: already done (resuming after it)", name)
        return rec.get("summary", {}), False
    project.work.mkdir(parents=True, exist_ok=True)
    for stale in project.work.glob(f".{name}.tmp-*"):  # left by a killed run
        shutil.rmtree(stale, ignore_errors=True)
    tmp = project.work / f".{name}.tmp-{os.getpid()}"
    tmp.mkdir(parents=True)
    t0 = time.perf_counter()
    try:
        summary = fn(tmp) or {}
        record = {"step": name, "fingerprint": fingerprint_, "seconds": round(time.perf_counter() - t0, 3),
                  "finished": time.strftime("%Y-%m-%dT%H:%M:%S"), "summary": summary}
        (tmp / "step.json").write_text(json.dumps(strict_json(record), indent=2, default=_json_default))
        if final.exists():
            old = project.work / f".{name}.old-{os.getpid()}"
            os.replace(final, old)
            os.replace(tmp, final)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, final)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return summary, True


def invalidate_after(project: Project, names: list[str], start: str) -> None:
    """Remove the outputs of ``start`` and every step after it in ``names``."""
    if start not in names:
        return
    for n in names[names.index(start):]:
        d = project.step_dir(n)
        if d.exists():
            shutil.rmtree(d)


def write_json_atomic(path: Path, data) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    tmp.write_text(json.dumps(strict_json(data), indent=2, default=_json_default, allow_nan=False))
    os.replace(tmp, path)

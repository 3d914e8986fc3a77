"""``photoreg register PROJECT``: orient every photo of a project in the scan's frame.

Steps (each resumable, see :mod:`photoreg.pipeline`):

1. ``01_sfm`` — relative orientation of all photos through pycolmap (:func:`photoreg.sfm.run_sfm`).
2. ``02_seeds`` — a few photos (default 3, chosen for spread and track count) are located against
   the scan: intensity render → matching → resection (:func:`photoreg.resection.locate_photo`),
   starting from the station panorama or the automatic viewpoint search.
3. ``03_transfer`` — a robust similarity from the seeds' poses carries the SfM model into the scan
   frame (:func:`photoreg.align.transfer`).
4. ``04_control`` — every photo is rendered against the scan from its transferred pose and matched
   (guided by the pose); the inlier 2D–3D pairs are its control points.
5. ``05_adjust`` — bundle adjustment with the scan points fixed (:func:`photoreg.align.adjust`);
   photos SfM could not orient are resected from their control.
6. ``06_direct`` — optional (``direct_refine``): each registered photo is refined directly against
   the scan (mutual information + edges, :func:`photoreg.refine.refine_direct`) from its adjusted
   pose. The direct optimum replaces the adjusted pose only when it is trusted (``converged``) and
   the photo's feature support is weak (fewer than ``direct_min_control`` control points within
   2 px): on scenes where features work they are the more precise (measured on the synthetic
   grotto), so there the direct result is a per-photo check (score, verdict, uncertainty, change).
7. ``07_export`` — camera files (COLMAP text+binary, Metashape XML, Bundler, PMVS, OpenCV JSON,
   nerfstudio) in ``cameras/`` and the report in ``report/``.

Photos that cannot be read or oriented are skipped with the reason; the run goes on with the rest.
When SfM fails altogether, each photo is located on its own.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..camera import Camera
from ..errors import InputError, PhotoregError, RegistrationError
from . import Project, fingerprint, require_folder, run_step, write_json_atomic
from .model_io import load_model, save_model

log = logging.getLogger(__name__)

STEPS = ["01_sfm", "02_seeds", "03_transfer", "04_control", "05_adjust", "06_direct", "07_export"]
CAMERA_FORMATS = ["colmap", "colmap-bin", "metashape", "bundler", "pmvs", "opencv", "nerfstudio", "mvstex",
                  "openmvs"]


@dataclass
class RegisterConfig:
    """Options of ``photoreg register`` (TOML tables ``[register]``, ``[sfm]``)."""

    #: number of photos located against the scan to carry the SfM model into the scan frame
    seeds: int = 3
    #: how seeds get their first viewpoint: "auto" (station panorama if the scan has one, else the search),
    #: "station", "search"
    seed_start: str = "auto"
    #: seed candidates tried before giving up (None: seeds + 1, at least 4): when features do not match across
    #: the photos and the scan's intensity, every try fails after its search, and manual control points are the
    #: way on
    seed_tries: int | None = None
    #: longest side of the photos for the seeds' matching (None: full resolution)
    locate_max_size: int | None = None
    #: control points per photo kept for the adjustment (best NCC first)
    max_control: int = 3000
    #: refine intrinsics (focal and the distortion of the [sfm] camera_model: SIMPLE_RADIAL k1 only) in the final
    #: adjustment
    refine_intrinsics: bool = True
    #: refine the principal point too, in locating and in the adjustment (SfM puts it at the image
    #: centre; a 2 px error there turned into a 0.26° rotation error on the synthetic grotto)
    refine_principal_point: bool = True
    #: camera file formats written to cameras/
    formats: list[str] = field(default_factory=lambda: list(CAMERA_FORMATS))
    #: photos SfM could not place get the automatic viewpoint search against the scan (minutes each);
    #: false: they are skipped with SfM's reason
    search_unplaced: bool = True
    #: the time allowed to that search per photo (s; None: every candidate viewpoint)
    search_max_seconds: float | None = 300.0
    #: SfM options (photoreg.sfm.SfMConfig fields)
    sfm: dict = field(default_factory=dict)
    #: attribute rendered for matching ("intensity", "rgb" or "auto": real colour, else intensity, else grey colour;
    #: with "auto", a seed the colour does not locate is tried on the intensity)
    attribute: str = "auto"
    #: refine each registered photo directly against the scan (MI + edges) as the last step; off by
    #: default: on the synthetic grotto the feature poses are the more precise and it costs ~10 s a photo
    direct_refine: bool = False
    #: the direct pose replaces the adjusted one only for photos with fewer control points (within 2 px)
    #: than this, i.e. where features are weak; otherwise it is reported as a check
    direct_min_control: int = 50
    #: photos to refine directly (None: all registered)
    direct_photos: list[str] | None = None
    #: photoreg.refine.DirectConfig overrides (e.g. {max_rounds = 2})
    direct: dict = field(default_factory=dict)

    def __post_init__(self):
        if self.seeds < 1:
            raise InputError(f"seeds must be ≥ 1, got {self.seeds}", field="register.seeds")
        if self.seed_tries is not None and self.seed_tries < 1:
            raise InputError(f"seed_tries must be ≥ 1, got {self.seed_tries}", field="register.seed_tries")
        if self.seed_start not in ("auto", "station", "search"):
            raise InputError(f"seed_start {self.seed_start!r} is not one of auto, station, search",
                             field="register.seed_start")
        from ..config import from_dict
        from ..refine import DirectConfig

        from_dict(DirectConfig, self.direct, prefix="register.direct")  # unknown keys, types and values
        if self.direct_min_control < 0:
            raise InputError(f"direct_min_control must be ≥ 0, got {self.direct_min_control}",
                             field="register.direct_min_control")
        bad = sorted(set(self.formats) - set(CAMERA_FORMATS))
        if bad:
            raise InputError(f"unknown camera formats {bad}; valid: {CAMERA_FORMATS}", field="register.formats")
        if self.attribute not in ("auto", "intensity", "rgb"):
            raise InputError(f"attribute {self.attribute!r} is not one of auto, intensity, rgb",
                             field="register.attribute")
        if self.max_control < 6:
            raise InputError(f"max_control must be ≥ 6 (a resection needs 6 points), got {self.max_control}",
                             field="register.max_control")
        if self.search_max_seconds is not None and not self.search_max_seconds > 0:
            raise InputError(f"search_max_seconds must be > 0 or None, got {self.search_max_seconds}",
                             field="register.search_max_seconds")
        if self.locate_max_size is not None and self.locate_max_size < 64:
            raise InputError(f"locate_max_size must be ≥ 64 or None, got {self.locate_max_size}",
                             field="register.locate_max_size")
        from ..sfm import SfMConfig

        from_dict(SfMConfig, self.sfm, prefix="sfm")  # [sfm]: unknown keys, types and values, before any work


def load_config(project: Project) -> RegisterConfig:
    from ..config import from_dict
    from . import read_project_config

    data = read_project_config(project.config_path)  # every table checked, unknown tables refused
    reg = dict(data.get("register", {}))
    if "sfm" in data:
        reg["sfm"] = data["sfm"]
    return from_dict(RegisterConfig, reg, source=project.config_path, prefix="register")


# ------------------------------------------------------------------------------------------- helpers
def _read_photo(path: Path):
    import cv2

    from ..formats import read_image

    return read_image(path, "photo", cv2.IMREAD_COLOR)


def _note_orientation(path: Path, say) -> None:
    """Say so when a photo carries an EXIF Orientation tag: photoreg, as pycolmap, uses the stored pixels (the one
    image reader does not turn them), so the photo's camera, overlay and texture are for the image as stored,
    not as a viewer shows it."""
    from ..formats import EXIF_ORIENTATIONS, exif_orientation

    with open(path, "rb") as f:
        o = exif_orientation(f.read(1 << 20))
    if o != 1:
        say(f"{path.name}: EXIF Orientation {o} (viewers show it {EXIF_ORIENTATIONS[o]}) is not applied: as in "
            "COLMAP, its camera is for the pixels as stored; to register it as shown, rotate the pixels "
            "themselves (e.g. exiftran -ai, or jpegtran) and drop the tag")


def _scan_for_matching(scan, cfg: RegisterConfig) -> tuple[str, str | None]:
    """(attribute, reason-if-unusable). ``auto``: the scan's colour when it has real colour (a scanner camera's:
    the photos' own modality, so features match), else its intensity, else grey colour."""
    if cfg.attribute == "auto":
        if scan.rgb is not None and _real_colour(scan.rgb):
            return "rgb", None
        if _usable_intensity(scan):
            return "intensity", None
        if scan.rgb is not None:
            return "rgb", None
        return "intensity", "the scan has neither usable intensity nor colour to match photos against"
    if cfg.attribute == "intensity" and scan.intensity is None:
        return "intensity", "the scan has no intensity"
    if cfg.attribute == "rgb" and scan.rgb is None:
        return "rgb", "the scan has no colour"
    return cfg.attribute, None


def _usable_intensity(scan) -> bool:
    return scan.intensity is not None and bool(np.nanmax(scan.intensity) > np.nanmin(scan.intensity))


def _locate_seed_with(locate_photo, img, sc, lcfg, use_station: bool, control_points=None, **kw):
    """One seed located with one attribute: from its control points, or the station panorama, then the search."""
    if control_points is not None:
        return locate_photo(img, sc, control_points=control_points, config=lcfg, **kw)
    if use_station:
        try:
            return locate_photo(img, sc, station=True, search=False, config=lcfg, **kw)
        except RegistrationError:  # the station did not work: try the search
            pass
    return locate_photo(img, sc, search=True, config=lcfg, **kw)


def _seed_point_pairs(model, name: str, cam: Camera, scan, mesh=None) -> tuple[np.ndarray, np.ndarray]:
    """(SfM points, scan points): each SfM point observed in the located photo ``name``, paired with the scan point
    the scan's render from the photo's camera shows at its observation (occlusion and mismatches are left to
    the robust transfer)."""
    from ..render import render_pinhole

    uv, idx = model.observations(name)
    if not len(idx):
        raise RegistrationError(f"the seed {name} observes no SfM point: the scale of the model is undetermined")
    r = render_pinhole(scan, cam, normalize=None, mesh=mesh)
    X = r.surface_points(uv)
    ok = np.isfinite(X).all(axis=1)
    if ok.sum() < 3:
        raise RegistrationError(f"the scan shows nothing at the SfM points of the seed {name}")
    return model.points3d[idx[ok]], X[ok]


def _real_colour(rgb: np.ndarray) -> bool:
    """Whether scan colours carry more than grey (files often store the intensity as R = G = B) and vary."""
    c = np.asarray(rgb[:: max(1, len(rgb) // 100_000)], np.float32)
    if len(c) == 0:
        return False
    chroma = float(np.mean(np.abs(c[:, 0] - c[:, 1]) + np.abs(c[:, 1] - c[:, 2])))
    return chroma > 2.0 and float(c.mean(axis=1).std()) > 2.0


def choose_seeds(model, k: int) -> list[str]:
    """Photos for locating: many observations, spread out (greedy farthest-point on the centres)."""
    names = sorted(model.cameras)
    if not names:
        return []
    nobs = {n: 0 for n in names}
    for t in model.tracks:
        for n, _ in t:
            if n in nobs:
                nobs[n] += 1
    order = sorted(names, key=lambda n: -nobs[n])
    C = {n: model.cameras[n].center for n in names}
    chosen = [order[0]]
    top = max(nobs.values()) or 1
    while len(chosen) < min(k, len(names)):
        best, best_s = None, -1.0
        for n in order:
            if n in chosen:
                continue
            d = min(np.linalg.norm(C[n] - C[c]) for c in chosen)
            s = d * (0.25 + nobs[n] / top)
            if s > best_s:
                best, best_s = n, s
        chosen.append(best)
    # the rest in order of preference, as fall-backs when a seed cannot be located
    return chosen + [n for n in order if n not in chosen]


def _locate_config(cfg: RegisterConfig, attribute: str = "intensity"):
    from ..resection import LocateConfig, ResectionConfig

    return LocateConfig(resection=ResectionConfig(threshold_px=3.0, refine_pp=cfg.refine_principal_point),
                        attribute=attribute)


def _same_intrinsics(a: Camera | None, b: Camera | None) -> bool:
    """Whether two cameras (or None) give locate_photo the same intrinsics (size, K, distortion; poses aside)."""
    if a is None or b is None:
        return a is b
    return (a.width, a.height) == (b.width, b.height) and np.array_equal(a.K, b.K) and np.array_equal(a.dist, b.dist)


def _resection_record(res) -> dict:
    return {"camera": res.camera.to_dict(), "n_inliers": int(res.n_inliers), "n_matches": int(len(res.inliers)),
            "rmse_px": float(res.rmse_px), "method": res.method, "planar": bool(res.planar),
            "std_center_m": np.asarray(res.std_center).tolist(),
            "std_angles_deg": np.asarray(res.std_angles_deg).tolist()}


# ------------------------------------------------------------------------------------------- the job
def input_files(photos: list[Path], scan_files: list[Path], mesh_path: Path | None) -> list[Path]:
    """The files whose paths, sizes and times are the steps' input fingerprint (:func:`fingerprint`): every photo,
    every scan file (with several in scan/, each: a file added, replaced or removed runs the steps again, which
    the folder's own time need not show) and the mesh."""
    return [*photos, *scan_files] + ([mesh_path] if mesh_path else [])


def register_project(root, *, config: RegisterConfig | None = None, force_from: str | None = None,
                     echo=None, progress=None, ground_truth: dict | None = None) -> dict:
    """Run (or resume) the registration of a project folder. Returns the final report dict.

    ``ground_truth`` ({photo name: Camera}, e.g. a synthetic scene's): the report also holds the errors
    against it (:func:`evaluate_against_ground_truth`, ``report["ground_truth"]``)."""
    from ..formats import load_scan, require_points
    from ..mesh import read_mesh

    project = Project(require_folder(root, "project folder"))
    cfg = config or load_config(project)
    say = echo or (lambda m: log.info("%s", m))
    photos = project.photos()
    scan_files = project.scan_files()
    scan_path = project.scan_path(say, files=scan_files)  # the file, or scan/ when it holds several
    scan_label = scan_path.name if len(scan_files) == 1 else f"scan/ ({len(scan_files)} files)"
    mesh_path = project.mesh_path()
    if force_from:
        if force_from not in STEPS:
            raise InputError(f"unknown step {force_from!r}; steps: {STEPS}", field="from")
        from . import invalidate_after

        invalidate_after(project, STEPS, force_from)
        for stale in project.work.glob(".04_control.partial-*"):  # per-photo checkpoints of the control step
            shutil.rmtree(stale, ignore_errors=True)

    inputs = input_files(photos, scan_files, mesh_path)
    cfg_d = dataclasses.asdict(cfg)
    fp_prev = fingerprint(inputs, root=project.root, config=cfg_d)
    direct_keys = ("direct_refine", "direct_min_control", "direct_photos", "direct")
    cfg_direct = {k: cfg_d.pop(k) for k in direct_keys}  # only steps 06 and later depend on these
    cfg_export = {"formats": cfg_d.pop("formats")}  # and only the export on these
    t_all = time.perf_counter()
    skipped: dict[str, str] = {}
    resumed: list[str] = []  # the steps this run found done (their time is not this run's)

    def step(name: str, fn, fp: str) -> dict:
        summary, ran = run_step(project, name, fn, fingerprint_=fp)
        if not ran:
            resumed.append(name)
        return summary

    # photos that cannot be read (empty, truncated, undecodable) are skipped up front, checked by the one image reader
    readable = []
    for p in photos:
        import cv2

        from ..formats import read_image

        try:
            read_image(p, "photo", cv2.IMREAD_REDUCED_GRAYSCALE_8)
        except InputError as e:
            skipped[p.name] = f"unreadable image file: {e.message}"
            say(f"skipping {p.name}: {skipped[p.name]}")
            continue
        readable.append(p)
        _note_orientation(p, say)
    if not readable:
        raise InputError("none of the photos can be read", path=project.root / "photos")
    stems = [p.stem for p in readable]
    shared = sorted({s for s in stems if stems.count(s) > 1})
    if shared and "mvstex" in cfg.formats:  # said now, not after the whole registration
        say(f"photos sharing a file stem ({', '.join(p.name for p in readable if p.stem in shared)}): the mvstex "
            "export (<stem>.cam beside <stem>.jpg) will not be written; rename them to have it")
    manual, manual_labels, manual_digests = _manual_control_points(project, photos, readable, say)

    _scan_cache: dict = {}

    def scan():
        if "scan" not in _scan_cache:
            say(f"reading scan {scan_label}")
            _scan_cache["scan"] = load_scan(scan_path)  # non-finite points dropped (and counted) by the reader
            require_points(scan_path, [_scan_cache["scan"]], "nothing to register the photos to")
        return _scan_cache["scan"]

    def mesh():
        if mesh_path is None:
            return None
        if "mesh" not in _scan_cache:
            say(f"reading mesh {mesh_path.name}")
            _scan_cache["mesh"] = read_mesh(mesh_path)
        return _scan_cache["mesh"]

    # a truncated or damaged scan or mesh is named now, not after structure from motion (minutes on a real
    # project): both are read anyway, the scan right after SfM and the mesh by the seeds
    scan()
    mesh()

    # ---- 01 sfm
    def step_sfm(tmp: Path) -> dict:
        from ..sfm import FEATURES_DONE, SfMConfig, run_sfm

        scfg = SfMConfig(**cfg.sfm)
        # features and matches go to a folder that outlives a killed run (the step's tmp does not): the next run
        # with the same photos and options reuses them (hours on hundreds of photos) and maps
        partial = project.work / f".01_sfm.partial-{fp}"
        for stale in project.work.glob(".01_sfm.partial-*"):
            if stale != partial:
                shutil.rmtree(stale, ignore_errors=True)
        resumed = (partial / FEATURES_DONE).is_file()  # run_sfm keeps a database whose extraction finished
        say(f"structure from motion over {len(readable)} photos"
            + (" (resuming: the features and matches of the interrupted run are kept)" if resumed else ""))
        try:
            model = run_sfm(readable, partial, config=scfg, progress=progress, reuse_database=True)
        except PhotoregError:  # no model from these photos and options: a rerun would fail alike
            shutil.rmtree(partial, ignore_errors=True)
            raise
        os.replace(partial, tmp / "colmap_work")
        model.database_path = tmp / "colmap_work" / "database.db"
        model.image_dir = tmp / "colmap_work" / "images"
        save_model(model, tmp / "model")
        return {**model.summary()}

    fp = fingerprint(inputs, root=project.root, config={"sfm": cfg.sfm})
    try:
        sfm_summary = step("01_sfm", step_sfm, fp)
        sfm_ok = True
    except PhotoregError as e:
        say(f"SfM failed ({e}); every photo will be located on its own")
        sfm_summary, sfm_ok = {"error": str(e)}, False
    model = load_model(project.step_dir("01_sfm") / "model") if sfm_ok else None
    if model is not None:
        for n, why in model.unregistered.items():
            log.info("SfM did not register %s: %s", n, why)

    _attribute, no_match_reason = _scan_for_matching(scan(), cfg)
    _alt_intensity = cfg.attribute == "auto" and _usable_intensity(scan())
    cfg_d["attribute"] = _attribute  # what "auto" resolved to: the steps from the seeds on depend on it

    # ---- 02 seeds
    # this run's seeds located from manual control points: photo → (intrinsics given, attribute, Resection); step 04
    # would repeat the same call (photo, points, intrinsics, attribute) and reuses it instead
    seed_by_points: dict = {}

    def step_seeds(tmp: Path) -> dict:
        from ..resection import locate_photo

        if no_match_reason:
            raise RegistrationError(f"{scan_label}: {no_match_reason}; photos cannot be located against it")
        sc = scan()
        auto = choose_seeds(model, cfg.seeds) if model is not None else [p.name for p in readable]
        in_model = [n for n in manual if model is None or n in model.cameras]
        # photos with manual control points are the seeds (one is enough to carry the SfM model: see step 03);
        # the automatic ones are tried only when no photo of the model has manual points
        if model is not None and in_model:
            candidates = in_model + [n for n in manual if n not in in_model]
            want = len(candidates)
            say(f"seeds: the {len(in_model)} photo(s) of the SfM model with manual control points (no automatic seeds)")
        else:
            candidates = [n for n in manual] + [n for n in auto if n not in manual]
            want = cfg.seeds if model is not None else len(candidates)
        max_fail = cfg.seed_tries or max(4, cfg.seeds + 1)
        located, tried = {}, {}
        use_station = cfg.seed_start == "station" or (cfg.seed_start == "auto" and bool(sc.stations))
        # "auto" took the scan's colour: its intensity is the fall-back of each seed (a scanner camera's colour can
        # be unusable: exposure, a misaligned camera, another day's light); the one that locates a seed goes first
        order = [_attribute] + (["intensity"] if _attribute == "rgb" and _alt_intensity else [])

        def locate_seed(img, **kw):
            errors = []
            for att in list(order):
                lcfg = _locate_config(cfg, att)  # a seed's search tries every viewpoint (seed_tries bounds them)
                try:
                    res = _locate_seed_with(locate_photo, img, sc, lcfg, use_station, **kw)
                except RegistrationError as e:
                    errors.append(f"{att}: {e}" if len(order) > 1 else str(e))
                    continue
                if att != order[0]:
                    say(f"  matched on the scan's {att}: its {order[0]} did not match; {att} goes first from now on")
                    order.remove(att)
                    order.insert(0, att)
                res.report.setdefault("locate", {})["attribute"] = att
                return res
            raise RegistrationError("; ".join(errors))

        for name in candidates:
            if len(located) >= want:
                break
            if len([n for n in tried if n not in manual]) >= max_fail:
                say(f"  {max_fail} seed candidates failed: no more are tried (seed_tries)")
                break
            img = _read_photo(project.root / "photos" / name)
            intr = model.intrinsics.get(name) if model is not None else None
            t0 = time.perf_counter()
            if name in manual:
                say(f"locating seed {name} from its {len(manual[name][0])} manual control points")
                try:
                    res = locate_seed(img, intrinsics=intr, mesh=mesh(), control_points=manual[name])
                except RegistrationError as e:
                    tried[name] = f"manual control points: {e}"
                    say(f"  {name}: {tried[name]}")
                    continue
                seed_by_points[name] = (intr, res.report["locate"]["attribute"], res)
            else:
                say(f"locating seed {name} against the scan ({'station panorama' if use_station else 'search'})")
                try:
                    res = locate_seed(img, intrinsics=intr, mesh=mesh())
                except RegistrationError as e:
                    tried[name] = str(e)
                    continue
            rec = _resection_record(res)
            rec["attribute"] = res.report["locate"]["attribute"]
            rec["seconds"] = round(time.perf_counter() - t0, 2)
            loc = res.report.get("locate", {})
            if loc.get("features_failed"):
                rec["features_failed"] = loc["features_failed"]
            located[name] = rec
            why = str(loc.get("features_failed") or "").split(";")[0].split(": try")[0]
            say(f"  {name}: {res.summary()}" + (f" (from the control points only: {why[:160]})" if why else ""))
        write_json_atomic(tmp / "seeds.json", {"located": located, "failed": tried, "attribute": order[0]})
        if not located:
            hint = ("" if manual else "If features do not match between the photos and the scan's "
                    f"{' or '.join(order)} (different modalities), give manual control points for one or more photos: "
                    "control_points/<photo>.csv with rows u,v,X,Y,Z (photo pixel, scan coordinates). ")
            raise RegistrationError(f"no photo could be located against the scan ({len(tried)} tried). {hint}Per "
                                    "photo: " + "; ".join(f"{k}: {v}" for k, v in tried.items()))
        return {"located": sorted(located), "failed": tried, "attribute": order[0]}

    cfg_d["control_points"] = manual_digests  # by content: touching a file (or saving it unchanged) redoes nothing
    fp = fingerprint(inputs, root=project.root, config=cfg_d)
    seeds_summary = step("02_seeds", step_seeds, fp)
    seeds_json = json.loads((project.step_dir("02_seeds") / "seeds.json").read_text())
    seeds = seeds_json["located"]
    _attribute = seeds_json.get("attribute", _attribute)  # the one that located the seeds (colour or its fall-back)
    seed_cams = {n: Camera.from_dict(r["camera"]) for n, r in seeds.items()}

    # ---- 03 transfer
    def step_transfer(tmp: Path) -> dict:
        from ..align import transfer

        in_model = {n: c for n, c in seed_cams.items() if model is not None and n in model.cameras}
        if model is None or not in_model:
            return {"skipped": "no SfM model or no located photo in it: photos are located one by one"}
        pairs = None
        if len(in_model) == 1:  # one seed fixes pose, not scale: its SfM points against the scan it sees
            name, cam = next(iter(in_model.items()))
            pairs = _seed_point_pairs(model, name, cam, scan(), mesh())
            say(f"one seed ({name}): the scale from {len(pairs[0])} of its SfM points paired with the scan points "
                "its render shows there")
        sim, moved, rep = transfer(model, in_model, point_pairs=pairs)
        save_model(moved, tmp / "model")
        return {"scale": sim.s, "report": rep}

    transfer_summary = step("03_transfer", step_transfer, fp)
    moved_path = project.step_dir("03_transfer") / "model"
    moved = load_model(moved_path) if (moved_path / "model.json").is_file() else None

    # ---- 04 control
    def step_control(tmp: Path) -> dict:
        from ..resection import locate_photo

        sc = scan()
        starts: dict[str, Camera] = {}
        if moved is not None:
            starts.update(moved.cameras)
        starts.update({n: c for n, c in seed_cams.items() if n not in starts})
        out, rep = {}, {}
        names = [p.name for p in readable]
        # per-photo checkpoints: a killed run keeps the photos it finished (the step publishes as a whole)
        partial = project.work / f".04_control.partial-{fp}"
        partial.mkdir(parents=True, exist_ok=True)
        for i, name in enumerate(names):
            if progress:
                progress(i, len(names), name)
            done = partial / f"{name}.json"
            if done.is_file():
                rec = json.loads(done.read_text())
                rep[name] = rec["report"]
                if rec.get("located") is not None:
                    out[name] = rec["located"]
                    shutil.copy2(partial / f"{name}.npz", tmp / f"{name}.npz")
                continue
            init = starts.get(name)
            if init is None and name not in manual and not cfg.search_unplaced:
                why = (model.unregistered.get(name) if model is not None else None) or "not in the SfM model"
                rep[name] = {"ok": False, "reason": f"{why} (search_unplaced = false: not searched)"}
                continue
            img = _read_photo(project.root / "photos" / name)
            mcp = manual.get(name)
            seed = seed_by_points.get(name)
            try:
                if mcp is not None and seed is not None and seed[1] == _attribute and _same_intrinsics(seed[0], init):
                    res = seed[2]  # located in step 02 from the same points, intrinsics and attribute
                    say(f"  {name}: the seed's location from its control points is reused")
                elif mcp is not None:  # the user's points first: features from their pose, or the points alone
                    res = locate_photo(img, sc, intrinsics=init, mesh=mesh(), control_points=mcp,
                                       config=_locate_config(cfg, _attribute))
                elif init is not None:
                    res = locate_photo(img, sc, init=init, mesh=mesh(), config=_locate_config(cfg, _attribute))
                else:
                    why = ("the SfM model is not in the scan frame (no seed located in it)"
                           if model is not None and name in model.cameras else f"{name} is not in the SfM model")
                    say(f"  {name}: {why}: automatic viewpoint search against the scan (can take minutes; set "
                        "search_unplaced = false to skip such photos)")
                    intr = moved.intrinsics.get(name) if moved is not None else None
                    lcfg = dataclasses.replace(_locate_config(cfg, _attribute),
                                               search_max_seconds=cfg.search_max_seconds)
                    res = locate_photo(img, sc, intrinsics=intr, mesh=mesh(), search=True,
                                       station=bool(sc.stations), config=lcfg)
            except RegistrationError as e:
                rep[name] = {"ok": False, "reason": str(e)}
                write_json_atomic(done, {"report": rep[name], "located": None})
                continue
            inl = np.asarray(res.inliers, bool)
            uv, X = res.points2d[inl], res.points3d[inl]
            only_manual = bool(res.report.get("locate", {}).get("features_failed"))
            if mcp is not None and only_manual:
                uv, X = uv[:0], X[:0]
            if len(uv) > cfg.max_control:
                sel = np.random.default_rng(0).choice(len(uv), cfg.max_control, replace=False)
                uv, X = uv[sel], X[sel]
            extra = {}
            if mcp is not None:  # the manual points the pose agrees with join the feature control
                from ..resection import manual_point_residuals

                e, ok, rejected = manual_point_residuals(res.camera, *mcp, manual_labels[name][1],
                                                         _locate_config(cfg, _attribute).control_threshold_px)
                extra = {"uv_manual": mcp[0][ok], "xyz_manual": mcp[1][ok]}
                uv, X = np.concatenate([uv, mcp[0][ok]]), np.concatenate([X, mcp[1][ok]])
            np.savez_compressed(tmp / f"{name}.npz", uv=uv, xyz=X, **extra)
            out[name] = _resection_record(res)
            rep[name] = {"ok": True, "control": int(len(uv)), "rmse_px": float(res.rmse_px),
                         **({"seed_reused": True} if seed is not None and res is seed[2] else {})}
            if mcp is not None:
                rep[name].update(manual=int(ok.sum()), manual_rejected=rejected,
                                 features_failed=res.report["locate"].get("features_failed"))
                if rejected:
                    say(f"  {name}: {len(rejected)} of {len(ok)} manual points disagree with the pose and are not "
                        f"used: {', '.join(rejected)} ({manual_labels[name][0]})")
            shutil.copy2(tmp / f"{name}.npz", partial / f"{name}.npz")
            write_json_atomic(done, {"report": rep[name], "located": out[name]})
            say(f"  control {name}: {len(uv)} points, RMSE {res.rmse_px:.3f} px"
                + (f" ({rep[name]['manual']} manual)" if mcp is not None else ""))
        if progress:
            progress(len(names), len(names), "")
        write_json_atomic(tmp / "control.json", {"located": out, "report": rep})
        # photos without control of their own may still be registered (through the SfM model's tie points)
        return {"with_control": sorted(out),
                "without_control": {k: v["reason"] for k, v in rep.items() if not v["ok"]},
                "manual_rejected": {k: v["manual_rejected"] for k, v in rep.items() if v.get("manual_rejected")}}

    control_summary = step("04_control", step_control, fp)
    for stale in project.work.glob(".04_control.partial-*"):  # the step is published: its checkpoints go
        shutil.rmtree(stale, ignore_errors=True)
    cdir = project.step_dir("04_control")
    control_json = json.loads((cdir / "control.json").read_text())
    control, manual_control = {}, {}
    for name in control_json["located"]:
        z = np.load(cdir / f"{name}.npz")
        control[name] = (z["uv"], z["xyz"])
        if "uv_manual" in z:
            manual_control[name] = (z["uv_manual"], z["xyz_manual"])

    # ---- 05 adjust
    def step_adjust(tmp: Path) -> dict:
        from ..align import adjust

        if moved is None:
            cams = {n: Camera.from_dict(r["camera"]) for n, r in control_json["located"].items()}
            write_json_atomic(tmp / "cameras.json", {"cameras": [c.to_dict() | {"name": n} for n, c in cams.items()]})
            return {"adjusted": False, "reason": "no SfM model in the scan frame: per-photo resections kept",
                    "registered": sorted(cams)}
        say(f"bundle adjustment with {sum(len(v[0]) for v in control.values())} fixed scan points")
        final, rep = adjust(moved, control, refine_intrinsics=cfg.refine_intrinsics,
                            refine_principal_point=cfg.refine_principal_point, progress=progress)
        save_model(final, tmp / "model")
        cams = final.cameras
        write_json_atomic(tmp / "cameras.json", {"cameras": [c.to_dict() | {"name": n} for n, c in cams.items()]})
        return {"adjusted": True, "registered": sorted(cams), "report": rep}

    adjust_summary = step("05_adjust", step_adjust, fp)
    cams_json = json.loads((project.step_dir("05_adjust") / "cameras.json").read_text())["cameras"]
    final_cams = {d["name"]: Camera.from_dict(d) for d in cams_json}

    # ---- 06 direct
    def step_direct(tmp: Path) -> dict:
        cams = dict(final_cams)
        records: dict = {}
        if cfg.direct_refine:
            records = _direct_refine(project, cfg, cams, control, scan(), mesh(), say, progress)
        write_json_atomic(tmp / "cameras.json", {"cameras": [c.to_dict() | {"name": n} for n, c in cams.items()]})
        write_json_atomic(tmp / "direct.json", records)
        return {"enabled": bool(cfg.direct_refine), "refined": sorted(records),
                "accepted": sorted(n for n, r in records.items() if r.get("accepted")),
                "replaced": sorted(n for n, r in records.items() if r.get("used"))}

    direct_summary = step("06_direct", step_direct, fingerprint(
        inputs, root=project.root, config={**cfg_d, **cfg_direct, "cams": [c.to_dict() for c in final_cams.values()]}))
    ddir = project.step_dir("06_direct")
    direct_records = json.loads((ddir / "direct.json").read_text())
    final_cams = {d["name"]: Camera.from_dict(d) for d in json.loads((ddir / "cameras.json").read_text())["cameras"]}

    for p in readable:
        if p.name not in final_cams:
            why = (control_summary.get("without_control", control_summary.get("failed", {})).get(p.name)
                   or (model.unregistered.get(p.name) if model is not None else None) or "not oriented")
            skipped[p.name] = why

    # ---- 06 export
    # which cameras each format's folder was written for: cameras/ folders of formats not exported this time are
    # kept (below), and the next export tells whether they still hold this registration's cameras
    cams_digest = fingerprint([], config={"cams": [final_cams[n].to_dict() for n in sorted(final_cams)]})
    others = sorted(p.name for p in project.cameras_dir.iterdir()
                    if p.name not in cfg.formats) if project.cameras_dir.is_dir() else []

    def step_export(tmp: Path) -> dict:
        from ..formats.cameras import write_cameras

        names = sorted(final_cams)
        cams = [final_cams[n].copy(name=n) for n in names]
        written = {}
        # where the exports point at the photos: relative to their final folder, cameras/<fmt>/
        photos_rel = os.path.relpath(project.root / "photos", project.cameras_dir / "nerfstudio")
        # one pass over the photos (each read once): colours of the COLMAP points, resampled PMVS / Bundler images
        fmts = list(cfg.formats)
        sparse = None
        if {"colmap", "colmap-bin", "openmvs", "bundler"} & set(fmts):
            adjusted = project.step_dir("05_adjust") / "model"
            if (adjusted / "model.json").is_file():  # the adjusted SfM tie points: multi-view tracks
                sparse = _sfm_points_for_export(load_model(adjusted), names, cams)
            if sparse is None or not len(sparse[0]):
                sparse = _control_points_for_export(names, cams, control)
        targets = {f: t for f in ("pmvs", "bundler", "mvstex", "openmvs")
                   if f in fmts and (t := _resampled_cameras(f, cams)) is not None}
        resampled = _photo_pass(tmp / "cameras", names, cams, sparse, targets, project.root / "photos", say)
        if sparse is not None:
            which = ", ".join(f for f in ("colmap", "colmap-bin", "openmvs", "bundler") if f in fmts)
            say(f"cameras/{which}: {len(sparse[0])} sparse points ({sparse[3]}), mean track length "
                f"{sum(len(o[0]) for o in sparse[2]) / max(1, len(sparse[0])):.1f}")
        for fmt in fmts:
            opts = {"image_dir": photos_rel} if fmt == "nerfstudio" else {}
            if fmt in ("colmap", "colmap-bin") and sparse is not None:
                opts = {"points3d": (sparse[0], sparse[1]), "observations": sparse[2]}
            try:
                if fmt == "pmvs":
                    paths = write_cameras(tmp / "cameras" / fmt, cams, fmt, image_names=names, undistort=True)
                elif fmt == "mvstex":  # beside its resampled photos
                    paths = write_cameras(tmp / "cameras" / fmt, targets[fmt], fmt, image_names=names)
                elif fmt == "openmvs":  # scene.mvs naming its resampled photos in images/
                    paths = write_cameras(tmp / "cameras" / fmt, targets[fmt], fmt,
                                          image_names=[f"images/{n}" for n in names],
                                          points3d=(sparse[0], sparse[1]) if sparse is not None else None,
                                          observations=sparse[2] if sparse is not None else None)
                elif fmt == "bundler":  # with the tie points' view lists (what Bundle2PMVS / CMVS read)
                    bcams = targets.get(fmt, cams)  # the resampled photos, in their centred cameras
                    bopts = {} if sparse is None else {
                        "points3d": (sparse[0], sparse[1]),
                        "observations": [(pid, dst.normalized_to_pixels(src.pixels_to_normalized(uv)))
                                         for (pid, uv), src, dst in zip(sparse[2], cams, bcams)]}
                    paths = write_cameras(tmp / "cameras" / fmt, bcams, fmt, image_names=(
                        [f"undistorted/{n}" for n in names] if fmt in targets else names), **bopts)
                else:
                    paths = write_cameras(tmp / "cameras" / fmt, cams, fmt, image_names=names, **opts)
                paths = list(paths) + resampled.get(fmt, [])
                written[fmt] = [str(Path(p).relative_to(tmp)) for p in paths]
            except PhotoregError as e:  # a format that cannot hold these cameras (or names): none of it is kept
                shutil.rmtree(tmp / "cameras" / fmt, ignore_errors=True)  # e.g. its resampled photos
                written[fmt] = f"not written: {e}"
                say(f"cameras/{fmt}: {written[fmt]}")
        before = project.step_record("07_export").get("summary", {}).get("cameras_digest", {})
        digests = {k: before[k] for k in others if k in before} | {
            f: cams_digest for f, w in written.items() if not isinstance(w, str)}
        return {"formats": written, "cameras_digest": digests}

    export_summary = step("07_export", step_export, fingerprint(
        inputs, root=project.root, config={**cfg_d, **cfg_export, "cams": [c.to_dict() for c in final_cams.values()]}))
    kept = _publish(project, project.step_dir("07_export") / "cameras", project.cameras_dir, keep=others)
    if kept:
        say(f"cameras/: kept {', '.join(kept)} as they were (not among the formats of this export)")
        stale = [k for k in kept if k in CAMERA_FORMATS
                 and export_summary.get("cameras_digest", {}).get(k, cams_digest) != cams_digest]
        if stale:
            log.warning("cameras/%s: written for other cameras than this registration's (an earlier run); rewrite "
                        "them with --formats %s", ", ".join(stale), ",".join(stale))

    report = {"project": str(project.root), "scan": scan_path.name,
              **({"scan_files": [f.name for f in scan_files]} if len(scan_files) > 1 else {}), "photos": len(photos),
              "matching_attribute": _attribute,
              "registered": sorted(final_cams), "skipped": skipped, "steps": {
                  "sfm": sfm_summary, "seeds": seeds_summary, "transfer": _brief(transfer_summary),
                  "control": control_summary, "adjust": _brief(adjust_summary), "direct": direct_summary,
                  "export": export_summary},
              "cameras": {n: c.to_dict() for n, c in final_cams.items()},
              "per_image": _per_image(final_cams, control, control_json, adjust_summary, direct_records,
                                      manual_control, {n: len(v[0]) for n, v in manual.items()}),
              "seconds": round(time.perf_counter() - t_all, 2), "resumed": resumed, "fingerprint": fp_prev}
    if ground_truth:
        report["ground_truth"] = evaluate_against_ground_truth(final_cams, ground_truth)
    if manual:
        _write_manual_residuals(project.report_dir / "manual_control_points.csv", final_cams, manual,
                                manual_control, manual_labels)
    else:  # an earlier run's, with points since removed
        (project.report_dir / "manual_control_points.csv").unlink(missing_ok=True)
    try:
        from ..report import write_report

        write_report(project, report, photos_dir=project.root / "photos", scan_loader=scan, control=control,
                     rejected=_manual_rejected(manual, manual_control))
    except ImportError:  # pragma: no cover
        write_json_atomic(project.report_dir / "report.json", report)
    return report


def _manual_used(uv: np.ndarray, used) -> np.ndarray:
    """Which of a photo's manual points (uv) the control step kept (``used``: its (uv, xyz) or None)."""
    kept = set() if used is None else {(float(a), float(b)) for a, b in used[0]}
    return np.array([(float(a), float(b)) in kept for a, b in uv], bool)


def _manual_rejected(manual: dict, used: dict) -> dict:
    """{photo: (uv, xyz)} of the manual points the run left out."""
    out = {}
    for name, (uv, xyz) in manual.items():
        m = ~_manual_used(uv, used.get(name))
        if m.any():
            out[name] = (uv[m], xyz[m])
    return out


def _write_manual_residuals(path: Path, cams: dict, manual: dict, used: dict, labels: dict) -> None:
    """Every manual point with its residual under the photo's final camera and whether the run used it (a point
    the pose disagrees with by more than the control threshold is left out as a wrong click). ``point`` is the
    file's name column, else ``line N`` of the file."""
    import csv
    import io

    from ..resection import reprojection_errors

    buf = io.StringIO()
    wr = csv.writer(buf, lineterminator="\n")
    wr.writerow(["photo", "file", "point", "u", "v", "X", "Y", "Z", "residual_px", "used"])
    for name in sorted(manual):
        uv, xyz = manual[name]
        cam = cams.get(name)
        e = reprojection_errors(cam, uv, xyz) if cam is not None else np.full(len(uv), np.nan)
        ok = _manual_used(uv, used.get(name))
        fname, lab = labels[name]
        for k, ((u, v), X, r) in enumerate(zip(uv, xyz, e)):
            wr.writerow([name, fname, lab[k], f"{u:.3f}", f"{v:.3f}", f"{X[0]:.6f}", f"{X[1]:.6f}", f"{X[2]:.6f}",
                         f"{r:.3f}" if np.isfinite(r) else "", int(ok[k])])
    lines = buf.getvalue().rstrip("\n").split("\n")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    tmp.write_text("\n".join(lines) + "\n")
    os.replace(tmp, path)


def _manual_control_points(project: Project, photos: list, readable: list, say) -> tuple[dict, dict, dict]:
    """``control_points/<photo>.csv`` of the readable photos, read and checked before any work:
    ({photo name: (uv, xyz)}, {photo name: (file name, point labels)}, {file name: content digest})."""
    import hashlib

    from ..formats.cameras import image_size
    from ..resection import check_control_points, read_control_points

    files = project.control_point_files(photos, say=say)
    ok = {p.name for p in readable}
    out, labels = {}, {}
    for name, f in files.items():
        if name not in ok:
            continue
        uv, xyz, lab = read_control_points(f, labels=True)
        check_control_points(uv, lab, image_size(project.root / "photos" / name), path=f, image_name=name)
        out[name] = (uv, xyz)
        labels[name] = (f.name, lab)
    digests = {f.name: hashlib.sha256(f.read_bytes()).hexdigest()[:16] for f in files.values()}
    if out:
        say(f"manual control points for {len(out)} photo{'s' if len(out) > 1 else ''}: "
            + ", ".join(f"{n} ({len(v[0])})" for n, v in out.items()))
    return out, labels, digests


def _brief(summary: dict) -> dict:
    return {k: v for k, v in summary.items() if k != "report"} | (
        {"images": summary["report"].get("images")} if isinstance(summary.get("report"), dict) else {})


def _direct_refine(project: Project, cfg: RegisterConfig, cams: dict, control: dict, scan, mesh, say,
                   progress) -> dict:
    """Direct refinement of each registered photo from its adjusted pose (updates ``cams`` in place).

    Returns per photo the :meth:`DirectResult.to_dict` record (less the camera) with ``accepted``
    (the refinement's own verdict), ``used`` (its pose replaced the adjusted one: accepted and the
    photo has fewer than ``direct_min_control`` control points within 2 px), ``control_inliers_2px``
    and ``change_deg`` / ``change_m`` (direct optimum − adjusted pose).
    """
    from ..refine import DirectConfig, refine_direct
    from ..resection import reprojection_errors

    dcfg = DirectConfig(**cfg.direct)
    names = sorted(cams) if cfg.direct_photos is None else [n for n in cfg.direct_photos if n in cams]
    out: dict = {}
    for i, name in enumerate(names):
        if progress:
            progress(i, len(names), f"direct {name}")
        cam = cams[name]
        n_ctrl = 0
        if name in control:
            e = reprojection_errors(cam, *control[name])
            n_ctrl = int((e[np.isfinite(e)] < 2.0).sum())
        try:
            img = _read_photo(project.root / "photos" / name)
            res = refine_direct(img, scan, cam, mesh=mesh, config=dcfg)
        except PhotoregError as e:
            out[name] = {"accepted": False, "used": False, "reason": str(e), "control_inliers_2px": n_ctrl}
            say(f"  direct {name}: failed ({e})")
            continue
        rec = res.to_dict()
        rec.pop("camera", None)
        rec.pop("trust", None)
        rot, ctr = res.camera.pose_error(cam)
        use = bool(res.converged and n_ctrl < cfg.direct_min_control)
        rec.update(accepted=bool(res.converged), used=use, control_inliers_2px=n_ctrl, change_deg=float(rot),
                   change_m=float(ctr), peak_z=rec.get("peak_z"))
        if use:
            cams[name] = res.camera.copy(name=cam.name)
        out[name] = rec
        say(f"  direct {name}: {res.summary()}; {'pose replaced' if use else 'adjusted pose kept'} "
            f"({n_ctrl} control points within 2 px)")
    if progress:
        progress(len(names), len(names), "")
    return out


def _per_image(final_cams, control, control_json, adjust_summary, direct_records=None, manual_control=None,
               manual_given=None) -> dict:
    out = {}
    images = (adjust_summary.get("report") or {}).get("images", {}) if isinstance(adjust_summary, dict) else {}
    for n, cam in final_cams.items():
        d: dict = {"focal_px": cam.fx, "k1": float(cam.dist[0]), "k2": float(cam.dist[1])}
        if n in control:
            from ..resection import reprojection_errors

            e = reprojection_errors(cam, *control[n])
            e = e[np.isfinite(e)]
            inl = e < 4.0  # the adjustment's outlier threshold: wrong matches it set aside are not the fit
            d["control_points"] = int(len(e))
            d["control_rmse_px"] = float(np.sqrt(np.mean(e[inl] ** 2))) if inl.any() else math.nan
            d["control_outliers"] = int((~inl).sum())
            d["control_inliers_2px"] = int((e < 2.0).sum())
        if manual_control and n in manual_control:  # the user's own check: their points under the final camera
            from ..resection import reprojection_errors

            e = reprojection_errors(cam, *manual_control[n])
            d["manual_control_points"] = int(len(e))
            d["manual_given"] = int((manual_given or {}).get(n, len(e)))
            d["manual_rmse_px"] = float(np.sqrt(np.nanmean(e ** 2))) if len(e) else math.nan
            d["manual_max_px"] = float(np.nanmax(e)) if len(e) else math.nan
        loc = control_json["located"].get(n)
        if loc:
            d["std_center_m"] = loc["std_center_m"]
            d["std_angles_deg"] = loc["std_angles_deg"]
        if n in images:
            d["adjustment"] = images[n]
        if direct_records and n in direct_records:
            r = direct_records[n]
            d["direct"] = {k: r.get(k) for k in ("accepted", "used", "reason", "score", "score_start", "peak_z",
                                                 "sharpness", "agreement_px", "std_center_m", "std_angles_deg",
                                                 "change_deg", "change_m", "time_s")}
        out[n] = d
    return out


def _control_points_for_export(names: list, cams: list, control: dict, max_px: float = 3.0):
    """The scan control points as a sparse model: (xyz (N, 3), rgb (N, 3) uint8 to be filled by
    :func:`_photo_pass`, per camera (point index, uv), what they are). A scan point seen in several photos is one point
    with a track (the same scan coordinates); an observation more than ``max_px`` from its projection by
    the final camera is left out."""
    per, all_xyz = [], []
    for n, c in zip(names, cams):
        uv, X = control.get(n, (np.zeros((0, 2)), np.zeros((0, 3))))
        uv, X = np.asarray(uv, np.float64).reshape(-1, 2), np.asarray(X, np.float64).reshape(-1, 3)
        ok = np.linalg.norm(c.project(X) - uv, axis=1) <= max_px if len(X) else np.zeros(0, bool)
        per.append((uv[ok], X[ok]))
        all_xyz.append(X[ok])
    xyz_all = np.concatenate(all_xyz) if all_xyz else np.zeros((0, 3))
    xyz, inv = np.unique(xyz_all, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    obs, start = [], 0
    for uv, X in per:
        obs.append((inv[start:start + len(X)], uv))
        start += len(X)
    return xyz, np.full((len(xyz), 3), 128, np.uint8), obs, "scan control points"


def _sfm_points_for_export(model, names: list, cams: list, max_px: float = 3.0):
    """The adjusted SfM tie points in the scan frame as a sparse model (as :func:`_control_points_for_export`):
    points seen by at least two of the exported photos within ``max_px`` of their final cameras' projections.
    Their tracks are what OpenMVS picks neighbour views from (a point seen by one photo links no pair)."""
    seen = model.all_observations()
    pid, cid, uvs = [], [], []
    for k, (n, c) in enumerate(zip(names, cams)):
        if n in seen:
            uv, idx = seen[n]
            ok = np.linalg.norm(c.project(model.points3d[idx]) - uv, axis=1) <= max_px
            pid.append(idx[ok])
            cid.append(np.full(int(ok.sum()), k))
            uvs.append(uv[ok])
    if not pid:
        return None
    pid, cid, uvs = np.concatenate(pid), np.concatenate(cid), np.concatenate(uvs)
    views = np.bincount(pid, minlength=len(model.points3d))
    keep = np.flatnonzero(views >= 2)
    if not len(keep):
        return None
    new = np.full(len(model.points3d), -1)
    new[keep] = np.arange(len(keep))
    sel = new[pid] >= 0
    obs = [(new[pid[sel & (cid == k)]], uvs[sel & (cid == k)]) for k in range(len(names))]
    return model.points3d[keep], np.asarray(model.colors, np.uint8)[keep].copy(), obs, "SfM tie points"


def _resampled_cameras(fmt: str, cams: list) -> list | None:
    """The cameras PMVS, mvs-texturing, OpenMVS and Bundler get their photos in (None: Bundler can hold the
    photos' own).

    PMVS has no lens distortion and reads its own copies of the images: the same K without distortion
    (``visualize/NNNNNNNN.jpg``, a folder PMVS2 runs on); so do mvs-texturing (``<stem>.jpg`` beside
    ``<stem>.cam``: the folder is its scene argument) and OpenMVS (``images/<name>``, named by
    ``scene.mvs``). Bundler's camera has one focal length, a centred principal point and radial k1 k2
    only: when a camera has more, every photo goes into a distortion-free camera with f = (fx + fy) / 2
    and the principal point at the image centre (``undistorted/<name>``, which ``list.txt`` names).
    """
    from ..formats.bundler import bundler_from_camera
    from ..formats.pmvs import undistorted_camera

    if fmt in ("pmvs", "mvstex", "openmvs"):  # always: none of them models lens distortion
        return [undistorted_camera(c) for c in cams]
    try:
        for c in cams:
            bundler_from_camera(c)
        return None
    except InputError:
        pass
    out = []
    for c in cams:
        f = 0.5 * (c.fx + c.fy)
        out.append(c.border_free(c.copy(fx=f, fy=f, cx=(c.width - 1) / 2.0, cy=(c.height - 1) / 2.0,
                                        dist=np.zeros(5))))
    return out


def _photo_pass(folder: Path, names: list, cams: list, sparse, targets: dict, photos: Path,
                say) -> dict[str, list[Path]]:
    """Read each photo once: the colours of the sparse points (filled in ``sparse[1]``, the mean of the
    photos' pixels at their observations) and the photos (taken by ``cams``) resampled into the cameras
    of ``targets`` ({format: cameras}).
    Returns the image files written per format."""
    import cv2

    from ..formats import read_image
    from ..formats.cameras import atomic_write

    written: dict[str, list[Path]] = {f: [] for f in targets}
    if sparse is None and not targets:
        return written
    where = {"pmvs": "visualize/", "mvstex": "<stem>.jpg beside <stem>.cam", "openmvs": "images/"}
    for f in targets:
        say(f"cameras/{f}: resampling {len(names)} photos into cameras {f} can hold "
            f"({where.get(f, 'undistorted/')})")
    col_sum = np.zeros((len(sparse[0]) if sparse is not None else 0, 3))
    col_n = np.zeros(len(col_sum))
    for i, n in enumerate(names):
        if not targets and not len(sparse[2][i][0]):
            continue
        img = read_image(photos / n, "photo", cv2.IMREAD_COLOR)
        if sparse is not None and len(sparse[2][i][0]):
            pid, uv = sparse[2][i]
            h, w = img.shape[:2]
            px = np.clip(np.rint(uv).astype(np.int64), 0, [w - 1, h - 1])
            np.add.at(col_sum, pid, img[px[:, 1], px[:, 0], ::-1].astype(np.float64))
            np.add.at(col_n, pid, 1.0)
        for f, tcams in targets.items():
            sub = {"pmvs": f"visualize/{i:08d}.jpg", "mvstex": f"{Path(n).stem}.jpg", "openmvs": f"images/{n}"}.get(
                f, f"undistorted/{n}")
            path = folder / f / sub
            ok, buf = cv2.imencode(".jpg", cams[i].undistort_image(img, tcams[i]), [cv2.IMWRITE_JPEG_QUALITY, 95])
            if not ok:
                raise InputError("cannot encode the resampled photo", path=path)
            path.parent.mkdir(parents=True, exist_ok=True)
            written[f].append(atomic_write(path, buf.tobytes()))
    if sparse is not None and len(col_n):
        rgb = np.clip(np.rint(col_sum / np.maximum(col_n, 1)[:, None]), 0, 255).astype(np.uint8)
        sparse[1][:] = np.where((col_n > 0)[:, None], rgb, 128)
    return written


def _publish(project: Project, src: Path, dst: Path, keep: list[str] = ()) -> list[str]:
    """Copy the exported camera files into PROJECT/cameras (replacing the previous ones atomically). The entries
    of the previous folder named in ``keep`` (formats not exported this time, a user's files) are carried across
    the swap; returns those that were."""
    if not src.is_dir():
        return []
    for stale in [*dst.parent.glob(f".{dst.name}.tmp*"), *dst.parent.glob(f".{dst.name}.old*")]:
        shutil.rmtree(stale, ignore_errors=True)  # left by a run that was killed or failed here
    tmp = dst.with_name(f".{dst.name}.tmp{os.getpid()}")
    def link_or_copy(a, b):  # the step's files stay in work/: hard links cost no space (resampled photos)
        try:
            os.link(a, b)
        except OSError:
            shutil.copy2(a, b)

    kept = []
    try:
        shutil.copytree(src, tmp, copy_function=link_or_copy)
        for name in keep:  # hard links too: the previous folder stays whole until the swap
            old_entry = dst / name
            if (tmp / name).exists() or not (old_entry.exists() or old_entry.is_symlink()):
                continue
            if old_entry.is_dir() and not old_entry.is_symlink():
                shutil.copytree(old_entry, tmp / name, symlinks=True, copy_function=link_or_copy)
            else:
                shutil.copy2(old_entry, tmp / name, follow_symlinks=False)
            kept.append(name)
        if dst.exists():
            old = dst.with_name(f".{dst.name}.old{os.getpid()}")
            os.replace(dst, old)
            try:
                os.replace(tmp, dst)
            except OSError:
                os.replace(old, dst)  # the previous cameras stay
                raise
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, dst)
    except OSError as e:
        shutil.rmtree(tmp, ignore_errors=True)
        raise InputError(f"cannot replace the camera files: {e.strerror or e} (the step's files are in {src})",
                         path=dst) from None
    return kept


def reference_cameras(path, project: Project, say=None) -> dict[str, Camera]:
    """Reference cameras for ``register --reference``: {photo file name: Camera}.

    ``path``: any camera file or folder :func:`~photoreg.formats.cameras.read_posed_cameras` reads (our
    camera JSON or a synthetic ``ground_truth.json``, COLMAP, Metashape XML, Bundler, OpenMVS, ...), in
    the scan's frame. A camera answers to its name, its file name and its stem; cameras that match no
    photo of the project are named (``say``), and none matching is an error.
    """
    from ..formats.cameras import read_posed_cameras

    path = Path(path)
    photos = [p.name for p in project.photos()]
    by_key: dict[str, str] = {}
    for n in photos:
        for k in (n, Path(n).stem):
            by_key.setdefault(k, n)
    out: dict[str, Camera] = {}
    unmatched = []
    for c in read_posed_cameras(path, image_dir=project.root / "photos"):
        n = next((by_key[k] for k in (c.name, Path(c.name).name, Path(c.name).stem) if k in by_key), None)
        if n is None:
            unmatched.append(c.name)
        else:
            out[n] = c
    if not out:
        raise InputError(f"none of its {len(unmatched)} cameras names a photo of {project.root / 'photos'} "
                         f"(first: {', '.join(unmatched[:3]) or 'none'})", path=path, field="camera names")
    if unmatched and say is not None:
        say(f"reference {path.name}: {len(unmatched)} camera(s) match no photo and are not compared: "
            + ", ".join(unmatched[:5]) + (" …" if len(unmatched) > 5 else ""))
    return out


def run_time_text(report: dict) -> str:
    """How long the run of ``report`` took, for ``registered N of M photos …``: "in 3.9 s", or where steps were
    resumed from an earlier run "(this run: 3.9 s; steps resumed: 01_sfm, …)", which is not the registration's
    time."""
    resumed = report.get("resumed") or []
    if not resumed:
        return f"in {report.get('seconds')} s"
    return f"(this run: {report.get('seconds')} s; steps resumed: {', '.join(resumed)})"


def ground_truth_lines(ev: dict, skipped: dict) -> list[str]:
    """The per-photo and median errors of :func:`evaluate_against_ground_truth`, as lines to print."""
    lines = [f"registered {ev['registered']} of {ev['total']} photos"]
    for n, r in sorted(ev["per_image"].items()):
        if r is None:
            lines.append(f"  {n}: not registered ({skipped.get(n, '')})")
        else:
            lines.append(f"  {n}: rotation {r['rotation_deg']:.4f}°, centre {r['centre_m'] * 1000:.2f} mm, "
                         f"focal {r['focal_rel'] * 100:.3f} %, k1 {r['k1_rel'] * 100:.1f} %")
    m = ev["median"]
    if m:
        lines.append(f"median: rotation {m['rotation_deg']:.4f}°, centre {m['centre_m'] * 1000:.2f} mm, "
                     f"focal {m['focal_rel'] * 100:.3f} %, k1 {m['k1_rel'] * 100:.1f} %")
    return lines


def evaluate_against_ground_truth(cameras: dict[str, Camera], gt: dict[str, Camera]) -> dict:
    """Per-photo and median rotation (°) / centre (m) / focal (relative) / k1 (relative) errors."""
    rows = {}
    for n, g in gt.items():
        c = cameras.get(n)
        if c is None:
            rows[n] = None
            continue
        rot, cen = c.pose_error(g)
        rows[n] = {"rotation_deg": rot, "centre_m": cen, "focal_rel": abs(c.fx - g.fx) / g.fx,
                   "k1_rel": abs(c.dist[0] - g.dist[0]) / max(abs(g.dist[0]), 1e-12)}
    ok = [r for r in rows.values() if r]
    med = {k: float(np.median([r[k] for r in ok])) for k in ("rotation_deg", "centre_m", "focal_rel", "k1_rel")} \
        if ok else {}
    return {"per_image": rows, "median": med, "registered": len(ok), "total": len(gt)}

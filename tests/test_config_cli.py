"""Configuration validation and the CLI's error behaviour."""

from __future__ import annotations

import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

from photoreg.config import from_dict, load_toml
from photoreg.errors import ConfigError, InputError


@dataclass
class _Opts:
    levels: int = 2
    threshold: float = 1.0
    mode: str = "auto"


def test_config_unknown_key_lists_valid_keys(tmp_path):
    p = tmp_path / "c.toml"
    p.write_text("[match]\nlevels = 3\nthreshold = 2\nlevles = 1\n")
    data = load_toml(p)
    with pytest.raises(ConfigError) as e:
        from_dict(_Opts, data["match"], source=p, prefix="match")
    msg = str(e.value)
    assert "levles" in msg and "levels, threshold, mode" in msg and "c.toml" in msg
    ok = from_dict(_Opts, {"levels": 3, "threshold": 2})
    assert ok.threshold == 2.0 and isinstance(ok.threshold, float)
    with pytest.raises(ConfigError, match="expected int"):
        from_dict(_Opts, {"levels": "two"})


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "photoreg", *args], capture_output=True, text=True, timeout=120)


def test_cli_help_lists_commands():
    r = _cli("--help")
    assert r.returncode == 0
    for name in ("info", "demo"):
        assert name in r.stdout


def test_cli_without_a_command_exits_2_and_demo_help_says_what_it_runs():
    """Bare ``photoreg`` printed the help and exited 0; argparse's convention for a missing argument is the usage
    on stderr and status 2. ``demo --help`` said it runs 'every step': it runs register, not texture."""
    r = _cli()
    assert r.returncode == 2 and r.stdout == "", (r.returncode, r.stdout)
    assert r.stderr.startswith("usage: photoreg") and "register" in r.stderr and "choose a COMMAND" in r.stderr
    r = _cli("demo", "--help")
    text = " ".join(r.stdout.split())  # as argparse wrapped it
    assert r.returncode == 0 and "every step" not in text and "run register on it (not texture)" in text, text


def test_cli_bad_input_exits_2_without_traceback(tmp_path):
    bad = tmp_path / "broken.e57"
    bad.write_bytes(b"not an e57 file at all")
    r = _cli("info", str(bad))
    assert r.returncode == 2
    assert "broken.e57" in r.stderr
    assert "Traceback" not in r.stderr
    r = _cli("--debug", "info", str(bad))
    assert "Traceback" in r.stderr


def test_cli_info_mesh(tmp_path):
    import numpy as np

    from photoreg.mesh import Mesh, write_mesh

    p = tmp_path / "tri.ply"
    write_mesh(p, Mesh(np.eye(3), [[0, 1, 2]]))
    r = _cli("info", str(p))
    assert r.returncode == 0, r.stderr
    assert "faces: 1" in r.stdout and "vertices: 3" in r.stdout


def test_cli_info_camera_files(tmp_path, shared_data):
    """Camera files of every kind locate --init takes: ours (a missing or malformed field named), Strecha
    ``.camera``, KITTI ``calib/*.txt``."""
    import json

    good = {"width": 640, "height": 480, "fx": 500.0, "fy": 500.0, "cx": 320.0, "cy": 240.0, "name": "c0"}
    for name, d, want in (("nofx", {k: v for k, v in good.items() if k != "fx"}, "[fx] camera entry lacks field"),
                          ("badR", good | {"R": [[1, 0], [0, 1]]}, "[R] expected a 3×3 rotation matrix"),
                          ("badw", good | {"width": "wide"}, "[width] expected a whole number of pixels")):
        p = tmp_path / f"{name}.json"
        p.write_text(json.dumps(d))
        r = _cli("info", str(p))
        assert r.returncode == 2 and want in r.stderr and p.name in r.stderr, r.stderr
    p = tmp_path / "ok.json"
    p.write_text(json.dumps({"camera": good}))
    r = _cli("info", str(p))
    assert r.returncode == 0 and "type: cameras" in r.stdout and "c0: 640×480" in r.stdout, r.stdout + r.stderr
    for f, size in ((shared_data / "sfm/strecha/fountain-P11/gt_dense_cameras/0000.jpg.camera", "3072×2048"),
                    (shared_data / "lidar_camera/kitti/calib/000000.txt", "1224×370")):
        if not f.is_file():
            continue
        r = _cli("info", str(f))
        assert r.returncode == 0 and "type: cameras" in r.stdout and size in r.stdout, r.stdout + r.stderr


def test_cli_info_prints_each_scan_field_on_its_own_line(shared_data):
    """Not a raw dict; georeferenced bounds keep their millimetres (PDAL's PTX: x ≈ 6.4e5 m)."""
    f = shared_data / "scans/ptx/1.2-with-color.ptx"
    if not f.is_file():
        pytest.skip(f"{f} not found")
    r = _cli("info", str(f))
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    assert "  scan 0:" in lines and "    grid: [71, 15]" in lines and "{" not in r.stdout, r.stdout
    lo = next(ln for ln in lines if ln.startswith("    bounds_min: "))
    x = float(lo.split("[")[1].split(",")[0])
    from photoreg.formats import load_scan

    assert abs(x - load_scan(f).bounds()[0][0]) < 5e-4, (lo, r.stdout)


def test_cli_info_lists_embedded_e57_images(shared_data):
    f = shared_data / "scans/e57/self/PinholeImageWithDistortionParameters.e57"  # images2D only, no points
    if not f.is_file():
        pytest.skip(f"{f} not found")
    r = _cli("info", str(f))
    assert r.returncode == 0 and "scans: 0" in r.stdout and r.stdout.count("pinhole") == 3, r.stdout + r.stderr


def test_cli_info_refuses_scan_files_without_points(tmp_path, shared_data):
    """A PLY whose vertex element has 0 rows, a PTS with a header only, libE57Format's ZeroPoints.e57 (one scan
    of 0 points) and empty.e57 (no data3D) exit 2 naming the file and saying it holds no points; an E57 with
    embedded images only is still described (test above)."""
    ply = tmp_path / "nothing.ply"
    ply.write_text("ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\nproperty float y\n"
                   "property float z\nend_header\n")
    pts = tmp_path / "nothing.pts"
    pts.write_text("# x y z intensity\n")
    files = [ply, pts] + [f for f in (shared_data / "scans/e57/self/ZeroPoints.e57",
                                      shared_data / "scans/e57/self/empty.e57") if f.is_file()]
    for f in files:
        r = _cli("info", str(f))
        assert r.returncode == 2 and str(f) in r.stderr and "holds no points" in r.stderr, (f, r.stdout, r.stderr)
        assert "Traceback" not in r.stderr and "type: scan" not in r.stdout


def test_cli_info_says_a_text_file_nothing_reads_is_no_recognised_format(shared_data):
    """Strecha's K.txt (3×3 intrinsics) was described as 'type: scan, points: 3'; Middlebury's templeSR_par.txt
    failed with the PTS reader's 'line 2: expected numbers'."""
    for f in (shared_data / "sfm/strecha/fountain-P11/images/K.txt",
              shared_data / "sfm/middlebury/templeSparseRing/templeSR_par.txt"):
        r = _cli("info", str(f))
        assert r.returncode == 2 and f"{f}: not a recognised scan, camera or mesh format" in r.stderr, r.stderr
        assert "type: scan" not in r.stdout and "line 2" not in r.stderr and "Traceback" not in r.stderr


def test_shipped_configs_are_valid():
    from pathlib import Path

    from photoreg.pipeline.register import RegisterConfig
    from photoreg.sfm import SfMConfig

    files = sorted((Path(__file__).resolve().parents[1] / "configs").glob("*.toml"))
    assert files
    for f in files:
        d = load_toml(f)
        cfg = from_dict(RegisterConfig, {**d.get("register", {}), "sfm": d.get("sfm", {})}, source=f)
        SfMConfig(**cfg.sfm)


def test_truncated_images_are_refused_and_real_ones_are_not(tmp_path, shared_data):
    """OpenCV decodes a cut-off JPEG into a grey lower part with only a libjpeg warning; read_image refuses it,
    naming the file. None of the real JPEG / PNG files of the shared data (Strecha, Sceaux, PMVS, KITTI, ...)
    is flagged."""
    import cv2
    import numpy as np

    from photoreg.errors import InputError
    from photoreg.formats import image_problem, read_image

    img = (np.random.default_rng(0).integers(0, 255, (120, 160, 3))).astype(np.uint8)
    for suf in (".jpg", ".png"):
        ok, buf = cv2.imencode(suf, img)
        data = buf.tobytes()
        good = tmp_path / f"good{suf}"
        good.write_bytes(data + (b"trailer" if suf == ".jpg" else b""))
        assert read_image(good).shape == img.shape
        cut = tmp_path / f"cut{suf}"
        cut.write_bytes(data[: len(data) * 2 // 3])
        with pytest.raises(InputError, match=f"truncated.*|{cut.name}") as e:
            read_image(cut, "photo")
        assert cut.name in str(e.value) and "truncated" in str(e.value)
    real = [p for ext in ("*.jpg", "*.JPG", "*.png") for p in shared_data.rglob(ext)] if shared_data.is_dir() else []
    flagged = [p for p in real if image_problem(p.read_bytes())]
    assert not flagged, flagged[:5]


def test_exif_orientation_is_not_applied_by_any_reader_of_a_photo(tmp_path):
    """pycolmap reads a photo's stored pixels, but OpenCV turned a photo with EXIF Orientation 6/8 for every flag
    but IMREAD_UNCHANGED: SfM saw a 60×40 image where locate (IMREAD_COLOR), the registration's readability
    check and the report's overlays saw it 40×60. The one reader now returns the stored pixels whatever the flags,
    the tag is read (JPEG APP1 and TIFF) and register says which photo carries one."""
    import cv2
    import numpy as np

    Image = pytest.importorskip("PIL.Image")
    from photoreg.formats import exif_orientation, read_image
    from photoreg.pipeline.register import _note_orientation
    from photoreg.sfm import _prepare_images, _thumbnail

    a = np.zeros((40, 60, 3), np.uint8)
    a[:10, :20] = 255
    im = Image.fromarray(a)
    jpg, tif, plain = tmp_path / "IMG_6.jpg", tmp_path / "IMG_8.tif", tmp_path / "plain.jpg"
    ex = im.getexif()
    ex[0x0112] = 6
    im.save(jpg, exif=ex.tobytes())
    im.save(tif, tiffinfo={274: 8})
    im.save(plain)
    assert [exif_orientation(p.read_bytes()) for p in (jpg, tif, plain)] == [6, 8, 1]
    assert exif_orientation(b"") == 1 and exif_orientation(b"\xff\xd8\xff\xe1\x00") == 1
    for p in (jpg, tif):
        for flags, shape in ((None, (40, 60, 3)), (cv2.IMREAD_UNCHANGED, (40, 60, 3)), (cv2.IMREAD_COLOR, (40, 60, 3)),
                             (cv2.IMREAD_GRAYSCALE, (40, 60)), (cv2.IMREAD_REDUCED_GRAYSCALE_2, (20, 30))):
            assert read_image(p, "photo", flags).shape == shape, (p.name, flags)
        assert _thumbnail(p).shape == (40, 60)
    rng = np.random.default_rng(0)
    px = rng.integers(0, 255, (4, 6, 3)).astype(np.uint8)
    for o in range(1, 9):  # OpenCV's TIFF decoder applies every orientation whatever the flags: undone
        Image.fromarray(px).save(tmp_path / "t.tif", tiffinfo={274: o})
        assert np.array_equal(read_image(tmp_path / "t.tif")[:, :, ::-1], px), o
    # the SfM images: cv2.imread refused a turned TIFF ("cannot read the image"), stopping SfM
    (ph,) = _prepare_images([tif], tmp_path / "images", None, 95, None)
    assert (ph.width, ph.height) == (60, 40)
    said = []
    for p in (jpg, tif, plain):
        _note_orientation(p, said.append)
    assert len(said) == 2 and said[0].startswith("IMG_6.jpg: EXIF Orientation 6") and "IMG_8.tif" in said[1], said


def test_empty_image_files_are_refused_by_the_one_reader(tmp_path, shared_data):
    """A 0-byte image was an OpenCV assertion traceback (``!buf.empty()`` in imdecode) in every command; now the
    one reader refuses it naming the file, commands exit 2 leaving no output, and ``register`` skips it as it
    skips an undecodable photo."""
    import cv2
    import numpy as np

    from photoreg.errors import InputError
    from photoreg.formats import read_image

    empty = tmp_path / "empty.png"
    empty.write_bytes(b"")
    with pytest.raises(InputError, match="empty") as e:
        read_image(empty, "photo")
    assert e.value.path == str(empty) and "empty.png" in str(e.value)
    good = tmp_path / "good.png"
    cv2.imwrite(str(good), np.zeros((32, 32, 3), np.uint8))
    r = _cli("match", str(empty), str(good), "--out", str(tmp_path / "m"))
    assert r.returncode == 2 and "empty.png" in r.stderr and "file is empty" in r.stderr, r.stderr
    assert "Traceback" not in r.stderr and not (tmp_path / "m").exists()
    proj = tmp_path / "p"
    (proj / "photos").mkdir(parents=True)
    (proj / "scan").mkdir()
    import shutil

    shutil.copy(shared_data / "scans" / "ptx" / "no-color.ptx", proj / "scan")
    (proj / "photos" / "IMG_0001.jpg").write_bytes(b"")
    (proj / "photos" / "IMG_0002.jpg").write_bytes(b"not an image")
    r = _cli("register", str(proj))
    assert r.returncode == 2 and "none of the photos can be read" in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert "skipping IMG_0001.jpg: unreadable image file: photo: the file is empty" in r.stdout, r.stdout
    assert "skipping IMG_0002.jpg: unreadable image file" in r.stdout, r.stdout


def test_a_folder_given_for_a_file_and_a_file_for_a_folder_are_named_as_such(tmp_path):
    """They said 'image A not found', 'project folder not found', 'image folder not found'; ``demo`` into a file
    was a raw '[Errno 20] Not a directory' after the scene was made."""
    import cv2
    import numpy as np

    good = tmp_path / "good.png"
    cv2.imwrite(str(good), np.zeros((32, 32, 3), np.uint8))
    a_file = tmp_path / "afile"
    a_file.write_text("x\n")
    r = _cli("match", str(tmp_path), str(good), "--out", str(tmp_path / "m"))
    assert r.returncode == 2 and f"{tmp_path}: image A is a folder, not an image file" in r.stderr, r.stderr
    assert not (tmp_path / "m").exists()
    for cmd in ("register", "wall", "texture"):
        r = _cli(cmd, str(a_file))
        assert r.returncode == 2 and f"{a_file}: is a file, where the project folder was expected" in r.stderr, \
            (cmd, r.stderr)
    r = _cli("texture", "--mesh", str(a_file), "--cameras", str(a_file), "--images", str(good),
             "--out", str(tmp_path / "t"))
    assert r.returncode == 2 and f"{good}: [--images] is a file, where the image folder was expected" in r.stderr, \
        r.stderr
    assert not (tmp_path / "t").exists()
    r = _cli("demo", "--quick", str(a_file / "sub"))
    assert r.returncode == 2 and f"{a_file}: [DIR] exists and is not a folder" in r.stderr, r.stderr
    assert "making the synthetic grotto" not in r.stdout and "Traceback" not in r.stderr


def test_demo_photo_count_is_checked_and_an_existing_grotto_made_otherwise_is_said(tmp_path):
    """``demo --photos 0`` made one photo and ``-3`` went on; a folder with a grotto made with another count was
    reused without a word about it."""
    import json

    r = _cli("demo", "--photos", "0", str(tmp_path / "d"))
    assert r.returncode == 2 and "--photos: must be an integer ≥ 2, got '0'" in r.stderr, r.stderr
    assert not (tmp_path / "d").exists()
    d = tmp_path / "old"
    d.mkdir()
    (d / "ground_truth.json").write_text(json.dumps({"seed": 0, "cameras": [], "meta": {"n_photos": 5}}))
    r = _cli("demo", "--photos", "7", str(d))  # then register says the folder has no scan
    assert f"using the grotto already in {d}, made with photos 5 (asked 7)" in r.stdout, r.stdout
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr


def test_configs_shipped_are_valid_and_default_toml_holds_the_defaults():
    """configs/default.toml is documented as the defaults: its [register] formats had lost openmvs, so a user who
    started from it got no OpenMVS scene. Every shipped preset must also pass the project reader's checks."""
    import importlib

    from photoreg.pipeline import PROJECT_TABLES, read_project_config

    root = Path(__file__).resolve().parents[1] / "configs"
    presets = sorted(root.glob("*.toml"))
    assert len(presets) >= 2
    for f in presets:
        read_project_config(f)
    for table, values in read_project_config(root / "default.toml").items():
        mod, cls = PROJECT_TABLES[table]
        defaults = getattr(importlib.import_module(mod), cls)()
        for key, value in values.items():
            d = getattr(defaults, key)
            assert (list(d) if isinstance(d, tuple) else d) == value, (table, key, value, d)


def test_photos_in_sub_folders_are_named_not_silently_passed_over(tmp_path, caplog):
    """A user who sorted photos into photos/day1/ got them left out without a word (only photos/ is read)."""
    import logging

    import cv2
    import numpy as np

    from photoreg.pipeline import Project

    (tmp_path / "photos" / "day1").mkdir(parents=True)
    cv2.imwrite(str(tmp_path / "photos" / "day1" / "IMG_2.jpg"), np.zeros((8, 8, 3), np.uint8))
    with pytest.raises(InputError, match="sub-folders day1 hold some"):
        Project(tmp_path).photos()
    cv2.imwrite(str(tmp_path / "photos" / "IMG_1.jpg"), np.zeros((8, 8, 3), np.uint8))
    with caplog.at_level(logging.WARNING):
        assert [p.name for p in Project(tmp_path).photos()] == ["IMG_1.jpg"]
    assert "photos in the sub-folder(s) day1 are not used" in caplog.text


def test_cli_info_reads_camera_folders_and_glb(tmp_path):
    import numpy as np

    from photoreg.camera import Camera
    from photoreg.formats.cameras import write_cameras
    from photoreg.mesh import Mesh
    from photoreg.texture import export_glb

    cams = [Camera(640, 480, 500.0, 500.0, 320.0, 240.0, t=np.array([0.0, 0, i]), name=f"IMG_{i}.jpg")
            for i in range(2)]
    write_cameras(tmp_path / "colmap", cams, "colmap")
    bundle = write_cameras(tmp_path / "bundler", cams, "bundler", strict=False)[0]
    for p, want in ((tmp_path / "colmap", "format: colmap"), (tmp_path / "colmap" / "images.txt", "count: 2"),
                    (bundle, "format: bundler")):
        r = _cli("info", str(p))
        assert r.returncode == 0 and "type: cameras" in r.stdout and want in r.stdout, r.stdout + r.stderr
    m = Mesh(np.eye(3), [[0, 1, 2]])
    m.uvs = np.array([[0.0, 0], [1, 0], [0, 1]])
    m.face_uvs = np.array([[0, 1, 2]])
    m.textures = [np.full((8, 8, 3), 200, np.uint8)]
    export_glb(m, tmp_path / "m.glb")
    r = _cli("info", str(tmp_path / "m.glb"))
    assert r.returncode == 0 and "type: mesh" in r.stdout and "triangles: 1" in r.stdout, r.stdout + r.stderr


@pytest.mark.parametrize("toml, want", [
    ("[sfm]\nfoo = 1\n", "[sfm.foo] unknown key"),
    ("register = 5\n", "[register] must be a table"),
    ('[sfm]\nfeatures = "banana"\n', "[sfm.features] 'banana' is not one of"),
    ('[register]\nattribute = "banana"\n', "[register.attribute]"),
    ("[register]\nmax_control = -5\n", "[register.max_control]"),
    ("[register]\nseeds = 0\n", "[register.seeds]"),
    ('[texture]\nselection = "bogus"\n', "[texture.selection] 'bogus' is not one of"),  # [texture] was not read
    ("[texture]\nfoo = 1\n", "[texture.foo] unknown key"),
    ("[pmvs]\nfoo = 1\n", "[pmvs] the pmvs command reads no project file"),
    ("[register]\nformats = [[1]]\n", "[register.formats[0]] expected str"),  # TypeError unhashable
    ("[register]\nseeds = true\n", "[register.seeds] expected an integer, got the boolean"),  # ran with 1 seed
    ('[register]\ndirect = {max_rounds = "x"}\n', "[register.direct.max_rounds] expected int"),  # ran
])
def test_register_config_errors_name_the_file_and_key_before_any_work(tmp_path, toml, want):
    """They were tracebacks ([sfm] unknown key, a non-table), or an SfM failure after the photos were read
    (an [sfm] value: the run then went on photo by photo), or lacked the file."""
    proj = tmp_path / "p"
    (proj / "photos").mkdir(parents=True)
    (proj / "photoreg.toml").write_text(toml)
    r = _cli("register", str(proj))
    assert r.returncode == 2 and want in r.stderr and "photoreg.toml" in r.stderr, r.stderr
    assert "Traceback" not in r.stderr


def test_register_names_a_damaged_scan_file_before_sfm_whichever_of_several_it_is(tmp_path, shared_data):
    """Every file of scan/ is checked before any work (several are merged, one per station): a damaged one is named
    whether it comes first or not."""
    proj = tmp_path / "p"
    (proj / "photos").mkdir(parents=True)
    (proj / "scan").mkdir()
    (proj / "scan" / "a.ptx").write_text("hello\n")
    import cv2
    import numpy as np

    cv2.imwrite(str(proj / "photos" / "IMG_0001.jpg"), np.zeros((64, 64, 3), np.uint8))
    r = _cli("register", str(proj))
    assert r.returncode == 2 and "a.ptx" in r.stderr and "PTX header" in r.stderr, r.stderr
    assert "structure from motion" not in r.stdout
    (proj / "scan" / "b.xyz").write_text("1 2 3\n4 5 6\n7 8 10\n")  # a good second file
    r = _cli("register", "-q", str(proj))  # the flags also work after the subcommand
    assert r.returncode == 2 and "a.ptx" in r.stderr and "PTX header" in r.stderr, r.stderr
    (proj / "scan" / "a.ptx").rename(proj / "scan" / "c.ptx")  # now after the good one
    r = _cli("register", "-q", str(proj))
    assert r.returncode == 2 and "c.ptx" in r.stderr and "PTX header" in r.stderr, r.stderr
    assert "structure from motion" not in r.stdout


def test_project_scan_is_any_file_the_scan_readers_take(tmp_path, shared_data):
    """A KITTI velodyne .bin (KITTI, CC BY-NC-SA 3.0) or a PDAL PTS renamed .txt in scan/ was refused ("project has
    no scan") though info/render/load_scan read them; a README.txt beside the scan is not a second scan file, two
    point files are (and are merged)."""
    import shutil

    from photoreg.formats import load_scan
    from photoreg.pipeline import Project

    velo = shared_data / "lidar_camera/kitti/velodyne/000000.bin"
    pts = shared_data / "scans/pts/test.pts"
    proj = Project(tmp_path / "p")
    (proj.root / "scan").mkdir(parents=True)
    shutil.copy(velo, proj.root / "scan" / "000000.bin")
    (proj.root / "scan" / "README.txt").write_text("Velodyne HDL-64, frame 0 of the KITTI object set.\n")
    assert proj.scan_path() == proj.root / "scan" / "000000.bin"
    assert len(load_scan(proj.scan_path())) == velo.stat().st_size // 16  # float32 x, y, z, reflectance
    (proj.root / "scan" / "000000.bin").unlink()
    shutil.copy(pts, proj.root / "scan" / "site.txt")
    assert proj.scan_path() == proj.root / "scan" / "site.txt"
    assert len(load_scan(proj.scan_path())) == len(load_scan(pts)) > 0
    shutil.copy(velo, proj.root / "scan" / "000000.bin")
    said = []
    assert proj.scan_path(said.append) == proj.root / "scan"
    assert said and said[0].startswith("scan/ holds 2 scan files (000000.bin, site.txt): merged")
    assert [f.name for f in proj.scan_files()] == ["000000.bin", "site.txt"]
    assert len(load_scan(proj.scan_path())) == velo.stat().st_size // 16 + len(load_scan(pts))
    for f in ("000000.bin", "site.txt"):
        (proj.root / "scan" / f).unlink()
    with pytest.raises(InputError, match=r"project has no scan .*'\.bin'"):
        proj.scan_path()  # README.txt alone is no scan


def test_project_scan_of_several_station_files_and_the_register_fingerprint(tmp_path):
    """scan/ with one file per station: scan_path() is scan/ itself and load_scan merges the files; register's input
    fingerprint covers every file, so adding a station or rewriting one in place runs the steps again (the folder's
    path and times alone would not show an in-place rewrite); a damaged file among them is named."""
    import os

    from photoreg.formats import load_scan
    from photoreg.pipeline import Project, fingerprint
    from photoreg.pipeline.register import input_files

    proj = Project(tmp_path / "p")
    scan = proj.root / "scan"
    scan.mkdir(parents=True)
    photo = proj.root / "photos" / "IMG_0001.jpg"
    photo.parent.mkdir()
    photo.write_bytes(b"\xff\xd8")
    (scan / "st01.xyz").write_text("412345.125 5412345.5 312.25\n412346.125 5412345.5 312.25\n")
    (scan / "st02.xyz").write_text("412345.125 5412346.5 312.25\n")
    assert proj.scan_path() == scan
    assert [f.name for f in proj.scan_files()] == ["st01.xyz", "st02.xyz"]
    merged = load_scan(proj.scan_path())
    assert len(merged) == 3 and merged.xyz[2].tolist() == [412345.125, 5412346.5, 312.25]

    def fp():
        return fingerprint(input_files([photo], proj.scan_files(), proj.mesh_path()), root=proj.root)

    fp0 = fp()
    assert fp() == fp0
    (scan / "st03.xyz").write_text("412347.125 5412346.5 312.25\n")
    fp1 = fp()
    assert fp1 != fp0
    st = (scan / "st02.xyz").stat()
    dir_times = (scan.stat().st_atime_ns, scan.stat().st_mtime_ns)
    (scan / "st02.xyz").write_text("412345.125 5412346.5 312.75\n")  # replaced in place: same size, new time
    os.utime(scan / "st02.xyz", ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000_000))
    os.utime(scan, ns=dir_times)
    assert (scan / "st02.xyz").stat().st_size == st.st_size and fp() != fp1
    (scan / "st04.e57").write_text("not an e57")
    with pytest.raises(InputError, match=r"st04\.e57.*does not start with the E57"):
        proj.scan_path()


def test_register_reads_a_truncated_scan_and_a_broken_mesh_before_sfm(tmp_path):
    """Both passed the format check and were read after structure from motion (minutes on a real project)."""
    import cv2
    import numpy as np

    from photoreg.mesh import Mesh, write_mesh
    from photoreg.scan import Scan
    from photoreg.synthetic import write_scan_file

    proj = tmp_path / "p"
    (proj / "photos").mkdir(parents=True)
    (proj / "scan").mkdir()
    for n in ("a.png", "b.png"):
        cv2.imwrite(str(proj / "photos" / n), np.zeros((64, 64, 3), np.uint8))
    rng = np.random.default_rng(0)
    write_scan_file(proj / "scan" / "scan.ply", Scan(rng.uniform(0, 1, (2000, 3)), rng.uniform(0, 1, 2000)))
    data = (proj / "scan" / "scan.ply").read_bytes()
    good_scan = data
    (proj / "scan" / "scan.ply").write_bytes(data[:len(data) // 2])  # a copy cut off half-way
    r = _cli("register", str(proj))
    assert r.returncode == 2 and "scan.ply" in r.stderr and "end-of-file" in r.stderr, r.stderr
    assert "Traceback" not in r.stderr and "structure from motion" not in r.stdout, r.stdout
    assert not (proj / "work" / "01_sfm").exists()
    (proj / "scan" / "scan.ply").write_bytes(good_scan)
    (proj / "mesh").mkdir()
    write_mesh(proj / "mesh" / "m.ply", Mesh(rng.uniform(0, 1, (300, 3)), rng.integers(0, 300, (500, 3))))
    data = (proj / "mesh" / "m.ply").read_bytes()
    (proj / "mesh" / "m.ply").write_bytes(data[:len(data) // 2])
    r = _cli("register", str(proj))
    assert r.returncode == 2 and "m.ply" in r.stderr and "cannot parse PLY" in r.stderr, r.stderr
    assert "Traceback" not in r.stderr and "structure from motion" not in r.stdout, r.stdout
    assert not (proj / "work" / "01_sfm").exists()


def test_register_refuses_a_scan_of_no_points_before_sfm(tmp_path, shared_data):
    """libE57Format's ZeroPoints.e57 (one scan of 0 points) passed every check and register ran structure from
    motion, then failed with 'the scan has neither usable intensity nor colour' (exit 3); it is bad input, said
    before any work with info's message."""
    import shutil

    import cv2
    import numpy as np

    zero = shared_data / "scans/e57/self/ZeroPoints.e57"
    proj = tmp_path / "p"
    (proj / "photos").mkdir(parents=True)
    (proj / "scan").mkdir()
    shutil.copy(zero, proj / "scan" / "ZeroPoints.e57")
    for n in ("a.png", "b.png"):
        cv2.imwrite(str(proj / "photos" / n), np.zeros((64, 64, 3), np.uint8))
    r = _cli("register", str(proj))
    assert r.returncode == 2 and "ZeroPoints.e57: [points] the file holds no points (1 scan(s) of 0 points)" \
        in r.stderr, (r.stdout, r.stderr)
    assert "Traceback" not in r.stderr and "structure from motion" not in r.stdout, r.stdout
    assert not (proj / "work" / "01_sfm").exists()


def test_wall_check_fraction_outside_0_1_is_refused():
    from photoreg.errors import InputError
    from photoreg.planar.wall import WallConfig

    for bad in (1.5, -0.2, 1.0):
        with pytest.raises(InputError, match="check_fraction"):
            WallConfig(check_fraction=bad)
    assert WallConfig(check_fraction=0.0).check_fraction == 0.0


def test_a_killed_run_prints_no_glog_stack_dump():
    """pycolmap's import installs glog's signal handler: ``timeout`` / ``kill`` printed dozens of lines."""
    code = "from photoreg._colmap import pycolmap; import os, signal; os.kill(os.getpid(), signal.SIGTERM)"
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == -15 and "stack trace" not in r.stderr and "Aborted" not in r.stderr, r.stderr[:500]


def test_register_control_point_files_are_checked_before_sfm(tmp_path, shared_data):
    """A control-point file must name a photo (a typo would be ignored silently) and hold ≥ 6 points."""
    import shutil

    import cv2
    import numpy as np

    proj = tmp_path / "p"
    (proj / "photos").mkdir(parents=True)
    (proj / "scan").mkdir()
    shutil.copy(shared_data / "scans" / "ptx" / "no-color.ptx", proj / "scan")
    cv2.imwrite(str(proj / "photos" / "IMG_0001.jpg"), np.zeros((64, 64, 3), np.uint8))
    (proj / "control_points").mkdir()
    (proj / "control_points" / "IMG_0010.csv").write_text("1,2,3,4,5\n")
    r = _cli("register", str(proj))
    assert r.returncode == 2 and "IMG_0010.csv" in r.stderr and "names no photo" in r.stderr, r.stderr
    assert "structure from motion" not in r.stdout
    (proj / "control_points" / "IMG_0010.csv").rename(proj / "control_points" / "IMG_0001.csv")
    r = _cli("register", str(proj))
    assert r.returncode == 2 and "IMG_0001.csv" in r.stderr and "at least 6" in r.stderr, r.stderr
    (proj / "control_points" / "IMG_0001.csv").write_text("u,v,X,Y\n1,2,3,4\n")
    r = _cli("register", str(proj))
    assert r.returncode == 2 and "lacks column(s) z" in r.stderr, r.stderr
    rows = "".join(f"p{i},{10 + i},{20 + i},1,2,3\n" for i in range(6)) + "typo,70.5,20,1,2,3\n"
    (proj / "control_points" / "IMG_0001.csv").write_text("name,u,v,X,Y,Z\n" + rows)  # the photo is 64 × 64
    (proj / "control_points" / "notes.txt").write_text("picked in CloudCompare\n")  # passed over
    r = _cli("register", str(proj))
    assert r.returncode == 2 and "typo: pixel (70.5, 20) is outside the 64×64 photo" in r.stderr, r.stderr


def test_from_dict_types_booleans_nan_and_list_elements():
    @dataclass
    class _T:
        n: int = 1
        x: float = 1.0
        names: list[str] | None = None
        pair: tuple = (1, 2)

    for bad, want in (({"n": True}, "[n] expected an integer, got the boolean True"),
                      ({"x": False}, "[x] expected a number, got the boolean False"),
                      ({"x": float("nan")}, "[x] expected a number, got nan"),
                      ({"x": "1.5"}, "[x] expected float"),
                      ({"names": ["a", 3]}, "[names[1]] expected str, got 3")):
        with pytest.raises(ConfigError) as e:
            from_dict(_T, bad, source="c.toml")
        assert want in str(e.value) and "c.toml" in str(e.value), str(e.value)
    t = from_dict(_T, {"n": 2, "x": 3, "names": ["a"], "pair": [3, 4]})  # a TOML array fills a tuple field
    assert t.x == 3.0 and t.names == ["a"] and t.pair == (3, 4)


def test_a_non_utf8_config_names_the_file(tmp_path):
    p = tmp_path / "bin.toml"
    p.write_bytes(b"\xff\xfe[match]\n")
    with pytest.raises(ConfigError, match="bin.toml: not UTF-8"):
        load_toml(p)


def test_texture_project_reads_and_checks_its_texture_table(tmp_path):
    """``texture PROJECT`` took its options from the command line only: a [texture] table (typo or not) was
    ignored, exit 0. Now it is read (flags override it) and checked before any work; nothing is written."""
    from photoreg.pipeline import read_project_config
    from photoreg.texture import TextureConfig

    proj = tmp_path / "p"
    (proj / "photos").mkdir(parents=True)
    (proj / "mesh.ply").write_text("")
    (proj / "cameras.json").write_text("[]")
    (proj / "photoreg.toml").write_text('[texture]\nselection = "bogus"\n')
    r = _cli("texture", str(proj))
    assert r.returncode == 2 and "photoreg.toml: [texture.selection] 'bogus' is not one of" in r.stderr, r.stderr
    assert "Traceback" not in r.stderr and not (proj / "texture").exists()
    (proj / "photoreg.toml").write_text('[texture]\nselection = "cost"\nmax_page = 1024\n[register]\nseeds = 2\n')
    data = read_project_config(proj / "photoreg.toml")
    assert from_dict(TextureConfig, data["texture"]).selection == "cost"
    r = _cli("texture", str(proj), "--max-page", "100")  # a flag's bad value names the flag
    assert r.returncode == 2 and "[--max-page] max_page must be a power of two" in r.stderr, r.stderr


def test_cli_pick_out_is_a_csv_file_replaced_on_rerun_and_a_folder_is_refused(shared_data, tmp_path):
    """``pick --out w/pick.csv`` a second time failed ("exists and is not a folder; --out names the output
    folder") though its help says "write the rows to this CSV"; a folder gave "cannot write file: Is a
    directory". Now the CSV is replaced whole (the rows of the second pick only) and a folder is refused up
    front, naming --out and the CSV file it expects."""
    K = shared_data / "lidar_camera/kitti"
    if not (K / "velodyne/000000.bin").is_file():
        pytest.skip(f"{K} not found")
    r = _cli("render", str(K / "velodyne/000000.bin"), "--camera", str(K / "calib/000000.txt"),
             "--out", str(tmp_path / "r"), "--stem", "v", "--scale", "0.5")
    assert r.returncode == 0, r.stdout + r.stderr
    import numpy as np

    index = np.load(tmp_path / "r" / "v_index.npy")
    ys, xs = np.nonzero(index >= 0)
    px = [f"{xs[k]},{ys[k]}" for k in (0, len(xs) // 2, len(xs) - 1)]
    out = tmp_path / "w" / "pick.csv"
    r = _cli("pick", str(tmp_path / "r" / "v.json"), *px, "--out", str(out))
    assert r.returncode == 0 and len(out.read_text().splitlines()) == 4, r.stdout + r.stderr
    r = _cli("pick", str(tmp_path / "r" / "v.json"), px[1], "--out", str(out))  # again: replaced
    assert r.returncode == 0, r.stdout + r.stderr
    rows = out.read_text().splitlines()
    assert rows[0] == "u,v,X,Y,Z,point" and len(rows) == 2 and rows[1].startswith(px[1] + ","), rows
    assert int(rows[1].split(",")[-1]) == int(index[int(px[1].split(",")[1]), int(px[1].split(",")[0])])
    assert [p.name for p in out.parent.iterdir()] == ["pick.csv"]  # no temporary left
    r = _cli("pick", str(tmp_path / "r" / "v.json"), px[1], "--out", str(tmp_path / "w"))
    assert r.returncode == 2 and "is a folder" in r.stderr and "--out" in r.stderr and "CSV file" in r.stderr, \
        r.stderr

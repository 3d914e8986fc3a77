"""``photoreg match A B``: pyramid SIFT + NCC matches between two images.

Writes ``matches.csv`` (one row per match: ``xa, ya, xb, yb, score, ratio, inlier``; full-resolution
pixels, OpenCV convention), ``matches.json`` (counts per stage, timings, the model, the reason when
there are none, the configuration) and ``matches.png`` (visualisation: inliers green, outliers
red) into ``--out``. Exit status 0 with matches, 1 when none were found (the reason is printed),
2 on bad input.
"""

from __future__ import annotations

import dataclasses
import json
import logging
from pathlib import Path

from ..cli import flag_errors, register
from ..errors import InputError
from ..formats import read_image
from ..formats.cameras import atomic_write
from ..jsonio import strict_json

log = logging.getLogger(__name__)


def add_arguments(p) -> None:
    p.add_argument("image_a", type=Path, help="first image (photo)")
    p.add_argument("image_b", type=Path, help="second image (photo or scan render)")
    p.add_argument("--mask-a", type=Path, help="validity mask of A (non-zero = valid)")
    p.add_argument("--mask-b", type=Path, help="validity mask of B (non-zero = valid), e.g. a render's mask")
    p.add_argument("--out", type=Path, default=Path("matches"), help="output folder (default: ./matches)")
    p.add_argument("--preset", choices=("photo", "render", "render_guided", "render_locate", "planar"), default="photo",
                   help="measured defaults: photo↔photo, photo↔render (CLAHE), planar scenes (homography)")
    p.add_argument("--config", type=Path, help="TOML file with a [match] table (overrides the preset)")
    p.add_argument("--levels", type=int, help="pyramid levels above full resolution (default 2)")
    p.add_argument("--preprocess", choices=("none", "equalize", "clahe", "gradient"))
    p.add_argument("--verify", choices=("fundamental", "homography", "none"))
    p.add_argument("--threshold", type=float, help="RANSAC threshold in pixels")
    p.add_argument("--no-ncc", action="store_true", help="skip the NCC refinement (plain pyramid SIFT)")


def matches_csv(m) -> str:
    lines = ["xa,ya,xb,yb,score,ratio,inlier"]
    for (xa, ya), (xb, yb), s, r, i in zip(m.pts_a, m.pts_b, m.scores, m.ratios, m.inliers):
        lines.append(f"{xa:.4f},{ya:.4f},{xb:.4f},{yb:.4f},{s:.4f},{r:.4f},{int(i)}")
    return "\n".join(lines) + "\n"


def run(args) -> int:
    from ..match import MatchConfig, draw_matches, match_images
    from ..progress import bar

    img_a = read_image(args.image_a, "image A")
    img_b = read_image(args.image_b, "image B")
    mask_a = None if args.mask_a is None else read_image(args.mask_a, "mask A")
    mask_b = None if args.mask_b is None else read_image(args.mask_b, "mask B")
    cfg = MatchConfig.preset(args.preset)
    if args.config is not None:
        from ..config import check_tables, from_dict, load_toml

        data = load_toml(args.config)
        check_tables(data, ["match"], args.config)
        cfg = from_dict(MatchConfig, {**dataclasses.asdict(cfg), **data.get("match", {})}, source=args.config,
                        prefix="match")
    over = {k: v for k, v in (("levels", args.levels), ("preprocess", args.preprocess), ("verify", args.verify),
                              ("ransac_threshold", args.threshold)) if v is not None}
    if args.no_ncc:
        over["ncc"] = False
    with flag_errors({"match.levels": "--levels", "match.ransac_threshold": "--threshold"}):
        cfg = cfg.replace(**over)
    for mask, img, which in ((mask_a, img_a, "A"), (mask_b, img_b, "B")):
        if mask is not None and mask.shape[:2] != img.shape[:2]:
            raise InputError(f"mask {which} is {mask.shape[1]}×{mask.shape[0]}, image {which} is "
                             f"{img.shape[1]}×{img.shape[0]}", field=f"mask-{which.lower()}")
    if mask_a is not None and mask_a.ndim == 3:
        mask_a = mask_a.max(axis=2)
    if mask_b is not None and mask_b.ndim == 3:
        mask_b = mask_b.max(axis=2)
    m = match_images(img_a, img_b, mask_a=mask_a, mask_b=mask_b, config=cfg, progress=bar("match"))
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    atomic_write(out / "matches.csv", matches_csv(m))
    summary = {"image_a": str(args.image_a), "image_b": str(args.image_b), **m.to_dict(),
               "config": dataclasses.asdict(cfg)}
    atomic_write(out / "matches.json", json.dumps(strict_json(summary), indent=2, default=float) + "\n")
    draw_matches(img_a, img_b, m, out / "matches.png")
    if len(m) == 0:
        print(f"no matches: {m.reason}")
        return 1
    print(f"{len(m)} matches, {m.n_inliers} inliers ({cfg.verify}) → {out}/matches.csv, matches.json, matches.png")
    if m.reason:
        print(f"note: {m.reason}")
    return 0


register("match", "pyramid SIFT + NCC matches between two images (CSV, JSON, PNG)", add_arguments, run)

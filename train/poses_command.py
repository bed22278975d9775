"""`nerf-train poses`: photos or a video -> a dataset with camera poses (structure-from-motion).

The parser and the runner of the one command; `train.cli` adds it beside the others. The work
is in `train.photos` (inputs), `train.sfm` (COLMAP through pycolmap, the checks) and
`train.sfm_dataset` (the folder written).
"""

from __future__ import annotations

import dataclasses
import math
import shutil
import time
from pathlib import Path

from export.format.cli import non_negative_int, positive_float, positive_int
from export.format.errors import UserError, atomic_folder, check_folder_writable
from train.photos import extract_frames, is_video, list_photos, prepare_photos
from train.sfm_options import CAMERA_MODELS, MATCHERS, SfmOptions

TRAINING_SIDE = 500
"""The longer side (px) the `next:` hint's --downscale aims at: LLFF's images_8 is 504 px."""


def add_poses_parser(sub, command) -> None:
    """Add `poses` to the subparsers `sub`; `command(sub, name, run, help)` makes the parser."""
    p = command(sub, "poses", run_poses,
                "camera poses for photos or a video (structure-from-motion, COLMAP via pycolmap)")
    p.add_argument("source", type=Path, metavar="PHOTOS_OR_VIDEO",
                   help="a folder of .jpg/.jpeg/.png photos, or a video file")
    p.add_argument("--out", type=Path, required=True, metavar="DATA_DIR",
                   help="new (or empty) folder for the dataset; never overwritten")
    defaults = SfmOptions()
    p.add_argument("--max-size", type=positive_int, default=defaults.max_size, metavar="PX",
                   help="longer side features are detected at (images keep their size)")
    p.add_argument("--camera-model", choices=CAMERA_MODELS, default=defaults.camera_model,
                   help="COLMAP camera model; distorted ones are undistorted for training")
    p.add_argument("--camera-per-image", action="store_true",
                   help="each image its own camera (mixed sizes or zoom) instead of one shared")
    p.add_argument("--matcher", choices=MATCHERS, default=defaults.matcher,
                   help="auto: exhaustive up to 100 photos, sequential for more or for video")
    p.add_argument("--fps", type=positive_float, default=2.0,
                   help="video: frames kept per second (the sharpest of each slot)")
    p.add_argument("--seed", type=non_negative_int, default=defaults.seed,
                   help="random seed of COLMAP's RANSAC and mapping")
    p.add_argument("--quiet", action="store_true", help="no progress bars")


def run_poses(args) -> int:
    """Detect and match SIFT features, register the cameras incrementally, check every camera
    (reprojection error, points seen, agreement with its neighbours' two-view geometry), retry
    the outliers and the images left out, and write DATA_DIR: images/, sparse/0 (COLMAP),
    transforms.json, points3D.ply, colmap/ and poses.json. `nerf-train scene DATA_DIR` then
    trains on it.

    examples:
      nerf-train poses ../shared/data/fern/photos --out data/fern_sfm
      nerf-train poses walk.mp4 --fps 3 --out data/walk"""
    # pycolmap (0.7 s) loads when the command runs, not with every nerf-train --help;
    # without it, train.cli.main names the extra to install.
    from train.sfm import recover_poses
    from train.sfm_dataset import write_dataset

    source, out = args.source, args.out
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise UserError(f"{out}: exists and is not empty; give a new --out (nothing is overwritten)")
    check_folder_writable(out)
    video = is_video(source)
    photos = None if video else list_photos(source)
    options = SfmOptions(camera_model=args.camera_model, max_size=args.max_size,
                         matcher=args.matcher, camera_per_image=args.camera_per_image,
                         sequential=video, seed=args.seed, quiet=args.quiet)
    start = time.perf_counter()
    with atomic_folder(out) as tmp:
        staging, work = tmp / ".input", tmp / ".work"
        staging.mkdir()
        if video:
            prepared = extract_frames(source, staging, args.fps, quiet=args.quiet)
        else:
            prepared = prepare_photos(photos, staging, one_size=not args.camera_per_image,
                                      quiet=args.quiet)
        result = recover_poses(staging, prepared.names, work, options, source=source)
        recorded = dataclasses.asdict(options) | {"fps": args.fps if video else None}
        summary = write_dataset(result, staging, tmp, source, recorded)
        for scratch in (staging, work):
            shutil.rmtree(scratch, ignore_errors=True)
    _report(summary, result, prepared, out, time.perf_counter() - start)
    return 0


def _report(summary: dict, result, prepared, out: Path, seconds: float) -> None:
    stages = ", ".join(f"{stage} {value:.1f} s" for stage, value in result.seconds.items())
    print(f"poses: {summary['registered']} / {summary['images']} images registered · mean "
          f"reprojection error {summary['mean_reprojection_px']:.2f} px · {summary['points']} "
          f"points · {seconds:.1f} s ({stages})")
    exif = [focal for focal, from_exif in result.focal_priors if from_exif]
    if len(exif) == len(result.focal_priors):
        print(f"poses: focal length started from the EXIF of the photos ({_pixels(exif)})")
    else:
        print(f"poses: {len(result.focal_priors) - len(exif)} camera(s) without an EXIF focal "
              "length started from 1.2 × the longer side (COLMAP's guess), refined in mapping")
    if prepared.rotated:
        print(f"poses: {len(prepared.rotated)} photo(s) turned upright from their EXIF orientation")
    for what in prepared.dropped:
        print(f"poses: frame left out: {what}")
    for name, why in summary["dropped"].items():
        print(f"poses: left out {name}: {why}")
    if summary["dropped"]:
        print("poses: to bring them in: more overlap between the photos, --matcher exhaustive, "
              "or a larger --max-size")
    undistorted = " (undistorted)" if summary["undistorted"] else ""
    print(f"wrote {out}/: images/{undistorted}, sparse/0, transforms.json, points3D.ply, "
          "colmap/, poses.json")
    print(next_hint(out, max(max(size) for size in prepared.sizes)))


def next_hint(out: Path, side: int, width: int | None = None) -> str:
    """The `next:` line: `nerf-train scene` on the dataset `out`, with the --downscale that
    brings its views' longer side `side` (px) nearest TRAINING_SIDE, and the CPU recipe for a
    quarter of an hour (the default preset, the handout's, renders a whole image a step: days
    on a CPU). width: the views' width when `out` is a transforms.json dataset, which takes
    --size (the width to load at) instead of --downscale."""
    factor = 2 ** round(math.log2(side / TRAINING_SIDE)) if side > 1.5 * TRAINING_SIDE else 1
    downscale = "" if factor == 1 else (f" --downscale {factor}" if width is None
                                         else f" --size {width // factor}")
    return (f"next: nerf-train scene {out}{downscale} --preset fast --time-budget 900 "
            f"--out runs/{out.name}")


def _pixels(focals: list[float]) -> str:
    low, high = min(focals), max(focals)
    return f"{low:.0f} px" if round(low) == round(high) else f"{low:.0f}–{high:.0f} px"

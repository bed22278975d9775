"""`nerf-train undistort`: a COLMAP folder whose cameras have lens distortion -> the same capture
with pinhole cameras, which `nerf-train scene` reads.

COLMAP's own default camera (SIMPLE_RADIAL) has a distortion term, and the scene loader
(`train.colmap`) models pinholes only, so it refuses such a folder by name; this command is
the step it names. The work is COLMAP's image undistorter through the pycolmap wheel (the
same call `nerf-train poses` makes for its own distorted cameras), so nothing else needs
installing. Torch-free; `train.cli` adds the command beside the others.

The folder written (in a temporary folder beside DATA_DIR, renamed at the end):

    images/     every registered image, undistorted (the same names)
    sparse/0/   the model with PINHOLE cameras (poses and points as they were)
"""

from __future__ import annotations

import shutil
import time
from pathlib import Path

from export.format.errors import UserError, atomic_folder, check_folder_writable
from train.colmap import is_colmap_folder
from train.colmap_files import CAMERA_MODELS, MODEL_IDS, model_folder, read_model
from train.poses_command import next_hint


def add_undistort_parser(sub, command) -> None:
    """Add `undistort` to the subparsers `sub`; `command(sub, name, run, help)` makes the
    parser."""
    p = command(sub, "undistort", run_undistort,
                "a COLMAP folder with lens distortion -> pinhole cameras (pycolmap)")
    p.add_argument("source", type=Path, metavar="COLMAP_DIR",
                   help="a COLMAP folder: images/ and sparse/0/ (or sparse/) with cameras and "
                        "images as .bin or .txt")
    p.add_argument("--out", type=Path, required=True, metavar="DATA_DIR",
                   help="new (or empty) folder for the undistorted capture; never overwritten")


def distorted_cameras(model) -> dict[int, str]:
    """{camera id: its model name} of the cameras that are no pinhole: a distortion parameter
    not exactly 0, or a fisheye model."""
    found = {}
    for camera in model.cameras.values():
        kind = CAMERA_MODELS[MODEL_IDS[camera.model]]
        if kind.fisheye or (kind.distortion is not None
                            and any(p != 0.0 for p in camera.params[kind.distortion])):
            found[camera.camera_id] = camera.model
    return found


def run_undistort(args) -> int:
    """Undistort every registered image of a COLMAP folder to a pinhole camera (COLMAP's image
    undistorter, through pycolmap) and write DATA_DIR: images/ and sparse/0/, which
    `nerf-train scene DATA_DIR` reads. For folders whose cameras have lens distortion (COLMAP's
    default SIMPLE_RADIAL, RADIAL, OPENCV, the fisheye models), which the scene loader refuses.

    examples:
      nerf-train undistort my_capture --out my_capture_pinhole
      nerf-train scene my_capture_pinhole --downscale 4 --preset fast --out runs/mine"""
    # pycolmap (0.7 s) loads when the command runs, not with every nerf-train --help
    from train.sfm import pycolmap, quiet_colmap

    source, out = args.source, args.out
    if not is_colmap_folder(source):
        raise UserError(f"{source}: not a COLMAP folder (it needs images/ and sparse/0/ or "
                        f"sparse/ holding cameras and images, .bin or .txt)")
    if out.exists() and not out.is_dir():
        raise UserError(f"{out}: is a file; give a new folder as --out")
    if out.exists() and any(out.iterdir()):
        raise UserError(f"{out}: exists and is not empty; give a new --out (nothing is overwritten)")
    check_folder_writable(out)
    folder = model_folder(source)
    model = read_model(folder)  # the loader's checks: unknown models, broken files
    if not model.images:
        raise UserError(f"{folder}: no registered images")
    distorted = distorted_cameras(model)
    if not distorted:
        models = ", ".join(sorted({camera.model for camera in model.cameras.values()}))
        raise UserError(f"{source}: its cameras have no distortion ({models}): nothing to "
                        f"undistort; nerf-train scene {source} reads it as it is")
    names = sorted(image.name for image in model.images.values())
    for name in names:
        if not (source / "images" / name).is_file():
            raise UserError(f"{source / 'images' / name}: missing (an image of {folder})")
    start = time.perf_counter()
    with atomic_folder(out) as tmp:
        scratch = tmp / ".undistorted"
        try:
            with quiet_colmap():
                pycolmap.undistort_images(str(scratch), str(folder), str(source / "images"),
                                          image_names=names)
        except (RuntimeError, ValueError, IndexError) as error:  # pycolmap's, in one line
            lines = str(error).strip().splitlines() or [type(error).__name__]
            raise UserError(f"{source}: COLMAP's undistorter failed: {lines[-1]}") from None
        for name in names:  # COLMAP logs an image it cannot read and goes on without it
            if not (scratch / "images" / name).is_file():
                raise UserError(f"{source / 'images' / name}: cannot be read as an image")
        (tmp / "sparse").mkdir()
        shutil.move(str(scratch / "sparse"), str(tmp / "sparse" / "0"))
        shutil.move(str(scratch / "images"), str(tmp / "images"))
        shutil.rmtree(scratch)  # stereo/ and the patch-match scripts: not a dataset's
        undistorted = read_model(tmp / "sparse" / "0")
    sizes = sorted({(c.width, c.height) for c in undistorted.cameras.values()})
    was = ", ".join(f"{camera_id} {name}" for camera_id, name in sorted(distorted.items()))
    print(f"undistort: {len(names)} images; camera(s) {was} -> PINHOLE "
          f"{', '.join(f'{w}×{h}' for w, h in sizes)}; {time.perf_counter() - start:.1f} s")
    print(f"wrote {out}/: images/, sparse/0")
    print(next_hint(out, max(max(size) for size in sizes)))
    return 0

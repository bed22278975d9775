"""`nerf-train undistort`: a capture whose cameras have lens distortion -> the same capture with
pinhole cameras, which `nerf-train scene` reads.

COLMAP's own default camera (SIMPLE_RADIAL) has a distortion term, as has nerfstudio's (OPENCV:
ns-process-data writes k1, k2, p1, p2), and the scene loaders (`train.colmap`,
`train.transforms`) model pinholes only, so they refuse such captures by name; this command is
the step they name. The work is COLMAP's image undistorter through the pycolmap wheel (the
same call `nerf-train poses` makes for its own distorted cameras), so nothing else needs
installing. Torch-free; `train.cli` adds the command beside the others.

What is written (in a temporary folder beside DATA_DIR, renamed at the end):

    a COLMAP folder     images/ (every registered image, undistorted, the same names) and
                        sparse/0/ (the model with PINHOLE cameras, poses and points as they were)
    a transforms.json   transforms.json (the file as it was: its frame, poses, split lists and
                        other keys, with each camera's PINHOLE intrinsics in place of its lens)
                        and the undistorted images at the frames' file_paths. The lens goes to
                        COLMAP as a camera model (`colmap_lens`) and the frames as images.txt
                        of a scratch model; the poses stay in the json, which COLMAP never
                        needs.
"""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path, PurePosixPath

from export.format.conventions import to_file_intrinsics
from export.format.errors import UserError, atomic_folder, check_folder_writable
from train.colmap import is_colmap_folder
from train.colmap_files import CAMERA_MODELS, MODEL_IDS, model_folder, read_model
from train.images import image_size
from train.poses_command import next_hint
from train.transforms import DISTORTION_KEYS, INTRINSIC_KEYS, is_transforms_source, read_lenses


def add_undistort_parser(sub, command) -> None:
    """Add `undistort` to the subparsers `sub`; `command(sub, name, run, help)` makes the
    parser."""
    p = command(sub, "undistort", run_undistort,
                "a COLMAP folder or transforms.json with lens distortion -> pinhole "
                "cameras (pycolmap)")
    p.add_argument("source", type=Path, metavar="CAPTURE",
                   help="a COLMAP folder (images/ and sparse/0/ or sparse/ with cameras and "
                        "images as .bin or .txt), or a transforms.json (nerfstudio's OPENCV or "
                        "OPENCV_FISHEYE lens) or the folder holding one")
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
    """Undistort every image of a capture to a pinhole camera (COLMAP's image undistorter,
    through pycolmap) and write DATA_DIR, which `nerf-train scene DATA_DIR` reads: from a
    COLMAP folder (COLMAP's default SIMPLE_RADIAL, RADIAL, OPENCV, the fisheye models) images/
    and sparse/0/; from a transforms.json (nerfstudio's OPENCV, OPENCV_FISHEYE) the same file
    with pinhole intrinsics and its undistorted images. The scene loaders refuse both kinds of
    lens by name.

    examples:
      nerf-train undistort my_capture --out my_capture_pinhole
      nerf-train scene my_capture_pinhole --downscale 4 --preset fast --out runs/mine
      nerf-train undistort ns_capture/transforms.json --out ns_pinhole"""
    source, out = args.source, args.out
    colmap = is_colmap_folder(source) and source.suffix != ".json"
    if not colmap and not is_transforms_source(source):
        raise UserError(f"{source}: not a COLMAP folder (it needs images/ and sparse/0/ or "
                        f"sparse/ holding cameras and images, .bin or .txt) nor a "
                        f"transforms.json")
    if out.exists() and not out.is_dir():
        raise UserError(f"{out}: is a file; give a new folder as --out")
    if out.exists() and any(out.iterdir()):
        raise UserError(f"{out}: exists and is not empty; give a new --out (nothing is overwritten)")
    check_folder_writable(out)
    return _undistort_colmap(source, out) if colmap else _undistort_transforms(source, out)


def _undistort_colmap(source: Path, out: Path) -> int:
    """`run_undistort` of a COLMAP folder."""
    # pycolmap (0.7 s) loads when the command runs, not with every nerf-train --help
    from train.sfm import pycolmap, quiet_colmap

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
        _colmap_undistort(source, folder, source / "images", names, scratch)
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


def _colmap_undistort(source: Path, model: Path, images: Path, names: list[str],
                      scratch: Path) -> None:
    """COLMAP's undistorter of the images `names` (under `images`) of the sparse model folder
    `model` into `scratch` (images/, sparse/); UserError naming `source` when it fails or
    leaves an image out (it logs one it cannot read and goes on without it)."""
    # pycolmap (0.7 s) loads when the command runs, not with every nerf-train --help
    from train.sfm import pycolmap, quiet_colmap

    try:
        with quiet_colmap():
            pycolmap.undistort_images(str(scratch), str(model), str(images), image_names=names)
    except (RuntimeError, ValueError, IndexError) as error:  # pycolmap's, in one line
        lines = str(error).strip().splitlines() or [type(error).__name__]
        raise UserError(f"{source}: COLMAP's undistorter failed: {lines[-1]}") from None
    for name in names:
        if not (scratch / "images" / name).is_file():
            raise UserError(f"{images / name}: cannot be read as an image")


# ---------------------------------------------------------------------------------------------
# a transforms.json

LENS_KEYS = ("camera_model", "is_fisheye") + DISTORTION_KEYS + INTRINSIC_KEYS
"""The keys of a top level or a frame that the written file replaces by PINHOLE intrinsics."""
DISTORTED_EXTRAS = ("mask_path", "depth_file_path")
"""nerfstudio's per-frame images of the distorted views, not undistorted here: left out of the
written file (the scene loader does not read them), and said so."""


def colmap_lens(frame, width: int, height: int) -> tuple[str, list[float]]:
    """(COLMAP camera model, its params) of a transforms.json frame's lens (FrameSpec.camera
    with its lens, `read_lenses`) for its width × height image. nerfstudio's OPENCV is
    COLMAP's (fx, fy, cx, cy, k1, k2, p1, p2), or FULL_OPENCV when k3 is set (its radial
    polynomial's third term; a k4 term there has no COLMAP model); OPENCV_FISHEYE is COLMAP's
    (k1 … k4). The principal point is in image-plane coordinates in both files."""
    lens = frame.camera
    fx, fy, cx, cy = (float(v) for v in to_file_intrinsics(frame.intrinsics(width, height))[
        [0, 1, 0, 1], [0, 1, 2, 2]])
    k = {key: lens.get(key, 0.0) for key in DISTORTION_KEYS}
    model = lens.get("camera_model", "OPENCV")
    if model == "OPENCV_FISHEYE":
        if k["p1"] or k["p2"]:
            raise UserError(f"{frame.where}: OPENCV_FISHEYE has no tangential terms, but p1, p2 "
                            f"= {k['p1']:g}, {k['p2']:g}")
        return "OPENCV_FISHEYE", [fx, fy, cx, cy, k["k1"], k["k2"], k["k3"], k["k4"]]
    if k["k4"]:
        raise UserError(f"{frame.where}: k4 = {k['k4']:g} in an OPENCV lens (nerfstudio's "
                        f"fourth radial term) has no COLMAP camera model to undistort it")
    if k["k3"]:
        return "FULL_OPENCV", [fx, fy, cx, cy, k["k1"], k["k2"], k["p1"], k["p2"], k["k3"],
                               0.0, 0.0, 0.0]
    return "OPENCV", [fx, fy, cx, cy, k["k1"], k["k2"], k["p1"], k["p2"]]


def _image_size(frame) -> tuple[int, int]:
    size = image_size(frame.image_path)
    if size is None:
        raise UserError(f"{frame.image_path}: cannot be read as an image")
    return size


def _undistort_transforms(source: Path, out: Path) -> int:
    """`run_undistort` of a transforms.json (module docstring)."""
    json_path, meta, frames = read_lenses(source)
    root = json_path.parent.resolve()
    cameras, lenses, names = {}, [], []  # {(model, w, h, params): COLMAP id}, each frame's
    for frame in frames:
        width, height = _image_size(frame)
        model, params = colmap_lens(frame, width, height)
        if model != "OPENCV_FISHEYE" and not any(params[4:]):
            model = "PINHOLE"  # this frame's lens: none
        lenses.append((model, width, height, tuple(params)))
        cameras.setdefault(lenses[-1], len(cameras) + 1)
        try:
            names.append(frame.image_path.resolve().relative_to(root).as_posix())
        except ValueError:
            raise UserError(f"{frame.where}: its image {frame.image_path} lies outside the "
                            f"folder of {json_path.name}, where the undistorted copy would "
                            f"go") from None
        if any(c.isspace() for c in names[-1]):  # COLMAP's images.txt splits at spaces
            raise UserError(f"{frame.where}: a space in its file path ({names[-1]!r}), which "
                            f"COLMAP's model files cannot hold: rename the image")
    models = {lens[0] for lens in lenses}
    if models == {"PINHOLE"}:
        raise UserError(f"{json_path}: its cameras have no distortion: nothing to undistort; "
                        f"nerf-train scene {json_path} reads it as it is")
    start = time.perf_counter()
    with atomic_folder(out) as tmp:
        model_dir, scratch = tmp / ".model", tmp / ".undistorted"
        model_dir.mkdir()
        (model_dir / "cameras.txt").write_text("".join(
            f"{camera_id} {model} {width} {height} {' '.join(repr(p) for p in params)}\n"
            for (model, width, height, params), camera_id in cameras.items()))
        # poses: identities (the json keeps the real ones; the undistorter needs none)
        (model_dir / "images.txt").write_text("".join(
            f"{index + 1} 1 0 0 0 0 0 0 {cameras[lens]} {name}\n\n"
            for index, (lens, name) in enumerate(zip(lenses, names))))
        (model_dir / "points3D.txt").write_text("")
        _colmap_undistort(json_path, model_dir, root, names, scratch)
        pinhole = read_model(scratch / "sparse")
        by_name = {image.name: pinhole.cameras[image.camera_id]
                   for image in pinhole.images.values()}
        written, dropped = _pinhole_transforms(meta, [by_name[name] for name in names])
        for name in names:
            (tmp / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.move(str(scratch / "images" / name), str(tmp / name))
        shutil.rmtree(scratch)
        shutil.rmtree(model_dir)
        points = meta.get("ply_file_path")  # nerfstudio's sparse points: not the lens's
        if isinstance(points, str) and (root / points).is_file():
            (tmp / points).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(root / points, tmp / points)
        (tmp / json_path.name).write_text(json.dumps(written, indent=2) + "\n")
    sizes = sorted({(c.width, c.height) for c in by_name.values()})
    print(f"undistort: {len(names)} images; {', '.join(sorted(models - {'PINHOLE'}))} -> "
          f"PINHOLE {', '.join(f'{w}×{h}' for w, h in sizes)}; "
          f"{time.perf_counter() - start:.1f} s")
    if dropped:
        print(f"undistort: left out {', '.join(dropped)} (images of the distorted views)")
    tops = sorted({PurePosixPath(name).parts[0] + ("/" if len(PurePosixPath(name).parts) > 1
                                                   else "") for name in names})
    print(f"wrote {out}/: {json_path.name}, {', '.join(tops)}")
    print(next_hint(out, max(max(size) for size in sizes), width=max(w for w, _ in sizes)))
    return 0


def _pinhole_transforms(meta: dict, cameras: list) -> tuple[dict, list[str]]:
    """(meta with every lens key (LENS_KEYS) replaced by PINHOLE intrinsics, once at the top
    when every frame has the same camera, else per frame; the DISTORTED_EXTRAS keys found and
    left out). cameras: each frame's undistorted COLMAP camera."""
    def intrinsics(camera) -> dict:
        fx, fy, cx, cy = (float(p) for p in camera.params)
        return {"camera_model": "PINHOLE", "fl_x": fx, "fl_y": fy, "cx": cx, "cy": cy,
                "w": int(camera.width), "h": int(camera.height)}

    def strip(entry: dict) -> dict:
        return {key: value for key, value in entry.items() if key not in LENS_KEYS}

    shared = len({camera.camera_id for camera in cameras}) == 1
    dropped = sorted({key for frame in meta["frames"] for key in DISTORTED_EXTRAS
                      if key in frame})
    frames = []
    for frame, camera in zip(meta["frames"], cameras):
        kept = {k: v for k, v in strip(frame).items() if k not in DISTORTED_EXTRAS}
        frames.append(kept if shared else {**kept, **intrinsics(camera)})
    written = strip(meta)
    written = {**(intrinsics(cameras[0]) if shared else {}), **written, "frames": frames}
    return written, dropped

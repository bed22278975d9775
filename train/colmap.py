"""COLMAP folders (`sparse/0/` + `images/`, `images_N/`) -> a `Scene`.

Torch-free (numpy, Pillow). The layout is COLMAP's workspace: `images/` holds the pictures,
`sparse/0/` (or `sparse/` itself, what `colmap image_undistorter` writes) the sparse model
(cameras, images, points3D as .bin or .txt; `train.colmap_files` reads them).

Conventions, converted once here:
    pose        an image's (qvec, tvec) maps the world into its camera, x_cam = R·x + t with
                R the Hamilton quaternion (w, x, y, z) and OpenCV camera axes (x right, y
                down, z forward); the project's camera-to-world pose is [Rᵀ | −Rᵀ·t]
    intrinsics  COLMAP's principal point is in image-plane coordinates (the top-left pixel's
                centre is (0.5, 0.5)): `from_file_intrinsics` moves it to pixel centres at
                integers. Camera models: PINHOLE and SIMPLE_PINHOLE; SIMPLE_RADIAL, RADIAL,
                OPENCV, FULL_OPENCV and FOV only when every distortion parameter is exactly 0
                (they are pinholes then); the fisheye models never (at zero distortion they
                are still equidistant, not pinhole): undistort first.
    images      `images/<NAME>` (NAME may hold sub-folders); `--downscale N` reads
                `images_N/<NAME>` (or the file of the same stem with another image suffix:
                LLFF's minify writes PNGs) when that folder exists, else `images/` resized N
                times (Pillow's box filter); K is scaled from the camera's WIDTH × HEIGHT to
                the size read (`scale_intrinsics`). Views are sorted by NAME; their names are
                NAME without its suffix.
    bounds      per view, the z-depths in its camera of the 3D points it observes (its POINTS2D
                entries with a valid POINT3D_ID): near = their NEAR_PERCENTILE-th percentile,
                far = their FAR_PERCENTILE-th (LLFF's imgs2poses takes the 0.1th and 99.9th of
                the same depths; 1 and 99 here keep a few stray points from setting them); a
                view that observes none takes the min near / max far of the others.

The rule (`train.llff.is_forward_facing`, LLFF folders' too): a capture is forward-facing when
every camera's viewing direction lies within FORWARD_MAX_ANGLE of their mean direction; it
becomes the `forward` scene model (`train.llff.forward_scene`: normalised frame, NDC of the
first view's camera, whatever the split, so that every split shares one model). Otherwise it
is a 360° capture:
of a place (views without a uniform background) the `unbounded` scene model
(`train.llff.unbounded_scene`: normalised frame, contracted samples), of an object over a
uniform background (or asked, `--scene object`) no warp, poses in the model's own frame, near =
0.9 · min near, far = 1.1 · max far of the bounds, and `Scene.scene_bounds`' sphere from the
cameras.

Split: LLFF's protocol (`train.llff.llff_split`) over the views sorted by name: every 8th
view from view 0 is `test`, the rest `train` (the default), `all` is every view.

Every malformed file raises `UserError` with one line naming the file and the problem.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path, PurePosixPath

import numpy as np
from PIL import Image, UnidentifiedImageError

from export.format.conventions import from_file_intrinsics, scale_intrinsics
from export.format.errors import UserError
from export.format.scene_model import FORWARD, UNBOUNDED
from export.format.posefile import composite
from train.colmap_files import (CAMERA_MODELS, MODEL_IDS, ColmapCamera, ColmapImage, ColmapModel,
                                model_folder, read_model)
from train.images import IMAGE_SUFFIXES, read_image, shows_background
from train.llff import (box_resize, choose_scene_model, forward_scene, is_forward_facing,
                        llff_split, object_scene, unbounded_scene)
from train.scene import Scene

NEAR_PERCENTILE = 1.0
FAR_PERCENTILE = 99.0
UNDISTORT_HINT = ("undistort first: nerf-train undistort COLMAP_DIR --out NEW_DIR "
                  "(or colmap image_undistorter)")


def is_colmap_folder(path: str | os.PathLike) -> bool:
    """A folder with an images/ folder and a sparse model (sparse/0/ or sparse/) holding
    cameras and images, .bin or .txt."""
    path = Path(path)
    return path.is_dir() and (path / "images").is_dir() and model_folder(path) is not None




# --- the scene -------------------------------------------------------------------------------

def load_colmap(path: str | os.PathLike, split: str | None = None, downscale: int | None = None,
                background=(0.0, 0.0, 0.0), scene_model: str | None = None) -> Scene:
    """The views of `split` (None: train) of a COLMAP folder at `downscale` (images_N/, or
    images/ resized N times; None: images/). Module docstring: the format, the conventions,
    the forward-facing rule and the split."""
    path = Path(path)
    if downscale is not None and (isinstance(downscale, bool) or
                                  not isinstance(downscale, (int, np.integer)) or downscale < 1):
        raise UserError(f"--downscale must be a positive integer, got {downscale!r}")
    folder = model_folder(path)
    if folder is None:
        raise UserError(f"{path}: no COLMAP model (sparse/0/ with cameras and images, .bin or "
                        f".txt)")
    model = read_model(folder)
    views = sorted(model.images.values(), key=lambda image: image.name)
    if not views:
        raise UserError(f"{model.file('images')}: no registered images")
    poses = np.stack([camera_to_world(view.qvec, view.tvec) for view in views])
    bounds = depth_bounds(poses, observed_points(model, views), model.file("points3D"))
    files, resize = _image_files(path, [view.name for view in views], downscale)
    (H, W), file_hw = _image_size(files, resize, downscale)
    intrinsics = np.stack([_intrinsics(model, view, file, file_hw, (H, W))
                           for view, file in zip(views, files)])  # [N, 3, 3], every view's
    chosen = llff_split(len(views), split or "train", path)
    if not len(chosen):
        raise UserError(f"--split {split or 'train'}: {path} has no such views (it has "
                        f"{len(views)}; every 8th from the first is test)")
    images, alphas = [], []
    for index in chosen:
        pixels = read_image(files[index])
        if resize:
            pixels = box_resize(pixels, downscale)
        alphas.append(pixels[..., 3] if pixels.shape[-1] == 4 else np.ones((H, W), np.float32))
        images.append(composite(pixels, background))
    images, alpha = np.stack(images).astype(np.float32), np.stack(alphas).astype(np.float32)
    alpha = alpha if (alpha < 1).any() else None  # opaque views need none
    K = intrinsics[chosen]
    view_intrinsics = None if np.allclose(K, K[:1]) else K.astype(np.float32)
    names = [str(PurePosixPath(views[i].name).with_suffix("")) for i in chosen]
    real = alpha is None and not shows_background(images, background)
    kind = choose_scene_model(scene_model, is_forward_facing(poses, intrinsics[0], (H, W)),
                              path, real)
    # the NDC reference is the capture's first view, whichever views the split holds
    make = {FORWARD: forward_scene, UNBOUNDED: unbounded_scene}.get(kind, object_scene)
    scene = make(images, poses, intrinsics[0], bounds, chosen, names, str(path), background)
    return dataclasses.replace(scene, intrinsics=K[0].astype(np.float32), alpha=alpha,
                               view_intrinsics=view_intrinsics)


def camera_to_world(qvec, tvec) -> np.ndarray:
    """[4, 4] float64 camera-to-world pose (OpenCV axes) of COLMAP's world-to-camera qvec [4]
    (w, x, y, z; normalised here) and tvec [3]."""
    rotation = quaternion_to_rotation(qvec)  # world -> camera
    pose = np.eye(4)
    pose[:3, :3] = rotation.T
    pose[:3, 3] = -rotation.T @ np.asarray(tvec, np.float64)
    return pose


def quaternion_to_rotation(qvec) -> np.ndarray:
    """[3, 3] float64 rotation of a Hamilton quaternion [4] (w, x, y, z), normalised first."""
    w, x, y, z = np.asarray(qvec, np.float64) / np.linalg.norm(qvec)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def pinhole_intrinsics(camera: ColmapCamera, source) -> np.ndarray:
    """The file-convention K [3, 3] float64 (principal point in image-plane coordinates) of a
    pinhole camera; a distorted one only when its distortion is exactly 0; UserError naming
    `source` (the cameras file), the model and the camera otherwise."""
    model = CAMERA_MODELS[MODEL_IDS[camera.model]]
    params = camera.params
    if model.fisheye:
        raise UserError(f"{source}: camera {camera.camera_id} uses the fisheye model "
                        f"{camera.model}, which is no pinhole: {UNDISTORT_HINT}")
    if model.distortion is not None and any(p != 0.0 for p in params[model.distortion]):
        raise UserError(f"{source}: camera {camera.camera_id} uses {camera.model} with "
                        f"distortion {list(params[model.distortion])}: {UNDISTORT_HINT}")
    one_focal = model.name in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL")
    fx, fy, cx, cy = (params[0], params[0], *params[1:3]) if one_focal else params[:4]
    if not (fx > 0 and fy > 0):
        raise UserError(f"{source}: camera {camera.camera_id} has focal lengths {fx:g}, {fy:g} "
                        f"(must be positive)")
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def observed_points(model: ColmapModel, views: list[ColmapImage]) -> list[np.ndarray]:
    """Per view, [n_i, 3] float64: the 3D points its POINTS2D entries observe."""
    if model.point_ids is None:
        raise UserError(f"{model.folder}: no points3D.bin or points3D.txt (the depth bounds come "
                        f"from the sparse points)")
    order = np.argsort(model.point_ids)
    sorted_ids = model.point_ids[order]
    observed = []
    for view in views:
        ids = view.point3d_ids[view.point3d_ids >= 0]
        at = np.searchsorted(sorted_ids, ids)
        found = at < len(sorted_ids)
        found[found] = sorted_ids[at[found]] == ids[found]
        if not found.all():
            raise UserError(f"{model.file('images')}: image {view.image_id} ({view.name}) "
                            f"observes point {ids[~found][0]}, which "
                            f"{model.file('points3D').name} lacks")
        observed.append(model.point_xyz[order[at]])
    return observed


def depth_bounds(poses, observed: list[np.ndarray], source="the COLMAP model") -> np.ndarray:
    """[N, 2] float64 (near, far) per view: the NEAR_PERCENTILE-th and FAR_PERCENTILE-th
    percentiles of the z-depths, in that view's camera, of the points it observes (those in
    front of it). poses: [N, 4, 4] camera-to-world, OpenCV axes; observed: N arrays [n_i, 3] of
    world points. A view that observes none gets the min near and max far of the others;
    UserError naming `source` when no view observes any."""
    poses = np.asarray(poses, np.float64)
    bounds = np.full((len(poses), 2), np.nan)
    for i, (pose, points) in enumerate(zip(poses, observed)):
        depths = (np.asarray(points, np.float64) - pose[:3, 3]) @ pose[:3, 2]
        depths = depths[depths > 0]
        if len(depths):
            bounds[i] = np.percentile(depths, [NEAR_PERCENTILE, FAR_PERCENTILE])
    seen = ~np.isnan(bounds[:, 0])
    if not seen.any():
        raise UserError(f"{source}: no image observes a 3D point in front of it (the depth "
                        f"bounds come from the sparse points)")
    bounds[~seen] = bounds[seen, 0].min(), bounds[seen, 1].max()
    return bounds


def _intrinsics(model: ColmapModel, view: ColmapImage, file: Path, file_hw: tuple[int, int],
                hw: tuple[int, int]) -> np.ndarray:
    """The project's K [3, 3] of `view` for its images loaded at hw = (H, W) from files of
    file_hw; UserError when the file's aspect ratio is not its camera's."""
    camera = model.cameras[view.camera_id]
    file_aspect, camera_aspect = file_hw[1] / file_hw[0], camera.width / camera.height
    if abs(file_aspect - camera_aspect) > 0.01 * camera_aspect:
        raise UserError(f"{file}: {file_hw[1]}x{file_hw[0]} pixels does not have the aspect "
                        f"ratio of camera {camera.camera_id}'s {camera.width}x{camera.height} "
                        f"({model.file('cameras')})")
    K = from_file_intrinsics(pinhole_intrinsics(camera, model.file("cameras")))
    return scale_intrinsics(K, (camera.height, camera.width), hw)


def _image_files(path: Path, names: list[str], downscale: int | None) -> tuple[list[Path], bool]:
    """(the file of every image name, whether they must be resized by `downscale`)."""
    full = path / "images"
    folder = path / f"images_{downscale}"
    if downscale not in (None, 1) and folder.is_dir():
        by_stem: dict[str, Path] = {}
        for file in sorted(p for p in folder.rglob("*") if p.suffix.lower() in IMAGE_SUFFIXES):
            by_stem.setdefault(str(file.relative_to(folder).with_suffix("")), file)
        files = []
        for name in names:
            exact = folder / name
            stem = str(PurePosixPath(name).with_suffix(""))
            if not exact.is_file() and stem not in by_stem:
                raise UserError(f"{exact}: no such image (an image of the COLMAP model)")
            files.append(exact if exact.is_file() else by_stem[stem])
        return files, False
    if not full.is_dir():
        raise UserError(f"{path}: no images/ folder (the COLMAP model's images)")
    for name in names:
        if not (full / name).is_file():
            raise UserError(f"{full / name}: no such image (an image of the COLMAP model)")
    return [full / name for name in names], downscale not in (None, 1)


def _image_size(files: list[Path], resize: bool, downscale: int | None
                ) -> tuple[tuple[int, int], tuple[int, int]]:
    """((H, W) of the views as loaded, (H, W) of the files): one size for all, read from the
    headers."""
    size = None
    for file in files:
        try:
            with Image.open(file) as img:
                W, H = img.size
        except (UnidentifiedImageError, OSError) as error:
            raise UserError(f"{file}: not an image Pillow can read ({error})") from None
        if size is None:
            size = (H, W)
        elif (H, W) != size:
            raise UserError(f"{file}: {W}x{H} pixels, but {files[0]} has {size[1]}x{size[0]} "
                            f"(one size for all)")
    H, W = size
    loaded = (max(1, H // downscale), max(1, W // downscale)) if resize else (H, W)
    return loaded, size

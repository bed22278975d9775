"""COLMAP folders (`sparse/0/` + `images/`, `images_N/`) -> a `Scene`.

Torch-free (numpy, Pillow). The layout is COLMAP's workspace: `images/` holds the pictures,
`sparse/0/` (or `sparse/` itself, what `colmap image_undistorter` writes) the sparse model,
three files each as `.bin` or `.txt` (the `.bin` wins when both exist, as in COLMAP):

    cameras   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]
    images    IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME, then the image's
              POINTS2D[] as (X, Y, POINT3D_ID), POINT3D_ID −1 where a keypoint has no point
    points3D  POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)

The text files (COLMAP's doc/format.rst) hold one camera or point per line and two lines per
image, `#` starting a comment. The binary files are little-endian: a uint64 count, then per
camera int32 id, int32 model id, uint64 width, uint64 height, float64 × the model's parameter
count; per image int32 id, float64 qvec[4], float64 tvec[3], int32 camera id, the name
NUL-terminated (UTF-8), uint64 n, then n × (float64 x, float64 y, int64 point id); per point
uint64 id, float64 xyz[3], uint8 rgb[3], float64 error, uint64 track length, then that many
× (int32 image id, int32 point2D index) (COLMAP's scripts/python/read_write_model.py).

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

The rule (`is_forward_facing`): a capture is forward-facing when every camera's viewing
direction lies within FORWARD_MAX_ANGLE of their mean direction; it becomes the `forward`
scene model (`train.llff.forward_scene`: normalised frame, NDC of the first view's camera,
whatever the split, so that every split shares one model). Otherwise it is a 360°
capture around an object: no warp, poses in the model's own frame, near = 0.9 · min near,
far = 1.1 · max far of the bounds, and `Scene.scene_bounds`' sphere from the cameras.

Split: LLFF's protocol (`train.llff.llff_split`) over the views sorted by name: every 8th
view from view 0 is `test`, the rest `train` (the default), `all` is every view.

Every malformed file raises `UserError` with one line naming the file and the problem.
"""

from __future__ import annotations

import dataclasses
import math
import os
import struct
from dataclasses import dataclass
from pathlib import Path, PurePosixPath

import numpy as np
from PIL import Image, UnidentifiedImageError

from export.format.conventions import from_file_intrinsics, scale_intrinsics
from export.format.errors import UserError
from export.format.scene_model import FORWARD
from export.format.posefile import composite
from train.images import read_image
from train.llff import (IMAGE_SUFFIXES, box_resize, choose_scene_model, forward_scene,
                        llff_split, object_scene)
from train.scene import Scene

MODEL_FOLDERS = ("sparse/0", "sparse")
"""Where the sparse model is looked for, in this order (`sparse/`: image_undistorter's)."""
MODEL_FILES = ("cameras", "images", "points3D")
NEAR_PERCENTILE = 1.0
FAR_PERCENTILE = 99.0
FORWARD_MAX_ANGLE = 45.0
"""Degrees: the largest angle between a camera's viewing direction and the mean one in a
forward-facing capture (LLFF's captures stay within about 20°; a 360° capture's mean
direction is short and points nowhere in particular)."""
UNDISTORT_HINT = "undistort first (colmap image_undistorter / pycolmap.undistort_images)"


@dataclass(frozen=True)
class CameraModel:
    name: str
    n_params: int
    distortion: slice | None
    """The distortion parameters; None: none (a pinhole). Parameters before it are
    f, cx, cy (one focal) or fx, fy, cx, cy."""
    fisheye: bool = False


CAMERA_MODELS = {model_id: model for model_id, model in enumerate((
    CameraModel("SIMPLE_PINHOLE", 3, None),
    CameraModel("PINHOLE", 4, None),
    CameraModel("SIMPLE_RADIAL", 4, slice(3, 4)),
    CameraModel("RADIAL", 5, slice(3, 5)),
    CameraModel("OPENCV", 8, slice(4, 8)),
    CameraModel("OPENCV_FISHEYE", 8, slice(4, 8), fisheye=True),
    CameraModel("FULL_OPENCV", 12, slice(4, 12)),
    CameraModel("FOV", 5, slice(4, 5)),
    CameraModel("SIMPLE_RADIAL_FISHEYE", 4, slice(3, 4), fisheye=True),
    CameraModel("RADIAL_FISHEYE", 5, slice(3, 5), fisheye=True),
    CameraModel("THIN_PRISM_FISHEYE", 12, slice(4, 12), fisheye=True),
    CameraModel("RAD_TAN_THIN_PRISM_FISHEYE", 16, slice(4, 16), fisheye=True),
))}
"""COLMAP's model ids (src/colmap/sensor/models.h) and parameter layouts."""
MODEL_IDS = {model.name: model_id for model_id, model in CAMERA_MODELS.items()}


@dataclass(frozen=True)
class ColmapCamera:
    camera_id: int
    model: str
    width: int
    height: int
    params: tuple[float, ...]


@dataclass(frozen=True)
class ColmapImage:
    image_id: int
    qvec: np.ndarray
    """[4] float64 (w, x, y, z) of the world-to-camera rotation, as in the file."""
    tvec: np.ndarray
    """[3] float64 world-to-camera translation."""
    camera_id: int
    name: str
    xys: np.ndarray
    """[n, 2] float64 keypoints in image-plane coordinates."""
    point3d_ids: np.ndarray
    """[n] int64, −1 where a keypoint observes no 3D point."""


@dataclass(frozen=True)
class ColmapModel:
    cameras: dict[int, ColmapCamera]
    images: dict[int, ColmapImage]
    point_ids: np.ndarray | None
    """[P] int64 ids of the 3D points (None: no points3D file)."""
    point_xyz: np.ndarray | None
    """[P, 3] float64 their world positions."""
    folder: Path
    """The sparse model's folder."""

    def file(self, stem: str) -> Path:
        """The file of `stem` ("cameras", …) this model was read from (or would have been)."""
        return model_file(self.folder, stem) or self.folder / f"{stem}.bin"


# --- the files -------------------------------------------------------------------------------

def model_folder(path: str | os.PathLike) -> Path | None:
    """The sparse model folder of a COLMAP workspace (MODEL_FOLDERS) that holds cameras and
    images in either format; None when there is none."""
    path = Path(path)
    for relative in MODEL_FOLDERS:
        folder = path / relative
        if all(model_file(folder, stem) for stem in MODEL_FILES[:2]):
            return folder
    return None


def model_file(folder: Path, stem: str) -> Path | None:
    """folder/stem.bin, else folder/stem.txt, else None."""
    for suffix in (".bin", ".txt"):
        if (folder / f"{stem}{suffix}").is_file():
            return folder / f"{stem}{suffix}"
    return None


def is_colmap_folder(path: str | os.PathLike) -> bool:
    """A folder with an images/ folder and a sparse model (sparse/0/ or sparse/) holding
    cameras and images, .bin or .txt."""
    path = Path(path)
    return path.is_dir() and (path / "images").is_dir() and model_folder(path) is not None


def read_model(folder: str | os.PathLike) -> ColmapModel:
    """The sparse model in `folder` (cameras and images required, points3D optional), each
    file .bin when there is one, else .txt."""
    folder = Path(folder)
    files = {stem: model_file(folder, stem) for stem in MODEL_FILES}
    for stem in MODEL_FILES[:2]:
        if files[stem] is None:
            raise UserError(f"{folder}: no {stem}.bin or {stem}.txt (a COLMAP sparse model)")
    cameras = read_cameras(files["cameras"])
    images = read_images(files["images"])
    for image in images.values():
        if image.camera_id not in cameras:
            raise UserError(f"{files['images']}: image {image.image_id} ({image.name}) uses "
                            f"camera {image.camera_id}, which {files['cameras'].name} lacks")
    point_ids = point_xyz = None
    if files["points3D"] is not None:
        point_ids, point_xyz = read_points3d(files["points3D"])
    return ColmapModel(cameras, images, point_ids, point_xyz, folder)


def read_cameras(path: str | os.PathLike) -> dict[int, ColmapCamera]:
    """{camera id: camera} of a cameras.bin or cameras.txt."""
    path = Path(path)
    cameras: dict[int, ColmapCamera] = {}
    if path.suffix == ".bin":
        data = _Binary(path)
        for _ in range(data.count("cameras")):
            camera_id, model_id, width, height = data.unpack("<iiQQ", "a camera")
            model = CAMERA_MODELS.get(model_id)
            if model is None:
                raise UserError(f"{path}: camera {camera_id} has the unknown camera model id "
                                f"{model_id} (COLMAP's are 0..{len(CAMERA_MODELS) - 1})")
            params = data.unpack(f"<{model.n_params}d", f"camera {camera_id}'s parameters")
            _add(path, cameras, camera_id, _camera(path, camera_id, model.name, width, height,
                                                   params), "camera")
        data.finish()
        return cameras
    for number, tokens in _text_records(path):
        where = f"{path}: line {number}"
        if len(tokens) < 4:
            raise UserError(f"{where}: expected CAMERA_ID MODEL WIDTH HEIGHT PARAMS[], got "
                            f"{len(tokens)} values")
        camera_id, width, height = (_integer(where, tokens[i]) for i in (0, 2, 3))
        model_name = tokens[1]
        if model_name not in MODEL_IDS:
            raise UserError(f"{where}: camera {camera_id} has the unknown camera model "
                            f"{model_name!r}")
        params = tuple(_real(where, token) for token in tokens[4:])
        n_params = CAMERA_MODELS[MODEL_IDS[model_name]].n_params
        if len(params) != n_params:
            raise UserError(f"{where}: camera {camera_id} ({model_name}) has {len(params)} "
                            f"parameters, the model has {n_params}")
        _add(path, cameras, camera_id, _camera(where, camera_id, model_name, width, height,
                                               params), "camera")
    return cameras


def read_images(path: str | os.PathLike) -> dict[int, ColmapImage]:
    """{image id: image} of an images.bin or images.txt (the registered images)."""
    path = Path(path)
    images: dict[int, ColmapImage] = {}
    if path.suffix == ".bin":
        data = _Binary(path)
        point2d = np.dtype([("x", "<f8"), ("y", "<f8"), ("id", "<i8")])
        for _ in range(data.count("images")):
            image_id, *pose, camera_id = data.unpack("<i7di", "an image")
            name = data.cstring(f"image {image_id}'s name")
            n_points = data.count(f"image {image_id}'s points")
            points = data.array(point2d, n_points, f"image {image_id}'s points")
            xys = np.stack([points["x"], points["y"]], axis=-1)
            _add(path, images, image_id, _image(path, image_id, pose, camera_id, name, xys,
                                                points["id"].astype(np.int64)), "image")
        data.finish()
        return _unique_names(path, images)
    lines = _text_lines(path)
    index = 0
    while index < len(lines):
        number, line = index + 1, lines[index].strip()
        index += 1
        if not line or line.startswith("#"):
            continue
        where = f"{path}: line {number}"
        tokens = line.split()
        if len(tokens) < 10:
            raise UserError(f"{where}: expected IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME, "
                            f"got {len(tokens)} values")
        image_id, camera_id = _integer(where, tokens[0]), _integer(where, tokens[8])
        pose = [_real(where, token) for token in tokens[1:8]]
        # the next line is this image's POINTS2D, empty when it has none
        points = lines[index].split() if index < len(lines) else []
        index += 1
        where = f"{path}: line {number + 1}"
        if len(points) % 3:
            raise UserError(f"{where}: image {image_id}'s POINTS2D must be (X, Y, POINT3D_ID) "
                            f"triples, got {len(points)} values")
        xys, ids = _points2d(where, points)
        _add(path, images, image_id, _image(where, image_id, pose, camera_id,
                                            " ".join(tokens[9:]), xys, ids), "image")
    return _unique_names(path, images)


def read_points3d(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """(ids [P] int64, xyz [P, 3] float64) of a points3D.bin or points3D.txt (colours, errors
    and tracks are read past: the images' POINTS2D say which view sees which point)."""
    path = Path(path)
    ids, xyz = [], []
    if path.suffix == ".bin":
        data = _Binary(path)
        for _ in range(data.count("points")):
            point_id, x, y, z, _r, _g, _b, _error, track = data.unpack("<Q3d3BdQ", "a point")
            data.skip(8 * track, f"point {point_id}'s track")
            ids.append(point_id)
            xyz.append((x, y, z))
        data.finish()
    else:
        for number, tokens in _text_records(path):
            where = f"{path}: line {number}"
            if len(tokens) < 8 or (len(tokens) - 8) % 2:
                raise UserError(f"{where}: expected POINT3D_ID X Y Z R G B ERROR and "
                                f"(IMAGE_ID, POINT2D_IDX) pairs, got {len(tokens)} values")
            ids.append(_integer(where, tokens[0]))
            xyz.append(tuple(_real(where, token) for token in tokens[1:4]))
    ids = np.array(ids, np.int64).reshape(-1)
    xyz = np.array(xyz, np.float64).reshape(-1, 3)
    if len(np.unique(ids)) != len(ids):
        raise UserError(f"{path}: a point id appears twice")
    if not np.isfinite(xyz).all():
        raise UserError(f"{path}: holds NaN or infinite point coordinates")
    return ids, xyz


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
    kind = choose_scene_model(scene_model, is_forward_facing(poses), path)
    # the NDC reference is the capture's first view, whichever views the split holds
    make = forward_scene if kind == FORWARD else object_scene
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


def is_forward_facing(poses) -> bool:
    """Whether every camera's viewing direction (its +z axis) lies within FORWARD_MAX_ANGLE
    degrees of the mean viewing direction. poses: [N, 4, 4] camera-to-world, OpenCV axes."""
    axes = np.asarray(poses, np.float64)[:, :3, 2]
    axes = axes / np.linalg.norm(axes, axis=1, keepdims=True)
    mean = axes.mean(axis=0)
    length = np.linalg.norm(mean)
    if length < 1e-6:
        return False
    return bool((axes @ (mean / length) > math.cos(math.radians(FORWARD_MAX_ANGLE))).all())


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


# --- parsing helpers -------------------------------------------------------------------------

class _Binary:
    """A little-endian record reader over one file's bytes; UserErrors name the file."""

    def __init__(self, path: Path):
        self.path = path
        try:
            self.data = path.read_bytes()
        except OSError as error:
            raise UserError(f"{path}: cannot read ({error.strerror})") from None
        self.offset = 0

    def unpack(self, fmt: str, what: str) -> tuple:
        size = struct.calcsize(fmt)
        if self.offset + size > len(self.data):
            raise UserError(f"{self.path}: truncated in {what} (byte {self.offset} of "
                            f"{len(self.data)})")
        values = struct.unpack_from(fmt, self.data, self.offset)
        self.offset += size
        return values

    def count(self, what: str) -> int:
        return self.unpack("<Q", f"the count of {what}")[0]

    def skip(self, size: int, what: str) -> None:
        if self.offset + size > len(self.data):
            raise UserError(f"{self.path}: truncated in {what} (byte {self.offset} of "
                            f"{len(self.data)})")
        self.offset += size

    def array(self, dtype: np.dtype, count: int, what: str) -> np.ndarray:
        start = self.offset
        self.skip(count * dtype.itemsize, what)
        return np.frombuffer(self.data, dtype, count, start)

    def cstring(self, what: str) -> str:
        end = self.data.find(b"\x00", self.offset)
        if end < 0:
            raise UserError(f"{self.path}: truncated in {what} (no terminating NUL)")
        raw, self.offset = self.data[self.offset:end], end + 1
        try:
            return raw.decode("utf-8")
        except UnicodeDecodeError:
            raise UserError(f"{self.path}: {what} is not UTF-8 ({raw[:40]!r})") from None

    def finish(self) -> None:
        if self.offset != len(self.data):
            raise UserError(f"{self.path}: {len(self.data) - self.offset} bytes after the last "
                            f"record (not a COLMAP {self.path.stem} file, or a wrong count)")


def _text_lines(path: Path) -> list[str]:
    try:
        return path.read_text(encoding="utf-8").splitlines()
    except UnicodeDecodeError:
        raise UserError(f"{path}: not a text file (a COLMAP .txt model file)") from None
    except OSError as error:
        raise UserError(f"{path}: cannot read ({error.strerror})") from None


def _text_records(path: Path) -> list[tuple[int, list[str]]]:
    """(line number, tokens) of every line that is neither blank nor a comment."""
    return [(number, line.split()) for number, line in enumerate(_text_lines(path), 1)
            if line.strip() and not line.lstrip().startswith("#")]


def _integer(where: str, token: str) -> int:
    try:
        return int(token)
    except ValueError:
        raise UserError(f"{where}: {token!r} is not an integer") from None


def _real(where: str, token: str) -> float:
    try:
        value = float(token)
    except ValueError:
        raise UserError(f"{where}: {token!r} is not a number") from None
    if not math.isfinite(value):
        raise UserError(f"{where}: {token!r} is not a finite number")
    return value


def _points2d(where: str, tokens: list[str]) -> tuple[np.ndarray, np.ndarray]:
    """(xys [n, 2] float64, point ids [n] int64) of a POINTS2D line's 3·n tokens."""
    try:  # thousands of keypoints per image: numpy parses, the slow path names a bad token
        values = np.array(tokens, np.float64).reshape(-1, 3)
        ok = np.isfinite(values).all() and (values[:, 2] == np.round(values[:, 2])).all()
    except ValueError:
        ok = False
    if not ok:
        xs = [_real(where, token) for token in tokens[0::3]]
        ys = [_real(where, token) for token in tokens[1::3]]
        point_ids = [_integer(where, token) for token in tokens[2::3]]
        return np.array([xs, ys], np.float64).reshape(2, -1).T, np.array(point_ids, np.int64)
    return values[:, :2].copy(), values[:, 2].astype(np.int64)


def _camera(where, camera_id: int, model: str, width: int, height: int, params) -> ColmapCamera:
    if width < 1 or height < 1:
        raise UserError(f"{where}: camera {camera_id} has the size {width}x{height}")
    if not all(math.isfinite(p) for p in params):
        raise UserError(f"{where}: camera {camera_id} has NaN or infinite parameters")
    return ColmapCamera(camera_id, model, int(width), int(height), tuple(map(float, params)))


def _image(where, image_id: int, pose, camera_id: int, name: str, xys: np.ndarray,
           point3d_ids: np.ndarray) -> ColmapImage:
    pose = np.asarray(pose, np.float64)
    if not np.isfinite(pose).all() or np.linalg.norm(pose[:4]) < 1e-12:
        raise UserError(f"{where}: image {image_id} has the pose {pose.tolist()} (a finite "
                        f"qvec of nonzero length and a finite tvec)")
    if not name:
        raise UserError(f"{where}: image {image_id} has an empty name")
    return ColmapImage(image_id, pose[:4], pose[4:], camera_id, name, xys, point3d_ids)


def _add(path: Path, records: dict, record_id: int, record, what: str) -> None:
    if record_id in records:
        raise UserError(f"{path}: {what} id {record_id} appears twice")
    records[record_id] = record


def _unique_names(path: Path, images: dict[int, ColmapImage]) -> dict[int, ColmapImage]:
    names = sorted(image.name for image in images.values())
    for name, following in zip(names, names[1:]):
        if name == following:
            raise UserError(f"{path}: two images are named {name}")
    return images

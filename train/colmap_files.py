"""COLMAP sparse models on disk -> plain records (`read_model`): the file formats, parsed once.

Torch-free (numpy). The layout is COLMAP's workspace: `images/` holds the pictures,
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

Every malformed file raises `UserError` with one line naming the file and the problem;
`train.colmap` turns a model into a `Scene` (its conventions: poses, intrinsics, bounds).
"""

from __future__ import annotations

import math
import os
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from export.format.errors import UserError

MODEL_FOLDERS = ("sparse/0", "sparse")
"""Where the sparse model is looked for, in this order (`sparse/`: image_undistorter's)."""
MODEL_FILES = ("cameras", "images", "points3D")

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

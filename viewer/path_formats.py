"""Camera-path files, read and checked (torch-free): nerfstudio's camera_path.json and
instant-ngp's base_cam.json -> a viewer.camera_path.CameraPath. (camera_path.json is written by
viewer.camera_path.write_nerfstudio.)

The pose rule. A camera-path file's poses are in the world frame of the data the model was
trained on (that file's own scale and origin: a transform_matrix copied from its transforms.json
renders that training view), with the camera axes of the path's format. Inside, every camera is
the project's: camera-to-world in the model's world frame, OpenCV axes (export.format.conventions),
reached through the metadata's `data_from_world` (`pose_from_data_frame`). `nerf-view --poses`
files are in the model's frame already (OpenCV axes, no data_from_world), which is the data
file's wherever data_from_world is the identity (a course .npz trained without --scale): there a
camera path of the npz's poses, axes turned to OpenGL, renders exactly what --poses renders.

nerfstudio (nerfstudio/cameras/camera_paths.py `get_path_from_json`, viewer/render_panel.py):
    camera_path[i].camera_to_world   4×4 camera-to-world, row-major, flattened to 16 numbers
                                     (a nested 4×4 is read too); OpenGL axes (x right, y up,
                                     z back)
    camera_path[i].fov               *vertical* field of view in degrees: fx = fy =
                                     (render_height / 2) / tan(fov / 2), principal point at the
                                     image centre (three_js_perspective_camera_focal_length)
    camera_path[i].aspect            checked (> 0) and otherwise unused, as ns-render does: the
                                     picture's aspect is render_width / render_height
    render_width, render_height, seconds   required; the video runs at len(camera_path) / seconds
                                     frames per second (ns-render's rule); `fps`, when present,
                                     must be > 0
    camera_type                      "perspective" (or absent) only
  nerfstudio's own files are in its dataparser's normalised frame, not the data file's: a path
  made in nerfstudio's viewer lines up here only after its dataparser_transforms.json is undone.

instant-ngp (src/camera_path.cu, include/neural-graphics-primitives/camera_path.h, nerf_loader.h,
scripts/run.py):
    path[i].R      unit quaternion [x, y, z, w] (tcnn's vec_json.h; Eigen's coeffs() order before)
    path[i].T      camera position in ngp space
    path[i].fov    vertical field of view in degrees (the testbed's default fov axis 1)
    loop           whether the path closes
  The camera matrix [R | T] is in ngp space with OpenCV camera axes: nerf_matrix_to_ngp negates
  the data file's y and z camera columns, maps positions p -> scale·p + offset and then cycles the
  world axes (x, y, z)_ngp = (y, z, x)_nerf. The inverse used here: the data file's OpenCV pose
  has rotation Pᵀ·R and centre (Pᵀ·T − offset) / scale. scale and offset are instant-ngp's
  defaults (0.33, 0.5) unless given (`--ngp-scale`, `--ngp-offset`: the `scale` / `offset` of
  the transforms.json instant-ngp trained on); the model's metadata does not record them.
  Interpolation is instant-ngp's: a uniform cubic B-spline over the keyframes (end keyframes
  repeated, or wrapped when `loop`), each field blended linearly with the weights (quaternions
  sign-aligned, then normalised), frame i of N at t = i / N as run.py renders. What differs: no
  camera smoothing, no motion blur (run.py's shutter), float64 instead of float32; `slice` and
  `scale` (the slice plane and look-at distance) do not change the picture and are ignored, and a
  non-zero `aperture_size` (depth of field) is refused.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from export.format.conventions import GL_TO_CV, intrinsics_from_vertical_fov, pose_from_data_frame
from export.format.errors import UserError, read_json
from export.format.posefile import check_rigid
from viewer.camera_path import (DEFAULT_FPS, DEFAULT_SECONDS, CameraPath, frame_count,
                                quaternion_to_matrix)

NGP_SCALE, NGP_OFFSET = 0.33, (0.5, 0.5, 0.5)
"""instant-ngp's default world scale and offset of a NeRF data set (nerf_loader.cu)."""
# the cyclic permutation of nerf_matrix_to_ngp: ngp = P · nerf, i.e. (x, y, z)_ngp = (y, z, x)
NGP_FROM_NERF = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])


# --- reading: checks that name the file, the key and the frame --------------------------------

def _get(obj: dict, key: str, where: str):
    if not isinstance(obj, dict):
        raise UserError(f"{where}: must be a JSON object, got {json.dumps(obj)[:40]}")
    if key not in obj:
        raise UserError(f"{where}: no '{key}' key (keys: {', '.join(sorted(obj)) or 'none'})")
    return obj[key]


def _number(value, where: str, positive: bool = False, below: float | None = None) -> float:
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    if ok and positive:
        ok = value > 0
    if ok and below is not None:
        ok = value < below
    if not ok:
        need = "a finite number" + (" > 0" if positive else "")
        need += f" below {below:g}" if below is not None else ""
        raise UserError(f"{where}: must be {need}, got {json.dumps(value)[:40]}")
    return float(value)


def _size(value, where: str) -> int:
    if not (isinstance(value, int) and not isinstance(value, bool) and value >= 1):
        raise UserError(f"{where}: must be a whole number >= 1, got {json.dumps(value)[:40]}")
    return value


def _vector(value, n: int, where: str) -> np.ndarray:
    if not (isinstance(value, list) and len(value) == n):
        raise UserError(f"{where}: must be a list of {n} numbers, got {json.dumps(value)[:60]}")
    return np.array([_number(v, where) for v in value])


def _rigid(pose: np.ndarray, where: str) -> np.ndarray:
    """A [4, 4] rigid transform, or a UserError (posefile.check_rigid: the one test)."""
    return check_rigid(where, pose)


def _matrix16(value, where: str) -> np.ndarray:
    """16 numbers (row-major) or a nested 4×4 -> a rigid [4, 4]."""
    if isinstance(value, list) and len(value) == 4 and all(isinstance(r, list) for r in value):
        value = [v for row in value for v in (row if len(row) == 4 else [None] * 5)]
    if not (isinstance(value, list) and len(value) == 16):
        raise UserError(f"{where}: must be a 4x4 matrix (16 numbers, row-major, or 4 rows of 4)")
    return _rigid(np.array([_number(v, where) for v in value]).reshape(4, 4), where)


def _check_camera_type(data: dict, path: Path) -> None:
    kind = data.get("camera_type", "perspective")
    if not (isinstance(kind, str) and kind.lower() == "perspective"):
        raise UserError(f"{path}: camera_type {json.dumps(kind)[:40]}: only perspective "
                        "cameras can be rendered")


@dataclass
class PathFile:
    """A camera-path file, checked, before any model is known: `kind` "nerfstudio" (poses:
    data-frame OpenGL [N, 4, 4], fovs [N], hw, seconds) or "instant-ngp" (keys: quaternions
    [M, 4], positions [M, 3], fovs [M] in ngp space, loop)."""

    path: Path
    kind: str
    poses: np.ndarray | None = None
    fovs: np.ndarray | None = None
    hw: tuple[int, int] | None = None
    seconds: float | None = None
    quaternions: np.ndarray | None = None
    positions: np.ndarray | None = None
    loop: bool = False


def read_path_file(path: str | Path) -> PathFile:
    """nerfstudio's camera_path.json (a "camera_path" key) or instant-ngp's base_cam.json (a
    "path" key), every value checked; UserError naming the file, key and frame otherwise."""
    path = Path(path)
    data = read_json(path, "a camera path")
    if "camera_path" in data:
        return _read_nerfstudio(path, data)
    if "path" in data:
        return _read_ngp(path, data)
    raise UserError(f"{path}: neither a nerfstudio camera_path.json (no 'camera_path' key) nor "
                    "an instant-ngp base_cam.json (no 'path' key)")


def _read_nerfstudio(path: Path, data: dict) -> PathFile:
    _check_camera_type(data, path)
    hw = (_size(_get(data, "render_height", str(path)), f"{path}: render_height"),
          _size(_get(data, "render_width", str(path)), f"{path}: render_width"))
    seconds = _number(_get(data, "seconds", str(path)), f"{path}: seconds", positive=True)
    if "fps" in data:
        _number(data["fps"], f"{path}: fps", positive=True)
    frames = data["camera_path"]
    if not isinstance(frames, list) or not frames:
        raise UserError(f"{path}: camera_path must be a non-empty list of frames, got "
                        f"{json.dumps(frames)[:40]}")
    poses, fovs = [], []
    for i, frame in enumerate(frames):
        where = f"{path}: camera_path[{i}]"
        poses.append(_matrix16(_get(frame, "camera_to_world", where), f"{where}.camera_to_world"))
        fovs.append(_number(_get(frame, "fov", where), f"{where}.fov", positive=True, below=180))
        if "aspect" in frame:
            _number(frame["aspect"], f"{where}.aspect", positive=True)
    return PathFile(path, "nerfstudio", poses=np.stack(poses), fovs=np.array(fovs), hw=hw,
                    seconds=seconds)


def _read_ngp(path: Path, data: dict) -> PathFile:
    keys = data["path"]
    if not isinstance(keys, list) or not keys:
        raise UserError(f"{path}: path must be a non-empty list of keyframes, got "
                        f"{json.dumps(keys)[:40]}")
    loop = data.get("loop", False)
    if not isinstance(loop, bool):
        raise UserError(f"{path}: loop must be true or false, got {json.dumps(loop)[:40]}")
    quaternions, positions, fovs = [], [], []
    for i, key in enumerate(keys):
        where = f"{path}: path[{i}]"
        q = _vector(_get(key, "R", where), 4, f"{where}.R")
        if np.linalg.norm(q) < 1e-6:
            raise UserError(f"{where}.R: a rotation quaternion cannot be zero")
        quaternions.append(q / np.linalg.norm(q))
        positions.append(_vector(_get(key, "T", where), 3, f"{where}.T"))
        fovs.append(_number(_get(key, "fov", where), f"{where}.fov", positive=True, below=180))
        for name in ("slice", "scale", "glow_y_cutoff"):
            if name in key:
                _number(key[name], f"{where}.{name}")
        for name in ("aperture_size", "dof"):
            if name in key and _number(key[name], f"{where}.{name}") != 0:
                raise UserError(f"{where}.{name}: depth of field is not rendered (the viewer's "
                                "camera is a pinhole); set it to 0")
    return PathFile(path, "instant-ngp", fovs=np.array(fovs), quaternions=np.stack(quaternions),
                    positions=np.stack(positions), loop=loop)


def ngp_spline(quaternions, positions, fovs, t: float, loop: bool):
    """instant-ngp's CameraPath::eval_camera_path(t): (quaternion, position, fov) at t in
    [0, 1] — a uniform cubic B-spline over the keyframes, quaternions blended linearly with
    each term's sign matched to the running sum (CameraKeyframe::operator+)."""
    n = len(quaternions)
    t *= n if loop else n - 1
    t1 = int(math.floor(t))
    u = t - t1
    weights = ((1 - u) ** 3 / 6, (3 * u ** 3 - 6 * u ** 2 + 4) / 6,
               (-3 * u ** 3 + 3 * u ** 2 + 3 * u + 1) / 6, u ** 3 / 6)
    index = [((i % n) if loop else min(max(i, 0), n - 1)) for i in range(t1 - 1, t1 + 3)]
    q = weights[0] * quaternions[index[0]]
    T = weights[0] * positions[index[0]]
    fov = weights[0] * fovs[index[0]]
    for w, i in zip(weights[1:], index[1:]):
        term = w * quaternions[i]
        q = q + (-term if np.dot(term, q) < 0 else term)
        T, fov = T + w * positions[i], fov + w * fovs[i]
    return q / np.linalg.norm(q), T, float(fov)


def ngp_to_data_pose(quaternion, position, scale: float = NGP_SCALE,
                     offset=NGP_OFFSET) -> np.ndarray:
    """An instant-ngp camera (ngp space) -> [4, 4] camera-to-world in the data file's frame,
    OpenCV axes: ngp_matrix_to_nerf without its column flip (module docstring)."""
    pose = np.eye(4)
    pose[:3, :3] = NGP_FROM_NERF.T @ quaternion_to_matrix(quaternion)
    pose[:3, 3] = (NGP_FROM_NERF.T @ np.asarray(position, np.float64)
                   - np.asarray(offset, np.float64)) / scale
    return pose


# --- to the model's cameras -------------------------------------------------------------------

def check_path_file_options(source: PathFile, fps: float | None = None,
                            seconds: float | None = None, ngp_options: bool = False) -> None:
    """The options a checked file takes: a nerfstudio camera_path.json sets its own frames,
    duration and frame, so fps / seconds / ngp_options (--ngp-scale or --ngp-offset given)
    are a one-line UserError naming the file."""
    if source.kind != "nerfstudio":
        return
    if fps is not None or seconds is not None:
        raise UserError(f"{source.path}: a nerfstudio camera_path.json sets its own frames "
                        "and duration; --fps and --seconds apply to generated and "
                        "instant-ngp paths")
    if ngp_options:
        raise UserError(f"{source.path}: a nerfstudio camera_path.json is in the data file's "
                        "frame; --ngp-scale and --ngp-offset apply to instant-ngp paths")


def path_cameras(source: PathFile, metadata: dict, fps: float | None = None,
                 seconds: float | None = None, ngp_scale: float = NGP_SCALE,
                 ngp_offset=NGP_OFFSET) -> CameraPath:
    """A checked file's cameras in the model's frame. nerfstudio: its own frames, size and
    len / seconds fps (fps/seconds must not be given). instant-ngp: round(fps · seconds)
    frames (defaults DEFAULT_FPS, DEFAULT_SECONDS) at the model's training size."""
    T = metadata["data_from_world"]  # validate() gives every read model one
    check_path_file_options(source, fps, seconds)
    if source.kind == "nerfstudio":
        poses = pose_from_data_frame(source.poses @ GL_TO_CV, T)
        H, W = source.hw
        Ks = np.stack([intrinsics_from_vertical_fov(f, W, H) for f in source.fovs])
        return CameraPath(poses, Ks, (H, W), len(poses) / source.seconds, str(source.path))
    fps = DEFAULT_FPS if fps is None else fps
    seconds = DEFAULT_SECONDS if seconds is None else seconds
    n = frame_count(fps, seconds, str(source.path))
    H, W = int(metadata["height"]), int(metadata["width"])
    poses, Ks = np.empty((n, 4, 4)), np.empty((n, 3, 3))
    for i in range(n):
        q, position, fov = ngp_spline(source.quaternions, source.positions, source.fovs, i / n,
                                      source.loop)
        poses[i] = ngp_to_data_pose(q, position, ngp_scale, ngp_offset)
        Ks[i] = intrinsics_from_vertical_fov(fov, W, H)
    return CameraPath(pose_from_data_frame(poses, T), Ks, (H, W), fps, str(source.path))



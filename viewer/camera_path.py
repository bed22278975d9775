"""Camera paths, GL-free and torch-free: the cameras of a video (`CameraPath`), the geometry
they are made with (quaternions, slerp, Catmull-Rom), paths generated from a model's training
cameras (`generated_path`), nerfstudio's camera_path.json written (`write_nerfstudio`), and the
window's keyframes (`KeyframeRecorder`). Reading camera-path files: viewer/path_formats.py, whose
docstring has the formats and the pose rule.

Every camera here is the project's: camera-to-world in the model's world frame, OpenCV axes
(export.format.conventions). Files are in the data file's frame (`data_from_world`).
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from export.format.conventions import (GL_TO_CV, intrinsics_from_vertical_fov,
                                       pose_to_data_frame, vertical_fov, view_intrinsics)
from export.format.errors import UserError, atomic_path, check_writable
from viewer.camera import MAX_ELEVATION
from viewer.pipeline import orbit_camera

DEFAULT_FPS = 24.0
DEFAULT_SECONDS = 4.0
"""Generated and instant-ngp paths: frames per second and duration unless given."""
KEYFRAME_SECONDS = 1.0
"""The window's path: seconds from one keyframe to the next."""
GENERATED = ("orbit", "spiral", "interpolate")
SPIRAL_TURNS = 2
SPIRAL_MIN_SWING = 10.0
"""Degrees the spiral's elevation swings at least, above and below the middle."""


@dataclass
class CameraPath:
    """Cameras to render in order: poses [N, 4, 4] (model frame, OpenCV axes), intrinsics
    [N, 3, 3] (the project's pixel convention) at hw = (H, W), and the video's fps."""

    poses: np.ndarray
    intrinsics: np.ndarray
    hw: tuple[int, int]
    fps: float
    source: str = ""

    def __len__(self) -> int:
        return len(self.poses)

    def resized(self, height: int | None, width: int | None) -> "CameraPath":
        """The same cameras at another size (one of height/width keeps the aspect ratio):
        `view_intrinsics`, so the vertical field of view follows the height."""
        H, W = self.hw
        if width and not height:
            height = max(1, round(width * H / W))
        if height and not width:
            width = max(1, round(height * W / H))
        if not height or (height, width) == (H, W):
            return self
        Ks = np.stack([view_intrinsics(K, (H, W), (height, width)) for K in self.intrinsics])
        return CameraPath(self.poses, Ks, (height, width), self.fps, self.source)


# --- small geometry ----------------------------------------------------------------------------

def quaternion_to_matrix(q) -> np.ndarray:
    """[x, y, z, w] (normalised here) -> [3, 3] rotation."""
    x, y, z, w = np.asarray(q, np.float64) / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def matrix_to_quaternion(R) -> np.ndarray:
    """[3, 3] rotation -> unit [x, y, z, w] with w >= 0 (Shepperd's method)."""
    R = np.asarray(R, np.float64)
    trace = np.trace(R)
    candidates = [trace, R[0, 0], R[1, 1], R[2, 2]]
    k = int(np.argmax(candidates))
    if k == 0:
        s = 2.0 * math.sqrt(1.0 + trace)
        q = [(R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s, s / 4]
    else:
        i, j, m = (k - 1, k % 3, (k + 1) % 3)
        s = 2.0 * math.sqrt(1.0 + R[i, i] - R[j, j] - R[m, m])
        q = [0.0, 0.0, 0.0, (R[m, j] - R[j, m]) / s]
        q[i], q[j], q[m] = s / 4, (R[j, i] + R[i, j]) / s, (R[m, i] + R[i, m]) / s
    q = np.array(q) / np.linalg.norm(q)
    return -q if q[3] < 0 else q


def slerp(q0, q1, t: float) -> np.ndarray:
    """Spherical linear interpolation of unit quaternions (the short way round)."""
    q0, q1 = np.asarray(q0, np.float64), np.asarray(q1, np.float64)
    dot = float(np.dot(q0, q1))
    if dot < 0:
        q1, dot = -q1, -dot
    if dot > 0.9995:  # nearly equal: lerp is exact to float precision and avoids sin(0)
        q = q0 + t * (q1 - q0)
        return q / np.linalg.norm(q)
    theta = math.acos(dot)
    return (math.sin((1 - t) * theta) * q0 + math.sin(t * theta) * q1) / math.sin(theta)


def catmull_rom(points, t: float) -> np.ndarray:
    """Uniform Catmull-Rom spline through points [M, D] at t in [0, M − 1] (ends repeated):
    passes through every point, continuous first derivative."""
    points = np.asarray(points, np.float64)
    last = len(points) - 1
    j = min(int(math.floor(t)), max(last - 1, 0))
    u = t - j
    p0, p1, p2, p3 = (points[min(max(i, 0), last)] for i in (j - 1, j, j + 1, j + 2))
    return 0.5 * (2 * p1 + (p2 - p0) * u + (2 * p0 - 5 * p1 + 4 * p2 - p3) * u * u
                  + (3 * p1 - p0 - 3 * p2 + p3) * u ** 3)


def interpolate_cameras(poses, fovs, n_frames: int) -> tuple[np.ndarray, np.ndarray]:
    """n_frames cameras from the first keyframe to the last, evenly in keyframe index:
    rotations by slerp between neighbouring keyframes, centres by Catmull-Rom, fov linearly.
    poses [M, 4, 4] rigid, fovs [M]. Returns (poses [n, 4, 4], fovs [n])."""
    poses = np.asarray(poses, np.float64)
    fovs = np.asarray(fovs, np.float64)
    quats = [matrix_to_quaternion(p[:3, :3]) for p in poses]
    last = len(poses) - 1
    out, out_fov = np.tile(np.eye(4), (n_frames, 1, 1)), np.empty(n_frames)
    for k in range(n_frames):
        t = k * last / (n_frames - 1) if n_frames > 1 else 0.0
        j = min(int(math.floor(t)), max(last - 1, 0))
        u = t - j
        nxt = min(j + 1, last)
        out[k, :3, :3] = quaternion_to_matrix(slerp(quats[j], quats[nxt], u))
        out[k, :3, 3] = catmull_rom(poses[:, :3, 3], t)
        out_fov[k] = fovs[j] + (fovs[nxt] - fovs[j]) * u
    return out, out_fov


def frame_count(fps: float, seconds: float, where: str) -> int:
    """round(fps · seconds), at least 1; UserError naming `where` otherwise."""
    for name, value in (("fps", fps), ("seconds", seconds)):
        if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
            raise UserError(f"{where}: {name} must be a number > 0, got {value!r}")
    n = round(fps * seconds)
    if n < 1:
        raise UserError(f"{where}: fps {fps:g} × seconds {seconds:g} gives no frame")
    return n


def _training_orbit(metadata: dict):
    """(the window's orbit camera at the first training pose: viewer.pipeline.orbit_camera,
    radii [N], elevations [N] in degrees) of the training cameras about scene_center and the
    camera's up axis."""
    poses = np.asarray(metadata["poses"], np.float64)
    offsets = poses[:, :3, 3] - np.asarray(metadata["scene_center"], np.float64)
    radii = np.linalg.norm(offsets, axis=1)
    if radii.min() < 1e-9:
        raise UserError("a training camera sits at the scene centre: no orbit around it")
    camera = orbit_camera(metadata)
    elevations = np.degrees(np.arcsin(np.clip(offsets @ camera.up / radii, -1.0, 1.0)))
    return camera, radii, elevations


FORWARD_SPIRAL_PERCENTILE = 90
"""A forward scene's spiral reaches this percentile of the training cameras' offsets from
their mean, per axis (LLFF's `render_path_spiral`)."""


def forward_spiral(metadata: dict, n_frames: int, turns: float = SPIRAL_TURNS) -> np.ndarray:
    """[n_frames, 4, 4] poses of LLFF's spiral for a forward-facing model: in its normalised
    frame (export.format.scene_model.forward_normalisation: the mean camera at the origin
    looking down +z, −y up) the centres run on an ellipse through the training cameras'
    spread in x and y (FORWARD_SPIRAL_PERCENTILE), swinging in z half as often, every camera
    looking at the focus point `scene_center` (LLFF's focus depth) with the cameras' up."""
    poses = np.asarray(metadata["poses"], np.float64)
    target = np.asarray(metadata["scene_center"], np.float64)
    reach = np.percentile(np.abs(poses[:, :3, 3]), FORWARD_SPIRAL_PERCENTILE, axis=0)
    down = poses[:, :3, 1].mean(axis=0)
    out = np.tile(np.eye(4), (n_frames, 1, 1))
    for k, theta in enumerate(2 * np.pi * turns * np.arange(n_frames) / n_frames):
        centre = reach * np.array([np.cos(theta), -np.sin(theta), -np.sin(0.5 * theta)])
        forward = target - centre
        forward /= np.linalg.norm(forward)
        right = np.cross(down, forward)
        right /= np.linalg.norm(right)
        out[k, :3, :3] = np.stack((right, np.cross(forward, right), forward), axis=1)
        out[k, :3, 3] = centre
    return out


def is_forward(metadata: dict) -> bool:
    return (metadata.get("scene_model") or {}).get("kind") == "forward"


def generated_path(metadata: dict, kind: str, fps: float | None = None,
                   seconds: float | None = None, views: list[int] | None = None) -> CameraPath:
    """A path from the model's training cameras (model frame, the training camera K); for a
    forward-facing model, orbit and spiral are `forward_spiral` (one turn, two turns):
      orbit        one turn at their mean distance and mean elevation about the scene's up
                   axis, starting at the first camera's azimuth
      spiral       SPIRAL_TURNS turns; elevation swings once between their lowest and highest
                   (at least ±SPIRAL_MIN_SWING° about the middle), distance between their
                   nearest and farthest
      interpolate  through the training poses in order (or `views`, indices), first to last:
                   slerp rotations, Catmull-Rom centres (`interpolate_cameras`)
    round(fps · seconds) frames (defaults DEFAULT_FPS, DEFAULT_SECONDS)."""
    fps = DEFAULT_FPS if fps is None else fps
    seconds = DEFAULT_SECONDS if seconds is None else seconds
    n = frame_count(fps, seconds, f"--path {kind}")
    H, W = int(metadata["height"]), int(metadata["width"])
    K = np.asarray(metadata["intrinsics"], np.float64)
    if kind == "interpolate":
        train = np.asarray(metadata["poses"], np.float64)
        views = list(range(len(train))) if views is None else list(views)
        bad = [v for v in views if not 0 <= v < len(train)]
        if bad:
            raise UserError(f"--path-views: view {bad[0]} does not exist (the model has "
                            f"{len(train)} training views, 0..{len(train) - 1})")
        if len(views) < 2:
            raise UserError("--path interpolate needs at least 2 training views")
        poses, _ = interpolate_cameras(train[views], np.zeros(len(views)), n)
    elif kind in ("orbit", "spiral") and is_forward(metadata):
        poses = forward_spiral(metadata, n, 1 if kind == "orbit" else SPIRAL_TURNS)
    elif kind in ("orbit", "spiral"):
        camera, radii, elevations = _training_orbit(metadata)
        start, s = camera.azimuth, np.arange(n) / n
        if kind == "orbit":
            azimuths, els = start + 360.0 * s, np.full(n, elevations.mean())
            dists = np.full(n, radii.mean())
        else:
            middle = 0.5 * (elevations.min() + elevations.max())
            swing = max(0.5 * (elevations.max() - elevations.min()), SPIRAL_MIN_SWING)
            azimuths = start + 360.0 * SPIRAL_TURNS * s
            els = middle + swing * np.sin(2 * np.pi * s)
            dists = (0.5 * (radii.min() + radii.max())
                     + 0.5 * (radii.max() - radii.min()) * np.sin(2 * np.pi * s))
        poses = np.empty((n, 4, 4))
        for i in range(n):
            camera.azimuth, camera.radius = azimuths[i], dists[i]
            camera.elevation = float(np.clip(els[i], -MAX_ELEVATION, MAX_ELEVATION))
            poses[i] = camera.pose()
    else:
        raise UserError(f"--path must be one of {', '.join(GENERATED)}, got {kind!r}")
    return CameraPath(poses, np.repeat(K[None], n, axis=0), (H, W), fps, f"--path {kind}")


# --- writing nerfstudio's camera_path.json ----------------------------------------------------

def _gl_matrix(pose, data_from_world) -> list[float]:
    return (pose_to_data_frame(pose, data_from_world) @ GL_TO_CV).reshape(-1).tolist()


def write_nerfstudio(path: str | Path, poses, fovs, hw: tuple[int, int], fps: float,
                     seconds: float, data_from_world=None, keyframes=None) -> Path:
    """Write cameras (model frame, OpenCV; vertical fovs in degrees; centred principal point)
    as nerfstudio's camera_path.json, in the data file's frame (data_from_world; None: the
    model's) and OpenGL axes, atomically. keyframes: (poses, fovs) the path was made from,
    written as its "keyframes"."""
    path = Path(path)
    H, W = hw
    if H < 1 or W < 1:
        raise UserError(f"{path}: a camera path needs a size of at least 1×1, got {W}×{H}")
    data_from_world = np.eye(4) if data_from_world is None else data_from_world
    check_writable(path)

    def entries(ps, fs, key):
        return [{key: _gl_matrix(p, data_from_world), "fov": float(f), "aspect": W / H}
                for p, f in zip(ps, fs)]

    data = {"camera_type": "perspective", "render_height": int(H), "render_width": int(W),
            "fps": float(fps), "seconds": float(seconds), "is_cycle": False,
            "smoothness_value": 0.0, "default_fov": float(fovs[0]),
            "keyframes": entries(*keyframes, "matrix") if keyframes else [],
            "camera_path": entries(poses, fovs, "camera_to_world")}
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(data, indent=1) + "\n", encoding="utf-8")
    return path


class KeyframeRecorder:
    """The window's path, GL-free: `add` the current view as a keyframe (K), `play` the path
    (P; `view` gives the pose and K of the frame to show, None when not playing), `write` it
    as camera_path.json (W). The path runs KEYFRAME_SECONDS from keyframe to keyframe at
    DEFAULT_FPS (`interpolate_cameras`); cameras are centred pinholes with the view's
    vertical field of view. Playing shows every frame once, in order: frame i + 1 is due once
    the window has shown frame i (`shown(i)`; a picture of another frame does not count) and
    1/fps has passed, so a slow render plays slower rather than skipping (or never finishing)
    frames; `due_in` is how long the window may wait. K while playing is ignored (the picture
    is the path's, not the view's). `title()` says where it stands."""

    def __init__(self, data_from_world=None, fps: float = DEFAULT_FPS,
                 seconds_per_keyframe: float = KEYFRAME_SECONDS, clock=time.perf_counter):
        self.data_from_world = (np.eye(4) if data_from_world is None
                                else np.asarray(data_from_world, np.float64))
        self.fps, self.seconds_per_keyframe, self.clock = fps, seconds_per_keyframe, clock
        self.poses: list[np.ndarray] = []
        self.fovs: list[float] = []
        self.message = ""
        self._playing: tuple[np.ndarray, np.ndarray] | None = None
        self._index, self._since, self._shown = 0, 0.0, False
        self._written = 0

    @property
    def playing(self) -> bool:
        return self._playing is not None

    def add(self, pose, K, height: int) -> None:
        """The view (pose, K at `height` rows; K None: the window has no size) as a keyframe."""
        if self._playing is not None:
            self.message = "K ignored while the path plays"
            return
        if K is None or height < 1:
            self.message = "keyframe not added: the window has no size"
            return
        self.poses.append(np.array(pose, np.float64))
        self.fovs.append(vertical_fov(K, height))
        self.message = f"keyframe {len(self.poses)} added"

    @property
    def seconds(self) -> float:
        return self.seconds_per_keyframe * (len(self.poses) - 1)

    def cameras(self) -> tuple[np.ndarray, np.ndarray]:
        """(poses [n, 4, 4], fovs [n]) of the whole path; needs 2 keyframes."""
        n = frame_count(self.fps, self.seconds, "the path")
        return interpolate_cameras(self.poses, self.fovs, n)

    def play(self) -> None:
        if len(self.poses) < 2:
            self.message = "add 2 keyframes (K) to play a path"
            return
        self._playing = self.cameras()
        self._index, self._since, self._shown = 0, self.clock(), False
        self.message = ""

    def shown(self, index: int | None) -> None:
        """The window showed a picture of path frame `index` (None: of the orbit view). Only
        the frame due counts: a late picture of an earlier one does not move the path on."""
        if self._playing is not None and index == self._index:
            self._shown = True

    def due_in(self) -> float | None:
        """Seconds until the next frame is due (0: now), None when not playing. While the
        frame due is still rendering: 1/fps (its result wakes the window sooner)."""
        if self._playing is None:
            return None
        if not self._shown:
            return 1.0 / self.fps
        return max(0.0, self._since + 1.0 / self.fps - self.clock())

    def frame(self) -> int | None:
        """Index of the frame to show while playing; None (and stopped) otherwise."""
        if self._playing is None:
            return None
        if self._shown and self.clock() - self._since >= 1.0 / self.fps:
            self._index, self._since, self._shown = self._index + 1, self.clock(), False
            if self._index >= len(self._playing[0]):
                self._playing = None
                self.message = "path played"
                return None
        return self._index

    def view(self, height: int, width: int):
        """(pose, K) of the frame due now at height × width, or None when not playing."""
        i = self.frame()
        if i is None:
            return None
        poses, fovs = self._playing
        return poses[i], intrinsics_from_vertical_fov(fovs[i], width, height)

    def write(self, folder: Path, width: int, height: int) -> Path | None:
        """The path as folder/camera_path-<time>-<n>.json at width × height; None (the reason
        in `message`) when there is no path, no size (a minimised window) or the file cannot
        be written."""
        if len(self.poses) < 2:
            self.message = "add 2 keyframes (K) to write a path"
            return None
        if width < 1 or height < 1:
            self.message = "path not written: the window has no size"
            return None
        self._written += 1
        path = Path(folder) / f"camera_path-{time.strftime('%Y%m%d-%H%M%S')}-{self._written}.json"
        try:
            poses, fovs = self.cameras()
            write_nerfstudio(path, poses, fovs, (height, width), self.fps, self.seconds,
                             self.data_from_world, keyframes=(self.poses, self.fovs))
        except UserError as error:
            self.message = f"path not written: {error}"
            return None
        self.message = f"path -> {path.name}"
        return path

    def title(self) -> str:
        """What the window title shows of the path ("" before the first keyframe)."""
        if self._playing is not None:
            text = f"path: playing {self._index + 1}/{len(self._playing[0])}"
        elif not self.poses and not self.message:
            return ""
        else:
            text = f"path: {len(self.poses)} keyframes"
        return f"{text} ({self.message})" if self.message else text

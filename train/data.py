"""Scenes: posed images from the course npz, tiny_nerf npz, Blender folders or the built-in scene.

Torch-free (numpy, Pillow, json) so the viewer, export and the benchmarks can import it cheaply.

Every loader returns a `Scene` in the project's conventions (DESIGN.md): images float32 [N, H, W, 3]
in [0, 1], camera-to-world poses [N, 4, 4] in OpenCV axes (x right, y down, z forward), intrinsics
K [3, 3] with pixel (u, v) = (column, row) at integer coordinates. Everything a loader reads is
validated; a bad input raises `export.files.UserError` with one line naming the file.

Pixel centres: the files (course and tiny_nerf npz, Blender) come from Blender, whose principal
point is given in image-plane coordinates, where pixel u covers [u, u + 1) and cx = W/2 is the
image's centre; in the project's convention the centre of pixel u is u itself. Loaders therefore
subtract ½ from cx and cy (`from_file_intrinsics`) and `save_course_npz` adds it back. Rays
through the file's cx would pass half a pixel off every pixel's centre: a different shift in
world space for every camera, which cost 2.4–4.5 dB on held-out lego views (BENCHMARKS.md).

Sources, chosen by what `load_scene`'s argument is:
    course npz    keys images, poses, intrinsics (+ optional near, far; defaults 0.667 / 2)
    tiny_nerf npz keys images, poses (OpenGL axes), focal; near 2, far 6; cx = W/2, cy = H/2
    Blender folder transforms_train.json + RGBA PNGs (OpenGL axes, camera_angle_x), translations
                  scaled by 1/3 so the course near 0.667 / far 2 apply; frames in the JSON's order
    "procedural"  the built-in analytic scene (train/procedural.py)
"""

from __future__ import annotations

import json
import math
import os
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image

from export.files import UserError, atomic_path
from export.posefile import from_file_intrinsics, to_file_intrinsics

COURSE_NEAR = 0.667
COURSE_FAR = 2.0
TINY_NERF_NEAR = 2.0
TINY_NERF_FAR = 6.0
BLENDER_SCALE = 1.0 / 3.0
"""Default translation scale for Blender scenes: radius ~4.03 -> 1.344, the course's cameras."""
PROCEDURAL_NAME = "procedural"
DEFAULT_HOLDOUT_COUNT = 5
ROTATION_TOL = 1e-3
"""|RᵀR − I| and |det R − 1| allowed in a pose (float32 files round-trip to ~1e-7)."""

BACKGROUNDS = {"black": (0.0, 0.0, 0.0), "white": (1.0, 1.0, 1.0)}
# OpenGL camera (x right, y up, z backward) -> OpenCV (x right, y down, z forward): negate y, z.
_GL_TO_CV = np.diag([1.0, -1.0, -1.0, 1.0])


@dataclass
class Scene:
    """A set of posed images that share one camera model."""

    images: np.ndarray
    """[N, H, W, 3] float32 in [0, 1], already composited over `background`."""
    poses: np.ndarray
    """[N, 4, 4] float32 camera-to-world, OpenCV axes (x right, y down, z forward)."""
    intrinsics: np.ndarray
    """[3, 3] float32 K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], pixel centres at integers
    (a file's cx − ½: see the module docstring)."""
    near: float
    """Depth of the first sample along every ray (t along the un-normalised direction)."""
    far: float
    """Depth of the last sample."""
    name: str
    """Where the scene came from (a file, a folder, or "procedural")."""
    background: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """RGB colour the images show where nothing is (what RGBA inputs were composited over)."""

    @property
    def H(self) -> int:
        return int(self.images.shape[1])

    @property
    def W(self) -> int:
        return int(self.images.shape[2])

    @property
    def n_views(self) -> int:
        return int(self.images.shape[0])

    def scene_bounds(self) -> tuple[np.ndarray, float]:
        """(center [3], radius): a sphere that every camera sees between `near` and `far`.

        center: the least-squares point closest to all optical axes (the rays through (cx, cy)),
        i.e. where the cameras look; falls back to the mean camera position moved forward by
        (near + far)/2 when the axes are (nearly) parallel.
        radius: the largest r with near <= |camera − center| − r and |camera − center| + r <= far
        for every camera, so the sphere lies within the sampled depth range (up to the difference
        between distance and z-depth off the axis); (far − near)/2 when no such r > 0 exists.
        The course's lego cameras (radius 1.344, near 0.667, far 2) give center ≈ 0, r ≈ 0.656.
        """
        centres = self.poses[:, :3, 3].astype(np.float64)  # [N, 3]
        axes = self.poses[:, :3, 2].astype(np.float64)
        axes /= np.linalg.norm(axes, axis=1, keepdims=True)
        # Σ (I − a aᵀ) c = Σ (I − a aᵀ) o: the normal equations of Σ distance(c, axis_i)².
        projectors = np.eye(3) - axes[:, :, None] * axes[:, None, :]  # [N, 3, 3]
        lhs = projectors.sum(axis=0)
        rhs = np.einsum("nij,nj->i", projectors, centres)
        eigenvalues = np.linalg.eigvalsh(lhs)
        if eigenvalues[0] > 1e-6 * max(eigenvalues[-1], 1e-12):
            center = np.linalg.solve(lhs, rhs)
        else:
            center = (centres + 0.5 * (self.near + self.far) * axes).mean(axis=0)
        distances = np.linalg.norm(centres - center, axis=1)
        radius = float(np.min(np.minimum(distances - self.near, self.far - distances)))
        if radius <= 0:
            radius = 0.5 * (self.far - self.near)
        return center.astype(np.float32), radius


def load_scene(
    path_or_name: str | os.PathLike,
    size: int | None = None,
    background: str | tuple[float, float, float] = "black",
    scale: float | None = None,
) -> Scene:
    """Load a scene from a course/tiny_nerf `.npz`, a Blender folder, or "procedural".

    size: output image width W (height keeps the aspect ratio); images are box-filtered
        (integer factors average blocks exactly) and K is scaled with them. None keeps the size
        of the source (procedural: 100).
    background: "black", "white" or an RGB triple in [0, 1]; RGBA sources are composited over it
        (straight alpha), the procedural scene too; for RGB sources it records what they show.
    scale: multiplies camera translations and near/far. None means the source's default:
        1/3 for Blender folders (so near 0.667 / far 2 apply), 1 for everything else.
    """
    background_rgb = _parse_background(background)
    if size is not None and (isinstance(size, bool) or not isinstance(size, (int, np.integer))
                             or size < 1):
        raise UserError(f"--size must be a positive integer, got {size!r}")
    if scale is not None and not (math.isfinite(scale) and scale > 0):
        raise UserError(f"--scale must be a positive finite number, got {scale!r}")

    if str(path_or_name) == PROCEDURAL_NAME and not Path(path_or_name).exists():
        from train.procedural import make_procedural_scene

        scene = make_procedural_scene(size=100 if size is None else int(size),
                                      background=background_rgb)
        return _rescaled(scene, scale)

    path = Path(path_or_name)
    if not path.exists():
        raise UserError(f"{path}: no such file or folder (expected a scene .npz, a Blender "
                        f"folder or '{PROCEDURAL_NAME}')")
    if path.is_dir() or (path.name.startswith("transforms") and path.suffix == ".json"):
        return load_blender(path, size=size, background=background_rgb,
                            scale=BLENDER_SCALE if scale is None else scale)
    if path.suffix.lower() == ".npz":
        return _rescaled(load_npz(path, size=size, background=background_rgb), scale)
    raise UserError(f"{path}: not a scene (expected a .npz file, a Blender folder with "
                    f"transforms_train.json, or '{PROCEDURAL_NAME}')")


def load_npz(
    path: str | os.PathLike,
    size: int | None = None,
    background: tuple[float, float, float] = (0.0, 0.0, 0.0),
) -> Scene:
    """Course npz (images, poses, intrinsics [, near, far]) or tiny_nerf npz (images, poses, focal).

    Course: poses already OpenCV. tiny_nerf: poses OpenGL (converted here), near 2, far 6,
    K from focal with cx = W/2, cy = H/2. images float in [0, 1] or uint8, RGB or RGBA.
    Either K moves to pixel centres at integers (cx − ½, cy − ½; module docstring).
    """
    path = Path(path)
    arrays = _read_npz(path)
    keys = set(arrays)
    if {"images", "poses", "intrinsics"} <= keys:
        kind = "course"
    elif {"images", "poses", "focal"} <= keys:
        kind = "tiny_nerf"
    else:
        raise UserError(f"{path}: wrong keys {sorted(keys)} (expected images, poses, intrinsics "
                        f"for the course format or images, poses, focal for tiny_nerf)")

    images = _as_rgb(path, arrays["images"], background)
    n_views, H, W = images.shape[:3]
    if kind == "course":
        poses = _check_poses(path, arrays["poses"], n_views)
        intrinsics = from_file_intrinsics(_check_intrinsics(path, arrays["intrinsics"]))
        near = _scalar(path, arrays, "near", COURSE_NEAR)
        far = _scalar(path, arrays, "far", COURSE_FAR)
    else:
        poses = _check_poses(path, arrays["poses"], n_views) @ _GL_TO_CV
        focal = np.asarray(arrays["focal"], dtype=np.float64).reshape(-1)
        if focal.size != 1 or not np.isfinite(focal[0]) or focal[0] <= 0:
            raise UserError(f"{path}: 'focal' must be one positive number, got shape "
                            f"{np.shape(arrays['focal'])}")
        intrinsics = from_file_intrinsics(_intrinsics(float(focal[0]), W / 2, H / 2))
        near, far = TINY_NERF_NEAR, TINY_NERF_FAR
    if not near < far:
        raise UserError(f"{path}: near {near} must be less than far {far}")
    if size is not None and size != W:
        images, intrinsics = resize_images(images, intrinsics, size)
    return Scene(images=images, poses=poses.astype(np.float32),
                 intrinsics=intrinsics.astype(np.float32), near=float(near), far=float(far),
                 name=str(path), background=background)


def load_blender(
    path: str | os.PathLike,
    size: int | None = None,
    background: tuple[float, float, float] = (0.0, 0.0, 0.0),
    scale: float = BLENDER_SCALE,
) -> Scene:
    """A nerf_synthetic folder: transforms_train.json (camera_angle_x, OpenGL transform_matrix).

    path: the folder, or its transforms_*.json. Frames keep the JSON's order (lego_100.npz does:
    r_0 … r_6, r_8, …, not the file names sorted). Each RGBA PNG is composited over `background`
    at full resolution, then box-downscaled to `size`. focal = 0.5·W / tan(0.5·camera_angle_x)
    at the loaded W, cx = W/2, cy = H/2, then − ½ (pixel centres at integers). Translations
    and near/far are multiplied by `scale` (at the default 1/3, near/far are exactly the
    course's 0.667 / 2).
    """
    path = Path(path)
    transforms = path / "transforms_train.json" if path.is_dir() else path
    folder = transforms.parent
    if not transforms.is_file():
        contents = "empty folder" if path.is_dir() and not any(path.iterdir()) else "folder"
        raise UserError(f"{path}: no transforms_train.json in {contents} (not a Blender scene)")
    try:
        meta = json.loads(transforms.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise UserError(f"{transforms}: not readable JSON ({_first_line(error)})") from None
    if not isinstance(meta, dict) or "camera_angle_x" not in meta or "frames" not in meta:
        raise UserError(f"{transforms}: needs 'camera_angle_x' and 'frames'")
    frames = meta["frames"]
    if not isinstance(frames, list) or not frames:
        raise UserError(f"{transforms}: 'frames' is empty")
    try:
        angle = float(meta["camera_angle_x"])
    except (TypeError, ValueError):
        angle = float("nan")
    if not (0 < angle < math.pi):
        raise UserError(f"{transforms}: camera_angle_x must be in (0, π), got "
                        f"{meta['camera_angle_x']!r}")

    images, matrices, first_png = [], [], None
    for index, frame in enumerate(frames):
        if not (isinstance(frame, dict) and "file_path" in frame and "transform_matrix" in frame):
            raise UserError(f"{transforms}: frame {index} needs 'file_path' and 'transform_matrix'")
        try:
            matrices.append(np.asarray(frame["transform_matrix"], dtype=np.float64))
        except (TypeError, ValueError):
            raise UserError(f"{transforms}: frame {index} transform_matrix is not a 4x4 "
                            f"matrix") from None
        png = _frame_png(folder, str(frame["file_path"]))
        image = _read_png(png)  # [H, W, 3|4] at full resolution
        if first_png is None:
            first_png, (H, W) = png, image.shape[:2]
            intrinsics = from_file_intrinsics(
                _intrinsics(0.5 * W / math.tan(0.5 * angle), W / 2, H / 2))
        elif image.shape[:2] != (H, W):
            raise UserError(f"{png}: size {image.shape[1]}x{image.shape[0]} differs from "
                            f"{first_png.name}'s {W}x{H}")
        # composite at full resolution first: averaging straight-alpha colour would bleed
        images.append(_composite(image, background))
        if size is not None and size != W:
            resized, K = resize_images(images[-1][None], intrinsics, size)
            images[-1] = resized[0]
    if size is not None and size != W:
        intrinsics = K

    try:
        stacked = np.stack(matrices)
    except ValueError:
        raise UserError(f"{transforms}: transform_matrix entries differ in shape") from None
    poses = _check_poses(transforms, stacked, len(frames)) @ _GL_TO_CV
    poses[:, :3, 3] *= scale
    ratio = scale / BLENDER_SCALE
    return Scene(images=np.stack(images).astype(np.float32), poses=poses.astype(np.float32),
                 intrinsics=intrinsics.astype(np.float32), near=COURSE_NEAR * ratio,
                 far=COURSE_FAR * ratio, name=str(path), background=background)


def save_course_npz(scene: Scene, path: str | os.PathLike) -> None:
    """Write the course format atomically: images float32 [N, H, W, 3], poses [N, 4, 4],
    intrinsics [3, 3] (in the file convention, cx + ½), near and far as 0-d float32 arrays.
    `load_scene` reads it back."""
    with atomic_path(path) as tmp:
        np.savez(tmp,
                 images=np.asarray(scene.images, dtype=np.float32),
                 poses=np.asarray(scene.poses, dtype=np.float32),
                 intrinsics=to_file_intrinsics(scene.intrinsics).astype(np.float32),
                 near=np.float32(scene.near), far=np.float32(scene.far))


def split_views(
    n_views: int, holdout: list[int] | tuple[int, ...] | np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """(train_idx, test_idx), both sorted int64 arrays that partition range(n_views).

    holdout: the test views. None: min(5, n_views − 1) indices spread evenly from the first
    to the last view (np.linspace rounded, deduplicated; 100 views -> 0, 25, 50, 74, 99).
    """
    if n_views < 1:
        raise UserError(f"a scene needs at least one view, got {n_views}")
    if holdout is None:
        count = min(DEFAULT_HOLDOUT_COUNT, n_views - 1)
        test = np.unique(np.round(np.linspace(0, n_views - 1, count)).astype(np.int64))
    else:
        values = list(np.asarray(holdout).reshape(-1))
        if not all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) for v in values):
            raise UserError(f"--holdout must be view indices (integers), got {list(holdout)!r}")
        test = np.asarray(values, dtype=np.int64)
        bad = test[(test < 0) | (test >= n_views)]
        if bad.size:
            raise UserError(f"--holdout index {int(bad[0])} is out of range: the scene has "
                            f"{n_views} views (0..{n_views - 1})")
        if np.unique(test).size != test.size:
            raise UserError(f"--holdout lists a view twice: {test.tolist()}")
        test = np.sort(test)
    train = np.setdiff1d(np.arange(n_views, dtype=np.int64), test)
    if train.size == 0:
        raise UserError(f"--holdout leaves no training views (all {n_views} are held out)")
    return train, test


def resize_images(
    images: np.ndarray, intrinsics: np.ndarray, size: int
) -> tuple[np.ndarray, np.ndarray]:
    """Box-filter images [N, H, W, C] to width `size` (height keeps the aspect ratio).

    An integral factor W / size (and H / H') averages factor×factor blocks exactly; otherwise
    Pillow's BOX filter per channel. Returns (images [N, H', W', C] float32, K [3, 3] for the
    resized images: fx scaled by s = W'/W and cx' = (cx + ½)·s − ½ (fy, cy likewise with H'/H),
    which sends the image plane onto itself, pixel centres at integers in both.
    """
    N, H, W, C = images.shape
    new_W, new_H = int(size), max(1, round(H * size / W))
    images = np.asarray(images, dtype=np.float32)
    if W % new_W == 0 and H % new_H == 0 and W // new_W == H // new_H:
        f = W // new_W
        resized = images.reshape(N, new_H, f, new_W, f, C).mean(axis=(2, 4), dtype=np.float64)
    else:
        resized = np.empty((N, new_H, new_W, C), dtype=np.float32)
        for n in range(N):
            for c in range(C):
                channel = Image.fromarray(np.ascontiguousarray(images[n, :, :, c]), mode="F")
                resized[n, :, :, c] = np.asarray(channel.resize((new_W, new_H), Image.BOX))
    K = to_file_intrinsics(intrinsics)
    K[0] *= new_W / W
    K[1] *= new_H / H
    return np.clip(resized, 0.0, 1.0).astype(np.float32), from_file_intrinsics(K)


# ---------------------------------------------------------------------------------------------
# helpers: reading and validating


def _parse_background(background) -> tuple[float, float, float]:
    if isinstance(background, str):
        if background not in BACKGROUNDS:
            raise UserError(f"--background must be one of {', '.join(BACKGROUNDS)} or an RGB "
                            f"triple, got {background!r}")
        return BACKGROUNDS[background]
    try:
        rgb = tuple(float(x) for x in background)
    except (TypeError, ValueError):
        rgb = ()
    if len(rgb) != 3 or not all(0.0 <= x <= 1.0 for x in rgb):
        raise UserError(f"--background must be black, white or 3 numbers in [0, 1], "
                        f"got {background!r}")
    return rgb


def _rescaled(scene: Scene, scale: float | None) -> Scene:
    if scale is None or scale == 1.0:
        return scene
    scene.poses = scene.poses.copy()
    scene.poses[:, :3, 3] *= scale
    scene.near, scene.far = scene.near * scale, scene.far * scale
    return scene


def _first_line(error: BaseException) -> str:
    text = str(error).strip()
    return text.splitlines()[0][:120] if text else type(error).__name__


def _read_npz(path: Path) -> dict[str, np.ndarray]:
    """Every array of an npz, read eagerly so truncation shows up here, as a UserError."""
    try:
        with open(path, "rb") as file:
            magic = file.read(6)
    except OSError as error:
        raise UserError(f"{path}: cannot read ({error.strerror})") from None
    if magic.startswith(b"\x93NUMPY"):
        raise UserError(f"{path}: a single .npy array, not an npz archive of named arrays")
    if not magic.startswith(b"PK"):
        raise UserError(f"{path}: not an npz archive (not a zip file)")
    try:
        archive = np.load(path, allow_pickle=False)
        try:
            return {key: archive[key] for key in archive.files}
        finally:
            archive.close()
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, zipfile.LargeZipFile) as error:
        if "allow_pickle" in str(error):
            raise UserError(f"{path}: holds pickled Python objects, not plain arrays") from None
        raise UserError(f"{path}: not a readable npz, truncated or corrupt "
                        f"({_first_line(error)})") from None


def _as_rgb(source: Path, images: np.ndarray, background) -> np.ndarray:
    """[N, H, W, 3|4] uint8 or float in [0, 1] -> float32 [N, H, W, 3] over `background`."""
    if images.ndim != 4 or images.shape[-1] not in (3, 4) or 0 in images.shape:
        raise UserError(f"{source}: 'images' must be [N, H, W, 3 or 4], got shape "
                        f"{list(images.shape)}")
    if images.dtype == np.uint8:
        images = images.astype(np.float32) / 255.0
    elif np.issubdtype(images.dtype, np.floating):
        images = images.astype(np.float32)
        if not np.isfinite(images).all():
            raise UserError(f"{source}: 'images' contains NaN or infinite values")
        low, high = float(images.min()), float(images.max())
        if low < -1e-6 or high > 1 + 1e-6:
            raise UserError(f"{source}: float 'images' must lie in [0, 1], found "
                            f"[{low:.4g}, {high:.4g}]")
        images = np.clip(images, 0.0, 1.0)
    else:
        raise UserError(f"{source}: 'images' must be uint8 or float, got {images.dtype}")
    return _composite(images, background)


def _composite(images: np.ndarray, background) -> np.ndarray:
    """[..., 3|4] float in [0, 1]; straight (not premultiplied) alpha over `background`."""
    if images.shape[-1] == 3:
        return images
    alpha = images[..., 3:]
    return (images[..., :3] * alpha
            + np.asarray(background, dtype=np.float32) * (1.0 - alpha)).astype(np.float32)


def _check_poses(source: Path, poses: np.ndarray, n_views: int) -> np.ndarray:
    """[N, 4, 4] or [N, 3, 4] finite rigid transforms -> float64 [N, 4, 4]."""
    poses = np.asarray(poses)
    if poses.ndim != 3 or poses.shape[1:] not in ((4, 4), (3, 4)):
        raise UserError(f"{source}: poses must be [N, 4, 4], got shape {list(poses.shape)}")
    if poses.shape[0] != n_views:
        raise UserError(f"{source}: {poses.shape[0]} poses for {n_views} images")
    if not np.issubdtype(poses.dtype, np.number):
        raise UserError(f"{source}: poses must be numbers, got {poses.dtype}")
    poses = poses.astype(np.float64)
    bad = np.flatnonzero(~np.isfinite(poses).all(axis=(1, 2)))
    if bad.size:
        raise UserError(f"{source}: pose {bad[0]} contains NaN or infinite values")
    if poses.shape[1] == 3:
        bottom = np.broadcast_to(np.array([0.0, 0.0, 0.0, 1.0]), (n_views, 1, 4))
        poses = np.concatenate((poses, bottom), axis=1)
    rotations = poses[:, :3, :3]
    gram_error = np.abs(rotations.transpose(0, 2, 1) @ rotations - np.eye(3)).max(axis=(1, 2))
    det_error = np.abs(np.linalg.det(rotations) - 1.0)
    row_error = np.abs(poses[:, 3] - np.array([0.0, 0.0, 0.0, 1.0])).max(axis=1)
    bad = np.flatnonzero((gram_error > ROTATION_TOL) | (det_error > ROTATION_TOL)
                         | (row_error > ROTATION_TOL))
    if bad.size:
        i = bad[0]
        raise UserError(f"{source}: pose {i} is not a rigid camera-to-world transform "
                        f"(|RᵀR − I| = {gram_error[i]:.2g}, det R = "
                        f"{np.linalg.det(rotations[i]):.4g}, bottom row {poses[i, 3].tolist()})")
    return poses


def _check_intrinsics(source: Path, intrinsics: np.ndarray) -> np.ndarray:
    K = np.asarray(intrinsics)
    if K.shape != (3, 3) or not np.issubdtype(K.dtype, np.number):
        raise UserError(f"{source}: intrinsics must be a 3x3 matrix, got shape {list(K.shape)}")
    K = K.astype(np.float64)
    if not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise UserError(f"{source}: intrinsics need finite values and fx, fy > 0")
    return K


def _scalar(source: Path, arrays: dict, key: str, default: float) -> float:
    if key not in arrays:
        return default
    value = np.asarray(arrays[key])
    if value.size != 1 or not np.issubdtype(value.dtype, np.number) \
            or not np.isfinite(value).all() or float(value.reshape(-1)[0]) < 0:
        raise UserError(f"{source}: '{key}' must be one finite non-negative number")
    return float(value.reshape(-1)[0])


def _intrinsics(focal: float, cx: float, cy: float) -> np.ndarray:
    return np.array([[focal, 0.0, cx], [0.0, focal, cy], [0.0, 0.0, 1.0]])


def _frame_png(folder: Path, file_path: str) -> Path:
    """nerf_synthetic's file_path is relative to the folder and usually has no extension."""
    candidate = folder / file_path
    return candidate if candidate.suffix.lower() == ".png" else candidate.with_name(
        candidate.name + ".png")


def _read_png(path: Path) -> np.ndarray:
    """[H, W, 3|4] float32 in [0, 1]."""
    if not path.is_file():
        raise UserError(f"{path}: missing image (listed in transforms_train.json)")
    try:
        with Image.open(path) as image:
            image.load()
            if image.mode not in ("RGB", "RGBA"):
                image = image.convert("RGBA" if "A" in image.getbands() else "RGB")
            pixels = np.asarray(image)
    except (OSError, ValueError, Image.DecompressionBombError) as error:
        raise UserError(f"{path}: not a readable image ({_first_line(error)})") from None
    if pixels.dtype != np.uint8:
        raise UserError(f"{path}: expected 8-bit RGB(A), got {pixels.dtype}")
    return pixels.astype(np.float32) / 255.0

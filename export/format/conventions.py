"""Every geometric and numeric convention the project's readers, writers and renderers share.

Pixels. The project puts pixel (u, v) = (column, row) at integer coordinates: pixel u covers
[u − ½, u + ½) and an image of width W spans [−½, W − ½). Files (course and tiny_nerf npz,
Blender folders, transforms.json, the poses files we write) give the principal point in
image-plane coordinates, as Blender renders: pixel u covers [u, u + 1) and cx = W/2 is the
image's centre. The file layer converts once (`from_file_intrinsics` on read, `to_file_intrinsics`
on write); rays through a file's own cx would pass half a pixel off every pixel's centre, a
different world-space shift per camera (what that cost is in BENCHMARKS.md).

Axes. Camera-to-world poses [4, 4] in OpenCV axes (x right, y down, z forward). OpenGL / Blender /
nerfstudio cameras (x right, y up, z backward) convert with `GL_TO_CV` on the right.

Frames. A loader may scale (and move) the data file's world to suit the sampler (Blender folders
are scaled by 1/3 so the course's near/far apply). The model's metadata carries the similarity
`data_from_world` ([4, 4], model world -> data file); meshes, point clouds and camera paths are
written and read in the data file's frame through `to_data_frame` / `pose_to_data_frame`, so they
line up with the user's cameras.

Compositing. δ_N = LAST_DELTA: the last sample absorbs what is left of the ray.
"""

from __future__ import annotations

import math

import numpy as np

PIXEL_CENTER = 0.5
"""Where a pixel's centre lies in a file's image-plane coordinates (pixel u covers [u, u + 1))."""

LAST_DELTA = 1e9
"""δ of the last sample on every ray, in the torch reference, the numpy skipping code and the
compute shader alike (the shader receives it as a #define from viewer/compositor.py)."""

GL_TO_CV = np.diag([1.0, -1.0, -1.0, 1.0])
"""Right-multiply a camera-to-world pose in OpenGL axes (x right, y up, z backward) to get it in
OpenCV axes (negate the camera's y and z); it is its own inverse."""


def scaling(scale: float) -> np.ndarray:
    """[4, 4] float64 that multiplies positions by `scale`: what a loader that scales camera
    translations by `scale` does to the data file's world frame."""
    return np.diag([scale, scale, scale, 1.0])


def to_data_frame(points, data_from_world) -> np.ndarray:
    """Points [..., 3] in the model's world frame -> the data file's frame (its own scale and
    origin), through the [4, 4] similarity `data_from_world` the model's metadata carries."""
    T = np.asarray(data_from_world, np.float64)
    return np.asarray(points, np.float64) @ T[:3, :3].T + T[:3, 3]


def from_data_frame(points, data_from_world) -> np.ndarray:
    """The inverse of `to_data_frame`: data-file points [..., 3] -> the model's world frame."""
    return to_data_frame(points, np.linalg.inv(np.asarray(data_from_world, np.float64)))


def pose_to_data_frame(pose, data_from_world) -> np.ndarray:
    """A camera-to-world pose [4, 4] (or [N, 4, 4]) of the model's frame -> the data file's: the
    centre maps as a point, the axes turn with the similarity's rotation (its scale removed, so
    the pose stays rigid)."""
    T = np.asarray(data_from_world, np.float64)
    scale = np.cbrt(np.linalg.det(T[:3, :3]))
    out = np.array(pose, np.float64)
    out[..., :3, :3] = (T[:3, :3] / scale) @ out[..., :3, :3]
    out[..., :3, 3] = to_data_frame(out[..., :3, 3], T)
    return out


def pose_from_data_frame(pose, data_from_world) -> np.ndarray:
    """The inverse of `pose_to_data_frame`."""
    return pose_to_data_frame(pose, np.linalg.inv(np.asarray(data_from_world, np.float64)))


def from_file_intrinsics(K) -> np.ndarray:
    """A file's K [3, 3] -> the project's: cx, cy − ½. Returns a float64 copy."""
    K = np.array(K, dtype=np.float64)
    K[:2, 2] -= PIXEL_CENTER
    return K


def to_file_intrinsics(K) -> np.ndarray:
    """The inverse of `from_file_intrinsics` (cx, cy + ½), for writing. A float64 copy."""
    K = np.array(K, dtype=np.float64)
    K[:2, 2] += PIXEL_CENTER
    return K


def intrinsics_from_fov(camera_angle_x: float, width: int, height: int) -> np.ndarray:
    """The project's K [3, 3] float64 for a pinhole camera with horizontal field of view
    `camera_angle_x` (radians, Blender's key), square pixels and the principal point at the
    image's centre."""
    focal = 0.5 * width / math.tan(0.5 * camera_angle_x)
    return from_file_intrinsics([[focal, 0.0, 0.5 * width], [0.0, focal, 0.5 * height],
                                 [0.0, 0.0, 1.0]])


def intrinsics_from_vertical_fov(fov_degrees: float, width: int, height: int) -> np.ndarray:
    """The project's K for a centred pinhole with square pixels and this vertical field of
    view in degrees (nerfstudio's and instant-ngp's `fov`)."""
    focal = 0.5 * height / math.tan(0.5 * math.radians(fov_degrees))
    return from_file_intrinsics([[focal, 0.0, 0.5 * width], [0.0, focal, 0.5 * height],
                                 [0.0, 0.0, 1.0]])


def vertical_fov(K, height: int) -> float:
    """Degrees: the vertical field of view of K for images `height` pixels tall."""
    return math.degrees(2.0 * math.atan(0.5 * height / float(np.asarray(K)[1, 1])))


def scale_intrinsics(K, from_hw: tuple[int, int], to_hw: tuple[int, int]) -> np.ndarray:
    """K [3, 3] of a camera whose images have size from_hw = (H, W), for the same camera's
    images resized to to_hw = (H', W'). Returns [3, 3] float64.

    fx scales by s = W'/W and cx' = (cx + ½)·s − ½ (fy, cy likewise with H'/H): the map that
    sends the image [−½, W − ½) onto the new one, so the new image sees exactly what the old
    one saw (same field of view, same principal point; pixels stretch if the aspect changes).
    """
    K = np.array(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"K must be [3, 3], got {list(K.shape)}")
    (H, W), (H2, W2) = from_hw, to_hw
    if min(H, W, H2, W2) < 1:
        raise ValueError(f"image sizes must be positive, got {from_hw} -> {to_hw}")
    K = to_file_intrinsics(K)  # image-plane coordinates, where scaling is exact
    K[0, :] *= W2 / W  # fx, skew, cx
    K[1, :] *= H2 / H  # fy, cy
    return from_file_intrinsics(K)


def view_intrinsics(K, from_hw: tuple[int, int], to_hw: tuple[int, int]) -> np.ndarray:
    """K [3, 3] of a camera (image size from_hw) for a *view* of size to_hw, e.g. a resized
    window. Same aspect ratio: exactly `scale_intrinsics`. Another aspect: pixels stay square,
    the vertical field of view follows the height, and the extra (or missing) width is added
    (cut) symmetrically, so nothing is stretched."""
    (H, W), (H2, W2) = from_hw, to_hw
    if min(H, W, H2, W2) < 1:
        raise ValueError(f"image sizes must be positive, got {from_hw} -> {to_hw}")
    if H2 * W == W2 * H:
        return scale_intrinsics(K, from_hw, to_hw)
    scale = H2 / H
    K = to_file_intrinsics(K)
    K[:2, :] *= scale  # one scale for both axes keeps pixels square
    K[0, 2] += 0.5 * (W2 - W * scale)
    return from_file_intrinsics(K)


def scene_radius(camera_centres, center, near: float, far: float) -> float:
    """Radius of the sphere around `center` that every camera sees between near and far: the
    largest r with near <= |camera − center| − r and |camera − center| + r <= far for every
    camera; (far − near)/2 when no such r > 0 exists. camera_centres: [N, 3]; center: [3]."""
    distances = np.linalg.norm(np.asarray(camera_centres, np.float64)
                               - np.asarray(center, np.float64), axis=-1)
    radius = float(np.min(np.minimum(distances - near, far - distances)))
    return radius if radius > 0 else 0.5 * (far - near)


def psnr_from_mse(mse: float, peak: float = 1.0) -> float:
    """PSNR = 10·log10(R² / MSE) in dB, R the peak pixel value; +inf for a perfect match."""
    mse = float(mse)
    if not mse >= 0:
        raise ValueError(f"mse must be >= 0, got {mse}")
    if mse == 0:
        return math.inf
    return 10.0 * math.log10(peak * peak / mse)


def psnr(rendered, target) -> float:
    """PSNR in dB of two images in [0, 1] of the same shape (the mean over every value)."""
    rendered = np.asarray(rendered, np.float64)
    target = np.asarray(target, np.float64)
    if rendered.shape != target.shape:
        raise ValueError(f"shapes differ: {list(rendered.shape)} vs {list(target.shape)}")
    return psnr_from_mse(float(np.mean((rendered - target) ** 2)))

"""Reading a course-format .npz of poses to render (torch-free)."""

from __future__ import annotations

import zipfile
from pathlib import Path

import numpy as np

from export.files import UserError

PIXEL_CENTER = 0.5
"""Where a pixel's centre lies in a file's image-plane coordinates (pixel u covers [u, u + 1))."""


def from_file_intrinsics(K) -> np.ndarray:
    """A file's K -> the project's: cx, cy − ½. Returns a float64 copy.

    Files (course and tiny_nerf npz, Blender folders, the poses files we write) give the
    principal point in image-plane coordinates, as Blender renders: pixel u covers [u, u + 1)
    and cx = W/2 is the image's centre. The project puts pixel centres at integers (DESIGN.md),
    so rays through the file's own cx would pass half a pixel off every pixel's centre.
    """
    K = np.array(K, dtype=np.float64)
    K[:2, 2] -= PIXEL_CENTER
    return K


def to_file_intrinsics(K) -> np.ndarray:
    """The inverse of `from_file_intrinsics` (cx, cy + ½), for writing. A float64 copy."""
    K = np.array(K, dtype=np.float64)
    K[:2, 2] += PIXEL_CENTER
    return K


def read_poses_file(path: str | Path) -> dict:
    """A course-format .npz to render: `poses` [N, 4, 4] (or [N, 3, 4]) required, `images`
    [N, H, W, 3|4] (uint8 or float) and `intrinsics` [3, 3] optional. Returns float32 arrays
    poses, and images [N, H, W, 3] / intrinsics when present (moved to pixel centres at integers,
    `from_file_intrinsics`). UserError naming the file otherwise.

    Shared by `nerf-train render` and `nerf-view --poses` (torch-free, so the viewer can use it).
    """
    path = Path(path)
    if not path.is_file():
        raise UserError(f"{path}: no such poses file")
    if not zipfile.is_zipfile(path):
        raise UserError(f"{path}: not a readable .npz (not a zip archive)")
    try:
        with np.load(path) as data:
            arrays = {key: data[key] for key in data.files}
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as error:
        reason = " ".join(str(error).split())[:120] or type(error).__name__
        raise UserError(f"{path}: not a readable .npz ({reason})") from None
    poses = arrays.get("poses")
    if poses is None:
        raise UserError(f"{path}: no 'poses' array (keys: {sorted(arrays)})")
    if poses.ndim != 3 or poses.shape[1:] not in ((4, 4), (3, 4)) or len(poses) == 0:
        raise UserError(f"{path}: 'poses' must be [N, 4, 4], got {list(poses.shape)}")
    if not np.isfinite(poses).all():
        raise UserError(f"{path}: 'poses' contains NaN or infinity")
    if poses.shape[1] == 3:
        bottom = np.broadcast_to(np.array([0.0, 0.0, 0.0, 1.0]), (len(poses), 1, 4))
        poses = np.concatenate((poses, bottom), axis=1)
    out = {"poses": poses.astype(np.float32)}
    images = arrays.get("images")
    if images is not None:
        if images.ndim != 4 or images.shape[0] != len(poses) or images.shape[-1] not in (3, 4):
            raise UserError(f"{path}: 'images' must be [N, H, W, 3] matching poses, "
                            f"got {list(images.shape)}")
        scale = 255.0 if images.dtype == np.uint8 else 1.0
        out["images"] = (images.astype(np.float32) / scale)[..., :3]
    if "intrinsics" in arrays:
        K = arrays["intrinsics"].astype(np.float32)
        if K.shape != (3, 3) or not np.isfinite(K).all():
            raise UserError(f"{path}: 'intrinsics' must be a finite [3, 3] matrix")
        out["intrinsics"] = from_file_intrinsics(K).astype(np.float32)
    return out

"""The course-format .npz: the one reader and the one writer of posed images (torch-free).

    images      [N, H, W, 3|4] uint8 or float in [0, 1]   (RGBA: straight alpha)
    poses       [N, 4, 4] (or [N, 3, 4]) camera-to-world, OpenCV axes, rigid
    intrinsics  [3, 3] in the file convention (cx = W/2 is the image's centre)
    near, far   optional 0-d arrays
    depth, opacity  [N, H, W], only in the renders we write

A scene file needs images and intrinsics (`nerf-train scene`); a poses file to render needs only
poses (`nerf-train render`, `nerf-view --poses`). Both are read by `read_posed_npz`, so both are
checked the same way: finite rigid poses, fx, fy > 0, images in [0, 1], alpha composited over
the background given (the scene's, or the model's).
"""

from __future__ import annotations

import zipfile
from pathlib import Path

import numpy as np

from export.format.conventions import (from_file_intrinsics, pose_from_data_frame,
                                       pose_to_data_frame, scale_intrinsics, to_file_intrinsics)
from export.format.errors import UserError, atomic_path

ROTATION_TOL = 1e-3
"""|RᵀR − I| and |det R − 1| allowed in a pose (float32 files round-trip to ~1e-7)."""


def first_line(error: BaseException) -> str:
    """The first line of an exception's message (at most 120 characters), or its type's name."""
    text = str(error).strip()
    return text.splitlines()[0][:120] if text else type(error).__name__


def read_npz(path: str | Path) -> dict[str, np.ndarray]:
    """Every array of an npz, read eagerly so truncation shows up here, as a UserError."""
    path = Path(path)
    if not path.is_file():
        raise UserError(f"{path}: no such file")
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
        with np.load(path, allow_pickle=False) as archive:
            return {key: archive[key] for key in archive.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, zipfile.LargeZipFile) as error:
        if "allow_pickle" in str(error):
            raise UserError(f"{path}: holds pickled Python objects, not plain arrays") from None
        raise UserError(f"{path}: not a readable npz, truncated or corrupt "
                        f"({first_line(error)})") from None


def composite(images: np.ndarray, background) -> np.ndarray:
    """[..., 3|4] float in [0, 1] -> [..., 3]: straight (not premultiplied) alpha over
    `background` (RGB in [0, 1]); RGB input is returned as it is."""
    if images.shape[-1] == 3:
        return images
    alpha = images[..., 3:]
    return (images[..., :3] * alpha
            + np.asarray(background, dtype=np.float32) * (1.0 - alpha)).astype(np.float32)


def check_images(source, images: np.ndarray, background) -> np.ndarray:
    """[N, H, W, 3|4] uint8 or float in [0, 1] -> float32 [N, H, W, 3] over `background`."""
    images = np.asarray(images)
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
    return composite(images, background)


def check_poses(source, poses, n_views: int | None = None) -> np.ndarray:
    """[N, 4, 4] or [N, 3, 4] finite rigid transforms -> float64 [N, 4, 4]; UserError naming
    `source` and the first bad pose otherwise. n_views: the count they must match, if any."""
    poses = np.asarray(poses)
    if poses.ndim != 3 or poses.shape[1:] not in ((4, 4), (3, 4)) or len(poses) == 0:
        raise UserError(f"{source}: poses must be [N, 4, 4], got shape {list(poses.shape)}")
    if n_views is not None and poses.shape[0] != n_views:
        raise UserError(f"{source}: {poses.shape[0]} poses for {n_views} images")
    if not np.issubdtype(poses.dtype, np.number):
        raise UserError(f"{source}: poses must be numbers, got {poses.dtype}")
    poses = poses.astype(np.float64)
    bad = np.flatnonzero(~np.isfinite(poses).all(axis=(1, 2)))
    if bad.size:
        raise UserError(f"{source}: pose {bad[0]} contains NaN or infinite values")
    if poses.shape[1] == 3:
        bottom = np.broadcast_to(np.array([0.0, 0.0, 0.0, 1.0]), (len(poses), 1, 4))
        poses = np.concatenate((poses, bottom), axis=1)
    return check_rigid(source, poses)


def check_rigid(where, poses) -> np.ndarray:
    """`poses` ([N, 4, 4], or one [4, 4]) unchanged if each is a rigid transform within
    ROTATION_TOL (|RᵀR − I|, |det R − 1|, bottom row 0 0 0 1); otherwise a UserError naming
    `where` and the first bad pose ("where: pose 3 is not a rigid …", or "where: not a rigid …"
    for one pose) with the numbers that fail. The one rigidity test of every pose reader."""
    stack = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
    rotations = stack[:, :3, :3]
    gram_error = np.abs(rotations.transpose(0, 2, 1) @ rotations - np.eye(3)).max(axis=(1, 2))
    det = np.linalg.det(rotations)
    row_error = np.abs(stack[:, 3] - np.array([0.0, 0.0, 0.0, 1.0])).max(axis=1)
    bad = np.flatnonzero((gram_error > ROTATION_TOL) | (np.abs(det - 1.0) > ROTATION_TOL)
                         | (row_error > ROTATION_TOL))
    if bad.size:
        i = bad[0]
        label = f"{where}:" if np.ndim(poses) == 2 else f"{where}: pose {i} is"
        raise UserError(f"{label} not a rigid camera-to-world transform (|RᵀR − I| = "
                        f"{gram_error[i]:.2g}, det R = {det[i]:.4g}, "
                        f"bottom row {stack[i, 3].tolist()})")
    return poses


def check_intrinsics(source, intrinsics) -> np.ndarray:
    """A finite [3, 3] K with fx, fy > 0 -> float64 (as given: no pixel-centre change)."""
    K = np.asarray(intrinsics)
    if K.shape != (3, 3) or not np.issubdtype(K.dtype, np.number):
        raise UserError(f"{source}: intrinsics must be a 3x3 matrix, got shape {list(K.shape)}")
    K = K.astype(np.float64)
    if not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise UserError(f"{source}: intrinsics need finite values and fx, fy > 0")
    return K


def check_scalar(source, arrays: dict, key: str, default: float | None) -> float | None:
    """arrays[key] as one finite non-negative float, `default` when the key is absent."""
    if key not in arrays:
        return default
    value = np.asarray(arrays[key])
    if value.size != 1 or not np.issubdtype(value.dtype, np.number) \
            or not np.isfinite(value).all() or float(value.reshape(-1)[0]) < 0:
        raise UserError(f"{source}: '{key}' must be one finite non-negative number")
    return float(value.reshape(-1)[0])


def read_posed_npz(path: str | Path, background=(0.0, 0.0, 0.0), require_images: bool = False,
                   arrays: dict | None = None) -> dict:
    """A course-format .npz (module docstring) -> {"poses" [N, 4, 4] float32, and when present
    "images" [N, H, W, 3] float32 over `background`, "intrinsics" [3, 3] float32 in the
    project's convention (`from_file_intrinsics`), "near", "far" floats}. UserError naming the
    file for anything malformed. arrays: the file's arrays when the caller has read them."""
    path = Path(path)
    arrays = read_npz(path) if arrays is None else arrays
    if "poses" not in arrays:
        raise UserError(f"{path}: no 'poses' array (keys: {sorted(arrays)})")
    if require_images and "images" not in arrays:
        raise UserError(f"{path}: no 'images' array (keys: {sorted(arrays)})")
    out: dict = {}
    n_views = None
    if "images" in arrays:
        out["images"] = check_images(path, arrays["images"], background)
        n_views = len(out["images"])
    out["poses"] = check_poses(path, arrays["poses"], n_views).astype(np.float32)
    if "intrinsics" in arrays:
        K = check_intrinsics(path, arrays["intrinsics"])
        out["intrinsics"] = from_file_intrinsics(K).astype(np.float32)
    for key in ("near", "far"):
        value = check_scalar(path, arrays, key, None)
        if value is not None:
            out[key] = value
    return out


def read_poses_file(path: str | Path, background=(0.0, 0.0, 0.0)) -> dict:
    """The poses to render (`nerf-train render`, `nerf-view --poses`): `read_posed_npz` with
    images optional."""
    return read_posed_npz(path, background)


def render_camera(data: dict, intrinsics, train_hw: tuple[int, int]) -> tuple[np.ndarray, tuple]:
    """(K [3, 3] float64, (H, W)) to render a poses file at: the file's images' size (else the
    model's training size train_hw) and the file's K (else the training K `intrinsics`,
    rescaled to that size, `scale_intrinsics`). One rule for the torch and the ONNX renderer."""
    hw = tuple(int(n) for n in data["images"].shape[1:3]) if "images" in data else tuple(train_hw)
    if "intrinsics" in data:
        return np.asarray(data["intrinsics"], np.float64), hw
    return scale_intrinsics(intrinsics, tuple(train_hw), hw), hw


def warped_frame(metadata: dict) -> bool:
    """Whether a model's poses files are in its data file's frame rather than its own: a
    forward-facing model's world is the loader's normalisation of the capture
    (export/format/scene_model.py), which no file of the user's is in."""
    return (metadata.get("scene_model") or {}).get("kind") == "forward"


def poses_to_model_frame(poses, metadata: dict) -> np.ndarray:
    """A poses file's cameras [N, 4, 4] in the model's world frame (`warped_frame`: through
    its data_from_world; otherwise the file is in the model's frame already)."""
    poses = np.asarray(poses, np.float64)
    if not warped_frame(metadata):
        return poses
    return pose_from_data_frame(poses, metadata.get("data_from_world", np.eye(4)))


def poses_to_file_frame(poses, metadata: dict) -> np.ndarray:
    """The inverse of `poses_to_model_frame`: what a poses file written for the model holds."""
    poses = np.asarray(poses, np.float64)
    if not warped_frame(metadata):
        return poses
    return pose_to_data_frame(poses, metadata.get("data_from_world", np.eye(4)))


def write_posed_npz(path: str | Path, images, poses, intrinsics, **extra) -> Path:
    """Write the course format atomically: images float32 [N, H, W, 3], poses [N, 4, 4],
    intrinsics [3, 3] given in the project's convention and written in the file's (cx + ½),
    plus `extra` arrays (near, far, depth, opacity) as float32. `read_posed_npz` reads it back."""
    arrays = {"images": np.asarray(images, np.float32), "poses": np.asarray(poses, np.float32),
              "intrinsics": to_file_intrinsics(intrinsics).astype(np.float32)}
    arrays.update({key: np.asarray(value, np.float32) for key, value in extra.items()})
    with atomic_path(path) as tmp:
        np.savez(tmp, **arrays)
    return Path(path)

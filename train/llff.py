"""LLFF folders (`poses_bounds.npy` + `images/`, `images_N/`) -> a forward-facing or 360° `Scene`.

Torch-free (numpy, Pillow). The format (LLFF's README, "Using your own poses without running
COLMAP"; nerf-pytorch's `load_llff.py`): `poses_bounds.npy` is [N, 17] float, one row per
image in the sorted order of the image files; each row is a 3×5 matrix, row-major, and two
depth bounds:

    columns 0..2  camera-to-world rotation, its columns the camera's axes [down, right,
                  backwards] in the world frame
    column 3      the camera centre
    column 4      [H, W, focal] in pixels at the full image size (images/)
    then          near, far: the closest and farthest scene depths this view sees

`images_N/` hold the same images downscaled N times (`--downscale N`); without that folder the
full-size `images/` are resized here (Pillow's box filter), K scaled with them (principal point
at the image's centre, square pixels). OpenCV camera axes [right, down, forward] are columns
[1, 0, −2] of LLFF's.

The scene model (export/format/scene_model.py) is `forward` for LLFF's own captures, whose
cameras face one way (`is_forward_facing`): the cameras are normalised
(`forward_normalisation`, recorded in data_from_world), the rays warped to NDC of the first
view's camera, samples t ∈ [0, 1] linear in disparity. mip-NeRF 360's captures ship in the
same files with cameras all around a place: those are `unbounded` (`unbounded_scene`), or
`object` over a uniform background (`choose_scene_model`, as for COLMAP folders).

Split (the field's protocol, `llff_split`): every 8th view (0, 8, 16, …) is `test`, the
rest `train`; `all` is every view.
"""

from __future__ import annotations

import math
import os
import re
from pathlib import Path

import numpy as np
from PIL import Image

from export.format.conventions import from_file_intrinsics, pose_from_data_frame
from export.format.errors import UserError
from export.format.scene_model import (FORWARD, OBJECT, UNBOUNDED, SceneModel,
                                       forward_normalisation, forward_scene_model,
                                       unbounded_normalisation)
from train.images import IMAGE_SUFFIXES, image_size, read_image, shows_background
from train.scene import Scene

POSES_FILE = "poses_bounds.npy"
TEST_EVERY = 8
"""LLFF's protocol: views 0, 8, 16, … are the test split."""
SPLITS = ("train", "test", "all")
LLFF_TO_CV = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
"""Right-multiply LLFF's rotation [down, right, backwards] to get OpenCV's [right, down,
forward] columns."""


def is_llff_folder(path: str | os.PathLike) -> bool:
    path = Path(path)
    return path.is_dir() and (path / POSES_FILE).is_file()


def llff_split(n_views: int, split: str, source="data") -> np.ndarray:
    """Indices of `split` ("train", "test" or "all") among n_views views: every TEST_EVERY-th
    view from view 0 is test, the others train."""
    if split not in SPLITS:
        raise UserError(f"--split {split}: {source} has the splits {', '.join(SPLITS)}")
    every = np.arange(n_views)
    if split == "all":
        return every
    test = every % TEST_EVERY == 0
    return every[test] if split == "test" else every[~test]


def read_poses_bounds(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(poses [N, 4, 4] OpenCV c2w in the file's frame, hwf [N, 3] (H, W, focal at full size),
    bounds [N, 2]) of a poses_bounds.npy; UserError naming the file for a wrong shape or
    values."""
    try:
        data = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as error:
        raise UserError(f"{path}: not a readable .npy file ({error})") from None
    if data.ndim != 2 or data.shape[1] != 17 or data.shape[0] < 1:
        raise UserError(f"{path}: expected [N, 17] (a 3×5 pose and 2 bounds per view), got "
                        f"shape {list(data.shape)}")
    data = data.astype(np.float64)
    if not np.isfinite(data).all():
        raise UserError(f"{path}: holds NaN or infinite values")
    matrices = data[:, :15].reshape(-1, 3, 5)
    poses = np.tile(np.eye(4), (len(data), 1, 1))
    poses[:, :3, :3] = matrices[:, :, :3] @ LLFF_TO_CV
    poses[:, :3, 3] = matrices[:, :, 3]
    hwf, bounds = matrices[:, :, 4], data[:, 15:]
    if (hwf <= 0).any():
        raise UserError(f"{path}: the 5th column [H, W, focal] must be positive")
    if not ((bounds[:, 0] > 0) & (bounds[:, 1] > bounds[:, 0])).all():
        bad = int(np.flatnonzero(~((bounds[:, 0] > 0) & (bounds[:, 1] > bounds[:, 0])))[0])
        raise UserError(f"{path}: view {bad} has bounds {bounds[bad].tolist()} (need "
                        f"0 < near < far)")
    return poses, hwf, bounds


def load_llff(path: str | os.PathLike, split: str | None = None, downscale: int | None = None,
              background=(0.0, 0.0, 0.0), scene_model: str | None = None) -> Scene:
    """The views of `split` (None: train) of an LLFF folder at `downscale` (images_N/, or
    images/ resized N times; None: images/). Module docstring: the format and the frame.
    scene_model: "forward", "unbounded", "object" (`object_scene`: no warp) or None (chosen
    from the cameras and the images, `choose_scene_model`)."""
    path = Path(path)
    split = split or "train"
    poses_file = path / POSES_FILE
    poses, hwf, bounds = read_poses_bounds(poses_file)
    files, resize = _image_files(path, downscale)
    if len(files) != len(poses):
        raise UserError(f"{poses_file}: {len(poses)} rows, but {files[0].parent} holds "
                        f"{len(files)} images (one row per image, in sorted order)")
    chosen = llff_split(len(poses), split, path)
    images, size = [], None
    for index in chosen:
        pixels = read_image(files[index])[..., :3]
        if resize:
            pixels = box_resize(pixels, downscale)
        if size is None:
            size = pixels.shape[:2]
        elif pixels.shape[:2] != size:
            raise UserError(f"{files[index]}: {pixels.shape[1]}x{pixels.shape[0]} pixels, but "
                            f"{files[chosen[0]]} has {size[1]}x{size[0]} (one size for all)")
        images.append(pixels)
    H, W = size
    full_H, full_W, focal = hwf[0]
    if abs(full_W / full_H - W / H) > 0.01 * W / H:
        raise UserError(f"{files[chosen[0]]}: {W}x{H} pixels does not have the aspect ratio "
                        f"of {poses_file}'s {full_W:g}x{full_H:g}")
    f = focal * W / full_W
    K = from_file_intrinsics([[f, 0.0, 0.5 * W], [0.0, f, 0.5 * H], [0.0, 0.0, 1.0]])
    images = np.stack(images)
    kind = choose_scene_model(scene_model, is_forward_facing(poses, K, (H, W)), path,
                              real=not shows_background(images, background))
    make = {FORWARD: forward_scene, UNBOUNDED: unbounded_scene}.get(kind, object_scene)
    return make(images, poses, K, bounds, chosen, [files[i].stem for i in chosen], str(path),
                background)


FORWARD_MAX_ANGLE = 45.0
"""Degrees: the largest angle between a camera's viewing direction and the mean one in a
forward-facing capture (LLFF's captures stay within about 20°; a 360° capture's mean
direction is short and points nowhere in particular)."""


def is_forward_facing(poses, K=None, hw: tuple[int, int] | None = None) -> bool:
    """Whether every camera's viewing direction (its +z axis) lies within FORWARD_MAX_ANGLE
    degrees of the mean viewing direction, and (given the cameras' K and image (H, W)) every
    ray through an image corner goes forward along it: the forward warp's NDC cannot hold one
    that does not (`_check_rays_go_forward`; a very wide lens). poses: [N, 4, 4]
    camera-to-world, OpenCV axes."""
    poses = np.asarray(poses, np.float64)
    axes = poses[:, :3, 2] / np.linalg.norm(poses[:, :3, 2], axis=1, keepdims=True)
    mean = axes.mean(axis=0)
    length = np.linalg.norm(mean)
    if length < 1e-6:
        return False
    mean /= length
    if not (axes @ mean > math.cos(math.radians(FORWARD_MAX_ANGLE))).all():
        return False
    if K is None or hw is None:
        return True
    rays = _corner_rays(K, *hw) @ poses[:, :3, :3].transpose(0, 2, 1)  # [N, 4, 3] in the world
    return bool((rays @ mean > 0).all())


def _corner_rays(K, H: int, W: int) -> np.ndarray:
    """[4, 3] directions (camera axes) of the rays through the outer corners of an H×W image."""
    corners = np.array([[u, v, 1.0] for u in (-0.5, W - 0.5) for v in (-0.5, H - 0.5)])
    return corners @ np.linalg.inv(np.asarray(K, np.float64)).T


OBJECT_NEAR_MARGIN = 0.9
OBJECT_FAR_MARGIN = 1.1
"""A capture treated as an object in a box (`object_scene`) samples from this times its
nearest near bound to this times its farthest far bound."""


def choose_scene_model(asked: str | None, forward_facing: bool, source, real: bool = True) -> str:
    """The scene model of a capture: `asked` ("object", "forward", "unbounded"), or when None,
    forward when its cameras face one way, else unbounded for a real capture (no uniform
    background: the room is in the photos) and object for one over a uniform background.
    Printed by `nerf-train scene`; --scene overrides."""
    if asked not in (None, OBJECT, FORWARD, UNBOUNDED):
        raise UserError(f"--scene {asked}: {source} can be {OBJECT}, {FORWARD} or {UNBOUNDED}")
    return asked or (FORWARD if forward_facing else UNBOUNDED if real else OBJECT)


def unbounded_scene(images: np.ndarray, poses: np.ndarray, K: np.ndarray, bounds, chosen,
                    names: list[str], name: str, background=(0.0, 0.0, 0.0)) -> Scene:
    """The unbounded Scene of a capture all around a place (`forward_scene`'s arguments; the
    bounds are not needed): the cameras normalised (`unbounded_normalisation`, recorded as
    data_from_world), samples from UNBOUNDED_NEAR to UNBOUNDED_FAR, contracted
    (export/format/scene_model.py); the orbit about the origin, where the cameras look."""
    world_from_data, _ = unbounded_normalisation(poses)
    data_from_world = np.linalg.inv(world_from_data)
    world_poses = pose_from_data_frame(poses, data_from_world)
    near, far = SceneModel(UNBOUNDED).sample_range
    return Scene(images=np.asarray(images, np.float32),
                 poses=world_poses[chosen].astype(np.float32),
                 intrinsics=np.asarray(K, np.float32), near=near, far=far, name=name,
                 background=tuple(background), names=list(names),
                 bounds=(np.zeros(3, np.float32), 1.0), data_from_world=data_from_world,
                 scene_model=SceneModel(UNBOUNDED), progress_views=1)


def object_scene(images: np.ndarray, poses: np.ndarray, K: np.ndarray, bounds: np.ndarray,
                 chosen: np.ndarray, names: list[str], name: str, background=(0.0, 0.0, 0.0)
                 ) -> Scene:
    """A capture as an object in a box (no warp), `forward_scene`'s arguments: poses in the
    data file's frame, samples between the bounds (OBJECT_NEAR_MARGIN, OBJECT_FAR_MARGIN),
    the box from the cameras (`Scene.scene_bounds`)."""
    bounds = np.asarray(bounds, np.float64)
    return Scene(images=np.asarray(images, np.float32),
                 poses=np.asarray(poses)[chosen].astype(np.float32),
                 intrinsics=np.asarray(K, np.float32),
                 near=float(OBJECT_NEAR_MARGIN * bounds[:, 0].min()),
                 far=float(OBJECT_FAR_MARGIN * bounds[:, 1].max()), name=name,
                 background=tuple(background), names=list(names),
                 depth_bounds=bounds[chosen].astype(np.float32), progress_views=1)


def forward_scene(images: np.ndarray, poses: np.ndarray, K: np.ndarray, bounds: np.ndarray,
                  chosen: np.ndarray, names: list[str], name: str, background=(0.0, 0.0, 0.0)
                  ) -> Scene:
    """The forward-facing Scene of a capture (LLFF here, COLMAP folders too): the cameras
    normalised (`forward_normalisation`, recorded as data_from_world), the NDC scene model of
    K, samples t ∈ [0, 1].

    images: [len(chosen), H, W, 3] the chosen views'; poses: [N, 4, 4] camera-to-world of
    EVERY view of the capture (OpenCV axes, the data file's frame), bounds [N, 2] their
    (near, far) content depths: the frame depends on all of them, not on the split; chosen:
    the indices of the views returned; names: theirs.
    """
    H, W = images.shape[1:3]
    world_from_data, scale = forward_normalisation(poses, bounds[:, 0])
    data_from_world = np.linalg.inv(world_from_data)
    world_poses = pose_from_data_frame(poses, data_from_world)
    _check_rays_go_forward(world_poses, K, H, W, name)
    near, far = scale * bounds[:, 0].min(), scale * bounds[:, 1].max()
    # LLFF's focus depth (its spiral path looks there): the mean of the bounds in disparity
    focus = 1.0 / ((1.0 - 0.75) / near + 0.75 / far)
    return Scene(images=np.asarray(images, np.float32),
                 poses=world_poses[chosen].astype(np.float32),
                 intrinsics=np.asarray(K, np.float32), near=0.0, far=1.0, name=name,
                 background=tuple(background), names=list(names),
                 bounds=(np.array([0.0, 0.0, focus], np.float32), float(focus)),
                 data_from_world=data_from_world, scene_model=forward_scene_model(K, H, W),
                 depth_bounds=(scale * np.asarray(bounds)[chosen]).astype(np.float32),
                 progress_views=1)


def _check_rays_go_forward(world_poses: np.ndarray, K: np.ndarray, H: int, W: int, source):
    """UserError naming the first view with a ray that does not go forward (+z) in the
    normalised frame: NDC divides by a ray's z (`export/format/scene_model.py`), so such a
    view (a capture all around, asked for `--scene forward`) cannot be warped."""
    corners = _corner_rays(K, H, W)
    for index, pose in enumerate(world_poses):
        rays = corners @ np.asarray(pose)[:3, :3].T
        if (rays[:, 2] <= 0).any():
            angle = math.degrees(math.acos(np.clip(pose[2, 2], -1.0, 1.0)))
            raise UserError(f"{source}: view {index} looks {angle:.0f}° away from the cameras' "
                            f"mean direction, and the forward scene model (NDC) holds only "
                            f"rays that go forward: --scene unbounded for a capture all around")


def _image_files(path: Path, downscale: int | None) -> tuple[list[Path], bool]:
    """(sorted image files, whether they must be resized by `downscale`)."""
    def images_in(folder: Path) -> list[Path]:
        return sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)

    full = path / "images"
    if downscale in (None, 1):
        if full.is_dir():
            return _nonempty(images_in(full), full), False
        found = sorted(int(m.group(1)) for p in path.glob("images_*")
                       if (m := re.fullmatch(r"images_(\d+)", p.name)) and p.is_dir())
        hint = (f"; pass --downscale {' or '.join(str(n) for n in found)} for "
                + ", ".join(f"images_{n}/" for n in found)) if found else ""
        raise UserError(f"{path}: no images/ folder{hint}")
    folder = path / f"images_{downscale}"
    if folder.is_dir():
        return _nonempty(images_in(folder), folder), False
    if full.is_dir():
        return _nonempty(images_in(full), full), True
    raise UserError(f"--downscale {downscale}: {path} has neither images_{downscale}/ nor "
                    f"images/ to resize")


def downscale_for_width(path: str | os.PathLike, width: int) -> tuple[int, str] | None:
    """(N, where) such that `--downscale N` loads the views of an LLFF or COLMAP folder (the
    images/ + images_N/ layout both share) `width` pixels wide: an images_N/ whose first image
    is that wide, else the whole factor that resizes images/ to it (`box_resize`); None when
    neither does. where: the folder, for a note. Reads image headers only."""
    def first_width(folder: Path) -> int | None:
        files = sorted(p for p in folder.rglob("*") if p.suffix.lower() in IMAGE_SUFFIXES)
        size = image_size(files[0]) if files else None  # None: the loader names a broken one
        return None if size is None else size[0]

    path = Path(path)
    for folder in sorted(path.glob("images_*")):
        found = re.fullmatch(r"images_(\d+)", folder.name)
        if found and folder.is_dir() and first_width(folder) == width:
            return int(found.group(1)), f"{folder.name}/"
    full = first_width(path / "images") if (path / "images").is_dir() else None
    if full is not None and full == width:
        return 1, "images/"
    factor = full // width if full is not None and width > 0 else 0
    if factor > 1 and full // factor == width:
        return factor, f"images/ resized {factor} times"
    return None


def _nonempty(files: list[Path], folder: Path) -> list[Path]:
    if not files:
        raise UserError(f"{folder}: no images ({', '.join(IMAGE_SUFFIXES)})")
    return files


def box_resize(pixels: np.ndarray, factor: int) -> np.ndarray:
    """[H, W, C] float -> [H // factor, W // factor, C] with Pillow's box filter: one view at a
    time as it is read, the LLFF and COLMAP loaders' images/ at --downscale N (train.data's
    resize_images holds every view at once and takes a width; it imports this module)."""
    H, W = pixels.shape[:2]
    size = (max(1, W // factor), max(1, H // factor))
    channels = [np.asarray(Image.fromarray(np.ascontiguousarray(pixels[..., c]), mode="F")
                           .resize(size, Image.BOX)) for c in range(pixels.shape[-1])]
    return np.clip(np.stack(channels, axis=-1), 0.0, 1.0).astype(np.float32)

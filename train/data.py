"""Scenes: posed images from the course npz, tiny_nerf npz, transforms files or the built-in scene.

Torch-free (numpy, Pillow, json) so the viewer, export and the benchmarks can import it cheaply.

Every loader returns a `Scene` in the project's conventions (DESIGN.md): images float32 [N, H, W, 3]
in [0, 1], camera-to-world poses [N, 4, 4] in OpenCV axes (x right, y down, z forward), intrinsics
K [3, 3] with pixel (u, v) = (column, row) at integer coordinates. Everything a loader reads is
validated; a bad input raises `export.format.errors.UserError` with one line naming the file.

Pixel centres: the files (course and tiny_nerf npz, Blender) come from Blender, whose principal
point is given in image-plane coordinates, where pixel u covers [u, u + 1) and cx = W/2 is the
image's centre; in the project's convention the centre of pixel u is u itself. Loaders therefore
subtract ½ from cx and cy (`from_file_intrinsics`) and `save_course_npz` adds it back. Rays
through the file's cx would pass half a pixel off every pixel's centre: a different shift in
world space for every camera, which no single scene explains (what it cost: BENCHMARKS.md,
"The pixel-centre fix").

Sources, chosen by what `load_scene`'s argument is:
    course npz    keys images, poses, intrinsics (+ optional near, far; defaults 0.667 / 2)
    tiny_nerf npz keys images, poses (OpenGL axes), focal; near 2, far 6; cx = W/2, cy = H/2
    nerf_synthetic folder  transforms_{train,val,test}.json + RGBA PNGs (OpenGL axes,
                  camera_angle_x), translations scaled by 1/3 so the course near 0.667 / far 2
                  apply; frames in the JSON's order (`load_transforms`)
    transforms.json  nerfstudio / instant-ngp (the file or its folder): intrinsics per file or
                  per frame, near/far and the box from the cameras (`load_transforms`)
    "procedural"  the built-in analytic scene (train/procedural.py)
"""

from __future__ import annotations

import dataclasses
import math
import os
from pathlib import Path

import numpy as np
from PIL import Image

from export.format.conventions import GL_TO_CV, from_file_intrinsics, scale_intrinsics, scaling
from export.format.errors import UserError, check_memory
from export.format.posefile import (check_images, check_poses, composite, read_npz, read_posed_npz,
                                    write_posed_npz)
from export.format.scene_model import FORWARD, OBJECT, UNBOUNDED
from train.images import image_size, read_image, shows_background
from train.colmap import is_colmap_folder, load_colmap
from train.llff import (choose_scene_model, forward_scene, is_forward_facing, is_llff_folder,
                        load_llff, unbounded_scene)
from train.procedural import PROCEDURAL_NAME, make_procedural_scene
from train.scene import DEFAULT_HOLDOUT_COUNT, Scene
from train.transforms import (ALL, derive_bounds, downscaled_path, is_transforms_source,
                              read_split)

COURSE_NEAR = 0.667
COURSE_FAR = 2.0
TINY_NERF_NEAR = 2.0
TINY_NERF_FAR = 6.0
BLENDER_SCALE = 1.0 / 3.0
"""Default translation scale for Blender scenes: radius ~4.03 -> 1.344, the course's cameras."""

BACKGROUNDS = {"black": (0.0, 0.0, 0.0), "white": (1.0, 1.0, 1.0)}

BYTES_PER_LOADED_PIXEL = 48
"""Peak bytes per pixel of the views a loader returns: float32 RGB + alpha (16 B), held twice
while the views are stacked, plus the float64 box filter's or the ray tracer's temporaries."""


def load_scene(
    path_or_name: str | os.PathLike,
    size: int | None = None,
    background: str | tuple[float, float, float] = "black",
    scale: float | None = None,
    split: str | None = None,
    downscale: int | None = None,
    scene_model: str | None = None,
) -> Scene:
    """Load a scene from a course/tiny_nerf `.npz`, a nerf_synthetic folder, a nerfstudio or
    instant-ngp transforms.json (or its folder), an LLFF or COLMAP folder, or "procedural".

    size: output image width W (height keeps the aspect ratio); images are box-filtered
        (integer factors average blocks exactly) and K is scaled with them. None keeps the size
        of the source (procedural: 100).
    background: "black", "white" or an RGB triple in [0, 1]; RGBA sources are composited over it
        (straight alpha), the procedural scene too; for RGB sources it records what they show.
    scale: multiplies camera translations and near/far. None means the source's default:
        1/3 for nerf_synthetic folders (so near 0.667 / far 2 apply), 1 for everything else.
    split: which views of a nerf_synthetic folder or transforms.json ("train", "val", "test",
        "all", "train+val", ...; None: "train" where the data has one, else all of them;
        `load_transforms`; LLFF and COLMAP folders: "train", "test" (every 8th view) or
        "all"). The other sources have one set of views: None or "all".
    downscale: an LLFF or COLMAP folder's images_N (`train.llff`, `train.colmap`), or a
        transforms.json's (nerfstudio's layout, `load_transforms`); refused for the other
        sources, which take `size`.
    scene_model: "object", "forward" or "unbounded" for an LLFF or COLMAP folder or a real
        capture's transforms.json (None: from the data, `train.llff.choose_scene_model`); the
        other sources are objects (None or "object").
    """
    background_rgb = _parse_background(background)
    if size is not None and (isinstance(size, bool) or not isinstance(size, (int, np.integer))
                             or size < 1):
        raise UserError(f"--size must be a positive integer, got {size!r}")
    if scale is not None and not (math.isfinite(scale) and scale > 0):
        raise UserError(f"--scale must be a positive finite number, got {scale!r}")

    path = Path(path_or_name)
    if capture_kind(path) is not None:
        return _load_capture(path, size, scale, split, downscale, background_rgb, scene_model)
    if scene_model not in (None, OBJECT) and not (path.exists() and is_transforms_source(path)):
        raise UserError(f"--scene {scene_model}: {path} is not a capture (an LLFF, COLMAP "
                        f"folder or a transforms.json); its scene model is {OBJECT}")
    transforms = path.exists() and is_transforms_source(path)
    if downscale is not None and not transforms:
        raise UserError(f"--downscale {downscale}: {path} is not an LLFF or COLMAP folder "
                        f"(poses_bounds.npy, sparse/0/) nor a transforms.json; use --size for "
                        f"the width of its views")
    if transforms:
        return load_transforms(path, split=split, size=size, background=background_rgb,
                               scale=scale, scene_model=scene_model, downscale=downscale)
    if split not in (None, ALL):
        raise UserError(f"--split {split}: {path} has one set of views (splits belong to "
                        f"nerf_synthetic, LLFF and COLMAP folders and transforms.json files)")
    if str(path_or_name) == PROCEDURAL_NAME and not path.exists():
        if size is not None:
            check_size_memory(PROCEDURAL_NAME, 100, size, size, size)  # its 100 views
        scene = make_procedural_scene(size=100 if size is None else int(size),
                                      background=background_rgb)
        return _rescaled(scene, scale)

    if not path.exists():
        raise UserError(f"{path}: no such file or folder (expected an LLFF or COLMAP folder, "
                        f"a nerf_synthetic folder, a transforms.json, a scene .npz or "
                        f"'{PROCEDURAL_NAME}')")
    if path.is_dir():
        return load_transforms(path, split=split, size=size, background=background_rgb,
                               scale=scale)  # says what a scene folder needs
    if path.suffix.lower() == ".npz":
        return _rescaled(load_npz(path, size=size, background=background_rgb), scale)
    raise UserError(f"{path}: not a scene (expected an LLFF or COLMAP folder, a nerf_synthetic "
                    f"folder, a transforms.json, a .npz file or '{PROCEDURAL_NAME}')")


def capture_kind(path: str | os.PathLike) -> str | None:
    """"LLFF" or "COLMAP" for a folder of a real capture (whose views' size is --downscale's
    and whose test split is every 8th view), else None. poses_bounds.npy first: LLFF's own
    script leaves its COLMAP model beside it."""
    return "LLFF" if is_llff_folder(path) else "COLMAP" if is_colmap_folder(path) else None


def _load_capture(path: Path, size, scale, split, downscale, background_rgb,
                  scene_model) -> Scene:
    """`load_scene` of an LLFF or COLMAP folder: its views' size is --downscale's and its
    scale its scene model's, so --size and --scale are refused by name."""
    kind = capture_kind(path)
    if size is not None:
        raise UserError(f"--size: {path} is an {kind} folder; pick its images_N with "
                        f"--downscale N")
    if scale is not None:
        raise UserError(f"--scale: {path} is an {kind} folder, whose scale its scene "
                        f"model sets (train/llff.py, train/colmap.py)")
    loader = load_llff if kind == "LLFF" else load_colmap
    return loader(path, split=split, downscale=downscale, background=background_rgb,
                  scene_model=scene_model)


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
    arrays = read_npz(path)
    keys = set(arrays)
    if {"images", "poses", "intrinsics"} <= keys:
        kind = "course"
    elif {"images", "poses", "focal"} <= keys:
        kind = "tiny_nerf"
    else:
        raise UserError(f"{path}: wrong keys {sorted(keys)} (expected images, poses, intrinsics "
                        f"for the course format or images, poses, focal for tiny_nerf)")

    if kind == "course":  # the one course-format reader, shared with the poses files
        data = read_posed_npz(path, background, require_images=True, arrays=arrays)
        images, poses, intrinsics = data["images"], data["poses"], data["intrinsics"]
        near, far = data.get("near", COURSE_NEAR), data.get("far", COURSE_FAR)
    else:
        images = check_images(path, arrays["images"], background)
        n_views, H, W = images.shape[:3]
        poses = check_poses(path, arrays["poses"], n_views) @ GL_TO_CV
        focal = np.asarray(arrays["focal"], dtype=np.float64).reshape(-1)
        if focal.size != 1 or not np.isfinite(focal[0]) or focal[0] <= 0:
            raise UserError(f"{path}: 'focal' must be one positive number, got shape "
                            f"{np.shape(arrays['focal'])}")
        intrinsics = from_file_intrinsics(_intrinsics(float(focal[0]), W / 2, H / 2))
        near, far = TINY_NERF_NEAR, TINY_NERF_FAR
    if not near < far:
        raise UserError(f"{path}: near {near} must be less than far {far}")
    if size is not None and size != images.shape[2]:
        check_size_memory(path, *images.shape[:3], size)
        images, intrinsics = resize_images(images, intrinsics, size)
    return Scene(images=images, poses=poses.astype(np.float32),
                 intrinsics=intrinsics.astype(np.float32), near=float(near), far=float(far),
                 name=str(path), background=background)


def load_transforms(
    path: str | os.PathLike,
    split: str | None = None,
    size: int | None = None,
    background: tuple[float, float, float] = (0.0, 0.0, 0.0),
    scale: float | None = None,
    scene_model: str | None = None,
    downscale: int | None = None,
) -> Scene:
    """A nerf_synthetic folder or a nerfstudio / instant-ngp transforms.json (`train.transforms`
    reads and checks the files; its docstring says what every key means).

    downscale: N reads each frame's copy in images_N/ (`transforms.downscaled_path`, what
    ns-process-data writes), K scaled from the full image's; without a copy, size = width // N.

    split: `transforms.read_split`'s (None: "train" where the data has one, else "all").
    Frames keep the JSON's order (lego_100.npz does: r_0 … r_6, r_8, …). Each image
    (`read_image`) is composited over `background` at full resolution, then box-downscaled to
    width `size` with its own K (`scale_intrinsics`); the views must then share one size (frames
    of several sizes need `size`, and one aspect ratio). Alpha is kept (Scene.alpha) when a frame
    has one. Per-frame intrinsics that differ give Scene.view_intrinsics.
    nerf_synthetic: translations × scale (default 1/3) and the course's near / far × 3·scale
    (0.667 / 2 at the default), as lego_100.npz was made.
    transforms.json: scale default 1; near, far and the scene box from the cameras or the
    file's instant-ngp box (`transforms.derive_bounds`, whose docstring has the rule), × scale.
    A real capture (RGB images that do not show a uniform background, `shows_background`)
    whose cameras face one way (`llff.is_forward_facing`) is a forward scene
    (`llff.forward_scene`), one whose cameras look around an unbounded one
    (`llff.unbounded_scene`); scene_model "object" keeps the box. The frame comes from all
    the file's cameras whatever the split, every view's depth bounds derive_bounds' near
    and far (the file has none of its own).
    """
    data = read_split(path, split)
    synthetic = data.kind == "nerf_synthetic"
    scale = (BLENDER_SCALE if synthetic else 1.0) if scale is None else scale
    images, alphas, Ks, file_Ks, file_sizes, has_alpha = _load_views(data, size, background,
                                                                     downscale)
    poses = np.stack([frame.pose for frame in data.frames])
    if synthetic:
        ratio = scale / BLENDER_SCALE
        near, far, bounds = COURSE_NEAR * ratio, COURSE_FAR * ratio, None
    else:
        found = derive_bounds(poses, file_Ks, file_sizes, data.box)
        near, far = found.near * scale, found.far * scale
        bounds = (np.asarray(found.center * scale, np.float32), found.radius * scale)
    Ks = np.stack(Ks).astype(np.float32)
    shared = bool(np.allclose(Ks, Ks[0], rtol=1e-6, atol=1e-6))
    real = not has_alpha and not shows_background(images, background)
    kind = OBJECT
    if not synthetic:
        # one rule for every split: the scene model, the frame and the bounds from all the
        # file's cameras (a test split's few views may all face one way)
        every = read_split(path, ALL) if data.split != ALL else data
        all_poses = np.stack([frame.pose for frame in every.frames])
        facing = is_forward_facing(all_poses, file_Ks[0], file_sizes[0])
        kind = choose_scene_model(scene_model, real and facing, path, real)
    if kind in (FORWARD, UNBOUNDED):
        if scale != 1.0:
            raise UserError(f"--scale: {path} is a real capture, whose scale its {kind} "
                            f"scene model sets (--scene object to scale it)")
        names = [frame.name for frame in every.frames]
        chosen = np.array([names.index(frame.name) for frame in data.frames])
        found = derive_bounds(all_poses, [file_Ks[0]] * len(names), [file_sizes[0]] * len(names))
        depth = np.tile([found.near, found.far], (len(names), 1))
        make = forward_scene if kind == FORWARD else unbounded_scene
        scene = make(np.stack(images), all_poses, Ks[0], depth, chosen,
                     [frame.name for frame in data.frames], str(path), background)
        return dataclasses.replace(scene, view_intrinsics=None if shared else Ks)
    if scene_model is not None and scene_model != OBJECT:
        raise UserError(f"--scene {scene_model}: {path} is a nerf_synthetic folder, an object")
    poses[:, :3, 3] *= scale
    return Scene(images=np.stack(images).astype(np.float32), poses=poses.astype(np.float32),
                 intrinsics=Ks[0], near=float(near), far=float(far), name=str(path),
                 background=tuple(float(c) for c in background),
                 alpha=np.stack(alphas).astype(np.float32) if has_alpha else None,
                 view_intrinsics=None if shared else Ks,
                 names=[frame.name for frame in data.frames], bounds=bounds,
                 data_from_world=_undo_scale(None, scale))


def _load_views(data, size: int | None, background, downscale: int | None = None):
    """Every frame of `data` (a `transforms.read_split` result) read, composited over
    `background` at full resolution and resized to width `size` (or read from its images_N
    copy, `load_transforms`' downscale): (images [N][H, W, 3], alphas [N][H, W], K per view at
    the loaded size, K and (H, W) per view at the file's size, whether any frame had alpha)."""
    if downscale is not None and size is not None:
        raise UserError(f"--downscale {downscale} and --size {size}: {data.sources[0]}'s views "
                        f"take one (images_N by factor, or a width)")
    if downscale is not None and (isinstance(downscale, bool) or downscale < 1):
        raise UserError(f"--downscale must be a positive integer, got {downscale!r}")
    images, alphas, Ks, file_Ks, file_sizes, has_alpha, first = [], [], [], [], [], False, None
    for frame in data.frames:
        copy = downscaled_path(frame.image_path, downscale) if downscale else None
        copy = copy if copy is not None and copy.is_file() else None
        pixels = read_image(copy or frame.image_path, frame.where)  # [H, W, 3|4]
        H, W = full = _full_size(frame) if copy else pixels.shape[:2]
        K = frame.intrinsics(W, H)
        file_Ks.append(K)
        file_sizes.append((H, W))
        if copy:  # the copy's K from the full-size image's
            K = _copy_intrinsics(frame, copy, K, full, pixels.shape[:2])
            H, W = pixels.shape[:2]
        has_alpha |= pixels.shape[-1] == 4
        alpha = pixels[..., 3:] if pixels.shape[-1] == 4 else np.ones((H, W, 1), np.float32)
        # composite at full resolution first: averaging straight-alpha colour would bleed
        view = np.concatenate([composite(pixels, background), alpha], axis=-1)
        # the width to resize to: --size's, or the full-size image's / N without its copy
        width = size if size is not None else W // downscale if downscale and not copy else None
        if width is not None and width != W:
            if first is None:  # before any view is resized: all of them will be
                check_size_memory(frame.source, len(data.frames), H, W, width)
            resized, K = resize_images(view[None], K, width)
            view = resized[0]
        if first is None:
            first = (frame, view.shape[:2])
        elif view.shape[:2] != first[1]:
            (H0, W0), (H1, W1) = first[1], view.shape[:2]
            raise UserError(f"{frame.where}: {W1}x{H1} pixels, but {first[0].where} has "
                            f"{W0}x{H0}" + (": their aspect ratios differ" if size or downscale
                                            else ": pass --size to load every view at one width"))
        images.append(view[..., :3])
        alphas.append(view[..., 3])
        Ks.append(K)
    return images, alphas, Ks, file_Ks, file_sizes, has_alpha


def _full_size(frame) -> tuple[int, int]:
    """(H, W) of a frame's full-size image: its w, h keys, else the file's header."""
    if "w" in frame.camera and "h" in frame.camera:
        return int(frame.camera["h"]), int(frame.camera["w"])
    size = image_size(frame.image_path)
    if size is None:
        raise UserError(f"{frame.where} ({frame.image_path}): not an image Pillow can read "
                        f"(the full-size image gives its downscaled copy's intrinsics)")
    return size[1], size[0]


def _copy_intrinsics(frame, copy: Path, K: np.ndarray, full: tuple[int, int],
                     small: tuple[int, int]) -> np.ndarray:
    """K of a frame's downscaled copy (`small` = (H, W)) from its full-size image's K at
    `full`; UserError naming the copy when its aspect ratio is not the full image's."""
    (H, W), (h, w) = full, small
    if abs(W / H - w / h) > 0.01 * W / H:
        raise UserError(f"{copy}: {w}x{h} pixels does not have the aspect ratio of "
                        f"{frame.image_path.name}'s {W}x{H} ({frame.where})")
    return scale_intrinsics(K, full, small)


def load_blender(
    path: str | os.PathLike,
    size: int | None = None,
    background: tuple[float, float, float] = (0.0, 0.0, 0.0),
    scale: float = BLENDER_SCALE,
) -> Scene:
    """A nerf_synthetic folder's train split, or the one transforms_<split>.json given:
    `load_transforms` at the nerf_synthetic scale."""
    return load_transforms(path, size=size, background=background, scale=scale)


def save_course_npz(scene: Scene, path: str | os.PathLike) -> None:
    """Write the course format atomically: images float32 [N, H, W, 3], poses [N, 4, 4],
    intrinsics [3, 3] (in the file convention, cx + ½), near and far as 0-d float32 arrays.
    `load_scene` reads it back."""
    write_posed_npz(path, scene.images, scene.poses, scene.intrinsics, near=scene.near,
                    far=scene.far)


def split_views(
    n_views: int, holdout: list[int] | tuple[int, ...] | np.ndarray | None = None,
    count: int = DEFAULT_HOLDOUT_COUNT,
) -> tuple[np.ndarray, np.ndarray]:
    """(train_idx, test_idx), both sorted int64 arrays that partition range(n_views).

    holdout: the test views. None: min(count, n_views − 1) indices spread evenly from the
    first to the last view (np.linspace rounded, deduplicated; 100 views, count 5 -> 0, 25,
    50, 74, 99; one view: the middle one).
    """
    if n_views < 1:
        raise UserError(f"a scene needs at least one view, got {n_views}")
    if holdout is None and count == 1 and n_views > 1:
        holdout = [n_views // 2]
    if holdout is None:
        count = min(count, n_views - 1)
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


def check_size_memory(source, n_views: int, H: int, W: int, size: int) -> None:
    """UserError naming `source` and --size, before loading, where `n_views` views of H×W
    pixels resized to width `size` would not fit in the memory available."""
    new_H = max(1, round(H * size / W))
    check_memory(n_views * new_H * size * BYTES_PER_LOADED_PIXEL,
                 f"{source}: --size {size} ({n_views} views at {size}×{new_H})")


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
    K = scale_intrinsics(intrinsics, (H, W), (new_H, new_W))
    return np.clip(resized, 0.0, 1.0).astype(np.float32), K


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


def _undo_scale(data_from_world, scale: float) -> np.ndarray:
    """data_from_world after the loader multiplied positions by `scale` once more."""
    base = np.eye(4) if data_from_world is None else np.asarray(data_from_world, np.float64)
    return base @ scaling(1.0 / scale)


def _rescaled(scene: Scene, scale: float | None) -> Scene:
    if scale is None or scale == 1.0:
        return scene
    scene.poses = scene.poses.copy()
    scene.poses[:, :3, 3] *= scale
    scene.data_from_world = _undo_scale(scene.data_from_world, scale)
    scene.near, scene.far = scene.near * scale, scene.far * scale
    return scene


def _intrinsics(focal: float, cx: float, cy: float) -> np.ndarray:
    return np.array([[focal, 0.0, cx], [0.0, focal, cy], [0.0, 0.0, 1.0]])

"""Per-view masks: one image per view saying which pixels belong to the scene.

Torch-free (numpy, Pillow). `apply_masks` finds each view's mask in a folder by the view's
name (`mask_path`), reads its opacity (`read_mask`), resizes it to the view (Pillow's box
filter) and composites the view over the scene's background with it, keeping the opacity as
`Scene.alpha` (so `--background random` can re-composite the same views).

Which file is a view's mask, for a view named NAME (the loaders' names: its image file without
the suffix, e.g. "IMG_0001" or "left/IMG_0001"), in this order: NAME.png, NAME.jpg, NAME.jpeg
(the common layout), then mask_NAME.png in the same sub-folder (nerfstudio's
`mask_<stem>.png`). A NAME that keeps its image suffix ("IMG_0001.jpg") tries those for itself
first (NAME.png is COLMAP's own mask naming, `IMG_0001.jpg.png`), then for its stem.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path, PurePosixPath

import numpy as np
from PIL import Image

from export.format.errors import UserError
from train.images import IMAGE_SUFFIXES, read_image
from train.scene import Scene

NERFSTUDIO_PREFIX = "mask_"
ASPECT_TOLERANCE = 0.01
"""A mask may have another size than its view (it is resized), not another shape."""


def apply_masks(scene: Scene, masks_dir: str | os.PathLike, names: list[str] | None = None
                ) -> Scene:
    """`scene` with every view composited over its background through its mask, and the
    masks as its alpha.

    names: one per view, what `mask_path` matches (None: `scene.names`). Where the scene has
    an alpha already (RGBA sources) the two multiply: its images are already composited, so
    image·m + (1 − m)·background is the source over the background through alpha·m.
    Returns a new Scene: images [N, H, W, 3] float32, alpha [N, H, W] float32 in [0, 1].
    """
    masks_dir = Path(masks_dir)
    names = scene.names if names is None else list(names)
    if names is None:
        raise UserError(f"{masks_dir}: the scene's views have no names to match masks by")
    if len(names) != scene.n_views:
        raise UserError(f"{masks_dir}: {len(names)} names for the {scene.n_views} views")
    if not masks_dir.is_dir():
        raise UserError(f"{masks_dir}: no such folder (the masks)")
    files = [mask_path(masks_dir, name) for name in names]
    masks = np.stack([_resized(read_mask(file), scene.H, scene.W, file)
                      for file in files])  # [N, H, W]
    background = np.asarray(scene.background, np.float32)
    images = (scene.images * masks[..., None]
              + (1.0 - masks[..., None]) * background).astype(np.float32)
    alpha = masks if scene.alpha is None else scene.alpha * masks
    return dataclasses.replace(scene, images=images, alpha=alpha.astype(np.float32))


def mask_path(masks_dir: str | os.PathLike, name: str) -> Path:
    """The mask file of the view `name` in masks_dir (the module docstring's order);
    UserError naming the view and the folder when there is none."""
    masks_dir = Path(masks_dir)
    view = PurePosixPath(name)
    bases = [view]
    if view.suffix.lower() in IMAGE_SUFFIXES:
        bases.append(view.with_suffix(""))
    for base in bases:
        candidates = [masks_dir / f"{base}{suffix}" for suffix in IMAGE_SUFFIXES]
        candidates.append(masks_dir / base.parent / f"{NERFSTUDIO_PREFIX}{base.name}.png")
        for candidate in candidates:
            if candidate.is_file():
                return candidate
    stem = bases[-1].name
    raise UserError(f"{masks_dir}: no mask for view {name} (looked for {stem}.png, .jpg, "
                    f".jpeg and {NERFSTUDIO_PREFIX}{stem}.png)")


def read_mask(path: str | os.PathLike) -> np.ndarray:
    """[H, W] float32 in [0, 1]: a greyscale image's values; an image with an alpha channel
    that is not opaque everywhere, its alpha (a cut-out); any other colour image, its first
    channel. UserError naming the file when it cannot be read."""
    pixels = read_image(path)  # greyscale comes back as RGB, alpha straight
    if pixels.shape[-1] == 4 and (pixels[..., 3] < 1.0).any():
        return np.ascontiguousarray(pixels[..., 3])
    return np.ascontiguousarray(pixels[..., 0])


def _resized(mask: np.ndarray, H: int, W: int, path: Path) -> np.ndarray:
    """mask [h, w] -> [H, W] float32 with Pillow's box filter (as it is when the sizes match);
    UserError naming the file when its aspect ratio is not the view's."""
    h, w = mask.shape
    if (h, w) == (H, W):
        return mask.astype(np.float32)
    if abs(w / h - W / H) > ASPECT_TOLERANCE * W / H:
        raise UserError(f"{path}: a {w}x{h} mask for {W}x{H} views (another aspect ratio)")
    resized = Image.fromarray(mask.astype(np.float32)).resize((W, H), Image.BOX)  # mode F
    return np.clip(np.asarray(resized, np.float32), 0.0, 1.0)

"""Reading and writing images: any Pillow format in, float32 RGB(A) in [0, 1] out."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from PIL import Image, UnidentifiedImageError

from export.format.errors import UserError, atomic_path
from export.format.posefile import composite, first_line

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
"""The files the scene loaders take for images (photos, views, masks), in the order a name
given without a suffix tries them (a transforms.json's file_path, a mask's view name)."""


def read_image(path: str | os.PathLike, where: str | None = None) -> np.ndarray:
    """[H, W, 3 or 4] float32 in [0, 1], alpha straight (not premultiplied) where the file has
    one: the one image reader (`load_image`, the scene loaders).

    Greyscale (1, L, I;16, I, F) becomes RGB; LA and palette images with transparency become
    RGBA; 16-bit greyscale keeps its 16 bits. Pillow decodes 16-bit colour PNGs to 8 bits per
    channel (their high byte), so those are read at 8-bit precision, in the right [0, 1] scale.
    where: what errors name before the file (e.g. "transforms.json: frame 3"); default none.
    Raises UserError naming the file.
    """
    path = Path(path)
    prefix = f"{where} ({path})" if where else str(path)
    if not path.is_file():
        raise UserError(f"{prefix}: no such image file")
    try:
        with Image.open(path) as img:
            img.load()
            pixels = _pixels(img)
    except UnidentifiedImageError:
        raise UserError(f"{prefix}: not an image Pillow can read") from None
    except (OSError, SyntaxError, ValueError, Image.DecompressionBombError) as error:
        raise UserError(f"{prefix}: unreadable or truncated image ({first_line(error)})"
                        ) from None
    if pixels.shape[0] == 0 or pixels.shape[1] == 0:
        raise UserError(f"{prefix}: image has zero size")
    if not np.isfinite(pixels).all():  # a float TIFF (mode F) can hold them
        raise UserError(f"{prefix}: holds NaN or infinite pixel values")
    return pixels


def image_size(path: str | os.PathLike) -> tuple[int, int] | None:
    """(width, height) of an image file from its header, or None when it cannot be read (the
    caller, or `read_image` later, names the file)."""
    try:
        with Image.open(path) as image:
            return image.size
    except (OSError, ValueError, UnidentifiedImageError):
        return None


def _pixels(img: Image.Image) -> np.ndarray:
    if img.mode == "P":
        img = img.convert("RGBA" if "transparency" in img.info else "RGB")
    if img.mode in ("1", "L"):
        img = img.convert("RGB")
    if img.mode in ("LA", "La", "PA", "RGBa"):
        img = img.convert("RGBA")
    if img.mode.startswith("I;16") or img.mode in ("I", "F"):
        data = np.asarray(img, dtype=np.float64)
        if img.mode == "F":
            peak = 1.0
        else:  # I;16 is a 16-bit file; the 32-bit mode I holds 8- or 16-bit data
            peak = 65535.0 if img.mode.startswith("I;16") or data.max() > 255 else 255.0
        grey = np.clip(data / peak, 0.0, 1.0).astype(np.float32)
        return np.repeat(grey[..., None], 3, axis=-1)
    if img.mode not in ("RGB", "RGBA"):
        img = img.convert("RGBA" if "A" in img.getbands() else "RGB")
    return np.asarray(img, dtype=np.float32) / 255.0


def load_image(path: str | os.PathLike, max_side: int | None = None) -> np.ndarray:
    """Read an image as float32 RGB [H, W, 3] in [0, 1] (`read_image`); RGBA (and LA, PA) is
    composited over black using its straight alpha. `max_side` downscales (box filter) so the
    longer side is `max_side` (never upscales). Raises UserError naming the file.
    """
    array = np.ascontiguousarray(composite(read_image(path), (0.0, 0.0, 0.0)))
    if max_side is not None:
        array = resize_max_side(array, max_side)
    return array


def resize_max_side(image: np.ndarray, max_side: int) -> np.ndarray:
    """Box-filter downscale [H, W, 3] so that max(H, W) == max_side (no upscaling)."""
    if max_side < 1:
        raise UserError(f"--max-side must be >= 1, got {max_side}")
    H, W = image.shape[:2]
    if max(H, W) <= max_side:
        return image
    scale = max_side / max(H, W)
    size = (max(1, round(W * scale)), max(1, round(H * scale)))
    channels = [
        np.asarray(Image.fromarray(image[..., c], mode="F").resize(size, Image.Resampling.BOX))
        for c in range(3)
    ]
    return np.stack(channels, axis=-1).astype(np.float32)


def save_image(path: str | os.PathLike, image: np.ndarray) -> None:
    """Write float [H, W, 3] (or [H, W]) in [0, 1] as an 8-bit PNG/JPEG, atomically."""
    array = np.clip(np.asarray(image, dtype=np.float32), 0.0, 1.0)
    array = (array * 255.0 + 0.5).astype(np.uint8)
    with atomic_path(path) as tmp:
        Image.fromarray(array).save(tmp)


UNIFORM_BACKGROUND_SHARE = 0.05
"""A capture whose views show their background colour (within 2/255) in at least this share
of the pixels is an object over a uniform background (`hull.foreground_mask`'s rule), not a
photographed place."""


def shows_background(images, background) -> bool:
    """Whether the views [N][H, W, 3] show the uniform `background` (UNIFORM_BACKGROUND_SHARE)."""
    colour = np.asarray(background, np.float32)
    share = np.mean([float((np.abs(np.asarray(view) - colour).max(axis=-1) <= 2.0 / 255.0)
                           .mean()) for view in images])
    return bool(share >= UNIFORM_BACKGROUND_SHARE)

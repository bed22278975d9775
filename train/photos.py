"""Photos or a video -> the folder of images that structure-from-motion reads (`nerf-train poses`).

Torch-free (numpy, Pillow, imageio-ffmpeg). Two sources:

    photos  a folder of .jpg / .jpeg / .png files (sorted by name; sub-folders and other files
            are ignored, and named when nothing usable is left). Each is decoded once here so
            that an unreadable file is refused before minutes of matching. EXIF orientation
            is applied: a rotated photo is written upright (its EXIF kept, orientation set to
            1) so that COLMAP, which reads pixels as stored, sees what the person saw; the
            others are copied byte for byte. COLMAP reads the focal-length prior from the EXIF
            that stays in the files (`train.sfm` reports which prior each camera got).
    video   any file ffmpeg decodes (imageio-ffmpeg's bundled binary): frames kept at `fps`,
            the sharpest frame of each 1/fps slot (variance of the Laplacian, as instant-ngp's
            colmap2nerf ranks frames), so motion-blurred frames are dropped for their sharper
            neighbours; a slot whose best frame is still far blurrier than the video's typical
            frame (below BLUR_FRACTION of the median sharpness) is dropped and counted.

One shared camera (the default) needs every image at one size: a photo of another size (or
rotation) is refused by name, with `--camera-per-image` as the way out.

Every problem raises `UserError` with one line naming the file.
"""

from __future__ import annotations

import os
import shutil
from dataclasses import dataclass
from pathlib import Path

import imageio_ffmpeg
import numpy as np
from PIL import Image, ImageOps, UnidentifiedImageError

from export.format.errors import UserError
from export.format.progress import progress_bar
from train.images import IMAGE_SUFFIXES

VIDEO_SUFFIXES = (".mp4", ".mov", ".m4v", ".avi", ".mkv", ".webm", ".mts")
MIN_IMAGES = 3
"""Fewer views cannot constrain a reconstruction (two give one relative pose, no check)."""
ORIENTATION_TAG = 0x0112
BLUR_FRACTION = 0.3
"""A video slot whose sharpest frame has less than this fraction of the median frame's
Laplacian variance is dropped (a whip pan, a refocus)."""
FRAME_JPEG_QUALITY = 95


@dataclass
class PreparedImages:
    """What `prepare_photos` / `extract_frames` wrote."""

    names: list[str]
    """The image file names in the output folder, sorted (a photo's own name is kept)."""
    sizes: list[tuple[int, int]]
    """(width, height) of each, upright."""
    rotated: list[str]
    """The photos written upright from their EXIF orientation."""
    dropped: list[str]
    """What was left out and why (video slots too blurred), one phrase each."""


def is_video(path: str | os.PathLike) -> bool:
    return Path(path).is_file() and Path(path).suffix.lower() in VIDEO_SUFFIXES


def list_photos(folder: str | os.PathLike) -> list[Path]:
    """The photos in `folder`, sorted by name; UserError when there are fewer than MIN_IMAGES."""
    folder = Path(folder)
    if not folder.exists():
        raise UserError(f"{folder}: does not exist")
    if not folder.is_dir():
        raise UserError(f"{folder}: is neither a folder of photos nor a video "
                        f"({', '.join(VIDEO_SUFFIXES)})")
    entries = sorted(folder.iterdir())
    photos = [p for p in entries if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES
              and not p.name.startswith(".")]
    if not photos:
        others = [p.name for p in entries if not p.name.startswith(".")][:3]
        found = f" (found: {', '.join(others)}{', …' if len(entries) > 3 else ''})" if others else ""
        raise UserError(f"{folder}: no photos ({', '.join(IMAGE_SUFFIXES)}){found}")
    if len(photos) < MIN_IMAGES:
        raise UserError(f"{folder}: {len(photos)} photo{'s' if len(photos) > 1 else ''}; "
                        f"structure-from-motion needs at least {MIN_IMAGES} overlapping views")
    return photos


def prepare_photos(photos: list[Path], out: Path, one_size: bool = True,
                   quiet: bool = False) -> PreparedImages:
    """Decode each photo, write it upright into `out` (a copy when EXIF says it is upright).

    one_size: every photo must have the first one's upright size (one shared camera)."""
    names, sizes, rotated = [], [], []
    for photo in progress_bar(photos, desc="photos", unit="img", disable=quiet, leave=False):
        try:
            with Image.open(photo) as image:
                image.load()
                orientation = image.getexif().get(ORIENTATION_TAG, 1)
                upright = ImageOps.exif_transpose(image) if orientation != 1 else image
                size = upright.size
                if orientation != 1:
                    exif = image.getexif()
                    exif[ORIENTATION_TAG] = 1
                    _save(upright, out / photo.name, exif)
                    rotated.append(photo.name)
        except (UnidentifiedImageError, Image.DecompressionBombError, OSError, SyntaxError,
                ValueError) as error:
            raise UserError(f"{photo}: not a readable image ({_reason(error)})") from None
        if one_size and sizes and size != sizes[0]:
            raise UserError(f"{photo}: {size[0]}×{size[1]}, but {photos[0].name} is "
                            f"{sizes[0][0]}×{sizes[0][1]}; one shared camera needs one size "
                            "(--camera-per-image gives each photo its own)")
        if orientation == 1:
            shutil.copyfile(photo, out / photo.name)
        names.append(photo.name)
        sizes.append(size)
    return PreparedImages(names, sizes, rotated, [])


def laplacian_variance(gray: np.ndarray) -> float:
    """Sharpness of a [H, W] grey image: variance of its 4-neighbour Laplacian (interior)."""
    g = gray.astype(np.float32)
    lap = (g[:-2, 1:-1] + g[2:, 1:-1] + g[1:-1, :-2] + g[1:-1, 2:]) - 4.0 * g[1:-1, 1:-1]
    return float(lap.var())


def extract_frames(video: Path, out: Path, fps: float, quiet: bool = False) -> PreparedImages:
    """Frames of `video` at `fps`: the sharpest of each 1/fps slot, written as JPEG."""
    try:
        reader = imageio_ffmpeg.read_frames(str(video))
        meta = next(reader)
    except (OSError, RuntimeError, StopIteration) as error:
        raise UserError(f"{video}: ffmpeg cannot decode it ({_reason(error)})") from None
    width, height = meta["size"]
    rate = float(meta.get("fps") or 0) or 30.0
    duration = float(meta.get("duration") or 0)
    if fps > rate:
        raise UserError(f"--fps {fps:g}: {video} has {rate:g} frames a second; ask for at most that")
    stem = "_".join(video.stem.split()) or "frame"  # no spaces: COLMAP's pair lists split on them
    sharpness: dict[int, float] = {}  # slot -> its best frame's; the frame itself is on disk
    best = None  # (slot, sharpness, rgb) of the slot being read: one frame held at a time
    total = int(duration * rate) or None

    def flush():
        slot, sharp, rgb = best
        _save(Image.fromarray(rgb), out / f"{stem}_{slot + 1:05d}.jpg")
        sharpness[slot] = sharp

    try:
        for index, frame in enumerate(progress_bar(reader, desc="frames", unit="frame",
                                                   total=total, disable=quiet, leave=False)):
            rgb = np.frombuffer(frame, np.uint8).reshape(height, width, 3)
            sharp = laplacian_variance(rgb.mean(axis=2))
            slot = int(index / rate * fps)
            if best is not None and slot != best[0]:
                flush()
                best = None
            if best is None or sharp > best[1]:
                best = (slot, sharp, rgb.copy())
        if best is not None:
            flush()
    except (OSError, RuntimeError) as error:
        raise UserError(f"{video}: ffmpeg stopped decoding it ({_reason(error)})") from None
    finally:
        reader.close()
    if not sharpness:
        raise UserError(f"{video}: no frames decoded")
    median = float(np.median(list(sharpness.values())))
    names, dropped = [], []
    for slot in sorted(sharpness):
        name = f"{stem}_{slot + 1:05d}.jpg"
        if sharpness[slot] < BLUR_FRACTION * median:
            dropped.append(f"{name} (blurred: sharpness {sharpness[slot] / median:.2f} of the median)")
            (out / name).unlink()
            continue
        names.append(name)
    if len(names) < MIN_IMAGES:
        raise UserError(f"{video}: {len(names)} sharp frame(s) at --fps {fps:g}; structure-"
                        f"from-motion needs at least {MIN_IMAGES} (try a larger --fps)")
    return PreparedImages(names, [(width, height)] * len(names), [], dropped)


def _save(image: Image.Image, path: Path, exif=None) -> None:
    kwargs = {"exif": exif} if exif is not None else {}
    if path.suffix.lower() in (".jpg", ".jpeg"):
        kwargs.update(quality=FRAME_JPEG_QUALITY, subsampling=0)
        image = image.convert("RGB") if image.mode not in ("RGB", "L") else image
    image.save(path, **kwargs)


def _reason(error: Exception) -> str:
    text = str(error).strip().splitlines()
    return text[-1][:120] if text else type(error).__name__

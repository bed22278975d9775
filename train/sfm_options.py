"""The choices of `nerf-train poses`, apart from `train.sfm` so that the parser (and every
`nerf-train --help`) does not import pycolmap (0.7 s on the 2-core machine)."""

from __future__ import annotations

from dataclasses import dataclass

CAMERA_MODELS = ("SIMPLE_RADIAL", "PINHOLE", "OPENCV", "SIMPLE_PINHOLE", "RADIAL")
MATCHERS = ("auto", "exhaustive", "sequential")
EXHAUSTIVE_MAX = 100
"""`--matcher auto` matches every pair up to this many images (≤ 4950 pairs), else sequentially."""
SEQUENTIAL_OVERLAP = 10
"""Sequential matching pairs each image with this many successors (COLMAP's default)."""
BAR_STEPS = 10
"""Extraction and matching run in about this many pycolmap calls, so that their bars move; each
call costs a start-up (fern: batches of 4 images cost ~3 s more than one call, BENCHMARKS.md
"Session 13"), so a call takes at least MIN_IMAGES_PER_CALL images / MIN_PAIRS_PER_CALL pairs."""
MIN_IMAGES_PER_CALL = 8
MIN_PAIRS_PER_CALL = 128

@dataclass
class SfmOptions:
    """The choices of `nerf-train poses` (its --help shows each)."""

    camera_model: str = "SIMPLE_RADIAL"
    """COLMAP camera model of the shared camera (distorted models are undistorted afterwards)."""
    max_size: int = 1600
    """Longer side, in pixels, that features are detected at (the images keep their size)."""
    matcher: str = "auto"
    camera_per_image: bool = False
    """Each image its own camera (mixed sizes or zooms) instead of one shared camera."""
    sequential: bool = False
    """The images are frames of a video, in order (`auto` then matches sequentially)."""
    seed: int = 0
    threads: int = -1
    quiet: bool = False

    def __post_init__(self):
        if self.camera_model not in CAMERA_MODELS:
            raise ValueError(f"--camera-model must be one of {', '.join(CAMERA_MODELS)}, "
                             f"got {self.camera_model!r}")
        if self.matcher not in MATCHERS:
            raise ValueError(f"--matcher must be one of {', '.join(MATCHERS)}, got {self.matcher!r}")

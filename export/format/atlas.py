"""The fast field's atlas layout (train/atlas.py builds and looks the atlases up in torch): which
tiles a grid level becomes and the atlas' shape, torch-free, so that the viewer can tell what
loading a model's atlases will cost (`viewer.site`) without building them."""

from __future__ import annotations

import math


def grid_shape(resolution) -> tuple[int, int, int]:
    """(D, H, W) = (z, y, x) cells of a grid level whose resolution is a number (a cube) or
    (x, y, z) cells, as `FastConfig.resolutions` and the ONNX metadata's model_config hold it."""
    x, y, z = (resolution,) * 3 if isinstance(resolution, int) else resolution
    return int(z), int(y), int(x)


def power_of_two(n: int) -> int:
    """The least power of two ≥ n (1 for n ≤ 1)."""
    return 1 << max(0, math.ceil(math.log2(n))) if n > 1 else 1


def atlas_tiles(shape) -> tuple[int, int]:
    """(tiles down a column, columns) of the atlas of a grid level of `shape` (D, H, W): one
    H × W tile per pair of neighbouring depth slices, column by column, in an atlas whose
    sides are powers of two (zeros beyond the tiles) and whose area is the least such.

    Why powers of two: onnxruntime and torch turn a normalised position n into a texel
    position with different float32 steps, ((n + 1)·S − 1)/2 and (n + 1)·S/2 − 0.5; with the
    side S a power of two both are exact after the one rounding of n + 1 that they share,
    so the two agree to the bit on where a point lies (else by ~10⁻³ texel on fern's finest
    level, which its σ turns into a 10⁻³ relative difference)."""
    D, H, W = shape
    pairs = max(D - 1, 1)

    def area(down: int) -> tuple[int, int]:
        width = power_of_two(math.ceil(pairs / down) * W)
        height = power_of_two(down * H)
        return width * height, abs(width - height)

    down = min(range(1, pairs + 1), key=area)
    return down, math.ceil(pairs / down)


def atlas_shape(shape, channels: int) -> tuple[int, int, int]:
    """(2C, 2^a, 2^b): the atlas of a grid level of `shape` (D, H, W) with `channels` (C)
    features: a slice and the next a texel (`train.atlas.pair_atlas` builds it)."""
    D, H, W = shape
    down, across = atlas_tiles(shape)
    return 2 * channels, power_of_two(down * H), power_of_two(across * W)

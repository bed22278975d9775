"""The fast field's grids as 2D atlases: the lookup the exported graph and every render of a
trained model use (`FastField._features`), the same trilinear values as training's 3D lookup
(`FastField._lookup`) up to float32 rounding; BENCHMARKS.md, "Session 21", says why.

A grid level [1, C, D, H, W] becomes tiles of its depth slices (`tile_grid`: what the ONNX
file stores), then an atlas whose texels hold a slice and the next as 2C channels
(`pair_atlas`: built once, by onnxruntime at load; `build_atlas`, the same in one write, cached
by the field), looked up with one bilinear 2D GridSample a level and a lerp along z
(`atlas_lookup`).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from export.format.atlas import atlas_shape, atlas_tiles, power_of_two  # noqa: F401


def tile_grid(grid: torch.Tensor) -> torch.Tensor:
    """[1, C, (down + 1)·H, across·W]: grid [1, C, D, H, W] as 2D tiles of its depth slices,
    column j holding slices j·down … j·down + down: one more than its pairs (`atlas_tiles`),
    so that the slice after every tile lies right below it. What the exported graph stores
    of a grid level (its size and a slice a column); `pair_atlas` makes the lookup's atlas."""
    C, D, H, W = grid.shape[1:]
    down, across = atlas_tiles((D, H, W))
    index = torch.tensor([min(j * down + r, D - 1) for j in range(across)
                          for r in range(down + 1)])
    tiles = grid[:, :, index].reshape(1, C, across, down + 1, H, W)
    return tiles.permute(0, 1, 3, 4, 2, 5).reshape(1, C, (down + 1) * H, across * W)


def pair_atlas(tiles: torch.Tensor, H: int) -> torch.Tensor:
    """[1, 2C, 2^a, 2^b]: the lookup's atlas of `tile_grid`'s tiles, zeros beyond them to
    sides that are powers of two (`atlas_tiles`): channels 0…C−1 the slice of each tile,
    C…2C−1 the slice after it (the tiles H rows lower)."""
    rows, width = tiles.shape[-2] - H, tiles.shape[-1]
    tiles = F.pad(tiles, (0, power_of_two(width) - width, 0, power_of_two(rows) - rows))
    return torch.cat((tiles[:, :, :-H], tiles[:, :, H:]), dim=1)


def build_atlas(grid: torch.Tensor, band: int = 16) -> torch.Tensor:
    """`pair_atlas(tile_grid(grid), H)` to the bit, written straight into the atlas: a zeroed
    [1, 2C, 2^a, 2^b] and each row of tiles copied in once, where the tiles, their padding and
    the two halves' concatenation were three copies of a grid level's size and more, a fixed
    cost of every evaluation (`bench/bench_atlas.py`, BENCHMARKS.md "Session 28"). What a
    trained model's renders in torch look the grids up through (`FastField`); the exported
    graph keeps pair_atlas, ops onnxruntime folds at load.

    grid may be a view of any strides (the fast field's stored grids are depth fastest:
    `train.grid_gradient.grid_view`): it is read a band of `band` rows of H at a time, each
    band made contiguous first, so that its transposing copy stays in the cache
    (BENCHMARKS.md, "Session 30")."""
    C, D, H, W = grid.shape[1:]
    down, across = atlas_tiles((D, H, W))
    _, rows, width = atlas_shape((D, H, W), C)
    atlas = grid.new_zeros(1, 2 * C, rows, width)
    for top in range(0, H, band):
        block = grid[0, :, :, top:top + band].contiguous()  # [C, D, band, W]
        # channels 0…C−1: tile rows 0 … down (tile_grid's, as far as the atlas holds them);
        # C…2C−1: rows 1 … down, the slice after each tile
        for half, first, count in ((0, 0, down + 1), (1, 1, down)):
            for r in range(count):
                bottom = min(top + band, H, rows - r * H)  # the atlas may end inside a tile
                if bottom <= top:
                    break
                index = torch.tensor([min(j * down + first + r, D - 1) for j in range(across)])
                tiles = block[:, index, :bottom - top].permute(0, 2, 1, 3)  # [C, h, across, W]
                atlas[0, half * C:(half + 1) * C, r * H + top:r * H + bottom, :across * W] \
                    .unflatten(2, (across, W)).copy_(tiles)
    return atlas


def atlas_lookup(x: torch.Tensor, atlases, shapes) -> torch.Tensor:
    """[n, features · levels]: `FastField._lookup` (trilinear, align_corners, border padding)
    at x [n, 3] in [-1, 1]³ through each level's atlas (`pair_atlas` of a grid of shape
    (D, H, W) in `shapes`): one bilinear 2D lookup of the point's two neighbouring depth
    slices at once, then a lerp along z.

    Why: onnxruntime's 3D GridSample does each channel's work per point in generic code; its
    bilinear 2D GridSample (zeros padding, no align_corners) plans a point once for all
    channels. With four channels it costs ~40 % of the 3D lookup, and an exact frame of fern
    ~25 % less (BENCHMARKS.md, "Session 21"). The values are those of the 3D lookup up to the
    float32 rounding of a position in the atlas: ~10⁻³ texel on fern's finest level, against
    ~10⁻⁴ in 3D."""
    n = x.shape[0]
    x = x.clamp(-1.0, 1.0)  # border padding: a point outside takes the face's value
    parts = 1 if torch.compiler.is_exporting() else \
        max(1, min(torch.get_num_threads(), n // 8192))  # torch parallelises over the batch
    feats = []
    for atlas, (D, H, W) in zip(atlases, shapes):
        down = atlas_tiles((D, H, W))[0]
        u = (x[:, 0] + 1.0) * (0.5 * (W - 1))  # align_corners: texel-centre coordinates
        v = (x[:, 1] + 1.0) * (0.5 * (H - 1))
        w = (x[:, 2] + 1.0) * (0.5 * (D - 1))
        z0 = torch.floor(w).clamp(0.0, float(max(D - 2, 0)))
        frac = w - z0
        column = torch.floor((z0 + 0.5) * (1.0 / down))
        row = z0 - column * down
        # the atlas' normalised coordinates (no align_corners: texel i spans [i, i + 1))
        nx = (column * W + u + 0.5) * (2.0 / atlas.shape[-1]) - 1.0  # sides: powers of two
        ny = (row * H + v + 0.5) * (2.0 / atlas.shape[-2]) - 1.0
        grid = torch.stack((nx, ny), dim=-1)
        if parts > 1 and n % parts:
            grid = F.pad(grid, (0, 0, 0, parts - n % parts))
        pair = F.grid_sample(atlas.expand(parts, -1, -1, -1), grid.reshape(parts, 1, -1, 2),
                             mode="bilinear", padding_mode="zeros", align_corners=False)
        pair = pair.transpose(0, 1).reshape(atlas.shape[1], -1)[:, :n]  # [2C, n]
        C = atlas.shape[1] // 2
        feats.append(pair[:C] + (pair[C:] - pair[:C]) * frac)
    return torch.cat(feats, dim=0).transpose(0, 1)

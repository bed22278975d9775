"""The fast field's grid lookup in training and its gradient (`train.fast.FastField`):
grid_sample's values, and each grid level's gradient either from grid_sample's backward op
(coarse levels) or scattered into the 8 corner cells of every point (fine levels), into
buffers kept from step to step (`GridGradients`). The gradient grid_sample's own autograd
gives (tests/train/test_fast.py), at less cost (BENCHMARKS.md, "Session 15", "Session 29").

The grids are stored depth fastest (`stored_grid`, `grid_view`): grid_sample reads them at
the flipped coordinates (`stored_coordinates`), and everything here works in that order.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def stored_grid(grid: torch.Tensor) -> torch.Tensor:
    """[1, C, W, H, D]: a grid level [1, C, D, H, W] (grid_sample's order: z, y, x) as the
    fast field stores it, x slowest and z fastest. A forward scene's ray marches along z (its
    NDC depth), so a ray's samples read neighbouring memory instead of slices a whole H·W
    apart: fern's finest level is looked up 1.5× faster, a step a few % cheaper (BENCHMARKS.md,
    "Session 30"). The transpose is its own inverse: `grid_view` is the same swap."""
    return grid.transpose(2, 4).contiguous()


def grid_view(stored: torch.Tensor) -> torch.Tensor:
    """[1, C, D, H, W], grid_sample's order: a stored grid (`stored_grid`) seen as its
    levels' shapes, the atlases and the tests know them (a view, no copy)."""
    return stored.transpose(2, 4)


def stored_coordinates(x: torch.Tensor) -> torch.Tensor:
    """Points x [..., 3] in [-1, 1]³ (x, y, z) as grid_sample's positions in a stored grid:
    (z, y, x), since grid_sample reads the last coordinate along the first spatial axis."""
    return x.flip(-1)


def per_thread(x: torch.Tensor) -> torch.Tensor:
    """[parts, n / parts, 1, 1, 3]: points x [n, 3] as grid_sample's positions, one batch entry
    a thread (torch's CPU 3D grid_sample parallelises over the batch only; the grid is
    expanded, not copied), padded to a multiple of the parts. Export keeps batch 1."""
    n = x.shape[0]
    parts = 1 if torch.compiler.is_exporting() else \
        max(1, min(torch.get_num_threads(), n // 8192))
    if parts > 1 and n % parts:
        x = F.pad(x, (0, 0, 0, parts - n % parts))
    return x.reshape(parts, -1, 1, 1, 3)


def dense_grid_grad(x: torch.Tensor, grid: torch.Tensor, upstream: torch.Tensor) -> torch.Tensor:
    """The gradient of `FastField._lookup` of one grid for the upstream gradient [n,
    features], at grid_sample's positions x [n, 3] (`stored_coordinates` of a stored grid):
    grid_sample's own backward op, called without autograd running the forward lookup again
    first (BENCHMARKS.md, "Session 29")."""
    positions = per_thread(x)
    parts, m = positions.shape[:2]
    features = grid.shape[1]
    outgoing = F.pad(upstream, (0, 0, 0, parts * m - upstream.shape[0]))
    outgoing = outgoing.reshape(parts, m, features).permute(0, 2, 1)[..., None, None]
    grad, _ = torch.ops.aten.grid_sampler_3d_backward(
        outgoing, grid.expand(parts, -1, -1, -1, -1), positions, 0, 1, True, [True, False])
    return grad.sum(dim=0, keepdim=True)  # (interpolation 0: bilinear; padding 1: border)


def corner_weights(x: torch.Tensor, shape) -> tuple[torch.Tensor, torch.Tensor]:
    """(index [n, 8] into the D·H·W cells of a grid of `shape` (D, H, W), weight [n, 8]): the
    corners grid_sample's trilinear lookup (align_corners, border padding; x[:, 0] → W,
    x[:, 1] → H, x[:, 2] → D) blends at positions x [n, 3] in [-1, 1]³, and how much of
    each; corner k is the offset (k & 1, k >> 1 & 1, k >> 2) along (W, H, D)."""
    D, H, W = shape
    size = x.new_tensor([W, H, D])
    u = torch.minimum(((x + 1) / 2 * (size - 1)).clamp(min=0), size - 1)
    base = torch.minimum(u.floor(), (size - 2).clamp(min=0))
    frac = u - base
    per_axis = torch.stack((1 - frac, frac), dim=-1)  # [n, 3 (x, y, z), 2 (offset 0, 1)]
    weight = (per_axis[:, 2, :, None, None] * per_axis[:, 1, None, :, None]
              * per_axis[:, 0, None, None, :]).reshape(-1, 8)
    cell = base.long()
    offsets = torch.tensor([dz * H * W + dy * W + dx
                            for dz in (0, 1) for dy in (0, 1) for dx in (0, 1)])
    return ((cell[:, 2] * H + cell[:, 1]) * W + cell[:, 0])[:, None] + offsets, weight


SCATTER_CELLS_PER_POINT = 8.0
"""A grid level's gradient is scattered (`GridLookup`) when it has at least this many cells
per looked-up point (a point touches 8); coarser levels keep grid_sample's dense backward,
whose cost grows with the cells, not the points (BENCHMARKS.md, "Session 15")."""


class GridLookup(torch.autograd.Function):
    """FastField's feature lookup in training: grid_sample's values, and the gradient of each
    fine grid scattered into the 8 corners of every point's cell (points carry none).

    grid_sample's own backward over the per-thread expanded grids zero-fills one whole grid
    gradient per thread, then sums them: on fern's finest levels that was a third of a
    training step. The scatter costs per point instead, so the coarse levels (fewer than
    SCATTER_CELLS_PER_POINT cells a point) keep grid_sample's backward.

    x: the points [n, 3] in the field's [-1, 1]³ (x, y, z); grids: stored (`stored_grid`);
    lookup(x, grids) -> features [n, features · levels].
    """

    @staticmethod
    def forward(ctx, x, lookup, gradients, *grids):
        ctx.save_for_backward(x, *grids)
        ctx.gradients = gradients
        return lookup(x, grids)

    @staticmethod
    def backward(ctx, grad):
        x, *grids = ctx.saved_tensors
        x = stored_coordinates(x)
        grads, column = [], 0
        for level, grid in enumerate(grids):
            features, shape = grid.shape[1], grid.shape[-3:]
            upstream = grad[:, column:column + features]
            column += features
            if shape.numel() < SCATTER_CELLS_PER_POINT * x.shape[0]:
                grads.append(dense_grid_grad(x, grid, upstream))
                continue
            index, weight = corner_weights(x, shape)
            index = index.reshape(-1)
            kept = None if ctx.gradients is None else ctx.gradients.buffer(level, index)
            grid_grad = kept if kept is not None else \
                torch.zeros(features, shape.numel(), dtype=grad.dtype, device=grad.device)
            for f in range(features):
                grid_grad[f].scatter_add_(0, index, (weight * upstream[:, f, None]).reshape(-1)
                                          .to(grid_grad.dtype))
            if kept is None:
                grads.append(grid_grad.reshape(grid.shape))
            else:  # written into the grid's .grad already
                ctx.gradients.written(level)
                grads.append(None)
        return (None, None, None, *grads)


class GridGradients:
    """The fine grids' gradients in training, written into buffers kept from step to step:
    a buffer is zero except at the cells the last step's scatter wrote, which the next
    backward clears (`index_fill_`, a cost per point) instead of writing a whole zero grid
    again (a cost per cell: fern's finest level has 47 M; BENCHMARKS.md, "Session 29").

    `buffer` makes it the grid's `.grad` itself (the lookup's backward returns None for that
    grid), so only `Tensor.backward` sees it, not `torch.autograd.grad`: training alone sets
    a field's `grid_gradients`. A buffer that anything else wrote since (a gradient
    accumulated into it, the ranks' all-reduce) has another version: it is zeroed whole, as
    before; a grid whose `.grad` holds another tensor gets its gradient the usual way."""

    def __init__(self, grids):
        self.grids = grids  # the field's ParameterList
        self.kept: dict[int, tuple[torch.Tensor, int | None, torch.Tensor]] = {}
        """level: (buffer [features, cells], its version once written, the cells written)"""

    def buffer(self, level: int, index: torch.Tensor) -> torch.Tensor | None:
        """The buffer [features, cells] that `index`'s cells are about to be scattered into,
        now the grid's `.grad`: zero but for this backward's earlier writes; None when the
        grid's `.grad` is another tensor."""
        grid = self.grids[level]
        buffer, version, written = self.kept.pop(level, (None, None, None))
        intact = buffer is not None and buffer._version == version
        if grid.grad is not None:
            if not (intact and grid.grad.data_ptr() == buffer.data_ptr()):
                return None
            index = torch.cat((written, index))  # a second lookup before the step
        elif intact:
            buffer.index_fill_(1, written, 0.0)
        else:
            buffer = torch.zeros(grid.shape[1], grid[0, 0].numel(), dtype=grid.dtype,
                                 device=grid.device)
        grid.grad = buffer.view(grid.shape)
        self.kept[level] = (buffer, None, index)
        return buffer

    def written(self, level: int) -> None:
        """The scatter into `buffer(level, …)` is done: record the version it left."""
        buffer, _, index = self.kept[level]
        self.kept[level] = (buffer, buffer._version, index)

import copy

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from train.atlas import atlas_lookup, atlas_tiles, build_atlas, pair_atlas, tile_grid
from train.data import load_scene
from train.fast import FastConfig, FastField, direction_runs, render_rays
from train.fit_scene import train_scene
from train.grid_gradient import SCATTER_CELLS_PER_POINT, GridGradients, grid_view, stored_grid
from train.presets import get_preset
from train.rendering import volumetric_rendering
from train.sampling import stratified_sampling


class SphereField(FastField):
    """Known geometry: σ = 40 inside a ball of radius 0.3 around (0.1, 0, 0), exactly 0 outside;
    colour varies with position and direction."""

    def density(self, points, with_features=False):
        sigma = 40.0 * ((points - torch.tensor([0.1, 0.0, 0.0])).norm(dim=-1) < 0.3).float()
        return (sigma, None) if with_features else sigma

    def forward_raw(self, points, directions, features=None):
        unit = directions / directions.norm(dim=-1, keepdim=True)
        rgb = torch.sigmoid(torch.cat((points[:, :2] * 3, unit[:, :1]), dim=-1))
        return rgb, self.density(points)


def rays(n=300, seed=0):
    g = torch.Generator().manual_seed(seed)
    origins = torch.tensor([0.0, 0.0, -1.3]).expand(n, 3)
    directions = torch.cat((torch.rand(n, 2, generator=g) - 0.5, torch.ones(n, 1)), dim=-1)
    return origins, directions


def test_packed_compositing_matches_the_reference():
    field = FastField(FastConfig(radius=0.7, resolutions=(8, 16), occupancy_resolution=16))
    with torch.no_grad():
        for g in field.grids:
            g.normal_(0, 1.5)
    o, d = rays()
    packed = render_rays(field, o, d, 0.667, 2.0, 64, use_occupancy=False)
    points, depths = stratified_sampling(o, d, 0.667, 2.0, 64)
    rgb, sigma = field.forward_raw(points.reshape(-1, 3),
                                   d[:, None].expand_as(points).reshape(-1, 3))
    reference = volumetric_rendering(rgb.reshape(300, 64, 3), sigma.reshape(300, 64), depths)
    assert 0.05 < reference.opacity.mean() < 0.95  # a non-trivial case
    for name in ("rgb", "depth", "opacity", "weights", "transmittance", "alpha"):
        torch.testing.assert_close(getattr(packed, name), getattr(reference, name),
                                   atol=1e-5, rtol=0, msg=name)


def test_occupancy_skipping_leaves_the_image_unchanged():
    field = SphereField(FastConfig(radius=0.7, resolutions=(4,), occupancy_resolution=32))
    occupied = field.update_occupancy(threshold=0.01 / (1.333 / 128))
    assert 0.0 < occupied < 0.25  # the grid found the ball and most space is empty
    o, d = rays(500)
    full = render_rays(field, o, d, 0.667, 2.0, 128, use_occupancy=False)
    skipped = render_rays(field, o, d, 0.667, 2.0, 128, use_occupancy=True)
    assert full.opacity.max() > 0.99 and full.opacity.min() < 0.01
    for name in ("rgb", "depth", "opacity"):
        torch.testing.assert_close(getattr(skipped, name), getattr(full, name), atol=1e-4,
                                   rtol=0)
    # and it really skips: far fewer samples are occupied than evaluated without the grid
    points, _ = stratified_sampling(o, d, 0.667, 2.0, 128)
    assert field.occupied(points).float().mean() < 0.2


def test_pruning_skips_the_samples_behind_a_surface_but_not_the_colour():
    field = SphereField(FastConfig(radius=0.7, resolutions=(4,), occupancy_resolution=8))
    evaluated = []
    forward = field.forward_raw
    field.forward_raw = lambda p, d, features=None: evaluated.append(p.shape[0]) or forward(p, d)
    o, d = rays(400)
    d = d * torch.tensor([0.3, 0.3, 1.0])  # a narrow bundle: most rays hit the ball
    full = render_rays(field, o, d, 0.667, 2.0, 128, use_occupancy=False)
    pruned = render_rays(field, o, d, 0.667, 2.0, 128, use_occupancy=False, prune_below=1e-3)
    # the ball hides what is behind it: those samples never reach the full field
    assert evaluated[1] < 0.7 * evaluated[0]
    # what a dropped sample could add is at most its transmittance (< 1e-3, summed over a ray)
    for name in ("rgb", "opacity"):
        torch.testing.assert_close(getattr(pruned, name), getattr(full, name), atol=2e-3, rtol=0)
    assert full.opacity.max() > 0.99  # some rays do hit the ball


def test_lookup_split_across_threads_equals_the_exported_single_batch():
    """_features splits large inputs into one grid_sample batch entry per thread (torch's
    3D grid_sample parallelises over the batch only); values and gradients must equal the
    single-batch lookup the ONNX graph uses, including an odd count that needs padding."""
    torch.manual_seed(0)
    field = FastField(FastConfig(resolutions=(8, 16, 32)))
    with torch.no_grad():
        for grid in field.grids:
            grid.uniform_(-1.0, 1.0)
    x = (torch.rand(20_001, 3) * 2 - 1).requires_grad_(True)
    threads = torch.get_num_threads()
    results = []
    try:
        for n_threads in (2, 1):  # 2: split into 2 batch entries; 1: one entry, as exported
            torch.set_num_threads(n_threads)
            features = field._features(x)
            grads = torch.autograd.grad((features ** 2).sum(), [x, *field.grids])
            results.append((features.detach(), grads))
    finally:
        torch.set_num_threads(threads)
    (split, split_grads), (single, single_grads) = results
    assert split.shape == (20_001, 2 * 3)
    torch.testing.assert_close(split, single, atol=1e-6, rtol=1e-6)
    for a, b in zip(split_grads, single_grads):
        torch.testing.assert_close(a, b, atol=1e-4, rtol=1e-5)


def test_training_lookup_scatters_the_gradient_grid_sample_computes():
    """In training a fine grid's gradient is scattered into each point's 8 corner cells
    (`GridLookup`), a coarse one's comes from grid_sample's backward; values and gradients
    must equal grid_sample's own, on grids with unequal sides (the finest two scattered:
    ≥ SCATTER_CELLS_PER_POINT cells a point), points inside, on the faces and outside the
    box (border padding clamps them to the faces)."""
    torch.manual_seed(0)
    field = FastField(FastConfig(resolutions=(8, (40, 30, 50), 48)))
    n = 6_001
    assert [g[0, 0].numel() >= SCATTER_CELLS_PER_POINT * n for g in field.grids] == \
        [False, True, True]
    with torch.no_grad():
        for grid in field.grids:
            grid.uniform_(-1.0, 1.0)
    x = torch.rand(n, 3) * 2.4 - 1.2
    x[:50] = torch.tensor([1.0, -1.0, 1.0])  # exactly on corners of the box
    x[50:100, 0] = 1.0
    upstream = torch.randn(n, 2 * 3)
    scattered = field._features(x)
    assert scattered.grad_fn is not None and "GridLookup" in type(scattered.grad_fn).__name__
    expected = field._lookup(x, tuple(field.grids))  # grid_sample's autograd
    torch.testing.assert_close(scattered, expected, atol=0, rtol=0)
    got = torch.autograd.grad((scattered * upstream).sum(), list(field.grids))
    want = torch.autograd.grad((expected * upstream).sum(), list(field.grids))
    for a, b in zip(got, want):
        torch.testing.assert_close(a, b, atol=1e-4, rtol=1e-5)


def test_a_coarse_grid_s_gradient_is_grid_sample_s_backward_without_a_second_lookup(
        monkeypatch):
    """A coarse level's gradient in training comes from grid_sample's backward op called
    directly (`dense_grid_grad`): the gradient autograd gives, split across 2 threads with
    an odd count that needs padding, and no grid_sample forward run again in the backward."""
    torch.manual_seed(0)
    field = FastField(FastConfig(resolutions=(8, (5, 7, 9))))
    with torch.no_grad():
        for grid in field.grids:
            grid.uniform_(-1.0, 1.0)
    n = 20_001
    x = torch.rand(n, 3) * 2.4 - 1.2
    upstream = torch.randn(n, 2 * 2)
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        expected = field._lookup(x, tuple(field.grids))  # grid_sample's autograd
        want = torch.autograd.grad((expected * upstream).sum(), list(field.grids))
        got_features = field._features(x)
        lookups = []
        original = F.grid_sample
        monkeypatch.setattr(F, "grid_sample", lambda *a, **k: lookups.append(1) or original(*a, **k))
        got = torch.autograd.grad((got_features * upstream).sum(), list(field.grids))
    finally:
        torch.set_num_threads(threads)
    assert lookups == []
    for a, b in zip(got, want):
        torch.testing.assert_close(a, b, atol=1e-6, rtol=1e-6)


def test_kept_grid_gradients_are_the_fresh_gradients_step_after_step():
    """With `GridGradients` (training's) a fine grid's gradient is scattered into a buffer
    kept from step to step, cleared where the last step wrote: each step's `.grad` must be
    the fresh gradient to the bit — step after step, after something else changed the buffer
    (an in-place op: zeroed whole), for two lookups in one backward (summed), and with a
    foreign `.grad` there first (accumulated the usual way)."""
    torch.manual_seed(0)
    kept = FastField(FastConfig(resolutions=(8, (40, 30, 50), 48)))
    with torch.no_grad():
        for grid in kept.grids:
            grid.uniform_(-1.0, 1.0)
    fresh = copy.deepcopy(kept)
    kept.grid_gradients = GridGradients(kept.grids)
    assert [g[0, 0].numel() >= SCATTER_CELLS_PER_POINT * 500 for g in kept.grids] == \
        [False, True, True]

    def step(field, points, upstreams, start):
        for grid, first in zip(field.grids, start):
            grid.grad = None if first is None else first.clone()
        for x, upstream in zip(points, upstreams):
            (field._features(x) * upstream).sum().backward()
        return [grid.grad.clone() for grid in field.grids]

    for round in range(5):
        points = [torch.rand(500, 3) * 2.2 - 1.1 for _ in range(2 if round == 3 else 1)]
        upstreams = [torch.randn(500, 6) for _ in points]
        start = [torch.randn_like(g) if round == 4 else None for g in kept.grids]
        got, want = step(kept, points, upstreams, start), step(fresh, points, upstreams, start)
        # two lookups: the kept buffer sums their scatters in one, autograd adds two tensors
        tolerance = 1e-6 if round == 3 else 0.0
        for level, (a, b) in enumerate(zip(got, want)):
            torch.testing.assert_close(a, b, atol=tolerance, rtol=tolerance,
                                       msg=f"round {round}, level {level}")
        if round < 4:  # the buffer is the grid's .grad
            assert kept.grids[1].grad.data_ptr() == kept.grid_gradients.kept[1][0].data_ptr()
        if round == 1:
            kept.grids[2].grad.add_(1.0)  # another write: the next step must zero it whole


ATLAS_ATOL = 2e-4
"""atlas_lookup against the 3D lookup on grids of values in [−1, 1] that jump from cell to
cell: the float32 rounding of a position in an atlas of ~500 texels (~3·10⁻⁵ texel)."""


def atlas_field() -> FastField:
    """Levels with unequal sides, one a single slice deep (D = 1), values that jump."""
    torch.manual_seed(0)
    field = FastField(FastConfig(resolutions=(8, (40, 30, 50), (5, 3, 1), 2)))
    with torch.no_grad():
        for grid in field.grids:
            grid.uniform_(-1.0, 1.0)
    return field


def atlas_points(n=20_001) -> torch.Tensor:
    x = torch.rand(n, 3, generator=torch.Generator().manual_seed(1)) * 2.4 - 1.2
    x[:50] = torch.tensor([1.0, -1.0, 1.0])  # corners, faces and outside the box
    x[50:100, 2] = 1.0
    x[100:150, 2] = -1.0
    return x


def test_the_atlas_holds_each_slice_and_the_next_in_one_tile():
    """tile_grid/pair_atlas: the tile that holds slice k in channels 0…C−1 holds slice k + 1
    in C…2C−1, every pair of neighbouring slices has a tile, and the sides are powers of two."""
    grid = torch.arange(2 * 7 * 3 * 5, dtype=torch.float32).reshape(1, 2, 7, 3, 5)
    down, across = atlas_tiles((7, 3, 5))
    atlas = pair_atlas(tile_grid(grid), 3)
    height, width = atlas.shape[-2:]
    assert atlas.shape[:2] == (1, 4) and height & (height - 1) == 0 and width & (width - 1) == 0
    assert down * across >= 6 and down * 3 <= height and across * 5 <= width
    for k in range(6):  # the pairs (k, k + 1)
        column, row = divmod(k, down)
        tile = atlas[0, :, row * 3:(row + 1) * 3, column * 5:(column + 1) * 5]
        torch.testing.assert_close(tile[:2], grid[0, :, k], atol=0, rtol=0)
        torch.testing.assert_close(tile[2:], grid[0, :, k + 1], atol=0, rtol=0)


@pytest.mark.parametrize("shape", [(7, 3, 5), (2, 5, 7), (3, 9, 4), (17, 3, 100), (1, 4, 4),
                                   (16, 16, 16), (30, 40, 60)])
def test_build_atlas_writes_pair_atlas_of_tile_grid_to_the_bit(shape):
    """build_atlas (a trained field's renders) is pair_atlas(tile_grid(grid)) (the exported
    graph's), texel for texel: the padding's zeros, the tiles, and the part of the row of tiles
    after the last pair that the atlas' power-of-two height keeps ((2, 5, 7): 3 of its 5
    rows), read in bands of rows (1, 2, 16: a band's end inside a tile and at H), from the
    grid as it is or from a stored grid's view (depth fastest, `grid_view`)."""
    grid = torch.randn(1, 3, *shape, generator=torch.Generator().manual_seed(sum(shape)))
    expected = pair_atlas(tile_grid(grid), shape[1])
    view = grid_view(stored_grid(grid))
    assert torch.equal(view, grid) and view.stride()[2] == 1
    for band in (1, 2, 16):
        for source in (grid, view):
            torch.testing.assert_close(build_atlas(source, band), expected, atol=0, rtol=0)


def test_the_atlas_lookup_equals_the_3d_lookup():
    """One bilinear 2D lookup of a point's two slices and a lerp along z: the trilinear
    lookup's values (align_corners, border padding) inside, on the faces and outside."""
    field = atlas_field()
    x = atlas_points()
    expected = field._lookup(x, tuple(field.grids))
    atlases = [pair_atlas(tile_grid(g), g.shape[-2]) for g in field.grid_views()]
    got = atlas_lookup(x, atlases, [tuple(g.shape[-3:]) for g in field.grid_views()])
    assert got.shape == expected.shape == (x.shape[0], 2 * 4)
    torch.testing.assert_close(got, expected, atol=ATLAS_ATOL, rtol=0)


def test_an_evaluating_field_looks_up_its_atlases_and_rebuilds_them_when_the_grids_change():
    """Eval mode without grad (every render of a trained model, and the exported graph) goes
    through the atlases; training (and anything with grad) through the 3D lookup. The cached
    atlases follow an in-place change of the grids."""
    field = atlas_field()
    x = atlas_points(4_001)
    shapes = [tuple(g.shape[-3:]) for g in field.grid_views()]

    def through_atlases():
        return atlas_lookup(x, [pair_atlas(tile_grid(g.detach()), g.shape[-2])
                                for g in field.grid_views()], shapes)

    with torch.no_grad():
        assert not torch.equal(through_atlases(), field._lookup(x, tuple(field.grids)))
        field.eval()
        torch.testing.assert_close(field._features(x), through_atlases(), atol=0, rtol=0)
        field.grids[1].mul_(-0.5)  # an optimiser step, in place
        torch.testing.assert_close(field._features(x), through_atlases(), atol=0, rtol=0)
        field.train()
        torch.testing.assert_close(field._features(x), field._lookup(x, tuple(field.grids)),
                                   atol=0, rtol=0)
    assert field._atlas_cache is None  # train() drops the atlases' memory


def test_the_full_pass_reuses_the_probes_features_with_the_same_values_and_gradients():
    """With early termination, the full pass takes the density probe's grid features of the
    visible samples back (`density(…, with_features=True)`) instead of looking them up
    again: the render and every parameter's gradient must equal the lookup's."""
    torch.manual_seed(0)
    field = FastField(FastConfig(radius=0.7, resolutions=(8, (12, 16, 20)),
                                 occupancy_resolution=16))
    with torch.no_grad():
        for g in field.grids:
            g.normal_(0, 1.5)
        field.density_net[-1].bias[0] += 3.0  # dense enough that rays turn opaque
    o, d = rays(400)
    forward, evaluated = field.forward_raw, []

    def render_and_grads():
        field.zero_grad(set_to_none=True)
        result = render_rays(field, o, d, 0.667, 2.0, 64, use_occupancy=False,
                             prune_below=1e-2, intermediates=False)
        (result.rgb.square().sum() + result.opacity.sum()).backward()
        return result, [p.grad.clone() for p in field.parameters()]

    field.forward_raw = lambda p, d, features=None: (evaluated.append(p.shape[0])
                                                     or forward(p, d, features))
    reused, reused_grads = render_and_grads()
    assert evaluated[0] < 0.6 * 400 * 64  # the probe hid many samples from the full pass
    field.forward_raw = lambda p, d, features=None: forward(p, d)  # look the features up again
    looked_up, looked_up_grads = render_and_grads()
    for name in ("rgb", "depth", "opacity"):
        torch.testing.assert_close(getattr(reused, name), getattr(looked_up, name),
                                   atol=1e-6, rtol=1e-6)
    for a, b in zip(reused_grads, looked_up_grads):
        torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)


def _exact_total_variation(field):
    """Σ over levels of the mean squared difference to the +x, +y, +z neighbour (each axis's
    mean over the cells that have one), the quantity `total_variation` estimates."""
    total = 0.0
    for g in field.grids:
        g = g.detach()[0]
        total += sum(float(torch.diff(g, dim=axis).square().mean()) for axis in (1, 2, 3))
    return total


def test_the_grids_are_stored_depth_fastest_and_read_as_grid_sample_reads_their_views():
    """A grid level is stored [1, C, W, H, D] (z fastest in memory); the training lookup of
    the stored grids gives grid_sample's values of their [1, C, D, H, W] views at the points
    as they are (x → W, y → H, z → D); the view and the store are one another's inverses, to
    the bit."""
    field = FastField(FastConfig(resolutions=((5, 7, 9), (11, 6, 4)), features=3))
    with torch.no_grad():
        for grid in field.grids:
            grid.normal_(0.0, 1.0, generator=torch.Generator().manual_seed(1))
    for grid, view, (x, y, z) in zip(field.grids, field.grid_views(), field.config.resolutions):
        assert grid.is_contiguous() and grid.shape == (1, 3, x, y, z)
        assert view.shape == (1, 3, z, y, x) and view.stride()[2] == 1
        assert torch.equal(stored_grid(view), grid) and torch.equal(grid_view(grid), view)
    x = torch.rand(3_000, 3, generator=torch.Generator().manual_seed(2)) * 2.4 - 1.2
    expected = torch.cat([F.grid_sample(view.detach(), x[None, :, None, None], mode="bilinear",
                                        padding_mode="border", align_corners=True)
                          .reshape(3, -1) for view in field.grid_views()]).T
    torch.testing.assert_close(field._lookup(x, tuple(field.grids)).detach(), expected,
                               atol=1e-6, rtol=0)


def _total_variation_of_the_views(field, n_cells, generator):
    """`total_variation` as it was on grids stored [1, C, D, H, W] (the cells drawn alike)."""
    total = 0.0
    for g in field.grid_views():
        D, H, W = g.shape[-3:]
        flat = g.contiguous().reshape(g.shape[1], -1)
        limit = torch.tensor([float(D), float(H), float(W)]).repeat(3, 1)[..., None]
        limit[[0, 1, 2], [0, 1, 2]] -= 1.0
        cell = (torch.rand((3, 3, n_cells), generator=generator) * limit).long()
        index = (cell[:, 0] * H + cell[:, 1]) * W + cell[:, 2]
        values = flat.index_select(1, torch.cat((index, index + torch.tensor([[H * W], [W], [1]])))
                                   .reshape(-1))
        here, there = values.reshape(-1, 2, 3 * n_cells).unbind(1)
        total = total + 3.0 * (there - here).square().mean()
    return total


def test_total_variation_of_stored_grids_takes_the_same_cells_and_neighbours():
    """On grids of unequal sides, stored depth fastest: the same estimate, to the bit, as the
    same random cells and their +z, +y, +x neighbours of the [D, H, W] views."""
    field = FastField(FastConfig(resolutions=((5, 7, 9), (11, 6, 4))))
    with torch.no_grad():
        for grid in field.grids:
            grid.normal_(0.0, 1.0, generator=torch.Generator().manual_seed(4))
    got = field.total_variation(500, torch.Generator().manual_seed(5))
    want = _total_variation_of_the_views(field, 500, torch.Generator().manual_seed(5))
    torch.testing.assert_close(got, want, atol=0, rtol=0)


def test_total_variation_estimates_the_grid_smoothness():
    """A constant grid has none; on rough random grids the random-cell estimate matches the
    full sum (rtol 2 %: 2^16 cells per level), and its gradient reaches every level."""
    field = FastField(FastConfig(resolutions=(8, 12, 20)))
    with torch.no_grad():
        for g in field.grids:
            g.fill_(0.3)
    g = torch.Generator().manual_seed(0)
    assert field.total_variation(1024, g).item() == 0.0
    with torch.no_grad():
        for grid in field.grids:
            grid.copy_(torch.randn(grid.shape, generator=g) * torch.linspace(0.5, 2.0, grid.shape[-1]))
    estimate = field.total_variation(2**16, g)
    np.testing.assert_allclose(estimate.item(), _exact_total_variation(field), rtol=0.02)
    estimate.backward()
    assert all(grid.grad is not None and grid.grad.abs().sum() > 0 for grid in field.grids)


def test_total_variation_weight_smooths_cells_no_ray_constrains():
    """Training with the TV penalty leaves the grids smoother than without it (same seed)."""
    scene = load_scene("procedural", size=24)
    preset = get_preset("fast").replace(iterations=30, eval_every=30, rays_per_batch=512,
                                        n_samples=32)
    plain = train_scene(scene, preset, progress=False).model
    smooth = train_scene(scene, preset.replace(tv_weight=1.0), progress=False).model
    assert _exact_total_variation(smooth) < 0.5 * _exact_total_variation(plain)


def test_the_occupancy_update_scores_each_cell_at_its_point_read_z_fastest():
    """update_occupancy evaluates its one random point a cell with z varying fastest (the
    stored grids' fastest axis, so neighbouring points read neighbouring memory) and files
    each σ under its own cell: cell (i, j, k) gets σ at (i, j, k) + its jitter, drawn in cell
    order."""
    G = 8
    field = FastField(FastConfig(resolutions=(8,), occupancy_resolution=G))
    calls = []

    def density(points):  # σ from the point alone: where each value lands is checkable
        calls.append(points)
        x = field.normalise(points)  # in [-1, 1]³: σ in [89, 311], all positive
        return 200.0 + x[:, 0] + 10.0 * x[:, 1] + 100.0 * x[:, 2]

    field.density = density
    field.update_occupancy(threshold=0.0, decay=0.0, generator=torch.Generator().manual_seed(3))
    cells = ((field.normalise(calls[0][:3]) + 1.0) / 2.0 * G).floor().long()
    assert field.grid_views()[0].stride()[2:] == (1, 8, 64)  # z, y, x: z fastest in memory
    assert cells.tolist() == [[0, 0, 0], [0, 0, 1], [0, 0, 2]]  # z fastest
    index = torch.stack(torch.meshgrid(*[torch.arange(G)] * 3, indexing="ij"), -1)
    jitter = torch.rand((G ** 3, 3), generator=torch.Generator().manual_seed(3)).reshape(G, G, G, 3)
    points = ((index + jitter) / G * 2.0 - 1.0) * field.half_extent + field.center
    torch.testing.assert_close(field.occupancy_density, density(points.reshape(-1, 3))
                               .reshape(G, G, G), atol=1e-5, rtol=0)


def test_occupancy_update_never_empties_a_faint_field():
    """A field whose density is below the threshold everywhere (early training, or after a
    bad step) keeps its densest cells: an empty grid would stop all training for good. A
    field dense enough is thresholded as asked."""
    field = FastField(FastConfig(resolutions=(8,), occupancy_resolution=16))
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        field.grids[0].normal_(0.0, 1.0, generator=g)
        field.density_net[-1].bias[0] = -5.0  # σ ≈ e^-6 · e^(±few): far below 1.0 everywhere
    fraction = field.update_occupancy(threshold=1.0, generator=g)
    assert 0.05 < fraction < 1.0, fraction  # (dilated by a cell: most of this small grid)
    assert field.occupancy_density.max() < 1.0  # it was the mean, not the threshold, that cut
    with torch.no_grad():
        field.density_net[-1].bias[0] = 8.0  # now dense everywhere: σ ≫ 1
    assert field.update_occupancy(threshold=1.0, generator=g) == 1.0


def test_direction_runs_mark_each_run_of_equal_rows():
    d = torch.tensor([[1.0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 0, 0], [1, 0, 0], [1, 0, 0]])
    starts, ray = direction_runs(d)
    assert starts.tolist() == [0, 2, 3] and ray.tolist() == [0, 0, 1, 2, 2, 2]
    assert [t.tolist() for t in direction_runs(torch.ones(1, 3))] == [[0], [0]]
    assert [t.numel() for t in direction_runs(torch.zeros(0, 3))] == [0, 0]
    nan = torch.full((3, 3), float("nan"))  # never equal to itself: a run each
    assert direction_runs(nan)[0].tolist() == [0, 1, 2]


def ray_major_inputs(n_rays=60, seed=0):
    """(points, directions) as renderers pass them: each ray's samples one after the other
    (1 … 30 a ray), directions raw (not normalised), one ray's the same as another's."""
    g = torch.Generator().manual_seed(seed)
    counts = torch.randint(1, 31, (n_rays,), generator=g)
    ray_directions = torch.randn(n_rays, 3, generator=g)
    ray_directions *= torch.rand(n_rays, 1, generator=g) + 0.2  # raw lengths
    ray_directions[7] = ray_directions[3]  # a later ray looking the same way as an earlier one
    directions = ray_directions.repeat_interleave(counts, 0)
    points = torch.rand(directions.shape[0], 3, generator=g) * 1.6 - 0.8
    return points, directions


@pytest.mark.parametrize("order", ["ray-major", "shuffled"])
def test_a_trained_model_encodes_a_direction_once_a_ray_with_the_per_sample_values(
        order, monkeypatch):
    """An evaluating field (a trained model's renders, the exported graph) runs the
    direction's encoding and the colour MLP's first layer once a run of equal directions;
    its colours are the per-sample formula's (training's) within float32 rounding, whatever
    the order of the rows."""
    torch.manual_seed(0)
    field = atlas_field().eval()
    with torch.no_grad():
        for p in list(field.density_net.parameters()) + list(field.color_net.parameters()):
            p.normal_(0.0, 0.5)
    points, directions = ray_major_inputs()
    if order == "shuffled":
        shuffle = torch.randperm(points.shape[0], generator=torch.Generator().manual_seed(2))
        points, directions = points[shuffle], directions[shuffle]
    encode, rows = field._encode_directions, []
    monkeypatch.setattr(field, "_encode_directions",
                        lambda d: rows.append(d.shape[0]) or encode(d))
    with torch.no_grad():
        rgb, sigma = field.forward_raw(points, directions)
        sigma_ref, geo, _ = field._density(field.normalise(points))
        rgb_ref = torch.sigmoid(field.color_net(torch.cat((geo, encode(directions)), dim=-1)))
    runs = 1 + int((directions[1:] != directions[:-1]).any(-1).sum())
    assert rows[0] == runs and (runs == 60 if order == "ray-major" else runs > 0.9 * len(points))
    torch.testing.assert_close(rgb, rgb_ref, atol=1e-5, rtol=1e-5)  # float32 rounding
    assert torch.equal(sigma, sigma_ref)

"""Empty-space skipping and early termination in the viewer, against the torch fast field."""

import numpy as np
import pytest
import torch

from export.onnx_export import export_model
from export.format.occupancy import OccupancyGrid
from export.format.runtime import open_model
from train.data import load_scene
from train.fast import FastConfig, FastField
from train.fit_scene import render_config_for
from train.hull import carve_occupancy
from train.render import render_view
from train.presets import get_preset
from viewer.headless import HeadlessRenderer
from viewer.pipeline import RenderSettings, onnx_infer
from viewer.skipping import SkippingInfer

SIZE = 24


@pytest.fixture(scope="module")
def fast_model(tmp_path_factory):
    """A small fast field with non-trivial density and the procedural scene's visual hull."""
    scene = load_scene("procedural", size=SIZE)
    center, radius = scene.scene_bounds()
    torch.manual_seed(0)
    field = FastField(FastConfig(center=tuple(center), radius=radius, resolutions=(8, 16),
                                 occupancy_resolution=32))
    with torch.no_grad():
        for grid in field.grids:
            grid.normal_(0.0, 1.0)
        field.density_net[-1].bias[0] = 6.0  # dense enough that rays saturate
    carve_occupancy(field, scene.images, scene.poses, scene.intrinsics)
    field.eval()
    preset = get_preset("fast").replace(n_samples=48)
    render_config = render_config_for(scene, preset, np.arange(3, scene.n_views), np.arange(3))
    path = tmp_path_factory.mktemp("fast") / "fast.onnx"
    export_model(field, "fast", render_config, {"test_psnr": None}, path)
    return field, scene, render_config, path


def test_occupancy_metadata_round_trips(fast_model):
    field, _, _, path = fast_model
    grid = OccupancyGrid.from_metadata(open_model(path).metadata)
    assert np.array_equal(grid.grid, field.occupancy.numpy())
    assert 0.02 < grid.fraction < 0.6
    points = (np.random.default_rng(0).uniform(-1, 1, (5000, 3)) * 0.8).astype(np.float32)
    assert np.array_equal(grid.occupied(points), field.occupied(torch.as_tensor(points)).numpy())


def test_fast_model_onnx_matches_torch_per_sample(fast_model):
    field, _, _, path = fast_model
    model = open_model(path)
    rng = np.random.default_rng(1)
    points = rng.uniform(-0.8, 0.8, (3000, 3)).astype(np.float32)
    dirs = rng.normal(size=(3000, 3)).astype(np.float32)
    rgb, sigma = model.run(points, dirs, chunk=1000)
    with torch.no_grad():
        rgb_t, sigma_t = field.forward_raw(torch.as_tensor(points), torch.as_tensor(dirs))
    np.testing.assert_allclose(rgb, rgb_t.numpy(), atol=1e-5, rtol=1e-5)
    np.testing.assert_allclose(sigma, sigma_t.numpy(), atol=1e-5, rtol=1e-5)


def test_skipping_render_matches_torch_reference(fast_model, gl_ctx):
    field, scene, rc, path = fast_model
    model = open_model(path)
    with HeadlessRenderer(model, RenderSettings(), ctx=gl_ctx) as renderer:
        assert isinstance(renderer.pipeline.infer, SkippingInfer)
        frame = renderer.render(scene.poses[0], SIZE, SIZE, scene.intrinsics)
        evaluated = renderer.pipeline.infer.evaluated
    reference = render_view(field, scene.poses[0], scene.intrinsics, SIZE, SIZE, rc["near"],
                            rc["far"], rc["n_samples"])
    assert 0.1 < reference.opacity.mean() < 0.99
    np.testing.assert_allclose(frame.rgb, reference.rgb.numpy(), atol=1e-4, rtol=0)
    np.testing.assert_allclose(frame.opacity, reference.opacity.numpy(), atol=1e-4, rtol=0)
    np.testing.assert_allclose(frame.depth, reference.depth.numpy(), atol=1e-4, rtol=0)
    assert evaluated < 0.6 * SIZE * SIZE * rc["n_samples"]  # it really skipped


def test_refined_grid_renders_close_to_the_exact_frame(fast_model, gl_ctx, tmp_path):
    """`bake` on a model with its own grid refines it (2× finer, inside it): the frame stays
    close to the exact one and evaluates no more samples."""
    import shutil

    _, scene, _, path = fast_model
    copy = tmp_path / "fast.onnx"  # the refined grid is cached next to the model
    shutil.copy(path, copy)
    model = open_model(copy)
    frames, evaluated = {}, {}
    for bake in (False, True):
        with HeadlessRenderer(model, RenderSettings(bake=bake), ctx=gl_ctx) as renderer:
            frames[bake] = renderer.render(scene.poses[0], SIZE, SIZE, scene.intrinsics)
            evaluated[bake] = renderer.pipeline.infer.evaluated
            resolution = renderer.pipeline.infer.occupancy.grid.shape[0]
    assert resolution == 2 * OccupancyGrid.from_metadata(model.metadata).grid.shape[0]
    assert copy.with_name("fast.onnx.occupancy.npz").is_file()
    assert evaluated[True] <= evaluated[False]
    np.testing.assert_allclose(frames[True].rgb, frames[False].rgb, atol=0.05, rtol=0)
    np.testing.assert_allclose(frames[True].opacity, frames[False].opacity, atol=0.05, rtol=0)


@pytest.mark.parametrize("threshold", [1e-2, 1e-3])
def test_early_termination_changes_colour_by_less_than_threshold(fast_model, threshold):
    _, scene, rc, path = fast_model
    model = open_model(path)
    depths = np.float32(rc["near"]) + np.arange(48, dtype=np.float32) * np.float32(
        (rc["far"] - rc["near"]) / 48)
    from viewer.rays import get_rays, sample_points

    origins, directions = get_rays(SIZE, SIZE, np.asarray(scene.intrinsics, np.float64),
                                   scene.poses[0])
    points = sample_points(origins.reshape(-1, 3), directions.reshape(-1, 3), depths)
    dirs = np.broadcast_to(directions.reshape(-1, 1, 3), points.shape).reshape(-1, 3)
    grid = OccupancyGrid.from_metadata(model.metadata)
    exact = SkippingInfer(onnx_infer(model), depths, grid)
    early = SkippingInfer(onnx_infer(model), depths, grid, early_stop=threshold, slab=8)
    outputs = {}
    for name, infer in (("exact", exact), ("early", early)):
        rgb, sigma = infer(points.reshape(-1, 3), dirs)
        r = torch_composite(rgb.reshape(-1, 48, 3), sigma.reshape(-1, 48), depths)
        outputs[name] = r
    assert early.evaluated < exact.evaluated
    diff = np.abs(outputs["early"][0] - outputs["exact"][0]).max()
    assert diff < threshold, diff
    assert np.abs(outputs["early"][1] - outputs["exact"][1]).max() < threshold


def torch_composite(rgb, sigma, depths):
    from train.rendering import volumetric_rendering

    r = volumetric_rendering(torch.as_tensor(rgb), torch.as_tensor(sigma),
                             torch.as_tensor(depths).expand(sigma.shape[0], -1))
    return r.rgb.numpy(), r.opacity.numpy()


def test_per_axis_box_occupancy_round_trips():
    """A fitted box has its own half side per axis; the viewer's grid must index it the same."""
    from export.onnx_export import occupancy_metadata

    scene = load_scene("procedural", size=SIZE)
    field = FastField(FastConfig(center=(0.05, -0.1, 0.02), radius=(0.3, 0.55, 0.42),
                                 resolutions=(4,), occupancy_resolution=16))
    carve_occupancy(field, scene.images, scene.poses, scene.intrinsics)
    grid = OccupancyGrid.from_metadata({"occupancy": occupancy_metadata(field)})
    assert 0.05 < grid.fraction < 0.95
    points = np.random.default_rng(3).uniform(-0.7, 0.7, (20000, 3)).astype(np.float32)
    np.testing.assert_array_equal(grid.occupied(points),
                                  field.occupied(torch.as_tensor(points)).numpy())
    # and the box really is per axis: a point inside along x only for the longer axes
    assert not grid.occupied(np.array([[0.05 + 0.35, -0.1, 0.02]], np.float32))[0]


def test_box_clipped_occupancy_equals_the_per_point_lookup():
    """SkippingInfer tests cells only between each ray's entry into and exit from the grid's
    box; the mask must equal OccupancyGrid.occupied on every sample, also for rays that start
    inside the box, run parallel to a face, or miss it."""
    rng = np.random.default_rng(5)
    grid = OccupancyGrid(rng.random((16, 16, 16)) < 0.3, center=(0.1, -0.05, 0.2),
                         radius=(0.3, 0.5, 0.4))
    depths = np.linspace(0.2, 2.5, 96, dtype=np.float32)
    n = 400
    origins = rng.uniform(-1.5, 1.5, (n, 3)).astype(np.float32)
    origins[:50] = grid.center + rng.uniform(-0.2, 0.2, (50, 3))  # inside the box
    directions = rng.normal(size=(n, 3)).astype(np.float32)
    directions[50:100, 1:] = 0.0  # parallel to the x axis
    directions[100:150, 2] = 0.0  # parallel to the xy plane
    aim = grid.center + rng.uniform(-0.3, 0.3, (250, 3)) - origins[150:]  # through the box
    directions[150:] = aim / np.linalg.norm(aim, axis=1, keepdims=True)
    points = origins[:, None] + depths[None, :, None] * directions[:, None]
    skipping = SkippingInfer(lambda p, d: (np.zeros_like(p), np.zeros(len(p))), depths, grid)
    expected = grid.occupied(points)
    assert expected.sum() > 500 and (~expected).sum() > 500
    np.testing.assert_array_equal(skipping._occupied(points), expected)


@pytest.mark.parametrize("early_stop", [None, 1e-3])
def test_infer_rays_equals_the_per_sample_call(early_stop):
    """The pipeline's whole-ray path must return exactly what the per-sample call returns on
    the dense points (same points bit for bit, same skipped samples, same early stop)."""
    from viewer.rays import sample_points

    rng = np.random.default_rng(7)
    grid = OccupancyGrid(rng.random((12, 12, 12)) < 0.4, center=(0.0, 0.1, -0.1),
                         radius=(0.4, 0.3, 0.5))
    depths = np.linspace(0.5, 2.5, 64, dtype=np.float32)
    origins = rng.uniform(-1.8, 1.8, (300, 3)).astype(np.float32)
    aim = grid.center + rng.uniform(-0.3, 0.3, (300, 3)) - origins
    directions = (aim / np.linalg.norm(aim, axis=1, keepdims=True) * 1.3).astype(np.float32)
    origins[:30] = grid.center + rng.uniform(-0.2, 0.2, (30, 3))  # starting inside the box
    directions[30:60, 1:] = 0.0  # parallel to the x axis (through or beside the box)
    directions[60:90] = rng.normal(size=(30, 3))  # mostly missing the box

    def field(points, dirs):  # dense near the box centre, colour from position and direction
        sigma = 30.0 * np.exp(-8.0 * np.sum((points - grid.center) ** 2, axis=-1)) - 2.0
        return (0.5 + 0.4 * np.tanh(points + dirs)).astype(np.float32), sigma.astype(np.float32)

    dense = SkippingInfer(field, depths, grid, early_stop=early_stop)
    points = sample_points(origins, directions, depths)
    rgb_a, sigma_a = dense(points.reshape(-1, 3),
                           np.repeat(directions, len(depths), axis=0))
    rays = SkippingInfer(field, depths, grid, early_stop=early_stop)
    rgb_b, sigma_b = rays.infer_rays(origins, directions)
    assert dense.evaluated == rays.evaluated > 1000
    np.testing.assert_array_equal(sigma_b, sigma_a)
    np.testing.assert_array_equal(rgb_b, rgb_a)


def test_column_lookup_equals_the_row_lookup():
    """occupied_columns (x, y, z arrays) must give occupied's answer on every point, also on
    the box faces and cell boundaries, where float rounding decides."""
    rng = np.random.default_rng(11)
    for radius in (0.45, (0.3, 0.5, 0.4)):
        grid = OccupancyGrid(rng.random((8, 8, 8)) < 0.5, center=(0.1, -0.2, 0.05),
                             radius=radius)
        half = np.broadcast_to(grid.radius, (3,))
        cells = rng.integers(-1, 10, (4000, 3)) / 8.0 * 2.0 - 1.0  # cell boundaries, faces
        points = np.concatenate([
            rng.uniform(-0.8, 0.8, (20000, 3)),
            grid.center + cells * half,
            grid.center + cells * half + rng.choice([-1e-7, 0.0, 1e-7], (4000, 3)),
        ]).astype(np.float32)
        expected = grid.occupied(points)
        assert expected.sum() > 1000 and (~expected).sum() > 1000
        np.testing.assert_array_equal(grid.occupied_columns(*points.T), expected)


def test_early_termination_counts_each_ray_from_its_first_occupied_sample():
    # an opaque slab (σ huge) filling the upper half of the box in z, rays along +z from
    # different heights: each is opaque after its first occupied sample, so each evaluates
    # exactly one slab of `slab` samples, wherever along it that first sample lies (slabs of
    # sample indices from the near plane evaluated up to 15 more)
    grid = np.zeros((8, 8, 8), bool)
    grid[:, :, 4:] = True
    occupancy = OccupancyGrid(grid, np.zeros(3, np.float32), 1.0)
    depths = np.linspace(0.5, 3.0, 64, dtype=np.float32)
    n = 40
    origins = np.zeros((n, 3), np.float32)
    origins[:, :2] = np.linspace(-0.5, 0.5, n)[:, None]
    origins[:, 2] = -1.6 + np.linspace(0.0, 0.6, n)  # the first occupied index varies
    directions = np.tile(np.array([[0.0, 0.0, 1.0]], np.float32), (n, 1))

    def opaque(points, dirs):
        return np.full((len(points), 3), 0.5, np.float32), np.full(len(points), 1e4, np.float32)

    packed = SkippingInfer(opaque, depths, occupancy, early_stop=1e-3, slab=4).infer_packed(
        origins, directions)
    counts = np.diff(packed.ray_start)
    first = packed.sample[packed.ray_start[:-1]]
    assert len(np.unique(first % 16)) > 4  # the rays do start at different places
    np.testing.assert_array_equal(counts, np.full(n, 4))
    depth_z = origins[:, 2] + depths[first]  # the first evaluated sample is the first occupied
    assert (depth_z >= 0).all() and (depth_z - (depths[1] - depths[0]) < 0).all()

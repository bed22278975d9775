"""Baked occupancy grids (viewer/bake.py): for models without one and refined from a model's
own; what they keep, the cache."""

import numpy as np
import pytest

from viewer.bake import bake_occupancy, cache_path, cached_occupancy, refine_occupancy
from viewer.skipping import SkippingInfer

CENTER = np.array([0.1, -0.2, 0.05], np.float32)
BALL = 0.3  # density lives in this ball around CENTER only
METADATA = {"scene_center": CENTER.tolist(), "scene_radius": 0.6, "near": 0.5, "far": 2.5,
            "n_samples": 64}


class Ball:
    """infer(points, directions) -> (rgb, sigma) of an analytic ball; counts its calls."""

    def __init__(self):
        self.calls = 0

    def __call__(self, points, directions):
        self.calls += 1
        points = np.asarray(points, np.float32)
        inside = np.linalg.norm(points - CENTER, axis=-1) < BALL
        rgb = np.full(points.shape, 0.5, np.float32)
        return rgb, np.where(inside, 20.0, 0.0).astype(np.float32)


def test_baked_grid_covers_the_ball_and_little_else():
    grid = bake_occupancy(Ball(), METADATA, resolution=24, probes=4)
    G = 24
    idx = np.stack(np.meshgrid(*[np.arange(G)] * 3, indexing="ij"), -1)
    centres = ((idx + 0.5) / G * 2 - 1) * 0.6 + CENTER
    distance = np.linalg.norm(centres - CENTER, axis=-1)
    cell = 1.2 / G
    assert grid.grid[distance < BALL].all()
    assert not grid.grid[distance > BALL + 2.5 * cell * np.sqrt(3)].any()
    assert 0.05 < grid.fraction < 0.35


class FoggyBall(Ball):
    """The ball plus a faint fog everywhere: σδ = 0.01 per sample step (δ = 2/64)."""

    def __call__(self, points, directions):
        rgb, sigma = super().__call__(points, directions)
        return rgb, sigma + np.float32(0.01 * 64 / 2)


def test_the_threshold_drops_faint_fog_and_keeps_the_ball():
    default = bake_occupancy(FoggyBall(), METADATA, resolution=16, probes=2)  # σδ > 0.2
    assert 0.05 < default.fraction < 0.35  # the ball and its dilation, not the fog
    assert bake_occupancy(FoggyBall(), METADATA, resolution=16, probes=2,
                          sigma_delta=1e-4).fraction == 1.0  # a low threshold keeps the fog


def test_skipping_with_a_baked_grid_drops_no_sample_with_density():
    ball = Ball()
    grid = bake_occupancy(ball, METADATA, resolution=24, probes=4)
    rng = np.random.default_rng(0)
    depths = np.linspace(METADATA["near"], METADATA["far"], 64, dtype=np.float32)
    origins = rng.normal(size=(300, 3)).astype(np.float32)
    origins *= 1.6 / np.linalg.norm(origins, axis=-1, keepdims=True)
    targets = CENTER + rng.uniform(-0.35, 0.35, (300, 3)).astype(np.float32)
    directions = (targets - origins) / np.linalg.norm(targets - origins, axis=-1, keepdims=True)
    points = (origins[:, None] + depths[None, :, None] * directions[:, None]).reshape(-1, 3)
    dirs = np.repeat(directions, 64, axis=0)
    skipping = SkippingInfer(ball, depths, grid)
    rgb, sigma = skipping(points, dirs)
    _, exact = ball(points, dirs)
    assert (exact > 0).sum() > 1000  # the rays do cross the ball
    np.testing.assert_array_equal(sigma, exact)  # every sample with density was evaluated
    assert skipping.evaluated < 0.5 * points.shape[0]  # and most empty ones were not


class StubModel:
    def __init__(self, path):
        self.path, self.metadata = path, METADATA


def test_grid_is_cached_next_to_the_model_and_rebaked_when_it_changes(tmp_path):
    model_file = tmp_path / "model.onnx"
    model_file.write_bytes(b"version 1")
    ball, messages = Ball(), []
    first = cached_occupancy(StubModel(model_file), ball, resolution=16, probes=2,
                             log=messages.append)
    assert cache_path(model_file).is_file() and ball.calls > 0
    calls = ball.calls
    again = cached_occupancy(StubModel(model_file), ball, resolution=16, probes=2,
                             log=messages.append)
    assert ball.calls == calls  # read from the cache, nothing probed
    np.testing.assert_array_equal(again.grid, first.grid)
    np.testing.assert_allclose(again.center, first.center, atol=0, rtol=0)
    model_file.write_bytes(b"version 2")  # another model under the same name
    cached_occupancy(StubModel(model_file), ball, resolution=16, probes=2, log=messages.append)
    assert ball.calls > calls
    assert sum("baking" in m for m in messages) == 2


def test_an_int8_session_does_not_reuse_the_fp32_bake(tmp_path):
    """A quantised network sees slightly different density: its grid is keyed apart."""
    model_file = tmp_path / "model.onnx"
    model_file.write_bytes(b"model")
    ball = Ball()
    cached_occupancy(StubModel(model_file), ball, resolution=8, probes=1, log=lambda m: None)
    calls = ball.calls
    quantized = StubModel(model_file)
    quantized.precision = "int8"
    cached_occupancy(quantized, ball, resolution=8, probes=1, log=lambda m: None)
    assert ball.calls > calls
    assert cache_path(model_file).is_file() and cache_path(model_file, "int8").is_file()
    calls = ball.calls  # both stay cached: switching back and forth bakes nothing
    for model in (StubModel(model_file), quantized):
        cached_occupancy(model, ball, resolution=8, probes=1, log=lambda m: None)
    assert ball.calls == calls


@pytest.mark.parametrize("garbage", [b"", b"not an npz"])
def test_a_broken_cache_is_rebaked(tmp_path, garbage):
    model_file = tmp_path / "model.onnx"
    model_file.write_bytes(b"model")
    cache_path(model_file).write_bytes(garbage)
    ball = Ball()
    grid = cached_occupancy(StubModel(model_file), ball, resolution=8, probes=1, log=lambda m: None)
    assert ball.calls > 0 and grid.grid.shape == (16, 16, 16)


def test_a_model_without_a_grid_is_baked_coarse_then_refined_at_twice_the_resolution(tmp_path):
    model_file = tmp_path / "model.onnx"
    model_file.write_bytes(b"model")
    coarse = bake_occupancy(Ball(), METADATA, resolution=16, probes=4)
    grid = cached_occupancy(StubModel(model_file), Ball(), resolution=16, probes=4,
                            log=lambda m: None)
    assert grid.grid.shape == (32, 32, 32)
    within = coarse.grid.repeat(2, 0).repeat(2, 1).repeat(2, 2)
    assert not (grid.grid & ~within).any()  # only inside the coarse (dilated) grid's cells
    idx = np.stack(np.meshgrid(*[np.arange(32)] * 3, indexing="ij"), -1)
    centres = ((idx + 0.5) / 32 * 2 - 1) * 0.6 + CENTER
    half_diagonal = 1.2 / 32 * np.sqrt(3) / 2
    assert grid.grid[np.linalg.norm(centres - CENTER, axis=-1) < BALL - half_diagonal].all()
    # hugging the ball: well under the coarse grid's volume (its dilation, its cubes)
    assert grid.grid.sum() < 0.5 * within.sum(), (grid.grid.sum(), within.sum())


def _coarse_grid_with_a_cleared_half():
    """An own grid (8³ over a box with its own half side per axis): the ball's cells,
    dilated, with the upper half of z cleared (refining must not bring any of that back)."""
    from export.format.occupancy import OccupancyGrid

    grid = bake_occupancy(Ball(), METADATA, resolution=8, probes=4).grid.copy()
    grid[:, :, 4:] = False
    return OccupancyGrid(grid, CENTER, np.array([0.6, 0.5, 0.45], np.float32))


def test_refined_grid_stays_inside_the_own_grid_and_keeps_the_ball():
    own = _coarse_grid_with_a_cleared_half()
    fine = refine_occupancy(Ball(), own, METADATA, probes=4)
    assert fine.grid.shape == (16, 16, 16)
    np.testing.assert_array_equal(fine.center, own.center)
    np.testing.assert_array_equal(fine.radius, own.radius)
    points = (CENTER + np.random.default_rng(0).uniform(-0.7, 0.7, (200000, 3))).astype(np.float32)
    assert not (fine.occupied(points) & ~own.occupied(points)).any()  # nested, also at faces
    in_ball = np.linalg.norm(points - CENTER, axis=-1) < BALL - 0.12  # a fine cell diagonal in
    kept = in_ball & own.occupied(points)
    assert kept.sum() > 500 and fine.occupied(points[kept]).all()
    assert fine.fraction < 0.7 * own.fraction  # most of the dilated shell is dropped


def test_refined_and_plain_bakes_are_cached_apart(tmp_path):
    model_file = tmp_path / "model.onnx"
    model_file.write_bytes(b"model")
    ball, messages = Ball(), []
    own = _coarse_grid_with_a_cleared_half()
    # the same resolution, probes and threshold: only what was baked tells them apart
    plain = cached_occupancy(StubModel(model_file), ball, resolution=16, probes=2,
                             sigma_delta=0.01, log=messages.append)
    calls = ball.calls
    fine = cached_occupancy(StubModel(model_file), ball, probes=2, log=messages.append,
                            refine=own)
    assert ball.calls > calls and plain.fraction > fine.fraction
    assert fine.grid.shape == (16, 16, 16) and "refined to 16³" in messages[-2]
    calls = ball.calls
    again = cached_occupancy(StubModel(model_file), ball, probes=2, log=messages.append,
                             refine=own)
    assert ball.calls == calls  # from the cache
    np.testing.assert_array_equal(again.grid, fine.grid)

"""viewer.pipeline: the shared render path (numpy rays -> infer per block -> GLSL compositing)
against torch `one_forward_pass` on an analytic field, plus its stages and helpers.

No ONNX here: `infer` is a plain function, which is the point of the design (a numpy field and
its torch twin stand in for the network; tests/viewer/test_headless.py runs a real export)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from train.procedural import orbit_pose, procedural_intrinsics, procedural_poses
from train.rendering import one_forward_pass
from viewer.camera import OrbitCamera
from export.format.conventions import scale_intrinsics, view_intrinsics
from export.format.runtime import open_model
from export.format.occupancy import OccupancyGrid
from viewer.pipeline import (MIN_MOVING_SAMPLES, WINDOW_EARLY_STOP, DenseInfer, Frame,
                             RenderSettings, ScenePipeline, StageTimes, depth_image,
                             moving_samples_for, onnx_infer, orbit_camera, render_frame,
                             session_threads, to_uint8, up_vector)
from viewer.rays import get_rays, sample_points
from viewer.skipping import SkippingInfer

ATOL = 1e-5  # the field is smooth (no encoding), so numpy and torch agree to float32 rounding

CENTRE = np.array([0.15, -0.1, 0.05], np.float32)
RADIUS, DENSITY = 0.35, 30.0
COLOUR_WEIGHTS = np.array([[1.5, -0.5, 0.3], [0.2, 1.1, -0.9], [-0.7, 0.4, 1.3]], np.float32)


def numpy_field(points, directions):
    """A soft ball: σ = DENSITY·(RADIUS − |p − c|) (negative outside: the ReLU in compositing
    clears it), colour = sigmoid(p·A + 0.3·unit(d)). points, directions [n, 3] -> [n, 3], [n]."""
    unit = directions / np.linalg.norm(directions, axis=-1, keepdims=True)
    rgb = 1.0 / (1.0 + np.exp(-(points @ COLOUR_WEIGHTS + 0.3 * unit)))
    sigma = DENSITY * (RADIUS - np.linalg.norm(points - CENTRE, axis=-1))
    return rgb.astype(np.float32), sigma.astype(np.float32)


class TorchField(torch.nn.Module):
    """The same field in the shape one_forward_pass calls (frequencies 0: the "encoded"
    inputs are the points and the unit directions)."""

    class config:  # read by one_forward_pass
        pos_frequencies = 0
        dir_frequencies = 0

    def forward(self, points, unit_dirs):
        weights = torch.from_numpy(COLOUR_WEIGHTS)
        rgb = torch.sigmoid(points @ weights + 0.3 * unit_dirs)
        sigma = DENSITY * (RADIUS - torch.linalg.vector_norm(points - torch.from_numpy(CENTRE),
                                                             dim=-1))
        return rgb, sigma


def metadata(H=20, W=16, n_samples=48):
    poses = procedural_poses(4)
    K = procedural_intrinsics(100)
    return {"near": 0.667, "far": 2.0, "n_samples": n_samples, "height": H, "width": W,
            "intrinsics": scale_intrinsics(K, (100, 100), (H, W)).tolist(),
            "poses": poses.tolist(), "scene_center": [0.0, 0.0, 0.0], "background": [0, 0, 0]}


def reference(meta, pose, H, W, K):
    with torch.no_grad():
        result = one_forward_pass(H, W, torch.as_tensor(K, dtype=torch.float32),
                                  torch.as_tensor(pose, dtype=torch.float32), meta["near"],
                                  meta["far"], meta["n_samples"], TorchField(), chunksize=4096)
    return result.rgb.numpy(), result.depth.numpy(), result.opacity.numpy()


def assert_frame_matches(frame: Frame, ref) -> None:
    for name, got, want in (("rgb", frame.rgb, ref[0]), ("depth", frame.depth, ref[1]),
                            ("opacity", frame.opacity, ref[2])):
        assert got.shape == want.shape and got.dtype == np.float32, name
        np.testing.assert_allclose(got, want, atol=ATOL, rtol=0, err_msg=name)


def test_render_frame_matches_one_forward_pass(compositor):
    meta = metadata()  # non-square (20×16) on purpose: H and W must not swap anywhere
    pipeline = ScenePipeline(meta, numpy_field, block_samples=4096)  # several blocks per frame
    pose = np.asarray(meta["poses"][1])
    frame = render_frame(pipeline, compositor, pose, 20, 16)
    ref = reference(meta, pose, 20, 16, np.asarray(meta["intrinsics"]))
    assert_frame_matches(frame, ref)
    # the test means something only if the ball is partly hit: opacity neither all 0 nor all 1
    assert frame.opacity.min() < 0.05 and frame.opacity.max() > 0.95
    assert ((frame.opacity > 0.05) & (frame.opacity < 0.95)).any()


def test_render_at_another_size_uses_scaled_intrinsics(compositor):
    meta = metadata(H=20, W=16)
    pipeline = ScenePipeline(meta, numpy_field)
    pose = np.asarray(meta["poses"][2])
    K = scale_intrinsics(meta["intrinsics"], (20, 16), (30, 24))
    np.testing.assert_array_equal(pipeline.intrinsics(30, 24), K)
    assert_frame_matches(render_frame(pipeline, compositor, pose, 30, 24),
                         reference(meta, pose, 30, 24, K))


def test_blocks_cover_the_frame_in_order_with_timings():
    meta = metadata(H=5, W=6, n_samples=4)
    pipeline = ScenePipeline(meta, numpy_field)
    blocks = list(pipeline.blocks(np.asarray(meta["poses"][0]), 5, 6, rays_per_block=7))
    assert [b.first_pixel for b in blocks] == [0, 7, 14, 21, 28]
    assert [b.n_rays for b in blocks] == [7, 7, 7, 7, 2]
    assert all(b.rgb.shape == (b.n_rays, 4, 3) and b.sigma.shape == (b.n_rays, 4) for b in blocks)
    np.testing.assert_array_equal(blocks[0].depths, pipeline.depths)
    assert all(b.times.rays > 0 and b.times.inference > 0 for b in blocks)
    assert all(b.times.upload == 0 and b.times.compositing == 0 for b in blocks)  # CPU half only


def test_every_stage_is_timed_and_block_size_does_not_change_the_result(compositor):
    meta = metadata()
    pose = np.asarray(meta["poses"][0])
    small, whole = (render_frame(ScenePipeline(meta, numpy_field, block_samples=block),
                                 compositor, pose, 20, 16) for block in (1000, 10**7))
    for got, want in ((small.rgb, whole.rgb), (small.depth, whole.depth),
                      (small.opacity, whole.opacity)):
        np.testing.assert_array_equal(got, want)
    times = small.times.milliseconds()
    assert all(times[stage] > 0 for stage in ("rays", "inference", "upload", "compositing"))
    assert times["total"] == pytest.approx(sum(times[s] for s in
                                               ("rays", "inference", "upload", "compositing")))
    assert small.samples_per_pixel == 48


def test_infer_is_replaceable_so_empty_samples_can_be_skipped(compositor):
    # what an occupancy grid will do: evaluate only samples that can be occupied, σ = 0 for the
    # rest. The compositor is untouched and the frame is the same as evaluating everything.
    evaluated = []

    def skipping_infer(points, directions):
        occupied = np.linalg.norm(points - CENTRE, axis=-1) < RADIUS + 0.05
        rgb = np.zeros((len(points), 3), np.float32)
        sigma = np.zeros(len(points), np.float32)
        rgb[occupied], sigma[occupied] = numpy_field(points[occupied], directions[occupied])
        evaluated.append(int(occupied.sum()))
        return rgb, sigma

    meta = metadata()
    pose = np.asarray(meta["poses"][3])
    skipped = render_frame(ScenePipeline(meta, skipping_infer), compositor, pose, 20, 16)
    full = render_frame(ScenePipeline(meta, numpy_field), compositor, pose, 20, 16)
    assert 0 < sum(evaluated) < 0.5 * 20 * 16 * 48  # most samples were skipped
    np.testing.assert_allclose(skipped.rgb, full.rgb, atol=ATOL, rtol=0)
    np.testing.assert_allclose(skipped.opacity, full.opacity, atol=ATOL, rtol=0)


def test_view_intrinsics_same_aspect_is_scale_intrinsics():
    K = procedural_intrinsics(100)
    np.testing.assert_array_equal(view_intrinsics(K, (100, 100), (64, 64)),
                                  scale_intrinsics(K, (100, 100), (64, 64)))
    K = np.array([[80.0, 0.0, 40.0], [0.0, 60.0, 30.0], [0.0, 0.0, 1.0]])  # 60×80, fx ≠ fy
    np.testing.assert_array_equal(view_intrinsics(K, (60, 80), (30, 40)),
                                  scale_intrinsics(K, (60, 80), (30, 40)))


def test_view_intrinsics_other_aspect_keeps_square_pixels_and_the_vertical_view():
    K = procedural_intrinsics(100)  # fx = fy = 138.9, cx = cy = 49.5 (the image's centre)
    wide = view_intrinsics(K, (100, 100), (50, 100))  # twice as wide as tall
    # scaled by the height (0.5): fx = fy = 69.4; the principal point stays in the centre,
    # cx = 49.5 of 100 columns, cy = 24.5 of 50 rows (pixel centres at integers)
    np.testing.assert_allclose(wide, [[69.444445, 0, 49.5], [0, 69.444445, 24.5], [0, 0, 1]],
                               rtol=1e-7, atol=0)


def test_up_vector_and_orbit_camera_start_at_the_first_training_pose():
    poses = procedural_poses(6)  # world +z up
    np.testing.assert_array_equal(up_vector(poses), [0.0, 0.0, 1.0])
    rotation = np.eye(4)  # the same rig in a world whose up is −y (OpenCV-style world axes)
    rotation[:3, :3] = [[1, 0, 0], [0, 0, -1], [0, 1, 0]]  # +z -> −y
    np.testing.assert_array_equal(up_vector(rotation @ poses), [0.0, -1.0, 0.0])
    meta = {"poses": [orbit_pose(40.0, 25.0, 1.3).tolist()], "scene_center": [0, 0, 0]}
    camera = orbit_camera(meta)
    assert isinstance(camera, OrbitCamera)
    np.testing.assert_allclose(camera.pose(), meta["poses"][0], atol=1e-9)
    camera.rotate(30, 10)
    camera.reset()
    np.testing.assert_allclose(camera.pose(), meta["poses"][0], atol=1e-9)


def test_frame_over_background_and_image_helpers():
    # one pixel, opacity 0.25, colour (0.2, 0, 0) over white: 0.2 + 0.75 = 0.95 red, 0.75 g/b
    frame = Frame(np.array([[[0.2, 0.0, 0.0]]], np.float32), np.array([[1.5]], np.float32),
                  np.array([[0.25]], np.float32), StageTimes(), 1)
    np.testing.assert_allclose(frame.over((1.0, 1.0, 1.0)), [[[0.95, 0.75, 0.75]]], rtol=1e-6)
    # depth 1.5 between near 1 and far 3 -> 0.25 grey; clipped outside
    np.testing.assert_allclose(depth_image(np.array([[1.5, 0.0, 9.0]]), 1.0, 3.0),
                               [[[0.25] * 3, [0.0] * 3, [1.0] * 3]])
    np.testing.assert_array_equal(to_uint8(np.array([0.0, 0.5, 1.0, 2.0, -1.0])),
                                  [0, 128, 255, 255, 0])


def test_pipeline_rejects_impossible_settings():
    with pytest.raises(ValueError, match="n_samples"):
        ScenePipeline(metadata(), numpy_field, n_samples=0)
    with pytest.raises(ValueError, match="block_samples"):
        ScenePipeline(metadata(), numpy_field, block_samples=0)


def test_dense_infer_evaluates_every_sample_and_times_both_stages():
    meta = metadata(H=4, W=5, n_samples=6)
    pipeline = ScenePipeline(meta, numpy_field)
    assert isinstance(pipeline.infer, DenseInfer)
    origins, directions = (a.reshape(-1, 3) for a in get_rays(4, 5, np.asarray(
        meta["intrinsics"]), np.asarray(meta["poses"][0])))
    times = StageTimes()
    rgb, sigma = pipeline.infer.infer_rays(origins, directions, times)
    points = sample_points(origins, directions, pipeline.depths)  # [20, 6, 3]
    want_rgb, want_sigma = numpy_field(points.reshape(-1, 3),
                                       np.repeat(directions, 6, axis=0))
    np.testing.assert_array_equal(rgb, want_rgb)  # the same float32 arithmetic: bit for bit
    np.testing.assert_array_equal(sigma, want_sigma)
    assert times.rays > 0 and times.inference > 0  # building samples vs the network
    assert times.upload == times.compositing == 0


def test_render_settings_defaults_are_exact_and_the_window_approximates():
    exact = RenderSettings()
    assert (exact.early_stop, exact.bake, exact.samples, exact.bake_threshold) == (
        None, False, None, None)
    window = RenderSettings.for_window()
    assert (window.early_stop, window.bake) == (WINDOW_EARLY_STOP, True)
    given = RenderSettings.for_window(early_stop=None, bake=False, chunk=7)  # given ones win
    assert (given.early_stop, given.bake, given.chunk) == (None, False, 7)
    assert window.chunk == exact.chunk and window.block_samples == exact.block_samples


def test_for_model_builds_the_ray_infer_from_the_settings(analytic_models, compositor):
    model = open_model(analytic_models["scene"])  # the ball: no occupancy grid of its own
    sized = ScenePipeline.for_model(model, RenderSettings(samples=16, block_samples=640))
    assert isinstance(sized.infer, DenseInfer)
    assert (sized.n_samples, sized.rays_per_block()) == (16, 40)
    # the ball is thin (optical depth < 2): stopping at T < 0.5 saves samples on 64 per ray
    exact = ScenePipeline.for_model(model, RenderSettings(samples=64))
    early = ScenePipeline.for_model(model, RenderSettings(samples=64, early_stop=0.5))
    assert isinstance(early.infer, SkippingInfer)
    assert early.infer.occupancy is None and early.infer.early_stop == 0.5
    pose = np.asarray(model.metadata["poses"][0])
    want, got = (render_frame(p, compositor, pose, 16, 16) for p in (exact, early))
    assert early.infer.evaluated < 16 * 16 * 64  # some rays stopped early
    # what an early stop leaves out is at most T < early_stop of a ray's colour and opacity
    np.testing.assert_allclose(got.rgb, want.rgb, atol=0.5, rtol=0)
    np.testing.assert_allclose(got.opacity, want.opacity, atol=0.5, rtol=0)


def test_moving_frames_take_a_quarter_of_the_samples_unless_given():
    assert moving_samples_for(128) == 32 and moving_samples_for(256) == 64
    assert moving_samples_for(48) == MIN_MOVING_SAMPLES == 16  # a floor ...
    assert moving_samples_for(8) == 8  # ... never above the still frame's own
    assert moving_samples_for(128, given=100) == 100
    assert RenderSettings.for_window().moving_samples is None


def test_a_pipeline_at_other_samples_shares_its_network_and_grid(analytic_models, compositor):
    model = open_model(analytic_models["scene"])
    full = ScenePipeline.for_model(model, RenderSettings.for_window(samples=64))
    half = full.with_samples(32)
    assert full.with_samples(64) is full
    assert (half.n_samples, half.depths.shape) == (32, (32,))
    assert half.network is full.network and half.occupancy is full.occupancy
    assert type(half.infer) is type(full.infer) and half.early_stop == full.early_stop
    pose = np.asarray(model.metadata["poses"][0])
    want = render_frame(ScenePipeline.for_model(model, RenderSettings.for_window(samples=32)),
                        compositor, pose, 12, 12)
    got = render_frame(half, compositor, pose, 12, 12)
    assert got.samples_per_pixel == 32
    np.testing.assert_allclose(got.rgb, want.rgb, atol=1e-6, rtol=0)


def test_skipping_blocks_are_packed_and_composite_to_the_dense_frame(compositor):
    # a grid whose box holds the whole ball, every cell occupied: the same samples with σ > 0
    # as the dense path; packed blocks carry only the samples inside the box, and the frame
    # is the dense one bit for bit
    meta = metadata()
    grid = OccupancyGrid(np.ones((4, 4, 4), bool), CENTRE, RADIUS + 0.1)
    packed = ScenePipeline(meta, numpy_field, occupancy=grid, block_samples=3000)
    dense = ScenePipeline(meta, numpy_field, block_samples=3000)
    pose = np.asarray(meta["poses"][1])
    blocks = list(packed.blocks(pose, 20, 16))
    assert all(b.packed and b.rgb.shape == (b.n_evaluated, 3) for b in blocks)
    assert sum(b.n_rays for b in blocks) == 20 * 16
    want, got = (render_frame(p, compositor, pose, 20, 16) for p in (dense, packed))
    for name in ("rgb", "depth", "opacity"):
        np.testing.assert_array_equal(getattr(got, name), getattr(want, name), err_msg=name)
    assert want.evaluated_per_pixel == 48
    assert 0 < got.evaluated_per_pixel < 0.8 * 48  # only the box's stretch of each ray


def test_onnx_infer_side_by_side_calls_give_the_single_call_result(analytic_models):
    one_thread = open_model(analytic_models["scene"], threads=1)
    assert session_threads(one_thread) == 1
    rng = np.random.default_rng(4)
    points = rng.uniform(-1, 1, (1001, 3)).astype(np.float32)
    directions = rng.normal(size=(1001, 3)).astype(np.float32)
    want = onnx_infer(one_thread, chunk=300, workers=1)(points, directions)
    for workers, chunk in ((2, 300), (3, 10**6), (2, 1)):  # more parts than chunks, and fewer
        got = onnx_infer(one_thread, chunk=chunk, workers=workers)(points, directions)
        for g, w in zip(got, want):
            np.testing.assert_array_equal(g, w)
    empty = onnx_infer(one_thread, workers=2)(points[:0], directions[:0])
    assert empty[0].shape == (0, 3) and empty[1].shape == (0,)
    with pytest.raises(ValueError, match="workers"):
        onnx_infer(one_thread, workers=0)

"""train/procedural.py: the built-in scene and the orbit camera other modules reuse."""

from __future__ import annotations

import math

import numpy as np
import pytest

from train.procedural import (LIGHT_DIRECTION, PRIMITIVES, SCENE_RADIUS,
                              make_procedural_scene, orbit_pose, procedural_intrinsics,
                              procedural_scene_with_truth,
                              procedural_occupancy, render_procedural, trace_rays)


@pytest.fixture(scope="module")
def scene_and_truth():
    """The default scene, as training sees it: 100 views at 100x100 (~1-3 s)."""
    return procedural_scene_with_truth()


@pytest.fixture(scope="module")
def scene(scene_and_truth):
    return scene_and_truth[0]


@pytest.fixture(scope="module")
def truth(scene_and_truth):
    return scene_and_truth[1]


# ---------------------------------------------------------------------------------------------
# orbit_pose


def test_orbit_pose_hand_worked_case():
    # azimuth 0, elevation 0, radius 2: camera on +x looking back along −x; right = +y, down = −z
    pose = orbit_pose(0.0, 0.0, 2.0)
    expected = np.array([[0, 0, -1, 2], [1, 0, 0, 0], [0, -1, 0, 0], [0, 0, 0, 1]], float)
    np.testing.assert_allclose(pose, expected, atol=1e-12)


@pytest.mark.parametrize("azimuth, elevation", [(0, 30), (123, 10), (-70, 80), (200, -45),
                                                (45, 90)])
def test_orbit_pose_is_a_rotation_looking_at_the_target(azimuth, elevation):
    target = np.array([0.3, -0.2, 0.1])
    pose = orbit_pose(azimuth, elevation, 1.5, target)
    R, centre = pose[:3, :3], pose[:3, 3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose(pose[3], [0, 0, 0, 1], atol=0)
    assert np.linalg.norm(centre - target) == pytest.approx(1.5, abs=1e-12)
    to_target = (target - centre) / np.linalg.norm(target - centre)
    np.testing.assert_allclose(R[:, 2], to_target, atol=1e-12)  # z (forward) points at it
    assert abs(R[2, 0]) < 1e-12  # x (right) is horizontal: world up is +z
    if abs(elevation) < 90:
        assert R[2, 1] < 0  # y (down) points down: the image is upright
    assert centre[2] - target[2] == pytest.approx(1.5 * math.sin(math.radians(elevation)),
                                                  abs=1e-12)


def test_orbit_pose_rejects_a_bad_radius():
    with pytest.raises(ValueError, match="radius"):
        orbit_pose(0, 30, 0.0)


# ---------------------------------------------------------------------------------------------
# the scene


def test_scene_is_deterministic():
    a = make_procedural_scene(size=12, views=6, seed=3)
    b = make_procedural_scene(size=12, views=6, seed=3)
    np.testing.assert_array_equal(a.images, b.images)
    np.testing.assert_array_equal(a.poses, b.poses)
    other = make_procedural_scene(size=12, views=6, seed=4)
    assert not np.array_equal(other.poses, a.poses)  # the seed turns the camera spiral


def test_shapes_and_intrinsics(scene):
    assert scene.images.shape == (100, 100, 100, 3) and scene.images.dtype == np.float32
    assert scene.poses.shape == (100, 4, 4) and scene.poses.dtype == np.float32
    assert (scene.near, scene.far, scene.name) == (0.667, 2.0, "procedural")
    # the course camera as loaded: fx = fy = 138.889 at 100 px, cx = cy = size/2 − ½ (the
    # image's centre with pixel centres at integers)
    np.testing.assert_allclose(scene.intrinsics,
                               [[138.889, 0, 49.5], [0, 138.889, 49.5], [0, 0, 1]],
                               atol=1e-3, rtol=0)
    np.testing.assert_allclose(procedural_intrinsics(64),
                               [[138.889 * 0.64, 0, 31.5], [0, 138.889 * 0.64, 31.5], [0, 0, 1]],
                               atol=1e-3, rtol=0)
    assert scene.images.min() >= 0.0 and scene.images.max() <= 1.0


def test_cameras_orbit_the_origin_on_the_upper_hemisphere(scene):
    centres = scene.poses[:, :3, 3].astype(np.float64)
    np.testing.assert_allclose(np.linalg.norm(centres, axis=1), 1.344, atol=1e-5, rtol=0)
    # the ray through (cx, cy) is the camera z axis: it passes within 1e-5 of the origin
    axes = scene.poses[:, :3, 2].astype(np.float64)
    closest = centres - np.einsum("ni,ni->n", centres, axes)[:, None] * axes
    np.testing.assert_allclose(np.linalg.norm(closest, axis=1), 0.0, atol=1e-5)
    assert (np.einsum("ni,ni->n", -centres, axes) > 0).all()  # looking at it, not away
    elevations = np.degrees(np.arcsin(centres[:, 2] / np.linalg.norm(centres, axis=1)))
    low, high = 10.0, 80.0  # ELEVATION_RANGE_DEG, stated here so that a change shows
    assert elevations.min() >= low - 1e-3 and elevations.max() <= high + 1e-3
    assert elevations.max() - elevations.min() > 0.8 * (high - low)  # the band is covered
    R = scene.poses[:, :3, :3].astype(np.float64)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-5)


def test_object_is_visible_but_does_not_fill_the_image(scene, truth):
    mean_opacity = float(truth.opacity.mean())
    assert 0.05 <= mean_opacity <= 0.60, mean_opacity
    assert (truth.opacity.mean(axis=(1, 2)) > 0.05).all()  # every view sees it
    # background black: uncovered pixels are exactly 0 and so are the corners
    np.testing.assert_array_equal(scene.images[truth.opacity == 0], 0.0)
    np.testing.assert_array_equal(scene.images[:, [0, 0, -1, -1], [0, -1, 0, -1]], 0.0)
    # 2x2 supersampling leaves partly covered (anti-aliased) edge pixels
    assert ((truth.opacity > 0) & (truth.opacity < 1)).mean() > 0.005
    np.testing.assert_array_equal(truth.rgb, scene.images)


def test_rendering_the_stored_poses_reproduces_the_images(scene):
    # the images were traced from the float32 poses the Scene stores, not from float64 ones
    again = render_procedural(scene.poses[:10], scene.intrinsics, scene.H, scene.W)
    np.testing.assert_array_equal(again.rgb, scene.images[:10])


def test_depth_lies_between_near_and_far(scene, truth):
    covered = truth.opacity > 0
    assert truth.depth[covered].min() >= scene.near and truth.depth[covered].max() <= scene.far
    np.testing.assert_array_equal(truth.depth[~covered], 0.0)


def test_surfaces_agree_with_occupancy_and_stay_inside_the_bound(scene):
    # one ray through every 4th pixel centre of 10 views
    K = scene.intrinsics.astype(np.float64)
    v, u = np.meshgrid(np.arange(0, 100, 4.0), np.arange(0, 100, 4.0), indexing="ij")
    camera = np.stack(((u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)), -1)
    poses = scene.poses[::10].astype(np.float64)
    directions = np.einsum("nij,hwj->nhwi", poses[:, :3, :3], camera).reshape(-1, 3)
    origins = np.repeat(poses[:, :3, 3], camera.shape[0] * camera.shape[1], axis=0)
    rgb, hit, t = trace_rays(origins, directions)
    assert hit.mean() > 0.1
    points = origins[hit] + t[hit, None] * directions[hit]
    assert np.linalg.norm(points, axis=1).max() <= SCENE_RADIUS
    unit = directions[hit] / np.linalg.norm(directions[hit], axis=1, keepdims=True)
    # just behind the first hit is solid; just in front of it is empty
    assert procedural_occupancy(points + 1e-6 * unit).all()
    assert not procedural_occupancy(points - 1e-6 * unit).any()
    assert (rgb[~hit] == 0).all() and (rgb[hit].max(axis=1) > 0).all()


def test_colours_depend_on_the_view_direction():
    # The point of the blue ball that faces the light: seen along the light it shows the full
    # white Blinn-Phong highlight (n·h = 1); seen 60° away from its normal (n·h = cos 30°,
    # (cos 30°)^40 ≈ 0.003) it is gone and the red channel drops to the albedo's 0.15.
    ball = PRIMITIVES[4]
    normal = LIGHT_DIRECTION
    point = ball.centre + ball.radius * normal
    sideways = np.cross(normal, [0.0, 0.0, 1.0])
    sideways /= np.linalg.norm(sideways)
    views = np.stack((normal, 0.5 * normal + math.sqrt(0.75) * sideways))  # 0° and 60°
    origins = point + 1.0 * views
    rgb, hit, t = trace_rays(origins, point - origins)
    assert hit.all()
    np.testing.assert_allclose(t, 1.0, atol=1e-9)  # both rays reach that very point unoccluded
    assert rgb[0, 0] - rgb[1, 0] > 0.3, rgb  # white highlight on one, not the other


def test_white_background_fills_the_uncovered_pixels():
    black = make_procedural_scene(size=12, views=3)
    white = make_procedural_scene(size=12, views=3, background=(1.0, 1.0, 1.0))
    truth = render_procedural(black.poses, black.intrinsics, 12, 12)
    expected = black.images + (1.0 - truth.opacity[..., None])
    np.testing.assert_allclose(white.images, np.clip(expected, 0, 1), atol=1e-6)
    assert white.background == (1.0, 1.0, 1.0)

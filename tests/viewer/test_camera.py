"""viewer.camera.OrbitCamera: pure pose maths, no GL."""

from __future__ import annotations

import numpy as np
import pytest

from viewer.camera import MAX_ELEVATION, OrbitCamera, look_at


def assert_rotation(c2w: np.ndarray) -> None:
    R = c2w[:3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-9, rtol=0)
    assert abs(np.linalg.det(R) - 1.0) < 1e-9
    np.testing.assert_array_equal(c2w[3], [0, 0, 0, 1])


def distance_to_forward_axis(c2w: np.ndarray, point) -> float:
    """Distance from `point` to the ray centre + s·forward, s ≥ 0 (inf if behind the camera)."""
    offset = np.asarray(point) - c2w[:3, 3]
    along = offset @ c2w[:3, 2]
    return float(np.linalg.norm(offset - along * c2w[:3, 2])) if along > 0 else np.inf


CAMERAS = [
    dict(target=(0, 0, 0), radius=4.0, azimuth=0.0, elevation=30.0),
    dict(target=(0.3, -1.0, 2.0), radius=2.5, azimuth=-135.0, elevation=-60.0),
    dict(target=(1, 2, 3), radius=10.0, azimuth=77.0, elevation=89.0, up=(0, -1, 0)),
    dict(target=(0, 0, 0), radius=1.0, azimuth=10.0, elevation=5.0, up=(1, 0, 0.2)),
]


@pytest.mark.parametrize("options", CAMERAS)
def test_pose_is_rotation_looking_at_target(options):
    camera = OrbitCamera(**options)
    for _ in range(3):
        c2w = camera.pose()
        assert c2w.shape == (4, 4) and c2w.dtype == np.float64
        assert_rotation(c2w)
        assert distance_to_forward_axis(c2w, camera.look_at_point) < 1e-9
        assert np.linalg.norm(c2w[:3, 3] - camera.look_at_point) == pytest.approx(camera.radius)
        camera.rotate(37.0, -11.0)
        camera.pan(5.0, 3.0)


def test_pose_axes_hand_worked():
    # azimuth 0, elevation 0, up +z: camera on +x at distance 2 looking along −x;
    # right = forward × up = (−1,0,0) × (0,0,1) = (0,1,0); down = forward × right = (0,0,−1)
    c2w = OrbitCamera(target=(0, 0, 0), radius=2.0, azimuth=0.0, elevation=0.0).pose()
    np.testing.assert_allclose(c2w[:3, 3], [2, 0, 0], atol=1e-12, rtol=0)
    np.testing.assert_allclose(c2w[:3, :3], [[0, 0, -1], [1, 0, 0], [0, -1, 0]], atol=1e-12, rtol=0)


@pytest.mark.parametrize("eye, target, up", [
    ((3.0, -2.0, 1.5), (0.1, 0.2, -0.3), (0, 0, 1)),
    ((-1.0, 4.0, -2.0), (0.0, 0.0, 0.0), (0, 0, 1)),
    ((0.5, 0.5, 3.0), (1.0, -1.0, 0.5), (0, -1, 0)),
])
def test_from_pose_reproduces_look_at(eye, target, up):
    expected = look_at(eye, target, up)
    camera = OrbitCamera.from_pose(expected, target, up=up)
    np.testing.assert_allclose(camera.pose(), expected, atol=1e-6, rtol=0)
    camera.rotate(100, 40)
    camera.pan(-20, 7)
    camera.zoom(3)
    camera.reset()  # back to the training pose
    np.testing.assert_allclose(camera.pose(), expected, atol=1e-6, rtol=0)


def test_from_pose_accepts_3x4():
    expected = look_at((2.0, 1.0, 1.0), (0, 0, 0))
    camera = OrbitCamera.from_pose(expected[:3], (0, 0, 0))
    np.testing.assert_allclose(camera.pose(), expected, atol=1e-6, rtol=0)


def test_rotate_signs():
    camera = OrbitCamera(azimuth=10.0, elevation=20.0, rotate_speed=0.5)
    right_before = camera.pose()[:3, 0]
    eye_before = camera.eye()
    camera.rotate(4.0, 0.0)  # mouse right: azimuth down by 4 · 0.5
    assert camera.azimuth == pytest.approx(8.0) and camera.elevation == pytest.approx(20.0)
    assert np.dot(camera.eye() - eye_before, right_before) < 0  # camera moved to its left
    camera.rotate(0.0, 6.0)  # mouse down: elevation up by 3
    assert camera.elevation == pytest.approx(23.0) and camera.azimuth == pytest.approx(8.0)


def test_rotate_clamps_elevation_and_wraps_azimuth():
    camera = OrbitCamera(azimuth=170.0, elevation=0.0, rotate_speed=1.0)
    camera.rotate(0.0, 1000.0)
    assert camera.elevation == MAX_ELEVATION
    assert_rotation(camera.pose())
    camera.rotate(0.0, -5000.0)
    assert camera.elevation == -MAX_ELEVATION
    camera.rotate(-20.0, 0.0)  # 170 + 20 = 190 -> −170
    assert camera.azimuth == pytest.approx(-170.0)
    assert np.all(np.isfinite(camera.pose()))


def test_initial_values_are_clamped():
    camera = OrbitCamera(radius=100.0, elevation=95.0, max_radius=10.0)
    assert camera.radius == 10.0 and camera.elevation == MAX_ELEVATION
    # a training pose straight above the target (elevation 90°) still gives a valid pose
    above = np.eye(4)
    above[:3, :3] = np.diag([1.0, -1.0, -1.0])
    above[:3, 3] = (0, 0, 3)
    camera = OrbitCamera.from_pose(above, (0, 0, 0))
    assert camera.elevation == MAX_ELEVATION
    assert_rotation(camera.pose())
    assert distance_to_forward_axis(camera.pose(), (0, 0, 0)) < 1e-9


def test_zoom_multiplicative_and_clamped():
    camera = OrbitCamera(radius=4.0, zoom_factor=2.0, min_radius=0.5, max_radius=16.0)
    camera.zoom(1)  # scroll up zooms in
    assert camera.radius == pytest.approx(2.0)
    camera.zoom(-2)
    assert camera.radius == pytest.approx(8.0)
    camera.zoom(100)
    assert camera.radius == 0.5
    camera.zoom(-100)
    assert camera.radius == 16.0


def test_pan_moves_target_in_image_plane():
    camera = OrbitCamera(target=(1.0, 2.0, 3.0), radius=4.0, pan_speed=0.01)
    before = camera.pose()
    camera.pan(10.0, -5.0)
    # mouse right moves the look-at point left (−right); mouse up (dy < 0) moves it down (+down)
    expected_shift = -0.01 * 4.0 * (10.0 * before[:3, 0] - 5.0 * before[:3, 1])
    np.testing.assert_allclose(camera.look_at_point, np.array([1.0, 2.0, 3.0]) + expected_shift,
                               atol=1e-12, rtol=0)
    after = camera.pose()
    np.testing.assert_allclose(after[:3, :3], before[:3, :3], atol=1e-12, rtol=0)  # pure shift
    np.testing.assert_allclose(after[:3, 3] - before[:3, 3], expected_shift, atol=1e-12, rtol=0)
    np.testing.assert_array_equal(camera.target, [1.0, 2.0, 3.0])  # scene centre itself kept


def test_reset_restores_everything():
    camera = OrbitCamera(target=(0, 1, 0), radius=3.0, azimuth=45.0, elevation=10.0)
    initial = camera.pose()
    camera.rotate(123, -45)
    camera.pan(30, 30)
    camera.zoom(-4)
    assert not np.allclose(camera.pose(), initial)
    camera.reset()
    np.testing.assert_allclose(camera.pose(), initial, atol=1e-12, rtol=0)
    np.testing.assert_array_equal(camera.pan_offset, np.zeros(3))


def test_rejects_impossible_values():
    with pytest.raises(ValueError, match="radius"):
        OrbitCamera(radius=0.0)
    with pytest.raises(ValueError, match="up"):
        OrbitCamera(up=(0, 0, 0))
    with pytest.raises(ValueError, match="zoom_factor"):
        OrbitCamera(zoom_factor=1.0)
    with pytest.raises(ValueError, match="target"):
        OrbitCamera.from_pose(np.eye(4), (0, 0, 0))


def test_max_swing_keeps_the_camera_near_where_it_started():
    camera = OrbitCamera(radius=2.0, azimuth=170.0, elevation=10.0, max_swing=15.0)
    camera.rotate(-400.0, 400.0)  # 100° each way: azimuth past ±180, elevation up
    assert camera.azimuth == pytest.approx(-175.0)  # 170 + 15, wrapped
    assert camera.elevation == pytest.approx(25.0)
    camera.rotate(800.0, -800.0)
    assert camera.azimuth == pytest.approx(155.0) and camera.elevation == pytest.approx(-5.0)
    free = OrbitCamera(radius=2.0, azimuth=170.0, elevation=10.0)
    free.rotate(-400.0, 0.0)
    assert free.azimuth == pytest.approx(-90.0)

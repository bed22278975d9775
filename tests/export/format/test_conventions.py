import math

import pytest

from export.format.conventions import psnr_from_mse as psnr


@pytest.mark.parametrize("mse,peak,expected", [
    (1.0, 1.0, 0.0),        # 10·log10(1/1)
    (0.01, 1.0, 20.0),      # 10·log10(100)
    (1e-3, 1.0, 30.0),
    (100.0, 255.0, 10 * math.log10(255**2 / 100)),  # 28.13 dB for 8-bit peak
])
def test_known_values(mse, peak, expected):
    assert psnr(mse, peak) == pytest.approx(expected, abs=1e-9, rel=0)


def test_perfect_match_is_infinite_and_negative_rejected():
    assert psnr(0.0) == math.inf
    with pytest.raises(ValueError):
        psnr(-1.0)


# --- the pixel-centre rule and rescaling K: one home for every reader, writer and renderer ----

import numpy as np  # noqa: E402

from export.format.conventions import (GL_TO_CV, from_file_intrinsics, intrinsics_from_fov,  # noqa: E402
                                       intrinsics_from_vertical_fov, psnr as image_psnr,
                                       scale_intrinsics, scene_radius, to_file_intrinsics,
                                       vertical_fov, view_intrinsics)


def test_file_intrinsics_round_trip_and_move_half_a_pixel():
    K_file = np.array([[50.0, 0, 50.0], [0, 50.0, 50.0], [0, 0, 1]])  # Blender: cx = W/2
    K = from_file_intrinsics(K_file)
    np.testing.assert_array_equal(K[:2, 2], [49.5, 49.5])  # pixel centres at integers
    np.testing.assert_array_equal(to_file_intrinsics(K), K_file)


def test_intrinsics_from_fov_matches_blenders_focal():
    K = intrinsics_from_fov(2 * math.atan(0.5), 100, 80)  # tan(fov/2) = 0.5 -> f = W
    np.testing.assert_allclose(K, [[100, 0, 49.5], [0, 100, 39.5], [0, 0, 1]], atol=1e-12, rtol=0)


def test_vertical_fov_and_intrinsics_are_inverse():
    """nerfstudio's and instant-ngp's `fov` (vertical, degrees) to K and back."""
    K = intrinsics_from_vertical_fov(90.0, 200, 100)  # hand-worked: f = 50 / tan 45° = 50
    np.testing.assert_allclose(K, [[50, 0, 99.5], [0, 50, 49.5], [0, 0, 1]], atol=1e-12, rtol=0)
    assert vertical_fov(K, 100) == pytest.approx(90.0, abs=1e-12)


def test_scale_intrinsics_maps_the_image_plane_onto_itself():
    K = from_file_intrinsics([[100.0, 0, 50.0], [0, 100.0, 50.0], [0, 0, 1]])
    half = scale_intrinsics(K, (100, 100), (50, 50))
    # (cx + ½)·s − ½: the centre of the image stays the centre
    np.testing.assert_allclose(half, [[50, 0, 24.5], [0, 50, 24.5], [0, 0, 1]], atol=1e-12, rtol=0)
    np.testing.assert_allclose(scale_intrinsics(half, (50, 50), (100, 100)), K, atol=1e-12,
                               rtol=0)


def test_view_intrinsics_keeps_pixels_square_for_another_aspect():
    K = from_file_intrinsics([[100.0, 0, 50.0], [0, 100.0, 50.0], [0, 0, 1]])
    np.testing.assert_array_equal(view_intrinsics(K, (100, 100), (50, 50)),
                                  scale_intrinsics(K, (100, 100), (50, 50)))
    wide = view_intrinsics(K, (100, 100), (100, 200))
    np.testing.assert_allclose(wide, [[100, 0, 99.5], [0, 100, 49.5], [0, 0, 1]], atol=1e-12,
                               rtol=0)


def test_gl_to_cv_flips_the_camera_y_and_z():
    pose_gl = np.eye(4)
    pose_gl[:3, 3] = [0, 0, 4]  # OpenGL camera on +z looking down −z at the origin
    pose_cv = pose_gl @ GL_TO_CV
    np.testing.assert_array_equal(pose_cv[:3, 2], [0, 0, -1])  # forward (z) points at the origin
    np.testing.assert_array_equal(pose_cv @ GL_TO_CV, pose_gl)


def test_scene_radius_rule():
    # cameras at distance 2 from the centre, near 1, far 4: r = min(2 − 1, 4 − 2) = 1
    assert scene_radius([[2.0, 0, 0], [0, 2.0, 0]], [0, 0, 0], 1.0, 4.0) == pytest.approx(1.0)
    # no sphere fits (near beyond the cameras' distance): (far − near)/2
    assert scene_radius([[2.0, 0, 0]], [0, 0, 0], 3.0, 4.0) == pytest.approx(0.5)


def test_image_psnr_is_the_mse_rule():
    a = np.zeros((2, 2, 3))
    b = np.full((2, 2, 3), 0.1)  # MSE 0.01 -> 20 dB
    assert image_psnr(a, b) == pytest.approx(20.0, abs=1e-9)
    with pytest.raises(ValueError, match="shapes differ"):
        image_psnr(a, b[:1])

"""train.sfm: a small textured capture rendered here goes through COLMAP (pycolmap) and comes back
within stated tolerances of its true cameras; the camera checks flag a camera moved wrong."""

from __future__ import annotations

import math
import shutil
from pathlib import Path

import numpy as np
import pytest

pycolmap = pytest.importorskip("pycolmap", reason="pycolmap is not installed (the [train] extra)")

from train.sfm import (CameraCheck, MAX_DISAGREEMENT_DEG, align_cameras, check_cameras,  # noqa: E402
                       pair_list, recover_poses, rotation_angle_deg, umeyama)
from train.room import room_capture  # noqa: E402
from train.sfm_options import SfmOptions  # noqa: E402

@pytest.fixture(scope="module")
def room(tmp_path_factory):
    """The room captured and reconstructed once for the module (~5 s on 2 cores)."""
    root = tmp_path_factory.mktemp("room")
    names, poses, K = room_capture(root / "images")
    result = recover_poses(root / "images", names, root / "work",
                           SfmOptions(camera_model="PINHOLE", quiet=True), log=lambda _: None)
    return root, names, poses, K, result


def recovered_poses(reconstruction, names) -> np.ndarray:
    poses = []
    for name in names:
        image = reconstruction.find_image_with_name(name)
        pose = np.eye(4)
        pose[:3] = image.cam_from_world().inverse().matrix()
        poses.append(pose)
    return np.stack(poses)


def test_room_capture_comes_back_within_tolerance_of_the_true_cameras(room):
    root, names, poses, K, result = room
    assert result.registered == names and not result.dropped
    errors = align_cameras(recovered_poses(result.reconstruction, names), poses)
    # tolerances: 8 views at 240×180 of a rendered room; fern's goal is 0.5° and 1 %
    assert np.median(errors.rotation_deg) < 0.5, errors.rotation_deg
    assert np.max(errors.centre_fraction) < 0.01, errors.centre_fraction
    camera = next(iter(result.reconstruction.cameras.values()))
    np.testing.assert_allclose(camera.focal_length_x, K[0, 0], rtol=0.02)
    assert result.reconstruction.compute_mean_reprojection_error() < 1.0


def test_every_camera_of_the_room_passes_its_checks(room):
    _, names, _, _, result = room
    for name in names:
        check = result.checks[name]
        assert check.problem is None, (name, check)
        assert check.neighbours >= 3 and check.disagreement_deg < 1.0, check


def test_a_camera_turned_wrong_is_flagged_by_its_neighbours(room):
    root, names, _, _, result = room
    model = pycolmap.Reconstruction(result.reconstruction)
    image = model.find_image_with_name(names[3])
    frame = model.frame(image.frame_id)
    turn = pycolmap.Rigid3d(pycolmap.Rotation3d(np.array([0.0, 0.0, math.sin(math.radians(6)),
                                                          math.cos(math.radians(6))])),
                            np.zeros(3))
    frame.rig_from_world = turn * frame.rig_from_world  # 12° about the optical axis
    checks = check_cameras(model, result.database, names)
    assert checks[names[3]].disagreement_deg > MAX_DISAGREEMENT_DEG, checks[names[3]]
    assert "disagrees" in checks[names[3]].problem
    assert checks[names[0]].problem is None


def test_camera_check_problems_name_the_reason():
    assert CameraCheck("a", registered=False).problem == "not registered"
    assert "points" in CameraCheck("a", True, reprojection_px=0.5, points=3).problem
    assert "reprojection" in CameraCheck("a", True, reprojection_px=9.0, points=300).problem
    assert CameraCheck("a", True, reprojection_px=0.5, points=300, disagreement_deg=0.2,
                       neighbours=5).problem is None


def test_pair_lists():
    names = [f"{i}" for i in range(14)]
    assert len(pair_list(names, "exhaustive")) == 14 * 13 // 2
    sequential = pair_list(names, "sequential")
    assert ("0", "10") in sequential and ("0", "11") not in sequential
    assert pair_list(names, "auto") == pair_list(names, "exhaustive")
    assert pair_list(names, "auto", sequential=True) == sequential


def test_umeyama_recovers_a_similarity():
    rng = np.random.default_rng(0)
    points = rng.normal(size=(10, 3))
    angle = 0.7
    R = np.array([[math.cos(angle), -math.sin(angle), 0], [math.sin(angle), math.cos(angle), 0],
                  [0, 0, 1]])
    moved = 2.5 * points @ R.T + np.array([1.0, -2.0, 0.5])
    scale, rotation, translation = umeyama(points, moved)
    np.testing.assert_allclose(scale, 2.5, rtol=1e-9)
    np.testing.assert_allclose(rotation, R, atol=1e-9)
    np.testing.assert_allclose(translation, [1.0, -2.0, 0.5], atol=1e-9)


def test_align_cameras_measures_rotation_and_centre_errors():
    poses = np.stack([np.eye(4) for _ in range(4)])
    poses[:, :3, 3] = [[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]]
    errors = align_cameras(poses, poses)
    np.testing.assert_allclose(errors.rotation_deg, 0, atol=1e-6)
    np.testing.assert_allclose(errors.centre_fraction, 0, atol=1e-9)
    worse = poses.copy()
    worse[1, :3, 3] += [0.0, 0.0, 0.1]
    assert errors.centre_fraction.max() < align_cameras(worse, poses).centre_fraction.max()


def test_rotation_angle():
    angle = math.radians(30)
    R = np.array([[1, 0, 0], [0, math.cos(angle), -math.sin(angle)],
                  [0, math.sin(angle), math.cos(angle)]])
    assert rotation_angle_deg(R) == pytest.approx(30.0, abs=1e-9)


def test_a_camera_that_fails_its_check_is_retried_and_one_that_keeps_failing_is_dropped(
        tmp_path, monkeypatch):
    import train.sfm as sfm

    names, _, _ = room_capture(tmp_path / "images", views=6, width=200, height=150)
    real = sfm.check_cameras
    calls = []

    def flagged(reconstruction, database, names_, seed=0):
        checks = real(reconstruction, database, names_, seed)
        calls.append(checks[names[2]].registered)
        if len(calls) == 1:  # the first pass: names[2] as if never registered
            reconstruction.deregister_frame(
                reconstruction.find_image_with_name(names[2]).frame_id)
            checks[names[2]] = CameraCheck(names[2], registered=False)
        checks[names[4]].disagreement_deg, checks[names[4]].neighbours = 20.0, 3  # always wrong
        return checks

    monkeypatch.setattr(sfm, "check_cameras", flagged)
    result = recover_poses(tmp_path / "images", names, tmp_path / "work",
                           SfmOptions(camera_model="PINHOLE", quiet=True), log=lambda _: None)
    assert result.retried == [names[2], names[4]]
    assert calls == [True, True]  # the second pass registered names[2], taken out above
    assert names[2] in result.registered and names[4] not in result.registered
    assert "disagrees with its 3 neighbours by 20.0°" in result.dropped[names[4]]
    image = result.reconstruction.find_image_with_name(names[4])
    assert image is None or not image.has_pose  # out of the model, not only out of the list
    assert result.reconstruction.num_reg_images() == len(names) - 1


def test_photo_names_with_spaces_register_too(room, tmp_path):
    """COLMAP's pair lists split on spaces: such names are matched by its own generators."""
    root, names, poses, _, _ = room
    spaced = [f"room view {i}.png" for i in range(len(names))]
    (tmp_path / "images").mkdir()
    for old, new in zip(names, spaced):
        shutil.copyfile(root / "images" / old, tmp_path / "images" / new)
    result = recover_poses(tmp_path / "images", spaced, tmp_path / "work",
                           SfmOptions(camera_model="PINHOLE", quiet=True), log=lambda _: None)
    assert result.registered == sorted(spaced) and not result.dropped
    errors = align_cameras(recovered_poses(result.reconstruction, spaced), poses)
    assert np.median(errors.rotation_deg) < 0.5 and errors.centre_fraction.max() < 0.01

"""Camera paths (viewer.camera_path): the geometry (quaternions, slerp, Catmull-Rom), generated
paths, the window's keyframes written and read back, and end to end through `nerf-view
--headless`: a path made of training poses renders what --poses renders, MP4s decode with every
frame. File formats and their bad input: test_path_formats.py."""

from __future__ import annotations

import json
import math
from pathlib import Path

import imageio_ffmpeg
import numpy as np
import onnx
import pytest
from PIL import Image

from export.format.conventions import (GL_TO_CV, intrinsics_from_vertical_fov, pose_to_data_frame,
                                       scaling, vertical_fov)
from export.format.runtime import open_model
from train.procedural import procedural_intrinsics, procedural_poses
from viewer import cli
from viewer.camera import OrbitCamera
from viewer.camera_path import (GENERATED, KeyframeRecorder, catmull_rom, generated_path,
                                interpolate_cameras, matrix_to_quaternion, quaternion_to_matrix,
                                slerp, write_nerfstudio)
from viewer.headless import HeadlessRenderer, frame_picture, render_poses
from viewer.path_formats import path_cameras, read_path_file
from viewer.pipeline import to_uint8, up_vector

SIZE = 32


def rotation_z(degrees: float) -> np.ndarray:
    c, s = math.cos(math.radians(degrees)), math.sin(math.radians(degrees))
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def rotation_x(degrees: float) -> np.ndarray:
    c, s = math.cos(math.radians(degrees)), math.sin(math.radians(degrees))
    return np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])


DATA_ROTATION, DATA_SHIFT = rotation_z(30) @ rotation_x(20), np.array([0.25, -0.5, 1.0])
DATA_FROM_WORLD = scaling(3.0) @ np.block([[DATA_ROTATION, DATA_SHIFT[:, None]],
                                           [np.zeros((1, 3)), np.ones((1, 1))]])
"""A loader's scale 1/3, a turn and a shift: the data file's frame is not the model's."""


def metadata(data_from_world=None) -> dict:
    data_from_world = np.eye(4) if data_from_world is None else data_from_world
    return {"poses": procedural_poses(6).tolist(), "scene_center": [0.0, 0.0, 0.0],
            "height": SIZE, "width": SIZE, "intrinsics": procedural_intrinsics(SIZE).tolist(),
            "data_from_world": np.asarray(data_from_world).tolist()}


# --- geometry ----------------------------------------------------------------------------------

def test_quaternions_round_trip_random_rotations():
    rng = np.random.default_rng(0)
    for _ in range(100):
        q = rng.normal(size=4)
        R = quaternion_to_matrix(q)
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
        np.testing.assert_allclose(quaternion_to_matrix(matrix_to_quaternion(R)), R, atol=1e-12)
    # hand-worked: 90° about z is [0, 0, sin 45°, cos 45°] ([x, y, z, w])
    np.testing.assert_allclose(matrix_to_quaternion(rotation_z(90)),
                               [0, 0, math.sqrt(0.5), math.sqrt(0.5)], atol=1e-12)


def test_slerp_midpoint_is_half_the_angle():
    q0, q1 = matrix_to_quaternion(np.eye(3)), matrix_to_quaternion(rotation_z(90))
    np.testing.assert_allclose(quaternion_to_matrix(slerp(q0, q1, 0.5)), rotation_z(45),
                               atol=1e-12)
    np.testing.assert_allclose(slerp(q0, q1, 0.0), q0, atol=1e-12)
    np.testing.assert_allclose(slerp(q0, q1, 1.0), q1, atol=1e-12)
    np.testing.assert_allclose(slerp(q0, -q1, 0.5), slerp(q0, q1, 0.5), atol=1e-12)  # short way


def test_catmull_rom_passes_through_its_points_and_interpolation_ends_on_keyframes():
    points = np.array([[0.0, 0, 0], [1, 2, 0], [3, 1, 1], [4, 0, 2]])
    for i, point in enumerate(points):
        np.testing.assert_allclose(catmull_rom(points, i), point, atol=1e-12)
    poses = np.tile(np.eye(4), (3, 1, 1))
    poses[:, :3, 3] = points[:3]
    poses[1, :3, :3], poses[2, :3, :3] = rotation_z(90), rotation_z(180)
    out, fovs = interpolate_cameras(poses, [40.0, 50.0, 60.0], 5)  # t = 0, ½, 1, 1½, 2
    np.testing.assert_allclose(out[[0, 2, 4]], poses, atol=1e-12)
    np.testing.assert_allclose(out[1, :3, :3], rotation_z(45), atol=1e-12)
    np.testing.assert_allclose(fovs, [40, 45, 50, 55, 60], atol=1e-12)


# --- generated paths -------------------------------------------------------------------------

@pytest.mark.parametrize("kind", GENERATED)
def test_generated_paths_have_round_fps_times_seconds_frames(kind):
    path = generated_path(metadata(), kind, fps=24, seconds=1.3)
    assert len(path) == round(24 * 1.3) == 31
    assert path.poses.shape == (31, 4, 4) and path.intrinsics.shape == (31, 3, 3)
    assert path.hw == (SIZE, SIZE) and path.fps == 24
    rotations = path.poses[:, :3, :3]
    np.testing.assert_allclose(rotations.transpose(0, 2, 1) @ rotations,
                               np.broadcast_to(np.eye(3), (31, 3, 3)), atol=1e-9)


def test_orbit_circles_at_the_training_cameras_mean_radius_and_elevation():
    meta = metadata()
    poses = np.asarray(meta["poses"])
    up = up_vector(poses)
    centres = poses[:, :3, 3]
    radius = np.linalg.norm(centres, axis=1).mean()
    elevation = np.degrees(np.arcsin(centres @ up / np.linalg.norm(centres, axis=1))).mean()
    path = generated_path(meta, "orbit", fps=10, seconds=1)
    eyes = path.poses[:, :3, 3]
    np.testing.assert_allclose(np.linalg.norm(eyes, axis=1), radius, atol=1e-9)
    np.testing.assert_allclose(np.degrees(np.arcsin(eyes @ up / radius)), elevation, atol=1e-9)
    forward = path.poses[:, :3, 2]  # every camera looks at the scene centre
    np.testing.assert_allclose(forward, -eyes / radius, atol=1e-9)
    start = OrbitCamera.from_pose(poses[0], [0, 0, 0], up).azimuth
    camera = OrbitCamera([0, 0, 0], radius, start + 36.0, elevation, up)
    np.testing.assert_allclose(path.poses[1], camera.pose(), atol=1e-9)  # 1/10 of a turn


def test_spiral_stays_between_the_nearest_and_farthest_training_cameras():
    meta = metadata()
    poses = np.asarray(meta["poses"])
    poses[5, :3, 3] *= 2.5  # one camera far out: mean radius − half the range < the nearest
    meta["poses"] = poses.tolist()
    radii = np.linalg.norm(poses[:, :3, 3], axis=1)
    nearest, farthest = radii.min(), radii.max()
    assert radii.mean() - 0.5 * (farthest - nearest) < nearest  # the case the test is about
    path = generated_path(meta, "spiral", fps=8, seconds=1)  # s = i / 8: sin 2πs = ±1 at 2, 6
    eyes = path.poses[:, :3, 3]
    distances = np.linalg.norm(eyes, axis=1)
    assert distances.min() >= nearest - 1e-9 and distances.max() <= farthest + 1e-9, distances
    np.testing.assert_allclose(distances[[2, 6]], [farthest, nearest], atol=1e-9, rtol=0)
    np.testing.assert_allclose(path.poses[:, :3, 2], -eyes / distances[:, None], atol=1e-9,
                               rtol=0)  # every camera looks at the scene centre


def test_interpolate_goes_through_the_chosen_training_views():
    meta = metadata()
    path = generated_path(meta, "interpolate", fps=9, seconds=1, views=[4, 1, 2])
    poses = np.asarray(meta["poses"])
    np.testing.assert_allclose(path.poses[[0, 4, 8]], poses[[4, 1, 2]], atol=1e-9)


# --- the window's keyframes --------------------------------------------------------------------

class Clock:
    def __init__(self):
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def test_keyframes_written_then_read_give_the_same_cameras(tmp_path):
    meta = metadata(DATA_FROM_WORLD)
    clock = Clock()
    recorder = KeyframeRecorder(DATA_FROM_WORLD, clock=clock)
    poses = np.asarray(meta["poses"])
    K = procedural_intrinsics(SIZE)
    for pose, height in ((poses[0], SIZE), (poses[2], SIZE), (poses[3], 2 * SIZE)):
        recorder.add(pose, K, height)  # the third one at a wider field of view
    written = recorder.write(tmp_path, 40, 30)
    assert written is not None and written.parent == tmp_path, recorder.message
    expected_poses, expected_fovs = recorder.cameras()
    assert len(expected_poses) == 2 * 24  # KEYFRAME_SECONDS from keyframe to keyframe
    path = path_cameras(read_path_file(written), meta)
    assert path.hw == (30, 40) and path.fps == pytest.approx(24.0, abs=1e-12)
    np.testing.assert_allclose(path.poses, expected_poses, atol=1e-6, rtol=0)
    Ks = [intrinsics_from_vertical_fov(f, 40, 30) for f in expected_fovs]
    np.testing.assert_allclose(path.intrinsics, Ks, atol=1e-6, rtol=0)
    keyframes = json.loads(written.read_text())["keyframes"]
    np.testing.assert_allclose(np.array(keyframes[0]["matrix"]).reshape(4, 4),
                               pose_to_data_frame(poses[0], DATA_FROM_WORLD) @ GL_TO_CV,
                               atol=1e-9)
    # by hand: the data file's camera turns with DATA_ROTATION, its centre is 3·(R·c + shift),
    # and OpenGL's y and z camera axes are OpenCV's negated
    hand = np.eye(4)
    hand[:3, :3] = DATA_ROTATION @ poses[2, :3, :3] @ np.diag([1.0, -1.0, -1.0])
    hand[:3, 3] = 3.0 * (DATA_ROTATION @ poses[2, :3, 3] + DATA_SHIFT)
    np.testing.assert_allclose(np.array(keyframes[1]["matrix"]).reshape(4, 4), hand, atol=1e-9,
                               rtol=0)


def test_keyframes_play_in_time_and_stop(tmp_path):
    clock = Clock()
    recorder = KeyframeRecorder(clock=clock)
    recorder.play()
    assert recorder.view(10, 10) is None and "2 keyframes" in recorder.title()
    assert recorder.write(tmp_path, 10, 10) is None and list(tmp_path.iterdir()) == []
    poses = procedural_poses(2)
    recorder.add(poses[0], procedural_intrinsics(10), 10)
    recorder.add(poses[1], procedural_intrinsics(10), 10)
    recorder.play()
    pose, K = recorder.view(10, 10)
    np.testing.assert_allclose(pose, poses[0], atol=1e-12)
    clock.now += 0.5
    assert recorder.frame() == 0  # not shown yet: a slow frame is not skipped
    recorder.shown(0)
    assert recorder.frame() == 1 and recorder.title() == "path: playing 2/24"
    recorder.shown(1)
    clock.now += 0.02
    assert recorder.frame() == 1  # shown, but its 1/24 s has not passed
    for i in range(2, 24):
        clock.now += 1 / 24
        recorder.shown(i - 1)
        assert recorder.frame() == i
    np.testing.assert_allclose(recorder.view(10, 10)[0], poses[1], atol=1e-12)  # the last
    clock.now += 1 / 24
    recorder.shown(23)
    assert recorder.view(10, 10) is None and recorder.title() == "path: 2 keyframes (path played)"


def two_keyframes(clock) -> KeyframeRecorder:
    recorder = KeyframeRecorder(clock=clock)
    for pose in procedural_poses(2):
        recorder.add(pose, procedural_intrinsics(10), 10)
    return recorder


def test_a_late_picture_of_an_earlier_frame_does_not_move_the_path_on():
    # the window's jobs can finish late: a reduced or stale picture of frame i − 1 (or of the
    # orbit view, None) arriving once frame i is due must not count as frame i shown
    clock = Clock()
    recorder = two_keyframes(clock)
    recorder.play()
    drawn = []
    while (i := recorder.frame()) is not None:
        recorder.shown(i - 1 if i else None)  # the late picture
        recorder.shown(None)
        clock.now += 1.0
        assert recorder.frame() == i  # still due: nothing of frame i was shown
        recorder.shown(i)
        drawn.append(i)
        clock.now += 1 / 24
    assert drawn == list(range(24))


def test_due_in_is_how_long_the_window_may_wait_for_the_next_frame():
    clock = Clock()
    recorder = two_keyframes(clock)
    assert recorder.due_in() is None  # not playing
    recorder.play()
    assert recorder.due_in() == pytest.approx(1 / 24, abs=1e-12)  # frame 0 still rendering
    recorder.shown(0)
    clock.now += 0.01
    assert recorder.due_in() == pytest.approx(1 / 24 - 0.01, abs=1e-9)
    clock.now += 1.0
    assert recorder.due_in() == 0.0  # overdue: now
    assert recorder.frame() == 1 and recorder.due_in() == pytest.approx(1 / 24, abs=1e-12)


def test_k_while_playing_is_ignored_and_said_in_the_title():
    recorder = two_keyframes(Clock())
    recorder.play()
    recorder.add(procedural_poses(3)[2], procedural_intrinsics(10), 10)
    assert len(recorder.poses) == 2
    assert recorder.title() == "path: playing 1/24 (K ignored while the path plays)"


def test_a_window_without_size_adds_and_writes_nothing(tmp_path):
    recorder = two_keyframes(Clock())
    recorder.add(procedural_poses(3)[2], None, 0)  # minimised: the app has no K to give
    assert len(recorder.poses) == 2 and "no size" in recorder.title()
    assert recorder.write(tmp_path, 80, 0) is None
    assert "path not written: the window has no size" in recorder.title()
    assert list(tmp_path.iterdir()) == []


def test_recorders_do_not_share_their_default_frame():
    KeyframeRecorder().data_from_world[:3, 3] = 5.0
    np.testing.assert_array_equal(KeyframeRecorder().data_from_world, np.eye(4))


# --- end to end: nerf-view --headless ----------------------------------------------------------

def view(argv) -> int:
    return cli.main([str(a) for a in argv])


@pytest.fixture(scope="module")
def shifted_ball(analytic_models, tmp_path_factory) -> Path:
    """conftest's ball model, its data file's frame scaled and shifted (DATA_FROM_WORLD)."""
    model = onnx.load(analytic_models["scene"])
    for entry in model.metadata_props:
        if entry.key == "data_from_world":
            entry.value = json.dumps(DATA_FROM_WORLD.tolist())
    path = tmp_path_factory.mktemp("shifted") / "ball.onnx"
    onnx.save(model, path)
    return path


def test_a_path_of_training_poses_renders_like_the_poses_file(shifted_ball, tmp_path):
    model = open_model(shifted_ball)
    train = np.asarray(model.metadata["poses"])
    np.savez(tmp_path / "poses.npz", poses=train)  # --poses: the model's frame, OpenCV axes
    fov = vertical_fov(model.metadata["intrinsics"], SIZE)
    frames = [{"camera_to_world": (pose_to_data_frame(p, DATA_FROM_WORLD) @ GL_TO_CV)
               .reshape(-1).tolist(), "fov": fov, "aspect": 1.0} for p in train]
    path_json = tmp_path / "camera_path.json"
    path_json.write_text(json.dumps({"camera_path": frames, "render_width": SIZE,
                                     "render_height": SIZE, "seconds": 1.0, "fps": 4}))
    path = path_cameras(read_path_file(path_json), model.metadata)
    reference = render_poses(model, tmp_path / "poses.npz", tmp_path / "ref.npz",
                             progress=False)
    with HeadlessRenderer(model) as renderer:
        for i in range(len(train)):
            frame = renderer.render(path.poses[i], SIZE, SIZE, path.intrinsics[i])
            np.testing.assert_allclose(frame.rgb, reference["images"][i], atol=1e-6, rtol=0)
            np.testing.assert_allclose(frame.opacity, reference["opacity"][i], atol=1e-6, rtol=0)
    # and through the command line: the same PNGs
    assert view([shifted_ball, "--headless", "--camera-path", path_json, "--out",
                 tmp_path / "frames", "--quiet"]) == 0
    assert view([shifted_ball, "--headless", "--poses", tmp_path / "poses.npz", "--out",
                 tmp_path / "views", "--quiet"]) == 0
    for i in range(len(train)):
        ours = np.asarray(Image.open(tmp_path / "frames" / f"{i:05d}.png"), int)
        theirs = np.asarray(Image.open(tmp_path / "views" / f"view_{i:03d}.png"), int)
        assert np.abs(ours - theirs).max() <= 1  # uint8 rounding of float32 renders


def _decode(path: Path) -> tuple[tuple[int, int], int]:
    reader = imageio_ffmpeg.read_frames(str(path))
    meta = next(reader)
    return tuple(meta["size"]), sum(1 for _ in reader)


def test_generated_path_writes_one_mp4_per_view_with_every_frame(analytic_models, tmp_path):
    out = tmp_path / "video.mp4"
    assert view([analytic_models["scene"], "--headless", "--path", "spiral", "--fps", 8,
                 "--seconds", 0.75, "--width", 13, "--view", "rgb,depth,opacity", "--out", out,
                 "--quiet"]) == 0
    for name in ("video.mp4", "video_depth.mp4", "video_opacity.mp4"):
        assert _decode(tmp_path / name) == ((14, 14), 6)  # round(8 × 0.75), 13 padded to 14


def test_written_path_renders_headless_at_its_size(analytic_models, tmp_path):
    model = open_model(analytic_models["scene"])
    meta = model.metadata
    path = generated_path(meta, "orbit", fps=4, seconds=1)
    fovs = [vertical_fov(K, int(meta["height"])) for K in path.intrinsics]
    written = write_nerfstudio(tmp_path / "path.json", path.poses, fovs, (10, 16), 4, 1,
                               meta["data_from_world"])
    (tmp_path / "frames").mkdir()  # an earlier, longer run's frames go; other files stay
    for name in [f"{i:05d}.png" for i in range(8)] + ["rgb_00007.png", "opacity_00000.png",
                                                      "notes.txt"]:
        (tmp_path / "frames" / name).write_bytes(b"earlier")
    assert view([analytic_models["scene"], "--headless", "--camera-path", written, "--view",
                 "depth,rgb", "--out", tmp_path / "frames", "--quiet"]) == 0
    names = sorted(p.name for p in (tmp_path / "frames").iterdir())
    assert names == ([f"{i:05d}.png" for i in range(4)] + ["notes.txt"]
                     + [f"rgb_{i:05d}.png" for i in range(4)])
    assert Image.open(tmp_path / "frames" / "00000.png").size == (16, 10)
    # each frame is the path's camera at 10 × 16 with the training camera's vertical fov
    with HeadlessRenderer(model) as renderer:
        near, far, background = (renderer.pipeline.near, renderer.pipeline.far,
                                 renderer.pipeline.background)
        for i in range(4):
            K = intrinsics_from_vertical_fov(fovs[i], 16, 10)
            frame = renderer.render(path.poses[i], 10, 16, K)
            for view_name, prefix in (("depth", ""), ("rgb", "rgb_")):
                expected = to_uint8(frame_picture(frame, view_name, near, far, background))
                got = np.asarray(Image.open(tmp_path / "frames" / f"{prefix}{i:05d}.png"), int)
                assert np.abs(got - expected.astype(int)).max() <= 1, (view_name, i)
    first, last = (np.asarray(Image.open(tmp_path / "frames" / f"rgb_{i:05d}.png"), int)
                   for i in (0, 3))
    assert np.abs(first - last).mean() > 1  # the orbit turns: the frames differ

"""Camera-path files (viewer.path_formats): nerfstudio's camera_path.json and instant-ngp's
base_cam.json against hand-worked cameras, and every bad input as one line naming the file and
the key (exit 2 through nerf-view, nothing written)."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest

from export.format.conventions import scaling
from viewer import cli
from viewer.path_formats import (NGP_OFFSET, NGP_SCALE, check_path_file_options, ngp_spline,
                                 ngp_to_data_pose, path_cameras, read_path_file)

METADATA = {"height": 30, "width": 40, "data_from_world": np.eye(4).tolist()}

IDENTITY16 = np.eye(4).reshape(-1).tolist()


def nerfstudio(frames=None, **top) -> dict:
    data = {"camera_type": "perspective", "render_width": 200, "render_height": 100,
            "fps": 2, "seconds": 1.0,
            "camera_path": frames if frames is not None else [
                {"camera_to_world": IDENTITY16, "fov": 90.0, "aspect": 2.0},
                {"camera_to_world": IDENTITY16, "fov": 60.0, "aspect": 2.0}]}
    data.update(top)
    return data


def run(argv) -> int:
    """nerf-view's exit code: cli_entry's for a UserError, argparse's SystemExit otherwise."""
    try:
        return cli.main([str(a) for a in argv])
    except SystemExit as exit_:
        return exit_.code


def write(tmp_path: Path, data, name="path.json") -> Path:
    path = tmp_path / name
    path.write_text(data if isinstance(data, str) else json.dumps(data))
    return path


# --- nerfstudio --------------------------------------------------------------------------------

def test_nerfstudio_fov_is_vertical_and_axes_are_opengl(tmp_path):
    path = path_cameras(read_path_file(write(tmp_path, nerfstudio())), METADATA)
    assert path.hw == (100, 200) and len(path) == 2
    assert path.fps == pytest.approx(2.0, abs=1e-12)  # len(camera_path) / seconds, as ns-render
    # hand-worked: fov 90° over 100 rows -> f = 50 / tan 45° = 50 (square pixels, centred)
    np.testing.assert_allclose(path.intrinsics[0], [[50, 0, 99.5], [0, 50, 49.5], [0, 0, 1]],
                               atol=1e-9)
    f60 = 50 / math.tan(math.radians(30))
    np.testing.assert_allclose(path.intrinsics[1][[0, 1], [0, 1]], [f60, f60], atol=1e-9)
    # an OpenGL identity looks down −z with y up: OpenCV axes diag(1, −1, −1)
    np.testing.assert_allclose(path.poses[0], np.diag([1.0, -1, -1, 1]), atol=1e-12)


def test_nerfstudio_poses_are_in_the_data_files_frame(tmp_path):
    c2w = np.eye(4)
    c2w[:3, 3] = [3.0, 6.0, 9.0]
    data = nerfstudio([{"camera_to_world": c2w.tolist(), "fov": 50.0}])  # nested 4×4 too
    meta = dict(METADATA, data_from_world=scaling(3.0).tolist())  # the loader scaled by 1/3
    path = path_cameras(read_path_file(write(tmp_path, data)), meta)
    np.testing.assert_allclose(path.poses[0, :3, 3], [1.0, 2.0, 3.0], atol=1e-12)


def test_resizing_keeps_the_vertical_field_of_view(tmp_path):
    path = path_cameras(read_path_file(write(tmp_path, nerfstudio())), METADATA)
    wider = path.resized(None, 300)  # one side given: the aspect ratio stays, 150 rows
    assert wider.hw == (150, 300)
    np.testing.assert_allclose(wider.intrinsics[0], [[75, 0, 149.5], [0, 75, 74.5], [0, 0, 1]],
                               atol=1e-9)


# --- instant-ngp -------------------------------------------------------------------------------

def ngp_key(R=(1.0, 0.0, 0.0, 0.0), T=(0.5, 0.5, 2.0), fov=50.625, **extra) -> dict:
    return {"R": list(R), "T": list(T), "fov": fov, "slice": 0.0, "scale": 1.5,
            "aperture_size": 0.0, **extra}


def test_ngp_default_camera_is_a_hand_worked_pose():
    # instant-ngp's reset_camera(): m_camera = diag(1, −1, −1) (R = [x, y, z, w] = [1, 0, 0, 0],
    # 180° about x) at (0.5, 0.5, 0.5) − 1.5·view_dir = (0.5, 0.5, 2). Undo the axis cycle,
    # scale 0.33 and offset 0.5: the camera sits at (1.5 / 0.33, 0, 0) looking along −x,
    # right = +y, down = −z (z up, nerf_synthetic's world)
    pose = ngp_to_data_pose([1.0, 0, 0, 0], [0.5, 0.5, 2.0])
    np.testing.assert_allclose(pose[:3, 3], [1.5 / 0.33, 0, 0], atol=1e-12)
    np.testing.assert_allclose(pose[:3, :3], [[0, 0, -1], [1, 0, 0], [0, -1, 0]], atol=1e-12)
    # another scale / offset: position = (Pᵀ·T − offset) / scale
    pose = ngp_to_data_pose([1.0, 0, 0, 0], [0.5, 0.5, 2.0], 0.5, (1.0, 0.0, 0.0))
    np.testing.assert_allclose(pose[:3, 3], [2.0, 1.0, 1.0], atol=1e-12)


def test_ngp_spline_is_instant_ngps_b_spline():
    q = np.array([[0, 0, 0, 1.0], [0, 0, 0, 1.0]])
    T = np.array([[0.0, 0, 0], [6.0, 0, 0]])
    fov = np.array([30.0, 60.0])
    # t = 0: keyframes (0, 0, 1, 1) with weights (1/6, 4/6, 1/6, 0): T = 6/6 = 1, not 0 —
    # instant-ngp's path approximates its keyframes
    _, position, angle = ngp_spline(q, T, fov, 0.0, loop=False)
    np.testing.assert_allclose(position, [1.0, 0, 0], atol=1e-12)
    assert angle == pytest.approx(35.0, abs=1e-12)
    _, position, _ = ngp_spline(q, T, fov, 0.5, loop=False)  # u = ½: symmetric -> middle
    np.testing.assert_allclose(position, [3.0, 0, 0], atol=1e-12)
    # looped, t = 0: keyframes (1, 0, 1, 0): T = (1/6 + 1/6)·6 = 2
    _, position, _ = ngp_spline(q, T, fov, 0.0, loop=True)
    np.testing.assert_allclose(position, [2.0, 0, 0], atol=1e-12)
    # q and −q are one rotation: each term's sign follows the running sum, so a keyframe
    # given as −q blends as q does (the short way round)
    turn = np.array([[0, 0, 0, 1.0], [0, 0, math.sqrt(0.5), math.sqrt(0.5)]])
    flipped = turn * np.array([[1.0], [-1.0]])
    for t in (0.3, 0.7):
        q_turn, _, _ = ngp_spline(turn, T, fov, t, loop=False)
        q_flipped, _, _ = ngp_spline(flipped, T, fov, t, loop=False)
        np.testing.assert_allclose(q_flipped, q_turn, atol=1e-12)


def test_ngp_file_gives_round_fps_times_seconds_frames_at_the_models_size(tmp_path):
    data = {"loop": False, "time": 0.0, "path": [ngp_key(), ngp_key(T=(0.5, 1.5, 2.0))]}
    source = read_path_file(write(tmp_path, data, "base_cam.json"))
    path = path_cameras(source, METADATA, fps=10, seconds=0.5)
    assert len(path) == 5 and path.hw == (30, 40) and path.fps == 10
    for i in range(5):  # frame i at t = i / n, as instant-ngp's run.py renders
        q, position, _ = ngp_spline(source.quaternions, source.positions, source.fovs, i / 5,
                                    loop=False)
        np.testing.assert_allclose(path.poses[i], ngp_to_data_pose(q, position, NGP_SCALE,
                                                                   NGP_OFFSET), atol=1e-12)
    assert path.poses[1, 2, 3] != path.poses[2, 2, 3]  # the keyframes differ along ngp y
    f = 15 / math.tan(math.radians(50.625 / 2))
    np.testing.assert_allclose(path.intrinsics[0][[0, 1], [0, 1]], [f, f], atol=1e-9)


# --- bad input -------------------------------------------------------------------------------

def frame(**changes) -> dict:
    return {"camera_to_world": IDENTITY16, "fov": 50.0, **changes}


NON_RIGID = (2 * np.eye(4)).reshape(-1).tolist()

BAD = [
    ("not json {", "not JSON"),
    ([1, 2], "a camera path is a JSON object"),
    ({"frames": []}, "neither a nerfstudio camera_path.json"),
    (nerfstudio(frames=[]), "camera_path must be a non-empty list"),
    ({k: v for k, v in nerfstudio().items() if k != "render_width"}, "no 'render_width' key"),
    ({k: v for k, v in nerfstudio().items() if k != "seconds"}, "no 'seconds' key"),
    (nerfstudio(seconds=0), "seconds: must be a finite number > 0"),
    (nerfstudio(fps=-24), "fps: must be a finite number > 0"),
    (nerfstudio(render_height=10.5), "render_height: must be a whole number"),
    (nerfstudio(camera_type="fisheye"), "only perspective cameras"),
    (nerfstudio([frame(), {"fov": 50.0}]), "camera_path[1]: no 'camera_to_world' key"),
    (nerfstudio([frame(camera_to_world=IDENTITY16[:12])]),
     "camera_path[0].camera_to_world: must be a 4x4 matrix"),
    (nerfstudio([frame(camera_to_world=[float("nan")] + IDENTITY16[1:])]),
     "camera_path[0].camera_to_world: must be a finite number"),
    (nerfstudio([frame(), frame(camera_to_world=NON_RIGID)]),
     "camera_path[1].camera_to_world: not a rigid"),
    (nerfstudio([frame(fov=180)]), "camera_path[0].fov: must be a finite number > 0 below 180"),
    (nerfstudio([frame(aspect=0)]), "camera_path[0].aspect"),
    ({"path": []}, "path must be a non-empty list"),
    ({"path": [ngp_key(), {"R": [0, 0, 0, 1], "fov": 50}]}, "path[1]: no 'T' key"),
    ({"path": [ngp_key(R=[0, 0, 0])]}, "path[0].R: must be a list of 4 numbers"),
    ({"path": [ngp_key(R=[0, 0, 0, 0])]}, "path[0].R: a rotation quaternion cannot be zero"),
    ({"path": [ngp_key(aperture_size=0.1)]}, "path[0].aperture_size: depth of field"),
    ({"path": [ngp_key()], "loop": "yes"}, "loop must be true or false"),
]


@pytest.mark.parametrize("data, fragment", BAD, ids=[f for _, f in BAD])
def test_bad_camera_path_is_one_line_exit_2_nothing_written(tmp_path, capsys, monkeypatch,
                                                            data, fragment):
    monkeypatch.setattr(sys, "argv", ["nerf-view"])
    path = write(tmp_path, data)
    out = tmp_path / "out"
    code = run([tmp_path / "model.onnx", "--headless", "--camera-path", path, "--out", out])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1, err
    assert str(path) in err and fragment in err, err
    assert not out.exists()


@pytest.mark.parametrize("argv, fragment", [
    (["--path", "orbit", "--fps", "1", "--seconds", "0.4"], "gives no frame"),
    (["--path", "orbit", "--seconds", "0"], "argument --seconds: must be > 0"),
    (["--path", "orbit", "--fps", "nan"], "argument --fps: must be finite"),
    (["--path", "spiral", "--path-views", "1,2"], "--path-views applies to --path interpolate"),
    (["--path", "interpolate", "--path-views", "0,99"], "view 99 does not exist"),
])
def test_bad_generated_path_options(analytic_models, tmp_path, capsys, monkeypatch, argv,
                                    fragment):
    monkeypatch.setattr(sys, "argv", ["nerf-view"])
    code = run([analytic_models["scene"], "--headless", *argv, "--out", tmp_path / "v.mp4"])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and fragment in err, err
    assert list(tmp_path.iterdir()) == []


def test_an_image_file_for_a_camera_paths_video_is_refused(analytic_models, tmp_path, capsys,
                                                           monkeypatch):
    monkeypatch.setattr(sys, "argv", ["nerf-view"])
    code = run([analytic_models["scene"], "--headless", "--path", "orbit", "--out",
                tmp_path / "x.png"])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and "must be .mp4, .gif or a folder" in err, err
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("render", [["--path", "orbit"], ["--camera-path", "path.json"]])
@pytest.mark.parametrize("option", [["--azimuth", "10"], ["--elevation", "0"],
                                    ["--radius", "2"]])
def test_single_view_camera_options_are_refused_with_a_camera_path(tmp_path, capsys,
                                                                   monkeypatch, render, option):
    monkeypatch.setattr(sys, "argv", ["nerf-view"])
    code = run([tmp_path / "model.onnx", "--headless", *render, *option, "--out",
                tmp_path / "v.mp4"])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1, err
    assert f"{option[0]} does not apply to {render[0]}" in err, err
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("option, fragment", [
    (["--fps", "30"], "--fps and --seconds apply to generated and instant-ngp paths"),
    (["--seconds", "2"], "--fps and --seconds apply to generated and instant-ngp paths"),
    (["--ngp-scale", "0.5"], "--ngp-scale and --ngp-offset apply to instant-ngp paths"),
    (["--ngp-offset", "0", "0", "0"], "--ngp-scale and --ngp-offset apply to instant-ngp paths"),
])
def test_options_a_nerfstudio_file_does_not_take_are_refused_before_the_model_loads(
        tmp_path, capsys, monkeypatch, option, fragment):
    monkeypatch.setattr(sys, "argv", ["nerf-view"])
    path = write(tmp_path, nerfstudio())
    # no model file: the refusal comes from the path file's check, before open_model
    code = run([tmp_path / "model.onnx", "--headless", "--camera-path", path, *option, "--out",
                tmp_path / "frames"])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1, err
    assert str(path) in err and fragment in err, err
    assert not (tmp_path / "frames").exists()


def test_instant_ngp_files_take_fps_seconds_and_ngp_options(tmp_path):
    data = {"path": [ngp_key(), ngp_key(T=(0.5, 1.5, 2.0))]}
    source = read_path_file(write(tmp_path, data, "base_cam.json"))
    check_path_file_options(source, 10.0, 0.5, ngp_options=True)  # no error
    path = path_cameras(source, METADATA, fps=10, seconds=0.5, ngp_scale=0.5,
                        ngp_offset=(1.0, 0.0, 0.0))
    assert len(path) == 5

"""`nerf-train poses`: photos or a video of a rendered room -> a dataset the scene loader reads,
with cameras close to the true ones; bad inputs refused in one line, nothing written."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from PIL import Image

from export.format.conventions import GL_TO_CV, pose_to_data_frame
from train.cli import main
from train.data import load_scene
from train.photos import PreparedImages
from train.poses_command import _report
from train.room import FORWARD_TARGET, look_at, render_room, room_capture

pytest.importorskip("pycolmap", reason="pycolmap is not installed (the [train] extra)")

from tests.train.test_photos import noise_image, write_video  # noqa: E402
from train.sfm import SfmResult, align_cameras  # noqa: E402


@pytest.fixture(scope="module")
def photo_dataset(tmp_path_factory):
    """8 photos of the room through the whole command, default options (SIMPLE_RADIAL, so the
    undistortion path runs)."""
    root = tmp_path_factory.mktemp("poses")
    names, poses, K = room_capture(root / "photos")
    assert main(["poses", str(root / "photos"), "--out", str(root / "data"), "--quiet"]) == 0
    return root / "data", names, poses, K


def file_poses(document: dict) -> dict[str, np.ndarray]:
    return {frame["file_path"].split("/")[-1]: np.asarray(frame["transform_matrix"]) @ GL_TO_CV
            for frame in document["frames"]}


def test_the_dataset_holds_every_part_and_traces_each_camera_to_its_photo(photo_dataset):
    data, names, poses, _ = photo_dataset
    for part in ("images", "sparse/0/cameras.bin", "sparse/0/images.bin", "transforms.json",
                 "points3D.ply", "colmap/database.db", "colmap/sparse/0/cameras.bin",
                 "poses.json"):
        assert (data / part).exists(), part
    assert not [p.name for p in data.iterdir() if p.name.startswith(".")]
    summary = json.loads((data / "poses.json").read_text())
    assert summary["registered"] == summary["images"] == len(names) and not summary["dropped"]
    assert summary["undistorted"] and summary["mean_reprojection_px"] < 1.0
    assert set(summary["seconds"]) >= {"extract", "match", "map", "check", "write"}
    document = json.loads((data / "transforms.json").read_text())
    assert sorted(file_poses(document)) == names
    assert all((data / frame["file_path"]).is_file() for frame in document["frames"])
    assert document["applied_transform"] == np.eye(4)[:3].tolist()


def test_the_recovered_cameras_are_the_true_ones_after_alignment(photo_dataset):
    data, names, poses, _ = photo_dataset
    recovered = file_poses(json.loads((data / "transforms.json").read_text()))
    errors = align_cameras(np.stack([recovered[n] for n in names]), poses)
    assert np.median(errors.rotation_deg) < 0.5, errors.rotation_deg  # tolerances: fern's goals
    assert errors.centre_fraction.max() < 0.01, errors.centre_fraction


def test_the_folder_and_its_transforms_json_load_the_same_cameras(photo_dataset):
    data, names, _, _ = photo_dataset
    colmap = load_scene(data, split="all")
    transforms = load_scene(data / "transforms.json", split="all")
    assert colmap.n_views == transforms.n_views == len(names)
    assert (colmap.H, colmap.W) == (transforms.H, transforms.W)
    np.testing.assert_allclose(colmap.intrinsics, transforms.intrinsics, rtol=1e-5)
    np.testing.assert_allclose(colmap.images, transforms.images, atol=1e-6)
    # both in the data file's frame: the camera-to-world poses agree there
    document = json.loads((data / "transforms.json").read_text())
    expected = np.stack([pose for _, pose in sorted(file_poses(document).items())])
    for scene in (colmap, transforms):
        world = pose_to_data_frame(scene.poses, scene.data_from_world)
        np.testing.assert_allclose(world[:, :3, 3], expected[:, :3, 3], atol=1e-4)
        np.testing.assert_allclose(world[:, :3, :3], expected[:, :3, :3], atol=1e-4)


def test_a_video_goes_through_sequential_matching(tmp_path):
    K = np.array([[160.0, 0, 99.5], [0, 160.0, 74.5], [0, 0, 1]])
    frames = []
    for i in range(24):  # 2 s at 12 fps, a slow sideways walk
        position = np.array([-0.5 + i / 23, 0.9, 1.2 + 0.1 * math.sin(i / 4)])
        frames.append(render_room(look_at(position, FORWARD_TARGET), K, 200, 150))
    video = write_video(tmp_path / "walk.mp4", frames, fps=12)
    out = tmp_path / "data"
    assert main(["poses", str(video), "--fps", "4", "--out", str(out), "--quiet"]) == 0
    summary = json.loads((out / "poses.json").read_text())
    assert summary["images"] == 8 and summary["registered"] == 8, summary
    assert summary["options"]["sequential"] and summary["options"]["fps"] == 4
    assert sorted(p.name for p in (out / "images").iterdir())[0] == "walk_00001.jpg"


@pytest.fixture
def photos(tmp_path):
    folder = tmp_path / "photos"
    room_capture(folder, views=3, width=120, height=90)
    return folder


def test_bad_inputs_are_refused_in_one_line_and_write_nothing(tmp_path, photos, capsys, battery):
    out = tmp_path / "data"
    empty = tmp_path / "empty"
    empty.mkdir()
    unrelated = tmp_path / "unrelated"
    unrelated.mkdir()
    for i in range(3):
        Image.fromarray((np.random.default_rng(i).random((90, 120, 3)) * 255).astype(np.uint8)
                        ).save(unrelated / f"noise_{i}.png")
    broken = tmp_path / "clip.mp4"
    broken.write_bytes(b"\x00" * 4096)
    cases = [
        ([str(empty)], ["empty", "no photos"]),
        ([str(tmp_path / "missing")], ["missing", "does not exist"]),
        ([str(broken)], ["clip.mp4", "ffmpeg cannot decode"]),
        ([str(unrelated)], ["unrelated", "more overlap", "--matcher exhaustive"]),
        ([str(photos), "--camera-model", "FISHEYE"], ["--camera-model"]),
    ]
    for argv, words in cases:
        battery.refused(capsys, lambda: main(["poses", *argv, "--out", str(out), "--quiet"]),
                        *words)
        assert not out.exists(), argv
        assert not [p.name for p in tmp_path.iterdir() if ".partial." in p.name], argv
    earlier = battery.Earlier(tmp_path / "taken" / "notes.txt")
    battery.refused(capsys, lambda: main(["poses", str(photos), "--out",
                                          str(earlier.path.parent), "--quiet"]),
                    "taken", "not empty")
    earlier.untouched()


def test_help_shows_the_defaults(capsys):
    with pytest.raises(SystemExit):
        main(["poses", "--help"])
    text = " ".join(capsys.readouterr().out.split())  # argparse wraps lines
    for words in ("(default: 1600)", "(default: SIMPLE_RADIAL)", "(default: auto)",
                  "(default: 2.0)", "(default: 0)"):
        assert words in text, words




@pytest.mark.parametrize("side, hint", [(240, ""), (1008, " --downscale 2"), (4032, " --downscale 8")])
def test_the_next_step_hint_downscales_large_photos(capsys, tmp_path, side, hint):
    summary = {"registered": 3, "images": 3, "mean_reprojection_px": 0.5, "points": 10,
               "dropped": {}, "undistorted": False}
    result = SfmResult(None, {}, seconds={"map": 1.0}, focal_priors=[(100.0, True)])
    prepared = PreparedImages(["a", "b", "c"], [(side, side * 3 // 4)] * 3, [], [])
    _report(summary, result, prepared, tmp_path / "data", 1.0)
    # the CPU recipe for ~15 minutes: the default (course) preset is GPU-sized, a whole image
    # a step
    assert (f"next: nerf-train scene {tmp_path / 'data'}{hint} --preset fast --time-budget 900 "
            f"--out runs/data") in capsys.readouterr().out

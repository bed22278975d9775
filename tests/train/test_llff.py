"""train/llff.py: LLFF folders on hand-made fixtures (poses_bounds.npy + images_N/), the
every-8th-view split, the forward normalisation, the scene model the cameras choose (forward,
or unbounded for a ring of them), nerfstudio's images_N/ copies beside a transforms.json, and
the bad inputs."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from export.format.conventions import pose_to_data_frame
from export.format.errors import UserError
from export.format.scene_model import FORWARD, NEAR_PLANE, NEAR_PLANE_MARGIN, UNBOUNDED
from train.data import load_scene
from train.llff import downscale_for_width, llff_split, load_llff

FULL_H, FULL_W, FOCAL = 40, 60, 50.0


def llff_rows(n_views: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(rows [n, 17] of a poses_bounds.npy, the same cameras as OpenCV c2w [n, 4, 4]): cameras
    on a small arc looking roughly along world −y (an arbitrary frame, so the normalisation has
    work to do), LLFF's [down, right, backwards] columns."""
    rng = np.random.default_rng(seed)
    rows, poses = [], []
    for i in range(n_views):
        yaw = 0.15 * (i / max(n_views - 1, 1) - 0.5) + 0.01 * rng.normal()
        forward = np.array([np.sin(yaw), -np.cos(yaw), 0.05 * rng.normal()])
        forward /= np.linalg.norm(forward)
        down = np.array([0.0, 0.0, -1.0])
        down -= forward * (down @ forward)
        down /= np.linalg.norm(down)
        right = np.cross(down, forward)
        R_cv = np.stack((right, down, forward), axis=1)
        centre = np.array([3.0 + 0.5 * i / n_views, 2.0, 1.0]) + 0.05 * rng.normal(size=3)
        R_llff = np.stack((down, right, -forward), axis=1)  # LLFF's [down, right, backwards]
        matrix = np.concatenate([R_llff, centre[:, None], [[FULL_H], [FULL_W], [FOCAL]]], 1)
        rows.append(np.concatenate([matrix.reshape(-1), [2.0 + 0.1 * i, 9.0]]))
        pose = np.eye(4)
        pose[:3, :3], pose[:3, 3] = R_cv, centre
        poses.append(pose)
    return np.array(rows), np.array(poses)


def write_llff(root: Path, n_views: int = 10, factors=(2,), full: bool = False,
               rows: np.ndarray | None = None) -> tuple[Path, np.ndarray]:
    """An LLFF folder with images_<factor>/ (and images/ when `full`) of n_views PNGs whose
    colour (20 + 10·i, so none is the black background) encodes the view index; returns
    (folder, the OpenCV poses)."""
    root.mkdir(parents=True, exist_ok=True)
    made, poses = llff_rows(n_views)
    np.save(root / "poses_bounds.npy", made if rows is None else rows)
    for factor in ((1,) if full else ()) + tuple(factors):
        folder = root / ("images" if factor == 1 else f"images_{factor}")
        folder.mkdir(exist_ok=True)
        for i in range(n_views):
            pixels = np.full((FULL_H // factor, FULL_W // factor, 3), 20 + 10 * i, np.uint8)
            Image.fromarray(pixels).save(folder / f"IMG_{i:03d}.png")
    return root, poses


def test_the_split_is_every_eighth_view():
    assert llff_split(20, "test").tolist() == [0, 8, 16]
    assert llff_split(20, "train").tolist() == [i for i in range(20) if i % 8]
    assert llff_split(3, "all").tolist() == [0, 1, 2]
    with pytest.raises(UserError, match="val"):
        llff_split(20, "val")


def test_views_intrinsics_and_split(tmp_path):
    root, _ = write_llff(tmp_path / "llff", n_views=10)
    train = load_scene(root, downscale=2)
    test = load_scene(root, downscale=2, split="test")
    assert train.names == [f"IMG_{i:03d}" for i in range(10) if i % 8]
    assert test.names == ["IMG_000", "IMG_008"]
    # the images are the files of those views (colour 20 + 10·i)
    np.testing.assert_allclose(test.images[1, 0, 0], [100 / 255] * 3, atol=1e-6)
    assert train.images.shape == (8, FULL_H // 2, FULL_W // 2, 3)
    # hwf's focal at full size, halved; the principal point at the centre, pixel centres at
    # integers (the file's W/2 − ½)
    np.testing.assert_allclose(train.intrinsics, [[FOCAL / 2, 0, FULL_W / 4 - 0.5],
                                                  [0, FOCAL / 2, FULL_H / 4 - 0.5],
                                                  [0, 0, 1]], rtol=1e-6)
    assert train.scene_model.kind == FORWARD and (train.near, train.far) == (0.0, 1.0)
    np.testing.assert_allclose(train.scene_model.ndc_scale, [2 * 25 / 30, 2 * 25 / 20],
                               rtol=1e-6)
    assert train.progress_views == 1


def test_normalised_frame_and_data_from_world(tmp_path):
    """Mean camera at the origin looking down +z, the nearest bound at 1/0.75, and
    data_from_world taking every pose back to the file's own (LLFF axes converted)."""
    root, file_poses = write_llff(tmp_path / "llff", n_views=10)
    scene = load_llff(root, split="all", downscale=2)
    centres = scene.poses[:, :3, 3]
    np.testing.assert_allclose(centres.mean(axis=0), 0.0, atol=1e-6)
    forward = scene.poses[:, :3, 2].mean(axis=0)
    np.testing.assert_allclose(forward / np.linalg.norm(forward), [0, 0, 1], atol=1e-6)
    assert scene.poses[:, :3, 1].mean(axis=0)[0] == pytest.approx(0.0, abs=1e-6)  # no roll
    nearest = 2.0  # the smallest near bound of llff_rows
    scale = NEAR_PLANE / (NEAR_PLANE_MARGIN * nearest)
    np.testing.assert_allclose(scene.depth_bounds[:, 0].min(), scale * nearest, rtol=1e-6)
    back = pose_to_data_frame(scene.poses, scene.data_from_world)
    np.testing.assert_allclose(back, file_poses, atol=1e-5)


def test_images_resized_when_images_n_is_missing(tmp_path):
    root, _ = write_llff(tmp_path / "llff", n_views=9, factors=(), full=True)
    scene = load_scene(root, downscale=4, split="test")
    assert scene.images.shape == (2, FULL_H // 4, FULL_W // 4, 3)
    np.testing.assert_allclose(scene.images[1], 100 / 255, atol=1e-6)
    np.testing.assert_allclose(scene.intrinsics[0, 0], FOCAL / 4, rtol=1e-6)


def test_fern_reads_as_the_protocol_says(shared_data):
    fern = shared_data / "fern"
    if not fern.is_dir():
        pytest.skip("../shared/data/fern not found")
    test = load_scene(fern, downscale=8, split="test")
    assert test.names == ["image000", "image008", "image016"]
    assert test.images.shape == (3, 378, 504, 3)
    train = load_scene(fern, downscale=8)
    assert train.n_views == 17


@pytest.mark.parametrize("case, words", [
    ("count", ["poses_bounds.npy", "10 rows", "9 images"]),
    ("mixed", ["IMG_003.png", "one size"]),
    ("no folder", ["--downscale 3", "images_3"]),
    ("no images", ["no images/ folder", "--downscale 2"]),
    ("shape", ["poses_bounds.npy", "[N, 17]"]),
    ("bounds", ["view 0", "near < far"]),
    ("size", ["--size", "--downscale"]),
])
def test_bad_inputs_are_one_line(tmp_path, case, words):
    root, _ = write_llff(tmp_path / "llff", n_views=10)
    kwargs = {"downscale": 2}
    if case == "count":
        (root / "images_2" / "IMG_009.png").unlink()
    elif case == "mixed":
        Image.fromarray(np.zeros((7, 9, 3), np.uint8)).save(root / "images_2" / "IMG_003.png")
    elif case == "no folder":
        kwargs = {"downscale": 3}
    elif case == "no images":
        kwargs = {}
    elif case == "shape":
        np.save(root / "poses_bounds.npy", np.zeros((10, 15)))
    elif case == "bounds":
        rows, _ = llff_rows(10)
        rows[0, 15:] = [3.0, 1.0]
        np.save(root / "poses_bounds.npy", rows)
    elif case == "size":
        kwargs = {"size": 16}
    with pytest.raises(UserError) as error:
        load_scene(root, split="all" if case == "mixed" else None, **kwargs)
    message = str(error.value)
    assert "\n" not in message
    for word in words:
        assert word in message, (word, message)


def test_downscale_is_refused_for_other_data():
    with pytest.raises(UserError, match="not an LLFF or COLMAP folder"):
        load_scene("procedural", downscale=2)
    with pytest.raises(UserError, match="--scene forward"):
        load_scene("procedural", scene_model="forward")


def test_scene_object_keeps_the_files_frame_and_no_warp(tmp_path):
    root, file_poses = write_llff(tmp_path / "llff", n_views=10)
    scene = load_scene(root, downscale=2, split="all", scene_model="object")
    assert scene.scene_model is None and scene.data_from_world is None
    np.testing.assert_allclose(scene.poses, file_poses, atol=1e-5)
    assert scene.near == pytest.approx(0.9 * 2.0) and scene.far == pytest.approx(1.1 * 9.0)


def write_transforms(root: Path, poses: np.ndarray, test=(0, 8)) -> Path:
    """A nerfstudio transforms.json of the LLFF fixture's images_2 views (OpenGL axes), with
    train/test file lists."""
    import json

    from export.format.conventions import GL_TO_CV

    frames = [{"file_path": f"images_2/IMG_{i:03d}.png",
               "transform_matrix": (pose @ GL_TO_CV).tolist()} for i, pose in enumerate(poses)]
    names = [frame["file_path"] for frame in frames]
    data = {"fl_x": FOCAL / 2, "fl_y": FOCAL / 2, "w": FULL_W // 2, "h": FULL_H // 2,
            "frames": frames, "test_filenames": [names[i] for i in test],
            "train_filenames": [n for i, n in enumerate(names) if i not in test]}
    (root / "transforms.json").write_text(json.dumps(data))
    return root / "transforms.json"


def test_a_forward_facing_transforms_json_is_a_forward_scene_in_one_frame(tmp_path):
    """A real capture as a transforms.json: the forward scene model, and the same normalised
    frame and NDC camera whichever split is loaded (the frame comes from all its cameras)."""
    root, file_poses = write_llff(tmp_path / "llff", n_views=10)
    path = write_transforms(root, file_poses)
    train = load_scene(path, split="train")
    test = load_scene(path, split="test")
    assert train.scene_model.kind == FORWARD and test.scene_model == train.scene_model
    np.testing.assert_allclose(train.data_from_world, test.data_from_world, atol=1e-9)
    back = pose_to_data_frame(test.poses, test.data_from_world)
    np.testing.assert_allclose(back, file_poses[[0, 8]], atol=1e-5)
    assert train.n_views == 8 and train.progress_views == 1
    boxed = load_scene(path, split="train", scene_model="object")
    assert boxed.scene_model is None
    with pytest.raises(UserError, match="--scale"):
        load_scene(path, split="train", scale=2.0)


@pytest.mark.parametrize("argv, words", [
    (["--downscale", "3"], ["--downscale 3", "images_3"]),
    (["--downscale", "2", "--size", "10"], ["--size", "LLFF"]),
    (["--downscale", "2", "--masks", "MISSING"], ["mask"]),
    (["--downscale", "2", "--split", "val"], ["--split val"]),
])
def test_bad_llff_options_are_one_line_and_write_nothing(tmp_path, capsys, battery, argv,
                                                        words):
    from train import cli

    root, _ = write_llff(tmp_path / "llff", n_views=10)
    argv = [str(tmp_path / "nowhere") if a == "MISSING" else a for a in argv]
    out = tmp_path / "run"
    battery.refused(capsys, lambda: cli.main(["scene", str(root), "--preset", "fast",
                                              "--out", str(out), *argv]), *words)
    assert not out.exists()


def test_an_object_over_a_uniform_background_stays_an_object(tmp_path):
    """Forward-facing cameras over a black background (an object shot from one side): the
    box, not the forward warp, however the cameras point."""
    root, file_poses = write_llff(tmp_path / "llff", n_views=10)
    for image in (root / "images_2").iterdir():
        pixels = np.zeros((FULL_H // 2, FULL_W // 2, 3), np.uint8)
        pixels[5:12, 8:20] = 200  # the object; the rest is the background
        Image.fromarray(pixels).save(image)
    scene = load_scene(write_transforms(root, file_poses), split="train")
    assert scene.scene_model is None


def test_grids_too_large_for_memory_are_refused_with_the_size_that_fits(tmp_path, capsys,
                                                                        battery, monkeypatch):
    """A forward scene's grids have a cell per pixel of its views (full-size phone photos:
    ~83 GiB to train): refused before anything is allocated or written, naming the views'
    size and the option that fits; an unbounded scene's grids do not grow with its views."""
    from train import cli, fit_scene
    from train.presets import PRESETS

    root, file_poses = write_llff(tmp_path / "llff", n_views=10, factors=(1, 2))
    scene = load_scene(root, downscale=1)
    preset = PRESETS["fast"].replace(n_samples=64)
    train_idx, _ = fit_scene.check_split(scene, preset, None)
    config = fit_scene.warped_config(preset, scene, train_idx)
    assert config.resolutions[-1][:2] == pytest.approx((60 * config.half_extent[0],
                                                        40 * config.half_extent[1]), abs=1)
    full = fit_scene.grid_training_bytes(config)
    grids = 2 * sum(np.prod(r) for r in config.resolutions)
    assert grids * fit_scene.GRID_TRAINING_BYTES < full < 3 * grids * fit_scene.GRID_TRAINING_BYTES
    monkeypatch.setattr(fit_scene, "available_memory", lambda: full)
    fit_scene.check_grid_memory(scene, preset)  # fits
    with pytest.raises(UserError, match=r"\(2 processes\)"):
        fit_scene.check_grid_memory(scene, preset, ranks=2)  # a copy each
    monkeypatch.setattr(fit_scene, "available_memory", lambda: full - 1)
    with pytest.raises(UserError, match=r"60×40 views .* 30×20 views \(--downscale 4\) need"):
        fit_scene.check_grid_memory(scene, preset, downscale=2)  # loaded at 2 already
    # the same capture as a transforms.json of its 30×20 views: --size is its option
    halves = load_scene(write_transforms(root, file_poses), split="train")
    train_idx, _ = fit_scene.check_split(halves, preset, None)
    half = fit_scene.grid_training_bytes(fit_scene.warped_config(preset, halves, train_idx))
    monkeypatch.setattr(fit_scene, "available_memory", lambda: half - 1)
    with pytest.raises(UserError, match=r"30×20 views .* 15×10 views \(--size 15\)"):
        fit_scene.check_grid_memory(halves, preset)
    monkeypatch.setattr(fit_scene, "available_memory", lambda: 1000)
    fit_scene.check_grid_memory(load_scene(root, downscale=1, scene_model="unbounded"), preset)

    out = tmp_path / "run"
    battery.refused(capsys, lambda: cli.main(["scene", str(root), "--preset", "fast",
                                              "--downscale", "1", "--iterations", "1",
                                              "--out", str(out)]),
                    str(root), "60×40 views", "GiB are available")
    assert not out.exists()


def test_the_downscale_whose_views_have_a_width(tmp_path):
    root, _ = write_llff(tmp_path / "llff", n_views=2, factors=(2,), full=True)
    assert downscale_for_width(root, FULL_W // 2) == (2, "images_2/")
    assert downscale_for_width(root, FULL_W) == (1, "images/")
    assert downscale_for_width(root, FULL_W // 3) == (3, "images/ resized 3 times")  # 60 // 3
    assert downscale_for_width(root, 25) is None  # 60 // 2 is 30, 60 // 3 is 20: no factor
    only, _ = write_llff(tmp_path / "only", n_views=2, factors=(4,))
    assert downscale_for_width(only, FULL_W // 4) == (4, "images_4/")
    assert downscale_for_width(only, FULL_W // 2) is None  # no images/ to resize


def test_resuming_at_another_downscale_names_the_option(tmp_path, capsys):
    from tests.conftest import refused
    from train.cli import main

    root, _ = write_llff(tmp_path / "llff", n_views=10, factors=(2, 1))
    run = tmp_path / "run"
    assert main(["scene", str(root), "--downscale", "2", "--preset", "fast", "--iterations",
                 "1", "--samples", "8", "--out", str(run), "--quiet"]) == 0
    # the start line says why this scene model (chosen from the cameras, not asked for)
    assert ("scene model forward (the cameras face one way; --scene to choose)"
            in capsys.readouterr().out)
    refused(capsys, lambda: main(["scene", str(root), "--downscale", "1", "--out", str(run),
                                  "--resume", "--quiet"]), "30×20", "--downscale")


def test_the_downscale_of_a_folder_whose_first_image_is_broken_is_left_to_the_loader(tmp_path):
    root, _ = write_llff(tmp_path / "llff", n_views=2, factors=(2,))
    (root / "images_2" / "IMG_000.png").write_bytes(b"not a png")
    assert downscale_for_width(root, FULL_W // 2) is None
    with pytest.raises(UserError, match="IMG_000"):
        load_scene(root, downscale=2, split="test")  # view 0 is a test view


def ring_rows(n_views: int) -> np.ndarray:
    """rows [n, 17] of a poses_bounds.npy whose cameras stand on a circle around the origin
    and look at it (a 360° capture, as mip-NeRF 360's scenes ship in LLFF's format)."""
    rows = []
    for i in range(n_views):
        angle = 2 * np.pi * i / n_views
        centre = 4.0 * np.array([np.cos(angle), np.sin(angle), 0.0])
        forward = -centre / np.linalg.norm(centre)
        down = np.array([0.0, 0.0, -1.0])
        right = np.cross(down, forward)
        R_llff = np.stack((down, right, -forward), axis=1)
        matrix = np.concatenate([R_llff, centre[:, None], [[FULL_H], [FULL_W], [FOCAL]]], 1)
        rows.append(np.concatenate([matrix.reshape(-1), [1.0, 8.0]]))
    return np.array(rows)


def test_a_capture_all_around_in_llff_files_is_unbounded(tmp_path):
    """mip-NeRF 360's captures ship as poses_bounds.npy + images_N/ too: cameras that look all
    around a place are its unbounded scene model, not the forward warp (whose NDC cannot hold
    the views that look back); --scene still overrides."""
    root, _ = write_llff(tmp_path / "ring", n_views=12, rows=ring_rows(12))
    scene = load_scene(root, downscale=2)
    assert scene.scene_model.kind == UNBOUNDED
    assert load_scene(root, downscale=2, scene_model="object").scene_model is None
    # the forward fixture stays forward
    assert load_scene(write_llff(tmp_path / "arc")[0], downscale=2).scene_model.kind == FORWARD


def test_the_forward_warp_refuses_cameras_that_look_back(tmp_path):
    """--scene forward on a capture all around: NDC holds only rays that go forward along the
    mean viewing direction, so a camera looking back is refused by name (it was a grid
    "8e11 GiB" too large to train), with the scene model that fits."""
    root, _ = write_llff(tmp_path / "ring", n_views=12, rows=ring_rows(12))
    with pytest.raises(UserError, match=r"view \d+ looks \d+° away.*--scene unbounded") as error:
        load_scene(root, downscale=2, scene_model="forward")
    assert "\n" not in str(error.value)


def write_nerfstudio(root: Path, n_views: int = 10) -> tuple[Path, np.ndarray]:
    """ns-process-data's layout of the LLFF fixture: transforms.json naming images/ (full
    size, w and h given) and images_2/ copies beside them; each copy is 5 levels brighter than
    its image, so a test sees which was read. Returns (the json, the OpenCV poses)."""
    import json

    from export.format.conventions import GL_TO_CV

    root, poses = write_llff(root, n_views=n_views, factors=(2,), full=True)
    for copy in (root / "images_2").iterdir():
        Image.fromarray(np.asarray(Image.open(copy)) + np.uint8(5)).save(copy)
    (root / "poses_bounds.npy").unlink()  # a transforms.json capture, not an LLFF folder
    frames = [{"file_path": f"images/IMG_{i:03d}.png",
               "transform_matrix": (pose @ GL_TO_CV).tolist()} for i, pose in enumerate(poses)]
    data = {"fl_x": FOCAL, "fl_y": FOCAL, "w": FULL_W, "h": FULL_H, "frames": frames}
    (root / "transforms.json").write_text(json.dumps(data))
    return root / "transforms.json", poses


def test_downscale_reads_a_transforms_json_s_images_n_copies(tmp_path, capsys):
    """--downscale N on a transforms.json reads nerfstudio's images_N/ copy of each image (its
    K the full image's scaled), resizes the image where the copy is missing, and is refused
    beside --size; nerf-train eval picks the copies the model trained on."""
    from tests.conftest import refused
    from train.cli import main

    path, _ = write_nerfstudio(tmp_path / "ns")
    scene = load_scene(path, split="all", downscale=2)
    assert scene.images.shape == (10, FULL_H // 2, FULL_W // 2, 3)
    np.testing.assert_allclose(scene.images[3, 0, 0], [(20 + 30 + 5) / 255] * 3, atol=1e-6)
    full = load_scene(path, split="all")
    K = full.intrinsics.astype(np.float64)
    np.testing.assert_allclose(scene.intrinsics[:2, :2], K[:2, :2] / 2, rtol=1e-6)
    np.testing.assert_allclose(scene.intrinsics[:2, 2], (K[:2, 2] + 0.5) / 2 - 0.5, rtol=1e-6)
    with pytest.raises(UserError, match="--size"):
        load_scene(path, downscale=2, size=15)

    run = tmp_path / "run"
    assert main(["scene", str(path), "--downscale", "2", "--preset", "fast", "--iterations",
                 "1", "--samples", "8", "--out", str(run), "--quiet"]) == 0
    capsys.readouterr()
    out = tmp_path / "eval"
    assert main(["eval", str(run / "checkpoint.pt"), str(path), "--out", str(out)]) == 0
    assert "note: --downscale 2: images_2/ holds the 30-pixel-wide" in capsys.readouterr().out

    bad = tmp_path / "ns" / "images_2" / "IMG_004.png"
    Image.fromarray(np.zeros((12, 15, 3), np.uint8)).save(bad)  # 15×12: not 3:2
    refused(capsys, lambda: main(["scene", str(path), "--downscale", "2", "--out",
                                  str(tmp_path / "no"), "--quiet"]), str(bad), "aspect ratio")
    shutil.rmtree(tmp_path / "ns" / "images_2")  # no copies: the images resized twice
    resized = load_scene(path, split="all", downscale=2)
    np.testing.assert_allclose(resized.images[3, 0, 0], [(20 + 30) / 255] * 3, atol=1e-6)
    np.testing.assert_allclose(resized.intrinsics, scene.intrinsics, rtol=1e-6)  # the same K


def test_cameras_that_face_one_way_but_see_behind_it_are_not_forward(tmp_path):
    """A fan of cameras within a few degrees of each other whose lenses see ~174° (an
    undistorted fisheye's pinhole): some of their rays go back along the mean direction, which
    NDC cannot hold, so the capture is unbounded rather than refused by its own choice."""
    rows, _ = llff_rows(10)
    rows[:, 14] = 2.0  # hwf's focal: 2 px for 60 px wide views
    root, _ = write_llff(tmp_path / "wide", n_views=10, rows=rows)
    assert load_scene(root, downscale=2).scene_model.kind == UNBOUNDED
    with pytest.raises(UserError, match="--scene unbounded"):
        load_scene(root, downscale=2, scene_model="forward")

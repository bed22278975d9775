"""The unbounded scene model (export/format/scene_model.py, its torch home train/scene_model.py):
the contraction and its inverse, the sample placement, the two homes agreeing, the per-cell
occupancy threshold, the normalisation rule, and the loaders choosing it for a 360° capture of
a place (the rendered room, train/room.py) but not for an object over a uniform background."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from export.format.errors import UserError
from export.format.scene_model import (UNBOUNDED, UNBOUNDED_FAR, UNBOUNDED_NEAR, SceneModel,
                                       contract, from_sample_space, step_scale,
                                       to_sample_space, unbounded_normalisation, uncontract)
from train import scene_model as torch_home
from train.data import load_scene
from train.fast import FastConfig, FastField
from train.room import orbit_poses, room_transforms

MODEL = SceneModel(UNBOUNDED)


def random_points(n: int = 2000, seed: int = 0) -> np.ndarray:
    """Points inside and far outside the unit cube (log-uniform distances up to 1e4)."""
    rng = np.random.default_rng(seed)
    directions = rng.normal(size=(n, 3))
    directions /= np.abs(directions).max(axis=1, keepdims=True)
    return directions * 10.0 ** rng.uniform(-2, 4, (n, 1))


def test_the_contraction_is_the_identity_inside_and_fills_the_cube_outside():
    points = random_points()
    contracted = contract(points)
    r = np.abs(points).max(axis=1)
    inside = r <= 1.0
    np.testing.assert_array_equal(contracted[inside], points[inside])
    rc = np.abs(contracted).max(axis=1)
    np.testing.assert_allclose(rc[~inside], 2.0 - 1.0 / r[~inside], rtol=1e-12)
    assert rc.max() < 2.0
    # a point's direction from the origin is kept
    cosine = (contracted * points).sum(1) / np.linalg.norm(contracted, axis=1) / \
        np.linalg.norm(points, axis=1)
    np.testing.assert_allclose(cosine, 1.0, rtol=1e-12)


def test_uncontract_inverts_contract():
    points = random_points(seed=1)
    np.testing.assert_allclose(uncontract(contract(points)), points, rtol=1e-9, atol=1e-12)
    assert MODEL.unwarp_points(MODEL.warp_points(points)) == pytest.approx(points, rel=1e-9)


def test_numpy_and_torch_contractions_agree_to_the_bit():
    points = random_points(seed=2).astype(np.float32)
    ours = torch_home.contract(torch.tensor(points)).numpy()
    np.testing.assert_array_equal(ours, contract(points).astype(np.float32))
    np.testing.assert_array_equal(MODEL.warp_samples(points), ours)


def test_samples_are_uniform_in_s_and_reach_far_away():
    """Depths: uniform in t up to 1, in disparity beyond; as many samples out to infinity as
    in the unit region; the numpy and torch homes give the same float32 depths."""
    n = 64
    depths = MODEL.sample_depths(n, UNBOUNDED_NEAR, UNBOUNDED_FAR)
    s = to_sample_space(depths.astype(np.float64))
    np.testing.assert_allclose(np.diff(s), np.diff(s)[0], rtol=1e-5)
    np.testing.assert_allclose(from_sample_space(to_sample_space([0.3, 1.0, 7.0])),
                               [0.3, 1.0, 7.0], rtol=1e-12)
    inside = int((depths <= 1.0).sum())
    assert abs(inside - (n - inside)) <= 2 and depths[-1] > 30.0
    origins = torch.zeros(5, 3)
    directions = torch.tensor(np.random.default_rng(3).normal(size=(5, 3)), dtype=torch.float32)
    points, t, s_torch = torch_home.sample_along_rays(MODEL, origins, directions,
                                                      UNBOUNDED_NEAR, UNBOUNDED_FAR, n)
    np.testing.assert_array_equal(t[0].numpy(), depths)
    world = directions[:, None, :] * t[..., None]
    np.testing.assert_array_equal(points.numpy(), MODEL.warp_samples(world.numpy()))
    # jittered: one sample within each bin of s, never beyond far
    _, t_jitter, s_jitter = torch_home.sample_along_rays(
        MODEL, origins, directions, UNBOUNDED_NEAR, UNBOUNDED_FAR, n, perturb=True,
        generator=torch.Generator().manual_seed(0))
    width = MODEL.sample_spacing(n, UNBOUNDED_NEAR, UNBOUNDED_FAR)
    offset = (s_jitter.double().numpy() - s.astype(np.float64)) / width
    assert offset.min() >= -1e-4 and offset.max() <= 1 + 1e-4
    assert float(t_jitter.max()) <= UNBOUNDED_FAR


def test_the_occupancy_threshold_falls_with_the_world_length_of_a_step():
    """A cell beyond the unit cube is crossed by longer world steps: its threshold density is
    step_scale times lower; inside, alpha / the bin width of s."""
    field = FastField(FastConfig(center=(0, 0, 0), radius=2.0, resolutions=(4,),
                                 occupancy_resolution=8))
    threshold = torch_home.occupancy_threshold(MODEL, field, 0.01, UNBOUNDED_NEAR,
                                               UNBOUNDED_FAR, 64)
    spacing = MODEL.sample_spacing(64, UNBOUNDED_NEAR, UNBOUNDED_FAR)
    assert threshold.shape == (8, 8, 8)
    np.testing.assert_allclose(float(threshold[3, 4, 4]), 0.01 / spacing, rtol=1e-6)  # centre
    corner = np.array([[1.75, 1.75, 1.75]])  # the outermost cell's centre
    np.testing.assert_allclose(float(threshold[7, 7, 7]),
                               0.01 / (spacing * step_scale(corner)[0]), rtol=1e-6)
    assert step_scale(corner)[0] == pytest.approx(16.0)
    torch_scale = torch_home.step_scale(torch.tensor(corner))
    np.testing.assert_allclose(torch_scale.numpy(), step_scale(corner), rtol=1e-12)
    # an object scene keeps its one number
    assert torch_home.occupancy_threshold(None, field, 0.01, 2.0, 6.0, 64) == \
        pytest.approx(0.01 / (4.0 / 64))
    before = field.update_occupancy(threshold)  # a per-cell threshold is accepted
    assert 0.0 < before <= 1.0


def test_the_normalisation_centres_the_look_at_point_with_z_up_and_the_cameras_in_the_ball():
    poses = orbit_poses(12)
    poses[:, :3, 3] = poses[:, :3, 3] * 3.0 + [10.0, -4.0, 2.0]  # a frame of another scale
    world_from_data, scale = unbounded_normalisation(poses)
    rotation = world_from_data[:3, :3] / scale
    np.testing.assert_allclose(rotation @ rotation.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(rotation) == pytest.approx(1.0)
    centres = poses[:, :3, 3] @ world_from_data[:3, :3].T + world_from_data[:3, 3]
    assert np.linalg.norm(centres, axis=1).max() == pytest.approx(1.0)
    # the cameras look at the pillar's centre, height 0.9 (ring at 1.3 ± 0.15, radius 1.3·3)
    target = world_from_data @ np.array([10.0, -4.0, 2.0 + 0.9 * 3.0, 1.0])
    np.testing.assert_allclose(target[:3], 0.0, atol=0.05)
    up = rotation @ np.array([0.0, 0.0, 1.0])  # the data's up is the model's +z
    np.testing.assert_allclose(up, [0.0, 0.0, 1.0], atol=1e-3)
    flipped = np.stack([poses[0], poses[0]])
    flipped[1, :3, 1] *= -1.0  # one camera upside down against the other: no mean up
    with pytest.raises(UserError, match="up directions"):
        unbounded_normalisation(flipped)


def test_a_360_capture_of_a_place_is_unbounded_and_an_object_is_not(tmp_path):
    path = room_transforms(tmp_path / "room", views=9, width=40, height=30)
    scene = load_scene(path)
    assert scene.scene_model == MODEL
    assert (scene.near, scene.far) == (UNBOUNDED_NEAR, UNBOUNDED_FAR)
    assert scene.n_views == 7  # the train list: every view of 9 but 0 and 8
    assert np.linalg.norm(scene.poses[:, :3, 3], axis=1).max() <= 1.0 + 1e-6
    test = load_scene(path, split="test")
    assert test.names == ["images/view_00", "images/view_08"]
    np.testing.assert_allclose(test.data_from_world, scene.data_from_world)  # one frame
    assert load_scene(path, scene_model="object").scene_model is None
    # the same capture over a uniform background (the views mostly black) is an object
    document = json.loads(path.read_text())
    from PIL import Image
    for frame in document["frames"]:
        image = tmp_path / "room" / frame["file_path"]
        pixels = np.asarray(Image.open(image)).copy()
        pixels[:, : 3 * pixels.shape[1] // 4] = 0
        Image.fromarray(pixels).save(image)
    assert load_scene(path).scene_model is None


def test_the_scene_model_names_itself_in_files():
    assert MODEL.to_dict() == {"kind": "unbounded"}
    assert SceneModel.from_dict({"kind": "unbounded"}) == MODEL
    assert MODEL.sample_range == (UNBOUNDED_NEAR, UNBOUNDED_FAR)
    assert MODEL.warped and MODEL.contracted and not SceneModel().contracted
    origins = np.zeros((3, 3), np.float32)
    directions = np.eye(3, dtype=np.float32)
    o, d, seen = MODEL.warp_rays(origins, directions)  # rays stay the world's
    assert o is not None and np.array_equal(d, directions) and np.array_equal(seen, directions)


def test_masks_on_a_warped_scene_do_not_carve_its_cells_as_world_points(tmp_path, capsys):
    """The visual hull projects occupancy cells through the cameras as world points: an
    unbounded (contracted) scene's are not, so with masks its grid must not be carved (it
    was: every cell outside the cameras' frusta in world terms was cleared for good)."""
    from PIL import Image

    from train import cli as train_cli
    from train.checkpoint import load_checkpoint

    path = room_transforms(tmp_path / "room", views=9, width=32, height=24)
    masks = tmp_path / "masks" / "images"
    masks.mkdir(parents=True)
    for i in range(9):
        mask = np.full((24, 32), 255, np.uint8)
        mask[:, :4] = 0  # a strip of every view masked out: alpha, so the hull would carve
        Image.fromarray(mask).save(masks / f"view_{i:02d}.png")
    run = tmp_path / "run"
    assert train_cli.main(["scene", str(path), "--scene", "unbounded", "--masks",
                           str(tmp_path / "masks"), "--preset", "fast", "--iterations", "2",
                           "--eval-every", "2", "--samples", "16", "--out", str(run),
                           "--quiet"]) == 0
    assert "visual hull" not in capsys.readouterr().out
    occupancy = load_checkpoint(run / "checkpoint.pt")["state_dict"]["occupancy"]
    assert bool(occupancy.all())  # nothing carved before the first density update (step 64)


def test_cameras_that_look_one_way_are_centred_on_their_mean():
    """Nearly parallel optical axes meet nowhere (a least-squares point would fly off and squash
    the scale): the origin is then the cameras' mean centre."""
    poses = np.tile(np.eye(4), (5, 1, 1))
    poses[:, 0, 3] = np.linspace(-1.0, 1.0, 5)  # side by side, all looking down +z
    c, s = np.cos(1e-4), np.sin(1e-4)
    poses[4, :3, :3] = [[c, 0, -s], [0, 1, 0], [s, 0, c]]  # one a hair inwards: they would
    # "meet" 2e4 ahead, and that point would be the centre
    world_from_data, scale = unbounded_normalisation(poses)
    assert scale == pytest.approx(1.0)  # the farthest camera at 1 from the mean centre
    np.testing.assert_allclose(world_from_data[:3, 3], 0.0, atol=1e-12)

import numpy as np
import pytest

from export.format.errors import UserError
from export.format.posefile import check_rigid, read_poses_file


def test_reads_poses_images_and_intrinsics(tmp_path):
    poses = np.tile(np.eye(4, dtype=np.float64)[:3], (2, 1, 1))  # [2, 3, 4]: padded to 4×4
    images = np.full((2, 3, 5, 4), 51, np.uint8)  # uint8 RGBA 0.2, alpha 0.2
    K = np.array([[10.0, 0, 2.5], [0, 10.0, 1.5], [0, 0, 1]])
    np.savez(tmp_path / "p.npz", poses=poses, images=images, intrinsics=K)
    out = read_poses_file(tmp_path / "p.npz")
    assert out["poses"].shape == (2, 4, 4) and out["poses"].dtype == np.float32
    np.testing.assert_array_equal(out["poses"][:, 3], [[0, 0, 0, 1]] * 2)
    assert out["images"].shape == (2, 3, 5, 3)
    # straight alpha over the background, as the scene loader composites: 0.2·0.2 + 0.8·bg
    np.testing.assert_allclose(out["images"], 0.04, atol=1e-7, rtol=0)
    white = read_poses_file(tmp_path / "p.npz", background=(1.0, 1.0, 1.0))
    np.testing.assert_allclose(white["images"], 0.84, atol=1e-6, rtol=0)
    # the file's principal point (cx = W/2 = 2.5: the image's centre, pixel u covering
    # [u, u + 1)) moves to pixel centres at integers, exactly as the scene loaders do
    np.testing.assert_allclose(out["intrinsics"], [[10, 0, 2], [0, 10, 1], [0, 0, 1]],
                               atol=1e-7, rtol=0)


def test_poses_file_and_scene_loader_agree_on_the_camera(tmp_path):
    from train.data import load_scene

    K = np.array([[10.0, 0, 2.0], [0, 10.0, 2.0], [0, 0, 1]], np.float32)
    np.savez(tmp_path / "c.npz", images=np.zeros((1, 4, 4, 3), np.float32),
             poses=np.eye(4, dtype=np.float32)[None], intrinsics=K)
    np.testing.assert_allclose(read_poses_file(tmp_path / "c.npz")["intrinsics"],
                               load_scene(tmp_path / "c.npz").intrinsics, atol=0, rtol=0)


def test_poses_only(tmp_path):
    np.savez(tmp_path / "p.npz", poses=np.eye(4)[None])
    assert set(read_poses_file(tmp_path / "p.npz")) == {"poses"}


@pytest.mark.parametrize("arrays,message", [
    ({"images": np.zeros((1, 2, 2, 3))}, "no 'poses' array"),
    ({"poses": np.zeros((2, 4))}, "poses must be [N, 4, 4]"),
    ({"poses": np.full((1, 4, 4), np.nan)}, "NaN"),
    ({"poses": np.eye(4)[None], "images": np.zeros((2, 2, 2, 3))}, "1 poses for 2 images"),
    ({"poses": np.eye(4)[None], "intrinsics": np.eye(2)}, "intrinsics must be a 3x3"),
    # what the scene loader refused and the poses reader let through (one reader now)
    ({"poses": 2 * np.eye(4)[None]}, "not a rigid camera-to-world transform"),
    ({"poses": np.eye(4)[None], "intrinsics": -np.eye(3)}, "fx, fy > 0"),
    ({"poses": np.eye(4)[None], "images": np.full((1, 2, 2, 3), np.nan)}, "NaN"),
])
def test_bad_files(tmp_path, arrays, message):
    np.savez(tmp_path / "bad.npz", **arrays)
    with pytest.raises(UserError, match="bad.npz") as info:
        read_poses_file(tmp_path / "bad.npz")
    assert message in str(info.value)


def test_check_rigid_names_the_first_bad_pose_of_a_stack_or_the_one_pose():
    """The one rigidity test: the posefile readers and the viewer's camera-path files."""
    turn = np.eye(4)
    turn[:3, :3] = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]
    poses = np.stack([np.eye(4), turn, np.eye(4)])
    assert check_rigid("ok.npz", poses) is poses
    poses[2, 0, 1] = 0.5  # a shear
    with pytest.raises(UserError, match=r"^s.npz: pose 2 is not a rigid camera-to-world "
                                        r"transform \(\|RᵀR − I\| = 0.5"):
        check_rigid("s.npz", poses)
    mirror = np.diag([1.0, 1.0, -1.0, 1.0])
    with pytest.raises(UserError, match=r"^path.json: frame 0: not a rigid .*det R = -1"):
        check_rigid("path.json: frame 0", mirror)
    projective = np.eye(4)
    projective[3, 2] = 0.1
    with pytest.raises(UserError, match=r"bottom row \[0.0, 0.0, 0.1, 1.0\]"):
        check_rigid("p", projective)


def test_missing_and_not_a_zip(tmp_path):
    with pytest.raises(UserError, match="no such file"):
        read_poses_file(tmp_path / "missing.npz")
    (tmp_path / "t.npz").write_text("hello")
    with pytest.raises(UserError, match="not an npz archive"):
        read_poses_file(tmp_path / "t.npz")


def test_render_camera_rescales_the_training_camera_to_the_files_images():
    """The torch and ONNX renderers of a poses file share this rule; before it they disagreed
    when the file's images had another size and no intrinsics (render.py kept the training K)."""
    from export.format.conventions import scale_intrinsics
    from export.format.posefile import render_camera

    K = np.array([[50.0, 0, 49.5], [0, 50.0, 49.5], [0, 0, 1]])
    data = {"poses": np.eye(4)[None], "images": np.zeros((1, 50, 50, 3), np.float32)}
    K2, hw = render_camera(data, K, (100, 100))
    assert hw == (50, 50)
    np.testing.assert_allclose(K2, scale_intrinsics(K, (100, 100), (50, 50)), atol=0, rtol=0)
    np.testing.assert_allclose(K2[0], [25.0, 0, 24.5], atol=1e-12, rtol=0)
    K3, hw = render_camera({"poses": np.eye(4)[None]}, K, (100, 100))  # no images: training size
    assert hw == (100, 100)
    np.testing.assert_allclose(K3, K, atol=0, rtol=0)
    data["intrinsics"] = np.eye(3)  # the file's own K wins
    np.testing.assert_array_equal(render_camera(data, K, (100, 100))[0], np.eye(3))

import numpy as np
import pytest

from export.files import UserError
from export.posefile import read_poses_file


def test_reads_poses_images_and_intrinsics(tmp_path):
    poses = np.tile(np.eye(4, dtype=np.float64)[:3], (2, 1, 1))  # [2, 3, 4]: padded to 4×4
    images = np.full((2, 3, 5, 4), 51, np.uint8)  # uint8 RGBA: scaled, alpha dropped
    K = np.array([[10.0, 0, 2.5], [0, 10.0, 1.5], [0, 0, 1]])
    np.savez(tmp_path / "p.npz", poses=poses, images=images, intrinsics=K)
    out = read_poses_file(tmp_path / "p.npz")
    assert out["poses"].shape == (2, 4, 4) and out["poses"].dtype == np.float32
    np.testing.assert_array_equal(out["poses"][:, 3], [[0, 0, 0, 1]] * 2)
    assert out["images"].shape == (2, 3, 5, 3)
    np.testing.assert_allclose(out["images"], 0.2, atol=1e-7, rtol=0)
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
    ({"poses": np.zeros((2, 4))}, "'poses' must be [N, 4, 4]"),
    ({"poses": np.full((1, 4, 4), np.nan)}, "NaN"),
    ({"poses": np.eye(4)[None], "images": np.zeros((2, 2, 2, 3))}, "matching poses"),
    ({"poses": np.eye(4)[None], "intrinsics": np.eye(2)}, "'intrinsics'"),
])
def test_bad_files(tmp_path, arrays, message):
    np.savez(tmp_path / "bad.npz", **arrays)
    with pytest.raises(UserError, match="bad.npz") as info:
        read_poses_file(tmp_path / "bad.npz")
    assert message in str(info.value)


def test_missing_and_not_a_zip(tmp_path):
    with pytest.raises(UserError, match="no such poses file"):
        read_poses_file(tmp_path / "missing.npz")
    (tmp_path / "t.npz").write_text("hello")
    with pytest.raises(UserError, match="not a readable .npz"):
        read_poses_file(tmp_path / "t.npz")

import matplotlib.figure
import numpy as np
import torch

from train.rays import get_rays, plot_all_poses

K = torch.tensor([[100.0, 0.0, 20.0], [0.0, 80.0, 15.0], [0.0, 0.0, 1.0]])


def test_identity_camera_hand_worked():
    origins, dirs = get_rays(30, 40, K, torch.eye(4))
    assert origins.shape == dirs.shape == (30, 40, 3)
    # pixel (u=cx, v=cy) = (20, 15) looks down the optical axis
    torch.testing.assert_close(dirs[15, 20], torch.tensor([0.0, 0.0, 1.0]), atol=1e-7, rtol=0)
    # corners: ((u − cx)/fx, (v − cy)/fy, 1)
    torch.testing.assert_close(dirs[0, 0], torch.tensor([-0.2, -15 / 80, 1.0]), atol=1e-7, rtol=0)
    torch.testing.assert_close(dirs[29, 39], torch.tensor([19 / 100, 14 / 80, 1.0]),
                               atol=1e-7, rtol=0)
    assert torch.count_nonzero(origins) == 0


def test_rotated_translated_camera():
    # camera at (1, 2, 3) rotated 90° about z: camera x -> world y, camera y -> world −x
    c2w = torch.eye(4)
    c2w[:3, :3] = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    c2w[:3, 3] = torch.tensor([1.0, 2.0, 3.0])
    origins, dirs = get_rays(30, 40, K, c2w)
    assert torch.equal(origins, torch.tensor([1.0, 2.0, 3.0]).expand(30, 40, 3))
    # corner (0, 0): camera (−0.2, −0.1875, 1) -> world (0.1875, −0.2, 1)
    torch.testing.assert_close(dirs[0, 0], torch.tensor([0.1875, -0.2, 1.0]), atol=1e-7, rtol=0)
    assert dirs.shape == (30, 40, 3)


def test_plot_all_poses_one_arrow_per_camera():
    poses = np.stack([np.eye(4, dtype=np.float32)] * 3)
    for i, p in enumerate(poses):
        p[:3, 3] = (i, 0, 1)
    fig = plot_all_poses(poses, K.numpy(), 30, 40)
    assert isinstance(fig, matplotlib.figure.Figure)
    fig.canvas.draw()  # 3D collections project their segments at draw time
    ax = fig.axes[0]
    quiver = [c for c in ax.collections if type(c).__name__ == "Line3DCollection"]
    assert len(quiver) == 1 and len(quiver[0].get_segments()) == 3 * 3  # shaft + two head strokes per arrow

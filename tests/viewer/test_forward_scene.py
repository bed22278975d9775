"""A forward-facing (NDC) scene through every renderer: the torch reference (train.render),
the exported graph in the viewer's headless pipeline (numpy warp, occupancy skipping, the GLSL
compositor) and the parity check of `nerf-export --check` agree on its warped rays."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from export.format.occupancy import OccupancyGrid
from export.format.runtime import open_model
from export.format.scene_model import forward_normalisation, forward_scene_model
from export.onnx_export import export_checkpoint
from export.parity import check_parity, parity_inputs
from train.checkpoint import save_checkpoint
from train.fast import FastConfig, FastField
from train.render import render_view
from train.scene_model import warped_box
from viewer.headless import HeadlessRenderer
from viewer.pipeline import RenderSettings

H, W, SAMPLES = 18, 24, 32
RENDER_ATOL = 1e-4  # per pixel, rgb / depth / opacity, rtol 0 (as tests/viewer/test_headless)


def forward_cameras(n: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """(poses [n, 4, 4] in the normalised forward frame, K): cameras side by side looking +z."""
    K = np.array([[20.0, 0, W / 2 - 0.5], [0, 20.0, H / 2 - 0.5], [0, 0, 1]])
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, 0, 3] = np.linspace(-0.2, 0.2, n)
    poses[:, 1, 3] = np.linspace(0.05, -0.05, n)
    world_from_data, _ = forward_normalisation(poses, [1.4] * n)
    return poses, K


def slab_field(scene_model, poses, K, height: int, width: int,
               resolutions=(4, (8, 6, 5))) -> FastField:
    """A random fast field over the NDC box of these cameras (seed 0), its occupancy grid
    carved to a slab: nothing in the nearest third of NDC z, so skipping has work to do."""
    center, half = warped_box(scene_model, poses, np.stack([K] * len(poses)), height, width,
                              0.0, 1.0)
    torch.manual_seed(0)
    field = FastField(FastConfig(center=center, radius=half, resolutions=resolutions,
                                 occupancy_resolution=16))
    with torch.no_grad():
        for grid in field.grids:
            grid.normal_(0.0, 1.5)
        field.occupancy[:, :, :5] = False
    return field


@pytest.fixture(scope="module")
def forward_model(tmp_path_factory) -> dict:
    """A random fast field over the NDC box of forward_cameras, its occupancy grid carved to
    a slab (so skipping has work to do), saved and exported."""
    folder = tmp_path_factory.mktemp("forward")
    poses, K = forward_cameras()
    scene_model = forward_scene_model(K, H, W)
    field = slab_field(scene_model, poses, K, H, W)
    render_config = {"near": 0.0, "far": 1.0, "n_samples": SAMPLES, "height": H, "width": W,
                     "intrinsics": K.tolist(), "poses": poses.tolist(),
                     "scene_center": [0.0, 0.0, 2.0], "scene_radius": 2.0,
                     "background": [0.0, 0.0, 0.0], "scene_model": scene_model.to_dict()}
    save_checkpoint(folder / "forward.pt", kind="fast", model=field,
                    render_config=render_config, iteration=0)
    export_checkpoint(folder / "forward.pt", folder / "forward.onnx")
    return {"onnx": folder / "forward.onnx", "field": field, "scene_model": scene_model,
            "poses": poses, "K": K}


def test_metadata_records_the_scene_model(forward_model):
    model = open_model(forward_model["onnx"])
    assert model.metadata["scene_model"] == forward_model["scene_model"].to_dict()


def test_onnx_parity_on_warped_rays(forward_model):
    """`nerf-export --check` compares torch and onnxruntime where the network is asked: on
    the training camera's rays in NDC (inside the field's box), seen with world directions."""
    model = open_model(forward_model["onnx"])
    rows = check_parity(forward_model["field"], model)
    assert rows and all(row.ok for row in rows), rows
    inputs = parity_inputs(model.metadata)
    rays = next(v for k, v in inputs.items() if k.startswith("pose 0 rays"))
    field = forward_model["field"]
    x = field.normalise(torch.tensor(rays["points"], dtype=torch.float32))
    assert float(x.abs().max()) <= 1.0 + 1e-5  # in the field's box
    np.testing.assert_allclose(rays["points"][::SAMPLES, 2], -1.0, atol=1e-6)  # NDC near plane
    assert float(rays["directions"][:, 2].min()) > 0  # the camera's own (world) directions


@pytest.mark.gl
@pytest.mark.parametrize("view", [0, "between"])
def test_headless_frame_matches_the_torch_reference(forward_model, gl_ctx, view):
    """The viewer's numpy warp, skipping and GLSL compositing vs render_view with the torch
    warp: a training camera and one between two of them, slightly turned."""
    poses = forward_model["poses"]
    pose = poses[0].copy()
    if view == "between":
        pose = poses[1].copy()
        pose[:3, 3] = 0.5 * (poses[1, :3, 3] + poses[2, :3, 3])
        angle = np.radians(4.0)
        pose[:3, :3] = np.array([[np.cos(angle), 0, np.sin(angle)], [0, 1, 0],
                                 [-np.sin(angle), 0, np.cos(angle)]])
    K = forward_model["K"]
    reference = render_view(forward_model["field"], pose, K, H, W, 0.0, 1.0, SAMPLES,
                            scene_model=forward_model["scene_model"])
    assert float(reference.opacity.max()) > 0.3  # the field is visible, not empty
    renderer = HeadlessRenderer(open_model(forward_model["onnx"]), RenderSettings(), ctx=gl_ctx)
    try:
        frame = renderer.render(pose, H, W, K)
    finally:
        renderer.close()
    np.testing.assert_allclose(frame.rgb, reference.rgb.numpy(), rtol=0, atol=RENDER_ATOL)
    np.testing.assert_allclose(frame.opacity, reference.opacity.numpy(), rtol=0,
                               atol=RENDER_ATOL)
    np.testing.assert_allclose(frame.depth, reference.depth.numpy(), rtol=0, atol=RENDER_ATOL)


@pytest.mark.gl
def test_an_llff_folder_trains_exports_scores_and_renders_from_its_cameras(tmp_path, capsys):
    """End to end on a hand-made LLFF folder: `nerf-train scene` (forward scene model, train
    split), `nerf-export`, `nerf-train eval` of the checkpoint and of the ONNX file on the test
    split (the same scores), and the cameras.npz eval writes, in the capture's own frame,
    rendered by `nerf-view --headless --poses` to the same PSNR."""
    import json

    from tests.train.test_llff import write_llff
    from train import cli as train_cli

    root, _ = write_llff(tmp_path / "capture", n_views=10, factors=(2,))
    run = tmp_path / "run"
    assert train_cli.main(["scene", str(root), "--downscale", "2", "--preset", "fast",
                           "--iterations", "30", "--eval-every", "30", "--out", str(run),
                           "--quiet"]) == 0
    printed = capsys.readouterr().out
    assert "scene model forward" in printed
    checkpoint = json.loads((run / "metrics.json").read_text())
    assert checkpoint["holdout"] == [4]  # one of the 8 training views: the middle one
    exported_scores_agree(run, root, tmp_path, capsys, ["--downscale", "2"])


def exported_scores_agree(run: Path, data: Path, tmp_path: Path, capsys, eval_args=()):
    """After training into `run`: `nerf-export`, `nerf-train eval` of the checkpoint and of
    the ONNX file on the test split (2 views: 0 and 8) score the same, and the cameras.npz
    eval writes, in the capture's own frame, rendered by `nerf-view --headless --poses`
    score the same PSNR."""
    import json
    import re

    from export import cli as export_cli
    from train import cli as train_cli
    from viewer import cli as view_cli

    assert export_cli.main([str(run / "checkpoint.pt"), "-o", str(run / "model.onnx")]) == 0
    scores = {}
    for name, model in (("pt", run / "checkpoint.pt"), ("onnx", run / "model.onnx")):
        assert train_cli.main(["eval", str(model), str(data), *eval_args, "--out",
                               str(tmp_path / f"eval_{name}"), "--quiet"]) == 0
        scores[name] = json.loads((tmp_path / f"eval_{name}" / "metrics.json").read_text())
    assert scores["pt"]["split"] == "test" and len(scores["pt"]["per_view"]) == 2  # 0, 8
    assert scores["onnx"]["psnr"] == pytest.approx(scores["pt"]["psnr"], abs=0.01)
    capsys.readouterr()
    cameras = tmp_path / "eval_onnx" / "cameras.npz"
    assert view_cli.main([str(run / "model.onnx"), "--headless", "--poses", str(cameras),
                          "--out", str(tmp_path / "views.npz")]) == 0
    mean = re.search(r"mean PSNR ([\d.]+) dB", capsys.readouterr().out)
    assert mean and float(mean.group(1)) == pytest.approx(scores["onnx"]["psnr"], abs=0.01)


def test_a_mesh_of_the_exported_forward_field_lies_in_its_ndc_box(forward_model, tmp_path,
                                                                   capsys, battery):
    """`nerf-export --mesh` of the real exported graph of a forward field (it was refused):
    its vertices come back in the world, in front of the near plane, and warp into the box
    the field fills. This random field turns no ray half opaque: the auto threshold has
    nothing to calibrate against and says so in one line."""
    import plyfile

    from export import cli as export_cli
    from export import mesh

    model = open_model(forward_model["onnx"])
    scene_model = forward_model["scene_model"]
    out = tmp_path / "m.ply"
    battery.refused(capsys, lambda: export_cli.main([str(forward_model["onnx"]), "--mesh",
                                                     str(out)]),
                    "--threshold auto: no ray of the model's 4 training views turns 50 % opaque")
    assert not out.exists()
    box = mesh.scene_box(model.metadata, OccupancyGrid.from_metadata(model.metadata))
    sigma = mesh.evaluate_sigma(model.run, box, 24).sigma
    level = f"{np.quantile(sigma[sigma > 0], 0.5):.6g}"  # a level inside the σ range
    assert export_cli.main([str(forward_model["onnx"]), "--mesh", str(out), "--resolution",
                            "24", "--threshold", level, "--keep-unseen"]) == 0
    vertex = plyfile.PlyData.read(str(out))["vertex"]
    world = np.stack([vertex[k] for k in "xyz"], axis=1).astype(np.float64)
    assert len(world) > 100 and world[:, 2].min() >= scene_model.near_plane - 1e-6
    warped = scene_model.warp_points(world)
    spacing = float((box.upper - box.lower).max()) / 23
    assert (warped >= box.lower - spacing).all() and (warped <= box.upper + spacing).all()


def test_the_window_orbit_of_a_forward_model_pivots_at_the_focus_and_stays_near(forward_model):
    from viewer.pipeline import orbit_camera

    metadata = open_model(forward_model["onnx"]).metadata
    camera = orbit_camera(metadata)
    np.testing.assert_allclose(camera.target, metadata["scene_center"])
    np.testing.assert_allclose(camera.eye(), forward_model["poses"][0][:3, 3], atol=1e-9)
    assert camera.max_swing is not None and camera.max_swing < 45.0
    camera.rotate(5000.0, 5000.0)
    camera.zoom(-100)
    assert camera.radius == pytest.approx(2.0 * np.linalg.norm(
        forward_model["poses"][0][:3, 3] - metadata["scene_center"]))
    eye = camera.eye() - np.asarray(metadata["scene_center"])
    first = forward_model["poses"][0][:3, 3] - np.asarray(metadata["scene_center"])
    angle = np.degrees(np.arccos(eye @ first / np.linalg.norm(eye) / np.linalg.norm(first)))
    assert angle <= np.sqrt(2) * camera.max_swing + 1e-6

"""An unbounded (contracted) scene through every renderer: the torch reference (train.render),
the exported graph in the viewer's headless pipeline (numpy sample placement and contraction,
occupancy skipping in the contracted cube, the GLSL compositor) and `nerf-export --check`
agree; a 360° capture trains, exports, scores and renders end to end; the window orbits it."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from export.format.runtime import open_model
from export.format.scene_model import UNBOUNDED, UNBOUNDED_FAR, UNBOUNDED_NEAR, SceneModel
from export.onnx_export import export_checkpoint
from export.parity import check_parity, parity_inputs
from train.checkpoint import save_checkpoint
from train.fast import FastConfig, FastField
from train.render import render_view
from train.room import orbit_poses
from viewer.headless import HeadlessRenderer
from viewer.pipeline import RenderSettings, orbit_camera

H, W, SAMPLES = 18, 24, 32
RENDER_ATOL = 1e-4  # per pixel, rgb / depth / opacity, rtol 0 (as tests/viewer/test_headless)
MODEL = SceneModel(UNBOUNDED)


def unbounded_cameras(n: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """(poses [n, 4, 4] on a ring of radius 0.9 about the origin looking at it, z up; K)."""
    poses = orbit_poses(n)
    poses[:, :3, 3] -= [0.0, 0.0, 0.9]  # the pillar's centre, where they look, to the origin
    poses[:, :3, 3] *= 0.9 / 1.3
    K = np.array([[18.0, 0, W / 2 - 0.5], [0, 18.0, H / 2 - 0.5], [0, 0, 1]])
    return poses, K


def shell_field() -> FastField:
    """A random fast field over the contracted cube (seed 0), its occupancy carved hollow:
    nothing within ‖y‖∞ < 0.5, so skipping has work to do and the room beyond is seen."""
    torch.manual_seed(0)
    field = FastField(FastConfig(center=(0.0, 0.0, 0.0), radius=2.0, resolutions=(4, 8),
                                 occupancy_resolution=16))
    with torch.no_grad():
        for grid in field.grids:
            grid.normal_(0.0, 1.5)
        field.occupancy[6:10, 6:10, 6:10] = False
    return field


def render_config(poses, K) -> dict:
    return {"near": UNBOUNDED_NEAR, "far": UNBOUNDED_FAR, "n_samples": SAMPLES, "height": H,
            "width": W, "intrinsics": K.tolist(), "poses": poses.tolist(),
            "scene_center": [0.0, 0.0, 0.0], "scene_radius": 1.0,
            "background": [0.0, 0.0, 0.0], "scene_model": MODEL.to_dict()}


@pytest.fixture(scope="module")
def unbounded_model(tmp_path_factory) -> dict:
    folder = tmp_path_factory.mktemp("unbounded")
    poses, K = unbounded_cameras()
    field = shell_field()
    save_checkpoint(folder / "unbounded.pt", kind="fast", model=field,
                    render_config=render_config(poses, K), iteration=0)
    export_checkpoint(folder / "unbounded.pt", folder / "unbounded.onnx")
    return {"onnx": folder / "unbounded.onnx", "field": field, "poses": poses, "K": K}


def test_onnx_parity_on_contracted_samples(unbounded_model):
    """`nerf-export --check` asks the network at the contracted samples of a training
    camera's rays: inside the cube, reaching its outer shell (the room far away)."""
    model = open_model(unbounded_model["onnx"])
    assert model.metadata["scene_model"] == {"kind": UNBOUNDED}
    rows = check_parity(unbounded_model["field"], model)
    assert rows and all(row.ok for row in rows), rows
    inputs = parity_inputs(model.metadata)
    rays = next(v for k, v in inputs.items() if k.startswith("pose 0 rays"))
    r = np.abs(rays["points"]).max(axis=1)
    assert r.max() < 2.0 and r.max() > 1.9 and r.min() < 1.0


@pytest.mark.gl
@pytest.mark.parametrize("view", [0, "between"])
def test_headless_frame_matches_the_torch_reference(unbounded_model, gl_ctx, view):
    """The viewer's numpy samples, contraction, skipping and GLSL compositing vs render_view
    with the torch ones: a training camera and one between two of them, nearer the centre."""
    poses = unbounded_model["poses"]
    pose = poses[0].copy()
    if view == "between":
        pose = poses[1].copy()
        pose[:3, 3] = 0.4 * (poses[1, :3, 3] + poses[2, :3, 3])
    K = unbounded_model["K"]
    reference = render_view(unbounded_model["field"], pose, K, H, W, UNBOUNDED_NEAR,
                            UNBOUNDED_FAR, SAMPLES, scene_model=MODEL)
    assert float(reference.opacity.max()) > 0.3  # the field is visible, not empty
    renderer = HeadlessRenderer(open_model(unbounded_model["onnx"]), RenderSettings(),
                                ctx=gl_ctx)
    try:
        frame = renderer.render(pose, H, W, K)
    finally:
        renderer.close()
    assert frame.evaluated_per_pixel < SAMPLES  # the hollow was skipped
    np.testing.assert_allclose(frame.rgb, reference.rgb.numpy(), rtol=0, atol=RENDER_ATOL)
    np.testing.assert_allclose(frame.opacity, reference.opacity.numpy(), rtol=0,
                               atol=RENDER_ATOL)
    # depths reach far away (t up to ~60): the same tolerance relative to them
    np.testing.assert_allclose(frame.depth, reference.depth.numpy(), rtol=1e-4,
                               atol=RENDER_ATOL)


def test_the_window_turns_about_the_centre_with_the_cameras_up(unbounded_model):
    metadata = open_model(unbounded_model["onnx"]).metadata
    camera = orbit_camera(metadata)
    np.testing.assert_allclose(camera.target, 0.0, atol=1e-6)
    np.testing.assert_allclose(camera.up, [0.0, 0.0, 1.0])
    np.testing.assert_allclose(camera.pose(), unbounded_model["poses"][0], atol=1e-5)
    camera.rotate(400.0, 0.0)  # a turntable: any azimuth
    assert np.linalg.norm(camera.pose()[:3, 3]) == pytest.approx(
        np.linalg.norm(unbounded_model["poses"][0][:3, 3]), rel=1e-5)


@pytest.mark.gl
def test_a_360_capture_trains_exports_scores_and_renders_from_its_cameras(tmp_path, capsys):
    """End to end on the rendered room (a transforms.json, every 8th view a test view):
    `nerf-train scene` picks the unbounded model, `nerf-export`, `nerf-train eval` of the
    checkpoint and of the ONNX file agree, and the cameras.npz eval writes (the file's own
    frame) rendered by `nerf-view --headless --poses` score the same."""
    from tests.viewer.test_forward_scene import exported_scores_agree
    from train import cli as train_cli
    from train.room import room_transforms

    data = room_transforms(tmp_path / "room", views=9, width=32, height=24)
    run = tmp_path / "run"
    assert train_cli.main(["scene", str(data), "--preset", "fast", "--iterations", "30",
                           "--eval-every", "30", "--samples", "48", "--out", str(run),
                           "--quiet"]) == 0
    assert "scene model unbounded" in capsys.readouterr().out
    exported_scores_agree(run, data, tmp_path, capsys)



def test_depth_views_show_the_room_not_black(unbounded_model):
    """An unbounded model's far is 1000: depth views map near .. 4 (twice the cameras'
    distance) to black .. white instead, so the depths of a room are visible."""
    from viewer.pipeline import ScenePipeline, depth_image

    model = open_model(unbounded_model["onnx"])
    pipeline = ScenePipeline(model.metadata, lambda p, d: (np.zeros_like(p), np.zeros(len(p))))
    assert pipeline.depth_shown == (UNBOUNDED_NEAR, 4.0)
    grey = depth_image(np.array([[0.5, 2.0, 50.0]]), *pipeline.depth_shown)[..., 0]
    assert 0.1 < grey[0, 0] < grey[0, 1] < 0.9 and grey[0, 2] == 1.0

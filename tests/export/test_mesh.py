"""export/mesh.py and `nerf-export --mesh/--points` of an object: an analytic sphere
(tests/export/analytic.py) comes back as a mesh on the sphere with the sphere's colour, PLY and
OBJ round-trip through plyfile / trimesh, the point cloud lies on the sphere, and bad input is
one line. Warped scene models (captures): test_warped.py."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import onnx
import plyfile
import pytest
import torch
import trimesh
from onnx import TensorProto, helper, numpy_helper

from export import cli, mesh, threshold
from export.format.errors import UserError
from export.format.metadata import build_metadata
from export.format.occupancy import OccupancyGrid, pack_occupancy
from export.format.runtime import open_model
from export.onnx_export import export_checkpoint
from tests.export.analytic import (BOX_HALF, CENTER, FAR, FLOATER, FLOATER_RADIUS, FP32_ATOL,
                                   GREEN, HIDDEN, HIDDEN_RADIUS, N_SAMPLES, NEAR, OBJ_ATOL,
                                   OCCUPANCY_G, PLY_COLOR_ATOL, RADIUS, RED, RESOLUTION,
                                   SCENE_RADIUS, SIGMA_INSIDE, SPACING, distance_to,
                                   render_config, save_model, sphere_graph)
from train.checkpoint import save_checkpoint
from train.models import NerfConfig, NerfMLP

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def spheres(tmp_path_factory) -> dict[str, Path]:
    """sphere.onnx with a 4³ occupancy grid over CENTER ± BOX_HALF (one corner cell, the one
    holding HIDDEN and no part of the sphere, empty), and bare.onnx without one (its box:
    CENTER ± SCENE_RADIUS)."""
    folder = tmp_path_factory.mktemp("spheres")
    grid = np.ones((OCCUPANCY_G,) * 3, bool)
    grid[-1, -1, -1] = False
    occupancy = pack_occupancy(grid, CENTER, BOX_HALF)
    paths = {}
    for name, entry in (("sphere", occupancy), ("bare", None)):
        metadata = build_metadata("nerf", {}, render_config(), {}, opset=17, occupancy=entry)
        paths[name] = save_model(sphere_graph(), metadata, folder / f"{name}.onnx")
    return paths


def sphere_mesh(path: Path, min_component: int = 1) -> mesh.Mesh:
    model = open_model(path)
    occupancy = OccupancyGrid.from_metadata(model.metadata)
    box = mesh.scene_box(model.metadata, occupancy)
    grid = mesh.evaluate_sigma(model.run, box, RESOLUTION, occupancy)
    return mesh.extract_mesh(model.run, grid, SIGMA_INSIDE / 2, min_component)[0]


def test_box_auto_is_the_occupancy_box_else_the_scene_sphere_cube(spheres):
    for name, half in (("sphere", BOX_HALF), ("bare", SCENE_RADIUS)):
        metadata = open_model(spheres[name]).metadata
        box = mesh.scene_box(metadata, OccupancyGrid.from_metadata(metadata))
        np.testing.assert_allclose(box.lower, CENTER - half, atol=1e-6)
        np.testing.assert_allclose(box.upper, CENTER + half, atol=1e-6)


def test_grid_has_cubic_cells_and_covers_the_box():
    box = mesh.Box(np.array([0.0, -1.0, 2.0]), np.array([2.0, 0.0, 2.5]))
    axes, spacing = mesh.grid_axes(box, 9)
    assert spacing == 0.25 and [len(a) for a in axes] == [9, 5, 3]
    for axis, lower, upper in zip(axes, box.lower, box.upper):
        assert axis[0] == lower and axis[-1] >= upper - 1e-6


def test_mesh_vertices_lie_within_one_cell_of_the_sphere(spheres):
    result = sphere_mesh(spheres["sphere"], min_component=50)
    on_sphere = distance_to(result.vertices, CENTER)
    assert len(result.vertices) > 500
    assert np.abs(on_sphere - RADIUS).max() <= SPACING  # one cell
    # normals point outward, and faces wind counter-clockwise seen from outside
    radial = (result.vertices - CENTER) / on_sphere[:, None]
    assert np.einsum("ij,ij->i", result.normals, radial).min() > math.cos(math.radians(10))
    corners = result.vertices[result.faces]
    face_normals = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    assert (np.einsum("ij,ij->i", face_normals, corners.mean(1) - CENTER) > 0).all()


def test_vertex_colours_are_the_sphere_seen_along_the_inward_normal(spheres):
    result = sphere_mesh(spheres["sphere"], min_component=50)
    np.testing.assert_allclose(result.colors[:, 0], RED, atol=FP32_ATOL)
    np.testing.assert_allclose(result.colors[:, 1], GREEN, atol=FP32_ATOL)
    # blue follows the direction −n̂ ≈ −p̂; the normals are within 10° of the radial on this
    # 32³ grid (the test above): |Δblue| ≤ 0.4·|n̂ − p̂| ≤ 0.4 · 2 sin(5°) ≈ 0.07
    radial = (result.vertices - CENTER) / distance_to(result.vertices, CENTER)[:, None]
    np.testing.assert_allclose(result.colors[:, 2], 0.5 - 0.4 * radial[:, 2], atol=0.07)


def test_occupancy_skips_empty_cells_and_small_floaters_are_dropped(spheres):
    kept = sphere_mesh(spheres["sphere"], min_component=1)
    assert distance_to(kept.vertices, HIDDEN).min() > 0.2  # never evaluated: σ = 0 there
    assert distance_to(kept.vertices, FLOATER).min() < FLOATER_RADIUS + SPACING  # floater kept
    dropped = sphere_mesh(spheres["sphere"], min_component=50)
    assert distance_to(dropped.vertices, FLOATER).min() > 0.2
    bare = sphere_mesh(spheres["bare"], min_component=50)  # no grid: the hidden blob is there
    assert distance_to(bare.vertices, HIDDEN).min() < HIDDEN_RADIUS + 2 * SCENE_RADIUS / 31


MESH_ARGS = ["--resolution", str(RESOLUTION), "--min-component", "50",
             "--threshold", str(SIGMA_INSIDE / 2)]  # what sphere_mesh(min_component=50) does


def test_ply_round_trips_through_plyfile(spheres, tmp_path):
    out = tmp_path / "sphere.ply"
    assert cli.main([str(spheres["sphere"]), "--mesh", str(out), *MESH_ARGS]) == 0
    expected = sphere_mesh(spheres["sphere"], min_component=50)
    data = plyfile.PlyData.read(str(out))
    assert data.text is False and data.byte_order == "<"
    vertex, face = data["vertex"], data["face"]
    xyz = np.stack([vertex[k] for k in "xyz"], axis=1)
    np.testing.assert_array_equal(xyz, expected.vertices)  # float32 stored as is
    np.testing.assert_array_equal(np.stack(face["vertex_indices"]), expected.faces)
    rgb = np.stack([vertex[k] for k in ("red", "green", "blue")], axis=1) / 255.0
    np.testing.assert_allclose(rgb, expected.colors, atol=PLY_COLOR_ATOL)
    normals = np.stack([vertex[k] for k in ("nx", "ny", "nz")], axis=1)
    np.testing.assert_array_equal(normals, expected.normals)


def test_obj_round_trips_through_trimesh(spheres, tmp_path):
    out = tmp_path / "sphere.obj"
    assert cli.main([str(spheres["sphere"]), "--mesh", str(out), *MESH_ARGS]) == 0
    expected = sphere_mesh(spheres["sphere"], min_component=50)
    loaded = trimesh.load(out, process=False, maintain_order=True)
    np.testing.assert_allclose(loaded.vertices, expected.vertices, atol=OBJ_ATOL)
    np.testing.assert_array_equal(loaded.faces, expected.faces)
    colors = np.asarray(loaded.visual.vertex_colors)[:, :3] / 255.0  # trimesh keeps uint8
    np.testing.assert_allclose(colors, expected.colors, atol=PLY_COLOR_ATOL + OBJ_ATOL)
    assert loaded.is_watertight and loaded.is_winding_consistent
    assert loaded.volume == pytest.approx(4 / 3 * math.pi * RADIUS**3, rel=0.05)


@pytest.mark.slow  # one real export (torch.onnx dynamo): seconds
def test_checkpoint_input_gives_the_same_mesh_as_its_onnx(tmp_path):
    torch.manual_seed(0)
    save_checkpoint(tmp_path / "scene.pt", kind="nerf", iteration=1, model=NerfMLP(
        NerfConfig(width=16, depth=2, skip=1, color_width=8)), render_config=render_config())
    export_checkpoint(tmp_path / "scene.pt", tmp_path / "scene.onnx")
    model = open_model(tmp_path / "scene.onnx")
    box = mesh.scene_box(model.metadata)
    sigma = mesh.evaluate_sigma(model.run, box, 12).sigma
    threshold = f"{np.quantile(sigma[sigma > 0], 0.5):.6g}"  # a level inside the σ range
    for name in ("scene.pt", "scene.onnx"):
        assert cli.main([str(tmp_path / name), "--mesh", str(tmp_path / f"{name}.ply"),
                         "--resolution", "12", "--threshold", threshold]) == 0
    assert (tmp_path / "scene.pt.ply").read_bytes() == (tmp_path / "scene.onnx.ply").read_bytes()
    assert sorted(p.name for p in tmp_path.iterdir()) == [  # no ONNX left behind
        "scene.onnx", "scene.onnx.ply", "scene.pt", "scene.pt.ply"]


def test_point_cloud_of_a_sphere_lies_on_the_sphere(spheres, tmp_path, opengl):
    out = tmp_path / "points.ply"
    assert cli.main([str(spheres["sphere"]), "--points", str(out)]) == 0
    vertex = plyfile.PlyData.read(str(out))["vertex"]
    points = np.stack([vertex[k] for k in "xyz"], axis=1)
    assert len(points) > 3 * 50
    # a step σ stops each ray at its first sample inside: up to one sample step δ·|d| beyond
    # the entry point (|d| ≤ 1.3 at these image corners), and never outside the sphere
    step = (FAR - NEAR) / N_SAMPLES * 1.3
    on_floater = distance_to(points, FLOATER) < FLOATER_RADIUS + 1e-4  # seen by a few rays
    on_sphere = distance_to(points[~on_floater], CENTER)
    assert on_floater.sum() < 10
    assert on_sphere.max() <= RADIUS + 1e-4 and on_sphere.min() >= RADIUS - step
    np.testing.assert_allclose(vertex["red"] / 255.0, RED, atol=PLY_COLOR_ATOL)
    np.testing.assert_allclose(vertex["green"] / 255.0, GREEN, atol=PLY_COLOR_ATOL)
    capped = tmp_path / "capped.ply"
    assert cli.main([str(spheres["sphere"]), "--points", str(capped), "--per-view", "40"]) == 0
    assert plyfile.PlyData.read(str(capped))["vertex"].count == 3 * 40


def test_depth_points_hand_worked():
    # two rays from the origin along +x (|d| = 2): opacity 0.8 with Σwt = 0.4 stops at
    # t = 0.5, i.e. x = 1.0, colour Σwc/opacity; opacity 0.5 is not > 0.5: no point
    origins = np.zeros((2, 3))
    directions = np.array([[2.0, 0, 0], [2.0, 0, 0]])
    points, colors = mesh.depth_points(origins, directions, [0.4, 0.3], [0.8, 0.5],
                                       [[0.4, 0.2, 0.0], [0.1, 0.1, 0.1]])
    np.testing.assert_allclose(points, [[1.0, 0.0, 0.0]], atol=1e-7)
    np.testing.assert_allclose(colors, [[0.5, 0.25, 0.0]], atol=1e-7)


def test_default_threshold_is_half_opaque_per_sample_step():
    metadata = {"near": 0.5, "far": 2.5, "n_samples": 64}
    sigma = threshold.default_threshold(metadata)
    assert 1 - math.exp(-sigma * 2.0 / 64) == pytest.approx(0.5, abs=1e-12)


def soft_ball_grid(n: int = 33, peak: float = 500.0) -> mesh.SigmaGrid:
    """σ = peak · max(0, 1 − r/0.5)² on an n³ grid over [−1, 1]³: a ball whose surface is
    soft, so every threshold gives another silhouette radius r(t) = 0.5 (1 − √(t/peak))."""
    axis = np.linspace(-1.0, 1.0, n)
    x, y, z = np.meshgrid(axis, axis, axis, indexing="ij")
    r = np.sqrt(x * x + y * y + z * z)
    sigma = (peak * np.maximum(0.0, 1.0 - r / 0.5) ** 2).astype(np.float32)
    return mesh.SigmaGrid(sigma, np.full(3, -1.0), float(axis[1] - axis[0]), sigma.size)


def parallel_rays(n: int = 41):
    """n × n rays along +z through x, y ∈ [−0.8, 0.8], from z = −3 (t is distance)."""
    u = np.linspace(-0.8, 0.8, n)
    x, y = np.meshgrid(u, u, indexing="ij")
    origins = np.stack((x.ravel(), y.ravel(), np.full(x.size, -3.0)), axis=1)
    return origins, np.tile([0.0, 0.0, 1.0], (x.size, 1)), np.hypot(x, y).ravel()


def test_ray_max_sigma_is_the_largest_sigma_along_each_ray():
    grid = soft_ball_grid()
    origins, directions, radial = parallel_rays()
    found = threshold.ray_max_sigma(grid, origins, directions, near=1.0, far=5.0)
    truth = 500.0 * np.maximum(0.0, 1.0 - radial / 0.5) ** 2  # at z = 0, the ray's closest point
    # nearest grid point: off by at most half a cell diagonally, where σ's slope ≤ 2·500/0.5
    np.testing.assert_allclose(found, truth, atol=2000.0 * grid.spacing * math.sqrt(3) / 2)
    assert found[radial > 0.5 + grid.spacing].max() == 0.0  # rays that miss the ball
    short = threshold.ray_max_sigma(grid, origins, directions, near=1.0, far=2.0)  # ends before it
    assert short.max() == 0.0


def test_calibration_recovers_the_threshold_of_a_known_silhouette():
    grid = soft_ball_grid()
    origins, directions, _ = parallel_rays()
    ray_sigma = threshold.ray_max_sigma(grid, origins, directions, near=1.0, far=5.0)
    for true_threshold in (20.0, 120.0):
        silhouette = ray_sigma > true_threshold  # what the mesh at this level would cover
        calibration = threshold.calibrate_threshold(ray_sigma, silhouette)
        assert calibration.iou == pytest.approx(1.0, abs=1e-12)
        # the winner lies in the gap of ray σ values around the true level (any t there
        # covers the same rays), and is the largest candidate that does
        below = ray_sigma[ray_sigma <= true_threshold].max()
        above = ray_sigma[ray_sigma > true_threshold].min()
        assert below <= calibration.threshold < above
        better = calibration.candidates[calibration.ious >= calibration.iou]
        assert calibration.threshold == better.max()
    with pytest.raises(UserError, match="transparent everywhere"):
        threshold.calibrate_threshold(ray_sigma, np.zeros(len(ray_sigma), bool))


def test_auto_threshold_meshes_the_silhouette_the_model_renders(spheres, tmp_path, opengl,
                                                               capsys):
    out = tmp_path / "auto.ply"
    assert cli.main([str(spheres["sphere"]), "--mesh", str(out), "--resolution", "32"]) == 0
    printed = capsys.readouterr().out
    assert "(auto: its surface covers the model's own silhouettes" in printed
    iou = float(printed.split("with IoU ")[1].split(")")[0])
    # a step σ: the mesh's silhouette is the rendered one up to the grid; at 24 px over a
    # 32³ grid the boundary pixels (~1/4 of the silhouette) move with half a cell
    assert iou > 0.9
    vertex = plyfile.PlyData.read(str(out))["vertex"]
    points = np.stack([vertex[k] for k in "xyz"], axis=1)
    on_sphere = distance_to(points, CENTER)
    on_sphere = on_sphere[on_sphere < RADIUS + 0.2]  # not the floater or hidden blob
    np.testing.assert_allclose(on_sphere, RADIUS, atol=SPACING)


@pytest.mark.parametrize(("text", "expected"), [
    ("auto", None), ("AUTO", None), ("-1,-1,-1,1,1,2", ([-1, -1, -1], [1, 1, 2]))])
def test_box_syntax(text, expected):
    box = mesh.parse_box(text)
    if expected is None:
        assert box is None
    else:
        np.testing.assert_array_equal(box.lower, expected[0])
        np.testing.assert_array_equal(box.upper, expected[1])


def image_model(path: Path) -> Path:
    """An analytic image model (coords -> rgb = coords·A)."""
    graph = helper.make_graph(
        [helper.make_node("MatMul", ["coords", "A"], ["rgb"])], "image",
        [helper.make_tensor_value_info("coords", TensorProto.FLOAT, ["n", 2])],
        [helper.make_tensor_value_info("rgb", TensorProto.FLOAT, ["n", 3])],
        [numpy_helper.from_array(np.full((2, 3), 0.5, np.float32), "A")])
    metadata = build_metadata("image", {"num_frequencies": 0}, {"image_size": [8, 8]}, opset=17)
    return save_model(graph, metadata, path)


def run_cli(*args) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "export", *map(str, args)],
                          capture_output=True, text=True, cwd=ROOT)


def one_line_error(result: subprocess.CompletedProcess) -> str:
    assert result.returncode == 2, result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    return lines[0]


def error_line(capsys, *args) -> str:
    """cli.main in this process (a subprocess costs ~1 s of imports): exit code 2, one line on
    stderr (argparse's errors, a SystemExit, included) and nothing on stdout: the input is
    refused before any σ is evaluated."""
    capsys.readouterr()
    try:
        code = cli.main([str(a) for a in args])
    except SystemExit as exit_:
        code = exit_.code
    captured = capsys.readouterr()
    err = captured.err.strip().splitlines()
    assert code == 2 and len(err) == 1 and captured.out == "", (code, captured)
    return err[0]


def test_threshold_no_point_exceeds_names_the_sigma_range(spheres, tmp_path):
    out = tmp_path / "m.ply"
    error = one_line_error(run_cli(spheres["sphere"], "--mesh", out, "--resolution", 16,
                                   "--threshold", 5000))
    assert "threshold σ = 5000 is above every σ found" in error
    assert "σ on the 16×16×16 grid from 0 to 1000" in error
    assert not out.exists() and list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(("args", "message"), [
    (["--box", "0,0,0,1,1"], "argument --box: must be auto or six numbers"),
    (["--box", "0,0,0,1,-1,1"], "argument --box: needs x0 < x1"),
    (["--box", "a,b,c,d,e,f"], "argument --box: must be auto or six numbers"),
    (["--resolution", "1"], "argument --resolution: must be >= 2"),
    (["--threshold", "0"], "argument --threshold: must be > 0"),
])
def test_bad_arguments_are_one_line(spheres, tmp_path, capsys, args, message):
    assert message in error_line(capsys, spheres["sphere"], "--mesh", tmp_path / "m.ply", *args)


def test_bad_outputs_and_inputs_are_one_line(spheres, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    image_path = image_model(tmp_path / "image.onnx")
    cases = [
        ([image_path, "--mesh", "m.ply"], "an image model has no scene box"),
        ([image_path, "--points", "p.ply"], "an image model has no scene box"),
        ([spheres["sphere"], "--mesh", tmp_path / "missing" / "m.ply"],
         "output folder"),
        ([spheres["sphere"], "--mesh", tmp_path], "--mesh writes .ply or .obj"),
        ([spheres["sphere"], "--mesh", "m.stl"], "--mesh writes .ply or .obj files, not .stl"),
        ([spheres["sphere"], "--points", "p.obj"], "--points writes .ply files"),
        ([spheres["sphere"]], "already an ONNX model; give --mesh or --points"),
        ([spheres["sphere"], "--mesh", "m.ply", "-o", "x.onnx"], "apply to a checkpoint"),
    ]
    for args, message in cases:
        assert message in error_line(capsys, *args), args
    folder_named = tmp_path / "taken.ply"
    folder_named.mkdir()
    assert "is a folder" in error_line(capsys, spheres["sphere"], "--mesh", folder_named)


def test_mesh_is_written_in_the_data_files_frame(spheres, tmp_path):
    """A loader that scaled the file's world by 1/3 and moved it records data_from_world; the
    mesh comes out at the file's scale and origin again (DESIGN.md: the data file's frame)."""
    T = np.diag([3.0, 3.0, 3.0, 1.0])
    T[:3, 3] = [1.0, -2.0, 0.5]
    config = {**render_config(), "data_from_world": T.tolist()}
    metadata = build_metadata("nerf", {}, config, {}, opset=17)
    path = save_model(sphere_graph(), metadata, tmp_path / "scaled.onnx")
    out = tmp_path / "scaled.ply"
    assert cli.main([str(path), "--mesh", str(out), *MESH_ARGS]) == 0
    expected = sphere_mesh(path, min_component=50)
    vertex = plyfile.PlyData.read(str(out))["vertex"]
    xyz = np.stack([vertex[k] for k in "xyz"], axis=1).astype(np.float64)
    np.testing.assert_allclose(xyz, 3.0 * expected.vertices + T[:3, 3], atol=1e-5, rtol=0)
    normals = np.stack([vertex[k] for k in ("nx", "ny", "nz")], axis=1)
    np.testing.assert_allclose(normals, expected.normals, atol=1e-6, rtol=0)  # no rotation
    # --box is read in the same (data file) frame: the file-frame box around the scaled sphere
    lower = 3.0 * (CENTER - SCENE_RADIUS) + T[:3, 3]
    upper = 3.0 * (CENTER + SCENE_RADIUS) + T[:3, 3]
    box = ",".join(f"{v:.6f}" for v in (*lower, *upper))
    out2 = tmp_path / "boxed.ply"
    assert cli.main([str(path), "--mesh", str(out2), *MESH_ARGS, f"--box={box}"]) == 0
    xyz2 = np.stack([plyfile.PlyData.read(str(out2))["vertex"][k] for k in "xyz"], axis=1)
    assert len(xyz2) > 0 and (xyz2.min(axis=0) >= lower - 1e-4).all()


def test_mesh_of_an_onnx_needs_no_torch_and_names_scikit_image_when_it_is_missing(
        spheres, env_without, tmp_path):
    """The viewer's plain install (no torch) meshes an .onnx once scikit-image is there (the
    [mesh] extra); without it, --mesh is one line saying what to install, nothing written."""
    out = tmp_path / "m.ply"
    args = [sys.executable, "-m", "export", spheres["sphere"], "--mesh", out, "--resolution", 16]
    meshed = subprocess.run(list(map(str, args)), capture_output=True, text=True, cwd=ROOT,
                            env=env_without("torch", "onnxscript", "matplotlib"))
    assert meshed.returncode == 0, meshed.stderr
    assert len(plyfile.PlyData.read(out)["vertex"]) > 0
    out.unlink()
    refused = subprocess.run(list(map(str, args)), capture_output=True, text=True, cwd=ROOT,
                             env=env_without("torch", "onnxscript", "matplotlib", "skimage"))
    line = one_line_error(refused)
    assert line.startswith("nerf-export: error: --mesh needs scikit-image"), line
    assert 'pip install "nerf-onnx[mesh]"' in line
    assert not out.exists()

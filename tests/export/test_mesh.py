"""export/mesh.py and `nerf-export --mesh/--points`: an analytic sphere exported through the real
exporter comes back as a mesh on the sphere with the sphere's colour, PLY and OBJ round-trip
through plyfile / trimesh, the point cloud lies on the sphere, and bad input is one line."""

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
from export.format.metadata import build_metadata, encode
from export.format.occupancy import OccupancyGrid, pack_occupancy
from export.format.runtime import open_model
from export.format.scene_model import SceneModel, contract, forward_scene_model, uncontract
from export.onnx_export import export_checkpoint
from train.checkpoint import save_checkpoint
from train.models import NerfConfig, NerfMLP
from train.procedural import orbit_pose
from viewer.camera import look_at
from viewer.gl import create_context

ROOT = Path(__file__).resolve().parents[2]
CENTER = np.array([0.1, -0.05, 0.2])
RADIUS = 0.4
SIGMA_INSIDE = 1000.0
RED, GREEN = 0.8, 0.3
"""The sphere's colour: red and green are constant, blue = 0.5 + 0.4·(view direction)_z, so a
vertex looked at along its inward normal −p̂ is blue 0.5 − 0.4·p̂_z."""
BOX_HALF = 0.6
"""Half side of the occupancy grid's box."""
SCENE_RADIUS = 0.7
"""scene_radius in the metadata: the box of a model without an occupancy grid is ± this."""
OCCUPANCY_G = 4
HIDDEN = CENTER + 0.45  # a blob in the one cell the occupancy grid marks empty
FLOATER = CENTER - 0.45  # a small blob in an occupied corner cell: a floater
HIDDEN_RADIUS = 0.1  # ~70 grid points: more than --min-component 50
FLOATER_RADIUS = 0.06  # ~15 grid points: fewer
RESOLUTION = 32
SPACING = 2 * BOX_HALF / (RESOLUTION - 1)
NEAR, FAR, N_SAMPLES, SIZE = 0.5, 2.5, 64, 24
FP32_ATOL = 1e-5  # onnxruntime vs the exact constant colour
PLY_COLOR_ATOL = 0.5 / 255 + FP32_ATOL  # colours stored as uchar
OBJ_ATOL = 1e-4  # OBJ text: colours with 4 decimals, coordinates with 6


def sphere_graph(centers=(CENTER, HIDDEN, FLOATER), radii=(RADIUS, HIDDEN_RADIUS, FLOATER_RADIUS),
                 contracted: bool = False, fog: tuple[float, float, float] | None = None):
    """points, directions -> sigma = SIGMA_INSIDE inside the sphere or either blob (or the
    balls `centers`, `radii` given), 0 elsewhere (a step, like a sharp NeRF surface); rgb =
    (RED, GREEN, 0.5 + 0.4·d̂_z). An analytic graph (onnx.helper): milliseconds, where an export
    of the same torch module takes seconds. contracted: σ as a trained unbounded field has it,
    as opaque a sample step anywhere: SIGMA_INSIDE / step_scale, i.e. × min(1, (2 − ‖p‖∞)²).
    fog (z0, z1, σ): σ more in the slab z0 < z < z1."""
    centers = np.stack(centers).astype(np.float32)
    radii2 = np.float32(radii) ** 2
    blue = np.zeros((3, 3), np.float32)
    blue[2, 2] = 0.4
    nodes = [
        helper.make_node("Unsqueeze", ["points", "axis1"], ["points_1"]),  # [n, 1, 3]
        helper.make_node("Sub", ["points_1", "centers"], ["offsets"]),  # [n, 3 blobs, 3]
        helper.make_node("Mul", ["offsets", "offsets"], ["squares"]),
        helper.make_node("ReduceSum", ["squares", "axis2"], ["distance2"], keepdims=0),
        helper.make_node("Less", ["distance2", "radii2"], ["inside_each"]),
        helper.make_node("Cast", ["inside_each"], ["inside_float"], to=TensorProto.FLOAT),
        helper.make_node("ReduceMax", ["inside_float"], ["inside"], axes=[1], keepdims=1),
        helper.make_node("Mul", ["inside", "sigma_inside"],
                         ["sigma_balls" if fog else "sigma_sample" if contracted else "sigma"]),
        helper.make_node("Mul", ["directions", "directions"], ["d2"]),
        helper.make_node("ReduceSum", ["d2", "axis1"], ["d_norm2"], keepdims=1),
        helper.make_node("Sqrt", ["d_norm2"], ["d_norm"]),
        helper.make_node("Div", ["directions", "d_norm"], ["unit"]),
        helper.make_node("MatMul", ["unit", "blue"], ["blue_part"]),
        helper.make_node("Add", ["blue_part", "base"], ["rgb"]),
    ]
    constants = {}
    if fog:
        nodes += [
            helper.make_node("Slice", ["points", "z_first", "z_stop", "axis1"], ["z"]),
            helper.make_node("Greater", ["z", "fog_low"], ["above"]),
            helper.make_node("Less", ["z", "fog_high"], ["below"]),
            helper.make_node("And", ["above", "below"], ["in_fog"]),
            helper.make_node("Cast", ["in_fog"], ["in_fog_float"], to=TensorProto.FLOAT),
            helper.make_node("Mul", ["in_fog_float", "fog_sigma"], ["sigma_fog"]),
            helper.make_node("Add", ["sigma_balls", "sigma_fog"],
                             ["sigma_sample" if contracted else "sigma"]),
        ]
        constants |= {"z_first": np.int64([2]), "z_stop": np.int64([3]),
                      "fog_low": np.float32([fog[0]]), "fog_high": np.float32([fog[1]]),
                      "fog_sigma": np.float32([fog[2]])}
    if contracted:
        nodes += [
            helper.make_node("Abs", ["points"], ["absolute"]),
            helper.make_node("ReduceMax", ["absolute"], ["norm"], axes=[1], keepdims=1),
            helper.make_node("Sub", ["two", "norm"], ["left"]),
            helper.make_node("Mul", ["left", "left"], ["left2"]),
            helper.make_node("Min", ["left2", "one"], ["per_step"]),
            helper.make_node("Mul", ["sigma_sample", "per_step"], ["sigma"]),
        ]
        constants |= {"two": np.float32([2.0]), "one": np.float32([1.0])}
    constants |= {"axis1": np.int64([1]), "axis2": np.int64([2]), "centers": centers,
                 "radii2": radii2, "sigma_inside": np.float32([SIGMA_INSIDE]), "blue": blue,
                 "base": np.float32([RED, GREEN, 0.5])}
    rows = ["n", 3]
    return helper.make_graph(
        nodes, "sphere",
        [helper.make_tensor_value_info("points", TensorProto.FLOAT, rows),
         helper.make_tensor_value_info("directions", TensorProto.FLOAT, rows)],
        [helper.make_tensor_value_info("rgb", TensorProto.FLOAT, rows),
         helper.make_tensor_value_info("sigma", TensorProto.FLOAT, ["n", 1])],
        [numpy_helper.from_array(v, k) for k, v in constants.items()])


def save_model(graph, metadata: dict, path: Path) -> Path:
    proto = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    for key, value in encode(metadata).items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = key, value
    onnx.save(proto, path)
    return path


def render_config() -> dict:
    poses = [orbit_pose(azimuth, elevation, 1.5, CENTER)
             for azimuth, elevation in ((20, 30), (140, -10), (260, 60))]
    return {"near": NEAR, "far": FAR, "n_samples": N_SAMPLES, "height": SIZE, "width": SIZE,
            "intrinsics": [[30.0, 0.0, SIZE / 2 - 0.5], [0.0, 30.0, SIZE / 2 - 0.5],
                           [0.0, 0.0, 1.0]],
            "poses": [p.tolist() for p in poses], "background": [0.0, 0.0, 0.0],
            "scene_center": CENTER.tolist(), "scene_radius": SCENE_RADIUS}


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


def distance_to(points, center) -> np.ndarray:
    return np.linalg.norm(np.asarray(points, np.float64) - center, axis=-1)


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


@pytest.fixture(scope="module")
def opengl():
    """--points renders with the headless viewer: skip, with the reason, without GL 4.3."""
    try:
        create_context(require=430).release()
    except UserError as error:
        pytest.skip(f"no OpenGL 4.3 context: {error}")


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


# --- warped scene models: a forward (NDC) and an unbounded (contracted) scene -----------------
# The analytic graph's balls sit in the network's space (NDC, the contracted cube); the
# geometry must come out in the world (and then the data file's frame), on those balls once
# warped back.

NDC_BALL, NDC_BALL_RADIUS = np.array([0.0, 0.0, 0.3]), 0.4
"""The forward scene's ball in NDC: z' from −0.1 to 0.7, world z from 1.8 to 6.7 in front of
cameras at z ≈ 0 looking down +z (z = 2n / (1 − z'), n = 1)."""
INNER_BALL, INNER_RADIUS = np.array([0.0, 0.0, 1.2]), 0.35
"""An unbounded scene's ball in the contracted cube, across the edge of its unit region
(‖y‖∞ 0.85 to 1.55: world 0.85 to 2.2 from the centre, inside the default geometry cube ±4)."""
FAR_BALL, FAR_RADIUS = np.array([1.9, 0.0, 0.0]), 0.15
"""... and one out in the room: ‖y‖∞ ≥ 1.75, i.e. beyond the world cube ±4."""
WARPED_FRAME = np.diag([2.0, 2.0, 2.0, 1.0])
WARPED_FRAME[:3, 3] = [0.5, -1.0, 3.0]
"""data_from_world of the warped fixtures: the data file's frame is the model's × 2, moved."""
FORWARD_STEP = 2.0 / 64 * 1.1
"""A forward sample step in NDC: 1/64 of t along d', |d'| ≈ 2 (d'z = 2, small x', y')."""
UNBOUNDED_STEP = 2 * (2.0 - 1 / 1000 - 0.05) / 128 * 1.2
"""Two unbounded sample steps in s (1.95 / 128 each), the contracted point moving ≤ |d| ≈ 1.2
(the fixture's corner rays) a unit of s."""


def warped_config(kind: str) -> dict:
    if kind == "forward":
        K = np.array(render_config()["intrinsics"])
        poses = [look_at((x, y, 0.0), (x, y, 5.0), up=(0.0, -1.0, 0.0))
                 for x, y in ((0.0, 0.0), (0.1, 0.0), (0.0, 0.1))]
        scene = forward_scene_model(K, SIZE, SIZE).to_dict()
        near, far, n_samples = 0.0, 1.0, 64
    else:
        size = 2 * SIZE  # the far ball is ±4.5° seen from the centre: ±5 px at f = 60
        K = np.array([[60.0, 0.0, size / 2 - 0.5], [0.0, 60.0, size / 2 - 0.5], [0.0, 0.0, 1.0]])
        inner, far_ball = uncontract(INNER_BALL), uncontract(FAR_BALL)
        poses = [look_at(eye, inner, up=(0.0, -1.0, 0.0))
                 for eye in ((0.2, 0.0, 0.4), (-0.2, 0.0, 0.4), (0.0, 0.2, 0.4))]
        poses.append(look_at((0.0, 0.0, 0.0), far_ball, up=(0.0, 0.0, 1.0)))
        scene = {"kind": "unbounded"}
        near, far, n_samples = 0.05, 1000.0, 128
    size = 2 * SIZE if kind == "unbounded" else SIZE
    return {**render_config(), "near": near, "far": far, "n_samples": n_samples,
            "height": size, "width": size, "intrinsics": K.tolist(),
            "poses": [p.tolist() for p in poses],
            "scene_model": scene, "data_from_world": WARPED_FRAME.tolist()}


@pytest.fixture(scope="module")
def warped(tmp_path_factory) -> dict[str, Path]:
    """forward.onnx (NDC_BALL) and unbounded.onnx (INNER_BALL, FAR_BALL: σ lower beyond the
    unit region, as a trained field's), no occupancy grid."""
    folder = tmp_path_factory.mktemp("warped")
    balls = {"forward": ([NDC_BALL], [NDC_BALL_RADIUS]),
             "unbounded": ([INNER_BALL, FAR_BALL], [INNER_RADIUS, FAR_RADIUS])}
    return {kind: save_model(sphere_graph(*balls[kind], contracted=kind == "unbounded"),
                             build_metadata("nerf", {}, warped_config(kind), {}, opset=17),
                             folder / f"{kind}.onnx")
            for kind in balls}


def read_ply(path: Path) -> dict[str, np.ndarray]:
    """xyz [n, 3] in the model's frame (WARPED_FRAME undone), rgb [n, 3] in [0, 1], normals."""
    vertex = plyfile.PlyData.read(str(path))["vertex"]
    xyz = np.stack([vertex[k] for k in "xyz"], axis=1).astype(np.float64)
    result = {"xyz": (xyz - WARPED_FRAME[:3, 3]) / 2.0,
              "rgb": np.stack([vertex[k] for k in ("red", "green", "blue")], axis=1) / 255.0}
    if "nx" in vertex.data.dtype.names:
        result["normals"] = np.stack([vertex[k] for k in ("nx", "ny", "nz")], axis=1)
    return result


def test_points_at_depth_t_land_where_the_warped_samples_do():
    rng = np.random.default_rng(0)
    origins = rng.uniform(-0.2, 0.2, (50, 3))
    directions = np.column_stack((rng.uniform(-0.5, 0.5, (50, 2)), np.ones(50)))
    t = rng.uniform(0.0, 0.95, 50)
    forward = forward_scene_model(np.array(render_config()["intrinsics"]), SIZE, SIZE)
    o, d, _ = forward.warp_rays(origins, directions)
    np.testing.assert_allclose(forward.warp_points(forward.points_at(origins, directions, t)),
                               o + t[:, None] * d, atol=1e-5, rtol=0)
    for kind in ("object", "unbounded"):  # the world ray itself
        model = SceneModel.from_dict({"kind": kind})
        np.testing.assert_allclose(model.points_at(origins, directions, t),
                                   origins + t[:, None] * directions, atol=1e-12, rtol=0)
    # σ per unit of s: σ itself in the unit cube, (1 / (2 − r))² times σ beyond it
    unbounded = SceneModel.from_dict({"kind": "unbounded"})
    np.testing.assert_allclose(unbounded.sample_density([[0.5, 0, 0], [0, 1.5, 0]], [3.0, 3.0]),
                               [3.0, 12.0], rtol=1e-6)


def test_default_boxes_of_warped_scenes(warped):
    forward = open_model(warped["forward"]).metadata
    box = mesh.scene_box(forward)
    # the training rays' NDC box (x' = 2.5 · 11.5/30 = 0.958 at the reference camera's image
    # edge) up to the last sample: z' = −1 + 2 · 63/64
    np.testing.assert_allclose(box.lower[:2], -0.958, atol=0.02)
    np.testing.assert_allclose(box.upper[:2], 0.958, atol=0.3)
    assert box.lower[2] == pytest.approx(-1.0) and box.upper[2] == pytest.approx(1 - 2 / 64)
    unbounded = mesh.scene_box(open_model(warped["unbounded"]).metadata)
    np.testing.assert_allclose(unbounded.upper, 1.75, rtol=1e-12)  # contract(4) = 2 − 1/4
    np.testing.assert_allclose(unbounded.lower, -1.75, rtol=1e-12)


def test_point_clouds_of_warped_scenes_lie_on_their_balls(warped, tmp_path, opengl, capsys):
    out = tmp_path / "forward.ply"
    assert cli.main([str(warped["forward"]), "--points", str(out)]) == 0
    points = read_ply(out)
    assert len(points["xyz"]) > 3 * 50
    ndc = SceneModel.from_dict(open_model(warped["forward"]).metadata["scene_model"])
    on_ball = distance_to(ndc.warp_points(points["xyz"]), NDC_BALL)
    assert on_ball.max() <= NDC_BALL_RADIUS + 1e-4
    assert on_ball.min() >= NDC_BALL_RADIUS - FORWARD_STEP
    assert points["xyz"][:, 2].min() > 1.7  # in the world, not in NDC: z' ≥ −0.1 is z ≥ 1.8
    np.testing.assert_allclose(points["rgb"][:, 0], RED, atol=PLY_COLOR_ATOL)

    capsys.readouterr()
    out = tmp_path / "unbounded.ply"
    assert cli.main([str(warped["unbounded"]), "--points", str(out)]) == 0
    assert "outside the cube ±4 about the unbounded scene's centre" in capsys.readouterr().out
    xyz = read_ply(out)["xyz"]
    on_ball = distance_to(contract(xyz), INNER_BALL)  # the far ball's points are left out
    assert len(xyz) > 3 * 50
    assert on_ball.max() <= INNER_RADIUS + 1e-4 and on_ball.min() >= INNER_RADIUS - UNBOUNDED_STEP
    everything = tmp_path / "everything.ply"
    box = "-200,-200,-200,200,200,200"  # the data file's frame: the model's ±100
    assert cli.main([str(warped["unbounded"]), "--points", str(everything), f"--box={box}"]) == 0
    far = contract(read_ply(everything)["xyz"])
    far = far[distance_to(far, INNER_BALL) > INNER_RADIUS + 1e-3]
    assert len(far) > 20  # the fourth view's ball, 4 to 40 from the centre
    assert np.abs(distance_to(far, FAR_BALL) - FAR_RADIUS).max() <= UNBOUNDED_STEP


def warped_mesh(path: Path, tmp_path: Path, *args, resolution: int = 48
                ) -> dict[str, np.ndarray]:
    out = tmp_path / f"{path.stem}.ply"
    assert cli.main([str(path), "--mesh", str(out), "--resolution", str(resolution),
                     "--min-component", "0", *map(str, args)]) == 0
    return read_ply(out)


def check_warped_mesh(result, scene_model, center, radius, spacing):
    """Vertices on the ball once warped (within a grid cell), normals outward in the world
    (each vertex's within 20° of its faces'), colour looking along the world's inward normal."""
    warped_vertices = scene_model.warp_points(result["xyz"])
    assert len(warped_vertices) > 200
    assert np.abs(distance_to(warped_vertices, center) - radius).max() <= spacing
    normals = result["normals"]  # no rotation in WARPED_FRAME: the model frame's
    world_center = scene_model.unwarp_points(center)
    assert np.einsum("ij,ij->i", normals, result["xyz"] - world_center).min() > 0
    np.testing.assert_allclose(result["rgb"][:, 2], 0.5 - 0.4 * normals[:, 2],
                               atol=PLY_COLOR_ATOL + 1e-3)


def ndc_jacobian(points, ax: float, ay: float, n: float) -> np.ndarray:
    """[V, 3, 3] ∂(x', y', z')/∂(x, y, z) of NDC (x' = ax·x/z, y' = ay·y/z, z' = 1 − 2n/z)."""
    x, y, z = np.asarray(points, np.float64).T
    J = np.zeros((len(x), 3, 3))
    J[:, 0, 0], J[:, 0, 2] = ax / z, -ax * x / z**2
    J[:, 1, 1], J[:, 1, 2] = ay / z, -ay * y / z**2
    J[:, 2, 2] = 2 * n / z**2
    return J


def contraction_jacobian(points, h: float = 1e-4) -> np.ndarray:
    """[V, 3, 3] ∂contract/∂x by central differences of step h (the test's own)."""
    points = np.asarray(points, np.float64)
    J = np.empty((len(points), 3, 3))
    for axis in range(3):
        step = np.zeros(3)
        step[axis] = h
        J[:, :, axis] = (contract(points + step) - contract(points - step)) / (2 * h)
    return J


def normal_agreement(result, warped_vertices, center, jacobian) -> np.ndarray:
    """[V] cos between the mesh's world normals and the ball's: ∇|warp(p) − c|² = 2Jᵀ(y − c)."""
    expected = np.einsum("vij,vi->vj", jacobian, warped_vertices - center)
    expected /= np.linalg.norm(expected, axis=1, keepdims=True)
    return np.einsum("ij,ij->i", expected, result["normals"])


def test_meshes_of_warped_scenes_come_out_in_the_world(warped, tmp_path):
    forward = warped_mesh(warped["forward"], tmp_path, "--threshold", SIGMA_INSIDE / 2)
    ndc = SceneModel.from_dict(open_model(warped["forward"]).metadata["scene_model"])
    box = mesh.scene_box(open_model(warped["forward"]).metadata)
    check_warped_mesh(forward, ndc, NDC_BALL, NDC_BALL_RADIUS,
                      float((box.upper - box.lower).max()) / 47)
    # the world's normals, not NDC's (which squeeze depth 20-fold at the ball's back): within
    # a few degrees of the ball's mostly, the blurred grid's error stretched by the warp at worst
    (ax, ay), n = ndc.ndc_scale, ndc.near_plane
    cos = normal_agreement(forward, ndc.warp_points(forward["xyz"]), NDC_BALL,
                           ndc_jacobian(forward["xyz"], ax, ay, n))
    assert np.median(cos) > math.cos(math.radians(5)) and np.quantile(cos, 0.01) > 0.9

    unbounded = warped_mesh(warped["unbounded"], tmp_path, "--threshold", SIGMA_INSIDE / 2)
    contracted = SceneModel.from_dict({"kind": "unbounded"})
    check_warped_mesh(unbounded, contracted, INNER_BALL, INNER_RADIUS, 3.5 / 47)  # no far ball
    cos = normal_agreement(unbounded, contract(unbounded["xyz"]), INNER_BALL,
                           contraction_jacobian(unbounded["xyz"]))
    assert np.median(cos) > math.cos(math.radians(5)) and np.quantile(cos, 0.01) > 0.9


FAR_BOX = "8.5,-8,-4,80.5,6,10"
"""The data file's frame box around the far ball alone: the model frame's x from 4 to 40, y
and z ±3.5 (the ball is the cone ±4.5° about +x out there)."""


def test_a_box_in_the_data_frame_reaches_out_into_the_room(warped, tmp_path):
    result = warped_mesh(warped["unbounded"], tmp_path, "--threshold", SIGMA_INSIDE / 2,
                         f"--box={FAR_BOX}")
    check_far_ball(result)


def check_far_ball(result):
    """Vertices on the far ball (within the 48-point grid's spacing, ~1.3 world units out
    there), or on the box's face at world x = 4 that cuts its tip; none elsewhere."""
    contracted = SceneModel.from_dict({"kind": "unbounded"})
    warped_vertices = contracted.warp_points(result["xyz"])
    assert len(warped_vertices) > 50
    assert distance_to(warped_vertices, INNER_BALL).min() > INNER_RADIUS  # outside the box
    on_ball = np.abs(distance_to(warped_vertices, FAR_BALL) - FAR_RADIUS) <= 3.8 / 47
    on_cut = np.abs(result["xyz"][:, 0] - 4.0) <= 1.5
    assert (on_ball | on_cut).all() and on_ball.mean() > 0.5


def auto_agreement(printed: str) -> float:
    """The share of rays `--threshold auto` printed for a capture (a warped scene model)."""
    return float(printed.split("(auto: ")[1].split(" %")[0]) / 100


def test_auto_threshold_of_an_unbounded_scene_follows_its_curved_rays(tmp_path, capsys):
    # three views from near the centre of the far ball alone (40° wide from there): straight
    # rays through the contracted grid would pass x = 4 … 40 in the world, never the ball's
    # x' = 1.75 … 2 in the grid; the rays that turn opaque are the ball's, and meet it first
    # where they do
    config = warped_config("unbounded")
    target = uncontract(FAR_BALL)
    config["poses"] = [look_at(eye, target, up=(0.0, 0.0, 1.0)).tolist()
                       for eye in ((0.0, 0.0, 0.0), (0.0, 0.1, 0.0), (0.0, 0.0, 0.1))]
    path = save_model(sphere_graph([FAR_BALL], [FAR_RADIUS], contracted=True),
                      build_metadata("nerf", {}, config, {}, opset=17), tmp_path / "far.onnx")
    capsys.readouterr()
    result = warped_mesh(path, tmp_path, f"--box={FAR_BOX}", resolution=128)
    printed = capsys.readouterr().out
    assert auto_agreement(printed) > 0.9, printed
    check_far_ball(result)


def test_a_mesh_no_view_sees_is_one_line(tmp_path, capsys, battery):
    """A ball inside the forward model's box but outside every image: at z' = 0.3 (world z =
    2.9) the cameras see x' up to 2.5 · (0.1 / 2.9 + 12 / 30) = 1.09 (to the last pixel's edge);
    it spans 1.11 … 1.23."""
    metadata = build_metadata("nerf", {}, warped_config("forward"), {}, opset=17)
    path = save_model(sphere_graph([np.array([1.17, 0.0, 0.3])], [0.06]), metadata,
                      tmp_path / "aside.onnx")
    out = tmp_path / "m.ply"
    battery.refused(capsys, lambda: cli.main([str(path), "--mesh", str(out), "--threshold",
                                              str(SIGMA_INSIDE / 2), "--resolution", "64",
                                              "--min-component", "0"]),
                    "is seen by the 3 training views", "--keep-unseen")
    assert not out.exists()


def test_a_forward_box_nearer_than_the_near_plane_is_one_line(warped, tmp_path, capsys):
    # data frame z = 2 · z_model + 3: the model's z from −1 to 0.5, all before z = 1
    line = error_line(capsys, warped["forward"], "--mesh", tmp_path / "m.ply",
                      "--box=-1,-1,1,1,1,4")
    assert "wholly nearer than the forward scene's near plane" in line
    assert list(tmp_path.iterdir()) == []


def line_grid(profiles: list[np.ndarray]) -> mesh.SigmaGrid:
    """A σ grid whose row y = i holds profiles[i] along x (z: 2 equal planes), spacing 0.01
    from the origin: rays along +x at y = i · 0.01 read it."""
    sigma = np.stack([np.stack([p, p], axis=-1) for p in profiles], axis=1).astype(np.float32)
    return mesh.SigmaGrid(sigma, np.zeros(3), 0.01, sigma.size)


def test_grid_surface_depth_is_where_a_ray_turns_half_opaque():
    x = np.arange(101) * 0.01
    # σ = 10 from x = 0.5: optical depth ln 2 (opacity ½) after ln 2 / 10 = 0.0693 more
    # (within a grid spacing: the nearest grid point's σ, read every half spacing, each
    # step's own σ·δ counted); σ = 0.5 everywhere never gets there by x = 1
    grid = line_grid([np.where(x >= 0.5, 10.0, 0.0), np.full(101, 0.5)])
    origins = np.array([[0.0, 0.0, 0.0], [0.0, 0.01, 0.0]])
    directions = np.array([[1.0, 0.0, 0.0]] * 2)
    depths = threshold.grid_surface_depths(grid, origins, directions, 0.0, 1.0)
    assert depths[0] == pytest.approx(0.5 + math.log(2) / 10, abs=0.0101)
    assert depths[1] == np.inf
    # 80 % opaque: ln 5 / 10 after; the first grid point above σ = 5 (of the surface the mesh
    # at that level has): x = 0.5 (its nearest grid point's), none above 1
    most = threshold.grid_surface_depths(grid, origins, directions, 0.0, 1.0, opacity=0.8)
    assert most[0] == pytest.approx(0.5 + math.log(5) / 10, abs=0.0101) and most[1] == np.inf
    crossings = threshold.grid_first_crossings(grid, origins, directions, 0.0, 1.0, 5.0)
    assert crossings[0] == pytest.approx(0.5, abs=0.0051) and crossings[1] == np.inf


def test_depth_calibration_meshes_surfaces_not_the_fog_a_silhouette_would():
    """Rays A: a thin fog (σ 3 over 0.2: not opaque) before a sharp surface (1000 from 0.6);
    rays B: a faint, thick surface (σ 2 from 0.3, opaque by 0.65). Every ray turns opaque, so
    silhouettes ask for a level below 2, which stops rays A in the fog; the depth criterion
    takes a level between 3 and 1000: rays A meet it at their surface (B pass: fewer)."""
    x = np.arange(101) * 0.01
    a = np.where((x >= 0.2) & (x < 0.4), 3.0, 0.0) + np.where(x >= 0.6, 1000.0, 0.0)
    b = np.where(x >= 0.3, 2.0, 0.0)
    grid = line_grid([a] * 6 + [b] * 4)
    origins = np.column_stack((np.zeros(10), 0.01 * np.arange(10), np.zeros(10)))
    directions = np.tile([1.0, 0.0, 0.0], (10, 1))
    depths = threshold.grid_surface_depths(grid, origins, directions, 0.0, 1.0)
    assert np.isfinite(depths).all()
    by_depth = threshold.calibrate_on_depth(grid, origins, directions, depths, 0.0, 1.0)
    assert 3.0 < by_depth.threshold < 1000.0 and by_depth.agreement == pytest.approx(0.6)
    maxima = threshold.ray_max_sigma(grid, origins, directions, 0.0, 1.0)
    by_silhouette = threshold.calibrate_threshold(maxima, np.ones(10, bool))
    assert by_silhouette.threshold < 2.0  # below the fog's 3: rays A's surface is the fog


HIDDEN_NDC, HIDDEN_NDC_RADIUS = np.array([0.0, 0.0, 0.85]), 0.08
"""A ball behind the forward scene's ball in every view (NDC_BALL covers x', y' ±0.4 up to
z' 0.7; these cameras' rays run along z')."""


FOG = (-0.9, -0.3, 20.0)
"""A fog slab before the balls (NDC z' −0.9 to −0.3: t 0.05 to 0.35, optical depth 6, 99.8 %
opaque) of σ below the mesh's level: the mesh has no fog, so it hides nothing of the mesh."""


def test_faces_no_training_view_sees_are_dropped_unless_kept(tmp_path, capsys):
    """The hidden ball and the front ball's back (no camera sees either) go; the front ball's
    face stays, open, with no cut surface inside it, though the field's fog before it is
    opaque."""
    metadata = build_metadata("nerf", {}, warped_config("forward"), {}, opset=17)
    path = save_model(sphere_graph([NDC_BALL, HIDDEN_NDC], [NDC_BALL_RADIUS, HIDDEN_NDC_RADIUS],
                                   fog=FOG), metadata, tmp_path / "hidden.onnx")
    ndc = SceneModel.from_dict(metadata["scene_model"])
    capsys.readouterr()
    carved = ndc.warp_points(warped_mesh(path, tmp_path, "--threshold", SIGMA_INSIDE / 2)["xyz"])
    assert "faces that none of the 3 training views sees" in capsys.readouterr().out
    assert distance_to(carved, HIDDEN_NDC).min() > HIDDEN_NDC_RADIUS + 0.05
    assert np.abs(distance_to(carved, NDC_BALL) - NDC_BALL_RADIUS).max() <= 2.2 / 47
    assert np.sum(carved[:, 2] < NDC_BALL[2]) > 300  # the face the cameras see, fog or not
    # the front half stays (the cameras look down +z'), the back goes but for a band by the
    # silhouette's edge, where the back lies within CARVE_CELLS of the front (polar angle ≳ 74°)
    assert np.mean(carved[:, 2] > NDC_BALL[2]) < 0.3
    kept = ndc.warp_points(warped_mesh(path, tmp_path, "--threshold", SIGMA_INSIDE / 2,
                                       "--keep-unseen")["xyz"])
    assert distance_to(kept, HIDDEN_NDC).min() < HIDDEN_NDC_RADIUS + 2.2 / 47
    assert np.mean(kept[:, 2] > NDC_BALL[2]) > 0.4

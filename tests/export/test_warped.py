"""export/warped.py and the warped scene models' side of export/mesh.py and export/threshold.py
through `nerf-export --mesh/--points`: analytic balls in NDC (a forward scene) and in the
contracted cube (an unbounded one) come back as points and meshes on those balls in the world
and the data file's frame; the depth calibration, the grid's depths, and the faces no training
view sees."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import plyfile
import pytest

from export import cli, mesh, threshold
from export.format.metadata import build_metadata
from export.format.runtime import open_model
from export.format.scene_model import SceneModel, contract, forward_scene_model, uncontract
from tests.export.analytic import (PLY_COLOR_ATOL, RED, SIGMA_INSIDE, SIZE, distance_to,
                                   render_config, save_model, sphere_graph)
from viewer.camera import look_at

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


def test_a_forward_box_nearer_than_the_near_plane_is_one_line(warped, tmp_path, capsys,
                                                              battery):
    # data frame z = 2 · z_model + 3: the model's z from −1 to 0.5, all before z = 1
    battery.refused(capsys, lambda: cli.main([str(warped["forward"]), "--mesh",
                                              str(tmp_path / "m.ply"), "--box=-1,-1,1,1,1,4"]),
                    "wholly nearer than the forward scene's near plane")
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

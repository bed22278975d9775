"""Analytic scene models for the geometry tests (tests/export/test_mesh.py, test_warped.py):
balls of constant σ as onnx.helper graphs with the project's metadata, which open, render and
mesh like an exported model in milliseconds, where an export of a torch module takes seconds."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from export.format.metadata import encode
from train.procedural import orbit_pose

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


def distance_to(points, center) -> np.ndarray:
    return np.linalg.norm(np.asarray(points, np.float64) - center, axis=-1)

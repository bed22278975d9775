"""The fast field's feature lookup in onnxruntime alone: what one sample's six trilinear
lookups cost, as 3D GridSample (what the exported graph used until session 21; it now looks
each level up in a 2D atlas, train/atlas.py `atlas_lookup`, and bench/bench_frame_ops.py
measures that on a frame's own samples) and as one Gather of a per-cell corner table (an
alternative graph), on random points in the box, one thread (issue 16).

    python bench/bench_gridsample.py                  # 2^18 points, best of 5
    python bench/bench_gridsample.py --points 1000000

The grids have the fast preset's sizes (train.fast.FastConfig: 16³ … 120³, 2 features) and
random values; the lookups do not depend on them. A frame's network time cannot fall below
(occupied samples) × (ns per sample) / (cores), whatever the rest of the graph does.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import onnxruntime as ort
from onnx import TensorProto, helper, numpy_helper

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench.common import show_defaults, table  # noqa: E402

RESOLUTIONS = (16, 24, 36, 54, 80, 120)
FEATURES = 2


def _const(name, value, dtype=np.int64):
    return numpy_helper.from_array(np.asarray(value, dtype), name)


def _model(nodes, inits, n):
    graph = helper.make_graph(
        nodes, "lookup", [helper.make_tensor_value_info("x", TensorProto.FLOAT, [n, 3])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, None)], inits)
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 20)])


def gridsample_model(grids, n):
    """One GridSample-20 per level (trilinear, border, align_corners), as the export was."""
    nodes = [helper.make_node("Reshape", ["x", "shape5"], ["g"])]
    inits = [_const("shape5", [1, n, 1, 1, 3]), _const("shape2", [FEATURES, n])]
    outs = []
    for i, grid in enumerate(grids):
        inits.append(numpy_helper.from_array(grid, f"grid{i}"))
        nodes += [helper.make_node("GridSample", [f"grid{i}", "g"], [f"s{i}"], mode="linear",
                                   padding_mode="border", align_corners=1),
                  helper.make_node("Reshape", [f"s{i}", "shape2"], [f"r{i}"])]
        outs.append(f"r{i}")
    nodes += [helper.make_node("Concat", outs, ["cat"], axis=0),
              helper.make_node("Transpose", ["cat"], ["y"], perm=[1, 0])]
    return _model(nodes, inits, n)


def corner_table_model(grids, n):
    """One table row per cell and level (its 8 corners × features): a single Gather for all
    levels, then the trilinear weights and a sum. Returns (model, table bytes)."""
    rows, offsets, offset = [], [], 0
    for grid in grids:
        r, f = grid.shape[-1], grid[0]  # [C, D, H, W]; x indexes W, y H, z D
        corners = [f[:, dz:r - 1 + dz, dy:r - 1 + dy, dx:r - 1 + dx]
                   for dz in (0, 1) for dy in (0, 1) for dx in (0, 1)]
        rows.append(np.stack(corners).transpose(2, 3, 4, 0, 1).reshape(-1, 8 * FEATURES))
        offsets.append(offset)
        offset += (r - 1) ** 3
    corner_table = np.concatenate(rows).astype(np.float32)
    L = len(grids)
    res = np.array([[g.shape[-1]] for g in grids], np.float32)
    inits = [numpy_helper.from_array(corner_table, "table"),
             numpy_helper.from_array((res - 1) / 2, "scale"),
             numpy_helper.from_array(res - 1, "top"), numpy_helper.from_array(res - 2, "last"),
             numpy_helper.from_array(np.zeros(1, np.float32), "zero"),
             numpy_helper.from_array(np.float32(1.0).reshape(()), "one"),
             _const("strides", [[1, g.shape[-1] - 1, (g.shape[-1] - 1) ** 2] for g in grids]),
             _const("offsets", offsets), _const("ax1", [1]), _const("axm1", [-1]),
             _const("ax2", [2]), _const("shape4", [n, L, 1, 4]), _const("wshape", [n, L, 8, 1]),
             _const("tshape", [n, L, 8, FEATURES]), _const("oshape", [n, L * FEATURES])]
    N = helper.make_node
    nodes = [
        N("Unsqueeze", ["x", "ax1"], ["x1"]), N("Add", ["x1", "one"], ["xp"]),
        N("Mul", ["xp", "scale"], ["u"]), N("Clip", ["u", "zero"], ["u0"]),
        N("Min", ["u0", "top"], ["uc"]), N("Floor", ["uc"], ["fl"]),
        N("Min", ["fl", "last"], ["cellf"]), N("Sub", ["uc", "cellf"], ["fr"]),
        N("Cast", ["cellf"], ["cell"], to=TensorProto.INT64),
        N("Mul", ["cell", "strides"], ["cs"]), N("ReduceSum", ["cs", "axm1"], ["lin"], keepdims=0),
        N("Add", ["lin", "offsets"], ["idx"]), N("Gather", ["table", "idx"], ["rows"], axis=0),
        N("Sub", ["one", "fr"], ["gr"]),
        N("Split", ["fr"], ["fx", "fy", "fz"], axis=2, num_outputs=3),
        N("Split", ["gr"], ["gx", "gy", "gz"], axis=2, num_outputs=3),
        N("Concat", ["gx", "fx"], ["wx"], axis=2), N("Concat", ["gy", "fy"], ["wy"], axis=2),
        N("Concat", ["gz", "fz"], ["wz"], axis=2),
        N("Unsqueeze", ["wy", "axm1"], ["wy1"]), N("Unsqueeze", ["wx", "ax2"], ["wx1"]),
        N("Mul", ["wy1", "wx1"], ["wyx"]), N("Reshape", ["wyx", "shape4"], ["wyx4"]),
        N("Unsqueeze", ["wz", "axm1"], ["wz1"]), N("Mul", ["wz1", "wyx4"], ["w8"]),
        N("Reshape", ["w8", "wshape"], ["w"]), N("Reshape", ["rows", "tshape"], ["rt"]),
        N("Mul", ["rt", "w"], ["prod"]), N("ReduceSum", ["prod", "ax2"], ["feat"], keepdims=0),
        N("Reshape", ["feat", "oshape"], ["y"]),
    ]
    return _model(nodes, inits, n), corner_table.nbytes


def best_seconds(model, points, repeats):
    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    session = ort.InferenceSession(model.SerializeToString(), options,
                                   providers=["CPUExecutionProvider"])
    out = session.run(None, {"x": points})[0]
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        session.run(None, {"x": points})
        best = min(best, time.perf_counter() - start)
    return out, best


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--points", type=int, default=2**18, help="points per call (default: 2^18)")
    p.add_argument("--repeats", type=int, default=5, help="best of this many (default: 5)")
    args = show_defaults(p).parse_args()
    rng = np.random.default_rng(0)
    grids = [rng.standard_normal((1, FEATURES, r, r, r)).astype(np.float32)
             for r in RESOLUTIONS]
    points = rng.uniform(-1, 1, (args.points, 3)).astype(np.float32)
    reference, seconds = best_seconds(gridsample_model(grids, args.points), points, args.repeats)
    model, table_bytes = corner_table_model(grids, args.points)
    corner, corner_seconds = best_seconds(model, points, args.repeats)
    per = 1e9 / args.points
    print(f"onnxruntime {ort.__version__}, {args.points} points, 1 thread, best of "
          f"{args.repeats}")
    print(table(["lookup", "ns per sample (6 levels)", "× GridSample", "extra memory",
                 "max |Δ| vs GridSample"],
                [["GridSample-20 per level", f"{seconds * per:.0f}", "1.00", "", ""],
                 ["corner table, one Gather", f"{corner_seconds * per:.0f}",
                  f"{corner_seconds / seconds:.2f}", f"{table_bytes / 2**20:.0f} MiB",
                  f"{np.abs(corner - reference).max():.1e}"]]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

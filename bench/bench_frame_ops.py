"""Where onnxruntime spends the exact frame's time, on the frame's own samples (issue 26).

    python bench/bench_frame_ops.py bench/out/llff_fern_8_900s_s20/model.onnx

Renders the model's first training camera at its own size with the exact pipeline of
`nerf-view --headless` (viewer.pipeline.ScenePipeline: occupancy skipping, no early stop) and
records every network call (the evaluated samples, in the pipeline's ray-major order). Then:

1. **Operators**: `--profile-calls` of those calls (from the middle of the frame) again in a
   profiling onnxruntime session; the kernel time by operator type and the heaviest nodes
   (each GridSample node is one grid level's lookup).
2. **Chunk** (`--chunks`): all of the frame's calls replayed as recorded in calls of each
   size: how many samples a call suits the caches (the MLPs' activations are 64 wide).
3. **Order** (`--orders`): all of the frame's calls replayed in chunks of the pipeline's size,
   as recorded and with each block's samples sorted by depth slice (the points' z, quantised
   to `--bins`; stable, so pixel order holds within a slice) and by z then y band: whether
   the lookups are bound by the grids' memory (then sorting by slice would pay) or by the
   work per point. The rounds alternate.
4. **Against** (`--against OTHER.onnx`): all of the frame's calls replayed through this model
   and through another export of the same checkpoint (an older exporter's graph), rounds
   alternating: what a change of the graph buys on the frame's own samples, and how far the
   two agree.

Random points in the box (session 17's profile) defeat every cache; a frame's samples do not,
so this is the profile that says what an exact frame costs.
"""

from __future__ import annotations

import argparse
import collections
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench.common import machine, show_defaults, table  # noqa: E402
from export.format.cli import int_list  # noqa: E402
from export.format.runtime import DEFAULT_CHUNK, default_threads, open_model  # noqa: E402
from viewer.headless import camera_pose  # noqa: E402
from viewer.pipeline import RenderSettings, ScenePipeline  # noqa: E402

BLOCK_SAMPLES = 360_000
"""Samples sorted together in the order replay: about one pipeline block's evaluated samples
(2^20 candidates at fern's 34 % skipped)."""


def record_frame(model) -> tuple[list[tuple[np.ndarray, np.ndarray]], float, int]:
    """(the frame's network calls as (points, directions), the frame's block time in s, rays)."""
    calls = []
    run_chunk = model.run_chunk

    def recording(points, directions):
        calls.append((np.array(points), np.array(directions)))
        return run_chunk(points, directions)

    model.run_chunk = recording
    try:
        pipeline = ScenePipeline.for_model(model, RenderSettings())
        height, width = pipeline.train_hw
        start = time.perf_counter()
        for _ in pipeline.blocks(camera_pose(model.metadata), height, width):
            pass
        seconds = time.perf_counter() - start
    finally:
        model.run_chunk = run_chunk
    return calls, seconds, height * width


def profile(path: Path, calls, threads: int) -> tuple[list[list], list[list], int, float]:
    """(rows by operator type, rows of the 8 heaviest nodes, samples, wall s)."""
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.enable_profiling = True
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    options.intra_op_num_threads = threads
    with tempfile.TemporaryDirectory(prefix="bench-frame-ops-") as folder:
        options.profile_file_prefix = str(Path(folder) / "profile")
        session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
        names = [i.name for i in session.get_inputs()]
        n, start = 0, time.perf_counter()
        for points, directions in calls:
            session.run(None, {names[0]: points, names[1]: directions})
            n += len(points)
        wall = time.perf_counter() - start
        events = json.loads(Path(session.end_profiling()).read_text())
    by_type, by_node = collections.Counter(), collections.Counter()
    for event in events:
        if event.get("cat") == "Node" and event["name"].endswith("_kernel_time"):
            by_type[event["args"]["op_name"]] += event["dur"]
            by_node[event["name"].removesuffix("_kernel_time")] += event["dur"]
    total = sum(by_type.values()) or 1
    types = [[op, f"{100 * us / total:.1f}", f"{us / n:.3f}"] for op, us in by_type.most_common()]
    nodes = [[node, f"{100 * us / total:.1f}"] for node, us in by_node.most_common(8)]
    return types, nodes, n, wall


def sorted_blocks(points, directions, key) -> tuple[np.ndarray, np.ndarray]:
    """points, directions with each BLOCK_SAMPLES run sorted by key(points) (stable)."""
    out_p, out_d = [], []
    for a in range(0, len(points), BLOCK_SAMPLES):
        p, d = points[a:a + BLOCK_SAMPLES], directions[a:a + BLOCK_SAMPLES]
        order = np.argsort(key(p), kind="stable")
        out_p.append(p[order])
        out_d.append(d[order])
    return np.concatenate(out_p), np.concatenate(out_d)


def replay(model, points, directions, chunk: int = DEFAULT_CHUNK) -> float:
    start = time.perf_counter()
    for a in range(0, len(points), chunk):
        model.run_chunk(points[a:a + chunk], directions[a:a + chunk])
    return time.perf_counter() - start


def replay_against(model, path: Path, other_path: Path, calls, points, directions,
                   threads: int, rounds: int) -> None:
    """Print the frame's replay through `model` and `other_path`, rounds alternating, and
    their largest differences on the middle call."""
    other = open_model(other_path, threads=threads)
    middle = calls[len(calls) // 2]
    ours, theirs = model.run_chunk(*middle), other.run_chunk(*middle)
    difference = [float(np.abs(np.asarray(a) - np.asarray(b)).max()) for a, b in zip(ours, theirs)]
    times = {path: [], other_path: []}
    for _ in range(rounds):
        for name, m in ((other_path, other), (path, model)):
            times[name].append(replay(m, points, directions))
    rows = [[str(name)] + [f"{t:.2f}" for t in ts] + [f"{np.median(ts):.2f}"]
            for name, ts in times.items()]
    print(f"\nthe frame's {len(points):,} samples replayed through each model (s, rounds "
          f"alternating); max |Δrgb| {difference[0]:.1e}, max |Δσ| {difference[1]:.1e} on "
          f"{len(middle[0]):,} of them:")
    print(table(["model"] + [f"round {k + 1}" for k in range(rounds)] + ["median"], rows))
    print(f"median ratio {np.median(times[path]) / np.median(times[other_path]):.3f} "
          f"({path.name} / {other_path.name})")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("model", type=Path, help="a scene model.onnx written by nerf-export")
    p.add_argument("--profile-calls", type=int, default=8,
                   help="network calls profiled, from the middle of the frame")
    p.add_argument("--orders", type=int, default=2,
                   help="rounds of the order replay (0: none)")
    p.add_argument("--bins", type=int, default=256, help="depth slices of the sorted orders")
    p.add_argument("--chunks", type=int_list, default="8192,16384,32768,65536,131072",
                   help="samples a call of the chunk replay, comma-separated")
    p.add_argument("--chunk-rounds", type=int, default=2,
                   help="rounds of the chunk replay (0: none)")
    p.add_argument("--threads", type=int, default=default_threads(),
                   help="onnxruntime threads")
    p.add_argument("--against", type=Path, default=None,
                   help="another export of the same checkpoint to replay the frame through")
    p.add_argument("--against-rounds", type=int, default=4,
                   help="rounds of the replay against --against, alternating")
    args = show_defaults(p).parse_args()
    if not args.model.is_file():
        print(f"skipping: {args.model} not found")
        return 0
    print(f"# {machine()}")
    model = open_model(args.model, threads=args.threads)
    calls, seconds, rays = record_frame(model)
    n = sum(len(c[0]) for c in calls)
    print(f"exact frame {model.metadata['width']}×{model.metadata['height']}: {seconds:.2f} s "
          f"in its blocks, {n:,} samples evaluated ({n / rays:.1f} a ray), "
          f"{seconds / n * 1e6:.3f} µs a sample, {len(calls)} onnxruntime calls")
    middle = len(calls) // 2
    chosen = calls[max(0, middle - args.profile_calls // 2):][:args.profile_calls]
    types, nodes, profiled, wall = profile(args.model, chosen, args.threads)
    print(f"\nprofile of {profiled:,} of its samples ({wall / profiled * 1e6:.3f} µs a sample "
          "under the profiler):")
    print(table(["operator", "% of kernel time", "µs a sample"], types))
    print(table(["node", "% of kernel time"], nodes))
    points = np.concatenate([c[0] for c in calls])
    directions = np.concatenate([c[1] for c in calls])
    if args.against is not None:
        replay_against(model, args.model, args.against, calls, points, directions,
                       args.threads, args.against_rounds)
    if args.chunks and args.chunk_rounds > 0:
        rows = [[f"{chunk:,}"] for chunk in args.chunks]
        for _ in range(args.chunk_rounds):
            for row, chunk in zip(rows, args.chunks):
                row.append(f"{replay(model, points, directions, chunk):.2f}")
        print(f"\nthe frame's {n:,} samples replayed as recorded, by samples a call (s, rounds "
              f"alternating; the viewer's default: {DEFAULT_CHUNK:,}):")
        print(table(["chunk"] + [f"round {k + 1}" for k in range(args.chunk_rounds)], rows))
    if args.orders <= 0:
        return 0
    bins = args.bins

    def slice_of(q):
        return np.floor(np.clip((q[:, 2] + 1) / 2, 0, 1) * bins).astype(np.int64)

    def slice_band(q):  # z slice, then 64 bands of y, then x
        unit = np.clip((q + 1) / 2, 0, 1)
        band = np.floor(unit[:, 1] * 64).astype(np.int64)
        return (slice_of(q) * 64 + band) * 4096 + np.floor(unit[:, 0] * 4095).astype(np.int64)

    orders = {"as recorded (ray-major)": (points, directions),
              "sorted by depth slice": sorted_blocks(points, directions, slice_of),
              "by slice, then y band": sorted_blocks(points, directions, slice_band)}
    rows = [[name] for name in orders]
    for _ in range(args.orders):
        for row, (p_, d_) in zip(rows, orders.values()):
            row.append(f"{replay(model, p_, d_):.2f}")
    print(f"\nthe frame's {n:,} samples replayed in chunks of {DEFAULT_CHUNK} (s, rounds "
          "alternating):")
    print(table(["order"] + [f"round {k + 1}" for k in range(args.orders)], rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Throughput of the exported NeRF MLP: onnxruntime vs torch (eager), and the export time.

    python bench/bench_export.py [--repeats 5] [--chunks 4096 32768 131072] [--threads N]

The handout's NeRF MLP (default NerfConfig, fp32, untrained weights: throughput does not depend
on their values) is exported once with `export.onnx_export.export_model`; then each chunk size
is fed to both backends in turn: one warm-up call, then `--repeats` timed calls; samples/s is
the chunk size over the median call time. Both backends get the same threads (`--threads`, default every
usable core) and the same inputs (points in the scene box, raw directions), and the table also
gives their largest |Δ| on that chunk. Prints the machine, then a markdown table.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout, uninstalled

from bench.common import show_defaults  # noqa: E402

RENDER_CONFIG = {  # only the metadata needs it: a lego-like camera
    "near": 0.667, "far": 2.0, "n_samples": 64, "height": 100, "width": 100,
    "intrinsics": [[138.889, 0.0, 50.0], [0.0, 138.889, 50.0], [0.0, 0.0, 1.0]],
    "poses": [[[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, -1.344],
               [0.0, 0.0, 0.0, 1.0]]],
}


def seconds_per_call(call, repeats: int) -> float:
    """Median seconds of `repeats` calls after one warm-up call (allocations, kernel choice,
    ORT's first-run planning). Timed in blocks, one backend at a time, with a pause before
    each block: ORT's worker threads spin for a while after a run, and interleaved torch
    calls measured 2× slower at 4096 rows for it."""
    time.sleep(0.5)
    call()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        call()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def machine(threads: int) -> list[str]:
    import onnx
    import onnxruntime
    import onnxscript
    import torch

    cpu_name = platform.processor() or "?"
    with contextlib.suppress(OSError):
        names = [line.split(":", 1)[1].strip() for line in open("/proc/cpuinfo")
                 if line.startswith("model name")]
        cpu_name = names[0] if names else cpu_name
    load = f", load average {os.getloadavg()[0]:.1f}" if hasattr(os, "getloadavg") else ""
    return [
        f"- platform: {platform.platform()} ({platform.machine()}), {cpu_name}{load}",
        f"- CPUs: os.cpu_count() = {os.cpu_count()}, usable = {len(os.sched_getaffinity(0))}"
        if hasattr(os, "sched_getaffinity") else f"- CPUs: {os.cpu_count()}",
        f"- threads: torch {threads}, onnxruntime intra-op {threads}",
        f"- python {platform.python_version()}, torch {torch.__version__}, onnxruntime "
        f"{onnxruntime.__version__}, onnx {onnx.__version__}, onnxscript {onnxscript.__version__}",
    ]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5, help="timed calls per cell (median)")
    parser.add_argument("--chunks", type=int, nargs="+", default=[4096, 32768, 131072],
                        help="rows per call")
    parser.add_argument("--threads", type=int, default=None,
                        help="threads for both backends (default: every usable core)")
    args = show_defaults(parser).parse_args(argv)
    if args.repeats < 1 or min(args.chunks) < 1:
        parser.error("--repeats and --chunks must be >= 1")

    import torch

    from export import onnx_export
    from export.format import runtime
    from train.models import NerfConfig, NerfMLP

    threads = args.threads or runtime.default_threads()
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    model = NerfMLP(NerfConfig()).eval()
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "nerf.onnx"
        start = time.perf_counter()
        onnx_export.export_model(model, "nerf", RENDER_CONFIG, {}, path)
        export_seconds = time.perf_counter() - start
        size_mb = path.stat().st_size / 1e6
        onnx_model = runtime.open_model(path, threads=threads)

        rng = np.random.default_rng(0)
        rows = []
        for chunk in args.chunks:
            points = rng.uniform(-1.5, 1.5, (chunk, 3)).astype(np.float32)
            directions = rng.normal(size=(chunk, 3)).astype(np.float32)
            points_t, directions_t = torch.from_numpy(points), torch.from_numpy(directions)

            def run_torch():
                with torch.inference_mode():
                    return model.forward_raw(points_t, directions_t)

            def run_ort():
                return onnx_model.run_chunk(points, directions)

            t_torch = seconds_per_call(run_torch, args.repeats)
            t_ort = seconds_per_call(run_ort, args.repeats)
            (rgb_t, sigma_t), (rgb_o, sigma_o) = run_torch(), run_ort()
            worst = max(np.abs(rgb_o - rgb_t.numpy()).max(),
                        np.abs(sigma_o - sigma_t.numpy()).max())
            rows.append((chunk, t_torch, t_ort, worst))

    print("## nerf-export: onnxruntime vs torch, handout NeRF MLP (NerfConfig(), fp32)\n")
    print("\n".join(machine(threads)))
    print(f"- export (torch.onnx.export dynamo + onnxscript optimize + save): "
          f"{export_seconds:.2f} s, {size_mb:.1f} MB; median of {args.repeats} calls per cell\n")
    print("| chunk | torch ms/call | ORT ms/call | torch samples/s | ORT samples/s | ORT / torch "
          "| max abs Δ |")
    print("| ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    for chunk, t_torch, t_ort, worst in rows:
        print(f"| {chunk} | {1e3 * t_torch:.1f} | {1e3 * t_ort:.1f} | {chunk / t_torch:,.0f} | "
              f"{chunk / t_ort:,.0f} | {t_torch / t_ort:.2f}× | {worst:.1e} |")
    threads_option = f" --threads {args.threads}" if args.threads else ""
    print(f"\ncommand: python bench/bench_export.py --repeats {args.repeats} --chunks "
          f"{' '.join(map(str, args.chunks))}{threads_option}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

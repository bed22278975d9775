"""Viewer frame time at size, split into its stages, against torch's render of the same view.

    python bench/bench_viewer.py                              # fast lego + course, 100² .. 400²
    python bench/bench_viewer.py --sizes 100,200,400,800 --repeats 3
    python bench/bench_viewer.py --models fast --paths exact --sizes 400

Models (--models): `fast` is bench/out/lego_fast.onnx with its checkpoint (--fast-checkpoint;
bench/bench_fast.py makes both); `course` is --course-checkpoint exported here (nerf-export's
code path), or, without one, the handout's NerfMLP randomly initialised (timing of the exact
path does not depend on the weights; the window path's bake does, so it says "random init").
Paths (--paths): `exact` is RenderSettings() (what `nerf-view --headless` renders), `window`
is RenderSettings.for_window() (baked/refined grid + early termination: what the window renders),
`window-int8` the same on a session quantised as `nerf-view --int8` loads it.
Every frame is the first training pose at size × size, K the training camera's scaled
(view_intrinsics). Torch: train.render.render_view (the reference every renderer is tested
against) of the same view in the same process, fp32, no grad; `max |Δ|` is ours − torch over
rgb, depth and opacity (the exact path must stay within the parity tolerance, 1e-4),
`PSNR vs torch` the rgb's, and `× torch` is torch's time / ours. Each number is the best of
--repeats after a warm-up frame; torch runs only up to --torch-max-pixels (its course render
at 400² takes minutes).
Sessions are opened as nerf-view opens a scene model (--threads).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench.common import machine, show_defaults, table  # noqa: E402
from export.format.conventions import psnr_from_mse  # noqa: E402
from export.format.runtime import open_model  # noqa: E402
from export.onnx_export import export_checkpoint  # noqa: E402
from train.checkpoint import build_model, load_checkpoint, save_checkpoint  # noqa: E402
from train.models import NerfConfig, NerfMLP  # noqa: E402
from train.procedural import FAR, NEAR, procedural_intrinsics, procedural_poses  # noqa: E402
from train.render import render_view  # noqa: E402
from viewer.headless import HeadlessRenderer  # noqa: E402
from viewer.pipeline import RenderSettings  # noqa: E402

OUT = Path(__file__).resolve().parent / "out"
PATHS = {"exact": (RenderSettings, "fp32"), "window": (RenderSettings.for_window, "fp32"),
         "window-int8": (RenderSettings.for_window, "int8")}
"""path -> (its render settings, the session's precision: nerf-view --int8 for window-int8)."""


def random_course(folder: Path) -> tuple[Path, Path]:
    """A randomly initialised course NerfMLP (NerfConfig defaults) on the procedural camera."""
    torch.manual_seed(0)
    model = NerfMLP(NerfConfig()).eval()
    render_config = {"near": NEAR, "far": FAR, "n_samples": 64, "height": 100, "width": 100,
                     "intrinsics": procedural_intrinsics(100).tolist(),
                     "poses": procedural_poses(4).tolist(), "scene_center": [0, 0, 0],
                     "scene_radius": 1.0, "background": [0, 0, 0]}
    checkpoint = folder / "course.pt"
    save_checkpoint(checkpoint, kind="nerf", model=model, render_config=render_config,
                    iteration=0)
    return checkpoint, export_checkpoint(checkpoint, folder / "course.onnx")


def best_of(repeats: int, render):
    """(result, seconds, CPU seconds of this process) of the fastest of `repeats` calls. The CPU
    time says more than the wall time on a loaded machine: the same work, however shared."""
    best = None
    for _ in range(repeats):
        start, cpu = time.perf_counter(), time.process_time()
        result = render()
        seconds = time.perf_counter() - start
        if best is None or seconds < best[1]:
            best = (result, seconds, time.process_time() - cpu)
    return best


def torch_frame(model, metadata, pose, K, size: int):
    return render_view(model, pose, K, size, size, metadata["near"], metadata["far"],
                       int(metadata["n_samples"]))


def evaluated(frame) -> str:
    """Samples per ray sent to the network (— for a tree whose Frame does not count them)."""
    value = getattr(frame, "evaluated_per_pixel", None)
    return "—" if value is None else f"{value:.1f}"


def psnr_to(frame, reference) -> float:
    """PSNR (dB) of the frame's rgb against the torch render's."""
    return psnr_from_mse(float(np.mean((frame.rgb - reference.rgb.numpy()) ** 2)))


def max_difference(frame, reference) -> float:
    return max(float(np.abs(frame.rgb - reference.rgb.numpy()).max()),
               float(np.abs(frame.depth - reference.depth.numpy()).max()),
               float(np.abs(frame.opacity - reference.opacity.numpy()).max()))


def bench_model(name: str, onnx_path: Path, checkpoint: Path, args, note: str = "") -> list:
    """The table rows of one model: per size, torch, then each path."""
    torch_model = build_model(load_checkpoint(checkpoint), checkpoint)
    sessions = {}  # precision -> model
    for path in args.paths:
        precision = PATHS[path][1]
        if precision not in sessions:
            sessions[precision] = open_model(onnx_path, threads=args.threads,
                                             precision=precision)
    metadata = next(iter(sessions.values())).metadata
    pose = np.asarray(metadata["poses"][0], np.float64)
    renderers = {}
    for path in args.paths:  # one GL context, shared
        ctx = next(iter(renderers.values())).ctx if renderers else None
        settings, precision = PATHS[path]
        given = {} if path == "exact" else {"bake_threshold": args.bake_threshold}
        renderers[path] = HeadlessRenderer(sessions[precision], settings(**given), ctx=ctx)
    rows = []
    try:
        for renderer in renderers.values():
            renderer.render(pose, 16, 16)  # warm-up: ORT allocations, shader compile
        any_renderer = next(iter(renderers.values()))
        torch_frame(torch_model, metadata, pose, any_renderer.pipeline.intrinsics(16, 16), 16)
        for size in args.sizes:
            K = any_renderer.pipeline.intrinsics(size, size)
            reference = None
            if size * size <= args.torch_max_pixels:
                reference, torch_seconds, torch_cpu = best_of(args.repeats, lambda: torch_frame(
                    torch_model, metadata, pose, K, size))
                rows.append([name + note, f"{size}²", "torch render_view", "", "", "", "",
                             f"{metadata['n_samples']}", f"{1e3 * torch_seconds:.0f}",
                             f"{1e3 * torch_cpu:.0f}", "1.00", "", ""])
            for path, renderer in renderers.items():
                frame, seconds, cpu = best_of(args.repeats,
                                              lambda: renderer.render(pose, size, size))
                ms = frame.times.milliseconds()
                ratio = f"{torch_seconds / seconds:.2f}" if reference is not None else "—"
                diff = f"{max_difference(frame, reference):.1e}" if reference is not None else "—"
                psnr = f"{psnr_to(frame, reference):.1f}" if reference is not None else "—"
                rows.append([name + note, f"{size}²", path, f"{ms['rays']:.0f}",
                             f"{ms['inference']:.0f}", f"{ms['upload']:.0f}",
                             f"{ms['compositing']:.0f}", evaluated(frame),
                             f"{1e3 * seconds:.0f}", f"{1e3 * cpu:.0f}", ratio, diff, psnr])
    finally:
        for renderer in reversed(list(renderers.values())):  # the context's owner last
            renderer.close()
    return rows


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--models", default="fast,course", help="comma-separated: fast, course")
    p.add_argument("--paths", default="exact,window",
                   help="comma-separated: exact, window, window-int8")
    p.add_argument("--sizes", default="100,200,400", help="square render sizes")
    p.add_argument("--repeats", type=int, default=2, help="best of this many frames")
    p.add_argument("--fast-model", type=Path, default=OUT / "lego_fast.onnx")
    p.add_argument("--fast-checkpoint", type=Path,
                   default=OUT / "fast" / "lego_100_300s" / "checkpoint.pt")
    p.add_argument("--course-checkpoint", type=Path, default=None,
                   help="a course checkpoint (default: a randomly initialised NerfMLP)")
    p.add_argument("--course-model", type=Path, default=None,
                   help="its nerf-export (default: exported to a temporary folder; a given "
                        "one keeps its baked grid cached beside it)")
    p.add_argument("--threads", type=int, default=1,
                   help="onnxruntime threads per call (nerf-view's default for scenes: 1, one "
                        "call per core side by side; 2 = one call on both cores)")
    p.add_argument("--bake-threshold", type=float, default=None,
                   help="the window paths' bake threshold (as nerf-view --bake-threshold; "
                        "default: the bake's own)")
    p.add_argument("--torch-max-pixels", type=int, default=200 * 200,
                   help="render torch's reference only up to this many pixels")
    args = show_defaults(p).parse_args()
    args.sizes = [int(s) for s in args.sizes.split(",")]
    args.paths = [s for s in args.paths.split(",") if s]
    models = [s for s in args.models.split(",") if s]
    unknown = set(args.paths) - set(PATHS) | set(models) - {"fast", "course"}
    if unknown:
        p.error(f"unknown model or path: {', '.join(sorted(unknown))}")

    print(f"# viewer frame time at size, best of {args.repeats}; {machine()}")
    print(f"# onnxruntime {__import__('onnxruntime').__version__}, CPU provider\n")
    rows = []
    with tempfile.TemporaryDirectory() as folder:
        if "fast" in models:
            rows += bench_model("fast lego", args.fast_model, args.fast_checkpoint, args)
        if "course" in models:
            if args.course_checkpoint is None:
                checkpoint, onnx_path = random_course(Path(folder))
                note = " (random init)"
            else:
                checkpoint = args.course_checkpoint
                onnx_path = args.course_model or export_checkpoint(
                    checkpoint, Path(folder) / "course.onnx")
                note = ""
            rows += bench_model("course", onnx_path, checkpoint, args, note)
    print(table(["model", "size", "path", "rays ms", "inference ms", "upload ms",
                 "compositing ms", "samples/ray evaluated", "frame ms", "CPU ms", "× torch",
                 "max |Δ| vs torch", "PSNR vs torch dB"], rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""The CPU fast path (issue #6): training to a time budget, iteration cost and viewer frame time,
each against its plain baseline measured in the same run.

    python bench/bench_fast.py                              # everything (~40 min)
    python bench/bench_fast.py --only train --scenes lego --budgets 300  # one 5-min run
    python bench/bench_fast.py --only cost,viewer           # a few minutes

Sections (run one after the other, never in parallel: two heavy jobs on 2 cores slow each
other many times over):

- train:  `nerf-train scene --preset fast --time-budget B` on lego_100.npz for each budget,
          then the procedural scene and the Blender folder at 200×200 with the same preset.
          The budget includes the held-out evaluations (every `eval_every` iterations and
          the initial one), so the PSNR-vs-time curve is honest wall time.
- cost:   seconds per iteration of the course recipe (handout: whole image, fp32) and of the
          fast preset, same process.
- viewer: one 100×100 frame end to end (numpy rays -> onnxruntime per chunk -> GLSL
          compositing) of the fast model and of the course model, against the torch render
          of the same view (`one_forward_pass` for the course model, `render_view` for the
          fast field, and a plain all-samples torch render), with the PSNR of each.
- bake:   the course model's baked occupancy grid and the fast model's own and refined ones
          at several σδ thresholds (fp32 and int8, early stop), every held-out view: frame
          time, PSNR change vs the truth, PSNR vs exact.
- plot:   held-out PSNR against wall time for both presets (the course curve comes from a
          `bench/bench_course.py --run` metrics.json, see --course-metrics).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench.common import machine, show_defaults, table  # noqa: E402
from train.data import split_views  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
DATA = ROOT.parent / "shared/data"
OUT = ROOT / "bench/out/fast"


def train_section(args) -> list[list]:
    from train.data import load_scene
    from train.fit_scene import train_scene, write_scene_outputs
    from train.presets import get_preset

    scenes = set(args.scenes.split(","))
    runs = [("lego_100", DATA / "lego_100.npz", None, b) for b in args.budgets
            if "lego" in scenes]
    if "procedural" in scenes:
        runs.append(("procedural", "procedural", None, args.other_budget))
    if "blender" in scenes:
        runs.append(("lego_blender_200", DATA / "lego_blender_200", 200, args.other_budget))
    rows = []
    for name, source, size, budget in runs:
        scene = load_scene(source, size=size)
        out = OUT / f"{name}_{budget:.0f}s"
        out.mkdir(parents=True, exist_ok=True)
        print(f"\n## {name} ({scene.n_views} views, {scene.W}×{scene.H}), budget {budget:.0f} s")
        preset = get_preset("fast").replace(eval_every=args.eval_every)
        result = train_scene(scene, preset, out_dir=out, time_budget=budget)
        write_scene_outputs(result, scene, None, out)
        firsts = [next((f"{t:.0f}" for t, v in result.time_curve if v >= goal), "-")
                  for goal in (25.0, 28.0)]
        rows.append([name, f"{scene.W}×{scene.H}", f"{budget:.0f}", result.iteration,
                     result.test_psnr, *firsts, str(out.relative_to(ROOT))])
    return rows


def fast_seconds_per_iteration(scene, steps: int) -> float:
    """Mean s/it of the first `steps` fast-preset iterations from a fresh model (the dearest
    phase: the occupancy grid is still the whole visual hull), after 3 warm-up steps."""
    from train.fast import render_rays
    from train.fit_scene import make_model
    from train.optim import make_optimizer
    from train.hull import carve_occupancy, foreground_mask
    from train.perf import autocast, tune_allocator
    from train.presets import get_preset
    from train.rays import get_rays

    tune_allocator()
    preset = get_preset("fast")
    train_idx, _ = split_views(scene.n_views)
    torch.manual_seed(0)
    _, model = make_model(preset, scene, train_idx)
    carve_occupancy(model, scene.images[train_idx], scene.poses[train_idx], scene.intrinsics,
                    scene.background)
    optimizer = make_optimizer(model, preset)
    K = torch.as_tensor(scene.intrinsics, dtype=torch.float32)
    rays = [get_rays(scene.H, scene.W, K, torch.as_tensor(p, dtype=torch.float32))
            for p in scene.poses[train_idx]]
    origins = torch.stack([o for o, _ in rays]).reshape(-1, 3)
    directions = torch.stack([d for _, d in rays]).reshape(-1, 3)
    colours = torch.as_tensor(scene.images[train_idx]).reshape(-1, 3)
    pool = torch.nonzero(foreground_mask(scene.images[train_idx], scene.background)
                         .reshape(-1)).squeeze(1)
    generator = torch.Generator().manual_seed(0)
    times = []
    for step in range(steps + 3):
        start = time.perf_counter()
        index = pool[torch.randint(0, pool.shape[0], (preset.rays_per_batch,),
                                   generator=generator)]
        result = render_rays(model, origins[index], directions[index], scene.near, scene.far,
                             preset.n_samples, perturb=True, generator=generator,
                             autocast=autocast(preset.precision, torch.device("cpu")),
                             intermediates=False, prune_below=preset.prune_below)
        loss = torch.nn.functional.mse_loss(result.rgb, colours[index])
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        if step >= 3:
            times.append(time.perf_counter() - start)
    return sum(times) / len(times)


def cost_section(args) -> list[list]:
    from bench.bench_course import seconds_per_iteration
    from train.data import load_scene

    scene = load_scene(DATA / "lego_100.npz")
    course = seconds_per_iteration(scene, "fp32", args.course_repeats)  # bench_course's loop
    early = fast_seconds_per_iteration(scene, 50)
    rows = [
        ["course (handout: 1 image = 10 000 rays × 64 samples, fp32)", course, "1.00×"],
        ["fast, first 50 iterations (4096 rays × 128 samples, bf16)", early,
         f"{course / early:.0f}×"],
    ]
    metrics = OUT / f"lego_100_{args.budgets[0]:.0f}s/metrics.json"
    if metrics.is_file():
        m = json.loads(metrics.read_text())
        mean = m["seconds"] / m["iterations"]
        rows.append([f"fast, mean over its {m['seconds']:.0f} s lego run (evaluations included)",
                     mean, f"{course / mean:.0f}×"])
    return rows


def _best(fn, repeats):
    best = None
    for _ in range(repeats):
        start = time.perf_counter()
        value = fn()
        wall = time.perf_counter() - start
        if best is None or wall < best[1]:
            best = (value, wall)
    return best


def viewer_rows(label, checkpoint: Path, scene, view: int, repeats: int, early_stop: float,
                folder: Path) -> list[list]:
    from export.onnx_export import export_checkpoint
    from export.format.runtime import open_model
    from train.checkpoint import build_model, load_checkpoint
    from train.fast import FastField, render_rays
    from train.render import render_view
    from export.format.conventions import psnr_from_mse
    from train.rays import get_rays
    from viewer.bake import DEFAULT_SIGMA_DELTA, REFINE_SIGMA_DELTA
    from viewer.headless import HeadlessRenderer
    from viewer.pipeline import RenderSettings

    payload = load_checkpoint(checkpoint)
    model = build_model(payload, checkpoint).eval()
    config = payload["render_config"]
    near, far, n = config["near"], config["far"], config["n_samples"]
    onnx_path = export_checkpoint(checkpoint, folder / f"{label}.onnx")
    onnx_model = open_model(onnx_path)
    pose, K, H, W = scene.poses[view], scene.intrinsics, scene.H, scene.W
    target = scene.images[view]

    def score(rgb):
        return psnr_from_mse(float(np.mean((np.asarray(rgb) - target) ** 2)))

    exact, torch_wall = _best(lambda: render_view(model, pose, K, H, W, near, far, n), repeats)
    exact_rgb = exact.rgb.numpy()
    rows = [[label, "torch reference render (`render_view`)", 1e3 * torch_wall, "1.00×",
             score(exact_rgb), "-"]]
    if isinstance(model, FastField):
        o, d = get_rays(H, W, torch.as_tensor(K, dtype=torch.float32),
                        torch.as_tensor(pose, dtype=torch.float32))

        def plain():
            with torch.no_grad():
                parts = [render_rays(model, oo, dd, near, far, n, use_occupancy=False,
                                     intermediates=False).rgb
                         for oo, dd in zip(o.reshape(-1, 3).split(256), d.reshape(-1, 3).split(256))]
            return torch.cat(parts)
        rgb, wall = _best(plain, repeats)
        rows.append([label, "torch, every sample (no occupancy grid)", 1e3 * wall,
                     f"{torch_wall / wall:.2f}×", score(rgb.reshape(H, W, 3).numpy()), "-"])
    fast = isinstance(model, FastField)
    # (early stop, bake, int8); bake: a model without a grid gets one, the fast field's own
    # is refined (viewer/bake.py)
    variants = [(None, False, False), (early_stop, False, False)]
    if not fast:
        variants.append((None, True, False))
    variants += [(early_stop, True, False), (early_stop, True, True)]
    if fast:
        variants.append((early_stop, False, True))
    int8_model = open_model(onnx_path, precision="int8")
    bake_seconds = {}  # precision -> the first (uncached) bake's time
    for stop, bake, int8 in variants:
        settings = RenderSettings(early_stop=stop, bake=bake)
        start = time.perf_counter()
        with HeadlessRenderer(int8_model if int8 else onnx_model, settings) as renderer:
            if bake:
                bake_seconds.setdefault(int8, time.perf_counter() - start)
            renderer.render(pose, 16, 16)  # warm-up: ORT allocations, shader compile
            frame, wall = _best(lambda: renderer.render(pose, H, W, K), repeats)
        what = "viewer (rays + ORT + GLSL)"
        if bake:
            kind, threshold = (("refined grid", REFINE_SIGMA_DELTA) if fast
                               else ("baked grid", DEFAULT_SIGMA_DELTA))
            what += f", {kind} (σδ > {threshold:g}; baked once in {bake_seconds[int8]:.1f} s)"
        if stop is not None:
            what += f", early stop {stop:g}"
        if int8:
            what += ", int8 (`--int8`)"
        rows.append([label, what, 1e3 * wall, f"{torch_wall / wall:.2f}×", score(frame.rgb),
                     f"{psnr_from_mse(float(np.mean((frame.rgb - exact_rgb) ** 2))):.1f}"])
    return rows


def viewer_section(args) -> list[list]:
    from train.data import load_scene

    scene = load_scene(DATA / "lego_100.npz")
    rows = []
    with tempfile.TemporaryDirectory() as folder:
        for label, checkpoint in (("fast", args.fast_checkpoint),
                                  ("course", args.course_checkpoint)):
            if not checkpoint.is_file():
                print(f"skipping the {label} viewer rows: no checkpoint at {checkpoint} "
                      "(run the train section, or bench/bench_course.py --run)")
                continue
            rows += viewer_rows(label, checkpoint, scene, args.view, args.repeats,
                                args.early_stop, Path(folder))
    return rows


def bake_section(args) -> list[list]:
    """Each model's baked grid at several σδ thresholds (the course model: baked at 64³ and
    refined to 128³; the fast field: its own grid refined), int8 + early stop (the fastest viewer), on every held-out
    view: frame time and PSNR against the truth and the exact render."""
    from train.data import load_scene

    scene = load_scene(DATA / "lego_100.npz")
    rows = []
    for label, checkpoint, thresholds in (("fast", args.fast_checkpoint, args.refine_thresholds),
                                          ("course", args.course_checkpoint,
                                           args.bake_thresholds)):
        if not checkpoint.is_file():
            print(f"skipping the {label} bake rows: no checkpoint at {checkpoint}")
            continue
        rows += _bake_rows(label, checkpoint, thresholds, scene, args)
    return rows


def _bake_rows(label, checkpoint: Path, thresholds, scene, args) -> list[list]:
    from export.onnx_export import export_checkpoint
    from export.format.runtime import open_model
    from train.checkpoint import build_model, load_checkpoint
    from train.render import render_view

    _, views = split_views(scene.n_views)
    payload = load_checkpoint(checkpoint)
    model = build_model(payload, checkpoint).eval()
    config = payload["render_config"]
    exact = {int(v): render_view(model, scene.poses[v], scene.intrinsics, scene.H, scene.W,
                                 config["near"], config["far"], config["n_samples"]).rgb.numpy()
             for v in views}
    rows = []
    with tempfile.TemporaryDirectory() as folder:
        onnx_path = export_checkpoint(checkpoint, Path(folder) / f"{label}.onnx")
        for precision in args.bake_precisions:
            rows += _grid_rows(label, open_model(onnx_path, precision=precision), thresholds,
                               scene, views, exact, args)
    return rows


def _grid_rows(label, onnx_model, thresholds, scene, views, exact, args) -> list[list]:
    """One row per grid, early stop on, every held-out view: the model's own grid unchanged
    (when it has one: the exact viewer) and each baked / refined threshold."""
    from export.format.occupancy import OccupancyGrid
    from export.format.conventions import psnr_from_mse
    from viewer.bake import bake_and_refine, refine_occupancy
    from viewer.headless import HeadlessRenderer
    from viewer.pipeline import RenderSettings, onnx_infer
    from viewer.skipping import SkippingInfer

    def score(a, b):
        return psnr_from_mse(float(np.mean((a - b) ** 2)))

    rows = []
    base = onnx_infer(onnx_model)
    own = OccupancyGrid.from_metadata(onnx_model.metadata)
    for threshold in ([None] if own is not None else []) + list(thresholds):
        if threshold is None:
            grid = own
        elif own is None:
            grid = bake_and_refine(base, onnx_model.metadata, sigma_delta=threshold)
        else:
            grid = refine_occupancy(base, own, onnx_model.metadata, sigma_delta=threshold)
        with HeadlessRenderer(onnx_model, RenderSettings(early_stop=args.early_stop)) as r:
            r.pipeline.infer = SkippingInfer(base, r.pipeline.depths, grid, args.early_stop,
                                             scene_model=r.pipeline.scene_model)
            r.render(scene.poses[views[0]], 16, 16)
            walls, deltas, agreement = [], [], []
            for v in views:
                frame, wall = _best(lambda: r.render(scene.poses[v], scene.H, scene.W,
                                                     scene.intrinsics), args.repeats)
                truth = scene.images[v]
                walls.append(1e3 * wall)
                deltas.append(score(frame.rgb, truth) - score(exact[int(v)], truth))
                agreement.append(score(frame.rgb, exact[int(v)]))
        rows.append([label, onnx_model.precision,
                     "own grid" if threshold is None else f"{threshold:g}",
                     f"{100 * grid.fraction:.1f} %",
                     f"{np.mean(walls):.0f} (max {np.max(walls):.0f})",
                     f"{np.min(deltas):+.3f} … {np.max(deltas):+.3f}",
                     f"{np.min(agreement):.1f}"])
    return rows


def plot_section(args) -> Path:
    from train.plots import plot_psnr_curves

    curves = {}
    # every lego run kept under bench/out/fast (e.g. lego_100_300s, lego_100_900s, or a run
    # of an earlier preset kept for comparison under a descriptive folder name)
    for path in sorted(OUT.glob("lego_100_*/metrics.json")):
        label = "fast: " + path.parent.name.removeprefix("lego_100_").replace("_", " ")
        curves[label] = json.loads(path.read_text())["time_curve"]
    if args.course_metrics.is_file():
        m = json.loads(args.course_metrics.read_text())
        curves[f"course preset ({m['iterations']} iterations)"] = m["time_curve"]
    out = ROOT / "docs/fast_psnr_vs_time.png"
    log_curves = {k: [(max(t, 1.0), v) for t, v in c] for k, c in curves.items()}
    plot_psnr_curves(log_curves, out, title="lego_100: held-out PSNR (5 views) vs wall time, 2 cores",
                     xlabel="wall time (s, log scale; evaluation included)", log_x=True,
                     targets={"goal: 25 dB in 5 min": 25.0, "goal: 28 dB in 15 min": 28.0})
    return out


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--only", default="train,cost,viewer,bake,plot",
                   help="comma-separated sections (train, cost, viewer, bake, plot)")
    p.add_argument("--budgets", default="300,900", help="lego training budgets in seconds")
    p.add_argument("--other-budget", type=float, default=300.0,
                   help="budget for the procedural and Blender-200 runs")
    p.add_argument("--scenes", default="lego,procedural,blender",
                   help="train section: lego (lego_100.npz, each --budgets), procedural and "
                        "blender (lego_blender_200 at 200×200, --other-budget)")
    p.add_argument("--eval-every", type=int, default=100,
                   help="held-out evaluation every N iterations (a denser curve than the "
                        "preset's 500; its time counts against the budget)")
    p.add_argument("--course-repeats", type=int, default=2)
    p.add_argument("--repeats", type=int, default=3, help="viewer: best of this many frames")
    p.add_argument("--view", type=int, default=0, help="viewer: which (held-out) view")
    p.add_argument("--early-stop", type=float, default=1e-3)
    p.add_argument("--bake-thresholds", default="1e-4,0.03,0.05,0.1",
                   help="bake section: σδ thresholds to compare for the course model")
    p.add_argument("--bake-precisions", default="fp32,int8",
                   help="bake section: onnxruntime precisions to run (fp32, int8)")
    p.add_argument("--refine-thresholds", default="0.003,0.01,0.03",
                   help="bake section: σδ thresholds to compare for the fast model's refined grid")
    p.add_argument("--fast-checkpoint", type=Path, default=OUT / "lego_100_300s/checkpoint.pt")
    p.add_argument("--course-checkpoint", type=Path,
                   default=ROOT / "bench/out/course_s1/checkpoint.pt")
    p.add_argument("--course-metrics", type=Path,
                   default=ROOT / "bench/out/course_s1/metrics.json")
    args = show_defaults(p).parse_args()
    args.budgets = [float(b) for b in args.budgets.split(",")]
    args.bake_thresholds = [float(b) for b in args.bake_thresholds.split(",")]
    args.refine_thresholds = [float(b) for b in args.refine_thresholds.split(",")]
    args.bake_precisions = args.bake_precisions.split(",")
    sections = set(args.only.split(","))
    print(f"# bench_fast: {', '.join(sorted(sections))}\n# {machine()}")
    if "train" in sections:
        rows = train_section(args)
        print("\n" + table(["scene", "size", "budget s", "iterations", "held-out PSNR",
                            "s to 25 dB", "s to 28 dB", "outputs"], rows))
    if "cost" in sections:
        rows = cost_section(args)
        print("\n" + table(["recipe", "s / iteration", "fast's speed-up"], rows))
    if "viewer" in sections:
        rows = viewer_section(args)
        print("\n" + table(["model", "renderer (100×100 frame)", "ms", "speed-up vs torch",
                            "PSNR vs truth", "PSNR vs exact render"], rows))
    if "bake" in sections:
        rows = bake_section(args)
        print("\n" + table(["model", "precision", "bake σδ >", "cells occupied",
                            "frame ms (5 views)",
                            "ΔPSNR vs truth (viewer − exact)", "min PSNR vs exact"], rows))
    if "plot" in sections:
        print(f"\nplot: {plot_section(args)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

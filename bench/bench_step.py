"""What one fast-preset training step costs, the grids' gradient two ways, in one process
(issue 26: more steps in the same budget): the baseline is grid_sample's own autograd (its
backward over the per-thread expanded grids, and the full pass looking every visible sample's
features up again after the early-termination probe); the current path is `train.fast`'s
(`GridLookup`: the gradient scattered into each sample's 8 corner cells; the probe's
features taken back).

    python bench/bench_step.py                              # fern images_8, from scratch
    python bench/bench_step.py --checkpoint RUN/checkpoint.pt   # a trained run's occupancy
    python bench/bench_step.py --checkpoint RUN/checkpoint.pt --rays 1024,2048,4096

With --rays, the current lookup at each batch size instead (rays a step, and what a larger
batch buys in rays a second: the grids' Adam costs per step, not per ray). With --backward,
the lookup's backward three ways (session 29): a coarse level's gradient through autograd (its
lookup run again) and every fine grid's gradient a fresh zero grid each step (before); the
coarse backward op called directly; that and the fine grids' buffers kept (`GridGradients`).
With --layout, the grids (and their Adam moments) stored as grid_sample reads them, [1, C, D,
H, W] (before session 30), against depth fastest (`train.grid_gradient.stored_grid`, now);
the occupancy update reads cells z fastest in both (session 29 read the old layout x fastest,
~2 ms a step less: BENCHMARKS.md, "Session 29").

The two alternate, --steps each, --repeats times (these machines drift: a ratio inside one
run is what to read). A fresh model first trains --warmup steps so that the occupancy grid
and early termination prune as they do in a run.
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from bench.common import machine, show_defaults, table  # noqa: E402

DATA = ROOT.parent / "shared" / "data" / "fern"


def grid_sample_autograd(field, x, known=None):
    """The baseline lookup: grid_sample with its own backward, features never reused."""
    return field._lookup(x, tuple(field.grids))


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", type=Path, default=DATA, help="an LLFF folder (or any scene)")
    p.add_argument("--downscale", type=int, default=8, help="its images_N (LLFF folders)")
    p.add_argument("--size", type=int, default=None, help="other scenes: their width")
    p.add_argument("--checkpoint", type=Path, default=None,
                   help="resume this run (its occupancy grid) instead of training --warmup")
    p.add_argument("--warmup", type=int, default=300, help="steps before measuring")
    p.add_argument("--steps", type=int, default=30, help="steps per measurement")
    p.add_argument("--repeats", type=int, default=3, help="measurements of each variant")
    p.add_argument("--rays", default=None,
                   help="comma-separated rays a step: compare batch sizes instead of lookups")
    p.add_argument("--backward", action="store_true",
                   help="compare the lookup's backward (session 29) instead of lookups")
    p.add_argument("--layout", action="store_true",
                   help="compare the grids' layouts (session 30) instead of lookups")
    args = show_defaults(p).parse_args()
    if not args.data.exists():
        print(f"{args.data}: not found (pass --data)", file=sys.stderr)
        return 2

    from train.data import load_scene
    from train.fit_scene import _start
    from train.presets import for_scene_model, get_preset
    from train.steps import choose_step

    llff = (args.data / "poses_bounds.npy").exists()
    scene = load_scene(args.data, split="train", size=args.size,
                       downscale=args.downscale if llff else None,
                       background="black" if llff else "white")
    kind = scene.scene_model.kind if scene.scene_model is not None else "object"
    preset, _ = for_scene_model(get_preset("fast"), kind)
    run = _start(scene, preset, None, None, torch.device("cpu"), args.checkpoint, False)
    step, state, iteration = choose_step(preset), run.state, run.start_iteration
    for _ in range(0 if args.checkpoint else args.warmup):
        iteration += 1
        step(state, iteration)
    if args.rays:
        header, rows = compare_batches(step, state, iteration, args,
                                       [int(r) for r in args.rays.split(",")])
    elif args.backward:
        header, rows = compare_backward(step, state, iteration, args)
    elif args.layout:
        header, rows = compare_layouts(step, state, iteration, args)
    else:
        header, rows = compare_lookups(step, state, iteration, args)
    print(f"{scene.name}: {scene.W}×{scene.H}, {kind}, occupied "
          f"{100 * float(state.model.occupancy.float().mean()):.0f}% after {iteration} steps; "
          f"{machine()}")
    print(table(header, rows))
    return 0


def compare_lookups(step, state, iteration: int, args) -> tuple[list, list]:
    """(header, rows): grid_sample's own autograd against train.fast's lookup."""
    import train.fast as fast

    current = fast.FastField._features
    settings = {name: lambda lookup=lookup: setattr(fast.FastField, "_features", lookup)
                for name, lookup in (("grid_sample autograd (before)", grid_sample_autograd),
                                     ("scatter + probe features (now)", current))}
    try:
        times = alternate(step, state, iteration, settings, args.steps, args.repeats)
    finally:
        fast.FastField._features = current
    base = statistics.median(times["grid_sample autograd (before)"])
    rows = [[name, *_ms(t), round(base / statistics.median(t), 2)] for name, t in times.items()]
    return ["lookup", "ms a step (median)", "best", "speed-up"], rows


def autograddense_grid_grad(x, grid, upstream):
    """The coarse levels' gradient before session 29: autograd over the lookup run again."""
    from train.fast import FastField
    with torch.enable_grad():
        leaf = grid.detach().requires_grad_()
        return torch.autograd.grad(FastField._lookup(x, (leaf,)), leaf, upstream)[0]


def compare_backward(step, state, iteration: int, args) -> tuple[list, list]:
    """(header, rows): the lookup's backward before session 29 and its two savings."""
    import train.grid_gradient as gradient

    direct, kept = gradient.dense_grid_grad, state.model.grid_gradients

    def use(dense, gradients):
        def apply():
            gradient.dense_grid_grad = dense
            state.model.grid_gradients = gradients
        return apply

    settings = {"before: autograd coarse, fresh fine": use(autograddense_grid_grad, None),
                "direct coarse backward": use(direct, None),
                "direct + fine buffers kept (now)": use(direct, kept)}
    try:
        times = alternate(step, state, iteration, settings, args.steps, args.repeats)
    finally:
        use(direct, kept)()
    base = statistics.median(times["before: autograd coarse, fresh fine"])
    rows = [[name, *_ms(t), round(base / statistics.median(t), 3)] for name, t in times.items()]
    return ["backward", "ms a step (median)", "best", "speed-up"], rows


def compare_layouts(step, state, iteration: int, args) -> tuple[list, list]:
    """(header, rows): the grids stored [1, C, D, H, W] and read at the points as they are
    (before) against stored depth fastest and read at the flipped points (now). Switching
    transposes every grid and its Adam moments in place of the parameter's data (untimed)."""
    import train.fast as fast
    import train.grid_gradient as gradient

    model, optimizer = state.model, state.optimizer
    functions = {name: getattr(gradient, name) for name in ("stored_coordinates", "grid_view")}
    same = lambda t: t  # noqa: E731
    layout = ["now"]

    def use(name):
        def apply():
            if layout[0] != name:  # `stored_grid` is its own inverse: one swap both ways
                for grid in model.grids:
                    grid.data = gradient.stored_grid(grid.data)
                    grid.grad = None
                    moments = optimizer.state.get(grid, {})
                    for key in ("exp_avg", "exp_avg_sq"):
                        if key in moments:
                            moments[key] = gradient.stored_grid(moments[key])
                model.grid_gradients = gradient.GridGradients(model.grids)
                layout[0] = name
            for module in (fast, gradient):
                for function, original in functions.items():
                    if hasattr(module, function):
                        setattr(module, function, original if name == "now" else same)
        return apply

    settings = {"[1, C, D, H, W] (before)": use("before"),
                "depth fastest, [1, C, W, H, D] (now)": use("now")}
    try:
        times = alternate(step, state, iteration, settings, args.steps, args.repeats)
    finally:
        use("now")()
    base = statistics.median(times["[1, C, D, H, W] (before)"])
    rows = [[name, *_ms(t), round(base / statistics.median(t), 3)] for name, t in times.items()]
    return ["grids stored", "ms a step (median)", "best", "speed-up"], rows


def compare_batches(step, state, iteration: int, args, batches: list[int]
                    ) -> tuple[list, list]:
    """(header, rows): the current lookup at each batch size, in rays a second too."""
    base_preset = state.preset
    settings = {rays: lambda rays=rays: setattr(
        state, "preset", dataclasses.replace(base_preset, rays_per_batch=rays))
        for rays in batches}
    try:
        times = alternate(step, state, iteration, settings, args.steps, args.repeats)
    finally:
        state.preset = base_preset
    rate = {rays: rays / statistics.median(t) for rays, t in times.items()}
    rows = [[rays, *_ms(t), round(rate[rays]), round(rate[rays] / rate[batches[0]], 2)]
            for rays, t in times.items()]
    return ["rays a step", "ms a step (median)", "best", "rays a second",
            f"vs {batches[0]}"], rows


def _ms(seconds: list[float]) -> list[float]:
    """[median, best] of the measurements, in ms a step."""
    return [round(1e3 * statistics.median(seconds), 1), round(1e3 * min(seconds), 1)]


def alternate(step, state, iteration: int, settings: dict, steps: int, repeats: int) -> dict:
    """{setting: [seconds a step of each measurement]}: `repeats` rounds, each applying every
    setting (a callable) in turn and timing `steps` steps after it."""
    times = {name: [] for name in settings}
    for _ in range(repeats):
        for name, apply in settings.items():
            apply()
            start = time.perf_counter()
            for _ in range(steps):
                iteration += 1
                step(state, iteration)
            times[name].append((time.perf_counter() - start) / steps)
    return times


if __name__ == "__main__":
    sys.exit(main())

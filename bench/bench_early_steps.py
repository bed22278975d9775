"""What a fast-preset step costs against the iteration, from scratch (issue 26: where a time
budget's first minutes go): the preset's own step function in 50-step blocks, no evaluations
or checkpoints in between, beside the share of the occupancy grid still marked occupied.

    python bench/bench_early_steps.py                    # fern images_8, 800 steps (~3 min)
    python bench/bench_early_steps.py --steps 2000 --block 100

The learning rate follows a --time-budget schedule as `nerf-train scene` does. Read the
blocks as ratios to each other (these machines drift within minutes).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from bench.common import machine, show_defaults, table  # noqa: E402

DATA = ROOT.parent / "shared" / "data" / "fern"


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", type=Path, default=DATA, help="an LLFF folder (or any scene)")
    p.add_argument("--downscale", type=int, default=8, help="its images_N (LLFF folders)")
    p.add_argument("--steps", type=int, default=800, help="steps in all")
    p.add_argument("--block", type=int, default=50, help="steps a row")
    p.add_argument("--time-budget", type=float, default=900.0,
                   help="the budget the learning-rate schedule decays over")
    args = show_defaults(p).parse_args()
    if not args.data.exists():
        print(f"{args.data}: not found (pass --data)", file=sys.stderr)
        return 2
    from export.format.scene_model import SceneModel
    from train.data import load_scene
    from train.fit_scene import _start
    from train.optim import anneal_learning_rate
    from train.presets import for_scene_model, get_preset
    from train.steps import choose_step

    scene = load_scene(args.data, downscale=args.downscale)
    kind = (scene.scene_model or SceneModel()).kind
    preset, _ = for_scene_model(get_preset("fast"), kind, set())
    run = _start(scene, preset, None, None, torch.device("cpu"), None, False)
    state, step, field = run.state, choose_step(preset), run.state.model
    print(machine())
    print(f"{scene.name}: {scene.W}×{scene.H}, scene model {kind}, {preset.n_samples} samples, "
          f"{preset.rays_per_batch} rays a step")
    rows, started = [], time.perf_counter()
    block_start = started
    for iteration in range(1, args.steps + 1):
        step(state, iteration)
        anneal_learning_rate(state, iteration, time.perf_counter() - started, args.time_budget)
        if iteration % args.block == 0:
            now = time.perf_counter()
            rows.append([f"{iteration - args.block + 1}–{iteration}",
                         f"{1000 * (now - block_start) / args.block:.1f}",
                         f"{float(field.occupancy.float().mean()):.3f}", f"{now - started:.1f}"])
            print(" ".join(rows[-1]), flush=True)
            block_start = now
    print(table(["steps", "ms a step", "occupancy grid occupied", "s so far"], rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())

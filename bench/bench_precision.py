"""fp32 against bf16 autocast for the fast preset's training step, in one process (the choice
`--precision auto` makes per machine: train/perf.py).

    python bench/bench_precision.py                      # lego_100, 3 rounds of 8 steps each

One training state; after 40 warm-up steps, blocks of 8 `fast_field_step`s alternate between
fp32 and bf16 three times, so both see the same model and the same machine noise. Prints the
ms per step of every block, the best of each and their ratio.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from bench.common import machine, show_defaults  # noqa: E402
from train import fit_scene  # noqa: E402
from train.data import load_scene  # noqa: E402
from train.presets import get_preset  # noqa: E402
from train.steps import choose_step  # noqa: E402


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", default=str(ROOT.parent / "shared/data/lego_100.npz"))
    p.add_argument("--warmup", type=int, default=40)
    p.add_argument("--steps", type=int, default=8, help="steps per block")
    p.add_argument("--rounds", type=int, default=3)
    args = show_defaults(p).parse_args()
    scene = load_scene(args.data)
    preset = get_preset("fast").replace(precision="fp32", iterations=10**6, eval_every=10**9)
    run = fit_scene._start(scene, preset, None, None, torch.device("cpu"), None, False)
    state, step = run.state, choose_step(preset)
    for i in range(args.warmup):
        step(state, i)
    i, times = args.warmup, {"fp32": [], "bf16": []}
    for _ in range(args.rounds):
        for precision in times:
            state.preset = dataclasses.replace(preset, precision=precision)
            start = time.perf_counter()
            for _ in range(args.steps):
                step(state, i)
                i += 1
            times[precision].append((time.perf_counter() - start) / args.steps)
    print(f"# {machine()}")
    for precision, values in times.items():
        print(f"{precision}: " + " / ".join(f"{1000 * v:.0f}" for v in values)
              + f" ms per step; best {1000 * min(values):.0f}")
    print(f"bf16 / fp32 (best): {min(times['bf16']) / min(times['fp32']):.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

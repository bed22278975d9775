"""The forward scenes' finest grid cell, step matched (issue 26): train fern at each
(pixels a cell across x, y : cells a sample step along z) setting of `train.fast`
(PIXELS_PER_CELL, CELLS_PER_SAMPLE) for its own number of steps, the schedule run by
iterations, and score each on the LLFF test views. Quality per step does not depend on how
fast the machine runs; give each setting the steps a time budget buys it (its step-cost
ratio from a run alternating the settings, BENCHMARKS.md "Session 16").

    python bench/bench_grid_cell.py --settings 2:2,1.5:2,1:1 --steps 5542,4700,4900
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from bench.common import machine, run_python, show_defaults, table  # noqa: E402

DATA = ROOT.parent / "shared" / "data" / "fern"
OUT = ROOT / "bench" / "out"

TRAIN = """import sys
import train.fast as fast
fast.PIXELS_PER_CELL, fast.CELLS_PER_SAMPLE = {px}, {z}
from train.cli import main
sys.exit(main({argv!r}))
"""


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", type=Path, default=DATA, help="an LLFF folder")
    p.add_argument("--downscale", type=int, default=8, help="its images_N")
    p.add_argument("--settings", default="2:2,1:1", help="PX:Z pairs, comma-separated")
    p.add_argument("--steps", default="5542,4900", help="steps of each setting, in order")
    p.add_argument("--overwrite", action="store_true", help="replace earlier runs' folders")
    args = show_defaults(p).parse_args()
    settings = [tuple(float(v) for v in s.split(":")) for s in args.settings.split(",")]
    steps = [int(s) for s in args.steps.split(",")]
    if len(steps) != len(settings) or any(len(s) != 2 for s in settings):
        print("--settings and --steps: one PX:Z pair per step count", file=sys.stderr)
        return 2
    if not (args.data / "poses_bounds.npy").exists():
        print(f"{args.data}: not an LLFF folder (no poses_bounds.npy)", file=sys.stderr)
        return 2
    folders = [OUT / f"grid_cell_{args.data.name}_{args.downscale}_{px:g}px_{z:g}z_{n}"
               for (px, z), n in zip(settings, steps)]
    for out in folders:  # all of them before any training, not after the earlier ones
        if out.exists() and not args.overwrite:
            print(f"{out}: exists (pass --overwrite to replace it)", file=sys.stderr)
            return 2
    print(f"# {machine()}")
    rows = []
    for (px, z), n, out in zip(settings, steps, folders):
        argv = ["scene", str(args.data), "--downscale", str(args.downscale), "--preset", "fast",
                "--iterations", str(n), "--out", str(out), "--quiet"]
        if args.overwrite:
            argv.append("--overwrite")
        run_python(["-c", TRAIN.format(px=px, z=z, argv=argv)])
        run_python(["-m", "train", "eval", str(out / "checkpoint.pt"), str(args.data),
                    "--downscale", str(args.downscale), "--split", "test",
                    "--out", str(out / "eval_test"), "--quiet"])
        scored = json.loads((out / "eval_test" / "metrics.json").read_text())
        rows.append([f"{px:g} px", f"{z:g}", n, round(scored["psnr"], 2),
                     round(scored["ssim"], 3)])
    print(table(["finest cell", "cells a sample (z)", "steps", "test PSNR", "test SSIM"], rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())

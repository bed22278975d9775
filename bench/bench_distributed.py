"""Data-parallel training on one machine (issue #17): 1 process × 2 threads against
2 processes × 1 thread (gloo, `--nproc 2`), same preset, same global ray batch, same budget.

    python bench/bench_distributed.py                  # lego_100, 300 s each (~11 min)
    python bench/bench_distributed.py --budget 20      # a quick check that it runs

Each run is `nerf-train scene lego_100.npz --preset fast --time-budget B` in its own
interpreter, one after the other (never in parallel: two heavy jobs on 2 cores slow each other).
Reported per run: iterations, steps/s (iterations / wall seconds, evaluation included, as the
budget counts it) and the held-out PSNR at the end; then the all-reduce volume per step
(parameters × 4 bytes, fp32 gradients) and the bandwidth a ring all-reduce needs at the
measured step rate (2 (N − 1) / N × volume per rank per step), for the README's
"More than one machine" section.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench.common import machine, show_defaults, table  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
DATA = ROOT.parent / "shared/data/lego_100.npz"
OUT = ROOT / "bench/out/distributed"


def run(name: str, budget: float, data: Path, nproc: int, threads: int) -> dict:
    out = OUT / name
    env = {**os.environ, "OMP_NUM_THREADS": str(threads)}
    command = [sys.executable, "-m", "train", "scene", str(data), "--preset", "fast",
               "--time-budget", str(budget), "--out", str(out), "--overwrite", "--quiet",
               "--device", "cpu", "--nproc", str(nproc)]
    print(f"$ OMP_NUM_THREADS={threads} python {' '.join(command[1:])}", flush=True)
    subprocess.run(command, cwd=ROOT, env=env, check=True)
    metrics = json.loads((out / "metrics.json").read_text())
    return {"name": name, "processes": nproc, "threads": threads,
            "iterations": metrics["iterations"], "seconds": metrics["seconds"],
            "steps_per_s": metrics["iterations"] / metrics["seconds"],
            "psnr": metrics["test_psnr"]}


def all_reduce_volume() -> tuple[int, int]:
    """(parameters, bytes per fp32 all-reduce) of the fast preset's field."""
    from train.fast import FastField
    from train.presets import get_preset

    parameters = sum(p.numel() for p in FastField(get_preset("fast").model).parameters())
    return parameters, 4 * parameters


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--budget", type=float, default=300.0, help="seconds per run")
    parser.add_argument("--data", type=Path, default=DATA)
    args = show_defaults(parser).parse_args()
    results = [run("1x2", args.budget, args.data, nproc=1, threads=2),
               run("2x1", args.budget, args.data, nproc=2, threads=1)]
    parameters, volume = all_reduce_volume()
    print(f"\n{machine()}\nlego_100, preset fast, --time-budget {args.budget:.0f} s\n")
    print(table(["processes × threads", "iterations", "steps/s", "held-out PSNR (dB)"],
                [[f"{r['processes']} × {r['threads']}", r["iterations"], r["steps_per_s"],
                  r["psnr"]] for r in results]))
    rate = results[1]["steps_per_s"]
    ring = 2 * (2 - 1) / 2 * volume
    print(f"\nall-reduce per step: {parameters:,} parameters × 4 B = {volume / 1e6:.1f} MB; "
          f"at {rate:.2f} steps/s a 2-rank ring moves {ring * rate / 1e6:.1f} MB/s per rank "
          f"({8 * ring * rate / 1e9:.2f} Gbit/s)")
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / "results.json").write_text(json.dumps(
        {"budget": args.budget, "runs": results, "parameters": parameters,
         "all_reduce_bytes": volume}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())

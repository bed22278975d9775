"""The fast preset at real image sizes (issue 14): train on lego_blender_800's 95 views at 400
and 800 px (5 spread views held out, the `nerf-train scene` default) for a time budget, over
white, then report the held-out PSNR, steps/s, peak memory, the ONNX size and the exact headless
frame time (the default orbit view, at the training size, start-up included).

    python bench/bench_large.py                       # 400 and 800 px, 900 s each
    python bench/bench_large.py --sizes 400 --budget 300

Runs one after the other (never in parallel). Each goes to bench/out/large_<size>_<budget>s/
(refused if it exists: pass --overwrite). What this measures is what the field's capacity (its
finest grid, FastConfig.resolutions) does as the images grow: the held-out views are training
views' neighbours, not the official test split (lego_blender_800 has only the train split).
"""

from __future__ import annotations

import argparse
import json
import resource
import shutil
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from bench.common import machine, run_python, show_defaults, table  # noqa: E402

DATA = ROOT.parent / "shared" / "data" / "lego_blender_800"
OUT = ROOT / "bench" / "out"


def peak_child_rss_gib() -> float:
    """The largest resident set of any child so far (Linux reports KiB)."""
    return resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 2**20


def one(size: int, budget: float, overwrite: bool) -> list:
    folder = OUT / f"large_{size}_{budget:g}s"
    if folder.exists():
        if not overwrite:
            raise SystemExit(f"{folder} exists: pass --overwrite to replace it")
        shutil.rmtree(folder)
    before = peak_child_rss_gib()
    run_python(["-m", "train", "scene", str(DATA), "--preset", "fast", "--size", str(size),
                "--background", "white", "--time-budget", str(budget), "--out", str(folder),
                "--quiet"])
    memory = peak_child_rss_gib()
    metrics = json.loads((folder / "metrics.json").read_text())
    onnx = folder / "model.onnx"
    run_python(["-m", "export", str(folder / "checkpoint.pt"), "-o", str(onnx)])
    frame = folder / "frame.png"
    frame_seconds = run_python(["-m", "viewer", str(onnx), "--headless", "--out", str(frame),
                                "--width", str(size)])
    steps = int(metrics["iterations"])
    return [f"{size}×{size}", f"{budget:g} s", steps, round(steps / metrics["seconds"], 2),
            metrics["test_psnr"], ", ".join(f"{p:.1f}" for p in metrics["per_view"]),
            f"{memory:.1f}" if memory > before else f"≤ {memory:.1f}",
            round(onnx.stat().st_size / 2**20, 1), round(frame_seconds, 1)]


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sizes", default="400,800", help="training widths (default: 400,800)")
    p.add_argument("--budget", type=float, default=900.0,
                   help="training seconds per size (default: 900)")
    p.add_argument("--overwrite", action="store_true", help="replace earlier runs' folders")
    args = show_defaults(p).parse_args()
    if not DATA.is_dir():
        print(f"skipping: {DATA} not found")
        return 0
    print(f"# {machine()}")
    header = ["size", "budget", "steps", "steps/s", "held-out PSNR (5 views)", "per view",
              "peak RSS GiB", "ONNX MiB", "nerf-view frame s (with start-up)"]
    rows = []
    for size in args.sizes.split(","):
        rows.append(one(int(size), args.budget, args.overwrite))
        print(table(header, rows[-1:]), flush=True)  # each size's row as soon as it is known
    print(table(header, rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""A 360° capture with its room around it (issue 26): the unbounded scene model against the box.

The capture is the rendered room of `train/room.py` (`room_transforms`: 48 views on a ring
around a textured pillar inside a 4 × 4 × 3 m textured room, a nerfstudio transforms.json, the
LLFF split: every 8th view from the first is a test view). No real 360° capture is in the shared
data and only PyPI and npm are reachable, so this is the one we make; its cameras are exact, so
what the table shows is the scene model, not the poses.

    python bench/bench_unbounded.py                          # unbounded and object, 300 s each
    python bench/bench_unbounded.py --budgets 900 --scenes unbounded --plot docs/room_psnr_vs_time.png \
        --figure docs/room_test_view.jpg

Runs one after the other (two heavy jobs on 2 cores spoil both). Each goes to
bench/out/room_<scene>_<budget>s/ (refused if it exists: --overwrite); the capture to
bench/out/room_capture/ (made once). Checkpoints are scored on the test views after training
(bench_protocol.train_with_snapshots), so scoring costs the run nothing; "wall s" is the
training command's whole wall time.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from bench.bench_protocol import figure, snapshot_curve, train_with_snapshots  # noqa: E402
from bench.common import machine, plot_curves, run_python, show_defaults, table  # noqa: E402
from train.room import room_transforms  # noqa: E402

OUT = ROOT / "bench" / "out"


def capture(views: int, width: int, height: int) -> Path:
    folder = OUT / f"room_capture_{views}_{width}x{height}"
    if not (folder / "transforms.json").exists():
        staging = folder.with_name(folder.name + ".partial")
        shutil.rmtree(staging, ignore_errors=True)
        room_transforms(staging, views, width, height)
        staging.rename(folder)
    return folder / "transforms.json"


def score(checkpoint: Path, data: Path, out: Path) -> dict:
    run_python(["-m", "train", "eval", str(checkpoint), str(data), "--split", "test",
                "--out", str(out), "--quiet"])
    return json.loads((out / "metrics.json").read_text())


def one(data: Path, scene: str, budget: float, overwrite: bool, snapshot_every: float
        ) -> tuple[list, list]:
    """(table row, [(seconds, iteration, test PSNR, test SSIM)] for each snapshot)."""
    folder = OUT / f"room_{scene}_{budget:g}s"
    if overwrite and folder.exists():
        shutil.rmtree(folder)
    start = time.perf_counter()
    train_with_snapshots(
        ["-m", "train", "scene", str(data), "--preset", "fast", "--scene", scene,
         "--time-budget", str(budget), "--out", str(folder),
         "--checkpoint-every", str(snapshot_every), "--quiet"],
        folder / "checkpoint.pt", folder / "snapshots")
    wall = time.perf_counter() - start
    metrics = json.loads((folder / "metrics.json").read_text())
    curve = snapshot_curve(folder, snapshot_every,
                           lambda checkpoint, out: score(checkpoint, data, out))
    result = json.loads((folder / "eval_test" / "metrics.json").read_text())
    row = [scene, f"{budget:g} s", metrics.get("iterations", "?"), round(wall),
           f"{100 * (wall / budget - 1):+.1f}%", len(result["per_view"]), result["psnr"],
           result["ssim"]]
    return row, curve


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenes", default="unbounded,object",
                   help="scene models to train (`nerf-train scene --scene`), comma-separated")
    p.add_argument("--budgets", default="300", help="training seconds per run, comma-separated")
    p.add_argument("--views", type=int, default=48, help="views of the capture")
    p.add_argument("--width", type=int, default=200, help="their width")
    p.add_argument("--height", type=int, default=150, help="their height")
    p.add_argument("--overwrite", action="store_true", help="replace earlier runs' folders")
    p.add_argument("--snapshot-every", type=float, default=150.0,
                   help="seconds between the checkpoints scored on the test views")
    p.add_argument("--plot", type=Path, default=None, help="write PSNR/SSIM vs time here")
    p.add_argument("--figure", type=Path, default=None,
                   help="write the last run's test view, its image and a turntable frame here")
    args = show_defaults(p).parse_args()
    print(f"# {machine()}")
    data = capture(args.views, args.width, args.height)
    rows, curves = [], {}
    for budget in args.budgets.split(","):
        for scene in args.scenes.split(","):
            row, curve = one(data, scene, float(budget), args.overwrite, args.snapshot_every)
            rows.append(row)
            curves[f"{scene}, {float(budget):g} s"] = curve
            print(table(["seconds", "iteration", "test PSNR", "test SSIM"],
                        [[round(c[0]), c[1], c[2], c[3]] for c in curve]), flush=True)
    print(table(["scene model", "budget", "iterations", "wall s", "vs budget", "test views",
                 "test PSNR", "test SSIM"], rows))
    if args.plot is not None:
        plot_curves(curves, args.plot, "the room, 360°: every 8th view held out",
                    "test views", None)
    if args.figure is not None:
        figure(OUT / f"room_{args.scenes.split(',')[-1]}_{float(args.budgets.split(',')[-1]):g}s",
               args.figure)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

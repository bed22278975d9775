"""Real captures on the field's protocol (issue 26): train the fast preset on an LLFF folder's
train split (every view but 0, 8, 16, …), score its test views with `nerf-train eval` (PSNR,
SSIM) at the same size, against training wall time, beside the NeRF paper's numbers for fern.

    python bench/bench_llff.py                                  # fern, images_8, 900 s
    python bench/bench_llff.py --budgets 300,900 --plot docs/fern_psnr_vs_time.png \
        --figure docs/fern_test_view.jpg
    python bench/bench_llff.py --train-args '--distortion-weight 0' --tag nodist
    python bench/bench_llff.py --tag s20 --from-runs --plot docs/fern_psnr_vs_time.png \
        --figure docs/fern_test_view.jpg     # plot and figure of finished runs, no training

Runs one after the other (two heavy jobs on 2 cores spoil both). Each run goes to
bench/out/llff_<scene>_<downscale>_<budget>s[_tag]/ (refused if it exists: --overwrite). The
run writes checkpoint.pt every --snapshot-every seconds; each is hard-linked as it appears and
scored on the test views after training (bench_protocol.train_with_snapshots), so scoring
costs the run nothing. The table's "wall s" is the training command's whole wall time
(loading, every evaluation and the last one included): what --time-budget promises to hold.
"""

from __future__ import annotations

import argparse
import json
import shlex
import shutil
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from bench.bench_protocol import figure, snapshot_curve, train_with_snapshots  # noqa: E402
from bench.common import machine, plot_curves, run_python, show_defaults, table  # noqa: E402

DATA = ROOT.parent / "shared" / "data" / "fern"
OUT = ROOT / "bench" / "out"
NERF_PAPER = {"fern": (25.17, 0.792)}
"""PSNR, SSIM of the NeRF paper's per-scene table (Mildenhall et al. 2020, LLFF at 504×378)."""


def score(checkpoint: Path, data: Path, downscale: int, out: Path) -> dict:
    run_python(["-m", "train", "eval", str(checkpoint), str(data), "--split", "test",
                "--downscale", str(downscale), "--out", str(out), "--quiet"])
    return json.loads((out / "metrics.json").read_text())


def run_folder(data: Path, downscale: int, budget: float, tag: str) -> Path:
    return OUT / f"llff_{data.name}_{downscale}_{budget:g}s{'_' + tag if tag else ''}"


def one(data: Path, downscale: int, budget: float, overwrite: bool, snapshot_every: float,
        train_args: list[str], tag: str) -> tuple[list, list]:
    """(table row, [(seconds, iteration, test PSNR, test SSIM)] for each snapshot)."""
    folder = run_folder(data, downscale, budget, tag)
    if overwrite and folder.exists():
        shutil.rmtree(folder)
    start = time.perf_counter()
    train_with_snapshots(
        ["-m", "train", "scene", str(data), "--preset", "fast", "--downscale", str(downscale),
         "--time-budget", str(budget), "--out", str(folder),
         "--checkpoint-every", str(snapshot_every), "--quiet", *train_args],
        folder / "checkpoint.pt", folder / "snapshots")
    wall = time.perf_counter() - start
    metrics = json.loads((folder / "metrics.json").read_text())
    curve = snapshot_curve(folder, snapshot_every,
                           lambda checkpoint, out: score(checkpoint, data, downscale, out))
    result = json.loads((folder / "eval_test" / "metrics.json").read_text())
    row = [data.name, f"images_{downscale}", f"{budget:g} s", " ".join(train_args) or "-",
           metrics.get("iterations", "?"), round(wall), f"{100 * (wall / budget - 1):+.1f}%",
           len(result["per_view"]), result["psnr"], ssim(result["ssim"])]
    return row, curve


def ssim(value: float) -> str:
    """SSIM to 4 places: the table's 2 showed session 31's 0.7953 as the goal's "0.80"."""
    return f"{value:.4f}"


def finished_curve(folder: Path) -> list:
    """The curve `one` wrote to folder/test_curve.json; a missing one ends the script (exit 2)."""
    path = folder / "test_curve.json"
    if not path.is_file():
        print(f"{path}: not found (no finished run there; run without --from-runs)",
              file=sys.stderr)
        raise SystemExit(2)
    print(f"{folder.name}:")
    return json.loads(path.read_text())


def curve_table(curve: list) -> str:
    return table(["seconds", "iteration", "test PSNR", "test SSIM"],
                 [[round(c[0]), c[1], c[2], ssim(c[3])] for c in curve])


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", type=Path, default=DATA, help="an LLFF (or COLMAP) folder")
    p.add_argument("--downscale", type=int, default=8, help="its images_N")
    p.add_argument("--budgets", default="900",
                   help="training seconds per run, comma-separated")
    p.add_argument("--overwrite", action="store_true", help="replace earlier runs' folders")
    p.add_argument("--snapshot-every", type=float, default=150.0,
                   help="seconds between the checkpoints scored on the test views")
    p.add_argument("--plot", type=Path, default=None, help="write PSNR/SSIM vs time here")
    p.add_argument("--train-args", default="",
                   help="extra `nerf-train scene` options for every run")
    p.add_argument("--tag", default="", help="suffix of the run folders (for --train-args runs)")
    p.add_argument("--figure", type=Path, default=None,
                   help="write the last run's test view 8, its photo and a spiral frame here")
    p.add_argument("--from-runs", action="store_true",
                   help="train nothing: read the curves of the finished runs (their "
                        "test_curve.json) for --plot and --figure")
    args = show_defaults(p).parse_args()
    if not args.data.is_dir():
        print(f"skipping: {args.data} not found")
        return 0
    print(f"# {machine()}")
    rows, curves = [], {}
    for budget in args.budgets.split(","):
        if args.from_runs:
            curve = finished_curve(run_folder(args.data, args.downscale, float(budget), args.tag))
        else:
            row, curve = one(args.data, args.downscale, float(budget), args.overwrite,
                             args.snapshot_every, shlex.split(args.train_args), args.tag)
            rows.append(row)
        curves[f"{args.data.name}, {float(budget):g} s {args.tag}".strip()] = curve
        print(curve_table(curve), flush=True)
    if rows:
        print(table(["scene", "images", "budget", "options", "iterations", "wall s",
                     "vs budget", "test views", "test PSNR", "test SSIM"], rows))
    if args.plot is not None:
        reference = NERF_PAPER.get(args.data.name)
        plot_curves(curves, args.plot, f"{args.data.name}: every 8th view held out",
                    "LLFF test views",
                    None if reference is None else ("NeRF paper, a GPU-day", *reference))
    if args.figure is not None:
        figure(run_folder(args.data, args.downscale, float(args.budgets.split(",")[-1]),
                          args.tag), args.figure, camera_path="spiral")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

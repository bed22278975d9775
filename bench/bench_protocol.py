"""The field's protocol (issue 14): train the fast preset on lego_blender_200's train split, then
score the 50 official test views with `nerf-train eval` (PSNR, SSIM) at the same size.

    python bench/bench_protocol.py                                  # 100 px, white, 300 s
    python bench/bench_protocol.py --sizes 100,200 --backgrounds white,black --budgets 300,900
    python bench/bench_protocol.py --plot docs/protocol_psnr_vs_time.png   # + the curve

Runs one after the other (never in parallel: two heavy jobs on 2 cores slow each other many
times over). Each run goes to bench/out/protocol_<size>_<background>_<budget>s/ (refused if it
exists: pass --overwrite). Prints one table row per run, and with --snapshot-every S (default
60) the test-view PSNR/SSIM against wall time: the run writes checkpoint.pt every S seconds
(atomically, by rename), the bench hard-links each one as it appears (free: no copy, no pause
of the run), and scores every snapshot after training, so the scoring costs the run nothing.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import torch  # noqa: E402

from bench.common import machine, plot_curves, run_python, show_defaults, table  # noqa: E402

DATA = ROOT.parent / "shared" / "data" / "lego_blender_200"
OUT = ROOT / "bench" / "out"


def train_with_snapshots(args: list[str], checkpoint: Path, snapshots: Path) -> None:
    """Run training; hard-link every checkpoint.pt it renames into place into `snapshots`."""
    print("$", " ".join(args), flush=True)
    snapshots.mkdir(parents=True, exist_ok=True)
    seen = None
    with subprocess.Popen([sys.executable, *args], cwd=ROOT) as process:
        while True:
            done = process.poll() is not None
            try:
                stat = checkpoint.stat()
            except FileNotFoundError:
                stat = None
            if stat is not None and (stat.st_ino, stat.st_mtime_ns) != seen:
                seen = (stat.st_ino, stat.st_mtime_ns)
                target = snapshots / f"checkpoint_{len(list(snapshots.iterdir())):03d}.pt"
                os.link(checkpoint, target)
            if done:
                break
            time.sleep(0.5)
    if process.returncode != 0:
        raise SystemExit(f"training failed with exit code {process.returncode}")


def snapshot_curve(folder: Path, snapshot_every: float, score) -> list:
    """[(seconds, iteration, test PSNR, test SSIM)] of the run in `folder`: each snapshot
    `train_with_snapshots` kept (not the untrained model, the same weights again or a save
    soon after one), then the final checkpoint; score(checkpoint, out folder) -> metrics.
    Written to folder/test_curve.json; the final checkpoint's metrics are the last scored
    into folder/eval_test."""
    curve = []
    for snapshot in sorted((folder / "snapshots").glob("checkpoint_*.pt")):
        payload = torch.load(snapshot, map_location="cpu", weights_only=False)
        seconds, iteration = float(payload["metrics"].get("seconds", 0.0)), payload["iteration"]
        if iteration == 0 or (curve and (iteration == curve[-1][1]
                                         or seconds - curve[-1][0] < 0.9 * snapshot_every)):
            continue
        result = score(snapshot, folder / "eval_snapshots" / snapshot.stem)
        curve.append((seconds, iteration, result["psnr"], result["ssim"]))
    metrics = json.loads((folder / "metrics.json").read_text())
    result = score(folder / "checkpoint.pt", folder / "eval_test")
    curve.append((float(metrics["seconds"]), metrics["iterations"], result["psnr"],
                  result["ssim"]))
    (folder / "test_curve.json").write_text(json.dumps(curve))
    return curve


def figure(folder: Path, path: Path, camera_path: str = "orbit") -> None:
    """A test view rendered from the exported model (`nerf-view --headless --poses` of the
    cameras `nerf-train eval` wrote to eval_test/) beside the held-out image, and a frame of
    `nerf-view --path camera_path` (orbit: a turntable; spiral: LLFF's), side by side: what
    the README shows."""
    import numpy as np
    from PIL import Image, ImageDraw

    model = folder / "model.onnx"
    run_python(["-m", "export", str(folder / "checkpoint.pt"), "-o", str(model)])
    views = folder / "figure_views.npz"
    run_python(["-m", "viewer", str(model), "--headless", "--poses",
                str(folder / "eval_test" / "cameras.npz"), "--out", str(views)])
    frames = folder / f"figure_{camera_path}"
    run_python(["-m", "viewer", str(model), "--headless", "--path", camera_path, "--seconds", "1",
                "--fps", "8", "--out", str(frames)])
    rendered = np.load(views)["images"]
    truth = np.load(folder / "eval_test" / "cameras.npz")["images"]
    index = min(1, len(rendered) - 1)  # test view 8 where there is one
    path_frame = np.asarray(Image.open(sorted(frames.glob("*.png"))[3]).convert("RGB"))
    tiles = [np.clip(rendered[index][..., :3], 0, 1) * 255, np.clip(truth[index][..., :3], 0, 1)
             * 255, path_frame]
    per_view = json.loads((folder / "eval_test" / "metrics.json").read_text())["per_view"]
    name, psnr = per_view[index]["name"], per_view[index]["psnr"]
    labels = [f"render of {name} ({psnr:.2f} dB)", f"{name}, held out",
              f"{camera_path} path frame"]
    band = 24
    sheet = Image.new("RGB", (sum(t.shape[1] for t in tiles), band + tiles[0].shape[0]), "white")
    draw, x = ImageDraw.Draw(sheet), 0
    for tile, label in zip(tiles, labels):
        sheet.paste(Image.fromarray(tile.astype(np.uint8)), (x, band))
        draw.text((x + 6, 6), label, fill="black")
        x += tile.shape[1]
    sheet.save(path, quality=92)
    print(f"figure -> {path}")


def score(checkpoint: Path, size: int, background: str, out: Path) -> dict:
    run_python(["-m", "train", "eval", str(checkpoint), str(DATA), "--split", "test", "--size",
                str(size), "--background", background, "--out", str(out), "--quiet"])
    return json.loads((out / "metrics.json").read_text())


def one(size: int, background: str, budget: float, overwrite: bool,
        snapshot_every: float, train_args: list[str], tag: str) -> tuple[list, list]:
    """(table row, [(seconds, iteration, test PSNR, test SSIM)] for each snapshot)."""
    folder = OUT / f"protocol_{size}_{background}_{budget:g}s{'_' + tag if tag else ''}"
    if overwrite and folder.exists():
        shutil.rmtree(folder)
    start = time.perf_counter()
    train_with_snapshots(
        ["-m", "train", "scene", str(DATA), "--preset", "fast", "--size", str(size),
         "--background", background, "--time-budget", str(budget), "--out", str(folder),
         "--checkpoint-every", str(snapshot_every), "--quiet", *train_args],
        folder / "checkpoint.pt", folder / "snapshots")
    trained = time.perf_counter() - start
    metrics = json.loads((folder / "metrics.json").read_text())
    score_bg = "white" if background == "random" else background
    curve = []
    for snapshot in sorted((folder / "snapshots").glob("checkpoint_*.pt")):
        payload = torch.load(snapshot, map_location="cpu", weights_only=False)
        seconds, iteration = float(payload["metrics"].get("seconds", 0.0)), payload["iteration"]
        soon = curve and seconds - curve[-1][0] < 0.9 * snapshot_every
        if curve and (iteration == curve[-1][1] or soon):
            continue  # the same weights again, or an evaluation's save soon after a periodic one
        result = score(snapshot, size, score_bg, folder / "eval_snapshots" / snapshot.stem)
        curve.append((seconds, iteration, result["psnr"], result["ssim"]))
    result = score(folder / "checkpoint.pt", size, score_bg, folder / "eval_test")
    (folder / "test_curve.json").write_text(json.dumps(curve))
    row = [f"{size}×{size}", background, f"{budget:g} s", " ".join(train_args) or "-",
           metrics.get("iterations", "?"),
           round(trained), len(result["per_view"]), result["psnr"], result["ssim"]]
    return row, curve


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sizes", default="100", help="training and test widths, comma-separated "
                   "(default: 100)")
    p.add_argument("--backgrounds", default="white",
                   help="white, black, random, comma-separated (default: white)")
    p.add_argument("--budgets", default="300",
                   help="training seconds per run, comma-separated (default: 300)")
    p.add_argument("--overwrite", action="store_true", help="replace earlier runs' folders")
    p.add_argument("--snapshot-every", type=float, default=60.0,
                   help="seconds between the checkpoints scored on the test views (default: 60)")
    p.add_argument("--plot", type=Path, default=None, help="write PSNR/SSIM vs time here")
    p.add_argument("--train-args", default="",
                   help="extra `nerf-train scene` options for every run, e.g. '--tv-weight 0.1'")
    p.add_argument("--tag", default="", help="suffix of the run folders (for --train-args runs)")
    args = show_defaults(p).parse_args()
    if not DATA.is_dir():
        print(f"skipping: {DATA} not found")
        return 0
    print(f"# {machine()}")
    rows, curves = [], {}
    for size in args.sizes.split(","):
        for background in args.backgrounds.split(","):
            for budget in args.budgets.split(","):
                row, curve = one(int(size), background, float(budget), args.overwrite,
                                 args.snapshot_every, shlex.split(args.train_args), args.tag)
                rows.append(row)
                curves[f"{size} px, {background}, {float(budget):g} s"] = curve
                print(table(["seconds", "iteration", "test PSNR", "test SSIM"],
                            [[round(c[0]), c[1], c[2], c[3]] for c in curve]), flush=True)
    print(table(["size", "background", "budget", "options", "iterations", "train wall s",
                 "test views",
                 "test PSNR", "test SSIM"], rows))
    if args.plot is not None:
        plot_curves(curves, args.plot, "lego_blender_200 test split", "50 test views")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

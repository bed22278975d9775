"""Part 2 numbers: seconds per handout (`course`) iteration on this machine, fp32 and bf16,
the projected time of the 3000-iteration recipe, and optionally a real run with its curve.

    python bench/bench_course.py                      # timing only (a few iterations each)
    python bench/bench_course.py --run 300            # + a 300-iteration course run (long)

One iteration = one whole 100×100 training image × 64 samples, forward + backward + Adam.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench.common import machine, show_defaults, table  # noqa: E402
from train.data import load_scene, split_views  # noqa: E402
from train.fit_scene import train_scene, write_scene_outputs  # noqa: E402
from train.models import NerfMLP  # noqa: E402
from train.presets import get_preset  # noqa: E402
from train.rendering import one_forward_pass  # noqa: E402

DATA = Path(__file__).resolve().parent.parent.parent / "shared/data/lego_100.npz"


def seconds_per_iteration(scene, precision: str, repeats: int) -> float:
    preset = get_preset("course")
    torch.manual_seed(0)
    model = NerfMLP(preset.model)
    optimizer = torch.optim.Adam(model.parameters(), lr=preset.lr)
    K = torch.as_tensor(scene.intrinsics)
    train_idx, _ = split_views(scene.n_views)
    times = []
    for i in range(repeats + 1):  # the first is a warm-up
        view = int(train_idx[i % len(train_idx)])
        start = time.perf_counter()
        ctx = (torch.autocast("cpu", dtype=torch.bfloat16) if precision == "bf16"
               else torch.autocast("cpu", enabled=False))
        with ctx:
            result = one_forward_pass(scene.H, scene.W, K, torch.as_tensor(scene.poses[view]),
                                      scene.near, scene.far, preset.n_samples, model)
        loss = torch.nn.functional.mse_loss(result.rgb.float(),
                                            torch.as_tensor(scene.images[view]))
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        if i:
            times.append(time.perf_counter() - start)
    return sum(times) / len(times)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--data", type=Path, default=DATA)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--run", type=int, default=0, help="also train this many course iterations")
    p.add_argument("--precision", default="bf16", help="precision of the --run")
    p.add_argument("--seed", type=int, default=0, help="seed of the --run")
    p.add_argument("--skip-timing", action="store_true", help="only the --run")
    p.add_argument("--out", type=Path, default=Path("bench/out/course"))
    args = show_defaults(p).parse_args()
    scene = load_scene(args.data)
    print(f"# {args.data.name}: {scene.n_views} views at {scene.W}×{scene.H}\n# {machine()}")
    rows = []
    base = None
    for precision in () if args.skip_timing else ("fp32", "bf16"):
        s = seconds_per_iteration(scene, precision, args.repeats)
        base = base or s
        rows.append([precision, s, f"{s * 3000 / 3600:.1f} h", f"{base / s:.2f}×"])
    if rows:
        print(table(["precision", "s / iteration", "3000 iterations", "speed-up"], rows))
    if args.run:
        args.out.mkdir(parents=True, exist_ok=True)
        preset = get_preset("course").replace(iterations=args.run, precision=args.precision,
                                              seed=args.seed)
        result = train_scene(scene, preset, out_dir=args.out)
        write_scene_outputs(result, scene, None, args.out)
        print(f"\ncourse run, {args.run} iterations ({args.precision}, seed {args.seed}): "
              f"held-out PSNR "
              f"{result.test_psnr:.2f} dB in {result.seconds / 60:.1f} min; curve "
              f"{[(i, round(v, 2)) for i, v in result.curve]}\nfigures: {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

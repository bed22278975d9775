"""Part 1 numbers: PSNR after N iterations for L = 0, 2, 6, and our loop vs the plain handout loop.

    python bench/bench_image.py --max-side 192            # 192×149, 10k iterations (~15 min)
    python bench/bench_image.py --max-side 0 --no-baseline  # full 576×448 (long; prints ETA)

The baseline is the handout's loop written out here: encode once, full batch, fp32, Adam.
Ours is `train.fit_image.fit_image` (bf16 autocast on AMX, fp32 weights and evaluation) at
--lr (default 1e-3: at the handout's 5e-4, bf16 ends ~0.3 dB below fp32; twice the step size
makes up for it). Both run in the same process, one after the other, so the ratio is what to
read. Speed-up = baseline seconds / ours seconds for the same iteration count.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch
from tqdm.auto import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench.common import machine, show_defaults, table  # noqa: E402
from train.encoding import positional_encoding  # noqa: E402
from train.fit_image import ImageFitConfig, fit_image, pixel_coordinates  # noqa: E402
from train.images import load_image  # noqa: E402
from export.format.conventions import psnr_from_mse  # noqa: E402
from train.models import ImageMLP, ImageMLPConfig  # noqa: E402
from train.plots import side_by_side  # noqa: E402

DEFAULT_IMAGE = Path(__file__).resolve().parent.parent.parent / "shared/data/starry_night.jpg"


def handout_loop(target, L: int, iterations: int, seed: int = 5670):
    """The plain loop: fp32, full batch, encode once. Returns (psnr, seconds)."""
    torch.manual_seed(seed)
    H, W = target.shape[:2]
    target_t = torch.as_tensor(target).reshape(-1, 3)
    encoded = positional_encoding(pixel_coordinates(H, W), L)
    model = ImageMLP(ImageMLPConfig(L, 128))
    optimizer = torch.optim.Adam(model.parameters(), lr=5e-4)
    start = time.perf_counter()
    for _ in tqdm(range(iterations), desc=f"handout fp32 L={L}", unit="it", dynamic_ncols=True):
        loss = torch.nn.functional.mse_loss(model(encoded), target_t)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    seconds = time.perf_counter() - start
    with torch.no_grad():
        final = psnr_from_mse(torch.mean((model(encoded) - target_t) ** 2))
    return final, seconds


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--image", type=Path, default=DEFAULT_IMAGE)
    p.add_argument("--max-side", type=int, default=192, help="0 = full size")
    p.add_argument("--iterations", type=int, default=10_000)
    p.add_argument("--levels", default="0,2,6")
    p.add_argument("--lr", type=float, default=1e-3, help="our loop's learning rate")
    p.add_argument("--baseline-levels", default="6",
                   help="levels to also run with the plain fp32 loop")
    p.add_argument("--no-baseline", action="store_true")
    p.add_argument("--figure", type=Path, default=Path("bench/out/starry_comparison.png"))
    args = show_defaults(p).parse_args()

    target = load_image(args.image, max_side=args.max_side or None)
    H, W = target.shape[:2]
    levels = [int(v) for v in args.levels.split(",")]
    print(f"# {args.image.name} at {W}×{H}, {args.iterations} iterations\n# {machine()}")
    rows, results = [], {}
    for L in levels:
        r = fit_image(target, ImageFitConfig(num_frequencies=L, iterations=args.iterations,
                                             lr=args.lr), desc=f"ours bf16 L={L}")
        results[L] = r
        rows.append([f"L={L}", f"ours (bf16, lr {args.lr:g})", r.psnr,
                     1000 * r.seconds / args.iterations, "", ""])
    if not args.no_baseline:
        for L in [int(v) for v in args.baseline_levels.split(",")]:
            base_psnr, base_seconds = handout_loop(target, L, args.iterations)
            ours = results.get(L)
            rows.append([f"L={L}", "handout loop (fp32, lr 5e-4)", base_psnr,
                         1000 * base_seconds / args.iterations,
                         f"{base_seconds / ours.seconds:.2f}×" if ours else "",
                         f"{ours.psnr - base_psnr:+.2f}" if ours else ""])
    print()
    print(table(["config", "loop", "PSNR (dB)", "ms / iteration", "speed-up of ours",
                 "ΔPSNR ours − base"], rows))
    args.figure.parent.mkdir(parents=True, exist_ok=True)
    side_by_side([("target", target)]
                 + [(f"L={L}: {r.psnr:.2f} dB", r.reconstruction) for L, r in results.items()],
                 args.figure, curves={f"L={L}": r.curve for L, r in results.items()})
    print(f"\nfigure: {args.figure}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Samples per ray when a trained model is rendered (issue 26): one checkpoint scored on its
test views at multiples of the samples it was trained with (`nerf-train eval --samples`).

    python bench/bench_render_samples.py RUN/checkpoint.pt ../shared/data/fern --eval-args=--downscale=8
    python bench/bench_render_samples.py RUN/checkpoint.pt ../shared/data/lego_blender_200 \\
        --eval-args="--size 100 --background white"

A fast-field run trains on jittered samples, so its field is continuous between them; the
preset's `render_oversampling` (train/presets.py) is what this table chose. Each factor's
scores go to --out/x<factor>/ (refused if --out exists: --overwrite).
"""

from __future__ import annotations

import argparse
import json
import shlex
import shutil
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from bench.common import machine, run_python, show_defaults, table  # noqa: E402


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("checkpoint", type=Path, help="a scene run's checkpoint.pt")
    p.add_argument("data", type=Path, help="the scene it was trained on")
    p.add_argument("--factors", default="1,2,4", help="multiples of the training samples")
    p.add_argument("--eval-args", default="", help="more `nerf-train eval` options")
    p.add_argument("--out", type=Path, default=None,
                   help="where the scores go (default: bench/out/render_samples_<run folder>)")
    p.add_argument("--overwrite", action="store_true", help="replace --out")
    args = show_defaults(p).parse_args()
    if not args.checkpoint.is_file():
        print(f"{args.checkpoint}: no such checkpoint", file=sys.stderr)
        return 2
    from train.checkpoint import load_checkpoint
    config = (load_checkpoint(args.checkpoint).get("render_config") or {}).get("train_config")
    if not isinstance(config, dict) or "n_samples" not in config:
        print(f"{args.checkpoint}: not a scene run's checkpoint", file=sys.stderr)
        return 2
    trained = int(config["n_samples"])
    factors = [float(f) for f in args.factors.split(",")]
    out = args.out or ROOT / "bench" / "out" / f"render_samples_{args.checkpoint.parent.name}"
    if out.exists():
        if not args.overwrite:
            print(f"{out}: exists (pass --overwrite to replace it)", file=sys.stderr)
            return 2
        shutil.rmtree(out)
    rows = []
    for factor in factors:
        samples = max(1, round(trained * factor))
        folder = out / f"x{factor:g}"
        run_python(["-m", "train", "eval", str(args.checkpoint), str(args.data), "--split",
                    "test", "--samples", str(samples), "--out", str(folder), "--quiet",
                    *shlex.split(args.eval_args)])
        metrics = json.loads((folder / "metrics.json").read_text())
        rows.append([f"×{factor:g}", samples, f"{metrics['psnr']:.2f}",
                     f"{metrics['ssim']:.4f}", f"{metrics['seconds']:.1f}"])
    print(f"# {args.checkpoint} (trained with {trained} samples a ray) on {args.data}, "
          f"the test split; {machine()}")
    print(table(["render samples", "per ray", "test PSNR", "test SSIM", "eval s"], rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())

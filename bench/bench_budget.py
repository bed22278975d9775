"""Does `--time-budget T` hold? (issue 26: "wall time within 5 % of the budget"). Runs
`nerf-train scene DATA --preset fast --time-budget T` for each scene and budget and prints the
command's wall time (process start to exit, as a person with a stopwatch sees it) beside the
budget and the run's own clock (metrics.json "seconds").

    python bench/bench_budget.py                          # fern and procedural, 60/120/300 s
    python bench/bench_budget.py --scenes fern --budgets 60 \\
        --code new=. --code old=/tmp/old_worktree                 # the same runs on two checkouts

`--code LABEL=PATH` runs the checkout at PATH (`python -m train` there, with this
environment's packages), so old and new code run in one session, alternating per budget (the
machine's speed drifts: compare rows of one table). Runs go one after the other into
bench/out/budget_<scene>_<T>s_<label>/ (refused if one exists: --overwrite).
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from bench.common import machine, run_python, show_defaults, table  # noqa: E402

SCENES = {
    "fern": [str(ROOT.parent / "shared" / "data" / "fern"), "--downscale", "8"],
    "procedural": ["procedural"],
}
"""The scenes by name: nerf-train scene's data arguments."""
OUT = ROOT / "bench" / "out"


def main() -> int:
    p = show_defaults(argparse.ArgumentParser(description=__doc__.split("\n\n")[0]))
    p.add_argument("--scenes", default="fern,procedural", help="comma-separated: "
                   + ", ".join(SCENES))
    p.add_argument("--budgets", default="60,120,300", help="comma-separated seconds")
    p.add_argument("--code", action="append", metavar="LABEL=PATH",
                   help="a checkout to run (repeatable; default: this one, as 'this')")
    p.add_argument("--overwrite", action="store_true", help="replace earlier runs' folders")
    args = p.parse_args()
    scenes = args.scenes.split(",")
    unknown = [s for s in scenes if s not in SCENES]
    if unknown:
        p.error(f"--scenes: unknown {unknown}; choose from {sorted(SCENES)}")
    codes = dict(c.split("=", 1) for c in (args.code or [f"this={ROOT}"]))
    budgets = [float(b) for b in args.budgets.split(",")]
    print(machine(), flush=True)
    rows = []
    for scene in scenes:
        for budget in budgets:
            for label, path in codes.items():
                rows.append(_run(scene, budget, label, Path(path).resolve(), args.overwrite))
                print(table(HEADER, rows[-1:]), flush=True)
    print(table(HEADER, rows))
    return 0


HEADER = ["scene", "budget s", "code", "steps", "run's clock s", "wall s", "wall vs budget"]


def _run(scene: str, budget: float, label: str, code: Path, overwrite: bool) -> list:
    out = OUT / f"budget_{scene}_{budget:g}s_{label}"
    if out.exists():
        if not overwrite:
            raise SystemExit(f"{out} exists (--overwrite to replace it)")
        shutil.rmtree(out)
    wall = run_python(["-m", "train", "scene", *SCENES[scene], "--preset", "fast",
                       "--time-budget", f"{budget:g}", "--out", str(out), "--quiet"], cwd=code)
    metrics = json.loads((out / "metrics.json").read_text())
    return [scene, f"{budget:g}", label, metrics["iterations"], f"{metrics['seconds']:.1f}",
            f"{wall:.1f}", f"{100 * (wall / budget - 1):+.1f} %"]


if __name__ == "__main__":
    raise SystemExit(main())

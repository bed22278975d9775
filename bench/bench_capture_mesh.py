"""`nerf-export --mesh` of a real capture (a forward or unbounded scene model): how far the mesh
lies from the true surfaces, by the rule that picks its threshold and drops what no view sees.

    python bench/bench_capture_mesh.py RUN/model.onnx                 # a model of the room

The model must have been trained on the rendered room of `train/room.py` (`room_transforms`,
e.g. `bench/bench_unbounded.py`'s capture): its walls, floor, ceiling and pillar are known, and
the transforms.json's frame, where the mesh is written, is the room's (metres). Rows, one
`nerf-export --mesh` each (the σ grid evaluated again every time, timed as the CLI runs):

- `silhouette`: the threshold objects get (`calibrate_on_training_views`, the silhouettes of
  12 training views), faces kept: what `--mesh` did for a capture before depth calibration;
- `depth, --keep-unseen`: the depth-calibrated threshold, every face;
- `depth, seen faces` (the default): the faces some training view sees kept
  (`export.warped.seen_by_views`);
- `points`: `nerf-export --points`, the expected depth of every training view's opaque rays.

Columns: vertices (points), and the distance from each to the nearest true surface (the room's
box from inside, the pillar's from outside): median, 90th percentile, share within 5 / 10 /
25 cm. Prints the machine and the table.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout, uninstalled

import plyfile  # noqa: E402

from bench.common import machine, show_defaults, table  # noqa: E402
from export import cli, mesh  # noqa: E402
from export.format.occupancy import OccupancyGrid  # noqa: E402
from export.format.runtime import open_model  # noqa: E402
from export.format.scene_model import SceneModel  # noqa: E402
from train.room import PILLAR, ROOM  # noqa: E402


def box_surface_distance(points: np.ndarray, box: np.ndarray) -> np.ndarray:
    """[n] distance from points [n, 3] to the surface of the box [[min], [max]]."""
    lower, upper = box
    inside = np.all((points >= lower) & (points <= upper), axis=1)
    to_faces = np.min(np.minimum(points - lower, upper - points), axis=1)
    return np.where(inside, to_faces,
                    np.linalg.norm(points - np.clip(points, lower, upper), axis=1))


def room_distances(path: Path) -> np.ndarray:
    vertex = plyfile.PlyData.read(str(path))["vertex"]
    points = np.stack([vertex[k] for k in "xyz"], axis=1).astype(np.float64)
    return np.minimum(box_surface_distance(points, ROOM), box_surface_distance(points, PILLAR))


def silhouette_threshold(model_path: Path, resolution: int) -> float:
    """The σ `calibrate_on_training_views` picks on the grid `--mesh` evaluates."""
    model = open_model(model_path)
    occupancy = OccupancyGrid.from_metadata(model.metadata)
    scene_model = SceneModel.from_dict(model.metadata.get("scene_model"))
    infer = cli.grid_infer(model, scene_model, None, cli.DEFAULT_CHUNK)
    grid = mesh.evaluate_sigma(infer, mesh.scene_box(model.metadata, occupancy), resolution,
                               occupancy)
    return cli.calibrate_on_training_views(model, grid).threshold


def main(argv: list[str] | None = None) -> int:
    parser = show_defaults(argparse.ArgumentParser(description=__doc__.splitlines()[0]))
    parser.add_argument("model", type=Path, help="model.onnx of the room (unbounded or forward)")
    parser.add_argument("--resolution", type=int, default=mesh.DEFAULT_RESOLUTION)
    args = parser.parse_args(argv)
    print(machine())
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench-capture-mesh-") as folder:
        by_silhouette = silhouette_threshold(args.model, args.resolution)
        variants = [("silhouette", ["--threshold", f"{by_silhouette:.6g}", "--keep-unseen"]),
                    ("depth, --keep-unseen", ["--keep-unseen"]),
                    ("depth, seen faces", [])]
        variants.append(("points (`--points`)", None))
        for name, extra in variants:
            out = Path(folder) / "geometry.ply"
            start = time.perf_counter()
            cli.main([str(args.model), "--points", str(out)] if extra is None else
                     [str(args.model), "--mesh", str(out), "--resolution", str(args.resolution),
                      *extra])
            seconds = time.perf_counter() - start
            d = room_distances(out)
            rows.append([name, f"{len(d):,}", f"{100 * np.median(d):.1f}",
                         f"{100 * np.percentile(d, 90):.1f}",
                         *(f"{100 * np.mean(d < r):.1f}" for r in (0.05, 0.10, 0.25)),
                         f"{seconds:.1f}"])
    print(table(["rule", "vertices", "median cm", "90 % cm", "≤ 5 cm %", "≤ 10 cm %",
                 "≤ 25 cm %", "s"], rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())

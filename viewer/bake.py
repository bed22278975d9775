"""An occupancy grid baked from a model that carries none (the course NeRF), cached on disk.

The fast field exports its own occupancy grid (exact: its density is zero outside it). The
handout's MLP has no such grid, and a 100×100 frame costs 640 000 network evaluations. Baking
probes σ once per model on a G³ grid over the scene box (scene_center ± scene_radius from the
metadata) and keeps the cells where any probe is non-negligible, dilated by one cell; the
viewer then evaluates only samples in those cells (viewer/skipping.py).

This is an approximation for such models, so it is opt-in headless and on in the window:
what it drops is (a) density below `sigma_delta` per sample step inside empty-looking cells
and (b) everything outside the box (floaters behind the cameras' scene sphere). bench/
bench_fast.py measures the PSNR it costs (see BENCHMARKS.md).

The grid is cached next to the ONNX file as `<model>.onnx.occupancy.npz` (an int8 session,
`nerf-view --int8`, has its own `.int8.occupancy.npz`), keyed by the model file's SHA-256 and
the bake parameters, so it is baked once per model and rebaked
when the model changes. A folder that cannot be written just means no cache.
"""

from __future__ import annotations

import hashlib
import zipfile
from pathlib import Path

import numpy as np

from export.files import atomic_path
from export.runtime import OccupancyGrid

CACHE_SUFFIX = ".occupancy.npz"
DEFAULT_RESOLUTION = 64
DEFAULT_PROBES = 8
DEFAULT_SIGMA_DELTA = 0.05
"""A probe counts as occupied when σ · δ (δ: the model's sample spacing; α ≈ σδ per sample)
exceeds this (`nerf-view --bake-threshold`). Measured on the course model (BENCHMARKS.md):
1e-4 keeps 47.7 % of the cells, 0.05 keeps 23 % and halves the frame; what it drops is thin
fog, which raises PSNR vs the truth by 0 to +0.15 dB (35–50 dB from the exact frame)."""


def _file_digest(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def probe_points(resolution: int, probes: int, center, radius: float, seed: int = 0):
    """[G³·probes, 3] world points: `probes` jittered points in every cell (cell-major)."""
    G = resolution
    rng = np.random.default_rng(seed)
    idx = np.stack(np.meshgrid(*[np.arange(G)] * 3, indexing="ij"), -1).reshape(-1, 1, 3)
    jitter = rng.random((idx.shape[0], probes, 3), dtype=np.float32)
    x = (idx + jitter) / G * 2.0 - 1.0
    return (x * np.float32(radius) + np.asarray(center, np.float32)).reshape(-1, 3)


def bake_occupancy(infer, metadata: dict, resolution: int = DEFAULT_RESOLUTION,
                   probes: int = DEFAULT_PROBES, sigma_delta: float = DEFAULT_SIGMA_DELTA,
                   batch: int = 2**18) -> OccupancyGrid:
    """Probe σ with `infer(points, directions) -> (rgb, sigma)` and threshold it.

    metadata: the model's (scene_center, scene_radius, near, far, n_samples).
    """
    G = int(resolution)
    center = np.asarray(metadata["scene_center"], np.float32)
    radius = float(metadata["scene_radius"])
    delta = (float(metadata["far"]) - float(metadata["near"])) / int(metadata["n_samples"])
    points = probe_points(G, probes, center, radius)
    sigma = np.empty(points.shape[0], np.float32)
    direction = np.zeros((1, 3), np.float32)
    direction[0, 2] = 1.0  # the handout's σ does not depend on the view direction
    for start in range(0, points.shape[0], batch):
        part = points[start:start + batch]
        _, s = infer(part, np.broadcast_to(direction, part.shape))
        sigma[start:start + batch] = np.asarray(s).reshape(-1)
    occupied = (np.maximum(sigma, 0.0) * delta > sigma_delta).reshape(G, G, G, probes).any(-1)
    # dilate by one cell (26-neighbourhood) so surfaces between probes are not clipped
    padded = np.pad(occupied, 1)
    dilated = np.zeros_like(occupied)
    for dx in range(3):
        for dy in range(3):
            for dz in range(3):
                dilated |= padded[dx:dx + G, dy:dy + G, dz:dz + G]
    return OccupancyGrid(dilated, center, radius)


def cache_path(model_path: str | Path, precision: str = "fp32") -> Path:
    """`<model>.onnx.occupancy.npz` (`<model>.onnx.int8.occupancy.npz` for a quantised
    session, which sees slightly different density)."""
    model_path = Path(model_path)
    tag = "" if precision == "fp32" else f".{precision}"
    return model_path.with_name(model_path.name + tag + CACHE_SUFFIX)


def cached_occupancy(model, infer, resolution: int = DEFAULT_RESOLUTION,
                     probes: int = DEFAULT_PROBES, sigma_delta: float = DEFAULT_SIGMA_DELTA,
                     log=print) -> OccupancyGrid:
    """The baked grid of an opened OnnxModel: from its cache when the key matches, else
    baked now (and cached when the folder is writable)."""
    path = Path(model.path)
    key = f"{_file_digest(path)}:{resolution}:{probes}:{sigma_delta:g}"
    cache = cache_path(path, getattr(model, "precision", "fp32"))  # int8: a file of its own
    if cache.is_file():
        try:
            with np.load(cache, allow_pickle=False) as data:
                if str(data["key"]) == key:
                    return OccupancyGrid(data["grid"], data["center"], data["radius"])
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile):
            pass  # unreadable or stale: bake again
    log(f"baking an occupancy grid for {path.name} ({resolution}³ cells, {probes} probes "
        "each; once per model)")
    grid = bake_occupancy(infer, model.metadata, resolution, probes, sigma_delta)
    try:
        with atomic_path(cache) as tmp:
            with open(tmp, "wb") as f:
                np.savez_compressed(f, key=np.array(key), grid=grid.grid, center=grid.center,
                                    radius=np.asarray(grid.radius, np.float32))
        log(f"  {100 * grid.fraction:.1f}% occupied; cached in {cache}")
    except OSError as error:
        log(f"  {100 * grid.fraction:.1f}% occupied; not cached ({cache}: "
            f"{error.strerror or error})")
    return grid

"""Occupancy grids baked once per model and cached on disk: one for a model that carries
none (the course NeRF), a finer one for a model whose own grid is coarse (the fast field).

The handout's MLP has no grid, and a 100×100 frame costs 640 000 network evaluations. Baking
probes σ once per model on a G³ grid over the scene box (scene_center ± scene_radius from the
metadata; an unbounded model's contracted cube ±2) and keeps the cells where any probe is non-negligible, dilated by one cell, then
refines that grid as below (2G)³; the viewer then evaluates only samples in those cells
(viewer/skipping.py).

The fast field exports its own 64³ grid, which is exact (its density is zero outside it) but
conservative: the training keeps a cell while a density EMA exceeds its threshold and then
dilates it by one cell, so most of the samples it lets through are nearly transparent.
Refining it (`refine_occupancy`) probes each of its occupied cells as 2³ half-size cells and
keeps those where some probe is non-negligible, without dilation (8 probes per half-size
cell cover it closely).

Both are approximations, so they are opt-in headless and on in the window: what a bake drops
is (a) density below `sigma_delta` per sample step inside empty-looking cells and (b) for the
course model, everything outside the box (floaters behind the cameras' scene sphere).
bench/bench_fast.py measures the PSNR it costs (see BENCHMARKS.md).

The grid is cached next to the ONNX file as `<model>.onnx.occupancy.npz` (an int8 session,
`nerf-view --int8`, has its own `.int8.occupancy.npz`), keyed by the model file's SHA-256 and
the bake parameters, so it is baked once per model and rebaked
when the model changes. Where the model's folder cannot be written, the grid is cached in the
user's cache folder instead (`user_cache_path`), and where neither can, it is just not cached.
"""

from __future__ import annotations

import hashlib
import os
import zipfile
from pathlib import Path

import numpy as np

from export.format.errors import UserError, atomic_path, ensure_dir
from export.format.occupancy import OccupancyGrid
from export.format.scene_model import (UNBOUNDED_CENTER, UNBOUNDED_RADIUS, SceneModel,
                                       step_scale)

CACHE_SUFFIX = ".occupancy.npz"
DEFAULT_RESOLUTION = 64
DEFAULT_PROBES = 8
DEFAULT_SIGMA_DELTA = 0.05
"""A probe counts as occupied when σ · δ (δ: the model's sample spacing; α ≈ σδ per sample)
exceeds this (`nerf-view --bake-threshold`), in both stages of a bake (64³ dilated, then its
occupied cells at 128³). Measured on a course Lego model (BENCHMARKS.md, session 11; held-out
PSNR 21.53 dB exact): 0.05 keeps 8.2 % of the 128³ cells, 7.7 samples a ray of 64, PSNR
within ±0.02 dB per view (the 64³ stage alone: 14.7 samples); 0.2 keeps 5.2 %, 5.0 samples,
−0.14 … +0.16 dB. What a
threshold drops is density below it per sample, summed along a ray: a soft medium (σδ ≈ 0.1
per sample over many samples) disappears at 0.2, so the default stays low."""
REFINE_FACTOR = 2
"""A refined cell is 1/REFINE_FACTOR of the model's own cell per axis."""
REFINE_SIGMA_DELTA = 0.003
"""The refinement's default threshold. Measured on the fast lego model (BENCHMARKS.md): 0.003
keeps 17 % of the box's 128³ cells (its own grid: 25 % at 64³), frames 18 % faster, within
0.022 dB of the exact render's PSNR vs the truth on all 5 held-out views (≥ 62 dB from the
exact frame); 0.01 is faster still but moves PSNR by up to 0.11 dB, 0.03 by up to 0.41 dB
(no dilation here, unlike the course bake)."""


def _file_digest(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def probe_points(resolution: int, probes: int, center, radius, seed: int = 0,
                 cells: np.ndarray | None = None):
    """[n_cells·probes, 3] world points: `probes` jittered points in every cell of a G³ grid
    over center ± radius (one number or per axis), cell-major; only the listed flat cell
    indices (x · G² + y · G + z) when `cells` is given."""
    G = resolution
    rng = np.random.default_rng(seed)
    if cells is None:
        idx = np.stack(np.meshgrid(*[np.arange(G)] * 3, indexing="ij"), -1).reshape(-1, 1, 3)
    else:
        idx = np.stack(np.unravel_index(cells, (G, G, G)), -1).reshape(-1, 1, 3)
    jitter = rng.random((idx.shape[0], probes, 3), dtype=np.float32)
    x = (idx + jitter) / G * 2.0 - 1.0
    return (x * np.asarray(radius, np.float32) + np.asarray(center, np.float32)).reshape(-1, 3)


def _any_probe_occupied(infer, points, probes: int, metadata: dict, sigma_delta: float,
                        batch: int) -> np.ndarray:
    """bool [n_cells]: some probe of the cell (points: cell-major) has σ·δ > sigma_delta; δ
    the sample spacing, an unbounded scene's in the world at each probe (`step_scale`)."""
    scene_model = SceneModel.from_dict(metadata.get("scene_model"))
    delta = scene_model.sample_spacing(int(metadata["n_samples"]), float(metadata["near"]),
                                       float(metadata["far"]))
    if scene_model.contracted:
        delta = (delta * step_scale(points)).astype(np.float32)
    sigma = np.empty(points.shape[0], np.float32)
    direction = np.zeros((1, 3), np.float32)
    direction[0, 2] = 1.0  # neither model's σ depends on the view direction
    for start in range(0, points.shape[0], batch):
        part = points[start:start + batch]
        _, s = infer(part, np.broadcast_to(direction, part.shape))
        sigma[start:start + batch] = np.asarray(s).reshape(-1)
    return (np.maximum(sigma, 0.0) * delta > sigma_delta).reshape(-1, probes).any(-1)


def bake_occupancy(infer, metadata: dict, resolution: int = DEFAULT_RESOLUTION,
                   probes: int = DEFAULT_PROBES, sigma_delta: float = DEFAULT_SIGMA_DELTA,
                   batch: int = 2**18) -> OccupancyGrid:
    """Probe σ with `infer(points, directions) -> (rgb, sigma)` and threshold it.

    metadata: the model's (scene_center, scene_radius, near, far, n_samples).
    """
    G = int(resolution)
    center = np.asarray(metadata["scene_center"], np.float32)
    radius = float(metadata["scene_radius"])
    if SceneModel.from_dict(metadata.get("scene_model")).contracted:  # the contracted cube
        center, radius = np.asarray(UNBOUNDED_CENTER, np.float32), UNBOUNDED_RADIUS
    points = probe_points(G, probes, center, radius)
    occupied = _any_probe_occupied(infer, points, probes, metadata, sigma_delta, batch)
    occupied = occupied.reshape(G, G, G)
    # dilate by one cell (26-neighbourhood) so surfaces between probes are not clipped
    padded = np.pad(occupied, 1)
    dilated = np.zeros_like(occupied)
    for dx in range(3):
        for dy in range(3):
            for dz in range(3):
                dilated |= padded[dx:dx + G, dy:dy + G, dz:dz + G]
    return OccupancyGrid(dilated, center, radius)


def bake_and_refine(infer, metadata: dict, resolution: int = DEFAULT_RESOLUTION,
                    probes: int = DEFAULT_PROBES,
                    sigma_delta: float = DEFAULT_SIGMA_DELTA) -> OccupancyGrid:
    """The grid of a model without one: `bake_occupancy` coarse and dilated (it finds every
    surface), then only its occupied cells probed at REFINE_FACTOR× the resolution
    (`refine_occupancy`), so the fine cells hug the surfaces (BENCHMARKS.md, session 11)."""
    coarse = bake_occupancy(infer, metadata, resolution, probes, sigma_delta)
    return refine_occupancy(infer, coarse, metadata, probes, sigma_delta)


def refine_occupancy(infer, grid: OccupancyGrid, metadata: dict, probes: int = DEFAULT_PROBES,
                     sigma_delta: float = REFINE_SIGMA_DELTA, factor: int = REFINE_FACTOR,
                     batch: int = 2**18) -> OccupancyGrid:
    """A grid `factor`× finer than the model's own `grid`, over the same box, occupied only
    inside its occupied cells and only where some of `probes` probes has σ·δ > sigma_delta
    (not dilated). Probes only the occupied cells (a quarter of the box for lego: ~5 s)."""
    G = grid.grid.shape[0] * int(factor)
    inside = grid.grid
    for axis in range(3):  # each own cell becomes factor³ fine cells
        inside = np.repeat(inside, factor, axis=axis)
    cells = np.flatnonzero(inside)
    points = probe_points(G, probes, grid.center, grid.radius, cells=cells)
    fine = np.zeros(G**3, dtype=bool)
    fine[cells] = _any_probe_occupied(infer, points, probes, metadata, sigma_delta, batch)
    return OccupancyGrid(fine.reshape(G, G, G), grid.center, grid.radius)


def cache_path(model_path: str | Path, precision: str = "fp32") -> Path:
    """`<model>.onnx.occupancy.npz` (`<model>.onnx.int8.occupancy.npz` for a quantised
    session, which sees slightly different density)."""
    model_path = Path(model_path)
    tag = "" if precision == "fp32" else f".{precision}"
    return model_path.with_name(model_path.name + tag + CACHE_SUFFIX)


def cached_occupancy(model, infer, resolution: int = DEFAULT_RESOLUTION,
                     probes: int = DEFAULT_PROBES, sigma_delta: float | None = None,
                     log=print, refine: OccupancyGrid | None = None) -> OccupancyGrid:
    """The baked grid of an opened OnnxModel: from its cache when the key matches, else
    baked now (and cached when the folder is writable). With `refine` (the model's own
    grid), the grid is `refine_occupancy` of it instead (`resolution` does not apply).
    sigma_delta: None = DEFAULT_SIGMA_DELTA, or REFINE_SIGMA_DELTA when refining."""
    path = Path(model.path)
    if refine is None:
        sigma_delta = DEFAULT_SIGMA_DELTA if sigma_delta is None else sigma_delta
        fine = resolution * REFINE_FACTOR
        what = f"bake:{resolution}+refine:{fine}"
        message = (f"({resolution}³ cells, {probes} probes each, then the occupied ones "
                   f"refined to {fine}³; once per model)")
    else:
        sigma_delta = REFINE_SIGMA_DELTA if sigma_delta is None else sigma_delta
        resolution = refine.grid.shape[0] * REFINE_FACTOR
        what = f"refine:{resolution}"
        message = (f"(its own {refine.grid.shape[0]}³ grid refined to {resolution}³, {probes} "
                   "probes per occupied cell; once per model)")
    digest = _file_digest(path)
    key = f"{digest}:{what}:{probes}:{sigma_delta:g}"
    precision = getattr(model, "precision", "fp32")  # int8: a file of its own
    caches = (cache_path(path, precision), user_cache_path(digest, precision))
    for cache in caches:
        grid = _read_cache(cache, key)
        if grid is not None:
            return grid
    log(f"baking an occupancy grid for {path.name} {message}")
    if refine is None:
        grid = bake_and_refine(infer, model.metadata, resolution, probes, sigma_delta)
    else:
        grid = refine_occupancy(infer, refine, model.metadata, probes, sigma_delta)
    reasons = []
    for cache in caches:  # beside the model; where that folder is read-only, the user's cache
        try:
            ensure_dir(cache.parent)
            with atomic_path(cache) as tmp:
                with open(tmp, "wb") as f:
                    np.savez_compressed(f, key=np.array(key), grid=grid.grid,
                                        center=grid.center,
                                        radius=np.asarray(grid.radius, np.float32))
        except (OSError, UserError) as error:
            reasons.append(str(error))
            continue
        log(f"  {100 * grid.fraction:.1f}% occupied; cached in {cache}")
        return grid
    log(f"  {100 * grid.fraction:.1f}% occupied; not cached ({'; '.join(reasons)})")
    return grid


def user_cache_path(digest: str, precision: str = "fp32") -> Path:
    """Where a grid is cached when the model's folder is read-only:
    `$XDG_CACHE_HOME/nerf-onnx/<sha256>[.int8].occupancy.npz` (~/.cache without the variable)."""
    root = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    tag = "" if precision == "fp32" else f".{precision}"
    return root / "nerf-onnx" / f"{digest}{tag}{CACHE_SUFFIX}"


def _read_cache(cache: Path, key: str) -> OccupancyGrid | None:
    """The cached grid when `cache` holds one baked with `key`; None when absent or stale."""
    if not cache.is_file():
        return None
    try:
        with np.load(cache, allow_pickle=False) as data:
            if str(data["key"]) == key:
                return OccupancyGrid(data["grid"], data["center"], data["radius"])
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile):
        pass  # unreadable: bake again
    return None

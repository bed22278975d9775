"""Empty-space skipping and early ray termination for the viewer's inference stage.

Both live in `infer` (see viewer/pipeline.py): the compositor still receives dense
[n_rays, n_samples] rgb and σ, with zeros where a sample was skipped, so the shader and its
parity with the torch reference are untouched.

- Occupancy skipping evaluates only the samples in occupied cells of the model's occupancy
  grid (its metadata). The fast field's density is zero elsewhere by construction of the
  grid, so the frame is the exact render (`train.fast.render_rays`).
- Early termination walks each ray's samples front to back in slabs and stops evaluating a ray
  once its transmittance T falls below `early_stop`: what it could still add is at most T, so the
  colour (and opacity) change by less than `early_stop`.

`SkippingInfer` is a ray-level infer (the convention of viewer/pipeline.py): the pipeline calls
`infer_packed(origins, directions, times)`, so only the samples on each ray's stretch inside the
grid's box are built and looked up, instead of the dense points of every sample, and only the
evaluated samples come back (`Packed`: CSR by ray, what viewer.compositor composites in work ∝
them). `infer_rays` scatters them into the dense layout; `__call__` on dense points gives the
same result.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from export.format.conventions import LAST_DELTA
from export.format.occupancy import OccupancyGrid
from export.format.scene_model import SceneModel, contraction_scale


def box_interval(grid: OccupancyGrid, origins: np.ndarray, directions: np.ndarray):
    """(enter, leave) [n_rays]: the parameters s at which origins + s·directions enters and
    leaves the grid's box (slab test; enter > leave when a ray misses it)."""
    half = np.broadcast_to(grid.radius, (3,))
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        inverse = 1.0 / directions
        a = (grid.center - half - origins) * inverse
        b = (grid.center + half - origins) * inverse
        # fmax/fmin skip the NaNs of 0·inf (a ray parallel to a face, starting on it)
        return np.fmax.reduce(np.fmin(a, b), axis=1), np.fmin.reduce(np.fmax(a, b), axis=1)


@dataclass
class Packed:
    """The evaluated samples of n_rays rays, ray-major and in order along each ray: ray r owns
    entries ray_start[r] .. ray_start[r + 1] − 1. rgb [k, 3], sigma [k] raw (float32); sample
    [k] (int32): each one's index into the shared depths [N]; ray_start [n_rays + 1] (int64)."""

    rgb: np.ndarray
    sigma: np.ndarray
    sample: np.ndarray
    ray_start: np.ndarray

    @classmethod
    def of(cls, n_rays: int, ray, sample, rgb, sigma) -> "Packed":
        """From per-sample ray indices (ray-major, non-decreasing)."""
        ray_start = np.zeros(n_rays + 1, np.int64)
        np.cumsum(np.bincount(ray, minlength=n_rays), out=ray_start[1:])
        return cls(np.asarray(rgb, np.float32).reshape(-1, 3),
                   np.asarray(sigma, np.float32).reshape(-1), np.asarray(sample, np.int32),
                   ray_start)

    def dense(self, n_samples: int) -> tuple[np.ndarray, np.ndarray]:
        """(rgb [n_rays·N, 3], sigma [n_rays·N]): zeros where a sample was not evaluated."""
        n_rays = len(self.ray_start) - 1
        ray = np.repeat(np.arange(n_rays), np.diff(self.ray_start))
        flat = ray * n_samples + self.sample
        rgb = np.zeros((n_rays * n_samples, 3), np.float32)
        sigma = np.zeros(n_rays * n_samples, np.float32)
        rgb[flat], sigma[flat] = self.rgb, self.sigma
        return rgb, sigma


MAX_SLAB = 16
"""The widest slab of early termination's passes (samples of each ray)."""


def contract_columns(x, y, z, stack: bool = False):
    """export.format.scene_model.contract of float32 points given as coordinate columns [k]
    each (what the skipping builds), float32 again: [x', y', z'], or [k, 3] with stack."""
    r = np.maximum(np.maximum(np.abs(x), np.abs(y)), np.abs(z))
    scale = contraction_scale(r)
    columns = [(c * scale).astype(np.float32) for c in (x, y, z)]
    return np.stack(columns, axis=1) if stack else columns


class SkippingInfer:
    """infer(points [n_rays·N, 3], directions [n_rays·N, 3]) -> (rgb, sigma), skipping samples.

    base_infer: the plain per-sample network call (e.g. `onnx_infer(model, chunk)`).
    depths: [N] the pipeline's sample depths (shared by every ray).
    scene_model: an unbounded one's samples are contracted (`SceneModel.warp_samples`) before
    the occupancy lookup and the network, and a ray is no straight line in the grid's space,
    so every sample is a candidate (no slab test); None: not at all.
    """

    def __init__(self, base_infer, depths, occupancy: OccupancyGrid | None = None,
                 early_stop: float | None = None, slab: int = 4,
                 scene_model: SceneModel | None = None):
        self.base_infer = base_infer
        self.contracted = scene_model is not None and scene_model.contracted
        self.depths = np.asarray(depths, dtype=np.float32)
        self.occupancy = occupancy
        self.early_stop = early_stop
        if int(slab) != slab or slab < 1:
            raise ValueError(f"slab must be a positive integer, got {slab!r}")
        self.slab = int(slab)
        n = self.depths.shape[0]
        self.deltas = np.append(np.diff(self.depths), np.float32(LAST_DELTA)).astype(np.float32)
        self.evaluated = 0  # samples sent to the network by the last call
        self.n_samples = n

    def __call__(self, points: np.ndarray, directions: np.ndarray):
        N = self.n_samples
        points = points.reshape(-1, N, 3)
        directions = directions.reshape(-1, N, 3)
        mask = (self._occupied(points) if self.occupancy is not None
                else np.ones(points.shape[:2], dtype=bool))
        ray, sample = np.nonzero(mask)  # ray-major, as _march expects
        packed = self._march(points.shape[0], ray, sample, points[ray, sample],
                             lambda part: directions[ray[part], sample[part]])
        return packed.dense(N)

    def infer_rays(self, origins: np.ndarray, directions: np.ndarray, times=None,
                   view_directions=None):
        """The same as `self(sample_points(origins, directions, depths), ...)` (an unbounded
        scene's points contracted: `SceneModel.warp_samples`), for whole rays:
        origins, directions [n_rays, 3] -> rgb [n_rays·N, 3], sigma [n_rays·N]
        (`infer_packed` scattered into the dense layout)."""
        return self.infer_packed(origins, directions, times, view_directions).dense(
            self.n_samples)

    def infer_packed(self, origins: np.ndarray, directions: np.ndarray, times=None,
                     view_directions=None) -> Packed:
        """The evaluated samples of whole rays: origins, directions [n_rays, 3] -> Packed
        (`evaluate(prepare(...))`).

        A frame never builds the dense [n_rays, N, 3] points and per-sample directions of which
        only a few percent reach the network; the points it does build are the same float32
        o + t·d, bit for bit. times (a viewer.pipeline.StageTimes): the whole call is added to
        times.inference (building the occupied samples is part of skipping them).
        view_directions: [n_rays, 3] what the network sees (a warped scene's world directions,
        export.format.scene_model); None: `directions`.
        """
        start = time.perf_counter()
        packed = self.evaluate(self.prepare(origins, directions, view_directions))
        if times is not None:
            times.inference += time.perf_counter() - start
        return packed

    def prepare(self, origins, directions, view_directions=None) -> tuple:
        """The numpy half of `infer_packed`: the candidate samples of the rays (those in
        occupied cells, or all), for `evaluate`. Touches nothing `evaluate` changes, so the
        pipeline builds the next block's while the network runs on this one's."""
        N = self.n_samples
        origins = np.asarray(origins, np.float32).reshape(-1, 3)
        directions = np.asarray(directions, np.float32).reshape(-1, 3)
        n_rays = origins.shape[0]
        if self.occupancy is not None:  # the occupied samples, built and looked up once
            ray, sample, points = self._occupied_samples(origins, directions)
        else:
            ray, sample = np.divmod(np.arange(n_rays * N), N)
            points = self._points(origins, directions, ray, sample)
        seen = directions if view_directions is None else np.asarray(
            view_directions, np.float32).reshape(-1, 3)
        return n_rays, ray, sample, points, seen

    def evaluate(self, prepared: tuple) -> Packed:
        """The network half of `infer_packed` on what `prepare` returned."""
        n_rays, ray, sample, points, directions = prepared
        return self._march(n_rays, ray, sample, points, lambda part: directions[ray[part]])

    def _march(self, n_rays, ray, sample, points, directions_of) -> Packed:
        """Evaluate the listed samples (ray, sample, points [k, 3]; ray-major order) and
        return those evaluated, packed. directions_of(indices into the list) -> their
        directions [m, 3].

        With early_stop: front to back, one slab of each ray's own listed samples at a time,
        dropping the rays whose transmittance fell below early_stop after each. Slab k holds
        the samples whose rank along their ray (0 = the ray's first listed sample) lies in
        [edges[k], edges[k + 1]), edges 0, slab, 2·slab, 4·slab, … with widths of at most
        MAX_SLAB: short first, where most rays end, wider after, so a long ray costs few
        passes but still stops within MAX_SLAB samples of where it could. Counting from each ray's
        first occupied sample rather than from the near plane (slabs of 16 sample indices
        until session 11) evaluates 20 % fewer samples of the fast Lego model (3.6 a ray at
        400², was 4.4; BENCHMARKS.md). A stable sort groups them, ray order kept."""
        N = self.n_samples
        self.evaluated = 0
        if self.early_stop is None:  # all of them (a slice: no copy)
            rgb, sigma = self._evaluate_samples(slice(None), points, directions_of)
            return Packed.of(n_rays, ray, sample, rgb, sigma)
        rgb = np.zeros((ray.size, 3), np.float32)  # per listed sample, in list order
        sigma = np.zeros(ray.size, np.float32)
        done = np.zeros(ray.size, bool)
        rank = np.arange(ray.size) - np.searchsorted(ray, ray)  # ray-major: from its first
        edges = [0, self.slab]
        while edges[-1] < N:  # doubling widths, at most MAX_SLAB
            edges.append(edges[-1] + min(edges[-1], max(MAX_SLAB, self.slab)))
        slab_of = np.searchsorted(np.asarray(edges[:-1]), rank, side="right") - 1
        order = np.argsort(slab_of, kind="stable")
        bounds = np.searchsorted(slab_of[order], np.arange(len(edges)))
        alive = np.ones(n_rays, dtype=bool)
        optical = np.zeros(n_rays, np.float64)
        for k in range(len(bounds) - 1):
            part = order[bounds[k]:bounds[k + 1]]
            part = part[alive[ray[part]]]
            if part.size:
                rgb[part], sigma[part] = self._evaluate_samples(part, points, directions_of)
                done[part] = True
                tau = np.maximum(sigma[part], 0) * self.deltas[sample[part]]
                optical += np.bincount(ray[part], weights=tau, minlength=n_rays)
            alive &= np.exp(-optical) >= self.early_stop
            if not alive.any():
                break
        return Packed.of(n_rays, ray[done], sample[done], rgb[done], sigma[done])

    def _points(self, origins, directions, ray, sample):
        points = self.depths[sample, None] * directions[ray] + origins[ray]  # sample_points' o + t·d
        return contract_columns(*points.T, stack=True) if self.contracted else points

    def _occupied_samples(self, origins, directions):
        """(ray, sample, points) of the occupied samples, in ray-major order.

        A slab test finds each ray's depth interval inside the grid's box (widened by 1e-3 of
        the depth range): a contiguous run of sample indices per ray, expanded with np.repeat
        (no [n_rays, N] masks). The candidate points are built one coordinate at a time,
        o + t·d in float32 exactly as `sample_points`, and looked up column-wise.
        """
        grid = self.occupancy
        t = self.depths
        n_rays = origins.shape[0]
        if self.contracted:  # the contracted cube holds every sample
            first, last = np.zeros(n_rays, np.int64), np.full(n_rays, len(t), np.int64)
        else:
            enter, leave = box_interval(grid, origins, directions)
            margin = 1e-3 * float(t[-1] - t[0]) if len(t) > 1 else np.inf
            with np.errstate(invalid="ignore"):
                # the candidates of a ray: enter − margin <= t <= leave + margin
                first = np.searchsorted(t, enter - margin, side="left")
                last = np.searchsorted(t, leave + margin, side="right")
        counts = np.maximum(last - first, 0)
        ray = np.repeat(np.arange(n_rays), counts)
        starts = np.cumsum(counts) - counts  # where each ray's run begins in the flat list
        sample = np.arange(ray.size) - np.repeat(starts - first, counts)
        depth = t[sample]
        columns = [depth * np.repeat(directions[:, k], counts) + np.repeat(origins[:, k], counts)
                   for k in range(3)]
        if self.contracted:
            columns = contract_columns(*columns)
        occupied = grid.occupied_columns(*columns)
        points = np.stack([c[occupied] for c in columns], axis=1)
        return ray[occupied], sample[occupied], points

    def _evaluate_samples(self, part, points, directions_of):
        """The network's (rgb [m, 3], sigma [m]) on the listed samples `part` (indices or a
        slice of the list)."""
        chosen = np.ascontiguousarray(points[part])
        if chosen.shape[0] == 0:
            return np.zeros((0, 3), np.float32), np.zeros(0, np.float32)
        rgb, sigma = self.base_infer(chosen, directions_of(part))
        self.evaluated += int(chosen.shape[0])
        return rgb, np.asarray(sigma).reshape(-1)

    def _occupied(self, points: np.ndarray) -> np.ndarray:
        """bool [n_rays, N]: `occupancy.occupied` of each sample, computed only for the samples
        on the part of their ray inside the grid's box (a slab test per ray; the rest cannot
        be occupied). Exact: the box interval is widened a little and every candidate gets
        the full per-point test."""
        n_rays, N = points.shape[:2]
        grid = self.occupancy
        if N < 2 or self.contracted:  # (contracted points: rays are curves, test each)
            return grid.occupied(points)
        t = self.depths - self.depths[0]
        p0 = points[:, 0]
        velocity = (points[:, -1] - p0) / t[-1]  # [n_rays, 3] world units per unit depth
        enter, leave = box_interval(grid, p0, velocity)
        margin = 1e-3 * t[-1]
        candidates = (t >= (enter - margin)[:, None]) & (t <= (leave + margin)[:, None])
        mask = np.zeros((n_rays, N), dtype=bool)
        if candidates.any():
            mask[candidates] = grid.occupied(points[candidates])
        return mask

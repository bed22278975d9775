"""The CPU-first scene model: multiresolution dense feature grids + tiny MLPs + occupancy grid.

Why this field: on 2 cores the handout's 8×256 MLP costs ~1.2 MFLOP per sample; trilinear
lookups into a few dense grids followed by two 64-wide layers cost ~20× less, and the grids
learn local detail in a few hundred steps (the idea of instant-ngp / DVGO, without hashing:
at 100–200 px a 128³ finest level already matches the pixel footprint). Every op here exists
in ONNX, so the model exports as it trains: the trilinear lookups as GridSample, in the graph
(and in every render of a trained model) as one bilinear 2D lookup a level of an atlas of its
depth slices (train/atlas.py), which onnxruntime runs ~2.5× faster than the 3D lookup.

An occupancy grid (a [G, G, G] bitfield over the same box, a buffer of the module so it travels
in the checkpoint and the ONNX metadata) marks the cells that can hold density; samples in
empty cells are skipped while training and rendering.

Length (~490 lines): the field (grids, MLPs, occupancy, TV) and the packed renderer that
training and evaluation share; the gradient of its training lookup is train/grid_gradient.py,
the lookup of a trained model, through atlases, train/atlas.py.
"""

from __future__ import annotations

import contextlib
from dataclasses import asdict, dataclass

import torch
import torch.nn.functional as F
from torch import nn

from export.format.atlas import grid_shape
from export.format.conventions import LAST_DELTA
from export.format.scene_model import SceneModel
from train.atlas import atlas_lookup, build_atlas, pair_atlas, tile_grid
from train.encoding import encoded_dim, positional_encoding
from train.grid_gradient import (GridGradients, GridLookup, grid_view, per_thread,
                                 stored_coordinates, stored_grid)
from train.rendering import RenderResult
from train.scene_model import sample_along_rays


@dataclass
class FastConfig:
    center: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Centre of the axis-aligned box the grids cover (world units)."""
    radius: float | tuple[float, float, float] = 0.7
    """Half the side of that box (one number: a cube; three: per axis x, y, z); points
    outside it have zero density."""
    resolutions: tuple = (16, 24, 36, 54, 80, 120)
    """Cells per side of each feature grid, coarse to fine: a number (a cube), or a triple
    (x, y, z) of cells along each axis (a warped scene's box, `forward_resolutions`)."""
    features: int = 2
    """Feature channels per level."""
    hidden: int = 64
    """Width of the density and colour MLPs."""
    geo_features: int = 15
    """Features the density MLP hands to the colour MLP (besides σ)."""
    dir_frequencies: int = 4
    """Positional encoding of the view direction (27 inputs for L = 4)."""
    occupancy_resolution: int = 64
    """Cells per side of the occupancy bitfield."""

    def to_dict(self) -> dict:
        d = asdict(self)
        d["center"] = list(self.center)
        d["resolutions"] = [r if isinstance(r, int) else list(r) for r in self.resolutions]
        if isinstance(self.radius, tuple):
            d["radius"] = list(self.radius)
        return d

    def __post_init__(self):
        self.center = tuple(float(c) for c in self.center)
        self.resolutions = tuple(int(r) if isinstance(r, (int, float)) else
                                 tuple(int(c) for c in r) for r in self.resolutions)
        if isinstance(self.radius, (list, tuple)):
            self.radius = tuple(float(r) for r in self.radius)
        else:
            self.radius = float(self.radius)

    def grid_shape(self, level: int) -> tuple[int, int, int]:
        """(z, y, x) cells of feature grid `level`: grid_sample's [D, H, W] order."""
        return grid_shape(self.resolutions[level])

    @property
    def half_extent(self) -> tuple[float, float, float]:
        """The box's half side along x, y, z."""
        return self.radius if isinstance(self.radius, tuple) else (self.radius,) * 3


PIXELS_PER_CELL = 1.0
"""A warped scene's finest grid level: one cell per this many pixels of the training views
across x and y (`box_resolutions`). A fern model's error is detail finer than 2 px (34 dB on
its training views after a 1 px blur, 25.7 before: `bench/bench_residual.py`); at the step
count of 900 s a cell per pixel (with CELLS_PER_SAMPLE 1) scored 25.10 dB on the test views,
1.5 px 24.85, 2 px 24.69 (BENCHMARKS.md, "Session 16"). At 300 s in session 15, with z
twice as fine, 2 px had beaten 1.5 px and 3 px."""
CELLS_PER_SAMPLE = 1.0
"""... and this many cells per sample spacing along z: one, which halves the finest grid
against two (its Adam step and gradient are dense per cell) and so pays for the finer x, y:
1 px with one cell a sample costs 0.88× the steps of 2 px with two (session 16)."""


def box_resolutions(half_extent, height: int, width: int, n_samples: int, levels: int,
                    coarsest: int = 16) -> tuple[tuple[int, int, int], ...]:
    """(x, y, z) cells of each grid level, coarse to fine, for a forward scene's NDC box of
    `half_extent` (x, y, z): NDC x ∈ [−1, 1] spans the views' `width` pixels (y: `height`)
    and z' ∈ [−1, 1] their `n_samples` samples, so the finest level has a cell per
    PIXELS_PER_CELL pixels and CELLS_PER_SAMPLE cells per sample step; the levels between
    are geometric from `coarsest`, per axis."""
    hx, hy, hz = half_extent
    finest = (width * hx / PIXELS_PER_CELL, height * hy / PIXELS_PER_CELL,
              n_samples * hz * CELLS_PER_SAMPLE)
    steps = [k / max(levels - 1, 1) for k in range(levels)]
    return tuple(tuple(max(2, int(round(coarsest * (max(f, coarsest) / coarsest) ** k)))
                       for f in finest) for k in steps)


class FastField(nn.Module):
    """forward_raw(points [n, 3], directions [n, 3]) -> rgb [n, 3], sigma [n] (≥ 0)."""

    def __init__(self, config: FastConfig = FastConfig()):
        super().__init__()
        self.config = config
        c = config
        self.grids = nn.ParameterList([  # stored depth fastest: `stored_grid`, `grid_view`
            nn.Parameter(stored_grid(torch.empty(1, c.features, *c.grid_shape(level))
                                     .uniform_(-1e-4, 1e-4)))
            for level in range(len(c.resolutions))
        ])
        in_dim = c.features * len(c.resolutions)
        self.density_net = nn.Sequential(
            nn.Linear(in_dim, c.hidden), nn.ReLU(), nn.Linear(c.hidden, 1 + c.geo_features))
        self.color_net = nn.Sequential(
            nn.Linear(c.geo_features + encoded_dim(3, c.dir_frequencies), c.hidden), nn.ReLU(),
            nn.Linear(c.hidden, c.hidden), nn.ReLU(), nn.Linear(c.hidden, 3))
        self.register_buffer("center", torch.tensor(c.center, dtype=torch.float32))
        self.register_buffer("half_extent", torch.tensor(c.half_extent, dtype=torch.float32),
                             persistent=False)  # derived from the config
        G = c.occupancy_resolution
        # density EMA per occupancy cell (training only) and the bitfield derived from it
        self.register_buffer("occupancy_density", torch.zeros(G, G, G))
        self.register_buffer("occupancy", torch.ones(G, G, G, dtype=torch.bool))
        self._atlas_cache = None  # (the grids' identity and version, their atlases)
        self.grid_gradients: GridGradients | None = None
        """The fine grids' gradient buffers kept between steps (training sets it:
        `train.steps.make_state`); None: each backward returns a fresh gradient."""
        self.lookup = "atlas"
        """How a trained model looks its grids up (the exported graph and eval renders):
        "atlas" (`train.atlas`, ~25 % faster in onnxruntime, its atlases ~2.5× the grids'
        memory once loaded) or "3d" (one 3D GridSample a level, training's own: what
        onnxruntime-web can load for grids past ~1 GiB; `nerf-export --lookup`)."""

    # -- field ------------------------------------------------------------------------
    def normalise(self, points: torch.Tensor) -> torch.Tensor:
        """World points [n, 3] -> grid coordinates in [-1, 1]³ (inside the box)."""
        return (points - self.center) / self.half_extent

    def _features(self, x: torch.Tensor, known: torch.Tensor | None = None) -> torch.Tensor:
        """[n, features · levels] at x [n, 3] in [-1, 1]³. known: these features, looked up
        already at x without grad (`density(…, with_features=True)`); training gives them
        the grids' gradient all the same.

        The exported graph and the evaluating model (eval mode, no grad: every render of a
        trained model) look the grids up through their atlases (`atlas_lookup`), so that
        onnxruntime and torch compute the same thing; training, anything that needs a
        gradient, and a field whose `lookup` is "3d" use the 3D lookup (`_lookup`)."""
        atlas = getattr(self, "lookup", "atlas") == "atlas"  # (checkpoints pickled before it)
        if known is None and atlas and torch.compiler.is_exporting():
            atlases = []
            for level, g in enumerate(self.grid_views()):  # the stored tiles, else the grid's
                tiles = getattr(self, f"export_tiles_{level}", None)
                atlases.append(pair_atlas(tile_grid(g) if tiles is None else tiles, g.shape[-2]))
            return atlas_lookup(x, atlases, self._shapes())
        if known is None and atlas and not self.training and not torch.is_grad_enabled():
            return atlas_lookup(x, self._atlases(), self._shapes())
        lookup = self._lookup if known is None else (lambda x, grids: known)
        if torch.is_grad_enabled() and not x.requires_grad and self.grids[0].requires_grad \
                and not torch.compiler.is_exporting():
            return GridLookup.apply(x, lookup, self.grid_gradients, *self.grids)
        return lookup(x, tuple(self.grids))

    def _atlases(self) -> list[torch.Tensor]:
        """The grids' atlases (`build_atlas`), built once for the grids' current values."""
        key = tuple((g.data_ptr(), g._version) for g in self.grids)
        if self._atlas_cache is None or self._atlas_cache[0] != key:
            self._atlas_cache = None  # free the old atlases before building the new
            self._atlas_cache = (key, [build_atlas(v.detach()) for v in self.grid_views()])
        return self._atlas_cache[1]

    def store_tiles_for_export(self) -> None:
        """Keep each grid's `tile_grid` as a buffer that the exported graph reads instead of
        the grid: the ONNX file then stores the tiles (the grid and a slice a column), and
        onnxruntime builds the atlases from them once, when it loads the model (a Pad, a
        Slice pair and a Concat a level, folded: fern's 900 s model opens in ~2.5 s
        instead of 1, or ~6 s with the tiling itself in the graph)."""
        for level, g in enumerate(self.grid_views()):
            self.register_buffer(f"export_tiles_{level}",
                                 tile_grid(g.detach().contiguous()).contiguous(), persistent=False)

    def grid_views(self) -> list[torch.Tensor]:
        """Each grid level [1, C, D, H, W] in grid_sample's order (z, y, x): views of the
        stored grids (`train.grid_gradient.grid_view`), to read or write."""
        return [grid_view(g) for g in self.grids]

    def _shapes(self) -> list[tuple[int, int, int]]:
        return [tuple(g.shape[-3:]) for g in self.grid_views()]

    def train(self, mode: bool = True):
        self._atlas_cache = None  # training changes the grids: drop the atlases' memory
        return super().train(mode)

    def __getstate__(self):  # copies (the export's) and pickles rebuild the atlases and
        return {**self.__dict__, "_atlas_cache": None, "grid_gradients": None}  # buffers

    @staticmethod
    def _lookup(x: torch.Tensor, grids) -> torch.Tensor:
        """[n, features · levels]: every grid's trilinear features at x [n, 3] in [-1, 1]³;
        grids: stored (`stored_grid`), read at `stored_coordinates`."""
        n = x.shape[0]
        grid = per_thread(stored_coordinates(x))
        parts = grid.shape[0]
        feats = [F.grid_sample(g.expand(parts, -1, -1, -1, -1), grid, mode="bilinear",
                               padding_mode="border", align_corners=True)
                 .transpose(0, 1).reshape(g.shape[1], -1) for g in grids]
        return torch.cat(feats, dim=0)[:, :n].transpose(0, 1)  # [n, features · levels]

    def _density(self, x: torch.Tensor, known: torch.Tensor | None = None):
        """(σ [n], the colour network's geometry features [n, geo], the grid features)."""
        features = self._features(x, known)
        h = self.density_net(features)
        inside = (x.abs() <= 1.0).all(dim=-1).to(h.dtype)
        # exp with a clamp: a trunc_exp-like activation that exports as plain Exp
        sigma = torch.exp(torch.clamp(h[:, 0].float() - 1.0, max=15.0)) * inside
        return sigma, h[:, 1:], features

    def density(self, points: torch.Tensor, with_features: bool = False):
        """σ [n] at world points [n, 3]; with_features: (σ, the grid features there), which
        `forward_raw` can take back for a subset of the points instead of looking them up
        again (training's early-termination probe, then its full pass)."""
        sigma, _, features = self._density(self.normalise(points))
        return (sigma, features.detach()) if with_features else sigma

    def forward_raw(self, points: torch.Tensor, directions: torch.Tensor,
                    features: torch.Tensor | None = None):
        """(rgb [n, 3], σ [n]); features: the grid features at the points, if known."""
        x = self.normalise(points)
        sigma, geo, _ = self._density(x, features)
        first = self.color_net[0]
        if self.training or torch.is_grad_enabled():
            h = first(torch.cat((geo, self._encode_directions(directions).to(geo.dtype)), dim=-1))
        else:  # a trained model's renders and the exported graph: once a ray
            starts, ray = direction_runs(directions)
            g = geo.shape[-1]
            per_ray = F.linear(self._encode_directions(directions.index_select(0, starts))
                               .to(geo.dtype), first.weight[:, g:], first.bias)
            # one Gemm with the per-ray part as its C: onnxruntime fuses it with the ReLU
            h = torch.addmm(per_ray.index_select(0, ray), geo, first.weight[:, :g].t())
        rgb = torch.sigmoid(self.color_net[1:](h).float())
        return rgb, sigma

    def _encode_directions(self, directions: torch.Tensor) -> torch.Tensor:
        """γ(d / |d|) [n, 27]: what the colour MLP sees of the view directions [n, 3]."""
        unit = directions / torch.linalg.vector_norm(directions, dim=-1, keepdim=True)
        return positional_encoding(unit, self.config.dir_frequencies)

    forward = forward_raw

    # -- regularisation ---------------------------------------------------------------
    def total_variation(self, n_cells: int, generator: torch.Generator | None = None):
        """Σ over levels and axes of the mean squared difference between a cell's features
        and its neighbour along that axis, estimated (unbiased) on `n_cells` random cells per
        level and axis (Plenoxels' stochastic TV). A full pass over the finest grid would cost
        a large share of a training step.

        Cells no training ray constrains are otherwise free to take any value, and novel
        views see them as noise; TV pulls them towards their neighbours.
        """
        total = 0.0
        for g in self.grids:
            view = grid_view(g)
            D, H, W = view.shape[-3:]
            step = torch.tensor(view.stride()[-3:])  # a cell's successor along z, y, x
            flat = g.reshape(g.shape[1], -1)  # [features, cells] as stored
            # per axis: cells whose coordinate along it has a successor (< size − 1)
            limit = torch.tensor([float(D), float(H), float(W)]).repeat(3, 1)[..., None]
            limit[[0, 1, 2], [0, 1, 2]] -= 1.0
            cell = (torch.rand((3, 3, n_cells), generator=generator) * limit).long()
            index = (cell * step[:, None]).sum(dim=1)  # [axis, n]
            neighbour = index + step[:, None]
            # one gather per level (cells and neighbours together): one sparse backward
            values = flat.index_select(1, torch.cat((index, neighbour)).reshape(-1))
            here, there = values.reshape(-1, 2, 3 * n_cells).unbind(1)
            total = total + 3.0 * (there - here).square().mean()
        return total

    # -- occupancy --------------------------------------------------------------------
    def cell_centres(self) -> torch.Tensor:
        """[G, G, G, 3] the centre of every occupancy cell, in the field's coordinates."""
        G = self.config.occupancy_resolution
        index = torch.stack(torch.meshgrid(*[torch.arange(G)] * 3, indexing="ij"), -1)
        return ((index + 0.5) / G * 2.0 - 1.0) * self.half_extent + self.center

    def occupied(self, points: torch.Tensor) -> torch.Tensor:
        """bool [...] for world points [..., 3]: inside the box and in an occupied cell."""
        G = self.config.occupancy_resolution
        x = self.normalise(points)
        inside = (x.abs() <= 1.0).all(dim=-1)
        cell = ((x + 1.0) * (0.5 * G)).long().clamp(0, G - 1)
        return inside & self.occupancy[cell[..., 0], cell[..., 1], cell[..., 2]]

    @torch.no_grad()
    def update_occupancy(self, threshold: float | torch.Tensor, decay: float = 0.95,
                         generator: torch.Generator | None = None, chunk: int = 2**17) -> float:
        """Re-estimate σ at one random point per cell; keep max(decayed EMA, new); threshold
        (one density, or one per cell [G, G, G]: `train.scene_model.occupancy_threshold`).

        Returns the occupied fraction.
        """
        G = self.config.occupancy_resolution
        idx = torch.stack(torch.meshgrid(*[torch.arange(G)] * 3, indexing="ij"), -1).reshape(-1, 3)
        jitter = torch.rand(idx.shape, generator=generator)
        x = (idx + jitter) / G * 2.0 - 1.0
        # evaluated in cell order, z fastest: the stored grids' fastest axis, so that
        # neighbouring points read neighbouring memory (BENCHMARKS.md, "Session 29")
        points = x * self.half_extent + self.center
        sigma = torch.cat([self.density(p) for p in points.split(chunk)])
        self.occupancy_density.copy_(torch.maximum(self.occupancy_density * decay,
                                                   sigma.reshape(G, G, G)))
        hull = getattr(self, "hull", None)
        # never above the mean density (instant-ngp): a field still faint everywhere (early,
        # or after a bad step) keeps its densest cells. An empty grid would send no sample to
        # the network, and nothing could ever become occupied again.
        candidates = self.occupancy_density if hull is None else self.occupancy_density[hull]
        if candidates.numel():
            threshold = torch.clamp(torch.as_tensor(threshold, dtype=torch.float32),
                                    max=float(candidates.mean()))
        occupied = self.occupancy_density > threshold
        # dilate by one cell so surfaces between cell centres are not clipped
        occupied = F.max_pool3d(occupied[None, None].float(), 3, stride=1, padding=1)[0, 0] > 0
        self.occupancy.copy_(occupied if hull is None else occupied & hull)
        return float(self.occupancy.float().mean())


def direction_runs(directions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(starts [m], ray [n]) of directions [n, 3] taken as runs of equal rows: the index of
    each run's first row, and each row's run. A ray's samples come one after the other in
    every renderer (ray-major), so a trained model encodes a direction and applies the colour
    MLP's first layer to it once a run — once a ray — instead of once a sample: the direction's
    encoding (normalise, scale, sin, cos, concatenate) was ~20 % of the exact frame's kernel
    time in onnxruntime (BENCHMARKS.md, "Session 32"). Rows in any other order give runs of
    one: the same values, no saving."""
    n = directions.shape[0]
    before = torch.cat((directions[:1], directions[:-1]))
    new = (directions != before).any(dim=-1) | (torch.arange(n, device=directions.device) == 0)
    return torch.nonzero(new).reshape(-1), torch.cumsum(new.long(), 0) - 1


def _exclusive_transmittance(tau, is_last, ray_index, n_rays):
    """T_i = exp(−Σ_{j<i} τ_j) within each ray, for packed samples sorted by ray.

    tau, is_last, ray_index: [n_packed]. Nothing follows a ray's last sample, so its τ
    (with δ_N = 1e9) never enters a later sum; the running sums are float64 so that
    subtracting the totals of the rays before loses no precision.
    """
    chain = torch.where(is_last, torch.zeros_like(tau), tau).double()
    inclusive = torch.cumsum(chain, 0)
    per_ray = torch.zeros(n_rays, dtype=torch.float64).index_add_(0, ray_index, chain)
    before_ray = torch.cumsum(per_ray, 0) - per_ray
    exclusive = (inclusive - chain - before_ray[ray_index]).clamp_min(0.0)
    return torch.exp(-exclusive).float()


def render_rays(field: FastField, origins, directions, near, far, n_samples, perturb=False,
                generator=None, use_occupancy=True, autocast=None, intermediates=True,
                prune_below: float | None = None, view_directions=None,
                losses: dict | None = None, scene_model=None):
    """Volume-render rays through the field, evaluating only samples in occupied cells.

    origins, directions: [n_rays, 3] (directions not normalised). Samples are the handout's
    stratified depths (jittered when `perturb`). Skipped samples have σ = 0 by construction of
    the occupancy grid, so they contribute nothing; compositing runs on the packed occupied
    samples only — the same sums as `volumetric_rendering` (T_i = exp(−Σ_{j<i} σ_j δ_j),
    δ_N = 1e9), with the per-ray exclusive sum done in float64 so the packed layout loses
    no precision (agreement with the dense reference: ~1e-6, see tests).
    Returns a RenderResult with rgb [n_rays, 3], depth and opacity [n_rays]; weights,
    transmittance and alpha are dense [n_rays, n_samples] (None with intermediates=False,
    which training uses: building them costs more than the compositing itself).
    prune_below: skip samples whose transmittance (from a density-only probe) is below this.
    view_directions: [n_rays, 3] the directions the network sees (a warped scene's world
    directions, `train.scene_model.warp_rays`); None: `directions`.
    losses: a dict to which training's regularisers of the packed samples are added:
    "distortion" (`distortion_loss`, the mean over the rays, in the samples' s).
    scene_model: places the samples (`train.scene_model.sample_along_rays`: an unbounded
    scene's are contracted; None: the handout's).
    """
    n_rays = origins.shape[0]
    points, depths, spacing = sample_along_rays(scene_model, origins, directions, near, far,
                                                n_samples, perturb=perturb, generator=generator)
    ray_index, sample_index, t, deltas, is_last = _packed_samples(
        field.occupied(points) if use_occupancy else torch.ones(depths.shape, dtype=torch.bool),
        depths)
    ctx = autocast if autocast is not None else contextlib.nullcontext()
    features = None
    if prune_below is not None:
        visible, features = _probe(field, points[ray_index, sample_index], deltas, is_last,
                                   ray_index, n_rays, prune_below, ctx)
        ray_index, sample_index = ray_index[visible], sample_index[visible]
        t, deltas, is_last = t[visible], deltas[visible], is_last[visible]
    with ctx:
        seen = directions if view_directions is None else view_directions
        rgb, sigma = field.forward_raw(points[ray_index, sample_index], seen[ray_index],
                                       features=features)
    rgb, sigma = rgb.float(), torch.relu(sigma.float())
    tau = sigma * deltas
    alpha = 1.0 - torch.exp(-tau)
    transmittance = _exclusive_transmittance(tau, is_last, ray_index, n_rays)
    weights = transmittance * alpha

    if losses is not None:
        bin_width = (scene_model or SceneModel()).sample_spacing(n_samples, near, far)
        s = spacing[ray_index, sample_index]  # t, or an unbounded scene's s = g(t)
        losses["distortion"] = distortion_loss(weights, s, bin_width, ray_index, n_rays)
    out_rgb = torch.zeros(n_rays, 3).index_add(0, ray_index, weights[:, None] * rgb)
    out_depth = torch.zeros(n_rays).index_add(0, ray_index, weights * t)
    out_opacity = torch.zeros(n_rays).index_add(0, ray_index, weights)

    if not intermediates:
        return RenderResult(rgb=out_rgb, depth=out_depth, opacity=out_opacity, weights=None,
                            transmittance=None, alpha=None)
    dense_alpha, dense_weights = _dense((alpha, weights), ray_index, sample_index,
                                        (n_rays, n_samples))
    dense_transmittance = torch.cumprod(torch.cat(
        (torch.ones(n_rays, 1), 1.0 - dense_alpha[:, :-1]), dim=-1), dim=-1)
    return RenderResult(rgb=out_rgb, depth=out_depth, opacity=out_opacity,
                        weights=dense_weights, transmittance=dense_transmittance,
                        alpha=dense_alpha)


def _packed_samples(keep, depths):
    """(ray_index, sample_index, t, δ, is_last) [n_packed] of the samples `keep` [n_rays,
    n_samples] marks, sorted by ray; δ is the step to the ray's next sample (LAST_DELTA
    after its last, skipped or not)."""
    n_samples = depths.shape[1]
    ray_index, sample_index = torch.nonzero(keep, as_tuple=True)
    t = depths[ray_index, sample_index]
    is_last = sample_index == n_samples - 1
    t_next = depths[ray_index, torch.clamp(sample_index + 1, max=n_samples - 1)]
    deltas = torch.where(is_last, torch.full_like(t, LAST_DELTA), t_next - t)
    return ray_index, sample_index, t, deltas, is_last


def _probe(field, points, deltas, is_last, ray_index, n_rays: int, prune_below: float, ctx):
    """(visible [n_packed] bool, their grid features or None): early ray termination for
    training. A cheap density-only pass without grad finds the samples hidden behind the
    surface (T < prune_below); they would add less than prune_below to the colour, so only
    the rest go through the full field with grad, which takes the probe's grid features
    back rather than looking them up again."""
    with torch.no_grad(), ctx:
        sigma, features = field.density(points, with_features=True)
        sigma = torch.relu(sigma.float())
    visible = _exclusive_transmittance(sigma * deltas, is_last, ray_index, n_rays) >= prune_below
    return visible, None if features is None else features[visible]


def _exclusive_per_ray(values, ray_index, n_rays):
    """Σ_{j<i} values_j within each ray, for packed values [n_packed] sorted by ray."""
    inclusive = torch.cumsum(values, 0)
    per_ray = torch.zeros(n_rays, dtype=values.dtype).index_add_(0, ray_index, values)
    before_ray = torch.cumsum(per_ray, 0) - per_ray
    return inclusive - values - before_ray[ray_index]


def distortion_loss(weights, t, bin_width: float, ray_index, n_rays: int) -> torch.Tensor:
    """mip-NeRF 360's distortion loss, mean over the rays, for packed samples sorted by ray
    (depth increasing within each): Σ_ij w_i w_j |t_i − t_j| + ⅓ Σ_i w_i² · bin_width.

    weights, t, ray_index: [n_packed]. It pulls each ray's weight into one compact stretch,
    so fog (weight smeared along the ray, which real captures fall into early) becomes
    surfaces, and early termination can skip what lies behind them. The pairwise sum in
    O(n): 2 Σ_i w_i (t_i Σ_{j<i} w_j − Σ_{j<i} w_j t_j), the sums in float64.
    """
    w, td = weights.double(), t.double()
    pairwise = 2.0 * (w * (td * _exclusive_per_ray(w, ray_index, n_rays)
                           - _exclusive_per_ray(w * td, ray_index, n_rays))).sum()
    own = (w * w).sum() * (bin_width / 3.0)
    return ((pairwise + own) / max(n_rays, 1)).float()


def _dense(packed, ray_index, sample_index, shape):
    """Packed per-sample values [n_packed] -> dense [n_rays, n_samples], 0 where a sample was
    skipped (α = 0, w = 0 there); for inspection only, so no grad flows through them."""
    return [torch.zeros(shape, dtype=values.dtype).index_put((ray_index, sample_index),
                                                             values.detach())
            for values in packed]

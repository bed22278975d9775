"""The σ at which a scene model's surface sits, for `nerf-export --mesh` (export.mesh).

σ is a density per unit length of the world frame, so a fixed number means different things in
different scenes, and in one scene it depends on how sharp training made the field. The default
(`--threshold auto`, `calibrate_threshold`) is calibrated on the model itself: the σ whose
surface's silhouette best matches the model's own rendered silhouettes (opacity > ½) of its
training views — what a person sees, no ground truth needed. A fixed alternative is
`default_threshold`, the σ at which one of the model's sample steps δ = (far − near)/n_samples is
half opaque (σ = ln 2/δ): right for a sharp field, too high for a foggy one (BENCHMARKS.md,
"Geometry out").
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from export.format.errors import UserError
from export.format.scene_model import SceneModel, from_sample_space, to_sample_space
from export.mesh import SigmaGrid

SURFACE_OPACITY = 0.5
"""The surface is where a pixel is this opaque: the rendered silhouettes `auto` calibrates on,
and the σ at which one sample step is this opaque (`default_threshold`)."""


def default_threshold(metadata: dict) -> float:
    """σ = −ln(1 − SURFACE_OPACITY)/δ, δ = (far − near)/n_samples: the density at which one of
    the model's own sample steps is half opaque (module docstring; an unbounded scene's δ is
    its spacing in s, as the grid's σ per unit of s is, `SceneModel.sample_density`)."""
    scene_model = SceneModel.from_dict(metadata.get("scene_model"))
    step = scene_model.sample_spacing(int(metadata["n_samples"]), float(metadata["near"]),
                                      float(metadata["far"]))
    return -math.log1p(-SURFACE_OPACITY) / step


CALIBRATION_CANDIDATES = 48
"""Thresholds `calibrate_threshold` tries: log-spaced over the σ found on the grid."""
CALIBRATION_VIEWS = 12
"""Training views (evenly spread) whose silhouettes calibrate `--threshold auto`."""
CALIBRATION_WIDTH = 64
"""...rendered at most this wide (the silhouette's shape, not its detail, sets the threshold)."""


@dataclass
class Calibration:
    """The `--threshold auto` result: the σ whose surface best covers the model's own
    silhouettes, the IoU it reaches there, and every candidate tried (for a plot or a test)."""

    threshold: float
    iou: float
    candidates: np.ndarray
    ious: np.ndarray


def ray_steps(grid: SigmaGrid, origins: np.ndarray, directions: np.ndarray, near: float,
              far: float, scene_model: SceneModel = SceneModel()) -> np.ndarray:
    """[steps] the depths t (as the model's samples count them) at which `ray_profiles` reads
    the grid: every half grid spacing along the longest of the (warped) rays from near to
    far; an unbounded scene's uniformly in s. origins, directions: [n, 3] world rays."""
    _, warped, _ = scene_model.warp_rays(np.reshape(origins, (-1, 3)),
                                         np.reshape(directions, (-1, 3)))
    length = np.linalg.norm(warped.astype(np.float64), axis=1).max()
    if scene_model.contracted:
        s_near, s_far = to_sample_space(near), to_sample_space(far)
        steps = max(2, int(math.ceil((s_far - s_near) * length / (0.5 * grid.spacing))) + 1)
        return from_sample_space(np.linspace(s_near, s_far, steps))
    steps = max(2, int(math.ceil((far - near) * length / (0.5 * grid.spacing))) + 1)
    return np.linspace(near, far, steps)


def ray_profiles(grid: SigmaGrid, origins: np.ndarray, directions: np.ndarray, ts: np.ndarray,
                 scene_model: SceneModel = SceneModel(), rays: int = 4096):
    """Yields (first, sigma [c, steps] float32): the grid's σ (nearest grid point; 0 outside
    it) at depths ts of rays first … first + c − 1, `rays` at a time (bounded memory). A
    warped scene model's grid lies in the network's space: a forward scene's rays are warped
    first (straight lines there), an unbounded scene's points contracted (curves there).
    origins, directions: [n, 3] world rays (directions not normalised)."""
    origins, directions, _ = scene_model.warp_rays(np.reshape(origins, (-1, 3)),
                                                   np.reshape(directions, (-1, 3)))
    origins, directions = origins.astype(np.float64), directions.astype(np.float64)
    shape = np.array(grid.shape)
    for first in range(0, len(origins), rays):
        o, d = origins[first:first + rays], directions[first:first + rays]
        points = scene_model.warp_samples(o[:, None, :] + ts[None, :, None] * d[:, None, :])
        index = np.rint((points - grid.origin) / grid.spacing).astype(np.int64)
        inside = ((index >= 0) & (index < shape)).all(axis=-1)
        index = np.clip(index, 0, shape - 1)
        yield first, np.where(inside, grid.sigma[index[..., 0], index[..., 1], index[..., 2]],
                              np.float32(0.0))


def ray_max_sigma(grid: SigmaGrid, origins: np.ndarray, directions: np.ndarray, near: float,
                  far: float, scene_model: SceneModel = SceneModel()) -> np.ndarray:
    """[n] the largest σ of the grid (nearest grid point) along each ray's segment near..far
    (`ray_steps`, `ray_profiles`): the ray meets the surface {σ > t} iff this exceeds t (up to
    the sampling). origins, directions: [n, 3] world rays (directions not normalised: t is
    along them, as near/far are)."""
    ts = ray_steps(grid, origins, directions, near, far, scene_model)
    best = np.zeros(len(np.reshape(origins, (-1, 3))), np.float32)
    for first, sigma in ray_profiles(grid, origins, directions, ts, scene_model):
        best[first:first + len(sigma)] = sigma.max(axis=1)
    return best


def calibrate_threshold(ray_sigma: np.ndarray, silhouette: np.ndarray,
                        candidates: int = CALIBRATION_CANDIDATES) -> Calibration:
    """The threshold whose surface's silhouette best matches `silhouette`.

    ray_sigma: [n] `ray_max_sigma` of rays through the pixels of some views; silhouette: [n]
    bool, those pixels' rendered opacity > SURFACE_OPACITY (the model's own silhouettes, no
    ground truth needed). A ray is covered by the mesh {σ > t} iff ray_sigma > t; the candidate
    t (log-spaced between the smallest and largest positive ray_sigma) with the best IoU wins
    (the larger t on a tie: a tighter surface). Why not a fixed σ: the σ at which a trained
    field's surface sits depends on how sharp training made it (a foggy model's surface is far
    below ln 2/δ; `default_threshold`), while its rendered silhouette is what a person sees.
    """
    ray_sigma = np.asarray(ray_sigma, np.float32).reshape(-1)
    silhouette = np.asarray(silhouette, bool).reshape(-1)
    positive = ray_sigma[ray_sigma > 0]
    if not silhouette.any() or len(positive) == 0:
        raise UserError("--threshold auto: the model's training views are transparent "
                        f"everywhere (no pixel has opacity > {SURFACE_OPACITY}) or σ is 0 on "
                        "the whole grid: nothing to calibrate against; give --threshold SIGMA")
    lows, highs = float(positive.min()), float(positive.max())
    ts = np.geomspace(lows, highs, candidates) if highs > lows else np.array([lows])
    ts = ts * (1 - 1e-6)  # strictly below each value, so the highest candidate covers something
    ious = np.empty(len(ts))
    for i, t in enumerate(ts):
        covered = ray_sigma > t
        ious[i] = (covered & silhouette).sum() / max(1, (covered | silhouette).sum())
    best = len(ts) - 1 - int(np.argmax(ious[::-1]))  # the last maximum: the larger t
    return Calibration(float(ts[best]), float(ious[best]), ts, ious)


def grid_surface_depths(grid: SigmaGrid, origins: np.ndarray, directions: np.ndarray,
                        near: float, far: float, scene_model: SceneModel = SceneModel(),
                        opacity: float = SURFACE_OPACITY) -> np.ndarray:
    """[n] the depth t at which each ray's opacity through the grid reaches `opacity` (+inf
    where it never does): its σ composited as the renderers do, δ the step between
    `ray_steps` (in s for an unbounded scene, whose grid holds σ per unit of s). At
    SURFACE_OPACITY, the median of the ray's weights, where a render's Σwt / Σw is their
    mean: an unbounded ray's mean runs far out with the little weight its far samples (t up
    to 1000) keep."""
    ts = ray_steps(grid, origins, directions, near, far, scene_model)
    position = to_sample_space(ts) if scene_model.contracted else ts
    step = np.diff(position, append=position[-1])
    needed = -math.log1p(-opacity)  # its optical depth
    depths = np.full(len(np.reshape(origins, (-1, 3))), np.inf)
    for first, sigma in ray_profiles(grid, origins, directions, ts, scene_model):
        optical = np.cumsum(sigma.astype(np.float64) * step, axis=1)
        index = (optical < needed).sum(axis=1)
        depths[first:first + len(sigma)] = np.where(index < len(ts),
                                                    ts[np.minimum(index, len(ts) - 1)], np.inf)
    return depths


def grid_first_crossings(grid: SigmaGrid, origins: np.ndarray, directions: np.ndarray,
                         near: float, far: float, level: float,
                         scene_model: SceneModel = SceneModel()) -> np.ndarray:
    """[n] the depth t of each ray's first grid point with σ > level (+inf where none): where
    it meets the surface {σ > level}, the mesh at that threshold."""
    ts = ray_steps(grid, origins, directions, near, far, scene_model)
    depths = np.full(len(np.reshape(origins, (-1, 3))), np.inf)
    for first, sigma in ray_profiles(grid, origins, directions, ts, scene_model):
        above = sigma > level
        index = np.argmax(above, axis=1)
        depths[first:first + len(sigma)] = np.where(above.any(axis=1), ts[index], np.inf)
    return depths


DEPTH_TOLERANCE_CELLS = 2.0
"""`calibrate_on_depth`: a ray's first crossing agrees with its rendered depth within this many
grid spacings."""
DEPTH_CALIBRATION_RAYS = 40_000
"""...on at most this many of the training views' rays (drawn at random, seed 0)."""


@dataclass
class DepthCalibration:
    """The `--threshold auto` result of a capture (a warped scene model, opaque in every
    pixel): the σ whose surface the most rays meet first where they turn opaque, that share
    of the rays, and every candidate tried."""

    threshold: float
    agreement: float
    candidates: np.ndarray
    agreements: np.ndarray


def calibrate_on_depth(grid: SigmaGrid, origins: np.ndarray, directions: np.ndarray,
                       depths: np.ndarray, near: float, far: float,
                       scene_model: SceneModel = SceneModel(),
                       candidates: int = CALIBRATION_CANDIDATES) -> DepthCalibration:
    """The threshold t whose surface {σ > t} each ray meets first where it turns opaque.

    origins, directions: [n, 3] world rays (of training views); depths: [n] where each turns
    opaque (`grid_surface_depths`; t as the samples count it, finite). A capture is opaque in
    every pixel, so its silhouettes (`calibrate_threshold`) only say that every ray meets the
    surface: the largest such t is the faintest ray's, and fog elsewhere above it becomes
    surface. Here a candidate scores the share of rays whose first grid point above it lies
    within DEPTH_TOLERANCE_CELLS grid spacings of that depth (in the sample space, where the
    grid is); too low a t stops rays in the fog before their surface, too high a one lets
    them through it. The best wins (the larger t on a tie)."""
    origins = np.asarray(origins, np.float64).reshape(-1, 3)
    directions = np.asarray(directions, np.float64).reshape(-1, 3)
    if len(origins) == 0:
        raise ValueError("calibrate_on_depth needs at least one ray")
    ts = ray_steps(grid, origins, directions, near, far, scene_model)
    position = to_sample_space(ts) if scene_model.contracted else ts
    target = np.asarray(depths, np.float64).reshape(-1)
    target = to_sample_space(target) if scene_model.contracted else target
    _, warped, _ = scene_model.warp_rays(origins, directions)
    tolerance = DEPTH_TOLERANCE_CELLS * grid.spacing / np.linalg.norm(
        warped.astype(np.float64), axis=1)
    maxima = ray_max_sigma(grid, origins, directions, near, far, scene_model)
    positive = maxima[maxima > 0]
    if len(positive) == 0:
        raise UserError("--threshold auto: σ is 0 along every ray of the model's training "
                        "views: nothing to calibrate against; give --threshold SIGMA")
    lows, highs = float(positive.min()), float(positive.max())
    levels = np.geomspace(lows, highs, candidates) if highs > lows else np.array([lows])
    levels = levels * (1 - 1e-6)
    agree = np.zeros(len(levels))
    for first, sigma in ray_profiles(grid, origins, directions, ts, scene_model):
        running = np.maximum.accumulate(sigma, axis=1)  # first crossing = first step above t
        rows = slice(first, first + len(sigma))
        for i, level in enumerate(levels):
            step = (running <= level).sum(axis=1)
            met = step < len(ts)
            crossing = position[np.minimum(step, len(ts) - 1)]
            agree[i] += np.sum(met & (np.abs(crossing - target[rows]) <= tolerance[rows]))
    agree /= len(origins)
    best = len(levels) - 1 - int(np.argmax(agree[::-1]))
    return DepthCalibration(float(levels[best]), float(agree[best]), levels, agree)

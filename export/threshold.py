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


def ray_max_sigma(grid: SigmaGrid, origins: np.ndarray, directions: np.ndarray, near: float,
                  far: float, scene_model: SceneModel = SceneModel()) -> np.ndarray:
    """[n] the largest σ of the grid (nearest grid point) along each ray's segment near..far,
    sampled every half grid spacing: the ray meets the surface {σ > t} iff this exceeds t
    (up to the sampling). origins, directions: [n, 3] world rays (directions not normalised:
    t is along them, as near/far are). A warped scene model's grid lies in the network's
    space: a forward scene's rays are warped first (straight lines there), an unbounded
    scene's points are placed uniformly in s and contracted (curves there)."""
    origins, directions, _ = scene_model.warp_rays(np.reshape(origins, (-1, 3)),
                                                   np.reshape(directions, (-1, 3)))
    origins, directions = origins.astype(np.float64), directions.astype(np.float64)
    length = np.linalg.norm(directions, axis=1).max()
    if scene_model.contracted:
        s_near, s_far = to_sample_space(near), to_sample_space(far)
        steps = max(2, int(math.ceil((s_far - s_near) * length / (0.5 * grid.spacing))) + 1)
        ts = from_sample_space(np.linspace(s_near, s_far, steps))
    else:
        steps = max(2, int(math.ceil((far - near) * length / (0.5 * grid.spacing))) + 1)
        ts = np.linspace(near, far, steps)
    shape = np.array(grid.shape)
    best = np.zeros(len(origins), np.float32)
    for first in range(0, len(origins), 4096):  # bounded memory: 4096 rays × steps points
        o, d = origins[first:first + 4096], directions[first:first + 4096]
        points = scene_model.warp_samples(o[:, None, :] + ts[None, :, None] * d[:, None, :])
        index = np.rint((points - grid.origin) / grid.spacing).astype(np.int64)
        inside = ((index >= 0) & (index < shape)).all(axis=-1)
        index = np.clip(index, 0, shape - 1)
        values = np.where(inside, grid.sigma[index[..., 0], index[..., 1], index[..., 2]], 0.0)
        best[first:first + 4096] = values.max(axis=1)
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

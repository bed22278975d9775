"""The `Scene`: posed images, their cameras, and the sphere those cameras bound.

Torch-free (numpy only). Every loader (`train.data`, `train.procedural`) returns one, in the
project's conventions (DESIGN.md): OpenCV camera axes, pixel centres at integer coordinates.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from export.format.conventions import scene_radius
from export.format.scene_model import SceneModel

DEFAULT_HOLDOUT_COUNT = 5
"""Views a run holds out for its progress curve when --holdout names none."""


@dataclass
class Scene:
    """A set of posed images of one size (their cameras may differ: `view_intrinsics`)."""

    images: np.ndarray
    """[N, H, W, 3] float32 in [0, 1], already composited over `background`."""
    poses: np.ndarray
    """[N, 4, 4] float32 camera-to-world, OpenCV axes (x right, y down, z forward)."""
    intrinsics: np.ndarray
    """[3, 3] float32 K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], pixel centres at integers
    (a file's cx − ½: see `train.data`'s module docstring)."""
    near: float
    """Depth of the first sample along every ray (t along the un-normalised direction)."""
    far: float
    """Depth of the last sample."""
    name: str
    """Where the scene came from (a file, a folder, or "procedural")."""
    background: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """RGB colour the images show where nothing is (what RGBA inputs were composited over)."""
    alpha: np.ndarray | None = None
    """[N, H, W] float32 opacity of RGBA sources (None: opaque images). With it, training can
    composite the same views over other colours (`--background random`)."""
    view_intrinsics: np.ndarray | None = None
    """[N, 3, 3] float32 K of each view when the views' cameras differ (transforms files with
    per-frame intrinsics); None: `intrinsics` is every view's. `intrinsics` is then view 0's."""
    names: list[str] | None = None
    """One name per view (transforms files: the file_path without its extension)."""
    bounds: tuple[np.ndarray, float] | None = None
    """(centre [3], half side) of the scene box when the data gives one (instant-ngp's keys);
    None: `scene_bounds` derives it from the cameras."""
    data_from_world: np.ndarray | None = None
    """[4, 4] similarity from this scene's world frame to the data file's (the loader's scale and
    offset undone; `export.format.conventions.to_data_frame`); None: the identity."""
    scene_model: SceneModel | None = None
    """How rays are warped before sampling (export/format/scene_model.py); None: not at all
    (an object in a box). With a warp, `near` and `far` bound the samples in warped space."""
    progress_views: int = DEFAULT_HOLDOUT_COUNT
    """Views held out of training for the progress curve when --holdout names none: data
    with a test split of its own (LLFF: every 8th view) keeps all but one view of its train
    split for training."""
    depth_bounds: np.ndarray | None = None
    """[N, 2] (near, far) of the content each view sees, in world units, where the data gives
    them (LLFF's bounds); None otherwise."""

    @property
    def H(self) -> int:
        return int(self.images.shape[1])

    @property
    def W(self) -> int:
        return int(self.images.shape[2])

    @property
    def n_views(self) -> int:
        return int(self.images.shape[0])

    def camera(self, index) -> np.ndarray:
        """K [3, 3] of view `index` (an int, or an index array: [n, 3, 3])."""
        if self.view_intrinsics is None:
            return self.intrinsics if np.ndim(index) == 0 else np.repeat(
                self.intrinsics[None], len(np.atleast_1d(index)), axis=0)
        return self.view_intrinsics[index]

    def scene_bounds(self) -> tuple[np.ndarray, float]:
        """(center [3], radius): a sphere that every camera sees between `near` and `far`.

        center: the least-squares point closest to all optical axes (the rays through
        (cx, cy)), i.e. where the cameras look; falls back to the mean camera position moved forward by
        (near + far)/2 when the axes are (nearly) parallel.
        radius: `export.format.conventions.scene_radius`, the largest r with
        near <= |camera − center| − r and |camera − center| + r <= far for every camera, so the
        sphere lies within the sampled depth range (up to the difference between distance and
        z-depth off the axis); (far − near)/2 when no such r > 0 exists.
        The course's lego cameras (radius 1.344, near 0.667, far 2) give center ≈ 0, r ≈ 0.656.
        """
        if self.bounds is not None:  # the data's own box
            return np.asarray(self.bounds[0], np.float32), float(self.bounds[1])
        centres = self.poses[:, :3, 3].astype(np.float64)  # [N, 3]
        center = look_at_point(self.poses, 0.5 * (self.near + self.far))
        return center.astype(np.float32), scene_radius(centres, center, self.near, self.far)


def look_at_point(poses, fallback_depth: float) -> np.ndarray:
    """[3] float64: the least-squares point closest to every camera's optical axis (the rays
    through (cx, cy)), i.e. where the cameras look; when the axes are (nearly) parallel, the
    mean of the camera positions moved forward by `fallback_depth`. poses: [N, 4, 4] OpenCV."""
    poses = np.asarray(poses, np.float64)
    centres = poses[:, :3, 3]
    axes = poses[:, :3, 2] / np.linalg.norm(poses[:, :3, 2], axis=1, keepdims=True)
    # Σ (I − a aᵀ) c = Σ (I − a aᵀ) o: the normal equations of Σ distance(c, axis_i)².
    projectors = np.eye(3) - axes[:, :, None] * axes[:, None, :]  # [N, 3, 3]
    lhs = projectors.sum(axis=0)
    rhs = np.einsum("nij,nj->i", projectors, centres)
    eigenvalues = np.linalg.eigvalsh(lhs)
    if eigenvalues[0] > 1e-6 * max(eigenvalues[-1], 1e-12):
        return np.linalg.solve(lhs, rhs)
    return (centres + fallback_depth * axes).mean(axis=0)

"""Scene models: how a capture's space is laid out for sampling. The numpy home (the torch one
is `train/scene_model.py`; tests tie the two).

A scene model is data, named in a checkpoint's render_config and the ONNX metadata
(`scene_model`), and applied in two places (training, the torch reference renderer, the
viewer's pipeline, its skipping and bake, the web page): to the rays, right after they are
built from a camera (`warp_rays`: forward), and to the samples placed on them
(`sample_depths`, `warp_samples`: unbounded). Everything downstream (points o + t·d, the
occupancy grid, the fast field's box, the compositor's δ = t_{i+1} − t_i) works in the warped
space unchanged, and the network sees each ray's world direction (`view_directions`):

    object   no warp: an object in a box (the visual hull's scenes). Rays are the camera's.
    forward  forward-facing captures (LLFF): normalised device coordinates of a reference
             camera looking down +z in the model's world frame (x right, y down, OpenCV axes),
             as NeRF does for LLFF (Mildenhall et al. 2020, appendix C), in OpenCV axes:

                 x' = ax·x/z,  y' = ay·y/z,  z' = 1 − 2n/z,   ax = 2fx/W, ay = 2fy/H

             which sends the frustum z ∈ [n, ∞) to z' ∈ [−1, 1). A ray o + s·d (o moved onto
             the near plane z = n first) is a straight line in this space,
             o' + t·d' with t ∈ [0, 1):

                 o' = (ax·ox/oz, ay·oy/oz, 1 − 2n/oz)
                 d' = (ax·(dx/dz − ox/oz), ay·(dy/dz − oy/oz), 2n/oz)

             so stratified t between near = 0 and far = 1 are samples linear in disparity
             (1/z), dense near the cameras and reaching infinity: the room behind the object
             is inside the model instead of painted on the walls of a box.

    unbounded  captures all around (360°) with their room behind: rays stay the world's, but
             every sample point is contracted (mip-NeRF 360, Barron et al. 2022, with the L∞
             norm as nerfstudio's nerfacto does, so that the contracted space is the cube
             [−2, 2]³ the grids fill):

                 contract(x) = x                        where ‖x‖∞ ≤ 1
                             = (2 − 1/‖x‖∞) · x/‖x‖∞     elsewhere

             The samples are placed uniformly in s = g(t), g(t) = t for t ≤ 1, 2 − 1/t beyond
             (nerfacto's piecewise sampler: uniform in depth over the unit region, uniform in
             disparity beyond it), between g(near) and g(far) (`sample_depths`): as many
             samples for the room out to infinity as for the unit region. Points o + t·d are
             contracted one by one (`warp_samples`), so a ray is a curve in the grids' space,
             δ stays the world's t_{i+1} − t_i, and what uses a fixed sample spacing (the
             occupancy threshold, the distortion loss) takes it in s (`step_scale`).

The loaders choose the model (`train.data`): LLFF folders are `forward`, in a world frame
normalised so that the mean camera sits at the origin looking down +z with the nearest depth
bound at 1/NEAR_PLANE_MARGIN (the rule, `forward_normalisation`), recorded as data_from_world.
Real captures whose cameras look around are `unbounded` (`unbounded_normalisation`: the origin
at the point the cameras look at, z up, the farthest camera at distance 1).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from export.format.errors import UserError

OBJECT = "object"
FORWARD = "forward"
UNBOUNDED = "unbounded"
KINDS = (OBJECT, FORWARD, UNBOUNDED)

NEAR_PLANE = 1.0
"""z of the NDC near plane in a forward scene's normalised frame (NeRF's `near = 1.`)."""
NEAR_PLANE_MARGIN = 0.75
"""The normalisation scales a forward capture so that its nearest depth bound lands at
NEAR_PLANE / NEAR_PLANE_MARGIN: the near plane lies a quarter in front of the nearest content
(NeRF's LLFF loader: `sc = 1 / (bds.min() · 0.75)`)."""
MIN_FORWARD_DZ = 1e-6
"""Smallest z component of a forward scene's ray direction: a ray that does not go forward
(away from the near plane) has no NDC image; it is bent to run (almost) parallel to it."""
UNBOUNDED_NEAR = 0.05
"""An unbounded scene's nearest sample (world t, along the raw ray direction; the farthest
camera is at distance 1 from the origin): nerfstudio's near for its real captures."""
UNBOUNDED_FAR = 1000.0
"""... and its farthest; the last sample's δ is LAST_DELTA, so what lies beyond is in it."""
UNBOUNDED_DEPTH_SHOWN = 4.0
"""The depth shown white in an unbounded scene's depth views: twice the farthest camera's
distance from the centre (a room around the cameras is within it)."""
UNBOUNDED_GEOMETRY_EXTENT = UNBOUNDED_DEPTH_SHOWN
"""Geometry out of an unbounded scene (`nerf-export --mesh/--points`) keeps the world cube of
this half side about the centre by default: the room around the cameras. Beyond it lie the
sky's and the far background's surfaces, as far out as the samples reach (~100× the cameras'
distance) and as coarse as the contraction's last quarter makes them."""
UNBOUNDED_CENTER = (0.0, 0.0, 0.0)
UNBOUNDED_RADIUS = 2.0
"""The contracted space is the cube of this half side about the origin: the grids' box."""


def contract(points) -> np.ndarray:
    """mip-NeRF 360's contraction with the L∞ norm (module docstring): [..., 3] -> [..., 3]
    in [−2, 2]³, the identity on the unit cube. Float64 inside."""
    x = np.asarray(points, np.float64)
    r = np.max(np.abs(x), axis=-1, keepdims=True)
    return x * contraction_scale(r)


def contraction_scale(r) -> np.ndarray:
    """The factor `contract` multiplies a point by at L∞ norm r (float64): 1 on the unit cube,
    (2 − 1/r) / r beyond (every home computes it so: x · ((2 − 1/r) / r) in float64)."""
    r = np.asarray(r, np.float64)
    safe = np.maximum(r, 1.0)
    return np.where(r <= 1.0, 1.0, (2.0 - 1.0 / safe) / safe)


def uncontract(points) -> np.ndarray:
    """The inverse of `contract` for points [..., 3] with ‖y‖∞ < 2."""
    y = np.asarray(points, np.float64)
    r = np.max(np.abs(y), axis=-1, keepdims=True)
    with np.errstate(divide="ignore", invalid="ignore"):
        outside = y / (r * (2.0 - r))
    return np.where(r <= 1.0, y, outside)


def to_sample_space(t):
    """s = g(t): t for t ≤ 1, 2 − 1/t beyond (module docstring)."""
    t = np.asarray(t, np.float64)
    with np.errstate(divide="ignore"):
        return np.where(t <= 1.0, t, 2.0 - 1.0 / t)


def from_sample_space(s):
    """t = g⁻¹(s) for s < 2: s for s ≤ 1, 1 / (2 − s) beyond."""
    s = np.asarray(s, np.float64)
    with np.errstate(divide="ignore"):
        return np.where(s <= 1.0, s, 1.0 / (2.0 - s))


@dataclass(frozen=True)
class SceneModel:
    """How rays are warped before sampling (module docstring). kind: one of KINDS."""

    kind: str = OBJECT
    ndc_scale: tuple[float, float] = (1.0, 1.0)
    """forward: (ax, ay) = (2·fx / W, 2·fy / H) of the reference camera."""
    near_plane: float = NEAR_PLANE
    """forward: n, the z of the near plane in the model's world frame."""

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ValueError(f"scene model must be one of {KINDS}, got {self.kind!r}")

    @property
    def warped(self) -> bool:
        return self.kind != OBJECT

    @property
    def sample_range(self) -> tuple[float, float] | None:
        """(near, far) of the samples: t along the warped rays (forward: [0, 1]; unbounded:
        along the world rays, UNBOUNDED_NEAR to UNBOUNDED_FAR); None: the scene's own bounds."""
        if self.kind == FORWARD:
            return 0.0, 1.0
        return (UNBOUNDED_NEAR, UNBOUNDED_FAR) if self.kind == UNBOUNDED else None

    def depth_display_range(self, near: float, far: float) -> tuple[float, float]:
        """The depths shown black and white in depth views: near to far, but for an unbounded
        scene near to UNBOUNDED_DEPTH_SHOWN (its far is 1000: every depth would look black)."""
        return (near, min(far, UNBOUNDED_DEPTH_SHOWN)) if self.contracted else (near, far)

    @property
    def contracted(self) -> bool:
        """Whether sample points are warped one by one (`warp_samples`), not the rays."""
        return self.kind == UNBOUNDED

    def sample_depths(self, n_samples: int, near: float, far: float) -> np.ndarray:
        """[N] float32 the depths t of the samples of every ray (the left edges of N equal
        bins, as the handout's t_i = near + (i − 1)/N · (far − near)): in t, or for an
        unbounded scene in s = g(t), mapped back."""
        if not self.contracted:  # float32, in the order of train.sampling.stratified_sampling
            return (np.arange(n_samples, dtype=np.float32) * np.float32((far - near) / n_samples)
                    + np.float32(near))
        i = np.arange(n_samples, dtype=np.float64)
        s_near, s_far = to_sample_space(near), to_sample_space(far)
        return from_sample_space(s_near + i * ((s_far - s_near) / n_samples)).astype(np.float32)

    def sample_spacing(self, n_samples: int, near: float, far: float) -> float:
        """The samples' bin width, in s for an unbounded scene (where a step of s is one of t
        inside the unit region), in t otherwise."""
        if self.contracted:
            return float(to_sample_space(far) - to_sample_space(near)) / n_samples
        return (far - near) / n_samples

    def warp_samples(self, points) -> np.ndarray:
        """Sample points o + t·d [..., 3] (float32) -> where the network and the occupancy grid
        see them: contracted for an unbounded scene, unchanged otherwise."""
        if not self.contracted:
            return np.asarray(points, np.float32)
        return contract(points).astype(np.float32)

    # -- files ----------------------------------------------------------------------------
    def to_dict(self) -> dict:
        if self.kind in (OBJECT, UNBOUNDED):
            return {"kind": self.kind}
        return {"kind": self.kind, "ndc_scale": [float(a) for a in self.ndc_scale],
                "near_plane": float(self.near_plane)}

    @classmethod
    def from_dict(cls, value, source: str = "model") -> "SceneModel":
        """The scene model a render_config / metadata records (None: object, as every file
        from before the key). UserError naming `source` for anything else."""
        if value is None:
            return cls()
        try:
            kind = value["kind"]
            if kind == OBJECT:
                return cls()
            if kind == UNBOUNDED:
                return cls(UNBOUNDED)
            if kind == FORWARD:
                ax, ay = (float(a) for a in value["ndc_scale"])
                near_plane = float(value["near_plane"])
                if not (ax > 0 and ay > 0 and near_plane > 0):
                    raise ValueError("ndc_scale and near_plane must be positive")
                return cls(FORWARD, (ax, ay), near_plane)
            raise ValueError(f"unknown kind {kind!r} (known: {', '.join(KINDS)})")
        except (KeyError, TypeError, ValueError) as error:
            raise UserError(f"{source}: bad 'scene_model' {value!r}: {error}") from None

    # -- rays -----------------------------------------------------------------------------
    def warp_rays(self, origins, directions):
        """(origins', directions', view_directions), each [..., 3] float32: the rays to sample
        (t between `sample_range`), and the world directions the network sees.

        origins, directions: [..., 3] world rays (directions not normalised)."""
        origins = np.asarray(origins, np.float32)
        directions = np.asarray(directions, np.float32)
        if self.kind != FORWARD:
            return origins, directions, directions
        o = origins.astype(np.float64)
        d = directions.astype(np.float64)
        dz = np.maximum(d[..., 2], MIN_FORWARD_DZ)
        n = self.near_plane
        shift = (n - o[..., 2]) / dz  # onto the near plane z = n
        ox = o[..., 0] + shift * d[..., 0]
        oy = o[..., 1] + shift * d[..., 1]
        ax, ay = self.ndc_scale
        warped_o = np.stack((ax * ox / n, ay * oy / n, np.full_like(ox, -1.0)), axis=-1)
        warped_d = np.stack((ax * (d[..., 0] / dz - ox / n), ay * (d[..., 1] / dz - oy / n),
                             np.full_like(ox, 2.0)), axis=-1)
        return warped_o.astype(np.float32), warped_d.astype(np.float32), directions

    def warp_points(self, points) -> np.ndarray:
        """World points [..., 3] -> warped space (forward: z must exceed 0)."""
        points = np.asarray(points, np.float64)
        if self.kind == UNBOUNDED:
            return contract(points)
        if self.kind == OBJECT:
            return points
        ax, ay = self.ndc_scale
        z = points[..., 2]
        return np.stack((ax * points[..., 0] / z, ay * points[..., 1] / z,
                         1.0 - 2.0 * self.near_plane / z), axis=-1)

    def points_at(self, origins, directions, t) -> np.ndarray:
        """World points [n, 3] (float64) at depth t [n] of the world rays origins, directions
        [n, 3] (not normalised), t as the samples and the compositor's depth count it: along
        the warped ray for a forward scene (NDC, in [0, 1)), along the world ray otherwise."""
        t = np.asarray(t, np.float64).reshape(-1, 1)
        if self.kind != FORWARD:
            return (np.asarray(origins, np.float64).reshape(-1, 3)
                    + t * np.asarray(directions, np.float64).reshape(-1, 3))
        o, d, _ = self.warp_rays(np.reshape(origins, (-1, 3)), np.reshape(directions, (-1, 3)))
        return self.unwarp_points(o.astype(np.float64) + t * d.astype(np.float64))

    def sample_density(self, points, sigma) -> np.ndarray:
        """σ [...] at warped points [..., 3] -> σ per unit of the samples' spacing (float32):
        σ · `step_scale` for an unbounded scene (so one iso-level means the same opacity a
        sample step near the cameras and out in the room), σ itself otherwise (a forward
        scene's σ is already per NDC depth)."""
        sigma = np.asarray(sigma, np.float32)
        if not self.contracted:
            return sigma
        return (sigma * step_scale(points)).astype(np.float32)

    def unwarp_points(self, points) -> np.ndarray:
        """The inverse of `warp_points`: warped points [..., 3] (forward: z' < 1) -> world."""
        points = np.asarray(points, np.float64)
        if self.kind == UNBOUNDED:
            return uncontract(points)
        if self.kind == OBJECT:
            return points
        ax, ay = self.ndc_scale
        z = 2.0 * self.near_plane / (1.0 - points[..., 2])
        return np.stack((points[..., 0] * z / ax, points[..., 1] * z / ay, z), axis=-1)


def forward_normalisation(poses, near_bounds) -> tuple[np.ndarray, float]:
    """(world_from_data [4, 4] similarity, scale) for a forward-facing capture.

    poses: [N, 4, 4] camera-to-world in the data file's frame, OpenCV axes; near_bounds: [N]
    the views' nearest content depths (LLFF's bounds). The rule: the origin at the mean camera
    centre; +z along the mean viewing direction, −y along the cameras' mean up made orthogonal
    to it, x = y × z; then every length × scale with scale = NEAR_PLANE / (NEAR_PLANE_MARGIN ·
    min(near_bounds)), so the nearest content is at z ≈ 1.33 and the NDC near plane at 1.
    """
    poses = np.asarray(poses, np.float64)
    near = float(np.min(near_bounds))
    if not near > 0:
        raise UserError(f"a forward-facing scene needs positive near bounds, got {near}")
    centre = poses[:, :3, 3].mean(axis=0)
    forward = poses[:, :3, 2].mean(axis=0)
    forward /= np.linalg.norm(forward)
    down = poses[:, :3, 1].mean(axis=0)
    down -= forward * (down @ forward)
    down /= np.linalg.norm(down)
    right = np.cross(down, forward)
    rotation = np.stack((right, down, forward), axis=1)  # model axes in the data frame
    scale = NEAR_PLANE / (NEAR_PLANE_MARGIN * near)
    world_from_data = np.eye(4)
    world_from_data[:3, :3] = scale * rotation.T
    world_from_data[:3, 3] = -scale * rotation.T @ centre
    return world_from_data, scale


def forward_scene_model(K, height: int, width: int) -> SceneModel:
    """The forward scene model of a reference camera K [3, 3] for images height × width."""
    K = np.asarray(K, np.float64)
    return SceneModel(FORWARD, (float(2.0 * K[0, 0] / width), float(2.0 * K[1, 1] / height)),
                      NEAR_PLANE)


def step_scale(points) -> np.ndarray:
    """[...] the world length of a unit step of s at contracted points [..., 3]: 1 inside the
    unit cube, (1 / (2 − r))² at ‖y‖∞ = r beyond it (t² at the distance t = 1 / (2 − r) a ray
    from near the origin has there). An occupancy cell there matters at a density this many
    times lower than one of the unit region (`train.fast.FastField.update_occupancy`)."""
    r = np.max(np.abs(np.asarray(points, np.float64)), axis=-1)
    return np.where(r <= 1.0, 1.0, 1.0 / np.maximum(2.0 - r, 1e-6) ** 2)


def unbounded_normalisation(poses) -> tuple[np.ndarray, float]:
    """(world_from_data [4, 4] similarity, scale) for a capture all around a place.

    poses: [N, 4, 4] camera-to-world in the data file's frame, OpenCV axes. The rule: the
    origin at the point nearest to every camera's optical axis in the least-squares sense
    (where a 360° capture looks; nerf-pytorch's spherify does the same), or the mean camera
    centre when the axes are nearly parallel (the smallest eigenvalue of Σ(I − aaᵀ) under
    1e-3 per camera) or that point is behind the cameras on average (they look outward); +z along the
    cameras' mean up (−y), +x along the first camera's right made orthogonal to it, y = z × x;
    then every length × scale with scale = 1 / the farthest camera's distance from the origin,
    so the cameras lie in the unit ball and the contraction's unit cube holds them."""
    poses = np.asarray(poses, np.float64)
    centres, axes = poses[:, :3, 3], poses[:, :3, 2]
    axes = axes / np.linalg.norm(axes, axis=1, keepdims=True)
    projectors = np.eye(3) - axes[:, :, None] * axes[:, None, :]
    centre = centres.mean(axis=0)
    system = projectors.sum(axis=0)
    # axes (nearly) parallel: no point is nearest to them all (its solve would fly off)
    if np.linalg.eigvalsh(system)[0] > 1e-3 * len(poses):
        focus = np.linalg.solve(system, np.einsum("nij,nj->i", projectors, centres))
        if np.mean(np.einsum("ni,ni->n", focus - centres, axes)) > 0:
            centre = focus
    up = -poses[:, :3, 1].mean(axis=0)
    if not np.linalg.norm(up) > 1e-9:
        raise UserError("an unbounded scene needs cameras whose up directions agree on average")
    up /= np.linalg.norm(up)
    right = poses[0, :3, 0] - up * (poses[0, :3, 0] @ up)
    if not np.linalg.norm(right) > 1e-9:  # the first camera looks straight up or down
        right = np.cross(up, [1.0, 0.0, 0.0] if abs(up[0]) < 0.9 else [0.0, 1.0, 0.0])
    right /= np.linalg.norm(right)
    rotation = np.stack((right, np.cross(up, right), up), axis=1)  # model axes in the data frame
    distance = float(np.max(np.linalg.norm(centres - centre, axis=1)))
    scale = 1.0 / distance if distance > 1e-9 else 1.0
    world_from_data = np.eye(4)
    world_from_data[:3, :3] = scale * rotation.T
    world_from_data[:3, 3] = -scale * rotation.T @ centre
    return world_from_data, scale

"""The rendering pipeline shared by the window and headless modes, one separately timed stage each:

    camera pose ─► rays (numpy) ─► stratified depths + points ─► network(points, directions)
        (ORT per chunk) ─► upload to SSBOs ─► compositing (compute shader) ─► arrays or textures

The CPU half (`ScenePipeline.blocks`: rays + inference) touches no GL, so the window runs it in a
worker thread; the GL half (viewer.compositor.Compositor: upload + compositing) runs where the
context lives. A frame is produced block by block (`SampleBlock`: consecutive pixels, row-major)
so memory stays bounded at any resolution and a worker can abandon a stale frame between blocks.
`ScenePipeline.for_model(model, settings)` builds the whole CPU half of an exported model from one
`RenderSettings`; the window and headless modes both start there.

Two calling conventions, one per level:

- the network, `Infer`: a plain function `infer(points [n, 3], directions [n, 3]) -> (rgb [n, 3],
  sigma [n])` evaluated on every sample it is given (`onnx_infer` wraps a model; tests pass numpy
  fields);
- the ray-level infer the pipeline calls, once per block: an object with
  `infer_rays(origins [n_rays, 3], directions [n_rays, 3], times) -> (rgb [n_rays·N, 3],
  sigma [n_rays·N])`, the network's outputs at the pipeline's N depths of every ray, ray-major,
  σ = 0 where a sample was skipped. It adds the seconds it spends to `times` (a StageTimes:
  building samples -> rays, the network -> inference). `DenseInfer` evaluates every sample;
  viewer.skipping.SkippingInfer evaluates only those in occupied cells and stops rays that are
  already opaque. The compositor is not touched by either: it treats σ ≤ 0 as empty.
  An infer that also has `infer_packed(origins, directions, times) -> viewer.skipping.Packed`
  (SkippingInfer) gives the pipeline only its evaluated samples: its blocks are packed, and
  their upload and compositing cost ∝ the samples evaluated, not rays × N.

Length (~540 lines): settings (with the moving frames' samples), stage timings, the dense
infer, the camera helpers and the pipeline's blocks; each part is short. The camera helpers
(`up_vector`, `forward_limits`, `orbit_camera`) are the part to move next (to viewer/camera.py,
beside OrbitCamera); left here for now because the window, headless renders, camera paths and
the web site all import them from this module.
"""

from __future__ import annotations

import math
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Callable, Iterator

import numpy as np

from export.format.conventions import view_intrinsics
from export.format.errors import check_memory
from export.format.occupancy import OccupancyGrid
from export.format.runtime import DEFAULT_CHUNK, default_threads
from export.format.scene_model import SceneModel
from viewer.bake import cached_occupancy
from viewer.camera import MAX_ELEVATION, OrbitCamera
from viewer.rays import get_rays, sample_points
from viewer.skipping import SkippingInfer

Infer = Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]
"""points [n, 3], raw directions [n, 3] (float32) -> rgb [n, 3] in [0, 1], sigma [n] raw density
(no ReLU). May be called with any n >= 0."""

DEFAULT_BLOCK_SAMPLES = 2**20
"""Samples (rays × N) per pipeline block (≈ 16 MiB of rgb + σ when dense; packed blocks hold only
the evaluated ones): how much a frame advances between the points where a window's worker may
abandon it, and what the GPU gets per upload. Larger blocks mean fewer, larger onnxruntime calls:
with skipping a block sends only its evaluated samples, a small fraction of it, so a smaller block
makes calls too small to pay for their overhead (measured: BENCHMARKS.md, "Viewer frame time at
size")."""
MIN_BAKED_FRACTION = 1e-4
"""A baked grid with fewer occupied cells than this (26 of 64³: one probe hit, dilated, keeps
27) is taken for a bake that found nothing, and not used (`model_occupancy`)."""
WINDOW_EARLY_STOP = 1e-3
"""The window's early ray termination threshold: colour error below it (`--early-stop`)."""
MOVING_SHARE = 0.25
"""The window's frames while the view moves take this share of the still frame's samples a
ray. On fern (128 samples) its moving frames sat at their smallest size (a 16th of the window
a side, 32²) and still took 103–151 ms to a first picture; with 32 samples 87–109 ms at 44–53²
(BENCHMARKS.md, "Session 19")."""
MIN_MOVING_SAMPLES = 16


def moving_samples_for(samples: int, given: int | None = None) -> int:
    """Samples a ray of the window's moving frames: `given`, else MOVING_SHARE of `samples`
    (at least MIN_MOVING_SAMPLES, at most `samples`)."""
    if given is not None:
        return int(given)
    return max(min(MIN_MOVING_SAMPLES, samples), round(samples * MOVING_SHARE))


@dataclass(frozen=True)
class RenderSettings:
    """How a scene model is rendered, headless or in the window. The defaults are the exact
    render (headless); `for_window()` gives the window's, approximate but faster."""

    chunk: int = DEFAULT_CHUNK
    """Samples per onnxruntime call: memory, not quality."""
    samples: int | None = None
    """Samples per ray (None: the model's)."""
    block_samples: int = DEFAULT_BLOCK_SAMPLES
    """Samples per pipeline block (see DEFAULT_BLOCK_SAMPLES)."""
    early_stop: float | None = None
    """Stop evaluating a ray once its transmittance is below this (None: exact render)."""
    bake: bool = False
    """Bake an occupancy grid and skip empty space: for models without one (the course NeRF),
    or refined from the model's own (viewer/bake.py; approximate, so off by default here)."""
    bake_threshold: float | None = None
    """σδ above which a baked cell counts as occupied (None: the bake's default)."""
    moving_samples: int | None = None
    """The window: samples per ray of its frames while the view moves (None: MOVING_SHARE of
    the frame's own, `moving_samples_for`); the still view's refinement uses every sample."""

    @classmethod
    def for_window(cls, **given) -> "RenderSettings":
        """The window's settings: early stop at WINDOW_EARLY_STOP and baking on, unless given."""
        return cls(**{"early_stop": WINDOW_EARLY_STOP, "bake": True, **given})


@dataclass
class StageTimes:
    """Seconds spent per stage (summed over the blocks of a frame)."""

    rays: float = 0.0  # rays, depths, sample points (with skipping: the occupied ones; numpy)
    inference: float = 0.0  # the network: onnxruntime (with early stop: the march too)
    upload: float = 0.0  # numpy -> shader-storage buffers
    compositing: float = 0.0  # compute-shader dispatch, finished, plus the read-back if any

    def add(self, other: "StageTimes") -> None:
        self.rays += other.rays
        self.inference += other.inference
        self.upload += other.upload
        self.compositing += other.compositing

    @property
    def total(self) -> float:
        return self.rays + self.inference + self.upload + self.compositing

    def milliseconds(self) -> dict[str, float]:
        return {"rays": 1e3 * self.rays, "inference": 1e3 * self.inference,
                "upload": 1e3 * self.upload, "compositing": 1e3 * self.compositing,
                "total": 1e3 * self.total}


@dataclass
class SampleBlock:
    """Network outputs for the pixels first_pixel .. first_pixel + n_rays − 1 of a frame
    (row-major from the top-left). Dense: rgb [n_rays, N, 3], sigma [n_rays, N] raw. Packed
    (sample and ray_start given, viewer.skipping.Packed): rgb [k, 3], sigma [k] of the evaluated
    samples only, sample [k] their depth indices, ray_start [n_rays + 1]. depths: [N] shared by
    every ray. times: the rays and inference stages of this block."""

    first_pixel: int
    rgb: np.ndarray
    sigma: np.ndarray
    depths: np.ndarray
    times: StageTimes = field(default_factory=StageTimes)
    sample: np.ndarray | None = None
    ray_start: np.ndarray | None = None

    @property
    def packed(self) -> bool:
        return self.ray_start is not None

    @property
    def n_rays(self) -> int:
        return int(len(self.ray_start) - 1 if self.packed else self.sigma.shape[0])

    @property
    def n_evaluated(self) -> int:
        """Samples whose network outputs the block holds."""
        return int(self.sigma.size)


@dataclass
class Frame:
    """One rendered view. rgb [H, W, 3] is the raw composite Σ wᵢcᵢ (what
    train.rendering.volumetric_rendering returns, no background); depth, opacity [H, W]."""

    rgb: np.ndarray
    depth: np.ndarray
    opacity: np.ndarray
    times: StageTimes
    samples_per_pixel: int
    evaluated_per_pixel: float | None = None
    """Samples sent to the network per pixel (mean): samples_per_pixel minus what was skipped."""

    def over(self, background) -> np.ndarray:
        """[H, W, 3] rgb + (1 − opacity)·background, clipped to [0, 1]: what the window shows."""
        background = np.asarray(background, dtype=np.float32).reshape(3)
        return np.clip(self.rgb + (1.0 - self.opacity[..., None]) * background, 0.0, 1.0)


# --- inference ---------------------------------------------------------------------------------

_POOLS: dict[tuple[int, str], ThreadPoolExecutor] = {}
_POOLS_LOCK = threading.Lock()


def _pool(workers: int, name: str = "nerf-onnx-infer") -> ThreadPoolExecutor:
    """One thread pool per (size, purpose), shared by every pipeline of the process (its
    threads idle between frames). Their tasks never wait on tasks of the same pool."""
    with _POOLS_LOCK:
        if (workers, name) not in _POOLS:
            _POOLS[workers, name] = ThreadPoolExecutor(workers, thread_name_prefix=name)
        return _POOLS[workers, name]


def session_threads(model) -> int:
    """The intra-op threads of an OnnxModel's onnxruntime session (1 when it cannot say)."""
    try:
        return max(1, int(model.session.get_session_options().intra_op_num_threads))
    except (AttributeError, TypeError, ValueError):  # a stand-in model without a real session
        return 1


def onnx_infer(model, chunk: int = DEFAULT_CHUNK, workers: int | None = None) -> Infer:
    """The network of an export.format.runtime.OnnxModel, run in chunks of `chunk` samples.

    workers: onnxruntime calls run side by side (threads; onnxruntime releases the GIL), the
    samples split evenly between them. None: every core this process may use when the session
    is single-threaded (open_model(threads=1)), else 1. Single-threaded calls side by side cost
    less CPU per sample than one multi-threaded call, because the grid lookups (GridSample)
    parallelise only over their few channels (2 a level in 3D, 4 in the atlas lookup of
    train/atlas.py; measured in 3D: BENCHMARKS.md, "Viewer frame time at size")."""
    if int(chunk) != chunk or chunk < 1:
        raise ValueError(f"chunk must be a positive integer, got {chunk!r}")
    if workers is None:
        workers = max(1, default_threads() // session_threads(model))
    if int(workers) != workers or workers < 1:
        raise ValueError(f"workers must be a positive integer, got {workers!r}")
    chunk, workers = int(chunk), int(workers)
    if workers == 1:
        return lambda points, directions: model.run(points, directions, chunk=chunk)
    pool = _pool(workers)

    def infer(points: np.ndarray, directions: np.ndarray):
        points = np.ascontiguousarray(points, dtype=np.float32)
        directions = np.ascontiguousarray(directions, dtype=np.float32)
        n = len(points)
        parts = max(workers, -(-n // chunk)) if n else 1
        bounds = np.linspace(0, n, parts + 1).round().astype(int)
        rgb = np.empty((n, 3), np.float32)
        sigma = np.empty(n, np.float32)

        def run(k):
            a, b = bounds[k], bounds[k + 1]
            if b > a:
                rgb[a:b], sigma[a:b] = model.run_chunk(points[a:b], directions[a:b])

        for done in [pool.submit(run, k) for k in range(parts)]:
            done.result()  # re-raises a failed call's error here
        return rgb, sigma

    return infer


class DenseInfer:
    """The ray-level infer that evaluates every sample: the network on `sample_points` of each
    ray at `depths` [N], every sample seeing its ray's raw direction (the graph normalises it)."""

    def __init__(self, network: Infer, depths, scene_model: SceneModel | None = None):
        self.network = network
        self.depths = np.asarray(depths, dtype=np.float32)
        self.scene_model = scene_model or SceneModel()

    def infer_rays(self, origins: np.ndarray, directions: np.ndarray, times=None,
                   view_directions=None):
        """origins, directions [n_rays, 3] -> rgb [n_rays·N, 3], sigma [n_rays·N];
        view_directions [n_rays, 3]: what the network sees (None: `directions`)."""
        start = time.perf_counter()
        points = self.scene_model.warp_samples(sample_points(origins, directions, self.depths))
        seen = directions if view_directions is None else view_directions
        sample_dirs = np.broadcast_to(seen[:, None, :], points.shape)
        points = points.reshape(-1, 3)
        sample_dirs = np.ascontiguousarray(sample_dirs).reshape(-1, 3)
        middle = time.perf_counter()
        rgb, sigma = self.network(points, sample_dirs)
        if times is not None:
            times.rays += middle - start
            times.inference += time.perf_counter() - middle
        return rgb, sigma


def model_occupancy(model, network: Infer, settings: RenderSettings,
                    log=print) -> OccupancyGrid | None:
    """The occupancy grid a scene model is rendered with: its own (metadata), or with
    settings.bake one baked for it (none of its own) or refined from its own (viewer/bake.py,
    cached next to the model); None when it has none and none is baked. A failed bake is
    logged and the model's own grid (or none) is used."""
    occupancy = OccupancyGrid.from_metadata(model.metadata, str(getattr(model, "path", "model")))
    if not settings.bake:
        return occupancy
    try:
        baked = cached_occupancy(model, network, sigma_delta=settings.bake_threshold, log=log,
                                 refine=occupancy)
    except Exception as error:  # onnxruntime's errors share no narrower base class
        # a model that fails to run fails its frames too, and those errors are shown
        # where the user looks (window title, one-line CLI error)
        first_line = (str(error).strip().splitlines() or [type(error).__name__])[0]
        log(f"occupancy baking failed ({first_line[:120]}); rendering without it")
        return occupancy
    if baked.fraction < MIN_BAKED_FRACTION:
        # a weakly trained model can fall under the threshold everywhere: skipping by such a
        # grid shows black, while every sample (the exact path) shows what the model holds
        fallback = "its own grid" if occupancy is not None else "every sample (exact)"
        log(f"the baked grid keeps {100 * baked.fraction:.3g}% of its cells (almost no σ·δ "
            f"above the bake threshold): rendering with {fallback} instead; a lower "
            "--bake-threshold keeps more")
        return occupancy
    return baked


BYTES_PER_PIXEL = 160
"""Peak bytes per pixel of a frame outside the blocks: its rays (built in float64), the
composited rgb/depth/opacity and the picture written (an estimate, rounded up)."""
BYTES_PER_SAMPLE = 64
"""Bytes per sample of a block: points, directions, rgb, σ and onnxruntime's copies."""


def check_render_memory(height: int, width: int, samples: int, block_samples: int,
                        kept_per_pixel: int = 0, what: str = "this render") -> None:
    """UserError up front when a height × width render with `samples` per ray would not fit
    in memory (export.format.errors.check_memory): a block holds at least one whole ray, and
    kept_per_pixel bytes per pixel stay for the whole run (frames of a turntable, views of
    --poses)."""
    pixels = int(height) * int(width)
    needed = (pixels * (BYTES_PER_PIXEL + int(kept_per_pixel))
              + max(int(block_samples), int(samples)) * BYTES_PER_SAMPLE)
    check_memory(needed, f"{what} ({width}×{height}, {samples} samples per ray)")


# --- cameras -----------------------------------------------------------------------------------

def up_vector(poses) -> np.ndarray:
    """World up [3] for orbiting: the signed world axis nearest the cameras' mean "up" (−y in
    OpenCV axes). Training cameras rarely roll, so this recovers +z for Blender/course scenes and
    the procedural one, and −y for scenes captured in OpenCV world axes. poses: [N, 4, 4]."""
    ups = -np.asarray(poses, dtype=np.float64)[:, :3, 1]
    mean = ups.mean(axis=0)
    axis = int(np.argmax(np.abs(mean)))
    up = np.zeros(3)
    up[axis] = 1.0 if mean[axis] >= 0 else -1.0
    return up


FORWARD_MIN_SWING = 10.0
"""Degrees a forward-facing model's orbit may at least turn from its first camera."""


def forward_limits(metadata: dict) -> dict:
    """OrbitCamera limits that keep a forward-facing model's camera near its captured frustum:
    swings of twice the largest angle between two training cameras seen from the focus point
    (scene_center; at least FORWARD_MIN_SWING), and zoom within ½–2× the first camera's
    distance."""
    poses = np.asarray(metadata["poses"], np.float64)
    offsets = poses[:, :3, 3] - np.asarray(metadata["scene_center"], np.float64)
    units = offsets / np.linalg.norm(offsets, axis=1, keepdims=True)
    spread = math.degrees(math.acos(float(np.clip((units @ units[0]).min(), -1.0, 1.0))))
    radius = float(np.linalg.norm(offsets[0]))
    return {"max_swing": max(FORWARD_MIN_SWING, 2.0 * spread), "min_radius": 0.5 * radius,
            "max_radius": 2.0 * radius}


def orbit_camera(metadata: dict, azimuth: float | None = None, elevation: float | None = None,
                 radius: float | None = None) -> OrbitCamera:
    """An OrbitCamera around the scene centre, up from `up_vector` of the training poses, that
    resets to the first training pose and starts there, or at the given azimuth / elevation
    (degrees about the up axis; clamped to ±MAX_ELEVATION) / radius where given."""
    poses = np.asarray(metadata["poses"], dtype=np.float64)
    options = forward_limits(metadata) if (metadata.get("scene_model") or {}).get(
        "kind") == "forward" else {}
    camera = OrbitCamera.from_pose(poses[0], metadata["scene_center"], up_vector(poses),
                                   **options)
    if radius is not None:
        camera.radius = float(radius)
    if azimuth is not None:
        camera.azimuth = float(azimuth)
    if elevation is not None:
        camera.elevation = float(np.clip(elevation, -MAX_ELEVATION, MAX_ELEVATION))
    return camera


# --- the CPU half ------------------------------------------------------------------------------

class ScenePipeline:
    """The CPU half of a scene render: rays, depths, points and inference, in blocks.

    metadata: a scene model's decoded metadata (export.format.runtime): near, far, n_samples,
    height, width, intrinsics, background. network: see `Infer` (e.g. `onnx_infer(model)`).
    n_samples: override the metadata's samples per ray. block_samples: samples per block.
    occupancy / early_stop: skip samples outside the grid's occupied cells / stop rays whose
    transmittance fell below early_stop (viewer.skipping); neither: every sample (`DenseInfer`).
    `infer` is the resulting ray-level infer. Holds no GL state: `blocks` may run in any thread.
    """

    def __init__(self, metadata: dict, network: Infer, n_samples: int | None = None,
                 block_samples: int = DEFAULT_BLOCK_SAMPLES,
                 occupancy: OccupancyGrid | None = None, early_stop: float | None = None):
        self.metadata, self.network = metadata, network
        self.occupancy, self.early_stop = occupancy, early_stop
        self.near = float(metadata["near"])
        self.far = float(metadata["far"])
        self.n_samples = int(n_samples if n_samples is not None else metadata["n_samples"])
        if self.n_samples < 1:
            raise ValueError(f"n_samples must be >= 1, got {self.n_samples}")
        if block_samples < 1:
            raise ValueError(f"block_samples must be >= 1, got {block_samples}")
        self.block_samples = int(block_samples)
        self.train_hw = (int(metadata["height"]), int(metadata["width"]))
        self.K = np.asarray(metadata["intrinsics"], dtype=np.float64)
        self.background = tuple(float(c) for c in metadata.get("background", (0.0, 0.0, 0.0)))
        self.scene_model = SceneModel.from_dict(metadata.get("scene_model"))
        if not self.far > self.near:
            raise ValueError(f"far must be > near, got near={self.near}, far={self.far}")
        self.depths = self.scene_model.sample_depths(self.n_samples, self.near, self.far)
        if occupancy is None and not early_stop:
            self.infer = DenseInfer(network, self.depths, self.scene_model)
        else:
            self.infer = SkippingInfer(network, self.depths, occupancy, early_stop or None,
                                       scene_model=self.scene_model)

    @classmethod
    def for_model(cls, model, settings: RenderSettings = RenderSettings(),
                  log=print) -> "ScenePipeline":
        """The pipeline of a scene model (export.format.runtime.OnnxModel): its network through
        onnxruntime in chunks of settings.chunk, with the occupancy grid of `model_occupancy`
        and settings.early_stop. log: where baking reports."""
        network = onnx_infer(model, settings.chunk)
        return cls(model.metadata, network, settings.samples, settings.block_samples,
                   model_occupancy(model, network, settings, log), settings.early_stop)

    def with_samples(self, n_samples: int) -> "ScenePipeline":
        """This pipeline at another sample count (its network and occupancy grid shared)."""
        if n_samples == self.n_samples:
            return self
        return ScenePipeline(self.metadata, self.network, n_samples, self.block_samples,
                             self.occupancy, self.early_stop)

    @property
    def depth_shown(self) -> tuple[float, float]:
        """(depth shown black, depth shown white) in depth views (`depth_image`)."""
        return self.scene_model.depth_display_range(self.near, self.far)

    def intrinsics(self, height: int, width: int) -> np.ndarray:
        """K [3, 3] for a render of height × width (`view_intrinsics` of the training camera)."""
        return view_intrinsics(self.K, self.train_hw, (height, width))

    def rays_per_block(self) -> int:
        return max(1, self.block_samples // self.n_samples)

    def blocks(self, pose, height: int, width: int, K=None,
               rays_per_block: int | None = None) -> Iterator[SampleBlock]:
        """Evaluate the network for every sample of the view, `rays_per_block` pixels at a time.

        pose: [4, 4] camera-to-world (OpenCV axes); K: [3, 3] intrinsics at height × width
        (default `intrinsics(height, width)`). Yields SampleBlocks covering all height·width
        pixels in row-major order, each with its own rays/inference timings.
        """
        start = time.perf_counter()
        K = self.intrinsics(height, width) if K is None else np.asarray(K, dtype=np.float64)
        origins, directions = get_rays(height, width, K, pose)
        origins, directions, seen = self.scene_model.warp_rays(origins.reshape(-1, 3),
                                                               directions.reshape(-1, 3))
        setup = time.perf_counter() - start
        step = rays_per_block or self.rays_per_block()
        n_rays, n_samples = height * width, self.n_samples
        if hasattr(self.infer, "prepare"):
            yield from self._overlapped_blocks(origins, directions, seen, step, setup)
            return
        for first in range(0, n_rays, step):
            times = StageTimes(rays=setup)
            setup = 0.0
            stop = min(first + step, n_rays)
            rgb, sigma = self.infer.infer_rays(origins[first:stop], directions[first:stop], times,
                                               seen[first:stop])
            n_block = stop - first
            yield SampleBlock(first, np.asarray(rgb, np.float32).reshape(n_block, n_samples, 3),
                              np.asarray(sigma, np.float32).reshape(n_block, n_samples),
                              self.depths, times)

    def _overlapped_blocks(self, origins, directions, seen, step: int, setup: float):
        """Packed blocks of a skipping infer (viewer.skipping.SkippingInfer), the numpy half of
        the next block (`prepare`: its candidate samples, single-threaded) built in a helper
        thread while the network runs on this one (`evaluate`), which would otherwise leave a
        core idle. Its seconds go to times.rays, the network's to times.inference: they
        overlap, so their sum can exceed the block's wall time. A generator closed early (a
        cancelled window frame) leaves at most one block's preparation to finish unused."""
        n_rays = origins.shape[0]

        def prepare(first):
            start = time.perf_counter()
            prepared = self.infer.prepare(origins[first:first + step],
                                          directions[first:first + step],
                                          seen[first:first + step])
            return prepared, time.perf_counter() - start

        pool = _pool(1, "nerf-onnx-prepare")
        starts = list(range(0, n_rays, step))
        pending = pool.submit(prepare, 0) if starts else None
        for k, first in enumerate(starts):
            prepared, seconds = pending.result()
            pending = pool.submit(prepare, starts[k + 1]) if k + 1 < len(starts) else None
            times = StageTimes(rays=setup + seconds)
            setup = 0.0
            start = time.perf_counter()
            packed = self.infer.evaluate(prepared)
            times.inference += time.perf_counter() - start
            yield SampleBlock(first, packed.rgb, packed.sigma, self.depths, times,
                              packed.sample, packed.ray_start)


def render_frame(pipeline: ScenePipeline, compositor, pose, height: int, width: int,
                 K=None) -> Frame:
    """Render one view to numpy: every stage of the pipeline, timed; compositor: a
    viewer.compositor.Compositor. pose [4, 4] c2w OpenCV; K [3, 3] at height × width
    (default: the training camera scaled, `view_intrinsics`)."""
    n_pixels = height * width
    rgb = np.empty((n_pixels, 3), np.float32)
    depth = np.empty(n_pixels, np.float32)
    opacity = np.empty(n_pixels, np.float32)
    times = StageTimes()
    evaluated = 0
    for block in pipeline.blocks(pose, height, width, K):
        pixels = slice(block.first_pixel, block.first_pixel + block.n_rays)
        rgb[pixels], depth[pixels], opacity[pixels] = compositor.composite_block(
            block, times=block.times)
        times.add(block.times)
        evaluated += block.n_evaluated
    return Frame(rgb.reshape(height, width, 3), depth.reshape(height, width),
                 opacity.reshape(height, width), times, pipeline.n_samples,
                 evaluated / max(n_pixels, 1))


def depth_image(depth: np.ndarray, near: float, far: float) -> np.ndarray:
    """[H, W] depth -> [H, W, 3] grey in [0, 1], black at near, white at far (the display's
    depth mode, shaders/quad.frag)."""
    grey = np.clip((depth - near) / (far - near), 0.0, 1.0)
    return np.repeat(grey[..., None], 3, axis=-1).astype(np.float32)


def to_uint8(image: np.ndarray) -> np.ndarray:
    """[..., 3] float in [0, 1] -> uint8, rounded."""
    return np.round(np.clip(image, 0.0, 1.0) * 255.0).astype(np.uint8)

"""The rendering pipeline shared by the window and headless modes, one separately timed stage each:

    camera pose ─► rays (numpy) ─► stratified depths + points ─► infer(points, directions)
        (ORT per chunk) ─► upload to SSBOs ─► compositing (compute shader) ─► arrays or textures

The CPU half (`ScenePipeline.blocks`: rays + inference) touches no GL, so the window runs it in a
worker thread; the GL half (`GpuStage`: upload + compositing) runs where the context lives. A
frame is produced block by block (`SampleBlock`: consecutive pixels, row-major) so memory stays
bounded at any resolution and a worker can abandon a stale frame between blocks.

The per-sample network call is a plain function `infer(points [n, 3], directions [n, 3]) ->
(rgb [n, 3], sigma [n])` (`onnx_infer` wraps a model). A later empty-space-skipping model (an
occupancy grid) only needs another `infer` that evaluates the occupied samples and returns
σ = 0 for the rest: the compositor is not touched, it already treats σ ≤ 0 as empty.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable, Iterator

import numpy as np

from export.posefile import from_file_intrinsics, to_file_intrinsics
from viewer.camera import OrbitCamera
from viewer.rays import get_rays, sample_points, scale_intrinsics, stratified_depths

Infer = Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]
"""points [n, 3], raw directions [n, 3] (float32) -> rgb [n, 3] in [0, 1], sigma [n] raw density
(no ReLU). May be called with any n >= 0."""

DEFAULT_CHUNK = 65536
"""Samples per onnxruntime call (export.runtime.DEFAULT_CHUNK): memory, not quality."""
DEFAULT_BLOCK_SAMPLES = 2**18
"""Samples per pipeline block (≈ 7 MiB of rgb + σ): how much a frame advances between the points
where a window's worker may abandon it, and what the GPU gets per upload."""


@dataclass
class StageTimes:
    """Seconds spent per stage (summed over the blocks of a frame)."""

    rays: float = 0.0  # rays, depths, sample points, per-sample directions (numpy)
    inference: float = 0.0  # infer(): onnxruntime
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
    (row-major from the top-left). rgb: [n_rays, N, 3]; sigma: [n_rays, N] raw; depths: [N]
    shared by every ray. times: the rays and inference stages of this block."""

    first_pixel: int
    rgb: np.ndarray
    sigma: np.ndarray
    depths: np.ndarray
    times: StageTimes = field(default_factory=StageTimes)

    @property
    def n_rays(self) -> int:
        return int(self.sigma.shape[0])


@dataclass
class Frame:
    """One rendered view. rgb [H, W, 3] is the raw composite Σ wᵢcᵢ (what
    train.rendering.volumetric_rendering returns, no background); depth, opacity [H, W]."""

    rgb: np.ndarray
    depth: np.ndarray
    opacity: np.ndarray
    times: StageTimes
    samples_per_pixel: int

    def over(self, background) -> np.ndarray:
        """[H, W, 3] rgb + (1 − opacity)·background, clipped to [0, 1]: what the window shows."""
        background = np.asarray(background, dtype=np.float32).reshape(3)
        return np.clip(self.rgb + (1.0 - self.opacity[..., None]) * background, 0.0, 1.0)


def onnx_infer(model, chunk: int = DEFAULT_CHUNK) -> Infer:
    """The default `infer`: an export.runtime.OnnxModel run in chunks of `chunk` samples."""
    if int(chunk) != chunk or chunk < 1:
        raise ValueError(f"chunk must be a positive integer, got {chunk!r}")

    def infer(points: np.ndarray, directions: np.ndarray):
        return model.run(points, directions, chunk=int(chunk))

    return infer


def scene_infer(model, chunk: int = DEFAULT_CHUNK, depths=None,
                early_stop: float | None = None, bake: bool = False, log=print,
                bake_threshold: float | None = None) -> Infer:
    """The `infer` for a scene model: `onnx_infer`, wrapped by empty-space skipping when the
    model carries an occupancy grid or `bake` makes one (viewer/bake.py: baked for a model
    without one, refined from the model's own otherwise; bake_threshold: its σδ threshold,
    None = the bake's default) and by early ray termination when `early_stop` is set
    (viewer/skipping.py). depths: [N] the pipeline's sample depths (needed by the wrapper)."""
    from export.runtime import OccupancyGrid
    from viewer.skipping import SkippingInfer

    base = onnx_infer(model, chunk)
    occupancy = OccupancyGrid.from_metadata(model.metadata, str(getattr(model, "path", "model")))
    if bake:
        from viewer.bake import cached_occupancy

        try:
            occupancy = cached_occupancy(model, base, sigma_delta=bake_threshold, log=log,
                                         refine=occupancy)
        except Exception as error:  # onnxruntime's errors share no narrower base class
            # a model that fails to run fails its frames too, and those errors are shown
            # where the user looks (window title, one-line CLI error)
            first_line = (str(error).strip().splitlines() or [type(error).__name__])[0]
            log(f"occupancy baking failed ({first_line[:120]}); rendering without it")
    if occupancy is None and not early_stop:
        return base
    return SkippingInfer(base, depths, occupancy, early_stop or None)


def view_intrinsics(K, from_hw: tuple[int, int], to_hw: tuple[int, int]) -> np.ndarray:
    """K [3, 3] of the training camera (image size from_hw = (H, W)) for a render of size to_hw.

    Same aspect ratio: exactly viewer.rays.scale_intrinsics. Another aspect (a resized window):
    square pixels are kept and the vertical field of view follows the height; the extra (or
    missing) width is added (cut) symmetrically, so nothing is stretched.
    """
    (H, W), (h, w) = from_hw, to_hw
    if min(H, W, h, w) < 1:
        raise ValueError(f"image sizes must be positive, got {from_hw} -> {to_hw}")
    if h * W == w * H:
        return scale_intrinsics(K, from_hw, to_hw)
    scale = h / H
    K = to_file_intrinsics(K)  # image-plane coordinates, as scale_intrinsics scales them
    K[:2, :] *= scale  # fx, skew, cx, fy, cy: one scale for both axes keeps pixels square
    K[0, 2] += 0.5 * (w - W * scale)
    return from_file_intrinsics(K)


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


def orbit_camera(metadata: dict, **options) -> OrbitCamera:
    """An OrbitCamera around the scene centre starting at (and resetting to) the first training
    pose; up from `up_vector` of the training poses. options go to OrbitCamera."""
    poses = np.asarray(metadata["poses"], dtype=np.float64)
    return OrbitCamera.from_pose(poses[0], metadata["scene_center"], up_vector(poses), **options)


class ScenePipeline:
    """The CPU half of a scene render: rays, depths, points and inference, in blocks.

    metadata: a scene model's decoded metadata (export.runtime): near, far, n_samples, height,
    width, intrinsics, background. infer: see `Infer` (e.g. `onnx_infer(model, chunk)`).
    n_samples: override the metadata's samples per ray. block_samples: samples per block.
    Holds no GL state: `blocks` may run in any thread.
    """

    def __init__(self, metadata: dict, infer: Infer, n_samples: int | None = None,
                 block_samples: int = DEFAULT_BLOCK_SAMPLES):
        self.metadata = metadata
        self.infer = infer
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
        self.depths = stratified_depths(self.n_samples, self.near, self.far)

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
        origins, directions = origins.reshape(-1, 3), directions.reshape(-1, 3)
        setup = time.perf_counter() - start
        step = rays_per_block or self.rays_per_block()
        n_rays, n_samples = height * width, self.n_samples
        for first in range(0, n_rays, step):
            times = StageTimes(rays=setup)
            setup = 0.0
            start = time.perf_counter()
            stop = min(first + step, n_rays)
            infer_rays = getattr(self.infer, "infer_rays", None)
            if infer_rays is not None:  # e.g. SkippingInfer: builds only the points it needs
                middle = time.perf_counter()
                rgb, sigma = infer_rays(origins[first:stop], directions[first:stop])
                times.rays += middle - start
                times.inference += time.perf_counter() - middle
                n_block = stop - first
                yield SampleBlock(first, np.asarray(rgb, np.float32).reshape(n_block, n_samples, 3),
                                  np.asarray(sigma, np.float32).reshape(n_block, n_samples),
                                  self.depths, times)
                continue
            points = sample_points(origins[first:stop], directions[first:stop], self.depths)
            # every sample sees its ray's raw direction; the graph normalises it
            sample_dirs = np.broadcast_to(directions[first:stop, None, :], points.shape)
            points = points.reshape(-1, 3)
            sample_dirs = np.ascontiguousarray(sample_dirs).reshape(-1, 3)
            middle = time.perf_counter()
            rgb, sigma = self.infer(points, sample_dirs)
            end = time.perf_counter()
            times.rays += middle - start
            times.inference += end - middle
            n_block = stop - first
            yield SampleBlock(first, np.asarray(rgb, np.float32).reshape(n_block, n_samples, 3),
                              np.asarray(sigma, np.float32).reshape(n_block, n_samples),
                              self.depths, times)


class GpuStage:
    """The GL half: upload a SampleBlock and composite it with the compute shader
    (viewer.compositor.Compositor). Must be used in the thread that owns `ctx`."""

    def __init__(self, ctx):
        from viewer.compositor import Compositor

        self.ctx = ctx
        self.compositor = Compositor(ctx)

    def _batches(self, block: SampleBlock):
        step = self.compositor.max_rays_per_batch(block.sigma.shape[1])
        for start in range(0, block.n_rays, step):
            stop = start + step
            yield start, block.rgb[start:stop], block.sigma[start:stop]

    def composite(self, block: SampleBlock) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Composite the block and read it back: rgb [n_rays, 3], depth [n_rays], opacity
        [n_rays] float32. Adds the upload and compositing times to block.times."""
        parts = []
        for _, rgb, sigma in self._batches(block):
            start = time.perf_counter()
            batch = self.compositor.upload(rgb, sigma, block.depths)
            middle = time.perf_counter()
            self.compositor.dispatch(batch, sync=True)
            parts.append(self.compositor.read(batch))
            block.times.upload += middle - start
            block.times.compositing += time.perf_counter() - middle
        if len(parts) == 1:
            return parts[0]
        return tuple(np.concatenate(column) for column in zip(*parts))

    def composite_to_textures(self, block: SampleBlock, color_texture, depth_texture=None) -> None:
        """Composite the block into its pixels of color_texture (RGBA32F: rgb, opacity) and
        depth_texture (R32F), no read-back. Adds upload and compositing times to block.times."""
        for offset, rgb, sigma in self._batches(block):
            start = time.perf_counter()
            batch = self.compositor.upload(rgb, sigma, block.depths)
            middle = time.perf_counter()
            self.compositor.dispatch(batch, color_texture, depth_texture,
                                     block.first_pixel + offset, sync=True)
            block.times.upload += middle - start
            block.times.compositing += time.perf_counter() - middle

    def release(self) -> None:
        self.compositor.release()


def render_frame(pipeline: ScenePipeline, gpu: GpuStage, pose, height: int, width: int,
                 K=None) -> Frame:
    """Render one view to numpy: every stage of the pipeline, timed. pose [4, 4] c2w OpenCV;
    K [3, 3] at height × width (default: the training camera scaled, `view_intrinsics`)."""
    n_pixels = height * width
    rgb = np.empty((n_pixels, 3), np.float32)
    depth = np.empty(n_pixels, np.float32)
    opacity = np.empty(n_pixels, np.float32)
    times = StageTimes()
    for block in pipeline.blocks(pose, height, width, K):
        pixels = slice(block.first_pixel, block.first_pixel + block.n_rays)
        rgb[pixels], depth[pixels], opacity[pixels] = gpu.composite(block)
        times.add(block.times)
    return Frame(rgb.reshape(height, width, 3), depth.reshape(height, width),
                 opacity.reshape(height, width), times, pipeline.n_samples)


def depth_image(depth: np.ndarray, near: float, far: float) -> np.ndarray:
    """[H, W] depth -> [H, W, 3] grey in [0, 1], black at near, white at far (the display's
    depth mode, shaders/quad.frag)."""
    grey = np.clip((depth - near) / (far - near), 0.0, 1.0)
    return np.repeat(grey[..., None], 3, axis=-1).astype(np.float32)


def to_uint8(image: np.ndarray) -> np.ndarray:
    """[..., 3] float in [0, 1] -> uint8, rounded."""
    return np.round(np.clip(image, 0.0, 1.0) * 255.0).astype(np.uint8)


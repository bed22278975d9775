"""Volume rendering on the GPU: a compute shader (shaders/composite.comp) that computes exactly
what train.rendering.volumetric_rendering computes, one invocation per ray.

One API, `Compositor.composite`: rays in, (image, depth, opacity) out, read back to numpy, or
written into a frame's textures (`make_textures`: RGBA32F colour + opacity, R32F depth) for
display without a read-back. Inputs larger than the driver's largest shader-storage block
(128 MiB on llvmpipe) are split into batches, each run as three stages: `upload` (numpy ->
SSBOs), `dispatch` (run the shader; waits for the GPU so the time is the shader's), `read`
(SSBO -> numpy). With `times` (a viewer.pipeline.StageTimes) the seconds of upload and of
dispatch + read are added to times.upload and times.compositing. Buffers are kept and grown,
never re-created per frame.

`composite_packed` is the same for packed samples (what viewer.skipping evaluates: per ray only
the samples it sent to the network, CSR-style, with their index into the shared depths): the
shader walks only those, in work and upload ∝ the evaluated samples instead of rays × N, with
the dense result bit for bit (a skipped sample has σ = 0: α = 0 adds nothing).
`composite_block` takes a viewer.pipeline.SampleBlock of either form.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from export.format.conventions import LAST_DELTA
from viewer.gl import load_shader_source

LOCAL_SIZE_X = 64

RAY_OUT_FLOATS = 5  # r, g, b, depth, opacity
FLOAT_BYTES = 4
_BINDINGS = {"rgb": 0, "sigma": 1, "depths": 2, "out": 3, "sample": 4, "ray_start": 5}


@dataclass(frozen=True)
class Batch:
    """What `upload` put on the GPU: the shape `dispatch` and `read` work on."""

    n_rays: int
    n_samples: int
    per_ray_depths: bool
    packed: bool = False


def make_textures(ctx, width: int, height: int):
    """(color RGBA32F, depth R32F) textures of one width × height frame, nearest filtering: what
    `Compositor.composite(..., textures=)` fills and viewer.display.Display draws."""
    color = ctx.texture((width, height), 4, dtype="f4")
    depth = ctx.texture((width, height), 1, dtype="f4")
    for texture in (color, depth):
        texture.filter = (ctx.NEAREST, ctx.NEAREST)
    return color, depth


class Compositor:
    """GPU compositor bound to a moderngl context (GL >= 4.3); use it in the context's thread.

    All arrays are float32. rgb: [n_rays, N, 3] sample colours; sigma: [n_rays, N] raw density
    (ReLU is applied here); depths: [N] shared by every ray or [n_rays, N], increasing along a ray.
    """

    def __init__(self, ctx, local_size_x: int = LOCAL_SIZE_X):
        self.ctx = ctx
        self.local_size_x = int(local_size_x)
        self._programs = {
            (images, packed): ctx.compute_shader(load_shader_source("composite.comp", {
                "LOCAL_SIZE_X": self.local_size_x,
                "LAST_DELTA": LAST_DELTA,
                "OUTPUT_IMAGES": images,
                "PACKED": packed,
            }))
            for images in (False, True) for packed in (False, True)
        }
        self._buffers: dict[str, object] = {}
        self._dummy_depth = None
        self.max_block_bytes = int(ctx.info["GL_MAX_SHADER_STORAGE_BLOCK_SIZE"])
        self.max_groups = tuple(int(n) for n in ctx.info["GL_MAX_COMPUTE_WORK_GROUP_COUNT"][:2])

    # --- the call --------------------------------------------------------------------------
    def composite(self, rgb, sigma, depths, textures=None, first_pixel: int = 0, times=None):
        """Composite every ray, batch by batch.

        Without textures: returns image [n_rays, 3], depth [n_rays], opacity [n_rays], float32,
        equal to volumetric_rendering's rgb, depth, opacity. With textures = (color, depth) from
        `make_textures` (depth may be None): ray r lands on pixel first_pixel + r, row-major from
        the top-left, so a frame can be filled block by block; returns None. times: see the
        module docstring.
        """
        rgb, sigma, depths = self._check(rgb, sigma, depths)
        color_texture, depth_texture = textures if textures is not None else (None, None)
        parts = []
        n_rays, n_samples = sigma.shape
        step = self.max_rays_per_batch(n_samples)
        for start in range(0, max(n_rays, 1), step):
            stop = min(start + step, n_rays)
            began = time.perf_counter()
            batch = self.upload(rgb[start:stop], sigma[start:stop],
                                depths[start:stop] if depths.ndim == 2 else depths)
            uploaded = time.perf_counter()
            self.dispatch(batch, color_texture, depth_texture, first_pixel + start, sync=True)
            if textures is None:
                parts.append(self.read(batch))
            if times is not None:
                times.upload += uploaded - began
                times.compositing += time.perf_counter() - uploaded
        if textures is not None:
            return None
        if len(parts) == 1:
            return parts[0]
        return tuple(np.concatenate(column) for column in zip(*parts))

    def composite_block(self, block, textures=None, times=None):
        """`composite` or `composite_packed` of a viewer.pipeline.SampleBlock (dense or packed),
        its rays landing on pixels block.first_pixel + r with textures."""
        if block.packed:
            return self.composite_packed(block.rgb, block.sigma, block.sample, block.ray_start,
                                         block.depths, textures, block.first_pixel, times)
        return self.composite(block.rgb, block.sigma, block.depths, textures, block.first_pixel,
                              times)

    def composite_packed(self, rgb, sigma, sample, ray_start, depths, textures=None,
                         first_pixel: int = 0, times=None):
        """`composite` for packed samples: ray r has entries ray_start[r] .. ray_start[r+1] − 1
        of rgb [k, 3], sigma [k] and sample [k] (indices into depths [N], increasing along a
        ray). ray_start: [n_rays + 1] from 0 to k. Same outputs as `composite` on the dense
        arrays with σ = 0 (and any colour) at the samples not listed."""
        rgb, sigma, sample, ray_start, depths = self._check_packed(rgb, sigma, sample, ray_start,
                                                                   depths)
        color_texture, depth_texture = textures if textures is not None else (None, None)
        n_rays, parts = len(ray_start) - 1, []
        limit = self.max_block_bytes // (3 * FLOAT_BYTES)  # samples per batch: rgb is the largest
        start = 0
        while start < max(n_rays, 1):
            # the most rays from `start` whose samples (and outputs) fit one storage block
            stop = int(np.searchsorted(ray_start, ray_start[start] + limit, side="right")) - 1
            stop = min(max(stop, start + 1), n_rays, start + self.max_rays_per_batch(1))
            if stop > start and ray_start[stop] - ray_start[start] > limit:
                raise ValueError(f"one ray has {ray_start[stop] - ray_start[start]} samples, "
                                 f"more than one shader-storage block holds ({limit})")
            began = time.perf_counter()
            first, last = int(ray_start[start]), int(ray_start[max(stop, start)])
            batch = self._upload_packed(rgb[first:last], sigma[first:last], sample[first:last],
                                        ray_start[start:stop + 1] - ray_start[start], depths)
            uploaded = time.perf_counter()
            self.dispatch(batch, color_texture, depth_texture, first_pixel + start, sync=True)
            if textures is None:
                parts.append(self.read(batch))
            if times is not None:
                times.upload += uploaded - began
                times.compositing += time.perf_counter() - uploaded
            start = max(stop, start + 1)
        if textures is not None:
            return None
        if len(parts) == 1:
            return parts[0]
        return tuple(np.concatenate(column) for column in zip(*parts))

    # --- sizes -------------------------------------------------------------------------------
    def max_rays_per_batch(self, n_samples: int) -> int:
        """Most rays one upload can hold: the largest block per ray, rgb (N · 3 floats) or the
        output (5 floats), must fit in one shader-storage block."""
        floats_per_ray = max(n_samples * 3, RAY_OUT_FLOATS)
        return max(1, self.max_block_bytes // (floats_per_ray * FLOAT_BYTES))

    def _buffer(self, name: str, nbytes: int):
        """The reusable SSBO `name`, grown (to the next power of two, capped at the block limit)
        when it is smaller than nbytes."""
        buffer = self._buffers.get(name)
        if buffer is None or buffer.size < nbytes:
            if buffer is not None:
                buffer.release()
            size = max(nbytes, min(1 << max(nbytes - 1, 1).bit_length(), self.max_block_bytes))
            buffer = self._buffers[name] = self.ctx.buffer(reserve=size)
        return buffer

    # --- stages ------------------------------------------------------------------------------
    @staticmethod
    def _check(rgb, sigma, depths) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        rgb, sigma, depths = (np.ascontiguousarray(a, dtype=np.float32) for a in (rgb, sigma, depths))
        if rgb.ndim != 3 or rgb.shape[2] != 3:
            raise ValueError(f"rgb must be [n_rays, n_samples, 3], got {list(rgb.shape)}")
        n_rays, n_samples = rgb.shape[:2]
        if n_samples < 1:
            raise ValueError("need at least one sample per ray")
        if sigma.shape != (n_rays, n_samples):
            raise ValueError(f"sigma must be [n_rays, n_samples] = {[n_rays, n_samples]}, "
                             f"got {list(sigma.shape)}")
        if depths.shape not in ((n_samples,), (n_rays, n_samples)):
            raise ValueError(f"depths must be [n_samples] or [n_rays, n_samples] for "
                             f"{[n_rays, n_samples]}, got {list(depths.shape)}")
        return rgb, sigma, depths

    @staticmethod
    def _check_packed(rgb, sigma, sample, ray_start, depths):
        rgb, sigma, depths = (np.ascontiguousarray(a, dtype=np.float32) for a in (rgb, sigma, depths))
        sample = np.ascontiguousarray(sample, dtype=np.uint32)
        ray_start = np.ascontiguousarray(ray_start, dtype=np.uint32)
        k = sigma.shape[0] if sigma.ndim == 1 else -1
        if rgb.shape != (k, 3) or sample.shape != (k,):
            raise ValueError(f"packed rgb [k, 3], sigma [k], sample [k] disagree: "
                             f"{list(rgb.shape)}, {list(sigma.shape)}, {list(sample.shape)}")
        if depths.ndim != 1 or depths.size < 1:
            raise ValueError(f"packed samples need shared depths [N], got {list(depths.shape)}")
        if ray_start.ndim != 1 or ray_start.size < 1 or ray_start[0] != 0 \
                or ray_start[-1] != k or np.any(np.diff(ray_start.astype(np.int64)) < 0):
            raise ValueError(f"ray_start must rise from 0 to {k} (the samples listed)")
        if k and int(sample.max()) >= depths.size:
            raise ValueError(f"sample indices must be below N = {depths.size}")
        return rgb, sigma, sample, ray_start, depths

    def _upload_packed(self, rgb, sigma, sample, ray_start, depths) -> Batch:
        """Write one packed batch (rays ray_start[0] .. of one call) into the input buffers."""
        for name, array in (("rgb", rgb), ("sigma", sigma), ("sample", sample),
                            ("ray_start", ray_start), ("depths", depths)):
            if array.nbytes:
                self._buffer(name, array.nbytes).write(array)
        return Batch(len(ray_start) - 1, depths.size, False, packed=True)

    def upload(self, rgb, sigma, depths) -> Batch:
        """Write one batch (at most max_rays_per_batch(N) rays) into the input buffers."""
        rgb, sigma, depths = self._check(rgb, sigma, depths)
        n_rays, n_samples = sigma.shape
        if n_rays > self.max_rays_per_batch(n_samples):
            raise ValueError(f"{n_rays} rays × {n_samples} samples exceed one shader-storage "
                             f"block; upload at most {self.max_rays_per_batch(n_samples)} rays "
                             f"(composite() splits automatically)")
        for name, array in (("rgb", rgb), ("sigma", sigma), ("depths", depths)):
            if array.nbytes:
                self._buffer(name, array.nbytes).write(array)
        return Batch(n_rays, n_samples, depths.ndim == 2)

    def _groups(self, n_rays: int) -> tuple[int, int]:
        groups = -(-n_rays // self.local_size_x)
        groups_x = min(groups, self.max_groups[0])
        return groups_x, -(-groups // groups_x)

    def dispatch(self, batch: Batch, color_texture=None, depth_texture=None,
                 first_pixel: int = 0, sync: bool = False) -> None:
        """Run the shader on the uploaded batch.

        Without textures, results go to the output SSBO (fetch them with `read`). With
        color_texture (RGBA32F: r, g, b, opacity) and optionally depth_texture (R32F), ray r
        is stored at pixel first_pixel + r, row-major, texture row 0 = image row 0.
        sync: wait for the GPU (for timing); a memory barrier is issued either way.
        """
        if batch.n_rays == 0:
            return
        images = color_texture is not None
        program = self._programs[images, batch.packed]
        program["n_rays"].value = batch.n_rays
        program["n_samples"].value = batch.n_samples
        inputs = ("rgb", "sigma", "depths", "sample", "ray_start") if batch.packed else (
            "rgb", "sigma", "depths")
        if not batch.packed:  # the packed shader has no per-ray depths (the uniform is gone)
            program["per_ray_depths"].value = batch.per_ray_depths
        for name in inputs:
            if name not in self._buffers:  # a batch without samples wrote nothing
                self._buffer(name, 16)
            self._buffers[name].bind_to_storage_buffer(_BINDINGS[name])
        if images:
            self._check_textures(color_texture, depth_texture, first_pixel + batch.n_rays)
            if depth_texture is None:
                depth_texture = self._dummy_depth_texture()  # stores outside it are discarded
            program["first_pixel"].value = first_pixel
            color_texture.bind_to_image(0, read=False, write=True)
            depth_texture.bind_to_image(1, read=False, write=True)
        else:
            out = self._buffer("out", batch.n_rays * RAY_OUT_FLOATS * FLOAT_BYTES)
            out.bind_to_storage_buffer(_BINDINGS["out"])
        program.run(*self._groups(batch.n_rays))
        self.ctx.memory_barrier()
        if sync:
            self.ctx.finish()

    def read(self, batch: Batch) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Results of the last SSBO dispatch: image [n_rays, 3], depth [n_rays], opacity [n_rays]."""
        if batch.n_rays == 0:
            return np.zeros((0, 3), np.float32), np.zeros(0, np.float32), np.zeros(0, np.float32)
        nbytes = batch.n_rays * RAY_OUT_FLOATS * FLOAT_BYTES
        rays = np.frombuffer(self._buffers["out"].read(size=nbytes), dtype=np.float32)
        rays = rays.reshape(batch.n_rays, RAY_OUT_FLOATS)
        return rays[:, :3].copy(), rays[:, 3].copy(), rays[:, 4].copy()

    # --- helpers -----------------------------------------------------------------------------
    @staticmethod
    def _check_textures(color_texture, depth_texture, end_pixel: int) -> None:
        if color_texture.components != 4 or color_texture.dtype != "f4":
            raise ValueError("color_texture must be RGBA32F (4 components, dtype 'f4')")
        width, height = color_texture.size
        if end_pixel > width * height:
            raise ValueError(f"pixels up to {end_pixel} do not fit a {width}×{height} texture")
        if depth_texture is not None:
            if depth_texture.components != 1 or depth_texture.dtype != "f4":
                raise ValueError("depth_texture must be R32F (1 component, dtype 'f4')")
            if depth_texture.size != color_texture.size:
                raise ValueError(f"depth_texture is {depth_texture.size}, color_texture "
                                 f"{color_texture.size}")

    def _dummy_depth_texture(self):
        if self._dummy_depth is None:
            self._dummy_depth = self.ctx.texture((1, 1), 1, dtype="f4")
        return self._dummy_depth

    def release(self) -> None:
        """Free the GL objects (the context stays)."""
        for buffer in self._buffers.values():
            buffer.release()
        self._buffers.clear()
        for program in self._programs.values():
            program.release()
        if self._dummy_depth is not None:
            self._dummy_depth.release()
            self._dummy_depth = None

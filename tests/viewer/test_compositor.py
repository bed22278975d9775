"""The GLSL compositor against train.rendering.volumetric_rendering, plus the GL plumbing it
stands on (viewer.gl shader loading / context errors) and the display quad (viewer.display)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import train.rendering
from export.format.errors import UserError
from train.rendering import volumetric_rendering
from viewer import compositor as compositor_module
from viewer.compositor import Compositor, make_textures
from viewer.display import Display
from viewer.pipeline import StageTimes
from viewer.gl import create_context, load_shader_source

ATOL = 1e-5  # colour, depth and opacity; rtol = 0 everywhere


def reference(rgb, sigma, depths):
    """torch volumetric_rendering on the same float32 arrays (depths broadcast per ray)."""
    depths = np.array(np.broadcast_to(depths, sigma.shape))
    result = volumetric_rendering(torch.from_numpy(rgb), torch.from_numpy(sigma),
                                  torch.from_numpy(depths))
    return result.rgb.numpy(), result.depth.numpy(), result.opacity.numpy()


def assert_matches_reference(outputs, rgb, sigma, depths):
    image, depth, opacity = outputs
    ref_image, ref_depth, ref_opacity = reference(rgb, sigma, depths)
    n_rays = sigma.shape[0]
    assert image.shape == (n_rays, 3) and depth.shape == (n_rays,) and opacity.shape == (n_rays,)
    assert image.dtype == depth.dtype == opacity.dtype == np.float32
    for name, got, want in (("rgb", image, ref_image), ("depth", depth, ref_depth),
                            ("opacity", opacity, ref_opacity)):
        assert np.all(np.isfinite(got)), name
        np.testing.assert_allclose(got, want, atol=ATOL, rtol=0, err_msg=name)


def random_inputs(n_rays, n_samples, seed, per_ray_depths=True, near=2.0, far=6.0):
    rng = np.random.default_rng(seed)
    rgb = rng.random((n_rays, n_samples, 3), dtype=np.float32)
    # a mix of empty, thin and dense samples, some negative (ReLU'd away)
    sigma = (rng.standard_normal((n_rays, n_samples)) * 3.0).astype(np.float32)
    sigma[rng.random((n_rays, n_samples)) < 0.3] = 0.0
    if per_ray_depths:
        depths = np.sort(rng.uniform(near, far, (n_rays, n_samples)), axis=1).astype(np.float32)
    else:
        depths = np.linspace(near, far, n_samples, endpoint=False, dtype=np.float32)
    return rgb, sigma, depths


def test_last_delta_matches_reference():
    assert compositor_module.LAST_DELTA == train.rendering.LAST_DELTA


def test_hand_worked_two_samples(compositor):
    # σ = (1, 1), t = (0, 1): δ = (1, 1e9); α = (1 − e⁻¹, 1); T = (1, e⁻¹)
    # w = (0.63212, 0.36788): colour = w₁·red + w₂·green, depth = w₂·1, opacity = 1
    rgb = np.array([[[1, 0, 0], [0, 1, 0]]], np.float32)
    sigma = np.ones((1, 2), np.float32)
    depths = np.array([0.0, 1.0], np.float32)
    image, depth, opacity = compositor.composite(rgb, sigma, depths)
    w1, w2 = 1 - math.exp(-1), math.exp(-1)
    np.testing.assert_allclose(image, [[w1, w2, 0]], atol=1e-6, rtol=0)
    np.testing.assert_allclose(depth, [w2], atol=1e-6, rtol=0)
    np.testing.assert_allclose(opacity, [1.0], atol=1e-6, rtol=0)


@pytest.mark.parametrize("n_samples", [1, 7, 64, 256])
@pytest.mark.parametrize("per_ray_depths", [True, False])
def test_matches_torch_random(compositor, n_samples, per_ray_depths):
    inputs = random_inputs(300, n_samples, seed=n_samples, per_ray_depths=per_ray_depths)
    assert_matches_reference(compositor.composite(*inputs), *inputs)


def test_non_uniform_depth_spacing(compositor):
    # very uneven gaps per ray, including a repeated depth (δ = 0)
    rgb, sigma, _ = random_inputs(50, 32, seed=1)
    rng = np.random.default_rng(2)
    gaps = rng.exponential(0.3, (50, 32)) ** 3
    gaps[:, 5] = 0.0
    depths = (0.5 + np.cumsum(gaps, axis=1)).astype(np.float32)
    assert_matches_reference(compositor.composite(rgb, sigma, depths), rgb, sigma, depths)


def test_zero_density_is_black(compositor):
    rgb, _, depths = random_inputs(64, 16, seed=3)
    sigma = np.zeros((64, 16), np.float32)
    image, depth, opacity = compositor.composite(rgb, sigma, depths)
    np.testing.assert_array_equal(image, 0.0)
    np.testing.assert_array_equal(depth, 0.0)
    np.testing.assert_array_equal(opacity, 0.0)


def test_negative_density_acts_as_zero(compositor):
    rgb, sigma, depths = random_inputs(64, 16, seed=4)
    negative = -np.abs(sigma) - 1.0
    outputs = compositor.composite(rgb, negative, depths)
    for got in outputs:
        np.testing.assert_array_equal(got, 0.0)
    assert_matches_reference(outputs, rgb, negative, depths)


@pytest.mark.parametrize("n_samples", [1, 8])
def test_huge_density_stays_finite(compositor, n_samples):
    rgb, _, depths = random_inputs(64, n_samples, seed=5)
    sigma = np.full((64, n_samples), 1e30, np.float32)  # σ·δ overflows float32 to inf
    outputs = compositor.composite(rgb, sigma, depths)
    assert_matches_reference(outputs, rgb, sigma, depths)
    np.testing.assert_allclose(outputs[0], rgb[:, 0], atol=ATOL, rtol=0)  # first sample opaque
    np.testing.assert_allclose(outputs[2], 1.0, atol=ATOL, rtol=0)


def test_stages_equal_composite(compositor):
    inputs = random_inputs(200, 24, seed=6)
    batch = compositor.upload(*inputs)
    assert (batch.n_rays, batch.n_samples, batch.per_ray_depths) == (200, 24, True)
    compositor.dispatch(batch, sync=True)
    staged = compositor.read(batch)
    for got, want in zip(staged, compositor.composite(*inputs)):
        np.testing.assert_array_equal(got, want)


def test_buffers_reused_and_grown(compositor):
    compositor.composite(*random_inputs(1000, 16, seed=7))
    rgb_buffer = compositor._buffers["rgb"]
    small = random_inputs(10, 16, seed=8)
    assert_matches_reference(compositor.composite(*small), *small)
    assert compositor._buffers["rgb"] is rgb_buffer  # smaller batch: same buffer
    big = random_inputs(3000, 16, seed=9)
    assert_matches_reference(compositor.composite(*big), *big)  # grown, stale data not read


def test_splits_batches_over_the_block_limit(compositor, monkeypatch):
    inputs = random_inputs(1000, 16, seed=10)
    whole = compositor.composite(*inputs)
    monkeypatch.setattr(compositor, "max_block_bytes", 300 * 16 * 3 * 4)  # 300 rays a batch
    assert compositor.max_rays_per_batch(16) == 300
    split = compositor.composite(*inputs)
    for got, want in zip(split, whole):
        np.testing.assert_array_equal(got, want)
    with pytest.raises(ValueError, match="exceed"):
        compositor.upload(*inputs)


def test_many_groups_use_the_second_dimension(compositor, monkeypatch):
    inputs = random_inputs(1000, 4, seed=11)
    monkeypatch.setattr(compositor, "max_groups", (3, 65535))  # 16 groups -> 3 × 6 grid
    assert compositor._groups(1000) == (3, 6)
    assert_matches_reference(compositor.composite(*inputs), *inputs)


def test_empty_and_bad_shapes(compositor):
    image, depth, opacity = compositor.composite(np.zeros((0, 4, 3)), np.zeros((0, 4)),
                                                 np.zeros(4))
    assert image.shape == (0, 3) and depth.shape == opacity.shape == (0,)
    rgb, sigma, depths = random_inputs(8, 4, seed=12)
    with pytest.raises(ValueError, match="rgb"):
        compositor.composite(rgb[..., :2], sigma, depths)
    with pytest.raises(ValueError, match="sigma"):
        compositor.composite(rgb, sigma[:, :3], depths)
    with pytest.raises(ValueError, match="depths"):
        compositor.composite(rgb, sigma, depths[:, :3])


def test_composite_into_textures_equals_read_back(gl_ctx, compositor):
    W, H = 13, 9
    inputs = random_inputs(W * H, 20, seed=13)
    image, depth, opacity = compositor.composite(*inputs)
    color_texture, depth_texture = make_textures(gl_ctx, W, H)
    try:
        assert compositor.composite(*inputs, textures=(color_texture, depth_texture)) is None
        color = np.frombuffer(color_texture.read(), np.float32).reshape(H, W, 4)
        depth_map = np.frombuffer(depth_texture.read(), np.float32).reshape(H, W)
        # row-major from the top-left: ray r is pixel (r % W, r // W), read() gives row 0 first
        np.testing.assert_allclose(color[..., :3], image.reshape(H, W, 3), atol=1e-7, rtol=0)
        np.testing.assert_allclose(color[..., 3], opacity.reshape(H, W), atol=1e-7, rtol=0)
        np.testing.assert_allclose(depth_map, depth.reshape(H, W), atol=1e-7, rtol=0)

        # chunk by chunk with first_pixel gives the same picture; no depth texture is fine too
        color_texture.write(np.zeros((H, W, 4), np.float32))
        rgb, sigma, depths = inputs
        for start in range(0, W * H, 50):
            part = slice(start, start + 50)
            compositor.composite(rgb[part], sigma[part], depths[part],
                                 textures=(color_texture, None), first_pixel=start)
        color = np.frombuffer(color_texture.read(), np.float32).reshape(H, W, 4)
        np.testing.assert_allclose(color[..., :3], image.reshape(H, W, 3), atol=1e-7, rtol=0)
        # batches split inside composite land at their own offsets too
        color_texture.write(np.zeros((H, W, 4), np.float32))
        with pytest.MonkeyPatch.context() as patch:
            patch.setattr(compositor, "max_block_bytes", 40 * 20 * 3 * 4)  # 40 rays a batch
            compositor.composite(*inputs, textures=(color_texture, depth_texture))
        color = np.frombuffer(color_texture.read(), np.float32).reshape(H, W, 4)
        np.testing.assert_allclose(color[..., :3], image.reshape(H, W, 3), atol=1e-7, rtol=0)
        with pytest.raises(ValueError, match="fit"):
            compositor.composite(*inputs, textures=(color_texture, None), first_pixel=1)
    finally:
        color_texture.release()
        depth_texture.release()


def test_composite_adds_its_upload_and_compositing_times(gl_ctx, compositor):
    inputs = random_inputs(1000, 16, seed=15)
    read_back, into_textures = StageTimes(rays=1.0, inference=2.0), StageTimes()
    compositor.composite(*inputs, times=read_back)
    assert (read_back.rays, read_back.inference) == (1.0, 2.0)  # only its own two stages
    assert read_back.upload > 0 and read_back.compositing > 0
    color_texture, depth_texture = make_textures(gl_ctx, 40, 25)
    try:
        compositor.composite(*inputs, textures=(color_texture, depth_texture),
                             times=into_textures)
    finally:
        color_texture.release()
        depth_texture.release()
    assert into_textures.upload > 0 and into_textures.compositing > 0


# --- viewer.gl --------------------------------------------------------------------------------
def test_shader_defines_follow_version_line():
    source = load_shader_source("composite.comp", {"LOCAL_SIZE_X": 32, "LAST_DELTA": 1e9,
                                                   "OUTPUT_IMAGES": True})
    lines = source.splitlines()
    assert lines[0] == "#version 430"
    assert lines[1:5] == ["#define LOCAL_SIZE_X 32", "#define LAST_DELTA 1000000000.0",
                          "#define OUTPUT_IMAGES 1", "#line 2"]
    assert load_shader_source("composite.comp").splitlines()[1] != "#line 2"
    with pytest.raises(ValueError, match="identifier"):
        load_shader_source("composite.comp", {"BAD NAME": 1})
    with pytest.raises(ValueError, match="finite"):
        load_shader_source("composite.comp", {"X": float("inf")})


def test_other_local_size_compiles_and_matches(gl_ctx):
    compositor = Compositor(gl_ctx, local_size_x=32)
    try:
        inputs = random_inputs(100, 9, seed=14)
        assert_matches_reference(compositor.composite(*inputs), *inputs)
    finally:
        compositor.release()


def test_context_failure_is_a_one_line_user_error(monkeypatch):
    import moderngl

    def fail(**kwargs):
        raise Exception("eglInitialize failed\n(0x3001)")

    monkeypatch.setattr(moderngl, "create_context", fail)
    with pytest.raises(UserError) as caught:
        create_context(require=430)
    message = str(caught.value)
    assert "\n" not in message
    assert "OpenGL 4.3" in message and "compute shaders" in message and "llvmpipe" in message
    assert "eglInitialize failed (0x3001)" in message


# --- viewer.display ---------------------------------------------------------------------------
@pytest.fixture
def display(gl_ctx):
    display = Display(gl_ctx, smooth=False)
    framebuffer = gl_ctx.simple_framebuffer((8, 6), components=4)
    yield display, framebuffer
    # bind framebuffer 0 first: releasing the bound framebuffer leaves moderngl a stale binding
    # that it restores (GL_INVALID_OPERATION) the next time it creates a framebuffer
    gl_ctx.detect_framebuffer(0).use()
    framebuffer.release()
    display.release()


def draw_and_read(gl_ctx, display, framebuffer, *args, **kwargs) -> np.ndarray:
    """Draw into the framebuffer; return [H, W, 4] uint8 with row 0 at the top."""
    framebuffer.use()
    framebuffer.clear(0.0, 0.0, 1.0, 1.0)  # blue: anything left unpainted shows
    display.draw(*args, **kwargs)
    pixels = np.frombuffer(framebuffer.read(components=4), np.uint8).reshape(6, 8, 4)
    return pixels[::-1]  # read() is bottom-up


def test_display_red_texture_shows_red(gl_ctx, display):
    view, framebuffer = display
    texture = gl_ctx.texture((4, 3), 4, np.tile(np.float32([1, 0, 0, 1]), (3, 4, 1)).tobytes(),
                             dtype="f4")
    try:
        pixels = draw_and_read(gl_ctx, view, framebuffer, texture)
    finally:
        texture.release()
    np.testing.assert_array_equal(pixels.reshape(-1, 4), np.tile([255, 0, 0, 255], (48, 1)))


def test_display_modes_and_orientation(gl_ctx, display):
    view, framebuffer = display
    # 1 × 2 image: top pixel green with opacity 0.5, bottom pixel empty; depths 4 and 0
    color = np.float32([[[0, 0.5, 0, 0.5]], [[0, 0, 0, 0]]])
    depth = np.float32([[4.0], [0.0]])
    color_texture = gl_ctx.texture((1, 2), 4, color.tobytes(), dtype="f4")
    depth_texture = gl_ctx.texture((1, 2), 1, depth.tobytes(), dtype="f4")
    try:
        rgb = draw_and_read(gl_ctx, view, framebuffer, color_texture, background=(1, 1, 1))
        np.testing.assert_allclose(rgb[0, 0, :3], [128, 255, 128], atol=1)  # over white
        np.testing.assert_allclose(rgb[-1, 0, :3], [255, 255, 255], atol=1)
        grey = draw_and_read(gl_ctx, view, framebuffer, color_texture, depth_texture,
                             mode="depth", near=2.0, far=6.0)
        np.testing.assert_allclose(grey[0, 0, :3], [128, 128, 128], atol=1)  # (4 − 2)/(6 − 2)
        np.testing.assert_array_equal(grey[-1, 0, :3], [0, 0, 0])
        alpha = draw_and_read(gl_ctx, view, framebuffer, color_texture, mode="opacity")
        np.testing.assert_allclose(alpha[0, 0, :3], [128, 128, 128], atol=1)
        np.testing.assert_array_equal(alpha[-1, 0, :3], [0, 0, 0])
        with pytest.raises(ValueError, match="depth_texture"):
            view.draw(color_texture, mode="depth")
        with pytest.raises(ValueError, match="mode"):
            view.draw(color_texture, mode="normals")
    finally:
        color_texture.release()
        depth_texture.release()


def pack(rgb, sigma, keep):
    """The packed form of dense [n_rays, N] inputs keeping the samples where keep is true, with
    σ = 0 (and colour 0) put in the dense ones where it is not: (dense inputs, packed inputs)."""
    ray, sample = np.nonzero(keep)
    ray_start = np.zeros(sigma.shape[0] + 1, np.int64)
    np.cumsum(keep.sum(axis=1), out=ray_start[1:])
    dense_rgb, dense_sigma = rgb * keep[..., None], np.where(keep, sigma, 0.0).astype(np.float32)
    return (dense_rgb, dense_sigma), (rgb[ray, sample], sigma[ray, sample], sample, ray_start)


def test_packed_samples_composite_exactly_as_the_dense_ones(compositor, monkeypatch):
    # bit for bit: a left-out sample has σ = 0, so α = 0 and it adds exactly nothing
    rgb, sigma, depths = random_inputs(700, 24, seed=21, per_ray_depths=False)
    keep = np.random.default_rng(22).random(sigma.shape) < 0.4
    keep[:50] = False  # rays with nothing evaluated
    keep[50:60] = True  # and with everything
    keep[60:70, -1] = True  # the last sample (δ = LAST_DELTA) of some
    (dense_rgb, dense_sigma), packed = pack(rgb, sigma, keep)
    want = compositor.composite(dense_rgb, dense_sigma, depths)
    got = compositor.composite_packed(*packed, depths)
    for g, w in zip(got, want):
        np.testing.assert_array_equal(g, w)
    assert_matches_reference(got, dense_rgb, dense_sigma, depths)
    # split over batches (a small storage-block limit) and into textures: the same pixels
    monkeypatch.setattr(compositor, "max_block_bytes", 1000 * 3 * 4)  # 1000 samples a batch
    for g, w in zip(compositor.composite_packed(*packed, depths), want):
        np.testing.assert_array_equal(g, w)
    color_texture, depth_texture = make_textures(compositor.ctx, 35, 20)
    compositor.composite_packed(*packed, depths, textures=(color_texture, depth_texture))
    color = np.frombuffer(color_texture.read(), np.float32).reshape(-1, 4)
    np.testing.assert_array_equal(color[:, :3], want[0])
    np.testing.assert_array_equal(color[:, 3], want[2])
    np.testing.assert_array_equal(np.frombuffer(depth_texture.read(), np.float32), want[1])


def test_packed_samples_are_checked(compositor):
    rgb, sigma, depths = random_inputs(10, 8, seed=23, per_ray_depths=False)
    _, (p_rgb, p_sigma, sample, ray_start) = pack(rgb, sigma, np.ones(sigma.shape, bool))
    with pytest.raises(ValueError, match="ray_start"):
        compositor.composite_packed(p_rgb, p_sigma, sample, ray_start[:-1], depths)
    with pytest.raises(ValueError, match="below N"):
        compositor.composite_packed(p_rgb, p_sigma, sample + 1, ray_start, depths)
    with pytest.raises(ValueError, match="disagree"):
        compositor.composite_packed(p_rgb[:-1], p_sigma, sample, ray_start, depths)
    image, depth, opacity = compositor.composite_packed(
        np.zeros((0, 3)), np.zeros(0), np.zeros(0), np.zeros(1), depths)
    assert image.shape == (0, 3) and depth.shape == opacity.shape == (0,)

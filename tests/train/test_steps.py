import dataclasses

import numpy as np
import pytest
import torch

from train import fit_scene, steps
from train.data import load_scene
from train.fast import FastConfig
from train.fit_scene import train_scene
from train.models import NerfConfig
from train.optim import make_optimizer
from train.presets import ScenePreset, get_preset
from train.steps import (choose_step, fast_field_step, make_state, ray_batch_step,
                         whole_image_step, _draw, _fast_ray_pool)

NERF = ScenePreset(name="t", model=NerfConfig(width=32, color_width=16), iterations=6, lr=5e-3,
                   n_samples=12, perturb=True, eval_every=3, seed=3)
FAST = dataclasses.replace(get_preset("fast").replace(
    model=FastConfig(resolutions=(8, 12), hidden=16, occupancy_resolution=16), iterations=6,
    n_samples=16, rays_per_batch=256, eval_every=3, precision="fp32", occupancy_warmup=2,
    occupancy_every=2, background_opacity=0.1, tv_weight=0.01, tv_cells=64, pixel_jitter=True,
    seed=3, lr=1e-2, lr_decay=0.1, lr_warmup=0, render_oversampling=1), network_lr=None)
# the schedule the values below were made with: one rate for the grids and the MLPs, the
# held-out PSNR rendered at the training samples
STRATEGIES = {"whole": NERF, "rays": NERF.replace(rays_per_batch=128), "fast": FAST}

# Computed once with the training loop as it was before the step functions (one 165-line
# train_scene interleaving the three strategies), same presets, procedural scene at 16 px:
# per-iteration MSE, final held-out PSNR, and Σ p and Σ p² over the final parameters.
BEFORE = {
    "whole": ([0.09554329514503479, 0.15089137852191925, 0.13773147761821747,
               0.1470664143562317, 0.0956757590174675, 0.07284171134233475],
              11.805134811390278, 31.25331181450747, 354.6821838294046),
    "rays": ([0.10005968064069748, 0.12751396000385284, 0.11990014463663101,
              0.11408812552690506, 0.09444145113229752, 0.06671581417322159],
             11.81064590159517, 37.127874921803595, 355.0658010576239),
    "fast": ([0.06482226401567459, 0.06300787627696991, 0.05543041229248047,
              0.04963173344731331, 0.057992737740278244, 0.05898788943886757],
             12.462093206841974, 29.602455934113294, 27.995335577468467),
}


@pytest.fixture(scope="module")
def scene16():
    return load_scene("procedural", size=16)


def _with_replacement(state, high):
    """The ray batches as the loop before the split drew them (until session 31: torch.randint
    from each stream, with replacement)."""
    streams = state.ray_streams or [state.generator]
    share = state.preset.rays_per_batch // (state.world.size * len(streams))
    return torch.cat([torch.randint(0, high, (share,), generator=g) for g in streams])


@pytest.mark.parametrize("name", list(STRATEGIES))
def test_fixed_seed_run_matches_the_loop_before_the_split(scene16, name, monkeypatch):
    """The same seed gives the same losses and parameters as the old interleaved loop
    (tolerances below): the split into step functions kept every random draw in its place.
    The ray batches are drawn as that loop drew them (`_with_replacement`); how they are drawn
    now is `test_rays_are_drawn_without_replacement_a_permutation_an_epoch`."""
    losses = []
    chosen = fit_scene.choose_step
    monkeypatch.setattr(steps, "_draw", _with_replacement)

    def recording(preset):
        step = chosen(preset)
        return lambda state, iteration: losses.append(step(state, iteration)) or losses[-1]

    monkeypatch.setattr(fit_scene, "choose_step", recording)
    result = train_scene(scene16, STRATEGIES[name], progress=False)
    params = torch.cat([p.detach().reshape(-1).double() for p in result.model.parameters()])
    expected_losses, expected_psnr, expected_sum, expected_sumsq = BEFORE[name]
    # tolerances for another CPU: its matmul kernels (AVX2 vs AVX-512) sum in another order,
    # which moves the losses by ~1e-6 (2e-5 relative) after 6 steps, and Σ p by up to ~1e-2:
    # Adam turns a parameter's near-zero gradient into a ±lr step whatever its size, so the
    # order's noise flips a few of them. Another random draw moves the losses by ~1e-2.
    np.testing.assert_allclose(losses, expected_losses, atol=0, rtol=1e-4)
    np.testing.assert_allclose(result.test_psnr, expected_psnr, atol=0, rtol=1e-5)
    np.testing.assert_allclose(float(params.sum()), expected_sum, atol=0.05, rtol=0)
    np.testing.assert_allclose(float(params.square().sum()), expected_sumsq, atol=0, rtol=1e-5)


@pytest.mark.parametrize("pool, batch", [(12, 4), (10, 4), (7, 16)])
def test_rays_are_drawn_without_replacement_a_permutation_an_epoch(pool, batch):
    """Each stream walks its own permutation of the pool, continued into a fresh one at its
    end: every `pool` consecutive draws of a stream hold every ray once, whatever the batch
    size (one smaller or larger than the pool, a pool it does not divide)."""
    streams = [torch.Generator().manual_seed(seed) for seed in (5, 6)]
    state = steps.TrainState(
        model=None, optimizer=None, preset=FAST.replace(rays_per_batch=2 * batch),
        generator=streams[0], device=torch.device("cpu"), near=0.0, far=1.0, H=1, W=1,
        intrinsics=None, poses=None, images=None, background=None, ray_streams=streams)
    draws = torch.stack([_draw(state, pool) for _ in range(3 * pool)])  # [draws, 2 · batch]
    assert draws.dtype == torch.int64
    for stream in range(2):
        walk = draws[:, stream * batch:(stream + 1) * batch].reshape(-1)
        for epoch in walk[: len(walk) // pool * pool].reshape(-1, pool):
            assert sorted(epoch.tolist()) == list(range(pool))
    first, second = draws[:, :batch].reshape(-1), draws[:, batch:].reshape(-1)
    assert not torch.equal(first, second)  # the streams' own orders


def test_choose_step_follows_the_preset():
    assert choose_step(NERF) is whole_image_step
    assert choose_step(NERF.replace(rays_per_batch=64)) is ray_batch_step
    assert choose_step(FAST) is fast_field_step


def _state(scene, preset):
    _, model = fit_scene.make_model(preset, scene)
    generator = torch.Generator().manual_seed(0)
    return make_state(scene, np.arange(scene.n_views), model,
                      make_optimizer(model, preset), preset, generator,
                      torch.device("cpu"), scene.near, scene.far)


@pytest.mark.parametrize("name", list(STRATEGIES))
def test_each_step_takes_one_optimiser_step_and_returns_the_mse(scene16, name):
    torch.manual_seed(0)
    preset = STRATEGIES[name]
    state = _state(scene16, preset)
    before = [p.detach().clone() for p in state.model.parameters()]
    loss = choose_step(preset)(state, 1)
    assert isinstance(loss, float) and 0.0 < loss < 1.0  # colours in [0, 1]
    assert any(not torch.equal(a, b) for a, b in zip(before, state.model.parameters()))
    assert state.optimizer.state  # Adam has moments now


def test_whole_images_need_no_flattened_rays(scene16):
    state = _state(scene16, NERF)
    assert state.origins is None and state.ray_pool is None
    assert state.images.shape == (scene16.n_views, 16, 16, 3)


def test_fast_ray_pool_is_the_foreground_plus_a_share_of_everything():
    """Rays through dilated foreground pixels, plus max(1, n/20) drawn from all n rays;
    background_ray marks the exact background pixels, only when its penalty is on."""
    images = np.zeros((2, 10, 10, 3), np.float32)
    images[0, 4:6, 4:6] = 0.8  # a 2×2 object in view 0; dilated by 2 px: 6×6 = 36 rays
    generator = torch.Generator().manual_seed(0)
    pool, background = _fast_ray_pool(images, (0.0, 0.0, 0.0), FAST, generator,
                                      torch.device("cpu"))
    assert pool.shape == (36 + 200 // 20,)
    rows, columns = np.unravel_index(pool[:36].numpy(), (2, 10, 10))[1:]
    assert rows.min() == 2 and rows.max() == 7 and columns.min() == 2 and columns.max() == 7
    assert background.sum() == 200 - 4
    _, background = _fast_ray_pool(images, (0.0, 0.0, 0.0), FAST.replace(background_opacity=0),
                                   generator, torch.device("cpu"))
    assert background is None
    noisy = np.random.default_rng(0).uniform(0.2, 1.0, images.shape).astype(np.float32)
    pool, background = _fast_ray_pool(noisy, (0.0, 0.0, 0.0), FAST, generator,
                                      torch.device("cpu"))
    assert torch.equal(pool, torch.arange(200)) and background is None  # no mask: every ray


def test_fast_step_refreshes_the_occupancy_grid_on_schedule(scene16):
    torch.manual_seed(0)
    preset = FAST.replace(occupancy_warmup=4, occupancy_every=2)
    state = _state(scene16, preset)
    density = state.model.occupancy_density
    for iteration in (1, 2, 3):  # before the warm-up: the EMA is untouched
        fast_field_step(state, iteration)
    assert torch.count_nonzero(density) == 0
    fast_field_step(state, 5)  # after it, but off the schedule
    assert torch.count_nonzero(density) == 0
    fast_field_step(state, 6)
    assert torch.count_nonzero(density) > 0


def test_renders_and_targets_meet_over_the_background():
    """Hand-worked: a ray of raw colour 0.2 and opacity 0.25 is 0.2 + 0.75·b over colour b."""
    from train.steps import over_background

    white = load_scene("procedural", size=16, background="white")
    state = _state(white, NERF)
    rgb, opacity = torch.full((2, 3), 0.2), torch.tensor([0.25, 1.0])
    target = torch.rand(2, 3)
    prediction, same = over_background(state, rgb, opacity, target, torch.tensor([0, 1]))
    torch.testing.assert_close(prediction, torch.tensor([[0.95] * 3, [0.2] * 3]),
                               atol=1e-7, rtol=0)
    assert same is target  # the images are over white already
    black = _state(load_scene("procedural", size=16), NERF)
    prediction, _ = over_background(black, rgb, opacity, target, torch.tensor([0, 1]))
    assert prediction is rgb  # over black: the raw composite itself


def test_random_background_composites_render_and_target_over_one_fresh_colour():
    from train.steps import over_background

    scene = load_scene("procedural", size=16, background="white")
    state = _state(scene, NERF.replace(random_background=True))
    alpha = torch.as_tensor(scene.alpha).reshape(-1)
    empty, solid = int(torch.nonzero(alpha == 0)[0]), int(torch.nonzero(alpha == 1)[0])
    index = torch.tensor([empty, solid, empty])
    target = state.images.reshape(-1, 3)[index]
    rgb, opacity = torch.full((3, 3), 0.1), torch.tensor([0.0, 1.0, 0.5])
    state.generator.manual_seed(7)
    prediction, composited = over_background(state, rgb, opacity, target, index)
    colour = torch.rand(3, 3, generator=torch.Generator().manual_seed(7))
    # an empty pixel shows the colour itself, a solid one its own colour; the render adds
    # (1 − opacity)·colour to its raw composite
    torch.testing.assert_close(composited[0], colour[0], atol=1e-6, rtol=0)
    torch.testing.assert_close(composited[2], colour[2], atol=1e-6, rtol=0)
    torch.testing.assert_close(composited[1], target[1], atol=1e-6, rtol=0)
    torch.testing.assert_close(prediction, rgb + (1 - opacity)[:, None] * colour,
                               atol=1e-6, rtol=0)
    assert not torch.allclose(colour[0], colour[2])  # a fresh colour per ray


def test_random_background_needs_alpha(scene16):
    from export.format.errors import UserError

    opaque = load_scene("procedural", size=16)
    opaque.alpha = None
    with pytest.raises(UserError, match="--background random needs images with an alpha"):
        train_scene(opaque, NERF.replace(random_background=True), progress=False)
    # with alpha it trains (2 steps), over white
    white = load_scene("procedural", size=16, background="white")
    result = train_scene(white, NERF.replace(random_background=True, iterations=2,
                                             eval_every=2), progress=False)
    assert np.isfinite(result.test_psnr)

"""One optimisation step per training strategy, all called as `step(state, iteration) -> loss`.

    whole_image_step  the handout: every ray of one random training image (the MLP)
    ray_batch_step    `rays_per_batch` random rays drawn across all training images (the MLP)
    fast_field_step   the same for the fast field: rays drawn mostly from the visual hull's
                      pixels, only samples in occupied cells reach the network, optional
                      opacity and total-variation penalties, and the occupancy grid refreshed

`choose_step(preset)` picks one; `make_state` builds what they share. Each draws its randomness
from `state.generator` (the handout's jittered samples from the global torch RNG, as they always
have), takes one Adam step on MSE(rendered, target) (+ penalties) and returns that MSE;
renders and targets meet over one background (`over_background`).

Over several ranks (`train.distributed`, `state.world`): each rank draws
rays_per_batch // ranks rays from its own generator, the gradients are averaged across the
ranks before the step, and rank 0 re-estimates the occupancy grid for all of them.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import torch
import torch.nn.functional as F

from export.format.scene_model import SceneModel
from train import distributed
from train.distributed import SINGLE, World
from train.encoding import positional_encoding
from train.fast import render_rays
from train.grid_gradient import GridGradients
from train.hull import foreground_mask
from train.perf import autocast
from train.presets import ScenePreset
from train.rays import get_rays, jitter_in_pixel
from train.rendering import one_forward_pass, volumetric_rendering
from train.scene import Scene
from train.scene_model import occupancy_threshold, sample_along_rays, warp_rays


@dataclass
class TrainState:
    """What a step reads (the training views, as tensors on `device`) and updates (the model
    and its optimiser). Flattened rays index as view · H · W + row · W + column."""

    model: torch.nn.Module
    optimizer: torch.optim.Optimizer
    preset: ScenePreset
    generator: torch.Generator
    device: torch.device
    near: float
    far: float
    H: int
    W: int
    intrinsics: torch.Tensor
    """[n_train, 3, 3] K of each training view."""
    poses: torch.Tensor
    """[n_train, 4, 4] camera-to-world."""
    images: torch.Tensor
    """[n_train, H, W, 3] targets, over `background`."""
    background: torch.Tensor
    """[3] the colour the targets show where nothing is; renders are composited over it."""
    alphas: torch.Tensor | None = None
    """[n_train · H · W] the targets' opacity (RGBA sources; with `random_background`)."""
    random_background: bool = False
    """Composite render and target over a fresh random colour per ray instead
    (`ScenePreset.random_background`)."""
    origins: torch.Tensor | None = None
    """[n_train · H · W, 3] every training ray's origin (ray batches only)."""
    directions: torch.Tensor | None = None
    """[n_train · H · W, 3] and its direction (not normalised)."""
    colours: torch.Tensor | None = None
    """[n_train · H · W, 3] and its target colour."""
    ray_pool: torch.Tensor | None = None
    """[n_pool] int64 indices of the rays the fast field draws from (CPU)."""
    background_ray: torch.Tensor | None = None
    """[n_train · H · W] bool: the ray's pixel is exactly the background (fast field, with
    `background_opacity` > 0 only)."""
    world: World = SINGLE
    """The ranks this step runs on (one process: SINGLE)."""
    ray_streams: list[torch.Generator] | None = None
    """The generators a ray batch is drawn from, one share each (None: [generator]); a
    single process given several draws what that many ranks would draw together."""
    scene_model: SceneModel | None = None
    """How the rays are warped before sampling (`train.scene_model`); `origins` and
    `directions` are the world rays, warped batch by batch (None: not at all)."""
    ray_orders: dict[int, tuple[torch.Tensor, int]] = field(default_factory=dict)
    """Each ray stream's permutation of the rays it draws from and how far it has drawn
    (`_draw`)."""


def make_state(scene: Scene, train_idx: np.ndarray, model: torch.nn.Module,
               optimizer: torch.optim.Optimizer, preset: ScenePreset,
               generator: torch.Generator, device: torch.device, near: float,
               far: float) -> TrainState:
    """The training views `train_idx` of `scene` on `device`, plus every ray of them when
    the preset trains on ray batches, plus the fast field's ray pool (and its grids'
    gradients kept from step to step: `train.grid_gradient.GridGradients`)."""
    images = torch.as_tensor(scene.images[train_idx], device=device)
    K = torch.as_tensor(np.asarray(scene.camera(train_idx)), dtype=torch.float32, device=device)
    poses = torch.as_tensor(scene.poses[train_idx], dtype=torch.float32, device=device)
    alpha = scene.alpha[train_idx] if scene.alpha is not None else None
    state = TrainState(model=model, optimizer=optimizer, preset=preset, generator=generator,
                       device=device, near=near, far=far, H=scene.H, W=scene.W, intrinsics=K,
                       poses=poses, images=images,
                       background=torch.tensor(scene.background, dtype=torch.float32,
                                               device=device),
                       random_background=preset.random_background,
                       scene_model=scene.scene_model)
    if preset.random_background:
        state.alphas = torch.as_tensor(alpha, device=device).reshape(-1)
    if preset.rays_per_batch is not None or preset.kind == "fast":
        rays = [get_rays(scene.H, scene.W, k, pose) for k, pose in zip(K, poses)]
        state.origins = torch.stack([o for o, _ in rays]).reshape(-1, 3)
        state.directions = torch.stack([d for _, d in rays]).reshape(-1, 3)
        state.colours = images.reshape(-1, 3)
    if preset.kind == "fast":
        model.grid_gradients = GridGradients(model.grids)
        state.ray_pool, state.background_ray = _fast_ray_pool(
            scene.images[train_idx], scene.background, preset, generator, device, alpha)
    return state


def _fast_ray_pool(images, background, preset: ScenePreset, generator: torch.Generator,
                   device: torch.device, alpha=None) -> tuple[torch.Tensor, torch.Tensor | None]:
    """(ray_pool, background_ray) for the training images [n_train, H, W, 3] (and their
    opacity [n_train, H, W] when the source has one: `hull.foreground_mask`).

    Rays through (dilated) background pixels miss the visual hull: every sample is skipped,
    they render exactly the background and carry no gradient. The pool is the rest, plus a 5%
    share of all rays so nothing is excluded outright; every ray when there is no uniform
    background (no mask).
    """
    mask = foreground_mask(images, background, alpha=alpha)
    everything = torch.arange(int(np.prod(images.shape[:3])))
    if mask is None:
        return everything, None
    background_ray = None  # pixels that are exactly the background (undilated mask)
    if preset.background_opacity > 0:
        background_ray = ~foreground_mask(images, background, dilate_pixels=0,
                                          alpha=alpha).reshape(-1).to(device)
    useful = torch.nonzero(mask.reshape(-1)).squeeze(1)
    extra = everything[torch.randperm(everything.shape[0], generator=generator)
                       [: max(1, everything.shape[0] // 20)]]
    return torch.cat((useful, extra)), background_ray


def _draw(state: TrainState, high: int) -> torch.Tensor:
    """This rank's share of the ray batch: indices in [0, high), rays_per_batch // ranks
    from each of its ray streams, without replacement: each stream walks a random permutation
    of [0, high) and draws a fresh one when it is used up, so an epoch shows every ray once.

    Drawn with replacement instead (`torch.randint`), 900 s of fern (~1.6 epochs) never show
    a fifth of the pixels (e^−1.6) and show others three times or more, while the finest grid
    has a cell per pixel: at the same 1500 steps +0.07 dB and +0.004 SSIM on fern's test views,
    in 900 s 25.62 dB / 0.808 against 25.33 / 0.795 (BENCHMARKS.md, "Session 31"). A resumed
    run starts a new permutation."""
    streams = state.ray_streams or [state.generator]
    share = state.preset.rays_per_batch // (state.world.size * len(streams))
    if share < 1:
        raise ValueError(f"--rays-per-batch {state.preset.rays_per_batch}: fewer rays than "
                         f"ranks ({state.world.size * len(streams)})")
    return torch.cat([_walk(state.ray_orders, stream, generator, high, share)
                      for stream, generator in enumerate(streams)])


def _walk(orders: dict, stream: int, generator: torch.Generator, high: int,
          count: int) -> torch.Tensor:
    """The next `count` indices of `stream`'s permutation of [0, high) (`orders`: stream ->
    (permutation, drawn so far)), continued into a fresh permutation at its end."""
    parts = []
    while count > 0:
        order, drawn = orders.get(stream, (None, 0))
        if order is None or order.shape[0] != high or drawn == high:
            order, drawn = torch.randperm(high, generator=generator, dtype=torch.int32), 0
        part = order[drawn:drawn + count]
        orders[stream] = (order, drawn + part.shape[0])
        parts.append(part.long())
        count -= part.shape[0]
    return torch.cat(parts)


def whole_image_step(state: TrainState, iteration: int) -> float:
    """The handout's step: render every ray of one random training image (one per rank)."""
    preset = state.preset
    pick = int(torch.randint(0, state.images.shape[0], (1,), generator=state.generator))
    with autocast(preset.precision, state.device):
        result = one_forward_pass(state.H, state.W, state.intrinsics[pick], state.poses[pick],
                                  state.near, state.far, preset.n_samples, state.model,
                                  chunksize=preset.chunk, perturb=preset.perturb,
                                  scene_model=state.scene_model)
    pixels = state.H * state.W
    index = torch.arange(pick * pixels, (pick + 1) * pixels, device=state.device)
    prediction, target = over_background(state, result.rgb.float().reshape(-1, 3),
                                         result.opacity.float().reshape(-1),
                                         state.images[pick].reshape(-1, 3), index)
    return _descend(state, prediction, target)


def ray_batch_step(state: TrainState, iteration: int) -> float:
    """`rays_per_batch` random rays drawn across all training images, through the MLP."""
    preset, cfg = state.preset, state.model.config
    index = _draw(state, state.colours.shape[0]).to(state.device)
    origins, directions, seen = warp_rays(state.scene_model, state.origins[index],
                                          state.directions[index])
    points, depths, _ = sample_along_rays(state.scene_model, origins, directions, state.near,
                                          state.far, preset.n_samples, perturb=preset.perturb)
    unit = seen / torch.linalg.vector_norm(seen, dim=-1, keepdim=True)
    unit = unit.unsqueeze(-2).expand_as(points)
    with autocast(preset.precision, state.device):
        rgb, sigma = state.model(positional_encoding(points.reshape(-1, 3), cfg.pos_frequencies),
                                 positional_encoding(unit.reshape(-1, 3), cfg.dir_frequencies))
    rgb = rgb.float().reshape(*points.shape)
    sigma = sigma.float().reshape(*depths.shape)
    result = volumetric_rendering(rgb, sigma, depths)
    return _descend(state, *over_background(state, result.rgb, result.opacity,
                                            state.colours[index], index))


def fast_field_step(state: TrainState, iteration: int) -> float:
    """A ray batch from the pool through the fast field (occupied samples only), then the
    occupancy grid refreshed every `occupancy_every` iterations after `occupancy_warmup`."""
    preset, field = state.preset, state.model
    index = state.ray_pool[_draw(state, state.ray_pool.shape[0])].to(state.device)
    directions = state.directions[index]
    if preset.pixel_jitter:
        view = index // (state.H * state.W)
        directions = jitter_in_pixel(directions, state.poses[view], state.intrinsics[view],
                                     state.generator)
    origins, directions, seen = warp_rays(state.scene_model, state.origins[index], directions)
    losses = {} if preset.distortion_weight > 0 else None
    result = render_rays(field, origins, directions, state.near, state.far,
                         preset.n_samples, perturb=preset.perturb, generator=state.generator,
                         autocast=autocast(preset.precision, state.device),
                         intermediates=False, prune_below=preset.prune_below,
                         view_directions=seen, losses=losses, scene_model=state.scene_model)
    penalty = None if losses is None else preset.distortion_weight * losses["distortion"]
    if state.background_ray is not None:
        # a background pixel's ray should cross nothing; against a black background a black,
        # half-opaque fog fits its colour just as well but hides the object from other
        # views: penalise its opacity (L1)
        opacity = preset.background_opacity * (result.opacity * state.background_ray[index]).mean()
        penalty = opacity if penalty is None else penalty + opacity
    if preset.tv_weight > 0:
        tv = preset.tv_weight * field.total_variation(preset.tv_cells, state.generator)
        penalty = tv if penalty is None else penalty + tv
    prediction, target = over_background(state, result.rgb, result.opacity,
                                         state.colours[index], index)
    loss = _descend(state, prediction, target, penalty)
    if iteration >= preset.occupancy_warmup and iteration % preset.occupancy_every == 0:
        threshold = occupancy_threshold(state.scene_model, field, preset.occupancy_alpha,
                                        state.near, state.far, preset.n_samples)
        distributed.update_occupancy(state.world, field, lambda: field.update_occupancy(
            threshold, generator=state.generator))
    return loss


def over_background(state: TrainState, rgb: torch.Tensor, opacity: torch.Tensor,
                    target: torch.Tensor, index: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(prediction, target) [n, 3] over one background: the render's raw composite rgb [n, 3]
    plus (1 − opacity [n])·colour, beside the target colours [n, 3] of the rays `index` [n].

    colour is the scene's background (what the targets already show), or, with
    `random_background`, a fresh uniform colour per ray, over which the target is composited
    anew from its opacity: target + (1 − alpha)·(colour − background). A model that fits
    every colour at once cannot paint the background into the object. Over black this is the
    raw composite itself (nothing is added).
    """
    if state.random_background:
        colour = torch.rand(rgb.shape[0], 3, generator=state.generator).to(rgb)
        transparency = (1.0 - state.alphas[index])[:, None]
        target = target + transparency * (colour - state.background)
    elif not bool(state.background.any()):
        return rgb, target
    else:
        colour = state.background
    return rgb + (1.0 - opacity)[:, None] * colour, target


def _descend(state: TrainState, prediction: torch.Tensor, target: torch.Tensor,
             penalty: torch.Tensor | None = None) -> float:
    """One Adam step on MSE(prediction, target) (+ penalty), on the gradients averaged over
    the ranks; returns this rank's MSE."""
    loss = F.mse_loss(prediction, target)
    state.optimizer.zero_grad(set_to_none=True)
    (loss if penalty is None else loss + penalty).backward()
    distributed.average_gradients(state.world, state.model.parameters())
    state.optimizer.step()
    return loss.item()


Step = Callable[[TrainState, int], float]


def choose_step(preset: ScenePreset) -> Step:
    """The step function of the preset's strategy (no ray batch: whole images)."""
    if preset.rays_per_batch is None:
        return whole_image_step
    return fast_field_step if preset.kind == "fast" else ray_batch_step

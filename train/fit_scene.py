"""Fitting a 3D scene (handout §2.6): the training loop, held-out evaluation and outputs."""

from __future__ import annotations

import contextlib
import dataclasses
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from export.files import UserError
from train.checkpoint import build_model, load_checkpoint, save_checkpoint
from train.data import Scene, split_views
from train.encoding import positional_encoding
from train.metrics import psnr
from train.fast import (FastConfig, FastField, carve_occupancy, fit_box_to_hull,
                        foreground_mask, render_rays)
from train.models import NerfMLP
from train.perf import tune_allocator
from train.presets import ScenePreset
from train.rays import get_rays, jitter_in_pixel
from train.rendering import RenderResult, one_forward_pass, volumetric_rendering
from train.sampling import stratified_sampling


@dataclass
class SceneFitResult:
    model: torch.nn.Module
    test_psnr: float  # mean PSNR over held-out views
    per_view: list[float]
    curve: list[tuple[int, float]] = field(default_factory=list)  # (iteration, mean test PSNR)
    time_curve: list[tuple[float, float]] = field(default_factory=list)  # (seconds, PSNR)
    seconds: float = 0.0  # wall time of training, evaluation included
    iteration: int = 0
    test_renders: list[RenderResult] = field(default_factory=list)


def autocast(precision: str, device: torch.device):
    if precision == "bf16":
        return torch.autocast(device_type=device.type, dtype=torch.bfloat16)
    return contextlib.nullcontext()


def render_config_for(scene: Scene, preset: ScenePreset, train_idx, test_idx) -> dict:
    """What a checkpoint (and later the ONNX metadata) needs to render this scene again."""
    center, radius = scene.scene_bounds()
    return {
        "preset": preset.name,
        "near": float(preset.near if preset.near is not None else scene.near),
        "far": float(preset.far if preset.far is not None else scene.far),
        "n_samples": int(preset.n_samples),
        "height": scene.H,
        "width": scene.W,
        "intrinsics": np.asarray(scene.intrinsics, dtype=np.float64).tolist(),
        "poses": np.asarray(scene.poses[train_idx], dtype=np.float64).tolist(),
        "test_poses": np.asarray(scene.poses[test_idx], dtype=np.float64).tolist(),
        "holdout": [int(i) for i in test_idx],
        "background": [float(c) for c in scene.background],
        "scene_center": [float(c) for c in center],
        "scene_radius": float(radius),
        "scene": scene.name,
        "train_config": {k: v for k, v in asdict(preset).items() if k != "model"},
    }


@torch.no_grad()
def render_view(model, pose, intrinsics, H, W, near, far, n_samples, chunk=2**15,
                device="cpu") -> RenderResult:
    """Render one view in fp32 without grad: the torch reference for every other renderer.

    The handout MLP goes through `one_forward_pass`; the fast field through `render_rays`
    (occupancy skipping, exact: skipped samples are the ones its occupancy grid rules out).
    """
    model.eval()
    K = torch.as_tensor(np.asarray(intrinsics), dtype=torch.float32, device=device)
    c2w = torch.as_tensor(np.asarray(pose), dtype=torch.float32, device=device)
    if isinstance(model, NerfMLP):
        return one_forward_pass(H, W, K, c2w, near, far, n_samples, model, chunksize=chunk)
    origins, directions = get_rays(H, W, K, c2w)
    origins, directions = origins.reshape(-1, 3), directions.reshape(-1, 3)
    rays_per_chunk = max(1, chunk // n_samples)
    parts = [render_rays(model, o, d, near, far, n_samples)
             for o, d in zip(origins.split(rays_per_chunk), directions.split(rays_per_chunk))]
    return RenderResult(**{
        name: torch.cat([getattr(p, name) for p in parts]).reshape(H, W, *getattr(parts[0], name).shape[1:])
        for name in RenderResult.__dataclass_fields__
    })


def evaluate(model, scene: Scene, test_idx, near, far, n_samples, chunk, device):
    """Mean and per-view PSNR of the held-out views, plus their renders."""
    renders, scores = [], []
    for i in test_idx:
        render = render_view(model, scene.poses[i], scene.intrinsics, scene.H, scene.W,
                             near, far, n_samples, chunk, device)
        target = torch.as_tensor(scene.images[i], device=device)
        scores.append(psnr(torch.mean((render.rgb - target) ** 2)))
        renders.append(render)
    return float(np.mean(scores)), scores, renders


def _ray_batch_step(model, preset, images, origins, directions, near, far, generator, device):
    """One optimisation step on `rays_per_batch` random rays drawn across all training images.

    images, origins, directions: [n_rays_total, 3] flattened over the training set.
    """
    index = torch.randint(0, images.shape[0], (preset.rays_per_batch,), generator=generator)
    index = index.to(device)
    o, d, target = origins[index], directions[index], images[index]
    points, depths = stratified_sampling(o, d, near, far, preset.n_samples,
                                         perturb=preset.perturb)
    unit = d / torch.linalg.vector_norm(d, dim=-1, keepdim=True)
    unit = unit.unsqueeze(-2).expand_as(points)
    cfg = model.config
    with autocast(preset.precision, device):
        rgb, sigma = model(positional_encoding(points.reshape(-1, 3), cfg.pos_frequencies),
                           positional_encoding(unit.reshape(-1, 3), cfg.dir_frequencies))
    rgb = rgb.float().reshape(*points.shape)
    sigma = sigma.float().reshape(*depths.shape)
    return volumetric_rendering(rgb, sigma, depths).rgb, target


def train_scene(
    scene: Scene,
    preset: ScenePreset,
    out_dir: str | Path | None = None,
    holdout=None,
    device: str = "cpu",
    resume: str | Path | None = None,
    time_budget: float | None = None,
    progress: bool = True,
) -> SceneFitResult:
    """Train a NeRF on `scene` with `preset`; writes checkpoint.pt at every evaluation.

    time_budget: stop after this many seconds of wall time (evaluation included), then
    evaluate once more. resume: a checkpoint.pt of an earlier run to continue from.
    """
    preset.validate()
    tune_allocator()
    device = torch.device(device)
    torch.manual_seed(preset.seed)
    generator = torch.Generator().manual_seed(preset.seed)
    train_idx, test_idx = split_views(scene.n_views, holdout)
    near = float(preset.near if preset.near is not None else scene.near)
    far = float(preset.far if preset.far is not None else scene.far)
    if not 0 <= near < far:
        raise UserError(f"{scene.name}: need 0 <= near < far, got near={near}, far={far}")
    render_config = render_config_for(scene, preset, train_idx, test_idx)

    kind, model = make_model(preset, scene, train_idx)
    if kind == "fast":
        carved = carve_occupancy(model, scene.images[train_idx], scene.poses[train_idx],
                                 scene.intrinsics, scene.background)
        if carved is not None and progress:
            print(f"visual hull: {100 * carved:.1f}% of the occupancy grid is occupied")
    optimizer = make_optimizer(model, preset)
    start_iteration, curve, time_curve, elapsed_before = 0, [], [], 0.0
    if resume is not None:
        payload = load_checkpoint(resume)
        model = build_model(payload, resume).train()
        optimizer = make_optimizer(model, preset)
        if payload.get("optimizer"):
            optimizer.load_state_dict(payload["optimizer"])
        start_iteration = int(payload["iteration"])
        curve = [tuple(c) for c in payload["metrics"].get("curve", [])]
        time_curve = [tuple(c) for c in payload["metrics"].get("time_curve", [])]
        elapsed_before = float(payload["metrics"].get("seconds", 0.0))
    model.to(device).train()

    images = torch.as_tensor(scene.images[train_idx], device=device)  # [n_train, H, W, 3]
    K = torch.as_tensor(scene.intrinsics, dtype=torch.float32, device=device)
    poses = torch.as_tensor(scene.poses[train_idx], dtype=torch.float32, device=device)
    if preset.rays_per_batch is not None or kind == "fast":
        rays = [get_rays(scene.H, scene.W, K, pose) for pose in poses]
        all_origins = torch.stack([o for o, _ in rays]).reshape(-1, 3)
        all_dirs = torch.stack([d for _, d in rays]).reshape(-1, 3)
        all_rgb = images.reshape(-1, 3)
    if kind == "fast":
        # Rays through (dilated) background pixels miss the visual hull: every sample is
        # skipped, they render exactly the background and carry no gradient. Draw batches
        # from the rest, plus a 5% share of all rays so nothing is excluded outright.
        mask = foreground_mask(scene.images[train_idx], scene.background)
        everything = torch.arange(all_rgb.shape[0])
        background_ray = None  # pixels that are exactly the background (undilated mask)
        if mask is not None and preset.background_opacity > 0:
            background_ray = ~foreground_mask(scene.images[train_idx], scene.background,
                                              dilate_pixels=0).reshape(-1).to(device)
        if mask is None:
            ray_pool = everything
        else:
            useful = torch.nonzero(mask.reshape(-1)).squeeze(1)
            extra = everything[torch.randperm(everything.shape[0], generator=generator)
                               [: max(1, everything.shape[0] // 20)]]
            ray_pool = torch.cat((useful, extra))

    def save(iteration, metrics):
        if out_dir is not None:
            save_checkpoint(Path(out_dir) / "checkpoint.pt", kind=kind, model=model,
                            render_config=render_config, iteration=iteration, metrics=metrics,
                            optimizer=optimizer)

    def metrics_now(iteration, mean, per_view, seconds):
        return {"test_psnr": mean, "per_view": per_view, "iterations": iteration,
                "seconds": seconds, "curve": [list(c) for c in curve],
                "time_curve": [list(c) for c in time_curve]}

    start = time.perf_counter()
    if resume is None:  # the curve starts at the untrained model, so progress is visible
        mean0, _, _ = evaluate(model, scene, test_idx, near, far, preset.n_samples,
                               preset.chunk, device)
        model.train()
        curve.append((0, mean0))
        time_curve.append((time.perf_counter() - start, mean0))
    bar = tqdm(range(start_iteration + 1, preset.iterations + 1), desc=f"nerf {preset.name}",
               unit="it", disable=not progress, dynamic_ncols=True,
               initial=start_iteration, total=preset.iterations)
    mean, per_view, renders, iteration = float("nan"), [], [], start_iteration
    for iteration in bar:
        extra_loss = None
        if preset.rays_per_batch is None:  # the handout: one whole random image
            pick = int(torch.randint(0, len(train_idx), (1,), generator=generator))
            with autocast(preset.precision, device):
                result = one_forward_pass(scene.H, scene.W, K, poses[pick], near, far,
                                          preset.n_samples, model, chunksize=preset.chunk,
                                          perturb=preset.perturb)
            prediction, target = result.rgb.float(), images[pick]
        elif kind == "fast":
            index = ray_pool[torch.randint(0, ray_pool.shape[0], (preset.rays_per_batch,),
                                           generator=generator)].to(device)
            directions = all_dirs[index]
            if preset.pixel_jitter:
                directions = jitter_in_pixel(directions, poses[index // (scene.H * scene.W)],
                                             K, generator)
            result = render_rays(model, all_origins[index], directions, near, far,
                                 preset.n_samples, perturb=preset.perturb, generator=generator,
                                 autocast=autocast(preset.precision, device),
                                 intermediates=False, prune_below=preset.prune_below)
            prediction, target = result.rgb, all_rgb[index]
            if background_ray is not None:
                # a background pixel's ray should cross nothing; against a black background a
                # black, half-opaque fog fits its colour just as well but hides the object
                # from other views: penalise its opacity (L1)
                extra_loss = preset.background_opacity * (
                    result.opacity * background_ray[index]).mean()
            if preset.tv_weight > 0:
                tv = preset.tv_weight * model.total_variation(preset.tv_cells, generator)
                extra_loss = tv if extra_loss is None else extra_loss + tv
        else:
            prediction, target = _ray_batch_step(model, preset, all_rgb, all_origins, all_dirs,
                                                 near, far, generator, device)
        loss = torch.nn.functional.mse_loss(prediction, target)
        optimizer.zero_grad(set_to_none=True)
        (loss if extra_loss is None else loss + extra_loss).backward()
        optimizer.step()

        elapsed = elapsed_before + time.perf_counter() - start
        if preset.lr_decay < 1.0:  # exponential decay over the run (iterations or budget)
            progress_fraction = iteration / preset.iterations
            if time_budget is not None:
                progress_fraction = max(progress_fraction, elapsed / time_budget)
            for group in optimizer.param_groups:
                group["lr"] = preset.lr * preset.lr_decay ** min(progress_fraction, 1.0)
        if kind == "fast" and iteration >= preset.occupancy_warmup and \
                iteration % preset.occupancy_every == 0:
            step = (far - near) / preset.n_samples
            model.update_occupancy(preset.occupancy_alpha / step, generator=generator)
        out_of_time = time_budget is not None and elapsed >= time_budget
        if iteration % preset.eval_every == 0 or iteration == preset.iterations or out_of_time:
            mean, per_view, renders = evaluate(model, scene, test_idx, near, far,
                                               preset.n_samples, preset.chunk, device)
            model.train()
            elapsed = elapsed_before + time.perf_counter() - start
            curve.append((iteration, mean))
            time_curve.append((elapsed, mean))
            save(iteration, metrics_now(iteration, mean, per_view, elapsed))
        bar.set_postfix(loss=f"{loss.item():.4f}", test=f"{mean:.2f} dB", refresh=False)
        if out_of_time:
            break
    bar.close()
    seconds = elapsed_before + time.perf_counter() - start
    if not renders:  # resumed at the end already: evaluate once for the report
        mean, per_view, renders = evaluate(model, scene, test_idx, near, far,
                                           preset.n_samples, preset.chunk, device)
    model.eval()
    return SceneFitResult(model=model.cpu(), test_psnr=mean, per_view=per_view, curve=curve,
                          time_curve=time_curve, seconds=seconds, iteration=iteration,
                          test_renders=[_cpu(r) for r in renders])


def make_model(preset: ScenePreset, scene: Scene, train_idx=None) -> tuple[str, torch.nn.Module]:
    """(kind, module) for the preset's model config. The fast field's box is the scene's
    bounds, shrunk to the visual hull of the training views (`train_idx`) when there is one."""
    if isinstance(preset.model, FastConfig):
        center, radius = scene.scene_bounds()
        config = dataclasses.replace(preset.model, center=tuple(float(c) for c in center),
                                     radius=float(radius))
        if train_idx is not None:
            config = fit_box_to_hull(config, scene.images[train_idx], scene.poses[train_idx],
                                     scene.intrinsics, scene.background) or config
        return "fast", FastField(config)
    return "nerf", NerfMLP(preset.model)


def make_optimizer(model: torch.nn.Module, preset: ScenePreset) -> torch.optim.Optimizer:
    if isinstance(model, FastField):  # grids like instant-ngp's: tiny eps, β2 0.99
        return torch.optim.Adam(model.parameters(), lr=preset.lr, betas=(0.9, 0.99), eps=1e-15,
                                fused=True)
    return torch.optim.Adam(model.parameters(), lr=preset.lr)


def _cpu(render: RenderResult) -> RenderResult:
    return RenderResult(**{k: v.detach().cpu() for k, v in render.__dict__.items()})


def write_scene_outputs(result: SceneFitResult, scene: Scene, holdout, out_dir,
                        plot_poses: bool = False) -> dict:
    """psnr.png, test_view.png, metrics.json (+ poses.png); checkpoint.pt is already written."""
    from train.io import write_json
    from train.plots import plot_psnr_curves, save_figure, side_by_side
    from train.rays import plot_all_poses

    out_dir = Path(out_dir)
    _, test_idx = split_views(scene.n_views, holdout)
    plot_psnr_curves({"held-out mean": result.curve}, out_dir / "psnr.png",
                     title=f"Held-out PSNR ({len(test_idx)} views)")
    first = result.test_renders[0]
    side_by_side([
        (f"render (view {int(test_idx[0])}): {result.per_view[0]:.2f} dB", first.rgb.numpy()),
        ("original", scene.images[test_idx[0]]),
        ("depth", _normalise(first.depth.numpy())),
        ("opacity", first.opacity.numpy()),
    ], out_dir / "test_view.png")
    if plot_poses:
        save_figure(plot_all_poses(scene.poses, scene.intrinsics, scene.H, scene.W),
                    out_dir / "poses.png")
    metrics = {"test_psnr": result.test_psnr, "per_view": result.per_view,
               "iterations": result.iteration, "seconds": result.seconds,
               "curve": [list(c) for c in result.curve],
               "time_curve": [list(c) for c in result.time_curve],
               "holdout": [int(i) for i in test_idx]}
    write_json(out_dir / "metrics.json", metrics)
    return metrics


def _normalise(depth: np.ndarray) -> np.ndarray:
    positive = depth[depth > 0]
    if positive.size == 0:
        return depth
    low, high = float(positive.min()), float(positive.max())
    return np.clip((depth - low) / max(high - low, 1e-8), 0, 1) * (depth > 0)

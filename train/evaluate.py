"""`nerf-train eval`: PSNR and SSIM of a model's renders of a split's views, as papers report them.

Every view of the split is rendered with its own camera (pose, K, size), composited over the
evaluation background, and compared with its image composited over the same colour:

    PSNR  10·log10(1 / MSE) over every pixel and channel of a view (`conventions.psnr`)
    SSIM  the standard one (Wang et al. 2004): 11×11 Gaussian window, σ = 1.5, K1 = 0.01,
          K2 = 0.03, population (not sample) covariances, data range 1, per RGB channel and
          averaged; scikit-image's `structural_similarity` with SSIM_SETTINGS
    mean  the mean over views of each view's number (not the PSNR of the pooled MSE)

The model is a renderer callable (`Renderer`): `checkpoint_renderer` here for a checkpoint (the
torch reference, `train.render.render_view`); the ONNX one is built by the `eval` entry point in
`train/cli.py` from the viewer's headless pipeline, so that what ships is what is scored.
Outputs (`write_outputs`): DIR/metrics.json, DIR/renders/<view>.png, and a table on stdout.
"""

from __future__ import annotations

import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
from skimage.metrics import structural_similarity
from export.format.progress import progress_bar

from export.format.conventions import psnr
from export.format.errors import UserError, atomic_folder
from export.format.scene_model import SceneModel
from train.checkpoint import build_model, load_checkpoint, scene_render_config
from train.images import save_image
from train.io import write_json
from train.render import render_view

SSIM_SETTINGS = {"gaussian_weights": True, "sigma": 1.5, "use_sample_covariance": False,
                 "data_range": 1.0, "channel_axis": -1}
"""scikit-image arguments that give the standard SSIM (K1 = 0.01, K2 = 0.03 are its defaults;
with gaussian_weights the window is 2·⌊3.5·σ + ½⌋ + 1 = 11 pixels wide)."""
SSIM_MIN_SIDE = 11
"""The window's width: smaller views have no SSIM."""

Renderer = Callable[[np.ndarray, np.ndarray, int, int], tuple[np.ndarray, np.ndarray]]
"""render(pose [4, 4] c2w OpenCV, K [3, 3] (pixel centres at integers), H, W) -> (rgb [H, W, 3]
the raw composite Σ wᵢcᵢ (no background), opacity [H, W]), float32."""


@dataclass
class EvalViews:
    """The views to score: each with its own camera, truth composited over `background`."""

    names: list[str]
    images: list[np.ndarray]
    """[H, W, 3] float32 in [0, 1] per view (sizes may differ between views)."""
    poses: np.ndarray
    """[N, 4, 4] camera-to-world, OpenCV axes."""
    intrinsics: np.ndarray
    """[N, 3, 3] K per view, pixel centres at integers."""
    background: tuple[float, float, float]


def ssim(rendered, target) -> float:
    """Standard SSIM (module docstring) of two [H, W, 3] images in [0, 1], H, W >= 11."""
    rendered = np.asarray(rendered, np.float64)
    target = np.asarray(target, np.float64)
    if rendered.shape != target.shape:
        raise ValueError(f"shapes differ: {list(rendered.shape)} vs {list(target.shape)}")
    if min(rendered.shape[:2]) < SSIM_MIN_SIDE:
        raise ValueError(f"SSIM needs images of at least {SSIM_MIN_SIDE}x{SSIM_MIN_SIDE} "
                         f"pixels, got {rendered.shape[1]}x{rendered.shape[0]}")
    return float(structural_similarity(rendered, target, **SSIM_SETTINGS))


def over_background(rgb, opacity, background) -> np.ndarray:
    """[H, W, 3] rgb + (1 − opacity)·background, clipped to [0, 1] (what a viewer shows)."""
    background = np.asarray(background, np.float32).reshape(3)
    return np.clip(np.asarray(rgb, np.float32)
                   + (1.0 - np.asarray(opacity, np.float32)[..., None]) * background, 0.0, 1.0)


def evaluate_views(render: Renderer, views: EvalViews, progress: bool = True) -> dict:
    """Render and score every view. Returns {"psnr", "ssim" (means over views), "per_view":
    [{"name", "psnr", "ssim", "width", "height"}], "renders": [[H, W, 3] float32 over the
    background], "seconds"} (seconds: rendering and scoring)."""
    small = [name for name, image in zip(views.names, views.images)
             if min(image.shape[:2]) < SSIM_MIN_SIDE]
    if small:
        raise UserError(f"view {small[0]}: SSIM needs views of at least {SSIM_MIN_SIDE}x"
                        f"{SSIM_MIN_SIDE} pixels (pass a larger --size)")
    start = time.perf_counter()
    per_view, renders = [], []
    for i in progress_bar(range(len(views.names)), desc="eval", unit="view", disable=not progress):
        H, W = views.images[i].shape[:2]
        rgb, opacity = render(views.poses[i], views.intrinsics[i], H, W)
        picture = over_background(rgb, opacity, views.background)
        renders.append(picture)
        per_view.append({"name": views.names[i], "psnr": psnr(picture, views.images[i]),
                         "ssim": ssim(picture, views.images[i]), "width": W, "height": H})
    return {"psnr": float(np.mean([v["psnr"] for v in per_view])),
            "ssim": float(np.mean([v["ssim"] for v in per_view])), "per_view": per_view,
            "renders": renders, "seconds": time.perf_counter() - start}


def checkpoint_renderer(path, device: str = "cpu", chunk: int = 2**15,
                        samples: int | None = None) -> tuple[Renderer, dict]:
    """(render, render_config) of a scene checkpoint, through the torch reference renderer at
    the checkpoint's near, far and samples per ray (or `samples`)."""
    payload = load_checkpoint(path)
    if payload["kind"] == "image":
        raise UserError(f"{path}: an image model has no views to evaluate")
    config = scene_render_config(payload, path)
    if samples is not None:
        config = {**config, "n_samples": int(samples)}
    model = build_model(payload, path).to(device)
    scene_model = SceneModel.from_dict(config["scene_model"], str(path))

    def render(pose, K, H, W):
        result = render_view(model, pose, K, H, W, config["near"], config["far"],
                             config["n_samples"], chunk, device, scene_model, maps_only=True)
        return result.rgb.cpu().numpy(), result.opacity.cpu().numpy()

    return render, config


def file_name(view_name: str) -> str:
    """A render's file name for a view name such as "test/r_0" -> "test_r_0.png"."""
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in view_name) + ".png"


def write_outputs(result: dict, out_dir, *, model, split: str, background) -> dict:
    """DIR/renders/<view>.png and DIR/metrics.json {psnr, ssim, per_view, split, size,
    background, seconds, model}; prints the table. Returns what metrics.json holds. The renders
    appear together (`atomic_folder`, which also removes an earlier run's renders of views this
    one lacks), metrics.json last (`atomic_path`): a write that fails (a full disk) changes no
    earlier output and removes DIR if this call made it."""
    out_dir = Path(out_dir)
    made = not out_dir.exists()
    widths = sorted({v["width"] for v in result["per_view"]})
    metrics = {"psnr": result["psnr"], "ssim": result["ssim"], "per_view": [
        {"name": v["name"], "psnr": v["psnr"], "ssim": v["ssim"]}
        for v in result["per_view"]], "split": split,
        "size": widths[0] if len(widths) == 1 else widths,
        "background": [float(c) for c in background], "seconds": result["seconds"],
        "model": str(model)}
    try:
        with atomic_folder(out_dir / "renders", stale="*.png") as renders:
            _write_renders(result, renders)
            write_json(out_dir / "metrics.json", metrics)  # inside: a failure moves no render
    except UserError:
        if made:
            shutil.rmtree(out_dir, ignore_errors=True)  # holds only what this call wrote
        raise
    print(format_table(result["per_view"], result["psnr"], result["ssim"]))
    return metrics


def _write_renders(result: dict, renders_dir: Path) -> None:
    names = [file_name(v["name"]) for v in result["per_view"]]
    if len(set(names)) != len(names):  # two views whose names differ only in odd characters
        names = [f"{i:03d}_{name}" for i, name in enumerate(names)]
    for name, picture in zip(names, result["renders"]):
        save_image(renders_dir / name, picture)


def format_table(per_view: list[dict], mean_psnr: float, mean_ssim: float) -> str:
    """The per-view table `nerf-train eval` prints, mean last."""
    width = max([4] + [len(v["name"]) for v in per_view])
    lines = [f"{'view':<{width}}  {'PSNR dB':>8}  {'SSIM':>6}"]
    lines += [f"{v['name']:<{width}}  {v['psnr']:8.2f}  {v['ssim']:6.4f}" for v in per_view]
    lines.append(f"{f'mean of {len(per_view)}':<{width}}  {mean_psnr:8.2f}  {mean_ssim:6.4f}")
    return "\n".join(lines)


def views_from_scene(scene) -> EvalViews:
    """A loaded `train.scene.Scene` (its images over its background) as the views to score."""
    names = scene.names or [f"view_{i:03d}" for i in range(scene.n_views)]
    return EvalViews(names=list(names), images=list(scene.images), poses=scene.poses,
                     intrinsics=np.asarray(scene.camera(np.arange(scene.n_views))),
                     background=tuple(scene.background))

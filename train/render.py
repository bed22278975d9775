"""The torch reference renderer (`render_view`) and `nerf-train render` (a poses file through it).

Every other renderer (ONNX graphs, the viewer's numpy rays and GLSL compositor) is compared
with `render_view` in a test.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from export.format.progress import progress_bar

from export.format.conventions import psnr
from export.format.errors import UserError, check_writable
from export.format.posefile import (poses_to_model_frame, read_poses_file, render_camera,
                                    write_posed_npz)
from export.format.scene_model import SceneModel
from train.checkpoint import build_model, load_checkpoint, scene_render_config
from train.fast import render_rays
from train.models import NerfMLP
from train.rays import get_rays
from train.rendering import RenderResult, one_forward_pass
from train.scene_model import warp_rays


@torch.no_grad()
def render_view(model, pose, intrinsics, H, W, near, far, n_samples, chunk=2**15,
                device="cpu", scene_model: SceneModel | None = None,
                prune_below: float | None = None, maps_only: bool = False) -> RenderResult:
    """Render one view in fp32 without grad: the torch reference for every other renderer.

    pose: [4, 4] camera-to-world (OpenCV axes); intrinsics: [3, 3] K, pixel centres at
    integers. Returns a RenderResult of [H, W, ...] maps. The handout MLP goes through
    `one_forward_pass`; the fast field through `render_rays` (occupancy skipping, exact:
    skipped samples are the ones its occupancy grid rules out). chunk: samples per call.
    scene_model: how rays and samples are warped (`train.scene_model`; None: not at all);
    near and far are then its `sample_range`'s. prune_below: the fast field skips samples whose
    transmittance is below this (`render_rays`; training's evaluations), None: exact.
    maps_only: the per-sample fields (weights, transmittance, alpha) come back empty, [H, W, 0]:
    what evaluations need, without H·W·n_samples floats of each (a 1000×664 view at 256 samples
    held 2 GB of them; the fast field drops them chunk by chunk).
    """
    model.eval()
    K = torch.as_tensor(np.asarray(intrinsics), dtype=torch.float32, device=device)
    c2w = torch.as_tensor(np.asarray(pose), dtype=torch.float32, device=device)
    if isinstance(model, NerfMLP):
        result = one_forward_pass(H, W, K, c2w, near, far, n_samples, model, chunksize=chunk,
                                  scene_model=scene_model)
        return _maps(result) if maps_only else result
    origins, directions = get_rays(H, W, K, c2w)
    origins, directions, seen = warp_rays(scene_model, origins.reshape(-1, 3),
                                          directions.reshape(-1, 3))
    rays_per_chunk = max(1, chunk // n_samples)
    parts = [render_rays(model, o, d, near, far, n_samples, view_directions=v,
                         prune_below=prune_below, scene_model=scene_model)
             for o, d, v in zip(origins.split(rays_per_chunk), directions.split(rays_per_chunk),
                                seen.split(rays_per_chunk))]
    if maps_only:
        parts = [_maps(part) for part in parts]
    return RenderResult(**{
        name: torch.cat([getattr(p, name) for p in parts])
        .reshape(H, W, *getattr(parts[0], name).shape[1:])
        for name in RenderResult.__dataclass_fields__
    })


def _maps(result: RenderResult) -> RenderResult:
    """`result` with its per-sample fields emptied ([..., 0]; `render_view`'s maps_only)."""
    def empty(t: torch.Tensor) -> torch.Tensor:
        return t.new_empty((*t.shape[:-1], 0))

    return RenderResult(rgb=result.rgb, depth=result.depth, opacity=result.opacity,
                        weights=empty(result.weights),
                        transmittance=empty(result.transmittance), alpha=empty(result.alpha))


def render_poses_file(checkpoint, poses_path, out_path, chunk=2**15, device="cpu",
                      progress=True) -> dict:
    """Render every pose with the checkpoint; write images/depth/opacity float32 to out_path.

    Size and K: `export.format.posefile.render_camera` (the file's, else the checkpoint's
    training camera rescaled to the file's images), the same rule as `nerf-view --poses`.
    Returns {"images", "depth", "opacity", "psnr" (or None)}.
    """
    out_path = Path(out_path)
    if out_path.suffix != ".npz":
        raise UserError(f"{out_path}: output must end in .npz")
    check_writable(out_path)  # before minutes of rendering, not after
    payload = load_checkpoint(checkpoint)
    if payload["kind"] == "image":
        raise UserError(f"{checkpoint}: an image model has no poses to render; "
                        f"use nerf-view for image models")
    render_config = scene_render_config(payload, checkpoint)
    model = build_model(payload, checkpoint).to(device)
    data = read_poses_file(poses_path, render_config.get("background", (0.0, 0.0, 0.0)))
    K, (H, W) = render_camera(data, render_config["intrinsics"],
                              (render_config["height"], render_config["width"]))
    images, depth, opacity, scores = [], [], [], []
    model_poses = poses_to_model_frame(data["poses"], render_config)
    for i, pose in enumerate(progress_bar(model_poses, desc="render", unit="view",
                                          disable=not progress)):
        r = render_view(model, pose, K, H, W, render_config["near"], render_config["far"],
                        render_config["n_samples"], chunk, device,
                        SceneModel.from_dict(render_config["scene_model"]), maps_only=True)
        images.append(r.rgb.cpu().numpy())
        depth.append(r.depth.cpu().numpy())
        opacity.append(r.opacity.cpu().numpy())
        if "images" in data:
            score = psnr(images[-1], data["images"][i])
            scores.append(score)
            print(f"view {i}: PSNR {score:.2f} dB")
    result = {"images": np.stack(images).astype(np.float32),
              "depth": np.stack(depth).astype(np.float32),
              "opacity": np.stack(opacity).astype(np.float32)}
    write_posed_npz(out_path, result["images"], data["poses"], K, depth=result["depth"],
                    opacity=result["opacity"])
    if scores:
        print(f"mean PSNR {np.mean(scores):.2f} dB over {len(scores)} views -> {out_path}")
    else:
        print(f"rendered {len(images)} views -> {out_path}")
    result["psnr"] = scores or None
    return result

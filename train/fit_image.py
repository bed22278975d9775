"""Fitting a 2D image with a positional-encoding MLP (handout §1.3)."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from export.format.progress import progress_bar

from export.format.conventions import psnr_from_mse
from export.format.errors import UserError
from train.checkpoint import save_checkpoint
from train.encoding import positional_encoding
from train.images import save_image
from train.io import write_json
from train.models import ImageMLP, ImageMLPConfig
from train.perf import PRECISIONS, autocast, tune_allocator
from train.plots import plot_psnr_curves, side_by_side


@dataclass
class ImageFitConfig:
    """One image fit. Defaults are the handout's."""

    num_frequencies: int = 6
    """L of the positional encoding (0 = no encoding)."""
    filter_size: int = 128
    """Width of the MLP's two hidden layers."""
    iterations: int = 10_000
    lr: float = 5e-4
    seed: int = 5670
    device: str = "cpu"
    precision: str = "auto"
    """Matmul precision while training: `bf16` runs the MLP under bf16 autocast (AMX or
    AVX512-BF16; weights, Adam, the loss and the reported PSNR stay fp32). `fp32` is the handout's
    plain loop. At the handout's lr, bf16 ends a little lower and a higher lr recovers it
    (BENCHMARKS.md, image fits). `auto` picks bf16 where the hardware has it, else fp32
    (emulated bf16 is slower than fp32)."""
    log_every: int = 25
    """Record the PSNR curve every this many iterations."""

    def validate(self) -> None:
        if self.num_frequencies < 0:
            raise ValueError(f"--frequencies must be >= 0, got {self.num_frequencies}")
        if self.iterations < 1:
            raise ValueError(f"--iterations must be >= 1, got {self.iterations}")
        if self.filter_size < 1:
            raise ValueError(f"--filter-size must be >= 1, got {self.filter_size}")
        if not self.lr > 0:
            raise ValueError(f"--lr must be > 0, got {self.lr}")
        if self.precision not in PRECISIONS:
            raise ValueError(f"--precision must be one of {PRECISIONS}, got {self.precision!r}")


@dataclass
class ImageFitResult:
    model: ImageMLP
    reconstruction: np.ndarray  # [H, W, 3] float32, evaluated in fp32 after training
    psnr: float  # final PSNR of `reconstruction` against the target
    curve: list[tuple[int, float]] = field(default_factory=list)  # (iteration, training PSNR)
    seconds: float = 0.0  # training wall time (excludes the final evaluation)


def pixel_coordinates(H: int, W: int, device: str | torch.device = "cpu") -> torch.Tensor:
    """Normalised coordinates of every pixel, [H·W, 2] in [0, 1], row-major.

    Column 0 is x (along the width), column 1 is y (along the height); pixel (0, 0) maps to
    (0, 0) and pixel (H−1, W−1) to (1, 1), as the handout's `linspace(0, 1, W)` grid does.
    """
    ys = torch.linspace(0.0, 1.0, H, device=device)
    xs = torch.linspace(0.0, 1.0, W, device=device)
    grid_y, grid_x = torch.meshgrid(ys, xs, indexing="ij")
    return torch.stack((grid_x, grid_y), dim=-1).reshape(-1, 2)


def _forward(model: ImageMLP, encoded: torch.Tensor, precision: str, device: str):
    """The MLP's prediction in fp32; its matmuls in bf16 when `precision` is bf16."""
    with autocast(precision, device):
        return model(encoded).float()


def fit_image(
    target: np.ndarray, config: ImageFitConfig = ImageFitConfig(), progress: bool = True,
    desc: str | None = None,
) -> ImageFitResult:
    """Fit an ImageMLP to `target` [H, W, 3] float in [0, 1] with Adam + full-image MSE."""
    config.validate()
    tune_allocator()
    torch.manual_seed(config.seed)
    device = torch.device(config.device)
    H, W = target.shape[:2]
    target_t = torch.as_tensor(np.ascontiguousarray(target), dtype=torch.float32, device=device)
    target_flat = target_t.reshape(-1, 3)
    # encode once, outside the loop: the coordinates never change
    encoded = positional_encoding(pixel_coordinates(H, W, device), config.num_frequencies)

    model = ImageMLP(ImageMLPConfig(config.num_frequencies, config.filter_size)).to(device)
    optimizer = torch.optim.Adam(model.parameters(), lr=config.lr)
    curve: list[tuple[int, float]] = []
    bar = progress_bar(
        range(1, config.iterations + 1), desc=desc or f"fit L={config.num_frequencies}",
        disable=not progress, unit="it", dynamic_ncols=True,
    )
    start = time.perf_counter()
    for iteration in bar:
        prediction = _forward(model, encoded, config.precision, config.device)
        loss = torch.nn.functional.mse_loss(prediction.float(), target_flat)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        if iteration % config.log_every == 0 or iteration == config.iterations:
            if not math.isfinite(loss.item()):  # only here: .item() waits for the device
                raise UserError(f"the training loss became {loss.item()} by iteration "
                                f"{iteration} (try a smaller --lr)")
            value = psnr_from_mse(loss.item())
            curve.append((iteration, value))
            bar.set_postfix(psnr=f"{value:.2f} dB", refresh=False)
    seconds = time.perf_counter() - start
    bar.close()

    with torch.no_grad():  # the reported number is always an fp32 evaluation
        reconstruction = model(encoded).reshape(H, W, 3)
        final = psnr_from_mse(torch.mean((reconstruction - target_t) ** 2))
    return ImageFitResult(
        model=model.cpu(), reconstruction=reconstruction.cpu().numpy(), psnr=final,
        curve=curve, seconds=seconds,
    )


def write_image_outputs(
    result: ImageFitResult, target: np.ndarray, config: ImageFitConfig, out_dir,
) -> dict:
    """Write reconstruction.png, psnr.png, comparison.png, checkpoint.pt, metrics.json."""
    out_dir = Path(out_dir)
    label = f"L={config.num_frequencies}"
    save_image(out_dir / "reconstruction.png", result.reconstruction)
    plot_psnr_curves({label: result.curve}, out_dir / "psnr.png", title="Training PSNR")
    side_by_side(
        [("target", target), (f"{label}: {result.psnr:.2f} dB", result.reconstruction)],
        out_dir / "comparison.png",
    )
    H, W = target.shape[:2]
    metrics = {
        "psnr": result.psnr,
        "iterations": config.iterations,
        "seconds": result.seconds,
        "curve": [[int(i), float(p)] for i, p in result.curve],
        "image": [H, W],
        "frequencies": config.num_frequencies,
        "precision": config.precision,
        "lr": config.lr,
        "seed": config.seed,
    }
    save_checkpoint(
        out_dir / "checkpoint.pt", kind="image", model=result.model,
        render_config={"image_size": [H, W]}, iteration=config.iterations,
        metrics={"psnr": result.psnr},
    )
    write_json(out_dir / "metrics.json", metrics)
    return metrics

"""Fitting a 3D scene (handout §2.6): the training loop, held-out evaluation and outputs.

`train_scene` is one loop over the preset's step function (`train.steps`: one per strategy);
around it, small helpers resume a run and evaluate on the held-out views (the optimiser and
its learning-rate schedule: `train.optim`). `scene_metrics` is the one place the metrics
(metrics.json, checkpoint.pt) are built.

Length (~730 lines): the loop itself reads in one screen; the rest is the run's state (`_Run`:
budget, held-out evaluations, checkpoints, its clock), the model a scene gets (`make_model`,
with the memory its grids will need: `check_grid_memory`) and the outputs. `_Run` with the
evaluation helpers is the piece to move to a module of its own; not done yet because its
budget rules are tied to the loop's tests (tests/train/test_fit_scene.py) and deserve their own
change.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm
from export.format.progress import progress_bar

from export.format.conventions import psnr_from_mse
from export.format.errors import UserError, available_memory
from export.format.scene_model import SceneModel
from train.checkpoint import (all_finite, build_model, finish_removals, load_checkpoint,
                              save_checkpoint)
from train import distributed
from train.data import capture_kind, split_views
from train.distributed import SINGLE, World
from train.atlas import atlas_shape
from train.fast import FastConfig, FastField, box_resolutions
from train.hull import carve_occupancy, fit_box_to_hull
from train.io import write_json
from train.models import NerfMLP
from train.optim import anneal_learning_rate, make_optimizer, regrouped
from train.perf import tune_allocator
from train.plots import plot_all_poses, plot_psnr_curves, save_figure, side_by_side
from train.presets import ScenePreset
from train.render import render_view
from train.rendering import RenderResult
from train.scene import Scene
from train.scene_model import unbounded_box, warped_box
from train.stopping import StopSignals, TrainingInterrupted
from train.steps import TrainState, choose_step, make_state

CHECKPOINT_EVERY = 60.0
"""Seconds of wall time between the checkpoints written between evaluations (one is also
written at every evaluation), so a `kill -9` loses at most this much training."""

COLLAPSE_EVALUATIONS = 4
"""Stop when this many evaluations in a row (after iteration 0) render every held-out pixel
with zero opacity: no positive density σ anywhere the views look, so no gradient reaches the
density and the model stays the background (the course recipe's failure mode, BENCHMARKS.md)."""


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
    final_stride: int = 1
    """The last evaluation scored every final_stride-th pixel of each row and column
    (FINAL_EVAL_SHARE); 1: every pixel."""
    first_step_at: float = 0.0
    """The run's seconds when its first step began: loading, set-up and the untrained model's
    evaluation (and the seconds of the runs it resumes) came before."""


def scene_metrics(test_psnr: float, per_view: list[float], iterations: int, seconds: float,
                  curve, time_curve, holdout=None) -> dict:
    """The metrics of a scene fit: what metrics.json holds and checkpoint.pt carries (there
    without `holdout`, which the checkpoint's render_config has)."""
    metrics = {"test_psnr": test_psnr, "per_view": per_view, "iterations": iterations,
               "seconds": seconds, "curve": [list(c) for c in curve],
               "time_curve": [list(c) for c in time_curve]}
    if holdout is not None:
        metrics["holdout"] = [int(i) for i in holdout]
    return metrics


def render_config_for(scene: Scene, preset: ScenePreset, train_idx, test_idx) -> dict:
    """What a checkpoint (and later the ONNX metadata) needs to render this scene again."""
    center, radius = scene.scene_bounds()
    near, far = depth_range(scene, preset)
    return {
        "preset": preset.name,
        "near": near,
        "far": far,
        "n_samples": int(preset.render_samples),
        "height": scene.H,
        "width": scene.W,
        "intrinsics": np.asarray(scene.intrinsics, dtype=np.float64).tolist(),
        "poses": np.asarray(scene.poses[train_idx], dtype=np.float64).tolist(),
        "test_poses": np.asarray(scene.poses[test_idx], dtype=np.float64).tolist(),
        "holdout": [int(i) for i in test_idx],
        "background": [float(c) for c in scene.background],
        "data_from_world": (np.eye(4) if scene.data_from_world is None
                            else np.asarray(scene.data_from_world, np.float64)).tolist(),
        "scene_center": [float(c) for c in center],
        "scene_radius": float(radius),
        "scene": scene.name,
        "scene_model": (scene.scene_model or SceneModel()).to_dict(),
        "train_config": {k: v for k, v in asdict(preset).items() if k != "model"},
    }


def depth_range(scene: Scene, preset: ScenePreset) -> tuple[float, float]:
    """(near, far) of the samples: the preset's where it sets them, else the scene's."""
    near = float(preset.near if preset.near is not None else scene.near)
    far = float(preset.far if preset.far is not None else scene.far)
    return near, far


def check_split(scene: Scene, preset: ScenePreset, holdout) -> tuple[np.ndarray, np.ndarray]:
    """(train_idx, test_idx), or UserError when the scene cannot train with these: no
    held-out view to evaluate on (a 1-view scene), no training view, near/far out of order,
    or a random background without alpha.
    Cheap: the CLI calls it before it creates the output folder."""
    train_idx, test_idx = split_views(scene.n_views, holdout, scene.progress_views)
    if test_idx.size == 0 or train_idx.size == 0:
        raise UserError(f"{scene.name}: {scene.n_views} view(s) with {test_idx.size} held out: "
                        f"training needs at least one training and one held-out view")
    near, far = depth_range(scene, preset)
    if not 0 <= near < far:
        raise UserError(f"{scene.name}: need 0 <= near < far, got near={near}, far={far}")
    if preset.random_background and scene.alpha is None:
        raise UserError(f"{scene.name}: --background random needs images with an alpha "
                        f"channel (RGBA), and these have none")
    return train_idx, test_idx


EVALUATION_PRUNE = 1e-4
"""Training's evaluations skip the fast field's samples hidden behind transmittance below this
(`render_rays`' density probe): each changes its pixel by less, and a held-out render of a
large view costs a fraction. `nerf-train eval` and the viewer render exactly."""
ESTIMATE_MARGIN = 1.25
"""A time budget stops training when the clock plus this many times the last evaluation's
expected cost reaches it."""
ESTIMATE_AGE = 200
"""Iterations after which the cost of the last evaluation is measured again (by a progress
evaluation) before a time budget stops on it: the occupancy grid, and so the cost of a render,
shrinks as training goes on."""

OUTPUTS_SECONDS = 1.0
"""What `nerf-train scene` is expected to spend after training on its outputs beside the
checkpoint (write_scene_outputs' figures: 0.6 s for fern at 504×378 on a 2-core EPYC): a time
budget keeps it, as it keeps the last evaluation and the checkpoint written after it."""
BUDGET_TOLERANCE = 0.05
"""A time budget holds when the run ends at most this share over it (issue 26's goal); a run
that ends later is said to (`nerf-train scene`), with the seconds before its first step."""
FINAL_EVAL_SHARE = 0.2
"""Under a time budget the run's last evaluation takes at most about this share of it: one
expected to take longer (a large view of a field still in fog: 84 views of 1000×664 in 180 s
trained one step, its last evaluation took the rest) scores every k-th pixel instead
(`final_stride`), and the run says so."""
PROGRESS_PIXELS = 2**14
"""The progress curve's evaluations score at most about this many pixels of each held-out
view (every k-th row and column, `progress_stride`); the run's last evaluation scores them
all. A PSNR over a regular subset of the pixels estimates the view's; rendering a 504×378
view of a model whose occupancy grid is still full cost ~15-25 s, a large share of a budget."""


UNTRAINED_SHARE = 0.25
"""... and the untrained model's evaluation, the curve's first point, this share of those: it
gives the first estimate of what an evaluation costs (`final_estimate`), and at the progress
curve's share it was a large part of a short budget's seconds before the first step
(BENCHMARKS.md, "Session 28")."""


def progress_stride(H: int, W: int, share: float = 1.0) -> int:
    """k: every k-th row and column of an H×W view keeps at most ~`share` × PROGRESS_PIXELS
    pixels."""
    return max(1, math.ceil(math.sqrt(H * W / (share * PROGRESS_PIXELS))))


def strided_camera(K, H: int, W: int, stride: int) -> tuple[np.ndarray, int, int, int]:
    """(K', H', W', offset): the camera whose pixel (u', v') is pixel (offset + stride·u',
    offset + stride·v') of K's H×W image (offset = stride // 2), so rendering it renders
    exactly those pixels' rays."""
    offset = stride // 2
    K = np.array(K, np.float64)
    K[:2, :] /= stride
    K[0, 2] -= offset / stride
    K[1, 2] -= offset / stride
    K[2] = [0.0, 0.0, 1.0]
    return K, len(range(offset, H, stride)), len(range(offset, W, stride)), offset


def evaluate(model, scene: Scene, test_idx, near, far, n_samples, chunk, device,
             stride: int = 1):
    """Mean and per-view PSNR of the held-out views (renders over the scene's background, as
    their images are), plus their renders (raw composites). stride: score every stride-th
    pixel of each row and column only (`strided_camera`)."""
    renders, scores = [], []
    background = torch.tensor(scene.background, dtype=torch.float32, device=device)
    for i in test_idx:
        K, H, W, offset = strided_camera(scene.camera(i), scene.H, scene.W, stride)
        render = render_view(model, scene.poses[i], K, H, W, near, far, n_samples, chunk,
                             device, scene.scene_model, prune_below=EVALUATION_PRUNE,
                             maps_only=True)
        target = torch.as_tensor(scene.images[i][offset::stride, offset::stride],
                                 device=device)
        shown = render.rgb + (1.0 - render.opacity[..., None]) * background
        scores.append(psnr_from_mse(torch.mean((shown - target) ** 2)))
        renders.append(render)
    return float(np.mean(scores)), scores, renders


@dataclass
class _Run:
    """A run's bookkeeping around the loop: its held-out views, its curves (continued on
    resume), its clock and where it saves."""

    scene: Scene
    test_idx: np.ndarray
    render_config: dict
    out_dir: Path | None
    state: TrainState | None = None
    start_iteration: int = 0
    curve: list[tuple[int, float]] = field(default_factory=list)
    time_curve: list[tuple[float, float]] = field(default_factory=list)
    seconds_before: float = 0.0
    """Wall time of the runs this one resumes."""
    started: float = 0.0
    last: tuple[float, list[float]] = (float("nan"), [])
    """(mean, per-view) PSNR of the latest evaluation: what a checkpoint between them carries."""
    saved_at: float = 0.0
    """perf_counter of the latest checkpoint."""
    save_seconds: float = 0.0
    """How long the latest checkpoint took to write (fern's, with Adam's moments: 690 MB,
    1.6 s): the run's last evaluation writes one more (`ending_cost`)."""
    empty_evaluations: int = 0
    """Evaluations in a row whose renders were all empty (COLLAPSE_EVALUATIONS)."""
    evaluation_seconds: float = 0.0
    """Wall time this process has spent evaluating, over `evaluations` (ScenePreset.eval_share)."""
    evaluations: int = 0
    last_evaluation: tuple[float, float] = (0.0, 0.0)
    """(seconds, fraction of the views' pixels) of the latest evaluation: what the last one, in
    full, is expected to cost (`final_estimate`)."""
    last_stride: int = 1
    """The stride of the latest evaluation (1: every pixel)."""
    estimated_at: int = 0
    """The iteration of the latest evaluation (what `final_estimate` knows of the model)."""

    def elapsed(self) -> float:
        return self.seconds_before + time.perf_counter() - self.started

    def evaluate_at(self, iteration: int, target_psnr: float | None, world: World,
                    stride: int | None = None) -> tuple[list[RenderResult], bool]:
        """The loop's evaluation: rank 0 evaluates (every stride-th pixel; None: the progress
        curve's share, PROGRESS_PIXELS), records (curve, checkpoint) and checks for a
        collapse; every rank learns whether target_psnr was reached. (renders, reached)."""
        renders, reached = [], False
        if world.is_main():
            mean, per_view, renders = self.evaluate(stride)
            self.estimated_at = iteration
            self.record(iteration, mean, per_view)
            self.check_collapse(iteration, renders)
            reached = target_psnr is not None and mean >= target_psnr
        return renders, bool(distributed.from_main(world, reached)[0])

    def evaluate(self, stride: int | None = 1) -> tuple[float, list[float], list[RenderResult]]:
        """The held-out views scored at every stride-th pixel (None: the progress curve's
        stride, `progress_stride`)."""
        s = self.state
        start = time.perf_counter()
        stride = progress_stride(self.scene.H, self.scene.W) if stride is None else stride
        result = evaluate(s.model, self.scene, self.test_idx, s.near, s.far,
                          s.preset.render_samples, s.preset.chunk, s.device, stride=stride)
        s.model.train()
        seconds = time.perf_counter() - start
        self.evaluation_seconds += seconds
        self.evaluations += 1
        self.last_evaluation, self.last_stride = (seconds, self.pixel_share(stride)), stride
        return result

    def pixel_share(self, stride: int) -> float:
        """The share of the views' pixels an evaluation at `stride` scores."""
        H, W = self.scene.H, self.scene.W
        return len(range(stride // 2, H, stride)) * len(range(stride // 2, W, stride)) / (H * W)

    def final_estimate(self, stride: int = 1) -> float:
        """Seconds the run's last evaluation (at `stride`) is expected to take: the latest
        evaluation's, scaled to its pixels (with ESTIMATE_MARGIN). A time budget stops training
        `ending_cost` early, so the run, its last evaluation included, ends within the budget."""
        seconds, share = self.last_evaluation
        return ESTIMATE_MARGIN * seconds * self.pixel_share(stride) / share if share > 0 else 0.0

    def ending_cost(self, stride: int = 1) -> float:
        """Seconds the run is expected to take once training stops: its last evaluation (at
        `stride`), the checkpoint written with it, and the command's other outputs."""
        outputs = 0.0 if self.out_dir is None else OUTPUTS_SECONDS
        return self.final_estimate(stride) + self.save_seconds + outputs

    def final_stride(self, time_budget: float | None) -> int:
        """The stride of the run's last evaluation: 1 (every pixel) unless, under a time
        budget, that is expected to take more than FINAL_EVAL_SHARE of it; then the smallest
        stride whose pixels are expected to fit (a regular subset's PSNR estimates the
        view's, as the progress curve's do)."""
        if time_budget is None:
            return 1
        allowed, stride = FINAL_EVAL_SHARE * time_budget, 1
        while self.final_estimate(stride) > allowed and stride < max(self.scene.H, self.scene.W):
            stride += 1
        return stride

    def closing(self, now: float, iteration: int, time_budget: float | None,
                periodic: bool = False) -> tuple[int, bool, float]:
        """(the last evaluation's stride, whether to measure its cost again first, the
        seconds the run keeps for its end). The budget holds the last evaluation too: training
        stops `ending_cost` early, by an estimate that a progress evaluation first brings up
        to date when it is older than ESTIMATE_AGE iterations and cheaper than the last
        evaluation. An evaluation before the last one, that re-measure or a `periodic` one
        due now, is kept too: one due too late for both becomes the last. (A small view's
        re-measure was the last evaluation over again, and a periodic one just before the end
        went unreserved: the procedural scene's 60 and 120 s budgets ended 3.4 and 2.7 s
        over on the run's clock.)"""
        final = self.final_stride(time_budget)
        if time_budget is None:
            return final, False, 0.0
        progress = progress_stride(self.scene.H, self.scene.W)
        remeasure = (iteration - self.estimated_at > ESTIMATE_AGE
                     and self.pixel_share(progress) < self.pixel_share(final))
        before = 0.0  # an evaluation before the last, and the checkpoint it writes
        if remeasure or periodic:
            before = self.final_estimate(progress) + self.save_seconds
        reserve = self.ending_cost(final) + before
        return final, remeasure and now + reserve >= time_budget, reserve

    def may_evaluate(self, elapsed: float) -> bool:
        """Whether a periodic evaluation keeps evaluating within the preset's eval_share of
        this process's wall time (the mean evaluation's cost, spent again now, counted). The
        last evaluation of a run always runs."""
        share = self.state.preset.eval_share
        if share is None or self.evaluations == 0:
            return True
        expected = self.evaluation_seconds * (self.evaluations + 1) / self.evaluations
        return expected <= share * (elapsed - self.seconds_before)

    def record(self, iteration: int, mean: float, per_view: list[float], save: bool = True):
        """Add an evaluation to the curves and (with `save`, given an out_dir) write
        checkpoint.pt with it."""
        self.curve.append((iteration, mean))
        self.time_curve.append((self.elapsed(), mean))
        self.last = (mean, per_view)
        if save:
            self.save(iteration)

    @property
    def checkpoint(self) -> Path | None:
        return None if self.out_dir is None else Path(self.out_dir) / "checkpoint.pt"

    def save(self, iteration: int) -> None:
        """Write checkpoint.pt (given an out_dir) at `iteration`, with the latest evaluation;
        a model whose weights are no longer finite is never written (UserError)."""
        s = self.state
        if not all(all_finite(p.detach()) for p in s.model.parameters()):
            raise UserError(f"the weights became NaN or infinite by iteration {iteration} "
                            f"(try a smaller --lr); training stopped, {self.kept()}")
        if self.checkpoint is None:
            return
        seconds, started = self.elapsed(), time.perf_counter()
        mean, per_view = self.last
        save_checkpoint(self.checkpoint, kind=s.preset.kind, model=s.model,
                        render_config=self.render_config, iteration=iteration,
                        optimizer=s.optimizer,
                        metrics=scene_metrics(mean, per_view, iteration, seconds, self.curve,
                                              self.time_curve))
        self.saved_at = time.perf_counter()
        self.save_seconds = self.saved_at - started

    def kept(self) -> str:
        """Where the last good checkpoint is, for a message."""
        if self.checkpoint is None or not self.checkpoint.is_file():
            return "no checkpoint was written"
        return f"the last good checkpoint is {self.checkpoint}"

    def check_collapse(self, iteration: int, renders: list[RenderResult]) -> None:
        """UserError after COLLAPSE_EVALUATIONS evaluations in a row with empty renders."""
        empty = bool(renders) and all(float(r.opacity.max()) <= 1e-6 for r in renders)
        self.empty_evaluations = self.empty_evaluations + 1 if empty else 0
        if self.empty_evaluations >= COLLAPSE_EVALUATIONS:
            raise UserError(
                f"training collapsed: by iteration {iteration} no sample of any held-out view "
                f"has a positive density σ ({self.empty_evaluations} evaluations in a row), so "
                f"the model can only show the background and will not learn; start again with "
                f"another --seed (the course preset's default, 1, learns; the handout's 0 "
                f"collapses) or a smaller --lr")


def train_scene(
    scene: Scene,
    preset: ScenePreset,
    out_dir: str | Path | None = None,
    holdout=None,
    device: str = "cpu",
    resume: str | Path | None = None,
    time_budget: float | None = None,
    progress: bool = True,
    checkpoint_every: float = CHECKPOINT_EVERY,
    target_psnr: float | None = None,
    world: World = SINGLE,
    started_at: float | None = None,
) -> SceneFitResult:
    """Train a NeRF on `scene` with `preset`; writes checkpoint.pt before the first step,
    at every evaluation and every `checkpoint_every` seconds between them.

    time_budget: stop after this many seconds of wall time (evaluation included, and the
    seconds of the runs `resume` continues), then evaluate once more. resume: a checkpoint.pt
    of an earlier run to continue from. target_psnr: stop at the first evaluation that
    reaches it. SIGINT / SIGTERM write a checkpoint, then raise TrainingInterrupted; a loss
    or weights that turn NaN raise UserError, keeping the last good checkpoint.
    world: the ranks of a data-parallel run (train.distributed); rank 0 alone evaluates,
    writes and shows progress, and its clock and stop decisions hold for every rank.
    started_at: time.perf_counter() when the command started, so that the run's clock (and
    time_budget) counts loading the views and building the model too; None: from the first
    step's set-up.
    """
    main = world.is_main()
    progress = progress and main
    run = _start(scene, preset, out_dir, holdout, torch.device(device), resume, progress, world,
                 started_at)
    state, step = run.state, choose_step(preset)
    if resume is None and main:
        # the curve starts at the untrained model, so progress is visible; its checkpoint
        # proves the folder is writable
        untrained = progress_stride(scene.H, scene.W, UNTRAINED_SHARE)
        mean, per_view, _ = run.evaluate(stride=untrained)
        run.record(0, mean, per_view)
    bar = _progress_bar(run, preset, time_budget, progress)
    renders, iteration, last, first_step_at = [], run.start_iteration, False, run.elapsed()
    with StopSignals() as stop:
        for iteration in range(run.start_iteration + 1, preset.iterations + 1):
            loss = step(state, iteration)
            if not math.isfinite(loss):
                raise UserError(f"the training loss became {loss} at iteration {iteration} "
                                f"(try a smaller --lr); training stopped, {run.kept()}")
            now = run.elapsed()
            periodic = iteration % preset.eval_every == 0 and run.may_evaluate(now)
            final, stale, reserve = run.closing(now, iteration, time_budget, periodic)
            elapsed, signum, periodic, reserve, stale = distributed.from_main(
                world, now, stop.signum or 0, periodic or stale, reserve, stale)
            stop.signum = int(signum) or None
            anneal_learning_rate(state, iteration, elapsed, time_budget)
            out_of_time = (time_budget is not None and elapsed + reserve >= time_budget
                           and not stale)
            reached = False
            last = iteration == preset.iterations or out_of_time
            if periodic or last:
                renders, reached = run.evaluate_at(iteration, target_psnr, world,
                                                   stride=final if last else None)
            elif time.perf_counter() - run.saved_at >= checkpoint_every:
                run.save(iteration)
            _show(bar, run, iteration, loss, time_budget)
            if stop.signum is not None:
                run.save(iteration)
                bar.close()
                raise TrainingInterrupted(stop.signum, iteration, run.checkpoint)
            if out_of_time or reached:
                break
    bar.close()
    mean, per_view, renders = _last_evaluation(run, renders, iteration, time_budget, main, last)
    finish_removals()  # the checkpoints the saves replaced (an error's exit joins them too)
    seconds = run.elapsed()
    state.model.eval()
    return SceneFitResult(model=state.model.cpu(), test_psnr=mean, per_view=per_view,
                          curve=run.curve, time_curve=run.time_curve, seconds=seconds,
                          iteration=iteration, test_renders=[_cpu(r) for r in renders],
                          final_stride=run.last_stride, first_step_at=first_step_at)


def _last_evaluation(run: _Run, renders: list, iteration: int, time_budget: float | None,
                     main: bool, ended: bool) -> tuple[float, list[float], list]:
    """(mean, per-view PSNR, renders) the run reports: the loop's last evaluation's when it
    `ended` on one, else one made now. (Comparing strides instead evaluated again whenever the
    last evaluation's own cost moved `final_stride`: fern's one-minute budget spent 7 s after
    its clock had stopped.)"""
    mean, per_view = run.last
    if not main:
        return mean, per_view, renders
    final = run.final_stride(time_budget)
    if not renders:  # resumed at the end already: evaluate once for the report
        mean, per_view, renders = run.evaluate(final)
    elif not ended and run.last_stride != final:  # --target-psnr reached at a progress one
        mean, per_view, renders = run.evaluate(final)
        run.record(iteration, mean, per_view)
    return mean, per_view, renders


def _progress_bar(run: _Run, preset: ScenePreset, time_budget: float | None, progress: bool):
    """Iterations out of the preset's, or under a time budget seconds out of the budget (the
    iteration count is then in the postfix): either way the time left it shows is right."""
    if time_budget is None:
        return progress_bar(desc=f"nerf {preset.name}", unit="it", disable=not progress,
                    dynamic_ncols=True, initial=run.start_iteration, total=preset.iterations)
    # the bar starts at the seconds already counted (a resumed run's, the command's loading):
    # tqdm's own estimate, a rate over its updates, would take that start for speed
    seconds = min(run.elapsed(), time_budget)
    return progress_bar(desc=f"nerf {preset.name}", unit="s", disable=not progress, dynamic_ncols=True,
                initial=seconds, total=time_budget, postfix=_time_left(time_budget - seconds),
                bar_format="{l_bar}{bar}| {n:.0f}/{total:.0f} s{postfix}")  # ", " + postfix


def _time_left(seconds: float) -> str:
    """A time budget's bar: the time left is the budget less the seconds run, not a rate's
    estimate."""
    return f"{tqdm.format_interval(max(0.0, seconds))} left"


def _show(bar, run: _Run, iteration: int, loss: float, time_budget: float | None) -> None:
    """Advance the bar (an iteration, or the seconds since the last call); the held-out PSNR
    shows once there is one."""
    postfix = {"loss": f"{loss:.4f}"}
    if math.isfinite(run.last[0]):
        postfix["test"] = f"{run.last[0]:.2f} dB"
    if time_budget is None:
        bar.set_postfix(postfix, refresh=False)
        bar.update(1)
    else:
        seconds = min(run.elapsed(), time_budget)
        shown = ", ".join(f"{k}={v}" for k, v in {"it": iteration, **postfix}.items())
        bar.set_postfix_str(f"{_time_left(time_budget - seconds)}, {shown}", refresh=False)
        bar.update(seconds - bar.n)


def _start(scene: Scene, preset: ScenePreset, out_dir, holdout, device: torch.device, resume,
           progress: bool, world: World = SINGLE, started_at: float | None = None) -> _Run:
    """Seed, split the views, build (or resume) the model and its optimiser, and the state
    the steps share. The order fixes what the seeded random streams produce: keep it. Every
    rank builds the same model; only rank 0 has an out_dir, so only it writes. The run's
    clock starts at started_at (`train_scene`), else now."""
    out_dir = out_dir if world.is_main() else None
    preset.validate()
    tune_allocator()
    torch.manual_seed(preset.seed)
    generator = torch.Generator().manual_seed(preset.seed)
    train_idx, test_idx = check_split(scene, preset, holdout)
    near, far = depth_range(scene, preset)
    run = _Run(scene=scene, test_idx=test_idx, out_dir=out_dir,
               render_config=render_config_for(scene, preset, train_idx, test_idx))
    _, model = make_model(preset, scene, train_idx)
    if preset.kind == "fast" and not (scene.scene_model and scene.scene_model.warped):
        # (a warped scene's occupancy cells are no world points the cameras can project)
        carved = carve_occupancy(model, scene.images[train_idx], scene.poses[train_idx],
                                 scene.camera(train_idx), scene.background,
                                 alpha=_alpha(scene, train_idx))
        if carved is not None and progress:
            print(f"visual hull: {100 * carved:.1f}% of the occupancy grid is occupied")
    if resume is None:
        optimizer = make_optimizer(model, preset)
    else:
        model, optimizer = _resume(run, resume, preset)
    model.to(device).train()
    run.state = make_state(scene, train_idx, model, optimizer, preset, generator, device,
                           near, far)
    run.state.world = world
    run.state.generator = distributed.rank_generator(preset.seed, world, generator)
    distributed.broadcast_module(world, model)
    run.started = run.saved_at = time.perf_counter()
    if started_at is not None:
        run.started = started_at
    if out_dir is not None:  # what a save killed mid-write (SIGKILL) left behind
        for stale in Path(out_dir).glob(".checkpoint.*.pt"):
            stale.unlink(missing_ok=True)
    return run


def _resume(run: _Run, checkpoint: str | Path, preset: ScenePreset):
    """(model, optimizer) of an earlier run's checkpoint; its iteration, curves and wall time
    go into `run`."""
    payload = load_checkpoint(checkpoint)
    model = build_model(payload, checkpoint).train()
    optimizer = make_optimizer(model, preset)
    if payload.get("optimizer"):
        optimizer.load_state_dict(regrouped(payload["optimizer"], optimizer))
    metrics = payload["metrics"]
    run.start_iteration = int(payload["iteration"])
    run.curve = [tuple(c) for c in metrics.get("curve", [])]
    run.time_curve = [tuple(c) for c in metrics.get("time_curve", [])]
    run.seconds_before = float(metrics.get("seconds", 0.0))
    run.last = (float(metrics.get("test_psnr", float("nan"))), list(metrics.get("per_view", [])))
    return model, optimizer


UNBOUNDED_CELLS = 4.0 / 3.0
"""An unbounded scene's grids have this many times the preset's cells per side: the contracted
cube [−2, 2]³ gives the unit region half of them, the room around it the rest."""


def make_model(preset: ScenePreset, scene: Scene, train_idx=None) -> tuple[str, torch.nn.Module]:
    """(kind, module) for the preset's model config. The fast field's box is the scene's
    bounds, shrunk to the visual hull of the training views (`train_idx`) when there is one."""
    if preset.kind == "fast":
        center, radius = scene.scene_bounds()
        if scene.scene_model is not None and scene.scene_model.contracted:
            center, radius = unbounded_box()
            resolutions = tuple(int(round(UNBOUNDED_CELLS * r)) for r in preset.model.resolutions)
            return "fast", FastField(dataclasses.replace(preset.model, center=center,
                                                         radius=radius, resolutions=resolutions))
        if scene.scene_model is not None and scene.scene_model.warped:
            return "fast", FastField(warped_config(preset, scene, train_idx))
        config = dataclasses.replace(preset.model, center=tuple(float(c) for c in center),
                                     radius=float(radius))
        if train_idx is not None:
            config = fit_box_to_hull(config, scene.images[train_idx], scene.poses[train_idx],
                                     scene.camera(train_idx), scene.background,
                                     alpha=_alpha(scene, train_idx)) or config
        return "fast", FastField(config)
    return "nerf", NerfMLP(preset.model)


def warped_config(preset: ScenePreset, scene: Scene, train_idx=None) -> FastConfig:
    """The fast field of a warped (forward) scene: its box the training views' frusta in NDC
    (`warped_box`), its grids a cell per pixel of the views (`box_resolutions`)."""
    index = np.arange(scene.n_views) if train_idx is None else train_idx
    center, radius = warped_box(scene.scene_model, scene.poses[index], scene.camera(index),
                                scene.H, scene.W, *depth_range(scene, preset))
    resolutions = box_resolutions(radius, scene.H, scene.W, preset.n_samples,
                                  len(preset.model.resolutions))
    return dataclasses.replace(preset.model, center=center, radius=radius,
                               resolutions=resolutions)


GRID_TRAINING_BYTES = 16
"""Bytes of memory a fast-field grid entry costs while training: its float32 value, gradient
and Adam's two moments. The evaluations' atlases come on top (`grid_training_bytes`)."""


def grid_training_bytes(config: FastConfig) -> int:
    """Bytes the grids of `config` hold while training: GRID_TRAINING_BYTES an entry, plus the
    atlases that in-training evaluations look them up through (`train.atlas.pair_atlas`: a
    slice and the next a texel, sides padded to powers of two; 3× the grid on fern)."""
    total = 0
    for level in range(len(config.resolutions)):
        shape = config.grid_shape(level)
        total += (GRID_TRAINING_BYTES * config.features * math.prod(shape)
                  + 4 * math.prod(atlas_shape(shape, config.features)))
    return total


def check_grid_memory(scene: Scene, preset: ScenePreset, holdout=None,
                      downscale: int | None = None, ranks: int = 1) -> None:
    """A UserError before anything is allocated or written, where a forward scene's grids (a
    cell per pixel of its views: `warped_config`) would not fit in memory while training,
    naming the views' size and the least power-of-two reduction of it that fits. Full-size
    phone photos (4032×3024) need ~83 GiB. downscale: the one the views were loaded at (the
    hint names the one to give instead); ranks: the processes on this machine, each holding
    its own copy. The grids are a lower bound of the run's memory (nothing that fits is
    refused); object and unbounded scenes' grids do not grow with the views."""
    model = scene.scene_model
    if preset.kind != "fast" or model is None or not model.warped or model.contracted:
        return
    train_idx, _ = check_split(scene, preset, holdout)
    config = warped_config(preset, scene, train_idx)

    def needed(height: int, width: int) -> int:
        levels = box_resolutions(config.half_extent, height, width, preset.n_samples,
                                 len(config.resolutions))
        return ranks * grid_training_bytes(dataclasses.replace(config, resolutions=levels))

    available = available_memory()
    total = needed(scene.H, scene.W)
    if available is None or total <= available:
        return
    sizes = ((f, max(1, scene.W // f), max(1, scene.H // f))
             for f in (2 ** k for k in range(1, 12)))
    fits = next(((f, w, h) for f, w, h in sizes if needed(h, w) <= available), None)
    hint = ""
    if fits is not None:
        f, w, h = fits
        option = (f"--downscale {(downscale or 1) * f}" if capture_kind(scene.name)
                  else f"--size {w}")
        hint = f"; {w}×{h} views ({option}) need {needed(h, w) / 2**30:.2g} GiB"
    copies = f" ({ranks} processes)" if ranks > 1 else ""
    raise UserError(f"{scene.name}: the fast field's grids for its {scene.W}×{scene.H} views "
                    f"(a cell per pixel) need about {total / 2**30:.3g} GiB of memory to "
                    f"train{copies}, {available / 2**30:.3g} GiB are available{hint}")


def _alpha(scene: Scene, index) -> np.ndarray | None:
    return None if scene.alpha is None else scene.alpha[index]



def _cpu(render: RenderResult) -> RenderResult:
    return RenderResult(**{k: v.detach().cpu() for k, v in render.__dict__.items()})


def write_scene_outputs(result: SceneFitResult, scene: Scene, holdout, out_dir,
                        plot_poses: bool = False) -> dict:
    """psnr.png, test_view.png, metrics.json (+ poses.png); checkpoint.pt is already written."""
    out_dir = Path(out_dir)
    _, test_idx = split_views(scene.n_views, holdout, scene.progress_views)
    plot_psnr_curves({"held-out mean": result.curve}, out_dir / "psnr.png",
                     title=f"Held-out PSNR ({len(test_idx)} views)")
    first = result.test_renders[0]
    shown = first.rgb.numpy() + (1.0 - first.opacity.numpy()[..., None]) * np.asarray(
        scene.background, np.float32)  # over the background, as the score and the image are
    side_by_side([
        (f"render (view {int(test_idx[0])}): {result.per_view[0]:.2f} dB",
         np.clip(shown, 0.0, 1.0)),
        ("original", scene.images[test_idx[0]]),
        ("depth", _normalise(first.depth.numpy())),
        ("opacity", first.opacity.numpy()),
    ], out_dir / "test_view.png")
    if plot_poses:
        save_figure(plot_all_poses(scene.poses), out_dir / "poses.png")
    metrics = scene_metrics(result.test_psnr, result.per_view, result.iteration, result.seconds,
                            result.curve, result.time_curve, holdout=test_idx)
    write_json(out_dir / "metrics.json", metrics)
    return metrics


def _normalise(depth: np.ndarray) -> np.ndarray:
    positive = depth[depth > 0]
    if positive.size == 0:
        return depth
    # percentiles, not the extremes: an unbounded scene's few rays that reach its last sample
    # (t ~ 60) would leave every other depth black
    low, high = (float(v) for v in np.percentile(positive, [1.0, 99.0]))
    return np.clip((depth - low) / max(high - low, 1e-8), 0, 1) * (depth > 0)

"""The optimiser of a scene fit and its learning-rate schedule: one home for both.

`make_optimizer` builds Adam (the fast field's grids and MLPs in two named groups, each at its
own rate); `scheduled_lr` is the one schedule (a linear warm-up, then an exponential decay over
the run) that both the first step and `anneal_learning_rate` after every step read;
`regrouped` lets a checkpoint saved with one group resume into two.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch

from train.fast import FastField
from train.presets import ScenePreset

if TYPE_CHECKING:
    from train.steps import TrainState


def make_optimizer(model: torch.nn.Module, preset: ScenePreset) -> torch.optim.Optimizer:
    """Adam at the schedule's first rate. The fast field's parameters in two named groups, its
    grids ("grids", at lr) and its MLPs ("networks", at network_lr), in the order of
    model.parameters(); everything else in one group ("all")."""
    if isinstance(model, FastField):  # grids like instant-ngp's: tiny eps, β2 0.99
        grids = list(model.grids.parameters())
        networks = [q for name, q in model.named_parameters() if not name.startswith("grids.")]
        groups = [{"params": params, "name": name, "lr": scheduled_lr(preset, 1, 0.0, name)}
                  for name, params in (("grids", grids), ("networks", networks))]
        return torch.optim.Adam(groups, betas=(0.9, 0.99), eps=1e-15, fused=True)
    return torch.optim.Adam([{"params": list(model.parameters()), "name": "all"}],
                            lr=scheduled_lr(preset, 1, 0.0))


def scheduled_lr(preset: ScenePreset, iteration: int, progress_fraction: float,
                 group: str = "all") -> float:
    """The learning rate of step `iteration` (from 1) once `progress_fraction` of the run is
    done, for the optimiser's parameter `group` ("networks": the fast field's MLPs, at
    `network_lr`; else `lr`): a linear warm-up over the first `lr_warmup` steps, times an
    exponential decay to lr_decay× over the run."""
    base = preset.lr if group != "networks" or preset.network_lr is None else preset.network_lr
    warmup = min(1.0, iteration / preset.lr_warmup) if preset.lr_warmup else 1.0
    return warmup * base * preset.lr_decay ** min(max(progress_fraction, 0.0), 1.0)


def anneal_learning_rate(state: TrainState, iteration: int, elapsed: float,
                         time_budget: float | None) -> None:
    """Set the rate of the step after `iteration`: `scheduled_lr` at the run's progress, its
    iterations or its time budget, whichever is further along."""
    preset = state.preset
    if preset.lr_decay >= 1.0 and iteration >= preset.lr_warmup:
        return
    progress_fraction = iteration / preset.iterations
    if time_budget is not None:
        progress_fraction = max(progress_fraction, elapsed / time_budget)
    for group in state.optimizer.param_groups:
        group["lr"] = scheduled_lr(preset, iteration + 1, progress_fraction,
                                   group.get("name", "all"))


def regrouped(saved: dict, optimizer: torch.optim.Optimizer) -> dict:
    """An optimiser state saved in one parameter group (a fast-field checkpoint from before
    its grids and MLPs had their own rates), split like `optimizer`'s groups; others as
    saved. Both list the parameters in model.parameters() order, so the moments carry over."""
    groups = optimizer.param_groups
    if len(saved["param_groups"]) != 1 or len(groups) == 1:
        return saved
    ids, split = saved["param_groups"][0]["params"], []
    for group in groups:
        split.append({**saved["param_groups"][0], "name": group["name"],
                      "params": ids[:len(group["params"])]})
        ids = ids[len(group["params"]):]
    return {**saved, "param_groups": split}

"""The learning-rate schedule: a linear warm-up, then an exponential decay over the run."""

import math

import pytest
import torch

from train.data import load_scene
from train.fit_scene import train_scene
from train.optim import make_optimizer, scheduled_lr
from train.presets import get_preset


def test_warmup_rises_linearly_then_the_decay_takes_over():
    preset = get_preset("fast").replace(lr=1e-2, lr_warmup=4, lr_decay=0.1)
    rates = [scheduled_lr(preset, i, 0.0) for i in range(1, 7)]
    assert rates == pytest.approx([2.5e-3, 5e-3, 7.5e-3, 1e-2, 1e-2, 1e-2], rel=1e-12)
    assert scheduled_lr(preset, 100, 0.5) == pytest.approx(1e-2 * 0.1 ** 0.5, rel=1e-12)
    assert scheduled_lr(preset, 100, 1.0) == pytest.approx(1e-3, rel=1e-12)
    assert scheduled_lr(preset, 100, 3.0) == pytest.approx(1e-3, rel=1e-12)  # past the budget
    assert scheduled_lr(preset.replace(lr_warmup=0), 1, 0.0) == pytest.approx(1e-2, rel=1e-12)


def test_an_impossible_warmup_is_refused():
    with pytest.raises(ValueError, match="--lr-warmup"):
        get_preset("fast").replace(lr_warmup=-1).validate()


def test_the_first_steps_train_at_the_warmup_rates(monkeypatch):
    """The optimiser starts at lr / lr_warmup, and every step's rate is the schedule's."""
    from train import fit_scene
    seen = []
    real_step = fit_scene.choose_step

    def recording(preset):
        step = real_step(preset)

        def wrapped(state, iteration):
            seen.append((iteration, *(g["lr"] for g in state.optimizer.param_groups)))
            return step(state, iteration)
        return wrapped

    monkeypatch.setattr(fit_scene, "choose_step", recording)
    preset = get_preset("fast").replace(iterations=6, lr_warmup=4, lr_decay=1.0, eval_every=6,
                                        rays_per_batch=64, n_samples=16, lr=3e-2,
                                        network_lr=5e-3)
    train_scene(load_scene("procedural", size=16), preset, progress=False)
    lr = preset.lr
    assert seen == [(i, pytest.approx(3e-2 * min(1.0, i / 4), rel=1e-12),
                     pytest.approx(5e-3 * min(1.0, i / 4), rel=1e-12)) for i in range(1, 7)]
    assert math.isclose(make_optimizer(torch.nn.Linear(1, 1), preset).param_groups[0]["lr"],
                        lr / 4, rel_tol=1e-12)


def test_the_fast_fields_grids_and_networks_take_their_own_rates():
    """Two named groups in model.parameters() order: the grids at lr, the MLPs at network_lr
    (lr when None), under one warm-up and decay."""
    from train.fast import FastConfig, FastField
    model = FastField(FastConfig(resolutions=(4, 6), occupancy_resolution=4))
    preset = get_preset("fast").replace(lr=8e-2, network_lr=1e-2, lr_warmup=4, lr_decay=0.1)
    groups = make_optimizer(model, preset).param_groups
    assert [g["name"] for g in groups] == ["grids", "networks"]
    assert [id(q) for g in groups for q in g["params"]] == [id(q) for q in model.parameters()]
    assert [id(q) for q in groups[0]["params"]] == [id(g) for g in model.grids]
    assert [g["lr"] for g in groups] == pytest.approx([2e-2, 2.5e-3], rel=1e-12)
    assert scheduled_lr(preset, 9, 1.0, "networks") == pytest.approx(1e-3, rel=1e-12)
    assert scheduled_lr(preset, 9, 1.0, "grids") == pytest.approx(8e-3, rel=1e-12)
    one_rate = preset.replace(lr_warmup=0)
    one_rate.network_lr = None
    assert scheduled_lr(one_rate, 1, 0.0, "networks") == pytest.approx(8e-2, rel=1e-12)


def test_network_lr_is_refused_where_there_are_no_separate_networks():
    with pytest.raises(ValueError, match="--network-lr"):
        get_preset("course").replace(network_lr=1e-3).validate()
    with pytest.raises(ValueError, match="--network-lr"):
        get_preset("fast").replace(network_lr=-1.0).validate()


def test_a_one_group_optimiser_state_resumes_split_into_grids_and_networks():
    """A fast-field checkpoint saved before the two groups: its Adam moments land on the same
    parameters."""
    from train.fast import FastConfig, FastField
    from train.optim import regrouped
    model = FastField(FastConfig(resolutions=(4, 6), occupancy_resolution=4))
    old = torch.optim.Adam(model.parameters(), lr=1e-2)
    sum(q.square().sum() for q in model.parameters()).backward()
    old.step()
    new = make_optimizer(model, get_preset("fast"))
    new.load_state_dict(regrouped(old.state_dict(), new))
    assert [g["name"] for g in new.param_groups] == ["grids", "networks"]
    for q in model.parameters():
        torch.testing.assert_close(new.state[q]["exp_avg"], old.state[q]["exp_avg"],
                                   rtol=0, atol=0)

"""The learning-rate schedule: a linear warm-up, then an exponential decay over the run."""

import math

import pytest
import torch

from train.fit_scene import make_optimizer, scheduled_lr, train_scene
from train.data import load_scene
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
            seen.append((iteration, state.optimizer.param_groups[0]["lr"]))
            return step(state, iteration)
        return wrapped

    monkeypatch.setattr(fit_scene, "choose_step", recording)
    preset = get_preset("fast").replace(iterations=6, lr_warmup=4, lr_decay=1.0, eval_every=6,
                                        rays_per_batch=64, n_samples=16)
    train_scene(load_scene("procedural", size=16), preset, progress=False)
    lr = preset.lr
    assert seen == [(i, pytest.approx(lr * min(1.0, i / 4), rel=1e-12)) for i in range(1, 7)]
    assert math.isclose(make_optimizer(torch.nn.Linear(1, 1), preset).param_groups[0]["lr"],
                        lr / 4, rel_tol=1e-12)

import pytest

from train.fast import FastConfig
from train.models import NerfConfig
from train.presets import PRESETS, ScenePreset, get_preset


def test_course_preset_is_the_handout():
    p = get_preset("course")
    assert (p.model.pos_frequencies, p.model.dir_frequencies) == (10, 4)
    assert (p.lr, p.iterations, p.n_samples, p.eval_every) == (5e-4, 3000, 64, 25)
    assert p.rays_per_batch is None and not p.perturb and p.precision == "fp32"
    assert (p.model.width, p.model.depth, p.model.skip) == (256, 8, 5)


def test_kind_follows_the_model_config():
    assert get_preset("course").kind == "nerf" and get_preset("fast").kind == "fast"
    assert ScenePreset(model=FastConfig()).kind == "fast"
    assert ScenePreset(model=NerfConfig(width=8)).kind == "nerf"


def test_the_fast_field_needs_ray_batches():
    """Whole images go through the MLP's one_forward_pass, which the fast field cannot take:
    the preset says so up front, naming the option."""
    with pytest.raises(ValueError, match="--rays-per-batch"):
        ScenePreset(name="x", model=FastConfig(), rays_per_batch=None).validate()
    for preset in PRESETS.values():
        preset.validate()


def test_get_preset_returns_a_copy():
    preset = get_preset("fast")
    preset.lr = 123.0
    assert get_preset("fast").lr != 123.0


def test_the_rendered_model_samples_oversampling_times_the_training_count():
    """The fast preset renders at twice its training samples (BENCHMARKS.md, "Session 18"),
    the handout's recipe (no jitter: trained at fixed midpoints) at its own; below one is
    refused, naming the option."""
    fast, course = get_preset("fast"), get_preset("course")
    assert (fast.render_oversampling, fast.render_samples) == (2, 2 * fast.n_samples)
    assert fast.replace(n_samples=64).render_samples == 128
    assert (course.render_oversampling, course.render_samples) == (1, course.n_samples)
    with pytest.raises(ValueError, match="--render-oversampling"):
        fast.replace(render_oversampling=0).validate()

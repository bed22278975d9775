import itertools
import json

import pytest
import torch

from train.checkpoint import build_model, load_checkpoint
from train.data import load_scene
from train.fast import FastField
from train.fit_scene import train_scene, write_scene_outputs
from train.grid_gradient import grid_view
from train.models import NerfConfig
from train.presets import ScenePreset, get_preset


def small_preset(**changes):
    base = ScenePreset(name="test", model=NerfConfig(width=64, color_width=32), iterations=60,
                       lr=5e-3, n_samples=24, rays_per_batch=512, perturb=True, eval_every=30)
    return base.replace(**changes)


@pytest.fixture(scope="module")
def scene32():
    return load_scene("procedural", size=32)


def test_short_training_run_improves_held_out_psnr(scene32, tmp_path):
    result = train_scene(scene32, small_preset(), out_dir=tmp_path, progress=False)
    first, last = result.curve[0][1], result.curve[-1][1]
    assert result.curve[0][0] == 0 and result.curve[-1][0] == 60
    assert last >= first + 5.0, result.curve
    assert len(result.per_view) == 5
    payload = load_checkpoint(tmp_path / "checkpoint.pt")
    assert payload["iteration"] == 60 and payload["kind"] == "nerf"
    rc = payload["render_config"]
    assert rc["height"] == rc["width"] == 32 and rc["n_samples"] == 24
    assert len(rc["poses"]) == 95 and rc["holdout"] == [0, 25, 50, 74, 99]
    model = build_model(payload)
    for a, b in zip(model.state_dict().values(), result.model.state_dict().values()):
        assert torch.equal(a, b)


def test_whole_image_step_and_resume(scene32, tmp_path):
    preset = small_preset(rays_per_batch=None, iterations=4, eval_every=2, perturb=False)
    train_scene(scene32, preset, out_dir=tmp_path, progress=False)
    resumed = train_scene(scene32, preset.replace(iterations=6), out_dir=tmp_path,
                          resume=tmp_path / "checkpoint.pt", progress=False)
    assert [it for it, _ in resumed.curve] == [0, 2, 4, 6]
    assert load_checkpoint(tmp_path / "checkpoint.pt")["iteration"] == 6


def test_time_budget_stops_early(scene32):
    result = train_scene(scene32, small_preset(iterations=100_000), time_budget=1.0,
                         progress=False)
    assert result.iteration < 100_000 and result.curve[-1][0] == result.iteration


def test_fast_preset_trains_end_to_end_at_32px(tmp_path):
    scene = load_scene("procedural", size=32)
    preset = get_preset("fast").replace(iterations=80, eval_every=40, rays_per_batch=1024,
                                        occupancy_warmup=48, occupancy_every=8)
    result = train_scene(scene, preset, out_dir=tmp_path, progress=False)
    assert result.curve[-1][1] > result.curve[0][1] + 3.0, result.curve
    model = build_model(load_checkpoint(tmp_path / "checkpoint.pt"))
    assert isinstance(model, FastField)
    assert torch.equal(model.occupancy, result.model.occupancy)
    assert 0 < model.occupancy.float().mean() < 0.5


def test_a_format_1_checkpoint_reads_and_resumes_as_its_format_2_self(tmp_path):
    """Format 1 stored a fast field's grids [1, C, D, H, W] (and so their Adam moments);
    format 2 stores them depth fastest. The same run written the old way loads to the same
    weights and optimiser state, to the bit, and resumes to the same model; the procedural
    scene's grids are cubes, so only the format can tell the two layouts apart."""
    scene = load_scene("procedural", size=24)
    preset = get_preset("fast").replace(iterations=4, eval_every=4, rays_per_batch=256,
                                        n_samples=32)
    (tmp_path / "new").mkdir()
    train_scene(scene, preset, out_dir=tmp_path / "new", progress=False)
    new = load_checkpoint(tmp_path / "new" / "checkpoint.pt")
    assert new["format"] == 2
    shapes = {tuple(t.shape) for name, t in new["state_dict"].items() if name.startswith("grids.")}
    assert all(shape[2] == shape[3] == shape[4] for shape in shapes)  # cubes

    def as_format_1(t):
        return grid_view(t).contiguous() if torch.is_tensor(t) and t.dim() == 5 else t

    old = {**new, "format": 1,
           "state_dict": {name: as_format_1(t) for name, t in new["state_dict"].items()},
           "optimizer": {**new["optimizer"], "state": {
               index: {key: as_format_1(t) for key, t in state.items()}
               for index, state in new["optimizer"]["state"].items()}}}
    (tmp_path / "old").mkdir()
    torch.save(old, tmp_path / "old" / "checkpoint.pt")
    read = load_checkpoint(tmp_path / "old" / "checkpoint.pt")
    assert read["format"] == 2 and read["state_dict"].keys() == new["state_dict"].keys()
    for name, t in new["state_dict"].items():
        assert torch.equal(read["state_dict"][name], t), name
    for index, state in new["optimizer"]["state"].items():
        for key, t in state.items():
            assert torch.equal(read["optimizer"]["state"][index][key], t), (index, key)
    resumed = [train_scene(scene, preset.replace(iterations=6), out_dir=tmp_path / run,
                           resume=tmp_path / run / "checkpoint.pt", progress=False).model
               for run in ("new", "old")]
    for a, b in zip(*(model.state_dict().values() for model in resumed)):
        assert torch.equal(a, b)


def test_the_checkpoint_and_the_held_out_renders_take_the_render_samples(scene32, tmp_path,
                                                                        monkeypatch):
    """render_oversampling: the checkpoint's n_samples (what eval, export and the viewer
    render with) and the held-out evaluation's are n_samples × it; training's stay."""
    import train.fit_scene as fit_scene
    import train.steps as steps
    evaluated, trained = [], []
    evaluate, render_rays = fit_scene.evaluate, steps.render_rays
    monkeypatch.setattr(fit_scene, "evaluate", lambda *a, **k: evaluated.append(a[5])
                        or evaluate(*a, **k))
    monkeypatch.setattr(steps, "render_rays", lambda *a, **k: trained.append(a[5])
                        or render_rays(*a, **k))
    preset = get_preset("fast").replace(iterations=2, eval_every=2, n_samples=8,
                                        rays_per_batch=64, render_oversampling=3)
    train_scene(scene32, preset, out_dir=tmp_path, progress=False)
    assert load_checkpoint(tmp_path / "checkpoint.pt")["render_config"]["n_samples"] == 24
    assert set(evaluated) == {24} and set(trained) == {8}


def test_metrics_json_and_the_checkpoint_share_one_schema(scene32, tmp_path):
    """metrics.json is the checkpoint's metrics plus the held-out view indices."""
    preset = small_preset(iterations=2, eval_every=2, n_samples=8)
    result = train_scene(scene32, preset, out_dir=tmp_path, holdout=[3, 7], progress=False)
    written = write_scene_outputs(result, scene32, [3, 7], tmp_path)
    on_disk = json.loads((tmp_path / "metrics.json").read_text())
    stored = load_checkpoint(tmp_path / "checkpoint.pt")["metrics"]
    assert list(on_disk) == ["test_psnr", "per_view", "iterations", "seconds", "curve",
                             "time_curve", "holdout"]
    assert on_disk == json.loads(json.dumps(written)) and on_disk["holdout"] == [3, 7]
    assert list(stored) == list(on_disk)[:-1]
    for key in ("test_psnr", "per_view", "iterations", "curve"):  # JSON keeps floats exactly
        assert stored[key] == on_disk[key], key
    assert [it for it, _ in on_disk["curve"]] == [0, 2] and len(on_disk["time_curve"]) == 2


def fake_clock(monkeypatch, step: float, evaluation, save: float = 0.0) -> None:
    """train.fit_scene on a fake clock: each training step takes `step` seconds, an
    evaluation `evaluation` seconds (or the next of the costs it yields: a field whose fog
    clears) × the share of the views' pixels it renders (1/stride²), writing a checkpoint
    `save` seconds."""
    from train import fit_scene

    clock = {"now": 0.0}
    monkeypatch.setattr(fit_scene.time, "perf_counter", lambda: clock["now"])
    evaluate, choose_step = fit_scene.evaluate, fit_scene.choose_step
    save_checkpoint = fit_scene.save_checkpoint

    def timed_save(*args, **kwargs):
        clock["now"] += save
        return save_checkpoint(*args, **kwargs)

    costs = itertools.repeat(evaluation) if isinstance(evaluation, float) else evaluation

    def timed_evaluate(*args, stride=1, **kwargs):
        clock["now"] += next(costs) / stride ** 2
        return evaluate(*args, stride=stride, **kwargs)

    def timed_step(preset):
        real_step = choose_step(preset)

        def timed(state, iteration):
            clock["now"] += step
            return real_step(state, iteration)
        return timed

    monkeypatch.setattr(fit_scene, "evaluate", timed_evaluate)
    monkeypatch.setattr(fit_scene, "choose_step", timed_step)
    monkeypatch.setattr(fit_scene, "save_checkpoint", timed_save)


def test_periodic_evaluations_stay_within_their_share_of_the_run(scene32, monkeypatch):
    """On a fake clock where a step takes 1 s and an evaluation 1 s: evaluating every iteration
    would be half the run; the loop skips periodic evaluations to keep them within the preset's
    eval_share, and still evaluates at the end. Without a share, every one runs."""
    fake_clock(monkeypatch, step=1.0, evaluation=1.0)
    preset = small_preset(iterations=150, eval_every=1, n_samples=8, rays_per_batch=64,
                          eval_share=0.1)
    result = train_scene(scene32, preset, progress=False)
    evaluations = len(result.curve)  # the untrained model's, the periodic ones, the last
    assert result.curve[0][0] == 0 and result.curve[-1][0] == 150
    assert evaluations - 2 >= 5  # periodic evaluations do happen...
    # ...at most 10 % of the wall time (+ the final one, which always runs)
    assert evaluations - 1 <= 0.1 * result.seconds, result.curve
    every = train_scene(scene32, small_preset(iterations=20, eval_every=1, n_samples=8,
                                              rays_per_batch=64), progress=False)
    assert [it for it, _ in every.curve] == list(range(21))


def test_a_time_budget_holds_the_last_evaluation(scene32, monkeypatch):
    """Fake clock: a step takes 1 s, an evaluation 30 s (× the share of the pixels it
    renders). With --time-budget 100 the run, its last evaluation included, ends within 5 %
    of the budget, not at budget + the last evaluation."""
    fake_clock(monkeypatch, step=1.0, evaluation=30.0)
    preset = small_preset(iterations=100_000, eval_every=100_000, n_samples=8, rays_per_batch=64)
    result = train_scene(scene32, preset, time_budget=100.0, progress=False)
    assert 0.8 * 100.0 <= result.seconds <= 1.05 * 100.0, result.time_curve


def test_a_time_budget_holds_the_last_checkpoint_and_the_outputs(scene32, monkeypatch,
                                                                  tmp_path):
    """Fake clock: a step takes 1 s, an evaluation 1 s, writing checkpoint.pt 10 s (fern's
    690 MB took 1.6 s, its outputs 0.6 s: a one-minute budget ended 4 s over). The checkpoint
    the last evaluation writes and the command's outputs after it (OUTPUTS_SECONDS) fit in the
    budget too."""
    from train import fit_scene

    fake_clock(monkeypatch, step=1.0, evaluation=1.0, save=10.0)
    preset = small_preset(iterations=100_000, eval_every=100_000, n_samples=8, rays_per_batch=64)
    result = train_scene(scene32, preset, out_dir=tmp_path, time_budget=100.0, progress=False,
                         checkpoint_every=1e9)
    ended = result.seconds + fit_scene.OUTPUTS_SECONDS
    assert 0.9 * 100.0 <= ended <= 1.02 * 100.0, result.time_curve


def test_a_last_evaluation_too_dear_for_the_budget_scores_a_subset(scene32, monkeypatch):
    """Fake clock: a step takes 1 s, a full evaluation 90 s of a 100 s budget (a large view
    of a field still all fog). The run trained one step and spent the rest on its last
    evaluation; now that evaluation scores every k-th pixel (FINAL_EVAL_SHARE of the budget at
    most), the run trains for most of the budget and still ends within 5 % of it."""
    from train import fit_scene

    fake_clock(monkeypatch, step=1.0, evaluation=90.0)
    monkeypatch.setattr(fit_scene, "PROGRESS_PIXELS", 64)  # progress: every 4th pixel, as
    preset = small_preset(iterations=100_000, eval_every=100_000, n_samples=8,  # a large view's
                          rays_per_batch=64)
    result = train_scene(scene32, preset, time_budget=100.0, progress=False)
    assert result.seconds <= 1.05 * 100.0, result.time_curve
    assert result.iteration >= 100.0 * (1 - 2 * fit_scene.FINAL_EVAL_SHARE), result.iteration
    assert result.final_stride == 3  # 90 s / 3² = 10 s: within a fifth of the budget
    assert result.test_renders[0].rgb.shape[:2] == (len(range(1, 32, 3)),) * 2
    cheap = train_scene(scene32, small_preset(iterations=3, n_samples=8, rays_per_batch=64),
                        time_budget=10_000.0, progress=False)
    assert cheap.final_stride == 1  # a last evaluation that fits scores every pixel


def test_the_last_evaluation_is_not_made_again_when_it_moves_the_stride(scene32, monkeypatch):
    """Fake clock: the untrained model's evaluation costs 90 s a full view (fog), every later
    one 10 s. The first sets the last evaluation's stride (3: FINAL_EVAL_SHARE of a 100 s
    budget); that evaluation, cheap, brings the stride back to 1. It was then made again, at
    stride 1, after the run's clock had stopped (fern's one-minute budget: 7 s over, unseen).
    Now the run reports the evaluation it ended on, and its seconds count every evaluation."""
    from train import fit_scene

    fake_clock(monkeypatch, step=1.0, evaluation=itertools.chain([90.0], itertools.repeat(10.0)))
    monkeypatch.setattr(fit_scene, "PROGRESS_PIXELS", 64)  # progress: every 4th pixel
    preset = small_preset(iterations=100_000, eval_every=100_000, n_samples=8, rays_per_batch=64)
    result = train_scene(scene32, preset, time_budget=100.0, progress=False)
    assert [it for it, _ in result.curve].count(result.iteration) == 1, result.curve
    assert result.final_stride == 3
    assert result.time_curve[-1][0] <= result.seconds <= 1.05 * 100.0, result.time_curve


def test_a_small_view_s_last_evaluation_is_not_made_twice(scene32, monkeypatch):
    """Fake clock: the untrained model's evaluation costs 10 s, every later one 8 s, and the
    estimate is re-measured after 10 iterations. A 32×32 view's progress evaluation scores
    every pixel, as the last one does: re-measuring before the end was the last evaluation
    over again, unreserved (the procedural scene's 60 s budget: 63.4 s on the run's clock).
    The run now stops on the estimate it has and evaluates once."""
    from train import fit_scene

    fake_clock(monkeypatch, step=1.0, evaluation=itertools.chain([10.0], itertools.repeat(8.0)))
    monkeypatch.setattr(fit_scene, "ESTIMATE_AGE", 10)
    preset = small_preset(iterations=100_000, eval_every=100_000, n_samples=8, rays_per_batch=64)
    result = train_scene(scene32, preset, time_budget=100.0, progress=False)
    assert len(result.curve) == 2, result.time_curve  # the untrained model's, the last
    assert 0.9 * 100.0 <= result.seconds <= 100.0, result.time_curve


def test_a_periodic_evaluation_due_too_late_becomes_the_last(scene32, monkeypatch):
    """Fake clock: a step takes 1 s, an evaluation 8 s, one due every 80 iterations. The
    one due at iteration 80 (88 s of a 100 s budget) left room for the last evaluation but
    not for itself as well: both ran (105 s; the procedural scene's 120 s budget: 2.7 s
    over on the run's clock). It is made as the last one instead."""
    fake_clock(monkeypatch, step=1.0, evaluation=8.0)
    preset = small_preset(iterations=100_000, eval_every=80, n_samples=8, rays_per_batch=64)
    result = train_scene(scene32, preset, time_budget=100.0, progress=False)
    assert [it for it, _ in result.curve] == [0, 80], result.time_curve
    assert 0.9 * 100.0 <= result.seconds <= 100.0, result.time_curve


def test_the_checkpoint_of_an_evaluation_before_the_last_is_reserved(scene32, monkeypatch,
                                                                      tmp_path):
    """Fake clock, estimates without margin: a step 1 s, an evaluation 8 s, writing
    checkpoint.pt (each evaluation does) 5 s. A periodic evaluation due at 74 s of a 100 s
    budget leaves room for itself and the last evaluation, not for its checkpoint as well:
    it becomes the last."""
    from train import fit_scene

    fake_clock(monkeypatch, step=1.0, evaluation=8.0, save=5.0)
    monkeypatch.setattr(fit_scene, "ESTIMATE_MARGIN", 1.0)
    preset = small_preset(iterations=100_000, eval_every=61, n_samples=8, rays_per_batch=64)
    result = train_scene(scene32, preset, out_dir=tmp_path, time_budget=100.0, progress=False,
                         checkpoint_every=1e9)
    assert [it for it, _ in result.curve] == [0, 61], result.time_curve
    assert result.seconds + fit_scene.OUTPUTS_SECONDS <= 100.0, result.time_curve


def test_a_time_budget_counts_from_the_command_s_start(scene32, monkeypatch):
    """Fake clock: a step takes 1 s, an evaluation 1 s. `started_at` 40 s before train_scene
    is called (loading the views, building the model: what `nerf-train scene` did first) is
    counted: a 100 s budget trains ~60 steps, and the run's seconds include the 40, as do the
    seconds it reports before its first step."""
    fake_clock(monkeypatch, step=1.0, evaluation=1.0)
    preset = small_preset(iterations=100_000, eval_every=100_000, n_samples=8, rays_per_batch=64)
    result = train_scene(scene32, preset, time_budget=100.0, progress=False, started_at=-40.0)
    assert 95.0 <= result.seconds <= 105.0, result.seconds
    assert 50 <= result.iteration <= 60, result.iteration
    # the 40 s and the untrained model's 1 s evaluation came before the first step
    assert result.first_step_at == pytest.approx(41.0, abs=1e-9), result.first_step_at


def test_a_time_budget_s_bar_shows_the_budget_less_the_seconds_run(scene32, monkeypatch,
                                                                  capsys):
    """Fake clock, 40 s counted before train_scene (the command's loading): the bar starts at
    40 of the 100 s, and the time left it shows is the budget less the seconds run, in every
    line it prints (a log's lines here: stderr is not a terminal). tqdm's own estimate, a rate
    over its updates, took the 40 s start for speed and showed less time left than there was."""
    import re

    fake_clock(monkeypatch, step=1.0, evaluation=1.0)
    preset = small_preset(iterations=100_000, eval_every=100_000, n_samples=8, rays_per_batch=64)
    capsys.readouterr()
    train_scene(scene32, preset, time_budget=100.0, progress=True, started_at=-40.0)
    shown = re.findall(r"(\d+)/100 s, (\d+):(\d+) left", capsys.readouterr().err)
    assert len(shown) >= 2, shown  # the bar's first line and its last
    assert 40 <= int(shown[0][0]) <= 42  # the 40, and the untrained model's evaluation
    for seconds, minutes, rest in shown:
        assert abs(100 - int(seconds) - (60 * int(minutes) + int(rest))) <= 1, shown


def test_the_untrained_model_is_scored_on_a_quarter_of_the_progress_pixels(scene32,
                                                                          monkeypatch):
    """The curve's first point (and the first estimate of an evaluation's cost) scores
    UNTRAINED_SHARE of the progress evaluations' pixels: on a 32×32 view with 256 progress
    pixels (every 2nd row and column), every 4th; the periodic evaluation every 2nd, the last
    every pixel."""
    from train import fit_scene

    strides, real = [], fit_scene.evaluate

    def spy(*args, stride=1, **kwargs):
        strides.append(stride)
        return real(*args, stride=stride, **kwargs)

    monkeypatch.setattr(fit_scene, "evaluate", spy)
    monkeypatch.setattr(fit_scene, "PROGRESS_PIXELS", 256)
    result = train_scene(scene32, small_preset(iterations=2, eval_every=1, n_samples=8,
                                               rays_per_batch=64), progress=False)
    assert strides == [4, 2, 1] and [it for it, _ in result.curve] == [0, 1, 2], strides


def test_progress_evaluations_score_a_regular_subset_of_the_pixels():
    """strided_camera's view renders exactly every k-th pixel of the full view's rays."""
    from train.fit_scene import progress_stride, strided_camera
    from train.render import render_view

    assert progress_stride(100, 100) == 1 and progress_stride(378, 504) == 4
    torch.manual_seed(0)
    field = FastField(get_preset("fast").model)
    with torch.no_grad():
        for grid in field.grids:
            grid.normal_()
    scene = load_scene("procedural", size=32)
    K = scene.camera(0)
    full = render_view(field, scene.poses[0], K, 30, 32, scene.near, scene.far, 16)
    K3, H3, W3, offset = strided_camera(K, 30, 32, 3)
    assert (H3, W3, offset) == (10, 11, 1)
    part = render_view(field, scene.poses[0], K3, H3, W3, scene.near, scene.far, 16)
    torch.testing.assert_close(part.rgb, full.rgb[1::3, 1::3], rtol=0, atol=1e-5)
    torch.testing.assert_close(part.depth, full.depth[1::3, 1::3], rtol=0, atol=1e-5)

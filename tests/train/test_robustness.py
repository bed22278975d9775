"""`nerf-train scene` when things go wrong (issue 15): resume, runs that would overwrite each
other, interrupts and kills, NaN, collapse, a full disk, scenes that cannot train.

Every refusal is one line on stderr, exit 2, no traceback, nothing written and an earlier run
untouched. Tiny scenes (16 px, 8 views, a 32-wide MLP) keep the file well under a minute;
the signal tests run the CLI as a subprocess.
"""

import json
import os
import signal
import subprocess
import sys
import time

import pytest
import torch

import train.fit_scene as fit_scene
from export.format.errors import UserError
import train.checkpoint as checkpoint
from train.checkpoint import all_finite, build_model, load_checkpoint, save_checkpoint
from train.cli import main
from train.data import load_scene, save_course_npz
from train.fit_scene import train_scene
from train.models import NerfConfig
from train.presets import ScenePreset
from train.procedural import make_procedural_scene

TINY = ["--samples", "8", "--width", "32", "--rays-per-batch", "64", "--quiet"]


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    path = tmp_path_factory.mktemp("data") / "scene.npz"
    save_course_npz(make_procedural_scene(size=16, views=8), path)
    return path


def _refused(capsys, argv, *words):
    """main(argv) exits 2 with one line on stderr that holds every word; returns that line."""
    assert main([str(a) for a in argv]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    for word in words:
        assert word in err, err
    return err


def _run(tmp_path, data, *extra, out="run"):
    code = main(["scene", str(data), "--out", str(tmp_path / out), *TINY, *map(str, extra)])
    assert code == 0
    return tmp_path / out


def test_resume_takes_preset_model_and_fields_from_the_checkpoint(tmp_path, data, capsys):
    # the crash: --preset fast, then --resume without it ('FastConfig' has no
    # attribute 'pos_frequencies')
    out = _run(tmp_path, data, "--preset", "fast", "--iterations", 2, "--eval-every", 2)
    before = load_checkpoint(out / "checkpoint.pt")
    assert main(["scene", str(data), "--out", str(out), "--resume", "--iterations", "3",
                 "--quiet"]) == 0
    said = capsys.readouterr().out
    assert "--iterations 3 overrides the checkpoint's 2" in said and "preset fast" in said
    after = load_checkpoint(out / "checkpoint.pt")
    assert after["kind"] == "fast" and after["iteration"] == 3
    config = after["render_config"]["train_config"]
    assert config["rays_per_batch"] == 64 and config["n_samples"] == 8  # not fast's 4096/128
    assert after["model_config"] == before["model_config"]
    assert json.loads((out / "metrics.json").read_text())["iterations"] == 3


def test_resume_refuses_what_cannot_change(tmp_path, data, capsys):
    out = _run(tmp_path, data, "--iterations", 2, "--eval-every", 2)
    saved = (out / "checkpoint.pt").read_bytes()
    resume = ["scene", data, "--out", out, "--resume", "--quiet"]
    _refused(capsys, resume + ["--preset", "fast"], "--preset fast", "nerf model")
    _refused(capsys, resume + ["--size", "12"], "16×16", "--size")
    _refused(capsys, resume + ["--width", "64"], "--width 64")
    _refused(capsys, resume + ["--holdout", "1,2"], "--holdout")
    other = tmp_path / "other.npz"
    save_course_npz(make_procedural_scene(size=16, views=8, seed=3), other)
    _refused(capsys, ["scene", other, "--out", out, "--resume", "--quiet"], "another scene")
    _refused(capsys, resume + ["--time-budget", "0.001"], "--time-budget", "counts")
    assert (out / "checkpoint.pt").read_bytes() == saved


def test_a_folder_that_holds_a_run_is_refused_unless_resume_or_overwrite(tmp_path, data, capsys):
    out = _run(tmp_path, data, "--iterations", 2, "--eval-every", 2)
    saved = (out / "checkpoint.pt").read_bytes()
    again = ["scene", data, "--out", out, *TINY, "--iterations", "3"]
    _refused(capsys, again, str(out), "--resume", "--overwrite")
    _refused(capsys, again + ["--resume", "--overwrite"], "give one")
    assert (out / "checkpoint.pt").read_bytes() == saved
    assert main([str(a) for a in again + ["--overwrite"]]) == 0
    assert load_checkpoint(out / "checkpoint.pt")["iteration"] == 3


def test_scenes_that_cannot_train_leave_no_output_folder(tmp_path, capsys):
    one = tmp_path / "one.npz"
    save_course_npz(make_procedural_scene(size=16, views=1), one)
    _refused(capsys, ["scene", one, "--out", tmp_path / "a", *TINY], "1 view(s)", "held-out")
    eight = tmp_path / "eight.npz"
    save_course_npz(make_procedural_scene(size=16, views=8), eight)
    _refused(capsys, ["scene", eight, "--far", "0.01", "--out", tmp_path / "b", *TINY],
             "near < far")
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


def _spawn(data, out, *extra):
    return subprocess.Popen(
        [sys.executable, "-m", "train", "scene", str(data), "--out", str(out), *TINY,
         "--eval-every", "100000", *map(str, extra)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        env={**os.environ, "OMP_NUM_THREADS": "1"})  # tiny steps: threads only contend


def _wait_for_iteration(proc, checkpoint, at_least: int, timeout: float = 60.0) -> int:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        assert proc.poll() is None, proc.communicate()
        if checkpoint.is_file():
            try:
                iteration = load_checkpoint(checkpoint)["iteration"]
            except UserError:  # replaced while read
                continue
            if iteration >= at_least:
                return iteration
        time.sleep(0.05)
    proc.kill()
    raise AssertionError("the run never wrote a checkpoint")


@pytest.mark.parametrize("signum,code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_an_interrupt_writes_a_resumable_checkpoint(tmp_path, data, signum, code):
    out = tmp_path / "run"
    proc = _spawn(data, out, "--iterations", 1_000_000)
    _wait_for_iteration(proc, out / "checkpoint.pt", 0)
    time.sleep(0.5)
    proc.send_signal(signum)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == code, err
    assert "Traceback" not in err and "--resume" in err and str(out) in err
    payload = load_checkpoint(out / "checkpoint.pt")
    assert payload["iteration"] > 0 and not list(out.glob(".checkpoint.*"))
    build_model(payload)
    resumed = payload["iteration"] + 2
    assert main(["scene", str(data), "--out", str(out), "--resume", "--quiet",
                 "--iterations", str(resumed)]) == 0
    assert load_checkpoint(out / "checkpoint.pt")["iteration"] == resumed


def test_sigkill_mid_run_then_resume_reaches_the_uninterrupted_iteration_count(tmp_path, data):
    iterations = 60
    straight = _run(tmp_path, data, "--iterations", iterations, "--eval-every", 100000,
                    out="straight")
    expected = json.loads((straight / "metrics.json").read_text())["iterations"]
    out = tmp_path / "killed"
    proc = _spawn(data, out, "--iterations", iterations, "--checkpoint-every", 0.01)
    killed_at = _wait_for_iteration(proc, out / "checkpoint.pt", 3)
    proc.kill()
    proc.communicate(timeout=60)
    assert proc.returncode == -signal.SIGKILL
    assert 3 <= killed_at < iterations
    stale = out / ".checkpoint.abc123.pt"  # what a kill during a save leaves
    stale.write_bytes(b"half a checkpoint")
    assert main(["scene", str(data), "--out", str(out), "--resume", "--quiet"]) == 0
    assert json.loads((out / "metrics.json").read_text())["iterations"] == expected == iterations
    assert load_checkpoint(out / "checkpoint.pt")["iteration"] == iterations
    assert not stale.exists()


def _preset(**changes):
    return ScenePreset(name="test", model=NerfConfig(width=32, color_width=16), iterations=8,
                       n_samples=8, rays_per_batch=64, eval_every=2).replace(**changes)


@pytest.fixture(scope="module")
def scene():
    return load_scene("procedural", size=16)


def test_a_nan_loss_stops_training_and_keeps_the_last_good_checkpoint(tmp_path, scene):
    with pytest.raises(UserError, match="NaN|nan|inf") as error:
        train_scene(scene, _preset(lr=1e30), out_dir=tmp_path, progress=False)
    assert str(tmp_path / "checkpoint.pt") in str(error.value)
    build_model(load_checkpoint(tmp_path / "checkpoint.pt"))  # finite: it loads


def test_nan_weights_are_refused_by_every_reader(tmp_path, scene, capsys):
    train_scene(scene, _preset(iterations=2), out_dir=tmp_path, progress=False)
    payload = load_checkpoint(tmp_path / "checkpoint.pt")
    name = next(iter(payload["state_dict"]))
    payload["state_dict"][name][0] = float("nan")
    torch.save(payload, tmp_path / "bad.pt")
    with pytest.raises(UserError, match=f"bad.pt: weight {name}"):
        build_model(load_checkpoint(tmp_path / "bad.pt"), tmp_path / "bad.pt")


def test_all_finite_is_isfinite_all_however_the_sum_turns_out():
    big = torch.full((4,), 3e38)  # finite, but their sum overflows to inf
    cases = {"finite": torch.randn(1000), "overflowing sum": big, "one nan": torch.tensor(
        [1.0, float("nan")]), "one inf": torch.tensor([float("inf"), 0.0]), "inf and -inf":
        torch.tensor([float("inf"), -float("inf")]), "empty": torch.zeros(0)}
    for name, tensor in cases.items():
        assert all_finite(tensor) == bool(torch.isfinite(tensor).all()), name


class _Deferred:
    """A threading.Thread stand-in that runs its target only when joined: what a removal
    still running looks like."""
    def __init__(self, target, args=(), kwargs=None, name=None):
        self.run = lambda: target(*args, **(kwargs or {}))

    def start(self):
        pass

    def join(self):
        self.run()


def test_a_replaced_checkpoint_is_removed_off_the_main_thread_and_gone_when_the_run_ends(
        tmp_path, scene, monkeypatch):
    monkeypatch.setattr(checkpoint.threading, "Thread", _Deferred)
    result = train_scene(scene, _preset(iterations=2), progress=False)
    path = tmp_path / "checkpoint.pt"
    for iteration in (1, 2):
        save_checkpoint(path, kind="nerf", model=result.model, render_config={},
                        iteration=iteration)
    snapshot = tmp_path / "snapshot.pt"  # another name of the second checkpoint (a bench's)
    os.link(path, snapshot)
    save_checkpoint(path, kind="nerf", model=result.model, render_config={}, iteration=3)
    aside = sorted(p.name for p in tmp_path.glob(".checkpoint.*.pt"))
    assert len(aside) == 2  # the first two, their removal pending
    checkpoint.finish_removals()
    assert sorted(os.listdir(tmp_path)) == ["checkpoint.pt", "snapshot.pt"]
    assert load_checkpoint(path)["iteration"] == 3
    assert load_checkpoint(snapshot)["iteration"] == 2  # untouched
    out = tmp_path / "run"  # a run's saves replace its checkpoint at every evaluation
    out.mkdir()
    train_scene(scene, _preset(iterations=6), out_dir=out, progress=False)
    assert sorted(p.name for p in out.iterdir()) == ["checkpoint.pt"]


def test_a_failed_rename_keeps_the_old_checkpoint_and_leaves_no_second_name(
        tmp_path, scene, monkeypatch):
    result = train_scene(scene, _preset(iterations=2), progress=False)
    path = tmp_path / "checkpoint.pt"
    save_checkpoint(path, kind="nerf", model=result.model, render_config={}, iteration=1)

    def refuse(*args):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "replace", refuse)
    with pytest.raises(UserError, match="checkpoint.pt: cannot write"):
        save_checkpoint(path, kind="nerf", model=result.model, render_config={}, iteration=2)
    checkpoint.finish_removals()
    assert os.listdir(tmp_path) == ["checkpoint.pt"]
    assert load_checkpoint(path)["iteration"] == 1


def test_a_collapse_stops_training_with_what_to_change(tmp_path, scene, monkeypatch):
    render = fit_scene.render_view

    def empty(*args, **kwargs):  # what a collapsed model renders: nothing but background
        result = render(*args, **kwargs)
        result.opacity = torch.zeros_like(result.opacity)
        return result

    monkeypatch.setattr(fit_scene, "render_view", empty)
    with pytest.raises(UserError, match="collapsed.*--seed") as error:
        train_scene(scene, _preset(iterations=100), out_dir=tmp_path, progress=False)
    assert "by iteration 8 " in str(error.value)  # 4 evaluations after iteration 0


def test_a_full_disk_is_one_line_and_leaves_no_temporary(tmp_path, scene, monkeypatch):
    result = train_scene(scene, _preset(iterations=2), progress=False)

    def full(*args, **kwargs):  # torch's zip writer on ENOSPC
        raise RuntimeError("[enforce fail at inline_container.cc:672] . unexpected pos 64")

    monkeypatch.setattr(torch, "save", full)
    with pytest.raises(UserError, match="cannot write the checkpoint .disk full"):
        save_checkpoint(tmp_path / "checkpoint.pt", kind="nerf", model=result.model,
                        render_config={}, iteration=2)
    assert os.listdir(tmp_path) == []


def test_progress_under_a_time_budget_counts_seconds_and_never_shows_nan(scene, capsys):
    train_scene(scene, _preset(iterations=1_000_000, eval_every=1_000_000), time_budget=1.0)
    err = capsys.readouterr().err
    assert "nan" not in err and "/1 s, " in err and "left" in err and "it=" in err
    assert "1000000" not in err  # the iteration total is not the bar's


def test_target_psnr_stops_at_the_first_evaluation_that_reaches_it(scene):
    result = train_scene(scene, _preset(iterations=100), progress=False, target_psnr=1.0)
    assert result.iteration == 2 and result.test_psnr >= 1.0


def test_image_refuses_useless_frequencies_and_stops_on_a_nan_loss(tmp_path, capsys):
    from PIL import Image

    picture = tmp_path / "p.png"
    Image.fromarray((torch.rand(8, 8, 3) * 255).byte().numpy()).save(picture)
    _refused(capsys, ["image", picture, "-L", 2000, "--out", tmp_path / "a"], "-L", "at most")
    assert not (tmp_path / "a").exists()
    _refused(capsys, ["image", picture, "--lr", 1e30, "--iterations", 3, "--precision", "fp32",
                      "--quiet", "--out", tmp_path / "b"], "loss became", "--lr")

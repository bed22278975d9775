import argparse
import json
import re
import subprocess
import sys

import numpy as np
import pytest
from PIL import Image

from tests import in_process
from train.checkpoint import load_checkpoint
from train.cli import build_parser, main
from train.presets import PRESETS, SCENE_MODEL_CHANGES


def _cli(*args):
    """nerf-train ARGS, in-process (tests/in_process.py)."""
    return in_process.run(main, *args)


def test_cli_scene_outputs_and_render(tmp_path):
    data = tmp_path / "scene.npz"
    assert _cli("make-scene", data, "--size", 16, "--views", 12).returncode == 0
    out = tmp_path / "run"
    proc = _cli("scene", data, "--iterations", 3, "--eval-every", 3, "--samples", 8,
                "--width", 32, "--rays-per-batch", 64, "--holdout", "0,5", "--out", out,
                "--plot-poses", "--quiet")
    assert proc.returncode == 0, proc.stderr
    for name in ("checkpoint.pt", "psnr.png", "test_view.png", "poses.png", "metrics.json"):
        assert (out / name).is_file(), name
    metrics = json.loads((out / "metrics.json").read_text())
    assert set(metrics) >= {"test_psnr", "per_view", "iterations", "seconds", "curve"}
    assert len(metrics["per_view"]) == 2 and metrics["iterations"] == 3

    proc = _cli("render", out / "checkpoint.pt", "--poses", data, "--out", tmp_path / "r.npz",
                "--quiet")
    assert proc.returncode == 0, proc.stderr
    with np.load(tmp_path / "r.npz") as r:
        assert r["images"].shape == (12, 16, 16, 3) and r["images"].dtype == np.float32
        assert r["depth"].shape == r["opacity"].shape == (12, 16, 16)
    assert proc.stdout.count("PSNR") == 13  # 12 views + the mean


@pytest.mark.parametrize("args,message", [
    (["scene", "missing.npz"], "missing.npz"),
    (["scene", "procedural", "--holdout", "500"], "--holdout"),
    (["scene", "procedural", "--samples", "0"], "--samples"),
    (["scene", "procedural", "--preset", "nope"], "--preset"),
    (["render", "nope.pt", "--poses", "x.npz", "--out", "o.npz"], "nope.pt"),
    (["scene", "procedural", "--preset", "fast", "--background-opacity", "-1"],
     "--background-opacity"),
    (["scene", "procedural", "--preset", "fast", "--tv-weight", "-0.1"], "--tv-weight"),
])
def test_cli_bad_input(tmp_path, args, message, capsys, battery, monkeypatch):
    # in-process (a subprocess per case cost ~5 s of torch import each); the battery in
    # test_bad_input.py runs whole commands in subprocesses too
    monkeypatch.chdir(tmp_path)
    argv = [*args, "--out", str(tmp_path / "o")] if args[0] == "scene" else args
    battery.refused(capsys, lambda: main(argv), message)
    assert not (tmp_path / "o").exists()


def test_cli_fast_preset_takes_width_and_regulariser_weights(tmp_path):
    """--width sets the fast field's MLP width (its config has no `width`), and the
    background-opacity and TV weights, pixel jitter and the MLPs' learning rate reach the
    stored train config (the two steps train with all of them)."""
    data = tmp_path / "scene.npz"
    assert _cli("make-scene", data, "--size", 16, "--views", 8).returncode == 0
    out = tmp_path / "fast"
    proc = _cli("scene", data, "--preset", "fast", "--iterations", 2, "--eval-every", 2,
                "--rays-per-batch", 64, "--samples", 16, "--width", 16,
                "--background-opacity", "0.5", "--tv-weight", "0.25", "--pixel-jitter",
                "--network-lr", "0.003", "--render-oversampling", 3, "--out", out, "--quiet")
    assert proc.returncode == 0, proc.stderr
    payload = load_checkpoint(out / "checkpoint.pt")
    assert payload["model_config"]["hidden"] == 16
    assert payload["render_config"]["train_config"]["network_lr"] == 0.003
    assert [g["name"] for g in payload["optimizer"]["param_groups"]] == ["grids", "networks"]
    assert payload["render_config"]["train_config"]["background_opacity"] == 0.5
    assert payload["render_config"]["train_config"]["tv_weight"] == 0.25
    assert payload["render_config"]["train_config"]["pixel_jitter"] is True
    assert payload["render_config"]["n_samples"] == 48  # --samples 16, rendered at 3×
    assert "16 samples (rendered at 48)" in proc.stdout


@pytest.mark.parametrize("args, fragment", [
    (["--size", 100000], "GiB of memory"),  # refused up front, not a MemoryError after minutes
    (["--size", 8, "--views", 2, "--folder"], "is a folder"),
])
def test_make_scene_refuses_what_it_cannot_write_up_front(tmp_path, args, fragment):
    out = tmp_path / "scene.npz"
    if "--folder" in args:
        args.remove("--folder")
        out.mkdir()
    result = _cli("make-scene", out, *args)
    assert result.returncode == 2, result.stderr
    assert fragment in result.stderr and result.stderr.count("\n") == 1, result.stderr


def test_cli_scene_on_a_nerf_synthetic_split_with_a_random_background(module_scene_folders,
                                                                       tmp_path):
    out = tmp_path / "run"
    proc = _cli("scene", module_scene_folders.nerf_synthetic, "--split", "train+test",
                "--background", "random", "--iterations", 2, "--eval-every", 2, "--samples", 8,
                "--width", 32, "--out", out, "--device", "cpu", "--quiet")
    assert proc.returncode == 0, proc.stderr
    config = load_checkpoint(out / "checkpoint.pt")["render_config"]
    assert config["background"] == [1.0, 1.0, 1.0]  # evaluated and viewed over white
    assert config["train_config"]["random_background"] is True
    assert len(config["poses"]) + len(config["holdout"]) == 6  # train + test views
    proc = _cli("scene", module_scene_folders.nerfstudio, "--background", "random",
                "--iterations", 2, "--out", tmp_path / "jpeg", "--device", "cpu", "--quiet")
    assert proc.returncode == 2 and "needs images with an alpha" in proc.stderr
    assert not (tmp_path / "jpeg").exists()


TRAIN_EXTRA_HINT = 'pip install "nerf-onnx[train]"'


@pytest.mark.parametrize("args", [["--help"], ["scene", "procedural", "--preset", "fast",
                                             "--out", "run"]])
def test_without_torch_a_command_says_in_one_line_to_install_the_training_extra(
        env_without, tmp_path, args):
    """The viewer's plain install (`pip install .`) has no torch: `--help` and every command
    answer with one line naming the missing module and the extra, exit 2, nothing written."""
    out = tmp_path / "run"
    proc = subprocess.run([sys.executable, "-m", "train", *args], cwd=tmp_path,
                          capture_output=True, text=True, timeout=120,
                          env=env_without("torch", "onnxscript", "matplotlib", "skimage"))
    assert proc.returncode == 2, proc.stderr
    assert proc.stdout == ""
    assert proc.stderr.count("\n") == 1 and "Traceback" not in proc.stderr, proc.stderr
    assert proc.stderr.startswith("nerf-train: error: torch is not installed")
    assert TRAIN_EXTRA_HINT in proc.stderr
    assert not out.exists()


def test_a_command_missing_matplotlib_names_it_and_the_training_extra(env_without, tmp_path):
    """torch present, matplotlib not (a partial install): the image command imports its plots
    when it runs, and that import becomes the same one line."""
    image = tmp_path / "tiny.png"
    Image.fromarray(np.zeros((4, 4, 3), np.uint8)).save(image)
    out = tmp_path / "run"
    proc = subprocess.run([sys.executable, "-m", "train", "image", str(image), "--iterations",
                           "1", "--out", str(out)], capture_output=True, text=True,
                          timeout=120, env=env_without("matplotlib"))
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.count("\n") == 1, proc.stderr
    assert proc.stderr.startswith("nerf-train: error: matplotlib is not installed")
    assert TRAIN_EXTRA_HINT in proc.stderr


def _subcommands() -> dict[str, argparse.ArgumentParser]:
    parser = build_parser()
    return next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction)).choices


def test_help_shows_every_default_and_that_scene_flags_default_to_the_preset():
    """argparse prints no help line, so no default, for an option without help text."""
    commands = _subcommands()
    for name, parser in commands.items():
        for action in parser._actions:
            if action.option_strings and action.default not in (None, False, argparse.SUPPRESS):
                assert action.help, (f"nerf-train {name} {action.option_strings[0]}: --help "
                                     f"hides its default {action.default!r}")
    image = " ".join(commands["image"].format_help().split())
    assert "training steps (default: 10000)" in image
    assert "(default: 5670)" in image
    scene = {a.dest: a for a in commands["scene"]._actions}
    text = " ".join(commands["scene"].format_help().split())
    for field in ("lr", "lr_warmup", "network_lr", "render_oversampling"):  # each preset's
        values = ", ".join(f"{n} {getattr(p, field):g}" for n, p in sorted(PRESETS.items())
                           if getattr(p, field) is not None)
        assert f"(default: from --preset: {values})" in text, field
    assert "course 0.0005, fast 0.16" in text and "course 0, fast 100" in text
    assert "(default: from --preset: fast 0.005)" in text  # course has no separate MLPs
    # where a scene model changes a preset's field, the help says so (the real default)
    for (preset, kind), changes in SCENE_MODEL_CHANGES.items():
        for field in set(changes) & {"n_samples", "distortion_weight"}:
            assert re.search(rf"{preset} on (\w+ and )*{kind}( and \w+)* scenes "
                             rf"{changes[field]:g}\b", text), (preset, kind, field)
    assert "course 64, fast 128; fast on forward scenes 64" in text
    for dest in ("iterations", "lr", "network_lr", "lr_warmup", "samples", "near", "far", "rays_per_batch", "eval_every",
                 "precision", "chunk", "width", "background_opacity", "pixel_jitter",
                 "tv_weight", "seed", "perturb", "render_oversampling"):
        assert scene[dest].default is None and "(default: from --preset" in scene[dest].help, dest


def test_help_and_a_missing_path_name_every_kind_of_data():
    """A person with an LLFF or COLMAP capture learns from --help (and from a mistyped path)
    that it is read, as every other source is."""
    commands = _subcommands()
    for name in ("scene", "eval"):
        text = " ".join(commands[name].format_help().split())
        for source in ("LLFF", "COLMAP", "nerf_synthetic", "transforms.json", ".npz",
                       "procedural"):
            assert text.count(source) >= 1, (name, source)
        data = next(a for a in commands[name]._actions if a.dest == "data")
        assert "LLFF" in data.help and "COLMAP" in data.help, name


def test_the_printed_resume_command_loads_the_scene_as_the_run_did(tmp_path):
    """An interrupted run prints the command that continues it: every option on how the data
    loads must be in it (an LLFF run's --downscale was not: fern has no images/, so the
    printed command failed)."""
    from train.scene_command import _resume_command

    loading = ("data", "size", "scale", "background", "split", "downscale", "scene_model",
               "masks")
    parser = build_parser()
    given = ["scene", "capture", "--downscale", "8", "--scene", "unbounded", "--masks",
             str(tmp_path / "masks"), "--split", "all", "--size", "300", "--scale", "0.5",
             "--background", "white", "--time-budget", "900", "--out", str(tmp_path / "run"),
             "--preset", "fast"]
    args = parser.parse_args(given)
    command = _resume_command(args).split()
    assert command[:2] == ["nerf-train", "scene"] and "--resume" in command
    again = parser.parse_args(command[1:])
    for option in loading + ("out", "time_budget"):
        assert getattr(again, option) == getattr(args, option), option


def test_a_time_budget_counts_the_command_s_imports(tmp_path, monkeypatch, capsys):
    """The command line (main() without argv) counts --time-budget from the process's first
    import of the package (torch's import is ~2 s, 4 % of a one-minute budget, and ran outside
    it): a process 1000 s old by that clock has spent a 20 s budget before its first step, so
    it trains one, and says the run went over its budget and why. A call from Python counts
    from the call (a test process may be hours old)."""
    import time

    import train
    from train.cli import command_started

    monkeypatch.setattr(train, "IMPORTED_AT", time.perf_counter() - 1000.0)
    out = tmp_path / "run"
    monkeypatch.setattr(sys, "argv", ["nerf-train", "scene", "procedural", "--size", "16",
                                      "--samples", "8", "--width", "32", "--rays-per-batch",
                                      "64", "--time-budget", "20", "--out", str(out), "--quiet"])
    assert main() == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["iterations"] == 1 and metrics["seconds"] >= 1000.0, metrics["seconds"]
    printed = capsys.readouterr().out
    assert "after 1 iteration," in printed, printed
    # the run says it went over, and where the time went (1000 s before its first step)
    note = re.search(r"note: the run took (\d+) s, over its --time-budget of 20 s; (\d+) s of "
                     r"it went before the first step", printed)
    assert note is not None and int(note[2]) >= 1000 and int(note[1]) >= int(note[2]), printed
    before = time.perf_counter()
    assert before <= command_started(["scene"]) <= time.perf_counter()


def test_the_over_budget_note_is_for_runs_past_the_tolerance(capsys):
    """The over-budget note is for runs past BUDGET_TOLERANCE (5 %) over --time-budget only:
    5 % over is within it, 6 % is not; no budget, no note. A resumed run's seconds before its
    first step are the earlier runs' too, and the note says so."""
    from types import SimpleNamespace

    from train.scene_command import _summary

    def printed(seconds, budget):
        result = SimpleNamespace(per_view=[20.0], iteration=2, test_psnr=20.0, seconds=seconds,
                                 final_stride=1, first_step_at=3.0)
        _summary(result, budget, "RUN")
        return capsys.readouterr().out

    assert "after 2 iterations, 105 s -> RUN" in printed(105.0, 100.0)
    assert "over its --time-budget" not in printed(105.0, 100.0)
    assert "over its --time-budget" not in printed(1000.0, None)
    assert ("note: the run took 106 s, over its --time-budget of 100 s; 3 s of it went before "
            "the first step (loading the views") in printed(106.0, 100.0)
    result = SimpleNamespace(per_view=[20.0], iteration=1, test_psnr=20.0, seconds=106.0,
                             final_stride=1, first_step_at=90.0)
    _summary(result, 100.0, "RUN", resumed=True)
    assert "90 s of it went before the first step (the runs it resumes" in \
        capsys.readouterr().out


def test_a_nproc_worker_counts_from_its_launcher_s_start(monkeypatch):
    """A `--nproc` worker's command line counts --time-budget from the launcher's start, which
    train.LAUNCHED_AT carries as Unix time (torch's launcher and the workers' own start-up ran
    before their first import); without it, from the process's first import."""
    import time

    import train
    from train.cli import command_started

    monkeypatch.setenv(train.LAUNCHED_AT, repr(time.time() - 100.0))
    assert time.perf_counter() - command_started(None) == pytest.approx(100.0, abs=0.5)
    assert abs(command_started(["scene"]) - time.perf_counter()) < 0.5  # a call from Python
    monkeypatch.delenv(train.LAUNCHED_AT)
    assert command_started(None) == train.IMPORTED_AT

"""Data-parallel training over gloo with two local processes, on a 12-view 16 px procedural scene.

The two-rank runs go through the CLI (`nerf-train scene ... --nproc 2`, i.e. torch.distributed.run)
or, to kill one rank, as two workers given torchrun's environment by hand. The one-process
reference runs here, in-process, drawing both ranks' rays itself (TrainState.ray_streams).
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
import warnings
from pathlib import Path

import pytest
import torch

import train
from train import distributed
from train.checkpoint import build_model, load_checkpoint
from train.data import load_scene, save_course_npz
from train.distributed import SINGLE, World
from train.fit_scene import _start, train_scene
from train.optim import anneal_learning_rate
from train.presets import get_preset
from train.procedural import make_procedural_scene
from train.steps import choose_step

ROOT = Path(__file__).resolve().parents[2]
STEPS = 4
RAYS = 256
OPTIONS = ["--preset", "fast", "--rays-per-batch", str(RAYS), "--samples", "32",
           "--precision", "fp32", "--no-perturb", "--eval-every", "2", "--quiet",
           "--device", "cpu", "--timeout", "20"]


def preset(iterations: int = STEPS):
    """The preset OPTIONS give the CLI."""
    return get_preset("fast").replace(iterations=iterations, rays_per_batch=RAYS, n_samples=32,
                                      precision="fp32", perturb=False, eval_every=2,
                                      eval_share=None)  # as --eval-every 2 sets it


@pytest.fixture(scope="module")
def scene_file(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("scene") / "scene.npz"
    save_course_npz(make_procedural_scene(size=16, views=12), path)
    return path


WORKER_ABORT = "terminate called without an active exception"
"""What rank 1 of the resumed `--nproc 2` launch printed when it aborted (SIGABRT) at its exit,
in 2 of 5 full CI runs of session 22 and on both launches of one in session 25, never in a run
of this file alone (63 launches in sessions 22-23). The main thread was past its last Python
frame: a C++ thread of torch's met the interpreter's teardown, which workers now skip
(distributed.exit_worker). Should it come back, the launch is run once more, and says so in a
warning (pytest's summary shows it) with the first launch's stderr; the workers run with Python's
faulthandler, so that it shows where each thread was. Any other failure, or a second one, fails
the test."""


def nerf_train(*args, env=None, **kwargs) -> subprocess.CompletedProcess:
    command = [sys.executable, "-m", "train", "scene", *map(str, args)]
    env = {**(os.environ if env is None else env), "PYTHONFAULTHANDLER": "1"}
    done = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=120,
                          env=env, **kwargs)
    if done.returncode != 0 and WORKER_ABORT in done.stderr and "SIGABRT" in done.stderr:
        # a warning, not a print: pytest -q shows it in its summary even when the retry passes
        warnings.warn(f"a worker aborted ({WORKER_ABORT!r}); launching once more. "
                      f"Its stderr:\n{done.stderr[-6000:]}")
        done = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=120,
                              env=env, **kwargs)
    return done


def reference(scene_file: Path, resume: Path, iterations: int, ranks: int):
    """The model after resuming `resume` up to `iterations` in one process that draws what
    `ranks` ranks draw."""
    run = _start(load_scene(scene_file), preset(iterations), None, None, torch.device("cpu"),
                 resume, False)
    state = run.state
    state.ray_streams = [distributed.rank_generator(state.preset.seed, World(rank=r, size=ranks),
                                                    state.generator) for r in range(ranks)]
    step = choose_step(state.preset)
    for iteration in range(run.start_iteration + 1, iterations + 1):
        step(state, iteration)
        anneal_learning_rate(state, iteration, 0.0, None)
    return state.model


def assert_same_parameters(model, payload, atol=1e-5):
    """Every parameter and buffer within atol (rtol 0) of the checkpoint's."""
    saved = build_model(payload).state_dict()
    for name, value in model.state_dict().items():
        torch.testing.assert_close(saved[name].float(), value.float(), atol=atol, rtol=0,
                                   msg=lambda m, n=name: f"{n}: {m}")


def test_two_ranks_equal_one_process_on_their_union_and_resume_across_counts(scene_file,
                                                                             tmp_path):
    # one process, 2 steps: its checkpoint resumes on two ranks (one torchrun launch: the
    # interpreters' start dominates this file's time)
    out = tmp_path
    train_scene(load_scene(scene_file), preset(2), out_dir=out, progress=False)
    first = out / "first.pt"
    first.write_bytes((out / "checkpoint.pt").read_bytes())
    done = nerf_train(scene_file, *OPTIONS, "--iterations", STEPS, "--out", out, "--resume",
                      "--nproc", 2)
    assert done.returncode == 0, done.stderr[-2000:]
    assert "× 2 ranks" in done.stdout and done.stdout.count("held-out PSNR") == 1
    # only rank 0 wrote: one set of outputs, no stray temporary file
    assert sorted(p.name for p in out.iterdir()) == [
        "checkpoint.pt", "first.pt", "metrics.json", "psnr.png", "test_view.png"]
    payload = load_checkpoint(out / "checkpoint.pt")
    assert payload["iteration"] == STEPS
    assert [it for it, _ in payload["metrics"]["curve"]] == [0, 2, 4]
    assert_same_parameters(reference(scene_file, first, STEPS, ranks=2), payload)

    # ... and the two ranks' checkpoint resumes on one process
    resumed = train_scene(load_scene(scene_file), preset(STEPS + 2), out_dir=out,
                          resume=out / "checkpoint.pt", progress=False)
    assert resumed.iteration == STEPS + 2
    assert [it for it, _ in resumed.curve] == [0, 2, 4, 6]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_a_killed_rank_makes_the_other_exit_with_one_line_naming_it(scene_file, tmp_path):
    port = _free_port()
    workers = []
    for rank in (0, 1):
        env = {**os.environ, "RANK": str(rank), "WORLD_SIZE": "2", "LOCAL_RANK": str(rank),
               "LOCAL_WORLD_SIZE": "2", "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(port)}
        workers.append(subprocess.Popen(
            [sys.executable, "-m", "train", "scene", str(scene_file), *OPTIONS,
             "--iterations", "100000", "--eval-every", "100000", "--out", str(tmp_path)],
            cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True))
    try:
        deadline = time.monotonic() + 60
        while not (tmp_path / "checkpoint.pt").exists():  # rank 0 wrote iteration 0
            assert time.monotonic() < deadline and workers[0].poll() is None, \
                workers[0].communicate()[1][-2000:]
            time.sleep(0.2)
        time.sleep(1.0)  # both are in the loop now
        workers[1].send_signal(signal.SIGKILL)
        killed = time.monotonic()
        _, stderr = workers[0].communicate(timeout=40)
        assert time.monotonic() - killed < 25  # within --timeout 20 (plus the exit)
    finally:
        for worker in workers:
            if worker.poll() is None:
                worker.kill()
                worker.communicate()
    assert workers[0].returncode != 0
    errors = [line for line in stderr.splitlines() if "error:" in line]
    assert len(errors) == 1 and "rank 0 of 2: lost the other ranks" in errors[0], stderr[-2000:]
    assert load_checkpoint(tmp_path / "checkpoint.pt")["iteration"] >= 0  # still readable


def test_the_launcher_hands_its_workers_the_command_s_start(monkeypatch):
    """`--nproc N` sets train.LAUNCHED_AT, the command's start as Unix time, for its workers
    alone: the environment is as it was once they are done."""
    from torch.distributed import run as torchrun

    seen = {}

    def workers(argv):
        seen["at"], seen["argv"] = float(os.environ[train.LAUNCHED_AT]), argv

    monkeypatch.setattr(torchrun, "main", workers)
    monkeypatch.delenv(train.LAUNCHED_AT, raising=False)
    assert distributed.launch_local(2, ["scene", "x", "--nproc", "2"],
                                    time.perf_counter() - 50.0) == 0
    assert seen["at"] == pytest.approx(time.time() - 50.0, abs=0.5)
    assert seen["argv"][-4:] == ["--module", "train", "scene", "x"]  # less its --nproc
    assert train.LAUNCHED_AT not in os.environ


def test_outside_torchrun_everything_is_one_process(monkeypatch):
    monkeypatch.delenv("RANK", raising=False)
    assert distributed.init("cpu") == (SINGLE, "cpu")
    assert distributed._without_nproc(["a", "--nproc", "2", "--nproc=3", "b"]) == ["a", "b"]


WORKER = """
import atexit, sys
from train import distributed

class Teardown:
    def __del__(self):  # runs when the interpreter clears this module's globals at its exit
        print("teardown", flush=True)

kept = Teardown()
atexit.register(lambda: print("atexit"))

def main():
    print("buffered", end=" ")  # a pipe's stdout is block-buffered: exit_worker flushes it
    {body}

distributed.exit_worker(main)
"""


@pytest.mark.parametrize("body, code, stderr", [
    ("return 3", 3, ""),
    ("sys.exit(0)", 0, ""),  # argparse's --help
    ("raise SystemExit('one line')", 1, "one line\n"),
])
def test_a_worker_exits_with_mains_code_after_atexit_and_without_interpreter_teardown(
        body, code, stderr):
    # the C++ teardown that aborted rank 1 (distributed.exit_worker) is not reproducible on
    # demand; what stands for it here is Python's own: a module global's __del__
    done = subprocess.run([sys.executable, "-c", WORKER.format(body=body)], cwd=ROOT,
                          capture_output=True, text=True, timeout=60)
    assert (done.returncode, done.stdout, done.stderr) == (code, "buffered atexit\n", stderr)

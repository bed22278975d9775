"""Data-parallel training over torch.distributed: one process per rank, as torchrun starts them.

`init(device)` reads torchrun's environment (RANK, WORLD_SIZE, LOCAL_RANK, LOCAL_WORLD_SIZE,
MASTER_ADDR, MASTER_PORT) and joins the process group: gloo on CPU, NCCL on CUDA (one GPU per
local rank). Without that environment it returns `SINGLE`, and every helper below is a no-op,
so the one-process loop is unchanged.

What the ranks share, and how (train/steps.py and train/fit_scene.py call these):
  - the parameters: identical at the start (same seed, then `broadcast_module` from rank 0)
    and after every step, because `average_gradients` all-reduces the gradients (their mean)
    before each rank's identical Adam step. Not DistributedDataParallel: the fast field is
    called through its own methods (render_rays → density / forward_raw), not `forward`, and
    DDP would re-broadcast its occupancy buffers at every forward;
  - the occupancy grid: rank 0 re-estimates it and broadcasts it (`update_occupancy`);
  - the clock: rank 0's elapsed time and stop decisions reach every rank (`from_main`), so
    the learning-rate schedule and the --time-budget / signal / target stop are the same
    step everywhere.
Each rank draws its own share of the ray batch from its own generator (`rank_generator`).

A rank that dies closes its sockets and the others' next collective fails at once; one that
hangs makes it fail after `timeout` seconds. Either way the survivors raise `RankLost`, one
line naming the rank that saw it, and exit non-zero (torchrun then stops the rest).
"""

from __future__ import annotations

import datetime
import os
import time
from dataclasses import dataclass
from typing import Callable, NoReturn

import torch
import torch.distributed as dist

import train
from export.format.errors import UserError

DEFAULT_TIMEOUT = 120.0
"""Seconds a collective waits for the other ranks (rank 0's evaluation runs in between)."""


class RankLost(UserError):
    """Another rank died or stopped answering: one line, non-zero exit."""


@dataclass(frozen=True)
class World:
    rank: int = 0
    size: int = 1
    local_rank: int = 0
    local_size: int = 1

    @property
    def distributed(self) -> bool:
        return self.size > 1

    def is_main(self) -> bool:
        """Rank 0: the one that evaluates, writes and shows progress."""
        return self.rank == 0


SINGLE = World()


def launched() -> bool:
    """Whether this process is a worker torchrun (or `--nproc`) started."""
    return "RANK" in os.environ and "WORLD_SIZE" in os.environ


def init(device: str, timeout: float = DEFAULT_TIMEOUT) -> tuple[World, str]:
    """(world, device) of this process: SINGLE and `device` outside torchrun; inside it,
    joins the process group (gloo on CPU, NCCL on CUDA: cuda:LOCAL_RANK) and gives each CPU
    worker cores // local workers threads."""
    if not launched():
        return SINGLE, device
    env = os.environ
    world = World(rank=int(env["RANK"]), size=int(env["WORLD_SIZE"]),
                  local_rank=int(env.get("LOCAL_RANK", 0)),
                  local_size=int(env.get("LOCAL_WORLD_SIZE", env["WORLD_SIZE"])))
    if device.startswith("cuda"):
        device = f"cuda:{world.local_rank}"
        torch.cuda.set_device(device)
        backend = "nccl"  # untested here: no GPU on the machine this was written on
    else:
        torch.set_num_threads(max(1, len(os.sched_getaffinity(0)) // world.local_size))
        backend = "gloo"
    try:
        dist.init_process_group(backend, rank=world.rank, world_size=world.size,
                                timeout=datetime.timedelta(seconds=timeout))
    except (RuntimeError, ValueError) as error:
        raise RankLost(f"rank {world.rank}: could not join the process group at "
                       f"{env.get('MASTER_ADDR')}:{env.get('MASTER_PORT')}: "
                       f"{_first_line(error)}") from None
    return world, device


def shutdown(world: World) -> None:
    if dist.is_initialized():
        dist.destroy_process_group()


def exit_worker(main: Callable[[], int | None]) -> NoReturn:
    """Run a torchrun worker's `main` and leave the process without interpreter teardown.

    Rank 1 of a two-rank launch aborted at its exit ("terminate called without an active
    exception", SIGABRT) in 2 of 5 full CI runs of session 22 and in 2 launches of one CI run of
    session 25, never in a run of the test alone: the main thread was already past its last
    Python frame (faulthandler: "<no Python frame>", not the current thread), so a C++ thread of
    torch's (the gloo/c10 pools that destroy_process_group has stopped) met the module and
    static-object teardown. A worker has nothing to tear down once `main` has returned: its
    outputs are closed files (rank 0 writes them before returning), so after Python's own exit
    functions (atexit, weakref finalizers) and a flush of stdout/stderr it ends with os._exit,
    and the exit code main returned (or SystemExit carried) is the process's. An exception
    other than SystemExit takes Python's usual path: the traceback, exit code 1."""
    import atexit
    import sys

    try:
        code = main()
    except SystemExit as stop:  # argparse's --help and usage errors, sys.exit in main
        code = stop.code
    if code is not None and not isinstance(code, int):  # SystemExit("message")
        print(code, file=sys.stderr)
        code = 1
    atexit._run_exitfuncs()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # a closed or broken pipe: nothing left to say there
            pass
    os._exit(code or 0)


def _collective(world: World, what: str, run: Callable[[], None]) -> None:
    """Run a collective; a failure (a rank died or timed out) becomes RankLost."""
    try:
        run()
    except RuntimeError as error:
        raise RankLost(f"rank {world.rank} of {world.size}: lost the other ranks during "
                       f"{what} (one died or hung past the timeout): "
                       f"{_first_line(error)}") from None


def _first_line(error: BaseException) -> str:
    lines = str(error).strip().splitlines()
    return lines[0] if lines else type(error).__name__


def rank_generator(seed: int, world: World, generator: torch.Generator) -> torch.Generator:
    """The generator rank `world.rank` draws its rays from: rank 0 keeps the run's
    (`generator`, so one process draws what it always drew), rank r > 0 a fresh one seeded
    seed + r."""
    if world.rank == 0:
        return generator
    return torch.Generator().manual_seed(seed + world.rank)


def broadcast_module(world: World, module: torch.nn.Module) -> None:
    """Rank 0's parameters and buffers on every rank (at the start and on resume)."""
    if not world.distributed:
        return
    tensors = list(module.parameters()) + list(module.buffers())

    def run():
        with torch.no_grad():
            for tensor in tensors:
                dist.broadcast(tensor.data, src=0)

    _collective(world, "the initial broadcast of the model", run)


def average_gradients(world: World, parameters) -> None:
    """Every parameter's gradient becomes its mean over the ranks (a missing gradient counts
    as zero, so every rank reduces the same tensors)."""
    if not world.distributed:
        return
    grads = []
    for p in parameters:
        if p.grad is None:
            p.grad = torch.zeros_like(p)
        grads.append(p.grad)

    def run():
        handles = [dist.all_reduce(g, async_op=True) for g in grads]
        for handle in handles:
            handle.wait()

    _collective(world, "the gradient all-reduce", run)
    for g in grads:
        g.div_(world.size)


def update_occupancy(world: World, field, update: Callable[[], object]) -> None:
    """Rank 0 runs `update` (the field's occupancy re-estimate) and broadcasts the grid."""
    if not world.distributed:
        update()
        return
    if world.is_main():
        update()

    def run():
        dist.broadcast(field.occupancy_density, src=0)
        occupancy = field.occupancy.to(torch.uint8)  # gloo broadcasts no bool tensors
        dist.broadcast(occupancy, src=0)
        field.occupancy.copy_(occupancy.bool())

    _collective(world, "the occupancy broadcast", run)


def from_main(world: World, *values: float) -> list[float]:
    """Rank 0's `values` (its clock, its stop decisions) on every rank."""
    if not world.distributed:
        return [float(v) for v in values]
    # NCCL reduces only CUDA tensors, gloo either
    on = torch.device("cuda", torch.cuda.current_device()) if dist.get_backend() == "nccl" \
        else torch.device("cpu")
    message = torch.tensor([float(v) for v in values], dtype=torch.float64, device=on)
    _collective(world, "the broadcast of rank 0's clock and stop decision",
                lambda: dist.broadcast(message, src=0))
    return message.tolist()


def launch_local(nproc: int, argv: list[str], started_at: float) -> int:
    """Run `python -m train ARGV` as `nproc` local workers through torch's launcher
    (torch.distributed.run, standalone rendezvous on a free port); a failed worker becomes
    one line naming its rank. The workers' clocks start at `started_at` (this process's
    perf_counter when the command started), handed on as Unix time in train.LAUNCHED_AT."""
    # torch.distributed.run pulls in the elastic agent: only `--nproc` pays for it
    from torch.distributed import run as torchrun
    from torch.distributed.elastic.multiprocessing.errors import ChildFailedError

    before = os.environ.get(train.LAUNCHED_AT)
    os.environ[train.LAUNCHED_AT] = repr(time.time() - (time.perf_counter() - started_at))
    try:
        torchrun.main(["--standalone", "--nnodes", "1", "--nproc-per-node", str(nproc),
                       "--module", "train", *_without_nproc(argv)])
    except ChildFailedError as error:
        rank, failure = error.get_first_failure()
        how = (f"signal {failure.signal_name()}" if failure.exitcode < 0
               else f"exit code {failure.exitcode}")
        raise RankLost(f"worker rank {rank} of {nproc} failed ({how})") from None
    finally:  # the workers' alone: a later command in this process counts from its own start
        if before is None:
            os.environ.pop(train.LAUNCHED_AT, None)
        else:
            os.environ[train.LAUNCHED_AT] = before
    return 0


def _without_nproc(argv: list[str]) -> list[str]:
    """ARGV less `--nproc N` / `--nproc=N`: the workers need not see it, and torchrun's own
    parser would take it for an abbreviation of its --nproc-per-node."""
    kept, skip = [], False
    for arg in argv:
        if skip:
            skip = False
        elif arg == "--nproc":
            skip = True
        elif not arg.startswith("--nproc="):
            kept.append(arg)
    return kept

"""nerf-onnx training side: the torch reference implementation of every formula."""

import time

IMPORTED_AT = time.perf_counter()
"""When this process first imported the package: for a command (`nerf-train`, `python -m
train`, a torchrun worker) the start of its imports, torch's ~2 s among them, which
`--time-budget` counts (`train.cli.command_started`)."""

LAUNCHED_AT = "NERF_ONNX_LAUNCHED_AT"
"""The environment variable in which `nerf-train scene --nproc N` hands its workers the Unix
time it started (`train.distributed.launch_local`), so that their --time-budget counts the
launcher's own start-up and theirs too (`train.cli.command_started`)."""

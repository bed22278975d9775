"""`python -m train ...` is `nerf-train ...`; torchrun starts its workers so (--nproc)."""

import os
import sys

from train.cli import main

sys.argv[0] = "nerf-train"  # error lines read "nerf-train: error: ...", not "__main__.py: ..."
if "RANK" in os.environ:  # perhaps a torchrun worker, which has torch (a torch-free install
    from train import distributed  # must still reach main's "needs the training extra")

    if distributed.launched():
        distributed.exit_worker(main)  # no interpreter teardown in a worker: its docstring
raise SystemExit(main())

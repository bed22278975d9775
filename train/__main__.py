"""`python -m train ...` is `nerf-train ...`."""

import sys

from train.cli import main

sys.argv[0] = "nerf-train"  # error lines read "nerf-train: error: ...", not "__main__.py: ..."
raise SystemExit(main())

"""`python -m viewer ...` is `nerf-view ...`."""

import sys

from viewer.cli import main

sys.argv[0] = "nerf-view"  # error lines read "nerf-view: error: ...", as from the console script
raise SystemExit(main())

"""`python -m export ...` is `nerf-export ...`."""

import sys

from export.cli import main

sys.argv[0] = "nerf-export"  # error lines read "nerf-export: error: ...", not "__main__.py: ..."
raise SystemExit(main())

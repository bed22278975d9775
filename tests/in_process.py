"""Run a CLI's main(argv) in this process as a subprocess would be run: the exit code and what it
printed, as a CompletedProcess. A subprocess per call costs ~4 s of torch import on the 2-core
machine; the tests that need a real process (signals, `python -m`, no traceback end to end) keep
one."""

from __future__ import annotations

import contextlib
import io
import subprocess


def run(main, *args) -> subprocess.CompletedProcess:
    argv = [str(a) for a in args]
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = main(argv)
        except SystemExit as stop:  # argparse's --help and usage errors
            code = stop.code
    return subprocess.CompletedProcess(argv, code, out.getvalue(), err.getvalue())

"""Small torch-free helpers shared by every CLI: user-facing errors and atomic file writes.

Lives in `export/` because it is the package both sides already depend on (the viewer uses
`export.runtime`; training writes the files that export reads), and it imports nothing heavy.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import os
import sys
import tempfile
from pathlib import Path
from typing import Callable, Iterator

EXIT_USAGE = 2


class UserError(Exception):
    """A problem with the user's input: printed as one line, exit code 2, no traceback."""


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside `path`; rename it onto `path` only if the block succeeds.

    Nothing half-written is ever left at `path`. The temporary keeps the suffix so that
    writers that choose a format by extension (Pillow, matplotlib, numpy) still work.
    """
    path = Path(path)
    if path.parent and not path.parent.exists():
        raise UserError(f"{path}: output folder {path.parent} does not exist")
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=path.suffix or ".tmp",
                                   dir=path.parent or ".")
    except OSError as error:
        raise UserError(f"{path}: cannot write here ({error.strerror})") from None
    os.close(fd)
    tmp = Path(tmp)
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def ensure_dir(path: str | os.PathLike) -> Path:
    """Create an output folder (and parents); a clear UserError if that is impossible."""
    path = Path(path)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise UserError(f"{path}: cannot create output folder ({error.strerror})") from None
    if not os.access(path, os.W_OK):
        raise UserError(f"{path}: output folder is not writable")
    return path


def cli_entry(main: Callable[..., int | None]) -> Callable[..., int]:
    """Wrap a CLI main so a UserError (or Ctrl-C) becomes one line on stderr and an exit code."""

    @functools.wraps(main)
    def wrapper(*args, **kwargs) -> int:
        prog = Path(sys.argv[0]).name if sys.argv and sys.argv[0] else "nerf-onnx"
        try:
            return int(main(*args, **kwargs) or 0)
        except UserError as error:
            print(f"{prog}: error: {error}", file=sys.stderr)
            return EXIT_USAGE
        except KeyboardInterrupt:
            print(f"{prog}: interrupted", file=sys.stderr)
            return 130

    return wrapper


class OneLineArgumentParser(argparse.ArgumentParser):
    """argparse, but a usage error is one line (naming the option) and exit code 2."""

    def error(self, message: str):  # noqa: D401 - argparse API
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message} (see --help)\n")

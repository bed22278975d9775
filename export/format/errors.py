"""User-facing errors and the writers' one rule: nothing half-written, mode from the umask.

Every CLI turns a `UserError` into one line on stderr and exit code 2 (`cli_entry`); every output
is written through `atomic_path` (a temporary file beside the target, renamed on success).
"""

from __future__ import annotations

import contextlib
import fnmatch
import functools
import json
import os
import shutil
import sys
import tempfile
from pathlib import Path
from typing import Callable, Iterator, Sequence

EXIT_USAGE = 2
EXIT_INTERRUPT = 130  # 128 + SIGINT, what a shell reports for Ctrl-C


class UserError(Exception):
    """A problem with the user's input: printed as one line, exit code 2, no traceback."""


def _umask() -> int:
    mask = os.umask(0)  # the only way to read it; restored at once
    os.umask(mask)
    return mask


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside `path`; rename it onto `path` only if the block succeeds.

    Nothing half-written is ever left at `path`. The temporary keeps the suffix so that
    writers that choose a format by extension (Pillow, matplotlib, numpy) still work. The file
    gets the mode the umask gives a new file (0644 under umask 022), not mkstemp's 0600.
    """
    path = Path(path)
    if path.is_dir():
        raise UserError(f"{path}: is a folder; give a file name")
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
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, path)
    except OSError as error:  # a full disk, a vanished folder, the final rename
        raise UserError(f"{path}: cannot write ({error.strerror or error})") from None
    finally:
        if tmp.exists():
            tmp.unlink()


PARTIAL = ".partial."
"""How atomic_folder's temporaries are named: `path/.partial.XXXX` in an existing folder,
`.<name>.partial.XXXX` beside a new one."""


@contextlib.contextmanager
def atomic_folder(path: str | os.PathLike, stale: str | Sequence[str] = ()) -> Iterator[Path]:
    """Yield a temporary folder; when the block succeeds its files move into `path` (created
    if needed; files of the same name are replaced), otherwise it is removed: a render of many
    views that fails midway (a full disk) leaves neither a half-filled folder nor a changed
    earlier one. Moves are renames on one file system.

    stale: glob patterns (fnmatch) of the file names the command writes, e.g. "view_*.png".
    On success the files in `path` that match one and that this run did not write are
    removed, so that 48 frames rendered into a folder holding 96 leave exactly 48; files
    that match none are kept.

    The temporary is made inside `path` when it exists (so a writable folder under a
    read-only one takes output), else beside it. Temporaries of that name left by a killed
    run are removed first: one writer per folder at a time (a second one writing into the
    same folder at once is not supported: its temporary would be swept).
    """
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise UserError(f"{path}: is a file; give a folder")
    patterns = (stale,) if isinstance(stale, str) else tuple(stale)
    parent = path.parent if str(path.parent) else Path(".")
    _sweep(parent, f".{path.name}{PARTIAL}")
    if path.is_dir():
        where, prefix = path, PARTIAL
        _sweep(where, prefix)
    else:
        where, prefix = ensure_dir(parent), f".{path.name}{PARTIAL}"
    try:
        tmp = Path(tempfile.mkdtemp(prefix=prefix, dir=where))
    except OSError as error:
        raise UserError(f"{path}: cannot write here ({error.strerror})") from None
    try:
        yield tmp
        ensure_dir(path)
        written = set()
        for item in sorted(tmp.iterdir()):
            os.replace(item, path / item.name)
            written.add(item.name)
        for old in sorted(path.iterdir()):
            if (old.name not in written and old.is_file() and not old.is_symlink()
                    and any(fnmatch.fnmatchcase(old.name, p) for p in patterns)):
                old.unlink()
    except OSError as error:
        raise UserError(f"{path}: cannot write ({error.strerror or error})") from None
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _sweep(folder: Path, prefix: str) -> None:
    """Remove the temporary folders named `prefix`... in `folder` (a killed run's)."""
    with contextlib.suppress(OSError):
        for entry in folder.iterdir():
            if entry.name.startswith(prefix) and entry.is_dir() and not entry.is_symlink():
                shutil.rmtree(entry, ignore_errors=True)


def check_writable(path: str | os.PathLike) -> Path:
    """Before long work (a render of many views, a bake): the UserError `atomic_path` would
    raise at the end, raised now. Checks that `path` is no folder and that its folder exists
    and takes new files; writes nothing."""
    path = Path(path)
    if path.is_dir():
        raise UserError(f"{path}: is a folder; give a file name")
    folder = path.parent if str(path.parent) else Path(".")
    if folder.exists() and not folder.is_dir():
        raise UserError(f"{path}: cannot write here ({folder} is a file)")
    if not folder.is_dir():
        raise UserError(f"{path}: output folder {folder} does not exist")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise UserError(f"{path}: cannot write here (Permission denied)")
    return path


def check_folder_writable(path: str | os.PathLike) -> Path:
    """Before long work whose outputs go to the folder `path` (made later, with `ensure_dir`):
    the UserError that would come at the end, raised now. Checks that the nearest existing
    folder on the way is a folder and takes new files; creates and writes nothing."""
    path = Path(path)
    existing = path
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent
    if not existing.is_dir():
        raise UserError(f"{path}: cannot create output folder ({existing} is a file)")
    if not os.access(existing, os.W_OK | os.X_OK):
        raise UserError(f"{path}: cannot create output folder here (Permission denied)")
    return path


def available_memory() -> int | None:
    """Bytes of memory a new allocation can get now (MemAvailable of /proc/meminfo, else free
    pages), or None where neither can be read."""
    try:
        with open("/proc/meminfo", encoding="ascii") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, AttributeError):
        return None


def check_memory(needed: int, what: str, remedy: str = "ask for less") -> None:
    """Refuse work up front whose estimated peak memory (`needed` bytes) exceeds what is
    available, instead of a MemoryError (or the OOM killer) after minutes. what: the request,
    named as the user gave it (e.g. "--width 100000: a 100000×100000 frame"); remedy: what
    to do instead, the options that make it smaller."""
    available = available_memory()
    if available is not None and needed > available:
        raise UserError(f"{what} needs about {needed / 2**30:.3g} GiB of memory, "
                        f"{available / 2**30:.3g} GiB are available; {remedy}")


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


def read_json(path: str | os.PathLike, what: str, kind: type | None = dict):
    """The JSON document in `path`, which must be a `kind` (dict, list, or None: anything); one
    UserError naming the file otherwise. what: what the file is ("a camera path"), for the
    messages."""
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise UserError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise UserError(f"{path}: is a folder; {what} is a JSON file") from None
    except OSError as error:
        raise UserError(f"{path}: cannot read ({error.strerror})") from None
    except UnicodeDecodeError:
        raise UserError(f"{path}: not a text file ({what} is JSON)") from None
    except json.JSONDecodeError as error:
        raise UserError(f"{path}: not JSON ({error.msg}, line {error.lineno})") from None
    if kind is not None and not isinstance(data, kind):
        shape = {dict: "object", list: "list"}[kind]
        raise UserError(f"{path}: {what} is a JSON {shape}, got {type(data).__name__}")
    return data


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
            return EXIT_INTERRUPT

    return wrapper

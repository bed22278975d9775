"""export/format/errors.py: atomic writes (nothing half-written, mode from the umask) and the CLI
entry wrapper."""

import os
import stat
from pathlib import Path

import pytest

from export.format.errors import (EXIT_USAGE, UserError, atomic_folder, atomic_path, check_memory,
                                  check_writable, cli_entry, ensure_dir)


@pytest.mark.parametrize("umask, mode", [(0o022, 0o644), (0o077, 0o600), (0o002, 0o664)])
def test_outputs_get_the_mode_the_umask_gives(tmp_path, umask, mode):
    old = os.umask(umask)
    try:
        with atomic_path(tmp_path / "out.bin") as tmp:
            tmp.write_bytes(b"x")
    finally:
        os.umask(old)
    assert stat.S_IMODE((tmp_path / "out.bin").stat().st_mode) == mode


def test_a_failed_write_leaves_the_earlier_file_and_no_temporary(tmp_path):
    target = tmp_path / "model.onnx"
    target.write_bytes(b"earlier")
    with pytest.raises(RuntimeError):
        with atomic_path(target) as tmp:
            tmp.write_bytes(b"half")
            raise RuntimeError("writer failed")
    assert target.read_bytes() == b"earlier"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model.onnx"]


def test_an_os_error_while_writing_is_one_user_error(tmp_path):
    """A full disk (ENOSPC) in the writer becomes a one-line UserError naming the file."""
    with pytest.raises(UserError, match=r"out.npz: cannot write \(No space left on device\)"):
        with atomic_path(tmp_path / "out.npz"):
            raise OSError(28, "No space left on device")
    assert list(tmp_path.iterdir()) == []


def test_a_folder_or_a_missing_folder_is_refused_before_writing(tmp_path):
    (tmp_path / "isdir.png").mkdir()
    with pytest.raises(UserError, match="isdir.png: is a folder"):
        with atomic_path(tmp_path / "isdir.png"):
            pass
    with pytest.raises(UserError, match="does not exist"):
        with atomic_path(tmp_path / "absent" / "x.png"):
            pass


def test_ensure_dir_creates_and_refuses_a_file(tmp_path):
    assert ensure_dir(tmp_path / "a" / "b").is_dir()
    (tmp_path / "file").write_text("")
    with pytest.raises(UserError, match="cannot create output folder"):
        ensure_dir(tmp_path / "file" / "sub")


def test_cli_entry_turns_user_errors_into_exit_2_and_interrupts_into_130(capsys):
    @cli_entry
    def bad():
        raise UserError("data.npz: broken")

    @cli_entry
    def interrupted():
        raise KeyboardInterrupt

    assert bad() == EXIT_USAGE
    assert capsys.readouterr().err.endswith("error: data.npz: broken\n")
    assert interrupted() == 130


def test_check_writable_refuses_what_atomic_path_would_and_writes_nothing(tmp_path,
                                                                         monkeypatch):
    assert check_writable(tmp_path / "new.png") == tmp_path / "new.png"
    (tmp_path / "folder.png").mkdir()
    (tmp_path / "file").write_text("")
    for path, fragment in ((tmp_path / "folder.png", "is a folder"),
                           (tmp_path / "absent" / "x.png", "does not exist"),
                           (tmp_path / "file" / "x.png", "cannot write here")):
        with pytest.raises(UserError, match=fragment):
            check_writable(path)
    monkeypatch.setattr(os, "access", lambda *a: False)  # a read-only folder, as root sees it
    with pytest.raises(UserError, match="Permission denied"):
        check_writable(tmp_path / "new.png")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file", "folder.png"]


def test_check_memory_refuses_more_than_is_available(monkeypatch):
    import export.format.errors as errors

    monkeypatch.setattr(errors, "available_memory", lambda: 2**30)
    check_memory(2**29, "half")
    with pytest.raises(UserError, match=r"--width 9: .* 2 GiB of memory, 1 GiB are available"):
        check_memory(2**31, "--width 9: a frame")
    monkeypatch.setattr(errors, "available_memory", lambda: None)  # unknown: not refused
    check_memory(2**60, "anything")


def test_atomic_folder_adds_its_files_only_when_the_block_succeeds(tmp_path):
    out = tmp_path / "views"
    out.mkdir()
    (out / "view_000.png").write_bytes(b"earlier")
    (out / "notes.txt").write_bytes(b"kept")
    with pytest.raises(UserError, match="views: cannot write"):
        with atomic_folder(out) as folder:
            (folder / "view_000.png").write_bytes(b"new")
            raise OSError(28, "No space left on device")
    assert (out / "view_000.png").read_bytes() == b"earlier"  # the earlier output untouched
    assert sorted(os.listdir(tmp_path)) == ["views"]  # no temporary folder left
    with atomic_folder(out) as folder:
        (folder / "view_000.png").write_bytes(b"new")
        (folder / "view_001.png").write_bytes(b"new")
    assert sorted(os.listdir(out)) == ["notes.txt", "view_000.png", "view_001.png"]
    assert (out / "view_000.png").read_bytes() == b"new"
    assert sorted(os.listdir(tmp_path)) == ["views"]


def test_atomic_folder_makes_nothing_when_the_block_fails(tmp_path):
    with pytest.raises(RuntimeError):
        with atomic_folder(tmp_path / "new" / "views"):
            raise RuntimeError("inference failed")
    assert sorted(os.listdir(tmp_path / "new")) == []
    (tmp_path / "file").write_bytes(b"x")
    with pytest.raises(UserError, match="is a file"):
        with atomic_folder(tmp_path / "file"):
            pass


def test_atomic_folder_removes_its_own_stale_files_and_keeps_the_rest(tmp_path):
    """48 frames into a folder of 96 from an earlier run leave exactly 48 (a %05d assembly
    would pick up the old ones): files matching `stale` that this run did not write go."""
    out = tmp_path / "frames"
    out.mkdir()
    for i in range(4):
        (out / f"view_{i:03d}.png").write_bytes(b"earlier")
    (out / "notes.txt").write_bytes(b"kept")
    with pytest.raises(RuntimeError):  # a failed run removes nothing
        with atomic_folder(out, stale="view_*.png") as folder:
            (folder / "view_000.png").write_bytes(b"new")
            raise RuntimeError("inference failed")
    assert len(os.listdir(out)) == 5
    with atomic_folder(out, stale=["view_*.png", "other_*.png"]) as folder:
        (folder / "view_000.png").write_bytes(b"new")
        (folder / "view_001.png").write_bytes(b"new")
    assert sorted(os.listdir(out)) == ["notes.txt", "view_000.png", "view_001.png"]
    assert (out / "view_001.png").read_bytes() == b"new"


def test_atomic_folder_writes_into_a_writable_folder_under_a_read_only_one(tmp_path,
                                                                          monkeypatch):
    """`--out existing/` needs only `existing` writable: the temporary is made inside it."""
    out = tmp_path / "views"
    out.mkdir()
    real_access = os.access
    # tmp_path read-only, as root sees it (mode 0o500 stops no write for root)
    monkeypatch.setattr(os, "access", lambda p, mode: Path(p) != tmp_path
                        and real_access(p, mode))
    with atomic_folder(out) as folder:
        assert folder.parent == out
        (folder / "view_000.png").write_bytes(b"new")
    assert sorted(os.listdir(out)) == ["view_000.png"]
    assert sorted(os.listdir(tmp_path)) == ["views"]


def test_atomic_folder_sweeps_the_temporaries_a_killed_run_left(tmp_path):
    """A SIGKILL mid-render leaves its temporary (inside the folder, or beside a new one):
    the next run into the same folder removes it."""
    out = tmp_path / "views"
    out.mkdir()
    (out / ".partial.abc123").mkdir()
    (out / ".partial.abc123" / "view_000.png").write_bytes(b"killed")
    (tmp_path / ".views.partial.xyz").mkdir()
    (tmp_path / ".views.partial.xyz" / "view_000.png").write_bytes(b"killed")
    (out / ".partially-mine").write_bytes(b"kept")  # not a temporary's name: kept
    with atomic_folder(out) as folder:
        (folder / "view_000.png").write_bytes(b"new")
    assert sorted(os.listdir(out)) == [".partially-mine", "view_000.png"]
    assert sorted(os.listdir(tmp_path)) == ["views"]

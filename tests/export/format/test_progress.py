"""export/format/progress.py: a bar in a log is one line per redraw, at most every
LOG_INTERVAL seconds, not a carriage-return flood."""

import io

from export.format import progress
from export.format.progress import progress_bar


def test_a_log_gets_lines_not_carriage_returns(monkeypatch):
    monkeypatch.setattr(progress, "LOG_INTERVAL", 0.0)  # every update prints
    log = io.StringIO()
    bar = progress_bar(total=5, desc="nerf fast", unit="it", file=log)
    for _ in range(5):
        bar.update(1)
    bar.close()
    text = log.getvalue()
    assert "\r" not in text
    lines = text.splitlines()
    assert len(lines) >= 5 and all(line.startswith("nerf fast") for line in lines), lines
    assert "5/5" in lines[-1]


def test_a_log_is_not_written_many_times_a_second():
    log = io.StringIO()
    bar = progress_bar(total=10_000, desc="x", file=log)
    for _ in range(10_000):
        bar.update(1)
    bar.close()
    assert len(log.getvalue().splitlines()) <= 3  # the first, perhaps one more, and the last


def test_disable_none_means_no_bar_in_a_log():
    log = io.StringIO()
    for _ in progress_bar(range(3), desc="views", disable=None, file=log):
        pass
    assert log.getvalue() == ""

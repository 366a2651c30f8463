"""cosim.progress: the closed-loop callback counts steps; --quiet and $COSIM_QUIET silence it."""
from __future__ import annotations

import os
import sys

from cosim.progress import QUIET_ENV, closed_loop_progress, is_quiet, quiet_env


def test_callback_counts_steps(capsys, monkeypatch):
    monkeypatch.delenv(QUIET_ENV, raising=False)
    monkeypatch.setattr(sys.stderr, "isatty", lambda: True)  # capsys' stderr stands in for a terminal
    with closed_loop_progress("loop") as progress:
        for k in range(5):
            progress(k + 1, 5)
        assert (progress.bar.n, progress.bar.total) == (5, 5)
    assert "loop" in capsys.readouterr().err


def test_no_terminal_no_bar(capsys, monkeypatch):
    monkeypatch.delenv(QUIET_ENV, raising=False)
    monkeypatch.setattr(sys.stderr, "isatty", lambda: False)  # a log file or a pipe
    with closed_loop_progress("loop") as progress:
        progress(1, 2)
        progress(2, 2)
    assert capsys.readouterr().err == ""


def test_quiet_disables_output(capsys, monkeypatch):
    monkeypatch.delenv(QUIET_ENV, raising=False)
    monkeypatch.setattr(sys.stderr, "isatty", lambda: True)
    with closed_loop_progress("loop", quiet=True) as progress:
        progress(1, 2)
        progress(2, 2)
    with quiet_env():  # what `cosim --quiet ...` does around its command
        assert os.environ[QUIET_ENV] == "1" and is_quiet()
        with closed_loop_progress("loop") as progress:
            progress(1, 1)
    assert QUIET_ENV not in os.environ and not is_quiet()
    assert capsys.readouterr().err == ""

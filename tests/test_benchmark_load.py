"""benchmarks/cpu_load.py: the --load processes run while the benchmark does and are gone after it, error or not."""
from __future__ import annotations

import os
import time

import pytest

from benchmarks.cpu_load import cpu_load


def alive(pid: int) -> bool:
    """The process exists and is not a zombie."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(") ")[-1][0] != "Z"
    except FileNotFoundError:
        return False


def busy_seconds(pid: int) -> float:
    """User CPU seconds the process has used (utime of /proc/PID/stat)."""
    with open(f"/proc/{pid}/stat") as f:
        return int(f.read().split(") ")[-1].split()[11]) / os.sysconf("SC_CLK_TCK")


def test_the_processes_spin_during_the_block_and_are_stopped_after_it():
    with cpu_load(2) as load:
        assert load["processes"] == 2 and len(load["pids"]) == 2 and len(load["loadavg_start"]) == 3
        deadline = time.monotonic() + 30.0  # a shared machine gives each child a fraction of a core
        while time.monotonic() < deadline and min(busy_seconds(p) for p in load["pids"]) < 0.2:
            time.sleep(0.1)
        assert all(alive(p) for p in load["pids"])
        assert all(busy_seconds(p) >= 0.2 for p in load["pids"])  # CPU-bound, not sleeping
    assert not any(alive(p) for p in load["pids"])


def test_an_error_in_the_block_stops_them_too():
    with pytest.raises(KeyboardInterrupt):
        with cpu_load(1) as load:
            raise KeyboardInterrupt  # as Ctrl-C would
    assert not alive(load["pids"][0])


@pytest.mark.parametrize("bad", [-1, 1.5, True])
def test_a_bad_count_is_named(bad):
    with pytest.raises(ValueError, match=f"--load {bad!r}"):
        with cpu_load(bad):
            pass

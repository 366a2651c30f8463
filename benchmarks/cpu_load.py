"""CPU-bound companion processes for a benchmark (`--load N`): its figures taken with other cores busy too.

A plant computer is never idle (issue 31): N child processes spin in pure Python while the benchmark runs and are
stopped when it ends, on an error and on Ctrl-C as well; each also ends on its own once its parent is gone (a
SIGKILL of the benchmark cannot leave it spinning).
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
from contextlib import contextmanager
from typing import Iterator

# spin until the parent (argv[1]) is gone; the check every 10^6 iterations costs nothing measurable
SPIN = ("import os, sys\nparent = int(sys.argv[1])\nwhile os.getppid() == parent:\n"
        "    for _ in range(1_000_000):\n        pass\n")
STOP_TIMEOUT_S = 5.0  # after SIGTERM, a child is killed if it has not ended by then


def loadavg() -> list[float]:
    """The machine's 1, 5 and 15 minute load averages (what `uptime` shows)."""
    return [round(v, 2) for v in os.getloadavg()]


@contextmanager
def cpu_load(n: int) -> Iterator[dict]:
    """N spinning child processes for the duration of the block; yields the record for the benchmark's JSON
    ({"processes": n, "pids", "loadavg_start"}; the caller may add "loadavg_end" before the block ends).

    SIGTERM to the benchmark is turned into SystemExit while the block runs, so the children are stopped then too
    (one that arrives inside an IPOPT solve surfaces first as that solve's NonIpopt_Exception_Thrown: casadi catches
    it in the iteration callback; the run then ends with the controller's error, its children stopped all the same).
    """
    if isinstance(n, bool) or not isinstance(n, int) or n < 0:
        raise ValueError(f"--load {n!r}: the number of CPU-bound processes to start, an integer >= 0")
    record: dict = {"processes": n, "pids": [], "loadavg_start": loadavg()}
    children: list[subprocess.Popen] = []
    previous = signal.signal(signal.SIGTERM, _exit_on_sigterm)
    try:
        for _ in range(n):
            children.append(subprocess.Popen([sys.executable, "-c", SPIN, str(os.getpid())],
                                             stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL))
            record["pids"].append(children[-1].pid)
        yield record
    finally:
        _stop(children)
        signal.signal(signal.SIGTERM, previous)


def _exit_on_sigterm(signum: int, frame: object) -> None:
    """SIGTERM as SystemExit(143), so `finally` blocks (the children's stop) run."""
    raise SystemExit(128 + signum)


def _stop(children: list[subprocess.Popen]) -> None:
    """SIGTERM each child, then SIGKILL the ones still running after STOP_TIMEOUT_S."""
    for child in children:
        if child.poll() is None:
            child.terminate()
    for child in children:
        try:
            child.wait(timeout=STOP_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            child.kill()
            child.wait()

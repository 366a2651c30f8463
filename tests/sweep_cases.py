"""Case functions for the sweep tests (importable by worker processes)."""
from __future__ import annotations

import os
import signal

import numpy as np


def noisy_sum(n: int, seed: int) -> dict:
    """A seeded computation: identical numbers wherever it runs."""
    return {"value": float(np.random.default_rng(seed).normal(size=n).sum()), "pid": os.getpid()}


def crash(n: int, seed: int) -> dict:
    """Dies like a native fault would (SIGSEGV), taking its worker process with it."""
    os.kill(os.getpid(), signal.SIGSEGV)
    return {}


def fail(n: int, seed: int) -> dict:
    raise ValueError(f"case n={n} is invalid")


def isolated_fmu_run(fmu: str, crash_time: float, stop: int) -> dict:
    """Step the crash FMU (tests/fmu_sources/fmi2_cs_crash.c) in an IsolatedPlant to t = stop, 1 s at a time."""
    from cosim.plants.isolated import IsolatedPlant
    with IsolatedPlant(fmu, start_values={"crash_time": crash_time}) as plant:
        for t in range(1, stop + 1):
            plant.advance(float(t))
        return {"x": float(plant.get_outputs()[0]), "pid": os.getpid()}


def slow_sum(n: int, seed: int, seconds: float) -> dict:
    """noisy_sum that takes `seconds`: long enough to kill a sweep in the middle."""
    import time
    time.sleep(seconds)
    return {"value": float(np.random.default_rng(seed).normal(size=n).sum())}


def crash_once(marker: str) -> dict:
    """Killed by SIGKILL (as by the OOM killer) the first time, while `marker` does not exist; then completes."""
    from pathlib import Path
    if not Path(marker).exists():
        Path(marker).touch()
        os.kill(os.getpid(), signal.SIGKILL)
    return {"pid": os.getpid()}


def fail_once(marker: str) -> dict:
    """Raises the first time, while `marker` does not exist; then completes."""
    from pathlib import Path
    if not Path(marker).exists():
        Path(marker).touch()
        raise RuntimeError("first attempt fails")
    return {"pid": os.getpid()}


def exits(code: int) -> dict:
    """Calls sys.exit, as a careless script might."""
    import sys
    sys.exit(code)


def fail_midway(steps: int) -> dict:
    """Fails after `steps` steps of work, carrying what it had done (kept in the failed record's "partial")."""
    error = RuntimeError(f"the plant failed after {steps} steps")
    error.partial = {"steps_completed": steps, "values": list(range(steps))}
    raise error

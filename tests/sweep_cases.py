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

"""Case functions for tests/test_hostile_round3.py (importable by sweep workers): cases that leave processes and
temporary folders behind unless the sweep ends them, ignore SIGTERM, or return what a case must not."""
from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from cosim.tempdirs import WorkDir


def lingering(seconds: float, marks: str, ignore_term: bool = False) -> dict:
    """Starts a child process it never ends (as a careless case would) and a cosim.tempdirs folder it removes in
    `finally`, writes 'worker_pid child_pid folder' to a file in `marks`, then sleeps `seconds`.

    ignore_term: ignore SIGTERM as well, so that only SIGKILL ends it (its folder then stays until an orphan sweep).
    """
    if ignore_term:
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
    child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(300)"])
    work = WorkDir(prefix="hostile-case-")
    try:
        Path(marks, f"{seconds}-{os.getpid()}.pids").write_text(f"{os.getpid()} {child.pid} {work.path}")
        time.sleep(seconds)
        return {"slept": seconds}
    finally:
        work.remove()


def returns(kind: str) -> object:
    """Returns a result of the `kind` asked for: some are the documented mapping, some are not."""
    return {"list": [1, 2],
            "int_key": {"ok": 1, 7: "seven"},
            "set_value": {"ok": 1, "cost": {1, 2}},
            "nested": {"stats": {"steps": [1, 2, object()]}},
            "numpy": {"cost": np.float32(1.5), "n": np.int64(3), "flag": np.bool_(True), "q": np.arange(3.0)},
            "nonfinite": {"cost": math.nan, "path": [1.0, math.inf, -math.inf], "fine": 2.5}}[kind]

"""Running `cosim` as a user runs it, for the hostile-input tests: a child process (`python -m cosim`) whose
temporary folders are under a folder of the test's own (to see what is left), and what its output must be."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def env(tmp: Path) -> dict[str, str]:
    """A user's environment with this checkout first on the path and the temporary folders under `tmp`."""
    tmp.mkdir(exist_ok=True)
    return {**os.environ, "PYTHONPATH": str(ROOT), "TMPDIR": str(tmp)}


def cosim(*args: str | Path, tmp: Path, cwd: Path, timeout: float = 300) -> subprocess.CompletedProcess:
    """`python -m cosim ARGS` run in `cwd` (created), its temporary folders under `tmp`; output captured."""
    cwd.mkdir(exist_ok=True)
    return subprocess.run([sys.executable, "-m", "cosim", *map(str, args)], capture_output=True, text=True,
                          timeout=timeout, cwd=cwd, env=env(tmp))


def start(*args: str | Path, tmp: Path, cwd: Path, **popen: object) -> subprocess.Popen:
    """`python -m cosim ARGS` started in `cwd` (created), its temporary folders under `tmp`, stderr piped as text
    (`popen`: more subprocess.Popen options, e.g. start_new_session=True to signal it as a terminal would)."""
    cwd.mkdir(exist_ok=True)
    return subprocess.Popen([sys.executable, "-m", "cosim", *map(str, args)], stderr=subprocess.PIPE, text=True,
                            cwd=cwd, env=env(tmp), **popen)


def one_line(stderr: str, *needles: str) -> None:
    """`stderr` is one line, no traceback, and holds every needle."""
    assert stderr.count("\n") == 1 and "Traceback" not in stderr, stderr
    for needle in needles:
        assert needle in stderr, stderr


def strict_json(text: str) -> object:
    """json.loads that refuses NaN and infinities (which Python's json reads and writes by default)."""
    def refuse(name: str) -> None:
        raise ValueError(f"{name} is not JSON")
    return json.loads(text, parse_constant=refuse)

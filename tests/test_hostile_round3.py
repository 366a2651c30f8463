"""Hostile input, round 3 (issue 32), run as a user would: interrupted and timed-out sweeps, malformed grids and
case results, NaN in summaries, odd files for `cosim plot`, input files that are not UTF-8, formula-like names.

Each is exit 2 (bad input) or 1 (a failed run) with one line on stderr naming the culprit, no traceback, nothing
written outside --out, no process or temporary folder left, every finished case or row kept."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

import cosim.pool as pool
from cosim.errors import OptionError
from cosim.sweep import Case, grid, parse_grid, run_sweep

ROOT = Path(__file__).resolve().parents[1]


def env(tmp: Path) -> dict[str, str]:
    """The environment of a user's `cosim` with its temporary folders under `tmp` (to see what is left)."""
    tmp.mkdir(exist_ok=True)
    return {**os.environ, "PYTHONPATH": str(ROOT), "TMPDIR": str(tmp)}


def cosim(*args: str | Path, tmp: Path, cwd: Path, timeout: float = 300) -> subprocess.CompletedProcess:
    cwd.mkdir(exist_ok=True)
    return subprocess.run([sys.executable, "-m", "cosim", *map(str, args)], capture_output=True, text=True,
                          timeout=timeout, cwd=cwd, env=env(tmp))


def one_line(stderr: str, *needles: str) -> None:
    assert stderr.count("\n") == 1 and "Traceback" not in stderr, stderr
    for needle in needles:
        assert needle in stderr, stderr


def gone(pid: int) -> bool:
    """The process has ended (a zombie nobody reaps counts as ended: it runs no more)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] == "Z"
    except FileNotFoundError:
        return True


def marked_pids(marks: Path) -> list[tuple[int, int, Path]]:
    rows = [p.read_text().split() for p in marks.glob("*.pids")]
    return [(int(w), int(c), Path(f)) for w, c, f in rows]


def wait_for(condition, timeout: float = 120.0) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, "timed out waiting"
        time.sleep(0.05)


# -- 1. sweeps stopped by a signal, and cases over their time ------------------------------------------------

@pytest.mark.parametrize("sig, to_group", [(signal.SIGTERM, False), (signal.SIGINT, True)],
                         ids=["SIGTERM", "ctrl-c"])
def test_a_stopped_sweep_ends_its_workers_and_keeps_finished_cases(tmp_path: Path, sig: int,
                                                                   to_group: bool) -> None:
    """SIGTERM to the sweep, or Ctrl-C (SIGINT to the terminal's process group): one signal ends every worker and
    what its case started, within the grace; the finished case stays stored; exit 1, one line naming the signal."""
    out, marks, tmp, cwd = tmp_path / "out", tmp_path / "marks", tmp_path / "tmp", tmp_path / "cwd"
    marks.mkdir()
    cwd.mkdir()
    proc = subprocess.Popen([sys.executable, "-m", "cosim", "--quiet", "sweep", "tests.hostile_cases:lingering",
                             "--grid", "seconds=0,300,301", "--grid", f"marks={marks}", "--workers", "3",
                             "--out", str(out)], stderr=subprocess.PIPE, text=True, cwd=cwd, env=env(tmp),
                            start_new_session=True)
    wait_for(lambda: len(marked_pids(marks)) == 3 and len(list((out / "cases").glob("*.json"))) == 1)
    pids = marked_pids(marks)
    t0 = time.monotonic()
    os.killpg(proc.pid, sig) if to_group else proc.send_signal(sig)
    _, stderr = proc.communicate(timeout=60)
    assert time.monotonic() - t0 < pool.END_GRACE + 30
    assert proc.returncode == 1, stderr
    one_line(stderr, f"cosim sweep: error: stopped by {signal.Signals(sig).name}: 1 of 3 cases finished, kept in "
                     f"{out / 'cases'}", "the other 2")
    for worker, child, _ in pids:
        assert gone(worker) and gone(child), (worker, child)
    stored = [json.loads(p.read_text()) for p in (out / "cases").glob("*.json")]
    assert [(r["status"], r["result"]) for r in stored] == [("completed", {"slept": 0})]
    assert sorted(p.name for p in out.iterdir()) == [".sweep.lock", "cases"]
    assert list(tmp.iterdir()) == [] and list(cwd.iterdir()) == []


def test_case_timeout_fails_the_case_and_the_sweep_goes_on(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A case over case_timeout is ended (SIGTERM; SIGKILL after the grace if it ignores that) and recorded as
    failed, "timed out after S s"; the cases queued behind it run; no process or temporary folder is left."""
    marks, tmp = tmp_path / "marks", tmp_path / "tmp"
    marks.mkdir()
    tmp.mkdir()
    monkeypatch.setenv("TMPDIR", str(tmp))
    monkeypatch.setattr(tempfile, "tempdir", None)  # the sweep process looks for orphaned folders there too
    monkeypatch.setattr(pool, "END_GRACE", 1.0)
    cases = [Case("tests.hostile_cases:lingering", {"seconds": s, "marks": str(marks), "ignore_term": ignore})
             for s, ignore in ((300, False), (301, True), (0.1, False), (0.2, False))]
    t0 = time.monotonic()
    records = run_sweep(cases, tmp_path / "out", workers=2, case_timeout=3)
    elapsed = time.monotonic() - t0
    assert 3 <= elapsed < 60
    status = [(records[c.case_id]["status"], records[c.case_id].get("error")) for c in cases]
    assert status == [("failed", "timed out after 3 s")] * 2 + [("completed", None)] * 2
    assert 3 <= records[cases[0].case_id]["wall_time"] < 3 + 30
    for worker, child, folder in marked_pids(marks):
        assert gone(worker) and gone(child) and not folder.exists(), (worker, child, folder)
    assert list(tmp.iterdir()) == []
    again = run_sweep(cases, tmp_path / "out", workers=2, case_timeout=3)  # failed cases are kept, not rerun
    assert again == records


@pytest.mark.parametrize("timeout, workers, needle", [
    (0, 1, "case_timeout=0 (cosim sweep --case-timeout); it must be a positive finite number"),
    (float("inf"), 1, "case_timeout=inf"),
    (True, 1, "case_timeout=True"),
    (5, 0, "case_timeout cannot end a case run serially in this process (workers=0)"),
])
def test_case_timeout_refused_where_it_cannot_work(tmp_path: Path, timeout, workers: int, needle: str) -> None:
    with pytest.raises(OptionError) as e:
        run_sweep([Case("tests.hostile_cases:returns", {"kind": "list"})], tmp_path, workers=workers,
                  case_timeout=timeout)
    assert needle in str(e.value)
    assert not (tmp_path / "cases").exists()

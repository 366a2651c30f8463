"""Sweeps used wrongly or unluckily: bad worker counts and folders, huge grids, damaged records, an absent Dask
scheduler, two sweeps on one folder, workers killed by a signal. Each is a one-line refusal or is recovered."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from cosim.errors import OptionError
from cosim.sweep import Case, SweepWarning, folder_lock, grid, run_sweep, write_summary


def cosim(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "cosim", *args], capture_output=True, text=True, timeout=timeout)


def one_line(out: subprocess.CompletedProcess, code: int, *needles: str) -> None:
    assert out.returncode == code, out.stderr
    assert out.stderr.count("\n") == 1 and "Traceback" not in out.stderr, out.stderr
    for needle in needles:
        assert needle in out.stderr, out.stderr


def test_worker_count_must_be_at_least_one(tmp_path: Path) -> None:
    with pytest.raises(OptionError, match=r"workers=-1; it must be an integer >= 1 \(0: serially"):
        run_sweep(grid("tests.sweep_cases:noisy_sum", n=[1], seed=[0]), tmp_path, workers=-1)
    t0 = time.monotonic()
    one_line(cosim("sweep", "tests.sweep_cases:noisy_sum", "--grid", "n=1", "--grid", "seed=0", "--workers", "-1",
                   "--out", str(tmp_path / "s")), 2, "--workers", "must be >= 0")
    assert time.monotonic() - t0 < 60 and not (tmp_path / "s").exists()


def test_out_must_be_a_directory(tmp_path: Path) -> None:
    target = tmp_path / "a_file"
    target.write_text("mine")
    one_line(cosim("sweep", "tests.sweep_cases:noisy_sum", "--grid", "n=1", "--grid", "seed=0",
                   "--out", str(target)), 2, f"--out '{target}' is a file; it must be a folder")
    assert target.read_text() == "mine"
    with pytest.raises(OptionError, match=f"sweep folder '{target}' is a file"):
        run_sweep([], target)


def test_huge_grid_refused_before_it_is_made(tmp_path: Path) -> None:
    """300 x 300 x 300 = 27 million cases (8 GB as a list): refused at once, the limit named."""
    axis = [str(v) for v in range(300)]
    with pytest.raises(OptionError, match=r"the grid has 27000000 cases \(300 a x 300 b x 300 c\), more than the "
                                          r"limit of 100000"):
        grid("tests.sweep_cases:noisy_sum", a=axis, b=axis, c=axis)
    values = ",".join(axis)
    t0 = time.monotonic()
    out = cosim("sweep", "tests.sweep_cases:noisy_sum", "--grid", f"a={values}", "--grid", f"b={values}",
                "--grid", f"c={values}", "--out", str(tmp_path / "s"))
    one_line(out, 2, "27000000 cases", "--max-cases")
    assert time.monotonic() - t0 < 60
    assert len(grid("tests.sweep_cases:noisy_sum", max_cases=4, n=[1, 2], seed=[0, 1])) == 4
    with pytest.raises(OptionError, match="more than 3 cases"):
        run_sweep((Case("tests.sweep_cases:noisy_sum", {"n": n, "seed": 0}) for n in range(10 ** 9)), tmp_path,
                  workers=0, max_cases=3)


@pytest.mark.parametrize("content, problem", [("{}", "status None is not one of completed, failed, crashed"),
                                              ("[1, 2]", "a JSON list, not a case record"),
                                              ('{"status": "completed"', "not JSON"),
                                              ('{"status": "completed", "case_id": "x"}', "case_id 'x' is not")])
def test_malformed_record_is_named_and_rerun(tmp_path: Path, content: str, problem: str) -> None:
    cases = grid("tests.sweep_cases:noisy_sum", n=[3], seed=[0, 1])
    first = run_sweep(cases, tmp_path, workers=0)
    damaged = tmp_path / "cases" / f"{cases[0].case_id}.json"
    damaged.write_text(content)
    seen: list[str] = []
    with pytest.warns(SweepWarning, match=rf"case record {damaged}: .*{problem}.*; the case is run again"):
        again = run_sweep(cases, tmp_path, workers=0, progress=lambda d, t, r: seen.append(r["case_id"]))
    assert seen == [cases[0].case_id]
    assert again[cases[0].case_id]["result"]["value"] == first[cases[0].case_id]["result"]["value"]
    assert json.loads(damaged.read_text())["status"] == "completed"


def test_dask_address_that_nothing_answers(tmp_path: Path) -> None:
    pytest.importorskip("dask.distributed", reason="the dask extra is not installed")
    t0 = time.monotonic()
    out = cosim("sweep", "tests.sweep_cases:noisy_sum", "--grid", "n=1", "--grid", "seed=0",
                "--dask", "tcp://127.0.0.1:9", "--dask-timeout", "1", "--out", str(tmp_path / "s"))
    one_line(out, 2, "no Dask scheduler answered at 'tcp://127.0.0.1:9' within 1 s", "--dask-timeout")
    assert time.monotonic() - t0 < 45
    one_line(cosim("sweep", "tests.sweep_cases:noisy_sum", "--grid", "n=1", "--dask", "x", "--dask-timeout", "0",
                   "--out", str(tmp_path / "s")), 2, "--dask-timeout", "must be > 0")


def test_one_sweep_per_folder(tmp_path: Path) -> None:
    """A second sweep on a folder in use refuses, naming the first one's pid; the lock ends with its holder."""
    cases = grid("tests.sweep_cases:noisy_sum", n=[2], seed=[0])
    run_sweep(cases, tmp_path, workers=0)  # makes the folder
    with folder_lock(tmp_path):
        with pytest.raises(OptionError, match=rf"sweep folder '{tmp_path}' is in use by another sweep "
                                              rf"\(pid {os.getpid()}, per {tmp_path}/.sweep.lock\)"):
            run_sweep(cases, tmp_path, workers=0)
        out = cosim("sweep", "tests.sweep_cases:noisy_sum", "--grid", "n=2", "--grid", "seed=0",
                    "--out", str(tmp_path), "--workers", "0")
        one_line(out, 2, f"in use by another sweep (pid {os.getpid()}")
    assert run_sweep(cases, tmp_path, workers=0)[cases[0].case_id]["status"] == "completed"


def test_killed_worker_is_crashed_and_rerun_failed_only_on_request(tmp_path: Path) -> None:
    """SIGKILL (as the OOM killer sends) of a worker: 'crashed', rerun by the next sweep on the folder; a case
    that raised: 'failed', kept until --retry-failed."""
    crash = Case("tests.sweep_cases:crash_once", {"marker": str(tmp_path / "crashed-once")})
    fail = Case("tests.sweep_cases:fail_once", {"marker": str(tmp_path / "failed-once")})
    first = run_sweep([crash, fail], tmp_path / "s", workers=1)
    assert first[crash.case_id]["status"] == "crashed" and "signal 9, SIGKILL" in first[crash.case_id]["error"]
    assert first[fail.case_id]["status"] == "failed" and "first attempt fails" in first[fail.case_id]["error"]
    second = run_sweep([crash, fail], tmp_path / "s", workers=1)
    assert second[crash.case_id]["status"] == "completed" and second[fail.case_id]["status"] == "failed"
    third = run_sweep([crash, fail], tmp_path / "s", workers=1, retry_failed=True)
    assert third[fail.case_id]["status"] == "completed"
    summary = json.loads(write_summary(tmp_path / "s", third).read_text())
    assert (summary["cases"], summary["completed"], summary["failed"], summary["crashed"]) == (2, 2, 0, 0)
    assert sorted(p.name for p in (tmp_path / "s").iterdir()) == [".sweep.lock", "cases", "summary.json"]


def test_cli_summary_counts_crashed_cases(tmp_path: Path) -> None:
    out = cosim("--quiet", "sweep", "tests.sweep_cases:crash_once", "--grid", f"marker={tmp_path / 'm'}",
                "--out", str(tmp_path / "s"), "--workers", "1")
    assert out.returncode == 1
    summary = json.loads((tmp_path / "s" / "summary.json").read_text())
    assert (summary["crashed"], summary["failed"], summary["completed"]) == (1, 0, 0)
    again = cosim("--quiet", "sweep", "tests.sweep_cases:crash_once", "--grid", f"marker={tmp_path / 'm'}",
                  "--out", str(tmp_path / "s"), "--workers", "1")
    assert again.returncode == 0, again.stderr
    assert json.loads((tmp_path / "s" / "summary.json").read_text())["completed"] == 1


def test_a_case_calling_sys_exit_fails_alone_in_serial_runs(tmp_path: Path) -> None:
    cases = [Case("tests.sweep_cases:exits", {"code": 3}), Case("tests.sweep_cases:noisy_sum", {"n": 2, "seed": 0})]
    records = run_sweep(cases, tmp_path, workers=0)
    assert [records[c.case_id]["status"] for c in cases] == ["failed", "completed"]
    assert records[cases[0].case_id]["error"] == "SystemExit: 3"

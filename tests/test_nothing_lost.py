"""Nothing lost, nothing different: a SIGKILLed sweep resumes to the uninterrupted numbers; seeds are exact."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np

from controllers import cstr, formulations
from controllers.mpc import MPC
from cosim.sweep import grid, run_sweep
from scenarios import cstr_common


def test_killed_sweep_resumes_only_the_missing_cases(tmp_path):
    args = ["--quiet", "sweep", "tests.sweep_cases:slow_sum", "--grid", "n=5", "--grid", "seed=0,1,2,3,4,5",
            "--grid", "seconds=0.6", "--workers", "2"]
    proc = subprocess.Popen([sys.executable, "-m", "cosim", *args, "--out", str(tmp_path / "killed")],
                            start_new_session=True)
    cases_dir = tmp_path / "killed" / "cases"
    deadline = time.time() + 60
    while time.time() < deadline and len(list(cases_dir.glob("*.json"))) < 2:
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)   # the master and its workers, with no chance to clean up
    proc.wait()
    done_before = {p.name: p.read_text() for p in cases_dir.glob("*.json")}
    assert 2 <= len(done_before) < 6
    assert not list(cases_dir.glob("*.tmp"))  # atomic writes: no half-written records
    rerun = subprocess.run([sys.executable, "-m", "cosim", *args, "--out", str(tmp_path / "killed")],
                           capture_output=True, text=True, timeout=120)
    assert rerun.returncode == 0, rerun.stderr
    for name, text in done_before.items():     # finished cases were skipped, not recomputed
        assert (cases_dir / name).read_text() == text
    cases = grid("tests.sweep_cases:slow_sum", n=[5], seed=[0, 1, 2, 3, 4, 5], seconds=[0.0])
    clean = run_sweep(cases, tmp_path / "clean", workers=0)
    resumed = [json.loads(p.read_text())["result"]["value"] for p in sorted(cases_dir.glob("*.json"),
                                                                            key=lambda p: p.name)]
    assert sorted(resumed) == sorted(r["result"]["value"] for r in clean.values())


def test_same_seed_gives_bit_identical_closed_loops():
    runs = []
    for _ in range(2):
        plant = cstr_common.make_plant("fmu")
        result = cstr_common.run(plant, MPC(cstr.problem(N=20), formulations.stabilizing(0.5)), 8,
                                 cstr_common.noise(seed=11, n_steps=8))
        plant.close()
        runs.append(result)
    a, b = runs
    assert np.array_equal(a.outputs, b.outputs) and np.array_equal(a.inputs, b.inputs)
    assert np.array_equal(a.diagnostics["V"], b.diagnostics["V"])
    assert a.manifest["disturbance_digest"] == b.manifest["disturbance_digest"]

"""IsolatedPlant: an FMU in a worker process; a segfault there is a SimulationError here, alone in a sweep."""
from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np
import pytest

from cosim.errors import CosimError, FMUFileError, SimulationError, ValueRangeError, VariableError
from cosim.master import ConstantInput, run_closed_loop
from cosim.plants import FMUPlant
from cosim.plants.isolated import IsolatedPlant
from cosim.sweep import Case, run_sweep


def test_segfault_in_do_step_is_a_simulation_error(crash_fmu: Path) -> None:
    """doStep from t = 5 writes through NULL: the worker dies of SIGSEGV, this process gets a clear error."""
    plant = IsolatedPlant(crash_fmu)
    worker = plant._proc
    assert plant.interface == "CoSimulation" and plant.output_names == ("x",) and plant.pid != os.getpid()
    for t in range(1, 6):
        plant.advance(float(t))
    assert plant.time == 5.0 and plant.get_outputs(["x"]) == pytest.approx([5.0])
    with pytest.raises(SimulationError) as info:
        plant.advance(6.0)
    message = str(info.value)
    assert re.search(r"crash.fmu: the FMU worker process \(pid \d+\) was killed by SIGSEGV \(Segmentation "
                     r"fault, signal 11\) during advance\(t_next=6.0\) at t=5.0; this IsolatedPlant is closed",
                     message), message
    assert "[WARNING] logAll: crashing at t = 5" in message  # forwarded before the crash
    assert plant.closed and not worker.is_alive() and worker.exitcode == -11
    assert not Path(plant._tempdir).exists()  # what the dead worker extracted is removed all the same
    with pytest.raises(CosimError, match="crash.fmu: the IsolatedPlant is closed; get_outputs is not possible"):
        plant.get_outputs()
    plant.close()  # idempotent


def test_same_results_and_errors_as_in_process(cstr_fmu_file: Path) -> None:
    """A closed loop through the worker gives FMUPlant's numbers; its errors arrive as the same classes."""
    controller = ConstantInput({"q": 0.8})
    with FMUPlant(cstr_fmu_file) as local, IsolatedPlant(cstr_fmu_file, timeout=60) as remote:
        assert (remote.input_names, remote.output_names, remote.state_names) == \
               (local.input_names, local.output_names, local.state_names)
        ours = run_closed_loop(local, controller, sample_time=0.5, n_steps=6)
        theirs = run_closed_loop(remote, controller, sample_time=0.5, n_steps=6)
        np.testing.assert_array_equal(theirs.outputs, ours.outputs)
        assert remote.time == local.time == 3.0
        x = remote.get_state()
        remote.set_state(x + [0.01, 0.0])
        np.testing.assert_allclose(remote.get_state(), x + [0.01, 0.0])
        for call, error in ((lambda p: p.set_inputs({"ca": 1.0}), VariableError),
                            (lambda p: p.set_inputs({"q": -1.0}), ValueRangeError),
                            (lambda p: p.advance(1.0), ValueRangeError)):
            with pytest.raises(error) as here:
                call(local)
            with pytest.raises(error) as there:
                call(remote)
            assert str(there.value) == str(here.value)
        assert remote.sha256 == local.sha256
    assert remote.closed and not remote._proc.is_alive() and remote._proc.exitcode == 0


def test_errors_when_opening_and_timeout(tmp_path: Path) -> None:
    with pytest.raises(FMUFileError, match="does not exist"):
        IsolatedPlant(tmp_path / "nowhere.fmu")
    with pytest.raises(SimulationError, match=r"did not answer within timeout=0.001 s and was killed during "
                                              r"opening the FMU"):
        IsolatedPlant(tmp_path / "nowhere.fmu", timeout=0.001)


def test_a_crashing_fmu_fails_only_its_sweep_case(crash_fmu: Path, tmp_path: Path) -> None:
    """In run_sweep's pool: the crashing case is recorded as failed with the worker's message, the others
    (the same FMU that does not crash, and plain cases) complete, in the same sweep workers."""
    run = "tests.sweep_cases:isolated_fmu_run"
    cases = [Case(run, {"fmu": str(crash_fmu), "crash_time": 5.0, "stop": 8}),
             Case(run, {"fmu": str(crash_fmu), "crash_time": 100.0, "stop": 8}),
             Case("tests.sweep_cases:noisy_sum", {"n": 3, "seed": 0}),
             Case("tests.sweep_cases:noisy_sum", {"n": 3, "seed": 1})]
    records = run_sweep(cases, tmp_path, workers=2)
    crashed, survived, *plain = (records[c.case_id] for c in cases)
    assert crashed["status"] == "failed"
    assert crashed["error"].startswith("SimulationError: crash.fmu: the FMU worker process")
    assert "SIGSEGV" in crashed["error"] and "during advance(t_next=6.0) at t=5.0" in crashed["error"]
    assert survived["status"] == "completed" and survived["result"]["x"] == pytest.approx(8.0)
    assert [r["status"] for r in plain] == ["completed", "completed"]
    assert len({r["result"]["pid"] for r in (survived, *plain)}) <= 2  # no sweep worker was replaced

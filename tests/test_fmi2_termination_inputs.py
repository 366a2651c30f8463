"""FMU-requested termination and input files on FMI 2.0 FMUs (ME: the C test models, CS: the pythonfmu tank),
against fmpy.simulate_fmu, as tests/test_fmu_termination_inputs.py does for FMI 3.0 (and for FMI 2.0 CS
termination, with the crash FMU).

The stopper (x' = 1) asks to terminate from fmi2NewDiscreteStates at its time event t = stop_at; the timer has
x' = a*gain + u with a = +-1 flipped by time events every 0.5, so x integrates the held input u; the tank has
A h' = q - h/R, integrated by RK4 inside the FMU.
"""
from __future__ import annotations

from pathlib import Path

import fmpy
import numpy as np
import pytest

from cosim.cli import main
from tests.fmu_factory import in_fresh_process
from tests.test_fmu_termination_inputs import TABLE, first_per_time, last_per_time, read_csv, step_signal


def write_table(path: Path, name: str) -> Path:
    """TABLE as an --input-file for the input `name`."""
    path.write_text(f"time,{name}\n" + "".join(f"{t},{u}\n" for t, u in TABLE))
    return path


def signal(name: str) -> np.ndarray:
    """FMPy's step input of TABLE for the input `name`."""
    sig = step_signal(TABLE, 10.0)
    sig.dtype.names = ("time", name)
    return sig


def held(times: np.ndarray) -> np.ndarray:
    """The row of TABLE in force at each time."""
    return np.array([[u for t_row, u in TABLE if t_row <= t][-1] for t in times])


def test_fmi2_me_termination_keeps_the_rows_fmpy_keeps(c_fmus, tmp_path, capsys):
    out = tmp_path / "stopper.csv"
    code = main(["simulate", str(c_fmus["stopper"]), "--stop-time", "10", "--step", "1",
                 "--interface", "ModelExchange", "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 0
    assert "stopped at t=9" in err and "requested termination at t=9.0" in err
    header, ours = read_csv(out)
    ref = last_per_time(fmpy.simulate_fmu(str(c_fmus["stopper"]), fmi_type="ModelExchange", stop_time=10,
                                          output_interval=1))
    assert header == ["time", "x"]
    assert ref["time"][-1] == 9.0  # fmpy stopped at the request too
    np.testing.assert_array_equal(ours[:, 0], ref["time"])  # 0..9: the step to t = 9 completed, no step after
    np.testing.assert_allclose(ours[:, 1], ref["x"], rtol=0, atol=1e-9)  # x = t: CVode is exact


def test_fmi2_me_termination_between_steps_keeps_the_completed_steps(c_fmus, tmp_path, capsys):
    # stop_at = 4.5 is inside the step from 4 to 5: fmpy records a row at 4.5, our grid ends with the step to 4
    out = tmp_path / "stopper.csv"
    code = main(["simulate", str(c_fmus["stopper"]), "--stop-time", "10", "--step", "1",
                 "--start", "stop_at=4.5", "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 0
    assert "stopped at t=4" in err and "requested termination at t=4.5" in err
    _, ours = read_csv(out)
    ref = last_per_time(fmpy.simulate_fmu(str(c_fmus["stopper"]), stop_time=10, output_interval=1,
                                          start_values={"stop_at": 4.5}))
    np.testing.assert_array_equal(ref["time"], [0, 1, 2, 3, 4, 4.5])
    np.testing.assert_array_equal(ours[:, 0], ref["time"][:-1])
    np.testing.assert_allclose(ours[:, 1], ref["x"][:-1], rtol=0, atol=1e-9)


def test_fmi2_me_input_file_holds_each_row_as_fmpy_with_a_step_signal(c_fmus, tmp_path):
    path = write_table(tmp_path / "u.csv", "u")
    out = tmp_path / "run.csv"
    assert main(["--quiet", "simulate", str(c_fmus["timer"]), "--stop-time", "10", "--step", "0.5",
                 "--interface", "ModelExchange", "--input-file", str(path), "--out", str(out)]) == 0
    header, ours = read_csv(out)
    assert header == ["time", "x", "a", "u:gain", "u:u"]  # every input recorded, gain at its declared start 1
    assert (ours[:-1, 3] == 1.0).all()
    raw = fmpy.simulate_fmu(str(c_fmus["timer"]), fmi_type="ModelExchange", stop_time=10, output_interval=0.5,
                            input=signal("u"))
    # FMPy ME records both sides of an event: the input changes (at 2, 3, 7) are applied after the outputs are
    # measured (the side before), the FMU's own time events (every 0.5, on the grid) before (the side after)
    ref, after = first_per_time(raw), last_per_time(raw)
    np.testing.assert_array_equal(ours[:, 0], ref["time"])
    # x = integral of a + held u: exact for CVode up to rounding and its tolerance
    np.testing.assert_allclose(ours[:, 1], ref["x"], rtol=1e-7, atol=1e-9)
    np.testing.assert_array_equal(ours[:-1, 4], held(ours[:-1, 0]))  # the applied input, recorded after outputs
    assert np.isnan(ours[-1, 4])  # nothing is applied at the last instant
    np.testing.assert_array_equal(ours[:, 2], after["a"])  # a after the flip at t_k: +1, -1, +1, ...
    np.testing.assert_array_equal(ours[:, 2], np.where(np.arange(len(ours)) % 2, -1.0, 1.0))


def _tank_reference(path: Path) -> np.ndarray:
    """fmpy's tank run with TABLE as q, in its own process (tests.fmu_factory.in_fresh_process: pythonfmu)."""
    return fmpy.simulate_fmu(str(path), fmi_type="CoSimulation", stop_time=10, output_interval=0.5,
                             input=signal("q"))


def test_fmi2_cs_input_file_holds_each_row_as_fmpy_with_a_step_signal(tank_fmu, tmp_path):
    path = write_table(tmp_path / "q.csv", "q")
    out = tmp_path / "run.csv"
    # the CLI runs the FMU in a worker process (IsolatedPlant), fmpy in a fresh one: pythonfmu's exit is unsafe
    assert main(["--quiet", "simulate", str(tank_fmu), "--stop-time", "10", "--step", "0.5",
                 "--interface", "CoSimulation", "--input-file", str(path), "--out", str(out)]) == 0
    header, ours = read_csv(out)
    assert header == ["time", "h", "u:q"]
    ref = first_per_time(in_fresh_process(_tank_reference, tank_fmu))  # FMPy CS records one row per time
    np.testing.assert_array_equal(ours[:, 0], ref["time"])
    # the same doSteps with the same held q: RK4 inside the FMU gives the same h up to rounding
    np.testing.assert_allclose(ours[:, 1], ref["h"], rtol=1e-7, atol=1e-9)
    np.testing.assert_array_equal(ours[:-1, 2], held(ours[:-1, 0]))
    assert np.isnan(ours[-1, 2])
    assert ours[0, 1] == 0.5  # h(0) = 0.5 and it moves with q: q = -0.5 on [2, 3) drains the tank
    assert np.all(np.diff(ours[4:7, 1]) < 0) and np.all(np.diff(ours[:5, 1]) > 0)

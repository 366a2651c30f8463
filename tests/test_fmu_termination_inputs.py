"""FMU-requested termination and input files, on the project's FMI 3.0 C FMUs, against fmpy.simulate_fmu.

Each case runs `cosim simulate` (or the master) and FMPy on the same FMU, interface and grid. The counter asks to
terminate at t = 9 of 10; the feedthrough has y = u and x' = u, so x integrates the held input exactly.
"""
from __future__ import annotations

import csv
import json
from pathlib import Path

import fmpy
import numpy as np
import pytest

from cosim.cli import main
from cosim.errors import SimulationError
from cosim.master import ConstantInput, run_closed_loop
from cosim.plants.fmu import FMUPlant

INTERFACES = ["ModelExchange", "CoSimulation"]


def read_csv(path: Path) -> tuple[list[str], np.ndarray]:
    """Header and values of a CSV written by `cosim simulate` (empty cells as nan)."""
    rows = list(csv.reader(open(path)))
    return rows[0], np.array([[float(v) if v else np.nan for v in r] for r in rows[1:]])


def last_per_time(ref: np.ndarray) -> np.ndarray:
    """FMPy's rows with the last of each time: after an event (ME records both sides), the value after it."""
    keep = np.append(ref["time"][1:] != ref["time"][:-1], True)
    return ref[keep]


def first_per_time(ref: np.ndarray) -> np.ndarray:
    """FMPy's rows with the first of each time: before an event (an input change, for ME)."""
    keep = np.insert(ref["time"][1:] != ref["time"][:-1], 0, True)
    return ref[keep]


@pytest.mark.parametrize("interface", INTERFACES)
def test_termination_keeps_the_rows_fmpy_keeps(c3_fmus, tmp_path, capsys, interface):
    out = tmp_path / "counter.csv"
    code = main(["simulate", str(c3_fmus["counter"]), "--stop-time", "10", "--step", "1", "--interface", interface,
                 "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 0
    assert "stopped at t=9" in err and "requested termination at t=9.0" in err
    header, ours = read_csv(out)
    ref = last_per_time(fmpy.simulate_fmu(str(c3_fmus["counter"]), fmi_type=interface, stop_time=10,
                                          output_interval=1))
    assert header == ["time", "x", "count"]
    np.testing.assert_array_equal(ours[:, 0], ref["time"])  # 0..9: the step to t = 9 completed, no step after
    np.testing.assert_array_equal(ours[:, 2], ref["count"])  # ME: the value before the terminating event (8)
    np.testing.assert_allclose(ours[:, 1], ref["x"], rtol=0, atol=1e-9)  # x = t: CVode and RK4 are exact


@pytest.mark.parametrize("interface", INTERFACES)
def test_terminated_run_has_status_and_time_in_result_and_manifest(c3_fmus, tmp_path, interface):
    with FMUPlant(c3_fmus["counter"], interface=interface) as plant:
        res = run_closed_loop(plant, ConstantInput({}), sample_time=0.5, n_steps=40, out_dir=tmp_path)
    assert res.manifest["status"] == "terminated" and res.manifest["terminated_at"] == 9.0
    assert res.n_steps == 18 and res.time[-1] == 9.0  # the steps of [0, 9]; the one from 9 did not run
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    assert manifest["status"] == "terminated" and manifest["terminated_at"] == 9.0
    assert manifest["steps_done"] == 18
    assert len(list(csv.reader(open(tmp_path / "result.csv")))) == 1 + 19


@pytest.mark.parametrize("interface", INTERFACES)
def test_an_fmu_error_is_exit_1_with_the_rows_before_it(c3_fmus, tmp_path, capsys, interface):
    out = tmp_path / "fail.csv"
    code = main(["simulate", str(c3_fmus["counter"]), "--stop-time", "10", "--step", "1", "--interface", interface,
                 "--start", "fail_at=5", "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 1
    assert "fail_at reached" in err and "the 5 rows up to t=4 are in" in err
    assert len(err.strip().splitlines()) == 1
    _, ours = read_csv(out)
    np.testing.assert_array_equal(ours[:, 0], [0, 1, 2, 3, 4])  # the step from 4 failed
    with FMUPlant(c3_fmus["counter"], interface=interface, start_values={"fail_at": 5}) as plant:
        with pytest.raises(SimulationError, match="fail_at reached") as e:
            run_closed_loop(plant, ConstantInput({}), sample_time=1.0, n_steps=10)
    assert e.value.partial_result.n_steps == 4


def step_signal(table: list[tuple[float, float]], stop: float) -> np.ndarray:
    """FMPy's input for u held between rows: each change repeated at its time (FMPy's discontinuity)."""
    rows = [table[0]]
    for (t, u), (_, u_before) in zip(table[1:], table[:-1]):
        rows += [(t, u_before), (t, u)]
    rows.append((stop, table[-1][1]))
    return np.array(rows, dtype=[("time", float), ("u", float)])


TABLE = [(0.0, 1.0), (2.0, -0.5), (3.0, 2.0), (7.0, 0.25)]


@pytest.mark.parametrize("interface", INTERFACES)
def test_input_file_holds_each_row_as_fmpy_with_a_step_signal(c3_fmus, tmp_path, interface):
    path = tmp_path / "u.csv"
    path.write_text("time,u\n" + "".join(f"{t},{u}\n" for t, u in TABLE))
    out = tmp_path / "run.csv"
    assert main(["--quiet", "simulate", str(c3_fmus["feedthrough"]), "--stop-time", "10", "--step", "0.5",
                 "--interface", interface, "--input-file", str(path), "--out", str(out)]) == 0
    header, ours = read_csv(out)
    assert header == ["time", "x", "y", "u:u"]
    # FMPy ME records both sides of an input change; the master measures y_k before applying u_k, the side
    # before (FMPy CS records that side only)
    ref = first_per_time(fmpy.simulate_fmu(str(c3_fmus["feedthrough"]), fmi_type=interface, stop_time=10,
                                           output_interval=0.5, input=step_signal(TABLE, 10.0)))
    np.testing.assert_array_equal(ours[:, 0], ref["time"])
    # x = integral of the held u: exact for RK4 and CVode up to rounding and CVode's tolerance
    np.testing.assert_allclose(ours[:, 1], ref["x"], rtol=1e-7, atol=1e-9)
    held = np.array([[u for t_row, u in TABLE if t_row <= t][-1] for t in ours[:-1, 0]])
    np.testing.assert_array_equal(ours[:-1, 3], held)  # the applied input, recorded after the outputs
    assert np.isnan(ours[-1, 3])  # nothing is applied at the last instant
    # y = u at t_k is measured before u_k is applied: the input held on [t_k-1, t_k), u_0 at t = 0
    np.testing.assert_array_equal(ours[:, 2], ref["y"])
    assert ours[0, 2] == TABLE[0][1]
    switch = np.flatnonzero(np.isin(ours[:, 0], [t for t, _ in TABLE]))[1:]
    np.testing.assert_array_equal(ours[switch, 2], ours[switch - 1, 3])


def test_a_run_replays_from_its_own_csv(c3_fmus, tmp_path):
    path = tmp_path / "u.csv"
    path.write_text("time,u\n" + "".join(f"{t},{u}\n" for t, u in TABLE))
    first, second = tmp_path / "first.csv", tmp_path / "second.csv"
    fmu = str(c3_fmus["feedthrough"])
    assert main(["--quiet", "simulate", fmu, "--stop-time", "10", "--step", "1", "--input-file", str(path),
                 "--out", str(first)]) == 0
    assert main(["--quiet", "simulate", fmu, "--stop-time", "10", "--step", "1", "--input-file", str(first),
                 "--out", str(second)]) == 0
    assert first.read_text() == second.read_text()


def test_input_file_combines_with_constant_inputs(c3_fmus, tmp_path):
    path = tmp_path / "t.csv"
    path.write_text("time\n0\n")
    out = tmp_path / "run.csv"
    assert main(["--quiet", "simulate", str(c3_fmus["feedthrough"]), "--stop-time", "4", "--step", "1",
                 "--input-file", str(path), "--input", "u=3", "--out", str(out)]) == 0
    _, ours = read_csv(out)
    np.testing.assert_allclose(ours[:, 1], 3 * ours[:, 0], rtol=1e-9)


@pytest.mark.parametrize("text,needle", [
    ("", "line 1: no header"),
    ("t,u\n0,1\n", "line 1: the first column must be 'time'"),
    ("time,uu\n0,1\n", "line 1: 'uu' is not an input of the FMU (did you mean 'u'?)"),
    ("time,u\n0,1\n2,x\n", "line 3: 'x' in column 'u' is not a number"),
    ("time,u\n0,1\n2,3\n2,4\n", "line 4: time 2 is not after 2"),
    ("time,u\n0,1\n1,2,3\n", "line 3: 3 fields, the header has 2"),
    ("time,u\n0,\n", "line 2: the first row must set every input"),
    ("time,u\n", "no data rows"),
])
def test_a_bad_input_file_is_exit_2_naming_the_line(c3_fmus, tmp_path, capsys, text, needle):
    path = tmp_path / "bad.csv"
    path.write_text(text)
    code = main(["simulate", str(c3_fmus["feedthrough"]), "--stop-time", "2", "--step", "1",
                 "--input-file", str(path), "--out", str(tmp_path / "o.csv")])
    err = capsys.readouterr().err
    assert code == 2 and needle in err and "bad.csv" in err
    assert len(err.strip().splitlines()) == 1


def test_an_input_both_in_the_file_and_constant_is_refused(c3_fmus, tmp_path, capsys):
    path = tmp_path / "u.csv"
    path.write_text("time,u\n0,1\n")
    code = main(["simulate", str(c3_fmus["feedthrough"]), "--stop-time", "2", "--step", "1",
                 "--input-file", str(path), "--input", "u=2", "--out", str(tmp_path / "o.csv")])
    assert code == 2 and "both in the file and given by --input" in capsys.readouterr().err


def test_fmi2_cs_termination_keeps_the_rows_fmpy_keeps(crash_fmu, tmp_path, capsys):
    # FMI 2.0: doStep from t = 6 returns fmi2Discard with fmi2Terminated and fmi2LastSuccessfulTime = 6
    out = tmp_path / "stop.csv"
    code = main(["simulate", str(crash_fmu), "--stop-time", "10", "--step", "1", "--input", "u=1",
                 "--start", "stop_time=6", "--start", "crash_time=100", "--out", str(out)])
    assert code == 0 and "stopped at t=6" in capsys.readouterr().err
    _, ours = read_csv(out)
    ref = last_per_time(fmpy.simulate_fmu(str(crash_fmu), stop_time=10, output_interval=1,
                                          start_values={"stop_time": 6, "crash_time": 100}))
    np.testing.assert_array_equal(ours[:, :2], np.column_stack([ref["time"], ref["x"]]))  # 0..6, x = t

"""FMI 3.0 arrays through FMUPlant, the master and `cosim simulate`, against fmpy.simulate_fmu on the same FMU.

The test FMU: x' = A x + u with x, u of dimension n (a structural parameter, 2), A a 2x2 tunable parameter,
y[3] = (x1, x2, x1 + x2 + u1 + u2). Arrays are exchanged element by element, y[1] .. y[3], A[1,1] .. A[2,2].
"""
from __future__ import annotations

import csv

import fmpy
import numpy as np
import pytest

from cosim.cli import main
from cosim.errors import ValueRangeError, VariableError
from cosim.master import ConstantInput, run_closed_loop
from cosim.plants.fmu import FMUPlant, element_values

INTERFACES = ["ModelExchange", "CoSimulation"]
A = [-1.0, 0.3, 0.0, -2.0]  # row-major: A[1,2] = 0.3 couples x2 into x1'
U = [0.5, -0.25]


@pytest.mark.parametrize("interface", INTERFACES)
def test_simulate_writes_one_column_per_element_as_fmpy(c3_fmus, tmp_path, interface):
    out = tmp_path / "run.csv"
    assert main(["--quiet", "simulate", str(c3_fmus["arrays"]), "--stop-time", "10", "--step", "0.5",
                 "--interface", interface, "--input", "u=" + ",".join(map(str, U)),
                 "--start", "A=" + ",".join(map(str, A)), "--start", "x[2]=2", "--out", str(out)]) == 0
    rows = list(csv.reader(open(out)))
    assert rows[0] == ["time", "y[1]", "y[2]", "y[3]", "u:u[1]", "u:u[2]"]
    ours = np.array([[float(v) for v in r[:4]] for r in rows[1:]])
    ref = fmpy.simulate_fmu(str(c3_fmus["arrays"]), fmi_type=interface, stop_time=10, output_interval=0.5,
                            start_values={"A": A, "x": [1.0, 2.0], "u": U}, relative_tolerance=1e-8)
    np.testing.assert_array_equal(ours[:, 0], ref["time"])
    # the same FMU and interface; ME: both CVode at rtol 1e-8 (abstol: ours 1e-10, fmpy's rtol * nominal = 1e-8),
    # so 1e-6 is ~100 x their local error; CS: the same doStep calls, so equal to rounding
    atol = 1e-6 if interface == "ModelExchange" else 1e-14
    np.testing.assert_allclose(ours[:, 1:], ref["y"], rtol=0, atol=atol)
    assert ours[0, 3] == pytest.approx(1 + 2 + sum(U))  # y[3] at t = 0 sees the inputs (start values)
    assert [float(v) for v in rows[1][4:]] == U


def test_plant_names_elements_row_major_and_states_from_the_structural_parameter(c3_fmus):
    with FMUPlant(c3_fmus["arrays"], start_values={"A[1,2]": 0.3}) as plant:
        assert plant.input_names == ("u[1]", "u[2]")
        assert plant.output_names == ("y[1]", "y[2]", "y[3]")
        assert plant.parameter_names == ("A[1,1]", "A[1,2]", "A[2,1]", "A[2,2]")
        assert plant.state_names == ("x[1]", "x[2]")
        np.testing.assert_array_equal(plant.get_state(), [1.0, 0.5])
        plant.set_inputs({"u[2]": 1.0})  # one element: the other keeps its held (start) value
        plant.advance(1e-3)
        # x1' = -x1 + 0.3 x2 + u1 = -0.85, x2' = -2 x2 + u2 = 0: a first-order step of 1e-3
        np.testing.assert_allclose(plant.get_outputs(["y[1]", "y[2]"]), [1 - 0.85e-3, 0.5], atol=2e-6)


def test_master_records_array_elements_and_disturbs_an_element_state(c3_fmus):
    from cosim.disturbances import Realization
    w = Realization(seed=None, n_steps=4, states={"x[2]": np.array([0.0, 0.5, 0.0, 0.0])},
                    parameters={"A[2,2]": np.full(4, -1.0)})
    runs = {}
    for name, disturbances in (("nominal", None), ("disturbed", w)):
        with FMUPlant(c3_fmus["arrays"], interface="ModelExchange") as plant:
            runs[name] = run_closed_loop(plant, ConstantInput(dict(zip(("u[1]", "u[2]"), U))), sample_time=0.5,
                                         n_steps=4, disturbances=disturbances)
    res = runs["disturbed"]
    assert res.output_names == ("y[1]", "y[2]", "y[3]") and res.outputs.shape == (5, 3)
    assert res.input_names == ("u[1]", "u[2]") and res.disturbance_names == ("w:x[2]", "p:A[2,2]")
    u = np.append([0.0], [sum(U)] * 4)  # u = 0 at t = 0 here: the master measures y_0 before applying u_0
    np.testing.assert_allclose(res.outputs[:, 2], res.outputs[:, 0] + res.outputs[:, 1] + u, atol=1e-12)
    # x2' = A22 x2 + u2 decouples: with A22 = -1 from k = 0 and x2 += 0.5 after step 1, exactly
    x2, t = 0.5, 0.5
    expected = [x2]
    for k in range(4):
        x2 = U[1] + (x2 - U[1]) * np.exp(-t) + w.states["x[2]"][k]
        expected.append(x2)
    np.testing.assert_allclose(res.output("y[2]"), expected, rtol=1e-6)
    assert not np.allclose(runs["nominal"].output("y[2]"), expected)


def test_an_array_name_or_a_wrong_count_is_refused_with_the_elements(c3_fmus):
    with FMUPlant(c3_fmus["arrays"]) as plant:
        with pytest.raises(VariableError, match=r"array \[3\]; use its elements y\[1\] .. y\[3\]"):
            plant.get_outputs(["y"])
        with pytest.raises(ValueRangeError, match=r"give 4 comma-separated values"):
            element_values(plant.variables, "A", [1.0, 2.0], plant.path.name)


def test_input_file_takes_array_element_columns(c3_fmus, tmp_path):
    path = tmp_path / "u.csv"
    path.write_text("time,u[1],u[2]\n0,1,0\n1,0,1\n")
    out = tmp_path / "run.csv"
    assert main(["--quiet", "simulate", str(c3_fmus["arrays"]), "--stop-time", "2", "--step", "1",
                 "--interface", "CoSimulation", "--input-file", str(path), "--out", str(out)]) == 0
    rows = list(csv.reader(open(out)))
    assert [r[4:] for r in rows[1:]] == [["1.0", "0.0"], ["0.0", "1.0"], ["", ""]]


def test_info_shows_dimensions(c3_fmus, capsys):
    assert main(["info", "--all", str(c3_fmus["arrays"])]) == 0
    text = capsys.readouterr().out
    assert "Float64[2, 2]" in text and "Float64[3]" in text and "structuralParameter" in text


def test_info_lists_the_interface_by_default_and_filters_by_causality(c3_fmus, capsys):
    assert main(["info", str(c3_fmus["arrays"])]) == 0
    names = [line.split()[0] for line in capsys.readouterr().out.splitlines()[7:-1]]
    assert names == ["n", "x", "A", "u", "y"]  # der(x), a local that is not a state, only with --all
    assert main(["info", str(c3_fmus["arrays"]), "--causality", "input,output"]) == 0
    names = [line.split()[0] for line in capsys.readouterr().out.splitlines()[7:-1]]
    assert names == ["u", "y"]
    assert main(["info", str(c3_fmus["arrays"]), "--causality", "inptu"]) == 2
    assert "did you mean 'input'" in capsys.readouterr().err


@pytest.mark.parametrize("edit, largest", [
    (('<Dimension start="3"/>', '<Dimension start="100000000000"/>'), "array 'y' declares dimensions [100000000000] "
                                                                      "(100000000000 elements; 100000000010 in all"),
    (('name="n" valueReference="0" causality="structuralParameter" variability="fixed" initial="exact" start="2"',
      'name="n" valueReference="0" causality="structuralParameter" variability="fixed" initial="exact" '
      'start="4000000000000"'), "dimensions [4000000000000] (4000000000000 elements; 12000000000007 in all"),
], ids=["fixed dimension", "structural parameter"])
def test_a_declared_size_beyond_memory_is_refused_before_allocating(c3_fmus, tmp_path, capsys, edit, largest):
    """An array of 1e11 elements (or three of 4e12, sized by n): refused by the plant, and by cosim simulate (exit 2),
    with the sizes and the limit, before any element is made (no MemoryError, no minutes of allocating)."""
    from cosim.errors import FMUFileError
    from cosim.plants.catalogue import MAX_ELEMENTS
    from tests.fmu_factory import edited
    path = edited(c3_fmus["arrays"], tmp_path / "huge.fmu", lambda xml: xml.replace(*edit))
    with pytest.raises(FMUFileError) as e:
        FMUPlant(path)
    assert str(e.value).startswith("huge.fmu: array ") and largest in str(e.value)
    assert f" its arrays), more than the limit of {MAX_ELEMENTS} array elements" in str(e.value)
    assert "cosim --fmu-limit elements=N or $EMPC_COSIM_FMU_MAX_ELEMENTS; nothing allocated" in str(e.value)
    assert main(["simulate", str(path), "--in-process", "--out", str(tmp_path / "o.csv")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and largest in err and not (tmp_path / "o.csv").exists()


def test_the_element_limit_counts_every_array_and_can_be_raised(c3_fmus, monkeypatch, capsys, tmp_path):
    """13 elements in all (x, der(x), u: 2 each; A: 4; y: 3): a limit of 12 refuses the FMU, 13 takes it."""
    from cosim.errors import FMUFileError
    monkeypatch.setenv("EMPC_COSIM_FMU_MAX_ELEMENTS", "12")
    with pytest.raises(FMUFileError, match=r"array 'A' declares dimensions \[2, 2\] \(4 elements; 13 in all its "
                                           r"arrays\), more than the limit of 12"):
        FMUPlant(c3_fmus["arrays"])
    monkeypatch.setenv("EMPC_COSIM_FMU_MAX_ELEMENTS", "13")
    with FMUPlant(c3_fmus["arrays"]) as plant:
        assert len(plant.output_names) == 3
    monkeypatch.delenv("EMPC_COSIM_FMU_MAX_ELEMENTS")
    assert main(["--fmu-limit", "elements=12", "info", str(c3_fmus["arrays"])]) == 0  # info makes no elements
    assert main(["--fmu-limit", "elements=12", "simulate", str(c3_fmus["arrays"]), "--in-process", "--out",
                 str(tmp_path / "o.csv")]) == 2
    assert "more than the limit of 12 array elements" in capsys.readouterr().err
    assert main(["--quiet", "--fmu-limit", "elements=13", "simulate", str(c3_fmus["arrays"]), "--in-process",
                 "--stop-time", "1", "--out", str(tmp_path / "o.csv")]) == 0


@pytest.mark.parametrize("size, shown", [(12, "y[12]"), (13, "y[12], ...")])
def test_a_wrong_name_lists_at_most_twelve_of_the_valid_ones(c3_fmus, tmp_path, size, shown):
    """The message of an unknown output names up to 12 outputs, and says '...' only when there are more."""
    from cosim.plants.archive import read_description
    from cosim.plants.catalogue import Catalogue
    from tests.fmu_factory import edited
    path = edited(c3_fmus["arrays"], tmp_path / "wide.fmu",
                  lambda xml: xml.replace('<Dimension start="3"/>', f'<Dimension start="{size}"/>'))
    catalogue = Catalogue("wide.fmu", read_description(path, False))
    with pytest.raises(VariableError) as e:
        catalogue.role("z", "output")
    assert str(e.value).endswith(f"outputs: y[1], y[2], y[3], y[4], y[5], y[6], y[7], y[8], y[9], y[10], y[11], {shown}")

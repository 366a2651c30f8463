"""`cosim plot` on each result kind (result.npz, a run folder, a `cosim simulate` CSV, the master's CSV), with
the FMU's units on the axes and the run's bounds; `load_result` reads the same numbers from each."""
from __future__ import annotations

import numpy as np
import pytest

import cosim.plots
from cosim.cli import main
from cosim.master import ConstantInput, run_closed_loop
from cosim.plants.fmu import FMUPlant
from cosim.results import load_result


@pytest.fixture
def figures(monkeypatch):
    """Captures every figure's panels as (y label, curve labels) instead of only writing the PNG."""
    seen: list[list[tuple[str, list[str]]]] = []
    save = cosim.plots._save

    def capture(fig, path, title):
        seen.append([(ax.get_ylabel(), [line.get_label() for line in ax.get_lines()]) for ax in fig.axes])
        return save(fig, path, title)
    monkeypatch.setattr(cosim.plots, "_save", capture)
    return seen


@pytest.fixture
def run_folder(c3_fmus, tmp_path):
    """A master run of the feedthrough FMU (y = u [m], x' = u) with bounds on y in its manifest."""
    with FMUPlant(c3_fmus["feedthrough"]) as plant:
        res = run_closed_loop(plant, ConstantInput({"u": 2.0}), sample_time=0.5, n_steps=10, out_dir=tmp_path / "run",
                              manifest={"bounds": {"y": [0.0, 3.0]}})
    return tmp_path / "run", res


def test_the_masters_csv_reads_back_as_its_npz(run_folder):
    folder, res = run_folder
    from_csv = load_result(folder / "result.csv")
    assert from_csv.output_names == res.output_names == ("x", "y")
    assert from_csv.input_names == ("u",)
    np.testing.assert_array_equal(from_csv.time, res.time)
    np.testing.assert_array_equal(from_csv.outputs, res.outputs)  # repr() round-trips floats exactly
    np.testing.assert_array_equal(from_csv.inputs, res.inputs)
    np.testing.assert_array_equal(from_csv.diagnostics["plant_time"], res.diagnostics["plant_time"])
    np.testing.assert_array_equal(load_result(folder).outputs, res.outputs)  # the folder: its result.npz


def test_plot_of_a_run_folder_keeps_units_and_bounds(run_folder, figures, capsys):
    folder, _ = run_folder
    assert main(["plot", str(folder)]) == 0
    assert capsys.readouterr().out.strip() == str(folder / "result.png")
    assert (folder / "result.png").read_bytes()[:4] == b"\x89PNG"
    (outputs_label, outputs_lines), (inputs_label, inputs_lines), *_ = figures[-1]
    assert outputs_lines == ["x", "y [m]", "y bounds", "_nolegend_"]  # two dashed lines, at 0 and 3
    assert inputs_label == "inputs (ZOH) [m]" and inputs_lines == ["u [m]"]


def test_plot_of_a_simulate_csv_takes_units_from_the_fmu(c3_fmus, tmp_path, figures):
    out = tmp_path / "run.csv"
    assert main(["--quiet", "simulate", str(c3_fmus["arrays"]), "--stop-time", "2", "--step", "0.5",
                 "--input", "u=0.5,-0.25", "--out", str(out)]) == 0
    res = load_result(out)
    assert res.output_names == ("y[1]", "y[2]", "y[3]") and res.input_names == ("u[1]", "u[2]")
    assert res.outputs.shape == (5, 3) and res.inputs.tolist() == [[0.5, -0.25]] * 4
    assert main(["--quiet", "plot", str(out), "--fmu", str(c3_fmus["arrays"])]) == 0
    assert (tmp_path / "run.png").is_file()
    panels = figures[-1]
    assert panels[0] == ("outputs [m]", ["y[1] [m]", "y[2] [m]", "y[3] [m]"])
    assert len(panels) == 2  # outputs and inputs: a simulate CSV has no controller times


def test_plot_refuses_what_is_not_a_result(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    assert main(["plot", str(tmp_path / "empty")]) == 2
    assert "is a directory with neither result.npz nor result.csv" in capsys.readouterr().err
    (tmp_path / "x.csv").write_text("a,b\n1,2\n")
    assert main(["plot", str(tmp_path / "x.csv")]) == 2
    assert "not a result CSV" in capsys.readouterr().err


def test_a_run_of_one_instant_is_drawn_as_markers(tmp_path, monkeypatch):
    from cosim.results import Result
    drawn = []
    monkeypatch.setattr(cosim.plots, "_save", lambda fig, path, title: drawn.append(
        [(line.get_marker(), line.get_xydata().tolist()) for line in fig.axes[0].get_lines()]) or path)
    one = Result(time=np.array([0.0]), output_names=("y",), outputs=np.array([[1.5]]), input_names=("u",),
                 inputs=np.zeros((0, 1)))
    cosim.plots.plot_closed_loop(one, tmp_path / "p.png")
    assert drawn == [[(".", [[0.0, 1.5]])]]


def test_what_cannot_be_drawn_is_refused_or_left_out_naming_it(tmp_path):
    from cosim.errors import ResultFileError
    from cosim.plots import PlotWarning, check_plottable, drawable_diagnostics, plot_closed_loop
    from cosim.results import Result

    def result(**changes):
        fields = dict(time=np.array([0.0, 1.0]), output_names=("y",), outputs=np.zeros((2, 1)), input_names=("u",),
                      inputs=np.zeros((1, 1)))
        return Result(**{**fields, **changes})
    with pytest.raises(ResultFileError, match=r"^r\.npz: time: text, not numbers; nothing to draw$"):
        plot_closed_loop(result(time=np.array(["a", "b"])), tmp_path / "p.png", source="r.npz")
    with pytest.raises(ResultFileError, match=r"^r\.npz: inputs have shape \(2, 1\), not \(1, 1\) for 2 instants"):
        check_plottable(result(inputs=np.zeros((2, 1))), "r.npz")
    with pytest.raises(ResultFileError, match=r"time has shape \(0,\), not \(K \+ 1,\) with K \+ 1 >= 1 instants"):
        check_plottable(result(time=np.zeros(0), outputs=np.zeros((0, 1)), inputs=np.zeros((-1 + 1, 1))), "r.npz")
    odd = result(diagnostics={"solve_time": np.array([0.1]), "V": np.array(["x"]), "fallback": np.zeros((1, 2))})
    with pytest.warns(PlotWarning) as seen:
        assert list(drawable_diagnostics(odd, "r.npz")) == ["solve_time"]
    assert [str(w.message) for w in seen] == [
        "r.npz: diagnostic 'V' is not drawn: its values: text, not numbers",
        "r.npz: diagnostic 'fallback' is not drawn: its shape is (1, 2), not (1,), one value per step"]
    assert not (tmp_path / "p.png").exists()


def test_figure_options_from_an_odd_manifest():
    from cosim.errors import ResultFileError
    from cosim.plots import PlotWarning, figure_options
    manifest = {"units": {"y": "m", "z": 3}, "bounds": {"y": [0, 3], "z": ["a", 1], "w": [1]}, "scenario": "s"}
    with pytest.warns(PlotWarning) as seen:
        assert figure_options(manifest, "r.npz") == ({"y": "m"}, {"y": (0.0, 3.0)}, "s")
    assert [str(w.message) for w in seen] == [
        "r.npz: manifest units of 'z' is 3, not a string; not used",
        "r.npz: manifest bounds of 'z' is ['a', 1], not [lo, hi], two numbers; not used",
        "r.npz: manifest bounds of 'w' is [1], not [lo, hi], two numbers; not used"]
    with pytest.warns(PlotWarning, match="r.npz: manifest 'bounds' is a JSON int, not an object; not used"):
        assert figure_options({"bounds": 5}, "r.npz") == ({}, {}, "")
    with pytest.raises(ResultFileError, match="r.npz: its manifest is a JSON list, not an object"):
        figure_options([1], "r.npz")

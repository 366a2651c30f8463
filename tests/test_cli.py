"""The `cosim` command as users call it: outputs, files, one-line errors and exit codes."""
from __future__ import annotations

import csv
import subprocess
import sys

import numpy as np
import pytest

from cosim.cli import main
from cosim.ssp import read_structure


def cosim(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "cosim", *args], capture_output=True, text=True, timeout=600)


def test_build_fmus_prints_one_path_per_line(tmp_path):
    out = cosim("build-fmus", "--out", str(tmp_path))
    assert out.returncode == 0, out.stderr
    paths = out.stdout.split()
    assert paths == [str(tmp_path / n) for n in ("cstr.fmu", "distillation.fmu", "distillation_col1.fmu",
                                                 "distillation_col2.fmu", "distillation_train.ssp")]
    structure = read_structure(tmp_path / "distillation_train.ssp")   # the train as a system of its columns
    assert sorted(structure.sources) == ["col1", "col2"] and structure.stop_time == 60.0


def test_info_lists_variables(cstr_fmu, capsys):
    assert main(["info", str(cstr_fmu)]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0] == "cstr.fmu: cstr (FMI 3.0, CasADi)"
    assert "ModelExchange: modelIdentifier=cstr" in lines[2] and "continuous states: 2, event indicators: 0" in lines[4]
    header = next(i for i, line in enumerate(lines) if line.split()[:2] == ["name", "causality"])
    rows = {line.split()[0]: line.split() for line in lines[header + 1:] if line.strip()}
    # name, causality, variability, type, start, unit, description: the model's values (fmus/cstr.py)
    assert rows["q"] == ["q", "input", "continuous", "Float64", "12", "L/min", "feed", "flow", "rate"]
    assert rows["k"][:6] == ["k", "parameter", "tunable", "Float64", "1.2", "1/min"]
    assert rows["V"][:6] == ["V", "parameter", "tunable", "Float64", "10", "L"]
    assert rows["cA"][:6] == ["cA", "output", "continuous", "Float64", "0.1", "mol/L"]
    assert rows["cB"][:6] == ["cB", "output", "continuous", "Float64", "1", "mol/L"]


def test_simulate_writes_time_and_every_output(cstr_fmu, tmp_path):
    target = tmp_path / "run.csv"
    assert main(["--quiet", "simulate", str(cstr_fmu), "--stop-time", "30", "--step", "1", "--input", "q=12",
                 "--start", "cA=0.5", "--start", "cB=0.5", "--out", str(target)]) == 0
    rows = list(csv.reader(open(target)))
    assert rows[0] == ["time", "cA", "cB", "u:q"]  # the applied inputs after the outputs
    assert [float(r[0]) for r in rows[1:]] == [float(t) for t in range(31)]
    assert [float(r[3]) for r in rows[1:-1]] == [12.0] * 30 and rows[-1][3] == ""
    # (0.5, 0.5) is the steady state at q = 12 (cA = q / (q + kV)): every row stays there
    values = np.array([[float(v) for v in r[1:3]] for r in rows[1:]])
    np.testing.assert_allclose(values, 0.5, rtol=0, atol=1e-9)
    # the start and input values away from the defaults are checked in test_settings_end_to_end.py


@pytest.mark.parametrize("args,needle", [
    (["info", "missing.fmu"], "missing.fmu"),
    (["simulate", "{fmu}", "--stop-time", "5", "--step", "1", "--input", "qq=1", "--out", "{out}"], "did you mean 'q'"),
    (["simulate", "{fmu}", "--stop-time", "5", "--step", "1", "--input", "cA=1", "--out", "{out}"], "cA"),
    (["simulate", "{fmu}", "--stop-time", "5.5", "--step", "1", "--out", "{out}"], "not a multiple"),
])
def test_errors_are_one_line_with_a_nonzero_exit(cstr_fmu, tmp_path, args, needle):
    out = cosim(*[a.format(fmu=cstr_fmu, out=tmp_path / "x.csv") for a in args])
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0] and "Traceback" not in out.stderr


def test_usage_errors_exit_2():
    out = cosim("simulate", "x.fmu", "--stop-time", "-1", "--step", "1", "--out", "x.csv")
    assert out.returncode == 2 and "must be > 0" in out.stderr
    assert cosim("--help").returncode == 0
    for sub in ("build-fmus", "info", "simulate"):
        assert cosim(sub, "--help").returncode == 0


def test_sweep_records_cases_and_exit_code(tmp_path):
    ok = cosim("--quiet", "sweep", "tests.sweep_cases:noisy_sum", "--grid", "n=3,4", "--grid", "seed=0,1",
               "--out", str(tmp_path / "ok"), "--workers", "2")
    assert ok.returncode == 0, ok.stderr
    assert len(list((tmp_path / "ok" / "cases").glob("*.json"))) == 4
    bad = cosim("--quiet", "sweep", "tests.sweep_cases:fail", "--grid", "n=1", "--grid", "seed=0",
                "--out", str(tmp_path / "bad"), "--workers", "0")
    assert bad.returncode == 1
    unknown = cosim("sweep", "tests.sweep_cases:nope", "--grid", "n=1", "--out", str(tmp_path / "x"))
    assert unknown.returncode == 2 and "has no function 'nope'" in unknown.stderr


def test_run_and_plot(tmp_path):
    out = cosim("run", "cstr_closed_loop", "--help")
    assert out.returncode == 0 and out.stdout.startswith("usage: cosim run cstr_closed_loop [-h]")
    wrong = cosim("run", "cstr_tabels")
    assert wrong.returncode == 2 and "did you mean 'cstr_tables'" in wrong.stderr
    listed = cosim("run", "--help").stdout.split("Scenarios:")[1].split("positional")[0]
    scenarios = [n.strip() for n in listed.split(",")]
    assert scenarios == ["cstr_closed_loop", "cstr_figures", "cstr_sweep", "cstr_tables", "distillation_figures",
                         "distillation_table4", "third_party_fmu"]
    for name in scenarios:  # every listed one answers --help (argparse formats its help texts only then)
        helped = cosim("run", name, "--help")
        assert helped.returncode == 0 and helped.stdout.startswith(f"usage: cosim run {name} [-h]"), helped.stderr
    library = cosim("run", "study")  # a module of the study layer, not a script
    assert library.returncode == 2 and "unknown scenario 'study'" in library.stderr
    missing = cosim("plot", str(tmp_path / "none.npz"))
    assert missing.returncode == 2 and "does not exist" in missing.stderr


def test_plot_draws_the_result_data(tmp_path, monkeypatch):
    """`cosim plot`: the figure's lines carry the result's outputs, held inputs and times (read before saving)."""
    import cosim.plots as plots
    from cosim.master import PIController, run_closed_loop
    from tests.doubles import FirstOrderPlant
    pi = PIController(input="u", measurement="x", setpoint=2.0, Kp=0.3, Ti=2.0, sample_time=0.5, u0=0.0)
    res = run_closed_loop(FirstOrderPlant(), pi, sample_time=0.5, n_steps=20, out_dir=tmp_path)
    figures = []
    save = plots._save
    monkeypatch.setattr(plots, "_save", lambda fig, path, title: (figures.append(fig), save(fig, path, title))[1])
    assert main(["--quiet", "plot", str(tmp_path / "result.npz"), "--outputs", "x", "--out", str(tmp_path / "p.png")]) == 0
    assert (tmp_path / "p.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    outputs_ax, inputs_ax = figures[0].axes[:2]
    (x_line,) = [line for line in outputs_ax.get_lines() if line.get_label() == "x"]
    np.testing.assert_array_equal(x_line.get_xdata(), res.time)
    np.testing.assert_array_equal(x_line.get_ydata(), res.output("x"))
    (u_line,) = [line for line in inputs_ax.get_lines() if line.get_label() == "u"]
    np.testing.assert_array_equal(u_line.get_ydata(), np.append(res.input("u"), res.input("u")[-1]))
    assert u_line.get_drawstyle() == "steps-post"  # zero-order hold
    wrong = cosim("plot", str(tmp_path / "result.npz"), "--outputs", "xx")
    assert wrong.returncode == 2 and "did you mean 'x'" in wrong.stderr

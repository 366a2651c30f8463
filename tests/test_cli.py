"""The `cosim` command as users call it: outputs, files, one-line errors and exit codes."""
from __future__ import annotations

import csv
import subprocess
import sys

import pytest

from cosim.cli import main


def cosim(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "cosim", *args], capture_output=True, text=True, timeout=600)


def test_build_fmus_prints_one_path_per_line(tmp_path):
    out = cosim("build-fmus", "--out", str(tmp_path))
    assert out.returncode == 0, out.stderr
    paths = out.stdout.split()
    assert paths == [str(tmp_path / "cstr.fmu"), str(tmp_path / "distillation.fmu")]


def test_info_lists_variables(cstr_fmu, capsys):
    assert main(["info", str(cstr_fmu)]) == 0
    text = capsys.readouterr().out
    assert "3.0" in text and "ModelExchange" in text
    for needle in ("q", "input", "tunable", "L/min", "cA", "output"):
        assert needle in text


def test_simulate_writes_time_and_every_output(cstr_fmu, tmp_path):
    target = tmp_path / "run.csv"
    assert main(["--quiet", "simulate", str(cstr_fmu), "--stop-time", "30", "--step", "1", "--input", "q=12",
                 "--start", "cA=0.5", "--start", "cB=0.5", "--out", str(target)]) == 0
    rows = list(csv.reader(open(target)))
    assert rows[0] == ["time", "cA", "cB"]
    assert len(rows) == 32 and float(rows[-1][0]) == 30.0
    # (0.5, 0.5) is the steady state at q = 12 (cA = q / (q + kV))
    assert float(rows[-1][1]) == pytest.approx(0.5, abs=1e-9)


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
    missing = cosim("plot", str(tmp_path / "none.npz"))
    assert missing.returncode == 2 and "does not exist" in missing.stderr


def test_plot_writes_a_png_of_a_result(tmp_path):
    from cosim.master import PIController, run_closed_loop
    from tests.doubles import FirstOrderPlant
    pi = PIController(input="u", measurement="x", setpoint=2.0, Kp=0.3, Ti=2.0, sample_time=0.5, u0=0.0)
    run_closed_loop(FirstOrderPlant(), pi, sample_time=0.5, n_steps=20, out_dir=tmp_path)
    out = cosim("--quiet", "plot", str(tmp_path / "result.npz"), "--outputs", "x", "--out", str(tmp_path / "p.png"))
    assert out.returncode == 0, out.stderr
    assert (tmp_path / "p.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    wrong = cosim("plot", str(tmp_path / "result.npz"), "--outputs", "xx")
    assert wrong.returncode == 2 and "did you mean 'x'" in wrong.stderr

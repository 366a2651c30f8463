"""`cosim simulate` and `cosim info` on third-party FMUs as their exporters meant them (issue 32), run as a user
runs them (a child process): --no-validate as FMPy's validate=False, --allow-nonfinite recording and counting
non-finite outputs, the FMU's DefaultExperiment as the defaults of --stop-time, --step and --rtol, and every
input recorded (u:NAME) whether an option sets it or not."""
from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import fmpy
import numpy as np
import pytest

from tests.fmu_factory import edited

ROOT = Path(__file__).resolve().parents[1]


def cosim(*args: str | Path) -> subprocess.CompletedProcess:
    """`python -m cosim ARGS` with this checkout first on the path."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    return subprocess.run([sys.executable, "-m", "cosim", *map(str, args)], capture_output=True, text=True,
                          timeout=300, env=env)


def one_line(out: subprocess.CompletedProcess, code: int, *needles: str) -> None:
    assert out.returncode == code, (out.returncode, out.stderr)
    assert out.stderr.count("\n") == 1 and "Traceback" not in out.stderr, out.stderr
    for needle in needles:
        assert needle in out.stderr, out.stderr


def read_csv(path: Path) -> tuple[list[str], list[list[str]]]:
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    return rows[0], rows[1:]


def column(path: Path, name: str) -> np.ndarray:
    header, rows = read_csv(path)
    return np.array([float(row[header.index(name)]) for row in rows])


@pytest.fixture
def models(c_fmus: dict[str, Path], faults_fmu: Path) -> dict[str, Path]:
    """The factory FMUs these tests edit: timer (FMI 2 ME, x' = a * gain + u, a = +-1 toggled every 0.5), blowup
    (FMI 2 ME, x' = x^2 from x(0) = 1) and faults (FMI 2 CS, y = 1 / (t - pole))."""
    return {"timer": c_fmus["timer"], "blowup": c_fmus["blowup"], "faults": faults_fmu}


GAIN = '<ScalarVariable name="gain" valueReference="5" causality="input" variability="discrete"><Integer start="1"/>'


def test_no_validate_runs_what_only_fmpy_validation_refuses(models: dict[str, Path], tmp_path: Path) -> None:
    """An Integer input declared continuous: fmpy's validation refuses it (so do simulate and info, one line
    naming the variable and --no-validate); with --no-validate both run it, the numbers FMPy's validate=False
    gives (x' = a * gain + u: 2 up to t = 0.5, where a turns -1, then 0)."""
    path = edited(models["timer"], tmp_path / "intcont.fmu", lambda xml: xml.replace(
        GAIN, GAIN.replace('variability="discrete"', 'variability="continuous"')))
    out = tmp_path / "x.csv"
    refused = 'intcont.fmu: invalid modelDescription.xml: The variable "gain" (line 10) is of type Integer and ' \
              'must have variability != "continuous". (fmpy\'s validation; validate=False, or cosim --no-validate, ' \
              'skips it)'
    one_line(cosim("simulate", path, "--stop-time", "1", "--step", "0.25", "--out", out), 2, refused)
    one_line(cosim("info", path), 2, refused)
    assert not out.exists()
    done = cosim("--quiet", "simulate", path, "--stop-time", "1", "--step", "0.25", "--input", "u=1", "--rtol",
                 "1e-10", "--no-validate", "--out", out)
    assert done.returncode == 0 and done.stderr == "", done.stderr
    ref = fmpy.simulate_fmu(str(path), validate=False, stop_time=1.0, output_interval=0.25, relative_tolerance=1e-10,
                            start_values={"u": 1.0}, record_events=False)
    np.testing.assert_allclose(column(out, "x"), ref["x"], rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(column(out, "x"), [0.0, 0.5, 1.0, 1.0, 1.0], rtol=1e-6, atol=1e-9)
    listed = cosim("info", path, "--no-validate")
    assert listed.returncode == 0 and listed.stderr == "", listed.stderr
    assert any(line.split()[:4] == ["gain", "input", "continuous", "Integer"] for line in listed.stdout.splitlines())


def test_every_input_is_recorded_without_input_options(models: dict[str, Path], tmp_path: Path) -> None:
    """No --input: the CSV still records the inputs applied, each at its declared start (u = 0.0, gain = 1), and
    the run is the one with nothing set: x' = a * gain + u = +-1, a flipping every 0.5, so x = 0, 0.5, 0, ..."""
    out = tmp_path / "free.csv"
    done = cosim("simulate", models["timer"], "--stop-time", "2", "--step", "0.5", "--out", out)
    assert done.returncode == 0 and done.stderr == "", done.stderr
    assert done.stdout == f"wrote 5 rows x 2 outputs and 2 inputs to {out}\n"
    header, rows = read_csv(out)
    assert header == ["time", "x", "a", "u:u", "u:gain"]
    assert [row[3:] for row in rows] == [["0.0", "1.0"]] * 4 + [["", ""]]  # nothing is applied at the last instant
    np.testing.assert_allclose(column(out, "x"), [0.0, 0.5, 0.0, 0.5, 0.0], rtol=0, atol=1e-7)


def test_no_validate_silences_the_enumeration_warning(models: dict[str, Path], tmp_path: Path) -> None:
    """An Enumeration declared continuous runs with one warning naming the FMU and the variable; --no-validate
    (fmpy's validation off) runs it without, to the same numbers."""
    enum_type = ('<TypeDefinitions><SimpleType name="Gain"><Enumeration><Item name="off" value="0"/>'
                 '<Item name="on" value="1"/><Item name="double" value="2"/></Enumeration></SimpleType>'
                 '</TypeDefinitions>\n  <ModelVariables>')
    path = edited(models["timer"], tmp_path / "enum.fmu", lambda xml: xml.replace(
        GAIN, GAIN.replace('variability="discrete"><Integer start="1"/>',
                           'variability="continuous"><Enumeration declaredType="Gain" start="2"/>')).replace(
        "<ModelVariables>", enum_type, 1))
    run = ("--quiet", "simulate", path, "--stop-time", "1", "--step", "0.5", "--input", "u=1")
    warned = cosim(*run, "--out", tmp_path / "a.csv")
    one_line(warned, 0, "cosim simulate: warning: enum.fmu: variable 'gain' is an Enumeration declared "
                        "variability='continuous'")
    quiet = cosim(*run, "--no-validate", "--out", tmp_path / "b.csv")
    assert quiet.returncode == 0 and quiet.stderr == "", quiet.stderr
    assert (tmp_path / "a.csv").read_text() == (tmp_path / "b.csv").read_text()
    # x' = a * gain + u: the binary holds gain = 1 whatever this edited XML declares (start 2); the run records
    # gain at its declared start and writes it (FMUPlant does not take a declared start for what the instance holds),
    # so the FMU computes with what the CSV says: x(0.5) = 0.5 (2 + 1); FMPy leaves gain unset: 0.5 (1 + 1)
    assert column(tmp_path / "b.csv", "x")[1] == pytest.approx(1.5, rel=1e-6)
    assert read_csv(tmp_path / "b.csv")[1][0][-2:] == ["1.0", "2.0"]  # u:u, then u:gain (declared start)
    assert fmpy.simulate_fmu(str(path), stop_time=0.5, output_interval=0.5, input=np.array(
        [(0.0, 1.0)], dtype=[("time", float), ("u", float)]), validate=False)["x"][-1] == pytest.approx(1.0, rel=1e-6)


def test_allow_nonfinite_records_and_counts(models: dict[str, Path], tmp_path: Path) -> None:
    """y = 1/(t - 1) is infinite at t = 1: by default the run stops there (exit 1, one line, the rows before it
    kept, the manifest "failed" with the error); with --allow-nonfinite it goes on, that cell is nan, the others
    are FMPy's, stderr and the manifest say so (allow_nonfinite true, nonfinite_steps 1)."""
    path, out, manifest = models["faults"], tmp_path / "y.csv", tmp_path / "y.json"
    run = ("simulate", path, "--stop-time", "2", "--step", "0.25", "--start", "pole=1", "--input", "u=1")
    one_line(cosim(*run, "--out", out, "--manifest", manifest), 1, "faults.fmu: non-finite output(s) y=inf at "
                                                                   "t=1.0; the 4 rows up to t=0.75 are in")
    failed = json.loads(manifest.read_text())
    assert failed["status"] == "failed" and "y=inf at t=1.0" in failed["error"] and failed["allow_nonfinite"] is False
    assert len(read_csv(out)[1]) == 4 and "nonfinite_steps" not in failed
    one_line(cosim(*run, "--out", out, "--manifest", out), 2, "is the --out file; give the manifest a name of its own")
    done = cosim("--quiet", *run, "--allow-nonfinite", "--out", out, "--manifest", manifest)
    one_line(done, 0, "cosim simulate: 1 step had non-finite outputs, recorded as nan (--allow-nonfinite)")
    y = column(out, "y")
    ref = fmpy.simulate_fmu(str(path), start_values={"pole": 1.0, "u": 1.0}, stop_time=2.0, output_interval=0.25)
    assert len(y) == 9 and np.isnan(y[4]) and np.isinf(ref["y"][4])
    np.testing.assert_allclose(np.delete(y, 4), np.delete(ref["y"], 4), rtol=1e-12)
    record = json.loads(manifest.read_text())
    assert record["allow_nonfinite"] is True and record["nonfinite_steps"] == 1 and record["status"] == "completed"


DEFAULT_EXPERIMENT = '  <DefaultExperiment startTime="{start}" stopTime="0.5" stepSize="0.05" tolerance="1e-4"/>\n'


def test_default_experiment_gives_the_defaults(models: dict[str, Path], tmp_path: Path) -> None:
    """stopTime 0.5, stepSize 0.05, tolerance 1e-4 (today's defaults: none, none, 1e-8) stand in for options not
    given: 11 rows to t = 0.5, the same file as with the options spelled out, and CVode at rtol 1e-4 (x = 1/(1-t):
    an error near 1e-3 at t = 0.5, against 1e-6 at --rtol 1e-8). The manifest says where each value came from."""
    path = edited(models["blowup"], tmp_path / "de.fmu", lambda xml: xml.replace(
        "  <ModelVariables>", DEFAULT_EXPERIMENT.format(start=0) + "  <ModelVariables>"))
    implied, spelled, tight = tmp_path / "implied.csv", tmp_path / "spelled.csv", tmp_path / "tight.csv"
    done = cosim("simulate", path, "--out", implied, "--manifest", tmp_path / "m.json")
    assert done.returncode == 0 and done.stderr == "", done.stderr
    assert done.stdout == f"wrote 11 rows x 1 outputs and 0 inputs to {implied}\n"
    for out, options in ((spelled, ("--stop-time", "0.5", "--step", "0.05", "--rtol", "1e-4")),
                         (tight, ("--rtol", "1e-8"))):
        assert cosim("--quiet", "simulate", path, *options, "--out", out).returncode == 0
    assert implied.read_text() == spelled.read_text()
    t = column(implied, "time")
    np.testing.assert_allclose(t, np.arange(11) * 0.05, rtol=0, atol=1e-15)
    loose_error = np.max(np.abs(column(implied, "x") - 1 / (1 - t)))
    tight_error = np.max(np.abs(column(tight, "x") - 1 / (1 - t)))
    assert 1e-4 < loose_error < 1e-2 and tight_error < 1e-5
    record = json.loads((tmp_path / "m.json").read_text())
    assert record["experiment"] == {"start_time": 0.0, "stop_time": 0.5, "step": 0.05, "rtol": 1e-4, "from": {
        "start-time": "DefaultExperiment", "stop-time": "DefaultExperiment", "step": "DefaultExperiment",
        "rtol": "DefaultExperiment"}}
    assert record["rtol"] == 1e-4 and record["n_steps"] == 10


def test_default_experiment_missing_or_unusable(models: dict[str, Path], tmp_path: Path) -> None:
    """No DefaultExperiment: --stop-time and --step are required, as before, named. A startTime other than 0 is
    where the run starts (as FMPy's), unless --start-time says otherwise; a stepSize that does not divide the run
    is named as the FMU's."""
    one_line(cosim("simulate", models["blowup"], "--step", "0.1", "--out", tmp_path / "x.csv"), 2,
             "--stop-time is required: blowup.fmu declares no DefaultExperiment stopTime")
    late = edited(models["blowup"], tmp_path / "late.fmu", lambda xml: xml.replace(
        "  <ModelVariables>", DEFAULT_EXPERIMENT.format(start=0.1) + "  <ModelVariables>"))
    done = cosim("--quiet", "simulate", late, "--out", tmp_path / "late.csv")
    assert done.returncode == 0 and done.stderr == "", done.stderr
    np.testing.assert_allclose(column(tmp_path / "late.csv", "time"), 0.1 + 0.05 * np.arange(9), rtol=0, atol=1e-12)
    ref = fmpy.simulate_fmu(str(late), output_interval=0.05)  # FMPy starts at the startTime too
    np.testing.assert_allclose(column(tmp_path / "late.csv", "x"), ref["x"], rtol=1e-3)  # its tolerance, 1e-4
    done = cosim("--quiet", "simulate", late, "--start-time", "0", "--out", tmp_path / "early.csv")
    assert done.returncode == 0 and column(tmp_path / "early.csv", "time")[0] == 0.0
    one_line(cosim("simulate", late, "--step", "0.3", "--out", tmp_path / "x.csv"), 2,
             "stopTime 0.5 (the DefaultExperiment; --stop-time overrides it) after startTime 0.1 (the "
             "DefaultExperiment; --start-time overrides it) is not a multiple of --step 0.3")
    one_line(cosim("simulate", late, "--start-time", "0.5", "--out", tmp_path / "x.csv"), 2,
             "stopTime 0.5 (the DefaultExperiment; --stop-time overrides it) is not after --start-time 0.5")

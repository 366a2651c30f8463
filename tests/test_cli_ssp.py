"""`cosim simulate` and `cosim info` on a system of FMUs (an .ssp), as a user runs them (a child process): the
CSV columns COMPONENT.VARIABLE and numbers equal to the System run in this process, the algorithm options passed
through (strong coupling against the analytic solution), the manifest's digests and settings, and a bad SSP
refused with one line (exit 2) before any run."""
from __future__ import annotations

import csv
import hashlib
import json
import os
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

from cosim.master import ConstantInput, run_closed_loop
from cosim.plants.system import Connection, System
from cosim.ssp import SSD_ENTRY, describe, load_ssp, structure_of, write_ssp
from tests.fmu_factory import coupled_me_fmu, cs_system_fmu
from tests.test_strong_coupling import P, X0, analytic, relative

ROOT = Path(__file__).resolve().parents[1]
CONNECTIONS = [Connection("osc.x", "fb.u", factor=2.0, offset=0.25), Connection("fb.y", "osc.u")]
BINDINGS = {"fb.k": -0.5, "osc.mu": 1.5}


def cosim(*args: str | Path, cwd: Path | None = None) -> subprocess.CompletedProcess:
    """`python -m cosim ARGS` with this checkout first on the path."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    return subprocess.run([sys.executable, "-m", "cosim", *map(str, args)], capture_output=True, text=True,
                          timeout=300, cwd=cwd, env=env)


def one_line(out: subprocess.CompletedProcess, code: int, *needles: str) -> None:
    assert out.returncode == code, (out.returncode, out.stderr)
    assert out.stderr.count("\n") == 1 and "Traceback" not in out.stderr, out.stderr
    for needle in needles:
        assert needle in out.stderr, out.stderr


@pytest.fixture(scope="module")
def fmus(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    out = tmp_path_factory.mktemp("cli_ssp_fmus")
    return {"osc": cs_system_fmu("vdp", out), "fb": cs_system_fmu("gain", out)}


@pytest.fixture(scope="module")
def ssp(fmus: dict[str, Path], tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The Van der Pol oscillator with a gain in feedback (as tests/test_ssp.py writes it), stopTime 2."""
    with System.from_fmus(fmus, CONNECTIONS) as s:
        structure = structure_of(s, {n: f"resources/{n}.fmu" for n in fmus}, name="vdp_feedback",
                                 parameters=BINDINGS, start_time=0.0, stop_time=2.0)
    return write_ssp(tmp_path_factory.mktemp("cli_ssp") / "vdp.ssp", structure, fmus)


def read_csv(path: Path) -> tuple[list[str], np.ndarray]:
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    return rows[0], np.array([[float(v) if v else np.nan for v in row] for row in rows[1:]])


def in_process(ssp: Path, n_steps: int, h: float, inputs: dict[str, float] | None = None,
               start: dict[str, float] | None = None, **options: object) -> np.ndarray:
    """time and outputs of the same run made here, with load_ssp and the master."""
    with load_ssp(ssp, **options) as system:
        res = run_closed_loop(system, ConstantInput(inputs or {}), sample_time=h, n_steps=n_steps,
                              start_values={**(inputs or {}), **(start or {})})
    return np.column_stack([res.time, res.outputs])


def test_simulate_an_ssp_writes_component_variables(ssp: Path, fmus: dict[str, Path], tmp_path: Path) -> None:
    """stopTime 2 from the SSD's DefaultExperiment, 200 steps of 0.01: the columns are COMPONENT.VARIABLE and the
    numbers are those of the System run here (Jacobi, isolated components against in-process: bit for bit)."""
    out, manifest = tmp_path / "run.csv", tmp_path / "run.json"
    done = cosim("simulate", ssp, "--step", "0.01", "--out", out, "--manifest", manifest)
    assert done.returncode == 0 and done.stderr == "", done.stderr
    assert done.stdout == f"wrote 201 rows x 3 outputs and 1 inputs to {out}\n"
    header, table = read_csv(out)
    assert header == ["time", "osc.x", "osc.v", "fb.y", "u:fb.hold"]  # the free input, at its declared start
    np.testing.assert_array_equal(table[:, :4], in_process(ssp, 200, 0.01, step_size=0.01))
    assert (table[:-1, 4] == 0.0).all() and np.isnan(table[-1, 4])
    assert table[-1, 0] == pytest.approx(2.0, abs=1e-12)
    record = json.loads(manifest.read_text())
    assert record["ssp_sha256"] == hashlib.sha256(ssp.read_bytes()).hexdigest()
    assert record["components"] == {n: {"source": f"resources/{n}.fmu",
                                        "sha256": hashlib.sha256(f.read_bytes()).hexdigest()}
                                    for n, f in fmus.items()}
    assert (record["algorithm"], record["step_size"], record["algebraic_loops"]) == ("jacobi", 0.01, "refuse")
    assert (record["loop_tolerance"], record["loop_max_iterations"]) == (1e-10, 100)
    assert record["experiment"]["from"] == {"start-time": "DefaultExperiment", "stop-time": "DefaultExperiment",
                                            "step": "command line", "rtol": "default"}
    assert record["status"] == "completed" and record["n_steps"] == 200 and record["plant"] == "System"


def test_algorithm_and_step_size_are_passed_through(ssp: Path, tmp_path: Path) -> None:
    """Gauss-Seidel on 1 ms communication steps, sampled every 0.05: the System's run with those settings, and
    not the Jacobi one (the feedback makes the order matter)."""
    out = tmp_path / "gs.csv"
    done = cosim("--quiet", "simulate", ssp, "--step", "0.05", "--stop-time", "1", "--algorithm", "gauss-seidel",
                 "--step-size", "0.001", "--out", out, "--in-process")
    assert done.returncode == 0, done.stderr
    table = read_csv(out)[1][:, :4]  # time and outputs (u:fb.hold, at its start, is the last column)
    np.testing.assert_array_equal(table, in_process(ssp, 20, 0.05, algorithm="gauss-seidel", step_size=0.001))
    jacobi = in_process(ssp, 20, 0.05, algorithm="jacobi", step_size=0.001)
    assert np.max(np.abs(table - jacobi)) > 1e-4


def test_system_inputs_and_start_values(ssp: Path, tmp_path: Path) -> None:
    """--input sets the free input fb.hold (recorded as u:fb.hold): the gain then outputs its offset b, which
    --start sets (y = b while hold, fmu_sources/fmi2_cs_system.c)."""
    out = tmp_path / "in.csv"
    done = cosim("--quiet", "simulate", ssp, "--step", "0.1", "--input", "fb.hold=1", "--start", "fb.b=0.3",
                 "--out", out)
    assert done.returncode == 0, done.stderr
    header, table = read_csv(out)
    assert header == ["time", "osc.x", "osc.v", "fb.y", "u:fb.hold"]
    np.testing.assert_array_equal(table[:, :4], in_process(ssp, 20, 0.1, {"fb.hold": 1.0}, {"fb.b": 0.3},
                                                           step_size=0.1))
    assert (table[:, 3] == 0.3).all() and (table[:-1, 4] == 1.0).all()
    free = in_process(ssp, 20, 0.1, step_size=0.1)
    assert np.max(np.abs(table[:, 1:3] - free[:, 1:3])) > 1e-2   # the oscillator felt the held 0.3


@pytest.fixture(scope="module")
def lags(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Two Model Exchange `lag` FMUs wired as tests/test_strong_coupling.py wires them (b.x -> a.u, 0.5 a.y + 0.1
    -> b.u), written as an SSP with its parameters and initial states as bindings."""
    out = tmp_path_factory.mktemp("cli_lags")
    lag = coupled_me_fmu("lag", out)
    wires = [Connection("b.x", "a.u"), Connection("a.y", "b.u", factor=P["f"], offset=P["o"])]
    bindings = {"a.x": X0[0], "b.x": X0[1], "a.k": P["k1"], "a.b": P["b1"], "a.d": P["d1"], "b.k": P["k2"],
                "b.b": P["b2"], "b.d": P["d2"]}
    with System.from_fmus({"a": lag, "b": lag}, wires) as s:
        structure = structure_of(s, {"a": "resources/a.fmu", "b": "resources/b.fmu"}, name="lags",
                                 parameters=bindings, start_time=0.0, stop_time=5.0)
    return write_ssp(out / "lags.ssp", structure, {"a": lag, "b": lag})


def test_strong_coupling_from_the_command_line(lags: Path, tmp_path: Path) -> None:
    """`--algorithm strong`: the two lags' states in one CVODE (in this process, whatever --in-process says),
    equal to the analytic solution within the integrator's tolerance (rtol 1e-8: measured 2.4e-7 relative, the
    bound 1e-6 of tests/test_strong_coupling.py); Jacobi on the same 0.1 steps is off by 0.11."""
    strong, jacobi = tmp_path / "strong.csv", tmp_path / "jacobi.csv"
    done = cosim("--quiet", "simulate", lags, "--step", "0.1", "--algorithm", "strong", "--out", strong,
                 "--manifest", tmp_path / "m.json")
    assert done.returncode == 0 and done.stderr == "", done.stderr
    header, table = read_csv(strong)
    assert header == ["time", "a.x", "a.y", "b.x", "b.y"] and len(table) == 51
    exact = analytic(P, table[:, 0])
    assert relative(table[:, [1, 3]], exact) < 1e-6   # relative to |x| floored at 0.1: b.x crosses zero
    record = json.loads((tmp_path / "m.json").read_text())
    assert (record["algorithm"], record["isolated"]) == ("strong", False)
    assert cosim("--quiet", "simulate", lags, "--step", "0.1", "--out", jacobi).returncode == 0
    assert relative(read_csv(jacobi)[1][:, [1, 3]], exact) > 1e-3


def test_strong_coupling_names_what_it_refuses(ssp: Path, tmp_path: Path) -> None:
    """Co-Simulation components cannot share one integrator: the System's refusal, one line, exit 2."""
    one_line(cosim("simulate", ssp, "--step", "0.1", "--algorithm", "strong", "--out", tmp_path / "s.csv"), 2,
             "algorithm='strong' integrates in-process Model Exchange FMUPlants together; component 'osc'")


def test_info_of_an_ssp_is_its_description(ssp: Path) -> None:
    done = cosim("info", ssp)
    assert done.returncode == 0 and done.stderr == "", done.stderr
    assert done.stdout == describe(ssp) + "\n"
    assert "  connection osc.x -> fb.u  (factor 2, offset 0.25)" in done.stdout.splitlines()
    one_line(cosim("info", ssp, "--causality", "input"), 2, "--all and --causality list an FMU's variables; "
                                                            "vdp.ssp is a system")


def rewrite(ssp: Path, out: Path, edit=lambda xml: xml, drop: str | None = None,
            replace: dict[str, bytes] | None = None) -> Path:
    """A copy of `ssp` with its SSD edited, an entry dropped, or entries' bytes replaced."""
    with zipfile.ZipFile(ssp) as zin, zipfile.ZipFile(out, "w") as zout:
        for info in zin.infolist():
            if info.filename == drop:
                continue
            data = (replace or {}).get(info.filename, zin.read(info))
            zout.writestr(info.filename, edit(data.decode()).encode() if info.filename == SSD_ENTRY else data)
    return out


@pytest.mark.parametrize("change, needle", [
    ({"drop": "resources/fb.fmu"}, "bad.ssp: component 'fb' source 'resources/fb.fmu' is missing from the archive"),
    ({"edit": lambda x: x.replace('endConnector="u"', 'endConnector="uu"', 1)},
     "bad.ssp: connection osc.x -> fb.uu: component 'fb' declares no connector 'uu' (did you mean 'u'?) in the SSD"),
    ({"edit": lambda x: x.replace('name="hold"', 'name="hol"')},
     "bad.ssp: component 'fb' connector 'hol' is not a variable of resources/fb.fmu (did you mean 'hold'?)"),
    ({"replace": {"resources/fb.fmu": b"not a zip"}},
     "bad.ssp: component 'fb' source 'resources/fb.fmu' is not a usable FMU: 'resources/fb.fmu' is not an FMU: "
     "not a zip archive"),
    ({"edit": lambda x: x.replace("</ssd:System>", "<ssd:System")}, "bad.ssp: SystemStructure.ssd is not "
                                                                    "well-formed XML"),
    ({"drop": SSD_ENTRY}, "bad.ssp: no SystemStructure.ssd at the top level of the archive"),
])
def test_a_bad_ssp_is_one_line_before_the_run(ssp: Path, tmp_path: Path, change: dict, needle: str) -> None:
    """exit 2, one line naming the file and the component, connector or entry at fault; nothing written."""
    bad = rewrite(ssp, tmp_path / "bad.ssp", **change)
    out = tmp_path / "out"
    out.mkdir()
    one_line(cosim("simulate", bad, "--step", "0.1", "--out", out / "x.csv", "--manifest", out / "x.json"), 2,
             needle)
    assert list(out.iterdir()) == []


def test_ssp_file_errors_say_ssp(tmp_path: Path) -> None:
    one_line(cosim("info", tmp_path / "missing.ssp"), 2, f"SSP file '{tmp_path / 'missing.ssp'}' does not exist")
    (tmp_path / "folder.ssp").mkdir()
    one_line(cosim("simulate", tmp_path / "folder.ssp", "--step", "1", "--out", tmp_path / "x.csv"), 2,
             "is a directory; give the .ssp file itself (a zip archive), not an extracted SSP folder")
    (tmp_path / "text.ssp").write_text("not a zip")
    one_line(cosim("info", tmp_path / "text.ssp"), 2, f"'{tmp_path / 'text.ssp'}' is not an SSP: not a zip archive")


def test_a_system_needs_a_step_and_an_fmu_takes_no_system_options(ssp: Path, c3_fmus: dict[str, Path],
                                                                  tmp_path: Path) -> None:
    """An SSD declares no step size: --step (or --step-size) is required, and says so. The system options on
    one FMU are refused naming them."""
    one_line(cosim("simulate", ssp, "--out", tmp_path / "x.csv"), 2,
             "--step is required: vdp.ssp declares no DefaultExperiment stepSize")
    done = cosim("--quiet", "simulate", ssp, "--step-size", "0.5", "--out", tmp_path / "x.csv")
    assert done.returncode == 0, done.stderr
    assert read_csv(tmp_path / "x.csv")[1][:, 0].tolist() == [0.0, 0.5, 1.0, 1.5, 2.0]
    one_line(cosim("simulate", c3_fmus["feedthrough"], "--algebraic-loops", "iterate", "--out", tmp_path / "y.csv"),
             2, "--algebraic-loops: it applies to a system of FMUs (an .ssp or .ssd); feedthrough.fmu is one FMU")

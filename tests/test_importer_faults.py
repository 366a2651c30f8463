"""The importer against the faults of real third-party FMUs (issue 32), each on a factory FMU that has it, compared
with FMPy where FMPy runs it: a faulty or failing fmi2Reset, a Co-Simulation FMU whose derivative list is
incomplete, an Enumeration declared continuous, a binary not named after the modelIdentifier, an FMU that checks
its fixed communication step exactly, a pre-release FMI version, and outputs that are legitimately infinite.
"""
from __future__ import annotations

import warnings
import zipfile
from pathlib import Path

import fmpy
import numpy as np
import pytest
from fmpy.model_description import ValidationError

from cosim.errors import FMUFileError, FMUPlatformError, ModelDescriptionWarning, SimulationError
from cosim.master import ConstantInput, run_closed_loop
from cosim.plants import FMUPlant
from cosim.plants.fmu import describe
from tests.fmu_factory import edited, rezip


def _fmpy(path: Path, **options: object) -> np.ndarray:
    return fmpy.simulate_fmu(str(path), **options)


def test_a_fresh_instance_is_not_reset_before_its_first_run(faults_fmu: Path) -> None:
    """reset_fault=1: fmi2Reset leaves x at 42. The master's reset before the first run does not call it (the
    plant is as its initialization left it), so the run is FMPy's, which instantiates afresh."""
    start = {"reset_fault": 1.0, "u": 2.0}
    ref = _fmpy(faults_fmu, start_values=start, stop_time=2.0, output_interval=0.25)
    with FMUPlant(faults_fmu, start_values=start) as plant:
        res = run_closed_loop(plant, ConstantInput({"u": 2.0}), sample_time=0.25, n_steps=8)
        np.testing.assert_allclose(res.outputs[:, 0], ref["x"], rtol=1e-12, atol=0)
        np.testing.assert_allclose(res.outputs[:, 0], 2.0 * ref["time"], rtol=1e-12, atol=0)
    with FMUPlant(faults_fmu, start_values=start) as plant:  # other start values before any step: a new instance
        plant.reset({"u": 3.0})
        plant.advance(1.0)
        assert plant.get_outputs(["x"])[0] == 3.0


def test_a_refused_reset_instantiates_afresh(faults_fmu: Path) -> None:
    """reset_fault=2: fmi2Reset returns fmi2Error; the second run opens a new instance and repeats the first."""
    with FMUPlant(faults_fmu, start_values={"reset_fault": 2.0}) as plant:
        runs = []
        for _ in range(2):
            plant.reset({"u": 0.5})
            for t in (0.5, 1.0, 1.5):
                plant.advance(t)
            runs.append(plant.get_outputs())
            assert plant.time == 1.5
        assert any("fmi2Reset is not supported" in line for line in plant.log)
    np.testing.assert_array_equal(runs[0], runs[1])
    assert runs[0][0] == 0.75


def test_co_simulation_takes_the_derivative_list_as_informative(c3_fmus: dict[str, Path], tmp_path: Path) -> None:
    """der(x) without its derivative attribute: refused for Model Exchange (the states would be wrong), run as
    Co-Simulation as FMPy runs it; `describe` lists it (was an AttributeError)."""
    path = edited(c3_fmus["feedthrough"], tmp_path / "noattr.fmu",
                   lambda xml: xml.replace(' derivative="0"', ""))
    with pytest.raises(FMUFileError, match=r"noattr.fmu: ModelStructure lists 'der\(x\)' \(valueReference 1\) as "
                                           r"a state derivative, but it has no derivative attribute"):
        FMUPlant(path)
    ref = _fmpy(path, fmi_type="CoSimulation", start_values={"u": 0.5}, stop_time=2.0, output_interval=0.5)
    with FMUPlant(path, interface="CoSimulation", start_values={"u": 0.5}) as plant:
        ys = [plant.get_outputs(["x", "y"])]
        for t in (0.5, 1.0, 1.5, 2.0):
            plant.advance(t)
            ys.append(plant.get_outputs(["x", "y"]))
    np.testing.assert_allclose(np.array(ys), np.column_stack([ref["x"], ref["y"]]), rtol=1e-12, atol=1e-15)
    assert "der(x)" in describe(path, everything=True)


def test_an_enumeration_declared_continuous_is_a_warning_once(c_fmus: dict[str, Path], tmp_path: Path) -> None:
    """FMI allows only Real variables to be continuous; the numbers do not depend on it: one warning naming the
    FMU and the variable, then the run FMPy gives with validate=False (validate=False here: no warning)."""
    enum_type = ('<TypeDefinitions><SimpleType name="Gain"><Enumeration><Item name="off" value="0"/>'
                 '<Item name="on" value="1"/><Item name="double" value="2"/></Enumeration></SimpleType>'
                 '</TypeDefinitions>\n  <ModelVariables>')
    path = edited(c_fmus["timer"], tmp_path / "enum.fmu", lambda xml: xml.replace(
        '<ScalarVariable name="gain" valueReference="5" causality="input" variability="discrete"><Integer start="1"/>',
        '<ScalarVariable name="gain" valueReference="5" causality="input" variability="continuous">'
        '<Enumeration declaredType="Gain" start="2"/>').replace("<ModelVariables>", enum_type, 1))
    with pytest.raises(ValidationError, match="Enumeration and must have variability"):
        _fmpy(path, stop_time=1.0)
    ref = _fmpy(path, validate=False, stop_time=1.0, output_interval=0.25, relative_tolerance=1e-10,
                record_events=False, start_values={"u": 1.0})
    with pytest.warns(ModelDescriptionWarning, match=r"enum.fmu: variable 'gain' is an Enumeration declared "
                                                     r"variability='continuous'"):
        plant = FMUPlant(path, start_values={"u": 1.0})
    with plant, warnings.catch_warnings():
        warnings.simplefilter("error")
        FMUPlant(path).close()  # the same FMU again: no second warning
        FMUPlant(tmp_path / "enum.fmu", validate=False).close()
        xs = [plant.get_outputs(["x"])[0]]
        for t in (0.25, 0.5, 0.75, 1.0):
            plant.advance(t)
            xs.append(plant.get_outputs(["x"])[0])
    np.testing.assert_allclose(xs, ref["x"], rtol=1e-6, atol=1e-9)
    assert xs[2] == pytest.approx(1.0, rel=1e-6)  # x' = gain * u = 2 up to t = 0.5: the Enumeration's start 2


def test_a_binary_not_named_after_the_model_identifier(faults_fmu: Path, tmp_path: Path) -> None:
    """The message names the expected file and what binaries/PLATFORM/ holds."""
    path = rezip(faults_fmu, tmp_path / "renamed.fmu", rename=lambda n: n.replace("/faults.so", "/libfaults.so"))
    with pytest.raises(FMUPlatformError, match=rf"renamed.fmu: no binary for this platform \(binaries/"
                                               rf"{fmpy.platform}/faults.so\); the FMU has: {fmpy.platform}; "
                                               rf"binaries/{fmpy.platform}/ holds libfaults.so, but the binary must "
                                               rf"be named after the modelIdentifier: faults.so"):
        FMUPlant(path)


def test_do_step_takes_the_same_h_at_every_step(faults_fmu: Path) -> None:
    """fixed_step=0.1: the FMU refuses any other h. FMPy's h (a difference of float times) is refused at its
    third step; the master's instants n * 0.1 give doStep h = 0.1 exactly at every one of 30 steps."""
    with pytest.raises(Exception, match="fmi2DoStep failed"):
        _fmpy(faults_fmu, start_values={"fixed_step": 0.1}, stop_time=3.0, output_interval=0.1)
    with FMUPlant(faults_fmu, start_values={"fixed_step": 0.1}) as plant:
        res = run_closed_loop(plant, ConstantInput({"u": 1.0}), sample_time=0.1, n_steps=30)
    assert res.outputs.shape == (31, 2)
    np.testing.assert_allclose(res.outputs[:, 0], np.arange(31) * 0.1, rtol=1e-13, atol=1e-15)


def test_do_step_from_a_start_time_takes_the_decimal_h(faults_fmu: Path) -> None:
    """From t = 0.3 the first step's float difference 0.4 - 0.3 is 0.10000000000000003: doStep gets its shortest
    decimal 0.1 (0.3 + 0.1 is 0.4 exactly), which the fixed_step=0.1 FMU takes, and the same h after it."""
    assert 0.4 - 0.3 != 0.1 and 0.3 + 0.1 == 0.4
    with FMUPlant(faults_fmu, start_values={"fixed_step": 0.1}) as plant:
        res = run_closed_loop(plant, ConstantInput({"u": 1.0}), sample_time=0.1, n_steps=5, start_time=0.3)
    np.testing.assert_allclose(res.time, 0.3 + 0.1 * np.arange(6), rtol=0, atol=1e-15)
    np.testing.assert_allclose(res.outputs[:, 0], 0.1 * np.arange(6), rtol=1e-13, atol=1e-15)  # x' = u = 1


def test_a_pre_release_fmi_version(c3_fmus: dict[str, Path], c_fmus: dict[str, Path], tmp_path: Path) -> None:
    """'3.0-beta.2' runs as FMI 3.0 (as FMPy runs it) with one warning naming it; '2.0-rc1' is refused naming
    the declared and the supported versions."""
    beta = edited(c3_fmus["feedthrough"], tmp_path / "beta.fmu",
                   lambda xml: xml.replace('fmiVersion="3.0"', 'fmiVersion="3.0-beta.2"'))
    ref = _fmpy(beta, start_values={"u": 1.0}, stop_time=1.0, output_interval=1.0, relative_tolerance=1e-10)
    with pytest.warns(ModelDescriptionWarning, match=r"beta.fmu: fmiVersion='3.0-beta.2' is a pre-release of FMI "
                                                     r"3.0; it is run as FMI 3"):
        plant = FMUPlant(beta, start_values={"u": 1.0})
    with plant:
        plant.advance(1.0)
        np.testing.assert_allclose(plant.get_outputs(["x"]), ref["x"][-1:], rtol=1e-6)
    rc = edited(c_fmus["ball"], tmp_path / "rc.fmu", lambda xml: xml.replace('fmiVersion="2.0"',
                                                                              'fmiVersion="2.0-rc1"'))
    with pytest.raises(FMUFileError, match=r"rc.fmu: fmiVersion='2.0-rc1' is not supported; supported FMI "
                                           r"versions: 2.0, 3.x \('2.0-rc1' is a pre-release of FMI 2.0\)"):
        FMUPlant(rc)


def test_non_finite_outputs_recorded_as_nan_when_allowed(faults_fmu: Path) -> None:
    """y = 1/(t - 1) is infinite at t = 1: a SimulationError naming it by default; with allow_nonfinite the run
    goes on, that sample is NaN (a missing value) and the others are FMPy's."""
    start = {"pole": 1.0}
    with FMUPlant(faults_fmu, start_values=start) as plant, \
            pytest.raises(SimulationError, match=r"faults.fmu: non-finite output\(s\) y=inf at t=1.0"):
        run_closed_loop(plant, ConstantInput({"u": 1.0}), sample_time=0.25, n_steps=8)
    ref = _fmpy(faults_fmu, start_values=start, stop_time=2.0, output_interval=0.25)
    assert np.isinf(ref["y"][4])
    with FMUPlant(faults_fmu, start_values=start, allow_nonfinite=True) as plant:
        res = run_closed_loop(plant, ConstantInput({"u": 1.0}), sample_time=0.25, n_steps=8)
        assert plant.nonfinite_steps == 1
    y = res.outputs[:, 1]
    assert np.isnan(y[4]) and np.isfinite(np.delete(y, 4)).all()
    np.testing.assert_allclose(np.delete(y, 4), np.delete(ref["y"], 4), rtol=1e-12)


def test_a_failed_instantiation_says_why_the_fmu_said(faults_fmu: Path, tmp_path: Path) -> None:
    """An FMU that says why fmi2Instantiate failed only with loggingOn (a PythonFMU whose Python lacks a module):
    the plant asks once more with logging on, so the refusal names the fault; FMPy's says only that it failed."""
    path = tmp_path / "needs_module.fmu"
    with zipfile.ZipFile(rezip(faults_fmu, path), "a") as z:
        z.writestr("resources/needs_module", "pint")
    with pytest.raises(Exception, match="Failed to instantiate model"):
        _fmpy(path)
    with pytest.raises(SimulationError, match=r"needs_module.fmu: instantiating faults \(CoSimulation\) failed: "
                                              r"Failed to instantiate model; FMU log:\n  \[FATAL\] logStatusFatal: "
                                              r"ModuleNotFoundError: No module named 'pint'"):
        FMUPlant(path)

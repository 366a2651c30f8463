"""Third-party FMUs in the loop: gemseo-fmu 3.1.1's OpenModelica FMI 2.0 ME+CS FMUs and its PythonFMU3 FMI 3.0
CS FMU, each stepped through FMUPlant and compared with fmpy.simulate_fmu on the same FMU, interface and grid.
"""
from __future__ import annotations

from pathlib import Path

import fmpy
import numpy as np
import pytest

from cosim.errors import CosimError
from cosim.plants import FMUPlant
from tests.fmu_factory import in_fresh_process

OPENMODELICA = ["Mass_Damper", "MassSpringSystem", "MassSpringSubSystem1", "MassSpringSubSystem2", "add", "ramp"]
RTOL = 1e-8
GRID = np.linspace(0.0, 1.0, 101)  # the models' default experiment, 0.01 communication step


def _run(plant: FMUPlant) -> np.ndarray:
    ys = [plant.get_outputs()]
    for t in GRID[1:]:
        plant.advance(t)
        ys.append(plant.get_outputs())
    return np.array(ys)


def _reference(path: Path, interface: str, names: tuple[str, ...]) -> np.ndarray:
    result = fmpy.simulate_fmu(path, fmi_type=interface, stop_time=1.0, output_interval=0.01,
                               relative_tolerance=RTOL, output=list(names), record_events=False,
                               set_stop_time=False)
    np.testing.assert_allclose(result["time"], GRID, rtol=0, atol=1e-12)
    return np.column_stack([result[n] for n in names])  # an FMI 3.0 array adds a column per element


@pytest.mark.parametrize("interface", ["ModelExchange", "CoSimulation"])
@pytest.mark.parametrize("name", OPENMODELICA)
def test_openmodelica_fmu_matches_simulate_fmu(gemseo_fmus: dict[str, Path], name: str, interface: str) -> None:
    """ME: both run CVODE at rtol 1e-8 on the same equations, fmpy with abstol = rtol*nominal (1e-8), we with
    atol 1e-10, so they differ by the looser run's global error (measured <= 1.1e-7): asserted to 1e-5.
    CS: the FMU's own solver takes the same doStep(t, 0.01) sequence with tolerance 1e-8: asserted to 1e-12.
    (Mass_Damper's CS solver is explicit with the communication step; with its 100 rad/s spring it diverges
    at h = 0.01, identically in both, so only the ME run is physically meaningful there.)
    """
    path = gemseo_fmus[name]
    with FMUPlant(path, interface=interface, rtol=RTOL, atol=1e-10) as plant:
        assert plant.fmi_version == "2.0" and plant.interface == interface
        actual = _run(plant)
        names = plant.output_names
        if interface == "ModelExchange":
            n = plant.model_description.numberOfContinuousStates
            assert len(plant.get_state()) == len(plant.state_names) == n
        else:
            with pytest.raises(CosimError, match="canGetAndSetFMUstate=false"):
                plant.get_state()
        plant.reset()
        again = _run(plant)
    np.testing.assert_array_equal(again, actual)  # one instance, fmi2Reset, same trajectory
    expected = _reference(path, interface, names)
    if interface == "ModelExchange":
        np.testing.assert_allclose(actual, expected, rtol=0, atol=1e-5)
    else:
        np.testing.assert_allclose(actual, expected, rtol=1e-12, atol=1e-12)


def test_openmodelica_inputs_and_state_disturbance(gemseo_fmus: dict[str, Path]) -> None:
    """Inputs of an OpenModelica ME FMU change mid-run and its states take an additive disturbance."""
    path = gemseo_fmus["MassSpringSystem"]
    with FMUPlant(path, rtol=RTOL) as plant:
        assert plant.input_names == ("k1", "k2", "k3", "m1", "m2")
        plant.advance(0.5)
        x = plant.get_state()
        plant.add_to_state(np.full(len(x), 0.01))
        np.testing.assert_allclose(plant.get_state(), x + 0.01, rtol=1e-15)
        plant.set_inputs({"k1": 2.0})
        plant.advance(1.0)
        assert np.all(np.isfinite(plant.get_outputs()))


def _pythonfmu3_run(path: Path) -> dict:
    """The FMU3Model runs of the next test, in their own process (tests.fmu_factory.in_fresh_process)."""
    try:
        plant = FMUPlant(path)
    except CosimError as e:
        return {"skip": str(e)}
    with plant:
        out = {"meta": (plant.fmi_version, plant.interface, plant.output_names, set(plant.input_names),
                        plant.variables["vector"].shape), "actual": _run(plant)}
        plant.reset({"increment": 2.0, "input": 1.0})
        plant.set_inputs({"int32": -4, "int64": 2**40, "boolean": 0, "enumeration": 3, "float64": 0.5})
        out["changed"] = _run(plant)
    out["expected"] = _reference(path, "CoSimulation", ("output", "vector"))
    return out


def test_pythonfmu3_cs_fmu(gemseo_fmus: dict[str, Path]) -> None:
    """gemseo-fmu's FMU3Model (FMI 3.0 CS by PythonFMU3) matches simulate_fmu; it needs a Python as host, and
    runs in a fresh one: such FMUs corrupt their host's heap at exit now and then (see in_fresh_process)."""
    r = in_fresh_process(_pythonfmu3_run, gemseo_fmus["FMU3Model"])
    if "skip" in r:
        pytest.skip(f"FMU3Model (PythonFMU3, runs inside the host Python) cannot run here: {r['skip']}")
    # numeric variables: the String input is listed but not exchanged, the 5-vector output element by element
    assert r["meta"] == ("3.0", "CoSimulation", ("output", *(f"vector[{i}]" for i in range(1, 6))),
                         {"input", "int32", "int64", "float64", "boolean", "enumeration"}, (5,))
    # output := 3 + increment*input at initialization, then += increment per doStep
    np.testing.assert_array_equal(r["changed"][[0, -1], 0], [5.0, 5.0 + 2.0 * 100])
    np.testing.assert_array_equal(r["actual"], r["expected"])

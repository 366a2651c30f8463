"""FMUPlant's prepared path (input_port / set_port / advance_outputs), which a System's links take at every
communication step: the same values and checks as set_inputs / advance / get_outputs, without name lookups."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cosim.errors import ValueRangeError, VariableError
from cosim.plants.fmu import FMUPlant
from tests.fmu_factory import cs_system_fmu


@pytest.fixture(scope="module")
def gain(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """y = k u + b (FMI 2.0 CS), u unbounded Real, hold a discrete Boolean input."""
    return cs_system_fmu("gain", tmp_path_factory.mktemp("port"))


def test_set_port_and_advance_outputs_equal_the_named_path(gain: Path) -> None:
    with FMUPlant(gain, start_values={"k": -0.5, "b": 0.25}) as named, \
            FMUPlant(gain, start_values={"k": -0.5, "b": 0.25}) as prepared:
        port = prepared.input_port(["u"])
        assert port.names == ("u",) and port.bounds is None and not port.general
        for k, u in enumerate([1.5, -3.0, -3.0, 7.25]):
            named.set_inputs({"u": u})
            named.advance((k + 1) * 0.1)
            prepared.set_port(port, [u])
            y = prepared.advance_outputs((k + 1) * 0.1)
            assert y == named.get_outputs().tolist() == [-0.5 * u + 0.25]
        assert prepared.get_outputs().tolist() == [-0.5 * 7.25 + 0.25]


def test_set_port_checks_values_and_names(gain: Path, cstr_fmu_file: Path) -> None:
    with FMUPlant(gain) as plant:
        with pytest.raises(VariableError, match="has no variable 'uu'"):
            plant.input_port(["uu"])
        with pytest.raises(VariableError, match="'y' of gain.fmu"):
            plant.input_port(["y"])   # an output, not an input
        port = plant.input_port(["u"])
        with pytest.raises(ValueRangeError, match="'u' of gain.fmu: value nan is not finite"):
            plant.set_port(port, [float("nan")])
        with pytest.raises(ValueRangeError, match="'u' of gain.fmu: value inf is not finite"):
            plant.set_port(port, [float("inf")])
    with FMUPlant(cstr_fmu_file) as cstr:
        port = cstr.input_port(["q"])
        assert port.bounds == ((0.0, float("inf"), False),)
        with pytest.raises(ValueRangeError, match=r"'q' of cstr.fmu: value -1.0 is outside its declared range"):
            cstr.set_port(port, [-1.0])
        cstr.set_port(port, [0.0])   # the bound itself is valid
        cstr.advance(0.1)
        assert np.all(np.isfinite(cstr.get_outputs()))


def test_unchanged_values_make_no_fmi_call(cstr_fmu_file: Path) -> None:
    with FMUPlant(cstr_fmu_file) as plant:
        calls: list[str] = []
        plant._res.fmu.fmiCallLogger = calls.append   # fmpy's wrapper is taken while a call logger listens
        port = plant.input_port(["q"])
        plant.set_port(port, [11.0])
        assert any(c.startswith("fmi3SetFloat64") for c in calls)
        calls.clear()
        plant.set_port(port, [11.0])
        plant.set_inputs({"q": 11.0})
        assert calls == []
        plant.set_inputs({"q": 12.0})   # the named path and the port share what is held
        calls.clear()
        plant.set_port(port, [12.0])
        assert calls == []


def test_discrete_inputs_take_the_general_path(gain: Path) -> None:
    with FMUPlant(gain) as named, FMUPlant(gain) as prepared:
        port = prepared.input_port(("u", "hold"))
        assert port.general
        for k, (u, hold) in enumerate([(2.0, 0.0), (3.0, 1.0), (4.0, 1.0), (5.0, 0.0)]):
            named.set_inputs({"u": u, "hold": hold})
            named.advance((k + 1) * 0.1)
            prepared.set_port(port, [u, hold])
            assert prepared.advance_outputs((k + 1) * 0.1) == named.get_outputs().tolist()
        with pytest.raises(ValueRangeError, match="'hold' of gain.fmu is Boolean; 0.5 is not an integer"):
            prepared.set_port(port, [1.0, 0.5])

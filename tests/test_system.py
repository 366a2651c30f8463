"""cosim.plants.system: the master algorithms against hand-computed recursions, connection checks before the run,
unit conversion, algebraic loops, and systems of FMI 2.0 CS FMUs against a bare fmpy loop."""
from __future__ import annotations

from pathlib import Path
from typing import Mapping, Sequence

import numpy as np
import pytest
from fmpy import extract, read_model_description
from fmpy.fmi2 import FMU2Slave
from fmpy.model_description import BaseUnit

from cosim.errors import OptionError, SimulationError, ValueRangeError, VariableError
from cosim.master import ConstantInput, run_closed_loop
from cosim.plants.base import Plant
from cosim.plants.system import Connection, Interface, System, unit_conversion
from tests.fmu_factory import cs_system_fmu


class Integrator:
    """x' = u (exact over each advance, u held), output x; no direct feedthrough. Fails at t >= fail_at."""

    input_names, output_names, parameter_names, state_names = ("u",), ("x",), (), ("x",)
    feedthrough: Mapping[str, tuple[str, ...]] = {"x": ()}

    def __init__(self, x0: float = 0.0, fail_at: float = np.inf) -> None:
        self.x0, self.fail_at = x0, fail_at
        self.reset()

    def reset(self, start_values: Mapping[str, float] | None = None, start_time: float = 0.0) -> None:
        self.x, self.u, self.time = (start_values or {}).get("x", self.x0), 0.0, start_time

    def set_inputs(self, values: Mapping[str, float]) -> None:
        self.u = values.get("u", self.u)

    def set_parameters(self, values: Mapping[str, float]) -> None:
        pass

    def advance(self, t_next: float) -> None:
        if t_next >= self.fail_at:
            raise SimulationError(f"doStep failed at t={self.time}")
        self.x += (t_next - self.time) * self.u
        self.time = t_next

    def get_outputs(self, names: Sequence[str] | None = None) -> np.ndarray:
        return np.array([self.x])

    def get_state(self) -> np.ndarray:
        return np.array([self.x])

    def set_state(self, x: np.ndarray) -> None:
        self.x = float(x[0])

    def close(self) -> None:
        pass


class Gain(Integrator):
    """y = k u + b at once: direct feedthrough u -> y; parameters k, b."""

    output_names, parameter_names, state_names = ("y",), ("k", "b"), ()
    feedthrough = {"y": ("u",)}

    def __init__(self, k: float = 1.0, b: float = 0.0, units: Mapping[str, str] | None = None) -> None:
        self.k, self.b, self.units = k, b, dict(units or {})
        super().__init__()

    def set_parameters(self, values: Mapping[str, float]) -> None:
        self.k, self.b = values.get("k", self.k), values.get("b", self.b)

    def get_outputs(self, names: Sequence[str] | None = None) -> np.ndarray:
        return np.array([self.k * self.u + self.b])


H = 0.1


def chain(algorithm: str, order: Sequence[str] = ("a", "b")) -> System:
    """a: x_a' = u (system input), b: x_b' = a.x."""
    plants = {"a": Integrator(), "b": Integrator()}
    return System({n: plants[n] for n in order}, [("a.x", "b.u")], algorithm=algorithm, step_size=H)


@pytest.mark.parametrize("algorithm, lag", [("jacobi", -1), ("gauss-seidel", 1)])
@pytest.mark.parametrize("order", [("a", "b"), ("b", "a")])
def test_chain_matches_the_recursion_of_each_algorithm(algorithm: str, lag: int, order: Sequence[str]) -> None:
    # Jacobi: x_b(t_n) = h^2 n(n-1)/2 (b sees a.x of the last point); Gauss-Seidel, in connection order whatever
    # the declaration order: h^2 n(n+1)/2 (b sees the new a.x). Exact up to rounding.
    s = chain(algorithm, order)
    assert s.input_names == ("a.u",) and set(s.output_names) == {"a.x", "b.x"}
    s.set_inputs({"a.u": 1.0})
    s.advance(1.0)
    n = 10
    assert s.get_outputs(["a.x"])[0] == pytest.approx(1.0, abs=1e-12)
    assert s.get_outputs(["b.x"])[0] == pytest.approx(H * H * n * (n + lag) / 2, abs=1e-12)
    assert s.time == 1.0


def test_gauss_seidel_in_a_cycle_steps_the_first_declared_first() -> None:
    # a.u = b.x, b.u = a.x, x_a(0) = 1, x_b(0) = 0; a first: a from b's last value, then b from a's new one.
    s = System({"a": Integrator(1.0), "b": Integrator()}, [("b.x", "a.u"), ("a.x", "b.u")],
               algorithm="gauss-seidel", step_size=H)
    xa, xb = 1.0, 0.0
    for _ in range(5):
        xa = xa + H * xb
        xb = xb + H * xa
    s.advance(0.5)
    np.testing.assert_allclose(s.get_outputs(), [xa, xb], rtol=0, atol=1e-14)


def test_communication_points_on_the_integer_grid() -> None:
    s = chain("jacobi")
    s.set_inputs({"a.u": 1.0})
    for k in range(1, 31):  # 0.1 * k accumulated as floats would drift; the grid is t0 + k h
        s.advance(k * 0.1)
    assert s.components["a"].x == pytest.approx(3.0, abs=1e-12)
    s.advance(3.05)   # off the grid: one shorter step
    assert s.components["a"].x == pytest.approx(3.05, abs=1e-12)


def test_linear_transformation_after_unit_conversion() -> None:
    # a.x in m, b.u in cm: end = factor * (100 x) + offset (SSP: the conversion first)
    defs = {"m": BaseUnit(m=1), "cm": BaseUnit(m=1, factor=0.01)}
    s = System({"a": Integrator(2.0), "b": Gain(units={"u": "cm"})},
               [Connection("a.x", "b.u", factor=3.0, offset=1.0)],
               interfaces={"a": Interface(units={"x": "m"}, unit_definitions=defs, feedthrough={"x": frozenset()}),
                           "b": Interface(units={"u": "cm"}, unit_definitions=defs,
                                          feedthrough={"y": frozenset({"u"})})})
    assert s.get_outputs(["b.y"])[0] == pytest.approx(3.0 * 200.0 + 1.0, rel=1e-15)


def test_unit_conversion_with_offsets() -> None:
    defs = {"K": BaseUnit(K=1), "degC": BaseUnit(K=1, offset=273.15), "degF": BaseUnit(K=1, factor=5 / 9,
                                                                                       offset=273.15 - 32 * 5 / 9)}
    scale, shift = unit_conversion("degC", "K", defs, "t")
    assert scale * 25.0 + shift == pytest.approx(298.15, rel=1e-15)
    scale, shift = unit_conversion("degF", "degC", defs, "t")
    assert scale * 212.0 + shift == pytest.approx(100.0, rel=1e-13)
    assert unit_conversion("m", "", defs, "t") == (1.0, 0.0)  # an undeclared unit converts nothing


@pytest.mark.parametrize("units, defs, message", [
    ({"x": "m", "u": "s"}, {"m": BaseUnit(m=1), "s": BaseUnit(s=1)}, "unit 'm' (m^1) does not convert to 's' (s^1)"),
    ({"x": "m", "u": "ft"}, {"m": BaseUnit(m=1)}, "'ft' has no unit definition"),
])
def test_units_that_do_not_convert_are_refused(units: dict, defs: dict, message: str) -> None:
    with pytest.raises(VariableError, match="connection a.x -> b.u: .*" + message.replace("^", r"\^")
                       .replace("(", r"\(").replace(")", r"\)")):
        System({"a": Integrator(), "b": Gain()}, [("a.x", "b.u")],
               interfaces={"a": Interface(units={"x": units["x"]}, unit_definitions=defs),
                           "b": Interface(units={"u": units["u"]}, unit_definitions=defs)})
    s = System({"a": Integrator(), "b": Gain()}, [Connection("a.x", "b.u", suppress_unit_conversion=True)],
               interfaces={"a": Interface(units={"x": units["x"]}, unit_definitions=defs, feedthrough={}),
                           "b": Interface(units={"u": units["u"]}, unit_definitions=defs)})
    assert s.connections[0].suppress_unit_conversion  # suppressUnitConversion: accepted as it is


@pytest.mark.parametrize("connections, message", [
    ([("aa.x", "b.u")], r"no component 'aa' \(did you mean 'a'\?\); names are COMPONENT.VARIABLE with "
                           r"COMPONENT one of a, b"),
    ([("a.xx", "b.u")], r"component 'a' has no output 'xx' \(did you mean 'x'\?\); its outputs: x"),
    ([("a.x", "b.uu")], r"component 'b' has no input 'uu' \(did you mean 'u'\?\)"),
    ([("a.x", "b.y")], r"'b.y' is an output; a connection goes from an output to an input"),
    ([("a.u", "b.u")], r"'a.u' is an input; a connection goes from an output to an input"),
    ([("a.x", "b.u"), ("b.y", "b.u")], r"input 'b.u' is connected twice: from 'a.x' and from 'b.y'"),
    ([("ax", "b.u")], r"no component 'ax'.*names are COMPONENT.VARIABLE"),
])
def test_bad_connections_are_refused_before_the_run(connections: list, message: str) -> None:
    a = Integrator(fail_at=0.0)  # a run would fail at once: the error must come first
    with pytest.raises(VariableError, match=message):
        System({"a": a, "b": Gain()}, connections)


def test_types_must_match() -> None:
    with pytest.raises(VariableError, match="connection a.x -> b.u: type Real does not connect to Boolean"):
        System({"a": Integrator(), "b": Gain()}, [("a.x", "b.u")],
               interfaces={"b": Interface(types={"u": "Boolean"})})
    System({"a": Integrator(), "b": Gain()}, [("a.x", "b.u")],   # Integer -> Real widens
           interfaces={"a": Interface(types={"x": "Integer"}, feedthrough={}), "b": Interface()})


def test_bad_names_and_options() -> None:
    with pytest.raises(VariableError, match="component name 'a.b'"):
        System({"a.b": Integrator()})
    with pytest.raises(OptionError, match="algorithm='gauss_seidel' \\(did you mean 'gauss-seidel'\\?\\)"):
        System({"a": Integrator()}, algorithm="gauss_seidel")
    with pytest.raises(OptionError, match="step_size=0"):
        System({"a": Integrator()}, step_size=0)
    s = chain("jacobi")
    with pytest.raises(VariableError, match="unknown system input 'b.u' \\(it is driven by a connection\\)"):
        s.set_inputs({"b.u": 1.0})
    with pytest.raises(VariableError, match="system output 'a.y' does not exist \\(did you mean 'a.x'\\?\\)"):
        s.get_outputs(["a.y"])
    with pytest.raises(ValueRangeError, match="before the system time"):
        s.advance(1.0), s.advance(0.5)


def loop(k1: float, k2: float, **options: object) -> System:
    """Two gains in a ring: y1 = k1 y2 + 1, y2 = k2 y1 + 2 (an algebraic loop)."""
    return System({"g1": Gain(k1, 1.0), "g2": Gain(k2, 2.0)}, [("g1.y", "g2.u"), ("g2.y", "g1.u")], **options)


def test_algebraic_loop_is_refused_naming_it() -> None:
    with pytest.raises(VariableError, match=r"algebraic loop .*: g1.u -> g1.y -> g2.u -> g2.y -> g1.u; .*"
                                            r"algebraic_loops='iterate'"):
        loop(0.5, 0.5)


def test_algebraic_loop_solved_by_fixed_point_iteration() -> None:
    s = loop(0.5, -0.4, algebraic_loops="iterate", loop_tolerance=1e-13)
    y1 = (1 + 0.5 * 2) / (1 + 0.5 * 0.4)  # y1 = k1 (k2 y1 + 2) + 1
    np.testing.assert_allclose(s.get_outputs(), [y1, -0.4 * y1 + 2], rtol=1e-12)
    s.set_parameters({"g1.b": 0.0})      # re-solved at the next communication point
    s.advance(1.0)
    y1 = 0.5 * 2 / (1 + 0.5 * 0.4)
    np.testing.assert_allclose(s.get_outputs(), [y1, -0.4 * y1 + 2], rtol=1e-12)


def test_algebraic_loop_that_diverges_names_the_loop() -> None:
    with pytest.raises(SimulationError, match=r"algebraic loop g1.u -> .* did not converge at t=0.*after 20 "
                                              r"fixed-point iterations"):
        loop(2.0, 1.0, algebraic_loops="iterate", loop_max_iterations=20)


def test_undeclared_feedthrough_is_taken_as_full() -> None:
    class Opaque(Integrator):
        feedthrough = None
    with pytest.raises(VariableError, match="algebraic loop"):
        System({"a": Opaque(), "b": Opaque()}, [("a.x", "b.u"), ("b.x", "a.u")])


def test_component_failure_names_the_component() -> None:
    s = System({"ok": Integrator(), "bad": Integrator(fail_at=0.35)}, [("ok.x", "bad.u")], step_size=H)
    with pytest.raises(SimulationError, match=r"component 'bad' \(advance at t=0.3\): doStep failed"):
        s.advance(1.0)


def test_nested_system_declares_its_feedthrough() -> None:
    inner = System({"g": Gain(2.0), "i": Integrator()}, [("g.y", "i.u")])
    assert inner.feedthrough == {"g.y": frozenset({"g.u"}), "i.x": frozenset()}
    outer = System({"inner": inner, "src": Integrator(1.0)}, [("src.x", "inner.g.u")])
    assert outer.input_names == ("src.u",)
    assert outer.get_outputs(["inner.g.y"])[0] == pytest.approx(2.0)
    with pytest.raises(VariableError, match="algebraic loop"):
        System({"inner": System({"g": Gain()}), "h": Gain()}, [("inner.g.y", "h.u"), ("h.y", "inner.g.u")])


def test_system_runs_in_the_master_loop() -> None:
    s = chain("gauss-seidel")
    assert isinstance(s, Plant)
    res = run_closed_loop(s, ConstantInput({"a.u": 1.0}), sample_time=0.5, n_steps=2)
    np.testing.assert_allclose(res.outputs[:, list(res.output_names).index("b.x")],
                               [0.0, H * H * 5 * 6 / 2, H * H * 10 * 11 / 2], atol=1e-12)


@pytest.fixture(scope="module")
def system_fmus(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    out = tmp_path_factory.mktemp("system_fmus")
    return {"vdp": cs_system_fmu("vdp", out), "gain": cs_system_fmu("gain", out),
            "gain_cm": cs_system_fmu("gain", out, units={"u": "cm", "y": "cm"}, file_name="gain_cm")}


def bare_loop(fmus: dict[str, Path], steps: int, h: float, k: float) -> np.ndarray:
    """The same Jacobi loop written directly on fmpy's FMU2Slave (the independent reference)."""
    slaves = []
    for name in ("vdp", "gain"):
        md = read_model_description(fmus[name])
        slave = FMU2Slave(guid=md.guid, unzipDirectory=extract(fmus[name]), modelIdentifier=name, instanceName=name)
        slave.instantiate()
        slave.setupExperiment(startTime=0.0)
        slave.enterInitializationMode()
        slave.exitInitializationMode()
        slaves.append(slave)
    osc, fb = slaves
    fb.setReal([2], [k])
    x, y, rows = [0.0], [0.0], []
    for n in range(steps):
        osc.setReal([2], y)
        fb.setReal([1], x)
        osc.doStep(n * h, h)
        fb.doStep(n * h, h)
        x, y = osc.getReal([0]), fb.getReal([0])
        rows.append(x + y)
    for slave in slaves:
        slave.terminate()
        slave.freeInstance()
    return np.array(rows)


def test_fmu_system_jacobi_equals_a_bare_fmpy_loop(system_fmus: dict[str, Path]) -> None:
    s = System.from_fmus({"osc": system_fmus["vdp"], "fb": system_fmus["gain"]}, [("osc.x", "fb.u"),
                         ("fb.y", "osc.u")], step_size=1e-3)
    assert s.input_names == ("fb.hold",) and s.parameter_names == ("osc.mu", "fb.k", "fb.b")
    assert s.feedthrough["fb.y"] == {"fb.hold"} and s.loops == []   # read from <ModelStructure>
    assert s.units == {"osc.x": "m", "osc.v": "m/s", "fb.y": "m", "fb.b": "m"}
    assert s.types == {"osc.x": "Real", "osc.v": "Real", "fb.y": "Real", "fb.hold": "Boolean"}
    s.set_parameters({"fb.k": -0.5})
    rows = []
    for n in range(1, 501):
        s.advance(n * 1e-3)
        rows.append(s.get_outputs(["osc.x", "fb.y"]))
    ref = bare_loop(system_fmus, 500, 1e-3, -0.5)
    np.testing.assert_allclose(np.array(rows), ref, rtol=0, atol=1e-12)  # same arithmetic: rounding only
    assert abs(ref[-1, 0]) > 0.5
    s.close()


def test_fmu_loop_from_model_structure_and_unit_conversion(system_fmus: dict[str, Path]) -> None:
    fmus = {"g1": system_fmus["gain"], "g2": system_fmus["gain_cm"]}
    with pytest.raises(VariableError, match="algebraic loop .*g1.u -> g1.y -> g2.u -> g2.y -> g1.u"):
        System.from_fmus(fmus, [("g1.y", "g2.u"), ("g2.y", "g1.u")])
    s = System.from_fmus(fmus, [("g1.y", "g2.u"), ("g2.y", "g1.u")], algebraic_loops="iterate",
                         loop_tolerance=1e-14)
    s.set_parameters({"g1.k": 0.5, "g1.b": 1.0, "g2.k": -0.4, "g2.b": 200.0})  # g2 in cm: b = 2 m
    s.advance(1.0)
    y1 = (1 + 0.5 * 2) / (1 + 0.5 * 0.4)   # in m; g2.u = 100 g1.y cm; g1.u = g2.y / 100 m
    np.testing.assert_allclose(s.get_outputs(["g1.y", "g2.y"]), [y1, 100 * (-0.4 * y1 + 2)], rtol=1e-12)
    s.close()


def test_fmu_boolean_input_refuses_a_real(system_fmus: dict[str, Path]) -> None:
    with pytest.raises(VariableError, match="connection osc.x -> fb.hold: type Real does not connect to Boolean"):
        System.from_fmus({"osc": system_fmus["vdp"], "fb": system_fmus["gain"]}, [("osc.x", "fb.hold")])


def test_a_crashing_fmu_in_an_isolated_system_is_named(system_fmus: dict[str, Path], crash_fmu: Path) -> None:
    s = System.from_fmus({"osc": system_fmus["vdp"], "bad": crash_fmu}, [("osc.x", "bad.u")], step_size=0.5,
                         isolated=True, plant_options={"timeout": 60.0})
    s.advance(4.0)
    assert s.get_outputs(["bad.x"])[0] != 0.0
    with pytest.raises(SimulationError, match=r"component 'bad' \(advance at t=5\): .*"):
        s.advance(6.0)
    s.close()


def test_reset_repeats_the_run_and_applies_start_values(system_fmus: dict[str, Path]) -> None:
    s = System.from_fmus({"osc": system_fmus["vdp"], "fb": system_fmus["gain"]}, [("osc.x", "fb.u"),
                         ("fb.y", "osc.u")], step_size=1e-3, algorithm="gauss-seidel", start_values={"fb.k": -0.5})
    s.advance(0.2)
    first = s.get_outputs()
    s.reset()
    assert s.time == 0.0 and s.get_outputs()[0] == 0.0
    s.advance(0.2)
    np.testing.assert_array_equal(s.get_outputs(), first)
    s.reset({"osc.mu": 3.0}, start_time=1.0)
    s.advance(1.2)
    assert abs(s.get_outputs()[0] - first[0]) > 1e-6  # another mu, another run (from t = 1, same length)
    s.close()


def test_gauss_seidel_with_an_algebraic_loop() -> None:
    # i integrates the loop's output; the loop g1 <-> g2 is solved at each point before i steps from it.
    s = System({"g1": Gain(0.5, 1.0), "g2": Gain(-0.4, 2.0), "i": Integrator()},
               [("g1.y", "g2.u"), ("g2.y", "g1.u"), ("g1.y", "i.u")], algorithm="gauss-seidel",
               algebraic_loops="iterate", loop_tolerance=1e-14, step_size=H)
    y1 = (1 + 0.5 * 2) / (1 + 0.5 * 0.4)
    s.advance(1.0)
    assert s.get_outputs(["i.x"])[0] == pytest.approx(y1, rel=1e-12)


@pytest.mark.parametrize("algorithm, lag", [("jacobi", -1), ("gauss-seidel", 1)])
def test_a_component_on_a_longer_step(algorithm: str, lag: int) -> None:
    # b steps every 2 h: Jacobi from a.x at its step's start, x_b(t_2j) = 4 h^2 j (j - 1) / 2; Gauss-Seidel from
    # a.x at its step's end, 4 h^2 j (j + 1) / 2; in between b's output holds.
    s = System({"a": Integrator(), "b": Integrator()}, [("a.x", "b.u")], algorithm=algorithm, step_size=H,
               step_sizes={"b": 2 * H})
    s.set_inputs({"a.u": 1.0})
    for k in range(1, 11):
        s.advance(k * H)
        j = k // 2
        assert s.get_outputs(["b.x"])[0] == pytest.approx(4 * H * H * j * (j + lag) / 2, abs=1e-13), k
        assert s.components["b"].time == pytest.approx(2 * j * H, abs=1e-15)
    with pytest.raises(ValueRangeError, match="advances to points of its grid"):
        s.advance(1.05 + H / 3)


def test_component_steps_must_be_multiples_of_the_system_step() -> None:
    with pytest.raises(OptionError, match=r"step_sizes\['b'\]=0.15: .*integer multiple of the system's "
                                          r"step_size=0.1"):
        System({"a": Integrator(), "b": Integrator()}, step_size=H, step_sizes={"b": 0.15})
    with pytest.raises(VariableError, match=r"step_sizes: no component 'bb' \(did you mean 'b'\?\)"):
        System({"a": Integrator(), "b": Integrator()}, step_size=H, step_sizes={"bb": 0.2})
    with pytest.raises(OptionError, match=r"algebraic loop g1.u -> .* has a component on a longer step"):
        loop(0.5, 0.5, algebraic_loops="iterate", step_size=H, step_sizes={"g2": 2 * H})


def test_states_of_the_components_in_order() -> None:
    s = System({"g": Gain(), "a": Integrator(1.0), "b": Integrator(2.0)}, [("a.x", "b.u")], step_size=H)
    assert s.state_names == ("a.x", "b.x")
    np.testing.assert_array_equal(s.get_state(), [1.0, 2.0])
    s.set_state(np.array([3.0, 4.0]))
    np.testing.assert_array_equal(s.get_outputs(["a.x", "b.x"]), [3.0, 4.0])   # read again after the change
    s.advance(H)
    assert s.get_outputs(["b.x"])[0] == pytest.approx(4.0 + H * 3.0, rel=1e-15)  # b from a's new state
    with pytest.raises(ValueRangeError, match=r"expected 2 values \('a.x', 'b.x'\)"):
        s.set_state(np.zeros(3))

"""Strong coupling (System(algorithm="strong"), cosim.plants.strong): Model Exchange components in one CVODE.

References: the same linear 2-state system as ONE FMU (`pair`, its algebraic loop solved in closed form) and its
analytic solution (matrix exponential); the bouncing ball alone. Tolerance: CVODE runs at rtol 1e-8, atol 1e-10,
so relative 1e-6 (the brief's bound) leaves two orders of margin; the same system as one FMU is integrated by
the same CVODE on the same right-hand side, which is why its agreement is much tighter than the bound.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.linalg import expm

from cosim.errors import OptionError, SimulationError, TerminationRequested
from cosim.plants.fmu import FMUPlant
from cosim.plants.system import Connection, System
from tests.fmu_factory import c_fmu, coupled_me_fmu, cs_system_fmu

ME = {"interface": "ModelExchange", "rtol": 1e-8, "atol": 1e-10}
# x1' = -k1 x1 + b1 u1, y1 = x1 + d1 u1;  x2' = -k2 x2 + b2 u2, y2 = x2 + d2 u2;  u1 = y2, u2 = f y1 + o (stable)
P = {"k1": 1.0, "b1": 0.8, "d1": 0.5, "k2": 2.0, "b2": 1.5, "d2": 0.0, "f": 0.5, "o": 0.1}
X0 = (1.0, -0.5)
H, STEPS = 0.1, 50


@pytest.fixture(scope="module")
def fmus(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    out = tmp_path_factory.mktemp("strong")
    return {**{n: coupled_me_fmu(n, out) for n in ("lag", "held", "pair")}, "ball": c_fmu("ball", out),
            "timer": c_fmu("timer", out), "stopper": c_fmu("stopper", out), "blowup": c_fmu("blowup", out),
            "gain": cs_system_fmu("gain", out)}


def lags(fmus: dict[str, Path], p: dict[str, float], **options: object) -> System:
    """The pair as two `lag` FMUs: b's y (its x when d2 = 0: no loop) into a.u, f * a.y + o into b.u."""
    return System.from_fmus(
        {"a": fmus["lag"], "b": fmus["lag"]},
        [Connection("b.y" if p["d2"] else "b.x", "a.u"), Connection("a.y", "b.u", factor=p["f"], offset=p["o"])],
        start_values={"a.x": X0[0], "b.x": X0[1], "a.k": p["k1"], "a.b": p["b1"], "a.d": p["d1"], "b.k": p["k2"],
                      "b.b": p["b2"], "b.d": p["d2"]}, plant_options=ME, algorithm="strong", step_size=H, **options)


def states(plant: object, steps: int = STEPS) -> np.ndarray:
    out = []
    for k in range(1, steps + 1):
        plant.advance(k * H)
        out.append(plant.get_state())
    return np.array(out)


def analytic(p: dict[str, float], times: np.ndarray) -> np.ndarray:
    """x(t) of x' = A x + c (d2 = 0: u1 = x2, u2 = f (x1 + d1 x2) + o) by the exponential of [[A, c], [0, 0]]."""
    a = np.array([[-p["k1"], p["b1"], 0.0],
                  [p["b2"] * p["f"], -p["k2"] + p["b2"] * p["f"] * p["d1"], p["b2"] * p["o"]],
                  [0.0, 0.0, 0.0]])
    z0 = np.array([*X0, 1.0])
    return np.array([(expm(a * t) @ z0)[:2] for t in times])


def relative(x: np.ndarray, ref: np.ndarray) -> float:
    """The largest error relative to |ref|, floored at 0.1 (the states' scale here: x2 crosses zero, where a
    relative error means nothing and CVODE controls the absolute one)."""
    return float(np.max(np.abs(x - ref) / np.maximum(np.abs(ref), 0.1)))


def test_two_fmus_strongly_coupled_equal_one_fmu_and_the_analytic_solution(fmus: dict[str, Path]) -> None:
    with lags(fmus, P) as system, FMUPlant(fmus["pair"], start_values={"x1": X0[0], "x2": X0[1], **P},
                                           **ME) as one:
        x, ref = states(system), states(one)
        assert system.state_names == ("a.x", "b.x")
        y = system.get_outputs(["a.y", "b.x"])
        assert np.allclose(y, one.get_outputs(["y1", "y2"]), rtol=1e-6, atol=0)
    assert relative(x, ref) < 1e-6
    exact = analytic(P, H * np.arange(1, STEPS + 1))
    assert relative(x, exact) < 1e-6
    assert relative(ref, exact) < 1e-6
    assert np.abs(x[-1]).min() > 0.05   # the run moved away from zero, so the comparison is not trivially met


def test_jacobi_on_the_same_system_is_far_from_it(fmus: dict[str, Path]) -> None:
    """What the strong coupling buys: exchanging at communication points only is off by far more than 1e-6."""
    with lags(fmus, P) as strong:
        x = states(strong, 20)
    jacobi = System.from_fmus({"a": fmus["lag"], "b": fmus["lag"]}, [("b.x", "a.u"), Connection("a.y", "b.u",
                              factor=P["f"], offset=P["o"])], start_values={
                              "a.x": X0[0], "b.x": X0[1], "a.k": P["k1"], "a.b": P["b1"], "a.d": P["d1"],
                              "b.k": P["k2"], "b.b": P["b2"]}, plant_options=ME, step_size=H)
    with jacobi:
        assert relative(states(jacobi, 20), x) > 1e-3


def test_algebraic_loop_inside_the_integrator_by_fixed_point_iteration(fmus: dict[str, Path]) -> None:
    p = {**P, "d2": 0.3}
    with lags(fmus, p, algebraic_loops="iterate", loop_tolerance=1e-12) as system, \
            FMUPlant(fmus["pair"], start_values={"x1": X0[0], "x2": X0[1], **p}, **ME) as one:
        assert system.loops
        x, ref = states(system, 20), states(one, 20)
        assert np.allclose(system.get_outputs(["a.y", "b.y"]), one.get_outputs(["y1", "y2"]), rtol=1e-6, atol=0)
    assert relative(x, ref) < 1e-6


def test_reset_and_state_changes_reinitialize_the_coupled_integrator(fmus: dict[str, Path]) -> None:
    with lags(fmus, P) as system:
        first = states(system, 10)
        system.reset()
        assert np.array_equal(states(system, 10), first)
        system.set_state(np.array(X0))   # back to the initial state at t = 1: the run from 0, shifted by 1
        again = []
        for k in range(11, 21):
            system.advance(k * H)
            again.append(system.get_state())
    assert relative(np.array(again), first) < 1e-6


def test_state_events_of_a_component_are_handled_in_the_coupled_integrator(fmus: dict[str, Path]) -> None:
    """The ball's bounces (state events) with a lag driven by its height: the ball as it is alone."""
    system = System.from_fmus({"ball": fmus["ball"], "lag": fmus["lag"]}, [("ball.h", "lag.u")],
                              start_values={"lag.k": 2.0, "lag.d": 1.0}, plant_options=ME, algorithm="strong",
                              step_size=0.05)
    with system, FMUPlant(fmus["ball"], **ME) as alone:
        coupled, ref, lag = [], [], []
        for k in range(1, 61):
            system.advance(0.05 * k)
            alone.advance(0.05 * k)
            coupled.append(system.get_outputs(["ball.h", "ball.v"]))
            ref.append(alone.get_outputs(["h", "v"]))
            lag.append(system.get_outputs(["lag.x", "lag.y"]))
        events, expected = system.components["ball"].events, alone.events
        assert [kind for _, kind in events] == [kind for _, kind in expected] and len(events) >= 5
        assert np.allclose([t for t, _ in events], [t for t, _ in expected], rtol=0, atol=1e-6)
        assert system.components["lag"].events == []
    assert np.abs(np.array(coupled) - np.array(ref)).max() < 1e-5   # m, m/s: around a bounce v jumps by ~3
    lag = np.array(lag)
    assert np.allclose(lag[:, 1], lag[:, 0] + np.array(coupled)[:, 0], rtol=0, atol=1e-12)  # y = x + d h
    assert lag[:, 0].max() > 0.1


def test_time_events_of_a_component_stop_the_coupled_integrator(fmus: dict[str, Path]) -> None:
    """The timer's sign flips every 0.5 (time events), its free input changed mid-run: the timer as it is alone;
    the lag it drives (b = 1, d = 0: x' = -x + timer.x) against its exact solution for a piecewise-linear input."""
    system = System.from_fmus({"timer": fmus["timer"], "lag": fmus["lag"]}, [("timer.x", "lag.u")],
                              plant_options=ME, algorithm="strong", step_size=0.2)
    with system, FMUPlant(fmus["timer"], **ME) as alone:
        coupled, ref = [], []
        for k in range(1, 16):
            if k == 6:
                system.set_inputs({"timer.u": 0.5})
                alone.set_inputs({"u": 0.5})
            system.advance(0.2 * k)
            alone.advance(0.2 * k)
            coupled.append(system.get_outputs(["timer.x", "lag.x"]))
            ref.append(alone.get_outputs(["x"])[0])
        assert system.components["timer"].events == alone.events
        assert [t for t, _ in alone.events] == pytest.approx([0.5, 1.0, 1.5, 2.0, 2.5, 3.0], abs=1e-12)
    coupled = np.array(coupled)
    assert np.allclose(coupled[:, 0], ref, rtol=1e-6, atol=1e-9)
    slopes = [(0.0, 1.0), (0.5, -1.0), (1.0, 1.5), (1.5, -0.5), (2.0, 1.5), (2.5, -0.5), (3.0, 1.5)]
    assert np.allclose(coupled[:, 1], [_lag_of_ramps(slopes, 0.2 * k) for k in range(1, 16)], rtol=1e-6,
                       atol=1e-8)


def _lag_of_ramps(slopes: list[tuple[float, float]], t: float) -> float:
    """x(t) of x' = -x + u(t), x(0) = 0, u continuous piecewise linear from u(0) = 0 with slope s_j from t_j:
    the response to a ramp starting at t_j is s_j (tau - 1 + exp(-tau)), tau = t - t_j, superposed."""
    x, previous = 0.0, 0.0
    for start, slope in slopes:
        tau = t - start
        if tau > 0:
            x += (slope - previous) * (tau - 1 + np.exp(-tau))
        previous = slope
    return x


def test_a_termination_request_of_a_component_names_it(fmus: dict[str, Path]) -> None:
    """The stopper asks to terminate at its time event t = 9: the step to 9 is kept, the next one raises."""
    system = System.from_fmus({"lag": fmus["lag"], "stop": fmus["stopper"]}, [("stop.x", "lag.u")],
                              plant_options=ME, algorithm="strong", step_size=1.0)
    with system:
        system.advance(9.0)
        assert system.get_outputs(["stop.x"]) == pytest.approx([9.0], rel=1e-8)
        with pytest.raises(TerminationRequested, match=r"component 'stop'.*t=9"):
            system.advance(10.0)


def test_a_component_failing_inside_the_right_hand_side_is_named(fmus: dict[str, Path]) -> None:
    """blowup's fmi2GetDerivatives fails once x > 1e5 (x' = x^2 blows up at t = 1): CVODE stops, the error names
    the component and the FMI call."""
    system = System.from_fmus({"lag": fmus["lag"], "boom": fmus["blowup"]}, [("boom.x", "lag.u")],
                              plant_options={"interface": "ModelExchange"}, algorithm="strong")
    with system, pytest.raises(SimulationError, match=r"CVODE failed .*component 'boom': fmi2GetDerivatives"):
        system.advance(2.0)


def test_a_co_simulation_component_is_refused_by_name(fmus: dict[str, Path]) -> None:
    with pytest.raises(OptionError, match=r"algorithm='strong'.*component 'amp' \(FMUPlant, CoSimulation\)"):
        System.from_fmus({"lag": fmus["lag"], "amp": fmus["gain"]}, [("lag.x", "amp.u")], plant_options={},
                         algorithm="strong")


def test_an_isolated_component_is_refused_by_name(fmus: dict[str, Path]) -> None:
    with pytest.raises(OptionError, match=r"component 'a' \(IsolatedPlant"):
        System.from_fmus({"a": fmus["lag"], "b": fmus["lag"]}, [("a.x", "b.u")], isolated=True,
                         plant_options={"interface": "ModelExchange"}, algorithm="strong")


def test_a_connection_into_a_discrete_input_is_refused_by_name(fmus: dict[str, Path]) -> None:
    with pytest.raises(OptionError, match=r"connection a.x -> b.u: a discrete input"):
        System.from_fmus({"a": fmus["lag"], "b": fmus["held"]}, [("a.x", "b.u")], plant_options=ME,
                         algorithm="strong")


def test_component_step_sizes_are_refused_with_strong_coupling(fmus: dict[str, Path]) -> None:
    with pytest.raises(OptionError, match="step_sizes"):
        lags(fmus, P, step_sizes={"a": 2 * H})

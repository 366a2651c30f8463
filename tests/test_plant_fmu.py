"""FMUPlant against independent references: our CSTR (FMI3 ME) vs casadi cvodes, a pythonfmu FMI2 CS tank vs
fmpy.simulate_fmu and its exact solution, and C FMI2 ME FMUs with state and time events vs simulate_fmu.
"""
from __future__ import annotations

import gc
import hashlib
import math
from pathlib import Path

import casadi as ca
import fmpy
import numpy as np
import pytest

from cosim.errors import CosimError
from cosim.plants import FMUPlant, Plant
from cosim.plants.fmu import describe
from fmus import cstr
from tests.fmu_factory import in_fresh_process


def _cstr_reference(q: list[float], k: list[float], kick: dict[int, float]) -> np.ndarray:
    """cA, cB at t = 0..len(q) min from casadi cvodes (abstol = reltol = 1e-12) of fmus.cstr's own equations.

    q[i], k[i] hold on [i, i+1); kick[i] is added to cA at t = i (after the sample).
    """
    model = cstr.definition()
    f = model.ode_function()
    x, u, p = model.symbols()
    F = ca.integrator("F", "cvodes", {"x": x, "p": ca.vertcat(u, p), "ode": f(x, u, p)}, 0.0, 1.0,
                      {"abstol": 1e-12, "reltol": 1e-12})
    V, _, cAf = model.p0
    xs = [model.x0]
    for i in range(len(q)):
        x0 = xs[-1] + np.array([kick.get(i, 0.0), 0.0])
        xs.append(np.array(F(x0=x0, p=[q[i], V, k[i], cAf])["xf"]).ravel())
    return np.array(xs)


def test_cstr_matches_casadi_cvodes(cstr_fmu_file: Path) -> None:
    """30 min of 1-min steps, q changing every few minutes, k changed at 12 min, cA kicked at 20 min.

    Tolerance 1e-6 relative: the plant runs CVODE at rtol 1e-8/atol 1e-10 (100x tighter than the check), the
    reference at 1e-12; the inputs jump only at sample times, where the plant re-initializes CVODE.
    """
    q = [12.0] * 4 + [20.0] * 5 + [8.0] * 6 + [15.0] * 7 + [10.0] * 8
    k = [1.2] * 12 + [1.5] * 18
    kick = {20: 0.05}
    ref = _cstr_reference(q, k, kick)
    with FMUPlant(cstr_fmu_file) as plant:
        assert isinstance(plant, Plant)
        assert (plant.fmi_version, plant.interface) == ("3.0", "ModelExchange")
        assert plant.state_names == ("cA", "cB") and plant.input_names == ("q",)
        assert plant.parameter_names == ("V", "k", "cAf") and plant.output_names == ("cA", "cB")
        ys = [plant.get_outputs(["cA", "cB"])]
        for i in range(30):
            if i in kick:
                plant.add_to_state([kick[i], 0.0])
            plant.set_inputs({"q": q[i]})
            plant.set_parameters({"k": k[i]})
            plant.advance(i + 1.0)
            ys.append(plant.get_outputs())
        np.testing.assert_allclose(plant.get_state(), ys[-1], rtol=0, atol=0)
    np.testing.assert_allclose(np.array(ys), ref, rtol=1e-6, atol=0)


def test_cstr_reset_start_values_and_set_state(cstr_fmu_file: Path) -> None:
    """reset() reuses the instance and reproduces a run; start values reach parameters, inputs and states."""
    with FMUPlant(cstr_fmu_file, start_values={"V": 8.0}) as plant:
        fmu = plant._res.fmu
        plant.set_inputs({"q": 15.0})
        plant.advance(5.0)
        first = plant.get_outputs()
        plant.reset()
        assert plant._res.fmu is fmu and plant.time == 0.0
        np.testing.assert_array_equal(plant.get_state(), [0.1, 1.0])
        plant.set_inputs({"q": 15.0})
        plant.advance(5.0)
        np.testing.assert_allclose(plant.get_outputs(), first, rtol=1e-12)

        plant.reset({"cA": 0.3, "q": 15.0, "V": 10.0}, start_time=2.0)
        np.testing.assert_array_equal(plant.get_state(), [0.3, 1.0])
        plant.advance(7.0)
        ref = _cstr_reference([15.0] * 5, [1.2] * 5, {0: 0.2})[-1]
        np.testing.assert_allclose(plant.get_outputs(), ref, rtol=1e-6)

        plant.set_state(np.array([0.2, 0.5]))
        np.testing.assert_array_equal(plant.get_outputs(), [0.2, 0.5])


def test_held_inputs_do_not_reinit_cvode(cstr_fmu_file: Path) -> None:
    """Repeating an unchanged input or parameter costs no CVODE re-init, so constant-input steps stay cheap."""
    with FMUPlant(cstr_fmu_file) as plant:
        solver = plant._res.solver
        calls = []
        original = solver.reset
        solver.reset = lambda t: (calls.append(t), original(t))
        plant.set_inputs({"q": 14.0})
        plant.set_parameters({"k": 1.3})
        for t in range(1, 6):
            plant.set_inputs({"q": 14.0})
            plant.set_parameters({"k": 1.3})
            plant.advance(float(t))
        assert calls == [0.0]
        plant.set_inputs({"q": 13.0})
        plant.advance(6.0)
        assert calls == [0.0, 5.0]


def test_outputs_after_a_step_are_reused_until_something_changes(cstr_fmu_file: Path) -> None:
    """advance reads (and checks) all outputs once; get_outputs, in full or by name, then makes no FMI call,
    and any change of input, state or time reads afresh."""
    with FMUPlant(cstr_fmu_file) as plant:
        calls: list[str] = []
        plant._res.fmu.fmiCallLogger = calls.append
        plant.set_inputs({"q": 11.0})
        calls.clear()
        plant.advance(1.0)
        assert sum(c.startswith("fmi3GetFloat64") for c in calls) == 1
        calls.clear()
        y = plant.get_outputs()
        assert calls == [] and list(plant.get_outputs(["cB", "cA"])) == [y[1], y[0]]
        y[0] = -1.0  # a copy: the caller may modify it
        assert plant.get_outputs()[0] != -1.0 and calls == []
        plant.set_inputs({"q": 11.0})  # unchanged: nothing to do
        assert calls == []
        plant.set_state([0.3, 0.6])
        np.testing.assert_array_equal(plant.get_outputs(["cA"]), [0.3])
        np.testing.assert_array_equal(plant.get_outputs(), [0.3, 0.6])
        assert any(c.startswith("fmi3GetFloat64") for c in calls)
        plant.reset()
        np.testing.assert_allclose(plant.get_outputs(), [0.1, 1.0])
    with pytest.raises(CosimError, match="cstr.fmu: the plant is closed"):
        plant.get_outputs()


def test_close_removes_files_and_finalizer(cstr_fmu_file: Path) -> None:
    """close() (idempotent) and garbage collection both remove the extracted folder."""
    plant = FMUPlant(cstr_fmu_file)
    folder = plant._res.unzipdir
    assert (folder / "modelDescription.xml").is_file()
    plant.close()
    plant.close()
    assert not folder.exists()
    plant = FMUPlant(cstr_fmu_file)
    folder = plant._res.unzipdir
    del plant
    gc.collect()
    assert not folder.exists()


def test_describe_and_metadata(cstr_fmu_file: Path) -> None:
    text = describe(cstr_fmu_file)
    assert "FMI 3.0" in text and "ModelExchange" in text and "x86_64-linux" in text
    k = next(v for v in cstr.definition().parameters if v.name == "k")
    row = next(line for line in text.splitlines() if line.split()[:1] == ["k"])
    assert row.split()[1:6] == ["parameter", "tunable", "Float64", f"{k.start:g}", k.unit]
    with FMUPlant(cstr_fmu_file) as plant:
        assert plant.sha256 == hashlib.sha256(cstr_fmu_file.read_bytes()).hexdigest()
        q = plant.variables["q"]
        assert (q.causality, q.variability, q.start, q.unit, q.min, q.max) == \
            ("input", "continuous", "12", "L/min", 0.0, math.inf)


def _event_times(result: np.ndarray) -> np.ndarray:
    """simulate_fmu(record_events=True) samples an event twice at the same time (before and after)."""
    t = result["time"]
    return t[1:][np.diff(t) == 0]


def test_ball_state_events_match_fmpy(c_fmus: dict[str, Path]) -> None:
    """Bouncing ball (e = 0.7, rests once v < 0.1): the same 11 bounces as simulate_fmu, times to 1e-6.

    Both locate roots of h with CVODE at rtol 1e-8; the times differ by the integration error only.
    """
    ball = c_fmus["ball"]
    options = dict(stop_time=3.0, output_interval=0.01, relative_tolerance=1e-8)
    expected = _event_times(fmpy.simulate_fmu(ball, record_events=True, **options))
    h_ref = fmpy.simulate_fmu(ball, record_events=False, **options)["h"][1:]
    with FMUPlant(ball, rtol=1e-8, atol=1e-8) as plant:
        h = []
        for n in range(1, 301):
            plant.advance(n * 0.01)
            h.append(plant.get_outputs(["h"])[0])
        times = np.array([t for t, kind in plant.events])
        assert {kind for _, kind in plant.events} == {"state"}
    assert len(expected) == len(times) == 11
    np.testing.assert_allclose(times, expected, rtol=0, atol=1e-6)
    np.testing.assert_allclose(times[0], math.sqrt(2 / 9.81), atol=1e-7)   # first impact, free fall from 1 m
    np.testing.assert_allclose(h, h_ref, atol=1e-6)


def test_timer_time_events_and_discrete_input(c_fmus: dict[str, Path]) -> None:
    """Time events every 0.5 (a = +-1) stop CVODE exactly there; an Integer input is set through Event Mode.

    x' = a*gain + u is piecewise linear, so x is known exactly.
    """
    timer = c_fmus["timer"]
    ref = fmpy.simulate_fmu(timer, stop_time=2.0, output_interval=0.3, record_events=True)
    with FMUPlant(timer) as plant:
        for n in range(1, 8):
            plant.advance(n * 0.3)
        np.testing.assert_allclose([t for t, _ in plant.events], _event_times(ref)[:4], rtol=0, atol=1e-12)
        assert [t for t, _ in plant.events] == [0.5, 1.0, 1.5, 2.0]
        np.testing.assert_allclose(plant.get_outputs(["x", "a"]), [0.1, 1.0], atol=1e-9)  # 0.5-0.5+0.5-0.5+0.1
        plant.set_inputs({"gain": 3, "u": 0.5})
        plant.advance(2.5)                                  # a = +1 on [2.1, 2.5): x' = 3.5
        np.testing.assert_allclose(plant.get_outputs(["x"]), [0.1 + 0.4 * 3.5], atol=1e-9)


def _tank_run(path: Path) -> dict:
    """The tank runs of the next test, in their own process (tests.fmu_factory.in_fresh_process)."""
    ref = fmpy.simulate_fmu(path, stop_time=20.0, output_interval=1.0, start_values={"A": 2.5}, output=["h"])
    out: dict = {"ref": np.array(ref["h"])}
    with FMUPlant(path, start_values={"A": 2.5}) as plant:
        out["meta"] = (plant.fmi_version, plant.interface, plant.state_names)
        h = [plant.get_outputs(["h"])[0]]
        for n in range(1, 21):
            plant.advance(float(n))
            h.append(plant.get_outputs()[0])
        out["h"] = np.array(h)
        # piecewise-constant input and a tunable parameter, then a rollback through the FMU state
        plant.set_inputs({"q": 2.0})
        plant.set_parameters({"A": 1.0})
        snapshot = plant.get_state()
        for n in range(21, 26):
            plant.advance(float(n))
        out["after"] = plant.get_outputs()
        plant.set_inputs({"q": 0.0})
        plant.advance(30.0)
        plant.set_state(snapshot)
        out["time_after_rollback"] = plant.time
        plant.set_inputs({"q": 2.0})  # written again: the held-value memory is dropped on a rollback
        for n in range(21, 26):
            plant.advance(float(n))
        out["replayed"] = plant.get_outputs()
        try:
            plant.add_to_state([0.1])
        except CosimError as e:
            out["add_to_state_error"] = str(e)
    return out


def test_pythonfmu_cs_tank_matches_simulate_fmu(tank_fmu: Path) -> None:
    """FMI2 CS (pythonfmu, RK4): FMUPlant's doStep loop equals simulate_fmu's and the exact solution.

    The same doStep(t, 1) sequence runs in both, so they agree to round-off; RK4 with 20 substeps of
    0.05 on a time constant of 3 is accurate to ~1e-9 against the exponential. Runs in a fresh process:
    pythonfmu's library corrupts the heap of its host at exit now and then (see in_fresh_process).
    """
    r = in_fresh_process(_tank_run, tank_fmu)
    assert r["meta"] == ("2.0", "CoSimulation", ())
    h = r["h"]
    np.testing.assert_allclose(h, r["ref"], rtol=1e-12)
    tau, hss = 1.5 * 2.5, 1.0 * 1.5
    np.testing.assert_allclose(h, hss + (0.5 - hss) * np.exp(-np.arange(21) / tau), atol=1e-8)
    hss = 2.0 * 1.5
    np.testing.assert_allclose(r["after"], hss + (h[-1] - hss) * np.exp(-5 / 1.5), atol=1e-8)
    assert r["time_after_rollback"] == 20.0
    np.testing.assert_array_equal(r["replayed"], r["after"])
    assert "Model Exchange" in r["add_to_state_error"]


@pytest.mark.parametrize("interface", ["ModelExchange", "CoSimulation"])
def test_a_termination_on_the_sampling_instant_ends_the_next_advance(c3_fmus: dict[str, Path], interface: str) -> None:
    """counter with stop_at=4 asks to terminate at t = 4, a sampling instant: advance(4.0) completes (the row at
    t = 4 is the run's last), the request is held, and the next advance raises it at t = 4 without stepping."""
    from cosim.errors import TerminationRequested
    with FMUPlant(c3_fmus["counter"], start_values={"stop_at": 4.0}, interface=interface) as plant:
        for t in (1.0, 2.0, 3.0, 4.0):
            plant.advance(t)
        assert plant.time == 4.0 and plant.terminated is not None and plant.terminated.time == 4.0
        assert plant.get_outputs(["x"])[0] == pytest.approx(4.0, rel=1e-9)
        with pytest.raises(TerminationRequested) as e:
            plant.advance(5.0)
        assert e.value.time == 4.0 and plant.time == 4.0

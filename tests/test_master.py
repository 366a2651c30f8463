"""The master alone, against a plant with an exact solution: ZOH, timing, disturbances, recording."""
from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest

from cosim.disturbances import DisturbanceModel, InputDisturbance, ParameterDisturbance, Realization
from cosim.errors import ControllerError, OptionError, VariableError
from cosim.master import ConstantInput, InputSequence, PIController, TimeBase, run_closed_loop
from cosim.results import Result
from tests.doubles import FirstOrderPlant, RecordingPlant


def exact(x, a, b, u, h):
    e = math.exp(-a * h)
    return e * x + (1 - e) * b * u / a


def test_zero_order_hold_and_measurement_at_sampling_instants():
    plant = FirstOrderPlant()
    seq = InputSequence([(0.0, {"u": 1.0}), (2.0, {"u": -1.0}), (3.5, {"u": 0.5})])
    res = run_closed_loop(plant, seq, sample_time=0.5, n_steps=10, substeps=4)
    x = 1.0
    for k in range(10):
        assert res.output("x")[k] == pytest.approx(x, rel=1e-12)
        u = 1.0 if k * 0.5 < 2.0 else (-1.0 if k * 0.5 < 3.5 else 0.5)
        assert res.input("u")[k] == u
        x = exact(x, 0.5, 2.0, u, 0.5)
    assert res.output("x")[10] == pytest.approx(x, rel=1e-12)
    # 4 substeps per sample, each of one tick, and the input held over all four
    assert len(plant.log) == 40
    assert all(abs((t1 - t0) - 0.125) < 1e-15 for t0, t1, _ in plant.log)
    assert {u for t0, _, u in plant.log if 2.0 <= t0 < 3.5} == {-1.0}


def test_integer_time_base_has_no_drift():
    tb = TimeBase(sample_time=0.1)
    assert tb.at(1000) == 100.0  # 1000 additions of 0.1 would give 99.9999999999986
    res = run_closed_loop(FirstOrderPlant(), ConstantInput({"u": 0.0}), sample_time=0.1, n_steps=1000)
    assert res.time[-1] == 100.0


def test_state_noise_enters_after_the_step_and_realizations_are_reused():
    model = DisturbanceModel(states={"x": 0.1})
    w = model.realize(n_steps=5, sample_time=1.0, seed=7)
    w_again = model.realize(n_steps=5, sample_time=1.0, seed=7)
    assert np.array_equal(w.states["x"], w_again.states["x"]) and w.digest() == w_again.digest()
    assert not np.array_equal(w.states["x"], model.realize(5, 1.0, seed=8).states["x"])
    res = run_closed_loop(FirstOrderPlant(), ConstantInput({"u": 1.0}), sample_time=1.0, n_steps=5,
                          disturbances=w)
    x = 1.0
    for k in range(5):
        x = exact(x, 0.5, 2.0, 1.0, 1.0) + w.states["x"][k]   # x_{k+1} = f(x_k, u_k) + w_k
        assert res.output("x")[k + 1] == pytest.approx(x, rel=1e-12)
    assert res.disturbance_names == ("w:x",)
    assert np.array_equal(res.disturbances[:, 0], w.states["x"])
    assert res.manifest["seed"] == 7 and res.manifest["disturbance_digest"] == w.digest()


def test_input_and_parameter_disturbances(tmp_path):
    model = DisturbanceModel(inputs={"u": InputDisturbance(std=0.2), "c": InputDisturbance(0.05, nominal=1.0)},
                             parameters={"a": ParameterDisturbance(nominal=0.5, steps=((2.0, 1.0),))})
    w = model.realize(4, 1.0, seed=3)
    w.save(tmp_path / "w.npz")
    w2 = Realization.load(tmp_path / "w.npz")
    assert w2.digest() == w.digest()
    plant = FirstOrderPlant()
    res = run_closed_loop(plant, ConstantInput({"u": 1.0}), sample_time=1.0, n_steps=4, disturbances=w2)
    assert res.input_names == ("u", "c")
    np.testing.assert_allclose(res.input("u"), 1.0 + w.inputs["u"])
    np.testing.assert_allclose(res.input("c"), w.inputs["c"])
    assert np.all(np.abs(w.inputs["c"] - 1.0) < 0.5)
    np.testing.assert_array_equal(w.parameters["a"], [0.5, 0.5, 1.0, 1.0])
    assert plant.a == 1.0


def test_pi_controller_reaches_setpoint():
    pi = PIController(input="u", measurement="x", setpoint=3.0, Kp=0.3, Ti=2.0, sample_time=0.5, u0=0.0,
                      u_min=-5, u_max=5)
    res = run_closed_loop(FirstOrderPlant(), pi, sample_time=0.5, n_steps=100)
    assert res.output("x")[-1] == pytest.approx(3.0, abs=1e-6)
    assert res.diagnostics["error"][-1] == pytest.approx(0.0, abs=1e-5)


def test_results_are_written_as_the_run_goes(tmp_path):
    res = run_closed_loop(FirstOrderPlant(), ConstantInput({"u": 1.0}), sample_time=1.0, n_steps=3,
                          out_dir=tmp_path, manifest={"case": "demo"})
    rows = list(csv.DictReader(open(tmp_path / "result.csv")))
    assert len(rows) == 4 and float(rows[1]["x"]) == res.output("x")[1]
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    assert manifest["status"] == "completed" and manifest["case"] == "demo"
    assert "numpy" in manifest["versions"]
    back = Result.from_npz(tmp_path / "result.npz")
    np.testing.assert_array_equal(back.outputs, res.outputs)
    assert back.manifest["status"] == "completed"


class _BadController:
    input_names = ("u",)
    measurement_names = ("x",)

    def __init__(self, bad):
        self.bad = bad

    def reset(self):
        pass

    def control(self, k, t, y):
        return (self.bad if k == 2 else np.array([1.0])), {"k": k}


@pytest.mark.parametrize("bad,match", [(np.array([np.nan]), "non-finite values at k=2.*u"),
                                       (np.array([1.0, 2.0]), "2 input values at k=2.*expected 1")])
def test_controller_errors_keep_what_was_recorded(tmp_path, bad, match):
    with pytest.raises(ControllerError, match=match):
        run_closed_loop(FirstOrderPlant(), _BadController(bad), sample_time=1.0, n_steps=5, out_dir=tmp_path)
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    assert manifest["status"] == "failed" and "ControllerError" in manifest["error"]
    partial = Result.from_npz(tmp_path / "result.npz")
    assert partial.n_steps == 2 and len(partial.time) == 3
    assert len(list(csv.reader(open(tmp_path / "result.csv")))) == 1 + 2


def test_names_are_checked_before_the_first_step():
    with pytest.raises(VariableError, match="unknown controller input 'U'.*did you mean 'u'"):
        run_closed_loop(FirstOrderPlant(), ConstantInput({"U": 1.0}), sample_time=1.0, n_steps=2)
    with pytest.raises(VariableError, match="disturbed state 'xx'"):
        run_closed_loop(FirstOrderPlant(), ConstantInput({"u": 1.0}), sample_time=1.0, n_steps=2,
                        disturbances=DisturbanceModel(states={"xx": 0.1}).realize(2, 1.0, 0))
    with pytest.raises(OptionError, match="covers 2 steps"):
        run_closed_loop(FirstOrderPlant(), ConstantInput({"u": 1.0}), sample_time=1.0, n_steps=3,
                        disturbances=Realization.none(2))
    with pytest.raises(OptionError, match="sample_time"):
        run_closed_loop(FirstOrderPlant(), ConstantInput({"u": 1.0}), sample_time=-1.0, n_steps=3)
    with pytest.raises(OptionError, match="standard deviation"):
        DisturbanceModel(states={"x": float("nan")})


class _EchoController:
    """u_k = 10 k + (the measured x_k rounded to 1e-6): each input names the step and the measurement it saw."""

    input_names = ("u",)
    measurement_names = ("x",)

    def reset(self):
        self.seen = []

    def control(self, k, t, y):
        self.seen.append((k, t, float(y[0])))
        return np.array([10.0 * k + round(float(y[0]), 6)])


def test_the_plant_receives_u_k_on_the_interval_after_t_k_and_measures_before_it():
    """What the plant was told and when (a recording double), not the master's own record: measure at t_k,
    set u_k once, advance over the `substeps` ticks to t_{k+1} holding u_k, add w_k after the step."""
    plant, ctrl = RecordingPlant(a=0.5, b=0.2, x0=2.0), _EchoController()
    w = DisturbanceModel(states={"x": 0.1}).realize(3, 1.0, seed=1)
    res = run_closed_loop(plant, ctrl, sample_time=1.0, n_steps=3, substeps=2, disturbances=w)
    calls = [c for c in plant.calls if not (c[0] == "get_outputs" and c[2] == plant.output_names)]
    expected = [("reset", 0.0, {})]
    x = 2.0
    for k in range(3):
        u = 10.0 * k + round(x, 6)
        x = exact(x, 0.5, 0.2, u, 1.0) + w.states["x"][k]
        expected += [("get_outputs", float(k), ("x",)), ("set_inputs", float(k), {"u": u}),
                     ("advance", float(k), k + 0.5), ("advance", k + 0.5, k + 1.0), ("set_state", k + 1.0, x)]
    assert [c[:2] for c in calls] == [e[:2] for e in expected]
    for got, want in zip(calls, expected):
        if want[0] in ("advance", "set_state"):
            assert float(np.ravel(got[2])[0]) == pytest.approx(want[2], rel=1e-12), got
        else:
            assert got[2] == want[2], got
    assert [u for _, _, u in plant.log] == [u for u in res.input("u") for _ in range(2)]  # held over both ticks
    assert ctrl.seen == [(k, float(k), float(res.output("x")[k])) for k in range(3)]
    assert res.output("x")[-1] == pytest.approx(x, rel=1e-12)

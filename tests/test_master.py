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
from tests.doubles import FirstOrderPlant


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

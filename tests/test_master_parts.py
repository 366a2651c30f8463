"""A user's own parts passed to run_closed_loop: a manipulator (cosim.manipulators) and an observer
(cosim.observers), checked against what the master's own parts give (docs/master.md)."""
from __future__ import annotations

import numpy as np
import pytest

from cosim.disturbances import Realization
from cosim.errors import VariableError
from cosim.manipulators import Manipulation
from cosim.master import ConstantInput, PIController, run_closed_loop
from cosim.record import RunTables
from cosim.results import Result
from tests.doubles import FirstOrderPlant

N, STEP_AT, STEP = 10, 4, 0.3  # an input step of +0.3 on u from k = 4


def pi() -> PIController:
    return PIController("u", "x", setpoint=1.5, Kp=0.8, Ti=2.0, sample_time=1.0, u0=0.0)


class InputStep(Manipulation):
    """Adds `size` to input `name` from sample `k0` on (the apply hook)."""

    def __init__(self, name: str, k0: int, size: float) -> None:
        self.name, self.k0, self.size = name, k0, size

    def apply(self, k: int, inputs: dict[str, float], plant) -> None:
        if k >= self.k0:
            inputs[self.name] += self.size


class SensorOffset(Manipulation):
    """The controller sees y_k + offset (the measure hook: measurement noise's place), recorded as v:NAME."""

    def __init__(self, name: str, offset: np.ndarray) -> None:
        self.offset, self.columns = offset, {f"v:{name}": offset}

    def measure(self, k: int, y: np.ndarray) -> np.ndarray:
        return y + self.offset[k]


class Samples:
    """An observer that copies every sample it is shown, and the result it gets at the end."""

    def __init__(self) -> None:
        self.k: list[int] = []
        self.rows: list[tuple] = []
        self.finished: list[tuple[Result, BaseException | None]] = []

    def observe(self, k0: int, k1: int, tables: RunTables) -> None:
        for k in range(k0, k1):
            self.k.append(k)
            self.rows.append((tables.time[k], tables.outputs[k].copy(), tables.inputs[k].copy(),
                              tables.diagnostics_at(k)["error"]))

    def finish(self, result: Result, error: BaseException | None) -> None:
        self.finished.append((result, error))


def test_a_manipulator_adding_an_input_step_moves_the_plant_exactly_as_the_same_input_disturbance():
    step = np.where(np.arange(N) >= STEP_AT, STEP, 0.0)
    as_disturbance = run_closed_loop(FirstOrderPlant(), pi(), sample_time=1.0, n_steps=N, substeps=2,
                                     disturbances=Realization(seed=None, n_steps=N, inputs={"u": step},
                                                              additive_inputs=("u",)))
    as_manipulator = run_closed_loop(FirstOrderPlant(), pi(), sample_time=1.0, n_steps=N, substeps=2,
                                     manipulators=[InputStep("u", STEP_AT, STEP)])
    nominal = run_closed_loop(FirstOrderPlant(), pi(), sample_time=1.0, n_steps=N, substeps=2)
    np.testing.assert_array_equal(as_manipulator.outputs, as_disturbance.outputs)
    np.testing.assert_array_equal(as_manipulator.inputs, as_disturbance.inputs)
    # the step acts from t_4: before it the loops agree with the nominal one, after it x differs
    np.testing.assert_array_equal(as_manipulator.outputs[:STEP_AT + 1], nominal.outputs[:STEP_AT + 1])
    assert as_manipulator.inputs[STEP_AT, 0] == pytest.approx(nominal.inputs[STEP_AT, 0] + STEP, abs=1e-15)
    assert abs(as_manipulator.output("x")[STEP_AT + 1] - nominal.output("x")[STEP_AT + 1]) > 0.1
    assert as_disturbance.disturbance_names == ("d:u",) and as_manipulator.disturbance_names == ()


def test_a_measurement_manipulator_changes_what_the_controller_sees_and_is_recorded():
    offset = np.linspace(0.0, 0.09, N)
    res = run_closed_loop(FirstOrderPlant(), pi(), sample_time=1.0, n_steps=N,
                          manipulators=[SensorOffset("x", offset)])
    # the PI's error is setpoint - (x_k + v_k), the plant's x_k itself is untouched
    np.testing.assert_allclose(res.diagnostics["error"], 1.5 - (res.output("x")[:-1] + offset), rtol=0, atol=1e-15)
    assert res.disturbance_names == ("v:x",)
    np.testing.assert_array_equal(res.disturbances[:, 0], offset)


def test_an_observer_sees_every_sample_with_the_values_of_the_result(tmp_path):
    seen = Samples()
    res = run_closed_loop(FirstOrderPlant(), pi(), sample_time=1.0, n_steps=N, observers=[seen],
                          out_dir=tmp_path / "run")
    assert seen.k == list(range(N))
    np.testing.assert_array_equal([r[0] for r in seen.rows], res.time[:-1])
    np.testing.assert_array_equal([r[1] for r in seen.rows], res.outputs[:-1])
    np.testing.assert_array_equal([r[2] for r in seen.rows], res.inputs)
    np.testing.assert_array_equal([r[3] for r in seen.rows], res.diagnostics["error"])
    [(result, error)] = seen.finished
    assert error is None and result is res and result.manifest["status"] == "completed"


class StopAt(Manipulation):
    """Fails at sample `k` (after the controller), as a broken part would."""

    def __init__(self, k: int) -> None:
        self.k = k

    def advanced(self, k: int, plant) -> None:
        if k == self.k:
            raise RuntimeError("broken at k=3")


def test_an_observer_is_told_of_a_failure_with_the_completed_samples():
    seen = Samples()
    with pytest.raises(RuntimeError) as e:
        run_closed_loop(FirstOrderPlant(), pi(), sample_time=1.0, n_steps=N, observers=[seen],
                        manipulators=[StopAt(3)])
    [(partial, error)] = seen.finished
    assert error is e.value and partial is e.value.partial_result
    assert seen.k == [0, 1, 2] and partial.n_steps == 3 and len(partial.time) == 4


def test_an_observer_sees_the_open_loop_blocks_and_a_manipulator_without_schedule_takes_the_per_step_path(
        cstr_fmu, fmu_plant):
    from scenarios.cstr_common import START

    class Blocks(Samples):
        def observe(self, k0: int, k1: int, tables: RunTables) -> None:
            self.rows.append((k0, k1))

    plant, seen, seen_per_step = fmu_plant(cstr_fmu), Blocks(), Blocks()
    blocks = run_closed_loop(plant, ConstantInput({"q": 14.0}), sample_time=0.5, n_steps=2100, observers=[seen],
                             start_values=START)
    assert seen.rows == [(0, 1024), (1024, 2048), (2048, 2100)]  # OPEN_LOOP_BLOCK steps per plant call at most
    per_step = run_closed_loop(plant, ConstantInput({"q": 14.0}), sample_time=0.5, n_steps=2100, start_values=START,
                               observers=[seen_per_step], manipulators=[InputStep("q", 2100, 1.0)])  # never acts
    assert seen_per_step.rows == [(k, k + 1) for k in range(2100)]
    np.testing.assert_array_equal(per_step.outputs, blocks.outputs)  # as tests/test_open_loop_blocks.py


def test_a_manipulator_input_the_plant_does_not_have_is_refused_before_the_run():
    class Feed(Manipulation):
        added_inputs = ("F",)

    with pytest.raises(VariableError, match="F"):
        run_closed_loop(FirstOrderPlant(), pi(), sample_time=1.0, n_steps=2, manipulators=[Feed()])

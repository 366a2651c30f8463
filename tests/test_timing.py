"""Computation time in the master (cosim.timing): what the plant received and when, per timing mode."""
from __future__ import annotations

import math

import numpy as np
import pytest

from cosim import master
from cosim.errors import OptionError
from cosim.master import InputSequence, run_closed_loop
from cosim.timing import Timing
from tests.doubles import FirstOrderPlant

SEQ = [(0.0, {"u": 1.0}), (1.0, {"u": -1.0}), (2.0, {"u": 0.5}), (3.0, {"u": 2.0})]


class FakeClock:
    """perf_counter for the master: controllers advance it by the wall seconds they pretend to take."""

    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


@pytest.fixture
def clock(monkeypatch) -> FakeClock:
    fake = FakeClock()
    monkeypatch.setattr(master.wallclock, "perf_counter", fake)
    return fake


class SlowSequence(InputSequence):
    """The input table, each call taking `seconds[k]` on the fake clock."""

    def __init__(self, clock: FakeClock, seconds: list[float]) -> None:
        super().__init__(SEQ)
        self.clock, self.seconds = clock, seconds

    def control(self, k, t, y):
        self.clock.now += self.seconds[k]
        return super().control(k, t, y)


def received(plant: FirstOrderPlant) -> list[tuple[float, float]]:
    """(start of each advance, input u the plant integrated over it)."""
    return [(round(t0, 12), u) for t0, _, u in plant.log]


def test_delayed_with_a_fixed_latency_holds_the_previous_input_for_the_rounded_up_ticks():
    plant = FirstOrderPlant()
    res = run_closed_loop(plant, InputSequence(SEQ), sample_time=1.0, n_steps=4, substeps=4,
                          timing=Timing("delayed", latency=0.3))  # 0.3 -> 2 ticks of 0.25
    assert received(plant) == [(0.0, 1.0), (0.25, 1.0), (0.5, 1.0), (0.75, 1.0),
                               (1.0, 1.0), (1.25, 1.0), (1.5, -1.0), (1.75, -1.0),
                               (2.0, -1.0), (2.25, -1.0), (2.5, 0.5), (2.75, 0.5),
                               (3.0, 0.5), (3.25, 0.5), (3.5, 2.0), (3.75, 2.0)]
    np.testing.assert_array_equal(res.diagnostics["applied_delay"], [0.0, 0.5, 0.5, 0.5])
    # the plant's state is the exact solution under that piecewise input
    x, a, b = 1.0, 0.5, 2.0
    for _, u in received(plant):
        e = math.exp(-a * 0.25)
        x = e * x + (1 - e) * b * u / a
    assert res.output("x")[-1] == pytest.approx(x, rel=1e-12)


@pytest.mark.parametrize(("latency", "tick", "ticks"), [(0.5, 0.25, 2), (0.3, 0.1, 3), (0.31, 0.1, 4), (0.0, 0.1, 0)])
def test_a_latency_on_a_tick_is_that_many_ticks_not_one_more(latency, tick, ticks):
    # 0.3 / 0.1 is 2.9999999999999996 in floats and 0.5 / 0.25 exactly 2: a latency that lands on a tick (up to
    # rounding) waits that many ticks; only a latency past it waits one more
    assert Timing("delayed", latency=latency).delay_ticks(0.0, tick, substeps=10) == ticks


def test_delayed_with_measured_latency_converts_wall_seconds_by_the_time_unit(clock):
    plant = FirstOrderPlant()
    ctrl = SlowSequence(clock, [50.0, 10.0, 31.0, 75.0])  # seconds; the model's time unit is a minute
    res = run_closed_loop(plant, ctrl, sample_time=1.0, n_steps=4, substeps=4,
                          timing=Timing("delayed", time_unit=60.0))
    # k = 0 is applied at t_0; 10 s -> 1 tick of 15 s; 31 s -> 3 ticks; 75 s > 60 s: at t_k+1, a missed deadline
    np.testing.assert_array_equal(res.diagnostics["applied_delay"], [0.0, 0.25, 0.75, 1.0])
    np.testing.assert_array_equal(res.diagnostics["online_latency"], [50.0, 10.0, 31.0, 75.0])
    np.testing.assert_array_equal(res.diagnostics["deadline_met"], [True, True, True, False])
    u = [u for _, u in received(plant)]
    assert u[4:8] == [1.0, -1.0, -1.0, -1.0] and u[8:12] == [-1.0, -1.0, -1.0, 0.5] and u[12:] == [0.5] * 4


def test_ideal_timing_applies_at_the_sampling_instant_whatever_the_latency(clock):
    plant = FirstOrderPlant()
    res = run_closed_loop(plant, SlowSequence(clock, [50.0] * 4), sample_time=1.0, n_steps=4, substeps=2)
    assert [u for _, u in received(plant)] == [1.0, 1.0, -1.0, -1.0, 0.5, 0.5, 2.0, 2.0]
    assert "deadline_met" not in res.diagnostics and np.all(res.diagnostics["applied_delay"] == 0)
    assert res.manifest["timing"] == {"mode": "ideal", "latency": None, "time_unit": 1.0}


class FakeAdvancedStep:
    """A BackgroundController that logs its calls and takes `background_s[k]` on the fake clock."""

    input_names, measurement_names = ("u",), ("x",)

    def __init__(self, clock: FakeClock, background_s: list[float]) -> None:
        self.clock, self.background_s, self.calls, self.budgets = clock, background_s, [], []

    def reset(self) -> None:
        self.calls.clear()

    def prepare(self, t, y):
        self.calls.append(("prepare", t, float(y[0])))

    def control(self, k, t, y):
        self.clock.now += 0.001
        self.calls.append(("control", k))
        return np.array([float(k)])

    def background(self, k, t, final, budget):
        self.clock.now += self.background_s[k]
        self.calls.append(("background", k, final))
        self.budgets.append(budget)
        return {"V": 10.0 - k}

    def drop_background(self):
        self.calls.append(("drop",))


@pytest.mark.parametrize("mode", ["advanced-step", "ideal"])
def test_background_calls_follow_each_input_and_late_results_are_dropped_in_advanced_step_mode(clock, mode):
    plant = FirstOrderPlant(x0=0.7)
    ctrl = FakeAdvancedStep(clock, [20.0, 70.0, 30.0, 90.0])
    res = run_closed_loop(plant, ctrl, sample_time=1.0, n_steps=4, substeps=60,
                          timing=Timing(mode, time_unit=60.0))
    late = [("drop",)] if mode == "advanced-step" else []
    assert ctrl.calls == [("prepare", 0.0, 0.7), ("control", 0), ("background", 0, False),
                          ("control", 1), ("background", 1, False), *late,
                          ("control", 2), ("background", 2, False),
                          ("control", 3), ("background", 3, True)]  # the last has no deadline: nothing follows
    np.testing.assert_array_equal(res.diagnostics["V"], [10.0, 9.0, 8.0, 7.0])
    np.testing.assert_allclose(res.diagnostics["background_time"], [20.0, 70.0, 30.0, 90.0])
    if mode == "advanced-step":
        np.testing.assert_array_equal(res.diagnostics["deadline_met"], [True, False, True, True])
        # 1 ms online -> one tick of 1 s, as any delayed input
        np.testing.assert_allclose(res.diagnostics["applied_delay"], [0.0] + [1 / 60] * 3)
    else:
        assert "deadline_met" not in res.diagnostics


def test_a_lookahead_of_m_samples_moves_the_background_deadline_to_t_k_plus_m(clock):
    plant = FirstOrderPlant(x0=0.7)
    ctrl = FakeAdvancedStep(clock, [70.0, 110.0, 130.0, 90.0])
    ctrl.lookahead = 2  # each background result gives the input two samples later: 120 s, less the online 1 ms
    res = run_closed_loop(plant, ctrl, sample_time=1.0, n_steps=4, substeps=60,
                          timing=Timing("advanced-step", time_unit=60.0))
    np.testing.assert_array_equal(res.diagnostics["deadline_met"], [True, True, False, True])
    assert ctrl.calls.count(("drop",)) == 1
    assert ctrl.calls[ctrl.calls.index(("drop",)) - 1] == ("background", 2, False)  # the 130 s one


def test_a_late_background_takes_its_overrun_from_the_next_ones_budget(clock):
    plant = FirstOrderPlant(x0=0.7)
    ctrl = FakeAdvancedStep(clock, [20.0, 100.0, 30.0, 10.0, 5.0])
    res = run_closed_loop(plant, ctrl, sample_time=1.0, n_steps=5, substeps=60,
                          timing=Timing("advanced-step", time_unit=60.0))
    # 60 s a sample less the 1 ms online call; the 100 s call ran 40 s into the next sample, so the 30 s one
    # after it had 20 s and missed too (10 s over), leaving 50 s to the next; the last call has no deadline
    assert ctrl.budgets[-1] is None
    np.testing.assert_allclose(ctrl.budgets[:4], [59.999, 59.999, 60.0 - 40.001, 60.0 - 10.001], rtol=0, atol=1e-9)
    np.testing.assert_allclose(res.diagnostics["background_budget"][:4], ctrl.budgets[:4], rtol=0, atol=1e-9)
    assert np.isnan(res.diagnostics["background_budget"][4])
    np.testing.assert_array_equal(res.diagnostics["deadline_met"], [True, False, False, True, True])
    assert ctrl.calls.count(("drop",)) == 2


def test_advanced_step_timing_needs_a_background_controller():
    with pytest.raises(OptionError, match="advanced-step.*InputSequence has none"):
        run_closed_loop(FirstOrderPlant(), InputSequence(SEQ), sample_time=1.0, n_steps=2, timing="advanced-step")


@pytest.mark.parametrize("options, culprit", [({"mode": "late"}, "timing mode 'late'"),
                                              ({"mode": "delayed", "latency": -1.0}, "latency=-1.0"),
                                              ({"mode": "delayed", "time_unit": math.inf}, "time_unit=inf")])
def test_bad_timing_options_are_named(options, culprit):
    with pytest.raises(OptionError, match=culprit.replace("(", r"\(")):
        Timing(**options)

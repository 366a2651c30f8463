"""The study layer's timing modes: which controller and loop options each gives, and the time-split stage cost."""
from __future__ import annotations

import numpy as np
import pytest

from controllers import cstr as C
from controllers import formulations as F
from controllers.advanced_step import AdvancedStepMPC
from controllers.mpc import MPC
from cosim.errors import OptionError
from cosim.results import Result
from scenarios import study


@pytest.mark.parametrize("timing, cls, substeps", [("ideal", MPC, None), ("delayed", MPC, 60),
                                                    ("advanced-step", AdvancedStepMPC, 60)])
def test_each_timing_gives_its_controller_and_one_second_ticks(timing, cls, substeps):
    ctrl, loop = study.timed(C.problem(N=5), F.tracking(), timing)
    assert type(ctrl) is cls
    assert loop.get("substeps") == substeps
    if timing != "ideal":
        assert loop["timing"].mode == timing and loop["timing"].time_unit == 60.0


@pytest.mark.parametrize("plant, prediction", [("fmu", "integrator"), ("collocation", "element")])
def test_the_advanced_step_prediction_follows_the_plant_kind(plant, prediction):
    ctrl, _ = study.timed(C.problem(N=5), F.tracking(), "advanced-step", plant=plant)
    assert ctrl.prediction == prediction
    ctrl, _ = study.timed(C.problem(N=5), F.tracking(), "advanced-step", plant=plant, prediction="element")
    assert ctrl.prediction == "element"  # an explicit choice wins
    with pytest.raises(OptionError, match="plant kind 'euler'"):
        study.prediction_of("euler")


def test_the_collocation_plant_takes_the_advanced_step_update_at_t_k_and_refuses_delays():
    _, loop = study.timed(C.problem(N=5), F.tracking(), "advanced-step", plant="collocation")
    assert "substeps" not in loop and loop["timing"].latency == 0.0
    with pytest.raises(OptionError, match="timing 'delayed' needs a plant that can be stepped by 1 s ticks"):
        study.timed(C.problem(N=5), F.tracking(), "delayed", plant="collocation")


def test_an_unknown_timing_is_named_with_the_valid_ones():
    with pytest.raises(OptionError, match="timing 'late'; valid: ideal, delayed, advanced-step"):
        study.timed(C.problem(N=5), F.tracking(), "late")


def test_a_late_input_splits_its_stage_between_the_held_and_the_new_input():
    """Lec = -q (2 cB - 1/2): a stage whose input came 15 s late of 60 is 1/4 u_{k-1}, 3/4 u_k."""
    res = Result(time=np.arange(4.0), output_names=("cA", "cB"), outputs=np.array([[0.5, 0.6]] * 4),
                 input_names=("q",), inputs=np.array([[10.0], [20.0], [12.0]]),
                 diagnostics={"applied_delay": np.array([0.0, 0.25, 1.0])}, manifest={"sample_time": 1.0})
    costs = study.stage_costs(res, C.Lec, C.LSS, ("cA", "cB"), ("q",))
    lec = lambda q: -q * (2 * 0.6 - 0.5)
    np.testing.assert_allclose(costs, [lec(10.0) - C.LSS, 0.25 * lec(10.0) + 0.75 * lec(20.0) - C.LSS,
                                       lec(20.0) - C.LSS], rtol=1e-14)

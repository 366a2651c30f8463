"""eMPC-sc in closed loop on the train as a system of two column FMUs (strong coupling) against the single train FMU.

Issue 30's goal: every state equal within relative 1e-6 and the accumulated cost to 4 significant digits. The same
controller object (eMPC-sc 0.9 at N = 3, from the economic first solve at x0 as the Table 4 rows) and the same
realization (seed 7, Table 4's feed noise) run on the FMU (plant kind "fmu") and on the system loaded from the SSP
(plant kind "system", scenarios.distillation_system.train_plant). The test can fail: Gauss-Seidel at the sample
step, column 1's bottoms exchanged once a minute, misses the tolerance (asserted, with the measured gap).
"""
from __future__ import annotations

import numpy as np
import pytest

from controllers import distillation as D
from controllers.mpc import MPC
from cosim.errors import OptionError, VariableError
from cosim.results import Result
from fmus import distillation as dist
from scenarios import distillation_study as S
from scenarios.distillation_system import train_plant

N_FAST, STEPS = 3, 3  # a 3-element horizon, 3 samples: the N = 25, 10-sample row is the docs' rerun
SEED = 7
RTOL = 1e-6           # issue 30's goal, relative, in every state
ATOL = 1e-8           # for the states near 0 (smallest impurity 1.2e-8): 100 x CVODE's atol (1e-10)
COST_RTOL = 5e-5      # 4 significant digits
CASE = "eMPC-sc 0.9"


@pytest.fixture(scope="module")
def controller() -> MPC:
    """eMPC-sc 0.9 at N = 3, starting from the pure economic first solve at x0 (D.economic_first_solve)."""
    start, steps = D.economic_first_solve(N_FAST, 300.0)
    assert start is not None, [(s.name, s.outcome.status) for s in steps]
    form = {f.name: f for f in D.table4_formulations()}[CASE]
    return MPC(D.problem(N=N_FAST, solver=D.solver_options(form, 300.0)), form, safe_input=D.U_SS, start=start)


def closed_loop(plant, controller: MPC) -> Result:
    """STEPS samples from x0 under Table 4's feed noise of SEED (the master resets the controller)."""
    with plant:
        return S.TRAIN.run(plant, controller, STEPS, S.noise(SEED))


def states(result: Result) -> np.ndarray:
    """The plant's states at t_0..t_STEPS, in the train's state order."""
    return np.column_stack([result.output(n) for n in dist.definition().state_names])


@pytest.fixture(scope="module")
def on_train(controller, distillation_fmu) -> Result:
    return closed_loop(S.make_plant("fmu"), controller)


def test_the_system_answers_to_the_train_fmus_names():
    train = dist.definition()
    with train_plant() as plant:
        assert sorted(plant.input_names) == sorted(train.input_names)  # in component order: col1's, then col2's
        assert plant.state_names == tuple(train.state_names)
        assert plant.parameter_names == ("qF",)
        assert {*train.state_names, *train.extra_output_names} <= set(plant.output_names)
        assert plant.get_outputs(["xD1_A"])[0] == plant.get_outputs(["col1.xA[41]"])[0] == train.x0[
            train.state_names.index("col1.xA[41]")]
        valid = "LT1, VB1, D1, B1, F, zA, zB, LT2, VB2, D2, B2"
        with pytest.raises(VariableError, match=rf"input 'LT3' .*did you mean 'LT2' or 'LT1'\?\); valid: {valid}$"):
            plant.set_inputs({"LT3": 1.0})


def test_strongly_coupled_system_loop_equals_the_single_train_loop(controller, on_train):
    on_system = closed_loop(S.make_plant("system"), controller)
    assert on_system.manifest["plant"] == "RenamedPlant" and on_train.manifest["plant"] == "FMUPlant"
    with S.make_plant("system") as plant:  # the System's digest: the column FMUs', the wires, the algorithm
        assert on_system.manifest["fmu_sha256"] == plant.plant.sha256 != on_train.manifest["fmu_sha256"]
    assert all(on_system.diagnostics["success"]) and all(on_train.diagnostics["success"])
    # the same realization reached both plants: F, zA, zB off their nominal values, equal
    for name in S.NOISE_STD:
        np.testing.assert_array_equal(on_system.input(name), on_train.input(name))
        assert np.all(on_system.input(name) != D.NOMINAL[name])
    # measured: 0.0 in every state and the cost (one CVode over both columns evaluates the train's right-hand
    # side in the train's order); the goal's tolerance is what is asserted
    np.testing.assert_allclose(states(on_system), states(on_train), rtol=RTOL, atol=ATOL)
    np.testing.assert_allclose(on_system.inputs, on_train.inputs, rtol=RTOL, atol=ATOL)
    cost, cost_train = S.accumulated_cost(on_system)[0], S.accumulated_cost(on_train)[0]
    assert cost == pytest.approx(cost_train, rel=COST_RTOL)
    assert cost_train == pytest.approx(-22.2899, abs=1e-4)  # measured at N = 3, 3 samples (all 10 at N = 25: docs)


def test_gauss_seidel_at_the_sample_step_misses_the_tolerance(controller, on_train):
    """The same loop with column 1's bottoms passed to column 2 once per sample: first order in h = 1 min."""
    on_gs = closed_loop(train_plant("gauss-seidel", step_size=D.H), controller)
    x_gs, x_train = states(on_gs), states(on_train)
    np.testing.assert_array_equal(x_gs[0], x_train[0])  # x0
    excess = np.abs(x_gs - x_train) / (ATOL + RTOL * np.abs(x_train))
    # measured: the largest |dx| 4.2e-2 (col2.M[41] at t_3), 1.2e5 x the tolerance; column 1 within it until
    # the inputs differ (0.06 x at t_1), then 9.5e3 x at t_3
    assert excess.max() > 1e3, excess.max()
    with pytest.raises(AssertionError):
        np.testing.assert_allclose(x_gs, x_train, rtol=RTOL, atol=ATOL)
    # and the cost differs in its third digit (measured -22.2118 against -22.2899)
    assert S.accumulated_cost(on_gs)[0] != pytest.approx(S.accumulated_cost(on_train)[0], rel=COST_RTOL)


def test_only_a_study_with_a_system_offers_the_system_plant():
    from scenarios.cstr_common import CSTR
    assert S.TRAIN.plants == ("fmu", "collocation", "system") and CSTR.plants == ("fmu", "collocation")
    with pytest.raises(OptionError, match="plant kind 'system'; valid: fmu, collocation$"):
        CSTR.make_plant("system")
    with pytest.raises(OptionError, match="plant kind 'sys'; valid: fmu, collocation, system$"):
        S.check_options(["Tracking"], ["nominal"], "sys", "unit", "ideal")

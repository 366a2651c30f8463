"""The honest early stop of warm solves (controllers.ocp.EarlyStop): IPOPT's acceptable termination, counted as
success only for warm solves that ask for it, stopping sooner at an objective near the converged one."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from controllers import cstr as C
from controllers import formulations as F
from controllers.ocp import ACCEPTABLE, SUCCESS, CollocationOCP, EarlyStop, SolverOptions
from cosim.errors import OptionError


@pytest.mark.parametrize("kwargs", [dict(rtol=0.0), dict(constr_viol=-1.0), dict(iterations=0),
                                    dict(iterations=True), dict(iterations=1.5)])
def test_bad_early_stop_settings_are_refused(kwargs):
    with pytest.raises(OptionError, match="EarlyStop"):
        EarlyStop(**kwargs)


def test_the_stop_is_in_the_warm_solve_only_and_its_acceptable_status_counts_there():
    opts = SolverOptions(early_stop=EarlyStop(rtol=1e-5, constr_viol=1e-4, iterations=3))
    warm, cold = opts.ipopt(warm=True), opts.ipopt(warm=False)
    assert (warm["acceptable_iter"], warm["acceptable_obj_change_tol"], warm["acceptable_constr_viol_tol"]) \
        == (3, 1e-5, 1e-4)
    assert not any(k.startswith("acceptable") for k in cold)
    assert opts.accepts(ACCEPTABLE, warm=True) and not opts.accepts(ACCEPTABLE, warm=False)
    assert not SolverOptions().accepts(ACCEPTABLE, warm=True) and SolverOptions().accepts(SUCCESS, warm=True)
    opts.check()  # IPOPT takes the options


def _warm_solve(early_stop: EarlyStop | None):
    """eMPC-sc 0.99 of the CSTR (N = 20): a cold solve at x0, then a warm one from it at a moved state."""
    ocp = CollocationOCP(C.problem(N=20, solver=SolverOptions(early_stop=early_stop)), F.stabilizing(0.99))
    x0 = np.array([C.X_SS[0] + 0.2, C.X_SS[1] - 0.05])
    first = ocp.solve(x0, ocp.cold_guess(x0), None, cold=True)
    assert first[0].status == SUCCESS
    x1 = ocp.predict(x0, first[1].u[0]) + np.array([0.05, -0.02])  # the next sample, disturbed
    return ocp.solve(x1, ocp.shift(first[1].iterate), None, cold=False)


def test_a_loose_early_stop_ends_sooner_near_the_converged_objective():
    full, full_plan = _warm_solve(None)
    early, early_plan = _warm_solve(EarlyStop(rtol=1e-2, constr_viol=1e-2, iterations=1))
    assert full.status == SUCCESS
    assert early.status == ACCEPTABLE and early.success
    assert early.iterations < full.iterations
    assert early.primal_infeasibility <= 1e-2
    assert abs(early_plan.objective - full_plan.objective) <= 1e-2 * abs(full_plan.objective)


def test_without_early_stop_the_warm_solve_is_unchanged():
    a, plan_a = _warm_solve(None)
    b, plan_b = _warm_solve(replace(EarlyStop(), rtol=1e-30, constr_viol=1e-30))  # a stop that never triggers
    assert (a.status, a.iterations) == (b.status, b.iterations)
    np.testing.assert_array_equal(plan_a.iterate.w, plan_b.iterate.w)


def _shifted_warm_solve(delta: float):
    """The CSTR's warm eMPC-sc solve of _warm_solve with SolverOptions.hessian_shift = delta."""
    pb = C.problem(N=40)
    ocp = CollocationOCP(replace(pb, solver=replace(pb.solver, hessian_shift=delta)), F.stabilizing(0.5))
    x0 = C.X0
    first = ocp.solve(x0, ocp.cold_guess(x0), None, cold=True)
    x1 = ocp.predict(x0, first[1].u[0]) + np.array([0.05, -0.02])
    return ocp, ocp.solve(x1, ocp.shift(first[1].iterate), None, cold=False)


def test_a_hessian_shift_changes_the_newton_steps_not_the_optimum():
    """delta on the Hessian's diagonal leaves the KKT conditions as they are: the same optimum, other iterates."""
    _, (a, plan_a) = _shifted_warm_solve(0.0)
    ocp, (b, plan_b) = _shifted_warm_solve(1e-2)
    assert a.status == b.status == SUCCESS and a.iterations != b.iterations
    np.testing.assert_allclose(plan_b.u, plan_a.u, atol=1e-5)
    assert abs(plan_b.objective - plan_a.objective) <= 1e-7 * abs(plan_a.objective)
    H = ocp.solver.get_function("nlp_hess_l")
    args = [np.random.default_rng(1).normal(size=H.sparsity_in(i).shape) for i in range(H.n_in())]
    exact = ocp.cold_solver.get_function("nlp_hess_l")
    np.testing.assert_allclose(np.asarray(H(*args) - exact(*args)), 1e-2 * np.eye(ocp.n_w), atol=1e-12)


@pytest.mark.parametrize("delta", [-1e-6, float("nan"), float("inf")])
def test_a_bad_hessian_shift_is_refused(delta):
    with pytest.raises(OptionError, match="hessian_shift"):
        SolverOptions(hessian_shift=delta)

"""Every setting that changes numbers, checked end to end against a reference that would fail if it were ignored.

Values are chosen away from the defaults and compared on the early rows, where they matter most: CVode's
rtol / atol against casadi cvodes at 1e-13 (the default rtol 1e-8 misses the tight tolerance by 30x),
`cosim simulate --start / --input / --rtol`, the noise seed through the FMU's state, and the OCP's delta (11g),
omega (8) and rho (11a) recomputed from the decoded plan with the stage costs evaluated outside the NLP.
"""
from __future__ import annotations

import csv

import casadi as ca
import numpy as np
import pytest

from controllers import cstr as C
from controllers import formulations as F
from controllers.ocp import CollocationOCP
from cosim.cli import main
from cosim.disturbances import DisturbanceModel
from cosim.master import InputSequence, run_closed_loop
from fmus import cstr

MODEL = cstr.definition()
X0 = np.array([0.1, 1.0])
STEPS = [(0.0, {"q": 20.0}), (3.0, {"q": 10.0}), (6.0, {"q": 17.0})]  # the input bounds and back


def cvodes(x0, inputs, h: float = 1.0, tol: float = 1e-13) -> np.ndarray:
    """x_k at t_k = k h under the ZOH inputs[k] (rows of q), by casadi cvodes."""
    x, u, p = MODEL.symbols()
    step = ca.integrator("step", "cvodes", {"x": x, "p": ca.vertcat(u, p), "ode": MODEL.ode_function()(x, u, p)},
                         0.0, h, {"abstol": tol, "reltol": tol, "max_num_steps": 1000000})
    xs = [np.asarray(x0, dtype=float)]
    for row in inputs:
        xs.append(np.asarray(step(x0=xs[-1], p=np.r_[row, MODEL.p0])["xf"]).ravel())
    return np.array(xs)


def relative_error(cstr_fmu, fmu_plant, **tolerances) -> float:
    """Largest relative error of the FMU plant (CVode at `tolerances`) over 10 min of STEPS from x0 = (0.1, 1)."""
    plant = fmu_plant(cstr_fmu, **tolerances)
    res = run_closed_loop(plant, InputSequence(STEPS), sample_time=1.0, n_steps=10, start_values={"cA": 0.1, "cB": 1.0})
    got = np.column_stack([res.output(n) for n in MODEL.state_names])
    ref = cvodes(X0, res.inputs)
    return float(np.max(np.abs(got - ref) / np.abs(ref)))


def test_cvode_tolerances_reach_the_integrator(cstr_fmu, fmu_plant):
    """rtol 1e-12 meets 1e-9 relative, the default (1e-8, measured 2.9e-8) does not; a loose rtol or atol shows."""
    tight = relative_error(cstr_fmu, fmu_plant, rtol=1e-12, atol=1e-14)
    default = relative_error(cstr_fmu, fmu_plant)
    assert tight < 1e-9 < default < 1e-6
    assert relative_error(cstr_fmu, fmu_plant, rtol=1e-4, atol=1e-6) > 1e-5
    assert relative_error(cstr_fmu, fmu_plant, rtol=1e-12, atol=1e-4) > 100 * tight  # atol alone loosened


def test_simulate_start_input_and_rtol_reach_the_fmu(cstr_fmu, tmp_path):
    """`cosim simulate` from (0.9, 0.2) (the FMU starts at (0.5, 0.5)) at q = 17 (default 12): the first rows."""
    out = tmp_path / "run.csv"
    assert main(["--quiet", "simulate", str(cstr_fmu), "--stop-time", "5", "--step", "1", "--input", "q=17",
                 "--start", "cA=0.9", "--start", "cB=0.2", "--rtol", "1e-12", "--out", str(out)]) == 0
    rows = np.array([[float(v) for v in r[:3]] for r in list(csv.reader(open(out)))[1:]])  # time, cA, cB; u:q after
    np.testing.assert_array_equal(rows[:, 0], np.arange(6.0))
    ref = cvodes([0.9, 0.2], np.full((5, 1), 17.0))
    np.testing.assert_allclose(rows[:, 1:], ref, rtol=3e-9, atol=0)  # the default rtol 1e-8 gives ~3e-8
    assert rows[1, 1] < 0.8 and rows[1, 2] > 0.3  # the start really moved: far from the steady state's 0.5


def test_noise_seed_enters_the_fmu_state(cstr_fmu, fmu_plant):
    """x_{k+1} = F(x_k, u_k) + w_k on the FMU, w drawn from the seed; another seed moves the states."""
    model = DisturbanceModel(states={"cA": 0.01, "cB": 0.01})
    runs = {}
    for seed in (3, 4):
        w = model.realize(6, 1.0, seed)
        res = run_closed_loop(fmu_plant(cstr_fmu, rtol=1e-12, atol=1e-14), InputSequence(STEPS), sample_time=1.0,
                              n_steps=6, disturbances=w, start_values={"cA": 0.1, "cB": 1.0})
        x = np.column_stack([res.output(n) for n in MODEL.state_names])
        for k in range(6):
            expected = cvodes(x[k], res.inputs[k:k + 1])[1] + np.array([w.states["cA"][k], w.states["cB"][k]])
            np.testing.assert_allclose(x[k + 1], expected, rtol=1e-9)
        runs[seed] = x
    assert np.abs(runs[3][1:] - runs[4][1:]).min() > 1e-6


def _first_plan(form: F.Formulation, N: int = 15, **overrides):
    ocp = CollocationOCP(C.problem(N=N, **overrides), form)
    outcome, plan = ocp.solve(C.X0, ocp.cold_guess(C.X0), None, cold=True)
    assert outcome.success
    return ocp, plan


def _costs(plan) -> tuple[float, float]:
    """(sum Lec, sum Ltr) of a plan, evaluated on numpy arrays outside the NLP."""
    stages = list(zip(plan.x[:-1], plan.u))
    return float(sum(C.Lec(z, v) for z, v in stages)), float(sum(C.Ltr(z, v) for z, v in stages))


@pytest.mark.parametrize("omega", [0.25, 1.0])
def test_omega_weights_ltr_in_the_objective(omega):
    """eMPC-reg (8): the optimal objective is sum Lec + omega sum Ltr (slacks 0 on N = 15)."""
    _, plan = _first_plan(F.regularized(omega))
    lec, ltr = _costs(plan)
    assert plan.slack_state_max < 1e-9 and plan.slack_end_max < 1e-9
    assert plan.objective == pytest.approx(lec + omega * ltr, abs=1e-4)  # rho x slacks of 1e-9 each
    assert plan.V == pytest.approx(ltr, rel=1e-12) and plan.Lec_pred == pytest.approx(lec, rel=1e-12)


@pytest.mark.parametrize("rho", [10.0, 1e3])
def test_rho_prices_the_slacks(rho):
    """On N = 3 the endpoint (11f) is out of reach: objective = sum Lec + rho (|z_N - x_ss|_1 + the soft-bound
    violations of cB at the element ends) (11a), every term recomputed from the plan."""
    _, plan = _first_plan(F.economic(), N=3, rho=rho, soft_bounds_at="boundaries")
    lec, _ = _costs(plan)
    deviation = float(np.abs(plan.x[-1] - C.X_SS).sum())
    cB = plan.x[1:, 1]
    violation = float(np.sum(np.maximum(0.45 - cB, 0) + np.maximum(cB - 1.0, 0)))
    assert deviation > 1e-3
    assert plan.objective == pytest.approx(lec + rho * (deviation + violation), rel=1e-6)


@pytest.mark.parametrize("delta", [0.99, 0.3])
def test_delta_sets_the_bound_of_the_stabilizing_constraint(delta):
    """(11g) with V_{k-1} := the V of the unconstrained plan binds: V_k - V_{k-1} = -delta Ltr(x_{k-1}, u_{k-1}) + S."""
    ocp = CollocationOCP(C.problem(N=15), F.stabilizing(delta))
    outcome, free = ocp.solve(C.X0, ocp.cold_guess(C.X0), None, cold=True)  # (11g) dropped
    assert outcome.success
    V_prev, ltr_prev = _costs(free)[1], float(C.Ltr(C.X0, free.u[0]))
    outcome, plan = ocp.solve(C.X0, ocp.cold_guess(C.X0), (V_prev, ltr_prev), cold=True)
    assert outcome.success
    V = _costs(plan)[1]
    assert abs(plan.lambda_sc) > 1e-3  # active
    # binding up to IPOPT's complementarity (measured 1e-6 and 2e-6); a delta off by 0.01 moves it by 0.04
    assert V - V_prev + delta * ltr_prev - plan.S == pytest.approx(0.0, abs=1e-4)
    assert V < V_prev - 0.2 * ltr_prev  # and it moved the plan


def test_the_slack_of_11g_takes_what_cannot_descend():
    """With V_{k-1} = 0, (11g) cannot hold: S = V_k + delta Ltr(x_{k-1}, u_{k-1}) exactly (rho prices it)."""
    delta, ltr_prev = 0.5, 4.0
    ocp = CollocationOCP(C.problem(N=15), F.stabilizing(delta))
    outcome, plan = ocp.solve(C.X0, ocp.cold_guess(C.X0), (0.0, ltr_prev), cold=True)
    assert outcome.success
    V = _costs(plan)[1]
    assert plan.S > 1.0 and plan.S == pytest.approx(V + delta * ltr_prev, rel=1e-6)
    assert plan.slack_end_max < 1e-6  # the endpoint slack is another variable

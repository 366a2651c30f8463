"""The CSTR formulations on short horizons (N = 15): convergence, bounds, the eMPC-sc certificate, fallbacks.

Closed loops use the paper's own plant (CollocationPlant), so the nominal prediction is exact and the
descent certificate of Lemma 17 must hold with S = 0 (tolerance 1e-6 = DESCENT_TOL, 100 x IPOPT's tol);
one runs on the FMU plant through the master. The full Tables 1-2 (N = 100) on both plants run by default
(about 10 s each).
"""
from __future__ import annotations

import numpy as np
import pytest

from controllers import cstr as C
from controllers import formulations as F
from controllers.continuation import continuation
from controllers.mpc import DESCENT_TOL, MPC
from controllers.ocp import CollocationOCP, SolverOptions
from cosim.errors import ControllerError, OptionError
from cosim.plants.collocation import CollocationPlant
from cosim.pytest_plugin import assert_descent
from fmus import cstr
from scenarios import study

N_SHORT = 15
FORMULATIONS = [F.tracking(), F.economic(), F.regularized(0.5), F.stabilizing(0.5), F.stabilizing(0.01)]


def closed_loop(ctrl: MPC, n_steps: int, x0=C.X0) -> list[tuple[np.ndarray, np.ndarray, dict]]:
    """x_{k+1} = plant(x_k, u_k): (x_k, u_k, diagnostics_k) for k < n_steps, without the master."""
    plant = CollocationPlant(cstr.definition(), C.H)
    plant.reset(dict(zip(plant.state_names, x0)))
    ctrl.reset()
    rows = []
    for k in range(n_steps):
        x = plant.get_state()
        u, diag = ctrl.control(k, k * C.H, x)
        rows.append((x, u, diag))
        plant.set_inputs(dict(zip(plant.input_names, u)))
        plant.advance((k + 1) * C.H)
    return rows


@pytest.mark.parametrize("form", FORMULATIONS, ids=lambda f: f.name)
def test_formulation_converges_within_bounds(form):
    ctrl = MPC(C.problem(N=N_SHORT), form)
    rows = closed_loop(ctrl, 4)
    for x, u, d in rows:
        assert d["success"] and d["status"] == "Solve_Succeeded" and not d["fallback"]
        assert 10.0 - 1e-8 <= u[0] <= 20.0 + 1e-8
        assert u.shape == (1,) and d["pred_u"].shape == (N_SHORT, 1) and d["pred_x"].shape == (N_SHORT + 1, 2)
        np.testing.assert_allclose(d["pred_x"][0], x)
        assert d["slack_end_max"] < 1e-6 and d["iterations"] > 0 and d["solve_time"] > 0
    assert all(d["iterations"] < rows[0][2]["iterations"] for _, _, d in rows[1:])  # warm starts pay off


def test_prediction_is_the_plant_step():
    ctrl = MPC(C.problem(N=N_SHORT), F.economic())
    (x0, u0, d0), (x1, _, _) = closed_loop(ctrl, 2)
    np.testing.assert_allclose(d0["pred_x"][1], x1, atol=1e-7)  # same Radau element, IPOPT tol 1e-8


@pytest.mark.parametrize("delta", [0.99, 0.5, 0.01])
def test_stabilizing_constraint_certifies_descent(delta):
    ctrl = MPC(C.problem(N=N_SHORT), F.stabilizing(delta))
    rows = closed_loop(ctrl, 6)
    first = rows[0][2]
    assert np.isnan(first["descent_margin"]) and first["descent_ok"] and abs(first["lambda_sc"]) < 1e-6
    def V(d):  # (10) from the prediction, Ltr evaluated on numpy arrays, outside the OCP
        return float(sum(C.Ltr(z, v) for z, v in zip(d["pred_x"][:-1], d["pred_u"])))

    for k, (x, u, d) in enumerate(rows[1:], start=1):
        prev_x, prev_u, prev_d = rows[k - 1]
        ltr_prev = float(C.Ltr(prev_x, prev_u))
        assert d["V"] == pytest.approx(V(d), rel=1e-10) and prev_d["V"] == pytest.approx(V(prev_d), rel=1e-10)
        margin = V(d) - V(prev_d) + delta * ltr_prev - d["S"]  # (10) + (11g)
        assert d["S"] < 1e-6, "nominal: (11g) holds without its slack"
        assert d["descent_ok"] and d["descent_margin"] <= DESCENT_TOL
        assert d["descent_margin"] == pytest.approx(margin, abs=1e-9)
        assert d["lambda_sc"] >= -1e-8


def test_solver_is_built_once():
    ctrl = MPC(C.problem(N=N_SHORT), F.stabilizing(0.5))
    cold, warm = ctrl.ocp.cold_solver, ctrl.ocp.solver
    closed_loop(ctrl, 3)
    closed_loop(ctrl, 2)  # after reset()
    assert ctrl.ocp.cold_solver is cold and ctrl.ocp.solver is warm


def test_iteration_callback_sees_every_iterate_of_every_solve():
    seen: list[tuple[np.ndarray, float, np.ndarray]] = []
    ctrl = MPC(C.problem(N=N_SHORT), F.stabilizing(0.5), iteration_callback=lambda w, f, g: seen.append((w, f, g)))
    lbw, ubw, lbg, ubg = ctrl.ocp.bounds()
    equality = lbg == ubg
    plant = CollocationPlant(cstr.definition(), C.H)
    plant.reset(dict(zip(plant.state_names, C.X0)))
    for k in range(3):  # the cold solve, then two warm ones
        n_seen = len(seen)
        u, d = ctrl.control(k, k * C.H, plant.get_state())
        assert len(seen) - n_seen >= d["iterations"] + 1  # iterations 0 ... n (IPOPT may report more)
        w_last, f_last, g_last = seen[-1]
        assert w_last.shape == (ctrl.ocp.n_w,) and w_last[:1] == pytest.approx(u, abs=1e-6)
        assert g_last.shape == (ctrl.ocp.n_g,) and lbw.shape == ubw.shape == w_last.shape
        assert np.abs(g_last[equality]).max() < 1e-6  # the collocation equations hold at the solution
        if k == 0:  # g is the constraints at the iterate's own w (at k = 0 the (11g) data are zeros)
            w_1, _, g_1 = seen[n_seen + 1]
            g_of_w = ctrl.ocp.solver.get_function("nlp_g")(w_1, ctrl.ocp.params(C.X0))
            np.testing.assert_allclose(g_1, np.asarray(g_of_w).ravel(), rtol=0, atol=1e-12)
        ineq = ~equality
        ineq[-1] = k > 0  # (11g), the last row, is left out at k = 0
        assert np.all(g_last[ineq] <= ubg[ineq] + 1e-6) and np.all(g_last[ineq] >= lbg[ineq] - 1e-6)
        # the returned point is projected onto the original bounds (honor_original_bounds): its L1 slacks,
        # up to 1e-8 below zero in the last iterate, times rho = 1e4, move the objective by ~1e-4
        assert f_last == pytest.approx(d["objective"], rel=1e-4)
        plant.set_inputs(dict(zip(plant.input_names, u)))
        plant.advance((k + 1) * C.H)


def test_labels_name_every_variable_and_row_where_their_bounds_are():
    ocp = CollocationOCP(C.problem(N=3), F.stabilizing(0.5))
    lbw, ubw, lbg, ubg = ocp.bounds()
    assert len(ocp.w_labels) == ocp.n_w and len(ocp.g_labels) == ocp.n_g
    assert ocp.n_eq == sum(label.startswith("collocation") for label in ocp.g_labels) == 3 * 2 * 3  # N nx d
    assert [ocp.w_labels[i] for i in ocp.input_indices().ravel()] == ["v_0.q", "v_1.q", "v_2.q"]
    assert (ocp.w_labels[-1], ocp.g_labels[-1]) == ("S", "(11g)")
    # collocation rows: = 0; lb_i, end_lb: a lower bound; ub_i, end_ub, (11g): an upper bound
    for label, lo, hi in zip(ocp.g_labels, lbg, ubg):
        if label.startswith("collocation"):
            assert lo == hi == 0, label
        else:
            assert np.isfinite(lo if label.startswith(("lb_", "end_lb")) else hi) and lo != hi, label
    assert "lb_2.cB@2" in ocp.g_labels and "Z_1.cA@0" in ocp.w_labels and "eps_0.cB@2" in ocp.w_labels  # cB is soft


def test_failed_first_solve_applies_the_safe_input():
    problem = C.problem(N=N_SHORT, solver=SolverOptions(max_iter=1))
    ctrl = MPC(problem, F.economic(), safe_input=C.U_SS)
    (_, u, d), = closed_loop(ctrl, 1)
    assert d["fallback"] and not d["success"] and d["status"] == "Maximum_Iterations_Exceeded"
    np.testing.assert_array_equal(u, C.U_SS)
    with pytest.raises(ControllerError, match="no safe_input"):
        closed_loop(MPC(problem, F.economic()), 1)


def test_failed_warm_solve_applies_the_shifted_plan():
    ctrl = MPC(C.problem(N=N_SHORT), F.stabilizing(0.5))
    failing = CollocationOCP(C.problem(N=N_SHORT, solver=SolverOptions(max_iter=1)), F.stabilizing(0.5))
    plant = CollocationPlant(cstr.definition(), C.H)
    u0, d0 = ctrl.control(0, 0.0, plant.get_state())
    ctrl.ocp.solver = failing.solver  # the same NLP, stopped after one iteration
    u = u0
    for k in (1, 2):
        plant.set_inputs({"q": u[0]})
        plant.advance(k * C.H)
        u, d = ctrl.control(k, k * C.H, plant.get_state())
        assert d["fallback"] and d["status"] == "Maximum_Iterations_Exceeded"
        np.testing.assert_allclose(u, d0["pred_u"][k])  # v_1, then v_2 of the last successful solve
        np.testing.assert_allclose(d["pred_u"][0], d0["pred_u"][k])
        assert np.isnan(d["lambda_sc"]) and d["descent_ok"]


def test_quadratic_endpoint_is_the_penalty_rho_times_the_squared_deviation():
    """endpoint="quadratic": no endpoint slacks; the objective carries rho ||z_N - x_ss||^2, reported as slack_end_max.

    On a horizon too short to reach x_ss the deviation stays, so the term is checked where it is not zero.
    """
    l1, quad = (CollocationOCP(C.problem(N=3, endpoint=e), F.economic()) for e in ("l1", "quadratic"))
    assert l1.n_w - quad.n_w == 2 and l1.n_g - quad.n_g == 4  # s_end (nx) and its two rows per state
    outcome, plan = quad.solve(C.X0, quad.cold_guess(C.X0), None, cold=True)
    assert outcome.success
    dev2 = float(np.sum((plan.x[-1] - C.X_SS) ** 2))
    assert plan.slack_end_max == pytest.approx(dev2, rel=1e-12) and dev2 > 1e-8
    lec = float(sum(C.Lec(x, u) for x, u in zip(plan.x[:-1], plan.u)))
    assert plan.objective == pytest.approx(lec + quad.problem.rho * dev2, rel=1e-10)


def test_interpolated_cold_start_is_the_line_from_x_to_x_ss():
    ocp = CollocationOCP(C.problem(N=4, cold_start="interpolation"), F.tracking())
    plan = ocp.decode(ocp.cold_guess(C.X0), C.X0)
    expected = C.X0 + np.outer(np.arange(5) / 4, C.X_SS - C.X0)
    np.testing.assert_allclose(plan.x, expected, atol=1e-14)
    np.testing.assert_array_equal(plan.u, np.tile(C.U_SS, (4, 1)))
    assert ocp.solve(C.X0, ocp.cold_guess(C.X0), None, cold=True)[0].success


def test_continuation_reaches_the_direct_solution_and_seeds_the_mpc():
    """eMPC-reg 50% -> eMPC-sc: the target's first solve from the path equals the direct cold solve."""
    pb, target = C.problem(N=N_SHORT), F.stabilizing(0.5)
    seen: list = []
    start, steps = continuation(pb, [F.regularized(0.5)], target, C.X0, on_step=seen.append)
    assert [s.name for s in steps] == ["eMPC-reg 50%", "eMPC-sc 0.5"] and all(s.outcome.success for s in steps)
    assert seen == steps  # each step reported as it finished
    direct = CollocationOCP(pb, target)
    outcome, plan = direct.solve(C.X0, direct.cold_guess(C.X0), None, cold=True)
    np.testing.assert_allclose(direct.decode(start, C.X0).u, plan.u, atol=1e-6)
    assert steps[-1].outcome.iterations < outcome.iterations
    ctrl = MPC(pb, target, start=start)
    (_, u0, d0), (_, _, d1) = closed_loop(ctrl, 2)
    assert not d0["cold"] and d0["success"] and d0["iterations"] <= steps[-1].outcome.iterations
    np.testing.assert_allclose(u0, plan.u[0], atol=1e-6)
    assert d1["success"] and d1["descent_ok"]
    tracking = MPC(pb, F.tracking(), start=start)  # eMPC-sc's S and (11g) are dropped
    assert tracking.ocp.n_w == direct.n_w - 1 and tracking.control(0, 0.0, C.X0)[1]["success"]
    adopted = tracking.ocp.adopt(start)  # the elements' values and multipliers carry over unchanged
    n_w, n_g = tracking.ocp.n_w, tracking.ocp.n_g
    np.testing.assert_array_equal(adopted.w, start.w[:n_w])
    np.testing.assert_array_equal(adopted.lam_x, start.lam_x[:n_w])
    np.testing.assert_array_equal(adopted.lam_g, start.lam_g[:n_g])
    again = tracking.ocp.adopt(adopted)  # same layout: nothing to add
    np.testing.assert_array_equal(again.lam_x, adopted.lam_x)
    back = direct.adopt(adopted)  # into eMPC-sc: S = 0 at its bound with the multiplier -rho
    assert back.w[-1] == 0.0 and back.lam_x[-1] == -pb.rho
    np.testing.assert_array_equal(back.lam_x[:-1], adopted.lam_x)
    with pytest.raises(OptionError, match="not of this problem"):
        CollocationOCP(C.problem(N=5), target).adopt(start)


def test_sampling_must_match_the_element_length():
    ctrl = MPC(C.problem(N=N_SHORT), F.tracking())
    ctrl.control(0, 0.0, C.X0)
    with pytest.raises(OptionError, match="sampling interval"):
        ctrl.control(1, 2.0, C.X0)
    with pytest.raises(ControllerError, match="finite"):
        ctrl.control(1, 1.0, np.array([np.nan, 1.0]))


def test_invalid_definitions_are_refused():
    with pytest.raises(OptionError, match="delta"):
        F.stabilizing(1.5)
    with pytest.raises(OptionError, match="delta"):
        F.stabilizing(0.0)
    assert F.stabilizing(1.0).delta == 1.0  # (0, 1]: the upper end is valid
    with pytest.raises(OptionError, match="omega=0"):
        F.regularized(0.0)
    for weights in ((-1.0, 2.0), (2.0, -1.0), (0.0, 0.0)):  # one negative weight, though the sum is > 0
        with pytest.raises(OptionError, match="must be >= 0 and not both 0"):
            F.Formulation("bad", *weights)
    assert C.problem(N=3, rho=0.0).rho == 0.0  # rho >= 0: no penalty is a valid (if unwise) choice
    with pytest.raises(OptionError, match="rho >= 0"):
        C.problem(N=3, rho=-1.0)
    with pytest.raises(OptionError, match="x_lb"):
        C.problem(x_lb=np.array([0.45]))
    with pytest.raises(OptionError, match="soft_bounds_at"):
        C.problem(soft_bounds_at="midpoints")
    with pytest.raises(OptionError, match="endpoint"):
        C.problem(endpoint="l2")
    with pytest.raises(OptionError, match="cold_start"):
        C.problem(cold_start="zeros")
    with pytest.raises(OptionError, match="safe_input"):
        MPC(C.problem(N=N_SHORT), F.tracking(), safe_input=np.array([25.0]))
    for bad in ([5.0], [12.0, 12.0]):  # below u_lb; two values for one input
        with pytest.raises(OptionError, match="safe_input"):
            MPC(C.problem(N=3), F.tracking(), safe_input=np.array(bad))
    assert MPC(C.problem(N=3), F.tracking(), safe_input=np.array([10.0])).safe_input.tolist() == [10.0]  # on u_lb


def test_descent_on_the_fmu_plant_through_the_master(cstr_fmu, fmu_plant, closed_loop):
    """On the FMU plant the prediction is not exact, yet (11g) still holds with S = 0 for k >= 1."""
    from scenarios.cstr_common import START
    ctrl = MPC(C.problem(N=N_SHORT), F.stabilizing(0.5))
    res = closed_loop(fmu_plant(cstr_fmu), ctrl, sample_time=C.H, n_steps=6, start_values=START)
    assert res.diagnostics["success"].all()
    assert_descent(res, tol=DESCENT_TOL, controller=ctrl)
    assert np.all(res.diagnostics["S"][1:] <= DESCENT_TOL)


def assert_nominal_descent(tables: dict) -> None:
    """Every nominal eMPC-sc loop of Table 2 converged and certifies descent with S_k = 0 for k >= 1."""
    for delta in C.DELTAS:
        res = tables["results"]["nominal"][F.stabilizing(delta).name]
        assert res.diagnostics["success"].all(), delta
        assert_descent(res, tol=DESCENT_TOL, Ltr=C.Ltr, delta=delta)
        assert np.all(res.diagnostics["S"][1:] <= DESCENT_TOL), delta


def test_table2_with_the_collocation_plant():
    """Table 2 (nominal) within 0.04 of the paper, except the pure-economic row (docs/results/cstr.md)."""
    from scenarios.cstr_common import make_plant
    from scenarios.cstr_tables import run_tables
    tables = run_tables(make_plant("collocation"), seed=0)
    for case, ours in tables["table2"]["nominal"].items():
        paper = study.CSTR_TABLE2[case][0]
        if case == "Economic":
            assert ours == pytest.approx(-20.9183, abs=1e-3)  # every faithful formulation gives this
        else:
            assert ours == pytest.approx(paper, abs=0.04), case
    assert_nominal_descent(tables)


def test_tables_with_the_fmu_plant(cstr_fmu, fmu_plant):
    """The true ODE moves Table 2 by +0.025..+0.1 (docs/models.md): rows within 0.12, Table 1 within 0.5.

    Accumulated cost ordered Tracking > every eMPC-reg > every eMPC-sc, nominal and noisy (seed 0).
    """
    from scenarios.cstr_tables import run_tables
    tables = run_tables(fmu_plant(cstr_fmu), seed=0)
    for case, ours in tables["table2"]["nominal"].items():
        if case != "Economic":
            assert ours == pytest.approx(study.CSTR_TABLE2[case][0], abs=0.12), case
    for delta, ours in tables["table1"].items():
        assert ours == pytest.approx(study.CSTR_TABLE1[float(delta)], abs=0.5), delta
    for column in ("nominal", "uncertain"):
        t2 = tables["table2"][column]
        reg = [t2[F.regularized(w).name] for w in C.OMEGAS]
        sc = [t2[F.stabilizing(d).name] for d in C.DELTAS]
        assert t2["Tracking"] > max(reg) and min(reg) > max(sc), column
    assert_nominal_descent(tables)

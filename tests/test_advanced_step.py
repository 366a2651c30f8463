"""The advanced-step controller: its KKT sensitivity against re-solves, and its loop against the ideal one."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from controllers import cstr as C
from controllers import distillation as D
from controllers import formulations as F
from controllers.advanced_step import AdvancedStepMPC
from controllers.mpc import MPC
from controllers.ocp import ACCEPTABLE, CollocationOCP, EarlyStop
from controllers.sensitivity import BarrierKKT
from cosim.master import run_closed_loop
from cosim.timing import Timing
from fmus import distillation as dist
from scenarios import cstr_common as CC


def closed_loop_point(ocp: CollocationOCP, x0: np.ndarray, steps: int):
    """Solve `steps` + 1 times along the model's own prediction, as the loop would: the last (x, plan, sc)."""
    outcome, plan = ocp.solve(x0, ocp.cold_guess(x0), None, cold=True)
    x, sc = x0, None
    for _ in range(steps):
        assert outcome.success
        Ltr = float(ocp.Ltr(x, plan.u[0])) if ocp.formulation.stabilizing else 0.0
        x, sc = ocp.predict(x, plan.u[0]), ((plan.V, Ltr) if ocp.formulation.stabilizing else None)
        outcome, plan = ocp.solve(x, ocp.shift(plan.iterate), sc, cold=False)
    assert outcome.success
    return x, plan, sc


def first_order_errors(ocp: CollocationOCP, x: np.ndarray, plan, sc, directions, steps=(1e-3, 1e-4)):
    """|u_0(x + e d) - u_0(x) - K e d| / e per step e and direction d, u_0(x + e d) re-solved warm."""
    fac = BarrierKKT(ocp).factorize(plan.iterate, ocp.params(x, sc), ocp.upper_g(sc))
    K = fac.gain(ocp.input_indices()[0])
    errors = np.zeros((len(steps), len(directions)))
    for i, e in enumerate(steps):
        for j, d in enumerate(directions):
            outcome, moved = ocp.solve(x + e * d, plan.iterate, sc, cold=False)
            assert outcome.success
            errors[i, j] = np.max(np.abs(moved.u[0] - plan.u[0] - K @ (e * d))) / e
    return K, errors


@pytest.mark.parametrize("formulation", [F.stabilizing(0.5), F.economic(), F.regularized(0.5)],
                         ids=lambda f: f.name)
def test_cstr_gain_agrees_with_re_solves_to_first_order(formulation):
    ocp = CollocationOCP(C.problem(N=100), formulation)
    x, plan, sc = closed_loop_point(ocp, C.X0, steps=2)
    assert C.problem().u_lb[0] + 0.1 < plan.u[0, 0] < C.problem().u_ub[0] - 0.1  # an interior u_0: a smooth point
    directions = [np.array([1.0, 0.0]), np.array([0.0, 1.0]), np.array([0.6, -0.8])]
    K, errors = first_order_errors(ocp, x, plan, sc, directions)
    assert np.all(np.abs(K) > 1e-3)  # u_0 does move with the state here
    # the first-order error divided by the step falls with the step (error ~ |dx|^2): 10x less for 10x smaller,
    # down to the re-solves' own accuracy (IPOPT tol 1e-8: about 1e-8 in u_0, i.e. 1e-4 at e = 1e-4)
    assert np.all(errors[1] <= 0.2 * errors[0] + 1e-4), errors
    assert np.all(errors[1] <= 2e-3 * np.max(np.abs(K))), (errors, K)


def test_train_gain_agrees_with_re_solves_to_first_order():
    """eMPC-sc on the 246-state train at N = 3, from the steady state with the paper's x0 blended in."""
    ocp = CollocationOCP(D.problem(N=3, solver=D.solver_options(F.stabilizing(0.9), 300.0)),
                         F.stabilizing(0.9, D.descent_cost))
    x0 = D.X_SS + 0.3 * (dist.initial_state() - D.X_SS)
    x, plan, sc = closed_loop_point(ocp, x0, steps=1)
    rng = np.random.default_rng(3)
    directions = [np.maximum(np.abs(x), 1e-2) * rng.standard_normal(x.size) for _ in range(2)]
    directions = [d / np.linalg.norm(d) for d in directions]
    # 749 bounds are active at this flat economic optimum: beyond |dx| ~ 1e-3 the active set moves (measured
    # errors 0.08-0.17 at 1e-3 against 2e-3-5e-3 at 1e-4), so the steps are 1e-3 and 1e-4
    K, errors = first_order_errors(ocp, x, plan, sc, directions, steps=(1e-3, 1e-4))
    assert np.all(errors[1] <= 0.3 * errors[0] + 1e-5), errors
    moved = [np.max(np.abs(K @ d)) for d in directions]  # |du_0/de| along each direction: 2.9 and 5.5 measured
    assert np.all(errors[1] <= 5e-3 * np.array(moved)), (errors, moved)


def test_both_linear_solvers_give_the_same_gain(monkeypatch):
    """PARDISO (the [pardiso] extra) and scipy's SuperLU (the fallback) on the same KKT system."""
    from controllers import sensitivity
    if sensitivity.pypardiso is None:
        pytest.skip("pypardiso is not installed (the optional extra [pardiso]); SuperLU is tested everywhere else")
    ocp = CollocationOCP(C.problem(N=40), F.stabilizing(0.5))
    x, plan, sc = closed_loop_point(ocp, C.X0, steps=2)
    kkt, rows = BarrierKKT(ocp), ocp.input_indices()[0]
    gains = []
    for backend in (sensitivity.pypardiso, None):
        monkeypatch.setattr(sensitivity, "pypardiso", backend)
        gains.append(kkt.factorize(plan.iterate, ocp.params(x, sc), ocp.upper_g(sc)).gain(rows))
    np.testing.assert_allclose(gains[0], gains[1], rtol=1e-8)


def test_the_update_is_clipped_into_the_input_bounds():
    ctrl = AdvancedStepMPC(C.problem(N=40), F.stabilizing(0.5))
    ctrl.prepare(0.0, C.X0)
    K, u0 = ctrl.prepared.K, ctrl.prepared.plan.u[0]
    dx = 50.0 * np.sign(K[0])            # far enough that the linear update leaves [10, 20]
    u, diag = ctrl.control(0, 0.0, C.X0 + dx)
    assert u0[0] + K[0] @ dx > 20.0 and u[0] == 20.0 and diag["clipped"]


@pytest.mark.parametrize("safeguard", [1e-6, None])
def test_the_safeguard_cuts_a_correction_that_would_break_the_soft_bounds(safeguard):
    """CSTR, 0.45 <= cB soft: a measured state whose first-order correction raises q towards 20, which the model
    predicts to take cB below 0.45 within the sample, where the uncorrected input keeps it inside."""
    ctrl = AdvancedStepMPC(C.problem(N=40), F.stabilizing(0.5), safeguard=safeguard)
    ocp = ctrl.ocp
    ctrl.prepare(0.0, C.X0)
    K, u0 = ctrl.prepared.K[0], ctrl.prepared.plan.u[0]
    dx = (20.0 - u0[0]) * K / (K @ K)    # K dx takes q to its upper bound 20
    x = C.X0 + dx
    violation = lambda u: ocp.soft_violation(ocp.trajectory(x, u, "integrator"))
    assert violation(np.array([20.0])) > violation(u0) + 1e-3  # the full correction breaks cB >= 0.45 more
    u, diag = ctrl.control(0, 0.0, x)
    if safeguard is None:
        assert u[0] == pytest.approx(20.0) and diag["step_fraction"] == 1.0
        return
    tau = diag["step_fraction"]
    assert tau < 1.0 and u[0] == pytest.approx(u0[0] + tau * (20.0 - u0[0]))
    assert violation(u) <= violation(u0) + 1e-6
    larger = [f for f in (1.0, 0.5, 0.25, 0.125) if f > tau]  # each larger fraction breaks the bounds further
    assert all(violation(u0 + f * (20.0 - u0)) > violation(u0) + 1e-6 for f in larger)


def test_when_every_prediction_fails_the_safeguard_applies_no_correction(monkeypatch):
    """The model cannot be integrated from the measured state under any fraction, the uncorrected input
    included: the safeguard cannot judge a correction, so it applies none (a failed prediction is never within
    the tolerance of another failed one)."""
    ctrl = AdvancedStepMPC(C.problem(N=40), F.stabilizing(0.5))
    ctrl.prepare(0.0, C.X0)
    u0 = ctrl.prepared.plan.u[0]

    def fails(x, u, method="element"):
        raise RuntimeError("CVODES: the integration failed")

    monkeypatch.setattr(ctrl.ocp, "trajectory", fails)
    u, diag = ctrl.control(0, 0.0, C.X0 + np.array([0.05, -0.02]))
    assert diag["step_fraction"] == 0.0
    np.testing.assert_allclose(u, np.clip(u0, 10.0, 20.0), atol=0)


@pytest.fixture(scope="module")
def cstr_loops(cstr_fmu_file):
    """The CSTR eMPC-sc 0.99 loop with the Table 2 noise (seed 0) as ideal MPC and as advanced-step, 1 s ticks."""
    from cosim.plants.fmu import FMUPlant
    plant = FMUPlant(cstr_fmu_file)
    options = dict(sample_time=C.H, n_steps=10, disturbances=CC.noise(0), substeps=60, start_values=CC.START)
    ideal = run_closed_loop(plant, MPC(C.problem(), F.stabilizing(0.99)), **options)
    ctrl = AdvancedStepMPC(C.problem(), F.stabilizing(0.99))
    advanced = run_closed_loop(plant, ctrl, timing=Timing("advanced-step", time_unit=60.0), **options)
    plant.close()
    return ideal, advanced, ctrl


def test_advanced_step_loop_costs_within_half_a_percent_of_the_ideal_one(cstr_loops):
    ideal, advanced, _ = cstr_loops
    d = advanced.diagnostics
    assert not np.any(d["fallback"]) and np.all(d["deadline_met"])
    # k = 0 is the same NLP at the same state; later inputs are corrected predictions
    assert advanced.input("q")[0] == pytest.approx(ideal.input("q")[0], abs=1e-8)
    q = advanced.input("q")
    assert np.all((q >= 10.0) & (q <= 20.0))
    cost_ideal, cost_advanced = CC.accumulated_cost(ideal), CC.accumulated_cost(advanced)
    assert cost_advanced == pytest.approx(cost_ideal, rel=5e-3)
    assert cost_advanced != cost_ideal  # the noise makes the correction matter
    np.testing.assert_allclose(d["applied_delay"], [0.0] + [1 / 60] * 9)  # a sub-millisecond update: one tick


@pytest.mark.parametrize("prediction", ["integrator", "element"])
def test_without_noise_the_integrated_prediction_makes_the_inputs_the_ideal_ones(cstr_fmu_file, prediction):
    """On the (continuous) FMU plant, nominal, inputs applied at t_k: with the CVODES prediction each background
    NLP is solved at the state the plant reaches, so every advanced-step input is the ideal controller's (to IPOPT's
    bound relaxation, 2e-7 at q = 20); one Radau element is a discretization off, corrected to first order only:
    its inputs are 1.2e-4 away (measured)."""
    from cosim.plants.fmu import FMUPlant
    plant = FMUPlant(cstr_fmu_file)
    options = dict(sample_time=C.H, n_steps=5, start_values=CC.START)
    ideal = run_closed_loop(plant, MPC(C.problem(), F.stabilizing(0.99)), **options)
    ctrl = AdvancedStepMPC(C.problem(), F.stabilizing(0.99), prediction=prediction)
    advanced = run_closed_loop(plant, ctrl, timing=Timing("advanced-step", latency=0.0, time_unit=60.0), **options)
    plant.close()
    assert ctrl.manifest["prediction"] == prediction
    gap = np.max(np.abs(advanced.input("q") - ideal.input("q")))
    if prediction == "integrator":
        assert gap < 1e-6 and np.max(advanced.diagnostics["du_sensitivity"]) < 1e-5
    else:
        assert gap > 1e-5


@pytest.mark.parametrize("bad", [-1.0, True, "yes", float("nan")])
def test_a_bad_safeguard_is_named(bad):
    with pytest.raises(Exception, match="safeguard="):
        AdvancedStepMPC(C.problem(N=10), F.regularized(0.5), safeguard=bad)


def test_an_unknown_prediction_is_named():
    with pytest.raises(Exception, match="prediction='exact'.*element, integrator"):
        AdvancedStepMPC(C.problem(N=10), F.regularized(0.5), prediction="exact")


def test_advanced_step_V_is_the_applied_plans_own(cstr_loops):
    """V_k (10) recomputed outside the OCP from the recorded prediction and the applied input."""
    _, advanced, ctrl = cstr_loops
    X, U = advanced.predictions["pred_x"], advanced.predictions["pred_u"]
    np.testing.assert_allclose(U[:, 0, 0], advanced.input("q"), rtol=0, atol=1e-12)
    np.testing.assert_allclose(X[:, 0, :], np.column_stack([advanced.output(n)[:-1] for n in CC.START]), atol=1e-12)
    V = [sum(ctrl.Ltr(X[k, i], U[k, i]) for i in range(U.shape[1])) for k in range(advanced.n_steps)]
    np.testing.assert_allclose(advanced.diagnostics["V"], V, rtol=1e-10)


def test_a_dropped_background_applies_the_shifted_plan_with_its_own_gain():
    ctrl = AdvancedStepMPC(C.problem(N=40), F.stabilizing(0.5))
    ctrl.prepare(0.0, C.X0)
    K = ctrl.prepared.K                  # the gain of the plan behind u_0
    ctrl.control(0, 0.0, C.X0)
    applied = ctrl.background(0, 0.0, final=False)  # the applied plan's predictions
    ctrl.drop_background()
    x1 = applied["pred_x"][1] + np.array([0.002, -0.001])
    u1, diag = ctrl.control(1, 1.0, x1)
    assert diag["fallback"] and diag["status"] == "deadline_missed"
    expected = np.clip(applied["pred_u"][1] + K @ (x1 - applied["pred_x"][1]), 10.0, 20.0)
    np.testing.assert_allclose(u1, expected, rtol=0, atol=1e-12)


def test_a_prediction_that_cannot_be_integrated_makes_the_next_input_a_fallback(monkeypatch):
    ctrl = AdvancedStepMPC(C.problem(N=40), F.stabilizing(0.5))
    ctrl.prepare(0.0, C.X0)
    ctrl.control(0, 0.0, C.X0)

    def dry(*args, **kwargs):
        raise RuntimeError('CVode returned "CV_TOO_MUCH_WORK"')
    monkeypatch.setattr(ctrl.ocp, "trajectory", dry)
    applied = ctrl.background(0, 0.0, final=False)  # no exception: the loop goes on
    monkeypatch.undo()
    u1, diag = ctrl.control(1, 1.0, applied["pred_x"][1])
    assert diag["fallback"] and diag["status"].startswith("prediction_failed: CVode returned")
    np.testing.assert_allclose(u1, applied["pred_u"][1], atol=1e-9)  # the shifted plan at its own state


def test_a_late_background_result_warm_starts_the_next_background_solve(monkeypatch):
    """Dropped at its deadline, the NLP solution at x_hat_1 is not applied but, shifted, is the guess at x_hat_2."""
    ctrl = AdvancedStepMPC(C.problem(N=40), F.stabilizing(0.5))
    ctrl.prepare(0.0, C.X0)
    ctrl.control(0, 0.0, C.X0)
    applied = ctrl.background(0, 0.0, final=False)
    late = ctrl.prepared
    ctrl.drop_background()
    assert ctrl.prepared is None
    ctrl.control(1, 1.0, applied["pred_x"][1])
    guesses, solve = [], ctrl.ocp.solve
    monkeypatch.setattr(ctrl.ocp, "solve", lambda x, guess, *a, **k: guesses.append(guess.w) or solve(x, guess, *a, **k))
    ctrl.background(1, 1.0, final=False)
    np.testing.assert_array_equal(guesses[0], ctrl.ocp.shift(late.plan.iterate).w)
    ctrl.control(2, 2.0, applied["pred_x"][2])
    ctrl.background(2, 2.0, final=False)   # met its deadline: the guess is the applied plan's again
    assert not np.array_equal(guesses[1], ctrl.ocp.shift(late.plan.iterate).w)


def test_with_a_lookahead_of_two_each_solve_is_at_the_state_two_samples_ahead():
    """Exact model, no noise: the prediction through u_k and the plan's next input is the state measured two
    samples later, so each input from k = 2 on is the NLP re-solved at the measured state (eMPC-reg has no (11g)
    data that could differ), and k = 1, before the first solve is due, is the shifted plan."""
    from cosim.plants.collocation import CollocationPlant
    from fmus import cstr
    problem, formulation = C.problem(N=40), F.regularized(0.5)
    ctrl = AdvancedStepMPC(problem, formulation, lookahead=2, prediction="element")  # the plant's own model
    assert ctrl.manifest["lookahead"] == 2
    # the collocation plant steps whole elements: the online update is taken to apply at t_k (latency 0)
    res = run_closed_loop(CollocationPlant(cstr.definition(), C.H), ctrl, sample_time=C.H, n_steps=6,
                          start_values=CC.START, timing=Timing("advanced-step", latency=0.0, time_unit=60.0))
    d = res.diagnostics
    np.testing.assert_array_equal(d["fallback"], [False, True, False, False, False, False])
    assert d["status"][1] == "none_due_yet" and np.all(d["deadline_met"])
    ocp = MPC(problem, formulation).ocp
    for k in range(2, res.n_steps):
        x = np.array([res.output(n)[k] for n in CC.START])
        outcome, plan = ocp.solve(x, ocp.cold_guess(x), None, cold=True)
        assert outcome.success
        assert res.input("q")[k] == pytest.approx(plan.u[0][0], abs=2e-4), k  # IPOPT's tolerance, not the model's
        assert abs(d["du_sensitivity"][k]) < 1e-3  # the predicted state was (nearly) the measured one


def test_lookahead_must_be_a_positive_integer():
    with pytest.raises(Exception, match="lookahead=0"):
        AdvancedStepMPC(C.problem(N=10), F.regularized(0.5), lookahead=0)


def test_a_background_solve_without_budget_left_stops_at_its_first_iterate_and_the_input_falls_back():
    ctrl = AdvancedStepMPC(C.problem(N=40), F.stabilizing(0.5))
    ctrl.prepare(0.0, C.X0)
    ctrl.control(0, 0.0, C.X0)
    applied = ctrl.background(0, 0.0, final=False, budget=0.0)
    outcome = ctrl.prepared.outcome
    # the shifted plan, not moved to x_hat_1: its first element's collocation is off by about 1e-2
    assert outcome.status == "User_Requested_Stop" and outcome.iterations == 0 and not outcome.success
    assert outcome.primal_infeasibility > 1e-3
    u1, diag = ctrl.control(1, 1.0, applied["pred_x"][1])
    assert diag["fallback"]
    np.testing.assert_allclose(u1, applied["pred_u"][1], atol=1e-9)


def test_a_solve_stopped_at_a_feasible_iterate_gives_the_input_with_that_iterates_gain():
    """A callback that stops IPOPT at the first feasible iterate after the start (as a deadline may): the plan is
    used, with the gain of the KKT system there, and its input differs from the converged solve's."""
    pb = C.problem(N=40)
    full = AdvancedStepMPC(pb, F.stabilizing(0.5))
    lbw, ubw, lbg, ubg = full.ocp.bounds()
    seen = []

    def feasible(w, f, g):
        seen.append(max(np.max(np.maximum(lbg - g, g - ubg)), np.max(np.maximum(lbw - w, w - ubw))))
        return armed[0] and len(seen) > 1 and seen[-1] <= 1e-6

    stopped, armed = AdvancedStepMPC(pb, F.stabilizing(0.5), iteration_callback=feasible), [False]
    results = []
    for ctrl in (full, stopped):
        ctrl.prepare(0.0, C.X0)
        ctrl.control(0, 0.0, C.X0)
        armed[0], seen[:] = True, []
        applied = ctrl.background(0, 0.0, final=False)
        armed[0] = False
        x1 = applied["pred_x"][1] + [0.002, -0.001]
        results.append((ctrl.prepared, ctrl.control(1, 1.0, x1)))
    (done, (u_full, _)), (early, (u_early, diag)) = results
    assert done.outcome.status == "Solve_Succeeded"
    assert early.outcome.status == "stopped_feasible" and early.outcome.success and not diag["fallback"]
    assert 0 < early.outcome.iterations < done.outcome.iterations and early.outcome.primal_infeasibility <= 1e-6
    du = diag["step_fraction"] * early.K @ (x1 - early.x_hat)
    np.testing.assert_allclose(u_early, np.clip(early.plan.u[0] + du, 10.0, 20.0), atol=1e-12)
    assert np.max(np.abs(u_early - u_full)) > 1e-6  # not the optimum: a different input


def test_an_early_stopped_background_solve_is_a_finished_input_with_its_gain():
    """With SolverOptions.early_stop the background solve ends at IPOPT's acceptable level (fewer iterations than
    the converged one); that is a success, not a fallback: its KKT factorization and gain give the input."""
    pb = C.problem(N=40)
    loose = replace(pb, solver=replace(pb.solver, early_stop=EarlyStop(rtol=1e-2, constr_viol=1e-2, iterations=1)))
    results = []
    for problem in (pb, loose):
        ctrl = AdvancedStepMPC(problem, F.stabilizing(0.5))
        ctrl.prepare(0.0, C.X0)
        ctrl.control(0, 0.0, C.X0)
        applied = ctrl.background(0, 0.0, final=False)
        x1 = applied["pred_x"][1] + [0.002, -0.001]
        results.append((ctrl.prepared, ctrl.control(1, 1.0, x1)))
    (done, _), (early, (u_early, diag)) = results
    assert done.outcome.status == "Solve_Succeeded"
    assert early.outcome.status == ACCEPTABLE and early.outcome.success and not diag["fallback"]
    assert early.outcome.iterations < done.outcome.iterations and early.factorization is not None
    assert abs(early.plan.objective - done.plan.objective) <= 1e-2 * abs(done.plan.objective)
    assert 10.0 <= u_early[0] <= 20.0


def test_the_factorization_an_online_call_replaces_is_freed_in_the_next_background_call():
    """Freeing a PARDISO factorization takes ~27 ms on the train: not in the online call, but after it."""
    import gc
    import weakref
    ctrl = AdvancedStepMPC(C.problem(N=40), F.stabilizing(0.5))
    ctrl.prepare(0.0, C.X0)
    first = weakref.ref(ctrl.prepared.factorization)  # the first solve's, behind u_0
    ctrl.control(0, 0.0, C.X0)
    applied = ctrl.background(0, 0.0, final=False)
    ctrl.control(1, 1.0, applied["pred_x"][1])  # u_1 from the background result: the first one is replaced
    gc.collect()
    assert first() is not None  # still held: the online call freed nothing
    ctrl.background(1, 1.0, final=False)
    gc.collect()
    assert first() is None


def test_a_prediction_that_needs_more_steps_than_allowed_fails_as_a_failed_integration(monkeypatch):
    """The CVODES step cap (PREDICTION_MAX_STEPS) turns a crawl into the RuntimeError of a failed prediction."""
    import controllers.ocp as O
    ocp = CollocationOCP(C.problem(N=10), F.stabilizing(0.5))
    assert ocp.trajectory(C.X0, C.U_SS, "integrator").shape == (2, O.PREDICTION_POINTS)
    monkeypatch.setattr(O, "PREDICTION_MAX_STEPS", 2)
    capped = CollocationOCP(C.problem(N=10), F.stabilizing(0.5))
    with pytest.raises(RuntimeError):
        capped.trajectory(C.X0, C.U_SS, "integrator")

"""The distillation OCP data (controllers.distillation): held inputs, purities, the three Ltr, the 979 weights.

Weight references: docs/models.md (mapping (a) as the run file executes it, (b) in the read
order of column2_dynamic.dat). Soft constraints on functions of the state are checked on the CSTR, where
c(x) = cB must reproduce the state-bound solution exactly. The train's eMPC-sc steps run on N = 3 (N = 25 slow).
"""
from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from controllers import cstr as C
from controllers import distillation as D
from controllers import formulations as F
from controllers.mpc import DESCENT_TOL, MPC
from controllers.ocp import CollocationOCP, SolverOptions
from cosim.errors import VariableError
from cosim.plants.collocation import CollocationPlant
from fmus import distillation as dist
from scenarios import study

# the real N = 25 NLP needs > 160 IPOPT iterations (~4 min) even from x_ss, so the default suite solves the
# same transcription, costs and constraints on a 3-element horizon; N = 25 is the slow variant
N_FAST = 3


def test_held_inputs_become_parameters():
    full, held = dist.definition(), D.controller_model()
    assert held.input_names == list(dist.MANIPULATED) and held.parameter_names == ["F", "zA", "zB", "qF"]
    np.testing.assert_array_equal(held.p0, [1.41, 0.4, 0.2, 1.0])
    x0, u = dist.initial_state(), D.U_SS + 0.1
    np.testing.assert_array_equal(np.asarray(held.ode_function()(x0, u, held.p0)),
                                  np.asarray(full.ode_function()(x0, np.r_[u, 1.41, 0.4, 0.2], [1.0])))
    np.testing.assert_allclose(np.asarray(D.purities(ca.DM(x0))).ravel(),
                               np.asarray(held.output_function()(x0, u, held.p0)).ravel()[:3])
    with pytest.raises(VariableError, match="cannot hold"):
        full.with_parameters({"qF": 1.0})


def test_stage_costs_vanish_at_the_steady_state():
    x, u = ca.DM(D.X_SS), ca.DM(D.U_SS)
    assert float(D.Lec(x, u)) == pytest.approx(D.LSS, abs=1e-7)
    assert float(D.tracking_cost(x, u)) == 0.0
    assert float(D.descent_cost(x, u)) == 0.0  # B2 - B2ref; the code's B2 - B1ref would give 0.2741
    b2 = D.U_SS.copy()
    b2[7] += 1.0
    assert float(D.descent_cost(x, ca.DM(b2))) == pytest.approx(np.sqrt(1 + D.SMT ** 2) - D.SMT)
    for mapping in ("literal", "semantic"):
        R = D.regularization(mapping)
        assert abs(float(R(x, u))) < 1e-12 and float(R(x, ca.DM(D.U_SS + 0.01))) > 0


def test_regularization_weights_literal_mapping():
    w = D.regularization_weights("literal")
    assert (w["D1"][0], w["B1"][0], w["D2"][0], w["B2"][0]) == (0.008425339, 0.00441807, 0.009008992, 0.003817425)
    assert w["M2"].max() == pytest.approx(1289.18, abs=0.01) and w["M1"].max() == pytest.approx(86.53, abs=0.01)
    assert w["V1"].max() == pytest.approx(12547.1, abs=0.1)
    assert w["D1"][0] == w["L2"][-1]  # index 567 serves L2_w[41] and D1_w
    assert all(w[n][0] == 0 for n in ("VB1", "VB2", "LT1", "LT2"))


def test_regularization_weights_semantic_mapping():
    w = D.regularization_weights("semantic")
    DB = [w[n][0] for n in ("D1", "B1", "D2", "B2")]
    assert DB == pytest.approx([0.55429748, 0.39035604, 1.6958581, 1.0847023])
    assert w["VB1"][0] == w["VB2"][0] == 1.0 and w["LT1"][0] == w["LT2"][0] == 0.0
    assert w["M1"][1:40].max() < 1e-10 and w["M1"][0] == w["M1"][40] == 0.0
    for c in (1, 2):  # the fingerprints of the read order (docs/models.md)
        np.testing.assert_array_equal(w[f"V{c}"], w[f"L{c}"])
        for j in "AB":  # x_w[i+1, j] = y_w[i, j], i = 1..39
            np.testing.assert_array_equal(w[f"x{c}{j}"][1:40], w[f"y{c}{j}"][:39])


@pytest.mark.parametrize("mapping", ["literal", "semantic"])
def test_gershgorin_ltr_puts_the_state_and_input_weights_on_diag_q_r(mapping):
    w, Ltr = D.regularization_weights(mapping), D.gershgorin_cost(mapping)
    x, u = D.X_SS.copy(), D.U_SS.copy()
    assert float(Ltr(x, u)) == 0.0
    names = dist.definition().state_names
    for state, weight in (("col2.M[41]", w["M2"][40]), ("col1.xB[3]", w["x1B"][2]), ("col2.xA[1]", w["x2A"][0])):
        dx = np.zeros_like(x)
        dx[names.index(state)] = 0.1
        assert float(Ltr(x + dx, u)) == pytest.approx(0.01 * weight, rel=1e-12)
    du = np.zeros_like(u)
    du[dist.MANIPULATED.index("D2")] = 2.0
    assert float(Ltr(x, u + du)) == pytest.approx(4 * w["D2"][0], rel=1e-12)


def test_table4_rows_take_the_chosen_ltr_weights():
    unit, gershgorin = ({f.name: f for f in D.table4_formulations(ltr=ltr)} for ltr in ("unit", "gershgorin"))
    assert unit["Tracking"].Ltr is D.tracking_cost and unit["eMPC-sc 0.9"].Ltr is D.descent_cost
    x, u = ca.DM(D.X_SS * 1.01), ca.DM(D.U_SS)
    expected = float(D.gershgorin_cost()(x, u))
    assert float(gershgorin["Tracking"].Ltr(x, u)) == float(gershgorin["eMPC-sc 0.01"].Ltr(x, u)) == expected
    assert float(gershgorin["eMPC-reg 50%"].Ltr(x, u)) == float(unit["eMPC-reg 50%"].Ltr(x, u))  # (8): the 979
    assert gershgorin["Economic"].Ltr is None
    with pytest.raises(ValueError, match="'unit'.*'gershgorin'"):
        D.ltr_costs("diagonal")


def test_problem_bounds_and_sizes():
    pb = D.problem(N=2)
    np.testing.assert_array_equal(pb.u_lb, np.zeros(8))
    assert list(pb.u_ub) == [10, 10, np.inf, np.inf, 10, 10, np.inf, np.inf]
    assert pb.soft_bounds_at == "boundaries" and pb.rho == 1e4 and pb.solver.tol == 1e-6
    M = [dist.state_index(c, "M", i) for c in dist.COLUMNS for i in range(1, 42)]
    assert set(pb.x_lb[M]) == {0.25} and set(pb.x_ub[M]) == {0.75}
    np.testing.assert_array_equal(pb.c_lb, [0.95] * 3)
    assert [f.name for f in D.table4_formulations()] == list(study.DISTILLATION_TABLE4)


def test_soft_state_functions_match_state_bounds():
    """c(x) = cB with 0.45 <= c <= 1 is the CSTR's soft state bound: the same NLP solution, other rows."""
    plain = C.problem(N=15)
    via_c = C.problem(N=15, x_lb=np.full(2, -np.inf), x_ub=np.full(2, np.inf), c=lambda x: x[1],
                      c_lb=np.array([0.45]), c_ub=np.array([1.0]))
    sols = []
    for pb in (plain, via_c):
        ocp = CollocationOCP(pb, F.stabilizing(0.5))
        outcome, plan = ocp.solve(C.X0, ocp.cold_guess(C.X0), None, cold=True)
        assert outcome.success
        sols.append(plan)
    np.testing.assert_allclose(sols[1].u, sols[0].u, atol=1e-6)
    assert sols[1].objective == pytest.approx(sols[0].objective, rel=1e-8)


@pytest.mark.parametrize("N", [N_FAST, D.N])  # N = 25: the paper's horizon, 3 min with one BLAS thread
def test_train_stabilizing_steps_from_the_steady_state(N):
    """Two eMPC-sc steps of the train on the paper's plant: success, hard bounds, soft bounds, descent at k = 1."""
    pb = D.problem(N=N, solver=SolverOptions(tol=1e-6, max_cpu_time=1800.0))
    ctrl = MPC(pb, F.stabilizing(0.9, D.descent_cost))
    plant = CollocationPlant(pb.model, D.H)
    plant.reset(dict(zip(plant.state_names, D.X_SS)))
    x_sym, u_sym = ca.SX.sym("x", dist.N_STATES), ca.SX.sym("u", len(dist.MANIPULATED))
    ltr = ca.Function("Ltr", [x_sym, u_sym], [D.descent_cost(x_sym, u_sym)])  # evaluated outside the OCP
    Vs, ltrs = [], []
    for k in range(2):
        x = plant.get_state()
        u, d = ctrl.control(k, k * D.H, x)
        Vs.append(sum(float(ltr(z, v)) for z, v in zip(d["pred_x"][:-1], d["pred_u"])))  # (10)
        ltrs.append(float(ltr(x, u)))
        assert d["V"] == pytest.approx(Vs[-1], rel=1e-9)
        assert d["status"] == "Solve_Succeeded"
        assert np.all(u >= pb.u_lb) and np.all(u <= pb.u_ub)
        assert d["slack_state_max"] < 1e-6 and d["slack_end_max"] < 1e-4
        purity = np.hstack([np.asarray(D.purities(ca.DM(z))) for z in d["pred_x"][1:]])
        assert purity.min() >= 0.95 - 1e-6
        plant.set_inputs(dict(zip(plant.input_names, u)))
        plant.advance((k + 1) * D.H)
    margin = Vs[1] - Vs[0] + 0.9 * ltrs[0] - d["S"]  # (11g) from the recomputed V and the applied u_0
    assert d["descent_margin"] == pytest.approx(margin, abs=1e-9) and margin <= DESCENT_TOL and d["descent_ok"]

"""Golden closed loops: each formulation on the FMU plant, pinned to stored inputs, states, V and cost.

Short loops (CSTR N = 30, 8 steps from x0 = (0.1, 1); the distillation train N = 3, 2 steps) so that a
change in any model, cost, weight, transcription or master detail that moves the numbers fails here. The
goldens (tests/golden/*.npz) are written by `pytest --update-golden`; besides them every run checks the
loop against references that do not come from the golden: the recorded states against a casadi cvodes
integration of the same equations under the applied inputs, and the eMPC-sc certificate recomputed outside
the OCP (`assert_descent`). Tolerance: rtol 1e-7, atol 1e-9; the measured spread between runs (two runs,
and one with two BLAS threads) is documented in docs/testing.md.
"""
from __future__ import annotations

from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from controllers import cstr as C
from controllers import distillation as D
from controllers import formulations as F
from controllers.mpc import DESCENT_TOL, MPC
from cosim.pytest_plugin import assert_descent, assert_matches_golden
from fmus import cstr, distillation
from scenarios.cstr_common import START, accumulated_cost

GOLDEN = Path(__file__).parent / "golden"
RTOL, ATOL = 1e-7, 1e-9
CSTR_N, CSTR_STEPS = 30, 8
CSTR_CASES = {"tracking": F.tracking(), "empc_reg_50": F.regularized(0.5), "empc_sc_05": F.stabilizing(0.5),
              "economic": F.economic()}


def cvodes_states(model, x0: np.ndarray, inputs: np.ndarray, p: np.ndarray, h: float) -> np.ndarray:
    """x_k at t_k = k h under the ZOH inputs[k], by casadi cvodes at 1e-11 (independent of the FMU)."""
    x, u, pp = model.symbols()
    step = ca.integrator("step", "cvodes", {"x": x, "p": ca.vertcat(u, pp), "ode": model.ode_function()(x, u, pp)},
                         0.0, h, {"abstol": 1e-11, "reltol": 1e-11, "max_num_steps": 100000})
    xs = [np.asarray(x0, dtype=float)]
    for row in inputs:
        xs.append(np.asarray(step(x0=xs[-1], p=np.r_[row, p])["xf"]).ravel())
    return np.array(xs)


@pytest.mark.parametrize("case", list(CSTR_CASES))
def test_cstr_loop_matches_its_golden(case, cstr_fmu, fmu_plant, closed_loop):
    ctrl = MPC(C.problem(N=CSTR_N), CSTR_CASES[case])
    res = closed_loop(fmu_plant(cstr_fmu), ctrl, sample_time=C.H, n_steps=CSTR_STEPS, start_values=START)
    assert res.diagnostics["success"].all() and not res.diagnostics["fallback"].any()
    model = cstr.definition()
    states = np.column_stack([res.output(n) for n in model.state_names])
    # the FMU's CVode runs at rtol 1e-8 (FMUPlant's default): 1e-6 relative is far above its error
    np.testing.assert_allclose(states, cvodes_states(model, C.X0, res.inputs, model.p0, C.H), rtol=1e-6, atol=1e-9)
    if CSTR_CASES[case].stabilizing:
        assert_descent(res, tol=DESCENT_TOL, controller=ctrl)
    assert_matches_golden(res, GOLDEN / f"cstr_{case}.npz", rtol=RTOL, atol=ATOL,
                          diagnostics=("V", "objective", "Lec_pred"),
                          scalars={"accumulated_cost": accumulated_cost(res, CSTR_STEPS - 1)})


def test_distillation_loop_matches_its_golden(distillation_fmu, fmu_plant, closed_loop):
    """eMPC-sc 0.9 (the descent Ltr of (11g)) on the train FMU, N = 3, from the steady state with 2 % more holdup
    in every stage of column 1."""
    form = F.stabilizing(0.9, D.descent_cost)
    ctrl = MPC(D.problem(N=3, solver=D.solver_options(form, max_cpu_time=600.0)), form)
    model = distillation.definition()
    x0 = D.X_SS.copy()
    x0[[distillation.state_index("col1", "M", i) for i in range(1, distillation.NT + 1)]] *= 1.02
    res = closed_loop(fmu_plant(distillation_fmu), ctrl, sample_time=D.H, n_steps=2,
                      start_values=dict(zip(model.state_names, map(float, x0))))
    assert res.diagnostics["success"].all()
    states = np.column_stack([res.output(n) for n in model.state_names])
    held = np.tile([D.NOMINAL[n] for n in distillation.DISTURBANCES], (res.n_steps, 1))
    inputs = np.hstack([np.column_stack([res.input(n) for n in distillation.MANIPULATED]), held])
    np.testing.assert_allclose(states, cvodes_states(model, x0, inputs, model.p0, D.H), rtol=1e-6, atol=1e-9)
    assert_descent(res, tol=DESCENT_TOL, controller=ctrl)
    assert_matches_golden(res, GOLDEN / "distillation_empc_sc_09.npz", rtol=RTOL, atol=ATOL,
                          diagnostics=("V", "objective", "Lec_pred"))

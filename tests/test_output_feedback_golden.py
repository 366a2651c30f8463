"""Golden output-feedback closed loops of the CSTR, one per estimator (EKF, MHE), in tests/test_golden_loops.py's
style: eMPC-sc 0.99 (N = 20, 8 steps from x_0 = (0.1, 1)) fed from cB alone, measured with noise sigma 0.005 mol/L
(the master's MeasurementNoise, seed 0), the estimators' prior 0.05 mol/L off the true x_0. Pinned to the stored
inputs, states, V, objective and estimates (tests/golden/cstr_of_*.npz, written by `pytest --update-golden`);
besides them every run checks the loop against references that do not come from the golden: the recorded states
against a casadi cvodes integration under the applied inputs (no state noise here, so the plant is the model), the
EKF's estimates against a second EKF run offline on the recorded measurements (true cB + v:cB) and inputs, and the
MHE's against that EKF (on the CSTR with inactive bounds the filtering-arrival-cost MHE is the EKF: 1e-8).
Tolerance against the goldens: rtol 1e-7, atol 1e-9, as test_golden_loops.py.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from controllers import cstr as C
from controllers import formulations as F
from controllers.estimators.ekf import EKF
from controllers.estimators.mhe import MHE
from controllers.mpc import MPC
from controllers.output_feedback import OutputFeedback
from cosim.disturbances import DisturbanceModel
from cosim.pytest_plugin import assert_matches_golden
from fmus import cstr
from scenarios.cstr_common import START, accumulated_cost
from tests.test_golden_loops import ATOL, RTOL, cvodes_states

GOLDEN = Path(__file__).parent / "golden"
N, STEPS, N_E, SIGMA = 20, 8, 5, 0.005  # horizon, samples, MHE window [samples], cB noise [mol/L]
TUNING = dict(Q={"cA": 1e-4, "cB": 1e-4}, R={"cB": SIGMA ** 2}, P0={"cA": 1e-2, "cB": 1e-2},
              x0=C.X0 + np.array([0.05, -0.05]))
ESTIMATORS = {"ekf": lambda pb: EKF(pb, ["cB"], **TUNING), "mhe": lambda pb: MHE(pb, ["cB"], N_E, **TUNING)}


@pytest.mark.parametrize("name", list(ESTIMATORS))
def test_cstr_output_feedback_loop_matches_its_golden(name, cstr_fmu, fmu_plant, closed_loop):
    pb = C.problem(N=N)
    ctrl = OutputFeedback(ESTIMATORS[name](pb), MPC(pb, F.stabilizing(0.99)))
    w = DisturbanceModel(measurements={"cB": SIGMA}).realize(STEPS, C.H, 0)
    res = closed_loop(fmu_plant(cstr_fmu), ctrl, sample_time=C.H, n_steps=STEPS, disturbances=w, start_values=START)
    d = res.diagnostics
    assert d["success"].all() and not d["fallback"].any() and all(d["est_success"])
    model = cstr.definition()
    states = np.column_stack([res.output(n) for n in model.state_names])
    np.testing.assert_allclose(states, cvodes_states(model, C.X0, res.inputs, model.p0, C.H), rtol=1e-6, atol=1e-9)
    offline = ESTIMATORS["ekf"](pb)
    y = res.output("cB")[:-1] + w.measurements["cB"]
    xhat = np.array([offline.update(y[[k]], None if k == 0 else res.inputs[k - 1])[0] for k in range(STEPS)])
    estimates = np.column_stack([d[f"xhat:{n}"] for n in model.state_names])
    np.testing.assert_allclose(estimates, xhat, rtol=0, atol=1e-12 if name == "ekf" else 1e-8)
    assert np.abs(estimates[-1] - states[-2]).max() < 0.02  # from 0.05 off at k = 0
    assert_matches_golden(res, GOLDEN / f"cstr_of_{name}.npz", rtol=RTOL, atol=ATOL,
                          diagnostics=("V", "objective", "xhat:cA", "xhat:cB"),
                          scalars={"accumulated_cost": accumulated_cost(res, STEPS - 1)})

"""Solver faults in the loop: a per-step time budget is honoured, failures take the fallback and are logged."""
from __future__ import annotations

import re

import numpy as np
import pytest

from controllers import cstr as C
from controllers import formulations as F
from controllers.mpc import MPC
from controllers.ocp import SolverOptions
from cosim.errors import OptionError
from scenarios import cstr_common


def test_time_budget_forces_fallbacks_and_the_run_continues(tmp_path):
    budget = 1e-4  # s: far below one IPOPT iteration of this NLP
    ctrl = MPC(C.problem(N=40, solver=SolverOptions(max_cpu_time=budget)), F.stabilizing(0.9),
               safe_input=C.U_SS)
    plant = cstr_common.make_plant("fmu")
    result = cstr_common.run(plant, ctrl, 5, out_dir=tmp_path)
    plant.close()
    diag = result.diagnostics
    assert result.n_steps == 5 and result.manifest["status"] == "completed"
    assert set(diag["status"]) == {"Maximum_CpuTime_Exceeded"}
    assert diag["fallback"].all() and not diag["success"].any()
    np.testing.assert_array_equal(result.input("q"), C.U_SS[0])    # the safe input, never a failed iterate
    assert np.all(diag["solve_time"] < 0.5)                          # stopped near the budget
    log = (tmp_path / "result.csv").read_text()
    assert log.count("Maximum_CpuTime_Exceeded") == 5                # logged per step as the run went


@pytest.mark.parametrize("solver, culprit, why", [
    (SolverOptions(extra={"spral_ordering": "metis"}), "spral_ordering='metis'", "No such IPOPT option"),
    (SolverOptions(extra={"mu_strategy": "adaptive", "linear_solver": "ma27"}), "linear_solver='ma27'",
     "invalid value, or a solver library"),   # no HSL library in the casadi wheel
    (SolverOptions(tol=-1.0), "tol=-1.0", "Invalid options"),
])
def test_ipopt_options_it_refuses_are_named_before_the_nlp_is_built(solver, culprit, why):
    with pytest.raises(OptionError, match=re.escape(culprit)) as e:
        MPC(C.problem(N=40, solver=solver), F.stabilizing(0.9), safe_input=C.U_SS)
    assert why in str(e.value) and "mu_strategy" not in str(e.value)  # only the refused one is named


def test_valid_ipopt_options_pass_the_check():
    SolverOptions(extra={"mu_strategy": "adaptive", "mumps_pivot_order": 6}).check()

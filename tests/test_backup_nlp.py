"""The advanced-step controller's backup NLP (controllers.backup): where its own background solve gives no plan, the
input comes from a finished solve of another formulation at the same predicted state, with that solve's gain."""
from __future__ import annotations

import numpy as np
import pytest

from controllers import cstr as C
from controllers import formulations as F
from controllers.advanced_step import AdvancedStepMPC
from controllers.ocp import CollocationOCP
from cosim.errors import OptionError


def _stopped_then_backed_up(ctrl: AdvancedStepMPC, budget: float = 10.0):
    """prepare, the first input, then a background call whose budget is less than the backup's reserve (20 s): the
    main solve stops at its first iterate, the backup NLP has the 10 s (the CSTR's takes milliseconds)."""
    ctrl.prepare(0.0, C.X0)
    ctrl.control(0, 0.0, C.X0)
    return ctrl.background(0, 0.0, final=False, budget=budget)


@pytest.mark.parametrize("backup", [F.tracking(), F.regularized(0.5)], ids=["tracking", "eMPC-reg"])
def test_a_stopped_solve_is_backed_up_by_another_nlp_at_the_same_state(backup):
    pb = C.problem(N=40)
    ctrl = AdvancedStepMPC(pb, F.stabilizing(0.5), backup=backup)
    applied = _stopped_then_backed_up(ctrl)
    prep = ctrl.prepared
    assert prep.outcome.status == "User_Requested_Stop; backup Solve_Succeeded" and prep.outcome.success
    # the same NLP solved on its own at x_hat (to IPOPT's tolerance; warm from another start)
    alone = CollocationOCP(ctrl.ocp.problem, backup)
    outcome, plan = alone.solve(prep.x_hat, alone.cold_guess(prep.x_hat), None, cold=True)
    assert outcome.success
    np.testing.assert_allclose(prep.plan.u, plan.u, atol=1e-5)
    x1 = prep.x_hat + np.array([0.002, -0.001])
    u1, diag = ctrl.control(1, 1.0, x1)
    assert not diag["fallback"] and diag["status"].endswith("backup Solve_Succeeded")
    du = diag["step_fraction"] * prep.K @ (x1 - prep.x_hat)
    np.testing.assert_allclose(u1, np.clip(prep.plan.u[0] + du, 10.0, 20.0), atol=1e-12)
    assert np.any(prep.K != 0) and np.max(np.abs(u1 - applied["pred_u"][1])) > 1e-3  # not the shifted plan
    ctrl.background(1, 1.0, final=False)  # the applied backup plan moved by its own sensitivity, (10) advanced
    assert ctrl.prepared.outcome.success


def test_without_a_backup_the_same_stop_falls_back():
    ctrl = AdvancedStepMPC(C.problem(N=40), F.stabilizing(0.5))
    _stopped_then_backed_up(ctrl, budget=0.0)
    assert ctrl.prepared.outcome.status == "User_Requested_Stop" and not ctrl.prepared.outcome.success


def test_the_backup_is_held_to_the_budget_as_well():
    """No budget left at all: the backup NLP is stopped at its first iterate too, and the input falls back."""
    ctrl = AdvancedStepMPC(C.problem(N=40), F.stabilizing(0.5), backup=F.tracking())
    applied = _stopped_then_backed_up(ctrl, budget=0.0)
    outcome = ctrl.prepared.outcome
    assert outcome.status == "User_Requested_Stop; backup User_Requested_Stop" and not outcome.success
    assert outcome.iterations == 0
    u1, diag = ctrl.control(1, 1.0, applied["pred_x"][1])
    assert diag["fallback"]
    np.testing.assert_allclose(u1, applied["pred_u"][1], atol=1e-9)


def test_a_backed_up_result_is_factorized_again_on_restore_to_the_same_gain():
    pb = C.problem(N=40)
    first = AdvancedStepMPC(pb, F.stabilizing(0.5), backup=F.tracking())
    _stopped_then_backed_up(first)
    second = AdvancedStepMPC(pb, F.stabilizing(0.5), backup=F.tracking())
    second.restore(first.checkpoint())
    np.testing.assert_array_equal(second.prepared.K, first.prepared.K)
    x1 = first.prepared.x_hat + np.array([0.002, -0.001])
    np.testing.assert_array_equal(second.control(1, 1.0, x1)[0], first.control(1, 1.0, x1)[0])
    plain = AdvancedStepMPC(pb, F.stabilizing(0.5))
    with pytest.raises(Exception, match="has no backup"):
        plain.restore(first.checkpoint())


@pytest.mark.parametrize("kwargs, match", [(dict(backup=F.stabilizing(0.9)), "must not carry \\(11g\\)"),
                                           (dict(backup=F.tracking(), backup_reserve=-1.0), "backup_reserve=-1.0")])
def test_bad_backups_are_refused(kwargs, match):
    with pytest.raises(OptionError, match=match):
        AdvancedStepMPC(C.problem(N=10), F.stabilizing(0.5), **kwargs)


def test_the_manifest_names_the_backup_only_when_there_is_one():
    assert AdvancedStepMPC(C.problem(N=10), F.stabilizing(0.5), backup=F.tracking()).manifest["backup"] == "Tracking"
    assert "backup" not in AdvancedStepMPC(C.problem(N=10), F.stabilizing(0.5)).manifest

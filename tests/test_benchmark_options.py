"""The distillation benchmarks' helpers: --variant parsing and settings; the iterate trace's settling points."""
import argparse

import numpy as np
import pytest

from benchmarks.distillation_iterates import (blocking_bounds, blocking_summary, bound_kind, settled_at,
                                              trace_summary)
from benchmarks.distillation_nlp import _variant, main, with_variant
from controllers.ocp import SolverOptions


def test_variant_values_are_typed():
    assert _variant("mumps_pivot_order=6,warm_mu_init=1e-4,mu_strategy=adaptive") == {
        "mumps_pivot_order": 6, "warm_mu_init": 1e-4, "mu_strategy": "adaptive"}


@pytest.mark.parametrize("text", ["mu_strategy", "=1", "a=1,,b=2"])
def test_variant_without_name_value_is_refused(text):
    with pytest.raises(argparse.ArgumentTypeError, match="NAME=VALUE"):
        _variant(text)


def test_a_variant_ipopt_refuses_ends_the_run_before_the_first_solve(capsys):
    with pytest.raises(SystemExit) as e:  # a first solve would take minutes: it must not start
        main(["--formulations", "sc", "--variant", "mu_strategy=adaptive", "--variant", "spral_ordering=metis"])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "--variant spral_ordering=metis" in err and "No such IPOPT option" in err


def test_variant_sets_fields_and_adds_ipopt_options():
    own = SolverOptions(tol=1e-6, warm_mu_init=1e-9, extra={"neg_curv_test_tol": 1e-11})
    s = with_variant(own, {"warm_mu_init": 1e-4, "mumps_pivot_order": 6})
    assert (s.tol, s.warm_mu_init) == (1e-6, 1e-4)
    assert s.extra == {"neg_curv_test_tol": 1e-11, "mumps_pivot_order": 6}
    assert s.ipopt(warm=True)["mumps_pivot_order"] == 6 and s.ipopt(warm=True)["mu_init"] == 1e-4
    assert with_variant(own, {}) == own


def test_settled_at_is_the_first_iteration_that_stays_within():
    assert settled_at(np.array([1.0, 0.1, 0.5, 0.01, 0.0]), 0.2) == 3  # 0.1 is within, but 0.5 follows
    assert settled_at(np.array([0.0, 0.0]), 0.1) == 0


def test_trace_summary_tells_a_settled_objective_from_a_moving_plan():
    # five iterates of a two-element, one-input plan: the objective settles at iteration 1, v_0 at 2, v_1 at 4
    f = [-10.0, -11.0, -11.0, -11.0, -11.0]
    u = [[0.0, 0.0], [0.5, 0.3], [1.0, 0.6], [1.0, 0.9], [1.0, 1.0]]
    s = trace_summary([(fj, np.array(uj, dtype=float).reshape(2, 1)) for fj, uj in zip(f, u)])
    assert s["iterates"] == 5 and s["objective_settled_at"] == 1
    assert s["v0_settled_at_0.01"] == 2 and s["plan_settled_at_0.01"] == 4
    assert s["plan_move_after_objective_settled"] == pytest.approx(0.7)


def test_blocking_bounds_names_the_bound_each_step_ran_into():
    # variables: an input and a slack with lower bounds 0, an unbounded state; rows: an equality, an
    # inequality g <= 1. Step 1 takes the input to its bound, step 2 the row, step 3 halves the row's distance.
    bounds = (np.array([0.0, 0.0, -np.inf]), np.full(3, np.inf), np.array([0.0, -np.inf]), np.array([0.0, 1.0]))
    w_labels, g_labels = ["v_0.D1", "eps_0.x@2", "Z_0.x@2"], ["collocation_0[0]", "ub_0.col1.M[41]@2"]
    W = np.array([[1.0, 1.0, 5.0], [1e-9, 0.5, 7.0], [0.2, 0.4, 7.0], [0.3, 0.3, 9.0]])
    G = np.array([[0.0, 0.5], [3.0, 0.6], [0.0, 1.0 - 1e-9], [0.0, 1.0 + 1e-8 - 0.5 * 1.1e-8]])
    ratios, blocked = blocking_bounds(W, G, bounds, w_labels, g_labels)
    assert blocked == ["v_0.D1", "ub_0.col1.M[41]@2", "ub_0.col1.M[41]@2"]
    assert ratios[0] == pytest.approx((1e-9 + 1e-8) / (1 + 1e-8))  # to the bound relaxed by 1e-8
    assert ratios[1] == pytest.approx(1.1e-8 / 0.4) and ratios[2] == pytest.approx(0.5)
    assert blocking_summary(ratios, blocked) == {"steps": 3, "steps_into_a_bound": 2,
                                                 "by_kind": {"v D1": 1, "ub col1.M[41]": 1}}


@pytest.mark.parametrize("label, kind", [("lb_17.col1.M[41]@2", "lb col1.M[41]"), ("v_3.D1", "v D1"),
                                         ("(11g)", "(11g)"), ("s_end.col1.M[1]", "s_end col1.M[1]"), ("S", "S")])
def test_bound_kind_drops_element_and_point(label, kind):
    assert bound_kind(label) == kind

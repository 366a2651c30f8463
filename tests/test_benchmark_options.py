"""The distillation benchmark's --variant: parsing and how a variant changes the solver settings."""
import argparse

import pytest

from benchmarks.distillation_nlp import _variant, with_variant
from controllers.ocp import SolverOptions


def test_variant_values_are_typed():
    assert _variant("mumps_pivot_order=6,warm_mu_init=1e-4,mu_strategy=adaptive") == {
        "mumps_pivot_order": 6, "warm_mu_init": 1e-4, "mu_strategy": "adaptive"}


@pytest.mark.parametrize("text", ["mu_strategy", "=1", "a=1,,b=2"])
def test_variant_without_name_value_is_refused(text):
    with pytest.raises(argparse.ArgumentTypeError, match="NAME=VALUE"):
        _variant(text)


def test_variant_sets_fields_and_adds_ipopt_options():
    own = SolverOptions(tol=1e-6, warm_mu_init=1e-9, extra={"neg_curv_test_tol": 1e-11})
    s = with_variant(own, {"warm_mu_init": 1e-4, "mumps_pivot_order": 6})
    assert (s.tol, s.warm_mu_init) == (1e-6, 1e-4)
    assert s.extra == {"neg_curv_test_tol": 1e-11, "mumps_pivot_order": 6}
    assert s.ipopt(warm=True)["mumps_pivot_order"] == 6 and s.ipopt(warm=True)["mu_init"] == 1e-4
    assert with_variant(own, {}) == own

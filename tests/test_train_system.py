"""The distillation train as a system of two column FMUs (fmus.train_system), against the single train FMU.

References: the train's own equations (the columns' right-hand sides must be the train's, bit for bit), and the
single train FMU run open loop under the same inputs (tests/golden/train_open_loop.npz, written by
`pytest --update-golden`). Gauss-Seidel exchanges column 1's bottoms once per communication step h, so column 2
differs from the train by O(h) (first order) while column 1, which nothing feeds back into, is the train's
column 1 up to the two CVode runs' tolerance (rtol 1e-8). Equality with the train comes with strong coupling (one
CVode over both columns' states): `test_strong_coupling_equals_the_single_train` here, and in closed loop under
eMPC-sc tests/test_train_closed_loop.py.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from fmpy.validation import validate_fmu

from cosim.plants.fmu import FMUPlant
from cosim.plants.system import ALGORITHMS
from cosim.ssp import load_ssp, read_structure
from fmus import distillation as dist
from fmus import train_system as T
from scenarios.distillation_system import (N_COL, SAMPLE, T_END, run_open_loop, schedule, step_study,
                                           system_input_names, write_train_ssp)

REFERENCE = Path(__file__).parent / "golden" / "train_open_loop.npz"


@pytest.fixture(scope="module")
def train_ssp(tmp_path_factory) -> Path:
    return write_train_ssp(tmp_path_factory.mktemp("train") / "train.ssp")


@pytest.fixture(scope="module")
def train_states(distillation_fmu) -> np.ndarray:
    with FMUPlant(distillation_fmu) as train:
        return run_open_loop(train, dist.definition().input_names, SAMPLE)


def test_the_columns_are_the_train_equations():
    rng = np.random.default_rng(3)
    x = np.concatenate([rng.uniform(0.05, 0.45, 164), rng.uniform(0.3, 0.7, 82)])
    u = np.array([4.0, 4.5, 0.6, 0.8, 2.5, 2.7, 0.3, 0.55, 1.41, 0.4, 0.2])
    train = np.array(dist.definition().ode_function()(x, u, [0.8])).ravel()
    col1, col2 = dist.column_definition(1), dist.column_definition(2)
    u1 = np.r_[u[:4], u[8:]]
    bottoms = dict(zip(col1.extra_output_names, np.array(col1.output_function()(x[:N_COL], u1, [0.8])).ravel()))
    u2 = np.r_[u[4:8], [bottoms[dist.SERIES_FEED[n]] for n in ("F", "zA", "zB")]]
    xdot1 = np.array(col1.ode_function()(x[:N_COL], u1, [0.8])).ravel()
    xdot2 = np.array(col2.ode_function()(x[N_COL:], u2, [])).ravel()
    np.testing.assert_array_equal(np.r_[xdot1, xdot2], train)
    assert bottoms["bottoms.F"] == u[3] and bottoms["bottoms.xA"] == x[0] and bottoms["bottoms.xB"] == x[41]
    assert col2.parameter_names == [] and col1.x0.tolist() + col2.x0.tolist() == dist.initial_state().tolist()


def test_column_fmus_validate_and_the_names_cover_the_train():
    assert all(validate_fmu(str(path)) == [] for path in T.build_column_fmus().values())
    train = dist.definition()
    variables = train.state_names + train.input_names + train.parameter_names + train.extra_output_names
    assert sorted(T.train_names()) == sorted(variables)


def test_ssp_round_trip_and_names(train_ssp):
    structure = read_structure(train_ssp)
    assert [(c.start, c.end) for c in structure.connections] == [
        ("col1.bottoms.F", "col2.F"), ("col1.bottoms.xA", "col2.zA"), ("col1.bottoms.xB", "col2.zB")]
    assert structure.parameters == {}
    train, names = dist.definition(), T.train_names()
    with load_ssp(train_ssp, algorithm="gauss-seidel", step_size=SAMPLE) as system:
        assert list(system.state_names) == train.state_names      # the train's state names and order
        assert sorted(system.input_names) == sorted(names[n] for n in train.input_names)
        assert {names[n] for n in train.parameter_names} <= set(system.parameter_names)
        assert {names[n] for n in train.extra_output_names} <= set(system.output_names)
        # at x0 the system's outputs are the train's extra outputs evaluated there
        y = np.array(train.output_function()(train.x0, train.u0, train.p0)).ravel()
        np.testing.assert_allclose(system.get_outputs([names[n] for n in train.extra_output_names]), y,
                                   rtol=1e-15, atol=1e-15)


def test_train_reference_file(train_states, request):
    """The single train FMU under `schedule`: written with --update-golden, else compared (rtol 1e-7)."""
    if request.config.getoption("--update-golden", default=False):
        np.savez(REFERENCE, time=np.arange(0.0, T_END + SAMPLE / 2, SAMPLE), states=train_states,
                 state_names=np.array(dist.definition().state_names), inputs=schedule(),
                 input_names=np.array(dist.definition().input_names))
    with np.load(REFERENCE) as ref:
        assert ref["state_names"].tolist() == dist.definition().state_names
        np.testing.assert_array_equal(ref["inputs"], schedule())
        np.testing.assert_allclose(train_states, ref["states"], rtol=1e-7, atol=1e-10)


def test_gauss_seidel_converges_to_the_train_at_first_order(train_ssp):
    rows = step_study(train_ssp, (0.5, 0.25, 0.125), "gauss-seidel")
    errors = {row["h"]: row["col2"] for row in rows}
    # column 1 sees nothing of column 2: only the two CVode runs (rtol 1e-8) differ (measured 5.6e-8)
    assert all(row["col1"] < 1e-6 for row in rows), rows
    # first order: halving h halves the error (measured ratios 1.86 and 1.92); error below 0.01 h
    # (measured 4.8e-3 h to 5.3e-3 h) in mole fractions and kmol
    assert 1.7 < errors[0.5] / errors[0.25] < 2.2 and 1.7 < errors[0.25] / errors[0.125] < 2.2, errors
    assert all(e < 0.01 * h for h, e in errors.items()), errors


@pytest.mark.skipif("strong" not in ALGORITHMS, reason="strong coupling (one CVode over both columns' states) "
                                                      "is not built yet (issue 30, item 2)")
def test_strong_coupling_equals_the_single_train(train_ssp):
    # issue 30's goal: relative 1e-6 in every state; atol 1e-8 = 100 x CVode's atol for the small impurities
    with np.load(REFERENCE) as ref, load_ssp(train_ssp, algorithm="strong", step_size=SAMPLE) as system:
        states = run_open_loop(system, system_input_names(), SAMPLE)
        np.testing.assert_allclose(states, ref["states"], rtol=1e-6, atol=1e-8)

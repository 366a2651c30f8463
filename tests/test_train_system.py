"""The distillation train as a system of two column FMUs (fmus.train_system), against the single train FMU.

References: the train's own equations (the columns' right-hand sides must be the train's, bit for bit), and the
single train FMU run open loop under the same inputs (tests/golden/train_open_loop.npz, written by
`pytest --update-golden`). Gauss-Seidel exchanges column 1's bottoms once per communication step h, so column 2
differs from the train by O(h) (first order) while column 1, which nothing feeds back into, is the train's
column 1 up to the two CVode runs' tolerance (rtol 1e-8). Equality with the train comes with strong coupling (one
CVode over both columns' states): `test_strong_coupling_equals_the_single_train` waits for it.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cosim.plants.fmu import FMUPlant
from cosim.plants.system import ALGORITHMS
from cosim.ssp import load_ssp, read_structure
from fmus import distillation as dist
from fmus import train_system as T

REFERENCE = Path(__file__).parent / "golden" / "train_open_loop.npz"
T_END, SAMPLE = 10.0, 1.0          # min: the reference holds the states at t = 0, 1, ..., 10
STEP_TIME = 5.0                    # min: the inputs change once, here
N_COL = dist.N_STATES // 2         # 123 states per column


def _schedule() -> np.ndarray:
    """The train's 11 inputs per sample (ZOH rows): zA 0.4 -> 0.45 from t = 0, B1 +2 % and LT2 -2 % from t = 5."""
    ref = dist.reference_steady_state()
    u = np.r_[ref["u"], ref["d"][0], 0.45, ref["d"][2]]
    later = u.copy()
    later[dist.MANIPULATED.index("B1")] *= 1.02
    later[dist.MANIPULATED.index("LT2")] *= 0.98
    times = np.arange(0.0, T_END, SAMPLE)
    return np.array([u if t < STEP_TIME else later for t in times])


def _run(plant, names: list[str], h: float) -> np.ndarray:
    """States at t = 0, 1, ..., T_END of `plant` advanced in steps h under `_schedule` (inputs by `names`)."""
    plant.reset()
    per_sample = round(SAMPLE / h)
    xs = [np.array(plant.get_state(), dtype=float)]
    for k, row in enumerate(_schedule()):
        plant.set_inputs(dict(zip(names, row.tolist())))
        for j in range(1, per_sample + 1):
            plant.advance(k * SAMPLE + j * h)
        xs.append(np.array(plant.get_state(), dtype=float))
    return np.array(xs)


@pytest.fixture(scope="module")
def train_ssp(tmp_path_factory) -> Path:
    return T.write_train_ssp(tmp_path_factory.mktemp("train") / "train.ssp")


@pytest.fixture(scope="module")
def train_states(distillation_fmu) -> np.ndarray:
    with FMUPlant(distillation_fmu) as train:
        return _run(train, dist.definition().input_names, SAMPLE)


def _system_inputs() -> list[str]:
    names = T.train_names()
    return [names[n] for n in dist.definition().input_names]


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
    """The single train FMU under `_schedule`: written with --update-golden, else compared (rtol 1e-7)."""
    if request.config.getoption("--update-golden", default=False):
        np.savez(REFERENCE, time=np.arange(0.0, T_END + SAMPLE / 2, SAMPLE), states=train_states,
                 state_names=np.array(dist.definition().state_names), inputs=_schedule(),
                 input_names=np.array(dist.definition().input_names))
    with np.load(REFERENCE) as ref:
        assert ref["state_names"].tolist() == dist.definition().state_names
        np.testing.assert_array_equal(ref["inputs"], _schedule())
        np.testing.assert_allclose(train_states, ref["states"], rtol=1e-7, atol=1e-10)


def test_gauss_seidel_converges_to_the_train_at_first_order(train_ssp, train_states):
    errors = {}
    for h in (0.5, 0.25, 0.125):
        with load_ssp(train_ssp, algorithm="gauss-seidel", step_size=h) as system:
            xs = _run(system, _system_inputs(), h)
        diff = np.abs(xs - train_states)
        # column 1 sees nothing of column 2: only the two CVode runs (rtol 1e-8) differ
        np.testing.assert_allclose(xs[:, :N_COL], train_states[:, :N_COL], rtol=1e-6, atol=1e-9)
        errors[h] = diff[:, N_COL:].max()
    # first order: halving h halves the error (measured ratios 1.86 and 1.92); error below 0.01 h
    # (measured 4.8e-3 h to 5.3e-3 h) in mole fractions and kmol
    assert 1.7 < errors[0.5] / errors[0.25] < 2.2 and 1.7 < errors[0.25] / errors[0.125] < 2.2, errors
    assert all(e < 0.01 * h for h, e in errors.items()), errors


@pytest.mark.skipif("strong" not in ALGORITHMS, reason="strong coupling (one CVode over both columns' states) "
                                                      "is not built yet (issue 30, item 2)")
def test_strong_coupling_equals_the_single_train(train_ssp):
    # issue 30's goal: relative 1e-6 in every state; atol 1e-8 = 100 x CVode's atol for the small impurities
    with np.load(REFERENCE) as ref, load_ssp(train_ssp, algorithm="strong", step_size=SAMPLE) as system:
        np.testing.assert_allclose(_run(system, _system_inputs(), SAMPLE), ref["states"], rtol=1e-6, atol=1e-8)

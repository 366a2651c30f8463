"""The distillation train model (fmus.distillation), its steady state (controllers.steady_state) and its FMU.

References: the authors' published steady state and initial state (fmus/data/distillation.json, 7 digits),
the paper's Lss = -0.223 (-0.2235483 from the data), and mass conservation of the flowsheet.
"""
from __future__ import annotations

import numpy as np
import pytest
from fmpy import simulate_fmu
from fmpy.validation import validate_fmu

from controllers.steady_state import solve_steady_state
from cosim.errors import VariableError
from fmus import cstr, distillation as dist

LSS = -0.2235483  # Lec at the published reference inputs (Sec. 6.2; paper rounds to -0.223)


@pytest.fixture(scope="module")
def model():
    return dist.definition()


@pytest.fixture(scope="module")
def ref():
    return dist.reference_steady_state()


def _u(ref: dict) -> np.ndarray:
    return np.concatenate([ref["u"], ref["d"]])


def test_state_order_and_names(model):
    assert len(model.states) == dist.N_STATES == 246
    assert model.state_names[dist.state_index("col2", "xB", 41)] == "col2.xB[41]"
    assert model.state_names[:2] == ["col1.xA[1]", "col1.xA[2]"]
    assert model.state_names[82] == "col1.M[1]" and model.state_names[-1] == "col2.M[41]"
    assert model.input_names == [*dist.MANIPULATED, *dist.DISTURBANCES]
    np.testing.assert_array_equal(model.x0, dist.initial_state())
    with pytest.raises(VariableError, match="stage in 1..41"):
        dist.state_index("col1", "xA", 42)


def test_rhs_vanishes_at_reference(model, ref):
    # The data carry 7 significant digits, i.e. flows of O(5) kmol/min are rounded by up to 5e-7 and each
    # balance sums 4-6 such terms: 5e-6 bounds the rounding residual (measured 1.4e-6).
    r = np.array(model.ode_function()(ref["x"], _u(ref), ref["p"])).ravel()
    assert np.max(np.abs(r)) < 5e-6


@pytest.mark.parametrize("qF", [1.0, 0.6])
def test_mass_balances_close(model, qF):
    # d/dt of total and component inventories equals feed minus products, at an arbitrary state.
    rng = np.random.default_rng(1)
    x = np.concatenate([rng.uniform(0.05, 0.45, 164), rng.uniform(0.3, 0.7, 82)])
    u = np.array([4.0, 4.5, 0.6, 0.8, 2.5, 2.7, 0.3, 0.55, 1.41, 0.4, 0.2])
    xdot = np.array(model.ode_function()(x, u, [qF])).ravel()
    blk = [slice(k * 41, (k + 1) * 41) for k in range(6)]
    LT1, VB1, D1, B1, LT2, VB2, D2, B2, F, zA, zB = u
    M1, M2, dM1, dM2 = x[blk[2]], x[blk[5]], xdot[blk[2]], xdot[blk[5]]
    assert dM1.sum() + dM2.sum() == pytest.approx(F - D1 - D2 - B2, abs=1e-12)
    for j, z in ((0, zA), (1, zB)):  # d(M x)/dt = M dx/dt + x dM/dt
        hold1 = M1 @ xdot[blk[j]] + x[blk[j]] @ dM1
        hold2 = M2 @ xdot[blk[3 + j]] + x[blk[3 + j]] @ dM2
        out = D1 * x[blk[j]][40] + D2 * x[blk[3 + j]][40] + B2 * x[blk[3 + j]][0]
        assert hold1 + hold2 == pytest.approx(F * z - out, abs=1e-12)


def test_lec_at_reference_inputs(ref):
    assert dist.Lec(ref["u"], ref["d"][0]) == pytest.approx(LSS, abs=1e-7)


def _flat_start(ref: dict) -> tuple[np.ndarray, np.ndarray]:
    x = np.concatenate([np.full(82, 0.3), np.full(41, 0.5), np.full(82, 0.3), np.full(41, 0.5)])
    return x, np.concatenate([[3.0, 3.5, 0.5, 0.9, 2.0, 2.5, 0.3, 0.6], ref["d"]])


@pytest.mark.parametrize("start", ["reference", "flat"])
def test_steady_state_reproduces_reference(model, ref, start):
    # Lss to 1e-5 and the states to 1e-4: the optimum is unique, the data's own rounding is ~1e-6.
    x_guess, u_guess = (ref["x"], _u(ref)) if start == "reference" else _flat_start(ref)
    ss = solve_steady_state(model, dist.economic_stage_cost, **dist.bounds(),
                            fixed=dist.steady_state_fixed(), x_guess=x_guess, u_guess=u_guess)
    assert ss.success, ss.status
    assert ss.Lss == pytest.approx(LSS, abs=1e-5)
    assert np.max(np.abs(ss.x - ref["x"])) <= 1e-4
    assert np.max(np.abs(ss.u[:8] - ref["u"])) <= 1e-4
    # only the D2 purity (95 % B) is active (IPOPT: lam < 0 on an active lower bound)
    lam = dict(zip(dist.bounds()["output_bounds"], ss.multipliers["outputs"]))
    assert lam["xD2_B"] < -1e-2 and abs(lam["xD1_A"]) < 1e-6 and abs(lam["xB2_C"]) < 1e-6


def test_steady_state_is_general_cstr():
    # CSTR (28)-(29): Lss = -6 at (0.5, 0.5, 12) with multipliers lambda = (-10, -20) of 0 = f.
    ss = solve_steady_state(cstr.definition(), lambda x, u, p: -u[0] * (2 * x[1] - 0.5),
                            x_bounds={"cA": (0.0, 1.0), "cB": (0.45, 1.0)}, u_bounds={"q": (10.0, 20.0)},
                            x_guess=np.array([0.5, 0.5]), u_guess=np.array([12.0]))
    assert ss.success, ss.status
    assert ss.Lss == pytest.approx(-6.0, abs=1e-6)
    np.testing.assert_allclose(np.r_[ss.x, ss.u], [0.5, 0.5, 12.0], atol=1e-6)
    np.testing.assert_allclose(ss.multipliers["f"], [-10.0, -20.0], atol=1e-5)


def test_fmu_validates_and_simulates(distillation_fmu):
    fmu = distillation_fmu
    assert validate_fmu(str(fmu)) == []
    # 10 min from x0 at the reference inputs: total inventory is conserved since F = D1 + D2 + B2 there
    res = simulate_fmu(str(fmu), stop_time=10.0, output=["xD1_A", "col1.holdup", "col2.holdup"])
    total = res["col1.holdup"] + res["col2.holdup"]
    x0 = dist.initial_state()
    assert total[0] == pytest.approx(x0[82:123].sum() + x0[205:].sum(), abs=1e-9)
    assert np.max(np.abs(total - total[0])) < 1e-6
    assert np.all((res["xD1_A"] > 0.95) & (res["xD1_A"] < 1.0))

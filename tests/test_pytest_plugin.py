"""The pytest plugin as a user meets it: a co-sim test written only with its fixtures and assertions."""
from __future__ import annotations

import numpy as np
import pytest

from cosim.pytest_plugin import assert_descent, assert_matches_golden
from cosim.results import Result

USER_TEST = '''
from controllers import cstr, formulations
from controllers.mpc import MPC
from cosim.pytest_plugin import assert_constraints, assert_descent, assert_matches_golden

def test_empc_sc_descends_and_respects_bounds(cstr_fmu, fmu_plant, closed_loop):
    plant = fmu_plant(cstr_fmu)
    controller = MPC(cstr.problem(N=20), formulations.stabilizing(0.9))
    result = closed_loop(plant, controller, sample_time=1.0, n_steps=6, start_values={"cA": 0.1, "cB": 1.0})
    assert_descent(result, controller=controller)
    assert_constraints(result, {"q": (10, 20)})
    assert_matches_golden(result, "golden/empc_sc.npz", rtol=1e-6)
'''


def test_user_test_passes_and_catches_a_perturbed_golden_file(pytester):
    pytester.makepyfile(test_user=USER_TEST)
    missing = pytester.runpytest("-p", "no:cacheprovider")
    missing.assert_outcomes(failed=1)
    missing.stdout.fnmatch_lines(["*golden file golden/empc_sc.npz does not exist*--update-golden*"])
    pytester.runpytest("--update-golden").assert_outcomes(passed=1)
    pytester.runpytest().assert_outcomes(passed=1)
    golden = pytester.path / "golden" / "empc_sc.npz"
    data = dict(np.load(golden))
    data["outputs"] = data["outputs"].copy()
    data["outputs"][3, 1] *= 1.001          # cB at t = 3 min off by 0.1 %
    np.savez(golden, **data)
    perturbed = pytester.runpytest()
    perturbed.assert_outcomes(failed=1)
    perturbed.stdout.fnmatch_lines(["*output 'cB' deviates from golden file golden/empc_sc.npz at t=3*"])


def descent_result(pred_x: np.ndarray, pred_u: np.ndarray, delta: float, V=None, margin=None) -> Result:
    """A recorded eMPC-sc run of x' = u with Ltr = x^2 + u^2: measured x_k = pred_x[k, 0], applied u_k = pred_u[k, 0];
    V and descent_margin as an honest controller reports them unless given."""
    ltr = lambda x, u: x ** 2 + u ** 2
    true_V = np.array([ltr(x[:-1, 0], u[:, 0]).sum() for x, u in zip(pred_x, pred_u)])
    x_meas, u_appl = pred_x[:, 0, 0], pred_u[:, 0, 0]
    true_margin = np.r_[np.nan, true_V[1:] - true_V[:-1] + delta * ltr(x_meas[:-1], u_appl[:-1])]
    n = len(pred_x)
    return Result(time=np.arange(n + 1.0), output_names=("x",), outputs=np.r_[x_meas, 0.0][:, None],
                  input_names=("u",), inputs=u_appl[:, None],
                  diagnostics={"V": true_V if V is None else V, "S": np.zeros(n), "success": np.ones(n, bool),
                               "descent_margin": true_margin if margin is None else margin},
                  predictions={"pred_x": pred_x, "pred_u": pred_u})


def test_assert_descent_recomputes_v_and_the_margin_outside_the_controller():
    ltr = lambda x, u: x[0] ** 2 + u[0] ** 2
    halving = np.array([[[1.0], [0.5], [0.25]], [[0.5], [0.25], [0.125]], [[0.25], [0.125], [0.0625]]])
    pred_u = -halving[:, :2] / 2
    honest = descent_result(halving, pred_u, delta=0.5)
    assert_descent(honest, Ltr=ltr, delta=0.5)                  # V_k = V_{k-1} / 4: descends
    with pytest.raises(AssertionError, match="violated at k=1.*= 6.563e-02 > 1e-06"):  # delta = 0.99 asks more than it gives
        assert_descent(descent_result(halving, pred_u, delta=0.99), Ltr=ltr, delta=0.99)
    with pytest.raises(AssertionError, match="descent_margin at k=1"):  # a delta other than the controller's
        assert_descent(honest, Ltr=ltr, delta=0.99)
    one_stage = honest.predictions["pred_x"][:, 0, 0] ** 2 + pred_u[:, 0, 0] ** 2
    with pytest.raises(AssertionError, match="V at k=0 is 1.25; recomputed from its predictions .10.: 1.5625"):
        assert_descent(descent_result(halving, pred_u, 0.5, V=one_stage), Ltr=ltr, delta=0.5)
    rising = halving[::-1].copy()
    with pytest.raises(AssertionError, match="descent_margin at k=1 is -1.0"):  # the controller's claim is not trusted
        assert_descent(descent_result(rising, -rising[:, :2] / 2, 0.5, margin=np.array([np.nan, -1.0, -1.0])),
                       Ltr=ltr, delta=0.5)
    with pytest.raises(AssertionError, match="violated at k=1"):
        assert_descent(descent_result(rising, -rising[:, :2] / 2, 0.5), Ltr=ltr, delta=0.5)
    stale = descent_result(halving, pred_u, 0.5)
    stale.outputs[1, 0] = 0.4                                   # the prediction at k = 1 is not from the measurement
    with pytest.raises(AssertionError, match="k=1 starts at"):
        assert_descent(stale, Ltr=ltr, delta=0.5)
    with pytest.raises(TypeError, match="controller=, or Ltr= and delta="):
        assert_descent(honest)


def test_golden_diagnostics_and_scalars_are_compared(tmp_path, monkeypatch):
    import cosim.pytest_plugin as plugin
    res = descent_result(np.ones((3, 3, 1)), np.zeros((3, 2, 1)), delta=0.5)
    path = tmp_path / "g.npz"
    monkeypatch.setattr(plugin, "_UPDATE_GOLDEN", True)
    assert_matches_golden(res, path, diagnostics=("V",), scalars={"cost": 2.5})
    monkeypatch.setattr(plugin, "_UPDATE_GOLDEN", False)
    assert_matches_golden(res, path, diagnostics=("V",), scalars={"cost": 2.5})
    with pytest.raises(AssertionError, match="scalar 'cost' deviates from golden file .*: 2.500003 vs 2.5"):
        assert_matches_golden(res, path, diagnostics=("V",), scalars={"cost": 2.500003})
    res.diagnostics["V"][1] *= 1 + 1e-5
    with pytest.raises(AssertionError, match="diagnostic 'V' deviates from golden file .* at t=1"):
        assert_matches_golden(res, path, diagnostics=("V",))
    with pytest.raises(AssertionError, match="has no 'diag:S'"):
        assert_matches_golden(res, path, diagnostics=("S",))

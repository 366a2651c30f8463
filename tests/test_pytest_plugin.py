"""The pytest plugin as a user meets it: a co-sim test written only with its fixtures and assertions."""
from __future__ import annotations

import numpy as np

USER_TEST = '''
from controllers import cstr, formulations
from controllers.mpc import MPC
from cosim.pytest_plugin import assert_constraints, assert_descent, assert_matches_golden

def test_empc_sc_descends_and_respects_bounds(cstr_fmu, fmu_plant, closed_loop):
    plant = fmu_plant(cstr_fmu)
    result = closed_loop(plant, MPC(cstr.problem(N=20), formulations.stabilizing(0.9)),
                         sample_time=1.0, n_steps=6, start_values={"cA": 0.1, "cB": 1.0})
    assert_descent(result)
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


def test_assert_descent_reports_the_first_violation(pytester):
    pytester.makepyfile(test_v='''
import numpy as np, pytest
from cosim.results import Result
from cosim.pytest_plugin import assert_descent

def test_v():
    r = Result(time=np.arange(4.0), output_names=("x",), outputs=np.zeros((4, 1)), input_names=("u",),
               inputs=np.zeros((3, 1)), diagnostics={"descent_margin": np.array([5.0, -1e-3, 2e-3])})
    assert_descent(r)
''')
    result = pytester.runpytest()
    result.assert_outcomes(failed=1)
    result.stdout.fnmatch_lines(["*descent certificate violated at 1 step(s); first at k=2*"])

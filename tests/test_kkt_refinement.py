"""Iterative refinement of the KKT solves (controllers.sensitivity.refined_solve): the steps a perturbed factorization
needs are taken, and a solve that does not converge is refused with its owner named, never returned."""
from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
from scipy.sparse.linalg import splu

from controllers.sensitivity import RESIDUAL_TOL, refined_solve
from cosim.errors import ControllerError


def _system(perturbation: float):
    """M (200 x 200, sparse, diagonally dominant), right-hand sides b, and the LU of M with its diagonal scaled by
    1 + perturbation: a factorization that is off by about `perturbation` (relative), as a perturbed pivot leaves it."""
    rng = np.random.default_rng(3)
    M = (sp.random(200, 200, density=0.05, random_state=rng) + 10.0 * sp.eye(200)).tocsc()
    lu = splu((M + sp.diags(perturbation * M.diagonal())).tocsc())
    return M, rng.normal(size=(200, 3)), lu.solve


def _residual(M, b, d) -> float:
    return float(np.linalg.norm(b - M @ d) / np.linalg.norm(b))


def test_a_factorization_off_by_1e_3_gets_the_steps_one_step_would_miss():
    M, b, solve = _system(1e-3)
    one_step = solve(b)
    one_step = one_step + solve(b - M @ one_step)
    assert _residual(M, b, one_step) > RESIDUAL_TOL  # the former single step would have refused this solve
    d = refined_solve(solve, M, b, "test")
    assert _residual(M, b, d) <= RESIDUAL_TOL
    np.testing.assert_allclose(d, np.linalg.solve(M.toarray(), b), rtol=0, atol=1e-9)


def test_an_exact_factorization_is_solved_as_with_one_step():
    M, b, solve = _system(0.0)
    d = solve(b)
    np.testing.assert_array_equal(refined_solve(solve, M, b, "test"), d + solve(b - M @ d))


def test_a_solve_that_does_not_converge_in_time_is_refused_naming_its_owner():
    M, b, solve = _system(1.0)  # off by a factor 2 on the diagonal: the residual halves per step, too slowly
    with pytest.raises(ControllerError, match=r"BarrierKKT: KKT solve residual .* exceeds 1e-08"):
        refined_solve(solve, M, b, "BarrierKKT")

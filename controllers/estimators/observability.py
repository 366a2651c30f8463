"""Which states a sensor set cannot see, on the model's linearization at a steady state.

The observable subspace of (A, C) is the smallest A'-invariant subspace holding range(C'), the range of the
observability matrix' transpose (Kailath, Linear Systems, 1980). It is grown as an orthonormal block Krylov basis,
V <- orth[V, A' V_new] (Gram-Schmidt twice, then an SVD), stable where the powers C A^j of the observability matrix
lose rank to round-off (numpy's matrix_rank of it miscounts on 8-state random systems); a direction counts when its
singular value exceeds RANK_TOL times the scale of [C; A]. A state is named unobservable when a
share of its unit vector above SHARE_TOL lies outside that subspace.

The rank test says whether any information on a state reaches the sensors, not how much: on the train a chain of
trays is observable from its ends, however weakly. `kalman_std` grades a sensor set in the states' units: the
posterior standard deviation of each state under the steady-state Kalman filter of the sampled model, with the
noise levels the estimators are tuned to (docs/estimation.md, Observability).
"""
from __future__ import annotations

from typing import Sequence

import casadi as ca
import numpy as np
import scipy.linalg

from controllers.ocp import OCPProblem

from controllers.estimators.model import SampledModel, measurement
from cosim.errors import OptionError
from fmus.model import ModelDefinition

RANK_TOL = 1e-9    # relative singular-value threshold of the rank decisions
SHARE_TOL = 1e-6   # squared norm of a state's unit vector outside the observable subspace above which it is named


def linearization(model: ModelDefinition, sensors: Sequence[str], x: np.ndarray, u: np.ndarray,
                  p: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """A = df/dx and C = dh/dx of the continuous-time model at (x, u, p) (p: default the start values)."""
    xs, us, ps = model.symbols()
    f = model.ode_function()(xs, us, ps)
    y = measurement(model, sensors)(xs, us, ps)
    jac = ca.Function("linearization", [xs, us, ps], [ca.jacobian(f, xs), ca.jacobian(y, xs)])
    A, C = jac(x, u, model.p0 if p is None else p)
    return np.asarray(A), np.asarray(C)


def observable_basis(A: np.ndarray, C: np.ndarray, tol: float = RANK_TOL) -> np.ndarray:
    """An orthonormal basis (nx x rank) of the observable subspace of (A, C): block Krylov on A' from range(C'),
    each step applying A' to the directions the last one added (the images of the older ones are in V already)."""
    scale = max(np.linalg.norm(A, 2), np.linalg.norm(C, 2), 1e-300)
    V = _orth(C.T, tol * scale, np.zeros((A.shape[0], 0)))
    new = V
    while new.shape[1] and V.shape[1] < A.shape[0]:
        grown = _orth(A.T @ new, tol * scale, V)
        new, V = grown[:, V.shape[1]:], grown
    return V


def _orth(M: np.ndarray, tol: float, V: np.ndarray) -> np.ndarray:
    """V extended by the directions of M outside range(V) whose singular values exceed tol (projected out twice, so
    the basis stays orthonormal to round-off; at most nx columns)."""
    R = M - V @ (V.T @ M)
    R = R - V @ (V.T @ R)
    U, s, _ = np.linalg.svd(R, full_matrices=False)
    keep = U[:, s > tol][:, :V.shape[0] - V.shape[1]]
    return np.hstack([V, keep])


def unobservable_states(model: ModelDefinition, sensors: Sequence[str], x: np.ndarray, u: np.ndarray,
                        p: np.ndarray | None = None, tol: float = RANK_TOL) -> list[str]:
    """Names of the states `sensors` cannot see on the linearization at (x, u, p), in state order ([] if none)."""
    A, C = linearization(model, sensors, x, u, p)
    V = observable_basis(A, C, tol)
    outside = 1.0 - np.sum(V ** 2, axis=1)  # ||(I - V V') e_i||^2
    return [name for name, share in zip(model.state_names, outside) if share > SHARE_TOL]


def check_observable(model: ModelDefinition, sensors: Sequence[str], x: np.ndarray, u: np.ndarray,
                     p: np.ndarray | None = None, tol: float = RANK_TOL) -> None:
    """OptionError, one line, when the sensors leave states unobservable (for the CLI to refuse before any solve)."""
    hidden = unobservable_states(model, sensors, x, u, p, tol)
    if hidden:
        raise OptionError(f"--measure {','.join(sensors)}: model {model.name!r} is not observable from these sensors "
                          f"(linearization at the steady state, rank tolerance {tol:g}); cannot see "
                          f"{', '.join(hidden)}; add a sensor that depends on them")


def kalman_std(problem: OCPProblem, sensors: Sequence[str], Q: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Per state [state unit]: sqrt of the diagonal of the steady-state Kalman filter's posterior covariance on the
    sampled linearization at (problem.x_ss, problem.u_ss) (A = dF/dx of the estimators' Radau step, C = dh/dx),
    Q [state unit^2] and R [sensor unit^2] as the EKF's; inf everywhere if the discrete Riccati equation has no
    stabilizing solution (a mode on or outside the unit circle that the sensors do not see)."""
    m = SampledModel(problem, sensors)
    _, A = m.predict(problem.x_ss, problem.u_ss)
    _, C = m.output(problem.x_ss, problem.u_ss)
    try:
        P = scipy.linalg.solve_discrete_are(A.T, C.T, Q, R)  # the prior covariance P^- of the filter's steady state
    except (np.linalg.LinAlgError, ValueError):
        return np.full(m.nx, np.inf)
    G = C @ P
    posterior = P - G.T @ np.linalg.solve(G @ C.T + R, G)
    return np.sqrt(np.clip(np.diag(posterior), 0.0, None))

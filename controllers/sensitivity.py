"""NLP sensitivity dw/dx_k of a solved CollocationOCP from IPOPT's barrier KKT system at its final iterate.

The advanced-step controller (controllers.advanced_step) solves the OCP at a predicted state and corrects
the first input with this sensitivity when the measurement arrives (Zavala & Biegler 2009; docs/advanced_step.md).
The system is the one IPOPT's last Newton step factorized, with the bound terms of the barrier kept:

    [ H + Sigma_w   (R J)^T ] [dw]     [ d(grad_w L)/dx_k ]
    [ R J           -I_s    ] [t ] = - [ R dg/dx_k        ] dx_k,     dlam = R t

H: Hessian of L = f + lam_g'g; Sigma_w = z_L/(w - l) + z_U/(u - w) per bounded variable; an inequality row
(with slack s) has R = sqrt(Sigma_g), Sigma_g = z_L/(g - lbg) + z_U/(ubg - g), and -1 on the diagonal; an
equality row R = 1 and 0. The matrix is symmetric, so one factorization serves forward and adjoint solves.
A fixed-active-set system instead (multipliers thresholded) is degenerate on the flat economic optima and was
measured to make the update worse than none (docs/notes/advanced_step.md). The linear solver is MKL PARDISO
when pypardiso is installed (`pip install empc-cosim[pardiso]`), else scipy's SuperLU: 0.078 of SuperLU's time on
the train's 20,640-row system at N = 10 (`benchmarks/kkt_solvers.py`); casadi's MUMPS Linsol returns wrong
solutions on it without an error (relative residual 3e11).
"""
from __future__ import annotations

import ctypes
import glob
import os
import sys
import time
import weakref
from typing import Callable

import casadi as ca
import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import splu

try:
    import pypardiso
except ImportError:  # the optional extra [pardiso]; SuperLU works everywhere, ten times slower on the train
    pypardiso = None

from controllers.ocp import CollocationOCP, Iterate
from cosim.errors import ControllerError

BOUND_RELAX = 1e-8     # IPOPT's bound_relax_factor: its bounds sit this far (relative) outside the given ones
RESIDUAL_TOL = 1e-8    # largest accepted ||M d - b|| / ||b|| of a solve, after iterative refinement
REFINEMENT_STEPS = 4  # at most; a step after the first only while the residual fails RESIDUAL_TOL and still falls
LINEAR_SOLVER = "pardiso" if pypardiso is not None else "superlu"
Solve = Callable[[np.ndarray], np.ndarray]


def _pardiso_solver() -> "pypardiso.PyPardisoSolver":
    """A PARDISO solver for real unsymmetric M (pivoting of its own). Without PYPARDISO_MKL_RT, pypardiso searches
    all of sys.prefix for MKL at every solver (0.55 s CPU, 4.5 s wall at load 8, docs/notes/solver-levers.md):
    the library next to the interpreter, where pip puts it, is named once instead."""
    if "PYPARDISO_MKL_RT" not in os.environ:
        for path in sorted(glob.glob(f"{sys.prefix}/[Ll]ib/*mkl_rt*"), key=len):
            try:
                ctypes.CDLL(path)
            except OSError:
                continue
            os.environ["PYPARDISO_MKL_RT"] = path
            break
    return pypardiso.PyPardisoSolver(mtype=11)


def factorize_sparse(M: sp.csc_matrix, owner: object) -> Solve:
    """The solve b -> M^-1 b of one LU factorization of M by LINEAR_SOLVER; its memory is freed with `owner`.

    Raises ControllerError when M is singular.
    """
    try:
        if pypardiso is None:
            lu = splu(M)
            return lu.solve
        solver, A = _pardiso_solver(), M.tocsr()
        solver.factorize(A)
        weakref.finalize(owner, solver.free_memory, True)
        return lambda b: solver.solve(A, b)
    except (RuntimeError, ValueError) as e:  # SuperLU: exactly singular; PARDISO: empty rows or a failed phase
        raise ControllerError(f"BarrierKKT: the KKT matrix ({M.shape[0]} rows) cannot be factorized: {e}") from None


def refined_solve(solve: Solve, M: sp.spmatrix, b: np.ndarray, owner: str) -> np.ndarray:
    """M d = b by `solve` (a factorization of M) and iterative refinement until the residual meets RESIDUAL_TOL;
    ControllerError naming `owner` when it does not within REFINEMENT_STEPS or stops falling. A pivot that the
    factorization perturbed costs a step more, not a fallback; a system that passes after one step is solved as before."""
    d, scale, last = solve(b), max(np.linalg.norm(b), 1e-300), np.inf
    for _ in range(REFINEMENT_STEPS):
        d = d + solve(b - M @ d)
        rel = np.linalg.norm(b - M @ d) / scale
        if rel <= RESIDUAL_TOL or not rel < last:  # passed, stagnated, or not finite
            break
        last = rel
    if not rel <= RESIDUAL_TOL:
        raise ControllerError(f"{owner}: KKT solve residual {rel:.1e} exceeds {RESIDUAL_TOL:g} after iterative "
                              f"refinement (ill-conditioned system)")
    return d


def _csc(dm: ca.DM) -> sp.csc_matrix:
    """A casadi sparse matrix as scipy CSC (casadi stores column-compressed too)."""
    s = dm.sparsity()
    return sp.csc_matrix((np.asarray(dm.nonzeros(), dtype=float), s.row(), s.colind()), shape=dm.shape)


class BarrierKKT:
    """The derivative functions of the KKT system of one OCP, built once; `factorize` at each solution.

    Uses the warm IPOPT instance's Hessian of the Lagrangian and the OCP's constraint Jacobian, plus the
    cross derivatives with respect to x_k (the only parameters the sensitivity is taken for).
    """

    def __init__(self, ocp: CollocationOCP) -> None:
        if not ocp.solver.has_function("nlp_hess_l"):
            raise ControllerError("BarrierKKT: the OCP has no exact Hessian (a quasi-Newton approximation is in "
                                  "use), so its KKT sensitivity is not available")
        self.ocp = ocp
        self._hess = ocp.solver.get_function("nlp_hess_l")
        self._jac = ocp.solver.get_function("nlp_jac_g")
        tr = ocp.transcription
        lam_g = type(tr.w).sym("lam_g", ocp.n_g)
        lagrangian = tr.f + ca.dot(lam_g, tr.g)
        self._cross = ca.Function("kkt_cross", [tr.w, tr.p, lam_g],
                                  [ca.jacobian(ca.gradient(lagrangian, tr.w), tr.x_k), ca.jacobian(tr.g, tr.x_k)])
        _, _, lbg, ubg = ocp.bounds()
        self._eq = lbg == ubg

    def factorize(self, it: Iterate, p: np.ndarray, ubg: np.ndarray | None = None) -> "KKTFactorization":
        """LU of the barrier KKT matrix at the primal-dual point `it` with NLP parameters p.

        `ubg`: the constraint upper bounds of the solve (the k = 0 solve lifts (11g) to +inf).
        """
        t0 = time.perf_counter()
        ocp = self.ocp
        lbw, ubw, lbg, ubg0 = ocp.bounds()
        ubg = ubg0 if ubg is None else ubg
        H = _csc(self._hess(it.w, p, 1.0, it.lam_g))
        H = H + sp.triu(H, 1).T                      # casadi returns the upper triangle
        g, J = self._jac(it.w, p)
        g, J = np.asarray(g).ravel(), _csc(J)
        Lx, gx = (_csc(m) for m in self._cross(it.w, p, it.lam_g))
        sigma_w = _barrier_weights(it.w, lbw, ubw, it.lam_x)
        # an inequality row's multiplier step is dlam = sqrt(sigma_g) t: the system stays symmetric and its rows of
        # zero weight (inactive, sigma_g = 0) read -t = 0 instead of carrying 1/sigma_g
        root = sp.diags(np.where(self._eq, 1.0, np.sqrt(_barrier_weights(g, lbg, ubg, it.lam_g))))
        SJ = root @ J
        M = sp.bmat([[H + sp.diags(sigma_w), SJ.T], [SJ, -sp.diags((~self._eq).astype(float))]], format="csc")
        N = sp.vstack([Lx, root @ gx], format="csc")
        return KKTFactorization(M, N, ocp.n_w, t0)


def _barrier_weights(v: np.ndarray, lo: np.ndarray, hi: np.ndarray, lam: np.ndarray) -> np.ndarray:
    """z_L/s_L + z_U/s_U from casadi's net multiplier (negative: lower bound, positive: upper), s the distance to
    IPOPT's relaxed bound (BOUND_RELAX outside the given one), as in the system its last step factorized.

    Exact at IPOPT's own final iterate (honor_original_bounds "no", as AdvancedStepMPC solves); at an iterate
    projected onto the given bounds, the distance of a projected entry is taken as the relaxation itself.
    """
    z_lo, z_hi = np.maximum(-lam, 0.0), np.maximum(lam, 0.0)
    out = np.zeros_like(v)
    for z, dist, bound in ((z_lo, v - lo, lo), (z_hi, hi - v, hi)):
        finite = np.isfinite(bound) & (z > 0)
        relax = BOUND_RELAX * np.maximum(1.0, np.abs(bound[finite]))
        out[finite] += z[finite] / (np.maximum(dist[finite], 0.0) + relax)
    return out


class KKTFactorization:
    """One factorized KKT system M (symmetric), with N = the right-hand side per unit dx_k: forward sensitivities
    for a given dx_k, and gains of chosen variables by adjoint solves. factor_time: assembly and factorization [s]."""

    def __init__(self, M: sp.csc_matrix, N: sp.csc_matrix, n_w: int, t_start: float) -> None:
        self.M, self.N, self.n_w = M, N, n_w
        self._lu = factorize_sparse(M, self)
        self.factor_time = time.perf_counter() - t_start

    def _solve(self, b: np.ndarray) -> np.ndarray:
        """M d = b by the factorization, refined (`refined_solve`)."""
        return refined_solve(self._lu, self.M, b, "BarrierKKT")

    def dw(self, dx: np.ndarray) -> np.ndarray:
        """First-order change of the primal solution w for a change dx of x_k (one forward solve)."""
        return self._solve(-(self.N @ np.asarray(dx, dtype=float)))[: self.n_w]

    def gain(self, rows: np.ndarray) -> np.ndarray:
        """d w[rows] / d x_k as a (len(rows), nx) matrix by len(rows) adjoint solves: -Y' N with M Y = E (M = M')."""
        rows = np.asarray(rows).ravel()
        E = np.zeros((self.M.shape[0], rows.size))
        E[rows, np.arange(rows.size)] = 1.0
        return -np.asarray((self.N.T @ self._solve(E)).T)

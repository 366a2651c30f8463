"""Linear solvers on the barrier KKT system of the advanced-step sensitivity, on the same matrix in one run.

    python benchmarks/kkt_solvers.py [--N 10] [--formulation "eMPC-reg 100%"]

Builds the train's OCP at horizon N, solves it from the paper's x0 blended with the steady state, assembles the
symmetric KKT system of controllers.sensitivity and times each available solver's factorization and solve,
with the relative residual of a random right-hand side: scipy SuperLU (COLAMD and MMD on A+A'), PARDISO
(pypardiso, when installed), UMFPACK (cvxopt, when installed) and casadi's Linsol MUMPS. The ratio is against
SuperLU, the dependency-free default.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from typing import Callable

import casadi as ca
import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import splu

from controllers import distillation as D
from controllers.ocp import CollocationOCP
from controllers.sensitivity import BarrierKKT
from fmus import distillation as dist


def superlu(spec: str) -> Callable:
    def factor(M: sp.csc_matrix):
        return splu(M, permc_spec=spec).solve
    return factor


def pardiso(M: sp.csc_matrix):
    import pypardiso
    solver, A = pypardiso.PyPardisoSolver(mtype=11), M.tocsr()
    solver.factorize(A)
    return lambda b: solver.solve(A, b)


def umfpack(M: sp.csc_matrix):
    import cvxopt
    import cvxopt.umfpack as um
    C = M.tocoo()
    A = cvxopt.spmatrix(C.data.tolist(), C.row.tolist(), C.col.tolist(), size=M.shape)
    numeric = um.numeric(A, um.symbolic(A))

    def solve(b):
        x = cvxopt.matrix(b)
        um.solve(A, numeric, x)
        return np.array(x).ravel()
    return solve


def casadi_mumps(M: sp.csc_matrix):
    Mc = sp.csc_matrix(M)
    Mc.sort_indices()
    A = ca.DM(ca.Sparsity(*Mc.shape, Mc.indptr.tolist(), Mc.indices.tolist()), Mc.data.tolist())
    ls = ca.Linsol("kkt", "mumps", A.sparsity())
    ls.sfact(A)
    ls.nfact(A)
    return lambda b: np.asarray(ls.solve(A, ca.DM(b))).ravel()


SOLVERS = {"superlu COLAMD": superlu("COLAMD"), "superlu MMD_AT_PLUS_A": superlu("MMD_AT_PLUS_A"),
           "pardiso": pardiso, "umfpack": umfpack, "casadi mumps": casadi_mumps}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--N", type=int, default=10, help="horizon in elements (default 10; Table 4 uses 25)")
    parser.add_argument("--formulation", default="eMPC-reg 100%", help="a Table 4 row that solves cold")
    args = parser.parse_args(argv)
    form = next((f for f in D.table4_formulations() if f.name == args.formulation), None)
    if form is None:
        parser.error(f"--formulation {args.formulation!r}; valid: {', '.join(f.name for f in D.table4_formulations())}")
    ocp = CollocationOCP(D.problem(N=args.N, solver=D.solver_options(form, 1800.0)), form)
    x0 = D.X_SS + 0.3 * (dist.initial_state() - D.X_SS)
    outcome, plan = ocp.solve(x0, ocp.cold_guess(x0), None, cold=True)
    if not outcome.success:
        raise SystemExit(f"the NLP did not converge ({outcome.status})")
    kkt = BarrierKKT(ocp).factorize(plan.iterate, ocp.params(x0, None), ocp.upper_g(None))
    M = kkt.M
    b = np.random.default_rng(0).standard_normal(M.shape[0])
    rows = {"N": args.N, "rows": M.shape[0], "nnz": int(M.nnz), "solvers": {}}
    print(f"KKT system: {M.shape[0]} rows, {M.nnz} nonzeros ({form.name}, N = {args.N})")
    for name, factor in SOLVERS.items():
        try:
            t0 = time.perf_counter()
            solve = factor(M)
            t1 = time.perf_counter()
            x = solve(b)
            t2 = time.perf_counter()
        except ImportError:
            print(f"{name:<24} not installed")
            continue
        residual = float(np.linalg.norm(M @ x - b) / np.linalg.norm(b))
        rows["solvers"][name] = {"factor_s": t1 - t0, "solve_s": t2 - t1, "residual": residual}
        print(f"{name:<24} factor {t1 - t0:8.3f} s  solve {t2 - t1:7.4f} s  residual {residual:.1e}", flush=True)
    base = rows["solvers"]["superlu COLAMD"]["factor_s"]
    for name, r in rows["solvers"].items():
        print(f"{name:<24} factorization time / SuperLU COLAMD: {r['factor_s'] / base:.3f}")
    print(json.dumps(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())

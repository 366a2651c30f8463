"""Radau IIA collocation on one finite element: the coefficients, the element equations and an exact step.

The OCP (`controllers.ocp`) and the paper's own plant (`cosim.plants.collocation`) share this code, so
the plant advances exactly the discrete model the controller predicts with (docs/models.md, CSTR plants).
"""
from __future__ import annotations

import casadi as ca
import numpy as np

ROOT_TOL = 1e-12  # Newton tolerance of the exact collocation step (residual inf-norm)


def symbol_type(f: ca.Function) -> type:
    """SX for a pure-expression Function (fast, expandable), MX when it calls external code (an FMU)."""
    return ca.SX if f.is_a("SXFunction") else ca.MX


def collocation_matrix(degree: int = 3) -> np.ndarray:
    """C[j, r] = l_j'(tau_r) for the Lagrange basis on (0, tau_1..tau_d): the collocation derivative matrix.

    Points from `casadi.collocation_points(degree, 'radau')`; Radau's last point is the element end.
    """
    tau = np.array([0.0, *ca.collocation_points(degree, "radau")])
    if abs(tau[-1] - 1.0) > 1e-12:
        raise ValueError(f"Radau points must end at 1, got {tau[-1]!r}")
    C = np.zeros((degree + 1, degree))
    for j in range(degree + 1):
        basis = np.poly1d([1.0])
        for r in range(degree + 1):
            if r != j:
                basis *= np.poly1d([1.0, -tau[r]]) / (tau[j] - tau[r])
        C[j, :] = np.polyder(basis)(tau[1:])
    return C


def element_residual(ode: ca.Function, h: float, degree: int = 3) -> ca.Function:
    """Function (z0, Zc, v, p) -> collocation residual (nx*degree); Zc: states at the points, column-stacked.

    h is the element length in the model's time unit; the state at the element end is the last column
    of Zc because the last Radau point is tau = 1.
    """
    nx, nu, npar = ode.size1_in(0), ode.size1_in(1), ode.size1_in(2)
    C = collocation_matrix(degree)
    kind = symbol_type(ode)
    sym = kind.sym
    z0, v, p = sym("z0", nx), sym("v", nu), sym("p", npar)
    Zc_vec = sym("Zc", nx * degree)  # a plain symbol: an MX Function input must not be an expression
    Zc = ca.reshape(Zc_vec, nx, degree)
    Z = ca.horzcat(z0, Zc)
    res = [ca.mtimes(Z, C[:, r]) - h * ode(Zc[:, r], v, p) for r in range(degree)]
    # MX (a model calling an FmuFunction): inline this Function into its callers; nested around an
    # FmuFunction, its Jacobian was measured wrong in casadi 3.8.2 (off-diagonal blocks off by h*df/dx)
    opts = {"always_inline": True} if kind is ca.MX else {}
    return ca.Function("radau_residual", [z0, Zc_vec, v, p], [ca.vertcat(*res)],
                       ["z0", "Zc", "v", "p"], ["res"], opts)


def radau_step(ode: ca.Function, h: float, degree: int = 3) -> ca.Function:
    """Function (x, u, p) -> (x_next, Zc): one element solved exactly by Newton's method (tolerance 1e-12).

    The initial guess is x at every point; inputs are held over the element (ZOH).
    """
    nx, nu, npar = ode.size1_in(0), ode.size1_in(1), ode.size1_in(2)
    res = element_residual(ode, h, degree)
    sym = symbol_type(ode).sym
    Zc, x, u, p = (sym(n, k) for n, k in (("Zc", nx * degree), ("x", nx), ("u", nu), ("p", npar)))
    G = ca.Function("G", [Zc, ca.vertcat(x, u, p)], [res(x, Zc, u, p)])
    solve = ca.rootfinder("radau_newton", "newton", G, {"abstol": ROOT_TOL, "max_iter": 50,
                                                           "error_on_fail": True})
    xs, us, ps = ca.MX.sym("x", nx), ca.MX.sym("u", nu), ca.MX.sym("p", npar)
    Zs = solve(ca.repmat(xs, degree, 1), ca.vertcat(xs, us, ps))
    return ca.Function("radau_step", [xs, us, ps], [Zs[-nx:], Zs], ["x", "u", "p"], ["x_next", "Zc"])

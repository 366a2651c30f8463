"""Problem data of the CSTR study (Griffith, Zavala, Biegler 2017, Sec. 6.1); plant, noise, KPI: scenarios.cstr_common.

Costs and settings as docs/models.md (CSTR) gives them: Ltr (30) with the Gershgorin weights as they stand,
rho = 1e4 and no IPOPT scaling, h = 1 min, N = 100, x0 = (0.1, 1).
"""
from __future__ import annotations

import casadi as ca
import numpy as np

from controllers import formulations as F
from controllers.ocp import OCPProblem, SolverOptions
from fmus import cstr

X0 = np.array([0.1, 1.0])           # initial state (cA, cB) [mol/L] of the closed loops (Sec. 6.1)
X_SS = np.array([0.5, 0.5])         # steady state (cA*, cB*) [mol/L]: the optimum of (6), Sec. 6.1
U_SS = np.array([12.0])             # steady flow q* [L/min] of (6)
LSS = -6.0                          # Lss = Lec(x_ss, u_ss) of (29), the offset of Tables 1-2
H = 1.0                             # element length = sample time [min]
N = 100                             # horizon [elements]
DELTAS = (0.99, 0.9, 0.7, 0.5, 0.3, 0.1, 0.01)
OMEGAS = (1.0, 0.75, 0.5, 0.25)


def Lec(x: ca.SX, u: ca.SX) -> ca.SX:
    """Economic stage cost (29): -q (2 cB - 1/2), the negative profit rate."""
    return -u[0] * (2 * x[1] - 0.5)


def Ltr(x: ca.SX, u: ca.SX) -> ca.SX:
    """Tracking stage cost (30): the Gershgorin weights (1.01, 0.01, 1.01) as they stand (docs/models.md).

    No factor 1/2: with it the eMPC-reg rows miss the paper by 0.36 to 2.0.
    """
    return 1.01 * (x[0] - X_SS[0]) ** 2 + 0.01 * (x[1] - X_SS[1]) ** 2 + 1.01 * (u[0] - U_SS[0]) ** 2


def problem(N: int = N, **overrides) -> OCPProblem:
    """The CSTR OCP: 10 <= q <= 20 hard, 0.45 <= cB <= 1 soft at every collocation point, rho = 1e4.

    Softening at every Radau point (docs/models.md) puts the eMPC-sc rows within 0.040 of the paper; at the
    element ends only they are within 0.047. `overrides` replace any OCPProblem field (solver, rho, ...).
    """
    data = dict(model=cstr.definition(), h=H, N=N, x_ss=X_SS, u_ss=U_SS, Lec=Lec, Ltr=Ltr,
                u_lb=np.array([10.0]), u_ub=np.array([20.0]),
                x_lb=np.array([-np.inf, 0.45]), x_ub=np.array([np.inf, 1.0]),
                soft_bounds_at="collocation", rho=1e4, solver=SolverOptions())
    data.update(overrides)
    return OCPProblem(**data)


def table2_formulations() -> list[F.Formulation]:
    """The rows of Table 2 in the paper's order: tracking, eMPC-reg 100..25 %, eMPC-sc, economic."""
    return [F.tracking(), *(F.regularized(w) for w in OMEGAS), *(F.stabilizing(d) for d in DELTAS),
            F.economic()]

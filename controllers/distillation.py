"""Problem data of the distillation study (Griffith, Zavala, Biegler 2017, Sec. 6.2); Table 4: distillation_study.

As docs/models.md (distillation) describes: the controller manipulates the 8 flows with F, zA, zB held nominal;
Lec uses the nominal F; three Ltr: unit-weight quadratic for tracking (3), the 979 weights of the
regularization (8) on states, inputs and the algebraic y, V, L, y_num, y_den, and the smoothed 1-norm of
(10)/(11g) with B2 - B2ref (the authors' code has B2 - B1ref).
Those two are the code's unit weights; ltr="gershgorin" gives both the paper's x'Qx + u'Ru instead, with the
regularization weights of the states and inputs on diag(Q, R) (docs/results/distillation.md, Ltr weights).
Bounds: 0 <= LT, VB <= 10 and D, B >= 0 hard (11e); x >= 0, 0.25 <= M <= 0.75 and the three purities >= 0.95
soft (11d) at the element ends z_1..z_N. The authors penalize z_0..z_{N-1}: z_0 is the measured state (a
constant) and z_N, left to their terminal condition, is driven to x_ss by (11f), where the bounds hold.
Hard D, B >= 0 equal the authors' soft ones whenever the l1 penalty is exact (multiplier < rho = 1e4) and keep
the FMU plant's flows physical. Model as the paper describes it: LT1[f] in every element (docs/models.md).
Endpoint (11f) as the authors' termeps row, i.e. the penalty rho ||z_N - x_ss||^2 (docs/models.md), not L1
slacks: 246 states cannot be steered exactly onto x_ss by 8 inputs, so L1 endpoint multipliers sit at +-rho
and every shifted warm start begins far from dual feasibility (measured: docs/notes/solver.md). The first solve
starts on the line from x_0 to x_ss (simulating u_ss from x_0 overflows the drums).
"""
from __future__ import annotations

from dataclasses import replace
from typing import Callable, Literal, get_args

import casadi as ca
import numpy as np

from controllers import formulations as Fm
from controllers.continuation import ContinuationStep, continuation
from controllers.ocp import Iterate, OCPProblem, SolverOptions
from controllers.steady_state import SteadyState, solve_steady_state
from fmus import distillation as dist
from fmus.model import ModelDefinition

H = 1.0                      # element length = sample time [min]
N = 25                       # horizon [elements]
LSS = -0.2235483             # Lec at the reference steady state, the optimum of (6) (paper: -0.223)
SMT = 0.01                   # smoothing of |a| in the Ltr of (11g): sqrt(a^2 + smt^2) - smt
RHO = 1e4
NOMINAL = {"F": 1.41, "zA": 0.4, "zB": 0.2}  # held inputs of the controller model (kmol/min, 1, 1)
DELTAS = (0.99, 0.9, 0.7, 0.5, 0.3, 0.1, 0.01)
OMEGAS = (1.0, 0.75, 0.5, 0.25)
CONTINUATION = (1.0, 0.3, 0.1, 0.03)  # eMPC-reg weights on the way to the economic first solve (docs/notes/solver.md)
WeightMapping = Literal["literal", "semantic"]
LtrWeights = Literal["unit", "gershgorin"]
LTR_WEIGHTS: tuple[str, ...] = get_args(LtrWeights)

_REF = dist.reference_steady_state()
X_SS, U_SS = _REF["x"], _REF["u"]  # the published steady state: the optimum of (6), as steady_state() finds it


def controller_model() -> ModelDefinition:
    """The train with the 8 flows as inputs; F, zA, zB held at their nominal values (parameters F, zA, zB, qF)."""
    return dist.definition().with_parameters(NOMINAL)


def Lec(x: ca.SX, u: ca.SX) -> ca.SX:
    """The controller's economic stage cost: Lec of Sec. 6.2 (after (38); fmus.distillation.Lec, whose prices
    it is) on the 8 flows u at the nominal feed F = 1.41, which the controller does not see move (docs/models.md)."""
    return dist.Lec(u, NOMINAL["F"])


def steady_state() -> SteadyState:
    """Problem (6) for the train: Lec, the paper's bounds and purities, nominal F and zF, end-stage holdups fixed.

    Started from the reference steady state; the optimum is unique (a flat start reaches the same point).
    """
    ref = dist.reference_steady_state()
    return solve_steady_state(dist.definition(), dist.economic_stage_cost, **dist.bounds(),  # (6a)-(6c)
                              fixed=dist.steady_state_fixed(),
                              x_guess=ref["x"], u_guess=np.concatenate([ref["u"], ref["d"]]))


def purities(x: ca.SX) -> ca.SX:
    """c(x) = (xD1_A, xD2_B, xB2_C) = (x1A[41], x2B[41], 1 - x2A[1] - x2B[1]), each >= 0.95 (soft)."""
    i = dist.state_index
    return ca.vertcat(x[i("col1", "xA", 41)], x[i("col2", "xB", 41)],
                      1 - x[i("col2", "xA", 1)] - x[i("col2", "xB", 1)])


def tracking_cost(x: ca.SX, u: ca.SX) -> ca.SX:
    """Ltr of the tracking row (3): unit-weight squares of the 246 states and 8 inputs (docs/models.md)."""
    return ca.sumsqr(x - X_SS) + ca.sumsqr(u - U_SS)


def descent_cost(x: ca.SX, u: ca.SX) -> ca.SX:
    """Ltr of (10)/(11g): sum of phi(a) = sqrt(a^2 + smt^2) - smt over the 246 states and 8 inputs.

    Unit weights as in the authors' code; B2 - B2ref where their code has B2 - B1ref (docs/models.md).
    """
    a = ca.vertcat(x - X_SS, u - U_SS)
    return ca.sum1(ca.sqrt(a ** 2 + SMT ** 2) - SMT)


def gershgorin_cost(mapping: WeightMapping = "literal") -> ca.Function:
    """The paper's Ltr = (x - x_ss)'Q(x - x_ss) + (u - u_ss)'R(u - u_ss), diag(Q, R) the Gershgorin weights.

    Sec. 6.2: "these weights are on the diagonals of matrices Q and R"; they are the regularization weights
    of the 246 states and 8 inputs (the algebraic quantities of (8) have no place in Q, R).
    """
    w = regularization_weights(mapping)
    q = np.concatenate([w[n] for n in ("x1A", "x1B", "M1", "x2A", "x2B", "M2")])  # the order of the states
    r = np.concatenate([w[n] for n in dist.MANIPULATED])
    x, u = ca.SX.sym("x", dist.N_STATES), ca.SX.sym("u", len(dist.MANIPULATED))
    Ltr = ca.dot(ca.DM(q), (x - X_SS) ** 2) + ca.dot(ca.DM(r), (u - U_SS) ** 2)
    return ca.Function("Ltr_gershgorin", [x, u], [Ltr])


def algebraic(x: ca.SX, u: ca.SX) -> dict[str, ca.SX]:
    """The regularized quantities of each column c = 1, 2 (docs/models.md), by name with the column suffix.

    x{c}A, x{c}B, M{c} (41); y{c}A, y{c}B, ynum{c}A, ynum{c}B, yden{c} (stages 1..40); V{c} (1..40); L{c} (2..41).
    """
    out = {}
    blocks = [x[k * dist.NT:(k + 1) * dist.NT] for k in range(6)]
    for c, (xA, xB, M) in enumerate((blocks[:3], blocks[3:]), start=1):
        LT, VB = u[4 * (c - 1)], u[4 * (c - 1) + 1]
        xa, xb = xA[:dist.NT - 1], xB[:dist.NT - 1]
        ynA, ynB = dist.ALPHA_A * xa, dist.ALPHA_B * xb
        yden = 1 + (dist.ALPHA_A - 1) * xa + (dist.ALPHA_B - 1) * xb                     # (31b)
        over = M[1:dist.NT - 1] - dist.MUW                                                 # (33a-b)
        K = np.where(np.arange(2, dist.NT) <= dist.NF, dist.KBF, dist.KUF)
        weir = K * ((over + ca.sqrt(over ** 2 + dist.WEIR_EPS)) / 2) ** 1.5
        out.update({f"x{c}A": xA, f"x{c}B": xB, f"M{c}": M, f"y{c}A": ynA / yden, f"y{c}B": ynB / yden,
                    f"ynum{c}A": ynA, f"ynum{c}B": ynB, f"yden{c}": yden,
                    f"V{c}": ca.repmat(VB, dist.NT - 1, 1),  # qF = 1 (col. 1) and liquid feed (col. 2): V = VB
                    f"L{c}": ca.vertcat(weir, LT)})                                        # (33c): L_NT = LT
    return out


def _semantic(w: np.ndarray) -> dict[str, np.ndarray]:
    """Mapping (b): newd.dat in the order column2_dynamic.dat reads the *_w (docs/models.md), pairs interleaved.

    Column 2 repeats column 1's layout 443 entries later; the end-stage holdups, VB, LT and TC come last.
    """
    out = {}
    for c, o in ((1, 0), (2, 443)):
        y, x = w[o + 2:o + 82].reshape(40, 2), w[o + 82:o + 164].reshape(41, 2)
        m_end = w[892:894] if c == 1 else w[936:938]  # M_w[1], M_w[41]
        out.update({f"y{c}A": y[:, 0], f"y{c}B": y[:, 1], f"x{c}A": x[:, 0], f"x{c}B": x[:, 1],
                    f"M{c}": np.r_[m_end[0], w[o + 164:o + 203], m_end[1]], f"V{c}": w[o + 203:o + 243],
                    f"L{c}": w[o + 243:o + 283], f"D{c}": w[o + 283:o + 284], f"B{c}": w[o + 284:o + 285]})
        num, den = w[o + 285:o + 365].reshape(40, 2), w[o + 365:o + 445].reshape(40, 2)
        out.update({f"ynum{c}A": num[:, 0], f"ynum{c}B": num[:, 1], f"yden{c}": den[:, 0] + den[:, 1]})
    out.update(VB1=w[889:890], VB2=w[890:891], LT1=w[891:892], LT2=w[935:936])
    assert not (w[894:935].any() or w[938:979].any())  # TC1_w, TC2_w: all zero, TC left out
    return out


def _literal(w: np.ndarray) -> dict[str, np.ndarray]:
    """Mapping (a): the index arithmetic of `double_col_dyn_devin.run` as executed (blocks; 567 used twice)."""
    def at(first: int, n: int) -> np.ndarray:  # n weights from the 1-based AMPL index `first`
        return w[first - 1:first - 1 + n]

    out = {"y1A": at(1, 40), "y1B": at(41, 40), "y2A": at(81, 40), "y2B": at(121, 40),
           "x1A": at(161, 41), "x1B": at(202, 41), "x2A": at(243, 41), "x2B": at(284, 41),
           "M1": at(325, 41), "M2": at(366, 41), "V1": at(407, 40), "V2": at(447, 40),
           "L1": at(488, 40), "L2": at(528, 40), "D1": at(567, 1), "B1": at(568, 1), "D2": at(569, 1),
           "B2": at(570, 1), "ynum1A": at(572, 40), "ynum1B": at(612, 40), "yden1": at(652, 40) + at(692, 40),
           "ynum2A": at(732, 40), "ynum2B": at(772, 40), "yden2": at(812, 40) + at(852, 40),
           "VB1": at(893, 1), "VB2": at(894, 1), "LT1": at(895, 1), "LT2": at(896, 1)}
    assert not at(898, 82).any()  # TC1_w, TC2_w: all zero, TC left out
    return out


def regularization_weights(mapping: WeightMapping = "literal") -> dict[str, np.ndarray]:
    """The 979 weights of `newd.dat` by regularized quantity (names of `algebraic`, plus the 8 inputs).

    yden{c} carries the sum of the two weights the code puts on the same y_den (j = A, B). Parameters
    (F, qF, pV) are constants in (8) and are left out.
    """
    w = np.asarray(dist.data()["newd_weight_1to979"], dtype=float)
    if mapping == "literal":
        return _literal(w)
    if mapping == "semantic":
        return _semantic(w)
    raise ValueError(f"regularization mapping {mapping!r}; valid: 'literal' (a), 'semantic' (b)")


def regularization(mapping: WeightMapping = "literal") -> Fm.StageCost:
    """The stage cost of eMPC-reg (8): sum of weight * (q(x, u) - q_ss)^2 over the regularized quantities q."""
    weights = regularization_weights(mapping)
    x, u = ca.SX.sym("x", dist.N_STATES), ca.SX.sym("u", len(dist.MANIPULATED))
    q = {**algebraic(x, u), **{n: u[i] for i, n in enumerate(dist.MANIPULATED)}}
    q_ss = ca.Function("q_ss", [x, u], list(q.values()))(X_SS, U_SS)
    R = sum(ca.dot(ca.DM(weights[n]), (q[n] - qs) ** 2) for n, qs in zip(q, q_ss))
    return ca.Function("Lreg", [x, u], [R])


def problem(N: int = N, **overrides) -> OCPProblem:
    """The distillation OCP (11): h = 1 min, rho = 1e4, soft bounds at the element ends (module docstring).

    `overrides` replace any OCPProblem field (solver, N, ...); Ltr is the descent cost of (11g).
    """
    inf = np.inf
    u_ub = np.array([10.0 if n[:2] in ("LT", "VB") else inf for n in dist.MANIPULATED])  # D, B: only >= 0
    is_M = np.array([name.split(".")[1].startswith("M") for name in dist.definition().state_names])
    data = dict(model=controller_model(), h=H, N=N, x_ss=X_SS, u_ss=U_SS, Lec=Lec, Ltr=descent_cost,
                u_lb=np.zeros(len(u_ub)), u_ub=u_ub,
                x_lb=np.where(is_M, dist.MUW, 0.0), x_ub=np.where(is_M, 0.75, inf),
                c=purities, c_lb=np.full(3, dist.PURITY_MIN), c_ub=np.full(3, inf),
                soft_bounds_at="boundaries", endpoint="quadratic",
                cold_start="interpolation", rho=RHO, solver=SolverOptions(tol=1e-6))
    data.update(overrides)
    return OCPProblem(**data)


def solver_options(formulation: Fm.Formulation, max_cpu_time: float = 1800.0) -> SolverOptions:
    """IPOPT settings of a Table 4 row, chosen by measurement (docs/notes/solver.md); tol 1e-6 as the authors'.

    Tracking and eMPC-reg: no NLP scaling and neg_curv_test_tol 1e-11 (half the time per iteration). Economic
    and eMPC-sc: the authors' own (gradient-based scaling, inertia-based Hessian correction), with which
    eMPC-sc's steps converge where the former stall, and warm solves under IPOPT's adaptive mu from mu 1e-6 with
    bound pushes 1e-6: 0.60-0.65 of the time per warm step of the monotone mu 1e-9 (docs/notes/solver.md).
    """
    if formulation.omega_tr == 0:
        return SolverOptions(tol=1e-6, max_cpu_time=max_cpu_time, nlp_scaling_method="gradient-based",
                             warm_mu_init=1e-6, warm_start_push=1e-6, extra={"mu_strategy": "adaptive"})
    return SolverOptions(tol=1e-6, max_cpu_time=max_cpu_time, extra={"neg_curv_test_tol": 1e-11})


def first_solve_options(max_cpu_time: float = 1800.0) -> SolverOptions:
    """The economic solve that ends the continuation: Economic's settings with IPOPT's monotone mu from the
    default warm mu (1e-4). It starts from the omega = 0.03 plan, which is not near the economic optimum.
    """
    default = SolverOptions()
    return replace(solver_options(Fm.economic(), max_cpu_time), warm_mu_init=default.warm_mu_init,
                   warm_start_push=default.warm_start_push, extra={})


def ltr_costs(ltr: LtrWeights = "unit", mapping: WeightMapping = "literal") -> tuple[Fm.StageCost, Fm.StageCost]:
    """(Ltr of tracking (3), Ltr of (10)/(11g)): the code's unit weights, or the paper's Gershgorin x'Qx + u'Ru."""
    if ltr == "unit":
        return tracking_cost, descent_cost
    if ltr == "gershgorin":
        Ltr = gershgorin_cost(mapping)
        return Ltr, Ltr
    raise ValueError(f"Ltr weights {ltr!r}; valid: 'unit' (the authors' code), 'gershgorin' (the paper's text)")


def table4_formulations(mapping: WeightMapping = "literal", ltr: LtrWeights = "unit") -> list[Fm.Formulation]:
    """The rows of Table 4 in the paper's order, each with its own Ltr (module docstring)."""
    reg = regularization(mapping)
    tracking_ltr, descent_ltr = ltr_costs(ltr, mapping)
    return [Fm.tracking(tracking_ltr), *(Fm.regularized(w, reg) for w in OMEGAS),
            *(Fm.stabilizing(d, descent_ltr) for d in DELTAS), Fm.economic()]


def continuation_path(mapping: WeightMapping = "literal") -> list[Fm.Formulation]:
    """eMPC-reg with falling omega (CONTINUATION): the way to the first solve of Economic and eMPC-sc.

    From a cold start that NLP creeps without converging; each step of this path converges warm from the
    previous, and the economic NLP from the last with solver_options(economic) (docs/notes/solver.md).
    """
    reg = regularization(mapping)
    return [Fm.regularized(w, reg) for w in CONTINUATION]


def economic_first_solve(N: int = N, max_cpu_time: float = 1800.0, mapping: WeightMapping = "literal",
                         on_step: Callable[[ContinuationStep], None] | None = None
                         ) -> tuple[Iterate | None, list[ContinuationStep]]:
    """The pure economic NLP at the paper's x0 (the first solve of Economic and eMPC-sc), by continuation.

    The path with eMPC-reg's settings, the economic solve with first_solve_options; None when one fails.
    `on_step` sees each solve of the path as it finishes.
    """
    path = continuation_path(mapping)
    return continuation(problem(N=N, solver=solver_options(path[0], max_cpu_time)), path, Fm.economic(),
                        dist.initial_state(), first_solve_options(max_cpu_time), on_step)

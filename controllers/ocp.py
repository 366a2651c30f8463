"""The collocation OCP (11) behind every formulation: transcribed once (SX), solved by IPOPT at every step.

Transcription: N finite elements of length h, 3-point Radau collocation, piecewise-constant inputs with
hard bounds (11e), state bounds and bounds on functions c(x) of the state softened with L1 slacks (11d),
soft endpoint z_N = x_ss (11f: L1 slacks or a quadratic penalty), stage costs at the start of each element
L(z_i, v_i) (docs/models.md, shared transcription).
NLP parameters: the measured state x_k and, for eMPC-sc, V_{k-1} and Ltr(x_{k-1}, u_{k-1}) of (11g); (11g) is
dropped at k = 0 by an infinite bound.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Callable, Literal, Mapping, NamedTuple, Sequence, get_args

import casadi as ca
import numpy as np

from controllers.blas import pin_threads
from controllers.formulations import Formulation, StageCost
from controllers.radau import element_residual, radau_step, symbol_type
from cosim.errors import OptionError
from fmus.model import ModelDefinition

StateFunction = Callable[[ca.SX], ca.SX]     # c(x) -> column SX
Prediction = Literal["element", "integrator"]  # how `CollocationOCP.predict` advances the model one sample
PREDICTIONS: tuple[str, ...] = get_args(Prediction)
PREDICTION_TOL = 1e-10  # CVODES' absolute and relative tolerance of the "integrator" prediction
PREDICTION_POINTS = 4   # where the "integrator" trajectory is sampled: h/4, h/2, 3h/4, h
# CVODES steps allowed between two of those points: 18x the train's ~55 near its steady state, so that a prediction
# crawling through a stiff region (a drum near empty: 697 s for one sample measured) fails in seconds instead
PREDICTION_MAX_STEPS = 1000
# sees (w, f, g) of every IPOPT iterate; a true return asks IPOPT to stop there (status User_Requested_Stop)
IterationCallback = Callable[[np.ndarray, float, np.ndarray], "bool | None"]
SUCCESS = "Solve_Succeeded"
STOPPED = "User_Requested_Stop"  # an iteration callback ended the solve
ACCEPTABLE = "Solved_To_Acceptable_Level"


@dataclass(frozen=True)
class EarlyStop:
    """An honest early stop of a warm solve (docs/notes/solver-levers.md): IPOPT's acceptable termination once
    `iterations` consecutive iterates are feasible to `constr_viol` and change the objective by less than `rtol`.

    rtol: relative objective change per iteration (IPOPT's acceptable_obj_change_tol, scaled by max(1, |f|)).
    constr_viol: the largest constraint violation [model units] (acceptable_constr_viol_tol); the complementarity
    keeps IPOPT's acceptable default (1e-2), the dual infeasibility is not a criterion (the optimum is flat).
    The stopped iterate is a feasible plan, not an optimal one: its status stays Solved_To_Acceptable_Level.
    """

    rtol: float = 1e-4
    constr_viol: float = 1e-3
    iterations: int = 2

    def __post_init__(self) -> None:
        if not (self.rtol > 0 and self.constr_viol > 0) or isinstance(self.iterations, bool) \
                or not isinstance(self.iterations, int) or self.iterations < 1:
            raise OptionError(f"EarlyStop(rtol={self.rtol!r}, constr_viol={self.constr_viol!r}, "
                              f"iterations={self.iterations!r}): need rtol > 0, constr_viol > 0 and an integer "
                              f"iterations >= 1")

    def ipopt(self) -> dict:
        """The IPOPT options of this stop (added to the warm solve's)."""
        return {"acceptable_iter": self.iterations, "acceptable_obj_change_tol": self.rtol,
                "acceptable_constr_viol_tol": self.constr_viol, "acceptable_tol": 1e20}


@dataclass(frozen=True)
class SolverOptions:
    """IPOPT settings; the defaults are the measured ones (docs/models.md, CSTR settings).

    max_cpu_time: budget per solve [s]. A cold solve (k = 0) uses IPOPT's own starting point rules
    (mu_init 0.1); warm solves start from the shifted primal-dual solution with `warm_mu_init` and
    bound pushes `warm_start_push`. `accept_acceptable`: count Solved_To_Acceptable_Level as success
    (default False, because (11g) and the descent certificate are claimed for converged solves only).
    `early_stop`: an EarlyStop for the warm solves (None: every warm solve converges to `tol`); its acceptable
    iterates count as success.
    `hessian_shift`: delta >= 0 added to the diagonal of the warm solves' Lagrangian Hessian (a convexified
    Newton step: the KKT conditions and so the optimum are unchanged, IPOPT's inertia test passes more often).
    `extra`: further IPOPT options, passed verbatim to both solves (names without "ipopt.").
    """

    tol: float = 1e-8
    max_iter: int = 1000
    max_cpu_time: float = 60.0
    nlp_scaling_method: str = "none"
    warm_mu_init: float = 1e-4
    warm_start_push: float = 1e-6
    accept_acceptable: bool = False
    early_stop: EarlyStop | None = None
    hessian_shift: float = 0.0
    print_level: int = 0
    extra: Mapping[str, object] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.hessian_shift) and self.hessian_shift >= 0.0):
            raise OptionError(f"SolverOptions(hessian_shift={self.hessian_shift!r}): need a finite delta >= 0")

    def ipopt(self, warm: bool) -> dict:
        """IPOPT options of the cold (warm=False) or the warm-started solve."""
        opts = {"tol": self.tol, "max_iter": self.max_iter, "max_cpu_time": self.max_cpu_time,
                "nlp_scaling_method": self.nlp_scaling_method, "print_level": self.print_level, "sb": "yes",
                # IPOPT relaxes bounds by 1e-8 (relative); projecting its result back makes the applied
                # input and the slacks meet their bounds exactly
                "honor_original_bounds": "yes"}
        if warm:
            push = self.warm_start_push
            opts.update({"warm_start_init_point": "yes", "mu_init": self.warm_mu_init,
                         **{f"warm_start_{k}": push for k in ("bound_push", "bound_frac", "slack_bound_push",
                                                              "slack_bound_frac", "mult_bound_push")}})
            if self.early_stop is not None:
                opts.update(self.early_stop.ipopt())
        return {**opts, **self.extra}

    def accepts(self, status: str, warm: bool) -> bool:
        """Whether a solve that ended with IPOPT's `status` succeeded by this policy (acceptable iterates: with
        accept_acceptable, or a warm solve's early stop)."""
        return status == SUCCESS or (status == ACCEPTABLE and (self.accept_acceptable
                                                               or (warm and self.early_stop is not None)))

    def check(self) -> None:
        """Refuse option names and values IPOPT does not accept (OptionError naming them), by a one-variable solve.

        Without it a misspelt name fails only after the NLP is built, and a bad value at every step's solve,
        each of which would then apply the fallback input.
        """
        for warm in (False, True):
            opts = self.ipopt(warm)
            bad = _refused(opts)
            if bad is not None:
                culprits = [k for k in opts if _refused({k: opts[k]}) is not None] or sorted(opts)
                raise OptionError(f"SolverOptions: IPOPT refuses {', '.join(f'{k}={opts[k]!r}' for k in culprits)}"
                                  f" ({bad}); see IPOPT's option list for valid names and values")


def _refused(ipopt: dict) -> str | None:
    """Why IPOPT refuses these options on a one-variable NLP (an unknown name or an invalid value), or None."""
    x = ca.SX.sym("x")
    quiet = {**ipopt, "print_level": 0, "sb": "yes"}
    quiet.pop("output_file", None)  # the check must not overwrite the real solve's log
    try:
        solver = ca.nlpsol("option_check", "ipopt", {"x": x, "f": (x - 1) ** 2},
                           {"ipopt": quiet, "print_time": False, "error_on_fail": False})
    except RuntimeError as e:
        return str(e).strip().splitlines()[-1].split(": ", 1)[-1]
    solver(x0=0.0)
    status = solver.stats()["return_status"]
    return "an invalid value, or a solver library IPOPT cannot load" if status == "Invalid_Option" else None


def _shifted(hess_lag: ca.Function, delta: float) -> ca.Function:
    """`hess_lag` (upper triangle of the Lagrangian Hessian) plus delta on its diagonal; itself when delta = 0."""
    if delta == 0.0:
        return hess_lag
    args = [ca.MX.sym(hess_lag.name_in(i), hess_lag.sparsity_in(i)) for i in range(hess_lag.n_in())]
    H = hess_lag(*args)
    return ca.Function(hess_lag.name(), args, [H + delta * ca.DM.eye(H.size1())],
                       hess_lag.name_in(), hess_lag.name_out())


@dataclass(frozen=True)
class OCPProblem:
    """Declarative OCP data: model, horizon, costs, bounds, penalty and solver settings.

    h: element length = sample time, in the model's time unit. N: number of elements. x_ss, u_ss: the
    steady state of the endpoint constraint (11f) and of the tail of shifted guesses. Lec, Ltr: economic
    and tracking stage costs L(x, u) on SX. u_lb, u_ub: hard input bounds (11e). x_lb, x_ub: state bounds,
    softened with L1 slacks (11d), +-inf where absent. c, c_lb, c_ub: further soft constraints
    c_lb <= c(z) <= c_ub of (11d) on functions of the state (e.g. product purities), at the same points.
    soft_bounds_at: "collocation" (every Radau point) or "boundaries" (element ends z_1..z_N only).
    endpoint: (11f) as "l1" (slacks s_end >= |z_N - x_ss|, penalty rho) or "quadratic" (the penalty
    rho ||z_N - x_ss||^2, the authors' termeps row of the distillation code, docs/notes/solver.md).
    cold_start: the first solve's state guess (`CollocationOCP.cold_guess`).
    rho: penalty on every slack (11a). p: model parameters (p0).
    """

    model: ModelDefinition
    h: float
    N: int
    x_ss: np.ndarray
    u_ss: np.ndarray
    Lec: StageCost
    Ltr: StageCost
    u_lb: np.ndarray
    u_ub: np.ndarray
    x_lb: np.ndarray
    x_ub: np.ndarray
    soft_bounds_at: Literal["collocation", "boundaries"] = "collocation"
    endpoint: Literal["l1", "quadratic"] = "l1"
    cold_start: Literal["simulation", "interpolation"] = "simulation"
    rho: float = 1e4
    p: np.ndarray | None = None
    solver: SolverOptions = SolverOptions()
    c: StateFunction | None = None
    c_lb: np.ndarray = field(default_factory=lambda: np.zeros(0))
    c_ub: np.ndarray = field(default_factory=lambda: np.zeros(0))

    def __post_init__(self) -> None:
        nx, nu = len(self.model.states), len(self.model.inputs)
        for name, n in (("x_ss", nx), ("u_ss", nu), ("u_lb", nu), ("u_ub", nu), ("x_lb", nx), ("x_ub", nx)):
            value = np.asarray(getattr(self, name), dtype=float)
            if value.shape != (n,):
                raise OptionError(f"OCPProblem.{name}: shape {value.shape}, expected ({n},) for "
                                  f"model {self.model.name!r}")
            object.__setattr__(self, name, value)
        if not (self.h > 0 and self.N >= 1 and self.rho >= 0):
            raise OptionError(f"OCPProblem: need h > 0, N >= 1, rho >= 0; got h={self.h}, N={self.N}, "
                              f"rho={self.rho}")
        if self.soft_bounds_at not in ("collocation", "boundaries"):
            raise OptionError(f"OCPProblem.soft_bounds_at={self.soft_bounds_at!r}; valid: "
                              "'collocation', 'boundaries'")
        if self.endpoint not in ("l1", "quadratic"):
            raise OptionError(f"OCPProblem.endpoint={self.endpoint!r}; valid: 'l1', 'quadratic'")
        if self.cold_start not in ("simulation", "interpolation"):
            raise OptionError(f"OCPProblem.cold_start={self.cold_start!r}; valid: 'simulation', 'interpolation'")
        n_c = 0 if self.c is None else ca.vertcat(self.c(ca.SX.sym("x", nx))).numel()
        for name in ("c_lb", "c_ub"):
            value = np.asarray(getattr(self, name), dtype=float)
            if value.shape != (n_c,):
                raise OptionError(f"OCPProblem.{name}: shape {value.shape}, expected ({n_c},) = size of c(x)")
            object.__setattr__(self, name, value)
        if np.any(self.u_lb > self.u_ub) or np.any(self.x_lb > self.x_ub) or np.any(self.c_lb > self.c_ub):
            raise OptionError("OCPProblem: a lower bound exceeds its upper bound (u, x or c bounds)")
        p = self.model.p0 if self.p is None else np.asarray(self.p, dtype=float)
        if p.shape != (len(self.model.parameters),):
            raise OptionError(f"OCPProblem.p: shape {p.shape}, expected ({len(self.model.parameters)},)")
        object.__setattr__(self, "p", p)


@dataclass(frozen=True)
class Iterate:
    """A primal-dual point of the NLP: variables w, bound multipliers lam_x, constraint multipliers lam_g."""

    w: np.ndarray
    lam_x: np.ndarray
    lam_g: np.ndarray


@dataclass(frozen=True)
class Plan:
    """An iterate decoded: predictions, cost terms, slacks and the multiplier of (11g).

    x: states at the element boundaries (N+1, nx), x[0] = x_k; u: inputs (N, nu). objective: the NLP
    objective (11a) at this point; V = sum_i Ltr(z_i, v_i) (10), Lec_pred = sum_i Lec(z_i, v_i).
    S: slack of (11g) (0 without it); lambda_sc: its multiplier (nan). slack_end_max: the largest
    endpoint slack (l1) or ||z_N - x_ss||^2 (quadratic, the authors' termeps).
    """

    iterate: Iterate
    x: np.ndarray
    u: np.ndarray
    objective: float
    V: float
    Lec_pred: float
    S: float
    slack_state_max: float
    slack_end_max: float
    lambda_sc: float


class Transcription(NamedTuple):
    """The NLP's symbols: variables w, parameters p = (x_k, (11g) data), the x_k part, objective f, constraints g."""

    w: ca.SX | ca.MX
    p: ca.SX | ca.MX
    x_k: ca.SX | ca.MX
    f: ca.SX | ca.MX
    g: ca.SX | ca.MX


@dataclass(frozen=True)
class Outcome:
    """What IPOPT reported for one solve: status string, success by the policy, iterations, wall time [s], and
    the final iterate's primal infeasibility (largest violation of its constraint and variable bounds)."""

    status: str
    success: bool
    iterations: int
    solve_time: float
    primal_infeasibility: float = math.nan


class _Builder:
    """Accumulates variables and constraints with their bounds and a label per entry, in order."""

    def __init__(self, sym: type) -> None:
        self.sym = sym
        self.w, self.lbw, self.ubw, self.g, self.lbg, self.ubg = [], [], [], [], [], []
        self.w_labels: list[str] = []
        self.g_labels: list[str] = []

    def var(self, name: str, n: int, lb, ub, labels: Sequence[str]) -> ca.SX:
        v = self.sym.sym(name, n)
        self.w.append(v)
        self.lbw.append(np.broadcast_to(np.asarray(lb, float), (n,)))
        self.ubw.append(np.broadcast_to(np.asarray(ub, float), (n,)))
        assert len(labels) == n, f"{name}: {len(labels)} labels for {n} entries"
        self.w_labels += labels
        return v

    def con(self, expr: ca.SX, lb, ub, labels: Sequence[str]) -> None:
        n = expr.numel()
        self.g.append(expr)
        self.lbg.append(np.broadcast_to(np.asarray(lb, float), (n,)))
        self.ubg.append(np.broadcast_to(np.asarray(ub, float), (n,)))
        assert len(labels) == n, f"{len(labels)} labels for {n} rows"
        self.g_labels += labels

    @property
    def n_w(self) -> int:
        return sum(len(b) for b in self.lbw)

    @property
    def n_g(self) -> int:
        return sum(len(b) for b in self.lbg)


class _IterationObserver(ca.Callback):
    """IPOPT's iteration callback as a casadi Callback: hands (w, f, g) of every iterate to a Python callable,
    whose true return stops the solve."""

    def __init__(self, callback: IterationCallback, n_w: int, n_g: int) -> None:
        ca.Callback.__init__(self)
        self._callback, self._sizes = callback, {"x": n_w, "lam_x": n_w, "g": n_g, "lam_g": n_g, "f": 1}
        self.construct("iteration_observer", {})

    def get_n_in(self) -> int:
        return ca.nlpsol_n_out()

    def get_n_out(self) -> int:
        return 1

    def get_name_in(self, i: int) -> str:
        return ca.nlpsol_out(i)

    def get_name_out(self, i: int) -> str:
        return "ret"

    def get_sparsity_in(self, i: int) -> ca.Sparsity:
        n = self._sizes.get(ca.nlpsol_out(i), 0)
        return ca.Sparsity.dense(n) if n else ca.Sparsity(0, 0)

    def eval(self, arg: list) -> list:
        out = ca.nlpsol_out()
        stop = self._callback(np.asarray(arg[out.index("x")]).ravel().copy(), float(arg[out.index("f")]),
                              np.asarray(arg[out.index("g")]).ravel().copy())
        return [1 if stop else 0]


class CollocationOCP:
    """The NLP of one formulation, transcribed once; `solve` takes x_k, a guess and the (11g) data.

    Variables per element i: [v_i, Z_i (nx x d, column-stacked), slacks of the soft states and of c];
    then the endpoint slacks and, for eMPC-sc, S. Ltr: the formulation's own, else the problem's.
    Constraints per element: collocation, then soft bounds; then endpoint and (11g). Two IPOPT instances
    share the derivative functions: `cold_solver` (first solve) and `solver` (every warm-started solve). The
    Jacobian of the dense row (11g) is formed on its own. `iteration_callback(w, f, g)`, when given, sees
    every IPOPT iterate of both (e.g. to trace where a solve's iterations go). `w_labels`, `g_labels` name
    every variable and row, e.g. "v_3.D1", "lb_3.col1.M[41]@2" (element 3, Radau point 2), "(11g)".
    """

    def __init__(self, problem: OCPProblem, formulation: Formulation, degree: int = 3,
                 iteration_callback: IterationCallback | None = None) -> None:
        problem.solver.check()  # before the transcription, which takes seconds on a large model
        self.blas_threads = pin_threads()  # MUMPS' BLAS threads: the same path on any machine (controllers.blas)
        self.problem, self.formulation, self.degree = problem, formulation, degree
        self.nx, self.nu, self.N = len(problem.model.states), len(problem.model.inputs), problem.N
        self._step = radau_step(problem.model.ode_function(), problem.h, degree)
        self._integrator: ca.Function | None = None  # CVODES over one sample, built at the first "integrator" predict
        self.Ltr: StageCost = formulation.Ltr or problem.Ltr
        self._soft = np.flatnonzero(np.isfinite(problem.x_lb) | np.isfinite(problem.x_ub))
        x = ca.SX.sym("x", self.nx)
        self._c = ca.Function("c", [x], [ca.vertcat(problem.c(x)) if problem.c is not None else ca.SX(0, 1)])
        self._soft_lb = np.concatenate([problem.x_lb[self._soft], problem.c_lb])  # soft rows: states, then c
        self._soft_ub = np.concatenate([problem.x_ub[self._soft], problem.c_ub])
        self._points = list(range(degree)) if problem.soft_bounds_at == "collocation" else [degree - 1]
        b, nlp, g_sparse, g_sc, V, Lec_sum, end_dev = self._transcribe()
        # kept on self: casadi holds the callback by reference only
        self._observer = None if iteration_callback is None else _IterationObserver(iteration_callback, b.n_w, b.n_g)
        self.cold_solver, self.solver = self._solvers(nlp, g_sparse, g_sc)
        self._summary = ca.Function("summary", [nlp["x"], nlp["p"]], [nlp["f"], V, Lec_sum, end_dev])
        self._lbw, self._ubw = np.concatenate(b.lbw), np.concatenate(b.ubw)
        self._lbg, self._ubg = np.concatenate(b.lbg), np.concatenate(b.ubg)
        self.n_w, self.n_g = b.n_w, b.n_g
        self.w_labels, self.g_labels = tuple(b.w_labels), tuple(b.g_labels)
        self.n_eq = int(np.sum(self._lbg == self._ubg))  # equality rows; the other n_g - n_eq are inequalities
        self._iw = np.arange(self.N * self._block_w).reshape(self.N, self._block_w)  # per-element indices
        self._ig = np.arange(self.N * self._block_g).reshape(self.N, self._block_g)
        self._i_end = self.N * self._block_w + np.arange(self.nx if problem.endpoint == "l1" else 0)
        self._i_S = self.n_w - 1 if formulation.stabilizing else None
        self._g_sc = self.n_g - 1 if formulation.stabilizing else None

    def _transcribe(self) -> tuple[_Builder, dict, ca.SX, ca.SX, ca.SX, ca.SX, ca.SX]:
        """The NLP (11) in SX: (builder with bounds, nlp dict, per-element rows, (11g) row, V, sum Lec,
        ||z_N - x_ss||^2)."""
        pb, form, d, nx, nu = self.problem, self.formulation, self.degree, self.nx, self.nu
        residual = element_residual(pb.model.ode_function(), pb.h, d)
        sym = symbol_type(residual)  # SX, or MX when the model calls an FMU
        soft, n_pts, n_soft = self._soft, len(self._points), len(self._soft_lb)
        x_k = sym.sym("x_k", nx)                                         # (11c) z_0 = x_k
        sc_data = sym.sym("sc", 2 if form.stabilizing else 0)  # [V_{k-1}, Ltr(x_{k-1}, u_{k-1})]
        states, inputs = pb.model.state_names, pb.model.input_names
        soft_names = [states[j] for j in soft] + [f"c[{j}]" for j in range(n_soft - len(soft))]
        b = _Builder(sym)
        obj, V, Lec_sum, slacks, z = 0, 0, 0, [], x_k
        for i in range(pb.N):
            v = b.var(f"v_{i}", nu, pb.u_lb, pb.u_ub, [f"v_{i}.{u}" for u in inputs])  # (11e) hard input bounds
            Zc = ca.reshape(b.var(f"Z_{i}", nx * d, -np.inf, np.inf,
                                  [f"Z_{i}.{x}@{r}" for r in range(d) for x in states]), nx, d)
            E = ca.reshape(b.var(f"eps_{i}", n_soft * n_pts, 0.0, np.inf,  # (11h)
                                 [f"eps_{i}.{n}@{r}" for r in self._points for n in soft_names]), n_soft, n_pts)
            l_ec, l_tr = pb.Lec(z, v), self.Ltr(z, v)  # stage costs at the element start (docs/models.md)
            obj += form.omega_ec * l_ec + form.omega_tr * l_tr         # (3a) (7a) (8a) (11a)
            V += l_tr                                                   # (10)
            Lec_sum += l_ec
            b.con(residual(z, ca.vec(Zc), v, pb.p), 0.0, 0.0,           # (11b), collocated
                  [f"collocation_{i}[{j}]" for j in range(nx * d)])
            self._soft_rows(b, i, Zc, E, soft_names)                    # (11d)
            slacks.append(ca.vec(E))
            z = Zc[:, d - 1]  # Radau's last point is the element end: z_{i+1}
        self._block_w, self._block_g = b.n_w // pb.N, b.n_g // pb.N
        obj += pb.rho * ca.sum1(ca.vertcat(*slacks))
        obj += self._endpoint(b, z)                                     # (11f)
        g_sparse, g_sc = ca.vertcat(*b.g), sym(0, 1)
        if form.stabilizing:
            S = b.var("S", 1, 0.0, np.inf, ["S"])
            g_sc = V - sc_data[0] + form.delta * sc_data[1] - S        # (11g), <= 0
            b.con(g_sc, -np.inf, 0.0, ["(11g)"])  # upper bound set to +inf when (11g) is dropped (k = 0)
            obj += pb.rho * S
        nlp = {"x": ca.vertcat(*b.w), "p": ca.vertcat(x_k, sc_data), "f": obj, "g": ca.vertcat(g_sparse, g_sc)}
        self.transcription = Transcription(nlp["x"], nlp["p"], x_k, nlp["f"], nlp["g"])
        return b, nlp, g_sparse, g_sc, V, Lec_sum, ca.sumsqr(z - pb.x_ss)

    def _soft_rows(self, b: _Builder, i: int, Zc: ca.SX, E: ca.SX, soft_names: list[str]) -> None:
        """(11d) of element i at each soft-bound point r: x_lb - eps <= z <= x_ub + eps, also for the path
        constraints c (the rows of the finite bounds only)."""
        soft = self._soft
        hi, lo = np.flatnonzero(np.isfinite(self._soft_ub)), np.flatnonzero(np.isfinite(self._soft_lb))
        for col, r in enumerate(self._points):
            zs, e = ca.vertcat(Zc[soft.tolist(), r], self._c(Zc[:, r])), E[:, col]
            if hi.size:
                b.con(zs[hi.tolist()] - e[hi.tolist()], -np.inf, self._soft_ub[hi],
                      [f"ub_{i}.{soft_names[j]}@{r}" for j in hi])
            if lo.size:
                b.con(zs[lo.tolist()] + e[lo.tolist()], self._soft_lb[lo], np.inf,
                      [f"lb_{i}.{soft_names[j]}@{r}" for j in lo])

    def _endpoint(self, b: _Builder, z: ca.SX) -> ca.SX:
        """The objective term of the soft endpoint (11f) at z_N, with its variables and rows added to `b`."""
        pb, states = self.problem, self.problem.model.state_names
        if pb.endpoint == "l1":
            # (11f) as |z_N - x_ss| <= s_end = s_ss,L + s_ss,U
            s_end = b.var("s_end", self.nx, 0.0, np.inf, [f"s_end.{x}" for x in states])
            b.con(z - pb.x_ss - s_end, -np.inf, 0.0, [f"end_ub.{x}" for x in states])
            b.con(z - pb.x_ss + s_end, 0.0, np.inf, [f"end_lb.{x}" for x in states])
            return pb.rho * ca.sum1(s_end)
        # (11f) as rho ||z_N - x_ss||^2: its multiplier shrinks with the deviation instead of sitting at rho
        return pb.rho * ca.sumsqr(z - pb.x_ss)

    def _solvers(self, nlp: dict, g_sparse: ca.SX, g_sc: ca.SX) -> tuple[ca.Function, ca.Function]:
        """The cold and the warm IPOPT instance; the warm one reuses the cold one's derivative functions.

        The constraint Jacobian is given explicitly: the dense row (11g) differentiated on its own costs
        one reverse sweep, where CasADi's colouring of the whole Jacobian would need one per column.
        record_time: the solvers' stats carry t_proc_total (CPU) and t_wall_total beside the per-function times.
        """
        w, p = nlp["x"], nlp["p"]
        jac = ca.vertcat(ca.jacobian(g_sparse, w), ca.jacobian(g_sc, w))
        jac_g = ca.Function("nlp_jac_g", [w, p], [nlp["g"], jac], ["x", "p"], ["g", "jac_g_x"])
        base = {"print_time": False, "record_time": True, "error_on_fail": False, "jac_g": jac_g}
        if self._observer is not None:
            base["iteration_callback"] = self._observer
        cold = ca.nlpsol("ocp_cold", "ipopt", nlp, {**base, "ipopt": self.problem.solver.ipopt(warm=False)})
        shared = {"grad_f": cold.get_function("nlp_grad_f")}
        if cold.has_function("nlp_hess_l"):  # absent under a quasi-Newton Hessian approximation
            shared["hess_lag"] = _shifted(cold.get_function("nlp_hess_l"), self.problem.solver.hessian_shift)
        warm = ca.nlpsol("ocp", "ipopt", nlp, {**base, **shared, "ipopt": self.problem.solver.ipopt(warm=True)})
        return cold, warm

    def bounds(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(lbw, ubw, lbg, ubg) as IPOPT gets them at k >= 1 (at k = 0 `solve` lifts (11g), the last row)."""
        return self._lbw.copy(), self._ubw.copy(), self._lbg.copy(), self._ubg.copy()

    def predict(self, x: np.ndarray, u: np.ndarray, method: Prediction = "element") -> np.ndarray:
        """x_{k+1} of the controller's model from x under the held input u, over one sample h (`trajectory`)."""
        return self.trajectory(x, u, method)[:, -1]

    def trajectory(self, x: np.ndarray, u: np.ndarray, method: Prediction = "element") -> np.ndarray:
        """States (nx, points) of the controller's model from x under the held u over one sample, the last at h.

        "element": one Radau element at its points, the OCP's own discretization (exact for the collocation
        plant); "integrator": the ODE by CVODES (PREDICTION_TOL) at PREDICTION_POINTS, close to a continuous
        plant (an FMU). Raises RuntimeError when the integration fails (e.g. a drum run dry) or needs more than
        PREDICTION_MAX_STEPS steps between two of its points.
        """
        if method == "element":
            return np.asarray(self._step(x, u, self.problem.p)[1]).reshape(self.degree, self.nx).T
        p = np.concatenate([np.asarray(u, dtype=float), np.asarray(self.problem.p, dtype=float).ravel()])
        return np.asarray(self.prepare_prediction(method)(x0=x, p=p)["xf"]).reshape(self.nx, PREDICTION_POINTS)

    def prepare_prediction(self, method: Prediction) -> ca.Function | None:
        """Build what `trajectory(..., method)` integrates with now, not at its first call (the train's CVODES
        integrator takes 0.1 s to build): the integrator for "integrator", None for "element"."""
        if method == "element":
            return None
        if method != "integrator":
            raise OptionError(f"prediction {method!r}; valid: element, integrator")
        if self._integrator is None:
            ode = self.problem.model.ode_function()
            kind = symbol_type(ode)
            xs, us, ps = kind.sym("x", self.nx), kind.sym("u", self.nu), kind.sym("p", ode.size1_in(2))
            grid = [self.problem.h * (j + 1) / PREDICTION_POINTS for j in range(PREDICTION_POINTS)]
            self._integrator = ca.integrator("prediction", "cvodes",
                                             {"x": xs, "p": ca.vertcat(us, ps), "ode": ode(xs, us, ps)},
                                             0.0, grid, {"abstol": PREDICTION_TOL, "reltol": PREDICTION_TOL,
                                                         "max_num_steps": PREDICTION_MAX_STEPS})
        return self._integrator

    @property
    def has_soft_bounds(self) -> bool:
        """Whether (11d) bounds any state or c(x) (else `soft_violation` is 0 everywhere)."""
        return bool(self._soft_lb.size)

    def soft_violation(self, Z: np.ndarray) -> float:
        """The largest violation of the soft bounds (11d), on the states and c(x), over the columns of Z (0 inside)."""
        if not self.has_soft_bounds:
            return 0.0
        Zs = np.vstack([Z[self._soft], np.asarray(self._c.map(Z.shape[1])(Z))])
        lo, hi = self._soft_lb[:, None], self._soft_ub[:, None]
        return float(np.max(np.maximum(np.maximum(lo - Zs, Zs - hi), 0.0)))

    def input_indices(self) -> np.ndarray:
        """Where v_0 ... v_{N-1} sit in w: an (N, nu) index array."""
        return self._iw[:, :self.nu]

    def params(self, x: np.ndarray, sc: tuple[float, float] | None = None) -> np.ndarray:
        """NLP parameters: x_k, then (V_{k-1}, Ltr(x_{k-1}, u_{k-1})) for eMPC-sc (zeros when dropped)."""
        x = np.asarray(x, dtype=float)
        return np.concatenate([x, (0.0, 0.0) if sc is None else sc]) if self.formulation.stabilizing else x

    def upper_g(self, sc: tuple[float, float] | None) -> np.ndarray:
        """The constraints' upper bounds of a solve with (11g) data sc; None lifts (11g) (k = 0)."""
        ubg = self._ubg.copy()
        if self._g_sc is not None and sc is None:
            ubg[self._g_sc] = np.inf
        return ubg

    def _element(self, u: np.ndarray, Zc: np.ndarray) -> np.ndarray:
        """One element block of w: [v, vec(Zc), the smallest slacks satisfying the soft bounds]."""
        Zs = np.vstack([Zc[self._soft], np.asarray(self._c.map(Zc.shape[1])(Zc))])[:, self._points]
        lo, hi = self._soft_lb[:, None], self._soft_ub[:, None]
        viol = np.maximum(np.maximum(lo - Zs, Zs - hi), 0.0)
        return np.concatenate([u, Zc.ravel(order="F"), viol.ravel(order="F")])

    def cold_guess(self, x: np.ndarray) -> Iterate:
        """The first solve's start (k = 0, or after a reset): states by OCPProblem.cold_start, u = u_ss,
        consistent slacks, zero multipliers.

        "simulation": the discrete model's trajectory from x under u_ss (dynamically consistent);
        "interpolation": the straight line from x to x_ss over the horizon (within the bounds when both ends are).
        """
        pb, w = self.problem, np.zeros(self.n_w)
        x = z = np.asarray(x, dtype=float)
        tau = np.array(ca.collocation_points(self.degree, "radau"))
        for i in range(pb.N):
            if pb.cold_start == "simulation":
                z_next, Zc = self._step(z, pb.u_ss, pb.p)
                Zc = np.asarray(Zc).reshape(self.degree, self.nx).T
            else:
                Zc = x[:, None] + np.outer(pb.x_ss - x, (i + tau) / pb.N)
                z_next = Zc[:, -1]
            w[self._iw[i]] = self._element(pb.u_ss, Zc)
            z = np.asarray(z_next).ravel()
        if self._i_end.size:
            w[self._i_end] = np.abs(z - pb.x_ss)
        return Iterate(w, np.zeros(self.n_w), np.zeros(self.n_g))

    def adopt(self, it: Iterate) -> Iterate:
        """An iterate of another formulation of the same problem (same horizon, blocks, endpoint) in this layout.

        Elements, endpoint slacks and their multipliers carry over; S and the (11g) row, which only
        eMPC-sc has, are dropped or start at 0. Used to start one formulation from another's solution.
        """
        n_w = self.N * self._block_w + self._i_end.size
        n_g = self.N * self._block_g + 2 * self._i_end.size  # element rows, then the two endpoint rows per state
        if it.w.size not in (n_w, n_w + 1) or it.lam_g.size not in (n_g, n_g + 1) or it.lam_x.size != it.w.size:
            raise OptionError(f"CollocationOCP.adopt: an iterate of {it.w.size} variables and {it.lam_g.size} "
                              f"constraints is not of this problem ({n_w} and {n_g}, plus S and (11g) for eMPC-sc)")
        w, lam_x, lam_g = np.zeros(self.n_w), np.zeros(self.n_w), np.zeros(self.n_g)
        w[:n_w], lam_x[:n_w], lam_g[:n_g] = it.w[:n_w], it.lam_x[:n_w], it.lam_g[:n_g]
        if self._i_S is not None and it.w.size == n_w:  # S = 0 at its bound, dual feasible: z_S = rho
            lam_x[self._i_S] = -self.problem.rho
        return Iterate(w, lam_x, lam_g)

    def shift(self, it: Iterate) -> Iterate:
        """The iterate shifted by one element; the new last element rests at (x_ss, u_ss).

        Multipliers of the last element are repeated; endpoint and (11g) entries are kept.
        """
        pb = self.problem
        w, lam_x, lam_g = it.w.copy(), it.lam_x.copy(), it.lam_g.copy()
        for new, old, idx in ((w, it.w, self._iw), (lam_x, it.lam_x, self._iw),
                              (lam_g, it.lam_g, self._ig)):
            new[idx[:-1]] = old[idx[1:]]
        w[self._iw[-1]] = self._element(pb.u_ss, np.tile(pb.x_ss[:, None], self.degree))
        return Iterate(w, lam_x, lam_g)

    def solve(self, x: np.ndarray, guess: Iterate, sc: tuple[float, float] | None,
              cold: bool) -> tuple[Outcome, Plan]:
        """Solve at the measured state x from `guess`; sc = (V_{k-1}, Ltr(x_{k-1}, u_{k-1})), None drops (11g).

        Returns IPOPT's outcome and the decoded final iterate; the caller must not apply a failed one.
        """
        ubg, p = self.upper_g(sc), self.params(x, sc)
        solver = self.cold_solver if cold else self.solver
        t0 = time.perf_counter()
        out = solver(x0=guess.w, lam_x0=guess.lam_x, lam_g0=guess.lam_g, p=p,
                     lbx=self._lbw, ubx=self._ubw, lbg=self._lbg, ubg=ubg)
        wall = time.perf_counter() - t0
        stats = solver.stats()
        status = str(stats["return_status"])
        ok = self.problem.solver.accepts(status, warm=not cold)
        it = Iterate(*(np.asarray(out[k]).ravel() for k in ("x", "lam_x", "lam_g")))
        infeasibility = self._violation(it.w, np.asarray(out["g"]).ravel(), ubg)
        return Outcome(status, ok, int(stats["iter_count"]), wall, infeasibility), self.decode(it, x)

    def _violation(self, w: np.ndarray, g: np.ndarray, ubg: np.ndarray) -> float:
        """The largest violation of the constraints (values g, upper bounds ubg) and of the bounds at w."""
        return max(float(np.max(np.maximum(self._lbg - g, g - ubg), initial=0.0)),
                   float(np.max(np.maximum(self._lbw - w, w - self._ubw), initial=0.0)))

    def decode(self, it: Iterate, x: np.ndarray) -> Plan:
        """Predictions and cost terms of an iterate whose first element starts at x."""
        pb, d, nx, nu = self.problem, self.degree, self.nx, self.nu
        blocks = it.w[self._iw]
        Z = blocks[:, nu:nu + nx * d].reshape(pb.N, d, nx)
        f, V, Lec_sum, end_dev = (float(v) for v in self._summary(it.w, self.params(x)))
        eps = blocks[:, nu + nx * d:]
        return Plan(iterate=it, x=np.vstack([x, Z[:, -1, :]]), u=blocks[:, :nu].copy(), objective=f,
                    V=V, Lec_pred=Lec_sum,
                    S=float(it.w[self._i_S]) if self._i_S is not None else 0.0,
                    slack_state_max=float(eps.max()) if eps.size else 0.0,
                    slack_end_max=float(it.w[self._i_end].max()) if self._i_end.size else end_dev,
                    lambda_sc=float(it.lam_g[self._g_sc]) if self._g_sc is not None else math.nan)

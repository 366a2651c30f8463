"""`MHE`: moving-horizon estimation over the last N_e samples on the controller's model (do-mpc's `MHE` is the anchor).

At t_k the window holds the nodes z_0..z_N (N = N_e; z_N is the estimate of x_k) and solves, once transcribed:

    min  ||z_s - xbar||^2_{P^-1} + sum_{i>=s} ||w_i||^2_{Q^-1} + sum_{j>=s} ||y_j - h(z_j, u_{j-1})||^2_{R^-1}
    s.t. z_{i+1} = Z_i[:, d] + w_i,  Z_i the 3-point Radau collocation of the element from z_i under u_i (the OCP's)
         x_lb <= z_j <= x_ub

(Rao, Rawlings & Mayne 2003). The arrival cost (xbar, P) is the prior at the window's first sample from an EKF that
runs N samples behind ("filtering" update): on a linear Gaussian model the estimate then equals the Kalman filter's.
Until N samples exist (k < N) the first s = N - k elements hold their state (z_{i+1} = z_i, w_i pinned to 0 by
its bounds, their measurements weighted zero), so the arrival cost on z_0 is on the state at t_0. NLP parameters: xbar,
P^-1, the hold switches, the measurement mask, the window's y and u. (A one-hot parameter placing the arrival cost on
node s instead made the Hessian dense over all nodes: the train's NLP did not build in 15 minutes.)

Where the window is a QP (g affine and f quadratic in the variables: a model affine in the state for given inputs,
linear sensors, as the CSTR (28)), `nlp_solver="auto"` solves it by CasADi's sqpmethod with its qrqp active-set QP
solver: one SQP step is the exact solution, and it skips IPOPT's fixed cost per call (about 1.3 ms of the CSTR
window's 1.5, for 2 barrier iterations; docs/notes/mhe-speed.md). Other windows go to IPOPT.
"""
from __future__ import annotations

import time
from collections import deque
from typing import Mapping, Sequence

import casadi as ca
import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import splu

from controllers.estimators.ekf import EKF
from controllers.estimators.model import Covariance, Evaluation, OnModel
from controllers.ocp import OCPProblem, SolverOptions
from controllers.radau import element_residual, symbol_type
from controllers.sensitivity import refined_solve
from cosim.errors import ControllerError, OptionError, VariableError

Bounds = Mapping[str, float]
ACTIVE_TOL = 1e-6  # a bound multiplier above this counts as active in `sensitivity` (IPOPT leaves ~mu/distance)
# The shifted window starts close to its solution and the state bounds are mostly inactive: warm solves start the
# barrier at mu = 1e-6 (2 IPOPT iterations per CSTR window, against 3 at the controller's 1e-4; docs/estimation.md)
MHE_SOLVER = SolverOptions(warm_mu_init=1e-6)
NLP_SOLVERS = ("auto", "ipopt")  # auto: sqpmethod with qrqp where the window is a QP, else IPOPT
QP_SOLVER = "qrqp"


class MHE(OnModel):
    """Moving-horizon estimator of `problem`'s model from `sensors`, over N_e samples (N_e >= 1).

    Q, R, P0, x0: as `EKF` (variances by name [unit^2], the prior mean), shared with the arrival-cost EKF.
    x_lb, x_ub: hard bounds on the estimated states by name [state unit]; default the model variables' min and max
    (e.g. concentrations >= 0). solver: IPOPT settings (SolverOptions, default MHE_SOLVER); the first solve after
    `reset` is cold, every later one starts from the previous solution shifted by one sample, primal and dual.
    nlp_solver: "auto" (a window that is a QP by sqpmethod + qrqp, to `solver.tol` on the KKT conditions; its
    IPOPT-only settings unused) or "ipopt" (always IPOPT); `nlp_method` says which one runs.
    """

    def __init__(self, problem: OCPProblem, sensors: Sequence[str], N_e: int = 10, *, Q: Covariance | None = None,
                 R: Covariance | None = None, P0: Covariance | None = None, x0: np.ndarray | None = None,
                 x_lb: Bounds | None = None, x_ub: Bounds | None = None, solver: SolverOptions = MHE_SOLVER,
                 degree: int = 3, nlp_solver: str = "auto") -> None:
        if not isinstance(N_e, int) or N_e < 1:
            raise OptionError(f"MHE N_e={N_e!r}: the horizon must be an integer >= 1 samples")
        if nlp_solver not in NLP_SOLVERS:
            raise OptionError(f"MHE nlp_solver={nlp_solver!r}; valid: {', '.join(NLP_SOLVERS)}")
        solver.check()
        self.arrival = EKF(problem, sensors, Q=Q, R=R, P0=P0, x0=x0, degree=degree)
        self.model, self.N, self.options = self.arrival.model, N_e, solver
        m = self.model
        self.x_lb = _bounds(problem, x_lb, "min")
        self.x_ub = _bounds(problem, x_ub, "max")
        self._y_N = symbol_type(problem.model.ode_function()).sym("y_N", m.ny)  # the newest measurement
        self._nlp, self._n_block = self._transcribe(problem, degree)
        self.n_w, self.n_g = self._nlp["x"].numel(), self._nlp["g"].numel()
        self._iz = np.array([0] + [m.nx + i * self._n_block + self._n_block - m.nx for i in range(N_e)])  # z_j
        self._iw = self._iz[1:] - m.nx  # w_i
        self.nlp_method = "sqpmethod" if nlp_solver == "auto" and _is_qp(self._nlp) else "ipopt"
        cold, warm = self._solvers(solver)
        self._kkt = self._kkt_functions(warm)
        self._cold = Evaluation(cold)
        self._warm = self._cold if warm is cold else Evaluation(warm)
        self._g0 = np.zeros(self.n_g)  # lbg = ubg: every row of g is an equality
        self._bounds_of: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self.reset()

    @property
    def x0(self) -> np.ndarray:
        """The prior mean at k = 0 [state units]."""
        return self.arrival.x0.copy()

    @property
    def manifest(self) -> dict:
        """The arrival EKF's settings plus the horizon, the state bounds, the arrival-cost update, the NLP solver."""
        return {**self.arrival.manifest, "estimator": "MHE", "N_e": self.N, "x_lb": self.x_lb.tolist(),
                "x_ub": self.x_ub.tolist(), "arrival": "filtering EKF",
                "nlp_solver": f"sqpmethod/{QP_SOLVER}" if self.nlp_method == "sqpmethod" else "ipopt"}

    def _solvers(self, solver: SolverOptions) -> tuple[ca.Function, ca.Function]:
        """The cold and the warm-started solver: IPOPT's two instances (the warm one sharing the cold one's
        derivatives), or one sqpmethod for both (a QP needs no barrier start)."""
        base = {"print_time": False, "error_on_fail": False}
        if self.nlp_method == "sqpmethod":
            quiet = {"print_iter": False, "print_header": False, "print_info": False}
            sqp = ca.nlpsol("mhe", "sqpmethod", self._nlp, {
                **base, "qpsol": QP_SOLVER, "qpsol_options": quiet, "tol_pr": solver.tol, "tol_du": solver.tol,
                "max_iter": solver.max_iter, "print_header": False, "print_iteration": False, "print_status": False})
            return sqp, sqp
        cold = ca.nlpsol("mhe_cold", "ipopt", self._nlp, {**base, "ipopt": solver.ipopt(warm=False)})
        shared = {"grad_f": cold.get_function("nlp_grad_f"), "hess_lag": cold.get_function("nlp_hess_l")}
        return cold, ca.nlpsol("mhe", "ipopt", self._nlp, {**base, **shared, "ipopt": solver.ipopt(warm=True)})

    def _kkt_functions(self, solver: ca.Function) -> dict[str, ca.Function]:
        """The pieces of the KKT system `sensitivity` needs: the Hessian of the Lagrangian and the constraint Jacobian
        (the solver's own), and their cross derivatives with respect to the newest measurement y_N."""
        nlp = self._nlp
        lam = type(nlp["x"]).sym("lam_g", self.n_g)
        grad_L = ca.gradient(nlp["f"] + ca.dot(lam, nlp["g"]), nlp["x"])
        cross = ca.Function("mhe_cross", [nlp["x"], nlp["p"], lam],
                            [ca.jacobian(grad_L, self._y_N), ca.jacobian(nlp["g"], self._y_N)])
        w, p = nlp["x"], nlp["p"]
        jac = (ca.Function("mhe_jac_g", [w, p], [ca.jacobian(nlp["g"], w)]) if self.nlp_method == "sqpmethod"
               else solver.get_function("nlp_jac_g").slice("mhe_jac_g", [0, 1], [1]))
        return {"hess": solver.get_function("nlp_hess_l"), "jac": jac, "cross": cross}

    def _transcribe(self, problem: OCPProblem, d: int) -> tuple[dict, int]:
        """The NLP dict (variables z_0, then per element [Z_i, w_i, z_{i+1}]) and the size of one element block."""
        m, N = self.model, self.N
        nx, nu, ny = m.nx, m.nu, m.ny
        residual = element_residual(problem.model.ode_function(), problem.h, d)
        sym = symbol_type(residual)
        xbar, Pinv = sym.sym("xbar", nx), sym.sym("Pinv", nx, nx)
        hold, mask_y = sym.sym("hold", N), sym.sym("mask_y", N + 1)  # hold_i = 1: element i keeps z_i (k < N)
        # the newest measurement y_N is a symbol of its own (for `sensitivity`); vec(Y) keeps the parameters' order
        Y = ca.horzcat(sym.sym("Y", ny, N), self._y_N)
        U = sym.sym("U", nu, N + 1)  # U[:, j]: the input held when y_j was taken
        Qinv, Rinv = np.linalg.inv(self.arrival.Q), np.linalg.inv(self.arrival.R)
        z = [sym.sym("z_0", nx)]
        w_vars, g = [z[0]], []
        for i in range(N):
            Zc, w_i, z_next = sym.sym(f"Z_{i}", nx * d), sym.sym(f"w_{i}", nx), sym.sym(f"z_{i + 1}", nx)
            g += [residual(z[i], Zc, U[:, i + 1], problem.p),                         # collocation, then w_i
                  z_next - (1 - hold[i]) * (Zc[-nx:] + w_i) - hold[i] * z[i]]
            w_vars += [Zc, w_i, z_next]
            z.append(z_next)
        f = ca.bilin(Pinv, z[0] - xbar, z[0] - xbar)  # arrival cost
        for i in range(N):
            f += ca.bilin(Qinv, w_vars[2 + 3 * i], w_vars[2 + 3 * i])
        for j in range(N + 1):
            r = Y[:, j] - m.h(z[j], U[:, j])
            f += mask_y[j] * ca.bilin(Rinv, r, r)
        p = ca.vertcat(xbar, ca.vec(Pinv), hold, mask_y, ca.vec(Y[:, :N]), self._y_N, ca.vec(U))
        return {"x": ca.vertcat(*w_vars), "p": p, "f": f, "g": ca.vertcat(*g)}, nx * d + 2 * nx

    def reset(self) -> None:
        """Forget the window and the warm start; the arrival EKF goes back to (x0, P0)."""
        self.arrival.reset()
        self._y: deque = deque(maxlen=self.N + 2)
        self._u: deque = deque(maxlen=self.N + 2)  # the input held at each measurement
        self._w: np.ndarray | None = None           # the last solution (the guess where a solve failed)
        self._lam: tuple[np.ndarray, np.ndarray] | None = None
        self._solved: tuple[np.ndarray, ...] | None = None  # (p, lbx, ubx) of the last solve if it succeeded

    def checkpoint(self) -> dict[str, np.ndarray | int]:
        """The state between two samples (cosim.checkpoint, through OutputFeedback): the arrival EKF's (`arrival.*`),
        the window's measurements `y` and inputs `u` (a row each), the warm start (`w`, and `lam_x`, `lam_g` once a
        solve succeeded; left out before the first solve) and whether the last solve succeeded (`solved`: its
        KKT point is the warm start, so `sensitivity` is taken there again after `restore`)."""
        m = self.model
        state: dict[str, np.ndarray | int] = {f"arrival.{k}": v for k, v in self.arrival.checkpoint().items()}
        state.update(y=np.array(self._y, dtype=float).reshape(-1, m.ny),
                     u=np.array(self._u, dtype=float).reshape(-1, m.nu), solved=int(self._solved is not None))
        if self._w is not None:
            state["w"] = self._w.copy()
        if self._lam is not None:
            state["lam_x"], state["lam_g"] = (v.copy() for v in self._lam)
        return state

    def restore(self, state: Mapping[str, np.ndarray | int]) -> None:
        """Bring back a `checkpoint()` after `reset()`: the next `update` solves as the stopped run's would have."""
        m = self.model
        self.arrival.restore({k[8:]: v for k, v in state.items() if k.startswith("arrival.")})
        self._y.extend(np.array(state["y"], dtype=float).reshape(-1, m.ny))
        self._u.extend(np.array(state["u"], dtype=float).reshape(-1, m.nu))
        self._w = np.array(state["w"], dtype=float) if "w" in state else None
        self._lam = (tuple(np.array(state[k], dtype=float) for k in ("lam_x", "lam_g"))  # type: ignore[assignment]
                     if "lam_x" in state else None)
        if state["solved"] and self._lam is not None:  # the last solve's arguments: this window's, its outputs
            self._solved = self._window()[:3]

    def update(self, y: np.ndarray, u_prev: np.ndarray | None) -> tuple[np.ndarray, dict]:
        """One sample: `push` (y_k, u_{k-1}), then `solve`; (x_k estimate, diagnostics) with the solver's status,
        iterations and wall time and the arrival-cost weight diag(P^-1) `arrival_weight:NAME` [1/unit^2]."""
        self.push(y, u_prev)
        return self.solve()

    def push(self, y: np.ndarray, u_prev: np.ndarray | None) -> None:
        """Append y_k and the input held since t_{k-1} (None at k = 0) to the window; when y_{k-N-1} leaves it, its
        information moves into the arrival cost (the lagged EKF corrects with it and predicts one sample)."""
        m = self.model
        y = m.checked(y, "MHE")
        if u_prev is not None and not self._y:
            raise ControllerError("MHE: u_prev given before any measurement; call reset() and start at k = 0")
        self._y.append(y)
        self._u.append(self.arrival.u0 if u_prev is None else np.asarray(u_prev, dtype=float).reshape(m.nu))
        if len(self._y) == self.N + 2:
            self.arrival.correct(self._y[0], self._u[0])
            self.arrival.predict(self._u[1])
            self._y.popleft()
            self._u.popleft()

    def replace_newest(self, y: np.ndarray) -> None:
        """Put y in place of the window's newest measurement (a predicted one, in advanced-step MHE)."""
        if not self._y:
            raise ControllerError("MHE: no measurement in the window to replace")
        self._y[-1] = self.model.checked(y, "MHE")

    def _window(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, int]:
        """NLP parameters and variable bounds of the current window, its inputs U and the number s of padded nodes."""
        m, N = self.model, self.N
        s = N + 1 - len(self._y)                        # padded nodes 0..s-1
        xbar, Pinv = self.arrival.x, np.linalg.inv(self.arrival.P)
        Y = np.column_stack([np.zeros((m.ny, s)), *self._y])
        U = np.column_stack([np.tile(self.arrival.u0[:, None], s), *self._u])
        hold, mask_y = (np.arange(N) < s).astype(float), (np.arange(N + 1) >= s).astype(float)
        p = np.concatenate([xbar, Pinv.ravel(order="F"), hold, mask_y, Y.ravel(order="F"), U.ravel(order="F")])
        if s not in self._bounds_of:
            self._bounds_of[s] = self._variable_bounds(s)
        return p, *self._bounds_of[s], U, s

    def _variable_bounds(self, s: int) -> tuple[np.ndarray, np.ndarray]:
        """lbx, ubx with s held elements: the state bounds on every node, the held elements' w_i pinned to 0
        (read-only: `_window` keeps one pair per s)."""
        m = self.model
        lbx, ubx = np.full(self.n_w, -np.inf), np.full(self.n_w, np.inf)
        for iz in self._iz:
            lbx[iz:iz + m.nx], ubx[iz:iz + m.nx] = self.x_lb, self.x_ub
        for iw in self._iw[:s]:  # the held elements' w_i
            lbx[iw:iw + m.nx] = ubx[iw:iw + m.nx] = 0.0
        lbx.flags.writeable = ubx.flags.writeable = False
        return lbx, ubx

    def solve(self) -> tuple[np.ndarray, dict]:
        """The NLP on the window from the shifted previous solution: (the newest state's estimate, diagnostics)."""
        m = self.model
        p, lbx, ubx, U, s = self._window()
        cold = self._lam is None
        guess, lam_x, lam_g = self._guess(self.arrival.x, U, s)
        solver = self._cold if cold else self._warm
        t0 = time.perf_counter()
        w, _, _, lam_x, lam_g, _ = solver(guess, p, lbx, ubx, self._g0, self._g0, lam_x, lam_g)
        wall = time.perf_counter() - t0
        stats = solver.stats()
        status = str(stats["return_status"])
        ok = self.options.accepts(status, warm=not cold)
        sol, lam_x, lam_g = w.ravel(), lam_x.ravel(), lam_g.ravel()
        if ok:
            self._lam = (lam_x, lam_g)
            self._solved = (p, lbx, ubx)  # its primal-dual point: _w and _lam
        else:  # keep the guess: its last node is the model's prediction from the last estimate
            sol, self._solved = guess, None
        self._w = sol
        diag = {f"arrival_weight:{n}": float(v) for n, v in zip(m.state_names, p[m.nx:m.nx + m.nx ** 2:m.nx + 1])}
        diag.update(est_status=status, est_success=ok, est_iterations=int(stats["iter_count"]), est_solve_time=wall,
                    est_cold=cold)
        return sol[self._iz[-1]:self._iz[-1] + m.nx].copy(), diag

    def sensitivity(self) -> np.ndarray:
        """d z_N / d y_N (nx x ny) at the last successful solve, from its KKT system with the active set fixed.

        Free variables: all but the pinned w_i of held elements and the bounds whose multipliers exceed ACTIVE_TOL
        (IPOPT leaves ~mu/distance on the inactive ones). M = [[H_FF, J_F'], [J_F, 0]] (every row of g is an
        equality) times [dw; dlam] = -d(grad_w L, g)/d y_N, by SuperLU and iterative refinement (`refined_solve`), the
        residual checked against controllers.sensitivity.RESIDUAL_TOL. casadi's own nlpsol sensitivity returned
        zeros on this NLP (variables with a zero Hessian block; casadi 3.8.2), and `KKTFactorization` would build a
        PARDISO solver per call, whose library search took 1.3 to 2.7 s here (docs/estimation.md).
        """
        if self._solved is None or self._w is None or self._lam is None:
            raise ControllerError("MHE: no successful solve to take the sensitivity at")
        (p, lbx, ubx), w, (lam_x, lam_g) = self._solved, self._w, self._lam
        free = np.flatnonzero((lbx < ubx) & (np.abs(lam_x) <= ACTIVE_TOL))
        H = sp.triu(self._kkt["hess"](w, p, 1.0, lam_g).sparse())  # IPOPT's is the upper triangle, sqpmethod's full
        H = (H + sp.triu(H, 1).T).tocsr()[free][:, free]
        J = self._kkt["jac"](w, p).sparse()[:, free]
        Lwy, gy = (m.sparse() for m in self._kkt["cross"](w, p, lam_g))
        M = sp.bmat([[H, J.T], [J, None]], format="csc")
        b = -sp.vstack([Lwy[free], gy]).toarray()
        try:
            lu = splu(M)
        except RuntimeError as e:
            raise ControllerError(f"MHE: the KKT matrix ({M.shape[0]} rows) is singular: {e}") from None
        d = refined_solve(lu.solve, M, b, "MHE")
        return d[np.searchsorted(free, np.arange(self._iz[-1], self._iz[-1] + self.model.nx))]

    def _guess(self, xbar: np.ndarray, U: np.ndarray, s: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Primal start: the last solution shifted by one element (its nodes, collocation states and w_i: the held
        elements' nodes stay at the state of t_0), the new last element solved by the model from the last node
        (w = 0); after `reset`, every node at xbar, each element's collocation states from it. Duals shifted alike."""
        m, N, nb = self.model, self.N, self._n_block
        if self._w is None:
            w = np.empty(self.n_w)
            w[:m.nx] = xbar
            for i in range(N):
                x_next, Zc = m.element(xbar, U[:, i + 1])
                gap = xbar - x_next if i >= s else np.zeros(m.nx)
                w[m.nx + i * nb:m.nx + (i + 1) * nb] = np.concatenate([Zc, gap, xbar])
        else:
            old = self._w
            x_next, Zc = m.element(old[-m.nx:], U[:, N])
            w = np.concatenate([old[nb:m.nx + nb], old[m.nx + nb:], Zc, np.zeros(m.nx), x_next])
        if self._lam is None:
            return w, np.zeros(self.n_w), np.zeros(self.n_g)
        lam_x, lam_g = np.zeros(self.n_w), np.zeros(self.n_g)
        old_x, old_g = self._lam
        lam_x[:m.nx] = old_x[m.nx + nb - m.nx:m.nx + nb]      # z_0 <- old z_1
        lam_x[m.nx:m.nx + (N - 1) * nb] = old_x[m.nx + nb:]  # blocks 0..N-2 <- old 1..N-1
        ng = self.n_g // N
        lam_g[:(N - 1) * ng] = old_g[ng:]
        return w, lam_x, lam_g


def _is_qp(nlp: dict) -> bool:
    """Whether the NLP is a QP: constraints affine and objective quadratic in its variables, decided on its SX
    expansion (an MX one's calls hide that; one that cannot be expanded, as an FMU's, counts as no QP)."""
    w, p = nlp["x"], nlp["p"]
    try:
        sx = ca.Function("mhe_fg", [w, p], [nlp["f"], nlp["g"]]).expand()
    except RuntimeError:
        return False
    w, p = sx.sx_in()
    f, g = sx(w, p)
    return not (ca.depends_on(ca.jacobian(g, w), w) or ca.depends_on(ca.hessian(f, w)[0], w))


def _bounds(problem: OCPProblem, given: Bounds | None, side: str) -> np.ndarray:
    """State bounds by name over the model's states; missing ones from the model variables' `side` (min or max)."""
    names = problem.model.state_names
    unknown = sorted(set(given or {}) - set(names))
    if unknown:
        what = "x_lb" if side == "min" else "x_ub"
        raise VariableError(f"MHE {what}: no state {unknown[0]!r}; valid: {', '.join(names)}")
    return np.array([float((given or {}).get(v.name, getattr(v, side))) for v in problem.model.states])

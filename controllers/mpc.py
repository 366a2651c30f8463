"""`MPC`: one formulation's OCP in closed loop, with the V recursion (10), warm starts and a failure policy.

It satisfies the master's Controller protocol: `input_names`, `measurement_names`, `reset()` and
`control(k, t, y) -> (u_k, diagnostics)`. The master knows nothing of MPC; this knows nothing of FMUs.
Its parts are public for a controller that holds one and runs the OCP in two phases (controllers.advanced_step):
`ocp`, `measured`, `guess`, `recursion` (the one owner of V_k and Ltr(x_k, u_k) of (10)-(11g)), `diagnostics`.
"""
from __future__ import annotations

import math
from dataclasses import asdict
from typing import Any, Mapping, Sequence

import casadi as ca
import numpy as np

from controllers.formulations import Formulation
from controllers.ocp import CollocationOCP, Iterate, IterationCallback, OCPProblem, Outcome, Plan
from controllers.recursion import SCData, VRecursion
from cosim.errors import ControllerError, OptionError

DESCENT_TOL = 1e-6  # descent certificate tolerance: 100 x IPOPT tol, which bounds the violation of (11g)


def check_sampling(name: str, h: float, t_prev: float | None, t: float) -> None:
    """Sampling must be every h: the warm start shifts by one element (OptionError naming the controller otherwise)."""
    if t_prev is not None and abs(t - t_prev - h) > 1e-9 * max(1.0, h):
        raise OptionError(f"MPC {name!r}: called at t={t} after t={t_prev}; the sampling "
                          f"interval must equal the element length h={h}")


class MPC:
    """Receding-horizon control with one `CollocationOCP`, solved warm from the shifted previous solution.

    Failure policy: a solve counts when IPOPT returns Solve_Succeeded (or Solved_To_Acceptable_Level
    with SolverOptions.accept_acceptable). Otherwise the failed iterate is discarded and the shifted plan
    of the last successful solve is applied (its v_1, then v_2, ..., u_ss once exhausted), flagged
    "fallback"; before any successful solve, `safe_input` is applied, or ControllerError is raised.
    `start`: the warm start of the first solve (after every reset), e.g. another formulation's solution
    from `controllers.continuation` (`CollocationOCP.adopt` fits it in); None: the OCP's cold guess.
    `iteration_callback(w, f, g)`: sees every IPOPT iterate (CollocationOCP).
    """

    def __init__(self, problem: OCPProblem, formulation: Formulation, *,
                 safe_input: np.ndarray | None = None, descent_tol: float = DESCENT_TOL,
                 measurements: Sequence[str] | None = None, start: Iterate | None = None,
                 iteration_callback: IterationCallback | None = None) -> None:
        self.ocp = CollocationOCP(problem, formulation, iteration_callback=iteration_callback)
        self._start = None if start is None else self.ocp.adopt(start)
        self.formulation = formulation
        self.input_names: tuple[str, ...] = tuple(problem.model.input_names)
        # plant outputs that measure the model states, in state order (default: outputs named as the states)
        self.measurement_names: tuple[str, ...] = tuple(measurements or problem.model.state_names)
        if len(self.measurement_names) != len(problem.model.states):
            raise OptionError(f"MPC: {len(self.measurement_names)} measurements for "
                              f"{len(problem.model.states)} states of {problem.model.name!r}")
        self.safe_input = None if safe_input is None else self._check_safe_input(safe_input)
        self.descent_tol = descent_tol
        x, u = ca.SX.sym("x", self.ocp.nx), ca.SX.sym("u", self.ocp.nu)
        self.recursion = VRecursion(ca.Function("Ltr", [x, u], [self.ocp.Ltr(x, u)]))
        self.reset()

    @property
    def name(self) -> str:
        """The formulation's table label, e.g. "eMPC-sc 0.99"."""
        return self.formulation.name

    @property
    def manifest(self) -> dict:
        """What decides this controller's numbers besides the plant, for the run's manifest.json."""
        pb = self.ocp.problem
        return {"formulation": self.name, "N": pb.N, "h": pb.h, "rho": pb.rho, "solver": asdict(pb.solver),
                "casadi_openblas_threads": self.ocp.blas_threads}

    def Ltr(self, x: np.ndarray, u: np.ndarray) -> float:
        """The tracking stage cost Ltr(x, u) of (10)/(11g) (the formulation's own, else the problem's)."""
        return self.recursion.Ltr(x, u)

    def reset(self) -> None:
        """Forget the recursion state and the warm start: the next call is a k = 0 solve without (11g)."""
        self._guess: Iterate | None = self._start  # warm start of the next solve: the shifted plan
        self._guess_x: np.ndarray | None = None  # state the shifted plan starts from (its prediction)
        self.recursion.reset()
        self._t_prev: float | None = None

    def checkpoint(self) -> dict[str, np.ndarray | float]:
        """What the next solve starts from (cosim.checkpoint.Resumable): the warm start (the shifted plan, `guess.*`)
        and the state it starts from (`guess_x`), the recursion of (10) (`V`, `Ltr_prev`) and the last sampling
        time (`t_prev`); an entry is left out where there is none yet."""
        state: dict[str, np.ndarray | float] = {f"recursion.{k}": v for k, v in self.recursion.checkpoint().items()}
        if self._guess is not None:
            state.update({"guess.w": self._guess.w, "guess.lam_x": self._guess.lam_x,
                          "guess.lam_g": self._guess.lam_g})
        if self._guess_x is not None:
            state["guess_x"] = self._guess_x
        if self._t_prev is not None:
            state["t_prev"] = self._t_prev
        return state

    def restore(self, state: Mapping[str, Any]) -> None:
        """Bring back a `checkpoint()` after `reset()`: the next `control` solves as the stopped run's would have."""
        self.recursion.restore({k[10:]: v for k, v in state.items() if k.startswith("recursion.")})
        self._guess = (Iterate(*(np.array(state[f"guess.{k}"], dtype=float) for k in ("w", "lam_x", "lam_g")))
                       if "guess.w" in state else None)
        self._guess_x = np.array(state["guess_x"], dtype=float) if "guess_x" in state else None
        self._t_prev = float(state["t_prev"]) if "t_prev" in state else None

    def guess(self, x: np.ndarray) -> tuple[Iterate, bool]:
        """The next solve's initial guess at the measured x, and whether it is the OCP's cold guess: the shifted plan
        of the last solve, else (after a reset) `start`, else the cold guess."""
        if self._guess is None:
            return self.ocp.cold_guess(x), True
        return self._guess, False

    def control(self, k: int, t: float, y: np.ndarray) -> tuple[np.ndarray, dict]:
        """Solve the OCP at the measured state y (ordered as measurement_names) and return (u_k, diagnostics).

        Sampling must be every h (the warm start shifts by one element).
        """
        x = self.measured(y)
        check_sampling(self.name, self.ocp.problem.h, self._t_prev, t)
        guess, cold = self.guess(x)
        sc = self.recursion.data
        outcome, solved = self.ocp.solve(x, guess, sc, cold=cold)
        if outcome.success:
            plan = solved
        elif self._guess_x is not None:  # the failed iterate is discarded; the shifted plan is applied
            plan = self.ocp.decode(self._guess, self._guess_x)
        elif self.safe_input is not None:
            plan = None
        else:
            raise ControllerError(f"MPC {self.name!r}: solve at k={k} failed ({outcome.status}) with no "
                                  "previous plan to fall back on, and no safe_input was given")
        u = plan.u[0] if plan is not None else self.safe_input
        if plan is not None:
            self._guess, self._guess_x = self.ocp.shift(plan.iterate), plan.x[1]
        self.recursion.advance(plan.V if plan is not None else None, x, u)
        self._t_prev = t
        return u.copy(), {**self.diagnostics(outcome, plan, sc), "cold": cold}

    def measured(self, y: np.ndarray) -> np.ndarray:
        """The measurement as the model's state vector (ControllerError unless nx finite values)."""
        x = np.asarray(y, dtype=float).reshape(-1)
        if x.shape != (self.ocp.nx,) or not np.all(np.isfinite(x)):
            raise ControllerError(f"MPC {self.name!r}: measurement {x} must be {self.ocp.nx} finite values "
                                  f"ordered as {self.measurement_names}")
        return x

    def diagnostics(self, outcome: Outcome, plan: Plan | None, sc: SCData | None) -> dict:
        """Per-step record: IPOPT's outcome (status, success, iterations, solve_time [s], fallback; `cold`
        is added by the caller: True when IPOPT started from the cold guess) and, of
        the applied `plan`, objective (11a), V (10), Lec_pred, the largest slacks, pred_x and pred_u;
        `sc` = (V_{k-1}, Ltr(x_{k-1}, u_{k-1})), the (11g) data the step was certified against.

        eMPC-sc adds S, lambda_sc (multiplier of (11g), "price of stability"), descent_margin and
        descent_ok; the margin is nan and descent_ok True when there is nothing to certify (k = 0).
        """
        nan = math.nan
        d = {"status": outcome.status, "success": outcome.success, "fallback": not outcome.success,
             "iterations": outcome.iterations, "solve_time": outcome.solve_time}
        for key in ("objective", "V", "Lec_pred", "slack_state_max", "slack_end_max"):
            d[key] = getattr(plan, key) if plan else nan
        if self.formulation.stabilizing:
            margin = nan
            if plan is not None and sc is not None:  # (10)+(11g): V_k - V_{k-1} + delta Ltr_{k-1} - S_k <= 0
                margin = plan.V - sc[0] + self.formulation.delta * sc[1] - plan.S
            d.update(S=plan.S if plan else nan, lambda_sc=plan.lambda_sc if outcome.success else nan,
                     descent_margin=margin, descent_ok=bool(math.isnan(margin) or margin <= self.descent_tol))
        nx, nu, N = self.ocp.nx, self.ocp.nu, self.ocp.N
        d["pred_x"] = plan.x if plan else np.full((N + 1, nx), nan)
        d["pred_u"] = plan.u if plan else np.full((N, nu), nan)
        return d

    def _check_safe_input(self, u: np.ndarray) -> np.ndarray:
        """The safe input as a float array of shape (nu,) within the hard input bounds."""
        pb = self.ocp.problem
        u = np.asarray(u, dtype=float).reshape(-1)
        if u.shape != (self.ocp.nu,) or np.any(u < pb.u_lb) or np.any(u > pb.u_ub):
            raise OptionError(f"MPC {self.name!r}: safe_input={u} must have shape ({self.ocp.nu},) and lie "
                              f"in [{pb.u_lb}, {pb.u_ub}]")
        return u

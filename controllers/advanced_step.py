"""`AdvancedStepMPC`: any formulation, eMPC-sc (11) included, solved in the background at the predicted state.

Zavala & Biegler (2009): after u_k is applied, predict x_hat_{k+1} with the controller's model (integrated by
CVODES, or one Radau element: `prediction`), solve the NLP there warm (the (11g) data V_k, Ltr(x_k, u_k) are known
by then) and factorize its barrier KKT system (controllers.sensitivity). When x_{k+1} is measured, the online call
only corrects: u_{k+1} = clip(u_0* + K (x_{k+1} - x_hat_{k+1})), K = du_0/dx_0, the correction cut back
(`safeguard`) while the model, from x_{k+1}, predicts it to break the soft bounds (11d) further than none.
The V recursion (10) runs on the applied plan: the solution moved to the measured state by the same sensitivity,
with the applied input in v_0.
The master (cosim.master, timing "advanced-step") times the background call against the next sample.

With `lookahead` M > 1 (the parallel multi-step variant of Yang & Biegler, amsNMPC), a background solve may take
up to M samples: after u_k it solves at x_hat_{k+M}, predicted through u_k and the applied plan's next inputs,
and its result gives u_{k+M}; in real time up to M such solves run at once, one processor each. The inputs of
k = 1..M-1, before the first of them is due, are the shifted plan with its gain, as after a miss.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace
from typing import Any, Callable, Mapping

import numpy as np

from controllers.backup import AdoptedFactorization, BackupNLP
from controllers.formulations import Formulation
from controllers.mpc import MPC, check_sampling
from controllers.ocp import PREDICTIONS, STOPPED, Iterate, OCPProblem, Outcome, Plan, Prediction, SolverOptions
from controllers.recursion import SCData
from controllers.sensitivity import LINEAR_SOLVER, BarrierKKT, KKTFactorization
from cosim.errors import ControllerError, OptionError

CONSTR_VIOL_TOL = 1e-4  # IPOPT's default constr_viol_tol: the feasibility it asks of a converged point
STOPPED_FEASIBLE = "stopped_feasible"  # the status of a stopped solve whose iterate meets that tolerance
PREDICTION_FAILED = "prediction_failed"  # the status of a background step whose x_hat could not be predicted
STEP_FRACTIONS = (1.0, 0.5, 0.25, 0.125)  # of the correction K dx, tried in turn by the safeguard; then none
SAFEGUARD_TOL = 1e-6  # default violation of the soft bounds a correction may add to the uncorrected input's
BACKUP_RESERVE = 20.0  # [s] of a budgeted background call left to the backup NLP (the train's: 4-19 s warm)


@dataclass(frozen=True)
class Prepared:
    """A background result: the plan solved at x_hat, its KKT factorization, the gain K (nu x nx), IPOPT's outcome.

    `sc`: the (11g) data the NLP was solved with (None at k = 0).
    """

    x_hat: np.ndarray
    plan: Plan
    factorization: KKTFactorization | AdoptedFactorization | None
    K: np.ndarray
    outcome: Outcome
    sc: SCData | None


def solver_options(options: SolverOptions) -> SolverOptions:
    """The IPOPT settings AdvancedStepMPC solves with: `options`, ending at IPOPT's own final iterate, not projected
    onto the given bounds, whose distances to the relaxed bounds are the barrier weights of the KKT system the gain
    comes from (controllers.sensitivity); the applied inputs are clipped into the bounds instead."""
    return replace(options, extra={**options.extra, "honor_original_bounds": "no"})


class AdvancedStepMPC:
    """Advanced-step NMPC of one formulation (module docstring); a BackgroundController for cosim.master.

    It holds one `MPC` (`mpc`) and runs its OCP in two phases, as acados runs RTI's preparation and feedback on
    one solver: `background` prepares (solve at x_hat, factorize, gain), `control` feeds back (correct, clip).
    V_k and Ltr(x_k, u_k) of (10)-(11g) live in `mpc.recursion` (controllers.recursion), advanced here with the
    applied plan.
    `lookahead`: M, the samples a background solve may take (module docstring; the master's deadline).
    `prediction`: how x_hat is advanced (CollocationOCP.predict): "integrator" (default) for a continuous plant such
    as an FMU, where one Radau element of the train is 0.05 off in a holdup (docs/notes/advanced_step.md);
    "element" when the plant is the collocation model itself.
    `safeguard`: the online update applies the largest fraction tau of STEP_FRACTIONS (else 0) of K dx whose
    trajectory over the sample (the model from the measured state, `prediction`) violates the soft bounds (11d)
    by at most `safeguard` more than the uncorrected input's (None: the whole correction, always): a first-order
    step across a change of active set can empty a drum the NLP kept at its bound (docs/notes/advanced_step.md).
    It costs one prediction when the whole correction keeps inside the bounds, two when it passes otherwise.
    `options`: those of MPC (safe_input, descent_tol, measurements, start, iteration_callback). Given a budget
    (the master's advanced-step timing), a background solve stops at the iteration that would end too late for
    the KKT factorization and gain to fit (the longest so far kept in reserve); its iterate is used when it is
    feasible to IPOPT's constr_viol_tol (status "stopped_feasible": a feasible, not optimal, plan; so is one the
    user's iteration_callback stops), else it fails.
    `backup`: a formulation without (11g) (e.g. tracking (3)) whose NLP (controllers.backup) is solved at the same
    x_hat, warm from the same start, when the main one gives no plan; the main solve's budget then keeps
    `backup_reserve` seconds for it. Its plan and gain give the input (status "MAIN; backup BACKUP", not a fallback).
    A background solve that fails (its backup too), or comes after the deadline (`drop_background`), leaves the last
    applied plan shifted by one element, corrected with its own gain K (flagged "fallback"); the next background
    solve starts from the late solution, else from the applied plan (`_warm_start`).
    Diagnostics per step: the online update (du_sensitivity = tau K dx, clipped, step_fraction tau), the NLP
    behind the input (status, iterations, solve_time, factor_time), and from the background call the applied
    plan's V, objective, S and descent_margin of (10)-(11g), predictions included.
    """

    def __init__(self, problem: OCPProblem, formulation: Formulation, lookahead: int = 1,
                 prediction: Prediction = "integrator", safeguard: float | None = SAFEGUARD_TOL,
                 backup: Formulation | None = None, backup_reserve: float = BACKUP_RESERVE, **options: Any) -> None:
        if isinstance(lookahead, bool) or not isinstance(lookahead, int) or lookahead < 1:
            raise OptionError(f"AdvancedStepMPC lookahead={lookahead!r}: the samples a background solve may take, "
                              f"an integer >= 1")
        if safeguard is not None and (isinstance(safeguard, bool) or not isinstance(safeguard, (int, float))
                                      or not safeguard >= 0):
            raise OptionError(f"AdvancedStepMPC safeguard={safeguard!r}: the soft-bound violation a correction may "
                              f"add, a number >= 0, or None for no safeguard")
        if prediction not in PREDICTIONS:
            raise OptionError(f"AdvancedStepMPC prediction={prediction!r}; valid: {', '.join(PREDICTIONS)}")
        if isinstance(backup_reserve, bool) or not isinstance(backup_reserve, (int, float)) or not backup_reserve >= 0:
            raise OptionError(f"AdvancedStepMPC backup_reserve={backup_reserve!r}: the seconds of a budget left to "
                              f"the backup NLP, a number >= 0")
        self.lookahead, self.prediction, self.safeguard = lookahead, prediction, safeguard
        self._user_callback = options.pop("iteration_callback", None)
        self._stop_at: float | None = None  # perf_counter time after which the running solve must not iterate
        self._last_iterate: float | None = None  # when the running solve's last iterate was seen
        self._longest_iteration = 0.0  # [s] of the running solve so far
        self._gain_time = 0.0  # the longest KKT factorization and gain [s]: the reserve a budgeted solve leaves
        self.mpc = MPC(replace(problem, solver=solver_options(problem.solver)), formulation,
                       iteration_callback=self._watch, **options)
        self.ocp, self.formulation = self.mpc.ocp, formulation
        self.input_names, self.measurement_names = self.mpc.input_names, self.mpc.measurement_names
        self.kkt = BarrierKKT(self.ocp)
        self._u_rows = self.ocp.input_indices()[0]
        self.backup = None if backup is None else BackupNLP(self.ocp, self.ocp.problem, backup, self._over_budget)
        self.backup_reserve = float(backup_reserve)
        self.reset()

    @property
    def name(self) -> str:
        """The formulation's table label, e.g. "eMPC-sc 0.99"."""
        return self.formulation.name

    @property
    def manifest(self) -> dict:
        """The MPC's manifest with the advanced-step settings, for the run's manifest.json."""
        backup = {} if self.backup is None else {"backup": self.backup.formulation.name,
                                                 "backup_reserve": self.backup_reserve}
        return {**self.mpc.manifest, "controller": "advanced-step", "sensitivity": f"barrier KKT, {LINEAR_SOLVER}",
                "lookahead": self.lookahead, "prediction": self.prediction, "safeguard": self.safeguard,
                "budget": "stops the background NLP in time; a feasible stopped iterate is used", **backup}

    def Ltr(self, x: np.ndarray, u: np.ndarray) -> float:
        """The tracking stage cost Ltr(x, u) of (10)/(11g) (MPC.Ltr)."""
        return self.mpc.Ltr(x, u)

    @property
    def prepared(self) -> Prepared | None:
        """The newest background result, not yet applied (None before `prepare`, after a drop)."""
        return self._due.get(self._newest) if self._newest is not None else None

    def reset(self) -> None:
        """Forget the MPC's recursion and warm start, the background results and the applied plan (the next run
        starts with `prepare`)."""
        self.mpc.reset()
        self._t_prev: float | None = None
        self._due: dict[int, Prepared] = {}  # background results by the step whose input they give
        self._newest: int | None = None      # that step of the newest one
        self._last: Prepared | None = None   # the background result the last corrected input came from
        self._applied: tuple[np.ndarray, np.ndarray, np.ndarray, Plan] | None = None  # x_k, u_k, dx, base plan
        self._applied_last: Plan | None = None  # the plan applied at the last step, moved to its measured state
        self._late: Prepared | None = None  # a background result dropped at its deadline: the next solve's guess
        self._retired: list[Prepared | None] = []  # results replaced by the online call, freed by the next background

    def checkpoint(self) -> dict[str, Any]:
        """The state between two samples (cosim.checkpoint.Resumable): the MPC's (`mpc.*`: its recursion of (10)),
        the background results due (`due.K.*`), the one the last input came from (`last.*`), a late one (`late.*`),
        the applied plan (`applied.*`), the last sampling time and the longest gain time [s] (the budget's reserve).
        A result is stored as its state, iterate and IPOPT outcome; its factorization and gain are made again on
        `restore` (deterministic, the same numbers)."""
        state: dict[str, Any] = {f"mpc.{k}": v for k, v in self.mpc.checkpoint().items()}
        state["gain_time"] = self._gain_time
        if self._t_prev is not None:
            state["t_prev"] = self._t_prev
        if self._newest is not None:
            state["newest"] = self._newest
        named = {**{f"due.{due}": prep for due, prep in self._due.items()}, "last": self._last, "late": self._late}
        for name, prep in named.items():
            if prep is not None:
                state.update(_prepared_state(name, prep))
        if self._applied_last is not None:
            it = self._applied_last.iterate
            state.update({"applied.x": self._applied_last.x[0], "applied.w": it.w, "applied.lam_x": it.lam_x,
                          "applied.lam_g": it.lam_g})
        return state

    def restore(self, state: Mapping[str, Any]) -> None:
        """Bring back a `checkpoint()` after `reset()`, each stored background result factorized again."""
        self.mpc.restore({k[4:]: v for k, v in state.items() if k.startswith("mpc.")})
        self._gain_time = float(state.get("gain_time", 0.0))
        self._t_prev = float(state["t_prev"]) if "t_prev" in state else None
        self._newest = int(state["newest"]) if "newest" in state else None
        dues = sorted({int(k.split(".")[1]) for k in state if k.startswith("due.")})
        self._due = {due: self._restored(state, f"due.{due}") for due in dues}
        self._last = self._restored(state, "last") if "last.x_hat" in state else None
        self._late = self._restored(state, "late") if "late.x_hat" in state else None
        self._applied_last = (self.ocp.decode(_iterate(state, "applied"), np.array(state["applied.x"], dtype=float))
                              if "applied.w" in state else None)

    def _restored(self, state: Mapping[str, Any], name: str) -> Prepared:
        """The background result `name` of a checkpoint: its plan decoded, factorized again when it had been."""
        x_hat, it = np.array(state[f"{name}.x_hat"], dtype=float), _iterate(state, name)
        outcome = Outcome(str(state[f"{name}.status"]), bool(state[f"{name}.success"]),
                          int(state[f"{name}.iterations"]), float(state[f"{name}.solve_time"]),
                          float(state[f"{name}.primal_infeasibility"]))
        sc = (float(state[f"{name}.sc_V"]), float(state[f"{name}.sc_Ltr"])) if f"{name}.sc_V" in state else None
        plan, fac, K = self.ocp.decode(it, x_hat), None, np.zeros((self.ocp.nu, self.ocp.nx))
        if bool(state.get(f"{name}.backup", False)):
            if self.backup is None:
                raise ControllerError(f"AdvancedStepMPC {self.name!r}: the checkpoint's result {name!r} is a backup "
                                      f"NLP's, and this controller has no backup")
            fac, K = self.backup.factorized(x_hat, plan)
        elif bool(state[f"{name}.factorized"]):
            fac = self.kkt.factorize(it, self.ocp.params(x_hat, sc), self.ocp.upper_g(sc))
            K = fac.gain(self._u_rows)
        return Prepared(x_hat, plan, fac, K, outcome, sc)

    def prepare(self, t: float, y: np.ndarray) -> None:
        """The first solve, at the measured x_0 itself (x_hat_0 = x_0, (11g) left out), before the plant starts."""
        x = self.mpc.measured(y)
        guess, cold = self.mpc.guess(x)
        first = self._solve_at(x, guess, None, cold)
        if first.factorization is None:
            raise ControllerError(f"AdvancedStepMPC {self.name!r}: the first solve at x_0 failed "
                                  f"({first.outcome.status}); there is no plan to start from")
        self._due, self._newest = {0: first}, 0
        if self.safeguard is not None and self.ocp.has_soft_bounds:  # not in the first online call
            self.ocp.prepare_prediction(self.prediction)

    def control(self, k: int, t: float, y: np.ndarray) -> tuple[np.ndarray, dict]:
        """Online (the feedback phase): u = clip(u_0* + K (x - x_hat)) from the background result, or from the
        shifted plan when it is missing."""
        x = self.mpc.measured(y)
        check_sampling(self.name, self.ocp.problem.h, self._t_prev, t)
        pb, prep = self.ocp.problem, self._take_due(k)
        if prep is not None and prep.factorization is not None:
            self._retired.append(self._last)
            base = self._last = prep
            u_ref, x_ref, plan, fallback = prep.plan.u[0], prep.x_hat, prep.plan, False
        elif self._applied_last is None or self._last is None:
            raise ControllerError(f"AdvancedStepMPC {self.name!r}: control(k={k}) before prepare()")
        else:  # the background NLP failed or missed its deadline: the applied plan shifted, with its own gain
            base = self._last
            plan = self.ocp.decode(self.ocp.shift(self._applied_last.iterate), self._applied_last.x[1])
            u_ref, x_ref, fallback = plan.u[0], plan.x[0], True
        missing = "deadline_missed" if k >= self.lookahead else "none_due_yet"  # k < M: no solve was for this step
        outcome = prep.outcome if prep is not None else Outcome(missing, False, 0, math.nan)
        dx = x - x_ref
        du = base.K @ dx
        tau, u = (self._safeguarded(x, u_ref, du) if self.safeguard is not None
                  else (1.0, np.clip(u_ref + du, pb.u_lb, pb.u_ub)))
        du = tau * du
        self._applied = (x, u, np.zeros_like(dx) if fallback else dx, plan)
        self._t_prev = t
        return u.copy(), {"status": outcome.status, "success": outcome.success, "fallback": fallback,
                          "iterations": outcome.iterations, "solve_time": outcome.solve_time, "cold": False,
                          "primal_infeasibility": outcome.primal_infeasibility,
                          "factor_time": math.nan if fallback else base.factorization.factor_time,
                          "du_sensitivity": float(np.max(np.abs(du))) if du.size else 0.0,
                          "clipped": bool(np.any(u != u_ref + du)), "step_fraction": tau}

    def _take_due(self, k: int) -> Prepared | None:
        """The background result due at k; older ones are retired (none is older than its step)."""
        prep = self._due.pop(k, None)
        self._retired.extend(r for due, r in self._due.items() if due <= k)
        self._due = {due: r for due, r in self._due.items() if due > k}
        return prep

    def _safeguarded(self, x: np.ndarray, u_ref: np.ndarray, du: np.ndarray) -> tuple[float, np.ndarray]:
        """(tau, clip(u_ref + tau du)) of the class docstring's safeguard: the largest tau of STEP_FRACTIONS whose
        predicted sample breaks the soft bounds by at most `safeguard` more than tau = 0's, else (0, u_ref) clipped;
        a fraction whose prediction fails is refused, also when tau = 0's fails too."""
        pb = self.ocp.problem

        def tried(tau: float) -> tuple[np.ndarray, float]:
            u = np.clip(u_ref + tau * du, pb.u_lb, pb.u_ub)
            try:
                return u, self.ocp.soft_violation(self.ocp.trajectory(x, u, self.prediction))
            except RuntimeError:  # the model's integration failed under this input: worse than any violation
                return u, math.inf

        if not np.any(du) or not self.ocp.has_soft_bounds:
            return 1.0, np.clip(u_ref + du, pb.u_lb, pb.u_ub)
        u_full, v_full = tried(STEP_FRACTIONS[0])
        if v_full == 0.0:  # inside the bounds: no smaller step can do better, so no need to predict tau = 0
            return STEP_FRACTIONS[0], u_full
        u0, v0 = tried(0.0)
        for tau in STEP_FRACTIONS:
            u, v = (u_full, v_full) if tau == STEP_FRACTIONS[0] else tried(tau)
            if math.isfinite(v) and v <= v0 + self.safeguard:  # a failed prediction never passes (inf <= inf)
                return tau, u
        return 0.0, u0

    def _watch(self, w: np.ndarray, f: float, g: np.ndarray) -> bool:
        """IPOPT's iteration callback of the NLP: `_over_budget`, and the user's callback, if any, which sees every
        iterate and may stop the solve too."""
        stop = bool(self._user_callback(w, f, g)) if self._user_callback is not None else False
        return self._over_budget(w, f, g) or stop

    def _over_budget(self, w: np.ndarray, f: float, g: np.ndarray) -> bool:
        """IPOPT's iteration callback of the budget (the backup NLP's own): stop when another iteration as long as
        the longest so far would pass `_stop_at`."""
        if self._stop_at is None:
            return False
        now = time.perf_counter()
        if self._last_iterate is not None:
            self._longest_iteration = max(self._longest_iteration, now - self._last_iterate)
        self._last_iterate = now
        return now + self._longest_iteration > self._stop_at

    def background(self, k: int, t: float, final: bool, budget: float | None = None) -> dict:
        """After u_k is applied (the preparation phase): the applied plan's V (10) and certificate, then (unless
        final) the NLP for k + M, stopped in time for its gain when `budget` [wall s, from this call] is given
        (class docstring)."""
        started = time.perf_counter()
        if self._applied is None:
            raise ControllerError(f"AdvancedStepMPC {self.name!r}: background(k={k}) before control()")
        self._retired.clear()  # the factorizations replaced online are freed here (PARDISO: ~27 ms on the train)
        x, u, dx, plan = self._applied
        applied, moved = self._applied_plan(x, u, dx, plan)
        self._applied_last = applied
        recursion = self.mpc.recursion
        d = self.mpc.diagnostics(Outcome("", True, 0, 0.0), applied, recursion.data)  # certified against (11g)_k
        d = {key: d[key] for key in d if key not in ("status", "success", "fallback", "iterations", "solve_time")}
        d["plan_moved"] = moved
        recursion.advance(applied.V, x, u)  # (10): V_k of the applied plan, and Ltr(x_k, u_k)
        if not final:
            sc = recursion.data if self.formulation.stabilizing else None
            stop_at = None if budget is None else started + budget - self._gain_time
            self._due[k + self.lookahead] = self._solve_ahead(x, u, applied, sc, stop_at)
            self._newest = k + self.lookahead
        return d

    def _solve_ahead(self, x: np.ndarray, u: np.ndarray, applied: Plan, sc: SCData | None,
                     stop_at: float | None) -> Prepared:
        """The NLP for k + M at x_hat_{k+M}, predicted from (x_k, u_k) through the applied plan's next inputs, warm
        from `_warm_start`; it stops iterating at perf_counter time `stop_at` (None: never). A failed prediction
        gives no NLP: a fallback."""
        M = self.lookahead
        late, self._late = self._late, None
        try:
            x_hat = self.ocp.predict(x, u, self.prediction)
            for j in range(1, M):  # through the applied plan's next inputs to x_hat_{k+M}
                x_hat = self.ocp.predict(x_hat, applied.u[j], self.prediction)
        except RuntimeError as e:  # the model cannot be integrated there: no NLP, u_{k+M} is a fallback
            why = str(e).strip().splitlines()[-1]
            return Prepared(x, applied, None, np.zeros((self.ocp.nu, self.ocp.nx)),
                            Outcome(f"{PREDICTION_FAILED}: {why}", False, 0, math.nan), sc)
        reserve = self.backup_reserve if self.backup is not None else 0.0
        start = self._warm_start(applied, late)
        prep = self._budgeted(lambda: self._solve_at(x_hat, start, sc, False),
                              None if stop_at is None else stop_at - reserve)
        if prep.factorization is not None or self.backup is None:
            return prep
        return self._budgeted(lambda: self._solve_backup(prep, start), stop_at)

    def _budgeted(self, solve: Callable[[], Prepared], stop_at: float | None) -> Prepared:
        """`solve()` with IPOPT stopped by `_watch` in time for `stop_at` (perf_counter time; None: never)."""
        self._stop_at = stop_at
        try:
            return solve()
        finally:
            self._stop_at = self._last_iterate = None
            self._longest_iteration = 0.0

    def _usable(self, outcome: Outcome) -> Outcome:
        """A solve stopped by the budget at an iterate feasible to IPOPT's constr_viol_tol is used: stopped_feasible."""
        tol = float(self.ocp.problem.solver.extra.get("constr_viol_tol", CONSTR_VIOL_TOL))
        if outcome.status.endswith(STOPPED) and outcome.primal_infeasibility <= tol:
            return replace(outcome, status=outcome.status[:-len(STOPPED)] + STOPPED_FEASIBLE, success=True)
        return outcome

    def _solve_backup(self, main: Prepared, start: Iterate) -> Prepared:
        """The backup NLP at the main solve's x_hat from its start, factorized: the plan for this step's input when
        it succeeds (or stops feasible), else the failed main result with both statuses."""
        outcome, plan = self.backup.solve(main.x_hat, start, main.outcome)
        outcome = self._usable(outcome)
        fac, K = None, main.K
        if outcome.success:
            t0 = time.perf_counter()
            try:
                fac, K = self.backup.factorized(main.x_hat, plan)
            except ControllerError as e:
                outcome = replace(outcome, status=f"{outcome.status}; no sensitivity: {e}", success=False)
            self._gain_time = max(self._gain_time, time.perf_counter() - t0)
        if fac is None:
            return replace(main, outcome=outcome)
        return Prepared(main.x_hat, plan, fac, K, outcome, main.sc)

    def _warm_start(self, applied: Plan, late: Prepared | None) -> Iterate:
        """The guess of the background NLP: a late solution shifted (solved one step before this target), else the
        applied plan shifted M times (a stopped solve's last iterate is not used: docs/notes/solver-levers.md)."""
        if late is not None and late.outcome.success:
            return self.ocp.shift(late.plan.iterate)
        start = applied.iterate
        for _ in range(self.lookahead):
            start = self.ocp.shift(start)
        return start

    def drop_background(self) -> None:
        """The newest background result came after its deadline: its input comes from the shifted applied plan.

        The late NLP solution (at x_hat_{k+M}) is not applied, but, shifted, it is the next background solve's
        initial guess: closer to that NLP's optimum than the shifted fallback plan, so a miss does not feed the next.
        """
        self._late = self._due.pop(self._newest, None) if self._newest is not None else None
        self._newest = None

    def _applied_plan(self, x: np.ndarray, u: np.ndarray, dx: np.ndarray, plan: Plan) -> tuple[Plan, bool]:
        """The plan moved to the measured state by the sensitivity (first order), with the applied input as v_0,
        and whether it moved (not after a fallback, nor when the forward solve fails its residual check)."""
        w, moved = plan.iterate.w.copy(), False
        if self._last is not None and self._last.factorization is not None and np.any(dx):
            try:
                w += self._last.factorization.dw(dx)
                moved = True
            except ControllerError:
                pass  # recorded as plan_moved = False; V is then that of the unmoved plan
        w[self._u_rows] = u
        return self.ocp.decode(replace(plan.iterate, w=w), x), moved

    def _solve_at(self, x_hat: np.ndarray, guess: Iterate, sc: SCData | None,
                  cold: bool) -> Prepared:
        """Solve at x_hat and factorize there. Without a factorization (IPOPT failed, or the KKT system is singular
        or ill-conditioned) the result is not usable: the next input falls back on the applied plan."""
        outcome, plan = self.ocp.solve(x_hat, guess, sc, cold=cold)
        outcome = self._usable(outcome)
        fac, K = None, np.zeros((self.ocp.nu, self.ocp.nx))
        if outcome.success:
            t0 = time.perf_counter()
            try:
                fac = self.kkt.factorize(plan.iterate, self.ocp.params(x_hat, sc), self.ocp.upper_g(sc))
                K = fac.gain(self._u_rows)
            except ControllerError as e:
                fac, outcome = None, replace(outcome, status=f"{outcome.status}; no sensitivity: {e}", success=False)
            self._gain_time = max(self._gain_time, time.perf_counter() - t0)
        return Prepared(x_hat, plan, fac, K, outcome, sc)


def _prepared_state(name: str, prep: Prepared) -> dict[str, Any]:
    """A background result as checkpoint entries under `name`: x_hat, the plan's iterate, IPOPT's outcome, the (11g)
    data and whether it was factorized (its plan starts at x_hat: the solve's, or the applied plan a failed
    prediction left at the measured state)."""
    it, o = prep.plan.iterate, prep.outcome
    state = {"x_hat": prep.x_hat, "w": it.w, "lam_x": it.lam_x, "lam_g": it.lam_g, "status": o.status,
             "success": o.success, "iterations": o.iterations, "solve_time": o.solve_time,
             "primal_infeasibility": o.primal_infeasibility, "factorized": prep.factorization is not None,
             "backup": isinstance(prep.factorization, AdoptedFactorization)}
    if prep.sc is not None:
        state.update(sc_V=prep.sc[0], sc_Ltr=prep.sc[1])
    return {f"{name}.{key}": value for key, value in state.items()}


def _iterate(state: Mapping[str, Any], name: str) -> Iterate:
    """The iterate stored under `name` in a checkpoint."""
    return Iterate(*(np.array(state[f"{name}.{k}"], dtype=float) for k in ("w", "lam_x", "lam_g")))

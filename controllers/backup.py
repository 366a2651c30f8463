"""`BackupNLP`: a second formulation's NLP that advanced-step MPC solves at the same x_hat when its own NLP gives no
plan within the budget (stopped infeasible, or failed), so that the input comes from a finished solve, not from the
shifted old plan.

On the train the economic NLP (11) needs 25-90 IPOPT iterations of about 1 s, the tracking NLP (3) 4-28 from the
same warm start (docs/notes/solver-levers.md): a backup that fits the part of the sample the main solve leaves. Its
plan is carried in the main NLP's layout (CollocationOCP.adopt: S = 0), its gain is its own KKT system's.
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np

from controllers.formulations import Formulation
from controllers.ocp import CollocationOCP, IterationCallback, Iterate, OCPProblem, Outcome, Plan
from controllers.sensitivity import BarrierKKT, KKTFactorization
from cosim.errors import OptionError


class AdoptedFactorization:
    """The backup NLP's KKT factorization seen from the main NLP: primal changes dw with the entries only the main
    NLP has (eMPC-sc's S, the last variable) left at 0."""

    def __init__(self, factorization: KKTFactorization, n_w: int) -> None:
        self.factorization, self.n_w, self.factor_time = factorization, n_w, factorization.factor_time

    def dw(self, dx: np.ndarray) -> np.ndarray:
        """First-order change of the main NLP's w for a change dx of x_k (KKTFactorization.dw, padded)."""
        d = self.factorization.dw(dx)
        return np.concatenate([d, np.zeros(self.n_w - d.size)])


class BackupNLP:
    """The NLP of `formulation` (not stabilizing: it needs no (11g) data) on the main OCP's problem, solved warm
    from the main solve's start and factorized for its gain; `iteration_callback` sees its iterates (and may stop
    it, as the advanced-step budget does)."""

    def __init__(self, main: CollocationOCP, problem: OCPProblem, formulation: Formulation,
                 iteration_callback: IterationCallback | None = None) -> None:
        if formulation.stabilizing:
            raise OptionError(f"AdvancedStepMPC backup={formulation.name!r}: a backup NLP must not carry (11g) "
                              f"(its data are the main NLP's); give a formulation without delta, e.g. tracking (3)")
        self.main, self.formulation = main, formulation
        self.ocp = CollocationOCP(problem, formulation, iteration_callback=iteration_callback)
        self.kkt = BarrierKKT(self.ocp)
        self._u_rows = self.ocp.input_indices()[0]

    def solve(self, x_hat: np.ndarray, start: Iterate, main: Outcome) -> tuple[Outcome, Plan]:
        """The backup NLP at x_hat from the main solve's `start`; the outcome's status names both solves ("MAIN;
        backup BACKUP"), its solve time is their sum, and the plan is in the main NLP's layout."""
        outcome, plan = self.ocp.solve(x_hat, self.ocp.adopt(start), None, cold=False)
        outcome = replace(outcome, status=f"{main.status}; backup {outcome.status}",
                          solve_time=main.solve_time + outcome.solve_time)
        return outcome, self.main.decode(self.main.adopt(plan.iterate), x_hat)

    def factorized(self, x_hat: np.ndarray, plan: Plan) -> tuple[AdoptedFactorization, np.ndarray]:
        """The KKT factorization at a backup plan (main layout) and its gain K = du_0/dx_0 (nu x nx); raises
        ControllerError as BarrierKKT.factorize does."""
        it = self.ocp.adopt(plan.iterate)
        fac = self.kkt.factorize(it, self.ocp.params(x_hat, None), self.ocp.upper_g(None))
        return AdoptedFactorization(fac, self.main.n_w), fac.gain(self._u_rows)

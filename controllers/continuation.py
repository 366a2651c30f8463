"""Continuation: reach a hard first solve through a path of easier formulations, each warm from the last.

The pure economic NLP of the distillation train (Economic, and eMPC-sc at k = 0 where (11g) is left out)
stalls from a cold start, while eMPC-reg (8) converges; lowering omega from eMPC-reg to 0 in steps keeps
every solve close to the previous solution (docs/notes/solver.md). The result seeds `MPC(start=...)`.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Callable, Sequence

import numpy as np

from controllers.formulations import Formulation
from controllers.ocp import CollocationOCP, Iterate, OCPProblem, Outcome, SolverOptions


@dataclass(frozen=True)
class ContinuationStep:
    """One solve of the path: the formulation's name and IPOPT's outcome."""

    name: str
    outcome: Outcome


def continuation(problem: OCPProblem, path: Sequence[Formulation], target: Formulation,
                 x: np.ndarray, target_solver: SolverOptions | None = None,
                 on_step: Callable[[ContinuationStep], None] | None = None
                 ) -> tuple[Iterate | None, list[ContinuationStep]]:
    """Solve `path` then `target` at state x (no (11g): a first solve), each from the previous solution.

    path[0] starts from the cold guess; `target_solver` replaces problem.solver for the target's solve;
    `on_step` sees each step as it finishes (progress of a path that can take many minutes).
    Returns the target's solution in the target's NLP layout (None when a solve fails; the steps say which)
    and every step's outcome.
    """
    steps: list[ContinuationStep] = []
    previous: Iterate | None = None
    for form in [*path, target]:
        last = form is target and target_solver is not None
        ocp = CollocationOCP(replace(problem, solver=target_solver) if last else problem, form)
        guess = ocp.cold_guess(x) if previous is None else ocp.adopt(previous)
        outcome, plan = ocp.solve(x, guess, None, cold=previous is None)
        steps.append(ContinuationStep(form.name, outcome))
        if on_step is not None:
            on_step(steps[-1])
        if not outcome.success:
            return None, steps
        previous = plan.iterate
    return previous, steps

"""Steady-state economic optimization, paper eq. (6): min Lec(x, u) s.t. 0 = f(x, u, p), x in X, u in U.

Its solution (x_ss, u_ss, Lss) is the target of tracking MPC, the end point of the economic formulations and
the offset of the accumulated costs sum_k (Lec - Lss); its multipliers give the eMPC-reg rotation (Sec. 4).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Callable, Mapping

import casadi as ca
import numpy as np

from cosim.errors import OptionError, VariableError
from fmus.model import ModelDefinition

StageCost = Callable[[ca.SX, ca.SX, ca.SX], ca.SX]
Bounds = Mapping[str, tuple[float, float]]

IPOPT_DEFAULTS = {"ipopt.tol": 1e-8, "ipopt.print_level": 0, "ipopt.sb": "yes", "print_time": False}


@dataclass(frozen=True)
class SteadyState:
    """A solution of (6): states x, all model inputs u, Lss = Lec(x, u), IPOPT status and multipliers.

    `multipliers` has "f" (of 0 = f(x, u, p), CasADi sign: grad Lec + J_f' lam_f + ... = 0), "outputs"
    (of the output bounds, in the order given), "x" and "u" (of the simple bounds, fixed values included).
    """

    x: np.ndarray
    u: np.ndarray
    Lss: float
    status: str
    success: bool
    iterations: int
    solve_time: float
    multipliers: dict[str, np.ndarray]
    state_names: tuple[str, ...]
    input_names: tuple[str, ...]

    def as_dict(self) -> dict[str, float]:
        """States and inputs by FMI name, for result files."""
        return {**dict(zip(self.state_names, map(float, self.x))),
                **dict(zip(self.input_names, map(float, self.u)))}


def _bound_vectors(names: list[str], bounds: Bounds, fixed: Mapping[str, float],
                   what: str) -> tuple[np.ndarray, np.ndarray]:
    """Lower/upper bound vectors over `names`; a fixed value sets both bounds (IPOPT removes the variable)."""
    lb, ub = np.full(len(names), -math.inf), np.full(len(names), math.inf)
    index = {n: i for i, n in enumerate(names)}
    for name, (lo, hi) in bounds.items():
        if name not in index:
            raise VariableError(f"bound on unknown {what} '{name}'; valid: {', '.join(names)}")
        if lo > hi:
            raise OptionError(f"bound on {what} '{name}' is empty: {lo} > {hi}")
        lb[index[name]], ub[index[name]] = lo, hi
    for name, value in fixed.items():
        if name in index:
            lb[index[name]] = ub[index[name]] = value
    return lb, ub


def solve_steady_state(model: ModelDefinition, Lec: StageCost, *,
                       x_bounds: Bounds | None = None, u_bounds: Bounds | None = None,
                       output_bounds: Bounds | None = None, fixed: Mapping[str, float] | None = None,
                       p: Mapping[str, float] | None = None, x_guess: np.ndarray | None = None,
                       u_guess: np.ndarray | None = None, options: Mapping | None = None) -> SteadyState:
    """Solve (6) for `model` with IPOPT (SX, exact Hessian); Lec(x, u, p) takes the model's full input vector.

    Bounds map state, input or extra-output names to (lo, hi) (use +-inf for one side); `fixed` pins states
    or inputs (disturbances, undetermined levels) to values; `p` overrides parameter start values;
    the guesses default to the model's start values. `options` are passed to nlpsol over IPOPT_DEFAULTS.
    """
    fixed = dict(fixed or {})
    known = set(model.state_names) | set(model.input_names)
    unknown = sorted(set(fixed) - known)
    if unknown:
        raise VariableError(f"model '{model.name}': cannot fix {unknown}; only states and inputs can be fixed")
    params = model.p0
    for name, value in (p or {}).items():
        if name not in model.parameter_names:
            raise VariableError(f"model '{model.name}' has no parameter '{name}'; valid: "
                                f"{', '.join(model.parameter_names)}")
        params[model.parameter_names.index(name)] = value

    x, u, psym = model.symbols()
    nx = x.numel()
    w = ca.vertcat(x, u)
    out_names = model.extra_output_names
    ob = dict(output_bounds or {})
    for name in ob:
        if name not in out_names:
            raise VariableError(f"model '{model.name}' has no output '{name}'; valid: {', '.join(out_names)}")
    y = model.output_function()(x, u, psym)
    g = ca.vertcat(model.ode_function()(x, u, psym),                       # (6b): 0 = f(x, u, p)
                   *[y[out_names.index(n)] for n in ob])                    # (6c): output part of X
    lbg = np.concatenate([np.zeros(nx), [lo for lo, _ in ob.values()]])
    ubg = np.concatenate([np.zeros(nx), [hi for _, hi in ob.values()]])
    xl, xu = _bound_vectors(model.state_names, x_bounds or {}, fixed, "state")
    ul, uu = _bound_vectors(model.input_names, u_bounds or {}, fixed, "input")

    guess = np.concatenate([model.x0 if x_guess is None else np.asarray(x_guess, float),
                            model.u0 if u_guess is None else np.asarray(u_guess, float)])
    lbw, ubw = np.concatenate([xl, ul]), np.concatenate([xu, uu])
    guess = np.where(lbw == ubw, lbw, guess)
    solver = ca.nlpsol("steady_state", "ipopt",
                       {"x": w, "p": psym, "f": Lec(x, u, psym), "g": g},   # (6a): min Lec
                       {**IPOPT_DEFAULTS, **dict(options or {})})
    t0 = time.perf_counter()
    sol = solver(x0=guess, p=params, lbx=lbw, ubx=ubw, lbg=lbg, ubg=ubg)
    elapsed = time.perf_counter() - t0
    stats = solver.stats()
    wopt = np.array(sol["x"]).ravel()
    lam_g, lam_w = np.array(sol["lam_g"]).ravel(), np.array(sol["lam_x"]).ravel()
    return SteadyState(
        x=wopt[:nx], u=wopt[nx:], Lss=float(sol["f"]), status=stats["return_status"],
        success=bool(stats["success"]), iterations=int(stats["iter_count"]), solve_time=elapsed,
        multipliers={"f": lam_g[:nx], "outputs": lam_g[nx:], "x": lam_w[:nx], "u": lam_w[nx:]},
        state_names=tuple(model.state_names), input_names=tuple(model.input_names))

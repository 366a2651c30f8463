"""Advanced-step eMPC against the ideal and the delayed controller, on one FMU plant and one noise realization.

    python benchmarks/advanced_step.py --system cstr|distillation [--steps K] [--conditions nominal|uncertain]
                                       [--start-dir DIR] --json F

Three loops of the same formulation (CSTR: eMPC-sc 0.99, distillation: eMPC-sc 0.9) with a tick of 1 s:
`ideal` (u_k at t_k, MPC), `advanced-step` (AdvancedStepMPC: NLP in the background at the predicted state,
sensitivity update online) and `delayed` (MPC, u_k at t_k + its measured solve time). Reported: online latency,
background time and deadline misses of the advanced-step loop; the accumulated cost sum_k (Lec - Lss) of each
loop with each stage weighted by the time each input was held; u_error_vs_ideal, the applied advanced-step input
against an exact re-solve at the same measured state and (11g) data; and sensitivity_check, the gain K at the first
solve against central finite differences of re-solves along random directions (docs/advanced_step.md).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import casadi as ca
import numpy as np

from controllers import cstr as C
from controllers import distillation as D
from controllers.advanced_step import AdvancedStepMPC
from controllers.formulations import Formulation
from controllers.mpc import MPC
from controllers.ocp import Iterate, OCPProblem
from cosim.disturbances import Realization
from cosim.master import run_closed_loop
from cosim.plants.base import Plant
from cosim.plants.fmu import FMUPlant
from cosim.results import Result, write_json_atomic
from cosim.timing import Timing
from fmus import distillation
from fmus.build import build_fmu

TICK_S = 1.0          # the master's tick [s]: delays are counted in whole seconds
FD_DIRECTIONS = 3     # random directions of the finite-difference check


@dataclass
class System:
    """One case study: its plant, problem, formulation, start, noise, stage cost and the Table's Lss."""

    name: str
    plant: Callable[[], Plant]
    problem: OCPProblem
    formulation: Formulation
    start_values: dict
    noise: Callable[[], Realization]
    Lec: Callable[[np.ndarray, np.ndarray], float]
    Lss: float
    start: Iterate | None = None
    safe_input: np.ndarray | None = None


def cstr_system() -> System:
    from scenarios import cstr_common as CC
    form = C.table2_formulations()[5]  # eMPC-sc 0.99
    Lec = ca.Function("Lec", [x := ca.SX.sym("x", 2), u := ca.SX.sym("u", 1)], [C.Lec(x, u)])
    return System("cstr", lambda: CC.make_plant("fmu"), C.problem(), form, dict(CC.START),
                  lambda: CC.noise(0), lambda x, u: float(Lec(x, u)), C.LSS)


def distillation_system(start_dir: Path, max_cpu_time: float) -> System:
    from scenarios import distillation_table4 as T4
    form = next(f for f in D.table4_formulations() if f.name == "eMPC-sc 0.9")
    start, _ = T4.economic_start(start_dir, max_cpu_time, D.N, "literal")
    if start is None:
        raise SystemExit(f"the first solve (continuation) did not converge; see {start_dir}/economic_start.json")
    return System("distillation", lambda: FMUPlant(build_fmu(distillation.definition())),
                  D.problem(solver=D.solver_options(form, max_cpu_time)), form, T4.start_values(),
                  lambda: T4.noise(7), lambda x, u: float(D.Lec(None, u)), D.LSS, start, D.U_SS)


def held_cost(res: Result, system: System, names: list[str]) -> float:
    """sum_k (Lec - Lss), each stage split between u_{k-1} (held for applied_delay) and u_k (the rest)."""
    x = np.column_stack([res.output(n) for n in names])
    u = np.column_stack([res.input(n) for n in system.problem.model.input_names])
    f = np.nan_to_num(res.diagnostics["applied_delay"]) / system.problem.h
    total = 0.0
    for k in range(res.n_steps):
        now = system.Lec(x[k], u[k]) - system.Lss
        before = system.Lec(x[k], u[k - 1]) - system.Lss if k else now
        total += f[k] * before + (1 - f[k]) * now
    return total


def exact_inputs(ctrl: AdvancedStepMPC, res: Result, start: Iterate | None) -> np.ndarray:
    """The NLP's u_0 at each measured state of the advanced-step run, with the (11g) data that run used."""
    ocp, names = ctrl.ocp, ctrl.measurement_names
    X = np.column_stack([res.output(n) for n in names])
    U = np.column_stack([res.input(n) for n in ctrl.input_names])
    V = res.diagnostics["V"]
    guess, out = (None if start is None else ocp.adopt(start)), []
    for k in range(res.n_steps):
        sc = (float(V[k - 1]), ctrl.Ltr(X[k - 1], U[k - 1])) if k and ctrl.formulation.stabilizing else None
        outcome, plan = ocp.solve(X[k], guess if guess is not None else ocp.cold_guess(X[k]), sc,
                                  cold=guess is None)
        out.append(plan.u[0] if outcome.success else np.full(ocp.nu, np.nan))
        guess = ocp.shift(plan.iterate)
    return np.array(out)


def sensitivity_check(ctrl: AdvancedStepMPC, x0: np.ndarray, seed: int = 0) -> float:
    """max over random directions d of |K d - FD d| / |FD d|, FD: central differences of re-solves at the first
    solve (at x0, (11g) left out), each direction scaled by the state magnitudes and to move u_0 by about 1e-2."""
    ocp = ctrl.ocp
    ctrl.prepare(0.0, x0)
    guess, K = ctrl.prepared.plan.iterate, ctrl.prepared.K
    scale = np.maximum(np.abs(x0), 1e-2)
    rng, worst = np.random.default_rng(seed), 0.0
    for _ in range(FD_DIRECTIONS):
        d = scale * rng.standard_normal(x0.size)
        d *= 1e-2 / max(np.linalg.norm(K @ d), 1e-12)   # a step that moves u_0 by about 1e-2
        up, um = (ocp.solve(x0 + s * d, guess, None, cold=False)[1].u[0] for s in (1.0, -1.0))
        fd = (up - um) / 2
        worst = max(worst, float(np.linalg.norm(K @ d - fd) / max(np.linalg.norm(fd), 1e-300)))
    return worst


def run(system: System, steps: int, uncertain: bool) -> dict:
    plant = system.plant()
    w = system.noise() if uncertain else None
    substeps = round(system.problem.h * 60.0 / TICK_S)  # both models run in minutes
    names = list(system.problem.model.state_names)
    options = dict(sample_time=system.problem.h, n_steps=steps, disturbances=w, substeps=substeps,
                   start_values=system.start_values)
    results, wall = {}, {}
    for label, cls, mode in (("ideal", MPC, "ideal"), ("advanced_step", AdvancedStepMPC, "advanced-step"),
                             ("delayed", MPC, "delayed")):
        ctrl = cls(system.problem, system.formulation, start=system.start, safe_input=system.safe_input)
        t0 = time.perf_counter()
        print(f"{system.name}: {label} loop ...", file=sys.stderr, flush=True)
        results[label] = (ctrl, run_closed_loop(plant, ctrl, timing=Timing(mode, time_unit=60.0), **options))
        wall[label] = time.perf_counter() - t0
    ctrl, res = results["advanced_step"]
    d = res.diagnostics
    print(f"{system.name}: re-solves at the measured states and finite differences ...", file=sys.stderr, flush=True)
    exact = exact_inputs(ctrl, res, system.start)
    ctrl.reset()
    rel = sensitivity_check(ctrl, np.array([system.start_values[n] for n in names]))
    applied = np.column_stack([res.input(n) for n in ctrl.input_names])
    return {"system": system.name, "formulation": system.formulation.name, "sample_time_s": system.problem.h * 60.0,
            "steps": steps, "conditions": "uncertain" if uncertain else "nominal", "tick_s": TICK_S,
            "online_latency_s": {"median": float(np.median(d["online_latency"])), "max": float(d["online_latency"].max())},
            "background_s": {"median": float(np.median(d["background_time"][:-1])),
                             "max": float(d["background_time"][:-1].max())},
            "deadline_misses": int(np.sum(~d["deadline_met"])),
            "fallbacks": int(np.sum(d["fallback"])),
            "cost": {k: held_cost(r, system, names) for k, (_, r) in results.items()},
            "u_error_vs_ideal": {"max": float(np.nanmax(np.abs(applied - exact)))},
            "sensitivity_check": {"max_rel_error": rel},
            "delayed_latency_s": {"median": float(np.median(results["delayed"][1].diagnostics["online_latency"][1:])),
                                  "max": float(results["delayed"][1].diagnostics["online_latency"][1:].max())},
            "descent_margin_max": {k: float(np.nanmax(r.diagnostics["descent_margin"])) for k, (_, r) in results.items()},
            "wall_s": wall}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--system", choices=("cstr", "distillation"), required=True)
    parser.add_argument("--steps", type=int, default=10, help="sampling intervals (default 10, the tables' sums)")
    parser.add_argument("--conditions", choices=("nominal", "uncertain"), default="uncertain")
    parser.add_argument("--start-dir", type=Path, default=Path("results/table4"),
                        help="where the distillation first solve is stored (economic_start.npz; computed if absent)")
    parser.add_argument("--max-cpu-time", type=float, default=1800.0, help="IPOPT budget per solve [s]")
    parser.add_argument("--json", type=Path, required=True, metavar="F")
    args = parser.parse_args(argv)
    if args.steps < 1:
        parser.error(f"--steps {args.steps}: must be >= 1")
    system = cstr_system() if args.system == "cstr" else distillation_system(args.start_dir, args.max_cpu_time)
    out = run(system, args.steps, args.conditions == "uncertain")
    args.json.parent.mkdir(parents=True, exist_ok=True)
    write_json_atomic(args.json, out)
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Benchmark: where a warm eMPC-sc step of the distillation train spends its IPOPT iterations.

Runs eMPC-sc (delta 0.9, N = 25) on the FMU plant as a nominal Table 4 row does, from its first solve,
records every IPOPT iterate of each warm step (CollocationOCP's iteration callback) and reports, per step,
at which iteration the objective, the applied input v_0 and the whole input plan come within given
distances of their final values. An objective that settles long before the plan does marks a flat optimum: the
iterations go to moving the plan along directions that barely change the cost. It also names, per iteration, the
bound that stopped the step: a bound reached to within 1e-6 of its distance (IPOPT's fraction to the boundary
tau = 1 - mu at the warm mu of 1e-9) is one active-set change taken in that iteration.

    python benchmarks/distillation_iterates.py --start-dir results/table4 [--steps 2] [--delta 0.9] [--json FILE]

--start-dir: the --out of scenarios/distillation_table4.py, where its first solve is stored (else computed
there, 16 min).
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Sequence

import numpy as np

from controllers import distillation as D
from controllers import formulations as F
from controllers.mpc import MPC
from cosim.master import run_closed_loop
from fmus import distillation
from scenarios import distillation_study as S

OBJECTIVE_RTOL = 1e-4   # |f_j - f*| <= 1e-4 |f*|: the cost is settled
INPUT_ATOLS = (1e-2, 1e-3)  # |v - v*|_inf [kmol/min]: the inputs are settled
REACHED = 1e-6          # a step that leaves a bound less than 1e-6 of its distance has run into that bound
BOUND_RELAX = 1e-8      # IPOPT's bound_relax_factor: the bounds it works with lie this far (relative) outside


class _Traced:
    """Wraps an MPC: opens one trace per solve, which the iteration callback fills with (f, w, g)."""

    def __init__(self, mpc: MPC, traces: list[list[tuple[float, np.ndarray, np.ndarray]]]):
        self.mpc, self.traces = mpc, traces
        self.input_names, self.measurement_names = mpc.input_names, mpc.measurement_names

    def reset(self) -> None:
        self.mpc.reset()

    def control(self, k, t, y):
        self.traces.append([])
        u, diag = self.mpc.control(k, t, y)
        print(f"  k={k} {diag['status']} {diag['iterations']} it {diag['solve_time']:.1f} s", flush=True)
        return u, diag


def settled_at(distance: np.ndarray, tol: float) -> int:
    """The first iteration from which `distance` stays within tol."""
    above = np.flatnonzero(distance > tol)
    return int(above[-1]) + 1 if above.size else 0


def trace_summary(trace: list[tuple[float, np.ndarray]]) -> dict:
    """Per-iteration distances to the last iterate and the iterations at which each settles."""
    f = np.array([t[0] for t in trace])
    U = np.stack([t[1] for t in trace])  # iterations x N x nu
    d_f = np.abs(f - f[-1]) / max(abs(f[-1]), 1e-12)
    d_u0 = np.abs(U[:, 0] - U[-1, 0]).max(axis=1)
    d_u = np.abs(U - U[-1]).max(axis=(1, 2))
    late = np.abs(U[settled_at(d_f, OBJECTIVE_RTOL)] - U[-1])
    return {"iterates": len(f), "objective_settled_at": settled_at(d_f, OBJECTIVE_RTOL),
            **{f"v0_settled_at_{tol:g}": settled_at(d_u0, tol) for tol in INPUT_ATOLS},
            **{f"plan_settled_at_{tol:g}": settled_at(d_u, tol) for tol in INPUT_ATOLS},
            "plan_move_after_objective_settled": float(late.max()),
            "plan_move_per_input": dict(zip(distillation.MANIPULATED, late.max(axis=0).tolist())),
            "objective_rel_distance": d_f.tolist(), "v0_distance": d_u0.tolist(), "plan_distance": d_u.tolist()}


def blocking_bounds(W: np.ndarray, G: np.ndarray, bounds: tuple[np.ndarray, ...], w_labels: Sequence[str],
                    g_labels: Sequence[str]) -> tuple[np.ndarray, list[str]]:
    """Per step j -> j+1 of a trace (W, G: iterates x n_w, n_g): the least fraction of its distance to a bound
    that any bounded variable or inequality row keeps, and the label of the one that keeps it.

    Distances are to IPOPT's relaxed bounds; a row's distance is g(w)'s, which equals IPOPT's slack for the
    linear soft-bound rows (their Newton steps are exact). Equality rows (lbg = ubg) have no distance.
    """
    lbw, ubw, lbg, ubg = bounds
    kept, labels = [], []  # per bounded side: the fraction of its distance each step keeps (steps x entries)
    for values, lb, ub, names, keep in ((W, lbw, ubw, w_labels, np.ones(lbw.shape, bool)),
                                        (G, lbg, ubg, g_labels, lbg != ubg)):
        for bound, sign in ((lb, 1.0), (ub, -1.0)):
            idx = np.flatnonzero(keep & np.isfinite(bound))
            dist = sign * (values[:, idx] - bound[idx]) + BOUND_RELAX * np.maximum(1.0, np.abs(bound[idx]))
            kept.append(dist[1:] / np.where(dist[:-1] > 0, dist[:-1], np.inf))
            labels += [names[i] for i in idx]
    ratio = np.hstack(kept)
    least = np.argmin(ratio, axis=1)
    return ratio[np.arange(len(ratio)), least], [labels[i] for i in least]


def bound_kind(label: str) -> str:
    """A CollocationOCP label without its element and Radau point: "lb_17.col1.M[41]@2" -> "lb col1.M[41]"."""
    head, _, name = label.partition(".")
    stem, _, element = head.rpartition("_")
    kind = stem if element.isdigit() else head
    return f"{kind} {name.split('@')[0]}" if name else kind


def blocking_summary(ratios: np.ndarray, labels: list[str]) -> dict:
    """How many steps ran into a bound (kept < REACHED of its distance), by the kind of bound."""
    hit = [bound_kind(lab) for r, lab in zip(ratios, labels) if r < REACHED]
    return {"steps": len(ratios), "steps_into_a_bound": len(hit),
            "by_kind": {k: hit.count(k) for k in sorted(set(hit), key=lambda k: -hit.count(k))}}


def _left(ratio: float) -> str:
    """The fraction of its distance a step left to the bound that stopped it; g(w) of the nonlinear row (11g)
    can pass its bound where IPOPT's own slack for it does not."""
    return f"{ratio:.0e} of its distance left" if ratio > 0 else "reached: g(w) at or past the bound"


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--start-dir", type=Path, required=True, help="the --out of scenarios/distillation_table4.py")
    ap.add_argument("--steps", type=int, default=2, help="closed-loop steps k = 0, 1, ...; k >= 1 are reported")
    ap.add_argument("--delta", type=float, default=0.9)
    ap.add_argument("--max-cpu-time", type=float, default=1800.0, help="IPOPT budget per solve [s]")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    if args.steps < 2:
        ap.error(f"--steps {args.steps}: need at least 2 (k = 0 starts from the stored solve; k >= 1 is traced)")
    start, _ = S.stored_first_solve(args.start_dir, D.N, "literal", args.max_cpu_time)
    form = F.stabilizing(args.delta)
    traces: list[list[tuple[float, np.ndarray, np.ndarray]]] = []  # per solve: (f, w, g) of every iterate
    mpc = MPC(D.problem(solver=D.solver_options(form, args.max_cpu_time)), form, safe_input=D.U_SS, start=start,
              iteration_callback=lambda w, f, g: traces[-1].append((f, w, g)))
    plant = S.make_plant("fmu")  # as in the scenario's nominal rows
    try:
        res = run_closed_loop(plant, _Traced(mpc, traces), sample_time=D.H, n_steps=args.steps,
                              start_values=S.start_values())
    finally:
        plant.close()
    report = {"formulation": form.name, "steps": []}
    ocp = mpc.ocp
    inputs = ocp.input_indices()
    for k, iterates in enumerate(traces[1:], start=1):
        trace = [(f, w[inputs]) for f, w, _ in iterates]
        ratios, blocked = blocking_bounds(np.stack([it[1] for it in iterates]), np.stack([it[2] for it in iterates]),
                                          ocp.bounds(), ocp.w_labels, ocp.g_labels)
        s = {"k": k, "iterations": int(res.diagnostics["iterations"][k]), **trace_summary(trace),
             "blocking": {**blocking_summary(ratios, blocked), "ratio": ratios.tolist(), "bound": blocked}}
        report["steps"].append(s)
        print(f"{form.name} k={k}: {s['iterations']} iterations; objective within {OBJECTIVE_RTOL:g} (relative) "
              f"from iteration {s['objective_settled_at']}; v_0 within {INPUT_ATOLS[0]:g} / {INPUT_ATOLS[1]:g} from "
              f"{s['v0_settled_at_0.01']} / {s['v0_settled_at_0.001']}; the whole plan from {s['plan_settled_at_0.01']} / "
              f"{s['plan_settled_at_0.001']}; after the objective settled the plan still moved by up to "
              f"{s['plan_move_after_objective_settled']:.3f} kmol/min; {s['blocking']['steps_into_a_bound']} of "
              f"{s['blocking']['steps']} steps ran into a bound ({s['blocking']['by_kind']})", flush=True)
        every = max(1, len(trace) // 12)
        for j in range(0, len(trace), every):
            print(f"    iteration {j:3d}: |f - f*|/|f*| {s['objective_rel_distance'][j]:.1e}  |v0 - v0*| "
                  f"{s['v0_distance'][j]:.1e}  max |v - v*| {s['plan_distance'][j]:.1e}"
                  + (f"  step stopped by {blocked[j]} ({_left(ratios[j])})" if j < len(blocked) else ""))
    if args.json:
        args.json.write_text(json.dumps(report, indent=1))
    return report


if __name__ == "__main__":
    main()

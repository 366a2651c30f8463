"""Benchmark: the distillation eMPC-sc and eMPC-reg NLPs (N = 25, 3-point Radau) in closed loop on the FMU plant.

Reports the NLP size (paper: 120,000 variables / 108,000 equalities / 14,000 inequalities), build time,
the cold first solve and the warm closed-loop steps (median, max, iterations), each split into function
evaluations and the rest (linear algebra and IPOPT's own work), against the paper's 271 s / 188 iterations
(eMPC-sc) and 83 s / 70 iterations (eMPC-reg).

    python benchmarks/distillation_nlp.py [--formulations sc,reg] [--steps 3] [--max-cpu-time 1800] [--json FILE]
                                          [--start-dir DIR] [--variant NAME=VALUE,...]... [--repeat R]

Each `--variant` runs every formulation once more, in the same run, with those settings in place of its own
(D.solver_options): SolverOptions fields (warm_mu_init, warm_start_push, ...) or IPOPT options, e.g.
`--variant warm_mu_init=1e-4,warm_start_push=1e-6 --variant mumps_pivot_order=6`. IPOPT's CPU time is
reported beside the wall time, because a shared machine stretches the latter.

eMPC-sc's first solve is the continuation of scenarios/distillation_table4.py (16 min); --start-dir reads and
writes it in that scenario's sweep folder (its --out), so it is computed once.
"""
from __future__ import annotations

import argparse
import json
import math
import statistics
import time
from dataclasses import fields, replace
from pathlib import Path

import numpy as np

from controllers import distillation as D
from controllers import formulations as F
from controllers.mpc import MPC
from controllers.ocp import Iterate, SolverOptions
from cosim.disturbances import DisturbanceModel, InputDisturbance
from cosim.errors import OptionError
from cosim.master import run_closed_loop
from cosim.plants.fmu import FMUPlant
from fmus import build, distillation
from scenarios import distillation_study as S

EVAL_KEYS = ("t_wall_nlp_f", "t_wall_nlp_g", "t_wall_nlp_grad_f", "t_wall_nlp_jac_g", "t_wall_nlp_hess_l")
PAPER = {"sc": (271.0, 188), "reg": (83.0, 70)}


class _Timed:
    """Wraps an MPC to keep IPOPT's timing statistics of every solve (evaluations vs the rest) and its plan's u_0,
    objective, S and descent margin."""

    def __init__(self, mpc: MPC):
        self.mpc, self.input_names, self.measurement_names = mpc, mpc.input_names, mpc.measurement_names
        self.stats: list[dict] = []

    def reset(self) -> None:
        self.mpc.reset()

    def control(self, k, t, y):
        u, diag = self.mpc.control(k, t, y)
        solver = self.mpc.ocp.cold_solver if diag["cold"] else self.mpc.ocp.solver
        st = solver.stats()
        evals = sum(float(st.get(key, 0.0)) for key in EVAL_KEYS)
        self.stats.append({"k": k, "cold": diag["cold"], "status": diag["status"], "iterations": int(diag["iterations"]),
                           "wall_s": float(diag["solve_time"]), "cpu_s": float(st.get("t_proc_total", "nan")),
                           "evaluations_s": evals,
                           "linear_algebra_and_rest_s": float(diag["solve_time"]) - evals,
                           # what the applied plan is, to compare variants: u_0, (11a), S and the margin of (11g)
                           "u0": np.asarray(u, dtype=float).tolist(), "objective": float(diag["objective"]),
                           "S": float(diag.get("S", math.nan)),
                           "descent_margin": float(diag.get("descent_margin", math.nan))})
        _print_step(self.mpc.name, self.stats[-1])
        return u, diag


def _print_step(name: str, s: dict) -> None:
    """One line per solve, printed as it finishes (a long run shows its progress)."""
    print(f"  {name} k={s['k']} {s['status']:<28} {s['iterations']:4d} it {s['wall_s']:8.1f} s (CPU "
          f"{s['cpu_s']:.1f} s; evaluations {s['evaluations_s']:.1f} s, linear algebra and rest "
          f"{s['linear_algebra_and_rest_s']:.1f} s)", flush=True)


def first_solve(max_cpu_time: float, N: int, start_dir: Path | None) -> tuple[Iterate | None, list[dict]]:
    """eMPC-sc's first solve (the pure economic NLP) by continuation, as scenarios/distillation_table4 does.

    With start_dir: the one stored in the scenario's sweep folder for these settings (else computed and stored there).
    """
    start, result = (S.stored_first_solve(start_dir, N, "literal", max_cpu_time) if start_dir is not None
                     else S.iterate_of(S.first_solve(N, "literal", max_cpu_time)))
    record = [{"case": s["case"], "status": s["status"], "iterations": s["iterations"], "wall_s": s["solve_time"]}
              for s in result["steps"]]
    for r in record:
        print(f"  continuation {r['case']:<14} {r['status']:<28} {r['iterations']:4d} it {r['wall_s']:8.1f} s",
              flush=True)
    return start, record


def _variant(text: str) -> dict:
    """Parse NAME=VALUE,... (argparse type); values become int, float or stay strings."""
    variant = {}
    for item in text.split(","):
        name, sep, value = item.partition("=")
        if not sep or not name.strip():
            raise argparse.ArgumentTypeError(f"expected NAME=VALUE,..., got {item!r} in {text!r}")
        for kind in (int, float):
            try:
                variant[name.strip()] = kind(value)
                break
            except ValueError:
                continue
        else:
            variant[name.strip()] = value.strip()
    return variant


def with_variant(solver: SolverOptions, variant: dict) -> SolverOptions:
    """`solver` with the variant's SolverOptions fields replaced and its other names added as IPOPT options."""
    own = {f.name for f in fields(SolverOptions)} - {"extra"}
    return replace(solver, **{k: v for k, v in variant.items() if k in own},
                   extra={**solver.extra, **{k: v for k, v in variant.items() if k not in own}})


def formulation(kind: str) -> F.Formulation:
    """The benchmarked formulation: "sc" eMPC-sc with delta = 0.9, "reg" eMPC-reg 100 % (weights mapping (a))."""
    return F.stabilizing(0.9) if kind == "sc" else F.regularized(1.0, D.regularization("literal"))


def measure(kind: str, steps: int, max_cpu_time: float, N: int, start: Iterate | None = None,
            variant: dict | None = None) -> dict:
    """Build one controller, run `steps` closed-loop steps on the FMU plant from the paper's x0.

    `start`: eMPC-sc's first warm start (first_solve); without one its k = 0 is cold. `variant`: settings in
    place of the formulation's own (D.solver_options), see with_variant.
    """
    form = formulation(kind)
    solver = with_variant(D.solver_options(form, max_cpu_time), variant or {})
    problem = D.problem(N=N, solver=solver)
    t0 = time.perf_counter()
    mpc = MPC(problem, form, safe_input=D.U_SS, start=start)
    build_s = time.perf_counter() - t0
    print(f"{form.name}: NLP built in {build_s:.1f} s", flush=True)
    ocp = mpc.ocp
    n_eq = ocp.n_eq
    controller = _Timed(mpc)
    plant = FMUPlant(build.build_fmu(distillation.definition()), rtol=1e-8, atol=1e-10)
    nominal = DisturbanceModel(inputs={k: InputDisturbance(0.0, nominal=v) for k, v in D.NOMINAL.items()})
    try:
        run_closed_loop(plant, controller, sample_time=D.H, n_steps=steps,
                        disturbances=nominal.realize(steps, D.H, seed=None),
                        start_values=S.start_values())
    finally:
        plant.close()
    # k >= 1 only: eMPC-sc's k = 0 restarts at its own start; after a failed first solve, k = 1 is cold again
    warm = [s for s in controller.stats if s["k"] >= 1 and not s["cold"]]
    per_it = [s["cpu_s"] / s["iterations"] for s in warm if s["iterations"]]
    return {"formulation": form.name, "N": N, "variant": variant or {}, "warm_mu_init": solver.warm_mu_init,
            "warm_start_push": solver.warm_start_push, "ipopt_extra": dict(solver.extra), "variables": ocp.n_w,
            "equalities": n_eq,
            "inequalities": int(ocp.n_g - n_eq), "build_s": build_s, "first": controller.stats[0],
            "warm_median_s": statistics.median(s["wall_s"] for s in warm) if warm else None,
            "warm_max_s": max(s["wall_s"] for s in warm) if warm else None,
            "warm_median_iterations": statistics.median(s["iterations"] for s in warm) if warm else None,
            "warm_median_cpu_s_per_iteration": statistics.median(per_it) if per_it else None,
            "steps": controller.stats}


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--formulations", default="sc,reg", help="comma-separated: sc, reg")
    ap.add_argument("--steps", type=int, default=3, help="closed-loop steps k = 0, 1, ... (k = 0: cold, or for eMPC-sc warm from the first solve)")
    ap.add_argument("--max-cpu-time", type=float, default=1800.0, help="IPOPT budget per solve [s]")
    ap.add_argument("--N", type=int, default=D.N)
    ap.add_argument("--json", type=Path)
    ap.add_argument("--start-dir", type=Path, help="the --out of scenarios/distillation_table4.py: eMPC-sc's "
                    "stored first solve is read from there, or computed and stored")
    ap.add_argument("--variant", type=_variant, action="append", default=[], metavar="NAME=VALUE,...",
                    help="settings of one more run of each formulation (repeatable): SolverOptions fields, e.g. "
                    "warm_mu_init=1e-4,warm_start_push=1e-6, or IPOPT options, e.g. mumps_pivot_order=6")
    ap.add_argument("--repeat", type=int, default=1, help="rounds of the whole list (own settings, then each "
                    "variant), interleaved, so that a machine whose speed drifts loads each alike")
    ap.add_argument("--no-baseline", action="store_true", help="run only the variants, not each formulation's "
                    "own settings")
    args = ap.parse_args(argv)
    variants = ([] if args.no_baseline else [{}]) + args.variant
    if not variants:
        ap.error("--no-baseline needs at least one --variant")
    if args.repeat < 1:
        ap.error(f"--repeat must be >= 1, got {args.repeat}")
    kinds = [k.strip() for k in args.formulations.split(",")]
    unknown = sorted(set(kinds) - set(PAPER))
    if unknown:
        ap.error(f"--formulations: unknown {unknown}; valid: {', '.join(PAPER)}")
    for kind, variant in ((k, v) for k in kinds for v in args.variant):
        try:  # before the first solve (minutes), not when this variant's turn comes
            with_variant(D.solver_options(formulation(kind), args.max_cpu_time), variant).check()
        except OptionError as e:
            ap.error(f"--variant {','.join(f'{k}={v}' for k, v in variant.items())}: {e}")
    start, path = first_solve(args.max_cpu_time, args.N, args.start_dir) if "sc" in kinds else (None, [])
    report: dict = {"first_solve_continuation": path}
    for kind, round_, variant in ((k, i, v) for k in kinds for i in range(args.repeat) for v in variants):
        r = measure(kind, args.steps, args.max_cpu_time, args.N, start if kind == "sc" else None, variant)
        label = ",".join(f"{k}={v}" for k, v in variant.items()) or "own settings"
        report[f"{kind} {label}" + (f" round {round_}" if args.repeat > 1 else "")] = r
        paper_s, paper_it = PAPER[kind]
        print(f"{r['formulation']} ({label}; warm mu {r['warm_mu_init']:g}, push {r['warm_start_push']:g}): "
              f"{r['variables']} variables, {r['equalities']} equalities, {r['inequalities']} inequalities "
              f"(paper ~120k / 108k / 14k); build {r['build_s']:.1f} s; k = 0: {r['first']['iterations']} it, "
              f"{r['first']['wall_s']:.1f} s")
        if r["warm_median_s"] is not None:
            versus = (f"; paper {paper_s:.0f} s / {paper_it} it (ratio {r['warm_median_s'] / paper_s:.3f})"
                      if args.N == D.N else f" (N = {args.N}: not comparable with the paper's N = {D.N})")
            print(f"  warm steps k >= 1: median {r['warm_median_s']:.1f} s, max {r['warm_max_s']:.1f} s, "
                  f"median {r['warm_median_iterations']} iterations, median CPU "
                  f"{r['warm_median_cpu_s_per_iteration'] or 0:.2f} s per iteration{versus}")
        else:
            print("  no warm step: no solve succeeded, so every solve started from the cold guess")
        if args.json:
            args.json.write_text(json.dumps(report, indent=2, default=str))
    return report


if __name__ == "__main__":
    main()

"""Benchmark: IPOPT's linear solvers of the casadi wheel on the distillation tracking NLP (N = 25), one run.

Each candidate solves the same first (cold) tracking NLP from the same interpolated guess at the paper's x0;
reported: status, iterations, wall time, time per iteration and the ratio of median wall times to MUMPS with
its default ordering, all measured in this run; `--repeat R` interleaves R rounds of the candidates, so that
a noisy machine loads each alike. Candidates: MUMPS with each ordering it ships (METIS, AMD, PORD, QAMD,
auto) and SPRAL; HSL's MA27/MA57 are listed too and reported as unavailable when no HSL library is installed.

    python benchmarks/linear_solvers.py [--solvers mumps,mumps-pord,spral] [--repeat 2] [--N 25] [--json FILE]
"""
from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path

from controllers import distillation as D
from controllers import formulations as F
from controllers.ocp import CollocationOCP, SolverOptions
from fmus import distillation

CANDIDATES = {  # name -> IPOPT options; mumps_pivot_order: 0 AMD, 4 PORD, 5 METIS, 6 QAMD, 7 automatic
    "mumps": {"linear_solver": "mumps"},
    "mumps-metis": {"linear_solver": "mumps", "mumps_pivot_order": 5},
    "mumps-amd": {"linear_solver": "mumps", "mumps_pivot_order": 0},
    "mumps-pord": {"linear_solver": "mumps", "mumps_pivot_order": 4},
    "mumps-qamd": {"linear_solver": "mumps", "mumps_pivot_order": 6},
    "spral": {"linear_solver": "spral"},
    "ma27": {"linear_solver": "ma27"},
    "ma57": {"linear_solver": "ma57"},
}


def measure(name: str, N: int, max_cpu_time: float) -> dict:
    """The cold tracking solve with candidate `name`; IPOPT's status says when a solver is not installed."""
    solver = SolverOptions(tol=1e-6, max_cpu_time=max_cpu_time,
                           extra={"neg_curv_test_tol": 1e-11, **CANDIDATES[name]})
    ocp = CollocationOCP(D.problem(N=N, solver=solver), F.tracking(D.tracking_cost))
    x0 = distillation.initial_state()
    outcome, _ = ocp.solve(x0, ocp.cold_guess(x0), None, cold=True)
    if outcome.status == "Invalid_Option":  # IPOPT could not load the solver; its iteration count is garbage
        return {"solver": name, "options": CANDIDATES[name], "status": "not available", "iterations": 0,
                "wall_s": None, "per_iteration_s": None}
    return {"solver": name, "options": CANDIDATES[name], "status": outcome.status,
            "iterations": outcome.iterations, "wall_s": outcome.solve_time,
            "per_iteration_s": outcome.solve_time / outcome.iterations if outcome.iterations else None}


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--solvers", default=",".join(CANDIDATES), help=f"comma-separated, of: {', '.join(CANDIDATES)}")
    ap.add_argument("--N", type=int, default=D.N, help="horizon in elements (default 25)")
    ap.add_argument("--max-cpu-time", type=float, default=900.0, help="IPOPT budget per solve [s]")
    ap.add_argument("--repeat", type=int, default=1, help="rounds over the candidates, interleaved (default 1)")
    ap.add_argument("--json", type=Path, metavar="FILE")
    args = ap.parse_args(argv)
    names = [s.strip() for s in args.solvers.split(",")]
    unknown = [s for s in names if s not in CANDIDATES]
    if unknown:
        ap.error(f"--solvers: unknown {unknown}; valid: {', '.join(CANDIDATES)}")
    if args.repeat < 1:
        ap.error(f"--repeat: {args.repeat} must be >= 1")
    rows: list[dict] = []
    for _ in range(args.repeat):
        for name in names:
            r = measure(name, args.N, args.max_cpu_time)
            rows.append(r)
            wall = f"{r['wall_s']:8.1f} s {r['per_iteration_s']:6.2f} s/it" if r["wall_s"] is not None else ""
            print(f"{name:<12} {r['status']:<24} {r['iterations']:4d} it {wall}", flush=True)
            if args.json:
                args.json.write_text(json.dumps(rows, indent=2))
    median = {n: statistics.median(r["wall_s"] for r in rows if r["solver"] == n) for n in names
              if all(r["status"] == "Solve_Succeeded" for r in rows if r["solver"] == n)}
    print("median wall time" + ("" if "mumps" in median else " (no successful mumps baseline: no ratios)"))
    for name, t in median.items():
        print(f"  {name:<12} {t:8.1f} s" + (f"  {t / median['mumps']:.2f}x mumps" if "mumps" in median else ""))
    return {"rows": rows, "median_wall_s": median}


if __name__ == "__main__":
    main()

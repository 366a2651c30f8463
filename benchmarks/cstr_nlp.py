"""Benchmark: the CSTR NLPs at N = 100 (per-step solve times, Table 2 wall time) and do-mpc on the same NLPs.

1. The whole Table 2 run (scenarios.cstr_tables.run_tables: 13 formulations x {nominal, noisy} x 10 steps)
   timed end to end (goal < 60 s on 2 cores); from it, per formulation, the median and max over the warm
   closed-loop steps (k >= 1) of the IPOPT call and of the whole controller step.
2. do-mpc 5.1.2 (optional: pip install 'empc-cosim[bench]') on the same tracking (3) and economic (7) NLPs,
   closed against the same plant through the same master, same cases, in the same run. Like for like:
   the model (28), N = 100, h = 1 min, 3-point Radau collocation (collocation_deg=3, collocation_ni=1),
   stage costs at the element start (do-mpc's lterm is evaluated there too), 10 <= q <= 20 hard,
   0.45 <= cB <= 1 soft with L1 penalty rho = 1e4 at every collocation point (set_nl_cons(soft_constraint=True),
   nl_cons_check_colloc_points=True), no move penalty (rterm 0), the same IPOPT options (MUMPS, tol 1e-8,
   no NLP scaling) and do-mpc's default warm start (the previous, unshifted primal-dual solution as the
   initial guess; IPOPT's warm_start_init_point stays off, as do-mpc leaves it). What do-mpc cannot
   express, and what it does differently, is printed with the results (DIFFERENCES).
Figure of merit: median warm step time, ours / do-mpc's (goal <= 0.5), per formulation.

    python benchmarks/cstr_nlp.py [--plant fmu] [--seed 0] [--json FILE]
"""
from __future__ import annotations

import argparse
import json
import time
import warnings
from importlib import metadata
from pathlib import Path

import casadi as ca
import numpy as np

from controllers import cstr as C
from controllers import formulations as F
from controllers.ocp import SolverOptions
from cosim.results import Result
from fmus import cstr
from scenarios.cstr_common import K, START, make_plant, noise, run
from scenarios.study import PLANTS
from scenarios.cstr_tables import run_tables

DIFFERENCES = (
    "endpoint (11f): do-mpc has hard terminal bounds only (terminal_bounds), so z_N = x_ss is hard there and "
    "soft (L1, rho) in ours; our endpoint slack is 0 at every solution here, so the minimizers coincide: "
    "|du_0| compares the first, cold solves at x_0; max|du| the whole nominal loop, which parts where a "
    "do-mpc solve fails or lands in another local optimum",
    "soft cB bounds: do-mpc has one slack per constraint per interval, shared by its collocation points; "
    "ours one per point (all slacks are 0 at the solutions)",
    "variables: do-mpc keeps 5 state vectors per interval (3 Radau points, the end point, and a copy tied "
    "by a continuity equation), ours 3; the discretization is the same",
    "symbolics: do-mpc builds the NLP in MX (its default, expand=False), ours in SX",
    "warm start: do-mpc passes the previous solution unshifted and IPOPT restarts its barrier at mu_init "
    "0.1; ours shifts the primal-dual solution by one element and restarts at mu_init 1e-4",
    "eMPC-sc's (11g) couples all stages through sum_i Ltr with parameters V_(k-1), Ltr(x_(k-1), u_(k-1)); "
    "set_nl_cons is stage-wise, so do-mpc's public API cannot state it (only by editing nlp_cons between "
    "prepare_nlp and create_nlp): it is not measured",
)


class DoMPC:
    """do-mpc's MPC on the CSTR NLP of `form` (tracking or economic), as a master Controller.

    control() is one make_step; diagnostics: status, iterations, solve_time (IPOPT's t_wall_total [s]).
    """

    input_names = tuple(cstr.definition().input_names)
    measurement_names = tuple(START)

    def __init__(self, form: F.Formulation, N: int = C.N) -> None:
        import do_mpc
        model = do_mpc.model.Model("continuous", "SX")
        x = ca.vertcat(*(model.set_variable("_x", name) for name in self.measurement_names))
        u = ca.vertcat(*(model.set_variable("_u", name) for name in self.input_names))
        definition = cstr.definition()
        for name, rhs in zip(self.measurement_names, ca.vertsplit(definition.rhs(x, u, ca.DM(definition.p0)))):
            model.set_rhs(name, rhs)                                                     # (28)
        model.setup()
        x = ca.vertcat(*(model.x[name] for name in self.measurement_names))  # the set-up model's symbols
        u = ca.vertcat(*(model.u[name] for name in self.input_names))
        mpc = do_mpc.controller.MPC(model)
        settings = dict(n_horizon=N, t_step=C.H, state_discretization="collocation", collocation_type="radau",
                        collocation_deg=3, collocation_ni=1, nl_cons_check_colloc_points=True,
                        nlpsol_opts={"print_time": False, "record_time": True, "ipopt.linear_solver": "mumps",
                                     **{f"ipopt.{k}": v for k, v in SolverOptions().ipopt(warm=False).items()}})
        for key, value in settings.items():
            setattr(mpc.settings, key, value)
        mpc.set_objective(lterm=form.omega_ec * C.Lec(x, u) + form.omega_tr * C.Ltr(x, u), mterm=ca.DM(0))
        mpc.set_rterm(q=0.0)
        mpc.bounds["lower", "_u", "q"], mpc.bounds["upper", "_u", "q"] = 10.0, 20.0       # (11e)
        mpc.set_nl_cons("cB_max", x[1], ub=1.0, soft_constraint=True, penalty_term_cons=1e4)   # (11d)
        mpc.set_nl_cons("cB_min", -x[1], ub=-0.45, soft_constraint=True, penalty_term_cons=1e4)
        for name, value in zip(self.measurement_names, C.X_SS):                           # (11f), hard
            mpc.terminal_bounds["lower", name] = value
            mpc.terminal_bounds["upper", name] = value
        mpc.setup()
        self.mpc = mpc

    def reset(self) -> None:
        """do-mpc's default initial guess: x0 and u0 at every point of the horizon."""
        self.mpc.reset_history()
        self.mpc.x0, self.mpc.u0 = C.X0, C.U_SS
        self.mpc.set_initial_guess()

    def control(self, k: int, t: float, y: np.ndarray) -> tuple[np.ndarray, dict]:
        """One do-mpc step at the measured state y."""
        u = self.mpc.make_step(np.asarray(y, dtype=float).reshape(-1, 1))
        stats = self.mpc.solver_stats
        return u.ravel(), {"status": str(stats["return_status"]), "success": bool(stats["success"]),
                           "iterations": int(stats["iter_count"]), "solve_time": float(stats["t_wall_total"])}


def warm_stats(results: list[Result]) -> dict:
    """Median and max [ms] over the warm steps (k >= 1) of the IPOPT call and of the whole controller step.

    Also the median IPOPT iterations and the number of solves (k >= 0) that did not succeed.
    """
    def pick(key: str) -> np.ndarray:
        return np.concatenate([r.diagnostics[key][1:] for r in results])
    solve, step = 1e3 * pick("solve_time"), 1e3 * pick("online_latency")
    return {"solve_ms_median": float(np.median(solve)), "solve_ms_max": float(np.max(solve)),
            "step_ms_median": float(np.median(step)), "step_ms_max": float(np.max(step)),
            "iterations_median": float(np.median(pick("iterations"))), "n_warm": int(solve.size),
            "failed_solves": int(sum(np.sum(~r.diagnostics["success"].astype(bool)) for r in results))}


def compare_do_mpc(plant, seed: int, ours: dict) -> dict:
    """do-mpc's tracking and economic loops on the same cases as Table 2's, beside ours from `ours`."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            import do_mpc  # noqa: F401
    except ImportError as err:
        return {"unavailable": f"do-mpc cannot be imported ({err}); install it with "
                               "pip install 'empc-cosim[bench]' (do-mpc==5.1.2 from PyPI)"}
    cases = {"nominal": None, "uncertain": noise(seed)}
    out: dict = {"version": metadata.version("do-mpc"), "differences": list(DIFFERENCES), "formulations": {}}
    for form in (F.tracking(), F.economic()):
        t0 = time.perf_counter()
        ctrl = DoMPC(form)
        setup_s = time.perf_counter() - t0
        theirs = {case: run(plant, ctrl, K + 1, w) for case, w in cases.items()}
        mine = [ours["results"][case][form.name] for case in cases]
        a, b = warm_stats(mine), warm_stats(list(theirs.values()))
        out["formulations"][form.name] = {
            "ours": a, "do_mpc": b, "do_mpc_setup_s": setup_s,
            "ratio_step": a["step_ms_median"] / b["step_ms_median"],
            "ratio_solve": a["solve_ms_median"] / b["solve_ms_median"],
            "du0": float(np.max(np.abs(mine[0].inputs[0] - theirs["nominal"].inputs[0]))),
            "max_du_nominal": float(np.max(np.abs(mine[0].inputs - theirs["nominal"].inputs)))}
    return out


def failures(stats: dict) -> str:
    """"  (n failed solves)" when some solve did not succeed (its iterate was applied all the same), else ""."""
    return f"  ({stats['failed_solves']} failed solves)" if stats["failed_solves"] else ""


def print_report(report: dict) -> None:
    """The tables: our formulations, then the do-mpc comparison (or why it is missing)."""
    print(f"Table 2 run ({report['plant']} plant, 13 formulations x 2 cases x {K + 1} steps, N = {C.N}): "
          f"wall time {report['table2_wall_s']:.1f} s (goal < 60 s)")
    print(f"\n{'formulation':<15} {'warm IPOPT call [ms]':>22} {'warm step [ms]':>18} {'iter':>6} {'n':>4}")
    print(f"{'':<15} {'median':>11}{'max':>11} {'median':>9}{'max':>9} {'med':>6}")
    for name, s in report["formulations"].items():
        print(f"{name:<15} {s['solve_ms_median']:11.1f}{s['solve_ms_max']:11.1f} {s['step_ms_median']:9.1f}"
              f"{s['step_ms_max']:9.1f} {s['iterations_median']:6.0f} {s['n_warm']:4d}{failures(s)}")
    dm = report["do_mpc"]
    if "unavailable" in dm:
        print(f"\ndo-mpc: not measured: {dm['unavailable']}")
        return
    print(f"\ndo-mpc {dm['version']} on the same NLPs, same plant and cases (warm steps k >= 1):")
    print(f"{'formulation':<11} {'':<7} {'step med':>9} {'step max':>9} {'IPOPT med':>10} {'iter':>5}   "
          f"{'ratio step':>10} {'ratio IPOPT':>11} {'|du_0|':>8} {'max|du|':>8}")
    for name, c in dm["formulations"].items():
        for who in ("ours", "do_mpc"):
            s = c[who]
            ratios = f"   {c['ratio_step']:10.2f} {c['ratio_solve']:11.2f} "
            tail = ratios + f"{c['du0']:8.1e} {c['max_du_nominal']:8.1e}" if who == "ours" else failures(s)
            print(f"{name if who == 'ours' else '':<11} {who:<7} {s['step_ms_median']:9.1f} "
                  f"{s['step_ms_max']:9.1f} {s['solve_ms_median']:10.1f} {s['iterations_median']:5.0f}{tail}")
    print("ratio = ours / do-mpc's median (goal <= 0.5). Differences that remain:")
    for line in dm["differences"]:
        print(f"  - {line}")


def main(argv: list[str] | None = None) -> dict:
    """Run both parts, print the report, optionally write it as JSON; returns the report."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--plant", choices=PLANTS, default="fmu", help="plant (default fmu)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the noisy case (default 0)")
    parser.add_argument("--json", type=Path, metavar="FILE", help="write the report as JSON to FILE")
    args = parser.parse_args(argv)
    warnings.filterwarnings("ignore", message=r"\s*casadi: a numpy function was called", category=FutureWarning)
    plant = make_plant(args.plant)
    try:
        t0 = time.perf_counter()
        tables = run_tables(plant, args.seed)
        wall = time.perf_counter() - t0
        report = {"plant": args.plant, "N": C.N, "table2_wall_s": wall,
                  "formulations": {name: warm_stats([by_name[name] for by_name in tables["results"].values()])
                                   for name in tables["results"]["nominal"]},
                  "do_mpc": compare_do_mpc(plant, args.seed, tables)}
    finally:
        plant.close()
    print_report(report)
    if args.json is not None:
        args.json.write_text(json.dumps(report, indent=1))
        print(f"wrote {args.json}")
    return report


if __name__ == "__main__":
    main()

"""The main job: a CSTR eMPC-sc closed loop (11) against the CSTR FMU, through the co-simulation master.

Griffith, Zavala & Biegler (2017), Sec. 6.1, from x_0 = (0.1, 1): prints one row per sampling instant and
the accumulated cost sum_{k=0}^{9} (Lec - Lss) beside the paper's Table 2; writes result.csv, result.npz
and manifest.json as the run goes, then summary.json and closed_loop.png (cosim.plots), into --out.

    python3 scenarios/cstr_closed_loop.py [--delta 0.99] [--N 100] [--steps 30] [--noise [--seed 0]] [--quiet]
        [--timing ideal|delayed|advanced-step] [--measure cB --measurement-noise 0.005 --estimator ekf|mhe|as-mhe]

From its sensors (scenarios.sensing, docs/estimation.md): `--measure` the plant outputs the controller reads
(default the full state cA,cB: the published numbers), their noise v_k drawn after w_k from the same seed.
"""
from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np

from controllers import cstr as C
from controllers import formulations as F
from controllers.mpc import DESCENT_TOL
from cosim.paths import check_output_dir
from cosim.progress import closed_loop_progress
from cosim.results import Result, write_json_atomic
from scenarios import study
from scenarios.cstr_common import CSTR, K, NOISE_STD, accumulated_cost, make_plant, plot, run, stage_cost
from scenarios.sensing import add_options, sensing

HEADER = (f"{'k':>3} {'t':>5} {'cA':>7} {'cB':>7} {'q':>7} {'Lec-Lss':>8} {'accum':>9} {'V_k':>10} "
          f"{'margin':>10} {'iter':>4} {'ms':>6}  status")


def step_rows(result: Result) -> list[str]:
    """The per-step table: state, input, stage cost, its running sum, V_k (10), descent margin, IPOPT."""
    d, cost = result.diagnostics, stage_cost(result)
    rows = []
    for k, (ell, acc) in enumerate(zip(cost, np.cumsum(cost))):
        margin = "n/a" if math.isnan(d["descent_margin"][k]) else f"{d['descent_margin'][k]:10.2e}"
        rows.append(f"{k:3d} {result.time[k]:5.0f} {result.output('cA')[k]:7.4f} {result.output('cB')[k]:7.4f} "
                    f"{result.input('q')[k]:7.3f} {ell:8.4f} {acc:9.4f} {d['V'][k]:10.3e} {margin:>10} "
                    f"{d['iterations'][k]:4.0f} {1e3 * d['solve_time'][k]:6.1f}  {d['status'][k]}")
    return rows


def summarize(result: Result, delta: float, noisy: bool) -> dict:
    """Accumulated cost over k = 0..min(K, steps-1) beside the paper's Table 2 value, and the certificate.

    The certificate (10)+(11g): margin_k <= DESCENT_TOL and S_k <= DESCENT_TOL for k >= 1.
    """
    d = {k: result.diagnostics.get(k, np.empty(0)) for k in ("descent_margin", "S", "descent_ok", "fallback")}
    last = min(K, result.n_steps - 1)  # -1 for a run of no steps: nothing summed, nothing certified
    paper = study.CSTR_TABLE2.get(F.stabilizing(delta).name)
    warm = slice(1, None)
    return {"accumulated": accumulated_cost(result, last), "last_k": last,
            "paper": paper[int(noisy)] if paper is not None and last == K else None,
            "max_margin": float(np.max(d["descent_margin"][warm], initial=-np.inf)),
            "max_S": float(np.max(d["S"][warm], initial=0.0)),
            "descent_ok": bool(np.all(d["descent_ok"]) and np.all(d["S"][warm] <= DESCENT_TOL)),
            "fallbacks": int(np.sum(d["fallback"]))}


def report(summary: dict, delta: float, noisy: bool) -> str:
    """Two lines: the accumulated cost next to the paper's value, and the descent certificate.

    The certificate with S_k = 0 is claimed for the nominal loop only (Lemma 17); under noise S_k may be > 0.
    """
    column = "w/ uncertainty" if noisy else "w/o uncertainty"
    acc = f"accumulated cost sum_(k=0..{summary['last_k']}) (Lec - Lss) = {summary['accumulated']:.4f}"
    if summary["paper"] is not None:
        acc += (f"; paper Table 2, eMPC-sc {delta:g} {column}: {summary['paper']:.4f} "
                f"(diff {summary['accumulated'] - summary['paper']:+.4f})")
        acc += "; the paper's noise realization is unknown" if noisy else ""
    elif summary["last_k"] < K:
        acc += f"; the paper's Table 2 sums k = 0..{K} (use --steps >= {K + 1})"
    else:
        acc += f"; delta = {delta:g} is not a row of the paper's Table 2"
    verdict = "holds" if summary["descent_ok"] else "not met"
    verdict += " (not claimed under noise)" if noisy else ""
    cert = (f"descent certificate V_k - V_(k-1) + delta Ltr(x_(k-1), u_(k-1)) - S_k <= {DESCENT_TOL:g} "
            f"with S_k = 0, k >= 1: {verdict} (max margin {summary['max_margin']:.2e}, "
            f"max S {summary['max_S']:.1e}, fallbacks {summary['fallbacks']})")
    return acc + "\n" + cert


def main(argv: list[str] | None = None) -> int:
    """Run the closed loop, print the table and the summary, write the files into --out; exit code 0."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--delta", type=float, default=0.99, help="delta of (11g), in (0, 1] (default 0.99)")
    parser.add_argument("--N", type=int, default=C.N, help=f"horizon in elements of 1 min (default {C.N})")
    parser.add_argument("--steps", type=int, default=30, help="closed-loop sampling intervals (default 30)")
    parser.add_argument("--noise", action="store_true",
                        help="add the paper's state noise w_k ~ N(0, 0.01^2) (Table 2's right column)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the noise realization (default 0)")
    parser.add_argument("--plant", choices=study.PLANTS, default="fmu",
                        help="fmu: the CSTR FMU (CVODE), built on first use; collocation: the paper's plant")
    parser.add_argument("--out", type=Path, default=Path("results/cstr_closed_loop"),
                        help="output directory (default results/cstr_closed_loop)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar on stderr")
    parser.add_argument("--timing", choices=study.TIMINGS, default="ideal",
                        help="computation time in the loop (docs/advanced_step.md): ideal (the paper's table), delayed "
                        "(each input after its measured solve time), advanced-step (AdvancedStepMPC)")
    add_options(parser, tuple(CSTR.model.state_names))
    args = parser.parse_args(argv)
    check_output_dir(args.out)  # before the NLP is built
    form = F.stabilizing(args.delta)
    t0 = time.perf_counter()
    problem = C.problem(N=args.N)
    plant = make_plant(args.plant)
    try:
        sensed = sensing(args, problem, plant.output_names, args.steps)  # refuses bad input before any solve
        mpc, options = study.timed(problem, form, args.timing, plant=args.plant)
        ctrl = sensed.controller(problem, mpc, q=NOISE_STD ** 2, x0=C.X0)
        w = sensed.realization(CSTR, args.seed, args.steps, args.noise)
        case = (f"noise seed {args.seed}" if args.noise else "nominal") + \
            ("" if sensed.label == "full state" else f", {sensed.label}") + \
            ("" if args.timing == "ideal" else f", {args.timing} timing")
        print(f"CSTR {form.name}, N = {args.N}, {args.steps} steps of 1 min, {args.plant} plant, {case}\n{HEADER}")
        with closed_loop_progress(form.name, args.quiet) as progress:
            result = run(plant, ctrl, args.steps, w, out_dir=args.out, progress=progress, **options,
                         manifest={"scenario": "cstr_closed_loop", "formulation": form.name, "N": args.N,
                                   "plant_kind": args.plant, "noise": args.noise, "timing": args.timing,
                                   "sensors": list(sensed.sensors), "estimator": sensed.estimator})
    finally:
        plant.close()
    print("\n".join(step_rows(result)))
    summary = summarize(result, args.delta, args.noise)
    print(report(summary, args.delta, args.noise))
    png = plot(result, args.out / "closed_loop.png",
               f"CSTR {form.name}, N = {args.N}, {args.plant} plant, {case}")
    summary["wall_time_s"] = time.perf_counter() - t0
    write_json_atomic(args.out / "summary.json", summary)
    print(f"wrote {args.out}/ (result.csv, result.npz, manifest.json, summary.json) and {png}; "
          f"wall time {summary['wall_time_s']:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())

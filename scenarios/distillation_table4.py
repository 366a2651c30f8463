"""Distillation train study, Griffith, Zavala & Biegler (2017), Sec. 6.2 and Table 4.

Mode --steady-state solves the steady-state economic problem (6) and prints Lss beside the paper's -0.223.
Mode --table4 runs the Table 4 closed loops from the paper's x0 (10 NLP solves, sum_{k=0}^{9} (Lec(u_k) - Lss),
nominal and with additive feed noise) as a sweep under --out (cosim.sweep: one case per row and condition, each
stored as it finishes and read back on a rerun; --workers N local processes or --dask ADDRESS). Economic and
eMPC-sc start from one stored first solve, computed before them (scenarios.distillation_study). `--plant
collocation` closes the loops on the authors' own plant (one Radau element per sample) instead of the FMU,
`--plant system` on the train as the system of its two column FMUs (an SSP, strong coupling: one CVODE);
`--ltr gershgorin` gives Tracking and eMPC-sc the paper's Ltr = x'Qx + u'Ru with the Gershgorin weights instead
of the authors' code's unit weights. Each prints the plant's holdups and purities against their bounds.
From the plant's sensors (scenarios.sensing, docs/estimation.md): `--measure installed` (or a list of outputs)
`--measurement-noise SIGMA --estimator ekf|mhe|as-mhe`; every row is then a case of its own, resumable as the others.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from controllers import distillation as D
from cosim.errors import OptionError, VariableError
from cosim.progress import quiet_env
from cosim.results import write_json_atomic
from fmus import distillation
from scenarios import distillation_study as S
from scenarios import study
from scenarios.sensing import add_options, requested, sensing


def _run_steady_state(args: argparse.Namespace) -> int:
    ss = D.steady_state()
    ref = distillation.reference_steady_state()
    print(f"IPOPT {ss.status}: {ss.iterations} iterations, {ss.solve_time:.3f} s")
    print(f"L_ss = {ss.Lss:.7f}   (paper: {study.DISTILLATION_LSS})")
    print(f"max |x - x_ref| = {np.max(np.abs(ss.x - ref['x'])):.2e}, "
          f"max |u - u_ref| = {np.max(np.abs(ss.u[:len(ref['u'])] - ref['u'])):.2e}")
    if args.json is not None:
        args.json.write_text(json.dumps({"Lss": ss.Lss, "steady_state": ss.as_dict(),
                                         "solver": {"status": ss.status, "iterations": ss.iterations}}, indent=1))
        print(f"wrote {args.json}")
    return 0 if ss.success else 1


def print_table4(costs: dict[str, dict[str, float]]) -> None:
    """The paper's layout (rows of Table 4 and its averages): paper, ours and the difference (ours - paper)."""
    rows = study.with_averages(study.DISTILLATION_TABLE4, study.DISTILLATION_AVERAGES, costs, list(costs))
    print(study.paper_table(f"Table 4: sum_{{k=0}}^{{9}} (Lec(x_k, u_k) - Lss), Lss = {D.LSS:.7f}", list(costs),
                            rows, digits=3))


def worst_plant_bounds(cases: dict[str, dict[str, dict]]) -> dict:
    """{condition: {row: the worst of its plant_bounds and prediction_error over the run}} of the finished rows."""
    out: dict = {}
    for condition, records in cases.items():
        out[condition] = {}
        for name, r in records.items():
            bounds, error = r["plant_bounds"], r["prediction_error"]
            k = int(np.argmax(error["max"]))
            out[condition][name] = {"M_max": max(bounds["M_max"]), "purity_min": min(bounds["purity_min"]),
                                    "violation_max": max(bounds["violation_max"]),
                                    "prediction_error_max": error["max"][k],
                                    "prediction_error_state": error["state"][k], "prediction_error_k": k}
    return out


def print_plant_bounds(bounds: dict) -> None:
    """Per row and condition: the plant's largest holdup, smallest purity and largest bound violation, and the
    largest one-step prediction error (its state and step)."""
    conditions = list(bounds)
    print("Plant at t_1..t_10 against the soft bounds: max M (<= 0.75), min purity (>= 0.95), max violation;"
          " largest |plant - one Radau element| over a step")
    print(f"{'case':<16}" + "".join(f"{c + ' max M':>18}{'min purity':>11}{'violation':>10}{'prediction error':>28}"
                                    for c in conditions))
    for name in study.DISTILLATION_TABLE4:
        cells = [bounds[c].get(name) for c in conditions]
        if any(cells):
            print(f"{name:<16}" + "".join(
                f"{b['M_max']:18.4f}{b['purity_min']:11.4f}{b['violation_max']:10.4f}"
                f"{b['prediction_error_max']:9.4f} "
                + (f"{b['prediction_error_state']:>11} k={b['prediction_error_k']}" if b['prediction_error_max'] > 0
                   else f"{'':>15}")
                if b else f"{'-':>18}{'':49}" for b in cells))


def print_finished(done: int, total: int, record: dict) -> None:
    """One line per case as the sweep stores it: row, condition, cost or error, wall time."""
    config, result = record["config"], record.get("result", {})
    what = f"{config['case']} ({config['condition']})" if "case" in config else "first solve (continuation)"
    how = (f"cost {result['cost']:.4f}" if "cost" in result else f"success {result.get('success')}") \
        if record["status"] == "completed" else f"{record['status']}: {record.get('error')}"
    print(f"[{done}/{total}] {what}: {how}, wall time {record.get('wall_time', float('nan')):.0f} s", flush=True)


def first_solve_summary(record: dict | None) -> dict | None:
    """The stored first solve without its iterate: status, wall time, each continuation step's outcome."""
    if record is None:
        return None
    result = {k: v for k, v in record.get("result", {}).items() if k != "iterate"}
    return {"status": record["status"], "wall_time": record.get("wall_time"), **result}


def checked_sensing(args: argparse.Namespace) -> dict | None:
    """The rows' Sensing.config (v_k of --seed), checked on the plant and the controller's model before any solve;
    None for the full state without noise (the published rows)."""
    if not requested(args, S.TRAIN.model.state_names):
        return None
    plant = S.make_plant(args.plant)
    try:
        return sensing(args, D.problem(N=args.N), plant.output_names, S.K + 1).config(args.seed)
    finally:
        plant.close()


def _run_table4(args: argparse.Namespace) -> int:
    conditions = args.conditions.split(",")
    sensed = checked_sensing(args)
    with quiet_env(args.quiet):  # no per-step bars in this process or the workers it starts
        out = S.table4(args.cases.split(",") if args.cases else None, args.out, seed=args.seed, N=args.N,
                       mapping=args.mapping, max_cpu_time=args.max_cpu_time, conditions=conditions,
                       plant=args.plant, ltr=args.ltr, timing=args.timing, lookahead=args.lookahead,
                       workers=args.workers, dask=args.dask,
                       report_only=args.report, progress=print_finished, sensing=sensed)
    costs = {c: {n: r["cost"] for n, r in rows.items()} for c, rows in out["cases"].items()}
    fed = "full state" if sensed is None else f"{len(sensed['sensors'])} sensors, {sensed['estimator']}"
    print(f"plant: {args.plant}; Ltr of Tracking and eMPC-sc: {args.ltr} weights; timing: {args.timing}; "
          f"fed from: {fed}; sweep folder {args.out}")
    print_table4(costs)
    bounds = worst_plant_bounds(out["cases"])
    print_plant_bounds(bounds)
    for note in S.setting_notes(out["cases"], args.mapping):
        print(note, file=sys.stderr)
    for c, rows in out["cases"].items():
        for n, r in rows.items():
            if not r["all_success"]:
                print(f"warning: {n} ({c}): IPOPT did not succeed at every step: {r['status']}", file=sys.stderr)
    for c, rows in out["failed"].items():
        for n, why in rows.items():
            print(f"warning: {n} ({c}) did not run: {why}", file=sys.stderr)
    if args.json is not None:
        names = args.cases.split(",") if args.cases else list(study.DISTILLATION_TABLE4)
        write_json_atomic(args.json, {
            "table4": costs, "paper": study.DISTILLATION_TABLE4, "plant_bounds": bounds,
            "wall_time": out["wall_time"], "failed": out["failed"],
            "missing": {c: [n for n in names if n not in costs[c] and n not in out["failed"][c]] for c in conditions},
            "settings": {**{k: getattr(args, k) for k in ("seed", "N", "mapping", "max_cpu_time", "plant", "ltr",
                                                          "timing", "lookahead")},
                         **({"sensing": sensed} if sensed is not None else {})},
            "first_solve": first_solve_summary(out["first_solve"])})
        print(f"wrote {args.json}")
    return 1 if any(out["failed"].values()) else 0


def main(argv: list[str] | None = None) -> int:
    """Parse the command line and run the chosen mode: exit 0 done, 1 a row failed or could not run, 2 bad input.

    Exactly one mode flag is given (each stores its runner in `args.run`); --json names the result file.
    """
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    mode = parser.add_mutually_exclusive_group(required=True)
    mode.add_argument("--steady-state", dest="run", action="store_const", const=_run_steady_state,
                      help="solve the steady-state economic optimization (6) and report L_ss")
    mode.add_argument("--table4", dest="run", action="store_const", const=_run_table4,
                      help="run the Table 4 closed loops and print them beside the paper")
    parser.add_argument("--json", type=Path, metavar="FILE", help="write the results as JSON to FILE")
    parser.add_argument("--cases", help="comma-separated Table 4 rows, run in this order, e.g. 'Tracking,eMPC-sc 0.9' "
                        "(default all)")
    parser.add_argument("--conditions", default=",".join(study.CONDITIONS), help="nominal,uncertain (default both)")
    parser.add_argument("--out", type=Path, default=Path("results/table4"), help="the sweep folder of the cases")
    parser.add_argument("--seed", type=int, default=7, help="seed of the noise realization (default 7)")
    parser.add_argument("--mapping", choices=("literal", "semantic"), default="literal",
                        help="index mapping of the 979 regularization weights (docs/models.md)")
    parser.add_argument("--max-cpu-time", type=float, default=1800.0, help="IPOPT budget per solve [s]")
    parser.add_argument("--N", type=int, default=D.N, help="horizon in elements (default 25)")
    parser.add_argument("--plant", choices=S.TRAIN.plants, default="fmu",
                        help="fmu: our FMU (CVODE, the true process); collocation: the authors' plant, one Radau "
                        "element per sample; system: the two column FMUs from the SSP, strongly coupled")
    parser.add_argument("--ltr", choices=D.LTR_WEIGHTS, default="unit",
                        help="Ltr of Tracking and eMPC-sc: unit (the authors' code) or gershgorin (the paper's "
                        "x'Qx + u'Ru)")
    parser.add_argument("--timing", choices=study.TIMINGS, default="ideal",
                        help="computation time in the loop (docs/advanced_step.md): ideal (the paper's table), delayed "
                        "(each input after its measured solve time), advanced-step (AdvancedStepMPC)")
    parser.add_argument("--lookahead", type=int, default=1, metavar="M",
                        help="with --timing advanced-step: the samples a background solve may take (default 1)")
    parser.add_argument("--workers", type=int, default=1, help="local worker processes, one case each (default 1; 0: in this process)")
    parser.add_argument("--dask", metavar="ADDRESS", help="run the cases on this Dask scheduler instead")
    parser.add_argument("--quiet", action="store_true", help="no per-step progress bars on stderr")
    parser.add_argument("--report", action="store_true", help="with --table4: run nothing, print the cases "
                        "stored under --out")
    add_options(parser, S.TRAIN.model.state_names, S.SENSORS)
    args = parser.parse_args(argv)
    if args.report and args.run is not _run_table4:
        parser.error("--report goes with --table4")
    try:
        return args.run(args)
    except (OptionError, VariableError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())

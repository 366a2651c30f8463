"""Distillation train study, Griffith, Zavala & Biegler (2017), Sec. 6.2 and Table 4.

Mode --steady-state solves the steady-state economic problem (6) and prints Lss beside the paper's -0.223.
Mode --table4 runs the Table 4 closed loops through the distillation FMU from the paper's x0: 10 NLP solves,
sum_{k=0}^{9} (Lec(u_k) - Lss), nominal and with additive feed noise (F: std 0.1, zA, zB: std 0.01; one seeded
realization for every case). Each finished case is saved at once as JSON under --out; a rerun with the same
settings skips it. The first solve of Economic and eMPC-sc (one NLP at k = 0, where (11g) is left out) is
reached by continuation from eMPC-reg (D.economic_first_solve), once, and stored under --out as well.
`--plant collocation` closes the loops on the authors' own plant (one Radau element per sample) instead of the
FMU, to separate the plant's discretization from the controllers. Both print the plant's holdups and purities
against their bounds. `--ltr gershgorin` gives Tracking and eMPC-sc the paper's Ltr = x'Qx + u'Ru with the
Gershgorin weights instead of the authors' code's unit weights (docs/models.md).
"""
from __future__ import annotations

import argparse
import json
import re
import sys
import time
from pathlib import Path

import numpy as np

from controllers import blas
from controllers import distillation as D
from controllers.continuation import ContinuationStep
from controllers.formulations import Formulation
from controllers.mpc import MPC
from controllers.ocp import Iterate, SolverOptions
from controllers.radau import radau_step
from controllers.steady_state import SteadyState, solve_steady_state
from cosim.disturbances import DisturbanceModel, InputDisturbance, Realization
from cosim.errors import OptionError
from cosim.master import InputSequence, ProgressCallback, run_closed_loop
from cosim.plants.base import Plant
from cosim.plants.collocation import CollocationPlant
from cosim.plants.fmu import FMUPlant
from cosim.progress import closed_loop_progress
from cosim.results import Result, write_json_atomic
from fmus import distillation
from fmus.build import build_fmu

PAPER_LSS = -0.223  # Sec. 6.2 / Table 4 offset (the authors' data give -0.2235483)
K = 9                # last sampling instant of the Table 4 sum (10 NLP solves)
NOISE_STD = {"F": 0.1, "zA": 0.01, "zB": 0.01}  # additive feed noise (Sec. 6.2)
CONDITIONS = ("nominal", "uncertain")
PLANTS = ("fmu", "collocation")
LTR_WEIGHTS = ("unit", "gershgorin")
SETTINGS_ADDED = {"ltr": "unit"}  # settings recorded since a later session, with the value older cases used


def steady_state() -> SteadyState:
    """Problem (6) for the train: Lec, the paper's bounds and purities, nominal F and zF, end-stage holdups fixed.

    Started from the reference steady state; the optimum is unique (a flat start reaches the same point).
    """
    model = distillation.definition()
    ref = distillation.reference_steady_state()
    return solve_steady_state(model, distillation.economic_stage_cost, **distillation.bounds(),
                              fixed=distillation.steady_state_fixed(),
                              x_guess=ref["x"], u_guess=np.concatenate([ref["u"], ref["d"]]))


def _run_steady_state(args: argparse.Namespace) -> int:
    json_path = args.json
    ss = steady_state()
    ref = distillation.reference_steady_state()
    print(f"IPOPT {ss.status}: {ss.iterations} iterations, {ss.solve_time:.3f} s")
    print(f"L_ss = {ss.Lss:.7f}   (paper: {PAPER_LSS})")
    print(f"max |x - x_ref| = {np.max(np.abs(ss.x - ref['x'])):.2e}, "
          f"max |u - u_ref| = {np.max(np.abs(ss.u[:len(ref['u'])] - ref['u'])):.2e}")
    if json_path is not None:
        json_path.write_text(json.dumps({"Lss": ss.Lss, "steady_state": ss.as_dict(),
                                         "solver": {"status": ss.status, "iterations": ss.iterations}},
                                        indent=1))
        print(f"wrote {json_path}")
    return 0 if ss.success else 1


def noise(seed: int) -> Realization:
    """F = 1.41 + w_F, zA = 0.4 + w_zA, zB = 0.2 + w_zB held over each step k = 0..K, one draw per seed."""
    inputs = {n: InputDisturbance(std, nominal=D.NOMINAL[n]) for n, std in NOISE_STD.items()}
    return DisturbanceModel(inputs=inputs).realize(K + 1, D.H, seed)


def accumulated_cost(result: Result, last: int = K) -> tuple[float, list[float]]:
    """Table 4's sum_{k=0}^{last} (Lec(u_k) - Lss) with the nominal F (docs/models.md), and its terms."""
    u = np.vstack([result.input(n) for n in distillation.MANIPULATED])
    terms = [float(D.Lec(None, u[:, k])) - D.LSS for k in range(min(last + 1, u.shape[1]))]
    return float(np.sum(terms)), terms


def run_settings(solver: SolverOptions, N: int, mapping: str, max_cpu_time: float, seed: int | None) -> dict:
    """What a stored case (or the economic start) was computed with; a rerun recomputes it when this differs."""
    return {"N": N, "mapping": mapping, "max_cpu_time": max_cpu_time, "ipopt_extra": dict(solver.extra),
            "nlp_scaling_method": solver.nlp_scaling_method, "warm_mu_init": solver.warm_mu_init,
            "warm_start_push": solver.warm_start_push, "seed": seed}


def print_continuation_step(step: ContinuationStep) -> None:
    """One line per finished solve of the continuation, which takes minutes per step at N = 25."""
    o = step.outcome
    print(f"  {step.name}: {o.status}, {o.iterations} iterations, {o.solve_time:.0f} s", flush=True)


def economic_start(out: Path, max_cpu_time: float, N: int, mapping: str) -> tuple[Iterate | None, dict]:
    """The first solve of Economic and eMPC-sc at x0 by continuation along D.continuation_path, with its record.

    Its economic solve has D.first_solve_options. Stored as out/economic_start.npz + .json and read back when
    the settings match, so it runs once per study; the budget max_cpu_time only counts when the stored solve
    failed within a smaller one (a converged start does not depend on it).
    """
    settings = run_settings(D.first_solve_options(max_cpu_time), N, mapping, max_cpu_time, None)
    meta_path, data_path = out / "economic_start.json", out / "economic_start.npz"
    if meta_path.exists():
        meta = json.loads(meta_path.read_text())
        stored = meta["settings"]
        if {**stored, "max_cpu_time": max_cpu_time} == settings:
            if not meta["success"] and stored["max_cpu_time"] >= max_cpu_time:
                return None, meta
            if meta["success"] and data_path.exists():
                with np.load(data_path) as z:
                    return Iterate(z["w"], z["lam_x"], z["lam_g"]), meta
    print(f"first solve of Economic / eMPC-sc: continuation from eMPC-reg, once (stored as {data_path}) ...",
          flush=True)
    start, steps = D.economic_first_solve(N, max_cpu_time, mapping, on_step=print_continuation_step)
    meta = {"settings": settings, "success": start is not None,
            "steps": [{"case": st.name, "status": st.outcome.status, "iterations": st.outcome.iterations,
                       "solve_time": st.outcome.solve_time} for st in steps]}
    out.mkdir(parents=True, exist_ok=True)
    if start is not None:
        np.savez(data_path, w=start.w, lam_x=start.lam_x, lam_g=start.lam_g)
    write_json_atomic(meta_path, meta)
    return start, meta


def run_case(plant: Plant, form: Formulation, w: Realization | None, solver: SolverOptions, N: int,
             progress: ProgressCallback | None = None, start: Iterate | None = None) -> dict:
    """One Table 4 closed loop from x0 (K + 1 solves); the record saved per case (cost, per-step solver data).

    `start`: warm start of the first solve (else the cold guess). A failed first solve applies u_ss
    (flagged in `status`); later failures apply the shifted plan (MPC).
    """
    t0 = time.perf_counter()
    ctrl = MPC(D.problem(N=N, solver=solver), form, safe_input=D.U_SS, start=start)
    build = time.perf_counter() - t0
    res = run_closed_loop(plant, ctrl, sample_time=D.H, n_steps=K + 1, disturbances=w,
                          start_values=start_values(), progress=progress)
    cost, terms = accumulated_cost(res)
    d = res.diagnostics
    per_step = {key: [float(v) for v in d[key]] for key in ("iterations", "solve_time", "objective", "V",
                                                            "slack_state_max", "slack_end_max")}
    per_step.update({key: [float(v) for v in d[key]] for key in ("S", "descent_margin") if key in d})
    return {"case": form.name, "cost": cost, "stage_costs": terms, "status": [str(s) for s in d["status"]],
            "all_success": bool(np.all(d["success"])), "build_time": build, **per_step,
            "u": {n: res.input(n).tolist() for n in distillation.MANIPULATED}, "plant_bounds": plant_bounds(res),
            "prediction_error": prediction_error(res),
            "casadi_openblas_threads": ctrl.manifest["casadi_openblas_threads"]}


def start_values() -> dict[str, float]:
    """The paper's initial state by state name (the plant's start values)."""
    return dict(zip(distillation.definition().state_names, map(float, distillation.initial_state())))


def plant_bounds(res: Result) -> dict[str, list[float]]:
    """The plant's states at t_1..t_K+1 against Sec. 6.2's bounds: per step the largest holdup, the smallest purity
    and the largest violation of 0.25 <= M <= 0.75, x >= 0, purities >= 0.95.

    The controllers hold these as soft constraints on their predictions; a disturbed plant can leave them.
    """
    names = distillation.definition().state_names
    X = np.column_stack([res.output(n) for n in names])[1:]
    x_bounds = distillation.bounds()["x_bounds"]
    lo, hi = (np.array([x_bounds[n][j] for n in names]) for j in (0, 1))
    purity = np.array([np.asarray(D.purities(x)).ravel() for x in X])
    violation = np.max(np.column_stack([X - hi, lo - X, distillation.PURITY_MIN - purity,
                                        np.zeros(len(X))]), axis=1)
    return {"M_max": X[:, np.isfinite(hi)].max(axis=1).tolist(), "purity_min": purity.min(axis=1).tolist(),
            "violation_max": violation.tolist()}


def prediction_error(res: Result) -> dict[str, list]:
    """Per step: the largest |x_k+1 of the plant - one 3-point Radau element of h from (x_k, u_k, d_k)| and its state.

    The controllers predict with that element, so on the FMU plant (CVODE) this is their discretization error;
    on the collocation plant it is zero.
    """
    model = distillation.definition()
    step = radau_step(model.ode_function(), D.H)
    names = model.state_names
    X = np.column_stack([res.output(n) for n in names])
    U = np.column_stack([res.input(n) if n in res.input_names else np.full(res.n_steps, model.u0[i])
                         for i, n in enumerate(model.input_names)])  # F, zA, zB: applied, or their start values
    err = np.array([np.abs(np.asarray(step(X[k], U[k], model.p0)[0]).ravel() - X[k + 1])
                    for k in range(res.n_steps)])
    return {"max": err.max(axis=1).tolist(), "state": [names[j] for j in err.argmax(axis=1)]}


def replay(plant: Plant, record: dict, w: Realization | None) -> Result:
    """A stored case's plant trajectory, simulated again from its applied inputs under the same realization.

    The plant is deterministic, so this is the closed loop's own trajectory (records from before `plant_bounds`).
    """
    u = record["u"]
    steps = [(k * D.H, {n: u[n][k] for n in distillation.MANIPULATED}) for k in range(len(u["D1"]))]
    seq = InputSequence(steps, measurement_names=distillation.definition().state_names)
    return run_closed_loop(plant, seq, sample_time=D.H, n_steps=len(steps), disturbances=w,
                           start_values=start_values())


def stored_settings(record: dict) -> dict:
    """A stored case's settings, completed with SETTINGS_ADDED where it predates a setting."""
    return {**SETTINGS_ADDED, **record.get("settings", {})}


def _slug(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9.]+", "_", name).strip("_")


def make_plant(kind: str) -> Plant:
    """The train as plant: "fmu" (our FMU, CVODE: the true process) or "collocation" (the authors' plant: one
    3-point Radau element of 1 min per sample, the controller's own discretization; docs/models.md)."""
    if kind == "fmu":
        return FMUPlant(build_fmu(distillation.definition()))
    if kind == "collocation":
        return CollocationPlant(distillation.definition(), D.H)
    raise OptionError(f"plant kind {kind!r}; valid: {', '.join(PLANTS)}")


def run_table4(names: list[str] | None, out: Path, seed: int, mapping: str, max_cpu_time: float,
               N: int = D.N, conditions: tuple[str, ...] = CONDITIONS, quiet: bool = False,
               report_only: bool = False, plant_kind: str = "fmu", ltr: str = "unit") -> dict:
    """The chosen Table 4 rows (default all) under `conditions`; finished cases are read back, not rerun.

    Returns {"table4": {condition: {case: cost}}, "cases": {condition: {case: record}}, "stale": {condition:
    {case: {setting: [stored, current]}}}}. A row whose first solve (the continuation) fails is recorded with
    cost None and the reason, without a closed loop. Each case that runs shows a per-step bar on stderr
    (cosim.progress; off with `quiet` or $COSIM_QUIET). `report_only`: run nothing; stored cases of other
    settings are returned with their differences in "stale", missing ones are left out. `plant_kind`: see
    make_plant; the collocation plant's cases are kept under out/collocation_plant (the first solve is shared).
    `ltr`: the Ltr weights of Tracking and eMPC-sc (D.ltr_costs); "gershgorin" cases go under .../ltr_gershgorin.
    """
    if ltr not in LTR_WEIGHTS:
        raise OptionError(f"Ltr weights {ltr!r}; valid: {', '.join(LTR_WEIGHTS)}")
    forms = {f.name: f for f in D.table4_formulations(mapping, ltr)}
    unknown = sorted(set(names or ()) - set(forms))
    if unknown:
        raise SystemExit(f"unknown case(s) {unknown}; valid: {', '.join(forms)}")
    if plant_kind not in PLANTS:
        raise OptionError(f"plant kind {plant_kind!r}; valid: {', '.join(PLANTS)}")
    cases_dir = out if plant_kind == "fmu" else out / f"{plant_kind}_plant"
    cases_dir = cases_dir if ltr == "unit" else cases_dir / f"ltr_{ltr}"
    plant: Plant | None = None  # built on the first case that has to run
    table: dict = {c: {} for c in conditions}
    cases: dict = {c: {} for c in conditions}
    stale: dict = {c: {} for c in conditions}
    for condition in conditions:
        w = noise(seed) if condition == "uncertain" else None
        for name in names or list(forms):
            solver = D.solver_options(forms[name], max_cpu_time)
            settings = {**run_settings(solver, N, mapping, max_cpu_time, seed if w is not None else None), "ltr": ltr}
            path = cases_dir / condition / f"{_slug(name)}.json"
            record = json.loads(path.read_text()) if path.exists() else None
            if report_only and record is None:
                continue
            if report_only and stored_settings(record) != settings:
                stored = stored_settings(record)
                stale[condition][name] = {k: [stored.get(k), v] for k, v in settings.items() if stored.get(k) != v}
            elif record is None or stored_settings(record) != settings:
                start, start_record = None, None
                if forms[name].omega_tr == 0:  # Economic, eMPC-sc: the pure economic first solve
                    start, start_record = economic_start(out, max_cpu_time, N, mapping)
                if start_record is not None and not start_record["success"]:
                    failed = start_record["steps"][-1]
                    print(f"skipping {name} ({condition}): its first solve was not reached ({failed['case']}: "
                          f"{failed['status']})", file=sys.stderr, flush=True)
                    record = {"case": name, "cost": None, "all_success": False, "status": [],
                              "not_run": f"first solve not reached: {failed['case']} {failed['status']}"}
                else:
                    print(f"running {name} ({condition}) ...", flush=True)
                    plant = plant or make_plant(plant_kind)
                    with closed_loop_progress(f"{name} ({condition})", quiet) as progress:
                        record = run_case(plant, forms[name], w, solver, N, progress, start)
                record.update(settings=settings, condition=condition, first_solve_continuation=start_record,
                              plant_kind=plant_kind)
                path.parent.mkdir(parents=True, exist_ok=True)
                write_json_atomic(path, record)
            table[condition][name], cases[condition][name] = record["cost"], record
    return {"table4": table, "cases": cases, "stale": stale}


def print_table4(table: dict) -> None:
    """The paper's layout (rows of Table 4, both columns): paper, ours and the difference (ours - paper)."""
    conditions = list(table)
    print("Table 4: sum_{k=0}^{9} (Lec(x_k, u_k) - Lss), Lss = %.7f" % D.LSS)
    print(f"{'case':<16}" + "".join(f"{c + ' paper':>18}{'ours':>9}{'diff':>8}" for c in conditions))
    names = list(D.PAPER_TABLE4)
    rows = [names[0], *names[1:5], "eMPC-reg average", *names[5:12], "eMPC-sc average", names[12]]
    for row in rows:
        line, shown = f"{row:<16}", False
        for j, condition in enumerate(conditions):
            col = 0 if condition == "nominal" else 1
            if row.endswith("average"):
                group = row.split()[0]
                paper = D.PAPER_AVERAGES[group][col]
                members = [r for r in D.PAPER_TABLE4 if r.startswith(group)]
                ours = (np.mean([table[condition][r] for r in members])
                        if all(r in table[condition] for r in members) else None)
            else:
                paper, ours = D.PAPER_TABLE4[row][col], table[condition].get(row)
            shown |= ours is not None
            shown_value = f"{ours:9.3f}{ours - paper:+8.3f}" if ours is not None else f"{'-':>9}{'':8}"
            line += f"{paper:18.3f}{shown_value}"
        if shown:
            print(line)


def plant_bounds_of(cases: dict, plant_kind: str = "fmu") -> dict:
    """{condition: {case: the worst of plant_bounds and prediction_error over the run}} for the cases that ran.

    From each record, or by `replay` (with the record's own seed) for records stored before these existed.
    """
    plant: Plant | None = None
    out: dict = {}
    for condition, records in cases.items():
        out[condition] = {}
        for name, record in records.items():
            if record.get("cost") is None:
                continue
            bounds, error = record.get("plant_bounds"), record.get("prediction_error")
            if bounds is None or error is None:
                plant = plant or make_plant(plant_kind)
                seed = record["settings"]["seed"]
                res = replay(plant, record, noise(seed) if seed is not None else None)
                bounds, error = plant_bounds(res), prediction_error(res)
            k = int(np.argmax(error["max"]))
            out[condition][name] = {"M_max": max(bounds["M_max"]), "purity_min": min(bounds["purity_min"]),
                                    "violation_max": max(bounds["violation_max"]),
                                    "prediction_error_max": error["max"][k],
                                    "prediction_error_state": error["state"][k], "prediction_error_k": k}
    return out


def print_plant_bounds(bounds: dict) -> None:
    """Per case and condition: the plant's largest holdup, smallest purity and largest bound violation, and the
    largest one-step prediction error (its state and step)."""
    conditions = list(bounds)
    print("Plant at t_1..t_10 against the soft bounds: max M (<= 0.75), min purity (>= 0.95), max violation;"
          " largest |plant - one Radau element| over a step")
    print(f"{'case':<16}" + "".join(f"{c + ' max M':>18}{'min purity':>11}{'violation':>10}{'prediction error':>28}"
                                    for c in conditions))
    for name in D.PAPER_TABLE4:
        cells = [bounds[c].get(name) for c in conditions]
        if any(cells):
            print(f"{name:<16}" + "".join(
                f"{b['M_max']:18.4f}{b['purity_min']:11.4f}{b['violation_max']:10.4f}"
                f"{b['prediction_error_max']:9.4f} "
                + (f"{b['prediction_error_state']:>11} k={b['prediction_error_k']}" if b['prediction_error_max'] > 0
                   else f"{'':>15}")
                if b else f"{'-':>18}{'':49}" for b in cells))


def blas_thread_notes(cases: dict) -> list[str]:
    """A note per stored case whose casadi OpenBLAS thread count is not what a run would use now (or unrecorded).

    The thread count changes the factorizations' rounding and so the path on the flat Economic / eMPC-sc
    optima (docs/notes/solver.md, BLAS threads); it is not a setting that forces a rerun.
    """
    now = blas.pin_threads()
    notes = []
    for c, records in cases.items():
        for n, r in records.items():
            ran = r.get("casadi_openblas_threads")
            if r.get("cost") is not None and ran != now:
                how = f"{ran} threads" if ran is not None else "an unrecorded thread count (before the pin: one per core)"
                notes.append(f"note: {n} ({c}) ran with casadi's OpenBLAS at {how} (now {now}); "
                             f"OPENBLAS_NUM_THREADS reproduces its path")
    return notes


def _run_table4(args: argparse.Namespace) -> int:
    conditions = tuple(args.conditions.split(","))
    out = run_table4(args.cases.split(",") if args.cases else None, args.out, args.seed, args.mapping,
                     args.max_cpu_time, args.N, conditions, quiet=args.quiet, report_only=args.report,
                     plant_kind=args.plant, ltr=args.ltr)
    print(f"plant: {args.plant}; Ltr of Tracking and eMPC-sc: {args.ltr} weights")
    print_table4(out["table4"])
    bounds = plant_bounds_of(out["cases"], args.plant)
    print_plant_bounds(bounds)
    for c, rows in out["stale"].items():
        for n, diff in rows.items():
            changes = ", ".join(f"{k} {old} (now {new})" for k, (old, new) in diff.items())
            print(f"note: {n} ({c}) was computed with {changes}", file=sys.stderr)
    for note in blas_thread_notes(out["cases"]):
        print(note, file=sys.stderr)
    failed = [(c, n) for c, recs in out["cases"].items() for n, r in recs.items() if not r["all_success"]]
    for c, n in failed:
        record = out["cases"][c][n]
        reason = record.get("not_run") or f"IPOPT did not succeed at every step: {record['status']}"
        print(f"warning: {n} ({c}): {reason}", file=sys.stderr)
    if args.json is not None:
        write_json_atomic(args.json, {"table4": out["table4"], "paper": D.PAPER_TABLE4, "plant_bounds": bounds})
        print(f"wrote {args.json}")
    return 1 if any(out["cases"][c][n].get("not_run") for c, n in failed) else 0


def main(argv: list[str] | None = None) -> int:
    """Parse the command line and run the chosen mode; exit code 0 on success, 1 when a row could not run.

    Exactly one mode flag is given (each stores its runner in `args.run`); --json names the result file.
    """
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    mode = parser.add_mutually_exclusive_group(required=True)
    mode.add_argument("--steady-state", dest="run", action="store_const", const=_run_steady_state,
                      help="solve the steady-state economic optimization (6) and report L_ss")
    mode.add_argument("--table4", dest="run", action="store_const", const=_run_table4,
                      help="run the Table 4 closed loops (FMU plant) and print them beside the paper")
    parser.add_argument("--json", type=Path, metavar="FILE", help="write the results as JSON to FILE")
    parser.add_argument("--cases", help="comma-separated Table 4 rows, e.g. 'Tracking,eMPC-sc 0.9' (default all)")
    parser.add_argument("--conditions", default=",".join(CONDITIONS), help="nominal,uncertain (default both)")
    parser.add_argument("--out", type=Path, default=Path("results/table4"), help="directory of the per-case JSON")
    parser.add_argument("--seed", type=int, default=7, help="seed of the noise realization (default 7)")
    parser.add_argument("--mapping", choices=("literal", "semantic"), default="literal",
                        help="index mapping of the 979 regularization weights ((a)/(b) of docs/models.md)")
    parser.add_argument("--max-cpu-time", type=float, default=1800.0, help="IPOPT budget per solve [s]")
    parser.add_argument("--N", type=int, default=D.N, help="horizon in elements (default 25)")
    parser.add_argument("--plant", choices=PLANTS, default="fmu",
                        help="fmu: our FMU (CVODE, the true process); collocation: the authors' plant, one Radau "
                        "element per sample (cases under OUT/collocation_plant)")
    parser.add_argument("--ltr", choices=LTR_WEIGHTS, default="unit",
                        help="Ltr of Tracking and eMPC-sc: unit (the authors' code) or gershgorin (the paper's "
                        "x'Qx + u'Ru; cases under OUT/ltr_gershgorin)")
    parser.add_argument("--quiet", action="store_true", help="no per-step progress bars on stderr")
    parser.add_argument("--report", action="store_true", help="with --table4: run nothing, print the cases "
                        "stored under --out (and name those computed with other settings)")
    args = parser.parse_args(argv)
    if args.report and args.run is not _run_table4:
        parser.error("--report goes with --table4")
    return args.run(args)


if __name__ == "__main__":
    sys.exit(main())

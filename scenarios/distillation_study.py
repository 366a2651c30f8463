"""The distillation train study of Sec. 6.2 (Table 4) as sweep cases of `cosim.sweep`, resumable and distributable.

A Table 4 row under one condition is one case (`case`): 10 NLP solves from the paper's x0, closed through the
plant, sum_{k=0}^{9} (Lec(u_k) - Lss), nominal or with the additive feed noise (F: std 0.1, zA, zB: std 0.01; one
seeded realization for every row). Economic and eMPC-sc start from the pure economic NLP at x0 (their first solve,
(11g) left out), reached by continuation from eMPC-reg (D.economic_first_solve): a case of its own
(`first_solve`), run once before the rows that read it (`table4`).
"""
from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from controllers import advanced_step, blas
from controllers import distillation as D
from controllers.continuation import ContinuationStep
from controllers.ocp import Iterate
from controllers.radau import radau_step
from cosim.disturbances import DisturbanceModel, InputDisturbance
from cosim.errors import OptionError, SimulationError
from cosim.progress import closed_loop_progress
from cosim.results import Result
from cosim.sweep import Case, SweepStore, run_sweep
from fmus import distillation
from scenarios import study
from scenarios.distillation_system import train_plant
from scenarios.sensing import Sensing

K = 9                # last sampling instant of the Table 4 sum (10 NLP solves)
NOISE_STD = {"F": 0.1, "zA": 0.01, "zB": 0.01}  # additive feed noise w_k on (35)'s feed F, zA, zB (Sec. 6.2)
MODULE = "scenarios.distillation_study"
# The sensors an engineer installs on the train (`--measure installed`; docs/estimation.md, Observability): the three
# product purities, the level of each reflux drum and reboiler (the holdups that integrate: D and B are manipulated),
# xA and xB on trays 10 and 30 of each column (one analyzer per section). The steady-state Kalman filter's std of
# every state is within 1.5 times the process noise's per-sample std from these; from the 7 without trays, 7.8 times.
SENSORS = ("xD1_A", "xD2_B", "xB2_C", *(distillation.state_name(c, "M", i) for c in distillation.COLUMNS
                                          for i in (1, distillation.NT)),
           *(distillation.state_name(c, q, i) for c in distillation.COLUMNS for i in (10, 30) for q in ("xA", "xB")))
ESTIMATOR_Q = 1e-6   # [state unit^2] the estimators' Q and P0 per state: the feed noise acting through the model


@dataclass(frozen=True)
class Table4Case(Case):
    """A sweep case whose `first_solve_file` (where the stored first solve lies) is not part of its identity:
    the first solve is named by its own case id, so records found by id survive a move of the sweep folder."""

    @property
    def case_id(self) -> str:
        return Case(self.function, {k: v for k, v in self.config.items() if k != "first_solve_file"}).case_id


TRAIN = study.Study(model=distillation.definition(), h=D.H, x0=distillation.initial_state(),
                    disturbances=DisturbanceModel(inputs={n: InputDisturbance(std, nominal=D.NOMINAL[n])
                                                          for n, std in NOISE_STD.items()}),
                    Lec=D.Lec, Lss=D.LSS, cost_states=(), cost_inputs=distillation.MANIPULATED, K=K,
                    system=train_plant)
# The study's names as its scripts, benchmarks and tests use them (the methods of TRAIN, not copies): the train as
# plant, "fmu" (CVODE: the true process), "collocation" (the authors' plant, the controller's discretization) or
# "system" (its two column FMUs from the SSP, strongly coupled: one CVODE, scenarios.distillation_system);
# F = 1.41 + w_F, zA = 0.4 + w_zA, zB = 0.2 + w_zB held over each step k = 0..K, one draw per seed.
make_plant, noise, start_values = TRAIN.make_plant, TRAIN.noise, TRAIN.start_values


def accumulated_cost(result: Result, last: int = K) -> tuple[float, list[float]]:
    """Table 4's KPI sum_{k=0}^{last} (Lec(u_k) - Lss) of TRAIN's stage costs, and those terms (a case's record)."""
    terms = TRAIN.stage_costs(result)[:last + 1]
    return study.accumulated_cost(terms, last), terms.tolist()


def check_options(names: Sequence[str], conditions: Sequence[str], plant: str, ltr: str, timing: str) -> None:
    """Refuse unknown rows, conditions, plant kinds, Ltr weights and timing modes (OptionError naming the valid)."""
    for what, given, valid in (("case", names, list(study.DISTILLATION_TABLE4)),
                               ("condition", conditions, study.CONDITIONS), ("plant kind", [plant], TRAIN.plants),
                               ("Ltr weights", [ltr], D.LTR_WEIGHTS), ("timing", [timing], study.TIMINGS)):
        unknown = [g for g in given if g not in valid]
        if unknown:
            raise OptionError(f"{what} {', '.join(map(repr, unknown))}; valid: {', '.join(valid)}")


def first_solve(N: int = D.N, mapping: str = "literal", max_cpu_time: float = 1800.0) -> dict[str, Any]:
    """Sweep case: the first solve of Economic and eMPC-sc at x0 by continuation along D.continuation_path.

    Returns every step's outcome, the economic solve's IPOPT settings and the primal-dual iterate (None when a
    step fails), which the rows read back exactly (JSON floats round-trip).
    """
    def on_step(step: ContinuationStep) -> None:  # minutes per solve at N = 25: one line as each finishes
        o = step.outcome
        print(f"  first solve, {step.name}: {o.status}, {o.iterations} iterations, {o.solve_time:.0f} s", flush=True)

    start, steps = D.economic_first_solve(N, max_cpu_time, mapping, on_step=on_step)
    return {"success": start is not None, "solver": asdict(D.first_solve_options(max_cpu_time)),
            "steps": [{"case": s.name, "status": s.outcome.status, "iterations": s.outcome.iterations,
                       "solve_time": s.outcome.solve_time} for s in steps],
            "iterate": None if start is None else {"w": start.w.tolist(), "lam_x": start.lam_x.tolist(),
                                                   "lam_g": start.lam_g.tolist()}}


def first_solve_case(N: int = D.N, mapping: str = "literal", max_cpu_time: float = 1800.0) -> Case:
    """The sweep case of `first_solve` for these settings (its id names the stored first solve)."""
    return Case(f"{MODULE}:first_solve", {"N": N, "mapping": mapping, "max_cpu_time": max_cpu_time})


def iterate_of(result: dict[str, Any]) -> tuple[Iterate | None, dict[str, Any]]:
    """The iterate of a `first_solve` result (None if it failed), and the result without it."""
    it = result["iterate"]
    rest = {k: v for k, v in result.items() if k != "iterate"}
    return (None if it is None else Iterate(*(np.array(it[k]) for k in ("w", "lam_x", "lam_g")))), rest


def load_first_solve(path: str | Path) -> tuple[Iterate | None, dict[str, Any]]:
    """The stored first solve (the sweep record of `first_solve` in file `path`): iterate_of its result."""
    return iterate_of(json.loads(Path(path).read_text())["result"])


def stored_first_solve(out: str | Path, N: int = D.N, mapping: str = "literal", max_cpu_time: float = 1800.0
                       ) -> tuple[Iterate | None, dict[str, Any]]:
    """The first solve as a Table 4 sweep folder `out` holds it: read back, or computed here and stored there
    (for benchmarks that start from it); OptionError if its case raised. A stored record is read without the
    sweep's lock on `out`, so several benchmarks can start from one folder at once."""
    start = first_solve_case(N, mapping, max_cpu_time)
    record = SweepStore(out).load(start)
    if record is None or record["status"] != "completed":  # not there yet, or crashed: the sweep (re)runs it
        record = run_sweep([start], out, workers=0)[start.case_id]
    if record["status"] != "completed":
        raise OptionError(f"the first solve in {out} {record['status']}: {record.get('error')}")
    return iterate_of(record["result"])


def case(case: str, condition: str = "nominal", seed: int | None = None, N: int = D.N, mapping: str = "literal",
         max_cpu_time: float = 1800.0, plant: str = "fmu", ltr: str = "unit", timing: str = "ideal",
         first_solve_id: str | None = None, first_solve_file: str | None = None, lookahead: int = 1,
         prediction: str | None = None, sensing: dict[str, Any] | None = None) -> dict[str, Any]:
    """Sweep case: one Table 4 row under one condition from x0 (K + 1 solves), with per-step solver data.

    seed: the feed noise realization (the "uncertain" condition only); max_cpu_time: IPOPT budget per solve [s];
    plant: make_plant; ltr: the Ltr weights of Tracking and eMPC-sc (D.ltr_costs); timing: study.TIMINGS, with
    `lookahead` and `prediction` for advanced-step (AdvancedStepMPC: the samples a background solve may take, how
    it predicts x_hat; None: study.prediction_of(plant)); sensing: Sensing.config (the sensors, their noise and its
    seed, the estimator, fed from the prior x0 with Q = P0 = ESTIMATOR_Q), None the full state. Economic and
    eMPC-sc rows read the stored record of `first_solve` (its case id, part of the row's identity, and its file).
    A failed first solve of the loop applies u_ss (flagged in `status`); later failures apply the shifted plan.
    """
    check_options([case], [condition], plant, ltr, timing)
    if prediction is not None and timing != "advanced-step":
        raise OptionError(f"prediction {prediction!r} is for the advanced-step timing; this case's is {timing!r}")
    if (seed is None) != (condition == "nominal"):
        raise OptionError(f"seed {seed!r} with condition {condition!r}: the uncertain condition needs a seed, "
                          "the nominal one none")
    form = {f.name: f for f in D.table4_formulations(mapping, ltr)}[case]
    start, start_record = None, None
    if form.omega_tr == 0:  # Economic, eMPC-sc: the pure economic first solve
        if first_solve_file is None:
            raise OptionError(f"case {case!r} starts from the stored first solve: give first_solve_file, the record "
                              f"of {MODULE}:first_solve (table4 computes it before the rows)")
        start, start_record = load_first_solve(first_solve_file)
        if start is None:
            raise OptionError(f"case {case!r}: its first solve in {first_solve_file} did not converge")
    solver = D.solver_options(form, max_cpu_time)
    t0 = time.perf_counter()
    pb = D.problem(N=N, solver=solver)
    ctrl, loop = study.timed(pb, form, timing, lookahead, plant, safe_input=D.U_SS, start=start,
                             **({"prediction": prediction} if prediction is not None else {}))
    w = noise(seed) if seed is not None else None
    if sensing is not None:
        sensed = Sensing.from_config(sensing)
        ctrl = sensed.controller(pb, ctrl, q=ESTIMATOR_Q, x0=TRAIN.x0)
        w = sensed.realization(TRAIN, sensing["seed"] if seed is None else seed, K + 1, seed is not None)
    build = time.perf_counter() - t0
    p = make_plant(plant)
    try:
        with closed_loop_progress(f"{case} ({condition})") as progress:
            res = TRAIN.run(p, ctrl, K + 1, w, progress=progress, **loop)
    except SimulationError as e:  # the plant failed: the record keeps the steps it completed (cosim.sweep)
        done = getattr(e, "partial_result", None)
        if done is not None and done.n_steps:
            e.partial = {"steps_completed": done.n_steps, **steps_record(done)}
        raise
    finally:
        p.close()
    cost, terms = accumulated_cost(res)
    return {"case": case, "condition": condition, "plant_kind": plant, "timing": timing, "cost": cost,
            "stage_costs": terms, "build_time": build, **steps_record(res), "plant_bounds": plant_bounds(res),
            "prediction_error": prediction_error(res), "controller": ctrl.manifest,
            "first_solve_continuation": start_record,
            **({"estimation": estimation(res)} if sensing and sensing["estimator"] else {})}


def estimation(res: Result) -> dict[str, Any]:
    """Of an output-feedback run: the largest RMSE over the run of xhat against the plant's state [state unit] (per
    kind: compositions, holdups) and its state, and the estimator's wall time per update [s] (median, max)."""
    names = [k[5:] for k in res.diagnostics if k.startswith("xhat:")]
    err = {n: float(np.sqrt(np.mean((res.diagnostics[f"xhat:{n}"] - res.output(n)[:res.n_steps]) ** 2)))
           for n in names}
    out: dict[str, Any] = {}
    for kind, members in (("composition", [n for n in names if ".x" in n]),
                          ("holdup", [n for n in names if ".M" in n])):
        worst = max(members, key=err.get)
        out[f"rmse_max_{kind}"], out[f"rmse_max_{kind}_state"] = err[worst], worst
    t = res.diagnostics["est_time"]
    out["est_time"] = {"median": float(np.median(t)), "max": float(np.max(t))}
    return out


def steps_record(res: Result) -> dict[str, Any]:
    """Per step of a run, finished or not: IPOPT's status and solver data, V, S, the margins, the timing, u."""
    d = res.diagnostics
    per_step = {key: [float(v) for v in d[key]] for key in ("iterations", "solve_time", "objective", "V",
                                                            "slack_state_max", "slack_end_max", "S", "descent_margin",
                                                            "online_latency", "background_time", "background_budget",
                                                            "applied_delay", "deadline_met", "fallback",
                                                            "primal_infeasibility", "est_time")
                if key in d}
    return {"status": [str(s) for s in d["status"]], "all_success": bool(np.all(d["success"])), **per_step,
            "u": {n: res.input(n).tolist() for n in distillation.MANIPULATED}}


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


def table4(names: Sequence[str] | None, out: str | Path, *, seed: int = 7, N: int = D.N, mapping: str = "literal",
           max_cpu_time: float = 1800.0, conditions: Sequence[str] = study.CONDITIONS, plant: str = "fmu",
           ltr: str = "unit", timing: str = "ideal", lookahead: int = 1, workers: int = 1, dask: Any = None,
           report_only: bool = False, progress: Any = None, sensing: dict[str, Any] | None = None) -> dict[str, Any]:
    """The chosen Table 4 rows (default all, in the order given) under `conditions`, as one sweep folder `out`.

    First the rows that need no economic start and the first solve (if a chosen row needs it), then, once it is
    stored, Economic and eMPC-sc; finished cases are read back, not rerun (cosim.sweep). `report_only` runs
    nothing. `sensing` (Sensing.config) closes every row from those sensors (a case of its own; the full-state
    rows' identities stay as they were). Returns {"cases": {condition: {row: result}}, "failed": {condition:
    {row: why}}, "wall_time": {condition: {row: s}}, "first_solve": its record or None}; rows neither finished nor
    failed are missing.
    """
    names = list(names or study.DISTILLATION_TABLE4)
    check_options(names, conditions, plant, ltr, timing)
    if isinstance(lookahead, bool) or not isinstance(lookahead, int) or lookahead < 1 or (
            lookahead != 1 and timing != "advanced-step"):
        raise OptionError(f"lookahead {lookahead!r}: an integer >= 1, and other than 1 only with the advanced-step "
                          f"timing (this run's is {timing!r})")
    economic = {f.name for f in D.table4_formulations(mapping, ltr) if f.omega_tr == 0}
    common = {"N": N, "mapping": mapping, "max_cpu_time": max_cpu_time, "plant": plant, "ltr": ltr, "timing": timing,
              **({"lookahead": lookahead, "prediction": study.prediction_of(plant)}  # the ideal cases' ids stay
                 if timing == "advanced-step" else {}), **({"sensing": sensing} if sensing is not None else {})}
    start_case = first_solve_case(N, mapping, max_cpu_time)
    start_file = str(Path(out).resolve() / "cases" / f"{start_case.case_id}.json")

    def rows(chosen: list[str]) -> list[Case]:
        return [Table4Case(f"{MODULE}:case", {"case": name, "condition": c, "seed": seed if c == "uncertain" else None,
                                              **common, **({"first_solve_id": start_case.case_id,
                                                            "first_solve_file": start_file} if name in economic else {})})
                for name in chosen for c in conditions]

    plain, second = rows([n for n in names if n not in economic]), rows([n for n in names if n in economic])

    def run(cases: list[Case]) -> dict[str, dict | None]:
        if report_only:
            store = SweepStore(out)
            return {c.case_id: store.load(c) for c in cases}
        return run_sweep(cases, out, workers=workers, dask=dask, progress=progress)

    records = run(plain + ([start_case] if second else []))
    start = records.get(start_case.case_id)
    start_ok = start is not None and start["status"] == "completed" and start["result"]["success"]
    if start_ok or report_only:
        records.update(run(second))
    out_cases: dict = {c: {} for c in conditions}
    failed: dict = {c: {} for c in conditions}
    wall: dict = {c: {} for c in conditions}
    for cs in plain + second:
        record, name, c = records.get(cs.case_id), cs.config["case"], cs.config["condition"]
        if record is not None and record["status"] == "completed":
            out_cases[c][name], wall[c][name] = record["result"], record["wall_time"]
        elif record is not None:
            failed[c][name] = failure(record)
        elif name in economic and start is not None and not start_ok:
            failed[c][name] = first_solve_failure(start)
    return {"cases": out_cases, "failed": failed, "wall_time": wall, "first_solve": start}


def failure(record: dict[str, Any]) -> str:
    """Why a case record did not complete, with what its run had done when it stopped (a plant failure's steps)."""
    why = record.get("error", record["status"])
    done = record.get("partial")
    if not done:
        return why
    met = done.get("deadline_met", [])
    return (f"{why} (after {done['steps_completed']} of {K + 1} steps: {int(sum(done.get('fallback', [])))} "
            f"fallback inputs, {len(met) - int(sum(met))} deadline misses)")


def first_solve_failure(record: dict[str, Any]) -> str:
    """Why the first solve of Economic / eMPC-sc was not reached: the error, or the step that stopped it."""
    if record["status"] != "completed":
        return f"first solve not reached: {record.get('error', record['status'])}"
    last = record["result"]["steps"][-1]
    return f"first solve not reached: {last['case']} {last['status']}"


def setting_notes(cases: dict[str, dict[str, dict]], mapping: str = "literal") -> list[str]:
    """A note per finished row whose IPOPT settings or casadi OpenBLAS thread count differ from what a run would
    use now: the code's defaults moved since it ran (the thread count picks the path on the flat Economic /
    eMPC-sc optima, docs/notes). Not a reason to rerun by itself: delete the record to recompute it."""
    forms = {f.name: f for f in D.table4_formulations(mapping)}
    threads = blas.pin_threads()
    notes = []
    for c, rows in cases.items():
        for name, r in rows.items():
            ran = r["controller"]
            options = D.solver_options(forms[name], ran["solver"]["max_cpu_time"])
            now = asdict(advanced_step.solver_options(options) if ran.get("controller") == "advanced-step" else options)
            changed = [f"{k} {ran['solver'].get(k)!r} (now {v!r})" for k, v in now.items() if ran["solver"].get(k) != v]
            if ran.get("casadi_openblas_threads") != threads:
                changed.append(f"casadi's OpenBLAS at {ran.get('casadi_openblas_threads')} threads (now {threads})")
            if changed:
                notes.append(f"note: {name} ({c}) was computed with {', '.join(changed)}")
    return notes

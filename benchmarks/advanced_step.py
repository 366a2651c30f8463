"""Advanced-step eMPC against the ideal and the delayed controller, on one FMU plant and one noise realization.

    python benchmarks/advanced_step.py --system cstr|distillation [--steps K] [--conditions nominal|uncertain]
                                       [--start-dir DIR] [--out DIR] [--lookahead M] [--loops L,...]
                                       [--prediction integrator|element] [--load N] [--early-stop]
                                       [--backup tracking|regularized] [--resume]
                                       --json F

Three loops of the same formulation (CSTR: eMPC-sc 0.99, distillation: eMPC-sc 0.9) made by scenarios.study.timed:
`ideal` (MPC, u_k at t_k), `advanced_step` (AdvancedStepMPC: the NLP in the background at the predicted state, a
sensitivity update online) and `delayed` (MPC, u_k at t_k + its measured solve time), on 1 s ticks. Reported: the
advanced-step loop's online latency, background time and deadline misses; each loop's accumulated cost
sum_k (Lec - Lss) (the tables' KPI, each stage split by the time each input was held); u_error_vs_ideal, each
applied advanced-step input against an exact re-solve at the same measured state and (11g) data; sensitivity_check,
the gain K at the first solve against central finite differences of re-solves (docs/advanced_step.md).
`--start-dir`: the Table 4 sweep folder holding the train's first solve (computed and stored there if absent).
Each loop's run (per-step diagnostics: IPOPT iterations, solve and background times) is written under `--out`.
`--lookahead M`: the advanced-step controller's background solves may take M samples (AdvancedStepMPC); `--loops`
runs only some of the three (e.g. `advanced_step` again with another M beside an earlier run's ideal loop).
`--prediction element` predicts x_hat with one Radau element instead of CVODES (the measured comparison).
`--load N` starts N CPU-bound processes beside the benchmark (benchmarks/cpu_load.py), stopped when it ends; the
JSON's "load" records them and the load averages at the start and the end. Per loop the JSON counts every solve
stopped short (`stopped`, feasible or not, by status), the fallbacks, and the inputs from finished solves.
`--early-stop`: the advanced-step loop's warm solves end at IPOPT's acceptable level once feasible and stalled
(controllers.ocp.EarlyStop), counted as `early_stops` (finished, not stopped short).
`--backup tracking|regularized`: where the advanced-step loop's NLP gives no plan within its budget (which then keeps
20 s for this), the input comes from the table's tracking NLP (3) or eMPC-reg 100 % (8) solved at the same state
(AdvancedStepMPC backup, controllers.backup), counted as `backup_inputs`; its own NLP still counts as stopped.
The cost sums every step run (--steps 60: k = 0..59); the noise of k < 10 is the tables' draw, continued beyond.

`--resume` makes a long run (`--system distillation --steps 60`: an hour of plant time, 40-60 s of solve per train
sample in each loop) survive the end of the session running it: every loop is run with
`run_closed_loop(..., resume=True)`, so it writes a checkpoint after every sample under `--out` (docs/master.md,
"Resuming a run"); run the same command again with `--resume` and a loop whose run is finished is read back from its
files (its summary from the stored result), an unfinished one continues from its last finished sample, with the
numbers of an unbroken run. The exact re-solves behind u_error_vs_ideal are stored per step in
`--out`/exact_inputs.npz and continued from there; sensitivity_check in `--out`/sensitivity_check.json; each goes
into F's stem + '.partial.json' as it finishes, with the loops. `--steps` may grow between the runs of a resumed
benchmark for the ideal and delayed loops, not for a finished advanced-step loop (its final step prepared nothing
for a next one: refused, naming it); the other options must be the first run's (`--early-stop` among them: a
checkpoint of other settings is refused, naming the setting). A run started without `--resume` writes no
checkpoints (a later `--resume` starts it afresh). The delayed loop's inputs depend on measured solve times, so
its resumed half is not the one an unbroken run would have had (nor is any rerun of it); the ideal loop's is
(wall-clock figures aside: latency, solve and background times), and so is the advanced-step loop's while no background
solve is stopped by its wall-clock budget (where one is, the stop falls where that run's clock says, as in a rerun).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Callable

import numpy as np

from controllers import cstr as C
from controllers import distillation as D
from controllers.advanced_step import STOPPED_FEASIBLE, AdvancedStepMPC
from controllers.formulations import Formulation
from controllers.ocp import ACCEPTABLE, PREDICTIONS, STOPPED, EarlyStop, Iterate, OCPProblem
from cosim.disturbances import Realization
from cosim.errors import SimulationError
from cosim.master import run_closed_loop
from cosim.plants.base import Plant
from cosim.paths import output_file
from cosim.results import Result, write_json_atomic
from cpu_load import cpu_load, loadavg  # the sibling module (benchmarks/)
from scenarios import study

FD_DIRECTIONS = 3     # random directions of the finite-difference check
# a solve stopped short of convergence: by the budget or a callback (IPOPT's User_Requested_Stop, used when feasible:
# stopped_feasible) or by one of IPOPT's limits
STOP_STATUSES = (STOPPED, STOPPED_FEASIBLE, "Maximum_CpuTime_Exceeded", "Maximum_WallTime_Exceeded",
                 "Maximum_Iterations_Exceeded")


@dataclass
class System:
    """One case study: its plant, problem, formulation, start values, noise and the tables' accumulated cost."""

    name: str
    plant: Callable[[], Plant]
    problem: OCPProblem
    formulation: Formulation
    start_values: dict
    noise: Callable[[int], Realization]   # the realization of k < n_steps (the tables' draw first)
    cost: Callable[[Result, int], float]  # sum_{k=0}^{last} (Lec - Lss) of a result
    controller_options: dict
    backups: dict[str, Formulation]       # the backup NLPs --backup can name: the table's tracking (3), eMPC-reg (8)


def backups(table: list[Formulation]) -> dict[str, Formulation]:
    """--backup's choices from a table's rows: "tracking" (3) and "regularized" (8), eMPC-reg 100 %."""
    return {"tracking": table[0], "regularized": table[1]}


def cstr_system() -> System:
    from scenarios import cstr_common as CC
    form = next(f for f in C.table2_formulations() if f.name == "eMPC-sc 0.99")
    return System("cstr", lambda: CC.make_plant("fmu"), C.problem(), form, dict(CC.START),
                  lambda n: CC.noise(0, n), CC.accumulated_cost, {}, backups(C.table2_formulations()))


def distillation_system(start_dir: Path, max_cpu_time: float) -> System:
    from scenarios import distillation_study as S
    form = next(f for f in D.table4_formulations() if f.name == "eMPC-sc 0.9")
    start, _ = S.stored_first_solve(start_dir, D.N, "literal", max_cpu_time)
    if start is None:
        raise SystemExit(f"the first solve (continuation) in {start_dir} did not converge")
    return System("distillation", lambda: S.make_plant("fmu"),
                  D.problem(solver=D.solver_options(form, max_cpu_time)), form, S.start_values(),
                  lambda n: S.noise(7, n), S.TRAIN.accumulated_cost,
                  {"start": start, "safe_input": D.U_SS}, backups(D.table4_formulations()))


class ExactStore:
    """The exact re-solves of `exact_inputs` as they finish, in one NPZ (written atomically after each): u_0 per step,
    the measured states they were solved at and the warm start of the next, so a resumed benchmark continues them."""

    def __init__(self, path: Path | None) -> None:
        self.path = path

    def load(self, X: np.ndarray) -> tuple[list[np.ndarray], Iterate | None]:
        """The stored inputs and next warm start, if they were solved at the first rows of X (else none)."""
        if self.path is None or not self.path.is_file():
            return [], None
        with np.load(self.path) as z:
            u, solved_at, guess = z["u"], z["x"], Iterate(z["w"], z["lam_x"], z["lam_g"])
        if len(solved_at) > len(X) or not np.array_equal(solved_at, X[:len(solved_at)]):
            return [], None  # another run's: solved afresh
        return list(u), guess

    def save(self, u: list[np.ndarray], X: np.ndarray, guess: Iterate) -> None:
        """The first len(u) re-solves and the warm start of the next."""
        if self.path is not None:
            with output_file(self.path, "wb") as f:
                np.savez(f, u=np.array(u), x=X[:len(u)], w=guess.w, lam_x=guess.lam_x, lam_g=guess.lam_g)


def exact_inputs(ctrl: AdvancedStepMPC, res: Result, start: Iterate | None, store: ExactStore | None = None,
                 resume: bool = False) -> np.ndarray:
    """The NLP's u_0 at each measured state of the advanced-step run, with the (11g) data of the step before in
    that run (V_{k-1}, Ltr(x_{k-1}, u_{k-1})), as the ideal controller would have them. Each is saved in `store` as
    it finishes; with `resume` those stored for the same states are taken from it and the others solved (the same
    warm starts: the same numbers)."""
    ocp, names = ctrl.ocp, ctrl.measurement_names
    X = np.column_stack([res.output(n) for n in names])
    U = np.column_stack([res.input(n) for n in ctrl.input_names])
    V = res.diagnostics["V"]
    store = store or ExactStore(None)
    out, guess = store.load(X) if resume else ([], None)
    if not out:
        guess = None if start is None else ocp.adopt(start)
    for k in range(len(out), res.n_steps):
        sc = (float(V[k - 1]), ctrl.Ltr(X[k - 1], U[k - 1])) if k and ctrl.formulation.stabilizing else None
        outcome, plan = ocp.solve(X[k], guess if guess is not None else ocp.cold_guess(X[k]), sc,
                                  cold=guess is None)
        out.append(plan.u[0] if outcome.success else np.full(ocp.nu, np.nan))
        guess = ocp.shift(plan.iterate)
        store.save(out, X, guess)
    return np.array(out)


def sensitivity_check(ctrl: AdvancedStepMPC, x0: np.ndarray, seed: int = 0, move: float = 1e-2) -> float:
    """max over random directions d of |K d - FD d| / |FD d|, FD: central differences of re-solves at the first
    solve (at x0, (11g) left out), each direction scaled by the state magnitudes and to move u_0 by about `move`."""
    ocp = ctrl.ocp
    ctrl.prepare(0.0, x0)
    guess, K = ctrl.prepared.plan.iterate, ctrl.prepared.K
    scale = np.maximum(np.abs(x0), 1e-2)
    rng, worst = np.random.default_rng(seed), 0.0
    for _ in range(FD_DIRECTIONS):
        d = scale * rng.standard_normal(x0.size)
        d *= move / max(np.linalg.norm(K @ d), 1e-12)   # a step that moves u_0 by about `move`
        up, um = (ocp.solve(x0 + s * d, guess, None, cold=False)[1].u[0] for s in (1.0, -1.0))
        fd = (up - um) / 2
        worst = max(worst, float(np.linalg.norm(K @ d - fd) / max(np.linalg.norm(fd), 1e-300)))
    return worst


def latency_summary(res: Result) -> dict:
    """Median and max of a loop's online latency over k >= 1 (k = 0 is solved before the plant starts)."""
    lat = res.diagnostics["online_latency"][1:]
    return {"median": float(np.median(lat)), "max": float(lat.max())}


def _spread(values: np.ndarray) -> dict | None:
    """{"median", "max"} of some per-step values; None when there are none."""
    return {"median": float(np.median(values)), "max": float(values.max())} if values.size else None


def stopped(status: np.ndarray) -> np.ndarray:
    """Per step: was the solve behind it (the background solve meant for it, in advanced-step) stopped short,
    feasible or not (STOP_STATUSES; an advanced-step status may carry a suffix after its IPOPT status)."""
    return np.array([str(s).startswith(STOP_STATUSES) for s in status], dtype=bool)


def solve_counts(d: dict) -> dict:
    """Every stopped solve (feasible or not; by status), the fallbacks, the inputs from finished solves (neither a
    fallback nor stopped short): the honest figure when a budget makes deadline misses impossible; and the inputs
    from the backup NLP (--backup: their own NLP is counted as stopped, or failed)."""
    stop = stopped(d["status"])
    by_status = {str(s): int(np.sum(d["status"][stop] == s)) for s in np.unique(d["status"][stop])}
    backups = np.array(["; backup " in str(s) for s in d["status"]], dtype=bool) & ~d["fallback"]
    return {"stopped": int(np.sum(stop)), "stopped_by_status": by_status, "fallbacks": int(np.sum(d["fallback"])),
            "finished_inputs": int(np.sum(~stop & ~d["fallback"])), "backup_inputs": int(np.sum(backups)),
            "inputs": int(len(d["status"])),
            "early_stops": int(np.sum([str(s).startswith(ACCEPTABLE) for s in d["status"]]))}


def loop_summary(res: Result, cost: float) -> dict:
    """What one finished loop shows on its own: cost, latency, IPOPT's iterations and time per solve behind the
    inputs, background time, misses, stopped solves, fallbacks and inputs from finished solves."""
    d = res.diagnostics
    solved = ~d["fallback"]
    out = {"cost": cost, "online_latency_s": latency_summary(res), **solve_counts(d),
           "iterations": _spread(d["iterations"][solved]), "solve_time_s": _spread(d["solve_time"][solved])}
    if "background_time" in d:
        out.update(background_s=float(np.max(d["background_time"][:-1])),
                   deadline_misses=int(np.sum(~d["deadline_met"])),
                   stopped_feasible=int(np.sum(d["status"] == STOPPED_FEASIBLE)))
    return out


LOOPS = {"ideal": "ideal", "advanced_step": "advanced-step", "delayed": "delayed"}  # label -> timing mode


class Partial:
    """The partial JSON, rewritten as each loop and each check finishes: what is done survives a stop."""

    def __init__(self, path: Path, system: str, steps: int, load: dict | None) -> None:
        self.path, self.record, self.load = path, {"system": system, "steps": steps, "loops": {}, "checks": {}}, load

    def write(self, **entries: object) -> None:
        """Update the record (`checks` entries are added to the record's) and write it, with the load now."""
        checks = entries.pop("checks", {})
        self.record.update(entries, load={**(self.load or {}), "loadavg_now": loadavg()})
        self.record["checks"].update(checks)
        write_json_atomic(self.path, self.record)


def run(system: System, steps: int, uncertain: bool, partial: Path, out_dir: Path, lookahead: int = 1,
        loops: tuple[str, ...] = tuple(LOOPS), fd_move: float = 1e-2, prediction: str = "integrator",
        load: dict | None = None, resume: bool = False, early_stop: EarlyStop | None = None,
        backup: str | None = None) -> dict:
    """The loops, then the advanced-step loop's checks; a loop whose plant fails is a result of its own:
    its completed steps are summarized (cost None, the plant's error under "failed"). `load`: the record of
    the --load processes (cpu_load), written into the partial and the final JSON. `resume`: each loop continues
    from its checkpoint under `out_dir` (a finished one is read back), the exact re-solves from those stored there.
    `early_stop`: the advanced-step loop's warm solves stop early (controllers.ocp.EarlyStop); the ideal loop's
    converge. `backup`: a key of system.backups, the NLP the advanced-step loop solves where its own gives no plan."""
    record = Partial(partial, system.name, steps, load)
    results, costs, wall, failures = run_loops(system, steps, uncertain, out_dir, lookahead, loops, prediction,
                                               resume, record, early_stop, backup)
    out = {"system": system.name, "formulation": system.formulation.name, "sample_time_s": system.problem.h * 60.0,
           "steps": steps, "conditions": "uncertain" if uncertain else "nominal", "tick_s": study.TICK_S,
           "lookahead": lookahead, "prediction": prediction, "cost": costs, "failed": failures,
           "loops": {k: loop_summary(r, costs[k]) for k, (_, r) in results.items()},
           "delayed_latency_s": latency_summary(results["delayed"][1]) if "delayed" in results else None,
           "descent_margin_max": {k: float(np.nanmax(r.diagnostics["descent_margin"])) for k, (_, r) in results.items()},
           "wall_s": wall, "load": load, "early_stop": None if early_stop is None else vars(early_stop),
           "backup": system.backups[backup].name if backup else None}
    if "advanced_step" in results:
        out.update(advanced_step_checks(system, *results["advanced_step"], steps, fd_move, out_dir, resume, record))
    return out


def run_loops(system: System, steps: int, uncertain: bool, out_dir: Path, lookahead: int, loops: tuple[str, ...],
              prediction: str, resume: bool, record: Partial,
              early_stop: EarlyStop | None = None, backup: str | None = None) -> tuple[dict, dict, dict, dict]:
    """Each loop's run under out_dir/LABEL (resumed with `resume`; the advanced-step loop's warm solves with
    `early_stop`): (controller, result), cost over the steps run, wall time and the plant's error by label; the
    partial record rewritten after each."""
    plant = system.plant()
    w = system.noise(steps) if uncertain else None
    options = dict(sample_time=system.problem.h, n_steps=steps, disturbances=w, start_values=system.start_values,
                   resume=resume)
    results, costs, wall, failures = {}, {}, {}, {}
    for label in loops:
        mode = LOOPS[label]
        extra = {"prediction": prediction} if mode == "advanced-step" else {}
        if mode == "advanced-step" and backup:
            extra["backup"] = system.backups[backup]
        problem = system.problem
        if mode == "advanced-step" and early_stop is not None:
            problem = replace(problem, solver=replace(problem.solver, early_stop=early_stop))
        ctrl, loop = study.timed(problem, system.formulation, mode,
                                 lookahead if mode == "advanced-step" else 1, **system.controller_options, **extra)
        t0 = time.perf_counter()
        print(f"{system.name}: {label} loop ...", file=sys.stderr, flush=True)
        try:
            res = run_closed_loop(plant, ctrl, **options, **loop, out_dir=out_dir / label)
            costs[label] = system.cost(res, steps - 1)
        except SimulationError as e:  # the plant failed under this loop's inputs
            failures[label], res, costs[label] = str(e), getattr(e, "partial_result", None), None
            print(f"{system.name}: {label} loop failed: {e}", file=sys.stderr, flush=True)
        if res is not None and res.n_steps:
            results[label] = (ctrl, res)
        wall[label] = time.perf_counter() - t0
        record.write(loops={k: loop_summary(r, costs[k]) for k, (_, r) in results.items()}, failed=failures,
                     wall_s=wall)
    plant.close()
    return results, costs, wall, failures


def advanced_step_checks(system: System, ctrl: AdvancedStepMPC, res: Result, steps: int, fd_move: float,
                         out_dir: Path, resume: bool, record: Partial) -> dict:
    """The advanced-step loop's figures and checks: latency, background time, stopped solves, u_error_vs_ideal (the
    exact re-solves, stored per step in out_dir/exact_inputs.npz) and sensitivity_check (stored in
    out_dir/sensitivity_check.json; with `resume` either is taken from there), each in the partial record when done."""
    d = res.diagnostics
    print(f"{system.name}: re-solves at the measured states and finite differences ...", file=sys.stderr, flush=True)
    exact = exact_inputs(ctrl, res, system.controller_options.get("start"), ExactStore(out_dir / "exact_inputs.npz"),
                         resume)
    applied = np.column_stack([res.input(n) for n in ctrl.input_names])
    u_error = {"max": float(np.nanmax(np.abs(applied - exact)))}
    record.write(checks={"u_error_vs_ideal": u_error})
    ctrl.reset()
    x0 = np.array([system.start_values[n] for n in system.problem.model.state_names])
    sensitivity = stored_check(out_dir / "sensitivity_check.json", resume, {"fd_move": fd_move},
                               lambda: {"max_rel_error": sensitivity_check(ctrl, x0, move=fd_move), "fd_move": fd_move})
    record.write(checks={"sensitivity_check": sensitivity})
    background = d["background_time"][:-1] if res.n_steps == steps else d["background_time"]  # the last has none
    return {"steps_completed": res.n_steps,
            "online_latency_s": {"median": float(np.median(d["online_latency"])),
                                 "max": float(d["online_latency"].max())},
            "background_s": _spread(background),
            "deadline_misses": int(np.sum(~d["deadline_met"])),
            "stopped_feasible": int(np.sum(d["status"] == STOPPED_FEASIBLE)), **solve_counts(d),
            "u_error_vs_ideal": u_error, "sensitivity_check": sensitivity}


def stored_check(path: Path, resume: bool, key: dict, compute: Callable[[], dict]) -> dict:
    """A check's record: read from `path` with `resume` when it holds one made with the same `key` entries, else
    computed and written there."""
    if resume and path.is_file():
        stored = json.loads(path.read_text(encoding="utf-8"))
        if all(stored.get(k) == v for k, v in key.items()):
            return stored
    value = compute()
    write_json_atomic(path, value)
    return value


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--system", choices=("cstr", "distillation"), required=True)
    parser.add_argument("--steps", type=int, default=10, help="sampling intervals (default 10, the tables' sums)")
    parser.add_argument("--conditions", choices=("nominal", "uncertain"), default="uncertain")
    parser.add_argument("--start-dir", type=Path, default=Path("results/table4"),
                        help="where the distillation first solve is stored (economic_start.npz; computed if absent)")
    parser.add_argument("--max-cpu-time", type=float, default=1800.0, help="IPOPT budget per solve [s]")
    parser.add_argument("--lookahead", type=int, default=1, metavar="M",
                        help="samples an advanced-step background solve may take (default 1)")
    parser.add_argument("--prediction", choices=PREDICTIONS, default="integrator",
                        help="how the advanced-step controller predicts x_hat (AdvancedStepMPC; default integrator)")
    parser.add_argument("--loops", default=",".join(LOOPS), help=f"comma-separated, of {', '.join(LOOPS)} (default all)")
    parser.add_argument("--fd-move", type=float, default=1e-2, metavar="DU",
                        help="the finite-difference steps move u_0 by about DU (default 1e-2)")
    parser.add_argument("--load", type=int, default=0, metavar="N",
                        help="CPU-bound processes to run beside the benchmark, stopped at its end (default 0)")
    parser.add_argument("--resume", action="store_true",
                        help="make every loop resumable and continue what a stopped run under --out finished "
                             "(module docstring)")
    parser.add_argument("--early-stop", action="store_true",
                        help="the advanced-step loop's warm solves stop once feasible and stalled "
                             "(controllers.ocp.EarlyStop defaults; docs/notes/solver-levers.md)")
    parser.add_argument("--backup", choices=("tracking", "regularized"),
                        help="where the advanced-step loop's NLP gives no plan in its budget (kept 20 s shorter), "
                             "the input comes from this NLP at the same state: the table's tracking (3) or "
                             "eMPC-reg 100%% (8) (controllers.backup)")
    parser.add_argument("--json", type=Path, required=True, metavar="F")
    parser.add_argument("--out", type=Path, help="where each loop's run is written as it goes (result.csv/npz, "
                                                   "manifest.json per loop; default: beside F, F's stem + '-runs')")
    args = parser.parse_args(argv)
    if args.steps < 1:
        parser.error(f"--steps {args.steps}: must be >= 1")
    if not args.fd_move > 0:
        parser.error(f"--fd-move {args.fd_move}: must be > 0")
    if args.lookahead < 1:
        parser.error(f"--lookahead {args.lookahead}: must be >= 1")
    if args.load < 0:
        parser.error(f"--load {args.load}: the number of CPU-bound processes, must be >= 0")
    loops = tuple(v.strip() for v in args.loops.split(",") if v.strip())
    if not loops or set(loops) - set(LOOPS):
        parser.error(f"--loops {args.loops!r}: give some of {', '.join(LOOPS)}")
    args.json.parent.mkdir(parents=True, exist_ok=True)
    runs = args.out if args.out is not None else args.json.with_name(args.json.stem + "-runs")
    with cpu_load(args.load) as load:  # stopped on the way out, whatever ends the run
        system = cstr_system() if args.system == "cstr" else distillation_system(args.start_dir, args.max_cpu_time)
        out = run(system, args.steps, args.conditions == "uncertain",
                  args.json.with_name(args.json.stem + ".partial.json"), runs, args.lookahead, loops, args.fd_move,
                  args.prediction, load, args.resume, EarlyStop() if args.early_stop else None, args.backup)
        load["loadavg_end"] = loadavg()
    write_json_atomic(args.json, out)
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Benchmark: eMPC-sc closed-loop steps of the distillation train with casadi's OpenBLAS at one thread per core and at 1.

The casadi wheel's IPOPT factorizes through MUMPS on its own OpenBLAS (libcasadi-tp-openblas), which starts
one thread per core unless OPENBLAS_NUM_THREADS says otherwise; `controllers.blas` pins it to 1 unless that
variable is set ("unset" below is therefore empc-cosim's default). Each setting runs in its own process
(`--worker`), the settings alternate over `--rounds`, so that a machine whose speed drifts loads all alike,
and each process reports its wall, user and system time, the time inside the controller's IPOPT calls and
the iterations (the same iterations mean the same path). Workload: `--steps` eMPC-sc (delta = 0.9)
steps at N = 25 from the reference steady state, on the FMU plant or the authors' collocation plant (the
loop of tests/test_controllers_distillation.py at N = 25).

    python benchmarks/blas_threads.py [--steps 2] [--rounds 2] [--plant fmu|collocation] [--threads CORES,1] [--json FILE]
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

UNSET = "unset"


def workload(steps: int, plant_kind: str) -> dict:
    """Run the closed loop in this process; wall, user and system time, IPOPT time and iterations."""
    from controllers import distillation as D
    from controllers import formulations as F
    from controllers.mpc import MPC
    from controllers.ocp import SolverOptions
    from cosim.disturbances import DisturbanceModel, InputDisturbance
    from cosim.master import run_closed_loop
    from fmus import distillation
    from scenarios import distillation_study as S

    t0, r0 = time.perf_counter(), resource.getrusage(resource.RUSAGE_SELF)
    ctrl = MPC(D.problem(solver=SolverOptions(tol=1e-6, max_cpu_time=1800.0)), F.stabilizing(0.9, D.descent_cost))
    build_s = time.perf_counter() - t0
    nominal = DisturbanceModel(inputs={k: InputDisturbance(0.0, nominal=v) for k, v in D.NOMINAL.items()})
    plant = S.make_plant(plant_kind)
    try:
        res = run_closed_loop(plant, ctrl, sample_time=D.H, n_steps=steps,
                              disturbances=nominal.realize(steps, D.H, seed=None),
                              start_values=dict(zip(distillation.definition().state_names, map(float, D.X_SS))))
    finally:
        plant.close()
    r1 = resource.getrusage(resource.RUSAGE_SELF)
    d = res.diagnostics
    return {"wall_s": time.perf_counter() - t0, "user_s": r1.ru_utime - r0.ru_utime,
            "sys_s": r1.ru_stime - r0.ru_stime, "build_s": build_s, "ipopt_s": float(np.sum(d["solve_time"])),
            "iterations": [int(i) for i in d["iterations"]], "status": [str(x) for x in d["status"]]}


def run_setting(threads: str, steps: int, plant_kind: str) -> dict:
    """One worker process with OPENBLAS_NUM_THREADS = threads (removed for "unset")."""
    env = {k: v for k, v in os.environ.items() if k != "OPENBLAS_NUM_THREADS"}
    if threads != UNSET:
        env["OPENBLAS_NUM_THREADS"] = threads
    out = subprocess.run([sys.executable, __file__, "--worker", "--steps", str(steps), "--plant", plant_kind],
                         env=env, capture_output=True, text=True, check=False)
    if out.returncode != 0:
        raise RuntimeError(f"worker with OPENBLAS_NUM_THREADS={threads} failed:\n{out.stderr[-2000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=2, help="eMPC-sc steps per run (k = 0 is the cold solve)")
    ap.add_argument("--rounds", type=int, default=2, help="alternations of the settings")
    ap.add_argument("--plant", choices=("fmu", "collocation"), default="fmu")
    ap.add_argument("--threads", default=f"{os.cpu_count()},1",
                    help=f"comma-separated OPENBLAS_NUM_THREADS values (default: one per core, then 1); '{UNSET}': "
                    "not set, empc-cosim's default (controllers.blas pins 1)")
    ap.add_argument("--json", type=Path)
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.steps < 1 or args.rounds < 1:
        ap.error(f"--steps and --rounds must be >= 1, got {args.steps} and {args.rounds}")
    if args.worker:
        print(json.dumps(workload(args.steps, args.plant)))
        return {}
    settings = [s.strip() for s in args.threads.split(",")]
    bad = [s for s in settings if s != UNSET and not (s.isdigit() and int(s) >= 1)]
    if bad:
        ap.error(f"--threads: {bad} are not '{UNSET}' or a positive integer")
    runs: dict[str, list[dict]] = {s: [] for s in settings}
    print(f"{args.steps} eMPC-sc steps (N = 25) on the {args.plant} plant, {os.cpu_count()} CPUs", flush=True)
    for rnd in range(args.rounds):
        for s in settings:
            r = run_setting(s, args.steps, args.plant)
            runs[s].append(r)
            print(f"  round {rnd} OPENBLAS_NUM_THREADS={s:<7}: wall {r['wall_s']:6.1f} s (IPOPT {r['ipopt_s']:6.1f} s, "
                  f"build {r['build_s']:4.1f} s), user {r['user_s']:6.1f} s, sys {r['sys_s']:6.1f} s, "
                  f"iterations {r['iterations']}, {', '.join(sorted(set(r['status'])))}", flush=True)
            if args.json:
                args.json.write_text(json.dumps({"plant": args.plant, "steps": args.steps, "runs": runs}, indent=2))
    median = {s: statistics.median(r["wall_s"] for r in runs[s]) for s in settings}
    base = settings[0]
    for s in settings:
        print(f"OPENBLAS_NUM_THREADS={s}: median wall {median[s]:.1f} s, ratio to {base} {median[s] / median[base]:.3f}")
    report = {"plant": args.plant, "steps": args.steps, "runs": runs, "median_wall_s": median}
    if args.json:
        args.json.write_text(json.dumps(report, indent=2))
    return report


if __name__ == "__main__":
    main()

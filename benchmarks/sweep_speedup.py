"""Benchmark: 8 CSTR closed loops (N = 100) swept serially and on 2 local worker processes, same run.

Reports both wall times and the speed-up (goal >= 1.6x on 2 cores) and checks the numbers are identical.
It also measures the machine's own ceilings in the same run, each as `workers` x (time alone) / (time of
`workers` copies at once in spawned processes): for a pure CPU loop, and for one of the sweep's own cases
(the workload ceiling: what the cores give this code, with its memory traffic, without any sweep machinery).
On a VM whose vCPUs share a host both are often far below `workers`; speed-up / workload ceiling is the
sweep's own efficiency.

    python benchmarks/sweep_speedup.py [--workers 2] [--steps 10] [--rounds 1] [--json FILE]

Each round runs the pool sweep, then the same cases on a multiprocessing.Pool (spawned, created inside the
timing, records not stored): the reference for what process parallelism gives here without our machinery.
"""
from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import statistics
import tempfile
import time
from pathlib import Path

from cosim.sweep import Case, grid, run_case, run_sweep


def _spin(n: int) -> float:
    """Wall time of a pure-Python loop of n additions (CPU only, no memory traffic)."""
    t0, acc = time.perf_counter(), 0
    for i in range(n):
        acc += i
    return time.perf_counter() - t0


def _case_time(case: Case) -> float:
    """Wall time of one sweep case run in this process."""
    t0 = time.perf_counter()
    run_case(case)
    return time.perf_counter() - t0


def machine_ceiling(workers: int, n: int = 20_000_000) -> float:
    """Throughput of `workers` concurrent CPU loops relative to one: the best speed-up this machine allows now."""
    alone = _spin(n)
    with mp.get_context("spawn").Pool(workers) as pool:
        together = max(pool.map(_spin, [n] * workers))
    return workers * alone / together


def workload_ceiling(case: Case, workers: int) -> float:
    """Throughput of `workers` copies of `case` at once relative to one (each in a warmed-up process)."""
    with mp.get_context("spawn").Pool(workers) as pool:
        pool.map(_case_time, [case] * workers)  # imports and first-solve costs out of the way
        alone = pool.apply(_case_time, (case,))
        together = max(pool.map(_case_time, [case] * workers))
    return workers * alone / together


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--steps", type=int, default=10, help="closed-loop steps per case (Table 2 uses 10)")
    ap.add_argument("--rounds", type=int, default=1, help="pool sweeps, each followed by the multiprocessing.Pool "
                    "reference")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    if args.rounds < 1:
        ap.error(f"--rounds must be >= 1, got {args.rounds}")
    cases = grid("scenarios.cstr_sweep:case", formulation=["sc"], delta=[0.99, 0.7, 0.3, 0.01],
                 seed=[None, 0], steps=[args.steps])
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        serial = run_sweep(cases, Path(tmp) / "serial", workers=0)
        t_serial = time.perf_counter() - t0
        pools, pool_s, reference_s = [], [], []
        for r in range(args.rounds):
            t0 = time.perf_counter()
            pools.append(run_sweep(cases, Path(tmp) / f"pool{r}", workers=args.workers))
            pool_s.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            with mp.get_context("spawn").Pool(args.workers) as reference:
                reference.map(run_case, cases, chunksize=1)
            reference_s.append(time.perf_counter() - t0)
    t_pool = statistics.median(pool_s)
    same = all(serial[c]["result"] == pool[c]["result"] for pool in pools for c in serial)
    ceiling, workload = machine_ceiling(args.workers), workload_ceiling(cases[0], args.workers)
    case_s = {name: statistics.mean(r["wall_time"] for r in records.values())
              for name, records in (("serial", serial), ("pool", pools[-1]))}
    report = {"cases": len(cases), "steps": args.steps, "workers": args.workers, "serial_s": t_serial, "pool_s": t_pool,
              "speedup": t_serial / t_pool, "machine_ceiling": ceiling, "workload_ceiling": workload,
              "efficiency": t_serial / t_pool / workload, "mean_case_s": case_s,
              "rounds": [{"pool_s": a, "speedup": t_serial / a, "reference_s": b, "reference_speedup": t_serial / b}
                         for a, b in zip(pool_s, reference_s)], "identical": same}
    for i, r in enumerate(report["rounds"]):
        print(f"round {i}: {args.workers} workers {r['pool_s']:.1f} s ({r['speedup']:.2f}x), multiprocessing.Pool "
              f"{r['reference_s']:.1f} s ({r['reference_speedup']:.2f}x)")
    print(f"{len(cases)} CSTR closed loops (N=100, {args.steps} steps): serial {t_serial:.1f} s, {args.workers} "
          f"workers {t_pool:.1f} s (median of rounds), speed-up {report['speedup']:.2f}x (goal >= 1.6x); this "
          f"machine's ceilings now: {ceiling:.2f}x for {args.workers} CPU loops, {workload:.2f}x for {args.workers} "
          f"copies of one case (speed-up / that: {report['efficiency']:.2f}); mean case wall time serial "
          f"{case_s['serial']:.2f} s, in the last pool round {case_s['pool']:.2f} s; identical numbers (every round): "
          f"{same}")
    if args.json:
        args.json.write_text(json.dumps(report, indent=2))
    return report


if __name__ == "__main__":
    main()
